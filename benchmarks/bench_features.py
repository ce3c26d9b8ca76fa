"""Benchmark of per-point k-NN (k = 16), normals and eigen-features against its peers.

    .venv/bin/python benchmarks/bench_features.py [--points 1e6] [--repeat 3]
        [--orders division shuffled morton] [--isolate] [--json OUT.json] [--profile]

A synthetic TLS city block of about ``--points`` points
(``simulate_city_block(SceneConfig(n_points=N)).xyz``, float64) is put in
several point orders, and within each order every method gets the very same
array (spatial order changes these timings 2-5x):

* ``division``: stably sorted by the block-major division ordinal, as the store
  keeps the points (``make_grid(bounds, divisions=400, block=155)``,
  ``grid.division_ordinal(x, y)``); the scan order is kept inside a division;
* ``shuffled``: a fixed random permutation (seed 0);
* ``morton``: sorted by a 63-bit z-order code of the coordinates (reference);
* ``scan``: the simulator's own order (optional).

Methods, each one call from float64 (n, 3) coordinates:

* ``ours-pgeof``: ``workers.features.point_features(xyz, params=PointFeatureParams(
  k=16, backend="pgeof"))``: pgeof's k-NN, then our compiled float64 kernel
  (``workers.covariance.csr_eigen``) for eigenvalues and normals, normals
  oriented n_z >= 0, region size and normalised saliency (eq 3-2);
* ``ours-numpy``: the same with ``backend="numpy"`` (scipy k-NN, float64 PCA);
* ``pgeof-raw``: centring to float32, ``pgeof.knn_search`` and
  ``pgeof.compute_features`` on its CSR, nothing else;
* ``open3d``: ``PointCloud(Vector3dVector(xyz)).estimate_normals(
  KDTreeSearchParamKNN(16))`` and the normals as a numpy array (normals only:
  no eigenvalues, no orientation);
* k-NN alone (tree build + query of every point): ``pgeof-knn`` (centring,
  float32), ``scipy-w1`` / ``scipy-w2`` (``cKDTree.query(workers=1 / 2)``),
  ``pykdtree`` (float64, its OpenMP threads).

Each method runs once to warm up, then ``--repeat`` times; the methods take
turns (round robin) so that slow phases of this noisy VM hit them alike. The
table shows medians, points per second, CPU time / wall time (how many cores a
method really used) and the ratio to the fastest peer (``pgeof-raw`` or
``open3d``) of the same order and run. The goal (from the issue) is
``ours-pgeof`` no slower than that fastest peer: ratio <= 1 (+ ``--tolerance``).
``--isolate`` runs every method of every order in a fresh interpreter instead
(loading the points from a temporary ``.npy``), so no thread pool or heap of
one library is left over for the next.

A sanity block (on the first order only: the results are per point, so the order
does not change them) compares the normals (median and 1st percentile of
``|dot|``) and eigenvalues of ``ours-pgeof`` with ``pgeof-raw``, ``open3d`` and
``ours-numpy``. ``--profile`` adds a cProfile of one ``ours-pgeof`` call (division
order) and a split of its time into k-NN, eigen-features and orientation.

The exit code is 0 as long as it runs; the verdict is in the table.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
from _common import git  # noqa: E402 (benchmarks/ is the script's folder)

if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

K = 16
PEERS = ("pgeof-raw", "open3d")
OURS = "ours-pgeof"
ALL_METHODS = (
    "ours-pgeof",
    "ours-numpy",
    "pgeof-raw",
    "open3d",
    "pgeof-knn",
    "scipy-w1",
    "scipy-w2",
    "pykdtree",
)
ALL_ORDERS = ("division", "shuffled", "morton", "scan")
WHAT = {
    "ours-pgeof": "k-NN + eigen + normals + saliency + orient",
    "ours-numpy": "k-NN + eigen + normals + saliency + orient",
    "pgeof-raw": "k-NN + pgeof features",
    "open3d": "k-NN + normals",
    "pgeof-knn": "k-NN only",
    "scipy-w1": "k-NN only",
    "scipy-w2": "k-NN only",
    "pykdtree": "k-NN only",
}


# ------------------------------------------------------------------ scene
def make_cloud(n_points: int) -> np.ndarray:
    from pipeline.sim import SceneConfig, simulate_city_block

    scan = simulate_city_block(SceneConfig(n_points=n_points))
    return np.ascontiguousarray(scan.xyz, dtype=np.float64)


def _part1by2(v: np.ndarray) -> np.ndarray:
    """Spread the low 21 bits of ``v`` to every third bit (uint64)."""
    v = v & np.uint64(0x1FFFFF)
    v = (v | (v << np.uint64(32))) & np.uint64(0x1F00000000FFFF)
    v = (v | (v << np.uint64(16))) & np.uint64(0x1F0000FF0000FF)
    v = (v | (v << np.uint64(8))) & np.uint64(0x100F00F00F00F00F)
    v = (v | (v << np.uint64(4))) & np.uint64(0x10C30C30C30C30C3)
    v = (v | (v << np.uint64(2))) & np.uint64(0x1249249249249249)
    return v


def morton_order(xyz: np.ndarray) -> np.ndarray:
    lo = xyz.min(axis=0)
    ext = max(float((xyz.max(axis=0) - lo).max()), 1e-9)
    q = ((xyz - lo) * ((2**21 - 1) / ext)).astype(np.uint64)
    code = _part1by2(q[:, 0]) | (_part1by2(q[:, 1]) << np.uint64(1))
    code |= _part1by2(q[:, 2]) << np.uint64(2)
    return np.argsort(code, kind="stable")


def division_order(xyz: np.ndarray, divisions: int, block: int) -> np.ndarray:
    from pipeline.engine.tiling import make_grid

    x, y = xyz[:, 0], xyz[:, 1]
    grid = make_grid(
        (float(x.min()), float(y.min()), float(x.max()), float(y.max())),
        divisions=divisions,
        block=block,
    )
    return np.argsort(grid.division_ordinal(x, y), kind="stable")


def make_orders(xyz: np.ndarray, names: list[str], divisions: int, block: int) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name in names:
        t = time.perf_counter()
        if name == "division":
            perm = division_order(xyz, divisions, block)
        elif name == "shuffled":
            perm = np.random.default_rng(0).permutation(xyz.shape[0])
        elif name == "morton":
            perm = morton_order(xyz)
        elif name == "scan":
            perm = np.arange(xyz.shape[0])
        else:
            raise ValueError(name)
        out[name] = (np.ascontiguousarray(xyz[perm]), time.perf_counter() - t)
    return out


# ---------------------------------------------------------------- methods
def method(name: str) -> Callable[[np.ndarray], Any]:
    """A function of the (n, 3) float64 points that runs method ``name``."""
    if name in ("ours-pgeof", "ours-numpy"):
        from workers.features import PointFeatureParams, point_features

        params = PointFeatureParams(k=K, k_max=0, backend=name.split("-")[1])
        return lambda p: point_features(p, params=params)
    if name == "pgeof-raw":
        import pgeof

        def run(p: np.ndarray) -> np.ndarray:
            c = (p - p.mean(axis=0)).astype(np.float32)
            idx, _ = pgeof.knn_search(c, c, K)
            ptr = np.arange(0, (c.shape[0] + 1) * K, K, dtype=np.uint32)
            return pgeof.compute_features(c, idx.reshape(-1), ptr, k_min=1)

        return run
    if name == "pgeof-knn":
        import pgeof

        def run(p: np.ndarray) -> Any:
            c = (p - p.mean(axis=0)).astype(np.float32)
            return pgeof.knn_search(c, c, K)

        return run
    if name == "open3d":
        import open3d as o3d

        def run(p: np.ndarray) -> np.ndarray:
            pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
            pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(K))
            return np.asarray(pc.normals)

        return run
    if name in ("scipy-w1", "scipy-w2"):
        from scipy.spatial import cKDTree

        w = int(name[-1])
        return lambda p: cKDTree(p).query(p, k=K, workers=w)
    if name == "pykdtree":
        from pykdtree.kdtree import KDTree

        return lambda p: KDTree(p).query(p, k=K)
    raise ValueError(name)


def available(name: str) -> str | None:
    """None if method ``name`` can run here, else why not."""
    mod = {"open3d": "open3d", "pykdtree": "pykdtree.kdtree"}.get(name)
    if name.startswith("pgeof") or name == "ours-pgeof":
        mod = "pgeof"
    if mod is None:
        return None
    try:
        __import__(mod)
    except Exception as e:  # ImportError, or a missing shared library (OSError)
        return f"{type(e).__name__}: {e}"
    return None


def timed(fn: Callable[[np.ndarray], Any], pts: np.ndarray) -> dict[str, float]:
    gc.collect()
    ru0 = resource.getrusage(resource.RUSAGE_SELF)
    c0, t0 = time.process_time(), time.perf_counter()
    out = fn(pts)
    t1, c1 = time.perf_counter(), time.process_time()
    ru1 = resource.getrusage(resource.RUSAGE_SELF)
    del out
    return {
        "seconds": t1 - t0,
        "cpu_seconds": c1 - c0,
        "minor_faults": ru1.ru_minflt - ru0.ru_minflt,
    }


def measure_in_process(pts: np.ndarray, names: list[str], repeat: int) -> dict[str, list[dict]]:
    fns = {m: method(m) for m in names}
    for m in names:  # warm-up: imports, thread pools, first use of every code path
        timed(fns[m], pts)
    runs: dict[str, list[dict]] = {m: [] for m in names}
    for _ in range(repeat):
        for m in names:
            runs[m].append(timed(fns[m], pts))
    return runs


def _child(npy: str, name: str, repeat: int) -> None:
    pts = np.load(npy)
    fn = method(name)
    timed(fn, pts)
    print(json.dumps([timed(fn, pts) for _ in range(repeat)]))


def measure_isolated(
    pts: np.ndarray, names: list[str], repeat: int, tmp: Path
) -> dict[str, list[dict]]:
    npy = tmp / "points.npy"
    np.save(npy, pts)
    runs: dict[str, list[dict]] = {}
    for m in names:
        r = subprocess.run(
            [sys.executable, __file__, "--child", str(npy), m, str(repeat)],
            capture_output=True,
            text=True,
            check=True,
        )
        runs[m] = json.loads(r.stdout.strip().splitlines()[-1])
    npy.unlink()
    return runs


# ----------------------------------------------------------------- sanity
def _absdot_stats(a: np.ndarray, b: np.ndarray) -> dict[str, float]:
    a = a / np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-300)
    b = b / np.maximum(np.linalg.norm(b, axis=1, keepdims=True), 1e-300)
    d = np.abs(np.einsum("ij,ij->i", a, b))
    return {
        "median": float(np.median(d)),
        "p01": float(np.quantile(d, 0.01)),
        "frac_ge_0.99": float(np.mean(d >= 0.99)),
    }


def sanity(pts: np.ndarray, names: list[str]) -> dict[str, Any]:
    """Agreement of ``ours-pgeof`` with the other feature methods (untimed runs)."""
    ours = method(OURS)(pts)
    res: dict[str, Any] = {
        "ours_nz_ge_0": float(np.mean(ours.normals[:, 2] >= 0)),
        "ours_saliency_finite": bool(np.isfinite(ours.saliency).all()),
    }
    if "pgeof-raw" in names:
        f = method("pgeof-raw")(pts)
        res["normals_vs_pgeof_raw"] = _absdot_stats(ours.normals, f[:, 4:7].astype(np.float64))
    if "open3d" in names:
        res["normals_vs_open3d"] = _absdot_stats(ours.normals, method("open3d")(pts))
    if "ours-numpy" in names:
        ref = method("ours-numpy")(pts)
        res["normals_vs_numpy"] = _absdot_stats(ours.normals, ref.normals)
        l1 = np.maximum(ref.eigenvalues[:, :1], 1e-300)
        rel = np.abs(ours.eigenvalues - ref.eigenvalues) / l1
        res["eigen_err_over_l1_vs_numpy"] = {
            "median": [float(v) for v in np.median(rel, axis=0)],
            "p99": [float(v) for v in np.quantile(rel, 0.99, axis=0)],
        }
        res["radius_max_abs_diff_vs_numpy_m"] = float(np.max(np.abs(ours.radius - ref.radius)))
        res["saliency_median_abs_diff_vs_numpy"] = [
            float(v) for v in np.median(np.abs(ours.saliency - ref.saliency), axis=0)
        ]
    return res


# ---------------------------------------------------------------- profile
def profile_ours(pts: np.ndarray, top: int = 25, repeat: int = 3) -> dict[str, Any]:
    """Split one ``ours-pgeof`` call into its stages, next to pgeof's own two calls.

        Medians of ``repeat`` interleaved runs of each stage, then a cProfile of one
        whole call (pgeof's nanobind functions do not show in cProfile: their time is
        in the caller's own time). ``ours: csr_eigen (numba, float64)`` against ``raw:
    pgeof.compute_features`` is the gain of the compiled kernel that replaced
    pgeof's float32 PCA (the only numba code of this step).
    """
    import cProfile
    import io
    import pstats

    import pgeof

    from workers.covariance import csr_eigen
    from workers.features import PointFeatureParams, eigen_features, point_features
    from workers.neighbours import knn
    from workers.normals import orient_up

    params = PointFeatureParams(k=K, k_max=0, backend="pgeof")
    point_features(pts, params=params)  # warm
    times: dict[str, list[float]] = {}

    def clock(name: str, fn: Callable[[], Any]) -> Any:
        t0 = time.perf_counter()
        out = fn()
        times.setdefault(name, []).append(time.perf_counter() - t0)
        return out

    ptr = np.arange(0, (pts.shape[0] + 1) * K, K, dtype=np.uint32)
    for _ in range(repeat):
        nb = clock("ours: workers.neighbours.knn", lambda: knn(pts, k=K, backend="pgeof"))
        ef = clock(
            "ours: eigen_features (csr_eigen + saliency)",
            lambda nb=nb: eigen_features(pts, neighbourhoods=nb, backend="pgeof"),
        )
        clock(
            "ours: csr_eigen (numba, float64)",
            lambda nb=nb: csr_eigen(pts, neighbourhoods=nb, orient_up=True, saliency_floor=1e-12),
        )
        clock("ours: orient_up", lambda ef=ef: orient_up(ef.normals))
        del nb, ef
        c = clock("raw: centre + float32", lambda: (pts - pts.mean(axis=0)).astype(np.float32))
        idx, _ = clock("raw: pgeof.knn_search", lambda c=c: pgeof.knn_search(c, c, K))
        clock(
            "raw: pgeof.compute_features",
            lambda c=c, idx=idx: pgeof.compute_features(c, idx.reshape(-1), ptr, k_min=1),
        )
        del c, idx
    split = {k: statistics.median(v) for k, v in times.items()}
    prof = cProfile.Profile()
    prof.enable()
    point_features(pts, params=params)
    prof.disable()
    buf = io.StringIO()
    pstats.Stats(prof, stream=buf).sort_stats("tottime").print_stats(top)
    return {"split_s": split, "split_runs_s": times, "cprofile_tottime": buf.getvalue()}


# ----------------------------------------------------------------- report
def _versions() -> dict[str, Any]:
    from importlib import metadata

    def ver(d: str) -> str | None:
        try:
            return metadata.version(d)
        except metadata.PackageNotFoundError:
            return None

    return {
        "commit": git("log", "-1", "--format=%h"),
        "dirty_files": [ln[3:] for ln in git("status", "--porcelain").splitlines()],
        "python": platform.python_version(),
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
        "affinity": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS"),
        "packages": {
            d: ver(d) for d in ("numpy", "scipy", "pgeof", "open3d-cpu", "open3d", "pykdtree")
        },
    }


def summarise(order: str, n: int, runs: dict[str, list[dict]]) -> list[dict[str, Any]]:
    med = {m: statistics.median(r["seconds"] for r in rs) for m, rs in runs.items()}
    peers = {m: med[m] for m in PEERS if m in med}
    fastest = min(peers, key=peers.__getitem__) if peers else None
    rows = []
    for m, rs in runs.items():
        s = med[m]
        cpu = statistics.median(r["cpu_seconds"] for r in rs)
        row = {
            "order": order,
            "method": m,
            "what": WHAT[m],
            "seconds": s,
            "min_seconds": min(r["seconds"] for r in rs),
            "mpts_per_s": n / s / 1e6,
            "cpu_over_wall": cpu / s if s > 0 else None,
            "minor_faults": int(statistics.median(r["minor_faults"] for r in rs)),
            "runs_s": [r["seconds"] for r in rs],
            "fastest_peer": fastest,
            "ratio_to_fastest_peer": s / peers[fastest] if fastest else None,
            "ratio_to_peer": {q: s / v for q, v in peers.items()},
        }
        rows.append(row)
    return rows


def table(rows: list[dict[str, Any]], tolerance: float) -> str:
    head = (
        "| order | method | what | s (median) | min s | Mpts/s | cpu/wall "
        "| ratio to fastest peer | goal |"
    )
    lines = [head, "|" + "---|" * 9]
    for r in rows:
        ratio = r["ratio_to_fastest_peer"]
        goal = ""
        if r["method"] == OURS and ratio is not None:
            goal = "PASS" if ratio <= 1.0 + tolerance else "FAIL"
            goal += f" ({ratio:.3f}x {r['fastest_peer']})"
        lines.append(
            f"| {r['order']} | {r['method']} | {r['what']} | {r['seconds']:.3f} "
            f"| {r['min_seconds']:.3f} | {r['mpts_per_s']:.2f} | {r['cpu_over_wall']:.2f} "
            f"| {'' if ratio is None else f'{ratio:.2f}x'} | {goal} |"
        )
    return "\n".join(lines)


def sanity_lines(order: str, s: dict[str, Any]) -> list[str]:
    out = [
        f"sanity [{order}]: ours n_z >= 0 for {s['ours_nz_ge_0']:.4f} of points, "
        f"saliency finite: {s['ours_saliency_finite']}"
    ]
    for key, label in (
        ("normals_vs_pgeof_raw", "pgeof-raw"),
        ("normals_vs_open3d", "open3d"),
        ("normals_vs_numpy", "ours-numpy"),
    ):
        if key in s:
            d = s[key]
            out.append(
                f"  normals vs {label:10s}: |dot| median {d['median']:.6f}, "
                f"1st percentile {d['p01']:.4f}, >= 0.99 for {d['frac_ge_0.99']:.4f}"
            )
    if "eigen_err_over_l1_vs_numpy" in s:
        e = s["eigen_err_over_l1_vs_numpy"]
        out.append(
            "  eigenvalues vs ours-numpy, |diff| / l1 (l1, l2, l3): median "
            + ", ".join(f"{v:.1e}" for v in e["median"])
            + "; p99 "
            + ", ".join(f"{v:.1e}" for v in e["p99"])
        )
        out.append(
            f"  radius max |diff| vs ours-numpy: {s['radius_max_abs_diff_vs_numpy_m']:.2e} m; "
            "saliency median |diff|: "
            + ", ".join(f"{v:.2e}" for v in s["saliency_median_abs_diff_vs_numpy"])
        )
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--points", type=float, default=1e6, help="scene size (default 1e6)")
    ap.add_argument("--repeat", type=int, default=3, help="timed runs per method (default 3)")
    ap.add_argument(
        "--orders",
        nargs="+",
        choices=ALL_ORDERS,
        default=["division", "shuffled", "morton"],
        help="point orders (default: division shuffled morton)",
    )
    ap.add_argument(
        "--methods", nargs="+", choices=ALL_METHODS, default=list(ALL_METHODS), help="methods"
    )
    ap.add_argument("--divisions", type=int, default=400, help="grid divisions (default 400)")
    ap.add_argument("--block", type=int, default=155, help="grid block side (default 155)")
    ap.add_argument(
        "--tolerance",
        type=float,
        default=0.0,
        help="PASS if ours / fastest peer <= 1 + this (default 0)",
    )
    ap.add_argument("--isolate", action="store_true", help="each method in a fresh interpreter")
    ap.add_argument("--skip-sanity", action="store_true", help="no agreement checks")
    ap.add_argument("--profile", action="store_true", help="cProfile one ours-pgeof call")
    ap.add_argument("--json", type=Path, help="write the results here as JSON")
    ap.add_argument("--child", nargs=3, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        _child(args.child[0], args.child[1], int(args.child[2]))
        return 0

    info = _versions()
    print(
        f"commit {info['commit']} (dirty: {', '.join(info['dirty_files']) or 'none'}); "
        f"python {info['python']}; cpu_count {info['cpu_count']}, affinity {info['affinity']}, "
        f"OMP_NUM_THREADS={info['OMP_NUM_THREADS']}"
    )
    print("packages: " + ", ".join(f"{k} {v}" for k, v in info["packages"].items() if v))
    names, skipped = [], {}
    for m in args.methods:
        why = available(m)
        if why is None:
            names.append(m)
        else:
            skipped[m] = why
            print(f"skipping {m}: {why}")

    t = time.perf_counter()
    xyz = make_cloud(int(args.points))
    n = xyz.shape[0]
    t_sim = time.perf_counter() - t
    orders = make_orders(xyz, args.orders, args.divisions, args.block)
    del xyz
    print(
        f"{n} points simulated in {t_sim:.2f} s; orders: "
        + ", ".join(f"{k} ({v[1]:.2f} s)" for k, v in orders.items())
    )
    results: dict[str, Any] = {
        "info": info,
        "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
        "points": n,
        "k": K,
        "skipped": skipped,
        "order_seconds": {k: v[1] for k, v in orders.items()},
        "rows": [],
        "sanity": {},
        "verdict": {},
        "load_average_1min": {},
    }
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="bench_features_") as tmp:
        for order, (pts, _) in orders.items():
            t = time.perf_counter()
            load0 = os.getloadavg()[0]
            if args.isolate:
                runs = measure_isolated(pts, names, args.repeat, Path(tmp))
            else:
                runs = measure_in_process(pts, names, args.repeat)
            rs = summarise(order, n, runs)
            rows += rs
            load1 = os.getloadavg()[0]
            results["load_average_1min"][order] = [load0, load1]
            print(
                f"[{order}] measured in {time.perf_counter() - t:.1f} s "
                f"(1-min load average {load0:.2f} before, {load1:.2f} after)"
            )
            if not args.skip_sanity and OURS in names and not results["sanity"]:
                results["sanity"][order] = sanity(pts, names)
            for r in rs:
                if r["method"] == OURS and r["ratio_to_fastest_peer"] is not None:
                    results["verdict"][order] = {
                        "ratio": r["ratio_to_fastest_peer"],
                        "fastest_peer": r["fastest_peer"],
                        "ratio_to_peer": r["ratio_to_peer"],
                        "mpts_per_s": r["mpts_per_s"],
                        "pass": r["ratio_to_fastest_peer"] <= 1.0 + args.tolerance,
                    }
    results["rows"] = rows
    print()
    print(f"{n} points, k = {K}, median of {args.repeat} runs after one warm-up")
    print(table(rows, args.tolerance))
    print()
    for order, s in results["sanity"].items():
        print("\n".join(sanity_lines(order, s)))
    for order, v in results["verdict"].items():
        others = ", ".join(f"/ {q} {x:.3f}" for q, x in v["ratio_to_peer"].items())
        print(
            f"goal [{order}]: ours-pgeof / {v['fastest_peer']} = {v['ratio']:.3f} -> "
            f"{'PASS' if v['pass'] else 'FAIL'} (ours {v['mpts_per_s']:.2f} Mpts/s; {others})"
        )
    if args.profile and OURS in names:
        prof_order = "division" if "division" in orders else next(iter(orders))
        pts = orders[prof_order][0]
        prof = profile_ours(pts)
        results["profile"] = prof
        print()
        print(f"stages (median of 3, {prof_order} order):")
        for k, v in prof["split_s"].items():
            print(f"  {k:32s} {v:.3f} s")
        print(prof["cprofile_tottime"])
    if args.json:
        args.json.write_text(json.dumps(results, indent=2, default=str))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
