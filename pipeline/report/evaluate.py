"""Evaluation of a classification against ground truth (thesis ch. 5), and of the
plane clustering against the true planes (thesis ch. 6).

:func:`evaluation` maps the ground-truth label codes through a
:class:`~pipeline.model.classmaps.ClassMap`, counts the confusion matrix against the
predicted class indices and returns the scores of
:func:`workers.metrics.classification_report` as a JSON-ready dict
(:class:`StreamingEvaluation`: the same, from the points in parts). The
confusion matrix is drawn by :func:`pipeline.report.drawing.write_confusion_png`.

Which points count: a point is evaluated when its truth code is mapped by the
class map and it has a predicted class (index >= 0). Points whose truth code is
unmapped (``points_unmapped``) and points left unclassified (prediction -1,
``points_unclassified``) are excluded from every score; both are counted in
``points_ignored``, so that an abstaining classifier is visible in the report.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from pipeline.errors import InputError
from pipeline.model.classmaps import ClassMap
from workers.metrics import adjusted_rand_index, classification_report, confusion_matrix

__all__ = [
    "StreamingEvaluation",
    "evaluation",
    "patch_truth",
    "plane_evaluation",
]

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
