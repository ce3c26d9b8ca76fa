"""Node and edge inputs of the multi-scale CRF's graphs (thesis 5.3, 5.5).

Per block (core + halo):

1. **Features** of every super-voxel (:func:`workers.features.region_features`
   over its members: normalised and plain saliency, |n_z|, height above the
   local ground, mean normalised RGB when the model uses colour, log radius,
   log member count) with the context features of its seed
   (:func:`workers.features.context_features`: multi-scale eigen-features,
   vertical columns, slabs, spin images), and of the local nodes: each
   super-voxel's mid-point (its seed) and ``m`` members drawn at random (thesis
   5.3, m = 4), whose features come from their own ``POINT_K``-NN regions.
2. **Graphs**: regional edges from each super-voxel to its ``l`` nearest
   super-voxels (l = 4), local edges from each mid-point to its drawn points
   (:func:`workers.mcrf.local_graph`).

The local ground is the 2 % height quantile of the block's points in 5 m x 5 m
cells (``GROUND_CELL``).

The point-level CRF baseline (thesis 5.5) has no super-voxels: every point is a
node with the features of its own ``POINT_K``-NN region (the local nodes'
features), joined to its ``neighbours`` nearest points; it is trained on star
graphs around the super-voxel seeds (each seed and its ``neighbours`` nearest
points), so its training set has the size of the super-voxel one
(:func:`point_graph_inputs`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .crf import knn_edges
from .features import EigenFeatures, context_features, local_ground, region_features
from .mcrf import MCRFParams, local_graph
from .neighbours import Neighbourhoods, knn
from .supervoxels import Supervoxels

__all__ = [
    "GROUND_CELL",
    "POINT_K",
    "BlockInputs",
    "block_inputs",
    "feature_names",
    "point_graph_inputs",
    "point_subgraph_inputs",
    "point_training_arrays",
    "training_arrays",
]

GROUND_CELL = 5.0  # metres: the local-ground cells (height feature)
POINT_K = 10  # neighbours of a local node's own region


@dataclass(frozen=True)
class BlockInputs:
    """A block's classifier inputs (the super-voxel and local graphs with features).

    Attributes
    ----------
    region_x : (m, F) float32
        Features of the m super-voxels.
    region_names : list of str
    regional_edges : (E, 2) int64
        Each super-voxel to its ``neighbours`` nearest super-voxels (by seed).
    local_points : (q,) int64
        The point behind each local node.
    local_sv : (q,) int64
        The super-voxel of each local node.
    local_mid : (m,) int64
        The local node of each super-voxel's mid-point.
    local_edges : (e, 2) int64
        Mid-point node to each drawn node of the same super-voxel.
    point_x : (q, F) float32
        Features of the local nodes.
    point_names : list of str
    """

    region_x: np.ndarray
    region_names: list[str]
    regional_edges: np.ndarray
    local_points: np.ndarray
    local_sv: np.ndarray
    local_mid: np.ndarray
    local_edges: np.ndarray
    point_x: np.ndarray
    point_names: list[str]


def _ground(xyz: np.ndarray) -> np.ndarray:
    """The local ground height of each point: a low quantile of z in its GROUND_CELL cell."""
    cell = np.floor(xyz[:, :2] / GROUND_CELL).astype(np.int64)
    key = (cell[:, 0] - cell[:, 0].min()) * (int(np.ptp(cell[:, 1])) + 1) + (
        cell[:, 1] - cell[:, 1].min()
    )
    return local_ground(xyz[:, 2], key)


def _context(
    p: np.ndarray, at: np.ndarray, params: MCRFParams, near: np.ndarray | None = None
) -> tuple[np.ndarray, list[str]]:
    """The context features (multi-scale eigen, vertical columns) of the points ``at``."""
    if not (
        params.scales
        or params.column_cells
        or params.slab_cells
        or params.spin_scales
        or params.cylinder_scales
    ):
        return np.zeros((at.size, 0), np.float32), []
    return context_features(
        p, at, scales=params.scales, cells=params.column_cells, near=near,
        slab_cells=params.slab_cells, slab_heights=params.slab_heights,
        spin_scales=params.spin_scales, cylinder_scales=params.cylinder_scales,
    )  # fmt: skip


def _with_context(
    p: np.ndarray, at: np.ndarray, x: np.ndarray, names: list[str], params: MCRFParams
) -> tuple[np.ndarray, list[str]]:
    """``x`` with the context features of ``at``."""
    cx, cnames = _context(p, at, params)
    return np.hstack([x, cx]).astype(np.float32), [*names, *cnames]


@dataclass(frozen=True)
class _NodeInputs:
    """Per-point node features of a set of points (:func:`_node_inputs`)."""

    own: np.ndarray  # (q, F1) features of each point's own POINT_K-NN region
    own_names: list[str]
    context: np.ndarray  # (q, F2) context features
    context_names: list[str]
    near: np.ndarray  # (q, K) nearest points, nearest first (the point included)

    def features(self, rows: np.ndarray) -> tuple[np.ndarray, list[str]]:
        """Own-region and context features of ``rows``, as one float32 matrix."""
        x = np.hstack([self.own[rows], self.context[rows]]).astype(np.float32)
        return x, [*self.own_names, *self.context_names]


def _node_inputs(
    p: np.ndarray,
    at: np.ndarray,
    ground: np.ndarray,
    nrgb: np.ndarray | None,
    params: MCRFParams,
) -> _NodeInputs:
    """Features of the points ``at`` as nodes, from one k-NN query.

    The query is at the largest k needed (the context scales, POINT_K and the
    point CRF's ``neighbours + 1``); each smaller neighbourhood is a prefix of it.
    """
    kq = min(
        max(
            (
                *params.scales,
                *params.spin_scales,
                *params.cylinder_scales,
                POINT_K,
                params.neighbours + 1,
            )
        ),
        p.shape[0],
    )
    if at.size and kq:
        near = knn(p, k=kq, query=p[at], backend="pgeof").indices.reshape(at.size, kq)
    else:
        near = np.zeros((at.size, kq), np.int64)
    cx, cnames = _context(p, at, params, near=near)
    if at.size:
        kp = min(POINT_K, kq)
        own = near[:, :kp]
        nb = Neighbourhoods(
            np.arange(0, (at.size + 1) * kp, kp, dtype=np.int64),
            np.ascontiguousarray(own).reshape(-1),
            np.linalg.norm(p[own[:, -1]] - p[at], axis=1),
        )
        ox, onames = region_features(
            p, nb.indptr, nb.indices, p[at], nb.radius, ground_z=ground[at], nrgb=nrgb
        )
    else:
        plain = MCRFParams(scales=(), column_cells=(), spin_scales=(), cylinder_scales=())
        onames = feature_names(nrgb is not None, plain)[1]
        ox = np.zeros((0, len(onames)), np.float32)
    return _NodeInputs(ox, onames, cx, cnames, near)


def block_inputs(
    xyz: np.ndarray,
    sv: Supervoxels,
    *,
    nrgb: np.ndarray | None,
    params: MCRFParams,
    rng: np.random.Generator,
    eigen: EigenFeatures | None = None,
) -> BlockInputs:
    """Features and graphs of a block's super-voxels (module notes, steps 1-2).

    Parameters
    ----------
    xyz : (n, 3) float array
        The block's points (core + halo).
    sv : Supervoxels
        The block's super-voxels.
    nrgb : (n, 3) float array or None
        Normalised RGB (eq 2-3); None: no colour features.
    params : MCRFParams
        ``neighbours``, ``m`` and the context features apply.
    rng : numpy.random.Generator
        Draws the local graph's points.
    eigen : EigenFeatures, optional
        The super-voxels' eigen-features from the ``features`` stage, if any.

    Returns
    -------
    BlockInputs
    """
    p = np.asarray(xyz, dtype=np.float64)
    ground = _ground(p) if p.shape[0] else np.zeros(0)
    seeds = sv.seeds
    rx, rnames = region_features(
        p, sv.indptr, sv.members, p[seeds], sv.radius, ground_z=ground[seeds], nrgb=nrgb,
        eigen=eigen,
    )  # fmt: skip
    redges = knn_edges(p[seeds], params.neighbours) if seeds.size > 1 else np.zeros((0, 2), int)
    g = local_graph(seeds, sv.indptr, sv.members, params.m, rng)
    # the seeds and the local nodes together: one k-NN query (_node_inputs)
    both = np.unique(np.r_[seeds, g.points])
    ni = _node_inputs(p, both, ground, nrgb, params)
    rx = np.hstack([rx, ni.context[np.searchsorted(both, seeds)]]).astype(np.float32)
    rnames = [*rnames, *ni.context_names]
    if g.points.size:
        px, pnames = ni.features(np.searchsorted(both, g.points))
    else:
        px, pnames = np.zeros((0, len(rnames)), np.float32), list(rnames)
    return BlockInputs(rx, rnames, redges, g.points, g.supervoxel, g.mid, g.edges, px, pnames)


def point_graph_inputs(
    xyz: np.ndarray,
    nodes: np.ndarray | None,
    *,
    nrgb: np.ndarray | None,
    params: MCRFParams,
    ground: np.ndarray | None = None,
) -> tuple[np.ndarray, list[str], np.ndarray, np.ndarray]:
    """Nodes, features and edges of the point-level CRF (module notes).

    Parameters
    ----------
    xyz : (n, 3) float array
    nodes : (a,) int array or None
        None: every point is a node, joined to its ``params.neighbours`` nearest
        points (inference). Otherwise anchors (the seeds): the graph's nodes are
        the anchors and their ``neighbours`` nearest points, with an edge from
        each anchor to each of them (training).
    nrgb : (n, 3) float array or None
    params : MCRFParams
    ground : (n,) float array, optional
        The local ground height of each point (default: computed).

    Returns
    -------
    x : (q, F) float32, the nodes' 10-NN region features
    names : list of str
    node_points : (q,) int64, the point of each node
    edges : (e, 2) int64, into the nodes
    """
    p = np.asarray(xyz, dtype=np.float64)
    n = p.shape[0]
    if ground is not None:
        g = ground
    else:
        g = _ground(p) if n else np.zeros(0)
    neighbours = params.neighbours
    kk = min(neighbours + 1, n)
    if nodes is None:  # inference: the edges come from the nodes' own k-NN query
        node_points = np.arange(n, dtype=np.int64)
        ni = _node_inputs(p, node_points, g, nrgb, params)
        edges = np.zeros((0, 2), np.int64)
        if n > 1 and neighbours:
            i = np.repeat(node_points, kk)
            j = ni.near[:, :kk].reshape(-1)
            e = np.sort(np.c_[i, j], axis=1)
            edges = np.unique(e[e[:, 0] != e[:, 1]], axis=0)
        x, names = ni.features(np.arange(n))
        return x, names, node_points, edges.astype(np.int64)
    anchors = np.asarray(nodes, dtype=np.int64)
    if kk < 2 or anchors.size == 0:
        node_points, edges = anchors, np.zeros((0, 2), np.int64)
    else:
        nb = knn(p, k=kk, query=p[anchors])
        near = nb.indices.reshape(anchors.size, kk)
        node_points, inv = np.unique(near.reshape(-1), return_inverse=True)
        inv = inv.reshape(anchors.size, kk)
        # the anchor itself is its own 0-distance neighbour (first, or tied first)
        self_col = np.searchsorted(node_points, anchors)
        a = np.repeat(self_col, kk)
        b = inv.reshape(-1)
        keep = a != b
        edges = np.unique(np.sort(np.c_[a[keep], b[keep]], axis=1), axis=0)
    x, names = _node_inputs(p, node_points, g, nrgb, params).features(np.arange(node_points.size))
    return x, names, node_points, edges.astype(np.int64)


def point_subgraph_inputs(
    xyz: np.ndarray,
    nodes: np.ndarray,
    *,
    nrgb: np.ndarray | None,
    params: MCRFParams,
    ground: np.ndarray | None = None,
    ring: bool = False,
) -> tuple[np.ndarray, list[str], np.ndarray, np.ndarray]:
    """The point-level CRF's inputs on a subset of the points (:mod:`workers.refine`).

    The nodes are ``nodes`` with the features of their own k-NN regions over all
    the points (as :func:`point_graph_inputs` gives them at inference), joined
    to those of their ``params.neighbours`` nearest points that are nodes too.

    Parameters
    ----------
    xyz : (n, 3) float array
    nodes : (q,) int array
        Sorted, unique point indices in 0..n - 1.
    nrgb : (n, 3) float array or None
    params : MCRFParams
    ground : (n,) float array, optional
        The local ground height of each point (default: computed).
    ring : bool, default False
        Also make nodes of the nearest points of ``nodes`` that are not in it (after
        the q nodes, in point order), joined to the nodes whose neighbours they are.

    Returns
    -------
    x : (q + r, F) float32, the nodes' features
    names : list of str
    node_points : (q + r,) int64, the point of each node (``nodes`` first)
    edges : (e, 2) int64, into the nodes, i < j
    """
    p = np.asarray(xyz, dtype=np.float64)
    n = p.shape[0]
    at = np.asarray(nodes, dtype=np.int64)
    g = ground if ground is not None else (_ground(p) if n else np.zeros(0))
    ni = _node_inputs(p, at, g, nrgb, params)
    kk = min(params.neighbours + 1, n, ni.near.shape[1])
    nbr = ni.near[:, :kk]
    lookup = np.full(n, -1, dtype=np.int64)
    lookup[at] = np.arange(at.size)
    node_points = at
    x, names = ni.features(np.arange(at.size))
    if ring and at.size and kk > 1:
        outside = np.unique(nbr[lookup[nbr] < 0])
        if outside.size:
            rx, _ = _node_inputs(p, outside, g, nrgb, params).features(np.arange(outside.size))
            lookup[outside] = at.size + np.arange(outside.size)
            node_points = np.r_[at, outside]
            x = np.vstack([x, rx])
    edges = np.zeros((0, 2), np.int64)
    if at.size and kk > 1:
        i = np.repeat(np.arange(at.size), kk)
        j = lookup[nbr.reshape(-1)]
        ok = (j >= 0) & (j != i)
        e = np.sort(np.c_[i[ok], j[ok]], axis=1)
        edges = np.unique(e, axis=0) if e.size else edges
    return x.astype(np.float32), names, node_points.astype(np.int64), edges.astype(np.int64)


def feature_names(colour: bool, params: MCRFParams | None = None) -> tuple[list[str], list[str]]:
    """The region and point feature names :func:`block_inputs` gives.

    Parameters
    ----------
    colour : bool
        With the mean normalised RGB.
    params : MCRFParams, default MCRFParams()
        Its context features are included.

    Returns
    -------
    (region names, point names), lists of str.
    """
    rng = np.random.default_rng(0)
    p = rng.normal(size=(12, 3))
    nrgb = np.full((12, 3), 1 / 3) if colour else None
    ip = np.array([0, 12])
    _, names = region_features(
        p, ip, np.arange(12), p[:1], np.ones(1), ground_z=np.zeros(1), nrgb=nrgb
    )
    prm = params if params is not None else MCRFParams()
    _, names = _with_context(p, np.zeros(1, np.int64), np.zeros((1, len(names))), names, prm)
    return names, list(names)


def point_training_arrays(
    xyz: np.ndarray,
    sv: Supervoxels,
    point_class: np.ndarray,
    *,
    nrgb: np.ndarray | None,
    params: MCRFParams,
) -> dict[str, np.ndarray]:
    """The point-level CRF's training data of a block: star graphs around the seeds.

    Parameters
    ----------
    xyz : (n, 3) float array
    sv : Supervoxels
        Their seeds are the anchors of the star graphs.
    point_class : (n,) int array
        Class index of each point, -1 unlabelled.
    nrgb : (n, 3) float array or None
    params : MCRFParams

    Returns
    -------
    dict with ``crf_pt_x`` (q, F) float32, ``crf_pt_y`` (q,) int16 and
    ``crf_pt_edges`` (e, 2) int64.
    """
    x, _, nodes, edges = point_graph_inputs(xyz, sv.seeds, nrgb=nrgb, params=params)
    return {
        "crf_pt_x": x.astype(np.float32),
        "crf_pt_y": point_class[nodes].astype(np.int16),
        "crf_pt_edges": edges,
    }


def training_arrays(
    bi: BlockInputs, sv: Supervoxels, point_class: np.ndarray, n_classes: int
) -> dict[str, np.ndarray]:
    """A block's training data: super-voxel labels by majority of members, local node labels.

    Parameters
    ----------
    bi : BlockInputs
        The block's inputs (:func:`block_inputs`).
    sv : Supervoxels
    point_class : (n,) int array
        Class index of each point, -1 unlabelled.
    n_classes : int

    Returns
    -------
    dict with ``crf_region_{x,y,edges}`` (the super-voxel graph, y = -1 where no
    member is labelled) and ``crf_point_{x,y,edges}`` (the local graph).
    """
    owner = np.repeat(np.arange(sv.n_supervoxels), sv.counts)
    lab = point_class[sv.members]
    ok = lab >= 0
    votes = np.zeros((sv.n_supervoxels, n_classes), dtype=np.int64)
    np.add.at(votes, (owner[ok], lab[ok]), 1)
    ys = np.where(votes.sum(axis=1) > 0, votes.argmax(axis=1), -1)
    return {
        "crf_region_x": bi.region_x.astype(np.float32),
        "crf_region_y": ys.astype(np.int16),
        "crf_region_edges": bi.regional_edges.astype(np.int64),
        "crf_point_x": bi.point_x.astype(np.float32),
        "crf_point_y": point_class[bi.local_points].astype(np.int16),
        "crf_point_edges": bi.local_edges.astype(np.int64),
    }
