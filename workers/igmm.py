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
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

import numba
import numpy as np
from scipy.special import gammaln

from .errors import ParameterError, ShapeError
from .ransac_planes import _orient

__all__ = ["IgmmParams", "IgmmResult", "igmm", "split_components", "tls_planes"]

_MODELS = ("modified", "plain")
_STARTS = ("auto", "one", "own", "grown")
_LOG_2PI = math.log(2.0 * math.pi)


@dataclass(frozen=True)
class IgmmParams:
    """Parameters of the (modified) IGMM Gibbs sampler (Algorithm 6-1).

    model : {"modified", "plain"}, default "modified"
        ``"modified"``: residuals to the components' total-least-squares planes
        (eqs 6-15, 6-16); ``"plain"``: Rasmussen's residuals x - mu_j.
    sweeps : int, 1..100000, default 60
        Gibbs sweeps (each: step 1 then step 2 of Algorithm 6-1).
    burn_in : int, 0..sweeps-1, default 20
        Sweeps discarded before the maximum a-posteriori sample is taken.
    thin : int, 1..sweeps, default 1
        Every ``thin``-th sweep after the burn-in is a candidate sample.
    alpha : float, (0, 1e6], default 1.0
        Starting concentration (then sampled; 1/alpha ~ G(1, 1)).
    aux : int, 1..100, default 3
        Auxiliary components of Neal's algorithm 8 (plain model).
    start : {"auto", "one", "own", "grown"}, default "auto"
        The starting partition: ``"one"`` component (the thesis), each
        observation in its ``"own"``, or ``"grown"``: connected co-planar
        neighbours (patches within ``grow_radius`` whose normals differ by at
        most ``grow_angle`` and whose centres lie within ``grow_offset`` of the
        other's plane). ``"auto"`` is ``"grown"`` for the modified model when
        observations carry a scatter, else ``"one"``.
    grow_radius : float, metres, >= 0, default 0 (auto)
        Neighbour radius of the ``"grown"`` start; 0 = 3 x the median distance
        from a centre to its nearest other centre.
    grow_angle : float, degrees, (0, 90], default 5
    grow_offset : float, metres, > 0, default 0.05
    merge : bool, default True
        Modified model: after each sweep's step 1, join two components with
        planes within ``grow_angle`` of each other whenever that raises the
        posterior with the precisions integrated out (a greedy, MAP-seeking
        move; single-site Gibbs merges two halves of a plane only slowly, and
        never splits off a plane from one start component).
    nu : float, >= 0, default 0 (Gaussian)
        Modified model: degrees of freedom of a Student-t residual (a scale
        mixture of the thesis's Gaussian, each observation with its own
        precision factor tau_n ~ G(nu, 1), sampled in step 1). Patch centres
        carry errors of several sizes (near a scanner a patch's centre is off
        its plane by up to the range noise, far away by a tenth of it); a
        single Gaussian per plane answers that by splitting one plane into
        co-planar components of different precisions. 0 = the Gaussian.
    max_rms : float, metres, >= 0, default 0 (no bound)
        Modified model: the residual scale of a component is at most this,
        1 / sqrt(s_j) <= max_rms (the Gamma conditional of eq 10-8 truncated):
        a plane is thin. Without a bound, a few loose components (metres of
        residual) form in large jobs and soak up patches of many planes, and
        the heavier their share the looser the precision prior (beta) becomes.
    split_gap : float, metres, >= 0, default 0 (off)
        Locally delimited planes: the members of a component that no chain of
        members closer than ``split_gap`` joins become separate components (a
        facade and another building's coplanar facade down the street). The
        connectivity is computed on members thinned to one per cube of side
        ``split_gap / 4``, so it holds to within ``0.43 split_gap``.
    """

    model: str = "modified"
    sweeps: int = 60
    burn_in: int = 20
    thin: int = 1
    alpha: float = 1.0
    aux: int = 3
    start: str = "auto"
    grow_radius: float = 0.0
    grow_angle: float = 5.0
    grow_offset: float = 0.05
    merge: bool = True
    nu: float = 0.0
    max_rms: float = 0.0
    split_gap: float = 0.0

    def __post_init__(self) -> None:
        def integer(name: str, lo: int, hi: int) -> None:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or not lo <= v <= hi:
                raise ParameterError(f"IgmmParams.{name}={v!r} must be an integer in {lo}..{hi}")

        if self.model not in _MODELS:
            raise ParameterError(f"IgmmParams.model={self.model!r} must be one of {_MODELS}")
        if self.start not in _STARTS:
            raise ParameterError(f"IgmmParams.start={self.start!r} must be one of {_STARTS}")
        for name, lo, hi, lo_open in (
            ("grow_radius", 0.0, 1e6, False),
            ("grow_angle", 0.0, 90.0, True),
            ("grow_offset", 0.0, 1e6, True),
            ("split_gap", 0.0, 1e6, False),
            ("nu", 0.0, 1e6, False),
            ("max_rms", 0.0, 1e6, False),
        ):
            v = getattr(self, name)
            ok = isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
            if not ok or not ((lo < v) if lo_open else (lo <= v)) or v > hi:
                rng = f"{'(' if lo_open else '['}{lo:g}, {hi:g}]"
                raise ParameterError(f"IgmmParams.{name}={v!r} must be a number in {rng}")
        if not isinstance(self.merge, bool):
            raise ParameterError(f"IgmmParams.merge={self.merge!r} must be true or false")
        integer("sweeps", 1, 100_000)
        integer("burn_in", 0, int(self.sweeps) - 1)
        integer("thin", 1, int(self.sweeps))
        integer("aux", 1, 100)
        a = self.alpha
        if (
            isinstance(a, bool)
            or not isinstance(a, int | float)
            or not math.isfinite(a)
            or not 0 < a <= 1e6
        ):
            raise ParameterError(f"IgmmParams.alpha={a!r} must be a number in (0, 1e6]")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> IgmmParams:
        unknown = set(d) - {f.name for f in fields(cls)}
        if unknown:
            raise ParameterError(f"unknown IgmmParams keys {sorted(unknown)}")
        return cls(**d)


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

    @property
    def k(self) -> int:
        return int(self.size.size)


# --------------------------------------------------------------------- planes
def tls_planes(
    x: np.ndarray,
    labels: np.ndarray,
    k: int,
    *,
    weights: np.ndarray | None = None,
    scatter: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Total-least-squares plane of each group (eq 6-15's plane; thesis 3.3.2).

    The scatter of group j is sum_i w_i (S_i + (x_i - m_j)(x_i - m_j)^T) over its
    members, with S_i the members' own scatters (zero by default); the plane is
    the weighted centroid m_j and the scatter's smallest eigenvector.

    Parameters
    ----------
    x : (N, 3) float
    labels : (N,) int, 0..k-1
    k : int
    weights : (N,) float > 0, optional (default 1)
    scatter : (N, 3, 3) float, optional

    Returns
    -------
    normal (k, 3), offset (k,), centre (k, 3), weight (k,), planar (k,) bool
        ``planar`` is False where the scatter's middle eigenvalue is zero
        (fewer than three non-collinear members and no scatter): there the
        normal is NaN.
    """
    w = np.ones(len(x)) if weights is None else np.asarray(weights, dtype=np.float64)
    lab = np.asarray(labels, dtype=np.int64)
    W = np.bincount(lab, weights=w, minlength=k).astype(np.float64)
    Ws = np.maximum(W, 1e-300)
    sums = np.stack([np.bincount(lab, weights=w * x[:, d], minlength=k) for d in range(3)], 1)
    m = sums.astype(np.float64).reshape(k, 3) / Ws[:, None]
    r = x - m[lab]
    M = np.empty((k, 3, 3))
    for a in range(3):
        for b in range(a, 3):
            v = w * r[:, a] * r[:, b]
            if scatter is not None:
                v = v + w * scatter[:, a, b]
            M[:, a, b] = M[:, b, a] = np.bincount(lab, weights=v, minlength=k)
    ev, vec = np.linalg.eigh(M)
    n, _ = _orient(vec[:, :, 0], np.zeros(k))  # the patches' convention: n_z >= 0
    scale = np.maximum(ev[:, 2], 1e-300)
    planar = (ev[:, 1] > 1e-12 * scale) & (ev[:, 1] > 1e-18) & (W > 0)
    n = np.where(planar[:, None], n, np.nan)
    d = -(n * m).sum(axis=1)
    return n, d, m, W, planar


# ------------------------------------------------------------ slice sampling
def _slice_log(logf: Any, u0: float, rng: np.random.Generator, width: float = 1.0) -> float:
    """One slice-sampling update (Neal 2003, stepping out + shrinkage) of u with
    log density ``logf(u)``."""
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


def _sample_beta(beta: float, s: np.ndarray, w: float, rng: np.random.Generator) -> float:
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

    return math.exp(_slice_log(logf, math.log(beta), rng))


def _sample_alpha(alpha: float, k: int, n: int, rng: np.random.Generator) -> float:
    """alpha | k, N (Rasmussen eq 15; eq 10-14 times 1/alpha ~ G(1, 1)), on log alpha."""

    def logf(u: float) -> float:
        if u > 30 or u < -30:
            return -math.inf
        a = math.exp(u)
        return (k - 1.5) * u - 1 / (2 * a) + math.lgamma(a) - math.lgamma(n + a) + u

    return math.exp(_slice_log(logf, math.log(alpha), rng))


def _gamma_shape_rate(shape: Any, rate: Any, rng: np.random.Generator) -> Any:
    return rng.gamma(shape, 1.0 / np.asarray(rate))


# --------------------------------------------------------- step 2 (indicators)
@numba.njit(cache=True)
def _sweep_modified(
    x,
    om,
    lab,
    cnt,
    nrm,
    off,
    cen,
    planar,
    prec,
    own_n,
    own_d,
    own_ok,
    order,
    u,
    s_new,
    log_new,
    nu,
):  # pragma: no cover - compiled
    """Sequential indicator draws of the modified model (eq 6-14, P(new) ~ alpha / D).

    Components live in slots 0..cap-1; ``cnt[j] == 0`` marks a free slot.
    Returns the number of slots in use (the highest used slot + 1).
    """
    n_obs = x.shape[0]
    cap = cnt.shape[0]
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
    logp = np.empty(cap + 1)
    for ii in range(n_obs):
        i = order[ii]
        j0 = lab[i]
        cnt[j0] -= 1
        if cnt[j0] == 0:  # the singleton's component goes back to the pool
            p = pos[j0]
            last = active[na - 1]
            active[p] = last
            pos[last] = p
            pos[j0] = -1
            na -= 1
            free[nf] = j0
            nf += 1
        mx = log_new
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
            sp = prec[j] * om[i]
            if nu > 0:  # Student-t (the Gaussian's scale mixture), constants in log_new
                lp = (
                    math.log(cnt[j])
                    + 0.5 * math.log(sp)
                    - 0.5 * (nu + 1) * math.log1p(sp * t2 / nu)
                )
            else:
                lp = math.log(cnt[j]) + 0.5 * math.log(sp) - 0.5 * sp * t2
            logp[a] = lp
            if lp > mx:
                mx = lp
        tot = math.exp(log_new - mx)
        for a in range(na):
            logp[a] = math.exp(logp[a] - mx)
            tot += logp[a]
        r = u[ii] * tot
        pick = -1
        acc = 0.0
        for a in range(na):
            acc += logp[a]
            if r < acc:
                pick = active[a]
                break
        if pick < 0:  # a new component: the observation's own plane
            nf -= 1
            pick = free[nf]
            pos[pick] = na
            active[na] = pick
            na += 1
            planar[pick] = own_ok[i]
            for d in range(3):
                nrm[pick, d] = own_n[i, d]
                cen[pick, d] = x[i, d]
            off[pick] = own_d[i]
            prec[pick] = s_new[ii]
        lab[i] = pick
        cnt[pick] += 1
    return na


@numba.njit(cache=True)
def _sweep_plain(x, lab, cnt, mu, s, order, u, aux_mu, aux_s, log_a_m):  # pragma: no cover
    """Sequential indicator draws of the plain model, Neal's algorithm 8."""
    n_obs = x.shape[0]
    cap = cnt.shape[0]
    m = aux_mu.shape[1]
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
    amu = np.empty((m, 3))
    asg = np.empty((m, 3))
    for ii in range(n_obs):
        i = order[ii]
        j0 = lab[i]
        cnt[j0] -= 1
        for q in range(m):
            for d in range(3):
                amu[q, d] = aux_mu[ii, q, d]
                asg[q, d] = aux_s[ii, q, d]
        if cnt[j0] == 0:  # a singleton: its component is the first auxiliary one
            for d in range(3):
                amu[0, d] = mu[j0, d]
                asg[0, d] = s[j0, d]
            p = pos[j0]
            last = active[na - 1]
            active[p] = last
            pos[last] = p
            pos[j0] = -1
            na -= 1
            free[nf] = j0
            nf += 1
        mx = -math.inf
        for a in range(na + m):
            if a < na:
                j = active[a]
                lp = math.log(cnt[j])
                for d in range(3):
                    e = x[i, d] - mu[j, d]
                    lp += 0.5 * math.log(s[j, d]) - 0.5 * s[j, d] * e * e
            else:
                q = a - na
                lp = log_a_m
                for d in range(3):
                    e = x[i, d] - amu[q, d]
                    lp += 0.5 * math.log(asg[q, d]) - 0.5 * asg[q, d] * e * e
            logp[a] = lp
            if lp > mx:
                mx = lp
        tot = 0.0
        for a in range(na + m):
            logp[a] = math.exp(logp[a] - mx)
            tot += logp[a]
        r = u[ii] * tot
        pick = na + m - 1
        acc = 0.0
        for a in range(na + m):
            acc += logp[a]
            if r < acc:
                pick = a
                break
        if pick < na:
            j = active[pick]
        else:
            q = pick - na
            nf -= 1
            j = free[nf]
            pos[j] = na
            active[na] = j
            na += 1
            for d in range(3):
                mu[j, d] = amu[q, d]
                s[j, d] = asg[q, d]
        lab[i] = j
        cnt[j] += 1
    return na


# ------------------------------------------------------ start and merge moves
def _grown_start(
    x: np.ndarray, own_n: np.ndarray, own_d: np.ndarray, own_ok: np.ndarray, prm: IgmmParams
) -> np.ndarray:
    """Connected components of co-planar neighbouring observations (the "grown" start)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    N = x.shape[0]
    if N < 2:
        return np.zeros(N, np.int64)
    tree = cKDTree(x)
    r = float(prm.grow_radius)
    if r <= 0:
        dd, _ = tree.query(x, k=2)
        r = 3.0 * float(np.median(dd[:, 1]))
    pairs = tree.query_pairs(max(r, 1e-9), output_type="ndarray")
    if pairs.size == 0:
        return np.arange(N, dtype=np.int64)
    i, j = pairs[:, 0], pairs[:, 1]
    cos = np.abs((own_n[i] * own_n[j]).sum(axis=1))
    di = np.abs((x[i] * own_n[j]).sum(axis=1) + own_d[j])
    dj = np.abs((x[j] * own_n[i]).sum(axis=1) + own_d[i])
    ok = (
        own_ok[i]
        & own_ok[j]
        & (cos >= math.cos(math.radians(prm.grow_angle)))
        & (di <= prm.grow_offset)
        & (dj <= prm.grow_offset)
    )
    g = coo_matrix((np.ones(int(ok.sum())), (i[ok], j[ok])), shape=(N, N))
    _, lab = connected_components(g, directed=False)
    return lab.astype(np.int64)


def split_components(x: np.ndarray, labels: np.ndarray, gap: float) -> np.ndarray:
    """Split each group of ``labels`` into its parts joined by chains of members closer
    than ``gap`` (single linkage on members thinned to one per cube of side gap/4).

    Returns new labels 0..k'-1, the parts of a group numbered in the order of
    their first member.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    lab = np.asarray(labels, dtype=np.int64)
    N = lab.size
    if N == 0 or gap <= 0:
        return lab.copy()
    cell = gap / 4.0
    ijk = np.floor((x - x.min(axis=0)) / cell).astype(np.int64)
    dims = ijk.max(axis=0) + 1
    key = (lab * dims[0] + ijk[:, 0]) * dims[1] + ijk[:, 1]
    key = key * dims[2] + ijk[:, 2]
    ukey, first, inv = np.unique(key, return_index=True, return_inverse=True)
    rep = x[first]
    rep_lab = lab[first]
    # pairs of representatives of the same group within the gap
    tree = cKDTree(rep)
    pairs = tree.query_pairs(gap, output_type="ndarray")
    if pairs.size:
        same = rep_lab[pairs[:, 0]] == rep_lab[pairs[:, 1]]
        pairs = pairs[same]
    m = ukey.size
    g = coo_matrix(
        (np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])) if len(pairs) else ([], ([], [])),
        shape=(m, m),
    )
    _, comp = connected_components(g, directed=False)
    part = comp[inv.ravel()]
    _, first_of, new = np.unique(part, return_index=True, return_inverse=True)
    order = np.argsort(np.argsort(first_of, kind="stable"), kind="stable")
    return order[new.ravel()].astype(np.int64)


def _log_marginal(n: np.ndarray, sum_t2: np.ndarray, beta: float, w: float) -> np.ndarray:
    """log of prod_i N(t_i | 0, 1/s) integrated over s ~ G(beta, 1/w) (eq 10-7)."""
    a = beta / 2
    b = beta * w / 2
    return (
        gammaln(a + n / 2)
        - gammaln(a)
        + a * math.log(b)
        - (a + n / 2) * np.log(b + sum_t2 / 2)
        - n / 2 * _LOG_2PI
    )


def _moments(
    x: np.ndarray, lab: np.ndarray, k: int, w: np.ndarray, S: np.ndarray | None, om: np.ndarray
) -> tuple[np.ndarray, ...]:
    """Per component: count, and the precision-weighted sum om, sum om x, sum om x x^T
    (the residuals), and the weighted W, sum w x, sum w (x x^T + S) (the planes)."""
    iu = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]
    n = np.bincount(lab, minlength=k).astype(np.float64)
    so = np.bincount(lab, weights=om, minlength=k)
    sx = np.stack([np.bincount(lab, weights=om * x[:, d], minlength=k) for d in range(3)], 1)
    sxx = np.stack(
        [np.bincount(lab, weights=om * x[:, a] * x[:, b], minlength=k) for a, b in iu], 1
    )
    W = np.bincount(lab, weights=w, minlength=k)
    wx = np.stack([np.bincount(lab, weights=w * x[:, d], minlength=k) for d in range(3)], 1)
    wxx = np.stack(
        [
            np.bincount(
                lab,
                weights=w * (x[:, a] * x[:, b] + (S[:, a, b] if S is not None else 0.0)),
                minlength=k,
            )
            for a, b in iu
        ],
        1,
    )
    return n, so, sx, sxx, W, wx, wxx


def _sym(v: np.ndarray) -> np.ndarray:
    M = np.empty((v.shape[0], 3, 3))
    for q, (a, b) in enumerate([(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]):
        M[:, a, b] = M[:, b, a] = v[:, q]
    return M


def _plane_fit(
    n: np.ndarray,
    so: np.ndarray,
    sx: np.ndarray,
    sxx: np.ndarray,
    W: np.ndarray,
    wx: np.ndarray,
    wxx: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """TLS plane from moments, the centres' precision-weighted sum of squared plane
    distances, planar flag."""
    m = wx / np.maximum(W, 1e-300)[:, None]
    M = _sym(wxx) - W[:, None, None] * m[:, :, None] * m[:, None, :]
    ev, vec = np.linalg.eigh(M)
    nrm = vec[:, :, 0]
    d = -(nrm * m).sum(axis=1)
    Q = _sym(sxx)
    st2 = np.einsum("ki,kij,kj->k", nrm, Q, nrm) + 2 * d * (nrm * sx).sum(axis=1) + so * d * d
    planar = ev[:, 1] > 1e-12 * np.maximum(ev[:, 2], 1e-300)
    return nrm, np.maximum(st2, 0.0), planar


def _merge_step(
    x: np.ndarray,
    lab: np.ndarray,
    w: np.ndarray,
    S: np.ndarray | None,
    om: np.ndarray,
    beta: float,
    wv: float,
    alpha: float,
    prm: IgmmParams,
) -> np.ndarray:
    """Greedy merges of co-planar components that raise the collapsed posterior."""
    cos_max = math.cos(math.radians(prm.grow_angle))
    used, lab = np.unique(lab, return_inverse=True)
    lab = lab.astype(np.int64)
    mom = list(_moments(x, lab, used.size, w, S, om))  # additive: merged rows are sums
    for _ in range(100):
        k = mom[0].size
        if k < 2:
            return lab
        nrm, st2, planar = _plane_fit(*mom)
        cnt = mom[0]
        c = mom[5] / np.maximum(mom[4], 1e-300)[:, None]
        d = -(nrm * c).sum(axis=1)
        base = _log_marginal(cnt, st2, beta, wv)
        ia_l, ib_l = [], []
        idx = np.flatnonzero(planar)
        for lo in range(0, idx.size, 1024):
            a = idx[lo : lo + 1024]
            cos = np.abs(nrm[a] @ nrm[idx].T)
            da = np.abs(c[idx] @ nrm[a].T + d[a]).T  # centre of b to plane of a
            db = np.abs(c[a] @ nrm[idx].T + d[idx])
            ok = (cos >= cos_max) & (da <= 2 * prm.grow_offset) & (db <= 2 * prm.grow_offset)
            ok &= a[:, None] < idx[None, :]
            r, q = np.nonzero(ok)
            ia_l.append(a[r])
            ib_l.append(idx[q])
        if not ia_l:
            return lab
        ia = np.concatenate(ia_l)
        ib = np.concatenate(ib_l)
        if ia.size == 0:
            return lab
        um = [mom[q][ia] + mom[q][ib] for q in range(7)]
        _, st2u, _ = _plane_fit(*um)
        na, nb = cnt[ia], cnt[ib]
        score = (
            _log_marginal(na + nb, st2u, beta, wv)
            - base[ia]
            - base[ib]
            + gammaln(na + nb)
            - gammaln(na)
            - gammaln(nb)
            - math.log(alpha)
        )
        good = np.flatnonzero(score > 0)
        if good.size == 0:
            return lab
        good = good[np.argsort(-score[good], kind="stable")]
        taken = np.zeros(k, dtype=bool)
        target = np.arange(k)
        for e in good.tolist():
            ja, jb = int(ia[e]), int(ib[e])
            if taken[ja] or taken[jb]:
                continue
            taken[ja] = taken[jb] = True
            target[jb] = ja
        _, comp = np.unique(target, return_inverse=True)
        comp = comp.astype(np.int64)
        lab = comp[lab]
        k_new = int(comp.max()) + 1
        mom = [
            np.stack(
                [np.bincount(comp, weights=m[:, q], minlength=k_new) for q in range(m.shape[1])], 1
            )
            if m.ndim == 2
            else np.bincount(comp, weights=m, minlength=k_new)
            for m in mom
        ]
    return lab


# ---------------------------------------------------------------- the sampler
def _check_inputs(
    x: Any, weights: Any, scatter: Any
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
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


def _residual2(
    x: np.ndarray, lab: np.ndarray, n: np.ndarray, d: np.ndarray, c: np.ndarray, pl: np.ndarray
) -> np.ndarray:
    """Squared residual of each observation to its component (|t|^2, or |x - c|^2)."""
    t = (x * np.nan_to_num(n[lab])).sum(axis=1) + np.nan_to_num(d[lab])
    e = ((x - c[lab]) ** 2).sum(axis=1)
    return np.where(pl[lab], t * t, e)


def _sample_precision(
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
    truncated to s_j >= ``s_min`` (by the inverse CDF) when ``s_min`` > 0."""
    sr2 = np.bincount(lab, weights=r2, minlength=k)
    shape = (beta + size) / 2
    rate = (beta * w + sr2) / 2
    if s_min <= 0:
        s = _gamma_shape_rate(shape, rate, gen)
        return np.maximum(s, 1e-300)
    from scipy.special import gammainc, gammaincinv

    lo = gammainc(shape, s_min * rate)  # P(s < s_min)
    u = lo + (1.0 - lo) * gen.uniform(size=k)
    s = gammaincinv(shape, np.minimum(u, 1.0 - 1e-16)) / rate
    s = np.where(np.isfinite(s) & (s >= s_min), s, s_min)  # lo -> 1: the bound itself
    return np.maximum(s, 1e-300)


def _log_residual_density(r2: np.ndarray, s: np.ndarray, om: np.ndarray, nu: float) -> np.ndarray:
    """log density of residuals (``r2`` = om t^2): Gaussian, or Student-t with nu dof."""
    if nu <= 0:
        return 0.5 * np.log(s * om) - 0.5 * s * r2 - 0.5 * _LOG_2PI
    c = math.lgamma((nu + 1) / 2) - math.lgamma(nu / 2) - 0.5 * math.log(nu * math.pi)
    return c + 0.5 * np.log(s * om) - (nu + 1) / 2 * np.log1p(s * r2 / nu)


def _crp_logprior(sizes: np.ndarray, alpha: float, n: int) -> float:
    """log p(c | alpha) of the Chinese restaurant (eq 10-14 in the limit k -> inf)."""
    k = sizes.size
    return float(
        k * math.log(alpha) + gammaln(sizes).sum() + math.lgamma(alpha) - math.lgamma(n + alpha)
    )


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
    x, w, S = _check_inputs(x, weights, scatter)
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
        lab = _grown_start(x, own_n, own_d, own_ok, prm)
    elif start == "one":
        lab = np.zeros(N, np.int64)
    else:
        lab = np.arange(N, dtype=np.int64)
    alpha = float(prm.alpha)
    # hyper-parameters (scalars for the modified model's 1-D residual, per axis for plain)
    if modified:
        n0, d0, c0, _, p0 = tls_planes(x, np.zeros(N, np.int64), 1, weights=w, scatter=S)
        var_r = max(
            float((om * _residual2(x, np.zeros(N, np.int64), n0, d0, c0, p0)).mean()), 1e-12
        )
        # w, the residual variance scale (s_j has mean 1/w), starts at the start
        # partition's pooled within-component residual variance: started at var_r (one
        # plane for everything) the first sweep's precisions are so loose that close
        # parallel planes (a facade and its window panes) merge, and Gibbs never splits
        k0 = int(lab.max()) + 1
        n_s, d_s, c_s, _, p_s = tls_planes(x, lab, k0, weights=w, scatter=S)
        multi = np.bincount(lab, minlength=k0)[lab] > 1  # a singleton's residual is 0
        r2_s = om * _residual2(x, lab, n_s, d_s, c_s, p_s)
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
            r2 = om * _residual2(x, lab, n_k, d_k, c_k, p_k)
            s_k = _sample_precision(lab, k, size, tau * r2, beta[0], wv[0], gen, s_min)
            if nu > 0:  # the scale-mixture weights of the Student-t residual
                tau = gen.gamma((nu + 1) / 2, 2.0 / (nu + s_k[lab] * r2))
            # hyper-parameters w, beta (eqs 10-11, 10-12)
            wv[0] = _gamma_shape_rate(
                (k * beta[0] + 1) / 2, (1 / var_r + beta[0] * s_k.sum()) / 2, gen
            )
            beta[0] = _sample_beta(float(beta[0]), s_k, float(wv[0]), gen)
            if prm.merge:  # greedy merges under the new hyper-parameters, then refit
                merged = _merge_step(
                    x, lab, w, S, om * tau, float(beta[0]), float(wv[0]), alpha, prm
                )
                if merged.max() + 1 < k:
                    lab = merged
                    k = int(lab.max()) + 1
                    size = np.bincount(lab, minlength=k)
                    n_k, d_k, c_k, _, p_k = tls_planes(x, lab, k, weights=w, scatter=S)
                    r2 = om * _residual2(x, lab, n_k, d_k, c_k, p_k)
                    s_k = _sample_precision(lab, k, size, tau * r2, beta[0], wv[0], gen, s_min)
            ll = float(_log_residual_density(r2, s_k[lab], om, nu).sum())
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
            s_k = _gamma_shape_rate((beta + size[:, None]) / 2, (beta * wv + e2) / 2, gen)
            s_k = np.maximum(s_k, 1e-300)
            # hyper-parameters lambda, gamma, w, beta per axis (eqs 10-5, 10-6, 10-11, 10-12)
            pl_ = 1.0 / (1.0 / var_x + k * gam)
            lam = (mu_x / var_x + gam * mu_k.sum(axis=0)) * pl_ + np.sqrt(
                pl_
            ) * gen.standard_normal(3)
            gam = _gamma_shape_rate(
                (k + 1) / 2, (var_x + ((mu_k - lam) ** 2).sum(axis=0)) / 2, gen
            )
            wv = _gamma_shape_rate(
                (k * beta + 1) / 2, (1 / var_x + beta * s_k.sum(axis=0)) / 2, gen
            )
            beta = np.array(
                [_sample_beta(float(beta[d]), s_k[:, d], float(wv[d]), gen) for d in range(3)]
            )
            ll = float(
                (
                    0.5 * np.log(s_k[lab]) - 0.5 * s_k[lab] * (x - mu_k[lab]) ** 2 - 0.5 * _LOG_2PI
                ).sum()
            )
        alpha = _sample_alpha(alpha, k, N, gen)
        loglik[sweep] = ll
        ktrace[sweep] = k
        atrace[sweep] = alpha
        if sweep >= prm.burn_in and (sweep - prm.burn_in) % prm.thin == 0:
            score = ll + _crp_logprior(size.astype(np.float64), alpha, N)
            if best is None or score > best[0]:
                best = (score, sweep, lab.copy())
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
                - _log_residual_density(np.zeros(1), np.ones(1), np.ones(1), nu)[0]
            )
            # a new component's precision given its one member (residual 0): eq 10-8
            s_new = gen.gamma((beta[0] + 1) / 2, 2.0 / (beta[0] * wv[0]), size=N)
            _sweep_modified(
                x, om, lab, cnt, nrm, off, cen, pl, prec[:, 0], own_n, own_d, own_ok, order, uu,
                np.maximum(s_new, max(s_min, 1e-300)), log_new, nu,
            )  # fmt: skip
        else:
            mu[:k] = mu_k
            prec[:k] = s_k
            m = prm.aux
            aux_mu = lam + gen.standard_normal((N, m, 3)) / np.sqrt(gam)
            aux_s = np.maximum(gen.gamma(beta / 2, 2.0 / (beta * wv), size=(N, m, 3)), 1e-300)
            _sweep_plain(x, lab, cnt, mu, prec, order, uu, aux_mu, aux_s, math.log(alpha / m))
    assert best is not None
    _, map_sweep, lab = best
    if prm.split_gap > 0:
        lab = split_components(x, lab, float(prm.split_gap))
    return _finish(x, lab, w, S, prm, loglik, ktrace, atrace, map_sweep, origin)


def _finish(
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
) -> IgmmResult:
    """Relabel by total weight (largest first), fit the final planes, back to the
    input frame."""
    k = int(lab.max()) + 1
    W = np.bincount(lab, weights=w, minlength=k)
    size = np.bincount(lab, minlength=k)
    rank = np.lexsort((np.arange(k), -size, -W))  # heaviest first, ties by size then id
    new = np.empty(k, np.int64)
    new[rank] = np.arange(k)
    lab = new[lab]
    n, d, c, W, p = tls_planes(x, lab, k, weights=w, scatter=S)
    r2 = _residual2(x, lab, n, d, c, p)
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
    )
