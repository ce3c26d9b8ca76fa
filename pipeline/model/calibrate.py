"""``urbanmodel calibrate``: the super-voxel constants from a labelled scan (thesis 4.3.2).

Reads LAS/LAZ scans whose points carry a ground-truth plane id (an integer
dimension, ``plane_id`` by default, -1 or negative for points on no plane;
the synthetic scans of :mod:`pipeline.sim` have it), estimates the noise
constant sigma and the constants d1, d2 of eq 4-3 by eq 4-6
(:func:`workers.scale.calibrate`), and writes them into a config file.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import laspy
import numpy as np

from pipeline.config import JobConfig
from pipeline.errors import InputError
from workers.errors import WorkerError
from workers.scale import ScaleCalibration, calibrate

__all__ = ["calibrate_scans", "read_planes"]


def read_planes(
    paths: Sequence[str | os.PathLike[str]], dim: str = "plane_id"
) -> tuple[np.ndarray, np.ndarray]:
    """xyz (float64) and the plane-id dimension ``dim`` of LAS/LAZ files, concatenated."""

    xyz_l, gid_l = [], []
    for p in paths:
        path = Path(p)
        if not path.is_file():
            raise InputError(f"{path}: no such file (calibrate needs labelled LAS/LAZ scans)")
        try:
            las = laspy.read(str(path))
        except Exception as exc:
            raise InputError(f"{path}: not a readable LAS/LAZ file ({exc})") from exc
        names = list(las.point_format.dimension_names)
        if dim not in names:
            raise InputError(
                f"{path}: has no {dim!r} dimension to take ground-truth planes from; "
                f"its dimensions are {names}; pass --plane-dim with one of them"
            )
        g = np.asarray(las[dim])
        if g.dtype.kind not in "iu":
            raise InputError(f"{path}: dimension {dim!r} is {g.dtype}, not an integer plane id")
        xyz = np.c_[np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)]
        bad = ~np.isfinite(xyz).all(axis=1)
        if bad.any():
            raise InputError(
                f"{path}: point {int(np.flatnonzero(bad)[0])} has a non-finite coordinate"
            )
        xyz_l.append(xyz)
        gid_l.append(g.astype(np.int64))
    if not xyz_l:
        raise InputError("calibrate: no input files")
    return np.concatenate(xyz_l), np.concatenate(gid_l)


def calibrate_scans(
    paths: Sequence[str | os.PathLike[str]],
    config: JobConfig,
    *,
    dim: str = "plane_id",
    samples: int = 4000,
    min_points: int = 200,
    sigma: float | None = None,
) -> tuple[JobConfig, ScaleCalibration]:
    """The config with ``[supervoxels] sigma, d1, d2`` estimated from the scans."""
    xyz, gid = read_planes(paths, dim)
    try:
        cal = calibrate(
            xyz,
            gid,
            eps=config.supervoxels.eps,
            samples=samples,
            min_points=min_points,
            sigma=sigma,
            rng=config.seed,
        )
    except WorkerError as exc:
        raise InputError(f"calibrate {[str(p) for p in paths]}: {exc}") from exc
    new = config.replace(
        **{
            "supervoxels.sigma": round(cal.sigma, 6),
            "supervoxels.d1": round(cal.d1, 4),
            "supervoxels.d2": round(cal.d2, 4),
        }
    )
    return new, cal


def calibration_dict(cal: ScaleCalibration) -> dict[str, Any]:
    return {k: (round(v, 6) if isinstance(v, float) else v) for k, v in asdict(cal).items()}
