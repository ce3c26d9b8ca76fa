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

import time
from collections.abc import Callable
from dataclasses import asdict
from typing import Any

import numpy as np

from pipeline.config import JobConfig
from pipeline.engine.store import TileStore, key_digest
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

_SHARDS_PER_TASK = 1  # a task's points span a small box: few stations reach them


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


def _rows_in_box(store: TileStore, mins: np.ndarray, maxs: np.ndarray) -> list[tuple[int, int]]:
    """Row ranges of the store's divisions that meet the xy box (mins, maxs), merged."""
    grid = store.grid
    ix0, iy0 = grid.division_cells(np.array([mins[0]]), np.array([mins[1]]))
    ix1, iy1 = grid.division_cells(np.array([maxs[0]]), np.array([maxs[1]]))
    iy, ix = np.mgrid[int(iy0[0]) : int(iy1[0]) + 1, int(ix0[0]) : int(ix1[0]) + 1]
    o = np.sort(grid.ordinal(ix.ravel(), iy.ravel()))
    off = store.offsets()
    lo, hi = off[o], off[o + 1]
    keep = hi > lo
    lo, hi = lo[keep], hi[keep]
    if lo.size == 0:
        return []
    cut = np.flatnonzero(lo[1:] != hi[:-1]) + 1  # runs of adjacent divisions
    starts = np.r_[0, cut]
    ends = np.r_[cut, lo.size] - 1
    return [(int(lo[a]), int(hi[b])) for a, b in zip(starts, ends, strict=True)]


def station_task(
    store_path: str,
    station: int,
    scans: list[int],
    position: list[float],
    params: dict[str, Any],
    box: list[list[float]] | None = None,
) -> dict[str, Any]:
    """Round 1 (module notes): the grid of one station and its scans' range images.

    ``box`` (xy mins, maxs; None: the whole store) bounds where its scans' points
    are read from: the divisions that meet it. The task returns, besides the grid,
    the points found per scan (the driver reads the whole store again for a station
    whose headers' bounds missed some) and the box of its points and its position,
    beyond which its rays cannot reach (round 2 skips the station there).
    """
    p = ScanOcclusionParams.from_dict(params)
    store = TileStore.open(store_path, mode="r+")
    shard = int(store.attrs["shard_points"])
    want = np.asarray(scans, dtype=np.uint16)
    parts: dict[int, list[np.ndarray]] = {s: [] for s in scans}
    rows = store.shard_ranges(1)
    if box is not None:  # only the shards that hold a division meeting the box
        runs = _rows_in_box(store, np.asarray(box[0]), np.asarray(box[1]))
        touched = {k for a, b in runs for k in range(a // shard, (b - 1) // shard + 1)}
        rows = [rows[k] for k in sorted(touched)]
    for lo, hi in rows:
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
    allx = np.concatenate([np.asarray([position], dtype=np.float64), *xyz_of.values()])
    reach = [allx.min(axis=0).tolist(), allx.max(axis=0).tolist()]
    try:
        grid = scan_grid([xyz_of[s] for s in scans], np.asarray(position), params=p)
    except ShapeError as exc:
        return {"station": station, "grid": None, "note": str(exc), "counts": counts,
                "reach": reach}  # fmt: skip
    for s in scans:
        if counts[s] == 0:
            continue
        raw, eroded = station_range_images(xyz_of[s], grid, params=p)
        for name, img in (("raw", raw), ("eroded", eroded)):
            store.write_array(
                f"occlusion/scan_{s:05d}_{name}", img, chunks=(min(max(img.size, 1), 1 << 20),)
            )
    return {"station": station, "grid": _grid_to_dict(grid), "note": None, "counts": counts,
            "reach": reach}  # fmt: skip


def chunk_task(
    store_path: str,
    lo: int,
    hi: int,
    station_of_scan: list[int],
    grids: dict[int, dict[str, Any]],
    scans_with_images: dict[int, list[int]],
    params: dict[str, Any],
    reach: dict[int, list[list[float]]],
) -> list[int]:
    """Round 2 (module notes): ``points/moving`` of rows ``lo:hi``; returns the moving
    points per scan. ``reach``: per station, the 3-D box its rays can reach."""
    p = ScanOcclusionParams.from_dict(params)
    store = TileStore.open(store_path, mode="r+")
    stid = np.asarray(station_of_scan, dtype=np.int64)
    xyz, src = store.read_ranges([("xyz", lo, hi), ("source", lo, hi)])
    # only the stations whose rays can reach these points: their own, and those whose
    # reach (the box of their points and position, widened by the angular window)
    # meets the points' box; the others cannot see through any of them
    lo3, hi3 = (xyz.min(axis=0), xyz.max(axis=0)) if len(xyz) else (np.zeros(3), np.zeros(3))
    own = {int(g) for g in np.unique(stid[np.unique(src)])} if len(src) else set()
    near = {
        int(g) for g, (a, b) in reach.items()
        if np.all(np.asarray(a) <= hi3) and np.all(np.asarray(b) >= lo3)
    }  # fmt: skip
    use = own | near
    boxes = {int(g): (np.asarray(reach[g][0]), np.asarray(reach[g][1])) for g in use if g in reach}
    g_objs = {int(g): _grid_from_dict(d) for g, d in grids.items() if int(g) in use}
    images: dict[int, dict[int, tuple[np.ndarray, np.ndarray]]] = {}
    for g, scans in scans_with_images.items():
        if int(g) not in g_objs:
            continue
        images[int(g)] = {}
        for s in scans:
            raw = store.read_array(f"occlusion/scan_{s:05d}_raw")
            ero = store.read_array(f"occlusion/scan_{s:05d}_eroded")
            assert raw is not None and ero is not None
            images[int(g)][int(s)] = (raw[0], ero[0])
    moving = np.zeros(hi - lo, dtype=np.uint8)
    for s in np.unique(src):
        idx = np.flatnonzero(src == s)
        for a in range(0, idx.size, p.chunk_points):
            sub = idx[a : a + p.chunk_points]
            hit = seen_through(xyz[sub], int(s), stid, g_objs, images, params=p, reach=boxes)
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
    return key_digest(key)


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
    single = [g for g, scans in groups.items() if len(scans) == 1]
    if single:
        named = ", ".join(repr(ids[g]) for g in single[:5]) + (", ..." if len(single) > 5 else "")
        notes.append(
            f"{len(single)} of {len(groups)} stations have one scan ({named}): no repeat to "
            "compare with; their points are judged by the other stations' scans only"
            + ("" if config.occlusion.scans.other_stations else " (off)")
        )
    p = str(store.path)
    counts_in = [int(c) for c in store.attrs["source_counts"]]
    src_info = store.attrs["sources"]

    def box_of(scans: list[int]) -> list[list[float]] | None:
        """The scans' xy box from their headers, one division wider (None: unknown)."""
        if any(src_info[s].get("mins") is None for s in scans):
            return None
        grid = store.grid
        lo = np.min([src_info[s]["mins"][:2] for s in scans], axis=0) - (grid.dx, grid.dy)
        hi = np.max([src_info[s]["maxs"][:2] for s in scans], axis=0) + (grid.dx, grid.dy)
        return [lo.tolist(), hi.tolist()]

    def submit(g: int, scans: list[int], box: list[list[float]] | None, tag: str) -> Any:
        return client.submit(station_task, p, g, scans, positions[scans[0]].tolist(), params,
                             box, pure=False, key=f"occlusion-station-{fp}-{tag}{g}")  # fmt: skip

    res = [f.result() for f in [submit(g, sc, box_of(sc), "") for g, sc in groups.items()]]
    t1 = time.perf_counter()
    # a header whose bounds missed some of its scan's points: that station reads everything
    short = [i for i, r in enumerate(res)
             if any(r["counts"][s] != counts_in[s] for s in groups[int(r["station"])])]  # fmt: skip
    for i, f in [(i, submit(int(res[i]["station"]), groups[int(res[i]["station"])], None, "all"))
                 for i in short]:  # fmt: skip
        res[i] = f.result()
    grids: dict[int, dict[str, Any]] = {}
    reach: dict[int, list[list[float]]] = {}
    with_images: dict[int, list[int]] = {}
    for r in res:
        g = int(r["station"])
        if r["grid"] is None:
            notes.append(f"station {ids[g]!r}: not judged ({r['note']})")
            continue
        grids[g] = r["grid"]
        with_images[g] = [int(s) for s, c in r["counts"].items() if c > 0]
        gr = grids[g]
        a, b = np.asarray(r["reach"][0]), np.asarray(r["reach"][1])
        station_xyz = np.asarray(gr["station"])
        far = float(np.max(np.abs(np.stack([a, b]) - station_xyz)) * np.sqrt(3))
        wide = max(config.occlusion.scans.window, config.occlusion.scans.other_window) + 2
        margin = far * wide * max(gr["d_el"], gr["d_az"]) + 1.0 + config.occlusion.scans.tolerance
        reach[g] = [(a - margin).tolist(), (b + margin).tolist()]
    store.create_point_field("moving")
    ranges = store.shard_ranges(_SHARDS_PER_TASK)
    # every chunk task's station tables, sent once: as arguments of each task they were
    # one copy per task in the driver's scheduler (86 MB at 100 M points, 400 stations)
    shared = client.scatter(
        [stid.tolist(), grids, with_images, params, reach], broadcast=True, hash=False
    )
    futs = [
        client.submit(
            chunk_task,
            p,
            lo,
            hi,
            *shared,
            pure=False,
            key=f"occlusion-chunk-{fp}-{lo}",
        )
        for lo, hi in ranges
    ]
    per_scan = np.zeros(n_scans, dtype=np.int64)
    for f in futs:
        per_scan += np.asarray(f.result(), dtype=np.int64)
    t2 = time.perf_counter()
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
        "rounds_seconds": {"stations": round(t1 - t0, 3), "chunks": round(t2 - t1, 3)},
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
