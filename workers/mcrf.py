"""Pairwise CRFs of the multi-scale CRF (thesis ch. 5, eqs 5-6 .. 5-12).

Each of the thesis's two models, the local one P_l (a super-voxel's mid-point
and m points drawn inside it, joined by local edges) and the regional one P_r
(super-voxels joined to their l nearest super-voxels), is a pairwise CRF

    P(c | x) = 1/Z prod_i phi(c_i, x_i) prod_(i,j) psi(c_i, c_j, x_i, x_j)

with node potentials phi = exp(w_c . [x_i, 1]), a multinomial logistic
regression (eq 5-9), and edge potentials psi = exp(lambda_(c_i, c_j) . f_ij)
(eqs 5-7, 5-8), one weight vector per label pair (symmetric), where
f_ij = [1, |x_i - x_j|] is the edge's feature-difference vector. The combined
model is P(c | x, s) = P_l(c | x) P_r(c | s) (eq 5-6); a point in several
super-voxels takes argmax_c prod_v P_v(c) (eq 5-12, :func:`point_labels`).
A super-voxel's P_l is its mid-point's local marginal or, beyond the thesis,
the geometric mean over all its local nodes (:func:`local_term`).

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
from dataclasses import asdict, dataclass, fields
from typing import Any

import numba
import numpy as np
from scipy.spatial import cKDTree

from .errors import ParameterError, ShapeError

__all__ = [
    "CRFParams",
    "CRFWeights",
    "crf_marginals",
    "edge_features",
    "fit_bounds",
    "fit_crf",
    "knn_edges",
    "local_term",
    "loopy_bp",
    "point_labels",
]


@dataclass(frozen=True)
class CRFParams:
    """Training and inference settings of a pairwise CRF.

    prior_sigma : float, > 0, default 1.0
        Standard deviation of the Gaussian prior on every weight (eq 5-10).
    training : {"pl", "bp"}, default "pl"
        Pseudo-likelihood or the BP (Bethe) likelihood (module notes).
    max_iter : int, 1..10000, default 300
        L-BFGS iterations.
    bp_iterations : int, 1..1000, default 30
        Loopy BP sweeps (all messages at once).
    bp_damping : float, [0, 1), default 0.5
        Share of the old message kept at each sweep (log domain).
    bp_tol : float, > 0, default 1e-4
        BP stops when no message changes by more than this (log units).
    """

    prior_sigma: float = 1.0
    training: str = "pl"
    max_iter: int = 300
    bp_iterations: int = 30
    bp_damping: float = 0.5
    bp_tol: float = 1e-4

    def __post_init__(self) -> None:
        if not (np.isfinite(self.prior_sigma) and self.prior_sigma > 0):
            raise ParameterError(f"prior_sigma={self.prior_sigma!r} must be > 0")
        if self.training not in ("pl", "bp"):
            raise ParameterError(f"training={self.training!r}; valid: 'pl' or 'bp'")
        for name, lo, hi in (("max_iter", 1, 10000), ("bp_iterations", 1, 1000)):
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v or not lo <= v <= hi:
                raise ParameterError(f"{name}={v!r} must be an integer in {lo}..{hi}")
        if not (0 <= self.bp_damping < 1):
            raise ParameterError(f"bp_damping={self.bp_damping!r} must be in [0, 1)")
        if not (np.isfinite(self.bp_tol) and self.bp_tol > 0):
            raise ParameterError(f"bp_tol={self.bp_tol!r} must be > 0")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CRFParams:
        unknown = set(d) - {f.name for f in fields(cls)}
        if unknown:
            raise ParameterError(f"unknown CRFParams keys {sorted(unknown)}")
        return cls(**d)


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
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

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
    if E and _is_forest(n, e):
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
) -> np.ndarray:
    """Node marginals (n, C) of the CRF by loopy BP (softmax when there are no edges).

    With ``bins`` (:func:`fit_bins`), ``x`` are the plain features and ``w`` the
    weights of ``expand_bins(x, bins)``: the node scores are then gathered from
    the bins' weights instead of multiplying the (n, D (b + 2)) one-hot matrix
    (the same scores, 20x less memory and time at inference).
    """
    prm = params or CRFParams()
    X, e, F = _check(x, edges, fe)
    if bins is not None and np.asarray(bins).shape[1] > 0:
        node = _binned_scores(w, X, np.asarray(bins, dtype=np.float64))
        th = _scores(w, np.zeros((0, w.node.shape[1] - 1)), F)[1]
    else:
        node, th = _scores(w, X, F)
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
    n, D = X.shape
    D1 = D + 1
    Fd = F.shape[1] if with_edges else 0
    w = _unpack(theta, C, D1, Fd)
    X1 = np.c_[X, np.ones(n)]
    node, th = _scores(w, X, F if with_edges else F[:, :0])
    Y = np.eye(C)[y]
    g_node = np.zeros((C, D1))
    g_edge = np.zeros((C, C, Fd))
    if not with_edges or e.shape[0] == 0 or prm.training == "pl":
        s = node.copy()
        if with_edges and e.shape[0]:
            # P(y_i | y_j for j in N(i)): add theta_e(c, y_j) over the node's edges
            np.add.at(s, e[:, 0], th[np.arange(e.shape[0]), :, y[e[:, 1]]])
            np.add.at(s, e[:, 1], th[np.arange(e.shape[0]), y[e[:, 0]], :])
        lz = _lse(s, axis=1)
        ll = float(np.sum(s[np.arange(n), y] - lz))
        r = Y - np.exp(s - lz[:, None])  # d ll / d s
        g_node = r.T @ X1
        if with_edges and e.shape[0]:
            # d ll / d edge[a, b, f] = sum over directed (i, j): r_i[a] 1[y_j = b] F_e[f]
            ii = np.r_[e[:, 0], e[:, 1]]
            jj = np.r_[e[:, 1], e[:, 0]]
            Fe2 = np.r_[F, F]
            for lab in range(C):
                sel = y[jj] == lab
                if sel.any():
                    g_edge[:, lab, :] = r[ii[sel]].T @ Fe2[sel]
    else:  # Bethe likelihood: log Z from the BP beliefs at their fixed point
        b, be, _ = loopy_bp(
            node, e, th, iterations=prm.bp_iterations, damping=prm.bp_damping, tol=prm.bp_tol
        )
        E = e.shape[0]
        deg = np.bincount(e.reshape(-1), minlength=n)
        tiny = 1e-300
        u = -np.sum(be * th) - np.sum(b * node)
        h = -np.sum(be * np.log(be + tiny)) + np.sum((deg - 1)[:, None] * b * np.log(b + tiny))
        logz = -(u - h)
        data = float(
            np.sum(node[np.arange(n), y]) + np.sum(th[np.arange(E), y[e[:, 0]], y[e[:, 1]]])
        )
        ll = data - logz
        g_node = (Y - b).T @ X1
        emp = np.zeros((E, C, C))
        emp[np.arange(E), y[e[:, 0]], y[e[:, 1]]] = 1.0
        g_edge = np.einsum("eab,ef->abf", emp - be, F)
    g_edge = 0.5 * (g_edge + g_edge.transpose(1, 0, 2))  # the symmetric tie
    var = prm.prior_sigma**2
    loss = -ll + 0.5 * float(theta @ theta) / var
    grad = -np.r_[g_node.reshape(-1), g_edge.reshape(-1)] + theta / var
    return loss / max(n, 1), grad / max(n, 1)


def fit_crf(
    x: np.ndarray,
    y: np.ndarray,
    edges: np.ndarray,
    fe: np.ndarray,
    n_classes: int,
    *,
    params: CRFParams | None = None,
    with_edges: bool = True,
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

    Returns
    -------
    (CRFWeights, info) with ``info`` = L-BFGS iterations, final loss, success flag.
    """
    from scipy.optimize import minimize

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
    D1 = X.shape[1] + 1
    Fd = F.shape[1] if with_edges else 0
    theta0 = np.zeros(C * D1 + C * C * Fd)
    res = minimize(
        _objective,
        theta0,
        args=(X, yy, e, F, C, prm, with_edges),
        jac=True,
        method="L-BFGS-B",
        options={"maxiter": prm.max_iter},
    )
    w = _unpack(res.x, C, D1, Fd)
    return w, {"iterations": int(res.nit), "loss": float(res.fun), "success": bool(res.success)}


# ----------------------------------------------------------------- points
def _group_product(
    logp: np.ndarray, rows: np.ndarray, groups: np.ndarray, n_groups: int
) -> np.ndarray:
    """Per group g: prod over the entries e with groups[e] == g of P[rows[e]], normalised
    over the classes; ``logp`` = log P (r, C). Uniform for a group with no entry.

    One ``bincount`` per class (``np.add.at`` on 2-D rows is many times slower).
    """
    acc = np.empty((n_groups, logp.shape[1]))
    for c in range(logp.shape[1]):
        acc[:, c] = np.bincount(groups, weights=logp[rows, c], minlength=n_groups)
    acc -= acc.max(axis=1, keepdims=True)
    prob = np.exp(acc)
    prob /= prob.sum(axis=1, keepdims=True)
    return prob


def point_labels(
    marginals: np.ndarray, indptr: np.ndarray, members: np.ndarray, n_points: int
) -> tuple[np.ndarray, np.ndarray]:
    """Eq 5-12: each point's argmax_c prod_v P_v(c) over the super-voxels v holding it.

    Parameters
    ----------
    marginals : (m, C) float array
        Class marginals of the m super-voxels.
    indptr, members : CSR membership (super-voxel s holds members[indptr[s]:indptr[s+1]])
    n_points : int

    Returns
    -------
    label : (n_points,) int64
        Class index; -1 for points in no super-voxel.
    confidence : (n_points,) float32
        The normalised product at the chosen class (0 for points in none).
    """
    P = np.asarray(marginals, dtype=np.float64)
    m = P.shape[0]
    mb = np.asarray(members, dtype=np.int64)
    owner = np.repeat(np.arange(m), np.diff(indptr))
    has = np.bincount(mb, minlength=n_points) > 0
    prob = _group_product(np.log(np.clip(P, 1e-300, None)), owner, mb, n_points)
    label = np.where(has, prob.argmax(axis=1), -1).astype(np.int64)
    conf = np.where(has, prob.max(axis=1), 0.0).astype(np.float32)
    return label, conf


# ------------------------------------------------------------- multi-scale
MODELS = ("mcrf", "local", "regional", "lr", "point")
LOCAL_TERMS = ("mid", "mean")


@dataclass(frozen=True)
class MCRFParams:
    """The multi-scale CRF (eq 5-6) and its baselines.

    model : {"mcrf", "local", "regional", "lr", "point"}, default "mcrf"
        ``mcrf`` = P_l x P_r; ``local`` = the local CRF alone (no regional
        edges); ``regional`` = the regional CRF alone; ``lr`` = logistic
        regression on the super-voxel features (node potentials only);
        ``point`` = the thesis's point-level CRF baseline without super-voxels
        (every point a node with its own k-NN region features, edges to its
        ``neighbours`` nearest points).
    neighbours : int, 0..32, default 4
        Regional edges: each super-voxel to its l nearest super-voxels (the
        thesis's l = 4).
    m : int, 0..64, default 4
        Local edges: the mid-point (seed) to m points drawn at random inside the
        super-voxel (thesis: 4).
    scales : tuple of int, each 3..256, default (10, 30, 80)
        k of the multi-scale eigen-features added to every node
        (:func:`workers.features.context_features`); () = none.
    column_cells : tuple of float, metres > 0, default (0.5, 1.5)
        Cell sizes of the vertical-column features; () = none.
    bins : int, 0 or 2..64, default 8
        Quantile bins per feature in the node potentials (:func:`expand_bins`);
        0 = the linear model of eq 5-9 alone.
    crf : CRFParams
    slab_cells : tuple of float, metres > 0, default ()
        Cell sizes of the slab features (:func:`workers.features.slab_features`:
        the z spread of the points of the point's column cell within a height
        of it, and their share off its level); () = none.
    slab_heights : tuple of float, metres > 0, default (1.0,)
        Half-heights of the slabs (one feature pair per cell and height).
    spin_scales : tuple of int, each 3..256, default ()
        k of the spin-image features (thesis ch. 5's feature list; the folded
        spin image of a node's k-NN region, :func:`workers.features.context_features`);
        () = none.
    local_term : {"mid", "mean"}, default "mid"
        How the local CRF gives a super-voxel's P_l (:func:`local_term`): the
        mid-point's marginal (the thesis) or the geometric mean over its m + 1
        local nodes.
    m_inference : int, 0..64, default 0
        Points drawn per super-voxel for the local CRF at inference; 0 = ``m``.
        The local edge potentials do not depend on how many points hang off a
        mid-point, so more drawn points give ``local_term = "mean"`` more votes
        without changing training.
    """

    model: str = "mcrf"
    neighbours: int = 4
    m: int = 4
    scales: tuple[int, ...] = (10, 30, 80)
    column_cells: tuple[float, ...] = (0.5, 1.5)
    bins: int = 8
    crf: CRFParams = CRFParams()
    slab_cells: tuple[float, ...] = ()
    slab_heights: tuple[float, ...] = (1.0,)
    spin_scales: tuple[int, ...] = ()
    local_term: str = "mid"
    m_inference: int = 0

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise ParameterError(f"model={self.model!r}; valid: {list(MODELS)}")
        if self.local_term not in LOCAL_TERMS:
            raise ParameterError(f"local_term={self.local_term!r}; valid: {list(LOCAL_TERMS)}")
        for name, hi in (("neighbours", 32), ("m", 64), ("bins", 64), ("m_inference", 64)):
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v or not 0 <= v <= hi:
                raise ParameterError(f"{name}={v!r} must be an integer in 0..{hi}")
        if self.bins == 1:
            raise ParameterError("bins=1 is not valid: 0 (no bins) or 2..64")
        object.__setattr__(self, "scales", tuple(self.scales))
        object.__setattr__(self, "column_cells", tuple(self.column_cells))
        object.__setattr__(self, "slab_cells", tuple(self.slab_cells))
        object.__setattr__(self, "slab_heights", tuple(self.slab_heights))
        object.__setattr__(self, "spin_scales", tuple(self.spin_scales))
        for name in ("scales", "spin_scales"):
            for k in getattr(self, name):
                if isinstance(k, bool) or int(k) != k or not 3 <= k <= 256:
                    raise ParameterError(f"{name}: {k!r} must be an integer in 3..256")
        for name in ("column_cells", "slab_cells", "slab_heights"):
            for c in getattr(self, name):
                if isinstance(c, bool) or not (np.isfinite(c) and c > 0):
                    raise ParameterError(f"{name}: {c!r} must be a number of metres > 0")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["crf"] = self.crf.to_dict()
        d["scales"] = list(self.scales)
        d["spin_scales"] = list(self.spin_scales)
        d["column_cells"] = list(self.column_cells)
        for k in ("slab_cells", "slab_heights"):
            d[k] = list(getattr(self, k))
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> MCRFParams:
        d = dict(d)
        unknown = set(d) - {f.name for f in fields(cls)}
        if unknown:
            raise ParameterError(f"unknown MCRFParams keys {sorted(unknown)}")
        if "crf" in d and not isinstance(d["crf"], CRFParams):
            d["crf"] = CRFParams.from_dict(dict(d["crf"]))
        return cls(**d)


@dataclass(frozen=True)
class LocalGraph:
    """The local model's graph (thesis 5.3): per super-voxel its mid-point and m points.

    Attributes
    ----------
    points : (q,) int64
        The point behind each local node.
    supervoxel : (q,) int64
        The super-voxel of each node.
    mid : (m_sv,) int64
        The node of each super-voxel's mid-point (its seed).
    edges : (E, 2) int64
        Mid-point node to each drawn node of the same super-voxel.
    """

    points: np.ndarray
    supervoxel: np.ndarray
    mid: np.ndarray
    edges: np.ndarray


def local_graph(
    seeds: np.ndarray,
    indptr: np.ndarray,
    members: np.ndarray,
    m: int,
    rng: np.random.Generator,
) -> LocalGraph:
    """Draw m members (not the seed, without replacement) of every super-voxel."""
    seeds = np.asarray(seeds, dtype=np.int64)
    ip = np.asarray(indptr, dtype=np.int64)
    mb = np.asarray(members, dtype=np.int64)
    n_sv = seeds.size
    counts = np.diff(ip)
    owner = np.repeat(np.arange(n_sv), counts)
    others = mb != seeds[owner]
    key = rng.random(mb.size)
    key[~others] = 2.0  # the seed never drawn
    order = np.lexsort((key, owner))
    rank = np.empty(mb.size, dtype=np.int64)
    rank[order] = np.arange(mb.size) - np.repeat(ip[:-1], counts)[order]
    take = others & (rank < m)
    d_sv, d_pt = owner[take], mb[take]
    o = np.argsort(d_sv, kind="stable")
    d_sv, d_pt = d_sv[o], d_pt[o]
    points = np.r_[seeds, d_pt]
    sv_of = np.r_[np.arange(n_sv), d_sv]
    mid = np.arange(n_sv, dtype=np.int64)
    edges = np.c_[d_sv, n_sv + np.arange(d_pt.size)].astype(np.int64)
    return LocalGraph(points.astype(np.int64), sv_of.astype(np.int64), mid, edges)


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


def local_term(
    node_marginals: np.ndarray,
    supervoxel: np.ndarray,
    mid: np.ndarray,
    n_supervoxels: int,
    how: str = "mid",
) -> np.ndarray:
    """P_l(c | x) of each super-voxel (eq 5-6) from the local CRF's node marginals.

    Parameters
    ----------
    node_marginals : (q, C) float array
        Marginals of the local graph's nodes (each super-voxel's mid-point and
        its m drawn points, :func:`local_graph`).
    supervoxel : (q,) int array
        The super-voxel of each node, in 0..n_supervoxels - 1.
    mid : (n_supervoxels,) int array
        The node of each super-voxel's mid-point.
    n_supervoxels : int
    how : {"mid", "mean"}, default "mid"
        ``"mid"``: the mid-point's marginal (its messages carry the m points'
        evidence); ``"mean"``: the normalised geometric mean of the marginals
        of all the super-voxel's local nodes, i.e. the m + 1 nodes vote with
        equal weight, so one mid-point on a class border does not decide the
        super-voxel (beyond the thesis; ``benchmarks/README.md``).

    Returns
    -------
    (n_supervoxels, C) float64, rows sum to 1.
    """
    P = np.asarray(node_marginals, dtype=np.float64)
    sv = np.asarray(supervoxel, dtype=np.int64)
    md = np.asarray(mid, dtype=np.int64)
    if how not in LOCAL_TERMS:
        raise ParameterError(f"local term {how!r}; valid: {list(LOCAL_TERMS)}")
    if P.ndim != 2 or sv.shape != (P.shape[0],) or md.shape != (n_supervoxels,):
        raise ShapeError(
            f"node marginals {P.shape}, supervoxel {sv.shape} and mid {md.shape} do not fit "
            f"{n_supervoxels} super-voxels"
        )
    if how == "mid":
        return P[md]
    if sv.size and (sv.min() < 0 or sv.max() >= n_supervoxels):
        raise ShapeError(f"supervoxel indices must lie in 0..{n_supervoxels - 1}")
    cnt = np.bincount(sv, minlength=n_supervoxels)
    if n_supervoxels and cnt.min() == 0:
        raise ShapeError(f"super-voxel {int(np.argmin(cnt))} has no local node")
    L = np.log(np.clip(P, 1e-300, None)) / np.maximum(cnt, 1)[sv, None]  # 1/count powers
    return _group_product(L, np.arange(sv.size), sv, n_supervoxels)


def combine(p_local: np.ndarray | None, p_regional: np.ndarray | None) -> np.ndarray:
    """Eq 5-6: P(c | x, s) proportional to P_l(c | x) P_r(c | s), per super-voxel."""
    if p_local is None and p_regional is None:
        raise ParameterError("combine needs at least one of the two models")
    if p_local is None:
        assert p_regional is not None
        return p_regional
    if p_regional is None:
        return p_local
    p = np.clip(p_local, 1e-300, None) * np.clip(p_regional, 1e-300, None)
    return p / p.sum(axis=1, keepdims=True)
