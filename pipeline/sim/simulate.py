"""Synthetic terrestrial LIDAR scans of a city block: the demo scene and test truth.

A fixed city block of about 120 m x 120 m is ray-cast from several scanner
stations on a regular angular grid, the way a terrestrial scanner (the thesis used
a Riegl LMS-Z420i) samples a street: every ray returns its FIRST hit, so near
objects cast shadows on what lies behind them, and the point density falls with
range because the grid is angular. Every point carries its ground truth: the
semantic class, the id of the plane it lies on, the station, scan and ray indices.

Thesis sections this scene is built to exercise:

* ch. 2 (occlusion removal): with ``pedestrians=True`` every station is scanned
  twice (two "times"); pedestrians walk between the two scans, and for every ray
  direction the return with the greatest range is the background (the thesis's
  rule for LIDAR scans taken from the same station);
* ch. 4-5 (super-voxels, mCRF classes): the five classes of the thesis with
  their LAS codes from :mod:`pipeline.classes` -- vegetation 5 (tree crowns),
  trunk 64, man-made 6 (facades, window panes, signboards and their posts),
  pathway 11 (road, sidewalks, a footpath), terrain 2 (grass); pedestrians are
  clutter and keep ASPRS 1 (unclassified);
* ch. 5-6 (RANSAC plane patches, modified IGMM): every planar surface has a
  plane id and an exact plane in :attr:`SyntheticScan.planes`; the scene holds
  box buildings rotated by non-axis angles, window panes recessed behind their
  facades, a 10-sided polygonal building whose sides are separate planes (the
  thesis's "cylinder-like building") and a facade split in two by a tree's
  occlusion (``building0/face0`` behind ``tree0`` as seen from station 0).

Geometry (local metric frame, x east, y north, z up; :attr:`SceneConfig.origin`
is added to every output coordinate):

* ground: one gently sloped plane ``z = gx x + gy y`` (one plane id, although its
  points are pathway or terrain by region) over the square ``|x|, |y| <= 60 m``;
  rays that miss everything return nothing (sky, or beyond the block);
* buildings are convex vertical prisms (boxes and a decagon). Windows are
  rectangular holes in a facade; a ray through a hole hits the window pane, a
  plane ``window_depth`` behind the facade (one plane id per facade,
  ``"<building>/faceK/recess"``, since all panes of a facade are one geometric
  plane; the reveals are not modelled). Roofs are planes in the table but a
  scanner below them never sees them;
* tree crowns are ellipsoidal participating media: a ray inside a crown is
  scattered with probability ``1 - exp(-crown_density * metres)``, so crown
  points fill the volume; trunks and posts are solid vertical cylinders;
* signboards are two-sided rectangles (blue front, white back) on a post.

The intersections are vectorised per object over the block of the angular grid
the object can occupy as seen from the station (its bounding cylinder), rows are
processed in bands of at most ``chunk_rays`` rays, and a running minimum range
keeps the first hit. Random numbers are counter-based (a hash of seed, scan and
ray) or drawn per scan in ray order, so the output depends on the seed only,
not on ``chunk_rays``.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.classes import CLASSES, UNCLASSIFIED
from pipeline.errors import ConfigError, InputError

__all__ = [
    "BuildingTruth",
    "PedestrianTruth",
    "PlaneTruth",
    "SceneConfig",
    "SceneLayout",
    "SignboardTruth",
    "SyntheticScan",
    "TreeTruth",
    "city_block_layout",
    "simulate_city_block",
    "write_scans_las",
]

_CODE = {c.name: c.las_code for c in CLASSES}
VEGETATION = _CODE["vegetation"]
TRUNK = _CODE["trunk"]
MAN_MADE = _CODE["man-made"]
PATHWAY = _CODE["pathway"]
TERRAIN = _CODE["terrain"]

_EXTENT = 60.0  # half side of the ground square, metres
_ABSORB = -2  # surface id of a ray that is stopped without a return
# pedestrians are cylinders from this height above the ground: feet, which are
# within range noise of the ground, would defeat the greater-range rule
_PED_CLEARANCE = 0.15
_FULL16 = 65535.0

# Candidate scanner sites along the streets (local xy, metres); ``stations=k``
# uses the first k. With the default 4 every building is seen by a station.
_STATION_SITES: tuple[tuple[float, float], ...] = (
    (20.0, -1.8),
    (-1.8, 26.0),
    (-26.0, 1.8),
    (1.8, -28.0),
    (44.0, 1.8),
    (-1.8, -50.0),
    (-48.0, -1.8),
    (1.8, 50.0),
    (0.5, 0.5),
)


# --------------------------------------------------------------------- config
def _bad(name: str, value: Any, valid: str, fix: str = "") -> ConfigError:
    msg = f"SceneConfig.{name}={value!r} is invalid: expected {valid}"
    return ConfigError(msg + (f" ({fix})" if fix else ""))


def _check_int(name: str, value: Any, lo: int, hi: int, fix: str = "") -> None:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise _bad(name, value, f"an integer in [{lo}, {hi}]", fix)
    if not lo <= int(value) <= hi:
        raise _bad(name, value, f"an integer in [{lo}, {hi}]", fix)


def _check_float(name: str, value: Any, lo: float, hi: float, fix: str = "") -> None:
    ok = not isinstance(value, bool) and isinstance(value, int | float | np.integer | np.floating)
    if not ok or not math.isfinite(float(value)) or not lo <= float(value) <= hi:
        raise _bad(name, value, f"a finite number in [{lo}, {hi}]", fix)


@dataclass(frozen=True)
class SceneConfig:
    """Parameters of the synthetic city-block scan (validated on construction).

    Parameters
    ----------
    n_points : int
        Target total number of returned points over all scans; the angular step
        of the scanner grid is chosen (from a coarse pilot cast) so the count
        lands within a few per cent of it. Range [1_000, 100_000_000],
        default 1_000_000 (the thesis's large-scale scan had 1,009,942 points).
    stations : int
        Number of scanner stations, taken in order from fixed sites along the
        streets. Range [1, 9], default 4 (every building seen by a station).
    range_noise : float
        Standard deviation of the Gaussian range noise, metres. Range [0, 0.2],
        default 0.01 (thesis sensor noise sigma about 0.005-0.05 m, ch. 3-4).
    max_range : float
        Maximum range of the scanner, metres; farther hits return nothing.
        Range [1, 2000], default 120.
    pedestrians : bool
        Put walking pedestrians (class 1, plane id -1) on the sidewalks; they are
        at different places in the successive scans of a station (thesis ch. 2).
        Default False.
    origin : tuple of 3 float
        Offset added to every output coordinate, metres (e.g. a UTM origin
        ``(500000, 4000000, 0)``). Each |component| <= 1e8, default (0, 0, 0).
    seed : int
        Seed of every random draw (range noise, crown scattering, colour
        noise, pedestrian walks); the layout of the block is fixed.
        Range [0, 2**63 - 1], default 0.
    scans_per_station : int or None
        Scans (times) per station. None (default) means 2 with pedestrians and
        1 without. Range [1, 8].
    n_pedestrians : int
        Number of pedestrians when ``pedestrians`` is on (fewer may be placed
        if the walk constraints cannot be met). Range [1, 40], default 8.
    pedestrian_step : float
        Distance a pedestrian walks between two successive scans, metres.
        Range [1, 10], default 3.
    station_height : float
        Height of the scanner above the ground, metres. Range [0.5, 3],
        default 1.7.
    elevation_min, elevation_max : float
        Elevation range of the scanner, degrees. Range [-89, 89] with
        min < max, defaults -40 and 60.
    crown_density : float
        Scattering coefficient of tree crowns, per metre: a ray inside a crown
        returns within one metre with probability 1 - exp(-crown_density).
        Range [0.01, 100], default 1.0.
    window_depth : float
        Depth of the window panes behind the facade, metres. Range [0.02, 2],
        default 0.2.
    ground_slope : tuple of 2 float
        Ground gradient (dz/dx, dz/dy), each in [-0.01, 0.01], default
        (0.008, -0.004) (a gently sloped street).
    colour_noise : float
        Standard deviation of the per-point RGB noise as a fraction of full
        scale. Range [0, 0.5], default 0.03.
    chunk_rays : int
        Maximum rays cast at once (memory bound only; the output does not
        depend on it). Range [10_000, 100_000_000], default 500_000.
    """

    n_points: int = 1_000_000
    stations: int = 4
    range_noise: float = 0.01
    max_range: float = 120.0
    pedestrians: bool = False
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    seed: int = 0
    scans_per_station: int | None = None
    n_pedestrians: int = 8
    pedestrian_step: float = 3.0
    station_height: float = 1.7
    elevation_min: float = -40.0
    elevation_max: float = 60.0
    crown_density: float = 1.0
    window_depth: float = 0.2
    ground_slope: tuple[float, float] = (0.008, -0.004)
    colour_noise: float = 0.03
    chunk_rays: int = 500_000

    def __post_init__(self) -> None:
        _check_int("n_points", self.n_points, 1_000, 100_000_000)
        _check_int("stations", self.stations, 1, len(_STATION_SITES))
        _check_float("range_noise", self.range_noise, 0.0, 0.2)
        _check_float("max_range", self.max_range, 1.0, 2000.0)
        if not isinstance(self.pedestrians, bool | np.bool_):
            raise _bad("pedestrians", self.pedestrians, "True or False")
        _check_vector("origin", self.origin, 3, 1e8)
        _check_int("seed", self.seed, 0, 2**63 - 1)
        if self.scans_per_station is not None:
            _check_int("scans_per_station", self.scans_per_station, 1, 8, "or None for auto")
        _check_int("n_pedestrians", self.n_pedestrians, 1, 40)
        _check_float("pedestrian_step", self.pedestrian_step, 1.0, 10.0)
        _check_float("station_height", self.station_height, 0.5, 3.0)
        _check_float("elevation_min", self.elevation_min, -89.0, 89.0)
        _check_float("elevation_max", self.elevation_max, -89.0, 89.0)
        if not self.elevation_min < self.elevation_max:
            raise _bad(
                "elevation_max",
                self.elevation_max,
                f"a value > elevation_min={self.elevation_min!r}",
                "swap the two elevations",
            )
        _check_float("crown_density", self.crown_density, 0.01, 100.0)
        _check_float("window_depth", self.window_depth, 0.02, 2.0)
        _check_vector("ground_slope", self.ground_slope, 2, 0.01)
        _check_float("colour_noise", self.colour_noise, 0.0, 0.5)
        _check_int("chunk_rays", self.chunk_rays, 10_000, 100_000_000)
        object.__setattr__(self, "origin", tuple(float(v) for v in self.origin))
        object.__setattr__(self, "ground_slope", tuple(float(v) for v in self.ground_slope))

    @property
    def n_times(self) -> int:
        """Scans per station actually made (resolves ``scans_per_station=None``)."""
        if self.scans_per_station is not None:
            return int(self.scans_per_station)
        return 2 if self.pedestrians else 1

    def to_dict(self) -> dict[str, Any]:
        """Plain (JSON/TOML-able) dict of the fields; tuples become lists."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            out[f.name] = list(v) if isinstance(v, tuple) else v
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SceneConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise :class:`ConfigError`."""
        if not isinstance(data, dict):
            raise ConfigError(f"SceneConfig.from_dict expects a dict, got {type(data).__name__}")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ConfigError(
                f"SceneConfig has no field(s) {unknown}; valid fields are {sorted(names)}"
            )
        kw: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
        return cls(**kw)


def _check_vector(name: str, value: Any, n: int, bound: float) -> None:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        arr = np.zeros(0)
    if (
        isinstance(value, str)
        or arr.shape != (n,)
        or not np.all(np.isfinite(arr))
        or np.any(np.abs(arr) > bound)
    ):
        raise _bad(name, value, f"{n} finite numbers each in [-{bound:g}, {bound:g}]")


# --------------------------------------------------------------------- truth
@dataclass(frozen=True)
class PlaneTruth:
    """One planar surface of the scene, in the output frame (origin applied).

    Attributes
    ----------
    plane_id : int
        The id carried by the points on this plane (>= 0, index in the table).
    normal : tuple of 3 float
        Unit normal, pointing out of the solid (up for the ground and roofs,
        towards the front for a signboard).
    offset : float
        ``d`` in ``normal . x + d = 0`` (metres, output frame).
    classification : int
        LAS class of the surface (the ground plane says 2, terrain, though its
        paved parts carry 11, pathway).
    name : str
        E.g. ``"ground"``, ``"building2/face1"``, ``"building2/face1/recess"``,
        ``"polygon0/face7"``, ``"sign1/board"``.
    n_points : int
        Points of this scan on the plane (0 for faces no station sees).
    """

    plane_id: int
    normal: tuple[float, float, float]
    offset: float
    classification: int
    name: str
    n_points: int = 0


@dataclass(frozen=True, eq=False)
class BuildingTruth:
    """A convex prism building (local frame, origin not applied).

    ``footprint`` holds its vertices counter-clockwise, shape (k, 2); face i runs
    from vertex i to vertex i+1 and has plane ``face_plane_ids[i]``; its window
    panes ``recess_plane_ids[i]`` (-1 when the face has no windows).
    """

    name: str
    footprint: np.ndarray
    z_base: float
    z_top: float
    face_plane_ids: tuple[int, ...]
    recess_plane_ids: tuple[int, ...]
    roof_plane_id: int


@dataclass(frozen=True, eq=False)
class TreeTruth:
    """A tree: trunk cylinder and ellipsoidal crown (local frame)."""

    name: str
    xy: tuple[float, float]
    trunk_radius: float
    trunk_z: tuple[float, float]
    crown_centre: tuple[float, float, float]
    crown_axes: tuple[float, float, float]


@dataclass(frozen=True, eq=False)
class SignboardTruth:
    """A two-sided signboard rectangle on a post (local frame)."""

    name: str
    centre: tuple[float, float, float]
    normal: tuple[float, float, float]
    width: float
    height: float
    plane_id: int
    post_xy: tuple[float, float]
    post_radius: float


@dataclass(frozen=True, eq=False)
class PedestrianTruth:
    """A pedestrian cylinder; ``xy[t]`` is its position at scan time t (local frame)."""

    name: str
    radius: float
    height: float
    xy: np.ndarray


@dataclass(frozen=True, eq=False)
class SceneLayout:
    """The objects of the block in the local frame (add ``origin`` for output)."""

    buildings: tuple[BuildingTruth, ...]
    trees: tuple[TreeTruth, ...]
    signboards: tuple[SignboardTruth, ...]
    pedestrians: tuple[PedestrianTruth, ...]
    stations: np.ndarray  # (S, 3) local
    ground_slope: tuple[float, float]
    extent: float
    origin: tuple[float, float, float]


@dataclass(frozen=True, eq=False)
class SyntheticScan:
    """Points of all scans of the synthetic block, with their ground truth.

    Points are ordered by scan, then by ray (row-major over the angular grid).

    Attributes
    ----------
    xyz : (N, 3) float64
        Coordinates, metres, output frame (``origin`` added).
    rgb : (N, 3) uint16
        Colour, LAS convention 0..65535.
    intensity : (N,) uint16
        Return intensity (material reflectance with noise).
    classification : (N,) uint8
        LAS codes 5, 64, 6, 11, 2 and 1 for pedestrians.
    plane_id : (N,) int32
        Index into :attr:`planes`, -1 for non-planar things.
    station : (N,) int16
        Station index.
    scan : (N,) int16
        Scan index, unique across the scene: ``station * n_times + time``.
    row, col : (N,) int32
        Elevation and azimuth index of the ray on the angular grid (row 0 is
        the lowest elevation, col 0 azimuth 0 = +x, counter-clockwise).
    range : (N,) float32
        Measured range (with noise), metres.
    planes : tuple of PlaneTruth
        Ground-truth plane table, ``planes[i].plane_id == i``.
    station_positions : (S, 3) float64
        Scanner positions, output frame.
    scan_station : (n_scans,) int16
        Station of each scan.
    scan_time : (n_scans,) int16
        Time index of each scan at its station (0, 1, ...).
    grid_shape : tuple of 2 int
        (rows, cols) of the angular grid, the same for every scan.
    angular_step : tuple of 2 float
        (elevation step, azimuth step) of the grid, degrees.
    elevations, azimuths : float64 arrays
        Elevation of each row and azimuth of each column, degrees.
    layout : SceneLayout
        The objects of the block (local frame).
    config : SceneConfig
        The configuration that produced the scan.
    """

    xyz: np.ndarray
    rgb: np.ndarray
    intensity: np.ndarray
    classification: np.ndarray
    plane_id: np.ndarray
    station: np.ndarray
    scan: np.ndarray
    row: np.ndarray
    col: np.ndarray
    range: np.ndarray
    planes: tuple[PlaneTruth, ...]
    station_positions: np.ndarray
    scan_station: np.ndarray
    scan_time: np.ndarray
    grid_shape: tuple[int, int]
    angular_step: tuple[float, float]
    elevations: np.ndarray
    azimuths: np.ndarray
    layout: SceneLayout
    config: SceneConfig

    def __len__(self) -> int:
        return int(self.xyz.shape[0])

    @property
    def n_scans(self) -> int:
        return int(self.scan_station.shape[0])

    def plane(self, name: str) -> PlaneTruth:
        """The plane called ``name`` (KeyError if there is none)."""
        for p in self.planes:
            if p.name == name:
                return p
        raise KeyError(f"no plane named {name!r}")


# ------------------------------------------------------------------ materials
# name: (RGB 8-bit, noise multiplier, reflectance 0..1)
_MATERIALS: dict[str, tuple[tuple[int, int, int], float, float]] = {
    "road": ((78, 78, 84), 1.0, 0.12),
    "sidewalk": ((168, 162, 152), 1.0, 0.30),
    "footpath": ((186, 164, 128), 1.5, 0.32),
    "grass": ((86, 140, 60), 2.0, 0.45),
    "crown": ((52, 112, 44), 2.5, 0.50),
    "trunk": ((96, 70, 50), 1.5, 0.25),
    "brick": ((162, 72, 52), 1.2, 0.30),
    "plaster": ((226, 214, 190), 1.0, 0.65),
    "concrete": ((172, 172, 166), 1.0, 0.45),
    "sandstone": ((206, 178, 128), 1.0, 0.50),
    "panel": ((118, 134, 152), 1.0, 0.40),
    "darkbrick": ((128, 58, 44), 1.2, 0.28),
    "white": ((238, 238, 232), 0.7, 0.70),
    "glass": ((55, 70, 86), 0.5, 0.06),
    "board_front": ((25, 80, 180), 0.7, 0.85),
    "board_back": ((216, 216, 216), 0.5, 0.60),
    "metal": ((130, 130, 136), 0.7, 0.35),
}


@dataclass(frozen=True)
class _Surface:
    name: str
    classification: int
    plane_id: int
    material: int  # index into the material list, -1: ground (by region)


@dataclass
class _Registry:
    """Surfaces, planes and materials of one scene, filled by the layout builder."""

    surfaces: list[_Surface]
    planes: list[tuple[np.ndarray, float, int, str]]
    materials: list[tuple[str, tuple[int, int, int], float, float]]

    def material(self, name: str) -> int:
        for i, m in enumerate(self.materials):
            if m[0] == name:
                return i
        rgb, noise, refl = _MATERIALS[name]
        self.materials.append((name, rgb, noise, refl))
        return len(self.materials) - 1

    def plane(self, normal: np.ndarray, d: float, cls: int, name: str) -> int:
        n = np.asarray(normal, dtype=np.float64)
        norm = float(np.linalg.norm(n))
        self.planes.append((n / norm, float(d) / norm, cls, name))
        return len(self.planes) - 1

    def surface(self, name: str, cls: int, plane_id: int, material: int) -> int:
        self.surfaces.append(_Surface(name, cls, plane_id, material))
        return len(self.surfaces) - 1


# ------------------------------------------------------------------ geometry
class _RayBlock:
    """Rows x cols block of the angular grid, for counter-based random numbers."""

    def __init__(self, rows: np.ndarray, cols: np.ndarray, n_cols: int, salt: int) -> None:
        self.rows = rows
        self.cols = cols
        self.n_cols = n_cols
        self.salt = salt

    def uniform(self, mask: np.ndarray, salt: int) -> np.ndarray:
        """Uniform (0, 1) numbers for the True cells of ``mask`` (C order)."""
        ri, ci = np.nonzero(mask)
        key = self.rows[ri].astype(np.uint64) * np.uint64(self.n_cols) + self.cols[ci].astype(
            np.uint64
        )
        return _hash_uniform(key, (self.salt ^ salt) & 0xFFFFFFFFFFFFFFFF)


def _hash_uniform(key: np.ndarray, salt: int) -> np.ndarray:
    """splitmix64 of ``key + salt`` mapped to (0, 1)."""
    z = key.astype(np.uint64) + np.uint64(salt)
    z = z + np.uint64(0x9E3779B97F4A7C15)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    z = z ^ (z >> np.uint64(31))
    return ((z >> np.uint64(11)).astype(np.float64) + 0.5) * (2.0**-53)


def _salt(*parts: int) -> int:
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1, np.uint64)[0])


def _z_slab(
    oz: float, dz: np.ndarray, z0: float, z1: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Entry/exit ray parameters of the slab z0 <= z <= z1 and 'enters through top'."""
    with np.errstate(divide="ignore", invalid="ignore"):
        ta = (z0 - oz) / dz
        tb = (z1 - oz) / dz
    t_in = np.minimum(ta, tb)
    t_out = np.maximum(ta, tb)
    flat = dz == 0
    if flat.any():
        inside = z0 <= oz <= z1
        t_in[flat] = -np.inf if inside else np.inf
        t_out[flat] = np.inf if inside else -np.inf
    return t_in, t_out, dz < 0


class _Object(ABC):
    """A ray-castable object: bounding cylinder for the angular window + intersect."""

    bound: tuple[float, float, float, float, float]  # cx, cy, radius, z0, z1
    salt: int = 0

    @abstractmethod
    def intersect(
        self,
        o: np.ndarray,
        dx: np.ndarray,
        dy: np.ndarray,
        dz: np.ndarray,
        block: _RayBlock | None,
    ) -> tuple[np.ndarray, np.ndarray | int]:
        """Ray parameter of the first hit (inf for none) and the surface hit."""


class _Ground(_Object):
    def __init__(self, slope: tuple[float, float], extent: float, surface: int) -> None:
        self.g = slope
        self.extent = extent
        self.surface = surface
        corners = [(sx * extent, sy * extent) for sx in (-1, 1) for sy in (-1, 1)]
        zs = [slope[0] * x + slope[1] * y for x, y in corners]
        self.bound = (0.0, 0.0, extent * math.sqrt(2.0), min(zs), max(zs))

    def intersect(
        self,
        o: np.ndarray,
        dx: np.ndarray,
        dy: np.ndarray,
        dz: np.ndarray,
        block: _RayBlock | None,
    ) -> tuple[np.ndarray, np.ndarray | int]:
        gx, gy = self.g
        s = float(o[2] - gx * o[0] - gy * o[1])  # > 0: station above the ground
        den = dz - gx * dx - gy * dy
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -s / den
        x = o[0] + t * dx
        y = o[1] + t * dy
        e = self.extent
        ok = (den < 0) & (np.abs(x) <= e) & (np.abs(y) <= e)
        return np.where(ok, t, np.inf), self.surface


@dataclass(frozen=True)
class _Windows:
    sill: float  # lowest window sill above the ground at the building centre
    floor: float  # vertical pitch
    height: float
    pitch: float  # horizontal pitch
    width: float
    margin: float = 1.2


class _Prism(_Object):
    """Convex vertical prism; side i is the plane n_i . x + d_i = 0 (outward n_i)."""

    def __init__(
        self,
        verts: np.ndarray,
        z0: float,
        z1: float,
        side_surfaces: Sequence[int],
        top_surface: int,
        *,
        inset: float = 0.0,
    ) -> None:
        v = np.asarray(verts, dtype=np.float64)
        e = np.roll(v, -1, axis=0) - v
        length = np.hypot(e[:, 0], e[:, 1])
        self.verts = v
        self.tangent = e / length[:, None]
        self.length = length
        self.nx = self.tangent[:, 1].copy()
        self.ny = -self.tangent[:, 0].copy()
        self.d = -(self.nx * v[:, 0] + self.ny * v[:, 1]) + inset
        self.z0, self.z1 = z0, z1
        self.side_surfaces = np.asarray(side_surfaces, dtype=np.int32)
        self.top_surface = top_surface
        c = v.mean(axis=0)
        self.bound = (
            float(c[0]),
            float(c[1]),
            float(np.max(np.hypot(v[:, 0] - c[0], v[:, 1] - c[1]))),
            z0,
            z1,
        )
        self.windows: list[_Windows | None] = [None] * len(v)
        self.z_ref = z0
        self.inner: _Prism | None = None

    def cast(
        self, o: np.ndarray, dx: np.ndarray, dy: np.ndarray, dz: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Entry parameter (inf on a miss) and entry face (k = top, k+1 = bottom)."""
        k = len(self.nx)
        t_in, t_out, from_top = _z_slab(float(o[2]), dz, self.z0, self.z1)
        face = np.where(from_top, k, k + 1).astype(np.int32)
        miss = np.zeros(dx.shape, dtype=bool)
        with np.errstate(divide="ignore", invalid="ignore"):
            for i in range(k):
                s = float(self.nx[i] * o[0] + self.ny[i] * o[1] + self.d[i])
                den = self.nx[i] * dx + self.ny[i] * dy
                t = -s / den
                enter = den < 0
                upd = enter & (t > t_in)
                t_in[upd] = t[upd]
                face[upd] = i
                ex = den > 0
                np.minimum(t_out, np.where(ex, t, np.inf), out=t_out)
                if s > 0:
                    miss |= den == 0
        hit = (t_in <= t_out) & (t_in > 0) & ~miss
        return np.where(hit, t_in, np.inf), face

    def intersect(
        self,
        o: np.ndarray,
        dx: np.ndarray,
        dy: np.ndarray,
        dz: np.ndarray,
        block: _RayBlock | None,
    ) -> tuple[np.ndarray, np.ndarray | int]:
        t, face = self.cast(o, dx, dy, dz)
        k = len(self.nx)
        lut = np.concatenate([self.side_surfaces, [self.top_surface, _ABSORB]]).astype(np.int32)
        surf = lut[face]
        if self.inner is None or not any(w is not None for w in self.windows):
            return t, surf
        hole = np.zeros(t.shape, dtype=bool)
        for i, w in enumerate(self.windows):
            if w is None:
                continue
            m = (face == i) & np.isfinite(t)
            if not m.any():
                continue
            tm = t[m]
            px = o[0] + tm * dx[m] - self.verts[i, 0]
            py = o[1] + tm * dy[m] - self.verts[i, 1]
            u = px * self.tangent[i, 0] + py * self.tangent[i, 1]
            z = o[2] + tm * dz[m] - self.z_ref
            hole[m] = _in_windows(u, z, float(self.length[i]), self.z1 - self.z_ref, w)
        if hole.any():
            t2, f2 = self.inner.cast(o, dx[hole], dy[hole], dz[hole])
            lut2 = np.concatenate([self.inner.side_surfaces, [_ABSORB, _ABSORB]]).astype(np.int32)
            s2 = np.where(np.isfinite(t2), lut2[np.minimum(f2, k + 1)], _ABSORB)
            t[hole] = np.where(np.isfinite(t2), t2, t[hole])
            surf[hole] = s2
        return t, surf


def _window_grid(length: float, height: float, w: _Windows) -> tuple[float, int, int]:
    """(first column start u0, number of columns, number of floors) on a face."""
    span = length - 2 * w.margin
    n_cols = math.floor((span - w.width) / w.pitch) + 1 if span >= w.width else 0
    u0 = (length - ((n_cols - 1) * w.pitch + w.width)) / 2 if n_cols > 0 else 0.0
    n_rows = 0
    while w.sill + n_rows * w.floor + w.height <= height - 0.8:
        n_rows += 1
    return u0, n_cols, n_rows


def _in_windows(
    u: np.ndarray, z: np.ndarray, length: float, height: float, w: _Windows
) -> np.ndarray:
    u0, n_cols, n_rows = _window_grid(length, height, w)
    if n_cols == 0 or n_rows == 0:
        return np.zeros(u.shape, dtype=bool)
    a = u - u0
    ia = np.floor(a / w.pitch)
    b = z - w.sill
    ib = np.floor(b / w.floor)
    return (
        (a >= 0)
        & (ia < n_cols)
        & (a - ia * w.pitch <= w.width)
        & (b >= 0)
        & (ib < n_rows)
        & (b - ib * w.floor <= w.height)
    )


class _Cylinder(_Object):
    """Solid vertical cylinder (side and caps)."""

    def __init__(self, cx: float, cy: float, r: float, z0: float, z1: float, surface: int):
        self.c = (cx, cy)
        self.r = r
        self.z0, self.z1 = z0, z1
        self.surface = surface
        self.bound = (cx, cy, r, z0, z1)

    def intersect(
        self,
        o: np.ndarray,
        dx: np.ndarray,
        dy: np.ndarray,
        dz: np.ndarray,
        block: _RayBlock | None,
    ) -> tuple[np.ndarray, np.ndarray | int]:
        ox = float(o[0] - self.c[0])
        oy = float(o[1] - self.c[1])
        a = dx * dx + dy * dy
        b = 2.0 * (ox * dx + oy * dy)
        c = ox * ox + oy * oy - self.r * self.r
        disc = b * b - 4.0 * a * c
        ok = (disc >= 0) & (a > 0)
        sq = np.sqrt(np.where(ok, disc, 0.0))
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (-b - sq) / (2.0 * a)
            t2 = (-b + sq) / (2.0 * a)
        tz0, tz1, _ = _z_slab(float(o[2]), dz, self.z0, self.z1)
        t_in = np.maximum(t1, tz0)
        t_out = np.minimum(t2, tz1)
        hit = ok & (t_in <= t_out) & (t_in > 0)
        return np.where(hit, t_in, np.inf), self.surface


class _Crown(_Object):
    """Ellipsoidal participating medium (exponential free path)."""

    def __init__(self, centre: Sequence[float], axes: Sequence[float], mu: float, surface: int):
        self.centre = np.asarray(centre, dtype=np.float64)
        self.axes = np.asarray(axes, dtype=np.float64)
        self.mu = mu
        self.surface = surface
        cz = float(self.centre[2])
        self.bound = (
            float(self.centre[0]),
            float(self.centre[1]),
            float(max(self.axes[0], self.axes[1])),
            cz - float(self.axes[2]),
            cz + float(self.axes[2]),
        )

    def intersect(
        self,
        o: np.ndarray,
        dx: np.ndarray,
        dy: np.ndarray,
        dz: np.ndarray,
        block: _RayBlock | None,
    ) -> tuple[np.ndarray, np.ndarray | int]:
        q = (np.asarray(o, dtype=np.float64) - self.centre) / self.axes
        ex, ey, ez = dx / self.axes[0], dy / self.axes[1], dz / self.axes[2]
        a = ex * ex + ey * ey + ez * ez
        b = 2.0 * (q[0] * ex + q[1] * ey + q[2] * ez)
        c = float(q @ q) - 1.0
        disc = b * b - 4.0 * a * c
        ok = disc > 0
        t = np.full(dx.shape, np.inf)
        if not ok.any():
            return t, self.surface
        sq = np.sqrt(disc[ok])
        t0 = (-b[ok] - sq) / (2.0 * a[ok])
        t1 = (-b[ok] + sq) / (2.0 * a[ok])
        t0 = np.maximum(t0, 0.0)
        assert block is not None
        u = block.uniform(ok, self.salt)
        s = t0 - np.log(u) / self.mu
        t[ok] = np.where((s < t1) & (t1 > 0), s, np.inf)
        return t, self.surface


class _Board(_Object):
    """Two-sided vertical rectangle; the surface depends on the side seen."""

    def __init__(
        self,
        centre: Sequence[float],
        normal_az: float,
        half_w: float,
        half_h: float,
        front: int,
        back: int,
    ):
        self.c = np.asarray(centre, dtype=np.float64)
        self.n = np.array([math.cos(normal_az), math.sin(normal_az), 0.0])
        self.u = np.array([-math.sin(normal_az), math.cos(normal_az), 0.0])
        self.hw, self.hh = half_w, half_h
        self.front, self.back = front, back
        self.bound = (
            float(self.c[0]),
            float(self.c[1]),
            half_w,
            float(self.c[2]) - half_h,
            float(self.c[2]) + half_h,
        )

    def intersect(
        self,
        o: np.ndarray,
        dx: np.ndarray,
        dy: np.ndarray,
        dz: np.ndarray,
        block: _RayBlock | None,
    ) -> tuple[np.ndarray, np.ndarray | int]:
        rel = np.asarray(o, dtype=np.float64) - self.c
        s = float(rel @ self.n)
        den = self.n[0] * dx + self.n[1] * dy
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -s / den
        lu = rel[0] * self.u[0] + rel[1] * self.u[1] + t * (self.u[0] * dx + self.u[1] * dy)
        lv = rel[2] + t * dz
        hit = (den != 0) & (t > 0) & (np.abs(lu) <= self.hw) & (np.abs(lv) <= self.hh)
        return np.where(hit, t, np.inf), (self.front if s > 0 else self.back)


# -------------------------------------------------------------------- layout
_BOXES: tuple[tuple[str, tuple[float, float], tuple[float, float], float, float, str, _Windows], ...] = (
    # name, centre xy, half sizes, height, rotation (deg), material, windows
    ("building0", (27.0, 22.0), (11.0, 6.0), 7.0, 0.0, "brick", _Windows(1.0, 3.0, 1.5, 3.0, 1.4)),
    ("building1", (12.5, 20.0), (4.5, 10.0), 12.0, 0.0, "plaster", _Windows(1.0, 3.2, 1.6, 3.2, 1.5)),
    ("building2", (28.0, 46.0), (9.0, 5.0), 18.0, 25.0, "concrete", _Windows(1.2, 3.5, 1.8, 2.6, 1.6)),
    ("building3", (-30.0, -28.0), (12.0, 7.0), 10.0, -30.0, "sandstone", _Windows(1.0, 3.0, 1.4, 3.5, 1.2)),
    ("building4", (16.0, -16.0), (8.0, 6.0), 10.0, 0.0, "panel", _Windows(0.8, 3.0, 2.0, 2.0, 1.6)),
    ("building5", (42.0, -36.0), (8.0, 12.0), 22.0, 12.0, "darkbrick", _Windows(1.0, 3.4, 1.7, 2.8, 1.3)),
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


def _ground_z(slope: tuple[float, float], x: Any, y: Any) -> Any:
    return slope[0] * np.asarray(x) + slope[1] * np.asarray(y)


def _rot(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])


class _Scene:
    """Layout + registry + ray-castable objects of one configuration."""

    def __init__(self, cfg: SceneConfig) -> None:
        self.cfg = cfg
        g = cfg.ground_slope
        reg = _Registry([], [], [])
        self.reg = reg
        self.static: list[_Object] = []
        # ground: one plane; its surface's material is resolved by region later
        gid = reg.plane(np.array([-g[0], -g[1], 1.0]), 0.0, TERRAIN, "ground")
        self.ground_surface = reg.surface("ground", TERRAIN, gid, -1)
        self.static.append(_Ground(g, _EXTENT, self.ground_surface))
        self.path_materials = {
            name: reg.material(name) for name in ("road", "sidewalk", "footpath", "grass")
        }
        glass = reg.material("glass")
        buildings: list[BuildingTruth] = []
        specs: list[tuple[str, np.ndarray, float, str, _Windows | None]] = []
        for name, c, (hx, hy), h, ang, mat, box_win in _BOXES:
            local = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
            specs.append((name, local @ _rot(ang).T + np.asarray(c), h, mat, box_win))
        for name, c, rad, k, h, ang, mat in _POLYGONS:
            a = np.radians(ang + 360.0 * np.arange(k) / k)
            v = np.c_[np.cos(a), np.sin(a)] * rad + np.asarray(c)
            specs.append((name, v, h, mat, None))
        for name, verts, h, mat, win in specs:
            m = reg.material(mat)
            centre = verts.mean(axis=0)
            z_ref = float(_ground_z(g, centre[0], centre[1]))
            z_base = float(np.min(_ground_z(g, verts[:, 0], verts[:, 1]))) - 1.0
            z_top = z_ref + h
            prism = _Prism(verts, z_base, z_top, [], -1)
            face_ids, recess_ids, side_s, inner_s = [], [], [], []
            for i in range(len(verts)):
                n = np.array([prism.nx[i], prism.ny[i], 0.0])
                pid = reg.plane(n, prism.d[i], MAN_MADE, f"{name}/face{i}")
                face_ids.append(pid)
                side_s.append(reg.surface(f"{name}/face{i}", MAN_MADE, pid, m))
                has = False
                if win is not None:
                    _, nc, nr = _window_grid(float(prism.length[i]), h, win)
                    has = nc > 0 and nr > 0
                if has:
                    rid = reg.plane(
                        n, prism.d[i] + cfg.window_depth, MAN_MADE, f"{name}/face{i}/recess"
                    )
                    recess_ids.append(rid)
                    inner_s.append(reg.surface(f"{name}/face{i}/recess", MAN_MADE, rid, glass))
                    prism.windows[i] = win
                else:
                    recess_ids.append(-1)
                    inner_s.append(_ABSORB)
            roof = reg.plane(np.array([0.0, 0.0, 1.0]), -z_top, MAN_MADE, f"{name}/roof")
            prism.side_surfaces = np.asarray(side_s, dtype=np.int32)
            prism.top_surface = reg.surface(f"{name}/roof", MAN_MADE, roof, m)
            prism.z_ref = z_ref
            if any(w is not None for w in prism.windows):
                prism.inner = _Prism(
                    verts, z_base, z_top, inner_s, _ABSORB, inset=cfg.window_depth
                )
            self.static.append(prism)
            buildings.append(
                BuildingTruth(
                    name, verts.copy(), z_base, z_top, tuple(face_ids), tuple(recess_ids), roof
                )
            )
        trees: list[TreeTruth] = []
        m_trunk, m_crown = reg.material("trunk"), reg.material("crown")
        for name, (x, y), r, ch, ah, av in _TREES:
            z = float(_ground_z(g, x, y))
            s_trunk = reg.surface(f"{name}/trunk", TRUNK, -1, m_trunk)
            s_crown = reg.surface(f"{name}/crown", VEGETATION, -1, m_crown)
            self.static.append(_Cylinder(x, y, r, z - 0.5, z + ch, s_trunk))
            crown = _Crown((x, y, z + ch), (ah, ah, av), cfg.crown_density, s_crown)
            crown.salt = _salt(len(trees), 7)
            self.static.append(crown)
            trees.append(
                TreeTruth(name, (x, y), r, (z - 0.5, z + ch), (x, y, z + ch), (ah, ah, av))
            )
        signs: list[SignboardTruth] = []
        m_front, m_back = reg.material("board_front"), reg.material("board_back")
        m_metal = reg.material("metal")
        for name, (x, y), az, w, h, bottom in _SIGNS:
            z = float(_ground_z(g, x, y))
            ang = math.radians(az)
            n = np.array([math.cos(ang), math.sin(ang), 0.0])
            centre = (x, y, z + bottom + h / 2)
            pid = reg.plane(n, -float(n @ np.asarray(centre)), MAN_MADE, f"{name}/board")
            front = reg.surface(f"{name}/board/front", MAN_MADE, pid, m_front)
            back = reg.surface(f"{name}/board/back", MAN_MADE, pid, m_back)
            self.static.append(_Board(centre, ang, w / 2, h / 2, front, back))
            post = reg.surface(f"{name}/post", MAN_MADE, -1, m_metal)
            self.static.append(_Cylinder(x, y, 0.05, z - 0.5, z + bottom, post))
            signs.append(
                SignboardTruth(
                    name, centre, (float(n[0]), float(n[1]), 0.0), w, h, pid, (x, y), 0.05
                )
            )
        self.buildings, self.trees, self.signs = buildings, trees, signs
        st = np.array(_STATION_SITES[: cfg.stations], dtype=np.float64)
        zs = _ground_z(g, st[:, 0], st[:, 1]) + cfg.station_height
        self.stations = np.c_[st, zs]
        self.pedestrians: list[PedestrianTruth] = []
        self.ped_objects: list[list[_Object]] = [[] for _ in range(cfg.n_times)]
        if cfg.pedestrians:
            self._place_pedestrians()

    # ------------------------------------------------------------ pedestrians
    def _place_pedestrians(self) -> None:
        """Random walks on the pathways, constrained so that the greater-range rule holds.

        A pedestrian is accepted when, at every time, it keeps clear of the
        stations and posts, no low tree crown lies between it and a station,
        and for every station the azimuths it covers at one time are free of
        every pedestrian (itself included) at any other time. Then a ray that
        hits a pedestrian in one scan hits the static background, which lies
        farther, in the others.
        """
        cfg, g = self.cfg, self.cfg.ground_slope
        rng = np.random.default_rng([cfg.seed, 3])
        T = cfg.n_times
        st = self.stations
        crowns = [t for t in self.trees if t.crown_centre[2] - t.crown_axes[2] < 2.2]
        c_ctr = np.array([t.crown_centre for t in crowns]).reshape(-1, 1, 1, 3)
        c_ax = np.array([t.crown_axes for t in crowns]).reshape(-1, 1, 1, 3) * 1.1
        posts = np.array([s.post_xy for s in self.signs]).reshape(-1, 2)
        frac = np.linspace(0.0, 1.0, 48)[None, :, None]
        acc_az: list[np.ndarray] = []  # (S, T) centre azimuths of accepted pedestrians
        acc_half: list[np.ndarray] = []
        for _ in range(cfg.n_pedestrians):
            placed = None
            for _attempt in range(400):
                p0 = rng.uniform(-54.0, 54.0, 2)
                heading = rng.uniform(0.0, 2 * math.pi)
                r = float(rng.uniform(0.2, 0.28))
                h = float(rng.uniform(1.55, 1.9))
                step = np.array([math.cos(heading), math.sin(heading)]) * cfg.pedestrian_step
                xy = p0 + np.arange(T)[:, None] * step
                if np.any(np.abs(xy) > _EXTENT - 3.0):
                    continue
                if np.any(self.ground_material(xy[:, 0], xy[:, 1])[1] != PATHWAY):
                    continue
                d_st = np.hypot(xy[:, None, 0] - st[None, :, 0], xy[:, None, 1] - st[None, :, 1])
                if d_st.min() < 2.5:
                    continue
                if (
                    len(posts)
                    and np.hypot(*(xy[:, None] - posts[None]).transpose(2, 0, 1)).min() < 0.9
                ):
                    continue
                az = np.arctan2(xy[None, :, 1] - st[:, None, 1], xy[None, :, 0] - st[:, None, 0])
                half = np.arcsin(np.minimum(1.0, (r + 0.05) / d_st.T)) + math.radians(0.3)
                if not _walk_disjoint(az, half, acc_az, acc_half):
                    continue
                if crowns:
                    # segments station -> pedestrian top, sampled: (S*T, 48, 3)
                    a = np.repeat(st, T, axis=0)[:, None, :]
                    top = np.c_[np.tile(xy, (len(st), 1)), np.full(len(st) * T, h)]
                    seg = a + frac * (top[:, None, :] - a)
                    q = (seg[None] - c_ctr) / c_ax
                    if np.any(np.einsum("...i,...i->...", q, q) < 1.0):
                        continue
                placed = (xy, r, h, az, half)
                break
            if placed is None:
                continue
            xy, r, h, az, half = placed
            acc_az.append(az)
            acc_half.append(half)
            name = f"pedestrian{len(self.pedestrians)}"
            c3 = rng.integers(30, 230, size=3)
            self.reg.materials.append((name, (int(c3[0]), int(c3[1]), int(c3[2])), 1.0, 0.3))
            surf = self.reg.surface(name, UNCLASSIFIED, -1, len(self.reg.materials) - 1)
            for t in range(T):
                z = float(_ground_z(g, xy[t, 0], xy[t, 1]))
                self.ped_objects[t].append(
                    _Cylinder(xy[t, 0], xy[t, 1], r, z + _PED_CLEARANCE, z + h, surf)
                )
            self.pedestrians.append(PedestrianTruth(name, r, h, xy))

    # ----------------------------------------------------------------- layout
    def layout(self) -> SceneLayout:
        return SceneLayout(
            tuple(self.buildings),
            tuple(self.trees),
            tuple(self.signs),
            tuple(self.pedestrians),
            self.stations.copy(),
            self.cfg.ground_slope,
            _EXTENT,
            self.cfg.origin,
        )

    def ground_material(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Material index and class of ground points from the pathway regions."""
        mat = np.full(x.shape, self.path_materials["grass"], dtype=np.int32)
        cls = np.full(x.shape, TERRAIN, dtype=np.uint8)
        for (cx, cy), hl, hw, ang, name in _PATHS:
            a = math.radians(ang)
            u = (x - cx) * math.cos(a) + (y - cy) * math.sin(a)
            v = -(x - cx) * math.sin(a) + (y - cy) * math.cos(a)
            m = (np.abs(u) <= hl) & (np.abs(v) <= hw)
            mat[m] = self.path_materials[name]
            cls[m] = PATHWAY
        return mat, cls


def _walk_disjoint(
    az: np.ndarray, half: np.ndarray, acc_az: list[np.ndarray], acc_half: list[np.ndarray]
) -> bool:
    """True if azimuth intervals (S, T) at time t miss those at every other time."""
    T = az.shape[1]
    if T < 2:
        return True
    others_az = [az, *acc_az]
    others_half = [half, *acc_half]
    for oa, oh in zip(others_az, others_half, strict=True):
        d = np.abs((az[:, :, None] - oa[:, None, :] + math.pi) % (2 * math.pi) - math.pi)
        clash = d <= half[:, :, None] + oh[:, None, :]
        clash &= ~np.eye(T, dtype=bool)[None]
        if clash.any():
            return False
    return True


# ---------------------------------------------------------------- ray casting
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
    objects: Sequence[_Object],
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
                block = _RayBlock(np.arange(ra, rb), np.arange(c0, c1), n_az, salt)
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


def _choose_step(scene: _Scene, cfg: SceneConfig) -> float:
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
            hits += _cast_scan(objs, scene.stations[s], grid, cfg, _salt(cfg.seed, 99, s, t))[
                0
            ].size
    rays = grid.shape[0] * grid.shape[1] * n_scans
    if hits == 0:
        raise ConfigError(
            "SceneConfig: no ray hits anything (check max_range, elevation_min/elevation_max)"
        )
    frac = hits / rays
    return math.sqrt(frac * 2 * math.pi * span * n_scans / cfg.n_points)


# ----------------------------------------------------------------- public API
def city_block_layout(config: SceneConfig | None = None, **overrides: Any) -> SceneLayout:
    """The objects of the synthetic block (local frame), without casting rays.

    Parameters are those of :func:`simulate_city_block`; only ``stations``,
    ``station_height``, ``ground_slope``, ``pedestrians``, ``n_pedestrians``,
    ``pedestrian_step``, ``scans_per_station`` and ``seed`` matter here.
    """
    return _Scene(_resolve(config, overrides)).layout()


def _resolve(config: SceneConfig | None, overrides: dict[str, Any]) -> SceneConfig:
    if config is not None and not isinstance(config, SceneConfig):
        raise ConfigError(f"config must be a SceneConfig or None, got {type(config).__name__}")
    names = {f.name for f in dataclasses.fields(SceneConfig)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ConfigError(
            f"SceneConfig has no field(s) {unknown}; valid fields are {sorted(names)}"
        )
    base = config if config is not None else SceneConfig()
    return dataclasses.replace(base, **overrides) if overrides else base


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
    cfg = _resolve(config, overrides)
    scene = _Scene(cfg)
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
                scene.static + scene.ped_objects[t], o, grid, cfg, _salt(cfg.seed, 1, s, t)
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
            parts["xyz"].append(o + rng_m[:, None] * d + origin)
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


def scan_las_header(offsets: np.ndarray, scale: float = 0.001) -> Any:
    """The LAS header of a simulated scan file.

    LAS 1.4, point format 7 (xyz, RGB, intensity, classification) plus the
    extra-bytes dimensions ``plane_id``, ``row``, ``col`` (int32) and ``range``
    (float32, metres); ``offsets`` and ``scale`` (metres) set the frame.
    """
    import laspy

    header = laspy.LasHeader(point_format=7, version="1.4")
    header.add_extra_dims(
        [
            laspy.ExtraBytesParams(name="plane_id", type=np.int32, description="plane id"),
            laspy.ExtraBytesParams(name="row", type=np.int32, description="elevation index"),
            laspy.ExtraBytesParams(name="col", type=np.int32, description="azimuth index"),
            laspy.ExtraBytesParams(name="range", type=np.float32, description="range m"),
        ]
    )
    header.offsets = np.asarray(offsets, dtype=np.float64)
    header.scales = np.full(3, float(scale))
    return header


def write_scans_las(
    scan: SyntheticScan, directory: str | pathlib.Path, *, scale: float = 0.001
) -> list[pathlib.Path]:
    """Write one LAS 1.4 file per scan, ``scan_000.las``, ``scan_001.las``, ...

    Point format 7 (xyz, RGB, intensity, classification; ``point_source_id`` is
    the station) with extra-bytes dimensions ``plane_id``, ``row``, ``col``
    (int32) and ``range`` (float32, metres).

    Parameters
    ----------
    scan : SyntheticScan
        Output of :func:`simulate_city_block`.
    directory : str or Path
        Output directory, created if missing; existing files are overwritten.
    scale : float
        Coordinate resolution of the LAS integers, metres, in (0, 1]; default
        0.001. Offsets are the floor of the per-scan minimum coordinates.

    Returns
    -------
    list of Path
        The files, in scan order (one per scan, even if a scan has no points).
    """
    import laspy

    if isinstance(scale, bool) or not isinstance(scale, int | float) or not 0 < scale <= 1:
        raise ConfigError(f"write_scans_las scale={scale!r} is invalid: expected metres in (0, 1]")
    out = pathlib.Path(directory)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create output directory {str(out)!r}: {exc}") from exc
    paths: list[pathlib.Path] = []
    for k in range(scan.n_scans):
        m = scan.scan == k
        xyz = scan.xyz[m]
        offsets = np.floor(xyz.min(axis=0)) if len(xyz) else np.zeros(3)
        header = scan_las_header(offsets, scale)
        if len(xyz) and np.max((xyz.max(axis=0) - offsets) / scale) >= 2**31 - 1:
            raise ConfigError(
                f"write_scans_las scale={scale!r} is too fine for a {np.ptp(xyz, axis=0).max():.0f} m"
                " scan: the coordinates overflow LAS int32; use a coarser scale"
            )
        points = laspy.ScaleAwarePointRecord.zeros(int(m.sum()), header=header)
        points.x = xyz[:, 0]
        points.y = xyz[:, 1]
        points.z = xyz[:, 2]
        points.red = scan.rgb[m, 0]
        points.green = scan.rgb[m, 1]
        points.blue = scan.rgb[m, 2]
        points.intensity = scan.intensity[m]
        points.classification = scan.classification[m]
        points.point_source_id = scan.station[m].astype(np.uint16)
        points.plane_id = scan.plane_id[m]
        points.row = scan.row[m]
        points.col = scan.col[m]
        points.range = scan.range[m]
        las = laspy.LasData(header=header, points=points)
        path = out / f"scan_{k:03d}.las"
        las.write(path)
        paths.append(path)
    return paths
