"""The classifier of the pipeline: the mCRF (thesis ch. 5) over each block's super-voxels.

The algorithms are the workers': the graphs and features of a block
(:mod:`workers.mcrf_inputs`), the sub-models' training and inference and the
combination P_l x P_r (eqs 5-6, 5-10 .. 5-12, :mod:`workers.mcrf`). This module
holds the trained model (:class:`ClassifierModel`: the sub-models with the
class map and feature names), its file format and thin wrappers that check a
block's features against the model before the workers classify it.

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
super-voxels (:func:`workers.mcrf_inputs.point_graph_inputs`). Models without
it (written before it existed) still load; asking them for ``point`` is an
error that says to retrain.

With ``[mcrf] refine = true`` the points of doubtful super-voxels are
classified again by the point-level CRF with the super-voxel posteriors as
priors (:mod:`workers.refine`, beyond the thesis; :func:`refine_block`).
"""

from __future__ import annotations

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
from workers.crf import CRFWeights
from workers.features import EigenFeatures
from workers.mcrf import (
    FitMap,
    MCRFModels,
    MCRFParams,
    SubModel,
    classify_points,
    classify_supervoxels,
    fit_mcrf,
    inference_params,
)
from workers.mcrf_inputs import (
    BlockInputs,
    block_inputs,
    point_graph_inputs,
    point_subgraph_inputs,
)
from workers.neighbours import knn
from workers.refine import point_posteriors, refine_marginals, refined_points, select_supervoxels
from workers.supervoxels import Supervoxels

__all__ = [
    "MODEL_VERSION",
    "ClassifierModel",
    "check_features",
    "classify_block",
    "fit_model",
    "load_model",
    "refine_block",
    "save_model",
]

MODEL_VERSION = 3  # 2: context features and quantile bins; 3: verticality features (vert, zshare)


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

    @property
    def submodels(self) -> MCRFModels:
        """The sub-models, as the workers take them."""
        return MCRFModels(self.regional, self.regional_lr, self.local, self.point)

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
        # a file written before the cylinder features existed has none (not the default)
        params=MCRFParams.from_dict({"cylinder_scales": [], **meta["params"]}),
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


# -------------------------------------------------------------- inference
def check_features(model: ClassifierModel, bi: BlockInputs, where: str) -> None:
    """Raise :class:`InputError` when the block's region features are not the model's.

    Parameters
    ----------
    model : ClassifierModel
    bi : BlockInputs
        The block's inputs (:func:`workers.mcrf_inputs.block_inputs`).
    where : str
        Names the block in the message.
    """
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
    stats: dict[str, Any] | None = None,
    core: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per point: model class index (-1 none), confidence, and per super-voxel marginals.

    With the point-level CRF (``model = "point"``) the marginals returned are
    those of the points, shape (n, C). With ``[mcrf] refine`` the labels and
    confidences of the refined points are the refinement's (:func:`refine_block`;
    the marginals stay the super-voxels'), and ``stats``, when given, receives its
    counts (over the ``core`` points when given) and seconds.
    """
    if model.params.model == "point":
        return _classify_points(model, xyz, nrgb=nrgb if model.colour else None, where=where)
    nrgb_m = nrgb if model.colour else None
    bi = block_inputs(
        xyz, sv, nrgb=nrgb_m, params=inference_params(model.params), rng=rng, eigen=eigen,
    )  # fmt: skip
    check_features(model, bi, where)
    lab, conf, P = classify_supervoxels(
        bi, sv, xyz.shape[0], model.params, model.submodels, model.class_map.n_classes
    )
    if model.params.refinement.refine:
        lab, conf, st = refine_block(
            model, xyz, sv, lab, conf, P, nrgb=nrgb_m, eigen=eigen, where=where, core=core
        )
        if stats is not None:
            stats.update(st)
    return lab, conf, P


def refine_block(
    model: ClassifierModel,
    xyz: np.ndarray,
    sv: Supervoxels,
    label: np.ndarray,
    confidence: np.ndarray,
    P: np.ndarray,
    *,
    nrgb: np.ndarray | None,
    eigen: EigenFeatures | None = None,
    where: str = "block",
    core: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """The point-level refinement of a block's super-voxel labels (:mod:`workers.refine`).

    Parameters
    ----------
    model : ClassifierModel
        With its point-level CRF (``model.point``).
    xyz : (n, 3) float array
    sv : Supervoxels
    label, confidence : (n,) arrays
        The super-voxel classification (eq 5-12).
    P : (m, C) float array
        The super-voxel posteriors.
    nrgb : (n, 3) float array or None
        Normalised RGB when the model uses colour.
    eigen : EigenFeatures, optional
        The super-voxels' eigenvalues (the linearity criterion).
    where : str
    core : (n,) bool array, optional
        The points the counts are over (default: all).

    Returns
    -------
    label : (n,) int64
    confidence : (n,) float32
    stats : dict
        ``refine_points`` (points refined), ``refine_changed`` (of them, points
        whose label changed), ``refine_supervoxels`` (super-voxels selected) and
        ``refine_seconds``.
    """
    t0 = time.perf_counter()
    if model.point is None:
        raise InputError(
            f"{where}: [mcrf] refine needs the model's point-level CRF; this model was "
            "trained before it existed: retrain it with `urbanmodel train`, or run without "
            "the refinement ([mcrf] refine = false)"
        )
    prm = model.params
    rp = prm.refinement
    n = xyz.shape[0]
    lab = np.asarray(label, dtype=np.int64).copy()
    conf = np.asarray(confidence, dtype=np.float32).copy()
    stats: dict[str, Any] = {
        "refine_points": 0, "refine_changed": 0, "refine_supervoxels": 0,
        "refine_seconds": 0.0,
    }  # fmt: skip
    if n == 0 or sv.n_supervoxels == 0:
        stats["refine_seconds"] = round(time.perf_counter() - t0, 6)
        return lab, conf, stats
    p = np.asarray(xyz, dtype=np.float64)
    kk = min(prm.neighbours + 1, n)
    edges = np.zeros((0, 2), np.int64)
    if rp.refine_boundary and kk > 1:
        near = knn(p, k=kk, backend="pgeof").indices.reshape(n, kk)
        edges = np.c_[np.repeat(np.arange(n), kk), near.reshape(-1)]
    sel = select_supervoxels(
        P, sv.indptr, sv.members, lab, edges, rp, primary=sv.primary,
        eigenvalues=eigen.eigenvalues if eigen is not None else None,
    )  # fmt: skip
    pts = refined_points(sel.supervoxels, sv.indptr, sv.members, n)
    if pts.size:
        x, names, nodes, e = point_subgraph_inputs(
            p, pts, nrgb=nrgb, params=prm, ring=rp.refine_ring
        )
        if tuple(names) != model.point_names:
            raise InputError(
                f"{where}: the model's point features are {list(model.point_names)}; this "
                f"block has {names} (use a model trained with the same [mcrf] colour setting)"
            )
        prior = np.full((nodes.size, P.shape[1]), 1.0 / P.shape[1])
        prior[: pts.size] = point_posteriors(P, sv.indptr, sv.members, pts)
        fixed = None
        if nodes.size > pts.size:
            fixed = np.r_[np.full(pts.size, -1, np.int64), lab[nodes[pts.size :]]]
        M = refine_marginals(model.point, x, e, prior, rp, prm.crf, fixed=fixed)[: pts.size]
        new = M.argmax(axis=1)
        counted = np.ones(pts.size, bool) if core is None else np.asarray(core)[pts]
        stats["refine_changed"] = int(((new != lab[pts]) & counted).sum())
        stats["refine_points"] = int(counted.sum())
        lab[pts] = new
        conf[pts] = M.max(axis=1).astype(np.float32)
    stats["refine_supervoxels"] = sel.counts["selected"]
    stats["refine_seconds"] = round(time.perf_counter() - t0, 6)
    return lab, conf, stats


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
    return classify_points(model.point, x, edges, model.params.crf)


# --------------------------------------------------------------- training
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
    fit: FitMap | None = None,
    seed: int = 0,
) -> ClassifierModel:
    """Fit the regional CRF, its logistic regression, the local CRF (eq 5-10) and,
    given ``point_graph``, the point-level CRF baseline (:func:`workers.mcrf.fit_mcrf`).

    Parameters
    ----------
    region, points, point_graph : list of (x, y, edges)
        Per block the training graphs of the ``mcrf_train`` stage (labels are class
        indices of ``class_map``, -1 unlabelled).
    class_map : ClassMap
    params : MCRFParams
    colour : bool
        The features include the mean normalised RGB.
    region_names, point_names : list of str
        The feature names (:func:`workers.mcrf_inputs.feature_names`).
    config, info : dict
        Stored in the model file; ``info`` gains the training counts and the fit time.
    fit : FitMap, optional
        Runs the sub-models' fits (default: one after the other here;
        :func:`pipeline.model.train.cluster_fit`: as tasks on a Dask cluster).
    seed : int, default 0
        The job's seed: it seeds the subsampling of ``params.train_ratio``.

    Returns
    -------
    ClassifierModel

    Raises
    ------
    InputError
        No labelled super-voxel (the labels do not match the class map).
    """
    C = class_map.n_classes
    t0 = time.perf_counter()
    if not any((np.asarray(y) >= 0).any() for _, y, _ in region):
        raise InputError(
            "no labelled super-voxel to train on: the inputs' labels do not match the class "
            f"map {class_map.name!r} (its input codes: {sorted(class_map.mapping)[:20]})"
        )
    subs, counts = fit_mcrf(region, points, C, params, point_graph=point_graph, fit=fit, seed=seed)
    present = counts.pop("class_counts")
    info = {
        **info,
        **counts,
        "class_counts": {class_map.classes[i]: int(present[i]) for i in range(C)},
        "fit_seconds": round(time.perf_counter() - t0, 3),
    }
    return ClassifierModel(
        class_map=class_map,
        params=params,
        colour=colour,
        region_names=tuple(region_names),
        point_names=tuple(point_names),
        regional=subs.regional,
        regional_lr=subs.regional_lr,
        local=subs.local,
        config=config,
        info=info,
        point=subs.point,
    )
