"""Colour mapping from calibrated photos through the job (issue 21 part 3).

One simulated city block (2 stations x 2 scans, pedestrians) is run several times:

* ``input rgb``: the scans with their own RGB (the packaged colour model);
* ``no rgb``: the scans without RGB and without photos (the geometry model);
* ``photos fill F, colour model``: the scans without RGB, with 4 photos per
  station ray-cast from the block's static surfaces
  (:mod:`pipeline.sim.city_photos`): the colour model on the mapped colour
  (``min_coverage = 0``), the points no photo sees filled from the coloured
  points within ``fill_radius = F`` metres (0: left 0), one run per ``--fills``;
* ``photos, defaults``: the same with the default parameters (fill 2 m; the
  geometry model when fewer than 95 % of the static points are coloured).

The block is the fixed layout, or with ``--layout-seed S`` the drawn scene of
seed S (:func:`pipeline.sim.draw_scene`; seeds 201-299 are validation, 301+
test, the packaged models were trained on 101-104). Printed beside every
accuracy: the nearest-neighbour label copy (each point takes the label of the
nearest point of the training scenes 101-104, local frames; drawn layouts only).

Printed: the classifier's OA / mIoU of each, the colour stage's seconds and share
of the job, the coloured / unseen / filled shares and the colour error of the
mapped and of the filled points against the surfaces' true colours (8-bit
levels). ``--json FILE`` writes the figures.

    PYTHONPATH=. .venv/bin/python benchmarks/bench_colour_job.py --points 200000 \
        --layout-seed 201 --fills 0,1
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import cv2
import laspy
import numpy as np

from pipeline.config import JobConfig
from pipeline.job import run_job
from pipeline.manifest import load_manifest
from pipeline.model.classmaps import load_class_map
from pipeline.sim import SceneConfig, draw_scene, simulate_city_block, write_scans_las
from pipeline.sim.city_photos import (
    render_city_photo,
    station_cameras,
    surface_colours,
)
from pipeline.sim.write import write_scans_manifest


def _toml_camera(cam) -> str:
    rows = ", ".join("[" + ", ".join(repr(x) for x in r) + "]" for r in cam.R)
    keys = ("width", "height", "fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
    lines = [f"{k} = {getattr(cam, k)!r}" for k in keys]
    return "\n".join([*lines, f"R = [{rows}]", f"t = [{', '.join(repr(x) for x in cam.t)}]", ""])


TRAIN_SEEDS = (101, 102, 103, 104)  # the packaged models' training scenes


def _scores(truth: np.ndarray, pred: np.ndarray, n: int) -> tuple[float, float]:
    """OA and mIoU over the points whose truth is mapped (as the job scores)."""
    ok = truth >= 0
    t, q = truth[ok], pred[ok]
    conf = np.bincount(t * n + q, minlength=n * n).reshape(n, n).astype(np.float64)
    inter = np.diag(conf)
    union = conf.sum(0) + conf.sum(1) - inter
    iou = inter[union > 0] / union[union > 0]
    return float(inter.sum() / max(conf.sum(), 1)), float(iou.mean()) if iou.size else 0.0


def nn_copy(s, n_points: int) -> tuple[float, float]:
    """The nearest-neighbour label copy from the training scenes 101-104 (local frames)."""
    from scipy.spatial import cKDTree

    cmap = load_class_map("thesis")
    xyz, lab = [], []
    for seed in TRAIN_SEEDS:
        tr = simulate_city_block(draw_scene(seed))
        xyz.append(tr.xyz - np.asarray(tr.config.origin))
        lab.append(cmap.index_of(tr.classification.astype(np.int64)))
    _, i = cKDTree(np.concatenate(xyz)).query(s.xyz - np.asarray(s.config.origin), workers=1)
    truth = cmap.index_of(s.classification.astype(np.int64))
    return _scores(truth, np.concatenate(lab)[i], cmap.n_classes)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=400_000)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--layout-seed", type=int, default=None)
    ap.add_argument("--fills", default="0,1", help="fill_radius values (m), comma-separated")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    cfg = JobConfig().replace(**{"graph.progress": False, "recording.enabled": False})
    fixed = {"pedestrians": True, "scans_per_station": 2, "stations": 2, "n_points": a.points}
    if a.layout_seed is None:
        s = simulate_city_block(SceneConfig(**fixed))
    else:
        s = simulate_city_block(draw_scene(a.layout_seed, **fixed))
    out: dict[str, object] = {"points": len(s.xyz), "photo_size": [a.width, a.width * 3 // 4],
                              "layout_seed": a.layout_seed}  # fmt: skip
    if a.layout_seed is not None:
        oa, miou = nn_copy(s, a.points)
        out["nn_copy"] = {"oa": round(oa, 4), "miou": round(miou, 4)}
        print("nearest-neighbour label copy (training scenes 101-104)", json.dumps(out["nn_copy"]))
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        rgb_in = write_scans_las(s, d / "rgb")
        bare = write_scans_las(s, d / "bare")
        for p in bare:
            laspy.convert(laspy.read(p), point_format_id=6).write(p)
        man_rgb = write_scans_manifest(s, rgb_in, d / "rgb")
        man_bare = write_scans_manifest(s, bare, d / "bare")
        man_ph = d / "bare" / "photos.toml"
        text = [man_bare.read_text()]
        cams = []
        for st in range(2):
            for k, cam in enumerate(
                station_cameras(
                    s.station_positions[st],
                    n=4,
                    width=a.width,
                    height=a.width * 3 // 4,
                    yaw0_deg=45.0 * st,
                )
            ):
                cams.append(cam)
                name = f"st{st}_{k}"
                cv2.imwrite(str(d / "bare" / f"{name}.png"),
                            render_city_photo(s.config, cam)[:, :, ::-1])  # fmt: skip
                (d / "bare" / f"{name}.toml").write_text(_toml_camera(cam))
                text.append(f'[[photo]]\npath = "{name}.png"\ncamera = "{name}.toml"\n')
        man_ph.write_text("\n".join(text))
        runs: dict[str, tuple] = {
            "input rgb": (rgb_in, man_rgb, {}),
            "no rgb": (bare, man_bare, {}),
        }
        for f in (float(v) for v in a.fills.split(",") if v.strip()):
            runs[f"photos fill {f:g}, colour model"] = (
                bare, man_ph, {"colour_mapping.fill_radius": f, "colour_mapping.min_coverage": 0.0},
            )  # fmt: skip
        runs["photos, defaults"] = (bare, man_ph, {})
        for label, (inputs, man, over) in runs.items():
            o = d / f"out_{label.replace(' ', '_').replace(',', '')}"
            c = cfg.replace(**over) if over else cfg
            fill = man is man_ph
            rep = run_job(inputs, o, c, manifest=load_manifest(man), log=lambda _m: None)
            m = rep["metrics"]
            row: dict[str, object] = {
                "oa": round(m["overall_accuracy"], 4),
                "miou": round(m["miou"], 4),
                "total_s": rep["timings"]["total"],
                "colour_s": rep["timings"]["colour_mapping"],
            }
            if "nn_copy" in out:
                row["nn_copy"] = out["nn_copy"]
            if fill:
                cm = rep["colour_mapping"]
                las = laspy.read(o / "points.laz")
                ph = np.asarray(las.photo)
                seen = ph >= 0
                got = np.c_[las.red, las.green, las.blue].astype(np.float64)[seen] / 257
                truth = np.zeros((len(s.xyz), 3))
                for st in range(2):
                    k = s.station == st
                    truth[k] = surface_colours(s.config, s.station_positions[st], s.xyz[k])
                err = np.abs(got - truth[seen]).max(axis=1)
                moving = (
                    np.asarray(las.moving) == 1
                    if "moving" in las.point_format.extra_dimension_names
                    else np.zeros(len(s.xyz), bool)
                )
                allrgb = np.c_[las.red, las.green, las.blue].astype(np.float64) / 257
                fl = ~seen & ~moving & (allrgb > 0).any(axis=1)
                ferr = np.abs(allrgb[fl] - truth[fl]).max(axis=1)
                row.update(
                    classifier_colour=cm["classifier_colour"],
                    coverage=cm["coverage"],
                    coloured_share=round(cm["coloured"] / len(s.xyz), 4),
                    unseen_share=cm["unseen_share"],
                    filled_share=round(cm.get("filled", 0) / len(s.xyz), 4),
                    filled_error_p50=round(float(np.median(ferr)), 2) if fl.any() else None,
                    filled_error_p90=(
                        round(float(np.percentile(ferr, 90)), 2) if fl.any() else None
                    ),
                    moving_not_coloured=cm["moving_not_coloured"],
                    error_p50=round(float(np.percentile(err, 50)), 2),
                    error_p90=round(float(np.percentile(err, 90)), 2),
                    error_p99=round(float(np.percentile(err, 99)), 2),
                    error_over_20=round(float((err > 20).mean()), 4),
                    colour_share_of_job=round(row["colour_s"] / row["total_s"], 4),  # type: ignore[operator]
                )
            out[label] = row
            print(label, json.dumps(row))
    if a.json:
        a.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
