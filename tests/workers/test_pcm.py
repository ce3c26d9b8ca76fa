import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from workers.errors import ParameterError, ShapeError
from workers.pcm import PcmParams, PcmResult, _Data, _fcm, pcm, pcm_features


def _two_planes(rng, n_ground=30, n_wall=20, noise=0.01):
    """Ground patches (n = (0, 0, 1), d = 0) and wall patches on x = 5
    (n = (1, 0, 0), d = -5), slightly noisy normals and centres."""
    g_c = np.c_[rng.uniform(-3, 3, (n_ground, 2)), rng.normal(0, noise, n_ground)]
    g_n = np.array([0.0, 0.0, 1.0]) + rng.normal(0, noise, (n_ground, 3))
    w_c = np.c_[
        5 + rng.normal(0, noise, n_wall), rng.uniform(-3, 3, n_wall), rng.uniform(0, 3, n_wall)
    ]
    w_n = np.array([1.0, 0.0, 0.0]) + rng.normal(0, noise, (n_wall, 3))
    w_n[:, 2] = np.abs(w_n[:, 2])  # keep the walls' n_x > 0 under the n_z >= 0 orientation
    kind = np.r_[np.zeros(n_ground, int), np.ones(n_wall, int)]
    return np.r_[g_c, w_c], np.r_[g_n, w_n], kind


def _check(res: PcmResult, n: int) -> None:
    K = res.prototypes.shape[0]
    assert res.labels.shape == (n,) and res.labels.dtype == np.int64
    assert res.prototypes.shape == (K, 4)
    if n:
        assert set(res.labels.tolist()) == set(range(K))  # every cluster owns a patch
        sizes = np.bincount(res.labels)
        assert np.all(np.diff(sizes) <= 0)  # largest first
    assert res.memberships_max.shape == (n,)
    assert np.all((res.memberships_max >= 0) & (res.memberships_max <= 1))
    assert 1 <= K <= max(res.k_searched, 1) or n == 0


# ------------------------------------------------------------------ parameters


def test_params_round_trip():
    for p in (PcmParams(), PcmParams(m=1.5, eta=None, k=3, tol=0.1, d_scale=10.0)):
        d = p.to_dict()
        assert d["m"] == p.m and d["k"] == p.k
        assert PcmParams.from_dict(d) == p
    assert PcmParams(eta=None).estimate_eta and PcmParams(eta=0.0).estimate_eta
    assert not PcmParams().estimate_eta


@pytest.mark.parametrize(
    ("kw", "needle"),
    [
        ({"m": 1.0}, r"\[planes\] m = 1.0 is out of range; valid: a number > 1 and <= 10"),
        ({"m": 11}, r"\[planes\] m = 11 is out of range"),
        ({"m": math.nan}, r"\[planes\] m = nan"),
        ({"eta": -1.0}, r"eta = -1.0 .*valid: absent or a number >= 0 and <= 1000000000000.0"),
        ({"eta": "2"}, r"\[planes\] eta = '2'"),
        ({"max_k": 1}, r"max_k = 1 .*valid: an integer 2..1000"),
        ({"max_k": 2.5}, r"\[planes\] max_k = 2.5"),
        ({"k": 0}, r"k = 0 .*valid: absent or an integer 1..1000"),
        ({"k": 1001}, r"\[planes\] k = 1001"),
        ({"k": True}, r"\[planes\] k = True"),
        ({"tol": 1.5}, r"tol = 1.5 .*valid: a number >= 0 and <= 1"),
        ({"max_iter": 0}, r"\[planes\] max_iter = 0"),
        ({"tol_iter": -1e-9}, r"\[planes\] tol_iter"),
        ({"d_scale": 0.0}, r"d_scale = 0.0 .*valid: a number > 0 and <= 1000000000.0"),
        ({"d_scale": math.inf}, r"\[planes\] d_scale = inf"),
    ],
)
def test_params_validation(kw, needle):
    with pytest.raises(ParameterError, match=needle):
        PcmParams(**kw)


def test_params_from_dict_rejects_unknown_keys():
    with pytest.raises(ParameterError, match=r"\[planes\] unknown key\(s\) \['fuzz'\]"):
        PcmParams.from_dict({"m": 2.0, "fuzz": 1})


# ------------------------------------------------------------------ features


def test_features_by_hand():
    centre = np.array([[1.0, 2.0, 3.0], [2.0, 0.0, 1.0], [5.0, 1.0, 7.0], [0.0, 4.0, 0.0]])
    normal = np.array([[0.0, 0.0, 2.0], [1.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, -3.0, 0.0]])
    f = pcm_features(centre, normal)
    r = 1 / math.sqrt(2)
    # eq 6-17: d = -n1 x - n2 y - n3 z, with the unit normal oriented n_z >= 0, then n_y, n_x
    expected = np.array(
        [
            [0, 0, 1, -3.0],  # scaled to unit length
            [-r, 0, r, -(-r * 2 + r * 1)],  # flipped: n_z >= 0
            [1, 0, 0, -5.0],  # n_z = n_y = 0, n_x > 0: kept
            [0, 1, 0, -4.0],  # n_z = 0, n_y < 0: flipped
        ]
    )
    np.testing.assert_allclose(f, expected, atol=1e-12)
    assert f.shape == (4, 4) and f.dtype == np.float64


def test_features_of_tiny_normals_do_not_underflow():
    f = pcm_features([[1.0, 1.0, 1.0]], [[0.0, 1e-200, 1e-200]])
    np.testing.assert_allclose(f, [[0, 1 / math.sqrt(2), 1 / math.sqrt(2), -math.sqrt(2)]])


@pytest.mark.parametrize("fn", [pcm_features, pcm])
def test_bad_arrays_raise_shape_errors(fn):
    c = np.zeros((4, 3))
    n = np.tile([0.0, 0.0, 1.0], (4, 1))
    bad_c = c.copy()
    bad_c[2, 1] = np.nan
    with pytest.raises(ShapeError, match=r"centre row 2 is not finite: \[0.0, nan, 0.0\]"):
        fn(bad_c, n)
    bad_n = n.copy()
    bad_n[1, 0] = np.inf
    bad_n[3, 0] = np.nan
    with pytest.raises(ShapeError, match="normal row 1 is not finite"):
        fn(c, bad_n)
    zero = n.copy()
    zero[3] = 0.0
    with pytest.raises(ShapeError, match="normal row 3 has zero length"):
        fn(c, zero)
    with pytest.raises(ShapeError, match=r"centre must have shape \(N, 3\), got \(4, 2\)"):
        fn(np.zeros((4, 2)), n)
    with pytest.raises(ShapeError, match=r"normal must have shape \(N, 3\), got \(3,\)"):
        fn(c, np.array([0.0, 0.0, 1.0]))
    with pytest.raises(ShapeError, match="same number of rows, got 4 and 3"):
        fn(c, n[:3])
    with pytest.raises(ShapeError, match="centre must be an"):
        fn([["a", "b", "c"]], n[:1])


# ------------------------------------------------------------------ clustering


@pytest.mark.parametrize(
    "params",
    [
        PcmParams(k=2),
        PcmParams(max_k=8),
        PcmParams(k=2, eta=None),
        PcmParams(k=2, m=1.5),
        PcmParams(k=3, d_scale=10.0, eta=0.1),  # d / 10: the groups are 1.5 apart
    ],
)
def test_two_separated_groups_give_two_clusters(params):
    c, n, kind = _two_planes(np.random.default_rng(3))
    res = pcm(c, n, params, rng=1)
    _check(res, kind.size)
    assert res.prototypes.shape[0] == 2
    # the 30 ground patches are the larger cluster, 0; the 20 walls are 1
    np.testing.assert_array_equal(res.labels, kind)
    # prototypes in (n1, n2, n3, d) units, d in metres whatever d_scale
    np.testing.assert_allclose(res.prototypes[0], [0, 0, 1, 0], atol=0.05)
    np.testing.assert_allclose(res.prototypes[1], [1, 0, 0, -5], atol=0.05)
    if not params.estimate_eta:  # (the estimate is about the noise's variance: smaller)
        assert np.all(res.memberships_max > 0.9)


def test_fixed_point_of_eqs_6_5_and_6_6_and_cost_of_eq_6_4():
    # independent check of the PCM: with k = 2 on two separated groups no
    # prototypes are joined, so the result must be a fixed point of eqs 6-5, 6-6
    c, n, _ = _two_planes(np.random.default_rng(5))
    for m, eta in ((2.0, 2.0), (1.7, 0.5)):
        res = pcm(c, n, PcmParams(k=2, m=m, eta=eta, tol_iter=1e-10, max_iter=1000), rng=0)
        f = pcm_features(c, n)
        D = ((f[None, :, :] - res.prototypes[:, None, :]) ** 2).sum(axis=2)
        u = 1 / (1 + (D / eta) ** (1 / (m - 1)))
        proto = (u**m @ f) / (u**m).sum(axis=1)[:, None]
        np.testing.assert_allclose(proto, res.prototypes, atol=1e-8)
        np.testing.assert_allclose(res.memberships_max, u.max(axis=0), rtol=1e-9)
        J = (u**m * D).sum() + (eta * ((1 - u) ** m).sum(axis=1)).sum()
        np.testing.assert_allclose(res.costs, [J], rtol=1e-9)
        assert res.k_searched == 2 and res.converged


@pytest.mark.parametrize("m", [2.0, 1.5])
def test_fcm_start_is_a_fixed_point_and_eta_estimate(m):
    # the FCM that seeds the PCM (private), against its equations written out
    c, n, _ = _two_planes(np.random.default_rng(9), noise=0.05)
    f = pcm_features(c, n)
    F = f - f.mean(axis=0)
    X = _Data(F, np.ones(len(F)), PcmParams(m=m, tol_iter=1e-13))
    C = _fcm(X, F[[0, 1, len(F) - 1]], 5000)
    D = ((F[None, :, :] - C[:, None, :]) ** 2).sum(axis=2)
    inv = D ** (-1 / (m - 1))
    u = inv / inv.sum(axis=0)
    np.testing.assert_allclose((u**m @ F) / (u**m).sum(axis=1)[:, None], C, atol=1e-9)
    eta = (u**m * D).sum(axis=1) / (u**m).sum(axis=1)  # Krishnapuram & Keller
    np.testing.assert_allclose(X.fcm_eta(C), eta, rtol=1e-9)


def test_precision_with_projected_coordinates():
    # planes 5,000 km from the origin (projected coordinates): groups A and B have
    # d = -5e6 m (+- 3 mm) and normals 0.03 rad apart, C is at d = +5e6 m. Squared
    # distances expanded as |f|^2 - 2 f.c + |c|^2 would carry errors of ~1e-2,
    # more than A and B's separation (9e-4)
    rng = np.random.default_rng(17)
    a = 0.03
    nA, nB, nC = (
        np.array([0.0, 1, 0]),
        np.array([math.sin(a), math.cos(a), 0]),
        np.array([0.0, 1, 0]),
    )
    cs, ns = [], []
    for nrm, dist, size, noise in ((nA, 5e6, 12, 0.003), (nB, 5e6, 8, 0.003), (nC, -5e6, 5, 0)):
        along = np.cross(nrm, [0.0, 0.0, 1.0])
        t = rng.uniform(-20, 20, (size, 1)) * along + rng.uniform(0, 10, (size, 1)) * [0, 0, 1.0]
        cs.append((dist + rng.normal(0, noise, (size, 1))) * nrm + t)  # d +- 3 mm, C exact
        ns.append(np.tile(nrm, (size, 1)))
    c, n = np.concatenate(cs), np.concatenate(ns)
    for seed in range(3):
        res = pcm(c, n, PcmParams(k=3, eta=1e-4), rng=seed)
        np.testing.assert_array_equal(res.labels, np.repeat([0, 1, 2], [12, 8, 5]))
        np.testing.assert_allclose(res.prototypes[:, 3], [-5e6, -5e6, 5e6], rtol=1e-9)
        # (A's patches, u ~ 0.1 to B, pull B's prototype by ~4e-4 towards A)
        np.testing.assert_allclose(res.prototypes[1, :3], nB, atol=1e-3)


def test_k_search_stops_by_the_relative_cost_rule():
    c, n, kind = _two_planes(np.random.default_rng(7))
    prm = PcmParams(tol=0.3)
    res = pcm(c, n, prm, rng=2)
    _check(res, kind.size)
    assert res.converged
    assert res.k_searched >= 3
    assert res.costs.shape == (res.k_searched - 1,)  # J(2) .. J(k_searched)
    rel = np.abs(np.diff(res.costs)) / np.abs(res.costs[:-1])
    assert rel[-1] < prm.tol  # stopped at the first k where the rule holds
    assert np.all(rel[:-1] >= prm.tol)
    # the extra prototypes coincide with the two planes' and are joined
    np.testing.assert_array_equal(res.labels, kind)


def test_k_search_to_max_k_is_reported_not_converged():
    c, n, kind = _two_planes(np.random.default_rng(7))
    res = pcm(c, n, PcmParams(tol=0.0, max_k=5), rng=2)
    assert not res.converged
    assert res.k_searched == 5 and res.costs.shape == (4,)
    np.testing.assert_array_equal(res.labels, kind)


def test_k_is_capped_at_the_distinct_feature_vectors():
    # 5 patches, 3 distinct feature vectors (a plane's patches differ only along it)
    c = np.array([[0, 0, 0], [1, 1, 0], [5, 0, 1], [5, 2, 2], [0, 9, 3.0]])
    n = np.array([[0, 0, 1], [0, 0, 1], [1, 0, 0], [1, 0, 0], [0, 1, 0.0]])
    res = pcm(c, n, PcmParams(k=7), rng=0)
    _check(res, 5)
    assert res.k_searched == 3 and res.costs.shape == (1,) and res.converged
    lab = res.labels
    assert lab[0] == lab[1] and lab[2] == lab[3] and lab[4] == 2  # the singleton is last
    assert len({lab[0], lab[2], lab[4]}) == 3
    search = pcm(c, n, PcmParams(tol=0.0), rng=0)
    assert search.k_searched == 3 and not search.converged  # ran out of distinct vectors
    assert search.costs.shape == (2,)
    np.testing.assert_array_equal(np.unique(search.labels, return_counts=True)[1], [2, 2, 1])


def test_a_single_patch_is_one_cluster():
    res = pcm([[1.0, 2.0, 3.0]], [[0.0, 0.0, 1.0]], rng=0)
    _check(res, 1)
    np.testing.assert_array_equal(res.labels, [0])
    np.testing.assert_allclose(res.prototypes, [[0, 0, 1, -3.0]])
    np.testing.assert_array_equal(res.memberships_max, [1.0])
    assert res.k_searched == 1 and res.converged
    np.testing.assert_array_equal(res.costs, [0.0])


def test_two_identical_patches_are_one_cluster():
    c = [[1.0, 2.0, 3.0], [1.0, 2.0, 3.0]]
    n = [[0.0, 1.0, 1.0], [0.0, 2.0, 2.0]]  # the same normal at another length
    for prm in (PcmParams(), PcmParams(k=2)):
        res = pcm(c, n, prm, rng=0)
        np.testing.assert_array_equal(res.labels, [0, 0])
        assert res.prototypes.shape == (1, 4) and res.k_searched == 1


def test_all_patches_on_one_plane():
    rng = np.random.default_rng(11)
    # exact normals: every patch has the one feature vector (0, 0, 1, -2)
    c = np.c_[rng.uniform(-2, 2, (25, 2)), np.full(25, 2.0)]
    n = np.tile([0.0, 0.0, 1.0], (25, 1))
    res = pcm(c, n, rng=0)
    np.testing.assert_array_equal(res.labels, np.zeros(25, int))
    np.testing.assert_allclose(res.prototypes, [[0, 0, 1, -2.0]], atol=1e-12)
    # noisy normals near the origin: d spreads little against sqrt(eta), so the
    # prototypes settle on one mode and are joined into one cluster
    noisy = n + rng.normal(0, 0.01, n.shape)
    for prm in (PcmParams(k=6), PcmParams(tol=0.05, max_k=12)):
        res = pcm(c, noisy, prm, rng=0)
        assert res.k_searched >= 2  # several prototypes were fitted ...
        np.testing.assert_array_equal(res.labels, np.zeros(25, int))  # ... and joined
        assert res.prototypes.shape == (1, 4)


def test_no_patches():
    res = pcm(np.zeros((0, 3)), np.zeros((0, 3)))
    _check(res, 0)
    assert res.prototypes.shape == (0, 4) and res.costs.shape == (0,)
    assert pcm_features(np.zeros((0, 3)), np.zeros((0, 3))).shape == (0, 4)


def test_the_same_seed_gives_the_same_result():
    rng = np.random.default_rng(13)
    c = rng.uniform(-10, 10, (80, 3))
    n = rng.normal(size=(80, 3))
    prm = PcmParams(max_k=10, eta=0.5)
    a = pcm(c, n, prm, rng=42)
    b = pcm(c, n, prm, rng=np.random.default_rng(42))
    np.testing.assert_array_equal(a.labels, b.labels)
    np.testing.assert_array_equal(a.prototypes, b.prototypes)
    np.testing.assert_array_equal(a.costs, b.costs)
    assert a.k_searched == b.k_searched
    _check(a, 80)


finite = st.floats(-50, 50, allow_nan=False, allow_infinity=False)


@settings(max_examples=40, deadline=None)
@given(
    data=st.lists(st.tuples(*[finite] * 6), min_size=1, max_size=12),
    k=st.one_of(st.none(), st.integers(1, 5)),
    eta=st.sampled_from([2.0, 0.1, None]),
    seed=st.integers(0, 2**16),
)
def test_labels_always_valid(data, k, eta, seed):
    a = np.array(data, dtype=float)
    c, n = a[:, :3], a[:, 3:]
    n[np.abs(n).max(axis=1) == 0] = [0.0, 0.0, 1.0]
    res = pcm(c, n, PcmParams(k=k, eta=eta, max_k=5), rng=seed)
    _check(res, len(data))
    n_distinct = np.unique(pcm_features(c, n), axis=0).shape[0]
    assert res.k_searched <= n_distinct
