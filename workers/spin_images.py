"""Spin images: a small, rotation-invariant descriptor of the shape around a point.

Thesis 3.1 lists spin images (its refs [37-39]) among the existing point
features for urban classification, 4.2.1 cites them as the cylindrical region
descriptor (ref [49]), and ch. 5 (method summary) uses them beside normalised
saliency, |n_z|, height and normalised colour as a classifier feature.

The spin image of Johnson & Hebert (A. E. Johnson and M. Hebert, "Using spin
images for efficient object recognition in cluttered 3D scenes", IEEE PAMI
21(5):433-449, 1999) of an oriented point (p, n) maps each neighbour x to the
cylindrical coordinates about the normal line::

    beta  = n . (x - p)                               signed height along n
    alpha = sqrt(|x - p|^2 - beta^2)                  distance from the normal line

and accumulates them in a 2-D histogram. It does not depend on rotations about
n (nor on any rigid motion of the scene with its normals). Here the histogram
covers ``alpha in [0, R]`` x ``beta in [-R, R]`` with ``R`` a fixed support or
each point's own neighbourhood radius (the adaptive super-voxel radius of
ch. 4), nearest-bin counting (J&H spread each point bilinearly over four bins;
at 5 x 5 bins that blur is not needed) and no support-angle test (neighbour
normals are not required). All CSR entries are binned at once (1-D
gathers per coordinate, one ``bincount`` of ``owner * n_bins + bin``), in
slices of ``_CHUNK`` entries to bound the memory.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from .errors import ShapeError
from .neighbours import Neighbourhoods
from .params import Params, flag, integer, number, optional, param

__all__ = ["SpinImageParams", "spin_image_names", "spin_images"]

MAX_BINS = 64
"""Upper bound of ``alpha_bins`` and ``beta_bins``."""

_CHUNK = 1 << 18
"""CSR entries binned per slice (about 30 MB of temporaries; larger slices are no faster)."""

_EDGE_TOL = 1e-9
"""Relative slack at the support edge, so that the neighbour which defines the
neighbourhood radius is not lost to rounding."""


@dataclass(frozen=True)
class SpinImageParams(Params):
    """Parameters of :func:`spin_images` (each field's declaration gives its unit and
    range)."""

    SECTION: ClassVar[str] = "spin_images"
    alpha_bins: int = param(
        5, integer(1, MAX_BINS), source="ch. 5 feature list (Johnson & Hebert 1999)",
        doc="Radial bins over alpha in [0, R] (distance from the normal line), each "
        "R / alpha_bins wide. 5 x 5 keeps the feature small beside the other ch. 5 "
        "features; J&H use 10-20 bins a side for object recognition, not the task here.",
    )  # fmt: skip
    beta_bins: int = param(
        5, integer(1, MAX_BINS), source="ch. 5 feature list (Johnson & Hebert 1999)",
        doc="Elevation bins over beta in [-R, R] (signed height along the normal), each "
        "2 R / beta_bins wide. An odd count centres a bin on the tangent plane (beta = 0); "
        "an even one puts the plane on the edge of the two middle bins.",
    )  # fmt: skip
    support: float | None = param(
        None, optional(number(0, lo_open=True)), unit="metres", source="4.2 (adaptive support)",
        doc="Support radius R of every image (J&H's image width); None uses each point's own "
        "neighbourhood radius (Neighbourhoods.radius), so the image adapts to the support "
        "region as the super-voxel radius of ch. 4 does.",
    )  # fmt: skip
    normalise: bool = param(
        True, flag(), source="Johnson & Hebert 1999 (normalised before comparison)",
        doc="Divide each image by its total so it sums to 1 and does not depend on the point "
        "density (images without any binned neighbour stay 0); false: raw counts.",
    )  # fmt: skip

    @property
    def n_bins(self) -> int:
        """Length of one image, ``alpha_bins * beta_bins``."""
        return self.alpha_bins * self.beta_bins


def spin_image_names(params: SpinImageParams | None = None) -> list[str]:
    """Column names of :func:`spin_images`, ``"spin_a{i}_b{j}"`` in row-major (alpha, beta) order.

    Parameters
    ----------
    params : SpinImageParams, default SpinImageParams()
        Only the bin counts are used.
    """
    p = SpinImageParams() if params is None else params
    return [f"spin_a{i}_b{j}" for i in range(p.alpha_bins) for j in range(p.beta_bins)]


def _check_neighbourhoods(nb: Neighbourhoods, m: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    indptr = np.asarray(nb.indptr)
    indices = np.asarray(nb.indices)
    if indptr.shape != (m + 1,) or not np.issubdtype(indptr.dtype, np.integer):
        raise ShapeError(f"neighbourhoods.indptr must be ({m + 1},) integers, got {indptr.shape}")
    if indices.ndim != 1 or not np.issubdtype(indices.dtype, np.integer):
        raise ShapeError(f"neighbourhoods.indices must be 1-D integers, got {indices.shape}")
    if indptr[0] != 0 or indptr[-1] != indices.shape[0] or np.any(np.diff(indptr) < 0):
        raise ShapeError(
            "neighbourhoods.indptr must rise from 0 to len(indices) "
            f"({indices.shape[0]}), got {indptr[0]}..{indptr[-1]}"
        )
    if indices.size and (indices.min() < 0 or indices.max() >= n):
        raise ShapeError(f"neighbourhoods.indices must lie in 0..{n - 1}")
    return indptr.astype(np.int64, copy=False), indices.astype(np.int64, copy=False)


def spin_images(
    xyz: np.ndarray,
    normals: np.ndarray,
    *,
    neighbourhoods: Neighbourhoods,
    params: SpinImageParams | None = None,
    centres: np.ndarray | None = None,
) -> np.ndarray:
    """Spin image of every point (or of every segment centre) from its neighbours.

    For the base point p with unit normal n and each neighbour x of p,
    ``beta = n . (x - p)`` and ``alpha = sqrt(|x - p|^2 - beta^2)``; the image
    is the 2-D histogram of (alpha, beta) over ``alpha in [0, R]``,
    ``beta in [-R, R]`` with ``alpha_bins x beta_bins`` equal bins, flattened
    row-major: column ``i * beta_bins + j`` counts alpha bin i, beta bin j
    (names from :func:`spin_image_names`). Neighbours beyond the support are
    dropped; those exactly on its edge are kept (the intervals are closed, as
    in ``np.histogram2d``): ``alpha = R`` or ``beta = R`` go to the last bin,
    so the farthest neighbour, which defines R when R is the neighbourhood
    radius, is not lost.

    Parameters
    ----------
    xyz : (n, 3) float array, metres
        All points; neighbourhood indices point into it. Finite.
    normals : (m, 3) float array
        Normal of each base point (``m = n`` unless ``centres`` is given); any
        length, normalised here. The sign matters: flipping n mirrors the
        image along beta. A NaN/inf or zero normal (no normal estimated) gives
        an all-zero image.
    neighbourhoods : Neighbourhoods
        ``m`` CSR neighbourhoods into ``xyz`` (``knn``/``radius_neighbourhoods``
        of ``workers.neighbours``; with ``query=centres`` for segments).
    params : SpinImageParams, default SpinImageParams()
        Bin counts, support radius and normalisation.
    centres : (m, 3) float array, metres, optional
        Base points of the images, e.g. super-voxel mid-points (per-segment
        images). Default: ``xyz`` itself, and then point p's own entry
        (index p in its neighbourhood) is skipped; with ``centres`` nothing
        is skipped.

    Returns
    -------
    (m, alpha_bins * beta_bins) float32
        Non-negative; rows sum to 1 (``normalise``) or are counts. All zero
        for a point with no neighbour besides itself, no neighbour inside the
        support, a support radius of 0 (e.g. all neighbours duplicates of p),
        or no valid normal. Never NaN or inf.
    """
    p = SpinImageParams() if params is None else params
    pts = np.asarray(xyz, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ShapeError(f"xyz must have shape (n, 3), got {pts.shape}")
    if pts.size and not np.isfinite(pts).all():
        raise ShapeError("xyz holds non-finite coordinates")
    if centres is None:
        base, self_skip = pts, True
    else:
        base, self_skip = np.asarray(centres, dtype=np.float64), False
        if base.ndim != 2 or base.shape[1] != 3:
            raise ShapeError(f"centres must have shape (m, 3), got {base.shape}")
        if base.size and not np.isfinite(base).all():
            raise ShapeError("centres holds non-finite coordinates")
    m, n = base.shape[0], pts.shape[0]
    nrm = np.asarray(normals, dtype=np.float64)
    if nrm.shape != (m, 3):
        raise ShapeError(f"normals must have shape ({m}, 3), got {nrm.shape}")
    indptr, indices = _check_neighbourhoods(neighbourhoods, m, n)

    if p.support is None:
        rad = np.asarray(neighbourhoods.radius, dtype=np.float64)
        if rad.shape != (m,):
            raise ShapeError(f"neighbourhoods.radius must have shape ({m},), got {rad.shape}")
        if m and not (np.isfinite(rad).all() and rad.min() >= 0):
            raise ShapeError("neighbourhoods.radius must be finite and >= 0 metres")
    else:
        rad = np.full(m, p.support)

    # unit normals (scaled by the largest component first: no overflow/underflow);
    # rows without a usable normal or support get no image
    with np.errstate(invalid="ignore"):
        scale = np.abs(nrm).max(axis=1, initial=0.0)
    ok = np.isfinite(scale) & (scale > 0) & (rad > 0)
    unit = np.zeros((m, 3))
    np.divide(nrm, scale[:, None], out=unit, where=ok[:, None])
    unit /= np.maximum(np.sqrt(np.einsum("ij,ij->i", unit, unit)), 1.0)[:, None]
    inv_r = np.zeros(m)
    np.divide(1.0, rad, out=inv_r, where=ok)

    na, nb_ = p.alpha_bins, p.beta_bins
    nbins = na * nb_
    pc = np.ascontiguousarray(pts.T)  # per-coordinate columns: 1-D gathers are fast
    bc = np.ascontiguousarray(base.T)
    uc = np.ascontiguousarray((unit * inv_r[:, None]).T)  # n / R
    img = np.zeros((m, nbins), dtype=np.float64)
    nnz = indices.shape[0]
    lim = 1.0 + _EDGE_TOL
    lim2 = lim * lim
    for lo in range(0, nnz, _CHUNK):
        hi = min(lo + _CHUNK, nnz)
        r0 = int(np.searchsorted(indptr, lo, side="right")) - 1
        r1 = int(np.searchsorted(indptr, hi, side="left"))
        cnt = np.clip(indptr[r0 + 1 : r1 + 1], lo, hi) - np.clip(indptr[r0:r1], lo, hi)
        own = np.repeat(np.arange(r0, r1, dtype=np.int64), cnt)
        idx = indices[lo:hi]
        v = np.zeros(hi - lo)  # beta / R
        s2 = np.zeros(hi - lo)  # |x - p|^2 / R^2
        ir = inv_r[own]
        with np.errstate(over="ignore", invalid="ignore"):  # far points of a tiny R
            for k in range(3):
                dk = np.take(pc[k], idx)
                dk -= np.take(bc[k], own)
                v += dk * np.take(uc[k], own)
                dk *= ir
                s2 += dk * dk
            u2 = s2 - v * v  # (alpha / R)^2
            keep = ok[own] & (u2 <= lim2) & (np.abs(v) <= lim)
        if self_skip:
            keep &= idx != own
        # dropped entries (possibly inf/NaN) -> 0, so that the casts stay quiet
        u = np.sqrt(np.where(keep, np.maximum(u2, 0.0), 0.0))  # alpha / R in [0, 1]
        v = np.where(keep, v + 1.0, 0.0)  # (beta + R) / R in [0, 2]; -1e-9 truncates to 0
        ia = np.minimum((u * na).astype(np.int64), na - 1)
        ib = np.minimum((v * (0.5 * nb_)).astype(np.int64), nb_ - 1)
        # bincount over this slice's rows only; dropped entries go to a spare last key
        dump = (r1 - r0) * nbins
        key = (own - r0) * nbins + ia * nb_ + ib
        key[~keep] = dump
        img[r0:r1] += np.bincount(key, minlength=dump + 1)[:dump].reshape(r1 - r0, nbins)
    if p.normalise:
        tot = img.sum(axis=1, keepdims=True)
        np.divide(img, tot, out=img, where=tot > 0)
    return img.astype(np.float32)
