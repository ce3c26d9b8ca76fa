"""A whole job: inputs -> tiles.zarr -> Dask graph -> merge -> outputs.

ingest (streamed, two passes)  ->  tiles.zarr
graph (one task per block, halo)  ->  blocks/<bid> results, resume by state
merge (division tables)  ->  tiles.zarr/divisions
outputs  ->  points.laz (input order, input frame), report.json, recording.rrd
"""

from __future__ import annotations

import contextlib
import importlib.metadata as md
import json
import os
import platform
import resource
import shutil
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.config import JobConfig
from pipeline.engine.cluster import WORKER_MALLOC, dask_client, worker_environ
from pipeline.engine.colour import check_colour_mapping, colour_will_give_rgb, run_colour_mapping
from pipeline.engine.faults import checkpoint
from pipeline.engine.graph import (
    GraphResult,
    model_path,
    plan_blocks,
    raise_for_failures,
    run_graph,
    stage_params,
)
from pipeline.engine.ingest import ingest, open_sources, store_fields
from pipeline.engine.occlusion import check_occlusion, run_occlusion
from pipeline.engine.outdir import (
    OUTPUT_NAMES,
    STORE_RECORD,
    TILE_NAMES,
    OutputLock,
    check_out_dir,
    check_tiles_dir,
    new_store_record,
    read_store_record,
    tiles_owner,
)
from pipeline.engine.stages import check_chain, dry_run
from pipeline.engine.store import StoreURL, TileStore, probe_store
from pipeline.engine.tiling import make_grid
from pipeline.errors import ConfigError, InputError, JobError, StoreError
from pipeline.io.atomic import write_bytes
from pipeline.manifest import Manifest
from pipeline.model.classifier import load_model
from pipeline.model.classmaps import load_class_map
from pipeline.outputs import (
    TILES_DIR,
    VPC_NAME,
    merge_divisions,
    merge_tables,
    patches_summary,
    supervoxel_summary,
    write_patches,
    write_points,
    write_tiles,
)
from pipeline.planes import planes_summary, planes_task, read_planes, write_planes
from pipeline.rasters import cluster_mapper, write_surface_models
from pipeline.report.drawing import write_confusion_png
from pipeline.report.evaluate import StreamingEvaluation
from pipeline.report.observe import write_job_recording, write_region_recordings

# dask_client, worker_environ and WORKER_MALLOC live in .cluster; importable from here too
__all__ = ["WORKER_MALLOC", "dask_client", "run_job", "worker_environ"]


def _versions() -> dict[str, str]:

    out = {"python": platform.python_version()}
    for pkg in (
        "urbanmodel",
        "numpy",
        "scipy",
        "dask",
        "distributed",
        "zarr",
        "laspy",
        "lazrs",
        "rerun-sdk",
    ):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = "missing"
    return out


def _write_json(path: Path, data: dict[str, Any]) -> None:
    text = json.dumps(data, indent=2, sort_keys=False, default=_json_default) + "\n"
    write_bytes(path, text.encode())


def _json_default(o: Any) -> Any:
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o)}")


def run_job(
    inputs: Sequence[str | os.PathLike[str]],
    out_dir: str | os.PathLike[str],
    config: JobConfig,
    *,
    log: Callable[[str], None] | None = None,
    client: Any = None,
    manifest: Manifest | None = None,
    store: str | os.PathLike[str] | None = None,
) -> dict[str, Any]:
    """Run the whole job and return its report (also written to ``report.json``).

    ``store`` (``--store``) is where ``tiles.zarr`` goes: a local path or a URL
    every worker can reach (``s3://bucket/prefix``; :func:`job_store`); default:
    the one ``out_dir/store.json`` records from an earlier run, else
    ``out_dir/tiles.zarr``.

    ``manifest`` (:func:`pipeline.manifest.load_manifest`) gives each input's
    station; its scans must be ``inputs``, in order. With it (and ``[occlusion]
    enabled`` not false) the moving points of repeated scans are flagged before the
    blocks (:mod:`pipeline.engine.occlusion`).

    Everything that can be checked is checked before any work and before any
    file in ``out_dir`` is touched (PDAL's stages check their inputs first):
    the inputs, the stage chain with its class map and model file, the output
    folder (it must not hold an input where the job writes), the store (a URL is
    reachable and writable with the credentials; it holds nothing or this
    folder's store) and the cluster.
    The job then holds the output folder's lock (:class:`~pipeline.engine.outdir.OutputLock`)
    until it returns or fails.
    """
    say = log or (lambda m: print(m, file=sys.stderr))
    t_job = time.perf_counter()
    out = Path(out_dir)
    if manifest is not None and [Path(p) for p in inputs] != manifest.inputs:
        raise ConfigError(
            f"--manifest {manifest.path}: the job's inputs must be the manifest's scans, in order"
        )
    check_occlusion(config, manifest)
    check_colour_mapping(config, manifest)  # every photo read once against its camera
    sources = open_sources(inputs, config)  # every input checked before any work
    for w in input_warnings(sources):
        say(f"warning: {w}")
    keep = preflight(config, sources, mapped_rgb=colour_will_give_rgb(config, manifest))
    photos = [] if manifest is None else [f for ph in manifest.photos
                                          for f in (ph.path, ph.camera_file) if f is not None]  # fmt: skip
    check_out_dir(out, [s.info.path for s in sources] + keep + photos)
    owner = tiles_owner([s.info.path for s in sources])
    if config.output.layout == "tiles":
        check_tiles_dir(out, owner)  # another job's tiles: an error before anything is written
    store_loc, store_rec = job_store(out, store, [s.info.path for s in sources], say)
    with contextlib.ExitStack() as stack:
        lock = stack.enter_context(OutputLock(out))
        if (stale := lock.stale_message()) is not None:
            say(stale)
        if store_rec is not None:  # a rerun finds the store here (store.json)
            _write_json(out / STORE_RECORD, store_rec)
        else:
            (out / STORE_RECORD).unlink(missing_ok=True)
        cluster = stack.enter_context(contextlib.ExitStack())  # closed after the planes
        c = (
            client
            if client is not None
            else cluster.enter_context(dask_client(config, say, _known_points(sources)))
        )
        try:
            return _run_locked(
                inputs, out, config, sources, c, cluster.close, say, t_job, manifest, owner,
                (store_loc, store_rec),
            )  # fmt: skip
        except OSError as exc:
            if exc.filename:  # the CLI names the path and the cause
                raise
            # numpy's tofile and zarr name no file ("N requested and M written")
            raise JobError(
                f"--out {out}: writing the job's files failed ({exc.strerror or exc}; the disk "
                "is probably full); free some space and re-run the same command: the done "
                "blocks are kept and resumed"
            ) from exc


def job_store(
    out: Path,
    store: str | os.PathLike[str] | None,
    inputs: Sequence[Path],
    say: Callable[[str], None],
) -> tuple[Path | StoreURL, dict[str, Any] | None]:
    """The job's store and its record for ``out/store.json`` (None: ``out/tiles.zarr``).

    The store is ``store`` (``--store``: a local path, ``file://``, or a URL such as
    ``s3://bucket/prefix``), else the one ``out/store.json`` records from an
    earlier run on the folder (resume), else ``out/tiles.zarr``. Anything other
    than the default is checked here, before anything is written: a URL is probed
    (:func:`~pipeline.engine.store.probe_store`: reachable, credentials, writable),
    no input may lie inside a local store path, and the location must hold
    nothing, or a store this folder owns (its ``owner`` token, kept in
    ``store.json``); such a store of other inputs or another config is rebuilt,
    as ``out/tiles.zarr`` is.

    Raises
    ------
    StoreError
        The URL is unusable (one line naming it and the cause), or the location
        holds other data or another job's store (nothing was written).
    JobError
        An input is inside the store path; ``store.json`` is damaged.
    """
    default = out / "tiles.zarr"
    old = read_store_record(out)
    if store is None and old is not None:
        store = old["store"]
        say(
            f"store: {store}, recorded in {out / STORE_RECORD} by an earlier run on this "
            "folder (give --store to choose another)"
        )
    if store is None:
        return default, None
    loc = probe_store(store)  # a URL: reachable, credentials, writable
    if isinstance(loc, Path):
        if loc.resolve() == default.resolve():
            return default, None
        for p in inputs:
            if Path(p).resolve().is_relative_to(loc.resolve()):
                raise JobError(
                    f"--store {loc}: holds the input {p}, which the job would remove there; "
                    "choose another --store"
                )
    rec = new_store_record(out, str(loc), old)
    kind, attrs = TileStore.inspect(loc)
    if kind == "other":
        raise StoreError(
            f"--store {loc}: holds {attrs['entries']} entries that are not a urbanmodel store; "
            "the job would replace them: choose an empty location or remove them (nothing "
            "was written)"
        )
    theirs = attrs.get("owner") if kind == "store" else None
    if kind == "store" and (
        not isinstance(theirs, dict) or theirs.get("token") != rec["owner"]["token"]
    ):
        who = (
            f"the output folder {theirs.get('out', '?')} on {theirs.get('host', '?')}"
            if isinstance(theirs, dict)
            else "a store without an owner record"
        )
        raise StoreError(
            f"--store {loc}: holds the store of another job ({who}); a job takes over only "
            f"the store of its own --out (recorded in {out / STORE_RECORD}). Choose another "
            "--store, or remove that store if its job is gone (nothing was written)"
        )
    return loc, rec


def _known_points(sources: Sequence[Any]) -> int | None:
    """The inputs' points from their headers; None when a file's count is unknown (ASCII)."""
    counts = [s.info.count for s in sources]
    return None if any(c is None for c in counts) else int(sum(counts))


def preflight(
    config: JobConfig, sources: Sequence[Any], *, mapped_rgb: bool = False
) -> list[Path]:
    """Check the stage chain, its class map and its model file against the inputs.

    ``mapped_rgb``: the colour mapping will write ``rgb`` from photos
    (:mod:`pipeline.engine.colour`), so the store will hold it even when the
    inputs have none: the chain and the packaged model's choice (the colour model)
    see it.

    Runs the chain's dry run (what ``run_graph`` does on the store's grid) on an
    empty block with the fields the inputs will give, so a missing or damaged
    model file, a colour model for inputs without RGB or an unknown class map
    fails before the ingest. Returns the files the job reads besides its inputs
    (the model file), which it must never touch either.
    """

    if all(s.info.mins is not None and s.info.maxs is not None for s in sources):
        # the grid the ingest will start from (LAS headers' bounds): a division_size too
        # small for the extent is a config error now, not a MemoryError later
        lo = np.min([s.info.mins for s in sources], axis=0)
        hi = np.max([s.info.maxs for s in sources], axis=0)
        g = config.grid
        make_grid((lo[0], lo[1], hi[0], hi[1]), divisions=g.divisions,
                  division_size=g.division_size, block=1)  # fmt: skip
    fields = store_fields(sources)
    if mapped_rgb and "rgb" not in fields:
        fields.insert(1, "rgb")
    stages, _ = check_chain(config.graph.stages, fields)
    if not any(s.name in ("mcrf", "mcrf_train") for s in stages):
        return []

    mp = model_path(config, fields)
    model = load_model(mp)  # every array's shape and dtype against its metadata, naming the file
    if any(s.name == "mcrf" for s in stages):
        evaluation_class_map(config, model)  # not found only at the end of the job
        conflicts = config.mcrf.training_conflicts(model.params)
        if conflicts:
            raise ConfigError(
                f"[mcrf] {'; '.join(conflicts)}: training keys, which a run cannot change "
                f"(the model {mp} was trained with its values; only the inference-time keys "
                f"{config.mcrf.inference_keys()} apply over them). Remove the keys from the run's "
                "config or retrain with `urbanmodel train`"
            )
    if model.colour and "rgb" not in fields:
        no_rgb = [str(s.info.path) for s in sources if not s.info.has_rgb]
        colour = sorted(n for n in model.region_names if n in ("nr", "ng", "nb"))
        raise InputError(
            f"{mp}: the model was trained with colour features (missing {colour} on "
            f"{no_rgb[:3]}{' ...' if len(no_rgb) > 3 else ''}). The inputs have no RGB: use "
            "a model trained without colour ([mcrf] colour = false; the packaged geometry "
            "model is chosen when [mcrf] model_file is unset)"
        )
    params = stage_params(config, fields)
    dry_run(stages, make_grid((0.0, 0.0, 1.0, 1.0), divisions=1, block=1), fields, params)
    return [mp]


def _run_locked(
    inputs: Sequence[str | os.PathLike[str]],
    out: Path,
    config: JobConfig,
    sources: Sequence[Any],
    c: Any,
    close_cluster: Callable[[], None],
    say: Callable[[str], None],
    t_job: float,
    manifest: Manifest | None = None,
    owner: dict[str, Any] | None = None,
    store_at: tuple[Path | StoreURL, dict[str, Any] | None] | None = None,
) -> dict[str, Any]:
    """The job proper, with the output folder locked and the cluster connected.

    ``store_at``: the store and its record, from :func:`job_store` (default:
    ``out/tiles.zarr``).

    ``close_cluster`` is called once the Dask work is over (after the planes, or
    after the tiles with ``[output] layout = "tiles"``), so a local cluster's
    workers give their memory back before the outputs.
    """
    for stale in OUTPUT_NAMES:
        (out / stale).unlink(missing_ok=True)
    owner = owner or tiles_owner([s.info.path for s in sources])
    _remove_stale_tiles(out, owner, keep=config.output.layout == "tiles")
    timings: dict[str, float] = {}

    checkpoint("ingest")
    t = time.perf_counter()
    store_loc, store_rec = store_at or (out / "tiles.zarr", None)
    ing = ingest(
        inputs, store_loc, config, sources=sources, log=say, staging=out / "tiles.zarr.staging",
        attrs=None if store_rec is None else {"owner": store_rec["owner"]}, client=c,
    )  # fmt: skip
    timings["ingest"] = time.perf_counter() - t
    store = ing.store
    say(
        f"ingest: {ing.points} points into {store.grid.nx}x{store.grid.ny} divisions, "
        f"{store.grid.n_blocks} blocks ({timings['ingest']:.2f} s{', reused' if ing.reused else ''})"
    )

    # the scans' occlusion removal (thesis 2.2): moving points flagged before the blocks
    checkpoint("occlusion")
    t = time.perf_counter()
    occlusion = run_occlusion(store, config, manifest, c, log=say)
    timings["occlusion"] = time.perf_counter() - t

    # the colour mapping from calibrated photos (thesis 2.1, 2.5): rgb before the blocks
    checkpoint("colour_mapping")
    t = time.perf_counter()
    colour = run_colour_mapping(store, config, manifest, c, log=say)
    timings["colour_mapping"] = time.perf_counter() - t

    checkpoint("blocks")
    t = time.perf_counter()
    gres = run_graph(store, config, c, log=say)
    timings["graph"] = time.perf_counter() - t

    report = _report_base(config, sources, store, ing.reused, gres)
    report["store"] = store.url  # a URL never holds credentials (parse_store)
    report["occlusion"] = occlusion
    if occlusion.get("enabled"):
        for rec, sc in zip(report["inputs"], occlusion["scans"], strict=True):
            rec["station"] = sc["station"]
            rec["moving"] = sc["moving"]
        report["stages"]["occlusion"] = {
            "points_in": store.n_points,
            "points_out": store.n_points - occlusion["moving"],
            "moving": occlusion["moving"],
            "seconds_this_run": 0.0 if occlusion.get("reused") else occlusion["seconds"],
        }
    else:
        report["stages"]["occlusion"] = {"skipped": occlusion["reason"]}
    report["colour_mapping"] = colour
    if colour.get("enabled"):
        report["stages"]["colour_mapping"] = {
            "points_in": store.n_points,
            "coloured": colour["coloured"],
            "unseen": colour["unseen"],
            "moving_not_coloured": colour["moving_not_coloured"],
            "seconds_this_run": 0.0 if colour.get("reused") else colour["seconds"],
        }
    else:
        report["stages"]["colour_mapping"] = {"skipped": colour["reason"]}
    if (ref := report["stages"].get("mcrf", {}).get("refine")) is not None:
        say(
            f"mcrf refine: {ref['points']} points ({100 * ref['share']:.1f} %) refined by the "
            f"point-level CRF, {ref['changed']} changed, {ref['seconds']:.2f} s "
            f"({100 * ref['share_of_block_seconds']:.1f} % of the block tasks' seconds)"
        )
    if gres.failed:
        report["state"] = "failed"
        report["failed_blocks"] = {str(k): v for k, v in sorted(gres.failed.items())}
        report["timings"] = {k: round(v, 4) for k, v in timings.items()}
        if config.recording.enabled:  # the done blocks and the failed ones, to inspect
            try:
                report["recording"] = write_job_recording(
                    out / "recording.rrd", store, config, gres, report, failed=True
                )
            except (JobError, StoreError, InputError, OSError, ValueError) as exc:
                say(f"recording of the failed job not written: {exc}")
        _write_json(out / "report.json", report)
        raise_for_failures(gres, store.path)

    stages, _ = check_chain(config.graph.stages, store.fields)
    blocks = plan_blocks(store)
    t = time.perf_counter()
    merge_divisions(store, stages, blocks)
    tables = merge_tables(store, stages, blocks)
    timings["merge"] = time.perf_counter() - t

    # the global planes: one Dask task over every block's patches (thesis ch. 6); the
    # driver writes the outputs that do not need them (rasters, patches) meanwhile
    planes_info: dict[str, Any] | None = None
    store.remove_group("planes")  # planes of an earlier run must not look current
    planes_fut = None
    if config.planes.enabled and "ransac" in gres.stages:
        checkpoint("planes")
        t_planes = time.perf_counter()
        planes_fut = c.submit(
            planes_task, str(store.path), config.planes.to_dict(), config.seed, pure=False
        )

    o = config.output
    if o.raster_cell > 0 and ("mcrf" in gres.stages or "label" in store.fields):
        t = time.perf_counter()
        # the classifier's codes, else the inputs' (streamed block by block)
        codes: str | None = None
        if "mcrf" in gres.stages and store.has_point_results("classification"):
            codes = "classification"
        elif "label" in store.fields:
            codes = "label"
        if codes is not None:
            # one task per tile of cells on the cluster (beside the planes task)
            report["rasters"] = write_surface_models(
                store, codes, out, cell=o.raster_cell, dtm_codes=o.dtm_codes,
                dsm_codes=o.dsm_codes, fill=o.raster_fill, mapper=cluster_mapper(c),
            )  # fmt: skip
        timings["rasters"] = time.perf_counter() - t
    patch_outputs: dict[str, str] = {}
    if "ransac" in gres.stages:
        t = time.perf_counter()
        if store.has_group("patches"):  # the table by pieces (a city's patches)
            patch_outputs = write_patches(store, out)
            cols = ("count", "rms", "area", "class", "tau", "level")
            have = set(store.group_arrays("patches") or [])
            summary_cols = store.read_group("patches", tuple(c for c in cols if c in have))
            assert summary_cols is not None
            report["patches"] = patches_summary(summary_cols, None)
        timings["patches"] = time.perf_counter() - t

    if planes_fut is not None:
        planes_info = planes_fut.result()
        # the task's own seconds; the wait (the rasters and patches written meanwhile) apart
        timings["planes"] = float(planes_info.get("seconds", 0.0))
        timings["planes_wait"] = time.perf_counter() - t_planes
        say(
            f"planes: {planes_info['patches']} patches -> {planes_info['planes']} planes "
            f"({planes_info['clusters']} clusters, {config.planes.method}, "
            f"{timings['planes']:.2f} s, the rasters and patches written meanwhile)"
        )

    plane_lut = None
    if planes_info is not None:
        pl = read_planes(store)
        if pl is not None:
            plane_lut = (pl["patch_id"], pl["patch_plane"])
    tiles_info: dict[str, Any] | None = None
    if config.output.layout == "tiles":
        # one LAZ per block, written by the workers (before the cluster closes)
        checkpoint("outputs")
        t = time.perf_counter()
        name = VPC_NAME
        tiles_info = write_tiles(
            out, store, sources, stages, blocks, c, window=config.output.write_chunk,
            laz=config.output.laz, plane_of_patch=plane_lut, owner=owner,
        )  # fmt: skip
        written = tiles_info["points"]
        timings["write_tiles"] = time.perf_counter() - t
        say(
            f"tiles: {written} points in {tiles_info['tiles']} tiles ({TILES_DIR}/, "
            f"{VPC_NAME}; {timings['write_tiles']:.2f} s)"
        )
    # the Dask work is over: the workers shut down while the driver writes the points
    close_error: list[BaseException] = []

    def close_quietly() -> None:  # an error here is the job's, after the points are written
        try:
            close_cluster()
        except BaseException as exc:  # re-raised in the driver below
            close_error.append(exc)

    closer = threading.Thread(target=close_quietly, name="urbanmodel-close-cluster")
    closer.start()
    try:
        if tiles_info is None:
            checkpoint("outputs")
            t = time.perf_counter()
            name = "points.laz" if config.output.laz else "points.las"
            written = write_points(
                out / name,
                store,
                sources,
                stages,
                blocks,
                window=config.output.write_chunk,
                laz=config.output.laz,
                plane_of_patch=plane_lut,
            )
            timings["write_points"] = time.perf_counter() - t
    finally:
        closer.join()
    if close_error:
        raise close_error[0]
    points_in = int(sum(store.attrs["source_counts"]))
    if written != points_in:
        raise JobError(f"wrote {written} points but read {points_in}; the output is incomplete")

    if planes_info is not None:
        t = time.perf_counter()
        pl = read_planes(store)
        if pl is not None:
            patch_outputs.update(
                write_planes(
                    pl, out, burn_in=config.planes.igmm.burn_in, map_sweep=planes_info["map_sweep"]
                )
            )
            report["planes"] = planes_summary(pl, planes_info)
        timings["planes_out"] = time.perf_counter() - t

    report["points_out"] = written
    report["outputs"] = {
        "points": name,
        **({"tiles": f"{TILES_DIR}/"} if tiles_info is not None else {}),
        "store": "tiles.zarr" if store_rec is None else store.url,
        "recording": "recording.rrd" if config.recording.enabled else None,
        **patch_outputs,
    }
    if tiles_info is not None:
        report["tiles"] = tiles_info
    if tables.get("supervoxels") is not None:
        report["supervoxels"] = supervoxel_summary(store)
    if "mcrf" in gres.stages and "label" in store.fields:
        t = time.perf_counter()
        report["metrics"] = evaluate_job(store, config, out)
        report["outputs"]["confusion"] = "confusion.png"
        timings["evaluate"] = time.perf_counter() - t

    # the recording last: its report document shows the scores, counts and times above
    if config.recording.enabled:
        checkpoint("recording")
        t = time.perf_counter()
        report["timings"] = {k: round(v, 4) for k, v in timings.items()}
        report_rec = write_job_recording(out / "recording.rrd", store, config, gres, report)
        report_rec["bytes"] = (out / "recording.rrd").stat().st_size
        regions = write_region_recordings(out, store, config, gres, report)
        if regions:
            report_rec["regions"] = regions
            report["outputs"]["recordings"] = [r["file"] for r in regions]
        timings["recording"] = time.perf_counter() - t
    else:
        report_rec = {}

    checkpoint("report")
    timings["total"] = time.perf_counter() - t_job
    report["state"] = "done"
    report["recording"] = report_rec
    report["timings"] = {k: round(v, 4) for k, v in timings.items()}
    report["throughput_points_per_s"] = round(points_in / max(timings["total"], 1e-9), 1)
    worker_rss = max((r.max_rss_kb for r in gres.done), default=0)
    report["peak_memory_mb"] = {
        "driver": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "worker": round(worker_rss / 1024, 1),
    }
    _write_json(out / "report.json", report)
    return report


def _remove_stale_tiles(out: Path, owner: dict[str, Any], *, keep: bool) -> None:
    """Remove what a killed tiled job left (``tiles.staging/``, ``tiles.old/``) and, for
    a job that writes one ``points.laz``, its own earlier ``tiles/`` (they must not look
    current); another job's tiles are never touched."""
    for n in TILE_NAMES[1:]:
        if (out / n).is_dir():
            shutil.rmtree(out / n)
    if keep:
        return
    try:
        ours = check_tiles_dir(out, owner)
    except JobError:
        return
    if ours:
        shutil.rmtree(out / TILES_DIR)


def evaluation_class_map(config: JobConfig, model: Any) -> Any:
    """The class map the inputs' labels are scored with: ``[mcrf] class_map`` or the model's.

    Raises
    ------
    ConfigError
        ``[mcrf] class_map`` has other classes than the model (checked by the
        preflight, before any work, and again at the evaluation).
    """

    if not config.mcrf.class_map:
        return model.class_map
    cmap = load_class_map(config.mcrf.class_map)  # another coding of the same classes
    if cmap.classes != model.class_map.classes:
        raise ConfigError(
            f"[mcrf] class_map {config.mcrf.class_map!r} has classes {list(cmap.classes)}; "
            f"the model's are {list(model.class_map.classes)} (they must be the same, in "
            "order): give a model trained with that class map (`urbanmodel train "
            "--class-map ...`) or leave [mcrf] class_map unset"
        )
    return cmap


def evaluate_job(store: TileStore, config: JobConfig, out: Path) -> dict[str, Any]:
    """Scores against the inputs' labels (the model's class map) and ``confusion.png``."""

    model = load_model(model_path(config, store.fields))
    cmap = evaluation_class_map(config, model)
    if not store.has_point_results("label"):
        raise JobError(f"{store.path}: a block has no classifier output; re-run the job")
    acc = StreamingEvaluation(cmap)  # block by block: memory is one block's, not the scan's
    for pb in store.iter_point_blocks(results=("label",), fields=("label",)):
        acc.add(pb.points["label"], pb.results["label"])
    ev = acc.result()
    ev["model"] = config.mcrf.model or model.params.model
    write_confusion_png(
        out / "confusion.png",
        np.asarray(ev["confusion"]),
        list(ev["classes"]),
        title=f"urbanmodel {ev['model']} ({model.class_map.name})",
        overall_accuracy=ev["overall_accuracy"],
        miou=ev["miou"],
    )
    return ev


def _ignored(source: Any) -> int:
    return int(source.info.extra.get("ignored_points", 0))


def input_warnings(sources: Sequence[Any]) -> list[str]:
    """What the inputs lost by the user's choice (``[ingest] extra_points = "header"``)."""
    out = []
    for s in sources:
        n = _ignored(s)
        if n:
            bound = "" if s.info.extra.get("ignored_points_exact", True) else "at least "
            out.append(
                f"{s.info.path}: {bound}{n} point records beyond the header's count "
                f"({s.info.count}) were not read ([ingest] extra_points = 'header')"
            )
    return out


def block_stats(gres: GraphResult, states: dict[int, dict[str, Any]]) -> dict[int, dict[str, Any]]:
    """Per done block (run now or resumed, from its stored state): core points, seconds,
    the ``mcrf`` stage's seconds and the stages' stats (``BlockContext.stats``; with the
    refinement also its share of the block's core points); only blocks whose stages
    reported stats."""
    out: dict[int, dict[str, Any]] = {}
    for b in sorted({r.block for r in gres.done} | set(gres.skipped_blocks)):
        st = states.get(b, {})
        stats = st.get("stats") or {}
        if not stats:
            continue
        out[b] = {
            "points": int(st.get("points", 0)),
            "seconds": float(st.get("seconds", 0.0)),
            "mcrf_seconds": float(st.get("stage_seconds", {}).get("mcrf", 0.0)),
            **stats,
        }
        if "refine_points" in stats:
            out[b]["refine_share"] = round(stats["refine_points"] / max(out[b]["points"], 1), 4)
    return out


def refine_summary(per_block: dict[int, dict[str, Any]], core_points: int) -> dict[str, Any]:
    """The point-level refinement summed over the blocks: points refined and their share
    of the core points, labels changed, super-voxels selected, seconds and their share
    of the ``mcrf`` stage's and of the block tasks' seconds."""
    tot = {
        k: sum(v.get(k, 0) for v in per_block.values())
        for k in ("refine_points", "refine_changed", "refine_supervoxels", "refine_seconds")
    }
    mcrf_s = sum(v["mcrf_seconds"] for v in per_block.values())
    block_s = sum(v["seconds"] for v in per_block.values())
    return {
        "points": int(tot["refine_points"]),
        "share": round(tot["refine_points"] / max(core_points, 1), 4),
        "changed": int(tot["refine_changed"]),
        "supervoxels": int(tot["refine_supervoxels"]),
        "seconds": round(float(tot["refine_seconds"]), 4),
        "share_of_mcrf_seconds": round(tot["refine_seconds"] / max(mcrf_s, 1e-9), 4),
        "share_of_block_seconds": round(tot["refine_seconds"] / max(block_s, 1e-9), 4),
    }


def _report_base(
    config: JobConfig,
    sources: Sequence[Any],
    store: TileStore,
    reused: bool,
    gres: GraphResult,
) -> dict[str, Any]:
    points_in = int(sum(store.attrs["source_counts"]))
    stage_seconds: dict[str, float] = {}
    for r in gres.done:
        for k, v in r.stage_seconds.items():
            stage_seconds[k] = stage_seconds.get(k, 0.0) + v
    done_points = sum(r.points for r in gres.done)
    grid = store.grid
    stages: dict[str, Any] = {
        "ingest": {
            "points_in": points_in,
            "points_out": store.n_points,
            "reused": reused,
            **{k: v for k, v in store.attrs["ingest"].items() if k != "complete"},
        }
    }
    states = store.block_states()
    core_points_done = sum(
        int(states[b].get("points", 0)) for b in states if states[b].get("state") == "done"
    )
    for name in gres.stages:
        stages[name] = {
            "points_in": store.n_points,
            "points_out": core_points_done,
            "seconds_this_run": round(stage_seconds.get(name, 0.0), 4),
        }
    for name, why in gres.skipped_stages.items():
        stages[name] = {"skipped": why}
    per_block = block_stats(gres, states)
    if "mcrf" in stages and any("refine_points" in v for v in per_block.values()):
        stages["mcrf"]["refine"] = refine_summary(per_block, core_points_done)
    return {
        "urbanmodel": "report/1",
        "config": config.to_dict(),
        "versions": _versions(),
        "inputs": [
            {
                "path": str(s.info.path),
                "kind": s.info.kind,
                "points": int(c),
                **({"ignored_points": ig} if (ig := _ignored(s)) else {}),
            }
            for s, c in zip(sources, store.attrs["source_counts"], strict=True)
        ],
        "warnings": input_warnings(sources),
        "points_in": points_in,
        "points_out": 0,
        "grid": {**grid.to_dict(), "n_blocks": grid.n_blocks},
        "blocks": {
            "run": len(gres.done),
            "resumed": len(gres.skipped_blocks),
            "failed": len(gres.failed),
            "points_run": done_points,
            "halo_points_run": sum(r.halo_points for r in gres.done),
        },
        # per block (run now or resumed): its core points, seconds and the stages' stats
        # (beside "blocks", whose counts are the same for the same config and seed)
        "block_stats": {str(b): v for b, v in sorted(per_block.items())},
        "stages": stages,
    }
