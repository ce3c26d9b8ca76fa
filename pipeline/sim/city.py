"""A city of many street blocks, scanned station by station (issue 22 item 5).

The demo's block (:mod:`pipeline.sim.scene`) is one 120 m square seen from
four stations; a city survey is 10^8 points and more. :class:`City` lays out a
grid of street blocks whose number grows with the wanted points, and casts
its stations one at a time, so :func:`simulate_city` writes a city of any size
as one LAS file per station with bounded memory (one station's points at a
time, about 250 k) and a job manifest (``pipeline.manifest``) for the scans'
occlusion removal.

The layout, drawn from the city seed (uniform draws unless said otherwise;
metres, degrees):

* the grid: ``stations`` (default ``round(n_points / POINTS_PER_STATION)``, at
  least 1) scanner stations, two per block, so ``ceil(stations / 2)`` blocks or
  more in ``nx = ceil(sqrt(blocks))`` columns by ``ny = ceil(blocks / nx)`` rows;
  lots (the land between the sidewalks) [45, 80] wide by [40, 70] deep, per
  column and per row; ``nx + 1`` straight streets along y and ``ny + 1`` along x,
  each with a road of half width [3, 5] and sidewalks [1.5, 3] wide on both
  sides; the ground one plane of gradient [-0.005, 0.005] per axis, grass,
  reaching 30 m beyond the outer streets;
* each block (its own generator, so a block does not depend on the others):
  with probability 0.5 a footpath inside the lot (half length [4, 10], half
  width [0.75, 1.25], any angle); box buildings along each of the four
  streets, fronting it (rotated by the street's angle + [-4, 4]), one after
  another with gaps of [2, 6] and, with probability 0.15, an empty stretch of
  [6, 16] instead of a building; frontage half [4, 12], depth half [4, 10],
  set back [1, 6] from the sidewalk, height [6, 30], a facade material and
  windows as in the random block (:func:`pipeline.sim.layout.draw_windows`);
  with probability 0.3 a polygonal building (6-12 sides, circumradius [5, 10],
  height [8, 20], white) inside; every footprint 1 m inside the lot, 2 m clear
  of the others and 1 m clear of the footpath; 4-12 trees as in the random
  block (trunk 0.5 m inside the lot and clear of the footpath, the crown over
  the lot or its sidewalks, 0.5 m clear of the buildings); 1-3 signboards with
  their posts on the block's sidewalks (30-70 % of the width from the lot's
  edge);
* the stations: two candidate sites per block, on the road south of it and on
  the road west of it, at the lot's middle +- 30 % of its side, up to 1 m
  inside the kerb; ``stations`` of them, evenly spread over the candidates in
  row-major order.

Every scan uses the demo's scanner (:class:`~pipeline.sim.config.SceneConfig`'s
defaults: range noise, 120 m range, elevations -40 to 60, crowns, windows,
colours); its angular step is chosen from a coarse pilot cast of up to 12
stations so that the city returns about ``n_points`` points. A station's scan
depends only on the seed, its index and what lies within ``max_range`` of it:
the shapes and pathway regions farther away are left out of its cast, which
changes nothing (:meth:`City.scan` and the full cast agree exactly), and its
random numbers are the block simulator's (counter-based crowns, then noise
drawn from ``[seed, 2, station, 0]``).

Seeds: the city's generators are ``[seed, CITY_STREAM, ...]``, a stream the
random block (``[layout_seed, 0x1A70]``, :func:`pipeline.sim.layout.random_plan`)
never uses, so no city block is a random-layout block of any seed, and a city's
seed belongs to the split of the protocol (``benchmarks/README.md``): training
101-199, validation 201-299, test 301-399.
"""

from __future__ import annotations

import json
import math
import os
import pathlib
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from pipeline.errors import ConfigError, InputError
from pipeline.sim.config import SceneConfig
from pipeline.sim.geometry import salt_of
from pipeline.sim.layout import (
    FACADES,
    PathSpec,
    Plan,
    PrismSpec,
    SignSpec,
    TreeSpec,
    box_verts,
    clear_of,
    disc,
    draw_windows,
    polygon_verts,
)
from pipeline.sim.raycast import SurfaceTables, cast_scan, make_grid, scan_points
from pipeline.sim.scene import Scene
from pipeline.sim.write import write_manifest, write_scan_las
from workers.params import Params, integer, list_of, number, optional, param

__all__ = [
    "CITY_STREAM",
    "DEMO_CITY_POINTS",
    "POINTS_PER_STATION",
    "City",
    "CityConfig",
    "simulate_city",
]

#: the demo's density: its 1 M points come from 4 stations
POINTS_PER_STATION = 250_000
#: ``urbanmodel demo --points N`` simulates a city from this many points on (the
#: block's 4 stations would give 2.5 M points each, ten times the demo's density,
#: and the block's simulation holds every point in memory)
DEMO_CITY_POINTS = 10_000_000
#: the city's generators are seeded ``[seed, CITY_STREAM, ...]``
CITY_STREAM = 0xC17E
_STATIONS_PER_BLOCK = 2
_MARGIN = 30.0  # grass beyond the outer streets, metres
_PILOT_STATIONS = 12
_MAX_STATIONS = 32_767  # the station is an int16 in the scans' arrays


@dataclass(frozen=True)
class CityConfig(Params):
    """Parameters of a simulated city (each field's declaration gives its unit and
    range); invalid values raise :class:`~pipeline.errors.ConfigError`."""

    SECTION: ClassVar[str] = "city"
    ERROR: ClassVar[type[Exception]] = ConfigError
    n_points: int = param(
        10_000_000, integer(1_000, 10_000_000_000), unit="points", source="issue 22",
        doc="Target total of returned points over all stations (within a few per cent).",
    )  # fmt: skip
    seed: int = param(
        0, integer(0, 2**63 - 1), source="beyond the thesis",
        doc="Seed of the layout and of every scan's random numbers.",
    )  # fmt: skip
    stations: int | None = param(
        None, optional(integer(1, _MAX_STATIONS)), unit="stations", source="ch. 2",
        doc="Scanner stations (two per block); absent means n_points / 250 000 "
        "(the demo's density), at least 1.",
    )  # fmt: skip
    origin: tuple[float, float, float] = param(
        (0.0, 0.0, 0.0), list_of(number(-1e8, 1e8), 3, 3), unit="metres",
        source="beyond the thesis",
        doc="Offset added to every output coordinate.",
    )  # fmt: skip

    def _check(self) -> None:
        per = self.n_points / self.n_stations
        if not 5_000 <= per <= 2_000_000:
            raise self.invalid(
                "stations",
                f"gives {per:.0f} points per station for {self.n_points} points; valid: "
                "5 000 to 2 000 000 points per station (the demo's is 250 000)",
            )

    @property
    def n_stations(self) -> int:
        """Stations actually scanned (resolves ``stations=None``)."""
        if self.stations is not None:
            return int(self.stations)
        return min(_MAX_STATIONS, max(1, round(self.n_points / POINTS_PER_STATION)))

    def scene_config(self) -> SceneConfig:
        """The scanner of every station: the demo's defaults, this seed and origin, and
        one station's share of the points."""
        share = max(1_000, min(100_000_000, round(self.n_points / self.n_stations)))
        return SceneConfig(n_points=share, stations=1, seed=self.seed, origin=self.origin)


@dataclass(frozen=True, eq=False)
class CityPlan:
    """A city's layout: the :class:`~pipeline.sim.layout.Plan` of all its objects and
    the grid it was drawn on."""

    plan: Plan
    shape: tuple[int, int]  # (nx, ny) blocks
    street_x: np.ndarray  # (nx + 1,) centre lines of the streets along y
    street_y: np.ndarray  # (ny + 1,) centre lines of the streets along x
    lots: np.ndarray  # (ny, nx, 4) x0, y0, x1, y1 of each block's lot
    site_block: np.ndarray  # (S, 2) (i, j) of each station's block


def _streets(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    road = rng.uniform(3.0, 5.0, n)
    walk = rng.uniform(1.5, 3.0, n)
    return road, walk


def _inside(poly: np.ndarray, rect: tuple[float, float, float, float], pad: float) -> bool:
    x0, y0, x1, y1 = rect
    return bool(
        np.all(poly[:, 0] >= x0 + pad)
        and np.all(poly[:, 0] <= x1 - pad)
        and np.all(poly[:, 1] >= y0 + pad)
        and np.all(poly[:, 1] <= y1 - pad)
    )


def _block(
    rng: np.random.Generator,
    tag: str,
    lot: tuple[float, float, float, float],
    walks: tuple[float, float, float, float],
) -> tuple[list[PrismSpec], list[TreeSpec], list[SignSpec], list[PathSpec]]:
    """The objects of one block: ``lot`` (x0, y0, x1, y1), ``walks`` the sidewalk
    widths south, east, north, west."""
    x0, y0, x1, y1 = lot
    # side k: start corner, direction (degrees) along it; the inward normal is +90
    sides = (((x0, y0), 0.0, x1 - x0), ((x1, y0), 90.0, y1 - y0),
             ((x1, y1), 180.0, x1 - x0), ((x0, y1), 270.0, y1 - y0))  # fmt: skip
    foot: list[np.ndarray] = []
    paths: list[PathSpec] = []
    if rng.random() < 0.5:
        c = (float(rng.uniform(x0 + 8, x1 - 8)), float(rng.uniform(y0 + 8, y1 - 8)))
        hl, hw = float(rng.uniform(4.0, 10.0)), float(rng.uniform(0.75, 1.25))
        ang = float(rng.uniform(0.0, 180.0))
        rect = box_verts(c, hl, hw, ang)
        if _inside(rect, lot, 1.0):
            foot.append(rect)
            paths.append((c, hl, hw, ang, "footpath"))
    prisms: list[PrismSpec] = []
    prints: list[np.ndarray] = []

    def fits(v: np.ndarray) -> bool:
        return _inside(v, lot, 1.0) and clear_of(v, prints, 2.0) and clear_of(v, foot, 1.0)

    for (cx, cy), angle, length in sides:
        t = np.array([math.cos(math.radians(angle)), math.sin(math.radians(angle))])
        n = np.array([-t[1], t[0]])
        u = float(rng.uniform(0.0, 4.0))
        while u < length - 6.0:
            if rng.random() < 0.15:
                u += float(rng.uniform(6.0, 16.0))
                continue
            hx, hy = float(rng.uniform(4.0, 12.0)), float(rng.uniform(4.0, 10.0))
            turn = float(rng.uniform(-4.0, 4.0))
            back = float(rng.uniform(1.0, 6.0))
            h = float(rng.uniform(6.0, 30.0))
            mat = FACADES[int(rng.integers(len(FACADES)))]
            win = draw_windows(rng)
            r = math.radians(turn)
            depth = abs(hx * math.sin(r)) + abs(hy * math.cos(r))
            at = np.array([cx, cy]) + (u + hx) * t + (back + depth) * n
            v = box_verts((float(at[0]), float(at[1])), hx, hy, angle + turn)
            if fits(v):
                prisms.append(PrismSpec(f"{tag}/building{len(prisms)}", v, h, mat, win))
                prints.append(v)
                u += 2 * hx + float(rng.uniform(2.0, 6.0))
            else:
                u += float(rng.uniform(2.0, 6.0))
    if rng.random() < 0.3:
        for _attempt in range(30):
            c = (float(rng.uniform(x0, x1)), float(rng.uniform(y0, y1)))
            k = int(rng.integers(6, 13))
            rad, h = float(rng.uniform(5.0, 10.0)), float(rng.uniform(8.0, 20.0))
            v = polygon_verts(c, rad, k, float(rng.uniform(0.0, 360.0 / k)))
            if fits(v):
                prisms.append(PrismSpec(f"{tag}/polygon0", v, h, "white", None))
                prints.append(v)
                break
    trees: list[TreeSpec] = []
    crowns_r: list[float] = []
    for _ in range(int(rng.integers(4, 13))):
        for _attempt in range(60):
            xy = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
            r = float(rng.uniform(0.15, 0.4))
            ax = float(rng.uniform(2.0, 4.0))
            ay = ax * float(rng.uniform(0.8, 1.25))
            av = float(rng.uniform(2.5, 4.5))
            ch = av + float(rng.uniform(1.3, 3.0))
            big = max(ax, ay)
            if not _inside(disc(xy, big), lot, -1.0) or not _inside(disc(xy, r), lot, 0.5):
                continue
            if not (clear_of(disc(xy, r), foot, 0.5) and clear_of(disc(xy, big), prints, 0.5)):
                continue
            if any(
                math.hypot(xy[0] - q.xy[0], xy[1] - q.xy[1]) < 0.8 * (big + rq)
                for q, rq in zip(trees, crowns_r, strict=True)
            ):
                continue
            name = f"{tag}/tree{len(trees)}"
            trees.append(TreeSpec(name, (float(xy[0]), float(xy[1])), r, ch, (ax, ay, av)))
            crowns_r.append(big)
            break
    signs: list[SignSpec] = []
    trunks = [disc(np.asarray(q.xy), q.trunk_radius) for q in trees]
    for _ in range(int(rng.integers(1, 4))):
        for _attempt in range(40):
            side = int(rng.integers(4))
            (cx, cy), angle, length = sides[side]
            t = np.array([math.cos(math.radians(angle)), math.sin(math.radians(angle))])
            n = np.array([-t[1], t[0]])
            u = float(rng.uniform(2.0, length - 2.0))
            off = -walks[side] * float(rng.uniform(0.3, 0.7))
            xy = np.array([cx, cy]) + u * t + off * n
            az = angle + 90.0 * int(rng.integers(4)) + float(rng.uniform(-15.0, 15.0))
            w, h = float(rng.uniform(1.0, 2.0)), float(rng.uniform(0.7, 1.3))
            bottom = float(rng.uniform(1.9, 2.4))
            board = box_verts((float(xy[0]), float(xy[1])), w / 2, 0.05, az + 90.0)
            if not (clear_of(board, prints, 0.3) and clear_of(board, trunks, 0.3)):
                continue
            if any(math.hypot(xy[0] - s.xy[0], xy[1] - s.xy[1]) < 4.0 for s in signs):
                continue
            name = f"{tag}/sign{len(signs)}"
            signs.append(SignSpec(name, (float(xy[0]), float(xy[1])), az, w, h, bottom))
            break
    return prisms, trees, signs, paths


def city_plan(cfg: CityConfig) -> CityPlan:
    """The layout of the city of ``cfg`` (the module's notes give the draws)."""
    k = cfg.n_stations
    blocks = math.ceil(k / _STATIONS_PER_BLOCK)
    nx = math.ceil(math.sqrt(blocks))
    ny = math.ceil(blocks / nx)
    rng = np.random.default_rng([cfg.seed, CITY_STREAM])
    slope = (float(rng.uniform(-0.005, 0.005)), float(rng.uniform(-0.005, 0.005)))
    lot_w = rng.uniform(45.0, 80.0, nx)
    lot_d = rng.uniform(40.0, 70.0, ny)
    road_x, walk_x = _streets(rng, nx + 1)  # the streets along y, at x = street_x
    road_y, walk_y = _streets(rng, ny + 1)

    def centres(lots: np.ndarray, road: np.ndarray, walk: np.ndarray) -> np.ndarray:
        gaps = road[:-1] + walk[:-1] + lots + walk[1:] + road[1:]
        return np.concatenate([[0.0], np.cumsum(gaps)])

    sx, sy = centres(lot_w, road_x, walk_x), centres(lot_d, road_y, walk_y)
    bounds = (-_MARGIN, -_MARGIN, float(sx[-1]) + _MARGIN, float(sy[-1]) + _MARGIN)
    mid_x, mid_y = (bounds[0] + bounds[2]) / 2, (bounds[1] + bounds[3]) / 2
    half_x, half_y = (bounds[2] - bounds[0]) / 2, (bounds[3] - bounds[1]) / 2
    walks: list[PathSpec] = []
    roads: list[PathSpec] = []
    for x, r, w in zip(sx, road_x, walk_x, strict=True):
        for side in (-1.0, 1.0):
            walks.append(((float(x + side * (r + w / 2)), mid_y), half_y, w / 2, 90.0, "sidewalk"))
        roads.append(((float(x), mid_y), half_y, float(r), 90.0, "road"))
    for y, r, w in zip(sy, road_y, walk_y, strict=True):
        for side in (-1.0, 1.0):
            walks.append(((mid_x, float(y + side * (r + w / 2))), half_x, w / 2, 0.0, "sidewalk"))
        roads.append(((mid_x, float(y)), half_x, float(r), 0.0, "road"))
    lots = np.zeros((ny, nx, 4))
    prisms: list[PrismSpec] = []
    trees: list[TreeSpec] = []
    signs: list[SignSpec] = []
    foot: list[PathSpec] = []
    for j in range(ny):
        for i in range(nx):
            lot = (
                float(sx[i] + road_x[i] + walk_x[i]),
                float(sy[j] + road_y[j] + walk_y[j]),
                float(sx[i + 1] - road_x[i + 1] - walk_x[i + 1]),
                float(sy[j + 1] - road_y[j + 1] - walk_y[j + 1]),
            )
            lots[j, i] = lot
            side_walks = (walk_y[j], walk_x[i + 1], walk_y[j + 1], walk_x[i])
            b_rng = np.random.default_rng([cfg.seed, CITY_STREAM, 1, i, j])
            p, t, s, f = _block(b_rng, f"b{i}_{j}", lot, side_walks)
            prisms += p
            trees += t
            signs += s
            foot += f
    # candidate sites: per block, the road south of it and the road west of it
    cand: list[tuple[float, float]] = []
    cand_block: list[tuple[int, int]] = []
    for j in range(ny):
        for i in range(nx):
            x0, y0, x1, y1 = lots[j, i]
            s_rng = np.random.default_rng([cfg.seed, CITY_STREAM, 2, i, j])
            u = s_rng.uniform(-0.3, 0.3, 2)
            v = s_rng.uniform(-1.0, 1.0, 2)
            cand.append(((x0 + x1) / 2 + u[0] * (x1 - x0), sy[j] + v[0] * (road_y[j] - 1.0)))
            cand.append((sx[i] + v[1] * (road_x[i] - 1.0), (y0 + y1) / 2 + u[1] * (y1 - y0)))
            cand_block += [(i, j), (i, j)]
    pick = np.floor(np.arange(k) * (len(cand) / k)).astype(np.int64)
    sites = np.array([cand[p] for p in pick], dtype=np.float64)
    plan = Plan(
        slope,
        tuple(prisms),
        tuple(trees),
        tuple(signs),
        tuple(walks + foot + roads),  # later regions win: roads over sidewalks
        sites,
        bounds,
    )
    return CityPlan(plan, (nx, ny), sx, sy, lots, np.array([cand_block[p] for p in pick]))


class City:
    """A city laid out from a :class:`CityConfig`, ready to cast station by station.

    Parameters
    ----------
    config : CityConfig
        The city; :attr:`layout` is drawn on construction, the scanner's
        angular step from a pilot cast of up to 12 stations.
    """

    def __init__(self, config: CityConfig) -> None:
        if not isinstance(config, CityConfig):
            raise ConfigError(f"City: config must be a CityConfig, got {type(config).__name__}")
        self.config = config
        self.layout = city_plan(config)
        self.scene_config = config.scene_config()
        self.scene = Scene(self.scene_config, self.layout.plan)
        self.tables = SurfaceTables.of(self.scene)
        self._bounds = np.array([ob.bound[:3] for ob in self.scene.static])
        self._paths = self.layout.plan.paths
        self._path_geom = np.array(
            [(c[0], c[1], hl, hw, ang) for c, hl, hw, ang, _ in self._paths]
        )
        self.grid = make_grid(self.scene_config, self._choose_step())

    @property
    def n_stations(self) -> int:
        """Stations (scans) of the city."""
        return int(self.scene.stations.shape[0])

    @property
    def station_positions(self) -> np.ndarray:
        """(S, 3) scanner positions, output frame (origin added)."""
        return self.scene.stations + np.asarray(self.config.origin, dtype=np.float64)

    def objects_near(self, station: int) -> list[Any]:
        """The scene's shapes that a ray of ``station`` can hit within ``max_range``
        (their bounding cylinders reach that close), in the scene's order."""
        o = self.scene.stations[station]
        d = np.hypot(self._bounds[:, 0] - o[0], self._bounds[:, 1] - o[1]) - self._bounds[:, 2]
        keep = np.flatnonzero(d <= self.scene_config.max_range)
        return [self.scene.static[i] for i in keep]

    def paths_near(self, station: int) -> list[PathSpec]:
        """The pathway regions within ``max_range`` of ``station`` (in their order)."""
        o = self.scene.stations[station]
        g = self._path_geom
        a = np.radians(g[:, 4])
        dx, dy = o[0] - g[:, 0], o[1] - g[:, 1]
        u = np.abs(dx * np.cos(a) + dy * np.sin(a)) - g[:, 2]
        v = np.abs(-dx * np.sin(a) + dy * np.cos(a)) - g[:, 3]
        dist = np.hypot(np.maximum(u, 0.0), np.maximum(v, 0.0))
        return [self._paths[i] for i in np.flatnonzero(dist <= self.scene_config.max_range)]

    def _choose_step(self) -> float:
        """Angular step (radians) for about ``n_points`` points over all stations."""
        cfg = self.scene_config
        k = self.n_stations
        span = math.radians(cfg.elevation_max - cfg.elevation_min)
        sample = np.unique(np.linspace(0, k - 1, min(k, _PILOT_STATIONS)).round().astype(int))
        guess = math.sqrt(0.5 * 2 * math.pi * span * k / self.config.n_points)
        pilot = max(2.5 * guess, math.sqrt(2 * math.pi * span * sample.size / 40_000.0))
        grid = make_grid(cfg, min(pilot, math.radians(3.0)))
        hits = sum(
            cast_scan(
                self.objects_near(int(s)),
                self.scene.stations[int(s)],
                grid,
                cfg,
                salt_of(cfg.seed, 99, int(s), 0),
            )[0].size
            for s in sample
        )
        frac = hits / (grid.shape[0] * grid.shape[1] * sample.size)
        return math.sqrt(frac * 2 * math.pi * span * k / self.config.n_points)

    def scan(self, station: int) -> dict[str, np.ndarray]:
        """The points of one station's scan (the arrays of
        :func:`pipeline.sim.raycast.scan_points`, ``xyz`` in the output frame)."""
        if not 0 <= station < self.n_stations:
            raise ConfigError(
                f"City.scan: station {station!r} is out of range; valid: 0 .. {self.n_stations - 1}"
            )
        pts = scan_points(
            self.scene,
            self.grid,
            station,
            0,
            self.objects_near(station),
            tables=self.tables,
            paths=self.paths_near(station),
        )
        pts["xyz"] = pts["xyz"] + np.asarray(self.config.origin, dtype=np.float64)
        return pts

    def scans(self) -> Iterator[tuple[int, dict[str, np.ndarray]]]:
        """``(station, points)`` of every station in turn (one in memory at a time)."""
        for s in range(self.n_stations):
            yield s, self.scan(s)

    def plane_table(self, counts: np.ndarray) -> list[dict[str, Any]]:
        """The exact planes (output frame) with ``counts[i]`` points on plane ``i``."""
        origin = np.asarray(self.config.origin, dtype=np.float64)
        return [
            {
                "plane_id": i,
                "normal": [float(v) for v in n],
                "offset": float(d - n @ origin),
                "classification": int(cls),
                "name": name,
                "n_points": int(counts[i]),
            }
            for i, (n, d, cls, name) in enumerate(self.scene.reg.planes)
        ]


def _empty_out(out: pathlib.Path) -> None:
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {str(out)!r} is a file; give a new or empty folder")
    if out.is_dir() and any(out.iterdir()):
        raise ConfigError(
            f"--out {str(out)!r} already holds files; give a new or empty folder "
            "(the city's scans are not written over other files)"
        )
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create output directory {str(out)!r}: {exc}") from exc


def _complete_city(folder: pathlib.Path, config: CityConfig) -> dict[str, Any] | None:
    """``city.json`` of ``folder`` if it is the complete city of ``config``, else None."""
    try:
        doc = json.loads((folder / "city.json").read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(doc, dict) or doc.get("config") != config.to_dict():
        return None
    names = [str(s.get("path", "")) for s in doc.get("scans", []) if isinstance(s, dict)]
    files = [folder / "manifest.toml", *(folder / n for n in names)]
    if len(names) != config.n_stations or not all(f.is_file() for f in files):
        return None
    return doc


def simulate_city(
    config: CityConfig,
    out: str | pathlib.Path,
    *,
    log: Callable[[str], None] | None = None,
    reuse: bool = False,
) -> dict[str, Any]:
    """Simulate a city station by station into ``out``: scans, manifest and truth.

    Writes ``scan_000.las`` ... (one LAS 1.4 file per station, the format of
    :func:`pipeline.sim.write.write_scans_las`: classification, ``plane_id``,
    ``row``, ``col``, ``range``; ``point_source_id`` the station), each to a
    temporary name first, then ``manifest.toml`` (each scan's station and
    position, :mod:`pipeline.manifest`) and ``city.json`` (the configuration,
    the grid, the angular step, the points per scan and the plane table with
    its point counts). Only one station's points are in memory at a time.

    Parameters
    ----------
    config : CityConfig
        The city.
    out : str or Path
        A new or empty folder.
    log : callable, optional
        Receives a progress line about every tenth of the stations.
    reuse : bool
        If ``out`` already holds the complete city of this configuration (its
        ``city.json``, manifest and every scan file), return it without
        simulating again (``urbanmodel demo`` re-run to resume its job).

    Returns
    -------
    dict
        The contents of ``city.json`` plus ``seconds`` (the simulation's wall
        time) and ``manifest`` (its path).

    Raises
    ------
    ConfigError
        ``out`` is a file or holds files.
    InputError
        ``out`` cannot be created or written.
    """
    t0 = time.perf_counter()
    folder = pathlib.Path(out)
    if reuse:
        done = _complete_city(folder, config)
        if done is not None:
            if log is not None:
                log(f"simulate: {folder} already holds this city ({done['points']} points)")
            return {**done, "seconds": 0.0, "manifest": str(folder / "manifest.toml")}
    _empty_out(folder)
    city = City(config)
    k = city.n_stations
    width = max(3, len(str(k - 1)))
    counts = np.zeros(len(city.scene.reg.planes), dtype=np.int64)
    entries: list[tuple[pathlib.Path, int, Any, int]] = []
    scans: list[dict[str, Any]] = []
    total = 0
    step = max(1, k // 10)
    positions = city.station_positions
    if log is not None:
        nx, ny = city.layout.shape
        log(
            f"simulate: a city of {nx} x {ny} blocks, {k} stations, "
            f"{len(city.layout.plan.prisms)} buildings, {len(city.layout.plan.trees)} trees "
            f"(seed {config.seed}, step {math.degrees(city.grid.d_az):.3f} deg)"
        )
    for s, pts in city.scans():
        path = folder / f"scan_{s:0{width}d}.las"
        tmp = folder / f".{path.stem}.tmp.las"
        try:
            write_scan_las(tmp, pts)
            os.replace(tmp, path)
        except OSError as exc:
            raise InputError(f"cannot write {str(path)!r}: {exc}") from exc
        pid = pts["pid"]
        counts += np.bincount(pid[pid >= 0], minlength=counts.size)
        n = int(pid.size)
        total += n
        entries.append((path, s, positions[s], 0))
        scans.append({"path": path.name, "station": s, "points": n})
        if log is not None and ((s + 1) % step == 0 or s + 1 == k):
            el = time.perf_counter() - t0
            log(f"simulate: {s + 1}/{k} stations, {total} points, {el:.1f} s")
    manifest = write_manifest(entries, folder, f"a simulated city of {k} stations")
    nx, ny = city.layout.shape
    doc = {
        "format": "urbanmodel-city",
        "version": 1,
        "config": config.to_dict(),
        "scanner": city.scene_config.to_dict(),
        "blocks": [nx, ny],
        "bounds_local": list(city.layout.plan.bounds or ()),
        "angular_step_deg": [math.degrees(city.grid.d_el), math.degrees(city.grid.d_az)],
        "grid_shape": list(city.grid.shape),
        "stations": k,
        "buildings": len(city.layout.plan.prisms),
        "trees": len(city.layout.plan.trees),
        "signboards": len(city.layout.plan.signs),
        "points": total,
        "scans": scans,
        "planes": city.plane_table(counts),
    }
    try:
        (folder / "city.json").write_text(json.dumps(doc, indent=1))
    except OSError as exc:
        raise InputError(f"cannot write {str(folder / 'city.json')!r}: {exc}") from exc
    return {**doc, "seconds": time.perf_counter() - t0, "manifest": str(manifest)}
