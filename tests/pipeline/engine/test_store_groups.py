"""The job-wide groups of tiles.zarr (pipeline/engine/store.py): written and read back
through TileStore only (divisions/, supervoxels/, patches/, planes/, rasters/)."""

import numpy as np
import pytest
from conftest import write_las

from pipeline.config import JobConfig
from pipeline.engine.ingest import ingest, open_sources


@pytest.fixture
def store(tmp_path):
    rng = np.random.default_rng(1)
    p = write_las(tmp_path / "s.las", rng.uniform(0, 20, (500, 3)))
    cfg = JobConfig().replace(**{"grid.divisions": 4, "grid.block": 2})
    return ingest([p], tmp_path / "t.zarr", cfg, sources=open_sources([p], cfg)).store


def test_arrays_groups_and_attributes_round_trip(store):
    assert not store.has_group("planes")
    assert store.group_arrays("planes") is None and store.read_group("planes") is None
    assert store.read_array("rasters/dtm") is None
    normal = np.random.default_rng(2).normal(size=(7, 3))
    store.write_array("planes/normal", normal, chunks=(4, 3))
    store.write_array("planes/id", np.arange(7), chunks=(7,))
    store.update_group_attrs("planes", {"summary": {"planes": 7}})
    assert store.has_group("planes") and sorted(store.group_arrays("planes")) == ["id", "normal"]
    got = store.read_group("planes")
    np.testing.assert_array_equal(got["normal"], normal)
    np.testing.assert_array_equal(store.read_group("planes", ("id",))["id"], np.arange(7))
    assert set(store.read_group("planes", ("id",))) == {"id"}
    with pytest.raises(KeyError):
        store.read_group("planes", ("nothing",))
    z = np.arange(12, dtype=np.float64).reshape(3, 4)
    store.write_array("rasters/dtm", z, chunks=(3, 4), dtype="float32", attrs={"cell": 0.5})
    back, attrs = store.read_array("rasters/dtm")
    assert back.dtype == np.float32 and attrs == {"cell": 0.5}
    np.testing.assert_array_equal(back, z)
    store.write_array("planes/id", np.arange(3), chunks=(3,))  # replaced whole
    assert store.read_group("planes")["id"].tolist() == [0, 1, 2]
    store.remove_group("planes")
    store.remove_group("planes")  # absent: nothing to do
    assert not store.has_group("planes")


def test_created_array_is_filled_in_parts_and_block_array_info(store):
    arr = store.create_array("supervoxels/id", shape=(10,), dtype=np.int64, chunks=(4,))
    arr[0:4] = np.arange(4)
    arr[4:10] = np.arange(4, 10)
    np.testing.assert_array_equal(store.read_group("supervoxels")["id"], np.arange(10))
    b = store.point_blocks()[0][0]
    store.write_block(b, {"sv_normal": np.zeros((5, 3), np.float32)}, {"state": "done"})
    assert store.block_array_info(b, "sv_normal") == ((5, 3), np.dtype(np.float32))
