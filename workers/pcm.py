"""Possibilistic C-Means of plane patches, the thesis's comparison method (thesis 6.2.3).

Thesis 6.2.3 clusters the plane patches with Krishnapuram & Keller's (1993)
Possibilistic C-Means before turning to the (modified) IGMM of 6.3; on its data
PCM fails, "most likely due to the large variance in the distance from origin d".
This module is that method:

* features (eq 6-17): a patch with unit normal n = (n1, n2, n3) and centre
  (x, y, z) is f = (n1, n2, n3, d), d = -n1 x - n2 y - n3 z, the normal oriented
  n_z >= 0 (then n_y >= 0, then n_x >= 0 on ties). d is raw (metres) unless
  ``d_scale`` divides it;
* cost (eq 6-4), with D_ij = ||f_j - c_i||^2 and fuzzifier m:

      J = sum_i sum_j u_ij^m D_ij + sum_i eta_i sum_j (1 - u_ij)^m

* typicalities (eq 6-5): u_ij = 1 / (1 + (D_ij / eta_i)^(1 / (m - 1)));
* prototypes (eq 6-6): c_i = sum_j u_ij^m f_j / sum_j u_ij^m;
* eta: the thesis's empirical constant 2 for every cluster, or (``eta`` None or
  0) Krishnapuram & Keller's estimate eta_i = sum_j u_ij^m D_ij / sum_j u_ij^m
  from the Fuzzy C-Means memberships the PCM starts from;
* start: Fuzzy C-Means (the same m; memberships u_ij = D_ij^(-1/(m-1)) /
  sum_l D_lj^(-1/(m-1)) and the prototypes of eq 6-6), whose prototypes are the
  PCM's first prototypes;
* the number of clusters: "the process starts from k=2 and stops when
  convergence is reached (i.e. |cost(k-1) - cost(k)| < eps)": for k = 2, 3, ...,
  ``max_k``, FCM then PCM, and the first k with |J(k-1) - J(k)| < tol |J(k-1)|
  is the result (a relative eps: J has the units of D and grows with N). Note
  that the PCM cost sums over clusters a term over all patches, so an added
  cluster adds its own term (a prototype that coincides with another adds a
  copy of that one's): J(k) grows about linearly in k, |J(k-1) - J(k)| / J(k-1)
  is near 1 / (k - 1) and the search tends to run to about k = 1 / tol.

Seeding. The FCM of the first k (2, or a fixed ``k``) starts from k-means++
seeds (Arthur & Vassilvitskii 2007): one patch drawn uniformly with the rng,
each next one with probability proportional to its squared feature distance to
the nearest seed so far, so seeds are distinct feature vectors. In the search,
the FCM of k > 2 starts warm: the converged FCM prototypes of k - 1 plus one new
seed, a patch drawn with probability proportional to its squared distance to the
nearest of them (the same k-means++ rule), which needs far fewer iterations than
a cold start at every k. So the result of the search at some k can differ from
a fixed-``k`` run (a different local optimum of FCM).

Computation. Identical feature vectors are clustered once, with their count as
a weight (exact: every sum above over patches becomes a weighted sum over
distinct vectors); k is capped at the number of distinct vectors. Each FCM or
PCM iteration is a few numpy passes over the (clusters x vectors) matrix, a
block of vectors at a time, with no loop over clusters. D is the normal part
by one matrix product (|n|^2 - 2 n.c + |c|^2, exact enough as |n| <= 1) plus
(d - c_d)^2 from the difference: d is in metres and in projected coordinates
reaches 1e6 or more, where expanding it the same way would lose the normals'
share of D to rounding. The PCM's clusters do not interact, so a cluster whose
prototype has converged drops out of the later iterations. FCM and PCM stop
when no prototype moves more than ``tol_iter`` times the feature scale (the
largest range of a feature column) in an iteration, or after ``max_iter``.

Hard labels. A patch goes to the cluster of its largest typicality (the least
D_ij / eta_i). PCM is
known to make coincident prototypes (several clusters settle on one mode of
the cost); prototypes closer than 1% of the kernel width sqrt(eta) (the smaller
of the two clusters' eta) are taken as one cluster, clusters that own no patch
are dropped and the rest are numbered 0..K-1, largest first (ties: the lower
cluster index first). All patches on one plane with the same normal have one
feature vector, so k = 1 and one cluster. With noisy normals their d spreads by
about the normal's error times the distance from the origin (the thesis's
"large variance in d"): while that spread is small against sqrt(eta) every
prototype settles on the one mode and they come out as one cluster; beyond it
the cost has several modes along d and the plane is split among them (every
patch still gets a valid label).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from .errors import ShapeError
from .params import Params, integer, number, optional, param

__all__ = ["PcmParams", "PcmResult", "pcm", "pcm_features"]

_COINCIDENT = 0.01  # prototypes closer than this x sqrt(eta) are one cluster
_MAX_D = 1e12  # largest |d / d_scale|: D, 1 / D and their squares stay finite


@dataclass(frozen=True)
class PcmParams(Params):
    """Parameters of the Possibilistic C-Means of plane patches (thesis 6.2.3).

    Each field's declaration gives its unit, valid values and source.
    """

    SECTION: ClassVar[str] = "planes"
    m: float = param(
        2.0, number(1, 10, lo_open=True), source="eqs 6-4 .. 6-6",
        doc="Fuzzifier of eqs 6-4 .. 6-6 (and of the FCM start); the thesis uses 2.",
    )  # fmt: skip
    eta: float | None = param(
        2.0, optional(number(0, 1e12)), unit="squared feature units",
        source="eqs 6-4, 6-5 (6.2.3: 2)",
        doc="eta_i of eqs 6-4, 6-5, the same for every cluster (the thesis: determined "
        "empirically and set to 2). Absent or 0: Krishnapuram & Keller's per-cluster "
        "estimate from the FCM start, eta_i = sum_j u_ij^m D_ij / sum_j u_ij^m.",
    )  # fmt: skip
    max_k: int = param(
        100, integer(2, 1000), unit="clusters", source="6.2.3",
        doc="Largest k of the search for the number of clusters.",
    )  # fmt: skip
    k: int | None = param(
        None, optional(integer(1, 1000)), unit="clusters", source="beyond the thesis",
        doc="A fixed number of clusters (no search); absent searches k = 2..max_k.",
    )  # fmt: skip
    tol: float = param(
        0.01, number(0, 1), source="6.2.3",
        doc="The search stops at the first k with |J(k-1) - J(k)| < tol |J(k-1)| "
        "(0: never stops before max_k).",
    )  # fmt: skip
    max_iter: int = param(
        100, integer(1, 100_000), source="beyond the thesis",
        doc="Iterations of each FCM and each PCM at most.",
    )  # fmt: skip
    tol_iter: float = param(
        1e-6, number(0, 1), source="beyond the thesis",
        doc="An FCM or PCM stops when no prototype moves more than tol_iter x the feature "
        "scale (the largest range of a feature column) in an iteration (0: always "
        "max_iter iterations).",
    )  # fmt: skip
    d_scale: float = param(
        1.0, number(0, 1e9, lo_open=True), unit="metres", source="eq 6-17 (thesis: 1)",
        doc="The feature d is d / d_scale (the thesis: raw d, 1.0); eta, J and the "
        "tolerances are in those scaled units, the result's prototypes are not.",
    )  # fmt: skip

    @property
    def estimate_eta(self) -> bool:
        """True when eta is estimated per cluster (``eta`` None or 0)."""
        return self.eta is None or self.eta == 0


@dataclass(frozen=True)
class PcmResult:
    """The PCM clustering of the patches.

    Attributes
    ----------
    labels : (N,) int64
        Cluster of each patch, 0..K-1, the largest cluster first.
    prototypes : (K, 4) float64
        c_i of each cluster in (n1, n2, n3, d) units, d in metres (not divided
        by ``d_scale``); the normal part is not unit length.
    memberships_max : (N,) float64
        The largest typicality u_ij (eq 6-5) of each patch, in [0, 1] (0 only
        where it underflows, far from every prototype for m near 1 or a tiny
        eta; the label is still the cluster of the least D_ij / eta_i).
    k_searched : int
        The k of the returned clustering: where the search stopped (or the
        fixed k), capped at the number of distinct feature vectors; K <= it.
    costs : (k_searched - k0 + 1,) float64
        J(k) (eq 6-4, scaled feature units) for k = k0..k_searched, k0 = 2 for
        a search; a fixed k, or one distinct feature vector (k = 1), has the
        one entry J(k_searched). Empty for no patches.
    converged : bool
        The search met its stopping rule. False when it reached ``max_k`` or
        the number of distinct feature vectors first; True when there was no
        search (a fixed k, fewer than two distinct feature vectors).
    """

    labels: np.ndarray
    prototypes: np.ndarray
    memberships_max: np.ndarray
    k_searched: int
    costs: np.ndarray
    converged: bool


def _rows3(a: Any, name: str) -> np.ndarray:
    """``a`` as a finite (N, 3) float64 array, else ShapeError."""
    try:
        x = np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ShapeError(f"{name} must be an (N, 3) array of numbers: {e}") from None
    if x.ndim != 2 or x.shape[1] != 3:
        raise ShapeError(f"{name} must have shape (N, 3), got {x.shape}")
    bad = ~np.isfinite(x).all(axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        raise ShapeError(f"{name} row {i} is not finite: {x[i].tolist()}")
    return x


def pcm_features(centre: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """The PCM features of plane patches: (n1, n2, n3, d), d = -n . centre (eq 6-17).

    Parameters
    ----------
    centre : (N, 3) float array, metres
        A point of each patch (its centre), finite.
    normal : (N, 3) float array
        Each patch's normal, finite and not zero; scaled to unit length and
        oriented n_z >= 0 (then n_y >= 0, then n_x >= 0 on ties), so normals
        oriented that way already are kept as they are.

    Returns
    -------
    (N, 4) float64
        n1, n2, n3 (unit) and d in metres (the plane n . p + d = 0 through the
        centre).

    Raises
    ------
    ShapeError
        Wrong shapes, a row with NaN or inf (the first is named), a zero-length
        normal, or a d that overflows.
    """
    c = _rows3(centre, "centre")
    n = _rows3(normal, "normal")
    if c.shape[0] != n.shape[0]:
        raise ShapeError(
            f"centre and normal must have the same number of rows, got {c.shape[0]} and "
            f"{n.shape[0]}"
        )
    big = np.abs(n).max(axis=1, initial=0.0)
    zero = big == 0
    if zero.any():
        i = int(np.argmax(zero))
        raise ShapeError(f"normal row {i} has zero length: {n[i].tolist()}")
    n = n / big[:, None]  # first to the largest component, so tiny normals do not underflow
    n /= np.sqrt((n * n).sum(axis=1))[:, None]
    key = np.where(n[:, 2] != 0, n[:, 2], np.where(n[:, 1] != 0, n[:, 1], n[:, 0]))
    n = n * np.where(key < 0, -1.0, 1.0)[:, None]
    with np.errstate(over="ignore", invalid="ignore"):
        d = -(n * c).sum(axis=1)
    bad = ~np.isfinite(d)
    if bad.any():
        i = int(np.argmax(bad))
        raise ShapeError(f"centre row {i} gives a non-finite d: {c[i].tolist()}")
    return np.c_[n, d]


_CHUNK = 1 << 15  # elements of a (clusters x vectors) block: 256 kB, kept in cache


class _Data:
    """The distinct (mean-centred) feature vectors F (V, 4), their weights w
    (patch counts) and the products the iterations reuse.

    Every pass over the (clusters x vectors) matrix is done a block of vectors
    at a time, all its steps on one block while it is in cache (the whole
    matrix is 18 MB at 100 x 22,618, and the passes are memory-bound)."""

    def __init__(self, F: np.ndarray, w: np.ndarray, prm: PcmParams) -> None:
        self.F, self.w, self.m = F, w, float(prm.m)
        V = F.shape[0]
        # D = [c_n, |c_n|^2, 1] @ GT + (d - c_d)^2, GT = [-2 f_n, 1, |f_n|^2]^T: the
        # normal part (|f_n| <= 1) by one matrix product, d (metres, maybe 1e6 in
        # projected coordinates) by its difference, without losing precision
        n = F[:, :3]
        self.GT = np.ascontiguousarray(np.c_[-2.0 * n, np.ones(V), (n * n).sum(axis=1)].T)
        self.d = np.ascontiguousarray(F[:, 3])
        self.H = np.c_[F, np.ones(V)] * w[:, None]  # weighted sums of f and of 1
        scale = float(np.ptp(F, axis=0).max()) if V else 0.0
        self.step = prm.tol_iter * scale  # prototype movement that counts as converged
        # D below this: on the prototype (and 1 / floor^2 stays finite)
        self.floor = max((1e-12 * scale) ** 2, 1e-140)

    def blocks(self, C: np.ndarray, add: np.ndarray | None = None, lo: float = 0.0) -> Any:
        """(slice, (k, b) squared distances D) for blocks of the vectors, plus
        ``add`` (one per prototype) and at least ``lo``; D is scratch,
        overwritten by the next block."""
        k = C.shape[0]
        cn = C[:, :3]
        A = np.c_[cn, (cn * cn).sum(axis=1) + (0.0 if add is None else add), np.ones(k)]
        cd = np.ascontiguousarray(C[:, 3])
        V = self.F.shape[0]
        b = min(max(256, _CHUNK // max(k, 1)), max(V, 1))
        Dbuf, tbuf = np.empty((k, b)), np.empty((k, b))  # reused: D lives until the next block
        for start in range(0, V, b):
            sl = slice(start, min(start + b, V))
            w = sl.stop - start
            D, t = Dbuf[:, :w], tbuf[:, :w]
            np.matmul(A, self.GT[:, sl], out=D)
            np.subtract.outer(cd, self.d[sl], out=t)
            np.square(t, out=t)
            D += t
            np.maximum(D, lo, out=D)
            yield sl, D

    def fcm_u(self, D: np.ndarray) -> np.ndarray:
        """FCM memberships (columns sum to 1); a vector on a prototype (D below
        ``floor``) is shared equally by the prototypes it sits on."""
        inv = np.maximum(D, self.floor)
        if self.m == 2.0:
            np.reciprocal(inv, out=inv)
        else:  # (D_min / D)^(1 / (m - 1)): no overflow as m -> 1
            inv = inv.min(axis=0, keepdims=True) / inv
            inv **= 1.0 / (self.m - 1.0)
        inv /= inv.sum(axis=0, keepdims=True)
        return inv

    def pcm_u(self, D: np.ndarray, eta: np.ndarray) -> np.ndarray:
        """Eq 6-5, one eta per row of D."""
        r = D / eta[:, None]
        if self.m != 2.0:
            with np.errstate(over="ignore"):  # inf: u = 0
                r **= 1.0 / (self.m - 1.0)
        r += 1.0
        np.reciprocal(r, out=r)
        return r

    def power(self, u: np.ndarray) -> np.ndarray:
        return u * u if self.m == 2.0 else u**self.m

    @staticmethod
    def prototypes(M: np.ndarray, C: np.ndarray) -> np.ndarray:
        """Eq 6-6 from the sums M = [sum u^m w f, sum u^m w]; a cluster of no
        weight keeps its prototype C."""
        ok = M[:, 4] > 0
        new = C.copy()
        new[ok] = M[ok, :4] / M[ok, 4:]
        return new

    def fcm_step(self, C: np.ndarray) -> np.ndarray:
        """One FCM iteration: the prototypes (eq 6-6) of the memberships of C."""
        M = np.zeros((C.shape[0], 5))
        if self.m == 2.0:  # u_ij^2 = (1 / D_ij)^2 / S_j^2, S_j = sum_l 1 / D_lj
            for sl, D in self.blocks(C, lo=self.floor):
                np.reciprocal(D, out=D)
                s = 1.0 / D.sum(axis=0)
                D *= D
                M += D @ (self.H[sl] * (s * s)[:, None])
        else:
            for sl, D in self.blocks(C):
                M += self.power(self.fcm_u(D)) @ self.H[sl]
        return self.prototypes(M, C)

    def pcm_step(self, C: np.ndarray, eta: np.ndarray) -> np.ndarray:
        """One PCM iteration: the prototypes (eq 6-6) of the typicalities (eq 6-5)."""
        M = np.zeros((C.shape[0], 5))
        if self.m == 2.0:  # u^2 = eta^2 / (eta + D)^2; the eta^2 cancels in eq 6-6
            for sl, D in self.blocks(C, add=eta, lo=float(eta.min())):
                np.reciprocal(D, out=D)
                D *= D
                M += D @ self.H[sl]
        else:
            for sl, D in self.blocks(C):
                M += self.power(self.pcm_u(D, eta)) @ self.H[sl]
        return self.prototypes(M, C)

    def fcm_eta(self, C: np.ndarray) -> np.ndarray:
        """Krishnapuram & Keller's eta_i = sum_j u_ij^m D_ij / sum_j u_ij^m (FCM u)."""
        num = np.zeros(C.shape[0])
        den = np.zeros(C.shape[0])
        for sl, D in self.blocks(C):
            W = self.power(self.fcm_u(D)) * self.w[None, sl]
            num += (W * D).sum(axis=1)
            den += W.sum(axis=1)
        return np.maximum(num / np.maximum(den, 1e-300), self.floor)

    def cost(self, C: np.ndarray, eta: np.ndarray) -> float:
        """J of eq 6-4 at the prototypes C and their typicalities."""
        J = 0.0
        for sl, D in self.blocks(C):
            U = self.pcm_u(D, eta)
            w = self.w[sl]
            if self.m == 2.0:  # u^2 D + eta (1 - u)^2 = eta (1 - u) at u = eta / (eta + D)
                J += float(eta @ ((1.0 - U) @ w))
            else:
                J += float(((self.power(U) * D) @ w).sum() + eta @ (self.power(1.0 - U) @ w))
        return J

    def best(self, C: np.ndarray, eta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The cluster of the largest typicality of each vector, and that typicality.

        Eq 6-5 falls with D / eta, so the cluster is the one of the least
        D / eta, which (unlike u) does not underflow far from every prototype."""
        V = self.F.shape[0]
        arg = np.zeros(V, dtype=np.int64)
        top = np.zeros(V)
        for sl, D in self.blocks(C):
            D /= eta[:, None]
            arg[sl] = np.argmin(D, axis=0)
            top[sl] = self.pcm_u(D.min(axis=0, keepdims=True), np.ones(1))[0]
        return arg, top


def _moved(new: np.ndarray, old: np.ndarray) -> np.ndarray:
    return np.sqrt(((new - old) ** 2).sum(axis=1))


def _fcm(X: _Data, C: np.ndarray, max_iter: int) -> np.ndarray:
    """Fuzzy C-Means prototypes, iterated from the prototypes C."""
    for _ in range(max_iter):
        new = X.fcm_step(C)
        done = bool(_moved(new, C).max() <= X.step)
        C = new
        if done:
            break
    return C


def _pcm_run(X: _Data, C: np.ndarray, eta: np.ndarray, max_iter: int) -> np.ndarray:
    """PCM prototypes, iterated from the prototypes C. The clusters do not
    interact, so a converged one stops iterating."""
    C = C.copy()
    active = np.arange(C.shape[0])
    for _ in range(max_iter):
        if active.size == 0:
            break
        Ca = C[active]
        new = X.pcm_step(Ca, eta[active])
        C[active] = new
        active = active[_moved(new, Ca) > X.step]
    return C


def _seed(X: _Data, C: np.ndarray, n: int, gen: np.random.Generator) -> np.ndarray:
    """The prototypes C (maybe none) and ``n`` k-means++ seeds after them: each a
    vector drawn with probability proportional to its patch count times its
    squared distance to the nearest prototype or seed so far (the first, with
    no prototypes, by its patch count alone)."""
    F, w = X.F, X.w
    out = [C]
    near = np.full(F.shape[0], np.inf)
    if C.shape[0]:
        for sl, D in X.blocks(C):
            near[sl] = D.min(axis=0)
    for _ in range(n):
        p = w if np.isinf(near).all() else w * near
        tot = p.sum()
        j = int(gen.choice(F.shape[0], p=p / tot)) if tot > 0 else int(gen.integers(F.shape[0]))
        out.append(F[j : j + 1])
        near = np.minimum(near, ((F - F[j]) ** 2).sum(axis=1))  # exact: 0 on a seed
    return np.concatenate(out, axis=0)


def _one_k(
    X: _Data, C0: np.ndarray, prm: PcmParams
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """FCM then PCM from the seeds C0: the FCM prototypes, the PCM prototypes
    and eta, and J."""
    Cf = _fcm(X, C0, prm.max_iter)
    if prm.estimate_eta:
        eta = X.fcm_eta(Cf)
    else:
        eta = np.full(Cf.shape[0], float(prm.eta or 0.0))
    Cp = _pcm_run(X, Cf, eta, prm.max_iter)
    return Cf, Cp, eta, X.cost(Cp, eta)


def _hard_labels(
    C: np.ndarray, arg: np.ndarray, eta: np.ndarray, w: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Vector labels 0..K-1 from the clusters ``arg`` of their largest typicality
    (coincident prototypes joined, clusters that own no vector dropped, largest
    first, ties by the lowest cluster index) and the (K, 4) prototypes (means
    over the joined ones)."""
    owners, pos = np.unique(arg, return_inverse=True)
    Co, eo = C[owners], eta[owners]
    q = owners.size
    # coincident prototypes: connected components of "closer than 1% of sqrt(eta)"
    dist = np.sqrt(((Co[:, None, :] - Co[None, :, :]) ** 2).sum(axis=2))
    near = dist <= _COINCIDENT * np.sqrt(np.minimum(eo[:, None], eo[None, :]))
    comp = np.arange(q)
    while True:  # the smallest label among the neighbours, then pointer jumping:
        new = np.where(near, comp[None, :], q).min(axis=1)  # ends with each component
        new = new[new]  # named by its lowest owner
        if np.array_equal(new, comp):
            break
        comp = new
    group = comp[pos.reshape(-1)]
    size = np.bincount(group, weights=w, minlength=q)
    order = np.argsort(-size, kind="stable")
    order = order[size[order] > 0]
    rank = np.full(q, -1, dtype=np.int64)
    rank[order] = np.arange(order.size)
    proto = np.stack([Co[comp == g].mean(axis=0) for g in order])
    return rank[group], proto


def pcm(
    centre: np.ndarray,
    normal: np.ndarray,
    params: PcmParams | None = None,
    *,
    rng: np.random.Generator | int | None = None,
) -> PcmResult:
    """Possibilistic C-Means of plane patches with the thesis's search for k (6.2.3).

    Parameters
    ----------
    centre : (N, 3) float array, metres
        Centre of each patch.
    normal : (N, 3) float array
        Normal of each patch (any non-zero length; oriented as in
        :func:`pcm_features`).
    params : PcmParams, optional
        Defaults: m = 2, eta = 2, k searched over 2..100 with tol = 0.01.
    rng : numpy Generator or int seed, optional
        For the k-means++ seeds of the FCM start; the same seed gives the same
        result.

    Returns
    -------
    PcmResult
        Hard labels (largest cluster first), prototypes, the largest
        typicality of each patch and the search's costs.

    Raises
    ------
    ShapeError
        Bad ``centre`` or ``normal`` (see :func:`pcm_features`), or a patch
        with |d / d_scale| > 1e12.
    """
    prm = params or PcmParams()
    feats = pcm_features(centre, normal)
    N = feats.shape[0]
    if N == 0:
        return PcmResult(
            np.zeros(0, np.int64), np.zeros((0, 4)), np.zeros(0), 0, np.zeros(0), True
        )
    gen = np.random.default_rng(rng)
    scaled = feats.copy()
    scaled[:, 3] /= prm.d_scale
    huge = np.abs(scaled[:, 3]) > _MAX_D
    if huge.any():
        i = int(np.argmax(huge))
        raise ShapeError(
            f"centre row {i} gives d / d_scale = {scaled[i, 3]:g}; |d / d_scale| must be "
            f"<= {_MAX_D:g}"
        )
    uniq, inverse, counts = np.unique(scaled, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    w = counts.astype(np.float64)
    V = uniq.shape[0]
    mean = (uniq * w[:, None]).sum(axis=0) / w.sum()
    X = _Data(uniq - mean, w, prm)
    F = X.F

    if prm.k is not None or V == 1:
        k = min(prm.k if prm.k is not None else 1, V)
        _, Cp, eta, J = _one_k(X, _seed(X, F[:0], k, gen), prm)
        costs = [J]
        k_at, converged = k, True
    else:
        k_max = min(prm.max_k, V)
        Cf, Cp, eta, J = _one_k(X, _seed(X, F[:0], 2, gen), prm)
        costs = [J]
        k_at, converged = 2, False
        for k in range(3, k_max + 1):
            Cf, Cp, eta, J = _one_k(X, _seed(X, Cf, 1, gen), prm)
            prev = costs[-1]
            costs.append(J)
            k_at = k
            if abs(prev - J) < prm.tol * abs(prev) or (prev == 0 and J == 0):
                converged = True
                break
    arg, top = X.best(Cp, eta)
    lab, proto = _hard_labels(Cp, arg, eta, w)
    proto = proto + mean
    proto[:, 3] *= prm.d_scale
    return PcmResult(
        labels=lab[inverse],
        prototypes=proto,
        memberships_max=top[inverse],
        k_searched=int(k_at),
        costs=np.asarray(costs, dtype=np.float64),
        converged=converged,
    )
