"""Evaluation of a classification against ground truth (thesis ch. 5).

:func:`evaluation` maps the ground-truth label codes through a
:class:`~pipeline.model.classmaps.ClassMap`, counts the confusion matrix against the
predicted class indices and returns the scores of
:func:`workers.metrics.classification_report` as a JSON-ready dict.
:func:`write_confusion_png` draws the confusion matrix as a PNG with OpenCV.

Which points count: a point is evaluated when its truth code is mapped by the
class map and it has a predicted class (index >= 0). Points whose truth code is
unmapped (``points_unmapped``) and points left unclassified (prediction -1,
``points_unclassified``) are excluded from every score; both are counted in
``points_ignored``, so that an abstaining classifier is visible in the report.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from functools import cache
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pipeline.errors import InputError
from pipeline.io.atomic import write_bytes
from pipeline.model.classmaps import ClassMap
from workers.errors import WorkerError
from workers.metrics import ClassificationReport, classification_report, confusion_matrix

__all__ = [
    "StreamingEvaluation",
    "colour_ramp",
    "evaluation",
    "patch_truth",
    "plane_evaluation",
    "write_confusion_png",
]

MAX_FIGURE_CLASSES = 64

# ------------------------------------------------------------------ evaluation


def evaluation(
    truth_codes: np.ndarray, pred_index: np.ndarray, class_map: ClassMap
) -> dict[str, Any]:
    """Scores of ``pred_index`` against ``truth_codes``, as a JSON-ready dict.

    Parameters
    ----------
    truth_codes : (n,) integer array
        Ground-truth label codes in the class map's input codes (LAS
        classification, fine Oakland codes, ...); unmapped codes are ignored.
    pred_index : (n,) integer array
        Predicted model class indices, -1 for an unclassified point.
    class_map : ClassMap

    Returns
    -------
    dict
        ``class_map`` (its name), ``classes``, ``codes`` (LAS code per class),
        ``overall_accuracy``, ``miou`` (classes with support > 0), ``miou_all``,
        ``per_class`` {name: {precision, recall, f1, iou, support}},
        ``confusion`` (rows truth, columns predicted), ``points``,
        ``points_evaluated``, ``points_ignored`` = ``points_unmapped`` +
        ``points_unclassified``. Undefined scores are None (see
        :mod:`workers.metrics`).

    Raises
    ------
    InputError
        If the arrays are not 1-D integers of the same length or a predicted
        index is out of -1..n_classes-1.

    See Also
    --------
    StreamingEvaluation : the same scores from the points in parts (block by block).
    """
    acc = StreamingEvaluation(class_map)
    acc.add(truth_codes, pred_index)
    return acc.result()


class StreamingEvaluation:
    """:func:`evaluation` of points given in parts: the confusion matrix and the
    ignored-point counts are sums over the parts, so the result does not depend
    on how the points are split, and memory is one part's.

    Parameters
    ----------
    class_map : ClassMap
        Maps the truth codes to the model's class indices.

    Examples
    --------
    >>> acc = StreamingEvaluation(class_map)  # doctest: +SKIP
    >>> for truth, pred in parts:  # doctest: +SKIP
    ...     acc.add(truth, pred)
    >>> acc.result() == evaluation(all_truth, all_pred, class_map)  # doctest: +SKIP
    True
    """

    def __init__(self, class_map: ClassMap) -> None:
        self.class_map = class_map
        self.confusion = np.zeros((class_map.n_classes, class_map.n_classes), dtype=np.int64)
        self.points = 0
        self.unmapped = 0
        self.unclassified = 0

    def add(self, truth_codes: np.ndarray, pred_index: np.ndarray) -> None:
        """Count one part's points (the arguments of :func:`evaluation`).

        Raises
        ------
        InputError
            As :func:`evaluation`, for this part's arrays.
        """
        truth_arr = np.asarray(truth_codes)
        pred = np.asarray(pred_index)
        if truth_arr.ndim != 1 or pred.ndim != 1 or truth_arr.shape != pred.shape:
            raise InputError(
                "evaluation: truth_codes and pred_index must be 1-D arrays of the same length, "
                f"got shapes {truth_arr.shape} and {pred.shape}"
            )
        cmap = self.class_map
        n_cls = cmap.n_classes
        if pred.size:
            if pred.dtype == np.bool_ or not np.issubdtype(pred.dtype, np.integer):
                raise InputError(
                    f"evaluation: pred_index must be integers, got dtype {pred.dtype}"
                )
            pred = pred.astype(np.int64)
            lo, hi = int(pred.min()), int(pred.max())
            if lo < -1 or hi >= n_cls:
                bad = lo if lo < -1 else hi
                raise InputError(
                    f"evaluation: predicted class index {bad} is out of range; valid: "
                    f"-1..{n_cls - 1} (class map {cmap.name!r}, -1 = unclassified)"
                )
        else:
            pred = np.zeros(0, dtype=np.int64)
        truth = cmap.index_of(truth_arr).astype(np.int64)
        self.confusion += confusion_matrix(truth, pred, n_cls)
        self.points += int(truth.size)
        self.unmapped += int((truth < 0).sum())
        self.unclassified += int(((truth >= 0) & (pred < 0)).sum())

    def result(self) -> dict[str, Any]:
        """The scores of every point added so far, as :func:`evaluation` returns them."""
        cmap = self.class_map
        rep = classification_report(self.confusion, cmap.classes)
        return {
            "class_map": cmap.name,
            "classes": list(cmap.classes),
            "codes": list(cmap.codes),
            "overall_accuracy": rep.overall_accuracy,
            "miou": rep.miou,
            "miou_all": rep.miou_all,
            "per_class": {
                name: {
                    "precision": rep.precision[k],
                    "recall": rep.recall[k],
                    "f1": rep.f1[k],
                    "iou": rep.iou[k],
                    "support": rep.support[k],
                }
                for k, name in enumerate(rep.class_names)
            },
            "confusion": [list(row) for row in rep.confusion],
            "points": self.points,
            "points_evaluated": rep.total,
            "points_ignored": self.unmapped + self.unclassified,
            "points_unmapped": self.unmapped,
            "points_unclassified": self.unclassified,
        }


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


def _size(s: str, scale: float, thick: int = 1) -> tuple[int, int, int]:
    (w, h), base = cv2.getTextSize(s, _FONT, scale, thick)
    return int(w), int(h), int(base)


def _put(
    img: np.ndarray,
    s: str,
    x: int,
    y_top: int,
    scale: float,
    colour: tuple[int, int, int],
    thick: int = 1,
) -> None:
    _, h, _ = _size(s, scale, thick)
    cv2.putText(img, s, (int(x), int(y_top + h)), _FONT, scale, colour, thick, cv2.LINE_AA)


def _put_vertical(
    img: np.ndarray, s: str, x: int, y_bottom: int, scale: float, colour: tuple[int, int, int]
) -> None:
    """Text read from bottom to top, its left (first) end at ``y_bottom``."""
    w, h, base = _size(s, scale)
    patch = np.full((h + base + 2, w + 2, 3), 255, dtype=np.uint8)
    _put(patch, s, 1, 1, scale, colour)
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
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 6])
    if not ok:  # pragma: no cover - imencode of a uint8 BGR image does not fail
        raise InputError(f"write_confusion_png: PNG encoding of {path} failed")
    p = Path(path)
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        write_bytes(p, buf.tobytes())  # NAME.part, fsync, rename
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
        max(_size(s, s_count)[0] for row in counts for s in row) + 2 * _PAD + 4,
        _size("100.0%", s_pct)[0] + 2 * _PAD,
    )
    _, hc, bc = _size("0", s_count)
    _, hp, bp = _size("0%", s_pct)
    ch = max(40, hc + bc + 6 + hp + bp + 2 * _PAD)

    label_w = [_size(s, s_label)[0] for s in names]
    _, label_h, label_b = _size("Ag", s_label)
    horizontal = max(label_w) <= cw - 6
    col_head = (label_h + label_b + _PAD) if horizontal else (max(label_w) + _PAD)
    row_head = max(label_w) + 2 * _PAD
    axis_w = label_h + label_b + _PAD  # the vertical "truth" title
    sup_txt = [f"{int(v):,}" for v in support]
    sup_w = max(_size(s, s_small)[0] for s in [*sup_txt, "support"]) + 2 * _PAD

    title_s = _ascii(title if title is not None else "Confusion matrix", 80)
    legend = []
    if oa is not None:
        legend.append(f"OA {oa:.3f}")
    if mi is not None:
        legend.append(f"mIoU {mi:.3f}")
    legend.append(f"{rep.total:,} points")
    legend_s = "   ".join(legend)
    notes = "rows: truth, columns: predicted; colour and %: share of the row (diagonal = recall)"
    _, th, tb = _size(title_s, s_title, 2)
    _, sh, sb = _size(legend_s, s_small)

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
        _MARGIN + _size(title_s, s_title, 2)[0] + _MARGIN,
        _MARGIN + _size(legend_s, s_small)[0] + _MARGIN,
        _MARGIN + _size(notes, s_small)[0] + _MARGIN,
    )
    img = np.full((height, width, 3), 255, dtype=np.uint8)

    _put(img, title_s, _MARGIN, y_title, s_title, _INK, 2)
    _put(img, legend_s, _MARGIN, y_legend, s_small, _INK)

    # axis titles
    pw = _size("predicted", s_label)[0]
    _put(img, "predicted", grid_x + (grid_w - pw) // 2, y_pred_axis, s_label, _GREY_INK)
    tw = _size("truth", s_label)[0]
    _put_vertical(img, "truth", _MARGIN, grid_y + (grid_h + tw) // 2, s_label, _GREY_INK)

    # column heads (predicted classes), row heads (true classes)
    for j, s in enumerate(names):
        x0 = grid_x + j * cw
        if horizontal:
            _put(img, s, x0 + (cw - label_w[j]) // 2, y_heads, s_label, _INK)
        else:
            xc = x0 + (cw - (label_h + label_b + 2)) // 2
            _put_vertical(img, s, xc, grid_y - _PAD // 2, s_label, _INK)
    for i, s in enumerate(names):
        y0 = grid_y + i * ch
        _put(img, s, grid_x - _PAD - label_w[i], y0 + (ch - label_h) // 2, s_label, _INK)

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
            wa, wb = _size(a, s_count)[0], _size(b, s_pct)[0]
            ya = y0 + (ch - (hc + bc + 6 + hp + bp // 2)) // 2
            _put(img, a, x0 + (cw - wa) // 2, ya, s_count, ink)
            _put(img, b, x0 + (cw - wb) // 2, ya + hc + bc + 6, s_pct, ink)

    # support column
    sx = grid_x + grid_w + _PAD
    _put(img, "support", sx, grid_y - sh - sb - 4, s_small, _GREY_INK)
    for i, s in enumerate(sup_txt):
        _put(img, s, sx, grid_y + i * ch + (ch - sh) // 2, s_small, _GREY_INK)

    # colour bar 0..100 % under the grid, with ticks
    xs = np.minimum((np.arange(bar_w) * 256) // bar_w, 255)
    img[y_bar : y_bar + bar_h, grid_x : grid_x + bar_w] = ramp[xs][None, :, :]
    cv2.rectangle(img, (grid_x, y_bar), (grid_x + bar_w - 1, y_bar + bar_h - 1), _GREY_INK, 1)
    for frac, s in ((0.0, "0%"), (0.5, "50%"), (1.0, "100%")):
        w = _size(s, s_small)[0]
        x = grid_x + int(frac * (bar_w - 1))
        _put(img, s, min(max(x - w // 2, grid_x), grid_x + bar_w - w), y_bar_ticks, s_small, _INK)
    _put(img, notes, _MARGIN, y_notes, s_small, _GREY_INK)
    return img


def patch_truth(
    point_patch: np.ndarray, point_truth: np.ndarray, patch_ids: np.ndarray
) -> np.ndarray:
    """The true plane of each patch: the most common true plane id of its points
    (-1 = non-planar truth, -2 = a patch without points)."""
    ids = np.asarray(patch_ids, dtype=np.int64)
    pp = np.asarray(point_patch, dtype=np.int64)
    tt = np.asarray(point_truth, dtype=np.int64)
    m = pp >= 0
    order = np.argsort(ids, kind="stable")
    pos = np.searchsorted(ids[order], pp[m])
    pos = order[np.minimum(pos, ids.size - 1)]
    ok = ids[pos] == pp[m]
    pos, t = pos[ok], tt[m][ok]
    out = np.full(ids.size, -2, np.int64)
    if pos.size == 0:
        return out
    span = int(t.max()) + 2
    key = pos * span + (t + 1)
    u, c = np.unique(key, return_counts=True)
    patch, val = u // span, u % span - 1
    best = np.lexsort((-c, patch))
    first = np.r_[True, patch[best][1:] != patch[best][:-1]]
    out[patch[best][first]] = val[best][first]
    return out


def plane_evaluation(
    patch_plane: np.ndarray, truth: np.ndarray, *, min_patches: int = 3
) -> dict[str, Any]:
    """Scores of a clustering of plane patches against their true planes (thesis ch. 6).

    ``truth`` is each patch's true plane (:func:`patch_truth`). The adjusted Rand
    index is over the patches with a true plane; a patch the clustering left
    out (plane -1) and a patch whose truth is non-planar count as a cluster of
    their own. Plane counts are of planes with at least ``min_patches`` patches.
    """
    from workers.metrics import adjusted_rand_index

    pl = np.asarray(patch_plane, dtype=np.int64)
    tr = np.asarray(truth, dtype=np.int64)
    solo = -10 - np.arange(pl.size)
    has = tr >= 0
    pred = np.where(pl >= 0, pl, solo)
    ari = adjusted_rand_index(tr[has], pred[has]) if has.any() else None
    _, tc = np.unique(tr[has], return_counts=True)
    _, pc = np.unique(pl[pl >= 0], return_counts=True)
    n_true = int((tc >= min_patches).sum())
    n_pred = int((pc >= min_patches).sum())
    return {
        "ari": None if ari is None else round(float(ari), 5),
        "true_planes": n_true,
        "planes": n_pred,
        "plane_count_ratio": round(n_pred / n_true, 4) if n_true else None,
        "patches": int(pl.size),
        "patches_with_true_plane": int(has.sum()),
    }
