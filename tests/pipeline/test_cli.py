"""The urbanmodel command line, and a job on a real dask scheduler + workers."""

import errno
import json
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import laspy
import numpy as np
import pytest
from conftest import AERIAL, need, stop_processes, write_las

from pipeline.cli import main

BIN = Path(sys.executable).parent


def test_info_prints_points_bounds_fields_crs(capsys):
    src = need(AERIAL / "autzen_trim.laz")
    assert main(["info", str(src)]) == 0
    out = capsys.readouterr().out
    assert "points     110000" in out and "point format 3" in out
    assert "NAD_1983_HARN_Lambert_Conformal_Conic" in out and "red, green, blue" in out
    assert main(["info", "--json", str(src)]) == 0
    row = json.loads(capsys.readouterr().out)[0]
    assert row["count"] == 110000 and row["has_rgb"]


@pytest.mark.parametrize(
    ("flags", "match"),
    [
        (["--grid", "0"], "[grid] divisions = 0 is out of range; valid: an integer 1..4096"),
        (["--halo", "-2"], "[grid] halo = -2.0 is out of range"),
        (["--workers", "-1"], "[graph] workers = -1 is out of range"),
        (["--scheduler", "nowhere"], "tcp://HOST:PORT"),
    ],
)
def test_bad_flags_fail_fast_naming_the_value(tmp_path, capsys, flags, match):
    src = tmp_path / "a.las"
    write_las(src, np.random.default_rng(0).uniform(0, 1, (10, 3)))
    assert main(["run", str(src), "--out", str(tmp_path / "o"), *flags]) == 2
    assert match in capsys.readouterr().err
    assert not (tmp_path / "o").exists()  # failed before any work


def test_missing_input_is_an_error_not_a_traceback(tmp_path, capsys):
    assert main(["run", str(tmp_path / "missing.laz"), "--out", str(tmp_path / "o")]) == 1
    assert "missing.laz: input file does not exist" in capsys.readouterr().err


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


ENTRY = Path(__file__).resolve().parents[2] / "docker" / "entrypoint.sh"


@pytest.mark.cluster
def test_job_on_a_real_scheduler_and_two_workers(tmp_path):
    """`dask scheduler` + 2 x `dask worker` on 127.0.0.1, the job via --scheduler.

    They are started through docker/entrypoint.sh, the image's entry point, so
    what is tested is what the containers run.
    """
    if shutil.which("dask", path=str(BIN)) is None:
        pytest.skip("the dask command line is not installed")
    port = _free_port()
    addr = f"tcp://127.0.0.1:{port}"
    env = {
        **os.environ,
        "PYTHONWARNINGS": "ignore",
        "PATH": f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}",
        "URBANMODEL_DASHBOARD": ":0",
    }
    logs = tmp_path / "logs"
    logs.mkdir()
    handles = [open(logs / f"{n}.log", "w") for n in ("scheduler", "worker0", "worker1")]
    procs = [
        subprocess.Popen(
            ["bash", str(ENTRY), "scheduler", "--host", "127.0.0.1", "--port", str(port)],
            stdout=handles[0],
            stderr=subprocess.STDOUT,
            env=env,
        )
    ]
    try:
        for i in range(2):
            procs.append(
                subprocess.Popen(
                    ["bash", str(ENTRY), "worker", addr, "--name", f"w{i}"],
                    stdout=handles[1 + i],
                    stderr=subprocess.STDOUT,
                    env=env,
                    cwd=tmp_path,
                )
            )
        from distributed import Client

        deadline = time.time() + 60
        while True:
            try:
                with Client(addr, timeout="5s") as c:
                    c.wait_for_workers(2, timeout=30)
                    break
            except (OSError, TimeoutError):
                if time.time() > deadline:
                    raise
                time.sleep(0.5)
        rng = np.random.default_rng(3)
        xyz = np.round(rng.uniform(0, 40, (6000, 3)), 3)
        src = write_las(tmp_path / "scan.las", xyz, rgb=rng.integers(0, 65535, (6000, 3)))
        out = tmp_path / "out"
        res = subprocess.run(
            [
                "bash",
                str(ENTRY),
                "run",
                str(src),
                "--out",
                str(out),
                "--scheduler",
                addr,
                "--grid",
                "40",
                "--block",
                "8",
                "--no-progress",
            ],
            capture_output=True,
            text=True,
            timeout=300,
            env=env,
        )
        assert res.returncode == 0, res.stderr
        assert f"cluster: {addr} with 2 worker(s)" in res.stderr
        report = json.loads((out / "report.json").read_text())
        assert report["points_out"] == 6000 and report["blocks"]["failed"] == 0
        las = laspy.read(out / "points.laz")
        np.testing.assert_allclose(np.c_[las.x, las.y, las.z], xyz, atol=1e-9)
        # both workers took part
        with Client(addr, timeout="5s") as c:
            ran = c.run(
                lambda dask_worker: len(dask_worker.data) + dask_worker.state.executed_count
            )
        assert len(ran) == 2 and all(v > 0 for v in ran.values())
    finally:
        stop_processes(procs)
        for h in handles:
            h.close()


def test_unreachable_scheduler_is_a_clear_error(tmp_path, capsys):
    src = write_las(tmp_path / "a.las", np.random.default_rng(0).uniform(0, 1, (10, 3)))
    port = _free_port()
    cfg = tmp_path / "c.toml"
    cfg.write_text("[graph]\nconnect_timeout = 2.0\n")
    code = main(
        [
            "run",
            str(src),
            "--out",
            str(tmp_path / "o"),
            "--config",
            str(cfg),
            "--scheduler",
            f"tcp://127.0.0.1:{port}",
        ]
    )
    assert code == 1
    assert f"cannot reach the dask scheduler at tcp://127.0.0.1:{port}" in capsys.readouterr().err


def test_division_size_too_small_exits_2_before_any_work(tmp_path, capsys):
    src = write_las(tmp_path / "a.las", np.random.default_rng(0).uniform(0, 20, (100, 3)))
    code = main(["run", str(src), "--out", str(tmp_path / "o"), "--division-size", "1e-5"])
    err = capsys.readouterr().err
    assert code == 2 and "[grid] division_size = 1e-05" in err and "Traceback" not in err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    ("err", "match"),
    [
        (OSError(errno.ENOSPC, "No space left on device", "/x/tiles.zarr/c/0"), "no space left"),
        (OSError(errno.EROFS, "Read-only file system", "/x/points.laz"), "read-only"),
        (PermissionError(errno.EACCES, "Permission denied", "/x/y"), "permission denied"),
    ],
)
def test_operating_system_errors_are_one_line_naming_the_path(
    tmp_path, capsys, monkeypatch, err, match
):
    """Defect 9: OS errors reached the user as raw tracebacks."""
    import pipeline.job

    def boom(*a, **k):
        raise err

    monkeypatch.setattr(pipeline.job, "run_job", boom)
    src = write_las(tmp_path / "a.las", np.random.default_rng(0).uniform(0, 1, (10, 3)))
    assert main(["run", str(src), "--out", str(tmp_path / "o")]) == 1
    out = capsys.readouterr().err
    assert out.count("\n") == 1 and err.filename in out and match in out


def test_an_unexpected_error_is_one_line_and_a_crash_file(tmp_path, capsys, monkeypatch):
    import pipeline.job

    def bug(*a, **k):
        raise KeyError("blocks/000024/label")

    monkeypatch.setattr(pipeline.job, "run_job", bug)
    monkeypatch.setenv("TMPDIR", str(tmp_path))
    monkeypatch.delenv("URBANMODEL_DEBUG", raising=False)
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", None)
    src = write_las(tmp_path / "a.las", np.random.default_rng(0).uniform(0, 1, (10, 3)))
    assert main(["run", str(src), "--out", str(tmp_path / "o")]) == 1
    out = capsys.readouterr().err
    assert "internal error: KeyError" in out and "Traceback" not in out
    crash = next(tmp_path.glob("urbanmodel-crash-*.txt"))
    assert "Traceback" in crash.read_text() and str(crash) in out


def test_demo_layout_flags_reach_the_simulator(tmp_path, capsys, monkeypatch):
    """`demo --layout random --layout-seed N` scans a block drawn from N (issue 18)."""
    import laspy

    import pipeline.job

    seen = {}

    def fake_run_job(inputs, out, cfg, log=None, manifest=None, **_kw):
        seen[out.name] = np.concatenate([laspy.read(p).xyz for p in inputs])
        return {"timings": {"total": 0.0}, "points_out": 0, "throughput_points_per_s": 0.0}

    monkeypatch.setattr(pipeline.job, "run_job", fake_run_job)
    for name, flags in [("fixed", []), ("r7", ["--layout", "random", "--layout-seed", "7"]),
                        ("r7b", ["--layout", "random", "--layout-seed", "7"]),
                        ("r8", ["--layout", "random", "--layout-seed", "8"])]:  # fmt: skip
        assert main(["demo", "--out", str(tmp_path / name), "--points", "5000", *flags]) == 0
    assert not np.array_equal(seen["fixed"], seen["r7"])
    np.testing.assert_array_equal(seen["r7"], seen["r7b"])  # a layout seed repeats its block
    assert not np.array_equal(seen["r7"], seen["r8"])
    assert main(["demo", "--out", str(tmp_path / "bad"), "--layout-seed", "-1"]) == 2
    assert "[scene] layout_seed = -1 is out of range" in capsys.readouterr().err
