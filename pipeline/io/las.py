"""Writing LAS 1.4 / LAZ point files (laspy, lazrs): the header and the records of
``points.laz``.

The header takes the frame (scales, offsets), the VLRs and the CRS of the first
LAS input; the CRS is written once, as WKT (LAS 1.4 formats 6-10 need WKT: an
input's GeoTIFF keys are converted). The extra-bytes dimensions of the inputs
come first, then ``truth`` and the job's result dimensions. Records are filled
from the inputs' chunks (:func:`input_record`), the results set with
:func:`set_dim`, and the file written by :func:`write_las` under a temporary
name, renamed when complete.

What goes into ``points.laz`` (the results, in input order) is assembled by
:func:`pipeline.outputs.write_points`.
"""

from __future__ import annotations

import datetime as _dt
import os
from collections.abc import Iterable, Sequence
from typing import Any

import laspy
import numpy as np
from laspy.vlrs.known import WktCoordinateSystemVlr

from pipeline.errors import InputError
from pipeline.io.atomic import atomic_path
from pipeline.io.readers import PointChunk, Source

__all__ = [
    "CRS_RECORD_IDS",
    "WKT_RECORD_ID",
    "WRITER_VLRS",
    "copy_input",
    "extra_params",
    "input_record",
    "output_header",
    "set_dim",
    "write_las",
]

WKT_RECORD_ID = 2112
CRS_RECORD_IDS = {2111, 2112, 34735, 34736, 34737}  # LASF_Projection: WKT and GeoTIFF keys
WRITER_VLRS = {("laszip encoded", 22204), ("LASF_Spec", 4)}  # LAZ and extra-bytes records


def extra_params(sources: Sequence[Source]) -> dict[str, Any]:
    """Extra-bytes dimensions of every LAS input (union by name), with scales and
    offsets, as ``laspy.ExtraBytesParams`` by name.

    Raises
    ------
    InputError
        Two inputs have an extra dimension of one name but different types.
    """
    out: dict[str, Any] = {}
    for s in sources:
        if s.info.kind != "las":
            continue
        fmt = s.header().point_format  # type: ignore[attr-defined]
        for name in fmt.extra_dimension_names:
            d = fmt.dimension_by_name(name)
            base = np.dtype(d.dtype).base if np.dtype(d.dtype).subdtype else np.dtype(d.dtype)
            typ = f"{d.num_elements}{base.name}" if d.num_elements > 1 else base
            p = laspy.ExtraBytesParams(
                name=name,
                type=typ,
                description=d.description or "",
                offsets=d.offsets,
                scales=d.scales,
                no_data=d.no_data,
            )
            prev = out.get(name)
            if prev is None:
                out[name] = (p, d)
            elif (prev[1].kind, prev[1].num_bits, prev[1].num_elements) != (
                d.kind,
                d.num_bits,
                d.num_elements,
            ):
                raise InputError(
                    f"{s.info.path}: extra dimension {name!r} has another type than in an "
                    "earlier input; inputs of one job must agree on their extra dimensions"
                )
    return {k: v[0] for k, v in out.items()}


def output_header(
    sources: Sequence[Source],
    *,
    dims: Sequence[tuple[str, str]],
    truth: bool,
    crs_wkt: str | None,
    mins: Sequence[float],
    rgb: bool = False,
) -> laspy.LasHeader:
    """The LAS 1.4 header of the output (point format 7 when an input has colour or
    ``rgb`` (colour mapped from photos), else 6).

    Parameters
    ----------
    sources : sequence of Source
        The inputs; the first LAS one gives the frame, VLRs, system identifier and
        creation date.
    dims : sequence of (name, dtype)
        The job's per-point results; each but ``classification`` (a standard
        field) becomes an extra dimension unless an input has one of that name.
    truth : bool
        Add the extra dimension ``truth`` (int32: the inputs' classification).
    crs_wkt : str or None
        The job's CRS (the store's), written as WKT when no input has a WKT record.
    mins : (3,) floats
        The job's minimum corner: the offsets (floored) when no input is LAS.
    rgb : bool
        The job writes RGB (mapped from photos) even when no input has it.
    """
    las = [s for s in sources if s.info.kind == "las"]
    has_rgb = rgb or any(s.info.has_rgb for s in sources)
    hdr = laspy.LasHeader(point_format=7 if has_rgb else 6, version="1.4")
    wkt_vlr = None
    if las:
        src_hdr = las[0].header()  # type: ignore[attr-defined]
        hdr.scales = np.asarray(src_hdr.scales)
        hdr.offsets = np.asarray(src_hdr.offsets)
        for v in src_hdr.vlrs:
            uid = v.user_id.rstrip("\x00")
            if type(v).__name__ == "ExtraBytesVlr" or (uid, v.record_id) in WRITER_VLRS:
                continue  # the writer makes its own
            if uid == "LASF_Projection" and v.record_id in CRS_RECORD_IDS:
                if v.record_id == WKT_RECORD_ID and wkt_vlr is None:
                    wkt_vlr = v  # an input WKT is kept verbatim
                continue  # the CRS is written once below, as WKT (LAS 1.4, formats 6-10)
            hdr.vlrs.append(v)
        for v in src_hdr.evlrs or []:
            if getattr(v, "record_id", None) == WKT_RECORD_ID and wkt_vlr is None:
                wkt_vlr = v
        hdr.system_identifier = src_hdr.system_identifier
        date = src_hdr.creation_date
    else:
        sc = float(sources[0].info.scales[0])
        hdr.scales = np.full(3, sc)
        hdr.offsets = np.floor(np.asarray(mins, dtype=np.float64))
        date = None
    if wkt_vlr is not None:
        hdr.vlrs.append(wkt_vlr)
        hdr.global_encoding.wkt = True
    elif crs_wkt:  # GeoTIFF keys only: LAS 1.4 formats 6-10 need WKT
        # pyproj takes ~90 ms to import (python -X importtime -c "import pyproj") and is
        # needed only here, for inputs whose CRS is GeoTIFF keys alone; the ingest
        # imports it likewise only when an input has a CRS
        import pyproj

        hdr.vlrs.append(WktCoordinateSystemVlr(pyproj.CRS.from_wkt(crs_wkt).to_wkt("WKT1_GDAL")))
        hdr.global_encoding.wkt = True
    if date is None:
        mtime = os.stat(sources[0].info.path).st_mtime
        date = _dt.datetime.fromtimestamp(mtime, tz=_dt.UTC).date()
    hdr.creation_date = date
    hdr.generating_software = "urbanmodel"
    extra = extra_params(sources)
    params = list(extra.values())
    if truth and "truth" not in extra:
        params.append(laspy.ExtraBytesParams(name="truth", type=np.int32))
    for name, dtype in dims:
        if name != "classification" and name not in extra:
            params.append(laspy.ExtraBytesParams(name=name, type=np.dtype(dtype)))
    if params:
        hdr.add_extra_dims(params)
    return hdr


def set_dim(rec: Any, name: str, values: Any) -> None:
    """``rec[name] = values``; straight into the record's array for a whole, unscaled
    field (format 6/7 classification, our extra dimensions), which skips laspy's
    per-call checks (a third of writing ``points.laz``)."""
    if name in rec.array.dtype.names and not rec.point_format.dimension_by_name(name).is_scaled:
        rec.array[name] = values
    else:
        rec[name] = values


def input_record(ch: PointChunk, src: Source, hdr: laspy.LasHeader) -> Any:
    """A record of ``hdr``'s format for the chunk's points: their original dimensions
    (:func:`copy_input`) and, when the header has it, ``truth`` (the input's
    classification, -1 without one); the other dimensions zero."""
    rec = laspy.ScaleAwarePointRecord.zeros(len(ch), header=hdr)
    copy_input(rec, ch, src, hdr)
    if "truth" in rec.point_format.extra_dimension_names:
        set_dim(rec, "truth", ch.label if ch.label is not None else -1)
    return rec


def copy_input(rec: Any, ch: Any, src: Source, hdr: Any) -> None:
    """Copy a chunk's original dimensions into the output record."""
    same_frame = (
        src.info.kind == "las"
        and np.array_equal(np.asarray(src.info.scales), np.asarray(hdr.scales))
        and np.array_equal(np.asarray(src.info.offsets), np.asarray(hdr.offsets))
    )
    skip = {"X", "Y", "Z", "classification"}
    if (
        ch.record is not None
        and ch.record.point_format.id == rec.point_format.id
        and ch.record.array.flags.c_contiguous
    ):
        # the same point format: the standard fields have the same byte layout, so
        # they are copied as one block of bytes per point (a tenth of the time of
        # field-by-field assignment, which checks and packs every bit field)
        nstd = rec.point_format.num_standard_bytes
        src_arr = ch.record.array
        # the input's extra bytes come first in the output's (``output_header``): when
        # their fields sit at the same offsets with the same types, the whole input
        # record is one block too
        fo, fi = rec.array.dtype.fields, src_arr.dtype.fields
        whole = all(n in fo and fo[n][:2] == fi[n][:2] for n in src_arr.dtype.names)
        nb = src_arr.dtype.itemsize if whole else nstd

        def head(a: np.ndarray) -> np.ndarray:  # the first nb bytes of each record, as one field
            dt = np.dtype({"names": ["h"], "formats": [f"V{nb}"], "offsets": [0],
                           "itemsize": a.dtype.itemsize})  # fmt: skip
            return a.view(dt)["h"]

        head(rec.array)[...] = head(src_arr)  # a memcpy per point: 15x a 2-D byte copy
        skip |= set(rec.point_format.standard_dimension_names)
        if whole:
            skip |= set(ch.record.point_format.dimension_names)
        if not same_frame:  # the integer coordinates are in another frame: rescale them
            rec.x, rec.y, rec.z = ch.xyz[:, 0], ch.xyz[:, 1], ch.xyz[:, 2]
    elif same_frame and ch.record is not None:
        rec["X"] = ch.record["X"]
        rec["Y"] = ch.record["Y"]
        rec["Z"] = ch.record["Z"]
    else:
        rec.x = ch.xyz[:, 0]
        rec.y = ch.xyz[:, 1]
        rec.z = ch.xyz[:, 2]
    if ch.record is not None:
        in_dims = set(ch.record.point_format.dimension_names)
        for name in rec.point_format.dimension_names:
            if name in in_dims and name not in skip:
                rec[name] = ch.record[name]
        if "scan_angle_rank" in in_dims and "scan_angle" in rec.point_format.dimension_names:
            rec["scan_angle"] = np.round(np.asarray(ch.record["scan_angle_rank"]) / 0.006).astype(
                np.int16
            )
    else:
        if ch.rgb is not None and "red" in rec.point_format.dimension_names:
            rec["red"], rec["green"], rec["blue"] = ch.rgb[:, 0], ch.rgb[:, 1], ch.rgb[:, 2]
        if ch.intensity is not None:
            rec["intensity"] = ch.intensity


def write_las(
    path: str | os.PathLike[str], hdr: laspy.LasHeader, records: Iterable[Any], *, laz: bool
) -> None:
    """Write ``records`` (point records of ``hdr``'s format, consumed one at a time) as
    the LAS file ``path``, LAZ-compressed (lazrs, in parallel) when ``laz``.

    The file is written as ``NAME.part``, flushed and renamed when every record is
    in, so a crash, or an error raised by ``records``, never leaves a file that
    looks complete.
    """
    backend = laspy.LazBackend.LazrsParallel if laz else None
    with (
        atomic_path(path) as part,  # NAME.part, fsync, rename; removed on an error
        laspy.open(part, mode="w", header=hdr, do_compress=laz, laz_backend=backend) as writer,
    ):
        for rec in records:
            writer.write_points(rec)
