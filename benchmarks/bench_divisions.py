"""The thesis's division sweep (issue 22 item 6): time and accuracy per grid, with and without the halo.

    PYTHONPATH=$PWD .venv/bin/python benchmarks/bench_divisions.py
        [--grids 400 200 100 1] [--halos default 0] [--scene demo | --scene seed:201]
        [--points 1000000] [--block B] [--timeout 1800] [--workdir DIR] [--json OUT] [--keep]

Thesis 5.5.2, "Data set 3": one scan of 1,009,942 points took about 17 h to label
undivided, 5.8 h at 100x100 divisions, 5.1 h at 200x200 and 1.6 h at 400x400; the
accuracy dropped from 0.853 (undivided) to 0.795 (400x400), every division
processed alone. This script reruns that sweep on a scan of the same size through
the whole service: ``urbanmodel run INPUTS --out DIR --grid N --halo M
--no-recording --no-progress`` in a fresh process per setting (the machine's 2
local workers, every stage on: ingest, super-voxels, features, the mCRF with its
refinement, RANSAC per division, the global planes, the outputs), for every
``--grids`` N and every ``--halos`` M (``default`` = ``[grid] halo`` of the
configuration, 2 m; ``0`` = the thesis's setting, each block alone). The grid 1
job has one division and one block, with no neighbours for a halo to bring in:
it is the same job whatever the halo and runs once. A job that does not finish
within ``--timeout`` seconds is killed (its whole process group) and reported as
such, as is a job that fails; neither stops the sweep. ``--block B`` fixes the
block side at B divisions for the grids above 1 (``urbanmodel run --block``)
instead of the auto plan, so that the classifier too sees small pieces, as the
thesis's divisions were classified alone.

The scene (``--scene``):

* ``demo`` (default): the demo's fixed layout, 1,001,153 points from 4 stations
  (``SceneConfig(n_points=1_000_000, stations=4, seed=0)``), cached as
  ``/work/e2e/demo/scan_00*.las`` by ``bench_e2e.py`` (simulated into
  ``--workdir`` when that cache is absent);
* ``seed:N``: the scene :func:`pipeline.sim.draw_scene` draws from validation seed N
  (200-299 only: the test seeds 301+ are scored once per released model, the
  training seeds are the model's own), as ``bench_generalise.py`` draws it
  (training ranges, its origin slot after the training scenes), with
  ``--points`` points (default 1 M, the thesis's scan size; 0 = the drawn count).

Per setting the table gives the process's wall seconds, their ratio to the
400x400 run of the same halo in the same run (the machine is shared: only those
ratios compare), the block graph's seconds, the RANSAC task seconds, the blocks
(the grid changes the auto block plan, ``[grid] block_points``), the patches and
planes, OA and mIoU of the job's own evaluation (``report.json`` ``metrics``:
the labels against the LAS classification, the thesis's five classes), the load
average over the run, and the thesis's hours, ratio and accuracy beside them.
Every accuracy figure is printed beside the **nearest-neighbour label copy**
(each point takes the label of the nearest point of the packaged model's
training scenes, seeds 101-104, ``bench_generalise.nn_copy``): it does not
depend on the grid and is the same for every row. Exit code 0 as long as it runs.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchmarks._common import code_version  # noqa: E402
from benchmarks.bench_generalise import (  # noqa: E402
    TRAIN_SEEDS,
    _confusion,
    _scores,
    _truth,
    nn_copy,
    scene,
)

PY = sys.executable
DEMO_CACHE = Path("/work/e2e/demo")
# thesis 5.5.2, data set 3: hours per setting (None: undivided) and the two accuracies given
THESIS_HOURS = {None: 17.0, 100: 5.8, 200: 5.1, 400: 1.6}
THESIS_ACCURACY = {None: 0.853, 400: 0.795}
THESIS_POINTS = 1_009_942


def demo_scene(work: Path) -> dict[str, Any]:
    """The demo's fixed layout (1 M points, 4 stations): LAS files and local points."""
    import laspy

    files = sorted(DEMO_CACHE.glob("scan_00*.las"))
    if not files:
        folder = work / "demo"
        files = sorted(folder.glob("scan_*.las"))
        if not files:
            from pipeline.sim import SceneConfig, simulate_city_block, write_scans_las

            folder.mkdir(parents=True, exist_ok=True)
            sc = SceneConfig(n_points=1_000_000, stations=4, seed=0)
            write_scans_las(simulate_city_block(sc), folder)
            files = sorted(folder.glob("scan_*.las"))
    xyz, cls = [], []
    for f in files:
        las = laspy.read(f)
        xyz.append(np.column_stack([las.x, las.y, las.z]))
        cls.append(np.asarray(las.classification))
    # the demo's origin is (0, 0, 0): its frame is the local one
    return {"name": "demo", "files": files, "xyz": np.concatenate(xyz),
            "classification": np.concatenate(cls)}  # fmt: skip


def pick_scene(spec: str, work: Path, n: int) -> dict[str, Any]:
    if spec == "demo":
        return demo_scene(work)
    kind, _, seed = spec.partition(":")
    if kind != "seed" or not seed.isdigit():
        raise SystemExit(f"--scene {spec!r}: valid: demo or seed:N (N a validation seed 200-299)")
    s = int(seed)
    if not 200 <= s <= 299:
        raise SystemExit(
            f"--scene seed:{s}: only validation seeds 200-299 (test seeds 301+ are scored once "
            "per released model; 101-199 are training seeds)"
        )
    sc = scene(s, "training", work, len(TRAIN_SEEDS), n or None)
    sc["name"] = f"seed:{s}" + (f" ({n} points)" if n else "")
    return sc


def run_setting(
    files: list[Path], out: Path, grid: int, halo: float | None, timeout: float, block: int = 0
) -> dict[str, Any]:
    """One job in a fresh process (its own session, so a timeout kills its workers too)."""
    shutil.rmtree(out, ignore_errors=True)
    cmd = [PY, "-m", "pipeline.cli", "run", *map(str, files), "--out", str(out),
           "--grid", str(grid), "--no-recording", "--no-progress"]  # fmt: skip
    if halo is not None:
        cmd += ["--halo", repr(halo)]
    if block and grid > 1:
        cmd += ["--block", str(block)]
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    load0 = os.getloadavg()[0]
    res: dict[str, Any] = {"grid": grid, "halo": halo, "cmd": " ".join(cmd[1:])}
    with tempfile.TemporaryFile() as fe:
        t = time.perf_counter()
        p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=fe, env=env,
                             cwd=str(ROOT), start_new_session=True)  # fmt: skip
        try:
            rc = p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGTERM)
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
            rc = None
        wall = time.perf_counter() - t
        fe.seek(0)
        err = fe.read().decode(errors="replace")
    res.update(wall_s=round(wall, 2), load_start=round(load0, 2),
               load_end=round(os.getloadavg()[0], 2))  # fmt: skip
    if rc is None:
        res["status"] = f"timeout (killed after {timeout:.0f} s)"
        res["stderr_tail"] = err[-1500:]
        return res
    if rc != 0 or not (out / "report.json").is_file():
        res["status"] = f"failed (exit {rc})"
        res["stderr_tail"] = err[-3000:]
        return res
    rep = json.loads((out / "report.json").read_text())
    m = rep.get("metrics", {})
    tm = rep.get("timings", {})
    st = rep.get("stages", {})
    res.update(
        status="ok",
        points=rep.get("points_in"),
        job_s=tm.get("total"),
        graph_s=tm.get("graph"),
        planes_s=tm.get("planes"),
        timings=tm,
        stage_seconds={
            k: v.get("seconds_this_run")
            for k, v in st.items()
            if isinstance(v, dict) and "seconds_this_run" in v
        },
        grid_plan=rep.get("grid"),
        blocks=rep.get("grid", {}).get("n_blocks"),
        block_side=rep.get("grid", {}).get("bx"),
        halo_points=rep.get("blocks", {}).get("halo_points_run"),
        largest_block=max(
            (b.get("points", 0) for b in rep.get("block_stats", {}).values()), default=None
        ),
        patches=rep.get("patches", {}).get("patches"),
        planes=rep.get("planes", {}).get("planes"),
        supervoxels=rep.get("supervoxels", {}).get("supervoxels"),
        peak_memory_mb=rep.get("peak_memory_mb"),
        oa=m.get("overall_accuracy"),
        miou=m.get("miou"),
        per_class=m.get("per_class"),
        confusion=m.get("confusion"),
    )
    return res


def _f(v: Any, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--grids", type=int, nargs="+", default=[400, 200, 100, 1])
    ap.add_argument("--halos", nargs="+", default=["default", "0"],
                    help="'default' ([grid] halo) or metres")  # fmt: skip
    ap.add_argument("--scene", default="demo", help="demo or seed:N (validation 200-299)")
    ap.add_argument("--points", type=int, default=1_000_000,
                    help="points of a seed:N scene (0: drawn)")  # fmt: skip
    ap.add_argument("--block", type=int, default=0,
                    help="block side in divisions for grids > 1 (0: the auto plan)")  # fmt: skip
    ap.add_argument("--timeout", type=float, default=1800.0, help="seconds per job")
    ap.add_argument("--workdir", type=Path, default=Path("/work/e2e/divsweep"))
    ap.add_argument("--json", type=Path)
    ap.add_argument("--keep", action="store_true", help="keep the jobs' outputs")
    args = ap.parse_args(argv)
    halos: list[float | None] = [None if h == "default" else float(h) for h in args.halos]
    work = args.workdir
    work.mkdir(parents=True, exist_ok=True)

    from pipeline.config import JobConfig

    default_halo = JobConfig().grid.halo
    t0 = time.perf_counter()
    sc = pick_scene(args.scene, work, args.points)
    n = int(sc["xyz"].shape[0])
    train = [scene(sd, "training", work, i, None) for i, sd in enumerate(TRAIN_SEEDS)]
    truth = _truth(sc)
    nn = _scores(_confusion(truth, nn_copy(train, sc)))
    print(
        f"scene {sc['name']}: {n:,} points in {len(sc['files'])} file(s) (thesis: "
        f"{THESIS_POINTS:,}); nearest-label copy from training seeds {list(TRAIN_SEEDS)} "
        f"({sum(s['xyz'].shape[0] for s in train):,} points): OA {nn['oa']:.4f}, mIoU "
        f"{nn['miou']:.4f}; {time.perf_counter() - t0:.0f} s to load or simulate",
        flush=True,
    )
    res: dict[str, Any] = {
        "code": code_version(["benchmarks/bench_divisions.py"]),
        "scene": sc["name"],
        "points": n,
        "files": [str(f) for f in sc["files"]],
        "default_halo": default_halo,
        "nn_copy": nn,
        "timeout_s": args.timeout,
        "block": args.block,
        "cpus": os.cpu_count(),
        "runs": [],
    }
    tag = args.scene.replace(":", "_")
    done_grid1: dict[str, Any] | None = None
    for halo in halos:
        for g in args.grids:
            if g == 1 and done_grid1 is not None:  # one block, no neighbours: the same job
                r = {**done_grid1, "halo": halo, "same_as_halo": done_grid1["halo"]}
                res["runs"].append(r)
                continue
            name = f"{tag}_g{g}_h" + ("default" if halo is None else f"{halo:g}")
            name += f"_b{args.block}" if args.block and g > 1 else ""
            print(f"grid {g} x {g}, halo {default_halo if halo is None else halo:g} m ...",
                  end=" ", flush=True)  # fmt: skip
            r = run_setting(sc["files"], work / f"out_{name}", g, halo, args.timeout, args.block)
            print(
                f"{r['status']}: {r['wall_s']:.1f} s, load {r['load_start']:.1f} -> "
                f"{r['load_end']:.1f}"
                + (f", {r['blocks']} blocks, OA {r['oa']:.4f}" if r["status"] == "ok" else ""),
                flush=True,
            )
            if r["status"] != "ok":
                print("   " + r.get("stderr_tail", "")[-600:].replace("\n", "\n   "))
            res["runs"].append(r)
            if g == 1:
                done_grid1 = r
            if not args.keep:
                shutil.rmtree(work / f"out_{name}", ignore_errors=True)

    ref = {
        r["halo"]: r["wall_s"]
        for r in res["runs"]
        if r["grid"] == 400 and r["status"] == "ok" and "same_as_halo" not in r
    }
    print()
    print(
        f"scene {sc['name']}, {n:,} points; nearest-label copy OA {nn['oa']:.4f} / mIoU "
        f"{nn['miou']:.4f} (every row)"
    )
    print(
        "| grid | halo (m) | status | wall (s) | / 400x400 | graph (s) | RANSAC task s | "
        "planes task (s) | blocks (side) | patches | planes | OA | mIoU | trunk IoU | "
        "nn-copy OA / mIoU | load | thesis h | thesis / 400x400 | thesis accuracy |"
    )
    print("|---" * 19 + "|")
    for r in res["runs"]:
        g = r["grid"]
        h = default_halo if r["halo"] is None else r["halo"]
        key = None if g == 1 else g
        th = THESIS_HOURS.get(key)
        ta = THESIS_ACCURACY.get(key)
        base = ref.get(r["halo"])
        ok = r["status"] == "ok"
        ratio = r["wall_s"] / base if ok and base else None
        r["ratio_to_400"] = None if ratio is None else round(ratio, 3)
        trunk = ((r.get("per_class") or {}).get("trunk") or {}).get("iou")
        gname = "1 (undivided)" if g == 1 else f"{g} x {g}"
        status = r["status"] + (" (same job as above)" if "same_as_halo" in r else "")
        print(
            f"| {gname} | {h:g} | {status} | {_f(r['wall_s'], '.1f')} | {_f(ratio, '.2f')} | "
            f"{_f(r.get('graph_s'), '.1f')} | {_f(r.get('stage_seconds', {}).get('ransac'), '.1f')} | "
            f"{_f(r.get('planes_s'), '.1f')} | "
            f"{_f(r.get('blocks'), 'd')} ({_f(r.get('block_side'), 'd')}) | "
            f"{_f(r.get('patches'), ',')} | {_f(r.get('planes'), 'd')} | "
            f"{_f(r.get('oa'), '.4f')} | {_f(r.get('miou'), '.4f')} | {_f(trunk, '.3f')} | "
            f"{nn['oa']:.4f} / {nn['miou']:.4f} | {r['load_start']:.1f}-{r['load_end']:.1f} | "
            f"{_f(th, '.1f')} | {_f(None if th is None else th / THESIS_HOURS[400], '.2f')} | "
            f"{_f(ta, '.3f')} |"
        )
    if args.json:
        args.json.write_text(json.dumps(res, indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
