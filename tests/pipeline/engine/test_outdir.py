"""The output folder: no input is ever touched, one job per folder (issue 16, defects 1, 5)."""

import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT, write_las

from pipeline.cli import main
from pipeline.config import JobConfig
from pipeline.engine.outdir import LOCK_NAME, OUTPUT_NAMES, OutputLock, check_out_dir
from pipeline.errors import InputError, JobError
from pipeline.job import run_job


def _las(path: Path, n: int = 200, seed: int = 0) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_las(path, np.random.default_rng(seed).uniform(0, 10, (n, 3)))


def _bytes(p: Path) -> tuple[bytes, int]:
    return p.read_bytes(), p.stat().st_mtime_ns


# ------------------------------------------------------------------ defect 1
@pytest.mark.parametrize("name", ["points.laz", "points.las", "report.json", "dtm.png"])
def test_an_input_where_the_job_writes_is_refused_and_left_alone(tmp_path, capsys, name):
    """Defect 1: `run X/points.laz --out X` unlinked its own input before reading it."""
    src = _las(tmp_path / "X" / name)
    before = _bytes(src)
    code = main(["run", str(src), "--out", str(tmp_path / "X"), "--no-progress"])
    err = capsys.readouterr().err
    assert code == 1
    assert f"the input {src}" in err and "choose another --out" in err
    assert "Traceback" not in err
    assert _bytes(src) == before  # not touched
    assert not (tmp_path / "X" / "tiles.zarr").exists()  # nothing done


def test_an_input_inside_the_store_or_linked_to_an_output_is_refused(tmp_path):
    out = tmp_path / "o"
    inside = _las(out / "tiles.zarr" / "a.las")
    with pytest.raises(JobError, match="would overwrite or remove"):
        check_out_dir(out, [inside])
    # a hard link of an input under an output name: the same file by inode
    src = _las(tmp_path / "b.las")
    os.link(src, out / "points.las")
    with pytest.raises(JobError, match=r"b\.las"):
        check_out_dir(out, [src])
    # a symbolic link from an input name to an output file
    (tmp_path / "c.las").symlink_to(out / "points.las")
    with pytest.raises(JobError):
        check_out_dir(out, [tmp_path / "c.las"])


def test_inputs_elsewhere_in_out_are_allowed(tmp_path):
    """The demo keeps its scans in OUT/input/: that is not a file the job owns."""
    out = tmp_path / "o"
    src = _las(out / "input" / "scan.las")
    assert check_out_dir(out, [src]) == out.resolve()
    assert check_out_dir(tmp_path / "new", [src]) == (tmp_path / "new").resolve()


def test_out_that_is_a_file_is_a_clear_error(tmp_path, capsys):
    src = _las(tmp_path / "a.las")
    (tmp_path / "f").write_text("x")
    assert main(["run", str(src), "--out", str(tmp_path / "f"), "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert "is a file, not a folder" in err and "Traceback" not in err
    assert (tmp_path / "f").read_text() == "x"


def test_a_model_file_in_out_is_not_overwritten(tmp_path):
    from pipeline.engine.graph import PACKAGED_MODEL_GEOMETRY

    out = tmp_path / "o"
    out.mkdir()
    model = out / "points.las"  # a (silly) model file name the job would remove
    model.write_bytes(PACKAGED_MODEL_GEOMETRY.read_bytes())
    src = _las(tmp_path / "a.las")
    cfg = JobConfig().replace(**{"mcrf.model_file": str(model), "graph.progress": False})
    with pytest.raises(JobError, match="would overwrite or remove"):
        run_job([src], out, cfg, log=lambda m: None)
    assert model.read_bytes() == PACKAGED_MODEL_GEOMETRY.read_bytes()


def test_train_refuses_a_model_path_that_is_an_input(tmp_path, capsys):
    src = _las(tmp_path / "a.las")
    before = _bytes(src)
    assert main(["train", str(src), "--out", str(src), "--no-progress"]) == 1
    assert "would overwrite it" in capsys.readouterr().err
    assert _bytes(src) == before


# ------------------------------------------------------------------ defect 5
def test_a_second_lock_on_one_folder_fails_with_the_holder(tmp_path):
    with OutputLock(tmp_path / "o") as first:
        assert first.stale is None
        rec = json.loads((tmp_path / "o" / LOCK_NAME).read_text())
        assert rec["pid"] == os.getpid()
        with pytest.raises(JobError, match=rf"another urbanmodel job .*pid {os.getpid()}"):
            OutputLock(tmp_path / "o").acquire()
    assert not (tmp_path / "o" / LOCK_NAME).exists()  # released on exit
    with OutputLock(tmp_path / "o") as again:  # and free again
        assert again.stale is None


def test_a_dead_jobs_lock_is_detected_reported_and_taken_over(tmp_path):
    out = tmp_path / "o"
    out.mkdir()
    dead = {"pid": 999_999_999, "host": "gone", "started": time.time() - 60}
    (out / LOCK_NAME).write_text(json.dumps(dead))
    with OutputLock(out) as lock:
        assert lock.stale == dead
        msg = lock.stale_message()
        assert msg is not None and "no longer running" in msg and "999999999" in msg


def test_the_lock_is_released_when_the_holder_is_killed(tmp_path):
    out = tmp_path / "o"
    code = textwrap.dedent(
        f"""
        import sys, time
        sys.path.insert(0, {str(ROOT)!r})
        from pipeline.engine.outdir import OutputLock
        lock = OutputLock({str(out)!r}).acquire()
        print("locked", flush=True)
        time.sleep(60)
        """
    )
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout is not None and p.stdout.readline().strip() == "locked"
        src = _las(tmp_path / "a.las")
        cfg = JobConfig().replace(**{"graph.progress": False})
        # defect 5: the second job on the folder is refused, naming the first one
        with pytest.raises(JobError, match=rf"pid {p.pid}"):
            run_job([src], out, cfg, log=lambda m: None)
        assert not (out / "tiles.zarr").exists()
    finally:
        p.kill()
        p.wait()
        if p.stdout is not None:
            p.stdout.close()
    with OutputLock(out) as lock:  # SIGKILL drops the flock: the record is stale
        assert lock.stale is not None and lock.stale["pid"] == p.pid


def test_the_lock_is_held_for_the_whole_job(tmp_path, monkeypatch, dask_client):
    """A job holds the lock from before its first write to its return."""
    import pipeline.job as job

    src = _las(tmp_path / "a.las", n=500)
    seen: list[str] = []
    real = job.ingest

    def ingest_and_probe(*a, **k):
        with pytest.raises(JobError, match="another urbanmodel job"):
            OutputLock(tmp_path / "o").acquire()
        seen.append("ingest")
        return real(*a, **k)

    monkeypatch.setattr(job, "ingest", ingest_and_probe)
    cfg = JobConfig().replace(**{"grid.divisions": 4, "graph.progress": False})
    run_job([src], tmp_path / "o", cfg, client=dask_client, log=lambda m: None)
    assert seen == ["ingest"]
    assert not (tmp_path / "o" / LOCK_NAME).exists()
    # every file the job wrote is one the input check and the stale cleanup know
    written = {p.name for p in (tmp_path / "o").iterdir()} - {"tiles.zarr"}
    assert written and written <= set(OUTPUT_NAMES), written - set(OUTPUT_NAMES)
    with OutputLock(tmp_path / "o"):
        pass


def test_missing_input_does_not_create_out(tmp_path):
    with pytest.raises(InputError):
        run_job([tmp_path / "nope.las"], tmp_path / "o", JobConfig(), log=lambda m: None)
    assert not (tmp_path / "o").exists()
