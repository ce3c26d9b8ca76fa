"""Colour from calibrated photos onto the points (thesis 2.1, 2.5: the occlusion-free
images are mapped onto the scans with the calibrated camera).

The thesis's scans were coloured from a calibrated camera (Nikon D100) mounted on
the scanner; RiSCAN PRO did the mapping. Here:

1. **Camera.** A pinhole with Brown-Conrady distortion, OpenCV's model
   (:class:`Camera`): ``x_c = R X + t`` (``R``, ``t`` map the scans' frame to
   the camera's: z forward, x right, y down); ``x' = x_c / z_c``,
   ``y' = y_c / z_c``, ``r^2 = x'^2 + y'^2``;
   ``x'' = x' (1 + k1 r^2 + k2 r^4 + k3 r^6) + 2 p1 x' y' + p2 (r^2 + 2 x'^2)``,
   ``y'' = y' (1 + k1 r^2 + k2 r^4 + k3 r^6) + p1 (r^2 + 2 y'^2) + 2 p2 x' y'``;
   ``u = fx x'' + cx``, ``v = fy y'' + cy`` in pixels (pixel (row i, column j)
   has its centre at ``u = j, v = i``).
2. **Visibility** by a z-buffer made of the points themselves: the image is cut
   into square cells of ``zbuffer_cell`` pixels, each cell keeps the smallest
   depth ``z_c`` of the points projecting into it, and a point is visible in a
   photo when its depth is within ``depth_tolerance + depth_tolerance_rel * z`` of
   its cell's. A cell is larger than a pixel so that a nearer surface sampled more
   sparsely than the pixels still covers what lies behind it (the cell must exceed
   the points' spacing in pixels); the tolerance keeps a surface seen obliquely,
   whose depth changes across a cell. Near an occluding edge, a point whose
   neighbouring cells hold a surface nearer by more than ``edge_gap`` is not
   coloured from that photo either: its bilinear samples could straddle the edge
   and take the occluder's colour.
3. **Sampling** is bilinear between the four pixels around ``(u, v)``; points
   outside ``[0, W-1] x [0, H-1]``, or nearer than ``min_depth``, are not seen.
4. **Several photos.** Of the photos in which a point is visible, the one seeing
   it most frontally and nearest, the largest ``|cos(incidence)| / depth`` when
   normals are given, else the nearest (smallest depth ``z_c``).

5. **Points no photo sees** (beyond the thesis). The colour model was trained
   on fully coloured scans, so a point left black would be read as a colour
   (its normalised RGB is the neutral grey). Where other points near it were
   coloured, it takes their colour: the coloured points are averaged in cubic
   cells of ``fill_cell`` metres (:func:`cell_colours`); an unseen point takes its
   cell's mean, or, when its cell holds no coloured point, the mean of the
   coloured cells around it, grown ring by ring up to ``fill_radius`` metres
   (:func:`grow_cell_colours`). The ground below the photos' field of view and
   the top of a facade above it are filled that way; a point farther than
   ``fill_radius`` from any coloured point keeps 0. ``fill_radius = 0``: no fill.

Points no photo sees are reported by a mask (``seen``; those the fill coloured
by ``filled``), so the caller can count them. Everything is numpy over chunks of points (two passes per photo:
the z-buffer, then the test and the samples). The passes are public too
(:func:`add_to_zbuffer`, :func:`visible_points`, :func:`sample_photo`), so a
driver can build each photo's z-buffer over all points once and colour the points
part by part (``pipeline.engine.colour``); a point farther than ``max_range`` from
the camera is not coloured from it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import Any, ClassVar

import numpy as np
from scipy import ndimage

from .errors import ParameterError, ShapeError
from .params import Params, integer, number, param

__all__ = [
    "Camera",
    "CellColours",
    "ColourParams",
    "ColourResult",
    "add_to_zbuffer",
    "cell_colours",
    "cell_keys",
    "fill_rounds",
    "grow_cell_colours",
    "lookup_cell_colours",
    "map_colours",
    "merge_cell_colours",
    "sample_photo",
    "visible_points",
    "zbuffer_near",
    "zbuffer_shape",
]

#: |R R^T - I| and |det R - 1| above this: not a rotation
_ORTHO_TOL = 1e-6


@dataclass(frozen=True)
class Camera:
    """A calibrated photo's camera (OpenCV's pinhole model with distortion).

    Parameters
    ----------
    fx, fy : float, > 0
        Focal lengths in pixels.
    cx, cy : float
        Principal point in pixels (finite; usually inside the image).
    width, height : int, >= 1
        Image size in pixels.
    k1, k2, k3 : float, default 0
        Radial distortion coefficients (finite, |k| <= 100).
    p1, p2 : float, default 0
        Tangential distortion coefficients (finite, |p| <= 1).
    R : (3, 3) array-like, default identity
        Rotation from the scans' frame to the camera's (orthonormal, det +1).
    t : (3,) array-like, default 0
        Translation (metres): ``x_c = R X + t``; the camera centre is ``-R^T t``.

    Raises
    ------
    ParameterError
        A value is not finite or out of range, or ``R`` is not a rotation.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    k3: float = 0.0
    R: Any = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    t: Any = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name in ("R", "t", "width", "height"):
                continue
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, int | float | np.integer | np.floating):
                raise ParameterError(f"Camera {f.name} = {v!r} must be a finite number")
            if not math.isfinite(float(v)):
                raise ParameterError(f"Camera {f.name} = {v!r} must be a finite number")
            object.__setattr__(self, f.name, float(v))
        for name in ("fx", "fy"):
            if getattr(self, name) <= 0:
                raise ParameterError(
                    f"Camera {name} = {getattr(self, name)!r} is out of range; valid: a "
                    "focal length > 0 pixels"
                )
        for name, lim in (("k1", 100), ("k2", 100), ("k3", 100), ("p1", 1), ("p2", 1)):
            if abs(getattr(self, name)) > lim:
                raise ParameterError(
                    f"Camera {name} = {getattr(self, name)!r} is out of range; valid: "
                    f"-{lim}..{lim}"
                )
        for name in ("width", "height"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
                raise ParameterError(
                    f"Camera {name} = {v!r} is out of range; valid: an integer >= 1 pixels"
                )
            object.__setattr__(self, name, int(v))
        R = np.asarray(self.R, dtype=np.float64)
        if R.shape != (3, 3) or not np.isfinite(R).all():
            raise ParameterError(f"Camera R = {self.R!r} must be a finite 3 x 3 rotation")
        err = float(np.abs(R @ R.T - np.eye(3)).max())
        if err > _ORTHO_TOL or abs(float(np.linalg.det(R)) - 1.0) > _ORTHO_TOL:
            raise ParameterError(
                f"Camera R = {R.tolist()} is not a rotation (|R R^T - I| = {err:.2g}, det = "
                f"{float(np.linalg.det(R)):.6g}); valid: orthonormal with det +1 (to "
                f"{_ORTHO_TOL:g}); a reflection or a scaled matrix is not a camera pose"
            )
        t = np.asarray(self.t, dtype=np.float64)
        if t.shape != (3,) or not np.isfinite(t).all():
            raise ParameterError(f"Camera t = {self.t!r} must be 3 finite numbers (metres)")
        object.__setattr__(self, "R", tuple(tuple(float(x) for x in row) for row in R))
        object.__setattr__(self, "t", tuple(float(x) for x in t))

    @property
    def max_r2(self) -> float:
        """The squared undistorted radius ``r^2`` up to which the radial distortion
        ``r (1 + k1 r^2 + k2 r^4 + k3 r^6)`` grows with ``r`` (inf when it always does).

        Beyond it the polynomial folds back: a point far outside the field of view
        (behind a wide-angle lens' edge) would land inside the image, so
        :meth:`project` does not project it."""
        r = np.linspace(0.0, 30.0, 30001)[1:]
        r2 = r * r
        grow = 1.0 + r2 * (3 * self.k1 + r2 * (5 * self.k2 + r2 * 7 * self.k3))
        bad = np.flatnonzero(grow <= 0)
        return float(r2[bad[0]]) if bad.size else math.inf

    @property
    def rotation(self) -> np.ndarray:
        """``R`` as a (3, 3) array."""
        return np.array(self.R, dtype=np.float64)

    @property
    def centre(self) -> np.ndarray:
        """The camera centre in the scans' frame, ``-R^T t``."""
        return -self.rotation.T @ np.array(self.t)

    def to_camera(self, xyz: np.ndarray) -> np.ndarray:
        """Points in the camera's frame, ``R X + t``."""
        return np.asarray(xyz, dtype=np.float64) @ self.rotation.T + np.array(self.t)

    def project(self, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pixel coordinates ``u, v`` and depth ``z_c`` of points (module notes, 1).

        Points at or behind the camera (``z_c <= 0``), and those beyond the radius
        where the distortion folds back (:attr:`max_r2`), get ``u = v = nan``.
        """
        c = self.to_camera(xyz)
        z = c[:, 2]
        ok = z > 0
        zs = np.where(ok, z, 1.0)
        x, y = c[:, 0] / zs, c[:, 1] / zs
        r2 = x * x + y * y
        if self.k1 or self.k2 or self.k3:
            ok &= r2 < self.max_r2
        rad = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3))
        xd = x * rad + 2 * self.p1 * x * y + self.p2 * (r2 + 2 * x * x)
        yd = y * rad + self.p1 * (r2 + 2 * y * y) + 2 * self.p2 * x * y
        u = np.where(ok, self.fx * xd + self.cx, np.nan)
        v = np.where(ok, self.fy * yd + self.cy, np.nan)
        return u, v, z


@dataclass(frozen=True)
class ColourParams(Params):
    """Parameters of the colour mapping (module notes; each field's declaration gives its
    unit, range and source)."""

    SECTION: ClassVar[str] = "colour_mapping"
    zbuffer_cell: int = param(
        4, integer(1, 256), unit="pixels", source="beyond the thesis (z-buffer of points)",
        doc="Side of the z-buffer's cells; larger than the points' spacing in the photo, so "
        "a nearer surface covers what lies behind it.",
    )  # fmt: skip
    depth_tolerance: float = param(
        0.05, number(0.0, 100.0), unit="metres", source="beyond the thesis",
        doc="A point is visible when its depth is within this (plus depth_tolerance_rel x "
        "depth) of its z-buffer cell's nearest.",
    )  # fmt: skip
    depth_tolerance_rel: float = param(
        0.02, number(0.0, 1.0), unit="fraction of the depth", source="beyond the thesis",
        doc="The depth-proportional part of the visibility tolerance (oblique surfaces).",
    )  # fmt: skip
    edge_gap: float = param(
        0.5, number(0.0, 1e6, lo_open=True), unit="metres", source="beyond the thesis",
        doc="A point is not coloured from a photo where a surface nearer by more than this "
        "(plus depth_tolerance_rel x depth) lies in a neighbouring z-buffer cell: its "
        "bilinear samples could take that surface's colour at the occluding edge.",
    )  # fmt: skip
    min_depth: float = param(
        0.1, number(0.0, 1e6), unit="metres", source="beyond the thesis",
        doc="Points nearer to the camera than this are not coloured from it.",
    )  # fmt: skip
    max_range: float = param(
        0.0, number(0.0, 1e7), unit="metres", source="beyond the thesis",
        doc="Points farther than this from a photo's camera centre are not coloured from "
        "it (0 = no limit): a far surface is a few pixels wide and its colour blurred.",
    )  # fmt: skip
    chunk_points: int = param(
        1_000_000, integer(1_000, 100_000_000), unit="points",
        source="beyond the thesis (memory bound only)",
        doc="Points projected at once; the result does not depend on it.",
    )  # fmt: skip
    fill_radius: float = param(
        8.0, number(0.0, 1e4), unit="metres",
        source="beyond the thesis (bench_colour_job.py, validation layouts 201-204)",
        doc="A point no photo sees takes the mean colour of the coloured points of its "
        "cell, or grown from the cells around, up to this far (cells of fill_cell); "
        "0 = no fill (its colour stays 0).",
    )  # fmt: skip
    fill_cell: float = param(
        0.5, number(0.0, 1e3, lo_open=True), unit="metres", source="beyond the thesis",
        doc="Side of the cubic cells the fill averages the coloured points over.",
    )  # fmt: skip
    min_coverage: float = param(
        0.98, number(0.0, 1.0), unit="fraction of the static points",
        source="beyond the thesis (bench_colour_job.py, validation layouts 201-204)",
        doc="The job (pipeline.engine.colour): with inputs without RGB and the packaged "
        "model, the classifier uses the mapped colour only when at least this share of "
        "the static points is coloured (by a photo or the fill); else the geometry model.",
    )  # fmt: skip


@dataclass(frozen=True)
class ColourResult:
    """Colours mapped onto the points.

    Attributes
    ----------
    rgb : (n, C) float32
        The sampled colour (the photos' unit, e.g. 0..255); where not seen, the
        fill's colour (``filled``) or 0.
    seen : (n,) bool
        Some photo saw the point (visible, inside the image, in front).
    photo : (n,) int32
        The photo the colour came from, -1 where not seen.
    filled : (n,) bool
        Not seen, and coloured by the fill (module notes, 5).
    """

    rgb: np.ndarray
    seen: np.ndarray
    photo: np.ndarray
    filled: np.ndarray

    @property
    def unseen(self) -> int:
        """How many points no photo saw."""
        return int((~self.seen).sum())


def _bilinear(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``img`` (H, W, C) at pixel coordinates inside the image."""
    h, w = img.shape[:2]
    j0 = np.clip(np.floor(u).astype(np.int64), 0, max(w - 2, 0))
    i0 = np.clip(np.floor(v).astype(np.int64), 0, max(h - 2, 0))
    j1, i1 = np.minimum(j0 + 1, w - 1), np.minimum(i0 + 1, h - 1)
    a, b = (u - j0)[:, None], (v - i0)[:, None]
    f = img.astype(np.float32, copy=False)
    top = f[i0, j0] * (1 - a) + f[i0, j1] * a
    bot = f[i1, j0] * (1 - a) + f[i1, j1] * a
    return (top * (1 - b) + bot * b).astype(np.float32)


def _inside(
    a: np.ndarray, cam: Camera, p: ColourParams
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``u, v, z``, the mask of points in front, inside the image and within range, and
    each such point's z-buffer cell (0 elsewhere)."""
    c = p.zbuffer_cell
    gw = -(-cam.width // c)
    u, v, z = cam.project(a)
    with np.errstate(invalid="ignore"):
        ok = (z > p.min_depth) & (u >= 0) & (u <= cam.width - 1)
        ok &= (v >= 0) & (v <= cam.height - 1)
    ok &= np.isfinite(u)
    if p.max_range > 0:
        d = a - cam.centre
        ok &= np.einsum("ij,ij->i", d, d) <= p.max_range * p.max_range
    cell = np.zeros(len(z), dtype=np.int64)
    cell[ok] = (v[ok] // c).astype(np.int64) * gw + (u[ok] // c).astype(np.int64)
    return u, v, z, ok, cell


def zbuffer_shape(cam: Camera, params: ColourParams | None = None) -> tuple[int, int]:
    """(rows, cols) of a photo's z-buffer: its size in cells of ``zbuffer_cell`` pixels."""
    c = (params or ColourParams()).zbuffer_cell
    return -(-cam.height // c), -(-cam.width // c)


def add_to_zbuffer(
    zbuf: np.ndarray, xyz: np.ndarray, cam: Camera, *, params: ColourParams | None = None
) -> None:
    """Lower ``zbuf`` (rows, cols of :func:`zbuffer_shape`, ``inf`` when new) to the
    smallest depth of the points ``xyz`` projecting into each cell (module notes, 2).

    A z-buffer made chunk by chunk (or task by task, the minimum of the parts) equals
    the one of all points at once."""
    p = params if params is not None else ColourParams()
    a = np.asarray(xyz, dtype=np.float64)
    flat = zbuf.reshape(-1)
    for k in range(0, len(a), p.chunk_points):
        _, _, z, ok, cell = _inside(a[k : k + p.chunk_points], cam, p)
        np.minimum.at(flat, cell[ok], z[ok])


def zbuffer_near(zbuf: np.ndarray) -> np.ndarray:
    """The nearest depth of each cell's 3 x 3 neighbourhood (the occluding-edge test)."""
    return np.asarray(ndimage.minimum_filter(zbuf, size=3, mode="nearest"))


def visible_points(
    xyz: np.ndarray,
    cam: Camera,
    zbuf: np.ndarray,
    near: np.ndarray | None = None,
    *,
    params: ColourParams | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The points of ``xyz`` the photo sees, given its z-buffer of all points.

    Returns ``(idx, u, v, z)``: the visible points' indices in ``xyz``, their pixel
    coordinates and depths (module notes, 2-3). ``near`` is :func:`zbuffer_near` of
    ``zbuf`` (computed when not given).
    """
    p = params if params is not None else ColourParams()
    a = np.asarray(xyz, dtype=np.float64)
    zb = zbuf.reshape(-1)
    nr = (zbuffer_near(zbuf) if near is None else near).reshape(-1)
    out: list[tuple[np.ndarray, ...]] = []
    for k in range(0, len(a), p.chunk_points):
        u, v, z, ok, cell = _inside(a[k : k + p.chunk_points], cam, p)
        ok &= z <= zb[cell] + p.depth_tolerance + p.depth_tolerance_rel * z
        ok &= z <= nr[cell] + p.edge_gap + p.depth_tolerance_rel * z
        i = np.flatnonzero(ok)
        out.append((i + k, u[i], v[i], z[i]))
    if not out:
        e = np.zeros(0)
        return np.zeros(0, dtype=np.int64), e, e, e
    idx, u, v, z = (np.concatenate(parts) for parts in zip(*out, strict=True))
    return idx, u, v, z


def sample_photo(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear samples (n, C) float32 of ``img`` (H, W) or (H, W, C) at pixel
    coordinates inside it (module notes, 3)."""
    im = np.asarray(img)
    return _bilinear(im[:, :, None] if im.ndim == 2 else im, u, v)


def map_colours(
    xyz: np.ndarray,
    photos: Sequence[np.ndarray],
    cameras: Sequence[Camera],
    *,
    normals: np.ndarray | None = None,
    params: ColourParams | None = None,
) -> ColourResult:
    """Colour each point from the photos that see it (module notes).

    Parameters
    ----------
    xyz : (n, 3) array of float
        The points, in the frame of the cameras' extrinsics (metres).
    photos : sequence of (H, W) or (H, W, C) arrays
        The (occlusion-free) photos; photo m has camera ``cameras[m]``, whose
        ``width`` and ``height`` must match its shape. All have the same C.
    cameras : sequence of :class:`Camera`
        One per photo.
    normals : (n, 3) array of float, optional
        Unit normals of the points; with them the most frontal (and nearest) view
        wins, without them the nearest.
    params : ColourParams, optional
        The z-buffer cell, the depth tolerance, the nearest depth, the chunk.

    Returns
    -------
    ColourResult
        The colours, the mask of the points seen and the photo of each.

    Raises
    ------
    ShapeError
        An array has the wrong shape, a photo's size is not its camera's, or the
        photos and cameras differ in number.
    """
    p = params if params is not None else ColourParams()
    a = np.asarray(xyz)
    if a.ndim != 2 or a.shape[1] != 3 or not np.issubdtype(a.dtype, np.number):
        raise ShapeError(f"xyz must have shape (n, 3) of numbers, got {a.shape} {a.dtype}")
    if not np.isfinite(a).all():
        raise ShapeError("xyz must hold finite values")
    if len(photos) != len(cameras):
        raise ShapeError(
            f"got {len(photos)} photos and {len(cameras)} cameras; give one camera per photo"
        )
    ims = []
    for m, (im, cam) in enumerate(zip(photos, cameras, strict=True)):
        if not isinstance(cam, Camera):
            raise ShapeError(f"cameras[{m}] must be a Camera, got {type(cam).__name__}")
        im = np.asarray(im)
        if im.ndim == 2:
            im = im[:, :, None]
        if im.ndim != 3 or im.shape[:2] != (cam.height, cam.width):
            raise ShapeError(
                f"photo {m} has shape {im.shape}; its camera says (height, width) = "
                f"({cam.height}, {cam.width})"
            )
        ims.append(im)
    n = len(a)
    ch = ims[0].shape[2] if ims else 3
    if any(im.shape[2] != ch for im in ims):
        raise ShapeError(f"the photos differ in channels: {[im.shape[2] for im in ims]}")
    nrm = None
    if normals is not None:
        nrm = np.asarray(normals, dtype=np.float64)
        if nrm.shape != (n, 3):
            raise ShapeError(f"normals must have shape ({n}, 3), got {nrm.shape}")
    rgb = np.zeros((n, ch), dtype=np.float32)
    best = np.full(n, -np.inf)
    photo = np.full(n, -1, dtype=np.int32)
    for m, (im, cam) in enumerate(zip(ims, cameras, strict=True)):
        zbuf = np.full(zbuffer_shape(cam, p), np.inf)
        add_to_zbuffer(zbuf, a, cam, params=p)  # pass 1: the z-buffer
        idx, u, v, z = visible_points(a, cam, zbuf, params=p)  # pass 2: the test
        if not idx.size:
            continue
        score = 1.0 / z
        if nrm is not None:
            ray = a[idx] - cam.centre
            ray /= np.linalg.norm(ray, axis=1, keepdims=True)
            score = score * np.abs(np.einsum("ij,ij->i", ray, nrm[idx]))
        win = score > best[idx]
        g = idx[win]
        best[g] = score[win]
        photo[g] = m
        rgb[g] = _bilinear(im, u[win], v[win])
    seen = photo >= 0
    filled = np.zeros(n, dtype=bool)
    if p.fill_radius > 0 and seen.any() and not seen.all():
        cells = cell_colours(a[seen], rgb[seen], p.fill_cell)
        keys, col = grow_cell_colours(
            cells, np.unique(cell_keys(a[~seen], p.fill_cell)), fill_rounds(p)
        )
        got, found = lookup_cell_colours(a[~seen], keys, col, p.fill_cell)
        un = np.flatnonzero(~seen)
        rgb[un[found]] = got[found]
        filled[un[found]] = True
    return ColourResult(rgb=rgb, seen=seen, photo=photo, filled=filled)


# ---------------------------------------------------------------- the fill (module notes, 5)
#: bits per axis of a cell key; cells -2^20 + 1 .. 2^20 - 2 on each axis are allowed
_KEY_BITS = 21
_KEY_LIM = 1 << (_KEY_BITS - 1)
_NEIGHBOURS = np.array(
    [(dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)
     if dx or dy or dz], dtype=np.int64,
)  # fmt: skip


def _pack(c: np.ndarray) -> np.ndarray:
    c = c + _KEY_LIM
    return np.asarray((c[:, 0] << (2 * _KEY_BITS)) | (c[:, 1] << _KEY_BITS) | c[:, 2])


def _unpack(k: np.ndarray) -> np.ndarray:
    m = (1 << _KEY_BITS) - 1
    k = np.asarray(k, dtype=np.int64)
    return np.stack([k >> (2 * _KEY_BITS), (k >> _KEY_BITS) & m, k & m], axis=1) - _KEY_LIM


def cell_keys(xyz: np.ndarray, cell: float) -> np.ndarray:
    """The key (int64) of each point's cubic cell of side ``cell`` metres.

    Raises
    ------
    ShapeError
        The points span more than 2^21 - 2 cells on an axis.
    """
    c = np.floor(np.asarray(xyz, dtype=np.float64) / cell).astype(np.int64)
    if c.size and (c.min() <= -_KEY_LIM or c.max() >= _KEY_LIM - 1):
        raise ShapeError(
            f"the points span cells {int(c.min())} .. {int(c.max())} of {cell} m on an axis; "
            f"the colour fill's cells are limited to +-{_KEY_LIM - 2} (a larger fill_cell, "
            "or coordinates nearer the origin)"
        )
    return _pack(c.reshape(-1, 3))


@dataclass(frozen=True)
class CellColours:
    """The coloured points summed per cell (module notes, 5).

    Attributes
    ----------
    keys : (k,) int64
        The cells (:func:`cell_keys`), sorted, unique.
    sums : (k, C) float64
        The sum of the colours of each cell's coloured points.
    counts : (k,) int64
        How many coloured points each cell holds.
    """

    keys: np.ndarray
    sums: np.ndarray
    counts: np.ndarray


def _sum_by_key(keys: np.ndarray, sums: np.ndarray, counts: np.ndarray) -> CellColours:
    uk, inv = np.unique(keys, return_inverse=True)
    s = np.stack(
        [np.bincount(inv, weights=sums[:, j], minlength=uk.size) for j in range(sums.shape[1])],
        axis=1,
    )
    return CellColours(uk, s, np.bincount(inv, weights=counts, minlength=uk.size).astype(np.int64))


def cell_colours(xyz: np.ndarray, rgb: np.ndarray, cell: float) -> CellColours:
    """The colours ``rgb`` (n, C) of the points ``xyz`` summed per cell of ``cell`` m."""
    col = np.asarray(rgb, dtype=np.float64)
    col = col.reshape(len(col), -1)
    return _sum_by_key(cell_keys(xyz, cell), col, np.ones(len(col), dtype=np.int64))


def merge_cell_colours(parts: Sequence[CellColours], channels: int = 3) -> CellColours:
    """The cells of several parts of the points (tasks) as one: equal to
    :func:`cell_colours` of all of them at once."""
    parts = [q for q in parts if q.keys.size]
    if not parts:
        return CellColours(np.zeros(0, np.int64), np.zeros((0, channels)), np.zeros(0, np.int64))
    return _sum_by_key(
        np.concatenate([q.keys for q in parts]),
        np.concatenate([q.sums for q in parts]),
        np.concatenate([q.counts for q in parts]),
    )


def fill_rounds(params: ColourParams) -> int:
    """How many rings of cells the fill grows: ``ceil(fill_radius / fill_cell)``."""
    return math.ceil(params.fill_radius / params.fill_cell - 1e-9)


def grow_cell_colours(
    cells: CellColours, want: np.ndarray, rounds: int
) -> tuple[np.ndarray, np.ndarray]:
    """The colour of each coloured cell and of the cells ``want`` (keys) reached from
    them in up to ``rounds`` rings (module notes, 5).

    A coloured cell's colour is its points' mean. In each round, every wanted cell
    without a colour that has a coloured cell among its 26 neighbours takes the
    mean of theirs (those coloured in earlier rounds included).

    Returns
    -------
    keys : (k,) int64, sorted
    colours : (k, C) float64
    """
    keys = np.asarray(cells.keys, dtype=np.int64)
    col = cells.sums / np.maximum(cells.counts, 1)[:, None]
    todo = np.setdiff1d(np.asarray(want, dtype=np.int64), keys)
    for _ in range(rounds):
        if not todo.size or not keys.size:
            break
        nb = _pack((_unpack(todo)[:, None, :] + _NEIGHBOURS[None]).reshape(-1, 3))
        nb = nb.reshape(todo.size, len(_NEIGHBOURS))
        pos = np.minimum(np.searchsorted(keys, nb), keys.size - 1)
        hit = keys[pos] == nb
        has = hit.any(axis=1)
        if not has.any():
            break
        w = hit[has].astype(np.float64)
        new = np.einsum("tn,tnc->tc", w, col[pos[has]]) / w.sum(axis=1, keepdims=True)
        keys = np.concatenate([keys, todo[has]])
        col = np.concatenate([col, new])
        order = np.argsort(keys, kind="stable")
        keys, col = keys[order], col[order]
        todo = todo[~has]
    return keys, col


def lookup_cell_colours(
    xyz: np.ndarray, keys: np.ndarray, colours: np.ndarray, cell: float
) -> tuple[np.ndarray, np.ndarray]:
    """The colour of each point's cell in the table (``keys`` sorted, from
    :func:`grow_cell_colours`) and whether it has one (0 where not)."""
    k = cell_keys(xyz, cell)
    out = np.zeros((len(k), colours.shape[1] if colours.ndim == 2 else 3), dtype=np.float64)
    if not keys.size or not k.size:
        return out, np.zeros(len(k), dtype=bool)
    pos = np.minimum(np.searchsorted(keys, k), keys.size - 1)
    found = keys[pos] == k
    out[found] = colours[pos[found]]
    return out, found
