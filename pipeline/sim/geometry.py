"""Primitive shapes of the city block and their ray intersections (vectorised).

Each :class:`Shape` intersects a block of rays from one station with numpy and
returns the ray parameter of its first hit (``inf`` for a miss) and the surface
hit; a bounding cylinder (``bound``) tells the scanner which block of its
angular grid the shape can occupy. The shapes stand in for what the thesis's
terrestrial scans (Riegl LMS-Z420i, ch. 2) see in a street:

* :class:`Ground`: one gently sloped plane over a square;
* :class:`Prism`: a convex vertical prism (box buildings, the 10-sided
  "cylinder-like building" of ch. 5-6) with rectangular window holes; a ray
  through a hole hits the pane plane of an inset inner prism (:class:`Windows`);
* :class:`Cylinder`: a solid vertical cylinder (trunks, sign posts, pedestrians);
* :class:`Crown`: an ellipsoidal participating medium, a ray inside it is
  scattered with probability ``1 - exp(-mu * metres)`` (vegetation volumes, ch. 4);
* :class:`Board`: a two-sided vertical rectangle (signboards).

The crown's scattering draws counter-based random numbers (:class:`RayBlock`, a
splitmix64 hash of seed, scan and ray), so a scan does not depend on how its
rays are chunked.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "ABSORB",
    "Board",
    "Crown",
    "Cylinder",
    "Ground",
    "Prism",
    "RayBlock",
    "Shape",
    "Windows",
    "salt_of",
    "window_grid",
]

ABSORB = -2  # surface id of a ray that is stopped without a return


class RayBlock:
    """Rows x cols block of the angular grid, for counter-based random numbers."""

    def __init__(self, rows: np.ndarray, cols: np.ndarray, n_cols: int, salt: int) -> None:
        self.rows = rows
        self.cols = cols
        self.n_cols = n_cols
        self.salt = salt

    def uniform(self, mask: np.ndarray, salt: int) -> np.ndarray:
        """Uniform (0, 1) numbers for the True cells of ``mask`` (C order)."""
        ri, ci = np.nonzero(mask)
        key = self.rows[ri].astype(np.uint64) * np.uint64(self.n_cols) + self.cols[ci].astype(
            np.uint64
        )
        return _hash_uniform(key, (self.salt ^ salt) & 0xFFFFFFFFFFFFFFFF)


def _hash_uniform(key: np.ndarray, salt: int) -> np.ndarray:
    """splitmix64 of ``key + salt`` mapped to (0, 1)."""
    z = key.astype(np.uint64) + np.uint64(salt)
    z = z + np.uint64(0x9E3779B97F4A7C15)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    z = z ^ (z >> np.uint64(31))
    return ((z >> np.uint64(11)).astype(np.float64) + 0.5) * (2.0**-53)


def salt_of(*parts: int) -> int:
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1, np.uint64)[0])


def _z_slab(
    oz: float, dz: np.ndarray, z0: float, z1: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Entry/exit ray parameters of the slab z0 <= z <= z1 and 'enters through top'."""
    with np.errstate(divide="ignore", invalid="ignore"):
        ta = (z0 - oz) / dz
        tb = (z1 - oz) / dz
    t_in = np.minimum(ta, tb)
    t_out = np.maximum(ta, tb)
    flat = dz == 0
    if flat.any():
        inside = z0 <= oz <= z1
        t_in[flat] = -np.inf if inside else np.inf
        t_out[flat] = np.inf if inside else -np.inf
    return t_in, t_out, dz < 0


class Shape(ABC):
    """A ray-castable object: bounding cylinder for the angular window + intersect."""

    bound: tuple[float, float, float, float, float]  # cx, cy, radius, z0, z1
    salt: int = 0

    @abstractmethod
    def intersect(
        self,
        o: np.ndarray,
        dx: np.ndarray,
        dy: np.ndarray,
        dz: np.ndarray,
        block: RayBlock | None,
    ) -> tuple[np.ndarray, np.ndarray | int]:
        """Ray parameter of the first hit (inf for none) and the surface hit."""


class Ground(Shape):
    """The sloped plane ``z = gx x + gy y`` over the square ``|x|, |y| <= extent``,
    or over the rectangle ``bounds = (x0, y0, x1, y1)`` when given (a city)."""

    def __init__(
        self,
        slope: tuple[float, float],
        extent: float,
        surface: int,
        *,
        bounds: tuple[float, float, float, float] | None = None,
    ) -> None:
        self.g = slope
        self.extent = extent
        self.surface = surface
        self.rect = None if bounds is None else tuple(float(b) for b in bounds)
        if self.rect is None:
            corners = [(sx * extent, sy * extent) for sx in (-1, 1) for sy in (-1, 1)]
            zs = [slope[0] * x + slope[1] * y for x, y in corners]
            self.bound = (0.0, 0.0, extent * math.sqrt(2.0), min(zs), max(zs))
        else:
            x0, y0, x1, y1 = self.rect
            corners = [(x, y) for x in (x0, x1) for y in (y0, y1)]
            zs = [slope[0] * x + slope[1] * y for x, y in corners]
            c = ((x0 + x1) / 2, (y0 + y1) / 2)
            self.bound = (c[0], c[1], math.hypot(x1 - x0, y1 - y0) / 2, min(zs), max(zs))

    def intersect(
        self,
        o: np.ndarray,
        dx: np.ndarray,
        dy: np.ndarray,
        dz: np.ndarray,
        block: RayBlock | None,
    ) -> tuple[np.ndarray, np.ndarray | int]:
        gx, gy = self.g
        s = float(o[2] - gx * o[0] - gy * o[1])  # > 0: station above the ground
        den = dz - gx * dx - gy * dy
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -s / den
        x = o[0] + t * dx
        y = o[1] + t * dy
        if self.rect is None:
            e = self.extent
            ok = (den < 0) & (np.abs(x) <= e) & (np.abs(y) <= e)
        else:
            x0, y0, x1, y1 = self.rect
            ok = (den < 0) & (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)
        return np.where(ok, t, np.inf), self.surface


@dataclass(frozen=True)
class Windows:
    sill: float  # lowest window sill above the ground at the building centre
    floor: float  # vertical pitch
    height: float
    pitch: float  # horizontal pitch
    width: float
    margin: float = 1.2


class Prism(Shape):
    """Convex vertical prism; side i is the plane n_i . x + d_i = 0 (outward n_i)."""

    def __init__(
        self,
        verts: np.ndarray,
        z0: float,
        z1: float,
        side_surfaces: Sequence[int],
        top_surface: int,
        *,
        inset: float = 0.0,
    ) -> None:
        v = np.asarray(verts, dtype=np.float64)
        e = np.roll(v, -1, axis=0) - v
        length = np.hypot(e[:, 0], e[:, 1])
        self.verts = v
        self.tangent = e / length[:, None]
        self.length = length
        self.nx = self.tangent[:, 1].copy()
        self.ny = -self.tangent[:, 0].copy()
        self.d = -(self.nx * v[:, 0] + self.ny * v[:, 1]) + inset
        self.z0, self.z1 = z0, z1
        self.side_surfaces = np.asarray(side_surfaces, dtype=np.int32)
        self.top_surface = top_surface
        c = v.mean(axis=0)
        self.bound = (
            float(c[0]),
            float(c[1]),
            float(np.max(np.hypot(v[:, 0] - c[0], v[:, 1] - c[1]))),
            z0,
            z1,
        )
        self.windows: list[Windows | None] = [None] * len(v)
        self.z_ref = z0
        self.inner: Prism | None = None

    def cast(
        self, o: np.ndarray, dx: np.ndarray, dy: np.ndarray, dz: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Entry parameter (inf on a miss) and entry face (k = top, k+1 = bottom)."""
        k = len(self.nx)
        t_in, t_out, from_top = _z_slab(float(o[2]), dz, self.z0, self.z1)
        face = np.where(from_top, k, k + 1).astype(np.int32)
        miss = np.zeros(dx.shape, dtype=bool)
        with np.errstate(divide="ignore", invalid="ignore"):
            for i in range(k):
                s = float(self.nx[i] * o[0] + self.ny[i] * o[1] + self.d[i])
                den = self.nx[i] * dx + self.ny[i] * dy
                t = -s / den
                enter = den < 0
                upd = enter & (t > t_in)
                t_in[upd] = t[upd]
                face[upd] = i
                ex = den > 0
                np.minimum(t_out, np.where(ex, t, np.inf), out=t_out)
                if s > 0:
                    miss |= den == 0
        hit = (t_in <= t_out) & (t_in > 0) & ~miss
        return np.where(hit, t_in, np.inf), face

    def intersect(
        self,
        o: np.ndarray,
        dx: np.ndarray,
        dy: np.ndarray,
        dz: np.ndarray,
        block: RayBlock | None,
    ) -> tuple[np.ndarray, np.ndarray | int]:
        t, face = self.cast(o, dx, dy, dz)
        k = len(self.nx)
        lut = np.concatenate([self.side_surfaces, [self.top_surface, ABSORB]]).astype(np.int32)
        surf = lut[face]
        if self.inner is None or not any(w is not None for w in self.windows):
            return t, surf
        hole = np.zeros(t.shape, dtype=bool)
        for i, w in enumerate(self.windows):
            if w is None:
                continue
            m = (face == i) & np.isfinite(t)
            if not m.any():
                continue
            tm = t[m]
            px = o[0] + tm * dx[m] - self.verts[i, 0]
            py = o[1] + tm * dy[m] - self.verts[i, 1]
            u = px * self.tangent[i, 0] + py * self.tangent[i, 1]
            z = o[2] + tm * dz[m] - self.z_ref
            hole[m] = _in_windows(u, z, float(self.length[i]), self.z1 - self.z_ref, w)
        if hole.any():
            t2, f2 = self.inner.cast(o, dx[hole], dy[hole], dz[hole])
            lut2 = np.concatenate([self.inner.side_surfaces, [ABSORB, ABSORB]]).astype(np.int32)
            s2 = np.where(np.isfinite(t2), lut2[np.minimum(f2, k + 1)], ABSORB)
            t[hole] = np.where(np.isfinite(t2), t2, t[hole])
            surf[hole] = s2
        return t, surf


def window_grid(length: float, height: float, w: Windows) -> tuple[float, int, int]:
    """(first column start u0, number of columns, number of floors) on a face."""
    span = length - 2 * w.margin
    n_cols = math.floor((span - w.width) / w.pitch) + 1 if span >= w.width else 0
    u0 = (length - ((n_cols - 1) * w.pitch + w.width)) / 2 if n_cols > 0 else 0.0
    n_rows = 0
    while w.sill + n_rows * w.floor + w.height <= height - 0.8:
        n_rows += 1
    return u0, n_cols, n_rows


def _in_windows(
    u: np.ndarray, z: np.ndarray, length: float, height: float, w: Windows
) -> np.ndarray:
    u0, n_cols, n_rows = window_grid(length, height, w)
    if n_cols == 0 or n_rows == 0:
        return np.zeros(u.shape, dtype=bool)
    a = u - u0
    ia = np.floor(a / w.pitch)
    b = z - w.sill
    ib = np.floor(b / w.floor)
    return (
        (a >= 0)
        & (ia < n_cols)
        & (a - ia * w.pitch <= w.width)
        & (b >= 0)
        & (ib < n_rows)
        & (b - ib * w.floor <= w.height)
    )


class Cylinder(Shape):
    """Solid vertical cylinder (side and caps)."""

    def __init__(self, cx: float, cy: float, r: float, z0: float, z1: float, surface: int):
        self.c = (cx, cy)
        self.r = r
        self.z0, self.z1 = z0, z1
        self.surface = surface
        self.bound = (cx, cy, r, z0, z1)

    def intersect(
        self,
        o: np.ndarray,
        dx: np.ndarray,
        dy: np.ndarray,
        dz: np.ndarray,
        block: RayBlock | None,
    ) -> tuple[np.ndarray, np.ndarray | int]:
        ox = float(o[0] - self.c[0])
        oy = float(o[1] - self.c[1])
        a = dx * dx + dy * dy
        b = 2.0 * (ox * dx + oy * dy)
        c = ox * ox + oy * oy - self.r * self.r
        disc = b * b - 4.0 * a * c
        ok = (disc >= 0) & (a > 0)
        sq = np.sqrt(np.where(ok, disc, 0.0))
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (-b - sq) / (2.0 * a)
            t2 = (-b + sq) / (2.0 * a)
        tz0, tz1, _ = _z_slab(float(o[2]), dz, self.z0, self.z1)
        t_in = np.maximum(t1, tz0)
        t_out = np.minimum(t2, tz1)
        hit = ok & (t_in <= t_out) & (t_in > 0)
        return np.where(hit, t_in, np.inf), self.surface


class Crown(Shape):
    """Ellipsoidal participating medium (exponential free path)."""

    def __init__(self, centre: Sequence[float], axes: Sequence[float], mu: float, surface: int):
        self.centre = np.asarray(centre, dtype=np.float64)
        self.axes = np.asarray(axes, dtype=np.float64)
        self.mu = mu
        self.surface = surface
        cz = float(self.centre[2])
        self.bound = (
            float(self.centre[0]),
            float(self.centre[1]),
            float(max(self.axes[0], self.axes[1])),
            cz - float(self.axes[2]),
            cz + float(self.axes[2]),
        )

    def intersect(
        self,
        o: np.ndarray,
        dx: np.ndarray,
        dy: np.ndarray,
        dz: np.ndarray,
        block: RayBlock | None,
    ) -> tuple[np.ndarray, np.ndarray | int]:
        q = (np.asarray(o, dtype=np.float64) - self.centre) / self.axes
        ex, ey, ez = dx / self.axes[0], dy / self.axes[1], dz / self.axes[2]
        a = ex * ex + ey * ey + ez * ez
        b = 2.0 * (q[0] * ex + q[1] * ey + q[2] * ez)
        c = float(q @ q) - 1.0
        disc = b * b - 4.0 * a * c
        ok = disc > 0
        t = np.full(dx.shape, np.inf)
        if not ok.any():
            return t, self.surface
        sq = np.sqrt(disc[ok])
        t0 = (-b[ok] - sq) / (2.0 * a[ok])
        t1 = (-b[ok] + sq) / (2.0 * a[ok])
        t0 = np.maximum(t0, 0.0)
        assert block is not None
        u = block.uniform(ok, self.salt)
        s = t0 - np.log(u) / self.mu
        t[ok] = np.where((s < t1) & (t1 > 0), s, np.inf)
        return t, self.surface


class Board(Shape):
    """Two-sided vertical rectangle; the surface depends on the side seen."""

    def __init__(
        self,
        centre: Sequence[float],
        normal_az: float,
        half_w: float,
        half_h: float,
        front: int,
        back: int,
    ):
        self.c = np.asarray(centre, dtype=np.float64)
        self.n = np.array([math.cos(normal_az), math.sin(normal_az), 0.0])
        self.u = np.array([-math.sin(normal_az), math.cos(normal_az), 0.0])
        self.hw, self.hh = half_w, half_h
        self.front, self.back = front, back
        self.bound = (
            float(self.c[0]),
            float(self.c[1]),
            half_w,
            float(self.c[2]) - half_h,
            float(self.c[2]) + half_h,
        )

    def intersect(
        self,
        o: np.ndarray,
        dx: np.ndarray,
        dy: np.ndarray,
        dz: np.ndarray,
        block: RayBlock | None,
    ) -> tuple[np.ndarray, np.ndarray | int]:
        rel = np.asarray(o, dtype=np.float64) - self.c
        s = float(rel @ self.n)
        den = self.n[0] * dx + self.n[1] * dy
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -s / den
        lu = rel[0] * self.u[0] + rel[1] * self.u[1] + t * (self.u[0] * dx + self.u[1] * dy)
        lv = rel[2] + t * dz
        hit = (den != 0) & (t > 0) & (np.abs(lu) <= self.hw) & (np.abs(lv) <= self.hh)
        return np.where(hit, t, np.inf), (self.front if s > 0 else self.back)
