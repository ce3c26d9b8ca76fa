"""The occlusion stage's tasks at city scale (pipeline.engine.occlusion): reading only
the divisions a station's scans cover, and judging each chunk only against the
stations whose rays can reach it, give the same moving points as all at once."""

from __future__ import annotations

import numpy as np

from pipeline.config import JobConfig
from pipeline.engine.ingest import ingest
from pipeline.engine.occlusion import run_occlusion
from pipeline.manifest import load_manifest
from pipeline.sim.city import CityConfig, simulate_city
from workers.occlusion_scans import ScanOcclusionParams, moving_points


def test_culled_stage_equals_all_at_once(tmp_path, dask_client) -> None:
    folder = tmp_path / "city"
    simulate_city(CityConfig(n_points=240_000, stations=8, seed=3), folder)
    man = load_manifest(folder / "manifest.toml")
    cfg = JobConfig().replace(
        **{"ingest.zarr_chunk": 16_384, "grid.divisions": 100, "graph.progress": False}
    )
    store = ingest(man.inputs, tmp_path / "t.zarr", cfg).store
    lines: list[str] = []
    rep = run_occlusion(store, cfg, man, dask_client, log=lines.append)
    n = store.n_points
    got = store.read_range("moving", 0, n).astype(bool)
    xyz = store.read_range("xyz", 0, n)
    src = store.read_range("source", 0, n).astype(np.int64)
    params = ScanOcclusionParams.from_dict(cfg.occlusion.scans.to_dict())
    want = moving_points(xyz, src, man.positions(), man.station_index(), params=params)
    np.testing.assert_array_equal(got, want)
    assert rep["moving"] == int(want.sum())
    # 8 one-scan stations are one note, not eight
    notes = [ln for ln in lines if "one scan" in ln]
    assert len(notes) == 1 and "8 of 8 stations" in notes[0]
