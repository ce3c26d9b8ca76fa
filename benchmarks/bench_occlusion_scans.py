"""Moving points from repeated scans (thesis 2.2, issue 21): speed, memory and accuracy.

**Speed.** Two scans of N points each (default 5 M) from one station: a street
canyon (two facades, the ground, a far end) ray-cast on a full-turn angular grid
with 1 cm range noise, the first scan with 60 passers-by (boxes 0.5 x 0.5 x
1.7 m in front of the facades). Timed in the same run:

* ``moving_points`` with the step given and with the step estimated;
* the baseline: a plain ``scipy.spatial.cKDTree`` nearest-neighbour pass over the
  same points (the tree of each scan built and queried with the other's points),
  the usual start of a point-to-point change detection.

Memory: the peak of the numpy allocations (``tracemalloc``) during
``moving_points``, at two chunk sizes, against the input's size.

**Accuracy.** The simulator's city block with pedestrians
(``pipeline.sim.simulate_city_block``): the share of pedestrian points (class 1,
plane -1) flagged moving and of static points flagged, for 2 .. 4 stations and 2
or 3 scans per station.

    PYTHONPATH=. python benchmarks/bench_occlusion_scans.py [--points N] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks._common import code_version
from pipeline.sim import SceneConfig, simulate_city_block
from workers.occlusion_scans import ScanOcclusionParams, moving_points


def canyon(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Two scans of a street canyon, about ``n`` points each; (xyz, scan, truth, step deg)."""
    rng = np.random.default_rng(seed)
    o = np.array([0.0, 0.0, 1.7])
    el0, el1 = np.radians(-40.0), np.radians(50.0)
    step = np.sqrt((el1 - el0) * 2 * np.pi / (n / 0.97))  # about 97 % of the rays return
    n_az = round(2 * np.pi / step)
    d_az = 2 * np.pi / n_az
    el = np.arange(el0 + step / 2, el1, step)
    az = np.arange(n_az) * d_az
    E, A = np.meshgrid(el, az, indexing="ij")
    d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
    del E, A
    with np.errstate(divide="ignore"):
        t_ground = np.where(d[:, 2] < 0, -o[2] / d[:, 2], np.inf)
        t_wall = np.where(np.abs(d[:, 1]) > 0, 8.0 / np.abs(d[:, 1]), np.inf)  # y = +-8
        t_end = np.where(np.abs(d[:, 0]) > 0, 80.0 / np.abs(d[:, 0]), np.inf)  # x = +-80
    t = np.minimum(np.minimum(t_ground, t_wall), t_end)
    wall = t == t_wall
    t = np.where(wall & (o[2] + t * d[:, 2] > 18.0), np.inf, t)  # sky above the roofs
    keep = np.isfinite(t)
    d, t = d[keep], t[keep]
    scans = []
    truth = np.zeros(2 * len(t), dtype=bool)
    for s in range(2):
        tt = t + rng.normal(0.0, 0.01, t.size)
        if s == 0:  # passers-by: boxes on the sidewalks
            for _ in range(60):
                cx, cy = rng.uniform(-60, 60), rng.choice([-1, 1]) * rng.uniform(5.0, 7.0)
                with np.errstate(divide="ignore", invalid="ignore"):
                    tb = (cy - 0.25 * np.sign(cy) - o[1]) / d[:, 1]
                    p = o + tb[:, None] * d
                m = (
                    (tb > 0) & (tb < tt) & (np.abs(p[:, 0] - cx) < 0.25)
                    & (p[:, 2] > 0.15) & (p[:, 2] < 1.7)
                )  # fmt: skip
                tt = np.where(m, tb, tt)
                truth[: len(t)] |= m
        scans.append(o + tt[:, None] * d)
    xyz = np.concatenate(scans)
    return xyz, np.repeat([0, 1], len(t)), truth, float(np.degrees(step))


def _time(f, repeat: int = 1) -> tuple[float, object]:
    best, out = np.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = f()
        best = min(best, time.perf_counter() - t0)
    return best, out


def speed(n: int) -> dict:
    xyz, scan, truth, step = canyon(n)
    st, ids = np.array([[0.0, 0.0, 1.7]] * 2), np.array([0, 0])
    given = ScanOcclusionParams(angular_step=(step, step))
    t_given, mv = _time(lambda: moving_points(xyz, scan, st, ids, params=given), 2)
    t_est, mv2 = _time(lambda: moving_points(xyz, scan, st, ids), 1)
    a, b = xyz[scan == 0], xyz[scan == 1]

    def kd():
        cKDTree(b).query(a, k=1)
        cKDTree(a).query(b, k=1)

    t_kd, _ = _time(kd, 1)
    mem = {}
    for chunk in (250_000, 1_000_000):
        tracemalloc.start()
        moving_points(xyz, scan, st, ids, params=ScanOcclusionParams(
            angular_step=(step, step), chunk_points=chunk))  # fmt: skip
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        mem[chunk] = peak
    total = len(xyz)
    return {
        "points": total,
        "step_deg": step,
        "moving_s_step_given": t_given,
        "moving_s_step_estimated": t_est,
        "kdtree_nn_s": t_kd,
        "points_per_s_step_given": total / t_given,
        "points_per_s_step_estimated": total / t_est,
        "points_per_s_kdtree": total / t_kd,
        "speed_up_vs_kdtree": t_kd / t_given,
        "input_MB": xyz.nbytes / 1e6,
        "peak_MB_by_chunk": {str(k): v / 1e6 for k, v in mem.items()},
        "recall": float(mv[truth].mean()),
        "static_flagged": float(mv[~truth].mean()),
        "same_with_estimated_step": bool(np.array_equal(mv, mv2)),
    }


def accuracy(n: int) -> list[dict]:
    rows = []
    for stations in (2, 3, 4):
        for T in (2, 3):
            s = simulate_city_block(
                SceneConfig(pedestrians=True, scans_per_station=T, stations=stations, n_points=n)
            )
            stx = s.station_positions[s.scan_station]
            ped = (s.classification == 1) & (s.plane_id == -1)
            row = {"stations": stations, "scans_per_station": T, "points": len(s.xyz),
                   "pedestrian_points": int(ped.sum())}  # fmt: skip
            for name, p in (
                ("thesis_rule", ScanOcclusionParams(other_stations=False)),
                ("with_other_stations", ScanOcclusionParams()),
            ):
                t0 = time.perf_counter()
                mv = moving_points(s.xyz, s.scan, stx, s.scan_station, params=p)
                row[name] = {
                    "recall": float(mv[ped].mean()),
                    "static_flagged": float(mv[~ped].mean()),
                    "seconds": time.perf_counter() - t0,
                }
            rows.append(row)
            print(json.dumps(row))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=5_000_000, help="points per scan (speed)")
    ap.add_argument("--sim-points", type=int, default=1_000_000, help="simulator points")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    out = {"speed": speed(args.points)}
    print(json.dumps(out["speed"], indent=1))
    out["accuracy"] = accuracy(args.sim_points)
    out["code"] = code_version(["workers/occlusion_scans.py"])
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
