"""The fused tick (pbvic/control/compiled_tick.py) against its references: the planner's and the contact
detector's kernels bit for bit with TaskPlanner and ContactDetector (every phase, both filters, the speed limit,
the settle ring, the timeout, rejected times), the FK of tip and sensor with Pinocchio's to 1e-12, and the whole
controller — the fused path in its steady state, the reference sequence on every other tick — against the Python
reference controller on the same inputs (commands to 1e-9, every hold reason, counter and phase equal),
through new and stale estimates, non-finite and malformed samples, a hold request, a gain ramp and a fault."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pbvic.control import compiled, compiled_tick
from pbvic.control.controller import Controller, ControllerConfig
from pbvic.control.impedance import ImpedanceParams
from pbvic.control.planner import PHASES, CompiledTaskPlanner, PlannerParams, TaskPlanner
from pbvic.control.wrench import CompiledContactDetector, ContactDetector
from pbvic.kinematics import Kinematics
from pbvic.spatial import quat_exp, quat_to_rot
from pbvic.types import JointState, ObjectEstimate, Status, WrenchSample, frozen_array

pytestmark = pytest.mark.skipif(not compiled.AVAILABLE, reason="numba is a dependency: never skipped where it runs")

Q0 = np.array([0.0, 0.3, -0.2, 0.0, 1.47, math.pi])
PLANNER_STATE = ("p_d", "q_d", "v_d", "w_d", "filt_p", "filt_q", "_mid_p", "_mid_q", "_a", "_va", "_target", "s",
                 "phase", "t_target", "t_hold_start", "hold_timeout", "filter_limited", "rejected", "_blk_min",
                 "_blk_max", "_blk_i", "_blk_count", "_blk_filled", "has_estimate", "started", "t_goto",
                 "raw_p", "raw_q", "_ff_on", "_ff_v", "_ff_w", "_ff_dp", "_ff_dq")


def _planner_pair(P, ticks, rng, h_none_every=0, t_nan_at=(), moving=True, quiet_after=None, twist=False):
    """Drive a reference and a compiled planner with the same noisy 26 Hz estimates (none after
    ``quiet_after`` ticks: the filter converges, the retract can end) and forces; every state field equal after
    every tick (bit for bit). ``twist``: the estimates carry a noisy velocity (translating and turning), an age
    and their interval. Returns the phases seen."""
    ref, comp = TaskPlanner(P), CompiledTaskPlanner(P)
    o = np.array([0.6, 0.1, 0.3])
    q = quat_exp([0.1, -0.05, 0.2])
    for pl in (ref, comp):
        pl._set_estimate(tuple(o.tolist()), tuple(q.tolist()))
        pl.start(0.0, (0.55, 0.12, 0.42), tuple(quat_exp([3.0, 0.1, 0.0]).tolist()))
    seen = set()
    for k in range(1, ticks):
        t = math.nan if k in t_nan_at else k * 1e-3
        if k % 38 == 0 and (quiet_after is None or k < quiet_after):
            drift = np.array([0.0, 0.0, 2e-6 * k]) if moving else 0.0
            o2 = tuple((o + rng.normal(0.0, 2e-4, 3) + drift).tolist())
            q2 = tuple(quat_exp(rng.normal(0.0, 2e-3, 3) + [0.1, -0.05, 0.2]).tolist())
            if twist:
                v = tuple((np.array([0.0, 0.0, 2e-3]) + rng.normal(0.0, 2e-4, 3)).tolist())
                w = tuple((np.array([0.0, 0.0, 0.03]) + rng.normal(0.0, 5e-3, 3)).tolist())
                age, interval = float(rng.uniform(0.0, 0.06)), 0.038
                ref._set_estimate(o2, q2, v, w, age, interval)
                comp._set_estimate(o2, q2, v, w, age, interval)
            else:
                ref._set_estimate(o2, q2)
                comp._set_estimate(o2, q2)
        h = None if h_none_every and k % h_none_every == 0 else (0.3, -0.2, 20.0 + rng.normal(0.0, 0.4))
        assert ref.step(t, h) == comp.step(t, h)
        seen.add(ref.phase)
        for name in PLANNER_STATE:
            a, b = getattr(ref, name), getattr(comp, name)
            if isinstance(a, (list, tuple)):
                a, b = list(a), list(b)
            assert a == b, (k, name, a, b)
    return seen


@pytest.mark.parametrize("order", [1, 2])
def test_the_planner_kernel_equals_the_reference_bit_for_bit_through_every_phase(order):
    rng = np.random.default_rng(order)
    P = PlannerParams(p_i_o=(0.0, 0.0, 0.02), p_f_o=(0.001, 0.0, -0.003), v_c=0.02, a_c=0.2, t_hold=0.3,
                      settle_window=0.1, settle_pp=2.0, v_filter_max=0.004, filter_order=order, tau_filter=0.2)
    seen = _planner_pair(P, 9000, rng, h_none_every=97, t_nan_at={500, 2001}, quiet_after=3500)
    assert seen == set(PHASES) - {"wait"}


@pytest.mark.parametrize("order", [1, 2])
def test_the_planner_kernel_equals_the_reference_on_a_moving_object(order):
    """Estimates with a twist: the filter's stages and the path carried by it, v_d and w_d with the surface's
    own velocity, the twist's low-pass and clip; bit for bit through every phase."""
    rng = np.random.default_rng(10 + order)
    P = PlannerParams(p_i_o=(0.0, 0.0, 0.02), p_f_o=(0.001, 0.0, -0.003), v_c=0.02, a_c=0.2, t_hold=0.3,
                      settle_window=0.1, settle_pp=2.0, v_filter_max=0.004, filter_order=order, tau_filter=0.2,
                      w_object_max=0.031)
    seen = _planner_pair(P, 9000, rng, h_none_every=97, t_nan_at={500, 2001}, quiet_after=3500, twist=True)
    assert seen == set(PHASES) - {"wait"}


def test_the_planner_kernel_equals_the_reference_when_the_press_never_settles():
    """A force too noisy to settle: the hold times out and the planner retracts (hold_timeout), equal."""
    rng = np.random.default_rng(3)
    P = PlannerParams(p_i_o=(0.0, 0.0, 0.01), p_f_o=(0.0, 0.0, -0.002), v_c=0.02, a_c=0.2, t_hold=0.3,
                      settle_window=0.1, settle_pp=0.01, t_wait_max=0.4, goto=False)
    seen = _planner_pair(P, 2500, rng, moving=False)
    assert "retract" in seen and "hold" not in seen


def test_a_planner_without_a_start_waits_and_forgets_alike():
    P = PlannerParams()
    ref, comp = TaskPlanner(P), CompiledTaskPlanner(P)
    assert ref.step(0.001) == comp.step(0.001) == "wait"
    for pl in (ref, comp):
        pl.set_estimate([0.5, 0.0, 0.2], [1.0, 0.0, 0.0, 0.0])
        pl.start(0.0)
        pl.step(0.001)
        pl.forget()
    assert (ref.phase, ref.raw_p, ref.has_estimate, ref.started) == (comp.phase, comp.raw_p, comp.has_estimate,
                                                                      comp.started) == ("wait", None, False, False)
    assert comp.step(0.002) == "wait"


def test_the_contact_kernel_equals_the_reference_bit_for_bit():
    rng = np.random.default_rng(7)
    ref, comp = ContactDetector(10.0, 5.0, 0.05), CompiledContactDetector(10.0, 5.0, 0.05)
    f = 0.0
    for k in range(6000):
        f = min(max(f + rng.normal(0.0, 1.5), 0.0), 30.0)
        h = [0.1, 0.0, f] if k % 531 else [math.nan, 0.0, 0.0]
        t = k * 1e-3 if k % 777 else math.inf
        assert ref.update(t, h) == comp.update(t, h)
        assert (ref.in_contact, ref._t_above, ref.transitions, ref.t_changed, ref.rejected) == (
            comp.in_contact, comp._t_above, comp.transitions, comp.t_changed, comp.rejected), k
    assert ref.transitions > 10 and ref.rejected > 10
    comp.reset()
    assert comp.in_contact is False and comp._t_above is None


def test_the_compiled_fk_of_tip_and_sensor_equals_pinocchios():
    kin = Kinematics()
    tip, sensor = compiled.chain_of(kin), compiled.chain_of(kin, kin.sensor_frame)
    arena = compiled_tick.TickArena(100)
    compiled.ClikBuffers(tip, arena.clik_st, arena.clik_geo)
    frames = compiled_tick.MeasuredFrames(arena, tip, sensor, kin.tip_frame, kin.sensor_frame)
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.uniform(kin.q_min, kin.q_max)
        kin.update_poses(q)
        frames.update_poses(q)
        for name in ("p_tip", "R_tip", "p_sensor", "R_sensor"):
            assert np.abs(getattr(frames, name) - getattr(kin, name)).max() < 1e-12, name
    assert frames.R_sensor.flags.f_contiguous and np.shares_memory(frames.R_sensor, arena.f)


class _Plane:
    """Ideal servo and a stiff plane under the tip (the F/T reads tool weight plus contact), stepping on the
    commands of the controller it follows."""

    def __init__(self):
        self.kin = Kinematics()
        p_tip, _ = self.kin.tip_pose(Q0)
        self.o, self.q_o = p_tip - np.array([0.0, 0.0, 0.03]), quat_exp([0.02, -0.03, 0.1])
        self.R_o = quat_to_rot(self.q_o)
        self.q = Q0.copy()
        self.seq = 0

    def sense(self, t):
        k = self.kin
        k.update_poses(self.q)
        n = self.R_o[:, 2]
        f_c = 46000.0 * max(-float(n @ (k.p_tip - self.o)), 0.0) * n
        g = 0.6 * k.R_sensor.T @ np.array([0.0, 0.0, -9.81])
        fs = g + k.R_sensor.T @ f_c
        ts = np.cross([0.0, 0.0, 0.07], g) + np.cross(k.R_sensor.T @ (k.p_tip - k.p_sensor), k.R_sensor.T @ f_c)
        self.seq += 1
        return self.seq, fs, ts


def _config():
    return ControllerConfig(impedance=ImpedanceParams(D_p=1900.0),
                            planner=PlannerParams(p_i_o=(0.0, 0.0, 0.01), p_f_o=(0.0, 0.0, -0.02), v_c=0.05,
                                                  a_c=0.5, t_hold=0.8, tau_filter=0.1, settle_window=0.1),
                            estimate_max_age=0.2)


def test_the_fused_controller_equals_the_reference_on_the_same_inputs():
    """Both controllers get the same samples (the world follows the reference's commands). The fused one takes
    its kernel on most ticks and the reference sequence on the others; every output equals the reference's:
    commands to 1e-9, hold reasons, counters, phases, contact, the task's state."""
    world = _Plane()
    ref, fused = Controller(dataclass_replace(_config(), compiled=False)), Controller(_config())
    assert fused._tick is not None and ref._tick is None
    calls = []
    kernel = fused._tick

    def counted(*a):
        calls.append(1)
        return kernel(*a)

    fused._tick = counted
    est = None
    phases = set()
    n = 3600
    for k in range(n):
        t = k * 1e-3
        t_ns = k * 1_000_000
        seq, fs, ts = world.sense(t)
        q = world.q.copy()
        status = Status.OK
        if k in (700, 1900):
            q[2] = math.nan  # a non-finite joint: joint_invalid
        if k in (701, 1901):
            fs = fs.copy()
            fs[0] = math.inf  # a non-finite force: wrench_invalid, counted
        if k == 702:
            status = Status.STALE  # joint_status
        if k % 38 == 0 and not 1200 <= k < 1500:  # 26 Hz estimates, none for 0.3 s: stale, held
            est = ObjectEstimate(t_ns - 20_000_000, k // 38, Status.OK, frozen_array(world.o),
                                 frozen_array(world.q_o), frozen_array(np.eye(6)),
                                 frozen_array([0.0, 0.0, 1e-4 * (k % 3)]), frozen_array([0.0, 2e-3 * (k % 2), 0.0]))
        js = JointState(t_ns, seq, status, frozen_array(q) if k % 5 else q)  # writeable arrays convert
        if k == 2200:
            js = JointState(t_ns, seq, status, np.repeat(q, 2)[::2])  # not contiguous: the reference takes it
        ws = WrenchSample(t_ns, seq, Status.OK, frozen_array(fs), frozen_array(ts))
        if k == 2300:
            ws = (fs.tolist(), ts.tolist())  # a pair of lists: the reference takes it
        for c in (ref, fused):
            c.hold_request = "deactivated" if 1600 <= k < 1650 else ""
            if k == 1700:
                c.set_impedance(ImpedanceParams(D_p=2200.0, K_p=1200.0), ramp_s=0.2)
        q_ref, q_fused = ref.step(t, js, ws, est), fused.step(t, js, ws, est)
        if q_ref is None:
            assert q_fused is None
        else:
            assert np.abs(q_ref - q_fused).max() < 1e-9, k
        a, b = ref.status, fused.status
        for name in ("ticks", "integrated", "held", "hold_reason", "phase", "in_contact", "measured", "fault",
                     "initialised", "wrench_rejected"):
            assert getattr(a, name) == getattr(b, name), (k, name, getattr(a, name), getattr(b, name))
        assert a.holds == b.holds, k
        assert ref.task_state == fused.task_state and ref.task_time == fused.task_time, k
        assert np.abs(np.array(a.p_d) - np.array(b.p_d)).max() < 1e-9
        assert np.abs(np.array(ref.kin_meas.p_tip) - np.array(fused.kin_meas.p_tip)).max() < 1e-12
        phases.add(a.phase)
        if q_ref is not None:
            world.q = q_ref
    holds = ref.status.holds
    assert holds["joint_invalid"] == 2 and holds["wrench_invalid"] == 2 and holds["joint_status"] == 1
    assert holds["estimate_stale"] > 50 and holds["deactivated"] == 50
    assert {"settle", "hold", "retract"} <= phases, phases
    # the kernel ran on most ticks, and compiled nothing while it ran
    assert len(calls) > 0.8 * n, len(calls)
    assert len(compiled_tick.tick_packed.signatures) == 1


def test_a_non_finite_state_latches_the_fault_as_the_reference_does():
    """Gains the 1 ms step cannot integrate: the compliant frame blows up; the fused tick latches the same
    fault on the same tick and holds the last safe command."""
    world = _Plane()
    cfg = dataclass_replace(_config(), impedance=ImpedanceParams(K_p=1e9, D_p=1900.0))
    ref, fused = Controller(dataclass_replace(cfg, compiled=False)), Controller(cfg)
    est = (world.o, world.q_o)  # one object: taken once, then the fused path runs
    for k in range(1500):
        t = k * 1e-3
        seq, fs, ts = world.sense(t)
        js = JointState(k * 1_000_000, seq, Status.OK, frozen_array(world.q))
        ws = WrenchSample(k * 1_000_000, seq, Status.OK, frozen_array(fs), frozen_array(ts))
        q_ref, q_fused = ref.step(t, js, ws, est), fused.step(t, js, ws, est)
        assert (q_ref is None) == (q_fused is None)
        assert ref.status.fault == fused.status.fault, k
        if q_ref is not None:
            assert np.array_equal(np.isfinite(q_ref), np.isfinite(q_fused))
            world.q = q_ref
    assert fused.status.fault.startswith("impedance") and fused.status.holds["state_nonfinite"] > 100
    assert fused.status.holds == ref.status.holds


def test_an_exception_in_the_fused_tick_is_a_fault_not_a_crash():
    world = _Plane()
    ctl = Controller(_config())
    est = (world.o, world.q_o)

    def step(k):
        seq, fs, ts = world.sense(k * 1e-3)
        js = JointState(k * 1_000_000, seq, Status.OK, frozen_array(world.q))
        return ctl.step(k * 1e-3, js, WrenchSample(k * 1_000_000, seq, Status.OK, frozen_array(fs), frozen_array(ts)),
                        est)

    for k in range(50):
        world.q = step(k)

    def broken(*_):
        raise ZeroDivisionError("division by zero")

    ctl._tick = broken
    before = ctl.q_cmd
    np.testing.assert_array_equal(step(50), before)
    assert "ZeroDivisionError" in ctl.status.fault and ctl.status.hold_reason == "state_nonfinite"


def dataclass_replace(cfg, **kw):
    import dataclasses

    return dataclasses.replace(cfg, **kw)


def _sample(world, k):
    seq, fs, ts = world.sense(k * 1e-3)
    return (JointState(k * 1_000_000, seq, Status.OK, frozen_array(world.q)),
            WrenchSample(k * 1_000_000, seq, Status.OK, frozen_array(fs), frozen_array(ts)))


def test_the_kernel_reads_and_writes_nothing_before_the_planner_starts():
    """The planner's started flag is the kernel's first check: before the start it returns NOT_STARTED with the
    arena (the CLIK's int array within it) unchanged, and the controller runs the reference sequence."""
    world = _Plane()
    ctl = Controller(_config())
    assert np.shares_memory(ctl.clik._buf.ist, ctl._tick_f) and ctl.clik._buf.ist.dtype == np.int64
    ctl.wait_for_start()
    for k in range(5):  # initialised, no task: the planner waits
        world.q = ctl.step(k * 1e-3, *_sample(world, k), (world.o, world.q_o))
    assert ctl._fast and not ctl.planner.started and ctl.status.phase == "wait"
    before = ctl._tick_f.copy()
    js, ws = _sample(world, 5)
    assert ctl._tick(ctl._tick_f, js.q, ws.force, ws.torque, 0.005, ctl.task_time + ctl.dt) == \
        compiled_tick.NOT_STARTED < 0
    assert np.array_equal(ctl._tick_f, before, equal_nan=True)
    ctl.start_task()
    ticks = ctl.status.integrated
    for k in range(5, 10):
        world.q = ctl.step(k * 1e-3, *_sample(world, k), (world.o, world.q_o))
    assert ctl.planner.started and ctl.status.integrated == ticks + 5 and ctl.status.phase == "goto"


def test_the_fused_path_is_judged_again_wherever_its_conditions_change():
    """``Controller._fast`` (initialised, no fault, no hold request, no ramp) follows every write of them, from
    inside the controller and from outside (the service sets ``hold_request``, an operator clears a fault)."""
    world = _Plane()
    ctl = Controller(_config())
    assert not ctl._fast  # not initialised
    est = (world.o, world.q_o)
    k = 0

    def tick():
        nonlocal k
        world.q = ctl.step(k * 1e-3, *_sample(world, k), est)
        k += 1

    tick()
    assert ctl.status.initialised and ctl._fast
    ctl.hold_request = "deactivated"
    assert not ctl._fast
    tick()
    assert ctl.status.hold_reason == "deactivated"
    ctl.hold_request = ""
    assert ctl._fast
    ctl.status.fault = "CLIK: the joint set-point went non-finite"
    assert not ctl._fast
    tick()
    assert ctl.status.hold_reason == "state_nonfinite"
    ctl.clear_fault()
    assert ctl._fast and ctl.status.fault == ""
    ctl.set_impedance(ImpedanceParams(D_p=2000.0), ramp_s=0.003)
    assert not ctl._fast
    for _ in range(3):
        tick()
    assert ctl._ramp is None and ctl._fast
    snap = ctl.status.snapshot()
    assert "initialised" in snap and "fault" in snap and not any(key.startswith("_") for key in snap)
    # a controller without the fused tick never takes it
    ref = Controller(dataclass_replace(_config(), compiled=False))
    ref.step(0.0, *_sample(world, 0), est)
    assert ref.status.initialised and not ref._fast
