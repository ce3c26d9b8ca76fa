"""The classifier on Oakland 3-D (real MLS data): train part3_an, validate part3_am, test 15.

    .venv/bin/python benchmarks/oakland_eval.py [--data ../shared/data/oakland3d]
        [--models mcrf local regional lr point] [--config FILE] [--workdir DIR] [--json OUT]

Trains one model with ``urbanmodel train`` semantics (``pipeline.model.train.train``,
class map ``oakland5``: vegetation, wire, pole/trunk, ground, facade from the
fine codes as SOURCE.md gives them; no colour: Oakland has none) on
``oakland_part3_an``, then runs the job (``pipeline.job.run_job``, the default
grid and halo) on the validation block and on each of the 15 test blocks
separately (their local frames are not one scene), with each inference model
of ``--models`` (the same weights; the baselines need no other training).
The confusion matrices of the 15 test blocks are summed; OA, per-class IoU and
mIoU come from the sum (``workers.metrics``). Writes ``benchmarks/oakland_report.md``.

Anchor (the issue): a published random-forest result on this split gives OA
0.931-0.933 and mIoU 0.51-0.54; the goal is OA >= 0.95 and mIoU >= 0.60.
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

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

TRAIN, VALID = "part3_an", "part3_am"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data" / "oakland3d")
    ap.add_argument("--models", nargs="+", default=["mcrf", "local", "regional", "lr", "point"])
    ap.add_argument("--config", type=Path, help="TOML config (default: the defaults)")
    ap.add_argument("--workdir", type=Path, help="work folder (default: a temporary one)")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "oakland_report.md")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--valid-only", action="store_true",
                    help="score the validation block only (for choices: the protocol)")  # fmt: skip
    ap.add_argument("--no-baselines", action="store_true",
                    help="skip the nearest-label copy and the boosted baseline")  # fmt: skip
    args = ap.parse_args(argv)
    files = sorted(args.data.glob("oakland_part*.xyz_label_conf"))
    if not files:
        print(f"no Oakland files in {args.data}: skipped")
        return 0
    by = {f.name.split("_", 1)[1].split(".")[0]: f for f in files}
    tests = [k for k in sorted(by) if k not in (TRAIN, VALID)]
    if args.valid_only:
        tests = []

    import dask
    from distributed import Client, LocalCluster

    from pipeline.config import load_config
    from pipeline.job import run_job, worker_environ
    from pipeline.model.train import train
    from workers.metrics import classification_report

    cfg = load_config(args.config, {"mcrf.class_map": "oakland5", "graph.progress": False})
    cfg = cfg.replace(**{"recording.enabled": False})
    work = args.workdir or Path(tempfile.mkdtemp(prefix="oakland_"))
    work.mkdir(parents=True, exist_ok=True)
    with dask.config.set(worker_environ()):
        cluster = LocalCluster(n_workers=2, threads_per_worker=1, dashboard_address=":0")
    client = Client(cluster)
    res: dict[str, Any] = {"tests": tests, "models": {}}
    try:
        t = time.perf_counter()
        model_path = work / "oakland5.npz"
        model = train([by[TRAIN]], model_path, cfg, client=client, log=lambda m: None)
        res["train"] = {"seconds": time.perf_counter() - t, "info": model.info}
        print(
            f"trained on {TRAIN} in {res['train']['seconds']:.1f} s: {model.info['class_counts']}"
        )
        for kind in args.models:
            c = cfg.replace(**{"mcrf.model_file": str(model_path), "mcrf.model": kind})
            rows = {}
            total = None
            secs = 0.0
            pts = 0
            for name in [VALID, *tests]:
                out = work / f"{kind}_{name}"
                t = time.perf_counter()
                rep = run_job([by[name]], out, c, client=client, log=lambda m: None)
                secs += time.perf_counter() - t if name != VALID else 0.0
                m = rep["metrics"]
                conf = np.asarray(m["confusion"], dtype=np.int64)
                rows[name] = {"oa": m["overall_accuracy"], "miou": m["miou"]}
                if name != VALID:
                    total = conf if total is None else total + conf
                    pts += rep["points_out"]
                shutil.rmtree(out, ignore_errors=True)
            if total is None:  # --valid-only: report the validation block in the test columns
                total = np.asarray(rep["metrics"]["confusion"], dtype=np.int64)
            r = classification_report(total, model.class_map.classes)
            d = r.to_dict()
            res["models"][kind] = {
                "valid": rows[VALID],
                "test": {**{k: v for k, v in d.items() if k != "confusion"}, "iou": list(r.iou)},
                "confusion": total.tolist(),
                "per_block": rows,
                "test_seconds": secs,
                "test_points": pts,
            }
            print(
                f"{kind:9s} valid OA {rows[VALID]['oa']:.4f} mIoU {rows[VALID]['miou']:.4f} | "
                f"test OA {r.overall_accuracy:.4f} mIoU {r.miou:.4f} IoU "
                + ", ".join(
                    f"{n} {v:.3f}"
                    for n, v in zip(r.class_names, r.iou, strict=True)
                    if v is not None
                )
                + f" ({pts / max(secs, 1e-9) / 1e3:.0f} k points/s incl. job overhead)"
            )
        if not args.no_baselines:
            res["models"].update(_baselines(by, tests, model.class_map))
    finally:
        client.close()
        cluster.close()
    lines = [
        "# Oakland 3-D: the classifier on real MLS data",
        "",
        f"Generated by `benchmarks/oakland_eval.py` on {time.strftime('%Y-%m-%d %H:%M')}. Train "
        f"`{TRAIN}`, validate `{VALID}`, test the {len(tests)} other blocks (confusions summed); "
        "class map `oakland5` (SOURCE.md), no colour, default grid and halo.",
        "",
        "| model | valid OA | valid mIoU | test OA | test mIoU | "
        + " | ".join(f"IoU {c}" for c in model.class_map.classes)
        + " | test k points/s |",
        "|---" * (6 + model.class_map.n_classes) + "|",
    ]
    for kind, v in res["models"].items():
        t = v["test"]
        lines.append(
            f"| {kind} | {v['valid']['oa']:.4f} | {v['valid']['miou']:.4f} | "
            f"{t['overall_accuracy']:.4f} | {t['miou']:.4f} | "
            + " | ".join("-" if x is None else f"{x:.3f}" for x in t["iou"])
            + f" | {v['test_points'] / max(v['test_seconds'], 1e-9) / 1e3:.0f} |"
        )
    lines += [
        "",
        "Anchor: a published random-forest result on this split, OA 0.931-0.933, mIoU 0.51-0.54;"
        " the issue's goal: OA >= 0.95, mIoU >= 0.60.",
        "",
        "`nn-copy`: each point takes the label of the nearest training point (the blocks are "
        "in their own local frames, so this is the sanity floor). `hgb`: scikit-learn's "
        "HistGradientBoosting (the bench extra) on the project's per-point features (the "
        "point-level CRF's node features, `workers.mcrf_inputs.point_graph_inputs`), fitted on "
        f"`{TRAIN}` with at most 20 k points per class; no job overhead in its points/s.",
    ]
    args.out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    if args.json:
        args.json.write_text(json.dumps(res, indent=2, default=str))
    if args.workdir is None:
        shutil.rmtree(work, ignore_errors=True)
    return 0


def _read(path: Path) -> tuple[np.ndarray, np.ndarray]:
    a = np.loadtxt(path, usecols=(0, 1, 2, 3))
    return a[:, :3], a[:, 3].astype(np.int64)


def _baselines(by: dict[str, Path], tests: list[str], cmap: Any) -> dict[str, Any]:
    """Nearest-label copy and HistGradientBoosting on per-point features, as rows."""
    from scipy.spatial import cKDTree
    from sklearn.ensemble import HistGradientBoostingClassifier

    from workers.mcrf import MCRFParams
    from workers.mcrf_inputs import point_graph_inputs
    from workers.metrics import classification_report, confusion_matrix

    prm = MCRFParams(neighbours=0)

    def feats(xyz: np.ndarray) -> np.ndarray:
        return point_graph_inputs(xyz, None, nrgb=None, params=prm)[0]

    xyz, code = _read(by[TRAIN])
    y = cmap.index_of(code)
    rng = np.random.default_rng(0)
    take = np.concatenate(
        [
            rng.choice(k, size=min(k.size, 20_000), replace=False)
            for k in (np.flatnonzero(y == c) for c in range(cmap.n_classes))
            if k.size
        ]
    )
    t = time.perf_counter()
    x = feats(xyz)
    clf = HistGradientBoostingClassifier(max_iter=200, early_stopping=False, random_state=0)
    clf.fit(x[take], y[take])
    fit_s = time.perf_counter() - t
    tree = cKDTree(xyz)
    out: dict[str, Any] = {}
    for name in ("nn-copy", "hgb"):
        rows, total, secs, pts = {}, None, 0.0, 0
        for block in [VALID, *tests]:
            bx, bc = _read(by[block])
            truth = cmap.index_of(bc)
            t = time.perf_counter()
            if name == "hgb":
                pred = clf.predict(feats(bx)).astype(np.int64)
            else:
                pred = y[tree.query(bx, k=1)[1]]
            dt = time.perf_counter() - t
            conf = confusion_matrix(truth, pred, cmap.n_classes)
            r = classification_report(conf, cmap.classes)
            rows[block] = {"oa": r.overall_accuracy, "miou": r.miou}
            if block != VALID:
                total = conf if total is None else total + conf
                secs += dt
                pts += bx.shape[0]
        if total is None:  # --valid-only
            total = conf
        r = classification_report(total, cmap.classes)
        d = r.to_dict()
        out[name] = {
            "valid": rows[VALID],
            "test": {**{k: v for k, v in d.items() if k != "confusion"}, "iou": list(r.iou)},
            "confusion": total.tolist(),
            "per_block": rows,
            "test_seconds": secs,
            "test_points": pts,
            **({"fit_seconds": fit_s} if name == "hgb" else {}),
        }
        print(
            f"{name:9s} valid OA {rows[VALID]['oa']:.4f} mIoU {rows[VALID]['miou']:.4f} | "
            f"test OA {r.overall_accuracy:.4f} mIoU {r.miou:.4f}"
        )
    return out


if __name__ == "__main__":
    sys.exit(main())
