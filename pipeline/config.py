"""Job configuration: frozen, validated dataclasses, TOML in and out.

Precedence is defaults < TOML file < command-line flags; the result is validated
once, then frozen and recorded in the store and the report. Every key of
``configs/default.toml`` is a field here, and a test keeps the two in step.
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Self

from pipeline.errors import ConfigError
from workers.errors import ParameterError
from workers.ransac_planes import RansacParams
from workers.supervoxels import SupervoxelParams

_SV = SupervoxelParams()  # the super-voxel defaults, defined once
_RP = RansacParams()  # the RANSAC defaults

__all__ = [
    "FeaturesConfig",
    "GraphConfig",
    "GridConfig",
    "IngestConfig",
    "JobConfig",
    "OutputConfig",
    "PlanesConfig",
    "RecordingConfig",
    "load_config",
]


def _check_int(section: str, name: str, value: Any, lo: int, hi: int | None = None) -> None:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(f"[{section}] {name} = {value!r} must be an integer")
    if value < lo or (hi is not None and value > hi):
        rng = f"{lo}..{hi}" if hi is not None else f">= {lo}"
        raise ConfigError(f"[{section}] {name} = {value!r} is out of range; valid: {rng}")


def _check_float(
    section: str,
    name: str,
    value: Any,
    lo: float,
    hi: float | None = None,
    *,
    open_lo: bool = False,
) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"[{section}] {name} = {value!r} must be a number")
    v = float(value)
    bad = (v <= lo if open_lo else v < lo) or (hi is not None and v > hi) or v != v
    if bad:
        left = f"> {lo}" if open_lo else f">= {lo}"
        rng = f"{left} and <= {hi}" if hi is not None else left
        raise ConfigError(f"[{section}] {name} = {value!r} is out of range; valid: {rng}")


class _Section:
    """Mixin: dict round trip with unknown-key checking."""

    SECTION = ""

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for f in fields(self):  # type: ignore[arg-type]
            v = getattr(self, f.name)
            if v is None:
                continue  # TOML has no null: absent means "not set"
            out[f.name] = list(v) if isinstance(v, tuple) else v
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Self:
        names = {f.name for f in fields(cls)}  # type: ignore[arg-type]
        unknown = set(d) - names
        if unknown:
            raise ConfigError(
                f"[{cls.SECTION}] unknown key(s) {sorted(unknown)}; valid keys: {sorted(names)}"
            )
        kw = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        return cls(**kw)


@dataclass(frozen=True)
class GridConfig(_Section):
    """The division grid (thesis 5.5: 100x100 .. 400x400 divisions).

    divisions : int, 1..4096, default 400
        N of the N x N grid over the job's xy bounding box.
    division_size : float or None, metres, > 0
        Alternative to ``divisions``: side of a square division.
    block : int, 0..1024, default 0
        Block side in divisions; one Dask task and one zarr writer per block.
        0 = auto: blocks of about ``block_points`` points on average, and at
        least 4 halos wide.
    block_points : int, points, 1_000..100_000_000, default 150_000
        Target mean points per block when ``block = 0``.
    halo : float, metres, 0..1000, default 2.0
        Width of the border of neighbouring points each block task reads.
    """

    SECTION = "grid"
    divisions: int = 400
    division_size: float | None = None
    block: int = 0
    block_points: int = 150_000
    halo: float = 2.0

    def __post_init__(self) -> None:
        _check_int(self.SECTION, "divisions", self.divisions, 1, 4096)
        if self.division_size is not None:
            _check_float(self.SECTION, "division_size", self.division_size, 0.0, open_lo=True)
        _check_int(self.SECTION, "block", self.block, 0, 1024)
        _check_int(self.SECTION, "block_points", self.block_points, 1_000, 100_000_000)
        _check_float(self.SECTION, "halo", self.halo, 0.0, 1000.0)


@dataclass(frozen=True)
class IngestConfig(_Section):
    """Streaming ingest into the zarr store.

    chunk_points : int, points, 10_000..100_000_000, default 2_000_000
        Points read per chunk: bounds the ingest's memory, not the scan size.
    zarr_chunk : int, points, 4096..16_777_216, default 1_048_576
        Length of a zarr chunk of the flat point arrays.
    ascii_columns : tuple of str or None
        Column names of ASCII exports (x y z r g b intensity label, ``skip``
        for a column to ignore); None infers them from a header row or the
        column count (3: xyz, 4: +intensity, 6: +rgb, 7: +rgb intensity,
        8: +rgb intensity label).
    ascii_scale : float, metres, 1e-6..1, default 0.001
        Coordinate resolution of the LAS frame given to ASCII inputs.
    memory_mb : int, MiB, 0..1_048_576, default 768
        Scans that fit in this much memory (about 90 bytes a point while
        sorting) are sorted in memory; larger ones spill division-range
        buckets to disk (0 = always spill).
    extra_points : {"error", "header"}, default "error"
        A LAS/LAZ file holding more point records than its header's count:
        an error (nothing is silently dropped), or read to the header's count
        with the ignored records listed in the report's ``warnings``.
    """

    SECTION = "ingest"
    chunk_points: int = 2_000_000
    zarr_chunk: int = 1_048_576
    ascii_columns: tuple[str, ...] | None = None
    ascii_scale: float = 0.001
    memory_mb: int = 768
    extra_points: str = "error"

    def __post_init__(self) -> None:
        _check_int(self.SECTION, "memory_mb", self.memory_mb, 0, 1_048_576)
        if self.extra_points not in ("error", "header"):
            raise ConfigError(
                f"[ingest] extra_points = {self.extra_points!r} is not a mode; valid: "
                "'error', 'header'"
            )
        _check_int(self.SECTION, "chunk_points", self.chunk_points, 10_000, 100_000_000)
        _check_int(self.SECTION, "zarr_chunk", self.zarr_chunk, 4096, 16_777_216)
        _check_float(self.SECTION, "ascii_scale", self.ascii_scale, 1e-6, 1.0)
        if self.ascii_columns is not None:
            from pipeline.io.readers import ASCII_FIELDS

            cols = tuple(str(c).lower() for c in self.ascii_columns)
            bad = [c for c in cols if c not in ASCII_FIELDS]
            if bad or not {"x", "y", "z"} <= set(cols):
                raise ConfigError(
                    f"[ingest] ascii_columns = {list(self.ascii_columns)!r}: needs x, y, z and "
                    f"only names from {sorted(ASCII_FIELDS)}"
                )
            object.__setattr__(self, "ascii_columns", cols)


@dataclass(frozen=True)
class GraphConfig(_Section):
    """The Dask graph.

    scheduler : str or None
        Address of an existing scheduler (``tcp://HOST:PORT``, or
        ``tls://HOST:PORT`` with the TLS keys below); None starts a
        ``distributed.LocalCluster`` sized to the machine, listening on
        127.0.0.1 only (its dashboard too).
    workers : int, 0..1024, default 0
        Local worker processes; 0 = one per core.
    threads_per_worker : int, 1..64, default 1
    memory_limit : str, default "auto"
        Per-worker memory limit of the local cluster (dask syntax, "4GiB").
    retries : int, 0..10, default 1
        Times a failed block task is retried before it is recorded as failed.
    stages : tuple of str
        Stage chain run on every block, in order (see ``pipeline.engine.stages``).
    progress : bool, default True
        Print a progress bar on the terminal.
    connect_timeout : float, seconds, 1..600, default 20
        How long to wait for ``scheduler`` before giving up, and then again
        for its ``min_workers`` workers.
    min_workers : int, 1..10000, default 1
        Workers ``scheduler`` must have within ``connect_timeout`` seconds of
        connecting, else the job stops with an error (a local cluster starts
        its ``workers`` itself).
    tls_ca_file, tls_cert, tls_key : str or None
        PEM files: the CA certificate of the cluster, the job's (client's)
        certificate signed by it and its private key. All three or none; set,
        every connection is TLS with ``require_encryption`` (Dask's
        ``Security``): ``scheduler`` must be ``tls://``, and a local cluster
        uses TLS with this certificate too. ``scripts/make_certs.sh`` makes them.
    """

    SECTION = "graph"
    scheduler: str | None = None
    workers: int = 0
    threads_per_worker: int = 1
    memory_limit: str = "auto"
    retries: int = 1
    stages: tuple[str, ...] = (
        "division_stats",
        "normalised_rgb",
        "supervoxels",
        "features",
        "mcrf",
        "ransac",
    )
    progress: bool = True
    connect_timeout: float = 20.0
    min_workers: int = 1
    tls_ca_file: str | None = None
    tls_cert: str | None = None
    tls_key: str | None = None

    def __post_init__(self) -> None:
        from pipeline.engine.cluster import check_tls_files

        _check_float(self.SECTION, "connect_timeout", self.connect_timeout, 1.0, 600.0)
        _check_int(self.SECTION, "min_workers", self.min_workers, 1, 10_000)
        if self.scheduler is not None and not isinstance(self.scheduler, str):
            raise ConfigError(f"[graph] scheduler = {self.scheduler!r} must be an address string")
        if self.scheduler is not None and "://" not in self.scheduler:
            raise ConfigError(
                f"[graph] scheduler = {self.scheduler!r} must look like tcp://HOST:PORT "
                "(or tls://HOST:PORT with [graph] tls_ca_file, tls_cert and tls_key)"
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
        _check_int(self.SECTION, "workers", self.workers, 0, 1024)
        _check_int(self.SECTION, "threads_per_worker", self.threads_per_worker, 1, 64)
        _check_int(self.SECTION, "retries", self.retries, 0, 10)
        if not isinstance(self.memory_limit, str):
            raise ConfigError(f"[graph] memory_limit = {self.memory_limit!r} must be a string")
        if self.memory_limit != "auto":
            from dask.utils import parse_bytes

            try:
                parse_bytes(self.memory_limit)
            except (ValueError, TypeError) as exc:
                raise ConfigError(
                    f"[graph] memory_limit = {self.memory_limit!r} is not a size; valid: "
                    '"auto" or a size such as "4GiB" or "800MB"'
                ) from exc
        if not isinstance(self.progress, bool):
            raise ConfigError(f"[graph] progress = {self.progress!r} must be true or false")
        from pipeline.engine.stages import STAGES

        stages = tuple(self.stages)
        unknown = [s for s in stages if s not in STAGES]
        if unknown:
            raise ConfigError(
                f"[graph] stages: unknown stage(s) {unknown}; valid: {sorted(STAGES)}"
            )
        object.__setattr__(self, "stages", stages)


@dataclass(frozen=True)
class FeaturesConfig(_Section):
    """Per-point geometric features (thesis ch. 3) until super-voxels exist.

    k : int, points, 3..256, default 16
        Support region: the k nearest neighbours (thesis 3.2, region covariance).
    robust_iterations : int, 0..20, default 0
        Tukey reweighting passes of the TLS normal (0 = plain eq 3-3).
    orientation : str, "up" or "mst", default "up"
        Normal orientation (thesis 3.3): n_z >= 0, or Hoppe's MST propagation.
    backend : str, "pgeof" or "numpy", default "pgeof"
        pgeof's C++ k-NN then the compiled float64 eigen kernel (fast) or the
        LAPACK numpy reference; ``robust_iterations > 0`` needs "numpy".
    k_max : int, 0 or k+1..256, default 40
        Adaptive regions: per point the k in k..k_max (step ``k_step``) of least
        eigen-entropy (pgeof backend); 0 = fixed k.
    k_step : int, 1..64, default 5
    """

    SECTION = "features"
    k: int = 10
    robust_iterations: int = 0
    orientation: str = "up"
    backend: str = "pgeof"
    k_max: int = 40
    k_step: int = 5

    def __post_init__(self) -> None:
        _check_int(self.SECTION, "k", self.k, 3, 256)
        _check_int(self.SECTION, "robust_iterations", self.robust_iterations, 0, 20)
        if self.orientation not in ("up", "mst"):
            raise ConfigError(
                f'[features] orientation = {self.orientation!r}; valid: "up" or "mst"'
            )


@dataclass(frozen=True)
class SupervoxelsConfig(_Section):
    """Super-voxels (thesis 4.3, Algorithm 4-1, eqs 4-1 .. 4-4).

    k0 : int, points, 2..256, default 15
        Initial neighbourhood size (thesis: 15).
    max_iterations : int, 1..100, default 10
        Radius refinements per seed (thesis: at most 10).
    k_threshold : int, points, k0..4096, default 300
        Stop when k_new (eq 4-4) exceeds it; bounds a super-voxel's size.
    sigma : float, metres, (0, 10], default 0.0063
        Sensor noise constant of eq 4-3 (``urbanmodel calibrate``).
    d1, d2 : float, >= 0, defaults 1.63, 41.1
        Constants of eq 4-3, fitted by eq 4-6 (``urbanmodel calibrate``).
    eps : float, (0, 1], default 0.1
        Chebyshev bound (eq 4-5).
    damp : float, (0, 1], default 0.2
        Damping of the radius update (eq 4-3).
    colour : bool, default True
        The colour-variance factor of eq 4-3 (when the scan has RGB).
    r_max : float, metres, >= 0, default 0
        Radius cap; 0 = none.
    cell : float, metres, >= 0, default 0
        Grid cell of the batched seed rounds (0 = automatic); seed order only.
    """

    # the defaults are the algorithm's own (workers.supervoxels.SupervoxelParams)
    SECTION = "supervoxels"
    k0: int = _SV.k0
    max_iterations: int = _SV.max_iterations
    k_threshold: int = _SV.k_threshold
    sigma: float = _SV.sigma
    d1: float = _SV.d1
    d2: float = _SV.d2
    eps: float = _SV.eps
    damp: float = _SV.damp
    colour: bool = _SV.colour
    r_max: float = _SV.r_max
    cell: float = _SV.cell

    def __post_init__(self) -> None:
        from workers.errors import ParameterError

        try:
            SupervoxelParams.from_dict(self.to_dict())
        except (ParameterError, TypeError) as exc:
            raise ConfigError(f"[supervoxels] {exc}") from exc


@dataclass(frozen=True)
class RansacConfig(_Section):
    """RANSAC plane patches per division (thesis 5.4, Algorithm 5-1, eqs 5-13 .. 5-15, 6-1).

    planar_codes : list of int, LAS codes 0..255, default [6, 11, 2]
        The classes whose points are fitted: the mCRF's classification when the
        chain has the ``mcrf`` stage, else the inputs' own classification
        (default: the thesis's man-made, pathway and terrain).
    sigma : float or None, metres, (0, 10]
        Noise sigma; absent = the super-voxels' ``sigma`` (the calibrated one).
    tau_factor : float, (0, 100], default 1.5
        Inlier threshold tau = tau_factor x sigma (thesis: 1.5).
    confidence : float, (0, 1), default 0.99
        p of eq 5-13.
    batch : int, 1..256, default 16
        Hypotheses per division per scoring pass.
    max_hypotheses : int, batch..100000, default 500
        Cap of eq 5-13's hypotheses per plane.
    min_inliers : int, points, 3..10^6, default 10
    min_fraction : float, [0, 1], default 0.05
        Smallest patch, in points and as a share of the division's planar points.
    max_planes : int, 1..1000, default 8
        Planes per division.
    local_scale : float, metres, >= 0, default 0.5
        Kernel width of eq 6-1 for the 2nd and 3rd points (0 = uniform).
    candidates : int, 1..64, default 8
    refits : int, 1..20, default 3
    method : str, "thesis" or "hansen", default "thesis"
        ``hansen``: the thesis's comparison, direct RANSAC (Hansen et al.): one
        plane per fixed voxel over all points, whatever their class.
    voxel : float, metres, (0, 1000], default 1.0
    min_density : float, points per m^2, >= 0, default 50
    voxel_fraction : float, [0, 1], default 0.3
    max_angle : float, degrees, [0, 90], default 5
    max_offset : float, metres, >= 0, default 0.05
        ``hansen`` only: the voxel side, the density and share of its voxel a
        patch needs, and the co-planarity of touching patches that are grouped.
    """

    SECTION = "ransac"
    planar_codes: tuple[int, ...] = (6, 11, 2)
    sigma: float | None = None
    tau_factor: float = _RP.tau_factor
    confidence: float = _RP.confidence
    batch: int = _RP.batch
    max_hypotheses: int = _RP.max_hypotheses
    min_inliers: int = _RP.min_inliers
    min_fraction: float = _RP.min_fraction
    max_planes: int = _RP.max_planes
    local_scale: float = _RP.local_scale
    candidates: int = _RP.candidates
    refits: int = _RP.refits
    method: str = "thesis"
    voxel: float = 1.0
    min_density: float = 50.0
    voxel_fraction: float = 0.3
    max_angle: float = 5.0
    max_offset: float = 0.05

    def __post_init__(self) -> None:
        if self.method not in ("thesis", "hansen"):
            raise ConfigError(f'[ransac] method = {self.method!r}; valid: "thesis" or "hansen"')
        try:
            self.hansen_params(_RP.sigma)
        except (ParameterError, TypeError) as exc:
            raise ConfigError(f"[ransac] {exc}") from exc
        codes = tuple(self.planar_codes)
        if not codes or any(
            isinstance(c, bool) or not isinstance(c, int) or not 0 <= c <= 255 for c in codes
        ):
            raise ConfigError(
                f"[ransac] planar_codes = {list(codes)!r}: a non-empty list of LAS codes 0..255"
            )
        try:
            self.ransac_params(_RP.sigma)
        except (ParameterError, TypeError) as exc:
            raise ConfigError(f"[ransac] {exc}") from exc

    def ransac_params(self, default_sigma: float) -> RansacParams:
        names = {f.name for f in dataclasses.fields(RansacParams)}
        d = {k: v for k, v in self.to_dict().items() if k in names}
        d["sigma"] = self.sigma if self.sigma is not None else default_sigma
        return RansacParams.from_dict(d)

    def hansen_params(self, default_sigma: float) -> Any:
        from workers.hansen_planes import HansenParams

        return HansenParams(
            voxel=self.voxel, min_density=self.min_density, min_fraction=self.voxel_fraction,
            max_angle=self.max_angle, max_offset=self.max_offset,
            ransac=self.ransac_params(default_sigma),
        )  # fmt: skip


@dataclass(frozen=True)
class PlanesConfig(_Section):
    """The global planes (thesis ch. 6): every plane patch of the job clustered by the
    modified IGMM (Algorithm 6-1, eqs 6-13 .. 6-16, appendix III).

    enabled : bool, default true
        Cluster the patches at the end of the job (needs the ``ransac`` stage).
    method : str, "modified", "plain" or "pcm", default "modified"
        ``modified``: the thesis's IGMM with point-to-plane residuals (eqs 6-15,
        6-16); ``plain``: Rasmussen's IGMM on the patch centres; ``pcm``: the
        thesis's comparison, Possibilistic C-Means on (normal, d) (eqs 6-4 .. 6-6).
    sweeps : int, 1..100000, default 60
    burn_in : int, 0..sweeps-1, default 20
    thin : int, 1..sweeps, default 1
        Gibbs sweeps, the burn-in and the thinning of the candidate samples; the
        planes are the maximum a-posteriori sample.
    nu : float, >= 0, default 2
        Degrees of freedom of the Student-t residual (0 = the thesis's Gaussian):
        patch centres near a scanner sit off their plane by up to the range noise,
        far ones by a tenth of it, and a Gaussian splits such a plane by precision.
    max_rms : float, metres, >= 0, default 0.05
        A plane's residual scale is at most this (the precision's conditional
        truncated; 0 = no bound, the thesis): without it large jobs grow a few
        loose clusters (metres of residual) that soak up patches of many planes.
    split_gap : float, metres, >= 0, default 12
        Members of a plane that no chain of member patches closer than this
        joins are separate planes (locally delimited planes: coplanar facades of
        two buildings down a street); 0 = off. Keep it above the widest
        occlusion gap inside one facade.
    weighted : bool, default true
        Patch centres weighted by their inliers in the planes' fits (a plane is
        then the least-squares plane of its patches' points).
    min_patches : int, 1..10^6, default 3
        A cluster of fewer patches is no plane: its patches and points get
        plane -1 (stray patches on vegetation, poles, people).
    grow_angle : float, degrees, (0, 90], default 5
    grow_offset : float, metres, > 0, default 0.05
        The starting partition (connected co-planar neighbouring patches) and the
        merge moves' co-planarity.
    pcm_eta : float, > 0, default 2
    pcm_max_k : int, 2..1000, default 100
        ``pcm`` only: the scale eta of eq 6-5 (thesis: 2) and the largest k searched.
    """

    SECTION = "planes"
    enabled: bool = True
    method: str = "modified"
    sweeps: int = 60
    burn_in: int = 20
    thin: int = 1
    nu: float = 2.0
    max_rms: float = 0.05
    split_gap: float = 12.0
    weighted: bool = True
    min_patches: int = 3
    grow_angle: float = 5.0
    grow_offset: float = 0.05
    pcm_eta: float = 2.0
    pcm_max_k: int = 100

    def __post_init__(self) -> None:
        if self.method not in ("modified", "plain", "pcm"):
            raise ConfigError(
                f'[planes] method = {self.method!r}; valid: "modified", "plain" or "pcm"'
            )
        for name in ("enabled", "weighted"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(
                    f"[planes] {name} = {getattr(self, name)!r}; valid: true or false"
                )
        _check_int("planes", "min_patches", self.min_patches, 1, 1_000_000)
        _check_int("planes", "pcm_max_k", self.pcm_max_k, 2, 1000)
        if (
            isinstance(self.pcm_eta, bool)
            or not isinstance(self.pcm_eta, int | float)
            or not math.isfinite(self.pcm_eta)
            or self.pcm_eta <= 0
        ):
            raise ConfigError(f"[planes] pcm_eta = {self.pcm_eta!r}; valid: a number > 0")
        try:
            self.igmm_params()
        except (ParameterError, TypeError) as exc:
            raise ConfigError(f"[planes] {exc}") from exc

    def igmm_params(self) -> Any:
        from workers.igmm import IgmmParams

        return IgmmParams(
            model="plain" if self.method == "plain" else "modified",
            sweeps=self.sweeps, burn_in=self.burn_in, thin=self.thin, nu=self.nu,
            max_rms=self.max_rms, split_gap=self.split_gap, grow_angle=self.grow_angle, grow_offset=self.grow_offset,
        )  # fmt: skip


@dataclass(frozen=True)
class MCRFConfig(_Section):
    """The classifier (thesis ch. 5): the multi-scale CRF over super-voxels.

    model_file : str, default "" (the packaged model)
        A model written by ``urbanmodel train`` (``.npz``).
    model : str, "" or one of mcrf, local, regional, lr, point, default ""
        Inference model: "" = the file's own; ``local`` = the CRF without regional
        edges, ``regional`` = without local edges, ``lr`` = logistic regression
        (node potentials only), ``point`` = the point-level CRF without
        super-voxels (thesis 5.5 baseline; every point a node, edges to its
        ``neighbours`` nearest points).
    class_map : str, default "" (thesis)
        Training: the class map (a built-in name: thesis, oakland5; or a TOML file).
    colour : bool, default False
        Training: add the mean normalised RGB to the features (needs RGB inputs).
    neighbours : int, 0..32, default 4
        Regional edges per super-voxel (the thesis's l = 4).
    m : int, 0..64, default 4
        Local edges per super-voxel (the thesis's m = 4), in training.
    m_inference : int, 0..64, default 8
        Points drawn per super-voxel for the local CRF at inference (0 = ``m``):
        with ``local_term = "mean"`` they are its votes (``benchmarks/README.md``).
    scales : list of int, each 3..256, default [10, 30, 80]
        k of the multi-scale eigen-features (linearity, planarity, scattering,
        |n_z|, normalised saliency, thesis 3.2) added to every node; [] = none.
    column_cells : list of float, metres > 0, default [0.5, 1.5]
        Cell sizes of the vertical-column features (z range, height below the
        column's top, above its bottom); [] = none.
    bins : int, 0 or 2..64, default 8
        Quantile bins per feature in the node potentials (a piecewise term on
        top of eq 5-9's linear one); 0 = linear only.
    prior_sigma : float, > 0, default 1.0
        Gaussian prior of the weights (eq 5-10).
    training : str, "bp" or "pl", default "bp"
        BP (Bethe) likelihood or pseudo-likelihood (faster; it over-smooths at
        inference: 0.964 against 0.998 super-voxel accuracy on the synthetic block).
    max_iter : int, 1..10000, default 60
        L-BFGS iterations.
    bp_iterations : int, 1..1000, default 15
        Loopy BP sweeps, in training and inference.
    bp_damping : float, [0, 1), default 0.5
    slab_cells : list of float, metres > 0, default [] (none)
        Cell sizes of the slab features (the z spread of the points of a
        node's column cell within ``slab_heights`` of it and their share off
        its level, :func:`workers.features.slab_features`); opt-in: on Oakland
        they lift the test mIoU but not the validation one.
    slab_heights : list of float, metres > 0, default [1.0]
        Half-heights of the slabs.
    spin_scales : list of int, each 3..256, default [10]
        k of the spin-image features (thesis ch. 5: a node's k-NN region about
        its normal, 4 x 3 bins, :func:`workers.features.context_features`); [] =
        none. k = 10 was chosen on the Oakland validation block (validation
        mIoU 0.787 -> 0.806 against none, 30, 80 and their combinations).
    local_term : str, "mean" or "mid", default "mean"
        A super-voxel's P_l (eq 5-6): the geometric mean of the local CRF's
        marginals over its m + 1 local nodes, or the mid-point's marginal (the
        thesis), :func:`workers.mcrf.local_term`.
    """

    SECTION = "mcrf"
    model_file: str = ""
    model: str = ""
    class_map: str = ""
    colour: bool = False
    neighbours: int = 4
    m: int = 4
    scales: tuple[int, ...] = (10, 30, 80)
    column_cells: tuple[float, ...] = (0.5, 1.5)
    bins: int = 8
    prior_sigma: float = 1.0
    training: str = "bp"
    max_iter: int = 60
    bp_iterations: int = 15
    bp_damping: float = 0.5
    slab_cells: tuple[float, ...] = ()
    slab_heights: tuple[float, ...] = (1.0,)
    spin_scales: tuple[int, ...] = (10,)
    local_term: str = "mean"
    m_inference: int = 8

    def __post_init__(self) -> None:
        from workers.errors import ParameterError
        from workers.mcrf import MODELS

        if not isinstance(self.model_file, str):
            raise ConfigError(f"[mcrf] model_file = {self.model_file!r} must be a path string")
        if self.model not in ("", *MODELS):
            raise ConfigError(f'[mcrf] model = {self.model!r}; valid: "" or one of {list(MODELS)}')
        if not isinstance(self.colour, bool):
            raise ConfigError(f"[mcrf] colour = {self.colour!r} must be true or false")
        for key in ("column_cells", "slab_cells", "slab_heights", "spin_scales"):
            vals = getattr(self, key)
            bad = [v for v in (vals if isinstance(vals, tuple | list) else [vals])
                   if isinstance(v, bool) or not isinstance(v, int | float)]  # fmt: skip
            if bad or not isinstance(vals, tuple | list):
                what = "integers k in 3..256" if key == "spin_scales" else "numbers of metres > 0"
                raise ConfigError(
                    f"[mcrf] {key} = {vals!r}: must be a list of {what} "
                    f"(not {bad[0] if bad else vals!r})"
                )
        try:
            self.mcrf_params()
        except (ParameterError, TypeError, ValueError) as exc:
            raise ConfigError(f"[mcrf] {exc}") from exc

    def mcrf_params(self) -> Any:
        from workers.mcrf import CRFParams, MCRFParams

        return MCRFParams(
            model=self.model or "mcrf",
            neighbours=self.neighbours,
            m=self.m,
            scales=tuple(self.scales),
            column_cells=tuple(float(c) for c in self.column_cells),
            bins=self.bins,
            slab_cells=tuple(float(c) for c in self.slab_cells),
            slab_heights=tuple(float(c) for c in self.slab_heights),
            spin_scales=tuple(self.spin_scales),
            local_term=self.local_term,
            m_inference=self.m_inference,
            crf=CRFParams(
                prior_sigma=self.prior_sigma,
                training=self.training,
                max_iter=self.max_iter,
                bp_iterations=self.bp_iterations,
                bp_damping=self.bp_damping,
            ),
        )


@dataclass(frozen=True)
class OutputConfig(_Section):
    """Output files.

    laz : bool, default True
        ``points.laz`` (compressed); False writes ``points.las``.
    write_chunk : int, points, 10_000..100_000_000, default 2_000_000
        Points assembled and written per chunk (bounds the writer's memory).
    raster_cell : float, metres, 0 or 0.05..1000, default 0.5
        Cell of the DTM and DSM rasters (thesis 5.3); 0 = no rasters.
    dtm_codes : list of int, LAS codes, default [2, 11]
        Classes of the DTM (lowest point per cell): terrain, pathway.
    dsm_codes : list of int, LAS codes, default [6, 2, 11]
        Classes of the DSM (highest point per cell): the planar classes.
    raster_fill : int, cells, 0..1000, default 3
        Holes up to this many cells deep are filled from their neighbours.
    """

    SECTION = "output"
    laz: bool = True
    write_chunk: int = 2_000_000
    raster_cell: float = 0.5
    dtm_codes: tuple[int, ...] = (2, 11)
    dsm_codes: tuple[int, ...] = (6, 2, 11)
    raster_fill: int = 3

    def __post_init__(self) -> None:
        if not isinstance(self.laz, bool):
            raise ConfigError(f"[output] laz = {self.laz!r} must be true or false")
        _check_int(self.SECTION, "write_chunk", self.write_chunk, 10_000, 100_000_000)
        if self.raster_cell != 0:
            _check_float(self.SECTION, "raster_cell", self.raster_cell, 0.05, 1000.0)
        _check_int(self.SECTION, "raster_fill", self.raster_fill, 0, 1000)
        for name in ("dtm_codes", "dsm_codes"):
            v = tuple(getattr(self, name))
            if not v or any(
                isinstance(c, bool) or not isinstance(c, int) or not 0 <= c <= 255 for c in v
            ):
                raise ConfigError(
                    f"[output] {name} = {list(v)!r}: a non-empty list of LAS codes 0..255"
                )


@dataclass(frozen=True)
class RecordingConfig(_Section):
    """The rerun recording (``recording.rrd``).

    enabled : bool, default True
    point_budget : int, points, 0..10_000_000, default 200_000
        Points shown (uniform random decimation with the job seed).
    grid_every : int, 1..4096, default 0 (auto)
        Draw every n-th division line; 0 picks n so that at most ~100 lines show.
    supervoxel_region : list of 4 float, metres, default [] (auto)
        ``[xmin, ymin, xmax, ymax]`` (scan coordinates) whose super-voxels are
        shown; empty = a square around the scan's centre holding about
        ``supervoxel_budget`` of them.
    patch_budget : int, 0..10_000_000, default 200_000
        Plane patches drawn as a mesh (uniform sample with the job seed; 0 = all).
    supervoxel_budget : int, 0..1_000_000, default 3000
        Most super-voxels shown (0 = none).
    """

    SECTION = "recording"
    enabled: bool = True
    point_budget: int = 200_000
    grid_every: int = 0
    supervoxel_region: tuple[float, ...] = ()
    supervoxel_budget: int = 3000
    patch_budget: int = 200_000

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise ConfigError(f"[recording] enabled = {self.enabled!r} must be true or false")
        _check_int(self.SECTION, "point_budget", self.point_budget, 0, 10_000_000)
        _check_int(self.SECTION, "grid_every", self.grid_every, 0, 4096)
        _check_int(self.SECTION, "supervoxel_budget", self.supervoxel_budget, 0, 1_000_000)
        _check_int(self.SECTION, "patch_budget", self.patch_budget, 0, 10_000_000)
        reg = self.supervoxel_region
        if not isinstance(reg, list | tuple):
            raise ConfigError(
                f"[recording] supervoxel_region = {reg!r}; valid: [] or [xmin, ymin, xmax, ymax]"
            )
        vals = tuple(reg)
        ok = len(vals) in (0, 4) and all(
            isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
            for v in vals
        )
        if ok and len(vals) == 4:
            ok = vals[0] < vals[2] and vals[1] < vals[3]
        if not ok:
            raise ConfigError(
                f"[recording] supervoxel_region = {list(vals)!r}; valid: [] or "
                "[xmin, ymin, xmax, ymax] with xmin < xmax and ymin < ymax (metres)"
            )
        object.__setattr__(self, "supervoxel_region", tuple(float(v) for v in vals))


_SECTIONS: dict[str, type[_Section]] = {
    "grid": GridConfig,
    "ingest": IngestConfig,
    "graph": GraphConfig,
    "supervoxels": SupervoxelsConfig,
    "features": FeaturesConfig,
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
    graph: GraphConfig = field(default_factory=GraphConfig)
    supervoxels: SupervoxelsConfig = field(default_factory=SupervoxelsConfig)
    features: FeaturesConfig = field(default_factory=FeaturesConfig)
    mcrf: MCRFConfig = field(default_factory=MCRFConfig)
    ransac: RansacConfig = field(default_factory=RansacConfig)
    planes: PlanesConfig = field(default_factory=PlanesConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    recording: RecordingConfig = field(default_factory=RecordingConfig)

    def __post_init__(self) -> None:
        _check_int("job", "seed", self.seed, 0, 2**63 - 1)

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
                kw[name] = sec.from_dict(d[name])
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
                lines.append(f"{k} = {_toml_value(v)}")
            lines.append("")
        return "\n".join(lines)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} as TOML")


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
    except TypeError as exc:  # wrong types inside dataclass construction
        raise ConfigError(f"config {path or '(defaults)'}: {exc}") from exc
    if overrides:
        cfg = cfg.replace(**dict(overrides))
    return cfg


def as_plain(obj: Any) -> Any:
    """Dataclass -> plain dict (for JSON reports)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return dataclasses.asdict(obj)
    return obj
