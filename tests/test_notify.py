"""The sd_notify protocol without libsystemd (pbvic/runtime/service/notify.py): datagrams on a socket of the test's
own, the WATCHDOG_USEC / WATCHDOG_PID rules, and the watchdog that pings only while the watched loop is healthy."""

from __future__ import annotations

import os
import socket
import threading
import time

import pytest
from hypothesis import given
from hypothesis import strategies as st

from pbvic.runtime.service.notify import Notifier, StatusFreshness, Watchdog, WatchdogThread, child_environment


@pytest.fixture
def notify_socket(tmp_path):
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    path = str(tmp_path / "notify")
    s.bind(path)
    s.settimeout(2.0)
    yield s, path
    s.close()


def _recv(s) -> list[str]:
    return s.recv(4096).decode().split("\n")


def test_messages_arrive_as_one_datagram_each(notify_socket):
    s, path = notify_socket
    n = Notifier({"NOTIFY_SOCKET": path})
    assert n.enabled and n.watchdog_s is None
    assert n.ready("inactive: wait")
    assert _recv(s) == ["READY=1", "STATUS=inactive: wait"]
    assert n.status("active:\n approach")  # one line, white space collapsed
    assert _recv(s) == ["STATUS=active: approach"]
    assert not n.status("active: approach")  # unchanged: not sent again
    assert n.watchdog()
    assert _recv(s) == ["WATCHDOG=1"]
    assert n.stopping()
    assert _recv(s) == ["STOPPING=1"]
    assert n.sent == 4 and n.errors == 0


def test_abstract_namespace_socket():
    name = f"pbvic-test-{os.getpid()}"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind("\0" + name)
    s.settimeout(2.0)
    try:
        assert Notifier({"NOTIFY_SOCKET": "@" + name}).ready()
        assert _recv(s) == ["READY=1"]
    finally:
        s.close()


def test_without_a_socket_nothing_is_sent_and_nothing_raises(tmp_path):
    n = Notifier({})
    assert not n.enabled and not n.ready() and not n.watchdog() and n.sent == 0
    gone = Notifier({"NOTIFY_SOCKET": str(tmp_path / "nobody-listens")})
    assert gone.enabled and not gone.ready() and gone.errors == 1  # counted, never raised
    assert not Notifier({"NOTIFY_SOCKET": "relative/path"}).enabled


@pytest.mark.parametrize("env, expected", [
    ({"WATCHDOG_USEC": "2000000"}, 2.0),
    ({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "4242"}, 2.0),  # this process's pid
    ({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "4243"}, None),  # another process's watchdog
    ({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "x"}, None),
    ({"WATCHDOG_USEC": "0"}, None),
    ({"WATCHDOG_USEC": "-5"}, None),
    ({"WATCHDOG_USEC": "2s"}, None),
    ({}, None),
])
def test_watchdog_usec_and_pid(env, expected):
    assert Notifier({"NOTIFY_SOCKET": "/run/x", **env}, pid=4242).watchdog_s == expected


@given(st.text(max_size=40), st.text(max_size=40))
def test_malformed_watchdog_variables_never_raise(usec, pid):
    n = Notifier({"NOTIFY_SOCKET": "@x", "WATCHDOG_USEC": usec, "WATCHDOG_PID": pid}, pid=1)
    assert n.watchdog_s is None or n.watchdog_s > 0


def test_the_watchdog_pings_at_a_quarter_of_the_interval_only_while_healthy(notify_socket):
    s, path = notify_socket
    wd = Watchdog(Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "1000000"}))
    assert wd.enabled and wd.interval_s == 0.25  # a gap between pings stays well under half the interval
    assert wd.tick(True, now=10.0) and _recv(s) == ["WATCHDOG=1"]
    assert not wd.tick(True, now=10.2)  # not due yet
    assert not wd.tick(False, now=10.3) and wd.withheld == 1  # due, but the loop is not healthy
    assert not wd.tick(False, now=12.0)
    assert wd.tick(True, now=12.05) and _recv(s) == ["WATCHDOG=1"]  # health back: one ping, no burst
    assert not wd.tick(True, now=12.1)
    assert wd.pings == 2 and wd.max_gap_s == pytest.approx(2.05)


def test_the_watchdog_thread_pings_while_the_caller_is_busy_and_only_while_healthy(notify_socket):
    s, path = notify_socket
    healthy = threading.Event()
    healthy.set()
    wd = Watchdog(Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "400000"}))  # a ping every 0.1 s
    th = WatchdogThread(wd, healthy.is_set).start()
    try:
        time.sleep(1.0)  # this thread does something long: the pings go on
        assert wd.pings >= 3, wd.pings
        healthy.clear()
        time.sleep(0.2)
        n = wd.pings
        time.sleep(0.6)
        assert wd.pings == n and wd.withheld >= 1  # unhealthy: no ping
        healthy.set()
        deadline = time.monotonic() + 5.0
        while wd.pings == n and time.monotonic() < deadline:
            time.sleep(0.02)
        assert wd.pings > n
    finally:
        th.stop()
    n = wd.pings
    time.sleep(0.3)
    assert wd.pings == n  # stopped


def test_the_watchdog_thread_counts_a_failing_health_question_as_unhealthy(notify_socket):
    _, path = notify_socket
    wd = Watchdog(Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "400000"}))
    th = WatchdogThread(wd, lambda: 1 / 0).start()
    try:
        deadline = time.monotonic() + 5.0
        while th.errors < 3 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert th.errors >= 3 and wd.pings == 0
    finally:
        th.stop()


def test_no_watchdog_without_the_variables(notify_socket):
    _, path = notify_socket
    wd = Watchdog(Notifier({"NOTIFY_SOCKET": path}))
    assert not wd.enabled and not wd.tick(True)


def test_status_freshness():
    f = StatusFreshness(0.5)
    assert not f.fresh(100.0) and f.age(100.0) is None
    f.feed(100.0)
    assert f.fresh(100.4) and not f.fresh(100.6) and f.age(100.6) == pytest.approx(0.6)


def test_children_do_not_get_the_notify_variables():
    env = {"NOTIFY_SOCKET": "/run/x", "WATCHDOG_USEC": "1", "WATCHDOG_PID": "2", "PATH": "/bin"}
    assert child_environment(env) == {"PATH": "/bin"}
