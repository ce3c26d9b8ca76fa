"""Super-voxel figures (thesis 4.3, Algorithm 4-1): the issue's "must show" report.

    .venv/bin/python benchmarks/supervoxel_report.py [--points 1e6] [--seed 0]
        [--set-i-seeds 5] [--oakland PATH] [--out benchmarks/supervoxel_report.md]
        [--json OUT.json]

Three parts, each one ``workers.supervoxels`` call per cloud, in this process:

1. **Synthetic city block.** ``simulate_city_block(SceneConfig(n_points, seed))``
   (default 1 M points, seed 0) with its RGB, the default ``SupervoxelParams``,
   the whole block in one ``supervoxels(xyz, rgb, rng=0)`` call. Reported:
   reduction ratio (super-voxels / points), coverage, class purity (member
   based: the share of member entries whose class is their super-voxel's
   majority class; primary based: the share of points whose class is the
   majority class of the points having the same primary super-voxel, the
   definition ``report.json`` uses), mean / median radius and member counts by
   the class of the seed point, and planes (seed on a ground-truth plane,
   ``plane_id >= 0``) against vegetation (class 5): the ratios of the mean
   radius (goal >= 2) and of the mean member count. Time and points/s.
2. **Thesis synthetic set I** (4.3.3, fig. 3-2): 900 plane points (uniform over
   40 x 40 m, z ~ N(0, 0.05)) and 600 clutter points ~ N([20, 20, 5], sqrt(3)),
   ``SupervoxelParams(sigma=0.05, d1=4, d2=1)``, averaged over ``--set-i-seeds``
   scenes (rng seed = scene seed), batched ``supervoxels`` next to the
   one-seed-at-a-time reference ``supervoxels_sequential`` and the thesis's
   figures (129 super-voxels, 19 plane / 92 clutter; mean radii 5.32 / 2.45).
3. **Oakland 3-D validation block** ``oakland_part3_am`` (mobile laser scanning,
   no RGB): purity over the 5 CVPR 2009 benchmark classes (the mapping of the
   data's ``SOURCE.md``; points of other codes stay in the cloud but do not
   count) and over the raw fine labels; for the default parameters, for sigma
   estimated from the ground (median ``noise_sigma`` over 1 x 1 m cells of
   ground points with >= 30 points, d1, d2 default) and for sigma, d1, d2
   from ``workers.scale.calibrate`` with 2 x 2 m ground cells as the "planes".
   The time is the fastest of 3 identical calls. Skipped with a message if the
   file is absent.

Exit code 0 as long as it runs; the goal verdicts are PASS/FAIL lines.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

ROOT = Path(__file__).resolve().parent.parent
from _common import git  # noqa: E402 (benchmarks/ is the script's folder)

if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from pipeline.io.readers import open_source  # noqa: E402
from pipeline.model.classmaps import OAKLAND5  # noqa: E402
from pipeline.sim import SceneConfig, simulate_city_block  # noqa: E402
from workers.scale import calibrate, noise_sigma  # noqa: E402
from workers.supervoxels import (  # noqa: E402
    SupervoxelParams,
    Supervoxels,
    supervoxels,
    supervoxels_sequential,
)

OAKLAND = ROOT.parent / "shared" / "data" / "oakland3d" / "oakland_part3_am.xyz_label_conf"
GOAL_RADIUS_RATIO = 2.0  # mean radius of plane seeds / vegetation seeds
THESIS_SET_I = SupervoxelParams(sigma=0.05, d1=4.0, d2=1.0)
THESIS_FIGURES = {"total": 129, "plane": 19, "clutter": 92, "r_plane": 5.32, "r_clutter": 2.45}
SYNTH_CLASSES = {5: "vegetation", 6: "man-made", 11: "pathway", 2: "terrain", 64: "trunk"}
# the CVPR 2009 benchmark classes from the fine codes (SOURCE.md): pipeline.model.classmaps.OAKLAND5
OAKLAND_CLASSES: dict[str, tuple[int, ...]] = {
    c: OAKLAND5.inputs_of(i) for i, c in enumerate(OAKLAND5.classes)
}
OAKLAND_GROUND = OAKLAND_CLASSES["ground"]
OAKLAND_TIMINGS = 3  # calls per parameter row (0.1 M points: a first call is noisy)


# ------------------------------------------------------------------ helpers
def _versions() -> dict[str, str]:
    import scipy

    return {
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
    }


def purity(sv: Supervoxels, label: np.ndarray) -> dict[str, float]:
    """Member-based and primary-based class purity; labels < 0 are left out.

    member: over all (super-voxel, member) entries with a label, the share whose
    label is the majority label of that super-voxel's labelled members.
    primary: over the labelled points with a primary super-voxel, the share whose
    label is the majority label of the labelled points with the same primary.
    """
    lab = np.asarray(label, dtype=np.int64)
    _, li = np.unique(lab, return_inverse=True)
    li = li.reshape(-1)
    li[lab < 0] = -1
    nl = int(li.max()) + 1 if li.size else 1
    m = sv.n_supervoxels
    owner = np.repeat(np.arange(m, dtype=np.int64), sv.counts)
    lm = li[sv.members]
    keep = lm >= 0
    pair = np.bincount(owner[keep] * nl + lm[keep], minlength=m * nl).reshape(m, nl)
    member = float(pair.max(axis=1).sum() / max(int(keep.sum()), 1))
    keep_p = (sv.primary >= 0) & (li >= 0)
    pp = np.bincount(sv.primary[keep_p] * nl + li[keep_p], minlength=m * nl).reshape(m, nl)
    prim = float(pp.max(axis=1).sum() / max(int(keep_p.sum()), 1))
    return {"member": member, "primary": prim}


def _group_stats(sv: Supervoxels, mask: np.ndarray, growth: np.ndarray) -> dict[str, float]:
    """Radius, member count and growth (radius / the seed's k0-NN distance) of a group."""
    r = sv.radius[mask]
    c = sv.counts[mask]
    nan = float("nan")
    if r.size == 0:
        return {"n": 0, "r_mean": nan, "r_median": nan, "c_mean": nan, "c_median": nan,
                "g_median": nan}  # fmt: skip
    return {
        "n": int(r.size),
        "r_mean": float(r.mean()),
        "r_median": float(np.median(r)),
        "c_mean": float(c.mean()),
        "c_median": float(np.median(c)),
        "g_median": float(np.median(growth[mask])),
    }


def _growth(xyz: np.ndarray, sv: Supervoxels, k0: int) -> np.ndarray:
    """Each super-voxel's radius over its seed's distance to its k0-th neighbour (r0)."""
    d, _ = cKDTree(xyz).query(xyz[sv.seeds], k=k0 + 1)
    r0 = np.asarray(d)[:, -1]
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(r0 > 0, sv.radius / r0, np.nan)


def _coverage(sv: Supervoxels, n: int) -> dict[str, Any]:
    per_point = np.diff(sv.point_indptr)
    return {
        "covered_points": int((per_point > 0).sum()),
        "points": n,
        "all_covered": bool((per_point > 0).all() and (sv.primary >= 0).all()),
        "mean_memberships": float(per_point.mean()) if n else 0.0,
    }


# ---------------------------------------------------------------- synthetic
def synthetic_block(n_points: int, seed: int) -> dict[str, Any]:
    t = time.perf_counter()
    scan = simulate_city_block(SceneConfig(n_points=n_points, seed=seed))
    sim_s = time.perf_counter() - t
    n = len(scan.xyz)
    prm = SupervoxelParams()
    t = time.perf_counter()
    sv = supervoxels(scan.xyz, scan.rgb, params=prm, rng=0)
    sv_s = time.perf_counter() - t
    cls = np.asarray(scan.classification, dtype=np.int64)
    pid = np.asarray(scan.plane_id, dtype=np.int64)
    seed_cls = cls[sv.seeds]
    gr = _growth(scan.xyz, sv, prm.k0)
    by_class = {}
    for code, name in SYNTH_CLASSES.items():
        by_class[f"{code} {name}"] = _group_stats(sv, seed_cls == code, gr)
    other = ~np.isin(seed_cls, list(SYNTH_CLASSES))
    if other.any():
        codes = sorted(set(seed_cls[other].tolist()))
        by_class["other (" + ", ".join(map(str, codes)) + ")"] = _group_stats(sv, other, gr)
    on_plane = pid[sv.seeds] >= 0
    planes = _group_stats(sv, on_plane, gr)
    veg = _group_stats(sv, seed_cls == 5, gr)
    plane_mix = {
        SYNTH_CLASSES.get(int(c), str(int(c))): int(k)
        for c, k in zip(*np.unique(seed_cls[on_plane], return_counts=True), strict=True)
    }
    return {
        "config": f"simulate_city_block(SceneConfig(n_points={n_points}, seed={seed}))",
        "params": prm.to_dict(),
        "points": n,
        "point_classes": {
            int(c): int(k) for c, k in zip(*np.unique(cls, return_counts=True), strict=True)
        },
        "simulate_s": sim_s,
        "seconds": sv_s,
        "points_per_s": n / sv_s,
        "supervoxels": sv.n_supervoxels,
        "reduction": sv.n_supervoxels / n,
        "coverage": _coverage(sv, n),
        "purity": purity(sv, cls),
        "iterations_mean": float(sv.iterations.mean()),
        "radius_mean": float(sv.radius.mean()),
        "radius_median": float(np.median(sv.radius)),
        "members_mean": float(sv.counts.mean()),
        "by_class": by_class,
        "planes": planes,
        "plane_seed_classes": plane_mix,
        "vegetation": veg,
        "radius_ratio_planes_veg": planes["r_mean"] / veg["r_mean"],
        "median_radius_ratio_planes_veg": planes["r_median"] / veg["r_median"],
        "count_ratio_planes_veg": planes["c_mean"] / veg["c_mean"],
        "growth_ratio_planes_veg": planes["g_median"] / veg["g_median"],
        "at_k_threshold": float((sv.counts >= prm.k_threshold).mean()),
    }


TRADEOFF = (
    ("default", {}),
    ("no colour term", {"colour": False}),
    ("d2 150", {"d2": 150.0}),
    ("d2 400, k_threshold 1000", {"d2": 400.0, "k_threshold": 1000}),
    ("d2 1000, k_threshold 2000", {"d2": 1000.0, "k_threshold": 2000}),
    ("d2 3000, k_threshold 4000", {"d2": 3000.0, "k_threshold": 4000}),
    ("set I constants (sigma 0.05, d1 4, d2 1), k_threshold 2000",
     {"sigma": 0.05, "d1": 4.0, "d2": 1.0, "k_threshold": 2000}),
)  # fmt: skip


def tradeoff(n_points: int, seed: int) -> list[dict[str, Any]]:
    """Radius ratio planes / vegetation against purity and reduction over eq 4-3's constants.

    Larger d2 (the density-free term of eq 4-3) and k thresholds grow the plane
    super-voxels more than the vegetation ones, but they then straddle classes.
    """
    scan = simulate_city_block(SceneConfig(n_points=n_points, seed=seed))
    cls = np.asarray(scan.classification, dtype=np.int64)
    pid = np.asarray(scan.plane_id, dtype=np.int64)
    rows = []
    for name, kw in TRADEOFF:
        prm = SupervoxelParams(**kw)
        t = time.perf_counter()
        sv = supervoxels(scan.xyz, scan.rgb, params=prm, rng=0)
        dt = time.perf_counter() - t
        seed_cls = cls[sv.seeds]
        gr = _growth(scan.xyz, sv, prm.k0)
        planes = _group_stats(sv, pid[sv.seeds] >= 0, gr)
        veg = _group_stats(sv, seed_cls == 5, gr)
        rows.append({
            "name": name, "params": kw, "supervoxels": sv.n_supervoxels,
            "reduction": sv.n_supervoxels / len(scan.xyz), "purity": purity(sv, cls),
            "r_planes": planes["r_mean"], "r_veg": veg["r_mean"],
            "ratio": planes["r_mean"] / veg["r_mean"], "seconds": dt,
        })  # fmt: skip
    return rows


# -------------------------------------------------------------------- set I
def set_i(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    plane = np.c_[rng.uniform(0, 40, (900, 2)), rng.normal(0, 0.05, 900)]
    clutter = rng.normal([20.0, 20.0, 5.0], np.sqrt(3.0), (600, 3))
    return np.r_[plane, clutter]


def _set_i_stats(sv: Supervoxels) -> dict[str, float]:
    plane = sv.seeds < 900
    return {
        "total": sv.n_supervoxels,
        "plane": int(plane.sum()),
        "clutter": int((~plane).sum()),
        "r_plane": float(sv.radius[plane].mean()) if plane.any() else float("nan"),
        "r_clutter": float(sv.radius[~plane].mean()) if (~plane).any() else float("nan"),
    }


def synthetic_set_i(seeds: int) -> dict[str, Any]:
    out: dict[str, Any] = {"seeds": list(range(seeds)), "params": THESIS_SET_I.to_dict()}
    for name, fn in (("batched", supervoxels), ("sequential", supervoxels_sequential)):
        rows, secs = [], 0.0
        for s in range(seeds):
            xyz = set_i(s)
            t = time.perf_counter()
            sv = fn(xyz, params=THESIS_SET_I, rng=s)
            secs += time.perf_counter() - t
            if not _coverage(sv, 1500)["all_covered"]:
                raise RuntimeError(f"set I seed {s}: {name} left points uncovered")
            rows.append(_set_i_stats(sv))
        out[name] = {
            "runs": rows,
            "mean": {k: float(np.mean([r[k] for r in rows])) for k in rows[0]},
            "std": {k: float(np.std([r[k] for r in rows])) for k in rows[0]},
            "seconds_total": secs,
        }
    b, q = out["batched"]["mean"], out["sequential"]["mean"]
    out["ratio_batched_sequential"] = {k: b[k] / q[k] for k in b}
    return out


# ------------------------------------------------------------------ Oakland
def _labels(codes: np.ndarray) -> np.ndarray:
    return OAKLAND5.index_of(codes).astype(np.int64)


def _cells(xy: np.ndarray, size: float) -> np.ndarray:
    q = np.floor((xy - xy.min(axis=0)) / size).astype(np.int64)
    _, inv = np.unique(q[:, 0] * (int(q[:, 1].max()) + 1) + q[:, 1], return_inverse=True)
    return inv.reshape(-1)


def oakland(path: Path) -> dict[str, Any]:
    t = time.perf_counter()
    src = open_source(path)
    chunks = list(src.chunks(1 << 20))
    xyz = np.concatenate([c.xyz for c in chunks])
    codes = np.concatenate([c.label for c in chunks]).astype(np.int64)
    load_s = time.perf_counter() - t
    n = xyz.shape[0]
    cls5 = _labels(codes)
    ground = np.isin(codes, OAKLAND_GROUND)

    # sigma from the ground: median mean-distance-to-plane over 1 m cells (>= 30 points)
    gi = np.flatnonzero(ground)
    cell = _cells(xyz[gi, :2], 1.0)
    order = np.argsort(cell, kind="stable")
    cuts = np.flatnonzero(np.r_[True, np.diff(cell[order]) != 0, True])
    sig = [noise_sigma(xyz[gi[order[a:b]]]) for a, b in itertools.pairwise(cuts) if b - a >= 30]
    sigma_ground = float(np.median(sig))
    # eq 4-6 with 2 m ground cells as the planes
    groups = np.full(n, -1, dtype=np.int64)
    groups[gi] = _cells(xyz[gi, :2], 2.0)
    t = time.perf_counter()
    cal = calibrate(xyz, groups, min_points=50, rng=0)
    cal_s = time.perf_counter() - t
    variants = {
        "default": SupervoxelParams(),
        "sigma from ground": SupervoxelParams(sigma=sigma_ground),
        "calibrate (eq 4-6)": SupervoxelParams(sigma=cal.sigma, d1=cal.d1, d2=cal.d2),
    }
    runs = {}
    for name, prm in variants.items():
        secs = float("inf")
        for _ in range(OAKLAND_TIMINGS):  # the same result each time; the fastest is reported
            t = time.perf_counter()
            sv = supervoxels(xyz, None, params=prm, rng=0)
            secs = min(secs, time.perf_counter() - t)
        seed5 = cls5[sv.seeds]
        gr = _growth(xyz, sv, prm.k0)
        by_class = {c: _group_stats(sv, seed5 == i, gr) for i, c in enumerate(OAKLAND_CLASSES)}
        planar = _group_stats(sv, np.isin(seed5, [3, 4]), gr)
        runs[name] = {
            "params": {k: prm.to_dict()[k] for k in ("sigma", "d1", "d2")},
            "seconds": secs,
            "points_per_s": n / secs,
            "supervoxels": sv.n_supervoxels,
            "reduction": sv.n_supervoxels / n,
            "coverage": _coverage(sv, n),
            "purity_5": purity(sv, cls5),
            "purity_fine": purity(sv, codes),
            "radius_mean": float(sv.radius.mean()),
            "radius_median": float(np.median(sv.radius)),
            "members_mean": float(sv.counts.mean()),
            "by_class": by_class,
            "radius_ratio_ground_facade_veg": planar["r_mean"] / by_class["vegetation"]["r_mean"],
        }
    return {
        "file": str(path),
        "points": n,
        "points_in_5_classes": int((cls5 >= 0).sum()),
        "load_s": load_s,
        "sigma_ground": sigma_ground,
        "sigma_ground_cells": len(sig),
        "calibration": {
            "sigma": cal.sigma,
            "d1": cal.d1,
            "d2": cal.d2,
            "rms": cal.rms,
            "planes": cal.planes,
            "samples": cal.samples,
            "median_k": cal.median_k,
            "median_r": cal.median_r,
            "seconds": cal_s,
        },
        "runs": runs,
    }


# ------------------------------------------------------------------- report
def _f(v: float, d: int = 2) -> str:
    return "–" if v != v else f"{v:.{d}f}"


def _class_table(
    by_class: dict[str, dict[str, float]], extra: dict[str, dict[str, float]]
) -> list[str]:
    lines = [
        "| seed class | super-voxels | mean r (m) | median r (m) | mean members | median members "
        "| median r / r0 |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, s in [*by_class.items(), *extra.items()]:
        lines.append(
            f"| {name} | {s['n']:,} | {_f(s['r_mean'], 3)} | {_f(s['r_median'], 3)} | "
            f"{_f(s['c_mean'], 1)} | {_f(s['c_median'], 0)} | {_f(s['g_median'])} |"
        )
    return lines


def render(res: dict[str, Any], cmd: str) -> str:
    v = res["versions"]
    L = [
        "# Super-voxel report (thesis 4.3, Algorithm 4-1)",
        "",
        f"Generated by `.venv/bin/python {cmd}` on {res['date']} (commit `{res['commit']}`"
        + (", with uncommitted changes" if res["dirty"] else "")
        + f"; {os.cpu_count()} cpus, Python {v['python']}, numpy {v['numpy']}, scipy {v['scipy']}). "
        f"Total run time {res['seconds_total']:.0f} s.",
        "",
    ]
    s = res.get("synthetic")
    if s:
        pu = s["purity"]
        cov = s["coverage"]
        L += [
            "## 1. Synthetic city block",
            "",
            f"`{s['config']}`: {s['points']:,} points with RGB, default `SupervoxelParams` "
            f"(sigma {s['params']['sigma']}, d1 {s['params']['d1']}, d2 {s['params']['d2']}, "
            f"k0 {s['params']['k0']}, k_threshold {s['params']['k_threshold']}), the whole block "
            "in one `supervoxels(xyz, rgb, rng=0)` call (no tiling, no halo).",
            "",
            "| figure | value |",
            "|---|---|",
            f"| super-voxels | {s['supervoxels']:,} |",
            f"| reduction ratio (super-voxels / points) | **{s['reduction']:.4f}** "
            f"(1 per {1 / s['reduction']:.1f} points) |",
            f"| coverage | {cov['covered_points']:,} / {cov['points']:,} points covered "
            f"({'all' if cov['all_covered'] else 'NOT all'}); {cov['mean_memberships']:.2f} "
            "super-voxels per point on average |",
            f"| class purity, member based | **{pu['member']:.4f}** |",
            f"| class purity, primary based | **{pu['primary']:.4f}** |",
            f"| radius mean / median (m) | {s['radius_mean']:.3f} / {s['radius_median']:.3f} |",
            f"| members mean | {s['members_mean']:.1f} |",
            f"| refinements per seed, mean | {s['iterations_mean']:.2f} |",
            f"| super-voxels at the k threshold ({s['params']['k_threshold']} members or more) | "
            f"{100 * s['at_k_threshold']:.1f} % |",
            f"| time | {s['seconds']:.2f} s ({s['points_per_s'] / 1e3:.0f} k points/s, one core) |",
            "",
            "By the class of the seed point; *planes* = seeds with a ground-truth plane "
            "(`plane_id >= 0`; their classes: "
            + ", ".join(f"{k} {n:,}" for k, n in s["plane_seed_classes"].items())
            + "):",
            "",
            *_class_table(s["by_class"], {"planes (plane_id >= 0)": s["planes"]}),
            "",
            f"* planes / vegetation, mean radius: **{s['radius_ratio_planes_veg']:.2f}** "
            f"(median radius {s['median_radius_ratio_planes_veg']:.2f}); goal >= "
            f"{GOAL_RADIUS_RATIO:g} -> "
            f"{'PASS' if s['radius_ratio_planes_veg'] >= GOAL_RADIUS_RATIO else 'FAIL'}",
            f"* planes / vegetation, mean member count: **{s['count_ratio_planes_veg']:.2f}**",
            f"* planes / vegetation, median growth r / r0: {s['growth_ratio_planes_veg']:.2f} "
            "(r0 = the seed's distance to its k0-th neighbour, the radius Algorithm 4-1 starts "
            "from; the ratio takes out the point spacing, which varies with the range to the "
            "scanner)",
            "",
        ]
    to = res.get("tradeoff")
    if to:
        L += [
            "### 1b. Radius ratio against purity (eq 4-3's constants)",
            "",
            "The same block and seed; one `supervoxels` call per row with the changed "
            "parameters (the rest default). The goal is both columns in bold at once: radius "
            f"ratio >= {GOAL_RADIUS_RATIO:g} and purity >= 0.95.",
            "",
            "| parameters | super-voxels | reduction | purity member | purity primary "
            "| mean r planes (m) | mean r vegetation (m) | planes / vegetation | s |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for r in to:
            pm, pp = r["purity"]["member"], r["purity"]["primary"]

            def b(v: float, ok: bool, f: str = ".4f") -> str:
                return f"**{v:{f}}**" if ok else f"{v:{f}}"

            L.append(
                f"| {r['name']} | {r['supervoxels']:,} | {r['reduction']:.4f} | "
                f"{b(pm, pm >= 0.95)} | {b(pp, pp >= 0.95)} | {r['r_planes']:.3f} | "
                f"{r['r_veg']:.3f} | {b(r['ratio'], r['ratio'] >= GOAL_RADIUS_RATIO, '.2f')} | "
                f"{r['seconds']:.1f} |"
            )
        L += [
            "",
            "Growing the plane super-voxels (larger d2, the density-free term of eq 4-3, "
            "and a larger k threshold) raises the ratio only with super-voxels that cross "
            "class borders (facade edges, window recesses, the ground under trees): the "
            "vegetation ones stay at their point spacing (few members, r set by the sparse "
            "crowns), so the ratio climbs slowly while purity falls.",
            "",
        ]
    si = res.get("set_i")
    if si:
        b, q, th = si["batched"]["mean"], si["sequential"]["mean"], THESIS_FIGURES
        bs, qs = si["batched"]["std"], si["sequential"]["std"]
        rr = si["ratio_batched_sequential"]
        L += [
            "## 2. Thesis synthetic set I",
            "",
            "1,500 points: 900 on a plane (uniform over 40 x 40 m, z ~ N(0, 0.05)) and 600 clutter "
            "points ~ N([20, 20, 5], sqrt(3)) per axis; `SupervoxelParams(sigma=0.05, d1=4, d2=1)`; "
            f"means (± std) over scene seeds {si['seeds'][0]}..{si['seeds'][-1]} (the rng seed = "
            "the scene seed). A super-voxel counts as plane or clutter by its seed point.",
            "",
            "| | total | plane | clutter | mean r plane (m) | mean r clutter (m) | r plane / r clutter | time (all seeds) |",
            "|---|---|---|---|---|---|---|---|",
            f"| thesis (4.3.3) | {th['total']} | {th['plane']} | {th['clutter']} | {th['r_plane']:.2f} "
            f"| {th['r_clutter']:.2f} | {th['r_plane'] / th['r_clutter']:.2f} | |",
        ]
        for name, m, sd in (("batched `supervoxels`", b, bs), ("`supervoxels_sequential`", q, qs)):
            key = "batched" if name.startswith("batched") else "sequential"
            L.append(
                f"| {name} | {m['total']:.1f} ± {sd['total']:.1f} | {m['plane']:.1f} ± {sd['plane']:.1f} "
                f"| {m['clutter']:.1f} ± {sd['clutter']:.1f} | {m['r_plane']:.2f} ± {sd['r_plane']:.2f} "
                f"| {m['r_clutter']:.2f} ± {sd['r_clutter']:.2f} | {m['r_plane'] / m['r_clutter']:.2f} "
                f"| {si[key]['seconds_total']:.2f} s |"
            )
        L += [
            f"| batched / sequential | {rr['total']:.2f} | {rr['plane']:.2f} | {rr['clutter']:.2f} "
            f"| {rr['r_plane']:.2f} | {rr['r_clutter']:.2f} | | |",
            "",
            "The thesis's plane and clutter counts (19 + 92 = 111) do not add up to its total "
            "(129); both are quoted as printed.",
            "",
        ]
    o = res.get("oakland")
    L += ["## 3. Oakland 3-D, validation block `part3_am`", ""]
    if not o:
        L += [f"Skipped: {res.get('oakland_skipped', 'not run')}.", ""]
    else:
        c = o["calibration"]
        L += [
            f"`{Path(o['file']).name}`: {o['points']:,} points (mobile laser scanning, coordinates "
            f"at 1 cm steps, no RGB), {o['points_in_5_classes']:,} in the 5 CVPR 2009 benchmark "
            "classes (SOURCE.md mapping). Member and primary purity as in part 1, over the points "
            "of the 5 classes (other points are members but do not count) and over the raw fine "
            "labels (all 21 codes of the block). `supervoxels(xyz, rng=0)`, the fastest of "
            f"{OAKLAND_TIMINGS} calls per row (one core).",
            "",
            "Parameter rows: *default*; *sigma from ground*: sigma = median `noise_sigma` over the "
            f"{o['sigma_ground_cells']} 1 x 1 m cells of ground points with >= 30 points "
            f"({o['sigma_ground']:.4f} m), d1 and d2 default; *calibrate (eq 4-6)*: "
            "`workers.scale.calibrate` with the 2 x 2 m ground cells (>= 50 points) as planes "
            f"({c['planes']} planes, {c['samples']} samples, median best k {c['median_k']:.0f}, "
            f"rms log residual {c['rms']:.2f}). The ground cells are flat, so their best k runs to "
            "the largest candidates and this d1, d2 are a rough guess, not a calibration of "
            "curved surfaces.",
            "",
            "| parameters | sigma (m) | d1 | d2 | super-voxels | reduction | purity member (5 cl.) | purity primary (5 cl.) | purity member (fine) | purity primary (fine) | mean r (m) | ground+facade / veg mean r | time s | k points/s |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for name, r in o["runs"].items():
            p = r["params"]
            L.append(
                f"| {name} | {p['sigma']:.4f} | {p['d1']:.3g} | {p['d2']:.3g} | {r['supervoxels']:,} "
                f"| {r['reduction']:.4f} | {r['purity_5']['member']:.4f} | {r['purity_5']['primary']:.4f} "
                f"| {r['purity_fine']['member']:.4f} | {r['purity_fine']['primary']:.4f} "
                f"| {r['radius_mean']:.3f} | {r['radius_ratio_ground_facade_veg']:.2f} "
                f"| {r['seconds']:.2f} | {r['points_per_s'] / 1e3:.0f} |"
            )
        unc = [n for n, r in o["runs"].items() if not r["coverage"]["all_covered"]]
        L += [
            "",
            "Coverage: "
            + ("every point covered in every row." if not unc else f"NOT all covered in {unc}."),
            "",
            "By seed class, default parameters:",
            "",
            *_class_table(o["runs"]["default"]["by_class"], {}),
            "",
        ]
    return "\n".join(L)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--points", type=float, default=1e6, help="synthetic block size (default 1e6)")
    ap.add_argument("--seed", type=int, default=0, help="synthetic scene seed (default 0)")
    ap.add_argument("--set-i-seeds", type=int, default=5, help="set I scenes averaged (default 5)")
    ap.add_argument("--oakland", type=Path, default=OAKLAND, help="Oakland part3_am file")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "supervoxel_report.md")
    ap.add_argument("--json", type=Path, help="also write the figures as JSON")
    ap.add_argument(
        "--no-tradeoff", dest="tradeoff", action="store_false",
        help="skip the sweep of eq 4-3's constants (radius ratio against purity)",
    )  # fmt: skip
    args = ap.parse_args(argv)

    t0 = time.perf_counter()
    res: dict[str, Any] = {
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "commit": git("log", "-1", "--format=%h"),
        "dirty": [ln[3:] for ln in git("status", "--porcelain").splitlines()],
        "versions": _versions(),
    }
    print(f"supervoxel_report: commit {res['commit']}, {os.cpu_count()} cpus", flush=True)
    res["synthetic"] = synthetic_block(int(args.points), args.seed)
    print(f"  synthetic block: {res['synthetic']['seconds']:.1f} s", flush=True)
    if args.tradeoff:
        res["tradeoff"] = tradeoff(int(args.points), args.seed)
        print("  trade-off done", flush=True)
    res["set_i"] = synthetic_set_i(args.set_i_seeds)
    print("  set I done", flush=True)
    if args.oakland.is_file():
        res["oakland"] = oakland(args.oakland)
        print("  Oakland done", flush=True)
    else:
        res["oakland_skipped"] = (
            f"{args.oakland} not found (see /work/shared/data/oakland3d/SOURCE.md)"
        )
        print(f"  Oakland skipped: {res['oakland_skipped']}", flush=True)
    res["seconds_total"] = time.perf_counter() - t0
    cmd = "benchmarks/supervoxel_report.py" + ("" if argv is None else " " + " ".join(argv))
    if argv is None and len(sys.argv) > 1:
        cmd += " " + " ".join(sys.argv[1:])
    text = render(res, cmd)
    args.out.write_text(text + "\n")
    print()
    print(text)
    if args.json:
        args.json.write_text(json.dumps(res, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
