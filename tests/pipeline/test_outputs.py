"""The job's outputs assembled from the store (pipeline/outputs.py): points.laz (per-point
results land on their input points, in input order), the merged tables, rasters,
summaries and patches, streamed block by block."""

import json
import tracemalloc
from types import SimpleNamespace

import laspy
import numpy as np
import pytest
from conftest import write_las
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import pipeline.job as job_mod
import pipeline.outputs as outputs
from pipeline.config import JobConfig
from pipeline.engine.graph import GraphResult, model_path
from pipeline.engine.ingest import ingest, open_sources
from pipeline.engine.stages import Stage
from pipeline.engine.store import TileStore
from pipeline.job import evaluate_job, run_job
from pipeline.model.classifier import load_model
from pipeline.model.classmaps import load_class_map
from pipeline.outputs import (
    supervoxel_summary,
    write_patches,
    write_points,
)
from pipeline.rasters import read_raster, write_surface_models
from pipeline.report.evaluate import StreamingEvaluation, evaluation
from pipeline.report.observe import sample_store, write_job_recording
from workers.surface_models import fill_holes, surface_rasters


def test_results_follow_their_points_across_windows_and_sources(tmp_path, rng):
    parts = [np.round(rng.uniform(0, 20, (n, 3)), 3) for n in (2500, 1700)]
    paths = [write_las(tmp_path / f"s{i}.las", p) for i, p in enumerate(parts)]
    cfg = JobConfig().replace(**{"grid.divisions": 16, "grid.block": 4, "ingest.zarr_chunk": 4096})
    sources = open_sources(paths, cfg)
    store = ingest(paths, tmp_path / "t.zarr", cfg, sources=sources).store
    grid, off = store.grid, store.offsets()
    # a fake stage result per block: a unique code derived from (source, index)
    for b in range(grid.n_blocks):
        f, last = grid.block_divisions(b)
        a, e = int(off[f]), int(off[last])
        src = store.read_range("source", a, e)
        idx = store.read_range("index", a, e)
        code = (src.astype(np.int32) * 100_000 + idx).astype(np.int32)
        cls = np.where(idx % 2 == 0, 6, 64).astype(np.uint8)
        store.write_block(b, {"code": code, "classification": cls}, {"state": "done"})
    stage = Stage(
        name="fake",
        needs=(),
        provides=(),
        run=lambda ctx: {},
        point_outputs=("code", "classification"),
        laz_dims=(("code", "int32"), ("classification", "uint8")),
    )
    n = write_points(
        tmp_path / "points.laz",
        store,
        sources,
        [stage],
        range(grid.n_blocks),
        window=1000,
        laz=True,
    )
    assert n == 4200
    out = laspy.read(tmp_path / "points.laz")
    expect = np.r_[np.arange(2500), 100_000 + np.arange(1700)]
    np.testing.assert_array_equal(np.asarray(out["code"]), expect)
    idx = np.r_[np.arange(2500), np.arange(1700)]
    np.testing.assert_array_equal(np.asarray(out.classification), np.where(idx % 2 == 0, 6, 64))
    np.testing.assert_allclose(np.c_[out.x, out.y, out.z], np.concatenate(parts), atol=1e-9)
    assert not (tmp_path / "points.laz.spill").exists()
    assert not (tmp_path / "points.laz.part").exists()


# ---------------------------------------------------------------- driver memory
# The driver streams the per-point data block by block after the graph (issue 16,
# "Driver memory"): nothing in the output phase may read or build an array over
# every point of the scan.
THESIS_CODES = np.array([2, 5, 6, 11, 64])


def _whole_purity(sv, lab):
    """Super-voxel purity over every point at once (the computation before streaming)."""
    covered = sv >= 0
    _, svi = np.unique(sv[covered], return_inverse=True)
    _, lbi = np.unique(lab[covered], return_inverse=True)
    nl = int(lbi.max()) + 1
    pair = np.bincount(svi * nl + lbi, minlength=(int(svi.max()) + 1) * nl)
    return int((~covered).sum()), float(pair.reshape(-1, nl).max(axis=1).sum() / covered.sum())


@pytest.fixture(scope="module")
def fake_store(tmp_path_factory):
    """A store of 240 k labelled points in 100 blocks with fake per-point block results
    (classification codes, class indices, super-voxel ids), and its whole arrays."""
    tmp = tmp_path_factory.mktemp("fake_store")
    rng = np.random.default_rng(7)
    n = 240_000
    xyz = np.c_[rng.uniform(0, 60, (n, 2)), rng.normal(5, 2, n)].round(3) + [500_000, 0, 0]
    truth = rng.choice(np.r_[THESIS_CODES, 1], n).astype(np.uint8)  # 1: unmapped
    p = write_las(tmp / "scan.las", xyz, classification=truth)
    # small zarr chunks: a read decodes little beyond its rows
    cfg = JobConfig().replace(**{"grid.divisions": 40, "grid.block": 4, "ingest.zarr_chunk": 4096})
    store = ingest([p], tmp / "t.zarr", cfg, sources=open_sources([p], cfg)).store
    assert store.grid.n_blocks == 100
    sv_rows = []
    for b, lo, hi in store.point_blocks():
        m = hi - lo
        cls = rng.choice(THESIS_CODES, m).astype(np.uint8)
        pred = rng.integers(-1, 5, m).astype(np.int16)
        # super-voxel ids shared across neighbouring blocks (as halos give), -1 = none
        sv = np.where(rng.random(m) < 0.05, -1, rng.integers(0, 10, m) + 5 * b).astype(np.int64)
        store.write_block(
            b,
            {"classification": cls, "label": pred, "supervoxel": sv},
            {"state": "done", "points": m, "seconds": 0.1},
        )
        sv_rows.append(np.unique(sv[sv >= 0]))
    ids = np.unique(np.concatenate(sv_rows))
    for name, a in (("id", ids), ("radius", np.ones(ids.size)), ("count", np.ones(ids.size))):
        store.write_array(f"supervoxels/{name}", a, chunks=a.shape)
    whole = {
        "xyz": store.read_range("xyz", 0, store.n_points),
        "truth": store.read_range("label", 0, store.n_points),
        "classification": store.point_results("classification"),
        "pred": store.point_results("label"),
        "supervoxel": store.point_results("supervoxel"),
    }
    return store, whole, tmp


def test_streamed_outputs_equal_the_whole_array_computation(fake_store):
    store, whole, tmp = fake_store
    out = tmp / "out_equal"
    out.mkdir()
    b = store.attrs["bounds"]
    bounds = (b["mins"][0], b["mins"][1], b["maxs"][0], b["maxs"][1])
    for codes, values in (("classification", whole["classification"]), ("label", whole["truth"])):
        info = write_surface_models(
            store, codes, out, cell=0.5, dtm_codes=(2, 11), dsm_codes=(6, 2, 11), fill=3
        )
        ref = surface_rasters(
            whole["xyz"], values, cell=0.5, ground_codes=(2, 11), surface_codes=(6, 2, 11),
            bounds=bounds,
        )  # fmt: skip
        for name, r in zip(("dtm", "dsm"), ref, strict=True):
            got = read_raster(store, name)
            want = fill_holes(r, 3)
            assert got.origin == want.origin and got.cell == want.cell
            np.testing.assert_array_equal(got.z, want.z)  # NaN == NaN here
            assert info[name]["cells_with_data"] == int(np.isfinite(want.z).sum())
    # the confusion matrix and scores, summed block by block
    cmap = load_class_map("thesis")
    ref_ev = evaluation(whole["truth"], whole["pred"], cmap)
    assert ref_ev["points_unmapped"] > 0 and ref_ev["points_unclassified"] > 0
    ev = evaluate_job(store, JobConfig(), out)
    assert {k: v for k, v in ev.items() if k != "model"} == ref_ev
    parts = StreamingEvaluation(cmap)  # any split gives the same result
    for lo, hi in ((0, 1), (1, 1), (1, 99_999), (99_999, len(whole["pred"]))):
        parts.add(whole["truth"][lo:hi], whole["pred"][lo:hi])
    assert parts.result() == ref_ev
    # super-voxel purity: (super-voxel, label) pairs summed over the blocks
    uncovered, purity = _whole_purity(whole["supervoxel"], whole["truth"].astype(np.int64))
    s = supervoxel_summary(store)
    assert s["uncovered_points"] == uncovered and s["purity"] == purity
    # the recording's sample: store-ordered rows of the store's arrays, the same per seed
    sm = sample_store(
        store, 5000, np.random.default_rng([0, 7]), ("xyz", "label"), ("classification",)
    )
    pos = sm["_pos"]
    assert pos.size == 5000 and np.all(np.diff(pos) > 0)
    np.testing.assert_array_equal(sm["xyz"], whole["xyz"][pos])
    np.testing.assert_array_equal(sm["label"], whole["truth"][pos])
    np.testing.assert_array_equal(sm["result:classification"], whole["classification"][pos])
    again = sample_store(store, 5000, np.random.default_rng([0, 7]), ("xyz",))
    np.testing.assert_array_equal(again["_pos"], pos)
    everything = sample_store(store, 10**7, np.random.default_rng(1), ("xyz",))
    np.testing.assert_array_equal(everything["_pos"], np.arange(store.n_points))


def test_the_sample_is_uniform_over_blocks(fake_store):
    """Each point's chance of being drawn is budget / n, whatever its block."""
    store, _, _ = fake_store
    n, budget, runs = store.n_points, 12_000, 10
    hits = np.zeros(n)
    for s in range(runs):
        hits[sample_store(store, budget, np.random.default_rng(s), ())["_pos"]] += 1
    blocks = store.point_blocks()
    per_block = np.array([hits[lo:hi].sum() / (hi - lo) for _, lo, hi in blocks])
    sizes = np.array([hi - lo for _, lo, hi in blocks])
    expect = runs * budget / n
    # binomial sd of a block's rate: sqrt(expect / size); every block within 5 sd
    assert np.all(np.abs(per_block - expect) < 5 * np.sqrt(expect / sizes))
    assert hits.sum() == runs * budget


def test_output_phase_memory_is_bounded_by_a_block_not_the_scan(fake_store, monkeypatch):
    """tracemalloc peak of each output function against the largest block: the whole
    scan's coordinates alone (N x 24 bytes, 5.8 MB) would break the bound.

    The DTM/DSM maps are drawn by a stub here: a map is at least 800 px on its long
    side (2-8 MB of pixels, bounded by the raster's cells, not by the points;
    tests/pipeline/report/test_drawing.py tests it)."""
    import pipeline.rasters as rasters_mod

    monkeypatch.setattr(
        rasters_mod, "elevation_map", lambda z, *a, **k: np.zeros((*z.shape, 3), np.uint8)
    )
    store, _, tmp = fake_store
    out = tmp / "out_memory"
    out.mkdir()
    largest = max(hi - lo for _, lo, hi in store.point_blocks())
    assert largest * 20 < store.n_points
    n_xyz = store.n_points * 24
    cfg = JobConfig().replace(**{"recording.point_budget": 2000})
    raster_kw = {"cell": 0.5, "dtm_codes": (2, 11), "dsm_codes": (6, 2, 11), "fill": 3}
    calls = {
        "rasters": lambda: write_surface_models(store, "classification", out, **raster_kw),
        "rasters_truth": lambda: write_surface_models(store, "label", out, **raster_kw),
        "evaluate": lambda: evaluate_job(store, cfg, out),
        "supervoxels": lambda: supervoxel_summary(store),
        "recording": lambda: write_job_recording(
            out / "recording.rrd", store, cfg, GraphResult(stages=["mcrf"])
        ),
    }
    peaks = {}
    for name, fn in calls.items():
        # warm: imports, the model file, caches; twice, since the recording's second
        # call grows an interpreter table once (a single 3.7 MB block, whatever the scan)
        fn()
        fn()
        tracemalloc.start()
        try:
            fn()
            peaks[name] = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
    # a block's arrays at up to 400 bytes a point, plus 1 MB for the rasters (120 x 120
    # cells), the tables, zarr's decoding and the model
    bound = 400 * largest + (1 << 20)
    assert bound < n_xyz / 2
    over = {k: v for k, v in peaks.items() if v >= bound}
    assert not over, f"peaks {over} above {bound} bytes (the scan's xyz: {n_xyz})"


def test_a_job_reads_no_whole_scan_array_after_its_graph(tmp_path, dask_client, rng, monkeypatch):
    """After the graph, every read of per-point data is at most one block long, and
    ``point_results`` (every block's output concatenated) is never called; the
    report's metrics and rasters are those of the whole arrays."""
    n = 6000
    xyz = np.round(np.c_[rng.uniform(0, 30, (n, 2)), rng.uniform(0, 8, n)], 3)
    xyz[: n // 3, 2] = rng.normal(0, 0.02, n // 3)  # some ground
    src = write_las(
        tmp_path / "scan.las",
        xyz + [500_000, 4_000_000, 10],
        rgb=rng.integers(0, 65535, (n, 3)),
        classification=rng.choice(THESIS_CODES, n),
    )
    cfg = JobConfig().replace(
        **{"grid.divisions": 40, "grid.block": 10, "grid.halo": 1.0, "graph.progress": False,
           "recording.point_budget": 1500}
    )  # fmt: skip
    guard = {"on": False, "limit": 0, "reads": 0}
    real_range, real_ranges = TileStore.read_range, TileStore.read_ranges
    real_graph = job_mod.run_graph

    def check(name, lo, hi):
        if guard["on"]:
            guard["reads"] += 1
            assert hi - lo <= guard["limit"], f"read of {name} rows {lo}:{hi} after the graph"

    def read_range(self, name, start, stop):
        check(name, start, stop)
        return real_range(self, name, start, stop)

    def read_ranges(self, requests):
        for name, lo, hi in requests:
            check(name, lo, hi)
        return real_ranges(self, requests)

    def point_results(self, name):
        raise AssertionError(f"point_results({name!r}) builds an array of every point")

    def run_graph(store, *a, **kw):
        res = real_graph(store, *a, **kw)
        off, grid = store.offsets(), store.grid
        spans = [grid.block_divisions(b) for b in range(grid.n_blocks)]
        guard["limit"] = max(int(off[last] - off[f]) for f, last in spans)
        guard["on"] = True
        return res

    monkeypatch.setattr(TileStore, "read_range", read_range)
    monkeypatch.setattr(TileStore, "read_ranges", read_ranges)
    monkeypatch.setattr(TileStore, "point_results", point_results)
    monkeypatch.setattr(job_mod, "run_graph", run_graph)
    rep = run_job([src], tmp_path / "o", cfg, client=dask_client, log=lambda m: None)
    assert guard["on"] and guard["reads"] > 0 and guard["limit"] * 4 < n
    assert rep["state"] == "done" and "metrics" in rep and "rasters" in rep
    assert rep["recording"]["predicted"] == 1500 and "error_rate" in rep["recording"]
    monkeypatch.undo()
    # the streamed results are those of the whole arrays
    store = TileStore.open(tmp_path / "o" / "tiles.zarr")
    truth = store.read_range("label", 0, store.n_points)
    cmap = load_model(model_path(cfg, store.fields)).class_map
    ref = evaluation(truth, store.point_results("label"), cmap)
    assert {k: v for k, v in rep["metrics"].items() if k != "model"} == json_round_trip(ref)
    b = store.attrs["bounds"]
    o = cfg.output
    dtm, dsm = surface_rasters(
        store.read_range("xyz", 0, store.n_points), store.point_results("classification"),
        cell=o.raster_cell, ground_codes=tuple(o.dtm_codes), surface_codes=tuple(o.dsm_codes),
        bounds=(b["mins"][0], b["mins"][1], b["maxs"][0], b["maxs"][1]),
    )  # fmt: skip
    for name, r in (("dtm", dtm), ("dsm", dsm)):
        np.testing.assert_array_equal(read_raster(store, name).z, fill_holes(r, o.raster_fill).z)


def json_round_trip(d):
    return json.loads(json.dumps(d))


def test_patches_json_written_in_chunks_is_the_one_document(tmp_path, rng, fake_store):
    """``patches.json`` encoded a chunk of patches at a time has the bytes of one
    ``json.dumps`` of every record (the encoding before it was chunked)."""
    n = 11
    hull_count = rng.integers(3, 7, n)
    patches = {
        "id": np.arange(n) * 7, "division": rng.integers(0, 99, n), "class": rng.choice([2, 6], n),
        "normal": rng.normal(size=(n, 3)), "offset": rng.normal(size=n),
        "count": rng.integers(10, 999, n), "centroid": rng.normal(size=(n, 3)),
        "rms": rng.random(n), "area": rng.random(n) * 9, "hypotheses": rng.integers(1, 50, n),
        "rectangle": rng.normal(size=(n, 4, 3)), "hull_count": hull_count,
        "hull": rng.normal(size=(int(hull_count.sum()), 3)),
    }  # fmt: skip
    hptr = np.r_[0, np.cumsum(hull_count)]
    rnd = {"normal": 7, "offset": 5, "centroid": 4, "rms": 5, "area": 5, "rectangle": 4}
    keys = ["id", "division", "class", "normal", "offset", "count", "centroid", "rms", "area"]
    keys += ["hypotheses", "rectangle"]
    whole = {
        "patches": [
            {
                **{
                    k: (np.round(patches[k][i], rnd[k]) if k in rnd else patches[k][i]).tolist()
                    for k in keys
                },
                "hull": np.round(patches["hull"][hptr[i] : hptr[i + 1]], 4).tolist(),
            }
            for i in range(n)
        ]
    }
    for chunk in (1, 3, 11, 100):
        d = tmp_path / str(chunk)
        d.mkdir()
        write_patches(patches, d, chunk=chunk)
        assert (d / "patches.json").read_text() == json.dumps(whole) + "\n"
        # the same table read from a store by pieces: the same two files, byte for byte
        store = fake_store[0]
        try:
            for k, v in patches.items():
                store.write_array(f"patches/{k}", v, chunks=(5, *v.shape[1:]))
            s = tmp_path / f"store{chunk}"
            s.mkdir()
            write_patches(store, s, chunk=chunk)
        finally:
            store.remove_group("patches")
        for f in ("patches.json", "patches.ply"):
            assert (s / f).read_bytes() == (d / f).read_bytes(), (chunk, f)
        assert sorted(q.name for q in s.iterdir()) == ["patches.json", "patches.ply"]
    empty = {k: v[:0] for k, v in patches.items()}
    write_patches(empty, tmp_path)
    assert json.loads((tmp_path / "patches.json").read_text()) == {"patches": []}
    ply = (tmp_path / "patches.ply").read_bytes()
    assert b"element vertex 0\n" in ply and b"element face 0\n" in ply


@pytest.mark.parametrize("chunk", [1, 7, 1 << 18])
def test_merged_tables_are_streamed_in_whole_chunks_and_equal_the_concatenation(
    tmp_path, monkeypatch, chunk
):
    """merge_tables holds one block's table and one chunk, not a job-wide table."""
    rng = np.random.default_rng(5)
    p = write_las(tmp_path / "s.las", rng.uniform(0, 40, (3000, 3)))
    cfg = JobConfig().replace(**{"grid.divisions": 8, "grid.block": 2})
    store = ingest([p], tmp_path / "t.zarr", cfg, sources=open_sources([p], cfg)).store
    blocks = [b for b, _, _ in store.point_blocks()]
    want: dict[str, list[np.ndarray]] = {"sv_id": [], "sv_normal": [], "patch_hull": []}
    for b in blocks:
        k = int(rng.integers(0, 6))  # some blocks have empty tables
        t = {
            "sv_id": np.arange(k, dtype=np.int64) + 100 * b,
            "sv_normal": rng.normal(size=(k, 3)),
            "patch_hull": rng.normal(size=(int(rng.integers(0, 9)), 2)),
        }
        store.write_block(b, t, {"state": "done", "points": 1})
        for n, a in t.items():
            want[n].append(a)
    monkeypatch.setattr(outputs, "TABLE_CHUNK", chunk)
    stage = SimpleNamespace(table_outputs=tuple(want))
    rows = outputs.merge_tables(store, [stage], blocks)
    assert rows == {"supervoxels": sum(a.shape[0] for a in want["sv_id"])}
    got = store.read_group("supervoxels")
    np.testing.assert_array_equal(got["id"], np.concatenate(want["sv_id"]))
    np.testing.assert_array_equal(got["normal"], np.concatenate(want["sv_normal"]))
    np.testing.assert_array_equal(
        store.read_group("patches")["hull"], np.concatenate(want["patch_hull"])
    )


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    values=st.lists(st.floats(-1e6, 1e6, allow_nan=False), min_size=0, max_size=300),
    rows=st.integers(1, 50),
    ties=st.booleans(),
)
def test_streamed_median_is_numpys(fake_store, values, rows, ties):
    store = fake_store[0]
    v = np.round(np.asarray(values, dtype=np.float64), 0 if ties else 6)
    try:
        store.write_array("scratch/v", v, chunks=(max(1, v.size),))
        got = outputs.streamed_median(store, "scratch/v", rows=rows)
    finally:
        store.remove_group("scratch")
    assert got == (float(np.median(v)) if v.size else None)


def test_streamed_tables_give_the_whole_tables_results(fake_store, monkeypatch):
    """Purity through buckets of a few super-voxels, the table read by small pieces, and
    the recording's super-voxels chosen piece by piece: the whole-array results."""
    from pipeline.report.observe import supervoxel_region

    store, whole, _ = fake_store
    n_sv = store.array_shape("supervoxels/id")[0]
    seed = np.c_[np.random.default_rng(5).uniform(0, 60, (n_sv, 2)), np.zeros(n_sv)]
    store.write_array("supervoxels/seed", seed + [500_000, 0, 0], chunks=(64, 3))
    try:
        _streamed_tables_check(store, whole, monkeypatch, supervoxel_region)
    finally:
        store._remove("supervoxels/seed")  # the module's other tests' table


def _streamed_tables_check(store, whole, monkeypatch, supervoxel_region):
    want = supervoxel_summary(store)
    region_want = {
        r: supervoxel_region(store, r, 40) for r in ((), (500_010.0, 10.0, 500_030.0, 25.0))
    }
    uncovered, purity = _whole_purity(whole["supervoxel"], whole["truth"].astype(np.int64))
    assert want["purity"] == purity and want["uncovered_points"] == uncovered
    monkeypatch.setattr(outputs, "_PAIRS_PER_BUCKET", 7)
    monkeypatch.setattr(outputs, "TABLE_CHUNK", 13)
    assert supervoxel_summary(store) == want
    t = store.read_group("supervoxels", ("id", "radius"))
    assert want["radius_median_m"] == float(np.median(t["radius"]))
    for r, w in region_want.items():
        got = supervoxel_region(store, r, 40)
        assert w is not None and got is not None and sorted(got) == sorted(w)
        for k in w:
            np.testing.assert_array_equal(got[k], w[k])
            assert got[k].dtype == w[k].dtype
        # the whole-table choice: the 40 seeds nearest the centre, in table order
        seed = store.read_group("supervoxels", ("seed",))["seed"].reshape(-1, 3)
        if not r:
            c = (seed[:, :2].min(axis=0) + seed[:, :2].max(axis=0)) / 2
            pick = np.sort(np.argsort(np.abs(seed[:, :2] - c).max(axis=1), kind="stable")[:40])
            np.testing.assert_array_equal(got["seed"], seed[pick])
