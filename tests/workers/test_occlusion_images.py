"""workers.occlusion_images: Herley's method with boundary separation (thesis 2.5)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.sim.photos import planted_photos
from workers.errors import ParameterError, ShapeError
from workers.occlusion_images import (
    CONSENSUS,
    PREVIOUS,
    UNRESOLVED,
    OcclusionParams,
    _merge_short,
    _runs,
    remove_occlusions,
)

EXACT = OcclusionParams(min_hole=0.0)  # no small-hole opening: every hole is kept


def _background(h: int, w: int, seed: int = 0) -> np.ndarray:
    """A smooth colour gradient with a little texture, uint8 (H, W, 3)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    bg = np.stack([60 + 3 * xx, 90 + 2 * yy, 140 + xx + yy], -1).astype(float)
    return np.clip(bg + rng.normal(0, 1.0, bg.shape), 0, 255).astype(np.uint8)


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    return float(10 * np.log10(255.0**2 / np.mean((a.astype(float) - b) ** 2)))


# ---------------------------------------------------------------- parameters
def test_params_round_trip_and_range_errors() -> None:
    p = OcclusionParams(alpha=7.5, separation=False, vote=False, vote_tolerance=12.0)
    assert OcclusionParams.from_dict(p.to_dict()) == p
    with pytest.raises(ParameterError, match="vote_tolerance"):
        OcclusionParams(vote_tolerance=0)
    with pytest.raises(ParameterError, match=r"alpha = -1.*valid"):
        OcclusionParams(alpha=-1)
    with pytest.raises(ParameterError, match="min_hole"):
        OcclusionParams(min_hole=120)


# ---------------------------------------------------------------- tiny inputs
def test_one_occluder_in_one_of_two_images_is_filled_from_the_other() -> None:
    bg = _background(16, 20)
    a, b = bg.copy(), bg.copy()
    a[4:10, 5:11] = (250, 10, 10)  # a red block in image 0
    r = remove_occlusions([a, b], params=EXACT)
    assert np.array_equal(r.image[4:10, 5:11], b[4:10, 5:11])
    assert np.all(r.source[4:10, 5:11] == 1)
    assert (r.holes > 0).sum() == 36
    assert not r.unresolved.any()
    (hole,) = r.hole_list
    assert hole.box == (5, 4, 6, 6) and hole.area == 36
    assert hole.herley == 1 and hole.discontinuity[1] < hole.discontinuity[0]
    assert [s.image for s in hole.sub_holes] == [1]
    # outside the hole the consensus is the mean of the two (identical) images
    out = r.holes == 0
    assert np.array_equal(r.image[out], bg[out])


def test_brightness_alone_splits_a_grey_coat_from_grey_pavement() -> None:
    grey = np.full((12, 12, 3), 120, np.uint8)
    other = grey.copy()
    other[3:8, 3:8] = 60  # same chromaticity (grey), darker: normalised RGB agrees
    r = remove_occlusions([grey, other], params=EXACT)
    assert (r.holes > 0).sum() == 25
    r2 = remove_occlusions([grey, other], params=OcclusionParams(min_hole=0, brightness=100))
    assert (r2.holes > 0).sum() == 0  # brightness test off in effect: nRGB alone agrees


def test_chromaticity_splits_equal_brightness() -> None:
    a = np.full((12, 12, 3), 120, np.uint8)
    b = a.copy()
    b[3:8, 3:8] = (150, 120, 90)  # same mean brightness, another hue
    r = remove_occlusions([a, b], params=EXACT)
    assert (r.holes > 0).sum() == 25
    r2 = remove_occlusions([a, b], params=OcclusionParams(min_hole=0, alpha=50))
    assert (r2.holes > 0).sum() == 0


def test_small_holes_are_filled_and_do_not_move_other_boundaries() -> None:
    bg = _background(40, 50)
    ims = [bg.copy() for _ in range(3)]
    ims[0][5, 5] = (0, 250, 0)  # a one-pixel speck in image 0 ...
    ims[1][5, 5] = (250, 0, 250)  # ... and another in image 1: a hole of one pixel
    ims[0][20:32, 20:30] = (250, 250, 0)
    ims[1][20:32, 20:30] = (0, 0, 250)  # a big hole, occluded in two images
    p = OcclusionParams(min_hole=0.5)  # 10 pixels of 2000
    r = remove_occlusions(
        ims,
        params=p,
    )
    assert r.source[5, 5] != 0 and r.holes[5, 5] == 0
    big = r.holes > 0
    assert big.sum() == 120 and big[20:32, 20:30].all()  # its boundary where it was
    assert np.array_equal(r.image[20:32, 20:30], ims[2][20:32, 20:30])


def test_greyscale_and_16_bit_keep_shape_and_dtype() -> None:
    bg = (_background(14, 18)[..., 1].astype(np.uint16) * 257).astype(np.uint16)
    a, b = bg.copy(), bg.copy()
    a[3:9, 4:10] = 65000
    r = remove_occlusions([a, b], params=EXACT)
    assert r.image.shape == bg.shape and r.image.dtype == np.uint16
    assert np.array_equal(r.image[3:9, 4:10], bg[3:9, 4:10])


def test_input_errors_name_what_is_wrong() -> None:
    a = np.zeros((10, 10, 3), np.uint8)
    with pytest.raises(ShapeError, match="got 1 image"):
        remove_occlusions([a])
    with pytest.raises(ShapeError, match=r"images\[1\] is \(10, 12, 3\)"):
        remove_occlusions([a, np.zeros((10, 12, 3), np.uint8)])
    with pytest.raises(ShapeError, match="dtype float64"):
        remove_occlusions([a.astype(float), a.astype(float)])


# ---------------------------------------------------------------- boundary separation
def _touching(h: int = 60, w: int = 80) -> tuple[list[np.ndarray], np.ndarray]:
    """Two occluders that touch along a line, one in each image: every pixel seen."""
    bg = _background(h, w, 1)
    a, b = bg.copy(), bg.copy()
    rng = np.random.default_rng(3)
    a[15:45, 20:40] = np.clip(rng.normal((200, 40, 40), 6, (30, 20, 3)), 0, 255)
    b[15:45, 40:60] = np.clip(rng.normal((40, 200, 40), 6, (30, 20, 3)), 0, 255)
    return [a, b], bg


def test_separation_fills_touching_occluders_that_herley_cannot() -> None:
    ims, bg = _touching()
    sep = remove_occlusions(ims)
    herley = remove_occlusions(ims, params=OcclusionParams(separation=False))
    err = lambda r: int((np.abs(r.image.astype(int) - bg).max(axis=2) > 10).sum())  # noqa: E731
    assert err(sep) < 0.1 * err(herley)
    assert err(herley) >= 600  # one occluder of 600 pixels is left by Herley
    (hole,) = sep.hole_list
    assert sorted(s.image for s in hole.sub_holes) == [0, 1]
    assert not sep.unresolved.any()  # every pixel was seen once
    assert np.all(sep.source[15:45, 22:38] == 1) and np.all(sep.source[15:45, 42:58] == 0)


def test_a_region_occluded_in_every_image_is_reported() -> None:
    bg = _background(50, 60, 2)
    ims = [bg.copy() for _ in range(3)]
    for i, col in enumerate([(250, 0, 0), (0, 250, 0), (0, 0, 250)]):
        ims[i][10:30, 20:35] = col  # the same place, another colour each time
    ims[1][35:45, 5:15] = (255, 255, 255)  # and one seen in two images
    r = remove_occlusions(ims, params=EXACT)
    assert r.unresolved[10:30, 20:35].all()
    assert not r.unresolved[35:45, 5:15].any()
    (reg,) = r.unresolved_regions
    assert reg.box == (20, 10, 15, 20) and reg.area == 300 and reg.image == UNRESOLVED


def _overlapping(h: int = 48, w: int = 56) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    """Two occluders, one in each image, overlapping diagonally: their common part
    (rows 18..29, columns 20..27) was never seen and meets the hole's contour at
    two corners only. Returns the images, the background and that lens."""
    bg = _background(h, w, 6)
    rng = np.random.default_rng(7)
    a, b = bg.copy(), bg.copy()
    a[8:30, 8:28] = np.clip(rng.normal((210, 50, 40), 6, (22, 20, 3)), 0, 255)
    b[18:40, 20:40] = np.clip(rng.normal((40, 60, 200), 6, (22, 20, 3)), 0, 255)
    lens = np.zeros((h, w), bool)
    lens[18:30, 20:28] = True
    return [a, b], bg, lens


@pytest.mark.parametrize("params", [OcclusionParams(), EXACT])
def test_the_lens_of_two_overlapping_occluders_is_reported(params: OcclusionParams) -> None:
    ims, _bg, lens = _overlapping()
    r = remove_occlusions(ims, params=params)
    assert r.unresolved[lens].mean() >= 0.9
    assert not r.unresolved[~lens].any()  # what one image saw is not reported
    (reg,) = r.unresolved_regions
    x, y, w, h = reg.box
    assert abs(x - 20) <= 1 and abs(y - 18) <= 1 and abs(w - 8) <= 1 and abs(h - 12) <= 1
    # reported, not refilled: each side keeps the image of its sub-hole
    assert set(np.unique(r.source[lens]).tolist()) <= {0, 1}
    (hole,) = r.hole_list
    assert sorted(s.image for s in hole.sub_holes) == [UNRESOLVED, 0, 1]
    # the parts seen once come from the image that saw them
    assert np.all(r.source[10:16, 10:26] == 1) and np.all(r.source[32:38, 22:38] == 0)


def test_a_lens_seen_by_a_third_image_is_filled_from_it_and_not_reported() -> None:
    ims, bg, lens = _overlapping()
    r = remove_occlusions([*ims, bg.copy()], params=EXACT)
    assert not r.unresolved.any() and not r.unresolved_regions
    assert np.abs(r.image[lens].astype(int) - bg[lens]).max() <= 3
    assert np.all(r.source[lens] == 2)


def test_two_at_a_time_removes_a_passer_by_seen_twice_at_one_place() -> None:
    """A man standing still in images 0 and 2 (the same pixels): the pairs (0, 1) and
    then (result, 2) remove him; one consensus of all keeps him (0 and 2 agree)."""
    bg = _background(40, 40, 4)
    ims = [bg.copy() for _ in range(3)]
    man = np.clip(np.random.default_rng(5).normal(70, 5, (16, 8, 3)), 0, 255)
    ims[0][10:26, 15:23] = man
    ims[2][10:26, 15:23] = man
    chain = remove_occlusions(ims, params=EXACT)
    once = remove_occlusions(ims, params=OcclusionParams(min_hole=0, chain=False))
    assert np.abs(chain.image[10:26, 15:23].astype(int) - bg[10:26, 15:23]).max() <= 3
    assert np.abs(once.image[10:26, 15:23].astype(int) - bg[10:26, 15:23]).max() > 20
    assert {h.stage for h in chain.hole_list} == {1, 2}
    assert any(h.images == (PREVIOUS, 2) for h in chain.hole_list)
    # images 0 and 2 are a majority there, but their man is not continuous with
    # his surroundings while the chain's background is: the vote keeps the chain
    assert not chain.majority[10:26, 15:23].any()


def test_the_majority_mends_a_speck_the_chain_halves_twice() -> None:
    """A speck in image 0 small enough for the small-hole filter: two at a time it
    becomes the mean of 0 and 1, then of that and 2 (a quarter of it is left);
    images 1 and 2 agree there, and their background continues its surroundings."""
    bg = _background(40, 40, 8)
    ims = [bg.copy() for _ in range(3)]
    ims[0][20:22, 20:22] = (250, 250, 250)
    voted = remove_occlusions(ims, params=OcclusionParams(min_hole=1.0))
    chain = remove_occlusions(ims, params=OcclusionParams(min_hole=1.0, vote=False))
    assert np.abs(chain.image.astype(int) - bg).max() > 20
    assert not chain.majority.any()
    assert np.abs(voted.image.astype(int) - bg).max() <= 3
    assert voted.majority.sum() == 4 and voted.majority[20:22, 20:22].all()
    assert np.all(voted.source[20:22, 20:22] == CONSENSUS)
    # two images: no majority to take (one consensus is the method itself)
    assert not remove_occlusions(ims[:2], params=OcclusionParams(min_hole=1.0)).majority.any()


def test_planted_scene_separation_beats_herley_and_reports_every_never_seen_region() -> None:
    s = planted_photos(n_photos=3, single=3, overlap=2, touch=2, everywhere=2, seed=1)
    sep = remove_occlusions(list(s.photos))
    herley = remove_occlusions(list(s.photos), params=OcclusionParams(separation=False))
    seen = ~s.never_seen
    assert _psnr(sep.image[seen], s.background[seen]) >= _psnr(
        herley.image[seen], s.background[seen]
    )
    assert _psnr(sep.image[seen], s.background[seen]) > _psnr(
        np.median(s.photos, axis=0)[seen], s.background[seen]
    )
    n, lab = cv2.connectedComponents(s.never_seen.astype(np.uint8))
    assert n - 1 == 2
    for k in range(1, n):  # recall: each never-seen region is (mostly) reported
        assert sep.unresolved[lab == k].mean() >= 0.9
    for reg in sep.unresolved_regions:  # precision: nothing reported that was seen
        x, y, w, h = reg.box
        assert s.never_seen[y : y + h, x : x + w].any()


def test_planted_scenes_with_two_photos_report_the_lenses_and_nothing_seen() -> None:
    """Two photos: the lens of each overlapping pair and the occluder in both photos
    are never seen; at least 90 % of them (half their pixels) are reported, and no
    reported region holds only pixels that were seen."""
    found, regions, false = [], 0, 0
    for seed in range(6):
        s = planted_photos(n_photos=2, single=3, overlap=2, touch=2, everywhere=1, seed=seed)
        r = remove_occlusions(list(s.photos))
        n, lab = cv2.connectedComponents(s.never_seen.astype(np.uint8))
        found += [r.unresolved[lab == k].mean() >= 0.5 for k in range(1, n)]
        for reg in r.unresolved_regions:
            x, y, w, h = reg.box
            regions += 1
            false += not s.never_seen[y : y + h, x : x + w].any()
    assert len(found) == 18 and np.mean(found) >= 0.9
    assert regions >= 16 and false == 0


# ---------------------------------------------------------------- runs on a contour
def _merge_short_reference(lab: np.ndarray, min_run: int) -> np.ndarray:
    """The rule spelled out: relabel the shortest run (the first of equal ones) with
    its longer neighbour's value (the previous one's on a tie), recount, repeat."""
    lab = lab.copy()
    n = lab.size
    while True:
        runs = _runs(lab)
        if len(runs) == 1:
            return lab
        i = min(range(len(runs)), key=lambda k: runs[k][1])
        s, ln, _ = runs[i]
        if ln >= min_run:
            return lab
        prev, nxt = runs[i - 1], runs[(i + 1) % len(runs)]
        lab[np.arange(s, s + ln) % n] = prev[2] if prev[1] >= nxt[1] else nxt[2]


@settings(max_examples=300, deadline=None)
@given(
    lab=st.lists(st.integers(0, 3), min_size=1, max_size=80),
    blocks=st.integers(1, 6),
    min_run=st.integers(1, 12),
    as_bool=st.booleans(),
)
def test_merge_short_is_the_rule(lab: list[int], blocks: int, min_run: int, as_bool: bool) -> None:
    a = np.repeat(np.array(lab), blocks)  # runs of several pixels too
    a = (a % 2).astype(bool) if as_bool else a
    got = _merge_short(a, min_run)
    assert got.dtype == a.dtype
    np.testing.assert_array_equal(got, _merge_short_reference(a, min_run))


def test_merge_short_on_a_long_contour_is_fast() -> None:
    """20 000 contour pixels of noise (10 000 runs): a heap, not a recount per merge
    (the recount took 0.26 s at 2 000 pixels, 100 times longer at 20 000)."""
    import time

    a = np.random.default_rng(0).integers(0, 2, 20_000).astype(bool)
    t = time.perf_counter()
    got = _merge_short(a, 8)
    assert time.perf_counter() - t < 1.0
    assert all(ln >= 8 for _, ln, _ in _runs(got)) or len(_runs(got)) == 1


# ---------------------------------------------------------------- properties
@settings(max_examples=15, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    n=st.integers(2, 4),
    grey=st.booleans(),
)
def test_occluders_seen_once_elsewhere_are_removed(seed: int, n: int, grey: bool) -> None:
    """Disjoint occluders, each in one image, on a smooth background: every pixel is
    restored to within the noise and nothing is reported unresolved."""
    rng = np.random.default_rng(seed)
    bg = _background(48, 64, seed)
    if grey:
        bg = bg[..., 1]
    ims = [bg.copy() for _ in range(n)]
    truth = np.zeros(bg.shape[:2], bool)
    for k in range(n):  # one block per image, in its own column band
        x0 = int(rng.integers(0, 8)) + 16 * k
        y0 = int(rng.integers(2, 20))
        sl = (slice(y0, y0 + 20), slice(x0, x0 + 8))
        val = rng.integers(0, 41, 3 if not grey else 1).astype(np.uint8)  # > brightness off
        ims[k][sl] = val if not grey else val[0]
        truth[sl] = True
    r = remove_occlusions(ims, params=EXACT)
    diff = np.abs(r.image.astype(int) - bg.astype(int))
    assert diff.max() <= 3
    assert not r.unresolved.any()
    assert r.image.shape == bg.shape and r.image.dtype == bg.dtype


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(2, 4))
def test_identical_images_come_back_unchanged(seed: int, n: int) -> None:
    im = np.random.default_rng(seed).integers(0, 256, (20, 24, 3)).astype(np.uint8)
    r = remove_occlusions([im] * n, params=EXACT)
    assert np.array_equal(r.image, im)
    assert np.all(r.source == CONSENSUS) and not r.hole_list


def test_one_colour_array_is_not_taken_for_a_stack_of_grey_images():
    img = np.zeros((20, 30, 3), np.uint8)  # one colour photo, not 20 grey rows
    with pytest.raises(ShapeError, match=r"one array of shape \(20, 30, 3\)"):
        remove_occlusions(img)
