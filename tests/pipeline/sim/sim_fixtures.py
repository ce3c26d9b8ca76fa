"""Shared scans and truth checks of the simulator tests (tests/pipeline/sim/test_*.py).

The two scans are simulated once per process (``functools.cache``), so the test
modules that check them from different sides share the cost.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from pipeline.classes import CLASSES
from pipeline.sim import SyntheticScan, simulate_city_block

THESIS_CODES = {c.las_code for c in CLASSES}  # {5, 64, 6, 11, 2}
CODE = {c.name: c.las_code for c in CLASSES}
ARRAYS = (
    "xyz",
    "rgb",
    "intensity",
    "classification",
    "plane_id",
    "station",
    "scan",
    "row",
    "col",
    "range",
)


@functools.cache
def demo_scan() -> SyntheticScan:
    """200 k points, seed 0, no pedestrians (read-only: it is shared)."""
    return simulate_city_block(n_points=200_000, seed=0)


@functools.cache
def walkers_scan() -> SyntheticScan:
    """150 k points, seed 1, pedestrians on (two scans per station)."""
    return simulate_city_block(n_points=150_000, seed=1, pedestrians=True)


def ray_keys(s: SyntheticScan, mask: np.ndarray) -> np.ndarray:
    return s.row[mask].astype(np.int64) * s.grid_shape[1] + s.col[mask]


def greater_range(s: SyntheticScan, scan_a: int, scan_b: int) -> tuple[np.ndarray, int]:
    """Classes kept by the greater-range rule on rays returned in both scans."""
    a, b = s.scan == scan_a, s.scan == scan_b
    _, ia, ib = np.intersect1d(ray_keys(s, a), ray_keys(s, b), return_indices=True)
    ra, rb = s.range[a][ia], s.range[b][ib]
    keep = np.where(ra >= rb, s.classification[a][ia], s.classification[b][ib])
    return keep, len(ia)


def check_planes(s: SyntheticScan) -> None:
    sigma = s.config.range_noise
    assert [p.plane_id for p in s.planes] == list(range(len(s.planes)))
    counts = np.bincount(s.plane_id[s.plane_id >= 0], minlength=len(s.planes))
    for p in s.planes:
        assert math.isclose(float(np.linalg.norm(p.normal)), 1.0, rel_tol=1e-9)
        assert p.n_points == counts[p.plane_id]
        m = s.plane_id == p.plane_id
        if not m.any():
            continue
        res = np.abs(s.xyz[m] @ np.asarray(p.normal) + p.offset)
        assert res.max() <= 6 * sigma + 1e-6, (p.name, res.max())
        # Gaussian range noise: > 4 sigma is rare (p ~ 6e-5), allow a stray one on small planes
        assert np.sum(res > 4 * sigma) <= max(2, 0.005 * m.sum()), p.name
        assert np.all(s.classification[m] == p.classification) or p.name == "ground"
