"""The (modified) IGMM of thesis 6.3 on hand-built plane patches."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from workers.errors import ParameterError, ShapeError
from workers.igmm import IgmmParams, igmm
from workers.igmm_moves import split_components
from workers.igmm_sampling import sample_precision
from workers.metrics import adjusted_rand_index


def _frame(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = np.asarray(normal, dtype=float)
    n = n / np.linalg.norm(n)
    a = np.cross(n, [0.0, 0.0, 1.0])
    if np.linalg.norm(a) < 1e-6:
        a = np.array([1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    return n, a, np.cross(n, a)


def patches_on(
    normal, d, uv: np.ndarray, rng: np.random.Generator, noise: float = 0.002, side: float = 0.4
) -> tuple[np.ndarray, np.ndarray]:
    """Patch centres at in-plane coordinates ``uv`` of the plane n . x + d = 0, with
    their scatter (a side x side patch, 6 mm rms)."""
    n, a, b = _frame(normal)
    c = -d * n + uv[:, :1] * a + uv[:, 1:] * b + n * rng.normal(0, noise, (len(uv), 1))
    S = (np.outer(a, a) + np.outer(b, b)) * side**2 / 12 + np.outer(n, n) * 0.006**2
    return c, np.repeat(S[None], len(uv), axis=0)


def scene(rng: np.random.Generator, planes, n_each: int = 150, ext: float = 8.0):
    xs, Ss, ys = [], [], []
    for i, (nrm, d) in enumerate(planes):
        uv = rng.uniform(-ext, ext, (n_each, 2))
        n, _, _ = _frame(nrm)
        if abs(n[2]) < 0.5:  # a wall: from the ground up
            uv[:, 1] = np.abs(uv[:, 1]) / 2 + 0.5
        c, S = patches_on(nrm, d, uv, rng)
        xs.append(c)
        Ss.append(S)
        ys.append(np.full(n_each, i))
    return np.concatenate(xs), np.concatenate(Ss), np.concatenate(ys)


FAST = IgmmParams(sweeps=25, burn_in=10)


# ------------------------------------------------------------------ parameters
def test_params_round_trip_and_validation() -> None:
    p = IgmmParams(model="plain", sweeps=30, burn_in=5, thin=2, nu=3.0, split_gap=4.0)
    assert IgmmParams.from_dict(p.to_dict()) == p
    for bad in (
        {"model": "kmeans"},
        {"sweeps": 0},
        {"burn_in": 60},
        {"thin": 0},
        {"alpha": 0.0},
        {"alpha": math.nan},
        {"aux": 0},
        {"start": "random"},
        {"grow_angle": 0.0},
        {"grow_offset": -1.0},
        {"split_gap": -1.0},
        {"nu": -0.5},
        {"merge": 1},
    ):
        with pytest.raises(ParameterError, match=next(iter(bad))):
            IgmmParams(**bad)
    with pytest.raises(ParameterError, match="unknown"):
        IgmmParams.from_dict({"sweep": 3})
    # one message format, the job configuration's: [section] key = value ...; valid: ...
    with pytest.raises(ParameterError) as e:
        IgmmParams(burn_in=60)
    assert str(e.value) == (
        "[planes] burn_in = 60 is out of range; valid: an integer 0..59 (< sweeps)"
    )
    with pytest.raises(ParameterError, match=r"\[planes\] thin = 61 .* an integer 1..60$"):
        IgmmParams(thin=61)
    with pytest.raises(ParameterError, match=r'valid: "modified" or "plain"$'):
        IgmmParams(model="kmeans")


def test_bad_inputs_are_named() -> None:
    x = np.zeros((4, 3))
    with pytest.raises(ShapeError, match=r"\(N, 3\)"):
        igmm(np.zeros((4, 2)))
    with pytest.raises(ShapeError, match="empty"):
        igmm(np.zeros((0, 3)))
    xn = x.copy()
    xn[2, 1] = np.nan
    with pytest.raises(ShapeError, match="row 2"):
        igmm(xn)
    with pytest.raises(ShapeError, match="weights"):
        igmm(x, weights=np.array([1.0, 0.0, 1.0, 1.0]))
    with pytest.raises(ShapeError, match="scatter"):
        igmm(x, scatter=np.zeros((4, 3)))
    with pytest.raises(ShapeError, match="precision"):
        igmm(x, precision=-np.ones(4))


# ------------------------------------------------------------- degenerate input
@pytest.mark.parametrize("model", ["modified", "plain"])
def test_single_patch(model: str) -> None:
    rng = np.random.default_rng(0)
    c, S = patches_on([0, 0, 1], 0.0, np.zeros((1, 2)), rng)
    r = igmm(c, IgmmParams(model=model, sweeps=5, burn_in=1), scatter=S, rng=0)
    assert r.k == 1 and r.labels.tolist() == [0]
    assert r.size.tolist() == [1]
    if model == "modified":
        np.testing.assert_allclose(np.abs(r.normal[0]), [0, 0, 1], atol=1e-9)


@pytest.mark.parametrize("model", ["modified", "plain"])
def test_two_identical_patches(model: str) -> None:
    rng = np.random.default_rng(0)
    c, S = patches_on([1, 0, 0], -2.0, np.zeros((1, 2)), rng)
    x, S2 = np.repeat(c, 2, axis=0), np.repeat(S, 2, axis=0)
    r = igmm(x, IgmmParams(model=model, sweeps=10, burn_in=2), scatter=S2, rng=1)
    assert r.k == 1 and r.labels.tolist() == [0, 0]


def test_raw_points_without_scatter() -> None:
    """Planar points, no scatter: one plane from the one-component start."""
    rng = np.random.default_rng(3)
    p = np.c_[rng.uniform(-5, 5, (300, 2)), rng.normal(0, 0.003, 300)]
    r = igmm(p, FAST, rng=0)
    assert r.k == 1
    np.testing.assert_allclose(np.abs(r.normal[0]), [0, 0, 1], atol=2e-3)


@pytest.mark.parametrize("nu", [0.0, 2.0])
def test_one_plane_scene(nu: float) -> None:
    rng = np.random.default_rng(1)
    x, S, _ = scene(rng, [([0.1, 0.05, 1.0], 0.3)], n_each=400, ext=20)
    r = igmm(x, IgmmParams(sweeps=25, burn_in=10, nu=nu), scatter=S, rng=0)
    assert r.k == 1
    n = np.array([0.1, 0.05, 1.0]) / np.linalg.norm([0.1, 0.05, 1.0])
    assert abs(float(r.normal[0] @ n)) > math.cos(math.radians(0.05))
    assert abs(r.offset[0] - 0.3 / np.linalg.norm([0.1, 0.05, 1.0])) < 2e-3


# ----------------------------------------------------------------- the claims
def test_recovers_walls_ground_and_a_parallel_plane() -> None:
    """Ground, two walls and a plane 0.2 m behind one wall (a window recess)."""
    rng = np.random.default_rng(2)
    planes = [([0, 0, 1], 0.0), ([1, 0, 0], -3.0), ([0, 1, 0], -5.0), ([1, 0, 0], -3.2)]
    x, S, y = scene(rng, planes)
    r = igmm(x, FAST, scatter=S, rng=0)
    assert r.k == 4
    assert adjusted_rand_index(y, r.labels) > 0.98
    # the plain model merges the parallel planes (its clusters are blobs)
    rp = igmm(x, IgmmParams(model="plain", sweeps=25, burn_in=10), scatter=S, rng=0)
    assert adjusted_rand_index(y, rp.labels) < adjusted_rand_index(y, r.labels)


def test_occluded_facade_stays_one_plane_and_split_gap_separates() -> None:
    """A facade with a 6 m gap (a tree's shadow) is one plane; split_gap < gap splits it."""
    rng = np.random.default_rng(4)
    u = np.r_[rng.uniform(-10, -3, 120), rng.uniform(3, 10, 120)]
    uv = np.c_[u, rng.uniform(0.5, 8, 240)]
    x, S = patches_on([0.6, 0.8, 0], -12.0, uv, rng)
    r = igmm(x, FAST, scatter=S, rng=0)
    assert r.k == 1
    r2 = igmm(x, IgmmParams(sweeps=25, burn_in=10, split_gap=4.0), scatter=S, rng=0)
    assert r2.k == 2
    assert adjusted_rand_index((u > 0).astype(int), r2.labels) == 1.0


def test_sides_of_a_polygonal_building_separate() -> None:
    """The thesis's cylinder-like building: 10 sides, 36 degrees apart, each a plane."""
    rng = np.random.default_rng(5)
    k, rad = 10, 9.0
    xs, Ss, ys = [], [], []
    apothem = rad * math.cos(math.pi / k)
    half = rad * math.sin(math.pi / k)
    for i in range(k):
        a = 2 * math.pi * (i + 0.5) / k
        n = np.array([math.cos(a), math.sin(a), 0.0])
        uv = np.c_[rng.uniform(-half + 0.2, half - 0.2, 40), rng.uniform(0.5, 12, 40)]
        c, S = patches_on(n, -apothem, uv, rng)
        xs.append(c)
        Ss.append(S)
        ys.append(np.full(40, i))
    x, S, y = np.concatenate(xs), np.concatenate(Ss), np.concatenate(ys)
    r = igmm(x, FAST, scatter=S, rng=0)
    assert r.k == k
    assert adjusted_rand_index(y, r.labels) == 1.0


def test_plain_model_on_blobs() -> None:
    rng = np.random.default_rng(6)
    centres = np.array([[0, 0, 0], [30, 0, 0], [0, 30, 10]], dtype=float)
    x = np.concatenate([c + rng.normal(0, 1.0, (100, 3)) for c in centres])
    y = np.repeat(np.arange(3), 100)
    # Neal's algorithm 8 splits one start component slowly: 200 sweeps
    r = igmm(x, IgmmParams(model="plain", sweeps=200, burn_in=100), rng=1)
    assert r.k == 3
    assert adjusted_rand_index(y, r.labels) == 1.0


# --------------------------------------------------------------- determinism
def test_same_seed_same_result_and_translation() -> None:
    rng = np.random.default_rng(7)
    x, S, _ = scene(rng, [([0, 0, 1], 0.0), ([1, 1, 0], -4.0)], n_each=80)
    a = igmm(x, FAST, scatter=S, rng=11)
    b = igmm(x, FAST, scatter=S, rng=11)
    np.testing.assert_array_equal(a.labels, b.labels)
    np.testing.assert_array_equal(a.loglik, b.loglik)
    shift = np.array([512_000.0, 4_100_000.0, 30.0])  # UTM coordinates
    c = igmm(x + shift, FAST, scatter=S, rng=11)
    assert adjusted_rand_index(a.labels, c.labels) == 1.0
    np.testing.assert_allclose(np.abs(c.normal), np.abs(a.normal), atol=1e-6)
    np.testing.assert_allclose(c.centre, a.centre + shift, atol=1e-6)


def test_trace_and_map_sample() -> None:
    rng = np.random.default_rng(8)
    x, S, _ = scene(rng, [([0, 0, 1], 0.0), ([0, 1, 0], -2.0)], n_each=60)
    p = IgmmParams(sweeps=12, burn_in=4, thin=2)
    r = igmm(x, p, scatter=S, rng=0)
    assert r.loglik.shape == r.n_clusters.shape == r.alpha.shape == (12,)
    assert np.isfinite(r.loglik).all() and (r.alpha > 0).all()
    assert r.map_sweep >= 4 and (r.map_sweep - 4) % 2 == 0
    assert r.n_clusters[-1] >= 1


# ------------------------------------------------------------------- helpers
def test_split_components() -> None:
    x = np.c_[np.r_[np.arange(5.0), np.arange(20.0, 25.0)], np.zeros(10), np.zeros(10)]
    lab = np.zeros(10, np.int64)
    out = split_components(x, lab, 3.0)
    assert out.tolist() == [0] * 5 + [1] * 5
    assert split_components(x, lab, 30.0).tolist() == [0] * 10
    # groups are never joined, only split
    lab2 = np.r_[np.zeros(5, np.int64), np.ones(5, np.int64)]
    assert split_components(x, lab2, 100.0).tolist() == lab2.tolist()


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    n=st.integers(1, 40),
    seed=st.integers(0, 2**31 - 1),
    model=st.sampled_from(["modified", "plain"]),
    nu=st.sampled_from([0.0, 2.0]),
)
def test_every_observation_labelled(n: int, seed: int, model: str, nu: float) -> None:
    rng = np.random.default_rng(seed)
    x = rng.normal(0, 3, (n, 3))
    r = igmm(x, IgmmParams(model=model, sweeps=4, burn_in=1, nu=nu), rng=seed)
    assert r.labels.shape == (n,)
    assert r.labels.min() == 0 and r.labels.max() == r.k - 1
    assert r.size.sum() == n and (r.size > 0).all()
    assert np.all(np.diff(r.weight) <= 1e-9)  # heaviest first


def test_max_rms_bounds_the_precision_and_frees_a_trapped_plane() -> None:
    """One start component over two parallel planes 0.3 m apart is a trap for the
    thesis's sampler; with a plane's residual scale bounded by 5 cm it splits."""
    rng = np.random.default_rng(10)
    lab = np.repeat(np.arange(3), 50)
    r2 = np.r_[np.full(50, 1e-6), np.full(50, 1.0), np.full(50, 4.0)]  # 1 mm, 1 m, 2 m
    size = np.bincount(lab)
    s = sample_precision(lab, 3, size, r2, 1.0, 1e-4, rng, s_min=1 / 0.05**2)
    assert (s >= 1 / 0.05**2).all() and s[0] > 1e5
    x, S, y = scene(rng, [([1, 0, 0], -3.0), ([1, 0, 0], -3.3)], n_each=120)
    thesis = {"nu": 0.0, "split_gap": 0.0}  # the thesis's Gaussian, no split
    free = igmm(
        x, IgmmParams(sweeps=30, burn_in=10, start="one", max_rms=0.05, **thesis), scatter=S, rng=0
    )
    assert free.k == 2 and adjusted_rand_index(y, free.labels) == 1.0
    trap = igmm(
        x, IgmmParams(sweeps=30, burn_in=10, start="one", merge=False, max_rms=0.0, **thesis),
        scatter=S, rng=0,
    )  # fmt: skip
    assert trap.k == 1
