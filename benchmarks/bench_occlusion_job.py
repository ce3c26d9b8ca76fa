"""The scans' occlusion removal through the whole job (issue 21 part 1).

Simulates the city block with pedestrians (``--stations`` x ``--scans`` scans,
``--points``), writes its LAS files and manifest, and runs the job twice: with
the manifest (the stage on) and without (off). Prints, from ``points.laz`` read
back, the share of pedestrian points flagged ``moving`` and of static points
flagged, and the classifier's and the planes' figures of both runs.

    PYTHONPATH=. python benchmarks/bench_occlusion_job.py --points 1000000 --json out.json
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import laspy
import numpy as np

from pipeline.config import JobConfig
from pipeline.job import run_job
from pipeline.manifest import load_manifest
from pipeline.sim import SceneConfig, simulate_city_block, write_scans_las
from pipeline.sim.write import write_scans_manifest


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--stations", type=int, default=2)
    ap.add_argument("--scans", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    s = simulate_city_block(
        SceneConfig(pedestrians=True, scans_per_station=a.scans, stations=a.stations,
                    n_points=a.points, seed=a.seed)
    )  # fmt: skip
    ped = (s.classification == 1) & (s.plane_id == -1)
    cfg = JobConfig().replace(**{"graph.progress": False})
    figures: dict = {"points": len(s.xyz), "pedestrian_points": int(ped.sum()),
                     "stations": a.stations, "scans_per_station": a.scans}  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        inputs = write_scans_las(s, d / "input")
        man = load_manifest(write_scans_manifest(s, inputs, d / "input"))
        for mode in ("on", "off"):
            t = time.perf_counter()
            rep = run_job(inputs, d / mode, cfg, manifest=man if mode == "on" else None,
                          log=lambda m: None)  # fmt: skip
            wall = time.perf_counter() - t
            las = laspy.read(d / mode / "points.laz")
            f: dict = {"seconds": round(wall, 2)}
            if mode == "on":
                mv = np.asarray(las.moving) == 1
                f["moving_recall"] = round(float(mv[ped].mean()), 4)
                f["static_flagged"] = round(float(mv[~ped].mean()), 6)
                f["occlusion_seconds"] = rep["occlusion"]["seconds"]
                f["all_points"] = bool(len(las) == len(s.xyz))
            m = rep["metrics"]
            f["overall_accuracy"] = round(m["overall_accuracy"], 4)
            f["miou"] = round(m["miou"], 4)
            f["patches"] = rep["patches"]["patches"]
            f["planes"] = rep["planes"]["planes"]
            f["points_in_planes"] = rep["planes"].get("points_in_planes")
            f["pedestrian_points_in_patches"] = int((np.asarray(las.patch)[ped] >= 0).sum())
            f["pedestrian_points_in_planes"] = int((np.asarray(las.plane)[ped] >= 0).sum())
            figures[mode] = f
    print(json.dumps(figures, indent=2))
    if a.json:
        a.json.write_text(json.dumps(figures, indent=2) + "\n")


if __name__ == "__main__":
    main()
