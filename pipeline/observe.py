"""Feeds the job's rerun recording from the stages' results (a side channel).

What a job recording holds (entity paths):

``world/points``        the input points, decimated to ``[recording] point_budget``
                        (uniform random with the job seed), coloured from the scan
                        (RGB) or, without RGB, by height
``world/truth``         the same points coloured by their ground-truth class, when
                        the inputs carry thesis class codes
``world/grid``          the division grid at the scan's lowest z; ``world/grid/blocks``
                        the block borders
``blocks/...``          per-block seconds and points/s on the ``block`` and
                        ``job_time`` timelines; failed blocks as error events
``report``              the job summary as markdown
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from .classes import CLASSES, code_to_index
from .config import JobConfig
from .graph import GraphResult
from .recording import Recording
from .store import TileStore

__all__ = ["sample_store", "write_job_recording"]


def sample_store(
    store: TileStore, budget: int, rng: np.random.Generator, fields: tuple[str, ...]
) -> dict[str, np.ndarray]:
    """A uniform random sample of at most ``budget`` stored points, read shard by shard."""
    n = store.n_points
    k = min(budget, n)
    pos = np.sort(rng.choice(n, size=k, replace=False)) if k < n else np.arange(n)
    shard = int(store.attrs["shard_points"])
    out: dict[str, list[np.ndarray]] = {f: [] for f in fields}
    for lo in range(0, n, shard):
        hi = min(n, lo + shard)
        a, b = np.searchsorted(pos, [lo, hi])
        if b <= a:
            continue
        sel = pos[a:b] - lo
        for f in fields:
            out[f].append(store.read_range(f, lo, hi)[sel])
    return {
        f: (np.concatenate(v) if v else np.zeros((0,), dtype=np.float64)) for f, v in out.items()
    }


def _height_colours(z: np.ndarray) -> np.ndarray:
    if z.size == 0:
        return np.zeros((0, 3), dtype=np.uint8)
    lo, hi = np.percentile(z, [2, 98])
    t = np.clip((z - lo) / max(hi - lo, 1e-9), 0, 1)
    return np.stack([255 * t, 80 + 120 * (1 - np.abs(2 * t - 1)), 255 * (1 - t)], axis=1).astype(
        np.uint8
    )


def write_job_recording(
    path: str | os.PathLike[str], store: TileStore, config: JobConfig, gres: GraphResult
) -> dict[str, Any]:
    """Write ``recording.rrd`` for a finished job; returns what was logged."""
    rc = config.recording
    grid = store.grid
    fields = tuple(f for f in ("xyz", "rgb", "label") if f in store.fields)
    sample = sample_store(store, rc.point_budget, np.random.default_rng([config.seed, 7]), fields)
    xyz = sample["xyz"].reshape(-1, 3)
    mins = np.asarray(store.attrs["bounds"]["mins"], dtype=np.float64)
    logged: dict[str, Any] = {}
    with Recording(
        path,
        recording_id=f"urbanmodel-{store.attrs.get('fingerprint', '')[:16]}-{config.seed}",
        point_budget=rc.point_budget,
        seed=config.seed,
    ) as rec:
        rec.set_origin(np.floor(mins))
        rec.log_classes(CLASSES)
        rgb = sample.get("rgb")
        colours = rgb if rgb is not None and len(rgb) == len(xyz) else _height_colours(xyz[:, 2])
        logged["points"] = rec.log_points("world/points", xyz, rgb=colours)
        if "label" in sample:
            idx = code_to_index(np.clip(sample["label"], 0, 255)).astype(np.int64)
            idx[(sample["label"] < 0) | (sample["label"] > 255)] = -1
            if np.any(idx >= 0):
                logged["truth"] = rec.log_points("world/truth", xyz, class_ids=idx)
        every = rc.grid_every or max(1, int(np.ceil(max(grid.nx, grid.ny) / 100)))
        rec.log_grid(
            "world/grid",
            x0=grid.x0,
            y0=grid.y0,
            dx=grid.dx,
            dy=grid.dy,
            nx=grid.nx,
            ny=grid.ny,
            z=float(mins[2]),
            every=every,
            block=(grid.bx, grid.by),
        )
        logged["grid_every"] = every
        states = store.block_states()
        ids = np.array(sorted(states), dtype=np.int64)
        if ids.size:
            t0 = min(float(r.start) for r in gres.done) if gres.done else 0.0
            start = {r.block: r.start - t0 for r in gres.done}
            rec.log_block_timings(
                "blocks",
                ids,
                np.array([start.get(int(b), 0.0) for b in ids]),
                np.array([float(states[int(b)].get("seconds", 0.0)) for b in ids]),
                np.array([int(states[int(b)].get("points", 0)) for b in ids]),
                [str(states[int(b)].get("state")) for b in ids],
            )
        logged["blocks"] = int(ids.size)
        rec.log_text(
            "report",
            "\n".join(
                [
                    "# urbanmodel job",
                    f"- points: {store.n_points}",
                    f"- grid: {grid.nx} x {grid.ny} divisions of {grid.dx:.3f} x {grid.dy:.3f} m, "
                    f"{grid.n_blocks} blocks of {grid.bx} x {grid.by}",
                    f"- stages: {', '.join(gres.stages)}",
                    f"- blocks run: {len(gres.done)}, resumed: {len(gres.skipped_blocks)}, "
                    f"failed: {len(gres.failed)}",
                ]
            ),
        )
    return logged
