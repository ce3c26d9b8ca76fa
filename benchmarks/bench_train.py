"""Training against running the trained model on the same scan (issue 18, item 5).

    .venv/bin/python benchmarks/bench_train.py [--points 1e6,2e6] [--old REV]
        [--workdir DIR] [--json OUT]

For each scan size (``simulate_city_block``, random layout, layout seed and seed
101, written as LAS first, not timed), in the same session:

1. **after**: ``pipeline.model.train.train`` of a colour model with this
   checkout (the sub-model fits as tasks on the cluster), then
   ``pipeline.job.run_job`` with that model on the same scan (the default
   chain); the ratio train / run. Goal: at most 2.
2. **before**: the same ``train`` with the code of ``--old`` (default: the
   merge base with ``main``, the sequential fit in the driver), exported with
   ``git archive`` and run in a subprocess (its own modules), on a cluster with
   the same settings (the ``train`` call timed, not the cluster's start); its
   ratio against the same run. Both codes first train once on a 20 k point scan
   (not timed: numba caches, worker imports).

The training reports also give the fit time alone (``info.fit_seconds``); the
OA of the run (on its own training scan, a check that the model learnt what
the old one did, not a test score) is printed for the new model and, with
``--score-old``, for the old one.

3. ``--subsample R`` (instead of 1 and 2): the accuracy check of ``[mcrf]
   train_ratio``: per size, a model trained with all nodes and one with
   ``train_ratio = R``, both run on a held-out scan of the same layout (seed
   102): train time, OA and mIoU of each (``--full-model FILE``: the first
   one already trained on the same scan, not timed again).

One ``LocalCluster(n_workers=2, threads_per_worker=1)`` with the job's worker
settings (``worker_environ``) serves the new code; the old code's subprocess
starts its own with the same settings (its workers must import its modules).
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

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

CFG = {"mcrf.colour": True, "graph.progress": False, "recording.enabled": False}

# the old code's training, in a subprocess with PYTHONPATH = its export
OLD_TRAIN = """
import json, sys, time
from pathlib import Path
import dask
from distributed import Client, LocalCluster
from pipeline.config import JobConfig
from pipeline.job import worker_environ
from pipeline.model.train import train

if __name__ == "__main__":
    scans, out = json.loads(sys.argv[1]), Path(sys.argv[2])
    with dask.config.set(worker_environ()):
        cluster = LocalCluster(n_workers=2, threads_per_worker=1, dashboard_address=":0")
    client = Client(cluster)
    try:
        t = time.perf_counter()
        m = train(scans, out, JobConfig().replace(**json.loads(sys.argv[3])), client=client,
                  log=lambda _m: None)
        print(json.dumps({"seconds": time.perf_counter() - t, "info": m.info}))
    finally:
        client.close()
        cluster.close()
"""


def _scene(n: int, folder: Path, seed: int = 101) -> list[Path]:
    from pipeline.sim import SceneConfig, simulate_city_block, write_scans_las

    if folder.exists() and any(folder.glob("*.las")):
        return sorted(folder.glob("*.las"))
    cfg = SceneConfig(n_points=n, layout="random", layout_seed=101, seed=seed)
    return write_scans_las(simulate_city_block(cfg), folder)


def _export(rev: str, dest: Path) -> Path:
    """``git archive REV`` unpacked into ``dest`` (no worktree is registered)."""
    if not (dest / "pipeline").is_dir():
        dest.mkdir(parents=True, exist_ok=True)
        tar = subprocess.run(
            ["git", "-C", str(ROOT), "archive", rev], check=True, capture_output=True
        ).stdout
        subprocess.run(["tar", "-x", "-C", str(dest)], input=tar, check=True)
    return dest


def _old_train(src: Path, scans: list[Path], out: Path) -> dict[str, Any]:
    env = {**os.environ, "PYTHONPATH": str(src)}
    script = src / "_bench_train_old.py"
    script.write_text(OLD_TRAIN)
    r = subprocess.run(
        [sys.executable, str(script), json.dumps([str(s) for s in scans]), str(out),
         json.dumps(CFG)],
        cwd=src, env=env, check=True, capture_output=True, text=True,
    )  # fmt: skip
    return dict(json.loads(r.stdout.strip().splitlines()[-1]))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--points", default="1e6,2e6", help="scan sizes, comma-separated")
    ap.add_argument("--old", default="", help="the 'before' revision (default: merge base)")
    ap.add_argument("--no-old", action="store_true", help="skip the before measurement")
    ap.add_argument("--score-old", action="store_true", help="also run the old model")
    ap.add_argument("--subsample", type=float, default=0, help="accuracy check of train_ratio")
    ap.add_argument("--full-model", type=Path, help="with --subsample: the all-nodes model")
    ap.add_argument("--workdir", type=Path, help="scans and outputs (default: a temp dir)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)

    import dask
    from distributed import Client, LocalCluster

    from pipeline.config import JobConfig
    from pipeline.job import run_job, worker_environ
    from pipeline.model.classifier import load_model
    from pipeline.model.train import train

    work = args.workdir or Path(tempfile.mkdtemp(prefix="bench_train_"))
    work.mkdir(parents=True, exist_ok=True)
    rev = args.old or subprocess.run(
        ["git", "-C", str(ROOT), "merge-base", "HEAD", "main"],
        check=True, capture_output=True, text=True,
    ).stdout.strip()  # fmt: skip
    head = subprocess.run(
        ["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
        check=True, capture_output=True, text=True,
    ).stdout.strip()  # fmt: skip
    old_src = None if args.no_old else _export(rev, work / f"old_{rev[:10]}")
    with dask.config.set(worker_environ()):
        cluster = LocalCluster(n_workers=2, threads_per_worker=1, dashboard_address=":0")
    client = Client(cluster)
    res: dict[str, Any] = {"after": head, "before": rev[:10], "sizes": {}}
    quiet = lambda _m: None  # noqa: E731
    try:
        if args.subsample:
            for n in [int(float(v)) for v in args.points.split(",")]:
                scans = _scene(n, work / f"scan_{n}")
                test = _scene(n, work / f"scan_{n}_test", seed=102)
                for tn in (0.0, args.subsample):
                    model = work / f"model_{n}_ratio{tn}.npz"
                    c = JobConfig().replace(**{**CFG, "mcrf.train_ratio": tn})
                    t = time.perf_counter()
                    if tn == 0 and args.full_model:
                        model = args.full_model
                        m = load_model(model)
                    else:
                        m = train(scans, model, c, client=client, log=quiet,
                                  work_dir=work / f"train_{n}_ratio{tn}")  # fmt: skip
                    dt = time.perf_counter() - t
                    rep = run_job(test, work / f"test_{n}_ratio{tn}", JobConfig().replace(
                        **{**CFG, "mcrf.model_file": str(model)}), client=client, log=quiet)  # fmt: skip
                    mt = rep["metrics"]
                    res["sizes"].setdefault(n, {})[tn] = {
                        "train_s": dt, "fit_s": m.info["fit_seconds"],
                        "local_nodes": m.info["local_nodes"],
                        "point_crf_nodes": m.info["point_crf_nodes"],
                        "oa": mt["overall_accuracy"], "miou": mt["miou"],
                    }  # fmt: skip
                    print(f"{n:>9,} train_ratio {tn:>4}: train {dt:6.1f} s (fit "
                          f"{m.info['fit_seconds']:6.1f} s, local {m.info['local_nodes']}, "
                          f"point {m.info['point_crf_nodes']}) held-out OA "
                          f"{mt['overall_accuracy']:.4f} mIoU {mt['miou']:.4f}", flush=True)  # fmt: skip
            if args.json:
                args.json.write_text(json.dumps(res, indent=1))
            return 0
        # warm-up, not timed: both codes' numba caches and the workers' imports
        small = _scene(20_000, work / "scan_warmup")
        for d in ("train_warmup", "warm_old.npz.work"):
            shutil.rmtree(work / d, ignore_errors=True)
        train(small, work / "warm.npz", JobConfig().replace(**CFG), client=client, log=quiet,
              work_dir=work / "train_warmup")  # fmt: skip
        if old_src is not None:
            _old_train(old_src, small, work / "warm_old.npz")
        for n in [int(float(v)) for v in args.points.split(",")]:
            scans = _scene(n, work / f"scan_{n}")
            row: dict[str, Any] = {}
            model = work / f"model_{n}.npz"
            # a fresh store and output folder each time: no block is resumed
            for p in (model, work / f"model_{n}_old.npz"):
                p.unlink(missing_ok=True)
            for d in ("train_{}", "run_{}", "run_{}_old", "model_{}_old.npz.work"):
                shutil.rmtree(work / d.format(n), ignore_errors=True)
            t = time.perf_counter()
            m = train(scans, model, JobConfig().replace(**CFG), client=client, log=quiet,
                      work_dir=work / f"train_{n}")  # fmt: skip
            row["train_s"] = time.perf_counter() - t
            row["fit_s"] = m.info["fit_seconds"]
            row["graph_s"] = m.info["graph_seconds"]
            t = time.perf_counter()
            rep = run_job(scans, work / f"run_{n}", JobConfig().replace(
                **{**CFG, "mcrf.model_file": str(model)}), client=client, log=quiet)  # fmt: skip
            row["run_s"] = time.perf_counter() - t
            row["oa"] = rep["metrics"]["overall_accuracy"]
            row["ratio"] = row["train_s"] / row["run_s"]
            print(f"{n:>9,} after : train {row['train_s']:7.1f} s (fit {row['fit_s']:6.1f} s) "
                  f"run {row['run_s']:6.1f} s ratio {row['ratio']:.2f} OA {row['oa']:.4f}",
                  flush=True)  # fmt: skip
            if old_src is not None:
                old_model = work / f"model_{n}_old.npz"
                o = _old_train(old_src, scans, old_model)
                row["old_train_s"] = o["seconds"]  # train() alone, not the cluster's start
                row["old_fit_s"] = o["info"]["fit_seconds"]
                row["old_ratio"] = row["old_train_s"] / row["run_s"]
                print(f"{n:>9,} before: train {row['old_train_s']:7.1f} s (fit "
                      f"{row['old_fit_s']:6.1f} s) ratio {row['old_ratio']:.2f}",
                      flush=True)  # fmt: skip
                if args.score_old:
                    rep = run_job(scans, work / f"run_{n}_old", JobConfig().replace(
                        **{**CFG, "mcrf.model_file": str(old_model)}), client=client,
                        log=quiet)  # fmt: skip
                    row["old_oa"] = rep["metrics"]["overall_accuracy"]
                    print(f"{n:>9,} before: OA {row['old_oa']:.4f}", flush=True)
            res["sizes"][n] = row
    finally:
        client.close()
        cluster.close()
    print("\n| points | before: train s (fit s) | after: train s (fit s) | run s | "
          "ratio before | ratio after |")  # fmt: skip
    print("|---:|---:|---:|---:|---:|---:|")
    for n, r in res["sizes"].items():
        before = f"{r['old_train_s']:.0f} ({r['old_fit_s']:.0f})" if "old_train_s" in r else "-"
        ob = f"{r['old_ratio']:.2f}" if "old_ratio" in r else "-"
        print(f"| {n:,} | {before} | {r['train_s']:.0f} ({r['fit_s']:.0f}) | {r['run_s']:.0f} | "
              f"{ob} | {r['ratio']:.2f} |")  # fmt: skip
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
