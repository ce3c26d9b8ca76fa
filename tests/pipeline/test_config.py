import math
import tomllib
from pathlib import Path

import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from pipeline.config import (
    DEFAULT_CHAIN,
    STAGE_NAMES,
    GridConfig,
    JobConfig,
    MCRFConfig,
    PlanesConfig,
    RansacConfig,
    default_toml,
    load_config,
    sections,
)
from pipeline.engine.stages import STAGES
from pipeline.errors import ConfigError
from workers.mcrf import MCRFParams
from workers.params import Valid

ROOT = Path(__file__).resolve().parents[2]
DEFAULT = ROOT / "configs" / "default.toml"


# ------------------------------------------------------------------ one declaration per key
def test_default_toml_is_written_from_the_declarations():
    assert DEFAULT.read_text() == default_toml(), (
        "configs/default.toml differs from the declarations: regenerate it with "
        "`urbanmodel config > configs/default.toml`"
    )


def test_default_toml_gives_the_declared_defaults():
    assert load_config(DEFAULT) == JobConfig()
    data = tomllib.loads(DEFAULT.read_text())
    for name, sec in sections().items():
        decl = {d.name: d for d in sec.declarations()}
        for key, value in data.get(name, {}).items():
            assert key in decl, f"[{name}] {key} is in default.toml but declared nowhere"
            d = decl[key]
            want = list(d.default) if isinstance(d.default, tuple) else d.default
            assert value == want, f"[{name}] {key}: TOML {value!r}, declared {want!r}"


def test_every_key_is_documented_and_in_the_toml():
    text = DEFAULT.read_text()
    data = tomllib.loads(text)
    for name, sec in sections().items():
        for d in sec.declarations():
            assert d.doc.strip(), f"[{name}] {d.name} has no doc"
            assert d.source.strip(), f"[{name}] {d.name} names no thesis source"
            assert isinstance(d.valid, Valid)
            if d.default is None:
                assert f"\n# {d.name} =" in text, f"[{name}] {d.name} missing from the TOML"
            else:
                assert d.name in data[name], f"[{name}] {d.name} missing from the TOML"


def test_stage_names_are_the_registry():
    assert set(STAGE_NAMES) == set(STAGES)
    assert set(DEFAULT_CHAIN) <= set(STAGES)


def test_urbanmodel_config_prints_the_defaults(capsys):
    from pipeline.cli import main

    assert main(["config"]) == 0
    assert capsys.readouterr().out == DEFAULT.read_text()


# ------------------------------------------------------------------ random valid configs
def _values(v: Valid) -> st.SearchStrategy:
    if v.kind == "bool":
        s: st.SearchStrategy = st.booleans()
    elif v.kind == "choice":
        s = st.sampled_from(v.choices)
    elif v.kind == "str":
        return st.just("auto")  # free text keys have their own checks (paths, addresses)
    elif v.kind == "list":
        assert v.item is not None
        s = st.lists(_values(v.item), min_size=v.min_len or 0, max_size=v.max_len or 4)
    elif v.kind == "int":
        lo = v.lo if isinstance(v.lo, int) else 0
        hi = v.hi if isinstance(v.hi, int) else lo + 1000
        s = st.integers(lo, min(hi, lo + 10_000))
    else:
        lo = float(v.lo) if isinstance(v.lo, int | float) else -1e3
        hi = float(v.hi) if isinstance(v.hi, int | float) else lo + 1e3
        s = st.floats(lo, hi, exclude_min=v.lo_open, exclude_max=v.hi_open, allow_nan=False)
    return st.none() | s if v.nullable else s


@st.composite
def job_configs(draw):
    d = {"seed": draw(st.integers(0, 2**63 - 1))}
    for name, sec in sections().items():
        keys = [k for k in sec.declarations() if k.valid.kind != "str" and name != "graph"]
        chosen = draw(st.lists(st.sampled_from(keys), unique_by=lambda k: k.name, max_size=4)) \
            if keys else []  # fmt: skip
        table = {}
        for k in chosen:
            v = draw(_values(k.valid))
            if v is not None:
                table[k.name] = v
        d[name] = table
    try:
        return JobConfig.from_dict(d)
    except ConfigError:  # a rule between keys (k_threshold >= k0, ...)
        assume(False)


@given(cfg=job_configs())
@settings(
    max_examples=60,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
)
def test_dict_and_toml_round_trip(cfg, tmp_path_factory):
    assert JobConfig.from_dict(cfg.to_dict()) == cfg
    p = tmp_path_factory.mktemp("cfg") / "c.toml"
    p.write_text(cfg.to_toml())
    assert load_config(p) == cfg


def test_precedence_defaults_file_flags(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text("[grid]\ndivisions = 200\nhalo = 1.5\n")
    cfg = load_config(p, {"grid.halo": 0.5, "grid.block": None})
    assert cfg.grid.divisions == 200 and cfg.grid.halo == 0.5 and cfg.grid.block == 0


# ------------------------------------------------------------------ one message format
@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("[grid]\ndivisions = 0\n", r"\[grid\] divisions = 0 is out of range; valid: an integer 1..4096"),
        ("[grid]\nhalo = -1\n", r"\[grid\] halo = -1 is out of range; valid: a number >= 0"),
        ("[grid]\nhalo = 'wide'\n", r"\[grid\] halo = 'wide' is out of range; valid: a number"),
        ("[grid]\nsize = 3\n", r"\[grid\] unknown key\(s\) \['size'\]; valid keys"),
        ("[gird]\n", r"unknown config section\(s\) \['gird'\]"),
        ("[graph]\nstages = ['division_stats', 'magic']\n",
         r"\[graph\] stages = \['division_stats', 'magic'\] is out of range; valid: a list"),
        ("[graph]\nscheduler = 'localhost'\n", "tcp://HOST:PORT"),
        ("[ingest]\nascii_columns = ['x', 'y', 'w']\n", r"\[ingest\] ascii_columns = \['x', 'y', 'w'\]"),
        ("[ingest]\nascii_columns = ['x', 'y', 'r']\n", "needs x, y and z"),
        ("seed = -3\n", r"\[job\] seed = -3 is out of range"),
        ("[grid\n", "not valid TOML"),
        ("[graph]\nmemory_limit = 'lots'\n", r"\[graph\] memory_limit = 'lots' is not a size"),
        ("[mcrf]\nslab_cells = [-0.5]\n", r"\[mcrf\] slab_cells = \[-0.5\] is out of range; valid"),
        ("[mcrf]\nslab_cells = ['a']\n", r"\[mcrf\] slab_cells = \['a'\] is out of range"),
        ("[mcrf]\nslab_heights = 1.0\n", r"\[mcrf\] slab_heights = 1.0 is out of range; valid: a list"),
        ("[mcrf]\ncolumn_cells = [true]\n", r"\[mcrf\] column_cells = \[True\]"),
        ("[mcrf]\nspin_scales = [2]\n", r"\[mcrf\] spin_scales = \[2\] is out of range; valid: a list"),
        ("[mcrf]\nbp_iterations = 0\n", r"\[mcrf\] bp_iterations = 0 is out of range"),
        ("[mcrf]\nm_inference = 99\n", r"\[mcrf\] m_inference = 99 is out of range"),
        ("[ransac]\nvoxel_fraction = 2\n", r"\[ransac\] voxel_fraction = 2 is out of range"),
        ("[ransac]\ntau_factor = 0\n", r"\[ransac\] tau_factor = 0 is out of range"),
        ("[planes]\npcm_eta = -1\n", r"\[planes\] pcm_eta = -1 is out of range"),
        ("[planes]\nsweeps = 0\n", r"\[planes\] sweeps = 0 is out of range"),
        ("[supervoxels]\nk0 = 1\n", r"\[supervoxels\] k0 = 1 is out of range; valid: an integer 2..256"),
        ("[features]\nk = 1\n", r"\[features\] k = 1 is out of range"),
        ("[ingest]\nextra_points = 'drop'\n", r"extra_points = 'drop' is out of range; valid: \"error\" or \"header\""),
        ("[output]\nraster_cell = 0.01\n", r"\[output\] raster_cell = 0.01 is out of range; valid: 0 or 0.05"),
        ("[recording]\nsupervoxel_region = [1, 2, 0, 3]\n", r"\[recording\] supervoxel_region = \[1.0, 2.0, 0.0, 3.0\]"),
    ],
)  # fmt: skip
def test_bad_values_name_key_value_and_range(tmp_path, text, match):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=match) as ei:
        load_config(p)
    for cls in ("Params", "Config(", "RansacParams", "MCRFParams", "HansenParams", "PcmParams"):
        assert cls not in str(ei.value), f"a class name leaks into the message: {ei.value}"


def test_missing_config_file(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "nope.toml")


def test_sections_hold_the_workers_objects():
    cfg = JobConfig().replace(**{"ransac.tau_factor": 2.0, "planes.nu": 0.0, "mcrf.m": 5})
    assert cfg.ransac.params.tau_factor == 2.0
    assert cfg.planes.igmm.nu == 0.0 and cfg.planes.igmm_params().model == "modified"
    assert cfg.mcrf.params.m == 5
    assert PlanesConfig.from_dict({"method": "plain"}).igmm_params().model == "plain"
    assert RansacConfig.from_dict({"voxel_fraction": 0.5}).hansen.min_fraction == 0.5


def test_ransac_sigma_falls_back_to_the_supervoxels_one():
    cfg = JobConfig().replace(**{"supervoxels.sigma": 0.02})
    assert cfg.ransac_params().sigma == 0.02 and cfg.hansen_params().ransac.sigma == 0.02
    cfg = cfg.replace(**{"ransac.sigma": 0.005})
    assert cfg.ransac_params().sigma == 0.005 and cfg.hansen_params().ransac.sigma == 0.005


def test_inference_keys_apply_over_a_stored_model():
    stored = MCRFParams.from_dict(
        {"m_inference": 2, "local_term": "mid", "scales": [5], "crf": {"bp_iterations": 3}}
    )
    sec = MCRFConfig.from_dict({"m_inference": 6, "local_term": "mean", "bp_iterations": 9,
                                "bp_damping": 0.25, "model": "lr", "scales": [7]})  # fmt: skip
    got = sec.inference_params(stored)
    assert got.m_inference == 6 and got.local_term == "mean" and got.model == "lr"
    assert got.crf.bp_iterations == 9 and got.crf.bp_damping == 0.25
    assert got.scales == (5,), "a training key keeps the model's value"
    assert MCRFConfig().inference_params(stored).model == stored.model  # "" = the file's own
    assert set(MCRFConfig.inference_keys()) == {
        "model", "m_inference", "local_term", "bp_iterations", "bp_damping", "refine",
        "refine_margin", "refine_boundary", "refine_mixed", "refine_linear", "refine_weight",
        "refine_ring",
    }  # fmt: skip
    # the refinement's keys apply over a model file's values, so any model runs with it
    ref = MCRFConfig.from_dict({"refine": False, "refine_weight": 0.5}).inference_params(stored)
    assert not ref.refinement.refine and ref.refinement.refine_weight == 0.5
    assert MCRFConfig().inference_params(ref).refinement.refine  # on by default
    conflicts = sec.training_conflicts(stored)
    assert conflicts == ["scales = [7] (the model's: [5])"]
    assert MCRFConfig().training_conflicts(stored) == []  # defaults never conflict


def test_grid_section_is_frozen_and_checked():
    g = GridConfig(divisions=10)
    with pytest.raises(AttributeError):
        g.divisions = 3  # type: ignore[misc]
    with pytest.raises(ConfigError, match=r"\[grid\] halo = nan"):
        GridConfig(halo=math.nan)
