"""Colour mapping from calibrated photos through the job (issue 21 part 3).

One simulated city block (2 stations x 2 scans, pedestrians) is run three times:

* ``input rgb``: the scans with their own RGB (the packaged colour model);
* ``no rgb``: the scans without RGB and without photos (the geometry model);
* ``photos``: the scans without RGB, with 4 photos per station ray-cast from the
  block's static surfaces (:mod:`pipeline.sim.city_photos`): the colour model on
  the mapped colour.

Printed: the classifier's OA / mIoU of each, the colour stage's seconds and share
of the job, the coloured / unseen shares and the colour error of the mapped
points against the surfaces' true colours (8-bit levels). ``--json FILE`` writes
the figures.

    PYTHONPATH=. .venv/bin/python benchmarks/bench_colour_job.py --points 400000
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
from pipeline.sim import SceneConfig, simulate_city_block, write_scans_las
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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=400_000)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    cfg = JobConfig().replace(**{"graph.progress": False, "recording.enabled": False})
    s = simulate_city_block(
        SceneConfig(pedestrians=True, scans_per_station=2, stations=2, n_points=a.points)
    )
    out: dict[str, object] = {"points": len(s.xyz), "photo_size": [a.width, a.width * 3 // 4]}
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
        runs = {"input rgb": (rgb_in, man_rgb), "no rgb": (bare, man_bare),
                "photos": (bare, man_ph)}  # fmt: skip
        for label, (inputs, man) in runs.items():
            o = d / f"out_{label.replace(' ', '_')}"
            rep = run_job(inputs, o, cfg, manifest=load_manifest(man), log=lambda _m: None)
            m = rep["metrics"]
            row: dict[str, object] = {
                "oa": round(m["overall_accuracy"], 4),
                "miou": round(m["miou"], 4),
                "total_s": rep["timings"]["total"],
                "colour_s": rep["timings"]["colour_mapping"],
            }
            if label == "photos":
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
                row.update(
                    coloured_share=round(cm["coloured"] / len(s.xyz), 4),
                    unseen_share=cm["unseen_share"],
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
