"""Tests of the synthetic city-block scanner (pipeline.sim.simulate)."""

from __future__ import annotations

import dataclasses
import itertools
import math
import pathlib
import time
from typing import Any

import laspy
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage

from pipeline.classes import CLASSES, UNCLASSIFIED
from pipeline.errors import ConfigError
from pipeline.sim.simulate import (
    SceneConfig,
    SyntheticScan,
    city_block_layout,
    simulate_city_block,
    write_scans_las,
)

THESIS_CODES = {c.las_code for c in CLASSES}  # {5, 64, 6, 11, 2}
CODE = {c.name: c.las_code for c in CLASSES}
ARRAYS = (
    "xyz",
    "rgb",
    "intensity",
    "classification",
    "plane_id",
    "station",
    "scan",
    "row",
    "col",
    "range",
)


@pytest.fixture(scope="module")
def scene() -> SyntheticScan:
    return simulate_city_block(n_points=200_000, seed=0)


@pytest.fixture(scope="module")
def walkers() -> SyntheticScan:
    return simulate_city_block(n_points=150_000, seed=1, pedestrians=True)


def _ray_keys(s: SyntheticScan, mask: np.ndarray) -> np.ndarray:
    return s.row[mask].astype(np.int64) * s.grid_shape[1] + s.col[mask]


def _greater_range(s: SyntheticScan, scan_a: int, scan_b: int) -> tuple[np.ndarray, int]:
    """Classes kept by the greater-range rule on rays returned in both scans."""
    a, b = s.scan == scan_a, s.scan == scan_b
    _, ia, ib = np.intersect1d(_ray_keys(s, a), _ray_keys(s, b), return_indices=True)
    ra, rb = s.range[a][ia], s.range[b][ib]
    keep = np.where(ra >= rb, s.classification[a][ia], s.classification[b][ib])
    return keep, len(ia)


# ------------------------------------------------------------------- config
def test_config_round_trip() -> None:
    cfg = SceneConfig(n_points=12_345, origin=(1.0, 2.0, 3.0), pedestrians=True, seed=9)
    d = cfg.to_dict()
    assert d["origin"] == [1.0, 2.0, 3.0]
    assert SceneConfig.from_dict(d) == cfg
    assert SceneConfig.from_dict(SceneConfig().to_dict()) == SceneConfig()
    assert cfg.n_times == 2 and SceneConfig().n_times == 1
    assert SceneConfig(scans_per_station=3).n_times == 3


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("n_points", 10),
        ("n_points", 1.5e5),
        ("n_points", True),
        ("stations", 0),
        ("stations", 10),
        ("range_noise", -0.01),
        ("range_noise", float("nan")),
        ("max_range", 0.0),
        ("pedestrians", "yes"),
        ("origin", (0.0, 0.0)),
        ("origin", (0.0, float("inf"), 0.0)),
        ("seed", -1),
        ("scans_per_station", 0),
        ("n_pedestrians", 0),
        ("station_height", 10.0),
        ("elevation_min", -95.0),
        ("crown_density", 0.0),
        ("window_depth", 5.0),
        ("ground_slope", (0.5, 0.0)),
        ("colour_noise", 2.0),
        ("chunk_rays", 5),
    ],
)
def test_bad_config_names_field(field: str, value: Any) -> None:
    kw: dict[str, Any] = {field: value}
    with pytest.raises(ConfigError, match=field):
        SceneConfig(**kw)
    with pytest.raises(ConfigError, match=field):
        simulate_city_block(**kw)


def test_bad_config_other_errors() -> None:
    with pytest.raises(ConfigError, match="elevation_max"):
        SceneConfig(elevation_min=10.0, elevation_max=5.0)
    with pytest.raises(ConfigError, match="bogus"):
        simulate_city_block(bogus=1)
    with pytest.raises(ConfigError, match="bogus"):
        SceneConfig.from_dict({"bogus": 1})
    with pytest.raises(ConfigError):
        simulate_city_block("not a config")  # type: ignore[arg-type]


# ------------------------------------------------------------- basic output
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
        keys = _ray_keys(scene, scene.scan == k)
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


def test_every_class_present(scene: SyntheticScan, walkers: SyntheticScan) -> None:
    present = set(np.unique(scene.classification).tolist())
    assert present == THESIS_CODES
    counts = np.bincount(scene.classification, minlength=256)
    for code in THESIS_CODES:
        assert counts[code] >= 100, code
    assert UNCLASSIFIED in set(np.unique(walkers.classification).tolist())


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


# ------------------------------------------------------------------- planes
def _check_planes(s: SyntheticScan) -> None:
    sigma = s.config.range_noise
    assert [p.plane_id for p in s.planes] == list(range(len(s.planes)))
    counts = np.bincount(s.plane_id[s.plane_id >= 0], minlength=len(s.planes))
    for p in s.planes:
        assert math.isclose(float(np.linalg.norm(p.normal)), 1.0, rel_tol=1e-9)
        assert p.n_points == counts[p.plane_id]
        m = s.plane_id == p.plane_id
        if not m.any():
            continue
        res = np.abs(s.xyz[m] @ np.asarray(p.normal) + p.offset)
        assert res.max() <= 6 * sigma + 1e-6, (p.name, res.max())
        # Gaussian range noise: > 4 sigma is rare (p ~ 6e-5), allow a stray one on small planes
        assert np.sum(res > 4 * sigma) <= max(2, 0.005 * m.sum()), p.name
        assert np.all(s.classification[m] == p.classification) or p.name == "ground"


def test_planar_points_lie_on_their_plane(scene: SyntheticScan) -> None:
    _check_planes(scene)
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


# ---------------------------------------------------------------- occlusion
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


# -------------------------------------------------------------- pedestrians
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
        keep, n_common = _greater_range(walkers, 2 * s, 2 * s + 1)
        assert n_common > 0.9 * (walkers.scan == 2 * s).sum()
        assert not np.any(keep == UNCLASSIFIED)
        removed += int(np.sum((walkers.scan == 2 * s) & (walkers.classification == 1)))
    assert removed > 0  # there was something to remove


def test_without_pedestrians_single_scan_per_station(scene: SyntheticScan) -> None:
    assert UNCLASSIFIED not in set(np.unique(scene.classification).tolist())
    assert scene.layout.pedestrians == ()
    assert city_block_layout().pedestrians == ()


# ------------------------------------------------------------ frame, speed
def test_origin_offset() -> None:
    origin = (500_000.0, 4_000_000.0, 12.5)
    a = simulate_city_block(n_points=20_000, seed=2)
    b = simulate_city_block(n_points=20_000, seed=2, origin=origin)
    np.testing.assert_allclose(b.xyz - np.asarray(origin), a.xyz, atol=1e-6)
    np.testing.assert_allclose(b.station_positions - np.asarray(origin), a.station_positions)
    _check_planes(b)


def test_one_million_points_is_fast() -> None:
    t0 = time.perf_counter()
    s = simulate_city_block(n_points=1_000_000)
    elapsed = time.perf_counter() - t0
    print(f"simulate_city_block(n_points=1_000_000): {len(s)} points in {elapsed:.2f} s")
    assert abs(len(s) - 1_000_000) <= 150_000
    assert elapsed < 15.0


# --------------------------------------------------------------------- LAS
def test_las_round_trip(tmp_path: pathlib.Path) -> None:
    s = simulate_city_block(n_points=50_000, stations=2, pedestrians=True, seed=4)
    paths = write_scans_las(s, tmp_path / "las", scale=0.001)
    assert [p.name for p in paths] == [f"scan_{k:03d}.las" for k in range(4)]
    for k, path in enumerate(paths):
        m = s.scan == k
        las = laspy.read(path)
        assert str(las.header.version) == "1.4" and las.header.point_format.id == 7
        assert len(las.points) == m.sum()
        np.testing.assert_array_equal(las.header.offsets, np.floor(s.xyz[m].min(axis=0)))
        np.testing.assert_allclose(np.c_[las.x, las.y, las.z], s.xyz[m], atol=0.0006)
        np.testing.assert_array_equal(np.asarray(las.classification), s.classification[m])
        np.testing.assert_array_equal(np.asarray(las.plane_id), s.plane_id[m])
        np.testing.assert_array_equal(np.asarray(las.row), s.row[m])
        np.testing.assert_array_equal(np.asarray(las.col), s.col[m])
        np.testing.assert_array_equal(np.asarray(las.range), s.range[m])
        np.testing.assert_array_equal(np.asarray(las.red), s.rgb[m, 0])
        np.testing.assert_array_equal(np.asarray(las.blue), s.rgb[m, 2])
        np.testing.assert_array_equal(np.asarray(las.intensity), s.intensity[m])
        np.testing.assert_array_equal(np.asarray(las.point_source_id), s.scan_station[k])
        assert np.asarray(las.plane_id).dtype == np.int32


def test_las_bad_scale(tmp_path: pathlib.Path) -> None:
    s = simulate_city_block(n_points=2_000, stations=1)
    with pytest.raises(ConfigError, match="scale"):
        write_scans_las(s, tmp_path, scale=0.0)
    with pytest.raises(ConfigError, match="scale"):
        write_scans_las(dataclasses.replace(s, xyz=s.xyz * 1e6), tmp_path, scale=1e-6)


# --------------------------------------------------------------- properties
@settings(max_examples=6, deadline=None)
@given(seed=st.integers(0, 2**32), stations=st.integers(1, 9))
def test_any_seed_gives_valid_planes(seed: int, stations: int) -> None:
    s = simulate_city_block(n_points=4_000, seed=seed, stations=stations, pedestrians=True)
    assert abs(len(s) - 4_000) <= 600
    _check_planes(s)
    for k in range(s.config.stations):
        keep, _ = _greater_range(s, 2 * k, 2 * k + 1)
        assert not np.any(keep == UNCLASSIFIED)
