"""The time base across hosts (pbvic/wire/timebase.py): the offset from round trips, its jumps and drift,
the clock queryable over a MemoryBus and over Zenoh on loopback, the frames put in robot time, and the
control side's refusal of an estimate stamped in the future (ControlLink)."""

from __future__ import annotations

import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pbvic.wire.bus import MemoryBus, ZenohBus
from pbvic.wire.links import ESTIMATE_KEY, ControlLink
from pbvic.wire.messages import Estimate
from pbvic.types import ObjectEstimate
from pbvic.wire.timebase import (CLOCK_KEY, FrameTimes, RoundTrip, TimeBase, decode_clock_reply,
                                    encode_clock_reply, estimate_offset, frame_times_for, serve_clock)
from pbvic.wire.zenoh_config import free_tcp_port
from pbvic.types import CameraFrame, Status

MS = 1_000_000


class FakeClock:
    def __init__(self, t: int = 10**12):
        self.t = t

    def now_ns(self) -> int:
        return self.t

    def __call__(self) -> int:
        return self.t


# --- the offset from round trips ------------------------------------------------------------------------------
legs = st.integers(min_value=0, max_value=50 * MS)


@settings(max_examples=300, deadline=None)
@given(offset=st.integers(min_value=-(10**15), max_value=10**15),
       trips=st.lists(st.tuples(legs, legs, st.integers(min_value=0, max_value=5 * MS)), min_size=1, max_size=12),
       t0=st.integers(min_value=0, max_value=10**15))
def test_the_offset_is_within_its_uncertainty_whatever_the_asymmetry(offset, trips, t0):
    """server = local + offset; each query goes out in `up` ns, waits `serve` ns in the server, comes back in
    `down` ns: the min-RTT estimate is within its ±RTT/2, and the uncertainty is that of the best trip."""
    samples, t = [], t0
    for up, down, serve in trips:
        t_server = t + up + serve // 2 + offset  # stamped somewhere while the server holds the query
        samples.append(RoundTrip(t, t_server, t + up + serve + down))
        t += up + serve + down + 1000
    off, unc = estimate_offset(samples)
    best = min(up + serve + down for up, down, serve in trips)
    assert unc == (best + 1) // 2
    assert abs(off - offset) <= unc


def test_symmetric_legs_give_the_offset_exactly_and_the_fastest_trip_wins():
    slow = RoundTrip(0, 5_000 + 7 * MS, 20 * MS)  # asymmetric: 7 ms out, 13 ms back
    fast = RoundTrip(100 * MS, 100 * MS + 200_000 + 5_000, 100 * MS + 400_000)
    assert estimate_offset([slow, fast]) == (5_000, 200_000)


def test_no_valid_round_trip_is_an_error():
    with pytest.raises(ValueError):
        estimate_offset([])
    with pytest.raises(ValueError):
        estimate_offset([RoundTrip(10, 5, 9)])  # received before it was sent


@settings(deadline=None)  # a loaded shared machine
@given(st.binary(max_size=40))
def test_a_malformed_clock_reply_is_refused(payload):
    if len(payload) == 12 and payload[:4] == b"PBCK" and int.from_bytes(payload[4:], "little", signed=True) >= 0:
        assert decode_clock_reply(payload) == int.from_bytes(payload[4:], "little", signed=True)
    else:
        with pytest.raises(ValueError):
            decode_clock_reply(payload)


def test_a_clock_reply_round_trips():
    assert decode_clock_reply(encode_clock_reply(123_456_789_012)) == 123_456_789_012


# --- the TimeBase -----------------------------------------------------------------------------------------------
def _trip(local: FakeClock, offset: int, rtt: int = 200_000) -> list[RoundTrip]:
    return [RoundTrip(local.t - rtt, local.t - rtt // 2 + offset, local.t)]


def test_unknown_until_measured():
    local = FakeClock()
    tb = TimeBase(local)
    assert not tb.known and tb.offset_ns is None
    with pytest.raises(LookupError):
        tb.to_robot_ns(local.t)
    assert tb.update(_trip(local, -5 * 10**9))
    assert tb.known and tb.offset_ns == -5 * 10**9 and tb.uncertainty_ns == 100_000
    assert tb.to_robot_ns(local.t) == local.t - 5 * 10**9
    assert tb.robot_now_ns() == local.t - 5 * 10**9
    assert tb.report()["offset_s"] == pytest.approx(-5.0)


def test_a_jump_is_counted_and_adopted_a_slow_drift_is_not_a_jump():
    local = FakeClock()
    tb = TimeBase(local, jump_tolerance_ns=2 * MS, drift_tolerance_ppm=200.0)
    tb.update(_trip(local, 1_000 * MS))
    local.t += 2 * 10**9
    tb.update(_trip(local, 1_000 * MS + 100_000))  # 50 ppm over 2 s: within the uncertainties
    assert tb.jumps == 0 and tb.drifts == 0
    local.t += 2 * 10**9
    tb.update(_trip(local, 1_000 * MS + 100_000 + 1_500_000))  # 0.75 ms/s beyond the uncertainties: a drift
    assert tb.jumps == 0 and tb.drifts == 1 and tb.drift_ppm == pytest.approx(750.0)
    local.t += 2 * 10**9
    tb.update(_trip(local, 3_000 * MS))  # 2 s: the robot PC rebooted, or this host slept
    assert tb.jumps == 1 and tb.max_jump_ns > 1_900 * MS
    assert tb.offset_ns == 3_000 * MS  # adopted: the newest measurement is the best knowledge


def test_a_too_uncertain_burst_is_not_adopted():
    local = FakeClock()
    tb = TimeBase(local, max_uncertainty_ns=2 * MS)
    assert not tb.update(_trip(local, 7, rtt=10 * MS))
    assert not tb.known and tb.too_uncertain == 1


def test_refresh_over_a_memory_bus_measures_a_shifted_server_clock():
    bus = MemoryBus("r1")
    shift = 7 * 10**9
    serve_clock(bus, lambda: time.monotonic_ns() + shift)
    tb = TimeBase(burst=4, spacing_s=0.0)
    assert tb.refresh(bus)
    assert abs(tb.offset_ns - shift) <= tb.uncertainty_ns
    assert tb.uncertainty_ns < 2 * MS


def test_refresh_without_a_server_leaves_it_unknown_and_start_keeps_trying():
    bus = MemoryBus("r1")
    tb = TimeBase(burst=2, spacing_s=0.0, timeout_s=0.05)
    assert not tb.refresh(bus) and tb.failures == 1 and "no queryable" in tb.last_error
    tb.start(bus, period_s=0.05, retry_s=0.01)
    try:
        time.sleep(0.05)
        assert not tb.known
        serve_clock(bus, lambda: time.monotonic_ns() - 3 * 10**9)  # the supervisor comes up
        deadline = time.monotonic() + 5.0
        while not tb.known and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        tb.stop()
    assert tb.known and abs(tb.offset_ns + 3 * 10**9) <= tb.uncertainty_ns


def test_a_malformed_reply_is_not_a_sample():
    bus = MemoryBus("r1")
    bus.queryable(CLOCK_KEY, lambda k, p: b"not a clock")
    tb = TimeBase(burst=3, spacing_s=0.0)
    assert not tb.refresh(bus) and not tb.known and "clock reply" in tb.last_error


def test_over_zenoh_on_loopback_a_client_measures_the_routers_shifted_clock():
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    shift = -4 * 10**9
    with ZenohBus("r1", listen=[ep], mode="router") as robot, \
            ZenohBus("r1", connect=[ep], mode="client", connect_timeout_s=10.0) as remote:
        serve_clock(robot, lambda: time.monotonic_ns() + shift)
        tb = TimeBase(burst=8, timeout_s=2.0, max_uncertainty_ns=50 * MS)  # a loaded 2-core VM
        deadline = time.monotonic() + 10.0
        while not tb.refresh(remote) and time.monotonic() < deadline:
            time.sleep(0.1)
    assert tb.known, tb.last_error
    assert abs(tb.offset_ns - shift) <= tb.uncertainty_ns
    print(f"\nZenoh loopback: offset {tb.offset_ns * 1e-9:+.6f} s ± {tb.uncertainty_ns * 1e-6:.3f} ms")


# --- frames in robot time ------------------------------------------------------------------------------------------
def test_frames_wait_for_the_offset_then_go_to_robot_time():
    local = FakeClock()
    tb = TimeBase(local)
    times = FrameTimes(tb, "local")
    fr = CameraFrame(local.t - 10 * MS, 3, Status.OK, points=np.zeros((8, 2)))
    assert times.to_robot(fr) is None and times.frames_without_time_base == 1
    tb.update(_trip(local, -5 * 10**9))
    out = times.to_robot(fr)
    assert out.t_ns == fr.t_ns - 5 * 10**9 and out.seq == 3 and out.points is fr.points
    assert times.camera_clock.now_ns() == local.t  # a local camera stamps by this host's clock
    robot = FrameTimes(tb, "robot")
    assert robot.to_robot(fr) is fr  # already in robot time
    assert robot.camera_clock.now_ns() == local.t - 5 * 10**9  # ... and its ages judged in robot time


def _dep(name: str, **camera):
    """A shipped deployment, its camera section updated with ``camera``."""
    from pathlib import Path

    from pbvic.config.deployment import load_deployment

    dep = load_deployment(Path(__file__).resolve().parents[1] / "deploy/config" / name)
    cam = dep.devices.camera.model_copy(update=camera)
    return dep.model_copy(update={"devices": dep.devices.model_copy(update={"camera": cam})})


def test_which_clock_a_camera_stamps_in():
    zen = _dep("sim-realtime-features.toml")
    cv = _dep("robot-c4g.toml")
    assert zen.devices.camera.stamps == "robot" and cv.devices.camera.stamps == "local"
    assert "stamps" not in zen.devices.camera.driver_kwargs() and "stamps" not in cv.devices.camera.driver_kwargs()
    # on the robot PC (a child of pbvic run): one clock, the simulation aids ignored
    env = {"PBVIC_SIM_CLOCK_SHIFT_S": "5"}
    child = frame_times_for(cv, standalone=False, environ=env)
    assert child.timebase.known and child.timebase.offset_ns == 0 and not child.timebase.measured
    # standalone (another host): measured, unknown until the robot PC answers
    remote = frame_times_for(cv, standalone=True, environ={})
    assert remote.timebase.measured and not remote.timebase.known and remote.restamp_ns == 0
    off = frame_times_for(cv, standalone=True, environ={"PBVIC_SIM_NO_TIMEBASE": "1"})
    assert off.timebase.known and off.timebase.offset_ns == 0
    # the aid: a simulated cell's Zenoh camera declared "local" stands for a camera on the shifted host
    local_zen = _dep("sim-realtime-features.toml", stamps="local")
    shifted = frame_times_for(local_zen, standalone=True, environ=env)
    assert shifted.restamp_ns == 5 * 10**9 and shifted.stamps == "local"
    assert shifted.timebase.local_now_ns() - time.monotonic_ns() == pytest.approx(5e9, abs=0.5e9)


def test_an_opencv_camera_stamps_local_time_only(tmp_path):
    from pbvic.config import ConfigError
    from pbvic.config.deployment import load_deployment

    root = __import__("pathlib").Path(__file__).resolve().parents[1]
    text = (root / "deploy/config/robot-c4g.toml").read_text()
    assert 'source = "/dev/video0"' in text
    text = text.replace('"../zenoh/', f'"{root}/deploy/zenoh/')  # the shipped access files
    (tmp_path / "r.toml").write_text(text.replace('source = "/dev/video0"', 'source = "/dev/video0"\nstamps = "robot"'))
    with pytest.raises(ConfigError, match="devices.camera.stamps"):
        load_deployment(tmp_path / "r.toml")


def test_a_bad_simulation_aid_is_a_config_error():
    from pbvic.config import ConfigError

    cv = _dep("robot-c4g.toml")
    with pytest.raises(ConfigError, match="PBVIC_SIM_CLOCK_SHIFT_S"):
        frame_times_for(cv, standalone=True, environ={"PBVIC_SIM_CLOCK_SHIFT_S": "soon"})


# --- the control side refuses an estimate from the future ---------------------------------------------------------
def _estimate(t_ns: int, seq: int = 1) -> bytes:
    est = ObjectEstimate(t_ns, seq, Status.OK, np.array([0.8, 0.0, 0.3]), np.array([1.0, 0, 0, 0]), np.eye(6) * 1e-6)
    return Estimate.from_object_estimate(est, frame_seq=seq).encode()


def test_control_link_rejects_an_estimate_stamped_in_the_future():
    bus = MemoryBus("r1")
    clock = FakeClock(50 * 10**9)
    link = ControlLink(bus, clock=clock, future_tolerance_ns=5 * MS)
    pub = bus.publisher(ESTIMATE_KEY)
    pub.put(_estimate(clock.t + 5 * 10**9, 1))  # an estimator 5 s ahead, without its time base
    assert link.take_estimate() is None
    assert link.future_rejected == 1 and link.estimates == 0 and link.max_future_lead_ns == 5 * 10**9
    pub.put(_estimate(clock.t + 4 * MS, 2))  # within the tolerance (the time base's uncertainty)
    est = link.take_estimate()
    assert est is not None and est.seq == 2 and link.estimates == 1
    pub.put(_estimate(clock.t - 40 * MS, 3))  # an exposure 40 ms ago: the usual case
    assert link.take_estimate().seq == 3
    assert link.future_rejected == 1


def test_control_link_without_a_clock_takes_every_estimate():
    bus = MemoryBus("r1")
    link = ControlLink(bus)
    bus.publisher(ESTIMATE_KEY).put(_estimate(10**18))
    assert link.take_estimate() is not None and link.future_rejected == 0


# --- the estimation process: no estimate before the offset, then in robot time ------------------------------------
def test_the_estimation_process_waits_for_the_offset_then_stamps_in_robot_time():
    """A standalone estimation process (as on another host, its clock 5 s ahead) with a camera stamping that
    host's clock, on a loopback Zenoh session (the smart camera is a Zenoh device): frames before the robot PC answers its clock give no estimate; after, every
    estimate is stamped in robot time (the frame's local stamp − 5 s)."""
    import threading

    from pbvic.objects import PAPER_LANDMARKS_O
    from pbvic.runtime.processes.estimation_process import EstimationProcess
    from pbvic.wire.timebase import shifted_clock

    dep = _dep("sim-realtime-features.toml", stamps="local")
    dep = dep.model_copy(update={"realtime": dep.realtime.model_copy(update={"estimation_cpus": None})})
    bus = ZenohBus(dep.robot, listen=[f"tcp/127.0.0.1:{free_tcp_port()}"], mode="peer")
    shift = 5 * 10**9
    local = shifted_clock(shift)
    times = FrameTimes(TimeBase(local, spacing_s=0.0, timeout_s=0.05), "local")
    proc = EstimationProcess(dep, bus, times=times)
    cell = proc.cell
    points = cell.camera.project(cell.object_position_m + PAPER_LANDMARKS_O @ cell.prior_R.T)
    feats, estimates = bus.publisher("camera/features"), bus.queue("estimator/pose", 1024)
    sent: dict[int, int] = {}
    seq = 0

    def frames(n: int) -> None:
        nonlocal seq
        from pbvic.wire.messages import Features

        for _ in range(n):
            seq += 1
            sent[seq] = local() - 5 * MS  # exposed 5 ms ago, by this host's clock
            feats.put(Features(sent[seq], seq, Status.OK, points).encode())
            time.sleep(0.04)

    stop = threading.Event()
    proc.activate()  # the time base starts asking; nothing answers yet
    worker = threading.Thread(target=proc.run, args=(stop, 0.0), daemon=True)
    worker.start()
    try:
        frames(10)
        assert estimates.drain() == [] and times.frames_without_time_base >= 5
        serve_clock(bus)  # the robot PC's supervisor comes up: its clock is this machine's monotonic one
        deadline = time.monotonic() + 10.0
        while not times.timebase.known and time.monotonic() < deadline:
            time.sleep(0.01)
        assert times.timebase.known, times.report()
        frames(15)
        deadline = time.monotonic() + 10.0
        got = []
        while len(got) < 5 and time.monotonic() < deadline:
            got += [Estimate.decode(p).value for _, p in estimates.drain()]
            time.sleep(0.02)
    finally:
        stop.set()
        worker.join(timeout=10.0)
        proc.close()
        bus.close()
    assert len(got) >= 5, proc.final
    unc = times.timebase.uncertainty_ns
    for e in got:  # each stamped with one frame's exposure (sent after the offset was known), less 5 s
        k = min(sent, key=lambda i: abs(e.t_ns - (sent[i] - shift)))
        assert k > 10 and abs(e.t_ns - (sent[k] - shift)) <= unc + 1, (e.t_ns, sent[k], unc)
        assert e.t_ns <= time.monotonic_ns()  # in the robot PC's clock: in the past, not 5 s ahead
    assert proc.final["time_base"]["frames_without_time_base"] >= 5
