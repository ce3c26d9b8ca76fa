"""Writing simulated scans as LAS 1.4 files, one per scan, with their ground truth.

Point format 7 (xyz, RGB, intensity, classification; ``point_source_id`` is
the station) plus extra-bytes dimensions ``plane_id``, ``row``, ``col`` (int32)
and ``range`` (float32, metres), so a reader of the files (``urbanmodel run``,
the benchmarks) has the truth of thesis ch. 4-6 next to every point.
"""

from __future__ import annotations

import pathlib
from collections.abc import Sequence
from typing import Any

import laspy
import numpy as np

from pipeline.errors import ConfigError, InputError
from pipeline.sim.truth import SyntheticScan
from workers.errors import ParameterError
from workers.params import number

__all__ = [
    "scan_las_header",
    "write_manifest",
    "write_scan_las",
    "write_scans_las",
    "write_scans_manifest",
]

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
        path = out / f"scan_{k:03d}.las"
        write_scan_las(
            path,
            {
                "xyz": scan.xyz[m],
                "rgb": scan.rgb[m],
                "intensity": scan.intensity[m],
                "cls": scan.classification[m],
                "station": scan.station[m],
                "pid": scan.plane_id[m],
                "row": scan.row[m],
                "col": scan.col[m],
                "range": scan.range[m],
            },
            scale,
        )
        paths.append(path)
    return paths


def write_scan_las(
    path: str | pathlib.Path, points: dict[str, np.ndarray], scale: float = 0.001
) -> None:
    """Write one scan's points as a LAS 1.4 file (the format of :func:`write_scans_las`).

    Parameters
    ----------
    path : str or Path
        The file; overwritten if it exists.
    points : dict of str -> ndarray
        ``xyz`` (N, 3) in the output frame, ``rgb`` (N, 3) uint16, ``intensity``,
        ``cls`` (LAS class), ``station`` (written as ``point_source_id``),
        ``pid``, ``row``, ``col`` and ``range`` (the arrays of
        :func:`pipeline.sim.raycast.scan_points`).
    scale : float
        Coordinate resolution, metres; offsets are the floor of the minimum
        coordinates.

    Raises
    ------
    ConfigError
        ``scale`` is too fine for the scan's extent (LAS int32 overflow).
    """
    xyz = points["xyz"]
    offsets = np.floor(xyz.min(axis=0)) if len(xyz) else np.zeros(3)
    header = scan_las_header(offsets, scale)
    if len(xyz) and np.max((xyz.max(axis=0) - offsets) / scale) >= 2**31 - 1:
        raise ConfigError(
            f"write_scans_las scale={scale!r} is too fine for a {np.ptp(xyz, axis=0).max():.0f} m"
            " scan: the coordinates overflow LAS int32; use a coarser scale"
        )
    las_points = laspy.ScaleAwarePointRecord.zeros(len(xyz), header=header)
    las_points.x = xyz[:, 0]
    las_points.y = xyz[:, 1]
    las_points.z = xyz[:, 2]
    las_points.red = points["rgb"][:, 0]
    las_points.green = points["rgb"][:, 1]
    las_points.blue = points["rgb"][:, 2]
    las_points.intensity = points["intensity"]
    las_points.classification = points["cls"]
    las_points.point_source_id = points["station"].astype(np.uint16)
    las_points.plane_id = points["pid"]
    las_points.row = points["row"]
    las_points.col = points["col"]
    las_points.range = points["range"]
    laspy.LasData(header=header, points=las_points).write(path)


def write_scans_manifest(
    scan: SyntheticScan, paths: list[pathlib.Path], directory: str | pathlib.Path
) -> pathlib.Path:
    """Write ``manifest.toml`` for the files of :func:`write_scans_las`: each scan's
    file (relative to ``directory``), station id (its ``point_source_id``), station
    position and time index (``pipeline.manifest``)."""
    entries = [
        (p, int(scan.scan_station[k]), scan.station_positions[int(scan.scan_station[k])],
         int(scan.scan_time[k]))
        for k, p in enumerate(paths)
    ]  # fmt: skip
    return write_manifest(entries, directory, "a simulated city block")


def write_manifest(
    entries: Sequence[tuple[pathlib.Path, int, Sequence[float], int]],
    directory: str | pathlib.Path,
    what: str,
) -> pathlib.Path:
    """Write ``directory/manifest.toml``: one ``[[scan]]`` per entry ``(file, station,
    position, time)``, the file relative to ``directory`` (``pipeline.manifest``);
    ``what`` names the scans in the header comment."""
    out = pathlib.Path(directory)
    lines = [f"# urbanmodel job manifest of {what} (pipeline.manifest)", ""]
    for p, st, position, time in entries:
        pos = ", ".join(f"{float(v)!r}" for v in position)
        rel = pathlib.Path(p).resolve().relative_to(out.resolve())
        lines += [
            "[[scan]]",
            f'path = "{rel.as_posix()}"',
            f"station = {st}",
            f"position = [{pos}]",
            f"time = {time}",
            "",
        ]
    path = out / "manifest.toml"
    try:
        path.write_text("\n".join(lines))
    except OSError as exc:
        raise InputError(f"cannot write {str(path)!r}: {exc}") from exc
    return path
