"""End-to-end jobs: round trips on real files, resume, determinism, bad input."""

import json
import shutil

import laspy
import numpy as np
import pytest
from conftest import AERIAL, OAKLAND, local_client, need, write_las

from pipeline.config import JobConfig
from pipeline.engine.graph import FAIL_ENV
from pipeline.engine.store import TileStore
from pipeline.errors import BlockFailedError, InputError
from pipeline.job import run_job
from pipeline.report.rrd_reader import layout_problems, read_points, read_recording
from workers.colour import normalised_rgb


def _cfg(**kw):
    base = {"grid.divisions": 40, "grid.block": 8, "grid.halo": 1.0, "graph.progress": False}
    base.update(kw)
    return JobConfig().replace(**base)


def _vlr_bytes(header):
    return sorted(
        (v.user_id.rstrip("\x00"), v.record_id, bytes(v.record_data_bytes()))
        for v in header.vlrs
        if type(v).__name__ != "ExtraBytesVlr"
    )


@pytest.mark.parametrize(
    "name", ["autzen_trim.laz", "sample_c.las", "file_with_both_wkt_and_geotiff_vlrs.las"]
)
def test_las_laz_round_trip_real_files(tmp_path, dask_client, name):
    src = need(AERIAL / name)
    report = run_job([src], tmp_path, _cfg(), client=dask_client, log=lambda m: None)
    inp = laspy.read(src)
    out = laspy.read(tmp_path / "points.laz")
    assert report["points_in"] == report["points_out"] == len(inp.points) == len(out.points)
    # same frame, so the integer coordinates are identical, in input order
    assert np.array_equal(out.header.scales, inp.header.scales)
    assert np.array_equal(out.header.offsets, inp.header.offsets)
    for d in ("X", "Y", "Z", "intensity", "gps_time", "return_number"):
        if d in inp.point_format.dimension_names:
            np.testing.assert_array_equal(np.asarray(out[d]), np.asarray(inp[d]), err_msg=d)
    if "red" in inp.point_format.dimension_names:
        for d in ("red", "green", "blue"):
            np.testing.assert_array_equal(np.asarray(out[d]), np.asarray(inp[d]))
    # the CRS travels: an input WKT verbatim, GeoTIFF keys converted to WKT (LAS 1.4)
    assert out.header.parse_crs() == inp.header.parse_crs()
    geotiff = {("LASF_Projection", i) for i in (34735, 34736, 34737)}
    writer = {("laszip encoded", 22204), ("LASF_Spec", 4)}
    keep = [v for v in _vlr_bytes(inp.header) if v[:2] not in geotiff | writer]
    got = [v for v in _vlr_bytes(out.header) if v[:2] not in writer]
    if inp.header.parse_crs() is not None:
        assert out.header.global_encoding.wkt
        assert [v[:2] for v in got].count(("LASF_Projection", 2112)) == 1
    if ("LASF_Projection", 2112) in [v[:2] for v in keep]:
        assert got == keep  # every other VLR, and the input WKT, verbatim
    # ground truth kept; the classification is the packaged model's (thesis codes)
    np.testing.assert_array_equal(np.asarray(out["truth"]), np.asarray(inp.classification))
    assert set(np.unique(out.classification)) <= {1, 2, 5, 6, 11, 64}
    lab = np.asarray(out["label"])
    assert lab.min() >= -1 and lab.max() <= 4
    conf = np.asarray(out["confidence"])
    assert (conf >= 0).all() and (conf <= 1 + 1e-6).all()
    assert out.header.version.minor == 4 and out.header.point_format.id in (6, 7)
    rep = json.loads((tmp_path / "report.json").read_text())
    assert rep["state"] == "done" and rep["stages"]["ingest"]["points_out"] == len(inp.points)
    assert TileStore.open(tmp_path / "tiles.zarr").complete


@pytest.mark.parametrize("block", ["oakland_part3_am", "oakland_part2_ac"])
def test_oakland_round_trip(tmp_path, dask_client, block):
    src = need(OAKLAND / f"{block}.xyz_label_conf")
    data = np.loadtxt(src, comments="#")
    report = run_job([src], tmp_path, _cfg(), client=dask_client, log=lambda m: None)
    out = laspy.read(tmp_path / "points.laz")
    assert report["points_in"] == report["points_out"] == data.shape[0] == len(out.points)
    xyz = np.c_[out.x, out.y, out.z]
    assert np.abs(xyz - data[:, :3]).max() <= 0.0005 + 1e-9  # ascii_scale = 1 mm
    np.testing.assert_array_equal(np.asarray(out["truth"]), data[:, 3].astype(int))
    assert "normalised_rgb" in report["stages"] and "skipped" in report["stages"]["normalised_rgb"]


def test_several_inputs_keep_order_and_halo_results_are_core_only(tmp_path, dask_client, rng):
    parts = []
    for i in range(3):
        xyz = np.round(rng.uniform(0, 50, (4000, 3)) + [i * 20, 0, 0], 3)
        rgb = rng.integers(0, 65535, (4000, 3)).astype(np.uint16)
        parts.append((write_las(tmp_path / f"s{i}.las", xyz, rgb=rgb), xyz, rgb))
    out_dir = tmp_path / "out"
    run_job([p for p, _, _ in parts], out_dir, _cfg(), client=dask_client, log=lambda m: None)
    out = laspy.read(out_dir / "points.laz")
    xyz_all = np.concatenate([x for _, x, _ in parts])
    np.testing.assert_allclose(np.c_[out.x, out.y, out.z], xyz_all, atol=1e-9)
    # per-block results hold exactly the block's own points (never the halo)
    store = TileStore.open(out_dir / "tiles.zarr")
    grid, off = store.grid, store.offsets()
    for b in store.block_states():
        f, last = grid.block_divisions(b)
        nrgb = store.read_block(b, "nrgb")
        core_rgb = store.read_range("rgb", int(off[f]), int(off[last]))
        np.testing.assert_array_equal(nrgb, normalised_rgb(core_rgb))
    # merged division statistics count every point once
    import zarr

    g = zarr.open_group(str(out_dir / "tiles.zarr"), mode="r")
    counts = np.asarray(g["divisions/count"][:])
    np.testing.assert_array_equal(counts, np.diff(off))
    assert counts.sum() == len(xyz_all)


def test_resume_after_failed_blocks_gives_the_uninterrupted_output(
    tmp_path, dask_client, monkeypatch, rng
):
    xyz = np.round(rng.uniform(0, 100, (20_000, 3)), 3)
    src = write_las(tmp_path / "scan.las", xyz, rgb=rng.integers(0, 65535, (20_000, 3)))
    cfg = _cfg(**{"graph.retries": 0})
    clean = tmp_path / "clean"
    run_job([src], clean, cfg, client=dask_client, log=lambda m: None)

    run_dir = tmp_path / "resumed"
    monkeypatch.setenv(FAIL_ENV, "3,7,12")
    with (
        local_client() as failing,  # its workers see the injected failures
        pytest.raises(BlockFailedError, match=r"3 block\(s\) failed: 3, 7, 12") as ei,
    ):
        run_job([src], run_dir, cfg, client=failing, log=lambda m: None)
    assert sorted(ei.value.failed) == [3, 7, 12]
    rep = json.loads((run_dir / "report.json").read_text())
    assert rep["state"] == "failed" and sorted(rep["failed_blocks"]) == ["12", "3", "7"]
    assert not (run_dir / "points.laz").exists()  # nothing half-written looks complete
    states = TileStore.open(run_dir / "tiles.zarr").block_states()
    assert states[7]["state"] == "failed" and "injected failure" in states[7]["error"]
    # the failed job's recording: the done blocks' points, every block selectable, the
    # failed ones with their error (issue 23)
    rec = run_dir / "recording.rrd"
    ents = read_recording(rec)
    for b in (3, 7, 12):
        e = ents[f"world/grid/blocks/{b:06d}"]
        assert "failure" in e and "supervoxels" not in e
    assert "failure" not in ents["world/grid/blocks/000000"]
    assert ents["blocks/failed"]["Scalars:scalars"] == 3
    n_done_points = sum(s["points"] for s in states.values() if s["state"] == "done")
    assert rep["recording"]["points"] == rep["recording"]["points_total"] == n_done_points
    assert layout_problems(rec) == []
    n_done = sum(1 for s in states.values() if s["state"] == "done")

    monkeypatch.delenv(FAIL_ENV)
    rep2 = run_job([src], run_dir, cfg, client=dask_client, log=lambda m: None)
    assert rep2["blocks"]["resumed"] == n_done and rep2["blocks"]["run"] == 3
    assert rep2["stages"]["ingest"]["reused"] is True
    assert (run_dir / "points.laz").read_bytes() == (clean / "points.laz").read_bytes()


def test_same_config_and_seed_is_byte_identical(tmp_path, dask_client, rng):
    xyz = np.round(rng.uniform(0, 30, (8000, 3)), 3)
    src = write_las(tmp_path / "scan.las", xyz, rgb=rng.integers(0, 65535, (8000, 3)))
    reps = []
    for name in ("a", "b"):
        reps.append(
            run_job([src], tmp_path / name, _cfg(), client=dask_client, log=lambda m: None)
        )
    assert (tmp_path / "a" / "points.laz").read_bytes() == (
        tmp_path / "b" / "points.laz"
    ).read_bytes()
    for key in ("points_in", "points_out", "blocks", "grid"):
        assert reps[0][key] == reps[1][key]
    assert reps[0]["stages"]["ingest"]["points_out"] == reps[1]["stages"]["ingest"]["points_out"]


def test_in_process_and_worker_process_jobs_write_the_same_points(tmp_path, rng):
    """Issue 20: a small job's in-process workers change where the tasks run, not what
    they give: the same config and seed write the same points.laz either way."""
    xyz = np.round(rng.uniform(0, 30, (8000, 3)), 3)
    src = write_las(tmp_path / "scan.las", xyz, rgb=rng.integers(0, 65535, (8000, 3)))
    said: dict[str, list[str]] = {"threads": [], "processes": []}
    for name, bound in (("threads", 500_000), ("processes", 0)):
        cfg = _cfg(**{"graph.in_process_points": bound, "graph.workers": 2})
        run_job([src], tmp_path / name, cfg, log=said[name].append)
    assert any(m.startswith("cluster: in-process") for m in said["threads"])
    assert any(m.startswith("cluster: local, 2 worker process") for m in said["processes"])
    assert (tmp_path / "threads" / "points.laz").read_bytes() == (
        tmp_path / "processes" / "points.laz"
    ).read_bytes()


def test_recording_holds_points_and_grid(tmp_path, dask_client, rng):
    xyz = np.round(rng.uniform(0, 30, (5000, 3)) + [500_000, 4_000_000, 10], 3)
    src = write_las(
        tmp_path / "scan.las",
        xyz,
        rgb=rng.integers(0, 65535, (5000, 3)),
        classification=rng.choice([2, 5, 6, 11, 64], 5000),
    )
    cfg = _cfg(**{"recording.point_budget": 1000})
    rep = run_job([src], tmp_path / "o", cfg, client=dask_client, log=lambda m: None)
    ents = read_recording(tmp_path / "o" / "recording.rrd")
    assert ents["world/points"]["Points3D:positions"] == 1000 == rep["recording"]["points"]
    assert ents["world/truth"]["Points3D:class_ids"] == 1000
    assert ents["world/grid"]["LineStrips3D:strips"] > 0
    assert ents["blocks/seconds"]["Scalars:scalars"] == rep["blocks"]["run"]
    # every block a selectable box with its timings and counts (issue 23)
    states = TileStore.open(tmp_path / "o" / "tiles.zarr").block_states()
    assert rep["recording"]["block_entities"] == len(states) > 1
    for b in states:
        e = ents[f"world/grid/blocks/{b:06d}"]
        assert e["Boxes3D:half_sizes"] == 1
        assert {"seconds", "points", "supervoxels", "patches", "state"} <= set(e)
    assert rep["recording"]["points_share"] == round(1000 / 5000, 6)
    assert rep["recording"]["bytes"] == (tmp_path / "o" / "recording.rrd").stat().st_size
    assert layout_problems(tmp_path / "o" / "recording.rrd") == []
    assert "AnnotationContext:context" in ents["world"]
    pts = read_points(tmp_path / "o" / "recording.rrd", "world/points", absolute=True)
    # every logged point is an input point (float32 in the viewer, relative to the origin)
    from scipy.spatial import cKDTree

    dist, _ = cKDTree(xyz).query(pts)
    assert dist.max() < 1e-2


def test_one_recording_per_region(tmp_path, dask_client, rng):
    """``[recording] region_blocks``: a file per square of blocks, each with its own
    points (inside its area, the whole budget each), blocks and blueprint."""
    n = 6000
    xyz = np.round(rng.uniform(0, 30, (n, 3)) + [500_000, 4_000_000, 10], 3)
    src = write_las(tmp_path / "scan.las", xyz, classification=rng.choice([2, 5, 6, 11, 64], n))
    cfg = _cfg(**{"recording.point_budget": 800, "recording.region_blocks": 2})
    out = tmp_path / "o"
    rep = run_job([src], out, cfg, client=dask_client, log=lambda m: None)
    regions = rep["recording"]["regions"]
    assert len(regions) == 9  # 40 divisions in blocks of 8: 5 x 5 blocks, squares of 2 x 2
    assert sorted(rep["outputs"]["recordings"]) == sorted(r["file"] for r in regions)
    assert sum(r["points_total"] for r in regions) == n
    seen_blocks = set()
    for r in regions:
        path = out / r["file"]
        assert path.stat().st_size == r["bytes"]
        assert r["points"] == min(800, r["points_total"])
        x0, y0, x1, y1 = r["region"]["bounds"]
        pts = read_points(path, "world/points", absolute=True)
        assert len(pts) == r["points"]
        assert (pts[:, 0] >= x0 - 1e-2).all() and (pts[:, 0] <= x1 + 1e-2).all()
        assert (pts[:, 1] >= y0 - 1e-2).all() and (pts[:, 1] <= y1 + 1e-2).all()
        ents = read_recording(path)
        blocks = {e for e in ents if e.startswith("world/grid/blocks/")}
        assert blocks and not blocks & seen_blocks
        seen_blocks |= blocks
        assert layout_problems(path) == []
    # a run without the option leaves no stale region files
    run_job(
        [src], out, _cfg(**{"recording.point_budget": 800}), client=dask_client, log=lambda m: None
    )
    assert not list((out / "recordings").glob("*.rrd"))


def test_two_stores_never_share_task_keys_and_stale_tables_go(tmp_path, dask_client, rng):
    from pipeline.engine.graph import chain_fingerprint, task_key
    from pipeline.engine.stages import check_chain

    xyz = np.round(rng.uniform(0, 30, (3000, 3)), 3)
    src = write_las(tmp_path / "scan.las", xyz)
    cfg = _cfg()
    run_job([src], tmp_path / "a", cfg, client=dask_client, log=lambda m: None)
    run_job([src], tmp_path / "b", cfg, client=dask_client, log=lambda m: None)
    sa, sb = (TileStore.open(tmp_path / n / "tiles.zarr") for n in "ab")
    stages, _ = check_chain(cfg.graph.stages, sa.fields)
    ca, cb = chain_fingerprint(sa, cfg, stages), chain_fingerprint(sb, cfg, stages)
    assert ca == cb  # same job, same resume key ...
    assert task_key(sa, ca, 0) != task_key(sb, cb, 0)  # ... but separate tasks
    assert (tmp_path / "a" / "tiles.zarr" / "divisions" / "count").exists()
    no_stats = cfg.replace(**{"graph.stages": ["normalised_rgb"]})
    run_job([src], tmp_path / "a", no_stats, client=dask_client, log=lambda m: None)
    assert not (tmp_path / "a" / "tiles.zarr" / "divisions").exists()


# ------------------------------------------------------------------ bad input
def test_missing_empty_truncated_inputs(tmp_path, dask_client):
    out = tmp_path / "out"
    with pytest.raises(InputError, match="nope.las: input file does not exist"):
        run_job([tmp_path / "nope.las"], out, _cfg(), client=dask_client)
    (tmp_path / "empty.laz").write_bytes(b"")
    with pytest.raises(InputError, match="empty.laz: the file is empty"):
        run_job([tmp_path / "empty.laz"], out, _cfg(), client=dask_client)
    src = need(AERIAL / "sample_c.las")
    cut = tmp_path / "cut.las"
    cut.write_bytes(src.read_bytes()[: src.stat().st_size // 2])
    with pytest.raises(InputError, match="cut.las: truncated LAS file"):
        run_job([cut], out, _cfg(), client=dask_client)
    laz = need(AERIAL / "autzen_trim.laz")
    cutz = tmp_path / "cut.laz"
    cutz.write_bytes(laz.read_bytes()[: laz.stat().st_size // 2])
    with pytest.raises(InputError, match="cut.laz"):
        run_job([cutz], out, _cfg(), client=dask_client)
    garbage = tmp_path / "garbage.las"
    garbage.write_bytes(b"LASF" + b"\x00" * 50)
    with pytest.raises(InputError, match="garbage.las: not a readable LAS/LAZ file"):
        run_job([garbage], out, _cfg(), client=dask_client)
    assert not (out / "points.laz").exists() and not (out / "report.json").exists()


def test_nan_coordinates_and_bad_ascii(tmp_path, dask_client):
    p = tmp_path / "scan.txt"
    p.write_text("1 2 3\n4 5 6\n7 nan 9\n")
    with pytest.raises(InputError, match=r"scan.txt: point 2 has non-finite coordinates"):
        run_job([p], tmp_path / "o", _cfg(), client=dask_client)
    q = tmp_path / "ragged.txt"
    q.write_text("1 2 3\n4 5\n7 8 9\n")
    with pytest.raises(
        InputError, match=r"ragged.txt: line 2 '4 5' does not have 3 numeric columns"
    ):
        run_job([q], tmp_path / "o", _cfg(), client=dask_client)
    w = tmp_path / "wide.txt"
    w.write_text("1 2 3 4 5\n")
    with pytest.raises(InputError, match="cannot infer the meaning of 5 columns"):
        run_job([w], tmp_path / "o", _cfg(), client=dask_client)
    assert not (tmp_path / "o" / "points.laz").exists()


def test_single_point_and_flat_scans(tmp_path, dask_client):
    one = write_las(tmp_path / "one.las", np.array([[10.0, 20.0, 1.0]]))
    rep = run_job([one], tmp_path / "o1", _cfg(), client=dask_client, log=lambda m: None)
    assert rep["points_out"] == 1 and rep["blocks"]["run"] == 1
    flat = np.c_[np.linspace(0, 10, 500), np.full(500, 3.0), np.zeros(500)]
    p = write_las(tmp_path / "flat.las", flat)
    rep = run_job([p], tmp_path / "o2", _cfg(), client=dask_client, log=lambda m: None)
    assert rep["points_out"] == 500
    shutil.rmtree(tmp_path / "o1")


def test_feature_dimensions_in_points_laz(tmp_path, dask_client, rng):
    """The output contract's feature dims: a ground plane gets n = +z, a wall n_z = 0."""
    ground = np.c_[rng.uniform(0, 20, (6000, 2)), rng.normal(0, 0.01, 6000)]
    wall = np.c_[rng.uniform(0, 20, 3000), np.full(3000, 25.0), rng.uniform(0, 8, 3000)]
    xyz = np.round(np.r_[ground, wall], 3)
    src = write_las(tmp_path / "scan.las", xyz)
    rep = run_job([src], tmp_path / "o", _cfg(), client=dask_client, log=lambda m: None)
    assert "features" in rep["stages"] and rep["stages"]["features"]["points_out"] == 9000
    out = laspy.read(tmp_path / "o" / "points.laz")
    dims = ("normal_x", "normal_y", "normal_z", "clutterness", "surfaceness", "curveness")
    for d in dims:
        assert np.isfinite(np.asarray(out[d])).all(), d
    n = np.c_[out["normal_x"], out["normal_y"], out["normal_z"]]
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
    inner = (xyz[:6000, 0] > 1) & (xyz[:6000, 0] < 19) & (xyz[:6000, 1] > 1) & (xyz[:6000, 1] < 19)
    assert np.median(n[:6000][inner, 2]) > 0.99
    assert np.median(np.abs(n[6000:, 2])) < 0.05
    # plane points: surface-ness dominates clutter-ness (eq 3-2)
    s = np.asarray(out["surfaceness"])[:6000][inner]
    c = np.asarray(out["clutterness"])[:6000][inner]
    assert np.mean(s > c) > 0.95


# ---------------------------------------------------------------- issue 16
def _damaged(tmp_path):
    from pipeline.engine.graph import PACKAGED_MODEL_GEOMETRY

    with np.load(PACKAGED_MODEL_GEOMETRY, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["regional_node"] = arrays["regional_node"][:, :100]
    p = tmp_path / "m.npz"
    np.savez(p, **arrays)
    return p


@pytest.mark.parametrize("what", ["model", "class_map", "scheduler", "colour"])
def test_model_class_map_and_scheduler_are_checked_before_any_work(tmp_path, what):
    """Defect 10: these were found only after the ingest (a bad model inside a worker)."""
    import socket

    from pipeline.errors import ConfigError, JobError

    xyz = np.random.default_rng(0).uniform(0, 10, (300, 3))
    src = write_las(tmp_path / "a.las", xyz, point_format=6)  # no RGB
    kw: dict = {}
    if what == "model":
        kw, err, match = {"mcrf.model_file": str(_damaged(tmp_path))}, InputError, r"m\.npz"
    elif what == "class_map":
        kw, err, match = {"mcrf.class_map": str(tmp_path / "none.toml")}, Exception, "none.toml"
    elif what == "colour":  # a colour model for inputs without RGB
        from pipeline.engine.graph import PACKAGED_MODEL

        kw, err, match = {"mcrf.model_file": str(PACKAGED_MODEL)}, InputError, "no RGB"
    else:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        kw = {"graph.scheduler": f"tcp://127.0.0.1:{port}", "graph.connect_timeout": 1.0}
        err, match = JobError, "cannot reach the dask scheduler"
    cfg = _cfg(**kw)
    with pytest.raises(err, match=match) as ei:
        run_job([src], tmp_path / "o", cfg, log=lambda m: None)
    assert isinstance(ei.value, InputError | ConfigError | JobError)
    assert not (tmp_path / "o" / "tiles.zarr").exists()  # no ingest happened


def _extra_records_las(tmp_path):
    import struct

    xyz = np.random.default_rng(7).uniform(0, 100, (5523, 3)).round(3)
    p = write_las(tmp_path / "extra.las", xyz, point_format=7)
    b = bytearray(p.read_bytes())
    struct.pack_into("<Q", b, 247, 4523)  # the LAS 1.4 point count
    p.write_bytes(bytes(b))
    return p


def test_extra_records_fail_the_cli_or_are_reported_as_warnings(tmp_path, capsys, dask_client):
    """Defect 3: 5,523 records under a header of 4,523 lost 1,000 points without a word."""
    from pipeline.cli import main

    src = _extra_records_las(tmp_path)
    assert main(["run", str(src), "--out", str(tmp_path / "o"), "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert "1000 more point records than its header's count 4523" in err
    assert 'extra_points = "header"' in err and "Traceback" not in err
    cfg = _cfg(**{"ingest.extra_points": "header", "grid.divisions": 8, "grid.block": 4})
    rep = run_job([src], tmp_path / "h", cfg, client=dask_client, log=lambda m: None)
    assert rep["points_in"] == rep["points_out"] == 4523
    assert rep["inputs"][0]["ignored_points"] == 1000
    assert len(rep["warnings"]) == 1 and "1000 point records beyond" in rep["warnings"][0]
    assert json.loads((tmp_path / "h" / "report.json").read_text())["warnings"] == rep["warnings"]


def test_a_class_map_other_than_the_models_fails_before_any_work(tmp_path):
    """Found by a hostile run: --class-map oakland5 with the thesis-class model failed at the
    evaluation, after the whole job had run."""
    from pipeline.errors import ConfigError

    src = write_las(tmp_path / "a.las", np.random.default_rng(0).uniform(0, 10, (300, 3)))
    with pytest.raises(ConfigError, match=r"class_map 'oakland5' has classes .* the model's"):
        run_job([src], tmp_path / "o", _cfg(**{"mcrf.class_map": "oakland5"}), log=lambda m: None)
    assert not (tmp_path / "o").exists()


# ---------------------------------------------------------------- issue 17
@pytest.mark.parametrize(
    ("key", "value", "model_value"),
    [("mcrf.scales", [5], "[10, 30, 80]"), ("mcrf.bins", 3, "8"), ("mcrf.m", 7, "4")],
)
def test_a_training_key_in_a_run_config_is_refused_before_any_work(
    tmp_path, key, value, model_value
):
    """A run uses the model file's training keys: setting one to another value used to be
    silently ignored (and re-ran every block through the fingerprint)."""
    from pipeline.errors import ConfigError

    src = write_las(tmp_path / "a.las", np.random.default_rng(0).uniform(0, 10, (300, 3)))
    name = key.split(".")[1]
    with pytest.raises(ConfigError) as ei:
        run_job([src], tmp_path / "o", _cfg(**{key: value}), log=lambda m: None)
    msg = str(ei.value)
    assert f"[mcrf] {name} = {value!r} (the model's: {model_value})" in msg
    assert "training keys" in msg and "pipeline/models/default" in msg and "m_inference" in msg
    assert not (tmp_path / "o").exists()


def test_a_training_key_equal_to_the_model_s_is_accepted(tmp_path):
    """A config used for `urbanmodel train` can be used for the run of its model (the
    inputs have RGB: the packaged colour model)."""
    from pipeline.engine.graph import PACKAGED_MODEL
    from pipeline.engine.ingest import open_sources
    from pipeline.job import preflight
    from pipeline.model.classifier import load_model

    stored = load_model(PACKAGED_MODEL).params
    src = write_las(tmp_path / "a.las", np.random.default_rng(0).uniform(0, 10, (300, 3)))
    cfg = _cfg(**{"mcrf.scales": list(stored.scales), "mcrf.m_inference": 3})
    assert preflight(cfg, open_sources([src], cfg)) == [PACKAGED_MODEL]
