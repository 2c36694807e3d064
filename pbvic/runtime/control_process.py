"""The control process: the 1 ms task on the cell's arm and F/T sensor, talking to the estimator over the bus.

One Python thread does the work (DESIGN "Execution modes", issue: the arm's reply path must not wait on the
GIL of another task): the arm's state paces the loop (a controller-clocked arm: :class:`DevicePacedLoop`;
otherwise a :class:`PeriodicLoop` at the arm's period), each cycle takes the newest estimate, ticks the
:class:`~pbvic.runtime.tasks.ControlTask` (controller, joint command), and hands the control stream's rows to
the estimator in 10 ms batches. Zenoh's own threads are Rust; the subscriptions are ring channels polled
from the loop, so no Python callback competes for the GIL. Telemetry: ``control/status`` at 50 Hz, ``timing/
control`` once a second; the process holds the arm if the estimate is older than ``[control]
estimate_max_age_s`` (the controller's ``estimate_stale`` hold) and never blocks on the network.

Run by the supervisor (``pbvic run``) as ``python -m pbvic.runtime.control_process --config FILE --connect
ENDPOINT …`` with the JSON-lines protocol of :mod:`pbvic.runtime.process_io`: ``bound`` (the arm's port is
open), then a ``go`` command with the device overrides a simulation reports (ports), ``ready``, and on a stop
command, SIGTERM or the task's end the arm is left holding (the C4G driver leaves open mode), ``final``. A
controller-clocked arm that stops calling for ``ARM_SILENCE_END_S`` ends the loop too (end reason ``arm: the
state stream is lost``), so the supervisor can report it.

The supervisor's lifecycle commands arrive as requests on stdin and are answered from the loop, after the
cycle's reply went out (:meth:`ControlProcess.serve_request`): ``hold`` (on: the controller holds its command,
reason ``deactivated``; off: it commands again, refused while a stream is stale or a fault is latched),
``tare`` (refused in contact or while the task moves), ``start_task`` (refused without a fresh estimate or
while a task runs; after a finished task it starts a new one) and ``recover`` (clears a latched controller
fault, holding). A fault the controller latches is reported at once (a ``fault`` event). With ``--service``
the process starts holding, its task waits for ``start_task``, it does not end with the task, and it keeps
no per-tick log (a service runs for days; ``pbvic replay`` is for runs).
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from collections import deque
from pathlib import Path

import numpy as np

from pbvic.config import ConfigError
from pbvic.config.deployment import Deployment
from pbvic.control.planner import PHASES as PLANNER_PHASES
from pbvic.interfaces import LifecycleState
from pbvic.runtime.builder import build_control_task
from pbvic.runtime.bus import Bus
from pbvic.runtime.devices import build_device
from pbvic.runtime.links import ControlLink
from pbvic.runtime.messages import ArmState, ControlStatus, JointCommand, WrenchSample
from pbvic.runtime.process_io import (CommandReader, emit, open_child_bus, scenario_of, shape_of, stack_of,
                                      stop_on_signals, timing_message, tool_of)
from pbvic.runtime.realtime import RealtimeSettings, apply_realtime
from pbvic.runtime.scheduler import DevicePacedLoop, Every, LoopStats, PeriodicLoop
from pbvic.runtime.tasks import StartGate
from pbvic.types import Status

__all__ = ["ControlProcess", "LOG_FIELDS", "main"]

log = logging.getLogger("pbvic.control")

#: columns of the per-tick log the process leaves for the run's summary and figure (control_log.npz)
LOG_FIELDS = ("t_ns", "phase", "in_contact", "held", "hx", "hy", "hz", "fx_s", "fy_s", "fz_s", "mx_s", "my_s", "mz_s")
_PHASE_CODE = {p: i for i, p in enumerate(("init",) + PLANNER_PHASES)}
#: a controller-clocked arm silent for this long ends the loop [s]: its stream is lost (the controller stopped
#: calling; it holds or stops the arm by itself), and the supervisor reports why. Short gaps (a loaded
#: machine, a late datagram) are ridden out holding, as the driver's LOST status makes the controller do.
ARM_SILENCE_END_S = 1.0


class ControlProcess:
    """The control task of a deployment on ``bus``. ``overrides``: per device role, keys that replace the
    config's (the ports a simulation reports)."""

    def __init__(self, dep: Deployment, bus: Bus, duration_s: float | None = None, service: bool = False):
        self.dep, self.bus = dep, bus
        self.scn = scenario_of(dep)
        self.stack = stack_of(dep, self.scn)
        self.duration_s = duration_s
        self.service = bool(service)
        self.arm = build_device("arm", dep.devices.arm)
        self.ft = None
        self.control = None
        self.link = ControlLink(bus, clock=self.arm.clock)  # estimates stamped ahead of the arm's clock: refused
        self.final: dict = {}
        self.rows: list = []
        # the raw inputs of every tick, the command and the estimates taken: what `pbvic replay` runs again
        self.inputs: list = []
        self.commands: list = []
        self.estimates_taken: list = []
        self.verdicts_taken: list = []
        #: from a frame's exposure to the first joint command computed with its estimate [ns]
        self.exposure_to_command_ns = deque(maxlen=100_000) if service else []
        self.gate: StartGate | None = None
        self.requests_served = 0
        self.realtime: dict = {}
        self.end_reason = ""

    # --- lifecycle ------------------------------------------------------------------------------------------
    def bind(self) -> dict:
        """Configure the arm (a controller-clocked arm binds its port: the controller may now call it)."""
        self.arm.configure()
        return {"arm_port": getattr(self.arm, "port", None)}

    def activate(self, overrides: dict | None = None, timeout_s: float = 30.0) -> None:
        """Build and start the F/T sensor (with the ``overrides`` a simulation reports), build the controller,
        apply the real-time set-up to this thread, then start the arm (its handshake): from there on the loop
        must answer at once — nothing slow (the GC freeze, building the stack) may come between."""
        o = overrides or {}
        ft_section = self.dep.devices.ft.model_copy(update=o.get("ft", {}))
        self.ft = build_device("ft", ft_section)
        self.ft.configure()
        self.ft.activate()
        shape = shape_of(self.dep, self.scn)
        self.control = build_control_task(self.arm, self.ft, self.stack, tool_of(self.dep), shape.contact_o, self.link,
                                          model_path=self.dep.model)
        self.gate = StartGate(self.control.controller, self.stack.task.settle_s)
        if self.service:  # inactive until activated; the task waits for start_task
            self.control.controller.hold_request = "deactivated"
            self.gate.task_allowed = False
        rt = self.dep.realtime
        self.realtime = apply_realtime(RealtimeSettings(priority=rt.control_priority,
                                                        cpus=frozenset(rt.control_cpus) if rt.control_cpus else None,
                                                        lock_memory=rt.lock_memory, freeze_gc=rt.freeze_gc),
                                       thread="control")
        self.arm.activate()

    # --- the loop -------------------------------------------------------------------------------------------
    def run(self, stop: threading.Event, requests: deque | None = None) -> dict:
        """Run until ``stop``, the duration, the task's end (+0.5 s; not in a service) or an arm fault, answering
        ``requests`` (one per cycle); returns the final report. Call it right after :meth:`activate` (an inline
        responder answers only while it runs)."""
        arm, control, link = self.arm, self.control, self.link
        controller = control.controller
        st, wp = controller.status, controller.wrench
        gate = self.gate
        requests = requests if requests is not None else deque()
        status_pub = self.bus.publisher("control/status")
        timing_pub = self.bus.publisher("timing/control")
        every_status = Every(0.02)
        # the raw streams for monitors and recordings, 50 Hz each, a quarter period apart from the status and
        # from each other so that no cycle carries more than one publication
        raw_pubs = (self.bus.publisher("arm/state"), self.bus.publisher("ft/wrench"), self.bus.publisher("arm/command"))
        raw_phase = {"k": 0, "seq": [0, 0, 0]}
        end_phases = ("done",) if self.stack.task.retract else ("retract", "done")
        rows = self.rows
        add_row, add_input, add_cmd, taken = rows.append, self.inputs.append, self.commands.append, self.estimates_taken
        verdicts = self.verdicts_taken
        if self.service:  # no per-tick log: it would grow without end

            def add_row(_):
                pass

            add_input = add_cmd = add_row
            taken = verdicts = _Discard()
        phase_code = _PHASE_CODE
        state = {"t_first": None, "t_end": None, "status_seq": 0, "timing_seq": 0, "status_failed": 0,
                 "estimate": None, "fault_reported": False}
        service = self.service
        exposure_to_command = self.exposure_to_command_ns
        t_wall_end = time.monotonic_ns() + int(self.duration_s * 1e9) if self.duration_s else None

        def tick(t_ns: int) -> None:
            """The cycle's work before the reply: estimate, controller, joint command, the rows."""
            if state["t_first"] is None:
                state["t_first"] = t_ns
            t = (t_ns - state["t_first"]) * 1e-9
            est = link.take_estimate()
            est_i = -1
            admitted = False
            if est is not None:
                state["estimate"] = est
                est_i = len(taken)
                taken.append(est)
                control.estimator_verdict = link.verdict  # the estimate's health: the safety supervisor acts on it
                verdicts.append(int(link.verdict))
                if gate.admits(t):
                    control.estimate = est
                    admitted = True
            q_cmd = control.tick()
            if admitted and q_cmd is not None:  # the first command computed with this frame's estimate
                exposure_to_command.append(time.monotonic_ns() - est.t_ns)
            gate.after_tick(t)
            js, ws = control.last_joint, control.last_wrench
            add_input((js.t_ns, js.seq, int(js.status), *js.q.tolist(), ws.t_ns, ws.seq, int(ws.status),
                       *ws.force.tolist(), *ws.torque.tolist(), est_i, control.last_now_ns))
            add_cmd(q_cmd)
            h, f, m = st.h_e, wp.f_s_comp, wp.m_s_comp
            add_row((t_ns, phase_code.get(st.phase, 0), st.in_contact, st.held, h[0], h[1], h[2],
                     f[0], f[1], f[2], m[0], m[1], m[2]))

        def after(t_ns: int) -> bool:
            """What may wait until the reply is out: telemetry, timing, the end of the run."""
            if every_status.due(t_ns):
                self._publish_status(status_pub, t_ns, state)
            else:
                raw_phase["k"] += 1
                i = raw_phase["k"] % 20
                if i in (5, 10, 15):
                    self._publish_raw(raw_pubs, i // 5 - 1, raw_phase["seq"])
            if every_window.due(t_ns):
                on_window(stats.take_window())
            if requests:
                self.serve_request(requests.popleft(), state)
            sup = control.supervisor
            trip = sup.status.trip if sup is not None and sup.status.tripped else None
            fault = st.fault or (f"safety trip: {trip.detail} ({trip.action})" if trip is not None else "")
            if fault and not state["fault_reported"]:  # the lifecycle goes to error with the reason
                state["fault_reported"] = True
                emit("fault", reason=fault)
            elif not fault:
                state["fault_reported"] = False
            if not going_on():
                return False
            if service:
                return True
            if state["t_end"] is None and st.phase in end_phases:
                state["t_end"] = t_ns + 500_000_000
            if state["t_end"] is not None and t_ns >= state["t_end"]:
                self.end_reason = "task done"
                return False
            return True

        def going_on() -> bool:
            """False (with the end reason) when stopped, the arm failed or ended, or the duration is over."""
            if stop.is_set():
                self.end_reason = "stopped"
                return False
            if arm.state is LifecycleState.ERROR or getattr(arm, "fault", None) is not None:
                self.end_reason = f"arm: {arm.error or arm.fault}"
                return False
            if getattr(arm, "session_ended", False):
                self.end_reason = "arm: the controller ended the session"
                return False
            if t_wall_end is not None and time.monotonic_ns() >= t_wall_end:
                self.end_reason = "duration"
                return False
            return True

        silence_ns = int(max(ARM_SILENCE_END_S, getattr(arm, "lost_after_s", 0.0)) * 1e9)

        def silent(s) -> bool:
            """A receive timeout without a new arm state: end as :func:`going_on` says, or when the stream is
            lost (the newest state LOST and older than ARM_SILENCE_END_S)."""
            if not going_on():
                return False
            age = time.monotonic_ns() - s.t_ns if s is not None and s.t_ns >= 0 else 0
            if s is not None and s.status is Status.LOST and age > silence_ns:
                self.end_reason = f"arm: the state stream is lost (no state for {age * 1e-9:.2f} s)"
                return False
            return True

        def on_window(win):
            state["timing_seq"] += 1
            try:
                timing_pub.put(timing_message("control", win, state["timing_seq"]).encode())
            except ValueError:
                pass

        every_window = Every(1.0)
        if getattr(arm, "responder", "thread") == "inline":
            # the reply computed in the thread that received the state, the telemetry after it went out
            loop = DevicePacedLoop(None, arm.period_s, timeout_s=0.1, seq_delta=getattr(arm, "delta", None))
            stats = loop.stats
            done = threading.Event()

            def step(s):
                loop.on_state(s, lambda k, s_: tick(s_.t_ns))
                return None  # the command was written by the task (arm.write)

            def after_reply(s):
                if not after(s.t_ns):
                    done.set()

            def on_timeout(s):
                if not silent(s):
                    done.set()

            arm.serve(step, lambda: done.is_set() or stop.is_set(), timeout_s=0.1, on_timeout=on_timeout,
                      after_reply=after_reply)
            if stop.is_set() and not self.end_reason:
                self.end_reason = "stopped"
            extra = {"timeouts": loop.timeouts, "restarts": loop.restarts, "responder": "inline"}
        elif getattr(arm, "clocked", False):
            loop = DevicePacedLoop.for_arm(arm, timeout_s=0.1)
            stats = loop.stats

            def paced(k, s):
                tick(s.t_ns)
                return after(s.t_ns)

            loop.run(paced, stop=stop, on_timeout=silent)
            extra = {"timeouts": loop.timeouts, "restarts": loop.restarts, "responder": "thread"}
        else:
            loop = PeriodicLoop(arm.period_s)
            stats = loop.stats

            def periodic(k, t_dl):
                now = time.monotonic_ns()
                tick(now)
                return after(now)

            loop.run(periodic, stop=stop)
            extra = {"responder": "periodic"}
        self.final = self._final(stats, state, extra)
        return self.final

    # --- the supervisor's requests (in the control thread, after the reply went out) ---------------------------
    def serve_request(self, req: dict, state: dict) -> None:
        """Answer one request with a ``reply`` event: ``ok`` and ``result``, or the ``reason`` of a refusal."""
        cmd = req.get("cmd")
        handler = {"hold": self._req_hold, "tare": self._req_tare, "start_task": self._req_start_task,
                   "recover": self._req_recover}.get(cmd)
        try:
            ok, text = handler(req, state) if handler is not None else (False, f"unknown request {cmd!r}")
        except Exception as exc:  # noqa: BLE001 - a request never ends the loop
            log.exception("request %r failed", cmd)
            ok, text = False, f"{type(exc).__name__}: {exc}"
        self.requests_served += 1
        emit("reply", id=req.get("id"), ok=ok, **({"result": text} if ok else {"reason": text}))

    def _stale_inputs(self) -> str:
        """Why the arm's or the F/T's stream is not fresh enough to command on ("" if both are)."""
        now = time.monotonic_ns()
        max_age_ns = int(max(0.02, 10.0 * self.arm.period_s) * 1e9)
        problems = []
        for name, s in (("arm", self.control.last_joint), ("F/T", self.control.last_wrench)):
            if s is None or s.status is not Status.OK:
                problems.append(f"{name}: no valid sample (status {getattr(s, 'status', None)})")
            elif now - s.t_ns > max_age_ns:
                problems.append(f"{name}: the newest sample is {(now - s.t_ns) * 1e-6:.0f} ms old")
        return "; ".join(problems)

    def _req_hold(self, req: dict, state: dict):
        c = self.control.controller
        if req.get("on", True):
            c.hold_request = "deactivated"
            return True, "holding the arm's command (the task pauses)"
        if c.status.fault:
            return False, f"the controller has a latched fault ({c.status.fault}): recover first"
        stale = self._stale_inputs()
        if stale:
            return False, f"a stream is stale: {stale}"
        ok, reason = self.control.ready_to_activate()  # the safety supervisor's start check
        if not ok:
            return False, f"the safety supervisor refuses: {reason}"
        sup = self.control.supervisor
        if sup is not None and sup.status.tripped:
            return False, f"the safety supervisor has tripped ({sup.status.trip.detail}): recover first"
        c.hold_request = ""
        return True, "commanding the arm"

    def _moving(self) -> str:
        """The planner's phase if a task is under way, else ""."""
        pl = self.control.controller.planner
        return pl.phase if pl.started and pl.phase != "done" else ""

    def _req_tare(self, req: dict, state: dict):
        c = self.control.controller
        if c.status.in_contact:
            return False, "in contact: the tare needs the tool in free space, at rest"
        if self._moving():
            return False, f"the task is under way (phase {self._moving()}): tare at rest"
        c.tare(samples=self.gate.tare_samples)
        self.gate.tared = True
        return True, f"taring: the mean of the next {self.gate.tare_samples} F/T readings"

    def _req_start_task(self, req: dict, state: dict):
        c = self.control.controller
        if c.hold_request:
            return False, "the arm is held (inactive): activate first"
        if c.status.fault:
            return False, f"the controller has a latched fault ({c.status.fault}): recover first"
        if self._moving():
            return False, f"a task is under way (phase {self._moving()})"
        est = state["estimate"]
        if est is None:
            return False, "no object estimate yet (is the estimation process running and the object in view?)"
        age = (time.monotonic_ns() - est.t_ns) * 1e-9
        if age > self.stack.control.estimate_max_age_s:
            return False, f"the newest object estimate is {age:.2f} s old (limit {self.stack.control.estimate_max_age_s:g} s)"
        if not self.gate.tared or c.wrench.tare_pending:
            return False, "the F/T tare is not done yet"
        if c.planner.started:  # the last task is done: the next estimate starts a new one from here
            c.planner.started = False
        self.gate.task_allowed = True
        return True, "task started: the planner starts with the next object estimate"

    def _req_recover(self, req: dict, state: dict):
        c = self.control.controller
        sup = self.control.supervisor
        tripped = sup is not None and sup.status.tripped
        if not c.status.fault and not tripped:
            return False, "no latched fault (of the controller) and no safety trip to recover from"
        done = []
        if tripped:
            detail = sup.status.trip.detail
            ok, reason = self.control.recover()  # refused while the cause persists (force, a stale stream)
            if not ok:
                return False, f"the safety trip ({detail}) persists: {reason}"
            done.append(f"the safety trip ({detail})")
        if c.status.fault:
            done.append(f"the controller fault ({c.status.fault})")
            c.clear_fault()
        c.hold_request = "deactivated"
        state["fault_reported"] = False
        return True, f"cleared {' and '.join(done)}; holding (inactive)"

    def _publish_raw(self, pubs, which: int, seqs: list) -> None:
        """One of the raw streams: the arm's state (0), the F/T sample (1), the joint command (2)."""
        c = self.control
        seqs[which] += 1
        try:
            if which == 0 and c.last_joint is not None:
                js = c.last_joint
                msg = ArmState(max(js.t_ns, 0), max(js.seq, 0), js.status, js.q, js.dq)
            elif which == 1 and c.last_wrench is not None:
                msg = WrenchSample.from_sample(c.last_wrench)
            elif which == 2 and c.last_command is not None:
                msg = JointCommand(max(c.last_joint.t_ns, 0), seqs[which], c.last_command)
            else:
                return
            pubs[which].put(msg.encode())
        except ValueError:  # a sample the codec refuses (non-finite while a stream is lost): skipped
            pass

    def _publish_status(self, pub, t_ns: int, state: dict) -> None:
        st = self.control.controller.status
        now = time.monotonic_ns()
        js, ws, est = self.control.last_joint, self.control.last_wrench, state["estimate"]
        state["status_seq"] += 1
        try:
            msg = ControlStatus(t_ns, state["status_seq"], "running", st.phase, bool(st.in_contact), st.hold_reason,
                                bool(st.fault), np.asarray(st.p_d, dtype=float), np.asarray(st.p_r, dtype=float),
                                np.asarray(st.h_e, dtype=float), np.asarray(st.m_e, dtype=float),
                                (now - js.t_ns) * 1e-6 if js is not None and js.t_ns >= 0 else -1.0,
                                (now - ws.t_ns) * 1e-6 if ws is not None and ws.t_ns >= 0 else -1.0,
                                (now - est.t_ns) * 1e-6 if est is not None else -1.0)
            pub.put(msg.encode())
        except ValueError:  # a non-finite vector after a latched fault: the status of that tick is skipped
            state["status_failed"] += 1

    def _final(self, stats: LoopStats, state: dict, extra: dict) -> dict:
        c = self.control.controller
        st = c.status
        return {
            "end_reason": self.end_reason,
            "timing": {**stats.snapshot(), **extra},
            "realtime": self.realtime,
            "ticks": int(st.ticks),
            "holds": dict(st.holds),
            "fault": st.fault,
            "hold_timeout": bool(c.planner.hold_timeout),
            "hold_start_s": c.planner.t_hold_start,
            "phase": st.phase,
            "estimates_taken": self.link.estimates,
            "exposure_to_command_ms": _percentiles_ms(self.exposure_to_command_ns),
            "estimate_decode_rejected": self.link.stats.total_rejected,
            "estimates_future_rejected": self.link.future_rejected,
            "estimate_max_future_lead_ms": self.link.max_future_lead_ns * 1e-6,
            "rows_dropped": self.link.rows_dropped,
            "commands_rejected": int(self.control.commands_rejected),
            "status_encode_failed": state["status_failed"],
            "arm": self.arm.stats() if hasattr(self.arm, "stats") else {},
        }

    def save_log(self, path: Path) -> None:
        """The per-tick rows (LOG_FIELDS) for the run's summary and figure, and the raw inputs, commands and
        estimates taken for ``pbvic replay``."""
        arr = np.array(self.rows, dtype=float) if self.rows else np.zeros((0, len(LOG_FIELDS)))
        n = self.arm.n_joints
        inputs = np.array(self.inputs, dtype=np.float64) if self.inputs else np.zeros((0, 3 + n + 3 + 6 + 2))
        cmds = np.array([c if c is not None else np.full(n, np.nan) for c in self.commands]) if self.commands \
            else np.zeros((0, n))
        est = self.estimates_taken
        # stamps exactly (float64 would round them after ~100 days of uptime)
        js_t = np.array([r[0] for r in self.inputs], dtype=np.int64)
        ws_t = np.array([r[3 + n] for r in self.inputs], dtype=np.int64)
        now_t = np.array([r[-1] for r in self.inputs], dtype=np.int64)
        np.savez_compressed(
            path, rows=arr, fields=np.array(LOG_FIELDS), inputs=inputs, js_t_ns=js_t, ws_t_ns=ws_t, now_ns=now_t,
            n_joints=n,
            commands=cmds,
            est_t_ns=np.array([e.t_ns for e in est], dtype=np.int64), est_seq=np.array([e.seq for e in est], dtype=np.int64),
            est_status=np.array([int(e.status) for e in est], dtype=np.int64),
            est_verdict=np.array(self.verdicts_taken, dtype=np.int64),
            est_p=np.array([e.p for e in est]).reshape(-1, 3), est_q=np.array([e.q for e in est]).reshape(-1, 4),
            est_P=np.array([e.P for e in est]).reshape(-1, 6, 6))

    def close(self) -> None:
        """Leave the arm holding its last command (the C4G driver leaves open mode), close the sensor."""
        for dev in (self.arm, self.ft):
            if dev is None:
                continue
            try:
                dev.close()
            except Exception as exc:  # noqa: BLE001 - closing must not hide the run's report
                log.warning("closing %s: %s", getattr(dev, "name", dev), exc)


class _Discard:
    """A list that keeps nothing (a service's estimates taken)."""

    def __len__(self) -> int:
        return 0

    def append(self, _) -> None:
        pass


def _percentiles_ms(ns) -> dict:
    if not ns:
        return {"p50": None, "p99": None, "n": 0}
    a = np.asarray(ns, dtype=float) * 1e-6
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "n": int(a.size)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pbvic.runtime.control_process")
    ap.add_argument("--config", required=True)
    ap.add_argument("--connect", action="append", default=[], help="Zenoh endpoint of the supervisor (repeatable)")
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--out", default=None, help="folder for control_log.npz")
    ap.add_argument("--service", action="store_true",
                    help="start holding, start the task on request, run until stopped, keep no per-tick log")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="control: %(message)s")
    commands = CommandReader()
    stop = commands.stop
    stop_on_signals(stop)
    proc = None
    try:
        dep, bus, alive = open_child_bus(a.config, a.connect, "control")
        proc = ControlProcess(dep, bus, a.duration, service=a.service)
        emit("bound", **proc.bind())
        commands.go.wait()
        if stop.is_set():
            emit("final", end_reason="stopped before start")
            return 0
        proc.activate(commands.go_payload.get("overrides"))
        emit("ready")
        final = proc.run(stop, commands.requests)
        if a.out and not a.service:
            proc.save_log(Path(a.out) / "control_log.npz")
        proc.close()
        alive.close()
        emit("final", **final)
        bus.close()
        return 0 if not final.get("fault") and not final["end_reason"].startswith("arm") else 1
    except ConfigError as exc:
        emit("error", reason=str(exc), kind="config")
        return 2
    except Exception as exc:  # noqa: BLE001 - reported to the supervisor, the arm left holding
        log.exception("control process failed")
        emit("error", reason=f"{type(exc).__name__}: {exc}")
        return 1
    finally:
        if proc is not None:
            proc.close()


if __name__ == "__main__":
    sys.exit(main())
