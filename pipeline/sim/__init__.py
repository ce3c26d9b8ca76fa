"""Synthetic terrestrial LIDAR scans of a city block: the demo scene and test truth.

A city block (the fixed one, or one drawn from a layout seed) is ray-cast from
several scanner stations the way a terrestrial scanner samples a street (thesis
ch. 2); every point carries its ground truth (class, plane, station, scan, ray)
for the thesis's ch. 4-6 algorithms. The modules, in the order they depend on each other:

* :mod:`~pipeline.sim.config`: :class:`SceneConfig`, the declared ``[scene]``
  parameters;
* :mod:`~pipeline.sim.truth`: the records a scan returns (:class:`SyntheticScan`,
  the plane table, the layout of the objects);
* :mod:`~pipeline.sim.geometry`: primitive shapes and their ray intersections;
* :mod:`~pipeline.sim.layout`: what the block holds, the fixed layout and the
  random one (its parameter ranges);
* :mod:`~pipeline.sim.scene`: the layout of the block (ground, buildings, trees,
  signboards, pedestrians) and :func:`city_block_layout`;
* :mod:`~pipeline.sim.raycast`: the scanner, :func:`simulate_city_block`;
* :mod:`~pipeline.sim.write`: LAS files of the scans, :func:`write_scans_las`.
"""

from pipeline.sim.config import SceneConfig
from pipeline.sim.draws import OUTSIDE_RANGES, TRAINING_RANGES, draw_scene
from pipeline.sim.raycast import simulate_city_block
from pipeline.sim.scene import city_block_layout
from pipeline.sim.truth import (
    BuildingTruth,
    PedestrianTruth,
    PlaneTruth,
    SceneLayout,
    SignboardTruth,
    SyntheticScan,
    TreeTruth,
)
from pipeline.sim.write import scan_las_header, write_scans_las

__all__ = [
    "OUTSIDE_RANGES",
    "TRAINING_RANGES",
    "BuildingTruth",
    "PedestrianTruth",
    "PlaneTruth",
    "SceneConfig",
    "SceneLayout",
    "SignboardTruth",
    "SyntheticScan",
    "TreeTruth",
    "city_block_layout",
    "draw_scene",
    "scan_las_header",
    "simulate_city_block",
    "write_scans_las",
]
