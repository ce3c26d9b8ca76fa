"""Tests of the random layout (pipeline.sim.layout, ``layout = "random"``) and of the
fixed one staying what it was.

The random block is drawn from the layout seed, so a scan of one seed and a scan
of another are different places: the nearest-neighbour label copy that scores
OA ~0.999 between two seeds of the fixed block (memorisation) must fail there.
"""

from __future__ import annotations

import hashlib
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree
from sim_fixtures import ARRAYS, CODE, THESIS_CODES, check_planes

from pipeline.classes import UNCLASSIFIED
from pipeline.sim import SceneConfig, SyntheticScan, city_block_layout, simulate_city_block
from pipeline.sim.scene import Scene

N = 40_000


def _random(layout_seed: int, seed: int = 0, **kw: object) -> SyntheticScan:
    return simulate_city_block(
        n_points=N, seed=seed, layout="random", layout_seed=layout_seed, **kw
    )


def _footprints(layout_seed: int) -> list[np.ndarray]:
    lay = city_block_layout(layout="random", layout_seed=layout_seed)
    return [b.footprint for b in lay.buildings]


def _nn_copy_oa(train: SyntheticScan, test: SyntheticScan) -> float:
    """Overall accuracy of copying the label of the nearest training point."""
    _, idx = cKDTree(train.xyz).query(test.xyz)
    return float(np.mean(train.classification[idx] == test.classification))


def _digest(s: SyntheticScan) -> str:
    h = hashlib.sha256()
    for k in ARRAYS:
        h.update(np.ascontiguousarray(getattr(s, k)).tobytes())
    for p in s.planes:
        row = (p.plane_id, p.normal, p.offset, p.classification, p.name, p.n_points)
        h.update(repr(row).encode())
    return h.hexdigest()[:16]


# ------------------------------------------------------------------ (a) seeds
def test_layout_seed_gives_the_layout() -> None:
    a, b = _footprints(11), _footprints(12)
    assert len(a) != len(b) or not all(np.allclose(p, q) for p, q in zip(a, b, strict=True))
    again = _footprints(11)
    assert len(again) == len(a)
    for p, q in zip(a, again, strict=True):
        np.testing.assert_array_equal(p, q)
    # the plane tables differ, the same layout seed repeats them exactly
    s11, s12 = _random(11), _random(12)
    assert [(p.name, p.normal, p.offset) for p in s11.planes] != [
        (p.name, p.normal, p.offset) for p in s12.planes
    ]
    other_noise = _random(11, seed=5)
    assert [(p.name, p.normal, p.offset) for p in other_noise.planes] == [
        (p.name, p.normal, p.offset) for p in s11.planes
    ]
    np.testing.assert_array_equal(other_noise.station_positions, s11.station_positions)
    assert not np.array_equal(other_noise.xyz[:100], s11.xyz[:100])  # only the noise moved
    # layout_seed absent: the seed draws the layout
    by_seed = city_block_layout(layout="random", seed=11)
    for p, q in zip(
        by_seed.buildings,
        city_block_layout(layout="random", layout_seed=11).buildings,
        strict=True,
    ):
        np.testing.assert_array_equal(p.footprint, q.footprint)


# ------------------------------------------------------------------ (b) truth
@pytest.mark.parametrize("layout_seed", [11, 12, 13])
def test_random_block_truth(layout_seed: int) -> None:
    s = _random(layout_seed)
    assert set(np.unique(s.classification).tolist()) == THESIS_CODES
    counts = np.bincount(s.classification, minlength=256)
    for code in THESIS_CODES:
        assert counts[code] >= 10, code
    assert np.isfinite(s.xyz).all() and np.isfinite(s.range).all()
    check_planes(s)
    names = [p.name for p in s.planes]
    assert len(set(names)) == len(names)
    ground = s.plane("ground").plane_id
    no_plane = np.isin(s.classification, [CODE["vegetation"], CODE["trunk"]])
    assert np.all(s.plane_id[no_plane] == -1)
    planar = np.isin(s.classification, [CODE["pathway"], CODE["terrain"]])
    assert np.all(s.plane_id[planar] == ground)
    assert np.mean(s.plane_id[s.classification == CODE["man-made"]] >= 0) > 0.95
    for p in s.planes:
        if p.name.endswith("/recess") and p.n_points:
            f = s.plane(p.name.removesuffix("/recess"))
            assert math.isclose(p.offset - f.offset, s.config.window_depth, abs_tol=1e-9)
    # every building has its faces and roof in the table, every station sees the block
    for b in s.layout.buildings:
        assert s.planes[b.roof_plane_id].name == f"{b.name}/roof"
        for i, pid in enumerate(b.face_plane_ids):
            assert s.planes[pid].name == f"{b.name}/face{i}"
    assert np.bincount(s.station, minlength=s.config.stations).min() > 0.1 * len(s) / 4


@pytest.mark.parametrize("layout_seed", [11, 12, 13])
def test_random_block_placement(layout_seed: int) -> None:
    scene = Scene(SceneConfig(layout="random", layout_seed=layout_seed))
    lay = scene.layout()
    assert len(lay.buildings) >= 3 and len(lay.trees) >= 3 and len(lay.signboards) >= 1
    assert max(abs(g) for g in lay.ground_slope) <= 0.01
    assert lay.ground_slope != SceneConfig().ground_slope  # drawn, not the fixed one's
    for b in lay.buildings:
        assert np.all(np.abs(b.footprint) <= 57.0)
        inside = b.footprint.mean(axis=0)
        assert scene.ground_material(inside[:1], inside[1:])[1][0] == CODE["terrain"]
    trunks = np.array([t.xy for t in lay.trees])
    assert np.all(scene.ground_material(trunks[:, 0], trunks[:, 1])[1] == CODE["terrain"])
    posts = np.array([sg.post_xy for sg in lay.signboards])
    assert np.all(scene.ground_material(posts[:, 0], posts[:, 1])[1] == CODE["pathway"])
    st_ = lay.stations
    assert len(st_) == SceneConfig().stations
    mat, cls = scene.ground_material(st_[:, 0], st_[:, 1])
    assert np.all(mat == scene.path_materials["road"]) and np.all(cls == CODE["pathway"])


# ------------------------------------------------------------------ (c) property
@settings(max_examples=5, deadline=None)
@given(
    layout_seed=st.integers(0, 2**63 - 1),
    stations=st.integers(1, 9),
    pedestrians=st.booleans(),
)
def test_any_layout_seed_builds_and_scans(
    layout_seed: int, stations: int, pedestrians: bool
) -> None:
    s = simulate_city_block(
        n_points=20_000,
        layout="random",
        layout_seed=layout_seed,
        stations=stations,
        pedestrians=pedestrians,
    )
    assert len(s.station_positions) == stations
    assert np.bincount(s.station, minlength=stations).min() > 0
    assert 15_000 < len(s) < 25_000
    assert set(np.unique(s.classification).tolist()) <= THESIS_CODES | {UNCLASSIFIED}
    assert s.plane_id.max() < len(s.planes)
    assert np.isfinite(s.xyz).all()
    check_planes(s)


# ------------------------------------------------------------------ (d) honest split
def test_nearest_label_copy_fails_across_layouts() -> None:
    fixed = _nn_copy_oa(
        simulate_city_block(n_points=N, seed=1), simulate_city_block(n_points=N, seed=2)
    )
    across = _nn_copy_oa(_random(11, seed=11), _random(12, seed=12))
    print(f"nearest-label copy OA: fixed seed 1 -> 2 {fixed:.4f}, random 11 -> 12 {across:.4f}")
    assert fixed > 0.99  # the fixed block only memorises
    assert across < 0.8 and across < fixed - 0.2


# ------------------------------------------------------------------ (e) fixed unchanged
def test_fixed_layout_is_unchanged() -> None:
    # digests of the scans made before the layout became a Plan (commit 8a2befa)
    walkers = simulate_city_block(n_points=20_000, seed=3, pedestrians=True)
    assert _digest(walkers) == "93fbd60a95908723"
    assert _digest(simulate_city_block(n_points=20_000, seed=0)) == "cc6e83afcc40951a"
    # layout_seed does not touch the fixed layout
    explicit = simulate_city_block(n_points=20_000, seed=0, layout="fixed", layout_seed=7)
    assert _digest(explicit) == "cc6e83afcc40951a"
