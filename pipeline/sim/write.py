"""Writing simulated scans as LAS 1.4 files, one per scan, with their ground truth.

Point format 7 (xyz, RGB, intensity, classification; ``point_source_id`` is
the station) plus extra-bytes dimensions ``plane_id``, ``row``, ``col`` (int32)
and ``range`` (float32, metres), so a reader of the files (``urbanmodel run``,
the benchmarks) has the truth of thesis ch. 4-6 next to every point.
"""

from __future__ import annotations

import pathlib
from typing import Any

import laspy
import numpy as np

from pipeline.errors import ConfigError, InputError
from pipeline.sim.truth import SyntheticScan
from workers.errors import ParameterError
from workers.params import number

__all__ = ["scan_las_header", "write_scans_las", "write_scans_manifest"]

_SCALE = number(0.0, 1.0, lo_open=True)  # metres


def scan_las_header(offsets: np.ndarray, scale: float = 0.001) -> Any:
    """The LAS header of a simulated scan file.

    LAS 1.4, point format 7 (xyz, RGB, intensity, classification) plus the
    extra-bytes dimensions ``plane_id``, ``row``, ``col`` (int32) and ``range``
    (float32, metres); ``offsets`` and ``scale`` (metres) set the frame.
    """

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

    try:
        scale = _SCALE.check("", "scale", scale)
    except ParameterError as exc:
        raise ConfigError(f"write_scans_las: {exc} (metres)") from exc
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


def write_scans_manifest(
    scan: SyntheticScan, paths: list[pathlib.Path], directory: str | pathlib.Path
) -> pathlib.Path:
    """Write ``manifest.toml`` for the files of :func:`write_scans_las`: each scan's
    file (relative to ``directory``), station id (its ``point_source_id``), station
    position and time index (``pipeline.manifest``)."""
    out = pathlib.Path(directory)
    lines = ["# urbanmodel job manifest of a simulated city block (pipeline.manifest)", ""]
    for k, p in enumerate(paths):
        st = int(scan.scan_station[k])
        pos = ", ".join(f"{float(v)!r}" for v in scan.station_positions[st])
        rel = pathlib.Path(p).resolve().relative_to(out.resolve())
        lines += [
            "[[scan]]",
            f'path = "{rel.as_posix()}"',
            f"station = {st}",
            f"position = [{pos}]",
            f"time = {int(scan.scan_time[k])}",
            "",
        ]
    path = out / "manifest.toml"
    try:
        path.write_text("\n".join(lines))
    except OSError as exc:
        raise InputError(f"cannot write {str(path)!r}: {exc}") from exc
    return path
