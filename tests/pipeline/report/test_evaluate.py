"""Scores of a classification against ground truth (pipeline/report/evaluate.py)."""

import json

import numpy as np
import pytest

from pipeline.errors import InputError
from pipeline.model.classmaps import OAKLAND5, THESIS, ClassMap
from pipeline.report.evaluate import StreamingEvaluation, evaluation, plane_evaluation

# ------------------------------------------------------------------ evaluation


def test_evaluation_by_hand():
    m = ClassMap("abc", ("a", "b", "c"), (5, 6, 2), {10: 0, 20: 1, 30: 2})
    truth = np.array([10, 10, 10, 20, 20, 30, 30, 99, 10, 20])
    pred = np.array([0, 0, 1, 1, 2, 2, 0, 0, -1, -1])
    ev = evaluation(truth, pred, m)
    # evaluated: (a,a) (a,a) (a,b) (b,b) (b,c) (c,c) (c,a); 99 unmapped; two unclassified
    assert ev["confusion"] == [[2, 1, 0], [0, 1, 1], [1, 0, 1]]
    assert ev["classes"] == ["a", "b", "c"] and ev["codes"] == [5, 6, 2]
    assert ev["points"] == 10 and ev["points_evaluated"] == 7
    assert ev["points_ignored"] == 3
    assert ev["points_unmapped"] == 1 and ev["points_unclassified"] == 2
    assert ev["overall_accuracy"] == pytest.approx(4 / 7)
    a, b, c = (ev["per_class"][k] for k in "abc")
    assert a == pytest.approx(
        {"precision": 2 / 3, "recall": 2 / 3, "f1": 4 / 6, "iou": 2 / 4, "support": 3}
    )
    assert b == pytest.approx(
        {"precision": 1 / 2, "recall": 1 / 2, "f1": 2 / 4, "iou": 1 / 3, "support": 2}
    )
    assert c == pytest.approx(
        {"precision": 1 / 2, "recall": 1 / 2, "f1": 2 / 4, "iou": 1 / 3, "support": 2}
    )
    assert ev["miou"] == pytest.approx((1 / 2 + 1 / 3 + 1 / 3) / 3)
    assert ev["miou_all"] == pytest.approx(ev["miou"])
    assert ev["class_map"] == "abc"
    assert json.loads(json.dumps(ev, allow_nan=False)) == ev


def test_evaluation_on_oakland_codes_with_an_absent_class():
    truth = np.array([1300, 1306, 1203, 1501, 1400, 1400])  # no wire, no pole; 1501 vehicle
    pred = np.array([0, 0, 3, 3, 4, 1])  # one facade point predicted as wire
    ev = evaluation(truth, pred, OAKLAND5)
    assert ev["points_evaluated"] == 5 and ev["points_unmapped"] == 1
    w, p = ev["per_class"]["wire"], ev["per_class"]["pole/trunk"]
    assert w == {"precision": 0.0, "recall": None, "f1": 0.0, "iou": 0.0, "support": 0}
    assert p == {"precision": None, "recall": None, "f1": None, "iou": None, "support": 0}
    assert ev["per_class"]["facade"]["recall"] == 0.5
    assert ev["miou"] == pytest.approx((1 + 1 + 0.5) / 3)  # vegetation, ground, facade
    assert ev["miou_all"] == pytest.approx((1 + 0 + 0 + 1 + 0.5) / 5)
    assert ev["overall_accuracy"] == pytest.approx(4 / 5)
    json.dumps(ev, allow_nan=False)


def test_evaluation_empty_and_errors():
    ev = evaluation(np.array([], np.int32), np.array([], np.int16), THESIS)
    assert ev["points"] == 0 and ev["overall_accuracy"] is None and ev["miou"] is None
    assert ev["confusion"] == [[0] * 5 for _ in range(5)]
    with pytest.raises(InputError, match=r"same length, got shapes \(3,\) and \(2,\)"):
        evaluation(np.array([5, 5, 5]), np.array([0, 0]), THESIS)
    with pytest.raises(
        InputError, match=r"predicted class index 5 is out of range; valid: -1\.\.4"
    ):
        evaluation(np.array([5, 5]), np.array([0, 5]), THESIS)
    with pytest.raises(InputError, match="index -2 is out of range"):
        evaluation(np.array([5, 5]), np.array([0, -2]), THESIS)
    with pytest.raises(InputError, match="pred_index must be integers, got dtype float64"):
        evaluation(np.array([5]), np.array([0.0]), THESIS)


def test_streaming_equals_one_part_and_plane_scores():
    rng = np.random.default_rng(3)
    truth = rng.choice(np.array([2, 5, 6, 11, 64, 1]), 500)
    pred = rng.integers(-1, 5, 500)
    acc = StreamingEvaluation(THESIS)
    for lo, hi in ((0, 0), (0, 123), (123, 500)):
        acc.add(truth[lo:hi], pred[lo:hi])
    assert acc.result() == evaluation(truth, pred, THESIS)
    # two true planes of 3 patches, found as one plane; a patch left out
    ev = plane_evaluation(np.array([0, 0, 0, 0, 0, -1]), np.array([4, 4, 4, 7, 7, 7]))
    assert ev["true_planes"] == 2 and ev["planes"] == 1 and ev["plane_count_ratio"] == 0.5
    assert ev["patches"] == 6 and ev["patches_with_true_plane"] == 6 and ev["ari"] < 1
