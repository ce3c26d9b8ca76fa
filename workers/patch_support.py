"""The support of the plane patches: which points one RANSAC search sees (beyond the thesis).

Algorithm 5-1 (thesis 5.4) fits the planar points of each division (5.5: the
scan's xy box cut into 400 x 400) with planes. Two kinds of division break it
(issue 19):

* **rough surfaces**: grass a few centimetres rough, at 0.3 m divisions. A plane
  through one division's points follows the grass's own bumps: its normal is
  off the ground's by the bumps' slope (6 degrees measured), and an inlier
  tolerance from the sensor noise (1.5 sigma) keeps a part of the points only;
* **sparse scans**: an aerial scan of under one point per division gives no
  division enough points for a plane.

So the search's unit is a *support*: the points of one class in a square of
``2^k x 2^k`` divisions (a quadtree cell of level k over the block's core),
chosen per class and then per cell:

1. **The class's scale.** For each level k the points of class c are cut into
   the level's cells and each cell's roughness is measured, the RMS distance
   of its points to their least-squares plane, ``s = sqrt(l3)`` with l3 the
   smallest eigenvalue of the cell's covariance; ``m_c(k)`` is its median over
   the class's cells of at least ``MIN_ROUGHNESS_POINTS`` points. A surface
   rough at a scale shows a roughness that grows with the cell while the cell
   is within that scale and stops growing past it; sensor noise does not grow.
   The class's level ``k_c`` is the first k whose roughness is within the
   sensor noise (``m_c(k) <= sigma``) or does not grow to the next level
   (``m_c(k + 1) <= growth * m_c(k)``); none of them (a roughness that grows at
   every level, as on a curved surface): level 0, the thesis's divisions.
2. **Enough points, spread enough.** A support of fewer than ``points``
   points, or whose least-squares normal is uncertain by more than
   ``normal_error`` (the standard error ``max(s, sigma) / sqrt(N l2)`` of the
   normal of N points with in-plane spread l2, the middle eigenvalue of their
   covariance: a division that holds one scan line of a far wall has l2 ~ 0),
   joins the other unresolved points of its parent cell, level by level up to
   ``levels``, so a sparse scan's supports hold enough points for a plane and a
   dense scan's divisions are left as they are.
3. **The tolerance.** Each support's inlier threshold (eq 5-15) is
   ``tau = max(tau_factor * sigma, rough_factor * s)`` with
   ``s = min(s_support, m_c(k), max_roughness)`` at the support's level k: the
   measured roughness where it is above the
   sensor's, but never more than the class's typical one (a support that
   straddles two planes, a wall's corner or two roofs, has a large
   ``s_support`` of its own; its class's median stays at the surface's).

Every support lies in one block's core and is reported under its *anchor*, the
lowest-numbered division of its quadtree cell, so patch ids built from the
anchor stay unique across the job and a dense scan's supports are its
divisions. All steps are vectorised over the cells (``np.unique`` and
``np.bincount`` per level; a level loop and a class loop, both short).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from .errors import ParameterError, ShapeError
from .params import Params, integer, number, param

__all__ = ["MIN_ROUGHNESS_POINTS", "PatchSupport", "SupportParams", "patch_support"]

#: fewest points of a cell whose roughness enters a class's median
MIN_ROUGHNESS_POINTS = 6


@dataclass(frozen=True)
class SupportParams(Params):
    """The supports of the RANSAC searches (module notes; each field's declaration
    gives its unit, range and source)."""

    SECTION: ClassVar[str] = "ransac"
    points: int = param(
        30, integer(0, 1_000_000), unit="points",
        source="beyond the thesis (issue 19: sparse scans; benchmarks/bench_rough_ground.py)",
        doc="A support of fewer points of its class joins its quadtree parent (up to "
        "levels); 0 = never (the thesis: one division, whatever it holds).",
    )  # fmt: skip
    levels: int = param(
        5, integer(0, 12), unit="quadtree levels",
        source="beyond the thesis (issue 19)",
        doc="Largest support: 2^levels x 2^levels divisions; 0 = the divisions themselves "
        "(the thesis, 5.5).",
    )  # fmt: skip
    normal_error: float = param(
        1.5, number(0, 90), unit="degrees",
        source="beyond the thesis (issue 19: line-like divisions; bench_rough_ground.py)",
        doc="A support whose least-squares normal is less certain than this joins its "
        "quadtree parent: max(s, sigma) / sqrt(N l2) with s its roughness, N its points, l2 "
        "its in-plane spread (a division holding one scan line has l2 ~ 0); 0 = off.",
    )  # fmt: skip
    growth: float = param(
        1.1, number(1, 100), source="beyond the thesis (issue 19: rough ground)",
        doc="A class is rough at a level while its median roughness grows by more than this "
        "factor to the next level; its supports are then taken a level larger.",
    )  # fmt: skip
    max_roughness: float = param(
        0.05, number(0, 10, lo_open=True), unit="metres",
        source="beyond the thesis (issue 19; bench_rough_ground.py)",
        doc="The measured roughness is taken at most this (so tau <= rough_factor x this): "
        "a large sparse support straddles several surfaces, and a surface rougher than this "
        "is no plane at that scale.",
    )  # fmt: skip
    rough_factor: float = param(
        2.5, number(0, 100), source="eq 5-15 (the tolerance from the measured roughness: "
        "beyond the thesis, issue 19)",
        doc="Inlier threshold tau = max(tau_factor x sigma, rough_factor x s), s the "
        "support's measured roughness capped at its class's median; 0 = the sensor's "
        "tau_factor x sigma alone (the thesis).",
    )  # fmt: skip


@dataclass(frozen=True)
class PatchSupport:
    """The supports of a block's planar points.

    Attributes
    ----------
    group : (n,) int64
        Each point's support, 0..G-1, or -1 for points that take no part.
    anchor : (G, 2) int64
        The (column, row) of each support's anchor division, in the cell frame
        of the inputs (the lowest corner of its quadtree cell).
    level : (G,) int64
        Each support's quadtree level (0: one division).
    count : (G,) int64
        Points of each support.
    roughness : (G,) float64
        s of each support (metres): its own RMS plane distance capped at its
        class's median roughness at its level.
    tau : (G,) float64
        Each support's inlier threshold (metres).
    class_of : (G,) int64
        Each support's class code.
    class_level : dict of int to int
        k_c of each class (by its code).
    class_roughness : dict of int to float
        m_c(k_c) of each class (metres; NaN where no cell had enough points).
    """

    group: np.ndarray
    anchor: np.ndarray
    level: np.ndarray
    count: np.ndarray
    roughness: np.ndarray
    tau: np.ndarray
    class_of: np.ndarray
    class_level: dict[int, int]
    class_roughness: dict[int, float]

    @property
    def n_supports(self) -> int:
        return int(self.count.shape[0])

    def point_tau(self) -> np.ndarray:
        """(n,) the inlier threshold of each point's support (NaN outside any)."""
        out = np.full(self.group.shape[0], np.nan)
        m = self.group >= 0
        out[m] = self.tau[self.group[m]]
        return out


def _cell_roughness(
    xyz: np.ndarray, inv: np.ndarray, n: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Point counts, RMS plane distances ``sqrt(l3)`` and in-plane spreads ``l2`` (the
    middle eigenvalue, m^2) of ``n`` cells (``inv``: each point's cell); cells of fewer
    than 3 points get NaN."""
    cnt = np.bincount(inv, minlength=n).astype(np.float64)
    w = np.maximum(cnt, 1.0)
    mean = np.stack([np.bincount(inv, xyz[:, j], minlength=n) for j in range(3)], 1) / w[:, None]
    d = xyz - mean[inv]
    cov = np.empty((n, 3, 3))
    for a in range(3):
        for b in range(a, 3):
            v = np.bincount(inv, d[:, a] * d[:, b], minlength=n) / w
            cov[:, a, b] = v
            cov[:, b, a] = v
    ev = np.linalg.eigvalsh(cov)
    s = np.sqrt(np.maximum(ev[:, 0], 0.0))
    l2 = np.maximum(ev[:, 1], 0.0)
    s[cnt < 3] = np.nan
    l2[cnt < 3] = np.nan
    return cnt.astype(np.int64), s, l2


def _class_scale(
    xyz: np.ndarray, cell: np.ndarray, levels: int, sigma: float, growth: float
) -> tuple[int, np.ndarray]:
    """k_c and m_c(k) for k = 0..levels of one class's points."""
    med = np.full(levels + 1, np.nan)
    for k in range(levels + 1):
        key = (cell[:, 0] >> k) * (1 << 31) + (cell[:, 1] >> k)
        _, inv = np.unique(key, return_inverse=True)
        inv = inv.reshape(-1)
        cnt, s, _ = _cell_roughness(xyz, inv, int(inv.max()) + 1)
        ok = cnt >= MIN_ROUGHNESS_POINTS
        if ok.any():
            med[k] = float(np.median(s[ok]))
    for k in range(levels + 1):
        if not np.isfinite(med[k]):
            continue
        if med[k] <= sigma:
            return k, med
        if k < levels and np.isfinite(med[k + 1]) and med[k + 1] <= growth * med[k]:
            return k, med
    return 0, med


def patch_support(
    xyz: np.ndarray,
    cell: np.ndarray,
    cls: np.ndarray,
    params: SupportParams | None = None,
    *,
    sigma: float,
    tau_factor: float = 1.5,
) -> PatchSupport:
    """The supports of the RANSAC searches over a block's planar points.

    Parameters
    ----------
    xyz : (n, 3) float array, metres
    cell : (n, 2) int array
        Each point's division (column, row), counted from the block's core
        corner (>= 0): quadtree cells are aligned there, so no support leaves
        the block.
    cls : (n,) int array
        Each point's class code; a negative code takes no part.
    params : SupportParams, optional
    sigma : float, > 0
        The sensor's noise sigma (metres): roughness at or below it is noise.
    tau_factor : float, > 0
        The thesis's tau = tau_factor x sigma (eq 5-15).

    Returns
    -------
    PatchSupport
        Supports numbered by class code, then level, then anchor (by column, then row).
    """
    prm = params or SupportParams()
    p = np.asarray(xyz, dtype=np.float64)
    c = np.asarray(cell)
    k = np.asarray(cls)
    n = p.shape[0]
    if p.ndim != 2 or p.shape[1] != 3:
        raise ShapeError(f"patch_support: xyz must have shape (n, 3), got {p.shape}")
    if c.shape != (n, 2) or c.dtype.kind not in "iu":
        raise ShapeError(f"patch_support: cell must be an ({n}, 2) integer array, got {c.shape}")
    if k.shape != (n,) or k.dtype.kind not in "iu":
        raise ShapeError(f"patch_support: cls must be an ({n},) integer array, got {k.shape}")
    if not (np.isfinite(sigma) and sigma > 0):
        raise ParameterError(f"patch_support: sigma must be a number > 0 (metres), got {sigma}")
    if not (np.isfinite(tau_factor) and tau_factor > 0):
        raise ParameterError(f"patch_support: tau_factor must be a number > 0, got {tau_factor}")
    use = k >= 0
    if use.any() and (c[use] < 0).any():
        raise ShapeError("patch_support: cell indices must be >= 0 (from the block's corner)")
    if use.any() and not np.isfinite(p[use]).all():
        raise ShapeError("patch_support: non-finite coordinates")
    c = c.astype(np.int64)
    group = np.full(n, -1, dtype=np.int64)
    anchors: list[np.ndarray] = []
    lev: list[np.ndarray] = []
    cnts: list[np.ndarray] = []
    rough: list[np.ndarray] = []
    taus: list[np.ndarray] = []
    codes: list[np.ndarray] = []
    cls_level: dict[int, int] = {}
    cls_rough: dict[int, float] = {}
    next_id = 0
    for code in np.unique(k[use]).tolist():
        idx = np.flatnonzero(k == code)
        pc, cc = p[idx], c[idx]
        kc, med = _class_scale(pc, cc, prm.levels, sigma, prm.growth)
        cls_level[int(code)] = kc
        # the cap at each level: the class's median roughness there (the nearest level
        # that measured one where a sparse class has too few points per cell)
        fin = np.flatnonzero(np.isfinite(med))
        caps = (
            med[fin[np.abs(fin[None, :] - np.arange(med.size)[:, None]).argmin(axis=1)]]
            if fin.size
            else np.full(med.size, np.inf)
        )
        cls_rough[int(code)] = float(med[kc])
        todo = np.ones(idx.size, dtype=bool)
        for lv in range(kc, prm.levels + 1):
            if not todo.any():
                break
            t = np.flatnonzero(todo)
            key = (cc[t, 0] >> lv) * (1 << 31) + (cc[t, 1] >> lv)
            uk, inv = np.unique(key, return_inverse=True)
            inv = inv.reshape(-1)
            cnt, s, l2 = _cell_roughness(pc[t], inv, uk.size)
            if lv < prm.levels:
                final = cnt >= prm.points
                if prm.normal_error > 0:
                    # the least-squares normal's error: noise over the in-plane spread
                    with np.errstate(divide="ignore", invalid="ignore"):
                        e = np.fmax(s, sigma) / np.sqrt(cnt * l2)
                    final &= np.nan_to_num(e, nan=np.inf) <= np.radians(prm.normal_error)
            else:
                final = np.ones(uk.size, dtype=bool)
            if not final.any():
                continue
            ids = np.full(uk.size, -1, dtype=np.int64)
            ids[final] = next_id + np.arange(int(final.sum()))
            next_id += int(final.sum())
            sel = final[inv]
            group[idx[t[sel]]] = ids[inv[sel]]
            todo[t[sel]] = False
            fk = uk[final]
            anchors.append(np.c_[(fk >> 31) << lv, (fk & ((1 << 31) - 1)) << lv])
            lev.append(np.full(fk.size, lv, dtype=np.int64))
            codes.append(np.full(fk.size, code, dtype=np.int64))
            cnts.append(cnt[final])
            sf = np.fmin(np.nan_to_num(s[final], nan=0.0), min(caps[lv], prm.max_roughness))
            rough.append(sf)
            taus.append(np.maximum(tau_factor * sigma, prm.rough_factor * sf))
    if anchors:
        anchor = np.concatenate(anchors).astype(np.int64)
        level = np.concatenate(lev)
        count = np.concatenate(cnts).astype(np.int64)
        s_all = np.concatenate(rough)
        tau = np.concatenate(taus)
        class_of = np.concatenate(codes)
    else:
        anchor = np.zeros((0, 2), dtype=np.int64)
        level = count = class_of = np.zeros(0, dtype=np.int64)
        s_all = tau = np.zeros(0)
    return PatchSupport(group, anchor, level, count, s_all, tau, class_of, cls_level, cls_rough)
