"""The output folder of a job: what it holds, the input check and the job lock.

A job owns a fixed set of names in its ``--out`` folder (:data:`OUTPUT_NAMES`,
the store ``tiles.zarr`` and its ``.staging`` folder, and the temporary
``.part`` files beside them). Before any of them is removed or written:

* :func:`check_out_dir` refuses an ``--out`` that is a file, or that holds an
  input under one of those names (an input may live in ``--out``, as the demo's
  ``input/`` folder does, but never where the job writes or cleans up): no input
  file is ever touched;
* :class:`OutputLock` takes an exclusive ``flock`` on ``--out/.urbanmodel.lock``
  for the job's life, so a second job on the same folder fails at once with the
  first one's pid, host and start time instead of corrupting its store. The
  kernel drops the lock when the process dies, however it dies, so a lock file
  left by a killed job is *stale*: it is detected (the file is there but nobody
  holds it), reported and taken over.

A job whose store is elsewhere (``--store URL``: an object store every worker can
reach, or another local path) records it in ``--out/store.json``
(:data:`STORE_RECORD`: the URL, never credentials, and the folder's owner token,
which the store keeps in its ``owner`` attribute). A rerun on the same folder
finds the store there without ``--store``, and a store whose owner is another
folder's is never taken over: the lock covers one folder, not a bucket.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import socket
import time
import uuid
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from pipeline.errors import JobError

__all__ = [
    "LOCK_NAME", "OUTPUT_NAMES", "STORE_NAMES", "STORE_RECORD", "TILE_NAMES", "OutputLock",
    "check_out_dir", "check_tiles_dir", "new_store_record", "read_store_record", "tiles_owner",
]  # fmt: skip

# files a job writes (or removes as stale) at the top of --out
OUTPUT_NAMES = (
    "points.laz", "points.las", "report.json", "recording.rrd", "confusion.png",
    "patches.json", "patches.ply", "dtm.png", "dsm.png", "planes.json", "planes.ply",
    "planes_convergence.png", "points.vpc",
)  # fmt: skip
# folders a job rebuilds: the store and the ingest's staging area
STORE_NAMES = ("tiles.zarr", "tiles.zarr.staging")
# the tiled outputs' folders (``[output] layout = "tiles"``): the tiles, their staging
# area and the previous tiles while they are replaced
TILE_NAMES = ("tiles", "tiles.staging", "tiles.old")
TILES_OWNER = "job.json"  # tiles/job.json: the inputs of the job that wrote the tiles
LOCK_NAME = ".urbanmodel.lock"
# --out/store.json: where the job's store is when it is not --out/tiles.zarr
STORE_RECORD = "store.json"


def _owned(out: Path) -> list[Path]:
    names = [
        *OUTPUT_NAMES, *(n + ".part" for n in OUTPUT_NAMES), LOCK_NAME, STORE_RECORD,
        STORE_RECORD + ".part",
    ]  # fmt: skip
    return [out / n for n in names]


def _inside(path: Path, folder: Path) -> bool:
    try:
        path.relative_to(folder)
    except ValueError:
        return False
    return True


def check_out_dir(out: str | os.PathLike[str], inputs: Iterable[str | os.PathLike[str]]) -> Path:
    """Check ``out`` can be a job's output folder without touching any input.

    Parameters
    ----------
    out : path
        The ``--out`` folder (it need not exist yet).
    inputs : iterable of path
        The job's input files (and any other file the job must not change, such
        as the model file).

    Returns
    -------
    Path
        ``out``, resolved.

    Raises
    ------
    JobError
        ``out`` is a file, or an input is one of the files or folders the job
        writes or removes there (also through a symbolic or hard link).
    """
    o = Path(out)
    if o.exists() and not o.is_dir():
        raise JobError(f"--out {o}: is a file, not a folder; give a folder for the outputs")
    res = o.resolve()
    owned = _owned(res)
    stores = [res / n for n in (*STORE_NAMES, *TILE_NAMES)]
    for p in inputs:
        ip = Path(p)
        real = ip.resolve()
        hit = real in owned or any(_inside(real, s) for s in stores) or real == res
        if not hit and ip.exists():  # hard links and bind mounts: the same file by inode
            hit = any(q.exists() and os.path.samefile(ip, q) for q in owned)
        if hit:
            raise JobError(
                f"--out {o}: the input {ip} is {real}, which the job would overwrite or "
                f"remove there (it owns {', '.join(OUTPUT_NAMES[:3])}, ..., {STORE_NAMES[0]}/); "
                "choose another --out or move the input out of the way"
            )
    return res


def read_store_record(out: str | os.PathLike[str]) -> dict[str, Any] | None:
    """``--out/store.json``: ``{"urbanmodel": "store/1", "store": URL, "owner": {...}}``,
    or None when the folder has none.

    Raises
    ------
    JobError
        The file is there but is not such a record (damaged or not a job's).
    """
    p = Path(out) / STORE_RECORD
    if not p.is_file():
        return None
    try:
        rec = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise JobError(
            f"--out {out}: {p} cannot be read ({exc}); it records where the job's store "
            "is: remove it and give --store again"
        ) from exc
    ok = (
        isinstance(rec, dict)
        and rec.get("urbanmodel") == "store/1"
        and isinstance(rec.get("store"), str)
        and isinstance(rec.get("owner"), dict)
        and isinstance(rec["owner"].get("token"), str)
    )
    if not ok:
        raise JobError(
            f"--out {out}: {p} is not the store record a job writes; remove it and give "
            "--store again"
        )
    return dict(rec)


def new_store_record(
    out: str | os.PathLike[str], store: str, old: dict[str, Any] | None
) -> dict[str, Any]:
    """The store record of a job in ``out`` whose store is ``store`` (a URL without
    credentials, or a local path): the folder's owner token is kept from ``old``
    (a new one for a folder without a record), the folder and host updated."""
    token = old["owner"]["token"] if old is not None else uuid.uuid4().hex
    owner = {"token": token, "out": str(Path(out).resolve()), "host": socket.gethostname()}
    return {"urbanmodel": "store/1", "store": store, "owner": owner}


def tiles_owner(inputs: Iterable[str | os.PathLike[str]]) -> dict[str, Any]:
    """What ``tiles/job.json`` records of the job that writes the tiles: its inputs
    (resolved paths, in order). A job with the same inputs owns the tiles."""
    return {"urbanmodel": "tiles/1", "inputs": [str(Path(p).resolve()) for p in inputs]}


def check_tiles_dir(out: str | os.PathLike[str], owner: dict[str, Any]) -> bool:
    """Whether ``out/tiles`` may be replaced by the tiles of the job ``owner``
    (:func:`tiles_owner`); False when there is no such folder.

    Raises
    ------
    JobError
        ``out/tiles`` is a file, or holds files that are not the tiles of a job
        with these inputs (another job's tiles, or files without the
        ``job.json`` a job writes there): checked before any work, so nothing
        is written.
    """
    d = Path(out) / "tiles"
    if not d.exists() and not d.is_symlink():
        return False
    if not d.is_dir() or d.is_symlink():
        raise JobError(
            f"--out {out}: {d} is not a folder the job made; the tiled outputs go there: "
            "move it away or choose another --out"
        )
    entries = list(d.iterdir())
    if not entries:
        return True
    rec = None
    try:
        rec = json.loads((d / TILES_OWNER).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        rec = None
    if not isinstance(rec, dict) or rec.get("inputs") != owner["inputs"]:
        if isinstance(rec, dict) and isinstance(rec.get("inputs"), list):
            names = [str(v) for v in rec["inputs"]]
            more = " ..." if len(names) > 2 else ""
            theirs = f"the tiles of another job (inputs {', '.join(names[:2])}{more})"
        else:
            theirs = f"{len(entries)} files that no urbanmodel job of these inputs wrote"
        raise JobError(
            f"--out {out}: {d} holds {theirs}; the job would replace them. Remove the folder "
            "or choose another --out (nothing was written)"
        )
    return True


class OutputLock:
    """An exclusive lock on a job's output folder, held for the job's life.

    Use as a context manager; it creates ``out`` if needed. ``stale`` holds the
    record of a dead job's lock file that was taken over (None if there was none).

    Raises
    ------
    JobError
        Another live process holds the lock (its pid, host and start time are in
        the message), or the lock file cannot be created (the folder is read-only
        or full: the message names the path).
    """

    def __init__(self, out: str | os.PathLike[str]) -> None:
        self.out = Path(out)
        self.path = self.out / LOCK_NAME
        self.stale: dict[str, Any] | None = None
        self._fd: int | None = None

    def _describe(self, rec: dict[str, Any]) -> str:
        started = rec.get("started")
        when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(started)) if started else "?"
        return f"pid {rec.get('pid', '?')} on {rec.get('host', '?')}, started {when}"

    @staticmethod
    def _read(fd: int) -> dict[str, Any] | None:
        os.lseek(fd, 0, os.SEEK_SET)
        raw = os.read(fd, 65536)
        if not raw.strip():
            return None
        try:
            rec = json.loads(raw.decode("utf-8", "replace"))
        except ValueError:
            return {"pid": "?", "host": "?", "note": "unreadable lock record"}
        return rec if isinstance(rec, dict) else None

    def acquire(self) -> OutputLock:
        try:
            self.out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise JobError(
                f"--out {self.out}: cannot create the output folder ({exc.strerror})"
            ) from exc
        for _ in range(10):  # the holder may unlink the file between our open and lock
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            except OSError as exc:
                raise JobError(
                    f"--out {self.out}: cannot create the job lock {self.path} ({exc.strerror}); "
                    "the folder must be writable"
                ) from exc
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                holder = self._read(fd)
                os.close(fd)
                if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                    who = self._describe(holder) if holder else "a process starting up"
                    raise JobError(
                        f"--out {self.out}: another urbanmodel job is using this folder "
                        f"({who}; lock {self.path}); wait for it to finish or choose "
                        "another --out"
                    ) from exc
                raise JobError(f"--out {self.out}: cannot lock {self.path} ({exc})") from exc
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if not same:  # we locked a file the holder had just removed: try again
                os.close(fd)
                continue
            self.stale = self._read(fd)  # a record nobody holds: a dead job's
            rec = {
                "pid": os.getpid(),
                "host": socket.gethostname(),
                "started": time.time(),
            }
            try:
                os.ftruncate(fd, 0)
                os.lseek(fd, 0, os.SEEK_SET)
                os.write(fd, (json.dumps(rec) + "\n").encode())
                os.fsync(fd)
            except OSError as exc:
                os.close(fd)
                raise JobError(
                    f"--out {self.out}: cannot write the job lock {self.path} ({exc.strerror})"
                ) from exc
            self._fd = fd
            return self
        raise JobError(f"--out {self.out}: the job lock {self.path} keeps changing; retry")

    def stale_message(self) -> str | None:
        """A line for the log about a dead job's lock that was taken over."""
        if self.stale is None:
            return None
        return (
            f"a stale lock of a job that is no longer running ({self._describe(self.stale)}) "
            f"was found in {self.out} and taken over; its state is resumed"
        )

    def release(self) -> None:
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        try:
            self.path.unlink(missing_ok=True)  # unlink first, then unlock: see acquire
        except OSError:
            pass  # a read-only or vanished folder: the kernel still drops the lock
        finally:
            os.close(fd)

    def __enter__(self) -> OutputLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()
