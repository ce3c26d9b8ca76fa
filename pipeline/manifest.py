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

    [[photo]]                        # optional: calibrated photos to colour the points
    path = "photos/north_0.png"      # any image OpenCV reads: 8/16 bit, grey or colour
    camera = "photos/north_0.toml"   # a camera file (TOML or JSON), or a table inline:
    # camera = { width = 640, height = 480, fx = 500.0, fy = 500.0, cx = 319.5,
    #            cy = 239.5, R = [[...], [...], [...]], t = [tx, ty, tz] }

A camera (a file or the inline table) holds ``width``, ``height`` (pixels),
``fx``, ``fy``, ``cx``, ``cy`` (pixels), optionally ``k1``, ``k2``, ``p1``, ``p2``,
``k3`` (OpenCV's distortion, default 0), the rotation ``R`` (3 x 3, the scans'
frame to the camera's: x right, y down, z forward) and either ``t`` (``x_c = R X +
t``) or ``centre`` (the camera's position in the scans' frame, ``t = -R centre``)
(:func:`load_camera`).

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
import json
import math
import os
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import laspy
import numpy as np

from pipeline.errors import ConfigError, InputError
from workers.colour_mapping import Camera
from workers.errors import ParameterError

__all__ = ["Manifest", "ManifestPhoto", "ManifestScan", "camera_from_table", "load_camera",
           "load_manifest"]  # fmt: skip

_SCAN_KEYS = {"path", "station", "position", "time"}
_PHOTO_KEYS = {"path", "camera"}
_CAMERA_NEEDED = ("width", "height", "fx", "fy", "cx", "cy", "R")
_CAMERA_KEYS = {*_CAMERA_NEEDED, "k1", "k2", "p1", "p2", "k3", "t", "centre"}
_SAME = 1e-6  # metres: positions of one station agree to this


@dataclass(frozen=True)
class ManifestScan:
    path: Path
    station: str  # the manifest's id (an integer id as its text)
    position: tuple[float, float, float]
    time: str | float | None


@dataclass(frozen=True)
class ManifestPhoto:
    """A calibrated photo: its image file and camera (``camera_file`` None: inline)."""

    path: Path
    camera: Camera
    camera_file: Path | None

    def to_dict(self) -> dict[str, Any]:
        return {
            "path": str(self.path),
            "camera": str(self.camera_file) if self.camera_file is not None else "inline",
        }


@dataclass(frozen=True)
class Manifest:
    """The scans of a job in output order, with their stations (and the photos)."""

    path: Path
    scans: tuple[ManifestScan, ...]
    photos: tuple[ManifestPhoto, ...] = ()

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
            **({"photos": [ph.to_dict() for ph in self.photos]} if self.photos else {}),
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


def _number(where: str, key: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(float(v)):
        raise _bad(where, key, v, "a finite number")
    return float(v)


def _matrix(where: str, key: str, v: Any, rows: int | None) -> Any:
    """A list of 3 numbers (``rows`` None) or ``rows`` lists of 3, all finite."""
    shape = "3 finite numbers" if rows is None else f"{rows} lists of 3 finite numbers"
    items = [v] if rows is None else v
    ok = isinstance(v, list) and (rows is None or len(v) == rows)
    ok = ok and all(isinstance(r, list) and len(r) == 3 for r in items)
    if ok:
        for r in items:
            for x in r:
                if isinstance(x, bool) or not isinstance(x, int | float):
                    ok = False
                elif not math.isfinite(float(x)):
                    ok = False
    if not ok:
        raise _bad(where, key, v, shape)
    return v


def camera_from_table(where: str, tab: Any) -> Camera:
    """A :class:`~workers.colour_mapping.Camera` from a camera table (module notes).

    Raises
    ------
    ConfigError
        A key is missing, unknown, not finite or out of range (naming ``where``,
        the key and the value).
    """
    if not isinstance(tab, dict):
        raise ConfigError(f"{where}: a camera must be a table of width, height, fx, fy, cx, cy, "
                          "k1, k2, p1, p2, k3, R and t (or centre)")  # fmt: skip
    extra = sorted(set(tab) - _CAMERA_KEYS)
    if extra:
        raise ConfigError(f"{where}: unknown camera key(s) {extra}; valid: {sorted(_CAMERA_KEYS)}")
    missing = [k for k in _CAMERA_NEEDED if k not in tab]
    if ("t" in tab) == ("centre" in tab):
        missing.append("t or centre (one of them)")
    if missing:
        raise ConfigError(f"{where}: the camera lacks {', '.join(missing)} (width, height, fx, "
                          "fy, cx, cy, R and t or centre are needed)")  # fmt: skip
    kw: dict[str, Any] = {}
    for k in ("width", "height"):
        v = tab[k]
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise _bad(where, k, v, "an integer >= 1 (pixels)")
        kw[k] = v
    for k in ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3"):
        if k in tab:
            kw[k] = _number(where, k, tab[k])
    R = np.asarray(_matrix(where, "R", tab["R"], 3), dtype=np.float64)
    if "t" in tab:
        t = np.asarray(_matrix(where, "t", tab["t"], None), dtype=np.float64)
    else:
        t = -R @ np.asarray(_matrix(where, "centre", tab["centre"], None), dtype=np.float64)
    try:
        return Camera(R=R, t=t, **kw)
    except ParameterError as exc:
        raise ConfigError(f"{where}: {exc}") from None


def load_camera(path: str | os.PathLike[str], where: str = "") -> Camera:
    """A camera file: TOML, or JSON when its name ends in ``.json`` (module notes)."""
    p = Path(path)
    at = f"{where}: camera file {p}" if where else f"camera file {p}"
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise InputError(f"{at}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{at}: cannot read it ({exc})") from None
    try:
        doc = json.loads(text) if p.suffix.lower() == ".json" else tomllib.loads(text)
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
        kind = "JSON" if p.suffix.lower() == ".json" else "TOML"
        raise ConfigError(f"{at}: not valid {kind} ({exc})") from None
    return camera_from_table(at, doc)


def _entry_file(
    p: Path,
    table: str,
    i: int,
    entry: Any,
    keys: frozenset[str] | set[str],
    what: str,
    seen: dict[Path, int],
) -> tuple[Path, str]:
    """A ``[[table]]`` entry's checked file: a table of known keys whose ``path`` (a
    string, relative to the manifest) is an existing file not listed before.
    Returns the file and the entry's name for messages."""
    where = f"--manifest {p} {table} {i + 1}"
    if not isinstance(entry, dict):
        raise ConfigError(f"{where}: must be a [[{table}]] table")
    extra = sorted(set(entry) - set(keys))
    if extra:
        raise ConfigError(f"{where}: unknown key(s) {extra}; valid: {sorted(keys)}")
    if "path" not in entry or not isinstance(entry["path"], str) or not entry["path"]:
        raise _bad(where, "path", entry.get("path"), f"{what} (a string)")
    fp = Path(entry["path"])
    fp = fp if fp.is_absolute() else p.parent / fp
    where = f"{where} ({entry['path']})"
    if not fp.is_file():
        raise InputError(f"{where}: no such file {fp}")
    key = fp.resolve()
    if key in seen:
        raise ConfigError(f"{where}: the same file as {table} {seen[key] + 1}")
    seen[key] = i
    return fp, where


def _photos(p: Path, doc: Any) -> tuple[ManifestPhoto, ...]:
    if doc is None:
        return ()
    if not isinstance(doc, list):
        raise ConfigError(f"--manifest {p}: photo must be [[photo]] tables (path and camera)")
    out: list[ManifestPhoto] = []
    seen: dict[Path, int] = {}
    for i, ph in enumerate(doc):
        fp, where = _entry_file(p, "photo", i, ph, _PHOTO_KEYS, "the photo's image file", seen)
        cam = ph.get("camera")
        if isinstance(cam, str) and cam:
            cf = Path(cam)
            cf = cf if cf.is_absolute() else p.parent / cf
            out.append(ManifestPhoto(fp, load_camera(cf, where), cf))
        elif isinstance(cam, dict):
            out.append(ManifestPhoto(fp, camera_from_table(f"{where} camera", cam), None))
        else:
            raise _bad(where, "camera", cam, "a camera file's path (TOML or JSON) or a table")
    return tuple(out)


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
    unknown = sorted(set(doc) - {"scan", "station", "photo"})
    if unknown:
        raise ConfigError(
            f"--manifest {p}: unknown table(s) {unknown}; valid: [[scan]], [station.ID], [[photo]]"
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
    out: list[ManifestScan] = []
    seen_paths: dict[Path, int] = {}
    for i, s in enumerate(scans_doc):
        fp, where = _entry_file(p, "scan", i, s, _SCAN_KEYS, "the scan file's path", seen_paths)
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
    return Manifest(p, tuple(out), _photos(p, doc.get("photo")))
