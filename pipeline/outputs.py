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

This module assembles the job's outputs from the store; the file formats are
written by :mod:`pipeline.io.las` (``points.laz``), :mod:`pipeline.io.ply`
(meshes) and :mod:`pipeline.io.png` (the raster maps), and the store is read and
written through :class:`~pipeline.engine.store.TileStore`.
"""

from __future__ import annotations

import itertools
import json
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import laspy
import numpy as np

from pipeline.classes import UNCLASSIFIED, code_colours
from pipeline.engine.stages import Stage, output_fill
from pipeline.engine.store import TileStore
from pipeline.errors import InputError, StoreError
from pipeline.io.atomic import atomic_write, fsync_dir, part_path, write_bytes
from pipeline.io.las import input_record, output_header, set_dim, write_las
from pipeline.io.ply import rectangle_triangles, write_mesh_ply_pieces
from pipeline.io.readers import Source
from pipeline.io.vpc import VpcTile, point_schema, vpc_document, write_vpc

__all__ = ["LazDim", "merge_divisions", "write_points", "write_tile_task", "write_tiles"]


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
            dims.append(LazDim(name, dtype, output_fill(name, dtype)))
    return dims


# ----------------------------------------------------------------- divisions
def merge_divisions(
    store: TileStore, stages: Sequence[Stage], blocks: Sequence[int]
) -> dict[str, int]:
    """Gather per-division block outputs into ``divisions/<name>`` arrays."""
    grid = store.grid
    names = [n for st in stages for n in st.division_outputs]
    store.remove_group("divisions")  # tables of an earlier chain must not look current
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
    for n, a in merged.items():
        short = n.removeprefix("division_")
        store.write_array(f"divisions/{short}", a, chunks=(min(a.shape[0], 1 << 18), *a.shape[1:]))
    return {n: int(a.shape[0]) for n, a in merged.items()}


# -------------------------------------------------------------------- tables
TABLE_GROUPS = {"sv_": "supervoxels", "patch_": "patches"}  # block table prefix -> store group
_READ_BATCH = 32  # blocks' table parts read at once by merge_tables


TABLE_CHUNK = 1 << 18  # rows of a chunk of the job-wide tables (and of the driver's buffer)


def merge_tables(
    store: TileStore, stages: Sequence[Stage], blocks: Sequence[int]
) -> dict[str, int]:
    """Gather the blocks' table outputs into job-wide arrays of the store.

    ``sv_<name>`` arrays of every block become ``supervoxels/<name>``, in block
    order (a super-voxel belongs to the block owning its seed, so each appears
    once). Returns the rows of each group.
    """
    names = [n for st in stages for n in st.table_outputs]
    for group in TABLE_GROUPS.values():  # tables of an earlier chain must not look current
        store.remove_group(group)
    if not names:
        return {}
    # one table at a time, _READ_BATCH blocks at a time, written in whole chunks: the
    # driver holds those blocks' parts and one chunk, never a job-wide table (issue 16)
    rows: dict[str, int] = {}
    arrays_of = {b: set(store.block_arrays(b)) for b in blocks}
    for n in names:
        prefix = next((p for p in TABLE_GROUPS if n.startswith(p)), None)
        if prefix is None:
            continue
        have = [b for b in blocks if n in arrays_of[b]]
        if not have:
            continue
        metas = [m for i in range(0, len(have), _READ_BATCH)  # (shape, dtype) of each
                 for m in store.read_blocks_array(have[i : i + _READ_BATCH], n, data=False)]  # fmt: skip
        total = int(sum(int(shape[0]) for shape, _ in metas))
        if total == 0 and prefix == "sv_" and n != "sv_id":
            continue  # e.g. super-voxel features of a chain without super-voxels
        tail = tuple(metas[0][0][1:])
        dtype = np.result_type(*[dt for _, dt in metas])
        chunk = max(1, min(total, TABLE_CHUNK))
        group = TABLE_GROUPS[prefix]
        arr = store.create_array(
            f"{group}/{n.removeprefix(prefix)}",
            shape=(total, *tail),
            dtype=dtype,
            chunks=(chunk, *tail),
        )
        buf: list[np.ndarray] = []
        n_buf = at = 0
        batch: list[np.ndarray] = []
        for i, b in enumerate(have):
            if i % _READ_BATCH == 0:  # the next blocks' parts at once (few MB: a table's rows)
                batch = store.read_blocks_array(have[i : i + _READ_BATCH], n)
            part = batch[i % _READ_BATCH]
            if part.shape[0] != metas[i][0][0]:
                raise StoreError(f"{store.path}: block {b}'s {n} changed while it was merged")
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
    return store.read_group("patches")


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
        **(
            {
                "median_tau_m": round(float(np.median(patches["tau"])), 5) if n else None,
                "merged_supports": int(np.count_nonzero(patches["level"] > 0)),
            }
            if "tau" in patches
            else {}
        ),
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


def _patch_pieces(
    patches: dict[str, np.ndarray] | TileStore, chunk: int
) -> tuple[int, Iterator[dict[str, np.ndarray]]]:
    """The patches' count and their table ``chunk`` rows at a time, each piece with
    its rows' hull vertices (``hull``) and their counts (``hull_count``): from the
    arrays, or read from the store's ``patches/`` piece by piece."""
    if isinstance(patches, dict):
        tab = patches
        n = int(tab["id"].size)

        def from_dict() -> Iterator[dict[str, np.ndarray]]:
            hptr = np.r_[0, np.cumsum(tab["hull_count"])].astype(np.int64)
            for lo in range(0, n, chunk):
                hi = min(n, lo + chunk)
                piece = {k: v[lo:hi] for k, v in tab.items() if k != "hull"}
                piece["hull"] = tab["hull"][int(hptr[lo]) : int(hptr[hi])]
                yield piece

        return n, from_dict()
    store = patches
    names = [c for c in (store.group_arrays("patches") or []) if c != "hull"]
    shape = store.array_shape("patches/id")
    n = 0 if shape is None else int(shape[0])

    def from_store() -> Iterator[dict[str, np.ndarray]]:
        h0 = 0
        for _, piece in iter_table(store, "patches", names, rows=chunk):
            h1 = h0 + int(piece["hull_count"].sum())
            piece["hull"] = store.read_windows([("patches/hull", slice(h0, h1))])[0]
            h0 = h1
            yield piece

    return n, from_store()


def write_patches(
    patches: dict[str, np.ndarray] | TileStore, out_dir: Path, *, chunk: int = 8192
) -> dict[str, str]:
    """``patches.json`` (one record per patch) and ``patches.ply`` (a mesh of the patch
    rectangles, two triangles each, coloured by class) in ``out_dir``, from the
    patches' arrays or from a store's ``patches/`` table.

    Both are written ``chunk`` patches at a time, in one pass over the table (the
    store's read by pieces): a patch's Python record costs about 3 kB and its
    table row about 0.7 kB, so a city's hundreds of thousands of patches are never
    held at once.
    """
    chunk = max(1, int(chunk))
    n, pieces = _patch_pieces(patches, chunk)
    js = out_dir / "patches.json"
    ply = out_dir / "patches.ply"
    with tempfile.TemporaryDirectory(prefix="urbanmodel-patches-") as tmp:
        vfile = Path(tmp) / "vertices.bin"  # the mesh's vertices, until the faces' count
        with atomic_write(js, "w") as fh, open(vfile, "wb") as vf:  # NAME.part, rename
            fh.write('{"patches": [')
            lo = 0
            for piece in pieces:
                hi = lo + int(piece["id"].size)
                _write_patch_records(fh, piece, first=lo == 0)
                # 4 corners per patch, 2 triangles
                np.save(vf, piece["rectangle"].reshape(-1, 3))
                np.save(vf, np.repeat(code_colours(piece["class"]), 4, axis=0))
                lo = hi
            fh.write("]}\n")
        if lo != n:
            raise StoreError(f"patches: {lo} read of the table's {n} rows")

        def vertex_pieces() -> Iterator[tuple[np.ndarray, np.ndarray]]:
            with open(vfile, "rb") as vf:
                for _ in range(-(-n // chunk)):
                    yield np.load(vf), np.load(vf)

        def face_pieces() -> Iterator[np.ndarray]:
            for a in range(0, n, chunk):
                yield rectangle_triangles(min(n, a + chunk) - a) + 4 * a

        write_mesh_ply_pieces(
            ply, 4 * n, vertex_pieces(), 2 * n, face_pieces(),
            "urbanmodel plane patches (thesis 5.4)",
        )  # fmt: skip
    return {"patches_json": js.name, "patches_ply": ply.name}


def _write_patch_records(fh: Any, piece: dict[str, np.ndarray], *, first: bool) -> None:
    """One piece of ``patches.json``'s records (its columns to Python lists once: a
    per-patch loop of numpy scalar reads was 60 us a patch)."""
    m = int(piece["id"].size)
    if m == 0:
        return
    cols = {
        "id": piece["id"].tolist(), "division": piece["division"].tolist(),
        "class": piece["class"].tolist(),
        "normal": np.round(piece["normal"], 7).tolist(),
        "offset": np.round(piece["offset"], 5).tolist(),
        "count": piece["count"].tolist(),
        "centroid": np.round(piece["centroid"], 4).tolist(),
        "rms": np.round(piece["rms"], 5).tolist(),
        "area": np.round(piece["area"], 5).tolist(),
        "hypotheses": piece["hypotheses"].tolist(),
        # the inlier threshold and the support's quadtree level (workers.patch_support)
        **(
            {"tau": np.round(piece["tau"], 5).tolist(), "level": piece["level"].tolist()}
            if "tau" in piece else {}
        ),
        "rectangle": np.round(piece["rectangle"], 4).tolist(),
    }  # fmt: skip
    hptr = np.r_[0, np.cumsum(piece["hull_count"])].astype(np.int64).tolist()
    hull = np.round(piece["hull"], 4).tolist()
    records = [
        {**{k: v[i] for k, v in cols.items()}, "hull": hull[hptr[i] : hptr[i + 1]]}
        for i in range(m)
    ]
    if not first:
        fh.write(", ")
    fh.write(", ".join(json.dumps(r) for r in records))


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


def iter_table(
    store: TileStore, group: str, names: Sequence[str], rows: int | None = None
) -> Iterator[tuple[int, dict[str, np.ndarray]]]:
    """The columns ``names`` of the job-wide table ``group`` (e.g. ``supervoxels``),
    ``rows`` rows at a time (default :data:`TABLE_CHUNK`, a chunk): ``(first row,
    {name: rows})``. Memory is one piece, not the table (whose rows grow with the
    city)."""
    rows = TABLE_CHUNK if rows is None else max(1, int(rows))
    shape = store.array_shape(f"{group}/{names[0]}")
    n = 0 if shape is None else int(shape[0])
    for lo in range(0, n, rows):
        hi = min(n, lo + rows)
        parts = store.read_windows([(f"{group}/{c}", slice(lo, hi)) for c in names])
        yield lo, dict(zip(names, parts, strict=True))


def streamed_median(store: TileStore, key: str, rows: int | None = None) -> float | None:
    """``np.median`` of the 1-D array ``key`` read ``rows`` at a time (None when empty).

    Exact, in three passes: the range, a histogram of 65,536 bins, then the values
    of the one or two bins that hold the middle ranks; memory is one piece plus
    those values."""
    group, name = key.rsplit("/", 1)
    lo, hi, n = np.inf, -np.inf, 0
    for _, t in iter_table(store, group, (name,), rows):
        v = t[name]
        if v.size:
            lo, hi, n = min(lo, float(v.min())), max(hi, float(v.max())), n + int(v.size)
    if n == 0:
        return None
    if not np.isfinite(lo) or not np.isfinite(hi) or lo == hi:
        whole = store.read_array(key)
        return float(np.median(whole[0])) if whole is not None and not lo == hi else float(lo)
    bins = 1 << 16

    def bin_of(v: np.ndarray) -> np.ndarray:
        return np.clip(((v - lo) / (hi - lo) * bins).astype(np.int64), 0, bins - 1)

    hist = np.zeros(bins, np.int64)
    for _, t in iter_table(store, group, (name,), rows):
        hist += np.bincount(bin_of(t[name]), minlength=bins)
    ranks = ((n - 1) // 2, n // 2)
    cum = np.cumsum(hist)
    which = sorted({int(np.searchsorted(cum, r, side="right")) for r in ranks})
    before = int(cum[which[0] - 1]) if which[0] > 0 else 0  # values below the first bin
    vals = []
    for _, t in iter_table(store, group, (name,), rows):
        v = t[name]
        vals.append(v[np.isin(bin_of(v), which)])
    mid = np.sort(np.concatenate(vals))
    got = [mid[r - before] for r in ranks]
    return float(np.mean(np.asarray(got, dtype=np.result_type(mid.dtype, np.float64))))


_PAIRS_PER_BUCKET = 500_000  # super-voxels of a purity bucket (its pairs' memory)


def supervoxel_summary(store: TileStore) -> dict[str, Any]:
    """Counts, sizes and (with ground-truth labels) class purity of the super-voxels.

    Purity is over the points' primary super-voxels: the share of points whose
    label is the majority label of their primary super-voxel (each point counted
    once). Points labelled 0 (never classified) count like any other label.

    Streamed: the table's columns are read by pieces, and the (super-voxel, label)
    counts go through files bucketed by super-voxel id, so memory is a piece and a
    bucket, whatever the city's number of super-voxels.
    """
    shape = store.array_shape("supervoxels/radius")
    if shape is None or store.array_shape("supervoxels/count") is None:
        return {}
    n_sv = int(shape[0])
    n_points = store.n_points
    r_sum = c_sum = 0.0
    for _, t in iter_table(store, "supervoxels", ("radius", "count")):
        r_sum += float(t["radius"].sum())
        c_sum += float(t["count"].sum())
    median = streamed_median(store, "supervoxels/radius")
    out: dict[str, Any] = {
        "supervoxels": n_sv,
        "points": int(n_points),
        "reduction": float(n_sv / max(n_points, 1)),
        "radius_mean_m": r_sum / n_sv if n_sv else 0.0,
        "radius_median_m": median if median is not None else 0.0,
        "members_mean": c_sum / n_sv if n_sv else 0.0,
    }
    if "label" not in store.fields or not store.has_point_results("supervoxel"):
        return out
    # block by block: each block's (super-voxel, label) pair counts; a super-voxel's
    # points may lie in several blocks (halos), so the pairs are summed over blocks
    # at the end, bucket by bucket (super-voxel id modulo the buckets): memory is one
    # block plus one bucket's pairs (about one per super-voxel of the bucket)
    buckets = max(1, -(-n_sv // _PAIRS_PER_BUCKET))
    dt = np.dtype([("sv", "<i8"), ("lab", "<i8"), ("n", "<i8")])
    uncovered = 0
    total = best = 0
    with tempfile.TemporaryDirectory(prefix="urbanmodel-purity-") as tmp:
        files = _RunFiles(lambda k: Path(tmp) / f"{k:05d}.bin")
        try:
            for pb in store.iter_point_blocks(results=("supervoxel",), fields=("label",)):
                sv = pb.results["supervoxel"].astype(np.int64)
                covered = sv >= 0
                uncovered += int((~covered).sum())
                if not covered.any():
                    continue
                u_sv, u_lab, n = _pair_counts(sv[covered], pb.points["label"][covered])
                rec = np.empty(u_sv.size, dt)
                rec["sv"], rec["lab"], rec["n"] = u_sv, u_lab, n
                k = u_sv % buckets
                order = np.argsort(k, kind="stable")
                files.write(k[order], rec[order], int)
        finally:
            files.close()
        for k in sorted(files.keys):
            rec = np.fromfile(Path(tmp) / f"{k:05d}.bin", dtype=dt)
            u_sv, _, n = _pair_counts(rec["sv"], rec["lab"], rec["n"])
            del rec
            # the pairs are sorted by super-voxel: the largest label count of each
            first = np.flatnonzero(np.r_[True, u_sv[1:] != u_sv[:-1]])
            best += int(np.maximum.reduceat(n, first).sum())
            total += int(n.sum())
    out["uncovered_points"] = uncovered
    if total:
        out["purity"] = float(best / total)
    return out


# ------------------------------------------------------------------ writing
_RGB = ("red", "green", "blue")  # standard LAS fields written from the mapped colour


def _spill_dtype(dims: Sequence[LazDim]) -> np.dtype:
    return np.dtype([("i", "<i8")] + [(d.name, np.dtype(d.dtype).str) for d in dims])


@dataclass
class _PointPlan:
    """What the writers of the job's points share: the result dimensions, the
    plane lookup, the spill's record layout and folder."""

    store_dims: list[LazDim]
    dims: list[LazDim]  # written to the file: store_dims, plane, moving, photo and RGB
    cols: list[LazDim]  # spilled: dims and, for the tiles, the point's block
    lut: tuple[np.ndarray, np.ndarray] | None
    moving: bool
    mapped: bool  # the colour mapping's colour and photo (pipeline.engine.colour)
    tmp_dir: Path
    window: int
    with_block: bool

    @property
    def dt(self) -> np.dtype:
        return _spill_dtype(self.cols)


BLOCK_COL = "__block__"  # the spill column of a point's block (tiles only)


def _plan(
    store: TileStore,
    stages: Sequence[Stage],
    tmp_dir: Path,
    *,
    window: int,
    plane_of_patch: tuple[np.ndarray, np.ndarray] | None,
    with_block: bool,
) -> _PointPlan:
    store_dims = laz_dims(stages)
    dims = list(store_dims)
    lut = None
    if plane_of_patch is not None and any(d.name == "patch" for d in dims):
        keys = np.asarray(plane_of_patch[0], dtype=np.int64)
        order = np.argsort(keys, kind="stable")
        lut = (keys[order], np.asarray(plane_of_patch[1], dtype=np.int32)[order])
        dims.append(LazDim("plane", "int32", -1))
    moving = bool((store.attrs.get("occlusion") or {}).get("complete")) and store.has_point_field(
        "moving"
    )
    if moving:  # the scans' occlusion removal (pipeline.engine.occlusion)
        dims.append(LazDim("moving", "uint8", 0))
    mapped = bool((store.attrs.get("colour_mapping") or {}).get("complete")) and (
        store.has_point_field("photo")
    )
    if mapped:  # the colour mapping (pipeline.engine.colour): the photo and the colour
        dims.append(LazDim("photo", "int16", -1))
        dims += [LazDim(c, "uint16", 0) for c in _RGB]
    cols = dims + ([LazDim(BLOCK_COL, "int32", -1)] if with_block else [])
    return _PointPlan(store_dims, dims, cols, lut, moving, mapped, tmp_dir, window, with_block)


class _RunFiles:
    """Append-only files keyed by a run's key (a window, a block), at most
    :attr:`MAX_OPEN` open at once: ``write(keys, rows)`` appends each run of equal
    sorted ``keys`` of ``rows`` to its key's file (named by ``path_of``)."""

    MAX_OPEN = 256

    def __init__(self, path_of: Callable[[Any], Path]) -> None:
        self.path_of = path_of
        self.handles: dict[Any, Any] = {}
        self.keys: set[Any] = set()

    def write(self, keys: np.ndarray, rows: np.ndarray, key_of: Callable[[Any], Any]) -> None:
        cuts = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1], True])
        for lo, hi in itertools.pairwise(cuts):
            k = key_of(keys[lo])
            fh = self.handles.get(k)
            if fh is None:
                fh = self.handles[k] = open(self.path_of(k), "ab")
            self.keys.add(k)
            rows[lo:hi].tofile(fh)
            if len(self.handles) > self.MAX_OPEN:
                self.close()

    def close(self) -> None:
        for h in self.handles.values():
            h.close()
        self.handles.clear()


def _spill_blocks(store: TileStore, blocks: Sequence[int], plan: _PointPlan) -> None:
    """Step 1: the blocks' results, spilled into one file per (source, window)."""
    grid = store.grid
    off = store.offsets()
    dt, window = plan.dt, plan.window
    files = _RunFiles(lambda k: plan.tmp_dir / f"w_{k[0]:05d}_{k[1]:06d}.bin")
    try:
        for b in blocks:
            if not plan.cols:
                break
            f, last = grid.block_divisions(b)
            a, e = int(off[f]), int(off[last])
            src = store.read_range("source", a, e).astype(np.int64)
            idx = store.read_range("index", a, e)
            rec = np.empty(e - a, dtype=dt)
            rec["i"] = idx
            for d, arr in zip(
                plan.store_dims,
                store.read_block_arrays(b, [d.name for d in plan.store_dims]),
                strict=True,
            ):
                rec[d.name] = arr
            if plan.lut is not None:
                rec["plane"] = _lookup(plan.lut, rec["patch"])
            if plan.moving:
                rec["moving"] = store.read_range("moving", a, e)
            if plan.mapped:
                rgb, rec["photo"] = store.read_ranges([("rgb", a, e), ("photo", a, e)])
                for j, c in enumerate(_RGB):
                    rec[c] = rgb[:, j]
            if plan.with_block:
                rec[BLOCK_COL] = b
            key = src * (1 << 40) + idx // window
            order = np.argsort(key, kind="stable")
            files.write(key[order], rec[order], lambda v: (int(v >> 40), int(v & ((1 << 40) - 1))))
    finally:
        files.close()


def _points_header(store: TileStore, sources: Sequence[Source], plan: _PointPlan) -> Any:
    return output_header(
        sources,
        dims=[(d.name, d.dtype) for d in plan.dims if d.name not in _RGB],
        truth="label" in store.fields,
        rgb=plan.mapped,
        crs_wkt=store.attrs.get("crs_wkt"),
        mins=store.attrs["bounds"]["mins"],
    )


def _point_records(
    store: TileStore,
    sources: Sequence[Source],
    plan: _PointPlan,
    hdr: Any,
    written: list[int],
) -> Iterator[tuple[Any, dict[str, np.ndarray]]]:
    """Step 2: each window of every source, in input order, as the records of
    ``hdr``'s format (the input's dimensions and the results), with its spilled
    columns (the results, and the points' blocks for the tiles). ``written[0]``
    counts the points of the sources read to their end."""
    counts = [int(c) for c in store.attrs["source_counts"]]
    window, dims = plan.window, plan.dims
    for si, s in enumerate(sources):
        n_src = 0
        for ch in s.chunks(window):
            if ch.start % window:
                raise InputError(f"{s.info.path}: reader chunks are not window-aligned")
            wk = ch.start // window
            rec = input_record(ch, s, hdr)
            res = _window_results(plan.tmp_dir, si, wk, len(ch), window, plan.dt, plan.cols)
            for d in dims:
                set_dim(rec, d.name, res[d.name])
            if not any(d.name == "classification" for d in dims):
                set_dim(rec, "classification", UNCLASSIFIED)
            if plan.moving:  # a moving point is withheld (the input's bit kept)
                rec["withheld"] = np.asarray(rec["withheld"]).astype(bool) | (res["moving"] == 1)
            yield rec, res
            n_src += len(ch)
        if n_src != counts[si]:
            raise InputError(
                f"{s.info.path}: {n_src} points now but {counts[si]} at ingest; "
                "an input changed during the job - re-run it"
            )
        written[0] += n_src


def _fresh_dir(path: Path) -> Path:
    if path.exists():
        shutil.rmtree(path)
    path.mkdir(parents=True)
    return path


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
    crash never leaves a file that looks complete. The records are those the
    tiles get (:func:`pipeline.tiles.write_tiles` uses the same steps).
    """
    out = Path(path)
    tmp_dir = _fresh_dir(out.parent / (out.name + ".spill"))
    plan = _plan(
        store, stages, tmp_dir, window=window, plane_of_patch=plane_of_patch, with_block=False
    )
    try:
        _spill_blocks(store, blocks, plan)  # 1. block results keyed by (source, window)
        hdr = _points_header(store, sources, plan)  # 2. each window while re-reading its source
        written = [0]
        recs = (rec for rec, _ in _point_records(store, sources, plan, hdr, written))
        write_las(out, hdr, recs, laz=laz)  # NAME.part, fsync, rename
        return written[0]
    except BaseException:
        part_path(out).unlink(missing_ok=True)  # also a stale one when the spill failed
        raise
    finally:
        shutil.rmtree(tmp_dir, ignore_errors=True)


# -------------------------------------------------------------------- tiles
TILES_DIR = "tiles"  # DIR/tiles/<block>.laz
VPC_NAME = "points.vpc"
TILES_JOB = "job.json"  # DIR/tiles/job.json: whose tiles these are (the job's inputs)


def tile_name(block: int, n_blocks: int) -> str:
    """A tile's file stem: the block id, zero-padded to the job's largest (4 digits or more)."""
    return f"{int(block):0{max(4, len(str(max(n_blocks - 1, 0))))}d}"


def write_tile_task(records: str, tile: str, header: str, laz: bool) -> dict[str, Any]:
    """A Dask task: the tile file ``tile`` from one block's point records.

    ``records`` holds the block's records (the format of the LAS file
    ``header``, which has no points), in input order; the tile is written under
    a temporary name and renamed, and ``records`` removed. Returns the tile's
    point count and bounds, read back from its header.
    """
    with laspy.open(header) as r:
        hdr = r.header
    arr = np.fromfile(records, dtype=hdr.point_format.dtype())
    rec = laspy.ScaleAwarePointRecord(arr, hdr.point_format, hdr.scales, hdr.offsets)
    write_las(tile, hdr, [rec], laz=laz)  # NAME.part, fsync, rename
    os.unlink(records)
    with laspy.open(tile) as r:
        h = r.header
        return {
            "count": int(h.point_count),
            "mins": [float(v) for v in h.mins],
            "maxs": [float(v) for v in h.maxs],
        }


def encode_tile_task(records: bytes, header: bytes, laz: bool) -> tuple[bytes, dict[str, Any]]:
    """A Dask task for workers that cannot see the job's output folder: the tile
    file's bytes from one block's point records (as :func:`write_tile_task`, but
    the records come in and the file goes back through Dask), and its count and
    bounds."""
    with tempfile.TemporaryDirectory(prefix="urbanmodel-tile-") as tmp:
        hpath = Path(tmp) / "header.las"
        hpath.write_bytes(header)
        rpath = Path(tmp) / "block.rec"
        rpath.write_bytes(records)
        tile = Path(tmp) / "tile.laz"
        info = write_tile_task(str(rpath), str(tile), str(hpath), laz)
        return tile.read_bytes(), info


def _sees(path: str) -> bool:
    return os.path.isfile(path)


def workers_see(client: Any, path: Path) -> bool:
    """Whether every worker of ``client``'s cluster sees the file ``path`` (the
    job's output folder is shared with them), asked of each worker."""
    try:
        got = client.run(_sees, str(path))
    except Exception:  # a worker that cannot answer does not see it
        return False
    return bool(got) and all(bool(v) for v in got.values())


def _tiles_through_dask(
    client: Any,
    ids: Sequence[int],
    parts: Path,
    staging: Path,
    names: Sequence[str],
    header: Path,
    laz: bool,
) -> list[dict[str, Any]]:
    """The tiles encoded on workers that do not share the output folder: each
    block's records go to a task and its file comes back, a few blocks in flight
    at a time (the driver holds those, not the job's points)."""
    from distributed import as_completed

    hdr = client.scatter(header.read_bytes(), broadcast=True)
    in_flight = 2 * max(1, len(client.scheduler_info().get("workers", {})))
    got: list[dict[str, Any] | None] = [None] * len(ids)
    pending = iter(range(len(ids)))
    futs: dict[Any, int] = {}

    def submit() -> Any:
        i = next(pending, None)
        if i is None:
            return None
        rec = parts / f"{ids[i]}.rec"
        fut = client.submit(encode_tile_task, rec.read_bytes(), hdr, laz, pure=False)
        rec.unlink()
        futs[fut] = i
        return fut

    first = [f for f in (submit() for _ in range(in_flight)) if f is not None]
    queue = as_completed(first)
    try:
        for fut in queue:
            i = futs.pop(fut)
            data, info = fut.result()
            write_bytes(staging / f"{names[i]}.laz", data)  # NAME.part, fsync, rename
            got[i] = info
            del data
            nxt = submit()
            if nxt is not None:
                queue.add(nxt)
    except BaseException:
        client.cancel(list(futs))
        raise
    return [g for g in got if g is not None]


def write_tiles(
    out_dir: str | os.PathLike[str],
    store: TileStore,
    sources: Sequence[Source],
    stages: Sequence[Stage],
    blocks: Sequence[int],
    client: Any,
    *,
    window: int,
    laz: bool = True,
    plane_of_patch: tuple[np.ndarray, np.ndarray] | None = None,
    owner: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Write the tiled outputs: ``tiles/<block>.laz`` (one file per block with core
    points) and their index ``points.vpc`` in ``out_dir``.

    A tile holds its block's core points (no halo), in input order, as the very
    records of ``points.laz`` (:func:`write_points`' two steps: the blocks'
    results spilled per input window, then each window assembled while its
    source is read again, here cut by block into one record file per block).
    The tile files are then written and compressed by Dask tasks
    (:func:`write_tile_task`, one per block) when every worker sees the output
    folder; otherwise (workers on other machines) each block's records go to a
    task and its compressed file comes back (:func:`encode_tile_task`, a few in
    flight at a time). Every point is in exactly one tile.

    Nothing is half-written: the tiles are made in ``tiles.staging/``, which
    replaces ``tiles/`` once every tile is in; ``points.vpc`` is renamed into
    place last, so a folder without it is incomplete. ``owner`` (the job's
    inputs) is written as ``tiles/job.json``
    (:func:`pipeline.engine.outdir.check_tiles_dir`).

    Returns the number of points and tiles and the tiles' records.
    """
    out = Path(out_dir)
    final, staging, old = (
        out / n for n in (TILES_DIR, TILES_DIR + ".staging", TILES_DIR + ".old")
    )
    _fresh_dir(staging)
    spill, parts = staging / ".spill", staging / ".blocks"
    spill.mkdir()
    parts.mkdir()
    plan = _plan(
        store, stages, spill, window=window, plane_of_patch=plane_of_patch, with_block=True
    )
    n_blocks = store.grid.n_blocks
    futs: list[Any] = []
    try:
        _spill_blocks(store, blocks, plan)
        hdr = _points_header(store, sources, plan)
        header = staging / ".header.las"
        write_las(header, hdr, [], laz=False)
        written = [0]
        files = _RunFiles(lambda k: parts / f"{k}.rec")
        try:
            for rec, res in _point_records(store, sources, plan, hdr, written):
                b = res[BLOCK_COL]
                if b.size and int(b.min()) < 0:
                    raise StoreError(
                        f"{store.path}: {int((b < 0).sum())} points of the inputs are in no "
                        "done block; re-run the job"
                    )
                order = np.argsort(b, kind="stable")  # input order kept within a block
                files.write(b[order], rec.array[order], int)
        finally:
            files.close()
        ids = sorted(files.keys)
        names = [tile_name(b, n_blocks) for b in ids]
        if workers_see(client, header):  # the output folder is shared: workers write
            futs = client.map(
                write_tile_task,
                [str(parts / f"{b}.rec") for b in ids],
                [str(staging / f"{n}.laz") for n in names],
                header=str(header),
                laz=laz,
                pure=False,
            )
            got = client.gather(futs)
        else:  # workers on other machines: records and files travel through Dask
            got = _tiles_through_dask(client, ids, parts, staging, names, header, laz)
        total = sum(int(g["count"]) for g in got)
        if total != written[0]:
            raise StoreError(
                f"{store.path}: the tiles hold {total} points but the inputs {written[0]}; re-run"
            )
        shutil.rmtree(spill)
        shutil.rmtree(parts)
        header.unlink()
        write_bytes(staging / TILES_JOB, (json.dumps(owner or {}, indent=1) + "\n").encode())
        tiles = [
            VpcTile(f"{n}", f"./{TILES_DIR}/{n}.laz", int(g["count"]), tuple(g["mins"]),
                    tuple(g["maxs"]))
            for n, g in zip(names, got, strict=True)
        ]  # fmt: skip
        doc = vpc_document(
            tiles,
            crs_wkt=hdr.parse_crs().to_wkt() if hdr.parse_crs() is not None else None,
            date=hdr.creation_date,
            schema=point_schema(hdr.point_format),
            laz=laz,
        )
        # swap the folders, then the index last: a crash leaves no points.vpc
        (out / VPC_NAME).unlink(missing_ok=True)
        if old.exists():
            shutil.rmtree(old)
        if final.exists():
            os.replace(final, old)
        os.replace(staging, final)
        fsync_dir(out)
        write_vpc(out / VPC_NAME, doc)
        shutil.rmtree(old, ignore_errors=True)
        return {
            "points": int(total),
            "tiles": len(tiles),
            "blocks": {n: int(g["count"]) for n, g in zip(names, got, strict=True)},
        }
    except BaseException:
        if futs:  # a failed tile: the others stop before their folder goes
            client.cancel(futs)
        shutil.rmtree(staging, ignore_errors=True)
        raise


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
