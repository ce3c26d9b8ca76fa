"""Ingest into tiles.zarr: every point in exactly one division, halos, bounded chunks."""

from pathlib import Path

import numpy as np
import pytest
from conftest import write_las
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pipeline.config import JobConfig
from pipeline.engine.graph import read_block
from pipeline.engine.ingest import ingest
from pipeline.engine.store import TileStore
from pipeline.errors import InputError


def _cfg(divisions=20, block=4, halo=1.0, chunk=10_000, shard=4096, memory_mb=768):
    return JobConfig().replace(
        **{
            "grid.divisions": divisions,
            "grid.block": block,
            "grid.halo": halo,
            "ingest.chunk_points": chunk,
            "ingest.zarr_chunk": shard,
            "ingest.memory_mb": memory_mb,
        }
    )


def _check_store(store: TileStore, xyz_in: list[np.ndarray]) -> None:
    grid = store.grid
    off = store.offsets()
    n = store.n_points
    assert n == sum(len(x) for x in xyz_in)
    assert off[0] == 0 and off[-1] == n and np.all(np.diff(off) >= 0)
    xyz = store.read_range("xyz", 0, n)
    src = store.read_range("source", 0, n)
    idx = store.read_range("index", 0, n)
    # a permutation of every input point, each exactly once
    key = src.astype(np.int64) * 10**9 + idx
    assert np.unique(key).size == n
    for s, x in enumerate(xyz_in):
        m = src == s
        assert m.sum() == len(x)
        np.testing.assert_allclose(xyz[m][np.argsort(idx[m])], x, rtol=0, atol=1e-9)
    # sorted by block-major division, and the CSR offsets say which
    d = grid.division_ordinal(xyz[:, 0], xyz[:, 1])
    expect = np.repeat(np.arange(grid.n_divisions), np.diff(off))
    np.testing.assert_array_equal(d, expect)
    # input order is kept inside a division
    same = (expect[1:] == expect[:-1]) & (src[1:] == src[:-1])
    assert np.all(idx[1:][same] > idx[:-1][same])


@st.composite
def clouds(draw):
    n = draw(st.integers(1, 1500))
    seed = draw(st.integers(0, 2**31))
    r = np.random.default_rng(seed)
    kind = draw(st.sampled_from(["uniform", "flat", "single", "borders", "duplicates"]))
    span = draw(st.floats(0.5, 500))
    xyz = r.uniform(0, span, (n, 3))
    if kind == "flat":
        xyz[:, 1] = 3.0  # a degenerate line-like scan in xy
    elif kind == "single":
        xyz[:] = xyz[0]
    elif kind == "borders":
        xyz[:, :2] = np.round(xyz[:, :2] / (span / 8)) * (span / 8)  # on division borders
    elif kind == "duplicates":
        xyz[n // 2 :] = xyz[: n - n // 2]
    xyz = np.round(xyz + 1000.0, 3)  # the LAS scale
    return xyz


@given(
    xyz=clouds(),
    divisions=st.integers(1, 40),
    block=st.integers(1, 9),
    halo=st.floats(0, 30),
    two_files=st.booleans(),
    spill=st.booleans(),
)
@settings(
    max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
def test_every_point_once_and_halos_exact(
    tmp_path_factory, xyz, divisions, block, halo, two_files, spill
):
    d = tmp_path_factory.mktemp("ing")
    parts = np.array_split(xyz, 2) if two_files and len(xyz) > 1 else [xyz]
    paths = [write_las(d / f"s{i}.las", p) for i, p in enumerate(parts)]
    res = ingest(
        paths, d / "tiles.zarr", _cfg(divisions, block, halo, memory_mb=0 if spill else 768)
    )
    store = res.store
    _check_store(store, parts)
    grid = store.grid
    allxyz = store.read_range("xyz", 0, store.n_points)
    off = store.offsets()
    r = np.random.default_rng(len(xyz))
    some = np.unique(np.r_[0, grid.n_blocks - 1, r.integers(0, grid.n_blocks, 6)])
    for b in some:
        data, n_core = read_block(store, b, halo=halo, fields=["xyz", "index", "source"])
        f, last = grid.block_divisions(b)
        lo, hi = off[f], off[last]
        assert n_core == hi - lo
        np.testing.assert_array_equal(data["xyz"][:n_core], allxyz[lo:hi])
        assert data["core"].sum() == n_core and not data["core"][n_core:].any()
        # the halo is exactly the points within `halo` of the block outside it
        x0, y0, x1, y1 = grid.block_bounds(b)
        inside = (
            (allxyz[:, 0] >= x0 - halo)
            & (allxyz[:, 0] <= x1 + halo)
            & (allxyz[:, 1] >= y0 - halo)
            & (allxyz[:, 1] <= y1 + halo)
        )
        inside[lo:hi] = False
        assert data["xyz"].shape[0] - n_core == inside.sum()
        if halo == 0:
            assert data["xyz"].shape[0] == n_core


@pytest.mark.parametrize("memory_mb", [0, 768], ids=["spill-to-disk", "in-memory"])
def test_multi_chunk_multi_shard_ingest(tmp_path, rng, memory_mb):
    xyz = np.round(rng.uniform(0, 100, (35_000, 3)), 3)
    rgb = rng.integers(0, 65535, (35_000, 3)).astype(np.uint16)
    p = write_las(tmp_path / "a.las", xyz, rgb=rgb, classification=rng.integers(0, 10, 35_000))
    cfg = _cfg(divisions=50, block=8, chunk=10_000, shard=4096, memory_mb=memory_mb)
    store = ingest([p], tmp_path / "t.zarr", cfg).store
    _check_store(store, [xyz])
    assert store.fields == ["xyz", "rgb", "intensity", "label", "source", "index"]
    rgb_s = store.read_range("rgb", 0, store.n_points)
    idx = store.read_range("index", 0, store.n_points)
    np.testing.assert_array_equal(rgb_s, rgb[idx])
    attrs = store.attrs
    assert attrs["grid"]["nx"] == 50 and attrs["sources"][0]["path"].endswith("a.las")
    assert attrs["config"]["ingest"]["chunk_points"] == 10_000
    assert attrs["ingest"]["complete"] is True
    assert store.points_array("xyz").shards == (4096, 3)


def test_reuse_complete_store_and_rebuild_on_change(tmp_path, rng):
    xyz = np.round(rng.uniform(0, 10, (500, 3)), 3)
    p = write_las(tmp_path / "a.las", xyz)
    cfg = _cfg()
    assert not ingest([p], tmp_path / "t.zarr", cfg).reused
    assert ingest([p], tmp_path / "t.zarr", cfg).reused
    assert not ingest([p], tmp_path / "t.zarr", cfg.replace(**{"grid.divisions": 7})).reused
    # with an automatic block size the halo shapes the grid, so it is part of the key
    auto = cfg.replace(**{"grid.block": 0})
    assert not ingest([p], tmp_path / "t.zarr", auto).reused
    assert ingest([p], tmp_path / "t.zarr", auto).reused
    assert not ingest([p], tmp_path / "t.zarr", auto.replace(**{"grid.halo": 9.0})).reused
    fixed = cfg.replace(**{"grid.block": 3})
    assert not ingest([p], tmp_path / "t.zarr", fixed).reused
    assert ingest([p], tmp_path / "t.zarr", fixed.replace(**{"grid.halo": 9.0})).reused


def test_ascii_and_oakland_like_inputs(tmp_path, rng):
    xyz = np.round(rng.uniform(0, 10, (300, 3)), 3)
    lab = rng.integers(1000, 1500, 300)
    txt = tmp_path / "scan.txt"
    np.savetxt(
        txt,
        np.c_[xyz, rng.integers(0, 255, (300, 3)), lab],
        fmt="%.3f,%.3f,%.3f,%d,%d,%d,%d",
        header="x,y,z,r,g,b,label",
        comments="// ",
    )
    oak = tmp_path / "block.xyz_label_conf"
    np.savetxt(
        oak, np.c_[xyz, lab, np.full(300, 2)], fmt="%.3f %.3f %.3f %d %d", header="Ground truth"
    )
    store = ingest([txt, oak], tmp_path / "t.zarr", _cfg()).store
    _check_store(store, [xyz, xyz])
    assert "rgb" not in store.fields  # the Oakland file has no colour
    labels = store.read_range("label", 0, store.n_points)
    idx = store.read_range("index", 0, store.n_points)
    np.testing.assert_array_equal(labels, lab[idx])


def test_nan_coordinates_are_named(tmp_path):
    p = tmp_path / "bad.xyz"
    p.write_text("0 0 0\n1 1 1\nnan 2 2\n")
    with pytest.raises(InputError, match=r"bad.xyz: point 2 has non-finite coordinates"):
        ingest([p], tmp_path / "t.zarr", _cfg())
    assert not (tmp_path / "t.zarr").exists()


def test_inputs_with_different_crs_are_refused(tmp_path):
    aer = Path(__file__).resolve().parents[3].parent / "shared" / "data" / "aerial_lidar_samples"
    a, b = aer / "autzen_trim.laz", aer / "file_with_both_wkt_and_geotiff_vlrs.las"
    if not (a.exists() and b.exists()):
        pytest.skip("shared aerial samples absent")
    with pytest.raises(InputError, match="different CRSs"):
        ingest([a, b], tmp_path / "t.zarr", _cfg())


def test_spill_splits_big_buckets_and_streams_a_huge_division(tmp_path, rng):
    """memory_mb = 0: a 4096-row budget; one division holds 15 k points."""
    hot = np.tile(np.round(rng.uniform(40, 41, (1, 3)), 3), (15_000, 1))
    hot[:, 2] = np.round(rng.uniform(0, 5, 15_000), 3)  # one division, many heights
    warm = np.round(rng.uniform(38, 45, (9_000, 3)), 3)  # a crowded bucket around it
    rest = np.round(rng.uniform(0, 100, (6_000, 3)), 3)
    xyz = rng.permutation(np.concatenate([hot, warm, rest]))
    p = write_las(tmp_path / "skew.las", xyz)
    for mb, name in ((0, "spill"), (768, "mem")):
        cfg = _cfg(divisions=50, block=8, chunk=10_000, shard=4096, memory_mb=mb)
        store = ingest([p], tmp_path / f"{name}.zarr", cfg).store
        _check_store(store, [xyz])
        assert store.attrs["ingest"]["max_division_points"] >= 15_000
    a = TileStore.open(tmp_path / "spill.zarr")
    b = TileStore.open(tmp_path / "mem.zarr")
    for f in a.fields:
        np.testing.assert_array_equal(
            a.read_range(f, 0, a.n_points), b.read_range(f, 0, b.n_points)
        )


def test_spill_writes_one_shard_of_one_field_at_a_time(tmp_path, rng, monkeypatch):
    """The spill's writer never holds a bucket's copy: every write is one field's
    whole shard (or the last, short one), each shard of each field written once,
    across buckets that end mid-shard; the store is the in-memory sort's."""
    xyz = np.round(rng.uniform(0, 100, (30_000, 3)), 3)
    xyz[:9_000, :2] = np.round(rng.uniform(20, 22, (9_000, 2)), 3)  # buckets of unequal size
    p = write_las(tmp_path / "a.las", rng.permutation(xyz))
    shard, calls = 4096, []
    real = TileStore.write_ranges

    def spy(self, start, data):
        calls.append((start, {k: v.shape[0] for k, v in data.items()}))
        return real(self, start, data)

    monkeypatch.setattr(TileStore, "write_ranges", spy)
    cfg = _cfg(divisions=50, block=8, chunk=10_000, shard=shard, memory_mb=0)
    spill = ingest([p], tmp_path / "spill.zarr", cfg).store
    monkeypatch.undo()
    n = spill.n_points
    written = {f: [] for f in spill.fields}
    for start, rows in calls[:-1]:
        assert len(rows) == 1 and start % shard == 0 and list(rows.values()) == [shard]
        (f,) = rows
        written[f].append(start)
    start, rows = calls[-1]  # the short last shard, every field at once
    assert start == n // shard * shard and set(rows) == set(spill.fields)
    assert set(rows.values()) == {n - start}
    for f in spill.fields:
        assert sorted(written[f]) == list(range(0, start, shard)), f
    mem = ingest([p], tmp_path / "mem.zarr", cfg.replace(**{"ingest.memory_mb": 768})).store
    for f in spill.fields:
        np.testing.assert_array_equal(spill.read_range(f, 0, n), mem.read_range(f, 0, n))


@pytest.mark.parametrize("memory_mb", [0, 768], ids=["spill-to-disk", "in-memory"])
def test_wrong_header_bounds_are_corrected(tmp_path, rng, memory_mb):
    """A LAS header whose bounds are too small: the grid is rebuilt from the points."""
    import struct

    xyz = np.round(rng.uniform(0, 100, (5000, 3)), 3)
    p = write_las(tmp_path / "bad_hdr.las", xyz)
    raw = bytearray(p.read_bytes())
    struct.pack_into("<d", raw, 179, 50.0)  # max X
    struct.pack_into("<d", raw, 195, 50.0)  # max Y
    p.write_bytes(bytes(raw))
    store = ingest([p], tmp_path / "t.zarr", _cfg(divisions=20, memory_mb=memory_mb)).store
    _check_store(store, [xyz])
    _, _, x1, y1 = store.grid.extent
    assert x1 >= xyz[:, 0].max() and y1 >= xyz[:, 1].max()


# ---------------------------------------------------------------- issue 16
def test_an_input_changed_in_place_is_ingested_again(tmp_path):
    """Defect 6: same size and mtime, new z: the old store was reused."""
    import os

    rng = np.random.default_rng(3)
    xyz = rng.uniform(0, 10, (3000, 3))
    src = write_las(tmp_path / "a.las", xyz)
    cfg = _cfg()
    first = ingest([src], tmp_path / "tiles.zarr", cfg)
    assert not first.reused
    st = src.stat()
    xyz2 = xyz.copy()
    xyz2[1234, 2] += 3.0  # one z, in the middle of the file
    write_las(tmp_path / "b.las", xyz2)
    (tmp_path / "b.las").replace(src)  # same size: same header and point count
    os.utime(src, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert src.stat().st_size == st.st_size and src.stat().st_mtime_ns == st.st_mtime_ns
    again = ingest([src], tmp_path / "tiles.zarr", cfg)
    assert not again.reused
    z = again.store.read_range("xyz", 0, again.store.n_points)[:, 2]
    idx = again.store.read_range("index", 0, again.store.n_points)
    np.testing.assert_allclose(np.sort(z[idx == 1234]), [xyz2[1234, 2]], atol=1e-3)
    # unchanged content: reused
    assert ingest([src], tmp_path / "tiles.zarr", cfg).reused


def test_content_hash_sees_every_byte(tmp_path):
    from pipeline.engine.ingest import content_hash

    p = tmp_path / "f.bin"
    data = bytearray(np.random.default_rng(0).bytes(3 * (1 << 22) + 17))
    p.write_bytes(data)
    h0 = content_hash(p)
    for pos in (0, 70_000, 1 << 22, len(data) - 1):
        data[pos] ^= 0x01
        p.write_bytes(data)
        assert content_hash(p) != h0, pos
        data[pos] ^= 0x01
    p.write_bytes(data)
    assert content_hash(p) == h0


@pytest.mark.parametrize("kind", ["ascii", "las"])
def test_a_coordinate_beyond_the_output_frame_fails_at_ingest(tmp_path, kind):
    """Defect 4: one point at 1e12 was found only by the LAZ writer at the end of the job."""
    rng = np.random.default_rng(0)
    xyz = rng.uniform(0, 10, (500, 3))
    if kind == "ascii":
        xyz[17] = (1e12, 5.0, 5.0)
        src = tmp_path / "a.txt"
        np.savetxt(src, xyz, fmt="%.6f")
        inputs = [src]
        match = r"x = 1e\+12 does not fit the output's LAS frame \(\[ingest\] ascii_scale"
    else:  # a second scan in a frame far from the first one's (scale 1 mm, offset 0)
        a = write_las(tmp_path / "a.las", xyz)
        far = xyz + np.array([1e7, 0.0, 0.0])
        b = write_las(tmp_path / "b.las", far)
        inputs = [a, b]
        match = r"b\.las: x = 1e\+07 does not fit .* first LAS input"
    with pytest.raises(InputError, match=match):
        ingest(inputs, tmp_path / "tiles.zarr", _cfg())
    assert not (tmp_path / "tiles.zarr").exists()  # before the store is made


# ------------------------------------------------------------ block planning (issue 20)
def _block_max(grid, counts, b):
    from dataclasses import replace

    g = replace(grid, bx=b, by=b)
    ix, iy = grid.ordinal_cells()
    cell = np.zeros((grid.ny, grid.nx))
    cell[iy, ix] = counts
    sums = np.add.reduceat(
        np.add.reduceat(cell, np.arange(0, g.ny, b), 0), np.arange(0, g.nx, b), 1
    )
    return sums.max(), np.count_nonzero(sums)


def test_auto_block_splits_a_small_job_and_evens_the_side():
    from pipeline.engine.ingest import auto_block
    from pipeline.engine.tiling import make_grid

    g = make_grid((0.0, 0.0, 400.0, 400.0), divisions=400, block=1)
    # 110 k points: about 4 blocks (of >= 25 k points), the side evened out (200, not 327 + 73)
    assert auto_block(g, 110_000, 150_000, 2.0) == 200
    # a large job keeps block_points per block: sqrt(150 k / density) = 122 m -> 4 per row
    assert auto_block(g, 1_600_000, 150_000, 2.0) == 100
    # never below four halos
    assert auto_block(g, 10**9, 150_000, 2.0) == 8


def test_balanced_block_breaks_up_a_station_hotspot():
    from pipeline.engine.ingest import balanced_block
    from pipeline.engine.tiling import make_grid

    rng = np.random.default_rng(0)
    g = make_grid((0.0, 0.0, 120.0, 120.0), divisions=400, block=80)
    # a tripod scan: most points within a few metres of a station 3 m inside block 0
    r = rng.exponential(4.0, 200_000) + 0.3
    a = rng.uniform(0, 2 * np.pi, r.size)
    x = np.clip(21 + r * np.cos(a), 0, 119.9)
    y = np.clip(21 + r * np.sin(a), 0, 119.9)
    x = np.r_[x, rng.uniform(0, 120, 50_000)]
    y = np.r_[y, rng.uniform(0, 120, 50_000)]
    counts = np.bincount(g.division_ordinal(x, y), minlength=g.n_divisions)
    b = balanced_block(g, counts, 2.0)
    assert b >= int(np.ceil(4 * 2.0 / g.dx))  # at least four halos wide
    m0, _ = _block_max(g, counts, 80)
    m1, _ = _block_max(g, counts, b)
    assert m1 < 0.75 * m0, (b, m0, m1)
    assert balanced_block(g, counts, 2.0) == b  # the points decide, nothing else


def test_balanced_block_keeps_the_side_of_uniform_points():
    from pipeline.engine.ingest import balanced_block
    from pipeline.engine.tiling import make_grid

    g = make_grid((0.0, 0.0, 100.0, 100.0), divisions=100, block=25)
    counts = np.full(g.n_divisions, 100)
    assert balanced_block(g, counts, 2.0) == 25
    assert balanced_block(g, np.zeros(g.n_divisions, np.int64), 2.0) == 25
