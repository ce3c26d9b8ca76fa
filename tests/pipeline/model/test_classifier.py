"""The classifier through the tiled service (thesis ch. 5, the multi-scale CRF; issue 5).

A model is trained once on a small synthetic block (drawn scene 11, its own
random layout and sensor, ``pipeline.sim.draw_scene``) with ``train`` on the
session cluster and run on another block (drawn scene 12: another layout, so
the score is not memorisation; the nearest-label copy from 11 to 12 is printed
and bounded far below the model): the scores land in
``report.json`` and ``confusion.png``, the labels in ``points.laz``; the
baselines come from the same file; model files are checked on load; colour
models refuse inputs without RGB; training refuses inputs it cannot learn
from; the command line trains and runs; runs are deterministic; and on the
real Oakland blocks the pipeline trains and scores with the ``oakland5`` map.
"""

from __future__ import annotations

import json

import cv2
import laspy
import numpy as np
import pytest
from conftest import OAKLAND, need, write_las

from pipeline.cli import main
from pipeline.config import JobConfig
from pipeline.engine.graph import PACKAGED_MODEL, PACKAGED_MODEL_GEOMETRY, model_path
from pipeline.engine.store import TileStore
from pipeline.errors import InputError
from pipeline.job import run_job
from pipeline.model.classifier import MODEL_VERSION, load_model, save_model
from pipeline.model.classmaps import load_class_map
from pipeline.model.train import train
from pipeline.sim import draw_scene, simulate_city_block, write_scans_las

THESIS = load_class_map("thesis")
THESIS_CODES = {5, 64, 6, 11, 2}
UNCLASSIFIED = 1
N_POINTS = 60_000
# 64 x 64 divisions in 2 x 2 blocks: the blocks and their halos are exercised
GRID = {"grid.divisions": 64, "grid.block": 32}


def _cfg(**kw):
    base = {**GRID, "graph.progress": False, "recording.enabled": False}
    base.update(kw)
    return JobConfig().replace(**base)


def _quiet(_msg: str) -> None:
    pass


def _without_rgb(scans, path):
    """All scans in one LAS without RGB (point format 6), classification kept."""
    xyz, cls = [], []
    for p in scans:
        las = laspy.read(p)
        xyz.append(np.c_[las.x, las.y, las.z])
        cls.append(np.asarray(las.classification))
    return write_las(path, np.concatenate(xyz), classification=np.concatenate(cls), point_format=6)


def _n_points(scans) -> int:
    n = 0
    for p in scans:
        with laspy.open(p) as f:
            n += f.header.point_count
    return n


def _scores(rep) -> str:
    m = rep["metrics"]
    return f"OA {m['overall_accuracy']:.4f} mIoU {m['miou']:.4f}"


TRAIN_SCENE, TEST_SCENE = 11, 12  # draw_scene seeds: two layouts, two sensors


def _draw(seed: int):
    return simulate_city_block(draw_scene(seed, n_points=N_POINTS, stations=4))


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    """Drawn scenes 11 (training) and 12 (test) as LAS scans; 12 also without RGB."""
    d = tmp_path_factory.mktemp("scenes")
    a, b = _draw(TRAIN_SCENE), _draw(TEST_SCENE)
    s1 = write_scans_las(a, d / "s1")
    s2 = write_scans_las(b, d / "s2")
    # the sanity baseline: the label of the nearest training point
    from scipy.spatial import cKDTree

    _, i = cKDTree(a.xyz).query(b.xyz, k=1)
    nn_oa = float(np.mean(a.classification[i] == b.classification))
    print(f"\nnearest-label copy {TRAIN_SCENE} -> {TEST_SCENE}: OA {nn_oa:.4f}")
    return {
        "train": s1,
        "test": s2,
        "test_no_rgb": [_without_rgb(s2, d / "s2_no_rgb.las")],
        "nn_copy_oa": nn_oa,
    }


@pytest.fixture(scope="module")
def colour_model(scenes, tmp_path_factory, dask_client):
    """A colour model trained on scene 11 (``[mcrf] colour = true``)."""
    d = tmp_path_factory.mktemp("model")
    path = d / "colour.npz"
    model = train(
        scenes["train"],
        path,
        _cfg(**{"mcrf.colour": True}),
        work_dir=d / "work",
        log=_quiet,
        client=dask_client,
    )
    return path, model


@pytest.fixture(scope="module")
def colour_run(scenes, colour_model, tmp_path_factory, dask_client):
    """The colour model on scene 12 (the file's own model: mcrf)."""
    out = tmp_path_factory.mktemp("run_mcrf")
    cfg = _cfg(**{"mcrf.model_file": str(colour_model[0])})
    rep = run_job(scenes["test"], out, cfg, client=dask_client, log=_quiet)
    print(f"\nsynthetic colour mcrf: {_scores(rep)}")
    return rep, out


# ------------------------------------------------------------- train -> run
def test_trained_model_records_what_it_learnt(colour_model, scenes):
    path, model = colour_model
    assert path.is_file()
    assert model.colour and {"nr", "ng", "nb"} <= set(model.region_names)
    assert model.class_map == THESIS
    counts = model.info["class_counts"]
    assert list(counts) == list(THESIS.classes)
    assert all(v > 0 for v in counts.values()), counts  # every class was seen
    assert sum(counts.values()) == model.info["supervoxels"]
    assert model.info["local_nodes"] > model.info["supervoxels"]
    assert model.info["points"] == _n_points(scenes["train"])
    assert model.config["mcrf"]["colour"] is True and model.config["grid"]["divisions"] == 64


def test_run_scores_the_trained_model(colour_run, scenes):
    rep, out = colour_run
    assert rep["state"] == "done" and rep["blocks"]["run"] == 4 and rep["blocks"]["failed"] == 0
    m = rep["metrics"]
    assert m["model"] == "mcrf" and m["class_map"] == "thesis"
    assert m["classes"] == list(THESIS.classes) and m["codes"] == list(THESIS.codes)
    # trained on scene 11, scored on scene 12 (another layout and sensor): measured OA
    # 0.967, mIoU 0.855, against 0.583 for the nearest-label copy
    assert m["overall_accuracy"] >= 0.93, m
    assert m["miou"] >= 0.75, m
    assert m["overall_accuracy"] >= scenes["nn_copy_oa"] + 0.3, (m, scenes["nn_copy_oa"])
    assert set(m["per_class"]) == set(THESIS.classes)
    for name, pc in m["per_class"].items():
        assert pc["support"] > 0, name
        assert 0.0 <= pc["iou"] <= 1.0, name
    for name in ("man-made", "pathway"):  # the large classes are easy
        assert m["per_class"][name]["iou"] >= 0.85, (name, m["per_class"][name])
    conf = np.asarray(m["confusion"])
    assert conf.shape == (5, 5)
    assert conf.sum() == m["points_evaluated"] == m["points"] - m["points_ignored"]
    assert m["points"] == _n_points(scenes["test"])
    assert np.trace(conf) / conf.sum() == pytest.approx(m["overall_accuracy"])
    np.testing.assert_array_equal(
        conf.sum(axis=1), [m["per_class"][c]["support"] for c in THESIS.classes]
    )
    # the figure
    assert rep["outputs"]["confusion"] == "confusion.png"
    img = cv2.imread(str(out / "confusion.png"))
    assert img is not None and img.ndim == 3 and img.shape[2] == 3 and min(img.shape[:2]) > 100
    # the report on disk is the returned one
    on_disk = json.loads((out / "report.json").read_text())
    assert on_disk["metrics"]["confusion"] == m["confusion"]


def test_points_laz_carries_label_confidence_classification(colour_run, scenes):
    rep, out = colour_run
    las = laspy.read(out / "points.laz")
    n = _n_points(scenes["test"])
    assert len(las.points) == n == rep["points_out"] == rep["points_in"]  # every point present
    lab = np.asarray(las["label"])
    conf = np.asarray(las["confidence"])
    cls = np.asarray(las.classification)
    assert lab.dtype == np.int16 and lab.min() >= -1 and lab.max() <= 4
    assert conf.dtype == np.float32 and (conf >= 0).all() and (conf <= 1 + 1e-6).all()
    assert set(np.unique(cls).tolist()) <= THESIS_CODES | {UNCLASSIFIED}
    # the classification is the class map's code of the label
    codes = np.asarray(THESIS.codes)
    np.testing.assert_array_equal(cls, np.where(lab >= 0, codes[np.maximum(lab, 0)], UNCLASSIFIED))
    # and the report's confusion is that of the written labels against the kept truth
    truth = THESIS.index_of(np.asarray(las["truth"]).astype(np.int64))
    ok = (truth >= 0) & (lab >= 0)
    conf_mat = np.zeros((5, 5), np.int64)
    np.add.at(conf_mat, (truth[ok], lab[ok]), 1)
    np.testing.assert_array_equal(conf_mat, rep["metrics"]["confusion"])


@pytest.mark.parametrize("kind", ["lr", "local", "regional", "point"])
def test_baselines_run_from_the_same_model_file(
    kind, colour_model, colour_run, scenes, tmp_path, dask_client
):
    cfg = _cfg(**{"mcrf.model_file": str(colour_model[0]), "mcrf.model": kind})
    rep = run_job(scenes["test"], tmp_path, cfg, client=dask_client, log=_quiet)
    print(f"\nsynthetic colour {kind}: {_scores(rep)}")
    m = rep["metrics"]
    assert m["model"] == kind
    # measured (scene 11 -> 12): lr 0.963, local 0.965, regional 0.962, point 0.986
    assert m["overall_accuracy"] >= 0.92, m
    assert m["overall_accuracy"] >= scenes["nn_copy_oa"] + 0.3, m
    assert np.asarray(m["confusion"]).sum() == m["points_evaluated"] > 0
    lab = np.asarray(laspy.read(tmp_path / "points.laz")["label"])
    mcrf = np.asarray(laspy.read(colour_run[1] / "points.laz")["label"])
    assert lab.shape == mcrf.shape and lab.min() >= 0
    if kind == "lr":  # node potentials alone: some super-voxels change (measured 987 points)
        assert (lab != mcrf).sum() > 100


def test_same_model_config_and_seed_give_identical_labels(
    colour_run, colour_model, scenes, tmp_path, dask_client
):
    cfg = _cfg(**{"mcrf.model_file": str(colour_model[0])})
    rep = run_job(scenes["test"], tmp_path, cfg, client=dask_client, log=_quiet)
    assert rep["blocks"]["run"] == 4 and rep["blocks"]["resumed"] == 0  # a fresh run
    a = laspy.read(colour_run[1] / "points.laz")
    b = laspy.read(tmp_path / "points.laz")
    for dim in ("label", "confidence", "classification"):
        np.testing.assert_array_equal(np.asarray(a[dim]), np.asarray(b[dim]), err_msg=dim)
    assert rep["metrics"] == colour_run[0]["metrics"]


# --------------------------------------------------------------- model files
def test_model_file_round_trip_without_pickle(colour_model, tmp_path):
    path, model = colour_model
    with np.load(path, allow_pickle=False) as z:  # no pickle needed to read any array
        arrays = {k: z[k] for k in z.files}
    assert all(a.dtype != object for a in arrays.values())
    meta = json.loads(str(arrays["meta"]))
    assert meta["format"] == "urbanmodel-classifier" and meta["version"] == MODEL_VERSION
    copy = save_model(tmp_path / "sub" / "copy.npz", load_model(path))
    for m2 in (load_model(path), load_model(copy)):
        assert m2.class_map == model.class_map
        assert m2.params == model.params
        assert m2.colour == model.colour
        assert m2.region_names == model.region_names and m2.point_names == model.point_names
        assert m2.info == model.info and m2.config == json.loads(json.dumps(model.config))
        for name in ("regional", "regional_lr", "local", "point"):
            a, b = getattr(model, name), getattr(m2, name)
            np.testing.assert_array_equal(a.weights.node, b.weights.node, err_msg=name)
            np.testing.assert_array_equal(a.weights.edge, b.weights.edge, err_msg=name)
            np.testing.assert_array_equal(a.mean, b.mean, err_msg=name)
            np.testing.assert_array_equal(a.std, b.std, err_msg=name)
            assert a.bounds is not None and b.bounds is not None, name
            for u, v in zip(a.bounds, b.bounds, strict=True):
                np.testing.assert_array_equal(u, v, err_msg=name)
    # the logistic regression has no edge weights; the CRFs do
    assert model.regional_lr.weights.edge.shape[2] == 0
    assert model.regional.weights.edge.shape[2] > 0 and model.local.weights.edge.shape[2] > 0
    assert model.point is not None and model.point.weights.edge.shape[2] > 0
    assert model.info["point_crf_nodes"] > model.info["supervoxels"]
    assert not list(tmp_path.glob("**/*.part.npz"))  # the write is atomic


def test_a_model_without_the_point_crf_says_to_retrain(colour_model, scenes, tmp_path):
    from dataclasses import replace

    from pipeline.model.classifier import classify_block

    _, model = colour_model
    old = save_model(tmp_path / "old.npz", replace(model, point=None))
    m = load_model(old)
    assert m.point is None
    with pytest.raises(InputError, match="retrain it"):
        classify_block(
            m.with_model("point"), np.zeros((3, 3)), None, nrgb=None,  # type: ignore[arg-type]
            rng=np.random.default_rng(0), where="block 7",
        )  # fmt: skip


def test_a_model_without_feature_bounds_loads_and_does_not_clip(colour_model, tmp_path):
    from dataclasses import replace

    from workers.mcrf import submodel_marginals as _marginals

    _, model = colour_model
    old = load_model(
        save_model(
            tmp_path / "old.npz",
            replace(model, regional_lr=replace(model.regional_lr, bounds=None)),
        )
    )
    assert old.regional_lr.bounds is None and old.regional.bounds is not None
    sm = model.regional_lr
    assert sm.bounds is not None
    # a node far outside the training range: clipped, it scores as the range's edge
    x = np.vstack([sm.bounds[1] + 100.0 * sm.std, sm.bounds[1]])
    crf = model.params.crf
    none = np.zeros((0, 2), np.int64)
    p = _marginals(sm, x, none, crf)
    np.testing.assert_allclose(p[0], p[1])
    q = _marginals(old.regional_lr, x, none, crf)
    assert not np.allclose(q[0], q[1])
    np.testing.assert_allclose(q[1], p[1])


def _bad_files(tmp_path, good):
    with np.load(good, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays["meta"]))
    out = {}
    p = tmp_path / "truncated.npz"
    data = good.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    out[p] = "not a urbanmodel model file"
    p = tmp_path / "garbage.npz"
    p.write_bytes(b"this is not a zip file at all\n" * 10)
    out[p] = "not a urbanmodel model file"
    p = tmp_path / "foreign.npz"
    np.savez(p, x=np.arange(3))
    out[p] = "not a urbanmodel model file"
    p = tmp_path / "other_format.npz"
    np.savez(p, meta=np.array(json.dumps({"format": "something-else", "version": 1})))
    out[p] = "format 'something-else'"
    p = tmp_path / "pickled.npz"
    np.savez(p, meta=np.array([{"format": "urbanmodel-classifier"}], dtype=object))
    out[p] = "not a urbanmodel model file"
    p = tmp_path / "future.npz"
    np.savez(p, **{**arrays, "meta": np.array(json.dumps({**meta, "version": MODEL_VERSION + 1}))})
    out[p] = f"model version {MODEL_VERSION + 1}"
    out[tmp_path / "missing.npz"] = "no such model file"
    return out


def test_bad_model_files_are_input_errors_naming_the_file(colour_model, tmp_path):
    for p, msg in _bad_files(tmp_path, colour_model[0]).items():
        with pytest.raises(InputError) as ei:
            load_model(p)
        assert p.name in str(ei.value), (p, ei.value)
        assert msg in str(ei.value), (p, ei.value)


# ---------------------------------------------------------------- colour
def test_colour_model_on_inputs_without_rgb_fails_before_any_block(
    colour_model, scenes, tmp_path, dask_client
):
    cfg = _cfg(**{"mcrf.model_file": str(colour_model[0])})
    with pytest.raises(InputError, match="The inputs have no RGB") as ei:
        run_job(scenes["test_no_rgb"], tmp_path, cfg, client=dask_client, log=_quiet)
    # the preflight names the model file and the missing colour features, before the ingest
    assert "missing ['nb', 'ng', 'nr']" in str(ei.value) and str(colour_model[0]) in str(ei.value)
    assert not (tmp_path / "tiles.zarr").exists()  # no ingest, so no block ran
    assert not (tmp_path / "report.json").exists() and not (tmp_path / "points.laz").exists()


def test_packaged_model_without_rgb_is_the_geometry_one(scenes, tmp_path, dask_client):
    cfg = _cfg()
    assert cfg.mcrf.model_file == ""
    rep = run_job(scenes["test_no_rgb"], tmp_path, cfg, client=dask_client, log=_quiet)
    store = TileStore.open(tmp_path / "tiles.zarr")
    assert "rgb" not in store.fields
    assert model_path(cfg, store.fields) == PACKAGED_MODEL_GEOMETRY
    assert model_path(cfg, ["xyz", "rgb", "label"]) == model_path(cfg) == PACKAGED_MODEL
    geo = load_model(PACKAGED_MODEL_GEOMETRY)
    assert not geo.colour and "nr" not in geo.region_names
    assert rep["state"] == "done" and rep["stages"]["normalised_rgb"] == {
        "skipped": "the inputs have no rgb"
    }
    m = rep["metrics"]
    # the packaged models are trained on drawn scenes 101-104 (150-400 k points each); scene
    # 12 is another place, and sparser (60 k points) than any of them: measured OA 0.9805 (mIoU 0.918;
    # the fixed-layout model of before gave 0.668)
    print(f"\nsynthetic packaged geometry (no RGB): {_scores(rep)}")
    assert m["overall_accuracy"] >= 0.95, m
    assert m["overall_accuracy"] >= scenes["nn_copy_oa"] + 0.25, m
    assert m["class_map"] == "thesis" and m["points_evaluated"] == _n_points(scenes["test"])
    las = laspy.read(tmp_path / "points.laz")
    assert len(las.points) == rep["points_in"]
    assert set(np.unique(las.classification).tolist()) <= THESIS_CODES | {UNCLASSIFIED}


def test_packaged_colour_model_on_a_place_it_never_saw(scenes, tmp_path, dask_client):
    rep = run_job(scenes["test"], tmp_path, _cfg(), client=dask_client, log=_quiet)
    m = rep["metrics"]
    print(f"\nsynthetic packaged colour: {_scores(rep)}")
    # measured OA 0.9875 (mIoU 0.945) on scene 12 (not a training scene, sparser than them)
    assert m["overall_accuracy"] >= 0.96, m
    assert m["overall_accuracy"] >= scenes["nn_copy_oa"] + 0.3, m


# ---------------------------------------------------------- training errors
def test_training_needs_labels(tmp_path, dask_client):
    src = tmp_path / "unlabelled.xyz"
    rng = np.random.default_rng(0)
    np.savetxt(src, rng.uniform(0, 20, (5000, 3)), fmt="%.3f")
    with pytest.raises(InputError, match="no labels to train on") as ei:
        train([src], tmp_path / "m.npz", _cfg(), log=_quiet, client=dask_client)
    assert str(src) in str(ei.value)
    assert not (tmp_path / "m.npz").exists()


def test_training_with_a_class_map_matching_no_input_code(scenes, tmp_path, dask_client):
    cfg = _cfg(**{"mcrf.class_map": "oakland5"})
    with pytest.raises(InputError, match="no labelled super-voxel") as ei:
        train(scenes["test"], tmp_path / "m.npz", cfg, log=_quiet, client=dask_client)
    assert "oakland5" in str(ei.value)
    assert not (tmp_path / "m.npz").exists()


def test_colour_training_needs_rgb(scenes, tmp_path, dask_client):
    cfg = _cfg(**{"mcrf.colour": True})
    with pytest.raises(
        InputError, match=r"\[mcrf\] colour = true but the inputs have no RGB"
    ) as ei:
        train(scenes["test_no_rgb"], tmp_path / "m.npz", cfg, log=_quiet, client=dask_client)
    assert scenes["test_no_rgb"][0].name in str(ei.value)
    assert not (tmp_path / "m.npz").exists()


# ------------------------------------------------------------------- CLI
def test_cli_train_then_run(scenes, tmp_path, dask_client, capsys):
    model = tmp_path / "geometry.npz"
    addr = ["--scheduler", dask_client.scheduler.address]
    rc = main(
        [
            "train",
            *map(str, scenes["train"]),
            "--out",
            str(model),
            "--no-progress",
            "--grid",
            "64",
            *addr,
        ]
    )
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    info = json.loads(captured.out)
    assert list(info["class_counts"]) == list(THESIS.classes)
    assert all(v > 0 for v in info["class_counts"].values())
    assert sum(info["class_counts"].values()) == info["supervoxels"]
    assert "train:" in captured.err and str(model) in captured.err
    assert not load_model(model).colour  # [mcrf] colour defaults to false

    out = tmp_path / "run"
    rc = main(
        ["run", *map(str, scenes["test"]), "--out", str(out), "--model", str(model),
         "--no-progress", "--no-recording", "--grid", "64", *addr]
    )  # fmt: skip
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    rep = json.loads((out / "report.json").read_text())
    with capsys.disabled():
        print(f"\nsynthetic geometry mcrf (CLI): {_scores(rep)}")
    assert rep["state"] == "done" and rep["config"]["mcrf"]["model_file"] == str(model)
    # geometry only is weaker than colour: measured OA 0.909 (mIoU 0.764) from scene 11 to
    # 12, where the grass is rough (a flat lawn is a road to geometry)
    assert rep["metrics"]["overall_accuracy"] >= 0.85
    assert rep["metrics"]["overall_accuracy"] >= scenes["nn_copy_oa"] + 0.25
    assert (out / "confusion.png").is_file() and not (out / "recording.rrd").exists()


def test_cli_unknown_class_map(scenes, tmp_path, dask_client, capsys):
    addr = ["--scheduler", dask_client.scheduler.address]
    rc = main(
        [
            "train",
            *map(str, scenes["test"]),
            "--out",
            str(tmp_path / "m.npz"),
            "--class-map",
            "nope",
            "--no-progress",
            *addr,
        ]
    )
    err = capsys.readouterr().err
    assert rc == 2, err  # a config error
    assert "config error" in err and "class map 'nope' is neither a built-in" in err
    assert not (tmp_path / "m.npz").exists()
    # `run` meets the class map in the dry run of the chain, which lets the
    # ConfigError through: exit 2, like `train`
    rc = main(
        ["run", *map(str, scenes["test"]), "--out", str(tmp_path / "run"), "--class-map", "nope",
         "--no-progress", "--no-recording", "--grid", "64", *addr]
    )  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "class map 'nope' is neither a built-in (thesis, oakland5)" in err
    assert not (tmp_path / "run" / "report.json").exists()


# ----------------------------------------------------------------- Oakland
@pytest.mark.slow
def test_oakland_train_and_run(tmp_path, dask_client, capsys):
    train_src = need(OAKLAND / "oakland_part3_an.xyz_label_conf")
    test_src = need(OAKLAND / "oakland_part3_am.xyz_label_conf")
    addr = ["--scheduler", dask_client.scheduler.address]
    model = tmp_path / "oakland.npz"
    rc = main(
        [
            "train",
            str(train_src),
            "--out",
            str(model),
            "--class-map",
            "oakland5",
            "--no-progress",
            "--grid",
            "64",
            *addr,
        ]
    )
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    oak = load_class_map("oakland5")
    m = load_model(model)
    assert m.class_map == oak and not m.colour
    assert all(v > 0 for v in json.loads(captured.out)["class_counts"].values())

    out = tmp_path / "run"
    rc = main(
        ["run", str(test_src), "--out", str(out), "--model", str(model), "--no-progress",
         "--no-recording", "--grid", "64", *addr]
    )  # fmt: skip
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    rep = json.loads((out / "report.json").read_text())
    ev = rep["metrics"]
    with capsys.disabled():
        print(f"\nOakland part3_an -> part3_am (mcrf, oakland5): {_scores(rep)}")
    assert ev["class_map"] == "oakland5"
    assert ev["classes"] == ["vegetation", "wire", "pole/trunk", "ground", "facade"]
    assert ev["points"] == rep["points_in"]
    assert ev["points_unmapped"] > 0  # vehicles, signs, ... are ignored
    assert np.asarray(ev["confusion"]).sum() == ev["points_evaluated"]
    # measured OA 0.839, mIoU 0.342 (ground alone is 0.737 of the mapped points)
    assert ev["overall_accuracy"] >= 0.78, ev
    assert ev["miou"] >= 0.25, ev
    assert ev["per_class"]["ground"]["iou"] >= 0.9
    las = laspy.read(out / "points.laz")
    assert set(np.unique(las.classification).tolist()) <= set(oak.codes) | {UNCLASSIFIED}


def _damaged_model(tmp_path, edit):
    from pipeline.engine.graph import PACKAGED_MODEL_GEOMETRY

    with np.load(PACKAGED_MODEL_GEOMETRY, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    edit(arrays)
    p = tmp_path / "damaged.npz"
    np.savez(p, **arrays)
    return p


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (
            lambda a: a.update(local_node=a["local_node"][:, :-1]),
            r"'local_node' is float64\[5, \d+\]; .* needs float64\[5, \d+\]",
        ),
        (lambda a: a.update(regional_mean=a["regional_mean"].astype(np.float32)), "regional_mean"),
        (lambda a: a.update(regional_edge=a["regional_edge"][:4]), "regional_edge"),
        (lambda a: a.pop("local_std"), r"lacks the arrays \['local_std'\]"),
        (lambda a: a["point_node"].__setitem__((0, 0), np.nan), "NaN"),
        (lambda a: a["regional_bins"].__setitem__((0, 0), np.nan), "NaN"),
    ],
)
def test_a_damaged_model_file_is_named_at_load(tmp_path, edit, match):
    """Issue 16 item 14 / defect 10: a weight array of the wrong shape was found in a worker."""
    p = _damaged_model(tmp_path, edit)
    with pytest.raises(InputError, match=match) as ei:
        load_model(p)
    assert str(p) in str(ei.value)
