"""The zarr (v3) layout of a job: ``tiles.zarr``; the one module that opens zarr.

::

    tiles.zarr/                     attrs: format, grid, sources, config, fingerprint,
                                           fields, n_points, ingest (complete flag + stats)
      offsets        (nx*ny + 1,)   int64  CSR index: division d holds points
                                           offsets[d]:offsets[d+1] (block-major ordinals,
                                           see pipeline.engine.tiling)
      points/xyz     (N, 3) float64 coordinates in the input frame
      points/rgb     (N, 3) uint16  (when every input has colour)
      points/intensity (N,) uint16  (when every input has intensity)
      points/label   (N,)  int32    ground-truth code, -1 none (when any input has one)
      points/source  (N,)  uint16   index of the input file
      points/index   (N,)  int64    index of the point inside its input file
      blocks/<bid>/                 one group per block, written only by its task;
                                    attrs: state ("done" / "failed"), error, seconds,
                                    points, halo_points; arrays: per-point results
                                    (length = the block's own points) and per-division
                                    results (length = the block's divisions)
      divisions/, supervoxels/,     job-wide tables the driver gathers from the blocks
      patches/, planes/, rasters/   after the graph (``pipeline.outputs``,
                                    ``pipeline.planes``): :meth:`TileStore.write_array`,
                                    :meth:`TileStore.read_group`, ...

Point arrays are sharded so that a block read decodes only the inner chunks it
needs; they are written once, by the ingest, in whole shards. A block's results
live in the block's own group, so no two tasks ever write into one shard.
"""

from __future__ import annotations

import asyncio
import json
import os
import shutil
from collections.abc import Container, Iterable, Iterator, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, NamedTuple, cast

import numpy as np
import zarr
import zarr.api.asynchronous
import zarr.codecs
import zarr.errors
from zarr.core.sync import sync as zarr_sync

from pipeline.engine.tiling import Grid
from pipeline.errors import StoreError
from pipeline.io.atomic import fsync_dir, fsync_file

__all__ = ["FORMAT", "PointBlock", "TileStore"]

FORMAT = "urbanmodel.tiles/1"
POINT_FIELDS: dict[str, tuple[str, tuple[int, ...]]] = {
    "xyz": ("float64", (3,)),
    "rgb": ("uint16", (3,)),
    "intensity": ("uint16", ()),
    "label": ("int32", ()),
    "source": ("uint16", ()),
    "index": ("int64", ()),
    # written after the ingest by the scans' occlusion removal (pipeline.engine.occlusion):
    # 1 = a moving point, left out of every block stage
    "moving": ("uint8", ()),
    # written by the colour mapping (pipeline.engine.colour): the photo each point's rgb
    # came from (-1: none), and the inputs' own RGB kept aside while rgb holds the mapped
    "photo": ("int16", ()),
    "rgb_input": ("uint16", (3,)),
}
INNER_CHUNK = 65536
FSYNC_THREADS = 8  # concurrent fsync calls of fsync_tree


def _compressor() -> zarr.codecs.BloscCodec:
    # lz4 level 1 + byte shuffle: about zstd-3's size on point data at a third of its write time
    return zarr.codecs.BloscCodec(cname="lz4", clevel=1, shuffle="shuffle")


def block_key(block: int) -> str:
    return f"blocks/{int(block):06d}"


def fsync_path(path: str | os.PathLike[str], *, directory: bool = False) -> None:
    """Flush one file's (or directory's entries') data to the disk with ``fsync``
    (the one implementation: :mod:`pipeline.io.atomic`)."""
    (fsync_dir if directory else fsync_file)(path)


def fsync_tree(root: str | os.PathLike[str], *, skip: Container[Path] = ()) -> int:
    """``fsync`` every regular file and every directory under ``root`` (and ``root``).

    zarr's ``LocalStore`` writes each file atomically (a temporary file renamed
    into place) but never flushes it, so after a power cut a renamed file can be
    empty or missing. Flushing the files and the directories that hold their
    names puts both the data and the names on the disk. The calls are issued
    from a few threads at once, so the file system commits them together (a
    block's 79 files and 92 directories on ext4, on a shared VM: ~70 ms that
    way, ~0.8 s one after another).

    Parameters
    ----------
    root : path
        A directory.
    skip : container of Path
        Files not to flush (those that are rewritten right after).

    Returns
    -------
    int
        The number of files and directories flushed; all are on the disk when
        this returns.
    """
    jobs: list[tuple[Path, bool]] = []
    for dirpath, _, filenames in os.walk(root):
        jobs.append((Path(dirpath), True))
        for name in filenames:
            p = Path(dirpath) / name
            if p not in skip and not name.endswith(".partial"):  # zarr's unfinished writes
                jobs.append((p, False))
    if len(jobs) <= 2:
        for p, is_dir in jobs:
            fsync_path(p, directory=is_dir)
    else:
        with ThreadPoolExecutor(min(FSYNC_THREADS, len(jobs))) as ex:
            list(ex.map(lambda j: fsync_path(j[0], directory=j[1]), jobs))
    return len(jobs)


def _write_error(path: Path, what: str, exc: OSError) -> StoreError:
    """A :class:`StoreError` for an ``OSError`` while writing ``what`` under ``path``."""
    why = exc.strerror or str(exc)
    if exc.filename and Path(exc.filename) != path:
        why += f": {exc.filename}"
    return StoreError(
        f"{path}: cannot write {what} ({why}); free space on that disk or make it "
        "writable (or choose another --out), then re-run the same command to resume"
    )


class PointBlock(NamedTuple):
    """One non-empty block's per-point data, as yielded by
    :meth:`TileStore.iter_point_blocks`.

    Attributes
    ----------
    block : int
        The block id.
    start, stop : int
        The block's rows ``start:stop`` of the store's point arrays.
    results : dict of str to ndarray
        The block's per-point outputs asked for (length ``stop - start``).
    points : dict of str to ndarray
        The store's point fields asked for, rows ``start:stop``.
    """

    block: int
    start: int
    stop: int
    results: dict[str, np.ndarray]
    points: dict[str, np.ndarray]


class TileStore:
    """Typed access to ``tiles.zarr``: create, read ranges, per-block results."""

    def __init__(self, path: str | os.PathLike[str], group: zarr.Group) -> None:
        self.path = Path(path)
        self.group = group
        self._arrays: dict[str, zarr.Array] = {}

    # ------------------------------------------------------------- lifecycle
    @classmethod
    def create(
        cls,
        path: str | os.PathLike[str],
        *,
        grid: Grid,
        n_points: int,
        fields: Iterable[str],
        shard_points: int,
        attrs: dict[str, Any],
    ) -> TileStore:
        """A new, empty store (an existing one at ``path`` is removed)."""
        p = Path(path)
        fields = list(fields)
        inner = min(INNER_CHUNK, shard_points)
        shard = max(inner, (shard_points // inner) * inner)
        base = {
            "format": FORMAT,
            "grid": grid.to_dict(),
            "fields": fields,
            "n_points": int(n_points),
            "shard_points": int(shard),
            "ingest": {"complete": False},
        }
        base.update(attrs)
        try:
            if p.exists():
                shutil.rmtree(p)
            g = zarr.open_group(str(p), mode="w", zarr_format=3)
            for name in fields:
                dtype, tail = POINT_FIELDS[name]
                shape = (max(n_points, 0), *tail)
                g.create_array(
                    f"points/{name}",
                    shape=shape,
                    dtype=dtype,
                    chunks=(inner, *tail),
                    shards=(shard, *tail),
                    compressors=_compressor(),
                    fill_value=-1 if name == "label" else 0,
                )
            g.create_array(
                "offsets",
                shape=(grid.n_divisions + 1,),
                dtype="int64",
                chunks=(min(grid.n_divisions + 1, 1 << 20),),
                compressors=_compressor(),
            )
            g.create_group("blocks")
            g.attrs.update(cast(dict[str, Any], base))
        except OSError as exc:
            raise _write_error(p, "a new tiles.zarr store", exc) from exc
        return cls(p, g)

    @classmethod
    def open(cls, path: str | os.PathLike[str], *, mode: str = "r") -> TileStore:
        p = Path(path)
        if not (p / "zarr.json").is_file():
            raise StoreError(f"{p}: not a tiles.zarr store (no zarr.json)")
        try:
            g = zarr.open_group(str(p), mode=mode)  # type: ignore[arg-type]
        except Exception as exc:
            raise StoreError(f"{p}: cannot open the zarr store ({exc})") from exc
        fmt = g.attrs.get("format")
        if fmt != FORMAT:
            raise StoreError(f"{p}: store format {fmt!r}, expected {FORMAT!r}; re-run the ingest")
        return cls(p, g)

    # ------------------------------------------------------------ attributes
    @property
    def attrs(self) -> dict[str, Any]:
        return dict(self.group.attrs)

    def _arr(self, key: str) -> zarr.Array:
        cached = self._arrays.get(key)
        if cached is not None:
            return cached
        a = self.group[key]
        if not isinstance(a, zarr.Array):
            raise StoreError(f"{self.path}: {key} is not an array; the store is damaged")
        if key.startswith("points/") or key == "offsets":
            self._arrays[key] = a  # immutable after ingest
        return a

    @property
    def grid(self) -> Grid:
        return Grid.from_dict(self.attrs["grid"])

    @property
    def fields(self) -> list[str]:
        return list(self.attrs["fields"])

    @property
    def n_points(self) -> int:
        return int(self.attrs["n_points"])

    @property
    def complete(self) -> bool:
        return bool(self.attrs.get("ingest", {}).get("complete", False))

    def mark_complete(self, stats: dict[str, Any]) -> None:
        """Set the ingest's ``complete`` flag, once its arrays are on the disk.

        Every file and directory of the store is flushed (``fsync``) before the
        flag is written into the root ``zarr.json``, which is flushed in turn with
        the store's directory and its parent: a power cut leaves either an
        incomplete store (ingested again) or a complete one with all its points.
        """
        root = self.path / "zarr.json"
        try:
            fsync_tree(self.path, skip={root})
            self.group.attrs["ingest"] = {"complete": True, **stats}
            fsync_path(root)
            fsync_path(self.path, directory=True)
            fsync_path(self.path.parent, directory=True)
        except OSError as exc:
            raise _write_error(self.path, "the ingest's complete flag", exc) from exc

    # ------------------------------------------------------------------ data
    def offsets(self) -> np.ndarray:
        return np.asarray(self._arr("offsets")[:], dtype=np.int64)

    def offsets_slice(self, start: int, stop: int) -> np.ndarray:
        """``offsets[start:stop]`` without reading the whole array."""
        return np.asarray(self._arr("offsets")[start:stop], dtype=np.int64)

    def write_offsets(self, offsets: np.ndarray) -> None:
        self._arr("offsets")[:] = offsets

    def has_point_field(self, name: str) -> bool:
        """Whether ``points/<name>`` exists (``moving`` is added after the ingest)."""
        return (self.path / "points" / name / "zarr.json").is_file()

    def create_point_field(self, name: str) -> None:
        """A new point array ``points/<name>`` of ``POINT_FIELDS[name]``, zero-filled,
        sharded as the ingest's (one of that name is replaced); written by shards."""
        dtype, tail = POINT_FIELDS[name]
        shard = int(self.attrs["shard_points"])
        inner = min(INNER_CHUNK, shard)
        self._arrays.pop(f"points/{name}", None)
        try:
            g = zarr.open_group(str(self.path), mode="r+")
            g.create_array(
                f"points/{name}", shape=(self.n_points, *tail), dtype=dtype,
                chunks=(inner, *tail), shards=(shard, *tail), compressors=_compressor(),
                fill_value=0, overwrite=True,
            )  # fmt: skip
        except OSError as exc:
            raise _write_error(self.path, f"points/{name}", exc) from exc

    def remove_point_field(self, name: str) -> None:
        """Delete ``points/<name>`` (nothing when it is absent)."""
        self._arrays.pop(f"points/{name}", None)
        root = self.path / "points" / name
        if root.exists():
            shutil.rmtree(root)

    def rename_point_field(self, old: str, new: str) -> None:
        """Rename ``points/<old>`` to ``points/<new>`` (one of that name is replaced);
        a directory rename, atomic on a local store."""
        self._arrays.pop(f"points/{old}", None)
        self._arrays.pop(f"points/{new}", None)
        src, dst = self.path / "points" / old, self.path / "points" / new
        try:
            if dst.exists():
                shutil.rmtree(dst)
            os.replace(src, dst)
        except OSError as exc:
            raise _write_error(self.path, f"points/{new}", exc) from exc

    def set_attrs(self, attrs: Mapping[str, Any]) -> None:
        """Add ``attrs`` to the store's attributes."""
        self.group.attrs.update(dict(attrs))

    def points_array(self, name: str) -> zarr.Array:
        return self._arr(f"points/{name}")

    def read_range(self, name: str, start: int, stop: int) -> np.ndarray:
        return np.asarray(self.points_array(name)[start:stop])

    def read_ranges(self, requests: Sequence[tuple[str, int, int]]) -> list[np.ndarray]:
        """Several (field, start, stop) reads at once, decoded concurrently."""
        if not requests:
            return []
        arrays = [self.points_array(name)._async_array for name, _, _ in requests]

        async def gather() -> list[Any]:
            return await asyncio.gather(
                *[
                    a.getitem((slice(lo, hi),))
                    for a, (_, lo, hi) in zip(arrays, requests, strict=True)
                ]
            )

        return [np.asarray(r) for r in zarr_sync(gather())]

    def write_range(self, name: str, start: int, data: np.ndarray) -> None:
        self.points_array(name)[start : start + data.shape[0]] = data

    def write_field_shards(self, name: str, data: np.ndarray, shard: int) -> None:
        """Write a whole field, shard by shard, encoding the shards concurrently."""
        arr = self.points_array(name)._async_array

        async def gather() -> None:
            await asyncio.gather(
                *[
                    arr.setitem(
                        (slice(lo, min(lo + shard, data.shape[0])),), data[lo : lo + shard]
                    )
                    for lo in range(0, data.shape[0], shard)
                ]
            )

        zarr_sync(gather())

    def write_ranges(self, start: int, data: dict[str, np.ndarray]) -> None:
        """Write several fields' rows ``start:start+n`` at once, encoded concurrently."""
        items = [(self.points_array(k)._async_array, v) for k, v in data.items()]

        async def gather() -> None:
            await asyncio.gather(
                *[a.setitem((slice(start, start + v.shape[0]),), v) for a, v in items]
            )

        zarr_sync(gather())

    # ------------------------------------------------------------- per block
    def block_state(self, block: int) -> dict[str, Any] | None:
        """The block's state dict, or None when it never ran."""
        p = self.path / block_key(block) / "zarr.json"
        if not p.is_file():
            return None
        meta = json.loads(p.read_text())
        attrs = meta.get("attributes", {})
        return attrs if "state" in attrs else None

    def block_states(self) -> dict[int, dict[str, Any]]:
        out: dict[int, dict[str, Any]] = {}
        root = self.path / "blocks"
        if not root.is_dir():
            return out
        for d in root.iterdir():
            if d.name.isdigit():
                st = self.block_state(int(d.name))
                if st is not None:
                    out[int(d.name)] = st
        return out

    def write_block(
        self,
        block: int,
        arrays: dict[str, np.ndarray],
        state: dict[str, Any],
    ) -> None:
        """Write a block's results then its state (the ``done`` marker last).

        The block's data files and directories are flushed (``fsync``) before
        the state is written into the group's ``zarr.json``; that file, the
        block's directory and ``blocks/`` are flushed after it. So a power cut
        cannot leave a block ``done`` with missing or empty data: a block
        without its state simply runs again.

        Raises
        ------
        StoreError
            When a file cannot be written (a full or read-only disk), naming it.
        """
        key = block_key(block)
        bdir = self.path / key
        try:
            g = zarr.open_group(str(bdir), mode="w", zarr_format=3)
            for name, a in arrays.items():
                a = np.ascontiguousarray(a)
                chunk = (max(1, min(a.shape[0], 1 << 18)), *a.shape[1:]) if a.ndim else ()
                g.create_array(
                    name,
                    shape=a.shape,
                    dtype=a.dtype,
                    chunks=chunk if a.shape[0] else (1, *a.shape[1:]),
                    compressors=_compressor(),
                )[...] = a
            fsync_tree(bdir, skip={bdir / "zarr.json"})
            g.attrs.update(state)
            fsync_path(bdir / "zarr.json")
            fsync_path(bdir, directory=True)
            fsync_path(bdir.parent, directory=True)
        except OSError as exc:
            shutil.rmtree(bdir, ignore_errors=True)  # no half-written block: free its space
            raise _write_error(bdir, f"block {block}'s results", exc) from exc

    def mark_block_failed(self, block: int, error: str) -> None:
        """Record that a block failed (its ``state`` and ``error``), flushed to the disk.

        Raises
        ------
        StoreError
            When the state cannot be written (a full or read-only disk, a damaged
            group); the caller keeps the failure in memory, and the block, having
            no state, runs again next time.
        """
        bdir = self.path / block_key(block)
        try:
            g = zarr.open_group(str(bdir), mode="a", zarr_format=3)
            g.attrs.update({"state": "failed", "error": error})
            fsync_path(bdir / "zarr.json")
            fsync_path(bdir, directory=True)
        except OSError as exc:
            raise _write_error(bdir, f"block {block}'s failed state", exc) from exc
        except (ValueError, zarr.errors.BaseZarrError) as exc:  # a damaged group
            raise StoreError(
                f"{bdir}: cannot record block {block}'s failed state ({exc}); "
                "the block runs again on the next run"
            ) from exc

    def read_block(self, block: int, name: str) -> np.ndarray:
        return np.asarray(self._arr(f"{block_key(block)}/{name}")[...])

    def read_block_arrays(self, block: int, names: Sequence[str]) -> list[np.ndarray]:
        """Several arrays of a block's group, opened and decoded concurrently."""
        if not names:
            return []
        ag = self.group[block_key(block)]._async_group  # type: ignore[union-attr]

        async def gather() -> list[Any]:
            arrs = await asyncio.gather(*[ag.getitem(n) for n in names])
            return await asyncio.gather(
                *[a.getitem(tuple(slice(None) for _ in a.shape)) for a in arrs]
            )

        return [np.asarray(r) for r in zarr_sync(gather())]

    def point_results(self, name: str) -> np.ndarray | None:
        """A per-point block output of every point, in store order.

        Blocks hold contiguous ranges of the store's point order (block-major
        divisions), so their core outputs, concatenated in block order over the
        non-empty blocks, line up with the point arrays. None when a non-empty
        block lacks ``name`` (the stage did not run, or the block is not done).
        """
        off = self.offsets()
        grid = self.grid
        parts = []
        for b in range(grid.n_blocks):
            f, last = grid.block_divisions(b)
            if off[last] == off[f]:
                continue
            if block_key(b) not in self.group or name not in self.block_arrays(b):
                return None
            parts.append(self.read_block(b, name))
        return np.concatenate(parts) if parts else None

    def point_blocks(self) -> list[tuple[int, int, int]]:
        """``(block, start, stop)`` of every non-empty block, in store order.

        The ranges are contiguous and cover rows ``0:n_points`` (blocks own
        block-major division ranges, see :mod:`pipeline.engine.tiling`).
        """
        off = self.offsets()
        grid = self.grid
        out = []
        for b in range(grid.n_blocks):
            f, last = grid.block_divisions(b)
            if off[last] > off[f]:
                out.append((b, int(off[f]), int(off[last])))
        return out

    def has_point_results(self, name: str, only: Container[int] | None = None) -> bool:
        """Whether every non-empty block (of ``only``, when given) holds the per-point
        output ``name`` (without ``only``: the condition under which
        :meth:`point_results` is not None)."""
        blocks = [t for t in self.point_blocks() if only is None or t[0] in only]
        return bool(blocks) and all(self._has_block_array(b, name) for b, _, _ in blocks)

    def _has_block_array(self, block: int, name: str) -> bool:
        # the array's metadata file: a stat, not a zarr group open (10 ms a block)
        return (self.path / block_key(block) / name / "zarr.json").is_file()

    def iter_point_blocks(
        self, results: Sequence[str] = (), fields: Sequence[str] = ()
    ) -> Iterator[PointBlock]:
        """The per-point block outputs ``results`` and point fields ``fields``,
        block by block in store order: the streaming form of :meth:`point_results`
        and ``read_range(name, 0, n_points)``, whose memory is one block's.

        Parameters
        ----------
        results : sequence of str
            Per-point outputs of the blocks (e.g. ``classification``, ``label``:
            the predicted class index); every non-empty block must hold them
            (check with :meth:`has_point_results`).
        fields : sequence of str
            Point fields of the store (``xyz``, ``label``: the ground truth, ...).

        Yields
        ------
        PointBlock
            One per non-empty block; empty blocks are skipped.

        Raises
        ------
        StoreError
            If a block lacks one of ``results`` or its length is not the block's.
        """
        for b, lo, hi in self.point_blocks():
            res: dict[str, np.ndarray] = {}
            if results:
                missing = [n for n in results if not self._has_block_array(b, n)]
                if missing:
                    raise StoreError(
                        f"{self.path}: block {b} has no {', '.join(missing)}; re-run the job"
                    )
                res = dict(zip(results, self.read_block_arrays(b, list(results)), strict=True))
                for n, a in res.items():
                    if a.shape[0] != hi - lo:
                        raise StoreError(
                            f"{self.path}: block {b}'s {n} has {a.shape[0]} rows for its "
                            f"{hi - lo} points; re-run the job"
                        )
            pts = (
                dict(zip(fields, self.read_ranges([(f, lo, hi) for f in fields]), strict=True))
                if fields
                else {}
            )
            yield PointBlock(b, lo, hi, res, pts)

    def block_array_info(self, block: int, name: str) -> tuple[tuple[int, ...], np.dtype]:
        """The shape and dtype of a block's array, from its metadata (no data read)."""
        a = self._arr(f"{block_key(block)}/{name}")
        return tuple(a.shape), a.dtype

    def block_arrays(self, block: int) -> list[str]:
        g = self.group[block_key(block)]
        return sorted(g.array_keys())  # type: ignore[union-attr]

    def clear_blocks(self) -> None:
        root = self.path / "blocks"
        if root.exists():
            shutil.rmtree(root)
        self.group.create_group("blocks", overwrite=True)

    # ------------------------------------------------------- job-wide arrays
    # The groups the driver writes after the graph (``divisions/``, ``supervoxels/``,
    # ``patches/``, ``planes/``, ``rasters/``): plain arrays with zarr's default
    # codecs, each replaced whole.
    def has_group(self, name: str) -> bool:
        """Whether the store holds the group ``name`` (e.g. ``supervoxels``)."""
        return (self.path / name / "zarr.json").is_file()

    def group_arrays(self, name: str) -> list[str] | None:
        """The array names of the group ``name``, or None when there is no such group."""
        if not self.has_group(name):
            return None
        g = zarr.open_group(str(self.path / name), mode="r")
        return list(g.array_keys())

    def read_group(
        self, name: str, names: Sequence[str] | None = None
    ) -> dict[str, np.ndarray] | None:
        """The arrays of the group ``name`` (``patches``, ``planes``, ``supervoxels``),
        all of them or ``names``; None when there is no such group.

        Raises
        ------
        KeyError
            When one of ``names`` is not in the group.
        """
        if not self.has_group(name):
            return None
        g = zarr.open_group(str(self.path / name), mode="r")
        keys = list(g.array_keys()) if names is None else list(names)
        return {k: np.asarray(g[k][...]) for k in keys}  # type: ignore[index]

    def read_array(self, key: str) -> tuple[np.ndarray, dict[str, Any]] | None:
        """The array ``key`` (e.g. ``rasters/dtm``) and its attributes, or None when
        the store has none."""
        if not (self.path / key / "zarr.json").is_file():
            return None
        a: Any = zarr.open_array(str(self.path / key), mode="r")
        attrs: dict[str, Any] = dict(a.attrs)
        return np.asarray(a[...]), attrs

    def read_array_window(self, key: str, window: tuple[slice, ...]) -> np.ndarray:
        """A window ``array[window]`` of the array ``key`` (only its chunks decoded)."""
        a: Any = zarr.open_array(str(self.path / key), mode="r")
        return np.asarray(a[window])

    def read_windows(self, requests: Sequence[tuple[str, slice]]) -> list[np.ndarray]:
        """Rows ``window`` of several arrays ``key`` at once (opened and decoded
        concurrently): ``[(key, window), ...]`` -> the arrays in that order."""
        if not requests:
            return []

        async def gather() -> list[Any]:
            keys = sorted({k for k, _ in requests})
            opened = await asyncio.gather(
                *[zarr.api.asynchronous.open_array(store=str(self.path / k), mode="r")
                  for k in keys]
            )  # fmt: skip
            arrays = dict(zip(keys, opened, strict=True))
            return await asyncio.gather(*[arrays[k].getitem((w,)) for k, w in requests])

        return [np.asarray(r) for r in zarr_sync(gather())]

    def array_shape(self, key: str) -> tuple[int, ...] | None:
        """The shape of the array ``key`` (its metadata only), or None when there is none."""
        if not (self.path / key / "zarr.json").is_file():
            return None
        a: Any = zarr.open_array(str(self.path / key), mode="r")
        return tuple(int(n) for n in a.shape)

    def create_array(
        self,
        key: str,
        *,
        shape: tuple[int, ...],
        dtype: Any,
        chunks: tuple[int, ...],
        compressors: Any = "auto",
    ) -> zarr.Array:
        """A new array ``key`` (one of that key is replaced), to be filled by the
        caller in parts (``arr[lo:hi] = rows``); its parent groups are created.
        ``compressors``: zarr's (``"auto"``: its default; None: raw chunks)."""
        g = zarr.open_group(str(self.path), mode="r+")
        return g.create_array(
            key, shape=shape, dtype=dtype, chunks=chunks, overwrite=True, compressors=compressors
        )

    def write_array(
        self,
        key: str,
        data: np.ndarray,
        *,
        chunks: tuple[int, ...],
        dtype: Any = None,
        attrs: Mapping[str, Any] | None = None,
        compressors: Any = "auto",
    ) -> None:
        """Write ``data`` as the array ``key`` (replacing one of that key; of
        ``dtype``, default the data's; ``compressors`` as :meth:`create_array`),
        then its attributes."""
        a = self.create_array(
            key,
            shape=data.shape,
            dtype=data.dtype if dtype is None else dtype,
            chunks=chunks,
            compressors=compressors,
        )
        a[...] = data
        if attrs is not None:
            a.attrs.update(dict(attrs))

    def update_group_attrs(self, name: str, attrs: Mapping[str, Any]) -> None:
        """Add ``attrs`` to the attributes of the group ``name``."""
        zarr.open_group(str(self.path / name), mode="r+").attrs.update(dict(attrs))

    def remove_group(self, name: str) -> None:
        """Delete the group ``name`` and everything in it (nothing when it is absent)."""
        root = self.path / name
        if root.exists():
            shutil.rmtree(root)
