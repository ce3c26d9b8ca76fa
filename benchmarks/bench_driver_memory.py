"""Peak resident memory of the job's driver process against the scan size.

::

    .venv/bin/python benchmarks/bench_driver_memory.py                     # 1 M, 5 M, 20 M
    .venv/bin/python benchmarks/bench_driver_memory.py --sizes 1e6 5e6 --code /tmp/old_checkout
    .venv/bin/python benchmarks/bench_driver_memory.py --workdir /tmp/bench_dm --json out.json

The scans are simulated first, in a child process of their own (``urbanmodel
demo`` would hold every simulated point in the driver), as one LAS file per
size: ``simulate_city_block`` blocks of at most ``--tile-points`` points laid
out 125 m apart, the layout of ``bench_ingest.py``. Then ``urbanmodel run`` runs
on each file in a fresh child process, with every stage of the default chain
(super-voxels, features, mCRF, RANSAC patches, planes), ``points.laz``, the
DTM/DSM rasters, the evaluation against the scan's classes and the recording,
on ``--workers`` local worker processes (their memory is not the driver's).

The ingest has its own memory budget (``[ingest] memory_mb``: scans that fit are
sorted in memory). The benchmark runs with ``memory_mb = 0`` (always spill to
disk) and ``chunk_points = --chunk-points`` so that the ingest's memory does not
depend on the scan size either, and it reports the ingest apart from the rest.
``points.laz`` is assembled per write window (``[output] write_chunk`` points,
default 2 M); the benchmark sets ``--write-chunk`` (500 k) so that the smallest
scan already fills whole windows.

The child measures its own ``VmHWM`` (``/proc/self/status``) per phase: at the
start of each phase it writes ``5`` to ``/proc/self/clear_refs``, which resets
the high-water mark to the current RSS, and it reads ``VmHWM`` at the phase's
end. The phases are delimited by wrapping the functions ``run_job`` calls
(``ingest``, ``run_graph``, ``write_points``, ``write_surface_models``,
``supervoxel_summary``, ``evaluate_job``, ``write_job_recording``); the time
between them (merges, patches, planes) is ``other``. ``driver`` is the
``report.json``'s ``peak_memory_mb.driver`` (``ru_maxrss`` of the whole run,
ingest included; the resets of the high-water mark lower it too, so the table
shows the largest phase peak instead). ``--code DIR`` runs the job with another checkout's
``pipeline`` and ``workers`` (``PYTHONPATH``), e.g. the code before a change.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
TILE_PITCH = 125.0  # metres between simulated blocks (the block is 120 m wide)
MB = 1 << 20
PHASES = [
    ("ingest", "pipeline.job", "ingest"),
    ("graph", "pipeline.job", "run_graph"),
    ("points_laz", "pipeline.job", "write_points"),
    ("rasters", "pipeline.job", "write_surface_models"),
    ("recording", "pipeline.report.observe", "write_job_recording"),
    ("supervoxels", "pipeline.job", "supervoxel_summary"),
    ("evaluate", "pipeline.job", "evaluate_job"),
]


# ----------------------------------------------------------------- child side
def _hwm_mb() -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    raise RuntimeError("no VmHWM in /proc/self/status")


def _reset_hwm() -> None:
    with open("/proc/self/clear_refs", "w") as fh:
        fh.write("5")


class _PhaseMeter:
    """Peak RSS (MiB) per phase: the high-water mark is reset at each phase's start."""

    def __init__(self) -> None:
        self.peaks: dict[str, float] = {}
        self.current = "start"
        _reset_hwm()

    def mark(self, phase: str) -> None:
        self.peaks[self.current] = max(self.peaks.get(self.current, 0.0), _hwm_mb())
        _reset_hwm()
        self.current = phase

    def wrap(self, phase: str, fn: Any) -> Any:
        def wrapped(*args: Any, **kwargs: Any) -> Any:
            self.mark(phase)
            try:
                return fn(*args, **kwargs)
            finally:
                self.mark("other")

        return wrapped


def child_run(las: str, out: str, config: str, workers: int) -> dict[str, Any]:
    """``urbanmodel run LAS --out OUT --config CONFIG`` in this process, with phase peaks."""
    import importlib

    meter = _PhaseMeter()
    for phase, module, name in PHASES:
        mod = importlib.import_module(module)
        setattr(mod, name, meter.wrap(phase, getattr(mod, name)))
    from pipeline.cli import main

    t0 = time.perf_counter()
    argv = ["run", las, "--out", out, "--config", config, "--no-progress"]
    argv += ["--workers", str(workers)]
    rc = main(argv)
    wall = time.perf_counter() - t0
    meter.mark("end")
    report = json.loads((Path(out) / "report.json").read_text())
    return {
        "rc": rc,
        "wall_s": round(wall, 1),
        "points": report["points_in"],
        "blocks": report["grid"]["n_blocks"],
        "driver_maxrss_mb": report["peak_memory_mb"]["driver"],
        "worker_maxrss_mb": report["peak_memory_mb"]["worker"],
        "phase_peak_mb": {k: round(v, 1) for k, v in meter.peaks.items() if k != "start"},
        "timings": report["timings"],
        "miou": (report.get("metrics") or {}).get("miou"),
    }


def child_generate(n_points: int, path: str, tile_points: int) -> dict[str, Any]:
    """A LAS file of about ``n_points`` simulated points (blocks of ``tile_points``)."""
    import laspy
    import numpy as np

    from pipeline.sim import SceneConfig, scan_las_header, simulate_city_block

    base = (500_000.0, 4_000_000.0)
    n_tiles = max(1, math.ceil(n_points / tile_points))
    side = math.ceil(math.sqrt(n_tiles))
    offsets = np.array([math.floor(base[0]) - 100, math.floor(base[1]) - 100, -10])
    header = scan_las_header(offsets, 0.001)
    t0 = time.perf_counter()
    total = 0
    tmp = Path(path + ".part")
    with laspy.open(tmp, mode="w", header=header, do_compress=False) as w:
        for k in range(n_tiles):
            want = max(1_000, min(tile_points, n_points - k * tile_points))
            ox = base[0] + TILE_PITCH * (k % side)
            oy = base[1] + TILE_PITCH * (k // side)
            scan = simulate_city_block(SceneConfig(n_points=want, seed=k, origin=(ox, oy, 0.0)))
            pts = laspy.ScaleAwarePointRecord.zeros(len(scan.xyz), header=header)
            pts.x, pts.y, pts.z = scan.xyz[:, 0], scan.xyz[:, 1], scan.xyz[:, 2]
            pts.red, pts.green, pts.blue = scan.rgb[:, 0], scan.rgb[:, 1], scan.rgb[:, 2]
            pts.intensity = scan.intensity
            pts.classification = scan.classification
            pts.point_source_id = (scan.station + 4 * k).astype(np.uint16)
            pts.plane_id = scan.plane_id
            w.write_points(pts)
            total += len(scan.xyz)
            del scan, pts
    tmp.replace(path)
    return {"points": total, "tiles": n_tiles, "generate_s": round(time.perf_counter() - t0, 1)}


# ---------------------------------------------------------------- parent side
def _child(args: list[str], code: Path) -> dict[str, Any]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(code), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    cmd = [sys.executable, str(Path(__file__).resolve()), "--_child", *args]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=code, env=env)
    if r.returncode != 0:
        raise RuntimeError(f"child {args} failed ({r.returncode}):\n{r.stderr[-4000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def _after_ingest(r: dict[str, Any]) -> float:
    return max(v for k, v in r["phase_peak_mb"].items() if k != "ingest")


def _table(rows: list[dict[str, Any]]) -> str:
    phases = [p for p, _, _ in PHASES] + ["other"]
    head = ["points", "blocks", "peak (all)", *phases, "after ingest", "wall s"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        pk = r["phase_peak_mb"]
        cells = [f"{r['points'] / 1e6:.2f} M", str(r["blocks"]), f"{max(pk.values()):.0f}"]
        cells += [f"{pk[p]:.0f}" if p in pk else "-" for p in phases]
        cells += [f"{_after_ingest(r):.0f}", f"{r['wall_s']:.0f}"]
        lines.append("| " + " | ".join(cells) + " |")
    if len(rows) > 1:
        a, b = rows[0], rows[-1]
        lines.append("")
        lines.append(
            f"ratio {b['points'] / 1e6:.1f} M / {a['points'] / 1e6:.1f} M: peak (all) "
            f"{max(b['phase_peak_mb'].values()) / max(a['phase_peak_mb'].values()):.2f}, "
            f"peak after the ingest {_after_ingest(b) / _after_ingest(a):.2f}"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", nargs="+", type=float, default=[1e6, 5e6, 20e6])
    ap.add_argument("--workdir", type=Path, help="cache of the scans and the job outputs")
    ap.add_argument("--code", type=Path, default=ROOT, help="checkout whose code runs the jobs")
    ap.add_argument("--workers", type=int, default=2, help="local Dask worker processes")
    ap.add_argument("--tile-points", type=int, default=5_000_000)
    ap.add_argument("--chunk-points", type=int, default=500_000, help="[ingest] chunk_points")
    ap.add_argument("--write-chunk", type=int, default=500_000, help="[output] write_chunk")
    ap.add_argument("--json", type=Path, help="write the runs as JSON")
    args = ap.parse_args(argv)
    tmp = None
    if args.workdir is None:
        tmp = tempfile.TemporaryDirectory(prefix="bench_driver_memory_")
        workdir = Path(tmp.name)
    else:
        workdir = args.workdir
        workdir.mkdir(parents=True, exist_ok=True)
    code = args.code.resolve()
    cfg = workdir / "bench.toml"
    cfg.write_text(
        f"[ingest]\nmemory_mb = 0\nchunk_points = {args.chunk_points}\n\n"
        f"[output]\nwrite_chunk = {args.write_chunk}\n"
    )
    rows = []
    for size in args.sizes:
        n = int(size)
        las = workdir / f"scan_{n / 1e6:g}M.las"
        if not las.is_file():
            g = _child(["generate", str(n), str(las), str(args.tile_points)], ROOT)
            print(f"simulated {g['points']} points in {g['generate_s']} s -> {las}", flush=True)
        out = workdir / f"run_{n / 1e6:g}M"
        if out.exists():  # a fresh job: no reused store, no resumed blocks
            shutil.rmtree(out)
        r = _child(["run", str(las), str(out), str(cfg), str(args.workers)], code)
        rows.append(r)
        print(json.dumps(r), flush=True)
    print(f"\ncode: {code}\npeak RSS of the driver, MiB (VmHWM per phase):\n")
    print(_table(rows))
    if args.json:
        args.json.write_text(json.dumps({"code": str(code), "runs": rows}, indent=2) + "\n")
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--_child":
        kind, rest = sys.argv[2], sys.argv[3:]
        if kind == "generate":
            res = child_generate(int(rest[0]), rest[1], int(rest[2]))
        else:
            res = child_run(rest[0], rest[1], rest[2], int(rest[3]))
        print(json.dumps(res))
        sys.exit(0)
    sys.exit(main())
