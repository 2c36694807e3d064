"""Versioned binary messages of the runtime bus (arm state, control rows, estimate, control status, timing,
raw wrench, joint command, image features, simulation truth).

Every message is a 24-byte common header followed by a fixed little-endian body of its type. All floats
are IEEE-754 float64 (a decoded value is bit-identical to the encoded one: replays stay exact), SI units,
quaternions ``[w, x, y, z]``, ``t_ns`` monotonic-clock nanoseconds (>= 0)::

    off size field     type  meaning
      0   4  magic     4s    b"PBVM"
      4   2  version   u16   layout version of this type (1, but 3 for Estimate and 2 for ControlStatus)
      6   2  type      u16   1 ArmState, 2 ControlRows, 3 Estimate, 4 ControlStatus, 5 Timing, 6 WrenchSample,
                             7 JointCommand, 8 Features, 9 SimTruth (append-only: a code's meaning never changes)
      8   8  seq       u64   publisher's message counter (monotonic per key; receivers count gaps as drops)
     16   8  t_ns      i64   the message's stamp (per type below), >= 0
     24   .. body

Bodies (offsets from the start of the message)::

    ArmState (32 + 16 n bytes): the measured joints, for monitors and recordings
     24 u8 status (pbvic.types.Status)  25 u8 n_joints 1..12  26 u8 flags (bit 0: dq valid)  27 u8 0  28 u32 0
     32 f64 q[n] [rad]   32+8n f64 dq[n] [rad/s] (zeros when not valid)          t_ns: the joint sample's time

    ControlRows (32 + 64 n bytes): n = 1..256 rows of the stream the estimator needs (ControlHistory.append)
     24 u16 n_rows  26 u16 0  28 u32 0
     32 + 64 i: i64 t_ns  f64 p_tip[3] [m]  f64 h_e[3] [N]  u8 in_contact (0/1)  7 bytes 0
     row times strictly increasing                                               t_ns: when the batch was sent

    Estimate (432 bytes, version 3): the object pose the estimator publishes (pbvic.types.ObjectEstimate)
     24 u8 status  25 u8 points_used  26 u16 contact_rows  28 u8 verdict  29 3 bytes 0  32 u64 frame_seq
     40 f64 p[3] [m]  64 f64 q[4] (unit within 1e-6)  96 f64 P[36] (6×6 row-major, [δp; δθ], symmetric within
     1e-9 relative, diagonal >= 0)  384 f64 v[3] [m/s]  408 f64 w[3] [rad/s] (the object's velocity, base
     frame; version 2 ended before them)  t_ns: the frame's exposure time; seq: the estimator's estimate number

    ControlStatus (152 bytes, version 2): control telemetry (~50–100 Hz)
     24 u8 lifecycle (LIFECYCLES)  25 u8 phase (PHASES)  26 u8 hold_reason (HOLD_REASONS, 0 = not held)
     27 u8 flags (bit 0 in_contact, bit 1 held, bit 2 fault; held iff hold_reason != 0)
     28 u8 task (TASK_STATES; version 1 had a reserved word here)  29 u8 0  30 u16 0
     32 f64 p_d[3] [m]  56 p_r[3] [m]  80 h_e[3] [N]  104 m_e[3] [N·m]
     128 f64 age_arm_ms  136 age_ft_ms  144 age_estimate_ms (>= 0, or -1: nothing received yet)

    Timing (120 bytes): one task's loop statistics (~1 Hz)
     24 16s task (ASCII [A-Za-z0-9_.-], NUL-padded)  40 u64 cycles  48 u64 missed  56 u64 skipped
     64 f64 lateness_us p50, p99, p999, max (ordered)  96 f64 late_pct (0..100)  104 f64 compute_us p50, p99 (>= 0)

    WrenchSample (80 bytes): one raw F/T sample in the sensor frame, as the driver gave it (not tared)
     24 u8 status  25 7 bytes 0  32 f64 force[3] [N]  56 f64 torque[3] [N·m]
                                                   t_ns: the sample's time; seq: the sensor's sample counter

    JointCommand (32 + 16 n bytes): the joint set-point sent to the arm
     24 u8 n_joints 1..12  25 u8 flags (bit 0: dq sent)  26 6 bytes 0
     32 f64 q[n] [rad]   32+8n f64 dq[n] [rad/s] (zeros when not sent)             t_ns: when it was computed

    Features (32 + 16 n bytes): the landmark points of one camera frame (smart camera, feature-level sim)
     24 u8 status  25 u8 n_points 1..64  26 6 bytes 0
     32 f64 points[n][2] [px], one row per landmark of the model; a row of two NaN = not seen. NaN is allowed
     there and only there, and only as the canonical quiet NaN 0x7FF8000000000000 (JSON: null)
                                                   t_ns: the frame's exposure time; seq: the frame's number

    SimTruth (104 bytes): ground truth, only in simulation
     24 f64 f_contact[3] [N] (environment on the tip, base frame)  48 f64 p_obj[3] [m]  72 f64 q_obj[4] (unit
     within 1e-6)                                                  t_ns: the simulated time of the sample

The code tables (LIFECYCLES, PHASES, HOLD_REASONS, TASK_STATES) are append-only: a code's meaning never changes.

Each message type is a frozen dataclass with ``encode() -> bytes`` (ValueError naming the field for a value
the layout cannot carry: the sender's bug), ``decode(data, stats=None) -> Decoded`` (never raises; rejects
anything but an exact valid message with a reason from :data:`REASONS`, counted in the caller's
:class:`DecodeStats`), ``to_dict()`` (JSON-able), ``from_dict(d)`` and ``json_schema()`` (for MCAP
``jsonschema`` channels). :func:`decode_any` dispatches on the type field. :class:`RowBatch` is the
allocation-free builder of ControlRows for the 1 kHz loop.
"""

from __future__ import annotations

import math
import struct
from collections import Counter
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from pbvic.types import ObjectEstimate, Status

__all__ = [
    "MAGIC",
    "HEADER",
    "HEADER_SIZE",
    "REASONS",
    "LIFECYCLES",
    "PHASES",
    "HOLD_REASONS",
    "TASK_STATES",
    "MAX_JOINTS",
    "MAX_ROWS",
    "MAX_POINTS",
    "NOT_SEEN",
    "QUAT_TOL",
    "Header",
    "Decoded",
    "DecodeStats",
    "ArmState",
    "ControlRows",
    "Estimate",
    "ControlStatus",
    "Timing",
    "WrenchSample",
    "JointCommand",
    "Features",
    "SimTruth",
    "MESSAGE_TYPES",
    "RowBatch",
    "peek_header",
    "decode_any",
    "to_dict",
    "json_schema",
]

MAGIC = b"PBVM"
HEADER = struct.Struct("<4sHHQq")
HEADER_SIZE = HEADER.size
assert HEADER_SIZE == 24
MAX_JOINTS = 12
MAX_ROWS = 256
MAX_POINTS = 64
QUAT_TOL = 1e-6  # | |q| - 1 | a decoder accepts
COV_SYM_TOL = 1e-9  # |P - Pᵀ| <= tol · (1 + max |P|)
_U64_MAX = (1 << 64) - 1
_I64_MAX = (1 << 63) - 1

REASONS = (
    "type",  # not bytes-like
    "short",  # shorter than the common header
    "magic",
    "version",  # a layout version this decoder does not know
    "msgtype",  # unknown type, or not the type this decoder reads
    "size",  # length inconsistent with the type (and its count)
    "count",  # n_joints / n_rows / n_points outside its range
    "reserved",  # a reserved byte or flag bit is not 0, or a bool byte is not 0/1
    "code",  # unknown status / lifecycle / phase / hold-reason code, or held inconsistent with its reason
    "timestamp",  # negative t_ns, or row times not strictly increasing
    "nonfinite",  # NaN or inf in a float field (Features: a NaN other than a canonical not-seen row)
    "quaternion",  # not unit within QUAT_TOL
    "covariance",  # not symmetric, or a negative variance
    "range",  # a value outside its documented range (ages, percent, percentile order, task name)
    "internal",  # the decoder itself failed (a bug: tests assert it never happens)
)

#: process lifecycle of a control or estimation process (ControlStatus.lifecycle)
LIFECYCLES = ("starting", "running", "stopping", "stopped", "failed")
#: controller phase: "init" before the first tick, then the planner's phases (pbvic.control.planner.PHASES)
PHASES = ("init", "wait", "goto", "approach", "settle", "hold", "retract", "done")
#: why the command is held: "" (not held), the controller's HOLD_REASONS, then process-level reasons
HOLD_REASONS = ("", "time_invalid", "joint_status", "joint_invalid", "wrench_status", "wrench_invalid",
                "estimate_invalid", "state_nonfinite", "estimate_stale", "shutdown", "deactivated")
#: the task's own state (pbvic.control.controller.TASK_STATES, ControlStatus.task)
TASK_STATES = ("idle", "running", "done", "aborted")


@dataclass(frozen=True, slots=True)
class Header:
    version: int
    type: int
    seq: int
    t_ns: int


def peek_header(data) -> Header | None:
    """The common header of a pbvic message (``None`` if ``data`` does not start with one). No other check."""
    try:
        if len(data) < HEADER_SIZE:
            return None
        magic, version, mtype, seq, t_ns = HEADER.unpack_from(data, 0)
    except Exception:  # noqa: BLE001 - not bytes-like
        return None
    return Header(version, mtype, seq, t_ns) if magic == MAGIC else None


@dataclass(frozen=True, slots=True)
class Decoded:
    """Result of a ``decode``: ``ok`` and the message in ``value``, or ``ok=False`` and a ``reason``."""

    ok: bool
    reason: str | None = None
    value: object = None


class DecodeStats:
    """Caller-owned counters of a stream's decode results: ``accepted`` and ``rejected[reason]``."""

    __slots__ = ("accepted", "rejected")

    def __init__(self):
        self.accepted = 0
        self.rejected: Counter = Counter()

    def record(self, d: Decoded) -> Decoded:
        if d.ok:
            self.accepted += 1
        else:
            self.rejected[d.reason] += 1
        return d

    @property
    def total_rejected(self) -> int:
        return sum(self.rejected.values())

    def as_dict(self) -> dict:
        return {"accepted": self.accepted, "rejected": dict(self.rejected)}

    def __repr__(self) -> str:
        return f"DecodeStats(accepted={self.accepted}, rejected={dict(self.rejected)})"


class Reject(Exception):
    """A decode or encode check failed (``reason``, ``field``, human ``detail``): raised by the codecs' checks and
    caught inside the codecs (public for the tests that compare two decoders' rejections)."""

    def __init__(self, reason: str, field_name: str, detail: str):
        super().__init__(detail)
        self.reason, self.field, self.detail = reason, field_name, detail


# --- checks shared by encoders (raise ValueError) and decoders (reject with a reason) -----------------------
def _ro(a: np.ndarray) -> np.ndarray:
    if a.flags.writeable:
        a.setflags(write=False)
    return a


def _vec(x, n: int, name: str) -> np.ndarray:
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise Reject("size", name, f"expected {n} numbers, got {x!r}") from None
    if a.shape != (n,):
        raise Reject("size", name, f"expected shape ({n},), got {a.shape}")
    if not all(map(math.isfinite, a.tolist())):  # faster than np.isfinite for a few values
        raise Reject("nonfinite", name, f"non-finite value in {a.tolist()}")
    return a


def _finite(x, name: str) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError):
        raise Reject("range", name, f"expected a number, got {x!r}") from None
    if not math.isfinite(v):
        raise Reject("nonfinite", name, f"expected a finite number, got {v}")
    return v


def _int(x, lo: int, hi: int, name: str, reason: str = "range") -> int:
    if isinstance(x, bool) or not isinstance(x, (int, np.integer)):
        raise Reject(reason, name, f"expected an integer, got {x!r}")
    v = int(x)
    if not lo <= v <= hi:
        raise Reject(reason, name, f"expected {lo}..{hi}, got {v}")
    return v


def _code(value, table: tuple, name: str) -> int:
    try:
        return table.index(value)
    except ValueError:
        raise Reject("code", name, f"expected one of {table}, got {value!r}") from None


def _status(x, name: str = "status") -> Status:
    try:
        return Status(x) if not isinstance(x, str) else Status[x]
    except (ValueError, KeyError):
        raise Reject("code", name, f"expected a pbvic.types.Status, got {x!r}") from None


def _stamp(t_ns, name: str = "t_ns") -> int:
    return _int(t_ns, 0, _I64_MAX, name, "timestamp")


# --- the message types --------------------------------------------------------------------------------------
class _Message:
    """Common encode/decode machinery. Subclasses define TYPE, VERSION, ``_body`` (pack), ``_parse``
    (unpack from a buffer whose header was checked), ``_validated`` (normalise and check every field),
    ``_props`` (JSON schema properties) and ``to_dict``/``from_dict``."""

    TYPE: ClassVar[int] = 0
    VERSION: ClassVar[int] = 1
    __slots__ = ()

    def encode(self) -> bytes:
        """The wire bytes. ValueError (naming the field) for a value the layout cannot carry."""
        try:
            v = self._validated()
        except Reject as r:
            raise ValueError(f"{type(self).__name__}.{r.field}: {r.detail}") from None
        return HEADER.pack(MAGIC, self.VERSION, self.TYPE, v.seq, v.t_ns) + v._body()

    @classmethod
    def decode(cls, data, stats: DecodeStats | None = None) -> Decoded:
        """Decode one message of this type strictly. Never raises."""
        d = _decode(data, cls)
        return stats.record(d) if stats is not None else d

    @classmethod
    def _decoded(cls, buf: bytes, seq: int, t_ns: int) -> "_Message":
        """The checked value of a buffer whose header was checked: ``_parse`` then ``_validated`` (a type
        whose decode is hot does both in one pass)."""
        return cls._parse(buf, seq, t_ns)._validated()

    @classmethod
    def json_schema(cls) -> dict:
        props = {"seq": {"type": "integer", "minimum": 0, "description": "publisher's message counter"},
                 "t_ns": {"type": "integer", "minimum": 0, "description": cls._T_DOC}}
        props.update(cls._props())
        return {"title": f"pbvic.{cls.__name__}", "description": (cls.__doc__ or "").strip().split("\n")[0],
                "type": "object", "properties": props, "required": list(props)}


def _decode(data, want: type | None) -> Decoded:
    try:
        if isinstance(data, bytes):
            buf = data
        elif isinstance(data, (bytearray, memoryview)):
            buf = bytes(data)
        else:
            return Decoded(False, "type")
        if len(buf) < HEADER_SIZE:
            return Decoded(False, "short")
        magic, version, mtype, seq, t_ns = HEADER.unpack_from(buf, 0)
        if magic != MAGIC:
            return Decoded(False, "magic")
        cls = MESSAGE_TYPES.get(mtype)
        if cls is None or (want is not None and cls is not want):
            return Decoded(False, "msgtype")
        if version != cls.VERSION:
            return Decoded(False, "version")
        if t_ns < 0:
            return Decoded(False, "timestamp")
        try:
            value = cls._decoded(buf, seq, t_ns)
        except Reject as r:
            return Decoded(False, r.reason)
        return Decoded(True, None, value)
    except Exception:  # noqa: BLE001 - last line of defence: a decoder never raises into a loop
        return Decoded(False, "internal")


def _reserved(*values) -> None:
    if any(values):
        raise Reject("reserved", "reserved", "reserved field not 0")


def _f64(buf: bytes, offset: int, n: int) -> np.ndarray:
    return np.frombuffer(buf, dtype="<f8", count=n, offset=offset)


def _num_props(names, desc) -> dict:
    return {k: {"type": "number", "description": desc} for k in names}


def _arr(n: int, desc: str) -> dict:
    return {"type": "array", "items": {"type": "number"}, "minItems": n, "maxItems": n, "description": desc}


def _joint_vectors(q, dq) -> tuple[np.ndarray, np.ndarray]:
    """Validated read-only joint vectors: ``q`` of 1..MAX_JOINTS numbers, ``dq`` as many or empty (none)."""
    try:
        q = np.asarray(q, dtype=np.float64)
    except (TypeError, ValueError):
        raise Reject("size", "q", f"expected 1..{MAX_JOINTS} numbers, got {q!r}") from None
    n = q.shape[0] if q.ndim == 1 else -1
    if not 1 <= n <= MAX_JOINTS:
        raise Reject("count", "q", f"expected 1..{MAX_JOINTS} joints, got shape {q.shape}")
    dq = np.zeros(0) if dq is None else dq
    dq = _ro(_vec(dq, n, "dq")) if np.size(dq) else _ro(np.zeros(0))
    return _ro(_vec(q, n, "q")), dq


_ARM_HEAD = struct.Struct("<BBBBI")


@dataclass(frozen=True, slots=True, eq=False)
class ArmState(_Message):
    """Measured joint positions and velocities of the arm."""

    TYPE: ClassVar[int] = 1
    _T_DOC: ClassVar[str] = "time of the joint sample [ns, monotonic]"
    t_ns: int
    seq: int
    status: Status
    q: np.ndarray
    dq: np.ndarray = field(default_factory=lambda: np.zeros(0))  # empty: not measured

    def _validated(self) -> "ArmState":
        q, dq = _joint_vectors(self.q, self.dq)
        return ArmState(_stamp(self.t_ns), _int(self.seq, 0, _U64_MAX, "seq"), _status(self.status), q, dq)

    def _body(self) -> bytes:
        n = self.q.shape[0]
        dq = self.dq if self.dq.size else np.zeros(n)
        return (_ARM_HEAD.pack(int(self.status), n, 1 if self.dq.size else 0, 0, 0)
                + self.q.astype("<f8").tobytes() + dq.astype("<f8").tobytes())

    @classmethod
    def _parse(cls, buf: bytes, seq: int, t_ns: int) -> "ArmState":
        if len(buf) < HEADER_SIZE + _ARM_HEAD.size:
            raise Reject("size", "body", "shorter than the ArmState head")
        status, n, flags, r0, r1 = _ARM_HEAD.unpack_from(buf, HEADER_SIZE)
        if not 1 <= n <= MAX_JOINTS:
            raise Reject("count", "n_joints", f"{n}")
        if len(buf) != HEADER_SIZE + _ARM_HEAD.size + 16 * n:
            raise Reject("size", "body", "length does not match n_joints")
        _reserved(flags & ~1, r0, r1)
        off = HEADER_SIZE + _ARM_HEAD.size
        dq = _f64(buf, off + 8 * n, n) if flags & 1 else np.zeros(0)
        if not flags & 1 and _f64(buf, off + 8 * n, n).any():
            raise Reject("reserved", "dq", "dq marked not valid but not zero")
        return cls(t_ns, seq, _status(status), _f64(buf, off, n), dq)

    @classmethod
    def _props(cls) -> dict:
        return {"status": {"type": "string", "enum": [s.name for s in Status]},
                "q": {"type": "array", "items": {"type": "number"}, "description": "joint positions [rad]"},
                "dq": {"type": "array", "items": {"type": "number"},
                       "description": "joint velocities [rad/s]; empty: not measured"}}

    def to_dict(self) -> dict:
        return {"seq": int(self.seq), "t_ns": int(self.t_ns), "status": Status(self.status).name,
                "q": np.asarray(self.q, float).tolist(), "dq": np.asarray(self.dq, float).tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> "ArmState":
        return cls(d["t_ns"], d["seq"], Status[d["status"]], np.asarray(d["q"], float), np.asarray(d["dq"], float))


_ROWS_HEAD = struct.Struct("<HHI")
_ROW = struct.Struct("<q3d3dB7x")
ROW_SIZE = _ROW.size
assert ROW_SIZE == 64
_ROW_DTYPE = np.dtype([("t_ns", "<i8"), ("p_tip", "<f8", (3,)), ("h_e", "<f8", (3,)), ("in_contact", "u1"),
                       ("pad", "u1", (7,))])
assert _ROW_DTYPE.itemsize == ROW_SIZE


@dataclass(frozen=True, slots=True, eq=False)
class ControlRows(_Message):
    """A batch of control-stream rows (tip position, wrench on the robot, contact flag) for the estimator."""

    TYPE: ClassVar[int] = 2
    _T_DOC: ClassVar[str] = "when the batch was sent [ns, monotonic]"
    t_ns: int
    seq: int
    rows_t_ns: np.ndarray  # (n,) int64, strictly increasing
    p_tip: np.ndarray  # (n, 3) [m]
    h_e: np.ndarray  # (n, 3) [N]
    in_contact: np.ndarray  # (n,) bool

    def __len__(self) -> int:
        return int(np.shape(self.rows_t_ns)[0])

    def _validated(self) -> "ControlRows":
        t = np.asarray(self.rows_t_ns)
        n = t.shape[0] if t.ndim == 1 else -1
        if not 1 <= n <= MAX_ROWS:
            raise Reject("count", "rows_t_ns", f"expected 1..{MAX_ROWS} rows, got shape {t.shape}")
        if t.dtype.kind not in "iu":
            raise Reject("timestamp", "rows_t_ns", f"expected integer nanoseconds, got dtype {t.dtype}")
        if t.dtype.kind == "u" and (t > _I64_MAX).any():
            raise Reject("timestamp", "rows_t_ns", "a row time exceeds i64")
        t = t.astype(np.int64, copy=False)
        if t[0] < 0 or (n > 1 and (np.diff(t) <= 0).any()):
            raise Reject("timestamp", "rows_t_ns", "row times must be >= 0 and strictly increasing")
        p, h = np.asarray(self.p_tip, dtype=np.float64), np.asarray(self.h_e, dtype=np.float64)
        for name, a in (("p_tip", p), ("h_e", h)):
            if a.shape != (n, 3):
                raise Reject("size", name, f"expected shape ({n}, 3), got {a.shape}")
            if not np.isfinite(a).all():
                raise Reject("nonfinite", name, "non-finite value")
        c = np.asarray(self.in_contact)
        if c.shape != (n,):
            raise Reject("size", "in_contact", f"expected shape ({n},), got {c.shape}")
        return ControlRows(_stamp(self.t_ns), _int(self.seq, 0, _U64_MAX, "seq"), _ro(t), _ro(p), _ro(h),
                           _ro(c.astype(bool, copy=False)))

    def _body(self) -> bytes:
        n = len(self)
        rows = np.zeros(n, _ROW_DTYPE)
        rows["t_ns"], rows["p_tip"], rows["h_e"] = self.rows_t_ns, self.p_tip, self.h_e
        rows["in_contact"] = self.in_contact
        return _ROWS_HEAD.pack(n, 0, 0) + rows.tobytes()

    @staticmethod
    def _row_count(buf: bytes) -> int:
        """The batch head's checks (size, row count, reserved words), shared by both decodes; the row count."""
        if len(buf) < HEADER_SIZE + _ROWS_HEAD.size:
            raise Reject("size", "body", "shorter than the ControlRows head")
        n, r0, r1 = _ROWS_HEAD.unpack_from(buf, HEADER_SIZE)
        if not 1 <= n <= MAX_ROWS:
            raise Reject("count", "n_rows", f"{n}")
        if len(buf) != HEADER_SIZE + _ROWS_HEAD.size + ROW_SIZE * n:
            raise Reject("size", "body", "length does not match n_rows")
        _reserved(r0, r1)
        return n

    @classmethod
    def _parse(cls, buf: bytes, seq: int, t_ns: int) -> "ControlRows":
        # the two-step decode's first step (then _validated): the reference _decoded is tested against
        n = cls._row_count(buf)
        rows = np.frombuffer(buf, dtype=_ROW_DTYPE, count=n, offset=HEADER_SIZE + _ROWS_HEAD.size)
        if rows["pad"].any() or (rows["in_contact"] > 1).any():
            raise Reject("reserved", "rows", "padding not 0 or in_contact not 0/1")
        return cls(t_ns, seq, rows["t_ns"], rows["p_tip"], rows["h_e"], rows["in_contact"].astype(bool))

    @classmethod
    def _decoded(cls, buf: bytes, seq: int, t_ns: int) -> "ControlRows":
        """``_parse`` then ``_validated`` in one pass (every batch of the 1 kHz stream is decoded): the same
        checks in the same order, the same rejects, equal arrays; the rows read as 8 little-endian words each
        (t_ns, p_tip, h_e, then in_contact and the 7 pad bytes as one word: 0 or 1 when both are valid)
        instead of through the structured dtype's field views. tests/test_messages.py checks it against the
        two-step decode."""
        n = cls._row_count(buf)
        words = np.frombuffer(buf, dtype="<u8", count=8 * n, offset=HEADER_SIZE + _ROWS_HEAD.size).reshape(n, 8)
        # count_nonzero: the cheapest reduction of a small mask (any/all and np.diff go through Python wrappers)
        cnz = np.count_nonzero
        flag = words[:, 7]
        if cnz(flag > 1):
            raise Reject("reserved", "rows", "padding not 0 or in_contact not 0/1")
        t = words[:, 0].view("<i8")
        if t[0] < 0 or (n > 1 and cnz(t[1:] <= t[:-1])):
            raise Reject("timestamp", "rows_t_ns", "row times must be >= 0 and strictly increasing")
        f = words.view("<f8")
        p, h = f[:, 1:4], f[:, 4:7]
        if cnz(np.isfinite(f[:, 1:7])) != 6 * n:  # which one, in _validated's order
            raise Reject("nonfinite", "p_tip" if cnz(np.isfinite(p)) != 3 * n else "h_e", "non-finite value")
        c = flag != 0
        c.setflags(write=False)
        # the header's t_ns (>= 0, checked) and seq (u64) are in range: _validated's _stamp and _int pass them
        return cls(t_ns, seq, t, p, h, c)

    def append_to(self, history) -> None:
        """Append every row to a :class:`pbvic.estimation.history.ControlHistory`."""
        t, p, h, c = self.rows_t_ns, self.p_tip, self.h_e, self.in_contact
        extend = getattr(history, "extend", None)
        if extend is not None:  # the whole batch at once (ControlHistory.extend)
            extend(t, p, h, c)
            return
        for i in range(len(self)):
            history.append(int(t[i]), p[i], h[i], bool(c[i]))

    @classmethod
    def _props(cls) -> dict:
        row = {"type": "object", "required": ["t_ns", "p_tip", "h_e", "in_contact"], "properties": {
            "t_ns": {"type": "integer", "description": "time of the control tick [ns, monotonic]"},
            "p_tip": _arr(3, "tip position in the base frame [m]"),
            "h_e": _arr(3, "force of the environment on the robot, base frame [N]"),
            "in_contact": {"type": "boolean"}}}
        return {"rows": {"type": "array", "items": row, "minItems": 1, "maxItems": MAX_ROWS}}

    def to_dict(self) -> dict:
        return {"seq": int(self.seq), "t_ns": int(self.t_ns), "rows": [
            {"t_ns": int(t), "p_tip": p.tolist(), "h_e": h.tolist(), "in_contact": bool(c)}
            for t, p, h, c in zip(self.rows_t_ns, self.p_tip, self.h_e, self.in_contact)]}

    @classmethod
    def from_dict(cls, d: dict) -> "ControlRows":
        rows = d["rows"]
        return cls(d["t_ns"], d["seq"], np.array([r["t_ns"] for r in rows], dtype=np.int64),
                   np.array([r["p_tip"] for r in rows], float).reshape(-1, 3),
                   np.array([r["h_e"] for r in rows], float).reshape(-1, 3),
                   np.array([r["in_contact"] for r in rows], bool))


_EST = struct.Struct("<BBHIQ3d4d36d3d3d")
assert _EST.size == 408


@dataclass(frozen=True, slots=True, eq=False)
class Estimate(_Message):
    """Object pose in the base frame and its covariance, as the estimator publishes it, with the estimator's
    health verdict (pbvic.types.EstimatorVerdict: 0 OK, 1 DEGRADED, 2 FAILED; version 2 carries it where
    version 1 had a reserved word) and the object's velocity (version 3)."""

    TYPE: ClassVar[int] = 3
    VERSION: ClassVar[int] = 3
    _T_DOC: ClassVar[str] = "exposure time of the frame the estimate is for [ns, monotonic]"
    t_ns: int
    seq: int
    status: Status
    p: np.ndarray  # (3,) [m]
    q: np.ndarray  # (4,) [w, x, y, z], unit
    P: np.ndarray  # (6, 6) covariance of [δp; δθ]
    frame_seq: int = 0  # the camera frame's sequence number
    points_used: int = 0  # landmark points in the update
    contact_rows: int = 0  # control rows in the contact window (0: no contact measurement)
    verdict: int = 0  # the estimator's health (EstimatorVerdict)
    v: np.ndarray = (0.0, 0.0, 0.0)  # (3,) the object origin's velocity [m/s], base frame
    w: np.ndarray = (0.0, 0.0, 0.0)  # (3,) the object's angular velocity [rad/s], base frame

    def _validated(self) -> "Estimate":
        q = _vec(self.q, 4, "q")
        w, x, y, z = q.tolist()
        norm = math.sqrt(w * w + x * x + y * y + z * z)
        if abs(norm - 1.0) > QUAT_TOL:
            raise Reject("quaternion", "q", f"expected a unit quaternion, |q| = {norm!r}")
        try:
            P = np.asarray(self.P, dtype=np.float64)
        except (TypeError, ValueError):
            raise Reject("size", "P", "expected a 6×6 matrix") from None
        if P.shape == (36,):
            P = P.reshape(6, 6)
        if P.shape != (6, 6):
            raise Reject("size", "P", f"expected shape (6, 6), got {P.shape}")
        f = P.ravel().tolist()  # plain floats: cheaper than numpy for 36 values
        if not all(map(math.isfinite, f)):
            raise Reject("nonfinite", "P", "non-finite value")
        tol = COV_SYM_TOL * (1.0 + max(map(abs, f)))
        if any(f[7 * i] < 0.0 for i in range(6)) or any(
                abs(f[6 * i + j] - f[6 * j + i]) > tol for i in range(6) for j in range(i + 1, 6)):
            raise Reject("covariance", "P", "expected a symmetric matrix with a non-negative diagonal")
        return Estimate(_stamp(self.t_ns), _int(self.seq, 0, _U64_MAX, "seq"), _status(self.status),
                        _ro(_vec(self.p, 3, "p")), _ro(q), _ro(P), _int(self.frame_seq, 0, _U64_MAX, "frame_seq"),
                        _int(self.points_used, 0, 255, "points_used"),
                        _int(self.contact_rows, 0, 65535, "contact_rows"), _int(self.verdict, 0, 2, "verdict"),
                        _ro(_vec(self.v, 3, "v")), _ro(_vec(self.w, 3, "w")))

    def _body(self) -> bytes:
        return _EST.pack(int(self.status), self.points_used, self.contact_rows, int(self.verdict), self.frame_seq,
                         *self.p.tolist(), *self.q.tolist(), *self.P.ravel().tolist(), *self.v.tolist(),
                         *self.w.tolist())

    @classmethod
    def _parse(cls, buf: bytes, seq: int, t_ns: int) -> "Estimate":
        if len(buf) != HEADER_SIZE + _EST.size:
            raise Reject("size", "body", "not the Estimate size")
        status, points, rows, word, frame_seq = struct.unpack_from("<BBHIQ", buf, HEADER_SIZE)
        _reserved(word >> 8)  # the verdict is the word's low byte, the rest reserved
        if (word & 0xFF) > 2:
            raise Reject("range", "verdict", f"expected 0..2, got {word & 0xFF}")
        f = _f64(buf, HEADER_SIZE + 16, 49)
        return cls(t_ns, seq, _status(status), f[0:3], f[3:7], f[7:43].reshape(6, 6), frame_seq, points, rows,
                   word & 0xFF, f[43:46], f[46:49])

    @classmethod
    def from_object_estimate(cls, e, *, frame_seq: int = 0, points_used: int = 0, contact_rows: int = 0,
                             verdict: int = 0) -> "Estimate":
        """From a :class:`pbvic.types.ObjectEstimate` (its ``seq`` becomes the message's)."""
        return cls(e.t_ns, e.seq, e.status, e.p, e.q, e.P, frame_seq, points_used, contact_rows, int(verdict),
                   e.v, e.w)

    def to_object_estimate(self):
        """The :class:`pbvic.types.ObjectEstimate` the controller consumes."""
        return ObjectEstimate(self.t_ns, self.seq, self.status, self.p, self.q, self.P, self.v, self.w)

    @classmethod
    def _props(cls) -> dict:
        return {"status": {"type": "string", "enum": [s.name for s in Status]},
                "p": _arr(3, "object origin in the base frame [m]"),
                "q": _arr(4, "object orientation in the base frame [w, x, y, z]"),
                "P": {"type": "array", "minItems": 6, "maxItems": 6, "items": _arr(6, ""),
                      "description": "6×6 covariance of [δp; δθ] (m², rad²)"},
                "frame_seq": {"type": "integer", "minimum": 0},
                "points_used": {"type": "integer", "minimum": 0},
                "contact_rows": {"type": "integer", "minimum": 0},
                "verdict": {"type": "integer", "minimum": 0, "maximum": 2,
                            "description": "estimator health: 0 OK, 1 DEGRADED, 2 FAILED"},
                "v": _arr(3, "object origin's velocity in the base frame [m/s]"),
                "w": _arr(3, "object's angular velocity in the base frame [rad/s]")}

    def to_dict(self) -> dict:
        return {"seq": int(self.seq), "t_ns": int(self.t_ns), "status": Status(self.status).name,
                "p": np.asarray(self.p, float).tolist(), "q": np.asarray(self.q, float).tolist(),
                "P": np.asarray(self.P, float).tolist(), "frame_seq": int(self.frame_seq),
                "points_used": int(self.points_used), "contact_rows": int(self.contact_rows),
                "verdict": int(self.verdict), "v": np.asarray(self.v, float).tolist(),
                "w": np.asarray(self.w, float).tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> "Estimate":
        return cls(d["t_ns"], d["seq"], Status[d["status"]], np.asarray(d["p"], float), np.asarray(d["q"], float),
                   np.asarray(d["P"], float), d["frame_seq"], d["points_used"], d["contact_rows"], d.get("verdict", 0),
                   np.asarray(d.get("v", (0.0, 0.0, 0.0)), float), np.asarray(d.get("w", (0.0, 0.0, 0.0)), float))


_STATUS = struct.Struct("<BBBBBBH15d")
assert _STATUS.size == 128
_F_CONTACT, _F_HELD, _F_FAULT = 1, 2, 4
_VEC_FIELDS = ("p_d", "p_r", "h_e", "m_e")
_AGE_FIELDS = ("age_arm_ms", "age_ft_ms", "age_estimate_ms")


def _age(x, name: str) -> float:
    v = -1.0 if x is None else _finite(x, name)
    if v < 0.0 and v != -1.0:
        raise Reject("range", name, f"expected an age >= 0 [ms] or -1 (nothing received), got {v}")
    return v


@dataclass(frozen=True, slots=True, eq=False)
class ControlStatus(_Message):
    """Control telemetry: lifecycle, planner phase, hold, contact, desired and compliant positions, wrench,
    stream ages, the task's state (version 2 carries it where version 1 had a reserved word)."""

    TYPE: ClassVar[int] = 4
    VERSION: ClassVar[int] = 2
    _T_DOC: ClassVar[str] = "time of the control tick [ns, monotonic]"
    t_ns: int
    seq: int
    lifecycle: str  # LIFECYCLES
    phase: str  # PHASES
    in_contact: bool
    hold_reason: str  # HOLD_REASONS; "" = not held
    fault: bool
    p_d: np.ndarray  # desired tip position, base frame [m]
    p_r: np.ndarray  # compliant-frame (reference) position [m]
    h_e: np.ndarray  # force of the environment on the robot [N]
    m_e: np.ndarray  # moment [N·m]
    age_arm_ms: float = -1.0  # age of the newest sample of each stream [ms]; None or -1: nothing received
    age_ft_ms: float = -1.0
    age_estimate_ms: float = -1.0
    task: str = "idle"  # TASK_STATES

    @property
    def held(self) -> bool:
        return self.hold_reason != ""

    def _validated(self) -> "ControlStatus":
        _code(self.lifecycle, LIFECYCLES, "lifecycle")
        _code(self.phase, PHASES, "phase")
        _code(self.hold_reason, HOLD_REASONS, "hold_reason")
        _code(self.task, TASK_STATES, "task")
        vecs = [_ro(_vec(getattr(self, k), 3, k)) for k in _VEC_FIELDS]
        ages = [_age(getattr(self, k), k) for k in _AGE_FIELDS]
        return ControlStatus(_stamp(self.t_ns), _int(self.seq, 0, _U64_MAX, "seq"), self.lifecycle, self.phase,
                             bool(self.in_contact), self.hold_reason, bool(self.fault), *vecs, *ages, self.task)

    def _body(self) -> bytes:
        flags = (_F_CONTACT if self.in_contact else 0) | (_F_HELD if self.held else 0) | (_F_FAULT if self.fault else 0)
        return _STATUS.pack(LIFECYCLES.index(self.lifecycle), PHASES.index(self.phase),
                            HOLD_REASONS.index(self.hold_reason), flags, TASK_STATES.index(self.task), 0, 0,
                            *self.p_d.tolist(), *self.p_r.tolist(), *self.h_e.tolist(), *self.m_e.tolist(),
                            self.age_arm_ms, self.age_ft_ms, self.age_estimate_ms)

    @classmethod
    def _parse(cls, buf: bytes, seq: int, t_ns: int) -> "ControlStatus":
        if len(buf) != HEADER_SIZE + _STATUS.size:
            raise Reject("size", "body", "not the ControlStatus size")
        life, phase, hold, flags, task, r0, r1, *f = _STATUS.unpack_from(buf, HEADER_SIZE)
        _reserved(flags & ~7, r0, r1)
        if life >= len(LIFECYCLES) or phase >= len(PHASES) or hold >= len(HOLD_REASONS) or task >= len(TASK_STATES):
            raise Reject("code", "codes", "unknown lifecycle, phase, hold-reason or task code")
        if bool(flags & _F_HELD) != (hold != 0):
            raise Reject("code", "hold_reason", "held flag inconsistent with the hold reason")
        v = _f64(buf, HEADER_SIZE + 8, 15)
        return cls(t_ns, seq, LIFECYCLES[life], PHASES[phase], bool(flags & _F_CONTACT), HOLD_REASONS[hold],
                   bool(flags & _F_FAULT), v[0:3], v[3:6], v[6:9], v[9:12], *f[12:15], TASK_STATES[task])

    @classmethod
    def _props(cls) -> dict:
        props = {"lifecycle": {"type": "string", "enum": list(LIFECYCLES)},
                 "phase": {"type": "string", "enum": list(PHASES)},
                 "in_contact": {"type": "boolean"}, "held": {"type": "boolean"},
                 "hold_reason": {"type": "string", "enum": list(HOLD_REASONS)}, "fault": {"type": "boolean"},
                 "task": {"type": "string", "enum": list(TASK_STATES)},
                 "p_d": _arr(3, "desired tip position, base frame [m]"),
                 "p_r": _arr(3, "compliant-frame position, base frame [m]"),
                 "h_e": _arr(3, "force of the environment on the robot [N]"),
                 "m_e": _arr(3, "moment of the environment on the robot [N·m]")}
        props.update(_num_props(_AGE_FIELDS, "age of the stream's newest sample [ms]; -1: nothing received"))
        return props

    def to_dict(self) -> dict:
        d = {"seq": int(self.seq), "t_ns": int(self.t_ns), "lifecycle": self.lifecycle, "phase": self.phase,
             "in_contact": bool(self.in_contact), "held": self.held, "hold_reason": self.hold_reason,
             "fault": bool(self.fault), "task": self.task}
        d.update({k: np.asarray(getattr(self, k), float).tolist() for k in _VEC_FIELDS})
        d.update({k: float(getattr(self, k)) for k in _AGE_FIELDS})
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "ControlStatus":
        return cls(d["t_ns"], d["seq"], d["lifecycle"], d["phase"], d["in_contact"], d["hold_reason"], d["fault"],
                   *(np.asarray(d[k], float) for k in _VEC_FIELDS), *(d[k] for k in _AGE_FIELDS), d.get("task", "idle"))


_TIMING = struct.Struct("<16sQQQ7d")
assert _TIMING.size == 96
_TASK_CHARS = frozenset(b"abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_.-")
_LAT_FIELDS = ("lateness_p50_us", "lateness_p99_us", "lateness_p999_us", "lateness_max_us")
_TIMING_FLOATS = _LAT_FIELDS + ("late_pct", "compute_p50_us", "compute_p99_us")


def _task_name(name) -> str:
    raw = name.encode("ascii", "replace") if isinstance(name, str) else b""
    if not 1 <= len(raw) <= 16 or not set(raw) <= _TASK_CHARS:
        raise Reject("range", "task", f"expected 1..16 characters of [A-Za-z0-9_.-], got {name!r}")
    return raw.decode("ascii")


@dataclass(frozen=True, slots=True, eq=False)
class Timing(_Message):
    """Loop statistics of one periodic task (lateness and compute time in µs)."""

    TYPE: ClassVar[int] = 5
    _T_DOC: ClassVar[str] = "when the statistics were taken [ns, monotonic]"
    t_ns: int
    seq: int
    task: str
    cycles: int
    missed: int
    skipped: int
    lateness_p50_us: float
    lateness_p99_us: float
    lateness_p999_us: float
    lateness_max_us: float
    late_pct: float  # share of cycles more than one period late [%]
    compute_p50_us: float
    compute_p99_us: float

    def _validated(self) -> "Timing":
        f = [_finite(getattr(self, k), k) for k in _TIMING_FLOATS]
        if not f[0] <= f[1] <= f[2] <= f[3]:
            raise Reject("range", "lateness", f"expected p50 <= p99 <= p999 <= max, got {f[:4]}")
        if not 0.0 <= f[4] <= 100.0:
            raise Reject("range", "late_pct", f"expected 0..100, got {f[4]}")
        if not 0.0 <= f[5] <= f[6]:
            raise Reject("range", "compute", f"expected 0 <= p50 <= p99, got {f[5:]}")
        counts = [_int(getattr(self, k), 0, _U64_MAX, k) for k in ("cycles", "missed", "skipped")]
        return Timing(_stamp(self.t_ns), _int(self.seq, 0, _U64_MAX, "seq"), _task_name(self.task), *counts, *f)

    def _body(self) -> bytes:
        return _TIMING.pack(self.task.encode("ascii"), self.cycles, self.missed, self.skipped,
                            *(getattr(self, k) for k in _TIMING_FLOATS))

    @classmethod
    def _parse(cls, buf: bytes, seq: int, t_ns: int) -> "Timing":
        if len(buf) != HEADER_SIZE + _TIMING.size:
            raise Reject("size", "body", "not the Timing size")
        raw, cycles, missed, skipped, *f = _TIMING.unpack_from(buf, HEADER_SIZE)
        name = raw.rstrip(b"\0")
        if b"\0" in name or not name or not set(name) <= _TASK_CHARS:
            raise Reject("range", "task", "not a NUL-padded task name")
        return cls(t_ns, seq, name.decode("ascii"), cycles, missed, skipped, *f)

    @classmethod
    def _props(cls) -> dict:
        props = {"task": {"type": "string", "maxLength": 16},
                 "cycles": {"type": "integer", "minimum": 0}, "missed": {"type": "integer", "minimum": 0},
                 "skipped": {"type": "integer", "minimum": 0}}
        props.update(_num_props(_LAT_FIELDS, "start of the cycle after its deadline [µs]"))
        props["late_pct"] = {"type": "number", "description": "cycles more than one period late [%]"}
        props.update(_num_props(("compute_p50_us", "compute_p99_us"), "compute time of a cycle [µs]"))
        return props

    def to_dict(self) -> dict:
        d = {"seq": int(self.seq), "t_ns": int(self.t_ns), "task": self.task, "cycles": int(self.cycles),
             "missed": int(self.missed), "skipped": int(self.skipped)}
        d.update({k: float(getattr(self, k)) for k in _TIMING_FLOATS})
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Timing":
        return cls(d["t_ns"], d["seq"], d["task"], d["cycles"], d["missed"], d["skipped"],
                   *(d[k] for k in _TIMING_FLOATS))


_WRENCH = struct.Struct("<B7x6d")
assert _WRENCH.size == 56


@dataclass(frozen=True, slots=True, eq=False)
class WrenchSample(_Message):
    """Raw F/T sample in the sensor frame as the driver gave it (bias not removed, tool weight included)."""

    TYPE: ClassVar[int] = 6
    _T_DOC: ClassVar[str] = "time of the F/T sample [ns, monotonic]"
    t_ns: int
    seq: int  # the sensor's own sample counter
    status: Status
    force: np.ndarray  # (3,) [N]
    torque: np.ndarray  # (3,) [N·m]

    def _validated(self) -> "WrenchSample":
        return WrenchSample(_stamp(self.t_ns), _int(self.seq, 0, _U64_MAX, "seq"), _status(self.status),
                            _ro(_vec(self.force, 3, "force")), _ro(_vec(self.torque, 3, "torque")))

    def _body(self) -> bytes:
        return _WRENCH.pack(int(self.status), *self.force.tolist(), *self.torque.tolist())

    @classmethod
    def _parse(cls, buf: bytes, seq: int, t_ns: int) -> "WrenchSample":
        if len(buf) != HEADER_SIZE + _WRENCH.size:
            raise Reject("size", "body", "not the WrenchSample size")
        status = buf[HEADER_SIZE]
        _reserved(*buf[HEADER_SIZE + 1: HEADER_SIZE + 8])
        f = _f64(buf, HEADER_SIZE + 8, 6)
        return cls(t_ns, seq, _status(status), f[0:3], f[3:6])

    @classmethod
    def from_sample(cls, s) -> "WrenchSample":
        """From a :class:`pbvic.types.WrenchSample` (a driver's reading)."""
        return cls(s.t_ns, s.seq, s.status, s.force, s.torque)

    def to_sample(self):
        from pbvic.types import WrenchSample as Sample

        return Sample(self.t_ns, self.seq, self.status, self.force, self.torque)

    @classmethod
    def _props(cls) -> dict:
        return {"status": {"type": "string", "enum": [s.name for s in Status]},
                "force": _arr(3, "force in the sensor frame, as measured (not tared) [N]"),
                "torque": _arr(3, "torque in the sensor frame, as measured (not tared) [N·m]")}

    def to_dict(self) -> dict:
        return {"seq": int(self.seq), "t_ns": int(self.t_ns), "status": Status(self.status).name,
                "force": np.asarray(self.force, float).tolist(), "torque": np.asarray(self.torque, float).tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> "WrenchSample":
        return cls(d["t_ns"], d["seq"], Status[d["status"]], np.asarray(d["force"], float),
                   np.asarray(d["torque"], float))


_CMD_HEAD = struct.Struct("<BB6x")


@dataclass(frozen=True, slots=True, eq=False)
class JointCommand(_Message):
    """Joint position set-point sent to the arm (and the feed-forward velocity, if the arm takes one)."""

    TYPE: ClassVar[int] = 7
    _T_DOC: ClassVar[str] = "when the command was computed [ns, monotonic]"
    t_ns: int
    seq: int
    q: np.ndarray  # (n,) [rad]
    dq: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (n,) [rad/s]; empty: none sent

    def _validated(self) -> "JointCommand":
        q, dq = _joint_vectors(self.q, self.dq)
        return JointCommand(_stamp(self.t_ns), _int(self.seq, 0, _U64_MAX, "seq"), q, dq)

    def _body(self) -> bytes:
        n = self.q.shape[0]
        dq = self.dq if self.dq.size else np.zeros(n)
        return (_CMD_HEAD.pack(n, 1 if self.dq.size else 0) + self.q.astype("<f8").tobytes()
                + dq.astype("<f8").tobytes())

    @classmethod
    def _parse(cls, buf: bytes, seq: int, t_ns: int) -> "JointCommand":
        if len(buf) < HEADER_SIZE + _CMD_HEAD.size:
            raise Reject("size", "body", "shorter than the JointCommand head")
        n, flags = _CMD_HEAD.unpack_from(buf, HEADER_SIZE)
        if not 1 <= n <= MAX_JOINTS:
            raise Reject("count", "n_joints", f"{n}")
        if len(buf) != HEADER_SIZE + _CMD_HEAD.size + 16 * n:
            raise Reject("size", "body", "length does not match n_joints")
        _reserved(flags & ~1, *buf[HEADER_SIZE + 2: HEADER_SIZE + 8])
        off = HEADER_SIZE + _CMD_HEAD.size
        dq = _f64(buf, off + 8 * n, n)
        if not flags & 1:
            if dq.any():
                raise Reject("reserved", "dq", "dq marked not sent but not zero")
            dq = np.zeros(0)
        return cls(t_ns, seq, _f64(buf, off, n), dq)

    @classmethod
    def from_command(cls, cmd, seq: int) -> "JointCommand":
        """From a :class:`pbvic.types.JointCommand` (which has no counter: the publisher numbers them)."""
        return cls(cmd.t_ns, seq, cmd.q, cmd.dq)

    def to_command(self):
        from pbvic.types import JointCommand as Command

        return Command(self.t_ns, self.q, self.dq)

    @classmethod
    def _props(cls) -> dict:
        return {"q": {"type": "array", "items": {"type": "number"}, "description": "joint set-point [rad]"},
                "dq": {"type": "array", "items": {"type": "number"},
                       "description": "feed-forward joint velocity [rad/s]; empty: none sent"}}

    def to_dict(self) -> dict:
        return {"seq": int(self.seq), "t_ns": int(self.t_ns), "q": np.asarray(self.q, float).tolist(),
                "dq": np.asarray(self.dq, float).tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> "JointCommand":
        return cls(d["t_ns"], d["seq"], np.asarray(d["q"], float), np.asarray(d["dq"], float))


_FEAT_HEAD = struct.Struct("<BB6x")
#: the one NaN a Features message carries for "not seen" (the default quiet NaN, sign bit clear); any
#: other NaN pattern is rejected, so that an accepted message is canonical and its JSON form exact
NOT_SEEN = struct.unpack("<d", struct.pack("<Q", 0x7FF8000000000000))[0]
_NOT_SEEN_BITS = 0x7FF8000000000000


@dataclass(frozen=True, slots=True, eq=False)
class Features(_Message):
    """Landmark points of one camera frame (a smart camera, or the feature-level simulated camera).

    ``points`` is ``n × 2`` pixel coordinates (OpenCV convention), one row per landmark of the object's
    model in its order; a landmark not seen is a row of two NaN. NaN is allowed there and only there: a row
    with one NaN, an infinity, or a NaN anywhere else is rejected ("nonfinite"). On the wire a not-seen row
    is the canonical quiet NaN (:data:`NOT_SEEN`; the encoder writes it for any NaN row); in JSON it is
    ``null``."""

    TYPE: ClassVar[int] = 8
    _T_DOC: ClassVar[str] = "exposure time of the frame [ns, monotonic]"
    t_ns: int
    seq: int  # the camera frame's sequence number
    status: Status
    points: np.ndarray  # (n, 2) [px], NaN rows: not seen

    @property
    def seen(self) -> np.ndarray:
        """(n,) bool: which landmarks were seen."""
        return ~np.isnan(np.asarray(self.points)[:, 0])

    def _validated(self) -> "Features":
        try:
            pts = np.array(self.points, dtype=np.float64)  # a copy: not-seen rows are normalised below
        except (TypeError, ValueError):
            raise Reject("size", "points", f"expected an n×2 array, got {self.points!r}") from None
        if pts.ndim != 2 or pts.shape[1] != 2:
            raise Reject("size", "points", f"expected shape (n, 2), got {pts.shape}")
        n = pts.shape[0]
        if not 1 <= n <= MAX_POINTS:
            raise Reject("count", "points", f"expected 1..{MAX_POINTS} points, got {n}")
        nan = np.isnan(pts)
        if (nan[:, 0] != nan[:, 1]).any() or np.isinf(pts).any():
            raise Reject("nonfinite", "points", "a row is two finite numbers, or two NaN (not seen)")
        pts[nan[:, 0]] = NOT_SEEN
        return Features(_stamp(self.t_ns), _int(self.seq, 0, _U64_MAX, "seq"), _status(self.status), _ro(pts))

    def _body(self) -> bytes:
        return _FEAT_HEAD.pack(int(self.status), self.points.shape[0]) + self.points.astype("<f8").tobytes()

    @classmethod
    def _parse(cls, buf: bytes, seq: int, t_ns: int) -> "Features":
        if len(buf) < HEADER_SIZE + _FEAT_HEAD.size:
            raise Reject("size", "body", "shorter than the Features head")
        status, n = _FEAT_HEAD.unpack_from(buf, HEADER_SIZE)
        if not 1 <= n <= MAX_POINTS:
            raise Reject("count", "n_points", f"{n}")
        if len(buf) != HEADER_SIZE + _FEAT_HEAD.size + 16 * n:
            raise Reject("size", "body", "length does not match n_points")
        _reserved(*buf[HEADER_SIZE + 2: HEADER_SIZE + 8])
        off = HEADER_SIZE + _FEAT_HEAD.size
        bits = np.frombuffer(buf, dtype="<u8", count=2 * n, offset=off)
        pts = _f64(buf, off, 2 * n)
        nan = np.isnan(pts)
        if (nan & (bits != _NOT_SEEN_BITS)).any():
            raise Reject("nonfinite", "points", "a NaN that is not the canonical not-seen NaN")
        return cls(t_ns, seq, _status(status), pts.reshape(n, 2))

    @classmethod
    def from_frame(cls, frame) -> "Features":
        """From a feature-level :class:`pbvic.types.CameraFrame` (``points`` set; its seq and exposure)."""
        return cls(frame.t_ns, frame.seq, frame.status, frame.points)

    def to_frame(self):
        """The :class:`pbvic.types.CameraFrame` (no image) the estimator consumes."""
        from pbvic.types import CameraFrame

        return CameraFrame(self.t_ns, self.seq, self.status, None, self.points)

    @classmethod
    def _props(cls) -> dict:
        point = {"oneOf": [_arr(2, "pixel coordinates (u, v) [px]"), {"type": "null"}]}
        return {"status": {"type": "string", "enum": [s.name for s in Status]},
                "points": {"type": "array", "items": point, "minItems": 1, "maxItems": MAX_POINTS,
                           "description": "one landmark per row in the model's order [px]; null: not seen"}}

    def to_dict(self) -> dict:
        return {"seq": int(self.seq), "t_ns": int(self.t_ns), "status": Status(self.status).name,
                "points": [None if math.isnan(u) else [u, v] for u, v in np.asarray(self.points, float).tolist()]}

    @classmethod
    def from_dict(cls, d: dict) -> "Features":
        pts = np.array([[NOT_SEEN, NOT_SEEN] if p is None else p for p in d["points"]], float).reshape(-1, 2)
        return cls(d["t_ns"], d["seq"], Status[d["status"]], pts)


_TRUTH = struct.Struct("<10d")
assert _TRUTH.size == 80


@dataclass(frozen=True, slots=True, eq=False)
class SimTruth(_Message):
    """Ground truth of a simulation: the contact force on the tool's tip and the object's true pose."""

    TYPE: ClassVar[int] = 9
    _T_DOC: ClassVar[str] = "simulated time of the truth sample [ns, the simulation's monotonic clock]"
    t_ns: int
    seq: int
    f_contact: np.ndarray  # (3,) force of the environment on the tip, base frame [N]
    p_obj: np.ndarray  # (3,) object origin, base frame [m]
    q_obj: np.ndarray  # (4,) object orientation [w, x, y, z], unit

    def _validated(self) -> "SimTruth":
        q = _vec(self.q_obj, 4, "q_obj")
        norm = math.sqrt(sum(x * x for x in q.tolist()))
        if abs(norm - 1.0) > QUAT_TOL:
            raise Reject("quaternion", "q_obj", f"expected a unit quaternion, |q| = {norm!r}")
        return SimTruth(_stamp(self.t_ns), _int(self.seq, 0, _U64_MAX, "seq"),
                        _ro(_vec(self.f_contact, 3, "f_contact")), _ro(_vec(self.p_obj, 3, "p_obj")), _ro(q))

    def _body(self) -> bytes:
        return _TRUTH.pack(*self.f_contact.tolist(), *self.p_obj.tolist(), *self.q_obj.tolist())

    @classmethod
    def _parse(cls, buf: bytes, seq: int, t_ns: int) -> "SimTruth":
        if len(buf) != HEADER_SIZE + _TRUTH.size:
            raise Reject("size", "body", "not the SimTruth size")
        f = _f64(buf, HEADER_SIZE, 10)
        return cls(t_ns, seq, f[0:3], f[3:6], f[6:10])

    @classmethod
    def _props(cls) -> dict:
        return {"f_contact": _arr(3, "force of the environment on the tip, base frame [N]"),
                "p_obj": _arr(3, "true object origin, base frame [m]"),
                "q_obj": _arr(4, "true object orientation, base frame [w, x, y, z]")}

    def to_dict(self) -> dict:
        return {"seq": int(self.seq), "t_ns": int(self.t_ns), "f_contact": np.asarray(self.f_contact, float).tolist(),
                "p_obj": np.asarray(self.p_obj, float).tolist(), "q_obj": np.asarray(self.q_obj, float).tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> "SimTruth":
        return cls(d["t_ns"], d["seq"], *(np.asarray(d[k], float) for k in ("f_contact", "p_obj", "q_obj")))


MESSAGE_TYPES: dict[int, type] = {c.TYPE: c for c in (ArmState, ControlRows, Estimate, ControlStatus, Timing,
                                                      WrenchSample, JointCommand, Features, SimTruth)}


def decode_any(data, stats: DecodeStats | None = None) -> Decoded:
    """Decode a message of any known type (dispatch on the header's type). Never raises."""
    d = _decode(data, None)
    return stats.record(d) if stats is not None else d


def to_dict(value) -> dict:
    """JSON-able dict of a decoded message (see each type's ``json_schema``)."""
    return value.to_dict()


def json_schema(message_type) -> dict:
    """JSON schema (draft 2020-12 subset Foxglove reads) of a message class or its type code."""
    cls = MESSAGE_TYPES[message_type] if isinstance(message_type, int) else message_type
    return cls.json_schema()


class RowBatch:
    """Allocation-free builder of :class:`ControlRows` messages for the 1 kHz control loop.

    ``append(t_ns, p_tip, h_e, in_contact)`` packs one row into a preallocated buffer (~1 µs) and never
    raises: a row that cannot be carried (non-finite or malformed values, time not after the previous row,
    batch full) is dropped, counted in ``rejected`` or ``overflow``, and ``False`` returned. ``take(t_ns)``
    returns the encoded batch (or ``None`` if empty), numbered by ``seq`` (0, 1, 2, ...), and starts a new one.
    """

    def __init__(self, capacity: int = MAX_ROWS):
        if not 1 <= capacity <= MAX_ROWS:
            raise ValueError(f"RowBatch capacity: expected 1..{MAX_ROWS}, got {capacity}")
        self.capacity = capacity
        self._buf = bytearray(HEADER_SIZE + _ROWS_HEAD.size + ROW_SIZE * capacity)
        self._n = 0
        self._last_t = -1
        self.seq = 0
        self.rejected = 0
        self.overflow = 0

    def __len__(self) -> int:
        return self._n

    def append(self, t_ns: int, p_tip, h_e, in_contact: bool) -> bool:
        n = self._n
        if n >= self.capacity:
            self.overflow += 1
            return False
        try:
            # a 1-D array as floats: unpacking and packing Python floats is ~3× cheaper than numpy scalars
            if type(p_tip) is np.ndarray and p_tip.ndim == 1:
                p_tip = p_tip.tolist()
            if type(h_e) is np.ndarray and h_e.ndim == 1:
                h_e = h_e.tolist()
            p0, p1, p2 = p_tip
            h0, h1, h2 = h_e
            fin = math.isfinite
            if not (t_ns > self._last_t and t_ns <= _I64_MAX and fin(p0) and fin(p1) and fin(p2)
                    and fin(h0) and fin(h1) and fin(h2)):
                self.rejected += 1
                return False
            _ROW.pack_into(self._buf, HEADER_SIZE + _ROWS_HEAD.size + ROW_SIZE * n,
                           t_ns, p0, p1, p2, h0, h1, h2, 1 if in_contact else 0)
        except (TypeError, ValueError, struct.error):
            self.rejected += 1
            return False
        self._last_t = t_ns
        self._n = n + 1
        return True

    def take(self, t_ns: int) -> bytes | None:
        """The encoded batch stamped ``t_ns`` (send time, >= 0), or ``None`` if no row is pending."""
        n = self._n
        if n == 0:
            return None
        HEADER.pack_into(self._buf, 0, MAGIC, ControlRows.VERSION, ControlRows.TYPE, self.seq, max(0, int(t_ns)))
        _ROWS_HEAD.pack_into(self._buf, HEADER_SIZE, n, 0, 0)
        self.seq += 1
        self._n = 0
        return bytes(memoryview(self._buf)[: HEADER_SIZE + _ROWS_HEAD.size + ROW_SIZE * n])
