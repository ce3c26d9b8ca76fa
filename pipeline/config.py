"""Job configuration: frozen, validated sections, TOML in and out.

Precedence is defaults < TOML file < command-line flags; the result is validated
once, then frozen and recorded in the store and the report.

Each key is declared once (:func:`workers.params.param`: default, valid values,
unit, thesis source). The algorithms' keys are declared on their ``workers``
parameter classes and *embedded* here: a section such as ``[ransac]`` is a flat
TOML table whose keys are its own (``planar_codes``, ``method``) and those of the
embedded :class:`~workers.ransac_planes.RansacParams` and
:class:`~workers.hansen_planes.HansenParams`, and the section holds those
objects, which reach the workers as they are. ``configs/default.toml`` is
written from the declarations (:func:`default_toml`) and a test keeps the
committed file equal to it.

Rules between sections live here: ``[ransac] sigma`` falls back to
``[supervoxels] sigma`` (:meth:`JobConfig.ransac_params`), and the classifier's
inference-time keys apply over the model file's values
(:meth:`MCRFConfig.inference_params`).
"""

from __future__ import annotations

import dataclasses
import os
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, ClassVar, Self

from dask.utils import parse_bytes

from pipeline.engine.cluster import check_tls_files
from pipeline.errors import ConfigError
from pipeline.io.readers import ASCII_FIELDS
from workers.colour_mapping import ColourParams
from workers.errors import ParameterError
from workers.features import PointFeatureParams
from workers.hansen_planes import HansenParams
from workers.igmm import IgmmParams
from workers.igmm_regions import RegionParams
from workers.mcrf import MODELS, MCRFParams
from workers.occlusion_scans import ScanOcclusionParams
from workers.params import (
    Declaration,
    Params,
    choice,
    default_of,
    flag,
    integer,
    list_of,
    number,
    optional,
    param,
    text,
)
from workers.params import Valid as _Valid
from workers.patch_support import SupportParams
from workers.pcm import PcmParams
from workers.ransac_planes import RansacParams
from workers.supervoxels import SupervoxelParams

__all__ = [
    "DEFAULT_CHAIN",
    "STAGE_NAMES",
    "ColourMappingConfig",
    "GraphConfig",
    "GridConfig",
    "IngestConfig",
    "JobConfig",
    "MCRFConfig",
    "OcclusionConfig",
    "OutputConfig",
    "PlanesConfig",
    "RansacConfig",
    "RecordingConfig",
    "Section",
    "default_toml",
    "embed",
    "load_config",
]

#: the default per-block stage chain, in order, and every registered stage
#: (``pipeline.engine.stages`` registers them; a test keeps the names equal)
DEFAULT_CHAIN = ("division_stats", "normalised_rgb", "supervoxels", "features", "mcrf", "ransac")
STAGE_NAMES = (*DEFAULT_CHAIN, "mcrf_train")

_LAS_CODE = integer(0, 255)


# ------------------------------------------------------------------ sections
@dataclass(frozen=True)
class _Embed:
    exclude: tuple[str, ...]
    rename: tuple[tuple[str, str], ...]
    prefix: str


def embed(
    cls: type[Params],
    *,
    exclude: tuple[str, ...] = (),
    rename: Mapping[str, str] | None = None,
    prefix: str = "",
) -> Any:
    """A section field holding a ``workers`` parameter object whose keys sit flat in
    the section's TOML table (``prefix`` + key, or ``rename[key]``; nested
    parameter objects are flattened too). Excluded keys keep their declared
    default and are not configurable."""
    md = {"embed": _Embed(tuple(exclude), tuple((rename or {}).items()), prefix)}
    return field(default_factory=cls, metadata=md)


def _leaves(cls: type[Params], path: tuple[str, ...] = ()) -> list[tuple[tuple[str, ...], Any]]:
    """(path, Field) of every declared key of ``cls``, nested objects flattened."""
    out: list[tuple[tuple[str, ...], Any]] = []
    for f in fields(cls):  # type: ignore[arg-type]
        if "valid" in f.metadata:
            out.append(((*path, f.name), f))
        else:
            d = default_of(f)
            if isinstance(d, Params):
                out.extend(_leaves(type(d), (*path, f.name)))
    return out


_KEY_MAPS: dict[type, dict[str, tuple[str, ...]]] = {}


class Section(Params):
    """A TOML table: the section's own declared keys plus its embedded ones, flat."""

    ERROR: ClassVar[type[Exception]] = ConfigError

    @classmethod
    def key_map(cls) -> dict[str, tuple[str, ...]]:
        """TOML key -> attribute path (``("ransac", "tau_factor")`` for an embedded key).

        Derived once per class from its fields (every to_dict/from_dict reads it)."""
        cached = _KEY_MAPS.get(cls)
        if cached is None:
            cached = _KEY_MAPS[cls] = cls._build_key_map()
        return cached

    @classmethod
    def _build_key_map(cls) -> dict[str, tuple[str, ...]]:
        out: dict[str, tuple[str, ...]] = {}
        for f in fields(cls):  # type: ignore[arg-type]
            if "valid" in f.metadata:
                out[f.name] = (f.name,)
            elif "embed" in f.metadata:
                e: _Embed = f.metadata["embed"]
                ren = dict(e.rename)
                for path, _ in _leaves(type(default_of(f))):
                    inner = path[-1]
                    if path[0] in e.exclude or inner in e.exclude:
                        continue
                    key = ren.get(inner, e.prefix + inner)
                    if key in out:
                        raise TypeError(f"[{cls.SECTION}] key {key!r} declared twice")
                    out[key] = (f.name, *path)
        return out

    def to_dict(self) -> dict[str, Any]:
        """Flat ``{TOML key: value}``; ``None`` (not set) left out, tuples as lists."""
        out: dict[str, Any] = {}
        for key, path in self.key_map().items():
            v: Any = self
            for p in path:
                v = getattr(v, p)
            if v is None:
                continue  # TOML has no null: absent means "not set"
            out[key] = list(v) if isinstance(v, tuple) else v
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Self:
        if not isinstance(d, Mapping):
            raise ConfigError(f"config [{cls.SECTION}] must be a table, got {d!r}")
        km = cls.key_map()
        unknown = set(d) - set(km)
        if unknown:
            raise ConfigError(
                f"[{cls.SECTION}] unknown key(s) {sorted(unknown)}; valid keys: {sorted(km)}"
            )
        own: dict[str, Any] = {}
        nested: dict[str, dict[str, Any]] = {}
        for key, value in d.items():
            path = km[key]
            if len(path) == 1:
                own[key] = value
                continue
            tgt = nested.setdefault(path[0], {})
            for p in path[1:-1]:
                tgt = tgt.setdefault(p, {})
            tgt[path[-1]] = value
        fs = {f.name: f for f in fields(cls)}  # type: ignore[arg-type]
        for name, sub in nested.items():
            pcls = type(default_of(fs[name]))
            try:
                own[name] = pcls.from_dict(sub)
            except ParameterError as exc:
                raise ConfigError(cls._toml_names(name, str(exc))) from None
        return cls(**own)

    @classmethod
    def _toml_names(cls, name: str, msg: str) -> str:
        """An embedded object's message with its key named as the TOML table names it."""
        sub = type(default_of(next(f for f in fields(cls) if f.name == name)))  # type: ignore[arg-type]
        for key, path in cls.key_map().items():
            if path[0] == name and key != path[-1]:
                msg = msg.replace(f"] {path[-1]} =", f"] {key} =")
        return msg.replace(f"[{sub.SECTION}]", f"[{cls.SECTION}]")

    @classmethod
    def declarations(cls) -> list[Declaration]:
        """Every key of the table with its declaration, in TOML order."""
        out = []
        fs = {f.name: f for f in fields(cls)}  # type: ignore[arg-type]
        for key, path in cls.key_map().items():
            if len(path) == 1:
                f = fs[key]
                dflt = default_of(f)
            else:  # the embedded default object's value (a nested object may set its own)
                emb = default_of(fs[path[0]])
                f = dict(_leaves(type(emb)))[path[1:]]
                dflt = emb
                for p in path[1:]:
                    dflt = getattr(dflt, p)
            md = f.metadata
            out.append(
                Declaration(cls.SECTION, key, dflt, md["valid"], md["unit"], md["source"],
                            md["doc"], md["inference"])
            )  # fmt: skip
        return out


@dataclass(frozen=True)
class GridConfig(Section):
    """The division grid (thesis 5.5: the scan's xy bounding box cut into N x N
    divisions; the thesis ran 100x100, 200x200 and 400x400)."""

    SECTION: ClassVar[str] = "grid"
    divisions: int = param(
        400, integer(1, 4096), source="5.5", doc="N of the N x N division grid over the job's xy box."
    )  # fmt: skip
    division_size: float | None = param(
        None, optional(number(0, lo_open=True)), unit="metres", source="5.5",
        doc="Square divisions of this side instead of N x N.",
    )  # fmt: skip
    block: int = param(
        0, integer(0, 1024), unit="divisions", source="5.5",
        doc="Block side: one Dask task, one zarr writer and one resume state per block; "
        "0 = auto from block_points (and at least 4 halos wide; a job of fewer than "
        "4 x block_points points gets about 4 blocks of >= 25,000 points where they are "
        ">= 16 halos wide; the side is evened out so the last block of a row is not a "
        "sliver; a larger job's side is balanced on its division counts).",
    )  # fmt: skip
    block_points: int = param(
        150_000, integer(1_000, 100_000_000), unit="points", source="5.5",
        doc="Mean points per block when block = 0.",
    )  # fmt: skip
    halo: float = param(
        2.0, number(0, 1000), unit="metres", source="5.5",
        doc="Neighbouring points each block task reads, so stages see across division "
        "borders (the thesis lost 5.8 accuracy points at 400x400 without it).",
    )  # fmt: skip


@dataclass(frozen=True)
class IngestConfig(Section):
    """Streaming ingest of the registered scans into the zarr store."""

    SECTION: ClassVar[str] = "ingest"
    chunk_points: int = param(
        2_000_000, integer(10_000, 100_000_000), unit="points", source="beyond the thesis",
        doc="Points read per chunk: bounds the ingest's memory, not the scan size.",
    )  # fmt: skip
    zarr_chunk: int = param(
        1_048_576, integer(4096, 16_777_216), unit="points", source="beyond the thesis",
        doc="Points per zarr shard of the flat point arrays.",
    )  # fmt: skip
    on_cluster: str = param(
        "auto", choice("auto", "always", "never"), source="beyond the thesis",
        doc="Who ingests: the cluster's workers (count, scatter and shard tasks over pieces "
        "of chunk_points records of LAS/LAZ files every worker can read) or the driver "
        "(one read). auto: the workers on a [graph] scheduler of your own for a job of at "
        "least cluster_points points, else the driver (on one machine the driver's "
        "single read is faster); always: the workers whenever the inputs are LAS/LAZ; "
        "never: the driver. ASCII inputs and in-process jobs always ingest on the "
        "driver. The store is the same either way.",
    )  # fmt: skip
    cluster_points: int = param(
        8_000_000, integer(0, 10**12), unit="points", source="beyond the thesis",
        doc="The job size from which on_cluster = auto ingests on a [graph] scheduler's "
        "workers.",
    )  # fmt: skip
    ascii_columns: tuple[str, ...] | None = param(
        None, optional(list_of(choice(*sorted(ASCII_FIELDS)), min_len=3)), source="2.2",
        doc="Column names of ASCII exports (RiSCAN PRO, thesis 2.2): x y z r g b intensity "
        "label, skip for a column to ignore; absent = from a header row or the count "
        "(3: xyz, 4: +intensity, 6: +rgb, 7: +rgb intensity, 8: +label).",
    )  # fmt: skip
    ascii_scale: float = param(
        0.001, number(1e-6, 1.0), unit="metres", source="2.2",
        doc="Coordinate resolution given to ASCII inputs in points.laz.",
    )  # fmt: skip
    memory_mb: int = param(
        768, integer(0, 1_048_576), unit="MiB", source="beyond the thesis",
        doc="Scans that fit (about 90 bytes a point while sorting) are sorted in memory, "
        "larger ones spill division-range buckets to disk (0 = always spill).",
    )  # fmt: skip
    extra_points: str = param(
        "error", choice("error", "header"), source="beyond the thesis",
        doc="A LAS/LAZ file with more point records than its header's count: an error, or "
        "read to the header's count with the ignored records in report.json warnings.",
    )  # fmt: skip

    def _check(self) -> None:
        if self.ascii_columns is not None:
            cols = tuple(c.lower() for c in self.ascii_columns)
            if not {"x", "y", "z"} <= set(cols):
                raise self.invalid("ascii_columns", "is out of range; valid: it needs x, y and z")
            object.__setattr__(self, "ascii_columns", cols)


@dataclass(frozen=True)
class OcclusionConfig(Section):
    """Moving objects in repeated scans (thesis 2.2), removed before the block chain.

    The stage needs each scan's station (``urbanmodel run --manifest``); its
    points are kept in ``points.laz`` (``moving`` = 1, withheld) and left out of
    every block stage. The other keys are the worker's
    (:class:`workers.occlusion_scans.ScanOcclusionParams`).
    """

    SECTION: ClassVar[str] = "occlusion"
    enabled: Any = param(
        "auto", _Valid("any"), source="ch. 2 (occlusion removal)",
        doc='"auto": on when the job has a manifest with stations, else off (said once in '
        'the log and report.json); true: on, and a job without stations is refused; '
        "false: off. Valid: \"auto\", true or false.",
    )  # fmt: skip
    scans: ScanOcclusionParams = embed(ScanOcclusionParams)

    def _check(self) -> None:
        if not (self.enabled == "auto" or isinstance(self.enabled, bool)):
            raise self.invalid("enabled", 'is out of range; valid: "auto", true or false')


@dataclass(frozen=True)
class ColourMappingConfig(Section):
    """Colour from calibrated photos onto the points (thesis 2.1, 2.5), before the blocks.

    The photos and their cameras come from the job manifest's ``[[photo]]``
    tables; the points' ``rgb`` is written from them (the input's RGB kept where
    no photo sees a point), so the super-voxels' colour term, the colour features
    and the colour model use it. The other keys are the worker's
    (:class:`workers.colour_mapping.ColourParams`).
    """

    SECTION: ClassVar[str] = "colour_mapping"
    enabled: Any = param(
        "auto", _Valid("any"), source="2.1, 2.5 (colour mapping)",
        doc='"auto": on when the job manifest has [[photo]] tables, else off (said once in '
        "the log and report.json); true: on, and a job without photos is refused; false: "
        'off (the inputs\' RGB as they are). Valid: "auto", true or false.',
    )  # fmt: skip
    photos: ColourParams = embed(ColourParams)

    def _check(self) -> None:
        if not (self.enabled == "auto" or isinstance(self.enabled, bool)):
            raise self.invalid("enabled", 'is out of range; valid: "auto", true or false')


@dataclass(frozen=True)
class GraphConfig(Section):
    """The Dask graph and its cluster."""

    SECTION: ClassVar[str] = "graph"
    scheduler: str | None = param(
        None, optional(text()), source="beyond the thesis",
        doc="Address of an existing Dask scheduler (tcp://HOST:PORT, or tls://HOST:PORT "
        "with the TLS keys); absent = a LocalCluster sized to the machine on 127.0.0.1.",
    )  # fmt: skip
    workers: int = param(
        0, integer(0, 1024), unit="processes", source="beyond the thesis",
        doc="Local worker processes; 0 = one per core.",
    )  # fmt: skip
    threads_per_worker: int = param(
        1, integer(1, 64), unit="threads", source="beyond the thesis", doc="Threads per worker."
    )  # fmt: skip
    in_process_points: int = param(
        500_000, integer(0, 10**12), unit="points", source="beyond the thesis (issue 20)",
        doc="A job on a LocalCluster (no scheduler) with at most this many input points "
        "runs its workers as threads of the job's own process: no worker processes to "
        "start, no imports and no compiled-kernel loads per worker (about 5 s of a "
        "small job); 0 = always worker processes.",
    )  # fmt: skip
    memory_limit: str = param(
        "auto", text(), source="beyond the thesis",
        doc='Per local worker, dask syntax ("auto", "4GiB", "800MB").',
    )  # fmt: skip
    retries: int = param(
        1, integer(0, 10), source="beyond the thesis",
        doc="Retries of a failed block task before it is recorded failed.",
    )  # fmt: skip
    stages: tuple[str, ...] = param(
        DEFAULT_CHAIN, list_of(choice(*STAGE_NAMES)), source="4.3, 5.3, 5.4, 5.5",
        doc="Stage chain run on every block, in order (pipeline/engine/stages.py): "
        "division_stats (count, bounds, density per division, 5.5), normalised_rgb "
        "(eq 2-3), supervoxels (Algorithm 4-1, eqs 4-1 .. 4-4), features (TLS normals eq "
        "3-3, normalised saliency eq 3-2, over each super-voxel), mcrf (the multi-scale "
        "CRF, ch. 5: label, confidence, classification), ransac (Algorithm 5-1 per "
        "division on the planar classes: patches); mcrf_train is `urbanmodel train`'s.",
    )  # fmt: skip
    progress: bool = param(True, flag(), source="beyond the thesis", doc="Progress bar on stderr.")
    connect_timeout: float = param(
        20.0, number(1, 600), unit="seconds", source="beyond the thesis",
        doc="How long to wait for scheduler, then again for its min_workers workers.",
    )  # fmt: skip
    min_workers: int = param(
        1, integer(1, 10_000), unit="workers", source="beyond the thesis",
        doc="Workers scheduler must have within connect_timeout, else an error.",
    )  # fmt: skip
    tls_ca_file: str | None = param(
        None, optional(text()), source="beyond the thesis",
        doc="PEM CA certificate of the cluster (all three TLS keys or none; "
        "scripts/make_certs.sh makes them).",
    )  # fmt: skip
    tls_cert: str | None = param(
        None, optional(text()), source="beyond the thesis",
        doc="PEM certificate of the job (client), signed by the CA.",
    )  # fmt: skip
    tls_key: str | None = param(
        None, optional(text()), source="beyond the thesis", doc="PEM private key of tls_cert."
    )  # fmt: skip

    def _check(self) -> None:
        if self.scheduler is not None and "://" not in self.scheduler:
            raise self.invalid(
                "scheduler",
                "is out of range; valid: tcp://HOST:PORT (or tls://HOST:PORT with [graph] "
                "tls_ca_file, tls_cert and tls_key)",
            )
        check_tls_files(self.tls_ca_file, self.tls_cert, self.tls_key)
        tls = self.tls_ca_file is not None
        if self.scheduler is not None and self.scheduler.startswith("tls://") and not tls:
            raise ConfigError(
                f"[graph] scheduler = {self.scheduler!r} needs TLS: set [graph] tls_ca_file, "
                "tls_cert and tls_key (the CA certificate, the client certificate and its key; "
                "scripts/make_certs.sh makes them)"
            )
        if self.scheduler is not None and tls and not self.scheduler.startswith("tls://"):
            raise ConfigError(
                f"[graph] scheduler = {self.scheduler!r} is not encrypted but [graph] "
                "tls_ca_file, tls_cert and tls_key are set: use tls://HOST:PORT (a scheduler "
                "started with --tls-ca-file, --tls-cert, --tls-key) or unset the TLS keys"
            )
        if self.memory_limit != "auto":
            try:
                parse_bytes(self.memory_limit)
            except (ValueError, TypeError):
                raise self.invalid(
                    "memory_limit",
                    'is not a size; valid: "auto" or a size such as "4GiB" or "800MB"',
                ) from None


@dataclass(frozen=True)
class RansacConfig(Section):
    """RANSAC plane patches per division (thesis 5.4, Algorithm 5-1, eqs 5-13 .. 5-15,
    6-1), or the thesis's comparison, direct RANSAC per voxel (Hansen et al.)."""

    SECTION: ClassVar[str] = "ransac"
    planar_codes: tuple[int, ...] = param(
        (6, 11, 2), list_of(_LAS_CODE, min_len=1), unit="LAS codes", source="5.4",
        doc="The classes whose points are fitted: the mCRF's classification when the chain "
        "has the mcrf stage, else the inputs' own (the thesis's man-made, pathway, terrain).",
    )  # fmt: skip
    sigma: float | None = param(
        None, optional(number(0, 10, lo_open=True)), unit="metres", source="eq 5-15",
        doc="Noise sigma; absent = [supervoxels] sigma (the calibrated one).",
    )  # fmt: skip
    method: str = param(
        "thesis", choice("thesis", "hansen"), source="5.4",
        doc="thesis: Algorithm 5-1 on the planar classes; hansen: the thesis's comparison, "
        "one plane per fixed voxel over all points whatever their class.",
    )  # fmt: skip
    params: RansacParams = embed(RansacParams, exclude=("sigma",))
    support: SupportParams = embed(SupportParams, prefix="support_")
    hansen: HansenParams = embed(
        HansenParams, exclude=("ransac",), rename={"min_fraction": "voxel_fraction"}
    )


@dataclass(frozen=True)
class PlanesConfig(Section):
    """The global planes (thesis ch. 6): every plane patch of the job clustered by the
    modified IGMM (Algorithm 6-1, eqs 6-13 .. 6-16, appendix III)."""

    SECTION: ClassVar[str] = "planes"
    enabled: bool = param(
        True, flag(), source="ch. 6",
        doc="Cluster the patches at the end of the job (needs the ransac stage).",
    )  # fmt: skip
    method: str = param(
        "modified", choice("modified", "plain", "pcm"), source="6.3, 6.2",
        doc="modified: the thesis's IGMM with point-to-plane residuals (eqs 6-15, 6-16); "
        "plain: Rasmussen's IGMM on the patch centres; pcm: the thesis's comparison, "
        "Possibilistic C-Means on (normal, d) (eqs 6-4 .. 6-6).",
    )  # fmt: skip
    weighted: bool = param(
        True, flag(), source="beyond the thesis",
        doc="Patch centres weighted by their inliers (a plane is then the least-squares "
        "plane of its patches' points).",
    )  # fmt: skip
    min_patches: int = param(
        3, integer(1, 1_000_000), unit="patches", source="beyond the thesis",
        doc="A cluster of fewer patches is no plane: its patches and points get plane -1.",
    )  # fmt: skip
    single_task_patches: int = param(
        50_000, integer(0, 10**12), unit="patches", source="beyond the thesis (issue 22)",
        doc="The modified IGMM of a job with at most this many patches runs in one task "
        "(the single-task sampler); above it, in regions of at most region_patches patches "
        "clustered in parallel tasks and joined by a global pass (workers/igmm_regions.py; "
        "benchmarks/README.md, issue 22 item 4: the threshold's measurement). 0 = always "
        "regions. The plain model and pcm always run in one task.",
    )  # fmt: skip
    igmm: IgmmParams = embed(IgmmParams, exclude=("model",))
    regions: RegionParams = embed(RegionParams, prefix="region_")
    pcm: PcmParams = embed(PcmParams, prefix="pcm_")

    def use_regions(self, n_patches: int) -> bool:
        """Whether ``n_patches`` patches are clustered in regions."""
        return self.method == "modified" and n_patches > self.single_task_patches

    def igmm_params(self) -> IgmmParams:
        """The IGMM's parameters (``method`` picks the model)."""
        model = "plain" if self.method == "plain" else "modified"
        return dataclasses.replace(self.igmm, model=model)


@dataclass(frozen=True)
class MCRFConfig(Section):
    """The classifier (thesis ch. 5): the multi-scale CRF over super-voxels.

    The classifier's keys are the training settings of ``urbanmodel train``; a
    run uses the model file's values, except the keys declared
    ``inference=True``, which apply over them (:meth:`inference_params`).
    """

    SECTION: ClassVar[str] = "mcrf"
    model_file: str = param(
        "", text(), source="ch. 5",
        doc='A model written by urbanmodel train (.npz); "" = the packaged one that fits '
        "the inputs (with colour features when they have RGB); \"default\", \"geometry\" "
        "or \"oakland5\" (trained on Oakland part3_an, for mobile-mapping scans) name a "
        "packaged model.",
    )  # fmt: skip
    model: str = param(
        "", choice("", *MODELS), source="5.5", inference=True,
        doc='Inference model: "" = the file\'s own; local = the CRF without regional edges, '
        "regional = without local edges, lr = logistic regression (node potentials only), "
        "point = the point-level CRF without super-voxels (thesis 5.5 baseline).",
    )  # fmt: skip
    class_map: str = param(
        "", text(), source="5.5",
        doc='Training: the class map, a built-in name (thesis, oakland5) or a TOML file; '
        '"" = thesis.',
    )  # fmt: skip
    colour: bool = param(
        False, flag(), source="eq 2-3",
        doc="Training: add the mean normalised RGB to the features (needs RGB inputs).",
    )  # fmt: skip
    params: MCRFParams = embed(MCRFParams, exclude=("model",))

    def inference_params(self, stored: MCRFParams) -> MCRFParams:
        """``stored`` (a model file's parameters) with this section's inference keys over it."""
        d = stored.to_dict()
        mine = self.params.to_dict()
        km = self.key_map()
        for dec in self.declarations():
            if not dec.inference:
                continue
            path = km[dec.name]
            if path == ("model",):
                if self.model:
                    d["model"] = self.model
                continue
            tgt, src = d, mine
            for p in path[1:-1]:
                tgt, src = tgt[p], src[p]
            tgt[path[-1]] = src[path[-1]]
        return MCRFParams.from_dict(d)

    @classmethod
    def inference_keys(cls) -> list[str]:
        """The keys that apply at inference over a model file's values."""
        return [d.name for d in cls.declarations() if d.inference]

    def training_conflicts(self, stored: MCRFParams) -> list[str]:
        """Training keys this section sets (off their default) that ``stored`` differs from."""
        out = []
        here, there = self.to_dict(), _flat_mcrf(stored)
        km = self.key_map()
        for dec in self.declarations():
            if dec.inference or len(km[dec.name]) == 1 or dec.name not in there:
                continue  # the section's own keys (model_file, class_map, colour) are not the model's
            v = here.get(dec.name)
            dflt = list(dec.default) if isinstance(dec.default, tuple) else dec.default
            if v != dflt and v != there[dec.name]:
                out.append(f"{dec.name} = {v!r} (the model's: {there[dec.name]!r})")
        return out


def _flat_mcrf(p: MCRFParams) -> dict[str, Any]:
    return MCRFConfig(params=p).to_dict()


@dataclass(frozen=True)
class OutputConfig(Section):
    """Output files."""

    SECTION: ClassVar[str] = "output"
    laz: bool = param(
        True, flag(), source="beyond the thesis",
        doc="points.laz (compressed); false writes points.las.",
    )  # fmt: skip
    layout: str = param(
        "file", choice("file", "tiles"), source="beyond the thesis (issue 22)",
        doc="file: one points.laz written by the driver; tiles: one LAZ per block written "
        "by the workers (DIR/tiles/<block>.laz) and their index DIR/points.vpc. Switch to "
        "tiles above about 20 M points (README, Outputs).",
    )  # fmt: skip
    write_chunk: int = param(
        2_000_000, integer(10_000, 100_000_000), unit="points", source="beyond the thesis",
        doc="Points assembled and written per chunk (bounds the writer's memory).",
    )  # fmt: skip
    raster_cell: float = param(
        0.5, number(0, 1000), unit="metres", source="5.3",
        doc="Cell of the DTM and DSM rasters, 0 or 0.05 .. 1000; 0 = no rasters.",
    )  # fmt: skip
    dtm_codes: tuple[int, ...] = param(
        (2, 11), list_of(_LAS_CODE, min_len=1), unit="LAS codes", source="5.3",
        doc="Classes of the DTM (lowest point per cell): terrain, pathway.",
    )  # fmt: skip
    dsm_codes: tuple[int, ...] = param(
        (6, 2, 11), list_of(_LAS_CODE, min_len=1), unit="LAS codes", source="5.3",
        doc="Classes of the DSM (highest point per cell): the planar classes.",
    )  # fmt: skip
    raster_fill: int = param(
        3, integer(0, 1000), unit="cells", source="beyond the thesis",
        doc="Holes up to this many cells deep are filled from their neighbours.",
    )  # fmt: skip

    def _check(self) -> None:
        if 0 < self.raster_cell < 0.05:
            raise self.invalid("raster_cell", "is out of range; valid: 0 or 0.05 .. 1000")


@dataclass(frozen=True)
class RecordingConfig(Section):
    """The rerun recording (recording.rrd)."""

    SECTION: ClassVar[str] = "recording"
    enabled: bool = param(True, flag(), source="beyond the thesis", doc="Write recording.rrd.")
    point_budget: int = param(
        200_000, integer(0, 10_000_000), unit="points", source="beyond the thesis",
        doc="Points shown (uniform random decimation with the job seed).",
    )  # fmt: skip
    grid_every: int = param(
        0, integer(0, 4096), unit="divisions", source="5.5",
        doc="Draw every n-th division line; 0 = at most about 100 lines.",
    )  # fmt: skip
    supervoxel_region: tuple[float, ...] = param(
        (), list_of(number(), max_len=4), unit="metres", source="4.3",
        doc="[xmin, ymin, xmax, ymax] (scan coordinates) whose super-voxels are shown; "
        "[] = a square around the scan's centre holding about supervoxel_budget of them.",
    )  # fmt: skip
    supervoxel_budget: int = param(
        3000, integer(0, 1_000_000), unit="super-voxels", source="4.3",
        doc="Most super-voxels shown (0 = none).",
    )  # fmt: skip
    patch_budget: int = param(
        200_000, integer(0, 10_000_000), unit="patches", source="5.4",
        doc="Plane patches drawn as a mesh (uniform sample with the job seed; 0 = all).",
    )  # fmt: skip
    region_blocks: int = param(
        0, integer(0, 100_000), unit="blocks", source="beyond the thesis",
        doc="Also write one recording per square of region_blocks x region_blocks blocks "
        "(recordings/r<ix>_<iy>.rrd, each with the whole point budget); 0 = none.",
    )  # fmt: skip

    def _check(self) -> None:
        r = self.supervoxel_region
        if r and not (len(r) == 4 and r[0] < r[2] and r[1] < r[3]):
            raise self.invalid(
                "supervoxel_region",
                "is out of range; valid: [] or [xmin, ymin, xmax, ymax] with xmin < xmax and "
                "ymin < ymax (metres)",
            )


#: the TOML tables; [supervoxels] and [features] are the workers' parameter classes
_SECTIONS: dict[str, type[Params]] = {
    "grid": GridConfig,
    "ingest": IngestConfig,
    "occlusion": OcclusionConfig,
    "colour_mapping": ColourMappingConfig,
    "graph": GraphConfig,
    "supervoxels": SupervoxelParams,
    "features": PointFeatureParams,
    "mcrf": MCRFConfig,
    "ransac": RansacConfig,
    "planes": PlanesConfig,
    "output": OutputConfig,
    "recording": RecordingConfig,
}


@dataclass(frozen=True)
class JobConfig:
    """The whole job's configuration.

    seed : int, 0..2**63-1, default 0
        Job seed; per-block seeds derive from it and the block id.
    """

    seed: int = 0
    grid: GridConfig = field(default_factory=GridConfig)
    ingest: IngestConfig = field(default_factory=IngestConfig)
    occlusion: OcclusionConfig = field(default_factory=OcclusionConfig)
    colour_mapping: ColourMappingConfig = field(default_factory=ColourMappingConfig)
    graph: GraphConfig = field(default_factory=GraphConfig)
    supervoxels: SupervoxelParams = field(default_factory=SupervoxelParams)
    features: PointFeatureParams = field(default_factory=PointFeatureParams)
    mcrf: MCRFConfig = field(default_factory=MCRFConfig)
    ransac: RansacConfig = field(default_factory=RansacConfig)
    planes: PlanesConfig = field(default_factory=PlanesConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    recording: RecordingConfig = field(default_factory=RecordingConfig)

    SEED = integer(0, 2**63 - 1)

    def __post_init__(self) -> None:
        try:
            self.SEED.check("job", "seed", self.seed)
        except ParameterError as exc:
            raise ConfigError(str(exc)) from None

    # -------------------------------------------------------------- rules between sections
    def ransac_params(self) -> RansacParams:
        """``[ransac]``'s RANSAC parameters; sigma falls back to ``[supervoxels] sigma``."""
        sigma = self.ransac.sigma if self.ransac.sigma is not None else self.supervoxels.sigma
        return dataclasses.replace(self.ransac.params, sigma=sigma)

    def hansen_params(self) -> HansenParams:
        """``[ransac]``'s direct-RANSAC parameters, with :meth:`ransac_params` inside."""
        return dataclasses.replace(self.ransac.hansen, ransac=self.ransac_params())

    # -------------------------------------------------------------- dicts and TOML
    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"seed": self.seed}
        for name in _SECTIONS:
            out[name] = getattr(self, name).to_dict()
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> JobConfig:
        valid = {"seed", *_SECTIONS}
        unknown = set(d) - valid
        if unknown:
            raise ConfigError(
                f"unknown config section(s) {sorted(unknown)}; valid: {sorted(valid)}"
            )
        kw: dict[str, Any] = {}
        if "seed" in d:
            kw["seed"] = d["seed"]
        for name, sec in _SECTIONS.items():
            if name in d:
                if not isinstance(d[name], Mapping):
                    raise ConfigError(f"config [{name}] must be a table, got {d[name]!r}")
                try:
                    kw[name] = sec.from_dict(d[name])
                except ParameterError as exc:  # a workers class: the same message
                    raise ConfigError(str(exc)) from None
        return cls(**kw)

    def replace(self, **overrides: Any) -> JobConfig:
        """A copy with dotted overrides, e.g. ``replace(**{"grid.halo": 1.0})``."""
        d = self.to_dict()
        for key, value in overrides.items():
            if value is None:
                continue
            parts = key.split(".")
            tgt = d
            for p in parts[:-1]:
                tgt = tgt.setdefault(p, {})
            tgt[parts[-1]] = value
        return JobConfig.from_dict(d)

    def to_toml(self) -> str:
        """The configuration as TOML text (round-trips through ``load_config``)."""
        lines = [f"seed = {self.seed}", ""]
        for name in _SECTIONS:
            lines.append(f"[{name}]")
            for k, v in getattr(self, name).to_dict().items():
                lines.append(f"{k} = {toml_value(v)}")
            lines.append("")
        return "\n".join(lines)


def sections() -> dict[str, type[Params]]:
    """The TOML tables of a job configuration, in file order."""
    return dict(_SECTIONS)


def toml_value(v: Any) -> str:
    """A value as TOML text."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list | tuple):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} as TOML")


def _wrap(text: str, width: int = 88, lead: str = "# ") -> list[str]:
    words, lines, cur = text.split(), [], ""
    for w in words:
        if cur and len(lead) + len(cur) + 1 + len(w) > width:
            lines.append(lead + cur)
            cur = w
        else:
            cur = f"{cur} {w}" if cur else w
    if cur:
        lines.append(lead + cur)
    return lines


def default_toml() -> str:
    """The commented default configuration (``configs/default.toml``), from the declarations.

    Each key is preceded by its documentation: what it does, its unit, its valid
    values and the thesis equation or section it comes from; a key without a
    default (``None``) is written commented out.
    """
    out = [
        "# urbanmodel default configuration (written by `urbanmodel config`, from the",
        "# declarations in workers/ and pipeline/config.py; a test keeps them equal).",
        "# Precedence: these defaults < a TOML file given with --config < command-line",
        '# flags. Sources cite E. H. Lim, "3D Urban Modelling", Monash 2011.',
        "",
        "# Job seed, integer 0 .. 2^63-1: per-block random generators derive from (seed,",
        "# block id), so the same config and seed give byte-identical outputs.",
        "seed = 0",
    ]
    for name, sec in _SECTIONS.items():
        out += ["", f"[{name}]"]
        out += _wrap((sec.__doc__ or "").split("\n\n")[0])
        for dec in sec.declarations():
            unit = f"{dec.unit}; " if dec.unit else ""
            inf = " Applies at inference over the model file's value." if dec.inference else ""
            out += _wrap(f"{dec.doc}{inf} [{unit}{dec.valid.describe()}; {dec.source}]")
            if dec.default is None:
                out.append(f"# {dec.name} =")
            else:
                out.append(f"{dec.name} = {toml_value(dec.default)}")
    return "\n".join(out) + "\n"


def load_config(
    path: str | os.PathLike[str] | None = None, overrides: Mapping[str, Any] | None = None
) -> JobConfig:
    """Defaults < TOML file < overrides (dotted keys such as ``"grid.halo"``)."""
    data: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"config file {p} does not exist")
        try:
            data = tomllib.loads(p.read_text(encoding="utf-8"))
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise ConfigError(f"config file {p} is not valid TOML: {exc}") from exc
    try:
        cfg = JobConfig.from_dict(data)
        if overrides:
            cfg = cfg.replace(**dict(overrides))
    except ParameterError as exc:
        raise ConfigError(f"config {path or '(defaults)'}: {exc}") from exc
    except TypeError as exc:  # wrong types inside dataclass construction
        raise ConfigError(f"config {path or '(defaults)'}: {exc}") from exc
    return cfg


def as_plain(obj: Any) -> Any:
    """A section (flat TOML keys) or dataclass -> plain dict (for JSON reports)."""
    if isinstance(obj, Params):
        return obj.to_dict()
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return dataclasses.asdict(obj)
    return obj
