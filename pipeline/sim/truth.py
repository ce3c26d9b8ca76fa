"""The ground truth a synthetic scan carries: its points, plane table and layout.

:class:`SyntheticScan` is what :func:`pipeline.sim.simulate_city_block` returns:
every point with its semantic class (the five classes of thesis ch. 4-5 plus
unclassified pedestrians), the id of the plane it lies on (the planes thesis
ch. 5-6 extracts), its station, scan and ray. :class:`PlaneTruth` is one row of
the exact plane table; the ``*Truth`` records and :class:`SceneLayout` describe
the objects of the block (:mod:`pipeline.sim.scene` builds them).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.sim.config import SceneConfig

__all__ = [
    "BuildingTruth",
    "PedestrianTruth",
    "PlaneTruth",
    "SceneLayout",
    "SignboardTruth",
    "SyntheticScan",
    "TreeTruth",
]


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
