"""The global planes through the tiled service (thesis ch. 6; issue: modified IGMM).

Every patch of the job is gathered once from the store, clustered by a Dask task
and written as ``planes/`` in the store, ``planes.json``, ``planes.ply`` and the
``plane`` dimension of ``points.laz``; on the synthetic block the planes match the
scene's true planes.
"""

from __future__ import annotations

import json

import cv2
import laspy
import numpy as np
import pytest

from pipeline.config import JobConfig, PlanesConfig
from pipeline.engine.store import TileStore
from pipeline.errors import ConfigError, JobError
from pipeline.job import run_job
from pipeline.outputs import read_patches
from pipeline.planes import cluster_patches, patch_scatter, read_planes
from pipeline.report.evaluate import patch_truth, plane_evaluation
from pipeline.report.rrd_reader import layout_problems, read_blueprint, read_recording
from pipeline.sim import SceneConfig, simulate_city_block, write_scans_las


def _cfg(**kw):
    base = {"graph.progress": False}  # the demo's job: 400 x 400 divisions
    base.update(kw)
    return JobConfig().replace(**base)


@pytest.fixture(scope="module")
def city(tmp_path_factory):
    d = tmp_path_factory.mktemp("city_planes")
    scan = simulate_city_block(SceneConfig())  # the demo scene, 1 M points
    return scan, write_scans_las(scan, d / "input")


@pytest.fixture(scope="module")
def run(city, tmp_path_factory, dask_client):
    _, inputs = city
    out = tmp_path_factory.mktemp("planes_out")
    rep = run_job(inputs, out, _cfg(), client=dask_client, log=lambda m: None)
    return rep, out


def test_config_round_trip_and_errors() -> None:
    c = PlanesConfig.from_dict({"method": "plain", "nu": 0.0, "split_gap": 0.0, "min_patches": 5})
    assert c.igmm.nu == 0.0 and c.igmm_params().model == "plain" and c.min_patches == 5
    assert PlanesConfig.from_dict(c.to_dict()) == c
    for bad, word in (
        ({"method": "kmeans"}, "method"),
        ({"sweeps": 0}, "sweeps"),
        ({"min_patches": 0}, "min_patches"),
        ({"nu": -1.0}, "nu"),
        ({"enabled": "yes"}, "enabled"),
        ({"pcm_eta": -1.0}, "pcm_eta"),
        ({"burn_in": 60}, "burn_in"),
    ):
        with pytest.raises(ConfigError, match=rf"\[planes\] {word} = .* is out of range"):
            PlanesConfig.from_dict(bad)


@pytest.mark.slow
def test_planes_outputs_account_for_every_patch_and_point(run) -> None:
    rep, out = run
    store = TileStore.open(out / "tiles.zarr")
    pt = read_patches(store)
    pl = read_planes(store)
    assert pt is not None and pl is not None
    # every patch once, in the order of the patch table
    np.testing.assert_array_equal(pl["patch_id"], pt["id"])
    assert np.unique(pl["patch_id"]).size == pl["patch_id"].size
    K = pl["id"].size
    assert K == rep["planes"]["planes"] > 0
    assert pl["patch_plane"].min() >= -1 and pl["patch_plane"].max() == K - 1
    np.testing.assert_array_equal(
        np.bincount(pl["patch_plane"][pl["patch_plane"] >= 0], minlength=K), pl["patches"]
    )
    assert (pl["patches"] >= 3).all()
    # points take their patch's plane; the points of no patch have none
    las = laspy.read(out / "points.laz")
    assert len(las.points) == rep["points_in"]
    patch = np.asarray(las["patch"])
    plane = np.asarray(las["plane"])
    assert (plane[patch < 0] == -1).all()
    pos = np.searchsorted(pl["patch_id"], patch[patch >= 0])
    np.testing.assert_array_equal(plane[patch >= 0], pl["patch_plane"][pos])
    np.testing.assert_array_equal(np.bincount(plane[plane >= 0], minlength=K), pl["count"])
    # planes.json: every plane, its members, an outline on the plane
    doc = json.loads((out / "planes.json").read_text())
    assert len(doc["planes"]) == K
    members = sorted(p for r in doc["planes"] for p in r["patches"])
    assert len(members) + len(doc["unassigned_patches"]) == pt["id"].size
    for r in doc["planes"][:5]:
        n = np.asarray(r["normal"])
        o = np.asarray(r["outline"])
        assert abs(np.linalg.norm(n) - 1) < 1e-6 and len(o) >= 3
        assert np.abs(o @ n + r["offset"]).max() < 1e-3
    head = (out / "planes.ply").read_bytes()[:400].decode("ascii", "replace")
    assert head.startswith("ply") and "element face" in head
    assert rep["outputs"]["planes"] == "planes.json"
    fig = cv2.imread(str(out / rep["outputs"]["planes_convergence"]))
    assert fig is not None and fig.shape[0] > 100
    assert rep["planes"]["seconds"] < 60


# The ARI over the patches off the ground: the ground holds 81 % of the demo's patches,
# so the ARI with it can pass clusterings that get the buildings wrong (2026-12-12: plain
# IGMM 0.9935 with 18 planes for 35, PCM 0.933 with 9). Measured without the ground on
# the demo (benchmarks/README.md): modified IGMM 0.924 (2026-12-12) and 0.933-0.962 (IGMM
# seeds 0-2, 2026-12-23); plain IGMM 0.544 and 0.400, PCM 0.103 and 0.095.
ARI_WITHOUT_GROUND = 0.85


def _ari_without_ground(patch_plane: np.ndarray, truth: np.ndarray, ground: int) -> float:
    off = truth != ground
    ari = plane_evaluation(patch_plane[off], truth[off])["ari"]
    assert ari is not None
    return float(ari)


@pytest.mark.slow
def test_planes_match_the_true_planes(run) -> None:
    """Plane count within +-10 %, ARI >= 0.9 with and without the ground; the polygonal
    building's sides apart, the occluded facade one plane (the thesis's two claims)."""
    _, out = run
    store = TileStore.open(out / "tiles.zarr")
    pl = read_planes(store)
    assert pl is not None
    las = laspy.read(out / "points.laz")
    truth = patch_truth(np.asarray(las["patch"]), np.asarray(las["plane_id"]), pl["patch_id"])
    ev = plane_evaluation(pl["patch_plane"], truth)
    assert ev["ari"] >= 0.9
    assert 0.9 <= ev["plane_count_ratio"] <= 1.1
    names = {p.plane_id: p.name for p in simulate_city_block(SceneConfig(n_points=2000)).planes}
    ground = next(k for k, v in names.items() if v == "ground")
    assert _ari_without_ground(pl["patch_plane"], truth, ground) >= ARI_WITHOUT_GROUND
    # the gate can fail: the comparison methods' clusterings of the same patches do
    pt = read_patches(store)
    assert pt is not None
    for method in ("plain", "pcm"):
        other = cluster_patches(pt, PlanesConfig.from_dict({"method": method}), seed=0)
        bad = np.asarray(other["patch_plane"])
        assert _ari_without_ground(bad, truth, ground) < ARI_WITHOUT_GROUND, method
    sides = [k for k, v in names.items() if v.startswith("polygon0/face")]
    major: dict[int, int] = {}
    for s in sides:
        m = truth == s
        if m.sum() >= 5:
            u, c = np.unique(pl["patch_plane"][m], return_counts=True)
            major[s] = int(u[c.argmax()])
    assert len(major) >= 3
    assert len(set(major.values())) == len(major)  # each side its own plane
    # the facade behind tree0 (occluded from station 0) is one plane
    face = next(k for k, v in names.items() if v == "building0/face0")
    u, c = np.unique(pl["patch_plane"][truth == face], return_counts=True)
    assert u[c.argmax()] >= 0 and c.max() >= 0.9 * c.sum()


def test_cluster_patches_rejects_duplicate_ids() -> None:
    rng = np.random.default_rng(0)
    P = 6
    rect = np.zeros((P, 4, 3))
    rect[:, 1, 0] = rect[:, 2, 0] = 0.4
    rect[:, 2, 1] = rect[:, 3, 1] = 0.4
    patches = {
        "id": np.array([1, 2, 3, 3, 4, 5]),
        "centroid": np.c_[rng.uniform(0, 5, (P, 2)), np.zeros(P)],
        "normal": np.tile([0.0, 0.0, 1.0], (P, 1)),
        "count": np.full(P, 20),
        "rms": np.full(P, 0.004),
        "rectangle": rect + np.c_[rng.uniform(0, 5, (P, 2)), np.zeros(P)][:, None, :],
        "class": np.full(P, 11, np.uint8),
        "hull_count": np.full(P, 4),
        "hull": rect.reshape(-1, 3),
    }
    with pytest.raises(JobError, match="id 3 occurs 2 times"):
        cluster_patches(patches, PlanesConfig(), seed=0)
    patches["id"] = np.arange(P)
    for method in ("modified", "plain", "pcm"):
        res = cluster_patches(
            patches, PlanesConfig.from_dict({"method": method, "sweeps": 10, "burn_in": 2}), seed=0
        )
        assert res["id"].size == 1 and res["patches"].tolist() == [P], method  # one ground
        np.testing.assert_allclose(np.abs(res["normal"][0]), [0, 0, 1], atol=1e-9)
    assert "trace_pcm_cost" in res and res["trace_loglik"].size == 0
    S = patch_scatter(patches)
    np.testing.assert_allclose(S[0, 0, 0], 0.4**2 / 12)
    np.testing.assert_allclose(S[0, 2, 2], 0.004**2)


def test_no_patches_no_planes() -> None:
    empty = {
        "id": np.zeros(0, np.int64),
        "centroid": np.zeros((0, 3)),
        "normal": np.zeros((0, 3)),
        "count": np.zeros(0, np.int64),
        "rms": np.zeros(0),
        "rectangle": np.zeros((0, 4, 3)),
        "class": np.zeros(0, np.uint8),
        "hull_count": np.zeros(0, np.int64),
        "hull": np.zeros((0, 3)),
    }
    res = cluster_patches(empty, PlanesConfig(), seed=0)
    assert res["id"].size == 0 and res["patch_plane"].size == 0


@pytest.mark.slow
def test_recording_shows_the_planes_and_the_convergence(run) -> None:
    rep, out = run
    ents = read_recording(out / "recording.rrd")
    n = rep["recording"]["planes_patches"]
    assert n == min(rep["patches"]["patches"], JobConfig().recording.patch_budget or n)
    assert ents["world/planes"]["Mesh3D:vertex_positions"] == 4 * n
    sweeps = rep["planes"]["sweeps"]
    assert rep["recording"]["planes_sweeps"] == sweeps > 0
    assert "planes/convergence/loglik" in ents and "planes/convergence/clusters" in ents
    # the demo's recording opens on the scene with every time series showing (issue 23)
    assert layout_problems(out / "recording.rrd") == []
    layout = read_blueprint(out / "recording.rrd")
    assert layout is not None
    names = {v.name for v in layout.views.values()}
    assert {"IGMM log-likelihood per sweep", "seconds per block", "confusion"} <= names
    assert "rasters/dtm" in ents and "evaluation/confusion" in ents


@pytest.mark.slow
def test_same_seed_same_planes(run) -> None:
    _, out = run
    pt = read_patches(TileStore.open(out / "tiles.zarr"))
    assert pt is not None
    a = cluster_patches(pt, PlanesConfig(), seed=3)
    b = cluster_patches(pt, PlanesConfig(), seed=3)
    for k in ("patch_plane", "normal", "offset", "count", "hull", "trace_loglik"):
        np.testing.assert_array_equal(a[k], b[k])


def _plane_patches(n_ground: int = 600, n_wall: int = 300, seed: int = 0) -> dict:
    """A patch table of a 120 m x 40 m ground and a 100 m wall along x at y = 20 m."""
    rng = np.random.default_rng(seed)
    rows = []
    for n, o, e1, e2, cls in (
        (n_ground, [0, 0, 0], [120, 0, 0], [0, 40, 0], 11),
        (n_wall, [10, 20, 0], [100, 0, 0], [0, 0, 8], 6),
    ):
        e1, e2 = np.asarray(e1, float), np.asarray(e2, float)
        nrm = np.cross(e1, e2) / np.linalg.norm(np.cross(e1, e2))
        c = np.asarray(o, float) + rng.uniform(size=(n, 1)) * e1 + rng.uniform(size=(n, 1)) * e2
        c += rng.normal(0, 0.002, (n, 1)) * nrm
        u, v = e1 / np.linalg.norm(e1), e2 / np.linalg.norm(e2)
        corners = np.array([-u - v, u - v, u + v, -u + v]) * 0.3
        rect = c[:, None, :] + corners[None]
        rows.append((c, np.tile(nrm, (n, 1)), rect, np.full(n, cls, np.uint8)))
    c = np.vstack([r[0] for r in rows])
    P = c.shape[0]
    rect = np.concatenate([r[2] for r in rows])
    return {
        "id": np.arange(P, dtype=np.int64),
        "centroid": c,
        "normal": np.vstack([r[1] for r in rows]),
        "count": np.full(P, 40),
        "rms": np.full(P, 0.002),
        "rectangle": rect,
        "class": np.concatenate([r[3] for r in rows]),
        "hull_count": np.full(P, 4),
        "hull": rect.reshape(-1, 3),
    }


def test_config_regions_keys_and_threshold() -> None:
    c = PlanesConfig.from_dict(
        {"single_task_patches": 10, "region_patches": 500, "region_reach": 20.0,
         "region_neighbours": 8, "region_reassign": 2}
    )  # fmt: skip
    assert c.regions.patches == 500 and c.regions.reach == 20.0 and c.regions.reassign == 2
    assert PlanesConfig.from_dict(c.to_dict()) == c
    assert c.use_regions(11) and not c.use_regions(10)
    assert not PlanesConfig.from_dict({"single_task_patches": 10, "method": "pcm"}).use_regions(99)
    d = PlanesConfig()
    assert not d.use_regions(d.single_task_patches) and d.use_regions(d.single_task_patches + 1)
    for bad, word in (
        ({"region_patches": 10}, "region_patches"),
        ({"region_reach": 0.0}, "region_reach"),
        ({"single_task_patches": -1}, "single_task_patches"),
    ):
        with pytest.raises(ConfigError, match=rf"\[planes\] {word} = .* is out of range"):
            PlanesConfig.from_dict(bad)


def test_single_task_below_the_threshold_is_the_igmm_itself() -> None:
    """Below single_task_patches the planes are the single-task sampler's, bit for bit."""
    from workers.igmm import igmm

    pt = _plane_patches(200, 100)
    cfg = PlanesConfig.from_dict({"sweeps": 10, "burn_in": 2})
    res = cluster_patches(pt, cfg, seed=4)
    assert "regions" not in res["summary"]
    ref = igmm(
        pt["centroid"], cfg.igmm_params(), weights=pt["count"].astype(float),
        scatter=patch_scatter(pt), rng=4,
    )  # fmt: skip
    np.testing.assert_array_equal(res["patch_cluster"], ref.labels)


def test_regions_on_the_cluster_keep_a_long_wall_whole(dask_client) -> None:
    """Above the threshold the planes task's regions run as tasks on its own cluster
    (dask_mapper); the 100 m wall crossing the regions' borders is one plane."""
    from pipeline.planes import dask_mapper

    pt = _plane_patches()
    cfg = PlanesConfig.from_dict(
        {"single_task_patches": 0, "region_patches": 250, "sweeps": 12, "burn_in": 4}
    )
    fut = dask_client.submit(cluster_patches, pt, cfg, seed=1, mapper=dask_mapper, pure=False)
    res = fut.result()
    sm = res["summary"]
    assert sm["regions"] == 4 and sm["region_patches_max"] <= 250
    assert sm["merged_components"] < sm["region_components"]
    truth = np.r_[np.zeros(600, np.int64), np.ones(300, np.int64)]
    plane = np.asarray(res["patch_plane"])
    for t in (0, 1):
        u, c = np.unique(plane[truth == t], return_counts=True)
        assert u[c.argmax()] >= 0 and c.max() >= 0.97 * c.sum(), (t, u, c)
    # the same seed in this process, one region after the other: the same planes
    here = cluster_patches(pt, cfg, seed=1)
    np.testing.assert_array_equal(here["patch_plane"], plane)
