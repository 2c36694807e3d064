"""Benchmark of the scheduler: a 1 ms :class:`~pbvic.runtime.processes.scheduler.PeriodicLoop` with a trivial step
against the naive loop ``while True: step(); time.sleep(period)``, taking turns by 500 cycles in the same
run, first with the calling thread's scheduling, then (where permitted) in a ``SCHED_FIFO`` thread.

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

from pbvic.runtime.processes.realtime import RealtimeSettings, apply_realtime
from pbvic.runtime.processes.scheduler import LoopStats, PeriodicLoop

__all__ = ["bench_loop_lateness"]

FIFO_PRIORITY = 50  # ros2_control's default
CHUNK = 500  # the two loops take turns by this many cycles, so that both see the same load on a shared machine


def _figures(stats: LoopStats, slots: int) -> dict:
    s = stats.snapshot()
    lat = s["lateness_us"]
    return {"p50": lat["p50"], "p99": lat["p99"], "p999": lat["p999"], "max": lat["max"],
            "missed_pct": 100.0 * (slots - s["cycles"]) / slots, "late_pct": s["late_pct"], "cycles": s["cycles"]}


class _Naive:
    """``while True: step(); time.sleep(period)``, run ``cycles`` at a time; lateness against one period
    after the previous start."""

    def __init__(self, period_s: float):
        self.period_s, self.stats = period_s, LoopStats(period_s)
        self.slots = 0
        self.drift_ns = 0

    def run(self, cycles: int) -> None:
        period_ns, record, now_ns, sleep = self.stats.period_ns, self.stats.record, time.monotonic_ns, time.sleep
        t0 = intended = start = now_ns()
        for _ in range(cycles):
            start = now_ns()
            end = now_ns()  # the trivial step
            record(start - intended, end - start)
            intended = start + period_ns
            sleep(self.period_s)
        self.slots += (start - t0) // period_ns + 1
        self.drift_ns += start - t0 - (cycles - 1) * period_ns

    def figures(self) -> dict:
        return {**_figures(self.stats, self.slots), "drift_ms": self.drift_ns / 1e6}


def _both(cycles: int, period_s: float, spin_us: float) -> tuple[dict, dict]:
    """The periodic loop and the naive loop, taking turns, in the calling thread."""
    loop, naive = PeriodicLoop(period_s, spin_us=spin_us), _Naive(period_s)
    left = cycles
    while left > 0:
        n = min(CHUNK, left)
        loop.run(lambda k, t: None, max_cycles=n)
        naive.run(n)
        left -= n
    return _figures(loop.stats, loop.stats.cycles + loop.stats.skipped), naive.figures()


def _in_fifo_thread(cycles: int, period_s: float, spin_us: float) -> dict:
    """:func:`_both` in a new thread at ``SCHED_FIFO`` (the rest of the process keeps its scheduling)."""
    out: dict = {}

    def body():
        got = apply_realtime(RealtimeSettings(priority=FIFO_PRIORITY), thread="bench-fifo")["priority"]
        if got != "ok":
            out["refused"] = got
            return
        out["scheduler"], out["naive"] = _both(cycles, period_s, spin_us)

    th = threading.Thread(target=body, name="bench-fifo")
    th.start()
    th.join()
    return out


def bench_loop_lateness(cycles: int = 5000, period_s: float = 0.001, spin_us: float = 150.0) -> dict:
    policy = {os.SCHED_OTHER: "SCHED_OTHER", os.SCHED_FIFO: "SCHED_FIFO", os.SCHED_RR: "SCHED_RR"}.get(
        os.sched_getscheduler(0), str(os.sched_getscheduler(0)))
    scheduler, naive = _both(cycles, period_s, spin_us)
    return {
        "loop_lateness_us": scheduler,
        "loop_lateness_naive_us": naive,
        "loop_lateness_fifo_us": _in_fifo_thread(cycles, period_s, spin_us),
        "loop_lateness_info": {"period_ms": period_s * 1e3, "cycles": cycles, "spin_us": spin_us,
                               "policy": policy, "fifo_priority": FIFO_PRIORITY},
    }
