"""Moving objects in repeated LIDAR scans (thesis 2.2, occlusion removal from scans).

**The thesis's rule.** A station is scanned two or more times (t0, t1, ...); a
passer-by is nearer than the background and seldom in the same place twice, so
for every ray direction the return of the greatest range is kept, and a nearer
return in a direction where another scan of the station saw farther is a moving
object.

**Directions.** A ray direction is a cell of the scanner's angular grid seen from
its station: elevation ``el = atan2(z, hypot(x, y))`` and azimuth
``az = atan2(y, x)`` of ``p - o``, binned at the scanner's steps
``(d_el, d_az)``. The steps are given (``angular_step``) or estimated from the
data by :func:`estimate_angular_step` (the median spacing of angular nearest
neighbours along each axis, in a band of rows around the median elevation); the
grid's phase (where the ray centres lie modulo a step) is the circular mean of
the points' angles modulo the step, so rays fall in the middle of their cells.
When ``2 pi / d_az`` is within 5 % of a step of an integer, ``d_az`` is snapped
to ``2 pi / round(2 pi / d_az)``; the columns a station covers run from its widest
azimuth gap (none: a full, cyclic turn), and directions outside its rows and
columns are not judged by it.

**Range image and tolerance.** Each scan b gives a range image ``R_b`` on its
station's grid: the nearest return of each cell, ``+inf`` for a cell without a
return (the ray met nothing within the scanner's range: free space; with
``no_return = "unknown"`` such a cell is 0, nothing known). A point p of another
scan, at range ``r`` from b's station in cell c, is *seen through* by b when

    min over the (2w+1) x (2w+1) cells around c of R_b  >  r + tol(r),
    tol(r) = tolerance + tolerance_per_metre * r.

Taking the minimum over a window of ``w = window`` cells (an erosion of the
range image) rather than the one cell keeps what the single-cell rule of the
thesis (``window = 0``) would wrongly flag: a surface at a grazing angle, whose
range changes by more than the tolerance from one ray to the next; a mixed
return at a depth edge, between the foreground and the background; and the
points of porous vegetation, whose returns scatter over a metre of depth from
one scan to the next (a tree crown: some ray near p stopped as near as p in the
other scan too). The tolerance covers the range noise.

**Several stations (beyond the thesis).** The same test is made with the scans
of every *other* station (``other_stations``): a point lying in free space that
another station's ray crossed at another time -- that ray passed it by more
than the tolerance, and so did its neighbours -- was not there at that time: a
moving object. This is the free-space carving of the TLS "people removers"
(e.g. Schauer & Nuechter's Peopleremover, 2018) on range images instead of voxels.
A static object seen from one station only stays: the other stations' rays stop
on it or never reach it (a direction outside a station's grid of elevations is
not judged by that station).

**Guards.** A point seen through is still kept when a return of the other scan
within the window lies within ``tol(r) + proximity * r * step`` of it in 3-D: it
lies on a surface that scan saw (an oblique surface near its edge, a crown whose
returns scatter in depth). For other stations the window and radius are
``other_window`` and ``other_proximity``, and a station judges a point only where
its ray spacing there is at most ``other_resolution`` times that of the point's
own station: a post thinner than a coarse grid's spacing falls between its rays.

A point is moving when some other scan sees through it. Scans of different
stations are taken at different times, so comparing scans of different stations
never compares a time with itself.

**Memory and time.** Points are processed per station and scan in chunks of
``chunk_points`` (their angles in float32, after subtracting the station in
float64); the only arrays beyond the chunks are the range images of one station's
scans (4 bytes per cell each), the output mask and, when the points are not
sorted by scan, one index array (8 bytes per point). Everything is numpy:
``np.minimum.at`` builds an image, ``scipy.ndimage.minimum_filter`` erodes it,
a gather compares.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from .errors import ParameterError, ShapeError
from .params import Params, choice, flag, integer, list_of, number, optional, param

__all__ = [
    "ScanGrid",
    "ScanOcclusionParams",
    "estimate_angular_step",
    "moving_points",
    "scan_grid",
    "seen_through",
    "station_range_images",
]

#: a cyclic azimuth: 2 pi / d_az within this fraction of a step of an integer
_CYCLIC_SLACK = 0.05
#: a scan is a full turn when its widest gap of azimuth columns is at most this share
_FULL_TURN_GAP = 0.01
#: stations of one id must agree to this (metres)
_SAME_STATION = 1e-6


@dataclass(frozen=True)
class ScanOcclusionParams(Params):
    """Parameters of the moving-object detection in repeated scans (module notes;
    each field's declaration gives its unit, range and source)."""

    SECTION: ClassVar[str] = "occlusion_scans"
    angular_step: tuple[float, float] | None = param(
        None, optional(list_of(number(1e-4, 10.0), 2, 2)), unit="degrees",
        source="2.2 (the scanner's angular grid)",
        doc="(elevation, azimuth) step of the scanner; absent = estimated per station from "
        "its first scan (estimate_angular_step).",
    )  # fmt: skip
    tolerance: float = param(
        0.1, number(0.0, 10.0), unit="metres",
        source="beyond the thesis (range noise; tests/workers/test_occlusion_scans.py)",
        doc="A point is seen through only where the other scan's rays passed it by more "
        "than tolerance + tolerance_per_metre x range.",
    )  # fmt: skip
    tolerance_per_metre: float = param(
        0.002, number(0.0, 0.5), unit="metres per metre of range",
        source="beyond the thesis (range noise growing with range)",
        doc="The range-proportional part of the tolerance.",
    )  # fmt: skip
    window: int = param(
        1, integer(0, 10), unit="cells",
        source="beyond the thesis (grazing angles, edges, vegetation); 0 = the thesis's "
        "single ray",
        doc="Every ray within this many cells of the point's direction must pass it "
        "(an erosion of the other scan's range image).",
    )  # fmt: skip
    other_stations: bool = param(
        True, flag(), source="beyond the thesis (free-space carving across stations)",
        doc="Also test each point against the scans of the other stations; false = the "
        "thesis's rule, scans of one station only.",
    )  # fmt: skip
    no_return: str = param(
        "free", choice("free", "unknown"), source="beyond the thesis",
        doc="A ray without a return: \"free\" (it met nothing within the scanner's range) "
        "or \"unknown\" (a drop-out: nothing behind a point is known there).",
    )  # fmt: skip
    proximity: float = param(
        3.0, number(0.0, 100.0), unit="ray spacings",
        source="beyond the thesis (oblique surfaces near their edge, vegetation)",
        doc="A point seen through is still kept when a return of the other scan within the "
        "window lies within tolerance + proximity x (range x angular step) of it in 3-D "
        "(it lies on a surface that scan saw); 0 = off.",
    )  # fmt: skip
    other_window: int = param(
        2, integer(0, 10), unit="cells", source="beyond the thesis (free-space carving)",
        doc="The proximity window for the scans of other stations, whose rays never line "
        "up with the point's.",
    )  # fmt: skip
    other_proximity: float = param(
        6.0, number(0.0, 100.0), unit="ray spacings", source="beyond the thesis",
        doc="The proximity radius for the scans of other stations (as proximity).",
    )  # fmt: skip
    other_resolution: float | None = param(
        1.0, optional(number(0.0, 1000.0, lo_open=True)), unit="ratio",
        source="beyond the thesis (thin objects a coarser grid misses)",
        doc="Another station judges a point only where its ray spacing there is at most "
        "this times the spacing of the point's own station (a post thinner than the "
        "spacing falls between its rays); absent = everywhere.",
    )  # fmt: skip
    chunk_points: int = param(
        1_000_000, integer(1_000, 100_000_000), unit="points",
        source="beyond the thesis (memory bound only)",
        doc="Points whose directions are computed at once; the result does not depend on it.",
    )  # fmt: skip
    step_sample: int = param(
        100_000, integer(100, 10_000_000), unit="points",
        source="beyond the thesis",
        doc="Points (a band of rows around the median elevation) from which the angular "
        "step is estimated.",
    )  # fmt: skip


@dataclass(frozen=True)
class ScanGrid:
    """The angular grid of one station.

    Attributes
    ----------
    station : (3,) float64
        Its position.
    d_el, d_az : float
        Steps in radians.
    el_phase, az_phase : float
        Angles (radians) of one ray centre: centres are at ``phase + k * step``.
    k0 : int
        Index of the grid's lowest row (``el = el_phase + k0 * d_el``).
    n_rows, n_cols : int
        Size of a range image: the rows and columns the station's scans cover.
    n_turn : int
        Columns around a full turn (``ceil(2 pi / d_az)``, or the snapped count).
    c0 : int
        Index of the first column (``az = az_phase + c0 * d_az``), after the widest
        azimuth gap of the scans.
    cyclic : bool
        The columns close a full turn (column ``n_cols`` is column 0).
    """

    station: np.ndarray
    d_el: float
    d_az: float
    el_phase: float
    az_phase: float
    k0: int
    n_rows: int
    n_cols: int
    n_turn: int
    c0: int
    cyclic: bool

    def cells(self, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cell (flat index), range (float32) and validity of each point of ``xyz``.

        A point outside the grid's rows or columns (a direction the station did not
        scan), or at the station, is not valid.
        """
        k, col, r = _angles_to_index(xyz, self)
        k -= self.k0
        col -= self.c0
        col %= self.n_turn
        valid = (k >= 0) & (k < self.n_rows) & (col < self.n_cols) & (r > 0)
        k[~valid] = 0
        col[~valid] = 0
        return k * self.n_cols + col, r, valid


def _directions(xyz: np.ndarray, o: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Elevation, azimuth (radians) and range of ``xyz - o``, float32."""
    v = (np.asarray(xyz, dtype=np.float64) - o).astype(np.float32)
    h = np.hypot(v[:, 0], v[:, 1])
    el = np.arctan2(v[:, 2], h)
    az = np.arctan2(v[:, 1], v[:, 0])
    r = np.sqrt(h * h + v[:, 2] * v[:, 2])
    return el, az, r


def _angles_to_index(xyz: np.ndarray, g: ScanGrid) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Absolute row index k, column and range of each point on grid ``g``."""
    el, az, r = _directions(xyz, g.station)
    k = np.floor((el - np.float32(g.el_phase)) / np.float32(g.d_el) + 0.5).astype(np.int64)
    col = np.floor((az - np.float32(g.az_phase)) / np.float32(g.d_az) + 0.5).astype(np.int64)
    return k, col, r


def _check_xyz(xyz: np.ndarray, name: str = "xyz") -> np.ndarray:
    a = np.asarray(xyz)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ShapeError(f"{name} must have shape (n, 3), got {a.shape}")
    if not np.issubdtype(a.dtype, np.number):
        raise ShapeError(f"{name} must be numeric, got dtype {a.dtype}")
    return a


def _check_station(station: np.ndarray, name: str) -> np.ndarray:
    o = np.asarray(station, dtype=np.float64)
    if o.shape != (3,) or not np.isfinite(o).all():
        raise ShapeError(f"{name} must be 3 finite numbers, got {np.asarray(station)!r}")
    return o


def _step_band(xyz: np.ndarray, o: np.ndarray, sample: int, chunk: int) -> np.ndarray:
    """Indices of the ``sample`` points nearest in elevation to the median elevation."""
    el = np.empty(len(xyz), dtype=np.float32)
    for a in range(0, len(xyz), chunk):
        el[a : a + chunk] = _directions(xyz[a : a + chunk], o)[0]
    med = np.median(el)
    dev = np.abs(el - med)
    if len(el) <= sample:
        return np.arange(len(el))
    return np.argpartition(dev, sample)[:sample]


def estimate_angular_step(
    xyz: np.ndarray,
    station_xyz: np.ndarray,
    *,
    sample: int = 100_000,
    chunk_points: int = 1_000_000,
) -> tuple[float, float]:
    """The angular steps of a scanner's grid, from the points of one scan.

    Parameters
    ----------
    xyz : (n, 3) array of float, n >= 10
        The points of one scan (metres).
    station_xyz : (3,) array of float
        The scanner's position (metres).
    sample : int, 100 .. 10,000,000, default 100,000
        The estimate uses the ``sample`` points nearest in elevation to the median
        elevation: a band of whole rows, where the grid is dense.
    chunk_points : int, >= 1000, default 1,000,000
        Points whose directions are computed at once (memory only).

    Returns
    -------
    (d_el, d_az) : tuple of float
        Elevation and azimuth steps in degrees: for each point of the band, its
        nearest angular neighbour mostly along each axis (among its 8 nearest,
        the azimuth scaled by ``cos(el)``); the median of those spacings.

    Raises
    ------
    ShapeError
        ``xyz`` is not (n, 3) or holds fewer than 10 points at a distance from the
        station; no neighbour lies along an axis (a single scan line).
    ParameterError
        ``sample`` or ``chunk_points`` is out of range.
    """
    a = _check_xyz(xyz)
    o = _check_station(station_xyz, "station_xyz")
    if not 100 <= int(sample) <= 10_000_000:
        raise ParameterError(f"sample = {sample!r} is out of range; valid: 100..10000000")
    if int(chunk_points) < 1000:
        raise ParameterError(f"chunk_points = {chunk_points!r} is out of range; valid: >= 1000")
    if len(a) < 10:
        raise ShapeError(f"xyz holds {len(a)} points; the step estimate needs at least 10")
    return _steps_of_band(a[_step_band(a, o, int(sample), int(chunk_points))], o)


def _steps_of_band(band_xyz: np.ndarray, o: np.ndarray) -> tuple[float, float]:
    """(d_el, d_az) in degrees from the points of the step band (see
    :func:`estimate_angular_step`)."""
    el, az, r = _directions(band_xyz, o)
    keep = r > 0
    el, az = el[keep].astype(np.float64), az[keep].astype(np.float64)
    if el.size < 10:
        raise ShapeError("xyz holds fewer than 10 points away from the station")
    c = math.cos(float(np.median(el)))
    pts = np.c_[az * c, el]
    k = min(9, el.size)
    _, nb = cKDTree(pts).query(pts, k=k)
    d = pts[nb[:, 1:]] - pts[:, None, :]  # (m, k-1, 2)
    dh, dv = np.abs(d[..., 0]) / c, np.abs(d[..., 1])
    tiny = 1e-9
    horiz = (dv < 0.25 * dh * c) & (dh > tiny)
    vert = (dh * c < 0.25 * dv) & (dv > tiny)
    h_min = np.where(horiz, dh, np.inf).min(axis=1)
    v_min = np.where(vert, dv, np.inf).min(axis=1)
    h_ok, v_ok = np.isfinite(h_min), np.isfinite(v_min)
    if not h_ok.any() or not v_ok.any():
        raise ShapeError(
            "xyz: no angular neighbour along both axes (a single scan line?); give "
            "angular_step instead"
        )
    return math.degrees(float(np.median(v_min[v_ok]))), math.degrees(float(np.median(h_min[h_ok])))


def _phase(angles: np.ndarray, step: float) -> float:
    """The angle of the ray centres modulo ``step`` (circular mean), radians."""
    z = np.exp(2j * np.pi * angles.astype(np.float64) / step).mean()
    return float(np.angle(z)) * step / (2 * np.pi)


def scan_grid(
    xyz_scans: list[np.ndarray],
    station_xyz: np.ndarray,
    *,
    params: ScanOcclusionParams | None = None,
) -> ScanGrid:
    """The angular grid of one station from the points of its scans.

    Parameters
    ----------
    xyz_scans : list of (n_i, 3) arrays of float
        The points of each scan of the station (metres); the first non-empty one
        gives the step (when not given) and the phase, all give the rows.
    station_xyz : (3,) array of float
        The station (metres).
    params : ScanOcclusionParams, optional
        ``angular_step``, ``step_sample`` and ``chunk_points`` are used.

    Returns
    -------
    ScanGrid

    Raises
    ------
    ShapeError
        No scan holds 10 points; an array is not (n, 3).
    """
    p = params if params is not None else ScanOcclusionParams()
    o = _check_station(station_xyz, "station_xyz")
    scans = [_check_xyz(x) for x in xyz_scans]
    first = next((x for x in scans if len(x) >= 10), None)
    if first is None:
        raise ShapeError("scan_grid: no scan of the station holds 10 points")
    band_xyz = first[_step_band(first, o, p.step_sample, p.chunk_points)]  # once: step, phase
    if p.angular_step is not None:
        d_el, d_az = (math.radians(s) for s in p.angular_step)
    else:
        d_el, d_az = (math.radians(s) for s in _steps_of_band(band_xyz, o))
    turn = 2 * math.pi / d_az
    divides = abs(turn - round(turn)) < _CYCLIC_SLACK
    if divides:
        d_az = 2 * math.pi / round(turn)
    n_turn = round(turn) if divides else math.ceil(turn)
    el, az, _ = _directions(band_xyz, o)
    el_phase, az_phase = _phase(el, d_el), _phase(az, d_az)
    probe = ScanGrid(o, d_el, d_az, el_phase, az_phase, 0, 1, 1, 1, 0, False)
    lo, hi = np.iinfo(np.int64).max, np.iinfo(np.int64).min
    seen = np.zeros(n_turn, dtype=bool)  # the columns the scans cover
    for x in scans:
        for a in range(0, len(x), p.chunk_points):
            k, col, r = _angles_to_index(x[a : a + p.chunk_points], probe)
            k = k[r > 0]
            if k.size:
                lo, hi = min(lo, int(k.min())), max(hi, int(k.max()))
                seen[col[r > 0] % n_turn] = True
    if not seen.any():
        raise ShapeError("scan_grid: every point of the station lies at the station")
    # the widest run of uncovered columns (circular) is the seam; a full turn when it is
    # at most _FULL_TURN_GAP of the turn (a few columns of sky)
    on = np.flatnonzero(seen)
    gaps = np.diff(np.r_[on, on[0] + n_turn]) - 1
    g = int(np.argmax(gaps))
    if gaps[g] <= _FULL_TURN_GAP * n_turn and divides:
        return ScanGrid(
            o, d_el, d_az, el_phase, az_phase, lo, hi - lo + 1, n_turn, n_turn, 0, True
        )
    c0 = int(on[(g + 1) % on.size])
    n_cols = n_turn - int(gaps[g])
    return ScanGrid(o, d_el, d_az, el_phase, az_phase, lo, hi - lo + 1, n_cols, n_turn, c0, False)


def _range_images(
    xyz: np.ndarray, grid: ScanGrid, p: ScanOcclusionParams
) -> tuple[np.ndarray, np.ndarray]:
    """The range image of one scan and its erosion (window minimum), flat float32."""
    img = np.full(grid.n_rows * grid.n_cols, np.inf, dtype=np.float32)
    for a in range(0, len(xyz), p.chunk_points):
        cell, r, valid = grid.cells(xyz[a : a + p.chunk_points])
        np.minimum.at(img, cell[valid], r[valid])
    if p.no_return == "unknown":
        img[np.isinf(img)] = 0.0
    if p.window == 0:
        return img, img
    im2 = img.reshape(grid.n_rows, grid.n_cols)
    modes = ("nearest", "wrap" if grid.cyclic else "nearest")
    return img, ndimage.minimum_filter(im2, size=2 * p.window + 1, mode=modes).ravel()


def _near_a_return(
    xyz: np.ndarray,
    cell: np.ndarray,
    r: np.ndarray,
    raw: np.ndarray,
    grid: ScanGrid,
    p: ScanOcclusionParams,
    w: int,
    proximity: float,
) -> np.ndarray:
    """Whether a return of the range image ``raw`` within the window around each
    point's cell lies within the proximity radius of the point (3-D distance)."""
    i, j = np.divmod(cell, grid.n_cols)
    rho = (p.tolerance + p.tolerance_per_metre * r) + proximity * r * max(grid.d_el, grid.d_az)
    q = np.asarray(xyz, dtype=np.float64) - grid.station
    near = np.zeros(len(cell), dtype=bool)
    for di in range(-w, w + 1):
        ii = i + di
        ok_i = (ii >= 0) & (ii < grid.n_rows)
        iic = np.clip(ii, 0, grid.n_rows - 1)
        el = grid.el_phase + (grid.k0 + iic) * grid.d_el
        ce, se = np.cos(el), np.sin(el)
        for dj in range(-w, w + 1):
            jj = j + dj
            if grid.cyclic:
                jj %= grid.n_cols
                ok = ok_i
            else:
                ok = ok_i & (jj >= 0) & (jj < grid.n_cols)
                jj = np.clip(jj, 0, grid.n_cols - 1)
            rr = raw[iic * grid.n_cols + jj].astype(np.float64)
            ok = ok & np.isfinite(rr) & (rr > 0)
            rr[~ok] = 0.0  # no return (inf) or unknown: not a surface
            az = grid.az_phase + (grid.c0 + jj) * grid.d_az
            dx = q[:, 0] - rr * ce * np.cos(az)
            dy = q[:, 1] - rr * ce * np.sin(az)
            dz = q[:, 2] - rr * se
            near |= ok & (dx * dx + dy * dy + dz * dz < rho * rho)
    return near


def _scan_chunks(order: np.ndarray | None, starts: np.ndarray, s: int, chunk: int) -> Iterator:
    """Index chunks (slices or arrays) of the points of scan ``s``."""
    a, b = int(starts[s]), int(starts[s + 1])
    for c in range(a, b, chunk):
        e = min(b, c + chunk)
        yield slice(c, e) if order is None else order[c:e]


def moving_points(
    xyz: np.ndarray,
    scan_id: np.ndarray,
    station_xyz_per_scan: np.ndarray,
    station_id_per_scan: np.ndarray,
    *,
    params: ScanOcclusionParams | None = None,
) -> np.ndarray:
    """Which points are moving objects, seen through by another scan (module notes).

    Parameters
    ----------
    xyz : (n, 3) array of float
        The points of all scans, in one frame (metres).
    scan_id : (n,) array of int, 0 .. S-1
        The scan of each point.
    station_xyz_per_scan : (S, 3) array of float
        The scanner's position for each scan (metres).
    station_id_per_scan : (S,) array of int
        The station of each scan; scans of one station share its angular grid and
        must give the same position.
    params : ScanOcclusionParams, optional
        Tolerances, window, the other-stations test, the angular step, the chunk.

    Returns
    -------
    (n,) bool
        True where some other scan's rays passed the point (a moving object).

    Raises
    ------
    ShapeError
        An array has the wrong shape, a value is not finite, a scan id is out of
        0 .. S-1, or two scans of one station give different positions.
    """
    p = params if params is not None else ScanOcclusionParams()
    a = _check_xyz(xyz)
    n = len(a)
    sid = np.asarray(scan_id)
    if sid.shape != (n,) or (n and not np.issubdtype(sid.dtype, np.integer)):
        raise ShapeError(f"scan_id must be ({n},) integers, got shape {sid.shape} {sid.dtype}")
    st = np.asarray(station_xyz_per_scan, dtype=np.float64)
    if st.ndim != 2 or st.shape[1] != 3 or not np.isfinite(st).all():
        raise ShapeError(
            f"station_xyz_per_scan must be (S, 3) finite numbers, got shape {st.shape}"
        )
    S = len(st)
    stid = np.asarray(station_id_per_scan)
    if stid.shape != (S,) or (S and not np.issubdtype(stid.dtype, np.integer)):
        raise ShapeError(
            f"station_id_per_scan must be ({S},) integers (one per scan), got shape "
            f"{stid.shape} {stid.dtype}"
        )
    if n and (sid.min() < 0 or sid.max() >= S):
        raise ShapeError(
            f"scan_id holds {int(sid.min())}..{int(sid.max())}; valid: 0..{S - 1} "
            "(one row of station_xyz_per_scan per scan)"
        )
    if n and not np.isfinite(a).all():
        raise ShapeError("xyz must hold finite values")
    stations = np.unique(stid)
    for g in stations:
        pos = st[stid == g]
        if np.abs(pos - pos[0]).max() > _SAME_STATION:
            raise ShapeError(
                f"station {int(g)}: its scans give different positions {pos.tolist()}; "
                "scans of one station must share its position"
            )
    moving = np.zeros(n, dtype=bool)
    if n == 0 or S < 2:
        return moving
    # the points of each scan: contiguous when sorted by scan, else through an order
    order = None if np.all(sid[1:] >= sid[:-1]) else np.argsort(sid, kind="stable")
    counts = np.bincount(sid, minlength=S)
    starts = np.r_[0, np.cumsum(counts)]

    def scan_xyz(s: int) -> np.ndarray:
        sl = slice(int(starts[s]), int(starts[s + 1]))
        return a[sl] if order is None else a[order[sl]]

    scans_of = {int(g): [int(s) for s in np.flatnonzero(stid == g) if counts[s] > 0]
                for g in stations}  # fmt: skip
    grids = {
        g: scan_grid([scan_xyz(s) for s in mine], st[mine[0]], params=p)
        for g, mine in scans_of.items()
        if mine
    }
    images = {
        g: {s: station_range_images(scan_xyz(s), grid, params=p) for s in scans_of[g]}
        for g, grid in grids.items()
    }
    for s_a in range(S):
        if counts[s_a] == 0:
            continue
        for idx in _scan_chunks(order, starts, s_a, p.chunk_points):
            pts = a[idx]
            hit = seen_through(pts, s_a, stid, grids, images, params=p)
            if isinstance(idx, slice):
                moving[idx] |= hit
            else:
                moving[idx[hit]] = True
    return moving


def station_range_images(
    xyz: np.ndarray, grid: ScanGrid, *, params: ScanOcclusionParams | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The range image of one scan on its station's grid and its erosion.

    Parameters
    ----------
    xyz : (n, 3) array of float
        The points of the scan (metres).
    grid : ScanGrid
        Its station's grid (:func:`scan_grid`).
    params : ScanOcclusionParams, optional
        ``window``, ``no_return`` and ``chunk_points`` are used.

    Returns
    -------
    (raw, eroded) : two flat float32 arrays of ``grid.n_rows * grid.n_cols``
        The nearest return of each cell (``+inf`` none, 0 with ``no_return =
        "unknown"``) and its minimum over the ``window`` (module notes).
    """
    p = params if params is not None else ScanOcclusionParams()
    return _range_images(_check_xyz(xyz), grid, p)


def seen_through(
    xyz: np.ndarray,
    scan: int,
    station_id_per_scan: np.ndarray,
    grids: dict[int, ScanGrid],
    images: dict[int, dict[int, tuple[np.ndarray, np.ndarray]]],
    *,
    params: ScanOcclusionParams | None = None,
    reach: dict[int, tuple[np.ndarray, np.ndarray]] | None = None,
) -> np.ndarray:
    """Which points of one scan some other scan sees through (module notes).

    The streaming form of :func:`moving_points`: the grids and range images of
    every station are built once (:func:`scan_grid`, :func:`station_range_images`),
    then any chunk of any scan's points is judged against them.

    Parameters
    ----------
    xyz : (n, 3) array of float
        Points of scan ``scan`` (metres; any subset, any order).
    scan : int
        Their scan, an index into ``station_id_per_scan``.
    station_id_per_scan : (S,) array of int
        The station of each scan.
    grids : dict station id -> ScanGrid
        The grid of every station that has one (a station missing here judges
        nothing; a point whose own station is missing is judged by the scans of
        other stations only when ``other_resolution`` is absent).
    images : dict station id -> {scan: (raw, eroded)}
        The range images of the non-empty scans of each station in ``grids``.
    params : ScanOcclusionParams, optional
    reach : dict station id -> (lo (3,), hi (3,)), optional
        A box per station outside which its rays cannot pass a point (the box of
        its scans' points and its position, widened by its angular window): points
        outside it are not judged by that station, which gives the same result
        for less work. A station missing here judges every point.

    Returns
    -------
    (n,) bool
        True where some other scan's rays passed the point.
    """
    p = params if params is not None else ScanOcclusionParams()
    pts_all = _check_xyz(xyz)
    stid = np.asarray(station_id_per_scan)
    own_g = int(stid[scan])
    hit = np.zeros(len(pts_all), dtype=bool)
    for g, grid in grids.items():
        same = own_g == g
        if not (same or p.other_stations):
            continue
        others = [s for s in images.get(g, {}) if s != scan]
        if not others:
            continue
        box = None if reach is None else reach.get(g)
        if box is None:
            idx = np.flatnonzero(~hit)
        else:
            inside = np.all((pts_all >= box[0]) & (pts_all <= box[1]), axis=1)
            idx = np.flatnonzero(inside & ~hit)
        if idx.size == 0:
            continue
        pts = pts_all[idx]
        w, prox = (p.window, p.proximity) if same else (p.other_window, p.other_proximity)
        cell, r, valid = grid.cells(pts)
        if not same and p.other_resolution is not None:
            own = grids.get(own_g)
            if own is None:
                continue
            r_own = np.linalg.norm(pts - own.station, axis=1)
            valid &= r * max(grid.d_el, grid.d_az) <= (
                p.other_resolution * r_own * max(own.d_el, own.d_az)
            )
        lim = r + np.float32(p.tolerance) + np.float32(p.tolerance_per_metre) * r
        local = np.zeros(idx.size, dtype=bool)
        for s in others:
            raw, eroded = images[g][s]
            cand = np.flatnonzero(valid & ~local & (eroded[cell] > lim))
            if cand.size and prox > 0:
                near = _near_a_return(pts[cand], cell[cand], r[cand], raw, grid, p, w, prox)
                cand = cand[~near]
            local[cand] = True
        hit[idx[local]] = True
    return hit
