"""Plane patches and global planes on rough ground (issue 19): the supports against the thesis.

    .venv/bin/python benchmarks/bench_rough_ground.py [--scenes demo:0.03 201 202]
        [--points N] [--configs thesis default] [--json OUT] [--workdir DIR]

Each scene is simulated (``demo:G`` = the demo's fixed layout with grass
``G`` metres rough; an integer = ``pipeline.sim.draw_scene(seed)``, validation
seeds 201-299 by the protocol, whose grass is drawn 1-4 cm rough; ``seed:G`` =
the same with grass ``G`` metres rough, 0 = flat) and the whole
job runs on it (the packaged classifier, RANSAC patches, the global planes) once
per config of ``--configs``:

* ``thesis``: one division per search and the sensor's tolerance
  (``support_points = 0``, ``support_levels = 0``, ``support_rough_factor = 0``);
* ``default``: the supports of :mod:`workers.patch_support` (the defaults).

Scored from ``points.laz`` against the simulator's true planes (``plane_id``):

* **coverage**: the share of each true plane's points (planes of >= 200 points)
  that lie in a patch; the ground's, the lowest, and how many planes reach 80 %;
* **normal error**: the angle between a patch's normal and its true plane's (its
  points' majority plane), median over the patches, per patch class;
* **patches per class** (LAS codes of the classifier's labels);
* **ARI of the global planes over all planar points** (points of a true plane; a
  point in no plane is a cluster of its own), with and without the ground;
* the job's seconds (the same machine, the same run).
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

CONFIGS: dict[str, dict[str, Any]] = {
    "thesis": {
        "ransac.support_points": 0,
        "ransac.support_levels": 0,
        "ransac.support_rough_factor": 0.0,
    },
    "default": {},
}
MIN_PLANE_POINTS = 200


def _scene(spec: str, points: int | None) -> Any:
    from pipeline.sim import SceneConfig, draw_scene

    if spec.startswith("demo"):
        g = float(spec.split(":", 1)[1]) if ":" in spec else 0.0
        kw: dict[str, Any] = {"grass_roughness": g}
        if points:
            kw["n_points"] = points
        return SceneConfig(**kw)
    fixed: dict[str, Any] = {"n_points": points} if points else {}
    seed, _, grass = spec.partition(":")
    if grass:
        fixed["grass_roughness"] = float(grass)
    return draw_scene(int(seed), **fixed)


def score(las: Any, planes: Any) -> dict[str, Any]:
    """The module's figures from one job's ``points.laz`` and the true plane table."""
    from workers.metrics import adjusted_rand_index

    truth = np.asarray(las["plane_id"], dtype=np.int64)
    patch = np.asarray(las["patch"], dtype=np.int64)
    plane = np.asarray(las["plane"], dtype=np.int64)
    cls = np.asarray(las.classification, dtype=np.int64)
    xyz = np.c_[las.x, las.y, las.z]
    normals = {p.plane_id: np.asarray(p.normal) for p in planes}
    names = {p.plane_id: p.name for p in planes}
    # coverage per true plane
    ids, cnt = np.unique(truth[truth >= 0], return_counts=True)
    big = ids[cnt >= MIN_PLANE_POINTS]
    cov = {int(i): float(np.mean(patch[truth == i] >= 0)) for i in big}
    ground = [i for i in big if names[int(i)] == "ground"]
    # patches: majority true plane, class, normal from their inliers
    m = patch >= 0
    up, inv = np.unique(patch[m], return_inverse=True)
    inv = inv.reshape(-1)
    errs: dict[int, list[float]] = {}
    per_class: dict[int, int] = {}
    pts, tr, cl = xyz[m], truth[m], cls[m]
    order = np.argsort(inv, kind="stable")
    bounds = np.r_[0, np.cumsum(np.bincount(inv, minlength=up.size))]
    all_err = []
    for k in range(up.size):
        sl = order[bounds[k] : bounds[k + 1]]
        c = int(np.bincount(cl[sl]).argmax())
        per_class[c] = per_class.get(c, 0) + 1
        t = tr[sl]
        t = t[t >= 0]
        if t.size == 0 or sl.size < 3:
            continue
        tp = int(np.bincount(t).argmax())
        q = pts[sl] - pts[sl].mean(axis=0)
        n = np.linalg.eigh(q.T @ q)[1][:, 0]
        e = float(np.degrees(np.arccos(min(1.0, abs(float(n @ normals[tp]))))))
        errs.setdefault(c, []).append(e)
        all_err.append(e)
    # ARI over the planar points
    has = truth >= 0
    pred = np.where(plane >= 0, plane, -10 - np.arange(plane.size))
    ari = adjusted_rand_index(truth[has], pred[has])
    g_ids = np.asarray(ground, dtype=np.int64)
    ng = has & ~np.isin(truth, g_ids)
    ari_ng = adjusted_rand_index(truth[ng], pred[ng])
    return {
        "planes_scored": len(cov),
        "coverage_ground": [round(cov[int(i)], 4) for i in ground],
        "coverage_min": round(min(cov.values()), 4) if cov else None,
        "coverage_min_plane": names[min(cov, key=cov.__getitem__)] if cov else None,
        "planes_at_80": int(sum(v >= 0.8 for v in cov.values())),
        "coverage_points": round(float(np.mean(patch[has] >= 0)), 4),
        "normal_error_median": round(float(np.median(all_err)), 3) if all_err else None,
        "normal_error_median_by_class": {
            str(c): round(float(np.median(v)), 3) for c, v in sorted(errs.items())
        },
        "patches": int(up.size),
        "patches_by_class": {str(c): n for c, n in sorted(per_class.items())},
        "planes": int(np.unique(plane[plane >= 0]).size),
        "ari": round(float(ari), 4),
        "ari_without_ground": round(float(ari_ng), 4),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", nargs="+", default=["demo:0.03", "201", "202"])
    ap.add_argument("--points", type=int, help="points per scene (default: the scene's own)")
    ap.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    ap.add_argument("--workdir", type=Path)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--keep", action="store_true", help="keep the job outputs (in --workdir)")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=JSON",
                    help="overrides of the default config, e.g. ransac.support_rough_factor=2.5")  # fmt: skip
    args = ap.parse_args(argv)

    import dask
    import laspy
    from distributed import Client, LocalCluster

    from pipeline.config import load_config
    from pipeline.job import run_job, worker_environ
    from pipeline.sim import simulate_city_block, write_scans_las

    work = args.workdir or Path(tempfile.mkdtemp(prefix="rough_"))
    work.mkdir(parents=True, exist_ok=True)
    with dask.config.set(worker_environ()):
        cluster = LocalCluster(n_workers=2, threads_per_worker=1, dashboard_address=":0")
    client = Client(cluster)
    results: dict[str, Any] = {}
    try:
        for spec in args.scenes:
            sc = _scene(spec, args.points)
            scan = simulate_city_block(sc)
            inputs = write_scans_las(scan, work / f"in_{spec.replace(':', '_')}")
            print(
                f"scene {spec}: {len(scan.xyz):,} points, grass {sc.grass_roughness * 100:.1f} cm"
                f" rough, range noise {sc.range_noise * 1000:.0f} mm"
            )
            for name in args.configs:
                cfg = load_config(None, {"graph.progress": False, "recording.enabled": False})
                cfg = cfg.replace(**CONFIGS[name])
                if name == "default" and args.set:
                    cfg = cfg.replace(
                        **{k: json.loads(v) for k, v in (a.split("=", 1) for a in args.set)}
                    )
                out = work / f"out_{spec.replace(':', '_')}_{name}"
                shutil.rmtree(out, ignore_errors=True)
                t = time.perf_counter()
                run_job(inputs, out, cfg, client=client, log=lambda m: None)
                secs = time.perf_counter() - t
                r = score(laspy.read(out / "points.laz"), scan.planes)
                r["seconds"] = round(secs, 1)
                results[f"{spec}/{name}"] = r
                print(f"  {name:8s} {json.dumps(r)}")
                if not args.keep:
                    shutil.rmtree(out, ignore_errors=True)
    finally:
        client.close()
        cluster.close()
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    if args.workdir is None:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
