"""Support regions of points: k-nearest, fixed-radius and adaptive neighbourhoods.

Thesis 3.2 (region covariance): the support region of a point p is either its
k nearest neighbours or all points within a distance of p, that distance fixed
or chosen per point (the super-voxel radius of ch. 4). Its size r is the
distance from p to the farthest neighbour used. Every neighbourhood here is a
CSR structure (``indptr``, ``indices``) that includes p itself, plus r.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pgeof
from scipy.spatial import cKDTree

from .errors import ParameterError, ShapeError

__all__ = ["Neighbourhoods", "knn", "radius_neighbourhoods"]


@dataclass(frozen=True)
class Neighbourhoods:
    """Neighbourhoods in CSR form.

    Attributes
    ----------
    indptr : (n + 1,) int64
        Point ``i``'s neighbours are ``indices[indptr[i]:indptr[i + 1]]``.
    indices : (nnz,) integer array (int64, or uint32 from the pgeof k-NN)
        Indices into the point array; each neighbourhood includes its point.
    radius : (n,) float64
        Region size r: distance from the point to its farthest neighbour
        (0 for a point alone).
    """

    indptr: np.ndarray
    indices: np.ndarray
    radius: np.ndarray

    @property
    def n(self) -> int:
        return int(self.indptr.shape[0] - 1)

    @property
    def counts(self) -> np.ndarray:
        return np.diff(self.indptr)

    def owners(self) -> np.ndarray:
        """For every entry of ``indices``, the point whose neighbourhood it is in."""
        return np.repeat(np.arange(self.n, dtype=np.int64), self.counts)


def _check_xyz(xyz: np.ndarray, name: str = "xyz") -> np.ndarray:
    a = np.asarray(xyz, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ShapeError(f"{name} must have shape (n, 3), got {a.shape}")
    if a.size and not np.isfinite(a).all():
        raise ShapeError(f"{name} holds non-finite coordinates")
    return a


def knn(
    xyz: np.ndarray,
    *,
    k: int = 16,
    query: np.ndarray | None = None,
    tree: cKDTree | None = None,
    workers: int = 1,
    backend: str = "scipy",
) -> Neighbourhoods:
    """The ``k`` nearest neighbours of each query point (itself included).

    Parameters
    ----------
    xyz : (n, 3) float array
        The points searched.
    k : int, >= 1, default 16
        Neighbourhood size, the query point included; fewer when ``n < k``.
    query : (m, 3) float array, optional
        Points whose neighbourhoods are wanted (default: ``xyz`` itself).
    tree : scipy.spatial.cKDTree, optional
        A tree already built over ``xyz``.
    workers : int, default 1
        Threads of the k-d tree query (-1: all cores).
    backend : {"scipy", "pgeof"}, default "scipy"
        ``"pgeof"``: its nanoflann k-NN in float32 on coordinates centred on
        the points (4x faster here; ties between equidistant points may be
        ordered differently).

    Returns
    -------
    Neighbourhoods
        ``m`` neighbourhoods of ``min(k, n)`` points each.
    """
    pts = _check_xyz(xyz)
    if int(k) != k or k < 1:
        raise ParameterError(f"k={k!r} must be an integer >= 1")
    q = pts if query is None else _check_xyz(query, "query")
    m, n = q.shape[0], pts.shape[0]
    kk = min(int(k), n)
    if m == 0 or kk == 0:
        return Neighbourhoods(
            np.zeros(m + 1, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros(m)
        )
    if backend == "pgeof":
        c = pts.mean(axis=0)
        p32 = (pts - c).astype(np.float32)
        q32 = p32 if query is None else (q - c).astype(np.float32)
        idx32, d2 = pgeof.knn_search(p32, q32, kk)
        # keep pgeof's uint32 indices (no 8-byte copy of m * k entries)
        indptr = np.arange(0, (m + 1) * kk, kk, dtype=np.int64)
        far = np.sqrt(np.asarray(d2)[:, -1].astype(np.float64))
        return Neighbourhoods(indptr, np.asarray(idx32).reshape(-1), far)
    elif backend == "scipy":
        t = tree if tree is not None else cKDTree(pts)
        dist, idx = t.query(q, k=kk, workers=workers)
        dist = np.asarray(dist).reshape(m, kk)
        idx = np.asarray(idx, dtype=np.int64).reshape(m, kk)
    else:
        raise ParameterError(f"backend={backend!r}; valid: 'scipy' or 'pgeof'")
    indptr = np.arange(0, (m + 1) * kk, kk, dtype=np.int64)
    return Neighbourhoods(indptr, idx.ravel(), dist[:, -1].astype(np.float64))


def radius_neighbourhoods(
    xyz: np.ndarray,
    *,
    radius: float | np.ndarray,
    query: np.ndarray | None = None,
    tree: cKDTree | None = None,
    max_k: int | None = None,
    workers: int = 1,
) -> Neighbourhoods:
    """All points within ``radius`` of each query point (itself included).

    Parameters
    ----------
    xyz : (n, 3) float array
        The points searched.
    radius : float or (m,) float array, metres, > 0
        Fixed radius, or one per query point (an adaptive support region).
    query : (m, 3) float array, optional
        Points whose neighbourhoods are wanted (default: ``xyz`` itself).
    tree : scipy.spatial.cKDTree, optional
        A tree already built over ``xyz``.
    max_k : int, optional
        Keep at most the ``max_k`` nearest points of a neighbourhood.
    workers : int, default 1
        Threads of the k-d tree query.

    Returns
    -------
    Neighbourhoods
        ``radius`` of each is the distance to its farthest kept point.
    """
    pts = _check_xyz(xyz)
    q = pts if query is None else _check_xyz(query, "query")
    m = q.shape[0]
    r = np.broadcast_to(np.asarray(radius, dtype=np.float64), (m,))
    if m and (not np.isfinite(r).all() or r.min() <= 0):
        raise ParameterError("radius must be finite and > 0 metres for every query point")
    if max_k is not None and (int(max_k) != max_k or max_k < 1):
        raise ParameterError(f"max_k={max_k!r} must be an integer >= 1")
    if m == 0 or pts.shape[0] == 0:
        return Neighbourhoods(
            np.zeros(m + 1, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros(m)
        )
    t = tree if tree is not None else cKDTree(pts)
    lists = t.query_ball_point(q, r, workers=workers, return_sorted=False)
    counts = np.fromiter((len(v) for v in lists), dtype=np.int64, count=m)
    indices = (
        np.fromiter((j for v in lists for j in v), dtype=np.int64, count=int(counts.sum()))
        if counts.sum()
        else np.zeros(0, dtype=np.int64)
    )
    owners = np.repeat(np.arange(m), counts)
    d = np.linalg.norm(pts[indices] - q[owners], axis=1)
    # order each neighbourhood by distance (stable on ties), then cut at max_k
    order = np.lexsort((d, owners))
    indices, d = indices[order], d[order]
    if max_k is not None:
        start = np.repeat(np.r_[0, np.cumsum(counts)[:-1]], counts)
        keep = (np.arange(indices.shape[0]) - start) < max_k
        indices, d, owners = indices[keep], d[keep], owners[keep]
        counts = np.minimum(counts, max_k)
    indptr = np.r_[0, np.cumsum(counts)].astype(np.int64)
    rad = np.zeros(m)
    nz = counts > 0
    rad[nz] = d[indptr[1:][nz] - 1]
    return Neighbourhoods(indptr, indices, rad)
