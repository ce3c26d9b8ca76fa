"""The layout of the synthetic city block: ground, buildings, trees, signs, pedestrians.

A block of 120 m x 120 m (local metric frame, x east, y north, z up;
:attr:`SceneConfig.origin` is added to every output coordinate). What it holds
is a :class:`~pipeline.sim.layout.Plan`: the fixed hand-made block by default
(``layout = "fixed"``), or one drawn from the layout seed (``layout =
"random"``, the ranges in :mod:`pipeline.sim.layout`); :class:`Scene` builds
either with the same builders (:meth:`Scene._add_prism`, ``_add_tree``,
``_add_sign``), so both get their truth the same way. The fixed block is built
to exercise these thesis sections (a random block has the same kinds of
objects, without the staged occlusion):

* ch. 2 (occlusion removal): with ``pedestrians=True`` every station is scanned
  twice (two "times"); pedestrians walk between the two scans, constrained so
  that for every ray direction the return with the greatest range is the
  background (the thesis's rule for LIDAR scans taken from the same station);
* ch. 4-5 (super-voxels, mCRF classes): the five classes of the thesis with
  their LAS codes from :mod:`pipeline.classes` -- vegetation 5 (tree crowns),
  trunk 64, man-made 6 (facades, window panes, signboards and their posts),
  pathway 11 (road, sidewalks, a footpath), terrain 2 (grass); pedestrians are
  clutter and keep ASPRS 1 (unclassified);
* ch. 5-6 (RANSAC plane patches, modified IGMM): every planar surface has a
  plane id and an exact plane in the table; the scene holds box buildings
  rotated by non-axis angles, window panes recessed behind their facades, a
  10-sided polygonal building whose sides are separate planes (the thesis's
  "cylinder-like building") and a facade split in two by a tree's occlusion
  (``building0/face0`` behind ``tree0`` as seen from station 0).

Geometry:

* ground: one gently sloped plane ``z = gx x + gy y`` (one plane id, although its
  points are pathway or terrain by region) over the square ``|x|, |y| <= 60 m``;
* buildings are convex vertical prisms (boxes and a decagon). Windows are
  rectangular holes in a facade; a ray through a hole hits the window pane, a
  plane ``window_depth`` behind the facade (one plane id per facade,
  ``"<building>/faceK/recess"``, since all panes of a facade are one geometric
  plane; the reveals are not modelled). Roofs are planes in the table but a
  scanner below them never sees them;
* grass (``grass_roughness`` > 0) is the ground plane plus a height field
  (:class:`GrassField`) and a per-return blade term; a return on grass is moved
  vertically by them (not cast again: they are centimetres), its plane id stays
  the ground's;
* tree crowns are ellipsoidal participating media of density
  ``crown_density``; trunks and posts are solid vertical cylinders;
* signboards are two-sided rectangles (blue front, white back) on a post.

:class:`Scene` builds the shapes of :mod:`pipeline.sim.geometry` with a
registry of their surfaces, planes and materials; :func:`city_block_layout`
gives the layout alone, without casting rays.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.classes import CLASSES, UNCLASSIFIED
from pipeline.sim.config import SceneConfig, resolve_config
from pipeline.sim.geometry import (
    ABSORB,
    Board,
    Crown,
    Cylinder,
    Ground,
    Prism,
    Shape,
    salt_of,
    window_grid,
)
from pipeline.sim.layout import (
    EXTENT,
    PathSpec,
    Plan,
    PrismSpec,
    SignSpec,
    TreeSpec,
    fixed_plan,
    random_plan,
)
from pipeline.sim.truth import (
    BuildingTruth,
    PedestrianTruth,
    SceneLayout,
    SignboardTruth,
    TreeTruth,
)

__all__ = ["Scene", "city_block_layout"]

_CODE = {c.name: c.las_code for c in CLASSES}
VEGETATION = _CODE["vegetation"]
TRUNK = _CODE["trunk"]
MAN_MADE = _CODE["man-made"]
PATHWAY = _CODE["pathway"]
TERRAIN = _CODE["terrain"]

_EXTENT = EXTENT  # half side of the ground square, metres
# pedestrians are cylinders from this height above the ground: feet, which are
# within range noise of the ground, would defeat the greater-range rule
_PED_CLEARANCE = 0.15


# ------------------------------------------------------------------ materials
# name: (RGB 8-bit, noise multiplier, reflectance 0..1)
_MATERIALS: dict[str, tuple[tuple[int, int, int], float, float]] = {
    "road": ((78, 78, 84), 1.0, 0.12),
    "sidewalk": ((168, 162, 152), 1.0, 0.30),
    "footpath": ((186, 164, 128), 1.5, 0.32),
    "grass": ((86, 140, 60), 2.0, 0.45),
    "crown": ((52, 112, 44), 2.5, 0.50),
    "trunk": ((96, 70, 50), 1.5, 0.25),
    "brick": ((162, 72, 52), 1.2, 0.30),
    "plaster": ((226, 214, 190), 1.0, 0.65),
    "concrete": ((172, 172, 166), 1.0, 0.45),
    "sandstone": ((206, 178, 128), 1.0, 0.50),
    "panel": ((118, 134, 152), 1.0, 0.40),
    "darkbrick": ((128, 58, 44), 1.2, 0.28),
    "white": ((238, 238, 232), 0.7, 0.70),
    "glass": ((55, 70, 86), 0.5, 0.06),
    "board_front": ((25, 80, 180), 0.7, 0.85),
    "board_back": ((216, 216, 216), 0.5, 0.60),
    "metal": ((130, 130, 136), 0.7, 0.35),
}


@dataclass(frozen=True)
class _Surface:
    name: str
    classification: int
    plane_id: int
    material: int  # index into the material list, -1: ground (by region)


@dataclass
class _Registry:
    """Surfaces, planes and materials of one scene, filled by the layout builder."""

    surfaces: list[_Surface]
    planes: list[tuple[np.ndarray, float, int, str]]
    materials: list[tuple[str, tuple[int, int, int], float, float]]

    def material(self, name: str) -> int:
        for i, m in enumerate(self.materials):
            if m[0] == name:
                return i
        rgb, noise, refl = _MATERIALS[name]
        self.materials.append((name, rgb, noise, refl))
        return len(self.materials) - 1

    def plane(self, normal: np.ndarray, d: float, cls: int, name: str) -> int:
        n = np.asarray(normal, dtype=np.float64)
        norm = float(np.linalg.norm(n))
        self.planes.append((n / norm, float(d) / norm, cls, name))
        return len(self.planes) - 1

    def surface(self, name: str, cls: int, plane_id: int, material: int) -> int:
        self.surfaces.append(_Surface(name, cls, plane_id, material))
        return len(self.surfaces) - 1


def _ground_z(slope: tuple[float, float], x: Any, y: Any) -> Any:
    return slope[0] * np.asarray(x) + slope[1] * np.asarray(y)


GRASS_WAVES = 16  # plane waves of the grass height field
GRASS_WAVELENGTHS = (0.2, 3.0)  # metres, log-uniform
GRASS_FIELD_SHARE = 0.7  # of the variance; the rest is per return (blades)


@dataclass(frozen=True)
class GrassField:
    """The grass's height above the ground plane: a sum of plane waves.

    ``h(x, y) = a sum_k cos(k_k . (x, y) + phi_k)`` with ``GRASS_WAVES`` waves of
    log-uniform wavelengths in ``GRASS_WAVELENGTHS``, uniform directions and
    phases, drawn from the layout seed (so every scan of a block sees the same
    surface), scaled to an RMS of ``sqrt(GRASS_FIELD_SHARE) * rms``.
    """

    k: np.ndarray  # (K, 2) wave vectors, rad / m
    phase: np.ndarray  # (K,)
    amplitude: float

    @classmethod
    def draw(cls, seed: int, rms: float) -> GrassField:
        rng = np.random.default_rng([seed, 7])
        lo, hi = np.log(GRASS_WAVELENGTHS[0]), np.log(GRASS_WAVELENGTHS[1])
        lam = np.exp(rng.uniform(lo, hi, GRASS_WAVES))
        ang = rng.uniform(0.0, 2 * math.pi, GRASS_WAVES)
        k = (2 * math.pi / lam)[:, None] * np.c_[np.cos(ang), np.sin(ang)]
        phase = rng.uniform(0.0, 2 * math.pi, GRASS_WAVES)
        # a sum of K unit cosines of random phase has variance K / 2
        amp = rms * math.sqrt(GRASS_FIELD_SHARE) / math.sqrt(GRASS_WAVES / 2)
        return cls(k, phase, amp)

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        arg = np.multiply.outer(x, self.k[:, 0]) + np.multiply.outer(y, self.k[:, 1])
        return self.amplitude * np.cos(arg + self.phase).sum(axis=-1)


class Scene:
    """Layout + registry + ray-castable objects of one configuration.

    ``plan`` (default: the configuration's fixed or random block) is what the
    scene holds; :mod:`pipeline.sim.city` passes a city's plan.
    """

    def __init__(self, cfg: SceneConfig, plan: Plan | None = None) -> None:
        self.cfg = cfg
        if plan is None:
            plan = fixed_plan(cfg) if cfg.layout == "fixed" else random_plan(cfg)
        self.slope = plan.slope
        self.paths = plan.paths
        g = plan.slope
        reg = _Registry([], [], [])
        self.reg = reg
        self.static: list[Shape] = []
        # ground: one plane; its surface's material is resolved by region later
        gid = reg.plane(np.array([-g[0], -g[1], 1.0]), 0.0, TERRAIN, "ground")
        self.ground_surface = reg.surface("ground", TERRAIN, gid, -1)
        self.static.append(Ground(g, _EXTENT, self.ground_surface, bounds=plan.bounds))
        self.path_materials = {
            name: reg.material(name) for name in ("road", "sidewalk", "footpath", "grass")
        }
        seed = cfg.effective_layout_seed if cfg.layout == "random" else 0
        self.grass = GrassField.draw(seed, cfg.grass_roughness) if cfg.grass_roughness else None
        self._glass = reg.material("glass")
        self.buildings = [self._add_prism(spec) for spec in plan.prisms]
        self.trees: list[TreeTruth] = []
        self._m_trunk, self._m_crown = reg.material("trunk"), reg.material("crown")
        for tree in plan.trees:
            self.trees.append(self._add_tree(tree))
        self._m_front, self._m_back = reg.material("board_front"), reg.material("board_back")
        self._m_metal = reg.material("metal")
        self.signs = [self._add_sign(sign) for sign in plan.signs]
        st = plan.sites
        zs = _ground_z(g, st[:, 0], st[:, 1]) + cfg.station_height
        self.stations = np.c_[st, zs]
        self.pedestrians: list[PedestrianTruth] = []
        self.ped_objects: list[list[Shape]] = [[] for _ in range(cfg.n_times)]
        if cfg.pedestrians:
            self._place_pedestrians()

    # ------------------------------------------------------------ builders
    def _add_prism(self, spec: PrismSpec) -> BuildingTruth:
        """A building: face, recess (window pane) and roof planes, the prism itself."""
        reg, g, cfg = self.reg, self.slope, self.cfg
        name, verts, h, win = spec.name, spec.verts, spec.height, spec.windows
        m = reg.material(spec.material)
        centre = verts.mean(axis=0)
        z_ref = float(_ground_z(g, centre[0], centre[1]))
        z_base = float(np.min(_ground_z(g, verts[:, 0], verts[:, 1]))) - 1.0
        z_top = z_ref + h
        prism = Prism(verts, z_base, z_top, [], -1)
        face_ids, recess_ids, side_s, inner_s = [], [], [], []
        for i in range(len(verts)):
            n = np.array([prism.nx[i], prism.ny[i], 0.0])
            pid = reg.plane(n, prism.d[i], MAN_MADE, f"{name}/face{i}")
            face_ids.append(pid)
            side_s.append(reg.surface(f"{name}/face{i}", MAN_MADE, pid, m))
            has = False
            if win is not None:
                _, nc, nr = window_grid(float(prism.length[i]), h, win)
                has = nc > 0 and nr > 0
            if has:
                rid = reg.plane(
                    n, prism.d[i] + cfg.window_depth, MAN_MADE, f"{name}/face{i}/recess"
                )
                recess_ids.append(rid)
                inner_s.append(reg.surface(f"{name}/face{i}/recess", MAN_MADE, rid, self._glass))
                prism.windows[i] = win
            else:
                recess_ids.append(-1)
                inner_s.append(ABSORB)
        roof = reg.plane(np.array([0.0, 0.0, 1.0]), -z_top, MAN_MADE, f"{name}/roof")
        prism.side_surfaces = np.asarray(side_s, dtype=np.int32)
        prism.top_surface = reg.surface(f"{name}/roof", MAN_MADE, roof, m)
        prism.z_ref = z_ref
        if any(w is not None for w in prism.windows):
            prism.inner = Prism(verts, z_base, z_top, inner_s, ABSORB, inset=cfg.window_depth)
        self.static.append(prism)
        return BuildingTruth(
            name, verts.copy(), z_base, z_top, tuple(face_ids), tuple(recess_ids), roof
        )

    def _add_tree(self, spec: TreeSpec) -> TreeTruth:
        """A trunk cylinder and an ellipsoidal crown (no planes)."""
        reg = self.reg
        name, (x, y), r, ch = spec.name, spec.xy, spec.trunk_radius, spec.crown_height
        axes = spec.crown_axes
        z = float(_ground_z(self.slope, x, y))
        s_trunk = reg.surface(f"{name}/trunk", TRUNK, -1, self._m_trunk)
        s_crown = reg.surface(f"{name}/crown", VEGETATION, -1, self._m_crown)
        self.static.append(Cylinder(x, y, r, z - 0.5, z + ch, s_trunk))
        crown = Crown((x, y, z + ch), axes, self.cfg.crown_density, s_crown)
        crown.salt = salt_of(len(self.trees), 7)
        self.static.append(crown)
        return TreeTruth(name, (x, y), r, (z - 0.5, z + ch), (x, y, z + ch), axes)

    def _add_sign(self, spec: SignSpec) -> SignboardTruth:
        """A two-sided board (one plane) on a post."""
        reg = self.reg
        name, (x, y), w, h, bottom = spec.name, spec.xy, spec.width, spec.height, spec.bottom
        z = float(_ground_z(self.slope, x, y))
        ang = math.radians(spec.azimuth)
        n = np.array([math.cos(ang), math.sin(ang), 0.0])
        centre = (x, y, z + bottom + h / 2)
        pid = reg.plane(n, -float(n @ np.asarray(centre)), MAN_MADE, f"{name}/board")
        front = reg.surface(f"{name}/board/front", MAN_MADE, pid, self._m_front)
        back = reg.surface(f"{name}/board/back", MAN_MADE, pid, self._m_back)
        self.static.append(Board(centre, ang, w / 2, h / 2, front, back))
        post = reg.surface(f"{name}/post", MAN_MADE, -1, self._m_metal)
        self.static.append(Cylinder(x, y, 0.05, z - 0.5, z + bottom, post))
        return SignboardTruth(
            name, centre, (float(n[0]), float(n[1]), 0.0), w, h, pid, (x, y), 0.05
        )

    # ------------------------------------------------------------ pedestrians
    def _place_pedestrians(self) -> None:
        """Random walks on the pathways, constrained so that the greater-range rule holds.

        A pedestrian is accepted when, at every time, it keeps clear of the
        stations and posts, no low tree crown lies between it and a station,
        and for every station the azimuths it covers at one time are free of
        every pedestrian (itself included) at any other time. Then a ray that
        hits a pedestrian in one scan hits the static background, which lies
        farther, in the others.
        """
        cfg, g = self.cfg, self.slope
        rng = np.random.default_rng([cfg.seed, 3])
        T = cfg.n_times
        st = self.stations
        crowns = [t for t in self.trees if t.crown_centre[2] - t.crown_axes[2] < 2.2]
        c_ctr = np.array([t.crown_centre for t in crowns]).reshape(-1, 1, 1, 3)
        c_ax = np.array([t.crown_axes for t in crowns]).reshape(-1, 1, 1, 3) * 1.1
        posts = np.array([s.post_xy for s in self.signs]).reshape(-1, 2)
        frac = np.linspace(0.0, 1.0, 48)[None, :, None]
        acc_az: list[np.ndarray] = []  # (S, T) centre azimuths of accepted pedestrians
        acc_half: list[np.ndarray] = []
        for _ in range(cfg.n_pedestrians):
            placed = None
            for _attempt in range(400):
                p0 = rng.uniform(-54.0, 54.0, 2)
                heading = rng.uniform(0.0, 2 * math.pi)
                r = float(rng.uniform(0.2, 0.28))
                h = float(rng.uniform(1.55, 1.9))
                step = np.array([math.cos(heading), math.sin(heading)]) * cfg.pedestrian_step
                xy = p0 + np.arange(T)[:, None] * step
                if np.any(np.abs(xy) > _EXTENT - 3.0):
                    continue
                if np.any(self.ground_material(xy[:, 0], xy[:, 1])[1] != PATHWAY):
                    continue
                d_st = np.hypot(xy[:, None, 0] - st[None, :, 0], xy[:, None, 1] - st[None, :, 1])
                if d_st.min() < 2.5:
                    continue
                if (
                    len(posts)
                    and np.hypot(*(xy[:, None] - posts[None]).transpose(2, 0, 1)).min() < 0.9
                ):
                    continue
                az = np.arctan2(xy[None, :, 1] - st[:, None, 1], xy[None, :, 0] - st[:, None, 0])
                half = np.arcsin(np.minimum(1.0, (r + 0.05) / d_st.T)) + math.radians(0.3)
                if not _walk_disjoint(az, half, acc_az, acc_half):
                    continue
                if crowns:
                    # segments station -> pedestrian top, sampled: (S*T, 48, 3)
                    a = np.repeat(st, T, axis=0)[:, None, :]
                    top = np.c_[np.tile(xy, (len(st), 1)), np.full(len(st) * T, h)]
                    seg = a + frac * (top[:, None, :] - a)
                    q = (seg[None] - c_ctr) / c_ax
                    if np.any(np.einsum("...i,...i->...", q, q) < 1.0):
                        continue
                placed = (xy, r, h, az, half)
                break
            if placed is None:
                continue
            xy, r, h, az, half = placed
            acc_az.append(az)
            acc_half.append(half)
            name = f"pedestrian{len(self.pedestrians)}"
            c3 = rng.integers(30, 230, size=3)
            self.reg.materials.append((name, (int(c3[0]), int(c3[1]), int(c3[2])), 1.0, 0.3))
            surf = self.reg.surface(name, UNCLASSIFIED, -1, len(self.reg.materials) - 1)
            for t in range(T):
                z = float(_ground_z(g, xy[t, 0], xy[t, 1]))
                self.ped_objects[t].append(
                    Cylinder(xy[t, 0], xy[t, 1], r, z + _PED_CLEARANCE, z + h, surf)
                )
            self.pedestrians.append(PedestrianTruth(name, r, h, xy))

    # ----------------------------------------------------------------- layout
    def layout(self) -> SceneLayout:
        return SceneLayout(
            tuple(self.buildings),
            tuple(self.trees),
            tuple(self.signs),
            tuple(self.pedestrians),
            self.stations.copy(),
            self.slope,
            _EXTENT,
            self.cfg.origin,
        )

    def ground_material(
        self, x: np.ndarray, y: np.ndarray, paths: Sequence[PathSpec] | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Material index and class of ground points from the pathway regions
        (``paths``, default the scene's: later regions win; grass elsewhere)."""
        mat = np.full(x.shape, self.path_materials["grass"], dtype=np.int32)
        cls = np.full(x.shape, TERRAIN, dtype=np.uint8)
        for (cx, cy), hl, hw, ang, name in self.paths if paths is None else paths:
            a = math.radians(ang)
            u = (x - cx) * math.cos(a) + (y - cy) * math.sin(a)
            v = -(x - cx) * math.sin(a) + (y - cy) * math.cos(a)
            m = (np.abs(u) <= hl) & (np.abs(v) <= hw)
            mat[m] = self.path_materials[name]
            cls[m] = PATHWAY
        return mat, cls


def _walk_disjoint(
    az: np.ndarray, half: np.ndarray, acc_az: list[np.ndarray], acc_half: list[np.ndarray]
) -> bool:
    """True if azimuth intervals (S, T) at time t miss those at every other time."""
    T = az.shape[1]
    if T < 2:
        return True
    others_az = [az, *acc_az]
    others_half = [half, *acc_half]
    for oa, oh in zip(others_az, others_half, strict=True):
        d = np.abs((az[:, :, None] - oa[:, None, :] + math.pi) % (2 * math.pi) - math.pi)
        clash = d <= half[:, :, None] + oh[:, None, :]
        clash &= ~np.eye(T, dtype=bool)[None]
        if clash.any():
            return False
    return True


def city_block_layout(config: SceneConfig | None = None, **overrides: Any) -> SceneLayout:
    """The objects of the synthetic block (local frame), without casting rays.

    Parameters are those of :func:`simulate_city_block`; only ``layout``,
    ``layout_seed``, ``stations``, ``station_height``, ``ground_slope``,
    ``pedestrians``, ``n_pedestrians``, ``pedestrian_step``,
    ``scans_per_station`` and ``seed`` matter here.
    """
    return Scene(resolve_config(config, overrides)).layout()
