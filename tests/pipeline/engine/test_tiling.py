import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.engine.tiling import MAX_DIVISIONS, Grid, make_grid
from pipeline.errors import ConfigError


@st.composite
def grids(draw):
    nx = draw(st.integers(1, 40))
    ny = draw(st.integers(1, 40))
    bx = draw(st.integers(1, 12))
    by = draw(st.integers(1, 12))
    dx = draw(st.floats(0.01, 50))
    dy = draw(st.floats(0.01, 50))
    x0 = draw(st.floats(-1e6, 1e6))
    y0 = draw(st.floats(-1e6, 1e6))
    return Grid(x0, y0, dx, dy, nx, ny, bx, by)


@given(grids())
@settings(max_examples=60, deadline=None)
def test_ordinal_is_block_major_bijection(g):
    ix, iy = g.ordinal_cells()
    assert np.array_equal(np.sort(g.ordinal(ix, iy)), np.arange(g.n_divisions))
    seen = np.zeros(g.n_divisions, dtype=int)
    for b in range(g.n_blocks):
        f, last = g.block_divisions(b)
        x0, y0, x1, y1 = g.block_cells(b)
        seen[f:last] += 1
        assert np.all(
            (ix[f:last] >= x0) & (ix[f:last] < x1) & (iy[f:last] >= y0) & (iy[f:last] < y1)
        )
        assert last - f == (x1 - x0) * (y1 - y0)
    assert np.all(seen == 1)  # blocks partition the divisions into contiguous ranges


@given(grids(), st.integers(0, 2**32 - 1))
@settings(max_examples=60, deadline=None)
def test_every_point_in_exactly_one_division_including_borders(g, seed):
    r = np.random.default_rng(seed)
    xmin, ymin, xmax, ymax = g.extent
    n = 200
    x = r.uniform(xmin, xmax, n)
    y = r.uniform(ymin, ymax, n)
    # points exactly on division borders and on the outer edge
    kx = r.integers(0, g.nx + 1, 50)
    ky = r.integers(0, g.ny + 1, 50)
    x = np.r_[x, g.x0 + kx * g.dx, xmin, xmax]
    y = np.r_[y, g.y0 + ky * g.dy, ymin, ymax]
    d = g.division_ordinal(x, y)
    assert d.shape == x.shape
    assert np.all((d >= 0) & (d < g.n_divisions))
    # the division found contains the point (closed on its upper edge only at the grid edge)
    ix, iy = g.ordinal_cells()
    cx0 = g.x0 + ix[d] * g.dx
    cy0 = g.y0 + iy[d] * g.dy
    tol = 1e-9 * max(1.0, abs(g.x0), abs(g.y0))
    assert np.all(x >= cx0 - tol) and np.all(x <= cx0 + g.dx + tol)
    assert np.all(y >= cy0 - tol) and np.all(y <= cy0 + g.dy + tol)


def test_inner_border_goes_to_upper_division():
    g = Grid(0.0, 0.0, 1.0, 1.0, 4, 4, 2, 2)
    ix, iy = g.division_cells(np.array([1.0, 0.0, 4.0]), np.array([2.0, 0.0, 4.0]))
    assert ix.tolist() == [1, 0, 3] and iy.tolist() == [2, 0, 3]


def test_make_grid_covers_bounds_and_degenerate_scans():
    g = make_grid((10.0, 20.0, 110.0, 70.0), divisions=400, block=16)
    assert (g.nx, g.ny) == (400, 400)
    d = g.division_ordinal(np.array([110.0, 10.0]), np.array([70.0, 20.0]))
    ix, iy = g.ordinal_cells()
    assert ix[d[0]] == 399 and iy[d[0]] == 399 and ix[d[1]] == 0
    flat = make_grid((5.0, 5.0, 5.0, 5.0), divisions=400)  # a single-point scan
    assert flat.dx > 0 and flat.division_ordinal(np.array([5.0]), np.array([5.0]))[0] == 0
    by_size = make_grid((0.0, 0.0, 10.0, 4.0), division_size=2.0, divisions=None)
    assert by_size.nx == 6 and by_size.ny == 3  # 10 m / 2 m, plus one so xmax falls inside
    assert by_size.division_cells(np.array([10.0]), np.array([4.0]))[0][0] == 5


@pytest.mark.parametrize(
    "kw",
    [dict(divisions=0), dict(divisions=2.5), dict(division_size=-1.0), dict(block=0)],
)
def test_make_grid_rejects_bad_values(kw):
    with pytest.raises(ConfigError):
        make_grid((0, 0, 1, 1), **kw)


def test_blocks_touching_and_round_trip():
    g = Grid(0.0, 0.0, 1.0, 1.0, 10, 10, 4, 4)
    assert g.n_blocks == 9
    assert sorted(g.blocks_touching((3.5, 3.5, 4.5, 4.5)).tolist()) == [0, 1, 3, 4]
    assert Grid.from_dict(g.to_dict()) == g
    with pytest.raises(ConfigError, match="block id 9"):
        g.block_cells(9)


@pytest.mark.parametrize("size", [1e-5, 1e-3])
def test_a_division_size_too_small_for_the_extent_is_a_config_error(size):
    """Defect 8: division_size = 1e-5 died with a 545 TiB MemoryError traceback."""
    with pytest.raises(ConfigError, match=r"\[grid\] division_size = .* valid: at most"):
        make_grid((0.0, 0.0, 100.0, 80.0), division_size=size, block=1)
    g = make_grid((0.0, 0.0, 100.0, 80.0), division_size=0.025, block=1)  # 4000 x 3200 fits
    assert g.nx * g.ny <= MAX_DIVISIONS
