"""The job's Dask cluster: a local one on 127.0.0.1, or an existing scheduler, over TLS.

A job either starts a ``distributed.LocalCluster`` (``[graph] scheduler`` unset)
or connects to a running scheduler. Either way nothing listens beyond the
loopback interface unless the user runs the scheduler so, and with the TLS keys
of ``[graph]`` set every connection is mutually authenticated and encrypted:

``[graph] tls_ca_file``
    the CA certificate that signed every certificate of the cluster;
``[graph] tls_cert``, ``[graph] tls_key``
    the job's (client's) certificate and its private key.

They give a ``distributed.security.Security`` with ``require_encryption=True``,
so a ``tcp://`` connection is refused, and a scheduler started with
``dask scheduler --tls-ca-file CA --tls-cert CERT --tls-key KEY`` refuses any
client without a certificate signed by the CA. ``scripts/make_certs.sh`` makes
a CA and the scheduler, worker and client certificates.

An existing scheduler must have ``[graph] min_workers`` workers within
``[graph] connect_timeout`` seconds of connecting; a scheduler without workers
would otherwise hold the job forever.
"""

from __future__ import annotations

import logging
import os
import ssl
import weakref
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

import dask

from pipeline.errors import ConfigError, JobError

if TYPE_CHECKING:
    from pipeline.config import GraphConfig, JobConfig

__all__ = [
    "LOOPBACK",
    "TLS_KEYS",
    "WORKER_MALLOC",
    "check_tls_files",
    "dask_client",
    "security",
    "worker_environ",
]

LOOPBACK = "127.0.0.1"
"""The interface a local cluster, its workers and its dashboard listen on."""

TLS_KEYS = ("tls_ca_file", "tls_cert", "tls_key")
"""The ``[graph]`` keys of the cluster's TLS files: all three or none."""

# glibc malloc settings of the worker processes. Dask's nanny default
# (MALLOC_TRIM_THRESHOLD_=65536) hands every freed block back to the OS, so each
# large numpy temporary of a block task page-faults afresh (about 1 GB/s on a VM):
# 10-15 % of the super-voxel stage. Arrays below 256 MiB come from the heap and
# stay mapped; a worker's resident memory then follows its largest block (it is
# bounded by the block size, benchmarks/README.md).
WORKER_MALLOC = {"MALLOC_MMAP_THRESHOLD_": 1 << 28, "MALLOC_TRIM_THRESHOLD_": 1 << 30}


#: processes that run block tasks as threads of a job ([graph] in_process_points): their
#: peak RSS is the job's, never reset by a task (pipeline.engine.graph._reset_peak_rss)
IN_PROCESS_PIDS: set[int] = set()
_IN_PROCESS_CLIENTS: weakref.WeakSet[Any] = weakref.WeakSet()


def in_process(client: Any) -> bool:
    """Whether ``client``'s workers are threads of this process (a small local job)."""
    return client in _IN_PROCESS_CLIENTS


def worker_environ() -> dict[str, Any]:
    """Dask config for the worker processes a job starts (their environment).

    Returns
    -------
    dict
        ``{"distributed.nanny.pre-spawn-environ": ...}``: Dask's own entries
        with :data:`WORKER_MALLOC` on top, for ``dask.config.set``.
    """
    env = dict(dask.config.get("distributed.nanny.pre-spawn-environ", {}))
    env.update(WORKER_MALLOC)
    return {"distributed.nanny.pre-spawn-environ": env}


def check_tls_files(ca_file: Any, cert: Any, key: Any) -> None:
    """Check the ``[graph]`` TLS keys: all three or none, files that load.

    Parameters
    ----------
    ca_file, cert, key : str or None
        ``[graph] tls_ca_file``, ``tls_cert`` and ``tls_key``: paths of the CA
        certificate, the client certificate and its private key (PEM), or None.

    Raises
    ------
    ConfigError
        Naming the key: a value that is not a path string, a set without the
        other two, a missing file, or files that do not load as a CA
        certificate / a certificate and its matching private key.
    """
    values = dict(zip(TLS_KEYS, (ca_file, cert, key), strict=True))
    for name, v in values.items():
        if v is not None and (not isinstance(v, str) or not v):
            raise ConfigError(f"[graph] {name} = {v!r} must be a path string (a PEM file)")
    given = [k for k, v in values.items() if v is not None]
    if not given:
        return
    if len(given) < len(TLS_KEYS):
        missing = [k for k in TLS_KEYS if k not in given]
        raise ConfigError(
            f"[graph] {', '.join(given)} set without {', '.join(missing)}: set all three of "
            f"{', '.join(TLS_KEYS)} (scripts/make_certs.sh makes them) or none"
        )
    for name, v in values.items():
        if not Path(v).is_file():
            raise ConfigError(f"[graph] {name} = {v!r}: no such file")
    try:
        ctx = ssl.create_default_context(ssl.Purpose.SERVER_AUTH, cafile=ca_file)
    except (ssl.SSLError, OSError) as exc:
        raise ConfigError(
            f"[graph] tls_ca_file = {ca_file!r} does not load as a PEM CA certificate ({exc})"
        ) from exc
    try:
        ctx.load_cert_chain(cert, key)
    except (ssl.SSLError, OSError) as exc:
        raise ConfigError(
            f"[graph] tls_cert = {cert!r}, tls_key = {key!r} do not load as a PEM "
            f"certificate and its private key ({exc})"
        ) from exc


def security(graph: GraphConfig, *, local: bool = False) -> Any:
    """The ``distributed.security.Security`` of ``[graph]``'s TLS keys.

    Parameters
    ----------
    graph : GraphConfig
        With ``tls_ca_file``, ``tls_cert`` and ``tls_key`` all set, or none.
    local : bool, default False
        True for a LocalCluster the job starts itself: its scheduler and
        workers then use the same certificate as the client.

    Returns
    -------
    distributed.security.Security or None
        None when no TLS key is set; else TLS with ``require_encryption=True``
        (no ``tcp://`` connection is made or accepted).
    """
    if graph.tls_ca_file is None:
        return None
    from distributed.security import Security

    kw = {"tls_client_cert": graph.tls_cert, "tls_client_key": graph.tls_key}
    if local:
        for role in ("scheduler", "worker"):
            kw[f"tls_{role}_cert"] = graph.tls_cert
            kw[f"tls_{role}_key"] = graph.tls_key
    return Security(tls_ca_file=graph.tls_ca_file, require_encryption=True, **kw)


def _wait_for_workers(client: Any, g: GraphConfig) -> int:
    """Wait up to ``connect_timeout`` for ``min_workers``; the worker count."""
    try:
        client.wait_for_workers(g.min_workers, timeout=g.connect_timeout)
    except TimeoutError as exc:
        have = getattr(exc, "available_workers", None)
        if have is None:
            have = len(client.scheduler_info(n_workers=-1).get("workers", {}))
        tls = (
            " --tls-ca-file CA --tls-cert CERT --tls-key KEY"
            if str(g.scheduler).startswith("tls://")
            else ""
        )
        raise JobError(
            f"scheduler {g.scheduler} has {have} of the {g.min_workers} worker(s) "
            f"[graph] min_workers needs after {g.connect_timeout:g} s; start workers with "
            f"`dask worker {g.scheduler}{tls}` or lower [graph] min_workers"
        ) from exc
    return len(client.scheduler_info(n_workers=-1).get("workers", {}))


@contextmanager
def dask_client(
    config: JobConfig, log: Callable[[str], None], n_points: int | None = None
) -> Iterator[Any]:
    """A distributed client: on ``[graph] scheduler`` or on a new LocalCluster.

    Parameters
    ----------
    config : JobConfig
        ``[graph]``: ``scheduler`` (None: a LocalCluster of ``workers``
        processes on 127.0.0.1, dashboard included), ``connect_timeout``,
        ``min_workers`` and the TLS keys (see the module docstring).
    log : callable
        Receives one line naming the cluster.
    n_points : int, optional
        The job's input points, when known: a local job of at most ``[graph]
        in_process_points`` points runs its workers as threads of this process
        (without TLS; the LocalCluster's own in-process transport).

    Yields
    ------
    distributed.Client
        Closed, with the cluster it started, on exit.

    Raises
    ------
    JobError
        The scheduler cannot be reached (or refused the TLS handshake) within
        ``connect_timeout``, or it has fewer than ``min_workers`` workers
        ``connect_timeout`` seconds later.
    """
    from distributed import Client, LocalCluster

    g = config.graph
    if g.scheduler:
        sec = security(g)
        try:
            client = Client(g.scheduler, timeout=f"{g.connect_timeout}s", security=sec)
        except (OSError, TimeoutError) as exc:
            hint = (
                "; check that the scheduler runs with TLS and a certificate signed by "
                f"[graph] tls_ca_file = {g.tls_ca_file!r}"
                if sec is not None
                else ""
            )
            raise JobError(
                f"cannot reach the dask scheduler at {g.scheduler} ({exc}){hint}; start one "
                "with `dask scheduler` and workers with `dask worker ADDRESS`"
            ) from exc
        try:
            n = _wait_for_workers(client, g)
            log(f"cluster: {g.scheduler} with {n} worker(s){', TLS' if sec else ''}")
            yield client
        finally:
            client.close()
        return
    n_workers = g.workers or max(1, os.cpu_count() or 1)
    sec = security(g, local=True)
    if sec is None and n_points is not None and n_points <= g.in_process_points:
        cluster = LocalCluster(
            n_workers=1,
            threads_per_worker=n_workers * g.threads_per_worker,
            processes=False,
            memory_limit=g.memory_limit,
            dashboard_address=f"{LOOPBACK}:0",  # never the default :8787 (it may be taken)
            worker_dashboard_address=f"{LOOPBACK}:0",  # the worker's HTTP server: loopback
            silence_logs=logging.ERROR,
        )
        try:
            client = Client(cluster)
        except BaseException:
            cluster.close()
            raise
        IN_PROCESS_PIDS.add(os.getpid())
        _IN_PROCESS_CLIENTS.add(client)
        log(
            f"cluster: in-process, {n_workers * g.threads_per_worker} thread(s) "
            f"({n_points} points <= [graph] in_process_points = {g.in_process_points})"
        )
        try:
            yield client
        finally:
            client.close()
            cluster.close()
        return
    tls: dict[str, Any] = {"security": sec, "protocol": "tls://"} if sec is not None else {}
    with dask.config.set(worker_environ()):
        cluster = LocalCluster(
            n_workers=n_workers,
            threads_per_worker=g.threads_per_worker,
            processes=True,
            memory_limit=g.memory_limit,
            dashboard_address=f"{LOOPBACK}:0",
            silence_logs=logging.ERROR,
            **tls,
        )
    try:
        client = Client(cluster, security=sec)
    except BaseException:
        cluster.close()
        raise
    log(
        f"cluster: local, {n_workers} worker process(es) x {g.threads_per_worker} thread(s) "
        f"on {cluster.scheduler_address}{', TLS' if sec else ''}"
    )
    try:
        yield client
    finally:
        client.close()
        cluster.close()
