"""A stall of the simulated cell's own loop (sim_backend/hardware.py: WorldRSI, WorldC4G) is a simulation
artefact, not something a real controller does: simulated time must pause with it, never run ahead of the
wall clock in a burst of back-to-back cycles.

The failure this guards against (tests/test_run_kinds.py, RSI x Net F/T, once): the cell's process stalled
~20 ms under load; on resuming it stepped the world through the missed 4 ms cycles back to back (the
emulator's schedule only resynchronised beyond 5 cycles), so the controller, which can answer a state only
after it arrives, got no chance to react while the world ran 20 ms ahead; at contact onset the raw F/T jumped
13 N -> 134 N within one cycle and the safety supervisor tripped at 110 N.

Here the real driver (RSIArm, C4GArm; thread responder) answers the cell in this process on loopback
ephemeral ports; the cell's wait is stalled once, below the old 5-cycle limit, and every cycle's simulated time
is compared with its wall-clock time.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from pbvic.config import parse_scenario
from sim_backend.hardware import SimHardware, set_fifo

#: stall of the cell's loop per arm kind: 4.5 and 4 cycles, below the emulator's own resynchronisation at 5
STALL_S = {"rsi": 0.018, "c4g": 0.004}
STALL_AT = {"rsi": 150, "c4g": 600}  # the cycle whose wait stalls (0.6 s into the stream)


def _driver(arm: str):
    if arm == "rsi":
        from drivers.rsi import RSIArm

        return RSIArm(port=0, connect_timeout_s=30.0)
    from drivers.c4g import C4GArm

    return C4GArm(port=0, handshake_timeout_s=30.0)


def _run_cell(arm: str, name: str, after_wait, cycles: int):
    """The simulated cell of ``arm`` against its real driver, ``after_wait(call)`` run after each of the cell's
    waits (the stall or jitter under test), until ``cycles`` cycles; the cell's loop at SCHED_FIFO where
    permitted, as hardware processes run it, so that only what the hook does stalls it. Returns ``(trace, res,
    calls, period)``: (wall ns, simulated time after the cycle's steps) of every cycle, the cell's result, the
    waits, the cell's cycle [s]."""
    drv = _driver(arm)
    drv.configure()
    hw = SimHardware(drv.port, scenario=parse_scenario({"name": name}), seconds=10.0, render=False, arm=arm)
    hw.start()
    cell = hw.arm
    trace = []
    step_world = hw.step_world

    def traced(q_target, n_steps, t_ns):
        step_world(q_target, n_steps, t_ns)
        trace.append((time.monotonic_ns(), hw.world.time))

    hw.step_world = traced
    pump, calls = cell.pump, [0]

    def hooked_pump(until_ns):
        pump(until_ns)
        calls[0] += 1
        after_wait(calls[0])

    cell.pump = hooked_pump
    res = {}

    def run():
        res["fifo"] = set_fifo(20)
        res.update(hw.run())

    th = threading.Thread(target=run, daemon=True)
    th.start()
    try:
        drv.activate()
        deadline = time.monotonic() + 20.0
        while len(trace) < cycles and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        hw.stop()
        th.join(15.0)
        drv.close()
    assert not th.is_alive()
    return trace, res, calls[0], cell.period_s


@pytest.mark.parametrize("arm", ["rsi", "c4g"])
def test_a_stalled_cell_pauses_simulated_time_instead_of_bursting_through_the_missed_cycles(arm):
    def stall(call):
        if call == STALL_AT[arm]:
            time.sleep(STALL_S[arm])  # the process is not scheduled: the wait before this cycle's send overran

    trace, res, calls, period = _run_cell(arm, "stall", stall, STALL_AT[arm] + 200)
    assert calls > STALL_AT[arm] + 100, calls  # the stall happened inside the stream
    wall = np.array([t for t, _ in trace], dtype=float) * 1e-9
    sim = np.array([s for _, s in trace])
    # how far simulated time ran ahead of the wall clock over any stretch of cycles: at most the one cycle of a
    # send that came late (plus the loop's jitter: 2 ms), never the cycles a stall skipped
    lead = sim - wall
    ahead = float(np.max(lead - np.minimum.accumulate(lead)))
    gaps = np.diff(wall)
    print(f"\n{arm}: stall {STALL_S[arm] * 1e3:.1f} ms at cycle {STALL_AT[arm]}; simulated time ahead of the wall "
          f"clock at most {ahead * 1e3:.2f} ms; cycles {len(trace)}, skipped {res.get('skipped_cycles')}, "
          f"lateness {res.get('lateness_us')}, longest gap {gaps.max() * 1e3:.1f} ms")
    assert ahead <= period + 2e-3, f"the cell ran {ahead * 1e3:.1f} ms of simulated time ahead of the wall clock"
    # the stall shows in the counters: a gap in the stream as long as the stall, the cycles it cost skipped
    assert gaps.max() >= 0.9 * STALL_S[arm]
    assert res["skipped_cycles"] >= 2
    assert res[arm]["max_lateness_us"] >= 0.9 * STALL_S[arm] * 1e6 - period * 1e6


def test_the_cell_catches_up_its_own_jitter_and_keeps_its_rate():
    """Lateness within 2 ms is the loop's jitter on a loaded machine, not a stall: the C4G cell catches it up
    (at most 2 ms of simulated time back to back) and keeps 1 kHz. (Resynchronising on any lateness beyond
    one 1 ms cycle made the rate follow the machine's load: 523 Hz in a loaded CI run.)"""

    def jitter(call):
        if call > 200 and call % 3 == 0:  # every third wait overruns by 1.2 ms (a spin: a sleep's slack under
            t_end = time.monotonic_ns() + 1_200_000  # load would make it a stall of its own)
            while time.monotonic_ns() < t_end:
                pass

    trace, res, _, _ = _run_cell("c4g", "jitter", jitter, 1400)
    wall = np.array([t for t, _ in trace[300:1300]], dtype=float) * 1e-9
    sim = np.array([s for _, s in trace[300:1300]])
    ratio = (sim[-1] - sim[0]) / (wall[-1] - wall[0])
    lead = sim - wall
    ahead = float(np.max(lead - np.minimum.accumulate(lead)))
    print(f"\nc4g with 1.2 ms jitter every third cycle: simulated/wall time {ratio:.3f}, ahead at most "
          f"{ahead * 1e3:.2f} ms, skipped {res.get('skipped_cycles')}, lateness {res.get('lateness_us')}, "
          f"scheduling {res['fifo']}")
    assert ratio > 0.93, ratio  # the rate is kept (without the catch-up: about 0.7)
    assert ahead <= 0.001 + 2e-3 + 1e-3, ahead  # within the catch-up budget plus the loop's jitter
