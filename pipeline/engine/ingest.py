"""Streaming ingest of registered scans into ``tiles.zarr`` (thesis 5.5, divisions).

The inputs are read once, in chunks; memory is bounded by ``[ingest] memory_mb``,
``chunk_points`` and the shard length, never by the scan:

* the grid comes from the inputs' bounds (LAS headers, checked against the
  points; ASCII files are first parsed once into a binary staging file, which
  also gives their bounds and their colour/intensity scaling);
* points are ordered by a *stable* sort on the block-major division ordinal,
  so they keep their input order inside a division;
* within the memory budget the sort happens in memory (LAS records stream
  straight into the arrays) and every shard is written whole;
* beyond it, points are spilled in the same read into bucket files by division
  range (:class:`_BucketSpill`); each bucket is a contiguous run of the sorted
  arrays, sorted on its own and streamed to a whole-shard writer.

Every input point is stored exactly once, with its source file and index in it.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import itertools
import json
import os
import shutil
import time
import zlib
from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.config import JobConfig
from pipeline.engine.cluster import in_process
from pipeline.engine.ingest_cluster import (
    cluster_count,
    cluster_scatter,
    division_counts,
    plan_pieces,
)
from pipeline.engine.store import POINT_FIELDS, StoreURL, TileStore, parse_store
from pipeline.engine.tiling import Grid, make_grid
from pipeline.errors import InputError, StoreError
from pipeline.io.readers import (
    AsciiSource,
    AsciiStats,
    LasSource,
    PointChunk,
    Source,
    chunk_bounds,
    open_source,
)

__all__ = [
    "IngestResult",
    "check_output_frame",
    "content_hash",
    "ingest",
    "open_sources",
    "output_frame",
    "sources_fingerprint",
    "store_fields",
]


@dataclass
class IngestResult:
    store: TileStore
    reused: bool
    seconds: float
    points: int


def open_sources(paths: Sequence[str | os.PathLike[str]], config: JobConfig) -> list[Source]:
    """Open and check every input before any point is read."""
    if not paths:
        raise InputError("no input files given; pass one or more LAS/LAZ/ASCII scans")
    sources = [
        open_source(
            p,
            ascii_columns=config.ingest.ascii_columns,
            ascii_scale=config.ingest.ascii_scale,
            extra_points=config.ingest.extra_points,
        )
        for p in paths
    ]
    _check_crs([s for s in sources if s.info.kind == "las"])
    if len(sources) > 65535:
        raise InputError(f"{len(sources)} inputs given; at most 65535 files form one job")
    return sources


def _check_crs(las: Sequence[Source]) -> None:
    """Every LAS input of a job has the same CRS, or none has one."""
    if not any(s.info.crs_wkt for s in las):
        return  # no CRS anywhere: nothing to compare (and no pyproj import)
    import pyproj

    ref = las[0]
    ref_crs = pyproj.CRS.from_wkt(ref.info.crs_wkt) if ref.info.crs_wkt else None
    for s in las[1:]:
        crs = pyproj.CRS.from_wkt(s.info.crs_wkt) if s.info.crs_wkt else None
        if (crs is None) != (ref_crs is None) or (crs is not None and crs != ref_crs):

            def name(c: Any) -> str:
                return "no CRS" if c is None else repr(c.name)

            raise InputError(
                f"inputs {ref.info.path.name} ({name(ref_crs)}) and {s.info.path.name} "
                f"({name(crs)}) carry different CRSs; registered scans of one job must "
                "share one CRS (reproject or tag them first)"
            )


HEAD_BYTES = 1 << 16  # the part of a file hashed with SHA-256 (LAS header and VLRs)
_READ_BYTES = 1 << 22


def content_hash(path: str | os.PathLike[str]) -> str:
    """A digest of a file's whole content: SHA-256 of its first 64 KiB + CRC-32 of all of it.

    The store is reused only when its inputs' digests match, so an input edited
    in place (same size, mtime restored) is ingested again. CRC-32 (zlib,
    GIL released) runs at memory speed, a small share of an ingest that decodes
    the same bytes (benchmarks/README.md); any change of one to 32 consecutive
    bits is always caught, other changes with probability 1 - 2^-32.
    """
    crc = 0
    head = hashlib.sha256()
    with open(path, "rb") as fh:
        first = True
        while block := fh.read(_READ_BYTES):
            if first:
                head.update(block[:HEAD_BYTES])
                first = False
            crc = zlib.crc32(block, crc)
    return f"sha256:{head.hexdigest()[:32]}+crc32:{crc:08x}"


def sources_fingerprint(sources: Sequence[Source]) -> list[dict[str, Any]]:
    """Path, size, mtime and content digest of every input (hashed in parallel)."""

    paths = [s.info.path for s in sources]
    try:
        with ThreadPoolExecutor(max_workers=min(4, max(1, len(paths)))) as pool:
            digests = list(pool.map(content_hash, paths))
        stats = [p.stat() for p in paths]
    except OSError as exc:
        raise InputError(f"{exc.filename}: cannot read the input ({exc.strerror})") from exc
    return [
        {
            "path": str(p.resolve()),
            "size": st.st_size,
            "mtime_ns": st.st_mtime_ns,
            "content": d,
        }
        for p, st, d in zip(paths, stats, digests, strict=True)
    ]


def _fingerprint(sources: Sequence[Source], config: JobConfig) -> str:
    grid = config.grid.to_dict()
    if config.grid.block != 0:
        grid.pop("halo")  # the halo shapes the grid only through the automatic block size
    key = {
        "sources": sources_fingerprint(sources),
        "grid": grid,
        "ingest": config.ingest.to_dict(),
    }
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()


# ------------------------------------------------------------- output frame
_I32 = (-(2**31), 2**31 - 1)


def output_frame(
    sources: Sequence[Source], mins: np.ndarray
) -> tuple[np.ndarray, np.ndarray, str]:
    """(scales, offsets, origin) of the LAS frame ``points.laz`` is written in.

    The first LAS input's frame when there is one (its points keep their
    integers); else the ASCII scale (``[ingest] ascii_scale``) with the offsets
    at the floor of the job's minimum coordinates. ``pipeline.outputs`` writes
    the header from the same rule.
    """
    las = [s for s in sources if s.info.kind == "las"]
    if las:
        return (
            np.asarray(las[0].info.scales, dtype=np.float64),
            np.asarray(las[0].info.offsets, dtype=np.float64),
            f"the frame of the first LAS input {las[0].info.path}",
        )
    sc = float(sources[0].info.scales[0])
    return np.full(3, sc), np.floor(np.asarray(mins, dtype=np.float64)), "[ingest] ascii_scale"


def check_output_frame(sources: Sequence[Source], mins: np.ndarray, maxs: np.ndarray) -> None:
    """Every coordinate fits the int32 integers of the output's LAS frame.

    Raises
    ------
    InputError
        A coordinate is beyond what the frame can hold (named with its axis,
        value, the frame and the valid range), found at ingest, before any
        block runs, instead of in the LAS writer at the end of the job.
    """
    sc, of, origin = output_frame(sources, mins)
    for j, axis in enumerate("xyz"):
        lo_ok = of[j] + sc[j] * _I32[0]
        hi_ok = of[j] + sc[j] * _I32[1]
        lo_ok, hi_ok = min(lo_ok, hi_ok), max(lo_ok, hi_ok)  # a negative scale flips them
        for v in (float(mins[j]), float(maxs[j])):
            if not lo_ok <= v <= hi_ok:
                who = [
                    str(s.info.path)
                    for s in sources
                    if s.info.mins is not None
                    and s.info.maxs is not None
                    and not lo_ok <= float(s.info.mins[j]) <= float(s.info.maxs[j]) <= hi_ok
                ]
                fix = (
                    "raise [ingest] ascii_scale or fix the outlying points"
                    if origin == "[ingest] ascii_scale"
                    else "give the inputs one frame (e.g. with PDAL or laspy) or fix the "
                    "outlying points"
                )
                raise InputError(
                    f"{', '.join(who) or 'the inputs'}: {axis} = {v:.6g} does not fit the "
                    f"output's LAS frame ({origin}: scale {sc[j]:g}, offset {of[j]:.6g}), whose "
                    f"32-bit integers hold {axis} in [{lo_ok:.6g}, {hi_ok:.6g}]; {fix}"
                )


# ------------------------------------------------------------------ staging
class _StagedAscii(Source):
    """An ASCII source parsed once into a binary file of its raw columns.

    The same pass gives the count, the bounds and the file's RGB/intensity
    scaling (decided once per file, :class:`AsciiStats`); later passes read
    the binary file and convert with that scaling.
    """

    def __init__(self, src: AsciiSource, path: Path, chunk_points: int) -> None:
        info = src.info
        mins = np.full(3, np.inf)
        maxs = np.full(3, -np.inf)
        stats = AsciiStats()
        n = 0
        xyz_cols = [src.columns.index(c) for c in ("x", "y", "z")]
        with open(path, "wb") as fh:
            for start, raw in src.raw_chunks(chunk_points):
                xyz = raw[:, xyz_cols]
                ok = np.isfinite(xyz).all(axis=1)
                if not ok.all():
                    bad = int(np.flatnonzero(~ok)[0])
                    raise InputError(
                        f"{info.path}: point {start + bad} has non-finite coordinates "
                        f"{xyz[bad].tolist()}; every x, y, z must be a finite number"
                    )
                stats.update(src, raw)
                np.ascontiguousarray(raw, dtype="<f8").tofile(fh)
                mins = np.minimum(mins, xyz.min(axis=0))
                maxs = np.maximum(maxs, xyz.max(axis=0))
                n += raw.shape[0]
        src.set_scaling(stats.scaling(src))
        info.count = n
        info.mins, info.maxs = mins, maxs
        info.offsets = np.floor(mins)  # a LAS frame for the ASCII points
        super().__init__(info)
        self._src = src
        self._path = path

    def chunks(
        self, chunk_points: int, fields: tuple[str, ...] | None = None
    ) -> Iterator[PointChunk]:
        mm = np.memmap(self._path, dtype="<f8", mode="r").reshape(-1, self._src.ncols)
        try:
            for s in range(0, mm.shape[0], chunk_points):
                yield self._src.convert(s, np.array(mm[s : s + chunk_points]))
        finally:
            del mm


# ------------------------------------------------------------------- ingest
def store_fields(sources: Sequence[Source]) -> list[str]:
    """The point fields a store of these inputs holds (``tiles.zarr/points/``)."""
    fields = ["xyz"]
    if all(s.info.has_rgb for s in sources):
        fields.append("rgb")
    if all(s.info.has_intensity for s in sources):
        fields.append("intensity")
    if any(s.info.has_label for s in sources):
        fields.append("label")
    fields += ["source", "index"]
    return fields


def _spill_dtype(fields: Sequence[str]) -> np.dtype:

    spec: list[tuple[Any, ...]] = [("pos", "<i8")]
    for name in fields:
        dtype, tail = POINT_FIELDS[name]
        spec.append(
            (name, np.dtype(dtype).newbyteorder("<").str, tail)
            if tail
            else (name, np.dtype(dtype).newbyteorder("<").str)
        )
    return np.dtype(spec)


def _outside(
    grid: Grid, mins: np.ndarray, maxs: np.ndarray, amins: np.ndarray, amaxs: np.ndarray
) -> bool:
    """True when the points reach beyond the header bounds by half a division."""
    return bool(
        np.any(amins[:2] < mins[:2] - 0.5 * grid.dx)
        or np.any(amaxs[:2] > maxs[:2] + 0.5 * grid.dx)
    )


def _sorted_write(
    store: TileStore, loaded: dict[str, np.ndarray], order: np.ndarray, shard: int
) -> None:
    """Gather every field into division order and write it; fields in two threads."""

    def one(name: str) -> None:
        data = loaded.pop(name)
        sorted_field = np.take(data, order, axis=0)
        del data
        store.write_field_shards(name, sorted_field, shard)

    names = sorted(loaded, key=lambda k: -loaded[k].nbytes)
    with ThreadPoolExecutor(max_workers=2) as pool:
        for fut in [pool.submit(one, n) for n in names]:
            fut.result()


def _load_all(
    sources: Sequence[Source], fields: Sequence[str], n_hdr: int, chunk: int, grid: Grid
) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray]:
    """Every point of every source, in input order, into preallocated arrays.

    The division ordinals on ``grid`` are computed chunk by chunk while the
    chunk is still in cache; returns (fields, ordinals, mins, maxs).
    """

    out = {f: np.empty((n_hdr, *POINT_FIELDS[f][1]), dtype=POINT_FIELDS[f][0]) for f in fields}
    ordinal = np.empty(n_hdr, dtype=np.int64)

    def ordinals(sl: slice) -> None:
        xyz = out["xyz"][sl]
        ordinal[sl] = grid.division_ordinal(xyz[:, 0], xyz[:, 1])

    mins = np.full(3, np.inf)
    maxs = np.full(3, -np.inf)
    at = 0
    want = tuple(f for f in ("rgb", "intensity", "label") if f in fields)
    for si, s in enumerate(sources):
        if isinstance(s, LasSource):  # straight into the arrays: no chunk copies
            n, lo, hi = s.read_into(out, at, chunk, source_index=si, on_chunk=ordinals)
            mins, maxs = np.minimum(mins, lo), np.maximum(maxs, hi)
            at += n
            continue
        n_src = 0
        for ch in s.chunks(chunk, fields=want):
            n = len(ch)
            if at + n > n_hdr:
                raise InputError(
                    f"{s.info.path}: holds more points than its header says ({s.info.count}); "
                    "the header is wrong - rewrite the file (e.g. with laspy or PDAL)"
                )
            sl = slice(at, at + n)
            out["xyz"][sl] = ch.xyz
            if "rgb" in out:
                out["rgb"][sl] = ch.rgb
            if "intensity" in out:
                out["intensity"][sl] = ch.intensity
            if "label" in out:
                out["label"][sl] = ch.label if ch.label is not None else -1
            out["source"][sl] = si
            out["index"][sl] = np.arange(ch.start, ch.start + n)
            ordinals(sl)
            lo, hi = chunk_bounds(ch, s)
            mins = np.minimum(mins, lo)
            maxs = np.maximum(maxs, hi)
            at += n
            n_src += n
        if n_src == 0:
            raise InputError(f"{s.info.path}: no points; an input needs at least one")
    if at != n_hdr:
        raise InputError(f"read {at} points but the headers say {n_hdr}; an input is truncated")
    return out, ordinal, mins, maxs


def _grid_for(config: JobConfig, mins: np.ndarray, maxs: np.ndarray, n_points: int) -> Grid:
    g = config.grid
    bounds = (mins[0], mins[1], maxs[0], maxs[1])
    grid = make_grid(bounds, divisions=g.divisions, division_size=g.division_size, block=1)
    block = g.block or auto_block(grid, n_points, g.block_points, g.halo)
    return make_grid(bounds, divisions=g.divisions, division_size=g.division_size, block=block)


SMALL_JOB_BLOCKS = 4  # a small job still gets this many blocks (2 workers x 2) ...
MIN_BLOCK_POINTS = 25_000  # ... of at least this many points ...
SMALL_JOB_HALOS = 16.0  # ... and at least this many halos wide (the halo <= ~25 % of the work)


def _evened(b: int, n: int) -> int:
    """``ceil(n / ceil(n / b))``: the side that cuts ``n`` divisions into equal blocks."""
    per_row = -(-n // max(b, 1))
    return int(-(-n // per_row))


def auto_block(grid: Grid, n_points: int, block_points: int, halo: float) -> int:
    """Block side (divisions) for about ``block_points`` points per block on average.

    The mean density over the grid's area sets the block area (blocks are square in
    divisions: b^2 dx dy); both sides are at least four halos wide so the halo stays
    a small share of the work. A small job (under ``SMALL_JOB_BLOCKS x block_points``
    points) is cut into about :data:`SMALL_JOB_BLOCKS` blocks of at least
    :data:`MIN_BLOCK_POINTS` points so that every worker has work, where such
    blocks are at least :data:`SMALL_JOB_HALOS` halos wide (else the halos would
    cost more than the second worker gives; a narrow street scan stays one
    block). The side is then evened out over the grid's longer side, ``ceil(n /
    ceil(n / b))`` divisions, so that the last block of a row is not a sliver while
    the first holds most of the points (a 400-division grid at b = 327 gives 2
    blocks of 200, not 327 + 73).
    """
    cell = float(np.sqrt(grid.dx * grid.dy))
    thin = float(min(grid.dx, grid.dy))
    area = grid.nx * grid.dx * grid.ny * grid.dy
    n = max(int(n_points), 1)
    density = n / max(area, 1e-12)
    longest = max(grid.nx, grid.ny)

    def side(target: float) -> int:
        b = int(np.round(np.sqrt(target / density) / max(cell, 1e-12)))
        b = max(b, int(np.ceil(4.0 * halo / max(thin, 1e-12))))
        return int(np.clip(b, 1, min(longest, 1024)))

    b = side(block_points)
    small = max(n // SMALL_JOB_BLOCKS, MIN_BLOCK_POINTS)
    if small < block_points:
        bs = side(small)
        if bs * thin >= SMALL_JOB_HALOS * halo:
            b = bs
    return min(_evened(b, longest), 1024)


PLAN_TASKS = 4  # blocks are balanced for this many tasks at once
BLOCK_OVERHEAD_POINTS = 20_000  # a block task's fixed cost (~0.3 s), in points of work


def balanced_block(grid: Grid, counts: np.ndarray, halo: float) -> int:
    """The block side (divisions) near ``grid.bx`` whose blocks finish soonest.

    A scan whose points crowd near its stations (a tripod scan holds tens of
    thousands of points per division there) can put most of its points in one
    block of the mean-density side, which then runs alone while the other workers
    idle. From the division counts (``counts``, by ordinal of ``grid``), every side
    from 0.6x to 1x the current one (never larger: ``block_points`` bounds a task's
    memory; at least four halos wide, evened out over the grid) is scored by the
    makespan of :data:`PLAN_TASKS` parallel tasks:
    ``max(largest block, all points / PLAN_TASKS) x (1 + 2 halo / width + 2 halo /
    height)`` plus
    :data:`BLOCK_OVERHEAD_POINTS` per block / PLAN_TASKS; the best side wins (ties:
    the larger). It depends only on the points and the config, never on the
    machine, so the same job gives the same blocks everywhere.
    """
    b0 = int(grid.bx)
    longest = max(grid.nx, grid.ny)
    bmin = max(1, int(np.ceil(4.0 * halo / min(grid.dx, grid.dy))))
    ix, iy = grid.ordinal_cells()
    cell = np.zeros((grid.ny, grid.nx), dtype=np.float64)
    cell[iy, ix] = counts
    total = float(cell.sum())
    if total == 0 or longest <= 1:
        return b0
    lo, hi = max(bmin, int(0.6 * b0)), b0  # never larger: block_points bounds a task's memory
    cands = {b0}
    for b in range(lo, hi + 1, max(1, (hi - lo) // 64)):
        if (e := _evened(b, longest)) >= lo:
            cands.add(e)

    def score(b: int) -> float:
        sums = np.add.reduceat(np.add.reduceat(cell, np.arange(0, grid.ny, b), axis=0),
                               np.arange(0, grid.nx, b), axis=1)  # fmt: skip
        f = 1.0 + 2.0 * halo / (b * grid.dx) + 2.0 * halo / (b * grid.dy)
        busy = max(float(sums.max()), total / PLAN_TASKS) * f
        return busy + np.count_nonzero(sums) * BLOCK_OVERHEAD_POINTS / PLAN_TASKS

    scores = {b: score(b) for b in sorted(cands) if b >= bmin or b == b0}
    best = min(scores.values())
    if scores.get(b0, np.inf) <= best * 1.02:  # keep the planned side unless clearly worse
        return b0
    return max(b for b, v in scores.items() if v == best)


def _ingest_on_cluster(config: JobConfig, client: Any, all_las: bool, n_points: int) -> bool:
    """Whether the cluster's workers ingest (``[ingest] on_cluster``)."""
    mode = config.ingest.on_cluster
    if client is None or not all_las or mode == "never" or in_process(client):
        return False
    if mode == "always":
        return True
    return config.graph.scheduler is not None and n_points >= config.ingest.cluster_points


def _balanced(config: JobConfig, grid: Grid, counts: np.ndarray, n_points: int) -> Grid:
    """``grid`` with the block side that balances the blocks' points
    (:func:`balanced_block`) for an auto-sized job of at least
    ``SMALL_JOB_BLOCKS x block_points`` points (a small one is split already)."""
    if config.grid.block or n_points < SMALL_JOB_BLOCKS * config.grid.block_points:
        return grid
    b = balanced_block(grid, counts, config.grid.halo)
    return grid if b == grid.bx else replace(grid, bx=b, by=b)


def ingest(
    paths: Sequence[str | os.PathLike[str]],
    store_path: str | os.PathLike[str] | StoreURL,
    config: JobConfig,
    *,
    sources: Sequence[Source] | None = None,
    log: Any = None,
    client: Any = None,
    staging: str | os.PathLike[str] | None = None,
    attrs: dict[str, Any] | None = None,
) -> IngestResult:
    """Tile the inputs into ``store_path`` (reusing a complete store of the same job).

    Parameters
    ----------
    paths : sequence of path
        Registered scans forming one job, in output order.
    store_path : path or URL
        Where ``tiles.zarr`` goes: a local path or a store URL
        (:func:`pipeline.engine.store.parse_store`).
    config : JobConfig
        Grid and ingest settings.
    sources : sequence of Source, optional
        Already opened sources (from :func:`open_sources`).
    log : callable, optional
        Receives progress lines.
    client : distributed.Client, optional
        The job's cluster: its workers ingest LAS/LAZ inputs
        (:mod:`pipeline.engine.ingest_cluster`) as ``[ingest] on_cluster`` says,
        never when they are threads of this process; the store is the same
        either way.
    staging : path, optional
        The local scratch folder of the two passes (default: ``tiles.zarr.staging``
        beside a local store; a store URL needs one).
    attrs : dict, optional
        More attributes of a new store (the job's ``owner`` record).
    """
    t0 = time.perf_counter()
    say = log or (lambda *_: None)
    srcs = list(sources) if sources is not None else open_sources(paths, config)
    fp = _fingerprint(srcs, config)
    store_path = parse_store(store_path)
    if TileStore.exists(store_path):
        try:
            old = TileStore.open(store_path, mode="r+")
            if old.complete and old.attrs.get("fingerprint") == fp:
                for s, d in zip(srcs, old.attrs["sources"], strict=True):
                    if isinstance(s, AsciiSource) and "scaling" in d:
                        s.set_scaling(d["scaling"])
                say(f"ingest: reusing complete store {store_path}")
                return IngestResult(old, True, time.perf_counter() - t0, old.n_points)
        except Exception:
            pass  # an unreadable or foreign store is rebuilt below
    chunk = config.ingest.chunk_points
    if staging is not None:
        tmp = Path(staging)
    elif isinstance(store_path, Path):
        tmp = store_path.parent / (store_path.name + ".staging")
    else:
        raise ValueError(f"ingest into {store_path}: a store URL needs a local staging folder")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    try:
        staged: list[Source] = []
        for i, s in enumerate(srcs):
            if s.info.kind == "las":
                staged.append(s)
            else:
                say(f"ingest: parsing {s.info.path.name}")
                assert isinstance(s, AsciiSource)
                staged.append(_StagedAscii(s, tmp / f"source_{i:05d}.bin", chunk))
        mins = np.min([np.asarray(s.info.mins) for s in staged], axis=0)
        maxs = np.max([np.asarray(s.info.maxs) for s in staged], axis=0)
        n_hdr = int(sum(int(s.info.count or 0) for s in staged))
        fields = store_fields(staged)
        row_bytes = _spill_dtype(fields).itemsize - 8
        # one read of the inputs when they fit the budget (rows + ordinal + order + two fields)
        in_memory = n_hdr * (row_bytes + 44) <= config.ingest.memory_mb * 2**20
        las = [s for s in staged if isinstance(s, LasSource)]
        on_cluster = _ingest_on_cluster(config, client, len(las) == len(staged), n_hdr)
        in_memory = in_memory and not on_cluster
        loaded: dict[str, np.ndarray] = {}
        if in_memory:
            grid = _grid_for(config, mins, maxs, n_hdr)
            loaded, ordinal, amins, amaxs = _load_all(staged, fields, n_hdr, chunk, grid)
            if _outside(grid, mins, maxs, amins, amaxs):
                grid = _grid_for(config, amins, amaxs, n_hdr)  # the headers' bounds were wrong
                ordinal = grid.division_ordinal(loaded["xyz"][:, 0], loaded["xyz"][:, 1])
            counts = np.bincount(ordinal, minlength=grid.n_divisions)
            new = _balanced(config, grid, counts, n_hdr)
            if new is not grid:
                ix, iy = grid.ordinal_cells()
                ordinal = new.ordinal(ix, iy)[ordinal]
                counts = np.bincount(ordinal, minlength=new.n_divisions)
                grid = new
        elif on_cluster:
            # three rounds of tasks over pieces of the files (pipeline.engine.ingest_cluster)
            pieces = plan_pieces(las, chunk)
            say(f"ingest: {len(pieces)} pieces of the inputs on the cluster")
            tc = time.perf_counter()
            grid = _grid_for(config, mins, maxs, n_hdr)
            per_piece, amins, amaxs = cluster_count(client, las, pieces, grid, chunk)
            if _outside(grid, mins, maxs, amins, amaxs):
                grid = _grid_for(config, amins, amaxs, n_hdr)  # wrong headers: count again
                per_piece, amins, amaxs = cluster_count(client, las, pieces, grid, chunk)
            rounds: dict[str, float] = {"pieces": len(pieces), "count": time.perf_counter() - tc}
            counts, _ = division_counts(per_piece, grid)
            grid = _balanced(config, grid, counts, n_hdr)
            counts, ord_of_cell = division_counts(per_piece, grid)
        else:
            # one read of the inputs into division-range buckets on disk
            budget_rows = max(4096, config.ingest.memory_mb * 2**20 // (row_bytes + 44))
            spill = _BucketSpill(tmp / "buckets", fields, budget_rows)
            grid = _grid_for(config, mins, maxs, n_hdr)
            counts, amins, amaxs = spill.read(staged, grid, chunk, n_hdr)
            if _outside(grid, mins, maxs, amins, amaxs):
                grid = _grid_for(config, amins, amaxs, n_hdr)  # wrong headers: read again
                counts, amins, amaxs = spill.read(staged, grid, chunk, n_hdr)
        check_output_frame(staged, amins, amaxs)  # before any block runs
        n_total = int(counts.sum())
        offsets = np.zeros(grid.n_divisions + 1, dtype=np.int64)
        np.cumsum(counts, out=offsets[1:])
        attrs = {
            "fingerprint": fp,
            "sources": [s.info.to_dict() for s in staged],
            "source_counts": [int(s.info.count or 0) for s in staged],
            "config": config.to_dict(),
            "bounds": {"mins": amins.tolist(), "maxs": amaxs.tolist()},
            "crs_wkt": next((s.info.crs_wkt for s in staged if s.info.crs_wkt), None),
            **(attrs or {}),
        }
        store = TileStore.create(
            store_path,
            grid=grid,
            n_points=n_total,
            fields=fields,
            shard_points=config.ingest.zarr_chunk,
            attrs=attrs,
        )
        store.write_offsets(offsets)
        shard = int(store.attrs["shard_points"])
        if in_memory:
            # a stable sort by division keeps input order inside each division
            order = np.argsort(ordinal, kind="stable")
            del ordinal
            _sorted_write(store, loaded, order, shard)
            del order
        elif on_cluster:
            rounds |= cluster_scatter(
                client, store, las, pieces, per_piece, ord_of_cell, offsets, chunk
            )
        else:
            spill.write(store, offsets, shard)
        stats: dict[str, Any] = {
            "points": n_total,
            "seconds": round(time.perf_counter() - t0, 3),
            "nonempty_divisions": int(np.count_nonzero(counts)),
            "max_division_points": int(counts.max(initial=0)),
            "on_cluster": bool(on_cluster),
        }
        if on_cluster:
            stats["rounds"] = {k: round(v, 3) for k, v in rounds.items()}
        store.mark_complete(stats)
        return IngestResult(store, False, time.perf_counter() - t0, n_total)
    except OSError as exc:
        where = Path(exc.filename) if exc.filename else None
        mine = [tmp, store_path] if isinstance(store_path, Path) else [tmp]
        if where is not None and not any(
            where.resolve().is_relative_to(d.resolve()) for d in mine
        ):
            raise  # an input or another path: the CLI names it
        raise StoreError(
            f"{store_path}: cannot write the store ({exc.strerror or exc}); free space on "
            "that disk (or choose another --out) and re-run"
        ) from exc
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _positions(d: np.ndarray, cursor: np.ndarray, n_div: int) -> np.ndarray:
    """Final sorted positions of a chunk's points; advances the per-division cursor.

    Stable: points of one division keep their input order, across chunks too.
    """
    n = d.shape[0]
    order = np.argsort(d, kind="stable")
    sd = d[order]
    run_start = np.flatnonzero(np.r_[True, sd[1:] != sd[:-1]])
    run_len = np.diff(np.r_[run_start, n])
    rank = np.arange(n) - np.repeat(run_start, run_len)
    pos = np.empty(n, dtype=np.int64)
    pos[order] = cursor[sd] + rank
    cursor += np.bincount(d, minlength=n_div)
    return pos


class _ShardWriter:
    """Writes runs of rows in store order, field by field, in whole shards.

    A run (a bucket's rows) is handed over as, for every field, a function giving
    its rows ``i:j`` in store order (:meth:`write_run`); they are gathered and
    written one shard at a time, and the tail short of a shard is carried to the
    next run. The writer holds at most a shard of every field (the tail) and one
    shard of one field at a time, never a copy of the run.
    """

    def __init__(self, store: TileStore, fields: Sequence[str], shard: int) -> None:
        self.store = store
        self.fields = list(fields)
        self.shard = shard
        self.tail: dict[str, np.ndarray] = {}  # rows at..at+n_tail of every field
        self.n_tail = 0
        self.at = 0  # rows before are written (a multiple of the shard)

    def write_run(self, n: int, rows_of: Any) -> None:
        """Append ``n`` rows; ``rows_of(field)`` returns ``get(i, j)`` -> rows ``i:j``.

        ``rows_of`` is called once per field, in turn, so a caller may load one
        field at a time.
        """
        if n == 0:
            return
        c, sh = self.n_tail, self.shard
        full = (c + n) // sh * sh  # rows of tail + run that fill whole shards
        for f in self.fields:
            get = rows_of(f)
            for lo in range(0, full, sh):
                if lo == 0 and c:
                    rows = np.concatenate([self.tail.pop(f), get(0, sh - c)])
                else:
                    rows = get(lo - c, lo + sh - c)
                self.store.write_ranges(self.at + lo, {f: rows})
                del rows
            rest = np.array(get(max(full - c, 0), n))  # a copy: the caller's data goes
            old = self.tail.pop(f, None)
            self.tail[f] = rest if old is None else np.concatenate([old, rest])
            del get, rest, old
        self.at += full
        self.n_tail = c + n - full

    def close(self) -> int:
        if self.n_tail:
            self.store.write_ranges(self.at, {f: self.tail.pop(f) for f in self.fields})
            self.at += self.n_tail
            self.n_tail = 0
        return self.at


_RESPILL_ROWS = 1 << 20  # rows of a bucket re-spilled at a time


@functools.cache
def _malloc_trim() -> Any:
    try:
        return ctypes.CDLL(None).malloc_trim  # glibc
    except (AttributeError, OSError):
        return None


def _trim_heap() -> None:
    """Give the freed pages of the malloc heaps back to the OS (glibc; elsewhere a no-op).

    The zarr codec threads encode a shard's inner chunks in malloc arenas of their
    own; without this their freed buffers stay resident and the spill's RSS creeps
    up bucket by bucket, with the number of buckets (the scan's size).
    """
    trim = _malloc_trim()
    if trim is not None:
        trim(0)


class _BucketSpill:
    """Scatter through disk with one read of the inputs.

    Points are appended, in input order, to bucket files by division-ordinal
    range (one file per bucket and field). Each bucket then holds a contiguous
    run of the sorted arrays: it is loaded, stably sorted by division and
    streamed to a :class:`_ShardWriter`. A bucket larger than the memory budget
    is split again by the (now known) division counts; a single division
    larger than the budget is already in order and is streamed in pieces.
    """

    def __init__(self, root: Path, fields: Sequence[str], budget_rows: int) -> None:

        self.root = root
        self.fields = list(fields)
        self.budget_rows = int(budget_rows)
        self.spec = {"div": ("int64", ()), **{f: POINT_FIELDS[f] for f in fields}}
        self._handles: dict[Path, Any] = {}
        self._n = 0

    # -- files
    def _path(self, bucket: str, name: str) -> Path:
        return self.root / f"{bucket}_{name}.bin"

    def _append(self, path: Path, data: np.ndarray) -> None:
        fh = self._handles.get(path)
        if fh is None:
            if len(self._handles) >= 512:  # bound the open files
                self._close_all()
            fh = self._handles[path] = open(path, "ab")
        np.ascontiguousarray(data).tofile(fh)

    def _close_all(self) -> None:
        for h in self._handles.values():
            h.close()
        self._handles.clear()

    def _load(self, bucket: str, name: str, row0: int = 0, rows: int = -1) -> np.ndarray:
        dtype, tail = self.spec[name]
        per = int(np.prod(tail)) if tail else 1
        item = np.dtype(dtype).itemsize * per
        count = -1 if rows < 0 else rows * per
        a = np.fromfile(self._path(bucket, name), dtype=dtype, count=count, offset=row0 * item)
        return a.reshape(-1, *tail) if tail else a

    def _spill(
        self, bucket_of: np.ndarray, names: list[str], prefix: str, cols: dict[str, np.ndarray]
    ) -> None:
        order = np.argsort(bucket_of, kind="stable")
        bs = bucket_of[order]
        cuts = np.flatnonzero(np.r_[True, bs[1:] != bs[:-1], True])
        for name in names:
            col = np.take(cols.pop(name), order, axis=0)
            for a, b in itertools.pairwise(cuts):
                self._append(self._path(f"{prefix}{int(bs[a]):05d}", name), col[a:b])

    # -- pass
    def read(
        self, sources: Sequence[Source], grid: Grid, chunk: int, n_hdr: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self.root.exists():
            shutil.rmtree(self.root)
        self.root.mkdir(parents=True)
        n_div = grid.n_divisions
        nb = int(np.clip(np.ceil(4 * n_hdr / self.budget_rows), 1, 256))
        self.edges = np.unique(np.linspace(0, n_div, nb + 1).round().astype(np.int64))
        counts = np.zeros(n_div, dtype=np.int64)
        mins = np.full(3, np.inf)
        maxs = np.full(3, -np.inf)
        want = tuple(f for f in ("rgb", "intensity", "label") if f in self.fields)
        names = ["div", *self.fields]
        try:
            for si, s in enumerate(sources):
                n_src = 0
                for ch in s.chunks(chunk, fields=want):
                    n = len(ch)
                    d = grid.division_ordinal(ch.xyz[:, 0], ch.xyz[:, 1])
                    counts += np.bincount(d, minlength=n_div)
                    lo, hi = chunk_bounds(ch, s)
                    mins, maxs = np.minimum(mins, lo), np.maximum(maxs, hi)
                    cols: dict[str, np.ndarray] = {"div": d, "xyz": ch.xyz}
                    if "rgb" in self.fields:
                        cols["rgb"] = (
                            np.asarray(ch.rgb)
                            if ch.rgb is not None
                            else np.zeros((n, 3), np.uint16)
                        )
                    if "intensity" in self.fields:
                        cols["intensity"] = (
                            np.asarray(ch.intensity)
                            if ch.intensity is not None
                            else np.zeros(n, np.uint16)
                        )
                    if "label" in self.fields:
                        cols["label"] = (
                            ch.label if ch.label is not None else np.full(n, -1, np.int32)
                        )
                    cols["source"] = np.full(n, si, dtype=np.uint16)
                    cols["index"] = np.arange(ch.start, ch.start + n, dtype=np.int64)
                    b = np.searchsorted(self.edges, d, side="right") - 1
                    self._spill(b, names, "b", cols)
                    n_src += n
                if n_src == 0:
                    raise InputError(f"{s.info.path}: no points; an input needs at least one")
        finally:
            self._close_all()
        self._n = int(counts.sum())
        return counts, mins, maxs

    # -- write
    def write(self, store: TileStore, offsets: np.ndarray, shard: int) -> None:
        writer = _ShardWriter(store, self.fields, shard)
        _trim_heap()  # the read pass's chunks
        for k in range(len(self.edges) - 1):
            lo_d, hi_d = int(self.edges[k]), int(self.edges[k + 1])
            self._emit(f"b{k:05d}", lo_d, hi_d, offsets, writer)
            _trim_heap()
        written = writer.close()
        shutil.rmtree(self.root, ignore_errors=True)
        if written != self._n:
            raise InputError(f"internal: wrote {written} sorted points of {self._n}")

    def _emit(
        self, bucket: str, lo_d: int, hi_d: int, offsets: np.ndarray, writer: _ShardWriter
    ) -> None:
        n_rows = int(offsets[hi_d] - offsets[lo_d])
        if n_rows == 0:
            return
        names = ["div", *self.fields]
        if n_rows <= self.budget_rows:
            div = self._load(bucket, "div")
            if hi_d - lo_d <= 1 << 16:  # the same stable order, by a radix sort
                div = (div - lo_d).astype(np.uint16)
            order = np.argsort(div, kind="stable")  # input order kept inside a division
            del div

            def sorted_rows(f: str) -> Any:
                data = self._load(bucket, f)
                return lambda i, j: np.take(data, order[i:j], axis=0)

            writer.write_run(n_rows, sorted_rows)
            del order
        elif hi_d - lo_d == 1:  # one division larger than the budget: already in order

            def file_rows(f: str) -> Any:
                return lambda i, j: self._load(bucket, f, i, j - i)

            writer.write_run(n_rows, file_rows)
        else:  # split by the division counts, re-spill, recurse
            cum = offsets[lo_d : hi_d + 1] - offsets[lo_d]
            step = max(1, self.budget_rows // 2)
            cuts = np.searchsorted(cum, np.arange(step, n_rows, step), side="left")
            sub = np.unique(np.r_[0, np.clip(cuts, 1, hi_d - lo_d - 1), hi_d - lo_d]) + lo_d
            piece = max(1, min(self.budget_rows // 2, _RESPILL_ROWS))
            try:
                for r0 in range(0, n_rows, piece):
                    cols = {nm: self._load(bucket, nm, r0, piece) for nm in names}
                    b = np.searchsorted(sub, cols["div"], side="right") - 1
                    self._spill(b, list(names), f"{bucket}_", cols)
            finally:
                self._close_all()
            for j in range(len(sub) - 1):
                self._emit(f"{bucket}_{j:05d}", int(sub[j]), int(sub[j + 1]), offsets, writer)
        for nm in names:
            self._path(bucket, nm).unlink(missing_ok=True)
