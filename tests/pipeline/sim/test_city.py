"""The city of many street blocks (pipeline/sim/city.py, issue 22 item 5)."""

from __future__ import annotations

import json
import math

import laspy
import numpy as np
import pytest
from sim_fixtures import THESIS_CODES

from pipeline.errors import ConfigError
from pipeline.manifest import load_manifest
from pipeline.sim.city import City, CityConfig, city_plan, simulate_city
from pipeline.sim.layout import box_verts, clear_of, disc
from pipeline.sim.raycast import scan_points

SMALL = CityConfig(n_points=50_000, seed=3, stations=4)


@pytest.fixture(scope="module")
def small_city(tmp_path_factory):
    out = tmp_path_factory.mktemp("city") / "scans"
    return out, simulate_city(SMALL, out)


def _read(path):
    las = laspy.read(path)
    return las, np.c_[las.x, las.y, las.z]


def test_files_are_the_stations_scans_streamed_one_at_a_time(small_city):
    out, doc = small_city
    city = City(SMALL)
    assert [s["path"] for s in doc["scans"]] == [f"scan_{k:03d}.las" for k in range(4)]
    for k in range(4):
        pts = city.scan(k)
        las, xyz = _read(out / f"scan_{k:03d}.las")
        assert len(las.points) == pts["xyz"].shape[0] == doc["scans"][k]["points"] > 0
        np.testing.assert_allclose(xyz, pts["xyz"], atol=0.00051)  # 1 mm LAS integers
        np.testing.assert_array_equal(las.classification, pts["cls"])
        np.testing.assert_array_equal(las.plane_id, pts["pid"])
        np.testing.assert_array_equal(las.row, pts["row"])
        np.testing.assert_array_equal(las.col, pts["col"])
        np.testing.assert_array_equal(las.range, pts["range"])
        np.testing.assert_array_equal(las.red, pts["rgb"][:, 0])
        assert np.all(las.point_source_id == k)
    assert not list(out.glob(".*"))  # no temporary file left


def test_same_seed_same_files_another_seed_another_city(small_city, tmp_path):
    out, _ = small_city
    simulate_city(SMALL, tmp_path / "again")
    for k in range(4):
        a = laspy.read(out / f"scan_{k:03d}.las").points.array
        b = laspy.read(tmp_path / "again" / f"scan_{k:03d}.las").points.array
        assert a.tobytes() == b.tobytes()
    p3 = city_plan(SMALL).plan
    p4 = city_plan(CityConfig(n_points=50_000, seed=4, stations=4)).plan
    assert not np.array_equal(p3.sites, p4.sites)
    assert [b.name for b in p3.prisms] != [b.name for b in p4.prisms] or not np.allclose(
        p3.prisms[0].verts, p4.prisms[0].verts
    )


def test_leaving_out_what_lies_beyond_max_range_changes_nothing():
    cfg = CityConfig(n_points=16 * 6_000, seed=5, stations=16)
    city = City(cfg)
    assert city.layout.shape[0] * city.layout.shape[1] >= 8
    for k in (0, 9, 15):
        near = city.objects_near(k)
        assert len(near) < len(city.scene.static)  # the far blocks are left out
        assert len(city.paths_near(k)) <= len(city.layout.plan.paths)
        full = scan_points(city.scene, city.grid, k, 0, city.scene.static)
        part = city.scan(k)
        for key, v in full.items():
            if key == "xyz":
                v = v + np.asarray(cfg.origin)
            np.testing.assert_array_equal(part[key], v, err_msg=key)


def test_manifest_names_every_scan_with_its_station_and_position(small_city):
    out, doc = small_city
    man = load_manifest(out / "manifest.toml")
    assert man.inputs == [out / s["path"] for s in doc["scans"]]
    assert man.station_ids == ["0", "1", "2", "3"]
    np.testing.assert_allclose(man.positions(), City(SMALL).station_positions)
    # a station stands on a road, its scanner 1.7 m above the ground
    las, xyz = _read(out / "scan_000.las")
    near = np.hypot(*(xyz[:, :2] - man.positions()[0, :2]).T) < 3.0
    ground = near & (las.classification == 11)
    assert ground.sum() > 50
    assert abs(np.median(man.positions()[0, 2] - xyz[ground, 2]) - 1.7) < 0.05


def test_labels_and_planes_are_the_ground_truth(small_city):
    out, doc = small_city
    assert doc["points"] == sum(s["points"] for s in doc["scans"])
    assert abs(doc["points"] - SMALL.n_points) < 0.1 * SMALL.n_points
    planes = doc["planes"]
    counts = np.zeros(len(planes), dtype=np.int64)
    seen = set()
    for s in doc["scans"]:
        las, xyz = _read(out / s["path"])
        cls = np.asarray(las.classification)
        seen |= set(np.unique(cls).tolist())
        pid = np.asarray(las.plane_id)
        counts += np.bincount(pid[pid >= 0], minlength=len(planes))
        for p in planes:
            m = pid == p["plane_id"]
            if not m.any():
                continue
            res = np.abs(xyz[m] @ np.asarray(p["normal"]) + p["offset"])
            assert res.max() <= 6 * 0.01 + 0.002, (p["name"], res.max())
            if p["name"] != "ground":
                assert np.all(cls[m] == p["classification"]), p["name"]
    assert seen == THESIS_CODES  # every thesis class, nothing else (no pedestrians)
    assert counts.tolist() == [p["n_points"] for p in planes]
    assert json.loads((out / "city.json").read_text())["stations"] == 4


def test_blocks_grow_with_the_points_and_keep_off_the_streets():
    sizes = {}
    for n in (1_000_000, 10_000_000):
        cfg = CityConfig(n_points=n, seed=201)
        cp = city_plan(cfg)
        nx, ny = cp.shape
        sizes[n] = nx * ny
        assert cfg.n_stations == n // 250_000 == len(cp.plan.sites)
        assert nx * ny * 2 >= cfg.n_stations and (nx - 1) * ny * 2 < cfg.n_stations + 2 * ny
        paths = cp.plan.paths
        roads = [box_verts(c, hl, hw, a) for c, hl, hw, a, m in paths if m == "road"]
        walks = [box_verts(c, hl, hw, a) for c, hl, hw, a, m in paths if m == "sidewalk"]
        for b in cp.plan.prisms:
            assert clear_of(b.verts, roads + walks, 0.99), b.name
            i, j = (int(v) for v in b.name[1:].split("/")[0].split("_"))
            x0, y0, x1, y1 = cp.lots[j, i]
            assert np.all((b.verts >= [x0, y0]) & (b.verts <= [x1, y1])), b.name
        for t in cp.plan.trees:
            assert clear_of(disc(np.asarray(t.xy), max(t.crown_axes[:2])), roads, 0.0), t.name
        for xy in cp.plan.sites:  # every station on a road
            on = [
                abs((xy[0] - c[0]) * math.cos(math.radians(a)) + (xy[1] - c[1]) *
                    math.sin(math.radians(a))) <= hl and
                abs(-(xy[0] - c[0]) * math.sin(math.radians(a)) + (xy[1] - c[1]) *
                    math.cos(math.radians(a))) <= hw
                for c, hl, hw, a, m in paths if m == "road"
            ]  # fmt: skip
            assert any(on)
        assert len({b.name for b in cp.plan.prisms}) == len(cp.plan.prisms)
    assert sizes[1_000_000] == 2 and sizes[10_000_000] >= 20


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"n_points": 0}, r"\[city\] n_points = 0 is out of range"),
        ({"n_points": 100_000, "stations": 100}, "1000 points per station"),
        ({"n_points": 10**11}, "n_points"),
        ({"n_points": 50_000, "stations": 0}, r"\[city\] stations = 0"),
        ({"n_points": 50_000, "seed": -1}, r"\[city\] seed = -1"),
    ],
)
def test_bad_configs_are_config_errors(kw, match):
    with pytest.raises(ConfigError, match=match):
        CityConfig(**kw)


def test_out_must_be_new_or_empty_and_a_complete_city_is_reused(small_city, tmp_path):
    out, doc = small_city
    with pytest.raises(ConfigError, match="already holds files"):
        simulate_city(SMALL, out)
    (tmp_path / "f").write_text("x")
    with pytest.raises(ConfigError, match="is a file"):
        simulate_city(SMALL, tmp_path / "f")
    with pytest.raises(ConfigError, match="out of range"):
        City(SMALL).scan(4)
    before = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}
    again = simulate_city(SMALL, out, reuse=True)
    assert again["points"] == doc["points"] and again["seconds"] == 0.0
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir()} == before
    other = CityConfig(n_points=50_000, seed=4, stations=4)
    with pytest.raises(ConfigError, match="already holds files"):
        simulate_city(other, out, reuse=True)  # another city is not taken for this one
