"""Super-voxels: Algorithm 4-1, batched rounds and the one-seed-at-a-time reference."""

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from workers.errors import ParameterError, ShapeError
from workers.supervoxels import (
    SupervoxelParams,
    Supervoxels,
    supervoxels,
    supervoxels_sequential,
)

ALGORITHMS = [supervoxels, supervoxels_sequential]
THESIS = SupervoxelParams(sigma=0.05, d1=4.0, d2=1.0)  # the constants of set I
FIELDS = (
    "seeds",
    "radius",
    "iterations",
    "indptr",
    "members",
    "point_indptr",
    "point_supervoxels",
    "primary",
)


def synthetic_set_i(seed):
    """Thesis synthetic set I (fig. 3-2): 900 plane points, z ~ N(0, 0.05) over a
    40 x 40 square, and 600 clutter points ~ N([20, 20, 5], sqrt(3)) (first 900 = plane)."""
    rng = np.random.default_rng(seed)
    plane = np.c_[rng.uniform(0, 40, (900, 2)), rng.normal(0, 0.05, 900)]
    clutter = rng.normal([20.0, 20.0, 5.0], np.sqrt(3.0), (600, 3))
    return np.r_[plane, clutter]


def two_planes_and_clutter(seed):
    """A floor (900), a wall (450) and clutter (400) between them (first 1350 = planes)."""
    rng = np.random.default_rng(seed)
    floor = np.c_[rng.uniform(0, 30, (900, 2)), rng.normal(0, 0.05, 900)]
    wall = np.c_[rng.normal(0, 0.05, 450), rng.uniform(0, 30, 450), rng.uniform(0, 15, 450)]
    clutter = rng.normal([15.0, 15.0, 3.0], np.sqrt(2.0), (400, 3))
    return np.r_[floor, wall, clutter]


def check(sv, xyz, prm, eligible=None):
    """The invariants of a :class:`Supervoxels` result."""
    p = np.asarray(xyz, dtype=np.float64)
    n = p.shape[0]
    el = np.ones(n, dtype=bool) if eligible is None else eligible
    m = sv.n_supervoxels
    assert isinstance(sv, Supervoxels)
    for name in FIELDS:
        a = getattr(sv, name)
        assert a.dtype == (np.float64 if name == "radius" else np.int64), name
        assert a.ndim == 1, name
    assert sv.seeds.shape == sv.radius.shape == sv.iterations.shape == (m,)
    assert sv.indptr.shape == (m + 1,) and sv.point_indptr.shape == (n + 1,)
    assert sv.primary.shape == (n,)
    assert sv.indptr[0] == 0 and sv.indptr[-1] == sv.members.size
    assert (np.diff(sv.indptr) >= 1).all()  # a seed is in its own sphere
    np.testing.assert_array_equal(sv.counts, np.diff(sv.indptr))
    # radius and iterations
    assert np.isfinite(sv.radius).all() and (sv.radius >= 0).all()
    if prm.r_max > 0:
        assert (sv.radius <= prm.r_max).all()
    assert ((sv.iterations >= 1) & (sv.iterations <= prm.max_iterations)).all()
    # seeds: distinct eligible points
    assert np.unique(sv.seeds).size == m
    assert ((sv.seeds >= 0) & (sv.seeds < n)).all()
    assert el[sv.seeds].all()
    # each super-voxel: its seed, exactly the points within its radius, sorted
    for s in range(m):
        mb = sv.members[sv.indptr[s] : sv.indptr[s + 1]]
        assert (np.diff(mb) > 0).all()
        assert sv.seeds[s] in mb
        dist = np.linalg.norm(p - p[sv.seeds[s]], axis=1)
        inside = np.zeros(n, dtype=bool)
        inside[mb] = True
        r = sv.radius[s]
        assert (dist[inside] <= r + 1e-9).all()
        assert (dist[~inside] > (r - 1e-9 if r > 0 else 0.0)).all()
    # point -> super-voxels is the exact transpose of super-voxel -> points
    assert sv.point_indptr[0] == 0 and sv.point_indptr[-1] == sv.point_supervoxels.size
    owner = np.repeat(np.arange(m), np.diff(sv.indptr))
    fwd = sorted(zip(sv.members.tolist(), owner.tolist(), strict=True))
    pts = np.repeat(np.arange(n), np.diff(sv.point_indptr))
    back = list(zip(pts.tolist(), sv.point_supervoxels.tolist(), strict=True))
    assert back == fwd  # same pairs, sorted by point then super-voxel
    # Algorithm 4-1 order: a seed is uncovered when it is drawn, so it is in no
    # earlier super-voxel (its own is the first that holds it)
    for s in range(m):
        assert sv.point_supervoxels[sv.point_indptr[sv.seeds[s]]] == s
    # coverage and the primary super-voxel (the covering one with the nearest seed)
    for i in range(n):
        lst = sv.point_supervoxels[sv.point_indptr[i] : sv.point_indptr[i + 1]]
        if lst.size == 0:
            assert not el[i] and sv.primary[i] == -1
            continue
        d2 = np.sum((p[i] - p[sv.seeds[lst]]) ** 2, axis=1)
        near = lst[d2 <= d2.min() * (1 + 1e-12)]  # the nearest seeds, up to rounding
        assert sv.primary[i] in near
        if (d2[np.isin(lst, near)] == d2.min()).all():  # an exact tie: the lower id
            assert sv.primary[i] == near[0]
    assert (sv.primary[el] >= 0).all()


# --- parameters ---------------------------------------------------------------------------


def test_params_defaults_and_round_trip():
    p = SupervoxelParams()
    assert (p.k0, p.max_iterations, p.k_threshold, p.eps, p.damp) == (15, 10, 300, 0.1, 0.2)
    assert p.colour is True and p.r_max == 0.0 and p.cell == 0.0
    d = p.to_dict()
    assert set(d) == {
        "k0",
        "max_iterations",
        "k_threshold",
        "sigma",
        "d1",
        "d2",
        "eps",
        "damp",
        "colour",
        "r_max",
        "cell",
    }
    assert SupervoxelParams.from_dict(d) == p
    assert SupervoxelParams.from_dict({"k0": 20}) == SupervoxelParams(k0=20)
    with pytest.raises(ParameterError, match="unknown"):
        SupervoxelParams.from_dict({"k0": 15, "radius": 1.0})
    with pytest.raises(AttributeError):
        p.k0 = 3  # type: ignore[misc]


def test_params_normalise_numpy_and_integral_values():
    q = SupervoxelParams(k0=np.int64(12), k_threshold=40.0, sigma=np.float32(0.5), d1=2)
    assert type(q.k0) is int and type(q.k_threshold) is int and type(q.sigma) is float
    assert type(q.d1) is float
    assert SupervoxelParams.from_dict(json.loads(json.dumps(q.to_dict()))) == q


@pytest.mark.parametrize(
    ("kw", "field"),
    [
        ({"k0": 1}, "k0"),
        ({"k0": 257}, "k0"),
        ({"k0": 2.5}, "k0"),
        ({"k0": True}, "k0"),
        ({"k0": "15"}, "k0"),
        ({"k0": float("nan")}, "k0"),
        ({"max_iterations": 0}, "max_iterations"),
        ({"max_iterations": 101}, "max_iterations"),
        ({"k0": 20, "k_threshold": 19}, "k_threshold"),
        ({"k_threshold": 4097}, "k_threshold"),
        ({"k_threshold": None}, "k_threshold"),
        ({"sigma": 0.0}, "sigma"),
        ({"sigma": -0.01}, "sigma"),
        ({"sigma": 10.5}, "sigma"),
        ({"sigma": float("nan")}, "sigma"),
        ({"sigma": True}, "sigma"),
        ({"sigma": "0.05"}, "sigma"),
        ({"eps": 0.0}, "eps"),
        ({"eps": 1.5}, "eps"),
        ({"damp": 0.0}, "damp"),
        ({"damp": 1.2}, "damp"),
        ({"d1": -1.0}, "d1"),
        ({"d2": float("inf")}, "d2"),
        ({"d1": False}, "d1"),
        ({"d1": 0.0, "d2": 0}, "d1 and d2"),
        ({"r_max": -1.0}, "r_max"),
        ({"cell": float("nan")}, "cell"),
        ({"cell": "auto"}, "cell"),
        ({"colour": 1}, "colour"),
        ({"colour": "yes"}, "colour"),
    ],
)
def test_params_validation(kw, field):
    with pytest.raises(ParameterError, match=field):
        SupervoxelParams(**kw)


valid_params = st.builds(
    lambda k0, dk, it, sigma, d1, d2, eps, damp, colour, r_max, cell: SupervoxelParams(
        k0=k0,
        max_iterations=it,
        k_threshold=min(k0 + dk, 4096),
        sigma=sigma,
        d1=d1,
        d2=d2,
        eps=eps,
        damp=damp,
        colour=colour,
        r_max=r_max,
        cell=cell,
    ),
    st.integers(2, 256),
    st.integers(0, 4000),
    st.integers(1, 100),
    st.floats(1e-6, 10),
    st.floats(0, 1e3),
    st.floats(1e-6, 1e3),
    st.floats(1e-6, 1),
    st.floats(1e-6, 1),
    st.booleans(),
    st.floats(0, 1e3),
    st.floats(0, 1e3),
)


@settings(max_examples=100, deadline=None)
@given(p=valid_params)
def test_params_round_trip_property(p):
    d = p.to_dict()
    assert SupervoxelParams.from_dict(d) == p
    assert SupervoxelParams.from_dict(json.loads(json.dumps(d))) == p
    assert SupervoxelParams(**d).to_dict() == d


# --- invariants ---------------------------------------------------------------------------


@st.composite
def clouds(draw, max_n=60):
    """Small clouds: Gaussian, integer grid (many duplicates), flat, collinear, clumped."""
    n = draw(st.integers(0, max_n))
    kind = draw(st.sampled_from(["gauss", "grid", "flat", "line", "clumps", "same"]))
    if kind == "grid":
        return draw(arrays(np.int8, (n, 3), elements=st.integers(-2, 2))).astype(np.float64)
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    scale = draw(st.sampled_from([1e-3, 1.0, 50.0]))
    if kind == "gauss":
        p = rng.normal(0, 1, (n, 3))
    elif kind == "flat":
        p = np.c_[rng.uniform(0, 5, (n, 2)), np.zeros(n)]
    elif kind == "line":
        t = rng.uniform(0, 10, n)
        p = np.c_[t, 2 * t, -t]
    elif kind == "clumps":  # a few points repeated exactly
        p = rng.normal(0, 1, (max(1, n // 3), 3))[rng.integers(0, max(1, n // 3), n)]
    else:
        p = np.tile(rng.normal(0, 1, 3), (n, 1))
    return p * scale + rng.normal(0, 100, 3)


small_params = st.builds(
    lambda k0, dk, it, sigma, d1, d2, damp, r_max, cell: SupervoxelParams(
        k0=k0,
        k_threshold=k0 + dk,
        max_iterations=it,
        sigma=sigma,
        d1=d1,
        d2=d2,
        damp=damp,
        r_max=r_max,
        cell=cell,
    ),
    st.integers(2, 12),
    st.integers(0, 40),
    st.integers(1, 10),
    st.sampled_from([0.005, 0.05, 0.5]),
    st.sampled_from([0.0, 1.0, 4.0]),
    st.sampled_from([0.5, 1.0, 40.0]),
    st.sampled_from([0.2, 1.0]),
    st.sampled_from([0.0, 0.0, 0.3, 5.0]),
    st.sampled_from([0.0, 0.0, 0.5, 1e9]),
)


@settings(max_examples=150, deadline=None)
@given(
    xyz=clouds(),
    prm=small_params,
    colour=st.booleans(),
    masked=st.booleans(),
    seed=st.integers(0, 2**32 - 1),
    algorithm=st.sampled_from(ALGORITHMS),
)
def test_invariants(xyz, prm, colour, masked, seed, algorithm):
    rng = np.random.default_rng(seed)
    n = xyz.shape[0]
    rgb = rng.integers(0, 256, (n, 3)) if colour else None
    el = rng.random(n) < 0.5 if masked else None
    sv = algorithm(xyz, rgb, params=prm, eligible=el, rng=seed)
    check(sv, xyz, prm, el)
    if el is not None and not el.any():
        assert sv.n_supervoxels == 0 and (sv.primary == -1).all()


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_invariants_on_set_i(algorithm):
    xyz = synthetic_set_i(0)
    check(algorithm(xyz, params=THESIS, rng=0), xyz, THESIS)
    el = np.zeros(1500, dtype=bool)
    el[::3] = True
    sv = algorithm(xyz, params=THESIS, eligible=el, rng=1)
    check(sv, xyz, THESIS, el)
    assert (sv.seeds % 3 == 0).all()


@pytest.mark.parametrize("seed", [0, 1])
def test_radius_depends_only_on_the_points(seed):
    """The batched refinement gives each seed the radius it gets when refined alone
    (so batching, chunking and neighbour levels change nothing but the seed order)."""
    xyz = two_planes_and_clutter(seed)
    prm = SupervoxelParams(sigma=0.05, d1=4.0, d2=1.0, k0=10, k_threshold=500)
    sv = supervoxels(xyz, params=prm, rng=seed)
    for s in np.random.default_rng(seed).choice(sv.n_supervoxels, 8, replace=False):
        el = np.zeros(xyz.shape[0], dtype=bool)
        el[sv.seeds[s]] = True
        one = supervoxels_sequential(xyz, params=prm, eligible=el, rng=0)
        assert one.seeds.tolist() == [sv.seeds[s]]
        assert one.radius[0] == pytest.approx(sv.radius[s], rel=1e-9, abs=1e-12)
        assert one.iterations[0] == sv.iterations[s]


def test_r_max_caps_the_radius():
    xyz = synthetic_set_i(2)
    prm = SupervoxelParams(sigma=0.05, d1=4.0, d2=1.0, r_max=1.0)
    free = supervoxels(xyz, params=THESIS, rng=0)
    capped = supervoxels(xyz, params=prm, rng=0)
    check(capped, xyz, prm)
    assert free.radius.max() > 1.0 and capped.radius.max() <= 1.0
    assert capped.n_supervoxels > free.n_supervoxels


# --- determinism --------------------------------------------------------------------------


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_same_rng_same_result(algorithm):
    xyz = synthetic_set_i(3)
    a = algorithm(xyz, params=THESIS, rng=11)
    b = algorithm(xyz, params=THESIS, rng=11)
    c = algorithm(xyz, params=THESIS, rng=np.random.default_rng(11))
    for name in FIELDS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
        np.testing.assert_array_equal(getattr(a, name), getattr(c, name), err_msg=name)
    others = [algorithm(xyz, params=THESIS, rng=s).seeds for s in (12, 13)]
    assert all(not np.array_equal(a.seeds, o) for o in others)


# --- degenerate inputs --------------------------------------------------------------------


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_empty_and_tiny_inputs(algorithm):
    sv = algorithm(np.zeros((0, 3)), params=THESIS, rng=0)
    assert sv.n_supervoxels == 0 and sv.indptr.tolist() == [0] and sv.point_indptr.tolist() == [0]
    assert sv.members.size == 0 and sv.primary.size == 0
    one = algorithm(np.array([[1.0, 2.0, 3.0]]), params=THESIS, rng=0)
    assert one.seeds.tolist() == [0] and one.radius.tolist() == [0.0]
    assert one.members.tolist() == [0] and one.primary.tolist() == [0]
    two = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    sv2 = algorithm(two, params=THESIS, rng=0)
    check(sv2, two, THESIS)
    assert sv2.n_supervoxels in (1, 2)
    assert algorithm(two, params=THESIS, eligible=np.zeros(2, dtype=bool)).n_supervoxels == 0


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_identical_points_give_one_supervoxel_of_radius_zero(algorithm):
    xyz = np.tile([3.0, -1.0, 7.5], (60, 1))
    sv = algorithm(xyz, params=THESIS, rng=5)
    check(sv, xyz, THESIS)
    assert sv.n_supervoxels == 1 and sv.radius.tolist() == [0.0]
    assert sv.members.tolist() == list(range(60)) and (sv.primary == 0).all()


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_noise_free_plane_and_line(algorithm):
    g = np.stack(np.meshgrid(np.arange(30.0), np.arange(30.0)), -1).reshape(-1, 2)
    plane = np.c_[g, np.zeros(900)]
    sv = algorithm(plane, params=THESIS, rng=0)
    check(sv, plane, THESIS)
    # kappa at its floor: the spheres grow to the k threshold (300 points at density 1)
    assert sv.n_supervoxels < 0.05 * 900
    assert np.median(sv.radius) == pytest.approx(np.sqrt(300 / np.pi), rel=0.25)
    line = np.c_[np.arange(100.0), 2 * np.arange(100.0), np.zeros(100)]
    sl = algorithm(line, params=THESIS, rng=0)
    check(sl, line, THESIS)
    assert sl.n_supervoxels < 10


def test_input_errors():
    xyz = synthetic_set_i(0)[:50]
    bad = xyz.copy()
    bad[17, 1] = np.nan
    for f in ALGORITHMS:
        with pytest.raises(ShapeError, match="point 17"):
            f(bad)
        with pytest.raises(ShapeError, match="xyz"):
            f(xyz[:, :2])
        with pytest.raises(ShapeError, match="rgb"):
            f(xyz, np.zeros((49, 3)))
        with pytest.raises(ShapeError, match="rgb"):
            f(xyz, np.zeros((50, 4)))
        with pytest.raises(ShapeError, match="eligible"):
            f(xyz, eligible=np.ones(50, dtype=np.int64))
        with pytest.raises(ShapeError, match="eligible"):
            f(xyz, eligible=np.ones(49, dtype=bool))


# --- thesis synthetic set I (4.3.3) ---------------------------------------------------------


def stats(sv, n_plane):
    plane = sv.seeds < n_plane
    return {
        "total": sv.n_supervoxels,
        "plane": int(plane.sum()),
        "clutter": int((~plane).sum()),
        "r_plane": float(sv.radius[plane].mean()),
        "r_clutter": float(sv.radius[~plane].mean()),
    }


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_thesis_synthetic_set_i(seed):
    xyz = synthetic_set_i(seed)
    sv = supervoxels(xyz, params=THESIS, rng=seed)
    check(sv, xyz, THESIS)
    s = stats(sv, 900)
    print(
        f"\nset I seed {seed}: {s['total']} super-voxels ({s['total'] / 15:.1f} %; thesis 129, "
        f"8.6 %), plane {s['plane']} clutter {s['clutter']} (thesis 19 / 92), mean radius "
        f"plane {s['r_plane']:.2f} clutter {s['r_clutter']:.2f} (thesis 5.32 / 2.45)"
    )
    assert s["r_plane"] >= 2 * s["r_clutter"]
    assert s["total"] < 0.15 * 1500
    assert s["clutter"] > s["plane"] > 0
    assert 3.0 < s["r_plane"] < 10.0  # thesis 5.32


# --- batched against one seed at a time -----------------------------------------------------


@pytest.mark.parametrize(
    ("scene", "n_plane", "seeds"),
    [(synthetic_set_i, 900, range(12)), (two_planes_and_clutter, 1350, range(6))],
)
def test_batched_matches_sequential_statistics(scene, n_plane, seeds):
    """Stratified seed rounds change the seed order only: the statistics match the
    one-seed-at-a-time reference. Measured over 40 rng seeds, batched / sequential
    is 0.94 (set I) and 0.96 (two planes) for the count and 1.00 .. 1.04 for the mean
    radii; the 12-seed means of set I vary from 0.89 to 1.0 in the count."""
    prm = THESIS
    rows = {"batched": [], "sequential": []}
    for seed in seeds:
        xyz = scene(seed)
        rows["batched"].append(stats(supervoxels(xyz, params=prm, rng=seed), n_plane))
        rows["sequential"].append(
            stats(supervoxels_sequential(xyz, params=prm, rng=seed), n_plane)
        )
    mean = {k: {f: float(np.mean([r[f] for r in v])) for f in v[0]} for k, v in rows.items()}
    b, q = mean["batched"], mean["sequential"]
    print(f"\n{scene.__name__} over {len(seeds)} seeds:")
    for k in ("batched", "sequential"):
        print("  " + k.ljust(11) + "  ".join(f"{f} {v:7.2f}" for f, v in mean[k].items()))
    assert b["total"] == pytest.approx(q["total"], rel=0.2)
    assert b["r_plane"] == pytest.approx(q["r_plane"], rel=0.15)
    assert b["r_clutter"] == pytest.approx(q["r_clutter"], rel=0.15)
    assert b["plane"] == pytest.approx(q["plane"], rel=0.25)
    assert b["clutter"] == pytest.approx(q["clutter"], rel=0.2)


# --- colour (eq 4-3) -------------------------------------------------------------------------


def two_colour_plane(seed):
    """A 30 x 30 plane, pure red for x < 15 and pure blue beyond."""
    rng = np.random.default_rng(seed)
    xyz = np.c_[rng.uniform(0, 30, (900, 2)), rng.normal(0, 0.05, 900)]
    rgb = np.where(xyz[:, :1] < 15, [[255, 0, 0]], [[0, 0, 255]])
    return xyz, rgb


def test_colour_boundary_shrinks_the_radius():
    grey = SupervoxelParams(sigma=0.05, d1=4.0, d2=1.0, colour=False)
    with_c, without_c = [], []
    for seed in range(5):
        xyz, rgb = two_colour_plane(seed)
        a = supervoxels(xyz, rgb, params=THESIS, rng=seed)
        b = supervoxels(xyz, rgb, params=grey, rng=seed)
        check(a, xyz, THESIS)
        with_c.append(a.radius.mean())
        without_c.append(b.radius.mean())
        # colour=False ignores the colours altogether
        c = supervoxels(xyz, params=THESIS, rng=seed)
        for name in FIELDS:
            np.testing.assert_array_equal(getattr(b, name), getattr(c, name), err_msg=name)
        # one seed on the boundary: strictly smaller; one deep inside a half: the same
        for x, smaller in ((15.0, True), (1.0, False)):
            i = int(np.argmin(np.abs(xyz[:, 0] - x) + np.abs(xyz[:, 1] - 15)))
            el = np.zeros(900, dtype=bool)
            el[i] = True
            ra = supervoxels(xyz, rgb, params=THESIS, eligible=el).radius[0]
            rb = supervoxels(xyz, rgb, params=grey, eligible=el).radius[0]
            if smaller:
                assert ra < 0.9 * rb
            else:
                assert ra == rb
    print(f"\nmean radius with colour {np.mean(with_c):.2f}, without {np.mean(without_c):.2f}")
    assert np.mean(with_c) < np.mean(without_c)
