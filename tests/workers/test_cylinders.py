"""Vertical-cylinder fits of k-NN regions (``workers.cylinders``)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from workers.cylinders import LOG_R_MAX, LOG_R_MIN, cylinder_features
from workers.errors import ShapeError
from workers.features import context_features
from workers.neighbours import Neighbourhoods


def _regions(*sizes: int) -> Neighbourhoods:
    ip = np.r_[0, np.cumsum(sizes)].astype(np.int64)
    return Neighbourhoods(ip, np.arange(ip[-1], dtype=np.int64), np.zeros(len(sizes)))


def _arc(rng, r, n, span=np.pi, centre=(0.0, 0.0), noise=0.002):
    t = rng.uniform(0.0, span, n)
    return np.c_[
        centre[0] + r * np.cos(t), centre[1] + r * np.sin(t), rng.uniform(0, 2, n)
    ] + rng.normal(0, noise, (n, 3))


def test_trunk_wall_and_crown_are_told_apart(rng):
    trunk = _arc(rng, 0.25, 40, centre=(500.0, -300.0))  # far from the origin: centred
    wall = np.c_[rng.uniform(0, 1.5, 40), rng.normal(0, 0.003, 40), rng.uniform(0, 2, 40)]
    crown = rng.normal(0, 0.6, (40, 3))
    f = cylinder_features(np.r_[trunk, wall, crown], _regions(40, 40, 40))
    assert f.shape == (3, 3) and np.isfinite(f).all()
    assert f[0, 0] == pytest.approx(np.log(0.25), abs=0.05)  # the trunk's radius
    assert f[0, 1] < 0.05 and 0.4 <= f[0, 2] <= 0.7  # on the arc, half the circle seen
    assert f[1, 0] > np.log(10.0)  # a wall's strip is a huge circle (or a line)
    assert f[1, 1] < 0.05 and f[1, 2] <= 0.2
    assert f[2, 1] > 0.3  # a cloud fits no circle


def test_exact_circle_and_exact_line():
    t = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    circle = np.c_[2 + 0.5 * np.cos(t), 0.5 * np.sin(t), t]
    line = np.c_[np.linspace(0, 3, 24), np.linspace(0, 3, 24), np.zeros(24)]
    f = cylinder_features(np.r_[circle, line], _regions(24, 24))
    assert f[0] == pytest.approx([np.log(0.5), 0.0, 1.0], abs=1e-9)
    assert f[1, 0] == LOG_R_MAX and f[1, 1] == pytest.approx(0.0, abs=1e-9) and f[1, 2] == 0.0


def test_small_degenerate_and_empty_regions():
    p = np.array([[0.0, 0, 0], [1, 0, 0], [1, 0, 0], [1, 0, 0], [5, 5, 5]])
    f = cylinder_features(p, _regions(2, 3))  # 2 points; 3 points on a line in plan
    np.testing.assert_array_equal(f[:, 0], LOG_R_MAX)
    np.testing.assert_array_equal(f[:, 1:], 0.0)
    empty = cylinder_features(
        p, Neighbourhoods(np.zeros(1, np.int64), np.zeros(0, np.int64), np.zeros(0))
    )
    assert empty.shape == (0, 3)
    with pytest.raises(ShapeError, match=r"xyz must have shape \(n, 3\)"):
        cylinder_features(np.zeros((3, 2)), _regions(3))


@settings(max_examples=40, deadline=None)
@given(
    r=st.floats(0.05, 5.0),
    shift=st.tuples(st.floats(-1e4, 1e4), st.floats(-1e4, 1e4)),
    seed=st.integers(0, 2**32 - 1),
)
def test_radius_is_found_and_invariant_to_translation(r, shift, seed):
    rng = np.random.default_rng(seed)
    pts = _arc(rng, r, 30, span=np.pi, noise=0.0)
    f0 = cylinder_features(pts, _regions(30))
    moved = pts + np.r_[shift, 0.0]
    f1 = cylinder_features(moved, _regions(30))
    assert f0[0, 0] == pytest.approx(np.log(r), abs=1e-4)
    np.testing.assert_allclose(f1, f0, atol=1e-3)
    assert LOG_R_MIN <= f0[0, 0] <= LOG_R_MAX and 0 <= f0[0, 2] <= 1


def test_context_features_name_and_fill_the_cylinder_columns(rng):
    p = np.r_[_arc(rng, 0.3, 200, span=2 * np.pi), rng.normal(0, 1, (200, 3)) + 10]
    x, names = context_features(p, np.arange(400), scales=(), cells=(), cylinder_scales=(10, 30))
    assert names == [f"{n}_k{k}" for k in (10, 30) for n in ("cyl_logr", "cyl_res", "cyl_arc")]
    assert x.shape == (400, 6) and np.isfinite(x).all()
    assert np.median(x[:200, 3]) == pytest.approx(np.log(0.3), abs=0.1)  # k = 30 on the trunk
    assert np.median(x[200:, 4]) > np.median(x[:200, 4])  # the cloud's residual is larger
