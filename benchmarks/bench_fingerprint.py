"""Cost of the input content fingerprint against the ingest it guards (issue 16, defect 6).

    .venv/bin/python benchmarks/bench_fingerprint.py [--points 5e6] [--repeat 3] [--workdir DIR]

A LAS and a LAZ file of ``--points`` uniformly scattered points (point format 7)
are written once. For each, ``--repeat`` times, alternating: the fingerprint of
the file (``pipeline.engine.ingest.sources_fingerprint``: SHA-256 of the first 64 KiB
and CRC-32 of every byte) and a full ingest into a fresh store (which computes
the fingerprint itself). Medians and the ratio fingerprint / ingest are
printed; both come from this run (the machine is noisy). Goal: the ratio stays
small (< 10 %) for both files.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import laspy
import numpy as np

from pipeline.config import JobConfig
from pipeline.engine.ingest import ingest, open_sources, sources_fingerprint


def _write(path: Path, n: int) -> Path:
    if path.exists():
        return path
    rng = np.random.default_rng(0)
    hdr = laspy.LasHeader(point_format=7, version="1.4")
    hdr.scales = np.full(3, 0.001)
    hdr.offsets = np.zeros(3)
    las = laspy.LasData(hdr)
    xyz = rng.uniform(0, 200, (n, 3))
    las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2] * 0.1
    las.red = las.green = las.blue = rng.integers(0, 65535, n, dtype=np.uint16)
    las.write(str(path))
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=float, default=5e6)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--workdir", type=Path)
    a = ap.parse_args()
    work = a.workdir or Path(tempfile.mkdtemp(prefix="bench_fp_"))
    work.mkdir(parents=True, exist_ok=True)
    n = int(a.points)
    cfg = JobConfig()
    print(f"{n} points; {a.repeat} repeats, medians (s)")
    print(f"{'file':6} {'MB':>8} {'fingerprint':>12} {'ingest':>8} {'ratio':>7}")
    for suffix in ("las", "laz"):
        p = _write(work / f"scan_{n}.{suffix}", n)
        src = open_sources([p], cfg)
        fp, ing = [], []
        for _ in range(a.repeat):
            t = time.perf_counter()
            sources_fingerprint(src)
            fp.append(time.perf_counter() - t)
            store = work / f"tiles_{suffix}.zarr"
            shutil.rmtree(store, ignore_errors=True)
            t = time.perf_counter()
            ingest([p], store, cfg, sources=src)
            ing.append(time.perf_counter() - t)
        f, g = statistics.median(fp), statistics.median(ing)
        mb = p.stat().st_size / 2**20
        verdict = "PASS" if f / g < 0.10 else "FAIL"
        print(f"{suffix:6} {mb:8.1f} {f:12.3f} {g:8.2f} {f / g:7.3f}  {verdict}")
    if a.workdir is None:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
