"""A generic pairwise CRF: training and loopy-BP inference (thesis 5.3, eqs 5-7 .. 5-11).

Both models of the multi-scale CRF (:mod:`workers.mcrf`) are pairwise CRFs

    P(c | x) = 1/Z prod_i phi(c_i, x_i) prod_(i,j) psi(c_i, c_j, x_i, x_j)

with node potentials phi = exp(w_c . [x_i, 1]), a multinomial logistic
regression (eq 5-9), and edge potentials psi = exp(lambda_(c_i, c_j) . f_ij)
(eqs 5-7, 5-8), one weight vector per label pair (symmetric), where
f_ij = [1, |x_i - x_j|] is the edge's feature-difference vector. Beyond the
thesis, the node features may be expanded with quantile bins
(:func:`fit_bins`, :func:`expand_bins`: a piecewise-constant term per feature
on top of the linear one) and clipped to their training range before they are
standardised (:func:`fit_bounds`, :func:`standardise`).

Training (eq 5-10) maximises the log-likelihood with a Gaussian prior on the
weights, sum log P - ||w||^2 / (2 sigma^2), with L-BFGS (the thesis used
scaled conjugate gradients). Two likelihoods are available:

* ``"pl"`` (default): the pseudo-likelihood, sum_i log P(y_i | y_N(i), x), exact
  and convex (Besag 1975);
* ``"bp"``: the likelihood with log Z and its gradient from loopy belief
  propagation (the Bethe approximation): the gradient is the data's feature
  counts minus the BP marginals' expected counts.

Inference (eq 5-11): loopy belief propagation in the log domain, all
messages updated at once per sweep (a compiled loop over the directed edges,
numba), with damping; marginals are the node beliefs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar

import numba
import numpy as np
from scipy.optimize import minimize
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from .errors import ParameterError, ShapeError
from .params import Params, choice, integer, number, param

__all__ = [
    "CRFParams",
    "CRFWeights",
    "crf_marginals",
    "edge_features",
    "expand_bins",
    "fit_bins",
    "fit_bounds",
    "fit_crf",
    "fit_standardiser",
    "knn_edges",
    "loopy_bp",
    "standardise",
]


@dataclass(frozen=True)
class CRFParams(Params):
    """Training and inference settings of a pairwise CRF (each field's declaration
    gives its unit and range)."""

    SECTION: ClassVar[str] = "mcrf"
    prior_sigma: float = param(
        1.0, number(0, lo_open=True), source="eq 5-10",
        doc="Standard deviation of the Gaussian prior on every weight.",
    )  # fmt: skip
    training: str = param(
        "pl", choice("pl", "bp"), source="eq 5-10",
        doc='"pl": the pseudo-likelihood (Besag 1975); "bp": the likelihood with log Z and '
        "its gradient from loopy BP (the Bethe approximation).",
    )  # fmt: skip
    max_iter: int = param(
        300, integer(1, 10000), source="eq 5-10",
        doc="L-BFGS iterations (the thesis: scaled conjugate gradients).",
    )  # fmt: skip
    bp_iterations: int = param(
        30, integer(1, 1000), source="eq 5-11", inference=True,
        doc="Loopy BP sweeps (all messages at once), in training and inference.",
    )  # fmt: skip
    bp_damping: float = param(
        0.5, number(0, 1, hi_open=True), source="eq 5-11 (damping: beyond the thesis)",
        inference=True, doc="Share of the old message kept at each sweep (log domain).",
    )  # fmt: skip
    bp_tol: float = param(
        1e-4, number(0, lo_open=True), unit="log units", source="eq 5-11",
        doc="BP stops when no message changes by more than this.",
    )  # fmt: skip


@dataclass(frozen=True)
class CRFWeights:
    """Weights of a pairwise CRF.

    Attributes
    ----------
    node : (C, D + 1) float64
        Logistic-regression weights and bias (last column) of each class.
    edge : (C, C, F) float64 or (C, C, 0)
        Symmetric edge weights (``edge[a, b] == edge[b, a]``); F = D + 1 edge
        features, or 0 for a model without edges (logistic regression).
    """

    node: np.ndarray
    edge: np.ndarray

    @property
    def n_classes(self) -> int:
        return int(self.node.shape[0])

    def to_arrays(self, prefix: str) -> dict[str, np.ndarray]:
        return {f"{prefix}node": self.node, f"{prefix}edge": self.edge}

    @classmethod
    def from_arrays(cls, arrays: Any, prefix: str) -> CRFWeights:
        return cls(
            np.asarray(arrays[f"{prefix}node"], dtype=np.float64),
            np.asarray(arrays[f"{prefix}edge"], dtype=np.float64),
        )


# ------------------------------------------------------------------ graph
def knn_edges(centres: np.ndarray, k: int) -> np.ndarray:
    """Undirected edges (E, 2), i < j, from each node to its ``k`` nearest nodes."""
    c = np.asarray(centres, dtype=np.float64)
    if c.ndim != 2 or c.shape[1] != 3:
        raise ShapeError(f"centres must have shape (n, 3), got {c.shape}")
    n = c.shape[0]
    if int(k) != k or k < 0:
        raise ParameterError(f"k={k!r} must be an integer >= 0")
    if n < 2 or k == 0:
        return np.zeros((0, 2), dtype=np.int64)
    k = min(int(k), n - 1)
    _, nb = cKDTree(c).query(c, k=k + 1)
    nb = np.asarray(nb).reshape(n, k + 1)[:, 1:]
    i = np.repeat(np.arange(n), k)
    j = nb.reshape(-1)
    e = np.sort(np.c_[i, j], axis=1)
    e = e[e[:, 0] != e[:, 1]]  # duplicates of a point can be their own neighbours
    return np.unique(e, axis=0).astype(np.int64)


def edge_features(x: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """f_ij = [1, |x_i - x_j|] (eqs 5-7, 5-8): (E, D + 1) float64."""
    X = np.asarray(x, dtype=np.float64)
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    return np.c_[np.ones(e.shape[0]), np.abs(X[e[:, 0]] - X[e[:, 1]])]


def _check(x: np.ndarray, edges: np.ndarray, fe: np.ndarray) -> tuple[np.ndarray, ...]:
    X = np.asarray(x, dtype=np.float64)
    if X.ndim != 2:
        raise ShapeError(f"features must be 2-D (n, D), got {X.shape}")
    if not np.isfinite(X).all():
        raise ShapeError("features hold non-finite values")
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    F = np.asarray(fe, dtype=np.float64)
    F = F.reshape(e.shape[0], F.shape[-1] if F.ndim == 2 else X.shape[1] + 1)
    if e.size and (e.min() < 0 or e.max() >= X.shape[0]):
        raise ShapeError(f"edges index nodes outside 0..{X.shape[0] - 1}")
    return X, e, F


def _lse(a: np.ndarray, axis: int) -> np.ndarray:
    m = a.max(axis=axis, keepdims=True)
    m = np.where(np.isfinite(m), m, 0.0)
    return np.squeeze(m, axis=axis) + np.log(np.exp(a - m).sum(axis=axis))


def _scores(w: CRFWeights, X: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    node = X @ w.node[:, :-1].T + w.node[:, -1]
    if w.edge.shape[2] == 0 or F.shape[0] == 0:
        return node, np.zeros((F.shape[0], w.n_classes, w.n_classes))
    return node, np.einsum("ef,abf->eab", F, w.edge)


def _binned_scores(w: CRFWeights, Z: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``expand_bins(Z, B) @ w.node[:, :-1].T + bias`` without the one-hot matrix."""
    D = Z.shape[1]
    nb = B.shape[1] + 1
    if B.shape[0] != D or w.node.shape[1] != D + D * nb + 1:
        raise ShapeError(
            f"weights for {w.node.shape[1] - 1} node features do not fit {D} features "
            f"with {nb} bins each"
        )
    node = Z @ w.node[:, :D].T + w.node[:, -1]
    tab = w.node[:, D:-1].reshape(w.n_classes, D, nb)
    for d in range(D):
        idx = np.searchsorted(B[d], Z[:, d], side="right")
        node += tab[:, d, :].T[idx]
    return node


# --------------------------------------------------------------------- BP
def _is_forest(n: int, edges: np.ndarray) -> bool:
    """True when the undirected graph has no cycle (and no repeated edge)."""

    if edges.shape[0] >= n:
        return False
    lo, hi = edges.min(axis=1), edges.max(axis=1)
    a = coo_matrix((np.ones(edges.shape[0]), (lo, hi)), shape=(n, n)).tocsr()
    if a.nnz != edges.shape[0] or (a.diagonal() != 0).any():  # repeated edges, self-loops
        return False
    k, _ = connected_components(a, directed=False)
    return edges.shape[0] == n - k


@numba.njit(cache=True, nogil=True)
def _bp_sweeps(
    phi: np.ndarray,
    edges: np.ndarray,
    psi: np.ndarray,
    iterations: int,
    damping: float,
    tol: float,
) -> tuple[np.ndarray, int]:  # pragma: no cover (compiled)
    """The sweeps of :func:`loopy_bp`: log messages (2E, C) and the sweeps run.

    Directed edge d < E goes edges[d, 0] -> edges[d, 1] and d + E the other way;
    psi[e, a, b] is the edge potential (scaled to max 1) for label a at
    edges[e, 0] and b at edges[e, 1]. Each sweep, for every directed edge: the
    cavity belief at its source without its target's message, times psi, summed
    over the source's label, normalised, in logs, damped; the sweeps stop when
    no message moves by ``tol``.
    """
    n, C = phi.shape
    E = edges.shape[0]
    msg = np.zeros((2 * E, C))
    new = np.zeros((2 * E, C))
    inc = np.zeros((n, C))
    cav = np.empty(C)
    out = np.empty(C)
    sweeps = 0
    for it in range(iterations):
        sweeps = it + 1
        inc[:, :] = 0.0
        for k in range(E):
            i = edges[k, 0]
            j = edges[k, 1]
            for c in range(C):
                inc[j, c] += msg[k, c]
                inc[i, c] += msg[k + E, c]
        delta = 0.0
        for d in range(2 * E):
            k = d if d < E else d - E
            fwd = d < E
            s = edges[k, 0] if fwd else edges[k, 1]
            r = d + E if fwd else d - E
            mx = -np.inf
            for a in range(C):
                v = phi[s, a] + inc[s, a] - msg[r, a]
                cav[a] = v
                if v > mx:
                    mx = v
            for a in range(C):
                cav[a] = math.exp(cav[a] - mx)
            tot = 0.0
            for b in range(C):
                v = 0.0
                if fwd:
                    for a in range(C):
                        v += cav[a] * psi[k, a, b]
                else:
                    for a in range(C):
                        v += cav[a] * psi[k, b, a]
                out[b] = v
                tot += v
            for b in range(C):
                v = math.log(max(out[b] / tot, 1e-300))
                v = damping * msg[d, b] + (1.0 - damping) * v
                dv = abs(v - msg[d, b])
                if dv > delta:
                    delta = dv
                new[d, b] = v
        msg, new = new, msg
        if delta < tol:
            break
    return msg, sweeps


def loopy_bp(
    node_log: np.ndarray,
    edges: np.ndarray,
    edge_log: np.ndarray,
    *,
    iterations: int = 30,
    damping: float = 0.5,
    tol: float = 1e-4,
    edge_beliefs: bool = True,
    forest: bool | None = None,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Sum-product loopy belief propagation in the log domain (eq 5-11).

    All messages are updated at once from the previous sweep's (a parallel
    schedule), in a compiled loop over the directed edges (:func:`_bp_sweeps`).

    Parameters
    ----------
    node_log : (n, C) float array
        Log node potentials.
    edges : (E, 2) int array
    edge_log : (E, C, C) float array
        Log edge potentials, ``edge_log[e, a, b]`` for labels a at edges[e, 0]
        and b at edges[e, 1].
    iterations, damping, tol
        See :class:`CRFParams`.
    edge_beliefs : bool, default True
        Also compute the pairwise marginals (training needs them, inference
        does not).
    forest : bool, optional
        Whether the graph has no cycle (default: found out here); training, which
        runs BP on one graph at every L-BFGS step, finds it out once.

    Returns
    -------
    beliefs : (n, C) float64
        Node marginals (rows sum to 1).
    edge_beliefs : (E, C, C) float64
        Pairwise marginals; (0, C, C) when ``edge_beliefs`` is False.
    sweeps : int
        Sweeps run (``iterations`` when it did not converge).
    """
    phi = np.asarray(node_log, dtype=np.float64)
    n, C = phi.shape
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    th = np.asarray(edge_log, dtype=np.float64).reshape(e.shape[0], C, C)
    E = e.shape[0]
    # directed edges: 0..E-1 are i->j, E..2E-1 are j->i. The messages are computed in
    # the probability domain: exp(theta - its max per edge) once, then per sweep and
    # directed edge C exps, a C x C product and C logs
    th_max = th.reshape(E, -1).max(axis=1) if E else np.zeros(0)
    psi = np.exp(th - th_max[:, None, None])
    if E and (_is_forest(n, e) if forest is None else forest):
        # on a tree, BP without damping is exact after (diameter + 1) sweeps; the
        # damping that loopy graphs need would only slow it down (the local model's
        # graphs are stars: 3 sweeps instead of about 15)
        damping = 0.0
    msg, sweeps = _bp_sweeps(
        np.ascontiguousarray(phi), np.ascontiguousarray(e), psi, int(iterations),
        float(damping), float(tol),
    )  # fmt: skip
    dst = np.r_[e[:, 1], e[:, 0]]
    inc = np.empty((n, C))
    for c in range(C):
        inc[:, c] = np.bincount(dst, weights=msg[:, c], minlength=n)
    lb = phi + inc
    lb -= _lse(lb, axis=1)[:, None]
    b = np.exp(lb)
    if E and edge_beliefs:
        ci = (phi + inc)[e[:, 0]] - msg[E:]  # i without j's message (j->i is E + e)
        cj = (phi + inc)[e[:, 1]] - msg[:E]
        le = th + ci[:, :, None] + cj[:, None, :]
        le -= _lse(le.reshape(E, -1), axis=1)[:, None, None]
        be = np.exp(le)
    else:
        be = np.zeros((0, C, C))
    return b, be, sweeps


def crf_marginals(
    w: CRFWeights,
    x: np.ndarray,
    edges: np.ndarray,
    fe: np.ndarray,
    params: CRFParams | None = None,
    *,
    bins: np.ndarray | None = None,
    offset: np.ndarray | None = None,
) -> np.ndarray:
    """Node marginals (n, C) of the CRF by loopy BP (softmax when there are no edges).

    With ``bins`` (:func:`fit_bins`), ``x`` are the plain features and ``w`` the
    weights of ``expand_bins(x, bins)``: the node scores are then gathered from
    the bins' weights instead of multiplying the (n, D (b + 2)) one-hot matrix
    (the same scores, 20x less memory and time at inference). ``offset`` (n, C)
    is added to the log node potentials (a prior per node, e.g. the weighted log
    posterior of a coarser model, :mod:`workers.refine`; ``-inf`` rules a class out).
    """
    prm = params or CRFParams()
    X, e, F = _check(x, edges, fe)
    if bins is not None and np.asarray(bins).shape[1] > 0:
        node = _binned_scores(w, X, np.asarray(bins, dtype=np.float64))
        th = _scores(w, np.zeros((0, w.node.shape[1] - 1)), F)[1]
    else:
        node, th = _scores(w, X, F)
    if offset is not None:
        off = np.asarray(offset, dtype=np.float64)
        if off.shape != node.shape:
            raise ShapeError(f"offset must have shape {node.shape}, got {off.shape}")
        node = node + off
    if e.shape[0] == 0 or w.edge.shape[2] == 0:
        return np.exp(node - _lse(node, axis=1)[:, None])
    b, _, _ = loopy_bp(
        node, e, th, iterations=prm.bp_iterations, damping=prm.bp_damping, tol=prm.bp_tol,
        edge_beliefs=False,
    )  # fmt: skip
    return b


# --------------------------------------------------------------- training
def _unpack(theta: np.ndarray, C: int, D1: int, F: int) -> CRFWeights:
    node = theta[: C * D1].reshape(C, D1)
    lam = theta[C * D1 :].reshape(C, C, F)
    return CRFWeights(node, 0.5 * (lam + lam.transpose(1, 0, 2)))


class _Design:
    """The node design matrix [X, one-hot bins of X, 1] of eq 5-9 without its dense form.

    With ``bins`` (:func:`fit_bins`), the weights are those of ``expand_bins(X, bins)``
    plus a bias, but the (n, D (b + 2)) one-hot matrix is never built: the bins are a
    sparse (n, D (b + 1)) matrix with one 1 per feature and row, so the node scores and
    their gradient cost O(n D C) instead of O(n D b C) in memory traffic (the dense
    product was most of the training time, ``benchmarks/README.md``, bench_train).
    """

    def __init__(self, X: np.ndarray, bins: np.ndarray | None) -> None:
        self.X = np.ascontiguousarray(X, dtype=np.float64)
        n, D = self.X.shape
        B = np.zeros((D, 0)) if bins is None else np.asarray(bins, dtype=np.float64)
        if B.ndim != 2 or B.shape[0] != D:
            raise ShapeError(f"bins must have shape ({D}, b), got {B.shape}")
        self.D = D
        self.nb = B.shape[1] + 1 if B.shape[1] else 0
        self.width = D + D * self.nb + 1
        self.S: csr_matrix | None = None
        self.ST: csr_matrix | None = None
        if self.nb:
            col = np.empty((n, D), dtype=np.int64)
            for d in range(D):
                col[:, d] = np.searchsorted(B[d], self.X[:, d], side="right") + d * self.nb
            ptr = np.arange(0, n * D + 1, D, dtype=np.int64)
            self.S = csr_matrix((np.ones(n * D), col.reshape(-1), ptr), shape=(n, D * self.nb))
            self.ST = self.S.T.tocsr()

    def scores(self, wn: np.ndarray) -> np.ndarray:
        """(n, C) node scores of the weights ``wn`` (C, width)."""
        D = self.D
        s = self.X @ wn[:, :D].T + wn[:, -1]
        if self.S is not None:
            s += self.S @ wn[:, D:-1].T
        return s

    def grad(self, r: np.ndarray) -> np.ndarray:
        """(C, width): the design's transpose times ``r`` (n, C)."""
        D = self.D
        g = np.empty((r.shape[1], self.width))
        g[:, :D] = _at_b(r, self.X)
        if self.ST is not None:
            g[:, D:-1] = (self.ST @ r).T
        g[:, -1] = r.sum(axis=0)
        return g


@numba.njit(cache=True, nogil=True)
def _at_b(a: np.ndarray, b: np.ndarray) -> np.ndarray:  # pragma: no cover (compiled)
    """A^T B for A (n, k) and B (n, f), summed over the rows in their order."""
    n, k = a.shape
    f = b.shape[1]
    out = np.zeros((k, f))
    for i in range(n):
        for c in range(k):
            v = a[i, c]
            for j in range(f):
                out[c, j] += v * b[i, j]
    return out


def _edge_scores(F: np.ndarray, edge: np.ndarray) -> np.ndarray:
    """theta_e(a, b) = lambda_ab . f_e (eqs 5-7, 5-8): (E, C, C)."""
    C = edge.shape[0]
    if edge.shape[2] == 0 or F.shape[0] == 0:
        return np.zeros((F.shape[0], C, C))
    return (F @ edge.reshape(C * C, -1).T).reshape(F.shape[0], C, C)


class _Objective:
    """The negative log-likelihood (eq 5-10) and its gradient, per node, for L-BFGS.

    What does not depend on the weights is computed once: the design matrix of
    the node features, the one-hot labels, the data's feature counts (the
    gradient's first term, eq 5-10) and whether the graph is a forest (BP's
    schedule, :func:`loopy_bp`).

    The sums over the nodes and edges (the gradient's A^T B products) are a
    compiled loop in one order (:func:`_at_b`), not BLAS, whose multi-threaded
    products over a long axis change their last bits with the thread count: a
    fit then gives the same bits in the driver (BLAS on all cores) and on a Dask
    worker (one thread). The products over a short axis (the scores) are BLAS:
    the same bits at any thread count (checked, benchmarks/README.md).
    """

    def __init__(
        self,
        X: np.ndarray,
        y: np.ndarray,
        e: np.ndarray,
        F: np.ndarray,
        C: int,
        prm: CRFParams,
        with_edges: bool,
        bins: np.ndarray | None = None,
    ) -> None:
        self.design = _Design(X, bins)
        self.y, self.e, self.C, self.prm = y, e, C, prm
        self.with_edges = with_edges
        self.F = np.ascontiguousarray(F if with_edges else F[:, :0])
        self.n = self.design.X.shape[0]
        self.Y = np.eye(C)[y]
        self.data_node = self.design.grad(self.Y)
        E = e.shape[0]
        self.pl = not with_edges or E == 0 or prm.training == "pl"
        self.forest = bool(E) and not self.pl and _is_forest(self.n, e)
        if not self.pl:
            pair = y[e[:, 0]] * C + y[e[:, 1]]  # the data's label pair on each edge
            cnt = np.zeros((C * C, self.F.shape[1]))
            for k in range(self.F.shape[1]):
                cnt[:, k] = np.bincount(pair, weights=self.F[:, k], minlength=C * C)
            self.data_edge = cnt.reshape(C, C, -1)
            self.deg = np.bincount(e.reshape(-1), minlength=self.n)

    def size(self) -> int:
        C = self.C
        return C * self.design.width + C * C * self.F.shape[1]

    def __call__(self, theta: np.ndarray) -> tuple[float, np.ndarray]:
        n, C, y, e, prm = self.n, self.C, self.y, self.e, self.prm
        Fd = self.F.shape[1]
        w = _unpack(theta, C, self.design.width, Fd)
        node = self.design.scores(w.node)
        th = _edge_scores(self.F, w.edge)
        g_edge = np.zeros((C, C, Fd))
        if self.pl:
            s = node.copy()
            if self.with_edges and e.shape[0]:
                # P(y_i | y_j for j in N(i)): add theta_e(c, y_j) over the node's edges
                np.add.at(s, e[:, 0], th[np.arange(e.shape[0]), :, y[e[:, 1]]])
                np.add.at(s, e[:, 1], th[np.arange(e.shape[0]), y[e[:, 0]], :])
            lz = _lse(s, axis=1)
            ll = float(np.sum(s[np.arange(n), y] - lz))
            r = self.Y - np.exp(s - lz[:, None])  # d ll / d s
            g_node = self.design.grad(r)
            if self.with_edges and e.shape[0]:
                # d ll / d edge[a, b, f] = sum over directed (i, j): r_i[a] 1[y_j = b] F_e[f]
                ii = np.r_[e[:, 0], e[:, 1]]
                jj = np.r_[e[:, 1], e[:, 0]]
                Fe2 = np.r_[self.F, self.F]
                for lab in range(C):
                    sel = y[jj] == lab
                    if sel.any():
                        g_edge[:, lab, :] = _at_b(r[ii[sel]], Fe2[sel])
        else:  # Bethe likelihood: log Z from the BP beliefs at their fixed point
            b, be, _ = loopy_bp(
                node, e, th, iterations=prm.bp_iterations, damping=prm.bp_damping,
                tol=prm.bp_tol, forest=self.forest,
            )  # fmt: skip
            E = e.shape[0]
            tiny = 1e-300
            u = -np.sum(be * th) - np.sum(b * node)
            h = -np.sum(be * np.log(be + tiny)) + np.sum(
                (self.deg - 1)[:, None] * b * np.log(b + tiny)
            )
            logz = -(u - h)
            data = float(
                np.sum(node[np.arange(n), y]) + np.sum(th[np.arange(E), y[e[:, 0]], y[e[:, 1]]])
            )
            ll = data - logz
            g_node = self.data_node - self.design.grad(b)
            g_edge = self.data_edge - _at_b(be.reshape(E, C * C), self.F).reshape(C, C, Fd)
        g_edge = 0.5 * (g_edge + g_edge.transpose(1, 0, 2))  # the symmetric tie
        var = prm.prior_sigma**2
        loss = -ll + 0.5 * float(theta @ theta) / var
        grad = -np.r_[g_node.reshape(-1), g_edge.reshape(-1)] + theta / var
        return loss / max(n, 1), grad / max(n, 1)


def _objective(
    theta: np.ndarray,
    X: np.ndarray,
    y: np.ndarray,
    e: np.ndarray,
    F: np.ndarray,
    C: int,
    prm: CRFParams,
    with_edges: bool,
) -> tuple[float, np.ndarray]:
    """One evaluation of :class:`_Objective` (the loss and gradient L-BFGS sees)."""
    return _Objective(X, y, e, F, C, prm, with_edges)(theta)


def fit_crf(
    x: np.ndarray,
    y: np.ndarray,
    edges: np.ndarray,
    fe: np.ndarray,
    n_classes: int,
    *,
    params: CRFParams | None = None,
    with_edges: bool = True,
    bins: np.ndarray | None = None,
) -> tuple[CRFWeights, dict[str, Any]]:
    """Fit a pairwise CRF (or, ``with_edges=False``, a logistic regression) by eq 5-10.

    Parameters
    ----------
    x : (n, D) float array
        Node features (standardise them first: the prior is isotropic).
    y : (n,) int array in 0..n_classes-1
        Training labels (no unlabelled nodes: drop them and their edges).
    edges : (E, 2) int array
    fe : (E, F) float array
        Edge features (:func:`edge_features`).
    n_classes : int, >= 2
    params : CRFParams, optional
    with_edges : bool, default True
    bins : (D, b) float array, optional
        Quantile bin edges of ``x`` (:func:`fit_bins`): the node features are then
        ``expand_bins(x, bins)`` (the weights' layout), without building that
        one-hot matrix (:class:`_Design`).

    Returns
    -------
    (CRFWeights, info) with ``info`` = L-BFGS iterations, objective evaluations,
    final loss, success flag.
    """

    prm = params or CRFParams()
    X, e, F = _check(x, edges, fe)
    yy = np.asarray(y)
    C = int(n_classes)
    if C < 2:
        raise ParameterError(f"n_classes={n_classes!r} must be >= 2")
    if yy.shape != (X.shape[0],) or yy.dtype.kind not in "iu":
        raise ShapeError(f"y must be a ({X.shape[0]},) integer array, got {yy.shape} {yy.dtype}")
    if yy.size and (yy.min() < 0 or yy.max() >= C):
        raise ShapeError(f"labels must lie in 0..{C - 1}, got {yy.min()}..{yy.max()}")
    if X.shape[0] == 0:
        raise ShapeError("fit_crf needs at least one labelled node")
    yy = yy.astype(np.int64)
    obj = _Objective(X, yy, e, F, C, prm, with_edges, bins)
    res = minimize(
        obj,
        np.zeros(obj.size()),
        jac=True,
        method="L-BFGS-B",
        options={"maxiter": prm.max_iter},
    )
    w = _unpack(res.x, C, obj.design.width, obj.F.shape[1])
    return w, {
        "iterations": int(res.nit),
        "evaluations": int(res.nfev),
        "loss": float(res.fun),
        "success": bool(res.success),
    }


# ------------------------------------------------------------ node features
def fit_bins(z: np.ndarray, n_bins: int) -> np.ndarray:
    """Quantile bin edges of each feature column for :func:`expand_bins`.

    Returns a (D, n_bins - 1) float64 array, rows padded with +inf where a
    column has fewer distinct quantiles; (D, 0) for ``n_bins < 2``.
    """
    Z = np.asarray(z, dtype=np.float64)
    if Z.ndim != 2:
        raise ShapeError(f"features must be 2-D (n, D), got {Z.shape}")
    if int(n_bins) != n_bins or not 0 <= n_bins <= 64:
        raise ParameterError(f"n_bins={n_bins!r} must be an integer in 0..64")
    D = Z.shape[1]
    if n_bins < 2 or Z.shape[0] == 0:
        return np.zeros((D, 0))
    qs = np.quantile(Z, np.linspace(0, 1, n_bins + 1)[1:-1], axis=0).T  # (D, n_bins - 1)
    out = np.full_like(qs, np.inf)
    for d in range(D):
        u = np.unique(qs[d])
        out[d, : u.size] = u
    return out


def expand_bins(z: np.ndarray, bins: np.ndarray) -> np.ndarray:
    """Node features ``[z, one-hot(bin of z_d) for each d]``: a piecewise-constant
    term per feature on top of the linear one, so that the logistic regression
    of the node potentials (eq 5-9) can fit non-monotone class profiles (a
    height band, a planarity window). ``bins`` from :func:`fit_bins`; with no
    bins, ``z`` itself."""
    Z = np.asarray(z, dtype=np.float64)
    B = np.asarray(bins, dtype=np.float64)
    if B.ndim != 2 or B.shape[0] != Z.shape[1]:
        raise ShapeError(f"bins must have shape ({Z.shape[1]}, b), got {B.shape}")
    nb = B.shape[1]
    if nb == 0:
        return Z
    n, D = Z.shape
    out = np.zeros((n, D + D * (nb + 1)))
    out[:, :D] = Z
    rows = np.arange(n)
    for d in range(D):
        idx = np.searchsorted(B[d], Z[:, d], side="right")
        out[rows, D + d * (nb + 1) + idx] = 1.0
    return out


def standardise(
    x: np.ndarray,
    mean: np.ndarray,
    std: np.ndarray,
    bounds: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """(x - mean) / std, finite (features the training never saw vary become 0).

    With ``bounds`` (:func:`fit_bounds`), each feature is first clipped to the
    range it had in training: the linear term of the node potentials (eq 5-9)
    and the edge features then never extrapolate beyond what the training
    data showed (a facade twice as tall as any in training would otherwise
    take its height's weight twice over: the wires' side of it).
    """
    xx = np.asarray(x, dtype=np.float64)
    if bounds is not None:
        xx = np.clip(xx, bounds[0], bounds[1])
    z = (xx - mean) / std
    return np.where(np.isfinite(z), z, 0.0)


def fit_bounds(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-feature minimum and maximum of the training features ``x`` (n, D), for
    :func:`standardise`; (-inf, +inf) for a feature when ``x`` has no rows."""
    X = np.asarray(x, dtype=np.float64)
    if X.ndim != 2:
        raise ShapeError(f"features must be 2-D (n, D), got {X.shape}")
    if X.shape[0] == 0:
        return np.full(X.shape[1], -np.inf), np.full(X.shape[1], np.inf)
    return X.min(axis=0), X.max(axis=0)


def fit_standardiser(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    X = np.asarray(x, dtype=np.float64)
    mean = X.mean(axis=0) if X.shape[0] else np.zeros(X.shape[1])
    std = X.std(axis=0) if X.shape[0] else np.ones(X.shape[1])
    return mean, np.where(std > 1e-12, std, 1.0)
