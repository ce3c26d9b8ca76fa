"""points.laz assembly: per-point results land on their input points, in input order."""

import laspy
import numpy as np
from conftest import write_las

from pipeline.config import JobConfig
from pipeline.ingest import ingest, open_sources
from pipeline.outputs import write_points
from pipeline.stages import Stage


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
