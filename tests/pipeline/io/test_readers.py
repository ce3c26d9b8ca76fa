"""Readers: ASCII exports, Oakland files, LAS headers; errors name file and line."""

import numpy as np
import pytest
from conftest import AERIAL, OAKLAND, need

from pipeline.errors import InputError
from pipeline.io.readers import AsciiSource, open_source


def _read(src, chunk):
    chunks = list(src.chunks(chunk))
    return (
        np.concatenate([c.xyz for c in chunks]),
        None if chunks[0].rgb is None else np.concatenate([c.rgb for c in chunks]),
        None if chunks[0].intensity is None else np.concatenate([c.intensity for c in chunks]),
    )


def test_riscan_style_export_with_header_and_commas(tmp_path):
    p = tmp_path / "scan.txt"
    p.write_text(
        "// RiSCAN PRO export\n"
        "X,Y,Z,Red,Green,Blue,Reflectance\n"
        "1.5,2.5,3.5,255,0,10,-3.2\n"
        "# a comment in the middle\n"
        "4.0;5.0;6.0;0;128;255;-12.0\n"
        "7 8 9 10 20 30 0.5\n"
    )
    src = open_source(p)
    assert src.info.kind == "ascii" and src.columns == ("x", "y", "z", "r", "g", "b", "intensity")
    xyz, rgb, inten = _read(src, 10_000)
    np.testing.assert_array_equal(xyz, [[1.5, 2.5, 3.5], [4, 5, 6], [7, 8, 9]])
    np.testing.assert_array_equal(rgb[0], [255 * 257, 0, 10 * 257])  # 8-bit -> LAS 16-bit
    # negative reflectance (dB) maps linearly from the file's range onto 0..65535
    assert inten.tolist() == [round((-3.2 + 12) / 12.5 * 65535), 0, 65535]


def test_scaling_is_decided_per_file_not_per_chunk(tmp_path):
    n = 25_000
    rgb = np.zeros((n, 3))
    rgb[-1] = [40000, 20000, 60000]  # 16-bit values appear only late in the file
    inten = np.linspace(-5.0, 5.0, n)
    p = tmp_path / "scan.txt"
    np.savetxt(p, np.c_[np.arange(n), np.zeros(n), np.zeros(n), rgb, inten], fmt="%.4f")
    a = _read(open_source(p), 10_000)
    b = _read(open_source(p), 3_000)
    np.testing.assert_array_equal(a[1], b[1])
    np.testing.assert_array_equal(a[2], b[2])
    np.testing.assert_array_equal(a[1][-1], [40000, 20000, 60000])  # not x257
    assert a[2][0] == 0 and a[2][-1] == 65535


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("1 2 3\n4 5 abc\n", r"junk.txt: line 2 '4 5 abc' does not have 3 numeric columns"),
        ("# c\n# c\n1 2 3\n# c\n4 5\n", r"junk.txt: line 5 '4 5' does not have 3"),
        ("1 2 3 4 5\n", "cannot infer the meaning of 5 columns"),
        ("# only comments\n", "no data lines found"),
        ("1 2 3 9999999 0 0\n", r"RGB values span 0..1e\+07"),
    ],
)
def test_bad_ascii_names_file_and_line(tmp_path, text, match):
    p = tmp_path / "junk.txt"
    p.write_text(text)
    with pytest.raises(InputError, match=match):
        _read(open_source(p), 10_000)


def test_non_integer_labels_are_refused(tmp_path):
    p = tmp_path / "l.txt"
    p.write_text("x y z label\n0 0 0 1\n1 1 1 2.5\n")
    with pytest.raises(InputError, match=r"label of point 1 is 2.5"):
        _read(open_source(p), 10_000)


def test_oakland_format_and_columns():
    src = open_source(need(OAKLAND / "oakland_part3_am.xyz_label_conf"))
    assert isinstance(src, AsciiSource) and src.info.kind == "oakland"
    n = 0
    labels = []
    for ch in src.chunks(40_000):
        n += len(ch)
        labels.append(ch.label)
        assert ch.rgb is None and ch.intensity is None
    assert n == 99976
    assert set(np.unique(np.concatenate(labels))) >= {
        1004 - 4 + 1400 - 1000,
        1200,
    }  # facade, ground


def test_las_header_info_and_crs():
    src = open_source(need(AERIAL / "file_with_both_wkt_and_geotiff_vlrs.las"))
    info = src.info
    assert info.count == 25408 and info.point_format == 6 and info.version == "1.4"
    assert "Nebraska" in info.crs_wkt and not info.has_rgb and info.has_label
    assert open_source(need(AERIAL / "sample_c.las")).info.crs_wkt is None


def test_unknown_format_and_directory(tmp_path):
    (tmp_path / "a.ply").write_bytes(b"ply\n")
    with pytest.raises(InputError, match=r"unknown input format '.ply'"):
        open_source(tmp_path / "a.ply")
    with pytest.raises(InputError, match="not a regular file"):
        open_source(tmp_path)
