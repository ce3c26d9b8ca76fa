"""workers.colour_mapping: colour from calibrated photos onto points (thesis 2.1, 2.5)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.sim.camera import PhotoScene, occluded_by_box, render_photo, scene_points
from workers.colour_mapping import (
    Camera,
    ColourParams,
    add_to_zbuffer,
    cell_colours,
    cell_keys,
    grow_cell_colours,
    lookup_cell_colours,
    map_colours,
    merge_cell_colours,
    sample_photo,
    visible_points,
    zbuffer_near,
    zbuffer_shape,
)
from workers.errors import ParameterError, ShapeError

#: camera axes looking along +x (x_c = -y, y_c = -z, z_c = +x)
LOOK_X = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
SCENE = PhotoScene()


def _camera(centre=(0.0, 0.0, 1.2), distortion=True, yaw: float = 0.0) -> Camera:
    c, s = np.cos(yaw), np.sin(yaw)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])  # turn the view about z
    R = LOOK_X @ Rz.T
    k = dict(k1=-0.1, k2=0.02, p1=0.001, p2=-0.0005, k3=0.001) if distortion else {}
    C = np.asarray(centre, dtype=float)
    return Camera(fx=500, fy=520, cx=319.5, cy=239.5, width=640, height=480, R=R, t=-R @ C, **k)


# ---------------------------------------------------------------- the camera
def test_projection_is_the_pinhole_without_distortion_and_inverts_the_renderer() -> None:
    cam = _camera(distortion=False)
    u, v, z = cam.project(np.array([[10.0, 0.0, 1.2], [10.0, -1.0, 0.2], [-1.0, 0, 0]]))
    assert (u[0], v[0], z[0]) == pytest.approx((319.5, 239.5, 10.0))
    assert (u[1], v[1]) == pytest.approx((319.5 + 50.0, 239.5 + 52.0))
    assert np.isnan(u[2]) and z[2] < 0  # behind the camera
    np.testing.assert_allclose(cam.centre, (0.0, 0.0, 1.2))


def test_bad_camera_values_give_clear_errors() -> None:
    good = dict(fx=500.0, fy=500.0, cx=10.0, cy=10.0, width=20, height=20)
    with pytest.raises(ParameterError, match=r"fx = -1.0 is out of range; valid: a focal"):
        Camera(**{**good, "fx": -1.0})
    with pytest.raises(ParameterError, match="cy = nan must be a finite number"):
        Camera(**{**good, "cy": float("nan")})
    with pytest.raises(ParameterError, match=r"width = 0 is out of range"):
        Camera(**{**good, "width": 0})
    with pytest.raises(ParameterError, match="not a rotation"):
        Camera(**good, R=2 * np.eye(3))
    with pytest.raises(ParameterError, match="det = -1"):
        Camera(**good, R=np.diag([1.0, 1.0, -1.0]))  # a reflection
    with pytest.raises(ParameterError, match="finite 3 x 3"):
        Camera(**good, R=np.eye(2))
    with pytest.raises(ParameterError, match="t = .* 3 finite numbers"):
        Camera(**good, t=(0.0, np.inf, 0.0))
    with pytest.raises(ParameterError, match="k1 = 500.0 is out of range"):
        Camera(**good, k1=500.0)
    with pytest.raises(ParameterError, match="p2 .* out of range"):
        Camera(**good, p2=2.0)
    cam = Camera(**good, R=np.eye(3).tolist())
    with pytest.raises(AttributeError):
        cam.fx = 3.0  # type: ignore[misc]


def test_params_round_trip_and_range_errors() -> None:
    p = ColourParams(zbuffer_cell=6, depth_tolerance=0.1, fill_radius=2.5, fill_cell=0.25)
    assert ColourParams.from_dict(p.to_dict()) == p
    with pytest.raises(ParameterError, match=r"fill_cell = 0"):
        ColourParams(fill_cell=0)
    with pytest.raises(ParameterError, match=r"zbuffer_cell = 0 is out of range"):
        ColourParams(zbuffer_cell=0)


# ---------------------------------------------------------------- the known scene
def test_colour_of_visible_points_and_no_occluder_colour_behind_the_box() -> None:
    cam = _camera()
    photo = render_photo(cam, SCENE)
    xyz, rgb, box = scene_points(SCENE, 0.03)
    hidden = occluded_by_box(cam, SCENE, xyz)
    res = map_colours(xyz, [photo], [cam])
    wall_vis = res.seen & ~box
    assert (hidden & ~box).sum() > 1000
    # no hidden point is coloured from this photo: the box's red never lands behind it
    assert not res.seen[hidden & ~box].any()
    # every wall point the camera sees, away from the box's silhouette, is coloured
    assert res.seen[~box & ~hidden].mean() > 0.97
    err = np.abs(res.rgb[wall_vis] - rgb[wall_vis])
    assert err.mean() < 0.5 and err.max() < 2.0  # grey levels of 0..255
    assert res.unseen == int((~res.seen).sum()) and res.unseen > 0
    assert set(np.unique(res.photo)) == {-1, 0}


def test_the_fill_colours_hidden_wall_near_the_seen_wall_and_never_from_the_box() -> None:
    """Behind the box (3 m in front of the wall) the wall is unseen, a band 2.5 m
    wide: within fill_radius of the seen wall it takes the seen wall's colour,
    farther it stays 0, and no hidden point takes the box's red (no coloured box
    cell is that near)."""
    cam = _camera()
    photo = render_photo(cam, SCENE)
    xyz, rgb, box = scene_points(SCENE, 0.03)
    hidden = occluded_by_box(cam, SCENE, xyz) & ~box
    res = map_colours(xyz, [photo], [cam], params=ColourParams(fill_radius=0.5))
    off = map_colours(xyz, [photo], [cam], params=ColourParams(fill_radius=0.0))
    assert not off.filled.any() and (off.rgb[~off.seen] == 0).all()
    np.testing.assert_array_equal(res.photo, off.photo)  # the fill changes no mapped point
    np.testing.assert_array_equal(res.rgb[res.seen], off.rgb[off.seen])
    assert not (res.filled & res.seen).any()
    f = res.filled & hidden
    assert f.sum() > 500 and (hidden & ~res.filled).sum() > 500  # the middle stays 0
    assert (res.rgb[hidden & ~res.filled] == 0).all()
    assert not (res.rgb[f][:, 0] > 150).any()  # the box's red: none
    # the wall's texture changes by up to 100 levels over half a metre: the fill is an
    # estimate, far nearer the wall's colour than the 0 it replaces
    err = np.abs(res.rgb[f] - rgb[f]).max(axis=1)
    assert np.median(err) < 0.3 * np.median(rgb[f].max(axis=1))
    # each filled point is within fill_radius (+ a cell's diagonal) of a seen point
    from scipy.spatial import cKDTree

    d, _ = cKDTree(xyz[res.seen]).query(xyz[f])
    assert d.max() <= 0.5 + 0.5 * np.sqrt(3) + 1e-9
    wide = map_colours(xyz, [photo], [cam])  # the default, 8 m: the whole band
    assert wide.filled[hidden].all() and not (wide.rgb[hidden][:, 0] > 150).any()


def test_cells_part_by_part_equal_all_at_once_and_grow_ring_by_ring() -> None:
    rng = np.random.default_rng(4)
    xyz = rng.uniform(-3, 3, (500, 3))
    col = rng.uniform(0, 255, (500, 3))
    whole = cell_colours(xyz, col, 0.5)
    parts = merge_cell_colours([cell_colours(xyz[i], col[i], 0.5)
                                for i in np.array_split(np.arange(500), 4)])  # fmt: skip
    np.testing.assert_array_equal(parts.keys, whole.keys)
    np.testing.assert_array_equal(parts.counts, whole.counts)
    np.testing.assert_allclose(parts.sums, whole.sums)
    assert whole.counts.sum() == 500
    # one coloured cell at x in [0, 1); wanted cells along +x: 1 ring a round
    seed = cell_colours(np.array([[0.5, 0.5, 0.5], [0.2, 0.3, 0.1]]),
                        np.array([[10.0, 20.0, 30.0], [30.0, 40.0, 50.0]]), 1.0)  # fmt: skip
    line = np.array([[x + 0.5, 0.5, 0.5] for x in range(1, 5)])
    keys, got = grow_cell_colours(seed, np.unique(cell_keys(line, 1.0)), rounds=2)
    rgb, found = lookup_cell_colours(line, keys, got, 1.0)
    assert found.tolist() == [True, True, False, False]
    np.testing.assert_allclose(rgb[:2], [[20.0, 30.0, 40.0]] * 2)  # the seed cell's mean
    assert (rgb[2:] == 0).all()
    # two coloured neighbours: the mean of both
    two = merge_cell_colours([seed, cell_colours(np.array([[2.5, 0.5, 0.5]]),
                                                 np.array([[60.0, 70.0, 80.0]]), 1.0)])  # fmt: skip
    keys, got = grow_cell_colours(two, cell_keys(line[:1], 1.0), rounds=1)
    np.testing.assert_allclose(lookup_cell_colours(line[:1], keys, got, 1.0)[0],
                               [[40.0, 50.0, 60.0]])  # fmt: skip
    with pytest.raises(ShapeError, match="fill_cell"):
        cell_keys(np.array([[1e6, 0.0, 0.0]]), 0.5)


def test_the_nearest_photo_wins_and_hidden_points_take_the_other_photo() -> None:
    """Photo 0 from the front (the box hides part of the wall), photo 1 from the side
    and farther away: the hidden part takes photo 1; what both see takes photo 0."""
    cams = [_camera(), _camera(centre=(-2.0, 5.0, 1.2), yaw=-0.35)]
    photos = [render_photo(c, SCENE) for c in cams]
    xyz, rgb, box = scene_points(SCENE, 0.03)
    h0, h1 = (occluded_by_box(c, SCENE, xyz) for c in cams)
    res = map_colours(xyz, photos, cams)
    only_1 = h0 & ~h1 & ~box & res.seen
    assert only_1.sum() > 500 and (res.photo[only_1] == 1).all()
    assert not (res.seen & h0 & h1 & ~box).any()
    both = ~box & (res.photo >= 0) & ~h0 & ~h1
    depth = np.stack([c.to_camera(xyz)[:, 2] for c in cams], 1)
    seen_by_both = both & (map_colours(xyz, photos[:1], cams[:1]).seen)
    seen_by_both &= map_colours(xyz, photos[1:], cams[1:]).seen
    assert seen_by_both.sum() > 1000
    nearest = np.argmin(depth[seen_by_both], axis=1)
    assert np.array_equal(res.photo[seen_by_both], nearest)  # the nearer photo wins
    wall = res.seen & ~box
    assert np.abs(res.rgb[wall] - rgb[wall]).mean() < 0.5
    red = res.rgb[wall][:, 0] > 150  # the wall's red channel stays below 95
    assert not red.any()


def test_normals_choose_the_most_frontal_view() -> None:
    cams = [_camera(), _camera(centre=(3.0, 4.0, 1.2), yaw=-0.6)]  # nearer, oblique
    photos = [render_photo(c, SCENE) for c in cams]
    xyz = np.array([[10.0, 3.0, 1.5]])  # seen by both; photo 1 is nearer
    plain = map_colours(xyz, photos, cams)
    assert plain.photo[0] == 1
    frontal = map_colours(xyz, photos, cams, normals=np.array([[-1.0, 0.0, 0.0]]))
    d0 = np.linalg.norm(xyz[0] - cams[0].centre)
    d1 = np.linalg.norm(xyz[0] - cams[1].centre)
    cos1 = abs((xyz[0] - cams[1].centre)[0]) / d1
    assert frontal.photo[0] == (0 if 1.0 / d0 > cos1 / d1 else 1)


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 10_000), st.sampled_from([1000, 5000, 1_000_000]))
def test_result_follows_the_points_and_not_the_chunking(seed: int, chunk: int) -> None:
    cam = _camera()
    photo = render_photo(cam, SCENE)
    xyz, _, _ = scene_points(SCENE, 0.1)
    perm = np.random.default_rng(seed).permutation(len(xyz))
    ref = map_colours(xyz, [photo], [cam])
    got = map_colours(xyz[perm], [photo], [cam], params=ColourParams(chunk_points=chunk))
    np.testing.assert_array_equal(got.seen, ref.seen[perm])
    np.testing.assert_allclose(got.rgb, ref.rgb[perm], atol=1e-4)


def test_points_outside_the_photo_or_behind_are_unseen_and_no_photo_is_allowed() -> None:
    cam = _camera()
    photo = render_photo(cam, SCENE)
    xyz = np.array([[-5.0, 0.0, 1.0], [10.0, 40.0, 1.0], [0.05, 0.0, 1.2]])
    assert not map_colours(xyz, [photo], [cam]).seen.any()
    empty = map_colours(xyz, [], [])
    assert empty.unseen == 3 and (empty.photo == -1).all()


def test_bad_inputs_raise_shape_errors() -> None:
    cam = _camera()
    photo = render_photo(cam, SCENE)
    xyz, _, _ = scene_points(SCENE, 0.2)
    with pytest.raises(ShapeError, match="one camera per photo"):
        map_colours(xyz, [photo, photo], [cam])
    with pytest.raises(ShapeError, match=r"photo 0 has shape \(10, 10, 3\)"):
        map_colours(xyz, [photo[:10, :10]], [cam])
    with pytest.raises(ShapeError, match=r"xyz must have shape \(n, 3\)"):
        map_colours(xyz[:, :2], [photo], [cam])
    with pytest.raises(ShapeError, match="normals"):
        map_colours(xyz, [photo], [cam], normals=np.ones((2, 3)))


# ------------------------------------------------- the passes, one at a time (issue 21.3)
def test_points_beyond_the_distortion_fold_are_not_projected() -> None:
    """Barrel distortion folds back beyond sqrt(1 / (3 |k1|)): a point far outside the
    view (here 75 degrees off axis) would otherwise land inside the image."""
    cam = Camera(fx=134.0, fy=134.0, cx=159.5, cy=119.5, width=320, height=240, k1=-0.05)
    assert cam.max_r2 == pytest.approx(1 / 0.15, rel=1e-3)
    a = np.radians(75.0)
    u, v, _ = cam.project(np.array([[np.sin(a), 0.0, np.cos(a)], [0.1, 0.0, 1.0]]))
    assert np.isnan(u[0]) and np.isnan(v[0])
    assert np.isfinite(u[1])
    assert Camera(fx=1.0, fy=1.0, cx=0.0, cy=0.0, width=2, height=2).max_r2 == np.inf


def test_the_passes_shard_by_shard_equal_map_colours() -> None:
    cams = [_camera(), _camera(centre=(1.0, 2.0, 1.5), yaw=0.3)]
    photos = [render_photo(c, SCENE) for c in cams]
    xyz, _, _ = scene_points(SCENE, 0.1)
    p = ColourParams(max_range=9.5, fill_radius=0.0)
    ref = map_colours(xyz, photos, cams, params=p)
    parts = np.array_split(np.arange(len(xyz)), 3)
    best = np.full(len(xyz), -np.inf)
    photo = np.full(len(xyz), -1)
    rgb = np.zeros((len(xyz), 3), np.float32)
    for m, cam in enumerate(cams):
        zb = np.full(zbuffer_shape(cam, p), np.inf)
        for part in parts:  # the z-buffer of every point, part by part
            add_to_zbuffer(zb, xyz[part], cam, params=p)
        near = zbuffer_near(zb)
        for part in parts:
            idx, u, v, z = visible_points(xyz[part], cam, zb, near, params=p)
            g = part[idx]
            win = 1 / z > best[g]
            best[g[win]] = 1 / z[win]
            photo[g[win]] = m
            rgb[g[win]] = sample_photo(photos[m], u[win], v[win])
    np.testing.assert_array_equal(photo, ref.photo)
    np.testing.assert_allclose(rgb, ref.rgb, atol=1e-4)
    far = np.linalg.norm(xyz - cams[0].centre, axis=1) > 9.5
    assert not (ref.photo[far] == 0).any()  # max_range


def test_a_camera_that_is_not_a_camera_is_named():
    with pytest.raises(ShapeError, match=r"cameras\[0\] must be a Camera, got object"):
        map_colours(np.zeros((3, 3)), [np.zeros((4, 4, 3), np.uint8)], [object()])
