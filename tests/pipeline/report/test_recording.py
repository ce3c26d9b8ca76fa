"""Tests of the rerun recording sink (pipeline/report/recording.py), read back with
RrdReader and pipeline/report/rrd_reader.py."""

from __future__ import annotations

import os
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
from rerun.chunk import Chunk, RrdReader

from pipeline.classes import CLASSES, code_to_index
from pipeline.errors import ConfigError
from pipeline.report.recording import ORIGIN_ENTITY, UNCLASSIFIED_CLASS_ID, Recording
from pipeline.report.rrd_reader import read_origin, read_points, read_recording

ORIGIN = np.array([321_000.0, 5_812_000.0, 40.0])


def _cloud(n: int, seed: int = 1) -> np.ndarray:
    """A UTM-sized cloud: a 200 m x 200 m x 30 m box at ORIGIN, float64."""
    rng = np.random.default_rng(seed)
    return ORIGIN + rng.random((n, 3)) * [200.0, 200.0, 30.0]


def _write_points(path: Path, xyz: np.ndarray, *, budget: int, seed: int = 0) -> int:
    with Recording(path, point_budget=budget, seed=seed) as rec:
        rec.set_origin(ORIGIN)
        return rec.log_points("world/points", xyz)


# --- a full recording ----------------------------------------------------------


@dataclass(frozen=True)
class Full:
    path: Path
    xyz: np.ndarray
    logged: int
    failed: list[int]
    n_blocks: int
    seconds: np.ndarray


@pytest.fixture(scope="module")
def full(tmp_path_factory: pytest.TempPathFactory) -> Full:
    """A recording with every kind of content, written once for the module."""
    path = tmp_path_factory.mktemp("rec") / "recording.rrd"
    n = 50_000
    xyz = _cloud(n)
    rng = np.random.default_rng(2)
    rgb16 = rng.integers(0, 65536, size=(n, 3), dtype=np.uint16)
    codes = rng.choice(np.array([1, 2, 5, 6, 11, 64], dtype=np.uint8), size=n)
    ids = code_to_index(codes)
    n_blocks = 500
    block_ids = np.arange(n_blocks)
    start = np.linspace(0.0, 120.0, n_blocks)
    seconds = rng.uniform(0.5, 3.0, n_blocks)
    points = rng.integers(1_000, 50_000, n_blocks)
    states = ["done"] * n_blocks
    failed = [3, 77, 200, 499]
    for b in failed:
        states[b] = "failed"
    seconds[10] = 0.0  # a block with no work: no points-per-second sample
    mins = np.array([[0.0, 0.0, 0.0], [100.0, 0.0, 0.0]]) + ORIGIN
    maxs = mins + np.array([100.0, 100.0, 30.0])
    with Recording(path, point_budget=20_000, seed=7) as rec:
        rec.set_origin(ORIGIN)
        rec.log_classes(CLASSES)
        logged = rec.log_points("world/points", xyz, rgb=rgb16, class_ids=ids, radii=0.05)
        rec.log_grid(
            "world/grid",
            x0=ORIGIN[0],
            y0=ORIGIN[1],
            dx=0.5,
            dy=0.5,
            nx=400,
            ny=400,
            z=ORIGIN[2],
            every=10,
            block=(100, 200),
        )
        rec.log_block_timings("timings", block_ids, start, seconds, points, states)
        rec.log_text("report", "# Job report\n\n500 blocks, 4 failed.")
        rec.log_boxes("world/blocks", mins, maxs, labels=["0", "1"], colours=(255, 0, 0))
    return Full(path, xyz, logged, failed, n_blocks, seconds)


def test_full_recording_has_footer_after_context_exit(full: Full) -> None:
    path = full.path
    # RrdReader warns "RRD file has no footer" for unfinished files; -W error would raise.
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        entries = RrdReader(path).recordings()
    assert [e.application_id for e in entries] == ["urbanmodel"]
    # read_recording(require_complete=True) agrees.
    assert read_recording(path, require_complete=True)


def test_full_recording_entities_and_counts(full: Full) -> None:
    path = full.path
    got = read_recording(path)
    assert set(got) == {
        "world",
        ORIGIN_ENTITY,
        "world/points",
        "world/grid",
        "world/grid/blocks",
        "world/blocks",
        "timings/seconds",
        "timings/points_per_second",
        "timings/failed",
        "timings/events",
        "report",
    }
    assert got["world"] == {"ViewCoordinates:xyz": 1, "AnnotationContext:context": 1}
    assert got[ORIGIN_ENTITY] == {
        "TextDocument:text": 1,
        "TextDocument:media_type": 1,
        "origin": 3,
    }

    pts = got["world/points"]
    assert full.logged == 20_000
    assert pts["Points3D:positions"] == 20_000
    assert pts["Points3D:colors"] == 20_000
    assert pts["Points3D:class_ids"] == 20_000
    assert pts["Points3D:radii"] == 1  # one radius for all points

    # 400 divisions, every 10th line -> 41 lines per axis; blocks of 100 x 200
    # divisions -> 5 + 3 lines.
    assert got["world/grid"]["LineStrips3D:strips"] == 82
    assert got["world/grid/blocks"]["LineStrips3D:strips"] == 8

    n_failed = len(full.failed)
    n_ok = full.n_blocks - n_failed
    assert got["timings/seconds"]["Scalars:scalars"] == n_ok
    assert got["timings/points_per_second"]["Scalars:scalars"] == n_ok - 1  # block 10 took 0 s
    assert got["timings/failed"]["Scalars:scalars"] == n_failed
    assert got["timings/events"]["TextLog:text"] == n_failed
    assert got["timings/events"]["TextLog:level"] == n_failed
    for e in ("seconds", "points_per_second", "failed"):
        assert got[f"timings/{e}"]["SeriesPoints:names"] == 1

    assert got["report"] == {"TextDocument:text": 1, "TextDocument:media_type": 1}
    assert got["world/blocks"]["Boxes3D:half_sizes"] == 2
    assert got["world/blocks"]["Boxes3D:labels"] == 2


def test_full_recording_values(full: Full) -> None:
    """Spot-check stored values with the chunk API: classes, timelines, failed blocks."""
    path = full.path
    by_entity: dict[str, list[Chunk]] = {}
    for chunk in RrdReader(path).stream():
        by_entity.setdefault(chunk.entity_path, []).append(chunk)

    # The series style (static, via the micro-batcher) and the scalars (send_columns)
    # are separate chunks, in no guaranteed file order.
    (failed_chunk,) = [c for c in by_entity["/timings/failed"] if "block" in c.timeline_names]
    batch = failed_chunk.to_record_batch()
    assert batch.column("block").to_pylist() == full.failed
    got = [v[0] for v in batch.column("Scalars:scalars").to_pylist()]
    np.testing.assert_allclose(got, full.seconds[full.failed])
    assert set(failed_chunk.timeline_names) == {"block", "step", "job_time"}
    # job_time is a duration timeline: the block starts, in ns.
    starts = np.linspace(0.0, 120.0, full.n_blocks)[full.failed]
    job_time = batch.column("job_time").cast("int64").to_numpy()
    np.testing.assert_allclose(job_time, starts * 1e9, atol=1)

    events = by_entity["/timings/events"][0].to_record_batch()
    texts = [v[0] for v in events.column("TextLog:text").to_pylist()]
    assert texts[0].startswith("block 3 failed after")

    ctx = None
    for chunk in by_entity["/world"]:
        b = chunk.to_record_batch()
        if "AnnotationContext:context" in b.schema.names:
            (ctx,) = b.column("AnnotationContext:context").to_pylist()[0]  # one instance
    assert ctx is not None
    labels = {c["class_id"]: c["class_description"]["info"]["label"] for c in ctx}
    assert labels == {**{c.index: c.name for c in CLASSES}, UNCLASSIFIED_CLASS_ID: "unclassified"}

    grid_colours = {
        e: by_entity[e][0].to_record_batch().column("LineStrips3D:colors").to_pylist()[0]
        for e in ("/world/grid", "/world/grid/blocks")
    }
    assert grid_colours["/world/grid"] != grid_colours["/world/grid/blocks"]

    pts = by_entity["/world/points"][0].to_record_batch()
    ids = np.array(pts.column("Points3D:class_ids").to_pylist()[0])
    assert set(np.unique(ids)) <= {*range(len(CLASSES)), UNCLASSIFIED_CLASS_ID}
    assert (ids == UNCLASSIFIED_CLASS_ID).any()  # LAS code 1 -> -1 -> 255


def test_full_recording_positions_are_a_subset_relative_to_origin(
    full: Full,
) -> None:
    path, xyz = full.path, full.xyz
    np.testing.assert_array_equal(read_origin(path), ORIGIN)
    rel = read_points(path, "world/points")
    assert rel.dtype == np.float32 and rel.shape == (20_000, 3)
    # Relative positions are small: inside the 200 x 200 x 30 m box.
    assert rel.min() >= 0.0 and rel[:, :2].max() <= 200.0 and rel[:, 2].max() <= 30.0
    absolute = read_points(path, "world/points", absolute=True)
    # Every logged point is one of the input points (to float32 precision).
    expected = (xyz - ORIGIN).astype(np.float32)
    rows = {tuple(r) for r in expected}
    assert all(tuple(r) in rows for r in rel)
    # ... and absolute = relative + origin, within float32 rounding of the relative part.
    assert np.abs(absolute - (rel.astype(np.float64) + ORIGIN)).max() == 0.0


# --- points ------------------------------------------------------------------


def test_points_decimated_exactly_to_budget_and_in_input_order(tmp_path: Path) -> None:
    xyz = _cloud(10_000)
    path = tmp_path / "r.rrd"
    assert _write_points(path, xyz, budget=1_000) == 1_000
    assert read_recording(path)["world/points"]["Points3D:positions"] == 1_000
    got = read_points(path, "world/points", absolute=True)
    # The subsample keeps input order: map back to input rows and check monotonicity.
    expected = (xyz - ORIGIN).astype(np.float32).astype(np.float64) + ORIGIN
    index = {tuple(r): i for i, r in enumerate(expected)}
    rows = np.array([index[tuple(r)] for r in got])
    assert np.all(np.diff(rows) > 0)
    np.testing.assert_allclose(got, xyz[rows], atol=1e-3)


def test_points_decimation_is_deterministic_for_a_seed(tmp_path: Path) -> None:
    xyz = _cloud(5_000)
    a, b, c = (tmp_path / f"{k}.rrd" for k in "abc")
    _write_points(a, xyz, budget=500, seed=3)
    _write_points(b, xyz, budget=500, seed=3)
    _write_points(c, xyz, budget=500, seed=4)
    pa, pb, pc = (read_points(p, "world/points") for p in (a, b, c))
    np.testing.assert_array_equal(pa, pb)
    assert not np.array_equal(pa, pc)


def test_points_under_budget_all_kept_exactly(tmp_path: Path) -> None:
    xyz = _cloud(300)
    path = tmp_path / "r.rrd"
    assert _write_points(path, xyz, budget=1_000) == 300
    rel = read_points(path, "world/points")
    np.testing.assert_array_equal(rel, (xyz - ORIGIN).astype(np.float32))
    # float32 relative positions keep sub-millimetre precision at UTM scale.
    np.testing.assert_allclose(
        read_points(path, "world/points", absolute=True), xyz, rtol=0, atol=1e-4
    )


def test_points_non_finite_rows_are_dropped_before_decimation(tmp_path: Path) -> None:
    xyz = _cloud(1_000)
    xyz[::10, 0] = np.nan
    xyz[5, 2] = np.inf
    finite = np.isfinite(xyz).all(axis=1)
    path = tmp_path / "r.rrd"
    with Recording(path, point_budget=10_000) as rec:
        rec.set_origin(ORIGIN)
        rgb = np.zeros((1_000, 3), np.uint8)
        assert rec.log_points("world/points", xyz, rgb=rgb) == int(finite.sum()) == 899
    rel = read_points(path, "world/points")
    np.testing.assert_array_equal(rel, (xyz[finite] - ORIGIN).astype(np.float32))
    assert read_recording(path)["world/points"]["Points3D:colors"] == 899
    # With a budget, exactly the budget of finite points is logged.
    with Recording(path, point_budget=100) as rec:
        rec.set_origin(ORIGIN)
        assert rec.log_points("world/points", xyz) == 100
    assert np.isfinite(read_points(path, "world/points")).all()


def test_zero_points_is_fine(tmp_path: Path) -> None:
    path = tmp_path / "r.rrd"
    with Recording(path) as rec:
        empty = np.zeros((0, 3))
        assert rec.log_points("world/empty", empty, rgb=np.zeros((0, 3), np.uint16)) == 0
        assert rec.log_points("world/nan", np.full((4, 3), np.nan)) == 0
        assert rec.origin is None  # no geometry, no automatic origin
    got = read_recording(path)
    assert got["world/empty"]["Points3D:positions"] == 0
    assert got["world/nan"]["Points3D:positions"] == 0
    assert read_points(path, "world/empty").shape == (0, 3)
    assert read_origin(path) is None


def test_zero_budget_logs_no_points(tmp_path: Path) -> None:
    path = tmp_path / "r.rrd"
    with Recording(path, point_budget=0) as rec:
        assert rec.log_points("world/points", _cloud(10)) == 0
    assert read_recording(path)["world/points"]["Points3D:positions"] == 0


def test_points_rgb_conversion(tmp_path: Path) -> None:
    path = tmp_path / "r.rrd"
    xyz = _cloud(3)
    rgb16 = np.array([[65535, 0, 256], [512, 1024, 65280], [0, 0, 0]], dtype=np.uint16)
    rgb8_in_16 = np.array([[255, 0, 10], [1, 2, 3], [4, 5, 6]], dtype=np.uint16)
    with Recording(path, point_budget=10) as rec:
        rec.set_origin(ORIGIN)
        rec.log_points("world/a", xyz, rgb=rgb16)
        rec.log_points("world/b", xyz, rgb=rgb8_in_16)
        rec.log_points("world/c", xyz, rgb=rgb16.astype(np.uint8))
    colours: dict[str, list[int]] = {}
    for chunk in RrdReader(path).stream():
        b = chunk.to_record_batch()
        if "Points3D:colors" in b.schema.names:
            colours[chunk.entity_path] = b.column("Points3D:colors").to_pylist()[0]

    def rgba(rgb: np.ndarray) -> list[int]:
        r, g, bl = (rgb.astype(np.uint32)[:, i] for i in range(3))
        return ((r << 24) | (g << 16) | (bl << 8) | 0xFF).tolist()

    assert colours["/world/a"] == rgba(rgb16 >> 8)
    assert colours["/world/b"] == rgba(rgb8_in_16)
    assert colours["/world/c"] == rgba(rgb16.astype(np.uint8))


def test_points_automatic_origin_and_own_origin(tmp_path: Path) -> None:
    path = tmp_path / "r.rrd"
    xyz = _cloud(50)
    shift = np.array([1_000.0, 0.0, 0.0])
    other = xyz + shift
    own = ORIGIN + shift
    with Recording(path) as rec:
        rec.log_points("world/a", xyz)  # sets the world origin from this cloud
        assert rec.origin is not None
        np.testing.assert_array_equal(rec.origin, np.floor(xyz.min(axis=0)))
        rec.log_points("world/b", other, origin=own)
        with pytest.raises(ValueError, match="set once"):
            rec.set_origin(ORIGIN)
    np.testing.assert_array_equal(read_origin(path), np.floor(xyz.min(axis=0)))
    np.testing.assert_allclose(read_points(path, "world/a", absolute=True), xyz, atol=1e-4)
    np.testing.assert_allclose(read_points(path, "world/b", absolute=True), other, atol=1e-4)
    np.testing.assert_allclose(
        read_points(path, "world/b"), (other - own).astype(np.float32), atol=0
    )
    assert read_recording(path)["world/b"]["Transform3D:translation"] == 1


def test_points_bad_inputs(tmp_path: Path) -> None:
    with Recording(tmp_path / "r.rrd") as rec:
        with pytest.raises(ValueError, match="world/p"):
            rec.log_points("world/p", np.zeros((5, 4)))
        with pytest.raises(ValueError, match="rgb"):
            rec.log_points("world/p", np.zeros((5, 3)), rgb=np.zeros((4, 3), np.uint8))
        with pytest.raises(TypeError, match="uint8 or uint16"):
            rec.log_points("world/p", np.zeros((5, 3)), rgb=np.zeros((5, 3), np.float32))
        with pytest.raises(ValueError, match="class_ids"):
            rec.log_points("world/p", np.zeros((5, 3)), class_ids=np.zeros(4, np.int16))
        with pytest.raises(ValueError, match="entity"):
            rec.log_points("", np.zeros((5, 3)))


def test_writing_200k_points_is_fast(tmp_path: Path) -> None:
    xyz = _cloud(1_000_000)
    rgb = np.random.default_rng(0).integers(0, 65536, size=(1_000_000, 3), dtype=np.uint16)
    ids = np.random.default_rng(0).integers(-1, 5, size=1_000_000)
    path = tmp_path / "r.rrd"
    t0 = time.perf_counter()
    with Recording(path) as rec:
        rec.set_origin(ORIGIN)
        assert rec.log_points("world/points", xyz, rgb=rgb, class_ids=ids, radii=0.03) == 200_000
    elapsed = time.perf_counter() - t0
    assert elapsed < 1.0, f"writing 200k of 1M points took {elapsed:.2f} s"
    assert read_recording(path)["world/points"]["Points3D:positions"] == 200_000


# --- grid, timings, boxes ----------------------------------------------------


def test_grid_auto_every_and_border_always_drawn(tmp_path: Path) -> None:
    path = tmp_path / "r.rrd"
    with Recording(path) as rec:
        rec.set_origin([0.0, 0.0, 0.0])
        # every=0: 400 divisions -> step 4 -> 101 lines per axis.
        rec.log_grid("world/auto", x0=0, y0=0, dx=1, dy=1, nx=400, ny=400, every=0)
        # 10 divisions every 3rd: lines 0, 3, 6, 9 and the border 10.
        rec.log_grid("world/odd", x0=0, y0=0, dx=2, dy=1, nx=10, ny=10, every=3)
        with pytest.raises(ValueError, match="dx"):
            rec.log_grid("world/bad", x0=0, y0=0, dx=0, dy=1, nx=1, ny=1)
    got = read_recording(path)
    assert got["world/auto"]["LineStrips3D:strips"] == 202
    assert got["world/odd"]["LineStrips3D:strips"] == 10
    assert "world/auto/blocks" not in got
    strips = None
    for chunk in RrdReader(path).stream():
        if chunk.entity_path == "/world/odd":
            strips = chunk.to_record_batch().column("LineStrips3D:strips").to_pylist()[0]
    assert strips is not None
    xs = sorted({s[0][0] for s in strips if s[0][0] == s[1][0]})
    assert xs == [0.0, 6.0, 12.0, 18.0, 20.0]  # vertical lines at i*dx, border at 20


def test_block_timings_reject_mismatched_lengths(tmp_path: Path) -> None:
    with Recording(tmp_path / "r.rrd") as rec:
        with pytest.raises(ValueError, match="states"):
            rec.log_block_timings(
                "t", np.arange(3), np.zeros(3), np.ones(3), np.ones(3), ["done"] * 2
            )
        with pytest.raises(ValueError, match="block 1"):
            rec.log_block_timings(
                "t", np.arange(3), np.zeros(3), np.array([1, np.nan, 1]), np.ones(3), ["done"] * 3
            )
        # Nothing to log is fine.
        rec.log_block_timings("t", np.arange(0), np.zeros(0), np.zeros(0), np.zeros(0), [])


def test_boxes_relative_to_origin(tmp_path: Path) -> None:
    path = tmp_path / "r.rrd"
    with Recording(path) as rec:
        rec.set_origin(ORIGIN)
        rec.log_boxes("world/b", ORIGIN[None, :] + 10, ORIGIN[None, :] + [20, 30, 40])
        with pytest.raises(ValueError, match="maxs < mins"):
            rec.log_boxes("world/b", np.ones((1, 3)), np.zeros((1, 3)))
    for chunk in RrdReader(path).stream():
        if chunk.entity_path == "/world/b":
            b = chunk.to_record_batch()
            assert b.column("Boxes3D:centers").to_pylist()[0] == [[15.0, 20.0, 25.0]]
            assert b.column("Boxes3D:half_sizes").to_pylist()[0] == [[5.0, 10.0, 15.0]]


# --- lifecycle and errors ----------------------------------------------------


def test_no_global_recording_and_two_recordings_coexist(tmp_path: Path) -> None:
    before = (rr.get_global_data_recording(), rr.get_thread_local_data_recording())
    a, b = Recording(tmp_path / "a.rrd"), Recording(tmp_path / "b.rrd")
    with a, b:
        assert rr.get_global_data_recording() is before[0]
        assert rr.get_thread_local_data_recording() is before[1]
        assert a.recording_id != b.recording_id
        a.log_text("only_a", "a")
        b.log_text("only_b", "b", markdown=False)
    assert (rr.get_global_data_recording(), rr.get_thread_local_data_recording()) == before
    assert "only_a" in read_recording(a.path) and "only_b" not in read_recording(a.path)
    assert "only_b" in read_recording(b.path) and "only_a" not in read_recording(b.path)


def test_close_is_idempotent_and_logging_after_close_raises(tmp_path: Path) -> None:
    rec = Recording(tmp_path / "r.rrd", recording_id="fixed-id")
    rec.log_text("report", "x")
    rec.close()
    rec.close()
    assert rec.closed
    with pytest.raises(RuntimeError, match="closed"):
        rec.log_text("report", "y")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        (entry,) = RrdReader(rec.path).recordings()
    assert entry.recording_id == "fixed-id"


def test_bad_constructor_arguments(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot create"):
        Recording(tmp_path / "no" / "such" / "dir" / "r.rrd")
    with pytest.raises(ConfigError, match="point_budget"):
        Recording(tmp_path / "r.rrd", point_budget=-1)
    with pytest.raises(ConfigError, match="seed"):
        Recording(tmp_path / "r.rrd", seed=-1)


def test_log_classes_rejects_reserved_index(tmp_path: Path) -> None:
    class Fake:
        index = UNCLASSIFIED_CLASS_ID
        name = "oops"
        colour = (1, 2, 3)

    with Recording(tmp_path / "r.rrd") as rec, pytest.raises(ValueError, match="reserved"):
        rec.log_classes([Fake()])


def test_a_full_disk_raises_instead_of_hanging(tmp_path: Path) -> None:
    """rerun's file sink stalls on a full disk; closing gives up with a StoreError
    (a tmpfs of 256 KiB in a private mount namespace, in a child process)."""
    import shutil
    import subprocess
    import sys

    if (
        os.geteuid() != 0
        or shutil.which("unshare") is None
        or subprocess.run(
            ["unshare", "-m", "--propagation", "private", "true"], capture_output=True
        ).returncode
    ):
        pytest.skip("needs root and `unshare -m` (a tmpfs in a private mount namespace)")
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    code = (
        "import os, sys, numpy as np\n"
        "from pipeline.errors import StoreError\n"
        "from pipeline.report.recording import Recording\n"
        "try:\n"
        f"    with Recording({str(mnt / 'r.rrd')!r}) as rec:\n"
        "        rec.log_points('world/points', np.random.default_rng(0).random((300000, 3)))\n"
        "except StoreError as exc:\n"
        "    print('StoreError', exc, flush=True)\n"
        "    os._exit(3)\n"
        "os._exit(0)\n"
    )
    script = f'mount -t tmpfs -o size=256k tmpfs {mnt} && {sys.executable} -c "$0"'
    res = subprocess.run(
        ["unshare", "-m", "--propagation", "private", "sh", "-c", script, code],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[3])},
    )
    assert res.returncode == 3, res.stdout + res.stderr
    assert "StoreError cannot write the recording" in res.stdout
    assert "is the disk full?" in res.stdout
