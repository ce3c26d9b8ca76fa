import numpy as np
import pytest
from conftest import tilted_plane

from workers.covariance import region_covariance
from workers.errors import ShapeError
from workers.neighbours import knn
from workers.normals import orient_mst, orient_up, tls_normals


def _sphere(n, rng):
    p = rng.normal(size=(n, 3))
    return p / np.linalg.norm(p, axis=1)[:, None]


def test_tls_normal_of_a_tilted_plane():
    rng = np.random.default_rng(0)
    true = np.array([0.3, -0.2, 0.93])
    true /= np.linalg.norm(true)
    xyz = tilted_plane(true, 2000, extent=5, noise=0.005, rng=rng)
    rc = region_covariance(xyz, neighbourhoods=knn(xyz, k=30))
    n = orient_up(tls_normals(rc.eigenvectors))
    assert np.mean(np.sum((n - true) ** 2, axis=1)) < 1e-4
    assert np.all(n[:, 2] >= 0)


def test_mst_orients_a_sphere_outwards_and_a_facade_consistently():
    rng = np.random.default_rng(1)
    p = _sphere(3000, rng)
    n = tls_normals(region_covariance(p, neighbourhoods=knn(p, k=12)).eigenvectors)
    n = n * rng.choice([-1.0, 1.0], size=(3000, 1))
    o = orient_mst(p, n, neighbourhoods=knn(p, k=8))
    assert np.all(np.einsum("ij,ij->i", o, p) > 0)  # the top points up, so outwards
    # an overhang: the underside of a sphere has n_z < 0, which "up" gets wrong
    assert (orient_up(n)[p[:, 2] < -0.5, 2] >= 0).all()
    assert (o[p[:, 2] < -0.5, 2] < 0).all()
    # a vertical facade (n_z = 0): consistent in-plane sign
    f = np.c_[rng.uniform(0, 10, 800), np.zeros(800), rng.uniform(0, 5, 800)]
    nf = np.tile([0.0, 1.0, 0.0], (800, 1)) * rng.choice([-1.0, 1.0], size=(800, 1))
    of = orient_mst(f, nf, neighbourhoods=knn(f, k=8))
    assert np.abs(of[:, 1].sum()) == 800


def test_components_are_oriented_separately_and_degenerate_inputs():
    rng = np.random.default_rng(2)
    a = _sphere(500, rng)
    b = _sphere(500, rng) + [100.0, 0, 0]
    p = np.r_[a, b]
    n = np.r_[a, b - [100.0, 0, 0]] * rng.choice([-1.0, 1.0], size=(1000, 1))
    o = orient_mst(p, n, neighbourhoods=knn(p, k=8))
    assert np.all(np.einsum("ij,ij->i", o, np.r_[a, b - [100.0, 0, 0]]) > 0)
    one = orient_mst(
        np.zeros((1, 3)), np.array([[0, 0, -1.0]]), neighbourhoods=knn(np.zeros((1, 3)), k=4)
    )
    assert one.tolist() == [[0, 0, 1.0]]
    assert orient_up(np.zeros((0, 3))).shape == (0, 3)
    with pytest.raises(ShapeError):
        orient_up(np.zeros((3, 2)))
    assert orient_up(np.array([[1.0, 0, 0], [0, -1.0, 0]])).tolist() == [[1, 0, 0], [0, 1, 0]]


def _thesis_plane_with_clutter(seed):
    """Table 3-1 setting: 900 plane points, noise sd 0.05, clutter of variance 3."""
    rng = np.random.default_rng(seed)
    g = np.stack(np.meshgrid(np.arange(30.0), np.arange(30.0)), -1).reshape(-1, 2)
    plane = np.c_[g + rng.uniform(-0.3, 0.3, (900, 2)), rng.normal(0, 0.05, 900)]
    clutter = np.c_[rng.uniform(0, 30, (300, 2)), rng.normal(0, np.sqrt(3), 300)]
    return np.r_[plane, clutter]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_thesis_table_3_1_tls_normals_mse(seed):
    from workers.normals import robust_tls_normals

    xyz = _thesis_plane_with_clutter(seed)
    nb = knn(xyz, k=50)
    plain = orient_up(robust_tls_normals(xyz, neighbourhoods=nb, iterations=0))[:900]
    robust = orient_up(robust_tls_normals(xyz, neighbourhoods=nb, iterations=5))[:900]
    mse_plain = np.mean((plain - [0, 0, 1]) ** 2)  # mean over points and components
    mse = np.mean((robust - [0, 0, 1]) ** 2)
    print(f"seed {seed}: TLS MSE {mse_plain:.2e}, reweighted TLS MSE {mse:.2e} (thesis 3.4e-5)")
    assert mse <= 3.4e-5  # the thesis's TLS figure
    assert mse < mse_plain / 10  # the clutter is what reweighting removes


@pytest.mark.parametrize("seed", [0, 1])
def test_thesis_table_3_1_bdb_is_worse_than_tls(seed):
    """Table 3-1: TLS 3.4e-5 against BDB 0.071; the same ordering here."""
    from workers.bdb import bdb_normals
    from workers.normals import robust_tls_normals

    xyz = _thesis_plane_with_clutter(seed)
    tls = orient_up(robust_tls_normals(xyz, neighbourhoods=knn(xyz, k=50), iterations=5))[:900]
    bdb = bdb_normals(xyz)
    ok = bdb.valid[:900]
    mse_tls = np.mean((tls - [0, 0, 1]) ** 2)
    mse_bdb = np.mean((bdb.normals[:900][ok] - [0, 0, 1]) ** 2)
    print(f"seed {seed}: MSE TLS {mse_tls:.2e}, BDB {mse_bdb:.2e} on {ok.mean():.0%} of the plane")
    assert mse_bdb > 100 * mse_tls
