"""The global planes on the synthetic city block: modified IGMM against plain IGMM and PCM.

Issue 7's must-show on the demo scene (``simulate_city_block``, 1 M points by
default, the job's default config: 400 x 400 divisions, the mCRF's classes): the
job runs once up to the plane patches, then the same patches are clustered by

* the modified IGMM (the job's default, ``[planes] method = "modified"``),
* the same with the thesis's Gaussian residual (``nu = 0``) and without the
  locality split (``split_gap = 0``),
* the plain IGMM (Rasmussen's, on the patch centres),
* PCM on (normal, d) (the thesis's comparison, eta = 2),

and each is scored against the scene's true planes (a patch's truth is the
majority true plane of its points): the adjusted Rand index, the number of
planes (of at least 3 patches) against the true planes with at least 3
patches, the thesis's two claims (the facade behind ``tree0``,
``building0/face0``, is one plane; the sides of ``polygon0`` are separate
planes) and the seconds.

    python benchmarks/bench_planes_scene.py [--points 1e6] [--json FILE]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import time
from pathlib import Path

import laspy
import numpy as np


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--points", type=float, default=1e6)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)

    from pipeline.config import JobConfig, PlanesConfig
    from pipeline.engine.store import TileStore
    from pipeline.job import run_job
    from pipeline.outputs import read_patches
    from pipeline.planes import cluster_patches
    from pipeline.report.evaluate import patch_truth, plane_evaluation
    from pipeline.sim import SceneConfig, simulate_city_block, write_scans_las

    scan = simulate_city_block(SceneConfig(n_points=int(args.points), seed=args.seed))
    names = {p.plane_id: p.name for p in scan.planes}
    with tempfile.TemporaryDirectory() as tmp:
        inputs = write_scans_las(scan, Path(tmp) / "input")
        cfg = JobConfig().replace(**{"graph.progress": False, "planes.enabled": False})
        t = time.perf_counter()
        run_job(inputs, Path(tmp) / "out", cfg, log=lambda m: None)
        t_job = time.perf_counter() - t
        store = TileStore.open(Path(tmp) / "out" / "tiles.zarr")
        patches = read_patches(store)
        assert patches is not None
        las = laspy.read(Path(tmp) / "out" / "points.laz")
        truth = patch_truth(np.asarray(las["patch"]), np.asarray(las["plane_id"]), patches["id"])
    print(
        f"scene: {len(scan.xyz):,} points, job up to the patches {t_job:.1f} s; "
        f"{patches['id'].size:,} patches"
    )
    occluded = [k for k, v in names.items() if v == "building0/face0"]
    sides = [k for k, v in names.items() if v.startswith("polygon0/face")]

    base = PlanesConfig()
    runs = {
        "modified IGMM (default)": base,
        "modified IGMM, Gaussian (nu 0)": PlanesConfig.from_dict({"nu": 0.0}),
        "modified IGMM, no split (split_gap 0)": PlanesConfig.from_dict({"split_gap": 0.0}),
        "modified IGMM, no bound (max_rms 0)": PlanesConfig.from_dict({"max_rms": 0.0}),
        "plain IGMM": dataclasses.replace(base, method="plain"),
        "PCM (eta 2)": dataclasses.replace(base, method="pcm"),
    }
    results = {}
    print("| method | seconds | planes (>= 3 patches) | true planes | ARI | ARI without ground | "
          "building0/face0 one plane | polygon0 sides apart |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|")
    for name, pc in runs.items():
        t = time.perf_counter()
        res = cluster_patches(patches, pc, seed=args.seed)
        secs = time.perf_counter() - t
        plane = np.asarray(res["patch_plane"])
        ev = plane_evaluation(plane, truth)
        # the ground is most of the patches: the index over the other planes' patches too
        ev["ari_without_ground"] = plane_evaluation(plane[truth != 0], truth[truth != 0])["ari"]
        # claim 1: the occluded facade's patches are (mostly) one plane
        m = truth == occluded[0]
        u, c = np.unique(plane[m], return_counts=True)
        one = bool(u[c.argmax()] >= 0 and c.max() >= 0.9 * m.sum())
        # claim 2: every side of the polygon has its own majority plane
        major = []
        for s in sides:
            ms = truth == s
            if ms.sum() >= 5:
                u, c = np.unique(plane[ms], return_counts=True)
                major.append(int(u[c.argmax()]))
        apart = len(major) > 0 and len(set(major)) == len(major) and min(major) >= 0
        results[name] = {**ev, "seconds": secs, "occluded_one_plane": one,
                         "polygon_sides": len(major), "polygon_sides_apart": apart}  # fmt: skip
        print(
            f"| {name} | {secs:.1f} | {ev['planes']} | {ev['true_planes']} | {ev['ari']:.4f} | "
            f"{ev['ari_without_ground']:.4f} | "
            f"{'yes' if one else 'no'} | {'yes' if apart else 'no'} ({len(set(major))} planes "
            f"for {len(major)} sides) |"
        )
    d = results["modified IGMM (default)"]
    ok = (
        0.9 <= d["plane_count_ratio"] <= 1.1
        and d["ari"] >= 0.9
        and d["occluded_one_plane"]
        and d["polygon_sides_apart"]
    )
    beats = all(
        d["ari"] >= r["ari"] and abs(d["plane_count_ratio"] - 1) <= abs(r["plane_count_ratio"] - 1)
        for k, r in results.items()
        if k in ("plain IGMM", "PCM (eta 2)")
    )
    print(
        f"goals: count within 10 %, ARI >= 0.9, both claims -> {'PASS' if ok else 'FAIL'}; "
        f"modified beats plain IGMM and PCM in ARI and count -> {'PASS' if beats else 'FAIL'}"
    )
    if args.json:
        args.json.write_text(json.dumps({"points": len(scan.xyz), "runs": results}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
