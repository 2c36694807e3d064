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


# --- two cameras against one ------------------------------------------------------------------------------
def _random_calibration(rng) -> dict:
    """A calibration error of the paper's size (12 mm, 0.3°, 1 % focal length) in a random direction."""
    t = rng.standard_normal(3)
    r = rng.standard_normal(3)
    return {"translation_mm": (12.0 * t / np.linalg.norm(t)).tolist(),
            "rotation_deg": (0.3 * r / np.linalg.norm(r)).tolist(), "focal_pct": float(rng.choice([-1.0, 1.0]))}


def _paper_with(seed: int, n_cams: int, measurements, **estimator):
    """The paper's experiment with its camera (camera 0) and, for two, camera 1 across the object, each with
    its own calibration error of the paper's size; camera 0's error is the same in the one-camera run."""
    rng = np.random.default_rng(1000 + seed)
    cal0, cal1 = _random_calibration(rng), _random_calibration(rng)
    cams = [{"calibration_error": cal0}, {**CAM1, "calibration_error": cal1}][:n_cams]
    return parse_scenario({"name": "paper", "seed": seed, "cameras": cams,
                           "estimator": {"measurements": list(measurements), **estimator}})


@pytest.mark.slow
def test_two_cameras_beat_one_from_vision_alone():
    """Six seeds of the paper's experiment 1 (vision alone; 20 seeds in the README): with a second camera,
    its calibration error independent of the first's, the surface offset and the press's force error come
    out smaller on average; the normal's error stays about what one camera gives (each camera's 0.3° of
    rotation error still reaches it)."""
    res = {1: [], 2: []}
    for seed in range(6):
        for n in (1, 2):
            s = summarise(run_experiment(_paper_with(seed, n, ["vision"]), render=False))
            assert s["stable"], (seed, n, s["unstable_reason"])
            res[n].append((abs(s["estimate"]["surface_offset_error_mm"]), s["estimate"]["normal_error_deg"],
                           abs(s["steady_state"]["force_error_N"])))
    one, two = np.mean(res[1], axis=0), np.mean(res[2], axis=0)
    assert two[0] < 0.85 * one[0], (one, two)  # offset [mm]: 20 seeds 10.4 -> 6.0
    assert two[2] < 0.85 * one[2], (one, two)  # |force error| [N]: 20 seeds 10.5 -> 5.9
    assert two[1] < 1.3 * one[1], (one, two)  # normal [deg]: 20 seeds 0.23 -> 0.24


@pytest.mark.slow
def test_two_cameras_in_vision_alone_need_their_bias_states():
    """Without camera-bias states the filter settles on one camera's view and its gate rejects the other's
    points: the health verdict fails and the supervisor holds the arm before the press (seed 1 of the
    20; 6 of them so); with them (the default for several cameras) the same run presses."""
    s = summarise(run_experiment(_paper_with(1, 2, ["vision"], camera_bias="none"), render=False))
    assert not s["stable"] and "health verdict is FAILED" in s["unstable_reason"], s["unstable_reason"]
    assert s["estimator"]["health"]["rejected_share"] > 0.3
    s = summarise(run_experiment(_paper_with(1, 2, ["vision"]), render=False))
    assert s["stable"], s["unstable_reason"]
    assert s["estimator"]["health"]["worst"] == "OK" and s["estimator"]["health"]["rejected_share"] < 0.05


@pytest.mark.slow
def test_with_fusion_two_cameras_press_as_well_as_one():
    # the contact rows already pin the surface: two cameras neither help nor hurt (20 seeds: offset 0.05 vs
    # 0.08 mm, normal 0.042 vs 0.038°, force error 0.21 vs 0.23 N)
    for seed in (0, 1):
        s = summarise(run_experiment(_paper_with(seed, 2, ["vision", "force", "joint"]), render=False))
        assert s["stable"], s["unstable_reason"]
        assert abs(s["steady_state"]["force_error_N"]) < 0.6, s["steady_state"]
        assert abs(s["estimate"]["surface_offset_error_mm"]) < 0.3 and s["estimate"]["normal_error_deg"] < 0.1


# --- one camera blocked -----------------------------------------------------------------------------------
def _two_cameras_with(faults):
    data = load_scenario(scenario_dir() / "two_cameras.toml").model_dump(mode="json")
    data["faults"] = faults
    return parse_scenario(data)


@pytest.mark.slow
def test_the_other_camera_keeps_the_estimate_while_one_is_blocked():
    """Every landmark hidden from camera 1 through the contact and the hold (as the arm or a hand would): camera
    0's frames keep the estimator healthy and the press within its force; the same fault on both cameras
    is noticed (no landmarks for a second: DEGRADED). A dropout of camera 1 halves the estimates' rate."""
    occl = {"kind": "occlusion", "landmarks": list(range(8)), "start_s": 5.0, "end_s": 14.0}
    log = run_experiment(_two_cameras_with([{**occl, "camera": 1}]), render=False)
    s = summarise(log)
    assert s["stable"], s["unstable_reason"]
    assert abs(s["steady_state"]["force_error_N"]) < 1.0, s["steady_state"]
    assert s["estimator"]["health"]["worst"] == "OK", s["estimator"]["health"]
    w = (log.t_est > 6.0) & (log.t_est < 13.0)
    assert w.sum() >= 0.95 * 7.0 / 0.019  # an estimate from each camera's frame (camera 1's: no points)
    both = summarise(run_experiment(_two_cameras_with([occl]), render=False))
    assert both["estimator"]["health"]["worst"] == "DEGRADED", both["estimator"]["health"]
    drop = run_experiment(_two_cameras_with([{"kind": "camera_dropout", "camera": 1, "start_s": 5.0, "end_s": 14.0}]),
                          render=False)
    assert drop.stable, drop.unstable_reason
    n = int(((drop.t_est > 6.0) & (drop.t_est < 13.0)).sum())
    assert abs(n - 7.0 / 0.038) <= 2, n  # camera 0's frames alone


@pytest.mark.slow
def test_two_rendered_cameras_press_stably():
    """The default path of `pbvic sim two_cameras.toml`: both cameras rendered, their landmarks detected and
    tracked in each image, fused with the force and the joints."""
    scn = load_scenario(scenario_dir() / "two_cameras.toml")
    ex_log = run_experiment(scn, render=True)
    s = summarise(ex_log)
    assert s["stable"], s["unstable_reason"]
    assert abs(s["steady_state"]["force_error_N"]) <= 0.5, s["steady_state"]
    assert s["estimator"]["health"]["worst"] == "OK", s["estimator"]["health"]
    assert s["estimator"]["frames"] >= 1.9 * s["sim_time_s"] / 0.038  # both cameras' frames



def test_pbvic_sim_runs_two_cameras_and_records_their_time_series(tmp_path, capsys):
    import json

    from pbvic.cli import main

    rc = main(["sim", str(scenario_dir() / "two_cameras.toml"), "--no-render", "--no-progress", "--duration", "1.0",
               "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert rc in (0, 1) and "Traceback" not in err, err  # (1: too short to hold)
    (e,) = json.loads((tmp_path / "summary.json").read_text())["experiments"]
    assert e["estimator"]["frames"] >= 50  # both cameras' frames in 1 s
    assert (tmp_path / "recording.mcap").stat().st_size > 0


def test_a_rendered_run_closes_every_cameras_renderer(monkeypatch):
    """run_experiment closes its devices: each rendered camera's offscreen GL context is freed there, not left
    to the garbage collector (which may run in another thread, where EGL cannot make it current: the suite once
    printed EGL_BAD_ACCESS from a Renderer's __del__)."""
    from sim_backend.devices import SimCamera

    closed = []
    on_close = SimCamera.on_close

    def spy(self):
        closed.append(self._renderer is not None)
        on_close(self)
        assert self._renderer is None

    monkeypatch.setattr(SimCamera, "on_close", spy)
    run_experiment(_scn(), render=True, duration_s=0.1)
    assert closed == [True, True]  # both cameras, each with its renderer
