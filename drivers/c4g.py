"""Comau C4G Open driver: codec, handshake and mode-4 joint streaming on the cyclic UDP core.

Protocol facts: PROTOCOLS.md §3.1 (libC4gOpen). Summary of what this module does:

* The PC is the UDP server (``CyclicUdpServer``), the C4G (SMP+) the client and clock master.
* Handshake: every datagram before the init packet is a *sync* packet, echoed with ``seq + 1``; the
  1200-byte init packet (``<97i80f3i120f``) is parsed and echoed; afterwards packets of
  ``12 + 36·N_open`` bytes are cyclic. A short packet with ``seq <= 12`` during cyclic streaming is a
  controller restart (sync again); a 1200-byte packet at any time is a new init (client restart, mode 506).
* Reply rule (libC4gOpen's ``send``): the reply carries ``rx seq + 1`` (wrapping ``> 0x7FFF`` to 1), a status
  word of zeros but for our arm's byte ``EXIT_FROM_OPEN = 1`` when leaving open mode, a functionality word of
  0, and every axis' received mode echoed unless the driver changes it (505 / 508 on a fault).
* Per axis: mode 4 (absolute target position + target velocity) carries the application's command; every
  other mode is answered with the debug echo (targets ← rx targets, measure ← actual, ffw ← actual/target
  current clamped to the current limit), so the C4G's own motion is untouched until all axes report 4.
* Leaving and ending open mode (PROTOCOLS.md §3.1): ``close()`` leaves open mode the way the PC does - status
  byte 1 (EXIT_FROM_OPEN) while the received modes are echoed and the last target is held with zero
  velocity; 504 is the controller's mode and the driver never sends it of its own. When the *controller*
  sends 504 (its PDL2 program ended open mode) the session has ended normally: the driver stops commanding,
  answers with the echo, goes to ``inactive`` (``session_ended``), no DRIVE OFF, no error; ``activate()``
  waits for the next session's mode 4.
* Faults: following error (|actual − last target| > FollowingError) → 508 on the offending axes and 505 on
  the others; drive off, the controller leaving open mode otherwise (to a mode other than 504), or any
  driver failure → 505 on every axis, with status byte 1. After a leave or fault reply has been sent the
  driver keeps answering with it until it is closed.
* Responder (``responder=``): ``"thread"`` (default) - a background thread answers every packet. For a new
  cycle it publishes the state, wakes ``wait_state()``, waits for the application's ``write()`` until
  ``app_wait_s`` after the packet arrived (its kernel stamp: a packet queued behind a stall is answered at
  once) and otherwise answers with the held last command (counted as ``app_late``). The reply therefore
  goes out before the deadline even when the application is slow. ``"inline"`` - no thread: ``activate()``
  runs the handshake in the calling thread and ``serve(step, stop)`` answers there, each reply computed by
  ``step(state)`` right after its state arrived (no hand-over between threads, so no GIL hand-over either:
  the reply path of a control process whose one thread runs arm, F/T and controller).

[UNVERIFIED] and therefore configuration: wire byte order (``byte_order``, default little-endian); the
meaning of the open-axes map values (``axis_map_base``: packet record index, 0-based by default); the
motor↔joint map, built from TxRate and KinInflCoeff as::

    motor_rev = M @ q_rad,  M = diag(tx)/(2π) + wrist coupling
    m5 = tx5·(q5 + k54·q4 + k56·q6)/(2π),  m6 = tx6·(q6 + k64·q4)/(2π)     (k54, k64, k56 = KinInflCoeff[3:6])

overridable with ``tx_rate``, ``coupling`` or a full ``motor_per_joint_rad`` matrix; sync packet contents
(echoed verbatim but for seq).

Velocity unit: in mode 4 ``targetVelocity`` is the gear-rotation change per sample, what libC4gOpen's
TestMode4 sends (PROTOCOLS.md §3.1), and that is the default (``velocity_unit="rotations_per_sample"``);
``velocity_unit="rotations_per_second"`` sends gear rotations per second instead. The Rx ``actualVelocity`` is
read in the same unit ([UNVERIFIED]: no reference states it).

Reconnect: after a controller restart the C4G sends sync packets again (or an init packet after 506): the
driver re-handshakes by itself, the state is LOST meanwhile, and commanding resumes only when all axes are
back in mode 4 *and* the application has written a new command (the old one is discarded).
"""

from __future__ import annotations

import math
import struct
import threading
import time
from dataclasses import dataclass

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
    wrap_delta,
)

__all__ = [
    "SEQ_MAX",
    "DRIVE_ON",
    "EXIT_FROM_OPEN",
    "MODE_STANDARD",
    "MODE_ABS_POS",
    "MODE_DEBUG",
    "MODE_ACTIVE_FREEZE",
    "MODE_DRIVING_ON",
    "MODE_PASSIVE_FREEZE",
    "MODE_EXIT",
    "MODE_DRIVE_OFF",
    "MODE_RESTART",
    "MODE_FOLLOWING_ERROR",
    "INIT_SIZE",
    "C4GInit",
    "C4GFormats",
    "parse_byte_order",
    "next_seq",
    "seq_delta",
    "encode_init",
    "decode_init",
    "transmission_matrix",
    "C4GArm",
]

SEQ_MAX = 0x7FFF
DRIVE_ON = 5
EXIT_FROM_OPEN = 1
MODE_STANDARD = 0
MODE_ABS_POS = 4
MODE_ABS_POS_STANDBY = 14
MODE_DEBUG = 10
MODE_ACTIVE_FREEZE = 500
MODE_DRIVING_ON = 501
MODE_PASSIVE_FREEZE = 502
MODE_EXIT = 504
MODE_DRIVE_OFF = 505
MODE_RESTART = 506
MODE_FOLLOWING_ERROR = 508
_HOLD_MODES = (MODE_ABS_POS_STANDBY, MODE_ACTIVE_FREEZE, MODE_DRIVING_ON, MODE_PASSIVE_FREEZE)
_EXIT_MODES = (MODE_EXIT, MODE_DRIVE_OFF, MODE_FOLLOWING_ERROR)

INIT_SIZE = 1200
HEADER_SIZE = 12
AXIS_SIZE = 36
NOT_OPEN = 0xFF
MAX_ABS_VALUE = 1e7  # |motor rotations| or |rev/s| beyond this is an absurd value: packet dropped
VELOCITY_UNITS = ("rotations_per_sample", "rotations_per_second")
_LEAVE = EXIT_FROM_OPEN  # internal exit kind: leave open mode cleanly (status byte 1, modes echoed)


def parse_byte_order(byte_order) -> str:
    table = {"little": "<", "<": "<", "le": "<", "big": ">", ">": ">", "be": ">", "!": ">"}
    key = byte_order.lower() if isinstance(byte_order, str) else None
    if key not in table:
        raise ValueError(f"byte_order: expected 'little' or 'big' (or '<' / '>'), got {byte_order!r}")
    return table[key]


def next_seq(seq: int) -> int:
    """libC4gOpen reply rule: rx seq + 1, wrapping values above 0x7FFF to 1."""
    return 1 if seq + 1 > SEQ_MAX else seq + 1


def seq_delta(seq: int, last: int) -> int:
    return wrap_delta(seq, last, 1, SEQ_MAX)


class C4GFormats:
    """Preallocated ``struct.Struct`` objects for one byte order."""

    def __init__(self, byte_order="little"):
        bo = parse_byte_order(byte_order)
        self.bo = bo
        self.header = struct.Struct(bo + "3i")
        self.axis = struct.Struct(bo + "i8f")
        self.init = struct.Struct(bo + "97i80f3i120f")
        self.seq = struct.Struct(bo + "i")
        assert self.header.size == HEADER_SIZE and self.axis.size == AXIS_SIZE and self.init.size == INIT_SIZE


@dataclass
class C4GInit:
    """Content of the 1200-byte init packet. Per-arm arrays are 4×10 (arm 1..4, axis 1..10)."""

    seq: int = 10
    fields_per_packet: int = 0
    fields_per_axis: int = 9
    n_open: int = 6
    open_mode: np.ndarray | None = None  # int 4×10
    header_types: tuple = (0, 0, 0)
    axis_types: tuple = (0,) * 9
    sample_time_ms: int = 1
    open_axes_map: np.ndarray | None = None  # int 4×10, NOT_OPEN = 0xFF
    calibration: np.ndarray | None = None  # f 4×10 [gear rotations]
    current_limit: np.ndarray | None = None  # f 4×10 [A]
    version: tuple = (1, 0, 0)
    kin_infl: np.ndarray | None = None  # f 4×10; [3], [4], [5] = coupling 5←4, 6←4, 5←6
    tx_rate: np.ndarray | None = None  # f 4×10
    following_error: np.ndarray | None = None  # f 4×10 [gear rotations]

    def arm_axes(self, arm_index: int = 1, base: int = 0) -> list[tuple[int, int]]:
        """``[(axis 0..9, packet slot), ...]`` of the open axes of ``arm_index`` (1..4), by axis."""
        row = self.open_axes_map[arm_index - 1]
        return [(j, int(v) - base) for j, v in enumerate(row) if int(v) != NOT_OPEN]


def _arr(x, dtype, fill=0):
    a = np.full((4, 10), fill, dtype=dtype)
    if x is not None:
        a[:] = np.asarray(x, dtype=dtype).reshape(4, 10)
    return a


def encode_init(init: C4GInit, formats: C4GFormats) -> bytes:
    ints1 = [init.seq, init.fields_per_packet, init.fields_per_axis, init.n_open]
    ints1 += _arr(init.open_mode, np.int64).ravel().tolist()
    ints1 += list(init.header_types) + list(init.axis_types) + [init.sample_time_ms]
    ints1 += _arr(init.open_axes_map, np.int64, NOT_OPEN).ravel().tolist()
    floats1 = _arr(init.calibration, float).ravel().tolist() + _arr(init.current_limit, float).ravel().tolist()
    ints2 = list(init.version)
    floats2 = (
        _arr(init.kin_infl, float).ravel().tolist()
        + _arr(init.tx_rate, float).ravel().tolist()
        + _arr(init.following_error, float).ravel().tolist()
    )
    return formats.init.pack(*ints1, *floats1, *ints2, *floats2)


def decode_init(buf, formats: C4GFormats, axis_map_base: int = 0) -> C4GInit:
    """Parse and validate an init packet; raises :class:`Malformed` on anything inconsistent."""
    if len(buf) != INIT_SIZE:
        raise Malformed(f"init packet of {len(buf)} bytes, expected {INIT_SIZE}")
    v = formats.init.unpack_from(buf)
    i1, f1, i2, f2 = v[:97], v[97:177], v[177:180], v[180:300]
    seq, fpp, fpa, n_open = i1[0:4]
    if not 1 <= seq <= SEQ_MAX:
        raise Malformed("init seq out of range")
    if not 1 <= n_open <= 40:
        raise Malformed(f"numberOfAxesInOpenMode={n_open}")
    sample = i1[56]
    if sample not in (1, 2):
        raise Malformed(f"sampleTime={sample} ms (1 or 2 expected)")
    fl1 = np.array(f1, dtype=float).reshape(2, 4, 10)
    fl2 = np.array(f2, dtype=float).reshape(3, 4, 10)
    if not (np.isfinite(fl1).all() and np.isfinite(fl2).all()):
        raise Malformed("non-finite value in the init packet")
    if (np.abs(fl1) > 1e9).any() or (np.abs(fl2) > 1e9).any():
        raise Malformed("absurd value in the init packet")
    amap = np.array(i1[57:97], dtype=np.int64).reshape(4, 10)
    slots = amap[amap != NOT_OPEN] - axis_map_base
    if len(slots) != n_open or (slots < 0).any() or (slots >= n_open).any() or len(set(slots.tolist())) != len(slots):
        raise Malformed("open-axes map inconsistent with numberOfAxesInOpenMode")
    return C4GInit(
        seq=seq,
        fields_per_packet=fpp,
        fields_per_axis=fpa,
        n_open=n_open,
        open_mode=np.array(i1[4:44], dtype=np.int64).reshape(4, 10),
        header_types=tuple(i1[44:47]),
        axis_types=tuple(i1[47:56]),
        sample_time_ms=sample,
        open_axes_map=amap,
        calibration=fl1[0],
        current_limit=fl1[1],
        version=tuple(i2),
        kin_infl=fl2[0],
        tx_rate=fl2[1],
        following_error=fl2[2],
    )


def transmission_matrix(axes: list[int], tx_rate, kin_infl) -> np.ndarray:
    """Motor revolutions per joint radian for the open ``axes`` (0-based axis numbers, sorted).

    ``tx_rate[j]`` and ``kin_infl[j]`` are indexed by axis number (length ≥ max axis + 1). Coupling terms
    apply when the axes involved are open: 5←4 = kin_infl[3], 6←4 = kin_infl[4], 5←6 = kin_infl[5].
    """
    n = len(axes)
    pos = {a: i for i, a in enumerate(axes)}
    M = np.zeros((n, n))
    for i, a in enumerate(axes):
        M[i, i] = tx_rate[a] / (2 * math.pi)
    for (dst, src, k) in ((4, 3, 3), (5, 3, 4), (4, 5, 5)):
        if dst in pos and src in pos and len(kin_infl) > k:
            M[pos[dst], pos[src]] = kin_infl[k] * tx_rate[dst] / (2 * math.pi)
    return M


# handshake phases
_SYNC, _CYCLIC = 0, 1


class C4GArm(InlineResponderMixin, ClockedStateMixin, Arm):
    """Comau C4G Open arm in mode 4 (absolute target position + velocity), PC side (UDP server).

    Control loop::

        arm = C4GArm(port=1000)            # port 0 = ephemeral (tests); arm.port after configure()
        arm.configure(); arm.activate()     # activate waits for the handshake and all axes in mode 4
        while running:
            s = arm.wait_state(0.01)        # paced by the controller (1 or 2 ms)
            arm.write(JointCommand(s.t_ns, q_cmd, dq_cmd))
        arm.close()                          # leaves open mode (status byte 1), then releases the socket

    Inline (``responder="inline"``): the reply is computed in the thread that received the state::

        arm = C4GArm(port=1000, responder="inline")
        arm.configure(); arm.activate()     # the handshake is answered from this thread
        arm.serve(lambda s: JointCommand(s.t_ns, q_cmd(s)), stop)   # until stop (an Event or a callable)
        arm.close()                          # leaves open mode, answering from this thread

    In inline mode ``step`` also sees the states of a fault (ERROR) or of a session the controller ended
    (504); their commands are not used.

    ``controller_host`` (optionally ``controller_port``): the C4G's address, the only sender answered; every
    datagram from another is dropped and counted (``refused_sources``, drivers/udp_cyclic.py).
    """

    clocked = True

    def __init__(
        self,
        name: str = "c4g",
        host: str = "127.0.0.1",
        port: int = 1000,
        arm_index: int = 1,
        byte_order: str = "little",
        axis_map_base: int = 0,
        tx_rate=None,
        coupling=None,
        motor_per_joint_rad=None,
        velocity_unit: str = "rotations_per_sample",
        deadline_s: float = 0.002,
        app_wait_s: float | None = None,
        stale_after_s: float | None = None,
        lost_after_s: float = 0.1,
        handshake_timeout_s: float = 10.0,
        open_mode_timeout_s: float = 10.0,
        exit_timeout_s: float = 0.2,
        check_following_error: bool = True,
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
        if arm_index not in (1, 2, 3, 4):
            raise ValueError(f"arm_index: expected 1..4, got {arm_index!r}")
        if axis_map_base not in (0, 1):
            raise ValueError(f"axis_map_base: expected 0 or 1, got {axis_map_base!r}")
        self.fmt = C4GFormats(byte_order)
        self.byte_order = "little" if self.fmt.bo == "<" else "big"
        self.arm_index = arm_index
        self.axis_map_base = axis_map_base
        self._tx_override = None if tx_rate is None else self._check_vector(tx_rate, "tx_rate")
        if coupling is not None:
            coupling = self._check_vector(coupling, "coupling")
            if len(coupling) != 3:
                raise ValueError("coupling: expected (k54, k64, k56), three numbers")
        self._coupling_override = coupling
        self._M_override = None
        if motor_per_joint_rad is not None:
            M = np.asarray(motor_per_joint_rad, dtype=float)
            if M.ndim != 2 or M.shape[0] != M.shape[1] or not np.isfinite(M).all():
                raise ValueError("motor_per_joint_rad: expected a finite square matrix")
            if np.linalg.cond(M) > 1e12:
                raise ValueError("motor_per_joint_rad: matrix is singular")
            self._M_override = M
        if velocity_unit not in VELOCITY_UNITS:
            raise ValueError(f"velocity_unit: expected one of {VELOCITY_UNITS}, got {velocity_unit!r}")
        self.velocity_unit = velocity_unit
        self._vel_scale = 1.0  # wire velocity per gear rotation per second (set from the sample time)
        self.deadline_s = deadline_s
        self._app_wait_cfg = app_wait_s
        self._stale_cfg = stale_after_s
        self.lost_after_s = lost_after_s
        self.handshake_timeout_s = handshake_timeout_s
        self.open_mode_timeout_s = open_mode_timeout_s
        self.exit_timeout_s = exit_timeout_s
        self.check_following_error = check_following_error
        self.server = CyclicUdpServer(
            self, host, port, deadline_s=deadline_s, lost_after_s=lost_after_s, max_packet=INIT_SIZE, name=name,
            controller_host=controller_host, controller_port=controller_port,
        )
        self._reply = bytearray(INIT_SIZE)
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._written = threading.Event()
        self._reset_stream_state()
        self.init: C4GInit | None = None
        self.config_error: ValueError | None = None
        self.app_late = 0
        self.handshakes = 0
        self.syncs_echoed = 0
        self.exit_replies = 0
        self.fault: str | None = None
        self.session_ended = False  # the controller ended open mode (504): a normal end, not a fault
        self.sessions_ended = 0
        self._exit_mode = 0  # 0 = none, else _LEAVE / MODE_DRIVE_OFF / MODE_FOLLOWING_ERROR
        self._fe_axes: set[int] = set()
        self._streaming = False
        self._t_write_ns = 0
        self._init_inline()
        self._state = JointState(-1, -1, Status.LOST, frozen_array(np.zeros(0)), frozen_array(np.zeros(0)))
        self._state_gen = 0
        self.counters.extra["core"] = self.server.counters  # the cyclic core's counters, live

    @staticmethod
    def _check_vector(x, setting):
        try:
            a = np.asarray(x, dtype=float).ravel()
        except (TypeError, ValueError):
            raise ValueError(f"{setting}: expected a sequence of numbers, got {x!r}") from None
        if not np.isfinite(a).all():
            raise ValueError(f"{setting}: non-finite value in {x!r}")
        return a

    def _reset_stream_state(self):
        self._phase = _SYNC
        self._kind = None  # what decode found: "sync" | "init" | "cyc"
        self._n = 0
        self._all_mode4 = False
        self._drive_on_seen = False
        self._has_cmd = False
        self._rx_seq = 0
        self._cyc_seen = False
        self._restart = False
        self.session_ended = False

    # --- configuration from the init packet --------------------------------------------------------------
    def _setup_from_init(self, init: C4GInit) -> None:
        """Packet layout, timing and the motor/joint map from the init packet; a configuration problem is
        kept in ``config_error`` (raised by ``activate``) and the driver answers with the exit mode."""
        self.config_error = None
        axes_slots = init.arm_axes(self.arm_index, self.axis_map_base)
        if not axes_slots:
            axes_slots = []
        axes = [a for a, _ in axes_slots]
        n = len(axes)
        self._axes = axes
        self._slot_list = [s for _, s in axes_slots]
        self._slot_to_j = {s: j for j, s in enumerate(self._slot_list)}
        self._n_slots = init.n_open
        self._cyc_size = HEADER_SIZE + AXIS_SIZE * init.n_open
        row = self.arm_index - 1
        self.n_joints = n
        self.period_s = init.sample_time_ms * 1e-3
        self._vel_scale = self.period_s if self.velocity_unit == "rotations_per_sample" else 1.0
        self.stale_after_s = self._stale_cfg if self._stale_cfg is not None else self.period_s + self.deadline_s
        self.app_wait_s = self._app_wait_cfg if self._app_wait_cfg is not None else 0.4 * self.period_s
        self.current_limit = np.abs(init.current_limit[row])
        self.following_error = init.following_error[row].astype(float)
        self._fe_thr = np.array([self.following_error[a] for a in axes])
        ns = init.n_open
        self._rx_mode = [0] * ns
        self._rx_f = [(0.0,) * 8 for _ in range(ns)]
        self._dec_modes = [0] * ns
        self._dec_f = [(0.0,) * 8] * ns
        self._rx_status = b"\0\0\0\0"
        self._rx_func = 0
        self._tx_pos = np.zeros(n)  # motor targets held / sent for our axes
        self._tx_vel = np.zeros(n)
        self._cmd_pos = np.zeros(n)
        self._cmd_vel = np.zeros(n)
        self._act = np.zeros(n)
        self._actv = np.zeros(n)
        self._cur_lim_slot = [0.0] * ns
        for j, s in enumerate(self._slot_list):
            self._cur_lim_slot[s] = float(self.current_limit[axes[j]])
        self.M = self.Minv = np.eye(n)
        try:
            M = self._transmission(init, axes, row)
        except ValueError as exc:
            self.config_error = exc
            return
        self.M = M
        self.Minv = np.linalg.inv(M)

    def _transmission(self, init: C4GInit, axes: list[int], row: int) -> np.ndarray:
        n = len(axes)
        if n == 0:
            raise ValueError(f"arm_index: arm {self.arm_index} has no open axes in the init packet")
        if self._M_override is not None:
            if self._M_override.shape != (n, n):
                raise ValueError(f"motor_per_joint_rad: shape {self._M_override.shape} but the arm has {n} open axes")
            return self._M_override
        tx = init.tx_rate[row].astype(float).copy()
        if self._tx_override is not None:
            if len(self._tx_override) != n:
                raise ValueError(f"tx_rate: {len(self._tx_override)} values given but the arm has {n} open axes")
            tx[axes] = self._tx_override
        bad = [a + 1 for a in axes if not (math.isfinite(tx[a]) and abs(tx[a]) > 1e-9)]
        if bad:
            raise ValueError(
                f"tx_rate: transmission ratio missing (0) for axes {bad} of arm {self.arm_index} in the init "
                "packet and no override given (setting 'tx_rate' or 'motor_per_joint_rad')"
            )
        k = init.kin_infl[row].astype(float).copy()
        if self._coupling_override is not None:
            k[3:6] = self._coupling_override
        M = transmission_matrix(axes, tx, k)
        if np.linalg.cond(M) > 1e12:
            raise ValueError("tx_rate/coupling: the motor/joint transmission matrix is singular")
        return M

    # --- codec interface (called from the responder thread) --------------------------------------------
    def delta(self, seq: int, last: int) -> int:
        return seq_delta(seq, last)

    def decode(self, view, t_ns: int):
        n = len(view)
        if n < HEADER_SIZE or n % 4 or n > INIT_SIZE:
            raise Malformed("size")
        seq = self.fmt.seq.unpack_from(view, 0)[0]
        if not 1 <= seq <= SEQ_MAX:
            raise Malformed("seq")
        self._n = n
        if n == INIT_SIZE:
            self._init_pending = decode_init(view, self.fmt, self.axis_map_base)
            self._kind = "init"
            # a new sequence starts here: after cyclic packets (client restart, 506), or while waiting for an
            # init (a controller restart during a handshake: its seq 10 was seen before). Only a resend of the
            # init just taken (cyclic phase, no cyclic packet yet) is a duplicate.
            if self._cyc_seen or self._phase == _SYNC:
                self.server.tracker.reset()
            return seq
        if self._phase == _CYCLIC and n == self._cyc_size:
            hdr = self.fmt.header.unpack_from(view, 0)
            unpack = self.fmt.axis.unpack_from
            modes, fl = self._dec_modes, self._dec_f
            for s in range(self._n_slots):
                v = unpack(view, HEADER_SIZE + AXIS_SIZE * s)
                for x in v[1:]:
                    if not (-MAX_ABS_VALUE < x < MAX_ABS_VALUE):  # also rejects NaN
                        raise Malformed("non-finite or absurd axis value")
                modes[s] = v[0]
                fl[s] = v[1:]
            self._dec_status = bytes(view[4:8])
            self._dec_func = hdr[2]
            self._kind = "cyc"
            self._cyc_seen = True
            return seq
        if self._phase == _SYNC or seq <= 12:
            self._kind = "sync"
            # controller restart: a sync during cyclic streaming, or its first sync (seq 1) after an init was
            # taken but before any cyclic packet (the syncs that follow an init are 11 and 12)
            self._restart = self._phase == _CYCLIC and (self._cyc_seen or seq == 1)
            if self._restart:  # a new sequence
                self.server.tracker.reset()
            return seq
        raise Malformed("unexpected packet size")

    def on_stream_reset(self, t_ns: int) -> None:
        pass  # the handshake state follows the packet contents (sync / init), not the silence

    def on_lost(self, t_ns: int) -> None:
        with self._cond:
            self._cond.notify_all()

    def _echo(self, view_n: int, seq: int):
        out = self._reply
        out[:view_n] = self.server._buf[:view_n]
        self.fmt.seq.pack_into(out, 0, next_seq(seq))
        return memoryview(out)[:view_n]

    def reply(self, kind: int, t_ns: int):
        k = self._kind
        n = self._n
        seq = self.fmt.seq.unpack_from(self.server._buf, 0)[0]
        if k == "sync":
            if self._restart:  # controller restart: re-handshake
                with self._cond:
                    self._reset_stream_state()
                    self._state = self._state_lost()
                    self._cond.notify_all()
            self.syncs_echoed += 1
            return self._echo(n, seq)
        if k == "init":
            init = self._init_pending
            with self._cond:
                if kind == NEW or self.init is None:
                    self._reset_stream_state()
                    self.init = init
                    self._setup_from_init(init)
                    self._phase = _CYCLIC
                    self.handshakes += 1
                    if self.config_error is not None:
                        self.fault = str(self.config_error)
                        self._exit_mode = _LEAVE
                    self._state = self._state_lost()
                    self._cond.notify_all()
            return self._echo(n, seq)
        # cyclic
        if kind == NEW:
            self._on_new_cycle(seq, t_ns)
        return self._build_reply(seq)

    def _state_lost(self):
        z = frozen_array(np.zeros(self.n_joints))
        return JointState(-1, -1, Status.LOST, z, z)

    def _on_new_cycle(self, seq: int, t_ns: int) -> None:
        modes, fl = self._dec_modes, self._dec_f
        self._rx_mode[:] = modes
        self._rx_f[:] = fl
        self._rx_status = self._dec_status
        self._rx_func = self._dec_func
        self._rx_seq = seq
        slots = self._slot_list
        act, actv = self._act, self._actv
        all4 = True
        fault = None
        ended = self.session_ended
        end = False
        for j, s in enumerate(slots):
            m = modes[s]
            f = fl[s]
            act[j] = f[2]
            actv[j] = f[3]
            if m != MODE_ABS_POS:
                all4 = False
                if m not in _HOLD_MODES:
                    # echo the controller's own target while the axis is not (yet) in mode 4
                    self._tx_pos[j] = f[0]
                    self._tx_vel[j] = f[1]
                if m == MODE_EXIT:
                    end = not ended
                elif self._all_mode4 and m not in _HOLD_MODES and fault is None:
                    fault = f"controller left open mode (mode {m} on axis {self._axes[j] + 1})"
        status_byte = self._rx_status[self.arm_index - 1]
        drive_on = status_byte == DRIVE_ON
        if drive_on:
            self._drive_on_seen = True
        elif self._drive_on_seen and fault is None and self._exit_mode == 0 and not (ended or end):
            fault = f"drives off (status byte {status_byte})"
        if end and fault is None:
            self._end_session()
            ended = True
        if all4 and not self._all_mode4:
            self._all_mode4 = True
            if ended:  # every axis back in mode 4 after an end: the next session (activate() again)
                self.session_ended = ended = False
        # following error against the target we sent last cycle (motor rotations)
        if self.check_following_error and self._all_mode4 and self._exit_mode == 0 and fault is None:
            err = np.abs(act - self._tx_pos)
            over = (self._fe_thr > 0) & (err > self._fe_thr)
            if over.any():
                self._fe_axes = {int(i) for i in np.nonzero(over)[0]}
                fault = "following error on axes " + ", ".join(
                    f"{self._axes[i] + 1} ({err[i]:.4g} > {self._fe_thr[i]:.4g} rot)" for i in sorted(self._fe_axes)
                )
        q = self.Minv @ act
        dq = self.Minv @ actv / self._vel_scale
        ok = drive_on and fault is None and self._exit_mode == 0
        st = JointState(t_ns, seq, Status.OK if ok else Status.ERROR, frozen_array(q), frozen_array(dq))
        wait = False
        with self._cond:
            self._state = st
            self._state_gen += 1
            if (self._streaming and self._has_cmd and self._exit_mode == 0 and fault is None and not ended
                    and self.responder == "thread"):
                self._written.clear()
                wait = True
            self._cond.notify_all()
        if fault is not None and self._exit_mode == 0:
            self.fault = fault
            if self._fe_axes:
                self._exit_mode = MODE_FOLLOWING_ERROR
            else:
                self._exit_mode = MODE_DRIVE_OFF
            if self.state in (LifecycleState.ACTIVE, LifecycleState.INACTIVE):
                self.fail(fault)
        if self._step is not None:  # inline: the application computes here, inside the controller's deadline
            self._call_step(st)
        elif wait and self._all_mode4 and fault is None:
            if not wait_written(self._written, t_ns, self.app_wait_s):
                self.app_late += 1
        if fault is not None:
            return
        if self._all_mode4 and self._has_cmd and self._exit_mode == 0 and not ended:
            with self._lock:
                self._tx_pos[:] = self._cmd_pos
                self._tx_vel[:] = self._cmd_vel

    def _end_session(self) -> None:
        """The controller sent 504: open mode ended normally. Stop commanding, go to ``inactive``."""
        with self._cond:
            self.session_ended = True
            self.sessions_ended += 1
            self._all_mode4 = False
            self._has_cmd = False
            self._streaming = False
            if self.state is LifecycleState.ACTIVE:
                self.state = LifecycleState.INACTIVE
            self._written.set()
            self._cond.notify_all()

    def _build_reply(self, seq: int):
        out = self._reply
        fmt = self.fmt
        exit_mode = self._exit_mode
        fmt.seq.pack_into(out, 0, next_seq(seq))
        out[4:8] = b"\0\0\0\0"  # libC4gOpen: 0 but for the EXIT byte of an arm leaving open mode
        if exit_mode:
            out[4 + self.arm_index - 1] = EXIT_FROM_OPEN
            self.exit_replies += 1
        fmt.seq.pack_into(out, 8, 0)  # functionality: 0, as libC4gOpen sends it
        pack = fmt.axis.pack_into
        s2j = self._slot_to_j
        for s in range(self._n_slots):
            m = self._rx_mode[s]
            f = self._rx_f[s]
            off = HEADER_SIZE + AXIS_SIZE * s
            j = s2j.get(s)
            lim = self._cur_lim_slot[s]
            cur = min(max(f[4], -lim), lim)
            if j is None:  # another arm's axis: debug echo
                pack(out, off, m, f[0], f[1], f[2], f[3], cur, 0.0, 0.0, 0.0)
                continue
            if exit_mode in (MODE_DRIVE_OFF, MODE_FOLLOWING_ERROR):
                em = MODE_FOLLOWING_ERROR if (exit_mode == MODE_FOLLOWING_ERROR and j in self._fe_axes) else (
                    MODE_DRIVE_OFF
                )
                pack(out, off, em, self._tx_pos[j], 0.0, f[2], 0.0, 0.0, 0.0, 0.0, 0.0)
            elif m == MODE_ABS_POS:  # leaving (status byte 1) or ended: hold the last target, zero velocity
                vel = 0.0 if exit_mode or self.session_ended else self._tx_vel[j]
                pack(out, off, m, self._tx_pos[j], vel, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
            else:  # mode 0 / debug / freezing / driving on: echo, do not command
                pack(out, off, m, f[0], f[1], f[2], f[3], cur, 0.0, 0.0, 0.0)
        return memoryview(out)[: self._cyc_size]

    # --- lifecycle -----------------------------------------------------------------------------------
    @property
    def port(self) -> int:
        return self.server.port

    def on_configure(self) -> None:
        self._exit_mode = 0
        self.fault = None
        self._fe_axes = set()
        self.server.open()
        if self.responder == "thread":
            self.server.start()

    def _wait_for(self, pred, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        if self.responder == "inline":  # answer the handshake from this thread until pred or the deadline
            self.server.serve(lambda: pred() or time.monotonic() >= deadline)
            return bool(pred())
        with self._cond:
            while not pred():
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(min(left, 0.05))
        return True

    def on_activate(self) -> None:
        if not self._wait_for(lambda: self.init is not None or self.config_error is not None, self.handshake_timeout_s):
            raise TimeoutError(f"handshake_timeout_s: no init packet within {self.handshake_timeout_s} s")
        if self.config_error is not None:
            raise self.config_error
        if not self._wait_for(lambda: self._all_mode4 or self._exit_mode != 0, self.open_mode_timeout_s):
            raise TimeoutError(
                f"open_mode_timeout_s: not all axes reached mode 4 within {self.open_mode_timeout_s} s (modes "
                f"{[self._rx_mode[s] for s in self._slot_list]})"
            )
        if self._exit_mode:
            raise RuntimeError(f"fault before activation: {self.fault}")
        with self._lock:
            self._has_cmd = False
            self._streaming = True

    def on_deactivate(self) -> None:
        with self._lock:
            self._streaming = False  # keep answering with the held command

    def _request_exit(self, mode: int) -> None:
        if self._exit_mode == 0:
            self._exit_mode = mode
        self._written.set()

    def on_error(self) -> None:
        self._streaming = False
        self._request_exit(MODE_DRIVE_OFF)
        self._wait_exit_sent()

    def _answering(self) -> bool:
        """Someone answers the controller: the responder thread, or (inline) the open socket, which serve()
        or close() itself answers from."""
        return self.server.running if self.responder == "thread" else self.server.is_open

    def _wait_exit_sent(self) -> None:
        """Until a reply carrying the pending exit has gone out (at most ``exit_timeout_s``, and only while the
        controller is talking)."""
        srv = self.server
        if self.init is None or not self._answering():
            return
        if srv.serving_thread is threading.current_thread():
            return  # called from the reply path itself: the reply being built carries the exit
        live = srv.t_last_ns >= 0 and time.monotonic_ns() - srv.t_last_ns < self.lost_after_s * 1e9
        n0 = self.exit_replies
        deadline = time.monotonic() + self.exit_timeout_s
        if srv.serving or self.responder == "thread":  # another thread answers: wait for it
            if not live:
                return
            while self.exit_replies == n0 and time.monotonic() < deadline:
                time.sleep(0.0005)
            return
        # inline, nobody serving: answer from here. Datagrams queued since serve() returned get the exit reply
        # too; done when one that arrived within the deadline was answered with it.
        if not (live or srv.pending()):
            return
        fresh = srv.deadline_ns
        srv.serve(lambda: (self.exit_replies > n0 and time.monotonic_ns() - srv.t_last_ns < fresh)
                  or time.monotonic() >= deadline, timeout_s=max(1e-3, min(0.02, self.exit_timeout_s)))

    def on_close(self) -> None:
        self._streaming = False
        try:
            if self._answering() and not self.session_ended:
                self._request_exit(_LEAVE)
                self._wait_exit_sent()
        finally:
            self.server.close()

    # --- real-time surface ---------------------------------------------------------------------------
    @property
    def commandable(self) -> bool:
        """True when ``write`` is accepted: active, every open axis in mode 4, no exit pending. After a
        controller restart it turns False until the new handshake and mode switch are done; re-plan from the
        current state when it turns True again."""
        return self.state is LifecycleState.ACTIVE and self._streaming and self._all_mode4 and self._exit_mode == 0

    def write(self, cmd: JointCommand) -> bool:
        if not self._set_command(cmd):
            return False
        self._written.set()
        return True

    def _set_command(self, cmd: JointCommand) -> bool:
        if not (self.state is LifecycleState.ACTIVE and self._streaming and self._all_mode4 and self._exit_mode == 0):
            return False
        try:
            q = np.asarray(cmd.q, dtype=float)
            if q.shape != (self.n_joints,) or not np.isfinite(q).all():
                return False
            pos = self.M @ q
            if len(cmd.dq):
                dq = np.asarray(cmd.dq, dtype=float)
                if dq.shape != (self.n_joints,) or not np.isfinite(dq).all():
                    return False
                vel = self.M @ dq
            else:  # finite difference over the real time between writes (never less than one cycle)
                now = time.monotonic_ns()
                dt = max(self.period_s, (now - self._t_write_ns) * 1e-9)
                vel = (pos - self._cmd_pos) / dt if self._has_cmd else np.zeros(self.n_joints)
                self._t_write_ns = now
            vel = vel * self._vel_scale  # gear rotations per sample (the reference's unit) or per second
        except Exception:  # noqa: BLE001 - never raises
            return False
        with self._lock:  # checked again under the lock: a restart may have reset the stream meanwhile
            if not (self._all_mode4 and self._streaming and self._exit_mode == 0):
                return False
            self._cmd_pos[:] = pos
            self._cmd_vel[:] = vel
            self._has_cmd = True
        return True

    def stats(self) -> dict:
        d = self.server.counters.as_dict()
        d.update(
            responder=self.responder,
            steps=self.steps,
            rejected_commands=self.rejected_commands,
            app_late=self.app_late,
            handshakes=self.handshakes,
            syncs_echoed=self.syncs_echoed,
            exit_replies=self.exit_replies,
            fault=self.fault,
            session_ended=self.session_ended,
            sessions_ended=self.sessions_ended,
            all_mode4=self._all_mode4,
            commandable=self.commandable,
        )
        return d
