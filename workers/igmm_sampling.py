"""Step 1 of the IGMM's Gibbs sweep: the conditional draws (thesis 6.3, appendix III).

The components' precisions and the hyper-parameters given the indicators, as
:func:`workers.igmm.igmm` draws them, and the log densities it scores a sweep by.

* s_j | residuals (eq 10-8, with (x - mu_j)^2 replaced by the modified model's
  t^2 of eq 6-16): :func:`sample_precision`, optionally truncated to
  1 / sqrt(s_j) <= max_rms (beyond the thesis);
* beta | s, w (eq 10-12) and alpha | k, N (Rasmussen 2000 eq 15; eq 10-14 with
  1/alpha ~ G(1, 1)): :func:`sample_beta`, :func:`sample_alpha`, by slice
  sampling (Neal 2003, stepping out and shrinkage) on their log, where both are
  log-concave (:func:`slice_log`);
* the Gamma draws of eqs 10-6, 10-8, 10-11 by shape and rate
  (:func:`gamma_shape_rate`);
* log p(x | c, theta) of the modified model's residuals, Gaussian or Student-t
  (:func:`log_residual_density`), and log p(c | alpha), the Chinese restaurant
  prior of eq 10-14 (:func:`crp_logprior`).

Rasmussen's G(a, b) is the Gamma of shape a/2 and mean b: density
s^(a/2 - 1) exp(-s a / (2 b)). Every draw comes from the caller's Generator, in
a fixed order: the same seed gives the same samples.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy.special import gammainc, gammaincinv, gammaln

__all__ = [
    "LOG_2PI",
    "crp_logprior",
    "gamma_shape_rate",
    "log_residual_density",
    "sample_alpha",
    "sample_beta",
    "sample_precision",
    "slice_log",
]

LOG_2PI = math.log(2.0 * math.pi)


# ------------------------------------------------------------ slice sampling
def slice_log(logf: Any, u0: float, rng: np.random.Generator, width: float = 1.0) -> float:
    """One slice-sampling update (Neal 2003, stepping out + shrinkage) of u with
    log density ``logf(u)``.

    Parameters
    ----------
    logf : callable, float -> float
        Log density up to a constant (-inf outside its support).
    u0 : float
        The current value.
    rng : numpy Generator
    width : float
        The stepping-out width.

    Returns
    -------
    float
        The next value (``u0`` when 200 shrinkage steps find no point of the slice).
    """
    f0 = logf(u0)
    y = f0 + math.log(rng.uniform(1e-300, 1.0))
    lo = u0 - width * rng.uniform()
    hi = lo + width
    steps = 0
    while logf(lo) > y and steps < 60:
        lo -= width
        steps += 1
    steps = 0
    while logf(hi) > y and steps < 60:
        hi += width
        steps += 1
    for _ in range(200):
        u = rng.uniform(lo, hi)
        if logf(u) > y:
            return u
        if u < u0:
            lo = u
        else:
            hi = u
    return u0


def sample_beta(beta: float, s: np.ndarray, w: float, rng: np.random.Generator) -> float:
    """beta | s, w (eq 10-12), on u = log beta (plus the Jacobian)."""
    k = s.size
    sum_log = float(np.log(s * w).sum())
    sum_s = float(s.sum())

    def logf(u: float) -> float:
        if u > 30 or u < -30:
            return -math.inf
        b = math.exp(u)
        return (
            -k * math.lgamma(b / 2)
            - 1 / (2 * b)
            + (k * b - 3) / 2 * math.log(b / 2)
            + b / 2 * sum_log
            - b * w * sum_s / 2
            + u
        )

    return math.exp(slice_log(logf, math.log(beta), rng))


def sample_alpha(alpha: float, k: int, n: int, rng: np.random.Generator) -> float:
    """alpha | k, N (Rasmussen eq 15; eq 10-14 times 1/alpha ~ G(1, 1)), on log alpha."""

    def logf(u: float) -> float:
        if u > 30 or u < -30:
            return -math.inf
        a = math.exp(u)
        return (k - 1.5) * u - 1 / (2 * a) + math.lgamma(a) - math.lgamma(n + a) + u

    return math.exp(slice_log(logf, math.log(alpha), rng))


def gamma_shape_rate(shape: Any, rate: Any, rng: np.random.Generator) -> Any:
    """Gamma draws by shape and rate (numpy's Gamma takes the scale, 1 / rate).

    Rasmussen's G(a, b) is ``gamma_shape_rate(a / 2, a / (2 b))``.
    """
    return rng.gamma(shape, 1.0 / np.asarray(rate))


# ---------------------------------------------------- components and scores
def sample_precision(
    lab: np.ndarray,
    k: int,
    size: np.ndarray,
    r2: np.ndarray,
    beta: float,
    w: float,
    gen: np.random.Generator,
    s_min: float = 0.0,
) -> np.ndarray:
    """s_j | residuals (eq 10-8 with the plane residuals): G(beta + n_j, ...),
    truncated to s_j >= ``s_min`` (by the inverse CDF) when ``s_min`` > 0.

    Parameters
    ----------
    lab : (N,) int, 0..k-1
        Component of each observation.
    k : int
    size : (k,) int
        Members of each component.
    r2 : (N,) float
        Squared residual of each observation (already times its precision factor).
    beta, w : float
        The precision prior s_j ~ G(beta, 1/w) (eq 10-9).
    gen : numpy Generator
    s_min : float
        Lower bound of s_j (1 / max_rms^2); 0 = none.

    Returns
    -------
    (k,) float64, >= 1e-300
    """
    sr2 = np.bincount(lab, weights=r2, minlength=k)
    shape = (beta + size) / 2
    rate = (beta * w + sr2) / 2
    if s_min <= 0:
        s = gamma_shape_rate(shape, rate, gen)
        return np.maximum(s, 1e-300)
    lo = gammainc(shape, s_min * rate)  # P(s < s_min)
    u = lo + (1.0 - lo) * gen.uniform(size=k)
    s = gammaincinv(shape, np.minimum(u, 1.0 - 1e-16)) / rate
    s = np.where(np.isfinite(s) & (s >= s_min), s, s_min)  # lo -> 1: the bound itself
    return np.maximum(s, 1e-300)


def log_residual_density(r2: np.ndarray, s: np.ndarray, om: np.ndarray, nu: float) -> np.ndarray:
    """log density of residuals (``r2`` = om t^2): Gaussian, or Student-t with nu dof."""
    if nu <= 0:
        return 0.5 * np.log(s * om) - 0.5 * s * r2 - 0.5 * LOG_2PI
    c = math.lgamma((nu + 1) / 2) - math.lgamma(nu / 2) - 0.5 * math.log(nu * math.pi)
    return c + 0.5 * np.log(s * om) - (nu + 1) / 2 * np.log1p(s * r2 / nu)


def crp_logprior(sizes: np.ndarray, alpha: float, n: int) -> float:
    """log p(c | alpha) of the Chinese restaurant (eq 10-14 in the limit k -> inf)."""
    k = sizes.size
    return float(
        k * math.log(alpha) + gammaln(sizes).sum() + math.lgamma(alpha) - math.lgamma(n + alpha)
    )
