"""workers.occlusion_scans: moving objects out of repeated scans (thesis 2.2)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.sim import SceneConfig, simulate_city_block
from workers.errors import ParameterError, ShapeError
from workers.occlusion_scans import (
    ScanOcclusionParams,
    estimate_angular_step,
    moving_points,
    scan_grid,
)

STEP = 0.5  # degrees


def _rays(step: float = STEP, el=(-20.0, 20.0), az=(-40.0, 40.0)) -> np.ndarray:
    """Unit directions of a regular angular grid (degrees), (m, 3)."""
    e = np.radians(np.arange(el[0], el[1] + 1e-9, step))
    a = np.radians(np.arange(az[0], az[1] + 1e-9, step))
    E, A = np.meshgrid(e, a, indexing="ij")
    return np.c_[
        (np.cos(E) * np.cos(A)).ravel(), (np.cos(E) * np.sin(A)).ravel(), np.sin(E).ravel()
    ]


def _wall_scan(o, d: np.ndarray, x_wall: float = 10.0, rng=None, noise: float = 0.0):
    """Points where the rays ``d`` from ``o`` meet the wall x = x_wall."""
    t = (x_wall - o[0]) / d[:, 0]
    if rng is not None and noise:
        t = t + rng.normal(0, noise, t.size)
    return o + t[:, None] * d


def _person(o, d: np.ndarray, centre, radius: float = 0.3, height=(-1.0, 0.5)):
    """Index of the rays that meet a box-like person around ``centre`` (x, y) and the
    points there (the rays stop at x = centre x)."""
    t = (centre[0] - o[0]) / d[:, 0]
    p = o + t[:, None] * d
    m = (np.abs(p[:, 1] - centre[1]) < radius) & (p[:, 2] > height[0]) & (p[:, 2] < height[1])
    return m, p


ORIGIN = np.zeros(3)


def _two_scans(person_at=(5.0, 0.0)):
    d = _rays()
    s0 = _wall_scan(ORIGIN, d)
    s1 = _wall_scan(ORIGIN, d)
    m, p = _person(ORIGIN, d, person_at)
    s0[m] = p[m]  # scan 0 sees a person 5 m away, scan 1 the wall behind
    xyz = np.r_[s0, s1]
    scan = np.repeat([0, 1], len(d))
    truth = np.r_[m, np.zeros(len(d), bool)]
    return xyz, scan, truth


# ---------------------------------------------------------------- parameters
def test_params_round_trip_and_range_errors() -> None:
    p = ScanOcclusionParams(angular_step=(0.1, 0.2), window=2, other_stations=False)
    assert ScanOcclusionParams.from_dict(p.to_dict()) == p
    assert p.angular_step == (0.1, 0.2)
    with pytest.raises(ParameterError, match=r"tolerance = -1.*valid"):
        ScanOcclusionParams(tolerance=-1)
    with pytest.raises(ParameterError, match="window"):
        ScanOcclusionParams(window=11)
    with pytest.raises(ParameterError, match="no_return"):
        ScanOcclusionParams(no_return="maybe")
    with pytest.raises(ParameterError, match="angular_step"):
        ScanOcclusionParams(angular_step=(0.1,))


# ---------------------------------------------------------------- the step
def test_step_estimate_recovers_a_regular_grid() -> None:
    d = _rays(0.3, az=(-60, 60))
    o = np.array([1.0, -2.0, 1.5])
    d_el, d_az = estimate_angular_step(_wall_scan(o, d, 20.0), o)
    assert d_el == pytest.approx(0.3, rel=1e-3)
    assert d_az == pytest.approx(0.3, rel=1e-3)


@settings(max_examples=15, deadline=None)
@given(
    st.floats(0.05, 1.0),
    st.floats(1.0, 2.0),
    st.integers(0, 10_000),
)
def test_step_estimate_any_grid_with_gaps(step: float, ratio: float, seed: int) -> None:
    """Steps along each axis (azimuth = ratio x elevation), 20 % of the rays lost."""
    rng = np.random.default_rng(seed)
    e = np.radians(np.arange(-15.0, 15.0, step))
    a = np.radians(np.arange(-30.0, 30.0, step * ratio))
    E, A = np.meshgrid(e, a, indexing="ij")
    d = np.c_[(np.cos(E) * np.cos(A)).ravel(), (np.cos(E) * np.sin(A)).ravel(), np.sin(E).ravel()]
    d = d[rng.random(len(d)) > 0.2]
    r = rng.uniform(5, 50, len(d))
    d_el, d_az = estimate_angular_step(r[:, None] * d, np.zeros(3), sample=20_000)
    assert d_el == pytest.approx(step, rel=1e-3)
    assert d_az == pytest.approx(step * ratio, rel=1e-3)


def test_step_estimate_errors_name_the_problem() -> None:
    with pytest.raises(ShapeError, match="at least 10"):
        estimate_angular_step(np.ones((3, 3)), np.zeros(3))
    with pytest.raises(ShapeError, match=r"\(n, 3\)"):
        estimate_angular_step(np.ones((30, 2)), np.zeros(3))
    line = _wall_scan(ORIGIN, _rays(el=(0, 0)))  # one scan line
    with pytest.raises(ShapeError, match="angular_step"):
        estimate_angular_step(line, ORIGIN)
    with pytest.raises(ParameterError, match="sample = 5"):
        estimate_angular_step(np.ones((30, 3)), np.zeros(3), sample=5)


def test_grid_is_cyclic_for_a_full_turn_and_the_rays_are_cell_centres() -> None:
    d = _rays(1.0, az=(-180.0, 179.0))
    xyz = 10.0 * d + np.array([3.0, 4.0, 0.0])
    g = scan_grid([xyz], np.array([3.0, 4.0, 0.0]))
    assert g.cyclic and g.n_cols == 360
    cell, r, valid = g.cells(xyz)
    assert valid.all() and np.unique(cell).size == len(xyz)  # one ray per cell
    np.testing.assert_allclose(r, 10.0, rtol=1e-6)


# ---------------------------------------------------------------- tiny inputs
def test_the_person_nearer_than_the_wall_is_moving_and_nothing_else() -> None:
    xyz, scan, truth = _two_scans()
    assert truth.sum() > 20
    st_xyz = np.zeros((2, 3))
    for window in (0, 1, 2):
        mv = moving_points(
            xyz, scan, st_xyz, np.array([0, 0]), params=ScanOcclusionParams(window=window)
        )
        assert np.array_equal(mv, truth), window


def test_a_person_against_the_sky_is_moving_unless_no_return_is_unknown() -> None:
    d = _rays()
    s1 = _wall_scan(ORIGIN, d)
    m, p = _person(ORIGIN, d, (5.0, 0.0))
    s0 = s1.copy()
    s0[m] = p[m]  # scan 0: the person in front of the wall
    xyz = np.r_[s0, s1[~m]]  # scan 1: nothing returned behind the person (sky)
    scan = np.repeat([0, 1], [len(s0), (~m).sum()])
    p_free = ScanOcclusionParams(angular_step=(STEP, STEP))
    mv = moving_points(xyz, scan, np.zeros((2, 3)), np.array([0, 0]), params=p_free)
    assert np.array_equal(mv, np.r_[m, np.zeros((~m).sum(), bool)])
    p_unk = ScanOcclusionParams(angular_step=(STEP, STEP), no_return="unknown")
    mv = moving_points(xyz, scan, np.zeros((2, 3)), np.array([0, 0]), params=p_unk)
    assert not mv.any()


def test_noise_within_the_tolerance_and_grazing_ground_are_static() -> None:
    """Two noisy scans of a wall and of the ground seen at grazing angles."""
    rng = np.random.default_rng(3)
    o = np.array([0.0, 0.0, 1.7])
    d = _rays(0.2, el=(-30, -2), az=(-30, 30))
    t = 1.7 / -d[:, 2]  # the ground z = 0, out to 49 m
    scans = [o + (t + rng.normal(0, 0.01, t.size))[:, None] * d for _ in range(2)]
    xyz = np.concatenate(scans)
    scan = np.repeat([0, 1], len(d))
    mv = moving_points(xyz, scan, np.tile(o, (2, 1)), np.array([0, 0]))
    assert not mv.any()
    # the thesis's single-ray rule without a tolerance flags about half of them
    bare = ScanOcclusionParams(tolerance=0, tolerance_per_metre=0, window=0, proximity=0)
    assert moving_points(xyz, scan, np.tile(o, (2, 1)), np.array([0, 0]), params=bare).mean() > 0.3


def test_another_station_carves_free_space_and_a_static_object_stays() -> None:
    """Station A (two scans) sees a person only at time 0, in front of the wall at
    x = 10; station B (one scan, at another time) looks along the same wall from
    the side: its rays pass where the person was. A pillar that only A sees stays."""
    d = _rays()
    a0 = _wall_scan(ORIGIN, d)
    m, p = _person(ORIGIN, d, (6.0, 1.0))
    a0[m] = p[m]
    pillar, pp = _person(ORIGIN, d, (7.0, -2.0), radius=0.2)
    a0[pillar] = pp[pillar]
    a1 = a0.copy()
    a1[m] = _wall_scan(ORIGIN, d)[m]  # at time 1 the person has gone; the pillar stays
    ob = np.array([4.0, 6.0, 0.0])  # station B sees the person's place, not the pillar's
    db = _rays(el=(-20, 20), az=(-135, -45))
    db = db[db[:, 0] > 1e-6]
    tb = (10.0 - ob[0]) / db[:, 0]  # the wall
    tp = (7.0 - ob[0]) / db[:, 0]  # the pillar's plane x = 7
    hp = ob + tp[:, None] * db
    on_pillar = (np.abs(hp[:, 1] + 2.0) < 0.2) & (hp[:, 2] > -1.0) & (hp[:, 2] < 0.5)
    tb = np.where(on_pillar, tp, tb)  # B's rays stop on the pillar where they meet it
    b = ob + tb[:, None] * db
    b = b[np.abs(b[:, 1]) < 40]
    assert on_pillar.sum() > 5
    xyz = np.r_[a0, a1, b]
    scan = np.repeat([0, 1, 2], [len(a0), len(a1), len(b)])
    stations = np.array([ORIGIN, ORIGIN, ob])
    ids = np.array([0, 0, 1])
    truth = np.r_[m, np.zeros(len(a1) + len(b), bool)]
    mv = moving_points(xyz, scan, stations, ids)
    assert np.array_equal(mv, truth)
    # a person seen in both scans of A (standing still at A's times) is left by the
    # thesis's rule, and carved by B, which saw the space empty
    both = np.r_[a0, a0, b]
    mv_same = moving_points(
        both, scan, stations, ids, params=ScanOcclusionParams(other_stations=False)
    )
    assert not mv_same.any()
    mv_all = moving_points(both, scan, stations, ids)
    assert np.array_equal(mv_all, np.r_[m, m, np.zeros(len(b), bool)])


# ---------------------------------------------------------------- properties
@settings(max_examples=12, deadline=None)
@given(st.integers(0, 10_000), st.sampled_from([1000, 1500, 100_000]))
def test_mask_follows_the_points_and_not_the_chunking(seed: int, chunk: int) -> None:
    xyz, scan, truth = _two_scans()
    perm = np.random.default_rng(seed).permutation(len(xyz))
    p = ScanOcclusionParams(chunk_points=chunk, angular_step=(STEP, STEP))
    mv = moving_points(xyz[perm], scan[perm], np.zeros((2, 3)), np.array([0, 0]), params=p)
    assert np.array_equal(mv, truth[perm])


@settings(max_examples=10, deadline=None)
@given(st.floats(-1e5, 1e5), st.floats(-1e5, 1e5), st.floats(0.05, 3.0))
def test_translation_and_range_of_the_person(x0: float, y0: float, gap: float) -> None:
    """The result does not move with the frame; a person at least the tolerance in
    front of the wall is caught."""
    d = _rays()
    s0 = _wall_scan(ORIGIN, d)
    s1 = s0.copy()
    x_p = 10.0 - (0.15 + 0.02 * 10 + gap)  # beyond tolerance + proximity of the wall
    m, p = _person(ORIGIN, d, (x_p, 0.0))
    s0[m] = p[m]
    off = np.array([x0, y0, 7.0])
    mv = moving_points(
        np.r_[s0, s1] + off, np.repeat([0, 1], len(d)), np.tile(off, (2, 1)), np.array([3, 3])
    )
    assert mv[: len(d)][m].all()
    assert mv.sum() == m.sum()


# ---------------------------------------------------------------- errors
def test_bad_inputs_raise_errors_that_say_what_is_valid() -> None:
    xyz, scan, _ = _two_scans()
    st2, ids = np.zeros((2, 3)), np.array([0, 0])
    with pytest.raises(ShapeError, match=r"xyz must have shape \(n, 3\)"):
        moving_points(xyz[:, :2], scan, st2, ids)
    with pytest.raises(ShapeError, match="scan_id"):
        moving_points(xyz, scan[:-1], st2, ids)
    with pytest.raises(ShapeError, match=r"scan_id holds 0..1; valid: 0..0"):
        moving_points(xyz, scan, st2[:1], ids[:1])
    with pytest.raises(ShapeError, match="station_id_per_scan"):
        moving_points(xyz, scan, st2, np.array([0]))
    with pytest.raises(ShapeError, match="different positions"):
        moving_points(xyz, scan, np.array([[0, 0, 0], [1, 0, 0.0]]), ids)
    bad = xyz.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ShapeError, match="finite"):
        moving_points(bad, scan, st2, ids)
    # one scan alone: nothing to compare with
    assert not moving_points(xyz, np.zeros(len(xyz), int), st2[:1], ids[:1]).any()


# ---------------------------------------------------------------- the simulator
SIM_CASES = [
    dict(scans_per_station=2, stations=2),
    dict(scans_per_station=3, stations=2),
    dict(scans_per_station=2, stations=4),
    dict(scans_per_station=3, stations=3, seed=5),
]


@pytest.mark.parametrize("case", SIM_CASES, ids=lambda c: "-".join(map(str, c.values())))
def test_simulated_pedestrians_are_moving_and_the_block_is_not(case: dict) -> None:
    """Pedestrians (class 1, plane -1) at >= 95 %, static points at <= 0.1 %."""
    s = simulate_city_block(SceneConfig(pedestrians=True, n_points=600_000, **case))
    stations = s.station_positions[s.scan_station]
    mv = moving_points(s.xyz, s.scan, stations, s.scan_station)
    ped = (s.classification == 1) & (s.plane_id == -1)
    assert ped.sum() > 200
    assert mv[ped].mean() >= 0.95
    assert mv[~ped].mean() <= 0.001
    # the step estimate matches the simulator's grid
    d_el, d_az = estimate_angular_step(s.xyz[s.scan == 0], stations[0])
    assert d_el == pytest.approx(s.angular_step[0], rel=1e-3)
    assert d_az == pytest.approx(s.angular_step[1], rel=1e-3)


def test_the_thesis_rule_alone_keeps_the_vegetation_only_with_the_guards() -> None:
    """Tree crowns scatter their returns over a metre of depth from scan to scan:
    the single-ray rule (window 0, no proximity) flags many of them; the window and
    the proximity guard keep them."""
    s = simulate_city_block(SceneConfig(pedestrians=True, n_points=400_000, stations=1))
    stations = s.station_positions[s.scan_station]
    veg = s.classification == 5
    bare = ScanOcclusionParams(window=0, proximity=0)
    assert moving_points(s.xyz, s.scan, stations, s.scan_station, params=bare)[veg].mean() > 0.05
    mv = moving_points(s.xyz, s.scan, stations, s.scan_station)
    assert mv[veg].mean() < 0.02
    assert math.isfinite(float(mv.mean()))
