"""Big Delaunay Balls normals (thesis 3.3.1, evaluation 3.3.3, table 3-1)."""

import numpy as np
import pytest
from conftest import tilted_plane
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial import Delaunay, cKDTree

from workers.bdb import BDBNormals, BDBParams, _circumballs, bdb_normals
from workers.errors import ParameterError, ShapeError

UP = np.array([0.0, 0.0, 1.0])


def thesis_plane(seed, *, n_plane=900, n_clutter=300, sd=0.05, clutter="gaussian"):
    """Table 3-1 setting: plane z = 0 over a 10 x 10 square, noise ``sd`` along z,
    clutter of variance 3 (a 3-D Gaussian around the plane's centre, or spread
    over the square with Gaussian heights)."""
    rng = np.random.default_rng(seed)
    plane = np.c_[rng.uniform(0, 10, (n_plane, 2)), rng.normal(0, sd, n_plane)]
    if clutter == "gaussian":
        extra = rng.normal([5.0, 5.0, 0.0], np.sqrt(3.0), (n_clutter, 3))
    else:  # "box"
        extra = np.c_[rng.uniform(0, 10, (n_clutter, 2)), rng.normal(0, np.sqrt(3.0), n_clutter)]
    return np.r_[plane, extra]


def mse(normals, truth):
    """Thesis 3.3.3: mean of |n - n_true|^2, both oriented to n_z >= 0."""
    a = np.where(normals[:, 2:3] < 0, -normals, normals)
    b = np.broadcast_to(np.where(truth[..., 2:3] < 0, -truth, truth), a.shape)
    return float(np.mean(np.sum((a - b) ** 2, axis=1)))


def check_result(r, n):
    assert isinstance(r, BDBNormals)
    assert r.normals.shape == (n, 3) and r.normals.dtype == np.float64
    assert r.valid.shape == (n,) and r.valid.dtype == bool
    assert r.pole_radius.shape == (n,)
    assert np.all(np.isnan(r.normals[~r.valid]))
    assert np.all(np.isnan(r.pole_radius[~r.valid]))
    assert np.all(np.isfinite(r.normals[r.valid]))
    assert np.all(r.pole_radius[r.valid] > 0)
    np.testing.assert_allclose(np.linalg.norm(r.normals[r.valid], axis=1), 1.0, rtol=1e-12)


# --- table 3-1 -----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("n_clutter", "clutter", "max_mse", "min_valid"),
    [
        (0, "gaussian", 0.12, 0.95),
        (300, "gaussian", 0.35, 0.6),
        (600, "gaussian", 0.45, 0.5),
        (900, "gaussian", 0.5, 0.4),
        (300, "box", 0.45, 0.55),
    ],
)
def test_thesis_plane_mse(n_clutter, clutter, max_mse, min_valid):
    values, fracs = [], []
    for seed in range(3):
        xyz = thesis_plane(seed, n_clutter=n_clutter, clutter=clutter)
        r = bdb_normals(xyz)
        check_result(r, xyz.shape[0])
        v = r.valid[:900]
        values.append(mse(r.normals[:900][v], UP))
        fracs.append(v.mean())
    print(
        f"\nBDB table 3-1 plane 900 pts sd 0.05 + {n_clutter} {clutter} clutter (var 3): "
        f"MSE {np.mean(values):.4f} (seeds {', '.join(f'{m:.4f}' for m in values)}), "
        f"plane points with a normal {np.mean(fracs):.1%}  [thesis BDB 0.0714, TLS 3.43e-5]"
    )
    assert np.all(np.isfinite(values))
    assert np.mean(values) < max_mse
    assert np.min(fracs) > min_valid


def test_tilted_plane_normal_and_orientation():
    rng = np.random.default_rng(7)
    nt = np.array([0.3, -0.4, 0.8])
    nt /= np.linalg.norm(nt)
    xyz = tilted_plane(nt, 900, extent=5, noise=0.05, rng=rng) + [10, 20, 3]
    up = bdb_normals(xyz)
    m = mse(up.normals[up.valid], nt)
    print(
        f"\nBDB tilted plane 900 pts sd 0.05, no clutter: MSE {m:.4f}, valid {up.valid.mean():.1%}"
    )
    assert up.valid.mean() > 0.95 and m < 0.12
    assert np.all(up.normals[up.valid, 2] >= 0)
    raw = bdb_normals(xyz, orient="none")
    np.testing.assert_array_equal(raw.valid, up.valid)
    # "none" keeps the pole side: both signs occur, and equal "up" up to sign
    s = np.sign(raw.normals[raw.valid] @ nt)
    assert (s > 0).any() and (s < 0).any()
    np.testing.assert_allclose(
        np.abs(np.einsum("ij,ij->i", raw.normals[raw.valid], up.normals[up.valid])), 1.0
    )


# --- noiseless surfaces --------------------------------------------------------------


def test_sphere_normals_are_radial():
    rng = np.random.default_rng(1)
    p = rng.normal(size=(2000, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    r = bdb_normals(p * 3.0 + [1, 2, 3], orient="none")
    check_result(r, 2000)
    assert r.valid.mean() > 0.98
    # the outer Voronoi cells are unbounded: the pole is the inner one, near the centre
    cos = np.einsum("ij,ij->i", r.normals[r.valid], -p[r.valid])
    assert np.mean(cos > np.cos(np.radians(10))) > 0.95
    # the polar balls of a sphere are (nearly) the sphere itself
    assert np.median(r.pole_radius[r.valid]) == pytest.approx(3.0, rel=0.05)
    up = bdb_normals(p, orient="up")
    truth = np.where(p[:, 2:3] < 0, -p, p)
    cos_up = np.einsum("ij,ij->i", up.normals[up.valid], truth[up.valid])
    assert np.mean(cos_up > np.cos(np.radians(10))) > 0.95


def test_cube_faces():
    rng = np.random.default_rng(2)
    pts, truth = [], []
    for ax in range(3):
        for s in (-1.0, 1.0):
            q = rng.uniform(-1, 1, (400, 3))
            q[:, ax] = s
            e = np.zeros((400, 3))
            e[:, ax] = s
            pts.append(q)
            truth.append(e)
    xyz, nt = np.concatenate(pts), np.concatenate(truth)
    r = bdb_normals(xyz, orient="none")
    check_result(r, xyz.shape[0])
    central = (np.abs(xyz) < 0.6).sum(axis=1) == 2  # away from the cube's edges
    ok = r.valid & central
    assert ok.sum() > 0.9 * central.sum()
    cos = np.einsum("ij,ij->i", r.normals[ok], -nt[ok])  # the pole is inside the cube
    assert np.mean(cos > np.cos(np.radians(20))) > 0.95
    assert r.valid.mean() > 0.75


# --- against a direct implementation ------------------------------------------------


def test_circumballs_are_empty_and_circumscribed():
    rng = np.random.default_rng(4)
    pts = rng.normal(size=(300, 3))
    tri = Delaunay(pts)
    c, rad = _circumballs(pts, tri.simplices.astype(np.int64))
    d = np.linalg.norm(pts[tri.simplices] - c[:, None, :], axis=2)
    np.testing.assert_allclose(d, np.broadcast_to(rad[:, None], d.shape), rtol=1e-8)
    # Delaunay property: no point strictly inside any ball
    nearest, _ = cKDTree(pts).query(c)
    assert np.all(nearest >= rad * (1 - 1e-8))


def test_matches_loop_reference():
    rng = np.random.default_rng(5)
    xyz = np.r_[thesis_plane(11, n_plane=150, n_clutter=40), rng.normal(size=(20, 3))]
    prm = BDBParams(k=5, c=2.5)
    r = bdb_normals(xyz, params=prm, orient="none")
    pts = xyz - 0.5 * (xyz.min(0) + xyz.max(0))
    tri = Delaunay(pts)
    dist, _ = cKDTree(pts).query(pts, k=prm.k + 1)
    lam = dist[:, 1:].mean(axis=1)
    for i in range(len(pts)):  # reference: a plain loop, with lstsq circumcentres
        best, best_c = -1.0, None
        for s in tri.simplices[(tri.simplices == i).any(axis=1)]:
            v = pts[s]
            a = 2 * (v[1:] - v[0])
            b = (v[1:] ** 2).sum(1) - (v[0] ** 2).sum()
            cc = np.linalg.solve(a, b)
            rr = np.linalg.norm(cc - v[0])
            if rr > best:
                best, best_c = rr, cc
        if best > prm.c * lam[i]:
            assert r.valid[i]
            assert r.pole_radius[i] == pytest.approx(best, rel=1e-6)
            n = (best_c - pts[i]) / np.linalg.norm(best_c - pts[i])
            np.testing.assert_allclose(r.normals[i], n, atol=1e-6)
        else:
            assert not r.valid[i]
    assert 0.2 < r.valid.mean() < 1.0  # the comparison exercised both branches


def test_pole_radius_exceeds_c_lambda():
    xyz = thesis_plane(3)
    for c in (1.0, 2.5, 5.0):
        r = bdb_normals(xyz, params=BDBParams(c=c))
        dist, _ = cKDTree(xyz).query(xyz, k=6)
        lam = dist[:, 1:].mean(axis=1)
        assert np.all(r.pole_radius[r.valid] > c * lam[r.valid])
    # a larger c can only remove normals
    v = [bdb_normals(xyz, params=BDBParams(c=c)).valid for c in (1.0, 2.5, 5.0)]
    assert np.all(v[1] <= v[0]) and np.all(v[2] <= v[1]) and v[0].sum() > v[2].sum()


def test_duplicates_share_their_twins_normal():
    rng = np.random.default_rng(6)
    p = rng.normal(size=(500, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    r = bdb_normals(np.r_[p, p[:50]])
    check_result(r, 550)
    base = bdb_normals(p)
    both = r.valid[500:] & r.valid[:50]
    assert both.mean() > 0.9
    np.testing.assert_allclose(r.normals[500:][both], r.normals[:50][both])
    np.testing.assert_allclose(r.normals[50:500], base.normals[50:500], atol=1e-9)


def test_large_coordinates_translation_invariant():
    xyz = thesis_plane(8)
    a = bdb_normals(xyz)
    b = bdb_normals(xyz + [322_000.0, 5_812_000.0, 95.0])
    same = (a.valid == b.valid) & np.all(
        np.isclose(a.normals, b.normals, atol=1e-6) | (np.isnan(a.normals) & np.isnan(b.normals)),
        axis=1,
    )
    assert same.mean() > 0.99


# --- degenerate inputs ----------------------------------------------------------------


@pytest.mark.parametrize(
    "xyz",
    [
        np.zeros((0, 3)),
        np.array([[1.0, 2.0, 3.0]]),
        np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 1]]),
        np.full((20, 3), 7.5),  # all identical
        np.c_[np.random.default_rng(0).uniform(0, 10, (100, 2)), np.zeros(100)],  # z = 0
        np.c_[np.mgrid[0:10, 0:10].reshape(2, -1).T.astype(float), np.full(100, 2.0)],  # grid
        np.outer(np.linspace(0, 1, 30), [1.0, 2.0, 3.0]),  # collinear
        np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]]),  # 4 coplanar
    ],
    ids=["empty", "one", "three", "identical", "coplanar", "coplanar-grid", "collinear", "4flat"],
)
def test_degenerate_inputs_have_no_normal(xyz):
    r = bdb_normals(xyz)
    check_result(r, xyz.shape[0])
    assert not r.valid.any()


def test_tilted_exactly_coplanar_points_have_no_normal():
    rng = np.random.default_rng(9)
    uv = rng.uniform(-1, 1, (200, 2))
    xyz = uv[:, :1] * [1.0, 0.0, 1.0] + uv[:, 1:] * [0.0, 1.0, 0.0]  # plane x = z
    r = bdb_normals(xyz)
    check_result(r, 200)
    # rounding leaves the points within ~1e-16 of the plane: either Qhull
    # rejects them, or every ball is a degenerate one and is discarded
    assert r.valid.mean() < 0.05


def test_single_tetrahedron():
    xyz = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    r = bdb_normals(xyz, params=BDBParams(k=3, c=0.5), orient="none")
    assert r.valid.all()
    centre = np.array([0.5, 0.5, 0.5])
    np.testing.assert_allclose(r.pole_radius, np.sqrt(0.75))
    expect = (centre - xyz) / np.linalg.norm(centre - xyz, axis=1, keepdims=True)
    np.testing.assert_allclose(r.normals, expect)
    assert not bdb_normals(xyz).valid.any()  # c = 2.5: the ball is not big


# --- parameters, errors -------------------------------------------------------------


def test_params_round_trip_and_defaults():
    p = BDBParams()
    assert (p.k, p.c, p.max_radius_factor) == (5, 2.5, 100.0)
    d = p.to_dict()
    assert d == {"k": 5, "c": 2.5, "max_radius_factor": 100.0}
    assert BDBParams.from_dict(d) == p
    q = BDBParams(k=np.int64(8), c=3)
    assert BDBParams.from_dict(q.to_dict()) == q and isinstance(q.k, int) and q.c == 3.0
    assert BDBParams.from_dict({"c": 1.5}) == BDBParams(c=1.5)
    with pytest.raises(ParameterError, match="unknown"):
        BDBParams.from_dict({"k": 5, "kk": 1})
    with pytest.raises(AttributeError):
        p.k = 3  # type: ignore[misc]
    decl = BDBParams.declarations()
    assert [x.name for x in decl] == ["k", "c", "max_radius_factor"]
    assert all(x.section == "bdb" and x.source and x.doc for x in decl)


@pytest.mark.parametrize(
    ("kw", "field"),
    [
        ({"k": 0}, "k"),
        ({"k": -3}, "k"),
        ({"k": 2.5}, "k"),
        ({"k": True}, "k"),
        ({"c": 0.0}, "c"),
        ({"c": -1.0}, "c"),
        ({"c": float("nan")}, "c"),
        ({"c": float("inf")}, "c"),
        ({"c": "2.5"}, "c"),
        ({"max_radius_factor": 0}, "max_radius_factor"),
    ],
)
def test_params_validation(kw, field):
    with pytest.raises(ParameterError, match=field):
        BDBParams(**kw)


def test_bad_arguments():
    xyz = thesis_plane(0, n_plane=50, n_clutter=10)
    with pytest.raises(ParameterError, match="orient"):
        bdb_normals(xyz, orient="down")
    with pytest.raises(ParameterError, match="params"):
        bdb_normals(xyz, params={"k": 5})  # type: ignore[arg-type]
    for bad in (np.zeros((4, 2)), np.zeros(3), np.array([[0.0, np.nan, 1.0]] * 5)):
        with pytest.raises(ShapeError):
            bdb_normals(bad)


# --- properties -----------------------------------------------------------------------


@given(
    arrays(
        np.float64,
        st.tuples(st.integers(0, 60), st.just(3)),
        elements=st.floats(-50, 50, allow_nan=False, width=32),
    ),
    st.integers(1, 8),
    st.floats(0.1, 5.0),
)
@settings(max_examples=40, deadline=None)
def test_property_shapes_unit_up(xyz, k, c):
    r = bdb_normals(xyz, params=BDBParams(k=k, c=c))
    check_result(r, xyz.shape[0])
    assert np.all(r.normals[r.valid, 2] >= 0)


@given(st.integers(0, 2**32 - 1), st.integers(5, 200))
@settings(max_examples=15, deadline=None)
def test_property_random_clouds(seed, n):
    rng = np.random.default_rng(seed)
    xyz = rng.normal(size=(n, 3)) * rng.uniform(0.01, 100, 3)
    r = bdb_normals(xyz)
    check_result(r, n)
    assert np.all(r.normals[r.valid, 2] >= 0)


def test_deterministic_and_permutation_equivariant():
    xyz = thesis_plane(10)
    a, b = bdb_normals(xyz), bdb_normals(xyz.copy())
    np.testing.assert_array_equal(a.valid, b.valid)
    np.testing.assert_array_equal(a.normals, b.normals)
    np.testing.assert_array_equal(a.pole_radius, b.pole_radius)
    perm = np.random.default_rng(0).permutation(xyz.shape[0])
    c = bdb_normals(xyz[perm])
    np.testing.assert_array_equal(c.valid, a.valid[perm])
    np.testing.assert_allclose(c.normals, a.normals[perm], atol=1e-9)
