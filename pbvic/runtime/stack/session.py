"""One step of each task for every runner (lockstep, the real-time processes, both replays).

* :class:`ControlSession` — one arm cycle: ``step(joint_state, wrench) -> JointCommand | None``. It takes
  the newest estimate from its link, applies the start gate (tare, settle, ``task_allowed``), ticks the
  controller (``sub_steps`` times at the 1 ms control period: an arm whose cycle is a multiple of it, KUKA
  RSI's 4 ms, gets the 1 ms impedance sub-stepped on the cycle's state, the last sub-step's command sent),
  then the safety supervisor, and appends the control stream's row for the estimator. It never reads a
  device nor writes the arm: the caller passes the samples and sends the command it returns. A safety trip
  aborts the task (the controller's ``task_state`` ``aborted``, its estimate forgotten): ``recover`` and
  an activation hold the arm; only :meth:`ControlSession.start_task` starts the next press.
* :class:`EstimationSession` — one camera frame: ``step(frame)`` pulls the control rows from its link,
  steps the :class:`~pbvic.runtime.stack.tasks.EstimationTask` and publishes the estimate with the EKF's step
  report and the health verdict; ``coast(t_ns)`` is the step without a frame (a frozen or lost camera).

Neither knows about MuJoCo, Zenoh or a wall clock: the supervisor's time comes from ``clock`` (the arm's
clock, the simulated one in lockstep, the recorded one in replay).
"""

from __future__ import annotations

from pbvic.control.controller import Controller
from pbvic.control.impedance import ImpedanceParams
from pbvic.control.layouts import WRENCH_LAYOUT
from pbvic.control.safety import SafetySupervisor
from pbvic.runtime.stack.tasks import EstimationTask, StartGate
from pbvic.types import EMPTY, EstimatorVerdict, JointCommand, ObjectEstimate, slot_constructor

__all__ = ["ControlSession", "EstimationSession"]

_joint_command = slot_constructor(JointCommand)  # one per arm cycle: JointCommand(t_ns, q) without its __init__


class ControlSession:
    """The control task of one runner. ``link`` gives the estimates (``take_estimate()`` and the taken one's
    ``verdict``: a :class:`~pbvic.wire.links.ControlLink`) and receives the rows (``append``); ``clock``
    is the time the safety supervisor judges the streams' ages by [ns]; ``settle_s`` is the start gate's
    (``[task] settle_s``); ``sub_steps`` controller steps per arm state (round(arm period / 1 ms))."""

    def __init__(self, controller: Controller, link, clock, settle_s: float,
                 supervisor: SafetySupervisor | None = None, sub_steps: int = 1):
        if not (isinstance(sub_steps, int) and sub_steps >= 1):
            raise ValueError(f"sub_steps: expected an integer ≥ 1, got {sub_steps!r}")
        self.controller, self.link, self.supervisor = controller, link, supervisor
        self.gate = StartGate(controller, settle_s)
        self.sub_steps = sub_steps
        self._now_ns = clock
        self.estimate: ObjectEstimate | None = None  # the newest estimate the gate admitted (the planner's)
        #: the health verdict of the newest estimate taken (the safety supervisor acts on it)
        self.estimator_verdict = EstimatorVerdict.OK
        self.taken: ObjectEstimate | None = None  # the estimate the last step took from the link (or None)
        self.admitted = False  # whether the gate passed it to the planner
        self.commands_rejected = 0  # commands the caller could not send (it counts them here)
        self.last_joint = None
        self.last_wrench = None
        self.last_proposal = None  # the controller's command of the last step (before the supervisor)
        self.last_command = None  # the command of the last step (after the supervisor), as a joint vector
        self.last_now_ns = -1  # the clock's time the supervisor judged the last step by (replay needs it)
        self.t_first_ns: int | None = None  # the first state's stamp: the run's time origin
        self._dt = controller.dt
        self._trips_seen = 0  # the supervisor's trip count the task was last checked against
        # the rows' h_e: a view of the compiled pipeline's buffer (the row codec reads an array as floats),
        # else the status's list
        wbuf = controller.wrench.buffer
        off = WRENCH_LAYOUT["h_e"][0]
        self._h_e_view = wbuf[off:off + 3] if wbuf is not None else None

    def step(self, joint_state, wrench, t_s: float | None = None) -> JointCommand | None:
        """One arm cycle on ``joint_state`` and ``wrench``; returns the command to send (stamped with the
        state's ``t_ns``) or ``None`` (nothing to send: the arm keeps its last command). ``t_s``: the run's
        time for the start gate [s] (default: from the first state's stamp; lockstep and its replay pass the
        tick count × period, exactly as before)."""
        js = joint_state
        if self.t_first_ns is None:
            self.t_first_ns = js.t_ns
        t = (js.t_ns - self.t_first_ns) * 1e-9 if t_s is None else t_s
        self.last_joint, self.last_wrench = js, wrench
        link, gate, c = self.link, self.gate, self.controller
        est = self.taken = link.take_estimate()
        self.admitted = False
        if est is not None:
            self.estimator_verdict = link.verdict
            if gate.admits(t):
                self.estimate = est
                self.admitted = True
        est = self.estimate
        t_c = js.t_ns * 1e-9
        q_cmd = c.step(t_c, js, wrench, est)
        for i in range(1, self.sub_steps):  # the 1 ms impedance within a longer arm cycle, on its state
            q_cmd = c.step(t_c + i * self._dt, js, wrench, est)
        sup = self.supervisor
        if sup is not None:
            self.last_proposal = q_cmd
            self.last_now_ns = now = self._now_ns()
            q_cmd = sup.step(now, js, wrench, q_cmd, c.status, getattr(est, "t_ns", None), self.estimator_verdict)
            if sup.status.trips != self._trips_seen:  # a new trip: the task is over
                self._trips_seen = sup.status.trips
                if c.task_state == "running":
                    self.abort_task()
        self.last_command = q_cmd
        st = c.status
        if st.measured:  # also on a hold for a stale estimate: the estimator needs the stream to recover
            h_e = self._h_e_view
            link.append(js.t_ns, c.kin_meas.p_tip, st.h_e if h_e is None else h_e, st.in_contact)
        gate.after_tick(t)
        return _joint_command(js.t_ns, q_cmd, EMPTY) if q_cmd is not None else None  # dq: the default

    # --- operator actions (outside the step) -----------------------------------------------------------------
    @property
    def task_state(self) -> str:
        """The task's state (pbvic.control.controller.TASK_STATES)."""
        return self.controller.task_state

    def wait_for_start(self) -> None:
        """No task until :meth:`start_task` (a service starts so)."""
        self.controller.wait_for_start()
        self.estimate = None

    def start_task(self) -> None:
        """Start a press: estimates go to the planner (once the start gate's tare and settle time are done)
        and the next one starts it from the held pose. ValueError while a task runs."""
        self.controller.start_task()

    def abort_task(self) -> None:
        """End the task where it is (a trip does): the arm holds, the estimate in use is dropped (the next
        start plans on a new one)."""
        self.controller.abort_task()
        self.estimate = None

    def ready_to_activate(self) -> tuple[bool, str]:
        """Whether the streams are fresh enough to activate (the supervisor's check on the newest samples the
        session saw); ``(True, "")`` without a supervisor."""
        if self.supervisor is None:
            return True, ""
        est = self.estimate
        return self.supervisor.ready_to_activate(self._now_ns(), self.last_joint, self.last_wrench,
                                                 getattr(est, "t_ns", None), self.estimator_verdict)

    def recover(self) -> tuple[bool, str]:
        """Leave a safety trip: the supervisor's :meth:`~SafetySupervisor.recover` (refused, with the reason,
        while the cause persists), then the controller starts over from the held pose."""
        sup = self.supervisor
        if sup is None or not sup.status.tripped:
            return True, "not tripped"
        q = sup.held_command
        ok, reason = sup.recover(self._now_ns())
        if ok and q is not None:
            self.controller.restart_at(q)
        return ok, reason

    def set_impedance(self, params: ImpedanceParams, ramp_s: float | None = None) -> None:
        """Change the impedance gains at run time, ramped over ``ramp_s`` (default: the supervisor's
        ``gain_ramp``, else 0) so the compliant frame does not jump."""
        if ramp_s is None:
            ramp_s = self.supervisor.params.gain_ramp if self.supervisor is not None else 0.0
        self.controller.set_impedance(params, ramp_s)


class EstimationSession:
    """The estimation task of one runner: ``link`` brings the control rows (``pull_rows()`` into the task's
    history) and takes the estimates (``publish``): an :class:`~pbvic.wire.links.EstimationLink`."""

    def __init__(self, task: EstimationTask, link):
        self.task, self.link = task, link
        self.estimates = 0

    def step(self, frame, camera: int = 0) -> ObjectEstimate | None:
        """The rows that arrived, one EKF step on ``frame`` of camera ``camera`` (if it is new and valid), the
        estimate published; returns it (``None``: no estimate from this frame)."""
        self.link.pull_rows()
        return self._publish(self.task.step(frame) if camera == 0 else self.task.step(frame, camera=camera))

    def coast_due(self, t_ns: int) -> bool:
        """No frame for ``coast_after`` camera periods: time for :meth:`coast`."""
        return self.task.coast_due(t_ns)

    def coast(self, t_ns: int) -> ObjectEstimate | None:
        """One step at ``t_ns`` on the control stream alone (no frame came), published."""
        self.link.pull_rows()
        return self._publish(self.task.step_without_image(t_ns))

    def _publish(self, est):
        if est is not None:
            task = self.task
            self.link.publish(est, task.last_report, task.health.verdict)
            self.estimates += 1
        return est
