"""Feeds the job's rerun recording from the stages' results (a side channel).

What a job recording holds (entity paths):

``world/points``        the input points, decimated to ``[recording] point_budget``
                        (uniform random with the job seed, drawn block by block:
                        :func:`sample_store`), coloured from the scan (RGB) or,
                        without RGB, by height
``world/moving``        the moving points of the scans' occlusion removal (magenta)
``world/truth``         the same points coloured by their ground-truth class, when
                        the inputs carry thesis class codes
``world/predicted``     the same points coloured by the classifier's class (mcrf)
``world/errors``        the same points, green where the class is the ground truth's
                        (through the model's class map), red where it is not, grey
                        where the truth has no class (with labels)
``world/grid``          the division grid at the scan's lowest z; ``world/grid/blocks/<id>``
                        each block's border (red: failed) with its state, seconds,
                        points, super-voxels, patches and error as values
``world/supervoxels``   the super-voxels of a region (``[recording] supervoxel_region``,
                        or about ``supervoxel_budget`` of them around the scan's
                        centre): ``spheres`` (seed and radius, wireframe) and
                        ``members`` (the region's points coloured by primary
                        super-voxel, the same colour as its sphere)
``world/patches``, ``world/planes``  the patches' rectangles by class and by plane
``planes/convergence/*`` the IGMM's log-likelihood and clusters per sweep
``rasters/dtm``, ``rasters/dsm``  elevation (depth) images in metres, ``*/hillshade``
                        a shading layer over them
``evaluation/confusion`` ``confusion.png`` (with labels)
``blocks/...``          per-block seconds and points/s on the ``block``, ``step`` and
                        ``job_time`` timelines; failed blocks as error events
``report``              the job summary as markdown (:func:`report_markdown`)

and the default viewer layout (:mod:`pipeline.report.blueprint`). With
``[recording] region_blocks`` a recording per region of blocks is written too
(:func:`write_region_recordings`).
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Collection, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.classes import CLASSES, code_colours, code_to_index
from pipeline.config import JobConfig
from pipeline.engine.graph import GraphResult, model_path
from pipeline.engine.store import TileStore
from pipeline.errors import StoreError
from pipeline.io.atomic import atomic_path
from pipeline.io.ply import rectangle_triangles
from pipeline.model.classifier import load_model
from pipeline.outputs import iter_table
from pipeline.planes import read_planes
from pipeline.rasters import read_raster
from pipeline.report.blueprint import job_blueprint
from pipeline.report.drawing import height_colours, id_colours
from pipeline.report.recording import FAILED_STATES, Recording
from workers.surface_models import hillshade

__all__ = [
    "Region",
    "recording_regions",
    "report_markdown",
    "sample_store",
    "supervoxel_region",
    "write_job_recording",
    "write_region_recordings",
]


def sample_store(
    store: TileStore,
    budget: int,
    rng: np.random.Generator,
    fields: tuple[str, ...],
    results: tuple[str, ...] = (),
    only: Collection[int] | None = None,
) -> dict[str, np.ndarray]:
    """A uniform random sample of at most ``budget`` stored points, drawn and read
    block by block.

    How many points each non-empty block gives is one multivariate
    hypergeometric draw over the block sizes (so every ``budget``-subset of the
    points is equally likely, as with one ``rng.choice(n, budget,
    replace=False)``); each block's points are then drawn inside the block. The
    sample is in store order; memory is the sample plus one block, whatever the
    scan's size. With ``budget >= n_points`` every point is taken.

    Until issue 16 the sample was one ``rng.choice`` over all the store's points
    (which, for a budget above 1/50 of the points, permutes an index array of
    every point); the same seed now draws another, equally uniform, sample when
    the scan holds more points than the budget (the same points otherwise).

    Parameters
    ----------
    store : TileStore
    budget : int
        Most points drawn.
    rng : numpy.random.Generator
        The draw's generator (e.g. from the job seed: the same seed, the same sample).
    fields : tuple of str
        Point fields of the store to read (``xyz``, ``rgb``, ``label``).
    results : tuple of str
        Per-point block outputs to read as well (every non-empty block must hold
        them), returned under ``"result:<name>"``.
    only : collection of int, optional
        Draw from these blocks' points alone (a region's recording).

    Returns
    -------
    dict of str to ndarray
        The fields, the results and ``_pos``: the sample's store indices (sorted).
    """
    blocks = store.point_blocks()
    if only is not None:
        keep = set(int(b) for b in only)
        blocks = [t for t in blocks if t[0] in keep]
    sizes = np.array([hi - lo for _, lo, hi in blocks], dtype=np.int64)
    n = int(sizes.sum())
    k = min(max(int(budget), 0), n)
    if 0 < k < n:
        take = rng.multivariate_hypergeometric(sizes, k, method="marginals")
    else:
        take = sizes if k == n else np.zeros_like(sizes)
    keys = [*fields, *(f"result:{r}" for r in results)]
    out: dict[str, list[np.ndarray]] = {f: [] for f in [*keys, "_pos"]}
    for (b, lo, hi), t in zip(blocks, take.tolist(), strict=True):
        if t == 0:
            continue
        m = hi - lo
        sel = np.arange(m) if t == m else np.sort(rng.choice(m, size=t, replace=False))
        data = dict(zip(fields, store.read_ranges([(f, lo, hi) for f in fields]), strict=True))
        if results:
            got = store.read_block_arrays(b, list(results))
            data.update({f"result:{r}": a for r, a in zip(results, got, strict=True)})
        for f in keys:
            if data[f].shape[0] != m:
                raise StoreError(f"{store.path}: block {b}'s {f} has {data[f].shape[0]} rows")
            out[f].append(data[f][sel])
        out["_pos"].append(lo + sel)
    res = {
        f: (np.concatenate(v) if v else np.zeros((0,), dtype=np.float64)) for f, v in out.items()
    }
    for f in ["_pos", *keys[len(fields) :]]:  # no point drawn: empty integer arrays
        if not out[f]:
            res[f] = np.zeros(0, np.int64)
    return res


def supervoxel_region(
    store: TileStore, region: tuple[float, ...], budget: int
) -> dict[str, np.ndarray] | None:
    """The super-voxels shown (seeds in ``region``, at most ``budget``) and their points."""
    arrays = store.group_arrays("supervoxels")
    if budget <= 0 or arrays is None or "seed" not in arrays:
        return None
    # by pieces of the table (its rows grow with the city): the chosen rows are the
    # budget nearest the centre (Chebyshev distance, ties by row), kept as they come
    if region:
        x0, y0, x1, y1 = region
        c = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
    else:  # the centre of every seed's box: a first pass
        s_lo, s_hi = np.full(2, np.inf), np.full(2, -np.inf)
        for _, t in iter_table(store, "supervoxels", ("seed",)):
            sd = t["seed"].reshape(-1, 3)
            if sd.shape[0]:
                s_lo = np.minimum(s_lo, sd[:, :2].min(axis=0))
                s_hi = np.maximum(s_hi, sd[:, :2].max(axis=0))
        if not np.isfinite(s_lo).all():
            return None
        c = (s_lo + s_hi) / 2
    best_d = np.zeros(0)
    best_row = np.zeros(0, np.int64)
    kept: dict[str, np.ndarray] = {}
    for r0, t in iter_table(store, "supervoxels", ("seed", "id", "radius")):
        sd = t["seed"].reshape(-1, 3)
        if not kept:  # empty columns of the table's dtypes
            kept = {"seed": sd[:0], "radius": t["radius"][:0], "id": t["id"][:0]}
        rows = np.arange(sd.shape[0])
        if region:
            rows = rows[(sd[:, 0] >= x0) & (sd[:, 0] <= x1) & (sd[:, 1] >= y0) & (sd[:, 1] <= y1)]
        d = np.abs(sd[rows, :2] - c).max(axis=1)
        all_d = np.r_[best_d, d]
        all_row = np.r_[best_row, r0 + rows]
        merged = {
            "seed": np.concatenate([kept["seed"], sd[rows]]),
            "radius": np.concatenate([kept["radius"], t["radius"][rows]]),
            "id": np.concatenate([kept["id"], t["id"][rows]]),
        }
        keep = np.lexsort((all_row, all_d))[:budget]
        best_d, best_row = all_d[keep], all_row[keep]
        kept = {k: v[keep] for k, v in merged.items()}
    if best_row.size == 0:
        return None
    order = np.argsort(best_row, kind="stable")  # in table order
    seed_p, radius_p, ids_p = (kept[k][order] for k in ("seed", "radius", "id"))
    lo = seed_p[:, :2].min(axis=0)
    hi = seed_p[:, :2].max(axis=0)
    grid = store.grid
    off = store.offsets()
    chosen = set(ids_p.tolist())
    xyz_l, sv_l = [], []
    for b in grid.blocks_touching((float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))):
        b = int(b)
        st = store.block_state(b)
        if not st or st.get("state") != "done" or "supervoxel" not in store.block_arrays(b):
            continue
        f, last = grid.block_divisions(b)
        xyz = store.read_range("xyz", int(off[f]), int(off[last]))
        sv = store.read_block(b, "supervoxel")
        member = np.isin(sv, list(chosen))
        xyz_l.append(xyz[member])
        sv_l.append(sv[member])
    return {
        "seed": seed_p,
        "radius": radius_p,
        "id": ids_p,
        "member_xyz": np.concatenate(xyz_l) if xyz_l else np.zeros((0, 3)),
        "member_sv": np.concatenate(sv_l) if sv_l else np.zeros(0, np.int64),
    }


def _log_patches(rec: Recording, pt: dict[str, np.ndarray], budget: int, seed: int) -> int:
    """The plane patches' rectangles as one mesh coloured by class (at most ``budget``,
    a uniform sample with the job seed)."""
    keep = _patch_sample(int(pt["id"].size), budget, seed)
    v = pt["rectangle"][keep].reshape(-1, 3)
    col = np.repeat(code_colours(pt["class"][keep]), 4, axis=0)
    rec.log_mesh("world/patches", v, rectangle_triangles(keep.size), colours=col)
    return int(keep.size)


def _patch_sample(n: int, budget: int, seed: int) -> np.ndarray:
    """The patches drawn in the recording: all, or a uniform sample of ``budget``
    with the job seed (the same sample for the class and the plane colouring)."""
    if budget and n > budget:
        return np.sort(np.random.default_rng([seed, 11]).choice(n, budget, replace=False))
    return np.arange(n)


def _log_planes(
    rec: Recording, pt: dict[str, np.ndarray], pl: dict[str, np.ndarray], budget: int, seed: int
) -> dict[str, int]:
    """The patches coloured by their plane (grey: no plane) and the IGMM's convergence
    (log-likelihood and clusters per sweep)."""
    keep = _patch_sample(int(pt["id"].size), budget, seed)
    plane = pl["patch_plane"][keep]
    col = np.where((plane >= 0)[:, None], id_colours(np.maximum(plane, 0) + 1), 110)
    v = pt["rectangle"][keep].reshape(-1, 3)
    rec.log_mesh(
        "world/planes",
        v,
        rectangle_triangles(keep.size),
        colours=np.repeat(col.astype(np.uint8), 4, axis=0),
    )
    out = {"planes_patches": int(keep.size)}
    out["planes_sweeps"] = rec.log_series(
        "planes/convergence/loglik", pl["trace_loglik"], name="log-likelihood"
    )
    rec.log_series("planes/convergence/clusters", pl["trace_clusters"], name="clusters")
    return out


def _moving_points(
    store: TileStore,
    budget: int,
    rng: np.random.Generator,
    blocks: Collection[int] | None = None,
) -> np.ndarray | None:
    """The xyz of the moving points (``points/moving``) of the job, or of ``blocks``
    alone (a region's recording), at most ``budget`` of them (a uniform sample),
    read a shard at a time; None without the occlusion stage."""
    if not (store.attrs.get("occlusion") or {}).get("complete"):
        return None
    if not store.has_point_field("moving"):
        return None
    shard = int(store.attrs["shard_points"])
    if blocks is None:
        spans = [(0, store.n_points)]
    else:
        spans = [(lo, hi) for b, lo, hi in store.point_blocks() if b in blocks and hi > lo]
    parts = []
    for lo, hi in [(lo, min(b, lo + shard)) for a, b in spans for lo in range(a, b, shard)]:
        m = store.read_range("moving", lo, hi) == 1
        if m.any():
            parts.append(store.read_range("xyz", lo, hi)[m])
    xyz = np.concatenate(parts) if parts else np.zeros((0, 3))
    if len(xyz) > budget:
        xyz = xyz[np.sort(rng.choice(len(xyz), size=budget, replace=False))]
    return xyz


def write_job_recording(
    path: str | os.PathLike[str],
    store: TileStore,
    config: JobConfig,
    gres: GraphResult,
    report: Mapping[str, Any] | None = None,
    region: Region | None = None,
    *,
    failed: bool = False,
) -> dict[str, Any]:
    """Write ``recording.rrd`` for a finished job; returns what was logged.

    With ``failed`` (a job whose blocks failed, before the merge), the recording
    shows the done blocks' points and results, the grid and every block (the failed
    ones red, with their errors), and no merged table (super-voxels, patches,
    planes, rasters).

    With ``region``, the recording shows that region alone (its blocks' points at
    the whole point budget, its patches, super-voxels, raster cells and blocks).

    ``report`` is the job's report so far (``report.json``'s keys: timings, metrics,
    counts), summarised in the recording's ``report`` document; with ``metrics``,
    the ``confusion.png`` beside ``path`` is shown too. The default viewer layout
    (:mod:`pipeline.report.blueprint`) is sent last.
    """
    report = dict(report or {})
    rc = config.recording
    grid = store.grid
    fields = tuple(f for f in ("xyz", "rgb", "label") if f in store.fields)
    only: Collection[int] | None = None if region is None else region.blocks
    if failed:
        done = {b for b, st in store.block_states().items() if st.get("state") == "done"}
        only = done if only is None else done & set(only)
    results: tuple[str, ...] = ()
    if "mcrf" in gres.stages and store.has_point_results("classification", only):
        results = ("classification",)
        if "label" in fields and store.has_point_results("label", only):
            results = ("classification", "label")
    sample = sample_store(
        store, rc.point_budget, np.random.default_rng([config.seed, 7]), fields, results, only
    )
    xyz = sample["xyz"].reshape(-1, 3)
    mins = np.asarray(store.attrs["bounds"]["mins"], dtype=np.float64)
    maxs = np.asarray(store.attrs["bounds"]["maxs"], dtype=np.float64)
    logged: dict[str, Any] = {}
    rid = f"urbanmodel-{store.attrs.get('fingerprint', '')[:16]}-{config.seed}"
    ix0, iy0, ix1, iy1 = 0, 0, grid.nx, grid.ny
    if region is not None:
        rid += f"-{region.name}"
        ix0, iy0, ix1, iy1 = region.cells
        x0, y0, x1, y1 = region.bounds
        mins = np.array([max(mins[0], x0), max(mins[1], y0), mins[2]])
        maxs = np.array([min(maxs[0], x1), min(maxs[1], y1), maxs[2]])
        logged["region"] = {"name": region.name, "bounds": list(region.bounds)}
    _check_space(Path(path), store, len(xyz))
    # recording.rrd.part, flushed by the sink's close, then fsynced and renamed
    with (
        atomic_path(path) as part,
        Recording(
            part,
            recording_id=rid,
            point_budget=rc.point_budget,
            seed=config.seed,
        ) as rec,
    ):
        rec.set_origin(np.floor(mins))
        rec.log_classes(CLASSES)
        rgb = sample.get("rgb")
        colours = rgb if rgb is not None and len(rgb) == len(xyz) else height_colours(xyz[:, 2])
        logged["points"] = rec.log_points("world/points", xyz, rgb=colours)
        mv = _moving_points(
            store, rc.point_budget, np.random.default_rng([config.seed, 8]),
            None if region is None else region.blocks,
        )  # fmt: skip
        if mv is not None:  # the scans' occlusion removal: its own entity, in red
            col = np.tile(np.array([[230, 30, 200]], dtype=np.uint8), (len(mv), 1))
            logged["moving"] = rec.log_points("world/moving", mv, rgb=col)
        if "label" in sample:
            idx = code_to_index(np.clip(sample["label"], 0, 255)).astype(np.int64)
            idx[(sample["label"] < 0) | (sample["label"] > 255)] = -1
            if np.any(idx >= 0):
                logged["truth"] = rec.log_points("world/truth", xyz, class_ids=idx)
        if "result:classification" in sample:
            pc = sample["result:classification"]
            pidx = code_to_index(pc).astype(np.int64)
            logged["predicted"] = rec.log_points("world/predicted", xyz, class_ids=pidx)
            if "result:label" in sample:
                cmap = load_model(model_path(config, store.fields)).class_map
                truth = cmap.index_of(sample["label"]).astype(np.int64)
                pred = sample["result:label"].astype(np.int64)
                known = truth >= 0
                right = known & (truth == pred)
                col = np.full((len(xyz), 3), 150, dtype=np.uint8)  # grey: no truth class
                col[known & right] = (60, 170, 60)
                col[known & ~right] = (230, 40, 40)
                logged["errors"] = rec.log_points("world/errors", xyz, rgb=col)
                logged["error_rate"] = float(1.0 - right[known].mean()) if known.any() else None
        nx, ny = ix1 - ix0, iy1 - iy0
        every = rc.grid_every or max(1, int(np.ceil(max(nx, ny) / 100)))
        # the block borders are the per-block boxes (world/grid/blocks/<id>), selectable
        rec.log_grid(
            "world/grid",
            x0=grid.x0 + ix0 * grid.dx,
            y0=grid.y0 + iy0 * grid.dy,
            dx=grid.dx,
            dy=grid.dy,
            nx=nx,
            ny=ny,
            z=float(mins[2]),
            every=every,
        )
        logged["grid_every"] = every
        sv_region = rc.supervoxel_region
        if not sv_region and region is not None:
            sv_region = region.bounds  # about the budget nearest the region's centre
        reg = None if failed else supervoxel_region(store, sv_region, rc.supervoxel_budget)
        if reg is None and not failed and (store.path / "supervoxels").exists():
            logged["supervoxels"] = 0  # none in the region (or a budget of 0)
        if reg is not None:
            logged["supervoxels"] = rec.log_spheres(
                "world/supervoxels/spheres", reg["seed"], reg["radius"],
                colours=id_colours(reg["id"]),
            )  # fmt: skip
            logged["supervoxel_members"] = rec.log_points(
                "world/supervoxels/members",
                reg["member_xyz"],
                rgb=id_colours(reg["member_sv"]),
            )
        if "ransac" in gres.stages and not failed:
            # the columns drawn, not the hulls: a city's patches (the sample is drawn after)
            pt = (
                store.read_group("patches", ("id", "rectangle", "class", "centroid"))
                if store.has_group("patches")
                else None
            )
            pl = read_planes(store) if pt is not None else None
            if pt is not None and pl is not None and pl["patch_id"].size != pt["id"].size:
                pl = None
            if pt is not None and region is not None:
                inside = region.contains(pt["centroid"].reshape(-1, 3))
                pt = {k: v[inside] for k, v in pt.items()}
                if pl is not None:
                    pl = {**pl, "patch_plane": pl["patch_plane"][inside]}
            if pt is not None and pt["id"].size:
                logged["patches"] = _log_patches(rec, pt, rc.patch_budget, config.seed)
                if pl is not None:
                    logged.update(_log_planes(rec, pt, pl, rc.patch_budget, config.seed))
        if not failed:
            logged.update(_log_rasters(rec, store, float(np.floor(mins[2])), region))
        confusion = Path(path).parent / "confusion.png"
        if report.get("metrics") and confusion.is_file() and not failed:
            rec.log_encoded_image("evaluation/confusion", confusion)
        states = store.block_states()
        if region is not None:
            states = {b: v for b, v in states.items() if b in region.blocks}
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
            logged["block_entities"] = _log_block_boxes(
                rec, store, states, gres, z=float(mins[2]), start=start
            )
        logged["blocks"] = int(ids.size)
        total = int(store.n_points)
        if only is not None:
            total = sum(hi - lo for b, lo, hi in store.point_blocks() if b in only)
        logged["points_total"] = total
        logged["points_share"] = round(logged["points"] / max(total, 1), 6)
        rec.log_text("report", report_markdown(store, gres, report, logged))
        o = np.floor(np.asarray(store.attrs["bounds"]["mins"], dtype=np.float64))
        rec.send_blueprint(job_blueprint(rec.entities, scene_bounds=(mins - o, maxs - o)))
        logged["blueprint"] = True
    return logged


_BLOCK_COLOUR = (255, 170, 0)
_FAILED_COLOUR = (230, 30, 30)
MAX_BLOCK_ENTITIES = 4096
"""Most blocks logged as one selectable entity each (``world/grid/blocks/<id>``); a job
with more logs their borders as one entity (``world/grid/blocks``) instead."""


MAX_RASTER_PIXELS = 1024
"""Longest side of the DTM and DSM images in a recording (cells); larger rasters are
shown every n-th cell (the PNG maps and ``tiles.zarr`` keep every cell)."""


def _raster_step(shape: tuple[int, ...]) -> int:
    return max(1, -(-max(shape) // MAX_RASTER_PIXELS))


def _check_space(path: Path, store: TileStore, points: int) -> None:
    """Refuse to start a recording that would not fit on the disk: rerun's file sink
    does not report a full disk (its writer stalls, :meth:`Recording.close` gives up
    after a while, and the process may then hang at exit), so the free space is
    checked first against a generous estimate (16 B a point of five layers, 200 B a
    patch, 20 B a raster cell, 2 MB)."""
    patches = store.read_group("patches", ("id",)) if store.has_group("patches") else None
    n_patches = 0 if patches is None else int(patches["id"].size)
    cells = 0
    for name in ("dtm", "dsm"):
        shape = store.array_shape(f"rasters/{name}")
        if shape is not None:
            cells += int(np.prod([-(-n // _raster_step(shape)) for n in shape]))
    need = 5 * 16 * points + 200 * n_patches + 20 * cells + (2 << 20)
    try:
        free = shutil.disk_usage(path.parent).free
    except OSError:
        return
    if free < need:
        raise StoreError(
            f"not enough free space for the recording {str(path)!r}: about "
            f"{need / 1e6:.1f} MB needed, {free / 1e6:.1f} MB free; free some space, or lower "
            "[recording] point_budget, or set [recording] enabled = false"
        )


def _log_rasters(
    rec: Recording, store: TileStore, base: float, region: Region | None = None
) -> dict[str, Any]:
    """The DTM and DSM as elevation images in metres above ``base`` (``rasters/<name>``)
    with their hillshade over them (``rasters/<name>/hillshade``); with ``region``,
    its cells alone."""
    out: dict[str, Any] = {}
    for name in ("dtm", "dsm"):
        info = store.array_info(f"rasters/{name}")
        # every step-th cell: at most MAX_RASTER_PIXELS on the long side, read by bands
        r = read_raster(
            store, name, bounds=None if region is None else region.bounds,
            max_pixels=MAX_RASTER_PIXELS,
        )  # fmt: skip
        if info is None or r is None or min(r.shape) < 2:  # one row or column: no image
            continue
        step = round(r.cell / float(info[1]["cell"]))
        if step > 1:
            out[f"{name}_step"] = step
        lo = float(np.nanmin(r.z)) if np.isfinite(r.z).any() else base
        got = rec.log_elevation(f"rasters/{name}", r.z, base=min(base, np.floor(lo)))
        if got is not None:
            rec.log_shading(f"rasters/{name}/hillshade", hillshade(r), nodata=~np.isfinite(r.z))
        out[name] = list(r.shape)
    return out


def _per_block(store: TileStore, group: str) -> np.ndarray | None:
    """Rows of a merged table (``supervoxels``, ``patches``) per block, from its
    ``division`` column (a block's divisions are one ordinal range); None without it."""
    arrays = store.group_arrays(group)
    if arrays is None or "division" not in arrays:
        return None
    t = store.read_group(group, ("division",))
    assert t is not None  # the group exists: it has arrays
    grid = store.grid
    firsts = np.array([grid.block_divisions(b)[0] for b in range(grid.n_blocks)], np.int64)
    order = np.argsort(firsts, kind="stable")
    div = np.asarray(t["division"], dtype=np.int64).reshape(-1)
    block = order[np.searchsorted(firsts[order], div, side="right") - 1]
    return np.bincount(block, minlength=grid.n_blocks)


def _log_block_boxes(
    rec: Recording,
    store: TileStore,
    states: Mapping[int, Mapping[str, Any]],
    gres: GraphResult,
    *,
    z: float,
    start: Mapping[int, float],
) -> int:
    """Each block's footprint as a flat box at ``world/grid/blocks/<id>`` (red when it
    failed) with its timings, counts and failure as values: selecting it in the scene
    shows them in the selection panel. Returns the entities logged (0 when there are
    more than :data:`MAX_BLOCK_ENTITIES` blocks: one entity of borders instead)."""
    grid = store.grid
    ids = sorted(int(b) for b in states)
    if len(ids) > MAX_BLOCK_ENTITIES:
        lo = np.array([[*grid.block_bounds(b)[:2], z] for b in ids])
        hi = np.array([[*grid.block_bounds(b)[2:], z] for b in ids])
        failed = [str(states[b].get("state", "")).lower() in FAILED_STATES for b in ids]
        col = np.array([_FAILED_COLOUR if f else _BLOCK_COLOUR for f in failed], np.uint8)
        rec.log_boxes("world/grid/blocks", lo, hi, colours=col)
        return 0
    sv_counts = _per_block(store, "supervoxels")
    patch_counts = _per_block(store, "patches")
    for b in ids:
        st = states[b]
        state = str(st.get("state", ""))
        x0, y0, x1, y1 = grid.block_bounds(b)
        bad = state.lower() in FAILED_STATES
        entity = f"world/grid/blocks/{b:06d}"
        rec.log_boxes(
            entity,
            np.array([[x0, y0, z]]),
            np.array([[x1, y1, z]]),
            colours=np.array(_FAILED_COLOUR if bad else _BLOCK_COLOUR, np.uint8),
        )
        secs = float(st.get("seconds", 0.0))
        pts = int(st.get("points", 0))
        values: dict[str, Any] = {
            "block": b,
            "state": state,
            "seconds": round(secs, 4),
            "points": pts,
            "points_per_second": round(pts / secs, 1) if secs > 0 and not bad else None,
            "halo_points": int(st["halo_points"]) if "halo_points" in st else None,
            "start_s": round(float(start[b]), 4) if b in start else None,
            "resumed": b in set(gres.skipped_blocks) or None,
            "supervoxels": None if bad or sv_counts is None else int(sv_counts[b]),
            "patches": None if bad or patch_counts is None else int(patch_counts[b]),
            "failure": (gres.failed.get(b) or st.get("error")) if bad else None,
        }
        for stage, v in (st.get("stage_seconds") or {}).items():
            values[f"seconds_{stage}"] = round(float(v), 4)
        rec.log_values(entity, values)
    return len(ids)


def _score(v: Any, digits: int = 4) -> str:
    """A score in 0..1 with ``digits`` decimals, "-" when there is none (no support)."""
    return "-" if v is None else f"{float(v):.{digits}f}"


def report_markdown(
    store: TileStore,
    gres: GraphResult,
    report: Mapping[str, Any],
    logged: Mapping[str, Any],
) -> str:
    """The recording's ``report`` document: what is shown, per-stage times, accuracy,
    counts, and where to look (markdown)."""
    grid = store.grid
    n = int(logged.get("points_total", store.n_points))
    shown = int(logged.get("points", 0))
    title = "# urbanmodel job"
    if "region" in logged:
        x0, y0, x1, y1 = logged["region"]["bounds"]
        title += (
            f", region {logged['region']['name']} ({x0:.1f} .. {x1:.1f}, {y0:.1f} .. {y1:.1f})"
        )
    lines = [
        title,
        "",
        f"**{n:,} points**{' in the region' if 'region' in logged else ''}; the scene shows **{shown:,} ({100 * shown / max(n, 1):.1f} %)**, "
        "a uniform random sample (`[recording] point_budget`).",
        "",
        f"Grid: {grid.nx} x {grid.ny} divisions of {grid.dx:.3f} x {grid.dy:.3f} m, "
        f"{grid.n_blocks} blocks of {grid.bx} x {grid.by}; blocks run {len(gres.done)}, "
        f"resumed {len(gres.skipped_blocks)}, failed {len(gres.failed)}.",
    ]
    if gres.failed:
        lines += [
            "",
            f"## {len(gres.failed)} failed blocks",
            "",
            "The job stopped before its outputs; the scene shows the done blocks' points, "
            "the failed blocks' borders in red (`world/grid/blocks/<id>`: select one for "
            "its error). Fix the cause and re-run the same command to resume.",
            "",
            "| block | error |",
            "|---:|---|",
        ]
        for b, err in sorted(gres.failed.items())[:50]:
            first = str(err).strip().splitlines()[0] if str(err).strip() else ""
            lines.append(f"| {b} | {first[:160].replace('|', '/')} |")
    timings = report.get("timings") or {}
    stages = report.get("stages") or {}
    rows = [
        (k, float(v["seconds_this_run"]))
        for k, v in stages.items()
        if isinstance(v, dict) and v.get("seconds_this_run") is not None
    ]
    if timings or rows:
        lines += ["", "## Times", "", "| step | seconds |", "|---|---:|"]
        lines += [f"| {k} | {float(v):.2f} |" for k, v in timings.items()]
        lines += [f"| block stage {k} (sum over blocks) | {float(v):.2f} |" for k, v in rows]
    m = report.get("metrics")
    if m:
        lines += [
            "",
            "## Accuracy",
            "",
            f"OA **{_score(m.get('overall_accuracy'))}**, mIoU **{_score(m.get('miou'))}** "
            f"({int(m.get('points_evaluated') or 0):,} points, model `{m.get('model', '')}`).",
            "",
            "| class | precision | recall | IoU | points |",
            "|---|---:|---:|---:|---:|",
        ]
        for name, c in (m.get("per_class") or {}).items():
            txt = [_score(c.get(k), 3) for k in ("precision", "recall", "iou")]
            lines.append(f"| {name} | {' | '.join(txt)} | {int(c.get('support') or 0):,} |")
    counts = []
    if (sv := report.get("supervoxels")) and "supervoxels" in sv:
        counts.append(f"| super-voxels | {int(sv['supervoxels']):,} |")
    if (pt := report.get("patches")) and "patches" in pt:
        counts.append(f"| plane patches | {int(pt['patches']):,} |")
    if (pl := report.get("planes")) and "planes" in pl:
        counts.append(f"| planes | {int(pl['planes']):,} |")
    if counts:
        lines += ["", "## Counts", "", "| what | count |", "|---|---:|", *counts]
    if "error_rate" in logged and logged["error_rate"] is not None:
        lines += ["", f"Error rate of the shown points: {100 * logged['error_rate']:.2f} %."]
    lines += [
        "",
        "## Where to look",
        "",
        "- **Scene layers**: the eye icons in the left panel switch on `world/truth`, "
        "`world/errors` (green right, red wrong), `world/points` (scan colours), "
        "`world/supervoxels`, `world/patches` (by class) and `world/planes` (by plane).",
        "- **A block**: click its border in the scene (`world/grid/blocks/<id>`) and open "
        "the selection panel (right) for its seconds, counts and failure.",
        "- **Time series** (bottom) are on the `step` timeline; `block` and `sweep` show "
        "them one family at a time.",
    ]
    return "\n".join(lines)


@dataclass(frozen=True)
class Region:
    """A square of ``k x k`` blocks with its own recording: its name (``r<ix>_<iy>``),
    block ids, division range (ix0, iy0, ix1, iy1, end-exclusive) and bounds (m)."""

    name: str
    blocks: frozenset[int]
    cells: tuple[int, int, int, int]
    bounds: tuple[float, float, float, float]

    def contains(self, xyz: np.ndarray) -> np.ndarray:
        """Which points (N, 3) lie in the region's area (x0 <= x < x1, y0 <= y < y1)."""
        x0, y0, x1, y1 = self.bounds
        x, y = xyz[:, 0], xyz[:, 1]
        return (x >= x0) & (x < x1) & (y >= y0) & (y < y1)


def recording_regions(store: TileStore, k: int) -> list[Region]:
    """The job cut into squares of ``k x k`` blocks (from the grid's south-west
    corner), those holding points."""
    if k < 1:
        raise ValueError(f"region_blocks = {k!r} must be >= 1")
    grid = store.grid
    nonempty = {b for b, lo, hi in store.point_blocks() if hi > lo}
    out = []
    for ry in range(-(-grid.nby // k)):
        for rx in range(-(-grid.nbx // k)):
            ids = frozenset(
                by * grid.nbx + bx
                for by in range(ry * k, min((ry + 1) * k, grid.nby))
                for bx in range(rx * k, min((rx + 1) * k, grid.nbx))
            )
            if not ids & nonempty:
                continue
            ix0, iy0 = rx * k * grid.bx, ry * k * grid.by
            ix1, iy1 = min((rx + 1) * k * grid.bx, grid.nx), min((ry + 1) * k * grid.by, grid.ny)
            bounds = (
                grid.x0 + ix0 * grid.dx,
                grid.y0 + iy0 * grid.dy,
                grid.x0 + ix1 * grid.dx,
                grid.y0 + iy1 * grid.dy,
            )
            out.append(Region(f"r{rx}_{ry}", ids, (ix0, iy0, ix1, iy1), bounds))
    return out


def write_region_recordings(
    out_dir: Path,
    store: TileStore,
    config: JobConfig,
    gres: GraphResult,
    report: Mapping[str, Any] | None = None,
) -> list[dict[str, Any]]:
    """One recording per region of ``[recording] region_blocks`` x that many blocks,
    ``recordings/<region>.rrd`` (each with the whole point budget and its own
    recording id, so ``rerun recordings/*.rrd`` opens them side by side and
    ``rerun rrd merge recordings/*.rrd -o all.rrd`` makes one file of them)."""
    k = config.recording.region_blocks
    folder = out_dir / "recordings"
    if folder.exists():
        for old in folder.glob("*.rrd"):
            old.unlink()
    if k <= 0:
        return []
    folder.mkdir(exist_ok=True)
    out = []
    for region in recording_regions(store, k):
        path = folder / f"{region.name}.rrd"
        got = write_job_recording(path, store, config, gres, report, region)
        got["file"] = f"recordings/{path.name}"
        got["bytes"] = path.stat().st_size
        out.append(got)
    return out
