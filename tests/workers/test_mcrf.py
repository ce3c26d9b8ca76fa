"""Pairwise CRFs of the mCRF (thesis ch. 5, eqs 5-6 .. 5-12): BP, training, graphs."""

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import approx_fprime

import workers.mcrf as M
from workers.errors import ParameterError, ShapeError
from workers.features import region_features
from workers.neighbours import knn


def _brute_marginals(phi, edges, th):
    n, C = phi.shape
    P = np.zeros([C] * n)
    for lab in itertools.product(range(C), repeat=n):
        s = sum(phi[i, lab[i]] for i in range(n))
        s += sum(th[k, lab[a], lab[b]] for k, (a, b) in enumerate(edges))
        P[lab] = np.exp(s)
    P /= P.sum()
    return np.array([P.sum(axis=tuple(j for j in range(n) if j != i)) for i in range(n)])


def _reference_bp(phi, edges, th, iterations, damping, tol):
    """Parallel-schedule log-domain BP written plainly with numpy (the compiled sweeps'
    reference): node beliefs and sweeps."""
    n, C = phi.shape
    E = edges.shape[0]
    src, dst = np.r_[edges[:, 0], edges[:, 1]], np.r_[edges[:, 1], edges[:, 0]]
    rev = np.r_[np.arange(E, 2 * E), np.arange(E)]
    pot = np.concatenate([th, th.transpose(0, 2, 1)])
    msg = np.zeros((2 * E, C))
    sweeps = 0
    for sweeps in range(1, iterations + 1):  # noqa: B007
        inc = np.zeros((n, C))
        np.add.at(inc, dst, msg)
        cav = (phi + inc)[src] - msg[rev]
        lm = cav[:, :, None] + pot
        new = np.log(np.exp(lm - lm.max(axis=(1, 2), keepdims=True)).sum(axis=1))
        new -= np.log(np.exp(new).sum(axis=1, keepdims=True))
        new = damping * msg + (1 - damping) * new
        delta = np.abs(new - msg).max()
        msg = new
        if delta < tol:
            break
    inc = np.zeros((n, C))
    np.add.at(inc, dst, msg)
    b = np.exp(phi + inc - (phi + inc).max(axis=1, keepdims=True))
    return b / b.sum(axis=1, keepdims=True), sweeps


@settings(max_examples=30, deadline=None)
@given(st.integers(3, 40), st.integers(2, 5), st.floats(0.0, 0.9), st.integers(0, 2**31))
def test_bp_sweeps_match_the_plain_numpy_schedule(n, C, damping, seed):
    """The compiled sweeps give the messages of the plain numpy parallel schedule on
    loopy graphs (same beliefs, same number of sweeps)."""
    rng = np.random.default_rng(seed)
    e = np.unique(np.sort(rng.integers(0, n, (2 * n, 2)), axis=1), axis=0)
    e = e[e[:, 0] != e[:, 1]]
    phi = rng.normal(size=(n, C))
    th = rng.normal(size=(e.shape[0], C, C))
    if M._is_forest(n, e):
        damping = 0.0  # loopy_bp drops the damping on forests
    b, _, sweeps = M.loopy_bp(phi, e, th, iterations=40, damping=damping, tol=1e-6)
    ref, ref_sweeps = _reference_bp(phi, e, th, 40, damping, 1e-6)
    assert sweeps == ref_sweeps
    np.testing.assert_allclose(b, ref, atol=1e-9)
    b2, be2, _ = M.loopy_bp(phi, e, th, iterations=40, damping=damping, tol=1e-6,
                            edge_beliefs=False)  # fmt: skip
    np.testing.assert_array_equal(b2, b)
    assert be2.shape == (0, C, C)


@settings(max_examples=25, deadline=None)
@given(st.integers(2, 6), st.integers(2, 3), st.integers(0, 2**31))
def test_bp_is_exact_on_trees(n, C, seed):
    rng = np.random.default_rng(seed)
    parent = [int(rng.integers(0, i)) for i in range(1, n)]
    edges = np.array([[p, i] for i, p in zip(range(1, n), parent, strict=True)])
    phi = rng.normal(size=(n, C))
    th = rng.normal(size=(n - 1, C, C))
    b, be, sweeps = M.loopy_bp(phi, edges, th, iterations=200, damping=0.0, tol=1e-13)
    np.testing.assert_allclose(b, _brute_marginals(phi, edges, th), atol=1e-9)
    np.testing.assert_allclose(be.sum(axis=(1, 2)), 1.0)
    np.testing.assert_allclose(be.sum(axis=2), b[edges[:, 0]], atol=1e-9)  # consistent
    assert sweeps < 200


@settings(max_examples=25, deadline=None)
@given(st.integers(2, 7), st.integers(0, 2**31))
def test_bp_on_a_forest_drops_the_damping_and_stops_after_the_diameter(n, seed):
    rng = np.random.default_rng(seed)
    parent = [int(rng.integers(0, i)) for i in range(1, n)]
    edges = np.array([[p, i] for i, p in zip(range(1, n), parent, strict=True)])
    phi = rng.normal(size=(n, 2))
    th = rng.normal(size=(n - 1, 2, 2))
    # damping asked for, but a tree needs none: exact within diameter + 2 sweeps
    b, _, sweeps = M.loopy_bp(phi, edges, th, iterations=200, damping=0.5, tol=1e-13)
    np.testing.assert_allclose(b, _brute_marginals(phi, edges, th), atol=1e-9)
    assert sweeps <= n + 1
    assert M._is_forest(n, edges) and M._is_forest(n + 3, edges)  # isolated nodes too
    if n >= 3:  # one more edge closes a loop (or repeats an edge)
        assert not M._is_forest(n, np.r_[edges, [[0, n - 1]]])
    assert not M._is_forest(n, np.r_[edges, edges[:1, ::-1]])  # a repeated edge is a loop


def test_bp_on_a_loop_is_close_and_damped_bp_converges():
    rng = np.random.default_rng(1)
    edges = np.array([[0, 1], [1, 2], [2, 3], [3, 0]])
    phi = rng.normal(size=(4, 2))
    th = 0.3 * rng.normal(size=(4, 2, 2))
    b, _, sweeps = M.loopy_bp(phi, edges, th, iterations=500, damping=0.5, tol=1e-12)
    assert sweeps < 500
    assert np.abs(b - _brute_marginals(phi, edges, th)).max() < 0.02  # weak coupling


@pytest.mark.parametrize("training", ["pl", "bp"])
def test_gradients_match_finite_differences(training):
    rng = np.random.default_rng(0)
    n, D, C = 25, 3, 3
    X = rng.normal(size=(n, D))
    y = rng.integers(0, C, n)
    e = M.knn_edges(rng.normal(size=(n, 3)), 3)
    F = M.edge_features(X, e)
    prm = M.CRFParams(training=training, bp_iterations=300, bp_tol=1e-12, bp_damping=0.3)
    theta = 0.3 * rng.normal(size=C * (D + 1) + C * C * F.shape[1])

    def f(t):
        return M._objective(t, X, y, e, F, C, prm, True)[0]

    num = approx_fprime(theta, f, 1e-6)
    ana = M._objective(theta, X, y, e, F, C, prm, True)[1]
    assert np.abs(num - ana).max() / np.abs(num).max() < 1e-4


def test_logistic_regression_separates_and_crf_smooths_labels():
    rng = np.random.default_rng(3)
    # a chain of 200 nodes in 2 runs of labels, the feature a noisy hint of the label
    y = np.r_[np.zeros(100, int), np.ones(100, int)]
    X = (y + rng.normal(0, 0.9, 200))[:, None]
    e = np.c_[np.arange(199), np.arange(1, 200)]
    F = M.edge_features(X, e)
    w_lr, info = M.fit_crf(X, y, e[:0], F[:0], 2, with_edges=False)
    assert info["success"] and w_lr.edge.shape == (2, 2, 0)
    acc_lr = (M.crf_marginals(w_lr, X, e[:0], F[:0]).argmax(1) == y).mean()
    w, _ = M.fit_crf(X, y, e, F, 2)
    assert w.edge[0, 0, 0] > w.edge[0, 1, 0]  # neighbours agree
    np.testing.assert_allclose(w.edge, w.edge.transpose(1, 0, 2))
    acc_crf = (M.crf_marginals(w, X, e, F).argmax(1) == y).mean()
    assert acc_lr > 0.65 and acc_crf > acc_lr + 0.1


def test_bp_training_agrees_with_pseudo_likelihood_on_a_tree():
    rng = np.random.default_rng(4)
    y = np.r_[np.zeros(60, int), np.ones(60, int)]
    X = (y + rng.normal(0, 1.0, 120))[:, None]
    e = np.c_[np.arange(119), np.arange(1, 120)]
    F = M.edge_features(X, e)
    w_pl, _ = M.fit_crf(X, y, e, F, 2, params=M.CRFParams(training="pl"))
    w_bp, _ = M.fit_crf(X, y, e, F, 2, params=M.CRFParams(training="bp", bp_iterations=200))
    a_pl = (M.crf_marginals(w_pl, X, e, F).argmax(1) == y).mean()
    a_bp = (M.crf_marginals(w_bp, X, e, F).argmax(1) == y).mean()
    assert abs(a_pl - a_bp) < 0.1 and min(a_pl, a_bp) > 0.8


def test_knn_edges_and_local_graph():
    rng = np.random.default_rng(0)
    c = rng.normal(size=(50, 3))
    e = M.knn_edges(c, 4)
    assert (e[:, 0] < e[:, 1]).all() and np.unique(e, axis=0).shape == e.shape
    deg = np.bincount(e.reshape(-1), minlength=50)
    assert deg.min() >= 4
    assert M.knn_edges(c[:1], 4).shape == (0, 2) and M.knn_edges(c, 0).shape == (0, 2)
    with pytest.raises(ParameterError):
        M.knn_edges(c, -1)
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


def test_params_and_inputs_are_checked():
    with pytest.raises(ParameterError, match="training"):
        M.CRFParams(training="ml")
    with pytest.raises(ParameterError, match="prior_sigma"):
        M.CRFParams(prior_sigma=0)
    with pytest.raises(ParameterError, match="model"):
        M.MCRFParams(model="svm")
    p = M.MCRFParams(model="local", neighbours=3, crf=M.CRFParams(training="bp"))
    assert M.MCRFParams.from_dict(p.to_dict()) == p
    X = np.zeros((3, 2))
    e = np.array([[0, 5]])
    with pytest.raises(ShapeError, match="outside"):
        M.fit_crf(X, np.array([0, 1, 0]), e, M.edge_features(np.zeros((6, 2)), e), 2)
    with pytest.raises(ShapeError, match="non-finite"):
        M.fit_crf(np.full((3, 2), np.nan), np.array([0, 1, 0]), e[:0], np.zeros((0, 3)), 2)
    with pytest.raises(ShapeError, match="labels must lie"):
        M.fit_crf(X, np.array([0, 1, 2]), e[:0], np.zeros((0, 3)), 2)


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


def test_fit_and_expand_bins_hand_built():
    z = np.c_[np.arange(10.0), np.r_[np.zeros(9), 1.0]]
    b = M.fit_bins(z, 4)
    assert b.shape == (2, 3)
    np.testing.assert_allclose(b[0], np.quantile(np.arange(10.0), [0.25, 0.5, 0.75]))
    # a column with one distinct quantile is padded with +inf (its other bins stay empty)
    assert b[1, 0] == 0.0 and np.isinf(b[1, 1:]).all()
    x = M.expand_bins(z, b)
    assert x.shape == (10, 2 + 2 * 4)
    np.testing.assert_array_equal(x[:, :2], z)
    onehot = x[:, 2:].reshape(10, 2, 4)
    np.testing.assert_array_equal(onehot.sum(axis=2), 1.0)  # one bin per feature
    assert onehot[0, 0].argmax() == 0 and onehot[9, 0].argmax() == 3
    assert (onehot[:9, 1].argmax(axis=1) == 1).all() and onehot[9, 1].argmax() == 1
    # no bins: the features themselves
    assert M.expand_bins(z, M.fit_bins(z, 0)) is not None
    np.testing.assert_array_equal(M.expand_bins(z, M.fit_bins(z, 0)), z)
    with pytest.raises(ShapeError):
        M.expand_bins(z, b[:1])
    with pytest.raises(ParameterError):
        M.fit_bins(z, 65)


def test_binned_logistic_regression_fits_a_band():
    """A class inside a band of one feature: linear LR cannot, the binned one can."""
    rng = np.random.default_rng(0)
    x = rng.uniform(-3, 3, (3000, 1))
    y = (np.abs(x[:, 0]) < 1).astype(np.int64)
    none = np.zeros((0, 2), np.int64)
    acc = {}
    for nb in (0, 8):
        b = M.fit_bins(x, nb)
        X = M.expand_bins(x, b)
        w, _ = M.fit_crf(X, y, none, np.zeros((0, 2)), 2, with_edges=False)
        p = M.crf_marginals(w, X, none, np.zeros((0, 2)), M.CRFParams())
        acc[nb] = float((p.argmax(1) == y).mean())
    # bins of 0.75 (uniform quantiles) misplace the band edges by up to 0.25: at best 0.92
    assert acc[0] < 0.75 and acc[8] > 0.88, acc


def test_binned_marginals_gather_the_same_scores_as_the_one_hot_matrix():
    rng = np.random.default_rng(4)
    z = rng.normal(size=(300, 3))
    y = (z[:, 0] ** 2 + z[:, 1] > 1).astype(np.int64)
    b = M.fit_bins(z, 6)
    e = M.knn_edges(rng.uniform(0, 10, (300, 3)), 3)
    w, _ = M.fit_crf(M.expand_bins(z, b), y, e, M.edge_features(z, e), 2, with_edges=True)
    prm = M.CRFParams()
    a = M.crf_marginals(w, M.expand_bins(z, b), e, M.edge_features(z, e), prm)
    g = M.crf_marginals(w, z, e, M.edge_features(z, e), prm, bins=b)
    np.testing.assert_allclose(g, a, rtol=1e-9, atol=1e-12)
    with pytest.raises(ShapeError, match="do not fit"):
        M.crf_marginals(w, z[:, :2], e, M.edge_features(z[:, :2], e), prm, bins=b[:2])


def test_standardise_clips_to_the_training_range():
    rng = np.random.default_rng(4)
    x = rng.normal(size=(200, 3)) * [1.0, 5.0, 0.0]  # the last feature never varies
    mean, std = M.fit_standardiser(x)
    lo, hi = M.fit_bounds(x)
    np.testing.assert_array_equal(lo, x.min(axis=0))
    np.testing.assert_array_equal(hi, x.max(axis=0))
    # inside the range: the plain standardisation
    np.testing.assert_array_equal(
        M.standardise(x, mean, std, (lo, hi)), M.standardise(x, mean, std)
    )
    far = np.array([[100.0, -100.0, 3.0]])
    z = M.standardise(far, mean, std, (lo, hi))
    np.testing.assert_allclose(z[0, :2], [(hi[0] - mean[0]) / std[0], (lo[1] - mean[1]) / std[1]])
    assert z[0, 2] == 0.0  # a constant feature stays 0
    # no training rows: no bounds
    lo0, hi0 = M.fit_bounds(np.zeros((0, 2)))
    assert np.isneginf(lo0).all() and np.isposinf(hi0).all()
    with pytest.raises(ShapeError):
        M.fit_bounds(np.zeros(3))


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
