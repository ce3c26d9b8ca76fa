"""Region covariance of support regions and its eigen-decomposition (thesis 3.2).

The region covariance of a point p is the covariance of the points of its
support region (k nearest neighbours, a fixed radius, or an adaptive radius);
its eigenvalues l1 >= l2 >= l3 and eigenvectors feed the saliency features
(eqs 3-1, 3-2) and the total-least-squares normal (eq 3-3). Everything here is
batched over all points: sums over CSR neighbourhoods with ``np.add.reduceat``
(a dense einsum for fixed k) and batched LAPACK eigen-decompositions, in
float64 with each region centred on its point.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import ShapeError
from .neighbours import Neighbourhoods

__all__ = ["RegionCovariance", "eigh3", "region_covariance"]


@dataclass(frozen=True)
class RegionCovariance:
    """Covariance of each point's support region.

    Attributes
    ----------
    eigenvalues : (n, 3) float64
        l1 >= l2 >= l3 >= 0 (m^2); zeros for regions of fewer than 2 points.
    eigenvectors : (n, 3, 3) float64
        Column ``j`` is the unit eigenvector of ``eigenvalues[:, j]``.
    centroid : (n, 3) float64
    count : (n,) int64
        Points in the region.
    radius : (n,) float64
        Region size r (metres), the distance to the farthest neighbour used.
    """

    eigenvalues: np.ndarray
    eigenvectors: np.ndarray
    centroid: np.ndarray
    count: np.ndarray
    radius: np.ndarray

    @property
    def normals(self) -> np.ndarray:
        """Eigenvector of the smallest eigenvalue (eq 3-3), unoriented."""
        return self.eigenvectors[:, :, 2]


def _cov_sums(
    xyz: np.ndarray,
    centres: np.ndarray,
    nb: Neighbourhoods,
    lo: int,
    hi: int,
    weights: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Covariance matrices and centroids of regions lo..hi (entries centred on p)."""
    a, b = int(nb.indptr[lo]), int(nb.indptr[hi])
    counts = np.diff(nb.indptr[lo : hi + 1])
    m = hi - lo
    k0 = int(counts[0]) if m else 0
    if weights is not None:
        return _weighted_cov(xyz, centres, nb, lo, hi, weights[a:b])
    if m and k0 > 0 and np.all(counts == k0):  # fixed k: dense (m, k, 3) is faster
        g = xyz[nb.indices[a:b]].reshape(m, k0, 3) - centres[lo:hi, None, :]
        mean = g.mean(axis=1)
        g -= mean[:, None, :]
        cov = np.einsum("nki,nkj->nij", g, g, optimize=True) / k0
        return cov, mean + centres[lo:hi], counts
    return _weighted_cov(xyz, centres, nb, lo, hi, np.ones(b - a))


def _weighted_cov(
    xyz: np.ndarray, centres: np.ndarray, nb: Neighbourhoods, lo: int, hi: int, w: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Weighted covariance (entry weights >= 0) of regions lo..hi."""
    a, b = int(nb.indptr[lo]), int(nb.indptr[hi])
    counts = np.diff(nb.indptr[lo : hi + 1])
    m = hi - lo
    owners = np.repeat(np.arange(m), counts)
    d = xyz[nb.indices[a:b]] - centres[lo + owners]
    prods = np.empty((b - a, 10))
    prods[:, 0] = w
    prods[:, 1:4] = d * w[:, None]
    prods[:, 4] = w * d[:, 0] * d[:, 0]
    prods[:, 5] = w * d[:, 1] * d[:, 1]
    prods[:, 6] = w * d[:, 2] * d[:, 2]
    prods[:, 7] = w * d[:, 0] * d[:, 1]
    prods[:, 8] = w * d[:, 0] * d[:, 2]
    prods[:, 9] = w * d[:, 1] * d[:, 2]
    sums = np.zeros((m, 10))
    nz = counts > 0
    if nz.any():
        sums[nz] = np.add.reduceat(prods, (nb.indptr[lo:hi] - a)[nz], axis=0)
    sw = np.where(sums[:, 0] > 0, sums[:, 0], 1.0)[:, None]
    mean = sums[:, 1:4] / sw
    s2 = sums[:, 4:10] / sw
    cov = np.empty((m, 3, 3))
    cov[:, 0, 0] = s2[:, 0] - mean[:, 0] ** 2
    cov[:, 1, 1] = s2[:, 1] - mean[:, 1] ** 2
    cov[:, 2, 2] = s2[:, 2] - mean[:, 2] ** 2
    cov[:, 0, 1] = cov[:, 1, 0] = s2[:, 3] - mean[:, 0] * mean[:, 1]
    cov[:, 0, 2] = cov[:, 2, 0] = s2[:, 4] - mean[:, 0] * mean[:, 2]
    cov[:, 1, 2] = cov[:, 2, 1] = s2[:, 5] - mean[:, 1] * mean[:, 2]
    return cov, mean + centres[lo:hi], counts


def eigh3(cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eigen-decomposition of symmetric 3 x 3 matrices, eigenvalues descending.

    Batched LAPACK (``numpy.linalg.eigh``); a vectorised closed-form solver
    was measured slower here (0.36 s against 0.18 s for 200 k matrices).

    Returns
    -------
    w : (n, 3) float64, descending
    v : (n, 3, 3) float64, ``v[:, :, j]`` the unit eigenvector of ``w[:, j]``
    """
    a = np.asarray(cov, dtype=np.float64)
    if a.ndim != 3 or a.shape[1:] != (3, 3):
        raise ShapeError(f"cov must have shape (n, 3, 3), got {a.shape}")
    if a.shape[0] == 0:
        return np.zeros((0, 3)), np.zeros((0, 3, 3))
    w, v = np.linalg.eigh(a)
    return w[:, ::-1].copy(), v[:, :, ::-1].copy()


def region_covariance(
    xyz: np.ndarray,
    *,
    neighbourhoods: Neighbourhoods,
    centres: np.ndarray | None = None,
    weights: np.ndarray | None = None,
    chunk: int = 131_072,
) -> RegionCovariance:
    """Region covariance of support regions (thesis 3.2).

    Parameters
    ----------
    xyz : (n, 3) float array
        All points (the neighbourhoods index into it).
    neighbourhoods : Neighbourhoods
        One support region per point of ``xyz`` (k-NN, fixed or adaptive
        radius), or per centre when ``centres`` is given (e.g. super-voxels).
    centres : (m, 3) float array, optional
        The region centres (default: ``xyz``, one region per point). Entries
        are centred on them before summing, which keeps float64 precision at
        large (UTM) coordinates.
    weights : (nnz,) float array, >= 0, optional
        A weight per neighbourhood entry (a weighted covariance, used by the
        robust normals); default: all 1.
    chunk : int, default 131072
        Points processed at once (bounds memory, not the result).

    Returns
    -------
    RegionCovariance
        Eigenvalues are clipped at 0 (round-off can make the smallest slightly
        negative); regions of 0 or 1 points have zero covariance.
    """
    pts = np.asarray(xyz, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ShapeError(f"xyz must have shape (n, 3), got {pts.shape}")
    nb = neighbourhoods
    ctr = pts if centres is None else np.asarray(centres, dtype=np.float64)
    if ctr.ndim != 2 or ctr.shape[1] != 3:
        raise ShapeError(f"centres must have shape (m, 3), got {ctr.shape}")
    if nb.n != ctr.shape[0]:
        raise ShapeError(f"{nb.n} neighbourhoods for {ctr.shape[0]} regions")
    n = ctr.shape[0]
    wts = None
    if weights is not None:
        wts = np.asarray(weights, dtype=np.float64)
        if wts.shape != nb.indices.shape or (
            wts.size and (wts.min() < 0 or not np.isfinite(wts).all())
        ):
            raise ShapeError(f"weights must be {nb.indices.shape} finite values >= 0")
    w = np.zeros((n, 3))
    v = np.zeros((n, 3, 3))
    cen = np.zeros((n, 3))
    cnt = np.zeros(n, dtype=np.int64)
    for lo in range(0, n, chunk):
        hi = min(n, lo + chunk)
        cov, mean, counts = _cov_sums(pts, ctr, nb, lo, hi, wts)
        wi, vi = eigh3(cov)
        w[lo:hi], v[lo:hi], cen[lo:hi], cnt[lo:hi] = wi, vi, mean, counts
    np.clip(w, 0.0, None, out=w)
    return RegionCovariance(w, v, cen, cnt, np.asarray(nb.radius, dtype=np.float64))
