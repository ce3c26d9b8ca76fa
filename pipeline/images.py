"""``urbanmodel clean-images``: occlusion removal from images of one viewpoint (thesis 2.5).

Reads the images (PNG, JPEG, TIFF ... anything OpenCV reads, 8 or 16 bit, grey or
colour) or frames of one video, checks that they are one size and kind, runs
:func:`workers.occlusion_images.remove_occlusions` and writes to ``--out``:

* ``clean.png``: the occlusion-free image, same size, channels and bit depth;
* ``holes.png``: 255 where the consensus image had a hole (after the small-hole
  opening), else 0;
* ``unresolved.png``: 255 where no image saw the background (reported, not
  silently filled: those pixels hold the best guess, Herley's image);
* ``sources.png``: the image each pixel came from (0..M-1), 254 for a small hole
  (the per-pixel median), 255 for the consensus;
* ``report.json``: the inputs, the parameters, pixel counts (``majority``: the
  pixels the majority vote took instead of the two-at-a-time result), every hole
  with its sub-holes and the image each was filled from, and the unresolved
  regions' pixel boxes.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pipeline.errors import ConfigError, InputError
from workers.errors import ParameterError, ShapeError
from workers.occlusion_images import (
    PREVIOUS,
    UNRESOLVED,
    CleanResult,
    OcclusionParams,
    Region,
    remove_occlusions,
)

__all__ = ["clean_images", "occlusion_params", "parse_frames", "read_images", "read_video"]

OUTPUTS = ("clean.png", "holes.png", "unresolved.png", "sources.png", "report.json")


def occlusion_params(**over: Any) -> OcclusionParams:
    """The parameters with the given overrides (``None``: the default); a value out of
    range is a :class:`ConfigError` naming the key and the valid range."""
    kw = {k: v for k, v in over.items() if v is not None}
    try:
        return OcclusionParams(**kw)
    except ParameterError as exc:
        raise ConfigError(str(exc)) from None


def parse_frames(text: str) -> list[int]:
    """``"0,160,320"`` -> [0, 160, 320]; at least two distinct indices >= 0."""
    try:
        idx = [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise ConfigError(
            f"--frames {text!r}: must be frame indices separated by commas, e.g. 0,160,320"
        ) from None
    if len(idx) < 2 or min(idx) < 0 or len(set(idx)) != len(idx):
        raise ConfigError(
            f"--frames {text!r}: need at least two distinct frame indices >= 0, e.g. 0,160,320"
        )
    return idx


def _kind(a: np.ndarray) -> str:
    ch = 1 if a.ndim == 2 else a.shape[2]
    return f"{a.shape[1]}x{a.shape[0]}, {'grey' if ch == 1 else f'{ch} channels'}, {a.dtype}"


def _check_same(arrays: Sequence[np.ndarray], names: Sequence[str]) -> None:
    first = arrays[0]
    for a, n in zip(arrays[1:], names[1:], strict=True):
        if a.shape != first.shape or a.dtype != first.dtype:
            raise InputError(
                f"{n}: {_kind(a)} while {names[0]} is {_kind(first)}; all images must be "
                "one size, channel count and bit depth (one viewpoint, one camera)"
            )


def read_images(paths: Sequence[Path]) -> list[np.ndarray]:
    """The images (grey: (H, W); colour: (H, W, 3) BGR), uint8 or uint16."""
    out = []
    for p in paths:
        if not p.is_file():
            raise InputError(f"{p}: no such file")
        a = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if a is None:
            raise InputError(f"{p}: cannot be read as an image (not an image file, or corrupt)")
        if a.dtype not in (np.uint8, np.uint16):
            raise InputError(f"{p}: {a.dtype} pixels; valid: 8 or 16 bit integers")
        if a.ndim == 3 and a.shape[2] == 1:
            a = a[..., 0]
        if a.ndim == 3 and a.shape[2] != 3:
            raise InputError(
                f"{p}: {a.shape[2]} channels; valid: grey or colour (3 channels, no alpha)"
            )
        out.append(a)
    _check_same(out, [str(p) for p in paths])
    return out


def read_video(path: Path, frames: Sequence[int]) -> list[np.ndarray]:
    """Frames ``frames`` of a video (decoded in order); grey when its channels are equal."""
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise InputError(f"{path}: cannot be opened as a video")
        want = set(frames)
        got: dict[int, np.ndarray] = {}
        i = 0
        while len(got) < len(want):
            if i in want:
                ok, fr = cap.read()
                if ok:
                    got[i] = fr
            else:
                ok = cap.grab()
            if not ok:
                break
            i += 1
    finally:
        cap.release()
    missing = sorted(want - set(got))
    if missing:
        if i == 0:
            raise InputError(f"{path}: cannot be read as a video (no frame decoded)")
        raise InputError(
            f"{path}: frame(s) {missing} do not exist; the video has {i} frames (0..{i - 1})"
        )
    out = [got[k] for k in frames]
    if all(np.array_equal(f[..., 0], f[..., 1]) and np.array_equal(f[..., 0], f[..., 2])
           for f in out):  # fmt: skip
        out = [np.ascontiguousarray(f[..., 0]) for f in out]
    return out


def _box(r: Region) -> dict[str, int]:
    return {"x": r.box[0], "y": r.box[1], "width": r.box[2], "height": r.box[3]}


def _image(v: int, stage: int, names: Sequence[str]) -> dict[str, Any]:
    if v == UNRESOLVED:
        return {"image": None, "unresolved": True}
    if v == PREVIOUS:
        return {"image": f"result of images 0..{stage - 1}", "file": None}
    return {"image": int(v), "file": names[v]}


def _report(res: CleanResult, names: Sequence[str]) -> dict[str, Any]:
    holes = []
    for h in res.hole_list:
        holes.append(
            {
                "id": h.id,
                "stage": h.stage,
                "compared": [_image(v, h.stage, names)["image"] for v in h.images],
                "box": _box(Region(h.box, h.area, 0, 0.0, h.stage)),
                "area": h.area,
                "major": h.major,
                "mean_discontinuity": [round(v, 3) for v in h.discontinuity],
                "herley_choice": _image(h.herley, h.stage, names)["image"],
                "sub_holes": [
                    {
                        "box": _box(s),
                        "area": s.area,
                        **_image(s.image, s.stage, names),
                        "mean_discontinuity": None
                        if np.isnan(s.discontinuity)
                        else round(s.discontinuity, 3),
                    }
                    for s in h.sub_holes
                ],
            }
        )
    return {
        "pixels": {
            "total": int(res.source.size),
            "consensus": int((res.source == -1).sum()),
            "small_holes": int((res.source == -2).sum()),
            "holes": int((res.holes > 0).sum()),
            "unresolved": int(res.unresolved.sum()),
            "majority": int(res.majority.sum()),
        },
        "holes": holes,
        "unresolved": [{"box": _box(r), "area": r.area} for r in res.unresolved_regions],
    }


def _write_png(path: Path, a: np.ndarray) -> None:
    if not cv2.imwrite(str(path), a):
        raise InputError(f"{path}: could not be written (check the folder and its permissions)")


def clean_images(
    inputs: Sequence[Path],
    out: Path,
    params: OcclusionParams,
    *,
    frames: Sequence[int] | None = None,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Read, clean and write (module notes); returns the report.

    Parameters
    ----------
    inputs : two or more image files, or one video file with ``frames``
    out : the output folder (created)
    params : OcclusionParams
    frames : frame indices of the video (>= 2)
    """
    t0 = time.perf_counter()
    inputs = [Path(p) for p in inputs]
    if frames is not None:
        if len(inputs) != 1:
            raise ConfigError(f"--frames needs exactly one video file, got {len(inputs)} inputs")
        arrays = read_video(inputs[0], frames)
        names = [f"{inputs[0]}#frame{k}" for k in frames]
    else:
        if len(inputs) < 2:
            raise InputError(
                f"{inputs[0] if inputs else 'inputs'}: one image only; occlusion removal needs "
                "two or more images of one viewpoint taken at different times (or a video "
                "with --frames i,j,k)"
            )
        arrays = read_images(inputs)
        names = [str(p) for p in inputs]
    out = Path(out)
    written = {(out / n).resolve() for n in OUTPUTS}
    for p in inputs:
        if p.resolve() in written:
            raise InputError(f"{p}: is an input and would be overwritten; choose another --out")
    t1 = time.perf_counter()
    try:
        res = remove_occlusions(arrays, params=params)
    except ShapeError as exc:
        raise InputError(str(exc)) from None
    t2 = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    _write_png(out / "clean.png", res.image)
    _write_png(out / "holes.png", np.where(res.holes > 0, 255, 0).astype(np.uint8))
    _write_png(out / "unresolved.png", np.where(res.unresolved, 255, 0).astype(np.uint8))
    src = np.where(res.source == -1, 255, np.where(res.source == -2, 254, res.source))
    _write_png(out / "sources.png", src.astype(np.uint8))
    first = arrays[0]
    report = {
        "inputs": names,
        "size": {"width": int(first.shape[1]), "height": int(first.shape[0])},
        "channels": 1 if first.ndim == 2 else int(first.shape[2]),
        "dtype": str(first.dtype),
        "params": params.to_dict(),
        **_report(res, names),
    }
    t3 = time.perf_counter()
    report["timings"] = {
        "read": round(t1 - t0, 4), "clean": round(t2 - t1, 4), "write": round(t3 - t2, 4),
    }  # fmt: skip
    (out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    if log is not None:
        px = report["pixels"]
        log(
            f"clean-images: {len(arrays)} images, {len(res.hole_list)} holes "
            f"({px['holes']} pixels), {len(res.unresolved_regions)} unresolved region(s) "
            f"({px['unresolved']} pixels) in {t2 - t1:.2f} s; outputs in {out}"
        )
    return report
