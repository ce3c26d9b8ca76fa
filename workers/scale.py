"""3-D scale theory of the super-voxel radius (thesis 4.3.2, eqs 4-1 .. 4-6).

After Mitra et al. (2004) and Lalonde et al. (2005): the support radius r that
best estimates a surface normal from noisy samples balances the sensor noise
sigma (needs a large r) against the curvature kappa (needs a small r),

    rho   = k / (pi r^2)                                          (eq 4-1)
    kappa = 2 d / mu^2                                            (eq 4-2)
    r_new = (1 - damp) r
            + damp * [(1/kappa) (d1 sigma / sqrt(eps rho) + d2 sigma^2)]^(1/3)
                   * [1 - max(var(normalised R, G, B))]           (eq 4-3)
    k_new = ceil(rho pi r_new^2)                                  (eq 4-4)

with d the distance of the point to the least-squares plane of its k nearest
neighbours, mu the mean distance to them, eps the Chebyshev bound of eq 4-5
(0.1) and damp the damping factor (0.2). The brackets of eq 4-3 are garbled in
the thesis text; this module reads the colour factor as scaling the cube-root
(target) term, as the method summary does, so that inconsistent colour shrinks
the target radius.

The constants are calibrated from data (eq 4-6): sigma as the mean distance
of the points of one plane to their fitted plane, and d1, d2 by linear least
squares of r_opt^3 = (1/kappa) (d1 sigma / sqrt(eps rho) + d2 sigma^2) over
points whose best radius r_opt (the one whose TLS normal is closest to the
ground-truth normal) is known.

Guards: r <= 0 (duplicate points) gives r_new = 0, k_new = k and rho = inf
(the one non-finite value, which marks such spheres for the caller); kappa
is floored at ``KAPPA_FLOOR`` (a perfect plane has d = 0, so 1/kappa would be
infinite) and rho is clipped to [``RHO_FLOOR``, 1/``RHO_FLOOR``] inside eq 4-3,
so r_new, k_new and kappa are always finite; the caller bounds r_new by its
k threshold.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial import cKDTree

from .covariance import eigh3
from .divisions import grouped_points
from .errors import ParameterError, ShapeError

__all__ = [
    "KAPPA_FLOOR",
    "ScaleCalibration",
    "ScaleStep",
    "calibrate",
    "calibrate_d1d2",
    "noise_sigma",
    "optimal_scales",
    "scale_step",
]

KAPPA_FLOOR = 1e-9  # 1/m; a curvature radius of 1e9 m counts as flat
RHO_FLOOR = 1e-12  # points per m^2


@dataclass(frozen=True)
class ScaleStep:
    """One refinement step of eqs 4-1 .. 4-4 for a batch of spheres.

    Attributes
    ----------
    rho : (m,) float64
        Density (points / m^2, eq 4-1).
    kappa : (m,) float64
        Curvature estimate (1/m, eq 4-2), >= ``KAPPA_FLOOR``.
    r_new : (m,) float64
        Refined radius (m, eq 4-3), finite and >= 0.
    k_new : (m,) float64
        ceil(rho pi r_new^2) (eq 4-4), as float (it can exceed any int).
    """

    rho: np.ndarray
    kappa: np.ndarray
    r_new: np.ndarray
    k_new: np.ndarray


def _check_positive(name: str, value: float, hi: float = np.inf) -> float:
    v = float(value)
    if not (np.isfinite(v) and 0 < v <= hi):
        raise ParameterError(f"{name}={value!r} must be a number in (0, {hi}]")
    return v


def scale_step(
    r: np.ndarray,
    k: np.ndarray,
    d: np.ndarray,
    mu: np.ndarray,
    *,
    sigma: float,
    d1: float,
    d2: float,
    eps: float = 0.1,
    damp: float = 0.2,
    colour_var: np.ndarray | None = None,
) -> ScaleStep:
    """Eqs 4-1 .. 4-4 for a batch of spheres.

    Parameters
    ----------
    r : (m,) float array, metres, >= 0
        Distance of each seed to its k-th nearest neighbour.
    k : (m,) int array, >= 1
        Neighbours used.
    d : (m,) float array, metres, >= 0
        Distance of each seed to the least-squares plane of its neighbourhood.
    mu : (m,) float array, metres, >= 0
        Mean distance of the seed to its neighbours.
    sigma : float, metres, > 0
        Sensor noise constant (eq 4-3).
    d1, d2 : float, >= 0
        Constants of eq 4-3 (calibrated by eq 4-6).
    eps : float, (0, 1], default 0.1
        Chebyshev bound of eq 4-5.
    damp : float, (0, 1], default 0.2
        Damping of the radius update.
    colour_var : (m,) float array in [0, 1], optional
        max(var(normalised R, G, B)) over each sphere; ``None``: no colour term.

    Returns
    -------
    ScaleStep
    """
    sigma = _check_positive("sigma", sigma)
    eps = _check_positive("eps", eps, 1.0)
    damp = _check_positive("damp", damp, 1.0)
    for name, v in (("d1", d1), ("d2", d2)):
        if not (np.isfinite(v) and v >= 0):
            raise ParameterError(f"{name}={v!r} must be a finite number >= 0")
    r = np.asarray(r, dtype=np.float64)
    kf = np.asarray(k, dtype=np.float64)
    d = np.asarray(d, dtype=np.float64)
    mu = np.asarray(mu, dtype=np.float64)
    if not (r.shape == kf.shape == d.shape == mu.shape) or r.ndim != 1:
        raise ShapeError(
            f"r, k, d, mu must be 1-D of one length, got {r.shape}, {kf.shape}, "
            f"{d.shape}, {mu.shape}"
        )
    flat = r <= 0
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        rho = np.where(flat, np.inf, kf / (np.pi * r * r))
        kappa = np.where(mu > 0, 2.0 * d / (mu * mu), 0.0)
    kappa = np.maximum(np.nan_to_num(kappa, nan=0.0, posinf=1.0 / KAPPA_FLOOR), KAPPA_FLOOR)
    rho_c = np.clip(rho, RHO_FLOOR, 1.0 / RHO_FLOOR)
    target = np.cbrt((d1 * sigma / np.sqrt(eps * rho_c) + d2 * sigma * sigma) / kappa)
    if colour_var is not None:
        cv = np.clip(np.asarray(colour_var, dtype=np.float64), 0.0, 1.0)
        if cv.shape != r.shape:
            raise ShapeError(f"colour_var must have shape {r.shape}, got {cv.shape}")
        target = target * (1.0 - cv)
    r_new = np.where(flat, 0.0, (1.0 - damp) * r + damp * target)
    with np.errstate(over="ignore", invalid="ignore"):
        k_new = np.where(flat, kf, np.ceil(np.minimum(rho_c * np.pi * r_new * r_new, 1e300)))
    return ScaleStep(rho=rho, kappa=kappa, r_new=r_new, k_new=k_new)


# ---------------------------------------------------------------- calibration
def noise_sigma(xyz: np.ndarray) -> float:
    """Sensor noise constant: mean distance of one plane's points to their TLS plane.

    Parameters
    ----------
    xyz : (n, 3) float array, n >= 3
        Points sampled from one planar surface.

    Returns
    -------
    float, metres, >= 0
    """
    p = np.asarray(xyz, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 3:
        raise ShapeError(f"noise_sigma needs (n >= 3, 3) points, got {p.shape}")
    if not np.isfinite(p).all():
        raise ShapeError("noise_sigma: non-finite coordinates")
    c = p - p.mean(axis=0)
    _, v = np.linalg.eigh(c.T @ c)
    return float(np.mean(np.abs(c @ v[:, 0])))


def optimal_scales(
    xyz: np.ndarray,
    true_normals: np.ndarray,
    sample: np.ndarray,
    ks: np.ndarray,
    *,
    tree: Any = None,
) -> dict[str, np.ndarray]:
    """The k (and radius) whose TLS normal best matches the ground truth (for eq 4-6).

    Parameters
    ----------
    xyz : (n, 3) float array
    true_normals : (s, 3) float array
        Ground-truth unit normal of each sampled point.
    sample : (s,) int array
        Indices of the sampled points into ``xyz``.
    ks : (c,) int array, each in 2 .. n - 1
        Candidate neighbourhood sizes (the point itself excluded).
    tree : scipy.spatial.cKDTree, optional
        A tree already built over ``xyz``.

    Returns
    -------
    dict with (s,) arrays ``k``, ``r``, ``d``, ``mu``, ``rho``, ``kappa`` at the
    best k of each sample, and ``error`` (1 - |cos| of the angle there).
    """

    p = np.asarray(xyz, dtype=np.float64)
    s = np.asarray(sample, dtype=np.int64)
    nt = np.asarray(true_normals, dtype=np.float64)
    ks = np.unique(np.asarray(ks, dtype=np.int64))
    if nt.shape != (s.shape[0], 3):
        raise ShapeError(f"true_normals must have shape ({s.shape[0]}, 3), got {nt.shape}")
    if ks.size == 0 or ks[0] < 2 or ks[-1] > p.shape[0] - 1:
        raise ParameterError(f"ks must lie in 2..{p.shape[0] - 1}, got {ks.tolist()}")
    t = tree if tree is not None else cKDTree(p)
    kmax = int(ks[-1])
    dist, nbr = t.query(p[s], k=kmax + 1)
    nbr = np.asarray(nbr)
    rows = np.arange(s.shape[0])
    best_err = np.full(s.shape[0], np.inf)
    out = {name: np.zeros(s.shape[0]) for name in ("k", "r", "d", "mu", "rho", "kappa")}
    csum = np.cumsum(dist, axis=1)
    for k in ks:
        q = p[nbr[:, : k + 1]]
        c = q.mean(axis=1)
        x = q - c[:, None, :]
        w, v = eigh3(np.einsum("mki,mkj->mij", x, x) / (k + 1))
        n = v[:, :, 2]
        err = 1.0 - np.abs(np.einsum("mi,mi->m", n, nt))
        better = err < best_err - 1e-12
        if not better.any():
            continue
        r = dist[:, k]
        d = np.abs(np.einsum("mi,mi->m", p[s] - c, n))
        mu = csum[:, k] / k
        with np.errstate(divide="ignore", invalid="ignore"):
            rho = k / (np.pi * r * r)
            kappa = np.maximum(np.where(mu > 0, 2 * d / (mu * mu), 0.0), KAPPA_FLOOR)
        for name, val in (("k", np.full(s.shape[0], k)), ("r", r), ("d", d), ("mu", mu)):
            out[name][better] = val[better]
        out["rho"][better] = rho[better]
        out["kappa"][better] = kappa[better]
        best_err[better] = err[better]
    out["error"] = best_err
    del rows, w
    return out


def calibrate_d1d2(
    r_opt: np.ndarray,
    kappa: np.ndarray,
    rho: np.ndarray,
    *,
    sigma: float,
    eps: float = 0.1,
) -> tuple[float, float, float]:
    """d1, d2 of eq 4-3 by the least squares of eq 4-6, in log space.

    Eq 4-6 fits r_i^3 = (1/kappa_i)(d1 sigma / sqrt(eps rho_i) + d2 sigma^2) over
    samples with a known best radius r_i. Here the residual is taken in log
    space, log(kappa_i r_i^3) - log(d1 a_i + d2 b_i) with a_i = sigma/sqrt(eps rho_i)
    and b_i = sigma^2: the per-point curvature 2 d / mu^2 is proportional to the
    point's own distance d to its plane, which is half-normal on a noisy plane,
    so plain residuals of r^3 are ruled by the few samples with d near 0 (and
    by the sparse far-range samples, whose r^3 is 10^6 times the near ones).
    d1, d2 >= 0 (fitted as exponentials of free parameters).

    Parameters
    ----------
    r_opt, kappa, rho : (s,) float arrays
        Best radius (m), curvature (1/m) and density (1/m^2) of each sample.
    sigma : float, metres, > 0
    eps : float, (0, 1], default 0.1

    Returns
    -------
    (d1, d2, rms) where rms is the root-mean-square log residual.
    """

    sigma = _check_positive("sigma", sigma)
    eps = _check_positive("eps", eps, 1.0)
    r = np.asarray(r_opt, dtype=np.float64)
    ka = np.asarray(kappa, dtype=np.float64)
    rh = np.asarray(rho, dtype=np.float64)
    ok = (
        np.isfinite(r)
        & np.isfinite(ka)
        & np.isfinite(rh)
        & (ka > KAPPA_FLOOR)
        & (rh > 0)
        & (r > 0)
    )
    if ok.sum() < 2:
        raise ShapeError(f"calibrate_d1d2 needs >= 2 usable samples, got {int(ok.sum())}")
    a = sigma / np.sqrt(eps * rh[ok])
    b = sigma * sigma
    y = np.log(ka[ok] * r[ok] ** 3)

    def resid(t: np.ndarray) -> np.ndarray:
        return y - np.log(np.exp(t[0]) * a + np.exp(t[1]) * b)

    # start: d2 = 0-ish and d1 from the median, then both free
    t0 = np.array([float(np.median(y - np.log(a))), float(np.median(y - np.log(b))) - 3.0])
    fit = least_squares(resid, t0, method="trf")
    d1, d2 = float(np.exp(fit.x[0])), float(np.exp(fit.x[1]))
    rms = float(np.sqrt(np.mean(fit.fun**2)))
    return d1, d2, rms


@dataclass(frozen=True)
class ScaleCalibration:
    """Constants of eq 4-3 estimated from labelled planes (eqs 4-5, 4-6).

    Attributes
    ----------
    sigma : float
        Noise constant (m): median over the planes of the mean point-plane distance.
    d1, d2 : float
        Least-squares constants of eq 4-6.
    rms : float
        RMS log residual of the fit (eq 4-6 in log space).
    planes : int
        Planes used (those with at least ``min_points`` points).
    samples : int
        Points whose best scale entered the fit.
    median_k : float
        Median best k of the samples.
    median_r : float
        Median best radius of the samples (m).
    """

    sigma: float
    d1: float
    d2: float
    rms: float
    planes: int
    samples: int
    median_k: float
    median_r: float


def calibrate(
    xyz: np.ndarray,
    groups: np.ndarray,
    *,
    ks: np.ndarray | None = None,
    eps: float = 0.1,
    samples: int = 4000,
    min_points: int = 200,
    sigma: float | None = None,
    rng: np.random.Generator | int | None = None,
) -> ScaleCalibration:
    """Estimate sigma, d1 and d2 from points with ground-truth plane ids.

    The ground-truth normal of a plane is its TLS fit (thesis footnote 17);
    sigma is the median over the planes of their mean point-plane distance
    (4.3.2); d1, d2 follow from eq 4-6 over ``samples`` random plane points
    and their best k among ``ks`` (:func:`optimal_scales`).

    Parameters
    ----------
    xyz : (n, 3) float array
        All points of the scan (neighbourhoods use all of them).
    groups : (n,) int array
        Plane id of each point, -1 for points on no plane.
    ks : int array, optional
        Candidate k (default 5, 8, 12, 18, 27, 40, 60, 90, 135, 200, 300,
        those below n).
    eps : float, (0, 1], default 0.1
    samples : int, >= 2, default 4000
    min_points : int, >= 3, default 200
        Planes with fewer points are not used.
    sigma : float, optional
        A known noise constant (metres) instead of the estimate.
    rng : numpy.random.Generator or int, optional

    Returns
    -------
    ScaleCalibration
    """

    p, g = grouped_points(xyz, groups, "calibrate")
    if not np.isfinite(p).all():
        raise ShapeError("calibrate: non-finite coordinates")
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    ids, counts = np.unique(g[g >= 0], return_counts=True)
    big = ids[counts >= min_points]
    if big.size == 0:
        raise ShapeError(
            f"calibrate: no plane has >= {min_points} points (largest: "
            f"{int(counts.max()) if counts.size else 0}); label larger planes or lower min_points"
        )
    normals = np.zeros((int(ids.max()) + 1, 3))
    sig = []
    for i in big:
        q = p[g == i]
        c = q - q.mean(axis=0)
        _, v = np.linalg.eigh(c.T @ c)
        normals[i] = v[:, 0]
        sig.append(float(np.mean(np.abs(c @ v[:, 0]))))
    s_est = float(np.median(sig)) if sigma is None else float(sigma)
    if not s_est > 0:
        raise ShapeError("calibrate: the planes are noise-free (sigma = 0); pass sigma")
    pool = np.flatnonzero(np.isin(g, big))
    pick = gen.choice(pool, size=min(int(samples), pool.size), replace=False)
    if ks is None:
        ks = np.array([5, 8, 12, 18, 27, 40, 60, 90, 135, 200, 300])
    ks = np.asarray(ks)
    ks = ks[(ks >= 2) & (ks <= p.shape[0] - 1)]
    best = optimal_scales(p, normals[g[pick]], pick, ks, tree=cKDTree(p))
    d1, d2, rms = calibrate_d1d2(best["r"], best["kappa"], best["rho"], sigma=s_est, eps=eps)
    return ScaleCalibration(
        sigma=s_est,
        d1=d1,
        d2=d2,
        rms=rms,
        planes=int(big.size),
        samples=int(pick.size),
        median_k=float(np.median(best["k"])),
        median_r=float(np.median(best["r"])),
    )
