"""The thesis's comparison method for plane patches: "direct RANSAC" (Hansen et al. 2006).

Thesis 5.4 compares its per-division RANSAC on the classified planar points
with fitting planes to all points, unclassified: the space is cut into fixed
voxels, one plane is fitted in each by RANSAC, low-density patches are dropped,
and co-planar neighbouring patches are grouped.

* One plane per voxel: :func:`workers.ransac_planes.ransac_planes` with
  ``max_planes = 1`` and the voxel as the group (so the same Algorithm 5-1,
  eqs 5-13 .. 5-15), on every point.
* Low density: a patch whose inliers per square metre of its convex hull are
  below ``min_density``, or that holds less than ``min_fraction`` of its
  voxel's points, is dropped (vegetation gives thin, sparse "planes").
* Grouping: patches of voxels that touch (26-neighbourhood) are joined when
  their normals differ by less than ``max_angle`` degrees and each centroid is
  within ``max_offset`` metres of the other's plane (connected components).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import ClassVar

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from .divisions import grouped_points
from .params import Params, nested, number, param
from .plane_geometry import coplanar
from .ransac_planes import PlanePatches, RansacParams, patch_outlines, ransac_planes

__all__ = ["HansenParams", "HansenPatches", "hansen_planes"]


@dataclass(frozen=True)
class HansenParams(Params):
    """Parameters of the direct-RANSAC baseline.

    Each field's declaration gives its unit, valid values and source. ``ransac``
    is the per-voxel fit (its ``max_planes`` is forced to 1 and its
    ``min_fraction`` to this one's).
    """

    SECTION: ClassVar[str] = "ransac"
    voxel: float = param(
        1.0, number(0, 1000, lo_open=True), unit="metres", source="5.4 (Hansen et al. 2006)",
        doc="Side of the cubic voxels.",
    )  # fmt: skip
    min_density: float = param(
        50.0, number(0, 1e9), unit="points per m^2", source="5.4 (Hansen et al. 2006)",
        doc="Patches sparser than this (inliers over their hull area) are dropped.",
    )  # fmt: skip
    min_fraction: float = param(
        0.3, number(0, 1), source="5.4 (Hansen et al. 2006)",
        doc="A patch must hold this share of its voxel's points.",
    )  # fmt: skip
    max_angle: float = param(
        5.0, number(0, 90), unit="degrees", source="5.4 (Hansen et al. 2006)",
        doc="Largest angle between the normals of grouped neighbouring patches.",
    )  # fmt: skip
    max_offset: float = param(
        0.05, number(0, 1e6), unit="metres", source="5.4 (Hansen et al. 2006)",
        doc="Largest distance of a grouped patch's centroid to its neighbour's plane.",
    )  # fmt: skip
    ransac: RansacParams = nested(RansacParams)

    def _check(self) -> None:
        if not isinstance(self.ransac, RansacParams):
            raise self.invalid("ransac", "is out of range; valid: a table of RANSAC keys")


@dataclass(frozen=True)
class HansenPatches:
    """The kept voxel patches and their co-planar groups.

    Attributes
    ----------
    patches : PlanePatches
        One per kept voxel (``group`` is the voxel's key); ``point_patch``
        indexes them.
    voxel : (P, 3) int64
        Integer voxel coordinates of each patch.
    plane_group : (P,) int64
        Connected component of co-planar touching patches, 0..G-1.
    """

    patches: PlanePatches
    voxel: np.ndarray
    plane_group: np.ndarray


def _keep(pp: PlanePatches, keep: np.ndarray) -> PlanePatches:
    """``pp`` restricted to the patches ``keep``, point ids renumbered."""
    new = np.full(pp.n_patches, -1, dtype=np.int64)
    new[keep] = np.arange(int(keep.sum()))
    pt = np.where(pp.point_patch >= 0, new[np.maximum(pp.point_patch, 0)], -1)
    return PlanePatches(
        pp.normal[keep], pp.offset[keep], pp.count[keep], pp.centroid[keep], pp.rms[keep],
        pp.group[keep], pp.hypotheses[keep], pp.inlier_ratio[keep], pt,
    )  # fmt: skip


def hansen_planes(
    xyz: np.ndarray,
    params: HansenParams | None = None,
    *,
    eligible: np.ndarray | None = None,
    rng: np.random.Generator | int | None = None,
) -> HansenPatches:
    """Direct RANSAC: one plane per fixed voxel over all (``eligible``) points.

    Parameters
    ----------
    xyz : (n, 3) float array, metres
    params : HansenParams, optional
    eligible : (n,) bool, optional
        Points that take part (default all).
    rng : numpy Generator or int seed
    """
    prm = params or HansenParams()
    el = np.ones(len(xyz), dtype=bool) if eligible is None else np.asarray(eligible, dtype=bool)
    p, _ = grouped_points(xyz, np.where(el, 0, -1), "hansen_planes", "eligible")
    ijk = np.zeros((p.shape[0], 3), dtype=np.int64)
    if el.any():
        lo = p[el].min(axis=0)
        ijk[el] = np.floor((p[el] - lo) / prm.voxel).astype(np.int64)
    dims = ijk[el].max(axis=0) + 1 if el.any() else np.ones(3, np.int64)
    key = np.where(el, (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2], -1)
    rp = replace(prm.ransac, max_planes=1, min_fraction=prm.min_fraction)
    pp = ransac_planes(p, key.astype(np.int64), rp, rng=rng)
    if pp.n_patches:
        area = patch_outlines(p, pp).area
        dens = pp.count / np.maximum(area, 1e-12)
        pp = _keep(pp, dens >= prm.min_density)
    P = pp.n_patches
    g = pp.group
    vox = np.c_[g // (dims[1] * dims[2]), (g // dims[2]) % dims[1], g % dims[2]].astype(np.int64)
    # co-planar touching patches: candidate pairs from the 13 forward neighbour offsets
    parent = np.arange(P)
    if P > 1:
        order = np.argsort(g)
        gs = g[order]
        cos_max = math.cos(math.radians(prm.max_angle))
        ii, jj = [], []
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                for dz in (-1, 0, 1):
                    if (dx, dy, dz) <= (0, 0, 0):
                        continue  # each unordered pair once
                    nb = vox + [dx, dy, dz]
                    ok = (nb >= 0).all(axis=1) & (nb < dims).all(axis=1)
                    k = (nb[:, 0] * dims[1] + nb[:, 1]) * dims[2] + nb[:, 2]
                    pos = np.searchsorted(gs, k)
                    hit = ok & (pos < P) & (gs[np.minimum(pos, P - 1)] == k)
                    ii.append(np.flatnonzero(hit))
                    jj.append(order[pos[hit]])
        i = np.concatenate(ii)
        j = np.concatenate(jj)
        n, d, c = pp.normal, pp.offset, pp.centroid
        join = coplanar(n[i], d[i], c[i], n[j], d[j], c[j], cos_max, prm.max_offset)

        a = coo_matrix((np.ones(int(join.sum())), (i[join], j[join])), shape=(P, P))
        _, parent = connected_components(a, directed=False)
    return HansenPatches(pp, vox, np.asarray(parent, dtype=np.int64))
