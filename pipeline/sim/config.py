"""The parameters of the synthetic city-block scan, declared once (``[scene]``).

:class:`SceneConfig` is a :class:`workers.params.Params`: every field is a
:func:`~workers.params.param` declaration with its default, valid values, unit
and source, validated on construction. The pipeline's callers catch
:class:`~pipeline.errors.ConfigError` for a bad configuration (``urbanmodel
demo`` exits 2 on it), so the shared :class:`~workers.errors.ParameterError`
is re-raised as one, with the same message (``[scene] key = value is out of
range; valid: ...``).

The scanner stations imitate the street-side stations of the thesis's
terrestrial scans (ch. 2, occlusion removal from several scans of a station).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, ClassVar

from pipeline.errors import ConfigError
from workers.params import Params, choice, flag, integer, list_of, number, optional, param

__all__ = ["STATION_SITES", "SceneConfig", "resolve_config"]

# Candidate scanner sites along the streets (local xy, metres); ``stations=k``
# uses the first k. With the default 4 every building is seen by a station.
STATION_SITES: tuple[tuple[float, float], ...] = (
    (20.0, -1.8),
    (-1.8, 26.0),
    (-26.0, 1.8),
    (1.8, -28.0),
    (44.0, 1.8),
    (-1.8, -50.0),
    (-48.0, -1.8),
    (1.8, 50.0),
    (0.5, 0.5),
)


@dataclass(frozen=True)
class SceneConfig(Params):
    """Parameters of the synthetic city-block scan (each field's declaration gives
    its unit, range and source); invalid values raise :class:`ConfigError`.
    """

    SECTION: ClassVar[str] = "scene"
    ERROR: ClassVar[type[Exception]] = ConfigError
    n_points: int = param(
        1_000_000, integer(1_000, 100_000_000), unit="points",
        source="beyond the thesis (its large-scale scan had 1,009,942 points)",
        doc="Target total of returned points over all scans; the angular step of the "
        "scanner grid is chosen from a coarse pilot cast so the count lands within a "
        "few per cent of it.",
    )  # fmt: skip
    stations: int = param(
        4, integer(1, len(STATION_SITES)), unit="stations", source="ch. 2",
        doc="Scanner stations: with the fixed layout taken in order from fixed sites "
        "along the streets (with 4 every building is seen by a station); with the "
        "random layout drawn on the roads.",
    )  # fmt: skip
    range_noise: float = param(
        0.01, number(0.0, 0.2), unit="metres",
        source="ch. 3-4 (sensor noise sigma about 0.005-0.05 m)",
        doc="Standard deviation of the Gaussian range noise.",
    )  # fmt: skip
    max_range: float = param(
        120.0, number(1.0, 2000.0), unit="metres", source="beyond the thesis",
        doc="Maximum range of the scanner; farther hits return nothing.",
    )  # fmt: skip
    pedestrians: bool = param(
        False, flag(), source="ch. 2 (occlusion removal)",
        doc="Put walking pedestrians (class 1, plane id -1) on the sidewalks; they are "
        "at different places in the successive scans of a station.",
    )  # fmt: skip
    origin: tuple[float, float, float] = param(
        (0.0, 0.0, 0.0), list_of(number(-1e8, 1e8), 3, 3), unit="metres",
        source="beyond the thesis",
        doc="Offset added to every output coordinate (e.g. a UTM origin "
        "(500000, 4000000, 0)).",
    )  # fmt: skip
    seed: int = param(
        0, integer(0, 2**63 - 1), source="beyond the thesis",
        doc="Seed of every random draw of a scan (range noise, crown scattering, colour "
        "noise, pedestrian walks); with `layout = \"random\"` also of the layout unless "
        "`layout_seed` is given.",
    )  # fmt: skip
    layout: str = param(
        "fixed", choice("fixed", "random"), source="beyond the thesis",
        doc="Layout of the block: \"fixed\", the one hand-made block (the seed changes "
        "only noise and pedestrians); \"random\", streets, buildings, trees, signboards, "
        "ground slope and stations drawn from the layout seed (ranges in "
        "pipeline.sim.scene), so that scans of different seeds are different places.",
    )  # fmt: skip
    layout_seed: int | None = param(
        None, optional(integer(0, 2**63 - 1)), source="beyond the thesis",
        doc="Seed of the random layout; absent means `seed`. Ignored by the fixed layout.",
    )  # fmt: skip
    scans_per_station: int | None = param(
        None, optional(integer(1, 8)), unit="scans", source="ch. 2",
        doc="Scans (times) per station; absent means 2 with pedestrians and 1 without.",
    )  # fmt: skip
    n_pedestrians: int = param(
        8, integer(1, 40), unit="pedestrians", source="ch. 2",
        doc="Pedestrians when `pedestrians` is on (fewer may be placed if the walk "
        "constraints cannot be met).",
    )  # fmt: skip
    pedestrian_step: float = param(
        3.0, number(1.0, 10.0), unit="metres", source="ch. 2",
        doc="Distance a pedestrian walks between two successive scans.",
    )  # fmt: skip
    station_height: float = param(
        1.7, number(0.5, 3.0), unit="metres", source="beyond the thesis",
        doc="Height of the scanner above the ground.",
    )  # fmt: skip
    elevation_min: float = param(
        -40.0, number(-89.0, 89.0), unit="degrees", source="beyond the thesis",
        doc="Lowest elevation of the scanner (below elevation_max).",
    )  # fmt: skip
    elevation_max: float = param(
        60.0, number(-89.0, 89.0), unit="degrees", source="beyond the thesis",
        doc="Highest elevation of the scanner (above elevation_min).",
    )  # fmt: skip
    crown_density: float = param(
        1.0, number(0.01, 100.0), unit="per metre", source="beyond the thesis",
        doc="Scattering coefficient of tree crowns: a ray inside a crown returns "
        "within one metre with probability 1 - exp(-crown_density).",
    )  # fmt: skip
    window_depth: float = param(
        0.2, number(0.02, 2.0), unit="metres", source="ch. 5-6 (recessed window panes)",
        doc="Depth of the window panes behind the facade.",
    )  # fmt: skip
    ground_slope: tuple[float, float] = param(
        (0.008, -0.004), list_of(number(-0.01, 0.01), 2, 2), source="beyond the thesis",
        doc="Ground gradient (dz/dx, dz/dy) (a gently sloped street) of the fixed "
        "layout; the random layout draws its own.",
    )  # fmt: skip
    grass_roughness: float = param(
        0.0, number(0.0, 0.2), unit="metres", source="beyond the thesis (issues 18, 19)",
        doc="RMS height of the grass about the ground plane: a fixed height field "
        "(plane waves of 0.2-3 m wavelength, drawn from the layout seed, 70 % of the "
        "variance) plus a per-return blade term (30 %); pathways stay smooth. "
        "0 is a flat lawn.",
    )  # fmt: skip
    colour_noise: float = param(
        0.03, number(0.0, 0.5), unit="fraction of full scale", source="beyond the thesis",
        doc="Standard deviation of the per-point RGB noise.",
    )  # fmt: skip
    chunk_rays: int = param(
        500_000, integer(10_000, 100_000_000), unit="rays",
        source="beyond the thesis (memory bound only)",
        doc="Most rays cast at once; the output does not depend on it.",
    )  # fmt: skip

    def _check(self) -> None:
        if not self.elevation_min < self.elevation_max:
            raise self.invalid(
                "elevation_max",
                f"is out of range; valid: a number > elevation_min = {self.elevation_min!r}",
            )

    @property
    def n_times(self) -> int:
        """Scans per station actually made (resolves ``scans_per_station=None``)."""
        if self.scans_per_station is not None:
            return int(self.scans_per_station)
        return 2 if self.pedestrians else 1

    @property
    def effective_layout_seed(self) -> int:
        """Seed of the random layout (resolves ``layout_seed=None`` to ``seed``)."""
        return int(self.seed if self.layout_seed is None else self.layout_seed)


def resolve_config(config: SceneConfig | None, overrides: dict[str, Any]) -> SceneConfig:
    """``config`` (default ``SceneConfig()``) with the fields ``overrides`` replaced."""
    if config is not None and not isinstance(config, SceneConfig):
        raise ConfigError(f"config must be a SceneConfig or None, got {type(config).__name__}")
    base = config if config is not None else SceneConfig()
    if not overrides:
        return base
    current = {f.name: getattr(base, f.name) for f in dataclasses.fields(base)}
    return SceneConfig.from_dict({**current, **overrides})
