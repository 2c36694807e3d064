"""The lifecycle of a deployment as the supervisor holds it: states, commands and which command applies in
which state (the supervisor does the work; :mod:`pbvic.runtime.processes.supervisor` says how each maps onto the
processes).

    unconfigured --configure--> inactive --activate--> active
         ^                        ^  <--deactivate--     |
         +---------stop-----------+----------stop--------+
    error --recover--> inactive (the control loop still runs) or unconfigured (it had ended)
    any state --(a process fails, the controller latches a fault)--> error, with its reason

* ``unconfigured``: the supervisor and its Zenoh session run; no device is open, no child process runs.
* ``inactive``: the processes run, the devices are active and the control loop answers the arm every
  cycle, holding its command (hold reason ``deactivated``): the streams, the estimator and the F/T tare
  work, nothing moves.
* ``active``: the controller's commands go to the arm; with no task it keeps the pose it holds, and
  ``start_task`` starts the planner's task. ``deactivate`` pauses it where it is (a hold integrates
  nothing, so ``activate`` resumes it without a jump).
* ``error``: something failed while running (the reason says what); the arm holds if the control loop
  still runs. A ``configure`` that fails stops what it started and leaves the state ``unconfigured`` (its
  reason is the reply and ``last_error``).

A ``stop`` while ``configure`` runs (still ``unconfigured``) cancels it: what it started is stopped and the
state stays ``unconfigured`` (pbvic/runtime/service/commands.py).

``status`` is answered in every state. A command that does not apply in the current state, an unknown
command, and a command the processes refuse (``activate`` on a stale stream, ``start_task`` without an
estimate, ``tare`` in contact) are refused with the reason and leave the state as it was.
"""

from __future__ import annotations

import threading
import time
from collections import deque

__all__ = ["STATES", "COMMANDS", "Lifecycle"]

STATES = ("unconfigured", "inactive", "active", "error")
COMMANDS = ("configure", "activate", "deactivate", "tare", "start_task", "stop", "recover", "status")

#: command -> the states it applies in
_ALLOWED = {
    "configure": ("unconfigured",),
    "activate": ("inactive",),
    "deactivate": ("active",),
    "tare": ("inactive", "active"),
    "start_task": ("active",),
    "stop": ("inactive", "active", "error"),
    "recover": ("error",),
    "status": STATES,
}

_HINT = {
    ("configure", "inactive"): "already configured",
    ("configure", "active"): "already configured and active",
    ("configure", "error"): "recover first",
    ("activate", "unconfigured"): "configure first",
    ("activate", "active"): "already active",
    ("activate", "error"): "recover first",
    ("deactivate", "unconfigured"): "nothing is active",
    ("deactivate", "inactive"): "already inactive",
    ("deactivate", "error"): "recover first",
    ("tare", "unconfigured"): "no F/T sensor is open: configure first",
    ("tare", "error"): "recover first",
    ("start_task", "unconfigured"): "configure and activate first",
    ("start_task", "inactive"): "activate first",
    ("start_task", "error"): "recover first",
    ("stop", "unconfigured"): "nothing runs",
    ("recover", "unconfigured"): "no error to recover from",
    ("recover", "inactive"): "no error to recover from",
    ("recover", "active"): "no error to recover from",
}


class Lifecycle:
    """The current state, the reason of an error, and the transitions so far (thread-safe)."""

    def __init__(self):
        self._lock = threading.Lock()
        self.state = "unconfigured"
        self.reason = ""
        self.last_error = ""
        self.transitions = 0
        #: (wall time, state, reason) of the latest transitions
        self.history: deque[tuple[float, str, str]] = deque([(time.time(), self.state, "")], maxlen=1000)
        #: [start, end] (monotonic ns; end None while active) of every stretch in ``active``: the task's time
        self.active_windows: list[list] = []

    @staticmethod
    def refusal(command: str, state: str) -> str | None:
        """Why ``command`` does not apply in ``state`` (None: it does)."""
        if command not in _ALLOWED:
            return f"unknown command {command!r} (known: {', '.join(COMMANDS)})"
        if state in _ALLOWED[command]:
            return None
        hint = _HINT.get((command, state))
        return (f"{command} does not apply in state {state}" + (f": {hint}" if hint else "")
                + f" (it applies in {', '.join(_ALLOWED[command])})")

    def check(self, command: str) -> str | None:
        return self.refusal(command, self.state)

    def to(self, state: str, reason: str = "") -> None:
        if state not in STATES:
            raise ValueError(f"lifecycle state: expected one of {', '.join(STATES)}, got {state!r}")
        with self._lock:
            self.state = state
            self.reason = reason if state == "error" else ""
            if state == "error":
                self.last_error = reason
            self.transitions += 1
            self.history.append((time.time(), state, self.reason))
            open_window = bool(self.active_windows) and self.active_windows[-1][1] is None
            if state == "active" and not open_window:
                self.active_windows.append([time.monotonic_ns(), None])
            elif state != "active" and open_window:
                self.active_windows[-1][1] = time.monotonic_ns()

    def end_active(self) -> None:
        """The processes stop: the active stretch ends now (whatever the state says until they have)."""
        with self._lock:
            if self.active_windows and self.active_windows[-1][1] is None:
                self.active_windows[-1][1] = time.monotonic_ns()

    def failed(self, reason: str) -> None:
        """A command failed without changing the state (e.g. a configure whose processes did not start)."""
        with self._lock:
            self.last_error = reason

    def snapshot(self) -> dict:
        with self._lock:
            return {"state": self.state, "reason": self.reason, "last_error": self.last_error,
                    "transitions": self.transitions}
