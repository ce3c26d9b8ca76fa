"""The stage registry: what each per-block stage needs and provides.

A stage is a thin adapter from a :class:`BlockContext` (the block's points plus
its halo, as numpy arrays) to a ``workers`` function. It declares the context
fields it ``needs`` and those it ``provides``; the graph builder checks a chain
against the fields the store has and dry-runs it on an empty block before any
task is submitted. Per-point outputs are computed for core and halo points and
kept for the core points only; per-division outputs cover the block's divisions.

Stages: ``division_stats`` (count, bounds, density per division, 5.5),
``normalised_rgb`` (eq 2-3), ``supervoxels`` (Algorithm 4-1, eqs 4-1 .. 4-4)
and ``features`` (TLS normals eq 3-3, normalised saliency eq 3-2, over each
super-voxel when the chain has them, else over adaptive k-NN regions), ``mcrf``
(the classifier, ch. 5) and ``ransac`` (plane patches per division, 5.4).

Super-voxels across block borders: a block grows super-voxels from seeds in
its own (core) area only, over its points and its halo, until every core
point is covered. Members may be halo points, but each super-voxel belongs to
the one block that owns its seed, so none is lost or counted twice. Its id is
the store index of its seed point (unique across the job, stable for a seed).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from pipeline.classes import UNCLASSIFIED
from pipeline.engine.tiling import Grid
from pipeline.errors import ConfigError, InputError, StageError
from pipeline.model.classifier import classify_block, load_model
from pipeline.model.classmaps import ClassMap
from workers.colour import normalised_rgb
from workers.covariance import region_covariance
from workers.divisions import division_statistics
from workers.features import EigenFeatures, PointFeatureParams, point_features
from workers.hansen_planes import HansenParams, hansen_planes
from workers.mcrf import MCRFParams
from workers.mcrf_inputs import block_inputs, point_training_arrays, training_arrays
from workers.neighbours import Neighbourhoods, knn
from workers.normals import orient_mst, orient_up
from workers.patch_support import PatchSupport, SupportParams, patch_support
from workers.ransac_planes import PlanePatches, RansacParams, patch_outlines, ransac_planes
from workers.saliency import normalised_saliency
from workers.supervoxels import SupervoxelParams, Supervoxels, supervoxels

__all__ = [
    "STAGES",
    "BlockContext",
    "ClassifierRun",
    "ClassifierTraining",
    "Extras",
    "RansacRun",
    "Stage",
    "StageParams",
    "check_chain",
    "context_fields",
    "empty_context",
    "output_fill",
    "run_chain",
]


@dataclass(frozen=True)
class ClassifierRun:
    """The classifier as the ``mcrf`` stage runs it.

    model_path : str
        The model file (``[mcrf] model_file`` or the packaged one).
    model_sha : str or None
        Its content hash (a retrained model at the same path re-runs the blocks).
    params : MCRFParams or None
        The model file's parameters with the run's inference-time keys over them
        (``MCRFConfig.inference_params``); None when the file does not exist yet.
    """

    model_path: str
    model_sha: str | None
    params: MCRFParams | None


@dataclass(frozen=True)
class ClassifierTraining:
    """What the ``mcrf_train`` stage draws its training graphs with."""

    params: MCRFParams
    class_map: ClassMap
    colour: bool


@dataclass(frozen=True)
class RansacRun:
    """The ``ransac`` stage's settings (``[ransac]``, sigma resolved by the config)."""

    method: str
    params: RansacParams
    hansen: HansenParams
    planar_codes: tuple[int, ...]
    support: SupportParams = field(default_factory=SupportParams)


@dataclass(frozen=True)
class StageParams:
    """The parameters every block task gets, as the workers' own parameter objects."""

    supervoxels: SupervoxelParams = field(default_factory=SupervoxelParams)
    features: PointFeatureParams = field(default_factory=PointFeatureParams)
    ransac: RansacRun = field(
        default_factory=lambda: RansacRun("thesis", RansacParams(), HansenParams(), (6, 11, 2))
    )
    mcrf: ClassifierRun | None = None
    mcrf_train: ClassifierTraining | None = None

    def fingerprint(self, stages: Sequence[str]) -> dict[str, Any]:
        """What the results of a chain of ``stages`` depend on (JSON values)."""
        out: dict[str, Any] = {}
        if "supervoxels" in stages:
            out["supervoxels"] = self.supervoxels.to_dict()
        if "features" in stages:
            out["features"] = self.features.to_dict()
        if "ransac" in stages:
            r = self.ransac
            out["ransac"] = {
                "method": r.method,
                "params": r.params.to_dict(),
                "hansen": r.hansen.to_dict() if r.method == "hansen" else None,
                "planar_codes": list(r.planar_codes),
                "support": r.support.to_dict() if r.method == "thesis" else None,
            }
        if "mcrf" in stages and self.mcrf is not None:
            m = self.mcrf
            p = m.params.to_dict() if m.params is not None else None
            out["mcrf"] = {"model_path": m.model_path, "model_sha": m.model_sha, "params": p}
        if "mcrf_train" in stages and self.mcrf_train is not None:
            t = self.mcrf_train
            out["mcrf_train"] = {
                "params": t.params.to_dict(), "class_map": t.class_map.to_dict(),
                "colour": t.colour,
            }  # fmt: skip
        return out


@dataclass
class Extras:
    """Block results that are not per point, handed from one stage to the next.

    A stage declares the extras it ``needs`` (checked with the chain) and those it
    ``provides``; ``features`` and ``mcrf`` also use ``supervoxel_eigen`` when an
    earlier ``features`` stage left it.
    """

    supervoxels: Supervoxels | None = None
    supervoxel_eigen: EigenFeatures | None = None


EXTRAS = tuple(f.name for f in fields(Extras))


@dataclass
class BlockContext:
    """A block's points (core first, then halo) and what stages added.

    ``fields`` always holds ``xyz`` (n, 3), ``core`` (n,) bool,
    ``division`` (n,) int64 (block-major ordinal; halo points carry their own
    division's ordinal) and ``pid`` (n,) int64 (each point's index in the
    store), plus whichever of ``rgb``, ``intensity`` and ``truth`` (the
    inputs' classification, the store's ``label``) the store has. Stages add
    their ``provides`` fields (``label`` is the mCRF's predicted class, as in
    ``points.laz``). ``extras`` carries results that are not per point;
    ``stats`` the block's scalar counts and seconds a stage reports (the ``mcrf``
    stage's refinement: ``refine_points``, ``refine_seconds``, ...), stored with
    the block's state and summed in ``report.json``.
    """

    block: int
    grid: Grid
    n_core: int
    fields: dict[str, np.ndarray]
    rng: np.random.Generator
    params: StageParams = field(default_factory=StageParams)
    extras: Extras = field(default_factory=Extras)
    stats: dict[str, float] = field(default_factory=dict)

    @property
    def divisions(self) -> tuple[int, int]:
        return self.grid.block_divisions(self.block)


#: store field -> context field (the inputs' classes are the context's ``truth``)
CONTEXT_NAMES = {"label": "truth"}
INPUT_FIELDS = ("rgb", "intensity", "truth")


def context_fields(store_fields: Sequence[str]) -> set[str]:
    """The input fields a block context has for a store with ``store_fields``."""
    return {CONTEXT_NAMES.get(f, f) for f in store_fields} & set(INPUT_FIELDS)


StageFn = Callable[[BlockContext], dict[str, np.ndarray]]


def output_fill(name: str, dtype: Any) -> float | int:
    """The value a per-point output holds where a point has none (a moving or
    withheld point, a block that failed): -1 for ids and labels, 0 for unsigned and
    boolean arrays, NaN for real numbers, and ``classification`` 1 = unclassified."""
    if name == "classification":
        return UNCLASSIFIED
    kind = np.dtype(dtype).kind
    return -1 if kind == "i" else (0 if kind in "ub" else float("nan"))


@dataclass(frozen=True)
class Stage:
    """A per-block stage.

    Attributes
    ----------
    name : str
    needs : tuple of str
        Context fields read.
    provides : tuple of str
        Context fields added (per point, length n) for later stages.
    point_outputs : tuple of str
        Provided per-point fields stored (core points only) in the block group.
    division_outputs : tuple of str
        Per-division arrays (length = the block's divisions) stored.
    laz_dims : tuple of (name, dtype)
        Point outputs written as extra dimensions of ``points.laz``.
    table_outputs : tuple of str
        Arrays of any length (one row per item the block owns, e.g. its
        super-voxels) stored in the block group and gathered into a job-wide
        table after the graph (``pipeline.outputs.merge_tables``).
    needs_extras, provides_extras : tuple of str
        :class:`Extras` read (an earlier stage must provide them) and set.
    run : callable
        ``run(ctx) -> dict`` of the provided, division and table outputs.
    """

    name: str
    needs: tuple[str, ...]
    provides: tuple[str, ...]
    run: StageFn
    point_outputs: tuple[str, ...] = ()
    division_outputs: tuple[str, ...] = ()
    laz_dims: tuple[tuple[str, str], ...] = ()
    table_outputs: tuple[str, ...] = ()
    needs_extras: tuple[str, ...] = ()
    provides_extras: tuple[str, ...] = ()


# ------------------------------------------------------------------ stages
def _division_stats(ctx: BlockContext) -> dict[str, np.ndarray]:
    first, last = ctx.divisions
    core = ctx.fields["core"]
    st = division_statistics(
        ctx.fields["xyz"][core],
        ctx.fields["division"][core] - first,
        n_divisions=last - first,
        area=ctx.grid.dx * ctx.grid.dy,
    )
    return {
        "division_count": st.count,
        "division_mins": st.mins,
        "division_maxs": st.maxs,
        "division_density": st.density,
    }


def _normalised_rgb(ctx: BlockContext) -> dict[str, np.ndarray]:
    return {"nrgb": normalised_rgb(ctx.fields["rgb"])}


SUPERVOXEL_TABLE = (
    "sv_id",
    "sv_seed",
    "sv_radius",
    "sv_count",
    "sv_division",
    "sv_iterations",
)
SV_FEATURE_TABLE = ("sv_normal", "sv_saliency", "sv_eigenvalues")


def _supervoxels(ctx: BlockContext) -> dict[str, np.ndarray]:
    """Algorithm 4-1 over the block and its halo, seeded from core points only."""
    f = ctx.fields
    sv = supervoxels(
        f["xyz"], f.get("rgb"), params=ctx.params.supervoxels, eligible=f["core"], rng=ctx.rng
    )
    ctx.extras.supervoxels = sv
    ids = f["pid"][sv.seeds]
    primary = np.full(sv.primary.shape[0], -1, dtype=np.int64)
    has = sv.primary >= 0
    primary[has] = ids[sv.primary[has]]
    return {
        "supervoxel": primary,
        "sv_id": ids,
        "sv_seed": f["xyz"][sv.seeds],
        "sv_radius": sv.radius,
        "sv_count": sv.counts.astype(np.int64),
        "sv_division": f["division"][sv.seeds],
        "sv_iterations": sv.iterations,
    }


FEATURE_DIMS = ("normal_x", "normal_y", "normal_z", "clutterness", "surfaceness", "curveness")


def supervoxel_features(
    xyz: np.ndarray, sv: Supervoxels, params: PointFeatureParams
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eigenvalues, oriented TLS normals and normalised saliency of each super-voxel.

    The super-voxel is the support region (thesis 3.2 with the adaptive size
    of ch. 4): its members' covariance, centred on its seed, and r its radius.
    """
    nb = Neighbourhoods(sv.indptr, sv.members, sv.radius)
    seeds = xyz[sv.seeds]
    rc = region_covariance(xyz, neighbourhoods=nb, centres=seeds)
    w = rc.eigenvalues
    nrm = rc.normals
    if params.orientation == "mst" and sv.n_supervoxels > 1:
        nrm = orient_mst(seeds, nrm, neighbourhoods=knn(seeds, k=min(8, sv.n_supervoxels)))
    else:
        nrm = orient_up(nrm)
    return w, nrm, normalised_saliency(w, sv.radius)


def _features(ctx: BlockContext) -> dict[str, np.ndarray]:
    """TLS normals (eq 3-3) and normalised saliency (eq 3-2) of every point.

    With super-voxels (an earlier ``supervoxels`` stage) each super-voxel is a
    support region and each point takes the features of its primary
    super-voxel; halo points no super-voxel of the block covers get NaN (they
    are never stored). Without them the regions are adaptive k-NN ones
    spanning core and halo points. Either way features near block borders see
    across them.
    """
    params = ctx.params.features
    sv = ctx.extras.supervoxels
    out: dict[str, np.ndarray] = {}
    if sv is not None:
        w, nrm_sv, sal_sv = supervoxel_features(ctx.fields["xyz"], sv, params)
        ctx.extras.supervoxel_eigen = EigenFeatures(w, nrm_sv, sv.radius, sal_sv)
        out["sv_normal"] = nrm_sv.astype(np.float32)
        out["sv_saliency"] = sal_sv.astype(np.float32)
        out["sv_eigenvalues"] = w
        has = sv.primary >= 0
        normals = np.full((sv.primary.shape[0], 3), np.nan)
        sal = np.full((sv.primary.shape[0], 3), np.nan)
        normals[has] = nrm_sv[sv.primary[has]]
        sal[has] = sal_sv[sv.primary[has]]
    else:
        ef = point_features(ctx.fields["xyz"], params=params)
        normals, sal = ef.normals, ef.saliency
        z = np.zeros((0, 3), dtype=np.float32)
        out.update(sv_normal=z, sv_saliency=z, sv_eigenvalues=np.zeros((0, 3)))
    out["normal"] = normals
    for j, d in enumerate(FEATURE_DIMS[:3]):
        out[d] = normals[:, j].astype(np.float32)
    for j, d in enumerate(FEATURE_DIMS[3:]):
        out[d] = sal[:, j].astype(np.float32)
    return out


MCRF_DIMS = (("label", "int16"), ("confidence", "float32"), ("classification", "uint8"))
CRF_TABLES = (
    "crf_region_x",
    "crf_region_y",
    "crf_region_edges",
    "crf_point_x",
    "crf_point_y",
    "crf_point_edges",
    "crf_pt_x",
    "crf_pt_y",
    "crf_pt_edges",
)


def _nrgb(ctx: BlockContext) -> np.ndarray | None:
    f = ctx.fields
    if "nrgb" in f:
        return f["nrgb"]
    return normalised_rgb(f["rgb"]) if "rgb" in f else None


def _mcrf(ctx: BlockContext) -> dict[str, np.ndarray]:
    """The mCRF (ch. 5): class index, confidence and LAS code of every point.

    With ``[mcrf] refine`` the doubtful super-voxels' points are refined by the
    point-level CRF (:func:`pipeline.model.classifier.refine_block`); its counts
    over the core points and its seconds go to ``ctx.stats``.
    """
    run = ctx.params.mcrf
    if run is None:
        raise StageError("stage 'mcrf' has no classifier settings (StageParams.mcrf)")
    model = load_model(run.model_path)
    if run.params is not None:  # the run's inference-time keys over the file's values
        model = dataclasses.replace(model, params=run.params)
    sv = ctx.extras.supervoxels
    assert sv is not None  # needs_extras, checked with the chain
    lab, conf, P = classify_block(
        model, ctx.fields["xyz"], sv, nrgb=_nrgb(ctx), rng=ctx.rng, where=f"block {ctx.block}",
        eigen=ctx.extras.supervoxel_eigen, stats=ctx.stats, core=ctx.fields["core"],
    )  # fmt: skip
    codes = np.asarray(model.class_map.codes, dtype=np.uint8)
    cls = np.where(lab >= 0, codes[np.maximum(lab, 0)], UNCLASSIFIED).astype(np.uint8)
    return {
        "label": lab.astype(np.int16),
        "confidence": conf,
        "classification": cls,
        # per super-voxel marginals (none for the point-level CRF, whose P is per point)
        "sv_probability": (
            np.zeros((0, P.shape[1]), np.float32)
            if model.params.model == "point"
            else P.astype(np.float32)
        ),
    }


def _mcrf_train(ctx: BlockContext) -> dict[str, np.ndarray]:
    """The classifier's training data of a block (super-voxel and local graphs)."""
    tr = ctx.params.mcrf_train
    if tr is None:
        raise StageError("stage 'mcrf_train' has no training settings (StageParams.mcrf_train)")
    sv = ctx.extras.supervoxels
    assert sv is not None  # needs_extras, checked with the chain
    nrgb = _nrgb(ctx) if tr.colour else None
    bi = block_inputs(
        ctx.fields["xyz"], sv, nrgb=nrgb, params=tr.params, rng=ctx.rng,
        eigen=ctx.extras.supervoxel_eigen,
    )  # fmt: skip
    y = tr.class_map.index_of(ctx.fields["truth"])
    out = training_arrays(bi, sv, y, tr.class_map.n_classes)
    out.update(point_training_arrays(ctx.fields["xyz"], sv, y, nrgb=nrgb, params=tr.params))
    return out


PATCH_TABLE = (
    "patch_id",
    "patch_division",
    "patch_class",
    "patch_normal",
    "patch_offset",
    "patch_count",
    "patch_centroid",
    "patch_rms",
    "patch_hypotheses",
    "patch_tau",
    "patch_level",
    "patch_rectangle",
    "patch_area",
    "patch_hull_count",
    "patch_hull",
)
PATCH_ID_STRIDE = 1000  # patch id = division ordinal x this + rank in the division (< 1000)


def _ransac(ctx: BlockContext) -> dict[str, np.ndarray]:
    """Algorithm 5-1 in every division of the block's core, on its planar points.

    The classes come from the mCRF (its LAS codes) when the chain ran it, else
    from the inputs' classification. Halo points take no part: a division's
    patches belong to the block that owns it, so none is found twice. A patch's
    id is its division's ordinal x 1000 + its rank there: unique across the job
    and stable for a division. ``[ransac] method = "hansen"`` runs the thesis's
    comparison instead (one plane per voxel over every core point, whatever its
    class; ids are the store index of the patch's first point).
    """
    prm = ctx.params.ransac
    f = ctx.fields
    if "classification" in f:
        codes = f["classification"]
    elif "truth" in f:
        codes = f["truth"]
    else:
        raise StageError(
            "stage 'ransac' needs point classes: put 'mcrf' before it in [graph] stages, "
            "or give inputs with a classification"
        )
    if prm.method == "hansen":  # the comparison: all core points, voxels
        pp = hansen_planes(f["xyz"], prm.hansen, eligible=f["core"], rng=ctx.rng).patches
        # a patch's id and division: those of its first point (its store index is unique)
        first = pp.first_points()
        ids = f["pid"][first] if pp.n_patches else np.zeros(0, np.int64)
        tau = np.full(pp.n_patches, prm.hansen.ransac.tau)
        level = np.zeros(pp.n_patches, dtype=np.int64)
        division = f["division"][first] if pp.n_patches else np.zeros(0, np.int64)
    else:
        planar = np.isin(codes, np.asarray(prm.planar_codes)) & f["core"]
        # (int64 first: a uint8 code array would take -1 as 255)
        sup, division_of = _supports(ctx, np.where(planar, codes.astype(np.int64), -1))
        pp = ransac_planes(
            f["xyz"], sup.group, prm.params, rng=ctx.rng,
            tau=np.where(sup.group >= 0, sup.point_tau(), prm.params.tau),
        )  # fmt: skip
        division = division_of[pp.group]
        tau, level = sup.tau[pp.group], sup.level[pp.group]
        ids = division * PATCH_ID_STRIDE + _division_ranks(division)
        ctx.stats.update(_support_stats(sup, pp.group))
        # the table in id order (the supports are numbered by class and level)
        o = np.argsort(ids, kind="stable")
        pp = _reordered(pp, o)
        ids, division, tau, level = ids[o], division[o], tau[o], level[o]
    ol = patch_outlines(f["xyz"], pp)
    pid = np.full(pp.point_patch.shape[0], -1, dtype=np.int64)
    pid[pp.point_patch >= 0] = ids[pp.point_patch[pp.point_patch >= 0]]
    cls = pp.majority_codes(codes)  # each patch's class: the majority code of its points
    return {
        "patch": pid,
        "patch_id": ids.astype(np.int64),
        "patch_division": division,
        "patch_class": cls,
        "patch_normal": pp.normal,
        "patch_offset": pp.offset,
        "patch_count": pp.count,
        "patch_centroid": pp.centroid,
        "patch_rms": pp.rms,
        "patch_hypotheses": pp.hypotheses,
        "patch_tau": tau.astype(np.float64),
        "patch_level": level.astype(np.int64),
        "patch_rectangle": ol.rectangle,
        "patch_area": ol.area,
        "patch_hull_count": np.diff(ol.hull_indptr),
        "patch_hull": ol.hull,
    }


def _supports(ctx: BlockContext, cls: np.ndarray) -> tuple[PatchSupport, np.ndarray]:
    """The RANSAC supports of the block's planar points (``cls``: code or -1) and the
    anchor division ordinal of each (:mod:`workers.patch_support`)."""
    prm = ctx.params.ransac
    xyz = ctx.fields["xyz"]
    ix0, iy0, ix1, _ = ctx.grid.block_cells(ctx.block)
    first, _ = ctx.divisions
    m = cls >= 0
    cell = np.zeros((xyz.shape[0], 2), dtype=np.int64)
    # a core division's ordinal is the block's first + its row-major index in the block
    local = ctx.fields["division"][m] - first
    cell[m, 0] = local % (ix1 - ix0)
    cell[m, 1] = local // (ix1 - ix0)
    sup = patch_support(
        xyz, cell, cls, prm.support, sigma=prm.params.sigma, tau_factor=prm.params.tau_factor
    )
    division_of = ctx.grid.ordinal(sup.anchor[:, 0] + ix0, sup.anchor[:, 1] + iy0)
    return sup, division_of.astype(np.int64)


def _reordered(pp: PlanePatches, o: np.ndarray) -> PlanePatches:
    """The patches in the order ``o`` (a permutation), the points' indices renumbered."""
    inv = np.empty_like(o)
    inv[o] = np.arange(o.size)
    pt = pp.point_patch
    return dataclasses.replace(
        pp, normal=pp.normal[o], offset=pp.offset[o], count=pp.count[o],
        centroid=pp.centroid[o], rms=pp.rms[o], group=pp.group[o],
        hypotheses=pp.hypotheses[o], inlier_ratio=pp.inlier_ratio[o],
        point_patch=np.where(pt >= 0, inv[np.maximum(pt, 0)], -1) if o.size else pt,
    )  # fmt: skip


def _division_ranks(division: np.ndarray) -> np.ndarray:
    """Each patch's rank among the patches reported under its division (supports of
    several classes share an anchor); checked below ``PATCH_ID_STRIDE``."""
    n = division.shape[0]
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    o = np.argsort(division, kind="stable")
    d = division[o]
    first = np.r_[0, np.flatnonzero(np.diff(d)) + 1]
    rank = np.empty(n, dtype=np.int64)
    rank[o] = np.arange(n) - np.repeat(first, np.diff(np.r_[first, n]))
    if rank.max() >= PATCH_ID_STRIDE:
        raise StageError(
            f"stage 'ransac': {int(rank.max()) + 1} patches under one division, more than the "
            f"{PATCH_ID_STRIDE} a patch id can number; lower [ransac] max_planes"
        )
    return rank


def _support_stats(sup: PatchSupport, patch_group: np.ndarray) -> dict[str, float]:
    """The block's support counts for its state and ``report.json``."""
    out: dict[str, float] = {
        "ransac_supports": float(sup.n_supports),
        "ransac_support_points": float(sup.count.sum()),
        "ransac_merged_supports": float(np.count_nonzero(sup.level > 0)),
    }
    per: np.ndarray = (
        np.bincount(sup.class_of[patch_group]) if patch_group.size else np.zeros(0, np.int64)
    )
    for code, lv in sup.class_level.items():
        out[f"ransac_class{code}_level"] = float(lv)
        out[f"ransac_class{code}_patches"] = float(per[code]) if code < len(per) else 0.0
    return out


STAGES: dict[str, Stage] = {
    "division_stats": Stage(
        name="division_stats",
        needs=("xyz", "division", "core"),
        provides=(),
        run=_division_stats,
        division_outputs=("division_count", "division_mins", "division_maxs", "division_density"),
    ),
    "normalised_rgb": Stage(
        name="normalised_rgb",
        needs=("rgb",),
        provides=("nrgb",),
        run=_normalised_rgb,
        point_outputs=("nrgb",),
    ),
    "supervoxels": Stage(
        name="supervoxels",
        needs=("xyz", "core", "pid", "division"),
        provides=("supervoxel",),
        run=_supervoxels,
        point_outputs=("supervoxel",),
        laz_dims=(("supervoxel", "int64"),),
        table_outputs=SUPERVOXEL_TABLE,
        provides_extras=("supervoxels",),
    ),
    "features": Stage(
        name="features",
        needs=("xyz",),
        provides=("normal", *FEATURE_DIMS),
        run=_features,
        point_outputs=FEATURE_DIMS,
        laz_dims=tuple((d, "float32") for d in FEATURE_DIMS),
        table_outputs=SV_FEATURE_TABLE,
        provides_extras=("supervoxel_eigen",),  # when an earlier stage gave super-voxels
    ),
    "mcrf": Stage(
        name="mcrf",
        needs=("xyz", "supervoxel"),
        provides=("label", "confidence", "classification"),
        run=_mcrf,
        point_outputs=("label", "confidence", "classification"),
        laz_dims=MCRF_DIMS,
        table_outputs=("sv_probability",),
        needs_extras=("supervoxels",),
    ),
    "ransac": Stage(
        name="ransac",
        needs=("xyz", "core", "division"),
        provides=("patch",),
        run=_ransac,
        point_outputs=("patch",),
        laz_dims=(("patch", "int64"),),
        table_outputs=PATCH_TABLE,
    ),
    "mcrf_train": Stage(
        name="mcrf_train",
        needs=("xyz", "supervoxel", "truth"),
        provides=(),
        run=_mcrf_train,
        table_outputs=CRF_TABLES,
        needs_extras=("supervoxels",),
    ),
}

BASE_FIELDS = ("xyz", "core", "division", "pid")


def check_chain(
    names: Sequence[str], store_fields: Sequence[str]
) -> tuple[list[Stage], dict[str, str]]:
    """Resolve a chain; stages whose input fields are absent are skipped.

    Returns the stages to run and ``{stage: reason}`` for the skipped ones. A
    need that is neither an input field nor provided by an earlier stage of
    the chain is a configuration error.
    """
    have = set(BASE_FIELDS) | context_fields(store_fields)
    input_fields = set(INPUT_FIELDS)
    extras: set[str] = set()
    run: list[Stage] = []
    skipped: dict[str, str] = {}
    for n in names:
        if n not in STAGES:
            raise StageError(f"unknown stage {n!r}; valid: {sorted(STAGES)}")
        st = STAGES[n]
        missing = [f for f in st.needs if f not in have]
        if missing:
            absent_inputs = [f for f in missing if f in input_fields]
            if absent_inputs and len(absent_inputs) == len(missing):
                skipped[n] = f"the inputs have no {', '.join(absent_inputs)}"
                continue
            raise StageError(
                f"stage {n!r} needs {missing}, which no earlier stage of {list(names)} provides"
            )
        lacking = [e for e in st.needs_extras if e not in extras]
        if lacking:
            raise StageError(
                f"stage {n!r} needs {lacking}, which no earlier stage of {list(names)} provides"
            )
        have |= set(st.provides)
        extras |= set(st.provides_extras)
        run.append(st)
    return run, skipped


def run_chain(stages: Sequence[Stage], ctx: BlockContext) -> dict[str, np.ndarray]:
    """Run the stages on one block; returns the arrays to store for it."""
    out: dict[str, np.ndarray] = {}
    n = ctx.fields["xyz"].shape[0]
    for st in stages:
        res = st.run(ctx)
        for k in st.provides:
            if k not in res:
                raise StageError(f"stage {st.name!r} did not return its output {k!r}")
            if res[k].shape[0] != n:
                raise StageError(
                    f"stage {st.name!r} returned {k!r} with {res[k].shape[0]} rows for {n} points"
                )
            ctx.fields[k] = res[k]
        for k in st.point_outputs:
            out[k] = np.ascontiguousarray(res[k][: ctx.n_core])
        for k in st.division_outputs:
            out[k] = res[k]
        for k in st.table_outputs:
            if k not in res:
                raise StageError(f"stage {st.name!r} did not return its table {k!r}")
            out[k] = np.ascontiguousarray(res[k])
    return out


def empty_context(
    grid: Grid,
    store_fields: Sequence[str],
    block: int = 0,
    params: StageParams | None = None,
) -> BlockContext:
    """A context with zero points (and a job's stage parameters), for the dry run of a chain."""
    f: dict[str, np.ndarray] = {
        "xyz": np.zeros((0, 3)),
        "core": np.zeros(0, dtype=bool),
        "division": np.zeros(0, dtype=np.int64),
        "pid": np.zeros(0, dtype=np.int64),
    }
    if "rgb" in store_fields:
        f["rgb"] = np.zeros((0, 3), dtype=np.uint16)
    if "intensity" in store_fields:
        f["intensity"] = np.zeros(0, dtype=np.uint16)
    if "label" in store_fields:
        f["truth"] = np.zeros(0, dtype=np.int32)
    return BlockContext(block, grid, 0, f, np.random.default_rng(0), params or StageParams())


def dry_run(
    stages: Sequence[Stage],
    grid: Grid,
    store_fields: Sequence[str],
    params: StageParams | None = None,
) -> None:
    """Run a chain on an empty block before any real work.

    A chain that fails on an empty block is a bug: a :class:`StageError`. Bad
    inputs or config values (a model that needs RGB, an unknown class map) are
    the user's errors and keep their own type and message.
    """
    try:
        run_chain(stages, empty_context(grid, store_fields, params=params))
    except (InputError, ConfigError):
        raise
    except Exception as exc:
        raise StageError(
            f"stage chain {[s.name for s in stages]} fails on an empty block: {exc}"
        ) from exc
