"""The systemd notify protocol without libsystemd (sd_notify(3), RUNTIME.md §3), and the watchdog policy.

:class:`Notifier` sends ``KEY=VALUE`` lines as one datagram to the AF_UNIX socket named by ``NOTIFY_SOCKET``
(a path, or ``@name`` in the abstract namespace); without it every call is a no-op that returns False. It
never raises: a send that fails is counted (``errors``), because the service must not stop over its
manager's socket. ``WATCHDOG_USEC`` (with ``WATCHDOG_PID`` unset or this process's pid) enables the
watchdog: :class:`Watchdog` sends ``WATCHDOG=1`` at a quarter of the interval (so no gap between two pings
comes near half of it), but only while the caller says the thing it watches is healthy — for ``pbvic run``,
that fresh ``control/status`` keeps coming from the control loop (:class:`StatusFreshness`), so a stuck loop
stops the pings and systemd's ``WatchdogSec`` fires. :class:`WatchdogThread` ticks it from a thread of its
own, so nothing the service's other threads do (stopping processes, answering commands) delays a ping; it
holds the GIL only to ask the health and send one datagram.

``child_environment`` removes the variables from a child's environment: only the supervisor talks to
systemd (``NotifyAccess=main``).
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from collections.abc import Callable

__all__ = ["Notifier", "Watchdog", "WatchdogThread", "StatusFreshness", "child_environment", "NOTIFY_VARIABLES"]

log = logging.getLogger("pbvic.notify")

NOTIFY_VARIABLES = ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID")


def child_environment(env: dict) -> dict:
    """A copy of ``env`` without the notify variables (a child must not speak for the service)."""
    return {k: v for k, v in env.items() if k not in NOTIFY_VARIABLES}


def _socket_address(value: str | None) -> str | bytes | None:
    if not value:
        return None
    if value.startswith("@"):  # abstract namespace: a leading NUL byte
        return b"\0" + value[1:].encode()
    if value.startswith("/"):
        return value
    log.warning("NOTIFY_SOCKET=%r is neither a path nor @abstract: not notifying", value)
    return None


def _watchdog_interval(usec: str | None, pid: str | None, own_pid: int) -> float | None:
    """The watchdog timeout [s] if it is meant for this process, else None (sd_watchdog_enabled(3))."""
    if usec is None:
        return None
    try:
        us = int(usec)
    except ValueError:
        log.warning("WATCHDOG_USEC=%r is not an integer: watchdog off", usec)
        return None
    if us <= 0:
        log.warning("WATCHDOG_USEC=%r is not positive: watchdog off", usec)
        return None
    if pid is not None:
        try:
            if int(pid) != own_pid:
                return None  # meant for another process of the service
        except ValueError:
            log.warning("WATCHDOG_PID=%r is not a pid: watchdog off", pid)
            return None
    return us * 1e-6


class Notifier:
    """``sd_notify`` for this process: ``ready()``, ``status(text)``, ``watchdog()``, ``stopping()``, or
    ``notify("KEY=VALUE", …)``. ``environ`` defaults to ``os.environ``; ``pid`` to ``os.getpid()``."""

    def __init__(self, environ: dict | None = None, pid: int | None = None):
        env = os.environ if environ is None else environ
        self.address = _socket_address(env.get("NOTIFY_SOCKET"))
        self.watchdog_s = _watchdog_interval(env.get("WATCHDOG_USEC"), env.get("WATCHDOG_PID"),
                                             os.getpid() if pid is None else pid)
        self.sent = 0
        self.errors = 0
        self.last_status = None
        self._sock = None

    @property
    def enabled(self) -> bool:
        return self.address is not None

    def notify(self, *lines: str) -> bool:
        """One datagram of ``lines``; False if not enabled or the send failed (counted)."""
        if self.address is None:
            return False
        msg = "\n".join(lines).encode()
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.sendto(msg, self.address)
        except OSError as exc:
            self.errors += 1
            if self.errors == 1:
                log.warning("sd_notify to %r failed: %s", self.address, exc)
            return False
        self.sent += 1
        return True

    def ready(self, status: str | None = None) -> bool:
        return self.notify("READY=1", *([_status_line(status)] if status else []))

    def status(self, text: str) -> bool:
        """``STATUS=text`` if it differs from the last one sent (one line)."""
        line = _status_line(text)
        if line == self.last_status:
            return False
        self.last_status = line
        return self.notify(line)

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def stopping(self, status: str | None = None) -> bool:
        return self.notify("STOPPING=1", *([_status_line(status)] if status else []))

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def _status_line(text: str) -> str:
    return "STATUS=" + " ".join(str(text).split())


class StatusFreshness:
    """Whether the control loop's status stream is fresh: the newest ``control/status`` arrived at most
    ``fresh_s`` ago (the supervisor's monotonic clock; the control process publishes at 50 Hz)."""

    def __init__(self, fresh_s: float = 0.5):
        self.fresh_s = float(fresh_s)
        self.t_rx: float | None = None
        self.received = 0

    def feed(self, now: float | None = None) -> None:
        self.t_rx = time.monotonic() if now is None else now
        self.received += 1

    def age(self, now: float | None = None) -> float | None:
        if self.t_rx is None:
            return None
        return (time.monotonic() if now is None else now) - self.t_rx

    def fresh(self, now: float | None = None) -> bool:
        a = self.age(now)
        return a is not None and a <= self.fresh_s


class Watchdog:
    """``WATCHDOG=1`` at a quarter of ``notifier.watchdog_s``, each only when :meth:`tick` is told the
    watched loop is healthy: an unhealthy spell delays the next ping until health is back (no catch-up
    burst). ``gaps`` keeps the longest time between two pings (``max_gap_s``)."""

    def __init__(self, notifier: Notifier):
        self.notifier = notifier
        self.interval_s = notifier.watchdog_s / 4.0 if notifier.watchdog_s else None
        self.max_gap_s = 0.0
        self.t_last: float | None = None
        self.pings = 0
        self.withheld = 0  # ticks on which a ping was due but the loop was not healthy

    @property
    def enabled(self) -> bool:
        return self.interval_s is not None and self.notifier.enabled

    def tick(self, healthy: bool, now: float | None = None) -> bool:
        """Ping if one is due and ``healthy``; returns whether it pinged."""
        if not self.enabled:
            return False
        now = time.monotonic() if now is None else now
        if self.t_last is not None and now - self.t_last < self.interval_s:
            return False
        if not healthy:
            self.withheld += 1
            return False
        if self.t_last is not None:
            self.max_gap_s = max(self.max_gap_s, now - self.t_last)
        self.t_last = now
        self.pings += 1
        return self.notifier.watchdog()


class WatchdogThread:
    """Ticks ``watchdog`` with ``healthy()`` from a daemon thread of its own, every ``period_s`` (default a
    quarter of the ping interval); :meth:`stop` ends it. Without an enabled watchdog it starts nothing."""

    def __init__(self, watchdog: Watchdog, healthy: Callable[[], bool], period_s: float | None = None):
        self.watchdog, self.healthy = watchdog, healthy
        self.period_s = period_s if period_s is not None else (watchdog.interval_s or 1.0) / 4.0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.errors = 0

    def start(self) -> "WatchdogThread":
        if self.watchdog.enabled and self._thread is None:
            self._thread = threading.Thread(target=self._run, name="watchdog", daemon=True)
            self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            try:
                healthy = bool(self.healthy())
            except Exception:  # noqa: BLE001 - a health question that fails is an unhealthy answer, not a crash
                self.errors += 1
                healthy = False
            self.watchdog.tick(healthy)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
