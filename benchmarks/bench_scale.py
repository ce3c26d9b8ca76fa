"""City scale: the whole job at 1 M, 10 M and 100 M points, with bounded memory (issue 22).

    .venv/bin/python benchmarks/bench_scale.py [--points 1e6 1e7 1e8]
        [--workdir DIR] [--workers 2] [--ingest-at 1e7] [--json OUT] [--keep]

For each size, one after the other in the same run:

1. **the city** (``urbanmodel simulate --points N``, the city simulator of
   ``pipeline/sim/city.py``; a complete city already in ``DIR/sN`` is reused);
2. **the I/O floor**: a fresh Python process that reads every scan with laspy in
   chunks and writes the same points (xyz, rgb, classification) as one LAZ file,
   start-up included;
3. **the job**: ``urbanmodel run --manifest ... --workers K --output tiles`` in a
   fresh process, every stage on (occlusion removal from the manifest's stations,
   super-voxels, features, mCRF, RANSAC, the global planes, the tiles and
   ``points.vpc``), sampled every second by psutil: the peak RSS of the driver
   and of each of its child processes (the local Dask workers and their nannies);
4. **nothing lost**: the points in the inputs' headers, ``report.json``'s
   ``points_in`` / ``points_out``, the sum of the tiles' ``pc:count`` in
   ``points.vpc`` and of their LAS headers' counts must all agree.

With ``--ingest-at N`` the ingest of that size's scans also runs alone, three
ways in the same process: the driver, then the cluster's workers
(``[ingest] on_cluster = "always"``) with 1 and with 2 local workers.

The table prints points/s, the ratio to the I/O floor, the time per point
against the smallest size's (flat = 1.0) and the peaks (goal: driver < 2 GB,
each worker < 2 GB, flat from 10 M to 100 M). Exit code 0 as long as it runs.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
from _common import code_version  # noqa: E402 (benchmarks/ is the script's folder)

if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

PY = sys.executable
GOAL_MB = 2048.0

FLOOR_CODE = r"""
import sys, numpy as np, laspy
out, paths = sys.argv[1], sys.argv[2:]
hdr = laspy.LasHeader(point_format=7, version="1.4")
hdr.scales = np.array([0.001, 0.001, 0.001])
lo = np.min([laspy.open(p).header.mins for p in paths], axis=0)
hdr.offsets = np.floor(lo)
n = 0
with laspy.open(out, mode="w", header=hdr) as w:
    for p in paths:
        with laspy.open(p) as r:
            for pts in r.chunk_iterator(2_000_000):
                rec = laspy.ScaleAwarePointRecord.zeros(len(pts), header=hdr)
                rec.x, rec.y, rec.z = pts.x, pts.y, pts.z
                if "red" in pts.point_format.dimension_names:
                    rec.red, rec.green, rec.blue = pts.red, pts.green, pts.blue
                rec.classification = pts.classification
                w.write_points(rec)
                n += len(pts)
print(n)
"""

INGEST_CODE = r"""
import json, shutil, sys, time
from distributed import Client, LocalCluster
from pipeline.config import JobConfig
from pipeline.engine.ingest import ingest
from pipeline.manifest import load_manifest
if __name__ == "__main__":
    man, work = load_manifest(sys.argv[1]), sys.argv[2]
    res = {}
    t = time.perf_counter()
    ingest(man.inputs, work, JobConfig())
    res["driver"] = time.perf_counter() - t
    on = JobConfig.from_dict({"ingest": {"on_cluster": "always"}})
    for k in (1, 2):
        with LocalCluster(n_workers=k, threads_per_worker=1, dashboard_address=None) as lc:
            with Client(lc) as c:
                shutil.rmtree(work, ignore_errors=True)
                t = time.perf_counter()
                r = ingest(man.inputs, work, on, client=c)
                res[f"cluster_{k}"] = time.perf_counter() - t
                res[f"rounds_{k}"] = r.store.attrs["ingest"]["rounds"]
    shutil.rmtree(work, ignore_errors=True)
    print(json.dumps(res))
"""


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


class Sampler:
    """Peak RSS (MB) of a process and of each of its descendants, every ``every`` s."""

    def __init__(self, pid: int, every: float = 1.0, log: Path | None = None) -> None:
        import psutil

        self.root = psutil.Process(pid)
        self.every = every
        self.peaks: dict[int, float] = {}
        self.names: dict[int, str] = {}
        # the driver's RSS over time and the times its log lines appeared: a job
        # prints a line as each phase ends, so a sample belongs to the next line's phase
        self.log = log
        self._log_at = 0
        self.driver: list[tuple[float, float]] = []
        self.lines: list[tuple[float, str]] = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        import psutil

        while not self._stop.is_set():
            try:
                procs = [self.root, *self.root.children(recursive=True)]
            except psutil.Error:
                return
            for p in procs:
                try:
                    mb = p.memory_info().rss / 2**20
                    if p.pid not in self.names:
                        cmd = " ".join(p.cmdline())
                        self.names[p.pid] = (
                            "driver" if p.pid == self.root.pid
                            else "nanny" if "nanny" in cmd.lower() or "forkserver" in cmd
                            else "worker"
                        )  # fmt: skip
                except psutil.Error:
                    continue
                self.peaks[p.pid] = max(self.peaks.get(p.pid, 0.0), mb)
                if p.pid == self.root.pid:
                    self.driver.append((time.perf_counter(), mb))
            self._read_log()
            self._stop.wait(self.every)

    def _read_log(self) -> None:
        if self.log is None:
            return
        try:
            with open(self.log, "rb") as fh:
                fh.seek(self._log_at)
                data = fh.read()
        except OSError:
            return
        end = data.rfind(b"\n") + 1
        self._log_at += end
        now = time.perf_counter()
        for raw in data[:end].decode(errors="replace").splitlines():
            words = raw.removeprefix("urbanmodel: ").split(":", 1)
            if len(words) == 2 and words[0] and " " not in words[0].strip():
                self.lines.append((now, words[0].strip()))

    def phase_peaks(self) -> dict[str, float]:
        """The driver's peak RSS (MB) per phase (the phase whose line came next)."""
        out: dict[str, float] = {}
        for t, mb in self.driver:
            phase = next((name for at, name in self.lines if at >= t), "end")
            out[phase] = round(max(out.get(phase, 0.0), mb), 1)
        return out

    def stop(self) -> dict[str, Any]:
        self._stop.set()
        self._t.join(timeout=5)
        self._read_log()
        by: dict[str, list[float]] = {}
        for pid, mb in self.peaks.items():
            by.setdefault(self.names.get(pid, "?"), []).append(round(mb, 1))
        out: dict[str, Any] = {k: sorted(v, reverse=True) for k, v in by.items()}
        if self.log is not None:
            out["driver_by_phase"] = self.phase_peaks()
        return out


def _run(cmd: list[str], log: Path, sample: bool = False) -> dict[str, Any]:
    with open(log, "w") as fh:
        t = time.perf_counter()
        p = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, env=_env(), cwd=str(ROOT))
        s = Sampler(p.pid, log=log) if sample else None
        _, status, ru = os.wait4(p.pid, 0)
        wall = time.perf_counter() - t
        peaks = s.stop() if s else {}
    rc = os.waitstatus_to_exitcode(status)
    if rc != 0:
        tail = log.read_text()[-3000:]
        raise RuntimeError(f"{' '.join(cmd[:5])}... exited {rc}; see {log}:\n{tail}")
    return {"wall": wall, "cpu": ru.ru_utime + ru.ru_stime, "peaks_mb": peaks}


def _inputs(manifest: Path) -> list[str]:
    from pipeline.manifest import load_manifest

    return [str(p) for p in load_manifest(manifest).inputs]


def _header_points(paths: list[str]) -> int:
    import laspy

    return sum(int(laspy.open(p).header.point_count) for p in paths)


def _tiles_check(out: Path) -> dict[str, Any]:
    import laspy

    vpc = json.loads((out / "points.vpc").read_text())
    feats = vpc["features"]
    vpc_sum = sum(int(f["properties"]["pc:count"]) for f in feats)
    las_sum = 0
    bad = 0
    for f in feats:
        href = f["assets"]["data"]["href"]
        n = int(laspy.open(out / href).header.point_count)
        las_sum += n
        bad += n != int(f["properties"]["pc:count"])
    return {"tiles": len(feats), "vpc_points": vpc_sum, "las_points": las_sum, "mismatch": bad}


def one_size(n: int, args: argparse.Namespace, work: Path) -> dict[str, Any]:
    city = work / f"s{n}"
    if not (city / "city.json").is_file():
        print(f"[{n}] simulating ...", flush=True)
        _run([PY, "-m", "pipeline.cli", "simulate", "--points", str(n), "--out", str(city)],
             work / f"sim_{n}.log")  # fmt: skip
    man = city / "manifest.toml"
    paths = _inputs(man)
    n_in = _header_points(paths)
    print(f"[{n}] {n_in} points in {len(paths)} scans; I/O floor ...", flush=True)
    floor_out = work / f"floor_{n}.laz"
    fl = _run([PY, "-c", FLOOR_CODE, str(floor_out), *paths], work / f"floor_{n}.log")
    floor_out.unlink(missing_ok=True)
    out = work / f"job_{n}"
    if out.exists() and not args.keep:
        import shutil

        shutil.rmtree(out)
    print(f"[{n}] floor {fl['wall']:.1f} s; the job ...", flush=True)
    cmd = [PY, "-m", "pipeline.cli", "run", "--manifest", str(man), "--out", str(out),
           "--workers", str(args.workers), "--output", "tiles", "--no-progress"]  # fmt: skip
    job = _run(cmd, work / f"job_{n}.log", sample=True)
    rep = json.loads((out / "report.json").read_text())
    tiles = _tiles_check(out)
    row = {
        "points": n_in,
        "scans": len(paths),
        "floor_s": round(fl["wall"], 2),
        "job_s": round(job["wall"], 2),
        "job_cpu_s": round(job["cpu"], 1),
        "points_per_s": round(n_in / job["wall"], 1),
        "floor_ratio": round(job["wall"] / fl["wall"], 2),
        "peaks_mb": job["peaks_mb"],
        "report_peaks_mb": rep.get("peak_memory_mb"),
        "timings": rep.get("timings"),
        "points_in": rep.get("points_in"),
        "points_out": rep.get("points_out"),
        "tiles": tiles,
        "planes": {k: rep.get("planes", {}).get(k) for k in ("patches", "planes", "regions")},
        "metrics": {k: rep.get("metrics", {}).get(k) for k in ("overall_accuracy", "miou")},
        "lost": not (n_in == rep.get("points_in") == rep.get("points_out")
                     == tiles["vpc_points"] == tiles["las_points"]) or tiles["mismatch"] > 0,
    }  # fmt: skip
    if args.ingest_at and n == int(args.ingest_at):
        print(f"[{n}] ingest: driver vs 1 and 2 workers ...", flush=True)
        r = subprocess.run([PY, "-c", INGEST_CODE, str(man), str(work / f"ingest_{n}.zarr")],
                           capture_output=True, text=True, env=_env(), cwd=str(ROOT))  # fmt: skip
        if r.returncode == 0:
            row["ingest"] = json.loads(r.stdout.strip().splitlines()[-1])
        else:
            row["ingest"] = {"error": r.stderr[-2000:]}
    if not args.keep:
        import shutil

        shutil.rmtree(out / "tiles.zarr", ignore_errors=True)
    print(json.dumps(row), flush=True)
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--points", type=float, nargs="+", default=[1e6, 1e7, 1e8])
    ap.add_argument("--workdir", type=Path, default=ROOT.parent / "scale_bench")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--ingest-at", type=float, default=1e7)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--keep", action="store_true", help="keep the jobs' stores")
    args = ap.parse_args(argv)
    work = args.workdir
    work.mkdir(parents=True, exist_ok=True)
    rows = []
    for n in sorted(int(v) for v in args.points):
        try:
            rows.append(one_size(n, args, work))
        except Exception as exc:  # a failed size is reported, not hidden
            print(f"[{n}] FAILED: {exc}", flush=True)
            rows.append({"points": n, "failed": str(exc)[-2000:]})
    ok = [r for r in rows if "failed" not in r]
    base = ok[0] if ok else None
    print()
    print("| points | job (s) | points/s | floor (s) | job / floor | s per point vs smallest "
          "| driver peak (MB) | worker peaks (MB) | lost |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        if "failed" in r:
            print(f"| {r['points']} | FAILED | | | | | | | |")
            continue
        per = (r["job_s"] / r["points"]) / (base["job_s"] / base["points"]) if base else 1.0
        pk = r["peaks_mb"]
        drv = max(pk.get("driver", [0.0]))
        wk = pk.get("worker", [])
        print(f"| {r['points']:,} | {r['job_s']:.1f} | {r['points_per_s']:,.0f} | "
              f"{r['floor_s']:.1f} | {r['floor_ratio']:.1f} | {per:.2f} | {drv:.0f} | "
              f"{', '.join(f'{v:.0f}' for v in wk[:4])} | {'YES' if r['lost'] else 'no'} |")  # fmt: skip
    for r in ok:
        pk = r["peaks_mb"]
        drv = max(pk.get("driver", [0.0]))
        wk = max(pk.get("worker", [0.0]) or [0.0])
        verdict = "PASS" if drv < GOAL_MB and wk < GOAL_MB else "FAIL"
        print(f"{verdict}: {r['points']:,} points: driver {drv:.0f} MB, largest worker "
              f"{wk:.0f} MB (goal < {GOAL_MB:.0f} each)")  # fmt: skip
        phases = pk.get("driver_by_phase") or {}
        if phases:
            print("  driver peak by phase (MB): "
                  + ", ".join(f"{k} {v:.0f}" for k, v in phases.items()))  # fmt: skip
        if "ingest" in r and "driver" in r["ingest"]:
            ig = r["ingest"]
            print(f"ingest of {r['points']:,} points: driver {ig['driver']:.1f} s, cluster 1 "
                  f"worker {ig['cluster_1']:.1f} s, 2 workers {ig['cluster_2']:.1f} s "
                  f"(1 -> 2 workers: {ig['cluster_1'] / ig['cluster_2']:.2f}x)")  # fmt: skip
    big = [r for r in ok if r["points"] >= 10_000_000]
    if len(big) >= 2:  # flat: the driver's peak does not grow with the points
        a, b = big[0], big[-1]
        da, db = max(a["peaks_mb"].get("driver", [0.0])), max(b["peaks_mb"].get("driver", [0.0]))
        print(f"driver {a['points']:,} -> {b['points']:,} points: {da:.0f} -> {db:.0f} MB "
              f"({db / max(da, 1e-9):.2f}x for {b['points'] / a['points']:.1f}x the points)")  # fmt: skip
    if args.json:
        args.json.write_text(json.dumps({"code": code_version(), "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
