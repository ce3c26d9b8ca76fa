"""The scanner: ray-casting the city block from its stations (thesis ch. 2 scanning).

Each station is scanned on a regular angular grid, the way a terrestrial
scanner (the thesis used a Riegl LMS-Z420i) samples a street: every ray
returns its FIRST hit, so near objects cast shadows on what lies behind them,
and the point density falls with range because the grid is angular. Rays that
miss everything, or hit beyond ``max_range``, return nothing (sky, or beyond
the block). The angular step is chosen from a coarse pilot cast so that the
scans return about ``n_points`` points.

The intersections are vectorised per shape over the block of the angular grid
the shape can occupy as seen from the station (its bounding cylinder), rows are
processed in bands of at most ``chunk_rays`` rays, and a running minimum range
keeps the first hit. A returned point gets Gaussian range noise, its material's
colour with Gaussian colour noise and an intensity from the material's
reflectance. Random numbers are counter-based (a hash of seed, scan and ray) or
drawn per scan in ray order, so the output depends on the seed only, not on
``chunk_rays``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.errors import ConfigError
from pipeline.sim.config import SceneConfig, resolve_config
from pipeline.sim.geometry import RayBlock, Shape, salt_of
from pipeline.sim.layout import PathSpec
from pipeline.sim.scene import GRASS_FIELD_SHARE, TERRAIN, Scene
from pipeline.sim.truth import PlaneTruth, SyntheticScan

__all__ = [
    "SCAN_FIELDS",
    "AngularGrid",
    "SurfaceTables",
    "cast_scan",
    "make_grid",
    "scan_points",
    "simulate_city_block",
]

_FULL16 = 65535.0


@dataclass(frozen=True)
class AngularGrid:
    """The scanner's angular grid: row elevations and column azimuths (radians)."""

    el: np.ndarray  # (rows,) radians
    az: np.ndarray  # (cols,) radians
    el0: float
    d_el: float
    d_az: float

    @property
    def shape(self) -> tuple[int, int]:
        return int(self.el.size), int(self.az.size)


def make_grid(cfg: SceneConfig, step: float) -> AngularGrid:
    """The grid of ``step`` radians (rounded to whole rows and columns) over the
    configured elevation limits and the full circle of azimuths."""
    e0, e1 = math.radians(cfg.elevation_min), math.radians(cfg.elevation_max)
    n_el = max(2, round((e1 - e0) / step))
    n_az = max(8, round(2 * math.pi / step))
    d_el = (e1 - e0) / n_el
    d_az = 2 * math.pi / n_az
    el = e0 + (np.arange(n_el) + 0.5) * d_el
    az = np.arange(n_az) * d_az
    return AngularGrid(el, az, e0, d_el, d_az)


def _window(
    bound: tuple[float, float, float, float, float], o: np.ndarray, grid: AngularGrid
) -> tuple[int, int, list[tuple[int, int]]]:
    """Rows [r0, r1) and column ranges [c0, c1) the object can occupy."""
    cx, cy, rad, z0, z1 = bound
    n_el, n_az = grid.shape
    dist = math.hypot(cx - o[0], cy - o[1])
    if dist <= rad * 1.0001 + 1e-9:
        return 0, n_el, [(0, n_az)]
    half = math.asin(rad / dist) + grid.d_az
    azc = math.atan2(cy - o[1], cx - o[0])
    dmin, dmax = max(dist - rad, 1e-6), dist + rad
    es = [math.atan2(z - o[2], d) for z in (z0, z1) for d in (dmin, dmax)]
    lo, hi = min(es) - grid.d_el, max(es) + grid.d_el
    r0 = max(0, math.ceil((lo - grid.el0) / grid.d_el - 0.5))
    r1 = min(n_el, math.floor((hi - grid.el0) / grid.d_el - 0.5) + 1)
    c0 = math.ceil((azc - half) / grid.d_az)
    c1 = math.floor((azc + half) / grid.d_az) + 1
    if c1 - c0 >= n_az:
        return r0, r1, [(0, n_az)]
    a, b = c0 % n_az, c1 % n_az
    if b == 0:
        b = n_az
    cols = [(a, b)] if a < b else [(a, n_az), (0, b)]
    return r0, r1, cols


def cast_scan(
    objects: Sequence[Shape],
    o: np.ndarray,
    grid: AngularGrid,
    cfg: SceneConfig,
    salt: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """First hits of all rays of one scan: rows, cols, ray parameter, surface."""
    n_el, n_az = grid.shape
    cos_el, sin_el = np.cos(grid.el), np.sin(grid.el)
    cos_az, sin_az = np.cos(grid.az), np.sin(grid.az)
    band = max(1, cfg.chunk_rays // n_az)
    windows = [(_window(ob.bound, o, grid), ob) for ob in objects]
    out_r, out_c, out_t, out_s = [], [], [], []
    for b0 in range(0, n_el, band):
        b1 = min(n_el, b0 + band)
        best_t = np.full((b1 - b0, n_az), np.inf)
        best_s = np.full((b1 - b0, n_az), -1, dtype=np.int32)
        for (r0, r1, col_ranges), ob in windows:
            ra, rb = max(r0, b0), min(r1, b1)
            if ra >= rb:
                continue
            for c0, c1 in col_ranges:
                ce = cos_el[ra:rb, None]
                dx = ce * cos_az[None, c0:c1]
                dy = ce * sin_az[None, c0:c1]
                dz = np.broadcast_to(sin_el[ra:rb, None], dx.shape)
                block = RayBlock(np.arange(ra, rb), np.arange(c0, c1), n_az, salt)
                t, s = ob.intersect(o, dx, dy, dz, block)
                view_t = best_t[ra - b0 : rb - b0, c0:c1]
                view_s = best_s[ra - b0 : rb - b0, c0:c1]
                m = t < view_t
                view_t[m] = t[m]
                view_s[m] = s[m] if isinstance(s, np.ndarray) else s
        hit = (best_t <= cfg.max_range) & (best_s >= 0)
        rr, cc = np.nonzero(hit)
        out_r.append(rr + b0)
        out_c.append(cc)
        out_t.append(best_t[rr, cc])
        out_s.append(best_s[rr, cc])
    return (
        np.concatenate(out_r).astype(np.int32),
        np.concatenate(out_c).astype(np.int32),
        np.concatenate(out_t),
        np.concatenate(out_s),
    )


#: the per-point arrays of one scan (:func:`scan_points`), in the order of
#: :class:`~pipeline.sim.truth.SyntheticScan`'s fields
SCAN_FIELDS = ("xyz", "rgb", "intensity", "cls", "pid", "station", "scan", "row", "col", "range")


@dataclass(frozen=True)
class SurfaceTables:
    """Per-surface class, plane id and material, per-material colour, noise and
    reflectance of a scene: the lookup tables of :func:`scan_points`."""

    cls: np.ndarray  # (n_surfaces,) uint8
    pid: np.ndarray  # (n_surfaces,) int32
    mat: np.ndarray  # (n_surfaces,) int32, -1: the ground (material by region)
    rgb: np.ndarray  # (n_materials, 3) float64, 16-bit scale
    noise: np.ndarray  # (n_materials,)
    refl: np.ndarray  # (n_materials,)

    @classmethod
    def of(cls, scene: Scene) -> SurfaceTables:
        """The tables of ``scene``'s registry (its surfaces and materials as they are now)."""
        reg = scene.reg
        return cls(
            np.array([s.classification for s in reg.surfaces], dtype=np.uint8),
            np.array([s.plane_id for s in reg.surfaces], dtype=np.int32),
            np.array([s.material for s in reg.surfaces], dtype=np.int32),
            np.array([m[1] for m in reg.materials], dtype=np.float64) * 257.0,
            np.array([m[2] for m in reg.materials], dtype=np.float64),
            np.array([m[3] for m in reg.materials], dtype=np.float64),
        )


def scan_points(
    scene: Scene,
    grid: AngularGrid,
    station: int,
    time: int,
    objects: Sequence[Shape],
    *,
    tables: SurfaceTables | None = None,
    paths: Sequence[PathSpec] | None = None,
) -> dict[str, np.ndarray]:
    """The points of one scan: station ``station`` of ``scene`` at time ``time``.

    Parameters
    ----------
    scene : Scene
        The scene (its stations, registry, grass and configuration).
    grid : AngularGrid
        The scanner's grid.
    station, time : int
        The station's index in ``scene.stations`` and the scan's time index;
        with the configuration's seed they seed the scan's random numbers
        (counter-based crown scattering, then range, colour and intensity
        noise in ray order), so a scan does not depend on the other scans.
    objects : sequence of Shape
        What the rays can hit; leaving out shapes farther than ``max_range``
        from the station changes nothing.
    tables : SurfaceTables, optional
        ``SurfaceTables.of(scene)``, computed when absent.
    paths : sequence of path regions, optional
        The pathway regions that decide the ground's material (default the
        scene's); leaving out regions farther than ``max_range`` changes nothing.

    Returns
    -------
    dict of str -> ndarray
        The arrays of :data:`SCAN_FIELDS`, in ray order (row-major over the
        grid); ``xyz`` in the local frame (no origin), ``cls`` uint8, ``pid``
        int32, ``station`` and ``scan`` int16 (``scan = station * n_times + time``).
    """
    cfg = scene.cfg
    tb = tables if tables is not None else SurfaceTables.of(scene)
    o = scene.stations[station]
    rows, cols, tt, surf = cast_scan(objects, o, grid, cfg, salt_of(cfg.seed, 1, station, time))
    rng = np.random.default_rng([cfg.seed, 2, station, time])
    n = rows.size
    ce = np.cos(grid.el[rows])
    d = np.c_[ce * np.cos(grid.az[cols]), ce * np.sin(grid.az[cols]), np.sin(grid.el[rows])]
    rng_m = tt + rng.normal(0.0, cfg.range_noise, n) if cfg.range_noise > 0 else tt
    rng_m = np.maximum(rng_m, 1e-3)
    exact = o + tt[:, None] * d
    cls = tb.cls[surf]
    mat = tb.mat[surf]
    ground = mat < 0
    if ground.any():
        gm, gc = scene.ground_material(exact[ground, 0], exact[ground, 1], paths)
        mat[ground] = gm
        cls[ground] = gc
    noise = rng.normal(0.0, 1.0, (n, 3)) * (cfg.colour_noise * _FULL16 * tb.noise[mat][:, None])
    rgb = np.clip(np.rint(tb.rgb[mat] + noise), 0, _FULL16).astype(np.uint16)
    inten = tb.refl[mat] * _FULL16 * (1.0 + 0.05 * rng.normal(0.0, 1.0, n))
    xyz = o + rng_m[:, None] * d
    if scene.grass is not None and ground.any():  # rough grass: vertical offsets
        g_idx = np.flatnonzero(ground)[gc == TERRAIN]
        dz = scene.grass.height(exact[g_idx, 0], exact[g_idx, 1])
        blade = cfg.grass_roughness * np.sqrt(1.0 - GRASS_FIELD_SHARE)
        dz += rng.normal(0.0, blade, g_idx.size)
        xyz[g_idx, 2] += dz
        rng_m = rng_m.copy()
        rng_m[g_idx] = np.linalg.norm(xyz[g_idx] - o, axis=1)
    return {
        "xyz": xyz,
        "rgb": rgb,
        "intensity": np.clip(np.rint(inten), 0, _FULL16).astype(np.uint16),
        "cls": cls,
        "pid": tb.pid[surf],
        "station": np.full(n, station, dtype=np.int16),
        "scan": np.full(n, station * cfg.n_times + time, dtype=np.int16),
        "row": rows,
        "col": cols,
        "range": rng_m.astype(np.float32),
    }


def _choose_step(scene: Scene, cfg: SceneConfig) -> float:
    """Angular step (radians) so that the scans return about ``n_points`` points."""
    span = math.radians(cfg.elevation_max - cfg.elevation_min)
    n_scans = cfg.stations * cfg.n_times
    guess = math.sqrt(0.5 * 2 * math.pi * span * n_scans / cfg.n_points)
    pilot = max(2.5 * guess, math.sqrt(2 * math.pi * span * n_scans / 40_000.0))
    pilot = min(pilot, math.radians(3.0))
    grid = make_grid(cfg, pilot)
    hits = 0
    for s in range(cfg.stations):
        for t in range(cfg.n_times):
            objs = scene.static + scene.ped_objects[t]
            hits += cast_scan(objs, scene.stations[s], grid, cfg, salt_of(cfg.seed, 99, s, t))[
                0
            ].size
    rays = grid.shape[0] * grid.shape[1] * n_scans
    if hits == 0:
        raise ConfigError(
            "SceneConfig: no ray hits anything (check max_range, elevation_min/elevation_max)"
        )
    frac = hits / rays
    return math.sqrt(frac * 2 * math.pi * span * n_scans / cfg.n_points)


def simulate_city_block(config: SceneConfig | None = None, **overrides: Any) -> SyntheticScan:
    """Ray-cast the synthetic city block from its scanner stations.

    Parameters
    ----------
    config : SceneConfig, optional
        Scene parameters (default ``SceneConfig()``).
    **overrides
        Field values replacing those of ``config`` (e.g. ``n_points=50_000``);
        see :class:`SceneConfig` for units, ranges and defaults.

    Returns
    -------
    SyntheticScan
        Points of all scans with their ground truth and the plane table.

    Raises
    ------
    ConfigError
        A parameter is out of range or unknown.
    """
    cfg = resolve_config(config, overrides)
    scene = Scene(cfg)
    step = _choose_step(scene, cfg)
    grid = make_grid(cfg, step)
    reg = scene.reg
    T = cfg.n_times
    origin = np.asarray(cfg.origin, dtype=np.float64)
    tables = SurfaceTables.of(scene)
    parts: dict[str, list[np.ndarray]] = {k: [] for k in SCAN_FIELDS}
    for s in range(cfg.stations):
        for t in range(T):
            pts = scan_points(
                scene, grid, s, t, scene.static + scene.ped_objects[t], tables=tables
            )
            for k in SCAN_FIELDS:
                parts[k].append(pts[k])
    cat = {k: np.concatenate(v) for k, v in parts.items()}
    counts = np.bincount(cat["pid"][cat["pid"] >= 0], minlength=len(reg.planes))
    planes = tuple(
        PlaneTruth(
            i,
            (float(n[0]), float(n[1]), float(n[2])),
            float(d - n @ origin),
            cls,
            name,
            int(counts[i]),
        )
        for i, (n, d, cls, name) in enumerate(reg.planes)
    )
    return SyntheticScan(
        xyz=cat["xyz"] + origin,
        rgb=cat["rgb"],
        intensity=cat["intensity"],
        classification=cat["cls"].astype(np.uint8),
        plane_id=cat["pid"].astype(np.int32),
        station=cat["station"],
        scan=cat["scan"],
        row=cat["row"],
        col=cat["col"],
        range=cat["range"],
        planes=planes,
        station_positions=scene.stations + origin,
        scan_station=np.repeat(np.arange(cfg.stations, dtype=np.int16), T),
        scan_time=np.tile(np.arange(T, dtype=np.int16), cfg.stations),
        grid_shape=grid.shape,
        angular_step=(math.degrees(grid.d_el), math.degrees(grid.d_az)),
        elevations=np.degrees(grid.el),
        azimuths=np.degrees(grid.az),
        layout=scene.layout(),
        config=cfg,
    )
