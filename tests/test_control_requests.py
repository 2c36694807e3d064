"""The control side of the lifecycle: the controller's operator hold (``hold_request``: measure, hold, integrate
nothing, resume without a jump) and the control process's answers to the supervisor's requests (hold, tare,
start_task, recover), each accepted or refused with its reason."""

from __future__ import annotations

import json
import math
import re
import time
from types import SimpleNamespace

import numpy as np
import pytest

from pbvic.control.controller import Controller, ControllerConfig
from pbvic.control.impedance import ImpedanceParams
from pbvic.control.planner import PlannerParams
from pbvic.kinematics import Kinematics
from pbvic.runtime.processes.control_process import ControlProcess
from pbvic.runtime.stack.tasks import StartGate
from pbvic.types import JointState, Status, WrenchSample, frozen_array

Q0 = np.array([0.0, 0.3, -0.2, 0.0, 1.47, math.pi])  # stick pointing down


def _controller() -> Controller:
    pk = dict(p_i_o=(0.0, 0.0, 0.02), p_f_o=(0.0, 0.0, -0.05), v_c=0.05, a_c=0.5, t_hold=1.0, tau_filter=0.1)
    return Controller(ControllerConfig(impedance=ImpedanceParams(D_p=1900.0), planner=PlannerParams(**pk)))


def _samples(t: float, q, seq: int, force=(0.0, 0.0, -5.886)):
    t_ns = int(round(t * 1e9))
    return (JointState(t_ns, seq, Status.OK, frozen_array(q)),
            WrenchSample(t_ns, seq, Status.OK, frozen_array(np.asarray(force, float)), frozen_array(np.zeros(3))))


def _estimate():
    p_tip, _ = Kinematics().tip_pose(Q0)
    return p_tip - np.array([0.0, 0.0, 0.06]), np.array([1.0, 0.0, 0.0, 0.0])


def test_a_hold_request_measures_holds_and_pauses_the_task_without_a_jump():
    ctl = _controller()
    est = _estimate()
    q = Q0.copy()
    t, k = 0.0, 0
    for _ in range(300):  # the task under way (goto)
        js, ws = _samples(t, q, k)
        q = ctl.step(t, js, ws, est)
        t, k = t + 1e-3, k + 1
    assert ctl.planner.started and ctl.status.phase in ("goto", "approach")
    ctl.hold_request = "deactivated"
    held = q.copy()
    task_time, integrated, p_d = ctl.task_time, ctl.status.integrated, list(ctl.planner.p_d)
    accepted = ctl.wrench.accepted
    for i in range(500):
        js, ws = _samples(t, q, k, force=(0.0, 0.0, -5.886 - 0.01 * i))
        q = ctl.step(t, js, ws, est)
        t, k = t + 1e-3, k + 1
        assert np.array_equal(q, held)  # the last command, every tick
    st = ctl.status
    assert st.held and st.hold_reason == "deactivated" and st.holds["deactivated"] == 500
    assert ctl.task_time == task_time and st.integrated == integrated and ctl.planner.p_d == p_d  # paused
    assert st.measured and ctl.wrench.accepted == accepted + 500  # still measured (the estimator's stream)
    ctl.hold_request = ""
    js, ws = _samples(t, q, k)
    q_next = ctl.step(t, js, ws, est)
    assert not ctl.status.held and ctl.task_time > task_time
    assert np.max(np.abs(q_next - held)) < 1e-3  # resumes where it was (one tick's motion)


def test_a_hold_from_the_first_tick_holds_the_measured_pose():
    ctl = _controller()
    ctl.hold_request = "deactivated"
    js, ws = _samples(0.0, Q0, 0)
    assert np.array_equal(ctl.step(0.0, js, ws, _estimate()), Q0)
    assert ctl.status.phase == "init" and not ctl.planner.started


class _Proc:
    """A ControlProcess around a bare controller (no devices), to call its request handlers."""

    def __init__(self, capsys):
        self.capsys = capsys
        self.p = ControlProcess.__new__(ControlProcess)
        ctl = _controller()
        self.p.control = SimpleNamespace(controller=ctl, last_joint=None, last_wrench=None, supervisor=None,
                                         ready_to_activate=lambda: (True, ""))  # a ControlSession without a supervisor
        self.p.arm = SimpleNamespace(period_s=0.002)
        self.p.stack = SimpleNamespace(control=SimpleNamespace(estimate_max_age_s=0.5))
        self.p.gate = StartGate(ctl, 0.3)
        self.p.requests_served = 0
        self.state = {"estimate": None}
        self.ctl = ctl

    def fresh(self):
        now = time.monotonic_ns()
        js, ws = _samples(0.0, Q0, 1)
        self.p.control.last_joint = JointState(now, 1, Status.OK, js.q)
        self.p.control.last_wrench = WrenchSample(now, 1, Status.OK, ws.force, ws.torque)

    def ask(self, cmd, **fields):
        self.capsys.readouterr()
        self.p.serve_request({"cmd": cmd, "id": 7, **fields}, self.state)
        reply = json.loads(self.capsys.readouterr().out.strip().splitlines()[-1])
        assert reply["event"] == "reply" and reply["id"] == 7
        return reply["ok"], reply.get("result") or reply.get("reason")


def test_hold_and_release(capsys):
    r = _Proc(capsys)
    assert r.ask("hold", on=True) == (True, "holding the arm's command (the task pauses)")
    assert r.ctl.hold_request == "deactivated"
    ok, why = r.ask("hold", on=False)
    assert not ok and "arm: no valid sample" in why and "F/T: no valid sample" in why
    r.fresh()
    r.p.control.last_wrench = WrenchSample(time.monotonic_ns() - 200_000_000, 1, Status.OK,
                                           r.p.control.last_wrench.force, r.p.control.last_wrench.torque)
    ok, why = r.ask("hold", on=False)
    assert not ok and re.search(r"F/T: the newest sample is 2\d\d ms old", why) and "arm" not in why, why
    assert r.ctl.hold_request == "deactivated"  # refused: unchanged
    r.fresh()
    r.ctl.status.fault = "CLIK: the joint set-point went non-finite"
    ok, why = r.ask("hold", on=False)
    assert not ok and "recover first" in why
    r.ctl.status.fault = ""
    assert r.ask("hold", on=False) == (True, "commanding the arm")
    assert r.ctl.hold_request == ""


def test_tare_is_refused_in_contact_and_while_the_task_moves(capsys):
    r = _Proc(capsys)
    r.ctl.status.in_contact = True
    ok, why = r.ask("tare")
    assert not ok and "in contact" in why
    r.ctl.status.in_contact = False
    r.ctl.planner.started, r.ctl.planner.phase = True, "approach"
    ok, why = r.ask("tare")
    assert not ok and "phase approach" in why
    r.ctl.planner.phase = "done"
    ok, what = r.ask("tare")
    assert ok and "300 F/T readings" in what and r.ctl.wrench.tare_pending and r.p.gate.tared


def test_start_task_needs_an_active_arm_a_fresh_estimate_and_no_task_under_way(capsys):
    r = _Proc(capsys)
    r.ctl.wait_for_start()  # a service before its start_task: no task
    r.ctl.hold_request = "deactivated"
    assert r.ask("start_task") == (False, "the arm is held (inactive): activate first")
    r.ctl.hold_request = ""
    ok, why = r.ask("start_task")
    assert not ok and why.startswith("no object estimate yet")
    r.state["estimate"] = SimpleNamespace(t_ns=time.monotonic_ns() - 2_000_000_000)
    ok, why = r.ask("start_task")
    assert not ok and "s old (limit 0.5 s)" in why
    r.state["estimate"] = SimpleNamespace(t_ns=time.monotonic_ns())
    ok, why = r.ask("start_task")
    assert not ok and "tare is not done" in why
    r.p.gate.tared = True
    r.ctl.planner.started, r.ctl.planner.phase = True, "hold"
    ok, why = r.ask("start_task")
    assert not ok and "under way (phase hold)" in why
    assert not r.p.gate.task_allowed  # every refusal left it closed
    r.ctl.planner.phase = "done"  # the last task ended: a new one starts from here
    ok, what = r.ask("start_task")
    assert ok and "task started" in what and r.p.gate.task_allowed and not r.ctl.planner.started


def test_recover_clears_a_latched_fault_and_holds(capsys):
    r = _Proc(capsys)
    ok, why = r.ask("recover")
    assert not ok and "no latched fault" in why
    r.ctl.status.fault = "impedance: the compliant frame went non-finite"
    ok, what = r.ask("recover")
    assert ok and "impedance" in what and r.ctl.status.fault == "" and r.ctl.hold_request == "deactivated"


def test_an_unknown_request_is_refused(capsys):
    r = _Proc(capsys)
    ok, why = r.ask("dance")
    assert not ok and "unknown request 'dance'" in why


@pytest.mark.parametrize("bad", [{"cmd": "hold"}, {"cmd": "tare", "on": "yes"}])
def test_requests_with_odd_fields_still_get_an_answer(capsys, bad):
    r = _Proc(capsys)
    capsys.readouterr()
    r.p.serve_request({**bad, "id": 3}, r.state)
    reply = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert reply["id"] == 3 and "ok" in reply
