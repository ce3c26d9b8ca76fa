"""Point-level refinement of the mCRF where super-voxels are not enough (beyond the thesis).

The thesis's classifier labels a point through the super-voxels that hold it
(eq 5-12): every point of a super-voxel takes its class. Where a super-voxel
straddles two classes (a trunk's foot in the ground, a facade's edge under a
roof, a pole against a wall) that is wrong for some of its points, and the
point-level CRF of thesis 5.5 (``[mcrf] model = "point"``), which labels
every point from its own k-NN region, is more accurate there but costs a
k-NN feature query and a BP node per point of the block.

The refinement (issue 18, beyond the thesis) runs the point CRF only where the
super-voxels are in doubt:

1. **Candidates** (:func:`select_supervoxels`), vectorised over the
   super-voxels: (a) a small margin ``top1 - top2`` of the super-voxel
   posterior P_sv (``refine_margin``); (b) class boundaries: a super-voxel
   joined by an edge of the points' k-NN graph to a super-voxel of another
   label (``refine_boundary``); (c) mixed member votes: a super-voxel some of
   whose members take another label by eq 5-12 (they lie in a super-voxel of
   another label too, ``refine_mixed``); (d) thin, linear shapes: the
   linearity ``(l1 - l2) / l1`` of its eigenvalues at least
   ``refine_linear`` (0 = off). Every point of a candidate is refined
   (:func:`refined_points`).
2. **Point CRF with priors** (:func:`refine_marginals`): the refined points are
   the nodes of the point CRF over their own k-NN graph (its trained node and
   edge potentials, eqs 5-7 .. 5-9), with the node potential
   ``phi_i(c) = w_c . x_i + refine_weight * log P_sv,i(c)`` where P_sv,i is the
   point's eq 5-12 posterior (the normalised product over its super-voxels).
   Points outside the set that are k-NN neighbours of refined points may join
   as fixed boundary nodes clamped to their super-voxel label
   (``refine_ring``) or be left out. Inference is the loopy BP of
   :func:`workers.crf.crf_marginals` (eq 5-11).

The rest keep their super-voxel label. The defaults were chosen on the
validation scenes of ``benchmarks/bench_refine.py`` (random layouts 22 and 23
with the model trained on layout 21, and the Oakland validation block
part3_am with the model trained on part3_an; ``benchmarks/README.md``): mixed
votes and margin < 0.5 select 14-17 % of the synthetic points and 5 % of
Oakland's, and w = 0.25 raised OA / mIoU from 0.9795 / 0.850 to 0.9957 / 0.930
(layout 22; the point CRF alone 0.9961 / 0.898) while keeping Oakland's OA
and raising its mIoU (0.788 -> 0.791, where the point CRF alone reaches 0.635).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from .crf import CRFParams, crf_marginals, edge_features, standardise
from .errors import ShapeError
from .params import Params, flag, number, param

if TYPE_CHECKING:
    from .mcrf import SubModel

__all__ = [
    "RefineParams",
    "Selection",
    "margins",
    "point_posteriors",
    "refine_marginals",
    "refined_points",
    "select_supervoxels",
]

CLAMP = 1e3  # log-units by which a fixed boundary node's other classes are ruled out


@dataclass(frozen=True)
class RefineParams(Params):
    """Point-level refinement of the mCRF (module notes; each field's declaration gives
    its unit and range). Every key applies at inference: an existing model file works
    with the refinement on or off."""

    SECTION: ClassVar[str] = "mcrf"
    refine: bool = param(
        True, flag(), source="beyond the thesis (issue 18, benchmarks/bench_refine.py)",
        inference=True,
        doc="Refine the points of doubtful super-voxels with the point-level CRF, the "
        "super-voxel posteriors as priors (workers.refine); not with model = \"point\". On "
        "by default: on the validation scenes it raised the mCRF's OA / mIoU from "
        "0.9795 / 0.850 to 0.9957 / 0.930 (random layout 22), 0.9789 / 0.830 to "
        "0.9952 / 0.910 (layout 23) and 0.9768 / 0.788 to 0.9768 / 0.791 (Oakland part3_am), "
        "refining 17 %, 14 % and 5 % of the points.",
    )  # fmt: skip
    refine_margin: float = param(
        0.5, number(0, 1), source="beyond the thesis (benchmarks/bench_refine.py)",
        inference=True,
        doc="A super-voxel whose posterior margin (top1 - top2) is below this is refined; "
        "0 = no margin criterion. The mCRF's posteriors are sharp: at 0.5 it picks under 1 % "
        "of the super-voxels of the validation scenes, and alone it closes little of the gap "
        "(OA 0.9785 -> 0.9797 at 0.3 on layout 22), but with the mixed votes it raises "
        "layout 22's mIoU from 0.9321 (0) to 0.9379 (0.5; 0.9 gives the same; w = 0).",
    )  # fmt: skip
    refine_boundary: bool = param(
        False, flag(), source="beyond the thesis (benchmarks/bench_refine.py)", inference=True,
        doc="Refine the super-voxels that share a k-NN edge of their points with a "
        "super-voxel of another label (class boundaries; a k-NN query over all points). "
        "Off: on top of the mixed votes it raised the refined share from 0.17 to 0.22 "
        "(layout 22, w = 0) for +0.0001 OA and +0.0004 mIoU, and on Oakland from 0.05 to "
        "0.10 for +0.0006 OA and +0.0017 mIoU (w = 0.5).",
    )  # fmt: skip
    refine_mixed: bool = param(
        True, flag(), source="beyond the thesis (benchmarks/bench_refine.py)", inference=True,
        doc="Refine the super-voxels some of whose members take another label by eq 5-12 "
        "(mixed member votes): the criterion that matters (alone it picks 17 % of the "
        "points and gives nearly all of the gain, benchmarks/README.md).",
    )  # fmt: skip
    refine_linear: float = param(
        0.0, number(0, 1), source="beyond the thesis (benchmarks/bench_refine.py)",
        inference=True,
        doc="Refine the super-voxels whose linearity (l1 - l2) / l1 is at least this "
        "(thin shapes: trunks, poles, wires); 0 = off (at 0.9 it added nothing on the "
        "validation scenes: mIoU 0.9395 against 0.9428 without, layout 22, w = 0).",
    )  # fmt: skip
    refine_weight: float = param(
        0.25, number(0, 100), source="beyond the thesis (benchmarks/bench_refine.py)",
        inference=True,
        doc="w of the prior: a refined point's node potential is the point CRF's unary "
        "score + w log P_sv; 0 = the point CRF alone on the refined points. The largest "
        "mean validation mIoU gain among the w that lower neither OA nor mIoU on any "
        "validation scene: mIoU layout 22 / 23 / Oakland part3_am at w = 0 0.939 / 0.926 / "
        "0.7835 (below the mCRF's 0.7879 on Oakland, whose point CRF is weak), 0.25 "
        "0.930 / 0.910 / 0.7914, 0.5 0.907 / 0.885 / 0.7942, 1 (Oakland) 0.7921.",
    )  # fmt: skip
    refine_ring: bool = param(
        False, flag(), source="beyond the thesis (benchmarks/bench_refine.py)", inference=True,
        doc="Join the unrefined k-NN neighbours of refined points to their CRF as fixed "
        "boundary nodes (clamped to their super-voxel label); false = leave them out "
        "(fixed, at w = 0 they lowered layout 22's mIoU from 0.9379 to 0.9333, the trunks' "
        "IoU from 0.72 to 0.70, and cost the features of the ring's points).",
    )  # fmt: skip


@dataclass(frozen=True)
class Selection:
    """The super-voxels chosen for refinement (:func:`select_supervoxels`).

    Attributes
    ----------
    supervoxels : (m,) bool
        Refined super-voxels.
    counts : dict of str to int
        Super-voxels each criterion picked (``margin``, ``boundary``, ``mixed``,
        ``linear``; one super-voxel may count under several) and ``selected``.
    """

    supervoxels: np.ndarray
    counts: dict[str, int]


def margins(P: np.ndarray) -> np.ndarray:
    """top1 - top2 of each row of ``P`` (m, C); 1 for a single class, (0,) for no rows.

    Parameters
    ----------
    P : (m, C) float array, rows sum to 1.

    Returns
    -------
    (m,) float64 in [0, 1].
    """
    p = np.asarray(P, dtype=np.float64)
    if p.ndim != 2:
        raise ShapeError(f"posteriors must be 2-D (m, C), got {p.shape}")
    if p.shape[1] < 2:
        return np.ones(p.shape[0])
    top = np.partition(p, p.shape[1] - 2, axis=1)[:, -2:]
    return top[:, 1] - top[:, 0]


def select_supervoxels(
    P: np.ndarray,
    indptr: np.ndarray,
    members: np.ndarray,
    point_label: np.ndarray,
    point_edges: np.ndarray,
    params: RefineParams,
    *,
    primary: np.ndarray,
    eigenvalues: np.ndarray | None = None,
) -> Selection:
    """The super-voxels to refine (module notes, step 1), vectorised.

    Parameters
    ----------
    P : (m, C) float array
        Super-voxel posteriors (rows sum to 1).
    indptr, members : CSR membership
        Super-voxel s holds ``members[indptr[s]:indptr[s + 1]]`` (point indices in
        0..n - 1).
    point_label : (n,) int array
        Each point's eq 5-12 label (-1: in no super-voxel).
    point_edges : (E, 2) int array
        Edges of the points' k-NN graph (for ``refine_boundary``).
    params : RefineParams
    primary : (n,) int array
        Each point's primary super-voxel (-1: none): the ends of a k-NN edge
        stand for their primary super-voxels.
    eigenvalues : (m, 3) float array, optional
        l1 >= l2 >= l3 of each super-voxel (for ``refine_linear``; without them
        that criterion picks none).

    Returns
    -------
    Selection
    """
    p = np.asarray(P, dtype=np.float64)
    m = p.shape[0]
    ip = np.asarray(indptr, dtype=np.int64)
    mb = np.asarray(members, dtype=np.int64)
    lab = np.asarray(point_label, dtype=np.int64)
    prim = np.asarray(primary, dtype=np.int64)
    e = np.asarray(point_edges, dtype=np.int64).reshape(-1, 2)
    if ip.shape != (m + 1,) or prim.shape != lab.shape:
        raise ShapeError(
            f"indptr {ip.shape} must be ({m + 1},) for {m} super-voxels, and primary "
            f"{prim.shape} the shape of point_label {lab.shape}"
        )
    sel = np.zeros(m, dtype=bool)
    counts = {"margin": 0, "boundary": 0, "mixed": 0, "linear": 0, "selected": 0}
    if m == 0:
        return Selection(sel, counts)
    svlab = p.argmax(axis=1)
    if params.refine_margin > 0:
        a = margins(p) < params.refine_margin
        counts["margin"] = int(a.sum())
        sel |= a
    if params.refine_boundary and e.shape[0]:
        si, sj = prim[e[:, 0]], prim[e[:, 1]]
        ok = (si >= 0) & (sj >= 0)
        si, sj = si[ok], sj[ok]
        diff = svlab[si] != svlab[sj]
        b = np.zeros(m, dtype=bool)
        b[si[diff]] = True
        b[sj[diff]] = True
        counts["boundary"] = int(b.sum())
        sel |= b
    if params.refine_mixed and mb.size:
        owner = np.repeat(np.arange(m), np.diff(ip))
        other = lab[mb] != svlab[owner]
        c = np.bincount(owner[other], minlength=m) > 0
        counts["mixed"] = int(c.sum())
        sel |= c
    if params.refine_linear > 0 and eigenvalues is not None:
        w = np.asarray(eigenvalues, dtype=np.float64).reshape(m, 3)
        lin = (w[:, 0] - w[:, 1]) / np.maximum(w[:, 0], 1e-300)
        d = lin >= params.refine_linear
        counts["linear"] = int(d.sum())
        sel |= d
    counts["selected"] = int(sel.sum())
    return Selection(sel, counts)


def refined_points(
    selected: np.ndarray, indptr: np.ndarray, members: np.ndarray, n_points: int
) -> np.ndarray:
    """The points in at least one selected super-voxel, sorted.

    Parameters
    ----------
    selected : (m,) bool array
    indptr, members : CSR membership of the m super-voxels
    n_points : int, >= 0

    Returns
    -------
    (q,) int64, sorted point indices in 0..n_points - 1.
    """
    s = np.asarray(selected, dtype=bool)
    ip = np.asarray(indptr, dtype=np.int64)
    mb = np.asarray(members, dtype=np.int64)
    owner = np.repeat(np.arange(s.size), np.diff(ip))
    hit = np.zeros(int(n_points), dtype=bool)
    hit[mb[s[owner]]] = True
    return np.flatnonzero(hit).astype(np.int64)


def point_posteriors(
    P: np.ndarray, indptr: np.ndarray, members: np.ndarray, points: np.ndarray
) -> np.ndarray:
    """Eq 5-12's per-point posterior: the normalised product over the super-voxels holding
    each of ``points`` (uniform for a point in none).

    Parameters
    ----------
    P : (m, C) float array
        Super-voxel posteriors.
    indptr, members : CSR membership of the m super-voxels
    points : (q,) int array, sorted, unique

    Returns
    -------
    (q, C) float64, rows sum to 1.
    """
    p = np.asarray(P, dtype=np.float64)
    ip = np.asarray(indptr, dtype=np.int64)
    mb = np.asarray(members, dtype=np.int64)
    pts = np.asarray(points, dtype=np.int64)
    C = p.shape[1]
    if pts.size == 0:
        return np.zeros((0, C))
    owner = np.repeat(np.arange(p.shape[0]), np.diff(ip))
    pos = np.minimum(np.searchsorted(pts, mb), pts.size - 1)
    keep = pts[pos] == mb  # the memberships of the wanted points
    rows, grp = owner[keep], pos[keep]
    logp = np.log(np.clip(p, 1e-300, None))
    acc = np.zeros((pts.size, C))
    for c in range(C):  # one bincount per class (np.add.at on 2-D rows is slower)
        acc[:, c] = np.bincount(grp, weights=logp[rows, c], minlength=pts.size)
    out = np.exp(acc - acc.max(axis=1, keepdims=True))
    return out / out.sum(axis=1, keepdims=True)


def refine_marginals(
    model: SubModel,
    x: np.ndarray,
    edges: np.ndarray,
    prior: np.ndarray,
    params: RefineParams,
    crf: CRFParams,
    *,
    fixed: np.ndarray | None = None,
) -> np.ndarray:
    """Marginals of the point CRF over the refined points with the super-voxel prior
    (module notes, step 2; eq 5-11 by :func:`workers.crf.crf_marginals`).

    Parameters
    ----------
    model : SubModel
        The trained point-level CRF (``ClassifierModel.point``).
    x : (q, D) float array
        Features of the CRF's nodes (:func:`workers.mcrf_inputs.point_subgraph_inputs`):
        the refined points, then any fixed boundary nodes.
    edges : (E, 2) int array
        The k-NN edges among the nodes.
    prior : (q, C) float array
        Each node's super-voxel posterior (:func:`point_posteriors`); rows of
        fixed nodes are ignored.
    params : RefineParams
        ``refine_weight`` applies.
    crf : CRFParams
        The BP settings.
    fixed : (q,) int array, optional
        A class index to clamp each node to, -1 for a free node (None: all free).

    Returns
    -------
    (q, C) float64, rows sum to 1 (a fixed node's marginal is its clamped class).
    """
    X = np.asarray(x, dtype=np.float64)
    pr = np.asarray(prior, dtype=np.float64)
    q = X.shape[0]
    C = model.weights.n_classes
    if pr.shape != (q, C):
        raise ShapeError(f"prior must have shape ({q}, {C}) for {q} nodes, got {pr.shape}")
    if q == 0:
        return np.zeros((0, C))
    offset = params.refine_weight * np.log(np.clip(pr, 1e-300, None))
    if fixed is not None:
        fx = np.asarray(fixed, dtype=np.int64)
        if fx.shape != (q,):
            raise ShapeError(f"fixed must have shape ({q},), got {fx.shape}")
        clamp = fx >= 0
        offset[clamp] = -CLAMP
        offset[np.flatnonzero(clamp), fx[clamp]] = CLAMP
    z = standardise(X, model.mean, model.std, model.bounds)
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    if model.weights.edge.shape[2] == 0:
        e = e[:0]
    return crf_marginals(
        model.weights, z, e, edge_features(z, e), crf, bins=model.bins, offset=offset
    )
