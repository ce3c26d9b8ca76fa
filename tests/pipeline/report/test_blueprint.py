"""The default viewer layout (pipeline/report/blueprint.py), read back from the file
with rerun.chunk.RrdReader (pipeline/report/rrd_reader.read_blueprint)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import rerun as rr

from pipeline.classes import CLASSES
from pipeline.report.blueprint import HIDDEN_BY_DEFAULT, job_blueprint, series_views
from pipeline.report.recording import STEP_TIMELINE, Recording
from pipeline.report.rrd_reader import Layout, layout_problems, read_blueprint

ORIGIN = np.array([321_000.0, 5_812_000.0, 40.0])


def check_layout(path: Path) -> Layout:
    problems = layout_problems(path)
    assert not problems, problems
    layout = read_blueprint(path)
    assert layout is not None
    return layout


def _write(path: Path, *, failed: bool = True, planes: bool = True) -> None:
    rng = np.random.default_rng(3)
    n_blocks = 12
    states = ["done"] * n_blocks
    if failed:
        states[4] = "failed"
    with Recording(path, point_budget=5000) as rec:
        rec.set_origin(ORIGIN)
        rec.log_classes(CLASSES)
        xyz = ORIGIN + rng.random((8000, 3)) * [100, 80, 20]
        ids = rng.integers(0, 5, 8000)
        rec.log_points("world/points", xyz)
        rec.log_points("world/predicted", xyz, class_ids=ids)
        rec.log_points("world/truth", xyz, class_ids=ids)
        rec.log_grid("world/grid", x0=ORIGIN[0], y0=ORIGIN[1], dx=1, dy=1, nx=100, ny=80)
        rec.log_text("report", "# a job")
        z = 40.0 + rng.random((30, 40)) * 5
        z[0, :3] = np.nan
        assert rec.log_elevation("rasters/dtm", z, base=40.0) is not None
        rec.log_shading("rasters/dtm/hillshade", np.full((30, 40), 200, np.uint8))
        rec.log_block_timings(
            "blocks",
            np.arange(n_blocks),
            np.linspace(0, 10, n_blocks),
            rng.uniform(0.5, 2, n_blocks),
            rng.integers(100, 1000, n_blocks),
            states,
        )
        if planes:
            rec.log_series("planes/convergence/loglik", np.cumsum(rng.random(40)), name="ll")
            rec.log_series("planes/convergence/clusters", rng.integers(5, 9, 40), name="k")
        rec.send_blueprint(
            job_blueprint(rec.entities, scene_bounds=(np.zeros(3), np.array([100, 80, 20])))
        )


def test_the_blueprint_is_in_the_file_and_every_series_has_data(tmp_path: Path) -> None:
    path = tmp_path / "r.rrd"
    _write(path)
    layout = check_layout(path)
    names = {v.name for v in layout.views.values()}
    assert {
        "scene",
        "report",
        "DTM (m)",
        "seconds per block",
        "points/s per block",
        "IGMM log-likelihood per sweep",
        "IGMM clusters per sweep",
        "failed blocks",
    } <= names
    assert layout.timeline == STEP_TIMELINE
    by_name = {v.name: v for v in layout.views.values()}
    assert by_name["seconds per block"].timelines == ("block", STEP_TIMELINE)
    assert by_name["IGMM clusters per sweep"].timelines == ("sweep", STEP_TIMELINE)
    assert set(by_name["seconds per block"].entities()) == {"blocks/seconds", "blocks/failed"}
    # the predicted classes and the grid show; the other layers are hidden, one click away
    hidden = set(by_name["scene"].hidden)
    assert hidden == {"world/points", "world/truth"}
    assert hidden <= set(HIDDEN_BY_DEFAULT)
    assert layout.panels["blueprint_panel"] != layout.panels["selection_panel"]


def test_no_failed_blocks_no_failed_series_and_no_planes_no_igmm_panes(tmp_path: Path) -> None:
    path = tmp_path / "r.rrd"
    _write(path, failed=False, planes=False)
    layout = check_layout(path)
    names = {v.name for v in layout.views.values()}
    assert "IGMM log-likelihood per sweep" not in names and "failed blocks" not in names
    by_name = {v.name: v for v in layout.views.values()}
    assert by_name["seconds per block"].entities() == ["blocks/seconds"]


def test_check_layout_fails_on_a_series_off_the_time_panels_timeline(tmp_path: Path) -> None:
    """The check can fail: a series logged on its own timeline only (as before issue 23)
    has no data on the time panel's ``step``."""
    path = tmp_path / "r.rrd"
    with Recording(path) as rec:
        rec.set_origin(ORIGIN)
        rec.log_points("world/points", ORIGIN + np.random.default_rng(0).random((100, 3)))
        rec._log("blocks/seconds", rr.SeriesPoints(), static=True)
        rec._send(
            "blocks/seconds",
            indexes=[rr.TimeColumn("block", sequence=np.arange(5))],
            columns=rr.Scalars.columns(scalars=np.ones(5)),
        )
        rec.send_blueprint(job_blueprint(rec.entities))
    assert layout_problems(path) == ["seconds per block: blocks/seconds has no data on step"]


def test_a_recording_without_blueprint_reads_none(tmp_path: Path) -> None:
    path = tmp_path / "r.rrd"
    with Recording(path) as rec:
        rec.log_text("report", "x")
    assert read_blueprint(path) is None


def test_series_views_follow_the_entities() -> None:
    assert series_views([]) == []
    got = series_views(["blocks/seconds", "planes/convergence/loglik"])
    assert [(s.entities, s.timeline) for s in got] == [
        (("blocks/seconds",), "block"),
        (("planes/convergence/loglik",), "sweep"),
    ]
