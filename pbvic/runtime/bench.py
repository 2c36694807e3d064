"""Benchmark of the scheduler: a 1 ms :class:`~pbvic.runtime.scheduler.PeriodicLoop` with a trivial step
against the naive loop ``while True: step(); time.sleep(period)``, in the same run, first with the calling
thread's scheduling, then (where permitted) in a ``SCHED_FIFO`` thread.

Both report lateness percentiles [µs] and ``missed_pct``, the share of the deadlines of the grid
``t0 + k·T`` (over the loop's duration) at which no cycle started. The periodic loop's lateness is against its
deadline; the naive loop has none, so its lateness is against what ``sleep(period)`` means, one period after
the previous start (the sleep's overshoot plus the step), and ``drift_ms`` says how far behind the grid it
ended.
"""

from __future__ import annotations

import os
import threading
import time

from pbvic.runtime.realtime import RealtimeSettings, apply_realtime
from pbvic.runtime.scheduler import LoopStats, PeriodicLoop

__all__ = ["bench_loop_lateness"]

FIFO_PRIORITY = 50  # ros2_control's default


def _figures(stats: LoopStats, slots: int) -> dict:
    s = stats.snapshot()
    lat = s["lateness_us"]
    return {"p50": lat["p50"], "p99": lat["p99"], "p999": lat["p999"], "max": lat["max"],
            "missed_pct": 100.0 * (slots - s["cycles"]) / slots, "late_pct": s["late_pct"], "cycles": s["cycles"]}


def _periodic(cycles: int, period_s: float, spin_us: float) -> dict:
    loop = PeriodicLoop(period_s, spin_us=spin_us)
    loop.run(lambda k, t: None, max_cycles=cycles)
    return _figures(loop.stats, loop.stats.cycles + loop.stats.skipped)


def _naive(cycles: int, period_s: float) -> dict:
    stats = LoopStats(period_s)
    period_ns, record, now_ns, sleep = stats.period_ns, stats.record, time.monotonic_ns, time.sleep
    t0 = intended = start = now_ns()
    for _ in range(cycles):
        start = now_ns()
        end = now_ns()  # the trivial step
        record(start - intended, end - start)
        intended = start + period_ns
        sleep(period_s)
    slots = (start - t0) // period_ns + 1
    out = _figures(stats, slots)
    out["drift_ms"] = (start - t0 - (cycles - 1) * period_ns) / 1e6
    return out


def _in_fifo_thread(cycles: int, period_s: float, spin_us: float) -> dict:
    """Both loops in a new thread at ``SCHED_FIFO`` (the rest of the process keeps its scheduling)."""
    out: dict = {}

    def body():
        got = apply_realtime(RealtimeSettings(priority=FIFO_PRIORITY), thread="bench-fifo")["priority"]
        if got != "ok":
            out["refused"] = got
            return
        out["scheduler"] = _periodic(cycles, period_s, spin_us)
        out["naive"] = _naive(cycles, period_s)

    th = threading.Thread(target=body, name="bench-fifo")
    th.start()
    th.join()
    return out


def bench_loop_lateness(cycles: int = 5000, period_s: float = 0.001, spin_us: float = 150.0) -> dict:
    policy = {os.SCHED_OTHER: "SCHED_OTHER", os.SCHED_FIFO: "SCHED_FIFO", os.SCHED_RR: "SCHED_RR"}.get(
        os.sched_getscheduler(0), str(os.sched_getscheduler(0)))
    return {
        "loop_lateness_us": _periodic(cycles, period_s, spin_us),
        "loop_lateness_naive_us": _naive(cycles, period_s),
        "loop_lateness_fifo_us": _in_fifo_thread(cycles, period_s, spin_us),
        "loop_lateness_info": {"period_ms": period_s * 1e3, "cycles": cycles, "spin_us": spin_us,
                               "policy": policy, "fifo_priority": FIFO_PRIORITY},
    }
