"""Scene parameters drawn at random: many different scans to train a model that travels.

A model trained on one block at one sensor setting learns that block's point
density, noise and vegetation (issue 18: the packaged model gave OA 0.835 on
another simulator's scan, rough grass taken for vegetation). :func:`draw_scene`
draws a :class:`~pipeline.sim.config.SceneConfig` of the random layout (its own
streets, buildings, trees and signs from ``layout_seed``, the ranges of
:mod:`pipeline.sim.layout`: trunk radius 0.15-0.4 m, crown semi-axes 2-4 m by
2.5-4.5 m, boxes 5-24 m high with six facade materials, the polygonal building)
and the sensor and surface parameters below, each uniform in its range.

:data:`TRAINING_RANGES` are the packaged models' (``README.md``, "the packaged
models"); :data:`OUTSIDE_RANGES` are the held-out draws outside them, on which
the packaged models are scored (``benchmarks/bench_generalise.py --outside``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np

from pipeline.errors import ConfigError
from pipeline.sim.config import SceneConfig

__all__ = ["OUTSIDE_RANGES", "TRAINING_RANGES", "draw_scene"]

# (low, high): uniform; integers for the integer fields
TRAINING_RANGES: Mapping[str, tuple[float, float]] = {
    "n_points": (150_000, 400_000),  # the block is 120 m across: density follows
    "stations": (2, 6),
    "range_noise": (0.002, 0.025),  # metres
    "station_height": (1.4, 2.4),  # metres
    "elevation_min": (-50.0, -30.0),  # degrees
    "elevation_max": (40.0, 70.0),  # degrees
    "crown_density": (0.4, 3.0),  # per metre
    "window_depth": (0.05, 0.4),  # metres
    "grass_roughness": (0.01, 0.04),  # metres RMS (a flat lawn is road to geometry)
    "colour_noise": (0.01, 0.08),  # fraction of full scale
}

# held out: each parameter past the training range (the other side where one exists)
OUTSIDE_RANGES: Mapping[str, tuple[float, float]] = {
    "n_points": (60_000, 120_000),  # sparser than any training scan
    "stations": (1, 1),  # one station: the far sides unseen
    "range_noise": (0.03, 0.04),
    "station_height": (2.5, 3.0),
    "elevation_min": (-60.0, -52.0),
    "elevation_max": (72.0, 80.0),
    "crown_density": (3.5, 6.0),
    "window_depth": (0.45, 0.6),
    "grass_roughness": (0.05, 0.07),
    "colour_noise": (0.09, 0.12),
}

_INTEGER = {"n_points", "stations"}


def draw_scene(
    seed: int,
    *,
    ranges: Mapping[str, tuple[float, float]] = TRAINING_RANGES,
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0),
    **fixed: Any,
) -> SceneConfig:
    """A random-layout scene whose parameters are drawn from ``ranges``.

    Parameters
    ----------
    seed : int, >= 0
        Seeds the draws, the layout (``layout_seed``) and the scan (``seed``).
    ranges : mapping of SceneConfig field -> (low, high)
        Uniform ranges (integers for ``n_points`` and ``stations``, both ends
        included); default :data:`TRAINING_RANGES`.
    origin : (3,) floats, metres
        The scene's output origin (several scenes in one job need their own).
    **fixed
        SceneConfig fields set instead of drawn.

    Returns
    -------
    SceneConfig
        Same seed and ranges, same config.
    """
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ConfigError(f"draw_scene: seed = {seed!r} is invalid; valid: an integer >= 0")
    fields = {f.name for f in dataclasses.fields(SceneConfig)}
    for key, rng_ in ranges.items():
        if key not in fields:
            raise ConfigError(
                f"draw_scene: range for {key!r} is not a scene parameter; valid: "
                f"{', '.join(sorted(fields))}"
            )
        lo, hi = rng_
        if not lo <= hi:
            raise ConfigError(f"draw_scene: range {key} = {rng_!r} is invalid; valid: low <= high")
    rng = np.random.default_rng([int(seed), 18])
    values: dict[str, Any] = {}
    for key in sorted(ranges):  # a fixed order: the same draws whatever the mapping's order
        lo, hi = ranges[key]
        values[key] = (
            int(rng.integers(int(lo), int(hi) + 1))
            if key in _INTEGER
            else float(rng.uniform(lo, hi))
        )
    values.update(fixed)
    return SceneConfig.from_dict(
        {
            **SceneConfig().to_dict(),
            **values,
            "layout": "random",
            "layout_seed": int(seed),
            "seed": int(seed),
            "origin": tuple(float(v) for v in origin),
        }
    )
