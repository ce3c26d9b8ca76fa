"""Ingest on the Dask cluster (pipeline.engine.ingest_cluster, issue 22 item 1)."""

import itertools
import struct

import numpy as np
import pytest
from conftest import write_las
from test_ingest import _cfg, _check_store

from pipeline.engine.ingest import ingest
from pipeline.engine.ingest_cluster import Piece, division_counts, piece_starts, plan_pieces
from pipeline.engine.store import TileStore
from pipeline.engine.tiling import make_grid
from pipeline.errors import InputError
from pipeline.io.readers import LasSource


def _inputs(tmp_path, rng, *, laz=False):
    xyzs, paths = [], []
    for i, n in enumerate((23_456, 11_111, 31_000)):
        # a dense hot spot and a sparse spread, so divisions have very different counts
        hot = rng.normal(30, 2, (n // 2, 3))
        far = rng.uniform(0, 100, (n - n // 2, 3))
        xyz = np.round(np.concatenate([hot, far])[rng.permutation(n)], 3)
        lab = rng.integers(0, 7, n).astype(np.uint8)
        rgb = rng.integers(0, 65535, (n, 3)).astype(np.uint16)
        ext = "laz" if laz and i != 1 else "las"
        paths.append(write_las(tmp_path / f"s{i}.{ext}", xyz, rgb=rgb, classification=lab))
        xyzs.append(xyz)
    return paths, xyzs


def _same_store(a: TileStore, b: TileStore) -> None:
    assert a.grid == b.grid
    np.testing.assert_array_equal(a.offsets(), b.offsets())
    assert a.fields == b.fields
    for f in a.fields:
        np.testing.assert_array_equal(
            a.read_range(f, 0, a.n_points), b.read_range(f, 0, b.n_points), err_msg=f
        )


@pytest.mark.parametrize("laz", [False, True])
def test_cluster_ingest_writes_the_drivers_store(tmp_path, rng, dask_client, laz):
    """Pieces of 10 k records (LAZ pieces entered by seeking), 4 k-point shards: the
    cluster's store equals the driver's in every array, and holds every point once."""
    paths, xyzs = _inputs(tmp_path, rng, laz=laz)
    cfg = _cfg(divisions=20, block=4, chunk=10_000, shard=4096)
    ref = ingest(paths, tmp_path / "a.zarr", cfg).store
    on = ingest(
        paths,
        tmp_path / "b.zarr",
        cfg.replace(**{"ingest.on_cluster": "always"}),
        client=dask_client,
    ).store
    assert on.attrs["ingest"]["on_cluster"] is True
    assert ref.attrs["ingest"]["on_cluster"] is False
    assert on.attrs["ingest"]["rounds"]["pieces"] == 3 + 2 + 4
    _same_store(ref, on)
    _check_store(on, xyzs)
    assert not on.has_group("staging")


def test_cluster_ingest_balances_blocks_like_the_driver(tmp_path, rng, dask_client):
    """An auto-sized job big enough to be balanced: the same block side as the
    driver's in-memory path (both balance on the division counts)."""
    paths, _ = _inputs(tmp_path, rng)
    cfg = _cfg(divisions=40, block=0, chunk=10_000, shard=4096).replace(
        **{"grid.block_points": 10_000}
    )
    ref = ingest(paths, tmp_path / "a.zarr", cfg).store
    on = ingest(
        paths,
        tmp_path / "b.zarr",
        cfg.replace(**{"ingest.on_cluster": "always"}),
        client=dask_client,
    ).store
    _same_store(ref, on)


def test_cluster_ingest_with_wrong_header_bounds_counts_again(tmp_path, rng, dask_client):
    xyz = np.round(rng.uniform(0, 100, (25_000, 3)), 3)
    p = write_las(tmp_path / "bad_hdr.las", xyz)
    raw = bytearray(p.read_bytes())
    struct.pack_into("<d", raw, 179, 50.0)  # max X
    struct.pack_into("<d", raw, 195, 50.0)  # max Y
    p.write_bytes(bytes(raw))
    cfg = _cfg(divisions=20, chunk=10_000).replace(**{"ingest.on_cluster": "always"})
    store = ingest([p], tmp_path / "t.zarr", cfg, client=dask_client).store
    _check_store(store, [xyz])
    _, _, x1, y1 = store.grid.extent
    assert x1 >= xyz[:, 0].max() and y1 >= xyz[:, 1].max()


def test_a_truncated_input_is_named_by_the_task(tmp_path, rng, dask_client):
    xyz = np.round(rng.uniform(0, 100, (25_000, 3)), 3)
    p = write_las(tmp_path / "cut.las", xyz, point_format=6)
    p.write_bytes(p.read_bytes()[: -30 * 1000])  # 1,000 records short of its header
    cfg = _cfg(divisions=20, chunk=10_000).replace(**{"ingest.on_cluster": "always"})
    with pytest.raises(InputError, match=r"cut\.las"):
        ingest([p], tmp_path / "t.zarr", cfg, client=dask_client)
    assert (
        not (tmp_path / "t.zarr" / "zarr.json").exists()
        or not TileStore.open(tmp_path / "t.zarr").complete
    )


def test_auto_ingests_on_a_scheduler_of_ones_own_from_cluster_points(tmp_path, rng, dask_client):
    """auto: the driver on a local cluster and below cluster_points; a [graph]
    scheduler's workers from cluster_points on; ASCII inputs always on the driver."""
    paths, _ = _inputs(tmp_path, rng)
    store = ingest(paths, tmp_path / "a.zarr", _cfg(), client=dask_client).store
    assert store.attrs["ingest"]["on_cluster"] is False  # no [graph] scheduler
    remote = _cfg().replace(**{"graph.scheduler": dask_client.scheduler.address})
    store = ingest(paths, tmp_path / "b.zarr", remote, client=dask_client).store
    assert store.attrs["ingest"]["on_cluster"] is False  # 65 k < 8 M points
    small = remote.replace(**{"ingest.cluster_points": 60_000})
    store = ingest(paths, tmp_path / "c.zarr", small, client=dask_client).store
    assert store.attrs["ingest"]["on_cluster"] is True
    never = small.replace(**{"ingest.on_cluster": "never"})
    store = ingest(paths, tmp_path / "d.zarr", never, client=dask_client).store
    assert store.attrs["ingest"]["on_cluster"] is False
    txt = tmp_path / "a.xyz"
    np.savetxt(txt, np.round(rng.uniform(0, 10, (500, 3)), 3), fmt="%.3f")
    cfg = _cfg().replace(**{"ingest.on_cluster": "always"})
    store = ingest([paths[0], txt], tmp_path / "e.zarr", cfg, client=dask_client).store
    assert store.attrs["ingest"]["on_cluster"] is False


# ----------------------------------------------------------------- the plan
def test_plan_pieces_covers_every_record_once(tmp_path, rng):
    paths, _ = _inputs(tmp_path, rng)
    srcs = [LasSource(p) for p in paths]
    pieces = plan_pieces(srcs, 10_000)
    for si, s in enumerate(srcs):
        mine = [p for p in pieces if p.source == si]
        assert mine[0].first == 0 and mine[-1].stop == s.info.count
        assert all(a.stop == b.first for a, b in itertools.pairwise(mine))
        assert all(0 < p.n <= 10_000 for p in mine)


def test_piece_starts_keep_input_order_inside_a_division():
    """Two pieces in two divisions: the first piece's points of a division come first."""
    grid = make_grid((0, 0, 2, 1), divisions=None, division_size=1.0, block=1)
    per = [(np.array([0, 1]), np.array([3, 1])), (np.array([0]), np.array([2]))]
    counts, ord_of_cell = division_counts(per, grid)
    assert ord_of_cell[0] == 0 and ord_of_cell[1] == 1  # block side 1: ordinal = row-major
    np.testing.assert_array_equal(counts[:2], [5, 1])
    assert counts[2:].sum() == 0
    offsets = np.r_[0, np.cumsum(counts)]
    (d0, s0), (d1, s1) = piece_starts(per, ord_of_cell, offsets)
    np.testing.assert_array_equal(d0, [0, 1])
    np.testing.assert_array_equal(s0, [0, 5])
    np.testing.assert_array_equal(d1, [0])
    np.testing.assert_array_equal(s1, [3])
    assert Piece(0, 5, 9).n == 4


def test_an_input_the_workers_cannot_see_is_named(tmp_path, rng, dask_client):
    """A worker without the file (no shared file system): one error naming it, the host
    and the way out; a file of another size there is named too."""
    from pipeline.engine.ingest_cluster import count_piece

    paths, _ = _inputs(tmp_path, rng)
    src = LasSource(paths[0])
    grid = make_grid((0, 0, 100, 100), divisions=20, division_size=None, block=4).to_dict()
    gone = Piece(0, 0, 100, size=src.info.path.stat().st_size)
    paths[0].rename(tmp_path / "moved.las")
    with pytest.raises(InputError, match=r"s0\.las: not readable on the worker.*cluster_points"):
        dask_client.submit(count_piece, src, gone, grid, 100, pure=False).result()
    src1 = LasSource(paths[1])
    wrong = Piece(0, 0, 100, size=src1.info.path.stat().st_size + 1)
    with pytest.raises(InputError, match=r"s1\.las: \d+ bytes on the worker"):
        dask_client.submit(count_piece, src1, wrong, grid, 100, pure=False).result()
