"""Table 5-1 setting: super-voxel CRF vs point CRF vs logistic regression on synthetic set II.

    .venv/bin/python benchmarks/crf_set2.py [--seeds 20] [--json OUT]

Thesis 4.3.3 / 5.5.1, synthetic set II: a training and a test set, each of 100
points on a plane (Gaussian noise sd 0.01) and 100 clutter points (vegetation)
of which a portion is close to the plane. Here the plane is uniform over
10 x 10 m at z = 0 and the clutter is Gaussian around (8, 8, 1.2) m with sd
(1, 1, 0.6) m, so its lower part reaches down to the plane's corner.

Methods, trained on one set and tested on the other (accuracy over the test
points), for ``--seeds`` scene pairs:

* **super-voxel CRF**: super-voxels (``SupervoxelParams(sigma=0.01, d1=4,
  d2=1)``), their region features, regional edges to the 4 nearest
  super-voxels, CRF trained by ``training`` (pl / bp), points by eq 5-12;
* **mCRF**: that times the local CRF (eq 5-6; trained on mid-points and 4 drawn
  points; at inference, as the pipeline's default, 8 drawn points and P_l the
  geometric mean of the 8 + 1 marginals, ``workers.mcrf.local_term``);
* **point CRF**: every point a node with its 10-NN region features, edges to
  its 4 nearest points;
* **logistic regression**: the point features, node potentials only.

The thesis (table 5-1): CRF on super-voxels 1.0 (train 12.5 s), CRF on points
0.939 (78 s), logistic regression 0.835.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import workers.crf as W  # noqa: E402
import workers.mcrf as M  # noqa: E402
from workers.features import region_features  # noqa: E402
from workers.neighbours import knn  # noqa: E402
from workers.supervoxels import SupervoxelParams, supervoxels  # noqa: E402

SP = SupervoxelParams(sigma=0.01, d1=4.0, d2=1.0)


def set2(seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    plane = np.c_[rng.uniform(0, 10, (100, 2)), rng.normal(0, 0.01, 100)]
    clutter = rng.normal([8.0, 8.0, 1.2], [1.0, 1.0, 0.6], (100, 3))
    return np.r_[plane, clutter], np.r_[np.zeros(100, np.int64), np.ones(100, np.int64)]


def point_features(x: np.ndarray) -> np.ndarray:
    nb = knn(x, k=10)
    g = np.full(x.shape[0], x[:, 2].min())
    return region_features(x, nb.indptr, nb.indices, x, nb.radius, ground_z=g)[0]


def sv_features(x: np.ndarray, sv) -> np.ndarray:
    g = np.full(sv.n_supervoxels, x[:, 2].min())
    return region_features(x, sv.indptr, sv.members, x[sv.seeds], sv.radius, ground_z=g)[0]


def majority(sv, y: np.ndarray) -> np.ndarray:
    owner = np.repeat(np.arange(sv.n_supervoxels), sv.counts)
    votes = np.zeros((sv.n_supervoxels, 2), np.int64)
    np.add.at(votes, (owner, y[sv.members]), 1)
    return votes.argmax(axis=1)


def fit(z, y, e, prm, edges=True):
    return W.fit_crf(z, y, e, W.edge_features(z, e), 2, params=prm, with_edges=edges)[0]


def marg(w, z, e, prm):
    return W.crf_marginals(w, z, e, W.edge_features(z, e), prm)


def run_pair(seed: int, prm: W.CRFParams) -> dict[str, tuple[float, float]]:
    xtr, ytr = set2(2 * seed)
    xte, yte = set2(2 * seed + 1)
    out: dict[str, tuple[float, float]] = {}
    # points
    ftr, fte = point_features(xtr), point_features(xte)
    mu, sd = W.fit_standardiser(ftr)
    ztr, zte = W.standardise(ftr, mu, sd), W.standardise(fte, mu, sd)
    etr, ete = W.knn_edges(xtr, 4), W.knn_edges(xte, 4)
    t = time.perf_counter()
    w = fit(ztr, ytr, etr, prm)
    out["point CRF"] = (
        float((marg(w, zte, ete, prm).argmax(1) == yte).mean()),
        time.perf_counter() - t,
    )
    t = time.perf_counter()
    w = fit(ztr, ytr, etr[:0], prm, edges=False)
    out["logistic regression"] = (
        float((marg(w, zte, ete[:0], prm).argmax(1) == yte).mean()),
        time.perf_counter() - t,
    )
    # super-voxels
    t = time.perf_counter()
    svtr = supervoxels(xtr, params=SP, rng=seed)
    s_tr = sv_features(xtr, svtr)
    mu, sd = W.fit_standardiser(s_tr)
    z = W.standardise(s_tr, mu, sd)
    e = W.knn_edges(xtr[svtr.seeds], 4)
    w = fit(z, majority(svtr, ytr), e, prm)
    t_sv = time.perf_counter() - t
    svte = supervoxels(xte, params=SP, rng=seed)
    zt = W.standardise(sv_features(xte, svte), mu, sd)
    et = W.knn_edges(xte[svte.seeds], 4)
    pr = marg(w, zt, et, prm)
    lab, _ = M.point_labels(pr, svte.indptr, svte.members, xte.shape[0])
    out["super-voxel CRF"] = (float((lab == yte).mean()), t_sv)
    # the local model on top (eq 5-6)
    t = time.perf_counter()
    g = M.local_graph(svtr.seeds, svtr.indptr, svtr.members, 4, np.random.default_rng(seed))
    mu2, sd2 = W.fit_standardiser(ftr[g.points])
    lz = W.standardise(ftr[g.points], mu2, sd2)
    wl = fit(lz, ytr[g.points], g.edges, prm)
    t_l = time.perf_counter() - t
    # inference as the pipeline's default: 8 points drawn, P_l the mean over the 8 + 1
    gt = M.local_graph(svte.seeds, svte.indptr, svte.members, 8, np.random.default_rng(seed))
    lt = W.standardise(fte[gt.points], mu2, sd2)
    pl = M.local_term(
        marg(wl, lt, gt.edges, prm), gt.supervoxel, gt.mid, svte.n_supervoxels, "mean"
    )
    lab2, _ = M.point_labels(M.combine(pl, pr), svte.indptr, svte.members, xte.shape[0])
    out["mCRF (local x regional)"] = (float((lab2 == yte).mean()), t_sv + t_l)
    # the best a labelling of these super-voxels can do
    oracle, _ = M.point_labels(
        np.eye(2)[majority(svte, yte)], svte.indptr, svte.members, xte.shape[0]
    )
    out["(super-voxel majority oracle)"] = (float((oracle == yte).mean()), 0.0)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--training", choices=["pl", "bp"], default="bp")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    prm = W.CRFParams(training=args.training, bp_iterations=50)
    runs = [run_pair(s, prm) for s in range(args.seeds)]
    names = list(runs[0])
    print(f"set II, {args.seeds} train/test pairs, training {args.training!r}")
    print("| method | accuracy (mean) | min | max | train s (mean) | thesis |")
    print("|---|---|---|---|---|---|")
    thesis = {"super-voxel CRF": "1.0 (12.5 s)", "point CRF": "0.939 (78 s)",
              "logistic regression": "0.835"}  # fmt: skip
    res = {}
    for n in names:
        a = np.array([r[n][0] for r in runs])
        t = np.array([r[n][1] for r in runs])
        res[n] = {"mean": float(a.mean()), "min": float(a.min()), "max": float(a.max()),
                  "train_s": float(t.mean())}  # fmt: skip
        print(
            f"| {n} | {a.mean():.3f} | {a.min():.3f} | {a.max():.3f} | {t.mean():.3f} | "
            f"{thesis.get(n, '')} |"
        )
    if args.json:
        args.json.write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
