"""KUKA RSI (Robot Sensor Interface, XML over UDP) driver on the cyclic UDP core (PROTOCOLS.md §3.2).

* The robot controller is the client and clock master (4 ms on KR C4). Each cycle it sends
  ``<Rob Type="KUKA">…<AIPos A1=… A6=…/><ASPos …/>…<IPOC>n</IPOC></Rob>``; the driver answers, to the
  datagram's source address, ``<Sen Type="ImFree"><AK A1=… A6=…/><IPOC>n</IPOC></Sen>`` with the IPOC
  echoed **verbatim** (the bytes as received).
* ``AK`` = axis corrections in degrees relative to the start pose (ASPos of the first packet of a stream):
  ``AK = clip(q_cmd_deg − start_deg, corr_lower_deg, corr_upper_deg)`` — the limits mirror the controller's
  AXISCORR object and are enforced here too (clamped cycles are counted). Until the application has written
  a command in the current stream, AK = 0 (stay at the start pose); afterwards the last command is held,
  across pauses of any length (see below).
* The parser is a bounded regex/attribute parser over at most ``max_packet`` bytes: no XML library, no DTD,
  no entity expansion (a datagram containing ``<!`` or ``&`` is malformed). Non-finite or absurd values,
  missing axes, a bad IPOC: the datagram is dropped and counted, never raised into the loop.
* Late replies: a reply sent more than ``deadline_s`` (default one cycle) after the kernel's arrival stamp.
  Sequence accounting uses the IPOC; its increment per cycle is [UNVERIFIED] (1 or the cycle in ms), so
  ``ipoc_step`` is configuration (``None``: learnt as the gcd of the observed increments).

Streams and pauses (PROTOCOLS.md §3.2): a stream is one IPOC sequence from one source, and it lasts until the
controller ends it (RSI_OFF, or its Timeout on late packets). A pause of any length inside it - the controller
stalled, the network held packets back, IPOC still counting - is *not* a new stream: the driver keeps the
start pose and answers the first packet after the pause with the last commanded correction. Answering
``AK = 0`` there would move the robot back to its start pose in one 4 ms cycle (up to the AXISCORR limit).
Meanwhile ``read()`` reports STALE, then LOST (by age, ``lost_after_s``): holding or stopping on stale state is
the job of the controller above the driver, never a reset of the correction.
A new stream is a new RSI start: packets from a new source after the old one went silent for
``lost_after_s`` (RSI restarted from a new socket), or, from the same source after such a silence, an IPOC
older than the reorder window or an ASPos other than the latched start pose (ASPos is the set-point at RSI
start: constant within a stream). Then the start pose is latched again from its ASPos, the command is
reset to AK = 0 until the application writes again, and ``stream_epoch`` counts up.
Responder (``responder=``): ``"thread"`` (default) - a receive thread answers each packet after waiting for the
application's ``write()`` until ``app_wait_s`` after the packet arrived (``app_late`` otherwise); ``"inline"`` -
no thread: the application calls ``serve(step, stop)`` and each reply carries ``step(state)``'s command,
computed in the thread that received the state (as for the C4G driver,
:class:`drivers.udp_cyclic.InlineResponderMixin`).
Close: RSI has no exit message; the driver stops answering and the controller's RSI program is expected to
end (RSI_OFF) or stop on its Timeout [UNVERIFIED: the recommended KRL side of a PC-initiated stop].
"""

from __future__ import annotations

import math
import re
import threading
import time

import numpy as np

from pbvic.interfaces import Arm, Clock, LifecycleState
from pbvic.types import JointCommand, JointState, Status, frozen_array

from drivers.udp_cyclic import (
    NEW,
    CyclicUdpServer,
    Malformed,
    check_host,
    check_responder,
    ClockedStateMixin,
    InlineResponderMixin,
    wait_written,
)

__all__ = ["RobPacket", "parse_rob", "format_sen", "parse_sen", "RSIArm", "MAX_RSI_PACKET", "AXES"]

MAX_RSI_PACKET = 4096
MAX_ABS_DEG = 1e5
ASPOS_SAME_DEG = 1e-3  # ASPos within this of the latched start pose: the same RSI start (printed to 1e-6 here)
AXES = (b"A1", b"A2", b"A3", b"A4", b"A5", b"A6")

_RE_ROB = re.compile(rb"\A\s*(?:<\?xml[^<>]{0,200}\?>\s*)?<Rob(?:\s[^<>]{0,200})?>(.{0,4000}?)</Rob>\s*\Z", re.S)
_RE_SEN = re.compile(rb"\A\s*(?:<\?xml[^<>]{0,200}\?>\s*)?<Sen(\s[^<>]{0,200})?>(.{0,4000}?)</Sen>\s*\Z", re.S)
_RE_ATTR = re.compile(rb"([A-Za-z_][A-Za-z0-9_]{0,15})\s*=\s*\"([^\"<>]{0,64})\"")
_RE_IPOC = re.compile(rb"<IPOC>\s*([0-9]{1,19})\s*</IPOC>")
_RE_TYPE = re.compile(rb"\bType\s*=\s*\"([A-Za-z0-9_]{1,32})\"")
_ELEM = {}


def _elem_re(name: bytes):
    r = _ELEM.get(name)
    if r is None:
        r = _ELEM[name] = re.compile(rb"<" + name + rb"(\s[^<>]{0,600}?)?/>")
    return r


def _attrs6(body: bytes, name: bytes, required: bool = True, partial: bool = False):
    m = _elem_re(name).search(body)
    if m is None:
        if required:
            raise Malformed(f"missing <{name.decode()}>")
        return None
    attrs = dict(_RE_ATTR.findall(m.group(1) or b""))
    out = [0.0] * 6
    for i, a in enumerate(AXES):
        v = attrs.get(a)
        if v is None:
            if partial:
                out[i] = None
                continue
            raise Malformed(f"<{name.decode()}> without {a.decode()}")
        try:
            x = float(v)
        except ValueError:
            raise Malformed("not a number") from None
        if not (-MAX_ABS_DEG < x < MAX_ABS_DEG):  # rejects NaN and inf too
            raise Malformed("non-finite or absurd angle")
        out[i] = x
    return out


class RobPacket:
    """What the driver needs from one ``<Rob>`` datagram."""

    __slots__ = ("aipos_deg", "aspos_deg", "ipoc", "ipoc_bytes", "delay")

    def __init__(self, aipos_deg, aspos_deg, ipoc, ipoc_bytes, delay):
        self.aipos_deg, self.aspos_deg, self.ipoc, self.ipoc_bytes, self.delay = (
            aipos_deg, aspos_deg, ipoc, ipoc_bytes, delay,
        )


def parse_rob(data) -> RobPacket:
    """Parse a ``<Rob>`` datagram; raises :class:`Malformed` for anything unexpected."""
    b = bytes(data)
    if len(b) > MAX_RSI_PACKET:
        raise Malformed("too long")
    if b"<!" in b or b"&" in b:
        raise Malformed("DTD, CDATA or entity in an RSI datagram")
    m = _RE_ROB.match(b)
    if m is None:
        raise Malformed("not a <Rob> document")
    body = m.group(1)
    ai = _attrs6(body, b"AIPos")
    asp = _attrs6(body, b"ASPos")
    im = _RE_IPOC.findall(body)
    if len(im) != 1 or body.count(b"<IPOC") != 1:  # an empty or non-numeric second IPOC is a repeat too
        raise Malformed("IPOC missing or repeated")
    ipoc_b = im[0]
    ipoc = int(ipoc_b)
    if ipoc >= 1 << 63:
        raise Malformed("IPOC out of range")
    delay = None
    dm = _elem_re(b"Delay").search(body)
    if dm is not None:
        d = dict(_RE_ATTR.findall(dm.group(1) or b"")).get(b"D")
        if d is not None and d.isdigit() and len(d) < 12:
            delay = int(d)
    return RobPacket(ai, asp, ipoc, ipoc_b, delay)


def format_sen(sen_type: bytes, ak_deg, ipoc_bytes: bytes) -> bytes:
    return (
        b'<Sen Type="' + sen_type + b'"><AK A1="%.6f" A2="%.6f" A3="%.6f" A4="%.6f" A5="%.6f" A6="%.6f" />'
        % tuple(ak_deg)
        + b"<IPOC>" + ipoc_bytes + b"</IPOC></Sen>"
    )


def parse_sen(data, partial: bool = False):
    """Parse a ``<Sen>`` reply (used by the emulator): ``(type, ak_deg or None, ipoc_bytes)``. With
    ``partial`` an ``AK`` element may leave axes out (``None`` in their place: the controller's HOLDON keeps
    their last value); otherwise a missing axis is malformed."""
    b = bytes(data)
    if len(b) > MAX_RSI_PACKET or b"<!" in b or b"&" in b:
        raise Malformed("bad Sen datagram")
    m = _RE_SEN.match(b)
    if m is None:
        raise Malformed("not a <Sen> document")
    tm = _RE_TYPE.search(m.group(1) or b"")
    body = m.group(2)
    im = _RE_IPOC.findall(body)
    if len(im) != 1 or body.count(b"<IPOC") != 1:  # an empty or non-numeric second IPOC is a repeat too
        raise Malformed("IPOC missing or repeated")
    ak = _attrs6(body, b"AK", required=False, partial=partial)
    return (tm.group(1) if tm else None), ak, im[0]


def _limits(x, setting):
    try:
        a = np.broadcast_to(np.asarray(x, dtype=float), (6,)).copy()
    except (TypeError, ValueError):
        raise ValueError(f"{setting}: expected a number or six numbers in degrees, got {x!r}") from None
    if not np.isfinite(a).all():
        raise ValueError(f"{setting}: non-finite limit")
    return a


class RSIArm(InlineResponderMixin, ClockedStateMixin, Arm):
    """KUKA RSI arm, PC side. Control loop::

        arm = RSIArm(port=49152, corr_lower_deg=-5, corr_upper_deg=5)
        arm.configure(); arm.activate()          # activate waits for the first <Rob> (start pose)
        while running:
            s = arm.wait_state(0.02)             # paced by the controller (4 ms)
            arm.write(JointCommand(s.t_ns, q_cmd))
        arm.close()

    Inline (``responder="inline"``): no thread; ``activate()`` waits for the first ``<Rob>`` answering from the
    calling thread and ``serve(step, stop)`` computes each reply there (``step(state) -> JointCommand | None``,
    see :meth:`serve`).

    ``controller_host`` (optionally ``controller_port``): the robot controller's address, the only sender
    answered; every datagram from another is dropped and counted (``refused_sources``, drivers/udp_cyclic.py).
    """

    clocked = True

    def __init__(
        self,
        name: str = "rsi",
        host: str = "127.0.0.1",
        port: int = 49152,
        period_s: float = 0.004,
        sen_type: str = "ImFree",
        corr_lower_deg=-10.0,
        corr_upper_deg=10.0,
        ipoc_step: int | None = None,
        deadline_s: float | None = None,
        app_wait_s: float | None = None,
        stale_after_s: float | None = None,
        lost_after_s: float = 0.1,
        connect_timeout_s: float = 10.0,
        max_packet: int = MAX_RSI_PACKET,
        responder: str = "thread",
        clock: Clock | None = None,
        controller_host: str | None = None,
        controller_port: int | None = None,
    ):
        super().__init__(name, clock)
        check_host(host)
        self.responder = check_responder(responder)
        if not isinstance(port, int) or not 0 <= port <= 65535:
            raise ValueError(f"port: expected an integer 0..65535, got {port!r}")
        if not (isinstance(period_s, (int, float)) and 0 < period_s < 1):
            raise ValueError(f"period_s: expected a cycle time in seconds (0.004 on KR C4), got {period_s!r}")
        if not (isinstance(sen_type, str) and re.fullmatch(r"[A-Za-z0-9_]{1,32}", sen_type)):
            raise ValueError(f"sen_type: expected an identifier like 'ImFree', got {sen_type!r}")
        if ipoc_step is not None and not (isinstance(ipoc_step, int) and ipoc_step > 0):
            raise ValueError(f"ipoc_step: expected a positive integer or None, got {ipoc_step!r}")
        self.lower = _limits(corr_lower_deg, "corr_lower_deg")
        self.upper = _limits(corr_upper_deg, "corr_upper_deg")
        if (self.lower > self.upper).any():
            raise ValueError("corr_lower_deg/corr_upper_deg: a lower limit is above its upper limit")
        self.period_s = float(period_s)
        self.deadline_s = self.period_s if deadline_s is None else float(deadline_s)
        self.app_wait_s = 0.25 * self.period_s if app_wait_s is None else float(app_wait_s)
        self.stale_after_s = self.period_s + self.deadline_s if stale_after_s is None else float(stale_after_s)
        self.lost_after_s = lost_after_s
        self.connect_timeout_s = connect_timeout_s
        self.sen_type = sen_type.encode()
        self._ipoc_step_cfg = ipoc_step
        self.ipoc_step = ipoc_step
        self.server = CyclicUdpServer(
            self, host, port, deadline_s=self.deadline_s, lost_after_s=lost_after_s, max_packet=max_packet, name=name,
            controller_host=controller_host, controller_port=controller_port,
        )
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._written = threading.Event()
        self._pkt: RobPacket | None = None
        self.start_deg: np.ndarray | None = None
        self.stream_epoch = 0
        self._need_latch = False
        self._has_cmd = False
        self._streaming = False
        self._cmd_deg = np.zeros(6)
        self._ak = np.zeros(6)
        self._q_prev = None
        self._ipoc_prev = None
        self.app_late = 0
        self.clamped = 0
        self.controller_delay = None
        z = frozen_array(np.zeros(6))
        self._state = JointState(-1, -1, Status.LOST, z, z)
        self._state_gen = 0
        self._init_inline()
        self.counters.extra["core"] = self.server.counters  # the cyclic core's counters, live

    # --- codec ---------------------------------------------------------------------------------------
    def delta(self, seq: int, last: int) -> int:
        d = seq - last
        step = self.ipoc_step
        if self._ipoc_step_cfg is None and d > 0:
            step = d if step is None else math.gcd(step, d)
            self.ipoc_step = step
        if not step:
            return d
        if d % step:  # not on the grid of the configured step: treat as a new value one step ahead
            return 1 if d > 0 else (0 if d == 0 else -1)
        return d // step

    def decode(self, view, t_ns: int):
        self._pkt = parse_rob(view)
        return self._pkt.ipoc

    def continues(self, seq: int, t_ns: int) -> bool:
        """After a silence: the same RSI stream unless the start set-point changed (a new RSI start)."""
        st = self.start_deg
        return st is None or bool(np.allclose(self._pkt.aspos_deg, st, rtol=0.0, atol=ASPOS_SAME_DEG))

    def on_stream_reset(self, t_ns: int) -> None:
        self._need_latch = True
        if self._ipoc_step_cfg is None:
            self.ipoc_step = None

    def on_lost(self, t_ns: int) -> None:
        with self._cond:
            self._cond.notify_all()

    def reply(self, kind: int, t_ns: int):
        p = self._pkt
        if self._need_latch:
            with self._cond:
                self._need_latch = False
                self.start_deg = np.array(p.aspos_deg)
                self._has_cmd = False
                self._ak[:] = 0.0
                self._q_prev = None
                self.stream_epoch += 1
        if kind == NEW:
            q = np.radians(p.aipos_deg)
            gap = self.server.tracker.last_gap  # cycles missed before this one (a pause with IPOC counting)
            if self._q_prev is None:
                dq = np.zeros(6)
            else:
                dq = (q - self._q_prev) / (self.period_s * (gap + 1))
            self._q_prev = q
            self.controller_delay = p.delay
            st = JointState(t_ns, p.ipoc, Status.OK, frozen_array(q), frozen_array(dq))
            wait = False
            with self._cond:
                self._state = st
                self._state_gen += 1
                if self._streaming and self._has_cmd and self._step is None and self.responder == "thread":
                    self._written.clear()
                    wait = True
                self._cond.notify_all()
            if self._step is not None:  # inline: the application computes here, inside the deadline
                self._call_step(st)
            elif wait and not wait_written(self._written, t_ns, self.app_wait_s):
                self.app_late += 1
            with self._lock:
                if self._has_cmd:
                    ak = self._cmd_deg - self.start_deg
                    lim = np.clip(ak, self.lower, self.upper)
                    if (lim != ak).any():
                        self.clamped += 1
                    self._ak[:] = lim
        return format_sen(self.sen_type, self._ak, p.ipoc_bytes)

    # --- lifecycle -----------------------------------------------------------------------------------
    @property
    def port(self) -> int:
        return self.server.port

    def on_configure(self) -> None:
        self.server.open()
        if self.responder == "thread":
            self.server.start()

    def on_activate(self) -> None:
        deadline = time.monotonic() + self.connect_timeout_s
        if self.responder == "inline":  # answer from this thread until the first <Rob> latched the start pose
            self.server.serve(lambda: self.start_deg is not None or time.monotonic() >= deadline)
        with self._cond:
            while self.start_deg is None:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"connect_timeout_s: no <Rob> packet within {self.connect_timeout_s} s")
                self._cond.wait(min(left, 0.05))
            self._has_cmd = False
            self._streaming = True

    def on_deactivate(self) -> None:
        self._streaming = False

    def on_error(self) -> None:
        self._streaming = False
        self._written.set()

    def on_close(self) -> None:
        self._streaming = False
        self._written.set()
        self.server.close()

    # --- real-time surface ---------------------------------------------------------------------------
    def write(self, cmd: JointCommand) -> bool:
        if not self._set_command(cmd):
            return False
        self._written.set()
        return True

    def _set_command(self, cmd: JointCommand) -> bool:
        if not (self.state is LifecycleState.ACTIVE and self._streaming and self.start_deg is not None):
            return False
        try:
            q = np.asarray(cmd.q, dtype=float)
            if q.shape != (6,) or not np.isfinite(q).all():
                return False
            deg = np.degrees(q)
        except Exception:  # noqa: BLE001 - never raises
            return False
        with self._lock:
            self._cmd_deg[:] = deg
            self._has_cmd = True
        return True

    def stats(self) -> dict:
        d = self.server.counters.as_dict()
        d.update(responder=self.responder, steps=self.steps, rejected_commands=self.rejected_commands,
                 app_late=self.app_late, clamped=self.clamped, stream_epoch=self.stream_epoch,
                 ipoc_step=self.ipoc_step, controller_delay=self.controller_delay)
        return d
