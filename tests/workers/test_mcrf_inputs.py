"""Node and edge inputs of the multi-scale CRF's graphs (thesis 5.3, 5.5)."""

import numpy as np

from workers.mcrf import MCRFParams
from workers.mcrf_inputs import feature_names, point_graph_inputs


def test_point_graph_inputs_hand_built():
    rng = np.random.default_rng(0)
    xyz = np.c_[rng.uniform(0, 10, (200, 2)), rng.normal(0, 0.01, 200)]
    anchors = np.array([3, 50, 120])
    x, names, nodes, edges = point_graph_inputs(xyz, anchors, nrgb=None, params=MCRFParams())
    assert x.shape == (nodes.size, len(names)) and np.isfinite(x).all()
    assert set(anchors) <= set(nodes.tolist()) and np.unique(nodes).size == nodes.size
    # a star of 4 edges per anchor, to its 4 nearest points
    assert edges.shape == (12, 2)
    d = np.linalg.norm(xyz[:, None] - xyz[None, anchors], axis=2)
    for j, a in enumerate(anchors):
        near = set(np.argsort(d[:, j])[1:5].tolist())
        mine = {int(nodes[v]) for e in edges for v in e if a in (nodes[e[0]], nodes[e[1]])}
        assert mine - {a} == near
    # inference: every point a node, 4 nearest each
    x2, _, nodes2, edges2 = point_graph_inputs(xyz, None, nrgb=None, params=MCRFParams())
    assert nodes2.tolist() == list(range(200)) and x2.shape[0] == 200
    assert edges2.shape[1] == 2 and edges2.min() >= 0 and edges2.max() < 200
    # degenerate: one point, no anchors
    _, _, nodes3, edges3 = point_graph_inputs(
        xyz[:1], np.array([0]), nrgb=None, params=MCRFParams()
    )
    assert nodes3.tolist() == [0] and edges3.shape == (0, 2)
    x4, _, nodes4, _ = point_graph_inputs(
        xyz, np.zeros(0, np.int64), nrgb=None, params=MCRFParams()
    )
    assert nodes4.size == 0 and x4.shape == (0, len(names))


def test_feature_names_follow_the_context_features():
    r0, p0 = feature_names(
        False, MCRFParams(scales=(), column_cells=(), spin_scales=(), cylinder_scales=())
    )
    assert r0 == p0 and "nr" not in r0 and r0[-2:] == ["log_radius", "log_count"]
    rc, _ = feature_names(
        True, MCRFParams(scales=(), column_cells=(), spin_scales=(), cylinder_scales=())
    )
    assert {"nr", "ng", "nb"} <= set(rc)
    r1, _ = feature_names(False, MCRFParams(scales=(10,), column_cells=(), spin_scales=(10,)))
    assert r1[: len(r0)] == r0 and len(r1) > len(r0)
