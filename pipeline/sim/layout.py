"""What the city block holds, before any shape is built: the fixed and random layouts.

A layout is a :class:`Plan`: the ground slope, the pathway regions (streets with
their sidewalks, a footpath; grass elsewhere), the building footprints, the
trees, the signboards and the scanner sites. :class:`pipeline.sim.scene.Scene`
builds the same registry of surfaces and planes from either plan, so the truth
(classes, LAS codes, plane table) of a random block is made exactly like the
fixed one's.

``layout = "fixed"`` (:func:`fixed_plan`, the default) is the hand-made block of
the tables below, with :data:`~pipeline.sim.config.STATION_SITES`; the seed
changes only noise and pedestrians. ``layout = "random"`` (:func:`random_plan`)
draws a block from a :class:`numpy.random.Generator` seeded with the layout seed
(``layout_seed``, absent: ``seed``), so scans of two seeds are two different
places ("train on one block, test on another"). The block is the same square
``|x|, |y| <= 60 m``; the draws, in this order (uniform unless said otherwise;
angles in degrees):

* ground slope: ``dz/dx, dz/dy`` each in [-0.01, 0.01] (``ground_slope`` is the
  fixed layout's);
* streets: one roughly along x (angle in [-12, 12], centre line through
  ``y0`` in [-20, 20]) and one roughly along y (angle 90 + [-12, 12], through
  ``x0`` in [-20, 20]); with probability 1/2 a third one parallel to one of
  them, 30-40 m from it (kept within 48 m of the centre). Each has a road of
  half width [3, 5] m and a sidewalk of width [1.5, 3] m on both sides, and
  crosses the whole block;
* footpath: with probability 0.7, a path of length [8, 20] m, half width
  [0.75, 1.25] m, any angle, centred within 50 m of the centre;
* box buildings: 3-8 wanted (fewer when 60 draws cannot place one), half
  sides [3.5, 12] m, height [5, 24] m, a facade material among brick,
  plaster, concrete, sandstone, panel, darkbrick; with probability 0.7 the
  box fronts a street (a random one and side, along it within 50 m of its
  centre, rotated by the street's angle + [-20, 20], set back [1, 6] m from
  the sidewalk), else centre within 54 m and rotation [-45, 45]; with probability 0.85 a window grid (sill [0.8, 1.3] m, floor
  pitch [2.8, 3.6] m, window height [1.2, min(2, pitch - 1)] m, horizontal
  pitch [2, 3.6] m, width [1, min(1.8, pitch - 0.6)] m, margin 1.2 m). A
  footprint lies within 57 m of the centre, 1 m clear of every street (road
  and sidewalks) and of the footpath, 2 m clear of the other buildings;
* the polygonal building (``polygon0``, the thesis's "cylinder-like
  building"), with probability 0.6: 6-12 sides, circumradius [5, 10] m,
  height [8, 20] m, white, no windows, placed like a box;
* trees: 5-14 wanted, trunk radius [0.15, 0.4] m, crown semi-axes x in
  [2, 4] m, y = x times [0.8, 1.25] (axis-aligned ellipsoids), vertical
  [2.5, 4.5] m, crown bottom [1.3, 3] m above the ground. A trunk stands
  0.5 m clear of the streets and the footpath, its crown over no road
  (sidewalks may be shaded) and 0.5 m clear of the buildings, within 58 m of
  the centre; trunks are at least 0.8 x the sum of the two crown radii apart;
* signboards: 2-6 wanted, the post on a sidewalk (30-70 % of its width from
  the kerb), the board facing along or across its street (a multiple of 90
  plus [-15, 15]), width [1, 2] m, height [0.7, 1.3] m, bottom [1.9, 2.4] m
  above the ground; the board 0.3 m clear of buildings and trunks, posts 4 m
  apart;
* stations: ``stations`` sites on the roads (station k on street ``k mod
  streets`` first), 1 m inside the kerb, within 52 m of the centre, 2 m from
  posts and trunks, 15 m apart (the spacing shrinks if the sites do not fit).
  A station on a road sees the ground, its street and whatever faces it.

Why: copying the label of the nearest point of one scan to the points of
another (scipy cKDTree on xyz, 200 k-point scans) scores OA 0.9997 from seed 1
to seed 2 of the fixed block -- it measures memorisation -- but 0.587 from
random layout 11 to 12 and 0.306 from 11 to 13 (about the share of the
majority class, pathway, 0.60-0.65).

A draw is retried up to its attempts and then dropped (never relaxed), except
the stations, whose number is the configured one. Names are as in the fixed
layout (``buildingK``, ``polygon0``, ``treeK``, ``signK``), so plane names are too.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pipeline.sim.config import STATION_SITES, SceneConfig
from pipeline.sim.geometry import Windows

__all__ = [
    "EXTENT",
    "FACADES",
    "PathSpec",
    "Plan",
    "PrismSpec",
    "SignSpec",
    "TreeSpec",
    "box_verts",
    "clear_of",
    "disc",
    "draw_windows",
    "fixed_plan",
    "polygon_verts",
    "random_plan",
]

EXTENT = 60.0  # half side of the ground square, metres

# -------------------------------------------------------------------- the fixed block
_BOXES: tuple[tuple[str, tuple[float, float], tuple[float, float], float, float, str, Windows], ...] = (
    # name, centre xy, half sizes, height, rotation (deg), material, windows
    ("building0", (27.0, 22.0), (11.0, 6.0), 7.0, 0.0, "brick", Windows(1.0, 3.0, 1.5, 3.0, 1.4)),
    ("building1", (12.5, 20.0), (4.5, 10.0), 12.0, 0.0, "plaster", Windows(1.0, 3.2, 1.6, 3.2, 1.5)),
    ("building2", (28.0, 46.0), (9.0, 5.0), 18.0, 25.0, "concrete", Windows(1.2, 3.5, 1.8, 2.6, 1.6)),
    ("building3", (-30.0, -28.0), (12.0, 7.0), 10.0, -30.0, "sandstone", Windows(1.0, 3.0, 1.4, 3.5, 1.2)),
    ("building4", (16.0, -16.0), (8.0, 6.0), 10.0, 0.0, "panel", Windows(0.8, 3.0, 2.0, 2.0, 1.6)),
    ("building5", (42.0, -36.0), (8.0, 12.0), 22.0, 12.0, "darkbrick", Windows(1.0, 3.4, 1.7, 2.8, 1.3)),
)  # fmt: skip
# name, centre xy, circumradius, sides, height, rotation (deg), material
_POLYGONS: tuple[tuple[str, tuple[float, float], float, int, float, float, str], ...] = (
    ("polygon0", (-30.0, 30.0), 9.0, 10, 14.0, 9.0, "white"),
)
# name, xy, trunk radius, crown centre height, crown semi-axes (horizontal, vertical)
_TREES: tuple[tuple[str, tuple[float, float], float, float, float, float], ...] = (
    ("tree0", (25.0, 12.0), 0.35, 5.5, 3.4, 4.2),  # occludes building0/face0 from station 0
    ("tree1", (45.0, 10.5), 0.25, 5.0, 2.6, 3.0),
    ("tree2", (-13.0, 9.0), 0.25, 5.5, 3.0, 3.2),
    ("tree3", (-45.0, 10.5), 0.30, 6.0, 3.2, 3.5),
    ("tree4", (-14.0, 42.0), 0.30, 6.5, 3.5, 4.0),
    ("tree5", (-12.0, -12.0), 0.25, 5.0, 2.8, 3.0),
    ("tree6", (-52.0, -12.0), 0.30, 5.5, 3.0, 3.2),
    ("tree7", (-20.0, -52.0), 0.30, 6.0, 3.4, 3.6),
    ("tree8", (33.0, -10.0), 0.25, 5.0, 2.5, 3.0),
    ("tree9", (52.0, 30.0), 0.30, 6.0, 3.2, 3.8),
    ("tree10", (12.0, -45.0), 0.25, 5.0, 2.8, 3.0),
)
# name, post xy, board normal azimuth (deg), width, height, bottom above ground
_SIGNS: tuple[tuple[str, tuple[float, float], float, float, float, float], ...] = (
    ("sign0", (10.0, -5.8), 180.0, 1.6, 0.9, 2.1),
    ("sign1", (-5.8, 15.0), 270.0, 1.4, 1.0, 2.2),
    ("sign2", (-20.0, 5.8), 60.0, 1.8, 0.8, 2.0),
    ("sign3", (5.8, -40.0), 0.0, 1.2, 1.2, 2.0),
)
# pathway regions: centre xy, half length, half width, angle (deg), material;
# later entries win (roads over sidewalks)
_PATHS: tuple[tuple[tuple[float, float], float, float, float, str], ...] = (
    ((0.0, 5.25), 60.0, 1.25, 0.0, "sidewalk"),
    ((0.0, -5.25), 60.0, 1.25, 0.0, "sidewalk"),
    ((5.25, 0.0), 60.0, 1.25, 90.0, "sidewalk"),
    ((-5.25, 0.0), 60.0, 1.25, 90.0, "sidewalk"),
    ((-14.0, 14.0), 9.5, 1.0, 135.0, "footpath"),
    ((0.0, 0.0), 60.0, 4.0, 0.0, "road"),
    ((0.0, 0.0), 60.0, 4.0, 90.0, "road"),
)


def _rot(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])


@dataclass(frozen=True, eq=False)
class PrismSpec:
    name: str
    verts: np.ndarray  # (k, 2) counter-clockwise footprint
    height: float  # above the ground at the footprint's centre
    material: str
    windows: Windows | None


@dataclass(frozen=True)
class TreeSpec:
    name: str
    xy: tuple[float, float]
    trunk_radius: float
    crown_height: float  # crown centre above the ground
    crown_axes: tuple[float, float, float]


@dataclass(frozen=True)
class SignSpec:
    name: str
    xy: tuple[float, float]  # post
    azimuth: float  # board normal, degrees
    width: float
    height: float
    bottom: float  # above the ground


# centre xy, half length, half width, angle (deg), material; later entries win
PathSpec = tuple[tuple[float, float], float, float, float, str]


@dataclass(frozen=True, eq=False)
class Plan:
    """What a layout places: the input of :class:`~pipeline.sim.scene.Scene`'s builders."""

    slope: tuple[float, float]
    prisms: tuple[PrismSpec, ...]
    trees: tuple[TreeSpec, ...]
    signs: tuple[SignSpec, ...]
    paths: tuple[PathSpec, ...]
    sites: np.ndarray  # (S, 2) station xy
    # the ground's rectangle (x0, y0, x1, y1); None: the block's square |x|, |y| <= EXTENT
    bounds: tuple[float, float, float, float] | None = None


def box_verts(c: tuple[float, float], hx: float, hy: float, ang: float) -> np.ndarray:
    """The (4, 2) counter-clockwise corners of a rectangle: centre ``c``, half sides
    ``hx``, ``hy`` (metres), rotated by ``ang`` degrees."""
    local = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
    return local @ _rot(ang).T + np.asarray(c)


def polygon_verts(c: tuple[float, float], rad: float, k: int, ang: float) -> np.ndarray:
    """The (k, 2) counter-clockwise vertices of a regular k-gon of circumradius ``rad``."""
    a = np.radians(ang + 360.0 * np.arange(k) / k)
    return np.c_[np.cos(a), np.sin(a)] * rad + np.asarray(c)


def fixed_plan(cfg: SceneConfig) -> Plan:
    """The hand-made block (the module's tables and :data:`STATION_SITES`)."""
    prisms = [
        PrismSpec(name, box_verts(c, hx, hy, ang), h, mat, win)
        for name, c, (hx, hy), h, ang, mat, win in _BOXES
    ]
    prisms += [
        PrismSpec(name, polygon_verts(c, rad, k, ang), h, mat, None)
        for name, c, rad, k, h, ang, mat in _POLYGONS
    ]
    trees = [TreeSpec(name, xy, r, ch, (ah, ah, av)) for name, xy, r, ch, ah, av in _TREES]
    signs = [SignSpec(*row) for row in _SIGNS]
    sites = np.array(STATION_SITES[: cfg.stations], dtype=np.float64)
    return Plan(cfg.ground_slope, tuple(prisms), tuple(trees), tuple(signs), _PATHS, sites)


# -------------------------------------------------------------------- the random block
FACADES = ("brick", "plaster", "concrete", "sandstone", "panel", "darkbrick")
_STREET_HALF_LENGTH = 90.0  # a street crosses the whole square, rotated or not


@dataclass(frozen=True)
class _Street:
    centre: tuple[float, float]
    angle: float  # degrees, direction of the street
    road: float  # half width of the road
    walk: float  # width of each sidewalk

    @property
    def normal(self) -> np.ndarray:
        a = math.radians(self.angle)
        return np.array([-math.sin(a), math.cos(a)])

    @property
    def tangent(self) -> np.ndarray:
        a = math.radians(self.angle)
        return np.array([math.cos(a), math.sin(a)])

    def point(self, u: float, v: float) -> np.ndarray:
        return np.asarray(self.centre) + u * self.tangent + v * self.normal

    def strip(self, half_width: float) -> np.ndarray:
        return _rect(self.centre, _STREET_HALF_LENGTH, half_width, self.angle)


def _rect(c: tuple[float, float], hl: float, hw: float, ang: float) -> np.ndarray:
    return box_verts(c, hl, hw, ang)


def disc(xy: np.ndarray, r: float) -> np.ndarray:
    """A 12-gon circumscribing the circle of radius ``r`` (convex, conservative)."""
    a = np.radians(np.arange(12) * 30.0)
    return np.asarray(xy) + np.c_[np.cos(a), np.sin(a)] * (r / math.cos(math.pi / 12))


def _apart(a: np.ndarray, b: np.ndarray, gap: float) -> bool:
    """True if convex polygons ``a`` and ``b`` are at least ``gap`` apart along an edge
    normal of either (separating axes; this never overstates the distance)."""
    for poly in (a, b):
        e = np.roll(poly, -1, axis=0) - poly
        n = np.c_[e[:, 1], -e[:, 0]]
        n = n / np.linalg.norm(n, axis=1, keepdims=True)
        pa, pb = a @ n.T, b @ n.T
        if np.any(
            (pa.min(axis=0) - pb.max(axis=0) >= gap) | (pb.min(axis=0) - pa.max(axis=0) >= gap)
        ):
            return True
    return False


def clear_of(poly: np.ndarray, others: list[np.ndarray], gap: float) -> bool:
    """True if convex polygon ``poly`` is at least ``gap`` metres from each of ``others``
    (conservative: a pair may be refused that is in fact far enough apart)."""
    return all(_apart(poly, o, gap) for o in others)


def _inside(poly: np.ndarray, half: float) -> bool:
    return bool(np.all(np.abs(poly) <= half))


def _streets(rng: np.random.Generator) -> list[_Street]:
    def street(centre: tuple[float, float], angle: float) -> _Street:
        return _Street(centre, angle, float(rng.uniform(3.0, 5.0)), float(rng.uniform(1.5, 3.0)))

    along_x = street((0.0, float(rng.uniform(-20.0, 20.0))), float(rng.uniform(-12.0, 12.0)))
    along_y = street(
        (float(rng.uniform(-20.0, 20.0)), 0.0), 90.0 + float(rng.uniform(-12.0, 12.0))
    )
    out = [along_x, along_y]
    if rng.random() < 0.5:
        base = out[int(rng.integers(2))]
        off = float(rng.uniform(30.0, 40.0)) * (1.0 if rng.random() < 0.5 else -1.0)
        c = np.asarray(base.centre) + off * base.normal
        if np.max(np.abs(c)) > 48.0:
            c = np.asarray(base.centre) - off * base.normal
        if np.max(np.abs(c)) <= 48.0:
            out.append(street((float(c[0]), float(c[1])), base.angle))
    return out


def draw_windows(rng: np.random.Generator) -> Windows | None:
    """A window grid drawn from ``rng`` (none with probability 0.15; the ranges of the
    module's notes)."""
    if rng.random() >= 0.85:
        return None
    sill = float(rng.uniform(0.8, 1.3))
    floor = float(rng.uniform(2.8, 3.6))
    height = float(rng.uniform(1.2, min(2.0, floor - 1.0)))
    pitch = float(rng.uniform(2.0, 3.6))
    width = float(rng.uniform(1.0, min(1.8, pitch - 0.6)))
    return Windows(sill, floor, height, pitch, width)


def random_plan(cfg: SceneConfig) -> Plan:
    """A random block drawn from the layout seed (the ranges are the module's)."""
    rng = np.random.default_rng([cfg.effective_layout_seed, 0x1A70])
    slope = (float(rng.uniform(-0.01, 0.01)), float(rng.uniform(-0.01, 0.01)))
    streets = _streets(rng)
    paved = [s.strip(s.road + s.walk) for s in streets]
    roads = [s.strip(s.road) for s in streets]
    paths: list[PathSpec] = []
    for s in streets:
        for side in (-1.0, 1.0):
            c = s.point(0.0, side * (s.road + s.walk / 2))
            paths.append(
                ((float(c[0]), float(c[1])), _STREET_HALF_LENGTH, s.walk / 2, s.angle, "sidewalk")
            )
    foot: list[np.ndarray] = []
    if rng.random() < 0.7:
        c = rng.uniform(-50.0, 50.0, 2)
        hl, hw, ang = (
            float(rng.uniform(4.0, 10.0)),
            float(rng.uniform(0.75, 1.25)),
            float(rng.uniform(0.0, 180.0)),
        )
        rect = _rect((float(c[0]), float(c[1])), hl, hw, ang)
        if _inside(rect, EXTENT - 2.0):
            paths.append(((float(c[0]), float(c[1])), hl, hw, ang, "footpath"))
            foot.append(rect)
    for s in streets:
        paths.append((s.centre, _STREET_HALF_LENGTH, s.road, s.angle, "road"))

    prisms: list[PrismSpec] = []
    footprints: list[np.ndarray] = []

    def place(make: Callable[[], PrismSpec]) -> None:
        for _attempt in range(60):
            spec = make()
            v = spec.verts
            if (
                _inside(v, 57.0)
                and clear_of(v, paved + foot, 1.0)
                and clear_of(v, footprints, 2.0)
            ):
                prisms.append(spec)
                footprints.append(v)
                return

    def box() -> PrismSpec:
        c = rng.uniform(-54.0, 54.0, 2)
        hx, hy = (float(a) for a in rng.uniform(3.5, 12.0, 2))
        h = float(rng.uniform(5.0, 24.0))
        ang = float(rng.uniform(-45.0, 45.0))
        mat = FACADES[int(rng.integers(len(FACADES)))]
        win = draw_windows(rng)
        if rng.random() < 0.7:  # fronting a street, set back from its sidewalk
            st = streets[int(rng.integers(len(streets)))]
            side = 1.0 if rng.random() < 0.5 else -1.0
            ang = st.angle + float(rng.uniform(-20.0, 20.0))
            turn = math.radians(ang - st.angle)
            depth = abs(hx * math.sin(turn)) + abs(hy * math.cos(turn))
            back = st.road + st.walk + float(rng.uniform(1.0, 6.0)) + depth
            c = st.point(float(rng.uniform(-50.0, 50.0)), side * back)
        verts = box_verts((float(c[0]), float(c[1])), hx, hy, ang)
        return PrismSpec(f"building{len(prisms)}", verts, h, mat, win)

    for _ in range(int(rng.integers(3, 9))):
        place(box)
    if rng.random() < 0.6:

        def polygon() -> PrismSpec:
            c = rng.uniform(-54.0, 54.0, 2)
            k = int(rng.integers(6, 13))
            rad, h = float(rng.uniform(5.0, 10.0)), float(rng.uniform(8.0, 20.0))
            ang = float(rng.uniform(0.0, 360.0 / k))
            verts = polygon_verts((float(c[0]), float(c[1])), rad, k, ang)
            return PrismSpec("polygon0", verts, h, "white", None)

        place(polygon)

    trees: list[TreeSpec] = []
    crowns_r: list[float] = []
    for _ in range(int(rng.integers(5, 15))):
        for _attempt in range(80):
            xy = rng.uniform(-55.0, 55.0, 2)
            r = float(rng.uniform(0.15, 0.4))
            ax = float(rng.uniform(2.0, 4.0))
            ay = ax * float(rng.uniform(0.8, 1.25))
            av = float(rng.uniform(2.5, 4.5))
            ch = av + float(rng.uniform(1.3, 3.0))
            big = max(ax, ay)
            crown = disc(xy, big)
            if not _inside(crown, 58.0):
                continue
            if not clear_of(disc(xy, r), paved + foot, 0.5):
                continue
            if not (clear_of(crown, roads, 0.0) and clear_of(crown, footprints, 0.5)):
                continue
            if any(
                math.hypot(xy[0] - t.xy[0], xy[1] - t.xy[1]) < 0.8 * (big + rt)
                for t, rt in zip(trees, crowns_r, strict=True)
            ):
                continue
            trees.append(
                TreeSpec(f"tree{len(trees)}", (float(xy[0]), float(xy[1])), r, ch, (ax, ay, av))
            )
            crowns_r.append(big)
            break

    signs: list[SignSpec] = []
    trunks = [disc(np.asarray(t.xy), t.trunk_radius) for t in trees]
    for _ in range(int(rng.integers(2, 7))):
        for _attempt in range(60):
            st = streets[int(rng.integers(len(streets)))]
            side = 1.0 if rng.random() < 0.5 else -1.0
            u = float(rng.uniform(-50.0, 50.0))
            v = side * (st.road + st.walk * float(rng.uniform(0.3, 0.7)))
            xy = st.point(u, v)
            az = st.angle + 90.0 * int(rng.integers(4)) + float(rng.uniform(-15.0, 15.0))
            w, h = float(rng.uniform(1.0, 2.0)), float(rng.uniform(0.7, 1.3))
            bottom = float(rng.uniform(1.9, 2.4))
            if np.max(np.abs(xy)) > 55.0:
                continue
            if not clear_of(disc(xy, 0.05), roads, 0.3):  # on a sidewalk, not another road
                continue
            board = _rect((float(xy[0]), float(xy[1])), w / 2, 0.05, az + 90.0)
            if not (clear_of(board, footprints, 0.3) and clear_of(board, trunks, 0.3)):
                continue
            if any(math.hypot(xy[0] - s.xy[0], xy[1] - s.xy[1]) < 4.0 for s in signs):
                continue
            signs.append(
                SignSpec(f"sign{len(signs)}", (float(xy[0]), float(xy[1])), az, w, h, bottom)
            )
            break

    posts = [np.asarray(s.xy) for s in signs] + [np.asarray(t.xy) for t in trees]
    sites: list[np.ndarray] = []
    spacing = 15.0
    attempts = 0
    while len(sites) < cfg.stations:
        k = len(sites)
        st = (
            streets[k % len(streets)]
            if attempts < 100
            else streets[int(rng.integers(len(streets)))]
        )
        xy = st.point(
            float(rng.uniform(-48.0, 48.0)), float(rng.uniform(-1.0, 1.0)) * (st.road - 1.0)
        )
        attempts += 1
        if attempts % 50 == 0:
            spacing *= 0.8
        if np.max(np.abs(xy)) > 52.0:
            continue
        if any(np.hypot(*(xy - p)) < 2.0 for p in posts):
            continue
        if any(np.hypot(*(xy - q)) < spacing for q in sites):
            continue
        sites.append(xy)
        attempts = 0
    return Plan(
        slope,
        tuple(prisms),
        tuple(trees),
        tuple(signs),
        tuple(paths),
        np.array(sites, dtype=np.float64),
    )
