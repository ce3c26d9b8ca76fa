"""Train the packaged models (``pipeline/models/default.npz``, ``default_geometry.npz``).

    .venv/bin/python scripts/train_packaged.py [--seeds 101 102 103 104]
        [--out pipeline/models] [--workdir DIR] [--config FILE]

The training scans are scenes drawn by :func:`pipeline.sim.draw_scene` from
``--seeds`` (each its own random layout and sensor and surface parameters,
uniform in :data:`pipeline.sim.TRAINING_RANGES`), each at its own origin 200 m
apart so that they are one job. Both models are trained on all of them with
``urbanmodel train`` semantics (:func:`pipeline.model.train.train`): the colour
model with ``[mcrf] colour = true``, the geometry model without. The seeds are
the training split of ``benchmarks/README.md``'s protocol; the validation and
test seeds (201-203, 301-303, 401-403) must not be among them.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

HELD_OUT = set(range(200, 500))  # validation, test and outside-range seeds
SPACING = 200.0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[101, 102, 103, 104])
    ap.add_argument("--out", type=Path, default=ROOT / "pipeline" / "models")
    ap.add_argument("--workdir", type=Path, help="scans (default: a temporary folder)")
    ap.add_argument("--config", type=Path, help="base TOML config (default: the defaults)")
    ap.add_argument("--only", choices=("colour", "geometry"), help="train one model only")
    args = ap.parse_args(argv)
    clash = sorted(set(args.seeds) & HELD_OUT)
    if clash:
        print(f"error: seeds {clash} are held out for validation / test (200-499)")
        return 2

    from pipeline.config import JobConfig, load_config
    from pipeline.model.train import train
    from pipeline.sim import draw_scene, simulate_city_block, write_scans_las

    work = args.workdir or Path(tempfile.mkdtemp(prefix="train_packaged_"))
    files: list[Path] = []
    for i, seed in enumerate(args.seeds):
        folder = work / f"scene_{seed}"
        if not any(folder.glob("*.las")):
            cfg = draw_scene(seed, origin=(SPACING * i, 0.0, 0.0))
            print(f"scene {seed}: {cfg.n_points} points, {cfg.stations} stations")
            write_scans_las(simulate_city_block(cfg), folder)
        files += sorted(folder.glob("*.las"))
    base = load_config(args.config) if args.config else JobConfig()
    args.out.mkdir(parents=True, exist_ok=True)
    todo = [("colour", True, "default.npz"), ("geometry", False, "default_geometry.npz")]
    for name, colour, fname in todo:
        if args.only and args.only != name:
            continue
        t = time.perf_counter()
        cfg = base.replace(**{"mcrf.colour": colour, "recording.enabled": False})
        train(files, args.out / fname, cfg, work_dir=work / f"work_{name}")
        print(f"{fname}: trained in {time.perf_counter() - t:.0f} s")
    if args.workdir is None:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
