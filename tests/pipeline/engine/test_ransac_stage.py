"""The ransac stage through the tiled service (thesis 5.4; issue: RANSAC plane patches).

Plane patches of every division's planar points: ids unique across the job and
listed by every point of the patch in ``points.laz``; the tables land in the
store, ``patches.json`` and ``patches.ply`` are written; normals agree with the
scene's ground-truth planes.
"""

from __future__ import annotations

import json

import laspy
import numpy as np
import pytest

from pipeline.config import JobConfig
from pipeline.engine.store import TileStore
from pipeline.errors import StageError
from pipeline.job import run_job
from pipeline.outputs import read_patches
from pipeline.sim import SceneConfig, simulate_city_block, write_scans_las


def _cfg(**kw):
    base = {"grid.divisions": 64, "grid.block": 16, "graph.progress": False, "grid.halo": 1.0}
    base.update(kw)
    return JobConfig().replace(**base)


@pytest.fixture(scope="module")
def city(tmp_path_factory):
    d = tmp_path_factory.mktemp("city")
    scan = simulate_city_block(SceneConfig(n_points=80_000))
    return scan, write_scans_las(scan, d / "input")


@pytest.fixture(scope="module")
def run(city, tmp_path_factory, dask_client):
    _, inputs = city
    out = tmp_path_factory.mktemp("ransac_out")
    rep = run_job(inputs, out, _cfg(), client=dask_client, log=lambda m: None)
    return rep, out


def test_patches_are_unique_and_match_the_points(run):
    rep, out = run
    las = laspy.read(out / "points.laz")
    patch = np.asarray(las["patch"])
    assert len(patch) == rep["points_in"]  # every input point is in the output
    pt = read_patches(TileStore.open(out / "tiles.zarr"))
    assert pt is not None
    ids = pt["id"]
    assert ids.size == rep["patches"]["patches"] > 0
    assert np.unique(ids).size == ids.size  # unique across blocks and divisions
    # every point's patch exists and the counts agree
    has = patch >= 0
    u, c = np.unique(patch[has], return_counts=True)
    order = np.argsort(ids)
    np.testing.assert_array_equal(u, ids[order])
    np.testing.assert_array_equal(c, pt["count"][order])
    # patch points are of the planar classes (the mCRF's codes) and inliers of their plane
    assert np.isin(np.asarray(las.classification)[has], [6, 11, 2]).all()
    xyz = np.c_[las.x, las.y, las.z]
    k = np.searchsorted(ids[order], patch[has])
    d = np.abs((xyz[has] * pt["normal"][order][k]).sum(axis=1) + pt["offset"][order][k])
    # within the patch's own tolerance (the support's measured roughness; the last
    # least-squares refit moves the plane a little off the inliers' threshold)
    tau = pt["tau"][order][k]
    assert np.all(tau >= 1.5 * 0.0063 - 1e-12)
    assert np.quantile(d / tau, 0.99) < 1.5
    assert rep["outputs"]["patches_json"] == "patches.json"


def test_patch_normals_match_the_true_planes(run):
    _, out = run
    las = laspy.read(out / "points.laz")
    xyz = np.c_[las.x, las.y, las.z]
    patch = np.asarray(las["patch"])
    plane = np.asarray(las["plane_id"])
    pt = read_patches(TileStore.open(out / "tiles.zarr"))
    assert pt is not None
    true_n = {}
    for k in np.unique(plane[plane >= 0]):
        q = xyz[plane == k]
        q = q - q.mean(axis=0)
        true_n[k] = np.linalg.eigh(q.T @ q)[1][:, 0]
    errs, big = [], []
    for i, pid in enumerate(pt["id"]):
        lab = plane[patch == pid]
        lab = lab[lab >= 0]
        if lab.size == 0:
            continue
        k = np.bincount(lab).argmax()
        errs.append(np.degrees(np.arccos(min(1.0, abs(float(pt["normal"][i] @ true_n[k]))))))
        big.append(pt["count"][i] >= 100)
    errs_a, big_a = np.array(errs), np.array(big)
    assert np.median(errs_a) < 2.0  # the issue: 2 degrees over all patches
    if big_a.any():
        assert np.median(errs_a[big_a]) < 1.0  # and 1 degree for patches of >= 100 points
    # every large true plane is covered by patches
    for k in true_n:
        m = plane == k
        if m.sum() >= 500:
            assert (patch[m] >= 0).mean() > 0.5, k


def test_patches_json_and_ply(run):
    _, out = run
    js = json.loads((out / "patches.json").read_text())["patches"]
    assert js and {"id", "normal", "offset", "rectangle", "hull", "count", "class"} <= set(js[0])
    assert len(js[0]["rectangle"]) == 4 and len(js[0]["hull"]) >= 3
    raw = (out / "patches.ply").read_bytes()
    head, _, body = raw.partition(b"end_header\n")
    lines = head.decode("ascii").splitlines()
    nv = int(next(ln for ln in lines if ln.startswith("element vertex")).split()[-1])
    nf = int(next(ln for ln in lines if ln.startswith("element face")).split()[-1])
    assert nv == 4 * len(js) and nf == 2 * len(js)
    assert len(body) == nv * (3 * 8 + 3) + nf * (1 + 3 * 4)


def test_ransac_without_classes_is_refused_before_any_work(tmp_path, dask_client):
    rng = np.random.default_rng(0)
    xyz = np.c_[rng.uniform(0, 10, (500, 2)), np.zeros(500)]
    src = tmp_path / "a.xyz"  # x y z only: no classes
    np.savetxt(src, xyz, fmt="%.3f")
    cfg = _cfg(**{"graph.stages": ["division_stats", "ransac"]})
    with pytest.raises(StageError, match="needs point classes"):
        run_job([src], tmp_path / "out", cfg, client=dask_client, log=lambda m: None)


def test_dtm_and_dsm_rasters(run, city):
    import cv2
    import zarr

    rep, out = run
    scan, _ = city
    r = rep["rasters"]
    g = zarr.open_group(str(out / "tiles.zarr"), mode="r")
    dtm = np.asarray(g["rasters/dtm"][...])
    dsm = np.asarray(g["rasters/dsm"][...])
    assert dtm.shape == dsm.shape == tuple(r["shape"])
    assert g["rasters/dtm"].attrs["cell"] == 0.5
    both = np.isfinite(dtm) & np.isfinite(dsm)
    assert both.mean() > 0.3
    # the surface is not below the terrain: exactly so in the cells where both rasters
    # have points of their own (the rasters before their holes are filled, from the
    # classes written to points.laz) ...
    from workers.surface_models import surface_rasters

    las = laspy.read(out / "points.laz")
    st = TileStore.open(out / "tiles.zarr")
    b = st.attrs["bounds"]
    own_dtm, own_dsm = surface_rasters(
        np.c_[las.x, las.y, las.z], np.asarray(las.classification), cell=0.5,
        ground_codes=(2, 11), surface_codes=(6, 2, 11),
        bounds=(b["mins"][0], b["mins"][1], b["maxs"][0], b["maxs"][1]),
    )  # fmt: skip
    assert own_dtm.z.shape == dtm.shape
    own = np.isfinite(own_dtm.z) & np.isfinite(own_dsm.z)
    assert own.sum() > 1000
    assert np.all(own_dsm.z[own] >= own_dtm.z[own] - 1e-6)
    np.testing.assert_array_equal(dtm[np.isfinite(own_dtm.z)], own_dtm.z[np.isfinite(own_dtm.z)])
    # ... and nearly so after: a filled DTM cell (no ground point, e.g. under a wall
    # base) is interpolated from its neighbours and can sit a little above the DSM
    assert np.mean(dsm[both] >= dtm[both] - 1e-6) > 0.99
    # the ground of the synthetic block is near z = 0; roofs stand above it
    assert np.nanmedian(dtm) == pytest.approx(
        np.median(scan.xyz[scan.classification == 2, 2]), abs=0.3
    )
    assert np.nanmax(dsm) > np.nanmax(dtm) + 2.0
    # the map: each cell a square of whole pixels, at least 800 px on the long side
    img = cv2.imread(str(out / r["dtm"]["file"]), cv2.IMREAD_UNCHANGED)
    assert img is not None and img.ndim == 3 and img.dtype == np.uint8
    k = -(-800 // max(dtm.shape))
    assert img.shape[0] > k * dtm.shape[0] and img.shape[1] > k * dtm.shape[1]


def test_hansen_baseline_is_selectable_and_keeps_fewer_plane_points(
    run, city, tmp_path, dask_client
):
    _, out = run
    _, inputs = city
    rep_h = run_job(
        inputs, tmp_path / "hansen", _cfg(**{"ransac.method": "hansen"}), client=dask_client,
        log=lambda m: None,
    )  # fmt: skip
    assert rep_h["patches"]["patches"] > 0
    pt = read_patches(TileStore.open(tmp_path / "hansen" / "tiles.zarr"))
    assert pt is not None and np.unique(pt["id"]).size == pt["id"].size

    def shares(folder):
        las = laspy.read(folder / "points.laz")
        inp = np.asarray(las["patch"]) >= 0
        truth = np.asarray(las["truth"])
        plane = np.asarray(las["plane_id"])
        veg = np.isin(truth, [5, 64])
        return inp[plane >= 0].mean(), inp[veg].mean()

    kept_t, veg_t = shares(out)
    kept_h, veg_h = shares(tmp_path / "hansen")
    print(
        f"\nplane points kept / vegetation kept: thesis {kept_t:.3f} / {veg_t:.4f}, "
        f"hansen {kept_h:.3f} / {veg_h:.4f}"
    )
    # measured 0.896 / 0.0031 against 0.399 / 0.0: at its default density threshold the
    # direct RANSAC drops the sparse crowns, and with them most of the sparse plane points
    assert kept_t > kept_h + 0.2
    assert veg_t < 0.02


def test_recording_shows_the_patches_and_the_rasters(run):
    from pipeline.report.rrd_reader import read_recording

    rep, out = run
    ents = read_recording(out / "recording.rrd")
    n = rep["patches"]["patches"]
    assert ents["world/patches"]["Mesh3D:vertex_positions"] == 4 * n
    assert ents["world/patches"]["Mesh3D:triangle_indices"] == 2 * n
    assert "rasters/dtm" in ents and "rasters/dsm" in ents
    assert rep["recording"]["patches"] == n
