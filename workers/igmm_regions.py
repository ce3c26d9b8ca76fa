"""The modified IGMM over a city's patches in regions (thesis 6.3, Algorithm 6-1, eqs 6-13 .. 6-16).

Beyond the thesis (issue 22): :func:`workers.igmm.igmm` samples every patch of
a job in one process, and one sweep costs O(N K) (N patches, K planes), which
does not fit one task for a city. Here the patches are cut into regions that
are clustered in parallel, and a global pass joins the regions' planes:

1. **regions** (:func:`split_regions`): recursive median bisection of the
   patch centres in x-y, the longer side of a box first, until every region
   holds at most ``patches`` patches (balanced tasks; axis-aligned boxes);
2. **one sampler per region** (:func:`cluster_region`, a task each): the
   modified IGMM with the job's parameters on the region's patches, its seed
   derived from the job's seed and the region's id (:func:`region_seed`), the
   split of locally delimited planes left to step 3e. It returns the labels and
   its components' *sufficient statistics*: the additive moments of
   :func:`workers.plane_geometry.plane_moments` (the members' count, sum w,
   sum w x, sum w (x x^T + S): the plane of eq 6-15; sum om tau, sum om tau x,
   sum om tau x x^T: the residuals of eq 6-16 and the precision of eq 10-8),
   about one origin for all regions, and the MAP sweep's beta, w (eq 10-9),
   alpha and Student-t weights tau;
3. **the global pass** (:func:`merge_regions`), on the statistics:

   a. merge candidates: pairs of components of two different regions with
      members within ``reach`` (at least ``split_gap``) of each other, found on
      the members near a region's border thinned to one per cube of side
      reach / 4 (so to within 0.43 reach): a plane cut by a border has a piece on
      each side;
   b. greedy merges (:func:`workers.igmm_moves.union_gain`, the single-task
      sampler's merge score: the collapsed posterior with the precisions
      integrated out, eq 10-7 and the Chinese restaurant prior of eq 10-14) of
      co-planar candidates (normals within ``grow_angle``, each centre within
      2 ``grow_offset`` of the other's plane), the best disjoint pairs first,
      until no pair gains; under the regions' pooled beta and w (medians
      weighted by patches) and the mode of alpha | K, N (Rasmussen's eq 15 with
      1/alpha ~ G(1, 1)). The union's plane is the fit of the summed moments;
   c. the join: neighbouring components (a patch of one among the ``neighbours``
      nearest of a patch of the other, any regions) whose planes coincide to
      within ``join`` metres are joined (:func:`join_coincident`). The
      single-task sampler starts from co-planar neighbours within
      ``grow_offset`` and keeps such sheets (the demo's ground patches near a
      scanner, 1.2 cm off its plane) in its plane; a region's smaller sampler
      splits them off now and then, and the merge score (b) then refuses them;
   d. ``reassign`` reassignment sweeps: each patch to the component, among its
      own and those of its ``neighbours`` nearest patches, of the largest weight
      N_{-n,j} p(x_n | theta_j) of eq 6-14 (the maximum instead of a draw; a
      singleton's own choice weighs alpha / D as a new component does), with
      the planes fixed through a sweep and each precision the mean of eq 10-8's
      conditional (truncated at 1 / max_rms^2) given the members. A sweep is
      vectorised and independent of the order of the patches;
   e. the split of locally delimited planes at ``split_gap``
      (:func:`workers.igmm_moves.split_components`) and the relabelling by
      weight, as the single-task sampler does after its MAP sample.

Two parts of a plane in two regions are one plane when the global merge joins
them (a 200 m facade over four regions comes back whole); coplanar parts farther
apart than ``reach`` are not joined, which the split at ``split_gap`` <= reach
would cut apart anyway. Every step is deterministic given the seed: the same
seed gives the same labels whatever the order the region tasks finish in.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any, ClassVar

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree
from scipy.special import gammaln

from .errors import ParameterError, ShapeError
from .igmm import IgmmParams, IgmmResult, check_igmm_inputs, finish_result, igmm
from .igmm_moves import greedy_pairs, log_marginal, split_components, sum_moments, union_gain
from .igmm_sampling import log_residual_density
from .params import Params, integer, number, param
from .plane_geometry import coplanar, moment_planes, plane_moments

__all__ = [
    "Mapper",
    "RegionParams",
    "RegionResult",
    "RegionsRun",
    "alpha_mode",
    "cluster_region",
    "cross_pairs",
    "igmm_regions",
    "join_coincident",
    "merge_components",
    "merge_regions",
    "reassign_sweep",
    "region_seed",
    "split_regions",
]

Mapper = Callable[[Callable[..., Any], list[tuple[Any, ...]]], list[Any]]


@dataclass(frozen=True)
class RegionParams(Params):
    """Parameters of the IGMM in regions (beyond the thesis, issue 22).

    Each field's declaration gives its unit, valid values and source.
    """

    SECTION: ClassVar[str] = "planes"
    patches: int = param(
        20_000, integer(100, 10**9), unit="patches", source="beyond the thesis (issue 22)",
        doc="Most patches per region: the patches are cut by median bisection in x-y "
        "until every region holds at most this many; one sampler task per region.",
    )  # fmt: skip
    reach: float = param(
        12.0, number(0, 1e6, lo_open=True), unit="metres",
        source="beyond the thesis (issue 22)",
        doc="Components of two regions are merge candidates when members of both lie "
        "within this distance (taken at least split_gap: parts of a plane closer than "
        "split_gap are one plane for the single-task sampler).",
    )  # fmt: skip
    join: float = param(
        0.02, number(0, 1e6), unit="metres", source="beyond the thesis (issue 22)",
        doc="After the merges, neighbouring components (of any regions) whose planes "
        "coincide, normals within grow_angle and each centre within this distance of the "
        "other's plane, are joined: the single-task sampler starts from the co-planar "
        "neighbours within grow_offset and keeps such sheets (a ground's patches near a "
        "scanner, 1 cm off its plane) in one plane, a region's smaller sampler may split "
        "them off; 0 = off.",
    )  # fmt: skip
    neighbours: int = param(
        16, integer(1, 256), unit="patches", source="beyond the thesis (issue 22)",
        doc="The reassignment sweep weighs, for each patch, its own component and those "
        "of this many nearest patches.",
    )  # fmt: skip
    reassign: int = param(
        1, integer(0, 20), unit="sweeps", source="eq 6-14 (the maximum, not a draw)",
        doc="Reassignment sweeps after the global merges: each patch to the component of "
        "the largest weight N_-n,j p(x_n | theta_j) among its candidates; 0 = none.",
    )  # fmt: skip


@dataclass(frozen=True)
class RegionResult:
    """One region's sampler, as its task returns it.

    Attributes
    ----------
    region : int
    labels : (n,) int64
        Component of each of the region's patches, 0..k-1.
    moments : tuple of 7 arrays, k rows
        :func:`workers.plane_geometry.plane_moments` of the components about the
        common origin, the residual moments weighted by om tau.
    tau : (n,) float64
        The MAP sweep's Student-t weights (ones for the Gaussian).
    beta, w, alpha : float
        The MAP sweep's precision prior G(beta, 1/w) and the last concentration.
    loglik, n_clusters, alpha_trace : (S,) arrays
        The sampler's trace.
    map_sweep : int
    seconds : float
        Wall time of the sampler.
    """

    region: int
    labels: np.ndarray
    moments: tuple[np.ndarray, ...]
    tau: np.ndarray
    beta: float
    w: float
    alpha: float
    loglik: np.ndarray
    n_clusters: np.ndarray
    alpha_trace: np.ndarray
    map_sweep: int
    seconds: float


@dataclass(frozen=True)
class RegionsRun:
    """The clustering in regions and how it went.

    Attributes
    ----------
    result : IgmmResult
        The planes (labels by weight, as :func:`workers.igmm.igmm` gives them);
        ``map_sweep`` is the median of the regions' MAP sweeps.
    region : (N,) int64
        Region of each patch.
    region_sizes : (R,) int64
    region_seconds : (R,) float64
        Each region's sampler.
    region_components : int
        Components of all regions before the global pass.
    merged_components : int
        After the global merges.
    joined_components : int
        After the join of coincident planes (before the reassignment and the split).
    moved : int
        Patches the reassignment sweeps moved.
    global_seconds : float
        The global pass.
    """

    result: IgmmResult
    region: np.ndarray
    region_sizes: np.ndarray
    region_seconds: np.ndarray
    region_components: int
    merged_components: int
    joined_components: int
    moved: int
    global_seconds: float


# ------------------------------------------------------------------ regions
def split_regions(xy: np.ndarray, max_patches: int) -> tuple[np.ndarray, np.ndarray]:
    """Regions by recursive median bisection of x-y until each holds <= ``max_patches``.

    A box is cut across its longer side at the median of its patches (ties by
    index, so equal coordinates still split), into halves of n // 2 and
    n - n // 2 patches; the regions are numbered in depth-first order.

    Parameters
    ----------
    xy : (N, 2) float, metres
        Patch centres (x, y).
    max_patches : int, >= 1

    Returns
    -------
    region : (N,) int64
        Region of each patch, 0..R-1.
    boxes : (R, 4) float64
        (x0, x1, y0, y1) of each region: the cut coordinates, -inf / inf on the
        sides that are no border.
    """
    xy = np.asarray(xy, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise ShapeError(f"split_regions: xy has shape {xy.shape}; it must be (N, 2)")
    if max_patches < 1:
        raise ParameterError(f"split_regions: max_patches = {max_patches}; it must be >= 1")
    N = xy.shape[0]
    region = np.zeros(N, np.int64)
    boxes: list[tuple[float, float, float, float]] = []
    stack: list[tuple[np.ndarray, tuple[float, float, float, float]]] = [
        (np.arange(N), (-math.inf, math.inf, -math.inf, math.inf))
    ]
    while stack:
        idx, box = stack.pop()
        if idx.size <= max_patches:
            region[idx] = len(boxes)
            boxes.append(box)
            continue
        p = xy[idx]
        ext = p.max(axis=0) - p.min(axis=0)
        ax = 0 if ext[0] >= ext[1] else 1
        order = np.lexsort((idx, p[:, ax]))
        half = idx.size // 2
        lo, hi = idx[order[:half]], idx[order[half:]]
        cut = 0.5 * (float(p[order[half - 1], ax]) + float(p[order[half], ax]))
        if ax == 0:
            b_lo, b_hi = (box[0], cut, box[2], box[3]), (cut, box[1], box[2], box[3])
        else:
            b_lo, b_hi = (box[0], box[1], box[2], cut), (box[0], box[1], cut, box[3])
        stack.append((hi, b_hi))  # popped second: the low half is numbered first
        stack.append((lo, b_lo))
    return region, np.array(boxes, dtype=np.float64).reshape(-1, 4)


def region_seed(seed: int, region: int) -> int:
    """The sampler seed of a region: 63 bits from numpy's SeedSequence([seed, region])."""
    if seed < 0 or region < 0:
        raise ParameterError(f"region_seed: seed {seed} and region {region} must be >= 0")
    state = np.random.SeedSequence([int(seed), int(region)]).generate_state(1, np.uint64)[0]
    return int(state >> np.uint64(1))


def cluster_region(
    x: np.ndarray,
    params: IgmmParams,
    weights: np.ndarray,
    scatter: np.ndarray | None,
    precision: np.ndarray,
    origin: np.ndarray,
    seed: int,
    region: int,
) -> RegionResult:
    """The modified IGMM on one region's patches, with its sufficient statistics.

    Parameters
    ----------
    x : (n, 3) float, metres
        The region's patch centres (finite).
    params : IgmmParams
        The job's sampler parameters (``model`` must be "modified"); the split
        (``split_gap``) is left to the global pass.
    weights : (n,) float > 0
    scatter : (n, 3, 3) float or None
    precision : (n,) float > 0
        Relative precisions, scaled over the whole job (not the region).
    origin : (3,) float, metres
        The common origin of every region's moments.
    seed : int, >= 0
        The region's seed (:func:`region_seed`).
    region : int

    Returns
    -------
    RegionResult
    """
    if params.model != "modified":
        raise ParameterError(
            f'[planes] model = {params.model!r}: the regions need the modified model ("modified")'
        )
    t0 = time.perf_counter()
    res = igmm(
        x, replace(params, split_gap=0.0), weights=weights, scatter=scatter,
        precision=precision, rng=seed,
    )  # fmt: skip
    tau = res.tau if res.tau is not None else np.ones(x.shape[0])
    om = np.asarray(precision, dtype=np.float64) * tau
    xc = np.asarray(x, dtype=np.float64) - np.asarray(origin, dtype=np.float64)
    mom = plane_moments(xc, res.labels, res.k, np.asarray(weights, np.float64), scatter, om)
    return RegionResult(
        region=int(region),
        labels=res.labels,
        moments=tuple(mom),
        tau=tau,
        beta=float(res.beta),
        w=float(res.w),
        alpha=float(res.alpha[-1]),
        loglik=res.loglik,
        n_clusters=res.n_clusters,
        alpha_trace=res.alpha,
        map_sweep=res.map_sweep,
        seconds=time.perf_counter() - t0,
    )


# -------------------------------------------------------------- global pass
def alpha_mode(k: int, n: int) -> float:
    """The mode of alpha | k components, n observations (Rasmussen's eq 15 with
    1/alpha ~ G(1, 1), the density :func:`workers.igmm_sampling.sample_alpha`
    samples), on a grid of log alpha in [-10, 20] refined twice."""
    if k < 1 or n < 1:
        raise ParameterError(f"alpha_mode: k = {k} and n = {n} must be >= 1")
    lo, hi = -10.0, 20.0
    for _ in range(3):
        u = np.linspace(lo, hi, 2001)
        a = np.exp(u)
        f = (k - 1.5) * u - 1 / (2 * a) + gammaln(a) - gammaln(n + a) + u
        i = int(np.argmax(f))
        step = (hi - lo) / 2000
        lo, hi = u[max(i - 1, 0)] - step, u[min(i + 1, 2000)] + step
    return float(np.exp(u[i]))


def _weighted_median(v: np.ndarray, w: np.ndarray) -> float:
    ok = np.isfinite(v)
    v, w = v[ok], w[ok]
    if v.size == 0:
        raise ShapeError("igmm_regions: no region has a finite precision prior")
    o = np.argsort(v, kind="stable")
    c = np.cumsum(w[o])
    return float(v[o][np.searchsorted(c, 0.5 * c[-1])])


def cross_pairs(
    x: np.ndarray,
    labels: np.ndarray,
    region: np.ndarray,
    boxes: np.ndarray,
    comp_region: np.ndarray,
    reach: float,
) -> np.ndarray:
    """Pairs of components of different regions with members within ``reach``.

    Only the members within ``reach`` of their region's border count, thinned to
    one per (component, cube of side reach / 4): the pairs are exact to within
    0.43 reach.

    Parameters
    ----------
    x : (N, 3) float, metres
    labels : (N,) int, 0..K-1
        Component of each patch.
    region : (N,) int
        Region of each patch; ``boxes[region]`` its box (x0, x1, y0, y1).
    boxes : (R, 4) float
    comp_region : (K,) int
        The region of each component.
    reach : float, metres, > 0

    Returns
    -------
    (P, 2) int64
        Unique pairs (a, b), a < b.
    """
    b = boxes[region]
    dist = np.minimum.reduce(
        [x[:, 0] - b[:, 0], b[:, 1] - x[:, 0], x[:, 1] - b[:, 2], b[:, 3] - x[:, 1]]
    )
    strip = np.flatnonzero(dist <= reach)
    if strip.size < 2:
        return np.zeros((0, 2), np.int64)
    xs = x[strip]
    ls = np.asarray(labels, np.int64)[strip]
    ijk = np.floor((xs - xs.min(axis=0)) / (reach / 4.0)).astype(np.int64)
    _, first = np.unique(np.c_[ls, ijk], axis=0, return_index=True)
    tree = cKDTree(xs[first])
    pr = tree.query_pairs(reach, output_type="ndarray")
    if pr.size == 0:
        return np.zeros((0, 2), np.int64)
    la, lb = ls[first][pr[:, 0]], ls[first][pr[:, 1]]
    keep = comp_region[la] != comp_region[lb]
    p = np.sort(np.c_[la[keep], lb[keep]], axis=1)
    return np.unique(p, axis=0).astype(np.int64).reshape(-1, 2)


def _centres(mom: Sequence[np.ndarray], nrm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    c = mom[5] / np.maximum(mom[4], 1e-300)[:, None]
    return c, -(nrm * c).sum(axis=1)


def merge_components(
    mom: list[np.ndarray],
    pairs: np.ndarray,
    beta: float,
    wv: float,
    alpha: float,
    angle: float,
    offset: float,
    max_rounds: int = 1000,
) -> tuple[np.ndarray, list[np.ndarray]]:
    """Greedy merges of co-planar candidate pairs by their moments (step 3b).

    Parameters
    ----------
    mom : the 7 moment arrays of K components
    pairs : (P, 2) int, 0..K-1
        Candidate pairs; a merged pair's candidates carry over to the union.
    beta, wv : float
        The precision prior G(beta, 1/w) (eq 10-9).
    alpha : float
        Concentration.
    angle : float, degrees
        Largest angle between the planes' normals.
    offset : float, metres
        Each centre within 2 offset of the other's plane.
    max_rounds : int
        Rounds of disjoint merges at most.

    Returns
    -------
    comp : (K,) int64
        The merged component of each input component, 0..K'-1.
    mom : list of the 7 moment arrays of the K' merged components
    """
    K = int(mom[0].size)
    comp_map = np.arange(K, dtype=np.int64)
    cos_max = math.cos(math.radians(angle))
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    for _ in range(max_rounds):
        if pairs.shape[0] == 0:
            break
        k = int(mom[0].size)
        nrm, st2, planar = moment_planes(*mom)
        c, d = _centres(mom, nrm)
        ia, ib = pairs[:, 0], pairs[:, 1]
        ok = planar[ia] & planar[ib]
        ok &= coplanar(nrm[ia], d[ia], c[ia], nrm[ib], d[ib], c[ib], cos_max, 2 * offset)
        if not ok.any():
            break
        base = log_marginal(mom[0], st2, beta, wv)
        score = union_gain(mom, base, ia[ok], ib[ok], beta, wv, alpha)
        comp = greedy_pairs(k, ia[ok], ib[ok], score)
        if comp is None:
            break
        comp_map = comp[comp_map]
        mom = sum_moments(mom, comp)
        p = np.sort(comp[pairs], axis=1)
        p = p[p[:, 0] != p[:, 1]]
        pairs = np.unique(p, axis=0).reshape(-1, 2) if p.size else np.zeros((0, 2), np.int64)
    return comp_map, mom


def join_coincident(
    mom: Sequence[np.ndarray],
    pairs: np.ndarray,
    angle: float,
    offset: float,
) -> np.ndarray:
    """Connected components of neighbouring components whose planes coincide.

    Parameters
    ----------
    mom : the 7 moment arrays of K components
    pairs : (P, 2) int, 0..K-1
        Neighbouring components.
    angle : float, degrees
        Largest angle between the normals.
    offset : float, metres
        Largest distance of each centre to the other's plane.

    Returns
    -------
    (K,) int64
        The joined component of each component, 0..K'-1, numbered in the order of
        their first component.
    """
    K = int(mom[0].size)
    nrm, _, planar = moment_planes(*mom)
    c, d = _centres(mom, nrm)
    ia, ib = pairs[:, 0], pairs[:, 1]
    ok = planar[ia] & planar[ib]
    ok &= coplanar(
        nrm[ia], d[ia], c[ia], nrm[ib], d[ib], c[ib], math.cos(math.radians(angle)), offset
    )
    g = coo_matrix((np.ones(int(ok.sum())), (ia[ok], ib[ok])), shape=(K, K))
    _, comp = connected_components(g, directed=False)
    _, first, inv = np.unique(comp, return_index=True, return_inverse=True)
    order = np.argsort(np.argsort(first, kind="stable"), kind="stable")
    return order[inv.reshape(-1)].astype(np.int64)


def reassign_sweep(
    x: np.ndarray,
    labels: np.ndarray,
    mom: Sequence[np.ndarray],
    om: np.ndarray,
    neighbours: np.ndarray,
    beta: float,
    wv: float,
    alpha: float,
    nu: float,
    s_min: float,
    extent: float,
    chunk: int = 131_072,
) -> np.ndarray:
    """One reassignment sweep (step 3d): each patch to its candidate of the largest
    weight of eq 6-14, the components fixed.

    The weight of component j for patch n is log N_{-n,j} + log p(t | s_j om_n)
    without its constant (Student-t with ``nu`` degrees of freedom, Gaussian for
    0; t the distance to j's plane, or to its centroid when j has none), with
    s_j = max((beta + n_j) / (beta w + sum om tau t^2), s_min), the mean of eq
    10-8's conditional; a singleton's own choice weighs log(alpha / D) less the
    constant, as a new component in the sweep.

    Parameters
    ----------
    x : (N, 3) float, metres (about the moments' origin)
    labels : (N,) int, 0..K-1
    mom : the 7 moment arrays of the K components (of ``labels``)
    om : (N,) float
        Relative precisions of the residuals (without tau: the Student-t
        integrates it out).
    neighbours : (N, m) int
        Each patch's nearest patches; their components are its candidates.
    beta, wv, alpha, nu, s_min : float
    extent : float, metres
        D, the diagonal of the data's box (at least 1).
    chunk : int
        Patches per vectorised block.

    Returns
    -------
    (N,) int64
        The new component of each patch (ids of ``labels``).
    """
    lab = np.asarray(labels, np.int64)
    nrm, st2, planar = moment_planes(*mom)
    c, d = _centres(mom, nrm)
    nrm = np.where(planar[:, None], nrm, 0.0)
    d = np.where(planar, d, 0.0)
    cnt = mom[0]
    s = np.maximum((beta + cnt) / np.maximum(beta * wv + st2, 1e-300), max(s_min, 1e-300))
    const = float(log_residual_density(np.zeros(1), np.ones(1), np.ones(1), nu)[0])
    log_new = math.log(alpha) - math.log(max(extent, 1.0)) - const
    out = lab.copy()
    N = lab.size
    for lo in range(0, N, chunk):
        hi = min(lo + chunk, N)
        own = lab[lo:hi]
        cand = np.c_[own, lab[neighbours[lo:hi]]]  # own first: it wins ties
        xi = x[lo:hi, None, :]
        t = (xi * nrm[cand]).sum(axis=2) + d[cand]
        e2 = ((xi - c[cand]) ** 2).sum(axis=2)
        t2 = np.where(planar[cand], t * t, e2)
        n_minus = cnt[cand] - (cand == own[:, None])
        sp = s[cand] * om[lo:hi, None]
        if nu > 0:
            dens = 0.5 * np.log(sp) - 0.5 * (nu + 1) * np.log1p(sp * t2 / nu)
        else:
            dens = 0.5 * np.log(sp) - 0.5 * sp * t2
        with np.errstate(divide="ignore"):
            lp = np.log(n_minus) + dens
        lp[:, 0] = np.where(n_minus[:, 0] > 0, lp[:, 0], log_new)  # a singleton: new
        lp[:, 1:] = np.where(cand[:, 1:] == own[:, None], -np.inf, lp[:, 1:])
        out[lo:hi] = cand[np.arange(hi - lo), np.argmax(lp, axis=1)]
    return out


def merge_regions(
    x: np.ndarray,
    region: np.ndarray,
    boxes: np.ndarray,
    results: Sequence[RegionResult],
    params: IgmmParams,
    rparams: RegionParams,
    *,
    weights: np.ndarray,
    scatter: np.ndarray | None,
    precision: np.ndarray,
    origin: np.ndarray,
) -> tuple[IgmmResult, dict[str, int]]:
    """The global pass (steps 3a-3e) over the regions' results.

    Parameters
    ----------
    x : (N, 3) float, metres
        Every patch centre (the input frame).
    region : (N,) int, boxes : (R, 4) float
        As :func:`split_regions` gives them.
    results : R RegionResult, in region order
    params : IgmmParams
    rparams : RegionParams
    weights : (N,) float, scatter : (N, 3, 3) float or None, precision : (N,) float
    origin : (3,) float
        The origin of the regions' moments.

    Returns
    -------
    IgmmResult, and counts: ``region_components``, ``merged_components``,
    ``joined_components``, ``moved``.
    """
    R = boxes.shape[0]
    if len(results) != R or any(r.region != i for i, r in enumerate(results)):
        raise ShapeError(f"merge_regions: {len(results)} results for {R} regions, in order")
    xc = np.asarray(x, np.float64) - origin
    N = xc.shape[0]
    ks = np.array([r.moments[0].size for r in results], np.int64)
    start = np.r_[0, np.cumsum(ks)]
    K = int(start[-1])
    lab = np.empty(N, np.int64)
    tau = np.empty(N)
    for r in results:
        idx = np.flatnonzero(region == r.region)
        lab[idx] = start[r.region] + r.labels
        tau[idx] = r.tau
    mom = [np.concatenate([r.moments[q] for r in results]) for q in range(7)]
    comp_region = np.repeat(np.arange(R), ks)
    size = np.bincount(region, minlength=R).astype(np.float64)
    beta = _weighted_median(np.array([r.beta for r in results]), size)
    wv = _weighted_median(np.array([r.w for r in results]), size)
    alpha = alpha_mode(K, N)
    # a, b: candidates across the borders, merged by their moments
    reach = max(rparams.reach, params.split_gap)
    boxes_c = boxes - origin[[0, 0, 1, 1]]  # the moments' frame
    pairs = cross_pairs(xc, lab, region, boxes_c, comp_region, reach) if R > 1 else None
    if pairs is not None and pairs.shape[0]:
        comp, mom = merge_components(
            mom, pairs, beta, wv, alpha, params.grow_angle, params.grow_offset
        )
        lab = comp[lab]
    merged = int(mom[0].size)
    # c, d: the join of coincident neighbours, reassignment sweeps against the planes
    w = np.asarray(weights, np.float64)
    om = np.asarray(precision, np.float64)
    moved = 0
    nb = np.zeros((N, 0), np.int64)
    if (rparams.reassign > 0 or rparams.join > 0) and N > 1:
        m = min(rparams.neighbours + 1, N)
        _, nb = cKDTree(xc).query(xc, k=m)
        nb = np.asarray(nb, np.int64).reshape(N, m)
    if rparams.join > 0 and nb.shape[1] > 1:  # neighbouring coincident planes joined
        kk = int(mom[0].size)
        a = np.repeat(lab, nb.shape[1])
        b = lab[nb].reshape(-1)
        key = np.unique(np.minimum(a, b) * kk + np.maximum(a, b))
        pr = np.c_[key // kk, key % kk]
        pr = pr[pr[:, 0] != pr[:, 1]]
        comp = join_coincident(mom, pr, params.grow_angle, rparams.join)
        if comp.max() + 1 < kk:
            lab = comp[lab]
            mom = sum_moments(list(mom), comp)
    joined = int(mom[0].size)
    if rparams.reassign > 0 and N > 1:
        extent = float(np.linalg.norm(xc.max(axis=0) - xc.min(axis=0)))
        s_min = 1.0 / params.max_rms**2 if params.max_rms > 0 else 0.0
        for _ in range(rparams.reassign):
            new = reassign_sweep(xc, lab, mom, om, nb, beta, wv, alpha, params.nu, s_min, extent)
            n_moved = int(np.count_nonzero(new != lab))
            moved += n_moved
            if n_moved == 0:
                break
            _, lab = np.unique(new, return_inverse=True)
            lab = lab.astype(np.int64).reshape(-1)
            mom = list(plane_moments(xc, lab, int(lab.max()) + 1, w, scatter, om * tau))
    _, lab = np.unique(lab, return_inverse=True)
    lab = lab.astype(np.int64).reshape(-1)
    # e: the split of locally delimited planes, the final planes
    if params.split_gap > 0:
        lab = split_components(xc, lab, float(params.split_gap))
    loglik = np.sum([r.loglik for r in results], axis=0)
    ktrace = np.sum([r.n_clusters for r in results], axis=0).astype(np.int64)
    atrace = np.mean([r.alpha_trace for r in results], axis=0)
    map_sweep = int(np.median([r.map_sweep for r in results]))
    res = finish_result(
        xc, lab, w, scatter, params, loglik, ktrace, atrace, map_sweep, origin,
        state=(beta, wv, tau),
    )  # fmt: skip
    counts = {"region_components": K, "merged_components": merged, "joined_components": joined}
    return res, {**counts, "moved": moved}


def _serial_map(fn: Callable[..., Any], items: list[tuple[Any, ...]]) -> list[Any]:
    return [fn(*a) for a in items]


def igmm_regions(
    x: np.ndarray,
    params: IgmmParams,
    rparams: RegionParams,
    *,
    weights: np.ndarray | None = None,
    scatter: np.ndarray | None = None,
    precision: np.ndarray | None = None,
    seed: int = 0,
    mapper: Mapper | None = None,
) -> RegionsRun:
    """Cluster patches with the modified IGMM in regions, then join the regions.

    Parameters
    ----------
    x : (N, 3) float, metres
        Patch centroids; finite.
    params : IgmmParams
        The sampler's parameters (the modified model).
    rparams : RegionParams
    weights : (N,) float > 0, optional (default 1)
    scatter : (N, 3, 3) float, optional
    precision : (N,) float > 0, optional (default 1; scaled to median 1)
    seed : int, >= 0
        The job's seed; region r samples with :func:`region_seed` (seed, r).
    mapper : callable, optional
        ``mapper(fn, items) -> [fn(*item) for item in items]``, in order: how the
        region tasks run (the pipeline passes one that submits them to Dask);
        default one after the other here.

    Returns
    -------
    RegionsRun
    """
    x, w, S = check_igmm_inputs(x, weights, scatter)
    N = x.shape[0]
    if precision is None:
        om = np.ones(N)
    else:
        om = np.asarray(precision, dtype=np.float64)
        if om.shape != (N,) or not (np.isfinite(om).all() and (om > 0).all()):
            raise ShapeError(f"igmm_regions: precision must be ({N},) finite values > 0")
        om = om / float(np.median(om))
    region, boxes = split_regions(x[:, :2], rparams.patches)
    R = boxes.shape[0]
    origin = 0.5 * (x.min(axis=0) + x.max(axis=0))
    items = []
    for r in range(R):
        idx = np.flatnonzero(region == r)
        items.append(
            (x[idx], params, w[idx], None if S is None else S[idx], om[idx], origin,
             region_seed(seed, r), r)
        )  # fmt: skip
    results = (mapper or _serial_map)(cluster_region, items)
    t0 = time.perf_counter()
    res, counts = merge_regions(
        x, region, boxes, results, params, rparams, weights=w, scatter=S, precision=om,
        origin=origin,
    )  # fmt: skip
    return RegionsRun(
        result=res,
        region=region,
        region_sizes=np.bincount(region, minlength=R).astype(np.int64),
        region_seconds=np.array([r.seconds for r in results]),
        region_components=counts["region_components"],
        merged_components=counts["merged_components"],
        joined_components=counts["joined_components"],
        moved=counts["moved"],
        global_seconds=time.perf_counter() - t0,
    )
