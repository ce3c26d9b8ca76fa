"""The point-level refinement in the ``mcrf`` stage (``[mcrf] refine``, workers.refine).

With the packaged model (it holds the point-level CRF, so nothing is trained
here): a job on a small synthetic block reports the refined share and seconds
per block and summed in ``report.json`` and leaves no point unlabelled; on one
block (:func:`pipeline.model.classifier.refine_block`) the labels outside the
refined super-voxels never change, and the same config gives the same labels.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pipeline.config import JobConfig
from pipeline.engine.graph import PACKAGED_MODEL
from pipeline.engine.stages import supervoxel_features
from pipeline.engine.store import TileStore
from pipeline.job import run_job
from pipeline.model.classifier import classify_block, load_model, refine_block
from pipeline.sim import SceneConfig, simulate_city_block, write_scans_las
from workers.colour import normalised_rgb
from workers.features import EigenFeatures, PointFeatureParams
from workers.refine import RefineParams, refined_points, select_supervoxels
from workers.supervoxels import SupervoxelParams, supervoxels

N_POINTS = 60_000
GRID = {"grid.divisions": 64, "grid.block": 32}  # 2 x 2 blocks with halos


def _cfg(**kw):
    base = {**GRID, "graph.progress": False, "recording.enabled": False}
    return JobConfig().replace(**{**base, **kw})


@pytest.fixture(scope="module")
def scan():
    return simulate_city_block(SceneConfig(n_points=N_POINTS, layout="random", layout_seed=22))


@pytest.fixture(scope="module")
def refined_run(scan, tmp_path_factory, dask_client):
    d = tmp_path_factory.mktemp("refine")
    scans = write_scans_las(scan, d / "in")
    assert JobConfig().mcrf.params.refinement.refine  # on by default
    rep = run_job(scans, d / "out", _cfg(), client=dask_client, log=lambda m: None)
    return rep, d / "out"


def test_the_stage_reports_the_refined_share_and_seconds_per_block(refined_run):
    rep, out = refined_run
    on_disk = json.loads((out / "report.json").read_text())
    assert on_disk["stages"]["mcrf"]["refine"] == rep["stages"]["mcrf"]["refine"]
    per_block = rep["block_stats"]
    assert len(per_block) == rep["blocks"]["run"] > 1
    for b in per_block.values():
        assert 0 <= b["refine_points"] <= b["points"]
        assert b["refine_share"] == pytest.approx(b["refine_points"] / b["points"], abs=1e-4)
        assert 0 <= b["refine_changed"] <= b["refine_points"]
        assert 0 <= b["refine_seconds"] <= b["mcrf_seconds"] <= b["seconds"]
    summed = rep["stages"]["mcrf"]["refine"]
    assert summed["points"] == sum(b["refine_points"] for b in per_block.values()) > 0
    assert summed["share"] == pytest.approx(summed["points"] / rep["points_out"], abs=1e-4)
    assert 0 < summed["share"] < 1
    assert summed["seconds"] == pytest.approx(
        sum(b["refine_seconds"] for b in per_block.values()), abs=1e-3
    )
    assert 0 < summed["share_of_mcrf_seconds"] < 1
    assert rep["metrics"]["overall_accuracy"] > 0.8


def test_every_point_still_has_a_label(refined_run):
    _, out = refined_run
    store = TileStore.open(out / "tiles.zarr", mode="r")
    n = 0
    for pb in store.iter_point_blocks(results=("label",), fields=()):
        lab = pb.results["label"]
        assert (lab >= 0).all()
        n += lab.size
    assert n == store.n_points


def test_without_refinement_nothing_is_reported(scan, tmp_path, dask_client):
    scans = write_scans_las(scan, tmp_path / "in")
    cfg = _cfg(**{"grid.divisions": 32, "grid.block": 32, "mcrf.refine": False})  # one block
    rep = run_job(scans, tmp_path / "out", cfg, client=dask_client, log=lambda m: None)
    assert "refine" not in rep["stages"]["mcrf"]
    # the blocks report the RANSAC supports' stats, none of the refinement's
    assert not any(k.startswith("refine") for v in rep["block_stats"].values() for k in v)


# ------------------------------------------------------------- one block
@pytest.fixture(scope="module")
def block(scan):
    """A 20 m x 20 m crop of the scene, its super-voxels and the mCRF's labels (unrefined)."""
    xyz = np.asarray(scan.xyz, dtype=np.float64)
    c = np.median(xyz[:, :2], axis=0)
    keep = (np.abs(xyz[:, :2] - c) < 10.0).all(axis=1)
    p, rgb = xyz[keep], np.asarray(scan.rgb)[keep]
    sv = supervoxels(p, rgb, params=SupervoxelParams(), eligible=np.ones(len(p), bool),
                     rng=np.random.default_rng(0))  # fmt: skip
    w, nrm, sal = supervoxel_features(p, sv, PointFeatureParams())
    eigen = EigenFeatures(w, nrm, sv.radius, sal)
    model = load_model(PACKAGED_MODEL)
    off = dataclasses.replace(model.params.refinement, refine=False)  # the mCRF's own labels
    model = dataclasses.replace(model, params=dataclasses.replace(model.params, refinement=off))
    nrgb = normalised_rgb(rgb)
    lab, conf, P = classify_block(model, p, sv, nrgb=nrgb, rng=np.random.default_rng(1),
                                  eigen=eigen)  # fmt: skip
    return model, p, sv, eigen, nrgb, lab, conf, P


def _with(model, **kw):
    rp = dataclasses.replace(RefineParams(refine=True), **kw)
    return dataclasses.replace(model, params=dataclasses.replace(model.params, refinement=rp))


@settings(
    max_examples=6, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    margin=st.floats(0, 1), boundary=st.booleans(), mixed=st.booleans(),
    weight=st.sampled_from([0.0, 0.5, 2.0]), ring=st.booleans(),
)  # fmt: skip
def test_property_labels_outside_the_refined_set_never_change(
    block, margin, boundary, mixed, weight, ring
):
    model, p, sv, eigen, nrgb, lab, conf, P = block
    m = _with(model, refine_margin=margin, refine_boundary=boundary, refine_mixed=mixed,
              refine_weight=weight, refine_ring=ring)  # fmt: skip
    new, nconf, stats = refine_block(m, p, sv, lab, conf, P, nrgb=nrgb, eigen=eigen)
    assert new.shape == lab.shape and nconf.shape == conf.shape
    assert (new >= 0).all() and ((nconf > 0) & (nconf <= 1)).all()
    rp = m.params.refinement
    edges = np.zeros((0, 2), np.int64)
    if boundary:
        from workers.neighbours import knn

        k = m.params.neighbours + 1
        near = knn(p, k=k, backend="pgeof").indices.reshape(-1, k)
        edges = np.c_[np.repeat(np.arange(len(p)), k), near.reshape(-1)]
    sel = select_supervoxels(P, sv.indptr, sv.members, lab, edges, rp, primary=sv.primary,
                             eigenvalues=eigen.eigenvalues)  # fmt: skip
    pts = refined_points(sel.supervoxels, sv.indptr, sv.members, len(p))
    outside = np.setdiff1d(np.arange(len(p)), pts)
    np.testing.assert_array_equal(new[outside], lab[outside])
    np.testing.assert_array_equal(nconf[outside], conf[outside])
    assert stats["refine_points"] == pts.size
    assert stats["refine_changed"] == int((new != lab).sum())
    again, _, _ = refine_block(m, p, sv, lab, conf, P, nrgb=nrgb, eigen=eigen)
    np.testing.assert_array_equal(again, new)  # same config, same labels


def test_refinement_through_classify_block_fills_the_stats(block):
    model, p, sv, eigen, nrgb, lab, _, P0 = block
    stats: dict = {}
    core = np.zeros(len(p), bool)
    core[: len(p) // 2] = True
    new, _, P = classify_block(_with(model), p, sv, nrgb=nrgb, rng=np.random.default_rng(1),
                               eigen=eigen, stats=stats, core=core)  # fmt: skip
    np.testing.assert_array_equal(P, P0)  # the super-voxel marginals are the mCRF's
    assert set(stats) == {"refine_points", "refine_changed", "refine_supervoxels",
                          "refine_seconds"}  # fmt: skip
    assert 0 < stats["refine_points"] <= core.sum()
    assert stats["refine_seconds"] > 0
    assert 0 < stats["refine_changed"] <= (new != lab).sum()  # only core points counted


def test_a_model_without_the_point_crf_is_refused_on_the_empty_block_of_the_dry_run():
    from pipeline.errors import InputError
    from workers.supervoxels import Supervoxels

    model = dataclasses.replace(load_model(PACKAGED_MODEL), point=None)
    z = np.zeros(0, np.int64)
    empty = Supervoxels(z, np.zeros(0), z, np.zeros(1, np.int64), z, z)
    with pytest.raises(InputError, match=r"retrain it .*\(\[mcrf\] refine = false\)"):
        classify_block(_with(model), np.zeros((0, 3)), empty, nrgb=np.zeros((0, 3)),
                       rng=np.random.default_rng(0), where="block 0")  # fmt: skip
    lab, _, _ = classify_block(
        _with(model, refine=False), np.zeros((0, 3)), empty, nrgb=np.zeros((0, 3)),
        rng=np.random.default_rng(0),
    )  # fmt: skip
    assert lab.shape == (0,)
