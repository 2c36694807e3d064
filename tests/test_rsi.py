"""KUKA RSI driver against the loopback RSI emulator (IPOC echo, corrections, late packets, Timeout, reconnect)."""

import math
import threading
import time

import numpy as np
import pytest

from drivers.emulators.rsi_emulator import EmulatorProcess, FaultPlan, RSIEmulator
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
        for age, want in ((b - 10_000, Status.OK), (b + 10_000, Status.STALE), (int(0.1e9) + 10_000, Status.LOST)):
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
