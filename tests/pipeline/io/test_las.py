"""points.laz as a LAS file (pipeline/io/las.py): the header's frame, CRS and extra
dimensions, the records copied from the inputs, the temporary name."""

import laspy
import numpy as np
import pyproj
import pytest
from conftest import write_las as write_test_las
from laspy.vlrs.known import WktCoordinateSystemVlr
from laspy.vlrs.vlrlist import VLRList

from pipeline.config import JobConfig
from pipeline.engine.ingest import open_sources
from pipeline.errors import InputError
from pipeline.io.las import input_record, output_header, set_dim, write_las
from pipeline.job import run_job


# ---------------------------------------------------------------- through a job
def _las(path, xyz, *, version="1.4", fmt=7, crs=None, evlr_wkt=None, extra=None, rgb=None):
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
        las.evlrs = VLRList([WktCoordinateSystemVlr(pyproj.CRS.from_epsg(evlr_wkt).to_wkt())])
    las.write(str(path))
    return path


def _run(tmp_path, paths, client):
    cfg = JobConfig().replace(**{"grid.divisions": 8, "graph.progress": False})
    return run_job(paths, tmp_path / "out", cfg, client=client, log=lambda m: None)


def test_geotiff_only_crs_becomes_wkt_and_evlr_wkt_is_kept(tmp_path, rng, dask_client):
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


# ---------------------------------------------------------------- the module itself
def test_header_frame_and_dimension_order(tmp_path, rng):
    xyz = np.round(rng.uniform(0, 10, (50, 3)) + [500_000, 4_000_000, 0], 3)
    p = _las(
        tmp_path / "x.las",
        xyz,
        fmt=6,
        extra=(laspy.ExtraBytesParams("range_m", "int32", scales=[0.01], offsets=[0.0]),
               np.ones(50)),
    )  # fmt: skip
    (src,) = open_sources([p], JobConfig())
    dims = [("classification", "uint8"), ("patch", "int32"), ("range_m", "int32")]
    hdr = output_header([src], dims=dims, truth=True, crs_wkt=None, mins=[0.0, 0.0, 0.0])
    assert str(hdr.version) == "1.4" and hdr.point_format.id == 6  # no colour
    # the input's frame, its extra bytes first, then truth and the results not in the input
    np.testing.assert_array_equal(hdr.scales, laspy.read(p).header.scales)
    np.testing.assert_array_equal(hdr.offsets, laspy.read(p).header.offsets)
    assert list(hdr.point_format.extra_dimension_names) == ["range_m", "truth", "patch"]
    assert hdr.generating_software == "urbanmodel"
    assert not hdr.global_encoding.wkt  # no CRS anywhere
    wkt = pyproj.CRS.from_epsg(32633).to_wkt()
    hdr = output_header([src], dims=[], truth=False, crs_wkt=wkt, mins=[0.0, 0.0, 0.0])
    assert hdr.global_encoding.wkt and hdr.parse_crs() == pyproj.CRS.from_epsg(32633)


def test_records_copy_the_input_and_write_las_leaves_no_part_on_error(tmp_path, rng):
    xyz = np.round(rng.uniform(0, 10, (200, 3)), 3)
    codes = rng.choice([2, 6], 200).astype(np.uint8)
    p = write_test_las(tmp_path / "in.las", xyz, rgb=rng.integers(0, 65535, (200, 3)),
                  classification=codes)  # fmt: skip
    (src,) = open_sources([p], JobConfig())
    hdr = output_header([src], dims=[("classification", "uint8")], truth=True, crs_wkt=None,
                        mins=xyz.min(axis=0))  # fmt: skip

    def records():
        for ch in src.chunks(64):
            rec = input_record(ch, src, hdr)
            set_dim(rec, "classification", 64)
            yield rec

    out = tmp_path / "out.laz"
    write_las(out, hdr, records(), laz=True)
    las, inp = laspy.read(out), laspy.read(p)
    np.testing.assert_array_equal(np.asarray(las.X), np.asarray(inp.X))
    np.testing.assert_array_equal(np.asarray(las.red), np.asarray(inp.red))
    np.testing.assert_array_equal(np.asarray(las["truth"]), codes)
    assert (np.asarray(las.classification) == 64).all()
    assert not (tmp_path / "out.laz.part").exists()

    def failing():
        yield from records()
        raise InputError("the input changed")

    with pytest.raises(InputError, match="changed"):
        write_las(tmp_path / "bad.las", hdr, failing(), laz=False)
    assert not (tmp_path / "bad.las").exists() and not (tmp_path / "bad.las.part").exists()
