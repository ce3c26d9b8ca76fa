"""Tests of the LAS writer of simulated scans (pipeline.sim.write)."""

from __future__ import annotations

import dataclasses
import pathlib

import laspy
import numpy as np
import pytest

from pipeline.errors import ConfigError
from pipeline.sim import simulate_city_block, write_scans_las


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
