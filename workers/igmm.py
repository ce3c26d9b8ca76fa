"""Infinite Gaussian Mixture Model and the thesis's modified IGMM for planes (thesis 6.3).

Rasmussen's IGMM (2000) as in Algorithm 6-1: a Dirichlet-process mixture fitted
by Gibbs sampling, each sweep in two steps.

Step 1, the components given the indicators (appendix III):

* plain model, per coordinate d (the thesis's scalar formulas, one set per axis:
  a diagonal precision): means mu_j ~ N((xbar_j n_j s_j + lambda gamma) /
  (n_j s_j + gamma), 1 / (n_j s_j + gamma)) (eq 10-2), precisions
  s_j ~ G(beta + n_j, [(w beta + sum (x - mu_j)^2) / (beta + n_j)]^-1) (eq 10-8);
* modified model (eqs 6-15, 6-16): a component is the total-least-squares plane
  (a, b, c, d) of its members (centroid and smallest eigenvector of their
  scatter) and the residual of an observation is its point-to-plane vector
  [t a, t b, t c], t = (a x + b y + c z + d) / |(a, b, c)|, of length |t|; the
  precision s_j of that residual has the conditional of eq 10-8 with
  (x - mu_j)^2 replaced by t^2;
* hyper-parameters: lambda | mu, gamma (eq 10-5), gamma | mu, lambda (eq 10-6),
  w | s, beta (eq 10-11), beta | s, w (eq 10-12) and alpha | k, N (Rasmussen's
  eq 15), the last two by slice sampling on their log (both are log-concave
  there), with the vague hyper-priors of eqs 10-3, 10-4, 10-9, 10-10 and
  1/alpha ~ G(1, 1).

Rasmussen's G(a, b) is the Gamma of shape a/2 and mean b: density
s^(a/2 - 1) exp(-s a / (2 b)).

Step 2, the indicators given the components (eqs 6-13, 6-14), one observation at
a time in a random order (a compiled sequential sweep: each draw changes the
counts the next one sees):

    P(c_n = j)   ~ N_{-n,j} / (N - 1 + alpha) * p(x_n | theta_j)
    P(c_n = new) ~ alpha / (N - 1 + alpha) * integral p(x_n | theta) dG0(theta)

* plain: the new-component integral is Neal's (2000) algorithm 8: ``aux``
  components drawn from the prior (mu ~ N(lambda, 1/gamma), s ~ G(beta, 1/w)),
  each with weight alpha / aux (a singleton's own component is one of them);
* modified: the base measure G0 draws a plane normal uniformly on the sphere and
  an offset uniformly over the data's extent D (the diagonal of its bounding
  box, at least 1 m), so the integral of N(t | 0, 1/s) over the offset is 1/D for any normal,
  precision and x inside the box: P(new) ~ alpha / D. A new component takes the
  observation's own plane (a plane patch's plane, from its scatter) and the
  precision drawn from its conditional given that one member.

The residual of the modified model lives along the normal; in the plane both
models' densities are left out of the comparison (a constant factor, the same
for every component, uniform over the data's area), which is what makes the
modified model's clusters planes rather than blobs.

Observations can carry a weight (a patch's inliers) and a scatter (the second
central moment of the patch's points): a component's plane is then the exact
total-least-squares plane of the union of its member patches' points, and a
single patch defines a plane. Without a scatter a component needs three
non-collinear members for a plane; until then its residual is the distance to
its centroid.

The final clustering is the maximum a-posteriori sample: of the sweeps after
``burn_in`` (every ``thin``-th), the one with the greatest log p(x | c, theta) +
log p(c | alpha) (the Chinese-restaurant prior of eq 10-14).

This module is the driver (parameters, the sweep loop, the result); the pieces
live in their own modules: step 1's conditional draws in
:mod:`workers.igmm_sampling`, step 2's compiled indicator sweep (one kernel for
both models) in :mod:`workers.igmm_sweep`, the grown start, merges and split in
:mod:`workers.igmm_moves`, and the plane fits and residuals, shared with RANSAC,
in :mod:`workers.plane_geometry`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from .errors import ShapeError
from .igmm_moves import grown_start, merge_step, split_components
from .igmm_sampling import (
    LOG_2PI,
    crp_logprior,
    gamma_shape_rate,
    log_residual_density,
    sample_alpha,
    sample_beta,
    sample_precision,
)
from .igmm_sweep import indicator_sweep
from .params import Params, choice, flag, integer, number, param
from .plane_geometry import residual2, tls_planes

__all__ = ["IgmmParams", "IgmmResult", "check_igmm_inputs", "finish_result", "igmm"]


@dataclass(frozen=True)
class IgmmParams(Params):
    """Parameters of the (modified) IGMM Gibbs sampler (Algorithm 6-1).

    Each field's declaration gives its unit, valid values and source. The
    starting partition ``start``: ``"one"`` component (the thesis), each
    observation in its ``"own"``, or ``"grown"``: connected co-planar
    neighbours (patches within ``grow_radius`` whose normals differ by at most
    ``grow_angle`` and whose centres lie within ``grow_offset`` of the other's
    plane). ``"auto"`` is ``"grown"`` for the modified model when observations
    carry a scatter, else ``"one"``.
    """

    SECTION: ClassVar[str] = "planes"
    model: str = param(
        "modified", choice("modified", "plain"), source="eqs 6-15, 6-16; appendix III",
        doc='"modified": residuals to the components\' total-least-squares planes '
        '(eqs 6-15, 6-16); "plain": Rasmussen\'s residuals x - mu_j.',
    )  # fmt: skip
    sweeps: int = param(
        60, integer(1, 100_000), source="Algorithm 6-1",
        doc="Gibbs sweeps (each: step 1 then step 2 of Algorithm 6-1).",
    )  # fmt: skip
    burn_in: int = param(
        20, integer(0, "sweeps"), source="Algorithm 6-1",
        doc="Sweeps discarded before the maximum a-posteriori sample is taken "
        "(at most sweeps - 1).",
    )  # fmt: skip
    thin: int = param(
        1, integer(1, "sweeps"), source="Algorithm 6-1",
        doc="Every thin-th sweep after the burn-in is a candidate sample.",
    )  # fmt: skip
    alpha: float = param(
        1.0, number(0, 1e6, lo_open=True), source="Rasmussen (2000) eq 15; eq 10-14",
        doc="Starting concentration (then sampled; 1/alpha ~ G(1, 1)).",
    )  # fmt: skip
    aux: int = param(
        3, integer(1, 100), unit="components", source="beyond the thesis (Neal 2000, alg. 8)",
        doc="Auxiliary components of Neal's algorithm 8 (plain model).",
    )  # fmt: skip
    start: str = param(
        "auto", choice("auto", "one", "own", "grown"),
        source="beyond the thesis (thesis: one component)",
        doc='The starting partition: "one", "own", "grown" (co-planar neighbours) or '
        '"auto" ("grown" for the modified model with scatters, else "one").',
    )  # fmt: skip
    grow_radius: float = param(
        0.0, number(0, 1e6), unit="metres", source="beyond the thesis",
        doc='Neighbour radius of the "grown" start; 0 = 3 x the median distance from a '
        "centre to its nearest other centre.",
    )  # fmt: skip
    grow_angle: float = param(
        5.0, number(0, 90, lo_open=True), unit="degrees", source="beyond the thesis",
        doc='Largest angle between co-planar normals (the "grown" start and the merges).',
    )  # fmt: skip
    grow_offset: float = param(
        0.05, number(0, 1e6, lo_open=True), unit="metres", source="beyond the thesis",
        doc="Largest distance of a centre to a co-planar plane (the \"grown\" start; "
        "twice it for the merges).",
    )  # fmt: skip
    merge: bool = param(
        True, flag(), source="beyond the thesis",
        doc="Modified model: after each sweep's step 1, join two components with planes "
        "within grow_angle of each other whenever that raises the posterior with the "
        "precisions integrated out (a greedy, MAP-seeking move; single-site Gibbs merges "
        "two halves of a plane only slowly, and never splits off a plane from one start "
        "component).",
    )  # fmt: skip
    nu: float = param(
        2.0, number(0, 1e6), unit="degrees of freedom",
        source="beyond the thesis (thesis: Gaussian, eq 6-16)",
        doc="Modified model: degrees of freedom of a Student-t residual (a scale mixture "
        "of the thesis's Gaussian, each observation with its own precision factor "
        "tau_n ~ G(nu, 1), sampled in step 1); 0 = the Gaussian. Patch centres carry "
        "errors of several sizes (near a scanner off their plane by up to the range "
        "noise, far away by a tenth of it); a single Gaussian per plane answers that by "
        "splitting one plane into co-planar components of different precisions.",
    )  # fmt: skip
    max_rms: float = param(
        0.05, number(0, 1e6), unit="metres", source="beyond the thesis (eq 10-8 truncated)",
        doc="Modified model: the residual scale of a component is at most this, "
        "1 / sqrt(s_j) <= max_rms (the Gamma conditional of eq 10-8 truncated): a plane "
        "is thin; 0 = no bound. Without a bound, a few loose components (metres of "
        "residual) form in large jobs and soak up patches of many planes.",
    )  # fmt: skip
    split_gap: float = param(
        12.0, number(0, 1e6), unit="metres", source="beyond the thesis",
        doc="Locally delimited planes: the members of a component that no chain of "
        "members closer than split_gap joins become separate components (0 = off). "
        "Computed on members thinned to one per cube of side split_gap / 4, so it holds "
        "to within 0.43 split_gap.",
    )  # fmt: skip

    def _check(self) -> None:
        if self.burn_in >= self.sweeps:
            raise self.invalid(
                "burn_in", f"is out of range; valid: an integer 0..{self.sweeps - 1} (< sweeps)"
            )


@dataclass(frozen=True)
class IgmmResult:
    """The maximum a-posteriori clustering and the sampler's trace.

    Attributes
    ----------
    labels : (N,) int64
        Component of each observation, 0..K-1, by total weight (largest first).
    normal : (K, 3) float64
        Unit normal of each component's total-least-squares plane (n_z >= 0,
        then n_y, n_x >= 0 on ties); NaN where the members define no plane.
    offset : (K,) float64
        d of n . x + d = 0.
    centre : (K, 3) float64
        Weighted centroid of the members.
    weight : (K,) float64
        Total weight of the members.
    size : (K,) int64
        Members.
    rms : (K,) float64
        RMS residual of the members' centres (to the plane; to the centroid
        where there is no plane), metres.
    loglik : (S,) float64
        log p(x | c, theta) after each sweep (modified: of the residuals |t|).
    n_clusters : (S,) int64
        Represented components after each sweep.
    alpha : (S,) float64
        Concentration after each sweep.
    map_sweep : int
        The sweep (0-based) the labels come from.
    beta, w : float
        Modified model: the precision prior G(beta, 1/w) of eq 10-9 at the MAP
        sweep (NaN for the plain model).
    tau : (N,) float64 or None
        Modified model: the Student-t scale-mixture weights at the MAP sweep (ones
        for the Gaussian; None for the plain model). With ``beta``, ``w`` and the
        last ``alpha`` they are what the MAP sweep's merges scored with; the
        regions' global pass (:mod:`workers.igmm_regions`) merges with them.
    """

    labels: np.ndarray
    normal: np.ndarray
    offset: np.ndarray
    centre: np.ndarray
    weight: np.ndarray
    size: np.ndarray
    rms: np.ndarray
    loglik: np.ndarray
    n_clusters: np.ndarray
    alpha: np.ndarray
    map_sweep: int
    beta: float = math.nan
    w: float = math.nan
    tau: np.ndarray | None = None

    @property
    def k(self) -> int:
        return int(self.size.size)


# ---------------------------------------------------------------- the sampler
def check_igmm_inputs(
    x: Any, weights: Any, scatter: Any
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """The observations, weights and scatters of :func:`igmm` as float64 arrays,
    checked (shapes, finiteness, weights > 0); shared with the region sampler
    (:mod:`workers.igmm_regions`). Raises :class:`ShapeError` naming what is wrong."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3:
        raise ShapeError(f"igmm: x has shape {x.shape}; it must be (N, 3) coordinates")
    if x.shape[0] == 0:
        raise ShapeError("igmm: x is empty; it needs at least one observation")
    bad = ~np.isfinite(x).all(axis=1)
    if bad.any():
        raise ShapeError(
            f"igmm: x has {int(bad.sum())} rows with NaN or inf (first: row "
            f"{int(np.flatnonzero(bad)[0])}); every coordinate must be finite"
        )
    if weights is None:
        w = np.ones(x.shape[0])
    else:
        w = np.asarray(weights, dtype=np.float64)
        if w.shape != (x.shape[0],):
            raise ShapeError(f"igmm: weights has shape {w.shape}; it must be ({x.shape[0]},)")
        if not (np.isfinite(w).all() and (w > 0).all()):
            i = int(np.flatnonzero(~(np.isfinite(w) & (w > 0)))[0])
            raise ShapeError(f"igmm: weights[{i}]={w[i]!r}; weights must be finite and > 0")
    S = None
    if scatter is not None:
        S = np.asarray(scatter, dtype=np.float64)
        if S.shape != (x.shape[0], 3, 3):
            raise ShapeError(f"igmm: scatter has shape {S.shape}; it must be ({x.shape[0]}, 3, 3)")
        if not np.isfinite(S).all():
            raise ShapeError("igmm: scatter has NaN or inf; it must be finite")
    return x, w, S


def igmm(
    x: np.ndarray,
    params: IgmmParams | None = None,
    *,
    weights: np.ndarray | None = None,
    scatter: np.ndarray | None = None,
    precision: np.ndarray | None = None,
    rng: np.random.Generator | int | None = None,
) -> IgmmResult:
    """Cluster observations (plane-patch centres or planar points) with the IGMM.

    Parameters
    ----------
    x : (N, 3) float array, metres
        Patch centroids (or planar points); finite.
    params : IgmmParams, optional
    weights : (N,) float > 0, optional
        Weight of each observation in its component's plane (a patch's inliers:
        the plane is then the least-squares plane of the member patches' points).
    scatter : (N, 3, 3) float, optional
        Second central moment of each observation's own points (m^2); with it a
        single patch defines its plane.
    precision : (N,) float > 0, optional
        Relative precision of each observation's residual (modified model):
        t_n ~ N(0, 1 / (s_j precision_n)). For patch centres, inliers / rms^2
        (a centre is the mean of its inliers, so its variance is rms^2 / inliers).
        Scaled to median 1; default 1.
    rng : numpy Generator or int seed
        The same seed gives the same result.

    Returns
    -------
    IgmmResult
    """
    prm = params or IgmmParams()
    x, w, S = check_igmm_inputs(x, weights, scatter)
    if precision is None:
        om = np.ones(x.shape[0])
    else:
        om = np.asarray(precision, dtype=np.float64)
        if om.shape != (x.shape[0],) or not (np.isfinite(om).all() and (om > 0).all()):
            raise ShapeError(
                f"igmm: precision must be ({x.shape[0]},) finite values > 0 (got shape {om.shape})"
            )
        om = om / float(np.median(om))
    gen = np.random.default_rng(rng)
    origin = x.mean(axis=0)  # moments about the data's centre (UTM coordinates cancel)
    x = x - origin
    N = x.shape[0]
    cap = N + 1
    # the data's location and spread (the vague hyper-priors' scales)
    mu_x = x.mean(axis=0)
    var_x = np.maximum(x.var(axis=0), 1e-12)
    extent = float(np.linalg.norm(x.max(axis=0) - x.min(axis=0)))
    D = max(extent, 1.0)  # offsets span at least a metre (identical observations)
    # each observation's own plane (for a new component)
    if S is not None:
        own_n, own_d, _, _, own_ok = tls_planes(x, np.arange(N), N, scatter=S)
        own_n = np.nan_to_num(own_n)
        own_d = np.nan_to_num(own_d)
    else:
        own_n, own_d, own_ok = np.zeros((N, 3)), np.zeros(N), np.zeros(N, dtype=bool)

    modified = prm.model == "modified"
    start = prm.start
    if start == "auto":
        start = "grown" if (modified and S is not None) else "one"
    if start == "grown":
        lab = grown_start(
            x, own_n, own_d, own_ok, prm.grow_radius, prm.grow_angle, prm.grow_offset
        )
    elif start == "one":
        lab = np.zeros(N, np.int64)
    else:
        lab = np.arange(N, dtype=np.int64)
    alpha = float(prm.alpha)
    # hyper-parameters (scalars for the modified model's 1-D residual, per axis for plain)
    if modified:
        n0, d0, c0, _, p0 = tls_planes(x, np.zeros(N, np.int64), 1, weights=w, scatter=S)
        var_r = max(
            float((om * residual2(x, np.zeros(N, np.int64), n0, d0, c0, p0)).mean()), 1e-12
        )
        # w, the residual variance scale (s_j has mean 1/w), starts at the start
        # partition's pooled within-component residual variance: started at var_r (one
        # plane for everything) the first sweep's precisions are so loose that close
        # parallel planes (a facade and its window panes) merge, and Gibbs never splits
        k0 = int(lab.max()) + 1
        n_s, d_s, c_s, _, p_s = tls_planes(x, lab, k0, weights=w, scatter=S)
        multi = np.bincount(lab, minlength=k0)[lab] > 1  # a singleton's residual is 0
        r2_s = om * residual2(x, lab, n_s, d_s, c_s, p_s)
        pooled = float(r2_s[multi].mean()) if multi.any() else var_r
        wv = np.array([min(max(pooled, 1e-12), var_r)])
        beta = np.array([1.0])
    else:
        lam = mu_x.copy()
        gam = 1.0 / var_x
        wv = var_x.copy()
        beta = np.ones(3)

    nu = float(prm.nu)
    s_min = 1.0 / prm.max_rms**2 if prm.max_rms > 0 else 0.0
    tau = np.ones(N)
    loglik = np.empty(prm.sweeps)
    ktrace = np.empty(prm.sweeps, np.int64)
    atrace = np.empty(prm.sweeps)
    best: tuple[float, int, np.ndarray] | None = None
    best_state: tuple[float, float, np.ndarray | None] = (math.nan, math.nan, None)
    # slot state for the compiled sweeps
    cnt = np.zeros(cap, np.int64)
    dim = 1 if modified else 3
    prec = np.ones((cap, dim))
    nrm = np.zeros((cap, 3))
    off = np.zeros(cap)
    cen = np.zeros((cap, 3))
    pl = np.zeros(cap, dtype=bool)
    mu = np.zeros((cap, 3))

    for sweep in range(prm.sweeps):
        # ---- step 1: components given the indicators (compact the labels first)
        used, lab = np.unique(lab, return_inverse=True)
        lab = lab.astype(np.int64)
        k = used.size
        size = np.bincount(lab, minlength=k)
        if modified:
            n_k, d_k, c_k, _, p_k = tls_planes(x, lab, k, weights=w, scatter=S)
            r2 = om * residual2(x, lab, n_k, d_k, c_k, p_k)
            s_k = sample_precision(lab, k, size, tau * r2, beta[0], wv[0], gen, s_min)
            if nu > 0:  # the scale-mixture weights of the Student-t residual
                tau = gen.gamma((nu + 1) / 2, 2.0 / (nu + s_k[lab] * r2))
            # hyper-parameters w, beta (eqs 10-11, 10-12)
            wv[0] = gamma_shape_rate(
                (k * beta[0] + 1) / 2, (1 / var_r + beta[0] * s_k.sum()) / 2, gen
            )
            beta[0] = sample_beta(float(beta[0]), s_k, float(wv[0]), gen)
            if prm.merge:  # greedy merges under the new hyper-parameters, then refit
                merged = merge_step(
                    x, lab, w, S, om * tau, float(beta[0]), float(wv[0]), alpha,
                    prm.grow_angle, prm.grow_offset,
                )  # fmt: skip
                if merged.max() + 1 < k:
                    lab = merged
                    k = int(lab.max()) + 1
                    size = np.bincount(lab, minlength=k)
                    n_k, d_k, c_k, _, p_k = tls_planes(x, lab, k, weights=w, scatter=S)
                    r2 = om * residual2(x, lab, n_k, d_k, c_k, p_k)
                    s_k = sample_precision(lab, k, size, tau * r2, beta[0], wv[0], gen, s_min)
            ll = float(log_residual_density(r2, s_k[lab], om, nu).sum())
        else:
            xsum = np.stack([np.bincount(lab, weights=x[:, d], minlength=k) for d in range(3)], 1)
            xbar = xsum.astype(np.float64) / size[:, None]
            sk = prec[used] if sweep else np.tile(1.0 / var_x, (k, 1))
            pm = 1.0 / (size[:, None] * sk + gam)
            mean = (xbar * size[:, None] * sk + lam * gam) * pm
            mu_k = mean + np.sqrt(pm) * gen.standard_normal((k, 3))
            e2 = np.stack(
                [
                    np.bincount(lab, weights=(x[:, d] - mu_k[lab, d]) ** 2, minlength=k)
                    for d in range(3)
                ],
                1,
            )
            s_k = gamma_shape_rate((beta + size[:, None]) / 2, (beta * wv + e2) / 2, gen)
            s_k = np.maximum(s_k, 1e-300)
            # hyper-parameters lambda, gamma, w, beta per axis (eqs 10-5, 10-6, 10-11, 10-12)
            pl_ = 1.0 / (1.0 / var_x + k * gam)
            lam = (mu_x / var_x + gam * mu_k.sum(axis=0)) * pl_ + np.sqrt(
                pl_
            ) * gen.standard_normal(3)
            gam = gamma_shape_rate((k + 1) / 2, (var_x + ((mu_k - lam) ** 2).sum(axis=0)) / 2, gen)
            wv = gamma_shape_rate(
                (k * beta + 1) / 2, (1 / var_x + beta * s_k.sum(axis=0)) / 2, gen
            )
            beta = np.array(
                [sample_beta(float(beta[d]), s_k[:, d], float(wv[d]), gen) for d in range(3)]
            )
            ll = float(
                (
                    0.5 * np.log(s_k[lab]) - 0.5 * s_k[lab] * (x - mu_k[lab]) ** 2 - 0.5 * LOG_2PI
                ).sum()
            )
        alpha = sample_alpha(alpha, k, N, gen)
        loglik[sweep] = ll
        ktrace[sweep] = k
        atrace[sweep] = alpha
        if sweep >= prm.burn_in and (sweep - prm.burn_in) % prm.thin == 0:
            score = ll + crp_logprior(size.astype(np.float64), alpha, N)
            if best is None or score > best[0]:
                best = (score, sweep, lab.copy())
                if modified:  # the state the merges scored with (no draw: the stream is kept)
                    best_state = (float(beta[0]), float(wv[0]), tau.copy())
        if sweep == prm.sweeps - 1:
            break
        # ---- step 2: indicators given the components (eq 6-14)
        order = gen.permutation(N).astype(np.int64)
        uu = gen.uniform(size=N)
        cnt[:] = 0
        cnt[:k] = size
        if modified:
            nrm[:k] = np.nan_to_num(n_k)
            off[:k] = np.nan_to_num(d_k)
            cen[:k] = c_k
            pl[:] = False
            pl[:k] = p_k
            prec[:k, 0] = s_k
            # P(new) ~ alpha / D against the residual densities without their constant
            log_new = (
                math.log(alpha)
                - math.log(D)
                - log_residual_density(np.zeros(1), np.ones(1), np.ones(1), nu)[0]
            )
            # a new component's precision given its one member (residual 0): eq 10-8
            s_new = gen.gamma((beta[0] + 1) / 2, 2.0 / (beta[0] * wv[0]), size=N)
            new_mean = x[order][:, None, :]  # the one new choice: the observation itself
            new_prec = np.maximum(s_new, max(s_min, 1e-300))[:, None, None]
            indicator_sweep(
                True, x, om, nu, lab, cnt, cen, prec, nrm, off, pl, new_mean, new_prec,
                own_n, own_d, own_ok, log_new, order, uu,
            )  # fmt: skip
        else:
            mu[:k] = mu_k
            prec[:k] = s_k
            m = prm.aux
            aux_mu = lam + gen.standard_normal((N, m, 3)) / np.sqrt(gam)
            aux_s = np.maximum(gen.gamma(beta / 2, 2.0 / (beta * wv), size=(N, m, 3)), 1e-300)
            indicator_sweep(
                False, x, om, nu, lab, cnt, mu, prec, nrm, off, pl, aux_mu, aux_s,
                own_n, own_d, own_ok, math.log(alpha / m), order, uu,
            )  # fmt: skip
    assert best is not None
    _, map_sweep, lab = best
    if prm.split_gap > 0:
        lab = split_components(x, lab, float(prm.split_gap))
    return finish_result(
        x, lab, w, S, prm, loglik, ktrace, atrace, map_sweep, origin, state=best_state
    )


def finish_result(
    x: np.ndarray,
    lab: np.ndarray,
    w: np.ndarray,
    S: np.ndarray | None,
    prm: IgmmParams,
    loglik: np.ndarray,
    ktrace: np.ndarray,
    atrace: np.ndarray,
    map_sweep: int,
    origin: np.ndarray,
    *,
    state: tuple[float, float, np.ndarray | None] = (math.nan, math.nan, None),
) -> IgmmResult:
    """Relabel by total weight (largest first), fit the final planes, back to the
    input frame. ``state``: (beta, w, tau) of the MAP sweep (modified model)."""
    k = int(lab.max()) + 1
    W = np.bincount(lab, weights=w, minlength=k)
    size = np.bincount(lab, minlength=k)
    rank = np.lexsort((np.arange(k), -size, -W))  # heaviest first, ties by size then id
    new = np.empty(k, np.int64)
    new[rank] = np.arange(k)
    lab = new[lab]
    n, d, c, W, p = tls_planes(x, lab, k, weights=w, scatter=S)
    r2 = residual2(x, lab, n, d, c, p)
    size = np.bincount(lab, minlength=k)
    rms = np.sqrt(np.bincount(lab, weights=r2, minlength=k) / np.maximum(size, 1))
    c = c + origin
    d = d - (n * origin).sum(axis=1)
    n_sweeps = len(loglik)
    return IgmmResult(
        labels=lab,
        normal=n,
        offset=d,
        centre=c,
        weight=W,
        size=size.astype(np.int64),
        rms=rms,
        loglik=loglik[:n_sweeps],
        n_clusters=ktrace[:n_sweeps],
        alpha=atrace[:n_sweeps],
        map_sweep=int(map_sweep),
        beta=state[0],
        w=state[1],
        tau=state[2],
    )
