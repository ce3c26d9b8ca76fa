"""Peak memory of the driver's ingest alone (``pipeline.engine.ingest.ingest``) on a city.

::

    PYTHONPATH=$PWD .venv/bin/python benchmarks/bench_ingest_memory.py \
        /work/e2e/city/s10000000 --work /tmp/ingestmem [--trace] [--keep] [--set memory_mb=0]

Runs, in a fresh child process, the ingest-only path of ``bench_scale.py
--ingest-at`` (``ingest(manifest.inputs, store, JobConfig())``, no cluster) into a
fresh store and reports the child's peak RSS (``ru_maxrss`` plus a psutil sample
every 20 ms for the time of the peak). ``--trace`` runs a second child with
tracemalloc on; a thread snapshots the traced allocations whenever they pass
their previous peak by 2 %, and the snapshot of the peak is printed grouped by
line (numpy arrays are traced).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CHILD = r"""
import json, resource, sys, threading, time, tracemalloc
import pipeline.engine.ingest as _m
from pipeline.config import JobConfig
from pipeline.engine.ingest import ingest
from pipeline.manifest import load_manifest

man, store, trace, sets = sys.argv[1], sys.argv[2], sys.argv[3] == "1", json.loads(sys.argv[4])
cfg = JobConfig.from_dict({"ingest": sets}) if sets else JobConfig()
inputs = load_manifest(man).inputs
best = {"peak": 0, "snap": None, "phase": ""}
phase = {"now": "start"}
stop = threading.Event()
if trace:
    tracemalloc.start(1)
    def watch():
        while not stop.is_set():
            cur, _ = tracemalloc.get_traced_memory()
            if cur > best["peak"] * 1.02:
                best["peak"] = cur
                best["snap"] = tracemalloc.take_snapshot()
            stop.wait(0.02)
    th = threading.Thread(target=watch, daemon=True)
    th.start()
t = time.perf_counter()
log = []
res = ingest(inputs, store, cfg, log=lambda m: log.append((round(time.perf_counter() - t, 2), m)))
sec = time.perf_counter() - t
out = {"code": _m.__file__, "seconds": round(sec, 2), "points": res.points, "log": log,
       "stats": {k: v for k, v in res.store.attrs["ingest"].items()},
       "ru_maxrss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)}
if trace:
    stop.set(); th.join()
    _, peak = tracemalloc.get_traced_memory()
    out["traced_peak_mb"] = round(peak / 2**20, 1)
    out["snap_mb"] = round(best["peak"] / 2**20, 1)
    stats = best["snap"].statistics("lineno")
    out["top"] = [(round(s.size / 2**20, 1), s.count, str(s.traceback)) for s in stats[:15]]
print("RESULT " + json.dumps(out))
"""


def run(city: Path, work: Path, trace: bool, sets: dict, keep: bool, py: str) -> dict:
    import psutil

    store = work / f"{city.name}{'_trace' if trace else ''}.zarr"
    shutil.rmtree(store, ignore_errors=True)
    env = dict(os.environ)
    env.setdefault("PYTHONPATH", str(ROOT))
    cmd = [py, "-c", CHILD, str(city / "manifest.toml"), str(store), "1" if trace else "0",
           json.dumps(sets)]  # fmt: skip
    t0 = time.perf_counter()
    p = subprocess.Popen(
        cmd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=env,
        text=True,
        cwd=env["PYTHONPATH"].split(os.pathsep)[0],
    )
    samples: list[tuple[float, float]] = []
    stop = threading.Event()

    def sample() -> None:
        pp = psutil.Process(p.pid)
        while not stop.is_set():
            try:
                samples.append((time.perf_counter() - t0, pp.memory_info().rss / 2**20))
            except psutil.Error:
                return
            stop.wait(0.02)

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    out, err = p.communicate()
    stop.set()
    th.join()
    if p.returncode != 0:
        raise SystemExit(f"child failed:\n{err[-4000:]}")
    res = json.loads(out.strip().splitlines()[-1].removeprefix("RESULT "))
    peak_t, peak = max(samples, key=lambda s: s[1]) if samples else (0.0, 0.0)
    res["peak_rss_mb"] = round(peak, 1)
    res["peak_at_s"] = round(peak_t, 2)
    if not keep:
        shutil.rmtree(store, ignore_errors=True)
        shutil.rmtree(store.parent / (store.name + ".staging"), ignore_errors=True)
    else:
        res["store"] = str(store)
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("city", type=Path)
    ap.add_argument("--work", type=Path, default=Path("/tmp/ingestmem"))
    ap.add_argument("--trace", action="store_true")
    ap.add_argument("--keep", action="store_true")
    ap.add_argument("--set", action="append", default=[], help="[ingest] key=int")
    ap.add_argument("--python", default=sys.executable)
    a = ap.parse_args(argv)
    a.work.mkdir(parents=True, exist_ok=True)
    sets = {k: int(v) for k, v in (s.split("=", 1) for s in a.set)}
    res = run(a.city, a.work, False, sets, a.keep, a.python)
    print(json.dumps({k: v for k, v in res.items() if k != "log"}, indent=1))
    for t, m in res["log"]:
        print(f"  {t:7.2f} {m}")
    if a.trace:
        tr = run(a.city, a.work, True, sets, False, a.python)
        print(f"traced peak {tr['traced_peak_mb']} MB (snapshot at {tr['snap_mb']} MB)")
        for mb, n, where in tr["top"]:
            print(f"  {mb:8.1f} MB {n:6d}  {where}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
