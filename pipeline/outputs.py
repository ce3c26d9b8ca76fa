"""Outputs of a job: ``points.laz`` in input order, merged division tables, report.

``points.laz`` holds every input point exactly once, in input order (several
inputs concatenated in the order given), in the frame (scales, offsets) and CRS
(VLRs) of the first LAS input, as LAS 1.4 point format 6/7 so that the thesis
class codes (trunk = 64) fit. Original dimensions are copied from the input
records; the job's results are the classification and extra dimensions. The
input classification (ground truth, when present) is kept as the extra
dimension ``truth``.

Writing is streamed: block results are spilled into one file per output window
(``[output] write_chunk`` points of one source), then each window is assembled
and written while its source is read again, so memory is bounded by the window.
"""

from __future__ import annotations

import datetime as _dt
import itertools
import json
import os
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.classes import UNCLASSIFIED, code_colours
from pipeline.engine.stages import Stage
from pipeline.engine.store import TileStore, block_key
from pipeline.errors import InputError, StoreError
from pipeline.io.atomic import atomic_write, fsync_dir, fsync_file, write_bytes
from pipeline.io.readers import Source

__all__ = ["LazDim", "merge_divisions", "write_points"]

WKT_RECORD_ID = 2112


@dataclass(frozen=True)
class LazDim:
    """A per-point result written to ``points.laz``."""

    name: str
    dtype: str
    fill: float | int


def laz_dims(stages: Sequence[Stage]) -> list[LazDim]:
    dims: list[LazDim] = []
    for st in stages:
        for name, dtype in st.laz_dims:
            kind = np.dtype(dtype).kind
            fill: float | int = -1 if kind == "i" else (0 if kind == "u" else float("nan"))
            if name == "classification":
                fill = UNCLASSIFIED
            dims.append(LazDim(name, dtype, fill))
    return dims


# ----------------------------------------------------------------- divisions
def merge_divisions(
    store: TileStore, stages: Sequence[Stage], blocks: Sequence[int]
) -> dict[str, int]:
    """Gather per-division block outputs into ``divisions/<name>`` arrays."""
    import zarr

    grid = store.grid
    names = [n for st in stages for n in st.division_outputs]
    old = store.path / "divisions"
    if old.exists():  # tables of an earlier chain must not look current
        shutil.rmtree(old)
    if not names:
        return {}
    merged: dict[str, np.ndarray] = {}
    for b in blocks:
        f, last = grid.block_divisions(b)
        for n in names:
            a = store.read_block(b, n)
            if n not in merged:
                fill = np.nan if a.dtype.kind == "f" else 0
                merged[n] = np.full((grid.n_divisions, *a.shape[1:]), fill, dtype=a.dtype)
            merged[n][f:last] = a
    g = zarr.open_group(str(store.path), mode="r+")
    for n, a in merged.items():
        short = n.removeprefix("division_")
        g.create_array(
            f"divisions/{short}",
            shape=a.shape,
            dtype=a.dtype,
            chunks=(min(a.shape[0], 1 << 18), *a.shape[1:]),
            overwrite=True,
        )[...] = a
    return {n: int(a.shape[0]) for n, a in merged.items()}


# -------------------------------------------------------------------- tables
TABLE_GROUPS = {"sv_": "supervoxels", "patch_": "patches"}  # block table prefix -> store group


TABLE_CHUNK = 1 << 18  # rows of a chunk of the job-wide tables (and of the driver's buffer)


def merge_tables(
    store: TileStore, stages: Sequence[Stage], blocks: Sequence[int]
) -> dict[str, int]:
    """Gather the blocks' table outputs into job-wide arrays of the store.

    ``sv_<name>`` arrays of every block become ``supervoxels/<name>``, in block
    order (a super-voxel belongs to the block owning its seed, so each appears
    once). Returns the rows of each group.
    """
    import zarr

    names = [n for st in stages for n in st.table_outputs]
    for group in TABLE_GROUPS.values():  # tables of an earlier chain must not look current
        old = store.path / group
        if old.exists():
            shutil.rmtree(old)
    if not names:
        return {}
    # one table at a time, block by block, written in whole chunks: the driver holds
    # one block's table and one chunk, never a job-wide table (issue 16, driver memory)
    g = zarr.open_group(str(store.path), mode="r+")
    rows: dict[str, int] = {}
    arrays_of = {b: set(store.block_arrays(b)) for b in blocks}
    for n in names:
        prefix = next((p for p in TABLE_GROUPS if n.startswith(p)), None)
        if prefix is None:
            continue
        have = [b for b in blocks if n in arrays_of[b]]
        if not have:
            continue
        metas: list[Any] = [store.group[f"{block_key(b)}/{n}"] for b in have]
        total = int(sum(int(m.shape[0]) for m in metas))
        if total == 0 and prefix == "sv_" and n != "sv_id":
            continue  # e.g. super-voxel features of a chain without super-voxels
        tail = tuple(metas[0].shape[1:])
        dtype = np.result_type(*[m.dtype for m in metas])
        chunk = max(1, min(total, TABLE_CHUNK))
        group = TABLE_GROUPS[prefix]
        arr = g.create_array(
            f"{group}/{n.removeprefix(prefix)}",
            shape=(total, *tail),
            dtype=dtype,
            chunks=(chunk, *tail),
            overwrite=True,
        )
        buf: list[np.ndarray] = []
        n_buf = at = 0
        for i, b in enumerate(have):
            part = store.read_block(b, n)
            buf.append(part)
            n_buf += part.shape[0]
            last = i == len(have) - 1
            if n_buf >= chunk or last:
                data = np.concatenate(buf) if len(buf) > 1 else buf[0]
                cut = n_buf if last else (n_buf // chunk) * chunk
                if cut:
                    arr[at : at + cut] = data[:cut]
                at += cut
                rest = data[cut:]
                buf, n_buf = ([rest], rest.shape[0]) if rest.shape[0] else ([], 0)
        if at != total:
            raise StoreError(f"{store.path}: wrote {at} rows of {n} but the blocks hold {total}")
        if n.removeprefix(prefix) == "id":  # a group's rows are its items (not e.g. hull vertices)
            rows[group] = total
    return rows


def read_patches(store: TileStore) -> dict[str, np.ndarray] | None:
    """The job's plane patches (the ``patches/`` tables of the store), or None."""
    return read_group(store, "patches")


def patches_summary(patches: dict[str, np.ndarray], points_planar: int | None) -> dict[str, Any]:
    """Counts and sizes of the plane patches (thesis 5.4: points per patch)."""
    cnt = patches["count"]
    n = int(cnt.size)
    inl = int(cnt.sum())
    out: dict[str, Any] = {
        "patches": n,
        "points_in_patches": inl,
        "points_per_patch": round(inl / n, 2) if n else None,
        "median_rms_m": round(float(np.median(patches["rms"])), 5) if n else None,
        "median_area_m2": round(float(np.median(patches["area"])), 4) if n else None,
        "by_class": dict(
            zip(
                *(a.tolist() for a in np.unique(patches["class"], return_counts=True)),
                strict=True,
            )
        ),
    }
    if points_planar is not None:
        out["planar_points"] = int(points_planar)
        out["share_of_planar_points_in_patches"] = (
            round(inl / points_planar, 4) if points_planar else None
        )
    return out


def write_mesh_ply(
    path: Path, xyz: np.ndarray, rgb: np.ndarray, triangles: np.ndarray, comment: str
) -> None:
    """A binary little-endian PLY mesh (double-precision vertices: UTM coordinates,
    uchar colours, triangles), written under a temporary name and renamed."""
    n, f = len(xyz), len(triangles)
    vert = np.zeros(
        n,
        dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8"),
               ("red", "u1"), ("green", "u1"), ("blue", "u1")],
    )  # fmt: skip
    vert["x"], vert["y"], vert["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    vert["red"], vert["green"], vert["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    face = np.zeros(f, dtype=[("k", "u1"), ("i", "<i4", (3,))])
    face["k"] = 3
    face["i"] = triangles
    header = (
        f"ply\nformat binary_little_endian 1.0\ncomment {comment}\n"
        f"element vertex {n}\nproperty double x\nproperty double y\nproperty double z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\n"
        f"element face {f}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    with atomic_write(path) as fh:  # NAME.part, fsync, rename
        fh.write(header.encode("ascii"))
        fh.write(vert.tobytes())
        fh.write(face.tobytes())


def rectangle_triangles(n: int) -> np.ndarray:
    """(2n, 3) triangles of n rectangles whose corners are vertices 4i .. 4i + 3."""
    base = 4 * np.arange(n, dtype=np.int64)
    return np.c_[
        np.repeat(base, 2), np.c_[base + 1, base + 2].ravel(), np.c_[base + 2, base + 3].ravel()
    ]


def read_group(store: TileStore, name: str) -> dict[str, np.ndarray] | None:
    """The arrays of the store's group ``name`` (``patches``, ``planes``), or None."""
    import zarr

    root = store.path / name
    if not (root / "zarr.json").is_file():
        return None
    g = zarr.open_group(str(root), mode="r")
    return {k: np.asarray(g[k][...]) for k in g.array_keys()}  # type: ignore[index]


def write_patches(
    patches: dict[str, np.ndarray], out_dir: Path, *, chunk: int = 8192
) -> dict[str, str]:
    """``patches.json`` (one record per patch) and ``patches.ply`` (a mesh of the patch
    rectangles, two triangles each, coloured by class) in ``out_dir``.

    The JSON is encoded ``chunk`` patches at a time (the bytes of one
    ``json.dumps`` of every record): a patch's Python record costs about 3 kB,
    so a 20 M point scan's 150 k patches built at once held 0.4 GB in the driver.
    """
    n = int(patches["id"].size)
    hptr = np.r_[0, np.cumsum(patches["hull_count"])].astype(np.int64)
    js = out_dir / "patches.json"
    with atomic_write(js, "w") as fh:  # NAME.part, fsync, rename
        fh.write('{"patches": [')
        for lo in range(0, n, max(1, int(chunk))):
            hi = min(n, lo + max(1, int(chunk)))
            sl = slice(lo, hi)
            # columns to Python lists once per chunk (a per-patch loop of numpy scalar
            # reads was 60 us a patch)
            cols = {
                "id": patches["id"][sl].tolist(), "division": patches["division"][sl].tolist(),
                "class": patches["class"][sl].tolist(),
                "normal": np.round(patches["normal"][sl], 7).tolist(),
                "offset": np.round(patches["offset"][sl], 5).tolist(),
                "count": patches["count"][sl].tolist(),
                "centroid": np.round(patches["centroid"][sl], 4).tolist(),
                "rms": np.round(patches["rms"][sl], 5).tolist(),
                "area": np.round(patches["area"][sl], 5).tolist(),
                "hypotheses": patches["hypotheses"][sl].tolist(),
                "rectangle": np.round(patches["rectangle"][sl], 4).tolist(),
            }  # fmt: skip
            h0 = int(hptr[lo])
            hull = np.round(patches["hull"][h0 : int(hptr[hi])], 4).tolist()
            records = [
                {
                    **{k: v[i - lo] for k, v in cols.items()},
                    "hull": hull[int(hptr[i]) - h0 : int(hptr[i + 1]) - h0],
                }
                for i in range(lo, hi)
            ]
            if lo:
                fh.write(", ")
            fh.write(", ".join(json.dumps(r) for r in records))
        fh.write("]}\n")
    # 4 corners per patch, 2 triangles
    col = np.repeat(code_colours(patches["class"]), 4, axis=0)
    ply = out_dir / "patches.ply"
    write_mesh_ply(
        ply,
        patches["rectangle"].reshape(-1, 3),
        col,
        rectangle_triangles(n),
        "urbanmodel plane patches (thesis 5.4)",
    )
    return {"patches_json": js.name, "patches_ply": ply.name}


def surface_rasters_by_block(
    store: TileStore,
    codes: str,
    *,
    cell: float,
    ground_codes: Sequence[int],
    surface_codes: Sequence[int],
) -> tuple[Any, Any]:
    """DTM and DSM of the store's points (``workers.surface_models.surface_rasters``
    over the store's bounds), read block by block.

    The DTM cell is the lowest ground point, the DSM cell the highest planar
    point: min / max reductions, so each block updates the two rasters and the
    result is that of ``surface_rasters`` on every point at once (NaN where a
    cell has none). Memory is the rasters plus one block.

    Parameters
    ----------
    store : TileStore
    codes : {"classification", "label"}
        Whose LAS codes: the blocks' per-point ``classification`` output (the
        classifier's) or the store's ``label`` field (the inputs' classes).
    cell : float, metres
    ground_codes, surface_codes : sequence of int
        Codes of the DTM's and the DSM's points.

    Returns
    -------
    (dtm, dsm) : workers.surface_models.Raster
    """
    from workers.divisions import grouped_points
    from workers.surface_models import Raster, surface_rasters

    if codes not in ("classification", "label"):
        raise ValueError(f"codes={codes!r}: 'classification' or 'label'")
    b = store.attrs["bounds"]
    bounds = (b["mins"][0], b["mins"][1], b["maxs"][0], b["maxs"][1])
    # the grid (origin, shape) exactly as surface_rasters makes it from the bounds
    empty, _ = surface_rasters(np.zeros((0, 3)), np.zeros(0, np.int64), cell=cell, bounds=bounds)
    ny, nx = empty.shape
    x0, y0 = empty.origin
    low = np.full(nx * ny, np.inf)
    high = np.full(nx * ny, -np.inf)
    g_codes, s_codes = np.asarray(tuple(ground_codes)), np.asarray(tuple(surface_codes))
    parts = (
        store.iter_point_blocks(results=("classification",), fields=("xyz",))
        if codes == "classification"
        else store.iter_point_blocks(fields=("xyz", "label"))
    )
    for pb in parts:
        c = pb.results["classification"] if codes == "classification" else pb.points["label"]
        p, c = grouped_points(pb.points["xyz"], c, "surface_rasters", "codes")
        ok = np.isfinite(p).all(axis=1)
        col = np.floor((p[:, 0] - x0) / cell).astype(np.int64)
        row = ny - 1 - np.floor((p[:, 1] - y0) / cell).astype(np.int64)
        inside = ok & (col >= 0) & (col < nx) & (row >= 0) & (row < ny)
        key = row * nx + col
        m = inside & np.isin(c, g_codes)
        np.minimum.at(low, key[m], p[m, 2])
        m = inside & np.isin(c, s_codes)
        np.maximum.at(high, key[m], p[m, 2])
    out = []
    for z in (low, high):
        z[~np.isfinite(z)] = np.nan
        out.append(Raster(z.reshape(ny, nx).astype(np.float32), (x0, y0), empty.cell))
    return out[0], out[1]


def write_surface_models(
    store: TileStore,
    codes: str,
    out_dir: Path,
    *,
    cell: float,
    dtm_codes: Sequence[int],
    dsm_codes: Sequence[int],
    fill: int,
) -> dict[str, Any]:
    """DTM and DSM of the job's points (``workers.surface_models``): ``rasters/dtm``
    and ``rasters/dsm`` in the store (float32, NaN = no data; attrs origin, cell)
    and their hillshades ``dtm.png``, ``dsm.png``. ``codes`` says whose LAS codes
    choose the points: ``"classification"`` (the blocks' output) or ``"label"``
    (the inputs'); the points are read block by block
    (:func:`surface_rasters_by_block`)."""
    import cv2
    import zarr

    from workers.surface_models import fill_holes, hillshade

    dtm, dsm = surface_rasters_by_block(
        store, codes, cell=cell, ground_codes=dtm_codes, surface_codes=dsm_codes
    )
    g = zarr.open_group(str(store.path), mode="r+")
    info: dict[str, Any] = {"cell_m": cell, "shape": list(dtm.shape)}
    for name, r in (("dtm", fill_holes(dtm, fill)), ("dsm", fill_holes(dsm, fill))):
        a = g.create_array(
            f"rasters/{name}", shape=r.z.shape, dtype="float32",
            chunks=(min(r.z.shape[0], 1024), min(r.z.shape[1], 1024)), overwrite=True,
        )  # fmt: skip
        a[...] = r.z
        a.attrs.update({"origin": list(r.origin), "cell": r.cell, "north_up": True})
        png = out_dir / f"{name}.png"
        encoded, buf = cv2.imencode(".png", hillshade(r))
        if not encoded:
            raise InputError(f"{png}: cannot encode the {name.upper()} hillshade")
        write_bytes(png, buf.tobytes())  # NAME.part, fsync, rename
        info[name] = {
            "file": png.name,
            "cells_with_data": int(np.isfinite(r.z).sum()),
            "z_range_m": [float(np.nanmin(r.z)), float(np.nanmax(r.z))]
            if np.isfinite(r.z).any()
            else None,
        }
    return info


def read_raster(store: TileStore, name: str) -> Any:
    """The store's ``rasters/<name>`` (dtm, dsm) as a ``workers.surface_models.Raster``,
    or None when the job wrote none."""
    import zarr

    from workers.surface_models import Raster

    if not (store.path / "rasters" / name / "zarr.json").is_file():
        return None
    a: Any = zarr.open_array(str(store.path / "rasters" / name), mode="r")
    attrs: dict[str, Any] = dict(a.attrs)
    org = [float(v) for v in attrs["origin"]]
    return Raster(np.asarray(a[...]), (org[0], org[1]), float(attrs["cell"]))


def _pair_counts(
    a: np.ndarray, b: np.ndarray, weights: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The distinct pairs ``(a[i], b[i])``, sorted by a then b, and how many of each
    (the sum of ``weights`` over each pair's rows when given)."""
    a = np.asarray(a, dtype=np.int64)
    b = np.asarray(b, dtype=np.int64)
    w = np.ones(a.size, np.int64) if weights is None else np.asarray(weights, dtype=np.int64)
    order = np.lexsort((b, a))
    a, b, w = a[order], b[order], w[order]
    first = np.flatnonzero(np.r_[True, (a[1:] != a[:-1]) | (b[1:] != b[:-1])])
    return a[first], b[first], np.add.reduceat(w, first)


def supervoxel_summary(store: TileStore) -> dict[str, Any]:
    """Counts, sizes and (with ground-truth labels) class purity of the super-voxels.

    Purity is over the points' primary super-voxels: the share of points whose
    label is the majority label of their primary super-voxel (each point counted
    once). Points labelled 0 (never classified) count like any other label.
    """
    import zarr

    g: Any = zarr.open_group(str(store.path), mode="r")
    if "supervoxels" not in g:
        return {}
    t: Any = g["supervoxels"]
    radius = np.asarray(t["radius"][...])
    count = np.asarray(t["count"][...])
    n_points = store.n_points
    out: dict[str, Any] = {
        "supervoxels": int(radius.shape[0]),
        "points": int(n_points),
        "reduction": float(radius.shape[0] / max(n_points, 1)),
        "radius_mean_m": float(radius.mean()) if radius.size else 0.0,
        "radius_median_m": float(np.median(radius)) if radius.size else 0.0,
        "members_mean": float(count.mean()) if count.size else 0.0,
    }
    if "label" not in store.fields or not store.has_point_results("supervoxel"):
        return out
    # block by block: each block's (super-voxel, label) pair counts; a super-voxel's
    # points may lie in several blocks (halos), so the pairs are summed over blocks
    # at the end. Memory is one block plus the distinct pairs (about one per
    # super-voxel: a table of the super-voxels' size, not the points').
    pairs_sv, pairs_lab, pairs_n = [], [], []
    uncovered = 0
    for pb in store.iter_point_blocks(results=("supervoxel",), fields=("label",)):
        sv = pb.results["supervoxel"].astype(np.int64)
        covered = sv >= 0
        uncovered += int((~covered).sum())
        if covered.any():
            u_sv, u_lab, n = _pair_counts(sv[covered], pb.points["label"][covered])
            pairs_sv.append(u_sv)
            pairs_lab.append(u_lab)
            pairs_n.append(n)
    out["uncovered_points"] = uncovered
    if pairs_n:
        u_sv, _, n = _pair_counts(
            np.concatenate(pairs_sv), np.concatenate(pairs_lab), np.concatenate(pairs_n)
        )
        # the pairs are sorted by super-voxel: the largest label count of each
        first = np.flatnonzero(np.r_[True, u_sv[1:] != u_sv[:-1]])
        out["purity"] = float(np.maximum.reduceat(n, first).sum() / n.sum())
    return out


# -------------------------------------------------------------------- header
CRS_RECORD_IDS = {2111, 2112, 34735, 34736, 34737}  # LASF_Projection: WKT and GeoTIFF keys
WRITER_VLRS = {("laszip encoded", 22204), ("LASF_Spec", 4)}  # LAZ and extra-bytes records


def _extra_params(sources: Sequence[Source]) -> dict[str, Any]:
    """Extra-bytes dimensions of every LAS input (union by name), with scales and offsets."""
    import laspy

    out: dict[str, Any] = {}
    for s in sources:
        if s.info.kind != "las":
            continue
        fmt = s.header().point_format  # type: ignore[attr-defined]
        for name in fmt.extra_dimension_names:
            d = fmt.dimension_by_name(name)
            base = np.dtype(d.dtype).base if np.dtype(d.dtype).subdtype else np.dtype(d.dtype)
            typ = f"{d.num_elements}{base.name}" if d.num_elements > 1 else base
            p = laspy.ExtraBytesParams(
                name=name,
                type=typ,
                description=d.description or "",
                offsets=d.offsets,
                scales=d.scales,
                no_data=d.no_data,
            )
            prev = out.get(name)
            if prev is None:
                out[name] = (p, d)
            elif (prev[1].kind, prev[1].num_bits, prev[1].num_elements) != (
                d.kind,
                d.num_bits,
                d.num_elements,
            ):
                raise InputError(
                    f"{s.info.path}: extra dimension {name!r} has another type than in an "
                    "earlier input; inputs of one job must agree on their extra dimensions"
                )
    return {k: v[0] for k, v in out.items()}


def _output_header(sources: Sequence[Source], store: TileStore, dims: Sequence[LazDim]) -> Any:
    import laspy

    las = [s for s in sources if s.info.kind == "las"]
    has_rgb = any(s.info.has_rgb for s in sources)
    hdr = laspy.LasHeader(point_format=7 if has_rgb else 6, version="1.4")
    wkt_vlr = None
    if las:
        src_hdr = las[0].header()  # type: ignore[attr-defined]
        hdr.scales = np.asarray(src_hdr.scales)
        hdr.offsets = np.asarray(src_hdr.offsets)
        for v in src_hdr.vlrs:
            uid = v.user_id.rstrip("\x00")
            if type(v).__name__ == "ExtraBytesVlr" or (uid, v.record_id) in WRITER_VLRS:
                continue  # the writer makes its own
            if uid == "LASF_Projection" and v.record_id in CRS_RECORD_IDS:
                if v.record_id == WKT_RECORD_ID and wkt_vlr is None:
                    wkt_vlr = v  # an input WKT is kept verbatim
                continue  # the CRS is written once below, as WKT (LAS 1.4, formats 6-10)
            hdr.vlrs.append(v)
        for v in src_hdr.evlrs or []:
            if getattr(v, "record_id", None) == WKT_RECORD_ID and wkt_vlr is None:
                wkt_vlr = v
        hdr.system_identifier = src_hdr.system_identifier
        date = src_hdr.creation_date
    else:
        sc = float(sources[0].info.scales[0])
        hdr.scales = np.full(3, sc)
        mins = np.asarray(store.attrs["bounds"]["mins"], dtype=np.float64)
        hdr.offsets = np.floor(mins)
        date = None
    wkt = store.attrs.get("crs_wkt")
    if wkt_vlr is not None:
        hdr.vlrs.append(wkt_vlr)
        hdr.global_encoding.wkt = True
    elif wkt:  # GeoTIFF keys only: LAS 1.4 formats 6-10 need WKT
        import pyproj
        from laspy.vlrs.known import WktCoordinateSystemVlr

        hdr.vlrs.append(WktCoordinateSystemVlr(pyproj.CRS.from_wkt(wkt).to_wkt("WKT1_GDAL")))
        hdr.global_encoding.wkt = True
    if date is None:
        mtime = os.stat(sources[0].info.path).st_mtime
        date = _dt.datetime.fromtimestamp(mtime, tz=_dt.UTC).date()
    hdr.creation_date = date
    hdr.generating_software = "urbanmodel"
    extra = _extra_params(sources)
    params = list(extra.values())
    if "label" in store.fields and "truth" not in extra:
        params.append(laspy.ExtraBytesParams(name="truth", type=np.int32))
    for d in dims:
        if d.name != "classification" and d.name not in extra:
            params.append(laspy.ExtraBytesParams(name=d.name, type=np.dtype(d.dtype)))
    if params:
        hdr.add_extra_dims(params)
    return hdr


# ------------------------------------------------------------------ writing
def _spill_dtype(dims: Sequence[LazDim]) -> np.dtype:
    return np.dtype([("i", "<i8")] + [(d.name, np.dtype(d.dtype).str) for d in dims])


def write_points(
    path: str | os.PathLike[str],
    store: TileStore,
    sources: Sequence[Source],
    stages: Sequence[Stage],
    blocks: Sequence[int],
    *,
    window: int,
    laz: bool = True,
    plane_of_patch: tuple[np.ndarray, np.ndarray] | None = None,
) -> int:
    """Write ``points.laz``; returns the number of points written.

    ``plane_of_patch`` = (patch ids, their plane ids) adds the ``plane``
    dimension: a point takes its patch's plane (-1 without a patch or plane).

    The file is written under a temporary name and renamed at the end, so a
    crash never leaves a file that looks complete.
    """
    import laspy

    store_dims = laz_dims(stages)
    dims = list(store_dims)
    lut = None
    if plane_of_patch is not None and any(d.name == "patch" for d in dims):
        keys = np.asarray(plane_of_patch[0], dtype=np.int64)
        order = np.argsort(keys, kind="stable")
        lut = (keys[order], np.asarray(plane_of_patch[1], dtype=np.int32)[order])
        dims.append(LazDim("plane", "int32", -1))
    out = Path(path)
    tmp_dir = out.parent / (out.name + ".spill")
    if tmp_dir.exists():
        shutil.rmtree(tmp_dir)
    tmp_dir.mkdir(parents=True)
    counts = [int(c) for c in store.attrs["source_counts"]]
    dt = _spill_dtype(dims)
    grid = store.grid
    off = store.offsets()
    try:
        # 1. spill block results keyed by (source, window)
        handles: dict[tuple[int, int], Any] = {}
        try:
            for b in blocks:
                if not dims:
                    break
                f, last = grid.block_divisions(b)
                a, e = int(off[f]), int(off[last])
                src = store.read_range("source", a, e).astype(np.int64)
                idx = store.read_range("index", a, e)
                rec = np.empty(e - a, dtype=dt)
                rec["i"] = idx
                for d, arr in zip(
                    store_dims,
                    store.read_block_arrays(b, [d.name for d in store_dims]),
                    strict=True,
                ):
                    rec[d.name] = arr
                if lut is not None:
                    rec["plane"] = _lookup(lut, rec["patch"])
                key = src * (1 << 40) + idx // window
                order = np.argsort(key, kind="stable")
                key, rec = key[order], rec[order]
                cuts = np.flatnonzero(np.r_[True, key[1:] != key[:-1], True])
                for lo, hi in itertools.pairwise(cuts):
                    k = (int(key[lo] >> 40), int(key[lo] & ((1 << 40) - 1)))
                    fh = handles.get(k)
                    if fh is None:
                        fh = handles[k] = open(tmp_dir / f"w_{k[0]:05d}_{k[1]:06d}.bin", "ab")
                    rec[lo:hi].tofile(fh)
                    if len(handles) > 256:
                        for h in handles.values():
                            h.close()
                        handles.clear()
        finally:
            for h in handles.values():
                h.close()
        # 2. assemble each window while re-reading its source
        hdr = _output_header(sources, store, dims)
        part = out.parent / (out.name + ".part")
        written = 0
        backend = laspy.LazBackend.LazrsParallel if laz else None
        with laspy.open(
            part, mode="w", header=hdr, do_compress=laz, laz_backend=backend
        ) as writer:
            for si, s in enumerate(sources):
                n_src = 0
                for ch in s.chunks(window):
                    if ch.start % window:
                        raise InputError(f"{s.info.path}: reader chunks are not window-aligned")
                    wk = ch.start // window
                    rec = laspy.ScaleAwarePointRecord.zeros(len(ch), header=hdr)
                    _copy_input(rec, ch, s, hdr)
                    if "truth" in rec.point_format.extra_dimension_names:
                        _set(rec, "truth", ch.label if ch.label is not None else -1)
                    res = _window_results(tmp_dir, si, wk, len(ch), window, dt, dims)
                    for d in dims:
                        _set(rec, d.name, res[d.name])
                    if not any(d.name == "classification" for d in dims):
                        _set(rec, "classification", UNCLASSIFIED)
                    writer.write_points(rec)
                    n_src += len(ch)
                if n_src != counts[si]:
                    raise InputError(
                        f"{s.info.path}: {n_src} points now but {counts[si]} at ingest; "
                        "an input changed during the job - re-run it"
                    )
                written += n_src
        fsync_file(part)
        os.replace(part, out)
        fsync_dir(out.parent)
        return written
    except BaseException:
        (out.parent / (out.name + ".part")).unlink(missing_ok=True)
        raise
    finally:
        shutil.rmtree(tmp_dir, ignore_errors=True)


def _lookup(lut: tuple[np.ndarray, np.ndarray], key: np.ndarray) -> np.ndarray:
    """``lut[1][i]`` where ``lut[0][i] == key`` (sorted keys), -1 where the key is absent."""
    keys, vals = lut
    k = np.asarray(key, dtype=np.int64)
    if keys.size == 0:
        return np.full(k.shape, -1, np.int32)
    pos = np.minimum(np.searchsorted(keys, k), keys.size - 1)
    return np.where(keys[pos] == k, vals[pos], -1).astype(np.int32)


def _window_results(
    tmp_dir: Path, si: int, k: int, n: int, window: int, dt: np.dtype, dims: Sequence[LazDim]
) -> dict[str, np.ndarray]:
    """Results of source ``si``'s window ``k`` (points k*window .. k*window+n)."""
    res = {d.name: np.full(n, d.fill, dtype=np.dtype(d.dtype)) for d in dims}
    if not dims:
        return res
    p = tmp_dir / f"w_{si:05d}_{k:06d}.bin"
    if not p.exists():
        return res
    rec = np.fromfile(p, dtype=dt)
    p.unlink()
    local = rec["i"] - k * window
    if local.size and (local.min() < 0 or local.max() >= n):
        raise InputError(f"internal: window {k} of source {si} holds indices outside it")
    for d in dims:
        res[d.name][local] = rec[d.name]
    return res


def _set(rec: Any, name: str, values: Any) -> None:
    """``rec[name] = values``; straight into the record's array for a whole, unscaled
    field (format 6/7 classification, our extra dimensions), which skips laspy's
    per-call checks (a third of writing ``points.laz``)."""
    if name in rec.array.dtype.names and not rec.point_format.dimension_by_name(name).is_scaled:
        rec.array[name] = values
    else:
        rec[name] = values


def _copy_input(rec: Any, ch: Any, src: Source, hdr: Any) -> None:
    """Copy a chunk's original dimensions into the output record."""
    same_frame = (
        src.info.kind == "las"
        and np.array_equal(np.asarray(src.info.scales), np.asarray(hdr.scales))
        and np.array_equal(np.asarray(src.info.offsets), np.asarray(hdr.offsets))
    )
    skip = {"X", "Y", "Z", "classification"}
    if (
        ch.record is not None
        and ch.record.point_format.id == rec.point_format.id
        and ch.record.array.flags.c_contiguous
    ):
        # the same point format: the standard fields have the same byte layout, so
        # they are copied as one block of bytes per point (a tenth of the time of
        # field-by-field assignment, which checks and packs every bit field)
        nstd = rec.point_format.num_standard_bytes
        src_arr = ch.record.array
        # the input's extra bytes come first in the output's (``_output_header``): when
        # their fields sit at the same offsets with the same types, the whole input
        # record is one block too
        fo, fi = rec.array.dtype.fields, src_arr.dtype.fields
        whole = all(n in fo and fo[n][:2] == fi[n][:2] for n in src_arr.dtype.names)
        nb = src_arr.dtype.itemsize if whole else nstd

        def head(a: np.ndarray) -> np.ndarray:  # the first nb bytes of each record, as one field
            dt = np.dtype({"names": ["h"], "formats": [f"V{nb}"], "offsets": [0],
                           "itemsize": a.dtype.itemsize})  # fmt: skip
            return a.view(dt)["h"]

        head(rec.array)[...] = head(src_arr)  # a memcpy per point: 15x a 2-D byte copy
        skip |= set(rec.point_format.standard_dimension_names)
        if whole:
            skip |= set(ch.record.point_format.dimension_names)
        if not same_frame:  # the integer coordinates are in another frame: rescale them
            rec.x, rec.y, rec.z = ch.xyz[:, 0], ch.xyz[:, 1], ch.xyz[:, 2]
    elif same_frame and ch.record is not None:
        rec["X"] = ch.record["X"]
        rec["Y"] = ch.record["Y"]
        rec["Z"] = ch.record["Z"]
    else:
        rec.x = ch.xyz[:, 0]
        rec.y = ch.xyz[:, 1]
        rec.z = ch.xyz[:, 2]
    if ch.record is not None:
        in_dims = set(ch.record.point_format.dimension_names)
        for name in rec.point_format.dimension_names:
            if name in in_dims and name not in skip:
                rec[name] = ch.record[name]
        if "scan_angle_rank" in in_dims and "scan_angle" in rec.point_format.dimension_names:
            rec["scan_angle"] = np.round(np.asarray(ch.record["scan_angle_rank"]) / 0.006).astype(
                np.int16
            )
    else:
        if ch.rgb is not None and "red" in rec.point_format.dimension_names:
            rec["red"], rec["green"], rec["blue"] = ch.rgb[:, 0], ch.rgb[:, 1], ch.rgb[:, 2]
        if ch.intensity is not None:
            rec["intensity"] = ch.intensity
