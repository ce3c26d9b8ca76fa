"""The classifier of the pipeline: the mCRF (thesis ch. 5) over each block's super-voxels.

Per block (core + halo):

1. **Features** of every super-voxel (``workers.features.region_features`` over
   its members: normalised and plain saliency, |n_z|, height above the local
   ground, mean normalised RGB when the model uses colour, log radius, log
   member count), and of the local nodes: each super-voxel's mid-point (its
   seed) and ``m`` members drawn at random (thesis 5.3, m = 4), whose features
   come from their own 10-NN regions.
2. **Graphs**: regional edges from each super-voxel to its ``l`` nearest
   super-voxels (l = 4), local edges from each mid-point to its drawn points.
3. **Marginals** by loopy BP (eq 5-11) in each model, combined per
   super-voxel as P_l x P_r (eq 5-6), and per point the argmax of the product
   over the super-voxels holding it (eq 5-12). P_l is the mid-point's local
   marginal (``local_term = "mid"``, the thesis) or the geometric mean over
   all the super-voxel's local nodes (``"mean"``); at inference the local
   graph draws ``m_inference`` points per super-voxel when that is set
   (training always draws ``m``).

The local ground is the 2 % height quantile of the block's points in 5 m x 5 m
cells (``GROUND_CELL``).

Models are files (``.npz``, no pickle) holding the weights of all sub-models
(regional CRF, its logistic regression without edges, local CRF), their
feature standardisation and the range each feature had in training (inputs
are clipped to it before the potentials: nothing is extrapolated beyond what
the training scans showed; models written before it was kept do not clip),
and a JSON document: version, class map, feature
names, the parameters and the config sections that produced the features, and
what it was trained on. ``[mcrf] model`` picks the sub-models used at inference,
so the baselines need no other training.

The point-level CRF baseline (``model = "point"``, thesis 5.5) has no
super-voxels: every point is a node with the features of its own 10-NN region
(the local nodes' features), joined to its ``neighbours`` nearest points; it
is trained on star graphs around the super-voxel seeds (each seed, a random
point, and its ``neighbours`` nearest points), so its training set has the
size of the super-voxel one. Models without it (written before it existed)
still load; asking them for ``point`` is an error that says to retrain.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import InputError
from pipeline.io.atomic import atomic_write
from pipeline.model.classmaps import ClassMap
from workers.features import EigenFeatures, context_features, local_ground, region_features
from workers.mcrf import (
    CRFParams,
    CRFWeights,
    MCRFParams,
    combine,
    crf_marginals,
    edge_features,
    expand_bins,
    fit_bins,
    fit_bounds,
    fit_crf,
    fit_standardiser,
    knn_edges,
    local_graph,
    local_term,
    point_labels,
    standardise,
)
from workers.neighbours import Neighbourhoods, knn
from workers.supervoxels import Supervoxels

__all__ = [
    "MODEL_VERSION",
    "BlockInputs",
    "ClassifierModel",
    "block_inputs",
    "classify_block",
    "fit_model",
    "load_model",
    "point_graph_inputs",
    "save_model",
]

MODEL_VERSION = 3  # 2: context features and quantile bins; 3: verticality features (vert, zshare)
GROUND_CELL = 5.0  # metres: the local-ground cells (height feature)
POINT_K = 10  # neighbours of a local node's own region


@dataclass(frozen=True)
class SubModel:
    """One CRF (or logistic regression) with its feature standardisation and bins."""

    weights: CRFWeights
    mean: np.ndarray
    std: np.ndarray
    bins: np.ndarray  # (D, b): quantile bin edges of the standardised features (b = 0: none)
    # (lo, hi) (D,) each: the training range of each feature, inputs are clipped to it
    # (standardise); None in models written before it was kept (no clipping)
    bounds: tuple[np.ndarray, np.ndarray] | None = None


@dataclass(frozen=True)
class ClassifierModel:
    """A trained classifier (see the module notes)."""

    class_map: ClassMap
    params: MCRFParams
    colour: bool
    region_names: tuple[str, ...]
    point_names: tuple[str, ...]
    regional: SubModel
    regional_lr: SubModel
    local: SubModel
    config: dict[str, Any] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)
    point: SubModel | None = None

    def with_model(self, name: str) -> ClassifierModel:
        """The same weights with another inference model (mcrf, local, regional, lr, point)."""
        d = self.params.to_dict()
        d["model"] = name
        return ClassifierModel(
            self.class_map, MCRFParams.from_dict(d), self.colour, self.region_names,
            self.point_names, self.regional, self.regional_lr, self.local, self.config,
            self.info, self.point,
        )  # fmt: skip


# ------------------------------------------------------------------ files
def save_model(path: str | os.PathLike[str], model: ClassifierModel) -> Path:
    """Write ``model`` as one ``.npz`` (arrays + a JSON document, no pickle)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    meta = {
        "format": "urbanmodel-classifier",
        "version": MODEL_VERSION,
        "class_map": model.class_map.to_dict(),
        "params": model.params.to_dict(),
        "colour": model.colour,
        "region_names": list(model.region_names),
        "point_names": list(model.point_names),
        "config": model.config,
        "info": model.info,
    }
    arrays: dict[str, np.ndarray] = {"meta": np.array(json.dumps(meta, sort_keys=True))}
    for name in ("regional", "regional_lr", "local", "point"):
        sm: SubModel | None = getattr(model, name)
        if sm is None:
            continue
        arrays.update(sm.weights.to_arrays(f"{name}_"))
        arrays[f"{name}_mean"] = sm.mean
        arrays[f"{name}_std"] = sm.std
        arrays[f"{name}_bins"] = sm.bins
        if sm.bounds is not None:
            arrays[f"{name}_lo"], arrays[f"{name}_hi"] = sm.bounds
    with atomic_write(p) as fh:  # NAME.part, fsync, rename: never a half-written model
        np.savez_compressed(fh, **arrays)  # type: ignore[arg-type]
    return p


def load_model(path: str | os.PathLike[str]) -> ClassifierModel:
    """Read a model file written by :func:`save_model` (checked, no pickle)."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such model file (train one with `urbanmodel train`)")
    return _load_cached(str(p.resolve()), p.stat().st_mtime_ns)


@lru_cache(maxsize=4)
def _load_cached(path: str, _mtime: int) -> ClassifierModel:
    from pipeline.model.classmaps import ClassMap

    try:
        with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        meta = json.loads(str(arrays["meta"]))
    except Exception as exc:  # a corrupt or foreign file
        raise InputError(f"{path}: not a urbanmodel model file ({exc})") from exc
    if meta.get("format") != "urbanmodel-classifier":
        raise InputError(f"{path}: not a urbanmodel model file (format {meta.get('format')!r})")
    if meta.get("version") != MODEL_VERSION:
        raise InputError(
            f"{path}: model version {meta.get('version')!r}; this urbanmodel reads version "
            f"{MODEL_VERSION} (retrain it with `urbanmodel train`)"
        )

    _check_model_arrays(path, arrays, meta)

    def sub(name: str) -> SubModel:
        return SubModel(
            CRFWeights.from_arrays(arrays, f"{name}_"),
            np.asarray(arrays[f"{name}_mean"], dtype=np.float64),
            np.asarray(arrays[f"{name}_std"], dtype=np.float64),
            np.asarray(arrays[f"{name}_bins"], dtype=np.float64),
            (
                (
                    np.asarray(arrays[f"{name}_lo"], dtype=np.float64),
                    np.asarray(arrays[f"{name}_hi"], dtype=np.float64),
                )
                if f"{name}_lo" in arrays
                else None
            ),
        )

    return ClassifierModel(
        class_map=ClassMap.from_dict(meta["class_map"]),
        params=MCRFParams.from_dict(meta["params"]),
        colour=bool(meta["colour"]),
        region_names=tuple(meta["region_names"]),
        point_names=tuple(meta["point_names"]),
        regional=sub("regional"),
        regional_lr=sub("regional_lr"),
        local=sub("local"),
        config=dict(meta.get("config", {})),
        info=dict(meta.get("info", {})),
        point=sub("point") if "point_mean" in arrays else None,
    )


def _check_model_arrays(path: str, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> None:
    """Every array of a model file has the dtype and shape its metadata implies.

    A sub-model ``s`` over D features (``region_names`` for the regional CRF and
    its logistic regression, ``point_names`` for the local and point CRFs) with
    K classes and b bin edges per feature holds ``s_mean``, ``s_std`` (D,),
    ``s_bins`` (D, b), ``s_node`` (K, 1 + D + D (b + 1)) (K, 1 + D with no bins),
    ``s_edge`` (K, K, D + 1) or (K, K, 0) (no pairwise term), and optionally
    ``s_lo``, ``s_hi`` (D,); all float64 and finite (bin edges may be infinite). Checked at load, so a
    damaged file is named before any work instead of failing inside a worker.
    """
    from pipeline.model.classmaps import ClassMap

    try:
        K = ClassMap.from_dict(meta["class_map"]).n_classes
        dims = {"region": len(meta["region_names"]), "point": len(meta["point_names"])}
        MCRFParams.from_dict(meta["params"])
    except Exception as exc:
        raise InputError(f"{path}: the model's metadata is damaged ({exc})") from exc
    subs = {"regional": "region", "regional_lr": "region", "local": "point", "point": "point"}
    for name, kind in subs.items():
        if name == "point" and "point_mean" not in arrays:
            continue  # models written before the point-level CRF baseline
        D = dims[kind]
        need = [f"{name}_{k}" for k in ("node", "edge", "mean", "std", "bins")]
        if f"{name}_lo" in arrays or f"{name}_hi" in arrays:
            need += [f"{name}_lo", f"{name}_hi"]
        missing = [k for k in need if k not in arrays]
        if missing:
            raise InputError(
                f"{path}: the model file lacks the arrays {missing}; it is damaged or was "
                "written by another program (retrain it with `urbanmodel train`)"
            )
        b = arrays[f"{name}_bins"].shape[1] if arrays[f"{name}_bins"].ndim == 2 else -1
        width = 1 + D + (D * (b + 1) if b > 0 else 0)
        edge = arrays[f"{name}_edge"].shape
        want: dict[str, tuple[int, ...]] = {
            f"{name}_mean": (D,),
            f"{name}_std": (D,),
            f"{name}_bins": (D, max(b, 0)),
            f"{name}_node": (K, width),
            f"{name}_edge": (K, K, 0 if len(edge) == 3 and edge[2] == 0 else D + 1),
        }
        if f"{name}_lo" in arrays:
            want[f"{name}_lo"] = want[f"{name}_hi"] = (D,)
        for key, shape in want.items():
            a = arrays[key]
            if a.dtype != np.float64 or a.shape != shape:
                raise InputError(
                    f"{path}: model array {key!r} is {a.dtype}{list(a.shape)}; its metadata "
                    f"({K} classes, {D} {kind} features, {max(b, 0)} bin edges) needs "
                    f"float64{list(shape)}: the file is damaged (retrain it with "
                    "`urbanmodel train`)"
                )
            # bin edges of a feature with few distinct values may be infinite, never NaN
            bad = np.isnan(a).any() if key.endswith("_bins") else not np.isfinite(a).all()
            if bad:
                raise InputError(
                    f"{path}: model array {key!r} holds "
                    + ("NaN" if key.endswith("_bins") else "NaN or infinite")
                    + " values; the file is damaged (retrain it with `urbanmodel train`)"
                )


# ----------------------------------------------------------------- blocks
@dataclass(frozen=True)
class BlockInputs:
    """A block's classifier inputs (the super-voxel and local graphs with features)."""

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
    cell = np.floor(xyz[:, :2] / GROUND_CELL).astype(np.int64)
    key = (cell[:, 0] - cell[:, 0].min()) * (int(np.ptp(cell[:, 1])) + 1) + (
        cell[:, 1] - cell[:, 1].min()
    )
    return local_ground(xyz[:, 2], key)


def _context(
    p: np.ndarray, at: np.ndarray, params: MCRFParams, near: np.ndarray | None = None
) -> tuple[np.ndarray, list[str]]:
    """The context features (multi-scale eigen, vertical columns) of the points ``at``."""
    if not (params.scales or params.column_cells or params.slab_cells or params.spin_scales):
        return np.zeros((at.size, 0), np.float32), []
    return context_features(
        p, at, scales=params.scales, cells=params.column_cells, near=near,
        slab_cells=params.slab_cells, slab_heights=params.slab_heights,
        spin_scales=params.spin_scales,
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
        max((*params.scales, *params.spin_scales, POINT_K, params.neighbours + 1)), p.shape[0]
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
        onames = feature_names(nrgb is not None, MCRFParams(scales=(), column_cells=()))[1]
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

    ``eigen``: the super-voxels' eigen-features from the ``features`` stage, if any.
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

    ``nodes=None``: every point is a node, joined to its ``params.neighbours``
    nearest points (inference). Otherwise ``nodes`` are anchors (the seeds): the graph's
    nodes are the anchors and their ``neighbours`` nearest points, with an edge
    from each anchor to each of them (training).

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


def feature_names(colour: bool, params: MCRFParams | None = None) -> tuple[list[str], list[str]]:
    """The region and point feature names :func:`block_inputs` gives (with or without
    colour, with the context features of ``params``)."""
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


def _marginals(sm: SubModel, x: np.ndarray, edges: np.ndarray, crf: CRFParams) -> np.ndarray:
    z = standardise(x, sm.mean, sm.std, sm.bounds)
    if sm.weights.edge.shape[2] == 0:
        edges = edges[:0]
    # node potentials on the binned features, edge features on the standardised ones
    return crf_marginals(sm.weights, z, edges, edge_features(z, edges), crf, bins=sm.bins)


def supervoxel_marginals(model: ClassifierModel, bi: BlockInputs) -> np.ndarray:
    """Class marginals of each super-voxel under ``model.params.model`` (eqs 5-6, 5-11)."""
    kind = model.params.model
    crf = model.params.crf
    pr = pl = None
    if kind in ("mcrf", "regional"):
        pr = _marginals(model.regional, bi.region_x, bi.regional_edges, crf)
    if kind == "lr":
        pr = _marginals(model.regional_lr, bi.region_x, bi.regional_edges[:0], crf)
    if kind in ("mcrf", "local"):
        full = _marginals(model.local, bi.point_x, bi.local_edges, crf)
        n_sv = bi.region_x.shape[0]
        pl = local_term(full, bi.local_sv, bi.local_mid, n_sv, model.params.local_term)
    return combine(pl, pr)


def check_features(model: ClassifierModel, bi: BlockInputs, where: str) -> None:
    if tuple(bi.region_names) != model.region_names:
        missing = sorted(set(model.region_names) - set(bi.region_names))
        extra = sorted(set(bi.region_names) - set(model.region_names))
        raise InputError(
            f"{where}: the model was trained on features {list(model.region_names)}; this "
            f"block has {list(bi.region_names)} (missing {missing}, extra {extra}). "
            + (
                "The inputs have no RGB: use a model trained without colour "
                "([mcrf] colour = false)."
                if "nr" in missing
                else "Use a model trained with the same [mcrf] colour setting."
            )
        )


def classify_block(
    model: ClassifierModel,
    xyz: np.ndarray,
    sv: Supervoxels,
    *,
    nrgb: np.ndarray | None,
    rng: np.random.Generator,
    where: str = "block",
    eigen: EigenFeatures | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per point: model class index (-1 none), confidence, and per super-voxel marginals.

    With the point-level CRF (``model = "point"``) the marginals returned are
    those of the points, shape (n, C).
    """
    if model.params.model == "point":
        return _classify_points(model, xyz, nrgb=nrgb if model.colour else None, where=where)
    prm = model.params
    if prm.m_inference:  # the local graph drawn at inference (module notes)
        prm = dataclasses.replace(prm, m=prm.m_inference)
    bi = block_inputs(
        xyz, sv, nrgb=nrgb if model.colour else None, params=prm, rng=rng, eigen=eigen
    )
    check_features(model, bi, where)
    if sv.n_supervoxels == 0:
        n = xyz.shape[0]
        return (
            np.full(n, -1, np.int64),
            np.zeros(n, np.float32),
            np.zeros((0, model.class_map.n_classes)),
        )
    P = supervoxel_marginals(model, bi)
    lab, conf = point_labels(P, sv.indptr, sv.members, xyz.shape[0])
    return lab, conf, P


def _classify_points(
    model: ClassifierModel, xyz: np.ndarray, *, nrgb: np.ndarray | None, where: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if model.point is None:
        raise InputError(
            f"{where}: this model has no point-level CRF ([mcrf] model = 'point'); it was "
            "trained before that baseline existed: retrain it with `urbanmodel train`"
        )
    n = xyz.shape[0]
    C = model.class_map.n_classes
    if n == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.float32), np.zeros((0, C))
    x, names, _, edges = point_graph_inputs(xyz, None, nrgb=nrgb, params=model.params)
    if tuple(names) != model.point_names:
        raise InputError(
            f"{where}: the model's point features are {list(model.point_names)}; this block "
            f"has {names} (use a model trained with the same [mcrf] colour setting)"
        )
    P = _marginals(model.point, x, edges, model.params.crf)
    return P.argmax(axis=1).astype(np.int64), P.max(axis=1).astype(np.float32), P


# --------------------------------------------------------------- training
def point_training_arrays(
    xyz: np.ndarray,
    sv: Supervoxels,
    point_class: np.ndarray,
    *,
    nrgb: np.ndarray | None,
    params: MCRFParams,
) -> dict[str, np.ndarray]:
    """The point-level CRF's training data of a block: star graphs around the seeds."""
    x, _, nodes, edges = point_graph_inputs(xyz, sv.seeds, nrgb=nrgb, params=params)
    return {
        "crf_pt_x": x.astype(np.float32),
        "crf_pt_y": point_class[nodes].astype(np.int16),
        "crf_pt_edges": edges,
    }


def training_arrays(
    bi: BlockInputs, sv: Supervoxels, point_class: np.ndarray, n_classes: int
) -> dict[str, np.ndarray]:
    """A block's training data: super-voxel labels by majority of members, local node labels."""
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


def _stack(
    parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Concatenate (x, y, edges) of blocks, keep labelled nodes and the edges between them."""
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


def fit_model(
    region: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
    points: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
    *,
    class_map: ClassMap,
    params: MCRFParams,
    colour: bool,
    region_names: list[str],
    point_names: list[str],
    config: dict[str, Any],
    info: dict[str, Any],
    point_graph: list[tuple[np.ndarray, np.ndarray, np.ndarray]] | None = None,
) -> ClassifierModel:
    """Fit the regional CRF, its logistic regression, the local CRF (eq 5-10) and,
    given ``point_graph``, the point-level CRF baseline."""
    C = class_map.n_classes
    t0 = time.perf_counter()
    xr, yr, er = _stack(region)
    xp, yp, ep = _stack(points)
    if xr.shape[0] == 0:
        raise InputError(
            "no labelled super-voxel to train on: the inputs' labels do not match the class "
            f"map {class_map.name!r} (its input codes: {sorted(class_map.mapping)[:20]})"
        )
    present = np.bincount(yr, minlength=C)

    def one(x: np.ndarray, y: np.ndarray, e: np.ndarray, edges: bool) -> SubModel:
        mean, std = fit_standardiser(x)
        z = standardise(x, mean, std)
        bins = fit_bins(z, params.bins)
        w, _ = fit_crf(
            expand_bins(z, bins), y, e, edge_features(z, e), C, params=params.crf,
            with_edges=edges,
        )  # fmt: skip
        return SubModel(w, mean, std, bins, fit_bounds(x))

    regional = one(xr, yr, er, True)
    regional_lr = one(xr, yr, er, False)
    local = one(xp, yp, ep, True) if xp.shape[0] else regional
    point = None
    n_pt = 0
    if point_graph:
        xq, yq, eq = _stack(point_graph)
        n_pt = int(xq.shape[0])
        point = one(xq, yq, eq, True) if n_pt else None
    info = {
        **info,
        "supervoxels": int(xr.shape[0]),
        "local_nodes": int(xp.shape[0]),
        "point_crf_nodes": n_pt,
        "regional_edges": int(er.shape[0]),
        "class_counts": {class_map.classes[i]: int(present[i]) for i in range(C)},
        "fit_seconds": round(time.perf_counter() - t0, 3),
    }
    return ClassifierModel(
        class_map=class_map,
        params=params,
        colour=colour,
        region_names=tuple(region_names),
        point_names=tuple(point_names),
        regional=regional,
        regional_lr=regional_lr,
        local=local,
        config=config,
        info=info,
        point=point,
    )
