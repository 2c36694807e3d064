"""C4G Open driver against the loopback C4G emulator (handshake, mode 4 streaming, faults, exit, reconnect)."""

import math
import threading
import time

import numpy as np
import pytest

from drivers.c4g import (
    INIT_SIZE,
    MODE_EXIT,
    C4GArm,
    C4GFormats,
    C4GInit,
    decode_init,
    encode_init,
    transmission_matrix,
)
from drivers.emulators.c4g_emulator import (
    DEFAULT_COUPLING,
    DEFAULT_TX,
    C4GEmulator,
    EmulatorProcess,
    FaultPlan,
    joint_from_motor,
    motor_from_joint,
)
from pbvic.interfaces import LifecycleState, MonotonicClock
from pbvic.types import JointCommand, Status


class ThreadEmu:
    """The emulator in a thread of this process (cheap; for behaviour, not for timing figures)."""

    def __init__(self, **kw):
        self.emu = C4GEmulator(**kw)
        self.res = None
        self.th = threading.Thread(target=self._run, daemon=True)
        self.th.start()

    def _run(self):
        self.res = self.emu.run()

    def result(self, timeout_s=30):
        self.th.join(timeout_s)
        assert self.res is not None, "emulator did not finish"
        return self.res


def _arm(**kw):
    kw.setdefault("handshake_timeout_s", 15)
    kw.setdefault("open_mode_timeout_s", 15)
    arm = C4GArm(port=0, **kw)
    arm.configure()
    return arm


def stream(arm, seconds, amp=0.05, freq=0.5, slow=None, stop_on_bad=True, until_states=None):
    """Control loop: wait_state -> write a slow sinusoid around the first state, for ``seconds`` or until
    ``until_states`` states were answered, whichever comes first. Returns (seq, q) records."""
    rec = []
    q0 = t0 = None
    t_end = time.monotonic() + seconds
    i = 0
    while time.monotonic() < t_end and (until_states is None or len(rec) < until_states):
        s = arm.wait_state(0.05)
        if s.status is not Status.OK:
            if stop_on_bad and (s.status is not Status.STALE or not arm.active):
                break
            continue
        if not getattr(arm, "commandable", True):  # reconnecting: re-plan from the pose once commandable
            q0 = None
            continue
        if q0 is None:
            q0, t0 = s.q.copy(), s.t_ns
        rec.append((s.seq, s.q))
        if slow is not None and i in slow:
            time.sleep(slow[i])
        t = (time.monotonic_ns() - t0) * 1e-9  # the reference is a function of the time of the write
        arm.write(JointCommand(s.t_ns, q0 + amp * math.sin(2 * math.pi * freq * t) * np.ones(arm.n_joints)))
        i += 1
    return rec


def check_truth(rec, res, atol=1e-6):
    truth = dict(zip(res["truth_keys"], res["truth_q"]))
    assert len(rec) > 0
    err = max(float(np.max(np.abs(q - np.asarray(truth[seq])))) for seq, q in rec)
    assert err < atol, err
    return err


# --- codec -------------------------------------------------------------------------------------------------
def test_init_packet_roundtrip_both_byte_orders():
    amap = np.full((4, 10), 0xFF)
    amap[0, :6] = range(6)
    tx = np.zeros((4, 10))
    tx[0, :6] = DEFAULT_TX
    for bo in ("little", "big"):
        f = C4GFormats(bo)
        raw = encode_init(C4GInit(n_open=6, sample_time_ms=2, open_axes_map=amap, tx_rate=tx), f)
        assert len(raw) == INIT_SIZE
        back = decode_init(raw, f)
        assert back.sample_time_ms == 2 and back.n_open == 6 and back.arm_axes(1) == [(j, j) for j in range(6)]
        assert np.allclose(back.tx_rate[0, :6], DEFAULT_TX)
    with pytest.raises(ValueError, match="byte_order"):
        C4GFormats("middle")
    with pytest.raises(ValueError, match="byte_order"):
        C4GArm(port=0, byte_order="pdp")


def test_transmission_matrix_matches_the_emulators_explicit_formulas():
    rng = np.random.default_rng(3)
    kin = [0, 0, 0, *DEFAULT_COUPLING]
    M = transmission_matrix(list(range(6)), DEFAULT_TX, kin)
    for _ in range(20):
        q = rng.uniform(-3, 3, 6)
        assert np.allclose(M @ q, motor_from_joint(q, DEFAULT_TX, DEFAULT_COUPLING), rtol=0, atol=1e-12)
        assert np.allclose(np.linalg.solve(M, M @ q), joint_from_motor(M @ q, DEFAULT_TX, DEFAULT_COUPLING))


# --- 5 s streaming (the one long run) ----------------------------------------------------------------
def test_streams_5s_at_1khz_exact_conversion_every_cycle_answered_and_clean_exit():
    arm = _arm()
    emu = EmulatorProcess(C4GEmulator, port=arm.port, seconds=14.0, seed=1)
    try:
        arm.activate()
        assert arm._all_mode4 and arm.period_s == 0.001
        # 5000 cycles (5 s at 1 kHz), given up to 10 s: a stall of the shared machine (CI saw one of 0.23 s)
        # delays the emulator's cycles; it is not what this test is about
        rec = stream(arm, 10.0, until_states=5000)
        st = arm.stats()
        arm.close()  # emulator still streaming: status byte EXIT_FROM_OPEN (modes echoed) must reach it
        res = emu.result()
    finally:
        arm.close()
        emu.kill()
    loss = st["missed"] / res["cycles"]
    print(f"\nC4G 5 s: cycles {res['cycles']}, states {len(rec)}, driver missed {st['missed']}, loss {loss:.4%}, "
          f"emulator latency {res.get('latency_us')}, late {res['late_replies']}, app_late {st['app_late']}")
    assert len(rec) == 5000 and res["cycles"] >= 5000 and len(rec) >= 0.9 * (res["cycles"] - 100)
    assert loss < 0.005
    # every emulated cycle answered (exit replies included), nothing invalid in any reply
    assert res["missing_replies"] == 0 and res["replies"] == res["cycles"]
    assert res["validation_failures"] == 0, res["failures"]
    # the staggered 0 -> 4 switch was waited for: the first real command came after the last axis switched
    assert res["first_command_k"] is not None and res["first_command_k"] >= res["all_mode4_k"]
    assert res["exit_reason"] == "exit" and res["exit_status_seen"] >= 1 and st["exit_replies"] == 0
    check_truth(rec, res)


# --- exact fault accounting ------------------------------------------------------------------------
def test_loss_duplicates_reordering_malformed_and_stealing_counted_exactly():
    plan = FaultPlan(drop={150, 260}, duplicate={180, 330}, reorder={210, 400}, malformed={160, 300, 500},
                     truncated={190, 360}, steal={230, 430, 630}, delay={470: 0.004})
    arm = _arm()
    emu = EmulatorProcess(C4GEmulator, port=arm.port, seconds=1.2, faults=plan, seed=2)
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
    assert c["missed"] == inj["drop"]
    assert c["duplicates"] == inj["duplicate"] and c["reordered"] == inj["reorder"] and c["too_old"] == 0
    assert c["malformed"] == inj["malformed"] + inj["truncated"]
    assert c["foreign"] == inj["steal"]
    assert res["duplicate_replies"] == inj["duplicate"] and res["missing_replies"] == 0
    assert res["validation_failures"] == 0, res["failures"]
    assert arm.counters.lost == 2 and arm.counters.duplicates == 4 and arm.counters.dropped_malformed == 5
    check_truth(rec, res)


def test_late_replies_counted_the_same_on_both_sides_2ms_cycle():
    arm = _arm()
    delayed = {300, 400, 500, 600, 700}
    suppressed = {350, 650}
    arm.server.reply_delay_fn = lambda seq: 0.0025 if seq in delayed else (math.inf if seq in suppressed else 0.0)
    emu = EmulatorProcess(C4GEmulator, port=arm.port, seconds=2.0, sample_time_ms=2, seed=3)
    try:
        arm.activate()
        assert arm.period_s == 0.002
        stream(arm, 4.0)
        res = emu.result()
        c = arm.stats()
    finally:
        arm.close()
        emu.kill()
    assert c["suppressed_replies"] == 2 and res["missing_replies"] == 2
    # the same replies are late on both sides: every injected one on each side, and every reply the driver
    # sent late was also late at the emulator (natural lateness under load may add more on the emulator side,
    # its measurement includes the loopback transit)
    # (the emulator times cyclic packets only: the handshake's sequence numbers 1..12 are left out; the kernel
    # stamp shows the driver's first answers late now and then, when the thread was slow to take them up)
    drv_all, emu_late = set(arm.server.late_seqs), set(res["late_keys"])
    drv = {s for s in drv_all if s > 12}
    assert delayed <= drv and delayed <= emu_late
    assert drv <= emu_late, drv - emu_late
    assert c["late_replies"] == len(drv_all) and res["late_replies"] == len(emu_late)
    assert res["validation_failures"] == 0, res["failures"]


def test_slow_application_is_answered_with_the_held_command_and_counted():
    arm = _arm()
    emu = EmulatorProcess(C4GEmulator, port=arm.port, seconds=1.5, seed=4)
    try:
        arm.activate()
        stream(arm, 3.0, slow={200: 0.08, 400: 0.08, 600: 0.08})
        res = emu.result()
    finally:
        arm.close()
        emu.kill()
    assert arm.app_late >= 3
    assert res["missing_replies"] == 0 and res["replies"] == res["cycles"]
    # the responder answered without the application: no reply waited for the 80 ms naps
    assert arm.server.counters.max_latency_ns < 0.04e9
    assert res["validation_failures"] == 0, res["failures"]


def test_a_backlog_behind_a_stalled_receive_thread_is_answered_at_once_and_drains():
    """A stall of the receive thread (a GC pause, another thread holding the GIL) leaves datagrams queued in
    the socket; the application, which rightly does not command from stale states, does not write for them.
    Waiting the full ``app_wait_s`` for each queued one again would keep the driver a backlog behind the
    controller for good (seen on a slow machine: every state 90 ms old, no command ever written)."""
    arm = _arm(app_wait_s=0.0008)  # most of the 1 ms cycle: the old wait would drain 0.2 ms per cycle
    arm.server.reply_delay_fn = lambda seq: 0.06 if seq == 300 else 0.0
    emu = EmulatorProcess(C4GEmulator, port=arm.port, seconds=2.0, seed=5)
    fresh_after = []
    try:
        arm.activate()
        t_end = time.monotonic() + 4.0
        while time.monotonic() < t_end:
            s = arm.wait_state(0.05)
            if s.status is Status.OK:  # a controller commands from fresh states only
                arm.write(JointCommand(s.t_ns, s.q))
                if s.seq > 301:
                    fresh_after.append(s.seq)
            elif not arm.active:
                break
        res = emu.result()
    finally:
        arm.close()
        emu.kill()
    assert fresh_after, "no fresh state after the stall"
    # ~60 datagrams queued behind the 60 ms stall; they are answered at once, so the states are fresh again
    # a few cycles after the queue (43 on a machine 4 x slower than usual; with the old wait ~300 cycles
    # later, and on that slow machine never)
    assert fresh_after[0] < 301 + 60 + 100, fresh_after[0]
    assert res["missing_replies"] == 0 and res["validation_failures"] == 0, res["failures"]


# --- faults end open mode ----------------------------------------------------------------------------
@pytest.mark.parametrize(
    "knob,reason,emu_reason",
    [
        ({"following_fault_at": (300, 2, 5.0)}, "following error", "following_error"),
        ({"drive_off_at": 300}, "drives off", "drive_off"),
        ({"leave_open_at": 300}, "left open mode", "left_open_mode"),
    ],
)
def test_faults_fail_the_driver_and_leave_open_mode(knob, reason, emu_reason):
    arm = _arm()
    emu = ThreadEmu(port=arm.port, seconds=3.0, **knob)
    try:
        arm.activate()
        stream(arm, 3.0)
        res = emu.result()
        assert arm.state is LifecycleState.ERROR and reason in arm.error
        assert arm.read().status is Status.ERROR
        assert not arm.write(JointCommand(0, np.zeros(6)))
    finally:
        arm.close()
    assert res["exit_reason"] == emu_reason
    if emu_reason != "left_open_mode":
        assert res["exit_status_seen"] >= 1 and res["exit_cycle"] >= 300


def test_strict_controller_leaves_open_mode_on_a_missing_reply_and_the_driver_reports_lost():
    arm = _arm(lost_after_s=0.05)
    arm.server.reply_delay_fn = lambda seq: math.inf if seq == 400 else 0.0
    # strict policy, with a generous deadline of its own so that only the suppressed reply trips it
    emu = ThreadEmu(port=arm.port, seconds=3.0, strict=True, deadline_s=0.05)
    try:
        arm.activate()
        stream(arm, 3.0)
        res = emu.result()
        time.sleep(0.06)
        assert arm.read().status is Status.LOST
    finally:
        arm.close()
    assert res["exit_reason"] == "missing_reply" and res["exit_cycle"] >= 400 - 13


# --- stale, reconnect ---------------------------------------------------------------------------------
class OffsetClock(MonotonicClock):
    """The monotonic clock plus an offset the test moves forward (the arrival stamps stay real)."""

    offset_ns = 0

    def now_ns(self):
        return time.monotonic_ns() + self.offset_ns


def test_stopped_stream_is_stale_within_one_cycle_budget_then_lost():
    clock = OffsetClock()
    arm = _arm(lost_after_s=0.08, clock=clock)
    emu = ThreadEmu(port=arm.port, seconds=3.0, stop_at=200)
    try:
        arm.activate()
        n0 = arm.server.counters.received
        while arm.server.counters.received < n0 + 200 and emu.th.is_alive():
            s = arm.wait_state(0.05)
            if s.status is Status.OK:
                arm.write(JointCommand(s.t_ns, s.q))
        emu.result()
        last = arm._state
        assert arm.stale_after_s == pytest.approx(0.003)  # one cycle + the 2 ms reply deadline
        budget = int(arm.stale_after_s * 1e9)
        # freeze "now" relative to the last arrival: OK up to the budget, STALE after it, LOST after lost_after;
        # the checks before a bound leave 0.5 ms for the read itself (a 10 µs margin failed once in the suite)
        for age, want in ((budget - 500_000, Status.OK), (budget + 10_000, Status.STALE),
                          (int(0.08e9) - 500_000, Status.STALE), (int(0.08e9) + 10_000, Status.LOST)):
            clock.offset_ns = last.t_ns + age - time.monotonic_ns()
            st = arm.read()
            assert st.status is want, (age, st.status)
            assert st.seq == last.seq and np.array_equal(st.q, last.q)  # the last sample, flagged
        clock.offset_ns = 0
        assert arm.read().status is Status.LOST  # really stopped
        assert arm.counters.stale_reads >= 4
    finally:
        arm.close()


def test_controller_restart_rehandshakes_and_resumes_commanding_after_mode4():
    arm = _arm(lost_after_s=0.05)
    emu = ThreadEmu(port=arm.port, seconds=1.3, stop_at=300, restart_after_s=0.2, mode_switch_at=30)
    try:
        arm.activate()
        rec = stream(arm, 1.6, stop_on_bad=False)
        res = emu.result()
        st = arm.stats()
    finally:
        arm.close()
    assert res["restarts"] == 1 and res["handshakes"] == 2 and st["handshakes"] == 2
    assert st["stream_starts"] == 2
    assert res["validation_failures"] == 0, res["failures"]  # no command while the axes were in mode 0
    seqs = [s for s, _ in rec]
    assert max(seqs) > 13 + 300 or len(rec) > 300 + 100  # states came again after the restart
    assert res["applied"] > 300


# --- configuration errors ----------------------------------------------------------------------------
def test_missing_transmission_data_is_a_clear_error_and_exits_open_mode():
    arm = _arm()
    emu = ThreadEmu(port=arm.port, seconds=2.0, init_override={"tx_rate": np.zeros((4, 10))})
    try:
        with pytest.raises(ValueError, match="tx_rate"):
            arm.activate()
        res = emu.result()
    finally:
        arm.close()
    assert res["exit_reason"] == "exit"


def test_tx_rate_override_and_bad_settings():
    # TxRate override: the emulator's init packet says 0, the configuration supplies the ratios
    arm = _arm(tx_rate=DEFAULT_TX)
    emu = ThreadEmu(port=arm.port, seconds=0.6, init_override={"tx_rate": np.zeros((4, 10))}, tx_rate=DEFAULT_TX)
    try:
        arm.activate()
        rec = stream(arm, 1.0)
        res = emu.result()
    finally:
        arm.close()
    check_truth(rec, res)
    with pytest.raises(ValueError, match="host"):
        C4GArm(host="192.168.0.300")
    with pytest.raises(ValueError, match="coupling"):
        C4GArm(port=0, coupling=(1, 2))
    with pytest.raises(ValueError, match="tx_rate"):
        C4GArm(port=0, tx_rate=[1, float("nan")])
    a = _arm()
    try:
        b = C4GArm(port=a.port)
        with pytest.raises(ValueError, match="port"):
            b.configure()
        assert b.state is LifecycleState.ERROR
        b.close()
    finally:
        a.close()


def test_big_endian_wire_is_configurable():
    arm = _arm(byte_order="big")
    emu = ThreadEmu(port=arm.port, seconds=0.6, byte_order="big")
    try:
        arm.activate()
        rec = stream(arm, 1.0)
        res = emu.result()
    finally:
        arm.close()
    assert res["validation_failures"] == 0, res["failures"]
    check_truth(rec, res)


def test_passive_freezing_is_echoed_and_streaming_resumes():
    arm = _arm()
    emu = ThreadEmu(port=arm.port, seconds=1.0, freeze_at=(300, 60, 502))
    try:
        arm.activate()
        rec = stream(arm, 2.0)
        res = emu.result()
    finally:
        arm.close()
    assert arm.fault is None and res["exit_reason"] is None  # no fault, no exit: freezing is not an error
    assert res["validation_failures"] == 0, res["failures"]
    assert res["first_command_k"] < 300 and res["applied"] > 600
    check_truth(rec, res)


def test_client_restart_init_packet_rehandshakes_on_the_same_socket():
    """After special mode 506 the init packet arrives directly (no sync, same source, no silence)."""
    arm = C4GArm(port=0)
    arm.server.open()
    sink = __import__("socket").socket(2, 2)
    sink.bind(("127.0.0.1", 0))
    emu = C4GEmulator(port=1, seconds=1, mode_switch_at=0, mode_stagger=0)
    fmt = C4GFormats("little")
    t = [10**9]

    def feed(pkt):
        arm.server._buf[: len(pkt)] = pkt
        t[0] += 10**6
        arm.server.handle(len(pkt), sink.getsockname(), t[0])

    try:
        for seq in range(1, 13):
            feed(emu.init_packet() if seq == 10 else fmt.header.pack(seq, 0, 0))
        emu.seq = 12
        for k in range(50):
            feed(emu.build(k)[1])
        assert arm._all_mode4 and arm.handshakes == 1
        feed(emu.init_packet())  # seq 10 again: restart, not an old packet
        c = arm.server.counters
        assert arm.handshakes == 2 and not arm._all_mode4 and c.too_old == 0 and c.missed == 0
        emu.new_stream()
        emu.seq = 10
        for k in range(50, 60):
            feed(emu.build(k)[1])
        assert arm._state.seq == 20 and c.missed == 0 and arm._all_mode4
    finally:
        arm.server.close()
        sink.close()


# --- leaving and ending open mode, the velocity unit (issue 8 §2) -----------------------------------------
def test_close_leaves_open_mode_with_status_byte_1_echoing_the_modes_never_504():
    arm = _arm()
    emu = EmulatorProcess(C4GEmulator, port=arm.port, seconds=3.0)
    try:
        arm.activate()
        stream(arm, 0.6, amp=0.01)  # slow: a long stall of this thread on the loaded machine is no jump
        tx_pos = arm._tx_pos.copy()
        arm.close()  # the emulator is still streaming
        res = emu.result()
    finally:
        arm.close()
        emu.kill()
    assert res["exit_reason"] == "exit" and res["validation_failures"] == 0, res["failures"]
    x = res["exit_reply"]
    assert x["status"] == [1, 0, 0, 0]  # EXIT_FROM_OPEN in arm 1's byte, nothing else
    assert x["modes"] == [4] * 6  # the received modes, echoed: no 504, no 505
    assert x["velocities"] == [0.0] * 6 and np.allclose(x["targets"], tx_pos, rtol=0, atol=1e-5)  # held
    assert res["drive_off_requests"] == 0


def test_close_before_mode4_echoes_mode_0():
    arm = _arm()
    emu = ThreadEmu(port=arm.port, seconds=3.0, mode_switch_at=10**6)
    try:
        t_end = time.monotonic() + 10
        while arm.server.counters.received < 100 and time.monotonic() < t_end:
            time.sleep(0.01)
        arm.close()
        res = emu.result()
    finally:
        arm.close()
    assert res["exit_reason"] == "exit" and res["validation_failures"] == 0, res["failures"]
    assert res["exit_reply"]["modes"] == [0] * 6 and res["exit_reply"]["status"][0] == 1


def test_controller_504_ends_the_session_cleanly_inactive_no_drive_off():
    arm = _arm()
    emu = EmulatorProcess(C4GEmulator, port=arm.port, seconds=3.0, controller_exit_at=400)
    try:
        arm.activate()
        rec = stream(arm, 1.5, amp=0.01, stop_on_bad=False)
        res = emu.result()
        assert arm.state is LifecycleState.INACTIVE and arm.error is None and arm.fault is None
        assert arm.session_ended and arm.sessions_ended == 1 and not arm.commandable
        assert not arm.write(JointCommand(0, np.zeros(6)))
        st = arm.stats()
    finally:
        arm.close()
        emu.kill()
    assert res["exit_reason"] == "controller_exit" and res["exit_cycle"] == 405
    assert res["validation_failures"] == 0, res["failures"]  # every 504 packet answered with its echo
    assert res["drive_off_requests"] == 0 and res["exit_status_seen"] == 0 and st["exit_replies"] == 0
    assert res["missing_replies"] == 0 and res["first_command_k"] < 400 and len(rec) > 50 and res["applied"] > 300
    assert arm.state is LifecycleState.FINALIZED


def _ramp(arm, seconds, w):
    """Command a constant joint velocity ``w`` [rad/s] from the first state, with dq: the target for the state
    of sequence number ``seq`` is ``q0 + w·(seq − seq0)·period``, whatever states the application missed."""
    dqs = []
    q0 = seq0 = None
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        s = arm.wait_state(0.05)
        if s.status is not Status.OK:
            continue  # a late read on the shared machine: the next state comes
        if q0 is None:
            q0, seq0 = s.q.copy(), s.seq
        arm.write(JointCommand(s.t_ns, q0 + w * (s.seq + 1 - seq0) * arm.period_s, w))
        dqs.append(np.asarray(s.dq))
    return dqs


@pytest.mark.parametrize("unit", ["rotations_per_sample", "rotations_per_second"])
def test_target_velocity_unit_default_is_gear_rotations_per_sample(unit):
    w = np.array([0.05, -0.025, 0.04, 0.075, -0.05, 0.06])  # rad/s (slow: a stall of this thread is no jump)
    kw = {} if unit == "rotations_per_sample" else {"velocity_unit": unit}
    arm = _arm(**kw)
    emu = EmulatorProcess(C4GEmulator, port=arm.port, seconds=1.5, velocity_unit=unit, mode_switch_at=5,
                          mode_stagger=2)
    try:
        arm.activate()
        assert arm.velocity_unit == unit
        dqs = _ramp(arm, 0.8, w)
        res = emu.result()
    finally:
        arm.close()
        emu.kill()
    assert res["validation_failures"] == 0, res["failures"]
    M = transmission_matrix(list(range(6)), DEFAULT_TX, [0, 0, 0, *DEFAULT_COUPLING])
    per = 0.001 if unit == "rotations_per_sample" else 1.0
    trace = res["command_trace"][20:]
    v = np.array([t[2] for t in trace])
    assert np.allclose(v, M @ w * per, rtol=1e-5, atol=0)  # targetVelocity on the wire, in the unit
    # and consistent with the targets: per sample, the velocity is the target's change from one sample to
    # the next (over the whole trace: a reply of a late application write holds one step back)
    k = np.array([t[0] for t in trace])
    p = np.array([t[1] for t in trace])
    moving = np.nonzero(np.any(p[1:] != p[:-1], axis=1))[0]  # the ramp (then the last target is held)
    a, b = moving[0], moving[-1] + 1
    assert k[b] - k[a] > 200
    step = (p[b] - p[a]) / (k[b] - k[a])
    assert np.allclose(step, M @ w * 0.001, rtol=0.02)
    # actualVelocity is read in the same unit: the joint velocity comes back in rad/s (within the jitter of
    # a loaded machine; the wrong unit would be off by a factor of 1000)
    assert np.allclose(np.median(dqs[-300:], axis=0), w, rtol=0.15)
    with pytest.raises(ValueError, match="velocity_unit"):
        C4GArm(port=0, velocity_unit="rev/s")


class LibC4gOpenLike:
    """A PC peer that does on the wire what libC4gOpen with its TestMode4 program does (PROTOCOLS.md §3.1;
    written independently of C4GArm): the start-up echo is the library's whole Tx buffer (732 bytes: header +
    20 axis records) with the stale bytes of earlier packets behind the header; the init packet is echoed;
    cyclic replies carry status 0 and functionality 0, every received mode echoed, zero targets in mode 0,
    and in mode 4 TestMode4's cosine (``amp_deg`` at ``freq_hz`` about the first actual position) with the
    target's change per sample as targetVelocity. After ``cycles`` commanded cycles of mode 4 (or ``max_seconds``
    of it, whichever first) it leaves open mode with the status byte of arm 1 set to 1; on 504 it stops without
    answering."""

    TX_SIZE = 12 + 36 * 20

    def __init__(self, cycles=5000, max_seconds=10.0, amp_deg=5.0, freq_hz=0.25):
        import socket

        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(2.0)
        self.port = self.sock.getsockname()[1]
        self.cycles, self.max_seconds, self.amp_deg, self.freq_hz = cycles, max_seconds, amp_deg, freq_hz
        self.fmt = C4GFormats("little")
        self.stats = {"sync_echoes": 0, "init_echoes": 0, "cycles": 0, "mode4_cycles": 0, "exit_sent": 0,
                      "mode4_s": 0.0}
        self.th = threading.Thread(target=self._run, daemon=True)

    def _echo(self, buf, n, addr):
        seq = self.fmt.seq.unpack_from(buf, 0)[0] + 1
        self.fmt.seq.pack_into(buf, 0, 1 if seq > 0x7FFF else seq)
        self.sock.sendto(bytes(buf[:n]), addr)

    def _run(self):
        import socket

        buf = bytearray(1200)
        try:
            n, addr = self.sock.recvfrom_into(buf)
            if n != INIT_SIZE:  # controller restart: 9 syncs, the init packet, 2 syncs
                for _ in range(9):
                    self._echo(buf, self.TX_SIZE, addr)
                    self.stats["sync_echoes"] += 1
                    n, addr = self.sock.recvfrom_into(buf)
            init = decode_init(bytes(buf[:INIT_SIZE]), self.fmt)
            self._echo(buf, INIT_SIZE, addr)
            self.stats["init_echoes"] += 1
            for _ in range(2):
                self.sock.recvfrom_into(buf)
                self._echo(buf, self.TX_SIZE, addr)
                self.stats["sync_echoes"] += 1
            n_open, dt = init.n_open, init.sample_time_ms * 1e-3
            amp = [init.tx_rate[0, j] * self.amp_deg / 360.0 for j in range(n_open)]
            size = 12 + 36 * n_open
            rx = bytearray(size)
            out = bytearray(size)
            counter, initial, prev, t_mode4, leaving = 0, None, [0.0] * n_open, None, False
            while True:
                n, addr = self.sock.recvfrom_into(rx)
                if n != size:
                    continue
                ax = [self.fmt.axis.unpack_from(rx, 12 + 36 * i) for i in range(n_open)]
                mode = ax[0][0]
                if mode == MODE_EXIT:
                    return
                seq = self.fmt.seq.unpack_from(rx, 0)[0] + 1
                out[:] = bytes(size)
                self.fmt.header.pack_into(out, 0, 1 if seq > 0x7FFF else seq, 0, 0)
                drive_on = rx[4] == 5
                if mode == 4 and t_mode4 is None:
                    t_mode4 = time.monotonic()
                if t_mode4 is not None and (self.stats["mode4_cycles"] >= self.cycles
                                            or time.monotonic() - t_mode4 > self.max_seconds):
                    out[4] = 1  # exitFromOpen(1)
                    leaving = True
                    self.stats["exit_sent"] += 1
                    self.stats["mode4_s"] = time.monotonic() - t_mode4
                if mode == 4 and initial is None:
                    initial = [a[3] for a in ax]
                    prev = list(initial)
                for i, a in enumerate(ax):
                    m = a[0]
                    if m == 4 and initial is not None:
                        tgt, vel = prev[i], 0.0
                        if drive_on:
                            om = 2 * math.pi * self.freq_hz * counter * dt
                            tgt = initial[i] + amp[i] * math.cos(om) - amp[i]
                            vel = tgt - prev[i]
                            prev[i] = tgt
                        self.fmt.axis.pack_into(out, 12 + 36 * i, m, tgt, vel, 0, 0, 0, 0, 0, 0)
                    else:
                        self.fmt.axis.pack_into(out, 12 + 36 * i, m, 0, 0, 0, 0, 0, 0, 0, 0)
                if mode == 4 and drive_on:
                    counter += 1
                    self.stats["mode4_cycles"] += 1
                self.sock.sendto(out, addr)
                self.stats["cycles"] += 1
                if leaving:
                    return
        except socket.timeout:
            return
        finally:
            self.sock.close()


def test_emulator_accepts_what_libc4gopen_sends_handshake_and_5s_of_mode4():
    pc = LibC4gOpenLike(cycles=5000, max_seconds=10.0)
    pc.th.start()
    emu = EmulatorProcess(C4GEmulator, port=pc.port, seconds=14.0, seed=6, record_truth=False)
    try:
        res = emu.result()
    finally:
        emu.kill()
        pc.th.join(5)
    print(f"\nlibC4gOpen-like PC: {pc.stats}; emulator: cycles {res['cycles']}, applied {res['applied']}, late "
          f"{res['late_replies']}, latency {res.get('latency_us')}")
    assert pc.stats["sync_echoes"] == 11 and pc.stats["init_echoes"] == 1 and res["handshakes"] == 1
    # 5000 commanded cycles of mode 4 (5 s at 1 kHz), given up to 10 s: a stall of the shared machine makes the
    # controller resynchronise, which is not what this test is about
    assert pc.stats["mode4_cycles"] >= 5000, pc.stats
    assert res["validation_failures"] == 0, res["failures"]  # no reply flagged in 5 s of streaming
    assert res["exit_reason"] == "exit" and res["exit_reply"]["status"][0] == 1
    assert res["applied"] >= pc.stats["mode4_cycles"] - 5 and res["first_command_k"] is not None


def test_emulator_flags_a_504_from_the_pc_and_accepts_zero_targets_in_mode_0():
    fmt = C4GFormats("little")
    emu = C4GEmulator(port=1, seconds=1, mode_switch_at=10**6)
    emu.seq = 12

    def reply(mode, target):
        key, pkt = emu.build(len(emu._modes_at))
        out = bytearray(pkt)
        fmt.seq.pack_into(out, 0, key + 1)
        out[4:12] = bytes(8)
        for i in range(6):
            v = list(fmt.axis.unpack_from(pkt, 12 + 36 * i))
            fmt.axis.pack_into(out, 12 + 36 * i, mode, v[1] if target == "echo" else target, 0, 0, 0, 0, 0, 0, 0)
        emu._sent_t[key] = time.monotonic_ns()
        emu._handle_reply(memoryview(bytes(out)), time.monotonic_ns())

    reply(0, "echo")
    reply(0, 0.0)  # libC4gOpen's reset Tx packet
    assert emu.stats["validation_failures"] == 0
    reply(0, 1.234)  # a command while the axis is in mode 0
    assert emu.stats["failures"] == {"command_in_mode0": 1}
    reply(MODE_EXIT, "echo")  # 504 is the controller's mode
    assert emu.stats["failures"]["exit_mode_from_pc"] == 1 and emu.stats["exit_reason"] == "exit"


def test_controller_restart_during_the_handshake_rehandshakes():
    """A restart before the first cyclic packet: its syncs and init (seq 10 again) arrive right after the
    aborted handshake's, without a silence; the new init must still be taken."""
    arm = C4GArm(port=0)
    arm.server.open()
    sink = __import__("socket").socket(2, 2)
    sink.bind(("127.0.0.1", 0))
    emu = C4GEmulator(port=1, seconds=1, mode_switch_at=0, mode_stagger=0)
    fmt = C4GFormats("little")
    t = [10**9]

    def feed(pkt):
        arm.server._buf[: len(pkt)] = pkt
        t[0] += 10**6
        arm.server.handle(len(pkt), sink.getsockname(), t[0])

    try:
        for seq in range(1, 13):
            feed(emu.init_packet() if seq == 10 else fmt.header.pack(seq, 0, 0))
        feed(fmt.header.pack(1, 0, 0))  # restart: sync 1 again, no cyclic packet in between
        assert arm.handshakes == 1
        for seq in range(2, 13):
            feed(emu.init_packet() if seq == 10 else fmt.header.pack(seq, 0, 0))
        assert arm.handshakes == 2 and arm._phase == 1
        emu.seq = 12
        for k in range(30):
            feed(emu.build(k)[1])
        assert arm._all_mode4 and arm._state.seq == 42 and arm.server.counters.malformed == 0
    finally:
        arm.server.close()
        sink.close()
