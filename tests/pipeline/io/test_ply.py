"""PLY meshes (pipeline/io/ply.py): the header, the binary body, the faces."""

import numpy as np

from pipeline.io.ply import fan_triangles, rectangle_triangles, write_mesh_ply


def test_mesh_ply_header_and_body(tmp_path):
    xyz = np.array([[500_000.125, 4_000_000.5, 10.0], [1, 0, 0], [0, 1, 0], [1, 1, 0]])
    rgb = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [9, 9, 9]], np.uint8)
    tri = rectangle_triangles(1)
    p = tmp_path / "m.ply"
    write_mesh_ply(p, xyz, rgb, tri, "a test")
    data = p.read_bytes()
    head, body = data.split(b"end_header\n", 1)
    assert head.startswith(b"ply\nformat binary_little_endian 1.0\ncomment a test\n")
    assert b"element vertex 4\n" in head and b"element face 2\n" in head
    vert = np.frombuffer(body[: 4 * 27], dtype=[("xyz", "<f8", 3), ("rgb", "u1", 3)])
    np.testing.assert_array_equal(vert["xyz"], xyz)  # double precision: UTM kept exactly
    np.testing.assert_array_equal(vert["rgb"], rgb)
    face = np.frombuffer(body[4 * 27 :], dtype=[("k", "u1"), ("i", "<i4", 3)])
    assert (face["k"] == 3).all()
    np.testing.assert_array_equal(face["i"], tri)
    assert not (tmp_path / "m.ply.part").exists()


def test_rectangle_and_fan_triangles():
    np.testing.assert_array_equal(
        rectangle_triangles(2), [[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]]
    )
    assert rectangle_triangles(0).shape == (0, 3)
    # polygons of 4, 2 (none) and 3 vertices
    np.testing.assert_array_equal(
        fan_triangles(np.array([4, 2, 3])), [[0, 1, 2], [0, 2, 3], [6, 7, 8]]
    )
    assert fan_triangles(np.zeros(0, np.int64)).shape == (0, 3)
