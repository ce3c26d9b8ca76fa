"""A store any worker can reach (issue 22 item 2): ``--store URL``.

The unit tests run :class:`TileStore` on ``memory://`` next to a local store. The
job tests run ``python -m pipeline.cli run`` in subprocesses against a real S3
API on 127.0.0.1 (moto's server, started here): the same job on the local path
and on ``s3://`` gives byte-identical outputs, with a ``dask scheduler`` and two
``dask worker`` processes that share nothing but the URL (each its own working
folder; the store is in no local folder); a job whose blocks partly fail resumes
on S3 and redoes only those; an unreachable endpoint, missing credentials, a
read-only bucket, a missing bucket, credentials in the URL and another job's
store are each one clear line (exit 1, no traceback) with nothing written.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from pipeline.engine.store import StoreURL, TileStore, block_key, parse_store, probe_store
from pipeline.engine.tiling import make_grid
from pipeline.errors import StoreError

ROOT = Path(__file__).resolve().parents[3]
BUCKET = "urbanmodel-test"
KEY_ID, SECRET = "AKIDTESTSTORE0001", "test-secret-never-printed-0001"
# worker processes for this small job; a short sampler (the faults matrix's config)
FAST = """\
[graph]
in_process_points = 0
min_workers = 2
[ransac]
max_hypotheses = 64
max_planes = 4
[planes]
sweeps = 10
burn_in = 2
[recording]
point_budget = 2000
"""
EXACT = ("points.laz", "planes.json", "planes.ply", "patches.json", "patches.ply")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# ------------------------------------------------------------ unit: the URL
def test_parse_store_local_paths_file_urls_and_fsspec_urls(tmp_path):
    assert parse_store(tmp_path / "t.zarr") == tmp_path / "t.zarr"
    assert parse_store(str(tmp_path / "t.zarr")) == tmp_path / "t.zarr"
    assert parse_store(f"file://{tmp_path}/t.zarr") == tmp_path / "t.zarr"
    loc = parse_store("memory://unit-parse/tiles/")
    assert isinstance(loc, StoreURL) and str(loc) == "memory://unit-parse/tiles"
    assert str(loc / "blocks") == "memory://unit-parse/tiles/blocks"


@pytest.mark.parametrize(
    ("url", "says"),
    [
        (f"s3://{KEY_ID}:{SECRET}@bucket/prefix", "holds credentials"),
        ("s3://bucket/prefix?endpoint=http://x", "no query or fragment"),
        ("nosuchproto://bucket/prefix", "unknown protocol"),
        ("s3:///prefix", "no bucket"),
        ("file://otherhost/data/t.zarr", "names a local path"),
    ],
)
def test_parse_store_refuses_bad_urls_without_echoing_credentials(url, says):
    with pytest.raises(StoreError) as ei:
        parse_store(url)
    msg = str(ei.value)
    assert says in msg and msg.startswith("--store ")
    assert SECRET not in msg and KEY_ID not in msg


# ------------------------------------------------------ unit: the store API
def _fill(store: TileStore) -> None:
    """The same writes on any store: the ingest's, two blocks, a failure, tables."""
    rng = np.random.default_rng(7)
    store.write_offsets(np.linspace(0, 100, 17).astype(np.int64))
    store.write_ranges(
        0,
        {
            "xyz": rng.normal(size=(100, 3)),
            "source": np.zeros(100, np.uint16),
            "index": np.arange(100, dtype=np.int64),
        },
    )
    store.mark_complete({"points": 100})
    store.write_block(1, {"label": np.arange(25, dtype=np.int32)}, {"state": "done", "chain": "c"})
    store.write_block(3, {"label": np.ones(25, np.int32)}, {"state": "done", "chain": "c"})
    store.mark_block_failed(2, "RuntimeError: boom")
    store.create_point_field("moving")
    store.write_range("moving", 10, np.ones(5, np.uint8))
    store.rename_point_field("moving", "photo")
    store.write_array("planes/normal", rng.normal(size=(4, 3)), chunks=(4, 3), attrs={"k": 1})


def _snapshot(store: TileStore) -> dict[str, Any]:
    out: dict[str, Any] = {
        "complete": store.complete,
        "states": store.block_states(),
        "state_1": store.block_state(1),
        "state_0": store.block_state(0),
        "arrays_1": store.block_arrays(1),
        "fields": [store.has_point_field(n) for n in ("xyz", "moving", "photo")],
        "groups": [store.has_group(n) for n in ("planes", "patches")],
        "planes_exist": (store.path / "planes").exists(),
    }
    out["xyz"] = store.read_range("xyz", 0, 100)
    out["photo"] = store.read_range("photo", 0, 100)
    out["label_1"] = store.read_block(1, "label")
    out["planes"] = store.read_array("planes/normal")
    out["point_blocks"] = store.point_blocks()
    return out


def _new(loc: Any) -> TileStore:
    grid = make_grid((0.0, 0.0, 10.0, 10.0), divisions=4, block=2)
    return TileStore.create(
        loc, grid=grid, n_points=100, fields=["xyz", "source", "index"], shard_points=64,
        attrs={"owner": {"token": "t"}},
    )  # fmt: skip


def test_memory_store_reads_back_what_a_local_store_does(tmp_path):
    """Every TileStore operation the job uses, on memory:// and on a local path."""
    local, remote = _new(tmp_path / "tiles.zarr"), _new("memory://unit-same/tiles")
    assert remote.remote and not local.remote and remote.url == "memory://unit-same/tiles"
    for st in (local, remote):
        _fill(st)
    a = _snapshot(TileStore.open(local.url, mode="r+"))
    b = _snapshot(TileStore.open(remote.url, mode="r+"))
    assert a.keys() == b.keys()
    for k in a:
        if isinstance(a[k], tuple) and isinstance(a[k][0], np.ndarray):  # read_array
            np.testing.assert_array_equal(a[k][0], b[k][0])
            assert a[k][1] == b[k][1]
        elif isinstance(a[k], np.ndarray):
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
        else:
            assert a[k] == b[k], k
    assert b["states"][2]["state"] == "failed" and sorted(b["states"]) == [1, 2, 3]
    assert b["fields"] == [True, False, True]  # renamed: the old name is gone
    np.testing.assert_array_equal(b["photo"][10:15], 1)
    for st in (local, remote):
        st.remove_group("planes")
        st.clear_blocks()
        assert not st.has_group("planes") and st.block_states() == {}


def test_inspect_tells_empty_a_store_and_other_data(tmp_path):
    assert TileStore.inspect("memory://unit-inspect/none")[0] == "empty"
    _new("memory://unit-inspect/store")
    kind, attrs = TileStore.inspect("memory://unit-inspect/store")
    assert kind == "store" and attrs["owner"] == {"token": "t"}
    other = parse_store("memory://unit-inspect/other")
    assert isinstance(other, StoreURL)
    other.fs.sync_fs.pipe_file(f"{other.root}/notes.txt", b"someone's data")
    assert TileStore.inspect(other) == ("other", {"entries": 1})
    (tmp_path / "d").mkdir()
    assert TileStore.inspect(tmp_path / "d")[0] == "empty"
    (tmp_path / "d" / "x").write_text("x")
    assert TileStore.inspect(tmp_path / "d")[0] == "other"


def test_remote_block_state_is_put_last_and_a_failed_block_leaves_nothing(monkeypatch):
    """The done marker (the block group's zarr.json with its state) is the last put of
    a block; a put that fails mid-block leaves no state and no objects."""
    store = _new("memory://unit-order/tiles")
    wrapper = store.path.fs  # type: ignore[union-attr]
    puts: list[tuple[str, bool]] = []  # (key, whether it carries the done state)
    orig = wrapper._pipe_file

    async def spy(path: str, value: bytes, *a: Any, **k: Any) -> Any:
        puts.append((path, b'"state"' in bytes(value)))
        if os.environ.get("UNIT_FAIL_PUT") and path.endswith("/c/0"):
            raise PermissionError("Access Denied")
        return await orig(path, value, *a, **k)

    monkeypatch.setattr(wrapper, "_pipe_file", spy)
    arrays = {"label": np.arange(10, dtype=np.int32), "normal": np.ones((10, 3))}
    store.write_block(0, arrays, {"state": "done", "chain": "c"})
    meta = f"{store.path.root}/{block_key(0)}/zarr.json"  # type: ignore[union-attr]
    first_state = next(i for i, (_, state) in enumerate(puts) if state)
    assert {k for k, state in puts if state} == {meta} and puts[-1] == (meta, True)
    data = [i for i, (k, _) in enumerate(puts) if k.endswith(("/c/0", "/c/0/0"))]
    assert len(data) == 2 and max(data) < first_state  # every chunk before the state
    assert store.block_state(0) == {"state": "done", "chain": "c"}

    monkeypatch.setenv("UNIT_FAIL_PUT", "1")
    with pytest.raises(StoreError, match=r"memory://unit-order/tiles/blocks/000001.*Access"):
        store.write_block(1, arrays, {"state": "done", "chain": "c"})
    assert store.block_state(1) is None and store._list_dir(block_key(1)) == []


def test_probe_store_writes_nothing_it_keeps():
    loc = probe_store("memory://unit-probe/tiles")
    assert isinstance(loc, StoreURL) and TileStore.inspect(loc)[0] == "empty"


# -------------------------------------------------------- the S3 fixtures
@pytest.fixture(scope="module")
def s3() -> Iterator[str]:
    """moto's S3 server on 127.0.0.1 (a free port) with the test bucket; its URL."""
    pytest.importorskip("s3fs")
    server_mod = pytest.importorskip("moto.server")
    port = _free_port()
    server = server_mod.ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    endpoint = f"http://127.0.0.1:{port}"
    try:
        _client(endpoint).create_bucket(Bucket=BUCKET)
        yield endpoint
    finally:
        server.stop()


def _client(endpoint: str) -> Any:
    import boto3

    return boto3.client(
        "s3", endpoint_url=endpoint, aws_access_key_id=KEY_ID,
        aws_secret_access_key=SECRET, region_name="us-east-1",
    )  # fmt: skip


def _objects(endpoint: str, prefix: str) -> dict[str, Any]:
    """Key -> LastModified of every object under ``prefix`` of the test bucket."""
    pages = (
        _client(endpoint).get_paginator("list_objects_v2").paginate(Bucket=BUCKET, Prefix=prefix)
    )
    return {o["Key"]: o["LastModified"] for p in pages for o in p.get("Contents", [])}


def _env(endpoint: str | None, **extra: str | None) -> dict[str, str]:
    """A subprocess's environment: this worktree on the path, S3 credentials and the
    endpoint (``None`` values are removed), no credential files or instance role."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("AWS_", "URBANMODEL_"))}
    env["PYTHONPATH"] = str(ROOT)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env.update(
        AWS_ACCESS_KEY_ID=KEY_ID, AWS_SECRET_ACCESS_KEY=SECRET, AWS_DEFAULT_REGION="us-east-1",
        AWS_SHARED_CREDENTIALS_FILE="/nonexistent/credentials", AWS_CONFIG_FILE="/nonexistent/config",
        AWS_EC2_METADATA_DISABLED="true",
    )  # fmt: skip
    if endpoint is not None:
        env["AWS_ENDPOINT_URL"] = endpoint
    for k, v in extra.items():
        if v is None:
            env.pop(k, None)
        else:
            env[k] = v
    return env


class Scan:
    def __init__(self, inputs: list[Path], config: Path, work: Path) -> None:
        self.inputs, self.config, self.work = inputs, config, work

    def argv(self, out: Path, *extra: str) -> list[str]:
        return [
            sys.executable, "-m", "pipeline.cli", "run", *map(str, self.inputs),
            "--out", str(out), "--no-progress", "--grid", "40", "--block", "20",
            "--config", str(self.config), *extra,
        ]  # fmt: skip


@pytest.fixture(scope="module")
def scan(tmp_path_factory) -> Scan:
    from pipeline.sim import SceneConfig, simulate_city_block, write_scans_las

    base = tmp_path_factory.mktemp("store_url")
    inputs = write_scans_las(simulate_city_block(SceneConfig(n_points=10_000, stations=1)),
                             base / "input")  # fmt: skip
    cfg = base / "fast.toml"
    cfg.write_text(FAST)
    (base / "work").mkdir()
    return Scan(inputs, cfg, base / "work")


def _run(argv: list[str], env: dict[str, str], cwd: Path, timeout: float = 600) -> Any:
    t0 = time.perf_counter()
    res = subprocess.run(argv, env=env, cwd=cwd, capture_output=True, text=True, timeout=timeout)
    res.seconds = time.perf_counter() - t0  # type: ignore[attr-defined]
    return res


@contextmanager
def _cluster(base: Path, env: dict[str, str]) -> Iterator[str]:
    """``dask scheduler`` and two ``dask worker`` processes on 127.0.0.1, each in a
    folder of its own: they share nothing but the scheduler's address and the URL."""
    port = _free_port()
    addr = f"tcp://127.0.0.1:{port}"
    procs: list[subprocess.Popen[bytes]] = []
    try:
        for name, cmd in [
            ("scheduler", ["dask", "scheduler", "--host", "127.0.0.1", "--port", str(port),
                           "--no-dashboard"]),
            ("worker-a", ["dask", "worker", addr, "--nworkers", "1", "--nthreads", "1",
                          "--no-dashboard", "--local-directory", str(base / "worker-a")]),
            ("worker-b", ["dask", "worker", addr, "--nworkers", "1", "--nthreads", "1",
                          "--no-dashboard", "--local-directory", str(base / "worker-b")]),
        ]:  # fmt: skip
            d = base / name
            d.mkdir(parents=True, exist_ok=True)
            with open(d / "log.txt", "wb") as log:
                procs.append(
                    subprocess.Popen(
                        cmd,
                        cwd=d,
                        env=env,
                        stdout=log,
                        stderr=subprocess.STDOUT,
                        start_new_session=True,
                    )
                )
            if name == "scheduler":
                deadline = time.monotonic() + 60
                while True:
                    try:
                        socket.create_connection(("127.0.0.1", port), timeout=1).close()
                        break
                    except OSError:
                        if time.monotonic() > deadline:
                            raise TimeoutError("dask scheduler did not start") from None
                        time.sleep(0.2)
        yield addr
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()


def _digest(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def _strip_seconds(d: Any) -> Any:
    if isinstance(d, dict):
        return {k: _strip_seconds(v) for k, v in d.items() if "seconds" not in k}
    if isinstance(d, list):
        return [_strip_seconds(v) for v in d]
    return d


def _figures(out: Path) -> dict[str, Any]:
    rep = json.loads((out / "report.json").read_text())
    keys = ("state", "points_in", "points_out", "metrics", "planes", "patches", "supervoxels",
            "grid", "block_stats")  # fmt: skip
    return {k: _strip_seconds(rep.get(k)) for k in keys}


def _differences(a: Path, b: Path) -> list[str]:
    diffs = [n for n in EXACT if _digest(a / n) != _digest(b / n)]
    fa, fb = _figures(a), _figures(b)
    return diffs + [f"report {k}" for k in fa if fa[k] != fb[k]]


@pytest.fixture(scope="module")
def local_ref(scan) -> Path:
    """The job on the local path (``--out/tiles.zarr``), a job-started cluster."""
    out = scan.work.parent / "local"
    res = _run(scan.argv(out, "--workers", "2"), _env(None), scan.work)
    assert res.returncode == 0, res.stderr
    print(f"\nlocal-path job: {res.seconds:.1f} s")
    return out


# ------------------------------------------------------------ the S3 jobs
@pytest.mark.slow
@pytest.mark.cluster
def test_the_same_job_on_s3_with_two_workers_gives_identical_outputs(s3, scan, local_ref):
    out = scan.work.parent / "on_s3"
    url = f"s3://{BUCKET}/jobs/identical"
    env = _env(s3)
    with _cluster(scan.work.parent / "cluster", env) as addr:
        res = _run(scan.argv(out, "--scheduler", addr, "--store", url), env, scan.work)
        assert res.returncode == 0, res.stderr
        from distributed import Client

        with Client(addr, timeout=30) as client:  # which worker ran which block task
            ran = client.run(
                lambda dask_worker: sorted(
                    {str(e[0]) for e in dask_worker.state.log if str(e[0]).startswith("block-")}
                )
            )
    assert len(ran) == 2 and all(ran.values()), ran  # both workers ran blocks
    assert sum(len(v) for v in ran.values()) == 4
    print(f"\nS3 job (scheduler + 2 workers): {res.seconds:.1f} s")
    assert _differences(local_ref, out) == []
    # the store is on S3 only: nothing of it in the output folder
    assert not (out / "tiles.zarr").exists() and not (out / "tiles.zarr.staging").exists()
    objs = _objects(s3, "jobs/identical/")
    assert "jobs/identical/zarr.json" in objs
    assert all(f"jobs/identical/blocks/{b:06d}/zarr.json" in objs for b in range(4))
    assert not [k for k in objs if ".urbanmodel-probe-" in k]
    rep = json.loads((out / "report.json").read_text())
    assert rep["store"] == url and rep["outputs"]["store"] == url
    rec = json.loads((out / "store.json").read_text())
    assert rec["store"] == url and rec["owner"]["out"] == str(out.resolve())
    for text in ((out / "report.json").read_text(), (out / "store.json").read_text(),
                 res.stderr):  # fmt: skip
        assert SECRET not in text and KEY_ID not in text

    # a rerun finds the store from --out/store.json alone, and every block is resumed
    again = _run(scan.argv(out, "--workers", "2"), env, scan.work)
    assert again.returncode == 0, again.stderr
    assert f"store: {url}, recorded in" in again.stderr
    rep2 = json.loads((out / "report.json").read_text())
    assert rep2["blocks"]["run"] == 0 and rep2["blocks"]["resumed"] == 4
    assert rep2["stages"]["ingest"]["reused"] is True
    assert _differences(local_ref, out) == []


@pytest.mark.slow
def test_resume_on_s3_redoes_only_the_unfinished_blocks(s3, scan, local_ref):
    out = scan.work.parent / "resume_s3"
    url = f"s3://{BUCKET}/jobs/resume"
    argv = scan.argv(out, "--workers", "2", "--store", url)
    failed = _run(argv, _env(s3, URBANMODEL_FAIL_BLOCKS="1,2"), scan.work)
    assert failed.returncode == 3, failed.stderr
    last = failed.stderr.strip().splitlines()[-1]
    assert "2 block(s) failed: 1, 2" in last and url in last
    before = _objects(s3, "jobs/resume/blocks/")
    states = {b: before.get(f"jobs/resume/blocks/{b:06d}/zarr.json") for b in range(4)}
    assert states[0] is not None and states[3] is not None

    time.sleep(1.1)  # LastModified has one-second resolution
    res = _run(argv, _env(s3), scan.work)
    assert res.returncode == 0, res.stderr
    assert "resume: 2 blocks already done, 2 to run" in res.stderr
    rep = json.loads((out / "report.json").read_text())
    assert rep["blocks"]["run"] == 2 and rep["blocks"]["resumed"] == 2
    after = _objects(s3, "jobs/resume/blocks/")
    for b in (0, 3):  # the done blocks were not written again
        prefix = f"jobs/resume/blocks/{b:06d}/"
        assert {k: v for k, v in after.items() if k.startswith(prefix)} == {
            k: v for k, v in before.items() if k.startswith(prefix)
        }
    for b in (1, 2):  # the failed ones were
        assert after[f"jobs/resume/blocks/{b:06d}/zarr.json"] > states[0]
    assert _differences(local_ref, out) == []


# ------------------------------------------------------- bad store URLs
def _one_clear_line(res: Any, *needles: str) -> str:
    assert res.returncode == 1, res.stderr
    assert "Traceback" not in res.stderr, res.stderr
    last = res.stderr.strip().splitlines()[-1]
    assert last.startswith("urbanmodel: error: --store "), last
    for n in needles:
        assert n in last, (n, last)
    assert SECRET not in res.stderr and KEY_ID not in res.stderr
    return last


def test_unreachable_endpoint_is_one_clear_line_and_nothing_is_written(scan, tmp_path):
    closed = f"http://127.0.0.1:{_free_port()}"
    url = f"s3://{BUCKET}/jobs/unreachable"
    res = _run(scan.argv(tmp_path / "out", "--store", url), _env(closed), scan.work, timeout=120)
    _one_clear_line(res, url, closed, "cannot be reached")
    assert res.seconds < 60
    assert not (tmp_path / "out").exists()


def test_missing_credentials_is_one_clear_line_and_nothing_is_written(s3, scan, tmp_path):
    url = f"s3://{BUCKET}/jobs/nocreds"
    env = _env(s3, AWS_ACCESS_KEY_ID=None, AWS_SECRET_ACCESS_KEY=None)
    res = _run(scan.argv(tmp_path / "out", "--store", url), env, scan.work, timeout=120)
    _one_clear_line(res, url, "no S3 credentials", "AWS_ACCESS_KEY_ID")
    assert not (tmp_path / "out").exists() and _objects(s3, "jobs/nocreds/") == {}


def test_missing_bucket_is_one_clear_line(s3, scan, tmp_path):
    url = "s3://no-such-bucket-here/jobs/x"
    res = _run(scan.argv(tmp_path / "out", "--store", url), _env(s3), scan.work, timeout=120)
    _one_clear_line(res, url, "no bucket 'no-such-bucket-here'", "create the bucket")
    assert not (tmp_path / "out").exists()


def test_read_only_credentials_are_one_clear_line_and_nothing_is_written(s3, scan, tmp_path):
    """An IAM user allowed to get and list only (moto enforces IAM once its auth is on)."""
    import boto3
    from moto import settings
    from moto.core.authorization import ActionAuthenticatorMixin

    iam = boto3.client("iam", endpoint_url=s3, aws_access_key_id=KEY_ID,
                       aws_secret_access_key=SECRET, region_name="us-east-1")  # fmt: skip
    iam.create_user(UserName="reader")
    policy = {
        "Version": "2012-10-17",
        "Statement": [{
            "Effect": "Allow", "Action": ["s3:GetObject", "s3:ListBucket"],
            "Resource": [f"arn:aws:s3:::{BUCKET}", f"arn:aws:s3:::{BUCKET}/*"],
        }],
    }  # fmt: skip
    iam.put_user_policy(UserName="reader", PolicyName="read", PolicyDocument=json.dumps(policy))
    key = iam.create_access_key(UserName="reader")["AccessKey"]
    url = f"s3://{BUCKET}/jobs/readonly"
    env = _env(s3, AWS_ACCESS_KEY_ID=key["AccessKeyId"],
               AWS_SECRET_ACCESS_KEY=key["SecretAccessKey"])  # fmt: skip
    saved = settings.INITIAL_NO_AUTH_ACTION_COUNT
    settings.INITIAL_NO_AUTH_ACTION_COUNT = 0
    ActionAuthenticatorMixin.request_count = 0
    try:
        res = _run(scan.argv(tmp_path / "out", "--store", url), env, scan.work, timeout=120)
    finally:
        settings.INITIAL_NO_AUTH_ACTION_COUNT = saved
    last = _one_clear_line(res, url, "access denied", "writable")
    assert key["SecretAccessKey"] not in res.stderr and key["AccessKeyId"] not in last
    assert not (tmp_path / "out").exists() and _objects(s3, "jobs/readonly/") == {}


def test_credentials_in_the_url_are_refused_and_not_echoed(s3, scan, tmp_path):
    url = f"s3://{KEY_ID}:{SECRET}@{BUCKET}/jobs/x"
    res = _run(scan.argv(tmp_path / "out", "--store", url), _env(s3), scan.work, timeout=120)
    _one_clear_line(res, "holds credentials", "in the environment")
    assert not (tmp_path / "out").exists()


def test_another_jobs_store_or_other_data_is_refused_untouched(s3, scan, tmp_path):
    """A URL is not covered by --out's lock: a store of another folder (its owner
    token) is never taken over, nor a prefix holding other data."""
    url = f"s3://{BUCKET}/jobs/owned"
    c = _client(s3)
    c.put_object(Bucket=BUCKET, Key="jobs/owned/zarr.json", Body=json.dumps({
        "zarr_format": 3, "node_type": "group",
        "attributes": {"format": "urbanmodel.tiles/1",
                       "owner": {"token": "f" * 32, "out": "/elsewhere/out", "host": "h1"}},
    }).encode())  # fmt: skip
    c.put_object(Bucket=BUCKET, Key="jobs/other/readme.txt", Body=b"not a store")
    before = _objects(s3, "jobs/")
    res = _run(scan.argv(tmp_path / "a", "--store", url), _env(s3), scan.work, timeout=120)
    _one_clear_line(res, url, "another job", "/elsewhere/out on h1", "nothing was written")
    other = f"s3://{BUCKET}/jobs/other"
    res = _run(scan.argv(tmp_path / "b", "--store", other), _env(s3), scan.work, timeout=120)
    _one_clear_line(res, other, "not a urbanmodel store", "nothing was written")
    assert _objects(s3, "jobs/") == before
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
