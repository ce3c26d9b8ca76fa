"""Ingest on the Dask cluster: the two-pass scatter of :mod:`pipeline.engine.ingest`
as tasks over pieces of the input files (issue 22; thesis 5.5, divisions).

The LAS/LAZ inputs are cut into *pieces* of ``[ingest] chunk_points`` records
(a LAZ piece starts where ``laspy`` seeks to, at its compressed chunk). Three
rounds of tasks, the driver holding only per-division counts between them:

1. **count** (one task per piece): the piece's X/Y/Z only, its points per
   division (row-major cell ids, sparse) and its bounds;
2. **scatter** (one task per piece): the driver has turned the counts into the
   store's CSR offsets and, for every piece, the first store row of its points in
   each division (earlier pieces first, so points keep their input order inside a
   division, exactly as the driver's own stable sort); the task reads the piece
   again, puts its rows in store order and writes them, with their store rows,
   packed into one array of its own, ``staging/<piece>``, of the store;
3. **shard** (one task per shard of the point arrays): gathers the rows of every
   piece that fall in its shard (a contiguous run of each piece's staging) and
   writes the shard whole, so that no two tasks ever write into one shard (the
   decision in ``architecture.md``: a shared shard lost data).

The staging group is removed before the store is marked complete. The store is
the same, byte for byte in every point array, as the one the driver's ingest
writes (tested), and every point is checked in: each shard task counts that its
rows are filled exactly once.
"""

from __future__ import annotations

import os
import socket
import time
import uuid
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.engine.store import POINT_FIELDS, TileStore
from pipeline.engine.tiling import Grid
from pipeline.errors import InputError, StoreError
from pipeline.io.readers import LasSource, chunk_bounds

__all__ = ["Piece", "cluster_count", "cluster_scatter", "plan_pieces"]

STAGING = "staging"
_STAGING_CHUNK = 1 << 16  # rows per chunk of a staging array (a shard reads a run of them)


@dataclass(frozen=True)
class Piece:
    """Records ``first:stop`` of input ``source`` (its index in the job), a file of
    ``size`` bytes on the driver (-1: not checked)."""

    source: int
    first: int
    stop: int
    size: int = -1

    @property
    def n(self) -> int:
        return self.stop - self.first


def plan_pieces(sources: Sequence[LasSource], piece_points: int) -> list[Piece]:
    """Cut every input into pieces of at most ``piece_points`` records, in job order."""
    out: list[Piece] = []
    step = max(int(piece_points), 1)
    for si, s in enumerate(sources):
        n = int(s.info.count or 0)
        if n == 0:
            raise InputError(f"{s.info.path}: no points; an input needs at least one")
        size = os.stat(s.info.path).st_size
        out.extend(Piece(si, a, min(a + step, n), size) for a in range(0, n, step))
    return out


def _chunk_step(piece: Piece, chunk: int) -> int:
    return max(1, min(int(chunk), piece.n))


def _reachable(src: LasSource, want: int) -> None:
    """The input is at its path on this worker, with the size the driver saw."""
    try:
        size = os.stat(src.info.path).st_size
    except OSError as exc:
        raise InputError(
            f"{src.info.path}: not readable on the worker on {socket.gethostname()} "
            f"({exc.strerror or exc}); a job of at least [ingest] cluster_points points is "
            "ingested by the workers, which need the inputs at the same path (a shared "
            "file system), or set [ingest] cluster_points above the job's points"
        ) from exc
    if want >= 0 and size != want:
        raise InputError(
            f"{src.info.path}: {size} bytes on the worker on {socket.gethostname()}, "
            f"{want} on the driver; the workers must see the same files"
        )


def count_piece(
    src: LasSource, piece: Piece, grid: dict[str, Any], chunk: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Task: (cells, counts, mins, maxs) of one piece.

    ``cells`` are the row-major ids ``iy * nx + ix`` of the divisions the piece's
    points fall in (sorted, unique) and ``counts`` their points; the bounds come
    from the records' raw integers.
    """
    _reachable(src, piece.size)
    g = Grid.from_dict(grid)
    parts: list[np.ndarray] = []
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    n = 0
    for ch in src.chunks(_chunk_step(piece, chunk), fields=(), first=piece.first, stop=piece.stop):
        ix, iy = g.division_cells(ch.xyz[:, 0], ch.xyz[:, 1])
        parts.append(iy * g.nx + ix)
        a, b = chunk_bounds(ch, src)
        lo, hi = np.minimum(lo, a), np.maximum(hi, b)
        n += len(ch)
    if n != piece.n:
        raise InputError(
            f"{src.info.path}: read {n} of the records {piece.first}..{piece.stop - 1}; "
            "the file is truncated or its header is wrong"
        )
    cells, counts = np.unique(np.concatenate(parts), return_counts=True)
    return cells.astype(np.int64), counts.astype(np.int64), lo, hi


def cluster_count(
    client: Any,
    sources: Sequence[LasSource],
    pieces: Sequence[Piece],
    grid: Grid,
    chunk: int,
) -> tuple[list[tuple[np.ndarray, np.ndarray]], np.ndarray, np.ndarray]:
    """Round 1 on the cluster: per piece (cells, counts); the points' mins and maxs."""
    gd = grid.to_dict()
    tok = uuid.uuid4().hex[:12]  # a key of its own: a second count must not reuse the first's
    futs = [
        client.submit(count_piece, sources[p.source], p, gd, chunk, pure=False,
                      key=f"ingest-count-{tok}-{i}")
        for i, p in enumerate(pieces)
    ]  # fmt: skip
    res = client.gather(futs)
    mins = np.min([r[2] for r in res], axis=0)
    maxs = np.max([r[3] for r in res], axis=0)
    return [(r[0], r[1]) for r in res], mins, maxs


def division_counts(
    per_piece: Sequence[tuple[np.ndarray, np.ndarray]], grid: Grid
) -> tuple[np.ndarray, np.ndarray]:
    """(counts by ordinal of ``grid``, the ordinal of every row-major cell)."""
    ix, iy = grid.ordinal_cells()
    ord_of_cell = np.empty(grid.n_divisions, dtype=np.int64)
    ord_of_cell[iy * grid.nx + ix] = np.arange(grid.n_divisions)
    counts = np.zeros(grid.n_divisions, dtype=np.int64)
    for cells, c in per_piece:
        np.add.at(counts, ord_of_cell[cells], c)
    return counts, ord_of_cell


def piece_starts(
    per_piece: Sequence[tuple[np.ndarray, np.ndarray]],
    ord_of_cell: np.ndarray,
    offsets: np.ndarray,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """For every piece: its divisions (ordinals, sorted) and the store row of its
    first point in each; earlier pieces' points of a division come first."""
    running = offsets[:-1].copy()
    out = []
    for cells, c in per_piece:
        o = ord_of_cell[cells]
        k = np.argsort(o)
        o, c = o[k], c[k]
        out.append((o, running[o].copy()))
        running[o] += c
    if not np.array_equal(running, offsets[1:]):  # pragma: no cover - an internal invariant
        raise StoreError("internal: the pieces' counts do not add up to the store's offsets")
    return out


def scatter_piece(
    store_path: str,
    src: LasSource,
    si: int,
    pi: int,
    piece: Piece,
    grid: dict[str, Any],
    fields: Sequence[str],
    divs: np.ndarray,
    starts: np.ndarray,
    shard_edges: np.ndarray,
    chunk: int,
) -> np.ndarray:
    """Task: the piece's rows in store order into ``staging/<pi>/``; returns, per
    shard edge, the first staging row at or past it (``searchsorted``)."""
    g = Grid.from_dict(grid)
    want = tuple(f for f in ("rgb", "intensity", "label") if f in fields)
    n_all = piece.n
    cols = {f: np.empty((n_all, *POINT_FIELDS[f][1]), dtype=POINT_FIELDS[f][0]) for f in fields}
    d = np.empty(n_all, dtype=np.int64)
    at = 0
    for ch in src.chunks(_chunk_step(piece, chunk), fields=want, first=piece.first,
                         stop=piece.stop):  # fmt: skip
        n = len(ch)
        if at + n > n_all:
            break
        sl = slice(at, at + n)
        cols["xyz"][sl] = ch.xyz
        if "rgb" in cols:
            cols["rgb"][sl] = ch.rgb if ch.rgb is not None else 0
        if "intensity" in cols:
            cols["intensity"][sl] = ch.intensity if ch.intensity is not None else 0
        if "label" in cols:
            cols["label"][sl] = ch.label if ch.label is not None else -1
        cols["source"][sl] = si
        cols["index"][sl] = np.arange(ch.start, ch.start + n)
        d[sl] = g.division_ordinal(ch.xyz[:, 0], ch.xyz[:, 1])
        at += n
    if at != n_all:
        raise InputError(
            f"{src.info.path}: read {at} of the records {piece.first}..{piece.stop - 1}; "
            "the file changed while the job read it, or it is truncated"
        )
    order = np.argsort(d, kind="stable")  # input order kept inside a division
    sd = d[order]
    k = np.searchsorted(divs, sd)
    k = np.minimum(k, divs.size - 1)
    run = np.flatnonzero(np.r_[True, sd[1:] != sd[:-1]])
    if divs.size == 0 or not np.array_equal(divs[k[run]], sd[run]):
        raise InputError(
            f"{src.info.path}: its records {piece.first}..{piece.stop - 1} fall in other "
            "divisions than when they were counted; the file changed while the job read it"
        )
    rank = np.arange(n_all) - np.repeat(run, np.diff(np.r_[run, n_all]))
    dest = starts[k] + rank
    store = TileStore.open(store_path, mode="r+")
    rows = np.empty(n_all, dtype=_row_dtype(fields))  # one packed array: one write, one read
    rows["dest"] = dest
    for f in fields:
        rows[f] = np.take(cols.pop(f), order, axis=0)
    raw = rows.view(np.uint8).reshape(n_all, rows.dtype.itemsize)
    store.write_array(
        f"{STAGING}/{pi:06d}", raw, chunks=(_STAGING_CHUNK, raw.shape[1]), compressors=None
    )
    return np.searchsorted(dest, shard_edges).astype(np.int64)


def _row_dtype(fields: Sequence[str]) -> np.dtype:
    """A staging row: its store row (``dest``) and every field, packed."""
    spec: list[tuple[Any, ...]] = [("dest", "<i8")]
    for f in fields:
        dtype, tail = POINT_FIELDS[f]
        spec.append((f, np.dtype(dtype).newbyteorder("<"), tail) if tail else (f, dtype))
    return np.dtype(spec)


def write_shard(
    store_path: str,
    s: int,
    row0: int,
    row1: int,
    fields: Sequence[str],
    runs: Sequence[tuple[int, int, int]],
) -> int:
    """Task: store rows ``row0:row1`` (one shard) from the pieces' staging runs
    ``(piece, lo, hi)``; returns the rows written, each checked filled once."""
    store = TileStore.open(store_path, mode="r+")
    n = row1 - row0
    buf = {f: np.empty((n, *POINT_FIELDS[f][1]), dtype=POINT_FIELDS[f][0]) for f in fields}
    seen = np.zeros(n, dtype=np.int64)
    dt = _row_dtype(fields)
    data = store.read_windows([(f"{STAGING}/{pi:06d}", slice(lo, hi)) for pi, lo, hi in runs])
    for (pi, lo, hi), raw in zip(runs, data, strict=True):
        rows = np.ascontiguousarray(raw).view(dt).reshape(-1)
        at = rows["dest"] - row0
        if at.size and (at[0] < 0 or at[-1] >= n):
            raise StoreError(f"internal: staging run {pi} {lo}:{hi} leaves shard {s}")
        seen[at] += 1  # a run's rows are distinct (increasing)
        for f in fields:
            buf[f][at] = rows[f]
    if not np.all(seen == 1):
        bad = int(np.count_nonzero(seen != 1))
        raise StoreError(
            f"internal: shard {s} (rows {row0}..{row1 - 1}) has {bad} rows filled "
            "other than once; the ingest is not complete"
        )
    store.write_ranges(row0, buf)
    return n


def cluster_scatter(
    client: Any,
    store: TileStore,
    sources: Sequence[LasSource],
    pieces: Sequence[Piece],
    per_piece: Sequence[tuple[np.ndarray, np.ndarray]],
    ord_of_cell: np.ndarray,
    offsets: np.ndarray,
    chunk: int,
) -> dict[str, float]:
    """Rounds 2 and 3 on the cluster; returns their seconds (``scatter``, ``shards``)."""
    grid = store.grid
    fields = store.fields
    shard = int(store.attrs["shard_points"])
    n_points = int(offsets[-1])
    edges = np.r_[np.arange(0, n_points, shard, dtype=np.int64), n_points]
    t0 = time.perf_counter()
    starts = piece_starts(per_piece, ord_of_cell, offsets)
    path = str(store.path)
    gd = grid.to_dict()
    tok = uuid.uuid4().hex[:12]
    futs = [
        client.submit(scatter_piece, path, sources[p.source], p.source, i, p, gd, fields,
                      divs, st, edges, chunk, pure=False, key=f"ingest-scatter-{tok}-{i}")
        for i, (p, (divs, st)) in enumerate(zip(pieces, starts, strict=True))
    ]  # fmt: skip
    cuts = np.stack(client.gather(futs))  # (pieces, shards + 1)
    t1 = time.perf_counter()
    jobs = []
    for s in range(edges.size - 1):
        runs = [(i, int(cuts[i, s]), int(cuts[i, s + 1])) for i in range(len(pieces))
                if cuts[i, s + 1] > cuts[i, s]]  # fmt: skip
        jobs.append(
            client.submit(write_shard, path, s, int(edges[s]), int(edges[s + 1]), fields, runs,
                          pure=False, key=f"ingest-shard-{tok}-{s}")
        )  # fmt: skip
    written = int(sum(client.gather(jobs)))
    store.remove_group(STAGING)
    if written != n_points:  # pragma: no cover - each shard checks its own rows
        raise StoreError(f"internal: wrote {written} sorted points of {n_points}")
    return {"scatter": t1 - t0, "shards": time.perf_counter() - t1}
