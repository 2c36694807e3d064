"""Values that fail closed (issue 15): an estimate stamped in the future is not fresh anywhere its age is
checked (the safety supervisor, the activation check, the controller — one rule,
:func:`pbvic.control.freshness.is_fresh`), and a non-finite force or moment trips the force limit and never
refreshes the F/T watchdog."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pbvic.control.controller import Controller, ControllerConfig
from pbvic.control.freshness import FUTURE_TOLERANCE_S, age_text, is_fresh
from pbvic.control.safety import SafetyParams, SafetySupervisor
from pbvic.kinematics import Kinematics
from pbvic.types import JointState, ObjectEstimate, Status, WrenchSample, frozen_array

MS = 1_000_000
Q0 = np.array([0.0, 0.3, -0.2, 0.0, 1.47, math.pi])
KIN = Kinematics()
Z3 = frozen_array(np.zeros(3))


def test_is_fresh_bounds_the_age_on_both_sides_and_refuses_nan():
    assert is_fresh(0.0, 0.5) and is_fresh(0.5, 0.5) and is_fresh(-FUTURE_TOLERANCE_S, 0.5)
    assert not is_fresh(0.5001, 0.5)
    assert not is_fresh(-FUTURE_TOLERANCE_S - 1e-6, 0.5)  # stamped in the future: not fresh
    assert not is_fresh(-1e9, math.inf) and is_fresh(1e9, math.inf)
    assert not is_fresh(math.nan, 0.5) and not is_fresh(math.nan, math.inf)
    assert age_text(-0.02) == "stamped 20.0 ms in the future" and age_text(0.25) == "0.250 s old"


# --- the safety supervisor ----------------------------------------------------------------------------------
def _ctl(phase="goto"):
    return SimpleNamespace(measured=True, h_e_raw=[0.0] * 3, m_sensor=[0.0] * 3, h_e=[0.0] * 3, in_contact=False,
                           phase=phase, initialised=True, fault="")


def _samples(t_ns, force=Z3, torque=Z3, ft_t_ns=None):
    return (JointState(t_ns, 0, Status.OK, frozen_array(Q0)),
            WrenchSample(t_ns if ft_t_ns is None else ft_t_ns, 0, Status.OK, frozen_array(force), frozen_array(torque)))


def _active(sup, t_ns=0):
    """Guard on the first tick, released on the second (the controller proposes the held pose)."""
    sup.step(t_ns, *_samples(t_ns), Q0.copy(), _ctl("wait"))
    sup.step(t_ns + MS, *_samples(t_ns + MS), Q0.copy(), _ctl())
    assert sup.status.state == "active"
    return t_ns + 2 * MS


@pytest.mark.parametrize("lead_ms, trips", [(0.0, False), (4.0, False), (6.0, True), (3.6e6, True)])
def test_the_supervisor_trips_on_an_estimate_stamped_in_the_future(lead_ms, trips):
    sup = SafetySupervisor(SafetyParams(), KIN)
    t = _active(sup, 10_000 * MS)
    sup.step(t, *_samples(t), Q0.copy(), _ctl(), t + int(lead_ms * MS))
    assert sup.status.tripped is trips
    if trips:
        trip = sup.status.trip
        assert trip.reason == "estimate_stale" and "in the future" in trip.detail and trip.value < 0


def test_activation_is_refused_for_an_estimate_or_a_sample_stamped_in_the_future():
    sup = SafetySupervisor(SafetyParams(), KIN)
    now = 10_000 * MS
    js, ws = _samples(now)
    assert sup.ready_to_activate(now, js, ws, now - 100 * MS) == (True, "")
    ok, why = sup.ready_to_activate(now, js, ws, now + 50 * MS)
    assert not ok and "stamped 50.0 ms in the future" in why
    js, ws = _samples(now, ft_t_ns=now + 20 * MS)
    ok, why = sup.ready_to_activate(now, js, ws)
    assert not ok and "F/T stream is stale" in why and "in the future" in why


def test_the_controller_holds_on_an_estimate_stamped_in_the_future():
    ctl = Controller(ControllerConfig())
    p_tip, _ = KIN.tip_pose(Q0)
    t0 = 100.0
    w = frozen_array(np.array([0.0, 0.0, -5.886]))

    def tick(k, est):
        t_ns = int(round((t0 + k * 1e-3) * 1e9))
        return ctl.step(t0 + k * 1e-3, JointState(t_ns, k, Status.OK, frozen_array(Q0)),
                        WrenchSample(t_ns, k, Status.OK, w, Z3), est)

    def est_at(t_ns):
        return ObjectEstimate(t_ns, 1, Status.OK, p_tip - np.array([0.0, 0.0, 0.1]), np.array([1.0, 0.0, 0.0, 0.0]),
                              np.eye(6) * 1e-6)

    tick(0, None)
    future = est_at(int(round((t0 + 1e-3 + 0.05) * 1e9)))  # exposed 50 ms after the tick that sees it
    tick(1, future)
    assert ctl.status.hold_reason == "estimate_stale" and not ctl.planner.started
    tick(2, future)
    assert ctl.status.hold_reason == "estimate_stale" and ctl.status.holds["estimate_stale"] == 2
    near = est_at(int(round((t0 + 3e-3 + 0.003) * 1e9)))  # 3 ms ahead: the clocks' tolerance
    tick(3, near)
    assert ctl.status.hold_reason == "" and ctl.planner.started


# --- non-finite force and moment ----------------------------------------------------------------------------
BAD = st.sampled_from([math.nan, math.inf, -math.inf])
FINITE = st.floats(-50.0, 50.0)


@settings(max_examples=150, deadline=None)
@given(st.lists(FINITE, min_size=6, max_size=6), st.sets(st.integers(0, 5), min_size=1, max_size=6),
       st.data())
def test_a_non_finite_force_or_moment_trips_the_force_limit(values, bad, data):
    sup = SafetySupervisor(SafetyParams(force_action="hold"), KIN)
    t = _active(sup)
    for i in bad:
        values[i] = data.draw(BAD)
    force, torque = np.array(values[:3]), np.array(values[3:])
    ctl = _ctl()
    ctl.measured = False  # the controller refuses a non-finite sample: it holds without measuring
    out = sup.step(t, *_samples(t, force, torque), Q0.copy(), ctl)
    trip = sup.status.trip
    assert trip is not None, "a non-finite F/T sample went through"
    assert trip.reason == ("force" if min(bad) < 3 else "moment") and math.isnan(trip.value)
    assert "not finite" in trip.detail
    np.testing.assert_array_equal(out, Q0)  # held at once
    # not recoverable while the sensor sends such values; activation is refused on them
    sup.step(t + MS, *_samples(t + MS, force, torque), Q0.copy(), ctl)
    ok, why = sup.recover(t + MS)
    assert not ok and "non-finite" in why
    fresh = SafetySupervisor(SafetyParams(), KIN)
    ok, why = fresh.ready_to_activate(t + MS, *_samples(t + MS, force, torque))
    assert not ok and "non-finite" in why


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 5), BAD)
def test_a_non_finite_sample_does_not_refresh_the_ft_watchdog(i, bad):
    """After the trip, samples that report OK but carry a NaN or inf keep coming: the F/T stream counts as
    stale from the last finite sample on, so a recover is refused for the stale stream too."""
    P = SafetyParams(force_action="hold")
    sup = SafetySupervisor(P, KIN)
    t = _active(sup)
    values = [0.0] * 6
    values[i] = bad
    force, torque = np.array(values[:3]), np.array(values[3:])
    ctl = _ctl()
    ctl.measured = False
    n = int(P.ft_max_age * 1e3) + 50
    for k in range(n):
        sup.step(t + k * MS, *_samples(t + k * MS, force, torque), Q0.copy(), ctl)
    ok, why = sup.recover(t + n * MS)
    assert not ok and "F/T stream is still stale" in why


def test_a_nan_sample_through_the_controller_and_the_supervisor_holds_the_arm():
    """The real controller refuses the sample (hold, wrench_invalid); the supervisor trips on it."""
    from pbvic.runtime.stack.session import ControlSession

    clock = {"t": 0}

    class Link:
        verdict = None

        def take_estimate(self):
            return None

        def append(self, *row):
            pass

    s = ControlSession(Controller(ControllerConfig()), Link(), lambda: clock["t"], 0.0,
                       SafetySupervisor(SafetyParams(), KIN))
    w = frozen_array(np.array([0.0, 0.0, -5.886]))
    for k in range(20):
        clock["t"] = k * MS
        s.step(JointState(k * MS, k, Status.OK, frozen_array(Q0)), WrenchSample(k * MS, k, Status.OK, w, Z3))
    assert not s.supervisor.status.tripped
    clock["t"] = 20 * MS
    nan = frozen_array(np.array([0.0, math.nan, -5.886]))
    cmd = s.step(JointState(20 * MS, 20, Status.OK, frozen_array(Q0)), WrenchSample(20 * MS, 20, Status.OK, nan, Z3))
    assert s.controller.status.hold_reason == "wrench_invalid"
    assert s.supervisor.status.trip.reason == "force"
    np.testing.assert_array_equal(cmd.q, Q0)
