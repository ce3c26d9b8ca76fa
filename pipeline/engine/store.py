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

Where the store lives (``architecture.md``, "The store is a URL"): a local path
(``LocalStore``; every write flushed with ``fsync`` before the marker that makes
it count), or an fsspec URL that every worker can reach (``s3://bucket/prefix``,
``memory://name`` for tests; ``file://`` is a local path) through zarr's
``FsspecStore``. An object store's put is durable when it returns, so the
``fsync`` steps have no remote counterpart; the order stays (a block's data,
then its ``done`` state; the ingest's arrays, then its ``complete`` flag). S3
credentials and the endpoint come from the environment of each process
(``AWS_ACCESS_KEY_ID``, ``AWS_SECRET_ACCESS_KEY``, ``AWS_ENDPOINT_URL``); a URL
never carries them, so the URL a task gets, a report or a log holds none.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import json
import os
import shutil
import uuid
from collections.abc import Container, Coroutine, Iterable, Iterator, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, NamedTuple, TypeVar, cast
from urllib.parse import urlsplit

import numpy as np
import zarr
import zarr.api.asynchronous
import zarr.codecs
import zarr.errors
from zarr.core.sync import sync as zarr_sync

from pipeline.engine.tiling import Grid
from pipeline.errors import StoreError
from pipeline.io.atomic import fsync_dir, fsync_file

__all__ = ["FORMAT", "PointBlock", "StoreURL", "TileStore", "parse_store", "probe_store"]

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


# ------------------------------------------------------------ the store's location
_T = TypeVar("_T")
S3_SCHEMES = ("s3", "s3a")
PROBE_PREFIX = ".urbanmodel-probe-"  # the object probe_store writes and deletes


def _run(coro: Coroutine[Any, Any, _T]) -> _T:
    """Run a coroutine of the store's async file system on zarr's event loop (the loop
    its ``FsspecStore`` uses: an async fsspec instance is bound to one loop)."""
    return cast(_T, zarr_sync(coro))


def _redact(url: str) -> str:
    """``url`` with any ``user:password@`` replaced by ``***@``: safe to print."""
    parts = urlsplit(url)
    if parts.username is None and parts.password is None:
        return url
    host = parts.hostname or ""
    if parts.port is not None:
        host += f":{parts.port}"
    return parts._replace(netloc=f"***@{host}").geturl()


def s3_endpoint() -> str | None:
    """The S3 endpoint from the environment (``AWS_ENDPOINT_URL_S3``, else
    ``AWS_ENDPOINT_URL``: an S3-compatible service such as MinIO or moto); None for
    AWS itself."""
    return os.environ.get("AWS_ENDPOINT_URL_S3") or os.environ.get("AWS_ENDPOINT_URL") or None


def storage_options(scheme: str) -> dict[str, Any]:
    """The fsspec options of a store URL's file system.

    For S3: the endpoint from :func:`s3_endpoint`; the credentials are left to
    botocore's chain (``AWS_ACCESS_KEY_ID``, ``AWS_SECRET_ACCESS_KEY``, a profile,
    an instance role), so they are never in the options, which zarr serialises;
    no listings cache (other processes write the blocks, a cached listing would
    hide them); a connect timeout and a bounded retry, so an unreachable endpoint
    is an error within seconds.
    """
    if scheme not in S3_SCHEMES:
        return {}
    opts: dict[str, Any] = {
        "use_listings_cache": False,
        "config_kwargs": {
            "connect_timeout": 10,
            "retries": {"max_attempts": 3, "mode": "standard"},
        },
    }
    if (ep := s3_endpoint()) is not None:
        opts["endpoint_url"] = ep
    return opts


class StoreURL:
    """The address of a store behind an fsspec URL: what :attr:`TileStore.path` is
    for a remote store.

    ``str()`` is the URL (without credentials: a URL never holds them), which is
    what a task gets to open the store; ``/``, :attr:`name`, :meth:`exists`,
    :meth:`is_file`, :meth:`is_dir` and :meth:`resolve` work as on the
    :class:`~pathlib.Path` of a local store, for the callers that test a
    store's member by its path.
    """

    def __init__(self, url: str, fs: Any, root: str) -> None:
        self.url = url
        self.fs = fs  # an async fsspec file system (zarr's FsspecStore's)
        self.root = root  # the path inside fs, without the scheme

    def __str__(self) -> str:
        return self.url

    def __repr__(self) -> str:
        return f"StoreURL({self.url!r})"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, StoreURL) and other.url == self.url

    def __hash__(self) -> int:
        return hash(self.url)

    def __truediv__(self, key: str) -> StoreURL:
        key = str(key).strip("/")
        return StoreURL(f"{self.url}/{key}", self.fs, f"{self.root}/{key}")

    @property
    def name(self) -> str:
        return self.root.rstrip("/").rsplit("/", 1)[-1]

    def resolve(self) -> StoreURL:
        return self

    def exists(self) -> bool:
        """Whether an object or a prefix (a "folder") of this name exists."""
        return bool(_run(self.fs._exists(self.root)))

    def is_file(self) -> bool:
        return bool(_run(self.fs._isfile(self.root)))

    def is_dir(self) -> bool:
        return bool(_run(self.fs._isdir(self.root)))


def parse_store(location: str | os.PathLike[str] | StoreURL) -> Path | StoreURL:
    """Where a store lives: a local :class:`~pathlib.Path` or a :class:`StoreURL`.

    Parameters
    ----------
    location : str, path or StoreURL
        A local path, a ``file://`` URL (a local path too), or an fsspec URL:
        ``s3://bucket/prefix`` (S3 or an S3-compatible service, with s3fs),
        ``memory://name`` (one process's memory, for tests), or another
        protocol fsspec knows.

    Raises
    ------
    StoreError
        The URL holds credentials, a query or a fragment, its protocol is
        unknown, or its file system's package is not installed.
    """
    if isinstance(location, StoreURL):
        return location
    if not isinstance(location, str) or "://" not in location:
        return Path(location)
    parts = urlsplit(location)
    scheme = parts.scheme.lower()
    shown = _redact(location)
    if parts.username is not None or parts.password is not None:
        raise StoreError(
            f"--store {shown}: the URL holds credentials; give them in the environment "
            "instead (AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY for S3), never in the URL"
        )
    if parts.query or parts.fragment:
        raise StoreError(
            f"--store {shown}: a store URL has no query or fragment (?... #...); give "
            "scheme://bucket/prefix, and the endpoint in AWS_ENDPOINT_URL"
        )
    if scheme == "file":
        if parts.netloc not in ("", "localhost"):
            raise StoreError(
                f"--store {shown}: a file:// URL names a local path (file:///path); for "
                "another machine's disk use a URL every worker can reach (s3://...)"
            )
        return Path(parts.path)
    import fsspec

    try:
        fsspec.get_filesystem_class(scheme)
    except ImportError as exc:
        need = "s3fs (pip install 'urbanmodel[s3]')" if scheme in S3_SCHEMES else str(exc)
        raise StoreError(f"--store {shown}: the {scheme}:// protocol needs {need}") from exc
    except ValueError as exc:
        raise StoreError(
            f"--store {shown}: unknown protocol {scheme!r}; give a local path, file://, "
            "s3://bucket/prefix or memory://name"
        ) from exc
    if scheme in S3_SCHEMES and not parts.netloc:
        raise StoreError(f"--store {shown}: no bucket; give s3://bucket/prefix")
    url = f"{scheme}://{parts.netloc}{parts.path}".rstrip("/")
    fss = zarr.storage.FsspecStore.from_url(url, storage_options=storage_options(scheme))
    return StoreURL(url, fss.fs, fss.path.rstrip("/"))


def _names_at(loc: StoreURL) -> list[str]:
    """The names directly under a remote location ([] when there is nothing)."""
    try:
        found = _run(loc.fs._ls(loc.root, detail=False))
    except FileNotFoundError:
        return []
    return [str(f).rstrip("/").rsplit("/", 1)[-1] for f in found]


def _remote_errors() -> tuple[type[BaseException], ...]:
    """The exceptions a remote store's file system raises for a failed request: OSError
    (s3fs maps S3's error codes to its subclasses), botocore's (no credentials, an
    unreachable endpoint) and aiohttp's."""
    errs: list[type[BaseException]] = [OSError]
    try:
        import botocore.exceptions

        errs.append(botocore.exceptions.BotoCoreError)
        errs.append(botocore.exceptions.ClientError)
    except ImportError:
        pass
    try:
        import aiohttp

        errs.append(aiohttp.ClientError)
    except ImportError:
        pass
    return tuple(errs)


def remote_error(url: StoreURL | str, what: str, exc: BaseException) -> StoreError:
    """A :class:`StoreError` for a failed request to a remote store: what failed, why
    (no credentials, unreachable, access denied, no such bucket) and what to do."""
    name = type(exc).__name__
    why = str(exc) or name
    scheme = str(url).split("://", 1)[0]
    if scheme in S3_SCHEMES:
        ep = s3_endpoint()
        where = f"the endpoint {_redact(ep)} (AWS_ENDPOINT_URL)" if ep else "AWS's endpoint"
        if name in ("NoCredentialsError", "PartialCredentialsError"):
            return StoreError(
                f"--store {url}: cannot {what}: no S3 credentials ({why}); set "
                "AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY in the environment of the job "
                "and of every worker"
            )
        if name in ("EndpointConnectionError", "ConnectTimeoutError", "ConnectionClosedError"):
            return StoreError(
                f"--store {url}: cannot {what}: {where} cannot be reached ({why}); check "
                "AWS_ENDPOINT_URL and that the service is up"
            )
        if isinstance(exc, PermissionError):
            return StoreError(
                f"--store {url}: cannot {what}: access denied ({why}); the store must be "
                "writable: give credentials allowed to list, get, put and delete objects "
                "under it, or choose another --store"
            )
        if isinstance(exc, FileNotFoundError):
            bucket = urlsplit(str(url)).netloc
            return StoreError(
                f"--store {url}: cannot {what}: no bucket {bucket!r} at {where} ({why}); "
                "create the bucket first (a job does not create buckets)"
            )
    return StoreError(f"--store {url}: cannot {what} ({name}: {why})")


def probe_store(location: str | os.PathLike[str] | StoreURL) -> Path | StoreURL:
    """Check a store URL before any work: its file system is reachable, the
    credentials are there and may write (one small object written, read back and
    deleted). A local path is returned as it is (the job's checks of local folders
    apply to it).

    Returns
    -------
    Path or StoreURL
        The location, parsed (:func:`parse_store`).

    Raises
    ------
    StoreError
        One line naming the URL and the cause: no credentials, the endpoint
        cannot be reached, access denied (a read-only store), no such bucket.
        Nothing is left behind: the probe object is deleted, or was never
        written.
    """
    loc = parse_store(location)
    if isinstance(loc, Path):
        return loc
    key = f"{loc.root}/{PROBE_PREFIX}{uuid.uuid4().hex}"
    data = b"urbanmodel store probe\n"
    errors = _remote_errors()
    written = False
    try:
        _run(loc.fs._pipe_file(key, data))
        written = True
        back = _run(loc.fs._cat_file(key))
        _run(loc.fs._rm_file(key))
        written = False
    except errors as exc:
        step = "read back a probe object" if written else "write a probe object"
        err = remote_error(loc, step, exc)
        if written:
            try:
                _run(loc.fs._rm_file(key))
            except errors:
                pass
        raise err from exc
    if back != data:
        raise StoreError(
            f"--store {loc}: an object written there read back as {len(back)} other bytes; "
            "the store is not usable"
        )
    return loc


def key_digest(key: Any) -> str:
    """A stage's fingerprint: 16 hex digits of the SHA-256 of ``key`` as sorted JSON
    (a re-run with the same key reuses the stage's result in the store)."""
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]


def _write_block_arrays(g: zarr.Group, arrays: Mapping[str, np.ndarray]) -> None:
    """A block's result arrays into its group ``g`` (local or remote store)."""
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
    """Typed access to ``tiles.zarr``: create, read ranges, per-block results.

    ``path`` is the store's location: a :class:`~pathlib.Path` for a local store,
    a :class:`StoreURL` for a remote one; ``str(path)`` is what a task gets to
    open it (:attr:`url`).
    """

    def __init__(self, path: str | os.PathLike[str] | StoreURL, group: zarr.Group) -> None:
        loc = parse_store(path)
        self.path: Path | StoreURL = loc
        self._remote: StoreURL | None = loc if isinstance(loc, StoreURL) else None
        self.group = group
        self._arrays: dict[str, zarr.Array] = {}

    @property
    def url(self) -> str:
        """The store's address as a string: a local path or an fsspec URL (no
        credentials); :meth:`open` takes it on any worker."""
        return str(self.path)

    @property
    def remote(self) -> bool:
        """Whether the store is behind an fsspec URL (no ``fsync``, no local files)."""
        return self._remote is not None

    # ------------------------------------------------------ location helpers
    # Each has a local form (the ``Path`` calls the store has always made) and a
    # remote one (the same request to the URL's file system).
    def _zarr(self, sub: str = "") -> Any:
        """What ``zarr.open_group`` / ``open_array`` take for the member ``sub``."""
        if isinstance(self.path, Path):
            return str(self.path / sub) if sub else str(self.path)
        r = self.path
        return zarr.storage.FsspecStore(r.fs, path=f"{r.root}/{sub}" if sub else r.root)

    def _is_file(self, key: str) -> bool:
        return (self.path / key).is_file()

    def _read_text(self, key: str) -> str:
        if isinstance(self.path, Path):
            return (self.path / key).read_text()
        return bytes(_run(self.path.fs._cat_file(f"{self.path.root}/{key}"))).decode()

    def _list_dir(self, sub: str) -> list[str]:
        """The names directly under ``sub`` ([] when there is nothing)."""
        if isinstance(self.path, Path):
            d = self.path / sub
            return [c.name for c in d.iterdir()] if d.is_dir() else []
        return _names_at(self.path / sub)

    def _remove(self, sub: str) -> None:
        """Delete the member ``sub`` and everything under it (nothing when absent)."""
        if isinstance(self.path, Path):
            root = self.path / sub
            if root.exists():
                shutil.rmtree(root)
            return
        r = self.path
        try:
            _run(r.fs._rm(f"{r.root}/{sub}", recursive=True))
        except FileNotFoundError:
            pass

    @staticmethod
    def exists(location: str | os.PathLike[str] | StoreURL) -> bool:
        """Whether ``location`` holds a zarr group (its root ``zarr.json``)."""
        loc = parse_store(location)
        return (loc / "zarr.json").is_file()

    @staticmethod
    def inspect(location: str | os.PathLike[str] | StoreURL) -> tuple[str, dict[str, Any]]:
        """What is at ``location`` before a job writes there.

        Returns
        -------
        kind : str
            ``"empty"`` (nothing there, or an empty folder), ``"store"`` (a
            store of this format, complete or not) or ``"other"`` (anything else:
            a job must not remove it).
        attrs : dict
            The store's attributes (``owner``, ``fingerprint``, ...) for a
            ``"store"``; otherwise ``{"entries": n}``, what is there.
        """
        loc = parse_store(location)
        if isinstance(loc, Path):
            if not loc.exists():
                return "empty", {"entries": 0}
            names = [c.name for c in loc.iterdir()] if loc.is_dir() else [loc.name]
        else:
            names = _names_at(loc)
        names = [n for n in names if not n.startswith(PROBE_PREFIX)]
        if not names:
            return "empty", {"entries": 0}
        if "zarr.json" in names:
            try:
                meta = json.loads(
                    bytes((loc / "zarr.json").read_bytes())
                    if isinstance(loc, Path)
                    else _run(loc.fs._cat_file(f"{loc.root}/zarr.json"))
                )
            except (OSError, ValueError):
                meta = {}
            attrs = meta.get("attributes", {}) if isinstance(meta, dict) else {}
            if isinstance(attrs, dict) and attrs.get("format") == FORMAT:
                return "store", attrs
        return "other", {"entries": len(names)}

    # ------------------------------------------------------------- lifecycle
    @classmethod
    def create(
        cls,
        path: str | os.PathLike[str] | StoreURL,
        *,
        grid: Grid,
        n_points: int,
        fields: Iterable[str],
        shard_points: int,
        attrs: dict[str, Any],
    ) -> TileStore:
        """A new, empty store (an existing one at ``path`` is removed).

        ``path`` is a local path or a store URL (:func:`parse_store`).
        """
        loc = parse_store(path)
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
        if isinstance(loc, StoreURL):
            return cls._create_remote(loc, base, grid=grid, n_points=n_points, fields=fields,
                                      inner=inner, shard=shard)  # fmt: skip
        p = loc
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
    def _create_remote(
        cls,
        loc: StoreURL,
        base: dict[str, Any],
        *,
        grid: Grid,
        n_points: int,
        fields: list[str],
        inner: int,
        shard: int,
    ) -> TileStore:
        """:meth:`create` at a URL. The root ``zarr.json`` (its attributes: the
        format, the owner, ``complete`` false) is written first, then what an
        earlier store left is deleted and the arrays are made: a job killed at any
        point leaves a prefix that is recognisably an incomplete store of its own,
        rebuilt on the next run (never "another job's data")."""
        try:
            g = zarr.open_group(
                store=zarr.storage.FsspecStore(loc.fs, path=loc.root), mode="a", zarr_format=3
            )
            g.attrs.put(cast(dict[str, Any], base))
            for name in [n for n in _names_at(loc) if n != "zarr.json"]:
                try:
                    _run(loc.fs._rm(f"{loc.root}/{name}", recursive=True))
                except FileNotFoundError:
                    pass
            for name in fields:
                dtype, tail = POINT_FIELDS[name]
                g.create_array(
                    f"points/{name}", shape=(max(n_points, 0), *tail), dtype=dtype,
                    chunks=(inner, *tail), shards=(shard, *tail), compressors=_compressor(),
                    fill_value=-1 if name == "label" else 0, overwrite=True,
                )  # fmt: skip
            g.create_array(
                "offsets", shape=(grid.n_divisions + 1,), dtype="int64",
                chunks=(min(grid.n_divisions + 1, 1 << 20),), compressors=_compressor(),
                overwrite=True,
            )  # fmt: skip
            g.create_group("blocks", overwrite=True)
        except _remote_errors() as exc:
            raise remote_error(loc, "write a new tiles.zarr store", exc) from exc
        return cls(loc, g)

    @classmethod
    def open(cls, path: str | os.PathLike[str] | StoreURL, *, mode: str = "r") -> TileStore:
        """Open an existing store (a local path or a store URL) in ``mode`` (``r``,
        ``r+``, ``a``)."""
        p = parse_store(path)
        try:
            found = (p / "zarr.json").is_file()
        except _remote_errors() as exc:
            if isinstance(p, Path):
                raise
            raise remote_error(p, "read the store", exc) from exc
        if not found:
            raise StoreError(f"{p}: not a tiles.zarr store (no zarr.json)")
        try:
            if isinstance(p, StoreURL):
                g = zarr.open_group(
                    store=zarr.storage.FsspecStore(p.fs, path=p.root, read_only=mode == "r"),
                    mode=mode,  # type: ignore[arg-type]
                    zarr_format=3,  # no probes for zarr v2's metadata objects
                )
            else:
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
        if self._remote is not None:  # each put is durable: the flag is simply written last
            try:
                self.group.attrs["ingest"] = {"complete": True, **stats}
            except _remote_errors() as exc:
                raise remote_error(self._remote, "write the ingest's complete flag", exc) from exc
            return
        assert isinstance(self.path, Path)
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
        with self._remote_guard("write the offsets"):
            self._arr("offsets")[:] = offsets

    @contextlib.contextmanager
    def _remote_guard(self, what: str) -> Iterator[None]:
        """On a remote store, a failed request becomes a :class:`StoreError` naming
        the URL and the cause (:func:`remote_error`); a local store's errors pass."""
        if self._remote is None:
            yield
            return
        try:
            yield
        except _remote_errors() as exc:
            raise remote_error(self._remote, what, exc) from exc

    def has_point_field(self, name: str) -> bool:
        """Whether ``points/<name>`` exists (``moving`` is added after the ingest)."""
        return self._is_file(f"points/{name}/zarr.json")

    def create_point_field(self, name: str) -> None:
        """A new point array ``points/<name>`` of ``POINT_FIELDS[name]``, zero-filled,
        sharded as the ingest's (one of that name is replaced); written by shards."""
        dtype, tail = POINT_FIELDS[name]
        shard = int(self.attrs["shard_points"])
        inner = min(INNER_CHUNK, shard)
        self._arrays.pop(f"points/{name}", None)
        try:
            g = zarr.open_group(self._zarr(), mode="r+", zarr_format=3)
            g.create_array(
                f"points/{name}", shape=(self.n_points, *tail), dtype=dtype,
                chunks=(inner, *tail), shards=(shard, *tail), compressors=_compressor(),
                fill_value=0, overwrite=True,
            )  # fmt: skip
        except _remote_errors() as exc:
            if self._remote is not None:
                raise remote_error(self._remote, f"write points/{name}", exc) from exc
            assert isinstance(self.path, Path) and isinstance(exc, OSError)
            raise _write_error(self.path, f"points/{name}", exc) from exc

    def remove_point_field(self, name: str) -> None:
        """Delete ``points/<name>`` (nothing when it is absent)."""
        self._arrays.pop(f"points/{name}", None)
        self._remove(f"points/{name}")

    def rename_point_field(self, old: str, new: str) -> None:
        """Rename ``points/<old>`` to ``points/<new>`` (one of that name is replaced);
        a directory rename, atomic on a local store.

        An object store has no rename: the objects are copied (server side), the
        metadata ``zarr.json`` last, so ``points/<new>`` exists only once complete
        (:meth:`has_point_field`); then ``points/<old>`` is deleted, its
        ``zarr.json`` first. A job killed in between leaves both or only the new
        one, never a partial array under either name.
        """
        self._arrays.pop(f"points/{old}", None)
        self._arrays.pop(f"points/{new}", None)
        if self._remote is not None:
            self._rename_remote(f"points/{old}", f"points/{new}")
            return
        assert isinstance(self.path, Path)
        src, dst = self.path / "points" / old, self.path / "points" / new
        try:
            if dst.exists():
                shutil.rmtree(dst)
            os.replace(src, dst)
        except OSError as exc:
            raise _write_error(self.path, f"points/{new}", exc) from exc

    def _rename_remote(self, old: str, new: str) -> None:
        r = self._remote
        assert r is not None
        src, dst = f"{r.root}/{old}", f"{r.root}/{new}"
        try:
            self._remove(new)
            keys = [str(k) for k in _run(r.fs._find(src))]
            meta = f"{src}/zarr.json"
            for k in sorted(keys, key=lambda k: k == meta):  # the metadata last
                _run(r.fs._cp_file(k, dst + k[len(src) :]))
            if meta in keys:
                _run(r.fs._rm_file(meta))
            self._remove(old)
        except _remote_errors() as exc:
            raise remote_error(r, f"rename {old} to {new}", exc) from exc

    def set_attrs(self, attrs: Mapping[str, Any]) -> None:
        """Add ``attrs`` to the store's attributes."""
        with self._remote_guard("write the store's attributes"):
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

        with self._remote_guard(f"write points/{name}"):
            zarr_sync(gather())

    def write_ranges(self, start: int, data: dict[str, np.ndarray]) -> None:
        """Write several fields' rows ``start:start+n`` at once, encoded concurrently."""
        items = [(self.points_array(k)._async_array, v) for k, v in data.items()]

        async def gather() -> None:
            await asyncio.gather(
                *[a.setitem((slice(start, start + v.shape[0]),), v) for a, v in items]
            )

        with self._remote_guard(f"write the points' rows from {start}"):
            zarr_sync(gather())

    # ------------------------------------------------------------- per block
    def block_state(self, block: int) -> dict[str, Any] | None:
        """The block's state dict, or None when it never ran."""
        key = f"{block_key(block)}/zarr.json"
        if not self._is_file(key):
            return None
        meta = json.loads(self._read_text(key))
        attrs = meta.get("attributes", {})
        return attrs if "state" in attrs else None

    def block_states(self) -> dict[int, dict[str, Any]]:
        out: dict[int, dict[str, Any]] = {}
        if self._remote is not None:
            return self._block_states_remote()
        assert isinstance(self.path, Path)
        root = self.path / "blocks"
        if not root.is_dir():
            return out
        for d in root.iterdir():
            if d.name.isdigit():
                st = self.block_state(int(d.name))
                if st is not None:
                    out[int(d.name)] = st
        return out

    def _block_states_remote(self) -> dict[int, dict[str, Any]]:
        """:meth:`block_states` with one listing and the states' reads at once."""
        r = self._remote
        assert r is not None
        ids = sorted(int(n) for n in self._list_dir("blocks") if n.isdigit())
        if not ids:
            return {}

        async def get(b: int) -> bytes | None:
            try:
                return bytes(await r.fs._cat_file(f"{r.root}/{block_key(b)}/zarr.json"))
            except FileNotFoundError:
                return None

        async def gather() -> list[bytes | None]:
            return list(await asyncio.gather(*[get(b) for b in ids]))

        out: dict[int, dict[str, Any]] = {}
        for b, raw in zip(ids, _run(gather()), strict=True):
            if raw is None:
                continue
            attrs = json.loads(raw).get("attributes", {})
            if "state" in attrs:
                out[b] = attrs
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
        if self._remote is not None:
            self._write_block_remote(block, arrays, state)
            return
        assert isinstance(self.path, Path)
        bdir = self.path / key
        try:
            g = zarr.open_group(str(bdir), mode="w", zarr_format=3)
            _write_block_arrays(g, arrays)
            fsync_tree(bdir, skip={bdir / "zarr.json"})
            g.attrs.update(state)
            fsync_path(bdir / "zarr.json")
            fsync_path(bdir, directory=True)
            fsync_path(bdir.parent, directory=True)
        except OSError as exc:
            shutil.rmtree(bdir, ignore_errors=True)  # no half-written block: free its space
            raise _write_error(bdir, f"block {block}'s results", exc) from exc

    def _write_block_remote(
        self, block: int, arrays: dict[str, np.ndarray], state: dict[str, Any]
    ) -> None:
        """:meth:`write_block` on a remote store: the group, its arrays, then its
        ``zarr.json`` with the state (a put is durable when it returns)."""
        key = block_key(block)
        r = self._remote
        assert r is not None
        try:
            g = zarr.open_group(self._zarr(key), mode="w", zarr_format=3)
            _write_block_arrays(g, arrays)
            g.attrs.update(state)
        except _remote_errors() as exc:
            try:  # no half-written block
                self._remove(key)
            except _remote_errors():
                pass
            raise remote_error(r / key, f"write block {block}'s results", exc) from exc

    def mark_block_failed(self, block: int, error: str) -> None:
        """Record that a block failed (its ``state`` and ``error``), flushed to the disk.

        Raises
        ------
        StoreError
            When the state cannot be written (a full or read-only disk, a damaged
            group); the caller keeps the failure in memory, and the block, having
            no state, runs again next time.
        """
        if self._remote is not None:
            key = block_key(block)
            try:
                g = zarr.open_group(self._zarr(key), mode="a", zarr_format=3)
                g.attrs.update({"state": "failed", "error": error})
            except _remote_errors() as exc:
                raise remote_error(
                    self._remote / key, f"record block {block}'s failed state", exc
                ) from exc
            except (ValueError, zarr.errors.BaseZarrError) as exc:  # a damaged group
                raise StoreError(
                    f"{self._remote / key}: cannot record block {block}'s failed state ({exc}); "
                    "the block runs again on the next run"
                ) from exc
            return
        assert isinstance(self.path, Path)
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
        return self._is_file(f"{block_key(block)}/{name}/zarr.json")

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
        if self._remote is not None:  # one listing (a block's group holds arrays only), not
            # a metadata read of each member (42 requests a block)
            return sorted(n for n in self._list_dir(block_key(block)) if n != "zarr.json")
        g = self.group[block_key(block)]
        return sorted(g.array_keys())  # type: ignore[union-attr]

    def clear_blocks(self) -> None:
        self._remove("blocks")
        self.group.create_group("blocks", overwrite=True)

    # ------------------------------------------------------- job-wide arrays
    # The groups the driver writes after the graph (``divisions/``, ``supervoxels/``,
    # ``patches/``, ``planes/``, ``rasters/``): plain arrays with zarr's default
    # codecs, each replaced whole.
    def has_group(self, name: str) -> bool:
        """Whether the store holds the group ``name`` (e.g. ``supervoxels``)."""
        return self._is_file(f"{name}/zarr.json")

    def group_arrays(self, name: str) -> list[str] | None:
        """The array names of the group ``name``, or None when there is no such group."""
        if not self.has_group(name):
            return None
        g = zarr.open_group(self._zarr(name), mode="r", zarr_format=3)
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
        g = zarr.open_group(self._zarr(name), mode="r", zarr_format=3)
        keys = list(g.array_keys()) if names is None else list(names)
        return {k: np.asarray(g[k][...]) for k in keys}  # type: ignore[index]

    def read_array(self, key: str) -> tuple[np.ndarray, dict[str, Any]] | None:
        """The array ``key`` (e.g. ``rasters/dtm``) and its attributes, or None when
        the store has none."""
        if not self._is_file(f"{key}/zarr.json"):
            return None
        a: Any = zarr.open_array(self._zarr(key), mode="r", zarr_format=3)
        attrs: dict[str, Any] = dict(a.attrs)
        return np.asarray(a[...]), attrs

    def read_array_window(self, key: str, window: tuple[slice, ...]) -> np.ndarray:
        """A window ``array[window]`` of the array ``key`` (only its chunks decoded)."""
        a: Any = zarr.open_array(self._zarr(key), mode="r", zarr_format=3)
        return np.asarray(a[window])

    def shard_ranges(self, per: int = 1) -> list[tuple[int, int]]:
        """Row ranges of ``per`` whole shards of the point arrays each (the last may be
        shorter): a task that writes a point field over one range is its shards'
        only writer."""
        step = int(self.attrs["shard_points"]) * max(int(per), 1)
        n = self.n_points
        return [(lo, min(n, lo + step)) for lo in range(0, n, step)]

    def read_blocks_array(
        self, blocks: Sequence[int], name: str, *, data: bool = True
    ) -> list[Any]:
        """The array ``name`` of each of ``blocks`` (opened and decoded concurrently,
        one request after another being slow on an object store); with ``data =
        False`` only each one's (shape, dtype), from its metadata."""
        if not blocks:
            return []

        async def gather() -> list[Any]:
            arrs = await asyncio.gather(
                *[zarr.api.asynchronous.open_array(store=self._zarr(f"{block_key(b)}/{name}"),
                                                   mode="r") for b in blocks]
            )  # fmt: skip
            if not data:
                return [(tuple(int(v) for v in a.shape), a.dtype) for a in arrs]
            return await asyncio.gather(
                *[a.getitem(tuple(slice(None) for _ in a.shape)) for a in arrs]
            )

        out = zarr_sync(gather())
        return out if not data else [np.asarray(r) for r in out]

    def read_windows(self, requests: Sequence[tuple[str, slice]]) -> list[np.ndarray]:
        """Rows ``window`` of several arrays ``key`` at once (opened and decoded
        concurrently): ``[(key, window), ...]`` -> the arrays in that order."""
        if not requests:
            return []

        async def gather() -> list[Any]:
            keys = sorted({k for k, _ in requests})
            opened = await asyncio.gather(
                *[zarr.api.asynchronous.open_array(store=self._zarr(k), mode="r")
                  for k in keys]
            )  # fmt: skip
            arrays = dict(zip(keys, opened, strict=True))
            return await asyncio.gather(*[arrays[k].getitem((w,)) for k, w in requests])

        return [np.asarray(r) for r in zarr_sync(gather())]

    def array_shape(self, key: str) -> tuple[int, ...] | None:
        """The shape of the array ``key`` (its metadata only), or None when there is none."""
        info = self.array_info(key)
        return None if info is None else info[0]

    def create_array(
        self,
        key: str,
        *,
        shape: tuple[int, ...],
        dtype: Any,
        chunks: tuple[int, ...],
        compressors: Any = "auto",
        fill_value: Any = None,
        attrs: Mapping[str, Any] | None = None,
    ) -> zarr.Array:
        """A new array ``key`` (one of that key is replaced), to be filled by the
        caller in parts (``arr[lo:hi] = rows``, or by tasks with
        :meth:`write_array_window`); its parent groups are created.
        ``compressors``: zarr's (``"auto"``: its default; None: raw chunks);
        ``fill_value``: what unwritten chunks read as (zarr's default: 0);
        ``attrs``: its attributes."""
        g = zarr.open_group(self._zarr(), mode="r+", zarr_format=3)
        return g.create_array(
            key, shape=shape, dtype=dtype, chunks=chunks, overwrite=True, compressors=compressors,
            fill_value=fill_value, attributes=None if attrs is None else dict(attrs),
        )  # fmt: skip

    def write_array_window(self, key: str, window: tuple[slice, ...], data: np.ndarray) -> None:
        """``array[window] = data`` in the existing array ``key``: a task writing
        whole chunks of it is their only writer."""
        a: Any = zarr.open_array(self._zarr(key), mode="r+", zarr_format=3)
        a[window] = data

    def array_info(self, key: str) -> tuple[tuple[int, ...], dict[str, Any]] | None:
        """The shape and attributes of the array ``key`` (its metadata only), or None."""
        if not self._is_file(f"{key}/zarr.json"):
            return None
        a: Any = zarr.open_array(self._zarr(key), mode="r", zarr_format=3)
        return tuple(int(n) for n in a.shape), dict(a.attrs)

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
        zarr.open_group(self._zarr(name), mode="r+", zarr_format=3).attrs.update(dict(attrs))

    def remove_group(self, name: str) -> None:
        """Delete the group ``name`` and everything in it (nothing when it is absent)."""
        self._remove(name)
