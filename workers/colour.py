"""Normalised RGB (thesis 2.3, eq 2-3).

``I_R = R / (R + G + B)``, likewise G and B: chromaticity without brightness,
which makes the colour of a surface comparable across scans, photos and shadows.
It is the colour term of the super-voxel radius (eq 4-3) and a feature of the
classifier (ch. 5).
"""

from __future__ import annotations

import numpy as np

from .errors import ShapeError

__all__ = ["normalised_rgb"]


def normalised_rgb(rgb: np.ndarray) -> np.ndarray:
    """Normalised RGB of each point (eq 2-3).

    Parameters
    ----------
    rgb : (n, 3) array of non-negative numbers
        Colours in any unit (uint8, uint16 LAS convention or float); only
        ratios matter.

    Returns
    -------
    (n, 3) float32
        Each row sums to 1. Black points (R + G + B = 0), for which eq 2-3 is
        undefined, get the neutral grey chromaticity (1/3, 1/3, 1/3).
    """
    a = np.asarray(rgb)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ShapeError(f"rgb must have shape (n, 3), got {a.shape}")
    a = a.astype(np.float64, copy=False)
    if a.size and (not np.isfinite(a).all() or a.min() < 0):
        raise ShapeError("rgb must hold finite, non-negative values")
    s = a.sum(axis=1, keepdims=True)
    out = np.full(a.shape, 1.0 / 3.0, dtype=np.float64)
    np.divide(a, s, out=out, where=s > 0)
    return out.astype(np.float32)
