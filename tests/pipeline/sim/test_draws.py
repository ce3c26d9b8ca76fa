"""Scenes drawn at random (``pipeline.sim.draws``) and the rough grass they may hold."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.errors import ConfigError
from pipeline.sim import (
    OUTSIDE_RANGES,
    TRAINING_RANGES,
    SceneConfig,
    draw_scene,
    simulate_city_block,
)

FIELDS = {f.name for f in dataclasses.fields(SceneConfig)}


def test_ranges_name_scene_parameters_and_are_ordered():
    for table in (TRAINING_RANGES, OUTSIDE_RANGES):
        assert set(table) <= FIELDS
        assert all(lo <= hi for lo, hi in table.values())
    assert set(OUTSIDE_RANGES) == set(TRAINING_RANGES)


def test_outside_ranges_miss_the_training_ranges():
    for key, (lo, hi) in OUTSIDE_RANGES.items():
        tlo, thi = TRAINING_RANGES[key]
        assert hi < tlo or lo > thi, (key, (lo, hi), (tlo, thi))


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**40))
def test_a_draw_is_a_valid_random_layout_within_its_ranges(seed):
    for table in (TRAINING_RANGES, OUTSIDE_RANGES):
        cfg = draw_scene(seed, ranges=table)
        assert cfg.layout == "random" and cfg.layout_seed == seed and cfg.seed == seed
        for key, (lo, hi) in table.items():
            assert lo <= getattr(cfg, key) <= hi, key
        assert isinstance(cfg.n_points, int) and isinstance(cfg.stations, int)
        assert draw_scene(seed, ranges=table) == cfg  # the same seed, the same scene


def test_draws_differ_between_seeds_and_take_fixed_values_and_origin():
    a, b = draw_scene(1), draw_scene(2)
    assert a != b and a.range_noise != b.range_noise
    c = draw_scene(1, n_points=5_000, origin=(10.0, 0.0, 0.0))
    assert c.n_points == 5_000 and c.origin == (10.0, 0.0, 0.0)
    assert c.range_noise == a.range_noise  # fixing one field does not move the others
    # an empty table is the random layout at the defaults
    d = draw_scene(7, ranges={})
    assert d == SceneConfig(layout="random", layout_seed=7, seed=7)


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"seed": -1}, r"seed = -1 is invalid; valid: an integer >= 0"),
        ({"seed": 1.5}, r"seed = 1.5 is invalid"),
        ({"seed": 1, "ranges": {"nope": (0, 1)}}, r"range for 'nope' is not a scene parameter"),
        ({"seed": 1, "ranges": {"range_noise": (0.2, 0.1)}}, r"valid: low <= high"),
        ({"seed": 1, "range_noise": 5.0}, r"\[scene\] range_noise = 5.0 is out of range"),
    ],
)
def test_bad_draws_are_config_errors(kw, match):
    with pytest.raises(ConfigError, match=match):
        draw_scene(**kw)


# ----------------------------------------------------------------- rough grass
@pytest.fixture(scope="module")
def flat_and_rough():
    kw = {"n_points": 60_000, "layout": "random", "layout_seed": 4, "seed": 4}
    flat = simulate_city_block(SceneConfig(**kw))
    rough = simulate_city_block(SceneConfig(**kw, grass_roughness=0.03))
    return flat, rough


def test_rough_grass_moves_only_grass_points_by_its_rms(flat_and_rough):
    flat, rough = flat_and_rough
    assert flat.xyz.shape == rough.xyz.shape  # the same rays hit the same surfaces
    np.testing.assert_array_equal(flat.classification, rough.classification)
    np.testing.assert_array_equal(flat.plane_id, rough.plane_id)  # grass stays on the ground
    grass = flat.classification == 2
    assert grass.sum() > 1000
    np.testing.assert_array_equal(flat.xyz[~grass], rough.xyz[~grass])  # pathway stays smooth
    d = rough.xyz[grass] - flat.xyz[grass]
    np.testing.assert_array_equal(d[:, :2], 0.0)  # moved vertically
    assert 0.025 < d[:, 2].std() < 0.035  # RMS 3 cm
    # the recorded range is that of the moved point
    o = rough.station_positions[rough.station[grass]]
    np.testing.assert_allclose(
        rough.range[grass], np.linalg.norm(rough.xyz[grass] - o, axis=1), rtol=1e-5
    )


def test_rough_grass_is_a_surface_not_noise(flat_and_rough):
    """70 % of the variance is a fixed field: grass points a few cm apart move together."""
    from scipy.spatial import cKDTree

    from pipeline.sim.scene import Scene

    flat, rough = flat_and_rough
    grass = np.flatnonzero(flat.classification == 2)
    dz = rough.xyz[grass, 2] - flat.xyz[grass, 2]
    d, j = cKDTree(flat.xyz[grass, :2]).query(flat.xyz[grass, :2], k=2)
    close = d[:, 1] < 0.2
    assert close.sum() > 1000
    r = np.corrcoef(dz[close], dz[j[close, 1]])[0, 1]
    # 0.7 of the variance is shared at 0 m, less at 0.2 m (measured 0.41); the
    # per-return part alone would give 0
    assert 0.25 < r < 0.7, r
    # another scan seed of the same layout sees the same field; another layout another
    base = {"layout": "random", "layout_seed": 4, "grass_roughness": 0.03}
    f4 = Scene(SceneConfig(**base, seed=4)).grass
    f9 = Scene(SceneConfig(**base, seed=9)).grass
    f5 = Scene(SceneConfig(**{**base, "layout_seed": 5}, seed=4)).grass
    assert f4 is not None and f9 is not None and f5 is not None
    np.testing.assert_array_equal(f4.k, f9.k)
    assert not np.array_equal(f4.k, f5.k)
    assert Scene(SceneConfig(layout="random", layout_seed=4)).grass is None  # flat by default
