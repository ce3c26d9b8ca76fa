"""The multi-scale CRF (thesis ch. 5, eqs 5-6, 5-12): local graphs, P_l, point labels, params."""

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import workers.mcrf as M
from workers.crf import CRFParams
from workers.errors import ParameterError, ShapeError
from workers.features import region_features
from workers.neighbours import knn


def test_local_graph_draws_m_members_of_each_supervoxel():
    # super-voxels 0..2 with 6, 2 and 1 members; seeds are members
    indptr = np.array([0, 6, 8, 9])
    members = np.array([0, 1, 2, 3, 4, 5, 6, 7, 8])
    seeds = np.array([2, 7, 8])
    g = M.local_graph(seeds, indptr, members, 4, np.random.default_rng(0))
    np.testing.assert_array_equal(g.points[:3], seeds)
    np.testing.assert_array_equal(g.mid, [0, 1, 2])
    drawn = g.points[3:]
    assert np.bincount(g.supervoxel[3:], minlength=3).tolist() == [4, 1, 0]
    assert set(drawn[g.supervoxel[3:] == 0]) <= {0, 1, 3, 4, 5} and 6 in drawn
    assert (g.edges[:, 0] == g.supervoxel[g.edges[:, 1]]).all()


def test_point_labels_take_the_product_of_their_supervoxels():
    P = np.array([[0.9, 0.1], [0.4, 0.6], [0.2, 0.8]])
    indptr = np.array([0, 2, 4, 5])
    members = np.array([0, 1, 1, 2, 3])
    lab, conf = M.point_labels(P, indptr, members, 5)
    # point 1 is in super-voxels 0 and 1: 0.9*0.4 = 0.36 > 0.1*0.6 = 0.06
    assert lab.tolist() == [0, 0, 1, 1, -1]
    assert conf[1] == pytest.approx(0.36 / 0.42) and conf[4] == 0.0


def test_params_are_checked_and_round_trip():
    with pytest.raises(ParameterError, match=r"\[mcrf\] model = 'svm' is out of range"):
        M.MCRFParams(model="svm")
    with pytest.raises(ParameterError, match=r"\[mcrf\] bins = 1"):
        M.MCRFParams(bins=1)
    with pytest.raises(ParameterError, match="spin_scales"):
        M.MCRFParams(spin_scales=(2,))
    with pytest.raises(ParameterError, match="column_cells"):
        M.MCRFParams(column_cells=(0.5, 0))
    p = M.MCRFParams(model="local", neighbours=3, crf=CRFParams(training="bp"), scales=[10])
    assert p.scales == (10,)
    assert M.MCRFParams.from_dict(p.to_dict()) == p
    assert M.MCRFParams.from_dict({"crf": {"max_iter": 5}}).crf == CRFParams(max_iter=5)
    with pytest.raises(ParameterError, match="unknown key"):
        M.MCRFParams.from_dict({"crf": {"sigma": 1.0}})


def test_params_defaults_and_inference_keys():
    p = M.MCRFParams()
    assert (p.m_inference, p.local_term, p.spin_scales) == (8, "mean", (10,))
    d = {x.name: x for x in M.MCRFParams.declarations()}
    assert {k for k, x in d.items() if x.inference} == {"model", "local_term", "m_inference"}
    assert "crf" not in d and all(x.section == "mcrf" and x.source for x in d.values())
    q = M.inference_params(M.MCRFParams(m=4, m_inference=8))
    assert q.m == 8 and M.inference_params(M.MCRFParams(m_inference=0)).m == 4


def test_region_features_are_finite_and_named():
    rng = np.random.default_rng(0)
    xyz = np.r_[np.c_[rng.uniform(0, 5, (300, 2)), np.zeros(300)], rng.normal(2, 1, (100, 3))]
    nb = knn(xyz, k=10)
    mat, names = region_features(
        xyz, nb.indptr, nb.indices, xyz, nb.radius, ground_z=np.zeros(400),
        nrgb=np.full((400, 3), 1 / 3),
    )  # fmt: skip
    assert mat.shape == (400, len(names)) and np.isfinite(mat).all()
    assert names[-2:] == ["log_radius", "log_count"] and "abs_nz" in names and "nr" in names
    nz = mat[:, names.index("abs_nz")]
    assert np.median(nz[:300]) > 0.99  # the plane's normal is vertical


def test_local_term_mid_and_geometric_mean():
    """P_l of a super-voxel: the mid-point's marginal, or the normalised geometric mean
    of its local nodes' marginals (each node one equal vote)."""
    P = np.array(
        [
            [0.6, 0.4],  # sv 0, mid
            [0.9, 0.1],  # sv 1, mid
            [0.2, 0.8],  # sv 0
            [0.3, 0.7],  # sv 0
            [0.5, 0.5],  # sv 1
        ]
    )
    sv = np.array([0, 1, 0, 0, 1])
    mid = np.array([0, 1])
    np.testing.assert_array_equal(M.local_term(P, sv, mid, 2, "mid"), P[:2])
    got = M.local_term(P, sv, mid, 2, "mean")
    g0 = np.array([0.6 * 0.2 * 0.3, 0.4 * 0.8 * 0.7]) ** (1 / 3)
    g1 = np.array([0.9 * 0.5, 0.1 * 0.5]) ** (1 / 2)
    np.testing.assert_allclose(got, [g0 / g0.sum(), g1 / g1.sum()], rtol=1e-12)
    # the mid-point alone says class 0, its two drawn points outvote it
    assert got[0].argmax() == 1 and P[0].argmax() == 0
    # exact zeros stay finite
    Z = np.array([[1.0, 0.0], [0.0, 1.0]])
    out = M.local_term(Z, np.array([0, 0]), np.array([0]), 1, "mean")
    assert np.isfinite(out).all() and np.isclose(out.sum(), 1.0)
    with pytest.raises(ParameterError, match="valid"):
        M.local_term(P, sv, mid, 2, "median")
    with pytest.raises(ShapeError, match="has no local node"):
        M.local_term(P, sv, np.array([0, 1, 2]), 3, "mean")
    with pytest.raises(ShapeError, match="do not fit"):
        M.local_term(P, sv[:3], mid, 2, "mean")
    with pytest.raises(ParameterError, match="local_term"):
        M.MCRFParams(local_term="max")


@settings(max_examples=50, deadline=None)
@given(st.integers(1, 30), st.integers(1, 6), st.integers(2, 5), st.integers(0, 2**31))
def test_local_term_mean_is_a_distribution_and_unanimity_wins(n_sv, m, C, seed):
    rng = np.random.default_rng(seed)
    g = M.local_graph(
        np.arange(n_sv) * (m + 1),
        np.arange(0, (n_sv + 1) * (m + 1), m + 1),
        np.arange(n_sv * (m + 1)),
        m,
        rng,
    )
    P = rng.dirichlet(np.ones(C), size=g.points.size)
    out = M.local_term(P, g.supervoxel, g.mid, n_sv, "mean")
    assert out.shape == (n_sv, C)
    np.testing.assert_allclose(out.sum(axis=1), 1.0, rtol=1e-12)
    # when every node of a super-voxel puts the most mass on one class, so does the mean
    c = rng.integers(0, C, n_sv)
    Q = np.full((g.points.size, C), 0.1 / C)
    Q[np.arange(g.points.size), c[g.supervoxel]] += 0.9
    np.testing.assert_array_equal(M.local_term(Q, g.supervoxel, g.mid, n_sv, "mean").argmax(1), c)


def test_stack_graphs_keeps_labelled_nodes_and_the_edges_between_them():
    a = (np.arange(6.0).reshape(3, 2), np.array([0, -1, 1]), np.array([[0, 1], [0, 2]]))
    b = (np.full((2, 2), 9.0), np.array([1, 0]), np.array([[0, 1]]))
    x, y, e = M.stack_graphs([a, b])
    np.testing.assert_array_equal(x, [[0, 1], [4, 5], [9, 9], [9, 9]])
    assert x.dtype == np.float64 and y.tolist() == [0, 1, 1, 0]
    assert e.tolist() == [[0, 1], [2, 3]]  # the edge to the unlabelled node is dropped
    x0, y0, e0 = M.stack_graphs([])
    assert x0.shape == (0, 0) and y0.shape == (0,) and e0.shape == (0, 2)


def _two_planes(n=3000, seed=0):
    """A ground plane (class 0) and a wall (class 1)."""
    rng = np.random.default_rng(seed)
    g = np.c_[rng.uniform(0, 10, (n, 2)), rng.normal(0, 0.01, n)]
    w = np.c_[np.full(n, 10.0) + rng.normal(0, 0.01, n), rng.uniform(0, 10, n),
              rng.uniform(0.2, 6, n)]  # fmt: skip
    return np.r_[g, w], np.r_[np.zeros(n, np.int64), np.ones(n, np.int64)]


def test_fit_mcrf_and_classify_a_two_class_block():
    from workers.mcrf_inputs import block_inputs, point_training_arrays, training_arrays
    from workers.supervoxels import supervoxels

    xyz, y = _two_planes()
    sv = supervoxels(xyz, rng=0)
    prm = M.MCRFParams(scales=(10,), spin_scales=(), crf=CRFParams(max_iter=30))
    bi = block_inputs(xyz, sv, nrgb=None, params=prm, rng=np.random.default_rng(0))
    t = training_arrays(bi, sv, y, 2)
    t.update(point_training_arrays(xyz, sv, y, nrgb=None, params=prm))
    graph = [
        (t[f"crf_{k}_x"], t[f"crf_{k}_y"], t[f"crf_{k}_edges"]) for k in ("region", "point", "pt")
    ]
    models, counts = M.fit_mcrf([graph[0]], [graph[1]], 2, prm, point_graph=[graph[2]])
    assert (
        counts["supervoxels"] == sv.n_supervoxels
        and counts["class_counts"].sum() == sv.n_supervoxels
    )
    assert models.regional_lr.weights.edge.shape[2] == 0 and models.point is not None
    for kind in ("mcrf", "local", "regional", "lr"):
        p = dataclasses.replace(prm, model=kind)
        bi2 = block_inputs(
            xyz, sv, nrgb=None, params=M.inference_params(p), rng=np.random.default_rng(1)
        )
        lab, conf, P = M.classify_supervoxels(bi2, sv, xyz.shape[0], p, models, 2)
        assert P.shape == (sv.n_supervoxels, 2) and np.allclose(P.sum(axis=1), 1)
        assert (lab == y).mean() > 0.95, kind
        assert conf.dtype == np.float32 and (conf > 0.5).all()
    from workers.mcrf_inputs import point_graph_inputs

    x, _, _, e = point_graph_inputs(xyz, None, nrgb=None, params=prm)
    lab, _, P = M.classify_points(models.point, x, e, prm.crf)
    assert P.shape == (xyz.shape[0], 2) and (lab == y).mean() > 0.95
    with pytest.raises(ShapeError, match="labelled super-voxel"):
        M.fit_mcrf([(t["crf_region_x"], np.full(sv.n_supervoxels, -1), t["crf_region_edges"])],
                   [graph[1]], 2, prm)  # fmt: skip
