"""Tests of the recording reader (pipeline/report/rrd_reader.py): the latest value of an
entity, files without a footer, and what is not a readable recording."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from pipeline.errors import InputError
from pipeline.report.recording import Recording
from pipeline.report.rrd_reader import read_points, read_recording

ORIGIN = np.array([321_000.0, 5_812_000.0, 40.0])


def _cloud(n: int, seed: int = 1) -> np.ndarray:
    """A UTM-sized cloud: a 200 m x 200 m x 30 m box at ORIGIN, float64."""
    rng = np.random.default_rng(seed)
    return ORIGIN + rng.random((n, 3)) * [200.0, 200.0, 30.0]


def _write_points(path: Path, xyz: np.ndarray, *, budget: int, seed: int = 0) -> int:
    with Recording(path, point_budget=budget, seed=seed) as rec:
        rec.set_origin(ORIGIN)
        return rec.log_points("world/points", xyz)


def test_relogged_points_read_back_the_latest(tmp_path: Path) -> None:
    path = tmp_path / "r.rrd"
    with Recording(path) as rec:
        rec.set_origin(ORIGIN)
        for k in range(1, 6):
            rec.log_points("world/points", _cloud(k * 10, seed=k))
    assert read_recording(path)["world/points"]["Points3D:positions"] == 150  # file keeps all
    np.testing.assert_allclose(
        read_points(path, "world/points", absolute=True), _cloud(50, seed=5), atol=1e-4
    )


def test_unclosed_recording_is_still_readable_but_not_complete(tmp_path: Path) -> None:
    path = tmp_path / "r.rrd"
    rec = Recording(path)
    try:
        rec.log_text("report", "x")
        rec.flush()  # data on disk, no footer yet
        assert read_recording(path)["report"]["TextDocument:text"] == 1
        with pytest.raises(InputError, match="no footer"):
            read_recording(path, require_complete=True)
    finally:
        rec.close()
    assert read_recording(path, require_complete=True)["report"]["TextDocument:text"] == 1


def test_bad_paths_raise_input_error(tmp_path: Path) -> None:
    missing = tmp_path / "missing.rrd"
    with pytest.raises(InputError, match=re.escape("missing.rrd")):
        read_recording(missing)
    with pytest.raises(InputError, match="is not a file"):
        read_recording(tmp_path)
    not_rrd = tmp_path / "points.laz"
    not_rrd.write_bytes(b"LASF" + bytes(400))
    with pytest.raises(InputError, match=re.escape("points.laz")):
        read_recording(not_rrd)
    empty = tmp_path / "empty.rrd"
    empty.write_bytes(b"")
    with pytest.raises(InputError, match=re.escape("empty.rrd")):
        read_recording(empty)
    good = tmp_path / "good.rrd"
    _write_points(good, _cloud(1_000), budget=1_000)
    truncated = tmp_path / "truncated.rrd"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(InputError, match=re.escape("truncated.rrd")):
        read_recording(truncated)
    with pytest.raises(InputError, match="no points at entity"):
        read_points(good, "world/nothing")
