import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from workers.colour import normalised_rgb
from workers.errors import ShapeError


def test_eq_2_3_on_hand_values():
    rgb = np.array([[255, 0, 0], [10, 20, 70], [0, 0, 0], [65535, 65535, 65535]], dtype=np.uint16)
    out = normalised_rgb(rgb)
    np.testing.assert_allclose(out[0], [1, 0, 0])
    np.testing.assert_allclose(out[1], [0.1, 0.2, 0.7], rtol=1e-6)
    np.testing.assert_allclose(out[2], [1 / 3] * 3)  # black: neutral chromaticity
    np.testing.assert_allclose(out[3], [1 / 3] * 3)
    assert out.dtype == np.float32


@given(arrays(np.uint16, st.tuples(st.integers(0, 50), st.just(3))), st.integers(1, 200))
@settings(max_examples=50, deadline=None)
def test_rows_sum_to_one_and_brightness_invariant(rgb, k):
    out = normalised_rgb(rgb)
    assert out.shape == rgb.shape and np.all(np.isfinite(out))
    np.testing.assert_allclose(out.sum(axis=1), 1.0, rtol=1e-5)
    scaled = normalised_rgb(rgb.astype(np.float64) * k)
    np.testing.assert_allclose(scaled, out, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize(
    "bad",
    [np.zeros((3, 2)), np.zeros(3), np.array([[1.0, -1.0, 0.0]]), np.array([[np.nan, 0, 0]])],
)
def test_bad_shapes_and_values(bad):
    with pytest.raises(ShapeError):
        normalised_rgb(bad)
