"""Scenario cameras (issue 17): ``[[cameras]]`` as a list of camera sections, each with its pose, period and
phase; ``[camera]`` still means the one camera; bad input names the key and exits 2."""

import math

import pytest

from pbvic.cli import main
from pbvic.config import ConfigError
from pbvic.config.scenario import CameraConfig, load_scenario, parse_scenario, scenario_dir

TWO = {"cameras": [{"calibration_error": {"translation_mm": [0, 0, -12]}},
                   {"azimuth_deg": -30.0, "elevation_deg": 50.0, "distance_m": 1.0, "phase_ms": 19,
                    "calibration_error": {"rotation_deg": [0.3, 0, 0], "focal_pct": -1.0}}]}


def test_old_scenarios_have_their_one_camera():
    for path in sorted(scenario_dir().glob("*.toml")):
        if path.stem == "two_cameras":  # the shipped scenario of several cameras (tests/test_sim_cameras.py)
            continue
        scn = load_scenario(path)
        assert scn.cameras == [] and scn.camera_list() == [scn.camera], path.name
    # the default pose is the world's of before (sim_backend.world.CameraPlacement's defaults)
    from sim_backend.scenario import camera_placement
    from sim_backend.world import CameraPlacement

    assert camera_placement(CameraConfig()) == CameraPlacement()


def test_cameras_list_parses_and_survives_the_experiment_copies():
    scn = parse_scenario({**TWO, "experiments": [{"name": "e1", "measurements": ["vision"]}]})
    cams = scn.camera_list()
    assert len(cams) == 2 and scn.camera == cams[0]
    assert cams[1].azimuth_deg == -30.0 and cams[1].phase_ms == 19 and cams[1].period_ms == 38
    assert cams[1].calibration_error.focal_pct == -1.0
    (_, run), = scn.experiment_list()  # re-validated from the dump, which carries camera and cameras
    assert run.camera_list() == cams


@pytest.mark.parametrize("data, key", [
    ({"cameras": [{}, {"phase_ms": 40}]}, "cameras.1: phase_ms (40) must be below period_ms (38)"),
    ({"cameras": [{}, {"elevation_deg": 95}]}, "cameras.1.elevation_deg"),
    ({"cameras": [{}, {"fovy": 45}]}, "cameras.1.fovy"),
    ({"cameras": [{}, {"render": False}]}, "cameras.1.render"),
    ({"camera": {"width": 800}, "cameras": [{}]}, "camera and cameras both describe the cameras"),
    ({"camera": {"phase_ms": -1}}, "camera.phase_ms"),
    ({"cameras": [{}, {"target_m": [1, 2]}]}, "cameras.1.target_m"),
])
def test_bad_cameras_name_the_key(data, key):
    with pytest.raises(ConfigError) as e:
        parse_scenario(data, "s.toml")
    assert key in str(e.value), str(e.value)


def test_the_simulation_refuses_a_fault_on_a_camera_it_does_not_have(tmp_path, capsys):
    # (the simulation runs several cameras: tests/test_sim_cameras.py); a fault naming a camera the scenario
    # does not have is an error naming the key, exit 2
    path = tmp_path / "two.toml"
    path.write_text("[[cameras]]\n\n[[cameras]]\nazimuth_deg = -30\n\n[[faults]]\nkind = \"camera_dropout\"\n"
                    "camera = 2\nstart_s = 1.0\nend_s = 2.0\n")
    rc = main(["sim", str(path), "--no-render", "--no-progress", "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == 2 and "faults.0.camera: camera 2 does not exist" in err and "Traceback" not in err, err


def test_one_listed_camera_with_its_pose_and_phase_drives_the_world():
    from sim_backend.devices import SimCamera
    from sim_backend.scenario import build_world

    scn = parse_scenario({"cameras": [{"azimuth_deg": -80.0, "phase_ms": 10}]})
    world, _ = build_world(scn, render=False)
    cam = world.true_camera()
    o = world.object_T(0.0)[:3, 3]
    d = cam.p_base_cam - o
    assert math.isclose(math.degrees(math.atan2(d[1], d[0])), -80.0, abs_tol=1e-9)
    assert math.isclose(float(math.hypot(*d)), 1.2, rel_tol=1e-12)
    dev = SimCamera(world, world.cfg.cam)
    dev.configure()
    dev.activate()
    stamps = set()
    for _ in range(100):
        world.step()
        stamps.add(dev.read().t_ns)
    assert sorted(s for s in stamps if s >= 0) == [10_000_000, 48_000_000, 86_000_000]
