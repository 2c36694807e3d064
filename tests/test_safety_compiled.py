"""The safety supervisor's compiled common tick (pbvic/control/compiled_safety.py) against its Python reference,
bit for bit: two supervisors, one compiled, one not, on the same random ticks with every kind of event (limits
clamped, force and moment trips and recoveries, stale and future stamps, NaN samples and proposals, verdicts,
controller faults, ticks without a proposal or a measurement, float stamps), their commands and their whole
state compared."""

import json
import math

import numpy as np
import pytest

from pbvic.control import compiled_safety as cs
from pbvic.control.layouts import WRENCH_LAYOUT, WRENCH_SIZE
from pbvic.control.safety import SafetyParams, SafetySupervisor
from pbvic.kinematics import Kinematics
from pbvic.types import EstimatorVerdict, JointState, Status, WrenchSample, frozen_array

pytestmark = pytest.mark.skipif(not cs.AVAILABLE, reason="numba is not installed")  # it is where the suite runs

MS = 1_000_000
Q0 = np.array([0.0, 0.3, -0.2, 0.0, 1.47, math.pi])
KIN = Kinematics()
_H, _M = WRENCH_LAYOUT["h_e_unfiltered"][0], WRENCH_LAYOUT["m_s_comp"][0]


class BufCtl:
    """A ControllerStatus as the supervisor reads it, its raw wrench in a compiled pipeline's buffer."""

    def __init__(self):
        self.wrench_buffer = np.zeros(WRENCH_SIZE)
        self.measured = True
        self.h_e = [0.0, 0.0, 0.0]
        self.in_contact = False
        self.phase = "wait"
        self.initialised = True
        self.fault = ""

    @property
    def h_e_raw(self):
        return self.wrench_buffer[_H:_H + 3].tolist()

    @property
    def m_sensor(self):
        return self.wrench_buffer[_M:_M + 3].tolist()


def _state(sup: SafetySupervisor) -> dict:
    if sup._in_kernel:
        sup._pull()
    keys = ("_guard_q", "_sent", "_t_sent", "_v_prev", "_arm_ok_ns", "_ft_ok_ns", "_ft_nonfinite", "_hold_q",
            "_last_f2", "_last_m2")
    d = {k: getattr(sup, k) for k in keys}
    d["_sent_arr"] = None if sup._sent_arr is None else sup._sent_arr.tolist()
    d["status"] = sup.status.snapshot()
    return d


def _text(d: dict) -> str:
    """A snapshot as text (a NaN value, e.g. a trip's, equals itself there)."""
    return json.dumps(d, sort_keys=True, default=str)


def _same(a, b) -> bool:
    if a is None or b is None:
        return a is None and b is None
    return np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_compiled_common_tick_is_the_reference_bit_for_bit(seed):
    rng = np.random.default_rng(seed)
    P = SafetyParams(force_limit=60.0, moment_limit=4.0, arm_max_age=0.01, ft_max_age=0.02,
                     estimate_max_age=0.3, limit_action=("clamp", "hold")[seed % 2],
                     force_action=("retract", "hold")[seed % 2])
    fast, ref = SafetySupervisor(P, KIN, compiled=True), SafetySupervisor(P, KIN, compiled=False)
    assert fast._kernel is not None and ref._kernel is None
    passed = [0]
    kernel = fast._kernel

    def counting(*a):
        r = kernel(*a)
        passed[0] += r == cs.PASSED
        return r

    fast._kernel = counting
    ctl = BufCtl()
    q = Q0.copy()
    q_cmd = Q0.copy()
    v = np.zeros(6)
    event, event_left = "", 0
    n_ticks = 6000
    for k in range(n_ticks):
        now = k * MS
        if event_left == 0:  # a new stretch: mostly quiet, else one kind of trouble for a few ticks
            if rng.random() < 0.6:
                event, event_left = "", int(rng.integers(50, 300))
            else:
                event = rng.choice(["clamp", "force", "moment", "stale_arm", "stale_ft", "nan_q", "nan_ft",
                                    "est_old", "est_future", "degraded", "failed", "fault", "none", "unmeasured",
                                    "float_stamp", "lost", "limit"])
                event_left = int(rng.integers(1, 30))
        event_left -= 1
        if k == 5:
            ctl.phase = "goto"
        # the controller's proposal: a smooth walk (its velocity within the acceleration limit), or trouble
        v = np.clip(v + rng.normal(0.0, 0.01, 6), -0.5, 0.5)
        q_cmd = q_cmd + v * 1e-3
        if event == "clamp":
            q_cmd = q_cmd + rng.normal(0.0, 2e-4, 6) * rng.choice([1.0, 10.0, 30.0])
        proposal = q_cmd.copy()
        if event == "limit":
            proposal[int(rng.integers(6))] = KIN.q_max[0] + 1.0
        elif event == "nan_q" and rng.random() < 0.5:
            proposal[2] = np.nan
        elif event == "none":
            proposal = None
        # the measurement
        f = rng.normal(0.0, 5.0, 3)
        m = rng.normal(0.0, 0.3, 3)
        if event == "force":
            f[2] = rng.choice([59.9, 60.0, 61.0, np.nan, np.inf])
        if event == "moment":
            m[0] = rng.choice([3.99, 4.0, 4.5, np.nan])
        ctl.wrench_buffer[_H:_H + 3] = f
        ctl.wrench_buffer[_M:_M + 3] = m
        ctl.h_e = f.tolist()
        ctl.in_contact = bool(abs(f[2]) > 10.0)
        ctl.measured = event != "unmeasured"
        ctl.fault = "impedance went non-finite" if event == "fault" else ""
        q_meas = q.copy()
        if event == "nan_q":
            q_meas[1] = np.nan
        raw = rng.normal(0.0, 1.0, 6)
        if event == "nan_ft":
            raw[int(rng.integers(6))] = np.nan
        arm_t = now - (int(rng.integers(5, 20)) * MS if event == "stale_arm" else 0)
        ft_t = now - (int(rng.integers(10, 40)) * MS if event == "stale_ft" else 0)
        if event == "float_stamp":
            arm_t = float(arm_t) + 0.25
        status = Status.LOST if event == "lost" else Status.OK
        js = JointState(arm_t, k, status, frozen_array(q_meas))
        ws = WrenchSample(ft_t, k, Status.OK, frozen_array(raw[:3]), frozen_array(raw[3:]))
        est = None if k < 50 else now - int(rng.integers(0, 30)) * MS
        if event == "est_old":
            est = now - 400 * MS
        elif event == "est_future":
            est = now + 10 * MS
        verdict = {"degraded": EstimatorVerdict.DEGRADED, "failed": EstimatorVerdict.FAILED}.get(event,
                                                                                                 EstimatorVerdict.OK)
        outs = [s.step(now, js, ws, None if proposal is None else proposal.copy(), ctl, est, verdict)
                for s in (fast, ref)]
        assert _same(*outs), (k, event, outs)
        assert _text(fast.status.snapshot()) == _text(ref.status.snapshot()), (k, event)
        if outs[1] is not None:
            q = np.array(outs[1])
        if ref.status.tripped and rng.random() < 0.2:  # recover now and then (refused while the cause lasts)
            held = ref.held_command
            assert _same(fast.held_command, held), k
            result = fast.recover(now)
            assert result == ref.recover(now), k
            if result[0] and held is not None:  # the controller starts over from the held pose
                q_cmd, v = held.copy(), np.zeros(6)
        if k % 97 == 0 or ref.status.tripped:
            a, b = _state(fast), _state(ref)
            for key in b:
                assert _same(a[key], b[key]) if key != "status" else _text(a[key]) == _text(b[key]), (k, event, key)
    st = ref.status
    # the run met every kind of tick, and most of its quiet ones took the compiled path
    assert st.trips >= 3 and st.recoveries >= 1 and sum(st.clamps.values()) >= 1, st.snapshot()
    assert passed[0] > n_ticks // 4, (passed[0], st.snapshot())


def test_a_supervisor_without_the_compiled_pipeline_runs_the_reference():
    """A controller status without a wrench buffer (the reference pipeline) and PBVIC_COMPILED=0 both give the
    reference path."""
    sup = SafetySupervisor(SafetyParams(), KIN, compiled=True)
    calls = [0]
    kernel = sup._kernel
    sup._kernel = lambda *a: calls.__setitem__(0, calls[0] + 1) or kernel(*a)

    class Plain:  # what test_safety.py's ticks pass: the lists, no buffer
        measured, h_e_raw, m_sensor, h_e = True, [0.0] * 3, [0.0] * 3, [0.0] * 3
        in_contact, phase, initialised, fault = False, "goto", True, ""

    ctl = Plain()
    for k in range(20):
        z = frozen_array(np.zeros(3))
        js = JointState(k * MS, k, Status.OK, frozen_array(Q0))
        out = sup.step(k * MS, js, WrenchSample(k * MS, k, Status.OK, z, z), Q0.copy(), ctl)
        np.testing.assert_array_equal(out, Q0)
    assert sup.status.state == "active" and calls[0] == 0


def test_samples_the_kernel_cannot_take_go_to_the_reference_never_out_of_the_tick():
    """Stamps beyond int64, a joint array of ints, a status whose `measured` is not a bool: the same command as
    the reference's, no exception out of the tick."""
    fast, ref = SafetySupervisor(SafetyParams(), KIN, compiled=True), SafetySupervisor(SafetyParams(), KIN,
                                                                                        compiled=False)
    ctl = BufCtl()
    ctl.phase = "goto"
    z = frozen_array(np.zeros(3))
    for k in range(30):
        now = k * MS if k < 20 else 2 ** 64 + k * MS  # from tick 20 beyond int64
        q = frozen_array(Q0) if k % 7 else frozen_array(np.round(Q0).astype(np.int64))
        ctl.measured = True if k % 5 else 1
        outs = [s.step(now, JointState(now, k, Status.OK, q), WrenchSample(now, k, Status.OK, z, z), Q0.copy(), ctl)
                for s in (fast, ref)]
        assert _same(*outs), (k, outs)
        assert _text(fast.status.snapshot()) == _text(ref.status.snapshot()), k
