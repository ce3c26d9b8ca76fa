"""Occlusion removal from images of one viewpoint (thesis 2.4-2.5, eqs 2-1 .. 2-7).

Herley's method, extended by the thesis's *boundary separation*. Images
``I_0 .. I_{M-1}`` (M >= 2) are taken from one viewpoint at different times;
passers-by are seldom in the same place twice.

1. **Normalised RGB** (eq 2-3): ``I_R = R / (R + G + B)``, likewise G, B.
2. **Colour similarity** (eq 2-4): ``c = sqrt(sum (I_m - I_n)^2)`` over the three
   normalised channels. Scale: ``c`` in *percent* (x 100, so 0 .. 141), and the
   thesis's ``alpha = 5`` is read on that scale (``c < 0.05`` of the unit scale).
   Beyond the thesis, two guards make the test usable on real footage: a
   *brightness* test ``|Y_m - Y_n| < brightness`` (``Y`` the channel mean in
   8-bit grey levels) because normalised RGB cannot tell a grey coat from grey
   pavement, and pixels darker than ``dark`` grey levels in either image are
   compared by brightness only (their chromaticity is noise). Greyscale images
   have the neutral chromaticity everywhere, so only the brightness test acts.
3. **Consensus image** U (eqs 2-1, 2-2): where two images agree, U is their mean
   (of all agreeing pairs, the pair nearest in RGB); elsewhere U is a hole.
4. **Small holes** (< ``min_hole`` percent of all pixels, thesis 0.01 %) are
   removed from the hole mask by an area opening, a morphological filter that
   leaves every other hole's boundary where it is (no erosion or dilation);
   their pixels take the per-pixel median of the images.
5. **Holes** ``S_p`` are the 8-connected components of the remaining hole mask
   (OpenCV's connected components); holes larger than ``keep`` percent of the
   largest are *major* (thesis: 5 %), the rest minor.
6. **Boundaries.** Internal boundary ``B_mp``: pixels of ``S_p`` (values of image
   m) with an 8-neighbour outside ``S_p``. External boundary ``E_p``: the pixels
   outside with a neighbour inside, values from U; the sizes are matched by
   taking, for each internal pixel, the per-channel median of its 8-neighbours
   in ``E_p``.
7. **Discontinuity** ``d_mp = |B_mp - E_p|`` (eq 2-5; here the RMS over the
   channels, in 8-bit grey levels) and ``L_mp = sum d_mp`` over the boundary
   (eq 2-6). Herley fills ``S_p`` from the image of the smallest ``L_mp``;
   minor holes, and every hole when ``separation`` is off, are filled that way.
8. **Boundary separation** (eq 2-7) of a major hole, along its outer contour
   (ordered by ``cv2.findContours``): the images are taken two at a time in the
   order of their ``L_mp``; ``D_p = d_np - d_mp`` (smoothed over ``smooth``
   contour pixels) changes sign where the better image changes; runs shorter
   than ``min_run`` pixels are merged into their neighbours. Each run of image
   k is closed by the straight line joining its two zero crossings (the
   thesis's cut, ``cv2.fillPoly``); the part of the hole it encloses is a
   sub-hole filled from image k. The result is then compared with the next
   image the same way (the thesis's footnote 9).
9. **Unresolved regions.** A boundary run along which even the chosen image is
   discontinuous (smoothed ``d > unresolved`` grey levels) was never seen
   unoccluded. Every run (resolved or not) encloses its part of the hole with its
   cut, the longest first; what the unresolved runs enclose, and what no cut
   encloses where it meets an unresolved run (the part between two cuts), is
   unresolved; what no cut encloses elsewhere (a concave hole) joins the nearest
   sub-hole. Minor holes, holes without a cut and Herley's method: unresolved
   when the chosen image's mean d exceeds ``unresolved``. Unresolved pixels are
   filled with the image of the smallest ``L_mp`` as a best guess, and flagged.
10. **Never-seen parts inside a cut hole** (beyond the thesis's boundary runs).
   Where two occluders overlap, the lens they share is occluded in both images
   but meets the hole's contour at two points only, so no run shows it and the
   cut passes through it. Each image's occluder is grown into the hole from the
   contour pixels where that image is discontinuous (its d, median-filtered over
   ``smooth`` pixels, above ``unresolved`` or above another image's), by OpenCV's
   watershed of that image, against the contour pixels where it is continuous;
   where every image's occluder covers a part (after a 3 x 3 opening, and
   spanning at least ``min_run`` pixels), it is a candidate. The thesis's
   boundary matching decides: the candidate is unresolved only where every
   image is discontinuous along the candidate's own boundary against the
   surroundings the cut filled (``L_mp / k``, eq 2-6, at least ``brightness``
   grey levels); an image that continues its surroundings there saw it. Such a
   part keeps the cut's fill (each side from its sub-hole's image) and is
   flagged.
11. **Majority vote** (``vote``, beyond the thesis; three or more images, two
   at a time, with boundary separation). Two at a time, each pixel is decided by
   two images at a stage; the per-pixel majority of all (the per-pixel median's
   strength) is not used: a speck in one image is halved at each stage, and a
   wrong choice at a short, noisy hole boundary is kept. So one consensus of all
   the images is made too (eq 2-1: the nearest agreeing pair and every image
   agreeing with one of them); where more than half of the images are in it and
   its U differs from the chain's result by more than ``vote_tolerance`` in a
   channel, each connected part takes whichever of the two is more continuous
   across the part's boundary (mean d, eqs 2-5, 2-6, against the two's mean
   outside it). A passer-by standing at one place in two of three images is a
   majority there, but not continuous with his surroundings, so the chain's
   background stays. ``vote = false`` is the thesis's method alone.
   With more than two images, a pixel unresolved at one stage stays so while the
   later stages fill it from the result so far (not where a later image fills it,
   nor where a later image agrees with the guess: an occluder seen alike twice is
   static).

Static occluders (parked cars) agree across the images and stay, as in the
thesis. A lens whose occluders look like the background along part of their
edge (so that the watershed of one image runs past it) can still be missed:
on the synthetic scenes of ``benchmarks/bench_occlusion.py`` with two photos,
92 % of the never-seen regions are reported and nothing that was seen.

The image work (connected components, contours, polygons, watershed, the
small-hole opening) is OpenCV's on arrays; this module reads and writes no files.
"""

from __future__ import annotations

import heapq
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import combinations
from typing import ClassVar

import cv2
import numpy as np
from scipy import ndimage

from .errors import ShapeError
from .params import Params, flag, integer, number, param

__all__ = [
    "CleanResult",
    "Hole",
    "OcclusionParams",
    "Region",
    "remove_occlusions",
]

#: source-map codes of the pixels not filled from one image
CONSENSUS = -1
SMALL_HOLE = -2
#: the image index of an unresolved sub-hole
UNRESOLVED = -1
#: the image index of "the result of the images before this stage"
PREVIOUS = -2


@dataclass(frozen=True)
class OcclusionParams(Params):
    """Parameters of the image occlusion removal (module notes; each field's
    declaration gives its unit, range and source)."""

    SECTION: ClassVar[str] = "occlusion_images"
    alpha: float = param(
        5.0, number(0, 142), unit="percent of normalised RGB",
        source="eqs 2-1, 2-4 (thesis: alpha = 5)",
        doc="Two images agree where their normalised-RGB distance c (eq 2-4, x 100) is "
        "below this.",
    )  # fmt: skip
    brightness: float = param(
        20.0, number(0, 256, lo_open=True), unit="grey levels (8-bit)",
        source="beyond the thesis (normalised RGB ignores brightness; bench_occlusion.py)",
        doc="Two images agree only where their brightness (channel mean) differs by less "
        "than this; the only test on greyscale images.",
    )  # fmt: skip
    dark: float = param(
        24.0, number(0, 256), unit="grey levels (8-bit)",
        source="beyond the thesis (the chromaticity of dark pixels is noise)",
        doc="Pixels darker than this in either image are compared by brightness only; "
        "0 = eq 2-4 everywhere.",
    )  # fmt: skip
    min_hole: float = param(
        0.01, number(0, 100), unit="percent of the pixels", source="2.5.1 (thesis: 0.01 %)",
        doc="Holes smaller than this are removed by an area opening and filled with the "
        "per-pixel median of the images.",
    )  # fmt: skip
    keep: float = param(
        5.0, number(0, 100), unit="percent of the largest hole",
        source="2.5.2 (thesis: 5 %)",
        doc="Holes larger than this are major (boundary separation); the others are "
        "filled by Herley's rule.",
    )  # fmt: skip
    smooth: int = param(
        5, integer(1, 501), unit="contour pixels", source="beyond the thesis (eq 2-7)",
        doc="Moving-average window of D_p and of d along a contour, against pixel noise.",
    )  # fmt: skip
    min_run: int = param(
        8, integer(1, 10_000), unit="contour pixels", source="beyond the thesis (eq 2-7)",
        doc="Sign runs of D_p shorter than this are merged into their neighbours (no cut).",
    )  # fmt: skip
    unresolved: float = param(
        30.0, number(0, 442, lo_open=True), unit="grey levels (8-bit)",
        source="2.5.2 (the thesis compares the discontinuity with a threshold)",
        doc="A boundary run whose best image is still this discontinuous (smoothed d) was "
        "never seen unoccluded: reported as unresolved.",
    )  # fmt: skip
    separation: bool = param(
        True, flag(), source="2.5.2, eq 2-7",
        doc="Boundary separation of the major holes; false = Herley's method.",
    )  # fmt: skip
    chain: bool = param(
        True, flag(), source="2.5.2, footnote 9",
        doc="More than two images: two at a time, then the result against the next; "
        "false = one consensus of all (any two that agree).",
    )  # fmt: skip
    vote: bool = param(
        True, flag(), source="beyond the thesis (bench_occlusion.py, tuned on vtest)",
        doc="Three or more images, two at a time, with boundary separation: where more "
        "than half of the images agree and the chain's result differs, each part takes "
        "whichever of the two is continuous across its boundary (eq 2-6); false = the "
        "chain alone (the thesis).",
    )  # fmt: skip
    vote_tolerance: float = param(
        5.0, number(0, 256, lo_open=True), unit="grey levels (8-bit)",
        source="beyond the thesis (bench_occlusion.py, tuned on vtest)",
        doc="The chain's result and the majority differ where a channel differs by more "
        "than this.",
    )  # fmt: skip


@dataclass(frozen=True)
class Region:
    """A sub-hole (or an unresolved region).

    Attributes
    ----------
    box : (x, y, width, height)
        Pixel box (column, row of the top-left pixel).
    area : int
        Pixels.
    image : int
        The image it is filled from (0-based), -1 when unresolved, -2
        (``PREVIOUS``) for the result of the images before ``stage``.
    discontinuity : float
        Mean d (grey levels) of that image along the region's part of the hole's
        boundary (NaN when it has none).
    stage : int
        The image compared with the result so far (1 .. M-1; 0 when all M images
        were taken at once).
    """

    box: tuple[int, int, int, int]
    area: int
    image: int
    discontinuity: float
    stage: int


@dataclass(frozen=True)
class Hole:
    """A hole ``S_p`` of the consensus image and how it was filled.

    Attributes
    ----------
    id : int
        Its label in :attr:`CleanResult.holes` (1-based).
    box, area
        Pixel box (x, y, width, height) and pixels.
    major : bool
        Larger than ``keep`` percent of the largest hole (of its stage).
    stage : int
        As :attr:`Region.stage`.
    images : tuple of int
        The images compared (``PREVIOUS``: the result so far).
    discontinuity : tuple of float
        ``L_mp / k`` of each of them: the mean d along the internal boundary.
    herley : int
        The one of the smallest ``L_mp`` (Herley's choice).
    sub_holes : tuple of Region
        The parts filled from one image each (one part without a cut).
    """

    id: int
    box: tuple[int, int, int, int]
    area: int
    major: bool
    stage: int
    images: tuple[int, ...]
    discontinuity: tuple[float, ...]
    herley: int
    sub_holes: tuple[Region, ...]


@dataclass(frozen=True)
class CleanResult:
    """The occlusion-free image and how it was made.

    Attributes
    ----------
    image : ndarray
        Same shape and dtype as the inputs.
    holes : (H, W) int32
        The hole id of each pixel (0: none; a later stage's hole over an earlier).
    source : (H, W) int16
        The image each pixel came from, or -1 (consensus) or -2 (small hole: the
        per-pixel median).
    unresolved : (H, W) bool
        Pixels never seen unoccluded (reported, filled with Herley's image).
    hole_list : tuple of Hole
    unresolved_regions : tuple of Region
        The connected parts of ``unresolved`` (image -1).
    majority : (H, W) bool
        Pixels taken from the majority of the images instead of the chain's
        result (``vote``, module notes 11; their source is -1, consensus).
    """

    image: np.ndarray
    holes: np.ndarray
    source: np.ndarray
    unresolved: np.ndarray
    hole_list: tuple[Hole, ...]
    unresolved_regions: tuple[Region, ...]
    majority: np.ndarray


# ---------------------------------------------------------------- inputs
def _stack(images: Sequence[np.ndarray]) -> tuple[np.ndarray, float]:
    """(M, H, W, C) float32 in 8-bit grey levels, and the scale to them."""
    if isinstance(images, np.ndarray) and images.ndim < 4 and images.dtype != object:
        raise ShapeError(
            f"images: one array of shape {images.shape}; give a sequence of 2 or more "
            "images (or one (M, H, W, C) stack) of the same viewpoint"
        )
    if len(images) < 2:
        raise ShapeError(
            f"images: got {len(images)} image(s); need at least 2 of the same viewpoint"
        )
    arrs = [np.asarray(a) for a in images]
    first = arrs[0]
    if first.dtype not in (np.uint8, np.uint16):
        raise ShapeError(f"images[0] has dtype {first.dtype}; valid: uint8 or uint16")
    if not (first.ndim == 2 or (first.ndim == 3 and first.shape[2] in (1, 3))):
        raise ShapeError(
            f"images[0] has shape {first.shape}; valid: (H, W) grey or (H, W, 3) colour"
        )
    if first.shape[0] < 3 or first.shape[1] < 3:
        raise ShapeError(f"images[0] has shape {first.shape}; need at least 3 x 3 pixels")
    for i, a in enumerate(arrs[1:], 1):
        if a.shape != first.shape or a.dtype != first.dtype:
            raise ShapeError(
                f"images[{i}] is {a.shape} {a.dtype} while images[0] is "
                f"{first.shape} {first.dtype}; all images must have one size and type"
            )
    scale = 255.0 / float(np.iinfo(first.dtype).max)
    f = np.stack(arrs).astype(np.float32)
    if f.ndim == 3:
        f = f[..., None]
    return f * np.float32(scale), scale


# ---------------------------------------------------------------- eqs 2-1 .. 2-4
def _consensus(f: np.ndarray, p: OcclusionParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """U (eq 2-1; zeros in the holes), its mask and the number of images in it.

    Of the agreeing pairs, the one nearest in RGB is taken; U is the per-channel
    median of it and every other image that agrees with one of its two (with two
    images, or a pair alone: their mean, eq 2-1).
    """
    m, h, w, c = f.shape
    y = f.mean(axis=3)
    chroma = None
    if c == 3:
        s = f.sum(axis=3, keepdims=True)
        chroma = np.full_like(f, 1.0 / 3.0)
        np.divide(f, s, out=chroma, where=s > 0)  # eq 2-3 (black: neutral grey)
    pairs = list(combinations(range(m), 2))
    agree = np.zeros((m, m, h, w), bool)
    best = np.full((h, w), np.inf, np.float32)
    which = np.full((h, w), -1, np.int64)
    for q, (i, j) in enumerate(pairs):
        ok = np.abs(y[i] - y[j]) < p.brightness
        if chroma is not None:
            cs = 100.0 * np.sqrt(((chroma[i] - chroma[j]) ** 2).sum(axis=2))  # eq 2-4
            dark = (y[i] < p.dark) | (y[j] < p.dark)
            ok &= (cs < p.alpha) | dark
        agree[i, j] = agree[j, i] = ok
        dist = ((f[i] - f[j]) ** 2).sum(axis=2)
        take = ok & (dist < best)
        best[take] = dist[take]
        which[take] = q
    cons = which >= 0
    pi = np.array([a for a, _ in pairs])[np.maximum(which, 0)]
    pj = np.array([b for _, b in pairs])[np.maximum(which, 0)]
    rows = np.arange(m)[:, None, None]
    member = (rows == pi) | (rows == pj)
    member |= np.take_along_axis(agree, pi[None, None], 0)[0]
    member |= np.take_along_axis(agree, pj[None, None], 0)[0]
    member &= cons
    count = member.sum(axis=0)
    mem = member[..., None]
    if m <= 3:  # one or two members' mean, or the median of three, without a sort
        lo = np.where(mem, f, np.inf).min(axis=0)
        hi = np.where(mem, f, -np.inf).max(axis=0)
        lo[~cons], hi[~cons] = 0.0, 0.0  # no member: a hole
        mid = 0.5 * (lo + hi)
        if m == 3:
            a, b, d3 = f
            med3 = np.maximum(np.minimum(a, b), np.minimum(np.maximum(a, b), d3))
            mid = np.where((count == 3)[..., None], med3, mid)
    else:
        vals = np.where(mem, f, np.inf)
        vals.sort(axis=0)
        cnt = np.maximum(count, 1)[None, ..., None]
        lo = np.take_along_axis(vals, np.broadcast_to((cnt - 1) // 2, (1, h, w, c)), 0)[0]
        hi = np.take_along_axis(vals, np.broadcast_to(cnt // 2, (1, h, w, c)), 0)[0]
        mid = 0.5 * (lo + hi)
    u = np.where(cons[..., None], mid, 0.0).astype(np.float32)
    return u, cons, count


# ---------------------------------------------------------------- boundaries
_OFFSETS = [(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx]


def _boundary(
    f: np.ndarray, u: np.ndarray, hole: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Internal boundary pixels (rows, cols) of every hole and d of each image there.

    Returns ``ys, xs`` and ``d`` of shape (n, M): the RMS difference (grey levels)
    between each image's internal pixel and the median of the pixel's
    8-neighbours outside the hole (the matched external boundary, values of U).
    """
    h8 = hole.astype(np.uint8)
    inner = hole & (cv2.erode(h8, np.ones((3, 3), np.uint8)) == 0)
    ys, xs = np.nonzero(inner)
    c = u.shape[2]
    up = np.pad(u, ((1, 1), (1, 1), (0, 0)))
    out = np.pad(~hole, 1, constant_values=False)
    vals = np.empty((ys.size, 8, c), np.float32)
    valid = np.empty((ys.size, 8), bool)
    for k, (dy, dx) in enumerate(_OFFSETS):
        vals[:, k] = up[ys + 1 + dy, xs + 1 + dx]
        valid[:, k] = out[ys + 1 + dy, xs + 1 + dx]
    vals[~valid] = np.inf
    vals.sort(axis=1)
    cnt = valid.sum(axis=1)  # >= 1 by the definition of the internal boundary
    r = np.arange(ys.size)
    ext = 0.5 * (vals[r, (cnt - 1) // 2] + vals[r, cnt // 2])  # (n, C) medians
    inner_vals = f[:, ys, xs]  # (M, n, C)
    d = np.sqrt(((inner_vals - ext[None]) ** 2).mean(axis=2)).T
    return ys, xs, d.astype(np.float32)


# ---------------------------------------------------------------- 1-D runs on a contour
def _circular_mean(x: np.ndarray, win: int) -> np.ndarray:
    if win <= 1 or x.size < 2:
        return x
    win = min(win, x.size)
    k = np.ones(win) / win
    pad = win // 2
    xp = np.concatenate([x[-pad:] if pad else x[:0], x, x[: win - 1 - pad]])
    return np.convolve(xp, k, mode="valid")


def _runs(lab: np.ndarray) -> list[tuple[int, int, int]]:
    """Runs ``(start, length, value)`` of a cyclic array (a run may wrap around)."""
    n = lab.size
    change = np.flatnonzero(lab != np.roll(lab, 1))
    if change.size == 0:
        return [(0, n, int(lab[0]))]
    ends = np.append(change[1:], change[0] + n)
    return [(int(s), int(e - s), int(lab[s])) for s, e in zip(change, ends, strict=True)]


def _merge_short(lab: np.ndarray, min_run: int) -> np.ndarray:
    """Relabel runs shorter than ``min_run`` with the value of their longer neighbour,
    shortest first, until none is left (or one run).

    Of runs of one length, the one starting first (in index order) goes first; on a
    tie of the neighbours' lengths, the previous one's value is taken. Each merge
    joins the run to its neighbour (and to the run beyond, when that has the same
    value); the runs are a cyclic linked list and a heap of (length, start), so a
    contour of K pixels in R runs takes O(K + R log R).
    """
    lab = np.asarray(lab)
    runs = _runs(lab)
    r = len(runs)
    if r == 1 or min(ln for _, ln, _ in runs) >= min_run:
        return lab.copy()
    n = lab.size
    start = [s for s, _, _ in runs]
    length = [ln for _, ln, _ in runs]
    value = [v for _, _, v in runs]
    prv = [(i - 1) % r for i in range(r)]
    nxt = [(i + 1) % r for i in range(r)]
    alive = [True] * r
    heap = [(length[i], start[i], i) for i in range(r)]
    heapq.heapify(heap)
    left = r

    def unlink(i: int) -> None:
        nonlocal left
        alive[i] = False
        nxt[prv[i]], prv[nxt[i]] = nxt[i], prv[i]
        left -= 1

    while left > 1:
        ln, st, i = heapq.heappop(heap)
        if not alive[i] or ln != length[i] or st != start[i]:
            continue  # a stale entry
        if ln >= min_run:
            break
        a, b = prv[i], nxt[i]
        if length[a] >= length[b]:  # into the previous run (and the next if it is alike)
            keep, gone = a, [i] + ([b] if b != a and value[b] == value[a] else [])
        elif a != b and value[a] == value[b]:  # into the next, which joins the previous
            keep, gone = a, [i, b]
        else:  # into the next: it starts where this run started
            keep, gone = b, [i]
            start[b] = start[i]
        for g in gone:
            length[keep] += length[g]
            unlink(g)
        heapq.heappush(heap, (length[keep], start[keep], keep))
    out = np.empty_like(lab)
    for i in range(r):
        if alive[i]:
            out[np.arange(start[i], start[i] + length[i]) % n] = value[i]
    return out


def _contour_labels(dc: np.ndarray, order: np.ndarray, p: OcclusionParams) -> np.ndarray:
    """The image each contour pixel's side should come from (-1: unresolved).

    ``dc`` (K, M): d of each image along the contour; ``order``: the images by
    increasing ``L_mp``. Two images at a time (eq 2-7), then the result against
    the next.
    """
    lab = np.full(dc.shape[0], order[0], np.int64)
    cur = dc[:, order[0]].astype(np.float64)
    for k in order[1:]:
        dp = _circular_mean(dc[:, k] - cur, p.smooth)  # -D_p: negative where k is better
        take = _merge_short(dp < 0, p.min_run)
        lab[take] = k
        cur = np.where(take, dc[:, k], cur)
    bad = _merge_short(_circular_mean(cur, p.smooth) > p.unresolved, p.min_run)
    lab[bad] = UNRESOLVED
    return _merge_short(lab, p.min_run)


# ---------------------------------------------------------------- one major hole
def _occluded(win: np.ndarray, sub: np.ndarray, cnt: np.ndarray, seed: np.ndarray) -> np.ndarray:
    """Where one image shows an occluder inside the hole ``sub``: OpenCV's
    watershed of its pixels (``win``, (h, w, C) grey levels) from the contour
    ``cnt``, seeded per contour pixel by ``seed`` (:func:`_seeds`: 2 occluder,
    1 background, 0 none); the watershed's own lines count as occluder."""
    img = np.clip(np.rint(win), 0, 255).astype(np.uint8)
    if img.shape[2] == 1:
        img = np.repeat(img, 3, axis=2)
    markers = np.where(sub, 0, 3).astype(np.int32)  # 3: outside the hole
    markers[cnt[:, 1], cnt[:, 0]] = seed
    cv2.watershed(np.ascontiguousarray(img), markers)
    return sub & ((markers == 2) | (markers == -1))  # -1: the watershed's lines


def _seeds(dc: np.ndarray, p: OcclusionParams) -> np.ndarray:
    """The watershed seeds of each image along a contour (``dc``: (K, M) d): 2
    (occluder) where its d, median-filtered over ``smooth`` pixels, exceeds
    ``unresolved`` or another image's, 1 (background) elsewhere (runs shorter than
    ``min_run`` merged into their neighbours), 0 where d is unknown."""
    known = np.isfinite(dc).all(axis=1)
    dk = dc[known]
    if p.smooth > 1 and dk.shape[0] > p.smooth:
        dk = ndimage.median_filter(dk, size=(p.smooth, 1), mode="wrap")
    seeds = np.zeros(dc.shape, np.int64)
    occ = (dk > p.unresolved) | (dk > dk.min(axis=1, keepdims=True))
    for k in range(dc.shape[1]):
        occ[:, k] = _merge_short(occ[:, k], p.min_run)
    seeds[known] = np.where(occ, 2, 1)
    return seeds


def _never_seen(
    f_box: np.ndarray,
    fill: np.ndarray,
    sub: np.ndarray,
    cnt: np.ndarray,
    dc: np.ndarray,
    p: OcclusionParams,
) -> np.ndarray:
    """The parts of a cut hole that every image shows occluded (module notes, 10).

    ``fill`` (h, w, C): the box as the cut fills it (U outside the hole). Each
    image's occluder is grown from the contour pixels where that image is
    discontinuous (:func:`_occluded`); where all of them meet (the lens between
    two overlapping passers-by, which the contour touches at two points only) no
    image may have seen the background. Strips where two occluders' edges meet
    are dropped (a 3 x 3 opening, then parts spanning fewer than ``min_run``
    pixels), and a part is kept only where every image is discontinuous along its
    own boundary (``L_mp / k`` against the filled surroundings, eq 2-6, at least
    ``brightness``): an image that continues its surroundings there saw it.
    """
    both = sub.copy()
    seeds = _seeds(dc, p)
    for k in range(f_box.shape[0]):
        both &= _occluded(f_box[k], sub, cnt, seeds[:, k])
        if not both.any():
            return both
    opened = cv2.morphologyEx(both.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    n, lab, stats, _ = cv2.connectedComponentsWithStats(opened, connectivity=8)
    size = np.maximum(stats[:, cv2.CC_STAT_WIDTH], stats[:, cv2.CC_STAT_HEIGHT])
    keep = size >= p.min_run
    keep[0] = False
    cand = keep[lab]
    if not cand.any():
        return cand
    ys, xs, d = _boundary(f_box, fill, cand)
    lb = lab[ys, xs]
    nb = np.maximum(np.bincount(lb, minlength=n), 1)
    mean_d = np.stack([np.bincount(lb, d[:, k], minlength=n) / nb for k in range(d.shape[1])])
    keep &= mean_d.min(axis=0) >= p.brightness
    return np.asarray(keep[lab])


def _separate(
    sub: np.ndarray,
    dmap: np.ndarray,
    f_box: np.ndarray,
    u_box: np.ndarray,
    origin: tuple[int, int],
    p: OcclusionParams,
) -> tuple[np.ndarray, dict[int, float], np.ndarray] | None:
    """Cut one hole (``sub``: its mask in its box; ``f_box``, ``u_box``: the images
    and the consensus image U in the box) into sub-holes.

    Returns the image of each pixel of the box (-1 unresolved, -2 outside the
    hole), the mean d of each label along its runs and the image an unresolved
    pixel is filled from (-2: Herley's, the hole's smallest ``L_mp``; the cut's
    image for a never-seen part of a cut sub-hole), or None when the contour says
    one image (no cut).
    """
    x0, y0 = origin
    contours, _ = cv2.findContours(sub.astype(np.uint8), cv2.RETR_EXTERNAL,
                                   cv2.CHAIN_APPROX_NONE)  # fmt: skip
    cnt = max(contours, key=len)[:, 0, :]  # (K, 2) columns, rows in the box
    dc = dmap[:, cnt[:, 1] + y0, cnt[:, 0] + x0].T  # (K, M); NaN on the image's edge
    ok = np.isfinite(dc).all(axis=1)
    if ok.sum() < 2 * p.min_run:
        return None
    order = np.argsort(np.nanmean(dc[ok], axis=0), kind="stable")
    lab_ok = _contour_labels(dc[ok], order, p)
    # contour pixels on the image's edge take the label of the previous measured one
    idx = np.flatnonzero(ok)
    pos = np.searchsorted(idx, np.arange(cnt.shape[0]), side="right") - 1
    lab = lab_ok[pos % idx.size]
    runs = _runs(lab)
    means: dict[int, float] = {}
    for v in {r[2] for r in runs}:
        sel = (lab == v) & ok
        col = order[0] if v == UNRESOLVED else v
        means[v] = float(dc[sel, col].mean()) if sel.any() else float("nan")
    guess = np.full(sub.shape, -2, np.int64)
    if len(runs) == 1:
        if runs[0][2] != UNRESOLVED:
            return None
        return np.where(sub, UNRESOLVED, -2), means, guess
    k = cnt.shape[0]
    assign = np.full(sub.shape, -2, np.int64)
    poly = np.zeros(sub.shape, np.uint8)
    for s, ln, v in sorted(runs, key=lambda r: -r[1]):  # the longest first: shorter cuts win
        pts = cnt[np.arange(s, s + ln) % k].astype(np.int32)
        poly[:] = 0
        cv2.fillPoly(poly, [pts], 1)  # the arc closed by the chord joining its crossings
        assign[(poly > 0) & sub] = v
    left = sub & (assign == -2)
    if left.any():
        # what no run's cut encloses: unresolved where it meets an unresolved run (the
        # part between two cuts, seen in neither image), else the nearest sub-hole's
        # (a concave hole)
        bad = np.zeros(sub.shape, np.uint8)
        ub = cnt[lab == UNRESOLVED]
        bad[ub[:, 1], ub[:, 0]] = 1
        near = cv2.dilate(bad, np.ones((3, 3), np.uint8)) > 0
        nl, ll = cv2.connectedComponents(left.astype(np.uint8), connectivity=8)
        hit = np.zeros(nl, bool)
        hit[np.unique(ll[near & left])] = True
        hit[0] = False
        assign[hit[ll] & left] = UNRESOLVED
        left = sub & (assign == -2)
        if left.any():
            _, (iy, ix) = ndimage.distance_transform_edt(assign == -2, return_indices=True)
            assign[left] = assign[iy[left], ix[left]]
    fill = np.where(sub[..., None], f_box[np.where(assign >= 0, assign, order[0]),
                                        *np.indices(sub.shape)], u_box)  # fmt: skip
    lens = _never_seen(f_box, fill, sub, cnt, dc, p) & (assign >= 0)
    guess[lens] = assign[lens]  # filled as the cut says, but reported
    assign[lens] = UNRESOLVED
    return assign, means, guess


# ---------------------------------------------------------------- regions
def _regions(
    mask: np.ndarray, image: int, disc: float, origin: tuple[int, int], stage: int
) -> list[Region]:
    n, _, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    x0, y0 = origin
    return [
        Region(
            (int(st[0]) + x0, int(st[1]) + y0, int(st[2]), int(st[3])), int(st[4]), image,
            disc, stage,
        )
        for st in stats[1:n]
    ]  # fmt: skip


def _region(
    mask: np.ndarray, image: int, disc: float, origin: tuple[int, int], stage: int
) -> Region:
    """All of ``mask`` as one region (the sub-hole of one image)."""
    x, y, w, h = cv2.boundingRect(mask.astype(np.uint8))
    return Region((x + origin[0], y + origin[1], w, h), int(mask.sum()), image, disc, stage)


def _renumber(hole: Hole, new_id: int) -> Hole:
    return Hole(new_id, hole.box, hole.area, hole.major, hole.stage, hole.images,
                hole.discontinuity, hole.herley, hole.sub_holes)  # fmt: skip


@dataclass
class _Stage:
    out: np.ndarray  # (H, W, C) float32, grey levels
    source: np.ndarray  # (H, W) int16, local image index or CONSENSUS / SMALL_HOLE
    holes: np.ndarray  # (H, W) int32
    unresolved: np.ndarray  # (H, W) bool
    hole_list: list[Hole]


def _clean(f: np.ndarray, p: OcclusionParams, stage: int, names: np.ndarray) -> _Stage:
    """Steps 3 to 9 on the images ``f`` (M, H, W, C) at once; ``names`` maps a local
    image index to the one reported (the input's index, or PREVIOUS)."""
    m, h, w, _ = f.shape
    u, cons, _ = _consensus(f, p)
    out = u.copy()
    source = np.full((h, w), CONSENSUS, np.int16)

    # small holes: an area opening of the hole mask (boundaries of the rest unmoved)
    n, lab, stats, _ = cv2.connectedComponentsWithStats((~cons).astype(np.uint8),
                                                        connectivity=8)  # fmt: skip
    area = stats[:, cv2.CC_STAT_AREA].copy()
    area[0] = 0  # label 0: the consensus
    small = area < p.min_hole / 100.0 * h * w
    small[0] = False
    small_px = small[lab] & ~cons
    if small_px.any():
        out[small_px] = np.median(f[:, small_px], axis=0)
        source[small_px] = SMALL_HOLE
    keep_ids = np.flatnonzero(~small & (area > 0))
    remap = np.zeros(n, np.int32)
    remap[keep_ids] = np.arange(1, keep_ids.size + 1)
    hole_lab = remap[lab]
    unresolved = np.zeros((h, w), bool)
    holes: list[Hole] = []
    if keep_ids.size == 0:
        return _Stage(out, source, hole_lab, unresolved, holes)
    ys, xs, d = _boundary(f, u, hole_lab > 0)
    lb = hole_lab[ys, xs]
    nb = np.maximum(np.bincount(lb, minlength=keep_ids.size + 1), 1)
    mean_d = np.stack(
        [np.bincount(lb, d[:, k], minlength=keep_ids.size + 1) / nb for k in range(m)], 1
    )  # (P + 1, M): L_mp / k (eq 2-6)
    dmap = np.full((m, h, w), np.nan, np.float32)
    dmap[:, ys, xs] = d.T
    largest = area[keep_ids].max()
    for hid, old in enumerate(keep_ids, 1):
        x0, y0, bw, bh, ar = (int(v) for v in stats[old])
        sub = hole_lab[y0 : y0 + bh, x0 : x0 + bw] == hid
        major = ar > p.keep / 100.0 * largest
        best = int(np.argmin(mean_d[hid]))
        f_box = f[:, y0 : y0 + bh, x0 : x0 + bw]
        u_box = u[y0 : y0 + bh, x0 : x0 + bw]
        sep = _separate(sub, dmap, f_box, u_box, (x0, y0), p) if (major and p.separation) else None
        if sep is None:
            bad = bool(mean_d[hid, best] > p.unresolved)
            assign = np.where(sub, UNRESOLVED if bad else best, -2)
            means = {UNRESOLVED if bad else best: float(mean_d[hid, best])}
            guess = np.full(sub.shape, -2, np.int64)
        else:
            assign, means, guess = sep
        fill = np.where(assign >= 0, assign, np.where(guess >= 0, guess, best))
        parts: list[Region] = []
        win = out[y0 : y0 + bh, x0 : x0 + bw]
        src = source[y0 : y0 + bh, x0 : x0 + bw]
        for v in sorted(set(np.unique(assign[sub]).tolist())):
            sel = assign == v
            for k in np.unique(fill[sel]):
                at = sel & (fill == k)
                win[at] = f_box[k][at]
                src[at] = k
            if v == UNRESOLVED:
                unresolved[y0 : y0 + bh, x0 : x0 + bw] |= sel
            shown = UNRESOLVED if v == UNRESOLVED else int(names[v])
            parts.append(_region(sel, shown, means.get(v, float("nan")), (x0, y0), stage))
        holes.append(
            Hole(len(holes) + 1, (x0, y0, bw, bh), ar, bool(major), stage,
                 tuple(int(v) for v in names), tuple(float(v) for v in mean_d[hid]),
                 int(names[best]), tuple(parts))
        )  # fmt: skip
    return _Stage(out, source, hole_lab, unresolved, holes)


def _vote(f: np.ndarray, out: np.ndarray, p: OcclusionParams) -> tuple[np.ndarray, np.ndarray]:
    """The chain's result ``out`` with the majority's parts (module notes, 11).

    Returns the image and the pixels taken from the majority: the connected parts
    where more than half of the images agree (one consensus of all, eq 2-1) and
    their U differs from ``out`` by more than ``vote_tolerance`` in a channel,
    whose U is more continuous across the part's boundary than ``out`` (the mean
    d of eq 2-5 over the part's internal boundary, against the mean of the two
    outside it, where they are within the tolerance).
    """
    m = f.shape[0]
    u, cons, count = _consensus(f, p)
    major = cons & (2 * count > m)
    cand = np.where(major[..., None], u, out)
    differ = major & (np.abs(cand - out).max(axis=2) > p.vote_tolerance)
    if not differ.any():
        return out, differ
    n, lab = cv2.connectedComponents(differ.astype(np.uint8), connectivity=8)
    ys, xs, d = _boundary(np.stack([out, cand]), 0.5 * (out + cand), differ)
    lb = lab[ys, xs]
    nb = np.maximum(np.bincount(lb, minlength=n), 1)
    chain_d = np.bincount(lb, d[:, 0], minlength=n) / nb
    major_d = np.bincount(lb, d[:, 1], minlength=n) / nb
    take = major_d < chain_d
    take[0] = False
    voted = take[lab]
    return np.where(voted[..., None], cand, out), voted


def remove_occlusions(
    images: Sequence[np.ndarray], *, params: OcclusionParams | None = None
) -> CleanResult:
    """An occlusion-free image from images of one viewpoint (thesis 2.5).

    Parameters
    ----------
    images : sequence of M >= 2 arrays, each (H, W) or (H, W, 3), uint8 or uint16
        One size and dtype for all, H, W >= 3; colour channels in any order
        (normalised RGB is symmetric in them).
    params : OcclusionParams, optional
        Defaults: alpha 5 (percent), brightness 20 and unresolved 30 grey levels,
        min_hole 0.01 %, keep 5 %, boundary separation on, images two at a time
        with the majority vote (tolerance 5 grey levels).

    Returns
    -------
    CleanResult
        The image (same shape and dtype), the masks, the holes with their
        sub-holes and the unresolved regions.

    Raises
    ------
    ShapeError
        Fewer than two images, or images of different shapes or dtypes.
    """
    p = params if params is not None else OcclusionParams()
    f, scale = _stack(images)
    m, h, w, _ = f.shape
    if not p.chain or m == 2:
        st = _clean(f, p, 1 if m == 2 else 0, np.arange(m))
        source, holes, unresolved, hole_list = st.source, st.holes, st.unresolved, st.hole_list
        out = st.out
    else:  # two at a time, then the result against the next (thesis, footnote 9)
        out = f[0]
        source = np.zeros((h, w), np.int16)
        holes = np.zeros((h, w), np.int32)
        unresolved = np.zeros((h, w), bool)
        hole_list = []
        for k in range(1, m):
            names = np.array([0 if k == 1 else PREVIOUS, k])
            st = _clean(np.stack([out, f[k]]), p, k, names)
            new = st.source == 1
            kept = st.source == 0
            source = np.where(new, k, np.where(kept, source, st.source)).astype(np.int16)
            if k == 1:
                source[kept] = 0
            # a region still unresolved stays so where it is still filled from the
            # result so far (in a hole of this stage); where image k agrees with that
            # guess, the occluder is seen alike twice: static, and it stays unreported
            unresolved = (unresolved & kept) | st.unresolved
            off = len(hole_list)
            holes = np.where(st.holes > 0, st.holes + off, holes).astype(np.int32)
            hole_list += [_renumber(hl, hl.id + off) for hl in st.hole_list]
            out = st.out
    voted = np.zeros((h, w), bool)
    if p.chain and p.vote and p.separation and m >= 3:
        out, voted = _vote(f, out, p)
        source[voted] = CONSENSUS
        unresolved &= ~voted
    img = np.asarray(images[0])
    res = np.rint(out / np.float32(scale)).clip(0, np.iinfo(img.dtype).max).astype(img.dtype)
    res = res.reshape(img.shape)
    unres = tuple(_regions(unresolved, UNRESOLVED, float("nan"), (0, 0), m - 1))
    return CleanResult(res, holes, source, unresolved, tuple(hole_list), unres, voted)
