"""Per-class feature distributions and separability report (thesis ch. 3, 5).

    .venv/bin/python benchmarks/feature_report.py [--points 300000]
        [--out benchmarks/feature_report.md] [--seed 0] [--no-spin] [--oakland PATH]

For two labelled point clouds

* the synthetic city block (:func:`pipeline.sim.simulate_city_block`,
  ``--points`` points, ``--seed``), thesis classes vegetation, trunk, man-made,
  pathway, terrain;
* the Oakland 3-D validation block ``oakland_part3_am`` (all ~100 k points),
  the 5 CVPR 2009 benchmark classes (mapping of
  ``/work/shared/data/oakland3d/SOURCE.md``; other fine codes are ignored in
  the statistics but stay in the cloud, so they are still neighbours);

it computes the per-point feature matrix of :func:`workers.features.feature_matrix`
(k = 16 nearest-neighbour support regions, pgeof backend, normals with n_z >= 0;
normalised saliency eq 3-2, the median-scaled plain saliency eq 3-1, |n_z|,
height above the local ground, normalised RGB where the data has colour, and
the 5 x 5 spin images unless ``--no-spin``) and writes a markdown report with

* per class: point count and the 10/50/90 % quantiles of clutterness,
  surfaceness, curveness, abs_nz and height;
* for the pairs facade/ground, facade/vegetation, ground/vegetation (synthetic:
  man-made, pathway + terrain, vegetation): the ROC AUC of every feature,
  computed from ranks (Mann-Whitney), and the best single feature;
* held-out accuracies of a nearest-class-mean classifier (5 standardised main
  features) and of a 3-feature Gaussian (quadratic discriminant) classifier
  (abs_nz, clutterness, height), on a random half and on a spatial half;
* the thesis's normalised-versus-plain saliency claim: for the planar classes
  and vegetation, how often the largest of the three saliency components is
  the expected one.

Height above the local ground is z minus the 2 % quantile of z in the point's
square grid cell (:func:`workers.features.local_ground` over
:meth:`pipeline.engine.tiling.Grid.division_ordinal`): 0.5 m cells on the synthetic
block (dense, even TLS sampling), 2 m cells on Oakland (mobile scanning, sparse
away from the vehicle: many 0.5 m cells hold only facade or crown points and
so no ground). A table of the height AUCs for several cell sizes is included.

Only numpy (and the project's own code) is used for the statistics.
"""

from __future__ import annotations

import argparse
import platform
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from pipeline.engine.tiling import make_grid  # noqa: E402
from pipeline.io.readers import open_source  # noqa: E402
from pipeline.model.classmaps import OAKLAND5  # noqa: E402
from pipeline.sim import SceneConfig, simulate_city_block  # noqa: E402
from workers.colour import normalised_rgb  # noqa: E402
from workers.features import (  # noqa: E402
    PointFeatureParams,
    feature_matrix,
    local_ground,
    point_features,
)
from workers.neighbours import knn  # noqa: E402
from workers.saliency import SALIENCY_NAMES, saliency  # noqa: E402
from workers.spin_images import spin_image_names, spin_images  # noqa: E402

OAKLAND = Path("/work/shared/data/oakland3d/oakland_part3_am.xyz_label_conf")
K = 16
GROUND_QUANTILE = 0.02
MAIN = ("clutterness", "surfaceness", "curveness", "abs_nz", "height")
GAUSS3 = ("abs_nz", "clutterness", "height")
CELL_SIZES = (0.5, 1.0, 2.0, 5.0)
QUANTILES = (0.1, 0.5, 0.9)
KEY = ("facade", "ground", "vegetation")
KEY_PAIRS = (("facade", "ground"), ("facade", "vegetation"), ("ground", "vegetation"))

# Oakland fine codes -> CVPR 2009 benchmark classes (SOURCE.md): pipeline.model.classmaps.OAKLAND5
OAKLAND_CLASSES: dict[str, tuple[int, ...]] = {
    c: OAKLAND5.inputs_of(i) for i, c in enumerate(OAKLAND5.classes)
}
# synthetic block: LAS codes of the thesis classes (pipeline.classes)
SYNTH_CLASSES: dict[str, tuple[int, ...]] = {
    "vegetation": (5,),
    "trunk": (64,),
    "man-made": (6,),
    "pathway": (11,),
    "terrain": (2,),
}


@dataclass
class Dataset:
    """A labelled cloud with its features."""

    name: str
    description: str
    cell: float
    xyz: np.ndarray
    label: np.ndarray  # class index per point, -1 ignored
    classes: list[str]
    # named groups of class indices: the three key groups facade, ground,
    # vegetation, and any others used in ``pairs``
    groups: dict[str, tuple[int, ...]]
    pairs: list[tuple[str, str]]
    rgb: np.ndarray | None = None
    mat: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), np.float32))
    names: list[str] = field(default_factory=list)
    plain_raw: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    eigenvalues: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    radius: np.ndarray = field(default_factory=lambda: np.zeros(0))
    heights: dict[float, np.ndarray] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)

    def col(self, name: str) -> np.ndarray:
        return self.mat[:, self.names.index(name)].astype(np.float64)

    def mask(self, group: str) -> np.ndarray:
        return np.isin(self.label, self.groups[group])

    def group_label(self, group: str) -> str:
        return " + ".join(self.classes[i] for i in self.groups[group])


# ------------------------------------------------------------------ loading
def _labels(codes: np.ndarray, mapping: dict[str, tuple[int, ...]]) -> np.ndarray:
    out = np.full(codes.shape, -1, dtype=np.int16)
    for i, fine in enumerate(mapping.values()):
        out[np.isin(codes, fine)] = i
    return out


def load_synthetic(n_points: int, seed: int) -> Dataset:
    t = time.perf_counter()
    scan = simulate_city_block(SceneConfig(n_points=n_points, seed=seed))
    ds = Dataset(
        name="Synthetic city block",
        description=(
            f"`simulate_city_block(SceneConfig(n_points={n_points}, seed={seed}))`: "
            f"{len(scan):,} points, 4 TLS stations, no pedestrians"
        ),
        cell=0.5,
        xyz=scan.xyz,
        label=_labels(scan.classification, SYNTH_CLASSES),
        classes=list(SYNTH_CLASSES),
        groups={
            "facade": (2,),
            "ground": (3, 4),
            "vegetation": (0,),
            "pathway": (3,),
            "terrain": (4,),
        },
        pairs=[*KEY_PAIRS, ("pathway", "terrain")],
        rgb=scan.rgb,
    )
    ds.seconds["load"] = time.perf_counter() - t
    return ds


def load_oakland(path: Path) -> Dataset:
    t = time.perf_counter()
    src = open_source(path)
    chunks = list(src.chunks(1 << 20))
    xyz = np.concatenate([c.xyz for c in chunks])
    codes = np.concatenate([c.label for c in chunks])
    lab = _labels(codes, OAKLAND_CLASSES)
    ds = Dataset(
        name="Oakland part3_am (validation block)",
        description=(
            f"`{path.name}`: {len(xyz):,} points, {int((lab >= 0).sum()):,} in the 5 "
            "benchmark classes (the rest, e.g. vehicles, signs, undet, are kept as "
            "neighbours but left out of the statistics); no RGB, no intensity"
        ),
        cell=2.0,
        xyz=xyz,
        label=lab,
        classes=list(OAKLAND_CLASSES),
        groups={"facade": (4,), "ground": (3,), "vegetation": (0,)},
        pairs=list(KEY_PAIRS),
    )
    ds.seconds["load"] = time.perf_counter() - t
    return ds


def heights(xyz: np.ndarray, cell: float) -> np.ndarray:
    """z minus the 2 % quantile of z in the point's ``cell`` x ``cell`` m grid cell."""
    x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    grid = make_grid((x.min(), y.min(), x.max(), y.max()), division_size=cell, block=16)
    div = grid.division_ordinal(x, y)
    return z - local_ground(z, div, quantile=GROUND_QUANTILE)


def compute_features(ds: Dataset, *, spin: bool) -> None:
    t = time.perf_counter()
    ef = point_features(ds.xyz, params=PointFeatureParams(k=K, k_max=0))
    ds.seconds["eigen-features"] = time.perf_counter() - t
    t = time.perf_counter()
    for c in sorted(set(CELL_SIZES) | {ds.cell}):
        ds.heights[c] = heights(ds.xyz, c)
    ds.seconds["height"] = time.perf_counter() - t
    sp = names = None
    if spin:
        t = time.perf_counter()
        sp = spin_images(ds.xyz, ef.normals, neighbourhoods=knn(ds.xyz, k=K, backend="pgeof"))
        names = spin_image_names()
        ds.seconds["spin images"] = time.perf_counter() - t
    nrgb = None if ds.rgb is None else normalised_rgb(ds.rgb)
    ds.mat, ds.names = feature_matrix(
        features=ef, height=ds.heights[ds.cell], nrgb=nrgb, spin=sp, spin_names=names
    )
    ds.plain_raw = saliency(ef.eigenvalues)
    ds.eigenvalues = ef.eigenvalues
    ds.radius = ef.radius


# ------------------------------------------------------------------ statistics
def average_ranks(a: np.ndarray) -> np.ndarray:
    """1-based ranks of ``a``, ties given their average rank."""
    order = np.argsort(a, kind="mergesort")
    s = a[order]
    start = np.flatnonzero(np.r_[True, s[1:] != s[:-1]])
    end = np.r_[start[1:], s.size]
    avg = (start + end + 1) / 2.0  # mean of ranks start+1 .. end
    ranks = np.empty(a.size)
    ranks[order] = np.repeat(avg, end - start)
    return ranks


def auc(pos: np.ndarray, neg: np.ndarray) -> float:
    """ROC AUC of ``pos`` against ``neg`` (P(pos > neg) + P(tie) / 2), from ranks."""
    n_p, n_n = pos.size, neg.size
    if n_p == 0 or n_n == 0:
        return float("nan")
    r = average_ranks(np.concatenate([pos, neg]).astype(np.float64))
    return float((r[:n_p].sum() - n_p * (n_p + 1) / 2.0) / (n_p * n_n))


def splits(ds: Dataset, seed: int) -> dict[str, np.ndarray]:
    """Boolean train masks: a random half, and a spatial half (below/above the
    median of the main horizontal axis of the cloud)."""
    rng = np.random.default_rng(seed)
    random_half = rng.random(ds.xyz.shape[0]) < 0.5
    xy = ds.xyz[:, :2] - ds.xyz[:, :2].mean(axis=0)
    _, _, vt = np.linalg.svd(xy[:: max(1, xy.shape[0] // 20000)], full_matrices=False)
    along = xy @ vt[0]
    return {"random half": random_half, "spatial half": along < np.median(along)}


def _standardise(x: np.ndarray, train: np.ndarray) -> np.ndarray:
    mu = x[train].mean(axis=0)
    sd = x[train].std(axis=0)
    return (x - mu) / np.where(sd > 0, sd, 1.0)


def nearest_mean(x: np.ndarray, y: np.ndarray, train: np.ndarray, n_cls: int) -> np.ndarray:
    z = _standardise(x, train)
    means = np.stack([z[train & (y == c)].mean(axis=0) for c in range(n_cls)])
    d = ((z[:, None, :] - means[None, :, :]) ** 2).sum(axis=2)
    return d.argmin(axis=1)


def gaussian(x: np.ndarray, y: np.ndarray, train: np.ndarray, n_cls: int) -> np.ndarray:
    """Quadratic discriminant: one full-covariance Gaussian per class, class priors."""
    z = _standardise(x, train)
    score = np.empty((z.shape[0], n_cls))
    n_train = int(train.sum())
    for c in range(n_cls):
        zc = z[train & (y == c)]
        mu = zc.mean(axis=0)
        cov = np.cov(zc, rowvar=False) + 1e-6 * np.eye(z.shape[1])
        _, logdet = np.linalg.slogdet(cov)
        d = z - mu
        maha = np.einsum("ij,jk,ik->i", d, np.linalg.inv(cov), d)
        score[:, c] = -0.5 * (maha + logdet) + np.log(zc.shape[0] / n_train)
    return score.argmax(axis=1)


def accuracy(pred: np.ndarray, y: np.ndarray, test: np.ndarray, n_cls: int) -> dict[str, float]:
    p, t = pred[test], y[test]
    recall = [float((p[t == c] == c).mean()) if (t == c).any() else np.nan for c in range(n_cls)]
    return {
        "acc": float((p == t).mean()),
        "mean_recall": float(np.nanmean(recall)),
        "recall": recall,
    }


# ------------------------------------------------------------------ report pieces
def _f(v: float, nd: int = 2) -> str:
    return "n/a" if not np.isfinite(v) else f"{v:.{nd}f}"


def quantile_table(ds: Dataset) -> list[str]:
    groups: list[tuple[str, np.ndarray]] = [(c, ds.label == i) for i, c in enumerate(ds.classes)]
    if len(ds.groups["ground"]) > 1:
        groups.append((ds.group_label("ground"), ds.mask("ground")))
    cols = {m: ds.col(m) for m in MAIN}
    cols["r (m)"] = ds.radius
    head = "| class | points | " + " | ".join(cols) + " |"
    out = [head, "|" + "---|" * (len(cols) + 2)]
    for name, m in groups:
        cells = []
        for v in cols.values():
            if m.any():
                cells.append(" / ".join(_f(q) for q in np.quantile(v[m], QUANTILES)))
            else:
                cells.append("n/a")
        out.append(f"| {name} | {int(m.sum()):,} | " + " | ".join(cells) + " |")
    return out


def pair_aucs(ds: Dataset) -> dict[tuple[str, str], dict[str, float]]:
    res = {}
    for a, b in ds.pairs:
        ma, mb = ds.mask(a), ds.mask(b)
        res[(a, b)] = {nm: auc(ds.mat[ma, j], ds.mat[mb, j]) for j, nm in enumerate(ds.names)}
    return res


def _best(d: dict[str, float], names: list[str] | None = None) -> tuple[str, float]:
    items = [(k, v) for k, v in d.items() if names is None or k in names]
    return max(items, key=lambda kv: abs(kv[1] - 0.5))


def _sep(v: float) -> float:
    """max(AUC, 1 - AUC): how well one threshold splits the pair, either way round."""
    return abs(v - 0.5) + 0.5


def _pair_label(ds: Dataset, a: str, b: str) -> str:
    la, lb = ds.group_label(a), ds.group_label(b)
    if (la, lb) == (a, b):
        return f"{a} vs {b}"
    return f"{a} vs {b} ({la} vs {lb})"


def auc_table(ds: Dataset, aucs: dict[tuple[str, str], dict[str, float]]) -> list[str]:
    shown = [n for n in ds.names if not n.startswith("spin_")]
    spin = [n for n in ds.names if n.startswith("spin_")]
    head = "| pair | " + " | ".join(shown) + (" | best spin bin" if spin else "") + " | best |"
    out = [head, "|" + "---|" * (len(shown) + 2 + bool(spin))]
    for (a, b), d in aucs.items():
        cells = [_f(d[n]) for n in shown]
        if spin:
            sb, sv = _best(d, spin)
            cells.append(f"{sb} {_f(sv)}")
        bn, bv = _best(d)
        out.append(f"| {_pair_label(ds, a, b)} | " + " | ".join(cells) + f" | **{bn} {_f(bv)}** |")
    return out


def height_cell_table(ds: Dataset) -> list[str]:
    cells = sorted(ds.heights)
    out = [
        "| pair | "
        + " | ".join(f"{c:g} m" + (" (used)" if c == ds.cell else "") for c in cells)
        + " |",
        "|" + "---|" * (len(cells) + 1),
    ]
    for a, b in KEY_PAIRS:
        ma, mb = ds.mask(a), ds.mask(b)
        vals = [_f(auc(ds.heights[c][ma], ds.heights[c][mb])) for c in cells]
        out.append(f"| {a} vs {b} | " + " | ".join(vals) + " |")
    veg = ds.mask("vegetation")
    vals = [_f(float((ds.heights[c][veg] < 1.0).mean())) for c in cells]
    out.append("| share of vegetation below 1 m | " + " | ".join(vals) + " |")
    return out


@dataclass
class ClsResult:
    task: str
    classes: list[str]
    method: str
    split: str
    acc: float
    mean_recall: float
    recall: list[float]


NCM = "nearest class mean, 5 main features"
QDA = "Gaussian (QDA), " + ", ".join(GAUSS3)


def classify(ds: Dataset, seed: int) -> list[ClsResult]:
    res: list[ClsResult] = []
    y3 = np.full(ds.label.shape, -1, dtype=np.int64)
    for i, g in enumerate(KEY):
        y3[ds.mask(g)] = i
    tasks = [
        ("3 key groups", list(KEY), y3),
        (f"all {len(ds.classes)} classes", ds.classes, ds.label.astype(np.int64)),
    ]
    main = np.stack([ds.col(m) for m in MAIN], axis=1)
    g3 = np.stack([ds.col(m) for m in GAUSS3], axis=1)
    for split_name, train_all in splits(ds, seed).items():
        for task, names, y in tasks:
            keep = y >= 0
            n_cls = len(names)
            if any((train_all & keep & (y == c)).sum() < 10 for c in range(n_cls)):
                continue  # a class (nearly) missing from the training half
            for method, fn, x in ((NCM, nearest_mean, main), (QDA, gaussian, g3)):
                xk, yk, tr = x[keep], y[keep], train_all[keep]
                a = accuracy(fn(xk, yk, tr, n_cls), yk, ~tr, n_cls)
                res.append(
                    ClsResult(
                        task, names, method, split_name, a["acc"], a["mean_recall"], a["recall"]
                    )
                )
    return res


def classify_table(rs: list[ClsResult]) -> list[str]:
    out = [
        "| task | classifier | held-out split | accuracy | mean recall | recall per class |",
        "|---|---|---|---|---|---|",
    ]
    for r in rs:
        rec = ", ".join(f"{c} {_f(v)}" for c, v in zip(r.classes, r.recall, strict=True))
        out.append(
            f"| {r.task} | {r.method} | {r.split} | **{_f(r.acc, 3)}** | "
            f"{_f(r.mean_recall, 3)} | {rec} |"
        )
    return out


PLAIN = "plain (eq 3-1): raw l3, l2 - l3, l1 - l2"
NORM = "normalised (eq 3-2): the three logs"
SCALED = "plain, median-scaled feature columns"
WANT = {"facade": 1, "ground": 1, "vegetation": 0}  # surfaceness / clutterness


def saliency_check(ds: Dataset) -> dict[str, dict[str, float]]:
    """Fraction of points whose largest saliency component is the expected one."""
    variants = {
        PLAIN: ds.plain_raw,
        NORM: np.stack([ds.col(n) for n in SALIENCY_NAMES], axis=1),
        SCALED: np.stack([ds.col(f"plain_{n}") for n in SALIENCY_NAMES], axis=1),
    }
    out: dict[str, dict[str, float]] = {}
    for vname, v in variants.items():
        arg = v.argmax(axis=1)
        row = {g: float((arg[ds.mask(g)] == j).mean()) for g, j in WANT.items()}
        planar = ds.mask("facade") | ds.mask("ground")
        row["planar (facade + ground)"] = float((arg[planar] == 1).mean())
        row["mean of the 3"] = float(np.mean([row[g] for g in WANT]))
        out[vname] = row
    return out


def saliency_table(sc: dict[str, dict[str, float]]) -> list[str]:
    cols = list(next(iter(sc.values())))
    out = ["| saliency | " + " | ".join(cols) + " |", "|" + "---|" * (len(cols) + 1)]
    for v, row in sc.items():
        out.append(f"| {v} | " + " | ".join(_f(row[c], 3) for c in cols) + " |")
    return out


def eigen_shape_lines(ds: Dataset) -> list[str]:
    """Median eigenvalue ratios and support radius of the key groups."""
    w = ds.eigenvalues
    l1 = np.where(w[:, 0] > 0, w[:, 0], 1.0)
    out = [
        "| group | median l2/l1 | median l3/l1 | median r (m) | share with r > 0.5 m |",
        "|---|---|---|---|---|",
    ]
    for g in KEY:
        m = ds.mask(g)
        out.append(
            f"| {g} | {_f(float(np.median(w[m, 1] / l1[m])))} | "
            f"{_f(float(np.median(w[m, 2] / l1[m])), 3)} | {_f(float(np.median(ds.radius[m])))} | "
            f"{_f(float((ds.radius[m] > 0.5).mean()), 3)} |"
        )
    return out


PLANAR = "planar (facade + ground)"


def _compare(a: float, b: float) -> str:
    if abs(a - b) < 0.02:
        return "about as good as"
    return "better than" if a > b else "worse than"


def _verdict(sep: float) -> str:
    if sep >= 0.95:
        return "separate well"
    if sep >= 0.85:
        return "separate fairly well"
    if sep >= 0.7:
        return "separate only partly"
    return "do not separate"


def conclusion(
    ds: Dataset,
    aucs: dict[tuple[str, str], dict[str, float]],
    rs: list[ClsResult],
    sc: dict[str, dict[str, float]],
) -> list[str]:
    lines = []
    for (a, b), d in aucs.items():
        bn, bv = _best(d)
        geo = {
            n: d[n] for n in ds.names if not n.startswith("spin_") and n not in ("nr", "ng", "nb")
        }
        gn, gv = _best(geo)
        direction = "higher" if bv > 0.5 else "lower"
        others = ", ".join(
            f"{n} {_f(d[n], 3)}"
            for n in ("abs_nz", "clutterness", "surfaceness", "height")
            if n != bn
        )
        line = (
            f"- **{_pair_label(ds, a, b)}: {_verdict(_sep(bv))}.** Best single feature `{bn}`, "
            f"AUC {_f(bv, 3)} ({a} {direction}); {others}."
        )
        if gn != bn:
            line += (
                f" Geometry alone: best `{gn}`, AUC {_f(gv, 3)} "
                f"({_verdict(_sep(gv)).replace('separate', 'separates')})."
            )
        lines.append(line)
    by = {(r.task, r.split, r.method): r for r in rs}
    for split in ("random half", "spatial half"):
        q, n = by.get(("3 key groups", split, QDA)), by.get(("3 key groups", split, NCM))
        if q and n:
            lines.append(
                f"- 3 key groups, held-out {split}: Gaussian on {', '.join(GAUSS3)} accuracy "
                f"**{_f(q.acc, 3)}** (mean recall {_f(q.mean_recall, 3)}; "
                + ", ".join(f"{c} {_f(v)}" for c, v in zip(q.classes, q.recall, strict=True))
                + f"); nearest class mean accuracy {_f(n.acc, 3)} (mean recall "
                f"{_f(n.mean_recall, 3)})."
            )
    allc = [r for r in rs if r.task.startswith("all") and r.split == "spatial half"]
    for r in allc:
        weak = [f"{c} {_f(v)}" for c, v in zip(r.classes, r.recall, strict=True) if v < 0.5]
        if weak:
            lines.append(
                f"- All {len(r.classes)} classes, {r.method}, spatial half: accuracy "
                f"{_f(r.acc, 3)}, but recall below 0.5 for " + ", ".join(weak) + "."
            )
    pl, no = sc[PLAIN], sc[NORM]
    veg = ds.mask("vegetation")
    l3_l2 = ds.eigenvalues[:, 2] / np.maximum(ds.eigenvalues[:, 1], 1e-30)
    lines.append(
        "- Largest saliency component is the expected one (surfaceness for facade and ground, "
        f"clutterness for vegetation), facade / ground / vegetation: plain {_f(pl['facade'], 3)} / "
        f"{_f(pl['ground'], 3)} / {_f(pl['vegetation'], 3)}, normalised {_f(no['facade'], 3)} / "
        f"{_f(no['ground'], 3)} / {_f(no['vegetation'], 3)}. Normalised saliency is "
        f"{_compare(no[PLANAR], pl[PLANAR])} plain on the planar groups ({_f(no[PLANAR], 3)} vs "
        f"{_f(pl[PLANAR], 3)}) and {_compare(no['vegetation'], pl['vegetation'])} plain on "
        "vegetation: the argmax of eq 3-2 can be clutterness only where r > 0.5 m (vegetation "
        f"median r {_f(float(np.median(ds.radius[veg])))} m, median l3/l2 "
        f"{_f(float(np.median(l3_l2[veg])))}). As a threshold feature rather than an argmax, "
        f"clutterness still separates ground from vegetation (AUC "
        f"{_f(aucs[('ground', 'vegetation')]['clutterness'], 3)})."
    )
    return lines


def _commit() -> str:
    try:
        r = subprocess.run(
            ["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            check=True,
        )
        return r.stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


# ------------------------------------------------------------------ main
@dataclass
class SectionResult:
    ds: Dataset
    aucs: dict[tuple[str, str], dict[str, float]]
    cls: list[ClsResult]
    sal: dict[str, dict[str, float]]


def summary(results: list[SectionResult]) -> list[str]:
    """The overall answer, one line per key pair, classifier and saliency test."""
    short = {r.ds.name: r.ds.name.split(" (")[0] for r in results}
    out = ["## Summary", ""]
    seps: list[tuple[float, str]] = []
    for a, b in KEY_PAIRS:
        parts = []
        for r in results:
            d = r.aucs[(a, b)]
            bn, bv = _best(d)
            seps.append((_sep(bv), f"{a} vs {b} on {short[r.ds.name]} (`{bn}` AUC {_f(bv, 3)})"))
            parts.append(f"{short[r.ds.name]}: `{bn}` AUC {_f(bv, 3)}")
        out.append(f"- **{a} vs {b}**: " + "; ".join(parts) + ".")
    for r in results:
        q = {c.split: c for c in r.cls if c.task == "3 key groups" and c.method == QDA}
        n = {c.split: c for c in r.cls if c.task == "3 key groups" and c.method == NCM}
        out.append(
            f"- 3-group held-out accuracy, {short[r.ds.name]}: Gaussian "
            + ", ".join(f"{_f(q[s].acc, 3)} ({s})" for s in q)
            + "; nearest class mean "
            + ", ".join(f"{_f(n[s].acc, 3)} ({s})" for s in n)
            + "."
        )
    for r in results:
        pl, no = r.sal[PLAIN], r.sal[NORM]
        out.append(
            f"- Saliency argmax right, {short[r.ds.name]} (planar / vegetation): plain "
            f"{_f(pl['planar (facade + ground)'], 3)} / {_f(pl['vegetation'], 3)}, normalised "
            f"{_f(no['planar (facade + ground)'], 3)} / {_f(no['vegetation'], 3)}."
        )
    worst, where = min(seps)
    out += [
        "",
        (
            "Facade, ground and vegetation separate on both datasets: every key pair has a "
            f"single feature with max(AUC, 1 - AUC) >= {_f(worst, 3)}"
            if worst >= 0.85
            else "Not every key pair separates: the weakest best-feature max(AUC, 1 - AUC) is "
            f"{_f(worst, 3)}"
        )
        + f"; the weakest is {where}.",
        "",
    ]
    return out


def section(ds: Dataset, seed: int) -> tuple[list[str], SectionResult]:
    aucs = pair_aucs(ds)
    rs = classify(ds, seed)
    sc = saliency_check(ds)
    timing = ", ".join(f"{k} {v:.1f} s" for k, v in ds.seconds.items())
    return [
        f"## {ds.name}",
        "",
        ds.description + ".",
        f"Height: z minus the 2 % quantile of z in its {ds.cell:g} m x {ds.cell:g} m grid cell. "
        f"Time: {timing}.",
        "",
        "### Conclusion",
        "",
        *conclusion(ds, aucs, rs, sc),
        "",
        "### Per-class distributions (10 % / 50 % / 90 % quantiles)",
        "",
        "`r (m)` is the support radius (distance to the 16th neighbour), for reference.",
        "",
        *quantile_table(ds),
        "",
        "### Separability: ROC AUC of the first group against the second",
        "",
        "AUC 1 (or 0) means every point of the first group has a larger (smaller) value "
        "than every point of the second; 0.5 means no separation. `best` is the feature with "
        "the largest |AUC - 0.5|. AUC depends only on ranks, so `clutterness` (log l3) and "
        "`plain_clutterness` (log(1 + l3/median)), both increasing in l3, have the same AUC "
        "(up to the 1e-12 floor and float32 ties); only surfaceness and curveness differ, "
        "through the division by r.",
        "",
        *auc_table(ds, aucs),
        "",
        "Height AUC by ground cell size (and the share of vegetation points less than 1 m "
        "above their cell's ground, which is large when a cell under a crown has no ground "
        "return):",
        "",
        *height_cell_table(ds),
        "",
        "### Held-out classification accuracy",
        "",
        "Trained on one half, tested on the other. Features are standardised with the "
        "training half's mean and standard deviation; the Gaussian classifier (one "
        "full-covariance Gaussian per class) uses the training class frequencies as priors, "
        "so small classes lose to large ones. The random half is optimistic (test points "
        "have training neighbours a few cm away); the spatial half splits the cloud at the "
        "median of its main horizontal axis.",
        "",
        *classify_table(rs),
        "",
        "### Normalised vs plain saliency (the thesis's claim for eq 3-2)",
        "",
        "Fraction of the points of each group whose largest saliency component is the "
        "expected one: surfaceness for the planar groups (facade, ground), clutterness for "
        "vegetation. Plain saliency: the raw values l3, l2 - l3, l1 - l2 (all m^2) are "
        "compared. Normalised saliency: the three logs log l3, log(l2/r - l3), "
        "log((l1 - l2)/r) are compared as they are. They are not on one scale (l2/r is in "
        "m, l3 in m^2), so this test depends on r in metres: clutterness > surfaceness needs "
        "2 l3 > l2/r, i.e. l3/l2 > 1/(2r) with r in m; since l3 <= l2 that is impossible for "
        "**r <= 0.5 m**, and at r = 0.6 m it still needs l3/l2 > 0.83. On plain saliency "
        "clutter wins only for nearly isotropic regions (l3 > l2 - l3 and l3 > l1 - l2, e.g. "
        "l3/l2 > 0.5). The table below the first one gives the median eigenvalue ratios and "
        "radii behind these numbers. The third row (the plain-saliency columns "
        "of the feature matrix, log(1 + s/median(s)) per component, medians over the whole "
        "cloud) is for reference only.",
        "",
        *saliency_table(sc),
        "",
        "Shape and size of the support regions:",
        "",
        *eigen_shape_lines(ds),
        "",
    ], SectionResult(ds, aucs, rs, sc)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=300_000, help="synthetic block size")
    ap.add_argument("--seed", type=int, default=0, help="synthetic seed and split seed")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "feature_report.md")
    ap.add_argument("--oakland", type=Path, default=OAKLAND, help="Oakland validation block")
    ap.add_argument(
        "--no-spin", action="store_true", help="leave the 5 x 5 spin images out of the AUCs"
    )
    args = ap.parse_args(argv)
    spin = not args.no_spin

    t0 = time.perf_counter()
    datasets = [load_synthetic(args.points, args.seed)]
    if args.oakland.exists():
        datasets.append(load_oakland(args.oakland))
    else:
        print(f"warning: {args.oakland} not found; Oakland skipped", file=sys.stderr)
    body: list[str] = []
    results: list[SectionResult] = []
    for ds in datasets:
        compute_features(ds, spin=spin)
        lines, res = section(ds, args.seed)
        body += lines
        results.append(res)
        print(f"{ds.name}: done ({time.perf_counter() - t0:.1f} s)", file=sys.stderr)
    cmd = " ".join(["benchmarks/feature_report.py", *(sys.argv[1:] if argv is None else argv)])
    header = [
        "# Per-class feature distributions and separability",
        "",
        f"Generated by `.venv/bin/python {cmd}` (commit `{_commit()}`, "
        f"Python {platform.python_version()}, numpy {np.__version__}; "
        f"{time.perf_counter() - t0:.0f} s in all). Do not edit by hand: run the script again.",
        "",
        f"Features: `workers.features.feature_matrix` on k = {K} nearest-neighbour support "
        "regions (`point_features`, pgeof backend, normals with n_z >= 0): normalised "
        "saliency (eq 3-2: clutterness log l3, surfaceness log(l2/r - l3), curveness "
        "log((l1 - l2)/r), r the distance to the 16th neighbour in m), the plain saliency "
        "(eq 3-1) as `plain_*` = log(1 + s / median(s)), `abs_nz` = |n_z| of the TLS normal, "
        "`height` above the local ground (m) and, where the data has colour, normalised RGB "
        "`nr, ng, nb` (eq 2-3)."
        + (
            " Spin images (5 x 5 bins over each point's own 16-NN radius) enter the AUC "
            "table only, as the best of their 25 bins."
            if spin
            else ""
        ),
        "",
        "Key groups: **facade** (synthetic: man-made; Oakland: facade = fine codes 1400, "
        "1401, 1412), **ground** (synthetic: pathway + terrain; Oakland: 1200, 1202, 1203, "
        "1206, 1301), **vegetation** (synthetic: vegetation; Oakland: 1300, 1306). "
        "Ground cells: 0.5 m on the synthetic block (about the pipeline's division size, "
        "120 m / 400 = 0.3 m), 2 m on Oakland (mobile scan, sparse away from the road). "
        "Statistics: numpy only; AUC = (sum of the ranks of the first group - n1 (n1 + 1)/2) "
        "/ (n1 n2), ties at their average rank.",
        "",
    ]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(header + summary(results) + body))
    print(f"wrote {args.out} in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
