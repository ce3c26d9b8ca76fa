"""Normals by total least squares and their orientation (thesis 3.3, eq 3-3).

The TLS normal of a support region is the eigenvector of the smallest
eigenvalue of its covariance (eq 3-3; the least-squares plane through the
region's centroid). Its sign is arbitrary; the thesis names two orientations:

* ``"up"``: flip so that n_z >= 0, right for ground and roofs seen by a
  terrestrial scanner;
* ``"mst"``: consistent propagation (Hoppe et al. 1992) over the Riemannian
  graph, the k-NN graph weighted by ``1 - |n_i . n_j|``: its minimum spanning
  tree is walked from the highest point of each connected component (whose
  normal is turned up) and each normal is flipped to agree with its parent,
  which orients overhangs and facades consistently.

The tree walk is vectorised: the flip parities along every root path are
accumulated by pointer jumping (log2(depth) array passes), not node by node.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import breadth_first_order, connected_components, minimum_spanning_tree

from .covariance import region_covariance
from .errors import ParameterError, ShapeError
from .neighbours import Neighbourhoods

__all__ = ["orient_mst", "orient_up", "robust_tls_normals", "tls_normals"]


def tls_normals(eigenvectors: np.ndarray) -> np.ndarray:
    """The TLS normal (eq 3-3): eigenvector of the smallest eigenvalue, (n, 3).

    Parameters
    ----------
    eigenvectors : (n, 3, 3) float array
        Columns ordered by descending eigenvalue, as from
        :func:`workers.covariance.region_covariance`.
    """
    v = np.asarray(eigenvectors, dtype=np.float64)
    if v.ndim != 3 or v.shape[1:] != (3, 3):
        raise ShapeError(f"eigenvectors must have shape (n, 3, 3), got {v.shape}")
    return np.ascontiguousarray(v[:, :, 2])


def robust_tls_normals(
    xyz: np.ndarray,
    *,
    neighbourhoods: Neighbourhoods,
    iterations: int = 5,
    tukey_c: float = 4.685,
) -> np.ndarray:
    """TLS normals refined by iteratively reweighted least squares (unoriented).

    Eq 3-3 on a support region that also holds clutter (thesis 3.2.2: a plane
    with noise plus clutter) tilts the plane; reweighting each region's points
    by Tukey's biweight of their distance to the current plane, with the scale
    from the region's median absolute residual, keeps the plane's points and
    drops the clutter. ``iterations = 0`` is plain TLS.

    Parameters
    ----------
    xyz : (n, 3) float array
    neighbourhoods : Neighbourhoods
        One support region per point.
    iterations : int, 0..50, default 5
        Reweighting passes.
    tukey_c : float, > 0, default 4.685
        Tukey constant in units of the robust scale (4.685: 95 % efficiency).
    """

    if int(iterations) != iterations or not 0 <= iterations <= 50:
        raise ParameterError(f"iterations={iterations!r} must be an integer in 0..50")
    if not (np.isfinite(tukey_c) and tukey_c > 0):
        raise ParameterError(f"tukey_c={tukey_c!r} must be > 0")
    pts = np.asarray(xyz, dtype=np.float64)
    nb = neighbourhoods
    rc = region_covariance(pts, neighbourhoods=nb)
    normal = rc.normals
    if nb.indices.size == 0:
        return normal
    owner = nb.owners()
    counts = nb.counts
    for _ in range(int(iterations)):
        res = np.abs(np.einsum("ij,ij->i", pts[nb.indices] - rc.centroid[owner], normal[owner]))
        # per-region median of |residual|: sort entries by (region, |res|), take the middle
        order = np.lexsort((res, owner))
        mid = nb.indptr[:-1] + (counts - 1) // 2
        med = np.zeros(nb.n)
        has = counts > 0
        med[has] = res[order][mid[has]]
        scale = 1.4826 * med + 1e-12 * (1.0 + np.abs(pts).max())
        u = res / (tukey_c * scale[owner])
        wts = np.where(u < 1.0, (1.0 - u * u) ** 2, 0.0)
        rc = region_covariance(pts, neighbourhoods=nb, weights=wts)
        ok = rc.eigenvalues[:, 0] > 0
        normal = np.where(ok[:, None], rc.normals, normal)
    return normal


def orient_up(normals: np.ndarray) -> np.ndarray:
    """Flip normals so that n_z >= 0 (ties n_z = 0 broken by n_y, then n_x)."""
    n = np.asarray(normals, dtype=np.float64)
    if n.ndim != 2 or n.shape[1] != 3:
        raise ShapeError(f"normals must have shape (n, 3), got {n.shape}")
    flip = n[:, 2] < 0
    flat = np.flatnonzero(n[:, 2] == 0)  # horizontal normals: few, handled apart
    if flat.size:
        f = n[flat]
        key = np.where(f[:, 1] != 0, f[:, 1], f[:, 0])
        flip[flat] = key < 0
    out = n.copy()
    out[flip] *= -1.0
    return out


def orient_mst(
    xyz: np.ndarray, normals: np.ndarray, *, neighbourhoods: Neighbourhoods
) -> np.ndarray:
    """Orient normals consistently over the Riemannian graph (Hoppe et al. 1992).

    Parameters
    ----------
    xyz : (n, 3) float array
        Points (their z picks each component's root: the highest point).
    normals : (n, 3) float array
        Unoriented unit normals.
    neighbourhoods : Neighbourhoods
        The graph's edges, e.g. ``knn(xyz, k=8)``; self-loops are ignored.

    Returns
    -------
    (n, 3) float64
        Normals with consistent signs inside every connected component of the
        graph; each root's normal points up (n_z >= 0).
    """
    pts = np.asarray(xyz, dtype=np.float64)
    nrm = np.asarray(normals, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or nrm.shape != pts.shape:
        raise ShapeError(
            f"xyz and normals must both have shape (n, 3), got {pts.shape}, {nrm.shape}"
        )
    n = pts.shape[0]
    if neighbourhoods.n != n:
        raise ParameterError(f"{neighbourhoods.n} neighbourhoods for {n} points")
    out = orient_up(nrm)
    if n < 2:
        return out
    i = neighbourhoods.owners()
    j = neighbourhoods.indices
    keep = i != j
    i, j = i[keep], j[keep]
    if i.size == 0:
        return out
    # weight 1 - |n_i . n_j|, plus a tiny positive term so parallel normals keep their edge
    wgt = 1.0 - np.abs(np.einsum("ij,ij->i", nrm[i], nrm[j])) + 1e-9
    g = coo_matrix((wgt, (i, j)), shape=(n, n)).tocsr()
    g = g.maximum(g.T)  # symmetric Riemannian graph
    tree = minimum_spanning_tree(g)
    tree = tree + tree.T
    n_comp, comp = connected_components(tree, directed=False)
    parent = np.full(n, -1, dtype=np.int64)
    # the root of each component: its highest point
    order = np.lexsort((-pts[:, 2], comp))
    first = np.r_[True, comp[order][1:] != comp[order][:-1]]
    roots = order[first]
    for r in roots:  # one BFS per component (few); the flips below are vectorised
        nodes, pred = breadth_first_order(tree, int(r), directed=False, return_predecessors=True)
        sel = nodes[1:]
        parent[sel] = pred[sel]
    # parity of each node relative to its parent, then pointer jumping to the root
    has = parent >= 0
    flip = np.zeros(n, dtype=bool)
    flip[has] = np.einsum("ij,ij->i", nrm[has], nrm[parent[has]]) < 0
    anc = np.where(has, parent, np.arange(n))
    par = flip.copy()
    for _ in range(int(np.ceil(np.log2(max(n, 2)))) + 1):
        nxt = anc[anc]
        if np.array_equal(nxt, anc):
            break
        par ^= np.where(anc != np.arange(n), par[anc], False)
        anc = nxt
    # one more sweep: par now holds the parity to the root
    root_up = orient_up(nrm[roots])
    root_sign = np.ones(n)
    rs = np.where(np.einsum("ij,ij->i", nrm[roots], root_up) < 0, -1.0, 1.0)
    root_of = np.empty(n, dtype=np.int64)
    root_of[roots] = np.arange(roots.size)
    root_sign = rs[root_of[anc]]
    sign = np.where(par, -1.0, 1.0) * root_sign
    del n_comp
    return nrm * sign[:, None]
