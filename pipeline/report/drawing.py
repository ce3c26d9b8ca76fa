"""The drawing kit of the report: colours, text and the PNG figures (OpenCV).

* colours: :func:`colour_ramp` (the figures' perceptual ramp), :func:`id_colours`
  (a stable colour per integer id: planes, super-voxels), :func:`height_colours`;
* text on an image: :func:`put_text`, :func:`put_text_vertical`, :func:`text_size`
  (Hershey fonts, ASCII);
* figures: :func:`write_confusion_png` (the confusion matrix of
  :mod:`pipeline.report.evaluate`'s scores) and :func:`write_convergence_png` (the
  IGMM's log-likelihood and clusters per sweep, :mod:`pipeline.planes`).

Images are uint8 BGR (OpenCV's order); the same inputs give the same pixels and
PNG bytes (:mod:`pipeline.io.png`).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from functools import cache
from pathlib import Path

import cv2
import numpy as np

from pipeline.errors import InputError, JobError
from pipeline.io.atomic import write_bytes
from pipeline.io.png import png_bytes
from workers.errors import WorkerError
from workers.metrics import ClassificationReport, classification_report

__all__ = [
    "MAX_FIGURE_CLASSES",
    "colour_ramp",
    "height_colours",
    "id_colours",
    "put_text",
    "put_text_vertical",
    "text_size",
    "write_confusion_png",
    "write_convergence_png",
]

MAX_FIGURE_CLASSES = 64

# ------------------------------------------------------------------ colour ramp

_D65 = np.array([0.95047, 1.0, 1.08883])
_XYZ_TO_RGB = np.array(
    [
        [3.2404542, -1.5371385, -0.4985314],
        [-0.9692660, 1.8760108, 0.0415560],
        [0.0556434, -0.2040259, 1.0572252],
    ]
)


def _lab_to_srgb(lab: np.ndarray) -> np.ndarray:
    """CIE L*a*b* (D65) -> gamma-encoded sRGB in 0..1, unclipped, shape (..., 3)."""
    fy = (lab[..., 0] + 16.0) / 116.0
    f = np.stack([fy + lab[..., 1] / 500.0, fy, fy - lab[..., 2] / 200.0], axis=-1)
    d = 6.0 / 29.0
    xyz = np.where(f > d, f**3, 3 * d * d * (f - 4.0 / 29.0)) * _D65
    lin = xyz @ _XYZ_TO_RGB.T
    lin_pos = np.maximum(lin, 0.0)
    return np.where(lin <= 0.0031308, 12.92 * lin, 1.055 * lin_pos ** (1 / 2.4) - 0.055)


@cache
def _ramp() -> tuple[np.ndarray, np.ndarray]:
    t = np.linspace(0.0, 1.0, 256)
    lightness = 97.0 - 70.0 * t  # strictly decreasing: the order reads at a glance
    hue = np.deg2rad(100.0 + 190.0 * t)  # pale yellow -> green -> teal -> deep blue
    chroma = 30.0 + 25.0 * np.sin(np.pi * t)
    # largest chroma <= the target inside the sRGB gamut (bisection on a scale factor)
    lo, hi = np.zeros_like(t), np.ones_like(t)
    for _ in range(40):
        mid = (lo + hi) / 2
        c = chroma * mid
        rgb = _lab_to_srgb(np.stack([lightness, c * np.cos(hue), c * np.sin(hue)], axis=-1))
        ok = ((rgb >= 0.0) & (rgb <= 1.0)).all(axis=-1)
        lo, hi = np.where(ok, mid, lo), np.where(ok, hi, mid)
    c = chroma * lo
    rgb = _lab_to_srgb(np.stack([lightness, c * np.cos(hue), c * np.sin(hue)], axis=-1))
    bgr = np.rint(np.clip(rgb, 0.0, 1.0)[:, ::-1] * 255.0).astype(np.uint8)
    return bgr, lightness


def colour_ramp() -> np.ndarray:
    """The figure's colour ramp, (256, 3) uint8 BGR, from 0 (pale) to 1 (dark).

    Computed in CIE L*a*b*: lightness falls linearly from 97 to 27 (so the
    order of values is read from lightness alone, also in grey print) while
    the hue turns from yellow through green to blue; chroma is the largest in
    the sRGB gamut up to 30-55.
    """
    return _ramp()[0].copy()


# ------------------------------------------------------------------ id and height colours


def id_colours(ids: np.ndarray) -> np.ndarray:
    """A stable, well-spread colour per integer id (uint8 RGB)."""
    h = (np.asarray(ids, dtype=np.uint64) * np.uint64(0x9E3779B97F4A7C15)) >> np.uint64(40)
    rgb = np.stack([(h >> np.uint64(s)) & np.uint64(0xFF) for s in (0, 8, 16)], axis=1)
    return (60 + (rgb.astype(np.int64) * 195) // 255).astype(np.uint8)


def height_colours(z: np.ndarray) -> np.ndarray:
    """A colour per height (uint8 RGB): blue (low) to red (high) between the 2nd and
    98th percentiles of ``z``."""
    if z.size == 0:
        return np.zeros((0, 3), dtype=np.uint8)
    lo, hi = np.percentile(z, [2, 98])
    t = np.clip((z - lo) / max(hi - lo, 1e-9), 0, 1)
    return np.stack([255 * t, 80 + 120 * (1 - np.abs(2 * t - 1)), 255 * (1 - t)], axis=1).astype(
        np.uint8
    )


# ------------------------------------------------------------------ drawing

_FONT = cv2.FONT_HERSHEY_SIMPLEX
_INK = (40, 40, 40)
_GREY_INK = (110, 110, 110)
_FAINT_INK = (150, 150, 150)
_WHITE = (255, 255, 255)
_EMPTY = (232, 232, 232)  # a row with no support: no row percentage
_MARGIN = 18
_PAD = 8


def _ascii(s: str, limit: int = 32) -> str:
    """Hershey fonts draw ASCII only: other characters become '?'."""
    out = "".join(ch if " " <= ch <= "~" else "?" for ch in str(s))
    return out if len(out) <= limit else out[: limit - 3] + "..."


def text_size(s: str, scale: float, thick: int = 1) -> tuple[int, int, int]:
    """(width, height, baseline) in pixels of ``s`` drawn at ``scale`` and ``thick``."""
    (w, h), base = cv2.getTextSize(s, _FONT, scale, thick)
    return int(w), int(h), int(base)


def put_text(
    img: np.ndarray,
    s: str,
    x: int,
    y_top: int,
    scale: float,
    colour: tuple[int, int, int],
    thick: int = 1,
) -> None:
    """Draw ``s`` on ``img`` with its top-left corner at (``x``, ``y_top``): the figures'
    Hershey font, antialiased, in ``colour`` (BGR)."""
    _, h, _ = text_size(s, scale, thick)
    cv2.putText(img, s, (int(x), int(y_top + h)), _FONT, scale, colour, thick, cv2.LINE_AA)


def put_text_vertical(
    img: np.ndarray, s: str, x: int, y_bottom: int, scale: float, colour: tuple[int, int, int]
) -> None:
    """Text read from bottom to top, its left (first) end at ``y_bottom``."""
    w, h, base = text_size(s, scale)
    patch = np.full((h + base + 2, w + 2, 3), 255, dtype=np.uint8)
    put_text(patch, s, 1, 1, scale, colour)
    rot = cv2.rotate(patch, cv2.ROTATE_90_COUNTERCLOCKWISE)
    ph, pw = rot.shape[:2]
    y0 = int(y_bottom) - ph
    img[y0 : y0 + ph, int(x) : int(x) + pw] = np.minimum(img[y0 : y0 + ph, x : x + pw], rot)


def _check_score(name: str, v: float | None) -> float | None:
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, int | float | np.floating | np.integer):
        raise InputError(f"write_confusion_png: {name} = {v!r} must be a number in 0..1 or None")
    f = float(v)
    if not 0.0 <= f <= 1.0:
        raise InputError(f"write_confusion_png: {name} = {v!r} is out of range; valid: 0..1")
    return f


def write_confusion_png(
    path: str | os.PathLike[str],
    confusion: np.ndarray,
    class_names: Sequence[str],
    *,
    title: str | None = None,
    overall_accuracy: float | None = None,
    miou: float | None = None,
) -> np.ndarray:
    """Draw a confusion matrix and write it as a PNG.

    Rows are the truth, columns the prediction. Each cell shows its count and
    its share of the row (the diagonal share is the class's recall) and is
    coloured by that share with :func:`colour_ramp`; diagonal cells are
    outlined. A row with no support is grey with "-" as its share. The row
    totals (support) are on the right, a colour bar with the legend below.

    Parameters
    ----------
    path : str or path
        PNG file to write; missing parent directories are created.
    confusion : (n, n) integer array, >= 0, n = 1..64
    class_names : sequence of n distinct str
        Drawn in ASCII (other characters as '?'), at most 32 characters.
    title : str, optional
        Default "Confusion matrix".
    overall_accuracy, miou : float in 0..1, optional
        Shown in the legend line when given.

    Returns
    -------
    (h, w, 3) uint8
        The image written, in OpenCV's BGR order. The same inputs give the
        same pixels and PNG bytes (no timestamp is written).

    Raises
    ------
    InputError
        If the matrix or names are invalid, a score is out of 0..1, or the
        file cannot be written.
    """
    try:
        rep = classification_report(confusion, class_names)
    except WorkerError as exc:
        raise InputError(f"write_confusion_png: {exc}") from exc
    n = rep.n_classes
    if n > MAX_FIGURE_CLASSES:
        raise InputError(
            f"write_confusion_png: {n} classes is too many to draw; valid: 1..{MAX_FIGURE_CLASSES}"
        )
    oa = _check_score("overall_accuracy", overall_accuracy)
    mi = _check_score("miou", miou)
    img = _draw(rep, title, oa, mi)
    data = png_bytes(img, compression=6)
    if data is None:  # pragma: no cover - imencode of a uint8 BGR image does not fail
        raise InputError(f"write_confusion_png: PNG encoding of {path} failed")
    p = Path(path)
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        write_bytes(p, data)  # NAME.part, fsync, rename
    except OSError as exc:
        raise InputError(f"write_confusion_png: cannot write {p}: {exc}") from exc
    return img


def _draw(
    rep: ClassificationReport, title: str | None, oa: float | None, mi: float | None
) -> np.ndarray:
    n = rep.n_classes
    conf = np.array(rep.confusion, dtype=np.int64).reshape(n, n)
    support = np.array(rep.support, dtype=np.int64)
    share = np.divide(conf, support[:, None], out=np.zeros(conf.shape), where=support[:, None] > 0)
    ramp, lightness = _ramp()
    names = [_ascii(s) for s in rep.class_names]

    s_count, s_pct, s_label, s_small, s_title = 0.45, 0.38, 0.45, 0.4, 0.62
    counts = [[f"{int(v):,}" for v in row] for row in conf]
    pcts = [[f"{100 * v:.1f}%" if support[i] > 0 else "-" for v in share[i]] for i in range(n)]
    cw = max(
        64,
        max(text_size(s, s_count)[0] for row in counts for s in row) + 2 * _PAD + 4,
        text_size("100.0%", s_pct)[0] + 2 * _PAD,
    )
    _, hc, bc = text_size("0", s_count)
    _, hp, bp = text_size("0%", s_pct)
    ch = max(40, hc + bc + 6 + hp + bp + 2 * _PAD)

    label_w = [text_size(s, s_label)[0] for s in names]
    _, label_h, label_b = text_size("Ag", s_label)
    horizontal = max(label_w) <= cw - 6
    col_head = (label_h + label_b + _PAD) if horizontal else (max(label_w) + _PAD)
    row_head = max(label_w) + 2 * _PAD
    axis_w = label_h + label_b + _PAD  # the vertical "truth" title
    sup_txt = [f"{int(v):,}" for v in support]
    sup_w = max(text_size(s, s_small)[0] for s in [*sup_txt, "support"]) + 2 * _PAD

    title_s = _ascii(title if title is not None else "Confusion matrix", 80)
    legend = []
    if oa is not None:
        legend.append(f"OA {oa:.3f}")
    if mi is not None:
        legend.append(f"mIoU {mi:.3f}")
    legend.append(f"{rep.total:,} points")
    legend_s = "   ".join(legend)
    notes = "rows: truth, columns: predicted; colour and %: share of the row (diagonal = recall)"
    _, th, tb = text_size(title_s, s_title, 2)
    _, sh, sb = text_size(legend_s, s_small)

    grid_w = n * cw
    grid_x = _MARGIN + axis_w + row_head
    top = _MARGIN
    y_title = top
    y_legend = y_title + th + tb + 6
    y_pred_axis = y_legend + sh + sb + 12
    y_heads = y_pred_axis + label_h + label_b + 6
    grid_y = y_heads + col_head
    grid_h = n * ch
    y_bar = grid_y + grid_h + 16
    bar_h = 12
    y_bar_ticks = y_bar + bar_h + 4
    y_notes = y_bar_ticks + sh + sb + 8
    height = y_notes + sh + sb + _MARGIN
    bar_w = max(grid_w, 200)
    width = max(
        grid_x + grid_w + sup_w + _MARGIN,
        grid_x + bar_w + _MARGIN,
        _MARGIN + text_size(title_s, s_title, 2)[0] + _MARGIN,
        _MARGIN + text_size(legend_s, s_small)[0] + _MARGIN,
        _MARGIN + text_size(notes, s_small)[0] + _MARGIN,
    )
    img = np.full((height, width, 3), 255, dtype=np.uint8)

    put_text(img, title_s, _MARGIN, y_title, s_title, _INK, 2)
    put_text(img, legend_s, _MARGIN, y_legend, s_small, _INK)

    # axis titles
    pw = text_size("predicted", s_label)[0]
    put_text(img, "predicted", grid_x + (grid_w - pw) // 2, y_pred_axis, s_label, _GREY_INK)
    tw = text_size("truth", s_label)[0]
    put_text_vertical(img, "truth", _MARGIN, grid_y + (grid_h + tw) // 2, s_label, _GREY_INK)

    # column heads (predicted classes), row heads (true classes)
    for j, s in enumerate(names):
        x0 = grid_x + j * cw
        if horizontal:
            put_text(img, s, x0 + (cw - label_w[j]) // 2, y_heads, s_label, _INK)
        else:
            xc = x0 + (cw - (label_h + label_b + 2)) // 2
            put_text_vertical(img, s, xc, grid_y - _PAD // 2, s_label, _INK)
    for i, s in enumerate(names):
        y0 = grid_y + i * ch
        put_text(img, s, grid_x - _PAD - label_w[i], y0 + (ch - label_h) // 2, s_label, _INK)

    # cells
    for i in range(n):
        for j in range(n):
            x0, y0 = grid_x + j * cw, grid_y + i * ch
            if support[i] > 0:
                k = int(np.rint(share[i, j] * 255))
                fill = tuple(int(v) for v in ramp[k])
                ink = _INK if lightness[k] > 62 else _WHITE
                if conf[i, j] == 0:
                    ink = _FAINT_INK  # empty cells recede (their share is 0: a pale fill)
            else:
                fill, ink = _EMPTY, _GREY_INK
            cv2.rectangle(img, (x0 + 1, y0 + 1), (x0 + cw - 2, y0 + ch - 2), fill, cv2.FILLED)
            if i == j:
                cv2.rectangle(img, (x0 + 1, y0 + 1), (x0 + cw - 2, y0 + ch - 2), _INK, 2)
            a, b = counts[i][j], pcts[i][j]
            wa, wb = text_size(a, s_count)[0], text_size(b, s_pct)[0]
            ya = y0 + (ch - (hc + bc + 6 + hp + bp // 2)) // 2
            put_text(img, a, x0 + (cw - wa) // 2, ya, s_count, ink)
            put_text(img, b, x0 + (cw - wb) // 2, ya + hc + bc + 6, s_pct, ink)

    # support column
    sx = grid_x + grid_w + _PAD
    put_text(img, "support", sx, grid_y - sh - sb - 4, s_small, _GREY_INK)
    for i, s in enumerate(sup_txt):
        put_text(img, s, sx, grid_y + i * ch + (ch - sh) // 2, s_small, _GREY_INK)

    # colour bar 0..100 % under the grid, with ticks
    xs = np.minimum((np.arange(bar_w) * 256) // bar_w, 255)
    img[y_bar : y_bar + bar_h, grid_x : grid_x + bar_w] = ramp[xs][None, :, :]
    cv2.rectangle(img, (grid_x, y_bar), (grid_x + bar_w - 1, y_bar + bar_h - 1), _GREY_INK, 1)
    for frac, s in ((0.0, "0%"), (0.5, "50%"), (1.0, "100%")):
        w = text_size(s, s_small)[0]
        x = grid_x + int(frac * (bar_w - 1))
        put_text(
            img, s, min(max(x - w // 2, grid_x), grid_x + bar_w - w), y_bar_ticks, s_small, _INK
        )
    put_text(img, notes, _MARGIN, y_notes, s_small, _GREY_INK)
    return img


# ------------------------------------------------------------------ convergence


def write_convergence_png(
    path: Path, loglik: np.ndarray, clusters: np.ndarray, *, burn_in: int, map_sweep: int
) -> None:
    """The sampler's convergence figure: log-likelihood and clusters per Gibbs sweep
    (two panels; the burn-in shaded, the maximum a-posteriori sweep marked)."""
    W, H, L, R, T, G = 900, 560, 90, 20, 40, 50  # size, margins, gap between the panels
    img = np.full((H, W, 3), 255, np.uint8)
    S = len(loglik)
    ph = (H - T - G - 40) // 2
    put_text(
        img,
        f"IGMM convergence ({S} sweeps, MAP sample at sweep {map_sweep})",
        L,
        8,
        0.6,
        (0, 0, 0),
    )
    for row, (vals, name) in enumerate(((loglik, "log-likelihood"), (clusters, "clusters"))):
        y0 = T + row * (ph + G)
        x0, x1 = L, W - R
        v = np.asarray(vals, dtype=np.float64)
        ok = np.isfinite(v)
        lo, hi = (float(v[ok].min()), float(v[ok].max())) if ok.any() else (0.0, 1.0)
        if hi <= lo:
            lo, hi = lo - 1.0, hi + 1.0
        if S > 1 and burn_in > 0:
            bx = x0 + int((x1 - x0) * min(burn_in, S - 1) / (S - 1))
            img[y0 : y0 + ph, x0:bx] = (235, 235, 235)
        cv2.rectangle(img, (x0, y0), (x1, y0 + ph), (0, 0, 0), 1)
        xs = x0 + (x1 - x0) * np.arange(S) / max(S - 1, 1)
        ys = y0 + ph - (ph - 4) * (v - lo) / (hi - lo) - 2
        pts = np.c_[xs, np.where(ok, ys, y0 + ph)].astype(np.int32)
        cv2.polylines(img, [pts[ok]], False, (180, 80, 20), 2, cv2.LINE_AA)
        if 0 <= map_sweep < S:
            mx = int(xs[map_sweep])
            cv2.line(img, (mx, y0), (mx, y0 + ph), (40, 40, 220), 1, cv2.LINE_AA)
        put_text(img, name, x0 + 6, y0 + 4, 0.5, (0, 0, 0))
        put_text(img, f"{hi:.4g}", 4, y0, 0.4, (0, 0, 0))
        put_text(img, f"{lo:.4g}", 4, y0 + ph - 12, 0.4, (0, 0, 0))
    put_text(img, "sweep", W // 2 - 20, H - 24, 0.5, (0, 0, 0))
    put_text(img, "0", L, H - 40, 0.4, (0, 0, 0))
    put_text(img, str(max(S - 1, 0)), W - R - 24, H - 40, 0.4, (0, 0, 0))
    data = png_bytes(img)
    if data is None:
        raise JobError(f"{path}: could not encode the convergence figure")
    write_bytes(path, data)  # NAME.part, fsync, rename


# ------------------------------------------------------------------ elevation maps

MIN_MAP_PIXELS = 800
"""Long side of an elevation map's raster area, at least (pixels)."""


def nice_step(span: float, target: int) -> float:
    """A round step (1, 2 or 5 x 10^k) giving about ``target`` intervals over ``span``."""
    if not (np.isfinite(span) and span > 0):
        return 1.0
    raw = span / max(target, 1)
    mag = 10.0 ** np.floor(np.log10(raw))
    for m in (1.0, 2.0, 5.0, 10.0):
        if raw <= m * mag:
            return float(m * mag)
    return float(10.0 * mag)  # pragma: no cover - the loop always returns


def _fmt_m(v: float, step: float) -> str:
    v = round(v / step) * step + 0.0  # no "-0"
    decimals = max(0, -int(np.floor(np.log10(step)))) if step < 1 else 0
    return f"{v:.{decimals}f}"


def elevation_map(
    z: np.ndarray,
    shade: np.ndarray,
    *,
    cell: float,
    title: str,
    z_range: tuple[float, float] | None = None,
    min_pixels: int = MIN_MAP_PIXELS,
) -> np.ndarray:
    """An elevation raster drawn as a map: coloured by height (viridis, the viewer's
    colormap for the same raster) under its hillshade, a colour bar in metres, a scale
    bar in metres and a north arrow; no-data cells light grey.

    Parameters
    ----------
    z : (H, W) float array
        Heights (metres), row 0 the north edge, NaN where there is no data.
    shade : (H, W) uint8
        Its hillshade (``workers.surface_models.hillshade``).
    cell : float
        Cell side in metres (> 0).
    title : str
        Drawn above the map (ASCII).
    z_range : (float, float), optional
        Heights of the colour bar's ends (default: the finite heights' range).
    min_pixels : int
        Long side of the map area at least this many pixels: each cell becomes a
        square of ``ceil(min_pixels / max(H, W))`` pixels (rasters already that
        large keep one pixel per cell).

    Returns
    -------
    (h, w, 3) uint8 BGR image.
    """
    a = np.asarray(z)
    s = np.asarray(shade)
    if a.ndim != 2 or a.size == 0 or s.shape != a.shape:
        raise InputError(f"elevation_map: z {a.shape} and shade {s.shape} must be one (H, W)")
    if not (np.isfinite(cell) and cell > 0):
        raise InputError(f"elevation_map: cell = {cell!r} must be > 0 metres")
    ok = np.isfinite(a)
    if z_range is None:
        lo, hi = (float(a[ok].min()), float(a[ok].max())) if ok.any() else (0.0, 1.0)
    else:
        lo, hi = float(z_range[0]), float(z_range[1])
    if not hi > lo:
        lo, hi = lo - 0.5, lo + 0.5
    rgb = np.empty((*a.shape, 3), np.uint8)
    for r0 in range(0, a.shape[0], 256):  # by bands of rows: the map's memory is its pixels
        band = slice(r0, r0 + 256)
        t = np.clip(
            (np.where(ok[band], a[band].astype(np.float64), lo) - lo) / (hi - lo), 0.0, 1.0
        )
        colour = cv2.applyColorMap(np.rint(t * 255).astype(np.uint8), cv2.COLORMAP_VIRIDIS)
        light = 0.45 + 0.55 * (s[band].astype(np.float64) / 255.0)  # darkens, never hides
        rgb[band] = np.clip(colour * light[..., None], 0, 255).astype(np.uint8)
    rgb[~ok] = (225, 225, 225)
    k = max(1, int(np.ceil(min_pixels / max(a.shape))))
    rgb = np.repeat(np.repeat(rgb, k, axis=0), k, axis=1)
    mh, mw = rgb.shape[:2]
    px_per_m = k / cell

    m, top, bar_w, label_w, bottom = 24, 48, 22, 90, 70
    w = m + mw + m + bar_w + label_w
    h = top + mh + bottom
    img = np.full((h, w, 3), 255, np.uint8)
    img[top : top + mh, m : m + mw] = rgb
    cv2.rectangle(img, (m - 1, top - 1), (m + mw, top + mh), _INK, 1)
    put_text(img, _ascii(title, 90), m, 14, 0.6, _INK, 1)

    # colour bar, high at the top, ticks at round heights
    bx = m + mw + m
    ramp = cv2.applyColorMap(
        np.linspace(255, 0, mh).astype(np.uint8)[:, None], cv2.COLORMAP_VIRIDIS
    ).reshape(mh, 3)
    img[top : top + mh, bx : bx + bar_w] = ramp[:, None, :]
    cv2.rectangle(img, (bx - 1, top - 1), (bx + bar_w, top + mh), _INK, 1)
    step = nice_step(hi - lo, 6)
    tick = np.ceil(lo / step) * step
    while tick <= hi + 1e-9:
        y = top + round(float((hi - tick) / (hi - lo) * (mh - 1)))
        cv2.line(img, (bx + bar_w, y), (bx + bar_w + 5, y), _INK, 1)
        put_text(img, _fmt_m(tick, step), bx + bar_w + 8, y - 6, 0.42, _INK)
        tick += step
    put_text(img, "height (m)", bx - 4, top + mh + 8, 0.42, _INK)

    # scale bar: a round length of about a quarter of the map's width
    width_m = mw / px_per_m
    length = nice_step(width_m / 4, 1)
    if length * px_per_m > mw * 0.6:
        length = nice_step(width_m / 8, 1)
    sx, sy = m, top + mh + 26
    seg = round(float(length * px_per_m))
    for i in range(4):
        x0, x1 = sx + i * seg // 4, sx + (i + 1) * seg // 4
        cv2.rectangle(img, (x0, sy), (x1, sy + 8), _INK, -1 if i % 2 == 0 else 1)
    put_text(img, "0", sx - 3, sy + 12, 0.42, _INK)
    label = f"{_fmt_m(length, length)} m"
    put_text(img, label, sx + seg - text_size(label, 0.42)[0] // 2, sy + 12, 0.42, _INK)
    info = f"cell {cell:g} m; {a.shape[1]} x {a.shape[0]} cells; grey: no data"
    put_text(img, info, sx + seg + 60, sy - 2, 0.42, _GREY_INK)

    # north arrow in the map's top-right corner
    nx, ny = m + mw - 22, top + 14
    cv2.arrowedLine(img, (nx, ny + 34), (nx, ny), _WHITE, 3, cv2.LINE_AA, tipLength=0.35)
    cv2.arrowedLine(img, (nx, ny + 34), (nx, ny), _INK, 1, cv2.LINE_AA, tipLength=0.35)
    put_text(img, "N", nx - 5, ny + 38, 0.45, _WHITE, 2)
    put_text(img, "N", nx - 5, ny + 38, 0.45, _INK, 1)
    return img
