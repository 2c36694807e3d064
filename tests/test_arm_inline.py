"""The inline responder of the arm drivers (``responder="inline"``): no driver thread, the reply computed by the
application's step in the thread that received the state (issue 9, the control process's reply path).

The emulated controllers run in their own processes and check every reply; behaviour only (the late-reply
figure of the two modes is in ``test_arm_late_replies.py``).
"""

import math
import threading
import time

import numpy as np
import pytest

from drivers.c4g import C4GArm
from drivers.emulators.c4g_emulator import DEFAULT_COUPLING, DEFAULT_TX, C4GEmulator, motor_from_joint
from drivers.emulators.rsi_emulator import RSIEmulator
from drivers.rsi import RSIArm
from drivers.udp_cyclic import EmulatorProcess, FaultPlan
from pbvic.interfaces import LifecycleState
from pbvic.runtime.processes.scheduler import DevicePacedLoop, Every
from pbvic.types import JointCommand, Status


def _c4g(**kw):
    arm = C4GArm(port=0, responder="inline", handshake_timeout_s=15, open_mode_timeout_s=15, **kw)
    arm.configure()
    return arm


def _after(seconds):
    t_end = time.monotonic() + seconds
    return lambda: time.monotonic() > t_end


class Wave:
    """A step: a slow sinusoid around the first OK state, a function of the state's sequence number (so the
    command each reply must carry is known per packet). Records the states and the commands."""

    def __init__(self, amp=0.01, period_cycles=2000):
        self.amp, self.w = amp, 2 * math.pi / period_cycles
        self.q0 = self.seq0 = None
        self.cmds = {}  # seq -> commanded q
        self.states = []  # (seq, q, status)
        self.threads = set()

    def q_of(self, seq):
        return self.q0 + self.amp * math.sin(self.w * (seq - self.seq0)) * np.ones(len(self.q0))

    def __call__(self, s):
        self.threads.add(threading.current_thread())
        self.states.append((s.seq, s.q, s.status))
        if s.status is not Status.OK:
            return None
        if self.q0 is None:
            self.q0, self.seq0 = s.q.copy(), s.seq
        q = self.q_of(s.seq)
        self.cmds[s.seq] = q
        return JointCommand(s.t_ns, q)


def test_c4g_inline_no_thread_each_reply_carries_the_command_of_its_own_state_close_leaves_open_mode():
    n_threads = threading.active_count()
    arm = _c4g()
    assert arm.server._thread is None and threading.active_count() == n_threads  # configure started nothing
    emu = EmulatorProcess(C4GEmulator, port=arm.port, seconds=4.0, seed=3)
    wave = Wave()
    try:
        arm.activate()  # the handshake, answered from this thread
        assert arm.commandable and arm.state is LifecycleState.ACTIVE and threading.active_count() == n_threads
        n = arm.serve(wave, _after(1.0))
        st = arm.stats()
        arm.close()  # the emulator still streams: the exit reply goes out from this thread too
        res = emu.result()
    finally:
        arm.close()
        emu.kill()
    assert wave.threads == {threading.current_thread()} and threading.active_count() == n_threads
    assert res["validation_failures"] == 0, res["failures"]
    assert n == st["steps"] == len(wave.states) > 300 and st["app_late"] == 0 and st["rejected_commands"] == 0
    assert all(status is Status.OK for _, _, status in wave.states)
    # the states are the controller's, exactly (as in thread mode)
    truth = dict(zip(res["truth_keys"], res["truth_q"]))
    assert max(float(np.max(np.abs(q - np.asarray(truth[seq])))) for seq, q, _ in wave.states) < 1e-6
    # every reply to a stepped packet carried the command the step computed from that packet's state
    keys = res["truth_keys"]
    matched = [(keys[k], tgt) for k, tgt, _ in res["command_trace"] if keys[k] in wave.cmds]
    assert len(matched) >= len(wave.cmds) - res["missing_replies"] > 300
    for seq, tgt in matched:
        want = motor_from_joint(wave.cmds[seq], DEFAULT_TX, DEFAULT_COUPLING)
        assert np.allclose(tgt, want, rtol=1e-6, atol=1e-6), seq
    # close(): status byte 1, the modes echoed, the last target held
    assert res["exit_reason"] == "exit" and res["drive_off_requests"] == 0
    x = res["exit_reply"]
    assert x["status"] == [1, 0, 0, 0] and x["modes"] == [4] * 6 and x["velocities"] == [0.0] * 6
    assert arm.state is LifecycleState.FINALIZED


def test_c4g_inline_close_after_a_pause_answers_the_queued_packets_and_leaves_open_mode():
    arm = _c4g()
    emu = EmulatorProcess(C4GEmulator, port=arm.port, seconds=4.0, seed=4)
    try:
        arm.activate()
        arm.serve(Wave(), _after(0.3))
        time.sleep(0.3)  # nobody answers: the controller's packets wait in the socket (longer than lost_after_s)
        queued = arm.server.pending()
        t0 = time.monotonic()
        arm.close()
        dt = time.monotonic() - t0
        res = emu.result()
    finally:
        arm.close()
        emu.kill()
    assert queued
    assert res["exit_reason"] == "exit" and res["exit_reply"]["status"] == [1, 0, 0, 0], res["exit_reason"]
    assert res["exit_reply"]["modes"] == [4] * 6 and res["drive_off_requests"] == 0
    assert res["validation_failures"] == 0, res["failures"]
    assert dt < arm.exit_timeout_s + 0.1


def test_c4g_inline_with_the_scheduler_loop_faults_counted_duplicates_answered_without_a_step():
    """``DevicePacedLoop.on_state`` wraps the step: the loop's statistics of the states the step saw; the work
    that must not delay the reply (here the loop's window, as a process publishes it) goes in ``after_reply``."""
    plan = FaultPlan(drop={150, 260}, duplicate={180, 330}, reorder={210, 400}, malformed={160, 300, 500},
                     truncated={190, 360}, steal={230, 430, 630})
    arm = _c4g()
    emu = EmulatorProcess(C4GEmulator, port=arm.port, seconds=1.2, faults=plan, seed=2)
    wave = Wave()
    silent = []
    stop = threading.Event()
    sent_at_step, sent_after, windows = {}, {}, []
    every = Every(0.2)

    def step(k, state):
        sent_at_step[state.seq] = arm.server.counters.replies_sent
        return wave(state)

    def after_reply(state):
        sent_after[state.seq] = arm.server.counters.replies_sent
        if every.due(time.monotonic_ns()):
            windows.append(loop.stats.take_window())

    def on_timeout(state):  # the controller went silent (its run ended): the step is not called meanwhile
        silent.append((arm.steps, state.status))
        if len(silent) == 3:
            stop.set()

    try:
        arm.activate()
        loop = DevicePacedLoop(None, arm.period_s, seq_delta=arm.delta)
        n = arm.serve(lambda s: loop.on_state(s, step), stop, timeout_s=0.05, on_timeout=on_timeout,
                      after_reply=after_reply)
        res = emu.result()
        c = arm.stats()
    finally:
        arm.close()
        emu.kill()
    inj = res["injected"]
    assert inj == {"drop": 2, "duplicate": 2, "reorder": 2, "delay": 0, "malformed": 3, "truncated": 2, "steal": 3}
    assert res["validation_failures"] == 0, res["failures"]
    assert c["malformed"] == inj["malformed"] + inj["truncated"] and c["foreign"] == inj["steal"]
    assert c["missed"] == inj["drop"] and c["duplicates"] == inj["duplicate"] and c["reordered"] == inj["reorder"]
    assert res["duplicate_replies"] == inj["duplicate"] and res["missing_replies"] == 0
    # a step per new state (a state that waited past a period behind a slow one is skipped, counted);
    # duplicates and late (reordered) packets answered without one
    assert n == c["steps"] == loop.k + loop.stats.skipped and len(wave.states) == loop.k == loop.stats.cycles
    assert len({seq for seq, _, _ in wave.states}) == loop.k
    # the loop counts the states its step never saw: the drops and the reordered ones (seen after a newer one)
    assert loop.stats.missed == inj["drop"] + inj["reorder"] and loop.restarts == 0
    snap = loop.stats.snapshot()
    assert snap["lateness_us"]["p50"] >= 0 and snap["compute_us"]["p50"] >= 0
    # after_reply: once per step, after that state's reply went out
    assert sent_at_step.keys() <= sent_after.keys() and len(sent_after) == n and len(sent_at_step) == loop.k
    assert all(sent_after[seq] == sent_at_step[seq] + 1 for seq in sent_at_step)
    assert len(windows) >= 2 and sum(w["cycles"] for w in windows) <= snap["cycles"] == loop.k
    # silence: on_timeout with the judged state, no step
    assert len(silent) == 3 and len({k for k, _ in silent}) == 1 and silent[0][0] == n
    assert all(status in (Status.STALE, Status.LOST) for _, status in silent)


def _overloaded_run(skip_after_s):
    """An inline C4G arm whose step costs 1.5 ms (a 1 ms cycle) for the states of the first second, then
    0.1 ms: ``(ages at step [ms] by sequence, skipped, emulator result)``."""
    arm = _c4g()
    emu = EmulatorProcess(C4GEmulator, port=arm.port, seconds=2.5, seed=6)
    wave, ages = Wave(), {}
    t_slow_end = []

    def step(k, s):
        now = time.monotonic_ns()
        ages[s.seq] = (now - s.t_ns) / 1e6
        if not t_slow_end:
            t_slow_end.append(now + 1_000_000_000)
        busy_until = now + (1_500_000 if now < t_slow_end[0] else 100_000)
        while time.monotonic_ns() < busy_until:  # CPU-bound, as the Python tick on a slow machine
            pass
        return wave(s)

    try:
        arm.activate()
        loop = DevicePacedLoop(None, arm.period_s, seq_delta=arm.delta, skip_after_s=skip_after_s)
        arm.serve(lambda s: loop.on_state(s, step), _after(3.0), timeout_s=0.05, on_timeout=lambda s: None)
        res = emu.result()
    finally:
        arm.close()
        emu.kill()
    return ages, loop.stats.skipped, res


def test_c4g_inline_a_step_slower_than_the_cycle_acts_on_fresh_states_and_the_backlog_never_grows():
    """A step that costs more than the cycle (the Python tick on a machine 2 x slower than usual): states
    queue in the socket. The paced loop skips a state that waited past a period (the newer one is queued
    behind it; the driver answers it at once with the held command), so every state the step sees is at
    most a period old and the loop is fresh again as soon as the step is fast again. The old policy (step
    every state) acted on states that only grew older: 50 ms, the safety supervisor's arm_max_age, within
    the first 100 slow cycles."""
    ages, skipped, res = _overloaded_run(None)
    assert res["missing_replies"] == 0 and res["validation_failures"] == 0, res["failures"]
    assert skipped > 100  # about every other state while a step took 1.5 cycles
    assert max(ages.values()) < 1.0 + 2.0  # the period, and the step's own start-up
    after = [a for seq, a in sorted(ages.items())[-200:]]  # the step fast again: the queue is empty
    assert float(np.median(after)) < 0.5, after
    ages_old, skipped_old, res_old = _overloaded_run(10.0)  # the old policy, for contrast
    assert skipped_old == 0 and max(ages_old.values()) > 50.0


def test_c4g_inline_step_exception_propagates_after_its_reply_serve_again_close_leaves_open_mode():
    arm = _c4g()
    emu = EmulatorProcess(C4GEmulator, port=arm.port, seconds=4.0, seed=5)
    wave = Wave()
    seen = {}

    def step(s):
        cmd = wave(s)
        if len(wave.states) == 100:
            seen["sent"] = arm.server.counters.replies_sent
            raise ZeroDivisionError("the controller's bug")
        return cmd

    try:
        arm.activate()
        with pytest.raises(ZeroDivisionError, match="controller's bug"):
            arm.serve(step, _after(10.0))
        sent = arm.server.counters.replies_sent
        assert arm.state is LifecycleState.ACTIVE and arm.steps == 100
        # serve again (the arm is still active); an exception of after_reply propagates too
        calls = []

        def after_reply(state):
            calls.append(state.seq)
            if len(calls) == 10:
                raise KeyError("publisher")

        with pytest.raises(KeyError, match="publisher"):
            arm.serve(wave, _after(10.0), after_reply=after_reply)
        assert arm.steps == 110 and len(calls) == 10
        with pytest.raises(TypeError, match="after_reply"):
            arm.serve(wave, _after(0.1), after_reply=3)
        arm.close()
        res = emu.result()
    finally:
        arm.close()
        emu.kill()
    assert sent == seen["sent"] + 1  # that packet was answered (with the last command) before the raise
    assert res["exit_reason"] == "exit" and res["exit_reply"]["status"] == [1, 0, 0, 0]
    assert res["validation_failures"] == 0, res["failures"]


def test_c4g_inline_controller_504_the_step_sees_the_end_no_drive_off():
    arm = _c4g()
    emu = EmulatorProcess(C4GEmulator, port=arm.port, seconds=3.0, controller_exit_at=400)
    wave = Wave()
    stop = threading.Event()
    try:
        arm.activate()
        arm.serve(wave, stop, on_timeout=lambda s: stop.set())  # until the controller stopped sending
        res = emu.result()
        assert arm.state is LifecycleState.INACTIVE and arm.error is None and arm.fault is None
        assert arm.session_ended and not arm.commandable
        st = arm.stats()
    finally:
        arm.close()
        emu.kill()
    assert res["exit_reason"] == "controller_exit" and res["validation_failures"] == 0, res["failures"]
    assert res["drive_off_requests"] == 0 and res["exit_status_seen"] == 0 and st["exit_replies"] == 0
    assert res["applied"] > 300 and res["missing_replies"] == 0
    # the step saw the states after the end too; their commands were not used
    assert st["rejected_commands"] >= 4 and st["steps"] == len(wave.states)


def test_rsi_inline_each_reply_carries_the_correction_of_its_own_state():
    n_threads = threading.active_count()
    arm = RSIArm(port=0, responder="inline", connect_timeout_s=15, ipoc_step=4)
    arm.configure()
    emu = EmulatorProcess(RSIEmulator, port=arm.port, seconds=1.5, seed=6)
    cmds = {}
    stop = threading.Event()

    def step(s):
        assert threading.active_count() == n_threads
        start = np.radians(arm.start_deg)
        q = start + np.radians(0.5) * math.sin(2 * math.pi * (s.seq - 1_000_000) / 4000.0)
        cmds[s.seq] = np.degrees(q) - arm.start_deg
        return JointCommand(s.t_ns, q)

    try:
        arm.activate()
        assert arm.server._thread is None and arm.start_deg is not None
        n = arm.serve(step, stop, on_timeout=lambda s: stop.set())
        res = emu.result()
        st = arm.stats()
    finally:
        arm.close()
        emu.kill()
    assert res["validation_failures"] == 0 and res["missing_replies"] == 0, res["failures"]
    assert n == st["steps"] > 250 and st["app_late"] == 0 and st["rejected_commands"] == 0
    got = [(ipoc, ak) for ipoc, ak in res["ak_trace"] if ipoc in cmds]
    assert len(got) == len(cmds)
    for ipoc, ak in got:
        assert np.allclose(ak, cmds[ipoc], rtol=0, atol=2e-6), ipoc  # printed with 6 decimals


def test_inline_settings_and_misuse_are_clear_errors():
    with pytest.raises(ValueError, match="responder"):
        C4GArm(port=0, responder="async")
    with pytest.raises(ValueError, match="responder"):
        RSIArm(port=0, responder=None)
    threaded = C4GArm(port=0)
    threaded.configure()
    try:
        with pytest.raises(RuntimeError, match="responder='inline'"):
            threaded.serve(lambda s: None, threading.Event())
    finally:
        threaded.close()
    arm = C4GArm(port=0, responder="inline", handshake_timeout_s=0.3)
    with pytest.raises(RuntimeError, match="configure"):
        arm.serve(lambda s: None, threading.Event())
    arm.configure()
    with pytest.raises(TypeError, match="step"):
        arm.serve(None, threading.Event())
    with pytest.raises(TypeError, match="stop"):
        arm.serve(lambda s: None, 5)
    t0 = time.monotonic()
    with pytest.raises(TimeoutError, match="handshake_timeout_s"):
        arm.activate()  # nobody talks: the same timeout and error as in thread mode
    assert time.monotonic() - t0 < 1.0
    arm.close()
    with pytest.raises(RuntimeError, match="close"):
        arm.serve(lambda s: None, threading.Event())
    rsi = RSIArm(port=0, responder="inline", connect_timeout_s=0.2)
    rsi.configure()
    try:
        with pytest.raises(TimeoutError, match="connect_timeout_s"):
            rsi.activate()
    finally:
        rsi.close()
