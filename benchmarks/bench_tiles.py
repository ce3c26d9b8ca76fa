"""Output phase: one ``points.laz`` from the driver against ``--output tiles``
(one LAZ per block by Dask tasks, and ``points.vpc``), on a finished job's store.

    .venv/bin/python benchmarks/bench_tiles.py JOB_DIR [--workers 2] [--repeat 1]

JOB_DIR is the ``--out`` of a finished run or demo (its inputs are read again). Prints
the seconds of each writer (median of ``--repeat``) and their ratio; the tiles are
written to a temporary folder, ``points.laz`` beside them.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

from pipeline.config import JobConfig
from pipeline.engine.cluster import dask_client
from pipeline.engine.graph import plan_blocks
from pipeline.engine.ingest import open_sources
from pipeline.engine.stages import check_chain
from pipeline.engine.store import TileStore
from pipeline.outputs import write_points, write_tiles
from pipeline.planes import read_planes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("job", type=Path)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=1)
    a = ap.parse_args()
    rep = json.loads((a.job / "report.json").read_text())
    cfg = JobConfig.from_dict(rep["config"]).replace(**{"graph.workers": a.workers})
    store = TileStore.open(a.job / "tiles.zarr")
    sources = open_sources([r["path"] for r in rep["inputs"]], cfg)
    stages, _ = check_chain(cfg.graph.stages, store.fields)
    blocks = plan_blocks(store)
    pl = read_planes(store)
    lut = (pl["patch_id"], pl["patch_plane"]) if pl is not None else None
    kw = {"window": cfg.output.write_chunk, "laz": cfg.output.laz, "plane_of_patch": lut}
    single, tiled, n_tiles = [], [], 0
    with tempfile.TemporaryDirectory() as tmp, dask_client(cfg, lambda m: None, None) as c:
        for _ in range(a.repeat):
            t = time.perf_counter()
            write_points(Path(tmp) / "points.laz", store, sources, stages, blocks, **kw)
            single.append(time.perf_counter() - t)
            t = time.perf_counter()
            n_tiles = write_tiles(Path(tmp), store, sources, stages, blocks, c, **kw)["tiles"]
            tiled.append(time.perf_counter() - t)
    s, ti = statistics.median(single), statistics.median(tiled)
    print(f"points: {store.n_points}, blocks: {len(blocks)}, tiles: {n_tiles}, "
          f"workers: {a.workers}")  # fmt: skip
    print(f"points.laz (driver): {s:.2f} s; tiles + points.vpc: {ti:.2f} s; ratio {ti / s:.2f}")


if __name__ == "__main__":
    main()
