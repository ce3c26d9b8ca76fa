"""The job's Dask cluster (issue 16, items 7 and 12): workers, loopback, TLS.

* a scheduler without workers fails fast with a clear error (``min_workers``);
* a local cluster, its workers and its dashboard listen on 127.0.0.1 only;
* a TLS scheduler started as the image starts it (docker/entrypoint.sh with the
  certificates of scripts/make_certs.sh) refuses clients without a certificate
  signed by its CA, and ``dask_client`` / ``urbanmodel run`` with the
  ``[graph]`` TLS keys connect to it.
"""

from __future__ import annotations

import logging
import os
import shutil
import socket
import ssl
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import psutil
import pytest
from conftest import stop_processes, write_las

from pipeline.cli import main
from pipeline.config import load_config
from pipeline.engine.cluster import dask_client
from pipeline.errors import ConfigError, JobError

ROOT = Path(__file__).resolve().parents[3]
ENTRY = ROOT / "docker" / "entrypoint.sh"
MAKE_CERTS = ROOT / "scripts" / "make_certs.sh"
BIN = Path(sys.executable).parent


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env(**extra: str) -> dict[str, str]:
    """The test's environment for subprocesses: this Python's bin first, the worktree
    importable (PYTHONPATH is passed on), warnings of dask's CLI not fatal."""
    return {
        **os.environ,
        "PYTHONWARNINGS": "ignore",
        "PATH": f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}",
        "PYTHONPATH": os.pathsep.join(
            p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p
        ),
        **extra,
    }


def _make_certs(out: Path) -> Path:
    if shutil.which("openssl") is None:
        pytest.skip("the openssl command line is not installed")
    res = subprocess.run(["bash", str(MAKE_CERTS), str(out)], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    return out


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    """A CA and scheduler/worker/client certificates made by scripts/make_certs.sh."""
    return _make_certs(tmp_path_factory.mktemp("certs"))


@pytest.fixture(scope="module")
def rogue(tmp_path_factory) -> Path:
    """Certificates of another CA: valid TLS, but not signed by the cluster's CA."""
    return _make_certs(tmp_path_factory.mktemp("rogue"))


def _tls(certs: Path, role: str = "client") -> dict[str, str]:
    return {
        "graph.tls_ca_file": str(certs / "ca.pem"),
        "graph.tls_cert": str(certs / f"{role}.pem"),
        "graph.tls_key": str(certs / f"{role}-key.pem"),
    }


def _stop(procs: list[subprocess.Popen[bytes]]) -> None:
    stop_processes(procs)


@pytest.fixture(scope="module")
def tls_cluster(certs, tmp_path_factory):
    """`dask scheduler` + one `dask worker` with TLS, started through the image's
    entry point with the URBANMODEL_TLS_* variables the compose file sets."""
    if shutil.which("dask", path=str(BIN)) is None:
        pytest.skip("the dask command line is not installed")
    from distributed import Client
    from distributed.security import Security

    port = _free_port()
    addr = f"tls://127.0.0.1:{port}"
    logs = tmp_path_factory.mktemp("tls-logs")

    def tls_env(role: str) -> dict[str, str]:
        return _env(
            URBANMODEL_DASHBOARD="127.0.0.1:0",
            URBANMODEL_TLS_CA_FILE=str(certs / "ca.pem"),
            URBANMODEL_TLS_CERT=str(certs / f"{role}.pem"),
            URBANMODEL_TLS_KEY=str(certs / f"{role}-key.pem"),
        )

    procs = []
    with open(logs / "scheduler.log", "w") as slog, open(logs / "worker.log", "w") as wlog:
        procs.append(
            subprocess.Popen(
                ["bash", str(ENTRY), "scheduler", "--host", "127.0.0.1", "--port", str(port)],
                stdout=slog,
                stderr=subprocess.STDOUT,
                env=tls_env("scheduler"),
            )
        )
        procs.append(
            subprocess.Popen(
                ["bash", str(ENTRY), "worker", addr, "--name", "tls-w0"],
                stdout=wlog,
                stderr=subprocess.STDOUT,
                env=tls_env("worker"),
                cwd=logs,
            )
        )
    try:
        sec = Security(
            tls_ca_file=str(certs / "ca.pem"),
            tls_client_cert=str(certs / "client.pem"),
            tls_client_key=str(certs / "client-key.pem"),
            require_encryption=True,
        )
        deadline = time.time() + 90
        while True:
            try:
                with Client(addr, security=sec, timeout="5s") as c:
                    c.wait_for_workers(1, timeout=60)
                    break
            except (OSError, TimeoutError):
                if time.time() > deadline or any(p.poll() is not None for p in procs):
                    raise AssertionError(
                        "the TLS cluster did not start:\n"
                        + (logs / "scheduler.log").read_text()
                        + (logs / "worker.log").read_text()
                    ) from None
                time.sleep(0.5)
        yield addr
    finally:
        _stop(procs)


@pytest.fixture(scope="module")
def bare_scheduler():
    """A scheduler on 127.0.0.1 with no worker (in-process, threads only)."""
    from distributed import LocalCluster

    cluster = LocalCluster(
        n_workers=0,
        processes=False,
        host="127.0.0.1",
        protocol="tcp://",  # reachable from a subprocess (not inproc://)
        dashboard_address=None,
        silence_logs=logging.CRITICAL,
    )
    try:
        yield cluster
    finally:
        cluster.close()


def _listening(pids: set[int] | None = None) -> set[tuple[int, str, int]]:
    me = psutil.Process()
    out = set()
    for p in [me, *me.children(recursive=True)]:
        if pids is not None and p.pid not in pids:
            continue
        try:
            conns = p.net_connections(kind="inet")
        except psutil.Error:
            continue
        for c in conns:
            if c.status == psutil.CONN_LISTEN:
                out.add((p.pid, c.laddr.ip, c.laddr.port))
    return out


# -- item 7: min_workers --------------------------------------------------------------


def test_scheduler_without_workers_fails_fast_with_a_clear_error(bare_scheduler):
    addr = bare_scheduler.scheduler_address
    cfg = load_config(None, {"graph.scheduler": addr, "graph.connect_timeout": 1.0})
    assert cfg.graph.min_workers == 1  # the documented default
    t = time.perf_counter()
    with pytest.raises(JobError) as err, dask_client(cfg, log=lambda m: None):
        pytest.fail("dask_client yielded a client on a scheduler without workers")
    assert time.perf_counter() - t < 15
    msg = str(err.value)
    assert f"scheduler {addr} has 0 of the 1 worker(s) [graph] min_workers needs after 1 s" in msg
    assert f"`dask worker {addr}`" in msg and "lower [graph] min_workers" in msg


@pytest.mark.cluster
def test_cli_run_on_a_scheduler_without_workers_exits_with_the_error(bare_scheduler, tmp_path):
    """The whole command, in a subprocess with a deadline: it used to wait forever."""
    addr = bare_scheduler.scheduler_address
    assert not bare_scheduler.scheduler_info.get("workers")  # no worker
    src = write_las(tmp_path / "a.las", np.random.default_rng(0).uniform(0, 10, (500, 3)))
    cfg = tmp_path / "c.toml"
    cfg.write_text("[graph]\nconnect_timeout = 2.0\n")  # min_workers: its default, 1
    code = "import sys; from pipeline.cli import main; sys.exit(main(sys.argv[1:]))"
    res = subprocess.run(
        [sys.executable, "-c", code, "run", str(src), "--out", str(tmp_path / "o"),
         "--config", str(cfg), "--scheduler", addr, "--no-progress"],
        capture_output=True, text=True, timeout=120, env=_env(),
    )  # fmt: skip
    assert res.returncode == 1, res.stderr
    assert f"scheduler {addr} has 0 of the 1 worker(s)" in res.stderr
    assert "Traceback" not in res.stderr


def test_min_workers_counts_the_workers_the_scheduler_has(bare_scheduler):
    addr = bare_scheduler.scheduler_address
    bare_scheduler.scale(1)
    try:
        bare_scheduler.wait_for_workers(1, timeout=30)
        said: list[str] = []
        cfg = load_config(None, {"graph.scheduler": addr, "graph.connect_timeout": 5.0})
        with dask_client(cfg, log=said.append) as c:
            assert c.submit(int, "41").result() == 41
        assert said == [f"cluster: {addr} with 1 worker(s)"]
        two = cfg.replace(**{"graph.min_workers": 2, "graph.connect_timeout": 1.0})
        with pytest.raises(JobError, match=r"has 1 of the 2 worker\(s\)"):
            with dask_client(two, log=said.append):
                pytest.fail("dask_client yielded a client with 1 of 2 workers")
    finally:
        bare_scheduler.scale(0)
        deadline = time.time() + 30
        while bare_scheduler.scheduler_info.get("workers") and time.time() < deadline:
            time.sleep(0.1)


@pytest.mark.parametrize("value", [0, 10_001, 1.5, "2", True])
def test_min_workers_is_checked_at_config_time(value):
    with pytest.raises(ConfigError, match=r"\[graph\] min_workers = "):
        load_config(None, {"graph.min_workers": value})


# -- item 12: loopback only -----------------------------------------------------------


@pytest.mark.parametrize("with_tls", [False, True], ids=["tcp", "tls"])
def test_local_cluster_and_dashboard_listen_on_loopback_only(with_tls, request):
    """Every socket the local cluster opens (scheduler, dashboard, nanny, worker)
    is on 127.0.0.1; with the TLS keys it is a tls:// cluster that refuses tcp://."""
    over = {"graph.workers": 1}
    if with_tls:
        over.update(_tls(request.getfixturevalue("certs")))
    cfg = load_config(None, over)
    before = _listening()
    children = {p.pid for p in psutil.Process().children(recursive=True)}
    said: list[str] = []
    with dask_client(cfg, log=said.append) as c:
        assert c.submit(sum, [1, 2]).result() == 3
        proto = "tls" if with_tls else "tcp"
        assert c.scheduler.address.startswith(f"{proto}://127.0.0.1:")
        assert c.dashboard_link.startswith("http://127.0.0.1:")
        workers = c.scheduler_info(n_workers=-1)["workers"]
        assert len(workers) == 1 and all(a.startswith(f"{proto}://127.0.0.1:") for a in workers)
        new = _listening() - before
        pids = {pid for pid, _, _ in new}
        assert psutil.Process().pid in pids and pids - children  # scheduler and workers
        dash_port = int(c.dashboard_link.split(":")[2].split("/")[0])
        assert any(port == dash_port for _, _, port in new)
        assert {ip for _, ip, _ in new} == {"127.0.0.1"}, new
        if with_tls:
            from distributed import Client

            port = c.scheduler.address.rsplit(":", 1)[1]
            with pytest.raises(OSError):
                Client(f"tcp://127.0.0.1:{port}", timeout="3s")
    assert said and "127.0.0.1" in said[0] and (", TLS" in said[0]) == with_tls


# -- item 12: TLS ---------------------------------------------------------------------


def _handshake_then_read(port: int, ca: Path, cert: Path | None, key: Path | None) -> bytes:
    """A raw TLS connection to the scheduler; the first bytes it sends."""
    ctx = ssl.create_default_context(cafile=str(ca))
    ctx.check_hostname = False  # dask checks the CA, not host names
    if cert is not None:
        ctx.load_cert_chain(str(cert), str(key))
    with socket.create_connection(("127.0.0.1", port), timeout=10) as raw:
        with ctx.wrap_socket(raw) as s:
            s.settimeout(10)
            return s.recv(16)


@pytest.mark.cluster
def test_tls_scheduler_refuses_clients_without_a_certificate_of_its_ca(tls_cluster, certs, rogue):
    from distributed import Client
    from distributed.security import Security

    port = int(tls_cluster.rsplit(":", 1)[1])
    ca = certs / "ca.pem"
    # no certificate: the TLS 1.3 server aborts with "certificate required"
    with pytest.raises(ssl.SSLError, match="CERTIFICATE_REQUIRED"):
        _handshake_then_read(port, ca, None, None)
    # a certificate of another CA
    with pytest.raises(ssl.SSLError, match="UNKNOWN_CA"):
        _handshake_then_read(port, ca, rogue / "client.pem", rogue / "client-key.pem")
    # the cluster's client certificate: the scheduler talks (dask's handshake frame)
    assert len(_handshake_then_read(port, ca, certs / "client.pem", certs / "client-key.pem"))
    # a plain dask client on tcp:// (what reached the scheduler of the old compose file)
    with pytest.raises(OSError):
        Client(f"tcp://127.0.0.1:{port}", timeout="3s")
    sec = Security(
        tls_ca_file=str(ca),
        tls_client_cert=str(rogue / "client.pem"),
        tls_client_key=str(rogue / "client-key.pem"),
        require_encryption=True,
    )
    with pytest.raises(OSError):
        Client(tls_cluster, security=sec, timeout="3s")


@pytest.mark.cluster
def test_dask_client_with_the_tls_keys_connects(tls_cluster, certs, rogue):
    said: list[str] = []
    cfg = load_config(None, {"graph.scheduler": tls_cluster, **_tls(certs)})
    with dask_client(cfg, log=said.append) as c:
        assert c.scheduler.address == tls_cluster
        assert c.submit(pow, 2, 10).result() == 1024
        assert c.run_on_scheduler(lambda dask_scheduler: dask_scheduler.address) == tls_cluster
    assert said == [f"cluster: {tls_cluster} with 1 worker(s), TLS"]
    bad = load_config(None, {"graph.scheduler": tls_cluster, "graph.connect_timeout": 3.0,
                             **_tls(rogue)})  # fmt: skip
    with pytest.raises(JobError, match=f"cannot reach the dask scheduler at {tls_cluster}"):
        with dask_client(bad, log=said.append):
            pytest.fail("a certificate of another CA was accepted")


@pytest.mark.slow
@pytest.mark.cluster
def test_cli_run_on_the_tls_scheduler(tls_cluster, certs, tmp_path, capsys):
    import laspy

    rng = np.random.default_rng(5)
    xyz = np.round(rng.uniform(0, 30, (3000, 3)), 3)
    src = write_las(tmp_path / "scan.las", xyz)
    cfg = tmp_path / "tls.toml"
    cfg.write_text(
        "[graph]\n" + "".join(f'{k.split(".")[1]} = "{v}"\n' for k, v in _tls(certs).items())
    )
    out = tmp_path / "out"
    args = ["run", str(src), "--out", str(out), "--config", str(cfg), "--scheduler",
            tls_cluster, "--grid", "30", "--block", "10", "--no-progress", "--no-recording"]  # fmt: skip
    assert main(args) == 0, capsys.readouterr().err
    assert f"cluster: {tls_cluster} with 1 worker(s), TLS" in capsys.readouterr().err
    las = laspy.read(out / "points.laz")
    np.testing.assert_allclose(np.c_[las.x, las.y, las.z], xyz, atol=1e-9)


# -- item 12: the [graph] TLS keys at config time --------------------------------------


def test_tls_keys_are_checked_at_config_time(certs, tmp_path):
    keys = _tls(certs)
    assert load_config(None, keys).graph.tls_cert == keys["graph.tls_cert"]
    for drop in keys:  # all three or none
        part = {k: v for k, v in keys.items() if k != drop}
        name = drop.split(".")[1]
        with pytest.raises(ConfigError, match=f"without {name}: set all three of"):
            load_config(None, part)
    for key in keys:
        name = key.split(".")[1]
        missing = str(tmp_path / "nope.pem")
        with pytest.raises(ConfigError, match=rf"\[graph\] {name} = '{missing}': no such file"):
            load_config(None, {**keys, key: missing})
    junk = tmp_path / "junk.pem"
    junk.write_text("not a certificate\n")
    with pytest.raises(ConfigError, match=r"\[graph\] tls_ca_file = .* does not load"):
        load_config(None, {**keys, "graph.tls_ca_file": str(junk)})
    with pytest.raises(ConfigError, match=r"\[graph\] tls_cert = .* do not load"):
        load_config(None, {**keys, "graph.tls_key": str(certs / "worker-key.pem")})  # no match
    with pytest.raises(
        ConfigError, match=r"\[graph\] tls_key = 5 is out of range; valid: absent or a string"
    ):
        load_config(None, {**keys, "graph.tls_key": 5})


def test_tls_scheduler_needs_the_keys_and_the_keys_need_tls(certs):
    with pytest.raises(ConfigError) as err:
        load_config(None, {"graph.scheduler": "tls://10.0.0.1:8786"})
    assert "needs TLS: set [graph] tls_ca_file, tls_cert and tls_key" in str(err.value)
    assert "scripts/make_certs.sh" in str(err.value)
    with pytest.raises(ConfigError, match="is not encrypted but"):
        load_config(None, {"graph.scheduler": "tcp://10.0.0.1:8786", **_tls(certs)})
    assert load_config(None, {"graph.scheduler": "tls://10.0.0.1:8786", **_tls(certs)})


def test_cli_tls_scheduler_without_keys_is_exit_2(tmp_path, capsys):
    src = write_las(tmp_path / "a.las", np.random.default_rng(0).uniform(0, 1, (10, 3)))
    code = main(["run", str(src), "--out", str(tmp_path / "o"), "--scheduler", "tls://h:8786"])
    assert code == 2
    assert "needs TLS: set [graph] tls_ca_file" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_make_certs_refuses_to_overwrite_and_signs_with_one_ca(certs):
    res = subprocess.run(["bash", str(MAKE_CERTS), str(certs)], capture_output=True, text=True)
    assert res.returncode == 1 and "pass --force" in res.stderr
    for role in ("scheduler", "worker", "client"):
        ok = subprocess.run(
            ["openssl", "verify", "-CAfile", str(certs / "ca.pem"), str(certs / f"{role}.pem")],
            capture_output=True, text=True,
        )  # fmt: skip
        assert ok.returncode == 0, ok.stderr
        assert (certs / f"{role}-key.pem").stat().st_mode & 0o077 == 0  # owner only
    assert not list(certs.glob("ca-key*"))  # the CA key does not stay beside them


# -- issue 20: small local jobs run their workers as threads of the job's process ------------


def test_a_small_local_job_gets_in_process_workers():
    cfg = load_config(None, {"graph.workers": 2})
    taken = socket.socket()  # the default dashboard port busy: the job must not care
    try:
        taken.bind(("127.0.0.1", 8787))
    except OSError:
        pass  # already taken by someone else: the same situation
    said: list[str] = []
    children = {p.pid for p in psutil.Process().children(recursive=True)}
    before = _listening()
    try:
        with dask_client(cfg, log=said.append, n_points=10_000) as c:
            assert c.submit(os.getpid).result() == os.getpid()  # the task ran in this process
            info = c.scheduler_info(n_workers=-1)["workers"]
            assert sum(w["nthreads"] for w in info.values()) == 2
            assert {p.pid for p in psutil.Process().children(recursive=True)} <= children
            new = _listening() - before  # the dashboard: on loopback only, not on :8787
            assert new and all(ip == "127.0.0.1" and port != 8787 for _, ip, port in new), new
    finally:
        taken.close()
    assert said and said[0].startswith("cluster: in-process, 2 thread(s) (10000 points <= ")


@pytest.mark.parametrize(
    ("over", "n_points"),
    [({}, 500_001), ({}, None), ({"graph.in_process_points": 0}, 1)],
    ids=["above the bound", "count unknown", "bound 0"],
)
def test_other_local_jobs_get_worker_processes(over, n_points):
    cfg = load_config(None, {"graph.workers": 1, **over})
    said: list[str] = []
    with dask_client(cfg, log=said.append, n_points=n_points) as c:
        assert c.submit(os.getpid).result() != os.getpid()
    assert said[0].startswith("cluster: local, 1 worker process(es)")
