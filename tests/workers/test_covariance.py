import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from workers.covariance import csr_eigen, eigh3, region_covariance
from workers.errors import ShapeError
from workers.neighbours import Neighbourhoods, knn, radius_neighbourhoods


def test_hand_built_plane_and_line():
    g = np.stack(np.meshgrid(np.arange(5.0), np.arange(5.0)), -1).reshape(-1, 2)
    plane = np.c_[g, np.zeros(25)]
    rc = region_covariance(plane, neighbourhoods=knn(plane, k=25))
    l1, l2, l3 = rc.eigenvalues[12]
    assert (
        l3 == pytest.approx(0, abs=1e-12) and l1 == pytest.approx(l2) and l1 == pytest.approx(2.0)
    )
    assert abs(rc.normals[12, 2]) == pytest.approx(1.0)
    line = np.c_[np.arange(10.0), np.zeros(10), np.zeros(10)]
    rc = region_covariance(line, neighbourhoods=knn(line, k=10))
    assert rc.eigenvalues[0, 1] == pytest.approx(0, abs=1e-12)
    assert rc.eigenvalues[0, 0] == pytest.approx(np.var(np.arange(10.0)))


def test_large_coordinates_keep_precision():
    r = np.random.default_rng(0)
    p = np.c_[r.uniform(0, 1, (200, 2)), r.normal(0, 1e-3, 200)]
    far = p + [500_000.0, 4_000_000.0, 100.0]
    a = region_covariance(p, neighbourhoods=knn(p, k=20)).eigenvalues
    b = region_covariance(far, neighbourhoods=knn(far, k=20)).eigenvalues
    np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-12)


@given(st.integers(0, 60), st.integers(1, 20), st.integers(0, 2**31))
@settings(max_examples=40, deadline=None)
def test_matches_numpy_cov_for_fixed_and_ragged_regions(n, k, seed):
    r = np.random.default_rng(seed)
    xyz = r.normal(size=(n, 3))
    for nb in (knn(xyz, k=k), radius_neighbourhoods(xyz, radius=1.0) if n else knn(xyz, k=k)):
        rc = region_covariance(xyz, neighbourhoods=nb)
        assert rc.eigenvalues.shape == (n, 3) and np.isfinite(rc.eigenvalues).all()
        assert np.all(rc.eigenvalues[:, 0] >= rc.eigenvalues[:, 1] - 1e-12)
        assert np.all(rc.eigenvalues[:, 1] >= rc.eigenvalues[:, 2] - 1e-12)
        for i in range(min(n, 5)):
            members = xyz[nb.indices[nb.indptr[i] : nb.indptr[i + 1]]]
            c = np.cov(members.T, bias=True) if len(members) > 1 else np.zeros((3, 3))
            w = np.sort(np.linalg.eigvalsh(c))[::-1]
            np.testing.assert_allclose(rc.eigenvalues[i], np.clip(w, 0, None), atol=1e-9)


def test_degenerate_regions_are_finite():
    dup = np.zeros((10, 3))
    rc = region_covariance(dup, neighbourhoods=knn(dup, k=5))
    assert np.all(rc.eigenvalues == 0) and np.isfinite(rc.eigenvectors).all()
    one = np.array([[1.0, 2.0, 3.0]])
    rc = region_covariance(one, neighbourhoods=knn(one, k=16))
    assert rc.count.tolist() == [1] and np.all(rc.eigenvalues == 0)
    empty = Neighbourhoods(np.zeros(3, np.int64), np.zeros(0, np.int64), np.zeros(2))
    rc = region_covariance(np.ones((2, 3)), neighbourhoods=empty)
    assert rc.count.tolist() == [0, 0] and np.all(rc.eigenvalues == 0)


def test_eigh3_and_shape_errors():
    w, v = eigh3(np.diag([1.0, 3.0, 2.0])[None])
    np.testing.assert_allclose(w[0], [3, 2, 1])
    assert abs(v[0, 2, 2]) == pytest.approx(0) and abs(v[0, 0, 2]) == pytest.approx(1)
    with pytest.raises(ShapeError):
        eigh3(np.zeros((2, 3)))
    with pytest.raises(ShapeError):
        region_covariance(np.zeros((3, 2)), neighbourhoods=knn(np.zeros((3, 3)), k=2))


def _unit_dot(a, b):
    return np.abs(np.einsum("ij,ij->i", a, b))


@settings(max_examples=25, deadline=None)
@given(st.integers(3, 300), st.integers(2, 24), st.integers(0, 2**31 - 1), st.booleans())
def test_csr_eigen_matches_the_lapack_reference(n, k, seed, ragged):
    rng = np.random.default_rng(seed)
    # a noisy plane and a blob at UTM-like offsets: l3 << l1 for many regions
    xyz = rng.normal(0, 1, (n, 3)) * [5.0, 3.0, rng.choice([1e-3, 0.05, 1.0])]
    xyz += [500_000.0, 4_000_000.0, 50.0]
    if ragged:
        nb = radius_neighbourhoods(xyz, radius=float(rng.uniform(0.5, 4.0)))
    else:
        nb = knn(xyz, k=min(k, n))
    w, nrm, _, _ = csr_eigen(xyz, neighbourhoods=nb)
    ref = region_covariance(xyz, neighbourhoods=nb)
    scale = np.maximum(ref.eigenvalues[:, :1], 1e-300)
    assert np.all(np.abs(w - ref.eigenvalues) <= 1e-9 * scale + 1e-300)
    assert np.all(w[:, 0] >= w[:, 1]) and np.all(w[:, 1] >= w[:, 2]) and np.all(w >= 0)
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-12)
    # where l3 is well separated from l2 the normal is unique
    sep = ref.eigenvalues[:, 1] - ref.eigenvalues[:, 2] > 1e-6 * scale[:, 0]
    assert np.all(_unit_dot(nrm[sep], ref.normals[sep]) > 1 - 1e-9)


def test_csr_eigen_degenerate_regions():
    line = np.c_[np.arange(6.0), np.zeros(6), np.zeros(6)]
    same = np.full((4, 3), 7.0)
    lone = np.array([[100.0, 100.0, 100.0]])
    xyz = np.r_[line, same, lone]
    ptr = np.array([0, 6, 10, 11])
    regions = Neighbourhoods(ptr, np.r_[np.arange(6), np.arange(6, 10), [10]], np.zeros(3))
    # region per point: pad with empty regions so there is one per point
    indptr = np.r_[ptr, np.full(xyz.shape[0] - 3, 11)]
    nb = Neighbourhoods(indptr, regions.indices, np.zeros(xyz.shape[0]))
    w, nrm, _, _ = csr_eigen(xyz, neighbourhoods=nb)
    assert np.isfinite(w).all() and np.isfinite(nrm).all()
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0)
    # the line: l1 = var(0..5), l2 = l3 = 0, the normal orthogonal to the line
    np.testing.assert_allclose(w[0], [np.var(np.arange(6.0)), 0, 0], atol=1e-12)
    assert abs(nrm[0, 0]) < 1e-9
    # identical points and empty regions: zero eigenvalues, +z
    np.testing.assert_allclose(w[1:], 0.0, atol=1e-12)
    np.testing.assert_allclose(nrm[1:], np.tile([0.0, 0.0, 1.0], (xyz.shape[0] - 1, 1)))
    with pytest.raises(ShapeError):
        csr_eigen(xyz[:, :2], neighbourhoods=nb)
    with pytest.raises(ShapeError):
        csr_eigen(xyz[:5], neighbourhoods=nb)


def test_csr_eigen_fused_orientation_and_saliency_match_the_separate_functions():
    from workers.normals import orient_up
    from workers.saliency import normalised_saliency

    rng = np.random.default_rng(3)
    xyz = np.r_[
        np.c_[rng.uniform(0, 5, (400, 2)), rng.normal(0, 0.01, 400)],  # n_z ~ +-1
        np.c_[rng.uniform(0, 5, 300), np.zeros(300), rng.uniform(0, 5, 300)],  # n_z = 0 exactly
        rng.normal(0, 1, (300, 3)),
    ]
    nb = knn(xyz, k=10)
    w, nrm, sal, _ = csr_eigen(xyz, neighbourhoods=nb)
    assert sal is None
    w2, nrm2, sal2, _ = csr_eigen(xyz, neighbourhoods=nb, orient_up=True, saliency_floor=1e-12)
    np.testing.assert_array_equal(w2, w)
    np.testing.assert_array_equal(nrm2, orient_up(nrm))
    np.testing.assert_allclose(sal2, normalised_saliency(w, nb.radius), rtol=1e-12, atol=1e-12)
    with pytest.raises(ShapeError, match="saliency_floor"):
        csr_eigen(xyz, neighbourhoods=nb, saliency_floor=0.0)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000), st.sampled_from([1e-3, 0.05, 1.0]))
def test_csr_eigen_verticality_matches_the_lapack_major_axis(seed, flat):
    rng = np.random.default_rng(seed)
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0]  # random orientation of the blobs
    xyz = (rng.normal(0, 1, (300, 3)) * [4.0, 1.0, flat]) @ R.T + [500_000.0, 4e6, 30.0]
    nb = knn(xyz, k=20)
    w, nrm, _, vert = csr_eigen(xyz, neighbourhoods=nb, verticality=True)
    w0, nrm0, _, _ = csr_eigen(xyz, neighbourhoods=nb)
    np.testing.assert_array_equal(w, w0)  # the extra outputs change nothing else
    np.testing.assert_array_equal(nrm, nrm0)
    ref = region_covariance(xyz, neighbourhoods=nb)
    major = ref.eigenvectors[:, :, 0]  # columns in descending eigenvalue order
    scale = ref.eigenvalues[:, 0]
    sep = ref.eigenvalues[:, 0] - ref.eigenvalues[:, 1] > 1e-3 * scale
    np.testing.assert_allclose(vert[sep, 0], np.abs(major[sep, 2]), atol=1e-6)
    d = xyz[nb.indices] - np.repeat(ref.centroid, np.diff(nb.indptr), axis=0)
    owner = np.repeat(np.arange(xyz.shape[0]), np.diff(nb.indptr))
    zz = np.bincount(owner, d[:, 2] ** 2)
    tot = np.bincount(owner, (d**2).sum(axis=1))
    np.testing.assert_allclose(vert[:, 1], zz / tot, rtol=1e-6, atol=1e-9)
    assert np.all((vert >= 0) & (vert <= 1 + 1e-12))


def test_csr_eigen_verticality_of_a_pole_a_wire_a_wall_and_the_ground():
    rng = np.random.default_rng(0)
    t = rng.uniform(0, 5, 50)
    pole = np.c_[0.01 * rng.normal(size=(50, 2)), t]
    wire = np.c_[t + 10, np.zeros(50), np.full(50, 6.0)]
    wall = np.c_[rng.uniform(20, 25, 50), np.zeros(50), rng.uniform(0, 5, 50)]
    ground = np.c_[rng.uniform(30, 35, (50, 2)), np.zeros(50)]
    xyz = np.r_[pole, wire, wall, ground]
    ip = np.arange(0, 201, 50)
    nb = Neighbourhoods(ip, np.arange(200), np.ones(4))
    _, _, _, vert = csr_eigen(xyz, neighbourhoods=nb, centres=xyz[ip[:-1]], verticality=True)
    assert vert[0, 0] > 0.99 and vert[0, 1] > 0.99  # pole: vertical axis, all variance in z
    assert vert[1, 0] < 1e-9 and vert[1, 1] < 1e-9  # wire: horizontal, none in z
    assert 0.3 < vert[2, 1] < 0.7  # wall: about half the variance in z
    assert vert[3, 1] < 1e-9  # ground
