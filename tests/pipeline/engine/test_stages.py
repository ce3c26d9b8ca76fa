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
from workers.refine import RefineParams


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


def test_a_stage_s_extras_must_come_from_an_earlier_stage(monkeypatch):
    # a stage that provides the supervoxel field but does not hand the super-voxels on
    monkeypatch.setitem(STAGES, "fake_sv", Stage("fake_sv", ("xyz",), ("supervoxel",), dict))
    with pytest.raises(StageError, match=r"'mcrf' needs \['supervoxels'\], which no earlier"):
        check_chain(["fake_sv", "mcrf"], ["xyz"])
    run, _ = check_chain(["supervoxels", "mcrf"], ["xyz"])
    assert [s.name for s in run] == ["supervoxels", "mcrf"]


# ------------------------------------------------------------------ inference-time keys
@pytest.fixture(scope="module")
def block():
    """A small block of the synthetic city (with RGB), core only."""
    from pipeline.sim import SceneConfig, simulate_city_block

    scan = simulate_city_block(SceneConfig(n_points=30_000, seed=5))
    keep = np.abs(scan.xyz[:, 0]) < 12
    xyz = scan.xyz[keep]
    g = Grid(-15.0, -70.0, 30.0, 140.0, 1, 1, 1, 1)
    return xyz, scan.rgb[keep], g


def _probabilities(block, overrides):
    from pipeline.config import JobConfig
    from pipeline.engine.graph import stage_params

    xyz, rgb, g = block
    cfg = JobConfig().replace(**overrides)
    names = ["normalised_rgb", "supervoxels", "features", "mcrf"]
    stages, _ = check_chain(names, ["xyz", "rgb"])
    n = xyz.shape[0]
    ctx = BlockContext(
        block=0, grid=g, n_core=n,
        fields={"xyz": xyz, "rgb": rgb, "core": np.ones(n, bool),
                "division": np.zeros(n, np.int64), "pid": np.arange(n)},
        rng=np.random.default_rng(0), params=stage_params(cfg, ["xyz", "rgb"]),
    )  # fmt: skip
    out = run_chain(stages, ctx)
    # the super-voxel marginals and the labels (the refinement changes the labels only)
    return out["sv_probability"], out["label"]


#: the refinement's keys are tested with it on (``mcrf.refine`` itself against off)
REFINE_ON = {"mcrf.refine": True}
INFERENCE_OVERRIDES = [
    ({}, {"mcrf.model": "lr"}),
    ({}, {"mcrf.m_inference": 2}),
    ({}, {"mcrf.local_term": "mid"}),
    ({}, {"mcrf.bp_iterations": 2}),
    ({}, {"mcrf.bp_damping": 0.0}),
    ({"mcrf.refine": False}, {"mcrf.refine": True}),
    (REFINE_ON, {"mcrf.refine_margin": 1.0}),
    (REFINE_ON, {"mcrf.refine_boundary": not RefineParams().refine_boundary}),
    (REFINE_ON, {"mcrf.refine_mixed": not RefineParams().refine_mixed}),
    (REFINE_ON, {"mcrf.refine_linear": 0.5}),
    (REFINE_ON, {"mcrf.refine_weight": 20.0}),
    (REFINE_ON, {"mcrf.refine_ring": not RefineParams().refine_ring}),
]


@pytest.mark.parametrize(
    ("base_keys", "override"), INFERENCE_OVERRIDES, ids=lambda o: next(iter(o), "default")
)
def test_each_inference_time_key_changes_the_result(block, base_keys, override):
    from pipeline.config import MCRFConfig

    assert next(iter(override)).split(".")[1] in MCRFConfig.inference_keys()
    base = _probabilities(block, base_keys)
    again = _probabilities(block, base_keys)
    for a, b in zip(base, again, strict=True):  # the same config and seed: the same result
        np.testing.assert_array_equal(a, b)
    got = _probabilities(block, {**base_keys, **override})
    assert got[1].shape == base[1].shape
    same = got[0].shape == base[0].shape and np.array_equal(got[0], base[0])
    assert not (same and np.array_equal(got[1], base[1])), f"{override} changed nothing"


def test_every_inference_time_key_is_tested():
    from pipeline.config import MCRFConfig

    tested = {next(iter(o)).split(".")[1] for _, o in INFERENCE_OVERRIDES}
    assert set(MCRFConfig.inference_keys()) == tested
