"""The Dask graph: one task per block of divisions, with a halo.

A task gets the store path and a block id, never arrays (large graphs choke the
scheduler); it reads its block's points plus every point within ``halo`` metres
of the block (from the neighbouring blocks), runs the stage chain over all of
them and keeps the results of its own (core) points. The block's group in the
store is written by that task alone, its ``state`` attribute last, so a block
is either done or not, and a re-run skips the done ones (resume, as lidR's
catalog engine does). Seeds are derived from the job seed and the block id.
"""

from __future__ import annotations

import hashlib
import json
import os
import resource
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.config import JobConfig
from pipeline.engine.cluster import IN_PROCESS_PIDS
from pipeline.engine.stages import (
    CONTEXT_NAMES,
    BlockContext,
    ClassifierRun,
    ClassifierTraining,
    RansacRun,
    Stage,
    StageParams,
    check_chain,
    dry_run,
    output_fill,
    run_chain,
)
from pipeline.engine.store import TileStore
from pipeline.engine.tiling import Grid
from pipeline.errors import (
    BlockFailedError,
    JobError,
    StoreError,
)
from pipeline.model.classifier import load_model
from pipeline.model.classmaps import load_class_map

__all__ = ["BlockResult", "GraphResult", "Progress", "read_block", "run_block", "run_graph"]

FAIL_ENV = "URBANMODEL_FAIL_BLOCKS"  # testing hook: comma-separated block ids that raise


@dataclass
class BlockResult:
    block: int
    seconds: float
    points: int
    halo_points: int
    stage_seconds: dict[str, float]
    max_rss_kb: int  # the worker's peak RSS during this block (VmHWM reset at its start)
    start: float = 0.0
    stats: dict[str, float] = field(default_factory=dict)  # the stages' (BlockContext.stats)


@dataclass
class GraphResult:
    done: list[BlockResult] = field(default_factory=list)
    skipped_blocks: list[int] = field(default_factory=list)  # already done (resume)
    failed: dict[int, str] = field(default_factory=dict)
    # failed blocks whose failed state could not be written to the store (full disk, ...)
    unrecorded: dict[int, str] = field(default_factory=dict)
    skipped_stages: dict[str, str] = field(default_factory=dict)
    stages: list[str] = field(default_factory=list)
    seconds: float = 0.0
    chain: str = ""


def task_key(store: TileStore, chain: str, block: int) -> str:
    """The Dask key of a block task: unique per store, so jobs never share tasks."""
    token = hashlib.sha256(f"{store.path.resolve()}|{chain}".encode()).hexdigest()[:16]
    return f"block-{token}-{block}"


MODELS_DIR = Path(__file__).resolve().parents[1] / "models"
# the packaged models (thesis classes, trained on the synthetic city block): with colour
# features for inputs with RGB, on geometry alone for inputs without (Oakland, ...)
PACKAGED_MODEL = MODELS_DIR / "default.npz"
PACKAGED_MODEL_GEOMETRY = MODELS_DIR / "default_geometry.npz"
PACKAGED_MODEL_OAKLAND = MODELS_DIR / "oakland5.npz"
# ``[mcrf] model_file`` names of the packaged models (a file of that name wins)
PACKAGED_NAMES = {
    "default": PACKAGED_MODEL,
    "geometry": PACKAGED_MODEL_GEOMETRY,
    "oakland5": PACKAGED_MODEL_OAKLAND,
}


def model_path(config: JobConfig, store_fields: Sequence[str] | None = None) -> Path:
    """The classifier's model file: ``[mcrf] model_file``, else the packaged one.

    Without a model file the packaged model that fits the inputs is used: the
    colour one when they have RGB, the geometry-only one when they do not. A
    packaged model's name (``default``, ``geometry``, ``oakland5``: trained on
    Oakland's ``part3_an`` for mobile-mapping scans) picks it, unless a file of
    that name exists.
    """
    name = config.mcrf.model_file
    if name:
        if name in PACKAGED_NAMES and not Path(name).exists():
            return PACKAGED_NAMES[name]
        return Path(name).resolve()
    if store_fields is not None and "rgb" not in store_fields:
        return PACKAGED_MODEL_GEOMETRY
    return PACKAGED_MODEL


def stage_params(config: JobConfig, store_fields: Sequence[str] | None = None) -> StageParams:
    """The parameters the stages read (they travel with every task), as worker objects.

    Reads the model file (once per job): the ``mcrf`` stage runs its parameters
    with the run's inference-time keys over them.
    """
    m = config.mcrf
    mp = model_path(config, store_fields)
    run_params = m.inference_params(load_model(mp).params) if mp.is_file() else None
    return StageParams(
        supervoxels=config.supervoxels,
        features=config.features,
        ransac=RansacRun(
            method=config.ransac.method,
            params=config.ransac_params(),
            hansen=config.hansen_params(),
            planar_codes=tuple(config.ransac.planar_codes),
            support=config.ransac.support,
        ),
        mcrf=ClassifierRun(
            model_path=str(mp),
            # a retrained model at the same path makes the blocks run again
            model_sha=hashlib.sha256(mp.read_bytes()).hexdigest()[:16] if mp.is_file() else None,
            params=run_params,
        ),
        mcrf_train=ClassifierTraining(
            params=m.params, class_map=load_class_map(m.class_map or None), colour=m.colour
        ),
    )


def chain_fingerprint(
    store: TileStore,
    config: JobConfig,
    stages: Sequence[Stage],
    params: StageParams | None = None,
) -> str:
    """What a block's results depend on; ``params`` = ``stage_params`` when already made.

    Only the parameters of the chain's own stages count: a training key changed
    in a run's config does not re-run its blocks.
    """
    if params is None:
        params = stage_params(config, store.fields)
    names = [s.name for s in stages]
    key = {
        "store": store.attrs.get("fingerprint"),
        "stages": names,
        "halo": config.grid.halo,
        "seed": config.seed,
        "params": params.fingerprint(names),
        # the moving points left out of the blocks (pipeline.engine.occlusion)
        "occlusion": (store.attrs.get("occlusion") or {}).get("fingerprint"),
        # the rgb mapped from photos (pipeline.engine.colour)
        "colour_mapping": (store.attrs.get("colour_mapping") or {}).get("fingerprint"),
    }
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]


# ------------------------------------------------------------------ reading
class _OffsetWindow:
    """A window ``[lo, hi)`` of the CSR offsets, indexed by global division ordinal.

    A block task needs the offsets of its own block and its neighbours only,
    not the whole ``nx*ny + 1`` array (134 MB at 4096 x 4096 divisions).
    """

    def __init__(self, lo: int, values: np.ndarray) -> None:
        self.lo = lo
        self.values = values

    def __getitem__(self, key: Any) -> Any:
        if isinstance(key, slice):
            start = None if key.start is None else key.start - self.lo
            stop = None if key.stop is None else key.stop - self.lo
            return self.values[start:stop]
        return self.values[int(key) - self.lo]


def _offset_window(store: TileStore, grid: Grid, block: int, halo: float) -> _OffsetWindow:
    blocks = [block]
    if halo > 0:
        xmin, ymin, xmax, ymax = grid.block_bounds(block)
        blocks += [
            int(b)
            for b in grid.blocks_touching((xmin - halo, ymin - halo, xmax + halo, ymax + halo))
        ]
    spans = [grid.block_divisions(b) for b in blocks]
    lo = min(f for f, _ in spans)
    hi = max(last for _, last in spans)
    return _OffsetWindow(lo, store.offsets_slice(lo, hi + 1))


def _division_ids(offsets: Any, first: int, last: int) -> np.ndarray:
    counts = np.diff(offsets[first : last + 1])
    return np.repeat(np.arange(first, last, dtype=np.int64), counts)


def _halo_spans(
    grid: Grid, off: np.ndarray, block: int, halo: float
) -> list[tuple[int, int, int, int]]:
    """Division-ordinal spans (d0, d1) and point ranges (s, e) that can hold halo points.

    Spans of neighbouring blocks that touch in the flat arrays are merged so
    each is one read.
    """
    xmin, ymin, xmax, ymax = grid.block_bounds(block)
    ex = (xmin - halo, ymin - halo, xmax + halo, ymax + halo)
    cx0, cy0 = grid.division_cells(np.array([ex[0]]), np.array([ex[1]]))
    cx1, cy1 = grid.division_cells(np.array([ex[2]]), np.array([ex[3]]))
    spans: list[tuple[int, int]] = []
    for nb in grid.blocks_touching(ex):
        if nb == block:
            continue
        ix0, iy0, ix1, iy1 = grid.block_cells(int(nb))
        lo_x, hi_x = max(ix0, int(cx0[0])), min(ix1 - 1, int(cx1[0]))
        lo_y, hi_y = max(iy0, int(cy0[0])), min(iy1 - 1, int(cy1[0]))
        if lo_x > hi_x or lo_y > hi_y:
            continue
        d0 = int(grid.ordinal(np.array([lo_x]), np.array([lo_y]))[0])
        d1 = int(grid.ordinal(np.array([hi_x]), np.array([hi_y]))[0]) + 1
        if off[d1] > off[d0]:
            spans.append((d0, d1))
    spans.sort()
    merged: list[list[int]] = []
    for d0, d1 in spans:
        # merge only when no point lies between the spans (so never across the core)
        if merged and off[d0] <= off[merged[-1][1]]:
            merged[-1][1] = max(merged[-1][1], d1)
        else:
            merged.append([d0, d1])
    return [(d0, d1, int(off[d0]), int(off[d1])) for d0, d1 in merged]


def read_block(
    store: TileStore,
    block: int,
    *,
    halo: float,
    fields: Sequence[str],
    offsets: np.ndarray | None = None,
) -> tuple[dict[str, np.ndarray], int]:
    """A block's points (core first) plus its halo; returns (fields, n_core).

    Besides the requested ``fields`` the result holds ``division`` (each
    point's division ordinal), ``pid`` (its index in the store) and ``core``.

    The halo is the square band of width ``halo`` metres around the block's
    core area; it is read only from the divisions that can hold such points,
    with all reads of a block decoded concurrently.
    """
    grid = store.grid
    off: Any = _offset_window(store, grid, block, halo) if offsets is None else offsets
    first, last = grid.block_divisions(block)
    a, b = int(off[first]), int(off[last])
    n_core = b - a
    spans = _halo_spans(grid, off, block, halo) if halo > 0 else []
    others = [f for f in fields if f != "xyz"]
    # xyz of the core and every halo span in one go, then the masks
    xyzs = store.read_ranges([("xyz", a, b)] + [("xyz", s, e) for _, _, s, e in spans])
    xmin, ymin, xmax, ymax = grid.block_bounds(block)
    ex = (xmin - halo, ymin - halo, xmax + halo, ymax + halo)
    masks = []
    for x in xyzs[1:]:
        masks.append(
            (x[:, 0] >= ex[0]) & (x[:, 0] <= ex[2]) & (x[:, 1] >= ex[1]) & (x[:, 1] <= ex[3])
        )
    keep = [i for i, m in enumerate(masks) if m.any()]
    reqs = [(f, a, b) for f in others]
    for i in keep:
        reqs += [(f, spans[i][2], spans[i][3]) for f in others]
    got = iter(store.read_ranges(reqs))
    parts: dict[str, list[np.ndarray]] = {f: [] for f in fields}
    parts["division"] = [_division_ids(off, first, last)]
    parts["pid"] = [np.arange(a, b, dtype=np.int64)]
    if "xyz" in parts:
        parts["xyz"].append(xyzs[0])
    for f in others:
        parts[f].append(next(got))
    for i in keep:
        m = masks[i]
        d0, d1, _, _ = spans[i]
        if "xyz" in parts:
            parts["xyz"].append(xyzs[1 + i][m])
        for f in others:
            parts[f].append(next(got)[m])
        parts["division"].append(_division_ids(off, d0, d1)[m])
        parts["pid"].append(np.arange(spans[i][2], spans[i][3], dtype=np.int64)[m])
    out = {k: np.concatenate(v) if len(v) > 1 else v[0] for k, v in parts.items()}
    core = np.zeros(out["division"].shape[0], dtype=bool)
    core[:n_core] = True
    out["core"] = core
    return out, n_core


# -------------------------------------------------------------------- task
def _reset_peak_rss() -> bool:
    """Reset this process's peak RSS (``VmHWM``) to its current RSS (Linux >= 4.0).

    Not in a job's own process: a task that runs there as a thread (``[graph]
    in_process_points``) keeps the job's peak, and its block's figure is then the
    process's peak so far.
    """
    if os.getpid() in IN_PROCESS_PIDS:
        return False
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def _peak_rss_kb(reset: bool) -> int:
    """Peak RSS since the reset (``VmHWM``); without /proc, the lifetime ``ru_maxrss``.

    ``ru_maxrss`` alone would not do: Linux carries it over from the parent across
    fork + exec, and it never goes down in a long-lived worker.
    """
    if reset:
        try:
            with open("/proc/self/status") as f:
                for line in f:
                    if line.startswith("VmHWM:"):
                        return int(line.split()[1])
        except OSError:
            pass
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)


def run_block(
    block: int,
    store_path: str,
    stage_names: Sequence[str],
    halo: float,
    seed: int,
    chain: str,
    params: StageParams | None = None,
) -> BlockResult:
    """The Dask task: read a block with its halo, run the chain, write results."""
    t0 = time.perf_counter()
    start = time.time()
    reset = _reset_peak_rss()
    fail = os.environ.get(FAIL_ENV, "")
    if fail and str(block) in fail.split(","):
        raise RuntimeError(f"injected failure in block {block} ({FAIL_ENV})")
    store = TileStore.open(store_path, mode="r+")
    fields = [f for f in store.fields if f in ("xyz", "rgb", "intensity", "label")]
    occl = (store.attrs.get("occlusion") or {}).get("complete", False)
    if occl:
        fields.append("moving")
    data, n_core = read_block(store, block, halo=halo, fields=fields)
    data = {CONTEXT_NAMES.get(k, k): v for k, v in data.items()}
    # the moving points (pipeline.engine.occlusion) take part in no stage, core or halo
    static_core: np.ndarray | None = None
    if occl:
        keep = data.pop("moving") == 0
        if not keep.all():
            static_core = keep[:n_core]
            data = {k: v[keep] for k, v in data.items()}
    n_static = n_core if static_core is None else int(static_core.sum())
    stages, _ = check_chain(stage_names, store.fields)
    ctx = BlockContext(
        block=block,
        grid=store.grid,
        n_core=n_static,
        fields=data,
        rng=np.random.default_rng([seed, block]),
        params=params or StageParams(),
    )
    stage_seconds: dict[str, float] = {}
    out: dict[str, np.ndarray] = {}
    for st in stages:
        ts = time.perf_counter()
        out.update(run_chain([st], ctx))
        stage_seconds[st.name] = round(time.perf_counter() - ts, 6)
    if static_core is not None:
        point_names = {k for st in stages for k in st.point_outputs}
        for k in point_names & set(out):
            out[k] = _expand(k, out[k], static_core)
        ctx.stats["moving_points"] = int(n_core - n_static)
    seconds = time.perf_counter() - t0
    res = BlockResult(
        block=block,
        seconds=seconds,
        points=n_core,
        halo_points=int(data["xyz"].shape[0] - n_static),
        stage_seconds=stage_seconds,
        max_rss_kb=_peak_rss_kb(reset),
        start=start,
        stats=dict(ctx.stats),
    )
    store.write_block(
        block,
        out,
        {
            "state": "done",
            "chain": chain,
            "seconds": round(seconds, 6),
            "points": n_core,
            "halo_points": res.halo_points,
            "stage_seconds": stage_seconds,
            "stats": res.stats,
        },
    )
    return res


def _expand(name: str, static: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """A per-point output of the static core points, for every core point: a moving
    point gets the output's fill (:func:`pipeline.engine.stages.output_fill`)."""
    fill = output_fill(name, static.dtype)
    out = np.full((keep.shape[0], *static.shape[1:]), fill, dtype=static.dtype)
    out[keep] = static
    return out


# ------------------------------------------------------------------ driver
class Progress:
    """A progress bar on stderr: redrawn every 0.5 s on a terminal, every 10 s in a log
    file, or every ``every`` s.

    ``label`` names what is counted (``blocks``; ``fit`` for the training's
    sub-model fits, :func:`pipeline.model.train.train`), ``note`` what just finished.
    """

    def __init__(
        self,
        total: int,
        enabled: bool,
        stream: Any = None,
        *,
        label: str = "blocks",
        every: float | None = None,
    ) -> None:
        self.total = total
        self.enabled = enabled and total > 0
        self.stream = stream or sys.stderr
        self.label = label
        self.every = every
        self.n = 0
        self.t0 = time.perf_counter()
        self.last = 0.0

    def step(self, failed: int = 0, note: str = "") -> None:
        self.n += 1
        now = time.perf_counter()
        tty = bool(getattr(self.stream, "isatty", lambda: False)())
        every = self.every if self.every is not None else (0.5 if tty else 10.0)
        if not self.enabled or (now - self.last < every and self.n < self.total):
            return
        self.last = now
        frac = self.n / self.total
        bar = "#" * int(30 * frac)
        rate = self.n / max(now - self.t0, 1e-9)
        eta = (self.total - self.n) / rate if rate > 0 else 0.0
        msg = f"\r{self.label} [{bar:<30}] {self.n}/{self.total} {rate:5.1f}/s eta {eta:5.0f}s" + (
            f" failed {failed}" if failed else ""
        )
        if note:
            msg += f" {note}"
        self.stream.write(msg)
        if self.n == self.total:
            self.stream.write("\n")
        self.stream.flush()


def plan_blocks(store: TileStore) -> list[int]:
    """Blocks that hold at least one point (empty blocks need no task)."""
    grid = store.grid
    off = store.offsets()
    ids = []
    for b in range(grid.n_blocks):
        f, last = grid.block_divisions(b)
        if off[last] > off[f]:
            ids.append(b)
    return ids


def run_graph(
    store: TileStore,
    config: JobConfig,
    client: Any,
    *,
    log: Callable[[str], None] | None = None,
) -> GraphResult:
    """Run the stage chain over every non-empty block not already done."""
    say = log or (lambda _m: None)
    t0 = time.perf_counter()
    stages, skipped = check_chain(config.graph.stages, store.fields)
    for name, why in skipped.items():
        say(f"stage {name}: skipped ({why})")
    params = stage_params(config, store.fields)  # once: it reads the model file
    dry_run(stages, store.grid, store.fields, params)  # before submitting anything
    chain = chain_fingerprint(store, config, stages, params)
    res = GraphResult(skipped_stages=skipped, stages=[s.name for s in stages], chain=chain)
    states = store.block_states()
    todo = []
    for b in plan_blocks(store):
        st = states.get(b)
        if st and st.get("state") == "done" and st.get("chain") == chain:
            res.skipped_blocks.append(b)
        else:
            todo.append(b)
    if res.skipped_blocks:
        say(f"resume: {len(res.skipped_blocks)} blocks already done, {len(todo)} to run")
    names = tuple(s.name for s in stages)
    # largest blocks first (longest-processing-time order): the workers finish together
    off = store.offsets()
    spans = {b: store.grid.block_divisions(b) for b in todo}
    todo.sort(key=lambda b: (-int(off[spans[b][1]] - off[spans[b][0]]), b))
    progress = Progress(len(todo), config.graph.progress)
    if todo:
        from distributed import as_completed

        futures = client.map(
            run_block,
            todo,
            store_path=str(store.path),
            stage_names=names,
            params=params,
            halo=config.grid.halo,
            seed=config.seed,
            chain=chain,
            # the store path is part of the key: two jobs on one scheduler never share tasks
            key=[task_key(store, chain, b) for b in todo],
            retries=config.graph.retries,
            pure=False,
        )
        by_key = {f.key: b for f, b in zip(futures, todo, strict=True)}
        for fut in as_completed(futures):
            b = by_key[fut.key]
            if fut.status == "error":
                error = fut.exception()
                tb = "".join(traceback.format_exception(type(error), error, error.__traceback__))
                err = f"{type(error).__name__}: {error}"
                res.failed[b] = err
                try:  # recording a failure must never fail the failure path
                    store.mark_block_failed(b, err + "\n" + tb[-4000:])
                except (OSError, StoreError) as exc:
                    res.unrecorded[b] = str(exc)
            else:
                res.done.append(fut.result())
            fut.release()
            progress.step(len(res.failed))
    res.done.sort(key=lambda r: r.block)
    res.seconds = time.perf_counter() - t0
    if res.failed and not res.done and not res.skipped_blocks:
        first = min(res.failed)
        note = ""
        if res.unrecorded:
            lost = sorted(res.unrecorded)
            note = (
                f"; the failed state of block(s) {_ids(lost)} could not be recorded "
                f"({res.unrecorded[lost[0]]}), they run again all the same"
            )
        raise JobError(f"every block failed; block {first}: {res.failed[first]}{note}")
    return res


def _ids(ids: Sequence[int]) -> str:
    return ", ".join(str(i) for i in ids[:20]) + (" ..." if len(ids) > 20 else "")


def raise_for_failures(res: GraphResult, store_path: Any) -> None:
    """Raise :class:`BlockFailedError` naming the failed blocks, when there are any.

    The message says where the errors are recorded, or, for blocks whose failed
    state could not be written (a full disk), that it could not be: those
    blocks have no state and run again on the next run all the same.
    """
    if res.failed:
        ids = sorted(res.failed)
        lost = sorted(res.unrecorded)
        if not lost:
            where = f"The errors are recorded in {store_path}"
        else:
            where = (
                f"The failed state of block(s) {_ids(lost)} could not be recorded in "
                f"{store_path} ({res.unrecorded[lost[0]]}); they run again all the same"
            )
            if len(lost) < len(ids):
                where += "; the other errors are recorded there"
        raise BlockFailedError(
            f"{len(ids)} block(s) failed: {_ids(ids)}; first error: {res.failed[ids[0]]}. "
            f"{where}; fix the cause and re-run the same command to resume (done blocks "
            "are skipped).",
            res.failed,
        )
