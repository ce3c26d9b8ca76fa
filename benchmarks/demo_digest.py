"""Digest of a job's outputs, to show a refactor leaves the results unchanged.

Prints one SHA-256 per output: every dimension of ``points.laz`` / ``points.las``
(the arrays, not the file bytes, which carry a creation date), ``planes.json``,
``patches.json`` and the figures of ``report.json`` (timings, memory, paths
and versions left out). Two runs of the same config and seed must print the
same lines; ``--compare`` does the check.

    python benchmarks/demo_digest.py OUT_DIR [--compare OTHER_OUT_DIR]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path
from typing import Any

import laspy
import numpy as np

_VOLATILE = {"timings", "throughput_points_per_s", "peak_memory_mb", "versions", "inputs"}
_VOLATILE_KEYS = {"seconds", "seconds_this_run", "seconds_per_sweep", "path", "reused"}


def _strip(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _strip(v) for k, v in obj.items() if k not in _VOLATILE_KEYS}
    if isinstance(obj, list):
        return [_strip(v) for v in obj]
    return obj


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()[:16]


def digest(out: Path) -> dict[str, str]:
    """``{name: sha}`` of the outputs of the job in ``out``."""
    res: dict[str, str] = {}
    pts = out / "points.laz"
    if not pts.exists():
        pts = out / "points.las"
    las = laspy.read(pts)
    for dim in las.point_format.dimension_names:
        res[f"{pts.name}:{dim}"] = _sha(np.ascontiguousarray(las[dim]).tobytes())
    for name in ("planes.json", "patches.json"):
        p = out / name
        if p.exists():
            res[name] = _sha(p.read_bytes())
    report = json.loads((out / "report.json").read_text())
    for key, value in report.items():
        if key in _VOLATILE:
            continue
        res[f"report.json:{key}"] = _sha(json.dumps(_strip(value), sort_keys=True).encode())
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--compare", type=Path, default=None)
    a = ap.parse_args(argv)
    d = digest(a.out)
    if a.compare is None:
        for k, v in d.items():
            print(f"{v}  {k}")
        return 0
    o = digest(a.compare)
    bad = sorted(k for k in d.keys() | o.keys() if d.get(k) != o.get(k))
    for k in sorted(d.keys() | o.keys()):
        mark = "DIFF" if k in bad else "same"
        print(f"{mark}  {d.get(k, '-')}  {o.get(k, '-')}  {k}")
    print(f"{len(bad)} of {len(d.keys() | o.keys())} outputs differ")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
