"""Plane patches and planes on a sparse real aerial scan (issue 19): `autzen_trim.laz`.

    .venv/bin/python benchmarks/bench_sparse_aerial.py [--file PATH] [--png OUT] [--json OUT]

The default job (the packaged colour model, RANSAC patches, the global planes) runs
on PDAL's ``autzen_trim.laz`` (110 k points of 1178 x 563 international feet,
359 x 172 m, about 1.8 points per square metre). The job takes lengths in the
file's units and its defaults are metres, so the benchmark runs on a copy scaled to
metres (``--feet`` runs the file as it is). It runs twice in the same run: with the thesis's supports (one division per search,
the sensor's tolerance: ``support_points = 0``, ``support_levels = 0``,
``support_rough_factor = 0``) and with the defaults (:mod:`workers.patch_support`).

The file's own classes are 1 (unclassified: roofs, trees, the bridge) and 2
(ground). Most ground-level points are class 1 too, so a patch (or a plane) is
counted by its height above the median of the 16 nearest class-2 points: **ground**
below 2 m and within 20 degrees of horizontal, **roof** (or another raised
surface: the footbridge's deck) from 2 m up and within 60 degrees of horizontal,
**other** otherwise. Prints the counts, the super-voxels'
reduction, and writes a top view (``--png``, default
``benchmarks/figures/autzen_planes.png``): points coloured by plane (grey: in no
plane), roof planes in warm colours, ground planes in cool ones.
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

FILE = ROOT.parent / "shared" / "data" / "aerial_lidar_samples" / "autzen_trim.laz"
THESIS = {
    "ransac.support_points": 0,
    "ransac.support_levels": 0,
    "ransac.support_rough_factor": 0.0,
}
FOOT = 0.3048  # metres per international foot (autzen's unit)
ROOF_HEIGHT = 2.0  # metres
GROUND_TILT = 20.0  # degrees from horizontal
ROOF_TILT = 60.0


def kinds(las: Any, inp_class: np.ndarray) -> dict[str, Any]:
    """Ground and roof patches and planes of one job's ``points.laz``."""
    from scipy.spatial import cKDTree

    xyz = np.c_[las.x, las.y, las.z]
    patch = np.asarray(las["patch"], dtype=np.int64)
    plane = np.asarray(las["plane"], dtype=np.int64)
    ground = inp_class == 2
    tree = cKDTree(xyz[ground, :2]) if ground.any() else None

    def kind_of(idx_groups: dict[int, np.ndarray]) -> dict[int, str]:
        out = {}
        for k, idx in idx_groups.items():
            q = xyz[idx] - xyz[idx].mean(axis=0)
            n = np.linalg.eigh(q.T @ q)[1][:, 0] if idx.size >= 3 else np.array([0, 0, 1.0])
            tilt = np.degrees(np.arccos(min(1.0, abs(float(n[2])))))
            if tree is None:
                out[k] = "other"
                continue
            _, nb = tree.query(xyz[idx].mean(axis=0)[:2], k=min(16, int(ground.sum())))
            h = float(xyz[idx, 2].mean() - np.median(xyz[ground][np.atleast_1d(nb), 2]))
            if h < ROOF_HEIGHT:
                out[k] = "ground" if tilt <= GROUND_TILT else "other"
            else:
                out[k] = "roof" if tilt <= ROOF_TILT else "other"
        return out

    def groups(lab: np.ndarray) -> dict[int, np.ndarray]:
        m = lab >= 0
        if not m.any():
            return {}
        o = np.argsort(lab[m], kind="stable")
        idx = np.flatnonzero(m)[o]
        u, start = np.unique(lab[m][o], return_index=True)
        return {int(a): b for a, b in zip(u, np.split(idx, start[1:]), strict=True)}

    pk = kind_of(groups(patch))
    qk = kind_of(groups(plane))
    count = lambda d, k: sum(v == k for v in d.values())  # noqa: E731
    return {
        "patches": len(pk),
        "ground_patches": count(pk, "ground"),
        "roof_patches": count(pk, "roof"),
        "planes": len(qk),
        "ground_planes": count(qk, "ground"),
        "roof_planes": count(qk, "roof"),
        "points_in_patches": round(float(np.mean(patch >= 0)), 4),
        "points_in_planes": round(float(np.mean(plane >= 0)), 4),
        "roof_points_in_roof_planes": int(
            sum(np.count_nonzero(plane == k) for k, v in qk.items() if v == "roof")
        ),
        "_plane_kind": qk,
    }


def draw(las: Any, plane_kind: dict[int, str], path: Path, title: str) -> None:
    """Top view, points coloured by plane (roofs warm, ground cool, none grey)."""
    import cv2

    xyz = np.c_[las.x, las.y, las.z]
    plane = np.asarray(las["plane"], dtype=np.int64)
    W = 1400
    lo, hi = xyz[:, :2].min(axis=0), xyz[:, :2].max(axis=0)
    s = (W - 20) / float(hi[0] - lo[0])
    H = int((hi[1] - lo[1]) * s) + 70
    img = np.full((H, W, 3), 255, np.uint8)
    px = ((xyz[:, 0] - lo[0]) * s + 10).astype(int)
    py = (H - 10 - (xyz[:, 1] - lo[1]) * s).astype(int)
    rng = np.random.default_rng(0)
    col = np.full((xyz.shape[0], 3), 200, np.uint8)
    for k, v in plane_kind.items():
        m = plane == k
        if v == "roof":  # warm (BGR)
            c = (int(rng.integers(0, 90)), int(rng.integers(60, 200)), int(rng.integers(200, 256)))
        elif v == "ground":  # cool
            c = (
                int(rng.integers(150, 256)),
                int(rng.integers(120, 210)),
                int(rng.integers(0, 80)),
            )
        else:
            c = (int(rng.integers(90, 160)),) * 3
        col[m] = c
    order = np.argsort(plane >= 0, kind="stable")  # planes drawn last
    for i in order:
        cv2.circle(img, (int(px[i]), int(py[i])), 1, tuple(int(v) for v in col[i]), -1)
    cv2.putText(img, title, (10, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (0, 0, 0), 2)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), img)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--file", type=Path, default=FILE)
    ap.add_argument(
        "--png", type=Path, default=ROOT / "benchmarks" / "figures" / "autzen_planes.png"
    )
    ap.add_argument("--json", type=Path)
    ap.add_argument("--feet", action="store_true", help="run on the file as it is (feet)")
    args = ap.parse_args(argv)
    if not args.file.is_file():
        print(f"{args.file} is absent: skipped")
        return 0
    import laspy

    from pipeline.config import load_config
    from pipeline.job import run_job

    inp = laspy.read(args.file)
    cls = np.asarray(inp.classification, dtype=np.int64)
    work = Path(tempfile.mkdtemp(prefix="autzen_"))
    res: dict[str, Any] = {}
    src = args.file
    try:
        if not args.feet:  # a copy in metres; the input is never changed
            m = laspy.read(args.file)  # a second copy in memory
            x, y, z = np.asarray(m.x) * FOOT, np.asarray(m.y) * FOOT, np.asarray(m.z) * FOOT
            m.change_scaling(scales=m.header.scales * FOOT, offsets=m.header.offsets * FOOT)
            m.x, m.y, m.z = x, y, z
            src = work / "autzen_trim_metres.laz"
            m.write(src)
        unit = 1.0 if not args.feet else 1.0 / FOOT
        global ROOF_HEIGHT
        ROOF_HEIGHT *= unit
        for name, over in (("thesis", THESIS), ("default", {})):
            cfg = load_config(None, {"graph.progress": False, "recording.enabled": False})
            cfg = cfg.replace(**over)
            out = work / name
            t = time.perf_counter()
            rep = run_job([src], out, cfg, log=lambda m: None)
            secs = time.perf_counter() - t
            las = laspy.read(out / "points.laz")
            if len(las.points) != len(inp.points):
                raise SystemExit(f"{name}: {len(las.points)} points out for {len(inp.points)} in")
            k = kinds(las, cls)
            sv = rep.get("supervoxels", {})
            r = {
                **{a: b for a, b in k.items() if not a.startswith("_")},
                "supervoxels": sv.get("supervoxels"),
                "supervoxel_reduction": sv.get("reduction"),
                "seconds": round(secs, 1),
            }
            res[name] = r
            print(f"{name:8s} {json.dumps(r)}")
            if name == "default":
                draw(
                    las, k["_plane_kind"], args.png,
                    f"autzen_trim.laz: {k['roof_planes']} roof planes, {k['ground_planes']} "
                    f"ground planes ({k['planes']} planes, {k['patches']} patches)",
                )  # fmt: skip
                print(f"wrote {args.png}")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
