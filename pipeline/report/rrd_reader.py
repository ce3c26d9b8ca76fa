"""Reading a rerun recording (``.rrd``) back: entities, instance counts, points, origin.

For tests and inspection of what :class:`pipeline.report.recording.Recording`
wrote; the job itself never reads a recording. It uses
``rerun.chunk.RrdReader`` on the first recording store of the file (blueprints
are ignored) and reads a file without a footer (not closed) by a full scan.

:func:`read_recording`
    entity path -> {component: number of instances logged}.
:func:`read_points`
    the positions of the last point cloud logged at an entity (relative, or
    with the world origin and the entity's translation added back).
:func:`read_origin`
    the world origin (``world/origin``).
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
from rerun.chunk import RrdReader
from rerun.error_utils import RerunWarning

from pipeline.errors import InputError
from pipeline.report.recording import ORIGIN_ENTITY

__all__ = ["read_origin", "read_points", "read_recording"]

_NO_FOOTER = "no footer"


def _open(path: str | os.PathLike[str], *, require_complete: bool) -> RrdReader:
    """Open an .rrd with ``RrdReader``, turning its failures into ``InputError``."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"recording {str(p)!r} does not exist or is not a file")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", RerunWarning)
        try:
            reader = RrdReader(p)
        except (RuntimeError, ValueError, OSError) as exc:
            raise InputError(f"{str(p)!r} is not a readable rerun recording: {exc}") from exc
    for w in caught:
        if issubclass(w.category, RerunWarning) and _NO_FOOTER in str(w.message):
            if require_complete:
                raise InputError(
                    f"recording {str(p)!r} has no footer: it was not closed (still being "
                    "written, or the writer crashed)"
                )
        else:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno, source=w.source)
    return reader


def _scan(
    path: str | os.PathLike[str], *, require_complete: bool = False
) -> list[tuple[str, pa.RecordBatch]]:
    """(entity path without the leading ``/``, arrow batch) of every chunk of the recording."""
    reader = _open(path, require_complete=require_complete)
    try:
        return [(c.entity_path.lstrip("/"), c.to_record_batch()) for c in reader.stream()]
    except (RuntimeError, ValueError, OSError) as exc:
        raise InputError(
            f"{str(path)!r} is not a readable rerun recording (truncated?): {exc}"
        ) from exc


def _data_columns(batch: pa.RecordBatch) -> Iterable[tuple[str, pa.Array]]:
    """(component identifier, list array) of the data columns of a chunk's batch."""
    for i, field in enumerate(batch.schema):
        meta = field.metadata or {}
        if meta.get(b"rerun:kind") != b"data":
            continue
        name = meta.get(b"rerun:component", field.name.encode("utf-8")).decode("utf-8")
        yield name, batch.column(i)


def _instances(column: pa.Array) -> int:
    if not pa.types.is_list(column.type) and not pa.types.is_large_list(column.type):
        return len(column) - column.null_count
    lengths = pc.list_value_length(column)
    total = pc.sum(lengths).as_py()
    return int(total or 0)


def read_recording(
    path: str | os.PathLike[str], *, require_complete: bool = False
) -> dict[str, dict[str, int]]:
    """Read an .rrd back: map entity path -> {component: number of instances logged}.

    Uses ``rerun.chunk.RrdReader`` on the first recording store of the file
    (blueprints are ignored).

    Parameters
    ----------
    path : str or os.PathLike
        The ``.rrd`` file.
    require_complete : bool, default False
        Raise when the file has no footer (the writer did not close it). By
        default such a file is read by a full scan.

    Returns
    -------
    dict
        Entity paths as logged, without the leading ``/`` (e.g.
        ``"world/points"``); rerun's internal entities (``__properties``) are
        left out. Components are rerun identifiers such as
        ``"Points3D:positions"`` or ``"Scalars:scalars"`` (``AnyValues`` use
        their own names, e.g. ``"origin"``). A count is the number of instances
        summed over every row and chunk in the file: a point cloud's point
        count, one per scalar row, one per annotation context. Static data
        logged twice counts twice (the viewer shows only the last).

    Raises
    ------
    InputError
        The file is missing, not a rerun recording, truncated, or (with
        ``require_complete``) not finalised.
    """
    out: dict[str, dict[str, int]] = {}
    for entity, batch in _scan(path, require_complete=require_complete):
        if entity.startswith("__"):
            continue
        comps = out.setdefault(entity, {})
        for name, column in _data_columns(batch):
            comps[name] = comps.get(name, 0) + _instances(column)
    return out


def _row_ids(batch: pa.RecordBatch) -> list[bytes]:
    """The chunk's row ids (16-byte big-endian TUIDs, ordered like the logging calls)."""
    for i, field in enumerate(batch.schema):
        if (field.metadata or {}).get(b"rerun:kind") == b"control":
            return [bytes(v) for v in batch.column(i).to_pylist()]
    return [b""] * batch.num_rows


def _last_value(
    chunks: list[tuple[str, pa.RecordBatch]], entity: str, component: str
) -> pa.Array | None:
    """The most recently logged non-null value (one row's items) of a component, or None.

    "Most recent" is by row id, not file order: ``log`` goes through rerun's
    micro-batcher while ``send_columns`` does not, so chunks of one entity need
    not be stored in call order.
    """
    want = entity.strip("/")
    best: tuple[bytes, pa.Array] | None = None
    for name_of_entity, batch in chunks:
        if name_of_entity != want:
            continue
        for name, column in _data_columns(batch):
            if name != component:
                continue
            for i, row_id in enumerate(_row_ids(batch)):
                if column[i].is_valid and (best is None or row_id > best[0]):
                    best = (row_id, column.slice(i, 1).flatten())
    return None if best is None else best[1]


def _origin_of(chunks: list[tuple[str, pa.RecordBatch]]) -> np.ndarray | None:
    value = _last_value(chunks, ORIGIN_ENTITY, "origin")
    if value is None or len(value) != 3:
        return None
    return np.asarray(value.to_numpy(zero_copy_only=False), dtype=np.float64)


def read_origin(path: str | os.PathLike[str]) -> np.ndarray | None:
    """The world origin of a recording (float64 (3,)), or None when none was set.

    Raises
    ------
    InputError
        As :func:`read_recording`.
    """
    return _origin_of(_scan(path))


def read_points(
    path: str | os.PathLike[str], entity: str, *, absolute: bool = False
) -> np.ndarray:
    """Positions of the last point cloud logged at ``entity``.

    Parameters
    ----------
    path : str or os.PathLike
        The ``.rrd`` file.
    entity : str
        Entity path as given to :meth:`pipeline.report.recording.Recording.log_points`.
    absolute : bool, default False
        Add back the world origin and the entity's ``Transform3D`` translation
        (if any), giving source coordinates (to float32 precision of the
        relative positions).

    Returns
    -------
    ndarray, shape (N, 3)
        float32 as logged (relative), or float64 with ``absolute=True``.

    Raises
    ------
    InputError
        As :func:`read_recording`, or the entity has no ``Points3D`` positions.
    """
    chunks = _scan(path)
    value = _last_value(chunks, entity, "Points3D:positions")
    if value is None:
        raise InputError(f"recording {str(path)!r} has no points at entity {entity!r}")
    flat = value.flatten().to_numpy(zero_copy_only=False)
    pts = np.asarray(flat, dtype=np.float32).reshape(-1, 3)
    if not absolute:
        return pts
    shift = np.zeros(3)
    origin = _origin_of(chunks)
    if origin is not None:
        shift += origin
    translation = _last_value(chunks, entity, "Transform3D:translation")
    if translation is not None and len(translation):
        shift += np.asarray(translation.flatten().to_numpy(zero_copy_only=False), np.float64)
    return pts.astype(np.float64) + shift
