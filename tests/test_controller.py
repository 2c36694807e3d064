import dataclasses
import math

import numpy as np
import pytest

from pbvic.control.controller import HOLD_REASONS, Controller, ControllerConfig
from pbvic.control.impedance import ImpedanceParams
from pbvic.control.planner import PlannerParams
from pbvic.kinematics import Kinematics
from pbvic.spatial import quat_exp, quat_to_rot
from pbvic.types import JointState, ObjectEstimate, Status, WrenchSample, frozen_array

DT = 1e-3
K_E = 46000.0
G = np.array([0.0, 0.0, -9.81])
Q0 = np.array([0.0, 0.3, -0.2, 0.0, 1.47, math.pi])  # stick pointing down, tip at ≈ (0.977, 0, 0.839)


class PlaneWorld:
    """Ideal servo (q_meas = last q_cmd), a rigid-ish plane (K_e) through the object origin, an ideal
    F/T sensor reading the tool weight plus the contact force at the tip (environment-on-tool convention)."""

    def __init__(self, o, q_o, mass=0.6, com=(0, 0, 0.07)):
        self.kin = Kinematics()
        self.o, self.R_o = np.asarray(o, float), quat_to_rot(q_o)
        self.q_o = np.asarray(q_o, float)
        self.mass, self.com = mass, np.asarray(com, float)
        self.q = Q0.copy()
        self.seq = 0
        self.f_contact = np.zeros(3)

    def sense(self, t):
        self.kin.update(self.q)
        R_s, p_s, p_tip = self.kin.R_sensor, self.kin.p_sensor, self.kin.p_tip
        n = self.R_o[:, 2]
        depth = -float(n @ (p_tip - self.o))
        self.f_contact = K_E * max(depth, 0.0) * n
        fg_s = self.mass * R_s.T @ G
        fc_s = R_s.T @ self.f_contact
        force = fg_s + fc_s
        torque = np.cross(self.com, fg_s) + np.cross(R_s.T @ (p_tip - p_s), fc_s)
        self.seq += 1
        t_ns = int(round(t * 1e9))
        js = JointState(t_ns, self.seq, Status.OK, frozen_array(self.q))
        ws = WrenchSample(t_ns, self.seq, Status.OK, frozen_array(force), frozen_array(torque))
        return js, ws


def _config(**planner_kw):
    pk = dict(p_i_o=(0.0, 0.0, 0.02), p_f_o=(0.0, 0.0, -0.05), v_c=0.05, a_c=0.5, t_hold=1.0, tau_filter=0.1)
    pk.update(planner_kw)
    # D_p for stiff contact with one tick of loop delay (MATH §6.4: the paper's 26.3 is unstable here)
    return ControllerConfig(impedance=ImpedanceParams(D_p=1900.0), planner=PlannerParams(**pk))


def _object_below_tip():
    kin = Kinematics()
    p_tip, _ = kin.tip_pose(Q0)
    q_o = quat_exp([0.02, -0.03, 0.1])  # slightly tilted plane, yawed
    return p_tip - np.array([0.0, 0.0, 0.06]), q_o


def test_closed_loop_press_reaches_the_impedance_force():
    o, q_o = _object_below_tip()
    world = PlaneWorld(o, q_o)
    ctl = Controller(_config())
    est = (o, q_o)
    phases, forces, h_up, contact = [], [], [], []
    t = 0.0
    n_ticks = None
    k = 0
    while True:
        js, ws = world.sense(t)
        q_cmd = ctl.step(t, js, ws, est)
        assert q_cmd is not None and np.all(np.isfinite(q_cmd))
        world.q = q_cmd
        st = ctl.status
        phases.append(st.phase)
        forces.append(np.linalg.norm(world.f_contact))
        h_up.append(float(np.asarray(st.h_e) @ world.R_o[:, 2]))
        contact.append(st.in_contact)
        if n_ticks is None and st.phase == "done":
            n_ticks = k + 300  # 0.3 s at rest after the task
        k += 1
        t += DT
        if n_ticks is not None and k >= n_ticks:
            break
        assert t < 60.0, f"the task did not end (phase {st.phase})"
    assert sum(ctl.status.holds.values()) == 0
    seq = [p for i, p in enumerate(phases) if i == 0 or p != phases[i - 1]]
    # the hold is timed from the target reached and the force settled (a settle phase before it)
    assert seq == ["goto", "approach", "settle", "hold", "retract", "done"]
    assert phases.count("hold") == pytest.approx(1000, abs=1)  # t_hold = 1 s, from the settled press
    hold = [i for i, p in enumerate(phases) if p == "hold"]
    f_hold = np.array(forces)[hold]
    expected = 0.05 * 1020.0 * K_E / (1020.0 + K_E)  # 49.9 N, MATH §6.4
    assert np.mean(f_hold[-300:]) == pytest.approx(expected, rel=0.01)
    assert f_hold.max() < 1.5 * expected  # overshoot from the 5 cm/s approach, bounded
    # the measured h_e is the environment on the robot: it points out of the surface (§0.3)
    assert np.mean(np.array(h_up)[hold][-300:]) == pytest.approx(expected, rel=0.01)
    assert all(np.array(contact)[hold[100:]])
    assert not contact[-1] and forces[-1] == 0.0
    # done: p_d back at the approach start; the tip follows p_r (CLIK), which returns to p_d with the
    # slow free-space pole of this overdamped impedance (K_p/D_p ≈ 0.54 s⁻¹), so it is still above it
    kin = Kinematics()
    p_end, R_end = kin.tip_pose(world.q)
    np.testing.assert_allclose(world.R_o.T @ (np.array(ctl.status.p_d) - o), [0, 0, 0.02], atol=1e-12)
    np.testing.assert_allclose(p_end, ctl.status.p_r, atol=1e-4)
    z_end = (world.R_o.T @ (p_end - o))[2]
    assert 0.02 < z_end < 0.02 + expected / 1020.0


def test_free_space_reference_equals_desired_and_tool_weight_is_compensated():
    o, q_o = _object_below_tip()
    o = o - np.array([0.0, 0.0, 0.5])  # surface far below: no contact at all
    world = PlaneWorld(o, q_o)
    ctl = Controller(_config(p_i_o=(0.0, 0.0, 0.55), p_f_o=(0.0, 0.0, 0.52)))
    for k in range(1500):
        js, ws = world.sense(k * DT)
        world.q = ctl.step(k * DT, js, ws, (o, q_o))
        st = ctl.status
        assert st.h_e == [0.0, 0.0, 0.0]  # weight compensated below the deadband
        assert st.p_r == st.p_d and st.q_r == st.q_d
    assert not ctl.status.in_contact


def test_holds_the_measured_pose_until_the_first_estimate():
    ctl = Controller(_config())
    q_first = Q0 + 0.01
    z = np.zeros(3)
    out = ctl.step(0.0, q_first, (z, z), None)
    np.testing.assert_array_equal(out, q_first)
    assert ctl.status.phase == "wait"
    for k in range(1, 50):
        out = ctl.step(k * DT, Q0 + 0.02 * k, (z, z), None)  # measured joints move: the set-point holds
        np.testing.assert_array_equal(out, q_first)
    out[0] = 99.0  # the returned array is the caller's own copy
    assert ctl.step(0.05, Q0, (z, z), None)[0] == q_first[0]


@pytest.mark.parametrize("speed", [0.002, -0.004])
def test_the_press_follows_a_plane_moving_along_its_normal(speed):
    """A plane moving along its normal at a few mm/s (toward the tool and away), estimated exactly at 26 Hz
    with its velocity and a 40 ms latency: with the estimate's velocity the hold's force stays within 0.5 N of
    the static press's and the press settles while the plane moves; without it, the reference lags by v·τ and
    the force is off by about K·v·τ."""
    expected = 0.05 * 1020.0 * K_E / (1020.0 + K_E)

    def press(ff: bool):
        o0, q_o = _object_below_tip()
        world = PlaneWorld(o0, q_o)
        n = world.R_o[:, 2]
        ctl = Controller(_config(velocity_feedforward=ff, tau_filter=0.3, t_hold=3.0))
        est, forces, phases = None, [], []
        for k in range(9000):
            t = k * DT
            world.o = o0 + speed * t * n
            if k % 38 == 0 and t >= 0.04:
                t_e = t - 0.04
                est = ObjectEstimate(int(round(t_e * 1e9)), k, Status.OK, frozen_array(o0 + speed * t_e * n),
                                     frozen_array(q_o), frozen_array(np.eye(6) * 1e-6), frozen_array(speed * n),
                                     frozen_array(np.zeros(3)))
            js, ws = world.sense(t)
            q_cmd = ctl.step(t, js, ws, est)
            if q_cmd is not None:
                world.q = q_cmd
            forces.append(np.linalg.norm(world.f_contact))
            phases.append(ctl.status.phase)
        assert sum(ctl.status.holds.values()) == 0
        hold = [i for i, p in enumerate(phases) if p == "hold"]
        return (np.mean(np.array(forces)[hold[-1000:]]) if hold else math.nan), len(hold)

    f_on, n_on = press(True)
    f_off, _ = press(False)
    assert n_on > 1500, "the press did not settle while the plane moved"
    assert abs(f_on - expected) < 0.5, f_on
    lag = 1020.0 * K_E / (1020.0 + K_E) * abs(speed) * 0.3  # K·v·τ
    assert math.isnan(f_off) or abs(f_off - expected) > 0.5 * lag, f_off


def test_nothing_commanded_before_a_valid_tick():
    ctl = Controller(_config())
    z = np.zeros(3)
    assert ctl.step(0.0, JointState(0, 0, Status.LOST, frozen_array(np.zeros(6))), (z, z), None) is None
    assert ctl.status.holds["joint_status"] == 1


@pytest.mark.parametrize("fault", ["joint_stale", "joint_error", "joint_nan", "joint_shape", "wrench_lost",
                                   "wrench_none", "wrench_nan", "estimate_nan", "estimate_velocity_nan"])
def test_safety_hold_on_bad_input(fault):
    o, q_o = _object_below_tip()
    world = PlaneWorld(o, q_o)
    ctl = Controller(_config())
    q_cmd = None
    for k in range(300):  # into the goto phase, moving
        js, ws = world.sense(k * DT)
        q_cmd = ctl.step(k * DT, js, ws, (o, q_o))
        world.q = q_cmd
    assert ctl.status.phase == "goto"
    tt, p_r, e_state = ctl.task_time, list(ctl.imp.p_r), list(ctl.imp.e)
    q_c = ctl.clik.q_c.copy()
    js, ws = world.sense(0.3)
    est = (o, q_o)
    if fault == "joint_stale":
        js = JointState(js.t_ns, js.seq, Status.STALE, js.q)
        reason = "joint_status"
    elif fault == "joint_error":
        js = JointState(js.t_ns, js.seq, Status.ERROR, js.q)
        reason = "joint_status"
    elif fault == "joint_nan":
        q = np.array(js.q)
        q[2] = np.nan
        js = JointState(js.t_ns, js.seq, Status.OK, frozen_array(q))
        reason = "joint_invalid"
    elif fault == "joint_shape":
        js = np.zeros(5)
        reason = "joint_invalid"
    elif fault == "wrench_lost":
        ws = WrenchSample(ws.t_ns, ws.seq, Status.LOST, ws.force, ws.torque)
        reason = "wrench_status"
    elif fault == "wrench_none":
        ws = None
        reason = "wrench_status"
    elif fault == "wrench_nan":
        ws = WrenchSample(ws.t_ns, ws.seq, Status.OK, frozen_array([0, np.inf, 0]), ws.torque)
        reason = "wrench_invalid"
    elif fault == "estimate_nan":
        est = (o, [np.nan, 0, 0, 1.0])
        reason = "estimate_invalid"
    else:  # a pose that is fine with a velocity that is not
        est = ObjectEstimate(300_000_000, 9, Status.OK, frozen_array(o), frozen_array(q_o), frozen_array(np.eye(6)),
                             frozen_array([0.0, np.nan, 0.0]), frozen_array(np.zeros(3)))
        reason = "estimate_invalid"
    for _ in range(3):
        out = ctl.step(0.3, js, ws, est)
        np.testing.assert_array_equal(out, q_cmd)  # the last command, again
    st = ctl.status
    assert st.held and st.hold_reason == reason
    assert st.holds[reason] == 3 and sum(st.holds.values()) == 3
    # nothing integrated on bad data
    assert ctl.task_time == tt and ctl.imp.p_r == p_r and ctl.imp.e == e_state
    np.testing.assert_array_equal(ctl.clik.q_c, q_c)
    if fault == "wrench_nan":
        assert st.wrench_rejected == 3
    # good data again: resumes from where it was, no jump
    js, ws = world.sense(0.301)
    out = ctl.step(0.301, js, ws, (o, q_o))
    assert not ctl.status.held
    assert np.abs(out - q_cmd).max() < 5e-3
    assert ctl.task_time == pytest.approx(tt + DT)


def test_stale_estimate_is_ignored_not_held():
    class Est:
        def __init__(self, p, q, status):
            self.p, self.q, self.status = p, q, status

    o, q_o = _object_below_tip()
    world = PlaneWorld(o, q_o)
    ctl = Controller(_config())
    js, ws = world.sense(0.0)
    ctl.step(0.0, js, ws, Est(o, q_o, Status.OK))
    ctl.step(0.001, js, ws, Est(o + 1.0, q_o, Status.STALE))
    assert not ctl.status.held
    np.testing.assert_allclose(ctl.planner.raw_p, o)


def test_config_validated():
    with pytest.raises(ValueError, match="dt"):
        ControllerConfig(dt=0.002)  # sub-configs still at 1 ms
    with pytest.raises(ValueError, match="dt"):
        ControllerConfig(dt=-1.0)
    assert set(HOLD_REASONS) == set(Controller().status.holds)


def test_bench_runs_in_contact_without_holds():
    from pbvic.control.bench import bench_control_step

    r = bench_control_step(reps=50, warmup=150)  # no timing assertions: shared machine
    assert r["phase"] == "hold" and r["in_contact"]
    assert r["reps"] == 50
    assert 0 < r["p50"] <= r["p99"] <= r["max"]
    with pytest.raises(ValueError, match="reps"):
        bench_control_step(reps=0)


def test_status_snapshot_is_a_copy():
    o, q_o = _object_below_tip()
    world = PlaneWorld(o, q_o)
    ctl = Controller(_config())
    for k in range(5):
        js, ws = world.sense(k * DT)
        world.q = ctl.step(k * DT, js, ws, (o, q_o))
    snap = ctl.status.snapshot()
    assert snap["phase"] == "goto" and snap["ticks"] == 5 and snap["initialised"]
    assert set(HOLD_REASONS) <= set(snap["holds"])
    for key in ("p_d", "p_r", "h_e", "sigma_min", "lambda2", "rate_limited", "pos_limited", "wrench_rejected"):
        assert key in snap
    p_r = list(snap["p_r"])
    js, ws = world.sense(0.005)
    ctl.step(0.005, js, ws, (o, q_o))
    assert snap["p_r"] == p_r  # not aliased to the live list


def test_nonfinite_time_holds():
    ctl = Controller(_config())
    z = np.zeros(3)
    ctl.step(0.0, Q0, (z, z), None)
    out = ctl.step(float("nan"), Q0 + 0.1, (z, z), None)
    np.testing.assert_array_equal(out, Q0)
    assert ctl.status.holds["time_invalid"] == 1
    ctl.step("later", Q0, (z, z), None)
    assert ctl.status.holds["time_invalid"] == 2


def test_a_nonfinite_state_latches_a_fault_and_holds_the_last_safe_command():
    """Gains the 1 ms step cannot integrate (the scenario loader refuses them; the library does not): the
    impedance diverges, the controller latches a fault, holds the last finite command and never raises."""
    o, q_o = _object_below_tip()
    world = PlaneWorld(o, q_o)
    ctl = Controller(dataclasses.replace(_config(), impedance=ImpedanceParams(K_p=1e9, D_p=1900.0)))
    last_ok, cmds = None, []
    for k in range(4000):  # the tip touches the plane after ≈ 1.5 s: the impedance diverges in contact
        js, ws = world.sense(k * DT)
        q_cmd = ctl.step(k * DT, js, ws, (o, q_o))
        assert q_cmd is not None and np.all(np.isfinite(q_cmd))
        cmds.append(q_cmd)
        if not ctl.status.fault:
            last_ok = q_cmd
        world.q = q_cmd
    st = ctl.status
    assert st.fault.startswith("impedance")
    assert st.held and st.hold_reason == "state_nonfinite" and st.holds["state_nonfinite"] > 100
    held = cmds[-st.holds["state_nonfinite"]:]
    assert all(np.array_equal(c, last_ok) for c in held)  # the last safe command, every tick
    ctl.clear_fault()
    assert not ctl.status.fault and ctl.imp.e == [0.0, 0.0, 0.0] and ctl.imp.de == [0.0, 0.0, 0.0]


def _steady_controller():
    """A controller 50 ticks into its press on a plane (a new estimate tuple every tick), and its world."""
    o, q_o = _object_below_tip()
    world = PlaneWorld(o, q_o)
    ctl = Controller(_config())
    for k in range(50):
        ctl.step(k * DT, *world.sense(k * DT), (o, q_o))
    return ctl, world, (o, q_o)


def _broken(*_):
    raise ZeroDivisionError("float division by zero")


def test_an_exception_inside_the_tick_is_a_fault_not_a_crash(monkeypatch):
    ctl, world, (o, q_o) = _steady_controller()
    broken = _broken
    monkeypatch.setattr(ctl.clik, "_step", broken)  # the reference sequence's CLIK step
    if getattr(ctl, "_tick", None) is not None:  # and the fused kernel, which takes a new estimate too
        monkeypatch.setattr(ctl, "_tick", broken)
    before = ctl.q_cmd
    out = ctl.step(50 * DT, *world.sense(50 * DT), (o, q_o))
    np.testing.assert_array_equal(out, before)
    assert "ZeroDivisionError" in ctl.status.fault and ctl.status.hold_reason == "state_nonfinite"


def test_an_exception_in_the_planners_intake_of_a_new_estimate_is_a_fault_not_a_crash(monkeypatch):
    """A new estimate on a steady-state tick goes to the planner on the fused path too: its error latches."""
    ctl, world, (o, q_o) = _steady_controller()
    monkeypatch.setattr(ctl.planner, "_set_estimate", _broken)
    before = ctl.q_cmd
    out = ctl.step(50 * DT, *world.sense(50 * DT), (o, q_o))  # a new tuple: a new estimate
    np.testing.assert_array_equal(out, before)
    assert "ZeroDivisionError" in ctl.status.fault and ctl.status.hold_reason == "state_nonfinite"


def test_a_stale_estimate_makes_the_controller_hold():
    """The planner never acts on an old pose: an estimate (stamped with its exposure) older than
    estimate_max_age holds the controller until a fresh one comes."""
    from types import SimpleNamespace

    o, q_o = _object_below_tip()
    world = PlaneWorld(o, q_o)
    ctl = Controller(dataclasses.replace(_config(), estimate_max_age=0.2))

    def est(t):
        return SimpleNamespace(t_ns=int(round(t * 1e9)), p=o, q=q_o)

    e = est(0.0)
    for k in range(150):  # fresh: integrated
        ctl.step(k * DT, *world.sense(k * DT), e)
    assert not ctl.status.held
    for k in range(150, 400):  # no new estimate for 0.4 s: held from 0.2 s on
        out = ctl.step(k * DT, *world.sense(k * DT), e)
    assert ctl.status.held and ctl.status.hold_reason == "estimate_stale"
    assert ctl.status.measured  # held, but measured: the estimator still gets the control stream's rows
    assert ctl.status.holds["estimate_stale"] == pytest.approx(200, abs=2)
    np.testing.assert_array_equal(out, ctl.q_cmd)
    old = est(0.1)  # a new estimate that is itself too old is not taken either
    ctl.step(0.4, *world.sense(0.4), old)
    assert ctl.status.hold_reason == "estimate_stale"
    ctl.step(0.401, *world.sense(0.401), est(0.39))
    assert not ctl.status.held
    with pytest.raises(ValueError, match="estimate_max_age"):
        ControllerConfig(estimate_max_age=0.0)
