"""The recording's size and write time on a finished job's output folder (issue 23).

    .venv/bin/python benchmarks/bench_recording.py OUT_DIR [--repeat 3] [--json FILE]

Writes ``recording.rrd`` again from ``OUT_DIR/tiles.zarr`` and ``OUT_DIR/report.json``
(the job's config, stages and report) into a temporary folder, ``--repeat`` times,
and prints its bytes and the median seconds of ``write_job_recording``. The block
timelines' start times are not in the store, so every block starts at 0 here (the
same amount of data as in the job).

The code measured is whichever ``pipeline`` is first on ``sys.path``: run it with
``PYTHONPATH=/path/to/other/checkout`` to measure another version on the same
job (the "before" figures of ``benchmarks/README.md``); versions before issue 23
take no report argument and write no blueprint.
"""

from __future__ import annotations

import argparse
import inspect
import json
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

from pipeline.config import JobConfig
from pipeline.engine.graph import GraphResult
from pipeline.engine.store import TileStore
from pipeline.report import observe


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path, help="a finished job's output folder")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    report = json.loads((args.out / "report.json").read_text())
    # keys this version does not know (added later, at their defaults) are left out
    known = JobConfig().to_dict()
    cfg = {
        sec: ({k: v for k, v in val.items() if k in known[sec]} if isinstance(val, dict) else val)
        for sec, val in report["config"].items()
        if sec in known
    }
    config = JobConfig.from_dict(cfg)
    store = TileStore.open(args.out / "tiles.zarr")
    stages = [k for k, v in report["stages"].items() if k != "ingest" and "skipped" not in v]
    gres = GraphResult(stages=stages)
    takes_report = "report" in inspect.signature(observe.write_job_recording).parameters
    tmp = Path(tempfile.mkdtemp(prefix="bench_recording_"))
    try:
        if (args.out / "confusion.png").is_file():
            shutil.copy(args.out / "confusion.png", tmp / "confusion.png")
        seconds, size = [], 0
        for _ in range(max(1, args.repeat)):
            path = tmp / "recording.rrd"
            t = time.perf_counter()
            if takes_report:
                observe.write_job_recording(path, store, config, gres, report)
            else:
                observe.write_job_recording(path, store, config, gres)
            seconds.append(time.perf_counter() - t)
            size = path.stat().st_size
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    res = {
        "out": str(args.out),
        "points": int(store.n_points),
        "point_budget": config.recording.point_budget,
        "pipeline": str(Path(observe.__file__).resolve().parents[2]),
        "bytes": size,
        "seconds_median": round(statistics.median(seconds), 3),
        "seconds": [round(s, 3) for s in seconds],
    }
    print(
        f"{res['points']:>10,} points  {size / 1e6:8.2f} MB  "
        f"{res['seconds_median']:6.2f} s  ({res['pipeline']})"
    )
    if args.json:
        args.json.write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
