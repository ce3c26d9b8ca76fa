"""Division statistics (thesis 5.5: the divisions of a large scan).

Per division: the number of points, the 3-D bounds of its points and the point
density (points per square metre of division area), computed for all divisions
of a block at once with ``bincount`` and ``minimum/maximum.at``-free reductions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import ParameterError, ShapeError

__all__ = ["DivisionStats", "division_statistics", "grouped_points"]


def grouped_points(
    xyz: np.ndarray, groups: np.ndarray, where: str, name: str = "groups"
) -> tuple[np.ndarray, np.ndarray]:
    """Checked (n, 3) float64 points and their (n,) integer group ids (a
    negative id: in no group); the grouped points must be finite."""
    p = np.asarray(xyz, dtype=np.float64)
    g = np.asarray(groups)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ShapeError(f"{where}: xyz must have shape (n, 3), got {p.shape}")
    if g.shape != (p.shape[0],) or g.dtype.kind not in "iu":
        raise ShapeError(
            f"{where}: {name} must be a ({p.shape[0]},) integer array, got {g.shape} {g.dtype}"
        )
    if not np.isfinite(p[g >= 0]).all():
        raise ShapeError(f"{where}: non-finite coordinates")
    return p, g


@dataclass(frozen=True)
class DivisionStats:
    """Per-division statistics, each array of length ``n_divisions``.

    ``mins``/``maxs`` are (n, 3) and NaN for empty divisions; ``density`` is in
    points per square metre.
    """

    count: np.ndarray
    mins: np.ndarray
    maxs: np.ndarray
    density: np.ndarray


def division_statistics(
    xyz: np.ndarray, division: np.ndarray, *, n_divisions: int, area: float
) -> DivisionStats:
    """Count, bounds and density of the points of each division.

    Parameters
    ----------
    xyz : (n, 3) float array
        Point coordinates.
    division : (n,) int array
        Division index of each point, in ``0 .. n_divisions - 1``.
    n_divisions : int, >= 0
        Number of divisions.
    area : float, square metres, > 0
        Area of one division.
    """
    xyz = np.asarray(xyz, dtype=np.float64)
    division = np.asarray(division)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ShapeError(f"xyz must have shape (n, 3), got {xyz.shape}")
    if division.shape != (xyz.shape[0],):
        raise ShapeError(f"division must have shape ({xyz.shape[0]},), got {division.shape}")
    if n_divisions < 0:
        raise ParameterError(f"n_divisions={n_divisions} must be >= 0")
    if not (np.isfinite(area) and area > 0):
        raise ParameterError(f"area={area!r} must be > 0 square metres")
    if division.size and (division.min() < 0 or division.max() >= n_divisions):
        raise ParameterError(f"division indices must lie in 0..{n_divisions - 1}")
    count = np.bincount(division, minlength=n_divisions).astype(np.int64)
    mins = np.full((n_divisions, 3), np.nan)
    maxs = np.full((n_divisions, 3), np.nan)
    if xyz.shape[0]:
        order = np.argsort(division, kind="stable")
        d = division[order]
        p = xyz[order]
        starts = np.flatnonzero(np.r_[True, d[1:] != d[:-1]])
        mins[d[starts]] = np.minimum.reduceat(p, starts, axis=0)
        maxs[d[starts]] = np.maximum.reduceat(p, starts, axis=0)
    return DivisionStats(count=count, mins=mins, maxs=maxs, density=count / float(area))
