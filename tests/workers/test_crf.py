"""The generic pairwise CRF (thesis 5.3, eqs 5-7 .. 5-11): BP, training, graphs, bins."""

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import approx_fprime

import workers.crf as W
from workers.errors import ParameterError, ShapeError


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
    if W._is_forest(n, e):
        damping = 0.0  # loopy_bp drops the damping on forests
    b, _, sweeps = W.loopy_bp(phi, e, th, iterations=40, damping=damping, tol=1e-6)
    ref, ref_sweeps = _reference_bp(phi, e, th, 40, damping, 1e-6)
    assert sweeps == ref_sweeps
    np.testing.assert_allclose(b, ref, atol=1e-9)
    b2, be2, _ = W.loopy_bp(phi, e, th, iterations=40, damping=damping, tol=1e-6,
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
    b, be, sweeps = W.loopy_bp(phi, edges, th, iterations=200, damping=0.0, tol=1e-13)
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
    b, _, sweeps = W.loopy_bp(phi, edges, th, iterations=200, damping=0.5, tol=1e-13)
    np.testing.assert_allclose(b, _brute_marginals(phi, edges, th), atol=1e-9)
    assert sweeps <= n + 1
    assert W._is_forest(n, edges) and W._is_forest(n + 3, edges)  # isolated nodes too
    if n >= 3:  # one more edge closes a loop (or repeats an edge)
        assert not W._is_forest(n, np.r_[edges, [[0, n - 1]]])
    assert not W._is_forest(n, np.r_[edges, edges[:1, ::-1]])  # a repeated edge is a loop


def test_bp_on_a_loop_is_close_and_damped_bp_converges():
    rng = np.random.default_rng(1)
    edges = np.array([[0, 1], [1, 2], [2, 3], [3, 0]])
    phi = rng.normal(size=(4, 2))
    th = 0.3 * rng.normal(size=(4, 2, 2))
    b, _, sweeps = W.loopy_bp(phi, edges, th, iterations=500, damping=0.5, tol=1e-12)
    assert sweeps < 500
    assert np.abs(b - _brute_marginals(phi, edges, th)).max() < 0.02  # weak coupling


@pytest.mark.parametrize("training", ["pl", "bp"])
def test_gradients_match_finite_differences(training):
    rng = np.random.default_rng(0)
    n, D, C = 25, 3, 3
    X = rng.normal(size=(n, D))
    y = rng.integers(0, C, n)
    e = W.knn_edges(rng.normal(size=(n, 3)), 3)
    F = W.edge_features(X, e)
    prm = W.CRFParams(training=training, bp_iterations=300, bp_tol=1e-12, bp_damping=0.3)
    theta = 0.3 * rng.normal(size=C * (D + 1) + C * C * F.shape[1])

    def f(t):
        return W._objective(t, X, y, e, F, C, prm, True)[0]

    num = approx_fprime(theta, f, 1e-6)
    ana = W._objective(theta, X, y, e, F, C, prm, True)[1]
    assert np.abs(num - ana).max() / np.abs(num).max() < 1e-4


def test_logistic_regression_separates_and_crf_smooths_labels():
    rng = np.random.default_rng(3)
    # a chain of 200 nodes in 2 runs of labels, the feature a noisy hint of the label
    y = np.r_[np.zeros(100, int), np.ones(100, int)]
    X = (y + rng.normal(0, 0.9, 200))[:, None]
    e = np.c_[np.arange(199), np.arange(1, 200)]
    F = W.edge_features(X, e)
    w_lr, info = W.fit_crf(X, y, e[:0], F[:0], 2, with_edges=False)
    assert info["success"] and w_lr.edge.shape == (2, 2, 0)
    acc_lr = (W.crf_marginals(w_lr, X, e[:0], F[:0]).argmax(1) == y).mean()
    w, _ = W.fit_crf(X, y, e, F, 2)
    assert w.edge[0, 0, 0] > w.edge[0, 1, 0]  # neighbours agree
    np.testing.assert_allclose(w.edge, w.edge.transpose(1, 0, 2))
    acc_crf = (W.crf_marginals(w, X, e, F).argmax(1) == y).mean()
    assert acc_lr > 0.65 and acc_crf > acc_lr + 0.1


def test_bp_training_agrees_with_pseudo_likelihood_on_a_tree():
    rng = np.random.default_rng(4)
    y = np.r_[np.zeros(60, int), np.ones(60, int)]
    X = (y + rng.normal(0, 1.0, 120))[:, None]
    e = np.c_[np.arange(119), np.arange(1, 120)]
    F = W.edge_features(X, e)
    w_pl, _ = W.fit_crf(X, y, e, F, 2, params=W.CRFParams(training="pl"))
    w_bp, _ = W.fit_crf(X, y, e, F, 2, params=W.CRFParams(training="bp", bp_iterations=200))
    a_pl = (W.crf_marginals(w_pl, X, e, F).argmax(1) == y).mean()
    a_bp = (W.crf_marginals(w_bp, X, e, F).argmax(1) == y).mean()
    assert abs(a_pl - a_bp) < 0.1 and min(a_pl, a_bp) > 0.8


def test_knn_edges():
    rng = np.random.default_rng(0)
    c = rng.normal(size=(50, 3))
    e = W.knn_edges(c, 4)
    assert (e[:, 0] < e[:, 1]).all() and np.unique(e, axis=0).shape == e.shape
    deg = np.bincount(e.reshape(-1), minlength=50)
    assert deg.min() >= 4
    assert W.knn_edges(c[:1], 4).shape == (0, 2) and W.knn_edges(c, 0).shape == (0, 2)
    with pytest.raises(ParameterError):
        W.knn_edges(c, -1)


def test_params_and_inputs_are_checked():
    with pytest.raises(ParameterError, match=r"\[mcrf\] training = 'ml' is out of range"):
        W.CRFParams(training="ml")
    with pytest.raises(ParameterError, match="prior_sigma"):
        W.CRFParams(prior_sigma=0)
    with pytest.raises(ParameterError, match="bp_damping"):
        W.CRFParams(bp_damping=1.0)
    p = W.CRFParams(training="bp", max_iter=np.int64(60), bp_damping=0)
    assert isinstance(p.max_iter, int) and isinstance(p.bp_damping, float)
    assert W.CRFParams.from_dict(p.to_dict()) == p
    with pytest.raises(ParameterError, match="unknown key"):
        W.CRFParams.from_dict({"sigma": 1.0})
    X = np.zeros((3, 2))
    e = np.array([[0, 5]])
    with pytest.raises(ShapeError, match="outside"):
        W.fit_crf(X, np.array([0, 1, 0]), e, W.edge_features(np.zeros((6, 2)), e), 2)
    with pytest.raises(ShapeError, match="non-finite"):
        W.fit_crf(np.full((3, 2), np.nan), np.array([0, 1, 0]), e[:0], np.zeros((0, 3)), 2)
    with pytest.raises(ShapeError, match="labels must lie"):
        W.fit_crf(X, np.array([0, 1, 2]), e[:0], np.zeros((0, 3)), 2)


def test_params_declare_the_inference_keys():
    d = {x.name: x for x in W.CRFParams.declarations()}
    assert {k for k, x in d.items() if x.inference} == {"bp_iterations", "bp_damping"}
    assert all(x.section == "mcrf" and x.source and x.doc for x in d.values())


def test_fit_and_expand_bins_hand_built():
    z = np.c_[np.arange(10.0), np.r_[np.zeros(9), 1.0]]
    b = W.fit_bins(z, 4)
    assert b.shape == (2, 3)
    np.testing.assert_allclose(b[0], np.quantile(np.arange(10.0), [0.25, 0.5, 0.75]))
    # a column with one distinct quantile is padded with +inf (its other bins stay empty)
    assert b[1, 0] == 0.0 and np.isinf(b[1, 1:]).all()
    x = W.expand_bins(z, b)
    assert x.shape == (10, 2 + 2 * 4)
    np.testing.assert_array_equal(x[:, :2], z)
    onehot = x[:, 2:].reshape(10, 2, 4)
    np.testing.assert_array_equal(onehot.sum(axis=2), 1.0)  # one bin per feature
    assert onehot[0, 0].argmax() == 0 and onehot[9, 0].argmax() == 3
    assert (onehot[:9, 1].argmax(axis=1) == 1).all() and onehot[9, 1].argmax() == 1
    # no bins: the features themselves
    assert W.expand_bins(z, W.fit_bins(z, 0)) is not None
    np.testing.assert_array_equal(W.expand_bins(z, W.fit_bins(z, 0)), z)
    with pytest.raises(ShapeError):
        W.expand_bins(z, b[:1])
    with pytest.raises(ParameterError):
        W.fit_bins(z, 65)


def test_binned_logistic_regression_fits_a_band():
    """A class inside a band of one feature: linear LR cannot, the binned one can."""
    rng = np.random.default_rng(0)
    x = rng.uniform(-3, 3, (3000, 1))
    y = (np.abs(x[:, 0]) < 1).astype(np.int64)
    none = np.zeros((0, 2), np.int64)
    acc = {}
    for nb in (0, 8):
        b = W.fit_bins(x, nb)
        X = W.expand_bins(x, b)
        w, _ = W.fit_crf(X, y, none, np.zeros((0, 2)), 2, with_edges=False)
        p = W.crf_marginals(w, X, none, np.zeros((0, 2)), W.CRFParams())
        acc[nb] = float((p.argmax(1) == y).mean())
    # bins of 0.75 (uniform quantiles) misplace the band edges by up to 0.25: at best 0.92
    assert acc[0] < 0.75 and acc[8] > 0.88, acc


def test_binned_marginals_gather_the_same_scores_as_the_one_hot_matrix():
    rng = np.random.default_rng(4)
    z = rng.normal(size=(300, 3))
    y = (z[:, 0] ** 2 + z[:, 1] > 1).astype(np.int64)
    b = W.fit_bins(z, 6)
    e = W.knn_edges(rng.uniform(0, 10, (300, 3)), 3)
    w, _ = W.fit_crf(W.expand_bins(z, b), y, e, W.edge_features(z, e), 2, with_edges=True)
    prm = W.CRFParams()
    a = W.crf_marginals(w, W.expand_bins(z, b), e, W.edge_features(z, e), prm)
    g = W.crf_marginals(w, z, e, W.edge_features(z, e), prm, bins=b)
    np.testing.assert_allclose(g, a, rtol=1e-9, atol=1e-12)
    with pytest.raises(ShapeError, match="do not fit"):
        W.crf_marginals(w, z[:, :2], e, W.edge_features(z[:, :2], e), prm, bins=b[:2])


def test_standardise_clips_to_the_training_range():
    rng = np.random.default_rng(4)
    x = rng.normal(size=(200, 3)) * [1.0, 5.0, 0.0]  # the last feature never varies
    mean, std = W.fit_standardiser(x)
    lo, hi = W.fit_bounds(x)
    np.testing.assert_array_equal(lo, x.min(axis=0))
    np.testing.assert_array_equal(hi, x.max(axis=0))
    # inside the range: the plain standardisation
    np.testing.assert_array_equal(
        W.standardise(x, mean, std, (lo, hi)), W.standardise(x, mean, std)
    )
    far = np.array([[100.0, -100.0, 3.0]])
    z = W.standardise(far, mean, std, (lo, hi))
    np.testing.assert_allclose(z[0, :2], [(hi[0] - mean[0]) / std[0], (lo[1] - mean[1]) / std[1]])
    assert z[0, 2] == 0.0  # a constant feature stays 0
    # no training rows: no bounds
    lo0, hi0 = W.fit_bounds(np.zeros((0, 2)))
    assert np.isneginf(lo0).all() and np.isposinf(hi0).all()
    with pytest.raises(ShapeError):
        W.fit_bounds(np.zeros(3))


@pytest.mark.parametrize("training", ["bp", "pl"])
def test_binned_training_is_the_one_hot_objective_without_the_matrix(training):
    # fit_crf(z, bins=b) fits the weights of expand_bins(z, b) from a sparse design
    rng = np.random.default_rng(5)
    n, D, C = 400, 4, 3
    z = rng.normal(size=(n, D))
    y = rng.integers(0, C, n)
    e = W.knn_edges(rng.normal(size=(n, 3)), 3)
    b = W.fit_bins(z, 5)
    F = W.edge_features(z, e)
    prm = W.CRFParams(training=training)
    dense = W.expand_bins(z, b)
    theta = 0.2 * rng.normal(size=C * (dense.shape[1] + 1) + C * C * F.shape[1])
    a = W._objective(theta, dense, y, e, F, C, prm, True)
    o = W._Objective(z, y, e, F, C, prm, True, b)(theta)
    assert o[0] == pytest.approx(a[0], rel=1e-12)
    np.testing.assert_allclose(o[1], a[1], rtol=1e-10, atol=1e-14)
    w1, _ = W.fit_crf(dense, y, e, F, C, params=prm)
    w2, info = W.fit_crf(z, y, e, F, C, params=prm, bins=b)
    assert w2.node.shape == w1.node.shape and info["evaluations"] >= info["iterations"]
    # the same objective to rounding; L-BFGS carries the rounding a little further
    np.testing.assert_allclose(w2.node, w1.node, atol=1e-4)
    np.testing.assert_allclose(w2.edge, w1.edge, atol=1e-4)
