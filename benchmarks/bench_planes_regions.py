"""Global planes in regions (issue 22 item 4) against the single-task modified IGMM.

    PYTHONPATH=. .venv/bin/python benchmarks/bench_planes_regions.py [--demo DIR]
        [--sizes 22618] [--region-patches 5000 20000] [--big 1000000] [--workers 2]
        [--seed 0] [--json OUT]

Patch sets:

* ``--demo DIR``: the plane patches of a demo job's output directory (its
  ``tiles.zarr/patches``; the truth is each patch's majority ``plane_id`` in
  ``DIR/points.laz``), e.g. of ``urbanmodel demo --out DIR``;
* ``--sizes``: ``benchmarks/bench_igmm.py``'s synthetic city (seed ``--seed``),
  22,618 patches by default;
* ``--big N``: N patches for the time goal, the 22,618-patch city tiled on a grid
  of 250 m (its 240 m square plus 10 m of street), cut to N (a tile's planes are
  new planes, the grounds of all tiles are one plane at z = 0).

For the demo and each size, in the same run: the **single-task** sampler
(:func:`workers.igmm.igmm`, the job's ``[planes]`` settings, rng ``--seed``, in
this process) and the **regions** (:func:`workers.igmm_regions.igmm_regions`,
the job's ``[planes]`` settings with ``region_patches`` from
``--region-patches``, the job's seed ``--seed``) whose region tasks run on a
``distributed.LocalCluster`` of ``--workers`` worker processes x 1 thread (the
global pass in this process). Reported: seconds and their ratio, regions,
planes (clusters of >= 3 patches, the job's ``min_patches``) and their ratio,
and the adjusted Rand index of the regions' clusters against the single-task
ones over all patches and over the patches off the ground (every cluster as
it is), and of each against the truth (patches with a true plane). For
``--big`` only the regions run (the single-task sampler took 143 s for 100 k
patches and grows faster than N; the goal is < 10 min for 1 M).

Goals (issue 22): ARI >= 0.95 against the single-task sampler and the plane
count within 10 % of its own on the demo and on 22.6 k patches; 1 M patches in
< 10 min on 2 cores. PASS/FAIL lines say; the exit code is 0 as long as it runs.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from _common import code_version  # noqa: E402 (benchmarks/ is the script's folder)
from bench_igmm import make_patches  # noqa: E402

TILE = 250.0  # m, the tiling step of --big (the city is 240 m square)
GOAL_ARI = 0.95
GOAL_COUNT = 0.10
GOAL_BIG_SECONDS = 600.0


def demo_set(out_dir: Path) -> dict[str, Any]:
    """The patches of a demo job's output, with each patch's majority true plane."""
    import laspy

    from pipeline.engine.store import TileStore
    from pipeline.outputs import read_patches
    from pipeline.planes import patch_scatter
    from pipeline.report.evaluate import patch_truth
    from pipeline.sim import SceneConfig, simulate_city_block

    pt = read_patches(TileStore.open(out_dir / "tiles.zarr", mode="r"))
    if pt is None:
        raise SystemExit(f"{out_dir}: no patches in tiles.zarr (run the demo job first)")
    las = laspy.read(out_dir / "points.laz")
    truth = patch_truth(np.asarray(las["patch"]), np.asarray(las["plane_id"]), pt["id"])
    names = {p.plane_id: p.name for p in simulate_city_block(SceneConfig(n_points=2000)).planes}
    ground = next(k for k, v in names.items() if v == "ground")
    return {
        "name": f"demo ({out_dir.name})", "centre": np.asarray(pt["centroid"], np.float64),
        "inliers": np.asarray(pt["count"], np.float64), "scatter": patch_scatter(pt),
        "truth": np.asarray(truth, np.int64), "ground": int(ground),
    }  # fmt: skip


def city_set(n: int, seed: int) -> dict[str, Any]:
    d = make_patches(n, 0.25, seed)
    return {"name": f"city {n:,}", "centre": d["centre"], "inliers": d["inliers"],
            "scatter": d["scatter"], "truth": d["truth"], "ground": 0}  # fmt: skip


def tiled_set(n: int, seed: int) -> dict[str, Any]:
    """``n`` patches: the 22,618-patch city tiled on a 250 m grid, cut to n."""
    base = make_patches(22_618, 0.25, seed)
    tiles = math.ceil(n / base["centre"].shape[0])
    cols = math.ceil(math.sqrt(tiles))
    n_planes = int(base["truth"].max()) + 1
    c, t, w, S = [], [], [], []
    for i in range(tiles):
        r, q = divmod(i, cols)
        c.append(base["centre"] + [q * TILE, r * TILE, 0.0])
        tr = base["truth"].copy()
        tr[tr > 0] += i * n_planes  # the faces are new planes, the ground (0) is shared
        t.append(tr)
        w.append(base["inliers"])
        S.append(base["scatter"])
    return {"name": f"tiled city {n:,} ({tiles} tiles)", "centre": np.vstack(c)[:n],
            "inliers": np.concatenate(w)[:n], "scatter": np.concatenate(S)[:n],
            "truth": np.concatenate(t)[:n], "ground": 0}  # fmt: skip


def client_mapper(client: Any) -> Any:
    """The region tasks on ``client``'s cluster (scattered, in order)."""
    from pipeline.planes import _call

    def run(fn: Any, items: list[tuple[Any, ...]]) -> list[Any]:
        data = client.scatter(items, hash=False)
        futs = client.map(_call, [fn] * len(items), data, pure=False)
        return list(client.gather(futs))

    return run


def _planes(lab: np.ndarray) -> int:
    return int((np.bincount(lab) >= 3).sum())


def _ari(a: np.ndarray, b: np.ndarray) -> float:
    from workers.metrics import adjusted_rand_index

    return float(adjusted_rand_index(a, b))


def run_single(data: dict[str, Any], seed: int) -> dict[str, Any]:
    from pipeline.config import PlanesConfig
    from workers.igmm import igmm

    t = time.perf_counter()
    res = igmm(data["centre"], PlanesConfig().igmm_params(), weights=data["inliers"],
               scatter=data["scatter"], rng=seed)  # fmt: skip
    return {
        "seconds": time.perf_counter() - t,
        "labels": res.labels,
        "planes": _planes(res.labels),
    }


def run_regions(data: dict[str, Any], region_patches: int, seed: int, mapper: Any) -> dict:
    from pipeline.config import PlanesConfig
    from workers.igmm_regions import igmm_regions

    cfg = PlanesConfig()
    rp = dataclasses.replace(cfg.regions, patches=region_patches)
    t = time.perf_counter()
    run = igmm_regions(data["centre"], cfg.igmm_params(), rp, weights=data["inliers"],
                       scatter=data["scatter"], seed=seed, mapper=mapper)  # fmt: skip
    lab = run.result.labels
    return {
        "seconds": time.perf_counter() - t, "labels": lab, "planes": _planes(lab),
        "regions": int(run.region_sizes.size), "region_patches_max": int(run.region_sizes.max()),
        "region_seconds_sum": float(run.region_seconds.sum()),
        "region_seconds_max": float(run.region_seconds.max()),
        "global_seconds": float(run.global_seconds),
        "components": [run.region_components, run.merged_components, run.joined_components],
        "moved": run.moved,
    }  # fmt: skip


def _truth_scores(data: dict[str, Any], lab: np.ndarray) -> dict[str, float]:
    tr = data["truth"]
    on = tr >= 0
    face = on & (tr != data["ground"])
    return {"ari_truth": _ari(tr[on], lab[on]), "ari_truth_faces": _ari(tr[face], lab[face])}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--demo", type=Path, help="a demo job's output directory")
    ap.add_argument("--sizes", type=int, nargs="*", default=[22_618])
    ap.add_argument("--region-patches", type=int, nargs="+", default=[5000, 20_000])
    ap.add_argument("--big", type=int, default=1_000_000, help="0 = skip the time goal")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)

    from distributed import Client, LocalCluster

    files = ["workers/igmm.py", "workers/igmm_moves.py", "workers/igmm_regions.py",
             "workers/igmm_sweep.py", "workers/plane_geometry.py",
             "benchmarks/bench_planes_regions.py"]  # fmt: skip
    code = code_version(files)
    cluster = LocalCluster(n_workers=args.workers, threads_per_worker=1, processes=True,
                           dashboard_address=":0", silence_logs=logging.ERROR)  # fmt: skip
    client = Client(cluster)
    mapper = client_mapper(client)
    out: dict[str, Any] = {"settings": vars(args) | {"demo": str(args.demo)}, "sets": []}
    try:
        t = time.perf_counter()
        warm = city_set(600, 123)
        run_single(warm, 0)
        run_regions(warm, 200, 0, mapper)  # compiles the kernels here and on the workers
        print(f"warm-up: {time.perf_counter() - t:.1f} s; {args.workers} worker processes")
        sets = ([demo_set(args.demo)] if args.demo else []) + [
            city_set(n, args.seed) for n in args.sizes
        ]
        lines = []
        for data in sets:
            N = data["centre"].shape[0]
            load = os.getloadavg()[0]
            s = run_single(data, args.seed)
            entry: dict[str, Any] = {"set": data["name"], "patches": N, "load": load,
                                     "single": {k: v for k, v in s.items() if k != "labels"}}  # fmt: skip
            entry["single"].update(_truth_scores(data, s["labels"]))
            entry["regions"] = []
            off = data["truth"] != data["ground"]
            for rp in args.region_patches:
                r = run_regions(data, rp, args.seed, mapper)
                e = {k: v for k, v in r.items() if k != "labels"}
                e["region_patches"] = rp
                e["ari_vs_single"] = _ari(s["labels"], r["labels"])
                e["ari_vs_single_off_ground"] = _ari(s["labels"][off], r["labels"][off])
                e["plane_ratio"] = r["planes"] / max(s["planes"], 1)
                e["time_ratio"] = r["seconds"] / s["seconds"]
                e.update(_truth_scores(data, r["labels"]))
                entry["regions"].append(e)
                ok = e["ari_vs_single"] >= GOAL_ARI and abs(e["plane_ratio"] - 1) <= GOAL_COUNT
                if e["regions"] > 1:
                    lines.append(
                        f"{data['name']}, {e['regions']} regions: ARI {e['ari_vs_single']:.4f}, "
                        f"planes {e['planes']} / {s['planes']} -> {'PASS' if ok else 'FAIL'}"
                    )
            out["sets"].append(entry)
            sg = entry["single"]
            print(f"\n## {data['name']}: {N:,} patches (load average {load:.2f})\n")
            print("| run | regions | seconds | time / single | planes | planes / single | "
                  "ARI vs single | ARI vs single, off the ground | ARI vs truth | "
                  "ARI vs truth, faces |")  # fmt: skip
            print("|---|---|---|---|---|---|---|---|---|---|")
            print(f"| single task | 1 | {sg['seconds']:.2f} | 1 | {sg['planes']} | 1 | 1 | 1 | "
                  f"{sg['ari_truth']:.4f} | {sg['ari_truth_faces']:.4f} |")  # fmt: skip
            for e in entry["regions"]:
                print(
                    f"| region_patches {e['region_patches']:,} | {e['regions']} | "
                    f"{e['seconds']:.2f} | {e['time_ratio']:.2f} | {e['planes']} | "
                    f"{e['plane_ratio']:.3f} | {e['ari_vs_single']:.4f} | "
                    f"{e['ari_vs_single_off_ground']:.4f} | {e['ari_truth']:.4f} | "
                    f"{e['ari_truth_faces']:.4f} |"
                )
            for e in entry["regions"]:
                print(
                    f"region_patches {e['region_patches']:,}: region tasks {e['region_seconds_sum']:.1f} s "
                    f"of CPU (longest {e['region_seconds_max']:.1f} s), global pass "
                    f"{e['global_seconds']:.2f} s; components {e['components'][0]} -> merged "
                    f"{e['components'][1]} -> joined {e['components'][2]}; {e['moved']} patches reassigned"
                )  # fmt: skip
        if args.big:
            t = time.perf_counter()
            data = tiled_set(args.big, args.seed)
            gen = time.perf_counter() - t
            load = os.getloadavg()[0]
            from pipeline.config import PlanesConfig

            rp = PlanesConfig().regions.patches
            r = run_regions(data, rp, args.seed, mapper)
            e = {k: v for k, v in r.items() if k != "labels"}
            e.update(_truth_scores(data, r["labels"]))
            e.update({"set": data["name"], "patches": args.big, "generated_s": gen, "load": load})
            out["big"] = e
            print(
                f"\n## {data['name']} (made in {gen:.1f} s, load average {load:.2f})\n\n"
                f"regions (region_patches {rp:,}): {e['seconds']:.1f} s wall on {args.workers} "
                f"workers, {e['regions']} regions of <= {e['region_patches_max']:,} patches; "
                f"region tasks {e['region_seconds_sum']:.1f} s of CPU (longest "
                f"{e['region_seconds_max']:.1f} s), global pass {e['global_seconds']:.1f} s; "
                f"components {e['components'][0]} -> {e['components'][1]} -> {e['components'][2]}; "
                f"{e['moved']} reassigned; planes {e['planes']}; ARI vs truth {e['ari_truth']:.4f}, "
                f"faces {e['ari_truth_faces']:.4f}"
            )  # fmt: skip
            ok = e["seconds"] < GOAL_BIG_SECONDS
            lines.append(f"{args.big:,} patches in {e['seconds']:.0f} s (< {GOAL_BIG_SECONDS:.0f} s) "
                         f"-> {'PASS' if ok else 'FAIL'}")  # fmt: skip
    finally:
        client.close()
        cluster.close()
    print()
    for ln in lines:
        print(ln)
    out["code"] = code
    if args.json:
        args.json.write_text(
            json.dumps(out, indent=2, default=lambda o: o.item() if hasattr(o, "item") else str(o))
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
