"""Periodic loops for the real-time tasks, and their timing statistics.

* :class:`PeriodicLoop`: deadlines on the absolute grid ``t0 + k·T`` (never ``sleep(T)``: no drift); sleep
  with :class:`~pbvic.runtime.processes.realtime.AbsoluteSleeper` until ``spin_us`` before the deadline, then spin on
  ``time.monotonic_ns()``. Overrun policy (as ros2_control): when a step ends after one or more following
  deadlines, those cycles are skipped and counted, and the loop goes on at the next deadline of the grid; no
  catch-up burst.
* :class:`DevicePacedLoop`: the device is the clock (a controller-clocked arm's ``wait_state`` returns each
  new state); lateness is the age of the device's sample when the step starts, a missed cycle a gap in the
  device's sequence numbers.
* :class:`LoopStats`: per cycle O(1) and no container allocated: lateness and compute time go into
  preallocated histograms (exact to 1 µs below 2048 µs, 0.1 % above, up to 71 min, then an overflow bin) and
  exact maxima. :meth:`LoopStats.take_window` gives the figures of the cycles since the last window (what a
  process publishes once a second) and keeps them in the run's totals (:meth:`LoopStats.snapshot`).

Loops and their statistics belong to one thread; read a loop's statistics from elsewhere only once it ended.
"""

from __future__ import annotations

import math
import time
from array import array
from typing import Callable

import numpy as np

from pbvic.runtime.processes.realtime import AbsoluteSleeper

__all__ = ["LoopStats", "PeriodicLoop", "DevicePacedLoop", "Every"]

# Histogram of integer microseconds v >= 0, HdrHistogram's layout with 1024 sub-buckets: bin (s << 10) + (v >> s)
# with s = max(0, bit_length(v) - 11), i.e. 1 µs wide below 2048 µs, then 2**s µs wide (0.1 % of the value).
_SUB_BITS = 10
_EXACT = 2 << _SUB_BITS  # 2048: values below are their own bin
_MAX_SHIFT = 21  # bins up to 2048 << 21 µs (71 min)
_OVERFLOW = (_MAX_SHIFT << _SUB_BITS) + _EXACT  # the first index past them
_NBINS = _OVERFLOW + 1
_NO_MAX = -(1 << 62)
# percentiles as integer ratios: rank = ceil(n * num / den), exact for any n
_PERMILLE = {"p50": 500, "p99": 990, "p999": 999}


def _bin(v: int) -> int:
    """Bin of ``v`` µs (``v >= _EXACT``)."""
    s = v.bit_length() - (_SUB_BITS + 1)
    i = (s << _SUB_BITS) + (v >> s)
    return i if i < _OVERFLOW else _OVERFLOW


def _bin_floor_us(i: int) -> int:
    """Smallest value of bin ``i``."""
    if i < _EXACT:
        return i
    s = (i >> _SUB_BITS) - 1
    return (i - (s << _SUB_BITS)) << s


def _bin_of_ns(t_ns: int) -> int:
    v = max(0, t_ns // 1000)
    return v if v < _EXACT else _bin(v)


def _percentiles(hist: np.ndarray, n: int, max_ns: int, which) -> dict:
    """Nearest-rank percentiles [µs] of ``n`` samples in ``hist``: the smallest value with at least that share
    of the samples at or below it (floor of its bin). A rank in the overflow bin reports the exact max."""
    cum = np.cumsum(hist[: _bin_of_ns(max_ns) + 1])  # no sample lies above the max's bin
    out = {}
    for name in which:
        rank = max(1, -(-n * _PERMILLE[name] // 1000))
        i = int(np.searchsorted(cum, rank))
        out[name] = max_ns / 1e3 if i >= _OVERFLOW else float(_bin_floor_us(i))
    return out


class LoopStats:
    """Timing of one loop: lateness (start − deadline) and compute time (the step's duration) per cycle,
    cycles ``missed`` (deadlines that passed before the task could run: the overrun), ``skipped`` (dropped
    by the overrun policy) and ``late`` (started more than one period after the deadline)."""

    def __init__(self, period_s: float):
        if isinstance(period_s, bool) or not isinstance(period_s, (int, float)) or not 0 < period_s < math.inf:
            raise ValueError(f"period_s: expected a positive number of seconds, got {period_s!r}")
        self.period_ns = int(round(period_s * 1e9))
        self._lat = array("q", bytes(8 * _NBINS))  # the current window (scalar increments: fast)
        self._cmp = array("q", bytes(8 * _NBINS))
        self._lat_np = np.frombuffer(self._lat, dtype=np.int64)  # views of the same memory, for the snapshots
        self._cmp_np = np.frombuffer(self._cmp, dtype=np.int64)
        self._run_lat = np.zeros(_NBINS, dtype=np.int64)  # the run's totals of the windows taken
        self._run_cmp = np.zeros(_NBINS, dtype=np.int64)
        self._n = 0
        self.phase = ""  # the run's phase the current window counts in ("": none, see set_phase)
        self.reset()
        _percentiles(self._run_lat, 1, 0, ("p50",))  # numpy's first call is slow: not in the loop's first window

    def reset(self) -> None:
        """Forget everything (window and run)."""
        self._clear_window()
        self._run_lat[:] = 0
        self._run_cmp[:] = 0
        self._run = [0, 0, 0, 0, _NO_MAX, _NO_MAX]  # cycles, late, missed, skipped, max lateness, max compute
        self._phases = {}  # phase -> [lateness histogram, compute histogram, counters as _run]

    def _clear_window(self) -> None:
        if self._n:  # no sample lies above each maximum's bin: clear only those
            self._lat_np[: _bin_of_ns(self._lat_max) + 1] = 0
            self._cmp_np[: _bin_of_ns(self._cmp_max) + 1] = 0
        self._n = self._late = self._missed = self._skipped = 0
        self._lat_max = self._cmp_max = _NO_MAX

    # --- per cycle ----------------------------------------------------------------------------------------
    def record(self, lateness_ns: int, compute_ns: int) -> None:
        """One cycle that ran: started ``lateness_ns`` after its deadline, its step took ``compute_ns``."""
        self._n += 1
        if lateness_ns > self.period_ns:
            self._late += 1
        if lateness_ns > self._lat_max:
            self._lat_max = lateness_ns
        if compute_ns > self._cmp_max:
            self._cmp_max = compute_ns
        v = lateness_ns // 1000
        self._lat[(v if v > 0 else 0) if v < _EXACT else _bin(v)] += 1
        v = compute_ns // 1000
        self._cmp[(v if v > 0 else 0) if v < _EXACT else _bin(v)] += 1

    def add_missed(self, n: int) -> None:
        self._missed += n

    def add_skipped(self, n: int) -> None:
        self._skipped += n

    # --- counters (run so far, current window included) ----------------------------------------------------
    @property
    def cycles(self) -> int:
        return self._run[0] + self._n

    @property
    def late(self) -> int:
        return self._run[1] + self._late

    @property
    def missed(self) -> int:
        return self._run[2] + self._missed

    @property
    def skipped(self) -> int:
        return self._run[3] + self._skipped

    # --- reports (outside the timed section) ---------------------------------------------------------------
    def take_window(self) -> dict:
        """:meth:`snapshot` of the cycles since the last window (or reset, or phase change); they stay in the run's
        totals and in their phase's."""
        snap = self._snap(self._lat_np, self._cmp_np, self._n, self._late, self._missed, self._skipped,
                          self._lat_max, self._cmp_max)
        self._fold()
        return snap

    def set_phase(self, name: str) -> None:
        """From now on the cycles count in phase ``name`` as well as in the run (:meth:`snapshot`'s ``phases``:
        e.g. before the arm's activation, the task, after its stop). The current window closes: its cycles
        stay in the run's totals and in the phase they ran in (outside the timed section: a few µs)."""
        if name != self.phase:
            self._fold()
            self.phase = name

    def _fold(self) -> None:
        """The current window into the run's totals and its phase's, then a new window."""
        hl, hc = _bin_of_ns(self._lat_max) + 1, _bin_of_ns(self._cmp_max) + 1
        if self._n:
            self._run_lat[:hl] += self._lat_np[:hl]
            self._run_cmp[:hc] += self._cmp_np[:hc]
        if self.phase and (self._n or self._missed or self._skipped):
            ph = self._phases.get(self.phase)
            if ph is None:
                ph = self._phases[self.phase] = [np.zeros(_NBINS, dtype=np.int64), np.zeros(_NBINS, dtype=np.int64),
                                                 [0, 0, 0, 0, _NO_MAX, _NO_MAX]]
            if self._n:
                ph[0][:hl] += self._lat_np[:hl]
                ph[1][:hc] += self._cmp_np[:hc]
            ph[2] = self._add(ph[2])
        self._run = self._add(self._run)
        self._clear_window()

    def _add(self, r: list) -> list:
        """Counters ``r`` (as ``_run``) plus the current window's."""
        return [r[0] + self._n, r[1] + self._late, r[2] + self._missed, r[3] + self._skipped,
                max(r[4], self._lat_max), max(r[5], self._cmp_max)]

    def snapshot(self) -> dict:
        """The whole run: ``{"cycles", "period_us", "lateness_us": {p50, p99, p999, max}, "late_pct",
        "missed", "skipped", "compute_us": {p50, p99}}``; percentiles in µs, ``None`` before any cycle; with
        ``"phases"``: the same figures per phase (:meth:`set_phase`) once a phase was set."""
        r = self._run
        out = self._snap(self._run_lat + self._lat_np, self._run_cmp + self._cmp_np, self.cycles, self.late,
                         self.missed, self.skipped, max(r[4], self._lat_max), max(r[5], self._cmp_max))
        if self._phases or self.phase:
            phases = {}
            for name in list(self._phases) + ([self.phase] if self.phase not in self._phases and self.phase else []):
                lat, cmp, c = self._phases.get(name, (0, 0, [0, 0, 0, 0, _NO_MAX, _NO_MAX]))
                if name == self.phase:  # with the current window
                    lat, cmp, c = lat + self._lat_np, cmp + self._cmp_np, self._add(c)
                phases[name] = self._snap(lat, cmp, c[0], c[1], c[2], c[3], c[4], c[5])
            out["phases"] = phases
        return out

    def _snap(self, lat, cmp, n, late, missed, skipped, lat_max, cmp_max) -> dict:
        if n:
            lateness = {**_percentiles(lat, n, lat_max, ("p50", "p99", "p999")), "max": lat_max / 1e3}
            compute = _percentiles(cmp, n, cmp_max, ("p50", "p99"))
            late_pct = 100.0 * late / n
        else:
            lateness = dict.fromkeys(("p50", "p99", "p999", "max"))
            compute = dict.fromkeys(("p50", "p99"))
            late_pct = None
        return {"cycles": n, "period_us": self.period_ns / 1e3, "lateness_us": lateness, "late_pct": late_pct,
                "missed": missed, "skipped": skipped, "compute_us": compute}


class Every:
    """``due(t_ns)`` is true once per ``period_s`` on the grid started by the first call (which is false);
    after a gap longer than a period it is true once, not once per period missed."""

    __slots__ = ("period_ns", "_next")

    def __init__(self, period_s: float):
        if isinstance(period_s, bool) or not isinstance(period_s, (int, float)) or not 0 < period_s < math.inf:
            raise ValueError(f"period_s: expected a positive number of seconds, got {period_s!r}")
        self.period_ns = int(round(period_s * 1e9))
        self._next = None

    def due(self, t_ns: int) -> bool:
        if self._next is None:
            self._next = t_ns + self.period_ns
            return False
        if t_ns < self._next:
            return False
        self._next += self.period_ns
        if self._next <= t_ns:
            self._next = t_ns + self.period_ns
        return True


def _stop_test(stop) -> Callable[[], bool]:
    if stop is None:
        return lambda: False
    is_set = getattr(stop, "is_set", None)
    if is_set is not None:
        return is_set
    if callable(stop):
        return stop
    raise TypeError(f"stop: expected a threading.Event, a callable or None, got {stop!r}")


def _check_max_cycles(max_cycles):
    if max_cycles is not None and (isinstance(max_cycles, bool) or not isinstance(max_cycles, int) or max_cycles < 1):
        raise ValueError(f"max_cycles: expected a positive integer or None, got {max_cycles!r}")
    return max_cycles or 0


class PeriodicLoop:
    """Runs ``step(k, t_deadline_ns)`` at ``t0 + k·period_s``, sleeping then spinning the last ``spin_us``.

    Cycle ``k`` starts at or after its deadline, never before. A step that ends after the next deadline makes
    the loop skip every deadline that has passed (``stats.missed`` and ``stats.skipped`` count them, so ``k``
    jumps) and wait for the next one on the grid. ``clock_ns`` and ``sleep_until(t_ns)`` (an absolute sleep on
    that clock) replace the monotonic clock, e.g. by simulated time.
    """

    def __init__(self, period_s: float, spin_us: float = 150.0, stats: LoopStats | None = None,
                 clock_ns: Callable[[], int] = time.monotonic_ns, sleep_until: Callable[[int], None] | None = None):
        self.stats = LoopStats(period_s) if stats is None else stats
        self.period_ns = self.stats.period_ns
        if abs(self.period_ns - period_s * 1e9) > 0.5:
            raise ValueError(f"stats: its period ({self.period_ns} ns) is not period_s ({period_s!r} s)")
        if isinstance(spin_us, bool) or not isinstance(spin_us, (int, float)) or not 0 <= spin_us < math.inf:
            raise ValueError(f"spin_us: expected a number of microseconds >= 0, got {spin_us!r}")
        self.spin_ns = int(round(spin_us * 1e3))
        # another clock (simulated time, tests) comes with the sleep that waits on it
        self.clock_ns = clock_ns
        self.sleep_until = AbsoluteSleeper() if sleep_until is None else sleep_until

    def run(self, step: Callable[[int, int], bool | None], stop=None, max_cycles: int | None = None,
            t0_ns: int | None = None, on_window: Callable[[dict], None] | None = None,
            window_s: float = 1.0) -> LoopStats:
        """Run until ``stop`` (a ``threading.Event`` or a callable, tested before each cycle), ``step``
        returns ``False`` or ``max_cycles`` cycles ran. ``t0_ns``: the first deadline (default: now).
        ``on_window(stats.take_window())`` is called every ``window_s`` between cycles, outside the timed
        section (its duration counts as the next cycle's lateness, and as skipped cycles if it overruns).
        Exceptions of ``step`` propagate. Returns :attr:`stats`."""
        should_stop = _stop_test(stop)
        limit = _check_max_cycles(max_cycles)
        stats, record, sleep = self.stats, self.stats.record, self.sleep_until
        period, spin = self.period_ns, self.spin_ns
        now_ns = self.clock_ns
        window = Every(window_s) if on_window is not None else None
        t0 = now_ns() if t0_ns is None else int(t0_ns)
        if window is not None:
            window.due(now_ns())
        k = ran = 0
        while True:
            deadline = t0 + k * period
            if deadline - spin > now_ns():
                sleep(deadline - spin)
            start = now_ns()
            while start < deadline:
                start = now_ns()
            if should_stop():
                break
            result = step(k, deadline)
            end = now_ns()
            record(start - deadline, end - start)
            ran += 1
            if result is False or ran == limit:
                break
            if window is not None and window.due(end):
                on_window(stats.take_window())
                end = now_ns()
            k += 1
            late_by = end - (t0 + k * period)
            if late_by >= 0:  # the next deadline (and maybe more) passed during this cycle: skip them
                n = late_by // period + 1
                stats.add_missed(n)
                stats.add_skipped(n)
                k += n
        return stats


class DevicePacedLoop:
    """Runs ``step(k, state)`` for each new state the device delivers: pulled by :meth:`run`, ``wait(timeout_s)``
    blocking until there is one (a controller-clocked arm's ``wait_state``: C4G Open, KUKA RSI), or pushed by
    the device's own thread through :meth:`on_state` (the reply computed in the thread that received the state).

    ``state`` has ``t_ns`` (the device sample's monotonic stamp, negative while there is none) and ``seq``
    (the device's sequence number, one per device cycle). A state is new when its stamp changed; lateness
    is ``start − state.t_ns``; a sequence gap of ``d`` counts ``d − 1`` missed cycles (states the loop never
    saw, lost on the wire or superseded while a step ran); ``seq_delta(seq, last)`` is the device's signed
    distance (its wrap rule; default plain subtraction). A sequence that goes back (the device restarted its
    stream) is counted in :attr:`restarts`, not as missed cycles; a wait that gives no new state is counted in
    :attr:`timeouts`.

    A state pushed through :meth:`on_state` that waited longer than ``skip_after_s`` (default one period)
    before its turn is not stepped (``stats.skipped``): a newer one is already queued behind it, and the
    device answers it at once with the held command. After a stall (or while a step costs more than a
    period) the loop so catches up on the newest state in one pass, instead of staying one backlog behind
    for good and acting on states that only grow older (an ``arm_stale`` trip at 50 ms).
    """

    def __init__(self, wait: Callable[[float], object] | None, period_s: float, stats: LoopStats | None = None,
                 timeout_s: float = 0.1, seq_delta: Callable[[int, int], int] | None = None,
                 clock_ns: Callable[[], int] = time.monotonic_ns, skip_after_s: float | None = None):
        if wait is not None and not callable(wait):
            raise TypeError(f"wait: expected a callable wait(timeout_s) -> state or None (on_state only), got {wait!r}")
        self.wait = wait
        self.stats = LoopStats(period_s) if stats is None else stats
        if abs(self.stats.period_ns - period_s * 1e9) > 0.5:
            raise ValueError(f"stats: its period ({self.stats.period_ns} ns) is not period_s ({period_s!r} s)")
        if isinstance(timeout_s, bool) or not isinstance(timeout_s, (int, float)) or not 0 < timeout_s < math.inf:
            raise ValueError(f"timeout_s: expected a positive number of seconds, got {timeout_s!r}")
        self.timeout_s = float(timeout_s)
        self.seq_delta = seq_delta or (lambda seq, last: seq - last)
        self.clock_ns = clock_ns  # the clock of the device's stamps
        skip = period_s if skip_after_s is None else skip_after_s
        if isinstance(skip, bool) or not isinstance(skip, (int, float)) or not 0 < skip < math.inf:
            raise ValueError(f"skip_after_s: expected a positive number of seconds, got {skip_after_s!r}")
        self.skip_after_ns = int(skip * 1e9)
        self.k = 0  # steps run
        self.timeouts = 0
        self.restarts = 0
        self._last_t = self._last_seq = None

    @classmethod
    def for_arm(cls, arm, stats: LoopStats | None = None, timeout_s: float = 0.1) -> "DevicePacedLoop":
        """The loop of an active controller-clocked arm driver: its ``wait_state``, ``period_s`` (known after
        the handshake) and sequence rule (``delta``)."""
        return cls(arm.wait_state, arm.period_s, stats=stats, timeout_s=timeout_s,
                   seq_delta=getattr(arm, "delta", None))

    def _accept(self, state) -> bool:
        """Whether ``state`` is new; counts the sequence gap from the last new one."""
        t = state.t_ns if state is not None else -1
        if t < 0:
            self._last_seq = None  # no stream: the next one starts afresh
            return False
        if t == self._last_t:
            return False
        last = self._last_seq
        if last is not None:
            d = self.seq_delta(state.seq, last)
            if d > 1:
                self.stats.add_missed(d - 1)
            elif d <= 0:
                self.restarts += 1
        self._last_t, self._last_seq = t, state.seq
        return True

    def on_state(self, state, step: Callable[[int, object], bool | None]) -> bool | None:
        """One state handed over by the device's thread: ``step(k, state)`` if it is new and fresh (its
        result), else nothing (``None``; a stale one is counted skipped). Same accounting as :meth:`run`; do
        not mix the two on one loop at the same time."""
        start = self.clock_ns()
        if not self._accept(state):
            return None
        if start - state.t_ns > self.skip_after_ns:  # a backlog: the newer states are already queued
            self.stats.add_skipped(1)
            return None
        result = step(self.k, state)
        self.stats.record(start - state.t_ns, self.clock_ns() - start)
        self.k += 1
        return result

    def run(self, step: Callable[[int, object], bool | None], stop=None, max_cycles: int | None = None,
            on_timeout: Callable[[object], bool | None] | None = None,
            on_window: Callable[[dict], None] | None = None, window_s: float = 1.0) -> LoopStats:
        """Run until ``stop`` (tested after each wait), ``step`` or ``on_timeout(state)`` returns ``False``, or
        ``max_cycles`` steps ran. ``on_timeout`` is called when a wait gave no new state (the device is late
        or silent: the state it returned, with the driver's judged status). ``on_window`` as in
        :meth:`PeriodicLoop.run`, also while the device is silent. Exceptions propagate. Returns
        :attr:`stats`."""
        if self.wait is None:
            raise TypeError("run: this loop has no wait(timeout_s); feed it with on_state()")
        should_stop = _stop_test(stop)
        limit = _check_max_cycles(max_cycles)
        stats, record, wait, timeout, accept = self.stats, self.stats.record, self.wait, self.timeout_s, self._accept
        now_ns = self.clock_ns
        window = Every(window_s) if on_window is not None else None
        if window is not None:
            window.due(now_ns())
        ran = 0
        while not should_stop():
            state = wait(timeout)
            start = now_ns()
            if not accept(state):
                self.timeouts += 1
                if on_timeout is not None and on_timeout(state) is False:
                    break
            else:
                result = step(self.k, state)
                record(start - state.t_ns, now_ns() - start)
                self.k += 1
                ran += 1
                if result is False or ran == limit:
                    break
            if window is not None and window.due(now_ns()):
                on_window(stats.take_window())
        return stats
