import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from workers.covariance import eigh3, region_covariance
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
