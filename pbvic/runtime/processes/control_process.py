"""The control process: the 1 ms task on the cell's arm and F/T sensor, talking to the estimator over the bus.

One Python thread does the work (DESIGN "Execution modes", issue: the arm's reply path must not wait on the
GIL of another task): the arm's state paces the loop (a controller-clocked arm: :class:`DevicePacedLoop`;
otherwise a :class:`PeriodicLoop` at the arm's period), each cycle steps the
:class:`~pbvic.runtime.stack.session.ControlSession` on the arm's state and the newest F/T sample (the newest estimate,
controller, supervisor, joint command; the control stream's rows go to the estimator in 10 ms batches) and sends
its command (an inline arm driver replies with it). Zenoh's own threads are Rust; the subscriptions are ring
channels polled from the loop, so no Python callback competes for the GIL. Telemetry: ``control/status`` at 50 Hz, ``timing/
control`` once a second; the process holds the arm if the estimate is older than ``[control]
estimate_max_age_s`` (the controller's ``estimate_stale`` hold) and never blocks on the network.

Run by the supervisor (``pbvic run``) as ``python -m pbvic.runtime.processes.control_process --config FILE --connect
ENDPOINT …`` with the JSON-lines protocol of :mod:`pbvic.runtime.processes.process_io`: ``bound`` (the arm's port is
open), then a ``go`` command with the device overrides a simulation reports (ports), ``ready``, and on a stop
command, SIGTERM or the task's end the arm is left holding (the C4G driver leaves open mode), ``final``. A
controller-clocked arm that stops calling for ``ARM_SILENCE_END_S`` ends the loop too (end reason ``arm: the
state stream is lost``), so the supervisor can report it.

The supervisor's lifecycle commands arrive as requests on stdin and are answered from the loop, after the
cycle's reply went out (:meth:`ControlProcess.serve_request`): ``hold`` (on: the controller holds its command,
reason ``deactivated``; off: it commands again, refused while a stream is stale or a fault is latched),
``tare`` (refused in contact or while the task moves), ``start_task`` (refused without a fresh estimate or
while a task runs; after a finished or aborted task it starts a new one: the only way a press starts) and
``recover`` (clears a latched controller fault or a safety trip, holding; a trip has aborted the task). A
fault the controller latches is reported at once (a ``fault`` event). With ``--service`` the process starts
holding, its task waits for ``start_task``, it does not end with the task, and it keeps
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
from pbvic.control.freshness import age_text, is_fresh
from pbvic.config.deployment import Deployment
from pbvic.interfaces import LifecycleState
from pbvic.runtime.stack.builder import build_control_session
from pbvic.wire.bus import Bus
from pbvic.runtime.stack.cell import Cell
from pbvic.devices import build_device
from pbvic.wire.links import ControlLink
from pbvic.wire.messages import ArmState, ControlStatus, JointCommand, WrenchSample
from pbvic.runtime.processes.process_io import (CommandReader, emit, open_child_bus, scenario_of, stack_of, stop_on_signals,
                                      timing_message)
from pbvic.runtime.processes.realtime import RealtimeSettings, apply_realtime
from pbvic.runtime.processes.run_recording import StepLog
from pbvic.runtime.processes.scheduler import DevicePacedLoop, Every, LoopStats, PeriodicLoop
from pbvic.runtime.stack.session import ControlSession
from pbvic.runtime.stack.tasks import StartGate
from pbvic.stats import percentiles
from pbvic.types import Status

__all__ = ["ControlProcess", "main"]

log = logging.getLogger("pbvic.control")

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
        self.control: ControlSession | None = None
        self.link = ControlLink(bus, clock=self.arm.clock)  # estimates stamped ahead of the arm's clock: refused
        self.final: dict = {}
        # the raw inputs of every step, the estimates taken, the commands and the control rows: the run's
        # recording (its report, and what `pbvic replay` runs again)
        self.log = StepLog()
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

    def activate(self, overrides: dict | None = None, timeout_s: float = 30.0, before_arm=None) -> None:
        """Build and start the F/T sensor (with the ``overrides`` a simulation reports), build the controller,
        apply the real-time set-up to this thread, then start the arm (its handshake): from there on the loop
        must answer at once — nothing slow (the GC freeze, building the stack) may come between. ``before_arm``:
        called just before (the supervisor of a simulated KUKA cell then has its RSI program started)."""
        o = overrides or {}
        ft_section = self.dep.devices.ft.model_copy(update=o.get("ft", {}))
        self.ft = build_device("ft", ft_section)
        self.ft.configure()
        self.ft.activate()
        cell = Cell.of_deployment(self.dep, self.scn)
        self.control = build_control_session(cell, self.stack, self.link, self.arm.clock.now_ns, cell.arm_period_s)
        self.gate = self.control.gate
        if self.service:  # inactive until activated; the task waits for start_task
            self.control.controller.hold_request = "deactivated"
            self.control.wait_for_start()
        rt = self.dep.realtime
        self.realtime = apply_realtime(RealtimeSettings(priority=rt.control_priority,
                                                        cpus=frozenset(rt.control_cpus) if rt.control_cpus else None,
                                                        lock_memory=rt.lock_memory, freeze_gc=rt.freeze_gc),
                                       thread="control")
        # the F/T records queued while the stack was built (the kernels' load, the GC freeze: ~1 s, a thousand
        # Net F/T records) are read now: the loop's first read paid 40-80 ms for them and the arm went stale
        self.ft.read()
        if before_arm is not None:
            before_arm()
        self.arm.activate()

    # --- the loop -------------------------------------------------------------------------------------------
    def run(self, stop: threading.Event, requests: deque | None = None) -> dict:
        """Run until ``stop``, the duration, the task's end (+0.5 s; not in a service) or an arm fault, answering
        ``requests`` (one per cycle); returns the final report. Call it right after :meth:`activate` (an inline
        responder answers only while it runs)."""
        arm, control = self.arm, self.control
        controller = control.controller
        st = controller.status
        requests = requests if requests is not None else deque()
        status_pub = self.bus.publisher("control/status")
        timing_pub = self.bus.publisher("timing/control")
        every_status = Every(0.02)
        # the raw streams for monitors and recordings, 50 Hz each, a quarter period apart from the status and
        # from each other so that no cycle carries more than one publication
        raw_pubs = (self.bus.publisher("arm/state"), self.bus.publisher("ft/wrench"), self.bus.publisher("arm/command"))
        raw_phase = {"k": 0, "seq": [0, 0, 0]}
        end_phases = ("done",) if self.stack.task.retract else ("retract", "done")
        add_step = self.log.add
        if self.service:  # no per-step log: it would grow without end

            def add_step(_):
                pass

        state = {"t_end": None, "status_seq": 0, "timing_seq": 0, "status_failed": 0,
                 "estimate": None, "fault_reported": False, "task_seen": False}
        service = self.service
        exposure_to_command = self.exposure_to_command_ns
        t_wall_end = time.monotonic_ns() + int(self.duration_s * 1e9) if self.duration_s else None

        arm_read, ft_read, arm_write, step = arm.read, self.ft.read, arm.write, control.step

        def tick(js):
            """The cycle's work before the reply: the session's step on the arm's state ``js`` and the newest
            F/T sample (the newest estimate, controller, supervisor, the rows); returns the command."""
            ws = ft_read()
            cmd = step(js, ws)
            est = control.taken
            if est is not None:
                state["estimate"] = est
                if control.admitted and cmd is not None:  # the first command computed with this frame's estimate
                    exposure_to_command.append(time.monotonic_ns() - est.t_ns)
            add_step(control)
            return cmd

        def tick_and_send(js) -> None:
            cmd = tick(js)
            if cmd is not None and not arm_write(cmd):
                control.commands_rejected += 1

        def after(t_ns: int) -> bool:
            """What may wait until the reply is out: telemetry, timing, the end of the run."""
            # the run's timing per phase: before the first task, during a task (running and commanded), after
            if controller.task_state == "running" and not controller.hold_request:
                state["task_seen"] = True
                phase = "during_task"
            else:
                phase = "after" if state["task_seen"] else "before_activation"
            if phase != stats.phase:
                stats.set_phase(phase)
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
            stats.set_phase("before_activation")  # from the first cycle: after() sets it once that ran
            done = threading.Event()

            def paced_tick(_k, s):
                return tick(s)

            def inline_step(s):
                return loop.on_state(s, paced_tick)  # the reply carries the session's command (None: a repeat)

            def after_reply(s):
                if not after(s.t_ns):
                    done.set()

            def on_timeout(s):
                if not silent(s):
                    done.set()

            arm.serve(inline_step, lambda: done.is_set() or stop.is_set(), timeout_s=0.1, on_timeout=on_timeout,
                      after_reply=after_reply)
            if stop.is_set() and not self.end_reason:
                self.end_reason = "stopped"
            extra = {"timeouts": loop.timeouts, "restarts": loop.restarts, "responder": "inline"}
        elif getattr(arm, "clocked", False):
            loop = DevicePacedLoop.for_arm(arm, timeout_s=0.1)
            stats = loop.stats
            stats.set_phase("before_activation")  # from the first cycle: after() sets it once that ran

            def paced(k, s):
                tick_and_send(arm_read())
                return after(s.t_ns)

            loop.run(paced, stop=stop, on_timeout=silent)
            extra = {"timeouts": loop.timeouts, "restarts": loop.restarts, "responder": "thread"}
        else:
            loop = PeriodicLoop(arm.period_s)
            stats = loop.stats
            stats.set_phase("before_activation")  # from the first cycle: after() sets it once that ran

            def periodic(k, t_dl):
                tick_and_send(arm_read())
                return after(time.monotonic_ns())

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
        if self._moving() or c.task_state == "running":
            return False, f"a task is under way (phase {self._moving() or c.status.phase})"
        est = state["estimate"]
        if est is None:
            return False, "no object estimate yet (is the estimation process running and the object in view?)"
        age = (time.monotonic_ns() - est.t_ns) * 1e-9
        limit = self.stack.control.estimate_max_age_s
        if not is_fresh(age, limit):
            return False, f"the newest object estimate is {age_text(age)} (limit {limit:g} s)"
        if not self.gate.tared or c.wrench.tare_pending:
            return False, "the F/T tare is not done yet"
        c.start_task()  # idle, done or aborted -> running: the next estimate starts the press from here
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
        again = "; the task was aborted: start_task presses again" if c.task_state == "aborted" else ""
        return True, f"cleared {' and '.join(done)}; holding (inactive){again}"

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
                                (now - est.t_ns) * 1e-6 if est is not None else -1.0,
                                self.control.controller.task_state)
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
            "task": c.task_state,
            "tared": bool(self.gate.tared),
            "safety": self.control.supervisor.status.snapshot() if self.control.supervisor is not None else None,
            "estimates_taken": self.link.estimates,
            "exposure_to_command_ms": percentiles(self.exposure_to_command_ns, scale=1e-6),
            "estimate_decode_rejected": self.link.stats.total_rejected,
            "estimates_future_rejected": self.link.future_rejected,
            "estimate_max_future_lead_ms": self.link.max_future_lead_ns * 1e-6,
            "rows_dropped": self.link.rows_dropped,
            # not sent: refused by write(), or (inline) by the driver when the reply was built
            "commands_rejected": int(self.control.commands_rejected) + int(getattr(self.arm, "rejected_commands", 0)),
            "status_encode_failed": state["status_failed"],
            "arm": self.arm.stats() if hasattr(self.arm, "stats") else {},
        }

    def save_recording(self, path: Path, config: str) -> None:
        """The run's raw inputs, the estimates taken, the commands and the control rows as the versioned MCAP
        ``pbvic sim`` writes (pbvic.runtime.processes.run_recording): for the run's report and ``pbvic replay``."""
        self.log.write(path, str(Path(config).resolve()), self.arm.period_s)

    def close(self) -> None:
        """Leave the arm holding its last command (the C4G driver leaves open mode), close the sensor."""
        for dev in (self.arm, self.ft):
            if dev is None:
                continue
            try:
                dev.close()
            except Exception as exc:  # noqa: BLE001 - closing must not hide the run's report
                log.warning("closing %s: %s", getattr(dev, "name", dev), exc)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pbvic.runtime.processes.control_process")
    ap.add_argument("--config", required=True)
    ap.add_argument("--simulate", default=None, metavar="SCENARIO.toml",
                    help="dry run against this scenario's simulated cell (as the supervisor was told)")
    ap.add_argument("--render-camera", action="store_true", help="the dry run's camera renders (as the supervisor was told)")
    ap.add_argument("--connect", action="append", default=[], help="Zenoh endpoint of the supervisor (repeatable)")
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--out", default=None, help="folder for run.mcap (the run's inputs and outputs)")
    ap.add_argument("--service", action="store_true",
                    help="start holding, start the task on request, run until stopped, keep no per-tick log")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="control: %(message)s")
    commands = CommandReader()
    stop = commands.stop
    stop_on_signals(stop)
    proc = None
    try:
        dep, bus, alive = open_child_bus(a.config, a.connect, "control", a.simulate, a.render_camera)
        proc = ControlProcess(dep, bus, a.duration, service=a.service)
        emit("bound", **proc.bind())
        commands.go.wait()
        if stop.is_set():
            emit("final", end_reason="stopped before start")
            return 0
        proc.activate(commands.go_payload.get("overrides"), before_arm=lambda: emit("arm_activating"))
        emit("ready")
        final = proc.run(stop, commands.requests)
        proc.close()  # the arm left holding first: writing the recording takes a while
        if a.out and not a.service:
            proc.save_recording(Path(a.out) / "run.mcap", a.config)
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
