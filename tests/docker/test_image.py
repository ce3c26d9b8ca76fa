"""The image runs what the tests run: the compose services go through entrypoint.sh.

No Docker engine runs here, so the image is not built in CI; these checks keep
its files consistent with what the cluster test (tests/pipeline/test_cli.py)
exercises: the same entry point script, the same pinned versions.
"""

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
DOCKER = ROOT / "docker"


def test_dockerfile_installs_the_pinned_package_and_uses_the_entrypoint():
    text = (DOCKER / "Dockerfile").read_text()
    assert "pip install --no-cache-dir -c constraints.txt ." in text
    assert "COPY docker/entrypoint.sh /usr/local/bin/urbanmodel-entrypoint" in text
    assert 'ENTRYPOINT ["urbanmodel-entrypoint"]' in text
    for part in ("pipeline", "workers", "configs", "pyproject.toml", "constraints.txt"):
        assert part in text


def test_compose_services_use_the_tested_entrypoint_commands():
    text = (DOCKER / "compose.yaml").read_text()
    assert re.search(r'command: \["scheduler", "--host", "0.0.0.0", "--port", "8786"\]', text)
    assert re.search(r'command: \["worker", "tcp://scheduler:8786"\]', text)
    assert "urbanmodel-entrypoint run /data/input/*.la[sz]" in text
    assert "--scheduler tcp://scheduler:8786" in text
    assert text.count("${DATA:-./data}:/data") == 1  # one anchor shared by all services


def test_entrypoint_dispatches_and_rejects_a_bare_worker(tmp_path):
    entry = DOCKER / "entrypoint.sh"
    res = subprocess.run(["bash", str(entry), "worker"], capture_output=True, text=True)
    assert res.returncode == 2 and "usage: worker tcp://SCHEDULER:8786" in res.stderr
    res = subprocess.run(["bash", str(entry), "echo", "hello"], capture_output=True, text=True)
    assert res.stdout.strip() == "hello"


def test_constraints_pin_every_runtime_dependency():
    pins = {
        line.split("==")[0].lower().replace("_", "-")
        for line in (ROOT / "constraints.txt").read_text().splitlines()
        if "==" in line
    }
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
