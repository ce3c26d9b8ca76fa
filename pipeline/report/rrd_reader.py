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
:func:`read_series`
    per entity, the rows of scalars on each timeline.
:func:`layout_problems`
    what keeps the recording's layout from showing the scene and every time series.
:func:`read_blueprint`
    the default viewer layout sent with the recording (views, containers, the time
    panel's timeline) and each view's share of the window (:meth:`Layout.areas`).
"""

from __future__ import annotations

import dataclasses
import os
import uuid
import warnings
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
from rerun.chunk import RrdReader
from rerun.error_utils import RerunWarning

from pipeline.errors import InputError
from pipeline.report.recording import ORIGIN_ENTITY

__all__ = [
    "Layout",
    "LayoutView",
    "layout_problems",
    "read_blueprint",
    "read_origin",
    "read_points",
    "read_recording",
    "read_series",
]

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


def read_series(path: str | os.PathLike[str]) -> dict[str, dict[str, int]]:
    """Per entity holding scalars (``Scalars:scalars``): timeline -> rows with a value.

    Static rows are counted under ``""`` (they show on every timeline).

    Raises
    ------
    InputError
        As :func:`read_recording`.
    """
    reader = _open(path, require_complete=False)
    out: dict[str, dict[str, int]] = {}
    try:
        for chunk in reader.stream():
            batch = chunk.to_record_batch()
            col = next((c for n, c in _data_columns(batch) if n == "Scalars:scalars"), None)
            if col is None:
                continue
            rows = len(col) - col.null_count
            per = out.setdefault(chunk.entity_path.lstrip("/"), {})
            names = list(chunk.timeline_names) or [""]
            for t in names:
                per[t] = per.get(t, 0) + rows
    except (RuntimeError, ValueError, OSError) as exc:
        raise InputError(f"{str(path)!r} is not a readable rerun recording: {exc}") from exc
    return out


_CONTAINER_KINDS = {1: "tabs", 2: "horizontal", 3: "vertical", 4: "grid"}


@dataclass(frozen=True)
class LayoutView:
    """One view of a blueprint: ``kind`` is rerun's class (``3D``, ``2D``,
    ``TimeSeries``, ``TextDocument``, ...), ``contents`` its query expressions,
    ``timelines`` those of its visible time ranges, ``hidden`` the entities it hides."""

    path: str
    kind: str
    name: str
    origin: str
    contents: tuple[str, ...] = ()
    timelines: tuple[str, ...] = ()
    hidden: tuple[str, ...] = ()

    def entities(self) -> list[str]:
        """The entities its contents include by name (``+ path`` expressions)."""
        out = []
        for q in self.contents:
            q = q.strip()
            if q.startswith("+"):
                q = q[1:].strip()
            if q.startswith("-") or "*" in q or "$origin" in q:
                continue
            out.append(q.strip("/"))
        return out


@dataclass(frozen=True)
class Layout:
    """A recording's blueprint: views and containers by path (``view/<uuid>``,
    ``container/<uuid>``), the root container, the time panel's timeline."""

    views: dict[str, LayoutView]
    containers: dict[str, tuple[str, tuple[str, ...], tuple[float, ...]]]
    root: str | None
    timeline: str | None
    panels: dict[str, int] = dataclasses.field(default_factory=dict)

    def areas(self) -> dict[str, float]:
        """Each view's share of the viewport (tabs share their container's area: every
        tab gets all of it, as when it is the one shown)."""
        out: dict[str, float] = {}

        def walk(path: str, area: float) -> None:
            if path in self.views:
                out[path] = area
                return
            if path not in self.containers:
                return
            kind, kids, shares = self.containers[path]
            if not kids:
                return
            if kind == "tabs":
                for k in kids:
                    walk(k, area)
                return
            w = list(shares) if len(shares) == len(kids) else [1.0] * len(kids)
            total = sum(w) or 1.0
            for k, s in zip(kids, w, strict=True):
                walk(k, area * s / total)

        if self.root is not None:
            walk(self.root, 1.0)
        return out


def _values(batch: pa.RecordBatch) -> dict[str, Any]:
    """Component -> the last row's value (a Python list of its items)."""
    out: dict[str, Any] = {}
    for name, column in _data_columns(batch):
        for i in range(len(column) - 1, -1, -1):
            if column[i].is_valid:
                out[name] = column[i].as_py()
                break
    return out


def read_blueprint(path: str | os.PathLike[str]) -> Layout | None:
    """The default blueprint sent with a recording, or None when it has none.

    Raises
    ------
    InputError
        As :func:`read_recording`.
    """
    reader = _open(path, require_complete=False)
    stores = reader.blueprints()
    if not stores:
        return None
    ents: dict[str, dict[str, Any]] = {}
    try:
        for chunk in reader.stream(store=stores[-1]):
            ents.setdefault(chunk.entity_path.strip("/"), {}).update(
                _values(chunk.to_record_batch())
            )
    except (RuntimeError, ValueError, OSError) as exc:
        raise InputError(f"{str(path)!r} is not a readable rerun recording: {exc}") from exc

    def first(v: Any) -> Any:
        return v[0] if isinstance(v, list) and v else v

    views: dict[str, LayoutView] = {}
    containers: dict[str, tuple[str, tuple[str, ...], tuple[float, ...]]] = {}
    for e, comps in ents.items():
        parts = e.split("/")
        if len(parts) == 2 and parts[0] == "view":
            sub = {k: v for k, v in ents.items() if k.startswith(e + "/")}
            ranges = sub.get(f"{e}/VisibleTimeRanges", {}).get("VisibleTimeRanges:ranges") or []
            prefix = f"{e}/ViewContents/overrides/"
            hidden = tuple(
                k[len(prefix) :].removesuffix("/visualizers")
                for k, v in sub.items()
                if k.startswith(prefix) and v.get("EntityBehavior:visible") == [False]
            )
            views[e] = LayoutView(
                path=e,
                kind=str(first(comps.get("ViewBlueprint:class_identifier"))),
                name=str(first(comps.get("ViewBlueprint:display_name")) or ""),
                origin=str(first(comps.get("ViewBlueprint:space_origin")) or "/"),
                contents=tuple(sub.get(f"{e}/ViewContents", {}).get("ViewContents:query") or []),
                timelines=tuple(str(r["timeline"]) for r in ranges),
                hidden=tuple(sorted(hidden)),
            )
        elif len(parts) == 2 and parts[0] == "container":
            kind = _CONTAINER_KINDS.get(
                int(first(comps.get("ContainerBlueprint:container_kind")) or 0), "?"
            )
            shares = comps.get("ContainerBlueprint:col_shares") or comps.get(
                "ContainerBlueprint:row_shares"
            )
            containers[e] = (
                kind,
                tuple(comps.get("ContainerBlueprint:contents") or []),
                tuple(float(x) for x in (shares or [])),
            )
    root_bytes = first(ents.get("viewport", {}).get("ViewportBlueprint:root_container"))
    root = f"container/{uuid.UUID(bytes=bytes(root_bytes))}" if root_bytes else None
    timeline = first(ents.get("time_panel", {}).get("TimePanelBlueprint:timeline"))
    panels = {
        p: int(first(ents[p]["PanelBlueprint:state"]))
        for p in ("blueprint_panel", "selection_panel")
        if "PanelBlueprint:state" in ents.get(p, {})
    }
    return Layout(views, containers, root, None if timeline is None else str(timeline), panels)


def layout_problems(path: str | os.PathLike[str]) -> list[str]:
    """What keeps a recording from opening as issue 23 asks; empty when nothing does.

    * the file carries a blueprint;
    * the 3-D view of ``world`` is the largest pane, at least half the viewport;
    * every time series view names its timelines (its visible time ranges), among
      them the time panel's, and each of its entities has scalars on each of them
      (so no plot is empty when the recording opens, nor on its own timeline).

    Raises
    ------
    InputError
        As :func:`read_recording`.
    """
    layout = read_blueprint(path)
    if layout is None:
        return ["the recording carries no blueprint"]
    out: list[str] = []
    areas = layout.areas()
    if not areas:
        return ["the blueprint has no view"]
    largest = max(areas, key=lambda v: areas[v])
    big = layout.views[largest]
    if big.kind != "3D" or big.origin.strip("/") != "world":
        out.append(f"the largest pane is {big.kind} {big.name!r}, not the 3-D scene")
    if areas[largest] < 0.5:
        out.append(f"the scene takes {areas[largest]:.0%} of the viewport (< 50 %)")
    series = read_series(path)
    views = [v for v in layout.views.values() if v.kind == "TimeSeries"]
    if not views:
        out.append("no time series view")
    for v in views:
        if not v.entities():
            out.append(f"{v.name}: no entity")
        if layout.timeline not in v.timelines:
            out.append(f"{v.name}: not on the time panel's timeline {layout.timeline!r}")
        for e in v.entities():
            for t in dict.fromkeys([*v.timelines, layout.timeline]):
                if not series.get(e, {}).get(str(t), 0):
                    out.append(f"{v.name}: {e} has no data on {t}")
    return out
