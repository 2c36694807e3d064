"""The safety supervisor in the lockstep simulation (the fault suite's lockstep rows): a force trip freezes
in one cycle and retracts or holds, F/T stalls and packet loss, a frozen camera in contact, the start
guard, clamped joint rates, and the default task untouched."""


import numpy as np
import pytest


import pbvic.runtime.stack.builder as builder
from pbvic.config import parse_scenario
from pbvic.control.safety import SafetySupervisor
from pbvic.kinematics import Kinematics
from pbvic.report import summarise
from pbvic.runtime.lockstep import run_experiment

# the shortened paper task of test_sim_closed_loop (30 N press), held 3 s: the hold runs from about 6.7 s
SHORT_TASK = {"start_height_m": 0.03, "depth_m": 0.03, "cruise_speed_m_per_s": 0.01,
              "acceleration_m_per_s2": 0.02, "hold_s": 3.0, "retract": False, "settle_s": 0.3}
PAPER_CALIBRATION = {"translation_mm": [0.0, 0.0, -12.0], "rotation_deg": [0.3, 0.0, 0.0], "focal_pct": 1.0}
RANGE_N = 130.0  # the simulated sensor's range (default)
# the object pushed 5 cm into the tool at 5 cm/s during the hold
PUSH = {"motion": {"kind": "constant_velocity", "velocity_m_per_s": [0.0, 0.0, 0.05], "start_s": 7.2, "end_s": 8.2}}


def short(measurements=("vision", "force", "joint"), **extra):
    data = {"name": "short", "seed": 11, "task": dict(SHORT_TASK),
            "camera": {"render": False, "calibration_error": PAPER_CALIBRATION},
            "estimator": {"measurements": list(measurements)}}
    for k, v in extra.items():
        data.setdefault(k, {}).update(v) if isinstance(v, dict) else data.__setitem__(k, v)
    return parse_scenario(data)


class Ticks:
    """Every supervisor tick of a run: time, measured joints, ‖h_e‖ it saw, proposal, command sent, state."""

    def __init__(self, monkeypatch):
        self.rows = []
        orig = SafetySupervisor.step

        def step(sup, now_ns, js, ws, q_cmd, ctl, est_t_ns=None, verdict=0):
            out = orig(sup, now_ns, js, ws, q_cmd, ctl, est_t_ns, verdict)
            f = float(np.linalg.norm(ctl.h_e_raw)) if ctl.measured else float("nan")
            self.rows.append((now_ns * 1e-9, np.array(js.q), f, None if q_cmd is None else np.array(q_cmd),
                              None if out is None else np.array(out), sup.status.state))
            return out

        monkeypatch.setattr(SafetySupervisor, "step", step)

    def first(self, state):
        return next(i for i, r in enumerate(self.rows) if r[5] == state)


def normal_force(log):
    return np.einsum("ij,ij->i", log.f_contact_true, log.n_true)


def hold_window(log, s):
    return (log.t >= s["hold_start_s"]) & (log.t <= log.hold_end_t)


def test_the_default_task_runs_untouched(monkeypatch):
    ticks = Ticks(monkeypatch)
    s = summarise(run_experiment(short()))
    sf = s["safety"]
    assert s["stable"], s["unstable_reason"]
    assert not sf["tripped"] and sf["trips"] == 0 and all(v == 0 for v in sf["clamps"].values())
    assert sf["estimator_verdict"] == "OK" and s["estimator"]["health"]["worst"] == "OK"
    assert s["estimator"]["steps_without_image"] == 0
    # every command after the guard is the controller's own proposal
    assert all(np.array_equal(r[3], r[4]) for r in ticks.rows if r[5] == "active")
    # the start guard: the pose measured on the first tick, held until the planner starts
    k = ticks.first("active")
    assert k == sf["guard_ticks"] > 300  # tare, settle: 0.3 s at least
    q0 = ticks.rows[0][1]
    assert all(np.array_equal(r[4], q0) for r in ticks.rows[:k])


def test_an_object_pushed_into_the_tool_trips_the_force_limit_and_the_tool_retracts(monkeypatch):
    safety = {"force_limit_N": 50.0, "retract_speed_m_per_s": 0.1, "retract_acceleration_m_per_s2": 5.0,
              "retract_distance_m": 0.07}
    scn = short(duration_s=10.0, object=PUSH, safety=safety)
    ticks = Ticks(monkeypatch)
    log = run_experiment(scn)
    s = summarise(log)
    trip = s["safety"]["trip"]
    assert trip["reason"] == "force" and trip["action"] == "retract" and trip["pose"] == "measured"
    assert trip["value"] > 50.0 and trip["limit"] == 50.0 and 7.2 < trip["t_s"] < 7.4
    assert not s["stable"] and "safety trip" in s["unstable_reason"]
    # frozen on the very tick the force passed the limit: the command is the measured pose
    k = ticks.first("tripped")
    t, q_meas, f, _, out, _ = ticks.rows[k]
    assert t == pytest.approx(trip["t_s"]) and f == pytest.approx(trip["value"])
    assert all(r[2] <= 50.0 for r in ticks.rows[:k] if r[2] == r[2])
    np.testing.assert_array_equal(out, q_meas)
    # then away along the normal, 7 cm, faster than the object comes: the contact is left
    assert s["safety"]["retract_done"] and s["safety"]["retracted_m"] == pytest.approx(0.07)
    fn = normal_force(log)
    assert fn.max() < 0.5 * RANGE_N  # the trip's own value and the servo's lag, far below the range
    assert np.all(fn[log.t > trip["t_s"] + 0.3] < 1.0)
    # the measured tip went up the plane's normal (z) by the distance, without sliding, and stays there
    kin = Kinematics()
    p_trip, p_end = kin.tip_pose(q_meas)[0], kin.tip_pose(ticks.rows[-1][1])[0]
    assert p_end[2] - p_trip[2] == pytest.approx(0.07, abs=1e-3)
    assert np.linalg.norm(p_end[:2] - p_trip[:2]) < 1e-3
    np.testing.assert_array_equal(ticks.rows[-1][4], ticks.rows[-2][4])


def test_the_same_push_without_the_supervisor_presses_far_harder(monkeypatch):
    monkeypatch.setattr(builder, "build_supervisor", lambda stack, controller, period_s=None: None)
    log = run_experiment(short(duration_s=10.0, object=PUSH))
    assert normal_force(log).max() > 100.0  # what the 50 N limit and the retract kept off the tool


def test_a_press_too_hard_trips_and_holds_the_measured_pose(monkeypatch):
    # vision alone carries the calibration error into the press: about 39 N for the task's 30 N
    ticks = Ticks(monkeypatch)
    log = run_experiment(short(["vision"], safety={"force_limit_N": 38.0, "force_action": "hold"}))
    s = summarise(log)
    trip = s["safety"]["trip"]
    assert trip["reason"] == "force" and trip["action"] == "hold" and trip["pose"] == "measured"
    k = ticks.first("tripped")
    frozen = ticks.rows[k][4]
    np.testing.assert_array_equal(frozen, ticks.rows[k][1])
    assert all(np.array_equal(r[4], frozen) for r in ticks.rows[k:])  # no move after the trip
    fn = normal_force(log)
    assert fn.max() < 38.0 + 10.0 and fn.max() < RANGE_N
    assert np.all(fn[log.t > trip["t_s"] + 0.5] < 38.0)  # the frozen arm pushes no further


def test_an_ft_stall_of_20_ms_in_contact_holds_without_overshoot():
    log = run_experiment(short(faults=[{"kind": "ft_dropout", "start_s": 7.5, "end_s": 7.52}]))
    s = summarise(log)
    assert s["stable"], s["unstable_reason"]
    assert not s["safety"]["tripped"]
    assert s["controller_holds"]["wrench_status"] >= 15  # held while no fresh sample came
    f_exp = s["steady_state"]["force_expected_N"]
    fn = normal_force(log)
    assert fn[log.t >= 7.5].max() <= f_exp + 10.0
    assert np.all(np.abs(fn[hold_window(log, s)] - f_exp) <= 3.0)


def test_an_ft_stream_stalled_beyond_its_limit_trips_and_holds():
    log = run_experiment(short(faults=[{"kind": "ft_dropout", "start_s": 7.5, "end_s": 8.0}]))
    s = summarise(log)
    trip = s["safety"]["trip"]
    assert trip["reason"] == "ft_stale" and trip["action"] == "hold" and trip["pose"] == "last_sent"
    assert trip["t_s"] == pytest.approx(7.5 + 0.25, abs=0.003)  # ft_max_age_s after the last sample
    fn = normal_force(log)
    f_exp = s["steady_state"]["force_expected_N"]
    assert fn[log.t >= 7.5].max() <= f_exp + 10.0 and fn[log.t >= 7.5].min() >= f_exp - 3.0  # contact held


def test_ft_packet_loss_of_10_percent_keeps_the_contact_and_the_force():
    log = run_experiment(short(faults=[{"kind": "ft_packet_loss", "start_s": 3.0, "end_s": 9.7,
                                        "probability": 0.1}]))
    s = summarise(log)
    assert s["stable"], s["unstable_reason"]
    assert not s["safety"]["tripped"] and s["contact_losses_in_press"] == 0
    f_exp = s["steady_state"]["force_expected_N"]
    assert np.all(np.abs(normal_force(log)[hold_window(log, s)] - f_exp) <= 3.0)


def test_a_camera_frozen_for_2_s_in_contact_rides_on_force_and_joints():
    log = run_experiment(short(task={"hold_s": 3.5}, faults=[{"kind": "camera_dropout", "start_s": 7.2,
                                                              "end_s": 9.2}]))
    s = summarise(log)
    assert s["stable"], s["unstable_reason"]
    est = s["estimator"]
    assert est["steps_without_image"] >= 30  # one step per 1.5 camera periods on the control stream
    assert est["health"]["worst"] == "DEGRADED" and "fewer than 4 landmarks" in est["health"]["worst_reason"]
    assert s["safety"]["estimator_degraded_ticks"] > 500 and not s["safety"]["tripped"]  # ridden on
    assert s["controller_holds"]["estimate_stale"] == 0  # the estimate stayed fresh: the task went on
    frozen = (log.t_est > 7.2) & (log.t_est < 9.2)
    assert frozen.sum() >= 30 and np.all(np.abs(log.offset_err[frozen]) < 1e-3)  # the surface is kept
    f_exp = s["steady_state"]["force_expected_N"]
    w = (log.t >= 7.2) & (log.t <= 9.2)
    assert np.all(np.abs(normal_force(log)[w] - f_exp) <= 3.0)


def test_a_frozen_camera_stops_the_arm_when_the_estimator_may_not_ride():
    log = run_experiment(short(task={"hold_s": 3.5}, safety={"estimator_action": "hold"},
                               faults=[{"kind": "camera_dropout", "start_s": 7.2, "end_s": 9.2}]))
    trip = summarise(log)["safety"]["trip"]
    assert trip["reason"] == "estimator_degraded" and trip["action"] == "hold"
    assert 8.2 < trip["t_s"] < 8.4  # landmark_loss_s (1 s) after the last frame, at the next step


def test_joint_rate_limits_clamp_the_command_and_count(monkeypatch):
    ticks = Ticks(monkeypatch)
    log = run_experiment(short(safety={"joint_velocity_limit_rad_per_s": 0.03}, duration_s=4.0))
    s = summarise(log)
    assert s["safety"]["clamps"]["velocity"] > 100 and not s["safety"]["tripped"]
    sent = np.array([r[4] for r in ticks.rows])
    rate = np.abs(np.diff(sent, axis=0)).max(axis=1) / 1e-3
    assert rate.max() <= 0.03 * (1 + 1e-9)


def test_a_frozen_camera_in_free_space_is_not_ridden_on_the_prediction():
    # during the goto/approach (no contact): the steps on the control stream have nothing to measure, the
    # estimate keeps the stamp of its last frame, ages, and the controller holds until the camera is back
    log = run_experiment(short(duration_s=4.0, faults=[{"kind": "camera_dropout", "start_s": 1.0, "end_s": 2.5}]))
    s = summarise(log)
    assert s["estimator"]["steps_without_image"] >= 20
    held = s["controller_holds"]["estimate_stale"]
    assert 900 <= held <= 1100  # from 0.5 s after the last frame (estimate_max_age_s) to the next frame
    assert not s["safety"]["tripped"]  # 1.5 s < safety.estimate_max_age_s (2 s)
    assert s["safety"]["peak_force_N"] < 1.0  # still in free space
