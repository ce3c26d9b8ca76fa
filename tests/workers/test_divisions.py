import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from workers.divisions import division_statistics
from workers.errors import ParameterError, ShapeError


def test_hand_built_divisions():
    xyz = np.array([[0, 0, 1], [1, 1, 3], [5, 5, 0], [0.5, 0.2, 2.0]], dtype=float)
    div = np.array([0, 0, 2, 0])
    st_ = division_statistics(xyz, div, n_divisions=4, area=2.0)
    assert st_.count.tolist() == [3, 0, 1, 0]
    np.testing.assert_array_equal(st_.mins[0], [0, 0, 1])
    np.testing.assert_array_equal(st_.maxs[0], [1, 1, 3])
    assert np.isnan(st_.mins[1]).all() and np.isnan(st_.maxs[3]).all()
    np.testing.assert_allclose(st_.density, [1.5, 0, 0.5, 0])


@given(st.integers(0, 300), st.integers(1, 30), st.integers(0, 2**31))
@settings(max_examples=50, deadline=None)
def test_matches_a_loop(n, nd, seed):
    r = np.random.default_rng(seed)
    xyz = r.normal(size=(n, 3))
    div = r.integers(0, nd, n)
    s = division_statistics(xyz, div, n_divisions=nd, area=1.0)
    assert s.count.sum() == n
    for d in range(nd):
        m = div == d
        if m.any():
            np.testing.assert_array_equal(s.mins[d], xyz[m].min(axis=0))
            np.testing.assert_array_equal(s.maxs[d], xyz[m].max(axis=0))


def test_bad_arguments():
    with pytest.raises(ShapeError):
        division_statistics(np.zeros((3, 2)), np.zeros(3, int), n_divisions=1, area=1.0)
    with pytest.raises(ParameterError, match="area"):
        division_statistics(np.zeros((1, 3)), np.zeros(1, int), n_divisions=1, area=0.0)
    with pytest.raises(ParameterError, match="0..1"):
        division_statistics(np.zeros((1, 3)), np.array([2]), n_divisions=2, area=1.0)
