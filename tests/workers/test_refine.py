"""The point-level refinement of the mCRF (workers.refine): selection and the CRF with priors."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from workers.crf import CRFParams, CRFWeights
from workers.errors import ShapeError
from workers.mcrf import MCRFParams, SubModel
from workers.refine import (
    RefineParams,
    margins,
    point_posteriors,
    refine_marginals,
    refined_points,
    select_supervoxels,
)

CRF = CRFParams(bp_iterations=15)


def _model(strength: float = 5.0, attract: float = 1.0) -> SubModel:
    """A 2-class point CRF on one feature: class 1 for x > 0, class 0 for x < 0; equal
    labels along an edge are favoured by ``attract``."""
    node = np.array([[-strength, 0.0], [strength, 0.0]])
    edge = np.zeros((2, 2, 2))
    edge[0, 0, 0] = edge[1, 1, 0] = attract
    return SubModel(CRFWeights(node, edge), np.zeros(1), np.ones(1), np.zeros((1, 0)))


def _csr(groups: list[list[int]]) -> tuple[np.ndarray, np.ndarray]:
    ip = np.r_[0, np.cumsum([len(g) for g in groups])].astype(np.int64)
    mb = np.concatenate([np.asarray(g, np.int64) for g in groups]) if groups else np.zeros(0)
    return ip, mb.astype(np.int64)


def test_margins():
    P = np.array([[0.5, 0.3, 0.2], [0.9, 0.05, 0.05], [1 / 3, 1 / 3, 1 / 3]])
    assert np.allclose(margins(P), [0.2, 0.85, 0.0])
    assert margins(np.zeros((0, 3))).shape == (0,)
    assert np.allclose(margins(np.ones((2, 1))), 1.0)
    with pytest.raises(ShapeError):
        margins(np.zeros(3))


def test_a_wrong_low_margin_supervoxel_is_corrected_and_a_confident_one_untouched():
    # super-voxel 0: points 0..3 with x > 0 (class 1) but labelled 0 with a low margin;
    # super-voxel 1: points 4..7 with x < 0, confidently class 0 (right)
    x = np.array([[1.0], [1.2], [0.8], [1.1], [-1.0], [-1.1], [-0.9], [-1.2]])
    ip, mb = _csr([[0, 1, 2, 3], [4, 5, 6, 7]])
    P = np.array([[0.55, 0.45], [0.95, 0.05]])
    lab = np.zeros(8, np.int64)
    prm = RefineParams(refine=True, refine_margin=0.3, refine_boundary=False)
    sel = select_supervoxels(P, ip, mb, lab, np.zeros((0, 2)), prm, primary=np.repeat([0, 1], 4))
    assert sel.supervoxels.tolist() == [True, False]
    assert sel.counts["margin"] == 1 and sel.counts["selected"] == 1
    pts = refined_points(sel.supervoxels, ip, mb, 8)
    assert pts.tolist() == [0, 1, 2, 3]
    edges = np.array([[0, 1], [1, 2], [2, 3]])
    prior = point_posteriors(P, ip, mb, pts)
    M = refine_marginals(_model(), x[pts], edges, prior, prm, CRF)
    assert (M.argmax(axis=1) == 1).all()  # corrected
    assert np.allclose(M.sum(axis=1), 1.0)


def test_a_heavy_prior_keeps_the_supervoxel_label():
    x = np.array([[1.0], [1.0]])
    prior = np.array([[0.55, 0.45], [0.55, 0.45]])
    prm = RefineParams(refine=True, refine_weight=100.0)
    M = refine_marginals(_model(strength=1.0), x, np.array([[0, 1]]), prior, prm, CRF)
    assert (M.argmax(axis=1) == 0).all()
    free = refine_marginals(
        _model(strength=1.0), x, np.array([[0, 1]]), prior,
        dataclasses.replace(prm, refine_weight=0.0), CRF,
    )  # fmt: skip
    assert (free.argmax(axis=1) == 1).all()  # w = 0: the point CRF alone


def test_fixed_boundary_nodes_are_clamped_and_pull_their_neighbours():
    # a node with no evidence of its own (x = 0), next to two fixed class-1 nodes
    x = np.array([[0.0], [0.0], [0.0]])
    prior = np.full((3, 2), 0.5)
    prm = RefineParams(refine=True)
    M = refine_marginals(
        _model(attract=3.0), x, np.array([[0, 1], [0, 2]]), prior, prm, CRF,
        fixed=np.array([-1, 1, 1]),
    )  # fmt: skip
    assert M[0].argmax() == 1 and M[0, 1] > 0.9
    assert np.allclose(M[1:, 1], 1.0)


def test_selection_criteria_counts():
    # 4 super-voxels of 2 points each; labels (argmax) 0, 0, 1, 1
    P = np.array([[0.9, 0.1], [0.6, 0.4], [0.05, 0.95], [0.1, 0.9]])
    ip, mb = _csr([[0, 1], [2, 3], [4, 5], [6, 7]])
    primary = np.repeat(np.arange(4), 2)
    lab = np.array([0, 0, 0, 0, 1, 1, 1, 0])  # point 7 takes another label (mixed votes)
    edges = np.array([[0, 1], [3, 4], [6, 7]])  # sv 1 -- sv 2 cross a class boundary
    eig = np.array([[1.0, 0.5, 0.1], [1.0, 0.9, 0.1], [1.0, 0.01, 0.0], [1.0, 1.0, 1.0]])
    prm = RefineParams(refine=True, refine_margin=0.3, refine_boundary=True, refine_linear=0.9)
    sel = select_supervoxels(P, ip, mb, lab, edges, prm, primary=primary, eigenvalues=eig)
    assert sel.counts == {"margin": 1, "boundary": 2, "mixed": 1, "linear": 1, "selected": 3}
    assert sel.supervoxels.tolist() == [False, True, True, True]
    off = RefineParams(refine=True, refine_margin=0, refine_boundary=False, refine_mixed=False)
    none = select_supervoxels(P, ip, mb, lab, edges, off, primary=primary, eigenvalues=eig)
    assert not none.supervoxels.any() and none.counts["selected"] == 0
    assert refined_points(sel.supervoxels, ip, mb, 8).tolist() == [2, 3, 4, 5, 6, 7]


def test_empty_inputs():
    prm = RefineParams(refine=True)
    sel = select_supervoxels(
        np.zeros((0, 3)), np.zeros(1, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64),
        np.zeros((0, 2), np.int64), prm, primary=np.zeros(0, np.int64),
    )  # fmt: skip
    assert sel.supervoxels.shape == (0,) and sel.counts["selected"] == 0
    assert refined_points(np.zeros(0, bool), np.zeros(1), np.zeros(0), 5).shape == (0,)
    assert point_posteriors(np.zeros((0, 2)), np.zeros(1), np.zeros(0), np.zeros(0)).shape == (
        0,
        2,
    )
    M = refine_marginals(_model(), np.zeros((0, 1)), np.zeros((0, 2)), np.zeros((0, 2)), prm, CRF)
    assert M.shape == (0, 2)


def test_point_posteriors_are_the_eq_5_12_product():
    P = np.array([[0.8, 0.2], [0.2, 0.8], [0.5, 0.5]])
    ip, mb = _csr([[0, 1], [1, 2], [2]])
    q = point_posteriors(P, ip, mb, np.array([0, 1, 2, 3]))
    assert np.allclose(q[0], [0.8, 0.2])
    assert np.allclose(q[1], [0.5, 0.5])  # 0.8 x 0.2 against 0.2 x 0.8
    assert np.allclose(q[2], [0.2, 0.8])
    assert np.allclose(q[3], [0.5, 0.5])  # in no super-voxel: uniform


def test_shape_errors():
    prm = RefineParams(refine=True)
    with pytest.raises(ShapeError, match="prior"):
        refine_marginals(_model(), np.zeros((2, 1)), np.zeros((0, 2)), np.zeros((3, 2)), prm, CRF)
    with pytest.raises(ShapeError, match="fixed"):
        refine_marginals(
            _model(), np.zeros((2, 1)), np.zeros((0, 2)), np.full((2, 2), 0.5), prm, CRF,
            fixed=np.zeros(3, np.int64),
        )  # fmt: skip
    with pytest.raises(ShapeError, match="indptr"):
        select_supervoxels(
            np.full((2, 2), 0.5), np.zeros(2, np.int64), np.zeros(0, np.int64),
            np.zeros(3, np.int64), np.zeros((0, 2), np.int64), prm, primary=np.zeros(3, np.int64),
        )  # fmt: skip


def test_params_round_trip_and_are_inference_keys_of_the_mcrf():
    prm = RefineParams(refine=True, refine_margin=0.2, refine_weight=2.0, refine_ring=True)
    assert RefineParams.from_dict(prm.to_dict()) == prm
    m = MCRFParams(refinement=prm)
    assert MCRFParams.from_dict(m.to_dict()) == m
    assert all(d.inference for d in RefineParams.declarations())
    old = m.to_dict()
    del old["refinement"]  # a model file written before the refinement existed
    assert MCRFParams.from_dict(old).refinement == RefineParams()


@st.composite
def _blocks(draw):
    m = draw(st.integers(0, 6))
    n = draw(st.integers(1, 30))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    P = rng.dirichlet(np.ones(3), size=m)
    sizes = rng.integers(1, 6, size=m)
    groups = [sorted(rng.choice(n, size=min(int(s), n), replace=False).tolist()) for s in sizes]
    ip, mb = _csr(groups) if m else (np.zeros(1, np.int64), np.zeros(0, np.int64))
    primary = np.full(n, -1, np.int64)
    for s, g in enumerate(groups):
        primary[np.asarray(g)[primary[g] < 0]] = s
    lab = np.where(primary >= 0, P.argmax(axis=1)[np.maximum(primary, 0)] if m else -1, -1)
    edges = rng.integers(0, n, size=(draw(st.integers(0, 40)), 2))
    prm = RefineParams(
        refine=True, refine_margin=draw(st.floats(0, 1)), refine_boundary=draw(st.booleans()),
        refine_mixed=draw(st.booleans()),
    )  # fmt: skip
    return P, ip, mb, primary, lab.astype(np.int64), edges, prm, n, rng


@settings(max_examples=60, deadline=None)
@given(_blocks())
def test_property_selection_and_refinement(block):
    P, ip, mb, primary, lab, edges, prm, n, rng = block
    sel = select_supervoxels(P, ip, mb, lab, edges, prm, primary=primary)
    assert sel.supervoxels.shape == (P.shape[0],)
    assert sel.counts["selected"] == int(sel.supervoxels.sum())
    # a lower margin threshold never selects more
    lower = select_supervoxels(
        P, ip, mb, lab, edges, dataclasses.replace(prm, refine_margin=prm.refine_margin / 2),
        primary=primary,
    )  # fmt: skip
    assert not (lower.supervoxels & ~sel.supervoxels).any()
    pts = refined_points(sel.supervoxels, ip, mb, n)
    owner = np.repeat(np.arange(P.shape[0]), np.diff(ip))
    assert set(pts.tolist()) == set(mb[sel.supervoxels[owner]].tolist())
    # outside the refined points nothing changes; inside, the labels are the marginals'
    x = rng.normal(size=(pts.size, 1))
    e = rng.integers(0, max(pts.size, 1), size=(3 * pts.size, 2)) if pts.size else np.zeros((0, 2))
    e = e[e[:, 0] != e[:, 1]]
    prior = point_posteriors(np.c_[P[:, :2], np.zeros(P.shape[0])] + 1e-3, ip, mb, pts)[:, :2]
    prior = prior / prior.sum(axis=1, keepdims=True) if pts.size else prior
    M = refine_marginals(_model(), x, e, prior, prm, CRF)
    M2 = refine_marginals(_model(), x, e, prior, prm, CRF)
    assert np.array_equal(M, M2)  # deterministic
    assert M.shape == (pts.size, 2) and np.allclose(M.sum(axis=1), 1.0)
    new = lab.copy()
    new[pts] = M.argmax(axis=1)
    outside = np.setdiff1d(np.arange(n), pts)
    assert np.array_equal(new[outside], lab[outside])
