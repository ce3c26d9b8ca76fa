"""Calibrated photos of the simulated city block (test truth for the colour mapping).

:func:`render_city_photo` ray-casts the block's static surfaces (the scanner's
own shapes, :class:`pipeline.sim.scene.Scene`; no pedestrians: a photo cleaned
of passers-by, thesis 2.5) through a :class:`workers.colour_mapping.Camera`, each
pixel centre's ray undistorted as in :mod:`pipeline.sim.camera`. A pixel takes
its surface's material colour without the scanner's colour noise (the ground's
from its pathway region), 8-bit; a ray stopped without a return (a window) takes
the glass colour, a ray that hits nothing the sky's. The porous tree crowns use
counter-based draws per pixel, so a photo and a scan see a crown's leaves at
different places.

:func:`station_cameras` places cameras at a station, looking horizontally in
``n`` directions; :func:`surface_colours` is the noise-free colour of given
points (each one's ray from a viewpoint, e.g. its scan's station), and
:func:`first_hits` the range of the first surface along rays (which points a
camera cannot see).
"""

from __future__ import annotations

import math

import numpy as np

from pipeline.sim.camera import pixel_rays
from pipeline.sim.config import SceneConfig, resolve_config
from pipeline.sim.geometry import ABSORB, RayBlock, salt_of
from pipeline.sim.scene import Scene
from workers.colour_mapping import Camera

__all__ = ["SKY_RGB", "first_hits", "render_city_photo", "station_cameras", "surface_colours"]

SKY_RGB = (185.0, 205.0, 235.0)
_ROWS = 16384  # rays cast at once


def _scene(cfg: SceneConfig) -> Scene:
    return Scene(resolve_config(cfg, {}))


def _cast(scene: Scene, o: np.ndarray, d: np.ndarray, salt: int) -> tuple[np.ndarray, np.ndarray]:
    """First hits (ray parameter, surface; inf and -1 for none) of rays ``o + t d``
    from one point (scene frame), in chunks."""
    n = len(d)
    best_t = np.full(n, np.inf)
    best_s = np.full(n, -1, dtype=np.int64)
    for a in range(0, n, _ROWS):
        b = min(n, a + _ROWS)
        dx, dy, dz = (d[a:b, k][:, None] for k in range(3))
        block = RayBlock(np.arange(a, b), np.arange(1), 1, salt)
        bt, bs = best_t[a:b], best_s[a:b]
        for ob in scene.static:
            t, s = ob.intersect(o, dx, dy, dz, block)
            t = np.asarray(t).reshape(-1)
            m = t < bt
            bt[m] = t[m]
            bs[m] = np.asarray(s).reshape(-1)[m] if isinstance(s, np.ndarray) else s
    return best_t, best_s


def _colours(
    scene: Scene, o: np.ndarray, d: np.ndarray, t: np.ndarray, s: np.ndarray
) -> np.ndarray:
    reg = scene.reg
    mat_rgb = np.array([m[1] for m in reg.materials], dtype=np.float64)
    surf_mat = np.array([x.material for x in reg.surfaces], dtype=np.int64)
    out = np.tile(np.asarray(SKY_RGB), (len(t), 1))
    hit = np.isfinite(t) & (s >= 0)
    mat = np.full(len(t), -1, dtype=np.int64)
    mat[hit] = surf_mat[s[hit]]
    ground = hit & (mat < 0)
    if ground.any():
        p = o + t[ground, None] * d[ground]
        mat[ground] = scene.ground_material(p[:, 0], p[:, 1])[0]
    ok = mat >= 0
    out[ok] = mat_rgb[mat[ok]]
    out[np.isfinite(t) & (s == ABSORB)] = mat_rgb[scene.reg.material("glass")]
    return out


def render_city_photo(cfg: SceneConfig, cam: Camera, *, salt: int = 7) -> np.ndarray:
    """The photo ``cam`` (in the scans' frame, with ``cfg.origin``) takes of the block's
    static surfaces, (H, W, 3) uint8 RGB (module notes)."""
    scene = _scene(cfg)
    o = cam.centre - np.asarray(scene.cfg.origin, dtype=np.float64)
    d = pixel_rays(cam)
    t, s = _cast(scene, o, d, salt_of(scene.cfg.seed, 77, salt))
    rgb = _colours(scene, o, d, t, s)
    return np.clip(np.rint(rgb), 0, 255).astype(np.uint8).reshape(cam.height, cam.width, 3)


def first_hits(cfg: SceneConfig, centre: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """Distance from ``centre`` to the first static surface along the ray to each point
    (scans' frame; inf for none)."""
    scene = _scene(cfg)
    org = np.asarray(scene.cfg.origin, dtype=np.float64)
    o = np.asarray(centre, dtype=np.float64) - org
    v = np.asarray(xyz, dtype=np.float64) - org - o
    d = v / np.linalg.norm(v, axis=1, keepdims=True)
    return _cast(scene, o, d, salt_of(scene.cfg.seed, 78))[0]


def surface_colours(cfg: SceneConfig, centre: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """The noise-free colour (n, 3) float, 8-bit scale, of the surface each ray from
    ``centre`` to a point first hits (scans' frame)."""
    scene = _scene(cfg)
    org = np.asarray(scene.cfg.origin, dtype=np.float64)
    o = np.asarray(centre, dtype=np.float64) - org
    v = np.asarray(xyz, dtype=np.float64) - org - o
    d = v / np.linalg.norm(v, axis=1, keepdims=True)
    t, s = _cast(scene, o, d, salt_of(scene.cfg.seed, 79))
    return _colours(scene, o, d, t, s)


def station_cameras(
    position: np.ndarray,
    *,
    n: int = 4,
    width: int = 320,
    height: int = 240,
    hfov_deg: float = 100.0,
    yaw0_deg: float = 0.0,
    pitch_deg: float = 10.0,
    k1: float = -0.05,
) -> list[Camera]:
    """``n`` cameras at ``position`` looking at yaws ``yaw0 + 360 k / n`` degrees (0: +x,
    counter-clockwise), tilted up by ``pitch`` degrees, with a little barrel
    distortion ``k1``; the horizontal field of view ``hfov`` degrees."""
    c = np.asarray(position, dtype=np.float64)
    f = 0.5 * width / math.tan(math.radians(hfov_deg) / 2)
    cams = []
    for k in range(n):
        yaw = math.radians(yaw0_deg + 360.0 * k / n)
        pitch = math.radians(pitch_deg)
        fwd = np.array(
            [math.cos(yaw) * math.cos(pitch), math.sin(yaw) * math.cos(pitch), math.sin(pitch)]
        )
        right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
        down = np.cross(fwd, right)
        R = np.vstack([right, down, fwd])  # rows: the camera's x (right), y (down), z axes
        cams.append(
            Camera(
                fx=f,
                fy=f,
                cx=(width - 1) / 2,
                cy=(height - 1) / 2,
                width=width,
                height=height,
                k1=k1,
                R=R,
                t=-R @ c,
            )
        )
    return cams
