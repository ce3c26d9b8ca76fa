"""Tests of the scanner (pipeline.sim.raycast): the angular grid, first hits, seeds, speed."""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage
from sim_fixtures import ARRAYS, CODE, check_planes, demo_scan, greater_range, ray_keys

from pipeline.classes import UNCLASSIFIED
from pipeline.sim import SceneConfig, SyntheticScan, simulate_city_block


@pytest.fixture(scope="module")
def scene() -> SyntheticScan:
    return demo_scan()


def test_shapes_dtypes_and_ids(scene: SyntheticScan) -> None:
    n = len(scene)
    assert scene.xyz.shape == (n, 3) and scene.xyz.dtype == np.float64
    assert scene.rgb.shape == (n, 3) and scene.rgb.dtype == np.uint16
    expected = {
        "intensity": np.uint16,
        "classification": np.uint8,
        "plane_id": np.int32,
        "station": np.int16,
        "scan": np.int16,
        "row": np.int32,
        "col": np.int32,
        "range": np.float32,
    }
    for name, dtype in expected.items():
        arr = getattr(scene, name)
        assert arr.shape == (n,) and arr.dtype == dtype, name
    assert scene.station_positions.shape == (4, 3)
    assert scene.n_scans == 4
    np.testing.assert_array_equal(scene.scan_station, np.arange(4))
    np.testing.assert_array_equal(scene.station, scene.scan_station[scene.scan])
    rows, cols = scene.grid_shape
    assert scene.row.min() >= 0 and scene.row.max() < rows
    assert scene.col.min() >= 0 and scene.col.max() < cols
    assert scene.elevations.shape == (rows,) and scene.azimuths.shape == (cols,)
    # one return per ray and scan
    for k in range(scene.n_scans):
        keys = ray_keys(scene, scene.scan == k)
        assert np.unique(keys).size == keys.size
    # colours vary within a material but are not saturated noise
    grass = scene.classification == CODE["terrain"]
    assert scene.rgb[grass, 1].mean() > scene.rgb[grass, 0].mean()  # green
    assert scene.rgb[grass].std(axis=0).min() > 100


def test_point_count_near_target(scene: SyntheticScan) -> None:
    assert abs(len(scene) - 200_000) <= 0.15 * 200_000
    cases: tuple[dict[str, Any], ...] = ({"n_points": 5_000}, {"n_points": 20_000, "stations": 2})
    for kw in cases:
        s = simulate_city_block(**kw)
        assert abs(len(s) - kw["n_points"]) <= 0.15 * kw["n_points"]


def test_ray_geometry_matches_range_row_col(scene: SyntheticScan) -> None:
    o = scene.station_positions[scene.station]
    v = scene.xyz - o
    rng = np.linalg.norm(v, axis=1)
    np.testing.assert_allclose(rng, scene.range, rtol=1e-6, atol=1e-4)
    el = np.radians(scene.elevations[scene.row])
    az = np.radians(scene.azimuths[scene.col])
    d = np.c_[np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)]
    np.testing.assert_allclose(v / rng[:, None], d, atol=1e-6)
    assert scene.range.max() <= scene.config.max_range + 0.1
    # range-dependent density: near rays are not sparser than far ones by design,
    # so check the angular grid is regular
    np.testing.assert_allclose(np.diff(scene.azimuths), scene.angular_step[1])
    np.testing.assert_allclose(np.diff(scene.elevations), scene.angular_step[0])


def test_deterministic_for_a_seed() -> None:
    a = simulate_city_block(n_points=30_000, seed=5, pedestrians=True)
    b = simulate_city_block(SceneConfig(n_points=30_000, seed=5, pedestrians=True))
    c = simulate_city_block(n_points=30_000, seed=5, pedestrians=True, chunk_rays=10_000)
    for name in ARRAYS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
        np.testing.assert_array_equal(getattr(a, name), getattr(c, name), err_msg=name)
    assert a.planes == b.planes
    d = simulate_city_block(n_points=30_000, seed=6, pedestrians=True)
    n = min(len(a), len(d))
    assert not np.array_equal(a.xyz[:n], d.xyz[:n])
    assert not np.array_equal(a.rgb[:n], d.rgb[:n])


def _segments_enter_prism(
    o: np.ndarray, p: np.ndarray, verts: np.ndarray, z0: float, z1: float, inset: float
) -> np.ndarray:
    """Whether the segments o -> p (p: (N, 3)) pass through the inset convex prism."""
    d = p - o
    t_in = np.zeros(len(p))
    t_out = np.ones(len(p))
    e = np.roll(verts, -1, axis=0) - verts
    n = np.c_[e[:, 1], -e[:, 0]] / np.hypot(e[:, 0], e[:, 1])[:, None]
    planes = [(n[i, 0], n[i, 1], 0.0, -(n[i] @ verts[i]) + inset) for i in range(len(verts))]
    planes += [(0.0, 0.0, 1.0, -z1), (0.0, 0.0, -1.0, z0)]
    with np.errstate(divide="ignore", invalid="ignore"):
        for a, b, c, dd in planes:
            s = a * o[0] + b * o[1] + c * o[2] + dd
            den = a * d[:, 0] + b * d[:, 1] + c * d[:, 2]
            t = -s / den
            t_in = np.where(den < 0, np.maximum(t_in, t), t_in)
            t_out = np.where(den > 0, np.minimum(t_out, t), t_out)
            if s > 0:
                t_out = np.where(den == 0, -1.0, t_out)
    return t_in < t_out


def test_first_hit_nothing_seen_through_solids(scene: SyntheticScan) -> None:
    inset = scene.config.window_depth + 0.05
    for k, o in enumerate(scene.station_positions):
        m = scene.station == k
        p = scene.xyz[m]
        for b in scene.layout.buildings:
            bad = _segments_enter_prism(o, p, b.footprint, b.z_base, b.z_top, inset)
            assert not bad.any(), (k, b.name, int(bad.sum()))
        for tree in scene.layout.trees:
            c = np.asarray(tree.xy)
            d = p[:, :2] - o[:2]
            t = np.clip(((c - o[:2]) @ d.T) / np.einsum("ij,ij->i", d, d), 0.0, 1.0)
            closest = o[:2] + t[:, None] * d
            z = o[2] + t * (p[:, 2] - o[2])
            through = (
                (np.hypot(*(closest - c).T) < tree.trunk_radius - 0.03)
                & (z > tree.trunk_z[0])
                & (z < tree.trunk_z[1])
            )
            assert not through.any(), (k, tree.name, int(through.sum()))


def test_facade_split_in_two_by_tree(scene: SyntheticScan) -> None:
    face = scene.plane("building0/face0")
    m = scene.plane_id == face.plane_id
    assert set(np.unique(scene.station[m]).tolist()) == {0}  # seen from station 0 only
    x, z = scene.xyz[m, 0], scene.xyz[m, 2]
    # the solid trunk casts an empty stripe on the facade
    o = scene.station_positions[0]
    tree = next(t for t in scene.layout.trees if t.name == "tree0")
    wall_y = -face.offset / face.normal[1]
    x_shadow = o[0] + (tree.xy[0] - o[0]) * (wall_y - o[1]) / (tree.xy[1] - o[1])
    stripe = (np.abs(x - x_shadow) < 0.2) & (z < 0.9)  # below the first windows
    lit = (np.abs(x - x_shadow - 8.0) < 1.0) & (z < 0.9)
    assert stripe.sum() == 0 and lit.sum() > 10
    # occupancy raster of the facade (cells 1.5 x the ray spacing on the wall):
    # two or more large connected pieces
    spacing = math.radians(max(scene.angular_step)) * float(np.median(scene.range[m]))
    cell = max(0.2, 1.5 * spacing)
    assert cell < 0.4  # well below the trunk's 0.9 m wide shadow
    ix = ((x - x.min()) / cell).astype(int)
    iz = ((z - z.min()) / cell).astype(int)
    occ = np.zeros((ix.max() + 1, iz.max() + 1), dtype=bool)
    occ[ix, iz] = True
    labels, n = ndimage.label(occ)
    sizes = np.bincount(labels.ravel())[1:]
    assert n >= 2
    assert np.sum(sizes >= 0.1 * occ.sum()) >= 2
    # the same facade without the tree would be one piece: the pieces lie either
    # side of the shadow
    big = np.nonzero(sizes >= 0.1 * occ.sum())[0] + 1
    centres = [ndimage.center_of_mass(labels == lab)[0] * cell + x.min() for lab in big]
    assert min(centres) < x_shadow < max(centres)


def test_origin_offset() -> None:
    origin = (500_000.0, 4_000_000.0, 12.5)
    a = simulate_city_block(n_points=20_000, seed=2)
    b = simulate_city_block(n_points=20_000, seed=2, origin=origin)
    np.testing.assert_allclose(b.xyz - np.asarray(origin), a.xyz, atol=1e-6)
    np.testing.assert_allclose(b.station_positions - np.asarray(origin), a.station_positions)
    check_planes(b)


def test_one_million_points_is_fast() -> None:
    t0 = time.perf_counter()
    s = simulate_city_block(n_points=1_000_000)
    elapsed = time.perf_counter() - t0
    print(f"simulate_city_block(n_points=1_000_000): {len(s)} points in {elapsed:.2f} s")
    assert abs(len(s) - 1_000_000) <= 150_000
    assert elapsed < 15.0


@settings(max_examples=6, deadline=None)
@given(seed=st.integers(0, 2**32), stations=st.integers(1, 9))
def test_any_seed_gives_valid_planes(seed: int, stations: int) -> None:
    s = simulate_city_block(n_points=4_000, seed=seed, stations=stations, pedestrians=True)
    assert abs(len(s) - 4_000) <= 600
    check_planes(s)
    for k in range(s.config.stations):
        keep, _ = greater_range(s, 2 * k, 2 * k + 1)
        assert not np.any(keep == UNCLASSIFIED)
