"""workers.patch_support: the supports of the RANSAC searches (issue 19)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from workers.errors import ParameterError, ShapeError
from workers.patch_support import SupportParams, patch_support

SIGMA = 0.0063


def _ground(n: int, side: float, rough: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Points of a horizontal plane ``side`` metres square, noise 4 mm, plus a height
    field of plane waves (0.2-3 m) of RMS ``rough``; divisions of 0.3 m."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0, side, (n, 2))
    z = rng.normal(0, 0.004, n)
    if rough:
        lam = np.exp(rng.uniform(np.log(0.2), np.log(3.0), 16))
        ang = rng.uniform(0, 2 * np.pi, 16)
        k = (2 * np.pi / lam)[:, None] * np.c_[np.cos(ang), np.sin(ang)]
        z += rough * np.cos(xy @ k.T + rng.uniform(0, 2 * np.pi, 16)).sum(1) / np.sqrt(8)
    return np.c_[xy, z], (xy // 0.3).astype(np.int64)


def test_smooth_dense_ground_keeps_the_divisions() -> None:
    p, cell = _ground(60_000, 9.0, 0.0, 0)  # 30 x 30 divisions, ~67 points each
    s = patch_support(p, cell, np.full(len(p), 2), sigma=SIGMA)
    assert s.class_level == {2: 0}
    assert s.class_roughness[2] < SIGMA
    assert np.all(s.level == 0)
    assert s.n_supports == 900
    # smooth: the thesis's tolerance 1.5 sigma, or rough_factor x a roughness below sigma
    assert np.all(s.tau >= 1.5 * SIGMA - 1e-12)
    assert np.all(s.tau <= max(1.5 * SIGMA, 2.5 * s.class_roughness[2]) + 1e-12)
    assert np.all(s.tau < 1.6 * SIGMA)
    # every support is one division: its anchor is its points' division
    assert np.array_equal(s.anchor[s.group], cell)


def test_rough_ground_takes_larger_supports_and_its_own_tolerance() -> None:
    p, cell = _ground(60_000, 9.0, 0.03, 1)
    s = patch_support(p, cell, np.full(len(p), 2), sigma=SIGMA)
    assert s.class_level[2] >= 1
    assert s.n_supports < 900 / 3
    # the tolerance follows the measured roughness, not the sensor's 9.45 mm
    assert np.median(s.tau) > 3 * 1.5 * SIGMA
    # the thesis's settings: divisions and the sensor's tolerance, whatever the roughness
    t = patch_support(
        p, cell, np.full(len(p), 2), SupportParams(points=0, levels=0, rough_factor=0.0),
        sigma=SIGMA,
    )  # fmt: skip
    assert t.n_supports == 900 and np.allclose(t.tau, 1.5 * SIGMA)


def test_sparse_points_merge_until_a_support_holds_enough() -> None:
    p, cell = _ground(2_000, 30.0, 0.0, 2)  # 100 x 100 divisions, 0.2 points each
    s = patch_support(p, cell, np.full(len(p), 2), SupportParams(points=30, levels=6), sigma=SIGMA)
    assert s.count.sum() == len(p)
    assert np.all(s.count[s.level < 6] >= 30)
    assert np.median(s.count) >= 30
    assert s.level.min() >= 2  # 4 x 4 divisions hold 3 points on average


def test_classes_apart_and_unused_points() -> None:
    p, cell = _ground(20_000, 6.0, 0.0, 3)
    cls = np.where(p[:, 0] < 3.0, 2, 11)
    cls[::7] = -1
    s = patch_support(p, cell, cls, sigma=SIGMA)
    assert np.all(s.group[cls < 0] == -1)
    g = s.group[cls >= 0]
    assert np.all(s.class_of[g] == cls[cls >= 0])  # a support holds one class
    assert set(s.class_level) == {2, 11}
    assert np.isnan(s.point_tau()[cls < 0]).all()


def test_errors_name_the_argument() -> None:
    p, cell = _ground(100, 3.0, 0.0, 4)
    with pytest.raises(ShapeError, match="cell"):
        patch_support(p, cell[:, :1], np.zeros(100, int), sigma=SIGMA)
    with pytest.raises(ParameterError, match="sigma"):  # a parameter, not a shape
        patch_support(p, cell, np.zeros(100, int), sigma=0.0)
    with pytest.raises(ShapeError, match=">= 0"):
        patch_support(p, cell - 5, np.zeros(100, int), sigma=SIGMA)
    q = p.copy()
    q[3, 2] = np.nan
    with pytest.raises(ShapeError, match="non-finite"):
        patch_support(q, cell, np.zeros(100, int), sigma=SIGMA)


def test_empty_input() -> None:
    s = patch_support(np.zeros((0, 3)), np.zeros((0, 2), int), np.zeros(0, int), sigma=SIGMA)
    assert s.n_supports == 0 and s.group.shape == (0,)


@settings(max_examples=25, deadline=None)
@given(
    n=st.integers(1, 400),
    seed=st.integers(0, 2**16),
    points=st.integers(0, 50),
    levels=st.integers(0, 6),
)
def test_every_point_in_exactly_one_support_of_its_class(
    n: int, seed: int, points: int, levels: int
) -> None:
    rng = np.random.default_rng(seed)
    p = rng.uniform(0, 10, (n, 3))
    cell = (p[:, :2] // 0.5).astype(np.int64)
    cls = rng.integers(-1, 3, n)
    s = patch_support(p, cell, cls, SupportParams(points=points, levels=levels), sigma=SIGMA)
    use = cls >= 0
    assert np.all((s.group >= 0) == use)
    assert np.array_equal(np.bincount(s.group[use], minlength=s.n_supports), s.count)
    assert np.all(s.class_of[s.group[use]] == cls[use])
    # a support lies inside its quadtree cell, anchored at the cell's corner
    lv = s.level[s.group[use]]
    assert np.array_equal(cell[use] >> lv[:, None], s.anchor[s.group[use]] >> lv[:, None])
    assert np.all(s.tau >= 1.5 * SIGMA) and np.all(np.isfinite(s.tau))


@pytest.mark.parametrize(
    ("key", "value"), [("sigma", 0.0), ("sigma", float("nan")), ("tau_factor", 0.0)]
)
def test_bad_sigma_or_tau_factor_is_a_parameter_error(key, value):
    p, cell = _ground(200, 2.0, 0.0, 0)
    kw = {"sigma": SIGMA, key: value}
    with pytest.raises(ParameterError, match=rf"{key} must be a number > 0"):
        patch_support(p, cell, np.full(len(p), 2), **kw)
