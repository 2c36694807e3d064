"""The socketcand server (drivers/emulators/socketcand_server.py): its parser on malformed input (hypothesis),
its frames read by python-can's own socketcand client code, the handshake and raw mode over loopback TCP with
python-can's ``socketcand`` interface, and the CAN F/T driver against the CAN F/T emulator through it."""

from __future__ import annotations

import socket
import time

import can
import numpy as np
from can.interfaces.socketcand.socketcand import (convert_ascii_message_to_can_message,
                                                  convert_can_message_to_ascii_message)
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.can_ft import CanFTSensor
from drivers.emulators.can_ft_emulator import CanFTEmulator
from drivers.emulators.socketcand_server import MAX_ELEMENT, SocketcandParser, SocketcandServer, format_frame, parse_send
from pbvic.types import Status

_frames = st.builds(
    lambda ext, ident, data: (ext, ident & (0x1FFFFFFF if ext else 0x7FF), data),
    st.booleans(), st.integers(0, 0x1FFFFFFF), st.binary(max_size=8))


@given(st.lists(st.binary(max_size=300), max_size=20))
@settings(max_examples=300, deadline=None)
def test_parser_never_raises_and_bounds_its_buffer(chunks):
    p = SocketcandParser()
    for c in chunks:
        for tokens in p.feed(c):
            assert tokens and all(isinstance(t, str) for t in tokens)
            try:
                parse_send(tokens)
            except ValueError:
                pass
    assert len(p._buf) <= MAX_ELEMENT + 300  # noqa: SLF001 - the bound is the property under test


@given(_frames, st.lists(st.integers(1, 40), max_size=6))
@settings(max_examples=300, deadline=None)
def test_client_sends_parse_back_in_any_split(frame, cuts):
    """What python-can's client sends is what the server decodes, however TCP splits it."""
    ext, ident, data = frame
    text = convert_can_message_to_ascii_message(can.Message(arbitration_id=ident, is_extended_id=ext, data=data))
    raw = text.encode()
    p, got, i = SocketcandParser(), [], 0
    for c in cuts:
        got += p.feed(raw[i:i + c])
        i += c
    got += p.feed(raw[i:])
    assert p.malformed == 0 and len(got) == 1
    assert parse_send(got[0]) == (ident, ext, bytes(data))


@given(_frames, st.floats(0, 2e9, allow_nan=False))
@settings(max_examples=300, deadline=None)
def test_frames_read_by_the_python_can_client(frame, stamp):
    ext, ident, data = frame
    msg = convert_ascii_message_to_can_message(format_frame(ident, ext, stamp, data).decode())
    assert msg.arbitration_id == ident and msg.is_extended_id == ext and bytes(msg.data) == bytes(data)
    assert abs(msg.timestamp - stamp) < 2e-6


def test_malformed_sends_are_refused():
    for bad in (["send"], ["send", "800", "0"], ["send", "1FF", "9"], ["send", "1FF", "2", "11"],
                ["send", "1FF", "1", "111"], ["send", "xyz", "0"], ["send", "1234", "0"], ["frame", "123", "0"],
                ["send", "3FFFFFFF", "0"]):
        try:
            parse_send(bad)
        except ValueError:
            continue
        raise AssertionError(f"accepted {bad}")
    p = SocketcandParser()
    assert p.feed(b"junk< send 123 0 >< >< send 1 <") == [["send", "123", "0"]]
    assert p.malformed == 3  # the junk, the empty element, the element opened inside another
    p.feed(b"x" * (MAX_ELEMENT + 10))  # a '<' never closed, too long: dropped
    assert p.feed(b"< echo >") == [["echo"]]


def _hello(port: int) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", port), timeout=2.0)
    assert s.recv(64) == b"< hi >"
    return s


def test_handshake_raw_mode_and_garbage_over_tcp():
    with can.Bus(interface="virtual", channel="t-sc-1") as peer:
        srv = SocketcandServer("t-sc-1", channel="can0").start()
        try:
            s = _hello(srv.port)
            s.sendall(b"< open can7 >")
            assert s.recv(64).startswith(b"< error")  # only the served channel opens
            s.sendall(b"< open can0 >")
            assert s.recv(64) == b"< ok >"
            s.sendall(b"< rawmode >")
            assert s.recv(64) == b"< ok >"
            # garbage and bad sends are dropped (never answered in raw mode), then a good one goes to the bus
            s.sendall(b"\x00\xff garbage < send 900 0 > < send 12 3 1 2 > < send 123 2 a 0b >")
            msg = peer.recv(2.0)
            assert msg is not None and msg.arbitration_id == 0x123 and bytes(msg.data) == b"\x0a\x0b"
            assert not msg.is_extended_id
            # a frame on the bus reaches the client, stamped
            t = time.time()
            peer.send(can.Message(arbitration_id=0x1ABCDEF0, is_extended_id=True, data=b"\x01\x02"))
            s.settimeout(2.0)
            got = convert_ascii_message_to_can_message(s.recv(256).decode())
            assert got.arbitration_id == 0x1ABCDEF0 and got.is_extended_id and bytes(got.data) == b"\x01\x02"
            assert abs(got.timestamp - t) < 1.0
            s.close()
            assert srv.counters["malformed"] >= 3 and srv.counters["frames_to_bus"] == 1
        finally:
            srv.stop()


def test_python_can_socketcand_interface_round_trip():
    with can.Bus(interface="virtual", channel="t-sc-2") as peer:
        srv = SocketcandServer("t-sc-2", channel="can0").start()
        try:
            with can.Bus(interface="socketcand", channel="can0", host="127.0.0.1", port=srv.port,
                         tcp_tune=True) as client:
                for i in range(50):
                    client.send(can.Message(arbitration_id=0x200 + i, is_extended_id=False, data=bytes([i] * (i % 9))))
                got = [peer.recv(2.0) for _ in range(50)]
                assert [m.arbitration_id for m in got] == [0x200 + i for i in range(50)]
                assert all(bytes(m.data) == bytes([i] * (i % 9)) for i, m in enumerate(got))
                for i in range(50):
                    peer.send(can.Message(arbitration_id=0x300 + i, is_extended_id=False, data=bytes([i])))
                back = [client.recv(2.0) for _ in range(50)]
                assert [m.arbitration_id for m in back] == [0x300 + i for i in range(50)]
        finally:
            srv.stop()


def test_can_ft_driver_through_socketcand():
    """The real driver (its calibration queries and READ_SG polling) over TCP to the emulated board."""
    wrench = [1.5, -2.0, 30.0, 0.1, -0.2, 0.05]
    emu = CanFTEmulator("t-sc-3", interface="virtual", wrench=wrench, log_replies=False).start()
    srv = SocketcandServer("t-sc-3", channel="can0").start()
    ft = CanFTSensor(interface="socketcand", channel="can0", poll="thread",
                     bus_kwargs={"host": "127.0.0.1", "port": srv.port, "tcp_tune": True})
    try:
        ft.configure()
        np.testing.assert_allclose(ft.C, emu.C, rtol=1e-6)  # the calibration read over the wire
        ft.activate()
        deadline = time.monotonic() + 10.0
        while ft.counters.received < 500 and time.monotonic() < deadline:
            time.sleep(0.01)
        w = ft.read()
        assert ft.counters.received >= 500, ft.counters
        assert w.status in (Status.OK, Status.STALE)
        np.testing.assert_allclose(w.force, wrench[:3], atol=0.02)
        np.testing.assert_allclose(w.torque, wrench[3:], atol=0.002)
        assert ft.counters.dropped_malformed == 0
    finally:
        ft.close()
        srv.stop()
        emu.stop()
    assert srv.counters["malformed"] == 0 and srv.counters["connections"] == 1
