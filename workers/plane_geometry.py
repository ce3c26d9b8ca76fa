"""Plane geometry shared by the plane patches and the planes (thesis 3.3.2, 5.4, 6.3).

A plane is a unit normal n and an offset d with n . x + d = 0 (eq 5-14's form).
The functions here are the pieces that RANSAC (:mod:`workers.ransac_planes`),
the direct-RANSAC baseline (:mod:`workers.hansen_planes`) and the IGMM
(:mod:`workers.igmm`) share:

* orientation: a plane and its flip (-n, -d) are one plane; the convention is
  n_z > 0, then n_y > 0, then n_x > 0 on exact ties (:func:`orient_planes`);
* the total-least-squares plane of a group of points (thesis 3.3.2, and the
  plane of eq 6-15): the weighted centroid m and the eigenvector of the
  smallest eigenvalue of the group's scatter sum_i w_i (S_i + (x_i - m)(x_i -
  m)^T), S_i an observation's own scatter (a plane patch's second central
  moment; zero for a point). :func:`tls_planes` fits every group from the
  centred points; :func:`plane_moments` and :func:`moment_planes` fit them
  from additive raw moments, so that the plane of the union of two groups is
  the fit of the sum of their moments (the IGMM's merge moves try many unions);
* point-to-plane residuals t = n . x + d (eqs 5-15, 6-16): :func:`residual2`;
* co-planarity of two planes with centres (:func:`coplanar`): normals within an
  angle and each centre within a distance of the other's plane (the grouping of
  Hansen et al.'s patches, the IGMM's grown start).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "coplanar",
    "moment_planes",
    "orient_planes",
    "plane_moments",
    "residual2",
    "sym3",
    "tls_planes",
]

# the upper triangle of a symmetric 3 x 3 matrix, in the order of the moment columns
_UPPER = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


def orient_planes(normal: np.ndarray, offset: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flip planes so that n_z > 0 (then n_y, then n_x, on exact ties).

    Parameters
    ----------
    normal : (k, 3) float
    offset : (k,) float

    Returns
    -------
    normal (k, 3), offset (k,)
        The same planes, (n, d) or (-n, -d).
    """
    key = np.where(
        normal[:, 2] != 0, normal[:, 2], np.where(normal[:, 1] != 0, normal[:, 1], normal[:, 0])
    )
    s = np.where(key < 0, -1.0, 1.0)
    return normal * s[:, None], offset * s


def tls_planes(
    x: np.ndarray,
    labels: np.ndarray,
    k: int,
    *,
    weights: np.ndarray | None = None,
    scatter: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Total-least-squares plane of each group (eq 6-15's plane; thesis 3.3.2).

    The scatter of group j is sum_i w_i (S_i + (x_i - m_j)(x_i - m_j)^T) over its
    members, with S_i the members' own scatters (zero by default); the plane is
    the weighted centroid m_j and the scatter's smallest eigenvector.

    Parameters
    ----------
    x : (N, 3) float
    labels : (N,) int, 0..k-1
    k : int
    weights : (N,) float > 0, optional (default 1)
    scatter : (N, 3, 3) float, optional

    Returns
    -------
    normal (k, 3), offset (k,), centre (k, 3), weight (k,), planar (k,) bool
        ``planar`` is False where the scatter's middle eigenvalue is zero
        (fewer than three non-collinear members and no scatter): there the
        normal is NaN. Normals follow :func:`orient_planes`.
    """
    w = np.ones(len(x)) if weights is None else np.asarray(weights, dtype=np.float64)
    lab = np.asarray(labels, dtype=np.int64)
    W = np.bincount(lab, weights=w, minlength=k).astype(np.float64)
    Ws = np.maximum(W, 1e-300)
    sums = np.stack([np.bincount(lab, weights=w * x[:, d], minlength=k) for d in range(3)], 1)
    m = sums.astype(np.float64).reshape(k, 3) / Ws[:, None]
    r = x - m[lab]
    M = np.empty((k, 3, 3))
    for a in range(3):
        for b in range(a, 3):
            v = w * r[:, a] * r[:, b]
            if scatter is not None:
                v = v + w * scatter[:, a, b]
            M[:, a, b] = M[:, b, a] = np.bincount(lab, weights=v, minlength=k)
    ev, vec = np.linalg.eigh(M)
    n, _ = orient_planes(vec[:, :, 0], np.zeros(k))
    scale = np.maximum(ev[:, 2], 1e-300)
    planar = (ev[:, 1] > 1e-12 * scale) & (ev[:, 1] > 1e-18) & (W > 0)
    n = np.where(planar[:, None], n, np.nan)
    d = -(n * m).sum(axis=1)
    return n, d, m, W, planar


def residual2(
    x: np.ndarray,
    labels: np.ndarray,
    normal: np.ndarray,
    offset: np.ndarray,
    centre: np.ndarray,
    planar: np.ndarray,
) -> np.ndarray:
    """Squared residual of each observation to its group: t^2 with t = n . x + d
    (eq 6-16) where the group has a plane, else |x - centre|^2.

    Parameters
    ----------
    x : (N, 3) float
    labels : (N,) int, 0..k-1
    normal (k, 3), offset (k,), centre (k, 3), planar (k,) bool
        As :func:`tls_planes` returns them (NaN normals where not planar).

    Returns
    -------
    (N,) float64
    """
    t = (x * np.nan_to_num(normal[labels])).sum(axis=1) + np.nan_to_num(offset[labels])
    e = ((x - centre[labels]) ** 2).sum(axis=1)
    return np.where(planar[labels], t * t, e)


def coplanar(
    normal_a: np.ndarray,
    offset_a: np.ndarray,
    centre_a: np.ndarray,
    normal_b: np.ndarray,
    offset_b: np.ndarray,
    centre_b: np.ndarray,
    cos_max: float,
    max_offset: float,
) -> np.ndarray:
    """Whether planes a and b (row by row) are one: |n_a . n_b| >= ``cos_max`` and
    each centre within ``max_offset`` of the other's plane.

    Parameters
    ----------
    normal_a, normal_b : (P, 3) float, unit normals
    offset_a, offset_b : (P,) float
    centre_a, centre_b : (P, 3) float, a point of each plane (a patch's centre)
    cos_max : float
        Cosine of the largest angle between the normals.
    max_offset : float, metres

    Returns
    -------
    (P,) bool
    """
    cos = np.abs((normal_a * normal_b).sum(axis=1))
    da = np.abs((centre_a * normal_b).sum(axis=1) + offset_b)  # a's centre to b's plane
    db = np.abs((centre_b * normal_a).sum(axis=1) + offset_a)
    return (cos >= cos_max) & (da <= max_offset) & (db <= max_offset)


# ------------------------------------------------------ planes from moments
def sym3(v: np.ndarray) -> np.ndarray:
    """(k, 3, 3) symmetric matrices from their (k, 6) upper triangles
    (xx, xy, xz, yy, yz, zz)."""
    M = np.empty((v.shape[0], 3, 3))
    for q, (a, b) in enumerate(_UPPER):
        M[:, a, b] = M[:, b, a] = v[:, q]
    return M


def plane_moments(
    x: np.ndarray,
    labels: np.ndarray,
    k: int,
    weights: np.ndarray,
    scatter: np.ndarray | None,
    precision: np.ndarray,
) -> tuple[np.ndarray, ...]:
    """Additive moments of each group: the residuals' and the plane's.

    Parameters
    ----------
    x : (N, 3) float
    labels : (N,) int, 0..k-1
    k : int
    weights : (N,) float
        w_i, the observations' weights in the plane.
    scatter : (N, 3, 3) float or None
        S_i, the observations' own scatters.
    precision : (N,) float
        om_i, the observations' relative precisions in the residuals.

    Returns
    -------
    n, so, sx, sxx, W, wx, wxx : (k,), (k,), (k, 3), (k, 6), (k,), (k, 3), (k, 6)
        Members; sum om, sum om x, sum om x x^T (the residuals); sum w, sum w x,
        sum w (x x^T + S) (the plane). Upper triangles as :func:`sym3` takes
        them. Rows add: the moments of a union of groups are the sums of theirs.
    """
    lab, w, om, S = labels, weights, precision, scatter
    n = np.bincount(lab, minlength=k).astype(np.float64)
    so = np.bincount(lab, weights=om, minlength=k)
    sx = np.stack([np.bincount(lab, weights=om * x[:, d], minlength=k) for d in range(3)], 1)
    sxx = np.stack(
        [np.bincount(lab, weights=om * x[:, a] * x[:, b], minlength=k) for a, b in _UPPER], 1
    )
    W = np.bincount(lab, weights=w, minlength=k)
    wx = np.stack([np.bincount(lab, weights=w * x[:, d], minlength=k) for d in range(3)], 1)
    wxx = np.stack(
        [
            np.bincount(
                lab,
                weights=w * (x[:, a] * x[:, b] + (S[:, a, b] if S is not None else 0.0)),
                minlength=k,
            )
            for a, b in _UPPER
        ],
        1,
    )
    return n, so, sx, sxx, W, wx, wxx


def moment_planes(
    n: np.ndarray,
    so: np.ndarray,
    sx: np.ndarray,
    sxx: np.ndarray,
    W: np.ndarray,
    wx: np.ndarray,
    wxx: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Total-least-squares planes from the moments of :func:`plane_moments`.

    The plane's scatter is sum w (x x^T + S) - W m m^T, m = wx / W; the
    residuals' sum is sum om t^2 = n^T (sum om x x^T) n + 2 d n . (sum om x)
    + d^2 sum om, with t = n . x + d (eq 6-16).

    Returns
    -------
    normal (k, 3), sum_t2 (k,), planar (k,) bool
        Unit normals (not oriented), the precision-weighted sum of the squared
        residuals (>= 0), and whether the scatter's middle eigenvalue is non-zero.
        ``n`` (the member counts) is not used: it is in the signature so that a
        tuple of moments is the argument list.
    """
    m = wx / np.maximum(W, 1e-300)[:, None]
    M = sym3(wxx) - W[:, None, None] * m[:, :, None] * m[:, None, :]
    ev, vec = np.linalg.eigh(M)
    nrm = vec[:, :, 0]
    d = -(nrm * m).sum(axis=1)
    Q = sym3(sxx)
    st2 = np.einsum("ki,kij,kj->k", nrm, Q, nrm) + 2 * d * (nrm * sx).sum(axis=1) + so * d * d
    planar = ev[:, 1] > 1e-12 * np.maximum(ev[:, 2], 1e-300)
    return nrm, np.maximum(st2, 0.0), planar
