"""Tests of the scene parameters (pipeline.sim.config): declarations, errors, round trip."""

from __future__ import annotations

from typing import Any

import pytest

from pipeline.errors import ConfigError
from pipeline.sim import SceneConfig, simulate_city_block
from workers.params import Params


def test_config_round_trip() -> None:
    cfg = SceneConfig(n_points=12_345, origin=(1.0, 2.0, 3.0), pedestrians=True, seed=9)
    d = cfg.to_dict()
    assert d["origin"] == [1.0, 2.0, 3.0]
    assert SceneConfig.from_dict(d) == cfg
    assert SceneConfig.from_dict(SceneConfig().to_dict()) == SceneConfig()
    assert cfg.n_times == 2 and SceneConfig().n_times == 1
    assert SceneConfig(scans_per_station=3).n_times == 3
    rnd = SceneConfig(layout="random", layout_seed=5, seed=9)
    assert SceneConfig.from_dict(rnd.to_dict()) == rnd
    assert rnd.effective_layout_seed == 5 and cfg.effective_layout_seed == 9
    assert SceneConfig().layout == "fixed" and SceneConfig().layout_seed is None


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("n_points", 10),
        ("n_points", 1.5e5 + 0.5),
        ("n_points", True),
        ("stations", 0),
        ("stations", 10),
        ("range_noise", -0.01),
        ("range_noise", float("nan")),
        ("max_range", 0.0),
        ("pedestrians", "yes"),
        ("origin", (0.0, 0.0)),
        ("origin", (0.0, float("inf"), 0.0)),
        ("seed", -1),
        ("layout", "curvy"),
        ("layout", 1),
        ("layout_seed", -1),
        ("layout_seed", 1.5),
        ("scans_per_station", 0),
        ("n_pedestrians", 0),
        ("station_height", 10.0),
        ("elevation_min", -95.0),
        ("crown_density", 0.0),
        ("window_depth", 5.0),
        ("ground_slope", (0.5, 0.0)),
        ("colour_noise", 2.0),
        ("chunk_rays", 5),
    ],
)
def test_bad_config_names_field(field: str, value: Any) -> None:
    kw: dict[str, Any] = {field: value}
    with pytest.raises(ConfigError, match=field):
        SceneConfig(**kw)
    with pytest.raises(ConfigError, match=field):
        simulate_city_block(**kw)


def test_bad_config_other_errors() -> None:
    with pytest.raises(ConfigError, match="elevation_max"):
        SceneConfig(elevation_min=10.0, elevation_max=5.0)
    with pytest.raises(ConfigError, match="bogus"):
        simulate_city_block(bogus=1)
    with pytest.raises(ConfigError, match="bogus"):
        SceneConfig.from_dict({"bogus": 1})
    with pytest.raises(ConfigError):
        simulate_city_block("not a config")  # type: ignore[arg-type]


def test_declared_once_with_the_shared_helper() -> None:
    assert issubclass(SceneConfig, Params) and SceneConfig.SECTION == "scene"
    decl = SceneConfig.declarations()
    assert [d.name for d in decl] == list(SceneConfig().to_dict())
    for d in decl:
        assert d.section == "scene" and d.doc and d.source, d.name
        assert d.valid.check("scene", d.name, d.default) == d.default  # defaults are valid


def test_errors_read_the_shared_format() -> None:
    with pytest.raises(ConfigError) as exc:
        SceneConfig(n_points=10)
    assert str(exc.value) == (
        "[scene] n_points = 10 is out of range; valid: an integer 1000..100000000"
    )
    with pytest.raises(ConfigError, match=r"\[scene\] origin = \[0.0, 0.0\] is out of range"):
        SceneConfig(origin=(0.0, 0.0))  # type: ignore[arg-type]
    with pytest.raises(
        ConfigError,
        match=r"elevation_max = 5.0 is out of range; valid: a number > elevation_min = 10.0",
    ):
        SceneConfig(elevation_min=10.0, elevation_max=5.0)
    with pytest.raises(ConfigError, match=r"\[scene\] unknown key\(s\) \['bogus'\]"):
        simulate_city_block(bogus=1)


def test_values_are_normalised() -> None:
    cfg = SceneConfig(n_points=20_000.0, station_height=2, origin=[1, 2, 3])  # type: ignore[arg-type]
    assert cfg.n_points == 20_000 and isinstance(cfg.n_points, int)
    assert cfg.station_height == 2.0 and isinstance(cfg.station_height, float)
    assert cfg.origin == (1.0, 2.0, 3.0)
    assert SceneConfig.from_dict({"ground_slope": [0.0, 0.001]}).ground_slope == (0.0, 0.001)
