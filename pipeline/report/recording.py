"""The rerun recording sink of the driver (``recording.rrd``).

The driver, never an algorithm, feeds a :class:`Recording`; the file is opened
later with ``rerun recording.rrd`` (no viewer is needed while writing). What a
recording holds, by entity (paths are the caller's, except the fixed ones):

``world`` (static)
    ``ViewCoordinates`` RIGHT_HAND_Z_UP, and the class ``AnnotationContext``
    (:meth:`Recording.log_classes`): one entry per thesis class plus
    :data:`UNCLASSIFIED_CLASS_ID` (255) for points with no label.
``world/origin`` (static)
    The world origin, as a markdown ``TextDocument`` for people and as an
    ``AnyValues`` component ``origin`` (3 float64) for programs
    (:func:`pipeline.report.rrd_reader.read_origin`). Every logged position is
    relative to it, so large UTM coordinates keep their precision in the
    viewer's float32.
point clouds (:meth:`Recording.log_points`, static)
    ``Points3D`` decimated to the point budget: positions, colours, class ids,
    one radius; a ``Transform3D`` translation when the cloud has its own origin.
division grid (:meth:`Recording.log_grid`, static)
    ``LineStrips3D``, one strip per drawn grid line; block borders at
    ``<entity>/blocks`` in another colour.
block timings (:meth:`Recording.log_block_timings`)
    ``Scalars`` on the sequence timelines ``block`` and ``step`` (block id) and the duration
    timeline ``job_time`` (block start): ``<entity>/seconds``,
    ``<entity>/points_per_second``, ``<entity>/failed`` (seconds of failed
    blocks) and a ``TextLog`` error per failed block at ``<entity>/events``.
text and boxes (:meth:`Recording.log_text`, :meth:`Recording.log_boxes`, static)
    ``TextDocument`` (e.g. the job report) and ``Boxes3D`` (e.g. block bounds).

The sink owns a non-global ``rerun.RecordingStream`` with a file sink: it never
calls ``rr.init``, never sets the global or thread-local recording, never
spawns or connects to a viewer, so several recordings can coexist in a process.

A recording is read back (entities, counts, points, origin) by
:mod:`pipeline.report.rrd_reader`, for tests and inspection.
"""

from __future__ import annotations

import math
import os
import zlib
from collections.abc import Iterable, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any, Protocol, Self

import numpy as np
import rerun as rr

from pipeline.errors import ConfigError, StoreError

__all__ = [
    "FAILED_STATES",
    "ORIGIN_ENTITY",
    "STEP_TIMELINE",
    "UNCLASSIFIED_CLASS_ID",
    "WORLD",
    "Recording",
]

WORLD = "world"
"""Root entity of the 3-D scene: view coordinates and class annotations live here."""

ORIGIN_ENTITY = "world/origin"
"""Entity holding the world origin (``TextDocument`` and ``AnyValues`` ``origin``)."""

UNCLASSIFIED_CLASS_ID = 255
"""Annotation class id of points with no class (any negative class id is mapped to it).

Rerun class ids are uint16, so the project's ``-1`` (see
``pipeline.classes.code_to_index``) cannot be logged as is; 255 is outside the
thesis's class indices 0..4 and mirrors the 8-bit "no class" convention.
"""

STEP_TIMELINE = "step"
"""The sequence timeline every series is also logged on, beside its own (``block``,
``sweep``): the block id for the block series, the step for the others. The viewer
plots all time series views against the one timeline its time panel selects, so
series on two timelines show together only on a shared one
(:mod:`pipeline.report.blueprint`)."""

FAILED_STATES = frozenset({"failed", "error"})
"""Block states (compared case-insensitively) that mark a block as failed."""

_FLUSH_STEP_S = 1.0
_FLUSH_STALL_S = 10.0
_UNCLASSIFIED_COLOUR = (128, 128, 128)
_GRID_COLOUR = (110, 110, 110)
_NODATA_GREY = (75, 75, 75)
_BLOCK_COLOUR = (255, 170, 0)
_FAILED_COLOUR = (230, 30, 30)
_AUTO_GRID_LINES = 100


class _ClassLike(Protocol):
    """What :meth:`Recording.log_classes` reads of a class (``pipeline.classes.ThesisClass``)."""

    @property
    def index(self) -> int: ...

    @property
    def name(self) -> str: ...

    @property
    def colour(self) -> tuple[int, int, int]: ...


class Recording:
    """A rerun recording saved to a file. Use as a context manager; closes (flushes) on exit.

    Parameters
    ----------
    path : str or os.PathLike
        The ``.rrd`` file to write; an existing file is overwritten. Its
        directory must exist.
    application_id : str, default "urbanmodel"
        Rerun application id (groups recordings in the viewer).
    recording_id : str, optional
        Rerun recording id; a fresh random one when omitted (rerun would
        otherwise reuse one id per process).
    point_budget : int, default 200_000
        Most points one :meth:`log_points` call logs (``>= 0``; 0 logs none).
    seed : int, default 0
        Seed of the decimation (``>= 0``); the job seed.

    Raises
    ------
    ConfigError
        A parameter is out of range, rerun is disabled by the ``RERUN``
        environment variable, or the file cannot be created.

    Notes
    -----
    The world origin is subtracted from every logged position. Set it with
    :meth:`set_origin` before logging geometry; otherwise the first geometry
    sets it to the floor (whole metres) of its minimum corner.

    Positions, grids and boxes are logged as static data, so they show on
    every timeline; logging the same entity again replaces it in the viewer
    (the file keeps both).

    The stream is never made the global or thread-local recording, and the
    context manager does not make it one either (unlike
    ``rr.RecordingStream.__enter__``).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        application_id: str = "urbanmodel",
        recording_id: str | None = None,
        point_budget: int = 200_000,
        seed: int = 0,
    ) -> None:
        if not isinstance(application_id, str) or not application_id:
            raise ConfigError(f"application_id = {application_id!r} must be a non-empty string")
        if isinstance(point_budget, bool) or not isinstance(point_budget, int | np.integer):
            raise ConfigError(f"point_budget = {point_budget!r} must be an integer >= 0")
        if point_budget < 0:
            raise ConfigError(f"point_budget = {point_budget!r} is out of range; valid: >= 0")
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise ConfigError(f"seed = {seed!r} must be an integer >= 0")
        self._path = Path(path)
        self._point_budget = int(point_budget)
        self._seed = int(seed)
        self._origin: np.ndarray | None = None
        self._translated: set[str] = set()
        self._entities: set[str] = set()
        self._closed = False
        self._stream = rr.RecordingStream(
            application_id,
            recording_id=recording_id,
            make_default=False,
            make_thread_default=False,
        )
        if not rr.is_enabled(self._stream):
            raise ConfigError(
                f"cannot write the recording {str(self._path)!r}: rerun is disabled by the "
                f"environment (RERUN={os.environ.get('RERUN', '')!r}); unset RERUN or set "
                "[recording] enabled = false"
            )
        try:
            self._stream.save(self._path)
        except RuntimeError as exc:
            raise ConfigError(
                f"cannot create the recording {str(self._path)!r}: {exc}; the directory "
                "must exist and be writable"
            ) from exc
        self._log(WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

    # --- properties ----------------------------------------------------------

    @property
    def path(self) -> Path:
        """The ``.rrd`` file written."""
        return self._path

    @property
    def recording_id(self) -> str:
        """The rerun recording id."""
        return self._stream.get_recording_id()

    @property
    def point_budget(self) -> int:
        """Most points one :meth:`log_points` call logs."""
        return self._point_budget

    @property
    def origin(self) -> np.ndarray | None:
        """The world origin (copy, float64 (3,)), or None while none is set."""
        return None if self._origin is None else self._origin.copy()

    @property
    def entities(self) -> frozenset[str]:
        """The entity paths logged so far (without the leading ``/``)."""
        return frozenset(self._entities)

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` has run."""
        return self._closed

    # --- lifecycle -----------------------------------------------------------

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc_val: BaseException | None,
        exc_tb: TracebackType | None,
    ) -> None:
        self.close()

    def flush(self) -> None:
        """Write everything logged so far to the file (blocks until written).

        The file stays open and has no footer until :meth:`close`; it can
        still be read (``rrd_reader.read_recording`` scans it), so flushing now and then
        keeps a long job's recording useful if the driver dies.
        """
        self._check_open()
        self._flush()

    def close(self) -> None:
        """Flush everything logged and finalise the file (footer written). Idempotent.

        After ``close`` the file is a complete recording; further logging
        raises ``RuntimeError``.
        """
        if self._closed:
            return
        self._closed = True
        self._flush()
        # Dropping the file sink writes the RRD footer (the chunk manifest).
        self._stream.disconnect()

    def _flush(self) -> None:
        """Flush to the file, raising ``StoreError`` when the file sink cannot write.

        rerun's file sink does not report a write error (a full disk): its writer
        stops and a plain flush then waits forever (so would ``disconnect``). The
        flush is therefore waited for in steps of :data:`_FLUSH_STEP_S`, and given
        up once the file has not grown for :data:`_FLUSH_STALL_S` seconds.
        """
        last, stalled = -1, 0.0
        while True:
            try:
                self._stream.flush(timeout_sec=_FLUSH_STEP_S)
                return
            except RuntimeError as exc:
                size = self._path.stat().st_size if self._path.exists() else 0
                stalled = stalled + _FLUSH_STEP_S if size == last else 0.0
                last = size
                if "timed out" not in str(exc) or stalled >= _FLUSH_STALL_S:
                    raise StoreError(
                        f"cannot write the recording {str(self._path)!r}: {exc} (the file "
                        f"stopped at {size} bytes; is the disk full?)"
                    ) from exc

    # --- world ---------------------------------------------------------------

    def set_origin(self, origin: np.ndarray | Sequence[float]) -> None:
        """Set the world origin subtracted from every logged position.

        Logged at ``world/origin`` as a markdown ``TextDocument`` and as an
        ``AnyValues`` component ``origin`` (float64), see
        :func:`pipeline.report.rrd_reader.read_origin`.

        Parameters
        ----------
        origin : array-like, shape (3,)
            Finite x, y, z (e.g. the job's minimum corner in UTM metres).

        Raises
        ------
        ValueError
            ``origin`` is not 3 finite numbers, or another origin is already in
            use (the origin is set once; setting the same value again is a no-op).
        """
        self._check_open()
        o = _as_origin(origin, "origin")
        if self._origin is not None:
            if np.array_equal(o, self._origin):
                return
            raise ValueError(
                f"the world origin is already {self._origin.tolist()}; it is set once, "
                f"before any geometry, and cannot change to {o.tolist()}"
            )
        self._origin = o
        x, y, z = (repr(float(v)) for v in o)
        text = (
            "# World origin\n\n"
            f"`x = {x}`, `y = {y}`, `z = {z}`\n\n"
            "Every position in this recording is relative to this origin: add it back "
            "to get the source coordinates (e.g. UTM metres)."
        )
        self._log(
            ORIGIN_ENTITY,
            rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN),
            rr.AnyValues(origin=o),
            static=True,
        )

    def log_classes(self, classes: Iterable[_ClassLike]) -> None:
        """Log the class annotation context at ``world`` (static).

        Points logged under ``world`` with ``class_ids`` then show the class
        name on hover and, when no ``rgb`` is given, the class colour.

        Parameters
        ----------
        classes : iterable of objects with ``.index``, ``.name``, ``.colour``
            E.g. ``pipeline.classes.CLASSES``. Indices must be unique, in
            0..65535 and not :data:`UNCLASSIFIED_CLASS_ID`, which is added as
            "unclassified" (grey).

        Raises
        ------
        ValueError
            An index is repeated, out of range or reserved.
        """
        self._check_open()
        descriptions = []
        seen: set[int] = set()
        for c in classes:
            idx = int(c.index)
            if idx in seen or not 0 <= idx <= 65535 or idx == UNCLASSIFIED_CLASS_ID:
                raise ValueError(
                    f"class {c.name!r} has index {idx}: indices must be unique, in 0..65535 "
                    f"and not {UNCLASSIFIED_CLASS_ID} (reserved for unclassified)"
                )
            seen.add(idx)
            descriptions.append(
                rr.ClassDescription(
                    info=rr.AnnotationInfo(id=idx, label=str(c.name), color=tuple(c.colour))
                )
            )
        descriptions.append(
            rr.ClassDescription(
                info=rr.AnnotationInfo(
                    id=UNCLASSIFIED_CLASS_ID, label="unclassified", color=_UNCLASSIFIED_COLOUR
                )
            )
        )
        self._log(WORLD, rr.AnnotationContext(descriptions), static=True)

    # --- geometry ------------------------------------------------------------

    def log_points(
        self,
        entity: str,
        xyz: np.ndarray,
        *,
        rgb: np.ndarray | None = None,
        class_ids: np.ndarray | None = None,
        radii: float | None = None,
        origin: np.ndarray | None = None,
    ) -> int:
        """Log a point cloud decimated to the point budget (static).

        Rows with a non-finite coordinate are dropped first. If more finite
        points than the budget remain, a uniform random subsample of exactly
        ``point_budget`` points is kept (in input order). The sample is
        deterministic: it depends only on the recording's seed, the entity path
        and the number of finite points, not on the order of calls.

        Parameters
        ----------
        entity : str
            Entity path, normally under ``world/`` (the class annotations apply
            to ``world`` and below).
        xyz : ndarray, shape (N, 3)
            Positions in source coordinates (any real dtype).
        rgb : ndarray, shape (N, 3), uint8 or uint16, optional
            Colours. uint16 follows LAS (0..65535, scaled to 8 bits by ``>> 8``),
            except that a uint16 array whose maximum is <= 255 is taken as 8-bit
            values (many LAS writers store those). Colours win over class
            colours in the viewer.
        class_ids : ndarray, shape (N,), integer, optional
            Class indices (annotation ids); negative ids (the project's ``-1``)
            become :data:`UNCLASSIFIED_CLASS_ID`.
        radii : float, optional
            One radius for all points, in scene units (metres); a negative
            value is a size in UI points (rerun convention). Viewer default when
            omitted.
        origin : ndarray, shape (3,), optional
            Origin of this cloud's logged positions. Default: the world origin
            (set by :meth:`set_origin`, or from this cloud if none is set yet).
            A different origin is logged as a ``Transform3D`` translation
            (origin - world origin, float32) on the entity, so the cloud still
            shows in place.

        Returns
        -------
        int
            The number of points logged (0 for an empty or all-non-finite cloud;
            an empty ``Points3D`` is still logged, clearing the entity).

        Raises
        ------
        ValueError
            A shape or value is wrong (message names the entity).
        TypeError
            ``rgb`` or ``class_ids`` has an unsupported dtype.
        """
        self._check_open()
        _check_entity(entity)
        pts = np.asarray(xyz)
        real = np.issubdtype(pts.dtype, np.integer) or np.issubdtype(pts.dtype, np.floating)
        if pts.ndim != 2 or pts.shape[1] != 3 or not real:
            raise ValueError(
                f"{entity}: xyz has shape {pts.shape} and dtype {pts.dtype}; "
                "expected a real (N, 3) array"
            )
        n = pts.shape[0]
        colours = None if rgb is None else _as_rgb(rgb, n, entity)
        ids = None if class_ids is None else _as_class_ids(class_ids, n, entity)
        if radii is not None and not math.isfinite(float(radii)):
            raise ValueError(f"{entity}: radii = {radii!r} must be a finite number")

        finite = np.isfinite(pts).all(axis=1)
        keep: np.ndarray | slice
        keep = slice(None) if finite.all() else np.flatnonzero(finite)
        n_finite = n if isinstance(keep, slice) else keep.size
        if n_finite > self._point_budget:
            rng = np.random.default_rng([self._seed, zlib.crc32(entity.encode("utf-8"))])
            pick = rng.choice(n_finite, size=self._point_budget, replace=False)
            pick.sort()
            keep = pick if isinstance(keep, slice) else keep[pick]
        sel = pts[keep].astype(np.float64, copy=False)
        n_logged = sel.shape[0]

        if self._origin is None:
            if origin is not None:
                self.set_origin(origin)
            elif n_logged:
                self.set_origin(np.floor(sel.min(axis=0)))
        local_origin = self._world_origin() if origin is None else _as_origin(origin, "origin")
        positions = (sel - local_origin).astype(np.float32)

        kwargs: dict[str, Any] = {}
        if colours is not None:
            kwargs["colors"] = colours[keep]
        if ids is not None:
            kwargs["class_ids"] = ids[keep]
        if radii is not None:
            kwargs["radii"] = [float(radii)]
        archetypes: list[Any] = [rr.Points3D(positions, **kwargs)]
        transform = self._transform_for(entity, origin, local_origin)
        if transform is not None:
            archetypes.append(transform)
        self._log(entity, *archetypes, static=True)
        return int(n_logged)

    def log_grid(
        self,
        entity: str,
        *,
        x0: float,
        y0: float,
        dx: float,
        dy: float,
        nx: int,
        ny: int,
        z: float = 0.0,
        every: int = 1,
        block: tuple[int, int] | None = None,
    ) -> None:
        """Log the division grid as line strips (static), one strip per drawn grid line.

        Lines run at ``x0 + i*dx`` (``i = 0, every, 2*every, ..., nx``) and
        ``y0 + j*dy`` likewise; the outer border is always drawn. With
        ``block=(bx, by)`` the block borders (every ``bx``-th / ``by``-th line,
        plus the border) go to ``<entity>/blocks`` in another colour and width.

        Parameters
        ----------
        entity : str
            Entity path of the grid, e.g. ``world/grid``.
        x0, y0 : float
            Minimum corner of the grid in source coordinates.
        dx, dy : float
            Division size (> 0).
        nx, ny : int
            Number of divisions along x and y (>= 1).
        z : float, default 0.0
            Height of the grid plane in source coordinates.
        every : int, default 1
            Draw every ``every``-th division line; 0 picks the smallest step
            that draws at most ~100 lines per axis (``[recording] grid_every``).
        block : (int, int), optional
            Block size in divisions along x and y (>= 1).

        Raises
        ------
        ValueError
            A size, count or step is out of range.
        """
        self._check_open()
        _check_entity(entity)
        for name, v in (("x0", x0), ("y0", y0), ("z", z)):
            if not math.isfinite(float(v)):
                raise ValueError(f"{entity}: {name} = {v!r} must be finite")
        for name, v in (("dx", dx), ("dy", dy)):
            if not (math.isfinite(float(v)) and float(v) > 0):
                raise ValueError(f"{entity}: {name} = {v!r} must be finite and > 0")
        for name, iv in (("nx", nx), ("ny", ny)):
            if isinstance(iv, bool) or not isinstance(iv, int | np.integer) or iv < 1:
                raise ValueError(f"{entity}: {name} = {iv!r} must be an integer >= 1")
        if isinstance(every, bool) or not isinstance(every, int | np.integer) or every < 0:
            raise ValueError(f"{entity}: every = {every!r} must be an integer >= 0 (0 = auto)")
        step = int(every) if every else max(1, math.ceil(max(nx, ny) / _AUTO_GRID_LINES))
        if block is not None:
            if len(block) != 2 or any(
                isinstance(b, bool) or not isinstance(b, int | np.integer) or b < 1 for b in block
            ):
                raise ValueError(f"{entity}: block = {block!r} must be two integers >= 1")

        if self._origin is None:
            self.set_origin(np.floor([float(x0), float(y0), float(z)]))
        o = self._world_origin()
        grid = _grid_strips(x0, y0, dx, dy, int(nx), int(ny), z, step, step, o)
        self._log(
            entity,
            rr.LineStrips3D(grid, colors=[_GRID_COLOUR], radii=rr.Radius.ui_points(0.75)),
            static=True,
        )
        if block is not None:
            bx, by = int(block[0]), int(block[1])
            borders = _grid_strips(x0, y0, dx, dy, int(nx), int(ny), z, bx, by, o)
            self._log(
                f"{entity}/blocks",
                rr.LineStrips3D(borders, colors=[_BLOCK_COLOUR], radii=rr.Radius.ui_points(2.0)),
                static=True,
            )

    def log_boxes(
        self,
        entity: str,
        mins: np.ndarray,
        maxs: np.ndarray,
        *,
        labels: Sequence[str] | str | None = None,
        colours: np.ndarray | Sequence[int] | None = None,
    ) -> None:
        """Log axis-aligned boxes (static), e.g. block bounds, as wireframes.

        Parameters
        ----------
        entity : str
            Entity path, e.g. ``world/blocks``.
        mins, maxs : ndarray, shape (N, 3)
            Finite box corners in source coordinates, ``maxs >= mins``.
        labels : sequence of str (N) or str, optional
            Labels shown in the viewer (e.g. block ids).
        colours : ndarray, shape (N, 3) or (3,), uint8 values, optional
            One colour per box or one for all.

        Raises
        ------
        ValueError
            Shapes differ, a corner is not finite or ``maxs < mins``.
        """
        self._check_open()
        _check_entity(entity)
        lo = np.asarray(mins, dtype=np.float64)
        hi = np.asarray(maxs, dtype=np.float64)
        if lo.ndim != 2 or lo.shape[1] != 3 or lo.shape != hi.shape:
            raise ValueError(
                f"{entity}: mins {lo.shape} and maxs {hi.shape} must both have shape (N, 3)"
            )
        if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
            raise ValueError(f"{entity}: box corners must be finite")
        if (hi < lo).any():
            bad = int(np.flatnonzero((hi < lo).any(axis=1))[0])
            raise ValueError(f"{entity}: box {bad} has maxs < mins ({hi[bad]} < {lo[bad]})")
        n = lo.shape[0]
        kwargs: dict[str, Any] = {}
        if labels is not None:
            labs = [labels] if isinstance(labels, str) else [str(s) for s in labels]
            if len(labs) not in (1, n):
                raise ValueError(f"{entity}: {len(labs)} labels for {n} boxes")
            kwargs["labels"] = labs
        if colours is not None:
            col = np.asarray(colours)
            if col.ndim == 1:
                col = col[None, :]
            if col.ndim != 2 or col.shape[1] != 3 or col.shape[0] not in (1, n):
                raise ValueError(
                    f"{entity}: colours has shape {np.shape(colours)}; expected (3,) or ({n}, 3)"
                )
            if not np.issubdtype(col.dtype, np.integer) or col.min() < 0 or col.max() > 255:
                raise ValueError(f"{entity}: colours must be integers in 0..255")
            kwargs["colors"] = col.astype(np.uint8)
        if n and self._origin is None:
            self.set_origin(np.floor(lo.min(axis=0)))
        o = self._world_origin()
        self._log(
            entity,
            rr.Boxes3D(
                mins=(lo - o).astype(np.float32),
                sizes=(hi - lo).astype(np.float32),
                radii=rr.Radius.ui_points(1.0),
                **kwargs,
            ),
            static=True,
        )

    def log_spheres(
        self,
        entity: str,
        centres: np.ndarray,
        radii: np.ndarray,
        *,
        colours: np.ndarray | None = None,
        labels: Sequence[str] | None = None,
    ) -> int:
        """Log spheres (static) as wireframe ellipsoids, e.g. super-voxels.

        Parameters
        ----------
        entity : str
        centres : ndarray, shape (N, 3)
            Finite centres in source coordinates.
        radii : ndarray, shape (N,)
            Finite radii >= 0 (metres).
        colours : ndarray, shape (N, 3), uint8 values, optional
        labels : sequence of N str, optional

        Returns
        -------
        int
            Spheres logged.
        """
        self._check_open()
        _check_entity(entity)
        c = np.asarray(centres, dtype=np.float64)
        r = np.asarray(radii, dtype=np.float64)
        if c.ndim != 2 or c.shape[1] != 3 or r.shape != (c.shape[0],):
            raise ValueError(
                f"{entity}: centres {c.shape} and radii {r.shape} must be (N, 3) and (N,)"
            )
        if not (np.isfinite(c).all() and np.isfinite(r).all()) or (r < 0).any():
            raise ValueError(f"{entity}: centres must be finite and radii finite and >= 0")
        n = c.shape[0]
        kwargs: dict[str, Any] = {}
        if colours is not None:
            kwargs["colors"] = _as_rgb(colours, n, entity)
        if labels is not None:
            if len(labels) != n:
                raise ValueError(f"{entity}: {len(labels)} labels for {n} spheres")
            kwargs["labels"] = [str(s) for s in labels]
        if n and self._origin is None:
            self.set_origin(np.floor(c.min(axis=0)))
        o = self._world_origin()
        half = np.repeat(r[:, None], 3, axis=1).astype(np.float32)
        self._log(
            entity,
            rr.Ellipsoids3D(
                centers=(c - o).astype(np.float32),
                half_sizes=half,
                fill_mode="MajorWireframe",
                line_radii=rr.Radius.ui_points(0.5),
                **kwargs,
            ),
            static=True,
        )
        return int(n)

    def log_mesh(
        self,
        entity: str,
        vertices: np.ndarray,
        triangles: np.ndarray,
        *,
        colours: np.ndarray | None = None,
    ) -> int:
        """Log a triangle mesh (static), e.g. plane patches; returns its triangles.

        ``vertices`` (V, 3) finite, in source coordinates; ``triangles`` (T, 3)
        int indices into them; ``colours`` (V, 3) uint8 per vertex.
        """
        self._check_open()
        _check_entity(entity)
        v = np.asarray(vertices, dtype=np.float64)
        t = np.asarray(triangles)
        if v.ndim != 2 or v.shape[1] != 3 or not np.isfinite(v).all():
            raise ValueError(f"{entity}: vertices must be finite (V, 3), got {v.shape}")
        if t.ndim != 2 or t.shape[1] != 3 or t.dtype.kind not in "iu":
            raise ValueError(
                f"{entity}: triangles must be (T, 3) integers, got {t.shape} {t.dtype}"
            )
        if t.size and (t.min() < 0 or t.max() >= v.shape[0]):
            raise ValueError(f"{entity}: triangles index vertices outside 0..{v.shape[0] - 1}")
        kwargs: dict[str, Any] = {}
        if colours is not None:
            kwargs["vertex_colors"] = _as_rgb(colours, v.shape[0], entity)
        if v.shape[0] and self._origin is None:
            self.set_origin(np.floor(v.min(axis=0)))
        o = self._world_origin()
        self._log(
            entity,
            rr.Mesh3D(
                vertex_positions=(v - o).astype(np.float32),
                triangle_indices=t.astype(np.uint32),
                **kwargs,
            ),
            static=True,
        )
        return int(t.shape[0])

    def log_image(self, entity: str, image: np.ndarray) -> tuple[int, int]:
        """Log a 2-D image (static): (H, W) uint8 grey or (H, W, 3) uint8 RGB."""
        self._check_open()
        _check_entity(entity)
        a = np.asarray(image)
        if a.dtype != np.uint8 or a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] != 3):
            raise ValueError(
                f"{entity}: image must be (H, W) or (H, W, 3) uint8, got {a.shape} {a.dtype}"
            )
        self._log(entity, rr.Image(a), static=True)
        return int(a.shape[0]), int(a.shape[1])

    def log_shading(
        self,
        entity: str,
        shade: np.ndarray,
        *,
        nodata: np.ndarray | None = None,
        flat: int = 180,
    ) -> tuple[int, int]:
        """Log a hillshade (grey (H, W) uint8) as a shading layer over its parent's
        image (static): slopes darker than ``flat`` (the shade of level ground, 255 sin
        45 deg) are drawn in translucent black, brighter ones in translucent white,
        level ground fully transparent, so the colours underneath keep their hue;
        ``nodata`` cells (a (H, W) bool mask) are opaque grey."""
        self._check_open()
        _check_entity(entity)
        a = np.asarray(shade)
        if a.dtype != np.uint8 or a.ndim != 2 or min(a.shape) < 2:
            raise ValueError(
                f"{entity}: shade must be (H, W) uint8, H and W >= 2, got {a.shape} {a.dtype}"
            )
        s = a.astype(np.float64)
        dark = np.clip((flat - s) / max(flat, 1), 0.0, 1.0)
        light = np.clip((s - flat) / max(255 - flat, 1), 0.0, 1.0)
        rgba = np.zeros((*a.shape, 4), np.uint8)
        rgba[..., :3] = np.where((light > 0)[..., None], 255, 0).astype(np.uint8)
        alpha = np.where(light > 0, 0.5 * light, 0.85 * dark)
        rgba[..., 3] = np.rint(255 * alpha).astype(np.uint8)
        if nodata is not None:
            m = np.asarray(nodata, dtype=bool)
            if m.shape != a.shape:
                raise ValueError(f"{entity}: nodata {m.shape} must have the shade's shape")
            rgba[m] = (_NODATA_GREY[0], _NODATA_GREY[1], _NODATA_GREY[2], 255)
        self._log(entity, rr.Image(rgba, color_model="RGBA", draw_order=1.0), static=True)
        return int(a.shape[0]), int(a.shape[1])

    def log_elevation(
        self,
        entity: str,
        z: np.ndarray,
        *,
        base: float,
        z_range: tuple[float, float] | None = None,
    ) -> tuple[float, float] | None:
        """Log a raster of heights as a depth image in metres (static), coloured by height.

        The viewer shows a depth image's values in metres on hover and colours them
        with a colormap; depths must be positive, so the image holds ``z - base``
        (``base`` <= every height, e.g. the world origin's z: then the hover value
        is the height above the origin) and no-data cells (NaN) become 0, which the
        viewer leaves out.

        Parameters
        ----------
        entity : str
        z : ndarray, shape (H, W)
            Heights in metres (row 0 the image's top), NaN where there is no data.
        base : float
            The height subtracted (metres), <= every finite height.
        z_range : (float, float), optional
            Heights of the colormap's ends (default: the finite heights' range),
            e.g. one range for the DTM and the DSM so that their colours compare.

        Returns
        -------
        (float, float) or None
            The range of the logged values (metres above ``base``), None when the
            raster has no data (nothing logged).
        """
        self._check_open()
        _check_entity(entity)
        a = np.asarray(z, dtype=np.float64)
        if a.ndim != 2 or min(a.shape) < 2:
            raise ValueError(f"{entity}: z must be an (H, W) array, H and W >= 2, got {a.shape}")
        if not math.isfinite(float(base)):
            raise ValueError(f"{entity}: base = {base!r} must be finite")
        ok = np.isfinite(a)
        if not ok.any():
            return None
        if float(a[ok].min()) < float(base):
            raise ValueError(f"{entity}: base = {base!r} is above the lowest height {a[ok].min()}")
        lo, hi = (float(a[ok].min()), float(a[ok].max())) if z_range is None else z_range
        if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
            raise ValueError(f"{entity}: z_range = {z_range!r} must be finite with lo <= hi")
        # 0 is the viewer's "no depth": a height exactly at the base is lifted by 1 mm
        depth = np.where(ok, np.maximum(a - base, 1e-3), 0.0).astype(np.float32)
        rng = (lo - float(base), max(hi - float(base), lo - float(base) + 1e-3))
        self._log(
            entity,
            rr.DepthImage(depth, meter=1.0, colormap="viridis", depth_range=rng),
            static=True,
        )
        return rng

    def log_encoded_image(self, entity: str, path: str | os.PathLike[str]) -> None:
        """Log an image file (PNG, JPEG) as it is (static), e.g. ``confusion.png``."""
        self._check_open()
        _check_entity(entity)
        p = Path(path)
        if not p.is_file():
            raise ValueError(f"{entity}: {str(p)!r} is not a file")
        self._log(entity, rr.EncodedImage(path=p), static=True)

    def log_values(self, entity: str, values: dict[str, Any]) -> None:
        """Log named values (numbers, strings, or arrays of them) at an entity (static):
        the viewer's selection panel shows them when the entity is selected."""
        self._check_open()
        _check_entity(entity)
        clean = {str(k): v for k, v in values.items() if v is not None}
        if clean:
            self._log(entity, rr.AnyValues(**clean), static=True)

    def send_blueprint(self, blueprint: Any) -> None:
        """Send the viewer layout (a ``rerun.blueprint.Blueprint``) with the recording:
        the default and active layout of this application when the file is opened."""
        self._check_open()
        self._stream.send_blueprint(blueprint, make_active=True, make_default=True)

    # --- reports -------------------------------------------------------------

    def log_block_timings(
        self,
        entity: str,
        block_ids: np.ndarray,
        start_s: np.ndarray,
        seconds: np.ndarray,
        points: np.ndarray,
        states: Sequence[str],
    ) -> None:
        """Log per-block timings on the timelines ``block`` and ``job_time``.

        Each block is one row on the sequence timelines ``block`` and
        :data:`STEP_TIMELINE` (its id) and the duration timeline ``job_time`` (its start, seconds since the job
        started), sent column-wise (one ``send_columns`` per series). Series:

        ``<entity>/seconds``
            Wall time of each block that did not fail.
        ``<entity>/points_per_second``
            ``points / seconds`` of each block that did not fail and took > 0 s.
        ``<entity>/failed``
            Wall time of each failed block (red crosses).
        ``<entity>/events``
            A ``TextLog`` error per failed block ("block 17 failed ...").

        A block is failed when its state is in :data:`FAILED_STATES`
        (case-insensitive); other states count as done.

        Parameters
        ----------
        entity : str
            Entity path prefix, e.g. ``timings``.
        block_ids : ndarray, shape (N,), integer
            Block ids.
        start_s : ndarray, shape (N,)
            Start of each block, finite seconds >= 0 since the job started.
        seconds : ndarray, shape (N,)
            Wall time of each block, finite seconds >= 0.
        points : ndarray, shape (N,)
            Points processed by each block (>= 0).
        states : sequence of str, length N
            Final state of each block (e.g. "done", "failed").

        Raises
        ------
        ValueError
            Lengths differ or a value is out of range (names the block id).
        """
        self._check_open()
        _check_entity(entity)
        ids = np.asarray(block_ids)
        start = np.asarray(start_s, dtype=np.float64)
        secs = np.asarray(seconds, dtype=np.float64)
        npts = np.asarray(points, dtype=np.float64)
        st = [str(s) for s in states]
        if ids.ndim != 1 or not (ids.size == 0 or np.issubdtype(ids.dtype, np.integer)):
            raise ValueError(f"{entity}: block_ids must be a 1-D integer array")
        n = ids.size
        for name, arr in (("start_s", start), ("seconds", secs), ("points", npts)):
            if arr.shape != (n,):
                raise ValueError(f"{entity}: {name} has shape {arr.shape}; expected ({n},)")
            bad = ~(np.isfinite(arr) & (arr >= 0))
            if bad.any():
                i = int(np.flatnonzero(bad)[0])
                raise ValueError(
                    f"{entity}: {name} = {arr[i]!r} of block {int(ids[i])} must be finite and >= 0"
                )
        if len(st) != n:
            raise ValueError(f"{entity}: {len(st)} states for {n} blocks")
        if n == 0:
            return
        ids = ids.astype(np.int64)
        failed = np.array([s.lower() in FAILED_STATES for s in st], dtype=bool)
        ok = ~failed

        self._log(
            f"{entity}/seconds",
            rr.SeriesPoints(names=["seconds per block"], markers=["circle"], marker_sizes=[4.0]),
            static=True,
        )
        self._log(
            f"{entity}/points_per_second",
            rr.SeriesPoints(names=["points per second"], markers=["diamond"], marker_sizes=[4.0]),
            static=True,
        )
        if failed.any():
            self._log(
                f"{entity}/failed",
                rr.SeriesPoints(
                    names=["failed block (seconds)"],
                    colors=[_FAILED_COLOUR],
                    markers=["cross"],
                    marker_sizes=[6.0],
                ),
                static=True,
            )
        self._send_scalars(f"{entity}/seconds", ids[ok], start[ok], secs[ok])
        rate = ok & (secs > 0)
        self._send_scalars(
            f"{entity}/points_per_second", ids[rate], start[rate], npts[rate] / secs[rate]
        )
        self._send_scalars(f"{entity}/failed", ids[failed], start[failed], secs[failed])
        if failed.any():
            fidx = np.flatnonzero(failed)
            texts = [
                f"block {int(ids[i])} {st[i]} after {secs[i]:.3f} s "
                f"(started at {start[i]:.3f} s, {int(npts[i])} points)"
                for i in fidx
            ]
            self._send(
                f"{entity}/events",
                indexes=_time_columns(ids[fidx], start[fidx]),
                columns=rr.TextLog.columns(text=texts, level=["ERROR"] * len(texts)),
            )

    def log_series(
        self, entity: str, values: np.ndarray, *, name: str, timeline: str = "sweep"
    ) -> int:
        """Log one scalar per step on the sequence timeline ``timeline`` (0, 1, ...)
        and on :data:`STEP_TIMELINE`, e.g. the IGMM's log-likelihood per Gibbs sweep;
        non-finite values are left out. Returns the number of values logged."""
        self._check_open()
        _check_entity(entity)
        v = np.asarray(values, dtype=np.float64).reshape(-1)
        steps = np.flatnonzero(np.isfinite(v))
        self._log(entity, rr.SeriesLines(names=[name]), static=True)
        if steps.size:
            seq = steps.astype(np.int64)
            names = dict.fromkeys([timeline, STEP_TIMELINE])
            self._send(
                entity,
                indexes=[rr.TimeColumn(t, sequence=seq) for t in names],
                columns=rr.Scalars.columns(scalars=v[steps]),
            )
        return int(steps.size)

    def log_text(self, entity: str, text: str, *, markdown: bool = True) -> None:
        """Log a static text document, e.g. the job report summary.

        Parameters
        ----------
        entity : str
            Entity path, e.g. ``report``.
        text : str
            The document.
        markdown : bool, default True
            Render as markdown; False shows plain text.
        """
        self._check_open()
        _check_entity(entity)
        media = rr.MediaType.MARKDOWN if markdown else rr.MediaType.TEXT
        self._log(entity, rr.TextDocument(str(text), media_type=media), static=True)

    # --- internals -----------------------------------------------------------

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"the recording {str(self._path)!r} is closed")

    def _world_origin(self) -> np.ndarray:
        return np.zeros(3) if self._origin is None else self._origin

    def _log(self, entity: str, *archetypes: Any, static: bool = False) -> None:
        self._stream.log(entity, *archetypes, static=static, strict=True)
        self._entities.add(entity.strip("/"))

    def _send(self, entity: str, **kwargs: Any) -> None:
        self._stream.send_columns(entity, **kwargs)
        self._entities.add(entity.strip("/"))

    def _transform_for(
        self, entity: str, origin: np.ndarray | None, local_origin: np.ndarray
    ) -> rr.Transform3D | None:
        """The translation of a cloud with its own origin (or a reset when it has none now)."""
        if origin is not None:
            self._translated.add(entity)
            return rr.Transform3D(translation=local_origin - self._world_origin())
        if entity in self._translated:
            self._translated.discard(entity)
            return rr.Transform3D(translation=[0.0, 0.0, 0.0])
        return None

    def _send_scalars(
        self, entity: str, ids: np.ndarray, start: np.ndarray, values: np.ndarray
    ) -> None:
        if ids.size == 0:
            return
        self._send(
            entity,
            indexes=_time_columns(ids, start),
            columns=rr.Scalars.columns(scalars=values),
        )


# --- helpers -----------------------------------------------------------------


def _check_entity(entity: str) -> None:
    if not isinstance(entity, str) or not entity.strip("/"):
        raise ValueError(f"entity = {entity!r} must be a non-empty entity path")


def _as_origin(origin: Any, name: str) -> np.ndarray:
    o = np.asarray(origin, dtype=np.float64).reshape(-1)
    if o.shape != (3,) or not np.isfinite(o).all():
        raise ValueError(f"{name} = {origin!r} must be 3 finite numbers (x, y, z)")
    return o


def _as_rgb(rgb: np.ndarray, n: int, entity: str) -> np.ndarray:
    col = np.asarray(rgb)
    if col.shape != (n, 3):
        raise ValueError(f"{entity}: rgb has shape {col.shape}; expected ({n}, 3)")
    if col.dtype == np.uint8:
        return col
    if col.dtype == np.uint16:
        if n and int(col.max()) > 255:
            return (col >> 8).astype(np.uint8)
        return col.astype(np.uint8)
    raise TypeError(f"{entity}: rgb has dtype {col.dtype}; expected uint8 or uint16 (LAS)")


def _as_class_ids(class_ids: np.ndarray, n: int, entity: str) -> np.ndarray:
    ids = np.asarray(class_ids)
    if ids.shape != (n,):
        raise ValueError(f"{entity}: class_ids has shape {ids.shape}; expected ({n},)")
    if n == 0:
        return ids.astype(np.uint16)
    if not np.issubdtype(ids.dtype, np.integer):
        raise TypeError(f"{entity}: class_ids has dtype {ids.dtype}; expected integers")
    if int(ids.max()) > 65535:
        raise ValueError(f"{entity}: class id {int(ids.max())} exceeds 65535")
    out = ids.astype(np.uint16)
    if np.issubdtype(ids.dtype, np.signedinteger):
        out[ids < 0] = UNCLASSIFIED_CLASS_ID
    return out


def _line_positions(n: int, step: int) -> np.ndarray:
    """Division line indices 0, step, 2*step, ... plus the far border n."""
    idx = np.arange(0, n + 1, step)
    if idx[-1] != n:
        idx = np.append(idx, n)
    return idx


def _grid_strips(
    x0: float,
    y0: float,
    dx: float,
    dy: float,
    nx: int,
    ny: int,
    z: float,
    step_x: int,
    step_y: int,
    origin: np.ndarray,
) -> np.ndarray:
    """Grid lines as an (L, 2, 3) float32 array of two-point strips relative to ``origin``."""
    xs = x0 + _line_positions(nx, step_x) * dx
    ys = y0 + _line_positions(ny, step_y) * dy
    x1, y1 = x0 + nx * dx, y0 + ny * dy
    vertical = np.empty((xs.size, 2, 3))
    vertical[:, :, 0] = xs[:, None]
    vertical[:, 0, 1], vertical[:, 1, 1] = y0, y1
    horizontal = np.empty((ys.size, 2, 3))
    horizontal[:, :, 1] = ys[:, None]
    horizontal[:, 0, 0], horizontal[:, 1, 0] = x0, x1
    strips = np.concatenate([vertical, horizontal])
    strips[:, :, 2] = z
    return (strips - origin).astype(np.float32)


def _time_columns(ids: np.ndarray, start: np.ndarray) -> list[rr.TimeColumn]:
    return [
        rr.TimeColumn("block", sequence=ids),
        rr.TimeColumn(STEP_TIMELINE, sequence=ids),
        rr.TimeColumn("job_time", duration=start),
    ]
