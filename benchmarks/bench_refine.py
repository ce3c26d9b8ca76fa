"""The point-level refinement of the mCRF (issue 18 item 1): accuracy and cost against
the super-voxel mCRF and the point-level CRF, measured in the same run.

    PYTHONPATH=. .venv/bin/python benchmarks/bench_refine.py [--points 2e5]
        [--train-layout 21] [--layouts 22 23] [--model FILE] [--workdir DIR]
        [--grid JSON] [--json OUT]

1. **Model**: trained here (``pipeline.model.train.train``, colour features, the
   default config) on the random-layout block ``--train-layout`` (21), or
   ``--model FILE``. Each model file holds the super-voxel sub-models and the
   point-level CRF, so one file serves all three runs below.
2. **Validation scenes**: the random-layout blocks ``--layouts`` (22, 23; a
   different city block each, ``SceneConfig(layout="random", layout_seed=N,
   seed=N)``), ``--points`` points each (written as LAS first, not timed).
3. Per scene, one ``run_job`` each (default chain up to the mCRF, the same
   LocalCluster of 2 single-threaded workers): ``mcrf`` without refinement,
   ``mcrf`` with ``[mcrf] refine = true`` (the declared defaults of the other
   refine keys, or each of the ``--grid`` settings, a JSON list of
   ``{key: value}``), and ``model = "point"``. Printed: OA, mIoU, the trunk IoU,
   the ``mcrf`` stage's seconds (summed over the blocks), the refinement's
   share of the points and its seconds (from ``report.json``), the job's total
   seconds, and the ratios measured in the same run: the share of the
   mCRF -> point gap the refinement closes (OA and mIoU), its cost against the
   point CRF's (mcrf stage seconds), and its seconds against the job's total
   (goal: at most 20 %; the refinement's seconds are summed over the 2 workers,
   so against the job's wall time they are divided by the 2 workers).

4. ``--oakland DIR`` (the Oakland 3-D files, ``../shared/data/oakland3d``): the same
   three runs on real MLS data without colour: a model trained on ``part3_an``
   (class map ``oakland5``), the validation block ``part3_am`` (its trunk class
   is ``pole/trunk``), instead of the synthetic scenes.

The exit code is 0 as long as it runs.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

WORKERS = 2


def _scene(layout: int, n: int, work: Path) -> list[Path]:
    from pipeline.sim import SceneConfig, simulate_city_block, write_scans_las

    d = work / f"scene_{layout}_{n}"
    if d.exists() and any(d.glob("*.las")):
        return sorted(d.glob("*.las"))
    cfg = SceneConfig(n_points=n, layout="random", layout_seed=layout, seed=layout)
    return write_scans_las(simulate_city_block(cfg), d)


def _row(rep: dict[str, Any]) -> dict[str, Any]:
    m = rep["metrics"]
    trunk = "trunk" if "trunk" in m["per_class"] else "pole/trunk"
    mc = rep["stages"]["mcrf"]
    ref = mc.get("refine", {})
    return {
        "oa": m["overall_accuracy"],
        "miou": m["miou"],
        "trunk_iou": m["per_class"][trunk]["iou"],
        "mcrf_s": mc["seconds_this_run"],
        "refine_share": ref.get("share", 0.0),
        "refine_s": ref.get("seconds", 0.0),
        "total_s": rep["timings"]["total"],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--points", type=float, default=2e5, help="points per scene")
    ap.add_argument("--train-layout", type=int, default=21)
    ap.add_argument("--layouts", type=int, nargs="+", default=[22, 23])
    ap.add_argument("--model", type=Path, help="model file (default: train one here)")
    ap.add_argument("--workdir", type=Path, help="scans, model and outputs (default: temp)")
    ap.add_argument("--grid", type=str, default="[{}]", help="JSON list of refine settings")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--oakland", type=Path, help="Oakland 3-D folder: its validation block")
    args = ap.parse_args(argv)

    import dask
    from distributed import Client, LocalCluster

    from pipeline.config import JobConfig
    from pipeline.job import run_job, worker_environ
    from pipeline.model.train import train

    work = args.workdir or Path(tempfile.mkdtemp(prefix="bench_refine_"))
    work.mkdir(parents=True, exist_ok=True)
    n = int(args.points)
    base = {"mcrf.colour": True, "graph.progress": False, "recording.enabled": False}
    grid = json.loads(args.grid)
    with dask.config.set(worker_environ()):
        cluster = LocalCluster(n_workers=WORKERS, threads_per_worker=1, dashboard_address=":0")
    client = Client(cluster)
    res: dict[str, Any] = {}
    try:
        model = args.model
        scenes: dict[str, Any] = {}
        if args.oakland:  # real data, no colour: train part3_an, validate part3_am
            base = {**base, "mcrf.colour": False, "mcrf.class_map": "oakland5"}
            oak = {
                k: args.oakland / f"oakland_{k}.xyz_label_conf" for k in ("part3_an", "part3_am")
            }
            scenes["oakland part3_am"] = [oak["part3_am"]]
            if model is None:
                model = work / "model_oakland.npz"
                if not model.is_file():
                    train(
                        [oak["part3_an"]], model, JobConfig().replace(**base),
                        work_dir=work / "train_oakland", client=client, log=lambda m: None,
                    )  # fmt: skip
        else:
            scenes = {f"layout {k}": _scene(k, n, work) for k in args.layouts}
        if model is None:
            model = work / f"model_{args.train_layout}_{n}.npz"
            if not model.is_file():
                train(
                    _scene(args.train_layout, n, work), model, JobConfig().replace(**base),
                    work_dir=work / "train", client=client, log=lambda m: None,
                )  # fmt: skip
        runs: list[tuple[str, dict[str, Any]]] = [("mcrf", {"mcrf.model": "mcrf"})]
        for g in grid:
            label = "mcrf+refine" + (" " + json.dumps(g, sort_keys=True) if g else "")
            keys = {"mcrf.model": "mcrf", "mcrf.refine": True}
            keys.update({f"mcrf.{k}": v for k, v in g.items()})
            runs.append((label, keys))
        runs.append(("point", {"mcrf.model": "point"}))
        for layout, scans in scenes.items():
            rows: dict[str, dict[str, Any]] = {}
            for name, keys in runs:
                cfg = JobConfig().replace(**base, **{"mcrf.model_file": str(model)}, **keys)
                out = work / f"out_{layout.replace(' ', '_')}_{len(rows)}"
                rows[name] = _row(run_job(scans, out, cfg, client=client, log=lambda m: None))
                r = rows[name]
                print(
                    f"{layout} {name:<12} OA {r['oa']:.4f} mIoU {r['miou']:.4f} "
                    f"trunk IoU {r['trunk_iou']:.3f} mcrf {r['mcrf_s']:6.2f} s  refined "
                    f"{r['refine_share']:.3f} in {r['refine_s']:5.2f} s  job {r['total_s']:6.2f} s",
                    flush=True,
                )
            sv, pt = rows["mcrf"], rows["point"]
            for name, r in rows.items():
                if not name.startswith("mcrf+refine"):
                    continue
                d_oa, d_miou = pt["oa"] - sv["oa"], pt["miou"] - sv["miou"]
                r["gap_closed_oa"] = (r["oa"] - sv["oa"]) / d_oa if d_oa > 0 else None
                r["gap_closed_miou"] = (r["miou"] - sv["miou"]) / d_miou if d_miou > 0 else None
                r["cost_vs_point"] = r["refine_s"] / max(pt["mcrf_s"], 1e-12)
                r["share_of_job"] = r["refine_s"] / WORKERS / max(r["total_s"], 1e-12)
                gap = (
                    f"closes {r['gap_closed_oa']:.2f} of the OA gap and "
                    f"{r['gap_closed_miou']:.2f} of the mIoU gap to the point CRF"
                    if d_oa > 0 and d_miou > 0
                    else "the point CRF is not above the mCRF here"
                )
                print(
                    f"{layout} {name}: {gap}; against the mCRF OA {r['oa'] - sv['oa']:+.4f} "
                    f"mIoU {r['miou'] - sv['miou']:+.4f}; refinement seconds = "
                    f"{r['cost_vs_point']:.2f} x the point CRF's mcrf stage, "
                    f"{r['share_of_job']:.3f} of the job's wall time (goal <= 0.20)",
                    flush=True,
                )
            res[layout] = rows
    finally:
        client.close()
        cluster.close()
    if args.json:
        args.json.write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
