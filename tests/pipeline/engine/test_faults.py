"""The fault matrix (issue 16): kills, a full disk and a read-only out folder.

Every case runs ``python -m pipeline.cli run`` in a subprocess on one tiny job
(a ~10 k point synthetic scan, 4 blocks, one worker) and ends either in a
complete output identical to a clean reference run's, after a rerun, or in a
clear one-line error and a state the same command resumes from. The disk and
mount cases need root (a tmpfs or a read-only bind mount inside a private
mount namespace, ``unshare -m``); they are skipped without it.

The module prints the matrix (case | exit | message | rerun identical) at its
end. Also here: the ordering of the store's ``fsync`` calls (issue 16, item 11)
and the failure path when a block's failed state cannot be recorded (item 9).
"""

from __future__ import annotations

import hashlib
import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from pipeline.engine.faults import KILL_ENV, PHASES
from pipeline.engine.store import TileStore, block_key, fsync_tree
from pipeline.engine.tiling import Grid

ROOT = Path(__file__).resolve().parents[3]
N_BLOCKS = 4  # --grid 40 --block 20
# worker processes even for this small job (the faults hit the workers' processes)
FAST = """\
[graph]
in_process_points = 0
[ransac]
max_hypotheses = 64
max_planes = 4
[planes]
sweeps = 10
burn_in = 2
[recording]
point_budget = 2000
"""
# outputs that a rerun must reproduce byte for byte (recording.rrd and the pngs are
# compared only when two clean runs agree on them: see ``_deterministic``)
EXACT = ("points.laz", "planes.json", "planes.ply", "patches.json", "patches.ply")
MATRIX: list[tuple[str, str, str, str]] = []  # case, exit, message, rerun identical


class NeedsFix(AssertionError):
    """A check that fails until a fix outside this branch's files lands (see xfail)."""


# ---------------------------------------------------------------- the job
@dataclass
class Job:
    inputs: list[Path]
    config: Path
    ref: Path
    work: Path
    deterministic: tuple[str, ...]

    def argv(self, out: Path) -> list[str]:
        return [
            sys.executable,
            "-m",
            "pipeline.cli",
            "run",
            *map(str, self.inputs),
            "--out",
            str(out),
            "--no-progress",
            "--grid",
            "40",
            "--block",
            "20",
            "--workers",
            "1",
            "--config",
            str(self.config),
        ]


@dataclass
class Run:
    rc: int
    err: str
    seconds: float

    @property
    def message(self) -> str:
        """The last line of stderr: the error (or the summary) the user sees."""
        lines = [ln for ln in self.err.splitlines() if ln.strip()]
        return lines[-1] if lines else ""


def _env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != KILL_ENV}
    env["PYTHONPATH"] = str(ROOT)
    env.update(extra)
    return env


def _alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _run(
    job: Job,
    out: Path,
    *,
    env: dict[str, str] | None = None,
    when: Callable[[Path], bool] | None = None,
    action: Callable[[subprocess.Popen[bytes]], None] | None = None,
    timeout: float = 300.0,
) -> Run:
    """Run the job's command; ``action(proc)`` once ``when(out)`` holds (polled).

    The command runs in its own session; a LocalCluster's workers notice a
    SIGKILLed driver and exit, and any that do not within 20 s are killed
    (the group is the one this call started).
    """
    err_path = job.work / f"stderr-{time.monotonic_ns()}.txt"
    t0 = time.perf_counter()
    with open(err_path, "wb") as err:
        p = subprocess.Popen(
            job.argv(out),
            env=env or _env(),
            stdout=subprocess.DEVNULL,
            stderr=err,
            cwd=job.work,
            start_new_session=True,
        )
        try:
            fired = when is None
            deadline = time.monotonic() + timeout
            while p.poll() is None:
                if time.monotonic() > deadline:
                    raise TimeoutError(f"{job.argv(out)} ran longer than {timeout} s")
                if not fired and when is not None and when(out):
                    fired = True
                    assert action is not None
                    action(p)
                time.sleep(0.05)
        finally:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
            p.wait()
            end = time.monotonic() + 20
            while _alive(p.pid) and time.monotonic() < end:
                time.sleep(0.2)
            if _alive(p.pid):
                os.killpg(p.pid, signal.SIGKILL)
    return Run(p.returncode, err_path.read_text(errors="replace"), time.perf_counter() - t0)


def _done_blocks(out: Path) -> list[int]:
    root = out / "tiles.zarr" / "blocks"
    done = []
    for meta in root.glob("*/zarr.json") if root.is_dir() else ():
        try:
            attrs = json.loads(meta.read_text()).get("attributes", {})
        except (OSError, ValueError):
            continue
        if attrs.get("state") == "done":
            done.append(int(meta.parent.name))
    return sorted(done)


def _strip_seconds(d: Any) -> Any:
    if isinstance(d, dict):
        return {k: _strip_seconds(v) for k, v in d.items() if "seconds" not in k}
    if isinstance(d, list):
        return [_strip_seconds(v) for v in d]
    return d


def _figures(out: Path) -> dict[str, Any]:
    rep = json.loads((out / "report.json").read_text())
    keys = ("state", "points_in", "points_out", "metrics", "planes", "patches", "supervoxels")
    return {k: _strip_seconds(rep.get(k)) for k in keys}


def _digest(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def _differences(job: Job, out: Path, *, report: bool = True) -> list[str]:
    """What differs from the reference run: output files, then the report's figures."""
    diffs = []
    for name in job.deterministic:
        if not (out / name).is_file():
            diffs.append(f"{name} missing")
        elif _digest(out / name) != _digest(job.ref / name):
            diffs.append(f"{name} differs")
    if "points.laz differs" in diffs:
        import laspy

        a, b = laspy.read(out / "points.laz"), laspy.read(job.ref / "points.laz")
        dims = [
            d
            for d in b.point_format.dimension_names
            if len(a.points) != len(b.points) or not np.array_equal(a[d], b[d])
        ]
        diffs.append(f"points.laz dimensions that differ: {dims}")
    if report:
        if not (out / "report.json").is_file():
            diffs.append("report.json missing")
        else:
            got, want = _figures(out), _figures(job.ref)
            diffs += [
                f"report {k}: {got[k]!r:.200} != {want[k]!r:.200}"
                for k in want
                if got[k] != want[k]
            ]
    return diffs


def _half_written(job: Job, out: Path) -> list[str]:
    """Final-named outputs of a failed run that are not the reference's (half-written)."""
    return [
        n
        for n in job.deterministic
        if (out / n).is_file() and _digest(out / n) != _digest(job.ref / n)
    ]


def _clear_error(run: Run, path: Path, codes: tuple[int, ...]) -> list[str]:
    """What keeps ``run``'s failure from being a clear, one-line error naming ``path``."""
    bad = []
    if run.rc not in codes:
        bad.append(f"exit {run.rc}, expected one of {codes}")
    if "Traceback (most recent call last)" in run.err:
        bad.append("a Python traceback on stderr")
    if not run.message.startswith("urbanmodel: ") or str(path) not in run.message:
        bad.append(f"the last line does not name {path}: {run.message!r}")
    return bad


def _record(case: str, run: Run, identical: str) -> None:
    msg = run.message if run.rc not in (0, -signal.SIGKILL) else ""
    MATRIX.append((case, str(run.rc), msg[:160], identical))


@pytest.fixture(scope="module")
def job(tmp_path_factory, request) -> Job:
    """The scan, the config and a clean reference run (run twice: what is exact)."""
    from pipeline.sim import SceneConfig, simulate_city_block, write_scans_las

    base = tmp_path_factory.mktemp("faults")
    scan = simulate_city_block(SceneConfig(n_points=10_000, stations=1))
    inputs = write_scans_las(scan, base / "input")
    cfg = base / "fast.toml"
    cfg.write_text(FAST)
    work = base / "work"
    work.mkdir()
    j = Job(inputs, cfg, base / "ref", work, EXACT)
    r = _run(j, j.ref)
    assert r.rc == 0, r.err
    assert _done_blocks(j.ref) == list(range(N_BLOCKS))

    def table() -> None:
        tr = request.config.pluginmanager.get_plugin("terminalreporter")
        capman = request.config.pluginmanager.get_plugin("capturemanager")
        if tr is None or capman is None or not MATRIX:
            return
        with capman.global_and_fixture_disabled():
            tr.write_line(f"\nfault matrix: {len(MATRIX)} cases")
            tr.write_line("case | exit | message | rerun identical")
            for row in MATRIX:
                tr.write_line(" | ".join(row))

    request.addfinalizer(table)
    MATRIX.append(("clean reference run", str(r.rc), f"{r.seconds:.0f} s", "-"))
    return j


def _deterministic(job: Job, other: Path) -> None:
    """Add the outputs two clean runs (the reference and ``other``) agree on."""
    extra = [
        n
        for n in ("dtm.png", "dsm.png", "confusion.png", "planes_convergence.png", "recording.rrd")
        if (job.ref / n).is_file()
        and (other / n).is_file()
        and _digest(job.ref / n) == _digest(other / n)
    ]
    job.deterministic = tuple(dict.fromkeys((*job.deterministic, *extra)))


# ------------------------------------------------------- SIGKILL of the driver
@pytest.mark.slow
def test_driver_sigkill_at_every_phase_and_mid_blocks_then_rerun(job, tmp_path):
    """SIGKILL at the start of each phase (``URBANMODEL_KILL_AT``) and after the first
    block is done; each run resumes what the killed one left, to the reference output.

    The runs form a chain on one out folder: the rerun after a kill at phase P is
    the run killed at the next phase, so every rerun is checked where it got to
    (the store complete, the blocks done, the outputs identical) and the last
    one, without the variable, is compared whole.
    """
    out = tmp_path / "out"
    assert PHASES == (
        "ingest", "occlusion", "blocks", "planes", "outputs", "recording", "report"
    )  # fmt: skip

    rows: list[tuple[str, Run]] = []  # in the matrix once the chain's last rerun is checked
    ok = False

    def killed(phase: str | None, **kw: Any) -> Run:
        env = _env(**{KILL_ENV: phase}) if phase else _env()
        r = _run(job, out, env=env, **kw)
        assert r.rc == -signal.SIGKILL, f"kill at {phase}: exit {r.rc}\n{r.err}"
        return r

    try:
        r = killed("ingest")
        store = out / "tiles.zarr"
        assert not (store / "zarr.json").exists() or not TileStore.open(store).complete
        rows.append(("driver SIGKILL at ingest", r))

        r = killed("occlusion")  # the stage is off here (no manifest): only the checkpoint
        assert TileStore.open(store).complete and _done_blocks(out) == []
        rows.append(("driver SIGKILL at occlusion", r))

        r = killed("blocks")
        assert TileStore.open(store).complete and _done_blocks(out) == []
        rows.append(("driver SIGKILL at blocks", r))

        # mid-phase: the test kills the driver once a block's state says done
        r = killed(
            None,
            when=lambda o: bool(_done_blocks(o)),
            action=lambda p: os.kill(p.pid, signal.SIGKILL),
        )
        n_done = len(_done_blocks(out))
        assert 1 <= n_done < N_BLOCKS, f"{n_done} blocks done when the driver was killed"
        rows.append((f"driver SIGKILL mid-blocks ({n_done} of {N_BLOCKS} done)", r))

        r = killed("planes")
        assert f"resume: {n_done} blocks already done, {N_BLOCKS - n_done} to run" in r.err
        assert _done_blocks(out) == list(range(N_BLOCKS))
        rows.append(("driver SIGKILL at planes", r))

        r = killed("outputs")
        assert "resume: 4 blocks already done, 0 to run" in r.err
        assert (store / "planes").is_dir() and not (out / "points.laz").exists()
        rows.append(("driver SIGKILL at outputs", r))

        r = killed("recording")
        assert _differences(job, out, report=False) == []  # the outputs of the rerun
        rows.append(("driver SIGKILL at recording", r))

        r = killed("report")
        assert (out / "recording.rrd").is_file() and not (out / "report.json").exists()
        rows.append(("driver SIGKILL at report", r))

        r = _run(job, out)
        assert r.rc == 0, r.err
        assert "ingest: reusing complete store" in r.err
        _deterministic(job, out)
        assert _differences(job, out) == []
        assert not list(out.glob("*.part")) and not list(store.rglob("*.partial"))
        ok = True
    finally:
        for case, run in rows:
            _record(case, run, "yes" if ok else "unverified (the chain failed)")
        if ok:
            same = f"yes: {', '.join(job.deterministic)}, report figures"
            MATRIX.append(("rerun after the kill chain", "0", "", same))


# ------------------------------------------------------- SIGKILL of a worker
def _kill_worker(p: subprocess.Popen[bytes]) -> None:
    import psutil

    workers = [
        c
        for c in psutil.Process(p.pid).children(recursive=True)
        if "spawn_main" in " ".join(c.cmdline())
    ]
    assert workers, "no worker process found under the driver"
    for w in workers:
        os.kill(w.pid, signal.SIGKILL)


@pytest.mark.slow
def test_worker_sigkill_during_the_blocks(job, tmp_path):
    """A worker SIGKILLed after the first block is done: the nanny starts a new one,
    the lost task runs again; the job ends done (or failed, exit 3, and resumes)."""
    out = tmp_path / "out"
    r = _run(job, out, when=lambda o: bool(_done_blocks(o)), action=_kill_worker)
    assert r.rc in (0, 3), r.err
    identical = "yes"
    if r.rc == 3:  # the lost blocks are recorded failed; the same command resumes
        assert "block(s) failed" in r.message, r.err
        r2 = _run(job, out)
        assert r2.rc == 0, r2.err
        identical = "yes, after a rerun"
    assert _differences(job, out) == []
    _record("worker SIGKILL mid-blocks", r, identical)


# ------------------------------------------------------- disk full, read-only
def _pages(root: Path, parts: tuple[str, ...] = ()) -> int:
    """Bytes a tmpfs holds for the files under ``root`` (whole 4 KiB pages)."""
    n = 0
    for p in root.rglob("*"):
        rel = p.relative_to(root).parts
        if p.is_file() and (not parts or rel[0] in parts or "/".join(rel[:2]) in parts):
            n += -(-p.stat().st_size // 4096) * 4096
    return n


_NS_OK: bool | None = None


def _need_namespace() -> None:
    global _NS_OK
    if _NS_OK is None:
        _NS_OK = (
            os.geteuid() == 0
            and shutil.which("unshare") is not None
            and subprocess.run(
                ["unshare", "-m", "--propagation", "private", "sh", "-c",
                 "mount -t tmpfs -o size=64k tmpfs /mnt && umount /mnt"],
                capture_output=True,
            ).returncode == 0
        )  # fmt: skip
    if not _NS_OK:
        pytest.skip("needs root and `unshare -m` (a tmpfs in a private mount namespace)")


def _in_namespace(script: str, timeout: float = 600) -> None:
    res = subprocess.run(
        ["unshare", "-m", "--propagation", "private", "sh", "-c", script],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=_env(),
    )
    assert res.returncode == 0, f"namespace script failed:\n{script}\n{res.stdout}\n{res.stderr}"


def _run_lines(job: Job, out: Path, tag: str) -> str:
    """Shell lines running the job on ``out`` into ``work/<tag>.rc`` and ``.err``."""
    w = job.work
    cmd = " ".join(shlex.quote(a) for a in job.argv(out))
    return f"{cmd} >/dev/null 2>{w}/{tag}.err; echo $? >{w}/{tag}.rc\n"


def _result(job: Job, tag: str) -> Run:
    rc = int((job.work / f"{tag}.rc").read_text())
    return Run(rc, (job.work / f"{tag}.err").read_text(errors="replace"), 0.0)


def bdirs(out: Path) -> list[Path]:
    return sorted(d for d in (out / "tiles.zarr" / "blocks").iterdir() if d.name.isdigit())


def _disk_free(job: Job, phase: str) -> int:
    """Free bytes that run out during ``phase`` of the reference job (from its files)."""
    ref = job.ref
    ingest = _pages(ref, ("tiles.zarr/zarr.json", "tiles.zarr/points", "tiles.zarr/offsets"))
    store = _pages(ref, ("tiles.zarr",))
    if phase == "ingest":
        return ingest // 2
    if phase == "blocks":
        # 90 % of the largest block (the first to run): it does not fit, a smaller one
        # does, and its failed state and the report fit in what is left
        largest = max(_pages(ref / "tiles.zarr" / "blocks", (d.name,)) for d in bdirs(ref))
        return ingest + largest * 9 // 10
    # outputs: every store array (merge, planes) fits, points.laz does not
    return store + _pages(ref, ("points.laz",)) // 2


@pytest.mark.slow
@pytest.mark.parametrize(
    "phase",
    [
        "ingest",
        "blocks",
        "outputs",
    ],
)  # fmt: skip
def test_disk_full_then_rerun_after_freeing_space(job, tmp_path, phase):
    """The out folder on a tmpfs whose free space runs out during ``phase`` (a
    ballast file takes the rest); then the ballast goes and the same command,
    in the same namespace, completes with the reference output."""
    _need_namespace()
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    out = mnt / "out"
    free = _disk_free(job, phase)
    size = _pages(job.ref) + (8 << 20)
    tag = f"full-{phase}"
    script = (
        "set -e\n"
        f"mount -t tmpfs -o size={size} tmpfs {mnt}\n"
        f"head -c {size - free} /dev/zero > {mnt}/ballast\n"
        "set +e\n"
        + _run_lines(job, out, f"{tag}-1")
        + f"cp -a {out} {tmp_path}/failed 2>/dev/null\n"
        f"rm {mnt}/ballast\n"
        + _run_lines(job, out, f"{tag}-2")
        + f"cp -a {out} {tmp_path}/rerun\n"
    )
    _in_namespace(script)
    first, second = _result(job, f"{tag}-1"), _result(job, f"{tag}-2")
    assert second.rc == 0, second.err
    diffs = _differences(job, tmp_path / "rerun")
    _record(f"disk full during {phase} ({free // 1024} KiB free)", first,
            "yes" if not diffs else f"NO: {diffs}")  # fmt: skip
    assert first.rc != 0, f"the job fitted in {free} bytes: no disk-full case"
    assert diffs == []
    if phase == "blocks":  # some blocks done, the others failed: exit 3 and a resumable state
        assert first.rc == 3, first.err
        assert "block(s) failed" in first.message and "No space left on device" in first.message
        failed = json.loads((tmp_path / "failed" / "report.json").read_text())
        assert failed["state"] == "failed" and 1 <= failed["blocks"]["run"] < N_BLOCKS
        n = failed["blocks"]["run"]
        assert f"resume: {n} blocks already done, {N_BLOCKS - n} to run" in second.err
    bad = _clear_error(first, out, (1, 3))
    if (tmp_path / "failed").is_dir():
        half = _half_written(job, tmp_path / "failed")
        bad += [f"half-written final outputs: {half}"] if half else []
    if bad:
        raise NeedsFix("; ".join(bad) + f"\nstderr:\n{first.err[-3000:]}")


@pytest.mark.slow
def test_read_only_out_folder(job, tmp_path):
    """An out folder (holding a finished job) on a read-only bind mount: a clear
    error, exit 1, and nothing in it touched."""
    _need_namespace()
    src, ro = tmp_path / "src", tmp_path / "ro"
    shutil.copytree(job.ref, src)
    ro.mkdir()
    before = {p.relative_to(src): _digest(p) for p in src.rglob("*") if p.is_file()}
    script = (
        "set -e\n"
        f"mount --bind {src} {ro}\n"
        f"mount -o remount,bind,ro {ro}\n"
        "set +e\n" + _run_lines(job, ro, "readonly")
    )
    _in_namespace(script)
    r = _result(job, "readonly")
    after = {p.relative_to(src): _digest(p) for p in src.rglob("*") if p.is_file()}
    assert after == before
    _record("read-only out folder", r, "- (nothing touched)")
    assert r.rc != 0, r.err
    bad = _clear_error(r, ro, (1,))
    if bad:
        raise NeedsFix("; ".join(bad) + f"\nstderr:\n{r.err[-3000:]}")


# ------------------------------------------------------------- durability
def _tiny_store(path: Path) -> TileStore:
    grid = Grid(x0=0.0, y0=0.0, dx=1.0, dy=1.0, nx=4, ny=4, bx=2, by=2)
    return TileStore.create(
        path, grid=grid, n_points=100, fields=["xyz", "index"], shard_points=4096, attrs={}
    )


def _fsync_log(monkeypatch) -> list[tuple[str, dict[str, Any] | None]]:
    """Record every ``os.fsync``: the path and, for a zarr.json, its attributes then."""
    log: list[tuple[str, dict[str, Any] | None]] = []
    real = os.fsync

    def spy(fd: int) -> None:
        path = os.readlink(f"/proc/self/fd/{fd}")
        attrs = None
        meta = Path(path) / "zarr.json" if os.path.isdir(path) else None
        if path.endswith("zarr.json"):
            attrs = json.loads(Path(path).read_text()).get("attributes", {})
        elif meta is not None and meta.is_file():
            attrs = json.loads(meta.read_text()).get("attributes", {})
        log.append((path, attrs))
        real(fd)

    monkeypatch.setattr(os, "fsync", spy)
    return log


def test_block_data_is_on_disk_before_its_done_state(tmp_path, monkeypatch):
    store = _tiny_store(tmp_path / "tiles.zarr")
    log = _fsync_log(monkeypatch)
    rng = np.random.default_rng(0)
    arrays = {
        "label": rng.integers(0, 5, 300),
        "normal": rng.normal(size=(300, 3)),
        "n": np.zeros(0),
    }
    store.write_block(3, arrays, {"state": "done", "points": 300})
    bdir = (tmp_path / "tiles.zarr" / block_key(3)).resolve()
    state = str(bdir / "zarr.json")
    data = {str(p) for p in bdir.rglob("*") if p.is_file() and str(p) != state}
    assert len(data) == 5  # three arrays' metadata, two chunks (the empty one has none)
    paths = [p for p, _ in log]
    i_state = paths.index(state)
    assert log[i_state][1] == {"state": "done", "points": 300}
    # every data file was flushed, before the state was written (its zarr.json had none)
    flushed_before = {p for p, a in log[:i_state] if p in data}
    assert flushed_before == data
    for p, attrs in log[:i_state]:
        if p.startswith(str(bdir)) and attrs is not None:
            assert "state" not in attrs, p
    # then the block's directory and blocks/ (the names) after the state
    after = paths[i_state + 1 :]
    assert str(bdir) in after and str(bdir.parent) in after
    assert store.block_state(3) == {"state": "done", "points": 300}


def test_ingest_complete_flag_after_its_arrays_are_on_disk(tmp_path, monkeypatch):
    store = _tiny_store(tmp_path / "tiles.zarr")
    store.write_offsets(np.arange(17, dtype=np.int64) * 6)
    store.write_ranges(0, {"xyz": np.ones((100, 3)), "index": np.arange(100)})
    log = _fsync_log(monkeypatch)
    store.mark_complete({"points": 100})
    root = (tmp_path / "tiles.zarr").resolve()
    meta = str(root / "zarr.json")
    files = {str(p) for p in root.rglob("*") if p.is_file() and str(p) != meta}
    assert any("/points/xyz/c/" in f for f in files) and any("/offsets/c/" in f for f in files)
    paths = [p for p, _ in log]
    i = paths.index(meta)
    assert log[i][1] is not None and log[i][1]["ingest"] == {"complete": True, "points": 100}
    assert {p for p in paths[:i] if p in files} == files
    assert all(a is None or not a.get("ingest", {}).get("complete") for _, a in log[:i])
    assert str(root) in paths[i + 1 :] and str(root.parent) in paths[i + 1 :]
    assert TileStore.open(root).complete


def test_fsync_tree_counts_and_skips(tmp_path):
    (tmp_path / "a" / "b").mkdir(parents=True)
    (tmp_path / "a" / "b" / "f").write_bytes(b"x")
    (tmp_path / "g").write_bytes(b"y")
    (tmp_path / "g.123.partial").write_bytes(b"z")  # zarr's unfinished write: not flushed
    assert fsync_tree(tmp_path) == 2 + 3
    assert fsync_tree(tmp_path, skip={tmp_path / "g"}) == 1 + 3


# --------------------------------------- a failure that cannot be recorded
def test_unrecordable_failed_state_stays_on_the_failure_path(tmp_path, monkeypatch):
    """mark_block_failed raising (a full disk) must not replace the block's error:
    the failure is kept in memory and the message says it could not be recorded."""
    from distributed import Client, LocalCluster

    from pipeline.config import JobConfig
    from pipeline.engine.graph import FAIL_ENV, raise_for_failures, run_graph
    from pipeline.errors import BlockFailedError, StoreError

    store = _tiny_store(tmp_path / "tiles.zarr")
    rng = np.random.default_rng(1)
    xyz = np.c_[rng.uniform(0, 4, (100, 2)), rng.uniform(0, 1, 100)]
    d = store.grid.division_ordinal(xyz[:, 0], xyz[:, 1])
    order = np.argsort(d, kind="stable")
    off = np.zeros(17, dtype=np.int64)
    np.cumsum(np.bincount(d, minlength=16), out=off[1:])
    store.write_offsets(off)
    store.write_ranges(0, {"xyz": xyz[order], "index": order})
    store.mark_complete({"points": 100})

    def full(self, block, error):
        raise StoreError(f"{self.path}/blocks/{block:06d}: cannot write (No space left on device)")

    monkeypatch.setattr(TileStore, "mark_block_failed", full)
    monkeypatch.setenv(FAIL_ENV, "1")
    cfg = JobConfig().replace(
        **{"graph.stages": ["division_stats"], "graph.retries": 0, "graph.progress": False}
    )
    with LocalCluster(n_workers=1, processes=False, dashboard_address=":0") as lc, Client(lc) as c:
        res = run_graph(store, cfg, c)
    assert sorted(res.failed) == [1] and "injected failure in block 1" in res.failed[1]
    assert sorted(res.unrecorded) == [1] and "No space left" in res.unrecorded[1]
    assert len(res.done) == 3
    with pytest.raises(BlockFailedError, match=r"1 block\(s\) failed: 1; first error") as ei:
        raise_for_failures(res, store.path)
    assert "could not be recorded" in str(ei.value) and "run again" in str(ei.value)
    assert store.block_state(1) is None  # no state: the block runs again next time
