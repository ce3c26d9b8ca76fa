"""Tiled outputs (``--output tiles``, issue 22 item 3): one LAZ per block written by
Dask tasks, their index ``points.vpc``, and the records equal to ``points.laz``'s."""

import json

import laspy
import numpy as np
import pytest
from conftest import write_las

from pipeline.config import JobConfig
from pipeline.engine.ingest import ingest, open_sources
from pipeline.engine.stages import Stage
from pipeline.outputs import write_points, write_tiles

FAKE = Stage(
    name="fake",
    needs=(),
    provides=(),
    run=lambda ctx: {},
    point_outputs=("code", "classification"),
    laz_dims=(("code", "int32"), ("classification", "uint8")),
)


def _fake_job(tmp_path, rng, *, crs=None):
    parts = [np.round(rng.uniform(0, 20, (n, 3)), 3) + [500_000, 4_000_000, 0] for n in (2500, 1700)]
    paths = [write_las(tmp_path / f"s{i}.las", p) for i, p in enumerate(parts)]
    if crs is not None:
        for p in paths:
            las = laspy.read(p)
            las.header.add_crs(crs)
            las.write(p)
    cfg = JobConfig().replace(**{"grid.divisions": 16, "grid.block": 4, "ingest.zarr_chunk": 4096})
    sources = open_sources(paths, cfg)
    store = ingest(paths, tmp_path / "t.zarr", cfg, sources=sources).store
    grid, off = store.grid, store.offsets()
    for b in range(grid.n_blocks):
        f, last = grid.block_divisions(b)
        a, e = int(off[f]), int(off[last])
        src = store.read_range("source", a, e)
        idx = store.read_range("index", a, e)
        code = (src.astype(np.int32) * 100_000 + idx).astype(np.int32)
        cls = np.where(idx % 2 == 0, 6, 64).astype(np.uint8)
        store.write_block(b, {"code": code, "classification": cls}, {"state": "done"})
    return paths, sources, store


def _tile_positions(store, tile_stem):
    """The positions in points.laz (input order) of a block's core points, sorted."""
    b = int(tile_stem)
    f, last = store.grid.block_divisions(b)
    off = store.offsets()
    a, e = int(off[f]), int(off[last])
    counts = np.r_[0, np.cumsum(store.attrs["source_counts"])]
    pos = counts[store.read_range("source", a, e).astype(np.int64)] + store.read_range("index", a, e)
    return np.sort(pos)


def test_tiles_are_the_records_of_points_laz_and_the_vpc_lists_them(tmp_path, rng, dask_client):
    _, sources, store = _fake_job(tmp_path, rng)
    blocks = range(store.grid.n_blocks)
    write_points(tmp_path / "points.laz", store, sources, [FAKE], blocks, window=1000)
    out = tmp_path / "o"
    out.mkdir()
    info = write_tiles(out, store, sources, [FAKE], blocks, dask_client, window=1000,
                       owner={"inputs": ["x"]})  # fmt: skip
    assert info["points"] == 4200
    whole = laspy.read(tmp_path / "points.laz")
    tiles = sorted((out / "tiles").glob("*.laz"))
    assert len(tiles) == info["tiles"] > 1
    seen = np.zeros(4200, np.int64)
    for t in tiles:
        las = laspy.read(t)
        pos = _tile_positions(store, t.stem)
        assert len(las.points) == pos.size > 0
        # byte-for-byte the records of points.laz, in input order
        assert las.points.array.tobytes() == whole.points.array[pos].tobytes()
        assert np.array_equal(las.header.scales, whole.header.scales)
        assert np.array_equal(las.header.offsets, whole.header.offsets)
        seen[pos] += 1
    assert (seen == 1).all()  # every point in exactly one tile
    doc = json.loads((out / "points.vpc").read_text())
    assert doc["type"] == "FeatureCollection"
    feats = {f["id"]: f for f in doc["features"]}
    assert sorted(feats) == [t.stem for t in tiles]
    for t in tiles:
        f = feats[t.stem]
        las = laspy.read(t)
        p = f["properties"]
        assert f["assets"]["data"]["href"] == f"./tiles/{t.name}"
        assert (out / f["assets"]["data"]["href"]).resolve() == t.resolve()
        assert p["pc:count"] == len(las.points)
        xyz = np.c_[las.x, las.y, las.z]
        np.testing.assert_allclose(p["proj:bbox"], [*xyz.min(0), *xyz.max(0)], atol=1e-9)
        assert p["proj:wkt2"] == "" and f["geometry"] is None  # no CRS
    # nothing left behind
    assert sorted(q.name for q in out.iterdir()) == ["points.vpc", "tiles"]
    assert sorted(q.name for q in (out / "tiles").iterdir()) == sorted(
        [t.name for t in tiles] + ["job.json"]
    )


def test_the_vpc_gives_the_crs_and_wgs84_bounds(tmp_path, rng, dask_client):
    pyproj = pytest.importorskip("pyproj")
    crs = pyproj.CRS.from_epsg(32633)
    _, sources, store = _fake_job(tmp_path, rng, crs=crs)
    out = tmp_path / "o"
    out.mkdir()
    write_tiles(out, store, sources, [FAKE], range(store.grid.n_blocks), dask_client, window=1000)
    doc = json.loads((out / "points.vpc").read_text())
    to = pyproj.Transformer.from_crs(crs, "EPSG:4326", always_xy=True)
    for f in doc["features"]:
        p = f["properties"]
        assert pyproj.CRS.from_wkt(p["proj:wkt2"]) == crs and p["proj:epsg"] == 32633
        lo, hi = p["proj:bbox"][:3], p["proj:bbox"][3:]
        lon, lat = to.transform(lo[0], lo[1])
        assert f["bbox"][0] <= lon + 1e-9 and f["bbox"][1] <= lat + 1e-9
        assert 14 < f["bbox"][0] < 16 and 35 < f["bbox"][1] < 37  # UTM 33N, near 36 N
        ring = f["geometry"]["coordinates"][0]
        assert ring[0] == ring[-1] and len(ring) == 5
        assert laspy.read(out / f["assets"]["data"]["href"]).header.parse_crs() == crs
