"""The classifier on the synthetic city block: accuracy per model, division effect, throughput.

    .venv/bin/python benchmarks/bench_classifier.py [--model FILE | --train]
        [--points 1e6] [--e2e-points 5e6] [--workdir DIR] [--json OUT]

1. **Accuracy** (issue 5, must show): the test scene is ``simulate_city_block``
   seed 0; the model is the packaged one (trained on seed 1 by ``urbanmodel
   train`` with colour and BP training, see the README), or ``--model FILE``,
   or ``--train`` (train it here on seed 1, about 6 min). One ``run_job`` per
   inference model of the same file: ``mcrf`` (local x regional, eq 5-6),
   ``local`` (no regional edges), ``regional``, ``lr`` (logistic regression),
   ``point`` (the point-level CRF without super-voxels).
   OA and mIoU over the five thesis classes, per-class IoU.
2. **Division effect**: ``mcrf`` with ``grid.divisions = 1`` (one block, no
   division) against the default 400 x 400 (with the 2 m halo). The thesis lost
   5.8 points of accuracy; the goal is a loss under 1 point.
3. **End to end** (benchmark): ``run_job`` with the chain up to the mCRF
   (division statistics, normalised RGB, super-voxels, features, mCRF; no
   RANSAC patches or rasters, which issue 6 measures) on a
   ``--e2e-points`` scan (written as LAS first, not timed), points/s over the
   job's total time and over the block graph alone, and the ratio against the
   thesis (1,009,942 points in 1.6 h). Goal: >= 100 k points/s end to end.

One LocalCluster with the job's worker settings serves every run; the exit code
is 0 as long as it runs, the verdicts are the PASS/FAIL lines.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

THESIS_PTS_S = 1_009_942 / (1.6 * 3600)  # the thesis's 400 x 400 run (5.5)
MODELS = ("mcrf", "local", "regional", "lr", "point")


def _scene(n: int, seed: int, folder: Path) -> list[Path]:
    from pipeline.sim import SceneConfig, simulate_city_block, write_scans_las

    if folder.exists() and any(folder.glob("*.las")):
        return sorted(folder.glob("*.las"))
    return write_scans_las(simulate_city_block(SceneConfig(n_points=n, seed=seed)), folder)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", type=Path, help="model file (default: the packaged one)")
    ap.add_argument("--train", action="store_true", help="train the model here on seed 1")
    ap.add_argument("--points", type=float, default=1e6, help="test scene size")
    ap.add_argument("--e2e-points", type=float, default=5e6, help="end-to-end scan size (0: skip)")
    ap.add_argument("--workdir", type=Path, help="scans and outputs (default: a temporary dir)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)

    import dask
    from distributed import Client, LocalCluster

    from pipeline.config import JobConfig
    from pipeline.engine.graph import PACKAGED_MODEL
    from pipeline.job import run_job, worker_environ

    work = args.workdir or Path(tempfile.mkdtemp(prefix="bench_classifier_"))
    work.mkdir(parents=True, exist_ok=True)
    quiet = {"graph.progress": False, "recording.enabled": False}
    with dask.config.set(worker_environ()):
        cluster = LocalCluster(n_workers=2, threads_per_worker=1, dashboard_address=":0")
    client = Client(cluster)
    res: dict[str, Any] = {"accuracy": {}, "division": {}}
    try:
        model = args.model or PACKAGED_MODEL
        if args.train:
            from pipeline.model.train import train

            cfg = JobConfig().replace(**{**quiet, "mcrf.colour": True})
            t = time.perf_counter()
            model = work / "trained.npz"
            train(_scene(int(args.points), 1, work / "seed1"), model, cfg, client=client,
                  log=lambda m: None)  # fmt: skip
            res["train_s"] = time.perf_counter() - t
            print(f"trained on seed 1 in {res['train_s']:.0f} s")
        test = _scene(int(args.points), 0, work / "seed0")
        print(f"model {model}; test scene seed 0, {len(test)} LAS files")
        print("| model | OA | mIoU | " + " | ".join(f"IoU {c}" for c in (
            "vegetation", "trunk", "man-made", "pathway", "terrain")) + " | graph s |")  # fmt: skip
        print("|---" * 9 + "|")
        for kind in MODELS:
            cfg = JobConfig().replace(
                **{**quiet, "mcrf.model_file": str(model), "mcrf.model": kind}
            )
            rep = run_job(test, work / f"out_{kind}", cfg, client=client, log=lambda m: None)
            m = rep["metrics"]
            res["accuracy"][kind] = {
                "oa": m["overall_accuracy"],
                "miou": m["miou"],
                "iou": {k: v["iou"] for k, v in m["per_class"].items()},
                "graph_s": rep["timings"]["graph"],
            }
            print(
                f"| {kind} | {m['overall_accuracy']:.4f} | {m['miou']:.4f} | "
                + " | ".join(
                    "-" if v["iou"] is None else f"{v['iou']:.3f}" for v in m["per_class"].values()
                )
                + f" | {rep['timings']['graph']:.1f} |"
            )
            shutil.rmtree(work / f"out_{kind}", ignore_errors=True)
        acc = res["accuracy"]
        ok_oa = acc["mcrf"]["oa"] >= 0.95
        better = all(acc["mcrf"][k] >= acc[b][k] for b in ("local", "lr") for k in ("oa", "miou"))
        print(f"goal OA >= 0.95 (mcrf {acc['mcrf']['oa']:.4f}): {'PASS' if ok_oa else 'FAIL'}")
        print("goal mcrf >= local and >= lr in OA and mIoU: " + ("PASS" if better else "FAIL"))
        for grid in (1, 400):
            cfg = JobConfig().replace(
                **{**quiet, "mcrf.model_file": str(model), "grid.divisions": grid}
            )
            rep = run_job(test, work / f"div_{grid}", cfg, client=client, log=lambda m: None)
            res["division"][grid] = {
                "oa": rep["metrics"]["overall_accuracy"],
                "miou": rep["metrics"]["miou"],
                "blocks": rep["blocks"]["run"],
            }
            shutil.rmtree(work / f"div_{grid}", ignore_errors=True)
        d1, d400 = res["division"][1], res["division"][400]
        loss = (d1["oa"] - d400["oa"]) * 100
        print(
            f"division effect: OA {d1['oa']:.4f} undivided ({d1['blocks']} block) vs "
            f"{d400['oa']:.4f} at 400 x 400 ({d400['blocks']} blocks, halo 2 m): loss "
            f"{loss:.2f} points (thesis 5.8; goal < 1) -> {'PASS' if loss < 1 else 'FAIL'}"
        )
        if args.e2e_points:
            scans = _scene(int(args.e2e_points), 0, work / "e2e")
            # the chain: super-voxels + features + mCRF (the RANSAC patches and
            # the DTM/DSM of issue 6 have their own benchmark, bench_ransac.py)
            cfg = JobConfig().replace(**quiet, **{
                "graph.stages": ["division_stats", "normalised_rgb", "supervoxels", "features",
                                 "mcrf"],
                "output.raster_cell": 0.0,
            })  # fmt: skip
            rep = run_job(scans, work / "out_e2e", cfg, client=client, log=lambda m: None)
            t = rep["timings"]
            n = rep["points_out"]
            e2e = n / t["total"]
            res["end_to_end"] = {"points": n, "timings": t, "pts_s": e2e,
                                 "graph_pts_s": n / t["graph"],
                                 "ratio_vs_thesis": e2e / THESIS_PTS_S}  # fmt: skip
            print(
                f"end to end: {n:,} points in {t['total']:.1f} s = {e2e / 1e3:.0f} k points/s "
                f"(graph alone {n / t['graph'] / 1e3:.0f} k/s; {e2e / THESIS_PTS_S:.0f}x the "
                f"thesis's {THESIS_PTS_S:.0f} points/s); OA {rep['metrics']['overall_accuracy']:.4f}"
                f" -> goal >= 100 k points/s: {'PASS' if e2e >= 1e5 else 'FAIL'}"
            )
            shutil.rmtree(work / "out_e2e", ignore_errors=True)
    finally:
        client.close()
        cluster.close()
    if args.json:
        args.json.write_text(json.dumps(res, indent=2, default=str))
    if args.workdir is None:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
