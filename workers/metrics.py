"""Evaluation of a per-point classification (thesis ch. 5).

Chapter 5 of the thesis evaluates the mCRF classifier by confusion matrices of
ground truth against prediction and per-class accuracies. This module computes
the confusion matrix and the usual scores derived from it, so that the
project's results can be compared with the thesis and with published benchmarks
(Oakland 3-D, Munoz et al. CVPR 2009).

Definitions, with C the (n_classes, n_classes) confusion matrix (rows = truth,
columns = prediction), TP_k = C[k, k], FP_k = column sum - TP_k, FN_k = row
sum - TP_k:

* overall accuracy: trace(C) / sum(C);
* precision_k = TP_k / (TP_k + FP_k), recall_k = TP_k / (TP_k + FN_k);
* f1_k = 2 TP_k / (2 TP_k + FP_k + FN_k), which is the harmonic mean of
  precision and recall whenever both are defined and not both zero;
* iou_k (Jaccard index) = TP_k / (TP_k + FP_k + FN_k);
* support_k = row sum (points of class k in the truth);
* miou = mean IoU over the classes with support > 0 (a class absent from the
  truth does not count, even when it was predicted);
* miou_all = mean IoU over all classes, an undefined IoU (class neither in the
  truth nor predicted) counting as 0.

Undefined values (a ratio 0 / 0) are ``None``, never NaN, so that a report
serialises to strict JSON.

Clusterings (the planes of ch. 6) are scored by the adjusted Rand index
(Hubert & Arabie 1985): the Rand index of two partitions corrected for chance,
1 for identical partitions, about 0 for independent ones.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .errors import ParameterError, ShapeError

__all__ = [
    "MAX_CLASSES",
    "ClassificationReport",
    "adjusted_rand_index",
    "classification_report",
    "confusion_matrix",
]

MAX_CLASSES = 4096  # the matrix has n_classes^2 int64 entries (128 MiB at 4096)


def _labels(name: str, a: Any) -> np.ndarray:
    arr = np.asarray(a)
    if arr.ndim != 1:
        raise ShapeError(f"{name} must be a 1-D array of class indices, got shape {arr.shape}")
    if arr.size == 0:
        return np.zeros(0, dtype=np.int64)
    if arr.dtype == np.bool_ or not np.issubdtype(arr.dtype, np.integer):
        raise ShapeError(f"{name} must have an integer dtype, got {arr.dtype}")
    # uint64 values >= 2**63 wrap to negative int64 values: out of range either way
    return arr.astype(np.int64, copy=False)


def confusion_matrix(
    truth: np.ndarray, pred: np.ndarray, n_classes: int, *, ignore: int = -1
) -> np.ndarray:
    """Confusion matrix of ``truth`` against ``pred``, shape (n_classes, n_classes).

    Parameters
    ----------
    truth, pred : (n,) integer arrays
        Class indices per point (an empty array may have any dtype).
    n_classes : int, 1..MAX_CLASSES
        Number of classes; valid indices are 0..n_classes-1.
    ignore : int, default -1
        Label of points to leave out.

    Returns
    -------
    (n_classes, n_classes) int64
        ``C[i, j]`` = number of points with ``truth == i`` and ``pred == j``
        (rows = truth, columns = prediction).

    Notes
    -----
    A point is counted only if both ``truth`` and ``pred`` are in
    ``0..n_classes-1`` and neither equals ``ignore``. Every other point
    (ignored, negative or >= n_classes, in either array) is skipped silently;
    ``len(truth) - C.sum()`` is the number skipped. If ``ignore`` is itself a
    valid index, that class's row and column are all zero.

    Raises
    ------
    ShapeError
        If the arrays are not 1-D, differ in length or are not integers.
    ParameterError
        If ``n_classes`` or ``ignore`` is not an integer, or ``n_classes`` is
        out of range.
    """
    if isinstance(n_classes, bool) or not isinstance(n_classes, int | np.integer):
        raise ParameterError(f"n_classes={n_classes!r} must be an integer in 1..{MAX_CLASSES}")
    if not 1 <= n_classes <= MAX_CLASSES:
        raise ParameterError(f"n_classes={n_classes!r} is out of range; valid: 1..{MAX_CLASSES}")
    if isinstance(ignore, bool) or not isinstance(ignore, int | np.integer):
        raise ParameterError(f"ignore={ignore!r} must be an integer")
    t = _labels("truth", truth)
    p = _labels("pred", pred)
    if t.shape != p.shape:
        raise ShapeError(f"truth and pred must have the same length, got {t.size} and {p.size}")
    n = int(n_classes)
    keep = (t >= 0) & (t < n) & (p >= 0) & (p < n) & (t != ignore) & (p != ignore)
    flat = t[keep] * n + p[keep]
    counts = np.bincount(flat, minlength=n * n)
    return counts.astype(np.int64, copy=False).reshape(n, n)


@dataclass(frozen=True)
class ClassificationReport:
    """Scores of a confusion matrix (see the module notes for the definitions).

    Attributes
    ----------
    class_names : tuple of str
        Class names in index order.
    confusion : tuple of tuple of int
        The confusion matrix (rows = truth, columns = prediction).
    total : int
        Points counted in the matrix.
    overall_accuracy : float or None
        trace / total; None when total = 0.
    precision, recall, f1, iou : tuple of (float or None)
        Per class; None where the ratio is 0 / 0 (precision: class never
        predicted; recall: support 0; f1 and iou: class neither in the truth
        nor predicted).
    support : tuple of int
        Points per class in the truth (row sums).
    predicted : tuple of int
        Points per class in the prediction (column sums).
    miou : float or None
        Mean IoU over the classes with support > 0; None when there is none.
    miou_all : float
        Mean IoU over all classes, an undefined IoU counting as 0.
    """

    class_names: tuple[str, ...]
    confusion: tuple[tuple[int, ...], ...]
    total: int
    overall_accuracy: float | None
    precision: tuple[float | None, ...]
    recall: tuple[float | None, ...]
    f1: tuple[float | None, ...]
    iou: tuple[float | None, ...]
    support: tuple[int, ...]
    predicted: tuple[int, ...]
    miou: float | None
    miou_all: float

    @property
    def n_classes(self) -> int:
        return len(self.class_names)

    def to_dict(self) -> dict[str, Any]:
        """Plain, JSON-ready dict (lists, ints, floats, None; no NaN)."""
        return {
            "classes": list(self.class_names),
            "confusion": [list(r) for r in self.confusion],
            "total": self.total,
            "overall_accuracy": self.overall_accuracy,
            "miou": self.miou,
            "miou_all": self.miou_all,
            "per_class": {
                name: {
                    "precision": self.precision[k],
                    "recall": self.recall[k],
                    "f1": self.f1[k],
                    "iou": self.iou[k],
                    "support": self.support[k],
                    "predicted": self.predicted[k],
                }
                for k, name in enumerate(self.class_names)
            },
        }


def _ratio(num: np.ndarray, den: np.ndarray) -> tuple[float | None, ...]:
    return tuple(float(a) / float(b) if b > 0 else None for a, b in zip(num, den, strict=True))


def _check_confusion(confusion: Any) -> np.ndarray:
    c = np.asarray(confusion)
    if c.ndim != 2 or c.shape[0] != c.shape[1] or c.shape[0] == 0:
        raise ShapeError(
            f"confusion must be a square 2-D array with at least one class, got shape {c.shape}"
        )
    if c.dtype == np.bool_ or not np.issubdtype(c.dtype, np.integer):
        raise ShapeError(f"confusion must have an integer dtype, got {c.dtype}")
    if (c < 0).any():
        i, j = np.argwhere(c < 0)[0]
        raise ParameterError(
            f"confusion counts must be >= 0, got confusion[{i}, {j}] = {int(c[i, j])}"
        )
    return c.astype(np.int64, copy=False)


def classification_report(
    confusion: np.ndarray, class_names: Sequence[str]
) -> ClassificationReport:
    """Overall accuracy, per-class precision, recall, F1, IoU and support, mean IoU.

    Parameters
    ----------
    confusion : (n, n) integer array, >= 0
        Rows = truth, columns = prediction, as from :func:`confusion_matrix`.
    class_names : sequence of n distinct str
        Class names in index order.

    Returns
    -------
    ClassificationReport
        Plain Python ints, floats, None and tuples; see the module notes.

    Raises
    ------
    ShapeError
        If ``confusion`` is not square, 2-D, non-empty and integer, or the
        number of names differs from its size.
    ParameterError
        If a count is negative or the names are not distinct strings.
    """
    c = _check_confusion(confusion)
    n = c.shape[0]
    names = tuple(class_names) if not isinstance(class_names, str) else (class_names,)
    if len(names) != n:
        raise ShapeError(
            f"class_names has {len(names)} names; the confusion matrix has {n} classes"
        )
    bad = [x for x in names if not isinstance(x, str)]
    if bad:
        raise ParameterError(f"class_names must be strings, got {bad[0]!r}")
    if len(set(names)) != n:
        dup = sorted({x for x in names if names.count(x) > 1})
        raise ParameterError(f"class_names must be distinct, repeated: {dup}")
    tp = np.diag(c)
    support = c.sum(axis=1)
    predicted = c.sum(axis=0)
    total = int(c.sum())
    fp = predicted - tp
    fn = support - tp
    iou = _ratio(tp, tp + fp + fn)
    # a class with support > 0 has tp + fp + fn > 0: its IoU is always defined
    with_support = [v for v, s in zip(iou, support, strict=True) if s > 0 and v is not None]
    miou = sum(with_support) / len(with_support) if with_support else None
    miou_all = float(sum(v or 0.0 for v in iou) / n)
    return ClassificationReport(
        class_names=names,
        confusion=tuple(tuple(int(v) for v in row) for row in c),
        total=total,
        overall_accuracy=float(tp.sum()) / total if total > 0 else None,
        precision=_ratio(tp, predicted),
        recall=_ratio(tp, support),
        f1=_ratio(2 * tp, 2 * tp + fp + fn),
        iou=iou,
        support=tuple(int(v) for v in support),
        predicted=tuple(int(v) for v in predicted),
        miou=miou,
        miou_all=miou_all,
    )


def adjusted_rand_index(truth: np.ndarray, pred: np.ndarray) -> float:
    """Adjusted Rand index of two partitions of the same items.

    Parameters
    ----------
    truth, pred : (n,) integer arrays
        Cluster ids (any integers; each distinct value is one cluster).

    Returns
    -------
    float
        In [-1, 1]; 1.0 when the partitions are the same up to renaming, and
        1.0 for fewer than two items or when both partitions are trivial in
        the same way (all one cluster, or all singletons).
    """
    t = _labels("truth", truth)
    p = _labels("pred", pred)
    if t.shape != p.shape:
        raise ShapeError(f"truth has {t.size} items but pred has {p.size}")
    n = t.size
    if n < 2:
        return 1.0
    _, ti = np.unique(t, return_inverse=True)
    _, pi = np.unique(p, return_inverse=True)
    _, nij = np.unique(ti.astype(np.int64) * (int(pi.max()) + 1) + pi, return_counts=True)

    def pairs(c: np.ndarray) -> float:
        c = c.astype(np.float64)
        return float((c * (c - 1) / 2).sum())

    s_ij = pairs(nij)
    s_a = pairs(np.bincount(ti))
    s_b = pairs(np.bincount(pi))
    total = n * (n - 1) / 2
    expected = s_a * s_b / total
    best = (s_a + s_b) / 2
    if best == expected:
        return 1.0
    return float((s_ij - expected) / (best - expected))
