"""Late replies the controller sees must be late replies the driver counts (issue 8 §3).

An application thread in the driver's process holds the GIL for several milliseconds at a time (a C-level
loop: the interpreter cannot switch away from it). Datagrams that arrive meanwhile wait in the socket; their
replies go out late. The driver stamps arrival with the kernel's receive time, so it counts them; with a
stamp taken after ``recvfrom`` returned it counted none. The emulated controller runs in its own process and
times every reply from its own send.
"""

import threading
import time

import pytest

from drivers.c4g import C4GArm
from drivers.emulators.c4g_emulator import C4GEmulator
from drivers.emulators.rsi_emulator import RSIEmulator
from drivers.rsi import RSIArm
from drivers.udp_cyclic import EmulatorProcess


def _gil_hold_n(hold_s: float) -> int:
    """Length of ``sum(range(n))`` that holds the GIL about ``hold_s`` (measured here, now)."""
    n = 100_000
    t = time.perf_counter()
    sum(range(n))
    per = (time.perf_counter() - t) / n
    return max(10_000, int(hold_s / per))


class GilHog:
    """An application thread: ``hold_s`` inside one C call that never releases the GIL, then ``rest_s``."""

    def __init__(self, hold_s: float, rest_s: float):
        self.n = _gil_hold_n(hold_s)
        self.rest_s = rest_s
        self.holds = 0
        self._stop = threading.Event()
        self._th = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self._stop.is_set():
            sum(range(self.n))  # no bytecode runs inside: no other thread of this process gets the GIL
            self.holds += 1
            time.sleep(self.rest_s)

    def __enter__(self):
        self._th.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._th.join(5)


CASES = {
    # C4G: 1 ms cycle, 2 ms deadline; the hog holds 6 ms of every 16
    "c4g": dict(arm=lambda: C4GArm(port=0, handshake_timeout_s=20, open_mode_timeout_s=20), emu=C4GEmulator,
                emu_kw={}, hold_s=0.006, rest_s=0.010, first_cyclic_seq=13),
    # RSI: 4 ms cycle, 4 ms deadline; the hog holds 12 ms of every 32 (the controller's Timeout is lifted: a
    # real one would stop RSI after 100 late packets)
    "rsi": dict(arm=lambda: RSIArm(port=0, connect_timeout_s=20, ipoc_step=4), emu=RSIEmulator,
                emu_kw={"ipoc_start": 1_000_000, "ipoc_step": 4, "timeout": 10**9}, hold_s=0.012, rest_s=0.020,
                first_cyclic_seq=0),
}


@pytest.mark.parametrize("kind", sorted(CASES))
def test_gil_holding_application_thread_makes_replies_late_and_the_driver_counts_them(kind):
    case = CASES[kind]
    arm = case["arm"]()
    arm.configure()
    seconds = 2.5
    emu = EmulatorProcess(case["emu"], port=arm.port, seconds=seconds, record_truth=False, seed=7, **case["emu_kw"])
    try:
        arm.activate()
        n0 = arm.server.counters.late_replies
        with GilHog(case["hold_s"], case["rest_s"]) as hog:
            res = emu.result()
        split = arm.server.latency_split_us((50, 99, 99.9))
        c = arm.server.counters
        drv = {s for s in tuple(arm.server.late_seqs) if s >= case["first_cyclic_seq"]}
    finally:
        arm.close()
        emu.kill()
    ctl = set(res["late_keys"])
    seen = len(ctl & drv) / max(1, len(ctl))
    print(f"\n{kind}: GIL held {case['hold_s'] * 1e3:.0f} ms every {(case['hold_s'] + case['rest_s']) * 1e3:.0f} ms "
          f"({hog.holds} holds): controller saw {len(ctl)} of {res['replies']} replies late, the driver counted "
          f"{c.late_replies - n0} ({100 * seen:.1f} % of the controller's); socket→reply {split['socket_to_reply']}, "
          f"queue {split['queue']}, user {split['user']}")
    assert hog.holds >= 50 and res["missing_replies"] == 0 and res["exit_reason"] is None
    # the hog made many replies late at the controller ...
    assert len(ctl) >= 0.1 * res["replies"]
    # ... and the driver saw them: most of those the controller saw (measured 90-99 %; the rest is lateness
    # outside the driver's process: the emulator's own scheduling on the shared cores, which the hog
    # loads), and none the controller did not see. Unnoticed, this fraction is ~0 (the test below).
    assert seen >= 0.7
    assert drv <= ctl, sorted(drv - ctl)[:10]
    assert c.max_queue_ns > 0.8 * case["hold_s"] * 1e9  # the wait in the socket is what was invisible before
    assert c.stamp_fallbacks == 0 and arm.server.kernel_stamps


def test_without_kernel_stamps_the_same_late_replies_go_unnoticed():
    """The control experiment: the same hog, the driver stamping after ``recvfrom`` (the old behaviour) counts
    (almost) none of the late replies - which is why the kernel stamp is the arrival time."""
    arm = C4GArm(port=0, handshake_timeout_s=20, open_mode_timeout_s=20)
    arm.server._want_kernel_stamps = False
    arm.configure()
    emu = EmulatorProcess(C4GEmulator, port=arm.port, seconds=2.0, record_truth=False, seed=8)
    try:
        arm.activate()
        with GilHog(0.006, 0.010):
            res = emu.result()
        drv = {s for s in tuple(arm.server.late_seqs) if s >= 13}
    finally:
        arm.close()
        emu.kill()
    ctl = set(res["late_keys"])
    assert not arm.server.kernel_stamps
    assert len(ctl) >= 0.1 * res["replies"]
    assert len(ctl & drv) < 0.5 * len(ctl)
    print(f"\nuser-space stamps: controller saw {len(ctl)} late, the driver counted {len(drv)}")


def test_bench_arm_drivers_keys_old_and_new():
    """``driver_cycle_us`` is a contract: the keys of earlier versions stay, the kernel-stamped latency joins."""
    from drivers.bench_arm import bench_arm_drivers

    r = bench_arm_drivers(seconds=0.3)
    assert set(r) == {"c4g", "rsi", "c4g_busy_app", "c4g_inline", "c4g_inline_busy_app"}
    for name, d in r.items():
        for key in ("p50", "p99", "driver_p50", "driver_p99", "cycles", "states", "loss", "late_replies",
                    "missing_replies", "app_late"):
            assert key in d, (name, key)
        for key in ("socket_to_reply_us", "queue_us"):
            assert set(d[key]) == {"p50", "p99", "p999", "max", "n"} and d[key]["n"] > 0
        assert d["kernel_stamps"] is True and d["driver_late_replies"] >= 0 and d["cycles"] > 50
        # every reply's latency from the kernel stamp includes its queueing time
        assert d["socket_to_reply_us"]["max"] >= d["queue_us"]["max"]
    assert r["c4g_busy_app"]["busy_app"]["bursts"] > 10 and r["c4g_inline_busy_app"]["busy_app"]["bursts"] > 10
    for name in ("c4g_inline", "c4g_inline_busy_app"):  # the command is computed in the reply path: never late
        assert r[name]["responder"] == "inline" and r[name]["app_late"] == 0 and r[name]["states"] > 50
    assert r["c4g"]["responder"] == r["c4g_busy_app"]["responder"] == r["rsi"]["responder"] == "thread"


def test_figure_inline_responder_against_thread_mode_with_a_busy_application_thread(record_property):
    """Issue 9's figure: late replies at the controller (emulator in its own process), C4G at 1 ms, with a
    pure-Python application thread computing half of the time in the driver's process (``c4g_busy_app``) for
    the responder thread (the reply waits for the application thread's ``write``) and for the inline responder
    (the reply computed by ``serve``'s step where the state arrived), and the inline responder alone (the
    control process's design: nothing else in that interpreter). The runs take turns, three rounds of 2 s, so
    the load of the shared machine falls on all of them alike.

    Measured in 21 rounds (2 shared cores, load 1.5-2.6): thread mode with the busy thread 3-85 % late -
    bistable: most rounds fall into a convoy where replies queue ~100 ms (27-85 %), some do not (3-11 %); inline
    with the same thread 5-57 %, most rounds 5-22 % with the queue's p99 at 2-6 ms; inline alone 0-13 %, most rounds below
    3 %. A thread computing beside the reply path makes it late whichever thread computes the reply: only an
    interpreter with nothing else in it keeps the deadline. Asserted only what holds on a loaded machine: in
    most rounds inline alone has fewer late replies than either busy run, and over the rounds the inline
    responder has fewer than the thread mode with the same busy thread."""
    from drivers.bench_arm import measure_stream

    runs = {"thread_busy_app": [], "inline_busy_app": [], "inline": []}
    for _ in range(3):
        runs["thread_busy_app"].append(measure_stream("c4g", 2.0, busy_app=True))
        runs["inline_busy_app"].append(measure_stream("c4g", 2.0, busy_app=True, responder="inline"))
        runs["inline"].append(measure_stream("c4g", 2.0, responder="inline"))
    late = {k: [r["late_replies"] for r in v] for k, v in runs.items()}
    cycles = {k: [r["cycles"] for r in v] for k, v in runs.items()}
    lines = []
    for k in runs:
        share = 100.0 * sum(late[k]) / max(1, sum(cycles[k]))
        q = [r["queue_us"]["p99"] for r in runs[k]]
        lines.append(f"{k:16s} late at the controller {late[k]} of {cycles[k]} ({share:.1f} %), driver counted "
                     f"{[r['driver_late_replies'] for r in runs[k]]}, queue p99 {q} us")
        record_property(f"late_replies_{k}", late[k])
        record_property(f"cycles_{k}", cycles[k])
    print("\n" + "\n".join(lines))
    for k, v in runs.items():
        for r in v:
            assert r["cycles"] > 1000 and r["kernel_stamps"], (k, r)
    for r in runs["inline_busy_app"] + runs["inline"]:
        assert r["app_late"] == 0 and r["states"] > 0, r  # the command is computed in the reply path
    rounds = list(zip(late["thread_busy_app"], late["inline_busy_app"], late["inline"]))
    assert sum(il < tb for tb, _, il in rounds) >= 2, rounds
    assert sum(il < ib for _, ib, il in rounds) >= 2, rounds
    assert sum(late["inline_busy_app"]) < sum(late["thread_busy_app"]), rounds
