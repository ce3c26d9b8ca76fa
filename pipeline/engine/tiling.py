"""The division grid and its blocks (thesis 5.5, "divisions" of a large scan).

The thesis cut a million-point scan into 100x100 .. 400x400 divisions to make the
mCRF tractable (1.6 h at 400x400 instead of 17 h undivided). Here the xy bounding
box of a job is cut into ``nx x ny`` divisions; divisions are grouped into blocks
of ``bx x by`` divisions, the unit of scheduling, of zarr writing and of resume.

Divisions are numbered in *block-major* order: all divisions of block 0 (row-major
inside the block), then those of block 1, and so on, blocks themselves in row-major
order. With points sorted by this ordinal, each block's points are one contiguous
range of the flat point arrays and each division's points a contiguous sub-range,
which is what the CSR ``offsets`` array of length ``nx*ny + 1`` indexes.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import cached_property
from typing import Any

import numpy as np

from pipeline.errors import ConfigError

__all__ = ["DIVISION_BYTES", "MAX_DIVISIONS", "Grid", "make_grid"]

# The largest grid a job may have: the 4096 x 4096 that ``[grid] divisions`` allows.
# Each division costs the driver and the ingest about DIVISION_BYTES (the CSR offsets,
# the per-division counts and cursors, the merged division tables), so this bounds
# those tables at about 1 GiB before anything is allocated.
MAX_DIVISIONS = 4096 * 4096
DIVISION_BYTES = 64


@dataclass(frozen=True)
class Grid:
    """A regular grid of ``nx x ny`` divisions grouped in blocks of ``bx x by``.

    Attributes
    ----------
    x0, y0 : float
        Lower-left corner of the grid (metres, input frame).
    dx, dy : float
        Division size in metres (> 0).
    nx, ny : int
        Number of divisions along x and y (>= 1).
    bx, by : int
        Block size in divisions along x and y (>= 1); the last block of a row or
        column may be smaller.
    """

    x0: float
    y0: float
    dx: float
    dy: float
    nx: int
    ny: int
    bx: int
    by: int

    def __post_init__(self) -> None:
        for name in ("dx", "dy"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ConfigError(f"grid {name}={v!r} must be a finite length > 0 metres")
        for name in ("nx", "ny", "bx", "by"):
            v = getattr(self, name)
            if int(v) != v or v < 1:
                raise ConfigError(f"grid {name}={v!r} must be an integer >= 1")

    # ----------------------------------------------------------------- sizes
    @property
    def n_divisions(self) -> int:
        return self.nx * self.ny

    @property
    def nbx(self) -> int:
        """Number of blocks along x."""
        return -(-self.nx // self.bx)

    @property
    def nby(self) -> int:
        """Number of blocks along y."""
        return -(-self.ny // self.by)

    @property
    def n_blocks(self) -> int:
        return self.nbx * self.nby

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of the whole grid."""
        return (self.x0, self.y0, self.x0 + self.nx * self.dx, self.y0 + self.ny * self.dy)

    # ------------------------------------------------------------ divisions
    def division_cells(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Column and row (ix, iy) of the division holding each point.

        A point exactly on an inner border belongs to the division on its upper
        side; points on (or beyond) the outer border belong to the edge division,
        so every point lands in exactly one division.
        """
        fx = (np.asarray(x, dtype=np.float64) - self.x0) / self.dx
        fy = (np.asarray(y, dtype=np.float64) - self.y0) / self.dy
        # clip before the cast (no overflow); truncation equals floor once clipped at 0
        ix = np.clip(fx, 0, self.nx - 1, out=fx).astype(np.int64)
        iy = np.clip(fy, 0, self.ny - 1, out=fy).astype(np.int64)
        return ix, iy

    def ordinal(self, ix: np.ndarray, iy: np.ndarray) -> np.ndarray:
        """Block-major ordinal of division (ix, iy); see the module docstring."""
        ix = np.asarray(ix, dtype=np.int64)
        iy = np.asarray(iy, dtype=np.int64)
        bxi, byi = ix // self.bx, iy // self.by
        # divisions of all earlier blocks: full block rows below, then blocks to the left
        w = np.minimum(self.bx, self.nx - bxi * self.bx)  # width of this block
        h = np.minimum(self.by, self.ny - byi * self.by)  # height of this block
        rows_below = byi * self.by * self.nx
        left = bxi * self.bx * h
        return rows_below + left + (iy - byi * self.by) * w + (ix - bxi * self.bx)

    def division_ordinal(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Block-major ordinal of the division holding each point (x, y)."""
        ix, iy = self.division_cells(x, y)
        lut = self._ordinal_lut
        if lut is None:
            return self.ordinal(ix, iy)
        iy *= self.nx
        iy += ix
        return lut[iy]

    @cached_property
    def _ordinal_lut(self) -> np.ndarray | None:
        """Row-major cell -> block-major ordinal table (grids up to 2048 x 2048)."""
        if self.n_divisions > 2048 * 2048:
            return None
        iy, ix = np.divmod(np.arange(self.n_divisions, dtype=np.int64), self.nx)
        return self.ordinal(ix, iy)

    def ordinal_cells(self) -> tuple[np.ndarray, np.ndarray]:
        """(ix, iy) of every division, indexed by ordinal (length ``nx*ny``)."""
        iy, ix = np.mgrid[0 : self.ny, 0 : self.nx]
        ordn = self.ordinal(ix.ravel(), iy.ravel())
        out_ix = np.empty(self.n_divisions, dtype=np.int64)
        out_iy = np.empty(self.n_divisions, dtype=np.int64)
        out_ix[ordn] = ix.ravel()
        out_iy[ordn] = iy.ravel()
        return out_ix, out_iy

    # --------------------------------------------------------------- blocks
    def block_cells(self, block: int) -> tuple[int, int, int, int]:
        """Division range (ix0, iy0, ix1, iy1), end-exclusive, of a block."""
        self._check_block(block)
        byi, bxi = divmod(int(block), self.nbx)
        ix0, iy0 = bxi * self.bx, byi * self.by
        return ix0, iy0, min(ix0 + self.bx, self.nx), min(iy0 + self.by, self.ny)

    def block_divisions(self, block: int) -> tuple[int, int]:
        """Ordinal range [first, last) of a block's divisions."""
        ix0, iy0, ix1, iy1 = self.block_cells(block)
        first = int(self.ordinal(np.array([ix0]), np.array([iy0]))[0])
        return first, first + (ix1 - ix0) * (iy1 - iy0)

    def block_bounds(self, block: int) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) in metres of a block's core area."""
        ix0, iy0, ix1, iy1 = self.block_cells(block)
        return (
            self.x0 + ix0 * self.dx,
            self.y0 + iy0 * self.dy,
            self.x0 + ix1 * self.dx,
            self.y0 + iy1 * self.dy,
        )

    def blocks_touching(self, bounds: tuple[float, float, float, float]) -> np.ndarray:
        """Ids of the blocks whose area intersects ``bounds`` (xmin, ymin, xmax, ymax)."""
        xmin, ymin, xmax, ymax = bounds
        bw, bh = self.bx * self.dx, self.by * self.dy
        b0x = int(np.clip(np.floor((xmin - self.x0) / bw), 0, self.nbx - 1))
        b1x = int(np.clip(np.floor((xmax - self.x0) / bw), 0, self.nbx - 1))
        b0y = int(np.clip(np.floor((ymin - self.y0) / bh), 0, self.nby - 1))
        b1y = int(np.clip(np.floor((ymax - self.y0) / bh), 0, self.nby - 1))
        by_, bx_ = np.mgrid[b0y : b1y + 1, b0x : b1x + 1]
        return (by_ * self.nbx + bx_).ravel()

    def _check_block(self, block: int) -> None:
        if not 0 <= int(block) < self.n_blocks:
            raise ConfigError(
                f"block id {block} is out of range; valid ids are 0..{self.n_blocks - 1}"
            )

    # ------------------------------------------------------------ (de)serialise
    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Grid:
        return cls(
            x0=float(d["x0"]),
            y0=float(d["y0"]),
            dx=float(d["dx"]),
            dy=float(d["dy"]),
            nx=int(d["nx"]),
            ny=int(d["ny"]),
            bx=int(d["bx"]),
            by=int(d["by"]),
        )


def make_grid(
    bounds: tuple[float, float, float, float],
    *,
    divisions: int | None = 400,
    division_size: float | None = None,
    block: int = 16,
) -> Grid:
    """Grid over an xy bounding box, by division count or by division size.

    Parameters
    ----------
    bounds : (xmin, ymin, xmax, ymax)
        The job's xy bounding box in metres.
    divisions : int, optional
        N for an N x N grid (thesis 5.5: 100, 200, 400; default 400). Ignored
        when ``division_size`` is given.
    division_size : float, optional
        Side of a square division in metres (> 0); the grid then has as many
        divisions as needed to cover the box.
    block : int
        Block side in divisions (>= 1, default 16): a Dask task owns a block.
    """
    xmin, ymin, xmax, ymax = (float(v) for v in bounds)
    if not all(np.isfinite([xmin, ymin, xmax, ymax])) or xmax < xmin or ymax < ymin:
        raise ConfigError(f"bounds {bounds!r} must be finite with xmin <= xmax and ymin <= ymax")
    # a degenerate (flat or single-point) extent still gets a positive size
    w = max(xmax - xmin, 1e-6)
    h = max(ymax - ymin, 1e-6)
    if division_size is not None:
        if not (np.isfinite(division_size) and division_size > 0):
            raise ConfigError(f"division_size={division_size!r} must be a length > 0 metres")
        fx, fy = np.ceil(w / division_size), np.ceil(h / division_size)
        if fx * fy > MAX_DIVISIONS:
            need = float(np.sqrt(w * h / MAX_DIVISIONS))
            gib = fx * fy * DIVISION_BYTES / 2**30
            raise ConfigError(
                f"[grid] division_size = {division_size!r} m is out of range for these inputs: "
                f"their {w:.6g} x {h:.6g} m extent would need {fx:.4g} x {fy:.4g} = "
                f"{fx * fy:.4g} divisions (about {gib:.3g} GiB of division tables); valid: "
                f"at most {MAX_DIVISIONS:,} divisions (4096 x 4096), i.e. division_size >= "
                f"{need * 1.0001:.4g} m here"
            )
        nx = max(1, int(fx))
        ny = max(1, int(fy))
        # points on xmax must fall inside; ceil already covers, widen if exact
        if nx * division_size <= w:
            nx += 1
        if ny * division_size <= h:
            ny += 1
        dx = dy = float(division_size)
    else:
        if divisions is None or int(divisions) != divisions or divisions < 1:
            raise ConfigError(
                f"divisions={divisions!r} must be an integer >= 1 (thesis: 100..400)"
            )
        nx = ny = int(divisions)
        # a hair wider than the box so that xmax lands inside the last division
        dx = w / nx * (1 + 1e-12) + 1e-12
        dy = h / ny * (1 + 1e-12) + 1e-12
    if int(block) != block or block < 1:
        raise ConfigError(f"block={block!r} must be an integer >= 1 divisions")
    return Grid(x0=xmin, y0=ymin, dx=dx, dy=dy, nx=nx, ny=ny, bx=int(block), by=int(block))
