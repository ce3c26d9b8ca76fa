"""The global planes (thesis ch. 6): merge every block's plane patches, cluster them.

After the blocks finish, one Dask task (:func:`planes_task`) reads the job's plane
patches from the store (``patches/``, gathered from the blocks' shards by
:func:`pipeline.outputs.merge_tables`), checks that every patch id is unique,
clusters the patches with :func:`workers.igmm.igmm` (the modified IGMM of
Algorithm 6-1, eqs 6-13 .. 6-16; or the plain IGMM) or :func:`workers.pcm.pcm`
(the thesis's comparison, eqs 6-4 .. 6-6), and writes ``planes/`` to the store.
Above ``[planes] single_task_patches`` patches the modified IGMM runs in regions
(:func:`workers.igmm_regions.igmm_regions`, issue 22): the planes task submits
one task per region to its own cluster (:func:`dask_mapper`, through
``distributed.worker_client``), then joins the regions' planes itself.

``planes/`` holds:

* ``patch_id``, ``patch_cluster`` (the sampler's cluster), ``patch_plane``
  (the plane, -1 when the cluster has fewer than ``min_patches`` patches);
* per plane: ``id``, ``normal``, ``offset`` (n . x + d = 0, the least-squares
  plane of its patches' points), ``count`` (inlier points), ``patches``,
  ``class`` (the LAS code with most points), ``rms`` (of the patch centres),
  ``hull_count`` / ``hull`` (the convex outline of its patches in the plane);
* ``trace_loglik``, ``trace_clusters``, ``trace_alpha``: the sampler per sweep.

A patch's inputs to the IGMM are its centroid, its inliers (the weight) and its
scatter: the second moment of a uniform rectangle of the patch's minimum-area
rectangle, plus its rms along the normal, so that one patch defines its plane.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.classes import CLASSES
from pipeline.config import PlanesConfig
from pipeline.engine.store import TileStore
from pipeline.errors import JobError
from pipeline.io.atomic import write_bytes
from pipeline.io.ply import fan_triangles, write_mesh_ply
from pipeline.outputs import read_patches
from pipeline.report.drawing import id_colours, write_convergence_png
from workers.igmm import igmm
from workers.igmm_regions import Mapper, igmm_regions
from workers.pcm import pcm
from workers.plane_geometry import tls_planes
from workers.ransac_planes import plane_outlines

__all__ = [
    "cluster_patches",
    "dask_mapper",
    "patch_scatter",
    "planes_summary",
    "planes_task",
    "read_planes",
    "write_planes",
]


def patch_scatter(patches: dict[str, np.ndarray]) -> np.ndarray:
    """(P, 3, 3) second central moment of each patch: its rectangle as a uniform
    rectangle (side^2 / 12 along each side) plus rms^2 along its normal."""
    r = np.asarray(patches["rectangle"], dtype=np.float64)
    e1 = r[:, 1] - r[:, 0]
    e2 = r[:, 3] - r[:, 0]
    n = np.asarray(patches["normal"], dtype=np.float64)
    rms = np.asarray(patches["rms"], dtype=np.float64)
    return (
        np.einsum("pi,pj->pij", e1, e1) / 12.0
        + np.einsum("pi,pj->pij", e2, e2) / 12.0
        + (rms**2)[:, None, None] * np.einsum("pi,pj->pij", n, n)
    )


def cluster_patches(
    patches: dict[str, np.ndarray],
    cfg: PlanesConfig,
    *,
    seed: int,
    mapper: Mapper | None = None,
) -> dict[str, np.ndarray | dict[str, Any]]:
    """Cluster the job's patches into planes; returns the ``planes/`` arrays and a
    summary (``"summary"``).

    Above ``[planes] single_task_patches`` patches (the modified model) the IGMM
    runs in regions (:func:`workers.igmm_regions.igmm_regions`); ``mapper`` runs
    their tasks (:func:`dask_mapper` on a Dask worker; default: one after the
    other in this process)."""
    ids = np.asarray(patches["id"], dtype=np.int64)
    P = int(ids.size)
    u, c = np.unique(ids, return_counts=True)
    if (c > 1).any():
        raise JobError(
            f"patches: id {int(u[c > 1][0])} occurs {int(c[c > 1][0])} times; every patch id "
            "must be unique across the job (a division's patches belong to one block)"
        )
    x = np.asarray(patches["centroid"], dtype=np.float64)
    count = np.asarray(patches["count"], dtype=np.float64)
    S = patch_scatter(patches)
    t0 = time.perf_counter()
    trace: dict[str, np.ndarray] = {
        "loglik": np.zeros(0),
        "clusters": np.zeros(0, np.int64),
        "alpha": np.zeros(0),
    }
    map_sweep = -1
    regions: dict[str, Any] | None = None
    if P == 0:
        lab = np.zeros(0, np.int64)
    elif cfg.method == "pcm":
        pr = pcm(x, patches["normal"], cfg.pcm, rng=seed)
        lab = pr.labels.astype(np.int64)
        trace["costs"] = np.asarray(pr.costs, dtype=np.float64)
    elif cfg.use_regions(P):
        run = igmm_regions(
            x, cfg.igmm_params(), cfg.regions, weights=count if cfg.weighted else None,
            scatter=S, seed=seed, mapper=mapper,
        )  # fmt: skip
        res = run.result
        lab = res.labels
        trace = {"loglik": res.loglik, "clusters": res.n_clusters, "alpha": res.alpha}
        map_sweep = res.map_sweep
        regions = {
            "regions": int(run.region_sizes.size),
            "region_patches_max": int(run.region_sizes.max()),
            "region_seconds_max": round(float(run.region_seconds.max()), 3),
            "region_seconds_sum": round(float(run.region_seconds.sum()), 3),
            "region_components": run.region_components,
            "merged_components": run.merged_components,
            "joined_components": run.joined_components,
            "reassigned_patches": run.moved,
            "global_seconds": round(run.global_seconds, 3),
        }
    else:
        res = igmm(
            x, cfg.igmm_params(), weights=count if cfg.weighted else None, scatter=S, rng=seed
        )
        lab = res.labels
        trace = {"loglik": res.loglik, "clusters": res.n_clusters, "alpha": res.alpha}
        map_sweep = res.map_sweep
    seconds = time.perf_counter() - t0
    k = int(lab.max()) + 1 if P else 0
    size = np.bincount(lab, minlength=k)
    pts = np.bincount(lab, weights=count, minlength=k)
    # planes: clusters of at least min_patches patches, most points first
    keep = np.flatnonzero(size >= cfg.min_patches)
    keep = keep[np.lexsort((keep, -pts[keep]))]
    plane_of = np.full(k, -1, np.int64)
    plane_of[keep] = np.arange(keep.size)
    patch_plane = plane_of[lab] if P else np.zeros(0, np.int64)
    K = int(keep.size)
    sel = patch_plane >= 0
    w = count if cfg.weighted else np.ones(P)
    nrm, off, cen, _, _ = tls_planes(x[sel], patch_plane[sel], K, weights=w[sel], scatter=S[sel])
    t = (x[sel] * nrm[patch_plane[sel]]).sum(axis=1) + off[patch_plane[sel]]
    n_in = np.bincount(patch_plane[sel], minlength=K)
    rms = np.sqrt(np.bincount(patch_plane[sel], weights=t * t, minlength=K) / np.maximum(n_in, 1))
    cls = np.asarray(patches["class"], dtype=np.int64)
    votes = np.bincount(patch_plane[sel] * 256 + cls[sel], weights=count[sel], minlength=K * 256)
    plane_class = votes.reshape(K, 256).argmax(axis=1).astype(np.uint8)
    # outlines: the convex hull of the member patches' hull vertices, in the plane
    owner = np.repeat(patch_plane, np.asarray(patches["hull_count"], dtype=np.int64))
    ol = plane_outlines(np.asarray(patches["hull"], dtype=np.float64), owner, nrm, cen)
    hull_count = np.diff(ol.hull_indptr).astype(np.int64)
    hull = ol.hull
    summary: dict[str, Any] = {
        "method": cfg.method,
        "patches": P,
        "clusters": k,
        "planes": K,
        "patches_in_planes": int(sel.sum()),
        "points_in_planes": int(count[sel].sum()),
        "seconds": round(seconds, 3),
        "sweeps": len(trace["loglik"]),
        "map_sweep": map_sweep,
    }
    if regions is not None:
        summary.update(regions)
    if len(trace["loglik"]):
        summary["seconds_per_sweep"] = round(seconds / len(trace["loglik"]), 5)
    out: dict[str, Any] = {
        "patch_id": ids,
        "patch_cluster": lab.astype(np.int64),
        "patch_plane": patch_plane.astype(np.int64),
        "id": np.arange(K, dtype=np.int64),
        "normal": nrm,
        "offset": off,
        "centre": cen,
        "count": pts[keep].astype(np.int64),
        "patches": size[keep].astype(np.int64),
        "class": plane_class,
        "rms": rms,
        "hull_count": hull_count,
        "hull": hull,
        "trace_loglik": np.asarray(trace["loglik"], dtype=np.float64),
        "trace_clusters": np.asarray(trace["clusters"], dtype=np.int64),
        "trace_alpha": np.asarray(trace["alpha"], dtype=np.float64),
        "summary": summary,
    }
    if "costs" in trace:
        out["trace_pcm_cost"] = trace["costs"]
    return out


def planes_task(store_path: str, cfg_dict: dict[str, Any], seed: int) -> dict[str, Any]:
    """The Dask task: read ``patches/``, cluster, write ``planes/``; returns the summary."""
    store = TileStore.open(store_path, mode="r")
    patches = read_patches(store)
    if patches is None:
        raise JobError(f"{store_path}: no patches/ to cluster; the chain needs the ransac stage")
    res = cluster_patches(patches, PlanesConfig.from_dict(cfg_dict), seed=seed, mapper=dask_mapper)
    summary = res.pop("summary")
    store.remove_group("planes")
    for name, a in res.items():
        arr = np.asarray(a)
        store.write_array(
            f"planes/{name}",
            arr,
            chunks=(max(1, min(arr.shape[0], 1 << 18)), *arr.shape[1:]) if arr.ndim else (),
        )
    assert isinstance(summary, dict)
    store.update_group_attrs("planes", {"summary": json.loads(json.dumps(summary))})
    return summary


def _call(fn: Callable[..., Any], args: tuple[Any, ...]) -> Any:
    return fn(*args)


def dask_mapper(fn: Callable[..., Any], items: list[tuple[Any, ...]]) -> list[Any]:
    """``[fn(*item) for item in items]`` as Dask tasks on the cluster of the calling
    task (the planes task's regions, in parallel), in order; outside a Dask worker,
    one after the other here. The items are scattered first (no large graph)."""
    from distributed import get_worker, worker_client

    try:
        get_worker()
    except ValueError:
        return [fn(*a) for a in items]
    with worker_client() as client:
        data = client.scatter(items, hash=False)
        futs = client.map(_call, [fn] * len(items), data, pure=False)
        return list(client.gather(futs))


def read_planes(store: TileStore) -> dict[str, np.ndarray] | None:
    """The job's planes (the ``planes/`` arrays of the store), or None."""
    return store.read_group("planes")


def planes_summary(planes: dict[str, np.ndarray], summary: dict[str, Any]) -> dict[str, Any]:
    """``report.json`` ``planes``: counts, sizes and the sampler's run."""
    K = int(planes["id"].size)
    out = dict(summary)
    out["points_per_plane"] = round(float(planes["count"].sum()) / K, 1) if K else None
    out["by_class"] = dict(
        zip(*(a.tolist() for a in np.unique(planes["class"], return_counts=True)), strict=True)
    )
    if planes["trace_clusters"].size:
        out["clusters_last_sweep"] = int(planes["trace_clusters"][-1])
    return out


def write_planes(
    planes: dict[str, np.ndarray], out_dir: Path, *, burn_in: int = 0, map_sweep: int = -1
) -> dict[str, str]:
    """``planes.json`` (one record per plane), ``planes.ply`` (each plane's outline
    as a triangle fan, coloured by plane) and, for the IGMM, ``planes_convergence.png``
    (log-likelihood and clusters per sweep) in ``out_dir``."""
    K = int(planes["id"].size)
    hptr = np.r_[0, np.cumsum(planes["hull_count"])].astype(np.int64)
    members = planes["patch_plane"]
    order = np.argsort(members, kind="stable")
    cuts = np.searchsorted(members[order], np.arange(K + 1))
    pid = planes["patch_id"][order]
    names = {c.las_code: c.name for c in CLASSES}
    cols = {
        "normal": np.round(planes["normal"], 7).tolist(),
        "offset": np.round(planes["offset"], 5).tolist(),
        "centre": np.round(planes["centre"], 4).tolist(),
        "count": planes["count"].tolist(),
        "patches": planes["patches"].tolist(),
        "class": planes["class"].tolist(),
        "rms": np.round(planes["rms"], 5).tolist(),
    }
    hull = np.round(planes["hull"], 4).tolist()
    recs = []
    for j in range(K):
        code = int(cols["class"][j])
        recs.append(
            {
                "id": j,
                "normal": cols["normal"][j],
                "offset": cols["offset"][j],
                "centre": cols["centre"][j],
                "points": cols["count"][j],
                "n_patches": cols["patches"][j],
                "class": code,
                "class_name": names.get(code, "unknown"),
                "rms": cols["rms"][j],
                "outline": hull[hptr[j] : hptr[j + 1]],
                "patches": pid[cuts[j] : cuts[j + 1]].tolist(),
            }
        )
    unassigned = planes["patch_id"][members < 0].tolist()
    doc = {
        "planes": recs,
        "unassigned_patches": unassigned,
        "note": "plane: n . x + offset = 0 (metres, the store's frame = the inputs' frame); "
        "outline: the convex hull of the member patches in the plane",
    }
    write_bytes(out_dir / "planes.json", (json.dumps(doc, allow_nan=False) + "\n").encode())
    _write_ply(out_dir / "planes.ply", planes["hull"], planes["hull_count"])
    out = {"planes": "planes.json", "planes_mesh": "planes.ply"}
    if planes["trace_loglik"].size:
        write_convergence_png(
            out_dir / "planes_convergence.png",
            planes["trace_loglik"],
            planes["trace_clusters"],
            burn_in=burn_in,
            map_sweep=map_sweep,
        )
        out["planes_convergence"] = "planes_convergence.png"
    return out


def _write_ply(path: Path, hull: np.ndarray, hull_count: np.ndarray) -> None:
    """Each outline a triangle fan from its first vertex, one colour per plane."""
    K = int(hull_count.size)
    col = id_colours(np.repeat(np.arange(K), hull_count)) if K else np.zeros((0, 3), np.uint8)
    write_mesh_ply(path, hull, col, fan_triangles(hull_count), "urbanmodel planes (thesis ch. 6)")
