"""Digital terrain and surface models from labelled points (thesis 5.3 end, 5.4, 7).

The points labelled building, grass (terrain) and man-made pathway "can then be
extracted to form a Digital Surface Model (DSM) and Digital Terrain Model
(DTM)" (thesis 5.3). On a grid of square cells over the xy plane:

* DTM: per cell the lowest point of the ground classes (terrain, pathway);
* DSM: per cell the highest point of the planar classes (building, terrain,
  pathway);

cells with no such point are NaN (:func:`fill_holes` fills small holes from
their neighbours). :func:`hillshade` renders a raster as a shaded relief
(Horn's slope and aspect, a light from azimuth 315 degrees, 45 degrees up),
the usual way to look at one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .divisions import grouped_points
from .errors import ParameterError

__all__ = ["Raster", "fill_holes", "hillshade", "surface_rasters"]


@dataclass(frozen=True)
class Raster:
    """A north-up raster: ``z[row, col]`` covers x in origin_x + [col, col + 1) cell
    and y in origin_y + [ny - row - 1, ny - row) cell (row 0 is the north edge)."""

    z: np.ndarray
    origin: tuple[float, float]
    cell: float

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.z.shape[0]), int(self.z.shape[1]))


def _grid(xy: np.ndarray, cell: float, bounds: tuple[float, float, float, float] | None):
    if not (np.isfinite(cell) and cell > 0):
        raise ParameterError(f"cell={cell!r} must be a number of metres > 0")
    if bounds is None:
        lo = xy.min(axis=0) if xy.size else np.zeros(2)
        hi = xy.max(axis=0) if xy.size else np.zeros(2)
    else:
        lo, hi = np.array(bounds[:2], float), np.array(bounds[2:], float)
    nx = max(1, int(np.floor((hi[0] - lo[0]) / cell)) + 1)
    ny = max(1, int(np.floor((hi[1] - lo[1]) / cell)) + 1)
    if nx * ny > 400_000_000:
        raise ParameterError(f"cell={cell} m gives {nx} x {ny} cells; use a larger cell")
    return lo, nx, ny


def surface_rasters(
    xyz: np.ndarray,
    codes: np.ndarray,
    *,
    cell: float,
    ground_codes: tuple[int, ...] = (2, 11),
    surface_codes: tuple[int, ...] = (6, 2, 11),
    bounds: tuple[float, float, float, float] | None = None,
) -> tuple[Raster, Raster]:
    """DTM (lowest ground point per cell) and DSM (highest planar point per cell).

    Parameters
    ----------
    xyz : (n, 3) float array, metres
    codes : (n,) int array
        LAS classification codes of the points.
    cell : float, metres, > 0
    ground_codes, surface_codes : tuple of int
        Codes of the DTM's and the DSM's points.
    bounds : (xmin, ymin, xmax, ymax), optional
        The grid's extent (default: the points').

    Returns
    -------
    (dtm, dsm) : Raster, NaN where a cell has no point of its classes.
    """

    p, c = grouped_points(xyz, codes, "surface_rasters", "codes")
    ok = np.isfinite(p).all(axis=1)
    lo, nx, ny = _grid(p[ok, :2], float(cell), bounds)
    col = np.floor((p[:, 0] - lo[0]) / cell).astype(np.int64)
    row = ny - 1 - np.floor((p[:, 1] - lo[1]) / cell).astype(np.int64)
    inside = ok & (col >= 0) & (col < nx) & (row >= 0) & (row < ny)
    key = row * nx + col
    out = []
    for sel_codes, low in ((ground_codes, True), (surface_codes, False)):
        m = inside & np.isin(c, np.asarray(sel_codes))
        z = np.full(nx * ny, np.inf if low else -np.inf)
        (np.minimum if low else np.maximum).at(z, key[m], p[m, 2])
        z[~np.isfinite(z)] = np.nan
        out.append(
            Raster(z.reshape(ny, nx).astype(np.float32), (float(lo[0]), float(lo[1])), cell)
        )
    return out[0], out[1]


def fill_holes(r: Raster, max_iterations: int = 3) -> Raster:
    """Fill NaN cells from the mean of their valid 8-neighbours, ``max_iterations``
    rings deep (holes wider than that stay NaN)."""
    if int(max_iterations) != max_iterations or not 0 <= max_iterations <= 1000:
        raise ParameterError(f"max_iterations={max_iterations!r} must be an integer in 0..1000")
    z = r.z.astype(np.float64).copy()
    for _ in range(int(max_iterations)):
        nan = np.isnan(z)
        if not nan.any():
            break
        v = np.where(nan, 0.0, z)
        w = (~nan).astype(np.float64)
        pv = np.pad(v, 1)
        pw = np.pad(w, 1)
        s = np.zeros_like(z)
        k = np.zeros_like(z)
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                if dr == 0 and dc == 0:
                    continue
                sl = (slice(1 + dr, 1 + dr + z.shape[0]), slice(1 + dc, 1 + dc + z.shape[1]))
                s += pv[sl]
                k += pw[sl]
        fill = nan & (k > 0)
        z[fill] = s[fill] / k[fill]
    return Raster(z.astype(np.float32), r.origin, r.cell)


def _slope(z: np.ndarray, cell: float, axis: int) -> np.ndarray:
    """dz / d(axis) per cell: the central difference where both neighbours have data,
    the one-sided one where one has (as ``np.gradient`` at the edges), 0 where none.

    Local (a 3x3 stencil), so a window of the raster with a ring of one cell gives
    its cells' slopes exactly."""
    n = z.shape[axis]
    if n < 2:
        return np.zeros_like(z)
    d = np.diff(z, axis=axis) / cell
    pad = np.full_like(np.take(d, [0], axis=axis), np.nan)
    fwd = np.concatenate([d, pad], axis=axis)
    bwd = np.concatenate([pad, d], axis=axis)
    f_ok, b_ok = np.isfinite(fwd), np.isfinite(bwd)
    out = np.where(f_ok & b_ok, (np.where(f_ok, fwd, 0.0) + np.where(b_ok, bwd, 0.0)) / 2.0, 0.0)
    out = np.where(f_ok & ~b_ok, fwd, out)
    return np.where(b_ok & ~f_ok, bwd, out)


def hillshade(r: Raster, *, azimuth: float = 315.0, altitude: float = 45.0) -> np.ndarray:
    """Shaded relief of a raster, uint8 (0 where the raster is NaN).

    Horn-style: slope and aspect from each cell's neighbours, a light from
    ``azimuth`` degrees (clockwise from north), ``altitude`` degrees up. Next to a
    NaN cell the slope is one-sided (a hole's edge is not a cliff), so the shade
    of a cell depends only on its 3x3 neighbourhood."""
    z = r.z.astype(np.float64)
    nan = np.isnan(z)
    # rows run south, so -gy is the northward slope; a raster one cell wide is flat that way
    gy = _slope(z, r.cell, 0)
    gx = _slope(z, r.cell, 1)
    slope = np.arctan(np.hypot(gx, gy))
    aspect = np.arctan2(-gy, -gx)
    az = np.radians(360.0 - azimuth + 90.0)
    alt = np.radians(altitude)
    shade = np.sin(alt) * np.cos(slope) + np.cos(alt) * np.sin(slope) * np.cos(az - aspect)
    img = np.clip(255.0 * shade, 0, 255).astype(np.uint8)
    img[nan] = 0
    return img
