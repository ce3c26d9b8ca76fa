"""PNG files of 8-bit images (OpenCV's encoder): rasters' hillshades and report figures.

The same image gives the same bytes (OpenCV writes no timestamp), so figures
can be compared by their files.
"""

from __future__ import annotations

import os

import cv2
import numpy as np

from pipeline.errors import InputError
from pipeline.io.atomic import write_bytes

__all__ = ["png_bytes", "write_png"]


def png_bytes(img: np.ndarray, *, compression: int | None = None) -> bytes | None:
    """The PNG encoding of ``img`` ((H, W) grey or (H, W, 3) BGR, uint8), or None
    when OpenCV cannot encode it. ``compression`` is the zlib level 0..9 (OpenCV's
    default when omitted)."""
    if compression is None:
        ok, buf = cv2.imencode(".png", img)
    else:
        ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, compression])
    return buf.tobytes() if ok else None


def write_png(
    path: str | os.PathLike[str], img: np.ndarray, *, what: str, compression: int | None = None
) -> None:
    """Write ``img`` as the PNG ``path`` (``NAME.part``, fsync, rename).

    Raises
    ------
    InputError
        ``"<path>: cannot encode <what>"`` when the image cannot be encoded.
    """
    data = png_bytes(img, compression=compression)
    if data is None:
        raise InputError(f"{path}: cannot encode {what}")
    write_bytes(path, data)  # NAME.part, fsync, rename
