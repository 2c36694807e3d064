"""Several cameras in the lockstep simulation: one MuJoCo camera and one SimCamera per ``[[cameras]]`` entry,
the landmarks the arm hides from each camera's own position, faults on one camera, the estimator stepped
on every camera's frames in exposure order, the visibility checks per camera; two cameras against one."""

import math

import numpy as np
import pytest

from pbvic.config import ConfigError
from pbvic.config.scenario import load_scenario, parse_scenario, scenario_dir
from pbvic.report import summarise
from pbvic.runtime.lockstep import build_experiment, check_scenario, run_experiment

#: the paper's calibration error (paper.toml's experiment 1) on camera 0; camera 1 across the object with an
#: error of the same size in another direction, half a period later
CAL0 = {"translation_mm": [0.0, 0.0, -12.0], "rotation_deg": [0.3, 0.0, 0.0], "focal_pct": 1.0}
CAL1 = {"translation_mm": [6.0, 8.0, -6.9], "rotation_deg": [0.0, 0.2, -0.22], "focal_pct": -1.0}
CAM1 = {"azimuth_deg": 90.0, "phase_ms": 19.0}


def _scn(n_cams=2, cam1=None, faults=(), **extra):
    cams = [{"calibration_error": CAL0}, {**CAM1, **(cam1 or {}), "calibration_error": CAL1}][:n_cams]
    return parse_scenario({"seed": 1, "cameras": cams, "faults": list(faults), **extra})


def test_the_world_has_one_camera_per_entry_each_where_its_section_puts_it():
    from sim_backend.scenario import build_world

    world, _ = build_world(_scn(cam1={"distance_m": 1.0, "elevation_deg": 50.0}), render=False)
    assert world.n_cameras == 2 and len(set(world.camera_ids)) == 2
    o = world.object_T(0.0)[:3, 3]
    for i, (az, el, dist) in enumerate([(-90.0, 40.0, 1.2), (90.0, 50.0, 1.0)]):
        d = world.true_camera(i).p_base_cam - o
        assert math.isclose(float(np.linalg.norm(d)), dist, rel_tol=1e-12)
        assert math.isclose(math.degrees(math.atan2(d[1], d[0])), az, abs_tol=1e-9)
        assert math.isclose(math.degrees(math.asin(d[2] / dist)), el, abs_tol=1e-9)
        # each true camera looks at the object: its optical axis through the object's origin
        z = world.true_camera(i).R_base_cam[:, 2]
        assert np.linalg.norm(np.cross(z, -d / dist)) < 1e-9


def test_each_sim_camera_sees_the_pattern_through_its_own_camera_with_its_own_faults():
    scn = _scn(faults=[{"kind": "occlusion", "landmarks": [0, 1, 2, 3, 4, 5, 6, 7], "camera": 1,
                        "start_s": 0.0, "end_s": 10.0},
                       {"kind": "occlusion", "landmarks": [5], "start_s": 0.0, "end_s": 10.0}])
    ex = build_experiment(scn, render=False)
    c0, c1 = ex.cameras
    assert c0.index == 0 and c1.index == 1 and ex.devices[2] is c0
    assert c0.cfg.phase_s == 0.0 and math.isclose(c1.cfg.phase_s, 0.019)
    assert c0.cfg.seed != c1.cfg.seed  # independent pixel noise
    assert [o[2] for o in c0.cfg.occlusions] == [(5,)]  # the fault without a camera hits both
    assert sorted(o[2] for o in c1.cfg.occlusions) == [(0, 1, 2, 3, 4, 5, 6, 7), (5,)]
    for _ in range(40):
        ex.world.step()
    f0, f1 = c0.read(), c1.read()
    assert f0.t_ns == 38_000_000 and f1.t_ns == 19_000_000
    seen0 = np.isfinite(f0.points).all(axis=1)
    assert seen0.sum() == 7 and not seen0[5]
    assert not np.isfinite(f1.points).any()
    # the true projections differ: two cameras, not one twice
    assert np.linalg.norm(c0.last_true_points - c1.last_true_points) > 50.0


def test_landmarks_hidden_are_computed_from_each_cameras_own_position():
    from sim_backend.scenario import build_world, landmarks_hidden

    # camera 1 looks straight down the tool from above: the stick and the wrist hide the landmarks around the
    # pressed point from it, not from camera 0 beside the arm
    world, q = build_world(_scn(cam1={"elevation_deg": 89.0, "azimuth_deg": 180.0, "distance_m": 0.6}), render=False)
    h0 = landmarks_hidden(world, q, camera=0)
    h1 = landmarks_hidden(world, q, camera=1)
    assert h0.sum() <= 1
    assert h1.sum() > h0.sum(), (h0, h1)
    np.testing.assert_array_equal(landmarks_hidden(world, q), h0)


@pytest.mark.parametrize("fault, key", [
    ({"kind": "ft_dropout", "camera": 1}, "'camera' (the camera a fault hits) goes with an occlusion"),
    ({"kind": "camera_dropout", "camera": 2}, "faults.0.camera: camera 2 does not exist"),
    ({"kind": "camera_dropout", "camera": -1}, "faults.0.camera"),
])
def test_a_fault_names_a_camera_that_exists(fault, key):
    with pytest.raises(ConfigError) as e:
        _scn(faults=[{**fault, "start_s": 1.0, "end_s": 2.0}])
    assert key in str(e.value), str(e.value)


def test_the_visibility_check_is_per_camera():
    # camera 1 below the plate sees its back: accepted, camera 0 sees the pattern
    check_scenario(_scn(cam1={"elevation_deg": -30.0}), "one_blind.toml")
    # neither camera can measure the pattern: refused, naming each camera's reason
    with pytest.raises(ConfigError) as e:
        check_scenario(parse_scenario({"cameras": [{"elevation_deg": -30.0}, {"elevation_deg": -20.0, **CAM1}]}),
                       "both_blind.toml")
    msg = str(e.value)
    assert "cameras.0: object.rpy_deg: the landmark plate faces away" in msg, msg
    assert "cameras.1: object.rpy_deg: the landmark plate faces away" in msg, msg
    # one camera: the message of before
    with pytest.raises(ConfigError) as e:
        check_scenario(parse_scenario({"camera": {"elevation_deg": -30.0}}), "blind.toml")
    assert "blind.toml: object.rpy_deg: the landmark plate faces away" in str(e.value)


def test_a_two_camera_run_steps_the_estimator_on_both_cameras_frames_in_exposure_order():
    scn = _scn(task={"start_height_m": 0.02, "depth_m": 0.02, "cruise_speed_m_per_s": 0.02, "settle_s": 1.0,
                     "hold_s": 0.5})
    log = run_experiment(scn, render=False, duration_s=1.5)
    one = run_experiment(_scn(n_cams=1, task=scn.task.model_dump()), render=False, duration_s=1.5)
    for run in (log, one):  # (too short to hold: no stability verdict)
        assert run.extra["estimator"]["health"]["worst"] == "OK", run.extra["estimator"]
    # an estimate every 19 ms (two interleaved 38 ms cameras) against every 38 ms
    assert abs(log.t_est.size - 2 * one.t_est.size) <= 2, (log.t_est.size, one.t_est.size)
    assert np.all(np.diff(log.t_est) > 0)
    steps = np.diff(log.t_est[5:])
    assert np.allclose(steps, 0.019, atol=1.1e-3), np.unique(np.round(steps, 4))
    assert log.extra["estimator"]["frames_skipped"] == 0


def test_one_listed_camera_runs_exactly_as_the_one_camera_section():
    task = {"start_height_m": 0.02, "depth_m": 0.02, "cruise_speed_m_per_s": 0.02, "settle_s": 0.5, "hold_s": 0.3}
    a = run_experiment(parse_scenario({"seed": 3, "camera": {"calibration_error": CAL0}, "task": task}),
                       render=False, duration_s=2.0)
    b = run_experiment(parse_scenario({"seed": 3, "cameras": [{"calibration_error": CAL0}], "task": task}),
                       render=False, duration_s=2.0)
    np.testing.assert_array_equal(a.o_est, b.o_est)
    np.testing.assert_array_equal(a.f_contact_true, b.f_contact_true)
