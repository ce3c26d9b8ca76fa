"""`urbanmodel simulate` and the demo's city (issue 22 item 5)."""

import laspy
import numpy as np
import pytest

import pipeline.job
import pipeline.sim.city
from pipeline.cli import main
from pipeline.manifest import load_manifest


def test_simulate_writes_the_scans_and_their_manifest(tmp_path, capsys):
    out = tmp_path / "city"
    assert main(["simulate", "--points", "40000", "--stations", "4", "--seed", "7",
                 "--out", str(out)]) == 0  # fmt: skip
    err = capsys.readouterr().err
    assert "points in 4 scans" in err and "M points/s" in err
    man = load_manifest(out / "manifest.toml")
    assert [p.name for p in man.inputs] == [f"scan_{k:03d}.las" for k in range(4)]
    n = sum(len(laspy.read(p).points) for p in man.inputs)
    assert 36_000 < n < 44_000
    assert (out / "city.json").is_file()


@pytest.mark.parametrize(
    ("flags", "match"),
    [
        (["--points", "0"], "[city] n_points = 0 is out of range"),
        (["--points", "-3"], "[city] n_points = -3 is out of range"),
        (["--points", "100000", "--stations", "100"], "1000 points per station"),
        (["--points", "100000", "--seed", "-1"], "[city] seed = -1 is out of range"),
    ],
)
def test_bad_simulate_flags_are_one_line_and_exit_2(tmp_path, capsys, flags, match):
    assert main(["simulate", "--out", str(tmp_path / "o"), *flags]) == 2
    err = capsys.readouterr().err
    assert match in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "o").exists()


def test_simulate_refuses_a_folder_with_other_files_and_a_non_integer(tmp_path, capsys):
    (tmp_path / "o").mkdir()
    (tmp_path / "o" / "mine.txt").write_text("keep me")
    assert main(["simulate", "--points", "20000", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "already holds files" in err and len(err.strip().splitlines()) == 1
    assert [p.name for p in (tmp_path / "o").iterdir()] == ["mine.txt"]
    with pytest.raises(SystemExit) as exc:
        main(["simulate", "--points", "1.5", "--out", str(tmp_path / "p")])
    assert exc.value.code == 2
    assert "invalid int value: '1.5'" in capsys.readouterr().err


def test_demo_from_the_threshold_runs_on_a_city_and_reuses_it(tmp_path, capsys, monkeypatch):
    seen = []

    def fake_run_job(inputs, out, cfg, log=None, manifest=None, **_kw):
        seen.append((list(inputs), manifest))
        return {"timings": {"total": 0.0}, "points_out": 0, "throughput_points_per_s": 0.0}

    monkeypatch.setattr(pipeline.job, "run_job", fake_run_job)
    monkeypatch.setattr(pipeline.sim.city, "DEMO_CITY_POINTS", 20_000)
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--points", "30000", "--layout-seed", "9"]) == 0
    inputs, manifest = seen[-1]
    assert manifest is not None and inputs == manifest.inputs
    assert (out / "input" / "city.json").is_file() and len(inputs) == 1
    first = laspy.read(inputs[0]).points.array.tobytes()
    mtime = inputs[0].stat().st_mtime_ns
    assert main(["demo", "--out", str(out), "--points", "30000", "--layout-seed", "9"]) == 0
    assert "already holds this city" in capsys.readouterr().err
    assert inputs[0].stat().st_mtime_ns == mtime  # reused, not simulated again
    assert laspy.read(seen[-1][0][0]).points.array.tobytes() == first
    # below the threshold the demo is the block, as before
    assert main(["demo", "--out", str(tmp_path / "b"), "--points", "5000"]) == 0
    assert not (tmp_path / "b" / "input" / "city.json").exists()
    assert np.all(laspy.read(seen[-1][0][0]).point_source_id == 0)
    for flags in (["--pedestrians"], ["--layout", "random"]):
        assert main(["demo", "--out", str(tmp_path / "c"), "--points", "30000", *flags]) == 2
        assert "simulates a city" in capsys.readouterr().err
