"""PLY meshes: binary little-endian, double-precision vertices with colours, triangles.

Used for the plane patches (``patches.ply``) and the planes' outlines
(``planes.ply``); :func:`rectangle_triangles` and :func:`fan_triangles` give the
faces of those meshes (also logged to the recording).
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np

from pipeline.io.atomic import atomic_write

__all__ = ["fan_triangles", "rectangle_triangles", "write_mesh_ply", "write_mesh_ply_pieces"]


_VERTEX = np.dtype(
    [("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("red", "u1"), ("green", "u1"), ("blue", "u1")]
)
_FACE = np.dtype([("k", "u1"), ("i", "<i4", (3,))])


def _vertex_bytes(xyz: np.ndarray, rgb: np.ndarray) -> bytes:
    vert = np.zeros(len(xyz), dtype=_VERTEX)
    vert["x"], vert["y"], vert["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    vert["red"], vert["green"], vert["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    return vert.tobytes()


def _face_bytes(triangles: np.ndarray) -> bytes:
    face = np.zeros(len(triangles), dtype=_FACE)
    face["k"] = 3
    face["i"] = triangles
    return face.tobytes()


def write_mesh_ply_pieces(
    path: Path,
    n_vertices: int,
    vertices: Iterable[tuple[np.ndarray, np.ndarray]],
    n_faces: int,
    faces: Iterable[np.ndarray],
    comment: str,
) -> None:
    """:func:`write_mesh_ply` from pieces: ``vertices`` yields ``(xyz, rgb)`` pieces
    (``n_vertices`` in all), then ``faces`` yields triangle pieces (``n_faces``), so
    memory is a piece. The counts are checked; the file is written under a
    temporary name and renamed (none is left when a count is wrong)."""
    header = (
        f"ply\nformat binary_little_endian 1.0\ncomment {comment}\n"
        f"element vertex {int(n_vertices)}\nproperty double x\nproperty double y\n"
        "property double z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n"
        f"element face {int(n_faces)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    with atomic_write(path) as fh:  # NAME.part, fsync, rename
        fh.write(header.encode("ascii"))
        nv = nf = 0
        for xyz, rgb in vertices:
            fh.write(_vertex_bytes(xyz, rgb))
            nv += len(xyz)
        for tri in faces:
            fh.write(_face_bytes(tri))
            nf += len(tri)
        if (nv, nf) != (int(n_vertices), int(n_faces)):
            raise ValueError(
                f"{path}: {nv} vertices and {nf} faces written, the header says "
                f"{n_vertices} and {n_faces}"
            )


def write_mesh_ply(
    path: Path, xyz: np.ndarray, rgb: np.ndarray, triangles: np.ndarray, comment: str
) -> None:
    """A binary little-endian PLY mesh (double-precision vertices: UTM coordinates,
    uchar colours, triangles), written under a temporary name and renamed."""
    write_mesh_ply_pieces(path, len(xyz), [(xyz, rgb)], len(triangles), [triangles], comment)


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
