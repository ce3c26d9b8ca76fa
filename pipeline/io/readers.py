"""Streaming readers of registered scans: LAS/LAZ 1.2-1.4, ASCII exports, Oakland.

Every reader yields :class:`PointChunk` objects of at most ``chunk_points`` points,
in file order, so a 50 M point file is never loaded whole. Each source reports a
:class:`SourceInfo` (count, bounds, fields, scales/offsets, CRS and VLRs) before
any point is read, as PDAL stages check their inputs before work.

Formats
-------
* LAS/LAZ (laspy + lazrs): xyz, RGB and intensity when the point format has
  them, classification as the ground-truth label.
* ASCII (the RiSCAN PRO export the thesis used, thesis 2.2): one point per line,
  ``x y z [r g b] [intensity] [label]`` separated by white space, commas or
  semicolons; ``#`` and ``//`` lines are comments; a first row of column names
  is read as the header. Columns are inferred from the count unless given.
* Oakland 3-D (``.xyz_label_conf``): ``x y z label confidence`` with ``#``
  header lines; the label is the fine Oakland code.
"""

from __future__ import annotations

import os
import re
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError

__all__ = [
    "ASCII_FIELDS",
    "PointChunk",
    "Source",
    "SourceInfo",
    "open_source",
]

ASCII_FIELDS = frozenset({"x", "y", "z", "r", "g", "b", "intensity", "label", "skip"})
LAS_SUFFIXES = {".las", ".laz"}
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
        }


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
    import laspy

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


class LasSource(Source):
    def __init__(self, path: Path) -> None:
        import laspy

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
        size = path.stat().st_size
        need = header.offset_to_point_data
        if path.suffix.lower() == ".las":
            need += header.point_count * header.point_format.size
            if size < need:
                raise InputError(
                    f"{path}: truncated LAS file: {size} bytes but the header's "
                    f"{header.point_count} points need {need} bytes"
                )

    def _records(self, selection: Any, chunk_points: int) -> Iterator[tuple[int, Any]]:
        """(start, laspy records) in file order; read errors and short files named."""
        import laspy

        start = 0
        try:
            with laspy.open(self.info.path, decompression_selection=selection) as reader:
                for pts in reader.chunk_iterator(chunk_points):
                    if len(pts) == 0:
                        break
                    yield start, pts
                    start += len(pts)
        except InputError:
            raise
        except Exception as exc:
            raise InputError(
                f"{self.info.path}: failed reading points after point {start} ({exc}); "
                "the file is corrupt or truncated"
            ) from exc
        if start != self.info.count:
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
        import laspy

        with laspy.open(self.info.path) as reader:
            header = reader.header
            if reader.evlrs:
                header.evlrs = reader.evlrs
            return header

    def chunks(
        self, chunk_points: int, fields: tuple[str, ...] | None = None
    ) -> Iterator[PointChunk]:
        want = set(fields) if fields is not None else {"rgb", "intensity", "label", "record"}
        for start, pts in self._records(_selection(want), chunk_points):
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
_SPLIT = re.compile(r"[\s,;]+")


def _looks_numeric(tok: str) -> bool:
    try:
        float(tok)
    except ValueError:
        return False
    return True


class AsciiSource(Source):
    """ASCII export (RiSCAN PRO style) or Oakland ``.xyz_label_conf``."""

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
            for raw in fh:
                line = raw.decode("utf-8", "replace").strip()
                if not line:
                    skip_lines += 1
                    continue
                if line.startswith(("#", "//", "%")):
                    body = line.lstrip("#/% ").strip()
                    toks = [t for t in _SPLIT.split(body) if t]
                    if toks and all(t.lower() in _HEADER_ALIASES for t in toks):
                        header_cols = tuple(_HEADER_ALIASES[t.lower()] for t in toks)
                    skip_lines += 1
                    continue
                toks = [t for t in _SPLIT.split(line) if t]
                if toks and not all(_looks_numeric(t) for t in toks):
                    # a bare header row of names
                    names = [t.lower() for t in toks]
                    header_cols = tuple(_HEADER_ALIASES.get(t, "skip") for t in names)
                    skip_lines += 1
                    continue
                first_data = line
                break
        if first_data is None:
            raise InputError(f"{path}: no data lines found (only comments or blank lines)")
        ncols = len([t for t in _SPLIT.split(first_data) if t])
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
        """Parse a run of whole lines into an (n, ncols) float64 array."""
        if b"#" in text or b"//" in text or b"%" in text:
            # blank comment lines out (not drop them) so line numbers stay right
            lines = [
                b"" if ln.lstrip().startswith((b"#", b"//", b"%")) else ln
                for ln in text.split(b"\n")
            ]
            text = b"\n".join(lines)
        t = text.replace(b",", b" ").replace(b";", b" ").replace(b"\t", b" ")
        n_lines = sum(1 for ln in t.split(b"\n") if ln.strip())
        try:
            vals = np.fromstring(t.decode("ascii", "replace"), dtype=np.float64, sep=" ")
        except ValueError:
            self._locate_bad_line(t, line0)
            raise  # pragma: no cover - _locate_bad_line always raises
        if vals.size != n_lines * self.ncols:
            self._locate_bad_line(t, line0)
        return vals.reshape(-1, self.ncols)

    def _locate_bad_line(self, text: bytes, line0: int) -> None:
        for i, ln in enumerate(text.split(b"\n")):
            s = ln.decode("utf-8", "replace").strip()
            if not s:
                continue
            toks = s.split()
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
) -> Source:
    """Open an input file, checking it before any point is read.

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
        return LasSource(p)
    if p.name.endswith(".xyz_label_conf"):
        return AsciiSource(p, scale=ascii_scale, oakland=True)
    if suffix in {".txt", ".xyz", ".asc", ".csv", ".pts", ".ascii"}:
        return AsciiSource(p, columns=ascii_columns, scale=ascii_scale)
    with open(p, "rb") as fh:
        magic = fh.read(4)
    if magic == b"LASF":
        return LasSource(p)
    raise InputError(
        f"{p}: unknown input format {suffix!r}; valid: .las, .laz, .xyz_label_conf (Oakland) "
        "or an ASCII export (.txt, .xyz, .asc, .csv, .pts)"
    )
