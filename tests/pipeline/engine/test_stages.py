import numpy as np
import pytest

from pipeline.engine.stages import (
    STAGES,
    BlockContext,
    Stage,
    check_chain,
    empty_context,
    run_chain,
)
from pipeline.engine.tiling import Grid
from pipeline.errors import StageError


def test_chain_skips_stages_whose_inputs_are_absent():
    run, skipped = check_chain(["division_stats", "normalised_rgb"], ["xyz", "source", "index"])
    assert [s.name for s in run] == ["division_stats"]
    assert skipped == {"normalised_rgb": "the inputs have no rgb"}


def test_chain_rejects_unknown_stage_and_unprovided_needs(monkeypatch):
    with pytest.raises(StageError, match="unknown stage 'nope'"):
        check_chain(["nope"], ["xyz"])
    monkeypatch.setitem(STAGES, "needs_nrgb", Stage("needs_nrgb", ("nrgb",), (), lambda c: {}))
    with pytest.raises(StageError, match=r"needs \['nrgb'\], which no earlier stage"):
        check_chain(["needs_nrgb", "normalised_rgb"], ["xyz", "rgb"])
    run, _ = check_chain(["normalised_rgb", "needs_nrgb"], ["xyz", "rgb"])
    assert [s.name for s in run] == ["normalised_rgb", "needs_nrgb"]


def test_dry_run_on_an_empty_block_and_core_only_outputs():
    g = Grid(0, 0, 1, 1, 4, 4, 2, 2)
    stages, _ = check_chain(["division_stats", "normalised_rgb"], ["xyz", "rgb"])
    out = run_chain(stages, empty_context(g, ["xyz", "rgb"]))
    assert out["nrgb"].shape == (0, 3) and out["division_count"].tolist() == [0, 0, 0, 0]
    # 3 core points and 2 halo points: outputs keep the 3
    xyz = np.array([[0.5, 0.5, 0], [1.5, 0.5, 0], [0.5, 1.5, 0], [2.5, 0.5, 0], [0.5, 2.5, 0]])
    ctx = BlockContext(
        block=0,
        grid=g,
        n_core=3,
        fields={
            "xyz": xyz,
            "core": np.array([1, 1, 1, 0, 0], bool),
            "division": g.division_ordinal(xyz[:, 0], xyz[:, 1]),
            "rgb": np.full((5, 3), 7, np.uint16),
        },
        rng=np.random.default_rng(0),
    )
    out = run_chain(stages, ctx)
    assert out["nrgb"].shape == (3, 3) and ctx.fields["nrgb"].shape == (5, 3)
    assert out["division_count"].tolist() == [1, 1, 1, 0]
    assert out["division_density"].tolist() == [1.0, 1.0, 1.0, 0.0]
