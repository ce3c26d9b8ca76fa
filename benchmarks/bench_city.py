"""The city-sized synthetic scene: simulation time, points/s and peak RSS (issue 22 item 5).

    .venv/bin/python benchmarks/bench_city.py [--sizes 1e6 1e7 1e8] [--seed 1]
        [--workdir DIR] [--run 1e7 ...] [--workers 2] [--keep] [--json OUT]

Each size is simulated by ``urbanmodel simulate --points N`` (``pipeline.sim.city``:
one LAS file per station, 250 k points per station) in a fresh child process,
whose own peak RSS (``getrusage(RUSAGE_SELF).ru_maxrss``) is the simulation's.
The sizes in ``--run`` then go through ``urbanmodel run --manifest
DIR/manifest.toml --workers K`` (the default config: every stage, the scans'
occlusion removal from the manifest's stations); the driver's and the workers'
peaks are the job's own (``report.json``, ``peak_memory_mb``), with the wall
time and points/s. The scans are deleted afterwards unless ``--keep``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchmarks._common import code_version  # noqa: E402


def child_simulate(n: int, seed: int, out: str) -> dict[str, Any]:
    """Simulate the city of ``n`` points into ``out`` in this process."""
    from pipeline.sim.city import CityConfig, simulate_city

    r = simulate_city(CityConfig(n_points=n, seed=seed), out)
    return {
        "points": r["points"],
        "stations": r["stations"],
        "blocks": r["blocks"],
        "buildings": r["buildings"],
        "seconds": round(r["seconds"], 1),
        "points_per_s": round(r["points"] / r["seconds"]),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "bytes": sum(p.stat().st_size for p in Path(out).iterdir()),
    }


def _child(args: list[str]) -> dict[str, Any]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    cmd = [sys.executable, str(Path(__file__).resolve()), "--_child", *args]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=env)
    if r.returncode != 0:
        raise RuntimeError(f"child {args} failed ({r.returncode}):\n{r.stderr[-4000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def run_job(manifest: Path, out: Path, workers: int) -> dict[str, Any]:
    """``urbanmodel run --manifest`` in a child process; its report's figures."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    cmd = [sys.executable, "-m", "pipeline.cli", "run", "--manifest", str(manifest),
           "--out", str(out), "--workers", str(workers), "--no-progress"]  # fmt: skip
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=env)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise RuntimeError(f"run failed ({r.returncode}):\n{r.stderr[-4000:]}")
    rep = json.loads((out / "report.json").read_text())
    return {
        "points_in": rep["points_in"],
        "points_out": rep["points_out"],
        "wall_s": round(wall, 1),
        "points_per_s": round(rep["points_in"] / wall),
        "peak_memory_mb": rep["peak_memory_mb"],
        "accuracy": {
            k: rep.get("metrics", {}).get(k) for k in ("overall_accuracy", "miou", "model")
        },
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", nargs="+", type=float, default=[1e6, 1e7, 1e8])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--run", nargs="*", type=float, default=[], help="sizes run through the job")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--workdir", type=Path, help="where the scans go (default: a temp folder)")
    ap.add_argument("--keep", action="store_true", help="keep the scans")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    tmp = None
    if args.workdir is None:
        tmp = tempfile.TemporaryDirectory(prefix="bench_city_")
        work = Path(tmp.name)
    else:
        work = args.workdir
        work.mkdir(parents=True, exist_ok=True)
    rows = []
    for size in args.sizes:
        n = int(size)
        out = work / f"city_{n}"
        if out.exists():
            shutil.rmtree(out)
        row: dict[str, Any] = {"n_points": n, "simulate": _child(["simulate", str(n),
                                                                  str(args.seed), str(out)])}  # fmt: skip
        print(json.dumps(row["simulate"]), flush=True)
        if any(int(s) == n for s in args.run):
            job = work / f"run_{n}"
            if job.exists():
                shutil.rmtree(job)
            row["run"] = run_job(out / "manifest.toml", job, args.workers)
            print(json.dumps(row["run"]), flush=True)
            if not args.keep:
                shutil.rmtree(job)
        if not args.keep:
            shutil.rmtree(out)
        rows.append(row)
    print("\n| points | stations | blocks | simulate s | points/s | peak RSS MB | GB on disk |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        s = r["simulate"]
        print(f"| {s['points']:,} | {s['stations']} | {s['blocks'][0]} x {s['blocks'][1]} | "
              f"{s['seconds']} | {s['points_per_s'] / 1e6:.2f} M | {s['peak_rss_mb']:.0f} | "
              f"{s['bytes'] / 1e9:.2f} |")  # fmt: skip
    for r in rows:
        if "run" in r:
            j = r["run"]
            print(f"run {r['n_points']:,}: {j['wall_s']} s, {j['points_per_s'] / 1e3:.0f} k "
                  f"points/s, peak MB {j['peak_memory_mb']}, {j['accuracy']}")  # fmt: skip
    if args.json:
        doc = {"code": code_version(["pipeline/sim/city.py"]), "rows": rows}
        args.json.write_text(json.dumps(doc, indent=2) + "\n")
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--_child":
        res = child_simulate(int(sys.argv[3]), int(sys.argv[4]), sys.argv[5])
        print(json.dumps(res))
        sys.exit(0)
    sys.exit(main())
