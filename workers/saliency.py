"""Saliency features of a region covariance (thesis 3.2, eqs 3-1 and 3-2).

With l1 >= l2 >= l3 the eigenvalues of the region covariance and r the size of
the support region (distance to its farthest point):

* saliency (Lalonde et al., eq 3-1): clutter-ness ``l3``, surface-ness
  ``l2 - l3``, curve-ness ``l1 - l2``;
* normalised saliency (the thesis, eq 3-2): clutter-ness ``log(l3)``,
  surface-ness ``log(l2 / r - l3)``, curve-ness ``log(l1 / r - l2 / r)``. The
  two largest eigenvalues, which grow with the region for planes and lines,
  are divided by r; the smallest, which measures noise or clutter, is not.
  This makes the features invariant to the adaptive region size.

Guarding (eq 3-2 is undefined for non-positive arguments): every log argument
is clamped from below to ``floor`` (default 1e-12, in the argument's unit), so
a perfect plane (l3 = 0), a perfect line (l2 = l3 = 0) or a single point (all
zero, r = 0, where r is replaced by ``floor`` too) gives ``log(floor)``, a
finite value: no NaN or inf ever leaves this module.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import ParameterError, ShapeError

__all__ = ["SALIENCY_NAMES", "normalised_saliency", "saliency"]

SALIENCY_NAMES = ("clutterness", "surfaceness", "curveness")
SALIENCY_FLOOR = 1e-12  # default lower clamp of the log arguments of eq 3-2 (and of r)


def _check(eigenvalues: np.ndarray) -> np.ndarray:
    w = np.asarray(eigenvalues, dtype=np.float64)
    if w.ndim != 2 or w.shape[1] != 3:
        raise ShapeError(f"eigenvalues must have shape (n, 3), got {w.shape}")
    if w.size and not np.isfinite(w).all():
        raise ShapeError("eigenvalues must be finite")
    return w


def saliency(eigenvalues: np.ndarray) -> np.ndarray:
    """Saliency features (eq 3-1): (l3, l2 - l3, l1 - l2), shape (n, 3).

    Parameters
    ----------
    eigenvalues : (n, 3) float array
        l1 >= l2 >= l3 (m^2), as from :func:`workers.covariance.region_covariance`.
    """
    w = _check(eigenvalues)
    return np.stack([w[:, 2], w[:, 1] - w[:, 2], w[:, 0] - w[:, 1]], axis=1)


@dataclass(frozen=True)
class _Floor:
    value: float

    def __post_init__(self) -> None:
        if not (np.isfinite(self.value) and self.value > 0):
            raise ParameterError(f"floor={self.value!r} must be a finite number > 0")


def normalised_saliency(
    eigenvalues: np.ndarray, radius: np.ndarray, *, floor: float = SALIENCY_FLOOR
) -> np.ndarray:
    """Normalised saliency (eq 3-2), shape (n, 3), always finite.

    Parameters
    ----------
    eigenvalues : (n, 3) float array
        l1 >= l2 >= l3 (m^2).
    radius : (n,) float array, metres, >= 0
        Size r of each support region.
    floor : float, > 0, default 1e-12
        Lower clamp of every log argument (and of r); see the module notes.

    Returns
    -------
    (n, 3) float64
        (log l3, log(l2/r - l3), log(l1/r - l2/r)).
    """
    w = _check(eigenvalues)
    fl = _Floor(float(floor)).value
    r = np.asarray(radius, dtype=np.float64)
    if r.shape != (w.shape[0],):
        raise ShapeError(f"radius must have shape ({w.shape[0]},), got {r.shape}")
    if r.size and (not np.isfinite(r).all() or r.min() < 0):
        raise ShapeError("radius must be finite and >= 0")
    r = np.maximum(r, fl)
    l1, l2, l3 = w[:, 0], w[:, 1], w[:, 2]
    out = np.empty_like(w)
    out[:, 0] = np.log(np.maximum(l3, fl))
    out[:, 1] = np.log(np.maximum(l2 / r - l3, fl))
    out[:, 2] = np.log(np.maximum((l1 - l2) / r, fl))
    return out
