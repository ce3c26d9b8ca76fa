import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from workers.errors import ParameterError, ShapeError
from workers.ransac_planes import (
    RansacParams,
    patch_outlines,
    plane_basis,
    ransac_iterations,
    ransac_planes,
)


def _planted(rng, n=300, noise=0.006, outliers=1.0, second=0.5):
    """A plane near the origin, gross outliers (``outliers`` x n, i.e. 50 % of the
    points at 1.0) and a parallel plane 0.1 m away (pseudo-outliers)."""
    nrm = rng.normal(size=3)
    nrm /= np.linalg.norm(nrm)
    u, v = plane_basis(nrm[None])
    c = rng.uniform(-0.5, 0.5, 3)
    ab = rng.uniform(-1, 1, (n, 2))
    plane = c + ab[:, :1] * u + ab[:, 1:] * v + rng.normal(0, noise, (n, 1)) * nrm
    m = int(second * n)
    ab2 = rng.uniform(-1, 1, (m, 2)) * 0.5
    near = c + 0.1 * nrm + ab2[:, :1] * u + ab2[:, 1:] * v + rng.normal(0, noise, (m, 1)) * nrm
    gross = c + rng.uniform(-1, 1, (int(outliers * (n + m)), 3))
    xyz = np.r_[plane, near, gross]
    return xyz, nrm, float(-nrm @ c), n


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31), st.sampled_from([0.0, 0.5]))
def test_planted_plane_with_gross_and_pseudo_outliers(seed, local):
    rng = np.random.default_rng(seed)
    xyz, nrm, d, n_true = _planted(rng)
    prm = RansacParams(sigma=0.006, local_scale=local)
    pp = ransac_planes(xyz, np.zeros(len(xyz), np.int64), prm, rng=seed)
    assert pp.n_patches >= 1
    # the first patch is the largest plane: normal within 0.5 degree, offset within 1 cm
    s = np.sign(pp.normal[0] @ nrm)
    ang = math.degrees(math.acos(min(1.0, abs(float(pp.normal[0] @ nrm)))))
    assert ang < 0.5
    assert abs(s * pp.offset[0] - d) < 0.01
    assert pp.count[0] >= 0.75 * n_true  # ~87 % of Gaussian noise lies within 1.5 sigma
    assert pp.rms[0] < prm.tau
    np.testing.assert_allclose(np.linalg.norm(pp.normal, axis=1), 1.0)
    # its points are the inliers (within tau) of the plane they were taken with; the
    # patch's plane is their least-squares refit, a hair away
    mine = pp.point_patch == 0
    assert mine.sum() == pp.count[0]
    assert np.all(np.abs(xyz[mine] @ pp.normal[0] + pp.offset[0]) < 1.5 * prm.tau)
    # the search stops once it has drawn what eq 5-13 asks at its inlier ratio (it
    # stops at a whole batch, and a late better hypothesis can stop it at once)
    w = pp.inlier_ratio[0]
    assert 0 < w <= 1.05 * pp.count[0] / len(xyz)  # the refits keep as many or more
    need = min(float(ransac_iterations(w, prm.confidence)), prm.max_hypotheses)
    assert need <= pp.hypotheses[0] < prm.max_hypotheses + prm.batch  # whole batches
    # a clean plane (w ~ 0.87, eq 5-13: 5 hypotheses) takes one or two batches
    clean = ransac_planes(xyz[:n_true], np.zeros(n_true, np.int64), prm, rng=seed)
    assert clean.hypotheses[0] <= 2 * prm.batch


def test_iterations_of_eq_5_13():
    # i = log(1 - p) / log(1 - w^3)
    assert float(ransac_iterations(0.5, 0.99)) == pytest.approx(math.log(0.01) / math.log(0.875))
    assert float(ransac_iterations(1.0, 0.99)) == 1.0
    assert math.isinf(float(ransac_iterations(0.0, 0.99)))
    w = np.linspace(0.05, 0.95, 10)
    assert np.all(np.diff(ransac_iterations(w, 0.99)) < 0)  # more inliers, fewer iterations


def test_many_divisions_at_once_and_sequential_planes():
    rng = np.random.default_rng(4)
    xs, gs, truth = [], [], []
    for g in range(50):
        # two perpendicular walls per division (a corner) and a few outliers
        a = np.c_[rng.uniform(0, 1, 200), np.zeros(200), rng.uniform(0, 2, 200)]
        b = np.c_[np.zeros(150), rng.uniform(0, 1, 150), rng.uniform(0, 2, 150)]
        o = rng.uniform(0, 1, (20, 3))
        p = np.r_[a, b, o] + [10.0 * g, 0, 0] + rng.normal(0, 0.004, (370, 3))
        xs.append(p)
        gs.append(np.full(370, 3 * g + 1))  # sparse, non-contiguous group ids
        truth.append(g)
    xyz = np.concatenate(xs)
    grp = np.concatenate(gs)
    perm = rng.permutation(len(xyz))  # input order must not matter
    pp = ransac_planes(xyz[perm], grp[perm], RansacParams(sigma=0.004), rng=0)
    assert set(np.unique(pp.group)) == set(3 * np.arange(50) + 1)
    per = np.bincount((pp.group - 1) // 3)
    assert np.all(per >= 2)  # both walls of every corner
    assert np.all(np.diff(pp.group) >= 0)  # ordered by division
    # the two largest patches of each division are the y = 0 and x = 0 walls
    for g in range(50):
        k = np.flatnonzero(pp.group == 3 * g + 1)[:2]
        axes = sorted(int(np.argmax(np.abs(pp.normal[i]))) for i in k)
        assert axes == [0, 1]
    # point ids: each point's patch lists it; counts match
    lab = pp.point_patch
    assert np.array_equal(np.bincount(lab[lab >= 0], minlength=pp.n_patches), pp.count)
    assert np.all(grp[perm][lab >= 0] == pp.group[lab[lab >= 0]])


def test_degenerate_divisions_give_no_patch_and_no_error():
    rng = np.random.default_rng(0)
    line = np.c_[np.linspace(0, 1, 50), np.zeros(50), np.zeros(50)]  # collinear
    cube = rng.uniform(0, 1, (2000, 3))  # all outliers: no plane holds 5 % of them
    xyz = np.r_[np.zeros((0, 3)), [[0, 0, 0]], [[1, 1, 1], [2, 2, 2]], line, cube]
    grp = np.r_[[0], [1, 1], np.full(50, 2), np.full(2000, 3)].astype(np.int64)
    pp = ransac_planes(xyz, grp, RansacParams(sigma=0.003), rng=0)
    assert pp.n_patches == 0
    assert np.all(pp.point_patch == -1)
    empty = ransac_planes(np.zeros((0, 3)), np.zeros(0, np.int64))
    assert empty.n_patches == 0 and empty.point_patch.shape == (0,)
    # points outside every division (group < 0) take no part
    xyz2, *_ = _planted(np.random.default_rng(1))
    pp2 = ransac_planes(xyz2, np.full(len(xyz2), -1, np.int64), rng=0)
    assert pp2.n_patches == 0


def test_same_seed_same_patches():
    rng = np.random.default_rng(3)
    xyz, *_ = _planted(rng)
    g = np.zeros(len(xyz), np.int64)
    a = ransac_planes(xyz, g, RansacParams(sigma=0.006), rng=7)
    b = ransac_planes(xyz, g, RansacParams(sigma=0.006), rng=np.random.default_rng(7))
    np.testing.assert_array_equal(a.point_patch, b.point_patch)
    np.testing.assert_array_equal(a.normal, b.normal)


def test_outlines_of_a_rectangle():
    rng = np.random.default_rng(0)
    # a 4 x 2 m tilted rectangle of points
    ang = 0.3
    R = np.array(
        [[math.cos(ang), -math.sin(ang), 0], [math.sin(ang), math.cos(ang), 0], [0, 0, 1]]
    )
    uv = np.c_[rng.uniform(0, 4, 3000), rng.uniform(0, 2, 3000), np.zeros(3000)]
    uv[:4, :2] = [[0, 0], [4, 0], [4, 2], [0, 2]]  # the corners themselves
    xyz = uv @ R.T + [100.0, 50.0, 3.0]
    pp = ransac_planes(xyz, np.zeros(3000, np.int64), RansacParams(sigma=0.001), rng=0)
    assert pp.n_patches == 1 and pp.count[0] == 3000
    o = patch_outlines(xyz, pp)
    assert o.area[0] == pytest.approx(8.0, rel=1e-9)
    rect = o.rectangle[0]
    sides = np.linalg.norm(np.roll(rect, -1, axis=0) - rect, axis=1)
    np.testing.assert_allclose(sorted(sides), [2, 2, 4, 4], atol=1e-9)
    corners = np.array([[0, 0, 0], [4, 0, 0], [4, 2, 0], [0, 2, 0]]) @ R.T + [100.0, 50.0, 3.0]
    d = np.linalg.norm(rect[:, None] - corners[None], axis=2).min(axis=1)
    assert d.max() < 1e-9
    hull = o.hull[o.hull_indptr[0] : o.hull_indptr[1]]
    assert len(hull) == 4  # the four corners (collinear points dropped)


def test_params_and_inputs_are_checked():
    with pytest.raises(ParameterError, match="sigma"):
        RansacParams(sigma=0.0)
    with pytest.raises(ParameterError, match="confidence"):
        RansacParams(confidence=1.0)
    with pytest.raises(ParameterError) as e:
        RansacParams(batch=32, max_hypotheses=16)
    assert str(e.value) == (
        "[ransac] max_hypotheses = 16 is out of range; valid: an integer 32..100000"
    )
    with pytest.raises(ParameterError, match="unknown"):
        RansacParams.from_dict({"sigmaa": 1.0})
    p = RansacParams(sigma=0.01, max_planes=3)
    assert RansacParams.from_dict(p.to_dict()) == p
    assert p.tau == pytest.approx(0.015)
    with pytest.raises(ShapeError, match="xyz"):
        ransac_planes(np.zeros((5, 2)), np.zeros(5, np.int64))
    with pytest.raises(ShapeError, match="group"):
        ransac_planes(np.zeros((5, 3)), np.zeros(4, np.int64))
    with pytest.raises(ShapeError, match="non-finite"):
        ransac_planes(np.full((5, 3), np.nan), np.zeros(5, np.int64))


def test_patch_ranks_first_points_and_majority_codes_hand_built():
    from workers.ransac_planes import PlanePatches

    P = 4
    pp = PlanePatches(
        normal=np.zeros((P, 3)), offset=np.zeros(P), count=np.array([2, 1, 2, 1]),
        centroid=np.zeros((P, 3)), rms=np.zeros(P), group=np.array([3, 3, 7, 9]),
        hypotheses=np.zeros(P, np.int64), inlier_ratio=np.zeros(P),
        point_patch=np.array([-1, 1, 0, 0, 2, 3, 2, -1]),
    )  # fmt: skip
    assert pp.ranks().tolist() == [0, 1, 0, 0]
    assert pp.first_points().tolist() == [2, 1, 4, 5]
    codes = np.array([9, 6, 6, 2, 11, 2, 2, 5])
    # patch 0: codes 6, 2 (a tie: the lower code); 1: 6; 2: 11, 2 (tie: 2); 3: 2
    assert pp.majority_codes(codes).tolist() == [2, 6, 2, 2]
    empty = PlanePatches(*(np.zeros((0, 3)) if i in (0, 3) else np.zeros(0, np.int64)
                           for i in range(8)), point_patch=np.full(3, -1))  # fmt: skip
    assert empty.ranks().size == 0 and empty.majority_codes(np.zeros(3)).size == 0


def test_per_point_tolerance_follows_a_rough_surface():
    """A plane with 2 cm of roughness: the sensor's tau (9.45 mm) keeps a share of it in
    the first patch, a tau of 2 x the roughness nearly all; a constant per-point tau is
    the scalar one (issue 19)."""
    rng = np.random.default_rng(5)
    n = 3000
    p = np.c_[rng.uniform(0, 2, (n, 2)), rng.normal(0, 0.02, n)]
    g = np.zeros(n, dtype=np.int64)
    prm = RansacParams(sigma=0.0063, max_planes=1)
    sensor = ransac_planes(p, g, prm, rng=0)
    rough = ransac_planes(p, g, prm, rng=0, tau=np.full(n, 0.04))
    assert sensor.count[0] < 0.5 * n
    assert rough.count[0] > 0.93 * n
    assert abs(rough.normal[0, 2]) > math.cos(math.radians(1.0))
    same = ransac_planes(p, g, prm, rng=0, tau=np.full(n, prm.tau))
    assert np.array_equal(same.point_patch, sensor.point_patch)
    assert np.allclose(same.normal, sensor.normal)


def test_per_point_tolerance_is_checked():
    p = np.random.default_rng(0).uniform(0, 1, (20, 3))
    g = np.zeros(20, dtype=np.int64)
    with pytest.raises(ShapeError, match="tau"):
        ransac_planes(p, g, tau=np.ones(19))
    bad = np.full(20, 0.01)
    bad[4] = np.nan
    with pytest.raises(ParameterError, match="tau must be finite"):
        ransac_planes(p, g, tau=bad)
    g[4] = -1  # an ungrouped point's tau is not used
    ransac_planes(p, g, tau=bad)
