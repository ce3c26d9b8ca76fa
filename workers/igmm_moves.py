"""The IGMM's moves beyond single-site Gibbs: the grown start, the merges and the split.

:func:`workers.igmm.igmm` (thesis 6.3, Algorithm 6-1) adds three moves to the
thesis's sampler, each deterministic given its inputs (beyond the thesis; see
``IgmmParams``):

* the "grown" start (:func:`grown_start`): the connected components of
  co-planar neighbouring observations (patches within a radius whose normals
  differ by at most an angle and whose centres lie within an offset of the
  other's plane). The thesis starts from one component;
* greedy merges (:func:`merge_step`, after each sweep's step 1): two
  co-planar components are joined when that raises the collapsed posterior,
  the precisions integrated out (eq 10-7 with the Gamma prior of eq 10-9:
  :func:`log_marginal`) and the Chinese restaurant prior of eq 10-14.
  Single-site Gibbs merges two halves of a plane only slowly and never splits
  a plane off one start component;
* the split of locally delimited planes (:func:`split_components`): the
  members of a component that no chain of members closer than a gap joins
  become separate components.

The planes come from additive moments (:func:`workers.plane_geometry.plane_moments`),
so a merged pair's plane is the fit of the sum of the two rows.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree
from scipy.special import gammaln

from .igmm_sampling import LOG_2PI
from .plane_geometry import coplanar, moment_planes, plane_moments

__all__ = [
    "greedy_pairs",
    "grown_start",
    "log_marginal",
    "merge_step",
    "split_components",
    "sum_moments",
    "union_gain",
]


def grown_start(
    x: np.ndarray,
    own_n: np.ndarray,
    own_d: np.ndarray,
    own_ok: np.ndarray,
    radius: float,
    angle: float,
    offset: float,
) -> np.ndarray:
    """Connected components of co-planar neighbouring observations (the "grown" start).

    Parameters
    ----------
    x : (N, 3) float
        Observations (patch centres).
    own_n, own_d, own_ok : (N, 3), (N,), (N,) bool
        Each observation's own plane and whether it has one.
    radius : float, metres
        Neighbour radius; <= 0: 3 x the median distance from an observation to
        its nearest other one.
    angle : float, degrees
        Largest angle between two neighbours' normals.
    offset : float, metres
        Largest distance of a centre to the other's plane.

    Returns
    -------
    (N,) int64
        Component of each observation (an observation without a plane is alone).
    """
    N = x.shape[0]
    if N < 2:
        return np.zeros(N, np.int64)
    tree = cKDTree(x)
    r = float(radius)
    if r <= 0:
        dd, _ = tree.query(x, k=2)
        r = 3.0 * float(np.median(dd[:, 1]))
    pairs = tree.query_pairs(max(r, 1e-9), output_type="ndarray")
    if pairs.size == 0:
        return np.arange(N, dtype=np.int64)
    i, j = pairs[:, 0], pairs[:, 1]
    cos_max = math.cos(math.radians(angle))
    ok = (
        own_ok[i]
        & own_ok[j]
        & coplanar(own_n[i], own_d[i], x[i], own_n[j], own_d[j], x[j], cos_max, offset)
    )
    g = coo_matrix((np.ones(int(ok.sum())), (i[ok], j[ok])), shape=(N, N))
    _, lab = connected_components(g, directed=False)
    return lab.astype(np.int64)


def split_components(x: np.ndarray, labels: np.ndarray, gap: float) -> np.ndarray:
    """Split each group of ``labels`` into its parts joined by chains of members closer
    than ``gap`` (single linkage on members thinned to one per cube of side gap/4).

    Returns new labels 0..k'-1, the parts of a group numbered in the order of
    their first member.
    """
    lab = np.asarray(labels, dtype=np.int64)
    N = lab.size
    if N == 0 or gap <= 0:
        return lab.copy()
    cell = gap / 4.0
    ijk = np.floor((x - x.min(axis=0)) / cell).astype(np.int64)
    dims = ijk.max(axis=0) + 1
    key = (lab * dims[0] + ijk[:, 0]) * dims[1] + ijk[:, 1]
    key = key * dims[2] + ijk[:, 2]
    ukey, first, inv = np.unique(key, return_index=True, return_inverse=True)
    rep = x[first]
    rep_lab = lab[first]
    # pairs of representatives of the same group within the gap
    tree = cKDTree(rep)
    pairs = tree.query_pairs(gap, output_type="ndarray")
    if pairs.size:
        same = rep_lab[pairs[:, 0]] == rep_lab[pairs[:, 1]]
        pairs = pairs[same]
    m = ukey.size
    g = coo_matrix(
        (np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])) if len(pairs) else ([], ([], [])),
        shape=(m, m),
    )
    _, comp = connected_components(g, directed=False)
    part = comp[inv.ravel()]
    _, first_of, new = np.unique(part, return_index=True, return_inverse=True)
    order = np.argsort(np.argsort(first_of, kind="stable"), kind="stable")
    return order[new.ravel()].astype(np.int64)


def log_marginal(n: np.ndarray, sum_t2: np.ndarray, beta: float, w: float) -> np.ndarray:
    """log of prod_i N(t_i | 0, 1/s) integrated over s ~ G(beta, 1/w) (eq 10-7)."""
    a = beta / 2
    b = beta * w / 2
    return (
        gammaln(a + n / 2)
        - gammaln(a)
        + a * math.log(b)
        - (a + n / 2) * np.log(b + sum_t2 / 2)
        - n / 2 * LOG_2PI
    )


def merge_step(
    x: np.ndarray,
    lab: np.ndarray,
    w: np.ndarray,
    S: np.ndarray | None,
    om: np.ndarray,
    beta: float,
    wv: float,
    alpha: float,
    angle: float,
    offset: float,
) -> np.ndarray:
    """Greedy merges of co-planar components that raise the collapsed posterior.

    Candidate pairs are components with planes whose normals are within
    ``angle`` degrees and whose centres lie within 2 ``offset`` metres of the
    other's plane; a pair is merged when the log posterior with the precisions
    integrated out (:func:`log_marginal`, times the Chinese restaurant prior)
    rises, the best-scoring disjoint pairs first, until no pair gains.

    Parameters
    ----------
    x : (N, 3) float
    lab : (N,) int
        Component of each observation (any ids).
    w : (N,) float
        Weights in the planes.
    S : (N, 3, 3) float or None
        Own scatters.
    om : (N,) float
        Relative precisions of the residuals.
    beta, wv : float
        The precision prior G(beta, 1/w) (eq 10-9).
    alpha : float
        Concentration.
    angle : float, degrees
    offset : float, metres

    Returns
    -------
    (N,) int64
        Labels 0..k'-1.
    """
    cos_max = math.cos(math.radians(angle))
    used, lab = np.unique(lab, return_inverse=True)
    lab = lab.astype(np.int64)
    mom = list(plane_moments(x, lab, used.size, w, S, om))  # additive: merged rows are sums
    for _ in range(100):
        k = mom[0].size
        if k < 2:
            return lab
        nrm, st2, planar = moment_planes(*mom)
        cnt = mom[0]
        c = mom[5] / np.maximum(mom[4], 1e-300)[:, None]
        d = -(nrm * c).sum(axis=1)
        base = log_marginal(cnt, st2, beta, wv)
        ia_l, ib_l = [], []
        idx = np.flatnonzero(planar)
        for lo in range(0, idx.size, 1024):
            a = idx[lo : lo + 1024]
            cos = np.abs(nrm[a] @ nrm[idx].T)
            da = np.abs(c[idx] @ nrm[a].T + d[a]).T  # centre of b to plane of a
            db = np.abs(c[a] @ nrm[idx].T + d[idx])
            ok = (cos >= cos_max) & (da <= 2 * offset) & (db <= 2 * offset)
            ok &= a[:, None] < idx[None, :]
            r, q = np.nonzero(ok)
            ia_l.append(a[r])
            ib_l.append(idx[q])
        if not ia_l:
            return lab
        ia = np.concatenate(ia_l)
        ib = np.concatenate(ib_l)
        if ia.size == 0:
            return lab
        score = union_gain(mom, base, ia, ib, beta, wv, alpha)
        comp = greedy_pairs(k, ia, ib, score)
        if comp is None:
            return lab
        lab = comp[lab]
        mom = sum_moments(mom, comp)
    return lab


def union_gain(
    mom: list[np.ndarray],
    base: np.ndarray,
    ia: np.ndarray,
    ib: np.ndarray,
    beta: float,
    wv: float,
    alpha: float,
) -> np.ndarray:
    """Gain in the collapsed log posterior of joining components ``ia[e]`` and ``ib[e]``.

    The union's plane is the fit of the sum of the two moment rows; the gain is
    its :func:`log_marginal` less the two parts' (``base``), plus the change of
    the Chinese restaurant prior (eq 10-14): log Gamma(n_a + n_b) - log Gamma(n_a)
    - log Gamma(n_b) - log alpha.

    Parameters
    ----------
    mom : list of the 7 moment arrays of :func:`workers.plane_geometry.plane_moments`
    base : (k,) float
        :func:`log_marginal` of each component.
    ia, ib : (P,) int
        The pairs, indices into the moment rows.
    beta, wv : float
        The precision prior G(beta, 1/w) (eq 10-9).
    alpha : float
        Concentration, > 0.

    Returns
    -------
    (P,) float64, nats
    """
    um = [mom[q][ia] + mom[q][ib] for q in range(7)]
    _, st2u, _ = moment_planes(*um)
    na, nb = mom[0][ia], mom[0][ib]
    return (
        log_marginal(na + nb, st2u, beta, wv)
        - base[ia]
        - base[ib]
        + gammaln(na + nb)
        - gammaln(na)
        - gammaln(nb)
        - math.log(alpha)
    )


def greedy_pairs(k: int, ia: np.ndarray, ib: np.ndarray, score: np.ndarray) -> np.ndarray | None:
    """Disjoint pairs of positive ``score``, best first: the components' new ids.

    Parameters
    ----------
    k : int
        Components.
    ia, ib : (P,) int, 0..k-1
    score : (P,) float

    Returns
    -------
    (k,) int64 or None
        New id 0..k'-1 of each component (a taken pair shares one), or None when
        no pair gains.
    """
    good = np.flatnonzero(score > 0)
    if good.size == 0:
        return None
    good = good[np.argsort(-score[good], kind="stable")]
    taken = np.zeros(k, dtype=bool)
    target = np.arange(k)
    for e in good.tolist():
        ja, jb = int(ia[e]), int(ib[e])
        if taken[ja] or taken[jb]:
            continue
        taken[ja] = taken[jb] = True
        target[jb] = ja
    _, comp = np.unique(target, return_inverse=True)
    return comp.astype(np.int64)


def sum_moments(mom: list[np.ndarray], comp: np.ndarray) -> list[np.ndarray]:
    """The moment rows of the unions: rows with the same ``comp`` id summed.

    Parameters
    ----------
    mom : list of (k,) or (k, q) float arrays
    comp : (k,) int64, 0..k'-1

    Returns
    -------
    list of (k',) or (k', q) float64 arrays
    """
    k_new = int(comp.max()) + 1
    return [
        np.stack(
            [np.bincount(comp, weights=m[:, q], minlength=k_new) for q in range(m.shape[1])], 1
        )
        if m.ndim == 2
        else np.bincount(comp, weights=m, minlength=k_new)
        for m in mom
    ]
