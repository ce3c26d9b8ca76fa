"""The ``urbanmodel`` command line.

    urbanmodel run INPUT... --out DIR [--store URL] [--config FILE] [--grid N | --division-size M]
                   [--halo M] [--scheduler ADDR] [--workers K] [--seed S]
    urbanmodel demo --out DIR [--points N] [--layout fixed|random] [--layout-seed N]
                    [...the run options]
    urbanmodel simulate --points N --out DIR [--seed S] [--stations K]
    urbanmodel info INPUT...
    urbanmodel config [--config FILE]
    urbanmodel calibrate LABELLED... --out CONFIG [--config FILE] [--plane-dim NAME]
    urbanmodel train LABELLED... --out MODEL [--class-map NAME|FILE] [--config FILE]
    urbanmodel clean-images IMAGE... --out DIR [--alpha A] [--min-hole F] [--frames i,j,k]

Configuration precedence: defaults < TOML file (``--config``) < flags.
"""

from __future__ import annotations

import argparse
import errno
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.config import JobConfig, default_toml, load_config
from pipeline.errors import BlockFailedError, ConfigError, UrbanModelError
from pipeline.io.readers import open_source
from pipeline.manifest import load_manifest

__all__ = ["main"]


def _add_job_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, type=Path, help="output folder")
    p.add_argument(
        "--store",
        metavar="URL",
        help="where tiles.zarr goes: a local path or a URL every worker can reach "
        "(s3://bucket/prefix; credentials and endpoint from AWS_ACCESS_KEY_ID, "
        "AWS_SECRET_ACCESS_KEY, AWS_ENDPOINT_URL); default: OUT/tiles.zarr",
    )
    p.add_argument("--config", type=Path, help="TOML config file (see configs/default.toml)")
    p.add_argument("--grid", type=int, metavar="N", help="N x N divisions (thesis: 100..400)")
    p.add_argument(
        "--division-size",
        type=float,
        metavar="M",
        help="division side in metres (instead of --grid)",
    )
    p.add_argument(
        "--block", type=int, metavar="B", help="block side in divisions (one Dask task per block)"
    )
    p.add_argument("--halo", type=float, metavar="M", help="halo width in metres")
    p.add_argument(
        "--scheduler",
        metavar="ADDR",
        help="existing Dask scheduler, tcp://HOST:PORT, or tls://HOST:PORT with [graph] "
        "tls_ca_file, tls_cert, tls_key in --config; waits for [graph] min_workers",
    )
    p.add_argument(
        "--workers", type=int, metavar="K", help="local worker processes (0 = one per core)"
    )
    p.add_argument("--seed", type=int, help="job seed")
    p.add_argument(
        "--model",
        type=Path,
        help="classifier model file, or a packaged model's name: default, geometry, oakland5 "
        "(default: the packaged one that fits the inputs)",
    )
    p.add_argument(
        "--class-map", metavar="NAME|FILE", help="class map: thesis, oakland5 or a TOML file"
    )
    p.add_argument(
        "--output",
        choices=("file", "tiles"),
        help="points.laz (file, default) or one LAZ per block + points.vpc (tiles)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-recording", action="store_true", help="do not write recording.rrd")
    p.add_argument(
        "--region-recordings",
        type=int,
        metavar="K",
        help="also write one recording per square of K x K blocks to recordings/ "
        "([recording] region_blocks)",
    )


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="urbanmodel",
        description="Tiled 3-D urban modelling of terrestrial LIDAR scans (after Lim, 2011).",
    )
    sub = ap.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run the job on registered scans")
    run.add_argument(
        "inputs", nargs="*", type=Path, help="LAS/LAZ, ASCII or Oakland files (or --manifest)"
    )
    run.add_argument(
        "--manifest",
        type=Path,
        metavar="FILE",
        help="job manifest (TOML): each scan's path, station and position; the scans' "
        "occlusion removal needs it (README, 'Job manifest')",
    )
    _add_job_options(run)
    demo = sub.add_parser(
        "demo", help="generate the embedded synthetic city block and run the job"
    )
    demo.add_argument(
        "--points", type=int, default=1_000_000, help="points to simulate (default 1 M)"
    )
    demo.add_argument(
        "--pedestrians", action="store_true", help="add pedestrians moving between two scans"
    )
    demo.add_argument(
        "--layout",
        choices=("fixed", "random"),
        help="the block's layout: the fixed one (default) or one drawn at random from "
        "--layout-seed (pipeline/sim/layout.py); from 10 M points the demo is a city "
        "drawn from --layout-seed (pipeline/sim/city.py)",
    )
    demo.add_argument(
        "--layout-seed", type=int, metavar="N", help="seed of a random layout (default: --seed)"
    )
    _add_job_options(demo)
    _add_simulate(sub)
    cal = sub.add_parser(
        "calibrate",
        help="estimate the super-voxel constants sigma, d1, d2 (eqs 4-5, 4-6) from "
        "scans with ground-truth plane ids and write them into a config",
    )
    cal.add_argument("inputs", nargs="+", type=Path, help="labelled LAS/LAZ scans")
    cal.add_argument("--out", required=True, type=Path, help="config file to write (TOML)")
    cal.add_argument("--config", type=Path, help="base config (default: the defaults)")
    cal.add_argument(
        "--plane-dim", default="plane_id", help="integer dimension holding plane ids (< 0: none)"
    )
    cal.add_argument("--samples", type=int, default=4000, help="plane points fitted (eq 4-6)")
    cal.add_argument("--min-points", type=int, default=200, help="smallest plane used (points)")
    cal.add_argument("--sigma", type=float, help="known noise constant (metres) to keep")
    cal.add_argument("--seed", type=int, help="seed of the sample")
    tr = sub.add_parser(
        "train", help="train the classifier (mCRF, ch. 5) on labelled scans and write a model"
    )
    tr.add_argument(
        "inputs", nargs="+", type=Path, help="labelled LAS/LAZ, ASCII or Oakland files"
    )
    tr.add_argument("--out", required=True, type=Path, help="model file to write (.npz)")
    tr.add_argument("--config", type=Path, help="TOML config file")
    tr.add_argument(
        "--class-map", metavar="NAME|FILE", help="class map: thesis (default), oakland5 or TOML"
    )
    tr.add_argument("--work", type=Path, help="work folder for the store (default: OUT.work)")
    tr.add_argument("--grid", type=int, metavar="N", help="N x N divisions")
    tr.add_argument("--workers", type=int, metavar="K", help="local worker processes")
    tr.add_argument(
        "--scheduler",
        metavar="ADDR",
        help="existing Dask scheduler, tcp:// or tls:// (with [graph] tls_* in --config)",
    )
    tr.add_argument("--seed", type=int, help="job seed")
    tr.add_argument("--no-progress", action="store_true", help="no progress bar")
    conf = sub.add_parser(
        "config",
        help="print the commented default configuration (configs/default.toml), or with "
        "--config the effective configuration of a file",
    )
    conf.add_argument("--config", type=Path, help="TOML config file to check and print")
    info = sub.add_parser("info", help="points, bounds, fields and CRS of inputs")
    info.add_argument("inputs", nargs="+", type=Path)
    info.add_argument("--json", action="store_true", help="print JSON")
    _add_clean_images(sub)
    return ap


def _add_simulate(sub: Any) -> None:
    sim = sub.add_parser(
        "simulate",
        help="write the scans of a synthetic city of many street blocks, station by station, "
        "with their manifest (pipeline/sim/city.py)",
    )
    sim.add_argument("--points", required=True, type=int, help="points to simulate (about)")
    sim.add_argument("--out", required=True, type=Path, help="a new or empty folder")
    sim.add_argument("--seed", type=int, default=0, help="seed of the layout and the scans")
    sim.add_argument(
        "--stations", type=int, metavar="K", help="scanner stations (default: 1 per 250 k points)"
    )


def cmd_simulate(args: argparse.Namespace) -> int:
    from pipeline.sim.city import CityConfig, simulate_city

    city = CityConfig(n_points=args.points, seed=args.seed, stations=args.stations)
    r = simulate_city(city, args.out, log=_say)
    _say(
        f"simulate: {r['points']} points in {r['stations']} scans in {r['seconds']:.1f} s "
        f"({r['points'] / max(r['seconds'], 1e-9) / 1e6:.2f} M points/s); manifest {r['manifest']}"
    )
    return 0


def _add_clean_images(sub: Any) -> None:
    ci = sub.add_parser(
        "clean-images",
        help="remove passers-by from images of one viewpoint (thesis 2.5: Herley's method "
        "with boundary separation); writes clean.png, masks and report.json",
    )
    ci.add_argument("inputs", nargs="+", type=Path, help="2+ images, or one video with --frames")
    ci.add_argument("--out", required=True, type=Path, help="output folder")
    ci.add_argument("--frames", metavar="i,j,k", help="frame indices of a video input")
    ci.add_argument("--alpha", type=float, help="colour similarity, percent nRGB (default 5)")
    ci.add_argument("--brightness", type=float, help="brightness agreement, grey levels (20)")
    ci.add_argument("--min-hole", type=float, help="small holes, percent of pixels (0.01)")
    ci.add_argument("--keep", type=float, help="major holes, percent of the largest (5)")
    ci.add_argument("--unresolved", type=float, help="never-seen level, grey levels (30)")
    ci.add_argument(
        "--no-separation", action="store_true", help="Herley's method (no boundary separation)"
    )
    ci.add_argument(
        "--all-at-once", action="store_true",
        help="one consensus of all images instead of two at a time",
    )  # fmt: skip
    ci.add_argument(
        "--no-vote", action="store_true",
        help="no majority vote after the two-at-a-time chain (3+ images): the thesis's chain",
    )  # fmt: skip
    ci.add_argument(
        "--vote-tolerance", type=float,
        help="grey levels by which a majority must differ to be voted on (5)",
    )  # fmt: skip
    ci.add_argument("--json", action="store_true", help="print the report")


def cmd_clean_images(args: argparse.Namespace) -> int:
    from pipeline.images import clean_images, occlusion_params, parse_frames

    params = occlusion_params(
        alpha=args.alpha, brightness=args.brightness, min_hole=args.min_hole, keep=args.keep,
        unresolved=args.unresolved, separation=not args.no_separation,
        chain=not args.all_at_once, vote=False if args.no_vote else None,
        vote_tolerance=args.vote_tolerance,
    )  # fmt: skip
    frames = parse_frames(args.frames) if args.frames is not None else None
    report = clean_images(args.inputs, args.out, params, frames=frames, log=_say)
    if args.json:
        print(json.dumps(report, indent=2))
    return 0


def _config(args: argparse.Namespace) -> JobConfig:
    over: dict[str, Any] = {
        "grid.divisions": args.grid,
        "grid.division_size": args.division_size,
        "grid.block": args.block,
        "grid.halo": args.halo,
        "graph.scheduler": args.scheduler,
        "graph.workers": args.workers,
        "seed": args.seed,
        "mcrf.model_file": str(args.model) if getattr(args, "model", None) else None,
        "mcrf.class_map": getattr(args, "class_map", None),
        "output.layout": getattr(args, "output", None),
        "recording.region_blocks": args.region_recordings,
    }
    if args.no_progress:
        over["graph.progress"] = False
    if args.no_recording:
        over["recording.enabled"] = False
    return load_config(args.config, over)


def _say(msg: str) -> None:
    print(f"urbanmodel: {msg}", file=sys.stderr, flush=True)


def _summary(report: dict[str, Any], out: Path) -> None:
    t = report["timings"]
    _say(
        f"done: {report['points_out']} points in {t['total']:.1f} s "
        f"({report['throughput_points_per_s'] / 1e6:.2f} M points/s); outputs in {out}"
    )


def cmd_run(args: argparse.Namespace) -> int:
    from pipeline.job import run_job

    if args.manifest is not None and args.inputs:
        raise ConfigError(
            f"give the scans either as inputs ({len(args.inputs)} given) or with --manifest "
            f"{args.manifest}, not both"
        )
    if args.manifest is None and not args.inputs:
        raise ConfigError("no inputs: give one or more scan files, or --manifest FILE")
    cfg = _config(args)
    manifest = load_manifest(args.manifest) if args.manifest is not None else None
    inputs = manifest.inputs if manifest is not None else args.inputs
    report = run_job(inputs, args.out, cfg, log=_say, manifest=manifest, store=args.store)
    _summary(report, args.out)
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from pipeline.job import run_job
    from pipeline.sim import SceneConfig, simulate_city_block, write_scans_las
    from pipeline.sim.city import DEMO_CITY_POINTS, CityConfig, simulate_city
    from pipeline.sim.write import write_scans_manifest

    cfg = _config(args)
    if args.points >= DEMO_CITY_POINTS:
        if args.pedestrians or args.layout is not None:
            raise ConfigError(
                f"demo --points {args.points} (>= {DEMO_CITY_POINTS}) simulates a city, drawn "
                "from --layout-seed (default --seed), without pedestrians: leave out "
                "--pedestrians and --layout"
            )
        seed = cfg.seed if args.layout_seed is None else args.layout_seed
        city = CityConfig(n_points=args.points, seed=seed)
        _say(f"demo: simulating a city of ~{args.points} points (seed {seed})")
        path = simulate_city(city, Path(args.out) / "input", log=_say, reuse=True)["manifest"]
        manifest = load_manifest(path)
        report = run_job(manifest.inputs, args.out, cfg, log=_say, manifest=manifest)
        _summary(report, args.out)
        return 0
    scene = SceneConfig(
        n_points=args.points, pedestrians=args.pedestrians, seed=cfg.seed,
        layout=args.layout or "fixed", layout_seed=args.layout_seed,
    )  # fmt: skip
    _say(f"demo: simulating a city block of ~{args.points} points (seed {cfg.seed})")
    scan = simulate_city_block(scene)
    inputs = write_scans_las(scan, Path(args.out) / "input")
    manifest = load_manifest(write_scans_manifest(scan, inputs, Path(args.out) / "input"))
    report = run_job(inputs, args.out, cfg, log=_say, manifest=manifest, store=args.store)
    _summary(report, args.out)
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    from pipeline.model.train import train

    over: dict[str, Any] = {
        "grid.divisions": args.grid,
        "graph.workers": args.workers,
        "graph.scheduler": args.scheduler,
        "seed": args.seed,
        "mcrf.class_map": args.class_map,
    }
    if args.no_progress:
        over["graph.progress"] = False
    cfg = load_config(args.config, over)
    model = train(args.inputs, args.out, cfg, work_dir=args.work, log=_say)
    print(json.dumps(model.info, indent=2))
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    from pipeline.model.calibrate import calibrate_scans, calibration_dict

    base = load_config(args.config, {"seed": args.seed})
    if args.samples < 2 or args.min_points < 3:
        raise ConfigError(
            f"--samples {args.samples} / --min-points {args.min_points}: need >= 2 and >= 3"
        )
    if args.sigma is not None and not args.sigma > 0:
        raise ConfigError(f"--sigma {args.sigma}: must be > 0 metres")
    new, cal = calibrate_scans(
        args.inputs,
        base,
        dim=args.plane_dim,
        samples=args.samples,
        min_points=args.min_points,
        sigma=args.sigma,
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    header = (
        "# written by `urbanmodel calibrate` from "
        + ", ".join(str(p) for p in args.inputs)
        + "\n# [supervoxels] sigma, d1, d2: thesis eqs 4-3, 4-5, 4-6 (see configs/default.toml)\n"
    )
    args.out.write_text(header + new.to_toml())
    print(json.dumps(calibration_dict(cal), indent=2))
    _say(f"calibrate: sigma {cal.sigma:.5f} m, d1 {cal.d1:.4g}, d2 {cal.d2:.4g} -> {args.out}")
    return 0


def cmd_config(args: argparse.Namespace) -> int:
    if args.config is None:
        sys.stdout.write(default_toml())
    else:
        sys.stdout.write(load_config(args.config).to_toml())
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    rows = []
    for p in args.inputs:
        s = open_source(p)
        if s.info.count is None:  # ASCII: count by streaming
            n, mins, maxs = 0, np.full(3, np.inf), np.full(3, -np.inf)
            for ch in s.chunks(1_000_000):
                n += len(ch)
                mins = np.minimum(mins, ch.xyz.min(axis=0))
                maxs = np.maximum(maxs, ch.xyz.max(axis=0))
            s.info.count, s.info.mins, s.info.maxs = n, mins, maxs
        rows.append(s.info.to_dict())
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    for r in rows:
        print(f"{r['path']}")
        print(
            f"  format     {r['kind']}"
            + (
                f" (LAS {r['version']}, point format {r['point_format']})"
                if r["kind"] == "las"
                else ""
            )
        )
        print(f"  points     {r['count']}")
        print(f"  bounds     min {r['mins']}  max {r['maxs']}")
        print(f"  fields     {', '.join(r['dimensions'])}")
        print(f"  scales     {r['scales']}  offsets {r['offsets']}")
        crs = r["crs_wkt"]
        print(f"  crs        {crs[:100] + '...' if crs and len(crs) > 100 else crs}")
    return 0


_OS_HINTS = {
    errno.ENOSPC: "no space left on the device; free some space and re-run the same "
    "command: done work is kept and resumed",
    errno.EDQUOT: "disk quota exceeded; free some space and re-run the same command",
    errno.EROFS: "the file system is read-only; choose a writable --out",
    errno.EACCES: "permission denied; check the folder's permissions or choose another path",
    errno.EPERM: "operation not permitted; check the permissions or choose another path",
    errno.ENOENT: "no such file or folder",
    errno.ENOTDIR: "a part of the path is a file, not a folder",
    errno.EISDIR: "is a folder, not a file",
    errno.EMFILE: "too many open files; raise the limit (ulimit -n)",
    errno.EIO: "input/output error from the device",
}


def os_error_message(exc: OSError) -> str:
    """A one-line message for an operating-system error: the path, the cause, what to do."""
    paths = [p for p in (exc.filename, getattr(exc, "filename2", None)) if p]
    where = " -> ".join(str(p) for p in paths) or "a file of the job"
    hint = _OS_HINTS.get(exc.errno or -1, exc.strerror or str(exc))
    return f"{where}: {hint} ({exc.strerror or type(exc).__name__})"


def _crash_report(exc: BaseException) -> str | None:
    """Write the traceback of an unexpected error to a file; return its path."""
    import tempfile
    import traceback

    try:
        fd, path = tempfile.mkstemp(prefix="urbanmodel-crash-", suffix=".txt")
        with os.fdopen(fd, "w") as fh:
            fh.write("".join(traceback.format_exception(type(exc), exc, exc.__traceback__)))
        return path
    except OSError:
        return None


def main(argv: Sequence[str] | None = None) -> int:
    """The command line; returns the exit code (0 done, 1 error, 2 config, 3 failed blocks).

    No traceback reaches the user: every error is one ``urbanmodel: ...`` line
    on stderr. An unexpected one (a bug) also writes its traceback to a file
    whose path the line gives; ``URBANMODEL_DEBUG=1`` re-raises it instead.
    """
    args = _parser().parse_args(argv)
    try:
        cmds = {
            "run": cmd_run,
            "demo": cmd_demo,
            "info": cmd_info,
            "config": cmd_config,
            "calibrate": cmd_calibrate,
            "train": cmd_train,
            "clean-images": cmd_clean_images,
            "simulate": cmd_simulate,
        }
        return cmds[args.command](args)
    except ConfigError as exc:
        print(f"urbanmodel: config error: {exc}", file=sys.stderr)
        return 2
    except BlockFailedError as exc:
        print(f"urbanmodel: {exc}", file=sys.stderr)
        return 3
    except UrbanModelError as exc:
        print(f"urbanmodel: error: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:
        print(f"urbanmodel: error: {os_error_message(exc)}", file=sys.stderr)
        return 1
    except MemoryError:
        print(
            "urbanmodel: error: out of memory; lower [ingest] memory_mb, [grid] block_points "
            "or the number of workers, or run on a machine with more memory",
            file=sys.stderr,
        )
        return 1
    except KeyboardInterrupt:
        print("urbanmodel: interrupted; re-run the same command to resume", file=sys.stderr)
        return 130
    except Exception as exc:
        if os.environ.get("URBANMODEL_DEBUG"):
            raise
        path = _crash_report(exc)
        print(
            f"urbanmodel: internal error: {type(exc).__name__}: {exc}"
            + (f" (traceback in {path}; please report it)" if path else ""),
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
