"""The whole job against the I/O floor, per scene, with per-stage peers (issue 20).

    .venv/bin/python benchmarks/bench_e2e.py [--scenes demo dense oakland aerial]
        [--demo-points 1000000] [--dense-points 20000000] [--dense-stations 2]
        [--peers] [--workdir DIR] [--json OUT] [--keep]

For every scene the inputs are made once (cached in ``--workdir``) and then, in
the same run, one after the other:

1. **the I/O floor**: a fresh Python process that reads every input (laspy for
   LAS/LAZ; the job's own reader for the Oakland ASCII files, which laspy cannot
   read) and writes the same points as one LAZ file, start-up included
   (the best of two runs);
2. **the job**: ``urbanmodel run INPUTS --out DIR --no-progress`` in a fresh
   process, all stages on (super-voxels, features, mCRF, RANSAC, the global
   planes, every output, the recording), the machine's 2 local workers. Its
   ``report.json`` gives the driver's phases (``timings``) and each stage's
   seconds summed over the blocks; the process's CPU seconds (its own and its
   waited-for children's, i.e. the Dask workers') give the CPU utilisation over the
   wall time, and the blocks' task seconds over the block graph's wall time give
   the utilisation of the 2 workers during the graph;
3. **a tiny job** (2,000 points of the same scene) for the fixed start-up cost;
   with ``--baseline CHECKOUT`` the same two jobs also run with that checkout's code
   (e.g. a ``git worktree`` of an earlier commit), just before ours, so that the
   speed-up is measured in the same run (these machines' speed moves by 2x);
4. with ``--peers``, the peers on the same points (bench extra): a k-NN graph
   build (``cKDTree(k=16, workers=2)``, the super-voxel benchmark's baseline),
   pgeof's k-NN + eigen-features (k = 16), and a point-wise gradient-boosting
   classifier's predict (scikit-learn ``HistGradientBoostingClassifier``, trained
   on 50 k of the points on their labels and pgeof features).

Scenes: ``demo`` (the demo's fixed layout, ``--demo-points``), ``dense`` (the
simulator's layout at a fine angular step from ``--dense-stations`` stations,
``--dense-points``: a tripod-style scan, up to tens of thousands of points per
15 cm division near a station), ``oakland`` (the 17 Oakland blocks, 1.6 M MLS
points, ASCII), ``aerial`` (each LAS/LAZ file of
``../shared/data/aerial_lidar_samples``, one job each; PLY is not a job input).

Goals (issue 20): wall / floor <= 10 on every scene; the dense scan's per-point
cost within 1.2x of the demo's; a 100 k point job at most 3x the per-point cost
of a 1 M point job; the graph's utilisation >= 90 % of 2 cores. The PASS/FAIL
lines print them; the exit code is 0 as long as it runs.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
from _common import code_version  # noqa: E402 (benchmarks/ is the script's folder)

if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

DATA = ROOT.parent / "shared" / "data"  # beside the repo (``--data`` for a worktree elsewhere)
GOAL_FLOOR_RATIO = 10.0
GOAL_DENSITY = 1.2
GOAL_SMALL = 3.0
GOAL_UTIL = 0.90
WORKERS = 2
PY = sys.executable

FLOOR_CODE = r"""
import sys, numpy as np, laspy
out, paths = sys.argv[1], sys.argv[2:]
xyz, rgb, cls = [], [], []
for p in paths:
    if p.lower().endswith((".las", ".laz")):
        las = laspy.read(p)
        xyz.append(np.column_stack([las.x, las.y, las.z]))
        rgb.append(np.column_stack([las.red, las.green, las.blue])
                   if "red" in las.point_format.dimension_names else None)
        cls.append(np.asarray(las.classification))
    else:
        from pipeline.io.readers import open_source
        for ch in open_source(p).chunks(1 << 20):
            xyz.append(ch.xyz); rgb.append(ch.rgb)
            cls.append(np.zeros(len(ch), np.uint8) if ch.label is None
                       else np.clip(ch.label, 0, 255).astype(np.uint8))
xyz = np.concatenate(xyz)
hdr = laspy.LasHeader(point_format=7, version="1.4")
hdr.scales = np.array([0.001, 0.001, 0.001]); hdr.offsets = np.floor(xyz.min(axis=0))
las = laspy.LasData(hdr)
las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
if all(r is not None for r in rgb):
    r = np.concatenate(rgb); las.red, las.green, las.blue = r[:, 0], r[:, 1], r[:, 2]
las.classification = np.concatenate(cls)
las.write(out)
print(len(xyz))
"""


def _timed_process(
    cmd: list[str], env: dict[str, str] | None = None, cwd: Path = ROOT
) -> dict[str, Any]:
    """Run ``cmd`` in ``cwd``; wall and CPU seconds (the process and its waited-for children).

    ``python -m`` puts ``cwd`` first on the module path: a job of another checkout runs
    in that checkout."""
    with tempfile.TemporaryFile() as fo, tempfile.TemporaryFile() as fe:
        t = time.perf_counter()
        p = subprocess.Popen(cmd, stdout=fo, stderr=fe, env=env, cwd=str(cwd))
        _, status, ru = os.wait4(p.pid, 0)
        wall = time.perf_counter() - t
        p.returncode = rc = os.waitstatus_to_exitcode(status)
        fo.seek(0)
        fe.seek(0)
        out, err = fo.read().decode(), fe.read().decode()
    if rc != 0:
        raise RuntimeError(f"{' '.join(cmd[:4])}... exited {rc}:\n{err[-3000:]}")
    return {"wall": wall, "cpu": ru.ru_utime + ru.ru_stime, "stdout": out, "stderr": err}


def _env(root: Path = ROOT) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(root) + os.pathsep + env.get("PYTHONPATH", "")
    return env


# ------------------------------------------------------------------ the scenes
def _simulate(kind: str, n: int, stations: int, out: Path) -> list[Path]:
    code = (
        "import sys; from pathlib import Path\n"
        "from pipeline.sim import SceneConfig, simulate_city_block, write_scans_las\n"
        f"sc = SceneConfig(n_points={n}, stations={stations}, seed=0)\n"
        "scan = simulate_city_block(sc)\n"
        f"write_scans_las(scan, Path({str(out)!r}))\n"
    )
    if not any(out.glob("scan_*.las")):
        out.mkdir(parents=True, exist_ok=True)
        t = time.perf_counter()
        _timed_process([PY, "-c", code], env=_env())
        print(f"  simulated {kind}: {time.perf_counter() - t:.0f} s")
    return sorted(out.glob("scan_*.las"))


def scenes(args: argparse.Namespace, work: Path) -> list[tuple[str, list[Path]]]:
    out: list[tuple[str, list[Path]]] = []
    for s in args.scenes:
        if s == "demo":
            out.append(("demo", _simulate("demo", args.demo_points, 4, work / "demo")))
        elif s == "dense":
            d = work / f"dense_{args.dense_points}_{args.dense_stations}"
            out.append(("dense", _simulate("dense", args.dense_points, args.dense_stations, d)))
        elif s == "oakland":
            files = sorted((args.data / "oakland3d").glob("oakland_part*.xyz_label_conf"))
            if not files:
                print(f"  oakland: skipped ({args.data / 'oakland3d'} absent)")
                continue
            out.append(("oakland", files))
        elif s == "aerial":
            files = sorted((args.data / "aerial_lidar_samples").glob("*.la[sz]"))
            if not files:
                print(f"  aerial: skipped ({args.data / 'aerial_lidar_samples'} absent)")
            out.extend((f"aerial:{f.stem}", [f]) for f in files)
        else:
            raise SystemExit(f"--scenes: unknown scene {s!r}; valid: demo dense oakland aerial")
    return out


def _tiny(inputs: list[Path], work: Path, n: int = 2000) -> list[Path]:
    """The first ``n`` points of the scene's inputs (LAS) or lines (ASCII)."""
    p = inputs[0]
    if p.suffix.lower() in (".las", ".laz"):
        import laspy

        las = laspy.read(p)
        dst = work / f"tiny_{p.stem}.las"
        sub = laspy.LasData(las.header)
        sub.points = las.points[: min(n, len(las.points))]
        sub.write(dst)
        return [dst]
    dst = work / f"tiny_{p.name}"
    with p.open() as f, dst.open("w") as g:
        for i, line in enumerate(f):
            if i >= n:
                break
            g.write(line)
    return [dst]


# -------------------------------------------------------------------- the peers
def peers(inputs: list[Path], report_out: Path) -> dict[str, float]:
    """Peer seconds on the job's points (read back from its ``points.laz``)."""
    import laspy
    from scipy.spatial import cKDTree

    las = laspy.read(report_out / "points.laz")
    xyz = np.column_stack([las.x, las.y, las.z])
    res: dict[str, float] = {}
    t = time.perf_counter()
    cKDTree(xyz).query(xyz, k=16, workers=WORKERS)
    res["knn16_s"] = time.perf_counter() - t
    try:
        import pgeof
    except ImportError:
        return res
    c = (xyz - xyz.mean(axis=0)).astype(np.float32)
    t = time.perf_counter()
    idx, _ = pgeof.knn_search(c, c, 16)
    ptr = np.arange(0, idx.size + 1, 16, dtype=np.uint32)
    feats = pgeof.compute_features(c, idx.reshape(-1).astype(np.uint32), ptr, k_min=1)
    res["pgeof_s"] = time.perf_counter() - t
    try:
        from sklearn.ensemble import HistGradientBoostingClassifier
    except ImportError:
        return res
    y = np.asarray(las.classification)
    x = np.column_stack([feats, c[:, 2:3]])
    rng = np.random.default_rng(0)
    tr = rng.choice(len(x), size=min(50_000, len(x)), replace=False)
    if np.unique(y[tr]).size < 2:
        return res
    hgb = HistGradientBoostingClassifier(max_iter=100, random_state=0).fit(x[tr], y[tr])
    t = time.perf_counter()
    hgb.predict(x)
    res["hgb_predict_s"] = time.perf_counter() - t
    return res


# ---------------------------------------------------------------------- measure
def _job(
    inputs: list[Path], work: Path, name: str, root: Path, tiny: list[Path]
) -> dict[str, Any]:
    """One job (and the 2 k-point job) with the code of checkout ``root``."""
    tag = f"{name.replace(':', '_')}_{abs(hash(str(root))) % 10**6}"
    out = work / f"out_{tag}"
    shutil.rmtree(out, ignore_errors=True)
    um = [PY, "-m", "pipeline.cli", "run"]
    env = _env(root)
    r = _timed_process(
        [*um, *map(str, inputs), "--out", str(out), "--no-progress"], env=env, cwd=root
    )
    rep = json.loads((out / "report.json").read_text())
    tiny_out = work / f"tiny_out_{tag}"
    shutil.rmtree(tiny_out, ignore_errors=True)
    rt = _timed_process(
        [*um, *map(str, tiny), "--out", str(tiny_out), "--no-progress"], env=env, cwd=root
    )
    shutil.rmtree(tiny_out, ignore_errors=True)
    tm = rep.get("timings", {})
    stages = {
        k: v.get("seconds_this_run")
        for k, v in rep.get("stages", {}).items()
        if isinstance(v, dict) and "seconds_this_run" in v
    }
    block_s = sum(v.get("seconds", 0.0) for v in rep.get("block_stats", {}).values())
    graph = float(tm.get("graph", 0.0))
    return {
        "out": out,
        "wall_s": round(r["wall"], 3),
        "cpu_util": round(r["cpu"] / (r["wall"] * WORKERS), 3),
        "graph_util": round(block_s / max(graph * WORKERS, 1e-9), 3) if block_s else None,
        "timings": tm,
        "stage_seconds": stages,
        "blocks": rep.get("grid", {}).get("n_blocks"),
        "tiny_wall_s": round(rt["wall"], 3),
        "metrics": {
            k: rep.get("metrics", {}).get(k)
            for k in ("overall_accuracy", "mean_iou")
            if k in rep.get("metrics", {})
        },
    }


def run_scene(name: str, inputs: list[Path], work: Path, args: argparse.Namespace) -> dict:
    n_in = 0
    floors = []
    for _ in range(2):
        f = work / f"floor_{name.replace(':', '_')}.laz"
        r = _timed_process([PY, "-c", FLOOR_CODE, str(f), *map(str, inputs)], env=_env())
        floors.append(r["wall"])
        n_in = int(r["stdout"].split()[-1])
        f.unlink(missing_ok=True)
    floor = min(floors)
    tiny = _tiny(inputs, work)
    base = None
    if args.baseline is not None:  # the other checkout first, then ours, in the same run
        base = _job(inputs, work, name, args.baseline, tiny)
        if not args.keep:
            shutil.rmtree(base.pop("out"), ignore_errors=True)
        else:
            base["out"] = str(base["out"])
    ours = _job(inputs, work, name, ROOT, tiny)
    out = ours.pop("out")
    res: dict[str, Any] = {
        "points": n_in,
        "floor_s": round(floor, 3),
        "ratio": round(ours["wall_s"] / floor, 2),
        "points_per_s": round(n_in / ours["wall_s"], 1),
        **ours,
    }
    stages = ours["stage_seconds"]
    if base is not None:
        res["baseline"] = {
            **base,
            "ratio": round(base["wall_s"] / floor, 2),
            "points_per_s": round(n_in / base["wall_s"], 1),
        }
        res["speedup"] = round(base["wall_s"] / ours["wall_s"], 3)
    if args.peers:
        pr = peers(inputs, out)
        res["peers"] = {k: round(v, 3) for k, v in pr.items()}
        half = 1.0 / WORKERS  # stage seconds are summed over 2 parallel workers
        ratio = {}
        if "supervoxels" in stages and "knn16_s" in pr:
            ratio["supervoxels/knn16"] = stages["supervoxels"] * half / pr["knn16_s"]
        if "features" in stages and "pgeof_s" in pr:
            ratio["features/pgeof"] = stages["features"] * half / pr["pgeof_s"]
        if "mcrf" in stages and "hgb_predict_s" in pr:
            ratio["mcrf/hgb_predict"] = stages["mcrf"] * half / pr["hgb_predict_s"]
        res["peer_ratios"] = {k: round(v, 2) for k, v in ratio.items()}
    if not args.keep:
        shutil.rmtree(out, ignore_errors=True)
    return res


def _fmt_row(name: str, r: dict[str, Any]) -> str:
    tm = r["timings"]
    st = r["stage_seconds"]
    phases = " ".join(
        f"{k} {tm[k]:.1f}"
        for k in ("ingest", "graph", "merge", "planes", "write_points", "recording")
        if k in tm
    )
    stg = " ".join(f"{k} {v:.1f}" for k, v in st.items() if v)
    gu = "-" if r["graph_util"] is None else f"{100 * r['graph_util']:.0f} %"
    return (
        f"| {name} | {r['points']:,} | {r['floor_s']:.2f} | {r['wall_s']:.1f} | "
        f"**{r['ratio']:.1f}** | {r['points_per_s'] / 1e3:.1f} k | {100 * r['cpu_util']:.0f} % | "
        f"{gu} | {r['tiny_wall_s']:.1f} | {phases} | {stg} |"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", nargs="+", default=["demo", "dense", "oakland", "aerial"])
    ap.add_argument("--demo-points", type=int, default=1_000_000)
    ap.add_argument("--dense-points", type=int, default=20_000_000)
    ap.add_argument("--dense-stations", type=int, default=2)
    ap.add_argument("--peers", action="store_true")
    ap.add_argument("--workdir", type=Path)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--keep", action="store_true", help="keep the jobs' outputs")
    ap.add_argument("--data", type=Path, default=DATA, help="the shared data folder")
    ap.add_argument(
        "--baseline", type=Path, help="another checkout whose job runs beside ours, per scene"
    )
    args = ap.parse_args(argv)
    work = args.workdir or Path(tempfile.mkdtemp(prefix="e2e_"))
    work.mkdir(parents=True, exist_ok=True)
    results: dict[str, Any] = {"code": code_version(), "scenes": {}}
    for name, inputs in scenes(args, work):
        print(f"scene {name}: {len(inputs)} input(s)", flush=True)
        r = run_scene(name, inputs, work, args)
        results["scenes"][name] = r
        print("  " + json.dumps(r), flush=True)
    print()
    print(
        "| scene | points | floor (s) | job (s) | job / floor | points/s | CPU (2 cores) "
        "| graph util | 2 k-point job (s) | phases (s) | stage task seconds |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name, r in results["scenes"].items():
        print(_fmt_row(name, r))
        if "baseline" in r:
            b = {"points": r["points"], "floor_s": r["floor_s"], **r["baseline"]}
            print(_fmt_row(f"{name} (baseline)", b))
    sc = results["scenes"]
    for name, r in sc.items():
        v = "PASS" if r["ratio"] <= GOAL_FLOOR_RATIO else "FAIL"
        print(f"{v}: {name} job / floor = {r['ratio']:.1f} (goal <= {GOAL_FLOOR_RATIO:g})")
        if r["graph_util"] is not None:
            v = "PASS" if r["graph_util"] >= GOAL_UTIL else "FAIL"
            print(f"{v}: {name} graph utilisation {100 * r['graph_util']:.0f} % (goal >= 90 %)")
        if "peer_ratios" in r:
            print(f"      {name} peers: {json.dumps(r['peer_ratios'])} (<= 1: ours faster)")
    if "demo" in sc and "dense" in sc:
        d = sc["demo"]["points_per_s"] / sc["dense"]["points_per_s"]
        v = "PASS" if d <= GOAL_DENSITY else "FAIL"
        print(f"{v}: per-point cost dense / demo = {d:.2f} (goal <= {GOAL_DENSITY:g})")
    # a ~100 k point job against a ~1 M point one (the goal)
    small = [r for r in sc.values() if 50_000 <= r["points"] <= 200_000]
    big = [r for r in sc.values() if 800_000 <= r["points"] <= 1_250_000]
    if small and big:
        cs = max(r["wall_s"] / r["points"] for r in small)
        cb = min(r["wall_s"] / r["points"] for r in big)
        v = "PASS" if cs / cb <= GOAL_SMALL else "FAIL"
        print(
            f"{v}: per-point cost of the ~100 k point job / the ~1 M point job = {cs / cb:.2f} "
            f"(goal <= {GOAL_SMALL:g})"
        )
    for name, r in sc.items():
        if "speedup" in r:
            print(f"      {name}: baseline wall / ours = {r['speedup']:.2f}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1, default=float))
    if args.workdir is None:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
