"""KUKA RSI driver against the loopback RSI emulator (IPOC echo, corrections, late packets, Timeout, reconnect)."""

import math
import threading
import time

import numpy as np
import pytest

from drivers.emulators.rsi_emulator import EmulatorProcess, FaultPlan, RSIEmulator
from conftest import Harness
from drivers.rsi import Malformed, RSIArm, format_sen, parse_rob, parse_sen
from pbvic.interfaces import LifecycleState, MonotonicClock
from pbvic.types import JointCommand, Status

ROB = (b'<Rob Type="KUKA"><RIst X="1" Y="2" Z="3" A="4" B="5" C="6"/>'
       b'<AIPos A1="10.5" A2="-30" A3="45.25" A4="5" A5="60" A6="-15"/>'
       b'<ASPos A1="10" A2="-30" A3="45" A4="5" A5="60" A6="-15"/><Delay D="3"/><IPOC>000123456</IPOC></Rob>')


class ThreadEmu:
    def __init__(self, **kw):
        self.emu = RSIEmulator(**kw)
        self.res = None
        self.th = threading.Thread(target=self._run, daemon=True)
        self.th.start()

    def _run(self):
        self.res = self.emu.run()

    def result(self, timeout_s=30):
        self.th.join(timeout_s)
        assert self.res is not None
        return self.res


def _arm(**kw):
    kw.setdefault("connect_timeout_s", 15)
    kw.setdefault("ipoc_step", 4)
    arm = RSIArm(port=0, **kw)
    arm.configure()
    return arm


def stream(arm, seconds, offset_deg=None, amp_deg=2.0, freq=0.5):
    """wait_state -> write: a sinusoid around the start pose (or a fixed offset from it), in radians."""
    rec = []
    t_end = time.monotonic() + seconds
    t0 = time.monotonic_ns()
    while time.monotonic() < t_end:
        s = arm.wait_state(0.05)
        if s.status is not Status.OK:
            if s.status is Status.LOST or not arm.active:
                if time.monotonic() > t_end - 0.01 or s.status is Status.LOST and arm.server.counters.received > 0:
                    break
            continue
        rec.append((s.seq, s.q))
        start = np.radians(arm.start_deg)
        if offset_deg is not None:
            q = start + np.radians(offset_deg)
        else:
            t = (time.monotonic_ns() - t0) * 1e-9
            q = start + math.radians(amp_deg) * math.sin(2 * math.pi * freq * t)
        arm.write(JointCommand(s.t_ns, q))
    return rec


def check_truth(rec, res):
    truth = dict(zip(res["truth_keys"], res["truth_q"]))
    err = max(float(np.max(np.abs(q - np.asarray(truth[seq])))) for seq, q in rec)
    assert err < 1e-12, err  # degrees on the wire, radians out: exactly the same numbers


# --- codec -------------------------------------------------------------------------------------------------
def test_parse_rob_and_ipoc_echo_verbatim():
    p = parse_rob(ROB)
    assert p.aipos_deg == [10.5, -30.0, 45.25, 5.0, 60.0, -15.0] and p.aspos_deg[0] == 10.0
    assert p.ipoc == 123456 and p.ipoc_bytes == b"000123456" and p.delay == 3
    out = format_sen(b"ImFree", [1.0, 0, 0, 0, 0, -2.5], p.ipoc_bytes)
    assert b"<IPOC>000123456</IPOC>" in out
    typ, ak, ipoc = parse_sen(out)
    assert typ == b"ImFree" and ak == [1.0, 0, 0, 0, 0, -2.5] and ipoc == b"000123456"
    for bad in (
        ROB.replace(b' A3="45.25"', b""),
        ROB.replace(b"45.25", b"nan"),
        ROB.replace(b"45.25", b"1e309"),
        ROB.replace(b"<IPOC>000123456</IPOC>", b""),
        ROB.replace(b"</IPOC>", b"</IPOC><IPOC>1</IPOC>"),
        b'<!DOCTYPE r [<!ENTITY a "x">]>' + ROB,
        ROB.replace(b"KUKA", b"&a;"),
        ROB[:-3],
        ROB + b"<Rob/>",
    ):
        with pytest.raises(Malformed):
            parse_rob(bad)


# --- 5 s streaming ---------------------------------------------------------------------------------------
def test_streams_5s_at_250hz_exact_conversion_and_ipoc_echo():
    arm = _arm()
    emu = EmulatorProcess(RSIEmulator, port=arm.port, seconds=5.3, seed=1)
    try:
        arm.activate()
        rec = stream(arm, 8.0)
        res = emu.result()
        st = arm.stats()
    finally:
        arm.close()
        emu.kill()
    loss = st["missed"] / res["cycles"]
    print(f"\nRSI 5 s: cycles {res['cycles']}, states {len(rec)}, driver missed {st['missed']}, loss {loss:.4%}, "
          f"emulator latency {res.get('latency_us')}, late packets {res['late_packets']}, app_late {st['app_late']}")
    assert res["cycles"] >= 1200 and loss < 0.005 and len(rec) >= 0.95 * res["cycles"]
    # every reply had the expected Type and an IPOC the controller sent (echoed verbatim); none missing
    assert res["validation_failures"] == 0, res["failures"]
    assert res["missing_replies"] == 0 and res["replies"] == res["cycles"]
    assert res["exit_reason"] is None and res["applied"] == res["cycles"]
    assert max(res["max_ak_deg"]) == pytest.approx(2.0, abs=0.05)  # corrections relative to the start pose
    check_truth(rec, res)


# --- corrections -----------------------------------------------------------------------------------------
def test_corrections_relative_to_start_pose_clamped_driver_side():
    arm = _arm(corr_lower_deg=-10.0, corr_upper_deg=[10, 10, 4, 10, 10, 10])
    emu = ThreadEmu(port=arm.port, seconds=0.8, corr_lower_deg=-20, corr_upper_deg=20, tau_s=0.01)
    try:
        arm.activate()
        rec = stream(arm, 2.0, offset_deg=[3.0, -30.0, 7.0, 0.0, 0.0, 0.0])
        res = emu.result()
    finally:
        arm.close()
    assert np.allclose(res["max_ak_deg"], [3.0, 10.0, 4.0, 0.0, 0.0, 0.0], atol=1e-6)
    assert res["corr_limited"] == 0 and arm.clamped > 0  # the driver clamped before the controller had to
    assert res["validation_failures"] == 0
    # the robot moved to start + clamped correction
    start = np.radians(res["start_deg"])
    assert np.allclose(rec[-1][1] - start, np.radians([3.0, -10.0, 4.0, 0, 0, 0]), atol=np.radians(0.05))


# --- exact fault accounting ------------------------------------------------------------------------------
def test_loss_duplicates_reordering_malformed_and_stealing_counted_exactly():
    plan = FaultPlan(drop={40, 90}, duplicate={50, 120}, reorder={60, 150}, malformed={45, 100, 170},
                     truncated={70, 130}, steal={80, 140, 200}, delay={110: 0.006})
    arm = _arm()
    emu = EmulatorProcess(RSIEmulator, port=arm.port, seconds=1.2, faults=plan, seed=2)
    try:
        arm.activate()
        rec = stream(arm, 3.0)
        res = emu.result()
        c = arm.stats()
    finally:
        arm.close()
        emu.kill()
    inj = res["injected"]
    assert inj == {"drop": 2, "duplicate": 2, "reorder": 2, "delay": 1, "malformed": 3, "truncated": 2, "steal": 3}
    assert c["missed"] == 2 and c["duplicates"] == 2 and c["reordered"] == 2 and c["too_old"] == 0
    assert c["malformed"] == 5 and c["foreign"] == 3
    assert res["duplicate_replies"] == 2 and res["missing_replies"] == 0
    assert res["validation_failures"] == 0, res["failures"]
    check_truth(rec, res)


def test_late_packets_counted_the_same_on_both_sides():
    arm = _arm()
    emu_ipoc0, step = 1_000_000, 4
    delayed = {emu_ipoc0 + step * k for k in (60, 100, 140, 180)}
    arm.server.reply_delay_fn = lambda ipoc: 0.005 if ipoc in delayed else 0.0
    emu = EmulatorProcess(RSIEmulator, port=arm.port, seconds=1.2, ipoc_start=emu_ipoc0, ipoc_step=step)
    try:
        arm.activate()
        stream(arm, 3.0)
        res = emu.result()
        c = arm.stats()
    finally:
        arm.close()
        emu.kill()
    drv, emu_late = set(arm.server.late_seqs), set(res["late_keys"])
    assert delayed <= drv and delayed <= emu_late and drv <= emu_late
    assert c["late_replies"] == len(drv) and res["late_replies"] == len(emu_late)
    assert res["late_packets"] == len(emu_late)  # the controller's Delay counter: every late packet once
    assert arm.controller_delay is not None and arm.controller_delay >= len(delayed) - 1
    assert res["missing_replies"] == 0


def test_rsi_timeout_stops_the_controller_and_the_driver_reports_lost():
    arm = _arm(lost_after_s=0.05)
    cut = 1_000_000 + 4 * 100
    arm.server.reply_delay_fn = lambda ipoc: math.inf if ipoc >= cut else 0.0
    # consecutive late packets: a natural late one under load does not shift the stop
    emu = ThreadEmu(port=arm.port, seconds=3.0, timeout=20, timeout_mode="consecutive", ipoc_start=1_000_000,
                    ipoc_step=4)
    try:
        arm.activate()
        stream(arm, 3.0)
        res = emu.result()
        time.sleep(0.06)
        assert arm.read().status is Status.LOST
    finally:
        arm.close()
    assert res["exit_reason"] == "rsi_timeout"
    # cycle k carries IPOC start + 4·(k+1): replies are suppressed from k = 99; the 20th late one stops RSI
    assert res["consecutive_late"] == 20 and 99 + 19 <= res["exit_cycle"] <= 99 + 22
    assert arm.server.counters.suppressed_replies == res["missing_replies"]


# --- stale, reconnect ------------------------------------------------------------------------------------
class OffsetClock(MonotonicClock):
    offset_ns = 0

    def now_ns(self):
        return time.monotonic_ns() + self.offset_ns


def test_stopped_stream_is_stale_within_one_cycle_budget_then_lost():
    clock = OffsetClock()
    arm = _arm(lost_after_s=0.1, clock=clock)
    emu = ThreadEmu(port=arm.port, seconds=3.0, stop_at=60)
    try:
        arm.activate()
        res_wait = time.monotonic() + 5
        while emu.th.is_alive() and time.monotonic() < res_wait:
            s = arm.wait_state(0.05)
            if s.status is Status.OK:
                arm.write(JointCommand(s.t_ns, s.q))
        emu.result()
        last = arm._state
        assert arm.stale_after_s == pytest.approx(0.008)  # one 4 ms cycle + the one-cycle reply deadline
        b = int(arm.stale_after_s * 1e9)
        # OK 0.5 ms before the bound (the read itself takes time after the clock is set: a 10 µs margin failed once
        # in the full suite), STALE just after it, LOST after lost_after_s
        for age, want in ((b - 500_000, Status.OK), (b + 10_000, Status.STALE), (int(0.1e9) + 10_000, Status.LOST)):
            clock.offset_ns = last.t_ns + age - time.monotonic_ns()
            st = arm.read()
            assert st.status is want and st.seq == last.seq
        clock.offset_ns = 0
        assert arm.read().status is Status.LOST
    finally:
        arm.close()


def test_new_ipoc_stream_after_restart_relatches_the_start_pose():
    arm = _arm(lost_after_s=0.05)
    emu = ThreadEmu(port=arm.port, seconds=1.2, stop_at=100, restart_after_s=0.15, restart_offset_deg=1.5)
    try:
        arm.activate()
        stream(arm, 1.5, offset_deg=[2.0, 0, 0, 0, 0, 0])
        res = emu.result()
        st = arm.stats()
    finally:
        arm.close()
    assert res["restarts"] == 1 and st["stream_epoch"] == 2 and st["stream_starts"] == 2
    assert np.allclose(arm.start_deg, res["start_deg"])  # the new stream's start pose (old + 1.5 deg)
    assert res["max_ak_deg"][0] == pytest.approx(2.0, abs=1e-6)  # relative to the new start, not the old one
    assert res["validation_failures"] == 0 and st["missed"] == 0


# --- configuration errors --------------------------------------------------------------------------------
def test_configuration_errors_name_the_setting():
    with pytest.raises(ValueError, match="sen_type"):
        RSIArm(port=0, sen_type="Im Free<")
    with pytest.raises(ValueError, match="corr_lower_deg"):
        RSIArm(port=0, corr_lower_deg=5, corr_upper_deg=1)
    with pytest.raises(ValueError, match="corr_upper_deg"):
        RSIArm(port=0, corr_upper_deg=[1, 2])
    with pytest.raises(ValueError, match="ipoc_step"):
        RSIArm(port=0, ipoc_step=0)
    with pytest.raises(ValueError, match="host"):
        RSIArm(host="127.0.0")
    with pytest.raises(ValueError, match="period_s"):
        RSIArm(port=0, period_s=0)
    a = _arm()
    try:
        b = RSIArm(port=a.port)
        with pytest.raises(ValueError, match="port"):
            b.configure()
        assert b.state is LifecycleState.ERROR
    finally:
        a.close()


# --- pauses inside a stream (issue 8 §1) ----------------------------------------------------------------
def _cmd_deg(n):
    """The n-th commanded correction [deg]: a smooth swing on A1, a ramp on A2 (which makes every command
    unique, so a correction on the wire can be traced back to the command it came from)."""
    return np.array([2.0 * math.sin(2 * math.pi * n / 400), 0.001 * n, 0.0, 0.0, 0.0, 0.0])


@pytest.mark.parametrize("pause_s,ipoc_by_clock", [(0.15, False), (1.0, True)])
def test_pause_inside_a_stream_answers_with_the_last_correction_never_zero(pause_s, ipoc_by_clock):
    """A pause longer than ``lost_after_s`` inside one stream (same source, IPOC still counting, by one step
    or by the cycles the pause lasted) must not reset the correction: every AK on the wire is one the
    application commanded, in order, and across the pause it continues from the last one."""
    arm = _arm(lost_after_s=0.1)
    k_pause, ipoc0, step = 150, 1_000_000, 4
    # (the controller's Timeout is lifted: late packets of a loaded machine are not what this test is about)
    emu = EmulatorProcess(RSIEmulator, port=arm.port, seconds=1.6 + pause_s, ipoc_start=ipoc0, ipoc_step=step,
                          faults=FaultPlan(delay={k_pause: pause_s}), ipoc_by_clock=ipoc_by_clock, seed=5,
                          timeout=10**9)
    written, statuses = [], []
    try:
        arm.activate()
        start = np.radians(arm.start_deg)
        t_end = time.monotonic() + 1.6 + pause_s + 1.0
        while time.monotonic() < t_end:
            s = arm.wait_state(0.05)
            statuses.append(s.status)
            if s.status is not Status.OK:
                continue  # the application holds: it writes nothing on stale state
            n = len(written)
            if arm.write(JointCommand(s.t_ns, start + np.radians(_cmd_deg(n)))):
                written.append(n)
        res = emu.result()
        st = arm.stats()
    finally:
        arm.close()
        emu.kill()
    assert res["validation_failures"] == 0, res["failures"]
    assert res["injected"]["delay"] == 1 and res["exit_reason"] is None
    # the pause was one: longer than lost_after_s, the state went LOST meanwhile, and it stayed one stream
    assert st["silences"] >= 1 and Status.LOST in statuses
    assert st["stream_starts"] == 1 and st["stream_epoch"] == 1 and st["streams_lost"] == 0
    trace = res["ak_trace"]
    ipocs = [k for k, _ in trace]
    if ipoc_by_clock:  # IPOC counted through the pause: the driver saw the missed cycles, same stream
        assert max(b - a for a, b in zip(ipocs, ipocs[1:])) >= step * 0.8 * pause_s / 0.004
    # every correction on the wire maps to a command, and the command index never goes back
    idx = []
    for _, ak in trace:
        n = int(round(ak[1] / 0.001))
        assert 0 <= n < len(written) + 1
        assert np.allclose(ak, _cmd_deg(n), atol=2e-6), (ak, n)  # a commanded value (0 = before any write)
        idx.append(n)
    assert all(b >= a for a, b in zip(idx, idx[1:])), "a correction went back to an older one"
    # across the pause: the reply after it continues from the one before (the next command at most, or two
    # if the application was late on a loaded machine), never a reset to the start pose
    i = int(np.argmax(np.diff(ipocs))) if ipoc_by_clock else ipocs.index(ipoc0 + step * (k_pause + 1))
    before, after = np.array(trace[i - 1][1]), np.array(trace[i][1])
    max_cmd_step = max(float(np.max(np.abs(_cmd_deg(n + 1) - _cmd_deg(n)))) for n in range(len(written)))
    assert idx[i - 1] > 100 and abs(before[0]) > 0.5  # a sizeable correction was on when the pause began
    assert 0 <= idx[i] - idx[i - 1] <= 3
    assert np.max(np.abs(after - before)) <= 3 * max_cmd_step + 2e-6
    print(f"\nRSI pause {pause_s * 1e3:.0f} ms: AK before {before[:2]}, after {after[:2]} (command index "
          f"{idx[i - 1]} -> {idx[i]}), max commanded step {max_cmd_step:.4f} deg, driver missed {st['missed']}")


def test_emulator_holdon_keeps_missing_axes_and_aspos_is_the_start_setpoint():
    emu = RSIEmulator(port=1, seconds=1, start_deg=(10, 20, 30, 40, 50, 60), tau_s=0.004)
    t = time.monotonic_ns()

    def reply(key, body):
        emu._sent_t[key] = t
        emu._handle_reply(memoryview(b'<Sen Type="ImFree">' + body + b"<IPOC>%d</IPOC></Sen>" % key), t + 1000)

    k1, p1 = emu.build(0)
    reply(k1, b'<AK A1="1.5" A2="-2" A3="0.25" A4="0" A5="0" A6="3"/>')
    assert emu.ak == [1.5, -2.0, 0.25, 0.0, 0.0, 3.0]
    k2, p2 = emu.build(1)
    reply(k2, b'<AK A1="1.0" A6="2.0"/>')  # A2..A5 missing: HOLDON keeps them
    assert emu.ak == [1.0, -2.0, 0.25, 0.0, 0.0, 2.0]
    k3, p3 = emu.build(2)
    reply(k3, b"")  # no AK at all: every axis kept
    assert emu.ak == [1.0, -2.0, 0.25, 0.0, 0.0, 2.0]
    assert emu.stats["validation_failures"] == 0 and emu.stats["applied"] == 3
    # ASPos stays the set-point at RSI start while AIPos follows start + AK
    for pkt in (p1, p2, p3):
        assert parse_rob(pkt).aspos_deg == [10.0, 20.0, 30.0, 40.0, 50.0, 60.0]
    assert parse_rob(emu.build(3)[1]).aipos_deg[0] > 10.5
    # without HOLDON a missing axis falls back to 0; a missing AK axis is malformed for the strict parser
    emu2 = RSIEmulator(port=1, seconds=1, holdon=False)
    k, _ = emu2.build(0)
    emu2._sent_t[k] = t
    emu2._handle_reply(memoryview(b'<Sen Type="ImFree"><AK A1="1.0" A2="2"/><IPOC>%d</IPOC></Sen>' % k), t)
    assert emu2.ak == [1.0, 2.0, 0.0, 0.0, 0.0, 0.0]
    with pytest.raises(Malformed):
        parse_sen(b'<Sen Type="ImFree"><AK A1="1.0"/><IPOC>1</IPOC></Sen>')
    assert parse_sen(b'<Sen Type="ImFree"><AK A1="1.0"/><IPOC>1</IPOC></Sen>', partial=True)[1] == [
        1.0, None, None, None, None, None]


def test_same_source_restart_with_a_new_start_pose_is_a_new_stream():
    """After a silence, packets from the same source with another ASPos (a new RSI start on the same socket)
    re-latch the start pose; the same ASPos continues the stream."""
    h = Harness(RSIArm(port=0, lost_after_s=0.05))
    arm = h.arm

    def rob(ipoc, aspos):
        return (_ROBT % ((*aspos,) * 2 + (ipoc,))).encode()

    try:
        for i in range(5):
            h.feed(rob(100 + i, (1, 2, 3, 4, 5, 6)))
        assert arm.stream_epoch == 1 and np.allclose(arm.start_deg, [1, 2, 3, 4, 5, 6])
        h.t += int(0.2e9)  # a pause: same start pose, IPOC on -> the same stream
        h.feed(rob(200, (1, 2, 3, 4, 5, 6)))
        assert arm.stream_epoch == 1 and arm.server.counters.silences == 1
        h.t += int(0.2e9)  # a pause, then another start pose: RSI was restarted
        h.feed(rob(300, (1, 2, 3, 4, 5, 7)))
        assert arm.stream_epoch == 2 and np.allclose(arm.start_deg, [1, 2, 3, 4, 5, 7])
        h.t += int(0.2e9)  # a pause, then an IPOC far in the past: a restarted sequence
        h.feed(rob(10, (1, 2, 3, 4, 5, 7)))
        c = arm.server.counters
        assert arm.stream_epoch == 3 and c.stream_starts == 3 and c.streams_lost == 2 and c.too_old == 0
    finally:
        h.close()


_ROBT = ('<Rob Type="KUKA"><AIPos A1="%s" A2="%s" A3="%s" A4="%s" A5="%s" A6="%s"/>'
         '<ASPos A1="%s" A2="%s" A3="%s" A4="%s" A5="%s" A6="%s"/><IPOC>%d</IPOC></Rob>')
