"""Super-voxels: adaptive-scale over-segmentation (thesis 4.3, Algorithm 4-1).

Spheres centred on seed points whose radius is refined by the 3-D scale theory
of eqs 4-1 .. 4-4 (:mod:`workers.scale`), repeated from uncovered seeds until
every point belongs to at least one sphere. Spheres may overlap.

Algorithm 4-1, per seed p (k starts at ``k0`` = 15)::

    iterate at most ``max_iterations`` (10) times:
        r = distance from p to its k-th nearest neighbour (k >= 2)
        d = distance from p to the least-squares plane of p and its k neighbours
        mu = mean distance from p to those neighbours
        rho, kappa, r_new, k_new by eqs 4-1 .. 4-4
        stop when k_new > k_threshold or k_new == k (saturation)
    the points within r_new of p form the super-voxel

Batched evaluation (speed by design). The thesis picks one random uncovered
point at a time. Here each *round* draws a random priority for every uncovered
point, takes the highest-priority point of every cell of a grid (cell side
about one super-voxel diameter) as a candidate, refines all candidates at once
(k-d tree queries and plane fits in batches, grouped by k), and then accepts
candidates in priority order exactly as the sequential algorithm would: a
candidate is dropped when an accepted, higher-priority sphere of the round
covers it. A sphere's radius depends only on the points, never on coverage, so
a round gives exactly the spheres Algorithm 4-1 gives when it visits seeds in
that order. The one deviation is the seed order: random, but stratified over
the cells (no two candidates of a round share a cell) instead of uniform over
all uncovered points. ``tests/workers/test_supervoxels.py`` checks that the
statistics (counts, radii, coverage) match the one-seed-at-a-time reference
:func:`supervoxels_sequential`.

Two bounds keep every sphere finite: when k_new exceeds ``k_threshold`` the
radius is cut to the one holding ``k_threshold`` points at the sphere's
density (sqrt(k_threshold / (pi rho))), and ``r_max`` (if > 0) caps it. A
sphere of radius 0 (duplicate points) holds the points at its seed.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from itertools import chain
from typing import Any, ClassVar

import numpy as np
from scipy.spatial import cKDTree

from .colour import normalised_rgb
from .errors import ParameterError, ShapeError
from .params import Params, flag, integer, number, param
from .scale import scale_step

__all__ = [
    "SupervoxelParams",
    "Supervoxels",
    "supervoxels",
    "supervoxels_sequential",
]

_CELL_FACTOR = 4.0  # automatic cell side, in median radii
_TAIL_POINTS = 64  # a round with at most this many uncovered points takes them all
_QUERY_ENTRIES = 1 << 23  # prefix-sum values per batch of seeds (64 MB of float64)


@dataclass(frozen=True)
class SupervoxelParams(Params):
    """Parameters of Algorithm 4-1 (each field's declaration gives its unit and range).

    The defaults of ``sigma``, ``d1`` and ``d2`` are ``urbanmodel calibrate`` on
    the scans of ``urbanmodel demo`` (the 1 M point synthetic city block, range
    noise 0.01 m, seed 0).
    """

    SECTION: ClassVar[str] = "supervoxels"
    k0: int = param(
        15, integer(2, 256), unit="points", source="Algorithm 4-1",
        doc="Initial neighbourhood size (thesis: 15).",
    )  # fmt: skip
    max_iterations: int = param(
        10, integer(1, 100), source="Algorithm 4-1",
        doc="Radius refinements per seed (thesis: at most 10).",
    )  # fmt: skip
    k_threshold: int = param(
        300, integer("k0", 4096), unit="points", source="eq 4-4",
        doc="Stop when k_new exceeds it; the sphere then holds about this many points.",
    )  # fmt: skip
    sigma: float = param(
        0.0063, number(0, 10, lo_open=True), unit="metres", source="eq 4-3",
        doc="Sensor noise constant (`urbanmodel calibrate` estimates it).",
    )  # fmt: skip
    d1: float = param(
        1.63, number(0), source="eqs 4-3, 4-6",
        doc="Constant of eq 4-3 (`urbanmodel calibrate` fits it by eq 4-6).",
    )  # fmt: skip
    d2: float = param(
        41.1, number(0), source="eqs 4-3, 4-6",
        doc="Constant of eq 4-3 (`urbanmodel calibrate` fits it by eq 4-6).",
    )  # fmt: skip
    eps: float = param(
        0.1, number(0, 1, lo_open=True), source="eq 4-5", doc="Chebyshev bound."
    )  # fmt: skip
    damp: float = param(
        0.2, number(0, 1, lo_open=True), source="eq 4-3",
        doc="Damping of the radius update.",
    )  # fmt: skip
    colour: bool = param(
        True, flag(), source="eq 4-3",
        doc="Use the colour-variance factor when the scan has RGB.",
    )  # fmt: skip
    r_max: float = param(
        0.0, number(0), unit="metres", source="beyond the thesis",
        doc="Cap of the radius; 0 = none (k_threshold bounds it anyway).",
    )  # fmt: skip
    cell: float = param(
        0.0, number(0), unit="metres", source="beyond the thesis",
        doc="Grid cell of the batched seed rounds; 0 = automatic (four median radii). "
        "It changes the seed order only.",
    )  # fmt: skip

    def _check(self) -> None:
        if self.d1 == 0 and self.d2 == 0:
            raise self.invalid(
                "d1",
                "with d2 = 0 is out of range; valid: d1 and d2 not both 0 (radii shrink to 0)",
            )


@dataclass(frozen=True)
class Supervoxels:
    """The over-segmentation of a point set.

    Attributes
    ----------
    seeds : (m,) int64
        Index of each super-voxel's seed point.
    radius : (m,) float64
        Final radius r_new (metres).
    iterations : (m,) int64
        Refinements used (1..max_iterations).
    indptr : (m + 1,) int64
    members : (nnz,) int64
        Super-voxel ``s`` holds ``members[indptr[s]:indptr[s + 1]]`` (sorted).
    point_indptr : (n + 1,) int64
    point_supervoxels : (nnz,) int64
        Point ``i`` is in ``point_supervoxels[point_indptr[i]:point_indptr[i + 1]]``.
    primary : (n,) int64
        Each point's primary super-voxel: the covering one with the nearest seed
        (ties: the lower id); -1 for a point no super-voxel covers (only points
        outside ``eligible`` can be uncovered).
    """

    seeds: np.ndarray
    radius: np.ndarray
    iterations: np.ndarray
    indptr: np.ndarray
    members: np.ndarray
    primary: np.ndarray

    @cached_property
    def _transpose(self) -> tuple[np.ndarray, np.ndarray]:
        owner = np.repeat(np.arange(self.n_supervoxels, dtype=np.int64), np.diff(self.indptr))
        order = np.argsort(self.members, kind="stable")  # by point, then super-voxel id
        counts = np.bincount(self.members, minlength=self.primary.shape[0])
        return np.r_[0, np.cumsum(counts)].astype(np.int64), owner[order]

    @property
    def point_indptr(self) -> np.ndarray:
        """(n + 1,) int64 (computed on first use)."""
        return self._transpose[0]

    @property
    def point_supervoxels(self) -> np.ndarray:
        """(nnz,) int64, each point's super-voxels in id order (computed on first use)."""
        return self._transpose[1]

    @property
    def n_supervoxels(self) -> int:
        return int(self.seeds.shape[0])

    @property
    def counts(self) -> np.ndarray:
        return np.diff(self.indptr)


# ------------------------------------------------------------------ checks
def _params(params: Any) -> SupervoxelParams:
    if params is None:
        return SupervoxelParams()
    if not isinstance(params, SupervoxelParams):
        raise ParameterError(
            f"params must be a SupervoxelParams, got {type(params).__name__} "
            "(use SupervoxelParams.from_dict for a dict)"
        )
    return params


def _check_inputs(
    xyz: np.ndarray, rgb: np.ndarray | None, eligible: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    p = np.asarray(xyz, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ShapeError(f"xyz must have shape (n, 3), got {p.shape}")
    if p.size and not np.isfinite(p).all():
        bad = int(np.flatnonzero(~np.isfinite(p).all(axis=1))[0])
        raise ShapeError(f"xyz holds non-finite coordinates (first at point {bad})")
    n = p.shape[0]
    nrgb = None
    if rgb is not None:
        c = np.asarray(rgb)
        if c.shape != (n, 3):
            raise ShapeError(f"rgb must have shape ({n}, 3), got {c.shape}")
        nrgb = normalised_rgb(c)
    if eligible is None:
        el = np.ones(n, dtype=bool)
    else:
        el = np.asarray(eligible)
        if el.shape != (n,) or el.dtype != bool:
            raise ShapeError(f"eligible must be a ({n},) bool array, got {el.shape} {el.dtype}")
    return p, nrgb, el


# --------------------------------------------------------------- refinement
def _levels(k0: int, kcap: int) -> list[int]:
    """Neighbour counts fetched per seed: 2 k0 (at least 32), x4 each level, up to kcap."""
    out = []
    kk = max(2 * k0, 32)
    while kk < kcap:
        out.append(kk)
        kk *= 4
    out.append(kcap)
    return out


def _prefix_sums(
    tree: cKDTree,
    p: np.ndarray,
    cols: np.ndarray,
    seed_idx: np.ndarray,
    kf: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cumulative sums over each seed's ``kf`` nearest neighbours (the seed first).

    ``cols`` holds the point attributes channel-first: x, y, z and, with
    colours, the normalised R, G, B. Channels of the result (channel-first,
    shape (ch, m, kf + 1)): the offset from the seed (3), its products xx, xy,
    xz, yy, yz, zz (6), the distance (1), and with colours R, G, B and their
    squares (6). Entry ``j`` of a seed sums its first ``j + 1`` points (the
    seed and ``j`` neighbours), so any k <= kf costs one lookup. Also returns
    the neighbours' distances and indices, (m, kf + 1) each.
    """
    dist, nbr = tree.query(p[seed_idx], k=kf + 1)
    m = seed_idx.size
    dist = np.asarray(dist, dtype=np.float64).reshape(m, kf + 1)
    nbr = np.asarray(nbr, dtype=np.int64).reshape(m, kf + 1)
    colour = cols.shape[0] > 3
    s = np.empty((16 if colour else 10, m, kf + 1))
    for j in range(3):
        np.take(cols[j], nbr, out=s[j])
        s[j] -= cols[j][seed_idx][:, None]
    np.multiply(s[0], s[0], out=s[3])
    np.multiply(s[0], s[1], out=s[4])
    np.multiply(s[0], s[2], out=s[5])
    np.multiply(s[1], s[1], out=s[6])
    np.multiply(s[1], s[2], out=s[7])
    np.multiply(s[2], s[2], out=s[8])
    s[9] = dist
    if colour:
        for j in range(3):
            np.take(cols[3 + j], nbr, out=s[10 + j])
            np.multiply(s[10 + j], s[10 + j], out=s[13 + j])
    np.cumsum(s, axis=2, out=s)
    return s, dist, nbr


def _smallest_eigvec(c: tuple[np.ndarray, ...]) -> np.ndarray:
    """Unit eigenvector of the smallest eigenvalue of symmetric 3x3 matrices.

    ``c = (xx, xy, xz, yy, yz, zz)``, each (m,). Closed form: the eigenvalues by
    the trigonometric method (Smith 1961), the eigenvector as the largest cross
    product of two rows of A - l3 I; matrices where that is ill-conditioned (a
    repeated smallest eigenvalue, e.g. collinear or isotropic points) fall back
    to LAPACK.
    """
    xx, xy, xz, yy, yz, zz = c
    m = xx.shape[0]
    q = (xx + yy + zz) / 3.0
    a, b, f = xx - q, yy - q, zz - q
    p1 = xy * xy + xz * xz + yz * yz
    p2 = a * a + b * b + f * f + 2.0 * p1
    pp = np.sqrt(p2 / 6.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(pp > 0, 1.0 / pp, 0.0)
    # det(B) / 2 with B = (A - q I) / p
    det = a * (b * f - yz * yz) - xy * (xy * f - yz * xz) + xz * (xy * yz - b * xz)
    rr = np.clip(det * inv * inv * inv / 2.0, -1.0, 1.0)
    phi = np.arccos(rr) / 3.0
    l3 = q + 2.0 * pp * np.cos(phi + 2.0 * np.pi / 3.0)  # the smallest
    # rows of A - l3 I: (a0, xy, xz), (xy, b1, yz), (xz, yz, c2)
    a0, b1, c2 = xx - l3, yy - l3, zz - l3
    c01 = np.stack([xy * yz - xz * b1, xz * xy - a0 * yz, a0 * b1 - xy * xy], axis=1)
    c02 = np.stack([xy * c2 - xz * yz, xz * xz - a0 * c2, a0 * yz - xy * xz], axis=1)
    c12 = np.stack([b1 * c2 - yz * yz, yz * xz - xy * c2, xy * yz - b1 * xz], axis=1)
    n01, n02, n12 = (np.einsum("ij,ij->i", v, v) for v in (c01, c02, c12))
    vec = np.where((n01 >= n02)[:, None], c01, c02)
    nbest = np.maximum(n01, n02)
    vec = np.where((n12 > nbest)[:, None], c12, vec)
    nrm = np.sqrt(np.maximum(nbest, n12))
    scale = np.maximum(p2, 1e-300)  # |A - q I|^2: the cross products scale as its square
    bad = ~(nrm > 1e-10 * scale) | ~np.isfinite(nrm)
    out = np.empty((m, 3))
    good = ~bad
    out[good] = vec[good] / nrm[good, None]
    if bad.any():
        cov = np.empty((int(bad.sum()), 3, 3))
        cov[:, 0, 0], cov[:, 1, 1], cov[:, 2, 2] = xx[bad], yy[bad], zz[bad]
        cov[:, 0, 1] = cov[:, 1, 0] = xy[bad]
        cov[:, 0, 2] = cov[:, 2, 0] = xz[bad]
        cov[:, 1, 2] = cov[:, 2, 1] = yz[bad]
        out[bad] = np.linalg.eigh(cov)[1][:, :, 0]
    return out


def _step(
    s: np.ndarray, kq: np.ndarray, r: np.ndarray, prm: SupervoxelParams, colour: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One iteration of eqs 4-1 .. 4-4 from the prefix sums at k = ``kq``.

    Returns r_new (bounded), k_new (float) and whether k_new exceeds the threshold.
    """
    cnt = (kq + 1).astype(np.float64)
    mx, my, mz = (s[j] / cnt for j in range(3))
    xx, xy, xz, yy, yz, zz = (s[j] / cnt for j in range(3, 9))
    normal = _smallest_eigvec(
        (xx - mx * mx, xy - mx * my, xz - mx * mz, yy - my * my, yz - my * mz, zz - mz * mz)
    )
    # the seed (the origin) to the least-squares plane through the centroid
    d = np.abs(mx * normal[:, 0] + my * normal[:, 1] + mz * normal[:, 2])
    mu = s[9] / kq
    cvar = None
    if colour:
        cm = s[10:13] / cnt
        cvar = np.clip((s[13:16] / cnt - cm * cm).max(axis=0), 0.0, 1.0)
    st = scale_step(
        r, kq, d, mu, sigma=prm.sigma, d1=prm.d1, d2=prm.d2, eps=prm.eps, damp=prm.damp,
        colour_var=cvar,
    )  # fmt: skip
    over = st.k_new > prm.k_threshold
    with np.errstate(divide="ignore", invalid="ignore"):
        r_thr = np.where(np.isinf(st.rho), 0.0, np.sqrt(prm.k_threshold / (np.pi * st.rho)))
    r_new = np.where(over, np.minimum(st.r_new, r_thr), st.r_new)
    if prm.r_max > 0:
        r_new = np.minimum(r_new, prm.r_max)
    return r_new, st.k_new, over


def _columns(p: np.ndarray, nrgb: np.ndarray | None, prm: SupervoxelParams) -> np.ndarray:
    """x, y, z (and normalised R, G, B when the colour term is on), channel-first."""
    use = nrgb is not None and prm.colour
    cols = np.empty((6 if use else 3, p.shape[0]))
    cols[:3] = p.T
    if use:
        cols[3:] = np.asarray(nrgb).T
    return cols


def _refine(
    tree: cKDTree,
    p: np.ndarray,
    cols: np.ndarray,
    seeds: np.ndarray,
    prm: SupervoxelParams,
    *,
    defer: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, _Members]:
    """Final radius, iterations, deferral and members of each seed (eqs 4-1 .. 4-4, batched).

    Each seed's neighbours are fetched once per level (2 k0, then x4, up to the
    k threshold) and turned into prefix sums, so an iteration at any k is a
    lookup; a seed whose k outgrows its level moves on to the next one with
    its state (k, iterations done).

    With ``defer``, ``seeds`` are in priority order, and before each further
    level a seed still growing that lies inside the current sphere of a
    higher-priority seed (finished, or still growing) is deferred: it is
    dropped from this round (it will most likely be covered) and stays
    uncovered for the next, so no work is spent on its larger neighbourhoods.
    Deferral only shrinks the round's candidate set, which keeps the
    acceptance exact.

    The members (the points within the final radius) come from the last
    neighbourhood fetched when the radius is below its farthest distance, so
    most spheres need no ball query (:class:`_Members`).
    """
    n = p.shape[0]
    m = seeds.shape[0]
    radius = np.zeros(m)
    iters = np.zeros(m, dtype=np.int64)
    deferred = np.zeros(m, dtype=bool)
    members = _Members(m, n)
    if n < 2 or m == 0:
        return radius, np.ones(m, dtype=np.int64), deferred, members
    kcap = min(int(prm.k_threshold), n - 1)
    k = np.full(m, min(max(int(prm.k0), 2), n - 1), dtype=np.int64)
    colour = cols.shape[0] > 3
    ch = 16 if colour else 10
    pending = np.arange(m)
    for level, kf in enumerate(_levels(int(prm.k0), kcap)):
        if defer and level and pending.size:
            pending = _defer(p, seeds, radius, pending, deferred)
        if pending.size == 0:
            break
        moved: list[np.ndarray] = []
        step = max(1, _QUERY_ENTRIES // ((kf + 1) * ch))
        for c0 in range(0, pending.size, step):
            chunk = pending[c0 : c0 + step]
            s, dist, nbr = _prefix_sums(tree, p, cols, seeds[chunk], kf)
            rows = np.arange(chunk.size)
            live = np.ones(chunk.size, dtype=bool)
            while live.any():
                a = np.flatnonzero(live)
                kq = k[chunk[a]]
                up = kq > kf
                if up.any():
                    moved.append(chunk[a[up]])
                    live[a[up]] = False
                    a, kq = a[~up], kq[~up]
                    if a.size == 0:
                        break
                sa = s[:, rows[a], kq]
                r = dist[rows[a], kq]  # distance to the k-th neighbour
                r_new, k_new, over = _step(sa, kq, r, prm, colour)
                g = chunk[a]
                iters[g] += 1
                knew = np.clip(np.minimum(k_new, kcap), 2, kcap).astype(np.int64)
                stop = over | (knew == kq) | (r <= 0) | (iters[g] >= prm.max_iterations)
                radius[g] = r_new
                k[g] = knew
                live[a[stop]] = False
                if stop.any():
                    members.add(g[stop], r_new[stop], dist[rows[a[stop]]], nbr[rows[a[stop]]])
                # seeds that go on keep their new k (and may need the next level)
        pending = np.concatenate(moved) if moved else np.zeros(0, dtype=np.int64)
        pending.sort()
    return radius, np.maximum(iters, 1), deferred, members


class _Members:
    """Members of spheres taken from their fetched neighbourhoods.

    For a sphere of radius r whose fetched neighbourhood reaches farther than
    r (or holds every point), the points within r are exactly the fetched ones
    within r. Others are marked for a ball query.
    """

    def __init__(self, m: int, n: int) -> None:
        self.n = n
        self.count = np.zeros(m, dtype=np.int64)
        self.known = np.zeros(m, dtype=bool)
        self._ids: list[np.ndarray] = []
        self._counts: list[np.ndarray] = []
        self._flat: list[np.ndarray] = []

    def add(self, ids: np.ndarray, r: np.ndarray, dist: np.ndarray, nbr: np.ndarray) -> None:
        kf = dist.shape[1] - 1
        ok = (r < dist[:, kf]) | (kf >= self.n - 1)
        if not ok.any():
            return
        ids, r, dist, nbr = ids[ok], r[ok], dist[ok], nbr[ok]
        inside = dist <= r[:, None]
        cnt = inside.sum(axis=1)
        srt = np.sort(np.where(inside, nbr, self.n), axis=1)
        flat = srt[np.arange(kf + 1)[None, :] < cnt[:, None]]
        self.known[ids] = True
        self.count[ids] = cnt
        self._ids.append(ids)
        self._counts.append(cnt)
        self._flat.append(flat)

    def csr(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """CSR (indptr, members) of the spheres ``ids`` (all known), in that order."""
        if not self._ids:
            return np.zeros(1, dtype=np.int64), np.zeros(0, dtype=np.int64)
        all_ids = np.concatenate(self._ids)
        cnt = np.concatenate(self._counts)
        flat = np.concatenate(self._flat)
        start = np.r_[0, np.cumsum(cnt)[:-1]]
        where = np.full(self.count.shape[0], -1, dtype=np.int64)
        where[all_ids] = np.arange(all_ids.size)
        seg = where[ids]
        c = cnt[seg]
        indptr = np.r_[0, np.cumsum(c)].astype(np.int64)
        pos = np.repeat(start[seg] - indptr[:-1], c) + np.arange(int(indptr[-1]))
        return indptr, flat[pos]


def _defer(
    p: np.ndarray, seeds: np.ndarray, radius: np.ndarray, pending: np.ndarray, deferred: np.ndarray
) -> np.ndarray:
    """Mark (in ``deferred``) the pending seeds inside a higher-priority seed's sphere."""
    cov = np.flatnonzero(~deferred)
    t = cKDTree(p[seeds[pending]])
    lists = t.query_ball_point(p[seeds[cov]], radius[cov], return_sorted=False)
    lens = np.fromiter(map(len, lists), dtype=np.int64, count=cov.size)
    if lens.sum() == 0:
        return pending
    i = np.repeat(cov, lens)
    j = pending[np.fromiter(chain.from_iterable(lists), dtype=np.int64, count=int(lens.sum()))]
    deferred[j[i < j]] = True
    return pending[~deferred[pending]]


# ----------------------------------------------------------------- assembly
def _ball_members(
    tree: cKDTree, p: np.ndarray, seeds: np.ndarray, radius: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """CSR (indptr, members) of the points within each seed's radius."""
    if seeds.size == 0:
        return np.zeros(1, dtype=np.int64), np.zeros(0, dtype=np.int64)
    lists = tree.query_ball_point(p[seeds], radius, return_sorted=True)
    lens = np.fromiter(map(len, lists), dtype=np.int64, count=seeds.size)
    flat = np.fromiter(chain.from_iterable(lists), dtype=np.int64, count=int(lens.sum()))
    return np.r_[0, np.cumsum(lens)].astype(np.int64), flat


def _round_members(
    tree: cKDTree,
    p: np.ndarray,
    seeds: np.ndarray,
    radius: np.ndarray,
    which: np.ndarray,
    mem: _Members,
) -> tuple[np.ndarray, np.ndarray]:
    """CSR members of a round's accepted spheres: fetched ones, else a ball query."""
    known = mem.known[which]
    if known.all():
        return mem.csr(which)
    if not known.any():
        return _ball_members(tree, p, seeds, radius)
    ip_k, mb_k = mem.csr(which[known])
    ip_b, mb_b = _ball_members(tree, p, seeds[~known], radius[~known])
    cnt = np.zeros(seeds.size, dtype=np.int64)
    cnt[known] = np.diff(ip_k)
    cnt[~known] = np.diff(ip_b)
    indptr = np.r_[0, np.cumsum(cnt)].astype(np.int64)
    out = np.empty(int(indptr[-1]), dtype=np.int64)
    kpos = np.flatnonzero(known)
    bpos = np.flatnonzero(~known)
    dst_k = np.repeat(indptr[kpos] - ip_k[:-1], np.diff(ip_k)) + np.arange(mb_k.size)
    dst_b = np.repeat(indptr[bpos] - ip_b[:-1], np.diff(ip_b)) + np.arange(mb_b.size)
    out[dst_k] = mb_k
    out[dst_b] = mb_b
    return indptr, out


def _accept(
    p: np.ndarray,
    cand: np.ndarray,
    pri: np.ndarray,
    radius: np.ndarray,
    covered: np.ndarray,
) -> np.ndarray:
    """Candidates Algorithm 4-1 would visit, in priority order (bool per candidate).

    Candidate j is rejected when an accepted candidate i of higher priority
    (smaller ``pri``) has j within its sphere; ``covered`` (from earlier
    rounds) never holds a candidate.
    """
    m = cand.size
    if m <= 1:
        return np.ones(m, dtype=bool)
    t = cKDTree(p[cand])
    lists = t.query_ball_point(p[cand], radius, return_sorted=False)
    lens = np.fromiter(map(len, lists), dtype=np.int64, count=m)
    coverer = np.repeat(np.arange(m), lens)
    covered_c = np.fromiter(chain.from_iterable(lists), dtype=np.int64, count=int(lens.sum()))
    keep = (coverer != covered_c) & (pri[coverer] < pri[covered_c])
    coverer, covered_c = coverer[keep], covered_c[keep]
    state = np.zeros(m, dtype=np.int8)  # 0 undecided, 1 accepted, -1 rejected
    while True:
        und = state == 0
        if not und.any():
            break
        live = state[coverer] >= 0  # coverers not rejected
        # a candidate covered by an accepted coverer is rejected
        rej = np.zeros(m, dtype=bool)
        rej[covered_c[live & (state[coverer] == 1)]] = True
        # a candidate with no undecided or accepted coverer is accepted
        blocked = np.zeros(m, dtype=bool)
        blocked[covered_c[live]] = True
        newly_acc = und & ~blocked
        newly_rej = und & rej
        if not (newly_acc.any() or newly_rej.any()):  # cannot happen (priorities are total)
            raise RuntimeError("super-voxel acceptance did not progress")
        state[newly_acc] = 1
        state[newly_rej] = -1
    return state == 1


def _cell_candidates(p: np.ndarray, unc: np.ndarray, cell: float, lo: np.ndarray) -> np.ndarray:
    """The first point of ``unc`` (listed in visiting order) in every grid cell.

    Cells are hashed into a table of about 2 |unc| slots; cells sharing a slot
    share its one candidate (they give fewer candidates, never a wrong one).
    """
    q = np.floor((p[unc] - lo) / cell).astype(np.int64)
    h = (q[:, 0] * 73856093) ^ (q[:, 1] * 19349663) ^ (q[:, 2] * 83492791)
    size = 2 * unc.size + 1
    h %= size
    slot = np.full(size, unc.size, dtype=np.int64)
    np.minimum.at(slot, h, np.arange(unc.size))
    first = slot[slot < unc.size]
    first.sort()  # keep the visiting order
    return unc[first]


class _Primary:
    """Each point's covering super-voxel with the nearest seed, updated round by round.

    Ties (equal distances) go to the lower super-voxel id, i.e. the one
    accepted first.
    """

    def __init__(self, n: int) -> None:
        self.d2 = np.full(n, np.inf)
        self.sv = np.full(n, -1, dtype=np.int64)

    def update(
        self, p: np.ndarray, seeds: np.ndarray, ids: np.ndarray, indptr: np.ndarray, mb: np.ndarray
    ) -> None:
        if mb.size == 0:
            return
        rep = np.repeat(np.arange(seeds.size), np.diff(indptr))
        diff = p[mb] - p[seeds[rep]]
        d2 = np.einsum("ij,ij->i", diff, diff)
        sv = ids[rep]
        before = self.d2[mb]
        np.minimum.at(self.d2, mb, d2)
        now = self.d2[mb]
        self.sv[mb[now < before]] = np.iinfo(np.int64).max  # a nearer seed: forget the old one
        tie = d2 == now
        np.minimum.at(self.sv, mb[tie], sv[tie])


def _concat_csr(parts: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    if not parts:
        return np.zeros(1, dtype=np.int64), np.zeros(0, dtype=np.int64)
    counts = np.concatenate([np.diff(ip) for ip, _ in parts])
    members = np.concatenate([mb for _, mb in parts])
    return np.r_[0, np.cumsum(counts)].astype(np.int64), members


# --------------------------------------------------------------------- API
def supervoxels(
    xyz: np.ndarray,
    rgb: np.ndarray | None = None,
    *,
    params: SupervoxelParams | None = None,
    eligible: np.ndarray | None = None,
    rng: np.random.Generator | int | None = None,
) -> Supervoxels:
    """Over-segment points into super-voxels (Algorithm 4-1, batched rounds).

    Parameters
    ----------
    xyz : (n, 3) float array
        Points (metres); all of them are neighbours and possible members.
    rgb : (n, 3) array of non-negative numbers, optional
        Colours for the colour-variance factor of eq 4-3 (normalised here).
    params : SupervoxelParams, optional
    eligible : (n,) bool array, optional
        Points that may seed a super-voxel and that must all end up covered
        (default: all). A tiled job passes its core points, so halo points are
        members but never seeds.
    rng : numpy.random.Generator or int, optional
        Source of the random seed order; the same seed gives the same result.

    Returns
    -------
    Supervoxels
        Every eligible point is in at least one super-voxel.
    """
    prm = _params(params)
    p, nrgb, el = _check_inputs(xyz, rgb, eligible)
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    n = p.shape[0]
    if n == 0 or not el.any():
        z = np.zeros(0, dtype=np.int64)
        return Supervoxels(z, np.zeros(0), z, np.zeros(1, dtype=np.int64), z, np.full(n, -1))
    tree = cKDTree(p)
    cols = _columns(p, nrgb, prm)
    primary = _Primary(n)
    n_sv = 0
    covered = np.zeros(n, dtype=bool)
    seeds_l: list[np.ndarray] = []
    radius_l: list[np.ndarray] = []
    iters_l: list[np.ndarray] = []
    csr_l: list[tuple[np.ndarray, np.ndarray]] = []
    cell = float(prm.cell)
    if cell <= 0:  # first guess from the median k0-NN distance of a sample
        smp = gen.choice(np.flatnonzero(el), size=min(int(el.sum()), 512), replace=False)
        kk = min(int(prm.k0), n - 1)
        if kk >= 1:
            dd, _ = tree.query(p[smp], k=kk + 1)
            cell = _CELL_FACTOR * float(np.median(np.asarray(dd).reshape(smp.size, -1)[:, -1]))
    lo = p.min(axis=0)
    visit = gen.permutation(np.flatnonzero(el))  # the random visiting order
    # the last few scattered gaps close in one round instead of several
    tail = _TAIL_POINTS
    while True:
        unc = visit[~covered[visit]]  # uncovered eligible points, in visiting order
        if unc.size == 0:
            break
        visit = unc
        if unc.size <= tail:  # the last gaps: every uncovered point is a candidate
            cand = unc
        elif cell > 0 and np.isfinite(cell):
            cand = _cell_candidates(p, unc, cell, lo)
        else:  # all points at one spot: one seed covers them
            cand = unc[:1]
        cpri = np.arange(cand.size)  # candidates are in visiting order
        r, it, later, mem = _refine(tree, p, cols, cand, prm, defer=True)
        keep = np.flatnonzero(~later)
        acc = keep[_accept(p, cand[keep], cpri[keep], r[keep], covered)]
        s, rr, ii = cand[acc], r[acc], it[acc]
        ip, mb = _round_members(tree, p, s, rr, acc, mem)
        covered[mb] = True
        covered[s] = True  # a seed is always in its own sphere
        primary.update(p, s, np.arange(n_sv, n_sv + s.size), ip, mb)
        n_sv += s.size
        seeds_l.append(s)
        radius_l.append(rr)
        iters_l.append(ii)
        csr_l.append((ip, mb))
        if prm.cell <= 0 and rr.size:
            med = float(np.median(rr))
            if med > 0:
                cell = _CELL_FACTOR * med
    indptr, members = _concat_csr(csr_l)
    return Supervoxels(
        seeds=np.concatenate(seeds_l),
        radius=np.concatenate(radius_l),
        iterations=np.concatenate(iters_l),
        indptr=indptr,
        members=members,
        primary=primary.sv,
    )


def supervoxels_sequential(
    xyz: np.ndarray,
    rgb: np.ndarray | None = None,
    *,
    params: SupervoxelParams | None = None,
    eligible: np.ndarray | None = None,
    rng: np.random.Generator | int | None = None,
) -> Supervoxels:
    """Algorithm 4-1 one seed at a time, as the thesis runs it (reference; slow).

    Same parameters and result as :func:`supervoxels`; the seed is a uniformly
    random uncovered eligible point each time.
    """
    prm = _params(params)
    p, nrgb, el = _check_inputs(xyz, rgb, eligible)
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    n = p.shape[0]
    tree = cKDTree(p) if n else None
    cols = _columns(p, nrgb, prm)
    primary = _Primary(n)
    covered = np.zeros(n, dtype=bool)
    seeds: list[int] = []
    radii: list[float] = []
    iters: list[int] = []
    csr: list[tuple[np.ndarray, np.ndarray]] = []
    while n:
        unc = np.flatnonzero(el & ~covered)
        if unc.size == 0:
            break
        s = np.array([unc[gen.integers(unc.size)]])
        assert tree is not None
        r, it, _, _ = _refine(tree, p, cols, s, prm)
        ip, mb = _ball_members(tree, p, s, r)
        covered[mb] = True
        covered[s] = True
        primary.update(p, s, np.array([len(seeds)]), ip, mb)
        seeds.append(int(s[0]))
        radii.append(float(r[0]))
        iters.append(int(it[0]))
        csr.append((ip, mb))
    indptr, members = _concat_csr(csr)
    return Supervoxels(
        seeds=np.asarray(seeds, dtype=np.int64),
        radius=np.asarray(radii, dtype=np.float64),
        iterations=np.asarray(iters, dtype=np.int64),
        indptr=indptr,
        members=members,
        primary=primary.sv,
    )
