"""One time base across hosts: the robot PC's clock, and the estimation host's offset to it.

**The reference** is the robot PC's ``CLOCK_MONOTONIC`` — the clock the arm driver stamps its states with
(``time.monotonic_ns()`` at packet arrival), so the control rows, the control process's "now" and every age
the controller and the safety supervisor judge (``estimate_stale``) are in it. The supervisor (``pbvic run``)
runs on the robot PC and answers that clock on the queryable ``pbvic/<robot>/clock/now``
(:func:`serve_clock`; a Python callback on Zenoh's thread in the supervisor, nowhere near the 1 ms loop).

**The estimation host** (``[processes] estimation = "remote"``, ``pbvic estimate``) has its own
``CLOCK_MONOTONIC``, unrelated to the robot PC's (each counts from its own boot). :class:`TimeBase` measures
the offset by round trips over Zenoh, NTP-style: a burst of ``burst`` queries ``spacing_s`` apart (spread
over 0.15 s, so that some fall where no other thread of the process holds the GIL — Python's switch interval
is 5 ms, which would stretch a round trip), each stamped locally at send and receipt; the one with the
smallest round-trip time gives ``offset = t_server − (t_send + t_recv)/2`` with ``uncertainty = RTT/2`` (the
true offset lies within it whatever the asymmetry of the two legs), so ``robot_ns = local_ns + offset``.
It is measured at start and every ``period_s`` while running; a new offset
that differs from the last by more than both uncertainties plus ``jump_tolerance_ns`` is a *jump* (counted,
logged: a host suspended, the robot PC rebooted), a slower change beyond ``drift_tolerance_ppm`` a *drift*
(counted, logged); both are adopted — the newest measurement is the best knowledge. A burst whose best
uncertainty exceeds ``max_uncertainty_ns`` (a congested link) is not adopted. While no offset is known, the
estimation process publishes no estimate (its frames are counted in ``frames_without_time_base``).

What each host must run: nothing beyond pbvic — the round trips need no clock discipline, since both
clocks are monotonic and only their offset (and its slow drift, tens of ppm for unsynchronised crystals,
a fraction of a millisecond between refreshes) matters. The alternative for sub-100 µs agreement is a
clock both sides discipline — ``CLOCK_REALTIME``/``CLOCK_TAI`` with PTP (``ptp4l`` + ``phc2sys``) or
chrony — which pbvic does *not* use: its stamps stay monotonic (never stepped by a time daemon), and the
measured offset is good to RTT/2 (measured over loopback Zenoh: ±0.25 ms on a quiet machine, ±0.4–2.3 ms
during a run on a loaded one; a LAN adds its own round trip), well inside the 38 ms camera period.

**Which clock a camera stamps in** is the camera section's ``stamps`` key: ``"robot"`` (the default for
kind ``zenoh``: a camera node on the robot PC — the simulated cell's, ``python -m drivers.zenoh_frames
publish`` there — stamps the robot PC's clock) or ``"local"`` (for kind ``opencv``, always: a camera the
estimation process grabs itself stamps its host's clock; so does a Zenoh node on the estimation host).
:class:`FrameTimes` puts each frame in robot time before the rows are windowed, so the estimates go out in
robot time. An estimation process on the robot PC (a child of ``pbvic run``) uses
:meth:`TimeBase.same_clock`: one clock, offset 0 exactly.

Simulation aids (for tests; only in a standalone estimation process — ``pbvic estimate``):

* ``PBVIC_SIM_CLOCK_SHIFT_S=N``: the process behaves as on a host whose clock reads N s ahead of the robot
  PC's: every clock reading it stamps with is shifted by N s (:func:`shifted_clock`), and in a simulation
  deployment a Zenoh camera declared ``stamps = "local"`` (whose node is really the simulated cell's, on the
  robot PC) has its frames restamped by N s, as a camera attached to that host would have stamped them.
* ``PBVIC_SIM_NO_TIMEBASE=1``: no offset is measured; the process takes its own clock for the robot's (what
  an estimator that ignores the time base would do), so the control side must reject its estimates.
"""

from __future__ import annotations

import logging
import math
import os
import struct
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace

from pbvic.interfaces import Clock

__all__ = ["CLOCK_KEY", "SHIFT_ENV", "NO_TIMEBASE_ENV", "RoundTrip", "estimate_offset", "encode_clock_reply",
           "decode_clock_reply", "serve_clock", "shifted_clock", "TimeBase", "FrameTimes", "frame_times_for"]

log = logging.getLogger("pbvic.timebase")

CLOCK_KEY = "clock/now"
#: simulation aid: shift this process's clock readings by N seconds (see the module's docstring)
SHIFT_ENV = "PBVIC_SIM_CLOCK_SHIFT_S"
#: simulation aid: measure no offset, take the local clock for the robot's
NO_TIMEBASE_ENV = "PBVIC_SIM_NO_TIMEBASE"

_REPLY = struct.Struct("<4sq")
_MAGIC = b"PBCK"


def encode_clock_reply(t_ns: int) -> bytes:
    """The queryable's answer: the server clock's reading [ns]."""
    return _REPLY.pack(_MAGIC, int(t_ns))


def decode_clock_reply(payload: bytes) -> int:
    """The server's stamp from a reply; ValueError for anything that is not one (length, magic, a negative
    stamp)."""
    if len(payload) != _REPLY.size:
        raise ValueError(f"clock reply: expected {_REPLY.size} bytes, got {len(payload)}")
    magic, t_ns = _REPLY.unpack(payload)
    if magic != _MAGIC:
        raise ValueError(f"clock reply: bad magic {magic!r}")
    if t_ns < 0:
        raise ValueError(f"clock reply: negative stamp {t_ns}")
    return t_ns


def serve_clock(bus, clock_ns: Callable[[], int] = time.monotonic_ns):
    """Answer ``clock/now`` on ``bus`` with ``clock_ns()`` (the robot PC's clock); returns the handle."""
    return bus.queryable(CLOCK_KEY, lambda _key, _payload: encode_clock_reply(clock_ns()))


def _shift_ns(env) -> int:
    text = env.get(SHIFT_ENV, "").strip()
    if not text:
        return 0
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not math.isfinite(v):
        from pbvic.config import ConfigError

        raise ConfigError(f"{SHIFT_ENV}: expected a number of seconds (a simulation aid), got {text!r}")
    return int(round(v * 1e9))


def shifted_clock(shift_ns: int) -> Callable[[], int]:
    """This host's monotonic clock read ``shift_ns`` ahead (the simulation aid; 0: the clock itself)."""
    if not shift_ns:
        return time.monotonic_ns
    return lambda: time.monotonic_ns() + shift_ns


class _FnClock(Clock):
    def __init__(self, fn: Callable[[], int]):
        self._fn = fn

    def now_ns(self) -> int:
        return self._fn()


@dataclass(frozen=True)
class RoundTrip:
    """One query: local stamps at send and receipt, the server's stamp in between."""

    t_send_ns: int
    t_server_ns: int
    t_recv_ns: int

    @property
    def rtt_ns(self) -> int:
        return self.t_recv_ns - self.t_send_ns

    @property
    def offset_ns(self) -> int:
        return self.t_server_ns - (self.t_send_ns + self.t_recv_ns) // 2


def estimate_offset(samples: Iterable[RoundTrip]) -> tuple[int, int]:
    """``(offset_ns, uncertainty_ns)`` from the minimum-RTT round trip (server = local + offset): the true
    offset is within ±RTT/2 of it whatever the asymmetry of the legs. ValueError without a valid sample
    (none, or only ones whose receipt precedes their send)."""
    best = None
    for s in samples:
        if s.rtt_ns >= 0 and (best is None or s.rtt_ns < best.rtt_ns):
            best = s
    if best is None:
        raise ValueError("no valid round trip")
    return best.offset_ns, (best.rtt_ns + 1) // 2


class TimeBase:
    """The offset of the robot PC's clock to this host's (``robot_ns = local_ns + offset_ns``), measured over
    the bus (:meth:`refresh`, :meth:`start`) or known to be 0 (:meth:`same_clock`)."""

    def __init__(self, local_ns: Callable[[], int] = time.monotonic_ns, *, burst: int = 16, spacing_s: float = 0.01,
                 timeout_s: float = 0.5, jump_tolerance_ns: int = 2_000_000, drift_tolerance_ppm: float = 200.0,
                 max_uncertainty_ns: int = 2_500_000):
        if burst < 1:
            raise ValueError(f"burst: expected at least 1 query, got {burst}")
        self._local_ns = local_ns
        self.burst, self.spacing_s, self.timeout_s = int(burst), float(spacing_s), float(timeout_s)
        self.jump_tolerance_ns, self.drift_tolerance_ppm = int(jump_tolerance_ns), float(drift_tolerance_ppm)
        self.max_uncertainty_ns = int(max_uncertainty_ns)
        self.measured = True
        # (offset, uncertainty, local time of the measurement): one tuple, replaced whole (threads read it)
        self._state: tuple[int, int, int] | None = None
        self.refreshes = self.failures = self.too_uncertain = self.jumps = self.drifts = 0
        self.max_jump_ns = 0
        self.drift_ppm: float | None = None
        self.last_error = ""
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    @classmethod
    def same_clock(cls, local_ns: Callable[[], int] = time.monotonic_ns) -> "TimeBase":
        """One clock on both sides (the estimation process on the robot PC): offset 0, exactly."""
        tb = cls(local_ns)
        tb.measured = False
        tb._state = (0, 0, local_ns())
        return tb

    # --- reading it -----------------------------------------------------------------------------------------
    @property
    def known(self) -> bool:
        return self._state is not None

    @property
    def offset_ns(self) -> int | None:
        s = self._state
        return None if s is None else s[0]

    @property
    def uncertainty_ns(self) -> int | None:
        s = self._state
        return None if s is None else s[1]

    def to_robot_ns(self, local_ns: int) -> int:
        """A stamp of this host's clock in robot time; LookupError while the offset is not known."""
        s = self._state
        if s is None:
            raise LookupError("the offset to the robot PC's clock is not known yet")
        return int(local_ns) + s[0]

    def robot_now_ns(self) -> int:
        """The robot PC's clock now, as this host knows it (the local clock while the offset is unknown)."""
        s = self._state
        return self._local_ns() + (s[0] if s is not None else 0)

    def local_now_ns(self) -> int:
        """This host's clock (the one local stamps are in)."""
        return self._local_ns()

    def robot_clock(self) -> Clock:
        """:meth:`robot_now_ns` as a :class:`~pbvic.interfaces.Clock` (for a driver that judges ages)."""
        return _FnClock(self.robot_now_ns)

    # --- measuring it -----------------------------------------------------------------------------------------
    def update(self, samples: Iterable[RoundTrip]) -> bool:
        """Adopt the offset of a burst (False: no valid sample, or too uncertain), checking it against the
        last one for a jump or a drift."""
        try:
            off, unc = estimate_offset(samples)
        except ValueError as exc:
            self.failures += 1
            self.last_error = str(exc)
            return False
        if unc > self.max_uncertainty_ns:
            self.too_uncertain += 1
            self.last_error = f"best round trip {2 * unc * 1e-6:.2f} ms: offset too uncertain"
            if self._state is None and self.too_uncertain in (1, 10, 100):  # why no estimate goes out yet
                log.warning("no offset to the robot PC's clock yet: %s (limit ±%.2f ms)", self.last_error,
                            self.max_uncertainty_ns * 1e-6)
            return False
        now = self._local_ns()
        old = self._state
        if old is not None:
            delta = off - old[0]
            excess = abs(delta) - old[1] - unc
            dt_s = (now - old[2]) * 1e-9
            if excess > self.jump_tolerance_ns:
                self.jumps += 1
                self.max_jump_ns = max(self.max_jump_ns, abs(delta))
                log.warning("the robot PC's clock offset jumped by %+.3f ms (uncertainty ±%.3f ms)",
                            delta * 1e-6, (old[1] + unc) * 1e-6)
            elif dt_s > 0:
                self.drift_ppm = delta / dt_s * 1e-3
                if excess > 0 and excess / dt_s * 1e-3 > self.drift_tolerance_ppm:
                    self.drifts += 1
                    log.warning("the robot PC's clock drifts %.0f ppm against this host's (tolerance %g ppm)",
                                self.drift_ppm, self.drift_tolerance_ppm)
        else:
            log.info("offset to the robot PC's clock: %+.6f s ± %.3f ms", off * 1e-9, unc * 1e-6)
        self._state = (off, unc, now)
        self.refreshes += 1
        return True

    def refresh(self, bus) -> bool:
        """One burst of round trips over ``bus`` to :func:`serve_clock`; False if none was answered (or the
        offset was not adopted)."""
        from pbvic.wire.bus import BusError

        samples = []
        for i in range(self.burst):
            if i and self.spacing_s > 0:
                time.sleep(self.spacing_s)
            t0 = self._local_ns()
            try:
                reply = bus.query(CLOCK_KEY, b"", timeout_s=self.timeout_s)
            except BusError as exc:
                self.last_error = str(exc)
                break  # not answered: the next refresh tries again
            t1 = self._local_ns()
            try:
                samples.append(RoundTrip(t0, decode_clock_reply(reply), t1))
            except ValueError as exc:
                self.last_error = str(exc)
        if not samples:
            self.failures += 1
            return False
        return self.update(samples)

    def start(self, bus, period_s: float = 2.0, retry_s: float = 0.2) -> None:
        """Refresh now and every ``period_s`` in a daemon thread (every ``retry_s`` until the first offset);
        nothing for a :meth:`same_clock` time base."""
        if not self.measured or self._thread is not None:
            return

        def loop():
            while not self._stop.is_set():
                try:
                    self.refresh(bus)
                except Exception as exc:  # noqa: BLE001 - a closed bus at shutdown: the thread ends
                    self.last_error = f"{type(exc).__name__}: {exc}"
                self._stop.wait(period_s if self.known else retry_s)

        self._thread = threading.Thread(target=loop, name="timebase", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def report(self) -> dict:
        s = self._state
        return {"measured": self.measured, "known": s is not None,
                "offset_s": None if s is None else s[0] * 1e-9,
                "uncertainty_ms": None if s is None else s[1] * 1e-6,
                "refreshes": self.refreshes, "failures": self.failures, "too_uncertain": self.too_uncertain,
                "jumps": self.jumps, "max_jump_ms": self.max_jump_ns * 1e-6, "drifts": self.drifts,
                "drift_ppm": self.drift_ppm, "last_error": self.last_error}


class FrameTimes:
    """How the estimation process puts its camera's frames in robot time: a camera stamping ``"robot"``
    time is taken as it is, one stamping ``"local"`` time goes through the :class:`TimeBase`;
    ``restamp_ns`` (simulation aid) is added to every frame's stamp first."""

    def __init__(self, timebase: TimeBase, stamps: str = "robot", restamp_ns: int = 0):
        if stamps not in ("robot", "local"):
            raise ValueError(f"stamps: expected 'robot' or 'local', got {stamps!r}")
        self.timebase, self.stamps, self.restamp_ns = timebase, stamps, int(restamp_ns)
        #: frames that came while the offset was not known (no estimate from them)
        self.frames_without_time_base = 0

    @property
    def camera_clock(self) -> Clock:
        """The clock the camera's driver stamps and judges ages by: the clock of the stamps it sees. A restamped
        simulated camera's node is the simulated cell, on this machine: its stamps are this machine's clock
        without the simulated shift, whatever the time base says (also when it is switched off)."""
        if self.restamp_ns:
            local, shift = self.timebase.local_now_ns, self.restamp_ns
            return _FnClock(lambda: local() - shift)
        if self.stamps == "local":
            return _FnClock(self.timebase.local_now_ns)
        return self.timebase.robot_clock()

    def robot_now_ns(self) -> int:
        return self.timebase.robot_now_ns()

    def to_robot(self, frame):
        """``frame`` with its stamp in robot time, or ``None`` (counted) while the offset is not known."""
        if not self.timebase.known:
            self.frames_without_time_base += 1
            return None
        t = frame.t_ns + self.restamp_ns
        if self.stamps == "local":
            t = self.timebase.to_robot_ns(t)
        return frame if t == frame.t_ns else replace(frame, t_ns=t)

    def start(self, bus) -> None:
        self.timebase.start(bus)

    def stop(self) -> None:
        self.timebase.stop()

    def report(self) -> dict:
        return {**self.timebase.report(), "camera_stamps": self.stamps,
                "frames_without_time_base": self.frames_without_time_base}


def frame_times_for(dep, standalone: bool, environ=None) -> FrameTimes:
    """The estimation process's :class:`FrameTimes` for deployment ``dep``: measured over the bus when it
    runs apart from ``pbvic run`` (``standalone``: ``pbvic estimate``, another host), else one clock. The
    simulation aids (:data:`SHIFT_ENV`, :data:`NO_TIMEBASE_ENV`) apply to a standalone process only."""
    env = os.environ if environ is None else environ
    cam = dep.devices.camera
    stamps = getattr(cam, "stamps", "robot")
    shift = _shift_ns(env) if standalone else 0
    clock = shifted_clock(shift)
    measured = standalone and env.get(NO_TIMEBASE_ENV, "").strip() not in ("1", "true", "yes")
    tb = TimeBase(clock) if measured else TimeBase.same_clock(clock)
    # a simulation's Zenoh camera node is the simulated cell's, on the robot PC: declared "local", it stands
    # for a camera on this (shifted) host
    restamp = shift if (dep.simulation is not None and cam.kind == "zenoh" and stamps == "local") else 0
    return FrameTimes(tb, stamps, restamp)
