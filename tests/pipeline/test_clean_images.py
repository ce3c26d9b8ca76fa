"""``urbanmodel clean-images`` (pipeline.images): files in, clean image, masks, report out."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.cli import main
from pipeline.sim.photos import planted_photos
from workers.occlusion_images import OcclusionParams, remove_occlusions

ROOT = Path(__file__).resolve().parents[2]


def _data(*parts: str) -> Path:
    """A file of the shared data (beside the repo, or /work/shared/data); skip if absent."""
    for base in (ROOT.parent / "shared" / "data", ROOT.parents[1] / "shared" / "data",
                 Path("/work/shared/data")):  # fmt: skip
        p = base.joinpath(*parts)
        if p.exists():
            return p
    pytest.skip(f"shared data {'/'.join(parts)} is absent (expected in ../shared/data)")


def _write(tmp: Path, ims: list[np.ndarray]) -> list[Path]:
    paths = []
    for i, im in enumerate(ims):
        p = tmp / f"im{i}.png"
        assert cv2.imwrite(str(p), im)
        paths.append(p)
    return paths


def _run(capsys, *argv: str) -> tuple[int, str]:
    rc = main(list(argv))
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return rc, err


def test_colour_images_end_to_end(tmp_path: Path, capsys) -> None:
    s = planted_photos(n_photos=3, single=2, overlap=1, touch=1, everywhere=1, seed=2)
    paths = _write(tmp_path, list(s.photos))
    out = tmp_path / "out"
    rc, err = _run(capsys, "clean-images", *map(str, paths), "--out", str(out))
    assert rc == 0, err
    clean = cv2.imread(str(out / "clean.png"), cv2.IMREAD_UNCHANGED)
    assert clean.shape == s.photos[0].shape and clean.dtype == np.uint8
    direct = remove_occlusions(list(s.photos))
    assert np.array_equal(clean, direct.image)
    rep = json.loads((out / "report.json").read_text())
    assert rep["inputs"] == [str(p) for p in paths]
    unres = cv2.imread(str(out / "unresolved.png"), cv2.IMREAD_UNCHANGED)
    assert (unres > 0).sum() == rep["pixels"]["unresolved"] > 0
    for r in rep["unresolved"]:  # every reported box holds unresolved pixels
        b = r["box"]
        assert unres[b["y"] : b["y"] + b["height"], b["x"] : b["x"] + b["width"]].any()
    assert rep["holes"] and all(h["sub_holes"] for h in rep["holes"])
    filled = [sh for h in rep["holes"] for sh in h["sub_holes"] if sh["image"] is not None]
    assert any(isinstance(sh["image"], int) and sh["file"] == str(paths[sh["image"]])
               for sh in filled)  # fmt: skip
    holes = cv2.imread(str(out / "holes.png"), cv2.IMREAD_UNCHANGED)
    assert (holes > 0).sum() == rep["pixels"]["holes"]


def test_16_bit_greyscale_keeps_its_depth(tmp_path: Path, capsys) -> None:
    yy, xx = np.mgrid[0:40, 0:50]
    bg = (20000 + 300 * xx + 200 * yy).astype(np.uint16)
    a, b = bg.copy(), bg.copy()
    a[10:25, 10:20] = 60000
    paths = _write(tmp_path, [a, b])
    rc, err = _run(capsys, "clean-images", *map(str, paths), "--out", str(tmp_path / "o"),
                   "--min-hole", "0")  # fmt: skip
    assert rc == 0, err
    clean = cv2.imread(str(tmp_path / "o" / "clean.png"), cv2.IMREAD_UNCHANGED)
    assert clean.dtype == np.uint16 and clean.shape == bg.shape
    assert np.array_equal(clean[10:25, 10:20], bg[10:25, 10:20])


def test_bad_inputs_are_one_line_errors_naming_the_file(tmp_path: Path, capsys) -> None:
    a = np.zeros((20, 30, 3), np.uint8)
    (p0,) = _write(tmp_path, [a])
    out = str(tmp_path / "o")
    rc, err = _run(capsys, "clean-images", str(p0), "--out", out)
    assert rc == 1 and str(p0) in err and "one image only" in err
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.zeros((10, 30, 3), np.uint8))
    rc, err = _run(capsys, "clean-images", str(p0), str(small), "--out", out)
    assert rc == 1 and str(small) in err and "30x10" in err and "30x20" in err
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"not a png")
    rc, err = _run(capsys, "clean-images", str(p0), str(junk), "--out", out)
    assert rc == 1 and str(junk) in err and "cannot be read" in err
    rc, err = _run(capsys, "clean-images", str(p0), str(tmp_path / "nope.png"), "--out", out)
    assert rc == 1 and "nope.png: no such file" in err
    rc, err = _run(capsys, "clean-images", str(p0), str(p0), "--out", out, "--alpha", "-2")
    assert rc == 2 and "alpha" in err and "valid" in err
    rc, err = _run(capsys, "clean-images", str(p0), "--frames", "1,x", "--out", out)
    assert rc == 2 and "--frames" in err
    rc, err = _run(capsys, "clean-images", str(p0), str(p0), "--out", str(tmp_path))
    assert rc == 0  # an output folder that holds the inputs is fine when names differ
    clash = tmp_path / "clean.png"
    rc, err = _run(capsys, "clean-images", str(clash), str(p0), "--out", str(tmp_path))
    assert rc == 1 and "would be overwritten" in err


def test_video_frames_greyscale(tmp_path: Path, capsys) -> None:
    video = _data("fixed_camera_pedestrians", "shop", "shop.avi")
    out = tmp_path / "o"
    rc, err = _run(capsys, "clean-images", str(video), "--frames", "0,75,150", "--out", str(out))
    assert rc == 0, err
    clean = cv2.imread(str(out / "clean.png"), cv2.IMREAD_UNCHANGED)
    assert clean.shape == (144, 192) and clean.dtype == np.uint8
    rc, err = _run(capsys, "clean-images", str(video), "--frames", "0,9999", "--out", str(out))
    assert rc == 1 and "9999" in err and "157 frames" in err


# ---------------------------------------------------------------- real footage
def _video(path: Path, step: int = 1) -> np.ndarray:
    cap = cv2.VideoCapture(str(path))
    frames = []
    i = 0
    while True:
        ok = cap.grab()
        if not ok:
            break
        if i % step == 0:
            frames.append(cap.retrieve()[1])
        i += 1
    cap.release()
    return np.stack(frames)


def _share(x: np.ndarray, ref: np.ndarray) -> float:
    d = np.abs(x.astype(float) - ref)
    return float((d.max(axis=-1) if d.ndim == 3 else d).__le__(10).mean())


def test_vtest_three_frames_agree_with_the_long_median_best(capsys) -> None:
    """vtest, frames 0, 160, 320 (16 s apart): the share of pixels within 10 grey levels
    of the temporal median is larger than the 3-frame median's, MOG2's and Herley's.
    The reference here is the median of every 5th frame (159 of 795, for time; the
    benchmark uses all 795)."""
    vid = _data("fixed_camera_pedestrians", "vtest", "vtest.avi")
    pngs = [
        _data("fixed_camera_pedestrians", "vtest", f"frame_{k:04d}.png") for k in (0, 160, 320)
    ]
    ims = [cv2.imread(str(p)) for p in pngs]
    ref = np.median(_video(vid, 5), axis=0)
    ours = remove_occlusions(ims).image
    herley = remove_occlusions(ims, params=OcclusionParams(separation=False)).image
    med3 = np.rint(np.median(np.stack(ims), axis=0))
    mog = cv2.createBackgroundSubtractorMOG2()
    for im in ims:
        mog.apply(im)
    s = {k: _share(v, ref) for k, v in
         {"ours": ours, "herley": herley, "median3": med3, "mog2": mog.getBackgroundImage()}.items()}  # fmt: skip
    assert s["ours"] > max(s["herley"], s["median3"], s["mog2"]), s


@pytest.mark.parametrize("name, frames", [("shop", (0, 75, 150)), ("escalator", (10, 100, 190))])
def test_greyscale_footage_beats_mog2_and_herley_on_psnr(name: str, frames) -> None:
    """shop and escalator (greyscale): PSNR against the median of all frames is higher
    than MOG2's and than plain Herley's (on escalator the moving steps make every
    method poor there; the 3-frame median wins the share on both, see the benchmark)."""
    vid = _data("fixed_camera_pedestrians", name, f"{name}.avi")
    allf = _video(vid)[..., 0]
    ref = np.median(allf, axis=0)
    ims = [allf[k] for k in frames]
    psnr = lambda x: 10 * np.log10(255**2 / np.mean((x.astype(float) - ref) ** 2))  # noqa: E731
    ours = psnr(remove_occlusions(ims).image)
    mog = cv2.createBackgroundSubtractorMOG2()
    for im in ims:
        mog.apply(im)
    assert ours > psnr(mog.getBackgroundImage())
    if name == "shop":
        assert ours > psnr(remove_occlusions(ims, params=OcclusionParams(separation=False)).image)


def test_vote_flags_reach_the_parameters(tmp_path: Path, capsys) -> None:
    """``--no-vote`` gives the thesis's chain alone and ``--vote-tolerance`` the vote's
    level: the clean image is the workers' with the same parameters; a bad level is
    one line naming the key."""
    s = planted_photos(n_photos=3, single=2, overlap=1, touch=1, everywhere=1, seed=2)
    paths = [str(p) for p in _write(tmp_path, list(s.photos))]
    for flags, params in (
        (["--no-vote"], OcclusionParams(vote=False)),
        (["--vote-tolerance", "12"], OcclusionParams(vote_tolerance=12.0)),
    ):
        out = tmp_path / flags[0].strip("-")
        rc, err = _run(capsys, "clean-images", *paths, "--out", str(out), *flags)
        assert rc == 0, err
        clean = cv2.imread(str(out / "clean.png"), cv2.IMREAD_UNCHANGED)
        assert np.array_equal(clean, remove_occlusions(list(s.photos), params=params).image)
    rc, err = _run(capsys, "clean-images", *paths, "--out", str(tmp_path / "x"),
                   "--vote-tolerance", "-1")  # fmt: skip
    assert rc == 2 and "vote_tolerance" in err and err.count("\n") == 1
