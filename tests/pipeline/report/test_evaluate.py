import json

import cv2
import numpy as np
import pytest

from pipeline.errors import InputError
from pipeline.model.classmaps import OAKLAND5, THESIS, ClassMap
from pipeline.report.evaluate import colour_ramp, evaluation, write_confusion_png

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"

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


# ------------------------------------------------------------------ figure


def _read(path):
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    assert img is not None and img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
    return data, img


def test_png_is_written_valid_and_deterministic(tmp_path):
    conf = np.array([[50, 3, 0], [7, 20, 1], [0, 0, 9]])
    names = ["vegetation", "pole/trunk", "ground"]
    kw = {"title": "test", "overall_accuracy": 0.875, "miou": 0.5}
    img = write_confusion_png(tmp_path / "a.png", conf, names, **kw)
    img2 = write_confusion_png(tmp_path / "sub" / "b.png", conf, names, **kw)
    data, back = _read(tmp_path / "a.png")
    assert (back == img).all() and (img2 == img).all()
    assert data == (tmp_path / "sub" / "b.png").read_bytes()
    h, w = img.shape[:2]
    assert 200 <= h <= 800 and 300 <= w <= 1000
    # other inputs, other pixels
    other = write_confusion_png(tmp_path / "c.png", conf.T.copy(), names, **kw)
    assert other.shape != img.shape or (other != img).any()


@pytest.mark.parametrize("n", [1, 2, 5, 12, 20])
def test_png_size_grows_sensibly_with_the_class_count(tmp_path, n):
    rng = np.random.default_rng(n)
    conf = rng.integers(0, 1000, (n, n)) + np.diag(rng.integers(0, 10**6, n))
    names = [f"class-{k}" for k in range(n)]
    img = write_confusion_png(tmp_path / "m.png", conf, names, title=f"{n} classes")
    _, back = _read(tmp_path / "m.png")
    assert back.shape == img.shape
    h, w = img.shape[:2]
    assert 150 <= h <= 2200 and 300 <= w <= 2600
    # cells: roughly as many distinct fill colours as there are distinct row shares
    packed = img.astype(np.int32) @ np.array([1, 256, 65536], np.int32)
    assert len(np.unique(packed)) > 10


def test_png_with_a_zero_support_row_and_odd_names(tmp_path):
    conf = np.array([[10, 2, 0], [0, 0, 0], [1, 0, 5]])  # class 1: no support, never predicted
    names = ["a", "vég\tétation with a very long name indeed, longer than 32", "c"]
    img = write_confusion_png(tmp_path / "z.png", conf, names)
    _, back = _read(tmp_path / "z.png")
    assert (back == img).all()
    empty = np.array([232, 232, 232], np.uint8)
    assert (img.reshape(-1, 3) == empty).all(axis=1).sum() > 500  # the grey row is drawn
    img0 = write_confusion_png(tmp_path / "e.png", np.zeros((2, 2), np.int64), ["x", "y"])
    assert img0.shape[0] > 100


def test_png_errors(tmp_path):
    p = tmp_path / "x.png"
    with pytest.raises(InputError, match=r"write_confusion_png: confusion must be a square"):
        write_confusion_png(p, np.zeros((2, 3), int), ["a", "b"])
    with pytest.raises(InputError, match="class_names has 1 names"):
        write_confusion_png(p, np.eye(2, dtype=int), ["a"])
    with pytest.raises(InputError, match=r"overall_accuracy = 1.5 is out of range; valid: 0..1"):
        write_confusion_png(p, np.eye(2, dtype=int), ["a", "b"], overall_accuracy=1.5)
    with pytest.raises(InputError, match="miou = 'x' must be a number"):
        write_confusion_png(p, np.eye(2, dtype=int), ["a", "b"], miou="x")  # type: ignore[arg-type]
    with pytest.raises(InputError, match="65 classes is too many"):
        write_confusion_png(p, np.eye(65, dtype=int), [str(k) for k in range(65)])
    (tmp_path / "file").write_text("")
    with pytest.raises(InputError, match="cannot write"):
        write_confusion_png(tmp_path / "file" / "x.png", np.eye(2, dtype=int), ["a", "b"])
    assert not p.exists()


def test_colour_ramp_is_monotone_in_lightness():
    ramp = colour_ramp()
    assert ramp.shape == (256, 3) and ramp.dtype == np.uint8
    lab = cv2.cvtColor(ramp[None, :, :], cv2.COLOR_BGR2Lab)[0].astype(float)
    lightness = lab[:, 0] * 100 / 255
    assert lightness[0] > 90 and lightness[-1] < 35
    assert (np.diff(lightness) <= 0.5).all()  # falls steadily (8-bit rounding aside)
    assert lightness[0] - lightness[-1] > 55
