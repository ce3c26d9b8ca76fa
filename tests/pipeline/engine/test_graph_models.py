"""Which model file a job uses (``pipeline.engine.graph.model_path``)."""

from __future__ import annotations

import os

import pytest

from pipeline.config import JobConfig
from pipeline.engine.graph import (
    PACKAGED_MODEL,
    PACKAGED_MODEL_GEOMETRY,
    PACKAGED_MODEL_OAKLAND,
    PACKAGED_NAMES,
    model_path,
)


def _cfg(name: str) -> JobConfig:
    return JobConfig().replace(**{"mcrf.model_file": name})


def test_no_model_file_picks_the_packaged_one_that_fits_the_inputs():
    assert model_path(JobConfig(), ["xyz", "rgb"]) == PACKAGED_MODEL
    assert model_path(JobConfig(), ["xyz"]) == PACKAGED_MODEL_GEOMETRY
    assert model_path(JobConfig()) == PACKAGED_MODEL


@pytest.mark.parametrize("name", sorted(PACKAGED_NAMES))
def test_a_packaged_name_picks_that_model_whatever_the_inputs(name, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # no file of that name here
    assert model_path(_cfg(name), ["xyz"]) == PACKAGED_NAMES[name]
    assert model_path(_cfg(name), ["xyz", "rgb"]) == PACKAGED_NAMES[name]
    assert PACKAGED_NAMES[name].is_file(), f"the packaged model {name} is missing"


def test_a_file_of_the_packaged_name_wins(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "oakland5").write_bytes(b"")
    assert model_path(_cfg("oakland5")) == (tmp_path / "oakland5").resolve()
    assert model_path(_cfg(os.fspath(tmp_path / "m.npz"))) == tmp_path / "m.npz"
    assert PACKAGED_NAMES["oakland5"] == PACKAGED_MODEL_OAKLAND
