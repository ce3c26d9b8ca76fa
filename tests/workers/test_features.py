import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from workers.errors import ParameterError, ShapeError
from workers.features import (
    PointFeatureParams,
    eigen_features,
    feature_matrix,
    local_ground,
    point_features,
    spatial_order,
)
from workers.neighbours import knn
from workers.spin_images import SpinImageParams, spin_image_names, spin_images


def _scene(rng, n=3000):
    plane = np.c_[rng.uniform(0, 20, (n, 2)), rng.normal(0, 0.01, n)]
    clutter = rng.normal([10, 10, 3], 1.5, (n // 3, 3))
    return np.r_[plane, clutter] + [500_000.0, 4_000_000.0, 50.0]


def test_pgeof_backend_matches_the_float64_reference():
    rng = np.random.default_rng(0)
    xyz = _scene(rng)
    nb = knn(xyz, k=16)
    a = eigen_features(xyz, neighbourhoods=nb, backend="pgeof")
    b = eigen_features(xyz, neighbourhoods=nb, backend="numpy")
    # the compiled float64 kernel: eigenvalues to about 1e-13 of l1
    np.testing.assert_allclose(a.eigenvalues, b.eigenvalues, rtol=1e-8, atol=1e-12)
    assert np.min(np.abs(np.einsum("ij,ij->i", a.normals, b.normals))) > 1 - 1e-9
    np.testing.assert_allclose(a.saliency, b.saliency, atol=1e-6)


def test_pgeof_knn_matches_scipy():
    rng = np.random.default_rng(1)
    xyz = rng.uniform(0, 10, (2000, 3)) + 1e5
    a, b = knn(xyz, k=8, backend="pgeof"), knn(xyz, k=8, backend="scipy")
    np.testing.assert_allclose(a.radius, b.radius, rtol=1e-4)
    same = np.mean(np.sort(a.indices.reshape(-1, 8), 1) == np.sort(b.indices.reshape(-1, 8), 1))
    assert same > 0.999


def test_point_features_orient_and_plane_saliency():
    rng = np.random.default_rng(2)
    xyz = _scene(rng)
    f = point_features(xyz)
    assert np.all(f.normals[:, 2] >= 0)
    inner = np.all(
        (xyz[:3000, :2] - [500_000, 4_000_000] > 1) & (xyz[:3000, :2] - [500_000, 4_000_000] < 19),
        1,
    )
    assert np.median(f.normals[:3000][inner, 2]) > 0.999
    s = f.saliency
    # plane points: surface-ness beats clutter-ness (eq 3-2); clutter: clutter-ness is larger
    assert np.mean(s[:3000][inner, 1] > s[:3000][inner, 0]) > 0.95
    assert np.median(s[3000:, 0]) > np.median(s[:3000, 0]) + 3


def test_local_ground_quantile():
    z = np.array([5.0, 1.0, 3.0, 10.0, 0.0, 2.0])
    g = np.array([0, 0, 0, 1, 1, 2])
    np.testing.assert_array_equal(local_ground(z, g, quantile=0.0), [1, 1, 1, 0, 0, 2])
    np.testing.assert_array_equal(local_ground(z, g, quantile=1.0), [5, 5, 5, 10, 10, 2])
    with pytest.raises(ParameterError):
        local_ground(z, g, quantile=2.0)


@given(
    st.integers(1, 40), st.sampled_from(["dup", "line", "few", "random"]), st.integers(0, 2**31)
)
@settings(max_examples=30, deadline=None)
def test_feature_matrix_is_finite_for_degenerate_neighbourhoods(n, kind, seed):
    rng = np.random.default_rng(seed)
    xyz = rng.normal(size=(n, 3))
    if kind == "dup":
        xyz[:] = xyz[0]
    elif kind == "line":
        xyz[:, 1:] = 0
    elif kind == "few":
        xyz = xyz[: min(n, 2)]
    for backend in ("pgeof", "numpy"):
        f = point_features(xyz, params=PointFeatureParams(k=16, backend=backend, k_max=0))
        nb = knn(xyz, k=16)
        sp = spin_images(xyz, f.normals, neighbourhoods=nb)
        mat, names = feature_matrix(
            features=f,
            height=xyz[:, 2] - xyz[:, 2].min(initial=0),
            nrgb=np.full((len(xyz), 3), 1 / 3),
            intensity=np.zeros(len(xyz)),
            spin=sp,
            spin_names=spin_image_names(SpinImageParams()),
        )
        assert mat.shape == (len(xyz), len(names)) and np.isfinite(mat).all()
        assert names[:3] == ["clutterness", "surfaceness", "curveness"] and "abs_nz" in names


def test_params_validation_and_round_trip():
    p = PointFeatureParams(k=20, k_max=0, backend="numpy", robust_iterations=3, orientation="mst")
    assert PointFeatureParams.from_dict(p.to_dict()) == p
    for bad in (
        dict(k=2),
        dict(backend="gpu"),
        dict(robust_iterations=-1),
        dict(orientation="down"),
    ):
        with pytest.raises(ParameterError):
            PointFeatureParams(**bad)
    with pytest.raises(ParameterError, match="robust_iterations > 0 needs"):
        point_features(np.zeros((5, 3)), params=PointFeatureParams(robust_iterations=2))
    decl = PointFeatureParams.declarations()
    assert [d.name for d in decl] == list(PointFeatureParams().to_dict())
    assert all(d.section == "features" and d.source and d.doc for d in decl)
    with pytest.raises(ParameterError, match=r"^\[features\] k = 2 is out of range; valid"):
        PointFeatureParams(k=2)


def test_adaptive_regions_grow_on_planes_and_shrink_in_clutter():
    rng = np.random.default_rng(5)
    xyz = _scene(rng, n=4000)
    p = PointFeatureParams(k=10, k_max=40, k_step=5)
    f = point_features(xyz, params=p)
    assert np.isfinite(f.saliency).all() and np.all(f.radius > 0)
    fixed = point_features(xyz, params=PointFeatureParams(k=10, k_max=0))
    # the search may only add neighbours: regions are at least the k = 10 ones
    assert np.all(f.radius >= fixed.radius - 1e-6)
    assert np.median(f.normals[:4000, 2]) > 0.999
    with pytest.raises(ParameterError, match="k_max"):
        PointFeatureParams(k=10, k_max=5)
    with pytest.raises(ParameterError, match='need backend = "pgeof"'):
        PointFeatureParams(k=10, k_max=20, backend="numpy")


def test_shuffled_input_gives_the_same_features_in_input_order():
    rng = np.random.default_rng(5)
    xyz = _scene(rng, n=9000)
    order = spatial_order(xyz)  # the scene is a plane then a blob: not coherent
    assert order is not None
    coherent = xyz[order]
    assert spatial_order(coherent) is None
    perm = rng.permutation(xyz.shape[0])
    shuffled = coherent[perm]
    assert spatial_order(shuffled) is not None
    p = PointFeatureParams(k=12, k_max=0)
    a = point_features(coherent, params=p)
    b = point_features(shuffled, params=p)
    np.testing.assert_allclose(b.eigenvalues, a.eigenvalues[perm], rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(b.radius, a.radius[perm], rtol=1e-6)
    np.testing.assert_allclose(np.abs(b.normals[:, 2]), np.abs(a.normals[perm, 2]), atol=1e-9)
    # too small, or not finite: left in place
    assert spatial_order(shuffled[:100]) is None
    bad = shuffled.copy()
    bad[17, 0] = np.nan
    assert spatial_order(bad) is None


def test_context_features_hand_built():
    from workers.features import context_features

    rng = np.random.default_rng(2)
    # a flat floor, a vertical wall 3 m high and a line (a wire) 5 m up
    floor = np.c_[rng.uniform(0, 10, (800, 2)), rng.normal(0, 0.005, 800)]
    wall = np.c_[rng.uniform(0, 10, 600), np.full(600, 12.0), rng.uniform(0, 3, 600)]
    wire = np.c_[np.linspace(0, 10, 200), np.full(200, 20.0), np.full(200, 5.0)]
    xyz = np.r_[floor, wall, wire] + [500_000.0, 4_000_000.0, 30.0]
    q = np.array([10, 805, 1500])  # a floor, a wall and a wire point
    x, names = context_features(xyz, q, scales=(10, 30), cells=(1.0,))
    assert x.shape == (3, len(names)) and x.dtype == np.float32 and np.isfinite(x).all()
    f = dict(zip(names, x.T, strict=True))
    assert f["pla_k30"][0] > 0.6 and f["sca_k30"][0] < 0.05  # the floor: planar
    assert f["abs_nz_k30"][0] > 0.99  # with its normal up
    assert f["pla_k30"][1] > 0.6 and f["abs_nz_k30"][1] < 0.05  # the wall: planar, n level
    assert f["lin_k30"][2] > 0.95  # the wire: linear
    # verticality: the floor and the horizontal wire have none; the wall has about
    # half its variance in z
    assert f["zshare_k30"][0] < 0.01 and f["zshare_k30"][2] < 1e-6
    assert f["vert_k30"][2] < 1e-6 and 0.2 < f["zshare_k30"][1] < 0.8
    assert f["zrange_c1"][1] > 2.5 and f["zrange_c1"][0] < 0.05
    np.testing.assert_allclose(f["zabove_c1"] + f["zbelow_c1"], f["zrange_c1"], atol=1e-4)
    # no query, few points, bad parameters
    assert context_features(xyz, np.zeros(0, np.int64))[0].shape == (0, len(names) + 12)
    assert np.isfinite(context_features(xyz[:2], np.array([0, 1]))[0]).all()
    with pytest.raises(ParameterError):
        context_features(xyz, q, scales=(2,))
    with pytest.raises(ParameterError):
        context_features(xyz, q, cells=(0.0,))
    with pytest.raises(ShapeError):
        context_features(xyz, np.array([len(xyz)]))


def test_context_features_with_given_neighbours_match_their_own_query():
    from workers.features import context_features

    rng = np.random.default_rng(6)
    xyz = rng.normal(size=(3000, 3)) * [10.0, 10.0, 2.0]
    q = rng.choice(3000, 300, replace=False)
    near = knn(xyz, k=40, query=xyz[q]).indices.reshape(300, 40)
    a, names = context_features(xyz, q, scales=(10, 40))
    b, names_b = context_features(xyz, q, scales=(10, 40), near=near)
    assert names == names_b
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
    with pytest.raises(ShapeError, match="near must have shape"):
        context_features(xyz, q, scales=(10, 40), near=near[:, :20])


def test_slab_features_hand_built():
    from workers.features import SLAB_LEVEL, context_features, slab_features

    # a wire (one level) and a facade of scan lines 0.3 m apart, in separate 1 m cells
    wire = np.c_[np.linspace(0.05, 0.95, 30), np.full(30, 0.5), np.full(30, 6.0)]
    zs = 5.0 + 0.3 * np.arange(8)  # 5.0 .. 7.1
    lines = np.c_[np.tile(np.linspace(3.05, 3.95, 10), 8), np.full(80, 0.5), np.repeat(zs, 10)]
    ground = np.c_[np.linspace(0.05, 3.95, 40), np.full(40, 0.5), np.zeros(40)]
    xyz = np.r_[wire, lines, ground]
    q = np.array([5, 30 + 3 * 10 + 4])  # a wire point; a point of the line at z = 5.9
    f = slab_features(xyz, q, 1.0, 1.0)
    assert f.shape == (2, 2)
    np.testing.assert_allclose(f[0], [0.0, 0.0], atol=1e-9)  # the wire alone, one level
    inside = zs[np.abs(zs - 5.9) <= 1.0]  # 5.0 .. 6.8 (the ground is 5.9 m below)
    np.testing.assert_allclose(f[1, 0], inside.std(), atol=1e-9)
    np.testing.assert_allclose(f[1, 1], 1 - np.mean(np.abs(inside - 5.9) <= SLAB_LEVEL))
    assert slab_features(xyz, np.zeros(0, np.int64), 1.0, 1.0).shape == (0, 2)
    x, names = context_features(
        xyz, q, scales=(), cells=(), slab_cells=(1.0,), slab_heights=(1.0,)
    )
    assert names == ["slabz_c1_h1", "slaboff_c1_h1"]
    np.testing.assert_allclose(x, f, atol=1e-6)
    with pytest.raises(ParameterError):
        context_features(xyz, q, slab_cells=(0.0,))


def test_spin_features_tell_a_line_from_a_plane():
    """Folded spin images (context_features ``spin_scales``): on a line every neighbour
    sits on the tangent plane at uniform alpha; on a plane the alpha shares grow as the
    annuli's areas (1 : 3 : 5 : 7); rows sum to 1 and do not depend on the density."""
    from workers.features import SPIN_ALPHA_BINS, SPIN_BETA_BINS, context_features

    rng = np.random.default_rng(3)

    def scene(step: float) -> tuple[np.ndarray, np.ndarray]:
        g = np.arange(-5, 5 + 1e-9, step) + step / 3  # no point exactly at the centre
        plane = np.c_[np.stack(np.meshgrid(g, g), -1).reshape(-1, 2), np.zeros(g.size**2)]
        t = np.arange(-5, 5, step / 20)
        line = np.c_[t, np.full_like(t, 30.0), np.full_like(t, 3.0)]
        xyz = np.r_[plane, line]
        centre = int(np.argmin(np.linalg.norm(plane[:, :2], axis=1)))
        return xyz, np.array([centre, plane.shape[0] + line.shape[0] // 2])

    xyz, q = scene(0.05)
    x, names = context_features(xyz, q, scales=(), cells=(), spin_scales=(256,))
    A, B = SPIN_ALPHA_BINS, SPIN_BETA_BINS
    assert names[: B + 1] == ["spin_k256_a0_b0", "spin_k256_a0_b1", "spin_k256_a0_b2",
                              "spin_k256_a1_b0"]  # fmt: skip
    img = x.reshape(2, A, B)
    np.testing.assert_allclose(img.sum(axis=(1, 2)), 1.0, atol=1e-6)
    np.testing.assert_allclose(img[:, :, 1:], 0.0, atol=1e-9)  # nothing off the plane
    np.testing.assert_allclose(img[0, :, 0], np.array([1, 3, 5, 7]) / 16, atol=0.02)
    np.testing.assert_allclose(img[1, :, 0], 0.25, atol=0.01)
    # a quarter of the density: the same images (the support is the k-NN radius)
    xyz2, q2 = scene(0.1)
    x2, _ = context_features(xyz2, q2, scales=(), cells=(), spin_scales=(256,))
    np.testing.assert_allclose(x2, x, atol=1e-6)
    # a scattered (volumetric) region puts mass off the tangent plane
    blob = rng.normal(size=(500, 3))
    xb, _ = context_features(blob, np.array([0]), scales=(30,), cells=(), spin_scales=(30,))
    assert xb[0, -A * B :].reshape(A, B)[:, 1:].sum() > 0.3
    with pytest.raises(ParameterError, match="spin_scales"):
        context_features(xyz, q, spin_scales=(2,))


def test_folded_spin_does_not_depend_on_the_normal_sign():
    from workers.features import _folded_spin
    from workers.neighbours import knn

    rng = np.random.default_rng(5)
    xyz = rng.normal(size=(300, 3)) * [3, 2, 0.5]
    nb = knn(xyz, k=25, query=xyz[:20])
    nrm = rng.normal(size=(20, 3))
    a = _folded_spin(xyz, xyz[:20], nb, nrm)
    b = _folded_spin(xyz, xyz[:20], nb, -nrm)
    np.testing.assert_allclose(a, b, atol=1e-7)
    np.testing.assert_allclose(a.sum(axis=1), 1.0, atol=1e-6)


@settings(max_examples=30, deadline=None)
@given(
    st.integers(1, 200),
    st.floats(0.2, 3.0),
    st.floats(0.1, 2.0),
    st.integers(0, 2**31),
)
def test_slab_features_match_brute_force(n, cell, h, seed):
    """Every slab is the points of the query's xy cell within h of its z (brute force),
    and bad inputs name what is wrong."""
    from workers.features import SLAB_LEVEL, slab_features

    rng = np.random.default_rng(seed)
    xyz = rng.uniform([0, 0, 0], [6, 6, 4], (n, 3))
    q = rng.integers(0, n, min(n, 20))
    f = slab_features(xyz, q, cell, h)
    c = np.floor((xyz[:, :2] - xyz[:, :2].min(axis=0)) / cell)
    for row, i in enumerate(q):
        same = (c == c[i]).all(axis=1)
        z = xyz[same, 2]
        slab = z[np.abs(z - xyz[i, 2]) <= h]
        # the spread comes from prefix sums of z and z^2: about 1e-7 m of cancellation
        np.testing.assert_allclose(f[row, 0], slab.std(), atol=1e-5)
        off = np.mean(np.abs(slab - xyz[i, 2]) > min(SLAB_LEVEL, h))
        np.testing.assert_allclose(f[row, 1], off, atol=1e-9)


def test_slab_features_bad_input():
    from workers.features import slab_features

    xyz = np.zeros((4, 3))
    with pytest.raises(ParameterError, match="cell=0.0"):
        slab_features(xyz, np.array([0]), 0.0, 1.0)
    with pytest.raises(ParameterError, match="half_height=nan"):
        slab_features(xyz, np.array([0]), 1.0, float("nan"))
    with pytest.raises(ShapeError, match=r"\(n, 3\)"):
        slab_features(xyz[:, :2], np.array([0]), 1.0, 1.0)
    with pytest.raises(ShapeError, match="query indices"):
        slab_features(xyz, np.array([4]), 1.0, 1.0)
