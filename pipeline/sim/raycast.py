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
from pipeline.sim.scene import GRASS_FIELD_SHARE, TERRAIN, Scene
from pipeline.sim.truth import PlaneTruth, SyntheticScan

__all__ = ["simulate_city_block"]

_FULL16 = 65535.0


@dataclass(frozen=True)
class _Grid:
    el: np.ndarray  # (rows,) radians
    az: np.ndarray  # (cols,) radians
    el0: float
    d_el: float
    d_az: float

    @property
    def shape(self) -> tuple[int, int]:
        return int(self.el.size), int(self.az.size)


def _make_grid(cfg: SceneConfig, step: float) -> _Grid:
    e0, e1 = math.radians(cfg.elevation_min), math.radians(cfg.elevation_max)
    n_el = max(2, round((e1 - e0) / step))
    n_az = max(8, round(2 * math.pi / step))
    d_el = (e1 - e0) / n_el
    d_az = 2 * math.pi / n_az
    el = e0 + (np.arange(n_el) + 0.5) * d_el
    az = np.arange(n_az) * d_az
    return _Grid(el, az, e0, d_el, d_az)


def _window(
    bound: tuple[float, float, float, float, float], o: np.ndarray, grid: _Grid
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


def _cast_scan(
    objects: Sequence[Shape],
    o: np.ndarray,
    grid: _Grid,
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


def _choose_step(scene: Scene, cfg: SceneConfig) -> float:
    """Angular step (radians) so that the scans return about ``n_points`` points."""
    span = math.radians(cfg.elevation_max - cfg.elevation_min)
    n_scans = cfg.stations * cfg.n_times
    guess = math.sqrt(0.5 * 2 * math.pi * span * n_scans / cfg.n_points)
    pilot = max(2.5 * guess, math.sqrt(2 * math.pi * span * n_scans / 40_000.0))
    pilot = min(pilot, math.radians(3.0))
    grid = _make_grid(cfg, pilot)
    hits = 0
    for s in range(cfg.stations):
        for t in range(cfg.n_times):
            objs = scene.static + scene.ped_objects[t]
            hits += _cast_scan(objs, scene.stations[s], grid, cfg, salt_of(cfg.seed, 99, s, t))[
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
    grid = _make_grid(cfg, step)
    reg = scene.reg
    surf_cls = np.array([s.classification for s in reg.surfaces], dtype=np.uint8)
    surf_pid = np.array([s.plane_id for s in reg.surfaces], dtype=np.int32)
    surf_mat = np.array([s.material for s in reg.surfaces], dtype=np.int32)
    mat_rgb = np.array([m[1] for m in reg.materials], dtype=np.float64) * 257.0
    mat_noise = np.array([m[2] for m in reg.materials], dtype=np.float64)
    mat_refl = np.array([m[3] for m in reg.materials], dtype=np.float64)
    T = cfg.n_times
    origin = np.asarray(cfg.origin, dtype=np.float64)
    parts: dict[str, list[np.ndarray]] = {
        k: []
        for k in (
            "xyz",
            "rgb",
            "intensity",
            "cls",
            "pid",
            "station",
            "scan",
            "row",
            "col",
            "range",
        )
    }
    for s in range(cfg.stations):
        o = scene.stations[s]
        for t in range(T):
            scan_idx = s * T + t
            rows, cols, tt, surf = _cast_scan(
                scene.static + scene.ped_objects[t], o, grid, cfg, salt_of(cfg.seed, 1, s, t)
            )
            rng = np.random.default_rng([cfg.seed, 2, s, t])
            n = rows.size
            ce = np.cos(grid.el[rows])
            d = np.c_[
                ce * np.cos(grid.az[cols]), ce * np.sin(grid.az[cols]), np.sin(grid.el[rows])
            ]
            rng_m = tt + rng.normal(0.0, cfg.range_noise, n) if cfg.range_noise > 0 else tt
            rng_m = np.maximum(rng_m, 1e-3)
            exact = o + tt[:, None] * d
            cls = surf_cls[surf]
            mat = surf_mat[surf]
            ground = mat < 0
            if ground.any():
                gm, gc = scene.ground_material(exact[ground, 0], exact[ground, 1])
                mat[ground] = gm
                cls[ground] = gc
            noise = rng.normal(0.0, 1.0, (n, 3)) * (
                cfg.colour_noise * _FULL16 * mat_noise[mat][:, None]
            )
            rgb = np.clip(np.rint(mat_rgb[mat] + noise), 0, _FULL16).astype(np.uint16)
            inten = mat_refl[mat] * _FULL16 * (1.0 + 0.05 * rng.normal(0.0, 1.0, n))
            xyz = o + rng_m[:, None] * d
            if scene.grass is not None and ground.any():  # rough grass: vertical offsets
                g_idx = np.flatnonzero(ground)[gc == TERRAIN]
                dz = scene.grass.height(exact[g_idx, 0], exact[g_idx, 1])
                blade = cfg.grass_roughness * np.sqrt(1.0 - GRASS_FIELD_SHARE)
                dz += rng.normal(0.0, blade, g_idx.size)
                xyz[g_idx, 2] += dz
                rng_m = rng_m.copy()
                rng_m[g_idx] = np.linalg.norm(xyz[g_idx] - o, axis=1)
            parts["xyz"].append(xyz + origin)
            parts["rgb"].append(rgb)
            parts["intensity"].append(np.clip(np.rint(inten), 0, _FULL16).astype(np.uint16))
            parts["cls"].append(cls)
            parts["pid"].append(surf_pid[surf])
            parts["station"].append(np.full(n, s, dtype=np.int16))
            parts["scan"].append(np.full(n, scan_idx, dtype=np.int16))
            parts["row"].append(rows)
            parts["col"].append(cols)
            parts["range"].append(rng_m.astype(np.float32))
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
        xyz=cat["xyz"],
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
