"""Tests of the city-block layout (pipeline.sim.scene) as the scanner sees it.

Classes, planes, buildings, crowns and pedestrians of the block: the truth the
thesis's ch. 2 (occlusion removal), ch. 4-5 (classes) and ch. 5-6 (planes)
algorithms are tested against.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from sim_fixtures import (
    CODE,
    THESIS_CODES,
    check_planes,
    demo_scan,
    greater_range,
    walkers_scan,
)

from pipeline.classes import UNCLASSIFIED
from pipeline.sim import SyntheticScan, city_block_layout


@pytest.fixture(scope="module")
def scene() -> SyntheticScan:
    return demo_scan()


@pytest.fixture(scope="module")
def walkers() -> SyntheticScan:
    return walkers_scan()


def test_every_class_present(scene: SyntheticScan, walkers: SyntheticScan) -> None:
    present = set(np.unique(scene.classification).tolist())
    assert present == THESIS_CODES
    counts = np.bincount(scene.classification, minlength=256)
    for code in THESIS_CODES:
        assert counts[code] >= 100, code
    assert UNCLASSIFIED in set(np.unique(walkers.classification).tolist())


def test_planar_points_lie_on_their_plane(scene: SyntheticScan) -> None:
    check_planes(scene)
    assert sum(p.n_points > 0 for p in scene.planes) >= 30
    names = [p.name for p in scene.planes]
    assert len(set(names)) == len(names)
    # non-planar classes carry no plane, planar classes always one
    no_plane = np.isin(scene.classification, [CODE["vegetation"], CODE["trunk"]])
    assert np.all(scene.plane_id[no_plane] == -1)
    planar = np.isin(scene.classification, [CODE["pathway"], CODE["terrain"]])
    assert np.all(scene.plane_id[planar] == scene.plane("ground").plane_id)
    man_made = scene.classification == CODE["man-made"]
    # man-made points off any plane are the signboard posts only (thin cylinders)
    assert np.mean(scene.plane_id[man_made] >= 0) > 0.99


def test_ground_has_pathway_and_terrain(scene: SyntheticScan) -> None:
    g = scene.plane_id == scene.plane("ground").plane_id
    codes = set(np.unique(scene.classification[g]).tolist())
    assert codes == {CODE["pathway"], CODE["terrain"]}
    x, y = scene.xyz[:, 0], scene.xyz[:, 1]
    road = g & (np.abs(y) < 3.5) & (np.abs(x - 30) < 5)
    grass = g & (y > 8) & (y < 14) & (np.abs(x - 40) < 3)
    assert road.sum() > 100 and np.all(scene.classification[road] == CODE["pathway"])
    assert grass.sum() > 20 and np.all(scene.classification[grass] == CODE["terrain"])
    n = np.asarray(scene.plane("ground").normal)
    assert 0 < abs(n[0]) < 0.02 and n[2] > 0.99  # gently sloped, not flat


def test_buildings_rotated_polygon_and_recesses(scene: SyntheticScan) -> None:
    normals = np.array([p.normal for p in scene.planes if p.n_points > 0 and "/face" in p.name])
    off_axis = np.min(np.abs(normals[:, :2]), axis=1) > 0.1
    assert off_axis.sum() >= 6  # rotated boxes and polygon sides
    poly = [p for p in scene.planes if p.name.startswith("polygon0/face")]
    assert len(poly) == 10
    seen = [p for p in poly if p.n_points > 50]
    assert len(seen) >= 5
    for p, q in itertools.combinations(seen, 2):
        assert np.dot(p.normal, q.normal) < math.cos(math.radians(30))  # separate planes
    # window panes lie window_depth behind (inside) their facade
    depth = scene.config.window_depth
    recessed = [p for p in scene.planes if p.name.endswith("/recess") and p.n_points > 0]
    assert len(recessed) >= 8
    for p in recessed:
        f = scene.plane(p.name.removesuffix("/recess"))
        np.testing.assert_allclose(p.normal, f.normal)
        assert math.isclose(p.offset - f.offset, depth, abs_tol=1e-9)
    # every building is seen by the default stations
    for b in scene.layout.buildings:
        ids = [i for i in (*b.face_plane_ids, *b.recess_plane_ids) if i >= 0]
        assert np.isin(scene.plane_id, ids).sum() > 200, b.name
    for sign in scene.layout.signboards:
        assert scene.planes[sign.plane_id].n_points > 0, sign.name


def test_crowns_are_volumes(scene: SyntheticScan) -> None:
    veg = scene.xyz[scene.classification == CODE["vegetation"]]
    rad = np.full(len(veg), np.inf)  # normalised radius in the nearest crown
    for tree in scene.layout.trees:
        q = (veg - np.asarray(tree.crown_centre)) / np.asarray(tree.crown_axes)
        rad = np.minimum(rad, np.linalg.norm(q, axis=1))
    slack = 6 * scene.config.range_noise / 2.5  # noise, in units of the smallest axis
    assert np.all(rad <= 1.0 + slack)  # every crown point inside a crown
    assert np.mean(rad < 0.85) > 0.2  # scattered through the volume, not just on the skin


def test_pedestrians_move_between_scans(walkers: SyntheticScan) -> None:
    cfg = walkers.config
    assert walkers.n_scans == 2 * cfg.stations
    np.testing.assert_array_equal(walkers.scan_station, np.repeat(np.arange(cfg.stations), 2))
    np.testing.assert_array_equal(walkers.scan_time, np.tile([0, 1], cfg.stations))
    peds = walkers.layout.pedestrians
    assert len(peds) >= 4
    for ped in peds:
        step = np.linalg.norm(ped.xy[1] - ped.xy[0])
        assert math.isclose(step, cfg.pedestrian_step, rel_tol=1e-9)
    ped_pts = walkers.classification == UNCLASSIFIED
    assert np.all(walkers.plane_id[ped_pts] == -1)
    moved = 0
    for s in range(cfg.stations):
        a = ped_pts & (walkers.scan == 2 * s)
        b = ped_pts & (walkers.scan == 2 * s + 1)
        if a.sum() < 10 or b.sum() < 10:
            continue
        # class-1 points sit on a pedestrian at the scan's own time
        for mask, t in ((a, 0), (b, 1)):
            d = np.min(
                [np.hypot(*(walkers.xyz[mask, :2] - p.xy[t]).T) - p.radius for p in peds],
                axis=0,
            )
            assert np.all(d < 0.05)
        # and the two scans see them at different places
        da = np.min(np.linalg.norm(walkers.xyz[a][:, None] - walkers.xyz[b][None], axis=2), 1)
        assert np.median(da) > 0.5
        moved += 1
    assert moved >= 1


def test_greater_range_rule_removes_pedestrians(walkers: SyntheticScan) -> None:
    removed = 0
    for s in range(walkers.config.stations):
        keep, n_common = greater_range(walkers, 2 * s, 2 * s + 1)
        assert n_common > 0.9 * (walkers.scan == 2 * s).sum()
        assert not np.any(keep == UNCLASSIFIED)
        removed += int(np.sum((walkers.scan == 2 * s) & (walkers.classification == 1)))
    assert removed > 0  # there was something to remove


def test_without_pedestrians_single_scan_per_station(scene: SyntheticScan) -> None:
    assert UNCLASSIFIED not in set(np.unique(scene.classification).tolist())
    assert scene.layout.pedestrians == ()
    assert city_block_layout().pedestrians == ()
