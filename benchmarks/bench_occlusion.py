"""Image occlusion removal (thesis 2.5, issue 21 part 2) against its peers, in one run.

Real footage (``../shared/data/fixed_camera_pedestrians``, see SOURCE.md there):
for vtest (colour, 768x576), shop and escalator (greyscale) three frames are
cleaned and compared with the per-pixel temporal median of *all* frames of the
video (795 for vtest; no ground truth ships, the median is our reference):

* the share of pixels within 10 grey levels (per channel) of the median, and the
  PSNR against it, for boundary separation (ours, defaults), the same without the
  majority vote (``vote = false``: the thesis's two at a time alone), plain
  Herley (no separation), the per-pixel median of the same three frames and
  OpenCV's MOG2 background after those frames (default parameters);
* the time of ours and of MOG2 over the same frames (768x576 x 3 frames; goal
  < 1 s).

Synthetic photos with planted occluders (``pipeline.sim.photos``): PSNR against
the true background of the pixels that were seen, ours against Herley and the
per-pixel median, and the unresolved report's recall (never-seen regions with at
least half their pixels reported) and precision (reported regions that hold a
never-seen pixel), over 12 seeds, with 2 and with 3 photos.

    PYTHONPATH=. python benchmarks/bench_occlusion.py [--json OUT.json]

The long medians are cached in ``$TMPDIR/urbanmodel-bench-occlusion`` (20 s for
vtest the first time).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks._common import ROOT, code_version
from pipeline.sim.photos import planted_photos
from workers.occlusion_images import OcclusionParams, remove_occlusions

DATA = (
    next(
        (b for b in (ROOT.parent / "shared" / "data", Path("/work/shared/data")) if b.exists()),
        ROOT.parent / "shared" / "data",
    )
    / "fixed_camera_pedestrians"
)
SCENES = {
    "vtest": ("vtest/vtest.avi", (0, 160, 320)),  # 16 s apart at 10 fps
    "vtest_b": ("vtest/vtest.avi", (320, 480, 640)),
    "shop": ("shop/shop.avi", (0, 75, 150)),  # 5 s apart at 15 fps (the clip is 10 s)
    "escalator": ("escalator/escalator.avi", (10, 100, 190)),  # 6 s apart at 15 fps
}
CACHE = Path(tempfile.gettempdir()) / "urbanmodel-bench-occlusion"


def _frames(path: Path) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(path))
    out = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        out.append(f)
    cap.release()
    return out


def _long_median(path: Path, frames: list[np.ndarray]) -> np.ndarray:
    CACHE.mkdir(exist_ok=True)
    cached = CACHE / (path.stem + f"_{len(frames)}.npy")
    if cached.exists():
        return np.load(cached)
    h = frames[0].shape[0]
    med = np.empty(frames[0].shape, np.float64)
    for r in range(0, h, 96):  # strips: the whole stack at once is 1 GB for vtest
        med[r : r + 96] = np.median(np.stack([f[r : r + 96] for f in frames]), axis=0)
    np.save(cached, med)
    return med


def _score(x: np.ndarray, ref: np.ndarray) -> dict[str, float]:
    d = np.abs(x.astype(np.float64) - ref)
    share = float(((d.max(axis=-1) if d.ndim == 3 else d) <= 10).mean())
    mse = float(np.mean(d**2))
    return {"share": round(share, 4), "psnr": round(10 * np.log10(255.0**2 / mse), 2)}


def real(name: str) -> dict:
    rel, idx = SCENES[name]
    path = DATA / rel
    frames = _frames(path)
    med = _long_median(path, frames)
    ims = [frames[k] for k in idx]
    grey = all(np.array_equal(im[..., 0], im[..., 1]) and np.array_equal(im[..., 0], im[..., 2])
               for im in ims)  # fmt: skip
    if grey:
        ims, med = [np.ascontiguousarray(im[..., 0]) for im in ims], med[..., 0]
    t = time.perf_counter()
    ours = remove_occlusions(ims)
    t_ours = time.perf_counter() - t
    thesis = remove_occlusions(ims, params=OcclusionParams(vote=False))
    herley = remove_occlusions(ims, params=OcclusionParams(separation=False))
    t = time.perf_counter()
    mog = cv2.createBackgroundSubtractorMOG2()
    for im in ims:
        mog.apply(im)
    mog_bg = mog.getBackgroundImage()
    t_mog = time.perf_counter() - t
    med3 = np.rint(np.median(np.stack(ims), axis=0))
    return {
        "video": rel, "frames": list(idx), "reference_frames": len(frames),
        "size": list(ims[0].shape), "grey": grey,
        "separation": _score(ours.image, med), "no_vote": _score(thesis.image, med),
        "herley": _score(herley.image, med),
        "median3": _score(med3, med), "mog2": _score(mog_bg, med),
        "holes": len(ours.hole_list), "unresolved_pixels": int(ours.unresolved.sum()),
        "majority_pixels": int(ours.majority.sum()),
        "time_s": {"separation": round(t_ours, 3), "mog2": round(t_mog, 4)},
    }  # fmt: skip


def timing(repeats: int = 5) -> dict:
    """768x576 x 3 frames (vtest), best of ``repeats``, ours against MOG2."""
    frames = _frames(DATA / "vtest/vtest.avi")
    ims = [frames[k] for k in (0, 160, 320)]
    best = {"separation": np.inf, "herley": np.inf, "mog2": np.inf}
    for _ in range(repeats):
        t = time.perf_counter()
        remove_occlusions(ims)
        best["separation"] = min(best["separation"], time.perf_counter() - t)
        t = time.perf_counter()
        remove_occlusions(ims, params=OcclusionParams(separation=False))
        best["herley"] = min(best["herley"], time.perf_counter() - t)
        t = time.perf_counter()
        mog = cv2.createBackgroundSubtractorMOG2()
        for im in ims:
            mog.apply(im)
        mog.getBackgroundImage()
        best["mog2"] = min(best["mog2"], time.perf_counter() - t)
    out = {k: round(v, 4) for k, v in best.items()}
    out["ratio_separation_to_mog2"] = round(best["separation"] / best["mog2"], 1)
    return out


def synthetic(n_photos: int, seeds: int = 12) -> dict:
    rows = {"separation": [], "herley": [], "median": []}
    rec, prec = [], []
    for seed in range(seeds):
        s = planted_photos(n_photos=n_photos, single=3, overlap=2, touch=2, everywhere=1,
                           seed=seed)  # fmt: skip
        seen = ~s.never_seen
        sep = remove_occlusions(list(s.photos))
        her = remove_occlusions(list(s.photos), params=OcclusionParams(separation=False))
        med = np.median(s.photos, axis=0)
        for k, img in (("separation", sep.image), ("herley", her.image), ("median", med)):
            mse = np.mean((img[seen].astype(float) - s.background[seen]) ** 2)
            rows[k].append(10 * np.log10(255.0**2 / mse))
        n, lab = cv2.connectedComponents(s.never_seen.astype(np.uint8))
        rec += [bool(sep.unresolved[lab == k].mean() >= 0.5) for k in range(1, n)]
        prec += [bool(s.never_seen[y : y + h, x : x + w].any())
                 for x, y, w, h in (r.box for r in sep.unresolved_regions)]  # fmt: skip
    return {
        "photos": n_photos, "seeds": seeds,
        "psnr_seen_mean": {k: round(float(np.mean(v)), 2) for k, v in rows.items()},
        "psnr_seen_min": {k: round(float(np.min(v)), 2) for k, v in rows.items()},
        "unresolved_recall": round(float(np.mean(rec)), 3) if rec else None,
        "unresolved_precision": round(float(np.mean(prec)), 3) if prec else None,
        "never_seen_regions": len(rec), "reported_regions": len(prec),
    }  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    out: dict = {"code": code_version(["workers/occlusion_images.py"])}
    if DATA.exists():
        out["real"] = {name: real(name) for name in SCENES}
        out["timing_768x576x3"] = timing()
    else:
        print(f"real footage absent ({DATA}): skipped", file=sys.stderr)
    out["synthetic"] = [synthetic(2), synthetic(3)]
    text = json.dumps(out, indent=2)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")


if __name__ == "__main__":
    main()
