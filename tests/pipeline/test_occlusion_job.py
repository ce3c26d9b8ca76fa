"""The scans' occlusion removal through the whole job (issue 21 part 1, driver side).

The simulator with pedestrians (2 stations x 2 scans) is run with its manifest
(the stage on) and without (the stage off); points.laz is read back.
"""

from __future__ import annotations

from pathlib import Path

import laspy
import numpy as np
import pytest

from pipeline.cli import main
from pipeline.config import JobConfig
from pipeline.errors import ConfigError, InputError
from pipeline.job import run_job
from pipeline.manifest import load_manifest
from pipeline.sim import SceneConfig, simulate_city_block, write_scans_las
from pipeline.sim.write import write_scans_manifest

CFG = JobConfig().replace(**{"graph.progress": False, "recording.point_budget": 20_000})


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> tuple[object, list[Path], Path]:
    d = tmp_path_factory.mktemp("occl_scene")
    s = simulate_city_block(
        SceneConfig(pedestrians=True, scans_per_station=2, stations=2, n_points=400_000)
    )
    inputs = write_scans_las(s, d / "input")
    return s, inputs, write_scans_manifest(s, inputs, d / "input")


@pytest.fixture(scope="module")
def jobs(scene, tmp_path_factory) -> dict[str, tuple[dict, laspy.LasData]]:
    _s, inputs, man = scene
    out: dict[str, tuple[dict, laspy.LasData]] = {}
    for mode in ("on", "off"):
        d = tmp_path_factory.mktemp(f"occl_{mode}")
        rep = run_job(
            inputs, d, CFG, manifest=load_manifest(man) if mode == "on" else None, log=print
        )
        out[mode] = (rep, laspy.read(d / "points.laz"))
    return out


def _pedestrians(s) -> np.ndarray:
    return (s.classification == 1) & (s.plane_id == -1)


def test_moving_points_through_the_job(scene, jobs) -> None:
    s, _inputs, _ = scene
    rep, las = jobs["on"]
    ped = _pedestrians(s)
    assert len(las) == len(s.xyz) == rep["points_out"]  # every point, in input order
    np.testing.assert_allclose(np.c_[las.x, las.y, las.z], s.xyz, atol=1e-3)
    mv = np.asarray(las.moving) == 1
    recall, false_pos = mv[ped].mean(), mv[~ped].mean()
    print(f"moving recall {recall:.4f}, static flagged {false_pos:.6f}, {ped.sum()} pedestrians")
    assert recall >= 0.95
    assert false_pos <= 0.001
    assert (np.asarray(las.withheld).astype(bool) == mv).all()
    # left out of every stage: no super-voxel, class, patch or plane
    assert (np.asarray(las.supervoxel)[mv] == -1).all()
    assert (np.asarray(las.label)[mv] == -1).all()
    assert (np.asarray(las.classification)[mv] == 1).all()
    assert (np.asarray(las.patch)[mv] == -1).all()
    assert (np.asarray(las.plane)[mv] == -1).all()
    assert (np.asarray(las.supervoxel)[~mv] >= 0).all()
    # counted per scan in report.json
    occ = rep["occlusion"]
    assert occ["enabled"] and occ["moving"] == int(mv.sum())
    for k, sc in enumerate(occ["scans"]):
        assert sc["moving"] == int(mv[s.scan == k].sum())
        assert rep["inputs"][k]["moving"] == sc["moving"]
    assert rep["stages"]["occlusion"]["moving"] == occ["moving"]
    assert rep["recording"]["moving"] > 0


def test_the_stage_off_without_stations_says_so(scene, jobs) -> None:
    rep_on, _ = jobs["on"]
    rep, las = jobs["off"]
    assert rep["occlusion"]["enabled"] is False
    assert "--manifest" in rep["occlusion"]["reason"]
    assert rep["stages"]["occlusion"] == {"skipped": rep["occlusion"]["reason"]}
    assert "moving" not in las.point_format.extra_dimension_names
    ped = _pedestrians(scene[0])
    in_patch = (np.asarray(las.patch)[ped] >= 0).mean()
    in_plane = (np.asarray(las.plane)[ped] >= 0).mean()
    print(f"stage off: pedestrian points in patches {in_patch:.4f}, in planes {in_plane:.4f}")
    on, off = rep_on["metrics"], rep["metrics"]
    print(
        f"stage on: OA {on['overall_accuracy']:.4f} mIoU {on['miou']:.4f}, planes "
        f"{rep_on['planes']['planes']}, patches {rep_on['patches']['patches']}; stage off: OA "
        f"{off['overall_accuracy']:.4f} mIoU {off['miou']:.4f}, planes {rep['planes']['planes']}, "
        f"patches {rep['patches']['patches']}"
    )


def test_a_station_with_one_scan_is_a_note_and_stations_from_the_file(scene, tmp_path) -> None:
    s, inputs, _man = scene
    # scans 0, 1 (station 0) and 2 (station 1, alone); stations from point_source_id
    lines = []
    for k in (0, 1, 2):
        pos = ", ".join(repr(float(v)) for v in s.station_positions[s.scan_station[k]])
        lines += ["[[scan]]", f'path = "{inputs[k]}"', f"position = [{pos}]", ""]
    mf = tmp_path / "m.toml"
    mf.write_text("\n".join(lines))
    m = load_manifest(mf)
    assert [sc.station for sc in m.scans] == ["0", "0", "1"]
    cfg = CFG.replace(**{"graph.stages": ["division_stats"], "planes.enabled": False})
    rep = run_job(m.inputs, tmp_path / "out", cfg, manifest=m, log=print)
    occ = rep["occlusion"]
    assert occ["enabled"] and len(occ["notes"]) == 1 and "one scan" in occ["notes"][0]
    assert occ["moving"] > 0
    las = laspy.read(tmp_path / "out" / "points.laz")
    assert len(las) == int((s.scan <= 2).sum())


def _manifest(tmp_path: Path, body: str) -> Path:
    p = tmp_path / "m.toml"
    p.write_text(body)
    return p


@pytest.mark.parametrize(
    ("body", "err", "match"),
    [
        ('[[scan]]\npath = "nope.las"\nstation = 1\nposition = [0, 0, 0]\n', InputError,
         r"scan 1 \(nope\.las\): no such file"),
        ('[[scan]]\npath = "a.las"\nstation = 1\nposition = [0, 0]\n', ConfigError,
         r"scan 1 \(a\.las\): position = \[0, 0\] is not valid; valid: a list of 3"),
        ('[[scan]]\npath = "a.las"\nstation = 1\nposition = [0, "x", 0]\n', ConfigError,
         r"position = \[0, 'x', 0\] is not valid"),
        ('[[scan]]\npath = "a.las"\nstation = true\nposition = [0, 0, 0]\n', ConfigError,
         r"station = True is not valid; valid: a non-empty string or an integer"),
        ('[[scan]]\npath = "a.las"\nstation = 1\n', ConfigError,
         r"no position for station '1'"),
        ('[[scan]]\npath = "a.las"\nstation = 1\nposition = [0, 0, 0]\ntime = "noon"\n',
         ConfigError, r"time = 'noon' is not valid"),
        ('[[scan]]\npath = "a.las"\nstaton = 1\n', ConfigError, r"unknown key\(s\) \['staton'\]"),
        ("[[scan]]\npath = 3\n", ConfigError, r"path = 3 is not valid"),
        ("scan = 1\n", ConfigError, r"no \[\[scan\]\] entries"),
        ("[[scan]\n", ConfigError, r"not valid TOML"),
        ('[[scan]]\npath = "a.las"\nstation = 1\nposition = [0, 0, 0]\n'
         '[[scan]]\npath = "b.las"\nstation = 1\nposition = [1, 0, 0]\n', ConfigError,
         r"station '1' at \[1\.0, 0\.0, 0\.0\], but a\.las gives it at \[0\.0, 0\.0, 0\.0\]"),
        ('[[scan]]\npath = "a.las"\nstation = 1\nposition = [0, 0, 0]\n'
         '[[scan]]\npath = "a.las"\nstation = 2\nposition = [0, 0, 0]\n', ConfigError,
         r"the same file as scan 1"),
    ],
)  # fmt: skip
def test_manifest_errors_are_one_line_naming_the_value(tmp_path, body, err, match) -> None:
    for n in ("a.las", "b.las"):
        (tmp_path / n).write_bytes(b"")
    with pytest.raises(err, match=match) as e:
        load_manifest(_manifest(tmp_path, body))
    assert "\n" not in str(e.value)


def test_cli_manifest_errors_and_exit_codes(scene, tmp_path, capsys) -> None:
    _s, inputs, man = scene
    out = str(tmp_path / "out")
    assert main(["run", str(inputs[0]), "--manifest", str(man), "--out", out]) == 2
    assert "not both" in capsys.readouterr().err
    assert main(["run", "--out", out]) == 2
    assert "--manifest" in capsys.readouterr().err
    bad = _manifest(tmp_path, '[[scan]]\npath = "gone.las"\nstation = 0\nposition = [0,0,0]\n')
    assert main(["run", "--manifest", str(bad), "--out", out]) == 1
    err = capsys.readouterr().err
    assert "gone.las" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    bad = _manifest(tmp_path, f'[[scan]]\npath = "{inputs[0]}"\nstation = 0\nposition = 1\n')
    assert main(["run", "--manifest", str(bad), "--out", out]) == 2
    assert "position = 1 is not valid" in capsys.readouterr().err
    assert not Path(out).exists()  # nothing touched


def test_enabled_true_without_stations_is_refused_before_any_work(scene, tmp_path) -> None:
    _, inputs, _ = scene
    cfg = CFG.replace(**{"occlusion.enabled": True})
    with pytest.raises(ConfigError, match=r"\[occlusion\] enabled = true.*--manifest"):
        run_job(inputs, tmp_path / "out", cfg)
    assert not (tmp_path / "out").exists()
    with pytest.raises(
        ConfigError,
        match=r'\[occlusion\] enabled = \'on\' is out of range; valid: "auto", true or false',
    ):
        JobConfig().replace(**{"occlusion.enabled": "on"})


def test_region_recordings_log_their_own_moving_points(scene, tmp_path) -> None:
    """Each region's recording logs the moving points of its own blocks, read from
    those blocks alone: over the regions they are every moving point once."""
    from pipeline.engine.graph import GraphResult
    from pipeline.engine.store import TileStore
    from pipeline.report.observe import recording_regions, write_job_recording

    _s, inputs, man = scene
    cfg = CFG.replace(**{"graph.stages": ["division_stats"], "planes.enabled": False,
                         "grid.block": 40})  # fmt: skip
    rep = run_job(inputs, tmp_path / "out", cfg, manifest=load_manifest(man), log=print)
    store = TileStore.open(tmp_path / "out" / "tiles.zarr")
    regions = recording_regions(store, 1)
    assert len(regions) > 1
    budget = cfg.replace(**{"recording.point_budget": 10**6})
    logged = [
        write_job_recording(tmp_path / f"{r.name}.rrd", store, budget, GraphResult(stages=[]),
                            region=r).get("moving", 0)
        for r in regions
    ]  # fmt: skip
    assert sum(logged) == rep["occlusion"]["moving"] > 0
    assert sum(v > 0 for v in logged) >= 2
