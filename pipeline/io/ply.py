"""PLY meshes: binary little-endian, double-precision vertices with colours, triangles.

Used for the plane patches (``patches.ply``) and the planes' outlines
(``planes.ply``); :func:`rectangle_triangles` and :func:`fan_triangles` give the
faces of those meshes (also logged to the recording).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.io.atomic import atomic_write

__all__ = ["fan_triangles", "rectangle_triangles", "write_mesh_ply"]


def write_mesh_ply(
    path: Path, xyz: np.ndarray, rgb: np.ndarray, triangles: np.ndarray, comment: str
) -> None:
    """A binary little-endian PLY mesh (double-precision vertices: UTM coordinates,
    uchar colours, triangles), written under a temporary name and renamed."""
    n, f = len(xyz), len(triangles)
    vert = np.zeros(
        n,
        dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8"),
               ("red", "u1"), ("green", "u1"), ("blue", "u1")],
    )  # fmt: skip
    vert["x"], vert["y"], vert["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    vert["red"], vert["green"], vert["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    face = np.zeros(f, dtype=[("k", "u1"), ("i", "<i4", (3,))])
    face["k"] = 3
    face["i"] = triangles
    header = (
        f"ply\nformat binary_little_endian 1.0\ncomment {comment}\n"
        f"element vertex {n}\nproperty double x\nproperty double y\nproperty double z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\n"
        f"element face {f}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    with atomic_write(path) as fh:  # NAME.part, fsync, rename
        fh.write(header.encode("ascii"))
        fh.write(vert.tobytes())
        fh.write(face.tobytes())


def rectangle_triangles(n: int) -> np.ndarray:
    """(2n, 3) triangles of n rectangles whose corners are vertices 4i .. 4i + 3."""
    base = 4 * np.arange(n, dtype=np.int64)
    return np.c_[
        np.repeat(base, 2), np.c_[base + 1, base + 2].ravel(), np.c_[base + 2, base + 3].ravel()
    ]


def fan_triangles(counts: np.ndarray) -> np.ndarray:
    """(T, 3) triangles of polygons stored one after another (``counts[k]`` vertices
    each), each a fan from its first vertex; polygons of fewer than 3 vertices have
    none."""
    ptr = np.r_[0, np.cumsum(counts)].astype(np.int64)
    faces = [
        np.c_[np.full(b - a - 2, a), np.arange(a + 1, b - 1), np.arange(a + 2, b)]
        for a, b in zip(ptr[:-1].tolist(), ptr[1:].tolist(), strict=True)
        if b - a >= 3
    ]
    return np.concatenate(faces) if faces else np.zeros((0, 3), np.int64)
