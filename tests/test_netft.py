"""NetFTSensor against the loopback Net F/T emulator (UDP RDT + HTTP XML on 127.0.0.1, ephemeral ports)."""

from __future__ import annotations

import json
import socket
import struct
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from drivers.emulators.netft_emulator import NetFTEmulator, NetFTFaults
from drivers.netft import NetFTCalibration, NetFTSensor
from pbvic.interfaces import LifecycleState
from pbvic.types import Status

from conftest import check_stale_within_one_cycle, first_stale_read, wait_until


@pytest.fixture
def emulators():
    made = []

    def make(**kw):
        e = NetFTEmulator(**kw).start()
        made.append(e)
        return e

    yield make
    for e in made:
        e.stop()


@pytest.fixture
def sensors():
    made = []

    def make(emu=None, **kw):
        if emu is not None:
            kw.setdefault("host", "127.0.0.1")
            kw.setdefault("rdt_port", emu.rdt_port)
            kw.setdefault("http_port", emu.http_port)
        kw.setdefault("local_host", "127.0.0.1")
        s = NetFTSensor(**kw)
        made.append(s)
        return s

    yield make
    for s in made:
        s.close()


def reading(s, pred):
    """``pred`` after a ``read()``: in polled mode (``poll="read"``) the records are taken by ``read``."""
    return lambda: (s.read(), pred())[1]


def free_port(kind=socket.SOCK_STREAM) -> int:
    s = socket.socket(socket.AF_INET, kind)
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


# --------------------------------------------------------------------------------------------------------
def test_streams_5s_at_1khz_exact_values(emulators, sensors):
    cpf, cpt = 1_000_000, 999_999  # different on purpose: a mix-up of the two would show
    emu = emulators(seed=7, counts_per_force=cpf, counts_per_torque=cpt)
    s = sensors(emu, history=20_000)
    s.configure().activate()
    assert s.calibration.counts_per_force == cpf and s.calibration.counts_per_torque == cpt
    assert s.rdt_rate_hz == 1000.0
    ok_reads = n_reads = 0
    # 5000 records (5 s at 1 kHz), given up to 10 s: a stall of the shared machine delays the emulator's
    # records (CI saw 4840 in 5 s); the rate is `pbvic bench`'s to measure, this test is about the values
    t_end = time.monotonic() + 10.0
    while time.monotonic() < t_end and emu.counters["sent"] < 5000:
        ok_reads += s.read().status is Status.OK
        n_reads += 1
        time.sleep(0.001)
    emu.pause()
    time.sleep(0.05)
    c = s.counters
    sent = emu.counters["sent"]
    assert sent >= 5000, f"emulator sent {sent} records in 10 s"
    # every record is either received or counted lost (kernel drops included), nothing else
    assert c.received + c.lost == sent
    assert c.lost / sent < 0.005
    assert c.duplicates == 0 and c.dropped_malformed == 0
    hist = list(s.history)
    assert len(hist) == c.received
    # stamped ~1 ms apart (the median: a stall of the machine stretches the span, not the spacing)
    period = float(np.median(np.diff([w.t_ns for w in hist]))) * 1e-9
    assert 0.0009 < period < 0.0011
    assert ok_reads > 0.5 * n_reads  # most reads fresh (3 ms budget) even on a busy machine
    fs, ts = 1.0 / cpf, 1.0 / cpt
    max_err_f = max_err_t = 0.0
    for w in hist:
        counts = np.array(emu.truth_counts(w.seq), dtype=float)
        assert np.array_equal(w.force, counts[:3] * fs)
        assert np.array_equal(w.torque, counts[3:] * ts)
        truth = emu.truth_wrench(w.seq)
        max_err_f = max(max_err_f, float(np.max(np.abs(w.force - truth[:3]))))
        max_err_t = max(max_err_t, float(np.max(np.abs(w.torque - truth[3:]))))
    assert max_err_f <= 0.5 / cpf + 1e-12
    assert max_err_t <= 0.5 / cpt + 1e-12


def test_polled_mode_no_thread_every_record_counted_stamped_at_arrival(emulators, sensors):
    """``poll="read"``: no receive thread; each read() drains the socket. Reads 5 ms apart still give every
    record (values exact, counters as in thread mode) stamped when it reached the socket, ~1 ms apart."""
    emu = emulators(seed=5)
    names = {t.name for t in threading.enumerate()}
    s = sensors(emu, history=5000, poll="read")
    s.configure().activate()
    assert s._thread is None and {t.name for t in threading.enumerate()} == names  # the emulator's own only
    assert s.kernel_stamps
    newest = []
    t_end = time.monotonic() + 1.5
    while time.monotonic() < t_end:
        r = s.read()
        newest.append((r.seq, s.tracker.last_ft))
        time.sleep(0.005)
    emu.pause()
    time.sleep(0.05)
    s.read()
    c, sent = s.counters, emu.counters["sent"]
    assert sent >= 1000 and c.received + c.lost == sent and c.lost / sent < 0.005
    assert c.duplicates == 0 and c.dropped_malformed == 0 and c.extra["stamp_fallbacks"] == 0
    hist = list(s.history)
    assert len(hist) == c.received
    fs, ts = s.calibration.newton_per_count, s.calibration.newton_metre_per_count
    for w in hist:
        counts = np.array(emu.truth_counts(w.seq), dtype=float)
        assert np.array_equal(w.force, counts[:3] * fs) and np.array_equal(w.torque, counts[3:] * ts)
    # read() returns the newest record it took
    assert all(seq == last for seq, last in newest if seq >= 0)
    # stamped at arrival: about 5 records per read, yet their stamps are 1 ms apart, not bunched at the read
    dt = np.diff([w.t_ns for w in hist]) * 1e-9
    assert 0.0008 < float(np.median(dt)) < 0.0012
    assert float(np.mean(dt < 0.0002)) < 0.2


def test_polled_mode_drain_is_bounded(emulators, sensors):
    emu = emulators()
    s = sensors(emu, poll="read", max_drain=8)
    s.configure().activate()
    time.sleep(0.1)  # ~100 records wait in the socket
    n0 = s.counters.received
    s.read()
    assert s.counters.received - n0 == 8 and s.counters.extra["drain_capped"] == 1
    emu.pause()
    time.sleep(0.05)
    for _ in range(1000):  # the rest, max_drain at a time
        n = s.counters.received
        s.read()
        if s.counters.received == n:
            break
    assert s.counters.received + s.counters.lost == emu.counters["sent"] and s.counters.lost == 0


def test_unit_conversion_lbf(emulators, sensors):
    emu = emulators(seed=3, counts_per_force=1000, counts_per_torque=1000, force_unit="lbf", torque_unit="lbf-in",
                    wrench=[10.0, -20.0, 30.0, 1.0, -2.0, 0.5])
    s = sensors(emu)
    s.configure().activate()
    assert wait_until(lambda: s.read().ok)
    w = s.read()
    assert np.allclose(w.force, [10.0, -20.0, 30.0], atol=4.45e-3 / 2 + 1e-9)
    assert np.allclose(w.torque, [1.0, -2.0, 0.5], atol=0.113e-3 / 2 + 1e-9)


def test_extra_unit_strings_by_configuration(emulators, sensors):
    body = b"<netft><cfgcpf>100</cfgcpf><cfgcpt>100</cfgcpt><scfgfu>daN</scfgfu><scfgtu>daN-m</scfgtu></netft>"
    emu = emulators(xml_body=body)
    with pytest.raises(ValueError, match="'daN'.*unknown force unit.*'units'"):
        sensors(emu).configure()
    s = sensors(emu, units={"force": {"daN": 10.0}, "torque": {"daN-m": 10.0}})
    s.configure()
    assert s.calibration.newton_per_count == 0.1 and s.calibration.newton_metre_per_count == 0.1


@pytest.mark.parametrize("poll", ["thread", "read"])
def test_faults_counted_exactly(emulators, sensors, poll):
    f = NetFTFaults(drop={100, 300, 301}, duplicate={150}, reorder={200}, stall_ft={250}, ft_jump_back={350: 7},
                    status={400: 0x80010000, 450: 0x20000001}, malformed_after={120, 121, 122, 123, 124})
    emu = emulators(seed=1, faults=f)
    s = sensors(emu, history=5000, poll=poll)
    s.configure().activate()
    assert wait_until(reading(s, lambda: emu.counters["sent"] >= 600), timeout=10)
    emu.pause()
    time.sleep(0.05)
    s.read()
    c, x, e = s.counters, s.counters.extra, emu.counters
    assert e["dropped"] == 3 and e["duplicated"] == 1 and e["reordered"] == 1 and e["malformed"] == 5
    assert c.lost == e["dropped"]
    assert x["repeated"] == e["duplicated"]
    assert x["out_of_order"] == e["reordered"]
    assert c.duplicates == e["duplicated"] + e["reordered"]
    assert c.dropped_malformed == e["malformed"]
    assert x["ft_seq_stalled"] == e["stalled_ft"] == 1
    assert x["ft_seq_backwards"] == e["ft_jumped_back"] == 1
    assert x["status_threshold"] == e["status_threshold"] == 1
    assert x["status_fault"] == e["status_fault"] == 1
    assert c.received == e["sent"] - e["duplicated"] - e["reordered"]
    errs = [w for w in s.history if w.status is Status.ERROR]
    assert len(errs) == 1  # the fault; the threshold warning's record is valid (OK)
    assert s.last_fault_word == 0x20000001
    assert s.last_status_word == 0 and s.status_kind == "ok"


@pytest.mark.parametrize("poll", ["thread", "read"])
def test_threshold_warning_distinguished_from_fault(emulators, sensors, poll):
    emu = emulators(faults=NetFTFaults(status={k: 0x80010000 for k in range(50, 10**6)}))
    s = sensors(emu, poll=poll)
    s.configure().activate()
    assert wait_until(reading(s, lambda: s.status_kind == "threshold"))
    r = s.read()
    # a warning, not a fault: the values are valid and read() says OK, the warning is visible beside it
    assert r.status is Status.OK and s.threshold_warning and s.last_status_word == 0x80010000
    assert s.counters.extra["status_fault"] == 0 and s.counters.extra["status_threshold"] > 0
    truth = emu.truth_wrench(r.seq)
    assert np.allclose(r.force, truth[:3], atol=1e-3) and np.allclose(r.torque, truth[3:], atol=1e-3)


@pytest.mark.parametrize("poll", ["thread", "read"])
def test_fault_status_reads_error_warning_reads_ok(emulators, sensors, poll):
    emu = emulators(faults=NetFTFaults(status={k: 0x20000001 for k in range(50, 10**6)}))
    s = sensors(emu, poll=poll)
    s.configure().activate()
    assert wait_until(reading(s, lambda: s.status_kind == "fault"))
    assert s.read().status is Status.ERROR and not s.threshold_warning
    assert s.counters.extra["status_fault"] > 0 and s.counters.extra["status_threshold"] == 0


@pytest.mark.parametrize("poll", ["thread", "read"])
def test_rdt_counter_restart_and_wrap(emulators, sensors, poll):
    # starts 40 below the 32-bit wrap; at record 300 the counter steps back by 1000 (a restart)
    emu = emulators(rdt_start=0xFFFFFFFF - 40, faults=NetFTFaults(rdt_jump_back={300: 1000}))
    s = sensors(emu, poll=poll)
    s.configure().activate()
    assert wait_until(reading(s, lambda: emu.counters["sent"] >= 500), timeout=10)
    emu.pause()
    time.sleep(0.05)
    s.read()
    c = s.counters
    assert c.extra["resyncs"] == 1
    assert c.lost == 2  # the two records before the restart was recognised (resync_after = 3)
    assert c.received == emu.counters["sent"] - 2
    assert s.read().seq == emu.counters["sent"] - 1  # ft_sequence keeps counting from 0


@pytest.mark.parametrize("poll", ["thread", "read"])
def test_stale_within_one_cycle_and_lost(emulators, sensors, poll):
    emu = emulators()
    s = sensors(emu, stale_after_s=0.003, lost_after_s=0.2, reconnect_after_s=None, poll=poll)
    s.configure().activate()
    assert wait_until(lambda: s.read().ok)
    emu.pause()
    prev, stale = first_stale_read(s, 0.003)
    check_stale_within_one_cycle(prev, stale, 0.003)
    assert wait_until(reading(s, lambda: s.counters.extra["stream_stalls"] >= 1), timeout=0.5)
    assert wait_until(lambda: s.read().status is Status.LOST, timeout=1.0)
    assert s.counters.extra["reconnects"] == 0
    emu.resume()  # the sensor kept the target: the stream comes back without a new START
    assert wait_until(lambda: s.read().ok, timeout=1.0)
    assert s.counters.lost == 0


@pytest.mark.parametrize("poll", ["thread", "read"])
def test_stolen_stream_is_reported_and_reconnected(emulators, sensors, poll):
    emu = emulators()
    s = sensors(emu, reconnect_after_s=0.05, poll=poll)
    s.configure().activate()
    assert wait_until(lambda: s.read().ok)
    thief = emu.steal_stream()
    assert wait_until(reading(s, lambda: emu.target == thief), timeout=1.0)
    assert wait_until(lambda: s.read().status is Status.STALE, timeout=0.5)
    assert wait_until(reading(s, lambda: s.counters.extra["stream_stalls"] >= 1), timeout=0.5)
    # after reconnect_after_s of silence the driver re-sends START and takes the stream back
    assert wait_until(lambda: s.read().ok, timeout=2.0)
    assert s.counters.extra["reconnects"] >= 1
    assert emu.target == s.local_address
    assert emu.counters["target_changes"] >= 2
    assert s.counters.lost == 0  # the new stream restarts rdt_sequence: no false loss


@pytest.mark.parametrize("poll", ["thread", "read"])
def test_stolen_stream_without_reconnect_stays_stale_then_lost(emulators, sensors, poll):
    emu = emulators()
    s = sensors(emu, reconnect_after_s=None, lost_after_s=0.15, poll=poll)
    s.configure().activate()
    assert wait_until(lambda: s.read().ok)
    emu.steal_stream()
    assert wait_until(lambda: s.read().status is Status.STALE, timeout=0.5)
    assert wait_until(lambda: s.read().status is Status.LOST, timeout=1.0)
    assert s.counters.extra["reconnects"] == 0 and s.counters.extra["stream_stalls"] >= 1
    assert emu.counters["starts"] == 1 + 1  # ours and the thief's


@pytest.mark.parametrize("poll", ["thread", "read"])
def test_stop_sent_on_deactivate_and_close(emulators, sensors, poll):
    emu = emulators()
    s = sensors(emu, poll=poll)
    s.configure().activate()
    assert wait_until(lambda: s.read().ok)
    addr = s.local_address
    s.deactivate()
    assert wait_until(lambda: emu.counters["stops"] == 1, timeout=1.0)
    assert emu.stop_from[-1] == addr and emu.target is None
    assert s.read().status is Status.LOST  # not active
    s.activate()
    assert wait_until(lambda: s.read().ok)
    s.close()
    assert wait_until(lambda: emu.counters["stops"] == 2, timeout=1.0)
    assert emu.target is None
    sent = emu.counters["sent"]
    time.sleep(0.05)
    assert emu.counters["sent"] == sent  # nothing streams after close
    assert s.state is LifecycleState.FINALIZED


def test_emulator_bias_before_the_first_stream_latches_the_current_load(emulators, sensors):
    load = [12.0, -7.5, 30.0, 0.8, -0.3, 0.15]
    emu = emulators(wrench=load)
    c = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        c.sendto(struct.pack(">HHI", 0x1234, 0x0042, 0), ("127.0.0.1", emu.rdt_port))  # bias, never streamed
        assert wait_until(lambda: emu.counters["biases"] == 1, timeout=1.0)
    finally:
        c.close()
    assert emu.bias_counts == emu.truth_counts(0) and any(emu.bias_counts)
    s = sensors(emu)
    s.configure().activate()
    assert wait_until(lambda: s.read().ok)
    r = s.read()
    assert np.max(np.abs(r.force)) < 1e-5 and np.max(np.abs(r.torque)) < 1e-5  # tared at the load, not at 0


@pytest.mark.parametrize("poll", ["thread", "read"])
def test_bias_under_constant_load(emulators, sensors, poll):
    load = [12.0, -7.5, 30.0, 0.8, -0.3, 0.15]
    emu = emulators(wrench=load)
    s = sensors(emu, poll=poll)
    s.configure().activate()
    assert wait_until(lambda: s.read().ok)
    r = s.read()
    assert np.allclose(r.force, load[:3], atol=1e-6) and np.allclose(r.torque, load[3:], atol=1e-6)
    assert s.bias()
    assert wait_until(reading(s, lambda: emu.counters["biases"] == 1), timeout=1.0)
    time.sleep(0.01)
    r = s.read()
    assert r.ok
    assert np.max(np.abs(r.force)) < 1e-5 and np.max(np.abs(r.torque)) < 1e-5


# --- configuration errors --------------------------------------------------------------------------------
def test_unreachable_sensor_names_host_and_port(sensors):
    port = free_port()
    s = sensors(host="127.0.0.1", http_port=port, http_timeout_s=0.5)
    with pytest.raises(ConnectionError) as ei:
        s.configure()
    msg = str(ei.value)
    assert "'127.0.0.1'" in msg and str(port) in msg and "http_port" in msg and "host" in msg
    assert s.state is LifecycleState.ERROR


@pytest.mark.parametrize("status", [500, 404])
def test_http_error_status(emulators, sensors, status):
    emu = emulators(faults=NetFTFaults(http_status=status))
    s = sensors(emu)
    with pytest.raises(ConnectionError, match=f"HTTP {status}.*calibration_path"):
        s.configure()


def test_recover_after_configuration_error(emulators, sensors):
    emu = emulators(faults=NetFTFaults(http_status=500))
    s = sensors(emu)
    assert s.read().status is Status.LOST  # nothing yet, never raises
    with pytest.raises(ConnectionError):
        s.configure()
    emu.faults.http_status = None
    s.recover().configure().activate()
    assert wait_until(lambda: s.read().ok)


def test_wrong_calibration_path_is_404(emulators, sensors):
    emu = emulators()
    s = sensors(emu, calibration_path="/nope.xml")
    with pytest.raises(ConnectionError, match="HTTP 404"):
        s.configure()


@pytest.mark.parametrize(
    "body, match",
    [
        (b"<netft><cfgcpf>1000</cfgcpf>", "does not parse"),
        (b"<netft><cfgcpf>1000</cfgcpf><scfgfu>N</scfgfu><scfgtu>N-m</scfgtu></netft>", "cfgcpt"),
        (b"<netft><cfgcpf>abc</cfgcpf><cfgcpt>1</cfgcpt><scfgfu>N</scfgfu><scfgtu>N-m</scfgtu></netft>",
         "cfgcpf.*not a number"),
        (b"<netft><cfgcpf>-5</cfgcpf><cfgcpt>1</cfgcpt><scfgfu>N</scfgfu><scfgtu>N-m</scfgtu></netft>",
         "cfgcpf.*positive"),
        (b"<netft><cfgcpf>1</cfgcpf><cfgcpt>1</cfgcpt><scfgfu>stone</scfgfu><scfgtu>N-m</scfgtu></netft>",
         "scfgfu.*unknown force unit"),
        (b"<netft><cfgcpf>1</cfgcpf><cfgcpt>1</cfgcpt><scfgfu>N</scfgfu><scfgtu>furlong</scfgtu></netft>",
         "scfgtu.*unknown torque unit"),
        (b"<netft><cfgcpf>1</cfgcpf><cfgcpt>1</cfgcpt><scfgtu>N-m</scfgtu></netft>", "scfgfu"),
    ],
)
def test_garbled_calibration(emulators, sensors, body, match):
    emu = emulators(xml_body=body)
    s = sensors(emu)
    with pytest.raises(ValueError, match=match):
        s.configure()
    assert s.state is LifecycleState.ERROR


@pytest.mark.parametrize(
    "kw, key",
    [({"host": ""}, "host"), ({"rdt_port": 70000}, "rdt_port"), ({"http_port": 0}, "http_port"),
     ({"host": "0.0.0.0"}, "host"), ({"stale_after_s": 0}, "stale_after_s"), ({"start_retries": 0}, "start_retries"),
     ({"start_command": 3}, "start_command"), ({"reconnect_after_s": -1}, "reconnect_after_s"),
     ({"poll": "notifier"}, "poll"), ({"max_drain": 0}, "max_drain")],
)
def test_bad_settings_name_the_key(sensors, kw, key):
    s = sensors(**{"host": "127.0.0.1", **kw})
    with pytest.raises(ValueError, match=f"'{key}'"):
        s.configure()


def test_rate_mismatch_when_required(emulators, sensors):
    emu = emulators()
    s = sensors(emu, rate_hz=500.0, require_rate=True)
    with pytest.raises(ValueError, match="rate_hz"):
        s.configure()


@pytest.mark.parametrize("poll", ["thread", "read"])
def test_silent_sensor_start_retries_then_connection_error(sensors, poll):
    silent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    silent.bind(("127.0.0.1", 0))
    silent.settimeout(0.5)
    try:
        cal = NetFTCalibration(1e6, 1e6, "N", "N-m")
        s = sensors(host="127.0.0.1", rdt_port=silent.getsockname()[1], calibration=cal, start_retries=3,
                    start_retry_wait_s=0.02, poll=poll)
        s.configure()
        with pytest.raises(ConnectionError, match=f"rdt_port {silent.getsockname()[1]}.*3 START"):
            s.activate()
        got = []
        while True:
            try:
                got.append(silent.recv(64))
            except socket.timeout:
                break
        assert got[:3] == [bytes.fromhex("1234000200000000")] * 3
        assert got[3] == bytes.fromhex("1234000000000000")  # STOP after giving up
    finally:
        silent.close()


@pytest.mark.parametrize("poll", ["thread", "read"])
def test_foreign_datagrams_ignored(emulators, sensors, poll):
    emu = emulators()
    s = sensors(emu, poll=poll)
    s.configure().activate()
    assert wait_until(lambda: s.read().ok)
    other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    other.bind(("127.0.0.1", 0))
    other.sendto(bytes(36), s.local_address)
    other.close()
    assert wait_until(reading(s, lambda: s.counters.extra["foreign"] == 1), timeout=1.0)
    assert s.counters.dropped_malformed == 0


def test_emulator_in_a_separate_process(sensors):
    p = subprocess.Popen([sys.executable, "-m", "drivers.emulators.netft_emulator", "--seconds", "1.5"],
                         stdout=subprocess.PIPE, text=True)
    try:
        ports = json.loads(p.stdout.readline())
        s = sensors(host="127.0.0.1", rdt_port=ports["rdt_port"], http_port=ports["http_port"])
        s.configure().activate()
        assert wait_until(lambda: s.read().ok, timeout=1.0)
        time.sleep(0.3)
        s.close()
        out, _ = p.communicate(timeout=10)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    counters = json.loads(out.strip().splitlines()[-1])
    assert counters["stops"] == 1 and counters["starts"] == 1
    # records already on their way when STOP was processed may miss the closing socket
    assert 0 <= counters["sent"] - (s.counters.received + s.counters.lost) <= 5
    assert s.counters.received > 250


def test_bench_ft_drivers_smoke():
    from drivers.bench_ft import bench_ft_drivers

    r = bench_ft_drivers(seconds=0.3)
    for k in ("netft", "can_ft"):
        assert r[k]["n"] > 100
        assert 0 < r[k]["p50"] <= r[k]["p99"]


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_the_emulator_process_stops_on_a_signal_even_started_with_sigint_ignored(sig):
    """A process a non-interactive shell starts in the background inherits SIGINT ignored (Python then installs
    no handler of its own): the emulator's own handlers still end it at once (the bench waited out its whole
    --seconds there, and timed out)."""
    import signal

    p = subprocess.Popen([sys.executable, "-m", "drivers.emulators.netft_emulator", "--seconds", "30"],
                         stdout=subprocess.PIPE, text=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    try:
        assert json.loads(p.stdout.readline())["rdt_port"] > 0
        t0 = time.monotonic()
        p.send_signal(getattr(signal, sig))
        out, _ = p.communicate(timeout=10)
        assert p.returncode == 0 and time.monotonic() - t0 < 5.0
        assert "sent" in json.loads(out.strip().splitlines()[-1])  # it stopped cleanly: its counters printed
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
