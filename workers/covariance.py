"""Region covariance of support regions and its eigen-decomposition (thesis 3.2).

The region covariance of a point p is the covariance of the points of its
support region (k nearest neighbours, a fixed radius, or an adaptive radius);
its eigenvalues l1 >= l2 >= l3 and eigenvectors feed the saliency features
(eqs 3-1, 3-2) and the total-least-squares normal (eq 3-3). Everything here is
batched over all points: sums over CSR neighbourhoods with ``np.add.reduceat``
(a dense einsum for fixed k) and batched LAPACK eigen-decompositions, in
float64 with each region centred on its point.

:func:`csr_eigen` is the fast path of the per-point features: one fused,
parallel numba kernel per region (centred sums, closed-form eigenvalues by the
trigonometric method, the normal as the largest cross product of two rows of
A - l3 I, LAPACK only where that is ill-conditioned), in float64. It replaced
pgeof's float32 PCA (``benchmarks/bench_features.py`` times both: about 0.1 s
against 0.3 s for 1 M regions of 16 points on 2 cores, with eigenvalues good to
1e-13 of l1 instead of 1e-7).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from .errors import ShapeError
from .neighbours import Neighbourhoods

__all__ = ["RegionCovariance", "csr_eigen", "eigh3", "region_covariance"]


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


def _points_and_centres(
    xyz: np.ndarray, centres: np.ndarray | None, nb: Neighbourhoods
) -> tuple[np.ndarray, np.ndarray]:
    """Checked, C-contiguous float64 points and region centres (default: the points)."""
    pts = np.ascontiguousarray(xyz, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ShapeError(f"xyz must have shape (n, 3), got {pts.shape}")
    ctr = pts if centres is None else np.ascontiguousarray(centres, dtype=np.float64)
    if ctr.ndim != 2 or ctr.shape[1] != 3:
        raise ShapeError(f"centres must have shape (m, 3), got {ctr.shape}")
    if nb.n != ctr.shape[0]:
        raise ShapeError(f"{nb.n} neighbourhoods for {ctr.shape[0]} regions")
    return pts, ctr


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
    nb = neighbourhoods
    pts, ctr = _points_and_centres(xyz, centres, nb)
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


@numba.njit(parallel=True, cache=True, nogil=True)
def _csr_eigen_kernel(
    xyz: np.ndarray,
    ctr: np.ndarray,
    indptr: np.ndarray,
    indices: np.ndarray,
    w_out: np.ndarray,
    n_out: np.ndarray,
    radius: np.ndarray,
    floor: float,
    sal_out: np.ndarray,
    orient: bool,
    vert_out: np.ndarray,
) -> None:  # pragma: no cover - compiled; tested through csr_eigen
    """Eigenvalues and normals per region; with ``sal_out`` of n rows also the
    normalised saliency (eq 3-2, the guards of workers.saliency), with
    ``orient`` the normals flipped to n_z >= 0 (the ties of orient_up), and with
    ``vert_out`` of n rows |v1_z| of the major axis and the vertical share of
    the variance, zz / (xx + yy + zz)."""
    n = indptr.shape[0] - 1
    want_vert = vert_out.shape[0] == n
    for i in numba.prange(n):
        a = indptr[i]
        b = indptr[i + 1]
        cnt = b - a
        if cnt < 2:
            w_out[i, 0] = 0.0
            w_out[i, 1] = 0.0
            w_out[i, 2] = 0.0
            n_out[i, 0] = 0.0
            n_out[i, 1] = 0.0
            n_out[i, 2] = 1.0
            if want_vert:
                vert_out[i, 0] = 0.0
                vert_out[i, 1] = 0.0
            continue
        px, py, pz = ctr[i, 0], ctr[i, 1], ctr[i, 2]
        sx = sy = sz = 0.0
        sxx = sxy = sxz = syy = syz = szz = 0.0
        for e in range(a, b):
            j = indices[e]
            dx = xyz[j, 0] - px
            dy = xyz[j, 1] - py
            dz = xyz[j, 2] - pz
            sx += dx
            sy += dy
            sz += dz
            sxx += dx * dx
            sxy += dx * dy
            sxz += dx * dz
            syy += dy * dy
            syz += dy * dz
            szz += dz * dz
        inv = 1.0 / cnt
        mx, my, mz = sx * inv, sy * inv, sz * inv
        xx = sxx * inv - mx * mx
        xy = sxy * inv - mx * my
        xz = sxz * inv - mx * mz
        yy = syy * inv - my * my
        yz = syz * inv - my * mz
        zz = szz * inv - mz * mz
        q = (xx + yy + zz) / 3.0
        aa, bb, ff = xx - q, yy - q, zz - q
        p2 = aa * aa + bb * bb + ff * ff + 2.0 * (xy * xy + xz * xz + yz * yz)
        pp = math.sqrt(p2 / 6.0)
        if not pp > 1e-150:  # isotropic (or all identical): any direction; take +z
            ql = max(q, 0.0)
            w_out[i, 0] = ql
            w_out[i, 1] = ql
            w_out[i, 2] = ql
            n_out[i, 0] = 0.0
            n_out[i, 1] = 0.0
            n_out[i, 2] = 1.0
            if want_vert:  # every direction alike: the RMS |v_z| over the sphere
                vert_out[i, 0] = 1.0 / math.sqrt(3.0)
                vert_out[i, 1] = 1.0 / 3.0
            continue
        ip = 1.0 / pp
        det = aa * (bb * ff - yz * yz) - xy * (xy * ff - yz * xz) + xz * (xy * yz - bb * xz)
        rr = min(1.0, max(-1.0, det * ip * ip * ip / 2.0))
        phi = math.acos(rr) / 3.0
        l3 = q + 2.0 * pp * math.cos(phi + 2.0 * math.pi / 3.0)
        a0, b1, c2 = xx - l3, yy - l3, zz - l3
        u0, u1, u2 = xy * yz - xz * b1, xz * xy - a0 * yz, a0 * b1 - xy * xy
        v0, v1, v2 = xy * c2 - xz * yz, xz * xz - a0 * c2, a0 * yz - xy * xz
        t0, t1, t2 = b1 * c2 - yz * yz, yz * xz - xy * c2, xy * yz - b1 * xz
        nu = u0 * u0 + u1 * u1 + u2 * u2
        nv = v0 * v0 + v1 * v1 + v2 * v2
        nt = t0 * t0 + t1 * t1 + t2 * t2
        if nu >= nv and nu >= nt:
            c0, c1, cc, nb = u0, u1, u2, nu
        elif nv >= nt:
            c0, c1, cc, nb = v0, v1, v2, nv
        else:
            c0, c1, cc, nb = t0, t1, t2, nt
        if nb > 1e-20 * p2 * p2:
            s = 1.0 / math.sqrt(nb)
            n_out[i, 0] = c0 * s
            n_out[i, 1] = c1 * s
            n_out[i, 2] = cc * s
        else:  # a repeated smallest eigenvalue (e.g. collinear points): LAPACK
            m = np.empty((3, 3))
            m[0, 0], m[0, 1], m[0, 2] = xx, xy, xz
            m[1, 0], m[1, 1], m[1, 2] = xy, yy, yz
            m[2, 0], m[2, 1], m[2, 2] = xz, yz, zz
            _, vv = np.linalg.eigh(m)
            n_out[i, 0] = vv[0, 0]
            n_out[i, 1] = vv[1, 0]
            n_out[i, 2] = vv[2, 0]
        # eigenvalues from the normal, stable where two of them coincide (where
        # the trigonometric formula loses half the digits): l3 as the Rayleigh
        # quotient, l1 and l2 as the roots of t^2 - S t + P, the small one as P / l1
        e0, e1, e2 = n_out[i, 0], n_out[i, 1], n_out[i, 2]
        l3 = (
            xx * e0 * e0 + yy * e1 * e1 + zz * e2 * e2
            + 2.0 * (xy * e0 * e1 + xz * e0 * e2 + yz * e1 * e2)
        )  # fmt: skip
        ssum = xx + yy + zz - l3
        minors = xx * yy - xy * xy + xx * zz - xz * xz + yy * zz - yz * yz
        prod = minors - l3 * ssum
        l1 = 0.5 * (ssum + math.sqrt(max(ssum * ssum - 4.0 * prod, 0.0)))
        l2 = prod / l1 if l1 > 0.0 else 0.0
        l2 = min(l2, l1)
        l3 = min(l3, l2)
        w_out[i, 0] = max(l1, 0.0)
        w_out[i, 1] = max(l2, 0.0)
        w_out[i, 2] = max(l3, 0.0)
        if want_vert:
            # the major axis: the largest cross product of two rows of C - l1 I
            a0, b1, c2 = xx - l1, yy - l1, zz - l1
            u2 = a0 * b1 - xy * xy
            uu = (xy * yz - xz * b1) ** 2 + (xz * xy - a0 * yz) ** 2 + u2 * u2
            v2 = a0 * yz - xy * xz
            vv2 = (xy * c2 - xz * yz) ** 2 + (xz * xz - a0 * c2) ** 2 + v2 * v2
            t2 = xy * yz - b1 * xz
            tt = (b1 * c2 - yz * yz) ** 2 + (yz * xz - xy * c2) ** 2 + t2 * t2
            if uu >= vv2 and uu >= tt:
                big, cz = uu, u2
            elif vv2 >= tt:
                big, cz = vv2, v2
            else:
                big, cz = tt, t2
            if big > 1e-20 * p2 * p2:
                vert_out[i, 0] = abs(cz) / math.sqrt(big)
            else:  # l1 = l2: any axis of the plane; the RMS |v_z| over it
                vert_out[i, 0] = math.sqrt(max(1.0 - n_out[i, 2] ** 2, 0.0) / 2.0)
            tr = xx + yy + zz
            vert_out[i, 1] = zz / tr if tr > 0.0 else 1.0 / 3.0
    if sal_out.shape[0] == n or orient:
        for i in numba.prange(n):
            if orient:
                nz = n_out[i, 2]
                key = nz
                if nz == 0.0:
                    key = n_out[i, 1] if n_out[i, 1] != 0.0 else n_out[i, 0]
                if key < 0.0:
                    n_out[i, 0] = -n_out[i, 0]
                    n_out[i, 1] = -n_out[i, 1]
                    n_out[i, 2] = -nz
            if sal_out.shape[0] == n:
                r = max(radius[i], floor)
                e1, e2, e3 = w_out[i, 0], w_out[i, 1], w_out[i, 2]
                sal_out[i, 0] = math.log(max(e3, floor))
                sal_out[i, 1] = math.log(max(e2 / r - e3, floor))
                sal_out[i, 2] = math.log(max((e1 - e2) / r, floor))


def csr_eigen(
    xyz: np.ndarray,
    *,
    neighbourhoods: Neighbourhoods,
    centres: np.ndarray | None = None,
    orient_up: bool = False,
    saliency_floor: float | None = None,
    verticality: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Eigenvalues and TLS normals of each point's support region (fast path).

    The same result as :func:`region_covariance` (eigenvalues to about 1e-13
    of l1, normals to 1e-15 in ``|dot|``) from one compiled, parallel pass;
    no eigenvectors other than the normal. Optionally, in the same pass, the
    normals oriented as :func:`workers.normals.orient_up` does and the
    normalised saliency of :func:`workers.saliency.normalised_saliency` (its
    guards, at ``saliency_floor``, over the neighbourhoods' radius): fewer
    passes over memory than calling them after.

    Parameters
    ----------
    xyz : (n, 3) float array
        The points; region ``i`` is centred on ``xyz[i]`` unless ``centres``.
    neighbourhoods : Neighbourhoods
        One region per point of ``xyz``, or per centre.
    centres : (m, 3) float array, optional
        The regions' centres (e.g. query points of a k-NN); the sums are
        centred on them, which keeps float64 precision at UTM coordinates.
    orient_up : bool, default False
        Flip the normals to n_z >= 0.
    saliency_floor : float > 0, optional
        Also return the normalised saliency (eq 3-2) with this floor.
    verticality : bool, default False
        Also return, per region, |v1_z| (the z component of the major axis,
        unit eigenvector of l1: 0 for a horizontal wire or kerb, 1 for a pole)
        and the vertical share of the variance zz / (xx + yy + zz) (0 for
        ground, about 1/2 for a wall, 1 for a pole). Where l1 = l2 the major
        axis is any direction of that plane and |v1_z| is its RMS over them,
        sqrt((1 - n_z^2) / 2); isotropic regions get 1/sqrt(3) and 1/3, regions
        of fewer than 2 points 0 and 0.

    Returns
    -------
    w : (n, 3) float64
        l1 >= l2 >= l3 >= 0 (m^2); zeros for regions of fewer than 2 points,
        three equal values for isotropic regions.
    normals : (n, 3) float64
        Unit (eq 3-3), unoriented unless ``orient_up``; (0, 0, 1) where
        undefined (fewer than 2 points, isotropic or identical points).
    saliency : (n, 3) float64 or None
        Normalised saliency when ``saliency_floor`` is given.
    vertical : (n, 2) float64 or None
        |v1_z| and the vertical variance share when ``verticality``.
    """
    nb = neighbourhoods
    pts, ctr = _points_and_centres(xyz, centres, nb)
    n = ctr.shape[0]
    w = np.empty((n, 3))
    nrm = np.empty((n, 3))
    want_sal = saliency_floor is not None
    floor = float(saliency_floor) if saliency_floor is not None else 1.0
    if not (np.isfinite(floor) and floor > 0):
        raise ShapeError(f"saliency_floor={saliency_floor!r} must be a finite number > 0")
    sal = np.empty((n if want_sal else 0, 3))
    vert = np.zeros((n if verticality else 0, 2))
    rad = np.asarray(nb.radius, dtype=np.float64)
    if want_sal:
        if rad.shape != (n,):
            raise ShapeError(f"radius must have shape ({n},), got {rad.shape}")
        if n and (not np.isfinite(rad).all() or rad.min() < 0):
            raise ShapeError("radius must be finite and >= 0")
    if n:
        ind = nb.indices
        if ind.dtype not in (np.int32, np.int64, np.uint32):
            ind = ind.astype(np.int64)
        _csr_eigen_kernel(
            pts,
            ctr,
            np.ascontiguousarray(nb.indptr, dtype=np.int64),
            np.ascontiguousarray(ind),
            w,
            nrm,
            np.ascontiguousarray(rad) if want_sal else np.zeros(0),
            floor,
            sal,
            bool(orient_up),
            vert,
        )
    return w, nrm, (sal if want_sal else None), (vert if verticality else None)
