"""The scans' occlusion removal in the job (thesis 2.2), between the ingest and the blocks.

The stations come from the job manifest (:mod:`pipeline.manifest`): scan ``i``
(the store's ``source`` ``i``) has a station id and a position. The stage runs
as two rounds of Dask tasks over the store (tasks get the store path and small
arguments, never point arrays):

1. **one task per station**: it streams the store's ``xyz`` and ``source``
   shard by shard, keeps the points of its station's scans, builds the
   station's angular grid (:func:`workers.occlusion_scans.scan_grid`) and the
   range image of each of its scans (:func:`station_range_images`), writes the
   images to ``tiles.zarr/occlusion/`` and returns the grid. Memory: the
   station's points (24 B a point) plus its images.
2. **one task per run of shards**: it reads the shards' ``xyz`` and ``source``,
   loads every station's grid and images and judges each point against them
   (:func:`workers.occlusion_scans.seen_through`: the thesis's greater-range
   rule against the other scans of its station, and free-space carving by the
   other stations' scans), then writes ``points/moving`` (uint8) for its own
   shards, so each shard has one writer. Memory: every station's images (8 B a
   cell of every scan) plus the shards.

The result is the same as :func:`workers.occlusion_scans.moving_points` on all
points at once. Its fingerprint (the store's, the stations and the parameters)
is kept in the store's ``occlusion`` attribute: a re-run with the same manifest
and keys reuses the mask, and the block chain's fingerprint includes it, so
blocks run again when the mask changes.

A block task (:func:`pipeline.engine.graph.run_block`) reads ``moving`` with its
points and leaves the moving ones out of every stage (core and halo); their
per-point results are the outputs' fill values (no super-voxel, label -1,
classification 1, no patch).
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable
from dataclasses import asdict
from typing import Any

import numpy as np

from pipeline.config import JobConfig
from pipeline.engine.store import TileStore
from pipeline.errors import ConfigError
from pipeline.manifest import Manifest
from workers.errors import ShapeError
from workers.occlusion_scans import (
    ScanGrid,
    ScanOcclusionParams,
    scan_grid,
    seen_through,
    station_range_images,
)

__all__ = ["check_occlusion", "occlusion_active", "run_occlusion"]

_SHARDS_PER_TASK = 4


def occlusion_active(config: JobConfig, manifest: Manifest | None) -> tuple[bool, str]:
    """Whether the stage runs, and why not when it does not."""
    e = config.occlusion.enabled
    if e is False:
        return False, "[occlusion] enabled = false"
    if manifest is None:
        return False, (
            "no stations: the scans' occlusion removal needs each scan's station "
            "(urbanmodel run --manifest FILE)"
        )
    return True, ""


def check_occlusion(config: JobConfig, manifest: Manifest | None) -> None:
    """Before any work: ``[occlusion] enabled = true`` needs the stations."""
    if config.occlusion.enabled is True and manifest is None:
        raise ConfigError(
            "[occlusion] enabled = true, but the job has no stations; give the scans "
            "with --manifest FILE (path, station and position of each scan) or set "
            'enabled = "auto"'
        )


def _grid_to_dict(g: ScanGrid) -> dict[str, Any]:
    d = asdict(g)
    d["station"] = [float(v) for v in g.station]
    return d


def _grid_from_dict(d: dict[str, Any]) -> ScanGrid:
    return ScanGrid(**{**d, "station": np.asarray(d["station"], dtype=np.float64)})


def _shard_ranges(n: int, shard: int, per: int) -> list[tuple[int, int]]:
    step = shard * per
    return [(lo, min(n, lo + step)) for lo in range(0, n, step)]


def station_task(
    store_path: str, station: int, scans: list[int], position: list[float], params: dict[str, Any]
) -> dict[str, Any]:
    """Round 1 (module notes): the grid of one station and its scans' range images."""
    p = ScanOcclusionParams.from_dict(params)
    store = TileStore.open(store_path, mode="r+")
    shard = int(store.attrs["shard_points"])
    want = np.asarray(scans, dtype=np.uint16)
    parts: dict[int, list[np.ndarray]] = {s: [] for s in scans}
    for lo, hi in _shard_ranges(store.n_points, shard, 1):
        xyz, src = store.read_ranges([("xyz", lo, hi), ("source", lo, hi)])
        m = np.isin(src, want)
        if not m.any():
            continue
        for s in scans:
            k = src == s
            if k.any():
                parts[s].append(xyz[k])
    xyz_of = {s: np.concatenate(v) if v else np.zeros((0, 3)) for s, v in parts.items()}
    counts = {s: len(x) for s, x in xyz_of.items()}
    try:
        grid = scan_grid([xyz_of[s] for s in scans], np.asarray(position), params=p)
    except ShapeError as exc:
        return {"station": station, "grid": None, "note": str(exc), "counts": counts}
    for s in scans:
        if counts[s] == 0:
            continue
        raw, eroded = station_range_images(xyz_of[s], grid, params=p)
        for name, img in (("raw", raw), ("eroded", eroded)):
            store.write_array(
                f"occlusion/scan_{s:05d}_{name}", img, chunks=(min(max(img.size, 1), 1 << 20),)
            )
    return {"station": station, "grid": _grid_to_dict(grid), "note": None, "counts": counts}


def chunk_task(
    store_path: str,
    lo: int,
    hi: int,
    station_of_scan: list[int],
    grids: dict[int, dict[str, Any]],
    scans_with_images: dict[int, list[int]],
    params: dict[str, Any],
) -> list[int]:
    """Round 2 (module notes): ``points/moving`` of rows ``lo:hi``; returns the moving
    points per scan."""
    p = ScanOcclusionParams.from_dict(params)
    store = TileStore.open(store_path, mode="r+")
    g_objs = {int(g): _grid_from_dict(d) for g, d in grids.items()}
    images: dict[int, dict[int, tuple[np.ndarray, np.ndarray]]] = {}
    for g, scans in scans_with_images.items():
        images[int(g)] = {}
        for s in scans:
            raw = store.read_array(f"occlusion/scan_{s:05d}_raw")
            ero = store.read_array(f"occlusion/scan_{s:05d}_eroded")
            assert raw is not None and ero is not None
            images[int(g)][int(s)] = (raw[0], ero[0])
    stid = np.asarray(station_of_scan, dtype=np.int64)
    xyz, src = store.read_ranges([("xyz", lo, hi), ("source", lo, hi)])
    moving = np.zeros(hi - lo, dtype=np.uint8)
    for s in np.unique(src):
        idx = np.flatnonzero(src == s)
        for a in range(0, idx.size, p.chunk_points):
            sub = idx[a : a + p.chunk_points]
            hit = seen_through(xyz[sub], int(s), stid, g_objs, images, params=p)
            moving[sub[hit]] = 1
    store.write_range("moving", lo, moving)
    return np.bincount(src[moving == 1], minlength=len(stid)).astype(np.int64).tolist()


def _fingerprint(store: TileStore, manifest: Manifest, params: dict[str, Any]) -> str:
    key = {
        "store": store.attrs.get("fingerprint"),
        "stations": manifest.station_index().tolist(),
        "positions": manifest.positions().tolist(),
        "params": params,
    }
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]


def run_occlusion(
    store: TileStore,
    config: JobConfig,
    manifest: Manifest | None,
    client: Any,
    *,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Flag the moving points of the store (module notes); returns the report's
    ``occlusion`` section (enabled, reason or per-scan counts, notes, seconds)."""
    say = log or (lambda _m: None)
    on, why = occlusion_active(config, manifest)
    if not on:
        store.remove_point_field("moving")
        store.remove_group("occlusion")
        store.set_attrs({"occlusion": None})
        say(f"occlusion: off ({why})")
        return {"enabled": False, "reason": why}
    assert manifest is not None
    t0 = time.perf_counter()
    params = config.occlusion.scans.to_dict()
    fp = _fingerprint(store, manifest, params)
    old = store.attrs.get("occlusion") or {}
    if old.get("fingerprint") == fp and old.get("complete") and store.has_point_field("moving"):
        say("occlusion: reusing the moving points of an earlier run")
        return {**old["summary"], "reused": True}
    store.set_attrs({"occlusion": None})  # not valid until complete
    stid = manifest.station_index()
    ids = manifest.station_ids
    positions = manifest.positions()
    n_scans = len(stid)
    notes: list[str] = []
    store.remove_group("occlusion")
    groups = {g: [int(s) for s in np.flatnonzero(stid == g)] for g in range(len(ids))}
    for g, scans in groups.items():
        if len(scans) == 1:
            notes.append(
                f"station {ids[g]!r} has one scan ({manifest.scans[scans[0]].path.name}): no "
                "repeat to compare with; its points are judged by the other stations' scans "
                "only" + ("" if config.occlusion.scans.other_stations else " (off)")
            )
    p = str(store.path)
    futs = [
        client.submit(
            station_task,
            p,
            g,
            scans,
            positions[scans[0]].tolist(),
            params,
            pure=False,
            key=f"occlusion-station-{fp}-{g}",
        )
        for g, scans in groups.items()
    ]
    res = [f.result() for f in futs]
    grids: dict[int, dict[str, Any]] = {}
    with_images: dict[int, list[int]] = {}
    for r in res:
        g = int(r["station"])
        if r["grid"] is None:
            notes.append(f"station {ids[g]!r}: not judged ({r['note']})")
            continue
        grids[g] = r["grid"]
        with_images[g] = [int(s) for s, c in r["counts"].items() if c > 0]
    store.create_point_field("moving")
    shard = int(store.attrs["shard_points"])
    ranges = _shard_ranges(store.n_points, shard, _SHARDS_PER_TASK)
    futs = [
        client.submit(
            chunk_task,
            p,
            lo,
            hi,
            stid.tolist(),
            grids,
            with_images,
            params,
            pure=False,
            key=f"occlusion-chunk-{fp}-{lo}",
        )
        for lo, hi in ranges
    ]
    per_scan = np.zeros(n_scans, dtype=np.int64)
    for f in futs:
        per_scan += np.asarray(f.result(), dtype=np.int64)
    store.remove_group("occlusion")  # the range images are not needed any more
    counts = [int(c) for c in store.attrs["source_counts"]]
    summary = {
        "enabled": True,
        "manifest": str(manifest.path),
        "stations": {
            ids[g]: {
                "scans": [manifest.scans[s].path.name for s in scans],
                "position": positions[scans[0]].tolist(),
                "grid": (
                    {
                        "angular_step_deg": [
                            round(float(np.degrees(grids[g]["d_el"])), 6),
                            round(float(np.degrees(grids[g]["d_az"])), 6),
                        ],
                        "rows": grids[g]["n_rows"],
                        "cols": grids[g]["n_cols"],
                        "full_turn": grids[g]["cyclic"],
                    }
                    if g in grids
                    else None
                ),
            }
            for g, scans in groups.items()
        },
        "scans": [
            {
                "path": str(manifest.scans[s].path),
                "station": manifest.scans[s].station,
                **({"time": manifest.scans[s].time} if manifest.scans[s].time is not None else {}),
                "points": counts[s],
                "moving": int(per_scan[s]),
                "moving_share": round(int(per_scan[s]) / max(counts[s], 1), 6),
            }
            for s in range(n_scans)
        ],
        "moving": int(per_scan.sum()),
        "notes": notes,
        "tasks": {"stations": len(groups), "chunks": len(ranges)},
        "seconds": round(time.perf_counter() - t0, 4),
    }
    store.set_attrs({"occlusion": {"fingerprint": fp, "complete": True, "summary": summary}})
    for n in notes:
        say(f"occlusion: note: {n}")
    say(
        f"occlusion: {summary['moving']} moving points of {sum(counts)} in {n_scans} scans from "
        f"{len(ids)} stations ({summary['seconds']:.2f} s)"
    )
    return summary
