"""Benchmark of the ``supervoxels`` stage through the tiled service, against a k-NN build.

    .venv/bin/python benchmarks/bench_supervoxels.py [--sizes 1e6 5e6] [--repeat 3]
        [--workdir DIR] [--workers 2] [--divisions 400] [--block 0] [--wait-idle 120]
        [--json OUT.json]

For every size N the synthetic city block ``simulate_city_block(SceneConfig(n_points=N,
seed=0))`` is simulated once, in a child process, and written with
``write_scans_las`` (one LAS file per station) into ``--workdir`` (cached there),
then ingested into ``store_<N>.zarr`` with ``JobConfig`` ``grid.divisions`` 400 and
the automatic block size (not timed; a complete store of the same inputs and grid
is reused).

One ``distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True)``
with the worker environment of ``urbanmodel run`` (``pipeline.job.worker_environ``)
serves every run. Each timed run, ``--repeat`` times per size:

1. ``client.restart()`` (fresh worker processes, so ``ru_maxrss`` is this run's own),
   then a warm-up ``run_graph`` on a tiny store (imports, first tasks);
2. ``store.clear_blocks()`` (so resume skips nothing), then the timed
   ``run_graph(store, config, client)`` with ``graph.stages = ["supervoxels"]``:
   every block reads its points and a 2 m halo, grows super-voxels seeded from its
   core points and writes the block group;
3. the baseline on the same points in the same run: ``cKDTree(xyz).query(xyz,
   k=16, workers=2)`` (tree build + query, the points in store order, read from
   the store before the timer) and the same with ``workers=1``.

Reported per size (medians over the runs): super-voxel points/s (points / the
``run_graph`` wall time), sv time / k-NN time (workers 2 and 1), the sum over the
blocks of the ``supervoxels`` stage seconds and of the block task seconds (CPU-side
per-process throughput and the parallel efficiency), blocks and their sizes, and
from the last run ``merge_tables`` + ``supervoxel_summary`` (super-voxels,
reduction ratio, primary-based class purity, uncovered points).

Memory. Each worker's ``VmHWM`` is reset (``/proc/self/clear_refs``) before the
timed run and read after it (worker peak RSS, with the blocks each worker ran
from the task stream; ``BlockResult.max_rss_kb`` is the same per block). The
workers keep freed memory in their heaps (``pipeline.job.WORKER_MALLOC``), so a
worker's RSS follows the largest block it ran. After the runs the
``--probe-blocks`` largest blocks and the median one are therefore run once
more, each alone in a fresh process with the workers' malloc settings: the
block's peak RSS over that process after its imports, per 100 k points (core +
halo).

Goals (from the issue): >= 300 k points/s on the 2 cores; memory bounded by the
block size (verdict: the largest block's peak RSS over the fresh process per 100 k
block points, at the largest scan, is at most 1.5 x that at the smallest scan).
The machine is shared: before each timed run the script waits (``--wait-idle``)
for the CPUs to be idle and records how busy they were. Exit code 0 as long as it
runs; the verdicts are on the PASS/FAIL lines.
"""

from __future__ import annotations

import argparse
import json
import logging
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

if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

GOAL_PTS_S = 300_000.0  # super-voxel points/s through the service, 2 cores
GOAL_RSS_SLACK = 1.5  # MB per block point (largest scan) <= slack x the same (smallest scan)
K = 16  # baseline k-NN
WARMUP_POINTS = 20_000
SEED = 0
MB = 1e6
IDLE_BUSY = 0.15  # share of all CPUs busy before a timed run above which it is flagged


# --------------------------------------------------------------- generation
def generate(n_points: int, seed: int, workdir: Path) -> dict[str, Any]:
    """LAS files of the synthetic block of about ``n_points`` points (cached)."""
    import numpy as np

    from pipeline.sim import SceneConfig, simulate_city_block, write_scans_las

    tag = f"{n_points / 1e6:g}M" if n_points >= 1_000_000 else f"{n_points / 1e3:g}k"
    folder = workdir / f"sv_scan_{tag}_s{seed}"
    meta_p = folder / "meta.json"
    if meta_p.is_file():
        meta = json.loads(meta_p.read_text())
        if meta.get("requested") == n_points and all(Path(p).is_file() for p in meta["files"]):
            meta["cached"] = True
            return meta
    if folder.exists():
        shutil.rmtree(folder)
    t0 = time.perf_counter()
    scan = simulate_city_block(SceneConfig(n_points=n_points, seed=seed))
    files = write_scans_las(scan, folder)
    cls, cnt = np.unique(scan.classification, return_counts=True)
    meta = {
        "requested": n_points,
        "seed": seed,
        "points": len(scan.xyz),
        "classes": {int(c): int(k) for c, k in zip(cls, cnt, strict=True)},
        "files": [str(f) for f in files],
        "las_mb": sum(f.stat().st_size for f in files) / MB,
        "generate_s": time.perf_counter() - t0,
    }
    meta_p.write_text(json.dumps(meta, indent=2))
    meta["cached"] = False
    return meta


def _run_child(args: list[str]) -> dict[str, Any]:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--_child", *args]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    if r.returncode != 0:
        raise RuntimeError(f"child {args} failed ({r.returncode}):\n{r.stderr[-4000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


# ------------------------------------------------------------------ running
def _config(args: argparse.Namespace) -> Any:
    from pipeline.config import JobConfig

    return JobConfig().replace(
        **{
            "grid.divisions": args.divisions,
            "grid.block": args.block,
            "graph.stages": ["supervoxels"],
            "graph.progress": False,
        }
    )


def _ingest(files: list[str], store_path: Path, cfg: Any) -> tuple[Any, dict[str, Any]]:
    from pipeline.engine.ingest import ingest

    res = ingest(files, store_path, cfg)
    return res.store, {"seconds": res.seconds, "reused": bool(res.reused), "points": res.points}


def _graph_run(store: Any, cfg: Any, client: Any) -> tuple[float, Any]:
    from pipeline.engine.graph import run_graph

    store.clear_blocks()
    t0 = time.perf_counter()
    res = run_graph(store, cfg, client)
    wall = time.perf_counter() - t0
    if res.failed:
        first = min(res.failed)
        raise RuntimeError(
            f"{len(res.failed)} block(s) failed; block {first}: {res.failed[first]}"
        )
    if res.skipped_blocks:
        raise RuntimeError(f"resume skipped {len(res.skipped_blocks)} blocks; clear_blocks failed")
    return wall, res


def _cpu_busy(seconds: float = 1.0) -> float:
    """Share of all CPUs busy over ``seconds`` (from /proc/stat); NaN where unavailable."""

    def sample() -> tuple[int, int]:
        with open("/proc/stat") as fh:
            v = [int(x) for x in fh.readline().split()[1:]]
        idle = v[3] + (v[4] if len(v) > 4 else 0)
        return sum(v), idle

    try:
        t0, i0 = sample()
        time.sleep(seconds)
        t1, i1 = sample()
    except (OSError, ValueError):
        return float("nan")
    return 1.0 - (i1 - i0) / max(t1 - t0, 1)


def _restart(client: Any) -> None:
    """Fresh worker processes (their heaps hold the last run's memory otherwise).

    A restart sometimes times out on this VM right after the large k-NN
    baseline; the run then goes on with the same workers (their ``VmHWM`` is
    reset before each measurement anyway) and says so.
    """
    try:
        client.restart(timeout="300s")
    except Exception as exc:  # TimeoutError from the scheduler
        print(f"  (worker restart failed: {type(exc).__name__}; same workers)", flush=True)
        client.wait_for_workers(1, timeout=300)


def _wait_idle(limit_s: float, threshold: float = IDLE_BUSY) -> float:
    """Wait (up to ``limit_s``) until other work leaves the CPUs idle; the last busy share."""
    t0 = time.perf_counter()
    busy = _cpu_busy()
    while busy > threshold and time.perf_counter() - t0 < limit_s:
        busy = _cpu_busy(2.0)
    if busy > threshold:
        print(
            f"  warning: the CPUs are {100 * busy:.0f} % busy with other work; "
            "the timings below are slowed by it",
            flush=True,
        )
    return busy


def _knn(xyz: Any, workers: int) -> float:
    from scipy.spatial import cKDTree

    t0 = time.perf_counter()
    tree = cKDTree(xyz)
    d, i = tree.query(xyz, k=K, workers=workers)
    seconds = time.perf_counter() - t0
    del d, i, tree
    return seconds


def _status_mb(key: str) -> float:
    """``VmRSS`` / ``VmHWM`` of this process from /proc/self/status, MB (NaN if absent)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith(key + ":"):
                    return int(line.split()[1]) * 1024 / MB
    except OSError:
        pass
    return float("nan")


def _hwm_reset() -> float:
    """On a worker: reset its peak RSS (VmHWM) to the current RSS; returns that RSS, MB.

    ``ru_maxrss`` (what ``BlockResult.max_rss_kb`` holds) cannot be reset, and on
    Linux a spawned worker inherits its parent's value: the nanny runs in this
    (client) process, so after a restart every worker reports at least this
    process's peak. ``VmHWM`` is the process's own and can be reset.
    """
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
    except OSError:
        return float("nan")
    return _status_mb("VmRSS")


def _hwm() -> float:
    return _status_mb("VmHWM")


def _block_of(key: Any) -> int | None:
    k = str(key)
    return int(k.rsplit("-", 1)[1]) if k.startswith("block-") else None


def _blocks(res: Any, worker_of: dict[int, str], start: dict, peak: dict) -> dict[str, Any]:
    done = res.done
    pts = [b.points for b in done]
    tot = {b.block: b.points + b.halo_points for b in done}
    workers = []
    for addr in sorted(peak):
        mine = [b for b, w in worker_of.items() if w == addr]
        workers.append(
            {
                "worker": addr,
                "blocks": len(mine),
                "points": sum(tot.get(b, 0) for b in mine),
                "largest_block_points": max((tot.get(b, 0) for b in mine), default=0),
                "start_rss_mb": start.get(addr, float("nan")),
                "peak_rss_mb": peak[addr],
            }
        )
    return {
        "blocks": len(done),
        "core_points_median": statistics.median(pts),
        "core_points_max": max(pts),
        "block_points_max": max(tot.values()),  # core + halo
        "halo_share": sum(b.halo_points for b in done) / max(sum(pts), 1),
        "sv_stage_s_sum": sum(b.stage_seconds.get("supervoxels", 0.0) for b in done),
        "block_s_sum": sum(b.seconds for b in done),
        "rss_max_mb": max(w["peak_rss_mb"] for w in workers),  # VmHWM of the workers
        "rss_start_mb": max(w["start_rss_mb"] for w in workers),
        "ru_maxrss_max_mb": max(b.max_rss_kb for b in done) * 1024 / MB,  # inherited, see above
        "workers": workers,
        "per_block": [
            {
                "block": b.block,
                "points": b.points,
                "halo_points": b.halo_points,
                "seconds": b.seconds,
                "sv_s": b.stage_seconds.get("supervoxels", 0.0),
                "worker": worker_of.get(b.block),
                "ru_maxrss_mb": b.max_rss_kb * 1024 / MB,
            }
            for b in done
        ],
    }


def _probe_child(store_path: str, block: int, cfg_json: str) -> dict[str, Any]:
    """One block alone in this fresh process: its peak RSS over the process after imports."""
    from pipeline.config import JobConfig
    from pipeline.engine.graph import chain_fingerprint, run_block, stage_params
    from pipeline.engine.stages import check_chain
    from pipeline.engine.store import TileStore

    cfg = JobConfig.from_dict(json.loads(cfg_json))
    store = TileStore.open(store_path, mode="r+")
    stages, _ = check_chain(cfg.graph.stages, store.fields)
    chain = chain_fingerprint(store, cfg, stages)
    base = _hwm_reset()
    r = run_block(
        block, store_path, tuple(s.name for s in stages), cfg.grid.halo, cfg.seed, chain,
        stage_params(cfg, store.fields),
    )  # fmt: skip
    peak = _hwm()
    return {
        "points": r.points,
        "halo_points": r.halo_points,
        "start_rss_mb": base,
        "peak_rss_mb": peak,
        "seconds": r.seconds,
    }


def _probe(store: Any, cfg: Any, res: Any, n_big: int) -> list[dict[str, Any]]:
    """Peak RSS of single blocks, each alone in a fresh process with the workers' malloc
    settings (``pipeline.job.WORKER_MALLOC``); a long-lived worker keeps the heap of its
    largest block, so it cannot tell one block's memory from another's.

    The ``n_big`` largest blocks (core + halo points) and the median one.
    """
    from pipeline.job import WORKER_MALLOC

    done = sorted(res.done, key=lambda b: b.points + b.halo_points)
    pick = {b.block for b in done[-n_big:]} | {done[len(done) // 2].block}
    env = {**os.environ, **{k: str(v) for k, v in WORKER_MALLOC.items()}}
    out = []
    for b in sorted(
        pick, key=lambda x: -next(r.points + r.halo_points for r in done if r.block == x)
    ):
        cmd = [
            sys.executable, str(Path(__file__).resolve()), "--_child", "probe",
            str(store.path), str(b), json.dumps(cfg.to_dict()),
        ]  # fmt: skip
        p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=env)
        if p.returncode != 0:
            raise RuntimeError(f"probe of block {b} failed:\n{p.stderr[-4000:]}")
        r = json.loads(p.stdout.strip().splitlines()[-1])
        pts = r["points"] + r["halo_points"]
        r.update(
            block=b,
            block_points=pts,
            delta_mb=r["peak_rss_mb"] - r["start_rss_mb"],
            mb_per_100k=(r["peak_rss_mb"] - r["start_rss_mb"]) / max(pts, 1) * 1e5,
        )
        out.append(r)
    return out


def _summary(store: Any) -> dict[str, Any]:
    from pipeline.engine.graph import plan_blocks
    from pipeline.engine.stages import check_chain
    from pipeline.outputs import merge_tables, supervoxel_summary

    stages, _ = check_chain(["supervoxels"], store.fields)
    blocks = plan_blocks(store)
    t0 = time.perf_counter()
    rows = merge_tables(store, stages, blocks)
    out = supervoxel_summary(store)
    out["merge_rows"] = rows
    out["merge_s"] = time.perf_counter() - t0
    return out


def bench_size(
    n: int, args: argparse.Namespace, client: Any, warm: Any, cfg: Any
) -> dict[str, Any]:
    from distributed import get_task_stream

    from pipeline.engine.graph import run_graph

    meta = _run_child(["generate", str(n), str(SEED), str(args.workdir)])
    print(
        f"scan {n / 1e6:g} M: {meta['points']:,} points in {len(meta['files'])} LAS files "
        + ("(cached)" if meta["cached"] else f"(generated in {meta['generate_s']:.0f} s)"),
        flush=True,
    )
    store, ing = _ingest(meta["files"], args.workdir / f"store_sv_{n}.zarr", cfg)
    print(
        f"  ingest {ing['seconds']:.1f} s{' (reused)' if ing['reused'] else ''}, "
        f"grid {store.grid.nx}x{store.grid.ny} divisions of {store.grid.dx:.2f} m, blocks of "
        f"{store.grid.bx}x{store.grid.by} divisions, {store.grid.n_blocks} blocks",
        flush=True,
    )
    xyz = store.read_range("xyz", 0, store.n_points)
    runs = []
    for i in range(args.repeat):
        _restart(client)
        warm.clear_blocks()
        run_graph(warm, cfg, client)
        busy = _wait_idle(args.wait_idle)
        start = client.run(_hwm_reset)
        with get_task_stream(client) as ts:
            wall, res = _graph_run(store, cfg, client)
        peak = client.run(_hwm)
        worker_of = {}
        for t in ts.data:
            blk = _block_of(t.get("key"))
            if blk is not None:
                worker_of[blk] = t.get("worker")
        k2 = _knn(xyz, 2)
        k1 = _knn(xyz, 1)
        b = _blocks(res, worker_of, start, peak)
        runs.append(
            {
                "wall_s": wall,
                "knn_w2_s": k2,
                "knn_w1_s": k1,
                "cpu_busy_before": busy,
                "loadavg_after": os.getloadavg(),
                **b,
            }
        )
        print(
            f"  run {i + 1}/{args.repeat}: supervoxels {wall:.2f} s "
            f"({store.n_points / wall / 1e3:.0f} k pts/s, {b['blocks']} blocks, stage sum "
            f"{b['sv_stage_s_sum']:.1f} s, worker peak RSS {b['rss_max_mb']:.0f} MB), "
            f"k-NN w2 {k2:.2f} s, w1 {k1:.2f} s; CPUs {100 * busy:.0f} % busy before",
            flush=True,
        )
    summ = _summary(store)
    probes = _probe(store, cfg, res, args.probe_blocks)
    for pr in probes:
        print(
            f"  probe block {pr['block']}: {pr['block_points']:,} points (core + halo), peak RSS "
            f"{pr['peak_rss_mb']:.0f} MB, {pr['delta_mb']:.0f} MB over the fresh process "
            f"({pr['mb_per_100k']:.0f} MB per 100 k points), {pr['seconds']:.2f} s",
            flush=True,
        )
    npts = store.n_points
    med = {k: statistics.median(r[k] for r in runs) for k in ("wall_s", "knn_w2_s", "knn_w1_s")}
    for k in ("sv_stage_s_sum", "block_s_sum"):
        med[k] = statistics.median(r[k] for r in runs)
    row = {
        "points": npts,
        "scan": meta,
        "ingest": ing,
        "grid": store.grid.to_dict(),
        "runs": runs,
        "median": med,
        "sv_pts_s": npts / med["wall_s"],
        "ratio_knn_w2": med["wall_s"] / med["knn_w2_s"],
        "ratio_knn_w1": med["wall_s"] / med["knn_w1_s"],
        "stage_pts_s": npts / med["sv_stage_s_sum"],  # per process, stage only
        "efficiency": med["block_s_sum"] / (args.workers * med["wall_s"]),
        "blocks": runs[-1]["blocks"],
        "core_points_median": runs[-1]["core_points_median"],
        "block_points_max": max(r["block_points_max"] for r in runs),
        "halo_share": runs[-1]["halo_share"],
        "rss_max_mb": max(r["rss_max_mb"] for r in runs),
        "rss_start_mb": max(r["rss_start_mb"] for r in runs),
        "ru_maxrss_max_mb": max(r["ru_maxrss_max_mb"] for r in runs),
        "probes": probes,
        "probe_mb_per_100k_max": max(p["mb_per_100k"] for p in probes),
        "probe_largest": max(probes, key=lambda p: p["block_points"]),
        "summary": {k: v for k, v in summ.items()},
    }
    row["pass_speed"] = row["sv_pts_s"] >= GOAL_PTS_S
    del xyz
    return row


# ------------------------------------------------------------------- report
def _code_version() -> dict[str, Any]:
    return code_version(
        [
            "workers/supervoxels.py",
            "workers/scale.py",
            "pipeline/engine/stages.py",
            "pipeline/engine/graph.py",
        ]
    )


def _table(rows: list[dict[str, Any]], workers: int) -> str:
    head = (
        "| points | blocks (median core pts, max core+halo) | sv wall s | sv k pts/s | k-NN w2 s "
        "| k-NN w1 s | sv / k-NN w2 | sv / k-NN w1 | stage sum s (k pts/s per process) "
        f"| efficiency ({workers} workers) | worker peak RSS MB (idle) "
        "| largest block alone: peak MB (MB / 100 k pts) | super-voxels | "
        "reduction | purity | goal ≥ 300 k pts/s |"
    )
    lines = [head, "|" + "---|" * 16]
    for r in rows:
        s = r["summary"]
        m = r["median"]
        lines.append(
            f"| {r['points'] / 1e6:.2f} M | {r['blocks']} ({r['core_points_median'] / 1e3:.0f} k, "
            f"{r['block_points_max'] / 1e3:.0f} k) | {m['wall_s']:.2f} | {r['sv_pts_s'] / 1e3:.0f} "
            f"| {m['knn_w2_s']:.2f} | {m['knn_w1_s']:.2f} | {r['ratio_knn_w2']:.2f}x "
            f"| {r['ratio_knn_w1']:.2f}x | {m['sv_stage_s_sum']:.1f} ({r['stage_pts_s'] / 1e3:.0f}) "
            f"| {r['efficiency']:.2f} | {r['rss_max_mb']:.0f} ({r['rss_start_mb']:.0f}) "
            f"| {r['probe_largest']['peak_rss_mb']:.0f} ({r['probe_largest']['mb_per_100k']:.0f}) "
            f"| {s.get('supervoxels', 0):,} | {s.get('reduction', float('nan')):.4f} "
            f"| {s.get('purity', float('nan')):.4f} | {'PASS' if r['pass_speed'] else 'FAIL'} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", nargs="+", type=float, default=[1e6, 5e6], help="points")
    ap.add_argument("--repeat", type=int, default=3, help="timed runs per size (median)")
    ap.add_argument("--workdir", type=Path, help="scan cache and stores (default: a tmp dir)")
    ap.add_argument("--workers", type=int, default=2, help="LocalCluster worker processes")
    ap.add_argument("--divisions", type=int, default=400, help="grid divisions (N x N)")
    ap.add_argument("--block", type=int, default=0, help="block side in divisions (0 = auto)")
    ap.add_argument(
        "--wait-idle",
        type=float,
        default=120.0,
        help="before each timed run wait up to this many seconds for the CPUs to be idle "
        f"(< {100 * IDLE_BUSY:.0f} %% busy); the machine is shared (default 120)",
    )
    ap.add_argument(
        "--probe-blocks",
        type=int,
        default=3,
        help="largest blocks run once more alone for their peak RSS (plus the median one)",
    )
    ap.add_argument("--json", type=Path, help="write the results here as JSON")
    ap.add_argument("--_child", nargs="+", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    if args._child:
        kind, *rest = args._child
        if kind == "generate":
            print(json.dumps(generate(int(rest[0]), int(rest[1]), Path(rest[2]))))
        elif kind == "probe":
            print(json.dumps(_probe_child(rest[0], int(rest[1]), rest[2])))
        else:
            raise SystemExit(f"unknown child {kind}")
        return 0

    own_tmp = args.workdir is None
    args.workdir = Path(tempfile.mkdtemp(prefix="bench_sv_")) if own_tmp else args.workdir
    args.workdir.mkdir(parents=True, exist_ok=True)
    results: dict[str, Any] = {
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "machine": {
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "platform": platform.platform(),
        },
        "code": _code_version(),
        "args": {k: str(v) for k, v in vars(args).items() if k != "_child"},
        "goals": {"sv_points_per_s_min": GOAL_PTS_S, "rss_slack": GOAL_RSS_SLACK},
        "rows": [],
    }
    cluster = client = None
    try:
        import dask
        import distributed
        import numpy as np
        import scipy
        import zarr
        from distributed import Client, LocalCluster

        from workers.supervoxels import SupervoxelParams

        results["versions"] = {
            "numpy": np.__version__,
            "scipy": scipy.__version__,
            "dask": dask.__version__,
            "distributed": distributed.__version__,
            "zarr": zarr.__version__,
        }
        cfg = _config(args)
        results["supervoxel_params"] = SupervoxelParams().to_dict()
        results["halo_m"] = cfg.grid.halo
        print(
            f"bench_supervoxels: commit {results['code']['commit']}"
            f"{' (dirty)' if results['code']['dirty_files'] else ''}, {os.cpu_count()} cpus, "
            f"{args.workers} workers, workdir {args.workdir}",
            flush=True,
        )
        logging.getLogger("distributed").setLevel(logging.ERROR)
        import dask

        from pipeline.job import worker_environ

        with dask.config.set(worker_environ()):  # the workers `urbanmodel run` starts
            cluster = LocalCluster(
                n_workers=args.workers,
                threads_per_worker=1,
                processes=True,
                dashboard_address=":0",
                silence_logs=logging.ERROR,
            )
        client = Client(cluster)
        wmeta = _run_child(["generate", str(WARMUP_POINTS), str(SEED), str(args.workdir)])
        warm, _ = _ingest(wmeta["files"], args.workdir / "store_sv_warmup.zarr", cfg)
        for size in args.sizes:
            results["rows"].append(bench_size(int(size), args, client, warm, cfg))
        rows = results["rows"]
        print()
        print(_table(rows, args.workers))
        print()
        for r in rows:
            print(
                f"goal speed [{r['points'] / 1e6:.2f} M]: {r['sv_pts_s'] / 1e3:.0f} k points/s "
                f"(goal >= {GOAL_PTS_S / 1e3:.0f} k) -> {'PASS' if r['pass_speed'] else 'FAIL'}; "
                f"{r['ratio_knn_w2']:.2f}x the k={K} cKDTree build+query with workers=2 "
                f"({r['ratio_knn_w1']:.2f}x workers=1)"
            )
        for r in rows:
            pl = r["probe_largest"]
            print(
                f"memory [{r['points'] / 1e6:.2f} M]: worker peak RSS {r['rss_max_mb']:.0f} MB "
                f"(idle {r['rss_start_mb']:.0f} MB); the largest block alone "
                f"({pl['block_points']:,} points with halo) peaks at {pl['peak_rss_mb']:.0f} MB, "
                f"{pl['delta_mb']:.0f} MB over the fresh process ({pl['mb_per_100k']:.0f} MB per "
                f"100 k points; the library's ru_maxrss says {r['ru_maxrss_max_mb']:.0f} MB)"
            )
        if len(rows) > 1:
            lo, hi = rows[0], rows[-1]
            a, b = lo["probe_largest"], hi["probe_largest"]
            ratio = b["mb_per_100k"] / a["mb_per_100k"]
            ok = ratio <= GOAL_RSS_SLACK
            results["pass_memory"] = ok
            print(
                f"goal memory: per block point, the largest block's peak RSS over the fresh process "
                f"is {a['mb_per_100k']:.0f} MB / 100 k at {lo['points'] / 1e6:.2f} M and "
                f"{b['mb_per_100k']:.0f} MB / 100 k at {hi['points'] / 1e6:.2f} M ({ratio:.2f}x "
                f"for {hi['points'] / lo['points']:.1f}x the scan; goal <= {GOAL_RSS_SLACK:g}x: "
                f"memory follows the block, not the scan) -> {'PASS' if ok else 'FAIL'}"
            )
        for r in rows:
            s = r["summary"]
            print(
                f"summary [{r['points'] / 1e6:.2f} M]: {s.get('supervoxels', 0):,} super-voxels, "
                f"reduction {s.get('reduction', float('nan')):.4f}, purity (primary) "
                f"{s.get('purity', float('nan')):.4f}, uncovered points "
                f"{s.get('uncovered_points', 'n/a')}, radius mean / median "
                f"{s.get('radius_mean_m', 0):.3f} / {s.get('radius_median_m', 0):.3f} m"
            )
        ok = all(r["pass_speed"] for r in rows) and results.get("pass_memory", True)
        results["all_pass"] = ok
        print(f"\noverall: {'PASS' if ok else 'FAIL'} (commit {results['code']['commit']})")
    finally:
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
        if args.json:
            args.json.write_text(json.dumps(results, indent=2, default=str))
        if own_tmp:
            shutil.rmtree(args.workdir, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
