"""Step 2 of the IGMM's Gibbs sweep: the indicators given the components (thesis 6.3).

Eqs 6-13, 6-14 (Algorithm 6-1), one observation at a time in a random order,
each draw changing the counts the next one sees (so a compiled sequential loop)::

    P(c_n = j)   ~ N_{-n,j} / (N - 1 + alpha) * p(x_n | theta_j)
    P(c_n = new) ~ alpha / (N - 1 + alpha) * integral p(x_n | theta) dG0(theta)

One kernel, :func:`indicator_sweep`, serves both models of :mod:`workers.igmm`;
they differ in two small pieces, each its own compiled helper:

* p(x_n | theta_j): the modified model's residual is the point-to-plane
  distance t (eq 6-16; the distance to the centroid while a component has no
  plane) with precision s_j om_n, Gaussian or Student-t
  (:func:`_log_weights_plane`); the plain model's is x - mu_j per axis with a
  diagonal precision (eq 10-1, :func:`_log_gauss_axes`);
* the new-component choices: the modified model has one, of weight
  alpha / D (the integral over G0, a uniform normal and an offset uniform over
  the data's extent D), which takes the observation's own plane and a precision
  drawn given it alone; the plain model has Neal's (2000) algorithm 8: ``m``
  auxiliary components drawn from the prior, each of weight alpha / m (a
  singleton's own component is the first of them).

Components live in slots 0..cap-1 (``cnt[j] == 0``: a free slot); a component
emptied by the draw goes back to the pool. The random draws (the order, one
uniform per observation, the new choices) come from the caller, so the same
seed gives the same labels.
"""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = ["indicator_sweep"]


@numba.njit(cache=True, inline="always")
def _log_weights_plane(
    logp, active, na, cnt, x, i, nrm, off, cen, planar, prec, om_i, nu
):  # pragma: no cover - compiled
    """logp[a] = log N_j + log p(x_i | component j = active[a]) of the modified model
    without its constants, for a < na: residual t^2 to the plane (|x - centroid|^2
    without one), precision s_j om_i, Gaussian (``nu`` = 0) or Student-t.

    A loop over the components (not one call per component) so that the
    compiled kernel's inner loop stays as tight as a hand-written one."""
    for a in range(na):
        j = active[a]
        if planar[j]:
            t = nrm[j, 0] * x[i, 0] + nrm[j, 1] * x[i, 1] + nrm[j, 2] * x[i, 2] + off[j]
            t2 = t * t
        else:
            t2 = 0.0
            for d in range(3):
                e = x[i, d] - cen[j, d]
                t2 += e * e
        sp = prec[j, 0] * om_i
        if nu > 0:  # Student-t (the Gaussian's scale mixture), constants in log_new
            lp = math.log(cnt[j]) + 0.5 * math.log(sp) - 0.5 * (nu + 1) * math.log1p(sp * t2 / nu)
        else:
            lp = math.log(cnt[j]) + 0.5 * math.log(sp) - 0.5 * sp * t2
        logp[a] = lp


@numba.njit(cache=True, inline="always")
def _log_gauss_axes(lp, x, i, mu, s, j):  # pragma: no cover - compiled
    """``lp`` + log p(x_i | mu_j, s_j) of the plain model without its constant:
    a Gaussian per axis (diagonal precision)."""
    for d in range(3):
        e = x[i, d] - mu[j, d]
        lp += 0.5 * math.log(s[j, d]) - 0.5 * s[j, d] * e * e
    return lp


@numba.njit(cache=True, inline="always")
def _choose(logp, n, new_first, u):  # pragma: no cover - compiled
    """The choice 0..n-1 drawn with probabilities proportional to exp(logp[:n]).

    ``u`` is a uniform in [0, 1). The choices are searched in order, the last one
    taken when rounding leaves ``u`` beyond them all. ``new_first``: the last
    choice (the modified model's one new component) is summed into the total
    before the others and not searched (the order of the sums the modified
    model has always used; the plain model sums in order). ``logp`` is
    overwritten with the unnormalised weights.
    """
    mx = -math.inf
    for a in range(n):
        if logp[a] > mx:
            mx = logp[a]
    tot = 0.0
    m = n
    if new_first:
        m = n - 1
        tot = math.exp(logp[m] - mx)
    for a in range(m):
        logp[a] = math.exp(logp[a] - mx)
        tot += logp[a]
    r = u * tot
    acc = 0.0
    for a in range(m):
        acc += logp[a]
        if r < acc:
            return a
    return n - 1


@numba.njit(cache=True)
def indicator_sweep(
    modified,
    x,
    om,
    nu,
    lab,
    cnt,
    mean,
    prec,
    nrm,
    off,
    planar,
    new_mean,
    new_prec,
    own_n,
    own_d,
    own_ok,
    log_new,
    order,
    u,
):  # pragma: no cover - compiled; tested through workers.igmm
    """One sequential pass of indicator draws (eq 6-14) over all observations.

    Parameters
    ----------
    modified : bool
        The modified model (plane residuals) or the plain one (Rasmussen's).
    x : (N, 3) float64
        Observations.
    om : (N,) float64
        Relative precision of each observation (modified; plain: unused).
    nu : float
        Student-t degrees of freedom, 0 = Gaussian (modified).
    lab : (N,) int64
        Slot of each observation; updated in place.
    cnt : (cap,) int64
        Members of each slot; updated in place.
    mean : (cap, 3) float64
        Centroid (modified) or mean mu_j (plain) of each slot.
    prec : (cap, dim) float64
        Precision s_j of each slot: dim 1 (modified) or 3 (plain, per axis).
    nrm, off, planar : (cap, 3), (cap,), (cap,) bool
        Plane of each slot (modified; plain: unused).
    new_mean, new_prec : (N, m, 3), (N, m, dim) float64
        The new-component choices of the ii-th draw: the plain model's ``m``
        auxiliary components from the prior; the modified model's one (m = 1),
        the observation itself and its precision given it alone.
    own_n, own_d, own_ok : (N, 3), (N,), (N,) bool
        Each observation's own plane, a new component's plane (modified).
    log_new : float
        Log weight of a new choice without its density's constants: modified
        log(alpha / D) - log N(0 | 0, 1), plain log(alpha / m) (the density of
        the auxiliary component is added).
    order : (N,) int64
        The observations in the order of the draws.
    u : (N,) float64
        A uniform in [0, 1) per draw.

    Returns
    -------
    int
        Components in use after the sweep. New components fill the free slots;
        slot contents (``mean``, ``prec``, ``nrm``, ``off``, ``planar``) are
        written for them.
    """
    n_obs = x.shape[0]
    cap = cnt.shape[0]
    m = new_mean.shape[1]
    dim = prec.shape[1]
    # the slots in use (``active``, ``pos`` their places in it) and the free ones
    active = np.empty(cap, np.int64)
    pos = np.full(cap, -1, np.int64)
    na = 0
    free = np.empty(cap, np.int64)
    nf = 0
    for j in range(cap - 1, -1, -1):
        if cnt[j] > 0:
            pos[j] = na
            active[na] = j
            na += 1
        else:
            free[nf] = j
            nf += 1
    logp = np.empty(cap + m)
    opt_mean = np.empty((m, 3))
    opt_prec = np.empty((m, dim))
    for ii in range(n_obs):
        i = order[ii]
        j0 = lab[i]
        cnt[j0] -= 1
        for q in range(m):
            for d in range(3):
                opt_mean[q, d] = new_mean[ii, q, d]
            for d in range(dim):
                opt_prec[q, d] = new_prec[ii, q, d]
        if cnt[j0] == 0:  # the singleton's component goes back to the pool
            if not modified:  # ... as the first auxiliary component (Neal's algorithm 8)
                for d in range(3):
                    opt_mean[0, d] = mean[j0, d]
                for d in range(dim):
                    opt_prec[0, d] = prec[j0, d]
            p = pos[j0]
            last = active[na - 1]
            active[p] = last
            pos[last] = p
            pos[j0] = -1
            na -= 1
            free[nf] = j0
            nf += 1
        # log weights: the na components in use, then the m new choices
        if modified:
            _log_weights_plane(
                logp, active, na, cnt, x, i, nrm, off, mean, planar, prec, om[i], nu
            )
            for q in range(m):
                logp[na + q] = log_new
        else:
            for a in range(na):
                j = active[a]
                logp[a] = _log_gauss_axes(math.log(cnt[j]), x, i, mean, prec, j)
            for q in range(m):
                logp[na + q] = _log_gauss_axes(log_new, x, i, opt_mean, opt_prec, q)
        pick = _choose(logp, na + m, modified, u[ii])
        if pick < na:
            j = active[pick]
        else:  # a new component in a free slot
            q = pick - na
            nf -= 1
            j = free[nf]
            pos[j] = na
            active[na] = j
            na += 1
            for d in range(3):
                mean[j, d] = opt_mean[q, d]
            for d in range(dim):
                prec[j, d] = opt_prec[q, d]
            if modified:  # the observation's own plane
                planar[j] = own_ok[i]
                for d in range(3):
                    nrm[j, d] = own_n[i, d]
                off[j] = own_d[i]
        lab[i] = j
        cnt[j] += 1
    return na
