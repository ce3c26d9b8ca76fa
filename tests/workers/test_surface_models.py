import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from workers.errors import ParameterError, ShapeError
from workers.surface_models import Raster, fill_holes, hillshade, surface_rasters


def test_dtm_is_the_lowest_ground_point_and_dsm_the_highest_planar_point():
    # a 4 x 2 m ground at z = 0 (terrain, code 2) with a 1 x 1 m roof at z = 3 (code 6)
    # over its east end, and a tree (code 5) that neither raster takes
    g = np.stack(np.meshgrid(np.arange(0.25, 4, 0.5), np.arange(0.25, 2, 0.5)), -1).reshape(-1, 2)
    ground = np.c_[g, np.zeros(len(g))]
    roof = np.c_[g[g[:, 0] > 3], np.full((g[:, 0] > 3).sum(), 3.0)]
    tree = np.array([[1.25, 1.25, 8.0]])
    xyz = np.r_[ground, roof, tree]
    codes = np.r_[np.full(len(ground), 2), np.full(len(roof), 6), [5]]
    dtm, dsm = surface_rasters(xyz, codes, cell=0.5, bounds=(0, 0, 3.99, 1.99))
    assert dtm.shape == (4, 8) and dsm.shape == (4, 8)
    np.testing.assert_array_equal(dtm.z, 0.0)  # the roof and the tree are not ground
    assert np.all(dsm.z[:, -2:] == 3.0) and np.all(dsm.z[:, :-2] == 0.0)  # the tree is not planar
    # north-up: row 0 is the northern edge
    one = surface_rasters(
        np.array([[0.1, 1.9, 5.0]]), np.array([2]), cell=0.5, bounds=(0, 0, 1.99, 1.99)
    )
    assert np.isfinite(one[0].z[0, 0]) and np.isnan(one[0].z[-1, 0])


def test_empty_cells_are_nan_and_small_holes_fill():
    xyz = np.array([[0.25, 0.25, 1.0], [1.25, 0.25, 3.0], [0.25, 1.25, 1.0], [1.25, 1.25, 3.0]])
    dtm, _ = surface_rasters(xyz, np.full(4, 2), cell=0.5, bounds=(0, 0, 1.49, 1.49))
    assert np.isnan(dtm.z).sum() == 5
    filled = fill_holes(dtm, 1)
    assert np.isfinite(filled.z).all()
    assert filled.z[1, 1] == pytest.approx(2.0)  # the centre: mean of its 4 data neighbours
    assert np.isnan(fill_holes(Raster(np.full((5, 5), np.nan, np.float32), (0, 0), 1.0)).z).all()


def test_hillshade_lights_slopes_facing_north_west():
    x = np.arange(20.0)
    east_up = Raster(np.tile(x, (20, 1)).astype(np.float32), (0, 0), 1.0)  # rises to the east
    west_up = Raster(np.tile(-x, (20, 1)).astype(np.float32), (0, 0), 1.0)
    flat = Raster(np.zeros((20, 20), np.float32), (0, 0), 1.0)
    a, b, f = hillshade(east_up), hillshade(west_up), hillshade(flat)
    assert a.dtype == np.uint8
    assert b.mean() < f.mean() < a.mean() or a.mean() < f.mean() < b.mean()
    # a slope facing the light (west-facing, i.e. rising to the east) is the bright one
    assert a[5:-5, 5:-5].mean() > b[5:-5, 5:-5].mean()
    nan = Raster(np.full((3, 3), np.nan, np.float32), (0, 0), 1.0)
    assert np.all(hillshade(nan) == 0)
    for shape in ((1, 1), (1, 5), (4, 1)):  # rasters one cell wide or tall
        one = hillshade(Raster(np.ones(shape, np.float32), (0, 0), 1.0))
        assert one.shape == shape and np.all(one == one.flat[0])


def test_bad_inputs():
    with pytest.raises(ParameterError, match="cell"):
        surface_rasters(np.zeros((1, 3)), np.zeros(1, int), cell=0.0)
    with pytest.raises(ShapeError, match="codes"):
        surface_rasters(np.zeros((2, 3)), np.zeros(1, int), cell=1.0)
    with pytest.raises(ShapeError, match="xyz"):
        surface_rasters(np.zeros((2, 2)), np.zeros(2, int), cell=1.0)


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    shape=st.tuples(st.integers(1, 12), st.integers(1, 12)),
    holes=st.floats(0.0, 0.6),
)
def test_hillshade_is_local_a_window_with_a_ring_gives_its_cells(seed, shape, holes):
    """The shade of a cell depends on its 3x3 neighbourhood only: any window of the
    raster, shaded with a ring of one cell around it, gives the whole raster's shade
    (what lets pipeline.rasters shade a city tile by tile)."""
    rng = np.random.default_rng(seed)
    z = rng.normal(0, 3, shape).astype(np.float32)
    z[rng.random(shape) < holes] = np.nan
    whole = hillshade(Raster(z, (0, 0), 0.5))
    r0, c0 = rng.integers(0, shape[0]), rng.integers(0, shape[1])
    r1, c1 = rng.integers(r0 + 1, shape[0] + 1), rng.integers(c0 + 1, shape[1] + 1)
    R0, C0 = max(0, r0 - 1), max(0, c0 - 1)
    win = hillshade(Raster(z[R0 : r1 + 1, C0 : c1 + 1], (0, 0), 0.5))
    np.testing.assert_array_equal(win[r0 - R0 : r1 - R0, c0 - C0 : c1 - C0], whole[r0:r1, c0:c1])


def test_hillshade_without_holes_is_hornes_central_differences():
    """On a raster with no NaN the slopes are numpy's gradient (central inside,
    one-sided at the edges); next to a hole the slope is one-sided, not a cliff."""
    rng = np.random.default_rng(0)
    z = rng.normal(0, 2, (9, 11)).astype(np.float32)
    gy, gx = np.gradient(z.astype(np.float64), 0.5)
    slope = np.arctan(np.hypot(gx, gy))
    aspect = np.arctan2(-gy, -gx)
    az, alt = np.radians(360.0 - 315.0 + 90.0), np.radians(45.0)
    ref = np.sin(alt) * np.cos(slope) + np.cos(alt) * np.sin(slope) * np.cos(az - aspect)
    got = hillshade(Raster(z, (0, 0), 0.5)).astype(int)
    assert np.abs(got - np.clip(255.0 * ref, 0, 255).astype(int)).max() <= 1
    # a flat raster with a hole stays flat around it
    flat = np.zeros((5, 5), np.float32)
    flat[2, 2] = np.nan
    s = hillshade(Raster(flat, (0, 0), 1.0))
    assert s[2, 2] == 0 and np.all(np.delete(s.ravel(), 12) == s[0, 0])
