"""The image runs what the tests run: the compose services go through entrypoint.sh.

No Docker engine runs here, so the image is not built in CI; these checks keep
its files consistent with what the cluster tests (tests/pipeline/test_cli.py,
tests/pipeline/test_cluster.py) exercise: the same entry point script, the same
pinned versions, TLS on and no published port by default (issue 16, items 12, 13).
"""

from __future__ import annotations

import importlib.metadata as md
import os
import re
import shutil
import subprocess
import tomllib
from pathlib import Path

import pytest
import yaml
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

ROOT = Path(__file__).resolve().parents[2]
DOCKER = ROOT / "docker"
ENTRY = DOCKER / "entrypoint.sh"
BUILD_TOOLS = {"setuptools", "wheel"}  # in the lock to build the package, not in constraints


def _dockerfile() -> str:
    return (DOCKER / "Dockerfile").read_text()


def _instructions(text: str) -> list[str]:
    """Dockerfile instructions, continuation lines joined, comments dropped."""
    joined = re.sub(r"\\\n", " ", text)
    return [ln.strip() for ln in joined.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]  # fmt: skip


def _lock() -> dict[str, tuple[str, list[str]]]:
    """docker/requirements.lock as {name: (version, [sha256, ...])}; asserts its form."""
    text = (DOCKER / "requirements.lock").read_text()
    out: dict[str, tuple[str, list[str]]] = {}
    for line in re.sub(r"\\\n", " ", text).splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        req, *opts = line.split()
        m = re.fullmatch(r"([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s;]+)", req)
        assert m, f"requirements.lock: {req!r} is not pinned as name==version"
        hashes = [o.removeprefix("--hash=sha256:") for o in opts]
        assert hashes, f"requirements.lock: {req} has no --hash"
        assert all(o.startswith("--hash=sha256:") for o in opts), line
        assert all(re.fullmatch(r"[0-9a-f]{64}", h) for h in hashes), line
        name = canonicalize_name(m.group(1))
        assert name not in out, f"requirements.lock: {name} twice"
        out[name] = (m.group(2), hashes)
    return out


def _constraints() -> dict[str, str]:
    pins = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if "==" in line:
            name, version = line.split("==")
            pins[canonicalize_name(name)] = version.strip()
    return pins


# -- Dockerfile ---------------------------------------------------------------------


def test_base_image_is_pinned_by_digest():
    froms = [ins for ins in _instructions(_dockerfile()) if ins.upper().startswith("FROM ")]
    assert froms, "no FROM"
    for ins in froms:
        assert re.fullmatch(r"FROM python:3\.11-slim@sha256:[0-9a-f]{64}( AS \w+)?", ins), ins


def test_dependencies_come_from_the_hashed_lock_and_the_package_without_deps():
    ins = _instructions(_dockerfile())
    pips = [i for i in ins if "pip install" in i]
    assert len(pips) == 2, pips
    lock, package = pips
    assert "--require-hashes" in lock and "-r docker/requirements.lock" in lock, lock
    assert "-c " not in lock  # the lock is the whole set; pip checks it is complete
    assert re.search(r"pip install --no-cache-dir --no-deps --no-build-isolation \.( |$)", package)
    assert "pip check" in package
    # the lock is copied before it is used, and the package after the lock is installed
    copy_lock = ins.index("COPY docker/requirements.lock ./docker/requirements.lock")
    assert copy_lock < ins.index(lock) < ins.index(package)
    for part in ("pipeline", "workers", "configs", "pyproject.toml", "constraints.txt"):
        assert any(i.startswith("COPY ") and part in i for i in ins[: ins.index(package)]), part
    assert "COPY docker/entrypoint.sh /usr/local/bin/urbanmodel-entrypoint" in ins
    assert 'ENTRYPOINT ["urbanmodel-entrypoint"]' in ins
    assert "USER urban" in ins


def test_every_lock_line_has_a_hash_and_the_constraints_version():
    lock = _lock()
    pins = _constraints()
    assert len(lock) > 20
    for name, (version, _) in lock.items():
        if name in BUILD_TOOLS:
            continue
        assert name in pins, f"requirements.lock: {name} is not in constraints.txt"
        assert version == pins[name], f"{name}: lock {version}, constraints.txt {pins[name]}"
    assert BUILD_TOOLS <= set(lock)  # --no-build-isolation builds with these


def test_the_lock_holds_every_runtime_dependency_of_the_package():
    """The closure of pyproject's dependencies (with extras, markers of this Linux
    CPython 3.11, as installed here) is pinned in the lock: pip --require-hashes
    would refuse to install an unpinned one, so a new dependency needs a new lock."""
    lock = _lock()
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    todo = [(Requirement(d), "") for d in deps]
    seen: set[tuple[str, str]] = set()
    while todo:
        req, extra = todo.pop()
        if req.marker is not None and not req.marker.evaluate({"extra": extra}):
            continue
        name = canonicalize_name(req.name)
        for ex in ["", *sorted(req.extras)]:
            if (name, ex) in seen:
                continue
            seen.add((name, ex))
            assert name in lock, f"{name} (needed by the package) is not in requirements.lock"
            assert req.specifier.contains(lock[name][0], prereleases=True), (req, lock[name])
            todo += [(Requirement(r), ex) for r in md.requires(req.name) or []]
    assert {n for n, _ in seen} >= {"numpy", "distributed", "lazrs", "msgpack", "pyarrow"}


# -- entry point --------------------------------------------------------------------


def _fake_bin(tmp_path: Path) -> Path:
    """`urbanmodel` and `dask` that print their arguments, first on PATH."""
    fake = tmp_path / "bin"
    fake.mkdir(exist_ok=True)
    for name in ("urbanmodel", "dask"):
        exe = fake / name
        exe.write_text(f'#!/bin/sh\necho "{name} $*"\n')
        exe.chmod(0o755)
    return fake


def _entry(tmp_path: Path, *args: str, **env: str) -> subprocess.CompletedProcess[str]:
    base = {k: v for k, v in os.environ.items() if not k.startswith("URBANMODEL_")}
    base["PATH"] = f"{_fake_bin(tmp_path)}{os.pathsep}{os.environ['PATH']}"
    return subprocess.run(
        ["bash", str(ENTRY), *args], capture_output=True, text=True, env={**base, **env}
    )


def test_entrypoint_dispatches_and_rejects_a_bare_worker(tmp_path):
    res = subprocess.run(["bash", str(ENTRY), "worker"], capture_output=True, text=True)
    assert res.returncode == 2 and "usage: worker tcp://SCHEDULER:8786" in res.stderr
    res = subprocess.run(["bash", str(ENTRY), "echo", "hello"], capture_output=True, text=True)
    assert res.stdout.strip() == "hello"


@pytest.mark.parametrize("cmd", ["run", "demo", "info", "config", "train", "calibrate"])
def test_entrypoint_routes_every_urbanmodel_command(tmp_path, cmd):
    res = _entry(tmp_path, cmd, "a.laz", "--out", "o b")
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == f"urbanmodel {cmd} a.laz --out o b"


def test_entrypoint_forwards_the_tls_flags(tmp_path):
    files = {}
    for var, name in [("CA_FILE", "ca.pem"), ("CERT", "c.pem"), ("KEY", "k.pem")]:
        (tmp_path / name).write_text("pem\n")
        files[f"URBANMODEL_TLS_{var}"] = str(tmp_path / name)
    tls = f"--tls-ca-file {tmp_path}/ca.pem --tls-cert {tmp_path}/c.pem --tls-key {tmp_path}/k.pem"
    res = _entry(tmp_path, "scheduler", "--port", "8786", **files)
    assert res.returncode == 0, res.stderr
    assert (
        res.stdout.strip()
        == f"dask scheduler --dashboard-address :8787 {tls} --protocol tls --port 8786"
    )
    res = _entry(tmp_path, "worker", "tls://s:8786", "--name", "w", **files)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == (
        f"dask worker tls://s:8786 --nworkers 1 --nthreads 1 --dashboard-address :0 {tls} --name w"
    )
    # without TLS variables: no TLS flags (the plain cluster test, test_cli.py)
    res = _entry(tmp_path, "scheduler", "--port", "1")
    assert res.stdout.strip() == "dask scheduler --dashboard-address :8787 --port 1"
    # a TLS worker on a tcp:// address, a missing variable, a missing file: exit 2
    res = _entry(tmp_path, "worker", "tcp://s:8786", **files)
    assert res.returncode == 2 and "must be tls://HOST:PORT" in res.stderr
    part = {k: v for k, v in files.items() if k != "URBANMODEL_TLS_KEY"}
    res = _entry(tmp_path, "scheduler", **part)
    assert res.returncode == 2 and "URBANMODEL_TLS_KEY is not set" in res.stderr
    res = _entry(tmp_path, "scheduler", **{**files, "URBANMODEL_TLS_CERT": "/nope.pem"})
    assert (
        res.returncode == 2
        and "URBANMODEL_TLS_CERT=/nope.pem is not a readable file" in res.stderr
    )
    assert "dask" not in res.stdout


# -- compose ------------------------------------------------------------------------


def _compose(name: str = "compose.yaml") -> dict:
    return yaml.safe_load((DOCKER / name).read_text())


def test_compose_is_tls_and_publishes_no_port_by_default():
    text = (DOCKER / "compose.yaml").read_text()
    services = _compose()["services"]
    assert set(services) == {"scheduler", "worker", "job"}
    for name, svc in services.items():
        assert "ports" not in svc, f"{name} publishes {svc['ports']}"
        assert "network_mode" not in svc  # host networking would expose every port
        assert svc["entrypoint"] == ["sh", "-c"] if name == "job" else "entrypoint" not in svc
        vols = svc["volumes"]
        assert "${DATA:-./data}:/data" in vols and "${CERTS:-./certs}:/certs:ro" in vols
        assert "./cluster.toml:/etc/urbanmodel/cluster.toml:ro" in vols
    assert text.count("${DATA:-./data}:/data") == 1  # one anchor shared by all services
    assert services["scheduler"]["command"] == ["scheduler", "--host", "0.0.0.0", "--port", "8786"]
    assert services["worker"]["command"] == ["worker", "tls://scheduler:8786"]
    for role in ("scheduler", "worker"):
        env = services[role]["environment"]
        assert env["URBANMODEL_TLS_CA_FILE"] == "/certs/ca.pem"
        assert env["URBANMODEL_TLS_CERT"] == f"/certs/{role}.pem"
        assert env["URBANMODEL_TLS_KEY"] == f"/certs/{role}-key.pem"
        assert env["URBANMODEL_DASHBOARD"].startswith("127.0.0.1:")
    job = " ".join(services["job"]["command"])
    assert "urbanmodel-entrypoint run /data/input/*.la[sz]" in job
    assert "--scheduler tls://scheduler:8786" in job
    assert "--config /etc/urbanmodel/cluster.toml" in job
    assert (
        "tcp://" not in text.split("name: urbanmodel", 1)[1]
    )  # no plain address below the header
    assert "scripts/make_certs.sh" in text and "compose.ports.yaml" in text  # documented


def test_the_ports_override_publishes_on_loopback_only():
    services = _compose("compose.ports.yaml")["services"]
    assert set(services) == {"scheduler"}
    ports = services["scheduler"]["ports"]
    assert ports and all(p.startswith("127.0.0.1:") for p in ports), ports
    assert {p.rsplit(":", 1)[1] for p in ports} == {"8786", "8787"}


def test_the_compose_job_config_is_a_valid_tls_config(tmp_path):
    """docker/cluster.toml, with /certs mapped to certificates made by
    scripts/make_certs.sh, is a config the job accepts (the files it names exist)."""
    from pipeline.config import load_config

    if shutil.which("openssl") is None:
        pytest.skip("the openssl command line is not installed")
    certs = tmp_path / "certs"
    res = subprocess.run(
        ["bash", str(ROOT / "scripts" / "make_certs.sh"), str(certs)],
        capture_output=True,
        text=True,
    )
    assert res.returncode == 0, res.stderr
    text = (DOCKER / "cluster.toml").read_text()
    assert text.count('"/certs/') == 3
    local = tmp_path / "cluster.toml"
    local.write_text(text.replace('"/certs/', f'"{certs}/'))
    g = load_config(local).graph
    assert g.scheduler == "tls://scheduler:8786" and g.min_workers >= 1
    assert Path(g.tls_cert).name == "client.pem" and Path(g.tls_key).name == "client-key.pem"
    assert Path(g.tls_ca_file).name == "ca.pem"


def test_constraints_pin_every_runtime_dependency():
    pins = _constraints()
    for dep in (
        "numpy",
        "scipy",
        "dask",
        "distributed",
        "laspy",
        "lazrs",
        "zarr",
        "opencv-python-headless",
        "rerun-sdk",
        "psutil",
    ):
        assert dep in pins, dep
