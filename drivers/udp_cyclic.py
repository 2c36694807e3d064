"""Controller-clocked cyclic UDP server core (PROTOCOLS.md §3.8).

The arm controller (C4G Open, KUKA RSI, ...) is the UDP *client* and the clock master: it sends one state
datagram per cycle and expects one answer, sent to the datagram's source address, before its deadline. This
module owns the socket and the per-cycle bookkeeping; a protocol *codec* owns the bytes:

    recvmsg_into (blocking, timeout) -> t_ns = the kernel's receive stamp (SO_TIMESTAMPNS), monotonic
      -> source check (only ``controller_host[:controller_port]``, others ``refused_sources``; then lock to one
         client, others are counted as ``foreign`` and dropped)
      -> codec.decode(view, t_ns) -> seq  (raises / returns None: malformed, counted, dropped, no reply)
      -> SeqTracker.classify(seq)          (new / duplicate / reordered / too old; gaps = missed cycles)
      -> codec.reply(kind, t_ns) -> bytes-like or None
      -> sendto(source) ; reply latency > deadline -> ``late_replies``

Arrival time: the kernel stamps each datagram when it reaches the socket (``SO_TIMESTAMPNS``, read with
``recvmsg``), so the time it waited in the socket queue - for this thread to be scheduled or to get the GIL
back from an application thread - is part of the measured latency, as it is for the controller. The stamp
is CLOCK_REALTIME; it is moved onto the monotonic clock by the queueing delay measured right after
``recvmsg`` returns (``t_ns = monotonic_now - (realtime_now - stamp)``), so a realtime clock step cannot
corrupt it by more than the step itself during that one datagram (such stamps are rejected, counted as
``stamp_fallbacks`` and replaced by the user-space stamp). Where the option is unavailable the user-space
stamp is used for every datagram (``kernel_stamps`` is False).

The loop never raises: every failure is a counter.

Who may talk: C4G Open and RSI have no authentication, so the controller's address is the only control.
With ``controller_host`` (and optionally ``controller_port``) every datagram from another address is dropped
before it is decoded and counted in ``refused_sources``, whatever the stream does - also after a silence:
only the controller's host can start a new stream. Without it (a loopback bind, the simulated cell) the first
sender is adopted and another one only after a silence.

Streams: a stream is one sequence from one source. It ends when the controller ends it - a new source takes
over after the old one went silent for ``lost_after_s``, or the same source restarts its sequence (a number
older than the reorder window after such a silence, or ``codec.continues`` says no) - and only then is the
tracker reset and ``codec.on_stream_reset`` called (the C4G codec expects a fresh handshake, the RSI codec
re-latches the start pose). A pause of any length inside a stream is *not* a new stream: it is counted in
``silences`` (``codec.on_lost`` is called once per silence, for waiters) and the stream resumes where it
stopped; reporting stale state meanwhile is the job of ``read()`` (STALE/LOST by age) and of the controller
above it (hold), never a reset of what the driver answers.

Test hook: ``reply_delay_fn(seq) -> seconds`` delays (``inf``: suppresses) the reply of a packet, so tests can
inject late or missing replies on the driver side and compare the counts with the emulator's.
"""

from __future__ import annotations

import ipaddress
import math
import select
import socket
import struct
import sys
import threading
import time
from array import array
from collections import deque
from dataclasses import dataclass, field, asdict
from typing import Callable

from pbvic.interfaces import LifecycleState
from pbvic.netaddr import is_loopback_host
from pbvic.stats import percentiles
from pbvic.types import JointState, Status

__all__ = [
    "Malformed",
    "NEW",
    "DUPLICATE",
    "REORDERED",
    "OLD",
    "SeqTracker",
    "CycleCounters",
    "CyclicCodec",
    "CyclicUdpServer",
    "ClockedStateMixin",
    "InlineResponderMixin",
    "check_host",
    "wait_written",
    "check_controller",
    "check_loopback",
    "kernel_stamp_ns",
    "RESPONDERS",
    "check_responder",
    "stop_test",
    "enable_kernel_stamps",
    "ANC_SIZE",
    "wrap_delta",
    "percentiles_us",
]

NEW, DUPLICATE, REORDERED, OLD = 0, 1, 2, 3

# Linux: SO_TIMESTAMPNS (= SCM_TIMESTAMPNS) is 35 on the generic ABI (x86, arm, riscv, ...); Python 3.11 does
# not export it. Other kernels / ABIs fall back to user-space stamps.
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35 if sys.platform.startswith("linux") else None)
_TIMESPEC = struct.Struct("@qq")  # struct timespec on a 64-bit ABI
_ANC_SIZE = socket.CMSG_SPACE(_TIMESPEC.size) if hasattr(socket, "CMSG_SPACE") else 0
_MAX_QUEUE_NS = 1_000_000_000  # a "queueing delay" beyond 1 s or below 0 is a realtime clock step
ANC_SIZE = _ANC_SIZE  # ancillary buffer size for one kernel stamp (``recvmsg``'s second argument)


class Malformed(ValueError):
    """Raised by a codec's ``decode`` for a datagram it rejects; the core counts and drops it."""


def check_host(host: str, setting: str = "host") -> str:
    """Validate the bind address. Only loopback/explicit IPv4 literals are accepted (no name resolution)."""
    if not isinstance(host, str):
        raise ValueError(f"{setting}: expected an IPv4 address string, got {host!r}")
    try:
        ipaddress.IPv4Address(host)
    except ValueError:
        raise ValueError(f"{setting}: {host!r} is not an IPv4 address (e.g. '127.0.0.1')") from None
    return host


def check_controller(controller_host, controller_port=None) -> tuple[str | None, int | None]:
    """Validate the controller's address: ``controller_host`` an IPv4 literal that can send (not 0.0.0.0, not
    multicast) or None, ``controller_port`` 1..65535 or None (any port of that host; needs the host)."""
    if controller_host is not None:
        check_host(controller_host, "controller_host")
        ip = ipaddress.IPv4Address(controller_host)
        if ip.is_unspecified or ip.is_multicast:
            raise ValueError(f"controller_host: expected the controller's own address, got {controller_host!r}")
        controller_host = str(ip)
    if controller_port is not None:
        if controller_host is None:
            raise ValueError("controller_port: needs controller_host (the controller's address)")
        if type(controller_port) is not int or not 1 <= controller_port <= 65535:
            raise ValueError(f"controller_port: expected an integer 1..65535, got {controller_port!r}")
    return controller_host, controller_port


def wait_written(written, t_ns: int, budget_s: float) -> bool:
    """Wait for the application's ``write()`` (``written``, a ``threading.Event``) until ``budget_s`` after the
    datagram arrived (``t_ns``, its receive stamp, monotonic). A datagram that already waited in the socket's
    queue - a backlog after a stall - is answered at once with the held command: waiting the full budget for
    every queued cycle again would keep the driver one backlog behind the controller for good."""
    left = budget_s - (time.monotonic_ns() - t_ns) * 1e-9
    return left > 0 and written.wait(left)


def wrap_delta(seq: int, last: int, lo: int, hi: int) -> int:
    """Signed distance ``seq - last`` on a ring of the integers ``lo..hi`` (inclusive)."""
    r = hi - lo + 1
    d = (seq - last) % r
    return d if d <= r // 2 else d - r


def percentiles_us(samples_ns, ps=(50, 99)) -> dict:
    """``{"p50": µs, ..., "max": µs, "n": count}`` of a sequence of nanosecond values (pbvic.stats.percentiles)."""
    return percentiles(samples_ns, ps, scale=1e-3, with_max=True)


def kernel_stamp_ns(anc, t_user_ns: int, rt_now_ns: int, level=socket.SOL_SOCKET, kind=_SO_TIMESTAMPNS,
                    unpack=_TIMESPEC.unpack_from) -> int | None:
    """The datagram's kernel receive stamp (``SO_TIMESTAMPNS`` in ``recvmsg``'s ancillary data ``anc``) moved onto
    the clock of ``t_user_ns`` (taken right after ``recvmsg`` returned, with ``rt_now_ns = time.time_ns()``) by
    the queueing delay; ``None`` without a usable stamp (none, or a realtime clock step: a delay below 0 or
    beyond 1 s)."""
    for lv, ty, data in anc:
        if lv == level and ty == kind and len(data) >= _TIMESPEC.size:
            sec, nsec = unpack(data)
            q = rt_now_ns - (sec * 1_000_000_000 + nsec)
            return t_user_ns - q if 0 <= q < _MAX_QUEUE_NS else None
    return None


def enable_kernel_stamps(sock: socket.socket) -> bool:
    """Ask the kernel to stamp every datagram of ``sock`` (``SO_TIMESTAMPNS``); whether it could."""
    if _SO_TIMESTAMPNS is None or not _ANC_SIZE or not hasattr(sock, "recvmsg_into"):
        return False
    try:
        sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
    except OSError:
        return False
    return True


RESPONDERS = ("thread", "inline")


def check_responder(responder) -> str:
    if responder not in RESPONDERS:
        raise ValueError(f"responder: expected one of {RESPONDERS}, got {responder!r}")
    return responder


def stop_test(stop) -> Callable[[], bool]:
    """``stop`` (a ``threading.Event`` or a callable returning true to stop) as a callable."""
    is_set = getattr(stop, "is_set", None)
    if is_set is not None:
        return is_set
    if callable(stop):
        return stop
    raise TypeError(f"stop: expected a threading.Event or a callable, got {stop!r}")


class SeqTracker:
    """Classifies sequence numbers of one stream and counts gaps, duplicates and reordering exactly.

    A bitmask remembers the last ``window`` sequence numbers relative to the highest seen: a packet that
    arrives late inside the window fills its gap (``missed`` is decremented, ``reordered`` incremented); one
    already seen is a duplicate; one older than the window is ``too_old``.
    """

    def __init__(self, delta_fn: Callable[[int, int], int], window: int = 64):
        self.delta_fn = delta_fn
        self.window = window
        self._full = (1 << window) - 1
        self.missed = 0
        self.duplicates = 0
        self.reordered = 0
        self.too_old = 0
        self.last_gap = 0
        self.reset()

    def reset(self) -> None:
        self.highest: int | None = None
        self._mask = 0

    def classify(self, seq: int) -> int:
        self.last_gap = 0
        if self.highest is None:
            self.highest = seq
            self._mask = 1
            return NEW
        d = self.delta_fn(seq, self.highest)
        if d > 0:
            self.last_gap = d - 1
            self.missed += d - 1
            self._mask = ((self._mask << d) | 1) & self._full if d < self.window else 1
            self.highest = seq
            return NEW
        if d == 0:
            self.duplicates += 1
            return DUPLICATE
        b = -d
        if b >= self.window:
            self.too_old += 1
            return OLD
        bit = 1 << b
        if self._mask & bit:
            self.duplicates += 1
            return DUPLICATE
        self._mask |= bit
        self.missed -= 1
        self.reordered += 1
        return REORDERED


@dataclass
class CycleCounters:
    """Per-stream counters of the cyclic core (all cumulative over the server's life)."""

    received: int = 0  # datagrams from the locked source that decoded
    malformed: int = 0  # rejected by the codec (size, content, non-finite)
    foreign: int = 0  # datagrams from another source while a stream is live (a second client)
    refused_sources: int = 0  # datagrams from an address other than controller_host[:controller_port]
    duplicates: int = 0
    reordered: int = 0  # arrived after a newer one, filled its gap
    too_old: int = 0  # older than the reorder window
    missed: int = 0  # sequence gaps not filled (lost cycles)
    replies_sent: int = 0
    late_replies: int = 0  # reply sent later than ``deadline_s`` after the kernel's arrival stamp
    suppressed_replies: int = 0  # test hook asked for no reply
    send_errors: int = 0
    recv_errors: int = 0
    handler_errors: int = 0  # unexpected exception in the codec (a bug; counted, never raised)
    recv_timeouts: int = 0
    stream_starts: int = 0
    streams_lost: int = 0  # streams that ended: replaced by a new source or a restarted sequence
    silences: int = 0  # the stream was silent for ``lost_after_s`` (once per silence; it may resume)
    max_latency_ns: int = 0  # kernel arrival stamp -> reply handed to the socket
    max_queue_ns: int = 0  # kernel arrival stamp -> recvmsg returned in this thread
    stamp_fallbacks: int = 0  # datagrams without a usable kernel stamp (user-space stamp used)

    def as_dict(self) -> dict:
        return asdict(self)


class ClockedStateMixin:
    """``read`` and ``wait_state`` of a controller-clocked arm driver whose receive thread publishes each
    new state in ``self._state``, bumps ``self._state_gen`` and notifies ``self._cond``."""

    def read(self):
        return judged_state(self, self._state)

    def wait_state(self, timeout_s: float):
        deadline = time.monotonic() + timeout_s
        with self._cond:
            gen = self._state_gen
            while self._state_gen == gen:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._cond.wait(left)
        return self.read()


class InlineResponderMixin:
    """``serve`` of a controller-clocked arm driver with ``responder="inline"``: the reply is computed in the
    thread that received the state. The driver's codec calls :meth:`_call_step` with each new state while
    :meth:`serve` runs and applies the command with ``self._set_command`` (what ``write`` does)."""

    def _init_inline(self) -> None:
        self._step = None  # the application's step while serve() runs
        self._stepped = None  # the state the step saw in the datagram being handled (for after_reply)
        self._step_error: BaseException | None = None
        self.steps = 0  # step calls
        self.rejected_commands = 0  # commands a step returned that were not accepted (see ``write``)

    def serve(self, step, stop, *, timeout_s: float = 0.02, on_timeout=None, after_reply=None) -> int:
        """Answer the controller from the calling thread until ``stop`` (``responder="inline"`` only).

        Per cyclic datagram (kernel stamp, decode and sequence accounting as in thread mode) the new
        ``JointState`` goes to ``cmd = step(state)`` and the reply leaves at once with ``cmd`` (a
        ``JointCommand``, accepted as by ``write``; ``None`` keeps the last command): the step runs inside the
        controller's deadline, so a slow one makes late replies (``late_replies``, by the kernel stamp).
        ``step`` sees every new state, also while the arm is not commandable (its command is then counted in
        ``rejected_commands``); duplicates, reordered and handshake packets are answered without it.
        ``stop``: a ``threading.Event`` or a callable, tested after every datagram and receive timeout. After
        ``timeout_s`` without a datagram ``on_timeout(state)`` is called with ``read()``'s judged state (``step``
        is not). ``after_reply(state)`` is called once the reply of a stepped cycle has gone out: the place for
        work that must not delay it (publishing, telemetry); it delays the next cycle's reply only when it runs
        past the next datagram's arrival. Malformed datagrams are counted, never raised. An exception of ``step``
        propagates once that cycle's reply has gone out with the last command (of ``after_reply``, at once).
        Returns the number of ``step`` calls.
        Call it right after ``activate()`` and again without delay: meanwhile nobody answers."""
        if self.responder != "inline":
            raise RuntimeError(f"{self.name}: serve() needs responder='inline' (a responder thread answers now)")
        if not self.server.is_open:
            raise RuntimeError(f"{self.name}: serve() before configure() or after close()")
        if not callable(step):
            raise TypeError(f"step: expected a callable step(state) -> JointCommand | None, got {step!r}")
        should_stop = stop_test(stop)
        if after_reply is not None and not callable(after_reply):
            raise TypeError(f"after_reply: expected a callable after_reply(state) or None, got {after_reply!r}")
        tick = None if on_timeout is None else (lambda: on_timeout(self.read()))
        after = None if after_reply is None else (lambda: self._after(after_reply))
        n0 = self.steps
        self._step, self._stepped, self._step_error = step, None, None
        try:
            self.server.serve(lambda: should_stop() or self._step_error is not None, tick, timeout_s, after)
        finally:
            self._step = self._stepped = None
        err, self._step_error = self._step_error, None
        if err is not None:
            raise err
        return self.steps - n0

    def _after(self, after_reply) -> None:
        st, self._stepped = self._stepped, None
        if st is not None and self._step_error is None:
            try:
                after_reply(st)
            except BaseException as exc:  # noqa: BLE001 - re-raised by serve()
                self._step_error = exc

    def _call_step(self, st) -> None:
        self.steps += 1
        self._stepped = st
        try:
            cmd = self._step(st)
        except BaseException as exc:  # noqa: BLE001 - re-raised by serve() after this cycle's reply
            self._step_error = exc
            return
        if cmd is not None and not self._set_command(cmd):
            self.rejected_commands += 1


def judged_state(arm, st):
    """``read()`` of a controller-clocked arm driver: the latest ``JointState`` with its status judged now
    (ERROR in the error state, LOST/STALE by age), the device counters mirrored from the server's.
    ``arm`` has ``counters``, ``server``, ``clock``, ``state``, ``stale_after_s`` and ``lost_after_s``."""
    c, k = arm.counters, arm.server.counters
    c.received, c.dropped_malformed, c.lost = k.received, k.malformed, k.missed
    c.duplicates = k.duplicates + k.reordered + k.too_old
    if st.t_ns < 0:
        c.stale_reads += 1
        return st
    age = arm.clock.now_ns() - st.t_ns
    status = st.status
    if arm.state is LifecycleState.ERROR:
        status = Status.ERROR
    elif age > arm.lost_after_s * 1e9:
        status = Status.LOST
    elif age > arm.stale_after_s * 1e9:
        status = Status.STALE
    if status is not Status.OK:
        c.stale_reads += 1
    if status is not st.status:
        return JointState(st.t_ns, st.seq, status, st.q, st.dq)
    return st


class CyclicCodec:
    """Interface a protocol codec implements for :class:`CyclicUdpServer` (duck-typed)."""

    def delta(self, seq: int, last: int) -> int:
        return seq - last

    def decode(self, view: memoryview, t_ns: int) -> int | None:  # pragma: no cover - interface
        raise NotImplementedError

    def reply(self, kind: int, t_ns: int):  # pragma: no cover - interface
        return None

    def continues(self, seq: int, t_ns: int) -> bool:
        """After a silence: does the decoded datagram continue the stream? (optional; default yes)"""
        return True

    def on_stream_reset(self, t_ns: int) -> None:
        pass

    def on_lost(self, t_ns: int) -> None:
        """The stream went silent for ``lost_after_s`` (it is not reset: it may resume)."""


class CyclicUdpServer:
    """Bind, receive, stamp, decode, reply, count. One loop, in the server's thread (``start``/``stop``,
    idempotent) or in the caller's (:meth:`serve`: the inline responder)."""

    def __init__(
        self,
        codec,
        host: str = "127.0.0.1",
        port: int = 0,
        deadline_s: float = 0.002,
        lost_after_s: float = 0.1,
        recv_timeout_s: float = 0.02,
        max_packet: int = 2048,
        reorder_window: int = 64,
        kernel_stamps: bool = True,
        name: str = "udp-cyclic",
        controller_host: str | None = None,
        controller_port: int | None = None,
    ):
        check_host(host)
        self.controller_host, self.controller_port = check_controller(controller_host, controller_port)
        if not isinstance(port, int) or not 0 <= port <= 65535:
            raise ValueError(f"port: expected an integer 0..65535, got {port!r}")
        if not (deadline_s > 0 and math.isfinite(deadline_s)):
            raise ValueError(f"deadline_s: expected a positive number of seconds, got {deadline_s!r}")
        if not (lost_after_s > 0 and math.isfinite(lost_after_s)):
            raise ValueError(f"lost_after_s: expected a positive number of seconds, got {lost_after_s!r}")
        self.codec = codec
        self.host, self.port_requested = host, port
        self.deadline_ns = int(deadline_s * 1e9)
        self.lost_after_ns = int(lost_after_s * 1e9)
        self.recv_timeout_s = recv_timeout_s
        self.name = name
        self.counters = CycleCounters()
        self.tracker = SeqTracker(codec.delta, reorder_window)
        self._continues = getattr(codec, "continues", None)  # optional codec hook
        self.reply_delay_fn: Callable[[int], float] | None = None
        self._want_kernel_stamps = bool(kernel_stamps)
        self.kernel_stamps = False  # set by open(): whether the socket delivers kernel receive stamps
        self._buf = bytearray(max_packet + 1)  # +1: a datagram that fills it is too long
        self._view = memoryview(self._buf)
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._serving = False
        self.serving_thread: threading.Thread | None = None  # the thread in serve() (None when nobody serves)
        self.source: tuple | None = None
        self.t_last_ns = -1  # arrival of the last accepted datagram
        self._t_user_ns = -1  # when recvmsg returned the datagram being handled (-1: same as its stamp)
        self._lost_flag = False
        self.latencies = array("q", [0]) * 8192  # ring: kernel arrival stamp -> reply handed to the socket [ns]
        self.queue_delays = array("q", [0]) * 8192  # same ring index: kernel arrival stamp -> recvmsg returned
        self.late_seqs: deque = deque(maxlen=4096)  # sequence numbers of the latest late replies
        self._lat_i = 0
        self._lat_n = 0

    # --- socket ------------------------------------------------------------------------------------------
    def open(self) -> int:
        if self._sock is not None:
            return self.port
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind((self.host, self.port_requested))
        except OSError as exc:
            s.close()
            if getattr(exc, "errno", None) == 98:
                raise ValueError(f"port: {self.port_requested} is already in use on {self.host}") from None
            raise ValueError(f"host/port: cannot bind {self.host}:{self.port_requested}: {exc}") from None
        s.settimeout(self.recv_timeout_s)
        self.kernel_stamps = self._want_kernel_stamps and enable_kernel_stamps(s)
        self._sock = s
        return self.port

    @property
    def port(self) -> int:
        return self._sock.getsockname()[1] if self._sock is not None else 0

    @property
    def is_open(self) -> bool:
        return self._sock is not None

    def pending(self) -> bool:
        """Whether a datagram waits in the socket (never blocks)."""
        sock = self._sock
        if sock is None:
            return False
        try:
            return bool(select.select([sock], [], [], 0)[0])
        except (OSError, ValueError):
            return False

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> None:
        self.open()
        if self.running:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 1.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    def close(self) -> None:
        self.stop()
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    # --- loop --------------------------------------------------------------------------------------------
    def _run(self) -> None:
        self.serve(self._stop.is_set)

    @property
    def serving(self) -> bool:
        """True while :meth:`serve` runs (in the server's thread or in a caller's)."""
        return self._serving

    def serve(self, should_stop: Callable[[], bool], on_timeout: Callable[[], None] | None = None,
              timeout_s: float | None = None, after: Callable[[], None] | None = None) -> None:
        """Receive, stamp, decode and answer datagrams in the *calling* thread until ``should_stop()`` is true
        (tested after every datagram and every receive timeout). ``on_timeout()`` is called after a receive
        timeout (``timeout_s``, default ``recv_timeout_s``: the socket's timeout meanwhile), ``after()`` once
        each datagram was handled (its reply sent). This is the loop of :meth:`start`'s thread; a driver calls
        it itself to answer from its own thread (inline responder). Datagrams never raise out of it (counters);
        exceptions of the callables propagate."""
        if self._sock is None:
            raise RuntimeError(f"{self.name}: serve() on a closed socket (open() first)")
        if self._serving:
            raise RuntimeError(f"{self.name}: already served by another loop (the responder thread or serve())")
        sock = self._sock
        if timeout_s is not None:
            if not (timeout_s > 0 and math.isfinite(timeout_s)):
                raise ValueError(f"timeout_s: expected a positive number of seconds, got {timeout_s!r}")
            sock.settimeout(timeout_s)
        self._serving = True
        self.serving_thread = threading.current_thread()
        try:
            self._loop(sock, should_stop, on_timeout, after)
        finally:
            self._serving = False
            self.serving_thread = None
            if timeout_s is not None and self._sock is sock:
                sock.settimeout(self.recv_timeout_s)

    def _loop(self, sock, should_stop, on_timeout, after) -> None:
        buf = self._buf
        bufs = [buf]
        kernel = self.kernel_stamps
        level, kind, unpack = socket.SOL_SOCKET, _SO_TIMESTAMPNS, _TIMESPEC.unpack_from
        c = self.counters
        while not should_stop():
            try:
                if kernel:
                    n, anc, _flags, addr = sock.recvmsg_into(bufs, _ANC_SIZE)
                else:
                    n, addr = sock.recvfrom_into(buf)
            except socket.timeout:
                c.recv_timeouts += 1
                self._check_lost(time.monotonic_ns())
                if on_timeout is not None:
                    on_timeout()
                continue
            except OSError:
                if should_stop() or self._sock is None:
                    break
                c.recv_errors += 1  # e.g. ECONNREFUSED from an ICMP of an earlier send
                time.sleep(0.0005)
                continue
            t_user = time.monotonic_ns()
            t_ns = t_user
            if kernel:
                t_ns = kernel_stamp_ns(anc, t_user, time.time_ns(), level, kind, unpack)
                if t_ns is None:
                    t_ns = t_user
                    c.stamp_fallbacks += 1
            self._t_user_ns = t_user
            try:
                self.handle(n, addr, t_ns)
            except Exception:  # noqa: BLE001 - the loop never dies on a codec bug
                c.handler_errors += 1
            if after is not None:
                after()

    def _check_lost(self, t_ns: int) -> None:
        if self.t_last_ns >= 0 and not self._lost_flag and t_ns - self.t_last_ns > self.lost_after_ns:
            self._lost_flag = True
            self.counters.silences += 1
            self.codec.on_lost(t_ns)

    def _restarted(self, seq: int, t_ns: int) -> bool:
        """After a silence, from the locked source: did the controller start a new sequence?"""
        tr = self.tracker
        if tr.highest is not None and tr.delta_fn(seq, tr.highest) <= -tr.window:
            return True
        return self._continues is not None and not self._continues(seq, t_ns)

    def handle(self, n: int, addr, t_ns: int) -> None:
        """Process one datagram of ``n`` bytes in the buffer, that arrived at ``t_ns`` (public for tests and
        single-step use)."""
        c = self.counters
        t_user = self._t_user_ns if self._t_user_ns >= 0 else t_ns
        self._t_user_ns = -1
        ch = self.controller_host
        if ch is not None and (addr[0] != ch or (self.controller_port is not None and addr[1] != self.controller_port)):
            c.refused_sources += 1
            return
        silent = self.t_last_ns < 0 or t_ns - self.t_last_ns > self.lost_after_ns
        if self.source is not None and addr != self.source and not silent:
            c.foreign += 1
            return
        if n >= len(self._buf):
            c.malformed += 1
            return
        try:
            seq = self.codec.decode(self._view[:n], t_ns)
        except Malformed:
            seq = None
        if seq is None:
            c.malformed += 1
            return
        if silent and self.t_last_ns >= 0 and not self._lost_flag:
            c.silences += 1  # the silence ended before a receive timeout noticed it
        if addr != self.source or (silent and self._restarted(seq, t_ns)):
            if self.source is not None:
                c.streams_lost += 1
            self.source = addr
            self.tracker.reset()
            c.stream_starts += 1
            self.codec.on_stream_reset(t_ns)
        self._lost_flag = False
        self.t_last_ns = t_ns
        c.received += 1
        tr = self.tracker
        kind = tr.classify(seq)
        c.missed, c.duplicates, c.reordered, c.too_old = tr.missed, tr.duplicates, tr.reordered, tr.too_old
        out = self.codec.reply(kind, t_ns)
        if out is None:
            return
        if self.reply_delay_fn is not None:
            d = self.reply_delay_fn(seq)
            if d:
                if d == math.inf:
                    c.suppressed_replies += 1
                    return
                time.sleep(d)
        t_send = time.monotonic_ns()  # stamped before the send: never later than the reply really left
        try:
            self._sock.sendto(out, addr)
        except OSError:
            c.send_errors += 1
            return
        lat = t_send - t_ns
        c.replies_sent += 1
        if lat > self.deadline_ns:
            c.late_replies += 1
            self.late_seqs.append(seq)
        if lat > c.max_latency_ns:
            c.max_latency_ns = lat
        q = t_user - t_ns
        if q > c.max_queue_ns:
            c.max_queue_ns = q
        i = self._lat_i
        self.latencies[i] = lat
        self.queue_delays[i] = q
        self._lat_i = (i + 1) % len(self.latencies)
        self._lat_n += 1

    def _recent(self):
        k = min(self._lat_n, len(self.latencies))
        return self.latencies[:k], self.queue_delays[:k]

    def latency_percentiles_us(self, ps=(50, 99)) -> dict:
        """Percentiles of the recent reply latencies (kernel arrival stamp → reply handed to the socket), µs;
        also ``max`` and ``n``."""
        lat, _ = self._recent()
        return percentiles_us(lat, ps)

    def latency_split_us(self, ps=(50, 99, 99.9)) -> dict:
        """The recent reply latencies split where the GIL and the scheduler hide them, µs: ``socket_to_reply``
        (kernel stamp → sendto), ``queue`` (kernel stamp → recvmsg returned: the wait in the socket queue)
        and ``user`` (recvmsg returned → sendto: what a user-space stamp would have shown)."""
        lat, q = self._recent()
        return {
            "socket_to_reply": percentiles_us(lat, ps),
            "queue": percentiles_us(q, ps),
            "user": percentiles_us([a - b for a, b in zip(lat, q)], ps),
        }


# =====================================================================================================
# Client side: the base of the loopback controller emulators (drivers/emulators/*). The emulated
# controller is the clock master: it sends one datagram per cycle on an absolute-deadline schedule and
# collects the replies in between (``select`` with µs timeouts, no busy spin).
# =====================================================================================================

import os  # noqa: E402
from dataclasses import fields as _dc_fields  # noqa: E402


@dataclass
class FaultPlan:
    """Faults to inject, by cyclic packet index ``k`` (0 = first cyclic packet after any handshake).

    * ``drop``: the packet is not sent (its sequence number is consumed: the driver sees a gap)
    * ``duplicate``: the packet is sent twice
    * ``reorder``: packet k is held back and sent right after packet k+1
    * ``delay``: ``{k: seconds}`` packet k leaves that much later (the schedule after it stays absolute)
    * ``malformed``: an extra datagram of random bytes is sent before packet k
    * ``truncated``: an extra, truncated copy of packet k is sent before it
    * ``steal``: a second socket (another client) sends a copy of packet k to the driver
    """

    drop: set = field(default_factory=set)
    duplicate: set = field(default_factory=set)
    reorder: set = field(default_factory=set)
    delay: dict = field(default_factory=dict)
    malformed: set = field(default_factory=set)
    truncated: set = field(default_factory=set)
    steal: set = field(default_factory=set)

    @classmethod
    def random(cls, seed: int, cycles: int, rates: dict, start: int = 50, delay_s: float = 0.003) -> "FaultPlan":
        """Deterministic plan for ``seed``: each kind hits a cycle in ``start..cycles-10`` with its rate;
        kinds never share a cycle and a reordered/dropped cycle is never adjacent to another fault."""
        import random as _random

        rng = _random.Random(seed)
        plan = cls()
        used: set[int] = set()
        for kind in ("drop", "duplicate", "reorder", "delay", "malformed", "truncated", "steal"):
            rate = rates.get(kind, 0.0)
            if rate <= 0:
                continue
            n = max(1, int(round(rate * (cycles - start - 10))))
            tries = 0
            while n and tries < 100 * n:
                tries += 1
                k = rng.randrange(start, cycles - 10)
                if used & {k - 2, k - 1, k, k + 1, k + 2}:
                    continue
                used.add(k)
                n -= 1
                if kind == "delay":
                    plan.delay[k] = delay_s
                else:
                    getattr(plan, kind).add(k)
        return plan

    def counts(self) -> dict:
        return {f.name: len(getattr(self, f.name)) for f in _dc_fields(self)}


def check_loopback(host: str, setting: str = "host") -> str:
    """``host`` if it is an IPv4 loopback literal (what the emulators bind and send to), else ValueError."""
    check_host(host, setting)
    if not is_loopback_host(host):
        raise ValueError(f"{setting}: emulators only talk to loopback (127.0.0.0/8), got {host!r}")
    return host


class CyclicEmulator:
    """Base of an emulated controller (UDP client, clock master). Subclasses implement the hooks."""

    period_s: float = 0.001
    deadline_s: float = 0.002
    #: when the loop itself falls more than this many periods behind its schedule it resynchronises (the lost
    #: time is skipped, ``overruns`` counts it); until then it catches up by sending the due packets back to back
    resync_after_periods: float = 5.0

    def __init__(self, port: int, host: str = "127.0.0.1", seconds: float = 2.0, faults: FaultPlan | None = None,
                 seed: int = 0, stop_at: int | None = None, restart_after_s: float | None = None,
                 record_truth: bool = True, source_host: str | None = None, source_port: int = 0):
        """``host``/``port``: the driver's (server's) address; ``source_host``/``source_port``: what this
        controller sends from (default ``host`` and a free port), e.g. another loopback address to play a
        second sender, or a fixed port for a driver that accepts only that one."""
        check_loopback(host)
        source_host = host if source_host is None else check_loopback(source_host, "source_host")
        if not isinstance(source_port, int) or not 0 <= source_port <= 65535:
            raise ValueError(f"source_port: expected 0..65535 (0: a free one), got {source_port!r}")
        self.source = (source_host, source_port)
        if not isinstance(port, int) or not 1 <= port <= 65535:
            raise ValueError(f"port: expected the driver's port 1..65535, got {port!r}")
        if not 0 < seconds <= 600:
            raise ValueError(f"seconds: expected 0 < seconds <= 600, got {seconds!r}")
        self.addr = (host, port)
        self.seconds = float(seconds)
        self.faults = faults if faults is not None else FaultPlan()
        self.seed = seed
        self.stop_at = stop_at
        self.restart_after_s = restart_after_s
        self.record_truth = record_truth
        import random as _random

        self.rng = _random.Random(seed)
        self.sock: socket.socket | None = None
        self.thief: socket.socket | None = None
        self._rbuf = bytearray(65536)
        self.stats = dict(
            sent=0, cycles=0, replies=0, late_replies=0, missing_replies=0, duplicate_replies=0,
            validation_failures=0, failures={}, injected={k: 0 for k in FaultPlan().counts()},
            overruns=0, restarts=0, exit_reason=None, exit_cycle=None, stopped_at=None,
        )
        self._sent_t: dict = {}  # key -> send time ns (sent, not yet answered)
        self._answered: dict = {}  # key -> True for answered (for duplicate replies)
        self._lat = array("q")
        self.late_keys: list = []
        # when each late / missing reply's packet was sent (monotonic ns): a run splits them by its phases
        self.late_sent_ns: list = []
        self.missing_sent_ns: list = []
        self.truth_keys: list = []
        self.truth_q: list = []
        self._stop_flag = False

    # --- hooks ---------------------------------------------------------------------------------------
    def handshake(self, t_end: float) -> bool:
        return True

    def build(self, k: int) -> tuple:
        """Build cyclic packet ``k``: ``(key, bytes)``; also advance the model one period."""
        raise NotImplementedError

    def reply_key(self, data: memoryview):
        """Validate a reply; returns the key of the packet it answers or ``None`` (a validation failure
        recorded through ``fail``)."""
        raise NotImplementedError

    def on_reply(self, key, data: memoryview, t_ns: int, latency_ns: int) -> None:
        pass

    def on_cycle(self, k: int, t_ns: int) -> None:
        """Called after packet k was (or was not) sent; subclasses check their own deadlines here."""

    def new_stream(self) -> None:
        """Reset the protocol state for a restart (new socket, new handshake / IPOC stream)."""

    # --- helpers -------------------------------------------------------------------------------------
    def fail(self, reason: str) -> None:
        self.stats["validation_failures"] += 1
        f = self.stats["failures"]
        f[reason] = f.get(reason, 0) + 1

    def stop(self, reason: str, k: int | None = None) -> None:
        if not self._stop_flag:
            self._stop_flag = True
            self.stats["exit_reason"] = reason
            self.stats["exit_cycle"] = k

    def _open(self) -> None:
        if self.sock is not None:
            self.sock.close()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(self.source)
        self.sock.setblocking(False)

    def send(self, data, key=None) -> None:
        t = time.monotonic_ns()  # stamped before the send: the measured latency is never too small
        try:
            self.sock.sendto(data, self.addr)
        except OSError:
            self.stats.setdefault("send_errors", 0)
            self.stats["send_errors"] += 1
            return
        self.stats["sent"] += 1
        if key is not None and key not in self._sent_t and key not in self._answered:
            self._sent_t[key] = t

    def pump(self, until_ns: int) -> None:
        """Receive and handle replies until the monotonic time ``until_ns``."""
        sock = self.sock
        buf = self._rbuf
        while True:
            now = time.monotonic_ns()
            left = until_ns - now
            if left <= 0:
                return
            try:
                r, _, _ = select.select([sock], [], [], left / 1e9)
            except (OSError, ValueError):
                return
            if not r:
                return
            while True:
                try:
                    n, _ = sock.recvfrom_into(buf)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    break  # ICMP port unreachable: the driver is gone
                t = time.monotonic_ns()
                self._handle_reply(memoryview(buf)[:n], t)

    def _handle_reply(self, data, t_ns: int) -> None:
        key = self.reply_key(data)
        if key is None:
            return
        t_sent = self._sent_t.pop(key, None)
        if t_sent is None:
            if key in self._answered:
                self.stats["duplicate_replies"] += 1
            else:
                self.fail("reply_to_unknown_packet")
            return
        self._answered[key] = True
        lat = t_ns - t_sent
        self.stats["replies"] += 1
        self._lat.append(lat)
        if lat > self.deadline_s * 1e9:
            self.stats["late_replies"] += 1
            if len(self.late_keys) < 100000:
                self.late_keys.append(key)
                self.late_sent_ns.append(t_sent)
        self.on_reply(key, data, t_ns, lat)

    def _prune(self, now_ns: int, older_than_ns: int) -> None:
        dead = [(k, t) for k, t in self._sent_t.items() if now_ns - t > older_than_ns]
        for k, t in dead:
            del self._sent_t[k]
            if len(self.missing_sent_ns) < 100000:
                self.missing_sent_ns.append(t)
            self._answered[k] = True  # a reply after this is counted as a duplicate, not unknown
            self.stats["missing_replies"] += 1
        if len(self._answered) > 20000:
            for k in list(self._answered)[:10000]:
                del self._answered[k]

    # --- main loop -----------------------------------------------------------------------------------
    def run(self) -> dict:
        t_start = time.monotonic()
        t_end = t_start + self.seconds
        self._open()
        try:
            if not self.handshake(t_end):
                self.stop("handshake_failed")
                return self.result()
            fp = self.faults
            period_ns = int(self.period_s * 1e9)
            t0 = time.monotonic_ns()
            k = 0
            kk = 0  # index within the current stream's schedule
            held = None
            while not self._stop_flag and time.monotonic() < t_end:
                due = t0 + kk * period_ns + int(fp.delay.get(k, 0.0) * 1e9)
                self.pump(due)
                now = time.monotonic_ns()
                if now - due > self.resync_after_periods * period_ns:  # the emulator itself fell behind
                    self.stats["overruns"] += 1
                    t0 = now - kk * period_ns
                if self.stop_at is not None and k == self.stop_at:
                    self.stats["stopped_at"] = k
                    if self.restart_after_s is None:
                        self.pump(now + int(max(0.05, 2 * self.deadline_s) * 1e9))
                        self.stop("stop_at", k)
                        break
                    self.pump(now + int(self.restart_after_s * 1e9))
                    self._prune(time.monotonic_ns(), 0)
                    self._answered.clear()  # a new stream reuses sequence numbers
                    self.stop_at = None
                    self.stats["restarts"] += 1
                    self._open()
                    self.new_stream()
                    if not self.handshake(t_end):
                        self.stop("handshake_failed")
                        break
                    t0 = time.monotonic_ns()
                    kk = 0
                    continue
                key, pkt = self.build(k)
                if self._stop_flag:
                    break
                inj = self.stats["injected"]
                if k in fp.malformed:
                    inj["malformed"] += 1
                    self.send(bytes(self.rng.getrandbits(8) for _ in range(self.rng.randrange(1, 300))))
                if k in fp.truncated:
                    inj["truncated"] += 1
                    self.send(pkt[: self.rng.randrange(1, len(pkt))])
                if k in fp.steal:
                    inj["steal"] += 1
                    if self.thief is None:
                        self.thief = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                        self.thief.bind((self.source[0], 0))
                    self.thief.sendto(pkt, self.addr)
                    self.stats["sent"] += 1
                if k in fp.delay:
                    inj["delay"] += 1
                if k in fp.drop:
                    inj["drop"] += 1
                elif k in fp.reorder and held is None:
                    inj["reorder"] += 1
                    held = (key, pkt)
                else:
                    self.send(pkt, key)
                    if held is not None:
                        self.send(held[1], held[0])
                        held = None
                    if k in fp.duplicate:
                        inj["duplicate"] += 1
                        self.send(pkt)
                self.stats["cycles"] += 1
                self.on_cycle(k, time.monotonic_ns())
                self._prune(time.monotonic_ns(), int(0.5e9))
                k += 1
                kk += 1
            # final drain: late replies still count
            self.pump(time.monotonic_ns() + int(max(0.05, 3 * self.deadline_s) * 1e9))
            self._prune(time.monotonic_ns(), 0)
        finally:
            self.sock.close()
            if self.thief is not None:
                self.thief.close()
        return self.result()

    def result(self) -> dict:
        lat = sorted(self._lat)
        out = dict(self.stats)
        if lat:
            out["latency_us"] = {
                "p50": lat[len(lat) // 2] / 1e3,
                "p99": lat[min(len(lat) - 1, int(0.99 * (len(lat) - 1)))] / 1e3,
                "max": lat[-1] / 1e3,
            }
        out["late_keys"] = list(self.late_keys)
        out["late_sent_ns"] = list(self.late_sent_ns)
        out["missing_sent_ns"] = list(self.missing_sent_ns)
        out["truth_keys"] = self.truth_keys
        out["truth_q"] = self.truth_q
        return out


def _subproc_main() -> None:
    """Entry of the emulator child process: a pickled (module, class, kwargs) on stdin, the pickled
    ``("ok", stats)`` / ``("error", text)`` on stdout."""
    import importlib
    import pickle
    import sys

    module, clsname, kwargs = pickle.load(sys.stdin.buffer)
    try:
        cls = getattr(importlib.import_module(module), clsname)
        out = ("ok", cls(**kwargs).run())
    except BaseException as exc:  # noqa: BLE001 - reported to the parent
        out = ("error", repr(exc))
    sys.stdout.buffer.write(pickle.dumps(out))
    sys.stdout.buffer.flush()


class EmulatorProcess:
    """Run an emulator class in a separate Python process (its own GIL); ``result()`` returns its stats.

    A plain subprocess (not ``multiprocessing``) so that it works from any caller, including scripts
    without a ``__main__`` guard. The child gets the project root on ``PYTHONPATH``.
    """

    def __init__(self, cls, **kwargs):
        import pickle
        import subprocess
        import sys

        root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        env = dict(os.environ)
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        self.seconds = float(kwargs.get("seconds", 2.0))
        self.proc = subprocess.Popen(
            [sys.executable, "-c", "from drivers.udp_cyclic import _subproc_main; _subproc_main()"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, cwd=root,
        )
        self.proc.stdin.write(pickle.dumps((cls.__module__, cls.__name__, kwargs)))
        self.proc.stdin.close()
        self.proc.stdin = None  # communicate() must not touch it again

    def result(self, timeout_s: float | None = None) -> dict:
        import pickle
        import subprocess

        timeout_s = self.seconds + 30.0 if timeout_s is None else timeout_s
        try:
            out, err = self.proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()
            raise TimeoutError("emulator process did not finish") from None
        try:
            status, res = pickle.loads(out)
        except Exception:  # noqa: BLE001
            raise RuntimeError(f"emulator process crashed: {err.decode(errors='replace')[-2000:]}") from None
        if status != "ok":
            raise RuntimeError(f"emulator failed: {res}")
        return res

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        try:
            self.proc.communicate(timeout=5)
        except Exception:  # noqa: BLE001
            pass
