"""Per-point geometric features and the classifier's feature matrix (thesis ch. 3, 5).

* eigen-features of support regions: eigenvalues l1 >= l2 >= l3, region size r
  and the TLS normal (eq 3-3), by one of two backends:

  - ``"pgeof"`` (default): pgeof's C++ k-NN (float32, on coordinates centred
    on the block), then :func:`workers.covariance.csr_eigen`, a compiled
    float64 kernel (eigenvalues to about 1e-13 of l1; it replaced pgeof's
    float32 PCA, 3x slower and good to only 1e-7 of l1);
  - ``"numpy"``: :func:`workers.covariance.region_covariance` in float64, the
    reference, and the only one that supports reweighted (robust) normals;

* the saliency features (eqs 3-1, 3-2, :mod:`workers.saliency`);
* height above the local ground (the lowest points of each group, e.g. the
  division: a low quantile of z), |n_z|, normalised RGB (eq 2-3), intensity and
  spin images (:mod:`workers.spin_images`), assembled by :func:`feature_matrix`
  into one float32 matrix with named columns, finite everywhere.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import pgeof

from .covariance import csr_eigen, region_covariance
from .cylinders import CYLINDER_NAMES, cylinder_features
from .errors import ParameterError, ShapeError
from .neighbours import Neighbourhoods, knn
from .normals import orient_mst, orient_up, robust_tls_normals
from .params import Params, choice, integer, param
from .saliency import SALIENCY_FLOOR, SALIENCY_NAMES, normalised_saliency, saliency
from .spin_images import SpinImageParams, spin_images

__all__ = [
    "EigenFeatures",
    "PointFeatureParams",
    "context_features",
    "eigen_features",
    "feature_matrix",
    "local_ground",
    "point_features",
    "region_features",
    "spatial_order",
]


@dataclass(frozen=True)
class EigenFeatures:
    """Eigen-features of support regions.

    Attributes
    ----------
    eigenvalues : (n, 3) float64, l1 >= l2 >= l3 >= 0 (m^2)
    normals : (n, 3) float64, unit, unoriented (eq 3-3)
    radius : (n,) float64, region size r (m)
    saliency : (n, 3) float64, normalised saliency (eq 3-2)
    """

    eigenvalues: np.ndarray
    normals: np.ndarray
    radius: np.ndarray
    saliency: np.ndarray


@dataclass(frozen=True)
class PointFeatureParams(Params):
    """Parameters of :func:`point_features` (each field's declaration gives its unit and
    range)."""

    SECTION: ClassVar[str] = "features"
    k: int = param(
        10, integer(3, 256), unit="points", source="3.2",
        doc="k nearest neighbours of the support region (the region covariance); with "
        "k_max > 0 the smallest k of the adaptive search.",
    )  # fmt: skip
    backend: str = param(
        "pgeof", choice("pgeof", "numpy"), source="beyond the thesis (benchmarks/README.md)",
        doc='"pgeof": pgeof\'s C++ k-NN and the compiled float64 eigen kernel; "numpy": the '
        "LAPACK reference, needed for robust_iterations > 0.",
    )  # fmt: skip
    robust_iterations: int = param(
        0, integer(0, 20), source="eq 3-3 (reweighting: beyond the thesis)",
        doc="Tukey reweighting passes of the TLS normal (0 = plain eq 3-3).",
    )  # fmt: skip
    orientation: str = param(
        "up", choice("up", "mst"), source="3.3",
        doc='Normal orientation: "up" (n_z >= 0) or Hoppe\'s MST propagation ("mst").',
    )  # fmt: skip
    k_max: int = param(
        40, integer(0, 256), unit="points", source="beyond the thesis (Weinmann et al. 2015)",
        doc="Adaptive support regions: each point takes the k in k, k + k_step, ..., k_max "
        "of least eigen-entropy (pgeof backend); 0 = a fixed k, else k+1..256. Super-voxel "
        "radii (ch. 4) replace this adaptive size once they exist.",
    )  # fmt: skip
    k_step: int = param(
        5, integer(1, 64), unit="points", source="beyond the thesis (Weinmann et al. 2015)",
        doc="Step of the adaptive search.",
    )  # fmt: skip

    def _check(self) -> None:
        if self.k_max and self.k_max <= self.k:
            raise self.invalid(
                "k_max", f"is out of range; valid: 0 or an integer {self.k + 1}..256"
            )
        if self.k_max and self.backend != "pgeof":
            raise self.invalid(
                "k_max", f'is not valid with backend = "{self.backend}": adaptive regions '
                '(k_max > 0) need backend = "pgeof"',
            )  # fmt: skip


def eigen_features(
    xyz: np.ndarray, *, neighbourhoods: Neighbourhoods, backend: str = "pgeof"
) -> EigenFeatures:
    """Eigenvalues, TLS normals, region size and normalised saliency of each region.

    Parameters
    ----------
    xyz : (n, 3) float array
    neighbourhoods : Neighbourhoods
        One region per point of ``xyz``.
    backend : {"pgeof", "numpy"}, default "pgeof"
    """
    pts = np.asarray(xyz, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ShapeError(f"xyz must have shape (n, 3), got {pts.shape}")
    if neighbourhoods.n != pts.shape[0]:
        raise ShapeError(f"{neighbourhoods.n} neighbourhoods for {pts.shape[0]} points")
    if pts.shape[0] == 0:
        z = np.zeros((0, 3))
        return EigenFeatures(z, z, np.zeros(0), z)
    if backend == "pgeof":
        w, nrm, _, _ = csr_eigen(pts, neighbourhoods=neighbourhoods)
    elif backend == "numpy":
        rc = region_covariance(pts, neighbourhoods=neighbourhoods)
        w, nrm = rc.eigenvalues, rc.normals
    else:
        raise ParameterError(f"backend={backend!r}; valid: 'pgeof' or 'numpy'")
    r = np.asarray(neighbourhoods.radius, dtype=np.float64)
    return EigenFeatures(w, nrm, r, normalised_saliency(w, r))


def _adaptive(pts: np.ndarray, p: PointFeatureParams) -> tuple[EigenFeatures, Neighbourhoods]:
    """Eigen-entropy-optimal k per point (pgeof), with r at that k."""

    n = pts.shape[0]
    kk = min(p.k_max, n)
    c = (pts - pts.mean(axis=0)).astype(np.float32)
    idx, d2 = pgeof.knn_search(c, c, kk)
    ptr = np.arange(0, (n + 1) * kk, kk, dtype=np.uint32)
    f = pgeof.compute_features_optimal(
        c, np.asarray(idx).reshape(-1), ptr, k_min=1, k_step=p.k_step, k_min_search=min(p.k, kk)
    )
    k_opt = np.clip(np.asarray(f[:, 11]).astype(np.int64), 1, kk)
    radius = np.sqrt(np.asarray(d2, dtype=np.float64)[np.arange(n), k_opt - 1])
    nb_opt = Neighbourhoods(
        np.r_[0, np.cumsum(k_opt)].astype(np.int64), np.zeros(0, np.int64), radius
    )
    # the regions actually used: the first k_opt neighbours of each point
    keep = np.arange(kk)[None, :] < k_opt[:, None]
    nb_opt = Neighbourhoods(nb_opt.indptr, np.asarray(idx)[keep].astype(np.int64), radius)
    w, nrm, _, _ = csr_eigen(pts, neighbourhoods=nb_opt)
    return EigenFeatures(w, nrm, radius, normalised_saliency(w, radius)), nb_opt


def _spread_bits(v: np.ndarray) -> np.ndarray:
    """Spread the low 21 bits of ``v`` to every third bit (for a 63-bit Morton code)."""
    v = v & 0x1FFFFF
    v = (v | (v << 32)) & 0x1F00000000FFFF
    v = (v | (v << 16)) & 0x1F0000FF0000FF
    v = (v | (v << 8)) & 0x100F00F00F00F00F
    v = (v | (v << 4)) & 0x10C30C30C30C30C3
    return (v | (v << 2)) & 0x1249249249249249


def spatial_order(xyz: np.ndarray, *, per_cell: int = 32) -> np.ndarray | None:
    """A Morton order of ``xyz`` if its own order is not spatially coherent, else None.

    k-NN and the gathers of the eigen kernel are 2-3x slower on points in a
    random order (cache misses) than on points stored as the divisions keep
    them. The test is cheap: the median distance between consecutive points of
    a sample against the median distance between random pairs of it (ratio
    up to 0.25 = coherent: about 1e-3 for a division-ordered block, 1 shuffled).
    Cells hold about ``per_cell`` points of a surface-like scan.
    """
    n = xyz.shape[0]
    if n < 4096:
        return None
    i = np.linspace(0, n - 2, 4096).astype(np.int64)
    step = np.median(np.linalg.norm(xyz[i + 1] - xyz[i], axis=1))
    spread = np.median(np.linalg.norm(xyz[i] - xyz[i[::-1]], axis=1))
    if not step > 0.25 * spread:
        return None
    lo = xyz.min(axis=0)
    hi = xyz.max(axis=0)
    if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
        return None  # non-finite coordinates: left to the callers' checks
    ext = np.maximum(hi - lo, 1e-9)
    side = max(float(np.sqrt(np.prod(np.sort(ext)[1:]) * per_cell / n)), float(ext.max()) / 2**21)
    c = np.floor((xyz - lo) / side).astype(np.int64)
    key = _spread_bits(c[:, 0]) | (_spread_bits(c[:, 1]) << 1) | (_spread_bits(c[:, 2]) << 2)
    return np.argsort(key, kind="stable")


def point_features(xyz: np.ndarray, *, params: PointFeatureParams | None = None) -> EigenFeatures:
    """Support regions (fixed or adaptive k-NN), eigen-features and oriented normals.

    Points in a spatially incoherent order are processed in a Morton order and
    the results put back in the input order (:func:`spatial_order`); the
    results do not depend on the input order (up to ties between equidistant
    neighbours).
    """
    p = params or PointFeatureParams()
    pts = np.asarray(xyz, dtype=np.float64)
    order = spatial_order(pts) if pts.ndim == 2 and pts.shape[1] == 3 else None
    if order is None:
        return _point_features(pts, p)
    ef = _point_features(pts[order], p)
    inv = np.empty_like(order)
    inv[order] = np.arange(order.size)
    return EigenFeatures(ef.eigenvalues[inv], ef.normals[inv], ef.radius[inv], ef.saliency[inv])


def _point_features(pts: np.ndarray, p: PointFeatureParams) -> EigenFeatures:
    if p.robust_iterations and p.backend != "numpy":
        raise ParameterError("robust_iterations > 0 needs backend='numpy'")
    if p.k_max and pts.shape[0] > 1:
        ef, nb = _adaptive(pts, p)
    elif p.backend == "pgeof" and pts.shape[0]:
        # pgeof's k-NN on float32 centred coordinates, then the float64 kernel

        n = pts.shape[0]
        kk = min(p.k, n)
        c32 = (pts - pts.mean(axis=0)).astype(np.float32)
        idx, d2 = pgeof.knn_search(c32, c32, kk)
        radius = np.sqrt(np.asarray(d2)[:, -1].astype(np.float64))
        nb = Neighbourhoods(
            np.arange(0, (n + 1) * kk, kk, dtype=np.int64), np.asarray(idx).reshape(-1), radius
        )
        fused = p.orientation == "up" and not p.robust_iterations
        w, nrm0, sal, _ = csr_eigen(
            pts, neighbourhoods=nb, orient_up=fused, saliency_floor=SALIENCY_FLOOR
        )
        assert sal is not None
        if fused:  # orientation and saliency done in the kernel's pass
            return EigenFeatures(w, nrm0, radius, sal)
        ef = EigenFeatures(w, nrm0, radius, sal)
    else:
        nb = knn(pts, k=p.k, backend="pgeof" if p.backend == "pgeof" else "scipy")
        ef = eigen_features(pts, neighbourhoods=nb, backend=p.backend)
    nrm = ef.normals
    if p.robust_iterations:
        nrm = robust_tls_normals(pts, neighbourhoods=nb, iterations=p.robust_iterations)
    if p.orientation == "mst" and pts.shape[0]:
        nrm = orient_mst(pts, nrm, neighbourhoods=knn(pts, k=min(8, p.k), backend="scipy"))
    else:
        nrm = orient_up(nrm)
    return EigenFeatures(ef.eigenvalues, nrm, ef.radius, ef.saliency)


def _column_extremes(xyz: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Highest and lowest z of each point's vertical column (square xy cells of ``cell`` m)."""
    c = np.floor((xyz[:, :2] - xyz[:, :2].min(axis=0)) / cell).astype(np.int64)
    key = c[:, 0] * (int(c[:, 1].max()) + 1) + c[:, 1]
    _, inv = np.unique(key, return_inverse=True)
    inv = inv.reshape(-1)
    m = int(inv.max()) + 1
    zmax = np.full(m, -np.inf)
    zmin = np.full(m, np.inf)
    np.maximum.at(zmax, inv, xyz[:, 2])
    np.minimum.at(zmin, inv, xyz[:, 2])
    return zmax[inv], zmin[inv]


SPIN_ALPHA_BINS = 4  # spin-image bins of alpha (distance from the normal line) over [0, R]
SPIN_BETA_BINS = 3  # and of |beta| (height off the tangent plane) over [0, R]


def _folded_spin(
    p: np.ndarray, pq: np.ndarray, nb: Neighbourhoods, nrm: np.ndarray | None
) -> np.ndarray:
    """Spin images of the centres ``pq`` over ``nb`` with |beta| (sign-free normals)."""

    if nrm is None:
        nrm = csr_eigen(p, neighbourhoods=nb, centres=pq)[1]
    b = SPIN_BETA_BINS
    img = spin_images(
        p, nrm, neighbourhoods=nb, centres=pq,
        params=SpinImageParams(alpha_bins=SPIN_ALPHA_BINS, beta_bins=2 * b),
    ).reshape(pq.shape[0], SPIN_ALPHA_BINS, 2 * b)  # fmt: skip
    # beta bins b-1-j and b+j hold |beta| in [j, j + 1] R / b
    folded = img[:, :, b:] + img[:, :, b - 1 :: -1]
    return folded.reshape(pq.shape[0], -1)


SLAB_LEVEL = 0.15  # metres: the points of a slab within this height of the point are "its level"


def slab_features(
    xyz: np.ndarray, query: np.ndarray, cell: float, half_height: float
) -> np.ndarray:
    """Metric vertical context: the points of a query point's xy column cell within
    ``half_height`` of its z (its slab).

    Unlike k-NN regions these do not depend on how densely a surface is scanned:
    a wire's slab holds the wire alone (its points at one level), a tall facade's
    the scan lines above and below the point, however far apart they are.

    Parameters
    ----------
    xyz : (n, 3) float array
    query : (m,) int array, indices into ``xyz``
    cell : float, > 0 m
        Side of the square xy cells (the grid of :func:`_column_extremes`).
    half_height : float, > 0 m

    Returns
    -------
    (m, 2) float64: the standard deviation of the slab's z (m) and the share of
    its points more than ``SLAB_LEVEL`` (or ``half_height`` if smaller) above or
    below the point (the point included in both). Not its point count, which grows with the scan density
    as k-NN radii shrink with it.
    """
    p = np.asarray(xyz, dtype=np.float64)
    q = np.asarray(query, dtype=np.int64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ShapeError(f"xyz must have shape (n, 3), got {p.shape}")
    for name, v in (("cell", cell), ("half_height", half_height)):
        if not (np.isfinite(v) and v > 0):
            raise ParameterError(
                f"slab_features: {name}={v!r} must be a finite number of metres > 0"
            )
    if q.size and (q.min() < 0 or q.max() >= p.shape[0]):
        raise ShapeError(f"query indices must be in 0..{p.shape[0] - 1}")
    if q.size == 0:
        return np.zeros((0, 2))
    c = np.floor((p[:, :2] - p[:, :2].min(axis=0)) / cell).astype(np.int64)
    key = c[:, 0] * (int(c[:, 1].max()) + 1) + c[:, 1]
    z = p[:, 2] - p[:, 2].min()
    span = float(z.max()) + 2.0 * half_height + 1.0  # one cell's z interval, with a gap
    v = key * span + z  # sorted: cell by cell, z within a cell
    order = np.argsort(v)
    vs = v[order]
    zs = z[order]  # (not vs mod span: a point at z = 0 can round into the cell before)
    cs1 = np.r_[0.0, np.cumsum(zs)]
    cs2 = np.r_[0.0, np.cumsum(zs * zs)]
    vq = v[q]
    lo = np.searchsorted(vs, vq - half_height, "left")
    hi = np.searchsorted(vs, vq + half_height, "right")
    n = np.maximum(hi - lo, 1)
    mean = (cs1[hi] - cs1[lo]) / n
    var = np.maximum((cs2[hi] - cs2[lo]) / n - mean * mean, 0.0)
    lv = min(SLAB_LEVEL, half_height)  # the level is part of the slab
    lev = np.searchsorted(vs, vq + lv, "right") - np.searchsorted(vs, vq - lv, "left")
    return np.c_[np.sqrt(var), 1.0 - lev / n]


def context_features(
    xyz: np.ndarray,
    query: np.ndarray,
    *,
    scales: tuple[int, ...] = (10, 30, 80),
    cells: tuple[float, ...] = (0.5, 1.5),
    near: np.ndarray | None = None,
    slab_cells: tuple[float, ...] = (),
    slab_heights: tuple[float, ...] = (1.0,),
    spin_scales: tuple[int, ...] = (),
    cylinder_scales: tuple[int, ...] = (),
) -> tuple[np.ndarray, list[str]]:
    """Multi-scale eigen-features and vertical-column features at query points.

    The support region of one scale cannot tell a low wall from a bush or a
    wire from a branch; several (Weinmann et al. 2015; Brodu & Lague 2012) and
    the shape of the vertical column around a point can.

    * per k of ``scales`` (the k-NN region of the query point, the point
      included): linearity (s1 - s2)/s1, planarity (s2 - s3)/s1, scattering
      s3/s1 (s = sqrt of the eigenvalues, :func:`workers.covariance.csr_eigen`),
      |n_z|, the normalised saliency (eq 3-2), |v1_z| of the major axis
      (``vert``: a wire's is 0, a pole's 1) and the vertical share of the
      variance (``zshare``: ground 0, wall about 1/2, pole 1), named e.g.
      ``lin_k30``. The last two tell a tall facade's scan lines (horizontal
      lines stacked in a vertical plane) from wires where height cannot: the
      training scans' walls may all be low;
    * per cell size of ``cells`` (metres, square xy cells of the block): the
      column's z range, the height of the column's top above the point and of
      the point above the column's bottom, e.g. ``zrange_c1.5``;
    * per cell size of ``slab_cells`` and half-height of ``slab_heights``: the
      z spread of the point's slab and the share of it off the point's level
      (:func:`slab_features`), e.g. ``slabz_c0.5_h1``, ``slaboff_c0.5_h1``;
    * per k of ``spin_scales``: the spin image (thesis ch. 5's feature list,
      :func:`workers.spin_images.spin_images`) of the query point's k-NN region
      about its normal at that scale, support R = the region's radius (so the
      image does not depend on the scan density), ``SPIN_ALPHA_BINS`` bins of
      alpha over [0, R] by ``SPIN_BETA_BINS`` bins of |beta| over [0, R]
      (folded: a normal's sign is arbitrary), normalised to sum 1, e.g.
      ``spin_k30_a0_b0`` (the share of the region at the point's own normal
      line and tangent plane);
    * per k of ``cylinder_scales``: the vertical-cylinder fit of the query
      point's k-NN region (:func:`workers.cylinders.cylinder_features`: log
      radius, relative residual and arc share of a circle fitted to its plan),
      e.g. ``cyl_logr_k30``: a trunk's or a pole's arc against a wall's strip.

    Parameters
    ----------
    xyz : (n, 3) float array
        All points of the block.
    query : (m,) int array
        Indices of the points whose features are wanted.
    scales : tuple of int, each 3..256, default (10, 30, 80)
    cells : tuple of float, each > 0 m, default (0.5, 1.5)
    near : (m, K) int array, optional
        Each query point's K nearest points, nearest first (itself included),
        K >= min(max(scales), n), when the caller has them (one k-NN query
        shared with other features); default: queried here.
    slab_cells : tuple of float, each > 0 m, default () (none)
    slab_heights : tuple of float, each > 0 m, default (1.0,)
    spin_scales : tuple of int, each 3..256, default () (none)
    cylinder_scales : tuple of int, each 3..256, default () (none)

    Returns
    -------
    (m, F) float32, finite everywhere, and the F names.
    """

    p = np.asarray(xyz, dtype=np.float64)
    q = np.asarray(query, dtype=np.int64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ShapeError(f"xyz must have shape (n, 3), got {p.shape}")
    if q.size and (q.min() < 0 or q.max() >= p.shape[0]):
        raise ShapeError(f"query indices must be in 0..{p.shape[0] - 1}")
    for key, ks in (
        ("scales", scales),
        ("spin_scales", spin_scales),
        ("cylinder_scales", cylinder_scales),
    ):
        for k in ks:
            if int(k) != k or not 3 <= k <= 256:
                raise ParameterError(f"{key}: k={k!r} must be an integer in 3..256")
    for name, vals in (
        ("cells", cells),
        ("slab_cells", slab_cells),
        ("slab_heights", slab_heights),
    ):
        for c in vals:
            if not (np.isfinite(c) and c > 0):
                raise ParameterError(f"{name}: {c!r} must be a finite number of metres > 0")
    names: list[str] = []
    for k in scales:
        names += [
            f"{n}_k{k}" for n in ("lin", "pla", "sca", "abs_nz", *SALIENCY_NAMES, "vert", "zshare")
        ]
    for c in cells:
        names += [f"{n}_c{c:g}" for n in ("zrange", "zabove", "zbelow")]
    for c in slab_cells:
        for h in slab_heights:
            names += [f"{n}_c{c:g}_h{h:g}" for n in ("slabz", "slaboff")]
    for k in spin_scales:
        names += [
            f"spin_k{k}_a{i}_b{j}" for i in range(SPIN_ALPHA_BINS) for j in range(SPIN_BETA_BINS)
        ]
    for k in cylinder_scales:
        names += [f"{n}_k{k}" for n in CYLINDER_NAMES]
    out = np.zeros((q.size, len(names)), dtype=np.float32)
    if q.size == 0 or p.shape[0] == 0:
        return out, names
    j = 0
    pq = p[q]
    every_k = (*scales, *spin_scales, *cylinder_scales)
    kmax = min(max(every_k), p.shape[0]) if every_k else 0
    if near is not None:
        near = np.asarray(near, dtype=np.int64)
        if near.shape[0] != q.size or near.ndim != 2 or near.shape[1] < kmax:
            raise ShapeError(f"near must have shape ({q.size}, >= {kmax}), got {near.shape}")
    elif kmax:  # one query at the largest k; the smaller regions are its prefixes (sorted)
        near = knn(p, k=kmax, query=pq, backend="pgeof").indices.reshape(q.size, kmax)
    else:
        near = np.zeros((q.size, 0), np.int64)

    regions: dict[int, Neighbourhoods] = {}

    def region(k: int) -> Neighbourhoods:  # the k-NN prefix of ``near`` as CSR (once per k)
        kk = min(int(k), kmax)
        if kk not in regions:
            idx = np.ascontiguousarray(near[:, :kk]).reshape(-1)
            r = np.linalg.norm(p[near[:, kk - 1]] - pq, axis=1)
            ip = np.arange(0, (q.size + 1) * kk, kk, dtype=np.int64)
            regions[kk] = Neighbourhoods(ip, idx, r)
        return regions[kk]

    normals: dict[int, np.ndarray] = {}
    for k in scales:
        nb = region(k)
        w, nrm, sal, vert = csr_eigen(
            p, neighbourhoods=nb, centres=pq, saliency_floor=SALIENCY_FLOOR, verticality=True
        )
        assert sal is not None and vert is not None
        normals[int(k)] = nrm
        sv = np.sqrt(w)
        s1 = np.where(sv[:, 0] > 0, sv[:, 0], 1.0)
        out[:, j] = (sv[:, 0] - sv[:, 1]) / s1
        out[:, j + 1] = (sv[:, 1] - sv[:, 2]) / s1
        out[:, j + 2] = sv[:, 2] / s1
        out[:, j + 3] = np.abs(nrm[:, 2])
        out[:, j + 4 : j + 7] = sal
        out[:, j + 7 : j + 9] = vert
        j += 9
    z = p[q, 2]
    for c in cells:
        zmax, zmin = _column_extremes(p, float(c))
        out[:, j] = zmax[q] - zmin[q]
        out[:, j + 1] = zmax[q] - z
        out[:, j + 2] = z - zmin[q]
        j += 3
    for c in slab_cells:
        for h in slab_heights:
            out[:, j : j + 2] = slab_features(p, q, float(c), float(h))
            j += 2
    nspin = SPIN_ALPHA_BINS * SPIN_BETA_BINS
    for k in spin_scales:
        out[:, j : j + nspin] = _folded_spin(p, pq, region(k), normals.get(int(k)))
        j += nspin
    for k in cylinder_scales:
        out[:, j : j + 3] = cylinder_features(p, region(k))
        j += 3
    np.nan_to_num(out, copy=False, nan=0.0, posinf=0.0, neginf=0.0)
    return out, names


def local_ground(z: np.ndarray, groups: np.ndarray, *, quantile: float = 0.02) -> np.ndarray:
    """Ground height of each point's group: the ``quantile`` of the group's z.

    Parameters
    ----------
    z : (n,) float array, metres
    groups : (n,) int array
        A group id per point, e.g. the division ordinal.
    quantile : float, 0..1, default 0.02
        0 is the lowest point; a low quantile ignores a few points below ground.
    """
    zz = np.asarray(z, dtype=np.float64)
    g = np.asarray(groups)
    if zz.ndim != 1 or g.shape != zz.shape:
        raise ShapeError(f"z and groups must be (n,) arrays, got {zz.shape} and {g.shape}")
    if not 0 <= quantile <= 1:
        raise ParameterError(f"quantile={quantile!r} must be in 0..1")
    if zz.size == 0:
        return zz.copy()
    order = np.lexsort((zz, g))
    sg = g[order]
    start = np.flatnonzero(np.r_[True, sg[1:] != sg[:-1]])
    size = np.diff(np.r_[start, sg.size])
    pick = start + np.floor(quantile * (size - 1)).astype(np.int64)
    ground_of_run = zz[order][pick]
    run = np.repeat(np.arange(start.size), size)
    out = np.empty_like(zz)
    out[order] = ground_of_run[run]
    return out


def feature_matrix(
    *,
    features: EigenFeatures,
    height: np.ndarray,
    nrgb: np.ndarray | None = None,
    intensity: np.ndarray | None = None,
    spin: np.ndarray | None = None,
    spin_names: list[str] | None = None,
) -> tuple[np.ndarray, list[str]]:
    """The classifier's features as one float32 matrix with named columns.

    Columns: normalised saliency (eq 3-2: clutterness, surfaceness, curveness),
    log(1 + plain saliency / median) (eq 3-1, scaled per tile), ``abs_nz``,
    ``height`` (m above the local ground), then ``nr, ng, nb`` (eq 2-3),
    ``intensity`` (0..1) and the spin-image bins when given. Non-finite
    values are replaced by 0 so the matrix is finite everywhere.
    """
    n = features.eigenvalues.shape[0]
    cols: list[np.ndarray] = []
    names: list[str] = []
    for j, nm in enumerate(SALIENCY_NAMES):
        cols.append(features.saliency[:, j])
        names.append(nm)
    plain = saliency(features.eigenvalues)
    scale = np.median(plain, axis=0) if n else np.ones(3)
    scale = np.where(scale > 0, scale, 1.0)
    for j, nm in enumerate(SALIENCY_NAMES):
        cols.append(np.log1p(np.maximum(plain[:, j], 0.0) / scale[j]))
        names.append(f"plain_{nm}")
    cols.append(np.abs(features.normals[:, 2]))
    names.append("abs_nz")
    h = np.asarray(height, dtype=np.float64)
    if h.shape != (n,):
        raise ShapeError(f"height must have shape ({n},), got {h.shape}")
    cols.append(h)
    names.append("height")
    if nrgb is not None:
        c = np.asarray(nrgb, dtype=np.float64).reshape(n, 3)
        cols += [c[:, 0], c[:, 1], c[:, 2]]
        names += ["nr", "ng", "nb"]
    if intensity is not None:
        cols.append(np.asarray(intensity, dtype=np.float64).reshape(n) / 65535.0)
        names.append("intensity")
    if spin is not None:
        s = np.asarray(spin, dtype=np.float64).reshape(n, -1)
        cols += list(s.T)
        names += spin_names or [f"spin_{i}" for i in range(s.shape[1])]
    mat = np.stack(cols, axis=1) if cols else np.zeros((n, 0))
    mat = np.where(np.isfinite(mat), mat, 0.0).astype(np.float32)
    return mat, names


def region_features(
    xyz: np.ndarray,
    indptr: np.ndarray,
    members: np.ndarray,
    centres: np.ndarray,
    radius: np.ndarray,
    *,
    ground_z: np.ndarray,
    nrgb: np.ndarray | None = None,
    intensity: np.ndarray | None = None,
    eigen: EigenFeatures | None = None,
) -> tuple[np.ndarray, list[str]]:
    """The classifier's feature matrix of support regions (super-voxels or k-NN regions).

    Each region is the CSR list ``members[indptr[r]:indptr[r + 1]]`` of points
    of ``xyz`` around ``centres[r]`` with size ``radius[r]``: its region
    covariance (3.2) gives the normalised and plain saliency (eqs 3-1, 3-2)
    and the TLS normal (eq 3-3, ``abs_nz``); ``height`` is the centre's height
    above ``ground_z`` (m); with colours the members' mean normalised RGB
    (eq 2-3), with intensity their mean; then ``log_radius`` and
    ``log_count`` (the adaptive scale of ch. 4 is itself a feature).

    ``eigen``, the regions' :class:`EigenFeatures` when already computed (the
    ``features`` stage has them for the super-voxels), saves the covariances.

    Returns
    -------
    (matrix, names) as :func:`feature_matrix`: float32, finite everywhere.
    """

    c = np.asarray(centres, dtype=np.float64)
    r = np.asarray(radius, dtype=np.float64)
    ip = np.asarray(indptr, dtype=np.int64)
    mb = np.asarray(members, dtype=np.int64)
    nb = Neighbourhoods(ip, mb, r)
    if eigen is not None and eigen.eigenvalues.shape[0] == c.shape[0]:
        ef = eigen
    else:  # the compiled pass (region_covariance's eigenvalues to 1e-13, normals up to sign)
        w, nrm, sal, _ = csr_eigen(
            xyz, neighbourhoods=nb, centres=c, saliency_floor=SALIENCY_FLOOR
        )
        assert sal is not None
        ef = EigenFeatures(w, nrm, r, sal)
    counts = np.diff(ip)
    owner = np.repeat(np.arange(c.shape[0]), counts)
    safe = np.maximum(counts, 1)[:, None]

    def mean_of(v: np.ndarray) -> np.ndarray:
        v2 = np.asarray(v, dtype=np.float64)
        v2 = v2 if v2.ndim == 2 else v2.reshape(-1, 1)
        g = v2[mb]
        out = np.column_stack(
            [np.bincount(owner, weights=g[:, j], minlength=c.shape[0]) for j in range(g.shape[1])]
        )
        return out / safe

    mat, names = feature_matrix(
        features=ef,
        height=c[:, 2] - np.asarray(ground_z, dtype=np.float64),
        nrgb=None if nrgb is None else mean_of(nrgb),
        intensity=None if intensity is None else mean_of(intensity)[:, 0],
    )
    extra = np.c_[np.log(np.maximum(r, 1e-6)), np.log(np.maximum(counts, 1))].astype(np.float32)
    return np.c_[mat, extra], [*names, "log_radius", "log_count"]
