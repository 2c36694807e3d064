"""The runtime bus: MemoryBus semantics, ZenohBus between two sessions joined only by explicit TCP endpoints
on 127.0.0.1 (in one process and between two processes), drop counting, liveliness, queries, and a clear
error within 5 s for an endpoint that does not answer."""

from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from pbvic.wire import messages as m
from pbvic.wire.bench_bus import END, KEY, expected_estimate, spawn_publisher
from pbvic.wire.bus import BusError, MemoryBus, ZenohBus, check_key, key_matches
from pbvic.wire.zenoh_config import free_tcp_port, is_loopback, zenoh_config
from pbvic.types import Status
from conftest import wait_until


def timing(seq: int) -> bytes:
    return m.Timing(seq, seq, "control", seq, 0, 0, 1, 2, 3, 4, 0, 5, 6).encode()


# --- keys -------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("key", ["estimator/pose", "a", "timing/control", "a-b_c.d/e1"])
def test_valid_keys(key):
    assert check_key(key) == key


@pytest.mark.parametrize("key,wild", [("", False), ("/a", False), ("a/", False), ("a//b", False), ("a/*", False),
                                      ("a/b*", True), ("a/**/**", True), ("**/*/a", True), ("a/#", False), ("a b", False),
                                      ("a/$*", True), (None, False), ("a?x", False)])
def test_invalid_keys(key, wild):
    with pytest.raises(ValueError, match="bus key"):
        check_key(key, wildcards=wild)


chunk = st.sampled_from(["a", "b", "c"])
pattern_chunk = st.sampled_from(["a", "b", "*", "**"])


@settings(max_examples=400, deadline=None)
@given(st.lists(pattern_chunk, min_size=1, max_size=5), st.lists(chunk, min_size=1, max_size=5))
def test_key_matching_agrees_with_zenoh(pat, key):
    pattern, concrete = "/".join(pat), "/".join(key)
    try:
        check_key(pattern, wildcards=True)
    except ValueError:
        return  # '**/**' and '**/*' are not canonical: zenoh refuses them too
    assert key_matches(pattern, concrete) == zenoh.KeyExpr(pattern).intersects(zenoh.KeyExpr(concrete))


# --- MemoryBus --------------------------------------------------------------------------------------------------
def test_memory_bus_delivers_synchronously_with_the_robot_prefix():
    bus = MemoryBus("r1")
    assert bus.key("estimator/pose") == "pbvic/r1/estimator/pose"
    lat, q = bus.latest("estimator/pose"), bus.queue("estimator/pose", 8)
    pub = bus.publisher("estimator/pose", realtime=True, express=True)
    assert pub.matched()
    assert lat.take() is None and q.drain() == []
    pub.put(b"one")
    assert lat.take() == b"one" and lat.take() is None  # delivered inside put(), taken once
    pub.put(b"two")
    pub.put(bytearray(b"three"))
    assert lat.take() == b"three"  # the newest only
    assert q.drain() == [("estimator/pose", b"one"), ("estimator/pose", b"two"), ("estimator/pose", b"three")]
    assert q.drain() == [] and q.dropped == 0 and pub.sent == 3
    with pytest.raises(TypeError, match="bytes"):
        pub.put("text")


def test_memory_queue_drops_the_oldest_and_counts():
    bus = MemoryBus("r")
    q = bus.queue("control/rows", 4)
    pub = bus.publisher("control/rows")
    for i in range(10):
        pub.put(bytes([i]))
    assert [p for _, p in q.drain()] == [bytes([i]) for i in range(6, 10)]
    assert q.dropped == 6 and q.capacity == 4
    with pytest.raises(ValueError, match="capacity"):
        bus.queue("x", 0)


def test_memory_wildcards_deliver_keys_and_nothing_else():
    bus = MemoryBus("r")
    allq, arm, one = bus.queue("**", 16), bus.queue("arm/*", 16), bus.queue("timing/*", 16)
    for k in ("arm/state", "timing/control", "estimator/pose", "arm/state/extra"):
        bus.publisher(k).put(k.encode())
    assert [k for k, _ in allq.drain()] == ["arm/state", "timing/control", "estimator/pose", "arm/state/extra"]
    assert arm.drain() == [("arm/state", b"arm/state")]
    assert one.drain() == [("timing/control", b"timing/control")]
    with pytest.raises(ValueError, match="wildcards"):
        bus.latest("arm/*")
    with pytest.raises(ValueError, match="wildcards"):
        bus.publisher("arm/*")
    assert bus.publisher("nobody/listens").matched()  # "**" does
    allq.close()
    assert not bus.publisher("nobody/listens").matched() and bus.publisher("arm/x").matched()


def test_memory_close_and_closed_handles():
    bus = MemoryBus("r")
    q = bus.queue("a", 4)
    pub = bus.publisher("a")
    q.close()
    pub.put(b"x")
    assert q.drain() == [] and pub.sent == 1
    pub.close()
    pub.put(b"y")
    assert pub.failed == 1
    with bus:
        pass
    assert bus.closed
    b2 = MemoryBus("r")
    pub2 = b2.publisher("a")
    b2.close()
    pub2.put(b"z")
    assert pub2.failed == 1
    for declare in (lambda: bus.publisher("a"), lambda: bus.latest("a"), lambda: bus.queue("a"),
                    lambda: bus.alive("x"), lambda: bus.on_alive("**", print), lambda: bus.queryable("c", print)):
        with pytest.raises(BusError, match="closed"):
            declare()


def test_memory_liveliness():
    bus = MemoryBus("r")
    seen = []
    ctl = bus.alive("control")
    w = bus.on_alive("**", lambda name, alive: seen.append((name, alive)))
    assert seen == [("control", True)]  # existing tokens first
    est = bus.alive("estimation")
    bus.on_alive("estimation", lambda n, a: 1 / 0)  # a failing callback is counted, not raised
    est.close()
    est.close()
    ctl.close()
    assert seen == [("control", True), ("estimation", True), ("estimation", False), ("control", False)]
    assert bus.callback_errors == 2
    w.close()
    bus.alive("later").close()
    assert len(seen) == 4


def test_memory_query():
    bus = MemoryBus("r")
    bus.queryable("cmd/**", lambda key, payload: key.encode() + b":" + payload)
    bus.queryable("cmd/fail", lambda key, payload: (_ for _ in ()).throw(RuntimeError("refused")))
    assert bus.query("cmd/mode", b"hold") == b"cmd/mode:hold"
    with pytest.raises(BusError, match="no queryable"):
        bus.query("info/none")
    h = MemoryBus("r")
    h.queryable("cmd/fail", lambda key, payload: (_ for _ in ()).throw(RuntimeError("refused")))
    with pytest.raises(BusError, match="refused"):
        h.query("cmd/fail")


# --- zenoh config -----------------------------------------------------------------------------------------------
def test_zenoh_config_is_explicit_and_loopback():
    assert is_loopback("tcp/127.0.0.1:7447") and is_loopback("tcp/[::1]:7447") and is_loopback("unixsock-stream//tmp/s")
    assert not is_loopback("tcp/192.168.1.2:7447")
    cfg = zenoh_config(connect=["tcp/127.0.0.1:7447"], connect_timeout_s=2.0, user="u", password="p")
    assert cfg.get_json("scouting/multicast/enabled") == "false" and cfg.get_json("listen/endpoints") == "[]"
    assert cfg.get_json("connect/timeout_ms") == "2000" and cfg.get_json("connect/exit_on_failure") == "true"
    with pytest.raises(ValueError, match="not loopback"):
        zenoh_config(connect=["tcp/10.0.0.2:7447"])
    zenoh_config(connect=["tcp/10.0.0.2:7447"], allow_remote=True)
    for bad, match in (({}, "explicit"), ({"listen": ["tcp/127.0.0.1:1"], "mode": "client"}, "client"),
                       ({"listen": ["7447"]}, "endpoint"), ({"listen": ["tcp/127.0.0.1:1"], "mode": "robot"}, "mode"),
                       ({"connect": ["tcp/127.0.0.1:1"], "user": "u"}, "usrpwd"),
                       ({"connect": ["tcp/127.0.0.1:1"], "connect_timeout_s": 0}, "connect_timeout_s")):
        with pytest.raises(ValueError, match=match):
            zenoh_config(**bad)


# --- ZenohBus between two sessions -------------------------------------------------------------------------------
@pytest.fixture
def zpair():
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    a = ZenohBus("zt", listen=[ep])
    b = ZenohBus("zt", connect=[ep])
    yield a, b
    b.close()
    a.close()


def test_zenoh_round_trip_latest_and_queue(zpair):
    a, b = zpair
    lat, q = a.latest("estimator/pose"), a.queue("estimator/pose", 64)
    pub = b.publisher("estimator/pose", realtime=True, express=True)
    assert pub.matched(10.0)
    msgs = [expected_estimate(i, 0, 1000 + i).encode() for i in range(5)]
    for data in msgs:
        pub.put(data)
    got = []
    assert wait_until(lambda: got.extend(q.drain()) or len(got) == 5)
    assert got == [("estimator/pose", d) for d in msgs] and q.dropped == 0
    assert lat.take() == msgs[-1] and lat.take() is None  # RingChannel(1): the newest only
    d = m.Estimate.decode(msgs[-1]).value
    assert d.seq == 4 and d.status is Status.OK and pub.sent == 5 and pub.failed == 0


def test_zenoh_publisher_qos(zpair):
    a, b = zpair
    seen = []
    a.session.declare_subscriber(a.key("q/*", wildcards=True), lambda s: seen.append((str(s.key_expr), s.priority, s.express,
                                                                      s.congestion_control)))
    rt, data = b.publisher("q/rt", realtime=True, express=True), b.publisher("q/data")
    assert rt.matched(10.0) and data.matched(10.0)
    rt.put(b"1")
    data.put(b"2")
    assert wait_until(lambda: len(seen) == 2)
    qos = {k: tuple(v) for k, *v in seen}
    assert qos["pbvic/zt/q/rt"] == (zenoh.Priority.REAL_TIME, True, zenoh.CongestionControl.DROP)
    assert qos["pbvic/zt/q/data"] == (zenoh.Priority.DATA, False, zenoh.CongestionControl.DROP)


def test_zenoh_queue_counts_drops_from_sequence_gaps(zpair):
    a, b = zpair
    q = a.queue("timing/*", 4)
    pub = b.publisher("timing/control")
    assert pub.matched(10.0)
    pub.put(timing(0))
    assert wait_until(lambda: len(q.drain()) == 1)  # the first sample of a key is the reference
    for i in range(1, 11):
        pub.put(timing(i))
    time.sleep(0.3)  # all ten arrive; the ring keeps the newest four
    got = q.drain()
    assert [m.peek_header(p).seq for _, p in got] == [7, 8, 9, 10] and q.dropped == 6
    for i in (11, 13, 3):  # a gap of one, then a restarted publisher (sequence back): not a drop
        pub.put(timing(i))
        time.sleep(0.05)
    assert wait_until(lambda: got.extend(q.drain()) or len(got) == 7)
    assert q.dropped == 7
    pub.put(b"not a pbvic message")
    assert wait_until(lambda: got.extend(q.drain()) or len(got) == 8)
    assert got[-1] == ("timing/control", b"not a pbvic message") and q.dropped == 7


def test_zenoh_wildcards_keys_and_robot_isolation(zpair):
    a, b = zpair
    allq = a.queue("**", 32)
    other = ZenohBus("other", connect=[a.listen[0]])
    try:
        pubs = [b.publisher(k) for k in ("arm/state", "control/status")] + [other.publisher("arm/state")]
        assert all(p.matched(10.0) for p in pubs[:2])
        for p in pubs:
            p.put(p.key.encode())
        got = []
        assert wait_until(lambda: got.extend(allq.drain()) or len(got) >= 2)
        time.sleep(0.2)
        got.extend(allq.drain())
        assert sorted(got) == [("arm/state", b"arm/state"), ("control/status", b"control/status")]
    finally:
        other.close()


def test_zenoh_liveliness(zpair):
    a, b = zpair
    seen = []
    lock = threading.Lock()

    def cb(name, alive):
        with lock:
            seen.append((name, alive))

    ctl = b.alive("control")
    w = a.on_alive("**", cb)
    assert wait_until(lambda: ("control", True) in seen)  # history: an existing token
    est = b.alive("estimation")
    assert wait_until(lambda: ("estimation", True) in seen)
    est.close()
    assert wait_until(lambda: ("estimation", False) in seen)
    a.on_alive("control", lambda n, al: 1 / 0)
    assert wait_until(lambda: a.callback_errors == 1)
    ctl.close()
    assert wait_until(lambda: ("control", False) in seen)
    w.close()


def test_zenoh_liveliness_lost_with_the_session(zpair):
    a, _ = zpair
    seen = []
    a.on_alive("**", lambda n, al: seen.append((n, al)))
    c = ZenohBus("zt", connect=[a.listen[0]])
    c.alive("estimation")
    assert wait_until(lambda: ("estimation", True) in seen)
    c.close()  # the process going away withdraws its tokens
    assert wait_until(lambda: ("estimation", False) in seen)


def test_zenoh_query(zpair):
    a, b = zpair
    a.queryable("cmd/**", lambda key, payload: b"ack " + key.encode() + b" " + payload)
    a.queryable("info/fail", lambda key, payload: (_ for _ in ()).throw(ValueError("bad mode")))
    assert wait_until(lambda: _answers(b, "cmd/mode"))
    assert b.query("cmd/mode", b"hold") == b"ack cmd/mode hold"
    with pytest.raises(BusError, match="bad mode"):
        b.query("info/fail")
    t0 = time.monotonic()
    with pytest.raises(BusError, match="pbvic/zt/none/here.*no queryable"):
        b.query("none/here", timeout_s=0.5)
    assert time.monotonic() - t0 < 2.0


def _answers(bus, key) -> bool:
    try:
        bus.query(key, b"", timeout_s=0.5)
        return True
    except BusError:
        return False


def test_zenoh_closed_bus():
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    bus = ZenohBus("zt", listen=[ep])
    pub, lat, q = bus.publisher("a"), bus.latest("a"), bus.queue("a")
    bus.close()
    bus.close()
    pub.put(b"x")  # never raises into a loop
    assert pub.failed == 1 and lat.take() is None and q.drain() == []
    with pytest.raises(BusError, match="closed"):
        bus.publisher("a")


# --- two processes ----------------------------------------------------------------------------------------------
def test_zenoh_round_trip_between_two_processes():
    """A child process connects to our listening bus over tcp/127.0.0.1 and publishes estimates."""
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    n = 60
    with ZenohBus("proc", listen=[ep]) as bus:
        q, lat = bus.queue(KEY, 256), bus.latest(KEY)
        proc = spawn_publisher(ep, f"{n}@200", robot="proc")
        try:
            got = []
            assert wait_until(lambda: got.extend(q.drain()) or (got and got[-1][1] == END), 30.0), \
                proc.stderr.read() if proc.poll() is not None else "child still running"
            assert proc.wait(10.0) == 0
        finally:
            if proc.poll() is None:
                proc.kill()
        stats = m.DecodeStats()
        values = [m.Estimate.decode(p, stats).value for _, p in got if p != END]
        assert stats.accepted == n and stats.total_rejected == 0 and q.dropped == 0
        assert [v.seq for v in values] == list(range(n))
        for v in values:
            ref = expected_estimate(v.seq, 0, v.t_ns)
            assert np.array_equal(v.p, ref.p) and np.array_equal(v.q, ref.q) and np.array_equal(v.P, ref.P)
            assert v.contact_rows == ref.contact_rows
        assert all(0 < time.monotonic_ns() - v.t_ns < 60e9 for v in values)  # one clock across processes
        assert lat.take() == END  # the newest only


# --- endpoints that do not answer ---------------------------------------------------------------------------------
def _open_error(**kw) -> tuple[str, float]:
    t0 = time.monotonic()
    with pytest.raises(BusError) as ei:
        ZenohBus("zt", **kw)
    return str(ei.value), time.monotonic() - t0


def test_closed_port_is_a_clear_error_within_5_s():
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    msg, dt = _open_error(connect=[ep])
    assert dt < 5.0 and ep in msg and "did not answer" in msg


def test_silent_listener_is_a_clear_error_within_5_s():
    """Something accepts the TCP connection but never speaks zenoh (a wrong service, a hung process)."""
    with socket.socket() as srv:
        srv.bind(("127.0.0.1", 0))
        srv.listen(8)
        ep = f"tcp/127.0.0.1:{srv.getsockname()[1]}"
        msg, dt = _open_error(connect=[ep], mode="client")
    assert dt < 5.0 and ep in msg and "did not answer" in msg


def test_only_the_silent_endpoint_is_named():
    good = f"tcp/127.0.0.1:{free_tcp_port()}"
    bad = f"tcp/127.0.0.1:{free_tcp_port()}"
    with ZenohBus("zt", listen=[good]):
        msg, dt = _open_error(connect=[good, bad])
    assert dt < 5.0 and bad in msg and good not in msg


def test_listen_on_a_busy_port_names_it():
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    with ZenohBus("zt", listen=[ep]):
        msg, dt = _open_error(listen=[ep])
    assert ep in msg and "cannot listen" in msg and dt < 5.0


def test_usrpwd(tmp_path):
    users = tmp_path / "users.txt"
    users.write_text("monitor:monpw\n")
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    with ZenohBus("zt", listen=[ep], dictionary_file=str(users)) as a:
        with ZenohBus("zt", connect=[ep], user="monitor", password="monpw") as b:
            lat = a.latest("x")
            pub = b.publisher("x")
            assert pub.matched(10.0)
            pub.put(b"hello")
            assert wait_until(lambda: lat.take() == b"hello")
        msg, dt = _open_error(connect=[ep], user="monitor", password="wrong")
        assert ep in msg and "monitor" in msg and dt < 5.0


def test_connector_reconnects_when_the_listener_restarts():
    """A restarted process that listens is found again by a bus that connected to it (background retries)."""
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    a = ZenohBus("zt", listen=[ep])
    b = ZenohBus("zt", connect=[ep])
    try:
        pub = b.publisher("estimator/pose")
        a.latest("estimator/pose")
        assert pub.matched(10.0)
        a.close()
        a = ZenohBus("zt", listen=[ep])
        lat = a.latest("estimator/pose")
        assert wait_until(lambda: pub.put(b"again") or lat.take() == b"again", 10.0)
    finally:
        b.close()
        a.close()


def test_bench_estimate_latency_smoke():
    from pbvic.wire.bench_bus import bench_estimate_latency

    r = bench_estimate_latency(warmup=10, samples=100, samples_26hz=5)  # no timing assertions: shared machine
    lat, info = r["zenoh_estimate_latency_us"], r["zenoh_estimate_latency_info"]
    assert 0 < lat["p50"] <= lat["p99"] and info["rejected"] == 0
    assert info["samples"] + info["lost"] >= 100 and info["samples"] >= 90 and info["at_26hz"]["n"] <= 5
    assert info["bytes"] == 432
