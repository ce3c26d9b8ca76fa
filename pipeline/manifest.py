"""The job manifest: which files are the scans of a job, and from which station.

A TOML file (``urbanmodel run --manifest FILE``)::

    [[scan]]
    path = "input/scan_000.las"      # relative to the manifest's folder
    station = "north"                # a string or an integer; repeats share it
    position = [20.0, -1.8, 1.7]     # the scanner's x, y, z in the scans' frame
    time = 2011-03-04T10:15:00       # optional: a TOML date-time or seconds

    [[scan]]
    path = "input/scan_001.las"
    station = "north"                # a repeat of the first scan

    [station.north]                  # optional: the position once per station
    position = [20.0, -1.8, 1.7]

``station`` may be left out for a LAS/LAZ file whose points all carry one
``point_source_id`` (the simulator's ``write_scans_las`` writes the station
there): the station id is then that number. LAS files do not carry the
scanner's position, so ``position`` (in the scan or in ``[station.ID]``) is
always needed. Scans of one station must give one position.

Every value is checked before any work: a missing file is an
:class:`~pipeline.errors.InputError` (exit 1), a malformed value a
:class:`~pipeline.errors.ConfigError` (exit 2); each names the manifest, the
scan and the value.
"""

from __future__ import annotations

import datetime as dt
import math
import os
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import laspy
import numpy as np

from pipeline.errors import ConfigError, InputError

__all__ = ["Manifest", "ManifestScan", "load_manifest"]

_SCAN_KEYS = {"path", "station", "position", "time"}
_SAME = 1e-6  # metres: positions of one station agree to this


@dataclass(frozen=True)
class ManifestScan:
    path: Path
    station: str  # the manifest's id (an integer id as its text)
    position: tuple[float, float, float]
    time: str | float | None


@dataclass(frozen=True)
class Manifest:
    """The scans of a job in output order, with their stations."""

    path: Path
    scans: tuple[ManifestScan, ...]

    @property
    def inputs(self) -> list[Path]:
        return [s.path for s in self.scans]

    @property
    def station_ids(self) -> list[str]:
        """Distinct stations in order of first appearance."""
        return list(dict.fromkeys(s.station for s in self.scans))

    def station_index(self) -> np.ndarray:
        """(S,) int: each scan's station as 0.. in order of first appearance."""
        ids = {g: i for i, g in enumerate(self.station_ids)}
        return np.array([ids[s.station] for s in self.scans], dtype=np.int64)

    def positions(self) -> np.ndarray:
        """(S, 3) float64: each scan's station position."""
        return np.array([s.position for s in self.scans], dtype=np.float64)

    def to_dict(self) -> dict[str, Any]:
        return {
            "path": str(self.path),
            "scans": [
                {
                    "path": str(s.path),
                    "station": s.station,
                    "position": list(s.position),
                    **({"time": s.time} if s.time is not None else {}),
                }
                for s in self.scans
            ],
        }


def _bad(where: str, key: str, value: Any, valid: str) -> ConfigError:
    return ConfigError(f"{where}: {key} = {value!r} is not valid; valid: {valid}")


def _position(where: str, v: Any) -> tuple[float, float, float]:
    ok = (
        isinstance(v, list)
        and len(v) == 3
        and all(isinstance(x, int | float) and not isinstance(x, bool) for x in v)
        and all(math.isfinite(float(x)) for x in v)
    )
    if not ok:
        raise _bad(where, "position", v, "a list of 3 finite numbers [x, y, z] (metres)")
    return (float(v[0]), float(v[1]), float(v[2]))


def _station(where: str, v: Any) -> str:
    if isinstance(v, bool) or not isinstance(v, int | str) or (isinstance(v, str) and not v):
        raise _bad(where, "station", v, "a non-empty string or an integer")
    return str(v)


def _time(where: str, v: Any) -> str | float | None:
    if v is None:
        return None
    if isinstance(v, dt.datetime | dt.date | dt.time):
        return v.isoformat()
    if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(float(v)):
        return float(v)
    raise _bad(where, "time", v, "a TOML date-time or a finite number of seconds")


def file_station(path: Path) -> str:
    """The one ``point_source_id`` of a LAS/LAZ file's points, as a station id.

    Raises
    ------
    ConfigError
        The file is not LAS/LAZ or its points carry several ids.
    """
    if path.suffix.lower() not in (".las", ".laz"):
        raise ConfigError(
            f"{path}: no station in the manifest and the file is not LAS/LAZ (whose "
            "point_source_id can give it); add station = ... to its [[scan]]"
        )
    seen: set[int] = set()
    try:
        with laspy.open(path) as fh:
            for pts in fh.chunk_iterator(2_000_000):
                seen.update(int(v) for v in np.unique(np.asarray(pts.point_source_id)))
                if len(seen) > 1:
                    break
    except (OSError, laspy.errors.LaspyException) as exc:
        raise InputError(f"{path}: cannot read the scan's point_source_id ({exc})") from exc
    if len(seen) != 1:
        raise ConfigError(
            f"{path}: no station in the manifest and its points carry point_source_id "
            f"{sorted(seen)[:5]} (one id is needed); add station = ... to its [[scan]]"
        )
    return str(seen.pop())


def load_manifest(path: str | os.PathLike[str]) -> Manifest:
    """Read and check a job manifest (module notes); paths resolve against its folder."""
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise InputError(f"--manifest {p}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"--manifest {p}: cannot read it ({exc})") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"--manifest {p}: not valid TOML ({exc})") from None
    unknown = sorted(set(doc) - {"scan", "station"})
    if unknown:
        raise ConfigError(
            f"--manifest {p}: unknown table(s) {unknown}; valid: [[scan]], [station.ID]"
        )
    scans_doc = doc.get("scan")
    if not isinstance(scans_doc, list) or not scans_doc:
        raise ConfigError(
            f"--manifest {p}: no [[scan]] entries; give one [[scan]] table per scan file "
            "with path, station and position"
        )
    stations_doc = doc.get("station", {})
    if not isinstance(stations_doc, dict):
        raise ConfigError(f"--manifest {p}: [station] must be tables [station.ID] with position")
    st_pos: dict[str, tuple[float, float, float]] = {}
    for sid, tab in stations_doc.items():
        where = f"--manifest {p} [station.{sid}]"
        if not isinstance(tab, dict) or set(tab) - {"position"} or "position" not in tab:
            raise ConfigError(f"{where}: must hold position = [x, y, z] only")
        st_pos[str(sid)] = _position(where, tab["position"])
    base = p.parent
    out: list[ManifestScan] = []
    seen_paths: dict[Path, int] = {}
    for i, s in enumerate(scans_doc):
        where = f"--manifest {p} scan {i + 1}"
        if not isinstance(s, dict):
            raise ConfigError(f"{where}: must be a [[scan]] table")
        extra = sorted(set(s) - _SCAN_KEYS)
        if extra:
            raise ConfigError(f"{where}: unknown key(s) {extra}; valid: {sorted(_SCAN_KEYS)}")
        if "path" not in s or not isinstance(s["path"], str) or not s["path"]:
            raise _bad(where, "path", s.get("path"), "the scan file's path (a string)")
        fp = Path(s["path"])
        fp = fp if fp.is_absolute() else base / fp
        where = f"{where} ({s['path']})"
        if not fp.is_file():
            raise InputError(f"{where}: no such file {fp}")
        key = fp.resolve()
        if key in seen_paths:
            raise ConfigError(f"{where}: the same file as scan {seen_paths[key] + 1}")
        seen_paths[key] = i
        station = _station(where, s["station"]) if "station" in s else file_station(fp)
        if "position" in s:
            pos = _position(where, s["position"])
        elif station in st_pos:
            pos = st_pos[station]
        else:
            raise ConfigError(
                f"{where}: no position for station {station!r}; give position = [x, y, z] "
                f"in the scan or in [station.{station}] (LAS files do not carry it)"
            )
        out.append(ManifestScan(fp, station, pos, _time(where, s.get("time"))))
    first: dict[str, ManifestScan] = {}
    for i, sc in enumerate(out):
        f = first.setdefault(sc.station, sc)
        if np.abs(np.subtract(sc.position, f.position)).max() > _SAME:
            raise ConfigError(
                f"--manifest {p} scan {i + 1} ({sc.path.name}): station {sc.station!r} at "
                f"{list(sc.position)}, but {f.path.name} gives it at {list(f.position)}; "
                "the scans of one station share its position"
            )
    return Manifest(p, tuple(out))
