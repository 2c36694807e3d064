"""The safety supervisor on synthetic ticks: start guard, force and moment trips (freeze in one cycle, then
retract or hold), joint limits (clamp and count, or hold), watchdogs, estimator verdicts, recovery,
activation checks, never an exception out of the tick; and the bumpless gain ramp."""

import math
from dataclasses import replace

import numpy as np
import pytest

from pbvic.control.controller import Controller, ControllerConfig
from pbvic.control.impedance import GainRamp, ImpedanceParams, ImpedanceState, impedance_step_unchecked
from pbvic.control.safety import CLAMP_REASONS, SafetyParams, SafetySupervisor
from pbvic.kinematics import Kinematics
from pbvic.types import EstimatorVerdict, JointState, Status, WrenchSample, frozen_array

DT = 1e-3
MS = 1_000_000  # ns
Q0 = np.array([0.0, 0.3, -0.2, 0.0, 1.47, math.pi])  # stick pointing down (as in test_controller)
KIN = Kinematics()


class Ctl:
    """What the supervisor reads of a ControllerStatus."""

    def __init__(self):
        self.measured = True
        self.h_e_raw = [0.0, 0.0, 0.0]
        self.m_sensor = [0.0, 0.0, 0.0]
        self.h_e = [0.0, 0.0, 0.0]
        self.in_contact = False
        self.phase = "wait"
        self.initialised = True
        self.fault = ""


class Rig:
    """Ticks of 1 ms: the measured joints follow the last command (an ideal servo), F/T fresh."""

    def __init__(self, params=None, q=Q0):
        self.sup = SafetySupervisor(params or SafetyParams(), KIN)
        self.ctl = Ctl()
        self.q = np.array(q, dtype=float)
        self.k = 0
        self.arm_status = Status.OK
        self.ft_status = Status.OK
        self.ft_t_ns = None  # None: fresh each tick
        self.arm_t_ns = None
        self.est_t_ns = None
        self.verdict = EstimatorVerdict.OK

    @property
    def now_ns(self):
        return self.k * MS

    def samples(self):
        t = self.now_ns
        js = JointState(t if self.arm_t_ns is None else self.arm_t_ns, self.k, self.arm_status, frozen_array(self.q))
        z = frozen_array(np.zeros(3))
        ws = WrenchSample(t if self.ft_t_ns is None else self.ft_t_ns, self.k, self.ft_status, z, z)
        return js, ws

    def tick(self, q_cmd, follow=True):
        js, ws = self.samples()
        out = self.sup.step(self.now_ns, js, ws, None if q_cmd is None else np.array(q_cmd, dtype=float), self.ctl,
                            self.est_t_ns, self.verdict)
        self.k += 1
        if follow and out is not None:
            self.q = np.array(out)
        return out

    def start(self):
        """Guard on the first tick, then the controller's planner runs and proposes the held pose."""
        self.tick(self.q)
        self.ctl.phase = "goto"
        out = self.tick(self.q)
        assert self.sup.status.state == "active"
        return out


# --- start guard ----------------------------------------------------------------------------------------------
def test_the_guard_holds_the_first_measured_pose_until_the_first_reference():
    rig = Rig()
    q_first = rig.q.copy()
    for k in range(30):  # the measured joints drift, the controller proposes anything: the pose holds
        out = rig.tick(Q0 + 0.01 * (k + 1), follow=False)
        rig.q = Q0 + 0.001 * k
        np.testing.assert_array_equal(out, q_first)
    assert rig.sup.status.state == "guard" and rig.sup.status.guard_ticks == 30
    rig.ctl.phase = "goto"  # the planner has started, but its command is elsewhere: still guarded
    np.testing.assert_array_equal(rig.tick(q_first + 0.05), q_first)
    assert rig.sup.status.state == "guard"
    out = rig.tick(q_first + 2e-5)  # starts at the held pose: released, the proposal goes through
    np.testing.assert_array_equal(out, q_first + 2e-5)
    assert rig.sup.status.state == "active"


def test_the_guard_sends_nothing_before_a_valid_measured_pose():
    rig = Rig()
    rig.arm_status = Status.LOST
    assert rig.tick(None) is None
    rig.arm_status = Status.OK
    np.testing.assert_array_equal(rig.tick(None), Q0)


# --- force and moment -------------------------------------------------------------------------------------------
def _press(rig, f_z):
    rig.ctl.h_e_raw = [0.0, 0.0, f_z]
    rig.ctl.h_e = [0.0, 0.0, f_z]
    rig.ctl.in_contact = f_z > 10.0


@pytest.mark.parametrize("action", ["retract", "hold"])
def test_a_force_over_the_limit_freezes_the_measured_pose_in_the_same_cycle(action):
    P = SafetyParams(force_limit=60.0, force_action=action, retract_distance=0.01, retract_speed=0.02,
                     retract_acceleration=0.2)
    rig = Rig(P)
    rig.start()
    # the command runs ahead of the measured pose (the servo's lag): the proposal moves down
    dq = KIN.jacobian(Q0)
    step = np.linalg.solve(dq, [0, 0, -1e-5, 0, 0, 0])  # 1 cm/s down
    prop = rig.q.copy()
    for k in range(20):
        prop = prop + step
        _press(rig, 55.0)
        rig.tick(prop, follow=False)
        rig.q = prop - 3 * step  # measured: three ticks behind
    _press(rig, 60.5)
    q_meas = rig.q.copy()
    out = rig.tick(prop + step, follow=False)
    np.testing.assert_array_equal(out, q_meas)  # frozen where the arm is, on this very tick
    st = rig.sup.status
    assert st.state == "tripped" and st.trip.reason == "force" and st.trip.pose == "measured"
    assert st.trip.value == pytest.approx(60.5) and st.trip.limit == 60.0 and st.trip.t == pytest.approx(0.022)
    assert st.trip.action == action and "force_limit 60" in st.trip.detail
    p0, _ = KIN.tip_pose(q_meas)
    outs = [rig.tick(prop + (k + 2) * step, follow=False) for k in range(1500)]  # the proposals are ignored
    tips = np.array([KIN.tip_pose(q)[0] for q in outs])
    if action == "hold":
        assert all(np.array_equal(q, q_meas) for q in outs)
        assert not st.retract_done and st.retracted == 0.0
    else:
        d = tips - p0
        np.testing.assert_allclose(d[:, :2], 0.0, atol=1e-7)  # along the force: up, out of the surface
        assert np.all(np.diff(d[:, 2]) >= -1e-9)
        speed = np.linalg.norm(np.diff(tips, axis=0), axis=1) / DT
        assert speed.max() <= 0.02 * 1.001
        assert d[-1, 2] == pytest.approx(0.01, abs=1e-5) and st.retract_done
        np.testing.assert_array_equal(outs[-1], outs[-2])  # then it holds
    _, R0 = KIN.tip_pose(q_meas)
    _, R1 = KIN.tip_pose(outs[-1])
    assert np.linalg.norm(R1 - R0) < 1e-5  # no rotation


def test_an_error_during_the_retract_holds_where_it_got_to(monkeypatch):
    rig = Rig(SafetyParams(force_limit=60.0, retract_speed=0.02))
    rig.start()
    _press(rig, 70.0)
    rig.tick(rig.q)
    last = [rig.tick(rig.q) for _ in range(100)][-1]
    monkeypatch.setattr(rig.sup.kin, "update", lambda q: 1 / 0)
    out = rig.tick(rig.q)
    np.testing.assert_array_equal(out, last)
    np.testing.assert_array_equal(rig.tick(rig.q), last)
    assert rig.sup.status.trip.reason == "force"  # the first trip stays the record


def test_a_moment_over_the_limit_trips_and_a_retract_without_a_contact_force_holds():
    rig = Rig(SafetyParams(moment_limit=2.0))
    rig.start()
    rig.ctl.m_sensor = [1.5, 1.5, 0.0]  # ‖m‖ = 2.12 N·m, no force to take a normal from
    out = rig.tick(rig.q + 1e-5)
    st = rig.sup.status
    assert st.trip.reason == "moment" and st.trip.value == pytest.approx(math.hypot(1.5, 1.5))
    assert st.trip.action == "hold" and "no contact force" in st.trip.detail
    np.testing.assert_array_equal(rig.tick(rig.q + 1e-3), out)


def test_a_trip_is_latched_and_the_peaks_are_kept():
    rig = Rig(SafetyParams(force_limit=60.0, force_action="hold"))
    rig.start()
    _press(rig, 80.0)
    held = rig.tick(rig.q + 1e-5)
    _press(rig, 20.0)
    for _ in range(10):
        np.testing.assert_array_equal(rig.tick(rig.q + 1e-5), held)
    st = rig.sup.status
    assert st.tripped and st.trips == 1 and st.peak_force == pytest.approx(80.0) and st.tripped_ticks == 11


# --- joint limits -----------------------------------------------------------------------------------------------
def test_velocity_and_step_limits_scale_the_step_and_are_counted():
    rig = Rig(SafetyParams(joint_velocity_limit=1.0, command_step_limit=0.004, joint_acceleration_limit=1e6))
    rig.start()
    q = rig.q.copy()
    d = np.array([0.003, -0.0015, 0.0, 0.0, 0.0, 0.0])  # 3 rad/s on joint 1
    out = rig.tick(q + d)
    np.testing.assert_allclose(out - q, d / 3.0, rtol=1e-12)  # scaled to 1 rad/s, the direction kept
    assert rig.sup.status.clamps["velocity"] == 1
    # a late cycle (5 ms since the last command): the velocity allows 5 mrad, the step limit 4
    rig.k += 4
    q = rig.q.copy()
    out = rig.tick(q + np.array([0.0, 0.0, 0.006, 0, 0, 0]))
    assert out[2] - q[2] == pytest.approx(0.004, rel=1e-12) and rig.sup.status.clamps["step"] == 1


def test_the_acceleration_limit_ramps_a_start_from_rest():
    rig = Rig(SafetyParams(joint_acceleration_limit=20.0))
    rig.start()
    q = rig.q.copy()
    target_step = 1e-3  # 1 rad/s at once, from rest
    outs = [rig.tick(q + target_step * (k + 1) * np.eye(6)[0]) for k in range(80)]
    v = np.diff(np.array([q] + outs)[:, 0]) / DT
    assert v[0] == pytest.approx(20.0 * DT)
    assert np.all(np.abs(np.diff(v)) / DT <= 20.0 * (1 + 1e-9))
    assert rig.sup.status.clamps["acceleration"] > 40


def test_position_limits_with_the_margin():
    rig = Rig(SafetyParams(joint_margin=0.05, joint_acceleration_limit=1e6))
    q = Q0.copy()
    q[0] = KIN.q_max[0] - 0.0505
    rig.q = q
    rig.start()
    out = rig.tick(q + np.array([0.001, 0, 0, 0, 0, 0]))
    assert out[0] == pytest.approx(KIN.q_max[0] - 0.05) and rig.sup.status.clamps["position"] == 1
    out = rig.tick(out + np.array([0.001, 0, 0, 0, 0, 0]))
    assert out[0] == pytest.approx(KIN.q_max[0] - 0.05) and rig.sup.status.clamps["position"] == 2


def test_with_limit_action_hold_a_broken_limit_stops_the_arm():
    rig = Rig(SafetyParams(limit_action="hold", joint_velocity_limit=1.0, joint_acceleration_limit=1e6))
    rig.start()
    q = rig.q.copy()
    out = rig.tick(q + np.array([0, 0.002, 0, 0, 0, 0]))
    st = rig.sup.status
    np.testing.assert_array_equal(out, q)
    assert st.trip.reason == "joint_limit" and st.trip.pose == "last_sent"
    assert "velocity limit of joint 2" in st.trip.detail
    assert st.trip.value == pytest.approx(2.0) and st.trip.limit == 1.0 and st.clamps["velocity"] == 1
    np.testing.assert_array_equal(rig.tick(q + 1e-5), q)


def test_commands_within_the_limits_go_through_untouched():
    rig = Rig()
    rig.start()
    for k in range(100):
        prop = rig.q + 1e-4 * math.sin(0.05 * k)
        out = rig.tick(prop)
        assert out is not None and np.shares_memory(out, out) and np.array_equal(out, prop)
    assert all(rig.sup.status.clamps[r] == 0 for r in CLAMP_REASONS)


# --- watchdogs and faults -------------------------------------------------------------------------------------------
@pytest.mark.parametrize("stream", ["ft", "arm"])
def test_a_stale_stream_trips_once_older_than_its_limit(stream):
    P = SafetyParams(ft_max_age=0.02, arm_max_age=0.01)
    rig = Rig(P)
    rig.start()
    t_last = rig.now_ns
    limit = P.ft_max_age if stream == "ft" else P.arm_max_age
    setattr(rig, f"{stream}_t_ns", t_last)
    setattr(rig, f"{stream}_status", Status.STALE)
    held = rig.sup._sent_arr.copy()
    for _ in range(int(round(limit / DT))):
        rig.tick(None)  # the controller holds on its own (it returns nothing new)
    assert not rig.sup.status.tripped
    out = rig.tick(None)
    st = rig.sup.status
    assert st.trip.reason == f"{stream}_stale" and st.trip.value > limit and st.trip.limit == limit
    assert st.trip.action == "hold" and st.trip.pose == "last_sent"
    np.testing.assert_array_equal(out, held)


def test_recover_from_a_stale_stream_waits_for_it():
    rig = Rig(SafetyParams(ft_max_age=0.01))
    rig.start()
    rig.ft_t_ns, rig.ft_status = rig.now_ns, Status.STALE
    for _ in range(12):
        rig.tick(None)
    assert rig.sup.status.trip.reason == "ft_stale"
    ok, why = rig.sup.recover(rig.now_ns)
    assert not ok and "F/T stream is still stale" in why
    rig.ft_t_ns, rig.ft_status = None, Status.OK
    rig.tick(None)  # a fresh sample again
    assert rig.sup.recover(rig.now_ns) == (True, "")


def test_a_stale_ft_stream_in_contact_retracts_when_configured():
    rig = Rig(SafetyParams(ft_max_age=0.01, stale_action="retract"))
    rig.start()
    _press(rig, 40.0)
    rig.tick(rig.q)
    rig.ft_t_ns, rig.ft_status = rig.now_ns, Status.STALE
    rig.ctl.measured = False
    for _ in range(12):
        rig.tick(None)
    st = rig.sup.status
    assert st.trip.reason == "ft_stale" and st.trip.action == "retract"
    for _ in range(200):
        rig.tick(None)
    assert st.retracted > 0.0


def test_an_ft_fault_trips_at_once_and_an_arm_fault_holds():
    rig = Rig()
    rig.start()
    rig.ft_status = Status.ERROR
    rig.tick(rig.q)
    assert rig.sup.status.trip.reason == "ft_error"
    rig = Rig()
    rig.start()
    rig.arm_status = Status.ERROR
    rig.tick(rig.q)
    assert rig.sup.status.trip.reason == "arm_error" and rig.sup.status.trip.action == "hold"


def test_a_stale_estimate_trips_only_once_the_task_runs():
    rig = Rig(SafetyParams(estimate_max_age=0.05))
    rig.est_t_ns = 0
    for _ in range(100):  # guard: the arm is held anyway
        rig.tick(rig.q)
    assert not rig.sup.status.tripped
    rig.ctl.phase = "goto"
    rig.tick(rig.q)
    assert rig.sup.status.trip.reason == "estimate_stale" and rig.sup.status.trip.value == pytest.approx(0.1)


def test_a_controller_fault_an_invalid_command_and_an_internal_error_hold():
    rig = Rig()
    rig.start()
    rig.ctl.fault = "impedance: the compliant frame went non-finite"
    held = rig.tick(rig.q + 1e-5)
    assert rig.sup.status.trip.reason == "controller_fault" and "non-finite" in rig.sup.status.trip.detail
    np.testing.assert_array_equal(held, rig.q)
    rig = Rig()
    q = rig.start().copy()
    out = rig.tick(np.full(6, np.nan))
    assert rig.sup.status.trip.reason == "command_invalid"
    np.testing.assert_array_equal(out, q)
    rig = Rig()
    q = rig.start().copy()
    rig.ctl.h_e_raw = None  # a broken status object: never an exception out of the tick
    out = rig.tick(q)
    assert rig.sup.status.trip.reason == "internal_error" and "TypeError" in rig.sup.status.trip.detail
    np.testing.assert_array_equal(out, q)


# --- estimator health ----------------------------------------------------------------------------------------------
def test_estimator_verdicts_ride_or_stop_as_configured():
    rig = Rig()  # ride
    rig.start()
    rig.verdict = EstimatorVerdict.DEGRADED
    for _ in range(5):
        rig.tick(rig.q + 1e-5)
    assert not rig.sup.status.tripped and rig.sup.status.degraded_ticks == 5
    rig.verdict = EstimatorVerdict.FAILED
    rig.tick(rig.q + 1e-5)
    assert rig.sup.status.trip.reason == "estimator_failed" and rig.sup.status.trip.action == "hold"
    for action in ("hold", "retract"):
        rig = Rig(SafetyParams(estimator_action=action))
        rig.start()
        _press(rig, 30.0)
        rig.verdict = EstimatorVerdict.DEGRADED
        rig.tick(rig.q)
        assert rig.sup.status.trip.reason == "estimator_degraded" and rig.sup.status.trip.action == action


# --- recovery and activation ----------------------------------------------------------------------------------------
def test_recover_is_refused_while_the_cause_persists_then_guards_the_held_pose():
    rig = Rig(SafetyParams(force_limit=60.0, retract_distance=0.002, retract_speed=0.01))
    rig.start()
    _press(rig, 70.0)
    rig.tick(rig.q)
    ok, why = rig.sup.recover()
    assert not ok and "retract" in why
    for _ in range(400):
        rig.tick(rig.q)
    ok, why = rig.sup.recover()
    assert not ok and "70.0 N" in why
    _press(rig, 0.0)
    rig.tick(rig.q)
    held = rig.sup.held_command
    assert rig.sup.recover() == (True, "")
    st = rig.sup.status
    assert st.state == "guard" and st.trip is None and st.last_trip.reason == "force" and st.recoveries == 1
    np.testing.assert_array_equal(rig.tick(held + 0.05), held)  # the old reference is far: guarded
    out = rig.tick(held + 1e-5)  # the restarted controller proposes from the held pose
    assert st.state == "active"
    np.testing.assert_array_equal(out, held + 1e-5)


def test_ready_to_activate_refuses_stale_streams_with_the_reason():
    sup = SafetySupervisor(SafetyParams(ft_max_age=0.01, arm_max_age=0.005, estimate_max_age=0.5), KIN)
    now = 1_000 * MS
    q = frozen_array(Q0)
    z = frozen_array(np.zeros(3))
    js = JointState(now, 1, Status.OK, q)
    ws = WrenchSample(now, 1, Status.OK, z, z)
    assert sup.ready_to_activate(now, js, ws) == (True, "")
    assert sup.ready_to_activate(now, js, ws, est_t_ns=now - 100 * MS) == (True, "")
    ok, why = sup.ready_to_activate(now, js, WrenchSample(now - 20 * MS, 1, Status.OK, z, z))
    assert not ok and "F/T stream is stale" in why and "0.020 s" in why
    ok, why = sup.ready_to_activate(now, JointState(-1, -1, Status.LOST, q), ws)
    assert not ok and "arm stream has no valid sample (status LOST)" in why
    ok, why = sup.ready_to_activate(now, js, None)
    assert not ok and "F/T" in why
    ok, why = sup.ready_to_activate(now, js, ws, est_t_ns=now - 600 * MS)
    assert not ok and "estimate is stale" in why
    ok, why = sup.ready_to_activate(now, js, ws, verdict=EstimatorVerdict.FAILED)
    assert not ok and "FAILED" in why


def test_ready_to_activate_refuses_while_tripped():
    rig = Rig(SafetyParams(force_limit=60.0))
    rig.start()
    _press(rig, 70.0)
    rig.tick(rig.q)
    js, ws = rig.samples()
    ok, why = rig.sup.ready_to_activate(rig.now_ns, js, ws)
    assert not ok and "recover first" in why


# --- parameters --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("kw, name", [
    ({"force_limit": 0.0}, "force_limit"), ({"moment_limit": float("nan")}, "moment_limit"),
    ({"force_action": "flee"}, "force_action"), ({"limit_action": "ignore"}, "limit_action"),
    ({"stale_action": "ride"}, "stale_action"), ({"estimator_action": "panic"}, "estimator_action"),
    ({"joint_velocity_limit": [1.0, -1.0]}, "joint_velocity_limit"), ({"ft_max_age": -1.0}, "ft_max_age"),
    ({"joint_margin": -0.1}, "joint_margin"), ({"command_step_limit": "big"}, "command_step_limit"),
])
def test_bad_params_name_the_field(kw, name):
    with pytest.raises(ValueError, match=name):
        SafetyParams(**kw)


def test_per_joint_limits_need_one_value_per_joint():
    with pytest.raises(ValueError, match="joint_acceleration_limit"):
        SafetySupervisor(SafetyParams(joint_acceleration_limit=[1.0, 2.0]), KIN)
    with pytest.raises(ValueError, match="joint_margin"):
        SafetySupervisor(SafetyParams(joint_margin=10.0), KIN)


# --- bumpless gain changes -------------------------------------------------------------------------------------------
def _press_response(change, ticks=6000):
    """The translational impedance pressed by a constant 30 N (h_e up: the robot pushes down), at rest;
    at tick 100 K_p goes 1020 → 2040, by ``change(g, start, target)``."""
    p0, p1 = ImpedanceParams(), ImpedanceParams(K_p=2040.0)
    g = dict(p0._g)
    st = ImpedanceState()
    h = [0.0, 0.0, 30.0]
    st.e[2] = -30.0 / 1020.0  # at equilibrium: K e = h = −h_e, so p_r = p_d − e is 29 mm up
    z, q = [0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]
    pz, ramp = [], None
    for k in range(ticks):
        if k == 100:
            ramp = change(g, p0.matrices(), p1)
        if ramp is not None:
            ramp.step()
        impedance_step_unchecked(st, g, DT, z, q, z, z, h, z)
        pz.append(st.p_r[2])
    return np.array(pz), g, p1


def test_a_ramped_gain_change_moves_the_reference_smoothly_to_the_new_equilibrium():
    ramp_ticks = 1000
    pz, g, p1 = _press_response(lambda g, s, t: GainRamp(g, s, t, ramp_ticks))
    assert g == p1._g  # the target's own gains at the end
    step, step0 = np.diff(pz), np.diff(pz)[:99]
    assert np.all(step0 == 0.0)  # at rest before the change
    # monotone: the compliant frame (which yielded 29 mm up) comes down toward the stiffer equilibrium
    assert np.all(step <= 0.0)
    assert pz[-1] == pytest.approx(30.0 / 2040.0, abs=2e-5)
    # quasi-static: the reference never moves faster than the equilibrium itself (ΔK⁻¹h over the ramp)
    v_eq = (30.0 / 1020.0 - 30.0 / 2040.0) / (ramp_ticks * DT)
    assert -step.min() / DT <= v_eq
    instant, _, _ = _press_response(lambda g, s, t: GainRamp(g, s, t, 1))
    assert -np.diff(instant).min() > 1.5 * -step.min()  # a switch at once moves it faster
    # ... and jerks it: at once the acceleration jumps to ΔK·e/M = 0.75 m/s², the ramp stays below 0.05
    acc, acc_instant = (np.abs(np.diff(x, 2)).max() / DT**2 for x in (pz, instant))
    assert acc_instant == pytest.approx(1020.0 * (30.0 / 1020.0) / 40.0, rel=1e-3) and acc < 0.05


def test_set_impedance_keeps_the_state_and_ramps_from_the_gains_in_force():
    ctl = Controller(ControllerConfig())
    ctl.imp.e[:] = [0.001, -0.002, 0.003]
    target = ImpedanceParams(K_p=2040.0, D_p=1500.0)
    ctl.set_impedance(target, ramp_s=0.01)
    assert ctl.imp.e == [0.001, -0.002, 0.003] and ctl.gains_ramping
    for _ in range(5):
        ctl._ramp.step()
    mats = ctl.impedance_matrices()
    assert mats["K_p"][0, 0] == pytest.approx(1530.0) and mats["D_p"][1, 1] == pytest.approx(1250.0)
    ctl.set_impedance(ImpedanceParams(), ramp_s=0.01)  # back, from the middle of the ramp
    ctl._ramp.step()
    assert ctl.impedance_matrices()["K_p"][2, 2] == pytest.approx(1530.0 - 51.0)
    with pytest.raises(ValueError, match="ramp_s"):
        ctl.set_impedance(target, ramp_s=-1.0)
    with pytest.raises(ValueError, match="ImpedanceParams"):
        ctl.set_impedance({"K_p": 1.0})
    # the shipped params object is not changed by a ramp
    assert ControllerConfig().impedance._g == ImpedanceParams()._g
    assert replace(ControllerConfig()).impedance._g["mpik"] == pytest.approx(1020.0 / 40.0)


# --- the control task: supervisor wired between the controller and the arm; recovery -----------------------------
class Clock:
    def __init__(self):
        self.t_ns = 0

    def now_ns(self):
        return self.t_ns


class IdealArm:
    """Measured joints = the last command (an ideal servo)."""

    n_joints = 6

    def __init__(self, clock, q):
        self.clock, self.q, self.writes = clock, np.array(q, dtype=float), 0

    def read(self):
        return JointState(self.clock.t_ns, self.writes, Status.OK, frozen_array(self.q))

    def write(self, cmd):
        self.q = np.array(cmd.q)
        self.writes += 1
        return True


class PressFT:
    """The tool's weight plus ``f_contact`` (base frame) on the shipped tool."""

    def __init__(self, clock, arm):
        self.clock, self.arm, self.f_contact, self.k = clock, arm, np.zeros(3), 0
        self.kin = Kinematics()

    def read(self):
        self.kin.update(self.arm.q)
        R_s = self.kin.R_sensor
        g = 0.6 * np.array([0.0, 0.0, -9.81])
        force = R_s.T @ (g + self.f_contact)
        torque = np.cross([0.0, 0.0, 0.07], R_s.T @ g) + np.cross([0.0, 0.0, 0.15], R_s.T @ self.f_contact)
        self.k += 1
        return WrenchSample(self.clock.t_ns, self.k, Status.OK, frozen_array(force), frozen_array(torque))


class Rows:
    """A control link with no estimate to give; the rows go nowhere."""

    verdict = None

    def append(self, *row):
        pass

    def take_estimate(self):
        return None


def p_tip_of(q):
    return KIN.tip_pose(q)[0]


def _task(params):
    from pbvic.runtime.stack.session import ControlSession

    clock = Clock()
    arm = IdealArm(clock, Q0)
    ft = PressFT(clock, arm)
    ctl = Controller(ControllerConfig())
    task = ControlSession(ctl, Rows(), clock.now_ns, 0.0, SafetySupervisor(params, Kinematics()))
    task.gate.tared = True  # no auto-tare: the test's F/T has no bias, and the contact comes within its window
    p_tip, _ = KIN.tip_pose(Q0)
    task.estimate = (p_tip - np.array([0.0, 0.0, 0.2]), np.array([1.0, 0.0, 0.0, 0.0]))  # the plane 20 cm below

    def run(n):
        out = None
        for _ in range(n):
            cmd = task.step(arm.read(), ft.read())  # the caller reads the devices and sends the command
            if cmd is not None:
                arm.write(cmd)
            out = task.last_command
            clock.t_ns += MS
        return out

    return task, arm, ft, run


def test_the_control_task_sends_what_the_supervisor_decides_and_recovers_from_a_trip():
    task, arm, ft, run = _task(SafetyParams(force_limit=60.0, retract_distance=0.005, retract_speed=0.01))
    run(300)
    sup = task.supervisor.status
    assert sup.state == "active" and task.controller.status.phase in ("goto", "approach")
    ft.f_contact = np.array([0.0, 0.0, 70.0])  # something pushes the tool up, hard
    q_before = arm.q.copy()
    out = run(1)
    assert sup.trip.reason == "force"
    np.testing.assert_array_equal(out, q_before)  # frozen at the measured pose on that tick
    assert not np.array_equal(task.last_proposal, out)  # while the controller went on
    ok, why = task.recover()
    assert not ok and "retract" in why
    run(1500)
    assert sup.retract_done
    ok, why = task.recover()
    assert not ok and "force is still 70.0 N" in why
    ft.f_contact = np.zeros(3)
    run(1)
    held = task.supervisor.held_command
    assert task.task_state == "aborted" and task.estimate is None  # the trip ended the task
    assert task.recover() == (True, "")
    assert sup.state == "guard" and sup.recoveries == 1
    # recovered, the arm holds: the task does not start again by itself (issue 15)
    outs = [run(1) for _ in range(200)]
    np.testing.assert_array_equal(np.array(outs), np.array([held] * 200))
    assert task.controller.status.phase == "wait" and task.task_state == "aborted"
    # start_task: the controller starts over from the held pose on the next estimate, no jump
    task.start_task()
    task.estimate = (p_tip_of(Q0) - np.array([0.0, 0.0, 0.2]), np.array([1.0, 0.0, 0.0, 0.0]))
    outs = [run(1) for _ in range(50)]
    assert sup.state == "active" and not sup.tripped and task.task_state == "running"
    np.testing.assert_allclose(outs[0], held, atol=1e-5)  # one step of the goto from rest
    assert np.abs(np.diff(np.array([held] + outs), axis=0)).max() < 1e-4
    assert task.controller.status.phase == "goto"


def test_ready_to_activate_and_set_impedance_through_the_task():
    task, arm, ft, run = _task(SafetyParams(gain_ramp=0.25))
    run(5)
    assert task.ready_to_activate() == (True, "")
    task.set_impedance(ImpedanceParams(K_p=1500.0))
    assert task.controller._ramp.ticks == 250
    task.set_impedance(ImpedanceParams(), ramp_s=0.0)
    assert task.controller._ramp.ticks == 1
