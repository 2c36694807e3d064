"""Real-time set-up of a task's thread and process, and a true absolute sleep.

:func:`apply_realtime` asks the kernel for what :class:`RealtimeSettings` names and reports, item by item,
what it got: ``"ok"``, ``"off"`` (not asked for) or ``"refused: EPERM"`` (the errno name). :func:`probe_realtime` tells
what a process would get without keeping it (``pbvic run --check``). A refusal is
logged (one line) and the set-up goes on: the same code runs as root on the robot PC, as a user on a laptop
and in CI. Scope of each item (Linux):

* ``priority`` (``SCHED_FIFO``) and ``cpus`` (affinity): the calling thread (or the thread ``tid``);
* ``lock_memory`` (``mlockall(MCL_CURRENT | MCL_FUTURE)``), ``freeze_gc`` and ``switch_interval_s``: the
  whole process (one interpreter).

:func:`sleep_until_ns` sleeps until an absolute ``time.monotonic_ns()`` stamp (``clock_nanosleep`` with
``TIMER_ABSTIME``, which Python 3.11 does not expose), so a periodic loop's deadlines never drift.
"""

from __future__ import annotations

import ctypes
import errno
import gc
import logging
import math
import os
import sys
import time
from dataclasses import dataclass

__all__ = ["RealtimeSettings", "apply_realtime", "probe_realtime", "sleep_until_ns", "AbsoluteSleeper"]

log = logging.getLogger(__name__)

_libc = ctypes.CDLL(None, use_errno=True)  # the process's own libc (glibc exports both functions)

MCL_CURRENT, MCL_FUTURE = 1, 2  # bits/mman-linux.h
TIMER_ABSTIME = 1  # bits/time.h
CLOCK_MONOTONIC = time.CLOCK_MONOTONIC  # the clock of time.monotonic_ns()


@dataclass(frozen=True)
class RealtimeSettings:
    """What a task asks of the kernel. The defaults ask for nothing.

    * ``priority``: 0 leaves the scheduling policy alone; 1..99 is ``SCHED_FIFO`` at that priority.
    * ``cpus``: CPU ids the thread may run on (``None``: leave the affinity alone).
    * ``lock_memory``: ``mlockall`` current and future pages (no page fault in the loop; needs a large
      ``RLIMIT_MEMLOCK``, e.g. systemd's ``LimitMEMLOCK=infinity``).
    * ``freeze_gc``: collect, move every object to the permanent generation and disable the automatic
      collector. Warm up first (import, build, run a few cycles) so the loop allocates no new containers.
    * ``switch_interval_s``: the interpreter's GIL switch interval (``sys.setswitchinterval``; 5 ms by
      default), shorter so that a driver thread gets the GIL back quickly from another Python thread.
    """

    priority: int = 0
    cpus: frozenset[int] | None = None
    lock_memory: bool = False
    freeze_gc: bool = False
    switch_interval_s: float | None = None

    def __post_init__(self):
        p = self.priority
        if isinstance(p, bool) or not isinstance(p, int) or not 0 <= p <= 99:
            raise ValueError(f"priority: expected an integer 0 (off) or 1..99 (SCHED_FIFO), got {p!r}")
        if self.cpus is not None:
            try:
                cpus = frozenset(self.cpus)
            except TypeError:
                raise ValueError(f"cpus: expected a set of CPU ids or None, got {self.cpus!r}") from None
            if not cpus or any(isinstance(c, bool) or not isinstance(c, int) or c < 0 for c in cpus):
                raise ValueError(f"cpus: expected a non-empty set of CPU ids (integers >= 0), got {self.cpus!r}")
            object.__setattr__(self, "cpus", cpus)
        for name in ("lock_memory", "freeze_gc"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name}: expected true or false, got {getattr(self, name)!r}")
        s = self.switch_interval_s
        if s is not None and (isinstance(s, bool) or not isinstance(s, (int, float)) or not math.isfinite(s)
                              or s <= 0):
            raise ValueError(f"switch_interval_s: expected a positive number of seconds or None, got {s!r}")


def _refusal(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.errno is not None:
        return f"refused: {errno.errorcode.get(exc.errno, str(exc.errno))}"
    return f"refused: {type(exc).__name__}: {exc}"


def _mlockall() -> None:
    if _libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
        e = ctypes.get_errno()
        raise OSError(e, os.strerror(e))


def _munlockall() -> None:
    if _libc.munlockall() != 0:
        e = ctypes.get_errno()
        raise OSError(e, os.strerror(e))


def _freeze_gc() -> None:
    gc.collect()
    gc.freeze()
    gc.disable()


def apply_realtime(settings: RealtimeSettings, thread: str = "control", tid: int = 0) -> dict:
    """Apply ``settings`` where permitted; never raises.

    ``thread`` names the task in the log lines; ``tid`` is the native thread id that ``priority`` and
    ``cpus`` apply to (0: the calling thread, e.g. a driver's receive thread by its ``native_id``).
    Returns ``{"priority", "cpus", "lock_memory", "freeze_gc", "switch_interval_s"}``, each ``"ok"``,
    ``"off"`` or ``"refused: <ERRNO>"``.
    """
    s = settings
    items = [
        ("switch_interval_s", s.switch_interval_s is not None, f"GIL switch interval {s.switch_interval_s} s",
         lambda: sys.setswitchinterval(s.switch_interval_s)),
        ("freeze_gc", s.freeze_gc, "gc collect, freeze and disable", _freeze_gc),
        ("lock_memory", s.lock_memory, "mlockall(MCL_CURRENT | MCL_FUTURE)", _mlockall),
        ("cpus", s.cpus is not None, f"CPU affinity {sorted(s.cpus or ())}",
         lambda: os.sched_setaffinity(tid, s.cpus)),
        ("priority", s.priority > 0, f"SCHED_FIFO priority {s.priority}",
         lambda: os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(s.priority))),
    ]
    got = {}
    for key, wanted, what, apply in items:
        if not wanted:
            got[key] = "off"
            continue
        try:
            apply()
            got[key] = "ok"
        except Exception as exc:  # noqa: BLE001 - a refusal is reported, never raised into the task
            got[key] = _refusal(exc)
            log.warning("%s: %s %s (%s)", thread, what, got[key], exc)
    return {k: got[k] for k in ("priority", "cpus", "lock_memory", "freeze_gc", "switch_interval_s")}


def probe_realtime(settings: RealtimeSettings) -> dict:
    """What :func:`apply_realtime` would get for ``priority``, ``cpus`` and ``lock_memory``, without keeping
    it: priority and affinity are asked for by a short-lived thread of this process (the kernel's answer
    depends on the process's limits and capabilities, RLIMIT_RTPRIO, CAP_SYS_NICE, its allowed CPUs), the
    memory is locked and unlocked again. Never raises, logs nothing; ``{"priority", "cpus", "lock_memory"}``
    each ``"ok"``, ``"off"`` or ``"refused: <ERRNO>"``."""
    import threading

    s = settings
    got: dict = {}

    def ask() -> None:
        for key, wanted, apply in (
                ("cpus", s.cpus is not None, lambda: os.sched_setaffinity(0, s.cpus)),
                ("priority", s.priority > 0,
                 lambda: os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(s.priority)))):
            try:
                if wanted:
                    apply()
                got[key] = "ok" if wanted else "off"
            except Exception as exc:  # noqa: BLE001 - a refusal is the answer
                got[key] = _refusal(exc)

    t = threading.Thread(target=ask, name="realtime-probe", daemon=True)
    t.start()
    t.join(5.0)
    got.setdefault("cpus", "refused: no answer")
    got.setdefault("priority", "refused: no answer")
    if s.lock_memory:
        try:
            _mlockall()
            got["lock_memory"] = "ok"
            _munlockall()
        except Exception as exc:  # noqa: BLE001
            got["lock_memory"] = _refusal(exc)
    else:
        got["lock_memory"] = "off"
    return {k: got[k] for k in ("priority", "cpus", "lock_memory")}


# ------------------------------------------------------------------------------------------- absolute sleep
class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


_clock_nanosleep = _libc.clock_nanosleep
_clock_nanosleep.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Timespec), ctypes.c_void_p]
_clock_nanosleep.restype = ctypes.c_int  # the error number itself (0 on success), not -1 and errno


class AbsoluteSleeper:
    """``sleeper(t_ns)`` sleeps until ``time.monotonic_ns() >= t_ns``; its ``timespec`` is allocated once,
    so a loop that owns one sleeps without building ctypes objects per cycle (one per thread: not shared)."""

    __slots__ = ("_ts", "_p")

    def __init__(self):
        self._ts = _Timespec()
        self._p = ctypes.pointer(self._ts)

    def __call__(self, t_ns: int) -> None:
        if t_ns <= 0:
            return  # in the past of any monotonic stamp
        ts = self._ts
        ts.tv_sec, ts.tv_nsec = divmod(t_ns, 1_000_000_000)
        # the GIL is released during the call; a signal (EINTR) runs its Python handler between calls and
        # the same absolute deadline is slept again
        while (err := _clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, self._p, None)) == errno.EINTR:
            pass
        if err:
            raise OSError(err, f"clock_nanosleep: {os.strerror(err)}")


def sleep_until_ns(t_ns: int) -> None:
    """Sleep until ``time.monotonic_ns() >= t_ns`` (returns at once for a stamp in the past). Never returns
    early, EINTR included. Thread-safe (a fresh ``timespec`` per call; loops use :class:`AbsoluteSleeper`)."""
    AbsoluteSleeper()(t_ns)
