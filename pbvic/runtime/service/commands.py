"""Lifecycle commands over Zenoh: the queryable ``pbvic/<robot>/cmd/*`` of the supervisor and the client
``pbvic ctl`` uses.

A query on ``cmd/<command>`` (payload empty or a JSON object) is answered with one JSON object::

    {"command": "activate", "accepted": true,  "state": "active",   "result": "commanding the arm"}
    {"command": "stop",     "accepted": false, "state": "inactive", "reason": "…"}
    {"command": "status",   "accepted": true,  "state": "active",   "status": {…}}

``status`` is answered at once from the handler's thread. Every other command runs in the supervisor's
lifecycle thread, one at a time; the reply goes out when it is done (a deferred reply, pbvic.wire.bus), and
a command that arrives while another runs is refused (``busy``) — except ``stop`` during ``configure``: it
cancels the configure (what it started is stopped) and its reply comes when that is done. An unknown
command, a malformed payload and a command the current state does not take are refused with the reason and
change nothing.

A payload longer than :data:`MAX_PAYLOAD_BYTES` is refused by its length before anything parses it (and
counted in ``counts["oversized"]``): a command has at most a few small arguments, and ``json.loads`` of
megabytes would hold the GIL for as long (the session's ``max_message_size`` drops anything above one batch
or one camera frame before it reaches Python, pbvic.wire.zenoh_config).

For the client a denied query and a robot that does not exist look the same: an empty reply
(RUNTIME.md §1), which :func:`send_command` reports as :class:`NotAccepted` with that explanation.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor

from pbvic.wire.bus import Bus, BusError, NoAnswer
from pbvic.runtime.service.lifecycle import COMMANDS, Lifecycle

__all__ = ["CommandServer", "NotAccepted", "send_command", "COMMAND_TIMEOUT_S", "MAX_PAYLOAD_BYTES"]

#: the longest command payload parsed [bytes]
MAX_PAYLOAD_BYTES = 4096

#: how long pbvic ctl waits for each command's answer by default [s] (configure starts the processes)
COMMAND_TIMEOUT_S = {"configure": 240.0, "stop": 120.0, "recover": 120.0}
_DEFAULT_TIMEOUT_S = 15.0


def _answer(command: str, state: str, accepted: bool, text: str = "", **extra) -> bytes:
    body = {"command": command, "accepted": accepted, "state": state}
    if accepted:
        body["result"] = text
    else:
        body["reason"] = text
    body.update(extra)
    return json.dumps(body).encode()


class CommandServer:
    """Serves ``cmd/*`` on ``bus``. ``execute(command, args) -> (accepted, text)`` runs a lifecycle command
    (in this server's own thread); ``status() -> dict`` describes the deployment; ``state() -> str`` is the
    lifecycle state."""

    def __init__(self, bus: Bus, execute: Callable[[str, dict], tuple[bool, str]], status: Callable[[], dict],
                 state: Callable[[], str], cancel_configure: Callable[[], None] | None = None):
        self.bus = bus
        self._execute, self._status, self._state = execute, status, state
        self._cancel_configure = cancel_configure
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="lifecycle")
        self._lock = threading.Lock()
        self.running: str | None = None  # the command being executed
        self._stop_queued = False  # a stop waits for the configure it cancelled
        self.counts = {"accepted": 0, "refused": 0, "oversized": 0}
        self._handle = bus.queryable("cmd/*", self._on_query)

    def _refuse(self, command: str, reason: str) -> bytes:
        self.counts["refused"] += 1
        return _answer(command, self._state(), False, reason)

    def _on_query(self, key: str, payload: bytes):
        command = key.rpartition("/")[2][:64]
        if len(payload) > MAX_PAYLOAD_BYTES:  # before any parsing: its length is all we look at
            self.counts["oversized"] += 1
            return self._refuse(command, f"payload: {len(payload)} bytes, at most {MAX_PAYLOAD_BYTES}")
        try:
            args = json.loads(payload) if payload.strip() else {}
        except (ValueError, RecursionError):
            args = None
        if not isinstance(args, dict):
            return self._refuse(command, "payload: expected nothing or a JSON object")
        if command == "status":
            self.counts["accepted"] += 1
            return _answer("status", self._state(), True, status=self._status())
        if command not in COMMANDS:
            return self._refuse(command, Lifecycle.refusal(command, self._state()))
        with self._lock:
            if self.running == "configure" and command == "stop" and self._cancel_configure is not None:
                if self._stop_queued:
                    return self._refuse(command, "busy: a stop is already cancelling the configure")
                self._stop_queued = True
                self._cancel_configure()
                return self._pool.submit(self._run_stop_after_configure, args)
            if self.running is not None:
                return self._refuse(command, f"busy: {self.running} is in progress")
            self.running = command
        return self._pool.submit(self._run, command, args)

    def _run_stop_after_configure(self, args: dict) -> bytes:
        """The stop that cancelled a configure: runs once the configure has ended (the pool's one thread)."""
        with self._lock:
            self._stop_queued = False
            self.running = "stop"
        if self._state() == "unconfigured":  # the cancelled configure stopped what it had started
            with self._lock:
                self.running = None
            self.counts["accepted"] += 1
            return _answer("stop", self._state(), True, "stopped: the configure in progress was cancelled and what it "
                                                       "had started was stopped")
        return self._run("stop", args)

    def _run(self, command: str, args: dict) -> bytes:
        try:
            accepted, text = self._execute(command, args)
        except Exception as exc:  # noqa: BLE001 - the reply says what went wrong; the state is the supervisor's
            accepted, text = False, f"{type(exc).__name__}: {exc}"
        finally:
            with self._lock:
                self.running = None
        self.counts["accepted" if accepted else "refused"] += 1
        return _answer(command, self._state(), accepted, text)

    def submit(self, command: str, args: dict | None = None) -> Future:
        """Run ``command`` as if it had come over the bus (the supervisor's own start-up sequence)."""
        with self._lock:
            if self.running is not None:
                raise RuntimeError(f"busy: {self.running} is in progress")
            self.running = command
        return self._pool.submit(self._run, command, args or {})

    def close(self) -> None:
        self._handle.close()
        self._pool.shutdown(wait=True)


class NotAccepted(Exception):
    """The command was refused (the reason), or nothing answered it."""

    def __init__(self, message: str, reply: dict | None = None):
        super().__init__(message)
        self.reply = reply


def send_command(bus: Bus, command: str, args: dict | None = None, timeout_s: float | None = None) -> dict:
    """Send ``command`` and return the accepted reply; :class:`NotAccepted` if it was refused, denied or not
    answered; BusError for an error reply."""
    timeout = COMMAND_TIMEOUT_S.get(command, _DEFAULT_TIMEOUT_S) if timeout_s is None else timeout_s
    key = f"{bus.prefix}cmd/{command}"
    try:
        raw = bus.query(f"cmd/{command}", json.dumps(args).encode() if args else b"", timeout_s=timeout)
    except NoAnswer:
        raise NotAccepted(f"{command}: no answer: denied by access control or no such robot ({key})") from None
    except BusError as exc:
        if "Timeout" in str(exc):
            raise NotAccepted(f"{command}: no answer within {timeout:g} s ({key}); it may still be in progress "
                              f"(pbvic ctl status)") from None
        raise
    try:
        reply = json.loads(raw)
    except ValueError:
        raise NotAccepted(f"{command}: the answer is not JSON: {raw[:200]!r}") from None
    if not isinstance(reply, dict) or not reply.get("accepted"):
        reason = reply.get("reason", "?") if isinstance(reply, dict) else repr(reply)
        state = reply.get("state", "?") if isinstance(reply, dict) else "?"
        raise NotAccepted(f"{command} was not accepted: {reason} (state: {state})",
                          reply if isinstance(reply, dict) else None)
    return reply
