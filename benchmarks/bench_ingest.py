"""Benchmark of the streamed ingest against laspy's own read (the floor).

    .venv/bin/python benchmarks/bench_ingest.py [--sizes 5e6 20e6] [--repeat 3]
        [--workdir DIR] [--skip-demo] [--json OUT.json] [--profile]

For every size N a synthetic TLS-like city-block scan of about N points is
generated once (cached in ``--workdir``) as one LAS and one LAZ file. For each
file, in a fresh subprocess per measurement so the peak RSS is that run's own,
``--repeat`` times, alternating:

* floor:  ``laspy.read(path)`` and materialising x, y, z as float64 arrays;
* ingest: ``pipeline.engine.ingest.ingest([path], store, JobConfig(grid.divisions=400))``
  with the default chunk sizes, into a fresh store.

Medians of the times are reported with their ratio (ingest / floor, both measured
in this run: the machine is noisy), the peak RSS of each child
(``ru_maxrss``) and PASS/FAIL against the issue's goals:

* LAS:  ingest >= 2 M points/s;
* LAZ:  ingest time <= 2 x laspy's LAZ read time;
* both: ingest peak RSS < 1.5 GB (1500 MB, whatever the scan size).

Unless ``--skip-demo``, ``urbanmodel demo --out DIR --no-progress`` (about 1 M
points, every stage) is run once and its wall time checked against 60 s, with the
stage ``timings`` of its ``report.json``. ``--profile`` adds a cProfile of one
ingest of the smallest LAS file.

Sizes above ``--tile-points`` (5 M) are simulated as several blocks of the city
scene with different seeds, placed side by side (125 m apart), and streamed into
one file, so the simulator's memory stays that of one 5 M point block.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
from _common import code_version  # noqa: E402 (benchmarks/ is the script's folder)

GOAL_LAS_MPTS = 2.0  # M points/s
GOAL_LAZ_RATIO = 2.0  # ingest time / laspy read time
GOAL_RSS_MB = 1500.0  # 1.5 GB, decimal megabytes
GOAL_DEMO_S = 60.0
TILE_PITCH = 125.0  # metres between simulated blocks (the block is 120 m wide)
MB = 1e6


# ----------------------------------------------------------------- children
def _rss_mb() -> float:
    """Peak resident set of this process so far, MB.

    ``VmHWM`` of ``/proc/self/status`` (the high-water mark of this process's own
    address space). ``getrusage(RUSAGE_SELF).ru_maxrss`` is not used on Linux: the
    kernel carries it over from the parent across fork + exec, so a child of a
    parent that once held 1 GB would report at least 1 GB.
    """
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024 / MB
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / MB  # KiB on Linux


def _maxrss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / MB


def _child_floor(path: str) -> dict[str, Any]:
    import laspy
    import numpy as np

    rss0 = _rss_mb()
    t0 = time.perf_counter()
    las = laspy.read(path)
    x = np.asarray(las.x)
    y = np.asarray(las.y)
    z = np.asarray(las.z)
    seconds = time.perf_counter() - t0
    n = int(x.shape[0])
    assert y.shape[0] == n and z.shape[0] == n
    return {
        "seconds": seconds,
        "points": n,
        "rss_mb": _rss_mb(),
        "ru_maxrss_mb": _maxrss_mb(),
        "rss_imports_mb": rss0,
    }


def _child_ingest(path: str, store: str, profile: str | None = None) -> dict[str, Any]:
    sys.path.insert(0, str(ROOT))
    from pipeline.config import JobConfig
    from pipeline.engine.ingest import ingest

    cfg = JobConfig().replace(**{"grid.divisions": 400})
    if Path(store).exists():
        shutil.rmtree(store)
    rss0 = _rss_mb()
    prof = None
    if profile:
        import cProfile

        prof = cProfile.Profile()
        prof.enable()
    t0 = time.perf_counter()
    res = ingest([path], store, cfg)
    seconds = time.perf_counter() - t0
    if prof is not None:
        prof.disable()
        prof.dump_stats(profile)
    if res.reused:
        raise RuntimeError("ingest reused an existing store; the benchmark needs a fresh one")
    out = {
        "seconds": seconds,
        "points": int(res.points),
        "rss_mb": _rss_mb(),
        "ru_maxrss_mb": _maxrss_mb(),
        "rss_imports_mb": rss0,
        "blocks": int(res.store.grid.n_blocks),
        "store_mb": _du(Path(store)) / MB,
    }
    shutil.rmtree(store, ignore_errors=True)
    return out


def _du(p: Path) -> int:
    return sum(f.stat().st_size for f in p.rglob("*") if f.is_file())


def _run_child(args: list[str]) -> dict[str, Any]:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--_child", *args]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    if r.returncode != 0:
        raise RuntimeError(f"child {args} failed ({r.returncode}):\n{r.stderr[-4000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


# --------------------------------------------------------------- generation
def _las_header(origin_xy: tuple[float, float]) -> Any:
    """The header ``write_scans_las`` uses, with a frame around ``origin_xy``."""
    import numpy as np

    sys.path.insert(0, str(ROOT))
    from pipeline.sim import scan_las_header

    offsets = np.array([math.floor(origin_xy[0]) - 100, math.floor(origin_xy[1]) - 100, -10])
    return scan_las_header(offsets, 0.001)


def generate(n_points: int, workdir: Path, tile_points: int) -> dict[str, Any]:
    """``scan_<N>.las`` and ``scan_<N>.laz`` of about ``n_points`` points (cached)."""
    import laspy
    import numpy as np

    sys.path.insert(0, str(ROOT))
    from pipeline.sim import SceneConfig, simulate_city_block

    tag = f"{n_points / 1e6:g}M"
    las_p = workdir / f"scan_{tag}.las"
    laz_p = workdir / f"scan_{tag}.laz"
    meta_p = workdir / f"scan_{tag}.json"
    if las_p.is_file() and laz_p.is_file() and meta_p.is_file():
        meta = json.loads(meta_p.read_text())
        if meta.get("requested") == n_points and meta.get("tile_points") == tile_points:
            meta["cached"] = True
            return meta
    n_tiles = max(1, math.ceil(n_points / tile_points))
    side = math.ceil(math.sqrt(n_tiles))
    base = (500_000.0, 4_000_000.0)  # a UTM-like origin, as real scans have
    t0 = time.perf_counter()
    header = _las_header(base)
    total = 0
    tmp_las = las_p.with_suffix(".las.part")
    tmp_laz = laz_p.with_suffix(".laz.part")
    with (
        laspy.open(tmp_las, mode="w", header=header, do_compress=False) as w_las,
        laspy.open(tmp_laz, mode="w", header=header, do_compress=True) as w_laz,
    ):
        for k in range(n_tiles):
            want = min(tile_points, n_points - k * tile_points)
            want = max(want, 1_000)
            ox = base[0] + TILE_PITCH * (k % side)
            oy = base[1] + TILE_PITCH * (k // side)
            scan = simulate_city_block(SceneConfig(n_points=want, seed=k, origin=(ox, oy, 0.0)))
            n = len(scan.xyz)
            pts = laspy.ScaleAwarePointRecord.zeros(n, header=header)
            pts.x = scan.xyz[:, 0]
            pts.y = scan.xyz[:, 1]
            pts.z = scan.xyz[:, 2]
            pts.red = scan.rgb[:, 0]
            pts.green = scan.rgb[:, 1]
            pts.blue = scan.rgb[:, 2]
            pts.intensity = scan.intensity
            pts.classification = scan.classification
            pts.point_source_id = (scan.station + 4 * k).astype(np.uint16)
            pts.plane_id = scan.plane_id
            pts.row = scan.row
            pts.col = scan.col
            pts.range = scan.range
            del scan
            w_las.write_points(pts)
            w_laz.write_points(pts)
            total += n
            del pts
    tmp_las.replace(las_p)
    tmp_laz.replace(laz_p)
    meta = {
        "requested": n_points,
        "points": total,
        "tiles": n_tiles,
        "tile_points": tile_points,
        "las": str(las_p),
        "laz": str(laz_p),
        "las_mb": las_p.stat().st_size / MB,
        "laz_mb": laz_p.stat().st_size / MB,
        "generate_s": time.perf_counter() - t0,
    }
    meta_p.write_text(json.dumps(meta, indent=2))
    meta["cached"] = False
    return meta


# --------------------------------------------------------------------- demo
def run_demo(workdir: Path) -> dict[str, Any]:
    out = workdir / "demo"
    if out.exists():
        shutil.rmtree(out)
    exe = Path(sys.executable).with_name("urbanmodel")
    cmd = [str(exe) if exe.is_file() else "urbanmodel", "demo", "--out", str(out), "--no-progress"]
    log = workdir / "demo.log"
    t0 = time.perf_counter()
    with open(log, "w") as fh:
        p = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, cwd=ROOT)
        # wait4: the rusage of this child (and the descendants it waited for) only
        _, status, ru = os.wait4(p.pid, 0)
        p.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - t0
    res: dict[str, Any] = {
        "command": " ".join(cmd),
        "returncode": p.returncode,
        "wall_s": wall,
        "peak_rss_largest_process_mb": ru.ru_maxrss * 1024 / MB,
        "log": str(log),
    }
    rep = out / "report.json"
    if rep.is_file():
        report = json.loads(rep.read_text())
        res["timings"] = report.get("timings")
        res["points"] = report.get("points_out")
    res["pass"] = p.returncode == 0 and wall < GOAL_DEMO_S
    if p.returncode != 0:
        res["log_tail"] = log.read_text()[-3000:]
    return res


# ------------------------------------------------------------------- report
def _code_version() -> dict[str, Any]:
    return code_version(
        ["pipeline/engine/ingest.py", "pipeline/engine/store.py", "pipeline/io/readers.py"]
    )


def _row(kind: str, meta: dict[str, Any], floors: list[dict], ings: list[dict]) -> dict[str, Any]:
    n = meta["points"]
    fs = statistics.median(r["seconds"] for r in floors)
    ins = statistics.median(r["seconds"] for r in ings)
    rss_f = max(r["rss_mb"] for r in floors)
    rss_i = max(r["rss_mb"] for r in ings)
    ratio = ins / fs
    if kind == "las":
        checks = {"speed": n / ins / 1e6 >= GOAL_LAS_MPTS}
    else:
        checks = {"speed": ratio <= GOAL_LAZ_RATIO}
    checks["rss"] = rss_i < GOAL_RSS_MB
    return {
        "file": Path(meta[kind]).name,
        "kind": kind,
        "points": n,
        "file_mb": meta[f"{kind}_mb"],
        "floor_s": fs,
        "floor_mpts": n / fs / 1e6,
        "ingest_s": ins,
        "ingest_mpts": n / ins / 1e6,
        "ratio": ratio,
        "rss_floor_mb": rss_f,
        "rss_ingest_mb": rss_i,
        "floor_min_s": min(r["seconds"] for r in floors),
        "ingest_min_s": min(r["seconds"] for r in ings),
        "floor_runs_s": [r["seconds"] for r in floors],
        "ingest_runs_s": [r["seconds"] for r in ings],
        "rss_ingest_runs_mb": [r["rss_mb"] for r in ings],
        "rss_imports_ingest_mb": ings[0]["rss_imports_mb"],
        "store_mb": ings[0]["store_mb"],
        "checks": checks,
        "pass": all(checks.values()),
    }


def _table(rows: list[dict[str, Any]]) -> str:
    head = (
        "| file | points | floor s | floor Mpts/s | ingest s | ingest Mpts/s | ingest/floor "
        "| RSS floor MB | RSS ingest MB | goal | result |"
    )
    lines = [head, "|" + "---|" * 11]
    for r in rows:
        if r["kind"] == "las":
            goal = f"≥ {GOAL_LAS_MPTS:g} Mpts/s, RSS < {GOAL_RSS_MB:g} MB"
        else:
            goal = f"≤ {GOAL_LAZ_RATIO:g}x floor, RSS < {GOAL_RSS_MB:g} MB"
        verdict = ", ".join(f"{k} {'PASS' if v else 'FAIL'}" for k, v in r["checks"].items())
        lines.append(
            f"| {r['file']} | {r['points'] / 1e6:.2f} M | {r['floor_s']:.2f} | "
            f"{r['floor_mpts']:.1f} | {r['ingest_s']:.2f} | {r['ingest_mpts']:.2f} | "
            f"{r['ratio']:.1f}x | {r['rss_floor_mb']:.0f} | {r['rss_ingest_mb']:.0f} | "
            f"{goal} | {verdict} |"
        )
    return "\n".join(lines)


def _print_profile(stats_path: Path, top: int = 25) -> str:
    import io
    import pstats

    buf = io.StringIO()
    st = pstats.Stats(str(stats_path), stream=buf)
    st.sort_stats("tottime").print_stats(top)
    st.sort_stats("cumulative").print_stats(top)
    return buf.getvalue()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--sizes",
        nargs="+",
        type=float,
        default=[5e6, 20e6],
        help="scan sizes, points (default 5e6 20e6)",
    )
    ap.add_argument("--repeat", type=int, default=3, help="runs per measurement (median)")
    ap.add_argument("--workdir", type=Path, help="scan cache and stores (default: a tmp dir)")
    ap.add_argument("--skip-demo", action="store_true", help="do not run `urbanmodel demo`")
    ap.add_argument("--json", type=Path, help="write the results here as JSON")
    ap.add_argument("--formats", nargs="+", default=["las", "laz"], choices=["las", "laz"])
    ap.add_argument(
        "--tile-points", type=int, default=5_000_000, help="max points simulated at once"
    )
    ap.add_argument(
        "--profile", action="store_true", help="cProfile one ingest of the smallest LAS file"
    )
    ap.add_argument("--_child", nargs="+", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    if args._child:
        kind, *rest = args._child
        if kind == "floor":
            res = _child_floor(*rest)
        elif kind == "ingest":
            res = _child_ingest(*rest)
        else:  # generate N WORKDIR TILE_POINTS
            res = generate(int(rest[0]), Path(rest[1]), int(rest[2]))
            if not res["cached"]:
                res["generate_rss_mb"] = _rss_mb()
        print(json.dumps(res))
        return 0

    own_tmp = args.workdir is None
    workdir = Path(tempfile.mkdtemp(prefix="bench_ingest_")) if own_tmp else args.workdir
    workdir.mkdir(parents=True, exist_ok=True)
    results: dict[str, Any] = {
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "machine": {
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "platform": platform.platform(),
        },
        "code": _code_version(),
        "repeat": args.repeat,
        "goals": {
            "las_ingest_mpts_min": GOAL_LAS_MPTS,
            "laz_ingest_over_floor_max": GOAL_LAZ_RATIO,
            "ingest_rss_mb_max": GOAL_RSS_MB,
            "demo_s_max": GOAL_DEMO_S,
        },
        "scans": [],
        "rows": [],
    }
    try:
        import laspy
        import numpy as np
        import zarr

        results["versions"] = {"laspy": laspy.__version__, "numpy": np.__version__}
        results["versions"]["zarr"] = zarr.__version__
        print(
            f"bench_ingest: commit {results['code']['commit']}, {os.cpu_count()} cpus, "
            f"workdir {workdir}",
            flush=True,
        )
        for size in args.sizes:
            n = int(size)
            # in a child, so this process stays small (its children inherit nothing)
            meta = _run_child(["generate", str(n), str(workdir), str(args.tile_points)])
            results["scans"].append(meta)
            print(
                f"scan {n / 1e6:g} M: {meta['points']} points, {meta['tiles']} tile(s), "
                f"LAS {meta['las_mb']:.0f} MB, LAZ {meta['laz_mb']:.0f} MB"
                + (
                    " (cached)"
                    if meta["cached"]
                    else f" (generated in {meta['generate_s']:.0f} s)"
                ),
                flush=True,
            )
            for kind in args.formats:
                path = meta[kind]
                store = str(workdir / f"store_{Path(path).stem}_{kind}.zarr")
                floors, ings = [], []
                for i in range(args.repeat):
                    floors.append(_run_child(["floor", path]))
                    ings.append(_run_child(["ingest", path, store]))
                    print(
                        f"  {Path(path).name} run {i + 1}/{args.repeat}: "
                        f"floor {floors[-1]['seconds']:.2f} s ({floors[-1]['rss_mb']:.0f} MB), "
                        f"ingest {ings[-1]['seconds']:.2f} s ({ings[-1]['rss_mb']:.0f} MB)",
                        flush=True,
                    )
                    if ings[-1]["points"] != meta["points"]:
                        raise RuntimeError(
                            f"ingest stored {ings[-1]['points']} points of {meta['points']}"
                        )
                results["rows"].append(_row(kind, meta, floors, ings))
        if args.profile and results["scans"]:
            small = min(results["scans"], key=lambda m: m["points"])
            prof = workdir / "ingest.prof"
            store = str(workdir / "store_profile.zarr")
            r = _run_child(["ingest", small["las"], store, str(prof)])
            results["profile"] = {
                "file": small["las"],
                "seconds": r["seconds"],
                "stats": str(prof),
            }
            print(
                f"\ncProfile of one ingest of {Path(small['las']).name} ({r['seconds']:.2f} s "
                "under the profiler):"
            )
            print(_print_profile(prof))
        if not args.skip_demo:
            print("running urbanmodel demo ...", flush=True)
            results["demo"] = run_demo(workdir)
        print()
        print(_table(results["rows"]))
        if "demo" in results:
            d = results["demo"]
            t = d.get("timings") or {}
            print(
                f"\ndemo: {d.get('points')} points, wall {d['wall_s']:.1f} s "
                f"(goal < {GOAL_DEMO_S:g} s) -> {'PASS' if d['pass'] else 'FAIL'}; "
                "report timings: " + ", ".join(f"{k} {v:.2f} s" for k, v in t.items())
            )
            if d["returncode"] != 0:
                print(f"demo failed (rc {d['returncode']}):\n{d.get('log_tail', '')}")
        ok = all(r["pass"] for r in results["rows"]) and results.get("demo", {}).get("pass", True)
        results["all_pass"] = ok
        print(f"\noverall: {'PASS' if ok else 'FAIL'} (commit {results['code']['commit']})")
    finally:
        if args.json:
            args.json.write_text(json.dumps(results, indent=2, default=str))
        if own_tmp:
            shutil.rmtree(workdir, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
