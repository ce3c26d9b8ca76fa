"""Vertical-cylinder fits of k-NN regions: features for trunks and poles (beyond the thesis).

A trunk or a pole seen by a scanner is an arc of a circle in plan (radius
0.05-0.5 m) stacked over height; a wall is a line in plan, a crown or a bush a
cloud. Thesis ch. 5's features (saliency, |n_z|, height, spin images) and the
multi-scale eigen-features cannot tell a trunk's arc from a wall's strip at the
scales where a trunk has enough points (issue 18: trunks were taken for
man-made, IoU 0.11 on another simulator's scans).

:func:`cylinder_features` fits a circle to the plan (x, y) of each region by
algebraic least squares (Kasa 1976: ``x^2 + y^2 + D x + E y + F = 0``, one
3 x 3 normal system per region, solved batched), and returns

* ``log r``: the log of the fitted radius in metres, clipped to
  [``LOG_R_MIN``, ``LOG_R_MAX``] (a wall's strip fits a huge circle, a
  degenerate region the largest value);
* the RMS of the radial residuals ``| |p - c| - r |`` over the region's plan
  spread ``sqrt(var x + var y)``: near 0 on an arc or a line, about 0.5 and
  more in a cloud;
* the share of the circle's angle that the region's points cover, in [0, 1]
  (``ARC_BINS`` angular bins about the fitted centre that hold a point): about
  1/2 for a trunk seen from one side, small for a wall's strip (a short arc of
  a huge circle).
"""

from __future__ import annotations

import numpy as np

from .errors import ShapeError
from .neighbours import Neighbourhoods

__all__ = ["ARC_BINS", "CYLINDER_NAMES", "LOG_R_MAX", "LOG_R_MIN", "cylinder_features"]

LOG_R_MIN = float(np.log(0.01))  # 1 cm
LOG_R_MAX = float(np.log(100.0))  # 100 m: a line, for a region a few metres across
ARC_BINS = 16
CYLINDER_NAMES = ("cyl_logr", "cyl_res", "cyl_arc")


def cylinder_features(xyz: np.ndarray, regions: Neighbourhoods) -> np.ndarray:
    """Circle fit of each region's plan: log radius, relative residual, arc share.

    Parameters
    ----------
    xyz : (n, 3) float array
        The points, metres.
    regions : Neighbourhoods
        CSR regions (``indptr``, ``indices``) into ``xyz``. A region of fewer
        than 3 points, or whose plan is one line (or one point), fits no circle:
        ``LOG_R_MAX``, its distance spread about the line, 0.

    Returns
    -------
    (m, 3) float64, finite: ``cyl_logr`` in [LOG_R_MIN, LOG_R_MAX], ``cyl_res``
    >= 0, ``cyl_arc`` in [0, 1].
    """
    p = np.asarray(xyz, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ShapeError(f"xyz must have shape (n, 3), got {p.shape}")
    ip = np.asarray(regions.indptr, dtype=np.int64)
    idx = np.asarray(regions.indices, dtype=np.int64)
    m = ip.size - 1
    out = np.zeros((m, 3))
    out[:, 0] = LOG_R_MAX
    if m <= 0 or idx.size == 0:
        return out
    counts = np.diff(ip)
    owner = np.repeat(np.arange(m), counts)
    ok = counts >= 3
    nn = np.maximum(counts, 1).astype(np.float64)

    def mean(v: np.ndarray) -> np.ndarray:
        return np.bincount(owner, weights=v, minlength=m) / nn

    xy = p[idx, :2]
    centroid = np.c_[mean(xy[:, 0]), mean(xy[:, 1])]
    u = xy - centroid[owner]
    x, y = u[:, 0], u[:, 1]
    zz = x * x + y * y
    mxx, myy, mxy = mean(x * x), mean(y * y), mean(x * y)
    mxz, myz, mzz = mean(x * zz), mean(y * zz), mean(zz * zz)
    cx, cy, r = _taubin(mxx, myy, mxy, mxz, myz, mzz)
    # the plan's principal variances: a region on one line (or one point) fits no circle
    half_gap = np.sqrt(0.25 * (mxx - myy) ** 2 + mxy**2)
    major = 0.5 * (mxx + myy) + half_gap
    minor = np.maximum(0.5 * (mxx + myy) - half_gap, 0.0)
    colinear = minor <= 1e-12 * np.maximum(major, 1e-300)
    big = ~np.isfinite(r) | (r > np.exp(LOG_R_MAX)) | ~ok | colinear
    logr = np.where(big, LOG_R_MAX, np.log(np.clip(r, np.exp(LOG_R_MIN), np.exp(LOG_R_MAX))))
    cx, cy, r = (np.where(big, 0.0, v) for v in (cx, cy, r))
    spread2 = mxx + myy  # mean squared plan offset
    # residuals and arc cover about the fitted centre
    du = u - np.c_[cx, cy][owner]
    dist = np.sqrt((du**2).sum(axis=1))
    # a line (radius past LOG_R_MAX): the residual is the distance to the region's
    # principal line, i.e. the minor plan spread
    res_line = np.sqrt(minor)
    rms = np.where(big, res_line, np.sqrt(mean((dist - r[owner]) ** 2)))
    spread = np.sqrt(spread2)
    rel = np.where(ok & (spread > 0), rms / np.where(spread > 0, spread, 1.0), 0.0)
    ang = np.arctan2(du[:, 1], du[:, 0])
    b = np.minimum(((ang + np.pi) / (2 * np.pi) * ARC_BINS).astype(np.int64), ARC_BINS - 1)
    hit = np.zeros((m, ARC_BINS), dtype=bool)
    hit[owner, b] = True
    arc = hit.sum(axis=1) / ARC_BINS
    out[:, 0] = logr
    out[:, 1] = np.where(ok, np.minimum(rel, 10.0), 0.0)
    out[:, 2] = np.where(big, 0.0, arc)
    return out


def _taubin(
    mxx: np.ndarray,
    myy: np.ndarray,
    mxy: np.ndarray,
    mxz: np.ndarray,
    myz: np.ndarray,
    mzz: np.ndarray,
    *,
    iterations: int = 30,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Taubin's circle fit (1991) from centred plan moments, batched.

    The fit is the root nearest 0 of a cubic in the eigenvalue, found by Newton's
    method from 0 (the scheme of Chernov's "Circular and Linear Regression",
    2010, ch. 5); unlike the algebraic (Kasa) fit it is not biased towards small
    circles, and a straight line gives a radius that goes to infinity (here: inf).
    Returns the centre (relative to the centroid) and the radius.
    """
    mz = mxx + myy
    cov = mxx * myy - mxy * mxy
    a3 = 4.0 * mz
    a2 = -3.0 * mz * mz - mzz
    a1 = mzz * mz + 4.0 * cov * mz - mxz * mxz - myz * myz - mz * mz * mz
    a0 = mxz * mxz * myy + myz * myz * mxx - mzz * cov - 2.0 * mxz * myz * mxy + mz * mz * cov
    xr = np.zeros_like(mz)
    yv = np.full_like(mz, np.inf)
    live = np.ones(mz.shape, dtype=bool)
    for _ in range(iterations):
        if not live.any():
            break
        ynew = a0 + xr * (a1 + xr * (a2 + xr * a3))
        diverged = live & (np.abs(ynew) > np.abs(yv))
        xr = np.where(diverged, 0.0, xr)
        live &= ~diverged
        dy = a1 + xr * (2.0 * a2 + 3.0 * a3 * xr)
        with np.errstate(divide="ignore", invalid="ignore"):
            step = np.where(live & (dy != 0), ynew / dy, 0.0)
        xnew = xr - step
        done = live & (np.abs(step) <= 1e-12 * np.maximum(np.abs(xnew), 1e-300))
        bad = live & ((xnew < 0) | ~np.isfinite(xnew))
        xr = np.where(live & ~bad, xnew, np.where(bad, 0.0, xr))
        yv = np.where(live, ynew, yv)
        live &= ~(done | bad)
    det = xr * xr - xr * mz + cov
    with np.errstate(divide="ignore", invalid="ignore"):
        cx = (mxz * (myy - xr) - myz * mxy) / det / 2.0
        cy = (myz * (mxx - xr) - mxz * mxy) / det / 2.0
        r = np.sqrt(cx * cx + cy * cy + mz)
    r = np.where(np.isfinite(r), r, np.inf)
    return np.nan_to_num(cx), np.nan_to_num(cy), r
