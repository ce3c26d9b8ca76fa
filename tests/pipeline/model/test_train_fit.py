"""The training's sub-model fits on the cluster (issue 18.5): the same weights as the
sequential fit, the costliest fit first, a progress bar that can be turned off."""

from __future__ import annotations

import dataclasses
import io

import numpy as np
import pytest

import workers.mcrf as M
from pipeline.model.train import cluster_fit
from workers.crf import CRFParams
from workers.mcrf_inputs import block_inputs, point_training_arrays, training_arrays
from workers.supervoxels import supervoxels


def _graphs(seed: int = 0) -> tuple[list, list, list]:
    """A ground plane (class 0), a wall (class 1) and a box (class 2): one block's
    training graphs, as the ``mcrf_train`` stage gives them."""
    rng = np.random.default_rng(seed)
    n = 1500
    g = np.c_[rng.uniform(0, 10, (n, 2)), rng.normal(0, 0.01, n)]
    w = np.c_[np.full(n, 10.0) + rng.normal(0, 0.01, n), rng.uniform(0, 10, n),
              rng.uniform(0.2, 6, n)]  # fmt: skip
    b = rng.uniform(2, 4, (n, 3)) + [0, 0, 0.5]
    xyz = np.r_[g, w, b]
    y = np.repeat(np.arange(3), n)
    sv = supervoxels(xyz, rng=0)
    prm = _params()
    bi = block_inputs(xyz, sv, nrgb=None, params=prm, rng=np.random.default_rng(0))
    t = training_arrays(bi, sv, y, 3)
    t.update(point_training_arrays(xyz, sv, y, nrgb=None, params=prm))
    return tuple(  # type: ignore[return-value]
        [(t[f"crf_{k}_x"], t[f"crf_{k}_y"], t[f"crf_{k}_edges"])]
        for k in ("region", "point", "pt")
    )


def _params() -> M.MCRFParams:
    return M.MCRFParams(scales=(10,), spin_scales=(), crf=CRFParams(training="bp", max_iter=15))


def _same(a: M.SubModel, b: M.SubModel) -> None:
    np.testing.assert_array_equal(a.weights.node, b.weights.node)
    np.testing.assert_array_equal(a.weights.edge, b.weights.edge)
    for x, y in ((a.mean, b.mean), (a.std, b.std), (a.bins, b.bins)):
        np.testing.assert_array_equal(x, y)


@pytest.fixture(scope="module")
def graphs():
    return _graphs()


def test_the_cluster_fit_gives_the_sequential_weights(graphs, dask_client):
    region, points, pt = graphs
    prm = _params()
    seq, c1 = M.fit_mcrf(region, points, 3, prm, point_graph=pt)
    out = io.StringIO()
    par, c2 = M.fit_mcrf(
        region, points, 3, prm, point_graph=pt, fit=cluster_fit(dask_client, stream=out)
    )
    for name in ("regional", "regional_lr", "local", "point"):
        _same(getattr(seq, name), getattr(par, name))
    assert {k: v for k, v in c1.items() if k != "class_counts"} == {
        k: v for k, v in c2.items() if k != "class_counts"
    }
    np.testing.assert_array_equal(c1["class_counts"], c2["class_counts"])
    text = out.getvalue()
    assert "fit [" in text and "4/4" in text
    for name in ("regional", "regional_lr", "local", "point"):
        assert name in text


def test_the_progress_bar_can_be_turned_off(graphs, dask_client):
    region, points, pt = graphs
    out = io.StringIO()
    M.fit_mcrf(
        region, points, 3, _params(), point_graph=pt,
        fit=cluster_fit(dask_client, progress=False, stream=out),
    )  # fmt: skip
    assert out.getvalue() == ""


def test_a_failed_fit_raises_its_error(graphs, dask_client):
    region, points, _ = graphs
    bad = [(region[0][0], np.full(region[0][1].shape, 7, np.int16), region[0][2])]
    with pytest.raises(Exception, match="labels must lie in 0..2"):
        M.fit_mcrf(bad, points, 3, _params(), fit=cluster_fit(dask_client, progress=False))


def test_fit_tasks_put_the_costliest_first_and_skip_empty_sets(graphs):
    region, points, pt = graphs
    sets = M.training_sets(region, points, pt)
    order = [t.name for t in M.fit_tasks(sets, _params())]
    assert sorted(order) == ["local", "point", "regional", "regional_lr"]
    assert order[-1] == "regional_lr"  # no BP: the cheapest
    empty = {**sets, "local": (sets["local"][0][:0], sets["local"][1][:0], sets["local"][2][:0])}
    del empty["point"]
    assert [t.name for t in M.fit_tasks(empty)] == ["regional", "regional_lr"]
    models, counts = M.fit_mcrf(region, [(np.zeros((0, sets["region"][0].shape[1])),
                                          np.zeros(0, np.int64), np.zeros((0, 2), np.int64))],
                                3, _params())  # fmt: skip
    assert models.local is models.regional and models.point is None
    assert counts["local_nodes"] == 0 and counts["point_crf_nodes"] == 0


def test_subsampling_keeps_whole_stars_and_every_class():
    # 300 stars of 5 nodes (a centre and 4 leaves); class 3 only on one star's leaf
    rng = np.random.default_rng(0)
    n_star, m = 300, 5
    centre = np.repeat(np.arange(n_star) * m, m - 1)
    leaf = (np.arange(n_star)[:, None] * m + np.arange(1, m)).reshape(-1)
    e = np.c_[centre, leaf]
    y = np.repeat(rng.choice(3, n_star, p=[0.7, 0.25, 0.05]), m)
    y[7 * m + 2] = 3
    x = np.c_[np.arange(n_star * m, dtype=float), y]
    xs, ys, es = M.subsample_stars((x, y, e), 300, np.random.default_rng(1))
    assert set(ys) == {0, 1, 2, 3}
    assert 250 <= ys.size <= 400 and ys.size % m == 0  # whole stars only
    np.testing.assert_array_equal(ys, xs[:, 1])  # rows stay together
    assert es.shape[0] == ys.size // m * (m - 1) and es.max() < ys.size
    # an edge joins the same nodes as before: a centre and a leaf of one star
    orig = xs[:, 0].astype(int)
    assert (
        (orig[es[:, 1]] - orig[es[:, 0]] >= 1) & (orig[es[:, 1]] // m == orig[es[:, 0]] // m)
    ).all()
    # the class shares of the centres stay within a star of the full set's
    full = np.bincount(y[::m], minlength=3)[:3] / n_star
    kept = np.bincount(ys[::m], minlength=4)[:3] / (ys.size // m)
    assert np.abs(full - kept).max() < 0.03
    same = M.subsample_stars((x, y, e), 300, np.random.default_rng(1))
    np.testing.assert_array_equal(same[0], xs)
    assert M.subsample_stars((x, y, e), 0, np.random.default_rng(1))[0] is x


def test_train_ratio_subsamples_the_local_and_point_sets_only(graphs):
    region, points, pt = graphs
    full = M.training_sets(region, points, pt)
    assert full["local"][0].shape[0] > 4 * full["region"][0].shape[0]
    sub = M.training_sets(region, points, pt, train_ratio=2.0, seed=3)
    assert sub["region"][0].shape == full["region"][0].shape
    for k in ("local", "point"):
        assert sub[k][0].shape[0] < 0.7 * full[k][0].shape[0]
        assert set(np.unique(sub[k][1])) == set(np.unique(full[k][1]))
    prm = dataclasses.replace(_params(), train_ratio=2.0)
    _, counts = M.fit_mcrf(region, points, 3, prm, point_graph=pt, seed=3)
    assert counts["local_nodes"] < full["local"][0].shape[0]
    assert counts["supervoxels"] == full["region"][0].shape[0]
