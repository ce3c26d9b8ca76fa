"""The thesis's five semantic classes and their LAS classification codes.

Thesis ch. 5 (classes of the mCRF: vegetation, trunk, man-made, pathway, terrain).
The LAS codes are the project's output contract: ASPRS 5 (high vegetation) for
vegetation, 64 (user range) for tree trunks, 6 (building) for man-made structure,
11 (road surface) for pathways and 2 (ground) for grass terrain. Points with no
label yet keep ASPRS 1 (unclassified).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "CLASSES",
    "UNCLASSIFIED",
    "ThesisClass",
    "class_colours",
    "code_colours",
    "code_to_index",
    "index_to_code",
]

UNCLASSIFIED = 1


@dataclass(frozen=True)
class ThesisClass:
    """One semantic class of the thesis, with its LAS code and display colour."""

    index: int
    name: str
    las_code: int
    colour: tuple[int, int, int]


CLASSES: tuple[ThesisClass, ...] = (
    ThesisClass(0, "vegetation", 5, (46, 160, 67)),
    ThesisClass(1, "trunk", 64, (121, 85, 61)),
    ThesisClass(2, "man-made", 6, (200, 80, 60)),
    ThesisClass(3, "pathway", 11, (150, 150, 150)),
    ThesisClass(4, "terrain", 2, (180, 200, 90)),
)


def class_colours() -> np.ndarray:
    """Colours of the classes, shape (5, 3) uint8, in class-index order."""
    return np.array([c.colour for c in CLASSES], dtype=np.uint8)


def code_colours(codes: np.ndarray) -> np.ndarray:
    """The display colour of each LAS code (grey for codes of no class), (n, 3) uint8."""
    lut = np.full((256, 3), 128, dtype=np.uint8)
    for c in CLASSES:
        lut[c.las_code] = c.colour
    return lut[np.asarray(codes, dtype=np.int64)]


def code_to_index(codes: np.ndarray) -> np.ndarray:
    """Map LAS classification codes to class indices (-1 for any other code)."""
    lut = np.full(256, -1, dtype=np.int16)
    for c in CLASSES:
        lut[c.las_code] = c.index
    return lut[np.asarray(codes, dtype=np.uint8)]


def index_to_code(index: np.ndarray) -> np.ndarray:
    """Map class indices to LAS codes (ASPRS 1, unclassified, for index < 0)."""
    lut = np.array([UNCLASSIFIED] + [c.las_code for c in CLASSES], dtype=np.uint8)
    idx = np.asarray(index, dtype=np.int64)
    return lut[np.clip(idx + 1, 0, len(CLASSES))]
