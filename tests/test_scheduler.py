"""The scheduler and the real-time set-up: absolute deadlines, the overrun policy, exact loop statistics, the
device-paced loop (a fake device, then the C4G driver against its emulator), refusals reported, never raised.

Behaviour, not speed: the policy is checked exactly on a simulated clock, the real clock only for structure
(order of stamps, counts that follow from them), with bounds that hold on a loaded 2-core VM.
"""

import gc
import json
import logging
import math
import os
import resource
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from pbvic.runtime.processes.realtime import AbsoluteSleeper, RealtimeSettings, apply_realtime, sleep_until_ns
from pbvic.runtime.processes.scheduler import DevicePacedLoop, Every, LoopStats, PeriodicLoop

MS = 1_000_000


# ------------------------------------------------------------------------------------------ absolute sleep
def test_sleep_until_never_returns_before_its_deadline():
    rng = np.random.default_rng(0)
    sleeper = AbsoluteSleeper()
    for i in range(300):
        t = time.monotonic_ns() + int(rng.integers(0, 3 * MS))
        (sleeper if i % 2 else sleep_until_ns)(t)
        assert time.monotonic_ns() >= t
    # a deadline in the past (or before the clock's epoch) returns at once
    t = time.monotonic_ns()
    sleep_until_ns(t - 1_000 * MS)
    sleep_until_ns(-5)
    sleep_until_ns(0)
    assert time.monotonic_ns() - t < 500 * MS


def test_sleep_until_sleeps_the_same_deadline_again_after_a_signal():
    hits = []
    old = signal.signal(signal.SIGALRM, lambda *_: hits.append(time.monotonic_ns()))
    try:
        t0 = time.monotonic_ns()
        deadline = t0 + 200 * MS
        signal.setitimer(signal.ITIMER_REAL, 0.02, 0.03)  # several interruptions during the sleep
        sleep_until_ns(deadline)
        woke = time.monotonic_ns()
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
    assert woke >= deadline
    assert len([h for h in hits if h < deadline]) >= 2  # the handlers ran while it slept (EINTR, then again)


# ------------------------------------------------------------------------------------------ settings
@pytest.mark.parametrize("kw, key", [
    ({"priority": 100}, "priority"), ({"priority": -1}, "priority"), ({"priority": True}, "priority"),
    ({"priority": 1.5}, "priority"), ({"cpus": set()}, "cpus"), ({"cpus": {-1}}, "cpus"),
    ({"cpus": 3}, "cpus"), ({"cpus": {"0"}}, "cpus"), ({"lock_memory": 1}, "lock_memory"),
    ({"freeze_gc": "yes"}, "freeze_gc"), ({"switch_interval_s": 0.0}, "switch_interval_s"),
    ({"switch_interval_s": math.nan}, "switch_interval_s"), ({"switch_interval_s": -1e-3}, "switch_interval_s"),
])
def test_bad_settings_are_a_clear_error_naming_the_field(kw, key):
    with pytest.raises(ValueError, match=key):
        RealtimeSettings(**kw)


def test_settings_take_any_iterable_of_cpus():
    assert RealtimeSettings(cpus=[1, 0, 1]).cpus == frozenset({0, 1})
    assert RealtimeSettings().cpus is None


# ------------------------------------------------------------------------------------------ apply_realtime
def _in_child(fn) -> dict:
    """``fn()`` in a forked child (its set-up must not leak into pytest's process); its dict back."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # pragma: no cover - the child
        code = 0
        try:
            os.close(r)
            out = fn()
        except BaseException as exc:  # noqa: BLE001 - reported to the parent
            out, code = {"child error": repr(exc)}, 1
        os.write(w, json.dumps(out).encode())
        os.close(w)
        os._exit(code)
    os.close(w)
    with os.fdopen(r) as f:
        data = f.read()
    _, status = os.waitpid(pid, 0)
    out = json.loads(data)
    assert os.waitstatus_to_exitcode(status) == 0, out
    return out


def _as_nobody():
    """What an unprivileged user gets (a small memlock limit, no CAP_SYS_NICE), with the log lines."""
    resource.setrlimit(resource.RLIMIT_MEMLOCK, (64 << 10, 64 << 10))
    resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
    if os.geteuid() == 0:
        os.setgid(65534)
        os.setuid(65534)
    lines = []

    class Catch(logging.Handler):
        def emit(self, record):
            lines.append(record.getMessage())

    logging.getLogger("pbvic.runtime.processes.realtime").addHandler(Catch())
    got = apply_realtime(RealtimeSettings(priority=80, cpus={0}, lock_memory=True), thread="ctl")
    return {"got": got, "lines": lines, "policy": os.sched_getscheduler(0)}


def test_refusals_of_an_unprivileged_user_are_reported_by_errno_and_logged_never_raised():
    out = _in_child(_as_nobody)
    got = out["got"]
    assert got == {"priority": "refused: EPERM", "cpus": "ok", "lock_memory": "refused: ENOMEM",
                   "freeze_gc": "off", "switch_interval_s": "off"}
    assert out["policy"] == os.SCHED_OTHER
    assert len(out["lines"]) == 2  # one line per refusal, naming the task, the item and the errno
    assert all(line.startswith("ctl: ") for line in out["lines"])
    assert any("SCHED_FIFO priority 80 refused: EPERM" in line for line in out["lines"])
    assert any("mlockall" in line and "ENOMEM" in line for line in out["lines"])


def test_an_impossible_cpu_set_is_refused_by_the_kernel_and_logged(caplog):
    before = os.sched_getaffinity(0)
    with caplog.at_level(logging.WARNING, logger="pbvic.runtime.processes.realtime"):
        got = apply_realtime(RealtimeSettings(cpus={4095}), thread="est")
    assert got["cpus"] == "refused: EINVAL" and got["priority"] == "off"
    assert os.sched_getaffinity(0) == before
    assert [r.getMessage().split(" (")[0] for r in caplog.records] == ["est: CPU affinity [4095] refused: EINVAL"]


def test_nothing_asked_nothing_changed():
    def now():
        return os.sched_getscheduler(0), os.sched_getaffinity(0), gc.isenabled(), sys.getswitchinterval()

    before = now()
    assert set(apply_realtime(RealtimeSettings()).values()) == {"off"}
    assert now() == before


def _everything():
    got = apply_realtime(RealtimeSettings(priority=10, cpus={0}, lock_memory=True, freeze_gc=True,
                                          switch_interval_s=0.0005))
    return {"got": got, "policy": os.sched_getscheduler(0), "prio": os.sched_getparam(0).sched_priority,
            "cpus": sorted(os.sched_getaffinity(0)), "gc": gc.isenabled(), "frozen": gc.get_freeze_count(),
            "switch": sys.getswitchinterval()}


def test_what_is_permitted_is_applied_to_the_calling_thread_and_process():
    out = _in_child(_everything)
    got = out["got"]
    # the interpreter-wide items need no privilege
    assert got["freeze_gc"] == "ok" and not out["gc"] and out["frozen"] > 1000
    assert got["switch_interval_s"] == "ok" and out["switch"] == pytest.approx(0.0005)
    assert got["cpus"] == "ok" and out["cpus"] == [0]
    if os.geteuid() == 0:  # root here: FIFO and mlockall are granted
        assert got["priority"] == "ok" and out["policy"] == os.SCHED_FIFO and out["prio"] == 10
        assert got["lock_memory"] == "ok"
    else:
        assert got["priority"].startswith("refused: ") and out["policy"] == os.SCHED_OTHER


def test_priority_and_affinity_apply_to_the_thread_named_by_tid():
    release = threading.Event()
    policy, cpus = os.sched_getscheduler(0), os.sched_getaffinity(0)
    th = threading.Thread(target=release.wait, daemon=True)
    th.start()
    try:
        got = apply_realtime(RealtimeSettings(priority=5, cpus={0}), thread="netft-rx", tid=th.native_id)
        if os.geteuid() == 0:
            assert got["priority"] == "ok" and os.sched_getscheduler(th.native_id) == os.SCHED_FIFO
        else:
            assert got["priority"].startswith("refused: ")
        assert got["cpus"] == "ok" and os.sched_getaffinity(th.native_id) == {0}
        assert (os.sched_getscheduler(0), os.sched_getaffinity(0)) == (policy, cpus)  # the caller is untouched
    finally:
        release.set()
        th.join()


# ------------------------------------------------------------------------------------------ LoopStats
def _nearest_rank(values, permille):
    xs = sorted(values)
    return xs[max(1, -(-len(xs) * permille // 1000)) - 1]


def test_percentiles_are_exact_below_2ms_and_the_shape_is_the_issues():
    s = LoopStats(0.001)
    for v in range(1, 1001):  # 1..1000 µs, in a scrambled order, compute 3 µs each
        s.record(((v * 7919) % 1000 + 1) * 1000, 3_000)
    snap = s.snapshot()
    assert snap == {"cycles": 1000, "period_us": 1000.0,
                    "lateness_us": {"p50": 500.0, "p99": 990.0, "p999": 999.0, "max": 1000.0}, "late_pct": 0.0,
                    "missed": 0, "skipped": 0, "compute_us": {"p50": 3.0, "p99": 3.0}}
    json.dumps(snap, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(min_value=0, max_value=2047_999), min_size=1, max_size=400),
       st.lists(st.integers(min_value=0, max_value=3_000_000_000_000), min_size=1, max_size=50))
def test_percentiles_exact_on_synthetic_input_and_within_a_thousandth_above(small_ns, large_ns):
    s = LoopStats(0.001)
    for v in small_ns:
        s.record(v, v)
    snap = s.snapshot()
    us = [v // 1000 for v in small_ns]
    for name, pm in (("p50", 500), ("p99", 990), ("p999", 999)):
        assert snap["lateness_us"][name] == _nearest_rank(us, pm)
    assert snap["compute_us"] == {"p50": _nearest_rank(us, 500), "p99": _nearest_rank(us, 990)}
    assert snap["lateness_us"]["max"] == max(small_ns) / 1e3
    # large values: the bin's floor, at most 1/1024 below the true nearest-rank value, never above it
    s2 = LoopStats(0.001)
    for v in large_ns:
        s2.record(v, 0)
    lat = s2.snapshot()["lateness_us"]
    us = [v // 1000 for v in large_ns]
    for name, pm in (("p50", 500), ("p99", 990), ("p999", 999)):
        true = _nearest_rank(us, pm)
        assert true * (1 - 1 / 1024) - 1 <= lat[name] <= true
    assert lat["max"] == max(large_ns) / 1e3


def test_a_percentile_in_the_overflow_bin_reports_the_exact_max_and_negative_lateness_counts_as_zero():
    s = LoopStats(0.001)
    s.record(-5_000, 1_000)
    for _ in range(3):
        s.record(5 * 3600 * 10**9, 1_000)  # 5 h late: past the histogram's range (71 min)
    lat = s.snapshot()["lateness_us"]
    assert lat["max"] == 5 * 3600 * 1e6 and lat["p99"] == lat["max"] and lat["p50"] == lat["max"]
    s.reset()
    s.record(-5_000, 0)
    assert s.snapshot()["lateness_us"]["p50"] == 0.0


def test_late_is_strictly_more_than_one_period_and_counters_add_up():
    s = LoopStats(0.002)
    for lat in (0, 1_999_999, 2_000_000, 2_000_001, 7_000_000):
        s.record(lat, 10)
    s.add_missed(3)
    s.add_skipped(2)
    snap = s.snapshot()
    assert (s.cycles, s.late, s.missed, s.skipped) == (5, 2, 3, 2)
    assert snap["late_pct"] == pytest.approx(40.0) and snap["missed"] == 3 and snap["skipped"] == 2
    assert snap["period_us"] == 2000.0


def test_windows_report_their_own_cycles_and_the_run_keeps_all_of_them():
    s = LoopStats(0.001)
    for v in range(100):
        s.record(v * 1000, 0)
    s.add_missed(1)
    w1 = s.take_window()
    for v in range(100, 110):
        s.record(v * 1000 + 1_500_000, 0)  # all late
    w2 = s.take_window()
    w3 = s.take_window()
    run = s.snapshot()
    assert w1["cycles"] == 100 and w1["missed"] == 1 and w1["lateness_us"]["max"] == 99.0 and w1["late_pct"] == 0
    assert w2["cycles"] == 10 and w2["missed"] == 0 and w2["late_pct"] == 100.0
    assert w2["lateness_us"]["p50"] == 1604.0 and w2["lateness_us"]["max"] == 1609.0
    assert w3["cycles"] == 0 and w3["lateness_us"] == dict.fromkeys(("p50", "p99", "p999", "max"))
    assert w3["late_pct"] is None and w3["compute_us"] == {"p50": None, "p99": None}
    assert run["cycles"] == 110 and run["missed"] == 1 and run["late_pct"] == pytest.approx(100 * 10 / 110)
    assert run["lateness_us"]["max"] == 1609.0 and run["lateness_us"]["p50"] == 54.0
    # the current window is part of the run's snapshot before it is taken
    s.record(2_000, 0)
    assert s.snapshot()["cycles"] == 111 and s.cycles == 111
    s.reset()
    assert s.snapshot()["cycles"] == 0 and s.take_window()["cycles"] == 0


def test_every_is_due_once_per_period_without_a_burst_after_a_gap():
    e = Every(1.0)
    assert not e.due(0)
    assert [e.due(t) for t in (MS, 999 * MS, 1000 * MS, 1500 * MS, 2000 * MS)] == [False, False, True, False, True]
    assert e.due(10_000 * MS) and not e.due(10_500 * MS) and e.due(11_000 * MS)
    with pytest.raises(ValueError, match="period_s"):
        Every(0)


# ------------------------------------------------------------------------------------------ PeriodicLoop
class SimClock:
    """Simulated monotonic clock: every read advances it by ``tick_ns`` (so a spin ends), a sleep jumps to its
    deadline plus the next injected wake-up delay."""

    def __init__(self, t0=10**12, tick_ns=1_000):
        self.t, self.tick = t0, tick_ns
        self.wake_delays = {}  # index of the sleep -> extra ns
        self.sleeps = []

    def now(self):
        self.t += self.tick
        return self.t

    def sleep_until(self, t):
        assert t > self.t  # the loop never sleeps for a deadline that passed
        self.t = t + self.wake_delays.get(len(self.sleeps), 0)
        self.sleeps.append(t)


def _sim_loop(period_ms=1.0, spin_us=150.0):
    clk = SimClock()
    return clk, PeriodicLoop(period_ms * 1e-3, spin_us=spin_us, clock_ns=clk.now, sleep_until=clk.sleep_until)


def test_deadlines_are_absolute_and_a_step_that_overruns_skips_exactly_the_cycles_that_passed():
    clk, loop = _sim_loop()
    T = loop.period_ns
    t0 = clk.t + 5 * T
    seen = []

    def step(k, deadline):
        seen.append((k, deadline, clk.t))
        if k == 3:
            clk.t += 5 * T // 2  # this step takes 2.5 periods
        else:
            clk.t += 20_000

    stats = loop.run(step, max_cycles=10, t0_ns=t0)
    ks = [k for k, _, _ in seen]
    assert ks == [0, 1, 2, 3, 6, 7, 8, 9, 10, 11]  # deadlines 4 and 5 passed during step 3: skipped
    assert all(d == t0 + k * T for k, d, _ in seen)  # on the grid t0 + k·T, no drift after the overrun
    assert all(0 <= start - d <= 2_000 for _, d, start in seen)  # started at the deadline, never before
    assert (stats.cycles, stats.missed, stats.skipped, stats.late) == (10, 2, 2, 0)
    # slept until spin_us before each deadline, then spun: no sleep for the cycle right after the overrun's end
    assert clk.sleeps[0] == t0 - loop.spin_ns and all((s + loop.spin_ns - t0) % T == 0 for s in clk.sleeps)


def test_a_late_wake_up_is_recorded_as_lateness_then_the_deadlines_it_passed_are_skipped():
    clk, loop = _sim_loop(period_ms=2.0)
    T = loop.period_ns
    clk.wake_delays[1] = 3 * T // 2 + loop.spin_ns  # cycle 2's sleep (cycle 0 needs none) wakes 1.5 T late
    seen = []
    stats = loop.run(lambda k, d: seen.append((k, d, clk.t)), max_cycles=6)
    assert [k for k, _, _ in seen] == [0, 1, 2, 4, 5, 6]
    k2 = seen[2]
    assert k2[2] - k2[1] >= 3 * T // 2  # cycle 2 ran, 1.5 periods late ...
    assert stats.late == 1 and stats.missed == stats.skipped == 1  # ... and cycle 3's deadline had passed
    snap = stats.snapshot()
    assert snap["late_pct"] == pytest.approx(100 / 6) and snap["lateness_us"]["max"] >= 3000.0


def test_the_stats_window_is_handed_over_once_per_window_between_cycles():
    clk, loop = _sim_loop()
    windows = []
    stats = loop.run(lambda k, d: None, max_cycles=3500, on_window=windows.append, window_s=1.0)
    assert [w["cycles"] for w in windows] == [pytest.approx(1000, abs=2)] * 3
    assert sum(w["cycles"] for w in windows) + stats.take_window()["cycles"] == 3500 == stats.cycles


def test_stop_by_event_by_callable_and_by_the_step():
    clk, loop = _sim_loop()
    ev = threading.Event()

    def step(k, d):
        if k == 4:
            ev.set()

    assert loop.run(step, ev).cycles == 5
    clk, loop = _sim_loop()
    n = []
    assert loop.run(lambda k, d: n.append(k), stop=lambda: len(n) >= 7).cycles == 7
    clk, loop = _sim_loop()
    assert loop.run(lambda k, d: k < 2).cycles == 3
    with pytest.raises(TypeError, match="stop"):
        loop.run(lambda k, d: None, stop=3)
    with pytest.raises(ValueError, match="max_cycles"):
        loop.run(lambda k, d: None, max_cycles=0)
    with pytest.raises(ValueError, match="spin_us"):
        PeriodicLoop(0.001, spin_us=-1)
    with pytest.raises(ValueError, match="period_s"):
        PeriodicLoop(0.0)
    with pytest.raises(ValueError, match="stats"):
        PeriodicLoop(0.001, stats=LoopStats(0.002))


def test_on_the_real_clock_the_loop_never_starts_early_and_skips_what_an_overrun_passed():
    T_s = 0.02
    loop = PeriodicLoop(T_s)
    T = loop.period_ns
    t0 = time.monotonic_ns() + 5 * MS
    seen = []

    def step(k, deadline):
        start = time.monotonic_ns()
        if k == 3:
            sleep_until_ns(deadline + 5 * T // 2)  # 2.5 periods
        seen.append((k, deadline, start, time.monotonic_ns()))

    stats = loop.run(step, max_cycles=8, t0_ns=t0)
    ks = [s[0] for s in seen]
    assert all(d == t0 + k * T and start >= d for k, d, start, _ in seen)
    assert ks == sorted(set(ks)) and stats.cycles == 8
    i3 = ks.index(3)
    jumped = ks[i3 + 1] - 4
    assert jumped >= 2  # deadlines 4 and 5 passed during the slow step
    _, _, _, end3 = seen[i3]
    assert seen[i3 + 1][1] > end3  # no deadline that had passed when the step ended was run late
    assert stats.skipped == stats.missed == (ks[-1] + 1) - len(ks)  # every gap in k is a counted skip


def test_the_window_hook_runs_in_real_time_without_disturbing_the_grid():
    loop = PeriodicLoop(0.002)
    windows, deadlines = [], []
    t = time.monotonic()
    stats = loop.run(lambda k, d: deadlines.append((k, d)), max_cycles=300, on_window=windows.append, window_s=0.2)
    elapsed = time.monotonic() - t
    assert 1 <= len(windows) <= elapsed / 0.2 + 1 and all(w["cycles"] > 0 for w in windows)
    k0, d0 = deadlines[0]
    assert all(d == d0 + k * loop.period_ns for k, d in deadlines)
    assert sum(w["cycles"] for w in windows) <= stats.cycles == 300


# ------------------------------------------------------------------------------------------ DevicePacedLoop
@dataclass
class State:
    t_ns: int
    seq: int
    ok: bool = True


class FakeDevice:
    """``wait(timeout)`` returns the scripted states in order; ``None`` in the script is a wait that times
    out (the last state again); ages [ns] back-date a state's stamp."""

    def __init__(self, script, ages=None):
        self.script, self.ages, self.last, self.i = list(script), ages or {}, State(-1, -1, False), 0
        self.timeouts_asked = []

    def wait(self, timeout_s):
        if self.i >= len(self.script):
            raise AssertionError("the loop waited past the script")
        item = self.script[self.i]
        self.i += 1
        if item is None:
            self.timeouts_asked.append(timeout_s)
        elif item == "lost":
            self.last = State(-1, -1, False)
        else:
            self.last = State(time.monotonic_ns() - self.ages.get(self.i - 1, 0), item)
        return self.last


def test_device_paced_counts_sequence_gaps_as_missed_and_lateness_from_the_device_stamp():
    seqs = [100, 101, 102, 105, None, 106, 110, "lost", 7, 8, 9, 3, 4]
    dev = FakeDevice(seqs, ages={1: 120 * MS})  # the second state is 120 ms old when it is handed over
    seen = []
    loop = DevicePacedLoop(dev.wait, 0.05, timeout_s=0.25)
    stats = loop.run(lambda k, s: seen.append((k, s.seq, time.monotonic_ns() - s.t_ns)), max_cycles=11)
    assert [s for _, s, _ in seen] == [100, 101, 102, 105, 106, 110, 7, 8, 9, 3, 4]
    assert [k for k, _, _ in seen] == list(range(11))
    # 102 -> 105: 2, 106 -> 110: 3; after the lost stream 7 starts afresh; 9 -> 3 is a restart, not a gap
    assert stats.missed == 5 and stats.skipped == 0 and stats.cycles == 11
    assert loop.timeouts == 2 and loop.restarts == 1 and dev.timeouts_asked == [0.25]
    assert stats.late == 1  # only the back-dated state was more than one period (50 ms) old
    snap = stats.snapshot()
    assert 120_000 <= snap["lateness_us"]["max"] < 120_000 + 1e6 and snap["late_pct"] == pytest.approx(100 / 11)
    assert seen[1][2] >= 120 * MS


def test_device_paced_with_a_wrapping_sequence_and_the_timeout_hook():
    from drivers.c4g import SEQ_MAX, seq_delta

    dev = FakeDevice([SEQ_MAX - 1, SEQ_MAX, 1, 3, None, None])
    hook = []
    loop = DevicePacedLoop(dev.wait, 0.001, seq_delta=seq_delta)
    stats = loop.run(lambda k, s: None, on_timeout=lambda s: hook.append(s.seq) or len(hook) < 2)
    assert stats.cycles == 4 and stats.missed == 1 and loop.restarts == 0  # 0x7FFF -> 1 wraps, 1 -> 3 a gap
    assert hook == [3, 3] and loop.timeouts == 2  # called with the (old) state; False stopped the loop
    ev = threading.Event()
    dev = FakeDevice([1, 2, 3])
    assert DevicePacedLoop(dev.wait, 0.001).run(lambda k, s: ev.set() if k == 1 else None, ev).cycles == 2
    dev = FakeDevice([1, 2, 3])
    assert DevicePacedLoop(dev.wait, 0.001).run(lambda k, s: k != 1).cycles == 2
    with pytest.raises(TypeError, match="wait"):
        DevicePacedLoop(3, 0.001)
    with pytest.raises(TypeError, match="on_state"):
        DevicePacedLoop(None, 0.001).run(lambda k, s: None)
    with pytest.raises(ValueError, match="timeout_s"):
        DevicePacedLoop(dev.wait, 0.001, timeout_s=0)


def test_states_pushed_by_the_devices_thread_are_accounted_like_pulled_ones():
    loop = DevicePacedLoop(None, 0.05)
    seen = []
    t = time.monotonic_ns()
    script = [State(t, 1), State(t, 1), State(t + 1, 2), State(t + 2, 5), State(-1, -1), State(t + 3, 40),
              State(t + 4, 41)]
    results = []

    def device_thread():  # e.g. a driver's receive thread calling back with each state it decoded
        for s in script:
            results.append(loop.on_state(s, lambda k, st: seen.append((k, st.seq)) or st.seq != 41))

    th = threading.Thread(target=device_thread)
    th.start()
    th.join()
    assert seen == [(0, 1), (1, 2), (2, 5), (3, 40), (4, 41)]  # the repeated stamp and the lost state: no step
    assert results == [True, None, True, True, None, True, False]
    assert loop.stats.cycles == 5 and loop.stats.missed == 2 and loop.restarts == 0 and loop.timeouts == 0


def test_a_pushed_state_that_waited_past_a_period_is_skipped_not_stepped():
    """The backlog rule of :meth:`DevicePacedLoop.on_state`: a state older than ``skip_after_s`` (default the
    period) when its turn comes is counted skipped and not stepped; the next fresh one is step ``k`` + 1."""
    loop = DevicePacedLoop(None, 0.01)
    seen = []
    t = time.monotonic_ns()
    step = lambda k, st: seen.append((k, st.seq))  # noqa: E731
    assert loop.on_state(State(t, 1), step) is None and seen == [(0, 1)]
    assert loop.on_state(State(time.monotonic_ns() - 25 * MS, 2), step) is None  # 2.5 periods old
    assert seen == [(0, 1)] and loop.stats.skipped == 1 and loop.stats.missed == 0
    loop.on_state(State(time.monotonic_ns(), 3), step)
    assert seen == [(0, 1), (1, 3)] and loop.stats.cycles == 2 and loop.stats.missed == 0
    lenient = DevicePacedLoop(None, 0.01, skip_after_s=0.05)
    lenient.on_state(State(time.monotonic_ns() - 25 * MS, 1), step)
    assert seen[-1] == (0, 1) and lenient.stats.skipped == 0
    for bad in (0, -1.0, math.inf, True, "1"):
        with pytest.raises(ValueError, match="skip_after_s"):
            DevicePacedLoop(None, 0.01, skip_after_s=bad)


def test_device_paced_loop_on_the_c4g_driver_counts_the_dropped_cycles():
    from drivers.c4g import C4GArm
    from drivers.emulators.c4g_emulator import C4GEmulator, EmulatorProcess, FaultPlan
    from pbvic.types import JointCommand, Status

    arm = C4GArm(port=0, handshake_timeout_s=15, open_mode_timeout_s=15)
    arm.configure()
    emu = EmulatorProcess(C4GEmulator, port=arm.port, seconds=2.5, faults=FaultPlan(drop={200, 500}), seed=4)
    seqs, windows = [], []
    try:
        arm.activate()
        loop = DevicePacedLoop.for_arm(arm, timeout_s=0.5)
        assert loop.stats.period_ns == 1 * MS
        q0 = arm.read().q.copy()

        def step(k, s):
            seqs.append(s.seq)
            if s.status is Status.OK:  # a state the loop took up late is STALE: no command, the driver holds
                arm.write(JointCommand(s.t_ns, q0))

        # the emulator's stream ends after 2.5 s: the first wait without a new state ends the loop
        stats = loop.run(step, on_timeout=lambda s: False, on_window=windows.append, window_s=0.5)
        res = emu.result()
    finally:
        arm.close()
        emu.kill()
    assert res["injected"]["drop"] == 2 and len(seqs) > 400
    span = seqs[-1] - seqs[0] + 1  # no wrap in 2.5 s of a fresh stream
    assert stats.cycles == len(seqs) and stats.cycles + stats.missed == span  # every device cycle accounted
    assert stats.missed >= 2 and loop.restarts == 0  # the two drops at least (the loop may also miss some)
    assert windows and sum(w["cycles"] for w in windows) <= stats.cycles
    assert 0.0 <= stats.snapshot()["lateness_us"]["p50"] < 20_000.0  # measured from the driver's arrival stamp


# ------------------------------------------------------------------------------------------ bench
def test_cli_bench_reports_the_loop_lateness_beside_the_naive_loop():
    r = subprocess.run([sys.executable, "-m", "pbvic.cli", "bench", "--quick", "--only", "bench_loop_lateness"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["errors"] == {}
    loops = [doc["loop_lateness_us"], doc["loop_lateness_naive_us"]]
    fifo = doc["loop_lateness_fifo_us"]
    if os.geteuid() == 0:
        loops += [fifo["scheduler"], fifo["naive"]]
    else:
        assert fifo["refused"].startswith("refused: ")
    for d in loops:
        assert d["cycles"] == 1000 == doc["loop_lateness_info"]["cycles"]
        assert 0.0 <= d["p50"] <= d["p99"] <= d["p999"] <= d["max"]
        assert 0.0 <= d["missed_pct"] < 100.0
    # sleep(period) overshoots every cycle and so falls behind the grid; the absolute deadlines do not
    for naive in loops[1::2]:
        assert naive["drift_ms"] > 0.0 and naive["missed_pct"] > 0.0
    assert "loop_lateness_us" in r.stderr  # the table


# ------------------------------------------------------------------------------------------ no allocation
def _tracked_allocations(run) -> int:
    """Net container (gc-tracked) objects ``run()`` left behind: gc's generation-0 count (allocations minus
    deallocations), the collector off. What triggers collections in the loop; ints are not tracked."""
    was = gc.isenabled()
    gc.disable()
    try:
        gc.collect()
        c0 = gc.get_count()[0]
        run()
        return gc.get_count()[0] - c0
    finally:
        if was:
            gc.enable()


def test_the_loops_keep_no_object_per_cycle_so_the_collector_has_nothing_to_do():
    def periodic(n):
        clk = SimClock()
        loop = PeriodicLoop(0.001, clock_ns=clk.now, sleep_until=lambda t: setattr(clk, "t", t))
        return lambda: loop.run(lambda k, d: None, max_cycles=n)

    states = [State(10**12 + i * MS, i) for i in range(3000)]

    def paced(n):
        it = iter(states)
        loop = DevicePacedLoop(lambda timeout: next(it), 0.001)
        return lambda: loop.run(lambda k, s: None, max_cycles=n)

    for make in (periodic, paced):
        few, many = _tracked_allocations(make(100)), _tracked_allocations(make(2100))
        assert many - few < 20, (make.__name__, few, many)  # the set-up's objects, not 2000 cycles' worth


def test_phases_keep_their_own_figures_and_the_run_all_of_them():
    """Before activation (a slow start), during the task and after the stop: each phase its own percentiles,
    maxima and counters, windows taken across the boundaries, the run's figures unchanged by the split."""
    s, whole = LoopStats(0.001), LoopStats(0.001)
    for phase, lats in (("before_activation", [5_000_000, 20_000]), ("during_task", [10_000, 30_000, 50_000]),
                        ("after", [900_000])):
        s.set_phase(phase)
        for i, v in enumerate(lats):
            s.record(v, 1_000)
            whole.record(v, 1_000)
            if phase == "during_task" and i == 0:
                s.take_window()  # a published window in the middle of a phase
                s.add_skipped(2)
                whole.add_skipped(2)
    snap = s.snapshot()
    ph = snap.pop("phases")
    assert snap == whole.snapshot()
    assert list(ph) == ["before_activation", "during_task", "after"]
    task = ph["during_task"]
    assert task["cycles"] == 3 and task["lateness_us"]["max"] == 50.0 and task["lateness_us"]["p50"] == 30.0
    assert task["skipped"] == 2 and task["late_pct"] == 0.0
    assert ph["before_activation"]["cycles"] == 2 and ph["before_activation"]["lateness_us"]["max"] == 5000.0
    assert ph["before_activation"]["late_pct"] == 50.0 and ph["after"]["cycles"] == 1
    s.set_phase("after")  # the same phase again: nothing changes
    assert s.snapshot()["phases"] == ph
    json.dumps(ph, allow_nan=False)
    assert "phases" not in LoopStats(0.001).snapshot()
