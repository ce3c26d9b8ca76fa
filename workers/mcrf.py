"""The multi-scale CRF over super-voxels (thesis ch. 5, eqs 5-6, 5-12).

The thesis's two models are pairwise CRFs (:mod:`workers.crf`, eqs 5-7 ..
5-11): the local one P_l (a super-voxel's mid-point and m points drawn inside
it, joined by local edges, :func:`local_graph`) and the regional one P_r
(super-voxels joined to their l nearest super-voxels). The combined model is
P(c | x, s) = P_l(c | x) P_r(c | s) (eq 5-6, :func:`combine`); a point in
several super-voxels takes argmax_c prod_v P_v(c) (eq 5-12,
:func:`point_labels`). A super-voxel's P_l is its mid-point's local marginal
or, beyond the thesis, the geometric mean over all its local nodes
(:func:`local_term`).

Each sub-model (:class:`SubModel`: the regional CRF, its logistic regression
without edges, the local CRF and the point-level CRF baseline of thesis 5.5)
is a CRF with its feature standardisation, quantile bins and training ranges;
:func:`fit_mcrf` fits them all (eq 5-10) from the blocks' training graphs
(:mod:`workers.mcrf_inputs`) and :func:`classify_supervoxels` /
:func:`classify_points` classify a block's points with them (eqs 5-6, 5-11,
5-12). ``MCRFParams.model`` picks the sub-models used at inference, so the
baselines need no other training.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from .crf import (
    CRFParams,
    CRFWeights,
    crf_marginals,
    edge_features,
    fit_bins,
    fit_bounds,
    fit_crf,
    fit_standardiser,
    standardise,
)
from .errors import ParameterError, ShapeError
from .params import Params, choice, integer, list_of, nested, number, param
from .refine import RefineParams

if TYPE_CHECKING:
    from .mcrf_inputs import BlockInputs
    from .supervoxels import Supervoxels

__all__ = [
    "LOCAL_TERMS",
    "MODELS",
    "SUBMODELS",
    "FitMap",
    "FitTask",
    "LocalGraph",
    "MCRFModels",
    "MCRFParams",
    "SubModel",
    "classify_points",
    "classify_supervoxels",
    "combine",
    "fit_mcrf",
    "fit_sequential",
    "fit_submodel",
    "fit_task",
    "fit_tasks",
    "inference_params",
    "local_graph",
    "local_term",
    "point_labels",
    "stack_graphs",
    "submodel_marginals",
    "subsample_stars",
    "supervoxel_marginals",
    "training_sets",
]

MODELS = ("mcrf", "local", "regional", "lr", "point")
LOCAL_TERMS = ("mid", "mean")

_K = list_of(integer(3, 256))  # k of a multi-scale feature
_METRES = list_of(number(0, lo_open=True))  # cell sizes, heights


def mcrf_crf_params() -> CRFParams:
    """The mCRF's CRF settings: the BP (Bethe) likelihood, 60 L-BFGS iterations and 15
    BP sweeps. The pseudo-likelihood (the generic CRF's default) over-smooths at
    inference here: 0.964 against 0.998 super-voxel accuracy on the synthetic block."""
    return CRFParams(training="bp", max_iter=60, bp_iterations=15)


@dataclass(frozen=True)
class MCRFParams(Params):
    """The multi-scale CRF (eq 5-6) and its baselines (each field's declaration gives
    its unit and range).

    ``model``: ``mcrf`` = P_l x P_r; ``local`` = the local CRF alone (no
    regional edges); ``regional`` = the regional CRF alone; ``lr`` = logistic
    regression on the super-voxel features (node potentials only); ``point`` =
    the thesis's point-level CRF baseline without super-voxels (every point a
    node with its own k-NN region features, edges to its ``neighbours``
    nearest points). ``refinement``: the point-level refinement of doubtful
    super-voxels (:mod:`workers.refine`, beyond the thesis).
    """

    SECTION: ClassVar[str] = "mcrf"
    model: str = param(
        "mcrf", choice(*MODELS), source="eq 5-6, 5.5", inference=True,
        doc='Inference model: "mcrf" = P_l x P_r, "local" (no regional edges), "regional" '
        '(no local edges), "lr" (logistic regression, node potentials only) or "point" '
        "(the point-level CRF without super-voxels, thesis 5.5).",
    )  # fmt: skip
    neighbours: int = param(
        4, integer(0, 32), unit="super-voxels", source="eqs 5-7, 5-8",
        doc="Regional edges: each super-voxel to its l nearest super-voxels (the thesis's "
        "l = 4); the point-level CRF's edges per point.",
    )  # fmt: skip
    m: int = param(
        4, integer(0, 64), unit="points", source="5.3, eqs 5-7, 5-8",
        doc="Local edges: the mid-point (seed) to m points drawn at random inside the "
        "super-voxel (the thesis's m = 4), in training.",
    )  # fmt: skip
    scales: tuple[int, ...] = param(
        (10, 30, 80), _K, unit="points", source="3.2 (at three scales: beyond the thesis)",
        doc="k of the multi-scale eigen-features added to every node "
        "(:func:`workers.features.context_features`); () = none.",
    )  # fmt: skip
    column_cells: tuple[float, ...] = param(
        (0.5, 1.5), _METRES, unit="metres", source="beyond the thesis",
        doc="Cell sizes of the vertical-column features (z range, depth below the column's "
        "top, height above its bottom); () = none.",
    )  # fmt: skip
    bins: int = param(
        8, integer(0, 64), source="eq 5-9 (the bins: beyond the thesis)",
        doc="Quantile bins per feature in the node potentials (:func:`workers.crf.expand_bins`, "
        "a piecewise term on top of eq 5-9's linear one); 0 = linear only, 1 is not valid.",
    )  # fmt: skip
    crf: CRFParams = nested(mcrf_crf_params)
    slab_cells: tuple[float, ...] = param(
        (), _METRES, unit="metres", source="beyond the thesis",
        doc="Cell sizes of the slab features (:func:`workers.features.slab_features`: the z "
        "spread of the points of the node's column cell within a height of it, and their "
        "share off its level); () = none.",
    )  # fmt: skip
    slab_heights: tuple[float, ...] = param(
        (1.0,), _METRES, unit="metres", source="beyond the thesis",
        doc="Half-heights of the slabs (one feature pair per cell and height).",
    )  # fmt: skip
    spin_scales: tuple[int, ...] = param(
        (10,), _K, unit="points", source="ch. 5 feature list (Johnson & Hebert 1999)",
        doc="k of the spin-image features (the folded spin image of a node's k-NN region, "
        ":func:`workers.features.context_features`); () = none. k = 10 was chosen on the "
        "Oakland validation block.",
    )  # fmt: skip
    cylinder_scales: tuple[int, ...] = param(
        (), _K, unit="points", source="beyond the thesis (issue 18: thin structures)",
        doc="k of the vertical-cylinder features (:func:`workers.cylinders.cylinder_features`: "
        "log radius, relative residual and arc share of a circle fitted to the plan of the "
        "node's k-NN region); () = none. Off by default: on the Oakland validation block "
        "(mCRF + refinement, trained on part3_an) k = 10 lowered OA 0.977 -> 0.967 and mIoU "
        "0.791 -> 0.748, while on the simulator's validation seeds "
        "201-203 (a per-point boosted probe, geometry only) it raised mIoU 0.923 -> 0.933 and "
        "trunk IoU 0.690 -> 0.734; the real block decides. The packaged simulator models "
        "(default, geometry) were trained with k = 10 and carry it in their files. A model "
        "file written without this key has none.",
    )  # fmt: skip
    local_term: str = param(
        "mean", choice(*LOCAL_TERMS), source="eq 5-6", inference=True,
        doc='How the local CRF gives a super-voxel\'s P_l (:func:`local_term`): "mid" = the '
        'mid-point\'s marginal (the thesis), "mean" = the geometric mean over its local nodes.',
    )  # fmt: skip
    train_ratio: float = param(
        0.0, number(0), unit="nodes per super-voxel", source="eq 5-10 (subsampling: beyond the thesis)",
        doc="Training: the local and point-level CRFs train on at most this many labelled nodes "
        "per labelled super-voxel (their full sets have about m + 1 = 5): a larger set keeps a "
        "random share of its star graphs (a super-voxel's mid-point with its drawn points, a "
        "seed with its nearest points), the same share of each class's stars, every class kept "
        "(workers.mcrf.subsample_stars); 0 = all. The regional graph is never subsampled.",
    )  # fmt: skip
    m_inference: int = param(
        8, integer(0, 64), unit="points", source="beyond the thesis", inference=True,
        doc="Points drawn per super-voxel for the local CRF at inference; 0 = m. The local "
        "edge potentials do not depend on how many points hang off a mid-point, so more "
        'drawn points give local_term = "mean" more votes without changing training.',
    )  # fmt: skip
    refinement: RefineParams = nested(RefineParams)

    def _check(self) -> None:
        if not isinstance(self.crf, CRFParams):
            raise self.invalid("crf", "is not valid; valid: a table of CRF settings")
        if not isinstance(self.refinement, RefineParams):
            raise self.invalid("refinement", "is not valid; valid: a table of refine settings")
        if self.bins == 1:
            raise self.invalid("bins", "is out of range; valid: 0 (no bins) or 2..64")


def inference_params(params: MCRFParams) -> MCRFParams:
    """``params`` with the local graph of inference: ``m = m_inference`` when that is set.

    Parameters
    ----------
    params : MCRFParams

    Returns
    -------
    MCRFParams
    """
    if params.m_inference:
        return dataclasses.replace(params, m=params.m_inference)
    return params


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


# ------------------------------------------------------------- sub-models
@dataclass(frozen=True)
class SubModel:
    """One CRF (or logistic regression) with its feature standardisation and bins.

    Attributes
    ----------
    weights : CRFWeights
    mean, std : (D,) float64
        Feature standardisation (:func:`workers.crf.fit_standardiser`).
    bins : (D, b) float64
        Quantile bin edges of the standardised features (b = 0: none).
    bounds : tuple of two (D,) float64, or None
        The training range of each feature; inputs are clipped to it
        (:func:`workers.crf.standardise`). None: no clipping (model files
        written before it was kept).
    """

    weights: CRFWeights
    mean: np.ndarray
    std: np.ndarray
    bins: np.ndarray
    bounds: tuple[np.ndarray, np.ndarray] | None = None


@dataclass(frozen=True)
class MCRFModels:
    """The sub-models of the multi-scale CRF.

    Attributes
    ----------
    regional : SubModel
        The regional CRF P_r over super-voxels.
    regional_lr : SubModel
        Its logistic regression without edges (``model = "lr"``).
    local : SubModel
        The local CRF P_l over mid-points and their drawn points.
    point : SubModel or None
        The point-level CRF baseline (thesis 5.5); None when not trained.
    """

    regional: SubModel
    regional_lr: SubModel
    local: SubModel
    point: SubModel | None = None


def fit_submodel(
    x: np.ndarray,
    y: np.ndarray,
    edges: np.ndarray,
    n_classes: int,
    params: MCRFParams,
    *,
    with_edges: bool = True,
) -> SubModel:
    """Standardise, bin and fit one CRF (eq 5-10) on labelled nodes.

    Parameters
    ----------
    x : (n, D) float array
        Node features.
    y : (n,) int array in 0..n_classes - 1
    edges : (E, 2) int array
    n_classes : int
    params : MCRFParams
        ``bins`` and ``crf`` apply.
    with_edges : bool, default True
        False: a logistic regression (no edge weights).

    Returns
    -------
    SubModel
    """
    mean, std = fit_standardiser(x)
    z = standardise(x, mean, std)
    bins = fit_bins(z, params.bins)
    # the node features are expand_bins(z, bins), without building the one-hot matrix
    w, _ = fit_crf(
        z, y, edges, edge_features(z, edges), n_classes, params=params.crf,
        with_edges=with_edges, bins=bins,
    )  # fmt: skip
    return SubModel(w, mean, std, bins, fit_bounds(x))


def submodel_marginals(
    sm: SubModel, x: np.ndarray, edges: np.ndarray, crf: CRFParams
) -> np.ndarray:
    """Node marginals (n, C) of ``sm`` on the features ``x`` (eq 5-11).

    Parameters
    ----------
    sm : SubModel
    x : (n, D) float array
    edges : (E, 2) int array
        Ignored when ``sm`` has no edge weights.
    crf : CRFParams
        The BP settings.

    Returns
    -------
    (n, C) float64, rows sum to 1.
    """
    z = standardise(x, sm.mean, sm.std, sm.bounds)
    if sm.weights.edge.shape[2] == 0:
        edges = edges[:0]
    # node potentials on the binned features, edge features on the standardised ones
    return crf_marginals(sm.weights, z, edges, edge_features(z, edges), crf, bins=sm.bins)


# --------------------------------------------------------------- training
Graph = tuple[np.ndarray, np.ndarray, np.ndarray]  # (x, y, edges) of one block


def stack_graphs(parts: list[Graph]) -> Graph:
    """Concatenate the (x, y, edges) of blocks; keep the labelled nodes (y >= 0) and the
    edges between them.

    Parameters
    ----------
    parts : list of (x (n, D), y (n,), edges (E, 2))
        Edges index their block's nodes.

    Returns
    -------
    x : (q, D) float64
    y : (q,) int64
    edges : (e, 2) int64, into the q kept nodes
    """
    xs, ys, es = [], [], []
    off = 0
    for x, y, e in parts:
        xs.append(x)
        ys.append(y)
        es.append(e + off)
        off += x.shape[0]
    x = np.concatenate(xs) if xs else np.zeros((0, 0), np.float32)
    y = np.concatenate(ys).astype(np.int64) if ys else np.zeros(0, np.int64)
    e = np.concatenate(es) if es else np.zeros((0, 2), np.int64)
    keep = y >= 0
    new = np.cumsum(keep) - 1
    e = e[keep[e[:, 0]] & keep[e[:, 1]]] if e.size else e.reshape(0, 2)
    return x[keep].astype(np.float64), y[keep], new[e]


@dataclass(frozen=True)
class FitTask:
    """One sub-model's fit (eq 5-10): which sub-model, on which stacked training set.

    Attributes
    ----------
    name : {"regional", "regional_lr", "local", "point"}
        The :class:`MCRFModels` field it fills.
    graph : {"region", "local", "point"}
        The training set (:func:`training_sets`).
    with_edges : bool
        False: a logistic regression.
    """

    name: str
    graph: str
    with_edges: bool


SUBMODELS = (
    FitTask("regional", "region", True),
    FitTask("regional_lr", "region", False),
    FitTask("local", "local", True),
    FitTask("point", "point", True),
)

#: Fits ``tasks`` on the stacked ``sets`` and yields (task name, SubModel) as they finish,
#: in any order: :func:`fit_sequential`, or a driver's parallel one.
FitMap = Callable[
    [list[FitTask], dict[str, Graph], int, MCRFParams], Iterable[tuple[str, SubModel]]
]


def subsample_stars(graph: Graph, max_nodes: int, rng: np.random.Generator) -> Graph:
    """At most about ``max_nodes`` nodes of ``graph``, kept by whole connected components.

    The local and point CRFs' training graphs are forests of small stars (a
    super-voxel's mid-point and its drawn points; a seed and its nearest points),
    so their likelihood (eq 5-10) is a sum over the stars: a random subset of the
    stars is an unbiased sample of it. The stars are drawn per class of their
    first node (the mid-point or seed), the same share of each class (the class
    frequencies, which the node potentials' biases learn, are kept) and at least
    one star per class; a class seen only off the first nodes keeps one star that
    holds it.

    Parameters
    ----------
    graph : (x (n, D), y (n,), edges (E, 2))
        A stacked training set (:func:`stack_graphs`).
    max_nodes : int
        0 or ``n <= max_nodes``: ``graph`` itself.
    rng : numpy.random.Generator

    Returns
    -------
    (x, y, edges) of the kept nodes, in their order, edges renumbered.
    """
    x, y, e = graph
    n = x.shape[0]
    if max_nodes <= 0 or n <= max_nodes:
        return graph
    k, comp = connected_components(
        coo_matrix((np.ones(e.shape[0]), (e[:, 0], e[:, 1])), shape=(n, n)), directed=False
    )
    first = np.full(k, n, dtype=np.int64)
    np.minimum.at(first, comp, np.arange(n, dtype=np.int64))
    cls = y[first]
    share = max_nodes / n
    keep_c = np.zeros(k, dtype=bool)
    for c in np.unique(cls):
        idx = np.flatnonzero(cls == c)
        m = max(1, round(share * idx.size))
        keep_c[rng.choice(idx, size=m, replace=False)] = True
    keep = keep_c[comp]
    for c in np.setdiff1d(np.unique(y), np.unique(y[keep])):  # only off the first nodes
        keep_c[comp[np.flatnonzero(y == c)[0]]] = True
        keep = keep_c[comp]
    new = np.cumsum(keep) - 1
    e2 = e[keep[e[:, 0]]]  # both ends of an edge are in one component
    return x[keep], y[keep], new[e2]


def training_sets(
    region: list[Graph],
    points: list[Graph],
    point_graph: list[Graph] | None = None,
    *,
    train_ratio: float = 0.0,
    seed: int = 0,
) -> dict[str, Graph]:
    """The stacked labelled training sets of the sub-models (:func:`stack_graphs`).

    Parameters
    ----------
    region, points, point_graph : list of (x, y, edges)
        See :func:`fit_mcrf`.
    train_ratio : float, default 0
        ``MCRFParams.train_ratio``: the local and point sets are subsampled to
        about this many nodes per labelled super-voxel (:func:`subsample_stars`);
        0 = all.
    seed : int, default 0
        Seeds the subsampling (the job's seed): the same sets for the same seed.

    Returns
    -------
    dict
        ``region`` (super-voxels), ``local`` (the local graphs) and, given
        ``point_graph``, ``point`` (the point CRF's star graphs): (x, y, edges).
    """
    rng = np.random.default_rng(int(seed))
    out = {"region": stack_graphs(region)}
    cap = math.ceil(train_ratio * out["region"][0].shape[0]) if train_ratio > 0 else 0
    out["local"] = subsample_stars(stack_graphs(points), cap, rng)
    if point_graph:
        out["point"] = subsample_stars(stack_graphs(point_graph), cap, rng)
    return out


def fit_tasks(sets: dict[str, Graph], params: MCRFParams | None = None) -> list[FitTask]:
    """The sub-model fits the training sets allow, the costliest first.

    The local CRF needs a labelled local node (else it is the regional one, see
    :func:`fit_mcrf`), the point CRF a labelled point node. The cost of a fit is
    taken as its nodes plus its edges times the BP sweeps per L-BFGS step
    (``bp_iterations`` on a loopy graph, 3 on the local and point CRFs' star
    graphs, 0 for the logistic regression): longest first, so that parallel fits
    finish together (ties: the declared order).
    """
    prm = params or MCRFParams()
    todo = [t for t in SUBMODELS if t.graph in sets and sets[t.graph][0].shape[0]]

    def cost(t: FitTask) -> int:
        x, _, e = sets[t.graph]
        if not t.with_edges or e.shape[0] == 0:
            return int(x.shape[0])
        sweeps = 3 if t.graph in ("local", "point") else prm.crf.bp_iterations
        return int(x.shape[0] + sweeps * e.shape[0])

    return sorted(todo, key=lambda t: -cost(t))


def fit_task(task: FitTask, graph: Graph, n_classes: int, params: MCRFParams) -> SubModel:
    """Fit one sub-model (:func:`fit_submodel`) on its stacked training set.

    The unit a driver may run in parallel: a pure function of its arguments, so
    the sub-model is the same wherever it runs.
    """
    x, y, edges = graph
    return fit_submodel(x, y, edges, n_classes, params, with_edges=task.with_edges)


def fit_sequential(
    tasks: list[FitTask], sets: dict[str, Graph], n_classes: int, params: MCRFParams
) -> Iterator[tuple[str, SubModel]]:
    """The fits one after the other, in this process (the :data:`FitMap` default)."""
    for t in tasks:
        yield t.name, fit_task(t, sets[t.graph], n_classes, params)


def fit_mcrf(
    region: list[Graph],
    points: list[Graph],
    n_classes: int,
    params: MCRFParams,
    *,
    point_graph: list[Graph] | None = None,
    fit: FitMap | None = None,
    seed: int = 0,
) -> tuple[MCRFModels, dict[str, Any]]:
    """Fit the regional CRF, its logistic regression, the local CRF (eq 5-10) and,
    given ``point_graph``, the point-level CRF baseline.

    Parameters
    ----------
    region, points, point_graph : list of (x, y, edges)
        Per block the super-voxel graph, the local graph and the point CRF's star
        graphs (:mod:`workers.mcrf_inputs`); labels < 0 are unlabelled.
    n_classes : int
    params : MCRFParams
        ``bins``, ``crf`` and ``train_ratio`` apply.
    fit : FitMap, optional
        Runs the sub-models' fits (:func:`fit_tasks`); default
        :func:`fit_sequential`. The fits are independent, so a driver may run
        them in parallel: each is a pure function (:func:`fit_task`).
    seed : int, default 0
        Seeds the subsampling of the local and point sets (``train_ratio``).

    Returns
    -------
    models : MCRFModels
        The local CRF is the regional one when there is no labelled local node.
    counts : dict
        ``supervoxels``, ``local_nodes``, ``point_crf_nodes`` and ``regional_edges``
        trained on, and ``class_counts``: (n_classes,) int64 labelled super-voxels
        per class.

    Raises
    ------
    ShapeError
        No labelled super-voxel.
    """
    C = int(n_classes)
    sets = training_sets(region, points, point_graph, train_ratio=params.train_ratio, seed=seed)
    xr, yr, er = sets["region"]
    if xr.shape[0] == 0:
        raise ShapeError("fit_mcrf needs at least one labelled super-voxel")
    present = np.bincount(yr, minlength=C)
    tasks = fit_tasks(sets, params)
    got = dict((fit or fit_sequential)(tasks, sets, C, params))
    missing = sorted({t.name for t in tasks} - set(got))
    if missing:
        raise ShapeError(f"the fit returned no sub-model {missing}")
    counts = {
        "supervoxels": int(xr.shape[0]),
        "local_nodes": int(sets["local"][0].shape[0]),
        "point_crf_nodes": int(sets["point"][0].shape[0]) if "point" in sets else 0,
        "regional_edges": int(er.shape[0]),
        "class_counts": present,
    }
    regional = got["regional"]
    models = MCRFModels(regional, got["regional_lr"], got.get("local", regional), got.get("point"))
    return models, counts


# -------------------------------------------------------------- inference
def supervoxel_marginals(bi: BlockInputs, params: MCRFParams, models: MCRFModels) -> np.ndarray:
    """Class marginals of each super-voxel under ``params.model`` (eqs 5-6, 5-11).

    Parameters
    ----------
    bi : BlockInputs
        The block's graphs and features (:func:`workers.mcrf_inputs.block_inputs`).
    params : MCRFParams
        ``model``, ``crf`` (BP settings) and ``local_term`` apply.
    models : MCRFModels

    Returns
    -------
    (m, C) float64, rows sum to 1.
    """
    kind = params.model
    crf = params.crf
    pr = pl = None
    if kind in ("mcrf", "regional"):
        pr = submodel_marginals(models.regional, bi.region_x, bi.regional_edges, crf)
    if kind == "lr":
        pr = submodel_marginals(models.regional_lr, bi.region_x, bi.regional_edges[:0], crf)
    if kind in ("mcrf", "local"):
        full = submodel_marginals(models.local, bi.point_x, bi.local_edges, crf)
        n_sv = bi.region_x.shape[0]
        pl = local_term(full, bi.local_sv, bi.local_mid, n_sv, params.local_term)
    return combine(pl, pr)


def classify_supervoxels(
    bi: BlockInputs,
    sv: Supervoxels,
    n_points: int,
    params: MCRFParams,
    models: MCRFModels,
    n_classes: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Classify a block's points through its super-voxels (eqs 5-6, 5-11, 5-12).

    Parameters
    ----------
    bi : BlockInputs
        The block's inputs for ``sv`` (:func:`workers.mcrf_inputs.block_inputs`).
    sv : Supervoxels
    n_points : int
        Points of the block.
    params : MCRFParams
        Any ``model`` but ``"point"`` (:func:`classify_points`).
    models : MCRFModels
    n_classes : int

    Returns
    -------
    label : (n_points,) int64
        Class index; -1 for points in no super-voxel.
    confidence : (n_points,) float32
    marginals : (m, n_classes) float64
        Per super-voxel.
    """
    if sv.n_supervoxels == 0:
        return (
            np.full(n_points, -1, np.int64),
            np.zeros(n_points, np.float32),
            np.zeros((0, n_classes)),
        )
    P = supervoxel_marginals(bi, params, models)
    lab, conf = point_labels(P, sv.indptr, sv.members, n_points)
    return lab, conf, P


def classify_points(
    sm: SubModel, x: np.ndarray, edges: np.ndarray, crf: CRFParams
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Classify points with the point-level CRF baseline (thesis 5.5, eq 5-11).

    Parameters
    ----------
    sm : SubModel
        The point-level CRF.
    x : (n, D) float array
        The points' features (:func:`workers.mcrf_inputs.point_graph_inputs`).
    edges : (E, 2) int array
    crf : CRFParams
        The BP settings.

    Returns
    -------
    label : (n,) int64
    confidence : (n,) float32
    marginals : (n, C) float64
    """
    P = submodel_marginals(sm, x, edges, crf)
    return P.argmax(axis=1).astype(np.int64), P.max(axis=1).astype(np.float32), P
