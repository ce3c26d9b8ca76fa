"""Synthetic calibrated photos of a small known scene (test truth for the colour mapping).

The scene (:class:`PhotoScene`) is a textured wall, the plane ``x = wall_x``
(its colour a smooth function of y and z), with an axis-aligned box in front of
it, of one flat colour. :func:`render_photo` ray-casts it through a
:class:`workers.colour_mapping.Camera` (pixel centres undistorted by fixed-point
iteration, the inverse of OpenCV's distortion model); :func:`scene_points`
samples LIDAR-like points of the wall and of the box's faces with their true
colours; :func:`occluded_by_box` says which points the box hides from a camera.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from workers.colour_mapping import Camera

__all__ = ["PhotoScene", "occluded_by_box", "render_photo", "scene_points", "wall_colour"]


@dataclass(frozen=True)
class PhotoScene:
    """A wall ``x = wall_x`` (|y| <= half_width, 0 <= z <= height) and a box in front."""

    wall_x: float = 10.0
    half_width: float = 6.0
    height: float = 4.0
    box_lo: tuple[float, float, float] = (6.0, -1.0, 0.0)
    box_hi: tuple[float, float, float] = (7.0, 0.5, 1.8)
    box_rgb: tuple[float, float, float] = (230.0, 20.0, 20.0)


def wall_colour(y: np.ndarray, z: np.ndarray) -> np.ndarray:
    """The wall's texture, (n, 3) float in 0..255: smooth waves (green-blue dominant)."""
    r = 60 + 30 * np.sin(2 * np.pi * y / 1.7)
    g = 140 + 50 * np.cos(2 * np.pi * z / 1.1) + 20 * np.sin(2 * np.pi * y / 2.3)
    b = 150 + 40 * np.sin(2 * np.pi * (y + z) / 1.9)
    return np.stack([r, g, b], axis=-1)


def _box_hit(o: np.ndarray, d: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Ray parameter of the first box hit (inf for a miss), rays ``o + t d``."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo - o) / d
        t2 = (hi - o) / d
    tn = np.nanmax(np.minimum(t1, t2), axis=1)
    tf = np.nanmin(np.maximum(t1, t2), axis=1)
    return np.where((tf >= tn) & (tf > 0), np.maximum(tn, 0.0), np.inf)


def _pixel_rays(cam: Camera) -> np.ndarray:
    """Unit world directions of every pixel centre, (H * W, 3), rows first."""
    vv, uu = np.mgrid[0 : cam.height, 0 : cam.width].astype(np.float64)
    xd = ((uu - cam.cx) / cam.fx).ravel()
    yd = ((vv - cam.cy) / cam.fy).ravel()
    x, y = xd.copy(), yd.copy()
    for _ in range(30):  # invert the distortion: x = (x_d - tangential) / radial
        r2 = x * x + y * y
        rad = 1 + r2 * (cam.k1 + r2 * (cam.k2 + r2 * cam.k3))
        dx = 2 * cam.p1 * x * y + cam.p2 * (r2 + 2 * x * x)
        dy = cam.p1 * (r2 + 2 * y * y) + 2 * cam.p2 * x * y
        x, y = (xd - dx) / rad, (yd - dy) / rad
    d = np.c_[x, y, np.ones_like(x)] @ cam.rotation  # R^T applied to row vectors
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def render_photo(cam: Camera, scene: PhotoScene, background: float = 0.0) -> np.ndarray:
    """The photo the camera takes of the scene, (H, W, 3) float32 in 0..255."""
    o = cam.centre
    d = _pixel_rays(cam)
    with np.errstate(divide="ignore", invalid="ignore"):
        tw = (scene.wall_x - o[0]) / d[:, 0]
    pw = o + np.where(np.isfinite(tw), tw, 0)[:, None] * d
    on_wall = (tw > 0) & (np.abs(pw[:, 1]) <= scene.half_width)
    on_wall &= (pw[:, 2] >= 0) & (pw[:, 2] <= scene.height)
    tw = np.where(on_wall, tw, np.inf)
    tb = _box_hit(o, d, np.array(scene.box_lo), np.array(scene.box_hi))
    img = np.full((len(d), 3), background, dtype=np.float64)
    wall = np.isfinite(tw) & (tw < tb)
    img[wall] = wall_colour(pw[wall, 1], pw[wall, 2])
    img[np.isfinite(tb) & (tb <= tw)] = scene.box_rgb
    return img.reshape(cam.height, cam.width, 3).astype(np.float32)


def scene_points(
    scene: PhotoScene, spacing: float = 0.05, margin: float = 0.2
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points of the wall (behind the box too, ``margin`` inside the rendered wall's
    border, where a photo shows the empty background) and of the box's faces that
    face -x, +z, -y and +y; (xyz, true rgb, on the box)."""
    ys = np.arange(-scene.half_width + margin, scene.half_width - margin + 1e-9, spacing)
    zs = np.arange(margin, scene.height - margin + 1e-9, spacing)
    Y, Z = np.meshgrid(ys, zs)
    wall = np.c_[np.full(Y.size, scene.wall_x), Y.ravel(), Z.ravel()]
    lo, hi = np.array(scene.box_lo), np.array(scene.box_hi)
    faces = []
    by = np.arange(lo[1], hi[1] + 1e-9, spacing)
    bz = np.arange(lo[2], hi[2] + 1e-9, spacing)
    bx = np.arange(lo[0], hi[0] + 1e-9, spacing)
    A, B = np.meshgrid(by, bz)
    faces.append(np.c_[np.full(A.size, lo[0]), A.ravel(), B.ravel()])  # front (-x)
    A, B = np.meshgrid(bx, by)
    faces.append(np.c_[A.ravel(), B.ravel(), np.full(A.size, hi[2])])  # top
    A, B = np.meshgrid(bx, bz)
    faces.append(np.c_[A.ravel(), np.full(A.size, lo[1]), B.ravel()])  # side -y
    faces.append(np.c_[A.ravel(), np.full(A.size, hi[1]), B.ravel()])  # side +y
    box = np.concatenate(faces)
    xyz = np.r_[wall, box]
    rgb = np.r_[wall_colour(wall[:, 1], wall[:, 2]), np.tile(scene.box_rgb, (len(box), 1))]
    return xyz, rgb, np.r_[np.zeros(len(wall), bool), np.ones(len(box), bool)]


def occluded_by_box(cam: Camera, scene: PhotoScene, xyz: np.ndarray) -> np.ndarray:
    """Points the box hides from the camera (the segment to the camera crosses the box
    more than 1 cm before the point)."""
    o = cam.centre
    v = xyz - o
    dist = np.linalg.norm(v, axis=1)
    tb = _box_hit(o, v / dist[:, None], np.array(scene.box_lo), np.array(scene.box_hi))
    return tb < dist - 0.01
