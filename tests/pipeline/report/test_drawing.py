"""The report's drawing kit (pipeline/report/drawing.py): colours, text, the figures."""

import cv2
import numpy as np
import pytest

from pipeline.errors import InputError
from pipeline.report.drawing import (
    colour_ramp,
    height_colours,
    id_colours,
    put_text,
    text_size,
    write_confusion_png,
    write_convergence_png,
)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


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


# ------------------------------------------------------------------ colours, text


def test_id_colours_are_stable_and_spread():
    ids = np.arange(1000)
    col = id_colours(ids)
    assert col.dtype == np.uint8 and col.shape == (1000, 3)
    assert col.min() >= 60  # never near black
    np.testing.assert_array_equal(id_colours(ids[::-1]), col[::-1])  # a function of the id
    assert len({tuple(c) for c in col}) > 990
    z = np.linspace(0, 10, 50)
    h = height_colours(z)
    assert h.shape == (50, 3) and h[0, 2] == 255 and h[-1, 0] == 255  # blue low, red high
    assert height_colours(np.zeros(0)).shape == (0, 3)


def test_put_text_draws_inside_its_size():
    img = np.full((60, 200, 3), 255, np.uint8)
    w, h, base = text_size("urbanmodel", 0.5)
    put_text(img, "urbanmodel", 10, 20, 0.5, (0, 0, 0))
    ys, xs = np.nonzero(img.min(axis=2) < 128)
    assert xs.min() >= 9 and xs.max() <= 10 + w and ys.min() >= 19 and ys.max() <= 20 + h + base


def test_convergence_png_is_deterministic(tmp_path):
    ll = -1000 + np.cumsum(np.r_[50.0, np.full(29, 1.0)])
    k = np.r_[np.arange(10, 0, -1), np.full(20, 3)]
    for name in ("a.png", "b.png"):
        write_convergence_png(tmp_path / name, ll, k, burn_in=5, map_sweep=20)
    data, img = _read(tmp_path / "a.png")
    assert data == (tmp_path / "b.png").read_bytes()
    assert img.shape == (560, 900, 3)
    assert (img == 235).all(axis=2).sum() > 1000  # the burn-in is shaded


# ------------------------------------------------------------------ elevation maps


def _slope(h=120, w=121, cell=0.5):
    """Heights rising 0 -> 12 m from west to east, a no-data hole in the middle."""
    z = np.tile(np.linspace(0.0, 12.0, w), (h, 1))
    z[50:60, 50:60] = np.nan
    return z, np.full((h, w), 200, np.uint8), cell


def test_elevation_map_is_at_least_800_px_and_scaled_by_whole_cells():
    from pipeline.report.drawing import MIN_MAP_PIXELS, elevation_map

    z, shade, cell = _slope()
    img = elevation_map(z, shade, cell=cell, title="DTM")
    assert img.dtype == np.uint8 and img.ndim == 3
    assert max(img.shape[:2]) >= MIN_MAP_PIXELS
    # 121 cells -> 7 px a cell (ceil(800 / 121)): the map area is 847 px wide
    big = elevation_map(z, shade, cell=cell, title="DTM", min_pixels=1600)
    assert big.shape[1] - img.shape[1] == (14 - 7) * 121
    # a raster already that large keeps one pixel per cell
    z2, s2, _ = _slope(900, 1000)
    assert elevation_map(z2, s2, cell=cell, title="x").shape[1] < 1000 + 300


def test_elevation_map_colours_follow_height_and_no_data_is_grey():
    from pipeline.report.drawing import elevation_map

    z, shade, cell = _slope()
    img = elevation_map(z, shade, cell=cell, title="DTM")
    k = 7
    top, left = 48, 24  # the map's corner (title band, margin)
    row = top + 10 * k
    west = img[row, left + 2 * k].astype(int)
    east = img[row, left + 118 * k].astype(int)
    hole = img[top + 55 * k, left + 55 * k]
    # viridis: low is dark purple (blue > red), high is yellow (red and green > blue)
    assert west[0] > west[2] and east[2] > east[0] and east.sum() > west.sum()
    assert tuple(hole) == (225, 225, 225)
    # the colour bar (right of the map) runs from yellow at its top to purple at its foot
    bx = left + 121 * k + 24 + 10
    assert img[top + 2, bx, 2] > img[top + 2, bx, 0]
    assert img[top + 120 * k - 3, bx, 0] > img[top + 120 * k - 3, bx, 2]


def test_elevation_map_draws_a_scale_bar_of_round_metres():
    from pipeline.report.drawing import elevation_map, nice_step

    assert nice_step(30.25, 1) == 50.0 and nice_step(7.0, 1) == 10.0 and nice_step(0.3, 6) == 0.05
    z, shade, cell = _slope()
    img = elevation_map(z, shade, cell=cell, title="DTM")
    # 121 cells of 0.5 m = 60.5 m; a quarter rounds to 20 m = 280 px at 14 px/m
    sy = 48 + 120 * 7 + 26 + 4  # 120 rows of 7 px, the bar 26 px below
    dark = np.flatnonzero((img[sy, :, :] < 100).all(axis=1))
    assert dark.min() == 24 and 24 + 280 - 3 <= dark.max() <= 24 + 280 + 1


def test_elevation_map_rejects_bad_inputs():
    from pipeline.report.drawing import elevation_map

    z, shade, _ = _slope()
    with pytest.raises(InputError, match="one"):
        elevation_map(z, shade[:, :-1], cell=0.5, title="x")
    with pytest.raises(InputError, match="cell"):
        elevation_map(z, shade, cell=0.0, title="x")
