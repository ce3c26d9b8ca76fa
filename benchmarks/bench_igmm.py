"""Plane patches into planes (thesis ch. 6): modified IGMM, plain IGMM, scikit-learn's BGM.

The three on the same synthetic patches: the modified IGMM with the pipeline's
settings, the plain IGMM and scikit-learn's variational Dirichlet-process
mixture (BayesianGaussianMixture).

    .venv/bin/python benchmarks/bench_igmm.py [--sizes 5000 22618 100000]
        [--density 0.25] [--bgm-max 100000] [--no-plain] [--no-bgm] [--seed 0] [--json OUT]

The scene (numpy only, seed ``--seed``) is a city of box buildings on one
horizontal ground plane. Buildings stand one per 48 m x 48 m cell of a square
grid, each turned by a random angle, with sides of 8-30 m and heights of 6-25 m
(at least 4 m of street between two footprints); every wall and every roof is a
true plane, the ground (outside the footprints) is one true plane. Buildings are
added until the planes' area at ``--density`` patches per m^2 holds the
requested patches; 98 % of the patches are then spread over the planes in
proportion to their areas (a multinomial draw), each one like a patch that
RANSAC returns for a division of a 400 x 400 grid:

* centre uniform on its face, moved along the true normal by N(0, 2 mm) and,
  for 30 % of the patches (near a scanner), by another N(0, 8 mm);
* normal: the true normal tilted by a small random angle (a tangent offset
  N(0, 0.3 deg) on each of two axes);
* a rectangle with sides U(0.3, 1) m at a random angle in the patch's plane;
* inliers log-uniform in 10..300 (the IGMM's weights);
* RMS residual 5 mm (15 mm for the noisy 30 %), times U(0.8, 1.2);
* scatter (the IGMM's scatter) = (side1^2 / 12) u u^T + (side2^2 / 12) v v^T +
  rms^2 n n^T, with u, v the rectangle's sides and n the patch normal
  (``pipeline.planes.patch_scatter``'s recipe).

The other 2 % are stray patches (vegetation): centres uniform in the scene's
bounding box, random normals, RMS 30 mm. Truth: plane id per patch, -1 stray.

Measured for each size, in the same run (after a warm-up that compiles the
numba kernels on a tiny input):

1. **modified IGMM** with the pipeline's settings (``[planes]`` defaults:
   ``PlanesConfig().igmm_params()``: sweeps 60, burn-in 20, nu 2, max_rms 0.05 m,
   split_gap 12 m),
   weights = inliers, scatter = the patches' second moments, rng 0);
2. **plain IGMM**: the same parameters with ``model="plain"`` (what
   ``[planes] method = "plain"`` runs: Rasmussen's residuals on the centres;
   the weights and scatters are passed too, the split at 12 m applies);
3. **BayesianGaussianMixture** (scikit-learn, variational inference) with a
   ``dirichlet_process`` weight prior, ``n_components = min(2 x true planes,
   200)`` (a truncation; above 100 true planes it cannot give every plane a
   component), full covariances, ``max_iter=200``, ``random_state=0`` on the
   same centres (xyz only: it takes neither weights nor scatters). Above
   ``--bgm-max`` patches it is fitted on a random subsample of ``--bgm-max``
   patches (seed 0) and then predicts all of them; the table says so.

Reported per method: wall seconds (fit and labels), seconds per sweep (total /
sweeps; BGM: per EM iteration), sweeps to converge, clusters of >= 3 patches
against the true planes of >= 3 patches, and the adjusted Rand index over the
patches with a true plane (stray patches left out; every cluster id counts as
it is, small clusters included). Below each table: the same ARI over the
building faces' patches only (the ground, one plane with more than half of the
patches, dominates the pair counts of the ARI), the cluster counts of the IGMM
traces (before the 12 m split), and the 1-minute load average when the size
started (the machine is shared and has 2 cores: read the ratios, measured in
the same run, rather than the seconds). The IGMM's sweeps run on one core;
scikit-learn's BLAS may use both.

**Sweeps to converge** (IGMM): with K_s the clusters after sweep s (s = 1..S)
and M the median of K over the last half of the sweeps (s > S // 2), the
smallest s such that |K_t - M| <= max(0.05 M, 1) for every t >= s. (The
tolerance is at least one cluster so that a trace of a few clusters is not
called unconverged by a single cluster.) BGM: its EM iterations ``n_iter_``
(and whether it met its tolerance).

Goal (issue 7): 22,618 patches cluster in under 60 s (the modified IGMM, with
the pipeline's settings). The exit code is 0 as long as it runs; a PASS/FAIL
line says.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from _common import code_version  # noqa: E402 (benchmarks/ is the script's folder)

CELL = 48.0  # m, one building per grid cell
STREET = 4.0  # m, least gap between two footprints
STRAY = 0.02
NOISY = 0.30
GOAL_PATCHES = 22_618
GOAL_SECONDS = 60.0


# ------------------------------------------------------------------ the scene
def _basis(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors spanning the plane of each unit normal (rows)."""
    a = np.where(np.abs(n[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    t1 = np.cross(n, a)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    return t1, np.cross(n, t1)


def _buildings(rng: np.random.Generator, nb: int) -> list[dict[str, Any]]:
    """``nb`` boxes, one per grid cell (row-major on a square-ish grid)."""
    cols = math.ceil(math.sqrt(nb))
    out = []
    for i in range(nb):
        a, b = rng.uniform(8.0, 30.0, 2)
        h = rng.uniform(6.0, 25.0)
        th = rng.uniform(0.0, math.pi)
        c, s = math.cos(th), math.sin(th)
        ex = 0.5 * (a * abs(c) + b * abs(s))  # half-extents of the turned footprint
        ey = 0.5 * (a * abs(s) + b * abs(c))
        jx = max(CELL / 2 - ex - STREET / 2, 0.0)
        jy = max(CELL / 2 - ey - STREET / 2, 0.0)
        r, q = divmod(i, cols)
        cx = (q + 0.5) * CELL + rng.uniform(-jx, jx)
        cy = (r + 0.5) * CELL + rng.uniform(-jy, jy)
        out.append({"cell": (r, q), "centre": np.array([cx, cy]), "a": a, "b": b, "h": h,
                    "axes": np.array([[c, s], [-s, c]])})  # fmt: skip
    return out


def _faces(bld: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Every building's walls and roof as rectangles: origin o, edges e1, e2 (3-D)."""
    faces = []
    for B in bld:
        u, v = B["axes"]
        ha, hb = B["a"] / 2, B["b"] / 2
        corners = [B["centre"] + sa * ha * u + sb * hb * v
                   for sa, sb in ((-1, -1), (1, -1), (1, 1), (-1, 1))]  # fmt: skip
        up = np.array([0.0, 0.0, B["h"]])
        for k in range(4):
            p, q = corners[k], corners[(k + 1) % 4]
            faces.append({"o": np.r_[p, 0.0], "e1": np.r_[q - p, 0.0], "e2": up})
        o = corners[0]
        faces.append({"o": np.r_[o, B["h"]], "e1": np.r_[B["a"] * u, 0.0],
                      "e2": np.r_[B["b"] * v, 0.0]})  # fmt: skip
    return faces


def _layout(n_planar: int, density: float, seed: int) -> tuple[list, list, float]:
    """Add buildings until the planes' area holds ``n_planar`` patches at ``density``
    (the same stream of building draws whatever their number)."""
    nb = 0
    while True:
        nb += 1
        bld = _buildings(np.random.default_rng(seed), nb)
        faces = _faces(bld)
        cols = math.ceil(math.sqrt(nb))
        rows = math.ceil(nb / cols)
        ground = rows * cols * CELL * CELL - sum(B["a"] * B["b"] for B in bld)
        walls = sum(float(np.linalg.norm(np.cross(f["e1"], f["e2"]))) for f in faces)
        if (ground + walls) * density >= n_planar:
            return bld, faces, ground


def make_patches(n: int, density: float, seed: int) -> dict[str, Any]:
    """A synthetic city's plane patches: centres, normals, inliers, scatters, truth."""
    rng = np.random.default_rng(seed)
    n_stray = round(STRAY * n)
    n_planar = n - n_stray
    bld, faces, ground_area = _layout(n_planar, density, int(rng.integers(2**31)))
    cols = math.ceil(math.sqrt(len(bld)))
    rows = math.ceil(len(bld) / cols)
    areas = np.array(
        [ground_area] + [float(np.linalg.norm(np.cross(f["e1"], f["e2"]))) for f in faces]
    )
    counts = rng.multinomial(n_planar, areas / areas.sum())
    # plane 0: the ground (outside the footprints); planes 1..: the faces
    P, N, T = [], [], []
    m = int(counts[0])
    who = np.full((rows, cols), -1, np.int64)  # the building in each grid cell
    for i, B in enumerate(bld):
        who[B["cell"]] = i
    cen = np.array([B["centre"] for B in bld])
    axes = np.array([B["axes"] for B in bld])
    half = np.array([[B["a"] / 2, B["b"] / 2] for B in bld])
    got = np.zeros((0, 2))
    while got.shape[0] < m:  # uniform on the ground, outside the footprints
        xy = rng.uniform([0.0, 0.0], [cols * CELL, rows * CELL], (2 * m + 16, 2))
        q = np.minimum((xy[:, 0] // CELL).astype(np.int64), cols - 1)
        r = np.minimum((xy[:, 1] // CELL).astype(np.int64), rows - 1)
        b = who[r, q]
        bi = np.maximum(b, 0)
        loc = np.einsum("pij,pj->pi", axes[bi], xy - cen[bi])
        inside = (b >= 0) & (np.abs(loc) <= half[bi]).all(axis=1)
        got = np.vstack([got, xy[~inside]])
    P.append(np.c_[got[:m], np.zeros(m)])
    N.append(np.tile([0.0, 0.0, 1.0], (m, 1)))
    T.append(np.zeros(m, np.int64))
    for j, f in enumerate(faces, start=1):
        m = int(counts[j])
        st = rng.uniform(size=(m, 2))
        P.append(f["o"] + st[:, :1] * f["e1"] + st[:, 1:] * f["e2"])
        nv = np.cross(f["e1"], f["e2"])
        N.append(np.tile(nv / np.linalg.norm(nv), (m, 1)))
        T.append(np.full(m, j, np.int64))
    c = np.concatenate(P)
    n_true = np.concatenate(N)
    truth = np.concatenate(T)
    # patch errors: centre along the normal, tilt of the normal
    noisy = rng.uniform(size=n_planar) < NOISY
    dn = rng.normal(0.0, 0.002, n_planar) + noisy * rng.normal(0.0, 0.008, n_planar)
    c = c + dn[:, None] * n_true
    t1, t2 = _basis(n_true)
    tilt = np.radians(0.3) * rng.standard_normal((n_planar, 2))
    nrm = n_true + tilt[:, :1] * t1 + tilt[:, 1:] * t2
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    rms = np.where(noisy, 0.015, 0.005) * rng.uniform(0.8, 1.2, n_planar)
    # stray patches in the bounding box
    lo, hi = c.min(axis=0), c.max(axis=0)
    cs = rng.uniform(lo, hi, (n_stray, 3))
    ns = rng.standard_normal((n_stray, 3))
    ns /= np.linalg.norm(ns, axis=1, keepdims=True)
    c = np.vstack([c, cs])
    nrm = np.vstack([nrm, ns])
    rms = np.r_[rms, np.full(n_stray, 0.030)]
    truth = np.r_[truth, np.full(n_stray, -1, np.int64)]
    # rectangle in each patch's plane, inliers, scatter
    nrm = np.where(nrm[:, 2:3] < 0, -nrm, nrm)
    b1, b2 = _basis(nrm)
    phi = rng.uniform(0.0, math.pi, n)[:, None]
    u = np.cos(phi) * b1 + np.sin(phi) * b2
    v = np.cross(nrm, u)
    side = rng.uniform(0.3, 1.0, (n, 2))
    inl = np.rint(np.exp(rng.uniform(math.log(10), math.log(300), n)))
    S = (
        (side[:, 0] ** 2 / 12)[:, None, None] * np.einsum("pi,pj->pij", u, u)
        + (side[:, 1] ** 2 / 12)[:, None, None] * np.einsum("pi,pj->pij", v, v)
        + (rms**2)[:, None, None] * np.einsum("pi,pj->pij", nrm, nrm)
    )
    perm = rng.permutation(n)
    return {
        "centre": c[perm], "normal": nrm[perm], "inliers": inl[perm], "scatter": S[perm],
        "truth": truth[perm], "buildings": len(bld), "planes": len(faces) + 1,
        "area_m2": float(areas.sum()), "stray": n_stray,
    }  # fmt: skip


# ------------------------------------------------------------------ measures
def sweeps_to_converge(k: np.ndarray) -> int | None:
    """The 1-based first sweep from which on the cluster count stays within
    max(5 %, 1 cluster) of its median over the last half of the sweeps; None
    when even the last sweep is outside (the count still drifts)."""
    k = np.asarray(k, dtype=np.float64)
    med = float(np.median(k[k.size // 2 :]))
    bad = np.flatnonzero(np.abs(k - med) > max(0.05 * med, 1.0))
    if bad.size == 0:
        return 1
    if bad[-1] == k.size - 1:
        return None
    return int(bad[-1]) + 2


def _score(truth: np.ndarray, labels: np.ndarray) -> dict[str, Any]:
    from workers.metrics import adjusted_rand_index

    on = truth >= 0
    size = np.bincount(labels - labels.min())
    face = truth > 0
    return {
        "ari": float(adjusted_rand_index(truth[on], labels[on])),
        "ari_without_ground": float(adjusted_rand_index(truth[face], labels[face])),
        "clusters": int((size > 0).sum()),
        "clusters_ge3": int((size >= 3).sum()),
    }


def run_igmm(data: dict[str, Any], model: str) -> dict[str, Any]:
    import dataclasses

    from pipeline.config import PlanesConfig
    from workers.igmm import igmm

    # the job's settings ([planes] defaults), the model as asked
    prm = dataclasses.replace(PlanesConfig().igmm_params(), model=model)
    t = time.perf_counter()
    res = igmm(data["centre"], prm, weights=data["inliers"], scatter=data["scatter"], rng=0)
    dt = time.perf_counter() - t
    out = {"seconds": dt, "s_per_sweep": dt / prm.sweeps, "sweeps": prm.sweeps}
    out["sweeps_to_converge"] = sweeps_to_converge(res.n_clusters)
    out["n_clusters_trace"] = [int(v) for v in res.n_clusters]
    out["map_sweep"] = int(res.map_sweep)
    out["final_alpha"] = float(res.alpha[-1])
    out.update(_score(data["truth"], np.asarray(res.labels, dtype=np.int64)))
    return out


def run_bgm(data: dict[str, Any], n_components: int, cap: int) -> dict[str, Any]:
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.mixture import BayesianGaussianMixture

    x = data["centre"]
    fit_on = x
    if x.shape[0] > cap:
        pick = np.random.default_rng(0).choice(x.shape[0], cap, replace=False)
        fit_on = x[pick]
    bgm = BayesianGaussianMixture(
        n_components=n_components,
        weight_concentration_prior_type="dirichlet_process",
        covariance_type="full",
        max_iter=200,
        random_state=0,
    )
    t = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        bgm.fit(fit_on)
    labels = bgm.predict(x)
    dt = time.perf_counter() - t
    out = {
        "seconds": dt,
        "n_components": n_components,
        "fitted_on": int(fit_on.shape[0]),
        "iterations": int(bgm.n_iter_),
        "s_per_iteration": dt / max(int(bgm.n_iter_), 1),
        "converged": bool(bgm.converged_),
    }
    out.update(_score(data["truth"], labels.astype(np.int64)))
    return out


def _warm_up() -> None:
    """Compile (or load from the cache) the numba kernels of both models."""
    d = make_patches(300, 0.25, 123)
    from workers.igmm import IgmmParams, igmm

    for model in ("modified", "plain"):
        prm = IgmmParams(model=model, sweeps=3, burn_in=1, nu=2.0, split_gap=12.0)
        igmm(d["centre"], prm, weights=d["inliers"], scatter=d["scatter"], rng=0)


def _row(name: str, r: dict[str, Any] | None, true_ge3: int, note: str = "") -> str:
    if r is None:
        return f"| {name} | {note} | - | - | - | {true_ge3} | - |"
    if "s_per_sweep" in r:
        sps = f"{r['s_per_sweep']:.3f}"
        c = r["sweeps_to_converge"]
        conv = f"{c} of {r['sweeps']}" if c else f"not in {r['sweeps']} (still drifting)"
    else:
        sps = f"{r['s_per_iteration']:.3f} per EM iteration"
        conv = f"{r['iterations']} EM iterations" + ("" if r["converged"] else " (not converged)")
    return (
        f"| {name} | {r['seconds']:.2f} | {sps} | {conv} | {r['clusters_ge3']} | "
        f"{true_ge3} | {r['ari']:.4f} |"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=float, nargs="+", default=[5000, GOAL_PATCHES, 100_000])
    ap.add_argument("--density", type=float, default=0.25, help="patches per m^2 of plane")
    ap.add_argument(
        "--bgm-max", type=int, default=100_000,
        help="BGM is fitted on a random subsample of this many patches above it",
    )  # fmt: skip
    ap.add_argument("--no-plain", action="store_true", help="skip the plain IGMM")
    ap.add_argument("--no-bgm", action="store_true", help="skip scikit-learn's BGM")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)

    have_bgm = not args.no_bgm
    if have_bgm:
        try:
            import sklearn
        except ImportError:
            print(
                "scikit-learn is not installed (pip install -e '.[bench]'): "
                "the BayesianGaussianMixture comparison is skipped"
            )
            have_bgm = False
    files = [
        "workers/igmm.py", "workers/igmm_sampling.py", "workers/igmm_sweep.py",
        "workers/igmm_moves.py", "workers/plane_geometry.py", "workers/metrics.py",
        "benchmarks/bench_igmm.py",
    ]  # fmt: skip
    code = code_version(files)  # before the import: the code that runs
    t = time.perf_counter()
    _warm_up()
    print(f"warm-up (numba kernels, 300 patches): {time.perf_counter() - t:.1f} s")
    res: dict[str, Any] = {
        "settings": {
            "igmm": {"sweeps": 60, "burn_in": 20, "nu": 2.0, "split_gap": 12.0, "rng": 0},
            "density_per_m2": args.density, "seed": args.seed, "bgm_max": args.bgm_max,
        },
        "sizes": [],
    }  # fmt: skip
    if have_bgm:
        res["settings"]["sklearn"] = sklearn.__version__
    for size in args.sizes:
        n = int(size)
        load = os.getloadavg()[0]
        t = time.perf_counter()
        data = make_patches(n, args.density, args.seed)
        truth = data["truth"]
        tsz = np.bincount(truth[truth >= 0])
        true_ge3 = int((tsz >= 3).sum())
        print(
            f"\n## {n:,} patches\n\nscene: {data['buildings']} buildings, {data['planes']} true "
            f"planes ({true_ge3} with >= 3 patches), {data['area_m2']:,.0f} m^2 of plane, "
            f"{data['stray']:,} stray patches; generated in {time.perf_counter() - t:.1f} s; "
            f"load average {load:.2f} on {os.cpu_count()} cores",
            flush=True,
        )
        entry: dict[str, Any] = {
            "patches": n, "buildings": data["buildings"], "true_planes": data["planes"],
            "true_planes_ge3": true_ge3, "stray": data["stray"],
            "ground_share": float(np.mean(truth == 0)), "load_average_1min": load,
        }  # fmt: skip
        entry["modified"] = run_igmm(data, "modified")
        print(f"modified IGMM: {entry['modified']['seconds']:.1f} s", flush=True)
        if not args.no_plain:
            entry["plain"] = run_igmm(data, "plain")
            print(f"plain IGMM: {entry['plain']['seconds']:.1f} s", flush=True)
        ncomp = min(2 * true_ge3, 200)
        bgm_note = "not run (--no-bgm)" if args.no_bgm else "not run (no scikit-learn)"
        if have_bgm:
            entry["bgm"] = run_bgm(data, ncomp, args.bgm_max)
            print(f"BGM: {entry['bgm']['seconds']:.1f} s", flush=True)
        print()
        print(
            "| method | seconds | s/sweep | sweeps to converge | clusters (>=3 patches) | "
            "true planes (>=3 patches) | ARI |"
        )
        print("|---|---|---|---|---|---|---|")
        print(_row("modified IGMM", entry["modified"], true_ge3))
        if "plain" in entry:
            print(_row("plain IGMM", entry["plain"], true_ge3))
        name = f"sklearn BGM (DP, {ncomp} components)"
        if "bgm" in entry and entry["bgm"]["fitted_on"] < n:
            name += f", fitted on {entry['bgm']['fitted_on']:,} of {n:,} patches (--bgm-max)"
        print(_row(name, entry.get("bgm"), true_ge3, bgm_note))
        print()
        mo = entry["modified"]
        for key, label in (("bgm", "BGM"), ("plain", "plain IGMM")):
            if key not in entry:
                continue
            other = entry[key]
            entry[f"{key}_over_modified_seconds"] = other["seconds"] / mo["seconds"]
            entry[f"ari_modified_minus_{key}"] = mo["ari"] - other["ari"]
            print(
                f"{label} time / modified IGMM time: {other['seconds'] / mo['seconds']:.2f}x; "
                f"ARI modified - {key if key == 'plain' else label}: "
                f"{mo['ari'] - other['ari']:+.4f}"
            )
        ari_ng = ", ".join(
            f"{name} {entry[key]['ari_without_ground']:.4f}"
            for key, name in (("modified", "modified"), ("plain", "plain"), ("bgm", "BGM"))
            if key in entry
        )
        print(
            f"the ground is {100 * entry['ground_share']:.0f} % of the patches; ARI over the "
            f"building faces' patches only: {ari_ng}"
        )
        for key, name in (("modified", "modified"), ("plain", "plain")):
            if key in entry:
                tr = entry[key]["n_clusters_trace"]
                print(
                    f"{name} IGMM clusters per sweep: {tr[0]} after sweep 1, "
                    f"{tr[len(tr) // 2 - 1]} after {len(tr) // 2}, {tr[-1]} after {len(tr)} "
                    f"(MAP sample: sweep {entry[key]['map_sweep'] + 1}; the table's count is "
                    "after the 12 m split)"
                )
        res["sizes"].append(entry)
    goal = [e for e in res["sizes"] if e["patches"] == GOAL_PATCHES]
    print()
    if goal:
        s = goal[0]["modified"]["seconds"]
        ok = s < GOAL_SECONDS
        res["goal_22618_under_60s"] = ok
        print(
            f"{GOAL_PATCHES:,} patches cluster in under {GOAL_SECONDS:.0f} s (modified IGMM, "
            f"pipeline settings): {s:.1f} s -> {'PASS' if ok else 'FAIL'}"
        )
    else:
        print(f"speed goal not measured ({GOAL_PATCHES:,} is not among --sizes)")
    res["code"] = code
    now = code_version(files)["sha256_12"]
    if now != code["sha256_12"]:
        changed = [f for f in files if now.get(f) != code["sha256_12"].get(f)]
        res["code"]["changed_during_run"] = changed
        print(
            f"note: {', '.join(changed)} changed during the run; the numbers are of the "
            "version imported at the start (its sha256 is in the JSON)"
        )
    if args.json:
        args.json.write_text(json.dumps(res, indent=2, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
