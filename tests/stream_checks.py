"""Helpers shared by the stream tests: polling, the F/T drivers' "stale within one cycle" check, counting a grabber's reads."""

import time

from pbvic.types import Status


def wait_until(pred, timeout=3.0, step=0.001):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(step)
    return pred()


def first_stale_read(s, budget_s, timeout=1.0):
    """Poll read() until STALE; return (previous read, stale read) as (t_before_ns, t_after_ns, sample)."""
    prev = None
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        t0 = time.monotonic_ns()
        r = s.read()
        t1 = time.monotonic_ns()
        if r.status is Status.STALE:
            return prev, (t0, t1, r)
        prev = (t0, t1, r)
        time.sleep(0.0002)
    raise AssertionError("never became STALE")


def check_stale_within_one_cycle(prev, stale, budget_s, cycle_s=0.001):
    t0, t1, r = stale
    age_s = (t1 - r.t_ns) * 1e-9
    assert age_s > budget_s - 1e-4  # not reported stale too early
    if prev is not None and prev[2].seq == r.seq:
        # the read before was still fresh, so STALE came at the first read after the budget ran out: its delay
        # past the budget is at most the gap between the two reads (test-thread scheduling), plus one cycle
        assert prev[2].status is Status.OK
        gap_s = (t1 - prev[0]) * 1e-9
        assert age_s - budget_s <= gap_s + cycle_s
    # and in absolute terms within the budget plus one cycle, with slack for a descheduled test thread
    assert age_s <= budget_s + cycle_s + 0.01


def count_reads(g) -> list:
    """Count ``g.read`` calls from now on (a polling wait would call it hundreds of times a second): the list
    grows by one per call."""
    calls = []
    orig = g.read

    def read():
        calls.append(1)
        return orig()

    g.read = read
    return calls
