import numpy as np
import pytest

from workers.errors import ParameterError
from workers.hansen_planes import HansenParams, hansen_planes
from workers.ransac_planes import RansacParams


def _scene(rng):
    # a 6 x 3 m wall (y = 0), a 6 x 6 m ground (z = 0) and a 2 m bush of scattered points
    wall = np.c_[rng.uniform(0, 6, 6000), rng.normal(0, 0.004, 6000), rng.uniform(0.2, 3, 6000)]
    ground = np.c_[rng.uniform(0, 6, (12000, 2)) + [0, 0.2], rng.normal(0, 0.004, 12000)]
    bush = rng.normal([3.0, 4.0, 1.0], [0.6, 0.6, 0.5], (3000, 3))
    xyz = np.r_[wall, ground, bush]
    kind = np.r_[np.zeros(6000, int), np.ones(12000, int), np.full(3000, 2)]
    return xyz, kind


def test_direct_ransac_keeps_the_planes_drops_the_bush_and_groups_each_plane():
    rng = np.random.default_rng(0)
    xyz, kind = _scene(rng)
    prm = HansenParams(voxel=1.0, ransac=RansacParams(sigma=0.004))
    hp = hansen_planes(xyz, prm, rng=0)
    pp = hp.patches
    assert pp.n_patches > 0
    inp = pp.point_patch >= 0
    assert inp[kind == 0].mean() > 0.8 and inp[kind == 1].mean() > 0.8
    assert inp[kind == 2].mean() < 0.2  # sparse, thick "planes" in the bush are dropped
    # each plane's patches form one co-planar group (voxels that touch, same plane)
    for k in (0, 1):
        groups = hp.plane_group[pp.point_patch[(kind == k) & inp]]
        assert np.bincount(groups).max() / groups.size > 0.9
    g_wall = np.bincount(hp.plane_group[pp.point_patch[(kind == 0) & inp]]).argmax()
    g_ground = np.bincount(hp.plane_group[pp.point_patch[(kind == 1) & inp]]).argmax()
    assert g_wall != g_ground  # perpendicular planes are not joined
    assert hp.voxel.shape == (pp.n_patches, 3)


def test_eligible_points_and_degenerate_input():
    rng = np.random.default_rng(1)
    xyz, kind = _scene(rng)
    hp = hansen_planes(xyz, HansenParams(ransac=RansacParams(sigma=0.004)), eligible=kind == 0)
    assert np.all(hp.patches.point_patch[kind != 0] == -1)
    empty = hansen_planes(np.zeros((0, 3)))
    assert empty.patches.n_patches == 0 and empty.plane_group.shape == (0,)
    one = hansen_planes(np.zeros((2, 3)))
    assert one.patches.n_patches == 0


def test_params_round_trip_and_checks():
    p = HansenParams(voxel=2.0, ransac=RansacParams(sigma=0.01))
    assert HansenParams.from_dict(p.to_dict()) == p
    with pytest.raises(ParameterError, match="voxel"):
        HansenParams(voxel=0.0)
    with pytest.raises(ParameterError, match="max_angle"):
        HansenParams(max_angle=120.0)
    with pytest.raises(ParameterError, match=r"^\[ransac\] ransac = "):
        HansenParams(ransac={"sigma": 0.01})
    nested = HansenParams.from_dict({"voxel": 2.0, "ransac": {"sigma": 0.01}})
    assert nested == p
