"""Tiled outputs (``--output tiles``, issue 22 item 3): one LAZ per block written by
Dask tasks, their index ``points.vpc``, and the records equal to ``points.laz``'s."""

import json

import laspy
import numpy as np
import pytest
from conftest import write_las

from pipeline.config import JobConfig
from pipeline.engine.ingest import ingest, open_sources
from pipeline.engine.stages import Stage
from pipeline.outputs import write_points, write_tiles

FAKE = Stage(
    name="fake",
    needs=(),
    provides=(),
    run=lambda ctx: {},
    point_outputs=("code", "classification"),
    laz_dims=(("code", "int32"), ("classification", "uint8")),
)


def _fake_job(tmp_path, rng, *, crs=None):
    parts = [
        np.round(rng.uniform(0, 20, (n, 3)), 3) + [500_000, 4_000_000, 0] for n in (2500, 1700)
    ]
    paths = [write_las(tmp_path / f"s{i}.las", p) for i, p in enumerate(parts)]
    if crs is not None:
        for p in paths:
            las = laspy.read(p)
            las.header.add_crs(crs)
            las.write(p)
    cfg = JobConfig().replace(**{"grid.divisions": 16, "grid.block": 4, "ingest.zarr_chunk": 4096})
    sources = open_sources(paths, cfg)
    store = ingest(paths, tmp_path / "t.zarr", cfg, sources=sources).store
    grid, off = store.grid, store.offsets()
    for b in range(grid.n_blocks):
        f, last = grid.block_divisions(b)
        a, e = int(off[f]), int(off[last])
        src = store.read_range("source", a, e)
        idx = store.read_range("index", a, e)
        code = (src.astype(np.int32) * 100_000 + idx).astype(np.int32)
        cls = np.where(idx % 2 == 0, 6, 64).astype(np.uint8)
        store.write_block(b, {"code": code, "classification": cls}, {"state": "done"})
    return paths, sources, store


def _tile_positions(store, tile_stem):
    """The positions in points.laz (input order) of a block's core points, sorted."""
    b = int(tile_stem)
    f, last = store.grid.block_divisions(b)
    off = store.offsets()
    a, e = int(off[f]), int(off[last])
    counts = np.r_[0, np.cumsum(store.attrs["source_counts"])]
    pos = counts[store.read_range("source", a, e).astype(np.int64)] + store.read_range(
        "index", a, e
    )
    return np.sort(pos)


def test_tiles_are_the_records_of_points_laz_and_the_vpc_lists_them(tmp_path, rng, dask_client):
    _, sources, store = _fake_job(tmp_path, rng)
    blocks = range(store.grid.n_blocks)
    write_points(tmp_path / "points.laz", store, sources, [FAKE], blocks, window=1000)
    out = tmp_path / "o"
    out.mkdir()
    info = write_tiles(out, store, sources, [FAKE], blocks, dask_client, window=1000,
                       owner={"inputs": ["x"]})  # fmt: skip
    assert info["points"] == 4200
    whole = laspy.read(tmp_path / "points.laz")
    tiles = sorted((out / "tiles").glob("*.laz"))
    assert len(tiles) == info["tiles"] > 1
    seen = np.zeros(4200, np.int64)
    for t in tiles:
        las = laspy.read(t)
        pos = _tile_positions(store, t.stem)
        assert len(las.points) == pos.size > 0
        # byte-for-byte the records of points.laz, in input order
        assert las.points.array.tobytes() == whole.points.array[pos].tobytes()
        assert np.array_equal(las.header.scales, whole.header.scales)
        assert np.array_equal(las.header.offsets, whole.header.offsets)
        seen[pos] += 1
    assert (seen == 1).all()  # every point in exactly one tile
    doc = json.loads((out / "points.vpc").read_text())
    assert doc["type"] == "FeatureCollection"
    feats = {f["id"]: f for f in doc["features"]}
    assert sorted(feats) == [t.stem for t in tiles]
    for t in tiles:
        f = feats[t.stem]
        las = laspy.read(t)
        p = f["properties"]
        assert f["assets"]["data"]["href"] == f"./tiles/{t.name}"
        assert (out / f["assets"]["data"]["href"]).resolve() == t.resolve()
        assert p["pc:count"] == len(las.points)
        xyz = np.c_[las.x, las.y, las.z]
        np.testing.assert_allclose(p["proj:bbox"], [*xyz.min(0), *xyz.max(0)], atol=1e-9)
        assert p["proj:wkt2"] == "" and f["geometry"] is None  # no CRS
    # nothing left behind
    assert sorted(q.name for q in out.iterdir()) == ["points.vpc", "tiles"]
    assert sorted(q.name for q in (out / "tiles").iterdir()) == sorted(
        [t.name for t in tiles] + ["job.json"]
    )


def test_the_vpc_gives_the_crs_and_wgs84_bounds(tmp_path, rng, dask_client):
    pyproj = pytest.importorskip("pyproj")
    crs = pyproj.CRS.from_epsg(32633)
    _, sources, store = _fake_job(tmp_path, rng, crs=crs)
    out = tmp_path / "o"
    out.mkdir()
    write_tiles(out, store, sources, [FAKE], range(store.grid.n_blocks), dask_client, window=1000)
    doc = json.loads((out / "points.vpc").read_text())
    to = pyproj.Transformer.from_crs(crs, "EPSG:4326", always_xy=True)
    for f in doc["features"]:
        p = f["properties"]
        assert pyproj.CRS.from_wkt(p["proj:wkt2"]) == crs and p["proj:epsg"] == 32633
        lo, hi = p["proj:bbox"][:3], p["proj:bbox"][3:]
        lon, lat = to.transform(lo[0], lo[1])
        assert f["bbox"][0] <= lon + 1e-9 and f["bbox"][1] <= lat + 1e-9
        lon, lat = to.transform(hi[0], hi[1])
        assert f["bbox"][3] >= lon - 1e-9 and f["bbox"][4] >= lat - 1e-9
        assert 14 < f["bbox"][0] < 16 and 35 < f["bbox"][1] < 37  # UTM 33N, near 36 N
        ring = f["geometry"]["coordinates"][0]
        assert ring[0] == ring[-1] and len(ring) == 5
        assert laspy.read(out / f["assets"]["data"]["href"]).header.parse_crs() == crs


# ------------------------------------------------------------------- whole jobs
def _scan(tmp_path, rng, n=4000):
    xyz = np.round(np.c_[rng.uniform(0, 30, (n, 2)), rng.uniform(0, 8, n)], 3)
    xyz[: n // 3, 2] = rng.normal(0, 0.02, n // 3)  # some ground
    return write_las(
        tmp_path / "scan.las",
        xyz + [500_000, 4_000_000, 10],
        rgb=rng.integers(0, 65535, (n, 3)),
        classification=rng.choice(np.array([2, 5, 6, 11, 64]), n),
    )


def _job_cfg(layout="tiles"):
    return JobConfig().replace(
        **{"grid.divisions": 24, "grid.block": 8, "grid.halo": 1.0, "graph.progress": False,
           "recording.enabled": False, "output.layout": layout}
    )  # fmt: skip


def test_a_tiled_job_equals_its_points_laz_and_refuses_another_jobs_tiles(
    tmp_path, rng, dask_client
):
    from pipeline.engine.graph import plan_blocks
    from pipeline.engine.stages import check_chain
    from pipeline.engine.store import TileStore
    from pipeline.errors import JobError
    from pipeline.job import run_job
    from pipeline.planes import read_planes

    src = _scan(tmp_path, rng)
    out = tmp_path / "o"
    cfg = _job_cfg()
    rep = run_job([src], out, cfg, client=dask_client, log=lambda m: None)
    assert rep["state"] == "done" and rep["points_out"] == 4000 == rep["tiles"]["points"]
    assert rep["outputs"]["points"] == "points.vpc" and rep["outputs"]["tiles"] == "tiles/"
    assert not (out / "points.laz").exists() and not (out / "tiles.staging").exists()
    assert (out / "planes.json").exists() and (out / "patches.json").exists()  # the tables
    # the same job's points.laz, from its store: the tiles are its records
    store = TileStore.open(out / "tiles.zarr")
    stages, _ = check_chain(cfg.graph.stages, store.fields)
    pl = read_planes(store)
    lut = (pl["patch_id"], pl["patch_plane"]) if pl is not None else None
    whole_path = tmp_path / "points.laz"
    sources = open_sources([src], cfg)
    write_points(whole_path, store, sources, stages, plan_blocks(store),
                 window=cfg.output.write_chunk, plane_of_patch=lut)  # fmt: skip
    whole = laspy.read(whole_path)
    assert "plane" in whole.point_format.extra_dimension_names
    doc = json.loads((out / "points.vpc").read_text())
    tiles = [laspy.read(out / f["assets"]["data"]["href"]) for f in doc["features"]]
    assert [f["properties"]["pc:count"] for f in doc["features"]] == [len(t.points) for t in tiles]
    assert (
        len(doc["features"]) == len(list((out / "tiles").glob("*.laz"))) == rep["tiles"]["tiles"]
    )
    pos = np.concatenate([_tile_positions(store, f["id"]) for f in doc["features"]])
    cat = np.concatenate([t.points.array for t in tiles])
    order = np.argsort(pos)
    assert np.array_equal(pos[order], np.arange(4000))  # every point in exactly one tile
    assert cat[order].tobytes() == whole.points.array.tobytes()

    # a re-run of the same job replaces its own tiles
    first = sorted(p.name for p in (out / "tiles").iterdir())
    run_job([src], out, cfg, client=dask_client, log=lambda m: None)
    assert sorted(p.name for p in (out / "tiles").iterdir()) == first

    # another job's tiles (other inputs) in --out: a clear error before anything is written
    other = tmp_path / "other"
    other.mkdir()
    src2 = _scan(other, rng, n=500)
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*")}
    with pytest.raises(JobError, match=r"holds the tiles of another job .*scan\.las"):
        run_job([src2], out, cfg, client=dask_client, log=lambda m: None)
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*")} == before
    # ... or files no job wrote
    stray = tmp_path / "stray"
    (stray / "tiles").mkdir(parents=True)
    (stray / "tiles" / "0001.laz").write_bytes(b"not ours")
    with pytest.raises(JobError, match=r"holds 1 files that no urbanmodel job"):
        run_job([src], stray, cfg, client=dask_client, log=lambda m: None)
    assert sorted(p.name for p in stray.iterdir()) == ["tiles"]

    # a single-file job in the same folder removes its own stale tiles and index
    run_job([src], out, _job_cfg("file"), client=dask_client, log=lambda m: None)
    assert (out / "points.laz").exists() and not (out / "points.vpc").exists()
    assert not (out / "tiles").exists()
    assert laspy.read(out / "points.laz").points.array.tobytes() == whole.points.array.tobytes()


def test_cli_output_tiles_and_its_error_line(tmp_path, rng, capsys):
    from pipeline.cli import main

    src = _scan(tmp_path, rng, n=300)
    (tmp_path / "o" / "tiles").mkdir(parents=True)
    (tmp_path / "o" / "tiles" / "x.laz").write_bytes(b"x")
    code = main(["run", str(src), "--out", str(tmp_path / "o"), "--output", "tiles"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and len(err) == 1 and "tiles holds 1 files" in err[0], err
    with pytest.raises(SystemExit) as exc:  # argparse: the valid choices, exit 2
        main(["run", str(src), "--out", str(tmp_path / "p"), "--output", "tile"])
    assert exc.value.code == 2 and "choose from 'file', 'tiles'" in capsys.readouterr().err
    assert not (tmp_path / "p").exists()


def test_points_vpc_is_valid_stac_for_pystac_and_the_schemas(tmp_path, rng, dask_client):
    """The reference STAC reader (pystac, the test extra) parses every Item with its
    point cloud and projection fields, and each Item validates against the schemas
    pystac ships: the point cloud v1.0.0 and projection v1.1.0 extensions and the
    core Item (v1.1.0, the core schema pystac bundles; we write 1.0.0, which
    ``pdal_wrench`` and QGIS require: the Item is checked with its version swapped)."""
    pystac = pytest.importorskip("pystac")
    jsonschema = pytest.importorskip("jsonschema")
    from importlib import resources

    from pystac.extensions.pointcloud import PointcloudExtension
    from pystac.extensions.projection import ProjectionExtension

    pyproj = pytest.importorskip("pyproj")
    _, sources, store = _fake_job(tmp_path, rng, crs=pyproj.CRS.from_epsg(32633))
    out = tmp_path / "o"
    out.mkdir()
    write_tiles(out, store, sources, [FAKE], range(store.grid.n_blocks), dask_client, window=1000)
    doc = json.loads((out / "points.vpc").read_text())
    items = pystac.ItemCollection.from_dict(doc)
    assert len(items) == len(doc["features"]) == len(list((out / "tiles").glob("*.laz")))
    for item in items:
        pc = PointcloudExtension.ext(item)
        proj = ProjectionExtension.ext(item)
        las = laspy.read(out / item.assets["data"].href)
        assert pc.count == len(las.points) and pc.type == "lidar"
        assert proj.bbox == pytest.approx([*las.header.mins, *las.header.maxs])

    def schema(pkg, name):
        return json.loads(resources.files(pkg).joinpath(name).read_text())

    ext = "pystac.extensions"
    checks = [
        schema(ext, "json-schema/pointcloud/v1.0.0.json"),
        schema(ext, "json-schema/projection/v1.1.0.json"),
    ]
    core = schema("pystac.validation.jsonschemas", "stac-spec/v1.1.0/item.json")
    from pystac.validation.local_validator import get_local_schema_cache
    from referencing import Registry, Resource

    reg = Registry().with_resources(
        (uri, Resource.from_contents(s)) for uri, s in get_local_schema_cache().items()
    )
    for f in doc["features"]:
        for s in checks:
            jsonschema.Draft7Validator(s, registry=reg).validate(f)
        jsonschema.Draft7Validator(core, registry=reg).validate({**f, "stac_version": "1.1.0"})


def test_workers_that_cannot_see_the_folder_get_the_records_through_dask(
    tmp_path, rng, dask_client, monkeypatch
):
    """Workers on other machines (no shared --out): the records travel to the tasks and
    the compressed tiles back; the folder is byte for byte the shared one's."""
    import pipeline.outputs as outputs_mod

    _, sources, store = _fake_job(tmp_path, rng)
    blocks = range(store.grid.n_blocks)
    shared, apart = tmp_path / "shared", tmp_path / "apart"
    for d in (shared, apart):
        d.mkdir()
    assert outputs_mod.workers_see(dask_client, store.path / "zarr.json")
    assert not outputs_mod.workers_see(dask_client, tmp_path / "nothing-here")
    a = write_tiles(shared, store, sources, [FAKE], blocks, dask_client, window=1000)
    calls = []
    real = outputs_mod._tiles_through_dask

    def spy(client, ids, *args):
        calls.append(len(ids))
        return real(client, ids, *args)

    monkeypatch.setattr(outputs_mod, "workers_see", lambda client, path: False)
    monkeypatch.setattr(outputs_mod, "_tiles_through_dask", spy)
    b = write_tiles(apart, store, sources, [FAKE], blocks, dask_client, window=1000)
    assert a == b and calls == [a["tiles"]] and a["tiles"] > 4  # more than in flight
    names = sorted(p.name for p in (shared / "tiles").iterdir())
    assert names == sorted(p.name for p in (apart / "tiles").iterdir())
    for n in names:
        assert (shared / "tiles" / n).read_bytes() == (apart / "tiles" / n).read_bytes(), n
    assert (shared / "points.vpc").read_bytes() == (apart / "points.vpc").read_bytes()
    assert sorted(q.name for q in apart.iterdir()) == ["points.vpc", "tiles"]
