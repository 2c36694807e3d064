"""The controller-clocked cyclic UDP core: sequence accounting, source locking, late replies, errors."""

import math
import socket
import time

import pytest
from hypothesis import given, settings, strategies as st

from drivers.udp_cyclic import (
    DUPLICATE,
    NEW,
    OLD,
    REORDERED,
    CyclicEmulator,
    CyclicUdpServer,
    FaultPlan,
    Malformed,
    SeqTracker,
    wrap_delta,
)
from drivers.c4g import SEQ_MAX, next_seq, seq_delta
from conftest import wait_until


class EchoCodec:
    """4-byte big-endian sequence number; reply = the same bytes. b'BAD!' is malformed."""

    def __init__(self):
        self.resets = 0
        self.lost = 0
        self.kinds = []

    def delta(self, seq, last):
        return seq - last

    def decode(self, view, t_ns):
        if len(view) != 4 or bytes(view) == b"BAD!":
            raise Malformed("size")
        self._b = bytes(view)
        return int.from_bytes(self._b, "big")

    def reply(self, kind, t_ns):
        self.kinds.append(kind)
        return self._b

    def on_stream_reset(self, t_ns):
        self.resets += 1

    def on_lost(self, t_ns):
        self.lost += 1


def test_tracker_gaps_duplicates_reordering_exact():
    t = SeqTracker(lambda a, b: a - b, window=8)
    kinds = [t.classify(s) for s in (1, 2, 4, 3, 3, 7, 5, 6, 7, 20, 11, 1)]
    assert kinds == [NEW, NEW, NEW, REORDERED, DUPLICATE, NEW, REORDERED, REORDERED, DUPLICATE, NEW, OLD, OLD]
    # gaps: 3 (filled), 5, 6 (filled), 8..19 = 12 missing, then 11 too old (window 8) stays missing
    assert t.missed == 12 and t.reordered == 3 and t.duplicates == 2 and t.too_old == 2


def test_c4g_sequence_wraps_above_0x7fff_to_1():
    assert next_seq(SEQ_MAX - 1) == SEQ_MAX and next_seq(SEQ_MAX) == 1
    t = SeqTracker(seq_delta)
    for s in (SEQ_MAX - 2, SEQ_MAX - 1, SEQ_MAX, 1, 2, 4):
        assert t.classify(s) == NEW
    assert t.missed == 1 and t.classify(SEQ_MAX) == DUPLICATE and t.classify(3) == REORDERED and t.missed == 0


@settings(max_examples=300, deadline=None)
@given(st.integers(1, SEQ_MAX), st.integers(-1000, 1000))
def test_wrap_delta_inverts_stepping(start, d):
    s = (start - 1 + d) % SEQ_MAX + 1
    assert wrap_delta(s, start, 1, SEQ_MAX) == d


def _client():
    c = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    c.bind(("127.0.0.1", 0))
    c.settimeout(1.0)
    return c


def test_server_counts_malformed_foreign_late_and_suppressed():
    codec = EchoCodec()
    srv = CyclicUdpServer(codec, "127.0.0.1", 0, deadline_s=0.002, lost_after_s=0.5)
    srv.start()
    a, b = _client(), _client()
    try:
        srv.reply_delay_fn = lambda seq: {5: 0.01, 6: math.inf}.get(seq, 0.0)
        addr = ("127.0.0.1", srv.port)
        for s in range(1, 9):
            a.sendto(s.to_bytes(4, "big"), addr)
            if s == 3:
                a.sendto(b"BAD!", addr)
                a.sendto(b"xy", addr)
                b.sendto((3).to_bytes(4, "big"), addr)  # a second client while the stream is live
            if s != 6:
                assert a.recv(16) == s.to_bytes(4, "big")  # reply goes to the source address
            time.sleep(0.003)
        assert wait_until(lambda: srv.counters.received == 8)
        c = srv.counters
        assert (c.malformed, c.foreign, c.missed, c.duplicates) == (2, 1, 0, 0)
        assert c.late_replies >= 1 and c.suppressed_replies == 1 and c.replies_sent == 7
        # silence > lost_after_s: reported (on_lost); then another client (b) takes over: a new stream
        assert wait_until(lambda: codec.lost == 1, 2.0)
        b.sendto((100).to_bytes(4, "big"), addr)
        assert b.recv(16) == (100).to_bytes(4, "big")
        assert c.stream_starts == 2 and codec.resets == 2 and c.missed == 0 and c.streams_lost == 1
        assert c.silences == 1
    finally:
        srv.close()
        a.close()
        b.close()


def test_configuration_errors_name_the_setting():
    with pytest.raises(ValueError, match="host"):
        CyclicUdpServer(EchoCodec(), "localhost.invalid", 0)
    with pytest.raises(ValueError, match="host"):
        CyclicUdpServer(EchoCodec(), "300.1.2.3", 0)
    with pytest.raises(ValueError, match="port"):
        CyclicUdpServer(EchoCodec(), "127.0.0.1", 70000)
    s1 = CyclicUdpServer(EchoCodec(), "127.0.0.1", 0)
    p = s1.open()
    try:
        with pytest.raises(ValueError, match="port"):
            CyclicUdpServer(EchoCodec(), "127.0.0.1", p).open()
    finally:
        s1.close()
    with pytest.raises(ValueError, match="host"):
        CyclicEmulator(port=1000, host="10.1.2.3")


def test_fault_plan_is_deterministic_per_seed():
    r = {"drop": 0.01, "duplicate": 0.01, "reorder": 0.005, "malformed": 0.01, "delay": 0.002}
    a, b, c = FaultPlan.random(7, 2000, r), FaultPlan.random(7, 2000, r), FaultPlan.random(8, 2000, r)
    assert a == b and a != c
    cycles = [k for kind in ("drop", "duplicate", "reorder", "malformed") for k in getattr(a, kind)] + list(a.delay)
    assert len(cycles) == len(set(cycles)) and sum(a.counts().values()) == len(cycles)


def test_a_pause_from_the_same_source_continues_the_stream_a_restarted_sequence_does_not():
    codec = EchoCodec()
    srv = CyclicUdpServer(codec, "127.0.0.1", 0, lost_after_s=0.05, reorder_window=64)
    srv.start()
    a = _client()
    addr = ("127.0.0.1", srv.port)

    def send(seq):
        a.sendto(seq.to_bytes(4, "big"), addr)
        assert a.recv(16) == seq.to_bytes(4, "big")

    try:
        for s in range(1, 6):
            send(s)
        c = srv.counters
        assert wait_until(lambda: codec.lost == 1, 2.0)  # silent: reported once, not reset
        send(6)  # the pause ends: the same stream, nothing missed
        assert (c.stream_starts, codec.resets, c.silences, c.missed) == (1, 1, 1, 0)
        assert wait_until(lambda: codec.lost == 2, 2.0)
        send(1000)  # the sequence counted on through the pause: the same stream, the gap is missed cycles
        assert (c.stream_starts, codec.resets, c.silences, c.missed) == (1, 1, 2, 993)
        assert wait_until(lambda: codec.lost == 3, 2.0)
        send(3)  # far behind the window after a silence: the controller restarted its sequence
        assert (c.stream_starts, codec.resets, c.streams_lost, c.too_old) == (2, 2, 1, 0)
        send(960)
        send(4)  # far behind the window without a silence: only counted, the stream goes on
        assert c.too_old == 1 and c.stream_starts == 2 and c.missed == 993 + 956
    finally:
        srv.close()
        a.close()


def test_arrival_is_the_kernel_stamp_time_queued_in_the_socket_counts():
    """A datagram that waits 30 ms in the socket before the thread reads it is answered 30 ms late: the
    kernel's receive stamp sees it, a stamp taken after ``recvfrom`` would not."""
    codec = EchoCodec()
    srv = CyclicUdpServer(codec, "127.0.0.1", 0, deadline_s=0.002)
    srv.open()
    assert srv.kernel_stamps  # Linux: SO_TIMESTAMPNS
    a = _client()
    try:
        t0 = time.monotonic_ns()
        a.sendto((1).to_bytes(4, "big"), ("127.0.0.1", srv.port))
        time.sleep(0.03)
        srv.start()
        assert a.recv(16) == (1).to_bytes(4, "big")
        assert wait_until(lambda: srv.counters.replies_sent == 1)
        c = srv.counters
        assert c.late_replies == 1 and list(srv.late_seqs) == [1] and c.stamp_fallbacks == 0
        assert 0.025e9 < c.max_queue_ns <= c.max_latency_ns < 2e9
        assert t0 <= srv.t_last_ns < t0 + 0.01e9  # the arrival, not when the thread got to it
        split = srv.latency_split_us()
        assert split["socket_to_reply"]["n"] == 1 and split["queue"]["max"] > 25e3 and split["user"]["max"] < 25e3
        # the same datagram read without kernel stamps: the queueing time is invisible
        srv2 = CyclicUdpServer(EchoCodec(), "127.0.0.1", 0, deadline_s=0.002, kernel_stamps=False)
        srv2.open()
        a.sendto((1).to_bytes(4, "big"), ("127.0.0.1", srv2.port))
        time.sleep(0.03)
        srv2.start()
        assert a.recv(16) == (1).to_bytes(4, "big")
        assert wait_until(lambda: srv2.counters.replies_sent == 1)
        assert not srv2.kernel_stamps and srv2.counters.late_replies == 0
        srv2.close()
    finally:
        srv.close()
        a.close()
