"""Synthetic photos of one viewpoint with planted occluders (thesis 2.5, test truth).

A textured background (smooth colour waves, fine texture, sensor noise) is seen
M times; each photo has passers-by planted on it, elliptic blobs of a random
colour and texture:

* ``single``: occluders each in one photo only;
* ``overlap``: pairs of occluders in two photos that overlap by a fraction of
  their width (the case Herley's method fails on, thesis fig 2-14);
* ``touch``: pairs in two photos that touch along a line without overlapping
  (the second one cut by the first: no pixel occluded twice, all were seen);
* ``everywhere``: one occluder at the same place in every photo, each time of
  another colour: the background there is never seen.

The truth returned is the background and each photo's occluder mask, so a test
knows which regions were never seen (occluded in every photo).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["PlantedPhotos", "planted_photos"]


@dataclass(frozen=True)
class PlantedPhotos:
    """Photos (M, H, W, 3) uint8, their background (H, W, 3) float64 and the
    occluder mask of each photo (M, H, W) bool."""

    photos: np.ndarray
    background: np.ndarray
    masks: np.ndarray

    @property
    def never_seen(self) -> np.ndarray:
        """(H, W) pixels occluded in every photo."""
        return np.asarray(self.masks.all(axis=0))


#: colours of the occluders in every photo: far from each other and the background
_LOUD = ((240, 240, 40), (20, 20, 110), (40, 240, 240), (110, 20, 20), (240, 40, 240))


def _blob(h: int, w: int, cy: float, cx: float, ry: float, rx: float) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w]
    return ((yy - cy) / ry) ** 2 + ((xx - cx) / rx) ** 2 <= 1.0


def planted_photos(
    height: int = 144,
    width: int = 192,
    n_photos: int = 2,
    *,
    single: int = 2,
    overlap: int = 1,
    touch: int = 1,
    everywhere: int = 1,
    noise: float = 1.5,
    seed: int = 0,
) -> PlantedPhotos:
    """Photos of one textured background with planted occluders (module notes).

    Parameters
    ----------
    height, width : int >= 48
        Pixels.
    n_photos : int >= 2
    single, overlap, touch, everywhere : int >= 0
        How many occluders (pairs for overlap and touch) of each kind.
    noise : float >= 0
        Sensor noise, grey levels (standard deviation).
    seed : int
    """
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float64)
    bg = np.empty((height, width, 3))
    for c in range(3):
        v = 110.0 + 10.0 * c
        for _ in range(3):
            k = rng.uniform(0.02, 0.12, 2)
            v = v + rng.uniform(15, 35) * np.sin(k[0] * xx + k[1] * yy + rng.uniform(0, 6.3))
        bg[..., c] = v
    bg += rng.normal(0, 4.0, (height, width, 1)).repeat(3, axis=2) * 0.5  # fine texture
    photos = np.repeat(bg[None], n_photos, axis=0) + rng.normal(0, noise, (n_photos, *bg.shape))
    masks = np.zeros((n_photos, height, width), bool)
    # the occluders' places: a grid of cells, one occluder (or pair) per cell
    kinds = ["single"] * single + ["overlap"] * overlap + ["touch"] * touch
    kinds += ["everywhere"] * everywhere
    cols = max(1, int(np.ceil(np.sqrt(len(kinds) * width / height))))
    rows = max(1, int(np.ceil(len(kinds) / cols)))
    ch, cw = height / rows, width / cols
    cells = rng.permutation(rows * cols)[: len(kinds)]

    def paint(i: int, m: np.ndarray, colour: np.ndarray | None = None) -> None:
        colour = rng.uniform(20, 235, 3) if colour is None else colour
        tex = rng.normal(0, 8.0, (height, width, 1))
        photos[i][m] = (colour + tex)[m]
        masks[i] |= m

    for kind, cell in zip(kinds, cells, strict=True):
        r0, c0 = (cell // cols) * ch, (cell % cols) * cw
        ry, rx = 0.36 * ch, 0.16 * cw
        cy, cx = r0 + ch / 2, c0 + cw / 2
        if kind == "single":
            paint(int(rng.integers(n_photos)), _blob(height, width, cy, cx, ry, rx))
        elif kind == "everywhere":
            # colours far from each other (else it is a static occluder, consistent
            # across photos, which stays by design) and from the background (else
            # its boundary cannot tell it from the background)
            first = int(rng.integers(len(_LOUD)))
            for i in range(n_photos):
                loud = np.array(_LOUD[(first + i) % len(_LOUD)], float)
                paint(i, _blob(height, width, cy, cx, ry, rx), loud)
        else:
            i, j = rng.choice(n_photos, 2, replace=False)
            shift = 1.4 * rx if kind == "overlap" else 1.0 * rx
            a = _blob(height, width, cy, cx - shift / 2, ry, rx)
            b = _blob(height, width, cy, cx + shift / 2, ry, rx)
            if kind == "touch":
                b &= ~a
            paint(int(i), a)
            paint(int(j), b)
    return PlantedPhotos(np.clip(np.rint(photos), 0, 255).astype(np.uint8), bg, masks)
