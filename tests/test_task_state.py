"""The task's own state (issue 15, "Commands that cannot stall or restart the arm"): idle, running, done,
aborted. A safety trip aborts the task; ``recover`` and an activation then hold the arm — no goto, no
approach, no press — and only ``start_task`` starts the next press, planned on the estimate of then.

On the control session every runner steps (built as a deployment builds it), with an ideal servo (the
measured joints are the last command) and an F/T sensor that measures the tool's weight plus a push; and
through the control process's request handlers (``hold`` off = activate, ``recover``, ``start_task``)."""

from __future__ import annotations

import json
import math
from types import SimpleNamespace

import numpy as np
import pytest

from pbvic.config import parse_scenario
from pbvic.control.controller import Controller, ControllerConfig
from pbvic.control.impedance import ImpedanceParams
from pbvic.control.planner import PlannerParams
from pbvic.kinematics import Kinematics
from pbvic.runtime.processes import control_process
from pbvic.runtime.processes.control_process import ControlProcess
from pbvic.runtime.stack.builder import build_control_session
from pbvic.runtime.stack.cell import Cell
from pbvic.shapes import SHIPPED_TOOL, object_shape
from pbvic.types import EstimatorVerdict, JointState, ObjectEstimate, Status, WrenchSample, frozen_array
from pbvic.wire.messages import ControlStatus

Q0 = np.array([0.0, 0.3, -0.2, 0.0, 1.47, math.pi])  # stick pointing down
MS = 1_000_000
KIN = Kinematics()
#: the shipped defaults, but a short retract after the force trip (5 mm at 2 cm/s: the test's ticks are slow)
STACK = parse_scenario({"safety": {"retract_distance_m": 0.005, "retract_speed_m_per_s": 0.02}})


class Link:
    """A ControlLink's surface: a fresh estimate of the plane every camera period (38 ms)."""

    def __init__(self, clock, p_obj):
        self.clock, self.p_obj, self.verdict, self.seq = clock, p_obj, EstimatorVerdict.OK, 0
        self.on = True

    def take_estimate(self):
        t = self.clock()
        if not self.on or t % (38 * MS) != 0:
            return None
        self.seq += 1
        return ObjectEstimate(t, self.seq, Status.OK, self.p_obj.copy(), np.array([1.0, 0.0, 0.0, 0.0]),
                              np.eye(6) * 1e-6)

    def append(self, *row):
        pass


class Cell1:
    """The session, an ideal arm and a weighed tool, stepped 1 ms at a time on a simulated clock."""

    def __init__(self):
        self.t = 0
        self.q = Q0.copy()
        self.push = np.zeros(3)  # a force on the tool, base frame [N]
        p_tip, _ = KIN.tip_pose(Q0)
        self.p_obj = p_tip - np.array([0.0, 0.0, 0.1])  # the plane 10 cm below the tip
        cell = Cell(SHIPPED_TOOL, object_shape("plane"), None, 0.04, np.eye(3), tuple(self.p_obj))
        self.link = Link(lambda: self.t, self.p_obj)
        self.s = build_control_session(cell, STACK, self.link, lambda: self.t, 0.001)
        self.k = 0

    def samples(self):
        KIN.update(self.q)
        R_s = KIN.R_sensor
        g = R_s.T @ (SHIPPED_TOOL.mass_kg * np.array([0.0, 0.0, -9.81]))  # the tool's weight, sensor axes
        f = g + R_s.T @ self.push
        m = np.cross(SHIPPED_TOOL.com_m, g)
        self.k += 1
        return (JointState(self.t, self.k, Status.OK, frozen_array(self.q)),
                WrenchSample(self.t, self.k, Status.OK, frozen_array(f), frozen_array(m)))

    def run(self, n: int) -> np.ndarray:
        """``n`` cycles; the commanded joints of each."""
        out = []
        for _ in range(n):
            cmd = self.s.step(*self.samples())
            if cmd is not None:
                self.q = np.array(cmd.q)
            out.append(self.q.copy())
            self.t += MS
        return np.array(out)

    def tip_height(self) -> float:
        return float(KIN.tip_pose(self.q)[0][2])


def _trip_and_recover(c: Cell1, recover=None) -> np.ndarray:
    """A push over the force limit, the retract, the push gone, ``recover`` (default: the session's): the pose
    the supervisor holds."""
    sup = c.s.supervisor
    c.push = np.array([0.0, 0.0, 1.5 * sup.params.force_limit])  # something shoves the tool up, hard
    c.run(1)
    assert sup.status.trip.reason == "force"
    assert c.s.task_state == "aborted"  # the trip ended the task at once: the planner forgot its estimate
    assert not c.s.controller.planner.has_estimate and not c.s.controller.planner.started and c.s.estimate is None
    for _ in range(20):  # the retract runs out
        c.run(100)
        if sup.status.retract_done:
            break
    c.push = np.zeros(3)
    c.run(5)
    held = sup.held_command
    ok, what = (recover or c.s.recover)()
    assert ok, what
    assert not sup.status.tripped
    return held


def test_after_a_trip_recover_and_activate_hold_the_arm_and_only_start_task_presses_again():
    c = Cell1()
    c.run(800)  # tare, settle, the first estimates: the task runs (goto toward the approach start)
    assert c.s.task_state == "running" and c.s.controller.status.phase in ("goto", "approach")
    held = _trip_and_recover(c)
    h_held = c.tip_height()
    # recovered (and, in this runner, commanding: no hold request): the arm holds, for a second
    q = c.run(1000)
    assert np.abs(q - held).max() == 0.0, "the arm moved after recover without a start_task"
    assert c.s.task_state == "aborted" and c.s.controller.status.phase == "wait"
    assert not c.s.controller.planner.started
    assert c.s.supervisor.status.state == "guard"  # still holding the recovered pose
    # start_task: the press starts from the held pose, planned on a new estimate, and goes to the plane
    c.s.start_task()
    assert c.s.task_state == "running"
    q = c.run(1500)
    assert c.s.controller.planner.started and c.s.controller.status.phase in ("goto", "approach", "settle", "hold")
    assert np.abs(np.diff(np.vstack([held, q]), axis=0)).max() <= c.s.supervisor.params.command_step_limit + 1e-12
    assert c.tip_height() < h_held - 0.005, "start_task did not move the tool toward the object"
    assert not c.s.supervisor.status.tripped


def test_the_planner_plans_the_next_press_on_the_estimate_of_then():
    """An aborted task forgets its estimate: after the object has moved the next press goes to the new
    pose, its filter starting there (not at the estimate the old task had filtered)."""
    c = Cell1()
    c.run(800)
    pl = c.s.controller.planner
    old = list(pl.filt_p)
    _trip_and_recover(c)
    c.link.p_obj[:] = c.p_obj + np.array([0.03, -0.02, 0.0])  # the object was moved while the arm held
    c.run(100)  # its new estimates come (the planner holds them, no task)
    assert not pl.started
    c.s.start_task()
    c.run(5)  # the next tick starts the task, on the newest estimate
    assert pl.started
    np.testing.assert_allclose(pl.filt_p, c.link.p_obj, atol=1e-9)
    assert np.linalg.norm(np.array(pl.filt_p) - old) > 0.03


def test_start_task_refuses_a_running_task_and_an_idle_controller_holds():
    c = Cell1()
    ctl = c.s.controller
    assert ctl.task_state == "running"  # a plain runner's task starts with its first estimate
    with pytest.raises(ValueError, match="already running"):
        c.s.start_task()
    c.s.wait_for_start()
    assert ctl.task_state == "idle" and not c.s.gate.task_allowed
    q = c.run(700)  # estimates come, none reaches the planner: no task, the arm holds
    assert not ctl.planner.started and ctl.status.phase == "wait" and np.abs(q - Q0).max() == 0.0
    c.s.start_task()
    c.run(100)
    assert ctl.planner.started and ctl.status.phase == "goto"


def test_a_finished_press_is_done_and_a_new_start_task_presses_again():
    """A short press on a plain controller (an ideal arm, no contact): running → done; start_task again."""
    pk = dict(p_i_o=(0.0, 0.0, 0.02), p_f_o=(0.0, 0.0, -0.01), v_c=0.05, a_c=0.5, t_hold=0.2, tau_filter=0.05)
    ctl = Controller(ControllerConfig(impedance=ImpedanceParams(D_p=1900.0), planner=PlannerParams(**pk)))
    p_tip, _ = KIN.tip_pose(Q0)
    est = (p_tip - np.array([0.0, 0.0, 0.02]), np.array([1.0, 0.0, 0.0, 0.0]))
    q, z = Q0.copy(), frozen_array(np.zeros(3))
    w = frozen_array(np.array([0.0, 0.0, -5.886]))
    states = []
    for k in range(6000):
        js = JointState(k * MS, k, Status.OK, frozen_array(q))
        q = ctl.step(k * 1e-3, js, WrenchSample(k * MS, k, Status.OK, w, z), est)
        states.append(ctl.task_state)
        if ctl.task_state == "done":
            break
    assert ctl.task_state == "done" and ctl.status.phase == "done", ctl.status.phase
    assert states[0] == "running" and "done" not in states[:-1]
    ctl.start_task()
    assert ctl.task_state == "running"
    js = JointState(k * MS, k, Status.OK, frozen_array(q))
    ctl.step(k * 1e-3, js, WrenchSample(k * MS, k, Status.OK, w, z), est)
    assert ctl.planner.started and ctl.status.phase in ("goto", "approach")


# --- through the control process's request handlers ----------------------------------------------------------
class _Proc:
    """A ControlProcess around the session of a Cell1 (no devices): its requests as the supervisor sends them.
    The simulated clock is the process's clock too (its checks of the streams' and the estimate's ages)."""

    def __init__(self, capsys, monkeypatch, cell: Cell1):
        self.capsys, self.c = capsys, cell
        monkeypatch.setattr(control_process, "time", SimpleNamespace(monotonic_ns=lambda: cell.t))
        p = self.p = ControlProcess.__new__(ControlProcess)
        p.control, p.gate, p.requests_served = cell.s, cell.s.gate, 0
        p.arm = type("Arm", (), {"period_s": 0.001})()
        p.stack = parse_scenario({})
        p.service = True
        cell.s.controller.hold_request = "deactivated"  # as ControlProcess.activate starts a service
        cell.s.wait_for_start()
        self.state = {"estimate": None, "fault_reported": False}

    def ask(self, cmd, **fields):
        self.capsys.readouterr()
        self.p.serve_request({"cmd": cmd, "id": 1, **fields}, self.state)
        reply = json.loads(self.capsys.readouterr().out.strip().splitlines()[-1])
        return reply["ok"], reply.get("result") or reply.get("reason")

    def fresh_estimate(self):
        self.state["estimate"] = ObjectEstimate(self.c.t, 1, Status.OK, self.c.p_obj, np.array([1.0, 0, 0, 0]),
                                                np.eye(6) * 1e-6)


def test_the_service_requests_trip_recover_activate_hold_and_start_task_presses(capsys, monkeypatch):
    c = Cell1()
    r = _Proc(capsys, monkeypatch, c)
    c.run(600)  # tared, estimates offered: none admitted, the arm held
    assert r.ask("hold", on=False) == (True, "commanding the arm")
    q = c.run(200)
    assert np.abs(q - Q0).max() == 0.0 and c.s.task_state == "idle"  # active, no task: the arm holds
    r.fresh_estimate()
    ok, what = r.ask("start_task")
    assert ok, what
    c.run(300)
    assert c.s.task_state == "running" and c.s.controller.planner.started
    replies = []
    held = _trip_and_recover(c, lambda: replies.append(r.ask("recover")) or replies[-1])
    assert "the task was aborted" in replies[-1][1] and c.s.controller.hold_request == "deactivated"
    q = c.run(200)
    assert np.abs(q - held).max() == 0.0  # recovered, inactive: held
    assert r.ask("hold", on=False) == (True, "commanding the arm")  # activate
    q = c.run(1000)
    assert np.abs(q - held).max() == 0.0, "activate after recover restarted the task"
    assert c.s.task_state == "aborted"
    r.fresh_estimate()
    ok, what = r.ask("start_task")
    assert ok, what
    h = c.tip_height()
    c.run(1500)
    assert c.s.task_state == "running" and c.tip_height() < h - 0.005
    ok, why = r.ask("start_task")
    assert not ok and "under way" in why


def test_start_task_refuses_an_estimate_stamped_in_the_future(capsys, monkeypatch):
    c = Cell1()
    r = _Proc(capsys, monkeypatch, c)
    c.run(500)
    assert r.ask("hold", on=False)[0]
    r.state["estimate"] = ObjectEstimate(c.t + 50 * MS, 1, Status.OK, c.p_obj,
                                         np.array([1.0, 0, 0, 0]), np.eye(6) * 1e-6)
    ok, why = r.ask("start_task")
    assert not ok and "in the future" in why and c.s.task_state == "idle"


def test_the_control_status_carries_the_task_state():
    for task in ("idle", "running", "done", "aborted"):
        msg = ControlStatus(5, 1, "running", "wait", False, "", False, *([np.zeros(3)] * 4), 1.0, 1.0, 1.0, task)
        d = ControlStatus.decode(msg.encode())
        assert d.ok and d.value.task == task and d.value.to_dict()["task"] == task
