import dataclasses
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import workers.spin_images as spin_mod
from workers.errors import ParameterError, ShapeError
from workers.neighbours import Neighbourhoods, knn, radius_neighbourhoods
from workers.spin_images import SpinImageParams, spin_image_names, spin_images


def reference(xyz, normals, nb, params, centres=None):
    """Loop over points with np.histogram2d: an independent implementation."""
    base = xyz if centres is None else centres
    out = np.zeros((base.shape[0], params.alpha_bins * params.beta_bins))
    for i in range(base.shape[0]):
        n = np.asarray(normals[i], dtype=float)
        r = nb.radius[i] if params.support is None else params.support
        if not np.all(np.isfinite(n)) or np.linalg.norm(n) == 0 or r <= 0:
            continue
        n = n / np.linalg.norm(n)
        nbr = nb.indices[nb.indptr[i] : nb.indptr[i + 1]]
        if centres is None:
            nbr = nbr[nbr != i]
        d = xyz[nbr] - base[i]
        beta = d @ n
        alpha = np.sqrt(np.maximum((d * d).sum(1) - beta**2, 0))
        a_edges = r * np.arange(params.alpha_bins + 1) / params.alpha_bins
        b_edges = r * (2 * np.arange(params.beta_bins + 1) / params.beta_bins - 1)  # 0 exact
        h, _, _ = np.histogram2d(alpha, beta, bins=[a_edges, b_edges])
        out[i] = h.ravel()
        if params.normalise and out[i].sum() > 0:
            out[i] /= out[i].sum()
    return out


def rotation(rng):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def about_axis(axis, angle):
    """Rodrigues rotation matrix about a unit axis."""
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def one_row(n_points, neighbours, radius):
    """Neighbourhoods where point 0 has ``neighbours`` and every other row is empty."""
    indptr = np.r_[0, np.full(n_points, len(neighbours))].astype(np.int64)
    rad = np.zeros(n_points)
    rad[0] = radius
    return Neighbourhoods(indptr, np.asarray(neighbours, dtype=np.int64), rad)


def clutter(rng, n=400):
    return rng.uniform(-1, 1, size=(n, 3))


# --- hand-built -------------------------------------------------------------------------------


HAND = np.array(
    [
        [0.0, 0.0, 0.0],  # p (skipped)
        [0.25, 0.0, -1.5],  # alpha .25 -> a0, beta -1.5 -> b0
        [0.0, 0.75, 0.5],  # alpha .75 -> a1, beta .5 -> b2
        [-1.2, 0.0, 1.9],  # alpha 1.2 -> a2, beta 1.9 -> b3
        [1.0, 1.0, -0.2],  # alpha 1.41 -> a2, beta -.2 -> b1
        [0.0, -1.2, -0.7],  # alpha 1.2 -> a2, beta -.7 -> b1
        [2.0, 0.0, 0.3],  # alpha = R (edge, kept) -> a3, beta .3 -> b2
        [0.0, 0.0, 2.0],  # beta = R (edge, kept) -> a0, b3
        [0.0, 0.0, -2.0],  # beta = -R -> a0, b0
        [2.5, 0.0, 0.0],  # alpha > R: dropped
        [0.0, 0.0, -2.1],  # beta < -R: dropped
        [1.5, 1.5, 0.0],  # alpha 2.12 > R: dropped
    ]
)
HAND_EXPECTED = {(0, 0): 2, (1, 2): 1, (2, 3): 1, (2, 1): 2, (3, 2): 1, (0, 3): 1}


def hand_image(xyz, normal, params):
    nb = one_row(len(xyz), np.arange(len(xyz)), radius=2.0)
    normals = np.full((len(xyz), 3), np.nan)
    normals[0] = normal
    return spin_images(xyz, normals, neighbourhoods=nb, params=params)


@pytest.mark.parametrize("support", [2.0, None])
def test_hand_built_bins(support):
    params = SpinImageParams(alpha_bins=4, beta_bins=4, support=support, normalise=False)
    img = hand_image(HAND, [0, 0, 1], params)
    assert img.shape == (len(HAND), 16) and img.dtype == np.float32
    expected = np.zeros((4, 4))
    for (a, b), c in HAND_EXPECTED.items():
        expected[a, b] = c
    np.testing.assert_array_equal(img[0].reshape(4, 4), expected)
    assert not img[1:].any()  # empty rows (and NaN normals) give zeros
    np.testing.assert_allclose(
        img[0], reference(HAND, [[0, 0, 1]] * 12, one_row(12, range(12), 2.0), params)[0]
    )
    names = spin_image_names(params)
    assert img[0, names.index("spin_a2_b1")] == 2 and img[0, names.index("spin_a1_b2")] == 1

    norm = hand_image(HAND, [0, 0, 1], dataclasses.replace(params, normalise=True))
    np.testing.assert_allclose(norm[0], expected.ravel() / 8, rtol=1e-6)


def test_hand_built_rigid_motion_and_normal_length():
    """Any rotation + translation of points and normal together, and any normal length."""
    params = SpinImageParams(alpha_bins=4, beta_bins=4, support=2.0, normalise=False)
    want = hand_image(HAND, [0, 0, 1], params)[0]
    rng = np.random.default_rng(3)
    for _ in range(5):
        rot = rotation(rng)
        moved = HAND @ rot.T + rng.uniform(-1e3, 1e3, 3)
        got = hand_image(moved, rot @ [0, 0, 7.5], params)[0]
        np.testing.assert_array_equal(got, want)


# --- planes, edges, clutter ------------------------------------------------------------------


def plane(rng, n=2000, size=10.0):
    """Random points on a randomly oriented plane through the origin, and its normal."""
    rot = rotation(rng)
    pts = np.c_[rng.uniform(-size / 2, size / 2, (n, 2)), np.zeros(n)]
    return pts @ rot.T, rot[:, 2]


@pytest.mark.parametrize("beta_bins", [5, 4, 1])
def test_plane_mass_in_middle_rows(beta_bins):
    rng = np.random.default_rng(0)
    xyz, n = plane(rng)
    nb = knn(xyz, k=16)
    params = SpinImageParams(alpha_bins=5, beta_bins=beta_bins)
    img = spin_images(xyz, np.tile(n, (len(xyz), 1)), neighbourhoods=nb, params=params)
    img = img.reshape(len(xyz), 5, beta_bins)
    # beta = 0: the middle bin (odd count) or the two either side of it (even count)
    middle = [beta_bins // 2] if beta_bins % 2 else [beta_bins // 2 - 1, beta_bins // 2]
    np.testing.assert_allclose(img[:, :, middle].sum(axis=(1, 2)), 1.0, rtol=1e-5)
    # more mass farther out from the normal line: the annuli grow with alpha
    mean = img.sum(axis=2).mean(axis=0)
    assert np.all(np.diff(mean) > 0)


def test_rotation_about_the_normal_leaves_the_image_unchanged():
    rng = np.random.default_rng(1)
    xyz = clutter(rng)
    normals = rng.normal(size=xyz.shape)
    nb = knn(xyz, k=30)
    params = SpinImageParams(alpha_bins=6, beta_bins=5, normalise=False)
    want = spin_images(xyz, normals, neighbourhoods=nb, params=params)
    for i in [0, 17, 123]:
        axis = normals[i] / np.linalg.norm(normals[i])
        for angle in [0.3, 2.0, -1.1]:
            rot = about_axis(axis, angle)
            moved = (xyz - xyz[i]) @ rot.T + xyz[i]
            got = spin_images(moved, normals, neighbourhoods=nb, params=params)
            np.testing.assert_array_equal(got[i], want[i])
    # a rotation about another axis does change the image of clutter
    other = spin_images(
        (xyz - xyz[0]) @ about_axis(np.array([1.0, 0, 0]), 1.0).T + xyz[0],
        normals,
        neighbourhoods=nb,
        params=params,
    )
    assert not np.array_equal(other[0], want[0])


def test_edge_and_clutter_spread_over_beta():
    rng = np.random.default_rng(2)
    # floor z = 0 (x > 0) meets wall x = 0 (z > 0); edge point at the origin
    g = rng.uniform(0, 2, (600, 2))
    floor = np.c_[g[:300, 0], g[:300, 1] - 1, np.zeros(300)]
    wall = np.c_[np.zeros(300), g[300:, 1] - 1, g[300:, 0]]
    xyz = np.r_[[[0.0, 0.0, 0.0]], floor, wall]
    normals = np.tile([1.0, 0.0, 1.0], (len(xyz), 1))  # bisector of the corner
    nb = knn(xyz, k=40)
    params = SpinImageParams()
    edge = spin_images(xyz, normals, neighbourhoods=nb, params=params)[0].reshape(5, 5)
    rows = edge.sum(axis=0)
    assert (rows > 0).sum() >= 3 and rows[2] < 0.5
    assert rows[:2].sum() < 1e-6  # both faces lie in front of the bisector

    xyz = clutter(rng, 2000)
    nb = knn(xyz, k=60)
    img = spin_images(xyz, rng.normal(size=xyz.shape), neighbourhoods=nb, params=params)
    rows = img.reshape(-1, 5, 5).sum(axis=1)
    assert np.median((rows > 0).sum(axis=1)) >= 4
    assert rows[:, 2].mean() < 0.5


def test_flipping_the_normal_mirrors_beta():
    rng = np.random.default_rng(4)
    xyz = clutter(rng)
    normals = rng.normal(size=xyz.shape)
    nb = knn(xyz, k=25)
    for beta_bins in (5, 6):
        params = SpinImageParams(alpha_bins=3, beta_bins=beta_bins, normalise=False)
        up = spin_images(xyz, normals, neighbourhoods=nb, params=params)
        down = spin_images(xyz, -normals, neighbourhoods=nb, params=params)
        up, down = up.reshape(-1, 3, beta_bins), down.reshape(-1, 3, beta_bins)
        np.testing.assert_array_equal(down, up[:, :, ::-1])


# --- degenerate input ------------------------------------------------------------------------


def test_degenerate_neighbourhoods_give_zeros():
    xyz = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 5, 5]])
    normals = np.tile([0.0, 0, 1], (4, 1))
    # row 0: nobody; row 1: only itself; row 2: itself + point 0; row 3: radius 0
    nb = Neighbourhoods(
        np.array([0, 0, 1, 3, 5]), np.array([1, 2, 0, 3, 0]), np.array([0, 0, 1.0, 0])
    )
    img = spin_images(xyz, normals, neighbourhoods=nb)
    assert np.isfinite(img).all()
    assert not img[[0, 1, 3]].any()
    np.testing.assert_allclose(img[2].sum(), 1.0)
    assert img[2].reshape(5, 5)[4, 2] == 1.0  # alpha = 1 = R: last alpha bin, beta 0

    # with a fixed support the radius-0 row gets its (far) neighbour dropped: still zeros
    img = spin_images(xyz, normals, neighbourhoods=nb, params=SpinImageParams(support=1.0))
    assert not img[[0, 1, 3]].any()


def test_duplicate_points():
    same = np.zeros((6, 3))
    nb = knn(same, k=6)
    assert not nb.radius.any()
    img = spin_images(same, np.tile([0.0, 0, 1], (6, 1)), neighbourhoods=nb)
    assert img.shape == (6, 25) and not img.any() and np.isfinite(img).all()

    # duplicates beside other points: counted at alpha = 0, beta = 0
    xyz = np.array([[0.0, 0, 0], [0, 0, 0], [0.5, 0, 0], [1, 0, 0]])
    nb = knn(xyz, k=4)
    params = SpinImageParams(normalise=False)
    img = spin_images(xyz, np.tile([0.0, 0, 1], (4, 1)), neighbourhoods=nb, params=params)
    np.testing.assert_array_equal(img[:2].reshape(2, 5, 5)[:, 0, 2], [1, 1])
    assert img[0].sum() == 3 and np.isfinite(img).all()


@pytest.mark.parametrize("bad", [[np.nan, 0, 1], [np.nan] * 3, [0, 0, 0], [np.inf, 0, 0]])
def test_missing_normal_gives_zeros(bad):
    rng = np.random.default_rng(5)
    xyz = clutter(rng, 50)
    normals = rng.normal(size=xyz.shape)
    nb = knn(xyz, k=10)
    want = spin_images(xyz, normals, neighbourhoods=nb)
    normals[7] = bad
    with np.errstate(all="raise"):
        got = spin_images(xyz, normals, neighbourhoods=nb)
    assert not got[7].any() and np.isfinite(got).all()
    np.testing.assert_array_equal(np.delete(got, 7, 0), np.delete(want, 7, 0))


def test_empty_input():
    nb = knn(np.zeros((0, 3)), k=5)
    img = spin_images(np.zeros((0, 3)), np.zeros((0, 3)), neighbourhoods=nb)
    assert img.shape == (0, 25) and img.dtype == np.float32


def test_tiny_support_far_points_are_quiet():
    xyz = np.array([[0.0, 0, 0], [1e6, 0, 0], [0, 1e-300, 0]])
    nb = one_row(3, [0, 1, 2], radius=1e-300)
    with np.errstate(all="raise"):
        img = spin_images(xyz, np.tile([0.0, 0, 1], (3, 1)), neighbourhoods=nb)
    assert np.isfinite(img).all() and img[0].sum() == pytest.approx(1.0)


# --- density invariance ----------------------------------------------------------------------


def test_huge_and_tiny_normals_are_directions():
    rng = np.random.default_rng(5)
    xyz = clutter(rng, 50)
    nb = knn(xyz, k=10)
    normals = np.tile([1.0, 1.0, 0.0], (50, 1))
    want = spin_images(xyz, normals, neighbourhoods=nb)
    for s in (1e308, 1e-310):
        with np.errstate(all="raise"):
            got = spin_images(xyz, normals * s, neighbourhoods=nb)
        np.testing.assert_array_equal(got, want)


def in_plane(pts2, rot):
    return np.c_[pts2, np.zeros(len(pts2))] @ rot.T


def test_density_invariance_on_a_grid():
    """Every other row and column of a grid (1/4 of the points): nearly the same images."""
    rng = np.random.default_rng(6)
    rot = rotation(rng)
    h, support = 0.05, 0.6  # dense spacing, metres: ~450 points in the support, sparse ~110
    i, j = np.meshgrid(np.arange(100), np.arange(100), indexing="ij")
    g = np.c_[i.ravel(), j.ravel()] * h - 99 * h / 2
    sub = (i.ravel() % 2 == 0) & (j.ravel() % 2 == 0)
    dense, sparse = in_plane(g, rot), in_plane(g[sub], rot)
    inner = sub & (np.abs(g).max(axis=1) < 99 * h / 2 - support - 0.05)
    centres = in_plane(g[inner], rot)  # images of the same points from both clouds
    normals = np.tile(rot[:, 2], (len(centres), 1))
    params = SpinImageParams(support=support)
    images = {}
    for name, cloud, k in (("dense", dense, 600), ("sparse", sparse, 160)):
        nb = knn(cloud, k=k, query=centres)
        for p in (params, dataclasses.replace(params, normalise=False)):
            images[name, p.normalise] = spin_images(
                cloud, normals, neighbourhoods=nb, params=p, centres=centres
            )
    analytic = np.zeros((5, 5))  # area of each annulus, (2i + 1) / 25, all at beta = 0
    analytic[:, 2] = (2 * np.arange(5) + 1) / 25
    dense_img, sparse_img = images["dense", True], images["sparse", True]
    assert np.abs(dense_img - sparse_img).sum(axis=1).max() < 0.2  # L1, of at most 2
    assert np.abs(dense_img - analytic.ravel()).sum(axis=1).max() < 0.15
    assert np.abs(sparse_img - analytic.ravel()).sum(axis=1).max() < 0.15
    ratio = images["dense", False].sum(axis=1) / images["sparse", False].sum(axis=1)
    np.testing.assert_allclose(ratio, 4.0, rtol=0.1)  # the raw counts are not invariant


def test_density_invariance_on_random_planes():
    """Random plane at 100 and at 25 points / m^2: the mean image is the analytic one."""
    rng = np.random.default_rng(7)
    rot = rotation(rng)
    g = rng.uniform(-5, 5, (10_000, 2))
    sub = rng.random(len(g)) < 0.25
    params = SpinImageParams(support=0.6)
    analytic = np.zeros((5, 5))  # area of each annulus, (2i + 1) / 25, all at beta = 0
    analytic[:, 2] = (2 * np.arange(5) + 1) / 25
    for pts2, k in ((g, 160), (g[sub], 50)):
        xyz = in_plane(pts2, rot)
        img = spin_images(
            xyz, np.tile(rot[:, 2], (len(xyz), 1)), neighbourhoods=knn(xyz, k=k), params=params
        )
        centre = np.abs(pts2).max(axis=1) < 4.0
        np.testing.assert_allclose(img[centre].mean(0).reshape(5, 5), analytic, atol=0.01)


# --- per-segment images, chunking, reference ------------------------------------------------


def test_centres_are_per_segment_images():
    rng = np.random.default_rng(7)
    xyz = clutter(rng, 300)
    centres = rng.uniform(-0.5, 0.5, (20, 3))
    normals = rng.normal(size=(20, 3))
    nb = knn(xyz, k=15, query=centres)
    params = SpinImageParams(alpha_bins=3, beta_bins=4, normalise=False)
    img = spin_images(xyz, normals, neighbourhoods=nb, params=params, centres=centres)
    np.testing.assert_array_equal(img, reference(xyz, normals, nb, params, centres=centres))
    assert (img.sum(axis=1) == 15).all()  # nothing skipped, the farthest point kept

    # centres = xyz: the point itself is then a neighbour at alpha = beta = 0
    normals = rng.normal(size=xyz.shape)
    nb = knn(xyz, k=8)
    params = SpinImageParams(alpha_bins=3, beta_bins=5, normalise=False)
    own = spin_images(xyz, normals, neighbourhoods=nb, params=params)
    seg = spin_images(xyz, normals, neighbourhoods=nb, params=params, centres=xyz)
    diff = (seg - own).reshape(-1, 3, 5)
    assert (diff[:, 0, 2] == 1).all() and diff.sum() == len(xyz)


def test_slices_of_entries_give_the_same_images(monkeypatch):
    rng = np.random.default_rng(8)
    xyz = clutter(rng, 500)
    normals = rng.normal(size=xyz.shape)
    normals[::7] = np.nan
    nb = radius_neighbourhoods(xyz, radius=rng.uniform(0.05, 0.4, 500))
    params = SpinImageParams(alpha_bins=4, beta_bins=3, normalise=False)
    whole = spin_images(xyz, normals, neighbourhoods=nb, params=params)
    for chunk in (1, 7, 1000):
        monkeypatch.setattr(spin_mod, "_CHUNK", chunk)
        np.testing.assert_array_equal(
            spin_images(xyz, normals, neighbourhoods=nb, params=params), whole
        )


@given(
    st.integers(0, 60),
    st.integers(1, 12),
    st.integers(1, 7),
    st.integers(1, 7),
    st.one_of(st.none(), st.floats(0.05, 3.0)),
    st.booleans(),
    st.integers(0, 2**31),
)
@settings(max_examples=60, deadline=None)
def test_random_clouds_match_the_reference(n, k, na, nb_, support, normalise, seed):
    rng = np.random.default_rng(seed)
    xyz = rng.normal(size=(n, 3)) * rng.uniform(0.1, 10)
    if n > 3:
        xyz[1] = xyz[0]  # a duplicate
    normals = rng.normal(size=(n, 3))
    normals[rng.random(n) < 0.1] = np.nan
    nbh = knn(xyz, k=k)
    params = SpinImageParams(alpha_bins=na, beta_bins=nb_, support=support, normalise=normalise)
    img = spin_images(xyz, normals, neighbourhoods=nbh, params=params)
    assert img.shape == (n, na * nb_) and img.dtype == np.float32
    assert np.isfinite(img).all() and (img >= 0).all()
    sums = img.sum(axis=1)
    if normalise:
        assert np.all(np.isclose(sums, 1, rtol=1e-5) | (sums == 0))
    else:
        others = np.bincount(
            nbh.owners(), weights=nbh.indices != nbh.owners(), minlength=n
        )  # entries besides the point itself (knn may return a duplicate instead of it)
        assert np.all(sums <= others) and np.all(sums == np.round(sums))
    np.testing.assert_allclose(img, reference(xyz, normals, nbh, params), rtol=1e-6, atol=1e-7)


# --- parameters and shapes -------------------------------------------------------------------


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("alpha_bins", 0),
        ("alpha_bins", 65),
        ("alpha_bins", 2.5),
        ("alpha_bins", True),
        ("beta_bins", -1),
        ("beta_bins", "5"),
        ("support", 0.0),
        ("support", -1.0),
        ("support", float("nan")),
        ("support", float("inf")),
        ("support", "1"),
        ("normalise", 1),
        ("normalise", None),
    ],
)
def test_parameter_validation(field, value):
    with pytest.raises(ParameterError, match=field):
        SpinImageParams(**{field: value})


def test_parameters_round_trip():
    p = SpinImageParams(alpha_bins=np.int64(3), beta_bins=64, support=2, normalise=False)
    assert type(p.alpha_bins) is int and p.support == 2.0 and type(p.support) is float
    d = p.to_dict()
    assert d == {"alpha_bins": 3, "beta_bins": 64, "support": 2.0, "normalise": False}
    assert SpinImageParams.from_dict(d) == p
    assert SpinImageParams.from_dict({}) == SpinImageParams()
    assert SpinImageParams.from_dict(SpinImageParams().to_dict()).support is None
    with pytest.raises(ParameterError, match="bins_alpha"):
        SpinImageParams.from_dict({"bins_alpha": 3})
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.alpha_bins = 4
    assert p.n_bins == 192
    decl = SpinImageParams.declarations()
    assert [x.name for x in decl] == ["alpha_bins", "beta_bins", "support", "normalise"]
    assert all(x.section == "spin_images" and x.source and x.doc for x in decl)


def test_names():
    names = spin_image_names(SpinImageParams(alpha_bins=2, beta_bins=3))
    assert names == [f"spin_a{a}_b{b}" for a in range(2) for b in range(3)]
    assert len(spin_image_names()) == 25 and len(set(spin_image_names())) == 25


def test_bad_shapes():
    xyz = np.zeros((4, 3))
    nb = knn(xyz + np.arange(4)[:, None], k=2)
    normals = np.tile([0.0, 0, 1], (4, 1))
    with pytest.raises(ShapeError, match="xyz"):
        spin_images(np.zeros((4, 2)), normals, neighbourhoods=nb)
    with pytest.raises(ShapeError, match="xyz"):
        spin_images(np.full((4, 3), np.nan), normals, neighbourhoods=nb)
    with pytest.raises(ShapeError, match="normals"):
        spin_images(xyz, normals[:3], neighbourhoods=nb)
    with pytest.raises(ShapeError, match="indptr"):
        spin_images(xyz[:3], normals[:3], neighbourhoods=nb)
    with pytest.raises(ShapeError, match="indices"):
        spin_images(
            xyz, normals, neighbourhoods=Neighbourhoods(nb.indptr, nb.indices + 3, nb.radius)
        )
    with pytest.raises(ShapeError, match="indptr"):
        spin_images(
            xyz, normals, neighbourhoods=Neighbourhoods(nb.indptr[::-1], nb.indices, nb.radius)
        )
    with pytest.raises(ShapeError, match="centres"):
        spin_images(xyz, normals, neighbourhoods=nb, centres=np.zeros((4, 2)))
    bad_r = Neighbourhoods(nb.indptr, nb.indices, np.full(4, np.nan))
    with pytest.raises(ShapeError, match="radius"):
        spin_images(xyz, normals, neighbourhoods=bad_r)
    # a fixed support does not read the radius
    spin_images(xyz, normals, neighbourhoods=bad_r, params=SpinImageParams(support=1.0))


# --- speed -----------------------------------------------------------------------------------


def test_speed_one_million_entries():
    rng = np.random.default_rng(9)
    xyz = rng.uniform(0, 100, (100_000, 3))
    normals = rng.normal(size=xyz.shape)
    nb = knn(xyz, k=10)
    assert nb.indices.shape[0] == 1_000_000
    spin_images(xyz, normals, neighbourhoods=nb)  # warm up
    best = np.inf
    for _ in range(3):
        t = time.perf_counter()
        img = spin_images(xyz, normals, neighbourhoods=nb)
        best = min(best, time.perf_counter() - t)
    print(f"spin_images: 100k points x 10 neighbours in {best * 1e3:.0f} ms")
    assert img.shape == (100_000, 25)
    assert best < 0.5
