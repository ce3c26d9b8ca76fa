"""Streaming readers of registered scans: LAS/LAZ 1.2-1.4, ASCII exports, Oakland.

Every reader yields :class:`PointChunk` objects of at most ``chunk_points`` points,
in file order, so a 50 M point file is never loaded whole. Each source reports a
:class:`SourceInfo` (count, bounds, fields, scales/offsets, CRS and VLRs) before
any point is read, as PDAL stages check their inputs before work.

Formats
-------
* LAS/LAZ (laspy + lazrs): xyz, RGB and intensity when the point format has
  them, classification as the ground-truth label. The records a file holds are
  counted at open (file size and layout for LAS, the chunk table and the last
  chunk for LAZ): fewer than the header says is a truncated file, more is an
  error unless ``extra_points="header"`` (then the header's count is read and
  the rest recorded as ``info.extra["ignored_points"]``).
* ASCII (the RiSCAN PRO export the thesis used, thesis 2.2): one point per line,
  ``x y z [r g b] [intensity] [label]`` separated by white space, commas or
  semicolons (a run of them is one separator); ``#``, ``//`` and ``%`` lines are
  comments; a first row of column names is read as the header. Columns are
  inferred from the count unless given; every line must have that count (the
  error names the line). Lines end with LF or CRLF.
* Oakland 3-D (``.xyz_label_conf``): ``x y z label confidence`` with ``#``
  header lines; the label is the fine Oakland code.
"""

from __future__ import annotations

import os
import re
import struct
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import laspy
import lazrs
import numpy as np

from pipeline.errors import ConfigError, InputError

__all__ = [
    "ASCII_FIELDS",
    "EXTRA_POINTS",
    "PointChunk",
    "Source",
    "SourceInfo",
    "chunk_bounds",
    "open_source",
]

ASCII_FIELDS = frozenset({"x", "y", "z", "r", "g", "b", "intensity", "label", "skip"})
LAS_SUFFIXES = {".las", ".laz"}
EXTRA_POINTS = ("error", "header")  # LAS/LAZ records beyond the header's count
_ASCII_BY_COUNT: dict[int, tuple[str, ...]] = {
    3: ("x", "y", "z"),
    4: ("x", "y", "z", "intensity"),
    6: ("x", "y", "z", "r", "g", "b"),
    7: ("x", "y", "z", "r", "g", "b", "intensity"),
    8: ("x", "y", "z", "r", "g", "b", "intensity", "label"),
}
_HEADER_ALIASES = {
    "x": "x", "y": "y", "z": "z",
    "r": "r", "red": "r", "g": "g", "green": "g", "b": "b", "blue": "b",
    "i": "intensity", "intensity": "intensity", "reflectance": "intensity", "amplitude": "intensity",
    "label": "label", "class": "label", "classification": "label", "label_id": "label",
}  # fmt: skip


@dataclass
class PointChunk:
    """A run of consecutive points of one source.

    Attributes
    ----------
    start : int
        Index in the source of the first point.
    xyz : (n, 3) float64
        Coordinates in the source frame (metres or the file's unit).
    rgb : (n, 3) uint16 or None
        Colour, LAS convention (0..65535).
    intensity : (n,) uint16 or None
    label : (n,) int32 or None
        Ground-truth code (LAS classification or an ASCII label column).
    record : laspy point record or None
        The raw LAS records, so writers can copy every original dimension
        (complete only when the chunk was read with ``fields=None``).
    """

    start: int
    xyz: np.ndarray
    rgb: np.ndarray | None = None
    intensity: np.ndarray | None = None
    label: np.ndarray | None = None
    record: Any = None

    def __len__(self) -> int:
        return int(self.xyz.shape[0])


@dataclass
class SourceInfo:
    """What a source holds, known before its points are read."""

    path: Path
    kind: str  # "las", "ascii" or "oakland"
    count: int | None
    mins: np.ndarray | None
    maxs: np.ndarray | None
    has_rgb: bool
    has_intensity: bool
    has_label: bool
    scales: np.ndarray
    offsets: np.ndarray
    point_format: int | None = None
    version: str | None = None
    crs_wkt: str | None = None
    columns: tuple[str, ...] | None = None
    dimensions: tuple[str, ...] = ()
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "path": str(self.path),
            "kind": self.kind,
            "count": self.count,
            "mins": None if self.mins is None else [float(v) for v in self.mins],
            "maxs": None if self.maxs is None else [float(v) for v in self.maxs],
            "has_rgb": self.has_rgb,
            "has_intensity": self.has_intensity,
            "has_label": self.has_label,
            "scales": [float(v) for v in self.scales],
            "offsets": [float(v) for v in self.offsets],
            "point_format": self.point_format,
            "version": self.version,
            "crs_wkt": self.crs_wkt,
            "columns": None if self.columns is None else list(self.columns),
            "dimensions": list(self.dimensions),
            **({"scaling": self.extra["scaling"]} if "scaling" in self.extra else {}),
            **{  # LAS records left unread (extra_points="header"): the report's warning
                k: self.extra[k]
                for k in ("ignored_points", "ignored_points_exact")
                if k in self.extra
            },
        }


def chunk_bounds(ch: PointChunk, s: Source) -> tuple[np.ndarray, np.ndarray]:
    """Bounds of a chunk; from the raw integers of LAS records (contiguous, cheap)."""
    if ch.record is not None:
        sc, of = np.asarray(s.info.scales), np.asarray(s.info.offsets)
        raw = [np.asarray(ch.record[d]) for d in ("X", "Y", "Z")]
        lo = np.array([r.min() for r in raw], dtype=np.float64) * sc + of
        hi = np.array([r.max() for r in raw], dtype=np.float64) * sc + of
        return np.minimum(lo, hi), np.maximum(lo, hi)  # a negative scale flips them
    return ch.xyz.min(axis=0), ch.xyz.max(axis=0)


class Source(ABC):
    """A readable input file; :meth:`chunks` streams its points."""

    def __init__(self, info: SourceInfo) -> None:
        self.info = info

    @abstractmethod
    def chunks(
        self, chunk_points: int, fields: tuple[str, ...] | None = None
    ) -> Iterator[PointChunk]:
        """Points in file order, ``chunk_points`` at a time.

        ``fields`` limits what is decoded besides ``xyz`` (None: everything).
        """

    def _check_finite(self, chunk: PointChunk) -> None:
        with np.errstate(over="ignore", invalid="ignore"):  # 1e308 + 1e308 is inf: slow path
            if np.isfinite(chunk.xyz.sum()):  # fast path: no NaN/inf anywhere
                return
        ok = np.isfinite(chunk.xyz).all(axis=1)
        if not ok.all():
            bad = int(np.flatnonzero(~ok)[0])
            raise InputError(
                f"{self.info.path}: point {chunk.start + bad} has non-finite coordinates "
                f"{chunk.xyz[bad].tolist()}; every x, y, z must be a finite number"
            )


# --------------------------------------------------------------------- LAS/LAZ
def _selection(want: set[str]) -> Any:
    """The LAZ 1.4 layers to decode (formats 6-10 decode only these)."""

    sel = laspy.DecompressionSelection
    if "record" in want:
        return sel.all()
    selection = sel.XY_RETURNS_CHANNEL | sel.Z
    if "rgb" in want:
        selection |= sel.RGB
    if "intensity" in want:
        selection |= sel.INTENSITY
    if "label" in want:
        selection |= sel.CLASSIFICATION
    return selection


def _check_record_counts(path: Path) -> None:
    """Bound the header's VLR and EVLR counts by the bytes that could hold them.

    laspy reads ``number_of_vlrs`` records in a loop, even past the end of the
    file: a corrupt count of 2**32 - 1 hangs the open for hours. Every VLR
    header takes 54 bytes between the header and the point data, every EVLR
    header 60 bytes after the first EVLR's offset.
    """
    with open(path, "rb") as fh:
        raw = fh.read(255)
    if len(raw) < 227 or raw[:4] != b"LASF":
        return  # laspy names what is wrong
    size = path.stat().st_size
    hsize, start, n_vlrs = struct.unpack_from("<HII", raw, 94)
    most = max(0, start - hsize) // 54
    if n_vlrs > most:
        raise InputError(
            f"{path}: the header says {n_vlrs} VLRs but the {max(0, start - hsize)} bytes "
            f"between the header and the point data hold at most {most}; the file is corrupt"
        )
    if raw[25] >= 4 and len(raw) >= 247:
        at, n_evlrs = struct.unpack_from("<QI", raw, 235)
        most = max(0, size - at) // 60 if at else 0
        if n_evlrs > most:
            raise InputError(
                f"{path}: the header says {n_evlrs} EVLRs from byte {at} but the file's "
                f"{size} bytes hold at most {most}; the file is corrupt or truncated"
            )


def _las_records(path: Path, header: Any) -> int:
    """Point records an uncompressed LAS file holds, from its size and layout.

    The point data runs from ``offset_to_point_data`` to the first EVLR (LAS 1.4)
    or internal waveform data (LAS 1.3+), else to the end of the file; a
    partial record at the end is not counted.

    Raises
    ------
    InputError
        Truncated files (fewer records than the header says) and EVLR or
        waveform offsets that point inside the header's point data.
    """
    size = path.stat().st_size
    start = int(header.offset_to_point_data)
    psize = int(header.point_format.size)
    need = start + int(header.point_count) * psize
    end = size
    for name, what in (
        ("start_of_first_evlr", "EVLRs"),
        ("start_of_waveform_data_packet_record", "waveform data"),
    ):
        at = int(getattr(header, name, 0) or 0)
        if name == "start_of_first_evlr" and not int(getattr(header, "number_of_evlrs", 0) or 0):
            continue
        if name == "start_of_waveform_data_packet_record" and not (
            int(header.global_encoding.value) & 0b10  # internal waveform data
        ):
            continue
        if at <= 0 or at > size:
            continue  # a bad offset laspy already handled or ignores
        if at < need:
            raise InputError(
                f"{path}: its {what} start at byte {at}, inside the header's "
                f"{header.point_count} points (bytes {start}..{need}); the file is corrupt"
            )
        end = min(end, at)
    if size < need:
        raise InputError(
            f"{path}: truncated LAS file: {size} bytes but the header's "
            f"{header.point_count} points need {need} bytes"
        )
    return (end - start) // psize


def _check_chunk_table(path: Path, header: Any) -> None:
    """Refuse a LAZ chunk table whose offset or chunk count cannot be right.

    lazrs (and so laspy) allocates the table before reading it: a corrupt
    count of 2**32 chunks aborts the whole process on a failed allocation, so
    the count is bounded here first (every chunk starts with one raw point).
    A table offset of -1 (a streamed file without a table) is left to the reader.
    """
    start = int(header.offset_to_point_data)
    size = path.stat().st_size
    with open(path, "rb") as fh:
        fh.seek(start)
        raw = fh.read(8)
        if len(raw) < 8:
            raise InputError(
                f"{path}: truncated LAZ file: {size} bytes end inside the point data's "
                f"chunk table offset at byte {start}"
            )
        at = int.from_bytes(raw, "little", signed=True)
        if at == -1:
            return
        if not start + 8 <= at <= size - 8:
            raise InputError(
                f"{path}: its LAZ chunk table offset {at} lies outside the point data "
                f"(bytes {start + 8}..{size - 8}); the file is corrupt or truncated"
            )
        fh.seek(at)
        version, n_chunks = struct.unpack("<II", fh.read(8))
    most = max(1, (at - start - 8) // max(int(header.point_format.size), 1))
    if version != 0 or not 1 <= n_chunks <= most:
        raise InputError(
            f"{path}: its LAZ chunk table (version {version}, {n_chunks} chunks) is corrupt; "
            f"valid is version 0 with 1..{most} chunks for {at - start - 8} bytes of points"
        )


def _laz_records(path: Path, header: Any) -> tuple[int | None, bool]:
    """(point records a LAZ file holds, exact?) from its chunk table; None: unknown.

    Every chunk of a fixed-size table but the last holds the VLR's chunk size;
    a variable-size table lists each chunk's count. The last chunk's count is
    read from the chunk itself for the layered LAS 1.4 formats (6-10), or, for
    the point-wise formats (0-5), found by re-encoding its first points with
    lazrs until the size matches the chunk's (see :func:`_pointwise_chunk_points`).
    Without an exact count, the lower bound a chunk table gives is returned.
    """

    vlr = next(
        (v for v in header.vlrs if getattr(v, "record_id", None) == 22204),
        None,
    )
    if vlr is None:
        return None, False
    try:
        lv = lazrs.LazVlr(vlr.record_data)
    except Exception as exc:
        raise InputError(
            f"{path}: its LAZ VLR cannot be parsed ({exc}); the file is corrupt"
        ) from exc
    _check_chunk_table(path, header)
    try:
        with open(path, "rb") as fh:
            fh.seek(int(header.offset_to_point_data))
            table = [(int(n), int(b)) for n, b in lazrs.read_chunk_table(fh, lv)]
    except Exception:
        return None, False  # no or unreadable chunk table: the read reports corruption
    if not table:
        return None, False
    if lv.uses_variable_size_chunks():
        return sum(n for n, _ in table), True
    cs = int(lv.chunk_size())
    full = (len(table) - 1) * cs  # points before the last chunk
    count = int(header.point_count)
    if count > full + cs:
        return None, False  # fewer chunks than the header needs: the read fails, named
    last_at = int(header.offset_to_point_data) + 8 + sum(b for _, b in table[:-1])
    last_bytes = table[-1][1]
    psize = int(header.point_format.size)
    last_n: int | None
    if int(header.point_format.id) >= 6:  # layered: raw first point, then u32 chunk count
        with open(path, "rb") as fh:
            fh.seek(last_at + psize)
            raw = fh.read(4)
        last_n = int.from_bytes(raw, "little") if len(raw) == 4 else None
        if last_n is not None and not 1 <= last_n <= cs:
            last_n = None
    else:
        with open(path, "rb") as fh:
            fh.seek(last_at)
            chunk = fh.read(last_bytes)
        guess = count - full if count > full else 1
        last_n = _pointwise_chunk_points(chunk, last_bytes, vlr.record_data, psize, cs, guess)
    if last_n is None:
        return (full + 1, False) if count <= full else (None, False)
    return full + last_n, True


def _pointwise_chunk_points(
    chunk: bytes, nbytes: int, vlr_data: bytes, psize: int, cs: int, guess: int
) -> int | None:
    """Points in a point-wise (formats 0-5) LAZ chunk of ``nbytes`` bytes, or None.

    The format does not store the count of a chunk; but LAZ encoding is
    deterministic, so the first ``m`` points decoded from the chunk and encoded
    again with lazrs take exactly ``nbytes`` bytes when ``m`` is the count. The
    header's ``guess`` is tried first (one decode and encode, a few ms for a
    50 000 point chunk), then a bisection over ``m``. None when no ``m`` matches
    (a chunk written by an encoder whose bytes lazrs does not reproduce).
    """

    if len(chunk) != nbytes or cs > 1_000_000:  # a corrupt chunk size: no search
        return None
    lv = lazrs.LazVlr(vlr_data)
    blob = (8 + nbytes).to_bytes(8, "little") + chunk + bytes(65536)
    cache: dict[int, int] = {}

    def size(m: int) -> int:
        """Encoded bytes of the chunk's first m points (a huge value if undecodable)."""
        if m not in cache:
            out = np.zeros(m * psize, np.uint8)
            try:
                lazrs.decompress_points(blob, vlr_data, out, False)
                comp = bytes(lazrs.compress_points(lv, out.tobytes(), False))
                cache[m] = int.from_bytes(comp[:8], "little") - 8
            except Exception:
                cache[m] = 1 << 62
        return cache[m]

    guess = min(max(guess, 1), cs)
    if size(guess) == nbytes:
        return guess
    lo, hi = (guess + 1, cs) if size(guess) < nbytes else (1, guess - 1)
    while lo < hi:  # smallest m with size(m) >= nbytes (size grows with m)
        mid = (lo + hi) // 2
        if size(mid) < nbytes:
            lo = mid + 1
        else:
            hi = mid
    for m in range(max(1, lo - 3), min(cs, lo + 3) + 1):
        if size(m) == nbytes:
            return m
    return None


class LasSource(Source):
    """A LAS or LAZ file, streamed with laspy (lazrs for LAZ).

    Parameters
    ----------
    path : Path
        The file.
    extra_points : {"error", "header"}
        What to do when the file holds more point records than its header's
        count: ``"error"`` (default) raises :class:`InputError` at open;
        ``"header"`` reads the header's count and records the number of records
        left unread in ``info.extra["ignored_points"]`` (with
        ``info.extra["ignored_points_exact"]`` False when it is a lower bound),
        so the job report can warn about them.
    """

    def __init__(self, path: Path, *, extra_points: str = "error") -> None:

        _check_record_counts(path)
        try:
            with laspy.open(path) as reader:
                header = reader.header
                evlrs = reader.evlrs  # read with the header: CRS records may live there
        except Exception as exc:  # laspy raises several types for corrupt headers
            raise InputError(f"{path}: not a readable LAS/LAZ file ({exc})") from exc
        if evlrs:
            header.evlrs = evlrs
        dims = tuple(header.point_format.dimension_names)
        crs_wkt = None
        records = list(header.vlrs) + list(getattr(header, "evlrs", None) or [])
        if any(getattr(v, "record_id", None) in (2112, 34735) for v in records):
            try:
                crs = header.parse_crs()  # WKT or GeoTIFF keys, in VLRs or EVLRs
            except Exception as exc:
                raise InputError(f"{path}: its CRS records cannot be parsed ({exc})") from exc
            if crs is not None:
                crs_wkt = crs.to_wkt()
        info = SourceInfo(
            path=path,
            kind="las",
            count=int(header.point_count),
            mins=np.asarray(header.mins, dtype=np.float64),
            maxs=np.asarray(header.maxs, dtype=np.float64),
            has_rgb="red" in dims,
            has_intensity="intensity" in dims,
            has_label="classification" in dims,
            scales=np.asarray(header.scales, dtype=np.float64),
            offsets=np.asarray(header.offsets, dtype=np.float64),
            point_format=int(header.point_format.id),
            version=str(header.version),
            crs_wkt=crs_wkt,
            dimensions=dims,
        )
        super().__init__(info)
        if info.count == 0:
            raise InputError(f"{path}: the LAS header says 0 points; an input needs at least one")
        for name, vals in (("scale", info.scales), ("offset", info.offsets)):
            bad = ~np.isfinite(vals) | ((vals == 0) if name == "scale" else False)
            if bad.any():
                i = int(np.flatnonzero(bad)[0])
                raise InputError(
                    f"{path}: the header's {'xyz'[i]} {name} is {float(vals[i]):g}; "
                    f"valid is a finite{' non-zero' if name == 'scale' else ''} number"
                )
        with np.errstate(over="ignore"):  # the int32 frame's edge
            reach = np.abs(info.scales) * 2.0**31 + np.abs(info.offsets)
        if not np.isfinite(reach).all():
            i = int(np.flatnonzero(~np.isfinite(reach))[0])
            raise InputError(
                f"{path}: the header's {'xyz'[i]} scale {float(info.scales[i]):g} and offset "
                f"{float(info.offsets[i]):g} put coordinates beyond the float64 range; valid "
                "are a scale and offset whose int32 frame stays finite"
            )
        if extra_points not in EXTRA_POINTS:
            raise ConfigError(
                f"[ingest] extra_points = {extra_points!r} is not valid; valid: "
                + ", ".join(repr(v) for v in EXTRA_POINTS)
            )
        if header.are_points_compressed:
            held, exact = _laz_records(path, header)
        else:
            held, exact = _las_records(path, header), True
        if held is not None and held > header.point_count:
            extra = held - header.point_count
            amount = f"{extra}" if exact else f"at least {extra}"
            if extra_points == "error":
                raise InputError(
                    f"{path}: holds {amount} more point records than its header's count "
                    f"{header.point_count} ({'' if exact else 'at least '}{held} records); "
                    "the header is wrong - rewrite the file (e.g. with laspy or PDAL), or set "
                    '[ingest] extra_points = "header" to read only the header\'s '
                    f"{header.point_count} points"
                )
            info.extra["ignored_points"] = int(extra)
            info.extra["ignored_points_exact"] = bool(exact)

    def _records(
        self, selection: Any, chunk_points: int, first: int = 0, stop: int | None = None
    ) -> Iterator[tuple[int, Any]]:
        """(start, laspy records) in file order, of records ``first:stop`` (default: all);
        read errors and short files named."""

        whole = first == 0 and stop is None
        end = int(self.info.count or 0) if stop is None else int(stop)
        start = int(first)
        try:
            with laspy.open(self.info.path, decompression_selection=selection) as reader:
                if start:
                    reader.seek(start)
                while start < end or whole:
                    want = chunk_points if whole else min(chunk_points, end - start)
                    pts = reader.read_points(want)
                    if len(pts) == 0:
                        break
                    yield start, pts
                    start += len(pts)
        except InputError:
            raise
        except BaseException as exc:
            if not isinstance(exc, Exception) and type(exc).__name__ != "PanicException":
                raise  # KeyboardInterrupt, SystemExit, GeneratorExit; a lazrs panic is not
            raise InputError(
                f"{self.info.path}: failed reading points after point {start} ({exc}); "
                "the file is corrupt or truncated"
            ) from exc
        if start != (self.info.count if whole else end):
            raise InputError(
                f"{self.info.path}: read {start} points but the header says {self.info.count}; "
                "the file is truncated or its header is wrong"
            )

    def read_into(
        self,
        out: dict[str, np.ndarray],
        at: int,
        chunk_points: int,
        *,
        source_index: int,
        on_chunk: Callable[[slice], None] | None = None,
    ) -> tuple[int, np.ndarray, np.ndarray]:
        """Stream the file straight into preallocated arrays at row ``at``.

        ``out`` holds some of ``xyz`` (n, 3) float64, ``rgb`` (n, 3) uint16,
        ``intensity``, ``label``, ``source`` and ``index``; only those layers are
        decoded. ``on_chunk(rows)`` is called after each chunk is filled (while
        it is in cache). Returns (points read, mins, maxs); the bounds come
        from the raw integer coordinates.
        """
        selection = _selection(set(out))
        sc, of = np.asarray(self.info.scales), np.asarray(self.info.offsets)
        lo = np.full(3, np.inf)
        hi = np.full(3, -np.inf)
        n_read = 0
        for start, pts in self._records(selection, chunk_points):
            n = len(pts)
            if at + start + n > out["xyz"].shape[0]:
                raise InputError(
                    f"{self.info.path}: holds more points than its header says "
                    f"({self.info.count}); rewrite the file (e.g. with laspy or PDAL)"
                )
            sl = slice(at + start, at + start + n)
            for j, dim in enumerate(("X", "Y", "Z")):
                raw = np.asarray(pts[dim])
                col = out["xyz"][sl, j]
                np.multiply(raw, sc[j], out=col)
                col += of[j]
                a, b = float(raw.min()) * sc[j] + of[j], float(raw.max()) * sc[j] + of[j]
                lo[j] = min(lo[j], a, b)
                hi[j] = max(hi[j], a, b)
            if "rgb" in out:
                if self.info.has_rgb:
                    for j, dim in enumerate(("red", "green", "blue")):
                        out["rgb"][sl, j] = pts[dim]
                else:
                    out["rgb"][sl] = 0
            if "intensity" in out:
                out["intensity"][sl] = pts["intensity"] if self.info.has_intensity else 0
            if "label" in out:
                out["label"][sl] = pts["classification"] if self.info.has_label else -1
            if "source" in out:
                out["source"][sl] = source_index
            if "index" in out:
                out["index"][sl] = np.arange(start, start + n)
            if on_chunk is not None:
                on_chunk(sl)
            n_read = start + n
        return n_read, lo, hi

    def header(self) -> Any:
        """The file's LAS header (with its EVLRs)."""

        with laspy.open(self.info.path) as reader:
            header = reader.header
            if reader.evlrs:
                header.evlrs = reader.evlrs
            return header

    def chunks(
        self,
        chunk_points: int,
        fields: tuple[str, ...] | None = None,
        *,
        first: int = 0,
        stop: int | None = None,
    ) -> Iterator[PointChunk]:
        """The points in chunks of ``chunk_points``; only records ``first:stop`` when
        given (a LAZ file is entered at its compressed chunk: ``laspy`` seeks)."""
        want = set(fields) if fields is not None else {"rgb", "intensity", "label", "record"}
        for start, pts in self._records(_selection(want), chunk_points, first, stop):
            n = len(pts)
            xyz = np.empty((n, 3), dtype=np.float64)  # scaled integers: always finite
            xyz[:, 0] = pts.x
            xyz[:, 1] = pts.y
            xyz[:, 2] = pts.z
            rgb = None
            if self.info.has_rgb and "rgb" in want:
                rgb = np.stack(
                    [np.asarray(pts.red), np.asarray(pts.green), np.asarray(pts.blue)], axis=1
                ).astype(np.uint16, copy=False)
            inten = None
            if self.info.has_intensity and "intensity" in want:
                inten = np.asarray(pts.intensity, dtype=np.uint16)
            lab = None
            if self.info.has_label and "label" in want:
                lab = np.asarray(pts.classification, dtype=np.int32)
            # the record: every dimension when asked for, else X/Y/Z (and the decoded
            # layers) for cheap integer bounds
            yield PointChunk(start, xyz, rgb, inten, lab, record=pts)


# ----------------------------------------------------------------------- ASCII
# the bytes numpy's text parser takes as white space, plus the export's delimiters
_WS = b" \t\n\r\v\f"
_SPLIT = re.compile(r"[ \t\n\r\v\f,;]+")
_BOM = b"\xef\xbb\xbf"
_COMMENT = (b"#", b"//", b"%")


def _looks_numeric(tok: str) -> bool:
    """True when ``tok`` is one number as the block parser (``np.fromstring``) reads it."""
    try:
        vals = np.fromstring(tok, dtype=np.float64, sep=" ")
    except ValueError:
        return False
    return vals.size == 1 and not _SPLIT.search(tok)


def _tokens(line: str) -> list[str]:
    return [t for t in _SPLIT.split(line) if t]


def _bare_cr(text: bytes) -> int:
    """Index of the first carriage return not followed by a line feed, or -1.

    A CR at the very end (a CRLF file whose last LF is missing) is allowed.
    """
    body = text[:-1] if text.endswith(b"\r") else text
    if b"\r" not in body or body.count(b"\r") == body.count(b"\r\n"):
        return -1
    i = body.find(b"\r")
    while body[i + 1 : i + 2] == b"\n":
        i = body.find(b"\r", i + 1)
    return i


def _tokens_per_line(buf: np.ndarray) -> np.ndarray:
    """Count of white-space separated tokens on each line of a byte buffer.

    ``buf`` is uint8 text whose delimiters are already spaces and that ends
    with a line feed. Runs of white space count as one separator, so blank
    lines count 0. Vectorised (a few passes over the bytes), about a tenth of
    the cost of ``np.fromstring`` on the same block.
    """
    sep = np.subtract(buf, 9, dtype=np.uint8) <= 4  # \t \n \v \f \r
    sep |= buf == 32
    ends = np.flatnonzero(sep[1:] > sep[:-1])  # last byte of every token
    newlines = np.flatnonzero(buf == 10)
    return np.diff(np.searchsorted(ends, newlines), prepend=0)


class AsciiSource(Source):
    """ASCII export (RiSCAN PRO style) or Oakland ``.xyz_label_conf``.

    Lines end with LF or CRLF (a lone CR is an error: a classic Mac file would
    read as one line). Before the first data line, blank lines, comment lines
    (``#``, ``//``, ``%``) and rows of column names (no token a number) are
    skipped; a row mixing names and numbers there is an error. Every data line
    must have the file's column count; the error names the line.
    """

    BLOCK_BYTES = 32 * 1024 * 1024

    def __init__(
        self,
        path: Path,
        *,
        columns: tuple[str, ...] | None = None,
        scale: float = 0.001,
        oakland: bool = False,
    ) -> None:
        if path.stat().st_size == 0:
            raise InputError(f"{path}: the file is empty; an input needs at least one point")
        header_cols: tuple[str, ...] | None = None
        first_data: str | None = None
        skip_lines = 0
        with open(path, "rb") as fh:
            self._bom = fh.read(3) == _BOM
            if not self._bom:
                fh.seek(0)
            for raw in fh:
                if _bare_cr(raw.rstrip(b"\n")) >= 0:
                    raise InputError(
                        f"{path}: line {skip_lines + 1} holds a carriage return that does not "
                        "end the line (classic Mac line ends?); valid line ends are LF or CRLF"
                    )
                line = raw.strip(_WS).decode("utf-8", "replace")
                if not line:
                    skip_lines += 1
                    continue
                if line.startswith(("#", "//", "%")):
                    body = line.lstrip("#/% ").strip()
                    toks = _tokens(body)
                    if toks and all(t.lower() in _HEADER_ALIASES for t in toks):
                        header_cols = tuple(_HEADER_ALIASES[t.lower()] for t in toks)
                    skip_lines += 1
                    continue
                toks = _tokens(line)
                numeric = [_looks_numeric(t) for t in toks]
                if not any(numeric):
                    # a bare header row of names
                    names = [t.lower() for t in toks]
                    header_cols = tuple(_HEADER_ALIASES.get(t, "skip") for t in names)
                    skip_lines += 1
                    continue
                if not all(numeric):
                    bad = toks[numeric.index(False)]
                    raise InputError(
                        f"{path}: line {skip_lines + 1} {line[:80]!r} mixes numbers and "
                        f"text ({bad[:20]!r}); the first data line must be numbers only, "
                        "a header row names only"
                    )
                first_data = line
                break
        if first_data is None:
            raise InputError(f"{path}: no data lines found (only comments or blank lines)")
        ncols = len(_tokens(first_data))
        if oakland:
            cols: tuple[str, ...] = ("x", "y", "z", "label", "skip")
            if ncols != 5:
                raise InputError(
                    f"{path}: Oakland .xyz_label_conf lines have 5 columns "
                    f"(x y z label confidence), found {ncols}: {first_data[:80]!r}"
                )
        elif columns is not None:
            cols = tuple(columns)
        elif header_cols is not None and len(header_cols) == ncols:
            cols = header_cols
        elif ncols in _ASCII_BY_COUNT:
            cols = _ASCII_BY_COUNT[ncols]
        else:
            raise InputError(
                f"{path}: cannot infer the meaning of {ncols} columns "
                f"(line {first_data[:80]!r}); known counts are {sorted(_ASCII_BY_COUNT)} "
                "(x y z [r g b] [intensity] [label]) - set [ingest] ascii_columns"
            )
        if len(cols) != ncols:
            raise InputError(
                f"{path}: ascii_columns names {len(cols)} columns but lines have {ncols}"
            )
        if not {"x", "y", "z"} <= set(cols):
            raise InputError(f"{path}: columns {cols} lack one of x, y, z")
        self.columns = cols
        self.ncols = ncols
        self.skip_lines = skip_lines
        rgb = all(c in cols for c in ("r", "g", "b"))
        info = SourceInfo(
            path=path,
            kind="oakland" if oakland else "ascii",
            count=None,
            mins=None,
            maxs=None,
            has_rgb=rgb,
            has_intensity="intensity" in cols,
            has_label="label" in cols,
            scales=np.full(3, float(scale)),
            offsets=np.zeros(3),
            columns=cols,
            dimensions=tuple(c for c in cols if c != "skip"),
        )
        super().__init__(info)

    def _parse(self, text: bytes, line0: int) -> np.ndarray:
        """Parse a run of whole lines into an (n, ncols) float64 array.

        ``line0`` is the number of lines before ``text`` in the file. Every
        line's token count is checked (vectorised) before the block parse, so
        a short and a long line cannot cancel out and shift the points between
        them.
        """
        if b"#" in text or b"//" in text or b"%" in text:
            # blank comment lines out (not drop them) so line numbers stay right
            lines = [
                b"" if ln.lstrip(_WS).startswith(_COMMENT) else ln for ln in text.split(b"\n")
            ]
            text = b"\n".join(lines)
        cr = _bare_cr(text)
        if cr >= 0:
            at = line0 + text.count(b"\n", 0, cr) + 1
            raise InputError(
                f"{self.info.path}: line {at} holds a "
                "carriage return that does not end the line (classic Mac line ends?); "
                "valid line ends are LF or CRLF"
            )
        if not text.endswith(b"\n"):
            text += b"\n"
        t = text.replace(b",", b" ").replace(b";", b" ").replace(b"\t", b" ")
        per_line = _tokens_per_line(np.frombuffer(t, dtype=np.uint8))
        wrong = np.flatnonzero((per_line != 0) & (per_line != self.ncols))
        if wrong.size:
            i = int(wrong[0])
            raise InputError(
                f"{self.info.path}: line {line0 + i + 1} {self._line(text, i)!r} does not "
                f"have {self.ncols} numeric columns ({' '.join(self.columns)}): it has "
                f"{int(per_line[i])} values"
            )
        n_lines = int(np.count_nonzero(per_line))
        if n_lines == 0:  # only comments: np.fromstring of white space alone gives [-1.0]
            return np.empty((0, self.ncols))
        try:
            vals = np.fromstring(t.decode("ascii", "replace"), dtype=np.float64, sep=" ")
        except ValueError:
            self._locate_bad_line(t, line0)
            raise  # pragma: no cover - _locate_bad_line always raises
        if vals.size != n_lines * self.ncols:
            self._locate_bad_line(t, line0)
        return vals.reshape(-1, self.ncols)

    @staticmethod
    def _line(text: bytes, i: int) -> str:
        """Line ``i`` (0-based) of ``text``, stripped and cut to 80 characters."""
        at = 0
        for _ in range(i):
            at = text.index(b"\n", at) + 1
        end = text.find(b"\n", at)
        return text[at : end if end >= 0 else None].strip(_WS).decode("utf-8", "replace")[:80]

    def _locate_bad_line(self, text: bytes, line0: int) -> None:
        for i, ln in enumerate(text.split(b"\n")):
            s = ln.strip(_WS).decode("utf-8", "replace")
            if not s:
                continue
            toks = _tokens(s)
            if len(toks) != self.ncols or not all(_looks_numeric(t) for t in toks):
                raise InputError(
                    f"{self.info.path}: line {line0 + i + 1} {s[:80]!r} does not have "
                    f"{self.ncols} numeric columns ({' '.join(self.columns)})"
                )
        raise InputError(f"{self.info.path}: unparsable data after line {line0}")

    def raw_chunks(self, chunk_points: int) -> Iterator[tuple[int, np.ndarray]]:
        """(start, (n, ncols) float64 columns as written), in file order."""
        start = 0
        line_no = 0
        pending: list[np.ndarray] = []
        pending_n = 0
        with open(self.info.path, "rb") as fh:
            if self._bom:
                fh.read(len(_BOM))
            for _ in range(self.skip_lines):
                fh.readline()
                line_no += 1
            carry = b""
            while True:
                block = fh.read(self.BLOCK_BYTES)
                if not block:
                    text, carry = carry, b""
                else:
                    buf = carry + block
                    cut = buf.rfind(b"\n")
                    if cut < 0:
                        carry = buf
                        continue
                    text, carry = buf[: cut + 1], buf[cut + 1 :]
                if text.strip():
                    arr = self._parse(text, line_no)
                    pending.append(arr)
                    pending_n += arr.shape[0]
                    while pending_n >= chunk_points:
                        allp = np.concatenate(pending) if len(pending) > 1 else pending[0]
                        yield start, allp[:chunk_points]
                        start += chunk_points
                        rest = allp[chunk_points:]
                        pending, pending_n = ([rest], rest.shape[0]) if rest.size else ([], 0)
                line_no += text.count(b"\n")
                if not block:
                    break
        if pending_n:
            allp = np.concatenate(pending) if len(pending) > 1 else pending[0]
            yield start, allp
            start += pending_n
        if start == 0:
            raise InputError(f"{self.info.path}: no points found")

    def column(self, a: np.ndarray, name: str) -> np.ndarray:
        return a[:, self.columns.index(name)]

    def calibrate(self, chunk_points: int = 1_000_000) -> dict[str, Any]:
        """Decide the file's RGB and intensity scaling with a full pass (if not set)."""
        if "scaling" not in self.info.extra:
            stats = AsciiStats()
            for _, a in self.raw_chunks(chunk_points):
                stats.update(self, a)
            self.set_scaling(stats.scaling(self))
        return dict(self.info.extra["scaling"])

    def set_scaling(self, scaling: dict[str, Any]) -> None:
        self.info.extra["scaling"] = dict(scaling)

    def convert(self, start: int, a: np.ndarray) -> PointChunk:
        """Raw columns -> a PointChunk, with the file's scaling (see :class:`AsciiStats`)."""
        sc = self.info.extra.get("scaling")
        if sc is None:
            raise InputError(f"{self.info.path}: internal: scaling not decided before reading")
        xyz = np.ascontiguousarray(a[:, [self.columns.index(c) for c in ("x", "y", "z")]])
        rgb = None
        if self.info.has_rgb:
            cols = a[:, [self.columns.index(c) for c in ("r", "g", "b")]]
            rgb = np.round(cols * float(sc["rgb_factor"])).astype(np.uint16)
        inten = None
        if self.info.has_intensity:
            lo, hi = float(sc["intensity_lo"]), float(sc["intensity_hi"])
            v = self.column(a, "intensity")
            if sc["intensity_map"] == "linear":
                v = (v - lo) / max(hi - lo, 1e-300) * 65535.0
            inten = np.round(np.clip(v, 0, 65535)).astype(np.uint16)
        lab = None
        if self.info.has_label:
            lv = self.column(a, "label")
            if not np.all(np.isfinite(lv)) or np.any(lv != np.round(lv)):
                bad = int(np.flatnonzero(~np.isfinite(lv) | (lv != np.round(lv)))[0])
                raise InputError(
                    f"{self.info.path}: label of point {start + bad} is {float(lv[bad]):g}; "
                    "labels must be integers"
                )
            lab = lv.astype(np.int32)
        chunk = PointChunk(start, xyz, rgb, inten, lab)
        self._check_finite(chunk)
        return chunk

    def chunks(
        self, chunk_points: int, fields: tuple[str, ...] | None = None
    ) -> Iterator[PointChunk]:
        self.calibrate(chunk_points)
        for start, a in self.raw_chunks(chunk_points):
            yield self.convert(start, a)


class AsciiStats:
    """Running ranges of an ASCII file's RGB and intensity columns.

    The scaling is decided once per file, never per chunk: RGB columns whose
    maximum is at most 255 are 8-bit and scaled by 257 to the LAS 16-bit
    convention, otherwise taken as 16-bit; RGB outside 0..65535 is an error.
    Intensities that are integers in 0..65535 are kept; any other range (for
    example RiSCAN PRO reflectance in dB, which is negative) is mapped linearly
    from the file's [min, max] onto 0..65535.
    """

    def __init__(self) -> None:
        self.rgb_min = np.inf
        self.rgb_max = -np.inf
        self.i_min = np.inf
        self.i_max = -np.inf
        self.i_integral = True
        self.first_bad: str | None = None

    def update(self, src: AsciiSource, a: np.ndarray) -> None:
        if a.shape[0] == 0:
            return
        if src.info.has_rgb:
            cols = a[:, [src.columns.index(c) for c in ("r", "g", "b")]]
            if not np.all(np.isfinite(cols)):
                raise InputError(f"{src.info.path}: RGB values must be finite numbers")
            self.rgb_min = min(self.rgb_min, float(cols.min()))
            self.rgb_max = max(self.rgb_max, float(cols.max()))
        if src.info.has_intensity:
            v = src.column(a, "intensity")
            if not np.all(np.isfinite(v)):
                raise InputError(f"{src.info.path}: intensity values must be finite numbers")
            self.i_min = min(self.i_min, float(v.min()))
            self.i_max = max(self.i_max, float(v.max()))
            self.i_integral = self.i_integral and bool(np.all(v == np.round(v)))

    def scaling(self, src: AsciiSource) -> dict[str, Any]:
        if src.info.has_rgb and (self.rgb_min < 0 or self.rgb_max > 65535):
            raise InputError(
                f"{src.info.path}: RGB values span {self.rgb_min:g}..{self.rgb_max:g}; "
                "valid are 0..255 (8-bit) or 0..65535 (16-bit)"
            )
        rgb_factor = 257.0 if (not src.info.has_rgb or self.rgb_max <= 255) else 1.0
        keep = self.i_integral and self.i_min >= 0 and self.i_max <= 65535
        return {
            "rgb_factor": rgb_factor,
            "intensity_map": "identity" if (keep or not src.info.has_intensity) else "linear",
            "intensity_lo": float(self.i_min) if np.isfinite(self.i_min) else 0.0,
            "intensity_hi": float(self.i_max) if np.isfinite(self.i_max) else 0.0,
        }


def open_source(
    path: str | os.PathLike[str],
    *,
    ascii_columns: tuple[str, ...] | None = None,
    ascii_scale: float = 0.001,
    extra_points: str = "error",
) -> Source:
    """Open an input file, checking it before any point is read.

    Parameters
    ----------
    path : path
        The input.
    ascii_columns : tuple of str, optional
        Column names of an ASCII export (see :data:`ASCII_FIELDS`); inferred when
        None.
    ascii_scale : float
        Coordinate resolution of ASCII points in the output's LAS frame.
    extra_points : {"error", "header"}
        A LAS/LAZ file holding more point records than its header's count is an
        error (``"error"``), or is read to the header's count with the number
        of records left out in ``info.extra["ignored_points"]`` (``"header"``);
        see :class:`LasSource`.

    Raises
    ------
    InputError
        Missing, empty, truncated or unrecognised files, with the path and the
        reason.
    """
    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: input file does not exist")
    if not p.is_file():
        raise InputError(f"{p}: input is not a regular file")
    if p.stat().st_size == 0:
        raise InputError(f"{p}: the file is empty; an input needs at least one point")
    suffix = p.suffix.lower()
    if suffix in LAS_SUFFIXES:
        return LasSource(p, extra_points=extra_points)
    if p.name.endswith(".xyz_label_conf"):
        return AsciiSource(p, scale=ascii_scale, oakland=True)
    if suffix in {".txt", ".xyz", ".asc", ".csv", ".pts", ".ascii"}:
        return AsciiSource(p, columns=ascii_columns, scale=ascii_scale)
    with open(p, "rb") as fh:
        magic = fh.read(4)
    if magic == b"LASF":
        return LasSource(p, extra_points=extra_points)
    raise InputError(
        f"{p}: unknown input format {suffix!r}; valid: .las, .laz, .xyz_label_conf (Oakland) "
        "or an ASCII export (.txt, .xyz, .asc, .csv, .pts)"
    )
