"""Plane geometry shared by RANSAC and the IGMM, on tiny hand-built inputs."""

from __future__ import annotations

import math

import numpy as np

from workers.plane_geometry import (
    coplanar,
    moment_planes,
    orient_planes,
    plane_moments,
    residual2,
    sym3,
    tls_planes,
)


def _on_plane(rng: np.random.Generator, n: np.ndarray, d: float, m: int) -> np.ndarray:
    """``m`` points on n . x + d = 0 (n unit), spread over about 4 m x 4 m."""
    a = np.cross(n, [0.0, 0.0, 1.0] if abs(n[2]) < 0.9 else [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    uv = rng.uniform(-2, 2, (m, 2))
    return -d * n + uv[:, :1] * a + uv[:, 1:] * b


def test_orient_planes_flips_to_positive_z_then_y_then_x() -> None:
    n = np.array([[0.0, 0.6, -0.8], [0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.6, 0.0, 0.8]])
    d = np.array([1.0, 2.0, 3.0, 4.0])
    n2, d2 = orient_planes(n, d)
    np.testing.assert_array_equal(n2, [[0, -0.6, 0.8], [0, 1, 0], [1, 0, 0], [0.6, 0, 0.8]])
    np.testing.assert_array_equal(d2, [-1.0, -2.0, -3.0, 4.0])  # the same planes


def test_tls_planes_of_groups() -> None:
    rng = np.random.default_rng(9)
    p = np.c_[rng.uniform(-1, 1, (50, 2)), np.zeros(50)]
    q = np.c_[np.full(50, 2.0), rng.uniform(-1, 1, (50, 2))]
    x = np.r_[p, q]
    lab = np.repeat([0, 1], 50)
    n, d, _, W, ok = tls_planes(x, lab, 2)
    assert ok.all()
    np.testing.assert_allclose(n, [[0, 0, 1], [1, 0, 0]], atol=1e-9)  # oriented
    assert abs(d[1] + 2.0) < 1e-9 and W.tolist() == [50.0, 50.0]
    n1, _, _, _, ok1 = tls_planes(x[:2], np.zeros(2, np.int64), 1)  # two points: no plane
    assert not ok1[0] and np.isnan(n1).all()


def test_tls_plane_of_a_tilted_plane_with_weights_and_scatter() -> None:
    rng = np.random.default_rng(1)
    n_true = np.array([1.0, 2.0, 2.0]) / 3.0
    x = _on_plane(rng, n_true, -5.0, 20)
    w = rng.uniform(1, 10, 20)
    n, d, c, W, ok = tls_planes(x, np.zeros(20, np.int64), 1, weights=w)
    assert ok[0]
    np.testing.assert_allclose(n[0], n_true, atol=1e-12)
    assert abs(d[0] + 5.0) < 1e-12 and abs(W[0] - w.sum()) < 1e-12
    np.testing.assert_allclose(c[0], (w[:, None] * x).sum(axis=0) / w.sum(), atol=1e-12)
    # one observation with an in-plane scatter (a patch) defines its plane alone
    a = np.cross(n_true, [0.0, 0.0, 1.0])
    a /= np.linalg.norm(a)
    b = np.cross(n_true, a)
    S = (np.outer(a, a) + 0.5 * np.outer(b, b))[None]
    n1, d1, _, _, ok1 = tls_planes(x[:1], np.zeros(1, np.int64), 1, scatter=S)
    assert ok1[0]
    np.testing.assert_allclose(n1[0], n_true, atol=1e-12)
    assert abs(d1[0] + 5.0) < 1e-12


def test_residual2_to_the_plane_or_the_centroid() -> None:
    x = np.array([[0.0, 0.0, 1.0], [3.0, 4.0, -2.0], [1.0, 1.0, 1.0]])
    lab = np.array([0, 0, 1])
    normal = np.array([[0.0, 0.0, 1.0], [np.nan, np.nan, np.nan]])
    offset = np.array([0.5, np.nan])  # z = -0.5
    centre = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 0.0]])
    planar = np.array([True, False])
    np.testing.assert_allclose(residual2(x, lab, normal, offset, centre, planar), [2.25, 2.25, 1])


def test_coplanar_angle_and_offsets() -> None:
    z = np.array([[0.0, 0.0, 1.0]])
    tilt = np.array([[0.0, math.sin(math.radians(4)), math.cos(math.radians(4))]])
    c0 = np.zeros((1, 3))
    c1 = np.array([[1.0, 0.0, 0.03]])
    cos5 = math.cos(math.radians(5))
    # the plane z = 0 and a 4-degree tilted one through a point 3 cm above it
    d1 = -(tilt * c1).sum(axis=1)
    assert coplanar(z, np.zeros(1), c0, tilt, d1, c1, cos5, 0.05)[0]
    assert not coplanar(z, np.zeros(1), c0, tilt, d1, c1, cos5, 0.02)[0]  # 3 cm > 2 cm
    assert not coplanar(z, np.zeros(1), c0, tilt, d1, c1, math.cos(math.radians(3)), 0.05)[0]
    # flipped normals are the same plane
    assert coplanar(z, np.zeros(1), c0, -tilt, -d1, c1, cos5, 0.05)[0]


def test_sym3() -> None:
    M = sym3(np.array([[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]]))
    np.testing.assert_array_equal(M[0], [[1, 2, 3], [2, 4, 5], [3, 5, 6]])


def test_planes_from_moments_match_tls_and_add_over_unions() -> None:
    rng = np.random.default_rng(3)
    n_true = np.array([0.0, 0.6, 0.8])
    x = _on_plane(rng, n_true, 2.0, 30)
    x += 0.01 * rng.standard_normal(x.shape)  # off the plane by about a centimetre
    lab = np.repeat([0, 1, 2], 10)
    w = rng.uniform(1, 5, 30)
    om = rng.uniform(0.5, 2, 30)
    mom = plane_moments(x, lab, 3, w, None, om)
    assert mom[0].tolist() == [10.0, 10.0, 10.0]
    nrm, st2, planar = moment_planes(*mom)
    n_ref, d_ref, _, _, _ = tls_planes(x, lab, 3, weights=w)
    assert planar.all()
    np.testing.assert_allclose(np.abs((nrm * n_ref).sum(axis=1)), 1.0, atol=1e-9)
    # the residual sum is sum om t^2 about each group's own plane
    t = (x * n_ref[lab]).sum(axis=1) + d_ref[lab]
    np.testing.assert_allclose(st2, np.bincount(lab, weights=om * t * t), rtol=1e-6)
    # the moments of a union are the sums of the rows: the plane of all 30 points
    union = [m.sum(axis=0, keepdims=True) for m in mom]
    nu_, st2u, _ = moment_planes(*union)
    n_all, d_all, _, _, _ = tls_planes(x, np.zeros(30, np.int64), 1, weights=w)
    assert abs(abs(float(nu_[0] @ n_all[0])) - 1.0) < 1e-9
    t_all = x @ n_all[0] + d_all[0]
    np.testing.assert_allclose(st2u, [(om * t_all * t_all).sum()], rtol=1e-6)
