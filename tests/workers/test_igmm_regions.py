"""The modified IGMM in regions (workers/igmm_regions.py, issue 22 item 4).

Hand-built patch sets: a ground and a 200 m facade cut over four regions come
back as two planes; the global merge joins the two halves of a plane and keeps a
parallel plane apart; the reassignment moves a patch to its plane; every patch
gets one label and a seed gives one result whatever order the tasks run in.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from workers.errors import ParameterError, ShapeError
from workers.igmm import IgmmParams
from workers.igmm_regions import (
    RegionParams,
    alpha_mode,
    cross_pairs,
    igmm_regions,
    join_coincident,
    merge_components,
    reassign_sweep,
    region_seed,
    split_regions,
)
from workers.metrics import adjusted_rand_index
from workers.plane_geometry import plane_moments

FAST = IgmmParams(sweeps=12, burn_in=4)


def _patches(rng, origin, e1, e2, n, side=0.6, noise=0.002):
    """n patches uniform on the rectangle origin + s e1 + t e2 (s, t in [0, 1]):
    centres, weights and scatters as pipeline.planes.patch_scatter makes them."""
    e1, e2 = np.asarray(e1, float), np.asarray(e2, float)
    nrm = np.cross(e1, e2)
    nrm /= np.linalg.norm(nrm)
    st_ = rng.uniform(size=(n, 2))
    c = np.asarray(origin, float) + st_[:, :1] * e1 + st_[:, 1:] * e2
    c += rng.normal(0, noise, n)[:, None] * nrm
    u = e1 / np.linalg.norm(e1)
    v = np.cross(nrm, u)
    S = (side**2 / 12) * (np.outer(u, u) + np.outer(v, v)) + noise**2 * np.outer(nrm, nrm)
    return c, np.full(n, 40.0), np.repeat(S[None], n, axis=0)


def _scene(seed=0, n_ground=900, n_facade=500):
    """A 220 m x 40 m ground and a 200 m x 10 m facade along x at y = 20 m."""
    rng = np.random.default_rng(seed)
    g = _patches(rng, [0, 0, 0], [220, 0, 0], [0, 40, 0], n_ground)
    f = _patches(rng, [10, 20, 0], [200, 0, 0], [0, 0, 10], n_facade)
    x = np.vstack([g[0], f[0]])
    w = np.r_[g[1], f[1]]
    S = np.concatenate([g[2], f[2]])
    truth = np.r_[np.zeros(n_ground, np.int64), np.ones(n_facade, np.int64)]
    return x, w, S, truth


# ------------------------------------------------------------------ regions
def test_split_regions_balanced_boxes_hold_their_patches() -> None:
    rng = np.random.default_rng(1)
    xy = rng.uniform(0, [300, 100], (1000, 2))
    region, boxes = split_regions(xy, 130)
    sizes = np.bincount(region)
    assert sizes.size == boxes.shape[0] == 8  # 1000 -> 500 -> 250 -> 125
    assert sizes.max() <= 130 and sizes.min() >= 124
    b = boxes[region]
    assert ((xy[:, 0] >= b[:, 0]) & (xy[:, 0] <= b[:, 1])).all()
    assert ((xy[:, 1] >= b[:, 2]) & (xy[:, 1] <= b[:, 3])).all()
    # the longer side is cut first: the first cut is across x (300 m > 100 m)
    assert np.isinf(boxes[0, 0]) and np.isfinite(boxes[0, 1])
    r1, b1 = split_regions(xy, 1000)
    assert (r1 == 0).all() and np.isinf(b1).all()
    # equal coordinates still split, by index
    r2, _ = split_regions(np.zeros((10, 2)), 5)
    assert np.bincount(r2).tolist() == [5, 5]
    with pytest.raises(ShapeError):
        split_regions(np.zeros((4, 3)), 2)
    with pytest.raises(ParameterError):
        split_regions(xy, 0)


def test_region_seed_deterministic_and_distinct() -> None:
    assert region_seed(7, 3) == region_seed(7, 3)
    seeds = {region_seed(7, r) for r in range(50)} | {region_seed(8, 0)}
    assert len(seeds) == 51
    assert all(0 <= s < 2**63 for s in seeds)
    with pytest.raises(ParameterError):
        region_seed(-1, 0)


def test_alpha_mode_grows_with_the_components() -> None:
    a = [alpha_mode(k, 10_000) for k in (1, 10, 100, 1000)]
    assert all(x < y for x, y in itertools.pairwise(a))
    # the mode maximises the density of sample_alpha's logf
    from scipy.special import gammaln

    def f(al: float) -> float:
        u = np.log(al)
        return float((100 - 1.5) * u - 1 / (2 * al) + gammaln(al) - gammaln(10_000 + al) + u)

    assert f(a[2]) >= max(f(a[2] * 1.05), f(a[2] / 1.05))


# --------------------------------------------------------------- the merges
def test_merge_joins_two_halves_of_a_plane_and_keeps_a_parallel_one_apart() -> None:
    rng = np.random.default_rng(2)
    a = _patches(rng, [0, 0, 0], [20, 0, 0], [0, 20, 0], 60)
    b = _patches(rng, [20, 0, 0], [20, 0, 0], [0, 20, 0], 60)  # the same plane, next to a
    c = _patches(rng, [20, 0, 0.5], [20, 0, 0], [0, 20, 0], 60)  # 0.5 m above b
    x = np.vstack([a[0], b[0], c[0]])
    w = np.r_[a[1], b[1], c[1]]
    S = np.concatenate([a[2], b[2], c[2]])
    lab = np.repeat([0, 1, 2], 60)
    mom = list(plane_moments(x, lab, 3, w, S, np.ones(lab.size)))
    pairs = np.array([[0, 1], [0, 2], [1, 2]])
    comp, merged = merge_components(mom, pairs, 1.0, 4e-6, 1.0, 5.0, 0.05)
    assert comp.tolist() == [0, 0, 1]
    assert merged[0].tolist() == [120.0, 60.0]
    np.testing.assert_allclose(merged[4], [120 * 40.0, 60 * 40.0])
    # without the candidate pair nothing merges: the candidates are the only unions tried
    comp2, _ = merge_components(mom, np.array([[1, 2]]), 1.0, 4e-6, 1.0, 5.0, 0.05)
    assert comp2.tolist() == [0, 1, 2]


def test_join_coincident_sheets_but_not_a_plane_5_cm_off() -> None:
    rng = np.random.default_rng(5)
    a = _patches(rng, [0, 0, 0], [20, 0, 0], [0, 20, 0], 60)
    b = _patches(rng, [0, 0, 0.01], [20, 0, 0], [0, 20, 0], 30)  # a sheet 1 cm above a
    c = _patches(rng, [0, 0, 0.05], [20, 0, 0], [0, 20, 0], 30)  # 5 cm above a
    x = np.vstack([a[0], b[0], c[0]])
    lab = np.repeat([0, 1, 2], [60, 30, 30])
    w = np.r_[a[1], b[1], c[1]]
    S = np.concatenate([a[2], b[2], c[2]])
    mom = plane_moments(x, lab, 3, w, S, np.ones(lab.size))
    pairs = np.array([[0, 1], [0, 2], [1, 2]])
    assert join_coincident(mom, pairs, 5.0, 0.02).tolist() == [0, 0, 1]
    assert join_coincident(mom, pairs, 5.0, 0.06).tolist() == [0, 0, 0]
    assert join_coincident(mom, pairs[1:], 5.0, 0.02).tolist() == [0, 1, 2]  # 0-1 not paired


def test_cross_pairs_only_across_a_border_and_within_reach() -> None:
    x = np.array([[-1.0, 0, 0], [1.0, 0, 0], [-30.0, 0, 0], [30.0, 0, 0], [-1.5, 1, 0]])
    region = np.array([0, 1, 0, 1, 0])
    boxes = np.array([[-np.inf, 0.0, -np.inf, np.inf], [0.0, np.inf, -np.inf, np.inf]])
    labels = np.array([0, 1, 2, 3, 4])
    comp_region = np.array([0, 1, 0, 1, 0])
    p = cross_pairs(x, labels, region, boxes, comp_region, 5.0)
    # 0-1 and 4-1 meet across the border; 0-4 are one region; 2 and 3 are far from it
    assert p.tolist() == [[0, 1], [1, 4]]


def test_reassignment_moves_a_patch_to_its_plane() -> None:
    rng = np.random.default_rng(3)
    a = _patches(rng, [0, 0, 0], [10, 0, 0], [0, 10, 0], 80)  # ground
    b = _patches(rng, [0, 5, 0], [10, 0, 0], [0, 0, 8], 80)  # a wall across it
    x = np.vstack([a[0], b[0]])
    w = np.r_[a[1], b[1]]
    S = np.concatenate([a[2], b[2]])
    lab = np.repeat([0, 1], 80)
    wrong = int(np.argmin(np.abs(x[:80, 1] - 5.0)))  # a ground patch next to the wall
    lab[wrong] = 1
    om = np.ones(lab.size)
    mom = plane_moments(x, np.repeat([0, 1], 80), 2, w, S, om)  # the true planes
    from scipy.spatial import cKDTree

    _, nb = cKDTree(x).query(x, k=9)
    new = reassign_sweep(x, lab, mom, om, nb, 1.0, 4e-6, 1.0, 2.0, 400.0, 20.0)
    assert new[wrong] == 0
    np.testing.assert_array_equal(new, np.repeat([0, 1], 80))


# -------------------------------------------------------------- end to end
def test_a_long_facade_over_four_regions_is_one_plane() -> None:
    x, w, S, truth = _scene()
    run = igmm_regions(x, FAST, RegionParams(patches=400), weights=w, scatter=S, seed=0)
    assert run.region_sizes.size == 4  # 1400 -> 700 -> 350
    # the facade (200 m along x) lies in every region
    assert all(np.any(run.region[truth == 1] == r) for r in range(4))
    lab = run.result.labels
    for t in (0, 1):
        _, c = np.unique(lab[truth == t], return_counts=True)
        assert c.max() >= 0.97 * c.sum(), (t, c)
    big = [np.bincount(lab[truth == t]).argmax() for t in (0, 1)]
    assert big[0] != big[1]
    assert run.region_components > run.merged_components
    assert adjusted_rand_index(truth, lab) > 0.95
    # a plane of each: the facade y = 20, the ground z = 0
    n = run.result.normal[big[1]]
    assert abs(abs(n[1]) - 1) < 1e-3 and abs(run.result.centre[big[1], 1] - 20) < 0.01
    assert run.result.loglik.size == FAST.sweeps and run.result.tau is not None


def test_the_task_order_does_not_change_the_planes() -> None:
    x, w, S, _ = _scene(seed=4, n_ground=500, n_facade=300)

    def backwards(fn, items):
        out = [fn(*a) for a in reversed(items)]
        return out[::-1]

    a = igmm_regions(x, FAST, RegionParams(patches=250), weights=w, scatter=S, seed=5)
    b = igmm_regions(
        x, FAST, RegionParams(patches=250), weights=w, scatter=S, seed=5, mapper=backwards
    )
    np.testing.assert_array_equal(a.result.labels, b.result.labels)
    np.testing.assert_array_equal(a.result.normal, b.result.normal)


def test_regions_refuse_the_plain_model() -> None:
    x, w, _, _ = _scene(n_ground=200, n_facade=100)
    with pytest.raises(ParameterError, match="modified"):
        igmm_regions(x, IgmmParams(model="plain"), RegionParams(patches=100), weights=w, seed=0)
    with pytest.raises(ShapeError):
        igmm_regions(x[:, :2], FAST, RegionParams(), seed=0)


@settings(
    max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)  # each example runs a few samplers
@given(
    n=st.integers(5, 160),
    per=st.integers(100, 200),
    seed=st.integers(0, 2**31),
    spread=st.floats(1.0, 80.0),
)
def test_every_patch_gets_one_label_and_a_seed_one_result(n, per, seed, spread) -> None:
    rng = np.random.default_rng(seed)
    x = rng.uniform(0, spread, (n, 3))
    x[: n // 2, 2] = 0.0  # half on one plane
    nrm = rng.normal(size=(n, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    nrm[: n // 2] = [0, 0, 1]
    S = 0.03 * (np.eye(3)[None] - nrm[:, :, None] * nrm[:, None, :]) + 1e-6 * np.eye(3)
    w = rng.uniform(5, 50, n)
    prm = IgmmParams(sweeps=4, burn_in=1)
    rp = RegionParams(patches=per, neighbours=4)
    a = igmm_regions(x, prm, rp, weights=w, scatter=S, seed=seed % 1000)
    b = igmm_regions(x, prm, rp, weights=w, scatter=S, seed=seed % 1000)
    lab = a.result.labels
    assert lab.shape == (n,) and lab.dtype == np.int64
    k = a.result.k
    assert lab.min() == 0 and lab.max() == k - 1
    assert (np.bincount(lab, minlength=k) == a.result.size).all() and a.result.size.sum() == n
    assert a.region_sizes.sum() == n and a.region_sizes.max() <= per
    np.testing.assert_array_equal(lab, b.result.labels)
