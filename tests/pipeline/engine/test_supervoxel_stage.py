"""The supervoxels stage through the tiled service (thesis ch. 4; issue: super-voxels).

Blocks grow super-voxels over their points and halo from core seeds only, so
across division and block borders no point is left without a super-voxel and
none is counted twice; ids are the seeds' store indices; the table lands in
the store, the primary id in ``points.laz``, spheres in the recording.
"""

from __future__ import annotations

import json

import laspy
import numpy as np
import pytest
import zarr
from conftest import write_las

from pipeline.cli import main
from pipeline.config import JobConfig, load_config
from pipeline.engine.graph import read_block
from pipeline.engine.store import TileStore
from pipeline.job import run_job
from pipeline.report.rrd_reader import read_recording
from pipeline.sim import SceneConfig, simulate_city_block, write_scans_las


def _cfg(**kw):
    base = {"grid.divisions": 16, "grid.block": 4, "graph.progress": False, "grid.halo": 1.0}
    base.update(kw)
    return JobConfig().replace(**base)


@pytest.fixture(scope="module")
def city(tmp_path_factory):
    """A 60 k point synthetic block as LAS scans (with plane ids and classes)."""
    d = tmp_path_factory.mktemp("city")
    scan = simulate_city_block(SceneConfig(n_points=60_000))
    return scan, write_scans_las(scan, d / "input")


@pytest.fixture(scope="module")
def city_run(city, tmp_path_factory, dask_client):
    _, inputs = city
    out = tmp_path_factory.mktemp("city_out")
    rep = run_job(inputs, out, _cfg(), client=dask_client, log=lambda m: None)
    return rep, out


def _table(out):
    g = zarr.open_group(str(out / "tiles.zarr"), mode="r")
    t = g["supervoxels"]
    return {k: np.asarray(t[k][...]) for k in t.array_keys()}


def test_every_point_has_one_primary_supervoxel_it_lies_in(city, city_run):
    rep, out = city_run
    scan, _ = city
    las = laspy.read(out / "points.laz")
    sv = np.asarray(las["supervoxel"])
    n = len(las.points)
    assert n == rep["points_out"] == scan.xyz.shape[0]
    assert (sv >= 0).all(), "a point without a super-voxel"
    t = _table(out)
    ids = t["id"]
    assert np.unique(ids).size == ids.size, "a super-voxel counted twice"
    assert set(np.unique(sv)) <= set(ids.tolist())
    # the point lies inside its primary super-voxel's sphere
    pos = {int(i): j for j, i in enumerate(ids)}
    j = np.array([pos[int(s)] for s in sv])
    xyz = np.c_[las.x, las.y, las.z]
    d = np.linalg.norm(xyz - t["seed"][j], axis=1)
    assert (d <= t["radius"][j] + 2e-3).all()  # LAS coordinates are rounded to 1 mm
    # ids are store indices of seeds: the store's point there is the seed
    store = TileStore.open(out / "tiles.zarr")
    seeds_xyz = np.concatenate(
        [store.read_range("xyz", int(i), int(i) + 1) for i in np.sort(ids)[:50]]
    )
    order = np.argsort(ids)[:50]
    np.testing.assert_array_equal(seeds_xyz, t["seed"][order])


def test_supervoxels_cross_block_borders_without_loss(city_run):
    """Seeds belong to the block that owns them; members may lie in the halo."""
    rep, out = city_run
    store = TileStore.open(out / "tiles.zarr")
    grid = store.grid
    t = _table(out)
    assert store.grid.n_blocks > 4
    # the division of every seed is the division its store index falls in
    off = store.offsets()
    div_of_id = np.searchsorted(off, t["id"], side="right") - 1
    np.testing.assert_array_equal(div_of_id, t["division"])
    # super-voxels near a block border reach into the neighbouring block
    starts = np.array([grid.block_divisions(b)[0] for b in range(grid.n_blocks)])
    blk = np.searchsorted(starts, t["division"], side="right") - 1  # block-major ordinals
    bounds = np.array([grid.block_bounds(int(b)) for b in blk])
    x0, y0, x1, y1 = bounds.T
    s = t["seed"]
    reach = (
        (s[:, 0] - t["radius"] < x0)
        | (s[:, 0] + t["radius"] > x1)
        | (s[:, 1] - t["radius"] < y0)
        | (s[:, 1] + t["radius"] > y1)
    )
    assert reach.any()
    # per block: every core point is in the block's primary output
    for b in sorted({int(v) for v in blk})[:3]:
        _, n_core = read_block(store, b, halo=1.0, fields=["xyz"])
        prim = store.read_block(b, "supervoxel")
        assert prim.shape == (n_core,) and (prim >= 0).all()
        # and each primary is a super-voxel of this block
        mine = set(t["id"][blk == b].tolist())
        assert set(np.unique(prim).tolist()) <= mine
    summ = rep["supervoxels"]
    assert summ["supervoxels"] == t["id"].size and summ["uncovered_points"] == 0
    assert summ["reduction"] < 0.10
    assert summ["purity"] >= 0.95


def test_members_count_and_features_per_supervoxel(city_run):
    _, out = city_run
    t = _table(out)
    m = t["id"].size
    assert t["count"].shape == (m,) and (t["count"] >= 1).all()
    assert t["normal"].shape == (m, 3) and t["saliency"].shape == (m, 3)
    assert np.isfinite(t["saliency"]).all()
    np.testing.assert_allclose(np.linalg.norm(t["normal"], axis=1), 1.0, atol=1e-5)
    assert (t["iterations"] >= 1).all() and (t["iterations"] <= 10).all()
    # per point the features are those of the primary super-voxel
    las = laspy.read(out / "points.laz")
    pos = {int(i): j for j, i in enumerate(t["id"])}
    j = np.array([pos[int(s)] for s in np.asarray(las["supervoxel"])[:2000]])
    np.testing.assert_allclose(np.asarray(las["normal_z"])[:2000], t["normal"][j, 2], atol=1e-6)
    np.testing.assert_allclose(
        np.asarray(las["surfaceness"])[:2000], t["saliency"][j, 1], rtol=1e-6
    )


def test_recording_shows_supervoxels_of_a_region(city_run, tmp_path, city, dask_client):
    rep, out = city_run
    ents = read_recording(out / "recording.rrd")
    n = rep["recording"]["supervoxels"]
    assert 0 < n <= 3000
    assert ents["world/supervoxels/spheres"]["Ellipsoids3D:centers"] == n
    assert ents["world/supervoxels/members"]["Points3D:positions"] > n
    # the classifier's classes and errors on the same sample as world/points
    npts = ents["world/points"]["Points3D:positions"]
    assert ents["world/predicted"]["Points3D:class_ids"] == npts
    assert ents["world/errors"]["Points3D:colors"] == npts
    assert 0.0 <= rep["recording"]["error_rate"] < 0.5
    # a chosen region: only super-voxels whose seeds lie in it
    _, inputs = city
    t = _table(out)
    mid = np.median(t["seed"][:, :2], axis=0)
    region = [float(mid[0]) - 5, float(mid[1]) - 5, float(mid[0]) + 5, float(mid[1]) + 5]
    cfg = _cfg(**{"recording.supervoxel_region": region, "recording.supervoxel_budget": 100})
    rep2 = run_job(inputs, tmp_path / "r", cfg, client=dask_client, log=lambda m: None)
    inside = (
        (t["seed"][:, 0] >= region[0])
        & (t["seed"][:, 0] <= region[2])
        & (t["seed"][:, 1] >= region[1])
        & (t["seed"][:, 1] <= region[3])
    )
    assert inside.sum() > 0
    assert rep2["recording"]["supervoxels"] == min(100, int(inside.sum()))
    # a region with no seed shows none
    far = [region[0] + 1e4, region[1], region[2] + 1e4, region[3]]
    cfg = _cfg(**{"recording.supervoxel_region": far})
    rep3 = run_job(inputs, tmp_path / "f", cfg, client=dask_client, log=lambda m: None)
    assert rep3["recording"]["supervoxels"] == 0


def test_same_seed_same_supervoxels_other_seed_differs(city, city_run, tmp_path, dask_client):
    _, inputs = city
    _, out = city_run
    a = _table(out)
    run_job(inputs, tmp_path / "b", _cfg(), client=dask_client, log=lambda m: None)
    b = _table(tmp_path / "b")
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    run_job(inputs, tmp_path / "c", _cfg(seed=7), client=dask_client, log=lambda m: None)
    c = _table(tmp_path / "c")
    assert not np.array_equal(a["id"], c["id"])
    # the statistics do not depend on the seed much
    assert abs(c["id"].size / a["id"].size - 1) < 0.1


def test_degenerate_tiles(tmp_path, dask_client):
    """One point, duplicates only, a noise-free plane: defined output, no NaN."""
    one = write_las(tmp_path / "one.las", np.array([[10.0, 20.0, 1.0]]))
    rep = run_job([one], tmp_path / "o1", _cfg(), client=dask_client, log=lambda m: None)
    assert rep["supervoxels"]["supervoxels"] == 1
    dup = write_las(tmp_path / "dup.las", np.tile([[5.0, 5.0, 5.0]], (50, 1)))
    rep = run_job([dup], tmp_path / "o2", _cfg(), client=dask_client, log=lambda m: None)
    las = laspy.read(tmp_path / "o2" / "points.laz")
    assert rep["supervoxels"]["supervoxels"] == 1 and (np.asarray(las["supervoxel"]) >= 0).all()
    g = np.mgrid[0:40, 0:40].reshape(2, -1).T * 0.1
    plane = write_las(tmp_path / "plane.las", np.c_[g, np.zeros(len(g))])
    rep = run_job([plane], tmp_path / "o3", _cfg(), client=dask_client, log=lambda m: None)
    las = laspy.read(tmp_path / "o3" / "points.laz")
    assert (np.asarray(las["supervoxel"]) >= 0).all()
    assert np.isfinite(np.asarray(las["normal_z"])).all()
    assert rep["supervoxels"]["reduction"] < 0.2


def test_bad_supervoxel_config_is_a_config_error(tmp_path):
    from pipeline.errors import ConfigError

    with pytest.raises(
        ConfigError, match=r"\[supervoxels\] k0 = 1 is out of range; valid: an integer 2..256"
    ):
        JobConfig().replace(**{"supervoxels.k0": 1})
    with pytest.raises(ConfigError, match=r"\[supervoxels\] sigma"):
        JobConfig().replace(**{"supervoxels.sigma": -1.0})
    with pytest.raises(ConfigError, match="unknown key"):
        JobConfig().replace(**{"supervoxels.radius": 1.0})
    with pytest.raises(ConfigError, match="supervoxel_region"):
        JobConfig().replace(**{"recording.supervoxel_region": [1.0, 2.0, 0.0, 3.0]})


# ------------------------------------------------------------------ calibrate
def test_calibrate_cli_writes_the_constants(city, tmp_path, capsys):
    _, inputs = city
    out = tmp_path / "cal.toml"
    assert main(["calibrate", *map(str, inputs), "--out", str(out)]) == 0
    printed = json.loads(capsys.readouterr().out)
    cfg = load_config(out)
    sv = cfg.supervoxels
    # the simulator's range noise is 0.01 m: mean |distance| to the plane ~ 0.8 sd or less
    assert 0.002 < sv.sigma < 0.01
    assert sv.d1 > 0 and sv.d2 > 0
    assert printed["planes"] >= 5 and printed["samples"] > 1000
    assert sv.sigma == pytest.approx(printed["sigma"], abs=1e-6)
    # everything else is the base config
    assert cfg.replace(**{f"supervoxels.{k}": getattr(JobConfig().supervoxels, k)
                          for k in ("sigma", "d1", "d2")}) == JobConfig()  # fmt: skip


def test_calibrate_cli_errors_name_the_input(tmp_path, capsys):
    p = write_las(tmp_path / "noplanes.las", np.random.default_rng(0).uniform(0, 5, (100, 3)))
    assert main(["calibrate", str(p), "--out", str(tmp_path / "c.toml")]) == 1
    err = capsys.readouterr().err
    assert "noplanes.las: has no 'plane_id' dimension" in err and "X" in err
    assert main(["calibrate", str(tmp_path / "nope.las"), "--out", str(tmp_path / "c.toml")]) == 1
    assert "nope.las: no such file" in capsys.readouterr().err
    assert not (tmp_path / "c.toml").exists()
    assert main(["calibrate", str(p), "--out", str(tmp_path / "c.toml"), "--sigma", "-1"]) == 2


def test_supervoxels_on_core_points_only_hold_with_a_halo_of_zero(city, tmp_path, dask_client):
    _, inputs = city
    rep = run_job(
        inputs, tmp_path / "h0", _cfg(**{"grid.halo": 0.0}), client=dask_client,
        log=lambda m: None,
    )  # fmt: skip
    las = laspy.read(tmp_path / "h0" / "points.laz")
    assert (np.asarray(las["supervoxel"]) >= 0).all()
    assert rep["supervoxels"]["uncovered_points"] == 0
    t = _table(tmp_path / "h0")
    assert rep["supervoxels"]["supervoxels"] == t["id"].size > 0
