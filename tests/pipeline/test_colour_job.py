"""Colour mapping from calibrated photos through the whole job (issue 21 part 3).

The simulator (2 stations x 2 scans, pedestrians) is written without RGB; photos of
its static surfaces are rendered from cameras at the stations
(:mod:`pipeline.sim.city_photos`) and given in the manifest's ``[[photo]]`` tables;
points.laz is read back and its colours compared with the surfaces' true colours.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import laspy
import numpy as np
import pytest

from pipeline.cli import main
from pipeline.config import JobConfig
from pipeline.engine.graph import PACKAGED_MODEL, PACKAGED_MODEL_GEOMETRY, model_path
from pipeline.engine.store import TileStore
from pipeline.errors import ConfigError, InputError
from pipeline.job import run_job
from pipeline.manifest import load_manifest
from pipeline.sim import SceneConfig, simulate_city_block, write_scans_las
from pipeline.sim.city_photos import (
    first_hits,
    render_city_photo,
    station_cameras,
    surface_colours,
)
from pipeline.sim.write import write_scans_manifest
from workers.colour_mapping import Camera

CFG = JobConfig().replace(**{"graph.progress": False, "recording.point_budget": 20_000})


def _camera_toml(cam: Camera) -> str:
    rows = ", ".join("[" + ", ".join(repr(x) for x in r) + "]" for r in cam.R)
    lines = [f"{k} = {getattr(cam, k)!r}" for k in ("width", "height", "fx", "fy", "cx", "cy",
                                                     "k1", "k2", "p1", "p2", "k3")]  # fmt: skip
    return "\n".join([*lines, f"R = [{rows}]", f"t = [{', '.join(repr(x) for x in cam.t)}]", ""])


def _camera_dict(cam: Camera) -> dict:
    d = {k: getattr(cam, k) for k in ("width", "height", "fx", "fy", "cx", "cy", "k1")}
    return {**d, "R": [list(r) for r in cam.R], "centre": cam.centre.tolist()}


def _strip_rgb(path: Path) -> None:
    las = laspy.read(path)
    laspy.convert(las, point_format_id=6).write(path)


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory):
    d = tmp_path_factory.mktemp("colour_scene")
    s = simulate_city_block(
        SceneConfig(pedestrians=True, scans_per_station=2, stations=2, n_points=120_000)
    )
    inputs = write_scans_las(s, d / "input")
    for p in inputs:
        _strip_rgb(p)
    man = write_scans_manifest(s, inputs, d / "input")
    cams: list[Camera] = []
    text = [man.read_text()]
    (d / "input" / "photos").mkdir()
    for st in range(2):
        for k, cam in enumerate(station_cameras(s.station_positions[st], n=4, yaw0_deg=45.0 * st)):
            m = len(cams)
            cams.append(cam)
            img = render_city_photo(s.config, cam)[:, :, ::-1]  # BGR for OpenCV
            if st == 1:
                img = img.astype(np.uint16) * 257  # 16-bit photos too
            name = f"photos/st{st}_{k}.png"
            assert cv2.imwrite(str(d / "input" / name), img)
            if m % 4 == 3:  # an inline camera
                inline = json.dumps(_camera_dict(cam))
                toml = inline.replace('":', '" =').replace('{"', '{ "')
                text.append(f'[[photo]]\npath = "{name}"\ncamera = {toml}\n')
                continue
            suffix = "json" if m % 4 == 2 else "toml"
            cf = d / "input" / f"photos/st{st}_{k}.{suffix}"
            if suffix == "json":
                cf.write_text(json.dumps(_camera_dict(cam)))
            else:
                cf.write_text(_camera_toml(cam))
            text.append(f'[[photo]]\npath = "{name}"\ncamera = "photos/{cf.name}"\n')
    man.write_text("\n".join(text))
    return s, inputs, man, cams


@pytest.fixture(scope="module")
def job(scene, tmp_path_factory):
    _s, inputs, man, _cams = scene
    d = tmp_path_factory.mktemp("colour_on")
    rep = run_job(inputs, d, CFG, manifest=load_manifest(man), log=print)
    return d, rep, laspy.read(d / "points.laz")


def test_mapped_colours_through_the_job(scene, job) -> None:
    s, _inputs, _man, cams = scene
    d, rep, las = job
    assert len(las) == len(s.xyz) == rep["points_out"]
    photo = np.asarray(las.photo)
    rgb = np.c_[las.red, las.green, las.blue].astype(np.float64) / 257.0
    moving = np.asarray(las.moving) == 1
    seen = photo >= 0
    assert not (seen & moving).any()  # moving points take no colour
    # the surface's true colour (no scanner noise), along the ray of the point's station
    truth = np.zeros((len(s.xyz), 3))
    for st in range(2):
        m = s.station == st
        truth[m] = surface_colours(s.config, s.station_positions[st], s.xyz[m])
    err = np.abs(rgb - truth).max(axis=1)[seen & ~moving]
    p50, p90, p99 = np.percentile(err, [50, 90, 99])
    print(f"seen {seen.mean():.4f}; colour error (8-bit levels) p50 {p50:.2f} p90 {p90:.2f} "
          f"p99 {p99:.2f}; share > 20: {(err > 20).mean():.4f}")  # fmt: skip
    assert p50 <= 1.0 and p90 <= 6.0
    assert (err > 20).mean() <= 0.03
    # no point occluded from its photo's camera by a solid surface takes a colour from it
    occluded_share = []
    for m, cam in enumerate(cams):
        k = np.flatnonzero(photo == m)
        if not k.size:
            continue
        dist = np.linalg.norm(s.xyz[k] - cam.centre, axis=1)
        hit = first_hits(s.config, cam.centre, s.xyz[k])
        occ = hit < dist - 0.5
        occluded_share.append(occ.mean())
        # an occluded point's colour (if any slipped through the crowns' gaps) is its own
        if occ.any():
            bad = np.abs(rgb[k[occ]] - truth[k[occ]]).max(axis=1) > 40
            assert bad.mean() <= 0.25
    print("occluded share per photo", [round(float(x), 5) for x in occluded_share])
    assert max(occluded_share) <= 0.01
    # counted in report.json: per photo, unseen, moving; every point accounted for
    cm = rep["colour_mapping"]
    assert cm["enabled"]
    assert [p["points"] for p in cm["photos"]] == [int((photo == m).sum()) for m in range(8)]
    assert cm["unseen"] == int((~seen & ~moving).sum()) > 0
    assert cm["moving_not_coloured"] == int(moving.sum()) > 0
    assert cm["coloured"] + cm["unseen"] + cm["moving_not_coloured"] == len(s.xyz)
    # the inputs have no RGB: an unseen point takes the fill (the coloured points near
    # it), or 0 farther than fill_radius; a moving point takes nothing
    filled = ~seen & ~moving & (rgb > 0).any(axis=1)
    assert cm["filled"] == int(filled.sum()) > 0
    assert (rgb[moving] == 0).all()
    ferr = np.abs(rgb[filled] - truth[filled]).max(axis=1)
    black = truth[filled].max(axis=1)  # the error of leaving them 0
    print(f"filled {filled.sum()} of {(~seen & ~moving).sum()} unseen; their error p50 "
          f"{np.median(ferr):.1f} (0 would be {np.median(black):.1f})")  # fmt: skip
    assert np.median(ferr) < 0.25 * np.median(black)
    assert rep["stages"]["colour_mapping"]["unseen"] == cm["unseen"]
    # fewer than min_coverage (98 %) of the static points are coloured: the blocks run
    # without the colour and the packaged geometry model classifies
    assert cm["coverage"] == pytest.approx(
        (cm["coloured"] + cm["filled"]) / (len(s.xyz) - cm["moving_not_coloured"]), abs=1e-6
    )
    assert cm["coverage"] < 0.98 and cm["classifier_colour"] is False
    store = TileStore.open(d / "tiles.zarr")
    assert "rgb" not in store.fields and store.has_point_field("rgb")
    assert model_path(CFG, store.fields) == PACKAGED_MODEL_GEOMETRY
    assert "skipped" in rep["stages"]["normalised_rgb"]
    assert "rgb_input" not in [p.name for p in (d / "tiles.zarr" / "points").iterdir()]


def test_with_min_coverage_0_the_colour_model_classifies(scene, tmp_path) -> None:
    _s, inputs, man, _cams = scene
    cfg = CFG.replace(**{"colour_mapping.min_coverage": 0.0})
    rep = run_job(inputs, tmp_path, cfg, manifest=load_manifest(man), log=print)
    assert rep["colour_mapping"]["classifier_colour"] is True
    # the colour stages ran on the mapped colour, with the packaged colour model
    assert "skipped" not in rep["stages"]["normalised_rgb"]
    store = TileStore.open(tmp_path / "tiles.zarr")
    assert "rgb" in store.fields
    assert model_path(cfg, store.fields) == PACKAGED_MODEL


def test_rerun_reuses_then_off_restores(scene, job) -> None:
    _s, inputs, man, _cams = scene
    d, _rep, _las = job
    again = run_job(inputs, d, CFG, manifest=load_manifest(man), log=print)
    assert again["colour_mapping"]["reused"]
    assert again["blocks"]["run"] == 0  # the same colours: the blocks are resumed
    off = CFG.replace(**{"colour_mapping.enabled": False})
    rep_off = run_job(inputs, d, off, manifest=load_manifest(man), log=print)
    assert rep_off["colour_mapping"] == {"enabled": False,
                                         "reason": "[colour_mapping] enabled = false"}  # fmt: skip
    store = TileStore.open(d / "tiles.zarr")
    assert "rgb" not in store.fields and not store.has_point_field("rgb")
    assert rep_off["blocks"]["run"] > 0
    las = laspy.read(d / "points.laz")
    assert "photo" not in las.point_format.extra_dimension_names


# ------------------------------------------------------------------ bad inputs
def _one_photo(tmp: Path, *, camera: str, size: tuple[int, int] = (80, 60)) -> Path:
    s = simulate_city_block(SceneConfig(n_points=5_000, stations=1))
    inputs = write_scans_las(s, tmp / "input")
    man = write_scans_manifest(s, inputs, tmp / "input")
    cv2.imwrite(str(tmp / "input" / "p.png"), np.zeros((size[1], size[0], 3), np.uint8))
    (tmp / "input" / "cam.toml").write_text(camera)
    man.write_text(man.read_text() + '\n[[photo]]\npath = "p.png"\ncamera = "cam.toml"\n')
    return man


GOOD = "width = 80\nheight = 60\nfx = 50.0\nfy = 50.0\ncx = 39.5\ncy = 29.5\n"
GOOD += "R = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]\nt = [0.0, 0.0, 0.0]\n"


@pytest.mark.parametrize(
    ("camera", "words"),
    [
        (GOOD.replace("fx = 50.0\n", ""), ["cam.toml", "lacks fx"]),
        (GOOD.replace("fy = 50.0", "fy = nan"), ["cam.toml", "fy = nan", "finite"]),
        (
            GOOD.replace("t = [0.0, 0.0, 0.0]", "t = [0.0, inf, 0.0]"),
            ["cam.toml", "t = [0.0, inf"],
        ),
        (GOOD.replace("R = [[1.0", "R = [[2.0"), ["cam.toml", "not a rotation"]),
        (GOOD + "skew = 1.0\n", ["cam.toml", "skew"]),
    ],
)
def test_bad_camera_file_is_a_one_line_config_error(tmp_path, capsys, camera, words) -> None:
    man = _one_photo(tmp_path, camera=camera)
    with pytest.raises(ConfigError) as e:
        load_manifest(man)
    msg = str(e.value)
    assert "\n" not in msg and all(w in msg for w in words), msg
    assert main(["run", "--manifest", str(man), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "cam.toml" in err


def test_missing_photo_and_wrong_size_are_input_errors(tmp_path, capsys) -> None:
    man = _one_photo(tmp_path, camera=GOOD, size=(100, 60))
    with pytest.raises(InputError, match=r"p\.png: the image is 100 x 60 pixels but its camera "
                       r"\(.*cam\.toml\) says width = 80, height = 60"):  # fmt: skip
        run_job(load_manifest(man).inputs, tmp_path / "out", CFG, manifest=load_manifest(man))
    assert not (tmp_path / "out" / "tiles.zarr").exists()  # refused before any work
    assert main(["run", "--manifest", str(man), "--out", str(tmp_path / "out")]) == 1
    (tmp_path / "input" / "p.png").unlink()
    with pytest.raises(InputError, match=r"photo 1 \(p\.png\): no such file"):
        load_manifest(man)
    assert main(["run", "--manifest", str(man), "--out", str(tmp_path / "out")]) == 1
    assert "Traceback" not in capsys.readouterr().err


def test_enabled_true_without_photos_is_refused(tmp_path) -> None:
    s = simulate_city_block(SceneConfig(n_points=5_000, stations=1))
    inputs = write_scans_las(s, tmp_path / "input")
    cfg = CFG.replace(**{"colour_mapping.enabled": True})
    with pytest.raises(ConfigError, match=r"\[colour_mapping\] enabled = true, but the job has "):
        run_job(inputs, tmp_path / "out", cfg)


def test_station_cameras_look_where_asked() -> None:
    cams = station_cameras(np.array([1.0, 2.0, 3.0]), n=4, pitch_deg=0.0, k1=0.0)
    for k, cam in enumerate(cams):
        a = math.radians(90.0 * k)
        u, v, z = cam.project(np.array([[1.0 + 10 * math.cos(a), 2.0 + 10 * math.sin(a), 3.0]]))
        np.testing.assert_allclose([u[0], v[0], z[0]], [cam.cx, cam.cy, 10.0], atol=1e-9)


@pytest.mark.parametrize("kind", ["grey8", "grey16", "bgr8", "bgra16"])
def test_read_photo_gives_16_bit_rgb(tmp_path, kind) -> None:
    from pipeline.engine.colour import read_photo
    from pipeline.manifest import ManifestPhoto

    rng = np.random.default_rng(0)
    deep = kind.endswith("16")
    hi = 65535 if deep else 255
    ch = {"grey": 0, "bgr": 3, "bgra": 4}[kind.rstrip("0123456789")]
    shape = (6, 8) if ch == 0 else (6, 8, ch)
    img = rng.integers(0, hi + 1, shape).astype(np.uint16 if deep else np.uint8)
    cv2.imwrite(str(tmp_path / "p.png"), img)
    cam = Camera(fx=5.0, fy=5.0, cx=4.0, cy=3.0, width=8, height=6)
    got = read_photo(ManifestPhoto(tmp_path / "p.png", cam, None))
    assert got.shape == (6, 8, 3) and got.dtype == np.uint16
    want = np.repeat(img[:, :, None], 3, 2) if ch == 0 else img[:, :, 2::-1]
    np.testing.assert_array_equal(got, want.astype(np.uint16) * (1 if deep else 257))
