"""Big Delaunay Balls normals (thesis 3.3.1, Delaunay/Voronoi method; evaluated in 3.3.3).

The thesis's comparison method for surface normals (tables 3-1, 3-2), after Dey,
Li and Sun, "Normal estimation for point clouds: a comparison study for a
Voronoi based method" (Eurographics/IEEE VGTC Symposium on Point-Based Graphics,
2005). The Delaunay tetrahedralisation of the points is built; the circumscribed
sphere of each tetrahedron is a *Delaunay ball* (its centre a Voronoi vertex).
For a point p, let lambda_p be the mean distance to its k nearest neighbours; a
Delaunay ball incident to p is *big* when its radius exceeds c * lambda_p. The
biggest big ball incident to p approximates the polar ball, and the line from p
to its centre (the pole) is the normal line of p. Points with no big ball get
no normal (thesis: "no normal can be estimated for these points").

Choices beyond the thesis and Dey et al. (documented where they act):

* Tetrahedra whose circumradius is not finite, or larger than
  ``max_radius_factor`` times the diagonal of the data's bounding box, are not
  Delaunay balls for this purpose: they are the flat tetrahedra of the convex
  hull (their balls tend to the half-spaces of unbounded Voronoi cells) and the
  zero-volume tetrahedra Qhull's ``Qt`` option produces on co-spherical points;
  their centres are numerically meaningless. Dey et al. treat hull points with
  unbounded Voronoi cells separately (pole at infinity); here such a point uses
  its biggest *finite* ball, or gets no normal.
* Input for which Qhull cannot build a 3-D triangulation (fewer than 4 distinct
  points, or all points collinear or exactly coplanar) gets no normal at all: no
  joggling (``QJ``) is tried, since a joggled flat set only yields the absurdly
  large balls rejected above.
* Points Qhull leaves out of the triangulation (exact or near duplicates,
  ``Delaunay.coplanar``) take the pole of the triangulation vertex they
  coincide with (within 1e-9 of the bounding-box diagonal) and are tested
  against their own lambda_p; other left-out points get no normal.
* Orientation: the pole may lie on either side of the surface; ``orient="up"``
  flips normals to n_z >= 0 (thesis 3.3.1, its convention for terrestrial scans).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from scipy.spatial import Delaunay, QhullError

from .errors import ParameterError, ShapeError
from .neighbours import knn
from .params import Params, integer, number, param

__all__ = ["BDBNormals", "BDBParams", "bdb_normals"]

_ORIENTS = ("up", "none")
# a left-out (coplanar) point shares its vertex's pole within this fraction of the diagonal
_DUPLICATE_TOL = 1e-9


@dataclass(frozen=True)
class BDBParams(Params):
    """Parameters of Big Delaunay Balls normal estimation (each field's declaration gives
    its unit and range)."""

    SECTION: ClassVar[str] = "bdb"
    k: int = param(
        5, integer(1), unit="points", source="3.3.3 (Dey et al. 2005: k = 5)",
        doc="Nearest neighbours (p itself excluded) whose mean distance is the local "
        "spacing lambda_p.",
    )  # fmt: skip
    c: float = param(
        2.5, number(0, lo_open=True), source="3.3.3 (Dey et al. 2005: c = 2.5)",
        doc="A Delaunay ball incident to p is big when its radius exceeds c * lambda_p "
        "(Dey et al. choose c empirically against clean reference normals).",
    )  # fmt: skip
    max_radius_factor: float = param(
        100.0, number(0, lo_open=True), source="beyond the thesis (module notes)",
        doc="Delaunay balls with a radius above this many bounding-box diagonals of the "
        "input are discarded as degenerate (flat hull or zero-volume tetrahedra).",
    )  # fmt: skip


@dataclass(frozen=True)
class BDBNormals:
    """Result of :func:`bdb_normals`.

    Attributes
    ----------
    normals : (n, 3) float64
        Unit normal of each point (direction from p to its pole, oriented per
        ``orient``); rows of NaN where no normal was estimated.
    valid : (n,) bool
        Whether the point got a normal.
    pole_radius : (n,) float64
        Radius (input units) of the biggest Delaunay ball incident to the point,
        NaN when the point has no normal.
    """

    normals: np.ndarray
    valid: np.ndarray
    pole_radius: np.ndarray

    @property
    def n(self) -> int:
        return int(self.valid.shape[0])


def _empty(n: int) -> BDBNormals:
    return BDBNormals(
        normals=np.full((n, 3), np.nan),
        valid=np.zeros(n, dtype=bool),
        pole_radius=np.full(n, np.nan),
    )


def _circumballs(pts: np.ndarray, simplices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Circumcentres (m, 3) and circumradii (m,) of tetrahedra, in closed form.

    With u, v, w the edges from vertex a, the centre is
    ``a + (|u|^2 (v x w) + |v|^2 (w x u) + |w|^2 (u x v)) / (2 u . (v x w))``.
    Degenerate tetrahedra give non-finite or huge values (filtered by the caller).
    """
    a = pts[simplices[:, 0]]
    u = pts[simplices[:, 1]] - a
    v = pts[simplices[:, 2]] - a
    w = pts[simplices[:, 3]] - a
    vxw = np.cross(v, w)
    wxu = np.cross(w, u)
    uxv = np.cross(u, v)
    den = 2.0 * np.einsum("ij,ij->i", u, vxw)
    num = (
        np.einsum("ij,ij->i", u, u)[:, None] * vxw
        + np.einsum("ij,ij->i", v, v)[:, None] * wxu
        + np.einsum("ij,ij->i", w, w)[:, None] * uxv
    )
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        off = num / den[:, None]
        radius = np.sqrt(np.einsum("ij,ij->i", off, off))
    return a + off, radius


def bdb_normals(
    xyz: np.ndarray, *, params: BDBParams = BDBParams(), orient: str = "up"
) -> BDBNormals:
    """Normals by Big Delaunay Balls (thesis 3.3.1; Dey, Li, Sun 2005).

    Parameters
    ----------
    xyz : (n, 3) float array
        Point coordinates (any length unit; metres for scans). Must be finite.
    params : BDBParams, default BDBParams()
        ``k`` (5), ``c`` (2.5) of the thesis, plus the degenerate-ball cut-off.
    orient : {"up", "none"}, default "up"
        ``"up"`` flips each normal to n_z >= 0 (thesis 3.3.1); ``"none"`` keeps
        the direction from p towards its pole.

    Returns
    -------
    BDBNormals
        Unit normals (NaN rows where none), validity mask and pole radius.

    Raises
    ------
    ShapeError
        ``xyz`` is not (n, 3) or holds non-finite values.
    ParameterError
        ``params`` is not a :class:`BDBParams` or ``orient`` is unknown.

    Notes
    -----
    Degenerate input (n < 4, identical, collinear or exactly coplanar points)
    returns all points invalid rather than raising. Cost is dominated by
    ``scipy.spatial.Delaunay`` (Qhull, about 6.5 n tetrahedra for surface data).
    """
    if not isinstance(params, BDBParams):
        raise ParameterError(f"params={params!r} must be a BDBParams")
    if orient not in _ORIENTS:
        raise ParameterError(f"orient={orient!r} must be one of {_ORIENTS}")
    a = np.asarray(xyz, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ShapeError(f"xyz must have shape (n, 3), got {a.shape}")
    if a.size and not np.isfinite(a).all():
        raise ShapeError("xyz holds non-finite coordinates")
    n = a.shape[0]
    if n < 4:
        return _empty(n)

    # translate to the bounding-box centre: Qhull and the circumcentres lose
    # precision on large absolute coordinates (UTM), normals do not change
    lo, hi = a.min(axis=0), a.max(axis=0)
    pts = a - 0.5 * (lo + hi)
    diag = float(np.linalg.norm(hi - lo))
    if diag == 0.0:
        return _empty(n)
    try:
        tri = Delaunay(pts)
    except QhullError:  # collinear / coplanar / too few distinct points
        return _empty(n)
    simplices = np.asarray(tri.simplices, dtype=np.int64)
    if simplices.shape[0] == 0:
        return _empty(n)

    centre, radius = _circumballs(pts, simplices)
    ok = np.isfinite(radius) & (radius <= params.max_radius_factor * diag)
    ok &= np.isfinite(centre).all(axis=1)
    sid = np.flatnonzero(ok)
    if sid.size == 0:
        return _empty(n)

    # biggest ball per vertex: per-vertex max radius (ufunc.at), then among the
    # incidences reaching it the highest simplex index (deterministic on ties)
    vert = simplices[sid].ravel()
    owner = np.repeat(sid, 4)
    r_inc = radius[owner]
    r_max = np.full(n, -np.inf)
    np.maximum.at(r_max, vert, r_inc)
    hit = r_inc == r_max[vert]
    best = np.full(n, -1, dtype=np.int64)
    np.maximum.at(best, vert[hit], owner[hit])

    # points Qhull left out (duplicates): share their coincident vertex's ball
    cop = np.asarray(tri.coplanar, dtype=np.int64).reshape(-1, 3)
    if cop.shape[0]:
        p_out, v_near = cop[:, 0], cop[:, 2]
        same = np.linalg.norm(pts[p_out] - pts[v_near], axis=1) <= _DUPLICATE_TOL * diag
        best[p_out[same]] = best[v_near[same]]

    # local spacing lambda_p: mean distance to the k nearest others
    kk = min(params.k, n - 1)
    nb = knn(pts, k=kk + 1)
    d = np.linalg.norm(pts[nb.indices] - pts[nb.owners()], axis=1).reshape(n, kk + 1)
    lam = d.sum(axis=1) / kk  # p itself (or a duplicate) contributes 0

    has = best >= 0
    r_best = np.where(has, radius[np.maximum(best, 0)], np.nan)
    with np.errstate(invalid="ignore"):
        big = has & (r_best > params.c * lam)
    vec = centre[np.maximum(best, 0)] - pts
    length = np.linalg.norm(vec, axis=1)
    valid = big & (length > 0) & np.isfinite(length)

    normals = np.full((n, 3), np.nan)
    normals[valid] = vec[valid] / length[valid, None]
    if orient == "up":
        flip = valid & (normals[:, 2] < 0)
        normals[flip] *= -1.0
    pole_radius = np.where(valid, r_best, np.nan)
    return BDBNormals(normals=normals, valid=valid, pole_radius=pole_radius)
