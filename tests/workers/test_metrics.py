import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from workers.errors import ParameterError, ShapeError
from workers.metrics import MAX_CLASSES, classification_report, confusion_matrix

# ------------------------------------------------------------------ confusion_matrix


def test_confusion_by_hand():
    truth = np.array([0, 0, 0, 1, 1, 2, 2, 2, 2])
    pred = np.array([0, 0, 1, 1, 2, 2, 2, 2, 0])
    c = confusion_matrix(truth, pred, 3)
    assert c.dtype == np.int64 and c.shape == (3, 3)
    assert c.tolist() == [[2, 1, 0], [0, 1, 1], [1, 0, 3]]


def test_confusion_skips_ignored_and_out_of_range_in_either_array():
    truth = np.array([0, -1, 1, 3, 1, 0, 2, 1])
    pred = np.array([0, 0, -1, 1, 7, -5, 2, 1])
    c = confusion_matrix(truth, pred, 3)
    # kept: (0,0), (2,2), (1,1); skipped: truth -1, pred -1, truth 3, pred 7, pred -5
    assert c.tolist() == [[1, 0, 0], [0, 1, 0], [0, 0, 1]]
    assert len(truth) - c.sum() == 5


def test_ignore_can_be_a_valid_index():
    truth = np.array([0, 1, 2, 2, 1])
    pred = np.array([0, 1, 1, 2, 2])
    c = confusion_matrix(truth, pred, 3, ignore=1)
    assert c.tolist() == [[1, 0, 0], [0, 0, 0], [0, 0, 1]]
    # -1 is then an ordinary out-of-range value, still skipped
    assert confusion_matrix(np.array([-1]), np.array([0]), 3, ignore=1).sum() == 0


def test_confusion_dtypes():
    for dt in (np.int8, np.uint8, np.int16, np.uint16, np.int32, np.uint32, np.uint64):
        c = confusion_matrix(np.array([0, 1, 1], dt), np.array([1, 1, 0], dt), 2)
        assert c.tolist() == [[0, 1], [1, 1]]
    big = np.array([2**64 - 1, 0], dtype=np.uint64)  # wraps negative: out of range
    assert confusion_matrix(big, np.zeros(2, np.uint64), 2).tolist() == [[1, 0], [0, 0]]


def test_confusion_degenerate():
    assert confusion_matrix(np.array([]), np.array([]), 2).tolist() == [[0, 0], [0, 0]]
    assert confusion_matrix(np.zeros(4, int), np.zeros(4, int), 1).tolist() == [[4]]
    assert confusion_matrix(np.full(3, -1), np.zeros(3, int), 4).sum() == 0


def test_confusion_errors():
    with pytest.raises(ShapeError, match=r"truth must be a 1-D array.*\(2, 2\)"):
        confusion_matrix(np.zeros((2, 2), int), np.zeros(4, int), 2)
    with pytest.raises(ShapeError, match="same length, got 3 and 2"):
        confusion_matrix(np.zeros(3, int), np.zeros(2, int), 2)
    with pytest.raises(ShapeError, match="pred must have an integer dtype, got float64"):
        confusion_matrix(np.zeros(3, int), np.zeros(3), 2)
    with pytest.raises(ShapeError, match="truth must have an integer dtype, got bool"):
        confusion_matrix(np.zeros(3, bool), np.zeros(3, int), 2)
    with pytest.raises(ParameterError, match=r"n_classes=0 is out of range; valid: 1\.\.4096"):
        confusion_matrix(np.zeros(3, int), np.zeros(3, int), 0)
    with pytest.raises(ParameterError, match="n_classes"):
        confusion_matrix(np.zeros(3, int), np.zeros(3, int), MAX_CLASSES + 1)
    with pytest.raises(ParameterError, match="n_classes=2.0 must be an integer"):
        confusion_matrix(np.zeros(3, int), np.zeros(3, int), 2.0)  # type: ignore[arg-type]
    with pytest.raises(ParameterError, match="n_classes=True"):
        confusion_matrix(np.zeros(3, int), np.zeros(3, int), True)
    with pytest.raises(ParameterError, match="ignore=None must be an integer"):
        confusion_matrix(np.zeros(3, int), np.zeros(3, int), 2, ignore=None)  # type: ignore[arg-type]


# ------------------------------------------------------------------ classification_report


def test_report_by_hand():
    c = np.array([[2, 1, 0], [0, 1, 1], [1, 0, 3]])
    r = classification_report(c, ["a", "b", "c"])
    assert r.total == 9 and r.support == (3, 2, 4) and r.predicted == (3, 2, 4)
    assert r.overall_accuracy == pytest.approx(6 / 9)
    assert r.precision == pytest.approx((2 / 3, 1 / 2, 3 / 4))
    assert r.recall == pytest.approx((2 / 3, 1 / 2, 3 / 4))
    # a: tp 2, fp 1, fn 1; b: tp 1, fp 1, fn 1; c: tp 3, fp 1, fn 1
    assert r.iou == pytest.approx((2 / 4, 1 / 3, 3 / 5))
    assert r.f1 == pytest.approx((4 / 6, 2 / 4, 6 / 8))
    assert r.miou == pytest.approx((1 / 2 + 1 / 3 + 3 / 5) / 3)
    assert r.miou_all == pytest.approx(r.miou)
    assert r.confusion == ((2, 1, 0), (0, 1, 1), (1, 0, 3))
    assert all(type(v) is float for v in r.precision + r.recall + r.f1 + r.iou)


def test_report_asymmetric_by_hand():
    # truth a: 4 points (3 right, 1 as b); truth b: 1 point (as a)
    r = classification_report(np.array([[3, 1], [1, 0]]), ["a", "b"])
    assert r.precision == pytest.approx((3 / 4, 0.0))
    assert r.recall == pytest.approx((3 / 4, 0.0))
    assert r.iou == pytest.approx((3 / 5, 0.0))
    assert r.f1 == pytest.approx((6 / 8, 0.0))
    assert r.overall_accuracy == pytest.approx(3 / 5)
    assert r.miou == pytest.approx(0.3)


def test_absent_class():
    # class b never in the truth and never predicted; c predicted but never true
    c = np.array([[5, 0, 1], [0, 0, 0], [0, 0, 0]])
    r = classification_report(c, ["a", "b", "c"])
    assert r.support == (6, 0, 0)
    assert r.precision == (1.0, None, 0.0)
    assert r.recall == (pytest.approx(5 / 6), None, None)
    assert r.iou == (pytest.approx(5 / 6), None, 0.0)
    assert r.f1 == (pytest.approx(10 / 11), None, 0.0)
    assert r.miou == pytest.approx(5 / 6)  # only a has support
    assert r.miou_all == pytest.approx(5 / 6 / 3)  # None counts as 0
    d = r.to_dict()
    assert d["per_class"]["b"] == {
        "precision": None,
        "recall": None,
        "f1": None,
        "iou": None,
        "support": 0,
        "predicted": 0,
    }
    json.dumps(d, allow_nan=False)


def test_empty_and_one_class():
    r = classification_report(np.zeros((2, 2), np.int64), ["a", "b"])
    assert r.total == 0 and r.overall_accuracy is None and r.miou is None
    assert r.miou_all == 0.0
    assert r.precision == r.recall == r.f1 == r.iou == (None, None)
    json.dumps(r.to_dict(), allow_nan=False)
    one = classification_report(np.array([[7]]), ["only"])
    assert one.overall_accuracy == 1.0 and one.miou == 1.0 and one.miou_all == 1.0
    assert one.precision == one.recall == one.f1 == one.iou == (1.0,)


def test_to_dict_is_json_ready():
    r = classification_report(np.array([[3, 1], [2, 4]], np.uint32), ["x", "y"])
    d = r.to_dict()
    assert json.loads(json.dumps(d, allow_nan=False)) == d
    assert d["classes"] == ["x", "y"] and d["confusion"] == [[3, 1], [2, 4]]
    assert set(d) == {
        "classes",
        "confusion",
        "total",
        "overall_accuracy",
        "miou",
        "miou_all",
        "per_class",
    }
    assert type(d["confusion"][0][0]) is int and type(d["total"]) is int


def test_report_errors():
    with pytest.raises(ShapeError, match=r"square 2-D.*\(2, 3\)"):
        classification_report(np.zeros((2, 3), int), ["a", "b"])
    with pytest.raises(ShapeError, match=r"square 2-D.*\(0, 0\)"):
        classification_report(np.zeros((0, 0), int), [])
    with pytest.raises(ShapeError, match=r"square 2-D.*\(4,\)"):
        classification_report(np.zeros(4, int), ["a"])
    with pytest.raises(ShapeError, match="integer dtype, got float64"):
        classification_report(np.zeros((2, 2)), ["a", "b"])
    with pytest.raises(ParameterError, match=r"confusion\[1, 0\] = -2"):
        classification_report(np.array([[1, 0], [-2, 1]]), ["a", "b"])
    with pytest.raises(ShapeError, match="class_names has 3 names; the confusion matrix has 2"):
        classification_report(np.eye(2, dtype=int), ["a", "b", "c"])
    with pytest.raises(ParameterError, match=r"distinct, repeated: \['a'\]"):
        classification_report(np.eye(2, dtype=int), ["a", "a"])
    with pytest.raises(ParameterError, match="must be strings, got 3"):
        classification_report(np.eye(2, dtype=int), ["a", 3])  # type: ignore[list-item]


# ------------------------------------------------------------------ properties

_labelled = st.integers(1, 6).flatmap(
    lambda n: st.tuples(
        st.just(n),
        st.lists(st.tuples(st.integers(-1, n - 1), st.integers(-1, n - 1)), max_size=60),
    )
)


def _arrays(pairs):
    a = np.array(pairs, dtype=np.int64).reshape(-1, 2)
    return a[:, 0], a[:, 1]


@settings(max_examples=60, deadline=None)
@given(_labelled)
def test_properties(case):
    n, pairs = case
    truth, pred = _arrays(pairs)
    c = confusion_matrix(truth, pred, n)
    kept = (truth >= 0) & (pred >= 0)
    assert c.sum() == kept.sum()
    r = classification_report(c, [f"c{k}" for k in range(n)])
    if r.total:
        assert r.overall_accuracy == pytest.approx(np.trace(c) / c.sum())
        assert r.overall_accuracy == pytest.approx(np.mean(truth[kept] == pred[kept]))
    else:
        assert r.overall_accuracy is None
    for k in range(n):
        p, rec, f1, iou = r.precision[k], r.recall[k], r.f1[k], r.iou[k]
        if p is not None and rec is not None:
            assert iou is not None and f1 is not None
            assert iou <= min(p, rec) + 1e-12
            if p + rec > 0:
                assert f1 == pytest.approx(2 * p * rec / (p + rec))
        if iou is not None:
            assert 0.0 <= iou <= 1.0 and f1 is not None
            assert iou == pytest.approx(f1 / (2 - f1))  # Jaccard = Dice / (2 - Dice)
    sup = [r.iou[k] for k in range(n) if r.support[k] > 0]
    if sup:
        assert r.miou == pytest.approx(np.mean(sup))
    for v in (r.overall_accuracy, r.miou, r.miou_all, *r.precision, *r.iou):
        assert v is None or math.isfinite(v)


@settings(max_examples=40, deadline=None)
@given(_labelled, st.randoms(use_true_random=False))
def test_permutation_invariance(case, rnd):
    n, pairs = case
    truth, pred = _arrays(pairs)
    perm = np.array(rnd.sample(range(n), n))
    lut = np.r_[perm, -1]  # index -1 -> lut[-1] = -1 (stays ignored)
    c = confusion_matrix(truth, pred, n)
    cp = confusion_matrix(lut[truth], lut[pred], n)
    assert (cp[np.ix_(perm, perm)] == c).all()
    names = [f"c{k}" for k in range(n)]
    r = classification_report(c, names)
    rp = classification_report(cp, [names[i] for i in np.argsort(perm)])
    assert rp.overall_accuracy == r.overall_accuracy
    assert rp.miou == pytest.approx(r.miou) and rp.miou_all == pytest.approx(r.miou_all)
    assert rp.to_dict()["per_class"] == r.to_dict()["per_class"]


@settings(max_examples=40, deadline=None)
@given(_labelled, st.lists(st.integers(0, 50), max_size=20), st.randoms(use_true_random=False))
def test_ignored_points_change_nothing(case, extra, rnd):
    n, pairs = case
    truth, pred = _arrays(pairs)
    c = confusion_matrix(truth, pred, n)
    # add points ignored in truth or in prediction (or out of range) anywhere
    junk_t = np.array([rnd.choice([-1, n + e, e % n]) for e in extra], dtype=np.int64)
    junk_p = np.array([-1 if 0 <= t < n else rnd.randrange(-1, n) for t in junk_t], np.int64)
    t2, p2 = np.r_[truth, junk_t], np.r_[pred, junk_p]
    order = np.array(rnd.sample(range(t2.size), t2.size), dtype=np.int64)
    assert (confusion_matrix(t2[order], p2[order], n) == c).all()


def test_adjusted_rand_index_by_hand() -> None:
    from workers.metrics import adjusted_rand_index

    assert adjusted_rand_index([0, 0, 1, 1], [5, 5, 9, 9]) == 1.0  # renaming
    # n_ij = {2, 1, 1}: sum C = 1; rows C = 2, columns C = 3 + 0; total 6 -> expected 1
    assert adjusted_rand_index([0, 0, 1, 1], [0, 0, 0, 1]) == 0.0
    # truth pairs 6, predicted pairs 2, shared 2: expected 6 x 2 / 6 = 2 = shared
    v = adjusted_rand_index([0, 0, 0, 0], [0, 0, 1, 1])
    assert v == 0.0  # a trivial truth: the index is 0 for anything but itself
    assert adjusted_rand_index([1], [2]) == 1.0
    with pytest.raises(ShapeError):
        adjusted_rand_index([0, 1], [0])
