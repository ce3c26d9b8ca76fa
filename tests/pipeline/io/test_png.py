"""PNG files (pipeline/io/png.py): OpenCV's encoding, deterministic, written atomically."""

import cv2
import numpy as np
import pytest

from pipeline.errors import InputError
from pipeline.io.png import png_bytes, write_png


def test_png_bytes_round_trip_and_compression(tmp_path):
    img = np.random.default_rng(0).integers(0, 255, (40, 60, 3), dtype=np.uint8)
    data = png_bytes(img)
    assert data is not None and data[:8] == b"\x89PNG\r\n\x1a\n"
    np.testing.assert_array_equal(cv2.imdecode(np.frombuffer(data, np.uint8), -1), img)
    assert png_bytes(img) == data  # no timestamp
    assert png_bytes(img, compression=9) != png_bytes(img, compression=0)
    grey = img[:, :, 0].copy()
    write_png(tmp_path / "g.png", grey, what="a test image")
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "g.png"), -1), grey)
    assert not (tmp_path / "g.png.part").exists()


def test_an_image_opencv_cannot_encode(tmp_path, monkeypatch):
    monkeypatch.setattr(cv2, "imencode", lambda *a: (False, None))  # OpenCV's failure return
    img = np.zeros((4, 4), np.uint8)
    assert png_bytes(img) is None
    with pytest.raises(InputError, match="x.png: cannot encode the DTM hillshade"):
        write_png(tmp_path / "x.png", img, what="the DTM hillshade")
    assert not (tmp_path / "x.png").exists()
