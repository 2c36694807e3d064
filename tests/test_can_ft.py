"""CanFTSensor (ATI Net CANbus OEM) against its emulator on python-can's in-process ``virtual`` bus."""

from __future__ import annotations

import itertools
import threading
import time

import numpy as np
import pytest

from drivers.can_ft import CanFTSensor, OemGaugeAssembler, frame_bits, required_bitrate
from drivers.emulators.can_ft_emulator import CanFTEmulator, CanFTFaults
from pbvic.interfaces import LifecycleState
from pbvic.types import Status

from conftest import check_stale_within_one_cycle, first_stale_read, wait_until

_ids = itertools.count()


@pytest.fixture
def channel(request):
    return f"test-canft-{request.node.name}-{next(_ids)}"


@pytest.fixture
def emulators():
    made = []

    def make(channel, **kw):
        e = CanFTEmulator(channel, **kw).start()
        made.append(e)
        return e

    yield make
    for e in made:
        e.stop()


@pytest.fixture
def sensors():
    made = []

    def make(channel, **kw):
        s = CanFTSensor(interface="virtual", channel=channel, **kw)
        made.append(s)
        return s

    yield make
    for s in made:
        s.close()


def reading(s, pred):
    """``pred`` after a ``read()`` (in ``poll="read"`` mode each read takes the replies and sends a request)."""
    return lambda: (s.read(), pred())[1]


def test_bus_budget_arithmetic():
    assert frame_bits(0, False) == 47 and frame_bits(8, False) == 111 and frame_bits(6, False) == 95
    assert frame_bits(0) == 55 and frame_bits(8) == 135 and frame_bits(6) == 115
    assert required_bitrate(1000.0) == 305_000
    assert required_bitrate(1000.0, worst_case_stuffing=False) == 253_000


def test_streams_5s_at_1khz_exact_values(channel, emulators, sensors):
    emu = emulators(channel, seed=11)
    # the emulator is a thread of this process: a stall of the shared machine or the GIL can hold its reply, or
    # the driver's handling of it, past the 5 ms default (CI once: 89 of 5000). A real board answers in 0.3 ms;
    # here a reply counts as lost only if it never comes (the default timeout is tested with the faults below)
    s = sensors(channel, history=20_000, reply_timeout_s=0.5)
    s.configure()
    assert s.serial == "FT12345" and s.firmware == (2, 1, 7)
    assert np.array_equal(s.C, emu.C)
    s.activate()
    ok_reads = n_reads = 0
    # 5000 polls (5 s at 1 kHz), given up to 10 s: a stall of the shared machine delays them; the rate is
    # `pbvic bench`'s to measure, this test is about the values and the accounting
    t_end = time.monotonic() + 10.0
    while time.monotonic() < t_end and s.counters.extra["requests"] < 5000:
        ok_reads += s.read().status is Status.OK
        n_reads += 1
        time.sleep(0.001)
    s.close()  # settles: waits for the last reply, then every unanswered request counts as lost
    c, e = s.counters, emu.counters
    req = c.extra["requests"]
    assert req == e["requests"]
    assert req >= 5000, f"{req} requests in 10 s (missed polls {c.extra['missed_polls']})"
    assert c.received + c.lost == req
    assert c.lost == e["requests"] - e["replies"] + c.extra["late_replies"]
    assert c.lost / req < 0.005
    assert c.duplicates == 0 and c.dropped_malformed == 0 and c.extra["unmatched_half"] == 0
    assert ok_reads > 0.5 * n_reads  # most reads fresh (3 ms budget) even on a busy machine
    hist = list(s.history)
    assert len(hist) == c.received
    bound = 0.5 * np.sum(np.abs(emu.C), axis=1) + 1e-12  # gauge rounding, per axis
    for w in hist:
        got = np.concatenate([w.force, w.torque])
        assert np.array_equal(got, emu.expected_wrench(w.seq))
        assert np.all(np.abs(got - emu.truth_wrench(w.seq)) <= bound)
    assert e["clipped"] == 0


@pytest.mark.parametrize("poll", ["thread", "read"])
def test_faults_counted_exactly(channel, emulators, sensors, poll):
    f = CanFTFaults(drop_first={100}, drop_second={150}, no_reply={200}, duplicate={250}, corrupt_dlc={300},
                    wrong_id={350}, swap={400}, status={450: 0x8040})
    emu = emulators(channel, faults=f)
    s = sensors(channel, history=5000, poll=poll)
    s.configure().activate()
    assert wait_until(reading(s, lambda: emu.counters["requests"] >= 600), timeout=10)
    s.close()
    c, x, e = s.counters, s.counters.extra, emu.counters
    broken = {"dropped_first", "dropped_second", "no_reply", "corrupt_dlc", "wrong_id", "swapped"}
    assert all(e[k] == 1 for k in broken) and e["duplicated"] == 1
    assert c.lost == len(broken) + x["late_replies"]
    assert c.received + c.lost == e["requests"]
    assert c.duplicates == e["duplicated"]
    # halves: f1 alone (drop_first, corrupt first, wrong-id first), f0 replaced (drop_second), swap (both)
    assert x["unmatched_half"] == 1 + 1 + 1 + 1 + 2
    assert c.dropped_malformed == e["corrupt_dlc"]
    assert x["unexpected"] == e["wrong_id"]
    assert x["status_errors"] == e["status_injected"] == 1
    errs = [w for w in s.history if w.status is Status.ERROR]
    assert [w.seq for w in errs] == [450]
    assert s.last_fault_word == 0x8040 and "bad active calibration" in __import__(
        "drivers.can_ft", fromlist=["decode_status"]).decode_status(0x8040)
    lost_seqs = {100, 150, 200, 300, 350, 400}
    assert lost_seqs.isdisjoint(w.seq for w in s.history)
    for w in s.history:
        assert np.array_equal(np.concatenate([w.force, w.torque]), emu.expected_wrench(w.seq))


@pytest.mark.parametrize("reply_timeout_s", [None, 0.5])
def test_replies_held_back_are_late_with_the_default_timeout_and_matched_within_a_long_one(
        channel, emulators, sensors, reply_timeout_s):
    # the answers to ~100 requests reach the driver 0.1 s late in a burst, stamped when they were on the bus
    # (a preempted receiver): with the 5 ms default every one older than that is lost and counted late, none
    # matched to a newer request; with a 0.5 s timeout each is matched to its own request (the bound on
    # pending requests follows the timeout: a fixed 64 lost ~36 of them)
    emu = emulators(channel, faults=CanFTFaults(hold={100: 0.1}))
    s = sensors(channel, history=5000, reply_timeout_s=reply_timeout_s)
    s.configure().activate()
    assert wait_until(lambda: emu.counters["requests"] >= 400, timeout=10)
    s.close()
    c, x, e = s.counters, s.counters.extra, emu.counters
    assert e["held"] == 1
    assert c.received + c.lost == x["requests"] == e["requests"]
    assert c.lost == e["requests"] - e["replies"] + x["late_replies"]
    if reply_timeout_s is None:
        assert x["late_replies"] >= 50, x
    else:
        assert c.lost == 0 and x["late_replies"] == 0, (c, x)
    assert c.duplicates == 0 and x["unmatched_half"] == 0
    assert len(s.history) == c.received
    for w in s.history:
        assert np.array_equal(np.concatenate([w.force, w.torque]), emu.expected_wrench(w.seq))


@pytest.mark.parametrize("poll", ["thread", "read"])
def test_stale_when_board_stops_answering_and_recovery(channel, emulators, sensors, poll):
    emu = emulators(channel)
    s = sensors(channel, stale_after_s=0.003, lost_after_s=0.2, poll=poll)
    s.configure().activate()
    assert wait_until(lambda: s.read().ok)
    emu.mute()
    prev, stale = first_stale_read(s, 0.003)
    check_stale_within_one_cycle(prev, stale, 0.003)
    assert wait_until(lambda: s.read().status is Status.LOST, timeout=1.0)
    lost = s.counters.lost
    assert lost > 0
    # polling never stops, so the board is back with the next request: no reconnect needed
    emu.unmute()
    assert wait_until(lambda: s.read().ok, timeout=1.0)


@pytest.mark.parametrize("poll", ["thread", "read"])
def test_bias_under_constant_load(channel, emulators, sensors, poll):
    load = [15.0, -4.0, 25.0, 0.6, -0.2, 0.1]
    emu = emulators(channel, wrench=load)
    s = sensors(channel, poll=poll)
    s.configure().activate()
    assert wait_until(lambda: s.read().ok)
    r = s.read()
    bound = 0.5 * np.sum(np.abs(emu.C), axis=1) + 1e-12
    assert np.all(np.abs(np.concatenate([r.force, r.torque]) - load) <= bound)
    assert wait_until(reading(s, lambda: len(s._gauges) == s.bias_samples))
    assert s.bias()
    n = s.counters.received
    assert wait_until(reading(s, lambda: s.counters.received >= n + 2))  # a reading requested after the bias
    r = s.read()
    assert r.ok
    assert np.max(np.abs(r.force)) < 1e-9 and np.max(np.abs(r.torque)) < 1e-9
    s.clear_bias()
    n = s.counters.received
    assert wait_until(reading(s, lambda: s.counters.received >= n + 2))
    assert np.allclose(s.read().force, load[:3], atol=0.1)


def test_poll_on_read_mode(channel, emulators, sensors):
    emu = emulators(channel)
    names = {t.name for t in threading.enumerate()}
    s = sensors(channel, poll="read", history=2000)
    s.configure().activate()
    # no Python thread of the driver's: no poll thread, no can.Notifier (the emulator's thread is the test's)
    assert s._thread is None and s._notifier is None and {t.name for t in threading.enumerate()} == names
    ok = 0
    reads = []
    for _ in range(300):
        t0 = time.monotonic_ns()
        r = s.read()
        ok += r.ok
        reads.append((t0, r))
        time.sleep(0.001)
    s.close()
    assert s.counters.extra["requests"] == emu.counters["requests"] >= 250
    assert s.counters.received >= 0.95 * s.counters.extra["requests"]
    assert ok > 150 and s.counters.extra["stamp_fallbacks"] == 0
    for w in s.history:
        assert np.array_equal(np.concatenate([w.force, w.torque]), emu.expected_wrench(w.seq))
    # a reading is stamped when its frames arrived, before the read that took it
    assert all(r.t_ns < t0 for t0, r in reads if r.seq >= 0)


@pytest.mark.parametrize("poll", ["thread", "read"])
def test_deactivate_and_activate_again(channel, emulators, sensors, poll):
    emu = emulators(channel)
    s = sensors(channel, history=3000, poll=poll)
    s.configure().activate()
    assert wait_until(reading(s, lambda: emu.counters["requests"] > 100))
    s.deactivate()
    n = emu.counters["requests"]
    time.sleep(0.02)
    assert emu.counters["requests"] == n and s.read().status is Status.LOST
    s.activate()
    assert wait_until(reading(s, lambda: emu.counters["requests"] > n + 100))
    s.close()
    assert s.counters.received + s.counters.lost == emu.counters["requests"]
    for w in s.history:  # the sequence continues across activations and still matches the board's
        assert np.array_equal(np.concatenate([w.force, w.torque]), emu.expected_wrench(w.seq))


@pytest.mark.parametrize("poll", ["thread", "read"])
def test_close_stops_polling(channel, emulators, sensors, poll):
    emu = emulators(channel)
    s = sensors(channel, poll=poll)
    s.configure().activate()
    assert wait_until(reading(s, lambda: emu.counters["requests"] > 50))
    s.close()
    n = emu.counters["requests"]
    time.sleep(0.05)
    assert emu.counters["requests"] == n
    assert s.state is LifecycleState.FINALIZED and s.read().status is Status.LOST


# --- configuration errors --------------------------------------------------------------------------------
def test_bitrate_too_low_is_a_configuration_error(channel, sensors):
    s = sensors(channel, bitrate=250_000)
    with pytest.raises(ValueError, match="'bitrate' = 250000.*'rate_hz' = 1000"):
        s.configure()
    assert s.state is LifecycleState.ERROR


def test_bitrate_500k_fits(channel, emulators, sensors):
    emulators(channel)
    s = sensors(channel, bitrate=500_000)
    s.configure()
    s2 = sensors(channel + "x", bitrate=500_000, rate_hz=2000.0)
    with pytest.raises(ValueError, match="bitrate"):
        s2.configure()


@pytest.mark.parametrize(
    "kw, key",
    [({"base_id": 0x80}, "base_id"), ({"base_id": -1}, "base_id"), ({"poll": "stream"}, "poll"),
     ({"rate_hz": 0}, "rate_hz"), ({"max_bus_load": 1.5}, "max_bus_load"), ({"calibration_index": 16},
                                                                              "calibration_index")],
)
def test_bad_settings_name_the_key(channel, sensors, kw, key):
    s = sensors(channel, **kw)
    with pytest.raises(ValueError, match=f"'{key}'"):
        s.configure()


def test_no_board_on_the_bus(channel, sensors):
    s = sensors(channel, config_timeout_s=0.02, config_retries=2)
    with pytest.raises(ConnectionError, match=f"READ_MATRIX row 0.*channel '{channel}' base_id 0x20"):
        s.configure()


def test_wrong_base_id(channel, emulators, sensors):
    emulators(channel, base_id=0x20)
    s = sensors(channel, base_id=0x21, config_timeout_s=0.02, config_retries=1)
    with pytest.raises(ConnectionError, match="base_id 0x21"):
        s.configure()


def test_unknown_interface(channel, sensors):
    s = CanFTSensor(interface="no-such-interface", channel=channel)
    with pytest.raises(ConnectionError, match="interface 'no-such-interface'"):
        s.configure()


@pytest.mark.parametrize(
    "faults, exc, match",
    [
        (CanFTFaults(nan_matrix=True), ValueError, "matrix row 3 has a non-finite entry"),
        (CanFTFaults(zero_cpu=True), ValueError, "counts per force/torque = 0/"),
        (CanFTFaults(unit_codes=(9, 3)), ValueError, "force unit code 9 is unknown"),
        (CanFTFaults(unit_codes=(2, 0)), ValueError, "torque unit code 0 is unknown"),
        (CanFTFaults(silent_calibration=True), ConnectionError, "no answer to READ_MATRIX"),
    ],
)
def test_calibration_faults(channel, emulators, sensors, faults, exc, match):
    emulators(channel, faults=faults)
    s = sensors(channel, config_timeout_s=0.02, config_retries=1)
    with pytest.raises(exc, match=match):
        s.configure()
    assert s.state is LifecycleState.ERROR


def test_units_converted_to_si(channel, emulators, sensors):
    load = [10.0, -20.0, 5.0, 1.0, 0.5, -0.25]
    emu = emulators(channel, force_unit=1, torque_unit=1, wrench=load)  # lbf, lbf-in
    s = sensors(channel)
    s.configure().activate()
    assert wait_until(lambda: s.read().ok)
    r = s.read()
    assert np.array_equal(s.C, emu.C)
    bound = 0.5 * np.sum(np.abs(emu.C), axis=1) + 1e-12
    assert np.all(np.abs(np.concatenate([r.force, r.torque]) - load) <= bound)
    assert emu.counters["clipped"] == 0


def test_assembler_pairs_only_matching_halves():
    a = OemGaugeAssembler(0x20)
    f0 = bytes.fromhex("0000000100020003")
    f1 = bytes.fromhex("000a000b000c")
    assert a.feed(0x201, f1, timestamp=1.0) is None and a.unmatched_half == 1
    assert a.feed(0x200, f0, timestamp=1.0) is None
    assert a.feed(0x201, f1, timestamp=1.0001) == (0, (1, 10, 2, 11, 3, 12), 1.0)
    a.feed(0x200, f0, timestamp=2.0)
    assert a.feed(0x201, f1, timestamp=2.01) is None and a.unmatched_half == 3  # too far apart
    assert a.feed(0x310, f0) is None and a.foreign == 1
    assert a.feed(0x200, f0, is_extended_id=True) is None and a.foreign == 2
    assert a.feed(0x20A, f0) is None and a.unexpected == 1
    assert a.feed(0x200, f0[:7]) is None and a.malformed == 1


def test_emulator_cli_reports_a_missing_channel_without_traceback():
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "drivers.emulators.can_ft_emulator", "--interface", "socketcan",
                        "--channel", "vcan-does-not-exist", "--seconds", "0.1"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "cannot open socketcan channel 'vcan-does-not-exist'" in r.stdout and "Traceback" not in r.stderr
    r = subprocess.run([sys.executable, "-m", "drivers.emulators.can_ft_emulator", "--interface", "virtual",
                        "--channel", "cli-test", "--seconds", "0.1"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and '"requests": 0' in r.stdout
