"""RANSAC plane patches per division (thesis 5.4, Algorithm 5-1; eqs 5-13 .. 5-15, 6-1).

Every division's planar points are fitted with planes one after another
(fit, remove the inliers, fit again) until a plane is too small. One plane fit is
Algorithm 5-1:

* hypotheses: planes through 3 points (eq 5-14), n = (p2 - p1) x (p3 - p1) / |.|,
  d = -n . p1; the 2nd and 3rd points are drawn near the first with the
  Gaussian kernel of eq 6-1, exp(-|p - p1|^2 / (2 s^2)) (sampling-importance-
  resampling: ``candidates`` uniform draws per point, one kept with the kernel's
  weights), which raises the chance of an all-inlier sample;
* scoring: point-plane distance |n . p + d| (eq 5-15), inliers within
  tau = ``tau_factor`` x sigma (the thesis's 1.5 x the noise sigma); the best
  hypothesis has the most inliers, ties broken by the least mean squared residual;
* iterations: i = log(1 - p) / log(1 - w^3) (eq 5-13, n = 3), with w the
  inlier ratio of the best hypothesis so far, so it adapts as w is learnt;
* the best plane is refitted to its inliers by least squares (the total least
  squares plane: the centroid and the smallest eigenvector), ``refits`` times,
  each refit's inliers feeding the next; the last inliers make the patch.

All divisions are fitted together: each step draws a batch of hypotheses for
every division still searching and scores them against its points in one
vectorised pass (``np.bincount`` over division x hypothesis), so there is no
Python loop over divisions (a 400 x 400 grid has 160,000). A plane is kept when
it has at least ``min_inliers`` points and ``min_fraction`` of the division's
points; a division stops at its first rejected plane or after ``max_planes``.
Divisions of fewer than 3 points, collinear points or no plane give no patch.

The patch outline (:func:`patch_outlines`) is the convex hull of the inliers
projected onto the plane and the minimum-area rectangle around it (rotating
calipers: one rectangle side lies on a hull edge), compiled with numba: a
hull is a sequential scan per patch that numpy cannot vectorise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import numba
import numpy as np

from .divisions import grouped_points
from .errors import ParameterError, ShapeError
from .params import Params, integer, number, param
from .plane_geometry import orient_planes

__all__ = [
    "PatchOutlines",
    "PlanePatches",
    "RansacParams",
    "patch_outlines",
    "plane_basis",
    "plane_outlines",
    "ransac_iterations",
    "ransac_planes",
]


@dataclass(frozen=True)
class RansacParams(Params):
    """Parameters of the per-division RANSAC (Algorithm 5-1).

    Each field's declaration gives its unit, valid values and source.
    """

    SECTION: ClassVar[str] = "ransac"
    sigma: float = param(
        0.0063, number(0, 10, lo_open=True), unit="metres", source="5.4",
        doc="Noise sigma of the points (the super-voxels' calibrated constant by default).",
    )  # fmt: skip
    tau_factor: float = param(
        1.5, number(0, 100, lo_open=True), source="eq 5-15",
        doc="Inlier threshold tau = tau_factor x sigma (thesis: 1.5).",
    )  # fmt: skip
    confidence: float = param(
        0.99, number(0, 1, lo_open=True, hi_open=True), source="eq 5-13",
        doc="p of eq 5-13: the probability that some hypothesis is all inliers.",
    )  # fmt: skip
    batch: int = param(
        16, integer(1, 256), unit="hypotheses", source="beyond the thesis",
        doc="Hypotheses drawn per division per scoring pass.",
    )  # fmt: skip
    max_hypotheses: int = param(
        500, integer("batch", 100_000), unit="hypotheses", source="eq 5-13",
        doc="Cap on the hypotheses per plane (eq 5-13 asks for ever more as w -> 0); "
        "hypotheses come in whole batches, so up to batch - 1 more are drawn.",
    )  # fmt: skip
    min_inliers: int = param(
        10, integer(3, 1_000_000), unit="points", source="5.4", doc="Smallest patch."
    )  # fmt: skip
    min_fraction: float = param(
        0.05, number(0, 1), source="5.4",
        doc="Smallest patch as a share of the division's points.",
    )  # fmt: skip
    max_planes: int = param(
        8, integer(1, 1000), unit="planes", source="5.4", doc="Planes per division at most."
    )  # fmt: skip
    local_scale: float = param(
        0.5, number(0, 1e6), unit="metres", source="eq 6-1",
        doc="s of the kernel of eq 6-1 for the 2nd and 3rd points; 0 = uniform draws.",
    )  # fmt: skip
    candidates: int = param(
        8, integer(1, 64), unit="points", source="eq 6-1",
        doc="Uniform candidates per drawn point that the kernel resamples.",
    )  # fmt: skip
    refits: int = param(
        3, integer(1, 20), source="Algorithm 5-1",
        doc="Least-squares refits of the best plane to its inliers (each one taking the "
        "inliers of the last).",
    )  # fmt: skip

    @property
    def tau(self) -> float:
        return self.tau_factor * self.sigma


@dataclass(frozen=True)
class PlanePatches:
    """Plane patches of a set of divisions.

    Attributes
    ----------
    normal : (P, 3) float64
        Unit normals, n_z >= 0 (then n_y, n_x >= 0 on ties).
    offset : (P,) float64
        d of n . p + d = 0 (metres).
    count : (P,) int64
        Inliers.
    centroid : (P, 3) float64
    rms : (P,) float64
        RMS point-plane distance of the inliers (metres).
    group : (P,) int64
        The division (the ``group`` value) of each patch.
    hypotheses : (P,) int64
        Hypotheses drawn for the plane.
    inlier_ratio : (P,) float64
        w of eq 5-13 at the end of the search: the best hypothesis's inliers
        over the division's remaining points (``hypotheses`` is eq 5-13 at
        this w, rounded up to a whole batch, or ``max_hypotheses``).
    point_patch : (n,) int64
        Patch of each input point, -1 for none.
    """

    normal: np.ndarray
    offset: np.ndarray
    count: np.ndarray
    centroid: np.ndarray
    rms: np.ndarray
    group: np.ndarray
    hypotheses: np.ndarray
    inlier_ratio: np.ndarray
    point_patch: np.ndarray

    @property
    def n_patches(self) -> int:
        return int(self.count.size)

    def ranks(self) -> np.ndarray:
        """(P,) int64: each patch's rank among the patches of its group (0, 1, ...).

        Patches come grouped (all of a group together, in the order found), so
        ``group * stride + rank`` is a patch id that is stable for a group.
        """
        P = self.n_patches
        if P == 0:
            return np.zeros(0, dtype=np.int64)
        first = np.r_[0, np.flatnonzero(np.diff(self.group)) + 1]
        return np.arange(P) - np.repeat(first, np.diff(np.r_[first, P]))

    def first_points(self) -> np.ndarray:
        """(P,) int64: the index of each patch's first inlier point."""
        n = self.point_patch.shape[0]
        first = np.full(self.n_patches, n, dtype=np.int64)
        has = self.point_patch >= 0
        np.minimum.at(first, self.point_patch[has], np.flatnonzero(has))
        return first

    def majority_codes(self, codes: np.ndarray) -> np.ndarray:
        """(P,) uint8: the most frequent of the points' class ``codes`` (0..255) in each
        patch (ties: the lower code)."""
        P = self.n_patches
        if P == 0:
            return np.zeros(0, dtype=np.uint8)
        has = self.point_patch >= 0
        key = self.point_patch[has] * 256 + np.asarray(codes)[has].astype(np.int64)
        votes = np.bincount(key, minlength=P * 256).reshape(P, 256)
        return votes.argmax(axis=1).astype(np.uint8)


def ransac_iterations(w: np.ndarray | float, confidence: float, n: int = 3) -> np.ndarray:
    """Eq 5-13: i = log(1 - p) / log(1 - w^n), hypotheses needed at inlier ratio w.

    Returns float64 (``inf`` where w = 0, 1 where w = 1).
    """
    ww = np.clip(np.asarray(w, dtype=np.float64), 0.0, 1.0)
    q = ww**n
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.where(q >= 1.0, 1.0, np.log1p(-confidence) / np.log1p(-np.minimum(q, 1.0)))
    return np.where(q <= 0.0, np.inf, np.maximum(out, 1.0))


@numba.njit(parallel=True, cache=True, nogil=True)
def _hypotheses_kernel(
    q: np.ndarray,
    start: np.ndarray,
    size: np.ndarray,
    U: np.ndarray,
    scale: float,
    M: int,
    nrm: np.ndarray,
    off: np.ndarray,
    ok: np.ndarray,
) -> None:  # pragma: no cover - compiled; tested through ransac_planes
    """Planes through 3 points (eq 5-14), the 2nd and 3rd drawn near the first
    (eq 6-1) by resampling M uniform candidates with the Gaussian kernel; the
    uniforms ``U`` come from the caller's Generator (same seed, same planes)."""
    S, B, _ = U.shape
    inv2s2 = 1.0 / (2.0 * scale * scale) if scale > 0 else 0.0
    w = np.empty((S, M))
    for s in numba.prange(S):
        a = start[s]
        m = size[s]
        for b in range(B):
            i1 = a + min(int(U[s, b, 0] * m), m - 1)
            x1, y1, z1 = q[i1, 0], q[i1, 1], q[i1, 2]
            pick = np.empty(2, dtype=np.int64)
            for slot in range(2):
                base = 1 + slot * (M + 1)
                if scale <= 0 or M == 1:
                    pick[slot] = a + min(int(U[s, b, base] * m), m - 1)
                    continue
                tot = 0.0
                for k in range(M):
                    c = a + min(int(U[s, b, base + k] * m), m - 1)
                    dx, dy, dz = q[c, 0] - x1, q[c, 1] - y1, q[c, 2] - z1
                    wk = 0.0 if c == i1 else math.exp(-(dx * dx + dy * dy + dz * dz) * inv2s2)
                    w[s, k] = wk
                    tot += wk
                j = a + min(int(U[s, b, base] * m), m - 1)
                if tot > 0.0:
                    u = U[s, b, base + M] * tot
                    acc = 0.0
                    for k in range(M):
                        acc += w[s, k]
                        if acc >= u and w[s, k] > 0.0:
                            j = a + min(int(U[s, b, base + k] * m), m - 1)
                            break
                pick[slot] = j
            ux, uy, uz = q[pick[0], 0] - x1, q[pick[0], 1] - y1, q[pick[0], 2] - z1
            vx, vy, vz = q[pick[1], 0] - x1, q[pick[1], 1] - y1, q[pick[1], 2] - z1
            cx, cy, cz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
            ln = math.sqrt(cx * cx + cy * cy + cz * cz)
            lu = ux * ux + uy * uy + uz * uz
            lv = vx * vx + vy * vy + vz * vz
            if ln > 1e-9 * math.sqrt(lu * lv) and ln > 0.0:  # not collinear
                nrm[s, b, 0], nrm[s, b, 1], nrm[s, b, 2] = cx / ln, cy / ln, cz / ln
                off[s, b] = -(cx * x1 + cy * y1 + cz * z1) / ln
                ok[s, b] = True
            else:
                ok[s, b] = False


def _hypotheses(
    q: np.ndarray,
    start: np.ndarray,
    size: np.ndarray,
    B: int,
    prm: RansacParams,
    gen: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``B`` plane hypotheses (eq 5-14) per segment ``[start, start + size)`` of ``q``:
    unit normals (S, B, 3), offsets (S, B) and a validity mask (S, B); a sample
    of collinear or repeated points is invalid."""
    S = start.size
    M = int(prm.candidates)
    U = gen.random((S, B, 1 + 2 * (M + 1)))
    nv = np.zeros((S, B, 3))
    dv = np.zeros((S, B))
    ok = np.zeros((S, B), dtype=bool)
    if S:
        _hypotheses_kernel(
            np.ascontiguousarray(q), start.astype(np.int64), size.astype(np.int64), U,
            float(prm.local_scale), M, nv, dv, ok,
        )  # fmt: skip
    return nv, dv, ok


@numba.njit(parallel=True, cache=True, nogil=True)
def _score_kernel(
    q: np.ndarray,
    start: np.ndarray,
    size: np.ndarray,
    nrm: np.ndarray,
    off: np.ndarray,
    ok: np.ndarray,
    tau2: np.ndarray,
    cnt: np.ndarray,
    rss: np.ndarray,
) -> None:  # pragma: no cover - compiled; tested through ransac_planes
    """Inliers (within each point's own tau, eq 5-15) and their summed squared
    distances over tau^2 of each hypothesis (s, b) over the points
    ``q[start[s]:start[s] + size[s]]``."""
    S, B = ok.shape
    for s in numba.prange(S):
        a = start[s]
        e = a + size[s]
        for b in range(B):
            if not ok[s, b]:
                continue
            nx, ny, nz, d = nrm[s, b, 0], nrm[s, b, 1], nrm[s, b, 2], off[s, b]
            c = 0
            r = 0.0
            for i in range(a, e):
                t = q[i, 0] * nx + q[i, 1] * ny + q[i, 2] * nz + d
                t *= t
                if t < tau2[i]:
                    c += 1
                    r += t / tau2[i]
            cnt[s, b] = c
            rss[s, b] = r


def _score(
    q: np.ndarray,
    start: np.ndarray,
    size: np.ndarray,
    nrm: np.ndarray,
    off: np.ndarray,
    ok: np.ndarray,
    tau: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Inlier counts and summed squared distances over tau^2 (S, B) of each segment's
    hypotheses (``tau``: each point's threshold).

    A compiled loop: the vectorised form (an (N, B) distance matrix reduced with
    ``np.bincount``) was 20x slower and needs chunks to bound its memory.
    """
    S, B = ok.shape
    cnt = np.zeros((S, B))
    rss = np.zeros((S, B))
    if S:
        _score_kernel(
            np.ascontiguousarray(q), start.astype(np.int64), size.astype(np.int64),
            np.ascontiguousarray(nrm), np.ascontiguousarray(off), ok,
            np.ascontiguousarray(tau * tau), cnt, rss,
        )  # fmt: skip
    return cnt, rss


@numba.njit(parallel=True, cache=True, nogil=True)
def _refit_kernel(
    q: np.ndarray,
    start: np.ndarray,
    size: np.ndarray,
    nrm: np.ndarray,
    off: np.ndarray,
    tau: np.ndarray,
    refits: int,
    inl: np.ndarray,
    n_out: np.ndarray,
    d_out: np.ndarray,
    c_out: np.ndarray,
    cnt_out: np.ndarray,
    rms_out: np.ndarray,
) -> None:  # pragma: no cover - compiled; tested through ransac_planes
    """Per segment: ``refits`` least-squares refits of the plane (n, d) to its
    inliers within their tau, each refit's inliers feeding the next, then the last
    inliers (``inl``), their own least-squares plane, centroid, count and RMS
    distance to it."""
    S = start.shape[0]
    for s in numba.prange(S):
        a = start[s]
        e = a + size[s]
        nx, ny, nz, d = nrm[s, 0], nrm[s, 1], nrm[s, 2], off[s]
        cnt = 0
        for it in range(refits + 1):
            # inliers of the current plane, and their centred sums
            cnt = 0
            sx = sy = sz = 0.0
            for i in range(a, e):
                t = q[i, 0] * nx + q[i, 1] * ny + q[i, 2] * nz + d
                ok = abs(t) < tau[i]
                inl[i] = ok
                if ok:
                    cnt += 1
                    sx += q[i, 0]
                    sy += q[i, 1]
                    sz += q[i, 2]
            if cnt < 3:
                break
            mx, my, mz = sx / cnt, sy / cnt, sz / cnt
            m = np.zeros((3, 3))
            for i in range(a, e):
                if inl[i]:
                    dx, dy, dz = q[i, 0] - mx, q[i, 1] - my, q[i, 2] - mz
                    m[0, 0] += dx * dx
                    m[0, 1] += dx * dy
                    m[0, 2] += dx * dz
                    m[1, 1] += dy * dy
                    m[1, 2] += dy * dz
                    m[2, 2] += dz * dz
            m[1, 0], m[2, 0], m[2, 1] = m[0, 1], m[0, 2], m[1, 2]
            _, vv = np.linalg.eigh(m)
            nx, ny, nz = vv[0, 0], vv[1, 0], vv[2, 0]
            d = -(nx * mx + ny * my + nz * mz)
            c_out[s, 0], c_out[s, 1], c_out[s, 2] = mx, my, mz
            if it == refits:
                break  # the last inliers' own plane: no new inlier set after it
        if cnt < 3:
            for i in range(a, e):
                inl[i] = False
            cnt_out[s] = 0
            continue
        r2 = 0.0
        for i in range(a, e):
            if inl[i]:
                t = q[i, 0] * nx + q[i, 1] * ny + q[i, 2] * nz + d
                r2 += t * t
        n_out[s, 0], n_out[s, 1], n_out[s, 2], d_out[s] = nx, ny, nz, d
        cnt_out[s] = cnt
        rms_out[s] = math.sqrt(r2 / cnt)


def ransac_planes(
    xyz: np.ndarray,
    group: np.ndarray,
    params: RansacParams | None = None,
    *,
    rng: np.random.Generator | int | None = None,
    tau: np.ndarray | None = None,
) -> PlanePatches:
    """Plane patches of every group (division) of points by sequential RANSAC.

    Parameters
    ----------
    xyz : (n, 3) float array, metres
    group : (n,) int array
        Division (or support, :mod:`workers.patch_support`) of each point;
        points with a negative group take no part (e.g. points of non-planar
        classes).
    params : RansacParams, optional
    rng : numpy Generator or int seed
    tau : (n,) float array, metres, optional
        Each point's inlier threshold (eq 5-15), > 0 and finite where the group
        is >= 0 (the support's measured roughness); default ``params.tau`` for
        every point. A hypothesis's score is its inlier count, ties broken by
        the least mean of the inliers' squared distances over their tau^2.

    Returns
    -------
    PlanePatches
        Ordered by group, then by fitting order within the group.
    """
    prm = params or RansacParams()
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    P, g = grouped_points(xyz, group, "ransac_planes", "group")
    if tau is None:
        tq = np.full(P.shape[0], prm.tau)
    else:
        tq = np.asarray(tau, dtype=np.float64)
        if tq.shape != (P.shape[0],):
            raise ShapeError(f"ransac_planes: tau must be a ({P.shape[0]},) array, got {tq.shape}")
        bad = (g >= 0) & ~(np.isfinite(tq) & (tq > 0))
        if bad.any():
            raise ParameterError(
                f"ransac_planes: tau must be finite and > 0 (metres) for every grouped point; "
                f"{int(bad.sum())} are not (first: {tq[np.flatnonzero(bad)[0]]})"
            )
    elig = np.flatnonzero(g >= 0)
    n = P.shape[0]
    point_patch = np.full(n, -1, dtype=np.int64)
    order = elig[np.argsort(g[elig], kind="stable")]
    gid_of, gseg = np.unique(g[order], return_inverse=True)
    gseg = gseg.reshape(-1).astype(np.int64)
    G = gid_of.size
    # coordinates relative to each division's first point (float64 precision at UTM)
    first_pt = np.r_[0, np.flatnonzero(np.diff(gseg)) + 1] if order.size else np.zeros(0, int)
    origin = P[order[first_pt]] if G else np.zeros((0, 3))
    Q = P[order] - origin[gseg]
    TQ = tq[order]
    initial = np.bincount(gseg, minlength=G)
    alive = np.ones(order.size, dtype=bool)
    stopped = np.zeros(G, dtype=bool)
    out_n, out_d, out_c, out_cnt, out_rms, out_g, out_h, out_w, out_pts = ([] for _ in range(9))
    next_id = 0
    need_min = max(prm.min_inliers, 3)
    for _ in range(prm.max_planes):
        rem = np.bincount(gseg[alive], minlength=G)
        act = (~stopped) & (rem >= need_min) & (rem >= prm.min_fraction * initial)
        if not act.any():
            break
        A = np.flatnonzero(act)
        sel = np.flatnonzero(alive & act[gseg])  # remaining points of the active groups
        aseg = np.searchsorted(A, gseg[sel])  # their active-group index
        q = Q[sel]
        tsel = np.ascontiguousarray(TQ[sel])
        size = np.bincount(aseg, minlength=A.size)
        start = np.r_[0, np.cumsum(size)[:-1]]
        best_cnt = np.zeros(A.size)
        best_key = np.full(A.size, -np.inf)
        best_n = np.zeros((A.size, 3))
        best_d = np.zeros(A.size)
        drawn = np.zeros(A.size, dtype=np.int64)
        needed = np.full(A.size, prm.max_hypotheses, dtype=np.int64)
        B = prm.batch
        while True:
            go = np.flatnonzero(drawn < needed)
            if go.size == 0:
                break
            nv, dv, ok = _hypotheses(q, start[go], size[go], B, prm, gen)
            cnt, rss = _score(q, start[go], size[go], nv, dv, ok, tsel)
            key = cnt + 0.5 * (1.0 - rss / np.maximum(cnt, 1.0))
            key = np.where(ok, key, -1.0)
            b = key.argmax(axis=1)
            r = np.arange(go.size)
            better = key[r, b] > best_key[go]
            gb = go[better]
            best_key[gb] = key[r, b][better]
            best_cnt[gb] = cnt[r, b][better]
            best_n[gb] = nv[r, b][better]
            best_d[gb] = dv[r, b][better]
            drawn[go] += B
            w = best_cnt[go] / np.maximum(size[go], 1)
            it = ransac_iterations(w, prm.confidence)
            it = np.ceil(np.nan_to_num(it, posinf=prm.max_hypotheses))
            needed[go] = np.clip(it, B, prm.max_hypotheses).astype(np.int64)
        # refit each best plane to its inliers by least squares and take the refit's
        # inliers, a few times (a hypothesis through 3 noisy points is tilted: its
        # inliers are a tilted slab, and one refit of them keeps part of the tilt)
        inl2 = np.zeros(q.shape[0], dtype=bool)
        nk_all, dk_all = np.zeros((A.size, 3)), np.zeros(A.size)
        ck_all, rms_all = np.zeros((A.size, 3)), np.zeros(A.size)
        cnt2 = np.zeros(A.size, dtype=np.int64)
        found = best_cnt >= 3
        _refit_kernel(
            np.ascontiguousarray(q), start, np.where(found, size, 0), best_n, best_d, tsel,
            int(prm.refits), inl2, nk_all, dk_all, ck_all, cnt2, rms_all,
        )  # fmt: skip
        keep = (cnt2 >= need_min) & (cnt2 >= prm.min_fraction * initial[A])
        stopped[A[~keep]] = True
        if not keep.any():
            continue
        take = inl2 & keep[aseg]
        ids = np.full(A.size, -1, dtype=np.int64)
        ids[keep] = next_id + np.arange(int(keep.sum()))
        next_id += int(keep.sum())
        pts = sel[take]
        point_patch[order[pts]] = ids[aseg[take]]
        alive[pts] = False
        kk = np.flatnonzero(keep)
        nk, dk, ck, cntk = nk_all[kk], dk_all[kk], ck_all[kk], cnt2[kk]
        # back to world coordinates: p = q + origin, so d_world = d - n . origin
        org = origin[A[kk]]
        out_n.append(nk)
        out_d.append(dk - (nk * org).sum(axis=1))
        out_c.append(ck + org)
        out_cnt.append(cntk)
        out_rms.append(rms_all[kk])
        out_g.append(gid_of[A[kk]])
        out_h.append(drawn[kk])
        out_w.append(best_cnt[kk] / np.maximum(size[kk], 1))
        out_pts.append(ids[kk])
    if out_n:
        normal = np.concatenate(out_n)
        offset = np.concatenate(out_d)
        normal, offset = orient_planes(normal, offset)
        ids_all = np.concatenate(out_pts)
        grp = np.concatenate(out_g).astype(np.int64)
        # order by group, then fitting order; renumber the points' patch ids to match
        o = np.lexsort((ids_all, grp))
        remap = np.empty(ids_all.size, dtype=np.int64)
        remap[ids_all[o]] = np.arange(o.size)
        point_patch = np.where(point_patch >= 0, remap[np.maximum(point_patch, 0)], -1)
        return PlanePatches(
            normal[o], offset[o], np.concatenate(out_cnt)[o].astype(np.int64),
            np.concatenate(out_c)[o], np.concatenate(out_rms)[o], grp[o],
            np.concatenate(out_h)[o].astype(np.int64), np.concatenate(out_w)[o], point_patch,
        )  # fmt: skip
    z3 = np.zeros((0, 3))
    zi = np.zeros(0, dtype=np.int64)
    return PlanePatches(
        z3, np.zeros(0), zi, z3.copy(), np.zeros(0), zi, zi.copy(), np.zeros(0), point_patch
    )


# ----------------------------------------------------------------- outlines
def plane_basis(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (u, v) spanning each plane, u horizontal where it can be."""
    nrm = np.asarray(normal, dtype=np.float64).reshape(-1, 3)
    up = np.where(np.abs(nrm[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    u = np.cross(up, nrm)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.cross(nrm, u)
    return u, v


@dataclass(frozen=True)
class PatchOutlines:
    """Outlines of plane patches in 3-D.

    Attributes
    ----------
    rectangle : (P, 4, 3) float64
        Corners of the minimum-area rectangle of the patch's points in its
        plane, in order around it.
    hull_indptr : (P + 1,) int64
    hull : (H, 3) float64
        Convex-hull vertices of patch ``i``, counter-clockwise in the plane's
        (u, v) frame: ``hull[hull_indptr[i]:hull_indptr[i + 1]]``.
    area : (P,) float64
        Area of the convex hull (m^2).
    """

    rectangle: np.ndarray
    hull_indptr: np.ndarray
    hull: np.ndarray
    area: np.ndarray


@numba.njit(cache=True, nogil=True, inline="always")
def _hull_push(uv: np.ndarray, stack: np.ndarray, k: int, floor: int, i: int) -> int:
    """Monotone chain: pop the stack while its last two points and ``i`` do not
    turn left, then push ``i``; returns the new stack size."""  # pragma: no cover
    while k >= floor:
        o, p = stack[k - 2], stack[k - 1]
        cr = (uv[p, 0] - uv[o, 0]) * (uv[i, 1] - uv[o, 1]) - (uv[p, 1] - uv[o, 1]) * (
            uv[i, 0] - uv[o, 0]
        )
        if cr > 0.0:
            break
        k -= 1
    stack[k] = i
    return k + 1


@numba.njit(cache=True, nogil=True)
def _hull_rect_kernel(
    uv: np.ndarray, indptr: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:  # pragma: no cover - compiled
    """Monotone-chain hull and rotating-calipers rectangle of each CSR segment of
    ``uv`` (points sorted by u then v inside each segment)."""
    P = indptr.shape[0] - 1
    hull_idx = np.empty(uv.shape[0], dtype=np.int64)
    hptr = np.zeros(P + 1, dtype=np.int64)
    rect = np.zeros((P, 4, 2))
    area = np.zeros(P)
    stack = np.empty(2 * uv.shape[0] + 2, dtype=np.int64)
    h_total = 0
    for s in range(P):
        a = indptr[s]
        b = indptr[s + 1]
        m = b - a
        if m == 0:
            hptr[s + 1] = h_total
            continue
        k = 0
        for i in range(a, b):  # lower chain
            k = _hull_push(uv, stack, k, 2, i)
        lower = k + 1
        for i in range(b - 2, a - 1, -1):  # upper chain
            k = _hull_push(uv, stack, k, lower, i)
        h = k - 1 if m > 1 else 1  # the last point repeats the first
        for j in range(h):
            hull_idx[h_total + j] = stack[j]
        # area (shoelace)
        ar = 0.0
        for j in range(h):
            i0 = stack[j]
            i1 = stack[(j + 1) % h]
            ar += uv[i0, 0] * uv[i1, 1] - uv[i1, 0] * uv[i0, 1]
        area[s] = 0.5 * abs(ar)
        # rotating calipers over the hull edges (brute force over edges: hulls are small)
        best = np.inf
        for j in range(h):
            i0 = stack[j]
            i1 = stack[(j + 1) % h]
            ex = uv[i1, 0] - uv[i0, 0]
            ey = uv[i1, 1] - uv[i0, 1]
            ln = math.sqrt(ex * ex + ey * ey)
            if ln <= 0.0:
                if h == 1 or j == h - 1:
                    ex, ey, ln = 1.0, 0.0, 1.0
                else:
                    continue
            ex /= ln
            ey /= ln
            umin = vmin = np.inf
            umax = vmax = -np.inf
            for t in range(h):
                it = stack[t]
                pu = uv[it, 0] * ex + uv[it, 1] * ey
                pv = -uv[it, 0] * ey + uv[it, 1] * ex
                umin = min(umin, pu)
                umax = max(umax, pu)
                vmin = min(vmin, pv)
                vmax = max(vmax, pv)
            ar2 = (umax - umin) * (vmax - vmin)
            if ar2 < best:
                best = ar2
                corners = ((umin, vmin), (umax, vmin), (umax, vmax), (umin, vmax))
                for c in range(4):
                    cu, cv = corners[c]
                    rect[s, c, 0] = cu * ex - cv * ey
                    rect[s, c, 1] = cu * ey + cv * ex
        h_total += h
        hptr[s + 1] = h_total
    return hull_idx[:h_total], hptr, rect, area


def plane_outlines(
    xyz: np.ndarray, group: np.ndarray, normal: np.ndarray, centre: np.ndarray
) -> PatchOutlines:
    """Convex hull and minimum-area rectangle of each group of points in its plane.

    Parameters
    ----------
    xyz : (n, 3) float
    group : (n,) int
        The group of each point, 0..P-1 (-1: none).
    normal, centre : (P, 3) float
        Each group's plane: the points are projected onto it.
    """
    P = int(normal.shape[0])
    g = np.asarray(group, dtype=np.int64)
    pts = np.flatnonzero(g >= 0)
    pid = g[pts]
    u, v = plane_basis(normal) if P else (np.zeros((0, 3)), np.zeros((0, 3)))
    rel = np.asarray(xyz, dtype=np.float64)[pts] - centre[pid]
    uv = np.c_[(rel * u[pid]).sum(axis=1), (rel * v[pid]).sum(axis=1)]
    o = np.lexsort((uv[:, 1], uv[:, 0], pid))
    uv = np.ascontiguousarray(uv[o])
    indptr = np.r_[0, np.cumsum(np.bincount(pid, minlength=P))].astype(np.int64)
    hidx, hptr, rect, area = _hull_rect_kernel(uv, indptr)
    owner = np.repeat(np.arange(P), np.diff(hptr))
    c = centre
    hull = c[owner] + uv[hidx, :1] * u[owner] + uv[hidx, 1:] * v[owner]
    r3 = c[:, None, :] + rect[:, :, :1] * u[:, None, :] + rect[:, :, 1:] * v[:, None, :]
    return PatchOutlines(r3, hptr, hull, area)


def patch_outlines(xyz: np.ndarray, patches: PlanePatches) -> PatchOutlines:
    """Convex hull and minimum-area rectangle of every patch's points, in its plane.

    ``xyz`` are the points given to :func:`ransac_planes` (``patches.point_patch``
    says which belong to which patch); they are projected onto the patch's plane.
    """
    return plane_outlines(xyz, patches.point_patch, patches.normal, patches.centroid)
