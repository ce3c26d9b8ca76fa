"""points.laz assembly: per-point results land on their input points, in input order."""

import laspy
import numpy as np
import pytest
from conftest import write_las

from pipeline.config import JobConfig
from pipeline.ingest import ingest, open_sources
from pipeline.job import run_job
from pipeline.outputs import write_points
from pipeline.stages import Stage


def test_results_follow_their_points_across_windows_and_sources(tmp_path, rng):
    parts = [np.round(rng.uniform(0, 20, (n, 3)), 3) for n in (2500, 1700)]
    paths = [write_las(tmp_path / f"s{i}.las", p) for i, p in enumerate(parts)]
    cfg = JobConfig().replace(**{"grid.divisions": 16, "grid.block": 4, "ingest.zarr_chunk": 4096})
    sources = open_sources(paths, cfg)
    store = ingest(paths, tmp_path / "t.zarr", cfg, sources=sources).store
    grid, off = store.grid, store.offsets()
    # a fake stage result per block: a unique code derived from (source, index)
    for b in range(grid.n_blocks):
        f, last = grid.block_divisions(b)
        a, e = int(off[f]), int(off[last])
        src = store.read_range("source", a, e)
        idx = store.read_range("index", a, e)
        code = (src.astype(np.int32) * 100_000 + idx).astype(np.int32)
        cls = np.where(idx % 2 == 0, 6, 64).astype(np.uint8)
        store.write_block(b, {"code": code, "classification": cls}, {"state": "done"})
    stage = Stage(
        name="fake",
        needs=(),
        provides=(),
        run=lambda ctx: {},
        point_outputs=("code", "classification"),
        laz_dims=(("code", "int32"), ("classification", "uint8")),
    )
    n = write_points(
        tmp_path / "points.laz",
        store,
        sources,
        [stage],
        range(grid.n_blocks),
        window=1000,
        laz=True,
    )
    assert n == 4200
    out = laspy.read(tmp_path / "points.laz")
    expect = np.r_[np.arange(2500), 100_000 + np.arange(1700)]
    np.testing.assert_array_equal(np.asarray(out["code"]), expect)
    idx = np.r_[np.arange(2500), np.arange(1700)]
    np.testing.assert_array_equal(np.asarray(out.classification), np.where(idx % 2 == 0, 6, 64))
    np.testing.assert_allclose(np.c_[out.x, out.y, out.z], np.concatenate(parts), atol=1e-9)
    assert not (tmp_path / "points.laz.spill").exists()
    assert not (tmp_path / "points.laz.part").exists()


# ---------------------------------------------------------------- CRS, extra bytes
def _las(path, xyz, *, version="1.4", fmt=7, crs=None, evlr_wkt=None, extra=None, rgb=None):
    import laspy
    import pyproj
    from laspy.vlrs.known import WktCoordinateSystemVlr

    hdr = laspy.LasHeader(point_format=fmt, version=version)
    hdr.scales = np.full(3, 0.001)
    hdr.offsets = np.floor(xyz.min(axis=0))
    if crs is not None:
        hdr.add_crs(pyproj.CRS.from_epsg(crs))
    if extra is not None:
        hdr.add_extra_dims([extra[0]])
    las = laspy.LasData(hdr)
    las.x, las.y, las.z = xyz.T
    if rgb is not None:
        las.red, las.green, las.blue = rgb.T
    if extra is not None:
        las[extra[0].name] = extra[1]
    if evlr_wkt is not None:
        from laspy.vlrs.vlrlist import VLRList

        las.evlrs = VLRList([WktCoordinateSystemVlr(pyproj.CRS.from_epsg(evlr_wkt).to_wkt())])
    las.write(str(path))
    return path


def _run(tmp_path, paths, client):
    cfg = JobConfig().replace(**{"grid.divisions": 8, "graph.progress": False})
    return run_job(paths, tmp_path / "out", cfg, client=client, log=lambda m: None)


def test_geotiff_only_crs_becomes_wkt_and_evlr_wkt_is_kept(tmp_path, rng, dask_client):
    import pyproj

    xyz = np.round(rng.uniform(0, 10, (300, 3)) + [500_000, 4_000_000, 0], 3)
    p = _las(tmp_path / "gt.las", xyz, version="1.2", fmt=3, crs=32633)
    _run(tmp_path, [p], dask_client)
    out = laspy.read(tmp_path / "out" / "points.laz")
    assert out.header.global_encoding.wkt
    assert out.header.parse_crs() == pyproj.CRS.from_epsg(32633)
    assert not any(v.record_id in (34735, 34736, 34737) for v in out.header.vlrs)
    q = _las(tmp_path / "ev.las", xyz, evlr_wkt=32632)
    _run(tmp_path / "b", [q], dask_client)
    out = laspy.read(tmp_path / "b" / "out" / "points.laz")
    assert out.header.parse_crs() == pyproj.CRS.from_epsg(32632)


def test_inputs_with_and_without_crs_are_refused(tmp_path, rng):
    from pipeline.errors import InputError

    xyz = np.round(rng.uniform(0, 10, (50, 3)), 3)
    a = _las(tmp_path / "a.las", xyz, crs=32633)
    b = _las(tmp_path / "b.las", xyz)
    c = _las(tmp_path / "c.las", xyz, crs=32632)
    cfg = JobConfig()
    with pytest.raises(
        InputError, match=r"a.las \('WGS 84 / UTM zone 33N'\) and b.las \(no CRS\)"
    ):
        open_sources([a, b], cfg)
    with pytest.raises(InputError, match="carry different CRSs"):
        open_sources([a, c], cfg)
    assert len(open_sources([a, a], cfg)) == 2


def test_scaled_extra_bytes_and_mixed_colour_survive(tmp_path, rng, dask_client):
    xyz = np.round(rng.uniform(0, 10, (400, 3)), 3)
    rng_m = np.round(rng.uniform(1, 50, 400), 2)
    p = _las(
        tmp_path / "x.las",
        xyz,
        extra=(laspy.ExtraBytesParams("range_m", "int32", scales=[0.01], offsets=[0.0]), rng_m),
        rgb=rng.integers(0, 65535, (400, 3)),
    )
    q = _las(tmp_path / "y.las", xyz + 20, fmt=6)  # no colour
    _run(tmp_path, [p, q], dask_client)
    out = laspy.read(tmp_path / "out" / "points.laz")
    assert out.header.point_format.id == 7  # some input has colour: keep it
    np.testing.assert_allclose(np.asarray(out["range_m"])[:400], rng_m, atol=1e-9)
    np.testing.assert_array_equal(np.asarray(out.red)[:400], laspy.read(p).red)
    assert np.all(np.asarray(out.red)[400:] == 0)
