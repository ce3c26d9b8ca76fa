"""The DTM / DSM built by tiles of cells (pipeline/rasters.py): the tiles' rasters and
maps are those of the whole raster built at once, whatever the tile size."""

import numpy as np
import pytest
from conftest import write_las

from pipeline.config import JobConfig
from pipeline.engine.ingest import ingest, open_sources
from pipeline.rasters import cluster_mapper, raster_grid, read_raster, write_surface_models
from workers.surface_models import fill_holes, hillshade, surface_rasters

CODES = np.array([2, 5, 6, 11, 64])
KW = {"cell": 0.5, "dtm_codes": (2, 11), "dsm_codes": (6, 2, 11), "fill": 2}


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """30 k points over 61 x 47 m in 100 blocks (a 0.5 m raster of 94 x 122 cells with
    empty cells everywhere and an empty band: holes the fill reaches and ones it does
    not), with fake per-block classification codes."""
    tmp = tmp_path_factory.mktemp("rasters")
    rng = np.random.default_rng(3)
    n = 30_000
    xy = rng.uniform(0, 1, (n, 2)) * [61, 47]
    xy = xy[(xy[:, 0] < 20) | (xy[:, 0] > 23)]  # a 3 m band with no point
    z = np.sin(xy[:, 0] / 5) * 3 + xy[:, 1] / 10 + rng.normal(0, 0.2, len(xy))
    xyz = (np.c_[xy, z] + [400_000, 5_000_000, 0]).round(3)
    p = write_las(tmp / "scan.las", xyz, classification=rng.choice(CODES, len(xyz)))
    cfg = JobConfig().replace(**{"grid.divisions": 40, "grid.block": 4})
    st = ingest([p], tmp / "t.zarr", cfg, sources=open_sources([p], cfg)).store
    assert st.grid.n_blocks == 100
    for b, lo, hi in st.point_blocks():
        st.write_block(
            b,
            {"classification": rng.choice(CODES, hi - lo).astype(np.uint8)},
            {"state": "done", "points": hi - lo},
        )
    return st, tmp


def _whole(st, codes):
    b = st.attrs["bounds"]
    xyz = st.read_range("xyz", 0, st.n_points)
    c = (
        st.point_results("classification")
        if codes == "classification"
        else st.read_range("label", 0, st.n_points)
    )
    return surface_rasters(
        xyz, c, cell=KW["cell"], ground_codes=KW["dtm_codes"], surface_codes=KW["dsm_codes"],
        bounds=(b["mins"][0], b["mins"][1], b["maxs"][0], b["maxs"][1]),
    )  # fmt: skip


@pytest.mark.parametrize("codes", ["classification", "label"])
def test_tiles_give_the_whole_rasters_bit_for_bit(store, codes):
    st, tmp = store
    want = [fill_holes(r, KW["fill"]) for r in _whole(st, codes)]
    assert np.isnan(want[0].z).any() and np.isfinite(want[0].z).any()
    maps = {}
    for tile in (1024, 16, 7):  # one tile; 48 tiles; tiles narrower than the fill margin
        out = tmp / f"{codes}_{tile}"
        out.mkdir()
        info = write_surface_models(st, codes, out, tile=tile, map_pixels=50, **KW)
        for name, r in zip(("dtm", "dsm"), want, strict=True):
            got = read_raster(st, name)
            assert got.origin == r.origin and got.cell == r.cell
            np.testing.assert_array_equal(got.z, r.z)  # NaN == NaN here
            assert info[name]["cells_with_data"] == int(np.isfinite(r.z).sum())
            assert info[name]["z_range_m"] == [float(np.nanmin(r.z)), float(np.nanmax(r.z))]
        assert info["map_step"] == 3 and info["shape"] == list(want[0].shape)
        maps[tile] = [(out / f"{n}.png").read_bytes() for n in ("dtm", "dsm")]
        chunks = st.group["rasters/dtm"].chunks
        assert chunks == (min(tile, want[0].shape[0]), min(tile, want[0].shape[1]))
    # the maps (every 3rd cell of the heights and of their hillshade) are the same
    assert maps[16] == maps[1024] and maps[7] == maps[1024]


def test_the_map_samples_the_whole_rasters_heights_and_shade(store, monkeypatch):
    """What the map is drawn from: every step-th cell of the filled raster and of its
    hillshade computed over the whole raster."""
    import pipeline.rasters as rasters_mod

    st, tmp = store
    drawn = {}

    def spy(z, shade, *, cell, title, z_range):
        drawn[title[:3]] = (z.copy(), shade.copy(), cell, z_range)
        return np.zeros((4, 4, 3), np.uint8)

    monkeypatch.setattr(rasters_mod, "elevation_map", spy)
    out = tmp / "spy"
    out.mkdir()
    write_surface_models(st, "classification", out, tile=10, map_pixels=40, **KW)
    for name, r in zip(("DTM", "DSM"), _whole(st, "classification"), strict=True):
        f = fill_holes(r, KW["fill"])
        z, shade, cell, z_range = drawn[name]
        step = -(-max(f.shape) // 40)
        np.testing.assert_array_equal(z, f.z[::step, ::step])
        np.testing.assert_array_equal(shade, hillshade(f)[::step, ::step])
        assert cell == KW["cell"] * step and z_range == (np.nanmin(f.z), np.nanmax(f.z))


def test_tasks_on_the_cluster_give_the_same_rasters(store, dask_client):
    st, tmp = store
    out = tmp / "cluster"
    out.mkdir()
    info = write_surface_models(
        st, "classification", out, tile=32, mapper=cluster_mapper(dask_client), **KW
    )
    want = [fill_holes(r, KW["fill"]) for r in _whole(st, "classification")]
    for name, r in zip(("dtm", "dsm"), want, strict=True):
        np.testing.assert_array_equal(read_raster(st, name).z, r.z)
    assert "map_step" not in info  # 122 cells: every cell drawn


def test_read_raster_crops_and_samples_by_bands(store, monkeypatch):
    import pipeline.rasters as rasters_mod

    st, tmp = store
    out = tmp / "read"
    out.mkdir()
    write_surface_models(st, "label", out, tile=16, **KW)
    whole = read_raster(st, "dsm")
    g = raster_grid(st, KW["cell"])
    assert whole.shape == (g.ny, g.nx) and whole.origin == g.origin
    monkeypatch.setattr(rasters_mod, "RASTER_TILE", 10)  # bands of 10 rows (or of a step)
    for step_px in (None, 1000, 50, 7):
        r = read_raster(st, "dsm", max_pixels=step_px)
        step = 1 if step_px is None else -(-max(whole.shape) // step_px)
        np.testing.assert_array_equal(r.z, whole.z[::step, ::step])
        assert r.cell == whole.cell * step
        # the north-west corner stays
        top = whole.origin[1] + whole.shape[0] * whole.cell
        assert r.origin[0] == whole.origin[0]
        assert r.origin[1] + r.shape[0] * r.cell == pytest.approx(top)
    # a window: the cells whose area meets it
    x0, y0 = whole.origin
    crop = read_raster(st, "dsm", bounds=(x0 + 2.0, y0 + 3.0, x0 + 7.2, y0 + 5.1))
    h = whole.shape[0]
    np.testing.assert_array_equal(crop.z, whole.z[h - 11 : h - 6, 4:15])
    assert crop.origin == (x0 + 2.0, y0 + 3.0)
    assert read_raster(st, "dsm", bounds=(x0 - 50, y0 - 50, x0 - 40, y0 - 40)) is None
    assert read_raster(st, "nothing") is None
