"""Tests of the primitive shapes and their ray intersections (pipeline.sim.geometry)."""

from __future__ import annotations

import math

import numpy as np

from pipeline.sim import geometry as geo


def _rays(az_deg: np.ndarray, el_deg: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit directions (rows = elevations, cols = azimuths)."""
    el, az = np.radians(el_deg)[:, None], np.radians(az_deg)[None, :]
    dx, dy = np.cos(el) * np.cos(az), np.cos(el) * np.sin(az)
    return dx, dy, np.broadcast_to(np.sin(el), dx.shape)


def test_ground_hits_the_sloped_plane_inside_the_square() -> None:
    g = geo.Ground((0.01, -0.005), 60.0, surface=3)
    o = np.array([0.0, 0.0, 1.7])
    dx, dy, dz = _rays(np.array([0.0, 45.0, 200.0]), np.array([-10.0, -0.5, 5.0]))
    t, s = g.intersect(o, dx, dy, dz, None)
    assert s == 3
    hit = np.isfinite(t)
    p = o[:, None] + t[hit] * np.stack([dx[hit], dy[hit], dz[hit]])
    np.testing.assert_allclose(p[2], 0.01 * p[0] - 0.005 * p[1], atol=1e-12)
    assert np.all(np.abs(p[:2]) <= 60.0)
    assert not hit[2].any()  # upward rays miss
    assert hit[0].all() and not hit[1].any()  # shallow rays leave the square first


def test_cylinder_distance_and_caps() -> None:
    c = geo.Cylinder(10.0, 0.0, 0.5, 0.0, 3.0, surface=7)
    o = np.array([0.0, 0.0, 1.0])
    dx, dy, dz = _rays(np.array([0.0, 90.0]), np.array([0.0, 30.0]))
    t, s = c.intersect(o, dx, dy, dz, None)
    assert s == 7
    assert math.isclose(t[0, 0], 9.5, rel_tol=1e-12)  # straight at the side
    assert np.isinf(t[:, 1]).all()  # looking away
    assert np.isinf(t[1, 0])  # passes over the top (z = 1 + 9.5 tan 30 > 3)


def test_board_surface_depends_on_the_side_seen() -> None:
    b = geo.Board((5.0, 0.0, 1.0), math.pi, 0.5, 0.5, front=1, back=2)  # faces -x
    dx, dy, dz = _rays(np.array([0.0]), np.array([0.0]))
    t, s = b.intersect(np.array([0.0, 0.0, 1.0]), dx, dy, dz, None)
    assert s == 1 and math.isclose(t[0, 0], 5.0)
    t, s = b.intersect(np.array([10.0, 0.0, 1.0]), -dx, -dy, dz, None)
    assert s == 2 and math.isclose(t[0, 0], 5.0)


def _box() -> np.ndarray:
    return np.array([[-2.0, -2.0], [2.0, -2.0], [2.0, 2.0], [-2.0, 2.0]])


def test_prism_entry_face_and_window_recess() -> None:
    p = geo.Prism(_box() + [10.0, 0.0], 0.0, 9.0, [10, 11, 12, 13], 14)
    o = np.array([0.0, 0.0, 1.0])
    dx, dy, dz = _rays(np.array([0.0, 180.0]), np.array([0.0]))
    t, s = p.intersect(o, dx, dy, dz, None)
    assert math.isclose(t[0, 0], 8.0) and s[0, 0] == 13  # face 3 runs (8,2) -> (8,-2)
    assert np.isinf(t[0, 1])
    # windows at u in [0.75, 1.75] and [2.25, 3.25] (u = 2 - y on face 3), z in [0.5, 1.5]: a
    # ray through one reaches the pane 0.2 m behind, a ray between two hits the wall
    w = geo.Windows(sill=0.5, floor=3.0, height=1.0, pitch=1.5, width=1.0, margin=0.5)
    u0, n_cols, n_rows = geo.window_grid(4.0, 9.0, w)
    assert n_cols == 2 and n_rows == 3 and math.isclose(u0, 0.75)
    p.windows[3] = w
    p.inner = geo.Prism(
        _box() + [10.0, 0.0],
        0.0,
        9.0,
        [geo.ABSORB, geo.ABSORB, geo.ABSORB, 23],
        geo.ABSORB,
        inset=0.2,
    )
    dx, dy, dz = _rays(np.degrees(np.arctan2([0.75, 0.0], 8.0)), np.array([0.0]))
    t, s = p.intersect(o, dx, dy, dz, None)
    assert s[0, 0] == 23 and math.isclose(t[0, 0] * dx[0, 0], 8.2)  # through the pane hole
    assert s[0, 1] == 13 and math.isclose(t[0, 1], 8.0)  # the wall between two windows


def test_crown_scatters_inside_with_counter_based_numbers() -> None:
    crown = geo.Crown((10.0, 0.0, 2.0), (2.0, 2.0, 3.0), 1.0, surface=5)
    crown.salt = geo.salt_of(0, 7)
    az = np.linspace(-5.0, 5.0, 40)
    dx, dy, dz = _rays(az, np.linspace(-4.0, 4.0, 30))
    o = np.array([0.0, 0.0, 2.0])
    block = geo.RayBlock(np.arange(30), np.arange(40), 40, geo.salt_of(1, 1, 0, 0))
    t, s = crown.intersect(o, dx, dy, dz, block)
    hit = np.isfinite(t)
    assert s == 5 and 0.2 < hit.mean() < 1.0
    p = o[:, None] + t[hit] * np.stack([dx[hit], dy[hit], dz[hit]])
    q = (p.T - [10.0, 0.0, 2.0]) / [2.0, 2.0, 3.0]
    assert np.all(np.linalg.norm(q, axis=1) <= 1.0 + 1e-9)  # inside the crown
    # the same ray gets the same number whatever block it is cast in
    half = geo.RayBlock(np.arange(15, 30), np.arange(40), 40, geo.salt_of(1, 1, 0, 0))
    t2, _ = crown.intersect(o, dx[15:], dy[15:], dz[15:], half)
    np.testing.assert_array_equal(t2, t[15:])
