"""3-D scale theory of the super-voxel radius (thesis 4.3.2, eqs 4-1 .. 4-6)."""

import math

import numpy as np
import pytest
from conftest import tilted_plane
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from workers.errors import ParameterError, ShapeError
from workers.scale import (
    KAPPA_FLOOR,
    ScaleCalibration,
    calibrate,
    calibrate_d1d2,
    noise_sigma,
    optimal_scales,
    scale_step,
)

MEAN_ABS = math.sqrt(2.0 / math.pi)  # E|X| / sd of a zero-mean Gaussian
CONST = {"sigma": 0.05, "d1": 4.0, "d2": 1.0}


def step(r, k, d, mu, **kw):
    a = np.asarray(r, dtype=float), np.asarray(k), np.asarray(d, dtype=float)
    return scale_step(*a, np.asarray(mu, dtype=float), **{**CONST, **kw})


# --- scale_step (eqs 4-1 .. 4-4) ---------------------------------------------------------


def test_scale_step_hand_computed():
    # sphere 0: r = 2, k = 15, d = 0.01, mu = 1.5
    #   rho = 15 / (4 pi) = 1.19366207, kappa = 0.02 / 2.25 = 0.00888889
    #   target = cbrt((4 * 0.05 / sqrt(0.1 rho) + 0.05^2) / kappa) = 4.02906666
    #   r_new = 0.8 * 2 + 0.2 * target = 2.40581333, k_new = ceil(15 (r_new / 2)^2) = 22
    # sphere 1: r = 1, k = 10, d = 0.05, mu = 0.6
    #   rho = 10 / pi, kappa = 0.1 / 0.36, target = 1.08722600, r_new = 1.01744520, k_new = 11
    s = step([2.0, 1.0], [15, 10], [0.01, 0.05], [1.5, 0.6])
    np.testing.assert_allclose(s.rho, [15 / (4 * math.pi), 10 / math.pi], rtol=1e-12)
    np.testing.assert_allclose(s.kappa, [0.02 / 2.25, 0.1 / 0.36], rtol=1e-12)
    np.testing.assert_allclose(s.r_new, [2.40581333291988, 1.0174451999604979], rtol=1e-10)
    assert s.k_new.tolist() == [22.0, 11.0]
    for a in (s.rho, s.kappa, s.r_new, s.k_new):
        assert a.dtype == np.float64 and a.shape == (2,)


def test_scale_step_colour_factor_scales_the_target_term():
    # colour_var 0.25 scales the cube-root term by 0.75: 1.6 + 0.2 * 0.75 * 4.02906666
    s = step([2.0, 2.0, 2.0], [15] * 3, [0.01] * 3, [1.5] * 3, colour_var=[0.25, 0.0, 1.0])
    np.testing.assert_allclose(s.r_new, [2.20435999968991, 2.40581333291988, 1.6], rtol=1e-10)
    assert s.k_new.tolist() == [19.0, 22.0, 10.0]  # ceil(15 (1.6 / 2)^2) = ceil(9.6)
    # damp = 1: r_new is the target alone; out-of-range variances are clipped to [0, 1]
    t = step([2.0, 2.0], [15, 15], [0.01, 0.01], [1.5, 1.5], damp=1.0, colour_var=[-3.0, 7.0])
    np.testing.assert_allclose(t.r_new, [4.029066664599399, 0.0], rtol=1e-10)


def test_scale_step_zero_radius_duplicates():
    s = step([0.0, 0.0, -1.0], [15, 3, 4], [0.0, 0.1, 0.0], [0.0, 0.5, 0.0])
    assert s.r_new.tolist() == [0.0, 0.0, 0.0]
    assert s.k_new.tolist() == [15.0, 3.0, 4.0]  # k stays (saturation)
    assert np.isfinite(s.kappa).all() and (s.kappa >= KAPPA_FLOOR).all()
    assert np.isfinite(s.r_new).all() and np.isfinite(s.k_new).all()


def test_scale_step_perfect_plane_is_finite():
    # d = 0 (a noise-free plane) or mu = 0: kappa floored, 1/kappa huge but finite
    s = step([2.0, 2.0, 1e-300], [15, 15, 15], [0.0, 0.0, 0.0], [1.5, 0.0, 1e-300])
    assert s.kappa.tolist() == [KAPPA_FLOOR] * 3
    assert np.isfinite(s.r_new).all() and np.isfinite(s.k_new).all()
    assert (s.r_new[:2] > 50 * 2.0).all()  # flat: the radius grows with no curvature bound
    assert (s.k_new[:2] > 1e4).all()
    assert s.r_new[2] > 0


@pytest.mark.parametrize(
    ("kw", "name"),
    [
        ({"sigma": 0.0}, "sigma"),
        ({"sigma": -0.1}, "sigma"),
        ({"sigma": float("nan")}, "sigma"),
        ({"sigma": float("inf")}, "sigma"),
        ({"eps": 0.0}, "eps"),
        ({"eps": 1.5}, "eps"),
        ({"eps": float("nan")}, "eps"),
        ({"damp": 0.0}, "damp"),
        ({"damp": 1.01}, "damp"),
        ({"d1": -1.0}, "d1"),
        ({"d1": float("nan")}, "d1"),
        ({"d2": float("inf")}, "d2"),
        ({"d2": -1e-9}, "d2"),
    ],
)
def test_scale_step_bad_parameters(kw, name):
    with pytest.raises(ParameterError, match=name):
        step([1.0], [15], [0.01], [0.5], **kw)


def test_scale_step_shape_errors():
    with pytest.raises(ShapeError):
        step([1.0, 2.0], [15, 15, 15], [0.01, 0.01], [0.5, 0.5])
    with pytest.raises(ShapeError):
        step([1.0, 2.0], [15, 15], [0.01], [0.5, 0.5])
    with pytest.raises(ShapeError):
        step([[1.0]], [[15]], [[0.01]], [[0.5]])
    with pytest.raises(ShapeError, match="colour_var"):
        step([1.0, 2.0], [15, 15], [0.01, 0.01], [0.5, 0.5], colour_var=[0.1])
    assert step([], [], [], []).r_new.shape == (0,)


pos = st.floats(1e-3, 1e3)


@settings(max_examples=60, deadline=None)
@given(
    m=st.integers(1, 8).flatmap(
        lambda m: st.tuples(
            arrays(np.float64, m, elements=st.floats(0, 50)),
            arrays(np.int64, m, elements=st.integers(1, 4096)),
            arrays(np.float64, m, elements=st.floats(0, 10)),
            arrays(np.float64, m, elements=st.floats(0, 50)),
            arrays(np.float64, m, elements=st.floats(0, 1)),
        )
    ),
    sigma=st.floats(1e-4, 10),
    d1=st.floats(0, 100),
    d2=st.floats(0, 100),
    eps=st.floats(1e-3, 1),
    damp=st.floats(1e-3, 1),
)
def test_scale_step_properties(m, sigma, d1, d2, eps, damp):
    r, k, d, mu, cv = m
    kw = {"sigma": sigma, "d1": d1, "d2": d2, "eps": eps}
    s = scale_step(r, k, d, mu, damp=damp, colour_var=cv, **kw)
    for a in (s.kappa, s.r_new, s.k_new):
        assert np.isfinite(a).all()
    assert (s.r_new >= 0).all() and (s.k_new >= 0).all() and (s.kappa >= KAPPA_FLOOR).all()
    # r_new is the damped mix of r and the target (the damp = 1 value)
    target = scale_step(r, k, d, mu, damp=1.0, colour_var=cv, **kw).r_new
    ok = r > 0
    np.testing.assert_allclose(
        s.r_new[ok], (1 - damp) * r[ok] + damp * target[ok], rtol=1e-9, atol=1e-300
    )
    assert (s.r_new[~ok] == 0).all()
    # colour only shrinks the target
    plain = scale_step(r, k, d, mu, damp=1.0, **kw).r_new
    assert (target <= plain * (1 + 1e-12)).all()
    # a larger noise constant never gives a smaller target
    more = scale_step(r, k, d, mu, damp=1.0, colour_var=cv, **{**kw, "sigma": 2 * sigma}).r_new
    assert (more >= target * (1 - 1e-12)).all()


# --- noise_sigma --------------------------------------------------------------------------


@pytest.mark.parametrize("sd", [0.005, 0.05])
def test_noise_sigma_is_the_mean_absolute_noise(sd):
    rng = np.random.default_rng(3)
    xyz = tilted_plane([0.2, -0.3, 0.9], 20000, extent=10, noise=sd, rng=rng) + [5.0, -2.0, 7.0]
    assert noise_sigma(xyz) == pytest.approx(sd * MEAN_ABS, rel=0.03)
    # neither the standard deviation nor zero
    assert abs(noise_sigma(xyz) - sd) > 0.1 * sd


def test_noise_sigma_of_a_perfect_plane_and_errors():
    rng = np.random.default_rng(4)
    flat = np.c_[rng.uniform(0, 10, (100, 2)), np.full(100, 3.0)]
    assert noise_sigma(flat) < 1e-12
    with pytest.raises(ShapeError):
        noise_sigma(np.zeros((2, 3)))
    with pytest.raises(ShapeError):
        noise_sigma(np.zeros((10, 2)))
    bad = flat.copy()
    bad[7, 1] = np.nan
    with pytest.raises(ShapeError, match="non-finite"):
        noise_sigma(bad)


# --- optimal_scales -----------------------------------------------------------------------


def test_optimal_scales_picks_the_best_candidate():
    rng = np.random.default_rng(5)
    true = np.array([0.0, 0.6, 0.8])
    xyz = tilted_plane(true, 1500, extent=5, noise=0.03, rng=rng)
    sample = rng.choice(1500, 40, replace=False)
    nt = np.tile(true, (40, 1))
    ks = np.array([40, 5, 12, 90, 12])  # unsorted, with a repeat
    best = optimal_scales(xyz, nt, sample, ks)
    assert set(best) == {"k", "r", "d", "mu", "rho", "kappa", "error"}
    assert set(np.unique(best["k"])) <= {5, 12, 40, 90}
    assert ((best["error"] >= 0) & (best["error"] <= 1)).all()
    singles = np.stack([optimal_scales(xyz, nt, sample, [k])["error"] for k in (5, 12, 40, 90)])
    np.testing.assert_allclose(best["error"], singles.min(axis=0), rtol=1e-9, atol=1e-15)
    # the reported geometry is that of the chosen k
    for k in np.unique(best["k"]):
        one = optimal_scales(xyz, nt, sample, [int(k)])
        at = best["k"] == k
        for key in ("r", "d", "mu", "rho", "kappa"):
            np.testing.assert_allclose(best[key][at], one[key][at], rtol=1e-12)
    np.testing.assert_allclose(best["rho"], best["k"] / (np.pi * best["r"] ** 2), rtol=1e-12)
    assert (best["r"] > 0).all() and (best["kappa"] >= KAPPA_FLOOR).all()
    # on a noisy plane larger neighbourhoods estimate the normal better
    assert np.median(best["k"]) >= 40


def test_optimal_scales_errors():
    xyz = np.random.default_rng(6).normal(size=(30, 3))
    nt = np.tile([0.0, 0.0, 1.0], (3, 1))
    with pytest.raises(ParameterError, match="ks"):
        optimal_scales(xyz, nt, [0, 1, 2], [1, 5])
    with pytest.raises(ParameterError, match="ks"):
        optimal_scales(xyz, nt, [0, 1, 2], [5, 30])
    with pytest.raises(ParameterError, match="ks"):
        optimal_scales(xyz, nt, [0, 1, 2], [])
    with pytest.raises(ShapeError, match="true_normals"):
        optimal_scales(xyz, nt[:2], [0, 1, 2], [5])


# --- calibrate_d1d2 (eq 4-6) -------------------------------------------------------------


def model_samples(d1, d2, *, sigma=0.01, eps=0.1, n=300, seed=1, log_noise=0.0):
    """(r, kappa, rho) obeying r^3 = (d1 sigma / sqrt(eps rho) + d2 sigma^2) / kappa."""
    rng = np.random.default_rng(seed)
    rho = 10 ** rng.uniform(0, 5, n)  # both terms of eq 4-3 dominate somewhere
    kappa = 10 ** rng.uniform(-3, 0, n)
    r = np.cbrt((d1 * sigma / np.sqrt(eps * rho) + d2 * sigma**2) / kappa)
    return r * np.exp(rng.normal(0, log_noise, n)), kappa, rho


def test_calibrate_d1d2_recovers_noise_free_constants():
    r, kappa, rho = model_samples(1.5, 40.0)
    d1, d2, rms = calibrate_d1d2(r, kappa, rho, sigma=0.01, eps=0.1)
    assert d1 == pytest.approx(1.5, rel=1e-4)
    assert d2 == pytest.approx(40.0, rel=1e-4)
    assert rms < 1e-6


def test_calibrate_d1d2_with_noise_and_unusable_samples():
    r, kappa, rho = model_samples(1.5, 40.0, log_noise=0.1, n=400, seed=2)
    # unusable samples are ignored: r = 0, kappa at the floor, infinite density, NaN
    r = np.r_[r, 0.0, 1.0, 1.0, np.nan]
    kappa = np.r_[kappa, 1.0, KAPPA_FLOOR, 1.0, 1.0]
    rho = np.r_[rho, 10.0, 10.0, np.inf, 10.0]
    d1, d2, rms = calibrate_d1d2(r, kappa, rho, sigma=0.01, eps=0.1)
    assert d1 == pytest.approx(1.5, rel=0.1)
    assert d2 == pytest.approx(40.0, rel=0.1)
    assert rms == pytest.approx(0.3, rel=0.2)  # log(r^3) carries 3 x the log-noise sd


@settings(max_examples=25, deadline=None)
@given(
    d1=st.floats(0.05, 20),
    d2=st.floats(0.5, 200),
    sigma=st.floats(0.002, 0.1),
    eps=st.floats(0.01, 1),
    seed=st.integers(0, 1000),
)
def test_calibrate_d1d2_recovers_random_constants(d1, d2, sigma, eps, seed):
    r, kappa, rho = model_samples(d1, d2, sigma=sigma, eps=eps, seed=seed)
    f1, f2, rms = calibrate_d1d2(r, kappa, rho, sigma=sigma, eps=eps)
    # the fit is only as sharp as each term's share of the samples; both are well covered
    assert f1 == pytest.approx(d1, rel=0.02)
    assert f2 == pytest.approx(d2, rel=0.02)
    assert rms < 1e-3


def test_calibrate_d1d2_errors():
    r, kappa, rho = model_samples(1.5, 40.0, n=10)
    with pytest.raises(ParameterError, match="sigma"):
        calibrate_d1d2(r, kappa, rho, sigma=0.0)
    with pytest.raises(ParameterError, match="eps"):
        calibrate_d1d2(r, kappa, rho, sigma=0.01, eps=2.0)
    with pytest.raises(ShapeError, match="usable"):
        calibrate_d1d2(np.zeros(10), kappa, rho, sigma=0.01)
    with pytest.raises(ShapeError, match="usable"):
        calibrate_d1d2(r[:1], kappa[:1], rho[:1], sigma=0.01)
    with pytest.raises(ShapeError, match="usable"):
        calibrate_d1d2(r, np.full(10, KAPPA_FLOOR), rho, sigma=0.01)


# --- calibrate ----------------------------------------------------------------------------

NOISE = 0.02


@pytest.fixture(scope="module")
def planes_scene():
    """Three noisy planes (floor, wall, tilted roof) and some clutter, with plane ids."""
    rng = np.random.default_rng(7)
    parts, ids = [], []
    for i, (normal, off) in enumerate(
        [([0, 0, 1], [0, 0, 0]), ([0, 1, 0], [20, 0, 0]), ([0.3, 0.4, 0.8], [0, 20, 0])]
    ):
        parts.append(tilted_plane(normal, 1500, extent=5, noise=NOISE, rng=rng) + off)
        ids.append(np.full(1500, i))
    parts.append(rng.uniform(-5, 25, (200, 3)))
    ids.append(np.full(200, -1))
    return np.concatenate(parts), np.concatenate(ids)


def test_calibrate_on_noisy_planes(planes_scene):
    xyz, g = planes_scene
    c = calibrate(xyz, g, samples=600, rng=0)
    assert isinstance(c, ScaleCalibration)
    assert c.sigma == pytest.approx(NOISE * MEAN_ABS, rel=0.05)
    assert np.isfinite([c.d1, c.d2, c.rms]).all()
    assert c.d1 > 0 and c.d2 > 0 and c.rms >= 0
    assert (c.planes, c.samples) == (3, 600)
    assert c.median_k in {5, 8, 12, 18, 27, 40, 60, 90, 135, 200, 300}
    assert 0 < c.median_r < 10
    # the same rng gives the same calibration; a given sigma is used as is
    assert calibrate(xyz, g, samples=600, rng=0) == c
    k = calibrate(xyz, g, samples=600, rng=0, sigma=0.05)
    assert k.sigma == 0.05 and k.d1 != c.d1
    # samples are capped by the plane points
    assert calibrate(xyz, g, samples=10**6, ks=np.array([8, 30]), rng=0).samples == 4500


def test_calibrate_min_points_and_ks(planes_scene):
    xyz, g = planes_scene
    g2 = g.copy()
    g2[g == 2] = -1
    g2[np.flatnonzero(g == 1)[:1000]] = -1  # plane 1 keeps 500 points
    c = calibrate(xyz, g2, samples=200, min_points=600, ks=np.array([8, 30, 10**6]), rng=1)
    assert c.planes == 1 and c.samples == 200
    assert c.median_k in {8, 30}  # candidates above n - 1 are dropped


def test_calibrate_errors(planes_scene):
    xyz, g = planes_scene
    with pytest.raises(ShapeError, match="no plane"):
        calibrate(xyz, g, min_points=2000)
    with pytest.raises(ShapeError, match="no plane"):
        calibrate(xyz, np.full(g.shape, -1))
    with pytest.raises(ShapeError, match="groups"):
        calibrate(xyz, g.astype(float))
    with pytest.raises(ShapeError, match="groups"):
        calibrate(xyz, g[:-1])
    with pytest.raises(ShapeError, match="xyz"):
        calibrate(xyz[:, :2], g)
    bad = xyz.copy()
    bad[3, 2] = np.inf
    with pytest.raises(ShapeError, match="non-finite"):
        calibrate(bad, g)
    flat = np.c_[np.random.default_rng(8).uniform(0, 10, (300, 2)), np.zeros(300)]
    with pytest.raises(ShapeError, match="noise-free"):
        calibrate(flat, np.zeros(300, dtype=np.int64))
