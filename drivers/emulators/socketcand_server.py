"""The server end of the socketcand protocol: a python-can bus of this process served over loopback TCP.

socketcand (https://github.com/linux-can/socketcand) exposes a SocketCAN interface over TCP with an ASCII
protocol; python-can's ``socketcand`` interface is its client. SocketCAN/vcan does not exist on these
machines and python-can's ``virtual`` bus does not cross processes, so the simulated cell serves its CAN
devices (the ATI Net CANbus F/T emulator on a ``virtual`` channel) the way socketcand serves a real bus:

    server: < hi >                         client: < open can0 >        server: < ok >
    client: < rawmode >                    server: < ok >
    then, both ways:  client → bus   < send 220 0  >   < send 220 1 5 >        (id, DLC, data bytes in hex)
                      bus → client   < frame 200 1703326000.123456 00112233AABBCCDD >  (id, stamp, hex data)

A standard identifier is written with 3 hex digits, an extended one with 8 (the client tells them apart by
length). Each frame carries the bus's receive stamp (``time.time()``, as SocketCAN's), so the driver can
attribute replies by when they were on the bus. Each connection gets its own handle on the bus (a frame a
client sends reaches the other handles, not its own). Malformed input — no ``<``, an element longer than
``MAX_ELEMENT``, an unknown command, a bad identifier / DLC / data byte — is dropped and counted, never
answered in raw mode (the client would take any answer for a frame) and never raised into a loop.
Loopback only.
"""

from __future__ import annotations

import re
import socket
import threading

from drivers.udp_cyclic import check_loopback

__all__ = ["MAX_ELEMENT", "SocketcandParser", "format_frame", "parse_send", "SocketcandServer"]

#: the longest element accepted (a CAN FD send is < 250 characters); a longer run without '>' is discarded
MAX_ELEMENT = 512
_HEX = re.compile(r"[0-9A-Fa-f]{1,8}\Z")
_BYTE = re.compile(r"[0-9A-Fa-f]{1,2}\Z")


def format_frame(arbitration_id: int, is_extended_id: bool, timestamp: float, data) -> bytes:
    """A bus frame as socketcand's raw mode sends it."""
    ident = f"{arbitration_id & 0x1FFFFFFF:08X}" if is_extended_id else f"{arbitration_id & 0x7FF:03X}"
    sec = int(timestamp)
    usec = min(999_999, int(round((timestamp - sec) * 1e6)))
    return f"< frame {ident} {sec}.{usec:06d} {bytes(data).hex().upper()} >".encode("ascii")


def parse_send(tokens: list[str]):
    """``["send", id, dlc, b0, ...]`` → ``(arbitration_id, is_extended_id, data)``; ValueError if malformed."""
    if len(tokens) < 3 or tokens[0] != "send":
        raise ValueError("not a send command")
    ident, dlc_s, data_s = tokens[1], tokens[2], tokens[3:]
    if not _HEX.match(ident):
        raise ValueError(f"bad identifier {ident!r}")
    ext = len(ident) == 8
    can_id = int(ident, 16)
    if not ext and (len(ident) > 3 or can_id > 0x7FF):
        raise ValueError(f"bad standard identifier {ident!r} (3 hex digits, <= 7FF)")
    if ext and can_id > 0x1FFFFFFF:
        raise ValueError(f"bad extended identifier {ident!r}")
    if not (len(dlc_s) == 1 and _BYTE.match(dlc_s)) or int(dlc_s, 16) > 8:
        raise ValueError(f"bad DLC {dlc_s!r} (0..8)")
    dlc = int(dlc_s, 16)
    if len(data_s) != dlc or not all(_BYTE.match(b) for b in data_s):
        raise ValueError(f"DLC {dlc} with data {data_s!r}")
    return can_id, ext, bytes(int(b, 16) for b in data_s)


class SocketcandParser:
    """Splits a TCP byte stream into elements ``< ... >`` (their white-space separated tokens). ``feed``
    never raises; what cannot be an element is dropped and counted in ``malformed``."""

    def __init__(self):
        self._buf = bytearray()
        self.malformed = 0

    def feed(self, data: bytes) -> list[list[str]]:
        buf = self._buf
        buf += data
        out = []
        while buf:
            start = buf.find(b"<")
            if start < 0:
                self.malformed += 1  # bytes outside any element
                buf.clear()
                break
            if start > 0:
                if buf[:start].strip():
                    self.malformed += 1
                del buf[:start]
            end = buf.find(b">")
            nested = buf.find(b"<", 1)
            if 0 <= nested and (end < 0 or nested < end):  # a new element before this one closed
                self.malformed += 1
                del buf[:nested]
                continue
            if end < 0:
                if len(buf) > MAX_ELEMENT:
                    self.malformed += 1
                    buf.clear()
                break
            body = bytes(buf[1:end])
            del buf[:end + 1]
            if end > MAX_ELEMENT:
                self.malformed += 1
                continue
            try:
                tokens = body.decode("ascii").split()
            except UnicodeDecodeError:
                self.malformed += 1
                continue
            if not tokens:
                self.malformed += 1
                continue
            out.append(tokens)
        return out


class SocketcandServer:
    """socketcand on ``host:port`` (0: a free port, see ``port``) serving the python-can bus ``interface`` /
    ``bus_channel`` of this process under the name ``channel`` (what a client opens, e.g. ``can0``).
    ``thread_setup``: called first in each of its threads (e.g. a real-time priority for the cell's threads)."""

    def __init__(self, bus_channel: str, channel: str = "can0", host: str = "127.0.0.1", port: int = 0,
                 interface: str = "virtual", thread_setup=None):
        check_loopback(host)
        self.thread_setup = thread_setup
        self.bus_channel, self.channel, self.interface = bus_channel, channel, interface
        self._lsock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._lsock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._lsock.bind((host, int(port)))
        self._lsock.listen(4)
        self.host, self.port = self._lsock.getsockname()[:2]
        self._running = False
        self._threads: list[threading.Thread] = []
        self._conns: list[socket.socket] = []
        self._lock = threading.Lock()
        self.counters = {"connections": 0, "frames_to_bus": 0, "frames_to_client": 0, "malformed": 0,
                         "rejected": 0, "send_errors": 0}

    def start(self) -> "SocketcandServer":
        self._running = True
        self._spawn(self._accept_loop, "socketcand-accept")
        return self

    def stop(self) -> None:
        self._running = False
        try:
            self._lsock.close()
        except OSError:
            pass
        with self._lock:
            conns = list(self._conns)
        for c in conns:
            try:
                c.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        for th in self._threads:
            th.join(timeout=2.0)

    def _spawn(self, target, name, *args) -> None:
        def run():
            if self.thread_setup is not None:
                self.thread_setup()
            target(*args)

        th = threading.Thread(target=run, name=name, daemon=True)
        self._threads.append(th)
        th.start()

    def _accept_loop(self) -> None:
        self._lsock.settimeout(0.2)
        while self._running:
            try:
                conn, _ = self._lsock.accept()
            except socket.timeout:
                continue
            except OSError:
                return
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self._lock:
                self._conns.append(conn)
            self.counters["connections"] += 1
            self._spawn(self._serve, "socketcand-conn", conn)

    def _serve(self, conn: socket.socket) -> None:
        """One client: the handshake, then raw mode (its sends to the bus; a thread forwards the bus)."""
        import can

        bus = None
        closed = threading.Event()  # tells this connection's forwarder to end (and shut its bus handle down)
        parser = SocketcandParser()
        state = "hi"  # → "open" (a bus opened) → "raw"
        try:
            conn.sendall(b"< hi >")
            conn.settimeout(0.2)
            while self._running:
                try:
                    data = conn.recv(4096)
                except socket.timeout:
                    continue
                if not data:
                    break
                elements = parser.feed(data)
                self.counters["malformed"] += parser.malformed
                parser.malformed = 0
                for tokens in elements:
                    cmd = tokens[0]
                    if state == "raw":
                        try:
                            can_id, ext, payload = parse_send(tokens)
                        except ValueError:
                            self.counters["malformed"] += 1
                            continue
                        try:
                            bus.send(can.Message(arbitration_id=can_id, is_extended_id=ext, data=payload))
                            self.counters["frames_to_bus"] += 1
                        except Exception:  # noqa: BLE001 - a full queue: the frame is lost, counted
                            self.counters["send_errors"] += 1
                    elif state == "hi" and cmd == "open" and len(tokens) == 2:
                        if tokens[1] != self.channel:
                            self.counters["rejected"] += 1
                            conn.sendall(b"< error could not open bus >")
                            continue
                        bus = can.Bus(interface=self.interface, channel=self.bus_channel)
                        state = "open"
                        conn.sendall(b"< ok >")
                    elif state == "open" and cmd == "rawmode" and len(tokens) == 1:
                        state = "raw"
                        conn.sendall(b"< ok >")
                        self._spawn(self._forward, "socketcand-tx", bus, conn, closed)
                    elif cmd == "echo" and len(tokens) == 1:
                        conn.sendall(b"< echo >")
                    else:
                        self.counters["rejected"] += 1
                        conn.sendall(b"< error unknown command >")
        except OSError:
            pass
        finally:
            with self._lock:
                if conn in self._conns:
                    self._conns.remove(conn)
            try:
                conn.close()
            except OSError:
                pass
            closed.set()
            if bus is not None and state != "raw":  # else its forwarder shuts it down
                try:
                    bus.shutdown()
                except Exception:  # noqa: BLE001
                    pass

    def _forward(self, bus, conn: socket.socket, closed: threading.Event) -> None:
        """Every frame on the bus → the client, stamped when it was on the bus."""
        try:
            while self._running and not closed.is_set():
                try:
                    msg = bus.recv(timeout=0.05)
                except Exception:  # noqa: BLE001
                    break
                if msg is None or msg.is_error_frame or msg.is_remote_frame:
                    continue
                try:
                    conn.sendall(format_frame(msg.arbitration_id, msg.is_extended_id, msg.timestamp, msg.data))
                    self.counters["frames_to_client"] += 1
                except OSError:
                    break
        finally:
            try:
                bus.shutdown()
            except Exception:  # noqa: BLE001
                pass
