"""The job's DTM and DSM (thesis 5.3 end, 5.4, 7), built by tiles of cells.

The DTM cell is the lowest ground point, the DSM cell the highest planar point
(:mod:`workers.surface_models`). A city's rasters do not fit one process: at
0.5 m a 10^8-point city is 4.4 M cells (about 500 MB of working arrays when
built whole) and a 10^10-point one a hundred times that. So the raster is cut
into tiles of :data:`RASTER_TILE` x :data:`RASTER_TILE` cells, one zarr chunk
each, and every tile is one task (:func:`raster_tile_task`, a Dask task on the
cluster when the job gives a ``mapper``):

1. the task reads the blocks whose area meets its tile and a margin of
   ``fill + 1`` cells, and reduces their points to the lowest / highest point
   per cell of that window;
2. it fills the window's holes (``fill_holes``, ``fill`` rings) and shades it
   (``hillshade``, a 3x3 stencil): both are local, so the tile's cells are
   those of the whole raster built at once, bit for bit (a cell ``fill`` rings
   from a window edge sees no further than the window);
3. it writes its chunk of ``rasters/dtm`` and ``rasters/dsm`` (its only writer)
   and returns its cells' statistics and every ``step``-th cell of its heights
   and hillshade for the maps.

The driver holds only those samples: the maps ``dtm.png`` and ``dsm.png`` are
drawn from at most :data:`MAP_PIXELS` cells on the long side (every cell up to
that size), whatever the city's size.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.classes import CLASSES
from pipeline.engine.store import TileStore
from pipeline.io.png import write_png
from pipeline.report.drawing import elevation_map
from workers.divisions import grouped_points
from workers.surface_models import Raster, fill_holes, hillshade, surface_rasters

__all__ = [
    "MAP_PIXELS",
    "RASTER_TILE",
    "RasterGrid",
    "cluster_mapper",
    "raster_grid",
    "raster_tile_task",
    "read_raster",
    "write_surface_models",
]

RASTER_TILE = 1024  # cells on a side of a raster task's tile (and of a zarr chunk)
MAP_PIXELS = 4096  # the maps' long side in cells at most (every step-th cell beyond)

Mapper = Callable[[Callable[..., Any], list[tuple[Any, ...]]], list[Any]]


def serial_mapper(fn: Callable[..., Any], items: list[tuple[Any, ...]]) -> list[Any]:
    """``[fn(*item) for item in items]``: the tasks one after the other, here."""
    return [fn(*a) for a in items]


def cluster_mapper(client: Any) -> Mapper:
    """A mapper running each item as a Dask task on ``client``'s cluster (in order)."""

    def run(fn: Callable[..., Any], items: list[tuple[Any, ...]]) -> list[Any]:
        if not items:
            return []
        futs = client.map(fn, *[list(col) for col in zip(*items, strict=True)], pure=False)
        return list(client.gather(futs))

    return run


@dataclass(frozen=True)
class RasterGrid:
    """The cells of the job's rasters: ``ny`` x ``nx`` square cells of ``cell``
    metres, north up, the south-west corner at ``origin`` (as
    ``workers.surface_models.Raster``)."""

    origin: tuple[float, float]
    cell: float
    ny: int
    nx: int

    def window_bounds(
        self, rows: tuple[int, int], cols: tuple[int, int]
    ) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) in metres of the cells rows x cols (end-exclusive)."""
        x0, y0 = self.origin
        c = self.cell
        return (
            x0 + cols[0] * c,
            y0 + (self.ny - rows[1]) * c,
            x0 + cols[1] * c,
            y0 + (self.ny - rows[0]) * c,
        )

    def to_dict(self) -> dict[str, Any]:
        return {"origin": list(self.origin), "cell": self.cell, "ny": self.ny, "nx": self.nx}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RasterGrid:
        o = d["origin"]
        return cls((float(o[0]), float(o[1])), float(d["cell"]), int(d["ny"]), int(d["nx"]))


def raster_grid(store: TileStore, cell: float) -> RasterGrid:
    """The grid ``workers.surface_models.surface_rasters`` makes over the store's
    bounds at ``cell`` metres (its own rule, so the two agree)."""
    b = store.attrs["bounds"]
    bounds = (b["mins"][0], b["mins"][1], b["maxs"][0], b["maxs"][1])
    empty, _ = surface_rasters(np.zeros((0, 3)), np.zeros(0, np.int64), cell=cell, bounds=bounds)
    ny, nx = empty.shape
    return RasterGrid((float(empty.origin[0]), float(empty.origin[1])), float(empty.cell), ny, nx)


def _tiles(grid: RasterGrid, tile: int) -> list[tuple[int, int, int, int]]:
    return [
        (r0, min(grid.ny, r0 + tile), c0, min(grid.nx, c0 + tile))
        for r0 in range(0, grid.ny, tile)
        for c0 in range(0, grid.nx, tile)
    ]


def _every(lo: int, hi: int, step: int) -> np.ndarray:
    """The indices in [lo, hi) that are multiples of ``step``, less ``lo``."""
    return np.arange(-(-lo // step) * step, hi, step) - lo


def raster_tile_task(
    store_url: str,
    codes: str,
    grid_dict: dict[str, Any],
    tile: tuple[int, int, int, int],
    blocks: Sequence[tuple[int, int, int]],
    dtm_codes: Sequence[int],
    dsm_codes: Sequence[int],
    fill: int,
    step: int,
) -> dict[str, Any]:
    """One tile of the DTM and DSM: reduce, fill, shade, write (the module's steps).

    Parameters
    ----------
    store_url : str
        The store (``TileStore.url``); its ``rasters/dtm`` and ``rasters/dsm``
        exist, chunked by tiles.
    codes : {"classification", "label"}
        Whose LAS codes choose the points (the blocks' output or the inputs').
    grid_dict : dict
        ``RasterGrid.to_dict()``.
    tile : (r0, r1, c0, c1)
        The tile's rows and columns, end-exclusive (one chunk).
    blocks : sequence of (block, start, stop)
        The non-empty blocks whose area meets the tile and its margin, with their
        store rows.
    dtm_codes, dsm_codes : sequence of int
    fill : int, 0..1000
        ``fill_holes`` rings.
    step : int, >= 1
        The maps' sampling: the cells whose row and column are multiples of it.

    Returns
    -------
    dict
        ``tile``; per raster ``dtm``, ``dsm``: ``cells`` (with data after the
        fill), ``min``, ``max`` (None without data) and ``z``, ``shade`` (the
        sampled cells' heights, float32, and hillshade, uint8).
    """
    grid = RasterGrid.from_dict(grid_dict)
    store = TileStore.open(store_url, mode="r+")
    r0, r1, c0, c1 = (int(v) for v in tile)
    m = int(fill) + 1  # fill rings, and one more for the hillshade's stencil
    R0, R1, C0, C1 = max(0, r0 - m), min(grid.ny, r1 + m), max(0, c0 - m), min(grid.nx, c1 + m)
    h, w = R1 - R0, C1 - C0
    low = np.full(h * w, np.inf)
    high = np.full(h * w, -np.inf)
    g_codes, s_codes = np.asarray(tuple(dtm_codes)), np.asarray(tuple(dsm_codes))
    x0, y0 = grid.origin
    cell = grid.cell
    for b, lo, hi in blocks:
        if codes == "classification":
            c = store.read_block(int(b), "classification")
            xyz = store.read_range("xyz", int(lo), int(hi))
        else:
            xyz, c = store.read_ranges([("xyz", int(lo), int(hi)), ("label", int(lo), int(hi))])
        p, c = grouped_points(xyz, c, "surface_rasters", "codes")
        ok = np.isfinite(p).all(axis=1)
        col = np.floor((p[:, 0] - x0) / cell).astype(np.int64)
        row = grid.ny - 1 - np.floor((p[:, 1] - y0) / cell).astype(np.int64)
        inside = ok & (col >= C0) & (col < C1) & (row >= R0) & (row < R1)
        key = (row - R0) * w + (col - C0)
        sel = inside & np.isin(c, g_codes)
        np.minimum.at(low, key[sel], p[sel, 2])
        sel = inside & np.isin(c, s_codes)
        np.maximum.at(high, key[sel], p[sel, 2])
    rows = _every(r0, r1, step)
    cols = _every(c0, c1, step)
    out: dict[str, Any] = {"tile": [r0, r1, c0, c1]}
    for name, z in (("dtm", low), ("dsm", high)):
        z[~np.isfinite(z)] = np.nan
        win = Raster(z.reshape(h, w).astype(np.float32), (0.0, 0.0), cell)
        filled = fill_holes(win, fill).z
        # the shade of the tile and a ring of one cell (its stencil's reach)
        s0, s1 = max(0, r0 - 1) - R0, min(grid.ny, r1 + 1) - R0
        t0, t1 = max(0, c0 - 1) - C0, min(grid.nx, c1 + 1) - C0
        shade = hillshade(Raster(filled[s0:s1, t0:t1], (0.0, 0.0), cell))
        core = filled[r0 - R0 : r1 - R0, c0 - C0 : c1 - C0]
        shade = shade[r0 - R0 - s0 : r1 - R0 - s0, c0 - C0 - t0 : c1 - C0 - t0]
        store.write_array_window(f"rasters/{name}", (slice(r0, r1), slice(c0, c1)), core)
        ok = np.isfinite(core)
        out[name] = {
            "cells": int(ok.sum()),
            "min": float(core[ok].min()) if ok.any() else None,
            "max": float(core[ok].max()) if ok.any() else None,
            "z": np.ascontiguousarray(core[np.ix_(rows, cols)]),
            "shade": np.ascontiguousarray(shade[np.ix_(rows, cols)]),
        }
    return out


def _raster_title(name: str, codes: Sequence[int], cell: float) -> str:
    """``DTM: lowest pathway/terrain point per 0.5 m cell`` (class names of the codes)."""
    names = {c.las_code: c.name for c in CLASSES}
    what = "/".join(names.get(int(c), f"code {int(c)}") for c in codes)
    which = "lowest" if name == "dtm" else "highest"
    return f"{name.upper()}: {which} {what} point per {cell:g} m cell"


def _tile_blocks(
    store: TileStore, grid: RasterGrid, tiles: Sequence[tuple[int, int, int, int]], margin: int
) -> list[list[tuple[int, int, int]]]:
    """Per tile, the non-empty blocks (block, start, stop) whose area meets the tile
    widened by ``margin`` cells and one more (the blocks' edges are half-open)."""
    by_id = {b: (b, lo, hi) for b, lo, hi in store.point_blocks()}
    g = store.grid
    out = []
    for r0, r1, c0, c1 in tiles:
        k = margin + 1
        bounds = grid.window_bounds((r0 - k, r1 + k), (c0 - k, c1 + k))
        out.append([by_id[int(b)] for b in g.blocks_touching(bounds) if int(b) in by_id])
    return out


def write_surface_models(
    store: TileStore,
    codes: str,
    out_dir: Path,
    *,
    cell: float,
    dtm_codes: Sequence[int],
    dsm_codes: Sequence[int],
    fill: int,
    mapper: Mapper | None = None,
    tile: int = RASTER_TILE,
    map_pixels: int = MAP_PIXELS,
) -> dict[str, Any]:
    """DTM and DSM of the job's points: ``rasters/dtm`` and ``rasters/dsm`` in the
    store (float32, NaN = no data; attrs origin, cell; chunks of ``tile`` cells)
    and their maps ``dtm.png``, ``dsm.png`` (coloured by height over the
    hillshade, with a colour bar and a scale bar in metres, at least
    ``pipeline.report.drawing.MIN_MAP_PIXELS`` on the long side).

    Parameters
    ----------
    store : TileStore
    codes : {"classification", "label"}
        Whose LAS codes choose the points: the blocks' per-point ``classification``
        (the classifier's) or the store's ``label`` field (the inputs' classes).
    out_dir : Path
        Where the maps go.
    cell : float, metres, > 0
    dtm_codes, dsm_codes : sequence of int
        LAS codes of the DTM's and the DSM's points.
    fill : int, 0..1000
        Rings of holes filled (``workers.surface_models.fill_holes``).
    mapper : callable, optional
        ``mapper(fn, items) -> [fn(*item) for item in items]``, e.g. as Dask tasks
        on the job's cluster; default: one after the other here.
    tile : int, >= 1
        Cells on a side of a task's tile.
    map_pixels : int, >= 1
        The maps' long side at most, in cells (every ``step``-th cell of a larger
        raster is drawn; the store's arrays keep every cell).

    Returns
    -------
    dict
        ``cell_m``, ``shape``, and per raster its map's ``file``,
        ``cells_with_data`` and ``z_range_m``; ``map_step`` when the maps sample.
    """
    if codes not in ("classification", "label"):
        raise ValueError(f"codes={codes!r}: 'classification' or 'label'")
    grid = raster_grid(store, cell)
    tile = max(1, int(tile))
    chunks = (min(grid.ny, tile), min(grid.nx, tile))
    attrs = {"origin": list(grid.origin), "cell": grid.cell, "north_up": True}
    for name in ("dtm", "dsm"):
        store.create_array(
            f"rasters/{name}", shape=(grid.ny, grid.nx), dtype="float32", chunks=chunks,
            fill_value=np.nan, attrs=attrs,
        )  # fmt: skip
    tiles = _tiles(grid, tile)  # one chunk each (chunks are min(shape, tile))
    step = max(1, -(-max(grid.ny, grid.nx) // max(1, int(map_pixels))))
    items = [
        (store.url, codes, grid.to_dict(), t, blocks, tuple(dtm_codes), tuple(dsm_codes),
         int(fill), step)
        for t, blocks in zip(tiles, _tile_blocks(store, grid, tiles, int(fill) + 1), strict=True)
    ]  # fmt: skip
    results = (mapper or serial_mapper)(raster_tile_task, items)

    info: dict[str, Any] = {"cell_m": cell, "shape": [grid.ny, grid.nx]}
    if step > 1:
        info["map_step"] = step
    titles = {"dtm": dtm_codes, "dsm": dsm_codes}
    sy, sx = -(-grid.ny // step), -(-grid.nx // step)
    for name in ("dtm", "dsm"):
        z = np.full((sy, sx), np.nan, np.float32)
        shade = np.zeros((sy, sx), np.uint8)
        cells, lo, hi = 0, np.inf, -np.inf
        for res in results:
            r0, _, c0, _ = res["tile"]
            part = res[name]
            a, s = part["z"], part["shade"]
            i0, j0 = -(-r0 // step), -(-c0 // step)
            z[i0 : i0 + a.shape[0], j0 : j0 + a.shape[1]] = a
            shade[i0 : i0 + a.shape[0], j0 : j0 + a.shape[1]] = s
            cells += part["cells"]
            if part["cells"]:
                lo, hi = min(lo, part["min"]), max(hi, part["max"])
        z_range = (float(lo), float(hi)) if cells else None
        png = out_dir / f"{name}.png"
        title = _raster_title(name, titles[name], grid.cell)
        img = elevation_map(z, shade, cell=grid.cell * step, title=title, z_range=z_range)
        write_png(png, img, what=f"the {name.upper()} map")
        del img, z, shade
        info[name] = {
            "file": png.name,
            "cells_with_data": cells,
            "z_range_m": list(z_range) if z_range is not None else None,
        }
    return info


def read_raster(
    store: TileStore,
    name: str,
    *,
    bounds: tuple[float, float, float, float] | None = None,
    max_pixels: int | None = None,
) -> Raster | None:
    """The store's ``rasters/<name>`` (dtm, dsm) as a ``workers.surface_models.Raster``,
    or None when the job wrote none (or ``bounds`` meets none of its cells).

    Parameters
    ----------
    store : TileStore
    name : {"dtm", "dsm"}
    bounds : (xmin, ymin, xmax, ymax), metres, optional
        Only the cells inside (the whole raster by default).
    max_pixels : int, optional
        At most this many cells on the long side: every ``step``-th row and column
        (the north-west cell kept), the returned raster's cell ``step`` times the
        store's; read by bands of rows, so memory is the result and one band.
    """
    info = store.array_info(f"rasters/{name}")
    if info is None:
        return None
    (h, w), attrs = info
    org = (float(attrs["origin"][0]), float(attrs["origin"][1]))
    cell = float(attrs["cell"])
    c0, c1, j0, j1 = 0, w, 0, h  # columns, rows from the south
    if bounds is not None:
        c0 = max(0, int(np.floor((bounds[0] - org[0]) / cell)))
        c1 = min(w, int(np.ceil((bounds[2] - org[0]) / cell)))
        j0 = max(0, int(np.floor((bounds[1] - org[1]) / cell)))
        j1 = min(h, int(np.ceil((bounds[3] - org[1]) / cell)))
        if c1 <= c0 or j1 <= j0:
            return None
    r0, r1 = h - j1, h - j0  # rows from the north
    step = 1 if max_pixels is None else max(1, -(-max(r1 - r0, c1 - c0) // int(max_pixels)))
    band = step * max(1, RASTER_TILE // step)
    parts = [
        store.read_array_window(f"rasters/{name}", (slice(b, min(r1, b + band)), slice(c0, c1)))[
            ::step, ::step
        ]
        for b in range(r0, r1, band)
    ]
    z = np.concatenate(parts, axis=0)
    top = org[1] + j1 * cell  # the north edge stays
    return Raster(z, (org[0] + c0 * cell, top - z.shape[0] * cell * step), cell * step)
