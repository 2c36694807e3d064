"""The runtime bus messages: exact round trips, strict decoders that reject with a reason and never raise
(hypothesis fuzzing of random and mutated bytes), the 1 kHz row builder, JSON dicts and schemas."""

from __future__ import annotations

import dataclasses
import json
import math
import struct

import jsonschema
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pbvic.control.controller import HOLD_REASONS as CONTROLLER_HOLD_REASONS
from pbvic.control.planner import PHASES as PLANNER_PHASES
from pbvic.wire import messages as m
from pbvic.estimation.history import ControlHistory
from pbvic.types import ObjectEstimate
from pbvic.types import Status

FUZZ = settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])

finite = st.floats(allow_nan=False, allow_infinity=False, width=64, min_value=-1e12, max_value=1e12)
stamps = st.integers(0, 2**63 - 1)
seqs = st.integers(0, 2**64 - 1)
statuses = st.sampled_from(list(Status))


def vec(n):
    return st.lists(finite, min_size=n, max_size=n).map(np.array)


@st.composite
def quaternions(draw):
    v = np.array(draw(st.lists(st.floats(-1, 1), min_size=4, max_size=4)))
    nv = np.linalg.norm(v)
    return np.array([1.0, 0, 0, 0]) if nv < 1e-3 else v / nv


@st.composite
def covariances(draw):
    a = np.array(draw(st.lists(st.floats(-1, 1), min_size=36, max_size=36))).reshape(6, 6)
    return a @ a.T * draw(st.floats(1e-12, 1e3))  # symmetric PSD, exactly symmetric


@st.composite
def arm_states(draw):
    n = draw(st.integers(1, m.MAX_JOINTS))
    dq = draw(vec(n)) if draw(st.booleans()) else np.zeros(0)
    return m.ArmState(draw(stamps), draw(seqs), draw(statuses), draw(vec(n)), dq)


@st.composite
def control_rows(draw):
    n = draw(st.integers(1, m.MAX_ROWS))
    t0 = draw(st.integers(0, 2**62))
    steps = np.array(draw(st.lists(st.integers(1, 10**7), min_size=n, max_size=n)), dtype=np.int64)
    t = t0 + np.cumsum(steps) - steps[0]
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    return m.ControlRows(draw(stamps), draw(seqs), t, rng.normal(size=(n, 3)), rng.normal(scale=50, size=(n, 3)),
                         rng.random(n) < 0.5)


@st.composite
def estimates(draw):
    return m.Estimate(draw(stamps), draw(seqs), draw(statuses), draw(vec(3)), draw(quaternions()),
                      draw(covariances()), draw(seqs), draw(st.integers(0, 255)), draw(st.integers(0, 65535)),
                      draw(st.integers(0, 2)), draw(vec(3)), draw(vec(3)))


ages = st.one_of(st.just(-1.0), st.floats(0, 1e9))


@st.composite
def control_statuses(draw):
    return m.ControlStatus(draw(stamps), draw(seqs), draw(st.sampled_from(m.LIFECYCLES)),
                           draw(st.sampled_from(m.PHASES)), draw(st.booleans()), draw(st.sampled_from(m.HOLD_REASONS)),
                           draw(st.booleans()), draw(vec(3)), draw(vec(3)), draw(vec(3)), draw(vec(3)),
                           draw(ages), draw(ages), draw(ages), draw(st.sampled_from(m.TASK_STATES)))


@st.composite
def timings(draw):
    lat = sorted(draw(st.lists(st.floats(-1e3, 1e7), min_size=4, max_size=4)))
    comp = sorted(draw(st.lists(st.floats(0, 1e6), min_size=2, max_size=2)))
    name = draw(st.text("abcXYZ019_.-", min_size=1, max_size=16))
    return m.Timing(draw(stamps), draw(seqs), name, draw(seqs), draw(seqs), draw(seqs), *lat,
                    draw(st.floats(0, 100)), *comp)


@st.composite
def wrench_samples(draw):
    return m.WrenchSample(draw(stamps), draw(seqs), draw(statuses), draw(vec(3)), draw(vec(3)))


@st.composite
def joint_commands(draw):
    n = draw(st.integers(1, m.MAX_JOINTS))
    dq = draw(vec(n)) if draw(st.booleans()) else np.zeros(0)
    return m.JointCommand(draw(stamps), draw(seqs), draw(vec(n)), dq)


@st.composite
def features(draw):
    n = draw(st.integers(1, m.MAX_POINTS))
    pts = np.array(draw(st.lists(st.lists(finite, min_size=2, max_size=2), min_size=n, max_size=n)))
    unseen = np.array(draw(st.lists(st.booleans(), min_size=n, max_size=n)))
    pts[unseen] = draw(st.sampled_from([np.nan, -np.nan, float("nan")]))  # any NaN row: encoded canonical
    return m.Features(draw(stamps), draw(seqs), draw(statuses), pts)


@st.composite
def sim_truths(draw):
    return m.SimTruth(draw(stamps), draw(seqs), draw(vec(3)), draw(vec(3)), draw(quaternions()))


any_message = st.one_of(arm_states(), control_rows(), estimates(), control_statuses(), timings(), wrench_samples(),
                        joint_commands(), features(), sim_truths())


def same(a, b) -> bool:
    """Field-by-field equality, floats bit-exact (arrays compared as float64/int arrays)."""
    if type(a) is not type(b):
        return False
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            x, y = np.asarray(x), np.asarray(y)
            if x.shape != y.shape or x.tobytes() != y.astype(x.dtype).tobytes():
                return False
        elif isinstance(x, float) or isinstance(y, float):
            if struct.pack("<d", x) != struct.pack("<d", y):
                return False
        elif x != y:
            return False
    return True


def rejected(d, stats=None):
    assert isinstance(d, m.Decoded)
    assert not d.ok and d.value is None
    assert d.reason in m.REASONS and d.reason != "internal", d.reason
    return d.reason


# --- round trips ----------------------------------------------------------------------------------------------
@FUZZ
@given(any_message)
def test_roundtrip_exact_and_canonical(msg):
    data = msg.encode()
    stats = m.DecodeStats()
    d = type(msg).decode(data, stats)
    assert d.ok and d.reason is None, d.reason
    assert stats.accepted == 1 and stats.total_rejected == 0
    assert same(d.value, msg._validated())
    assert d.value.encode() == data  # every accepted message is canonical
    assert m.decode_any(data).ok and m.decode_any(bytearray(data)).ok and m.decode_any(memoryview(data)).ok
    h = m.peek_header(data)
    assert (h.type, h.seq, h.t_ns, h.version) == (type(msg).TYPE, msg.seq, msg.t_ns, type(msg).VERSION)
    # JSON: valid against the type's schema, and back to the same bytes (float repr round-trips exactly)
    doc = json.loads(json.dumps(m.to_dict(d.value)))
    jsonschema.validate(doc, m.json_schema(type(msg)))
    assert type(msg).from_dict(doc).encode() == data


def test_sizes_and_layout():
    est = m.Estimate(1, 2, Status.OK, [0, 0, 0], [1, 0, 0, 0], np.eye(6))
    assert len(est.encode()) == 432
    st_ = m.ControlStatus(1, 2, "running", "hold", True, "", False, *([np.zeros(3)] * 4))
    assert len(st_.encode()) == 152
    assert len(m.Timing(1, 2, "control", 1, 0, 0, 0, 0, 0, 0, 0, 0, 0).encode()) == 120
    assert len(m.ArmState(1, 2, Status.OK, np.zeros(6), np.zeros(6)).encode()) == 32 + 16 * 6
    assert len(m.WrenchSample(1, 2, Status.OK, np.zeros(3), np.zeros(3)).encode()) == 80
    assert len(m.JointCommand(1, 2, np.zeros(6)).encode()) == 32 + 16 * 6
    assert len(m.Features(1, 2, Status.OK, np.zeros((8, 2))).encode()) == 32 + 16 * 8
    assert len(m.SimTruth(1, 2, np.zeros(3), np.zeros(3), [1, 0, 0, 0]).encode()) == 104
    w = m.WrenchSample(5, 6, Status.ERROR, [1, 2, 3], [4, 5, 6]).encode()
    assert struct.unpack_from("<HHQq", w, 4) == (1, 6, 6, 5) and struct.unpack_from("<B7x6d", w, 24) == (3, 1, 2, 3, 4, 5, 6)
    t = m.SimTruth(5, 6, [1, 2, 3], [4, 5, 6], [0, 1, 0, 0]).encode()
    assert struct.unpack_from("<H", t, 6) == (9,) and struct.unpack_from("<10d", t, 24) == (1, 2, 3, 4, 5, 6, 0, 1, 0, 0)
    c = m.JointCommand(5, 6, [0.5, 1.5], [1.0, 2.0]).encode()
    assert struct.unpack_from("<H", c, 6) == (7,) and struct.unpack_from("<BB6x4d", c, 24) == (2, 1, 0.5, 1.5, 1.0, 2.0)
    b = m.Estimate(123, 7, Status.STALE, [1, 2, 3], [1, 0, 0, 0], np.eye(6), frame_seq=99, verdict=1,
                   v=[0.5, -0.25, 2.0], w=[0.125, 0.0, -1.0]).encode()
    assert b[:4] == b"PBVM" and struct.unpack_from("<HHQq", b, 4) == (3, 3, 7, 123)  # version 3: the velocity
    assert struct.unpack_from("<BBHIQ3d", b, 24) == (1, 0, 0, 1, 99, 1.0, 2.0, 3.0)
    assert struct.unpack_from("<6d", b, 384) == (0.5, -0.25, 2.0, 0.125, 0.0, -1.0)
    d = m.Estimate.decode(b).value
    assert d.v.tolist() == [0.5, -0.25, 2.0] and d.w.tolist() == [0.125, 0.0, -1.0]
    assert d.to_object_estimate().w.tolist() == [0.125, 0.0, -1.0]
    for old in (1, 2):  # an estimator of an older layout is refused
        v1 = bytearray(b)
        struct.pack_into("<H", v1, 4, old)
        assert m.Estimate.decode(bytes(v1)).reason == "version"


def test_schemas_are_valid_json_schema():
    for code, cls in m.MESSAGE_TYPES.items():
        s = m.json_schema(code)
        jsonschema.Draft202012Validator.check_schema(s)
        assert s["type"] == "object" and s["title"] == f"pbvic.{cls.__name__}" and s is not m.json_schema(cls)


def test_arm_state_without_velocities():
    d = m.ArmState.decode(m.ArmState(5, 0, Status.OK, [0.1, 0.2]).encode())
    assert d.ok and d.value.dq.shape == (0,) and d.value.q.tolist() == [0.1, 0.2]
    assert not d.value.q.flags.writeable


def test_features_not_seen_rows():
    pts = np.array([[10.0, 20.0], [np.nan, np.nan], [-np.nan, -np.nan], [0.0, -3.5]])
    data = m.Features(7, 41, Status.OK, pts).encode()
    bits = np.frombuffer(data, "<u8", offset=32).reshape(4, 2)
    assert (bits[1:3] == 0x7FF8000000000000).all()  # every not-seen row on the wire is the canonical NaN
    v = m.Features.decode(data).value
    assert v.seen.tolist() == [True, False, False, True] and v.points[0].tolist() == [10.0, 20.0]
    doc = v.to_dict()
    assert doc["points"] == [[10.0, 20.0], None, None, [0.0, -3.5]]
    assert m.Features.from_dict(json.loads(json.dumps(doc))).encode() == data
    frame = v.to_frame()
    assert frame.image is None and frame.seq == 41 and frame.t_ns == 7
    assert m.Features.from_frame(frame).encode() == data


def test_wrench_and_command_bridges():
    from pbvic.types import JointCommand as Cmd
    from pbvic.types import WrenchSample as Sample

    s = Sample(9, 4, Status.STALE, np.array([1.0, 2, 3]), np.array([0.1, 0.2, 0.3]))
    back = m.WrenchSample.decode(m.WrenchSample.from_sample(s).encode()).value.to_sample()
    assert isinstance(back, Sample) and (back.t_ns, back.seq, back.status) == (9, 4, Status.STALE)
    assert np.array_equal(back.force, s.force) and np.array_equal(back.torque, s.torque)
    c = Cmd(11, np.arange(6.0), np.ones(6))
    msg = m.JointCommand.decode(m.JointCommand.from_command(c, seq=3).encode()).value
    assert msg.seq == 3 and np.array_equal(msg.to_command().q, c.q) and np.array_equal(msg.to_command().dq, c.dq)
    assert m.JointCommand.decode(m.JointCommand(1, 0, [0.1]).encode()).value.dq.shape == (0,)


def test_estimate_object_estimate_bridge():
    P = np.diag([1e-6, 2e-6, 3e-6, 1e-4, 2e-4, 3e-4])
    e = ObjectEstimate(1_000, 5, Status.OK, np.array([0.1, 0.2, 0.3]), np.array([0.0, 1.0, 0.0, 0.0]), P)
    msg = m.Estimate.from_object_estimate(e, frame_seq=17, points_used=8, contact_rows=38)
    back = m.Estimate.decode(msg.encode()).value
    assert (back.frame_seq, back.points_used, back.contact_rows) == (17, 8, 38)
    oe = back.to_object_estimate()
    assert isinstance(oe, ObjectEstimate) and (oe.t_ns, oe.seq, oe.status) == (1_000, 5, Status.OK)
    assert np.array_equal(oe.p, e.p) and np.array_equal(oe.q, e.q) and np.array_equal(oe.P, P)


def test_code_tables_cover_the_controller():
    assert m.PHASES[0] == "init" and set(PLANNER_PHASES) <= set(m.PHASES)
    assert m.HOLD_REASONS[0] == "" and set(CONTROLLER_HOLD_REASONS) <= set(m.HOLD_REASONS)
    for table in (m.PHASES, m.HOLD_REASONS, m.LIFECYCLES):
        assert len(set(table)) == len(table) and len(table) < 256


# --- fuzzing: nothing raises, everything rejected is explained and counted ------------------------------------
@FUZZ
@given(st.binary(max_size=20000))
def test_random_bytes_never_raise(data):
    stats = m.DecodeStats()
    d = m.decode_any(data, stats)
    if d.ok:  # astronomically unlikely; if so it must be canonical
        assert d.value.encode() == data
    else:
        rejected(d)
        assert stats.rejected[d.reason] == 1
    for cls in m.MESSAGE_TYPES.values():
        d2 = cls.decode(data)
        assert d2.ok or rejected(d2)


@FUZZ
@given(st.binary(max_size=600), st.sampled_from(sorted(m.MESSAGE_TYPES)), st.integers(0, 3))
def test_random_body_behind_a_valid_header(body, mtype, version):
    data = m.HEADER.pack(m.MAGIC, version, mtype, 0, 0) + body
    d = m.decode_any(data)
    if d.ok:
        assert d.value.encode() == data
    else:
        rejected(d)
        cls = m.MESSAGE_TYPES.get(mtype)
        if cls is not None and version != cls.VERSION:
            assert d.reason == "version"


@FUZZ
@given(any_message, st.data())
def test_mutated_messages_never_raise(msg, data):
    raw = bytearray(msg.encode())
    kind = data.draw(st.sampled_from(["flip", "byte", "truncate", "extend", "splice"]))
    if kind == "flip":
        i = data.draw(st.integers(0, len(raw) - 1))
        raw[i] ^= 1 << data.draw(st.integers(0, 7))
    elif kind == "byte":
        for _ in range(data.draw(st.integers(1, 8))):
            raw[data.draw(st.integers(0, len(raw) - 1))] = data.draw(st.integers(0, 255))
    elif kind == "truncate":
        raw = raw[: data.draw(st.integers(0, len(raw) - 1))]
    elif kind == "extend":
        raw += data.draw(st.binary(min_size=1, max_size=64))
    else:
        i = data.draw(st.integers(0, len(raw)))
        raw[i:i] = data.draw(st.binary(min_size=1, max_size=16))
    stats = m.DecodeStats()
    d = type(msg).decode(bytes(raw), stats)
    if d.ok:  # e.g. a flipped mantissa bit: still a valid message, decoded exactly
        assert d.value.encode() == bytes(raw) and stats.accepted == 1
    else:
        rejected(d)
        assert stats.rejected == {d.reason: 1}
        if kind in ("truncate", "extend", "splice"):
            assert d.reason in ("short", "size", "count", "reserved", "code", "timestamp", "nonfinite",
                                "quaternion", "covariance", "range", "msgtype", "magic", "version")


# --- every rejection reason, by construction ------------------------------------------------------------------
def _est(**kw):
    base = dict(t_ns=10, seq=1, status=Status.OK, p=[0.1, 0.2, 0.3], q=[1.0, 0, 0, 0], P=np.eye(6) * 1e-4)
    base.update(kw)
    return m.Estimate(**base)


def _patch(data: bytes, offset: int, fmt: str, *values) -> bytes:
    b = bytearray(data)
    struct.pack_into(fmt, b, offset, *values)
    return bytes(b)


EST = _est().encode()
STATUS = m.ControlStatus(10, 1, "running", "approach", False, "", False, *([np.zeros(3)] * 4), 1.0, 1.0, 1.0).encode()
TIMING = m.Timing(10, 1, "control", 100, 1, 2, 1.0, 2.0, 3.0, 4.0, 0.5, 10.0, 20.0).encode()
ROWS = m.ControlRows(10, 1, np.array([1, 2, 3]), np.zeros((3, 3)), np.ones((3, 3)), np.array([0, 1, 1], bool)).encode()
ARM = m.ArmState(10, 1, Status.OK, np.zeros(6), np.zeros(6)).encode()
NAN, INF = float("nan"), float("inf")
WRENCH = m.WrenchSample(10, 1, Status.OK, [1.0, 2, 3], [0.1, 0.2, 0.3]).encode()
CMD = m.JointCommand(10, 1, np.zeros(6), np.ones(6)).encode()
FEAT = m.Features(10, 1, Status.OK, np.array([[1.0, 2.0], [NAN, NAN], [3.0, 4.0]])).encode()
TRUTH = m.SimTruth(10, 1, [0, 0, -30.0], [0.86, 0, 0.3], [1.0, 0, 0, 0]).encode()
OTHER_NAN = struct.unpack("<d", struct.pack("<Q", 0x7FF8000000000001))[0]

CASES = [
    ("type", "not bytes"),
    ("short", EST[:23]),
    ("magic", b"PBVF" + EST[4:]),
    ("version", _patch(EST, 4, "<H", 2)),  # the estimate is at version 3
    ("msgtype", _patch(EST, 6, "<H", 77)),
    ("timestamp", _patch(EST, 16, "<q", -1)),
    ("size", EST + b"\0"),
    ("size", EST[:-8]),
    ("size", ARM[:-8]),
    ("size", ROWS + b"\0" * 64),
    ("count", _patch(ARM, 25, "<B", 0)),
    ("count", _patch(ARM, 25, "<B", 13)),
    ("count", _patch(ROWS, 24, "<H", 0)),
    ("count", _patch(ROWS, 24, "<H", 257)),
    ("reserved", _patch(ARM, 26, "<B", 2)),
    ("reserved", _patch(m.ArmState(10, 1, Status.OK, np.zeros(6)).encode(), 32 + 48, "<d", 1.0)),  # dq not valid, not 0
    ("reserved", _patch(EST, 28, "<I", 0x100)),  # the verdict is the low byte; the rest is reserved
    ("nonfinite", _patch(EST, 384 + 8, "<d", NAN)),  # the velocity
    ("nonfinite", _patch(EST, 408 + 16, "<d", INF)),  # the angular velocity
    ("range", _patch(EST, 28, "<I", 3)),  # a verdict beyond FAILED
    ("reserved", _patch(ROWS, 32 + 57, "<B", 1)),  # row padding
    ("reserved", _patch(ROWS, 32 + 56, "<B", 2)),  # in_contact not 0/1
    ("reserved", _patch(STATUS, 27, "<B", 8)),
    ("code", _patch(EST, 24, "<B", 4)),  # status
    ("code", _patch(ARM, 24, "<B", 200)),
    ("code", _patch(STATUS, 24, "<B", len(m.LIFECYCLES))),
    ("code", _patch(STATUS, 25, "<B", len(m.PHASES))),
    ("code", _patch(STATUS, 26, "<B", len(m.HOLD_REASONS))),
    ("code", _patch(STATUS, 26, "<B", 3)),  # a hold reason without the held flag
    ("code", _patch(STATUS, 27, "<B", 2)),  # held without a reason
    ("code", _patch(STATUS, 28, "<B", len(m.TASK_STATES))),  # an unknown task state
    ("reserved", _patch(STATUS, 29, "<B", 1)),
    ("reserved", _patch(STATUS, 30, "<H", 1)),
    ("version", _patch(STATUS, 4, "<H", 1)),  # the status is at version 2 (the task state)
    ("timestamp", _patch(ROWS, 32 + 64, "<q", 1)),  # row 1 not after row 0
    ("timestamp", _patch(ROWS, 32, "<q", -5)),
    ("nonfinite", _patch(EST, 40, "<d", NAN)),
    ("nonfinite", _patch(EST, 64 + 8, "<d", INF)),
    ("nonfinite", _patch(EST, 96 + 8 * 35, "<d", NAN)),
    ("nonfinite", _patch(ARM, 32, "<d", -INF)),
    ("nonfinite", _patch(ARM, 32 + 48, "<d", NAN)),
    ("nonfinite", _patch(ROWS, 32 + 8, "<d", NAN)),
    ("nonfinite", _patch(ROWS, 32 + 64 * 2 + 32, "<d", INF)),
    ("nonfinite", _patch(STATUS, 80, "<d", NAN)),
    ("nonfinite", _patch(STATUS, 144, "<d", INF)),
    ("nonfinite", _patch(TIMING, 96, "<d", NAN)),
    ("quaternion", _patch(EST, 64, "<d", 1.001)),
    ("quaternion", _patch(EST, 64, "<d", 0.0)),
    ("covariance", _patch(EST, 96 + 8 * 1, "<d", 1e-3)),  # P[0,1] != P[1,0]
    ("covariance", _patch(EST, 96, "<d", -1e-4)),  # negative variance
    ("range", _patch(STATUS, 128, "<d", -2.0)),  # an age below -1
    ("range", _patch(TIMING, 96, "<d", 100.5)),  # late_pct
    ("range", _patch(TIMING, 64, "<d", 5.0)),  # p50 above p99
    ("range", _patch(TIMING, 104, "<d", -1.0)),  # compute time < 0
    ("range", _patch(TIMING, 24, "<16s", b"con trol")),
    ("range", _patch(TIMING, 24, "<16s", b"\0control")),
    ("range", _patch(TIMING, 24, "<16s", b"\0" * 16)),
    ("size", WRENCH[:-1]),
    ("size", TRUTH + b"\0" * 8),
    ("size", CMD[:-8]),
    ("size", FEAT + b"\0" * 16),
    ("count", _patch(CMD, 24, "<B", 0)),
    ("count", _patch(CMD, 24, "<B", 13)),
    ("count", _patch(FEAT, 25, "<B", 0)),
    ("count", _patch(FEAT, 25, "<B", 65)),
    ("reserved", _patch(WRENCH, 27, "<B", 1)),
    ("reserved", _patch(CMD, 25, "<B", 2)),
    ("reserved", _patch(CMD, 30, "<B", 1)),
    ("reserved", _patch(m.JointCommand(10, 1, np.zeros(6)).encode(), 32 + 48, "<d", 1.0)),  # dq not sent, not 0
    ("reserved", _patch(FEAT, 26, "<B", 1)),
    ("code", _patch(WRENCH, 24, "<B", 4)),
    ("code", _patch(FEAT, 24, "<B", 9)),
    ("nonfinite", _patch(WRENCH, 32, "<d", NAN)),
    ("nonfinite", _patch(WRENCH, 72, "<d", -INF)),
    ("nonfinite", _patch(CMD, 32 + 8, "<d", NAN)),
    ("nonfinite", _patch(CMD, 32 + 48, "<d", INF)),
    ("nonfinite", _patch(FEAT, 32, "<d", NAN)),  # one NaN in a seen row
    ("nonfinite", _patch(FEAT, 32 + 16 + 8, "<d", 5.0)),  # one number in a not-seen row
    ("nonfinite", _patch(FEAT, 32 + 32, "<d", INF)),
    ("nonfinite", _patch(FEAT, 32 + 16, "<2d", OTHER_NAN, OTHER_NAN)),  # a NaN that is not the not-seen one
    ("nonfinite", _patch(FEAT, 32 + 16, "<2d", -NAN, -NAN)),
    ("nonfinite", _patch(TRUTH, 24, "<d", NAN)),
    ("nonfinite", _patch(TRUTH, 72, "<d", INF)),
    ("quaternion", _patch(TRUTH, 72, "<d", 0.9)),
    ("msgtype", _patch(TRUTH, 6, "<H", 10)),
]


@pytest.mark.parametrize("reason,data", CASES)
def test_rejection_reasons(reason, data):
    stats = m.DecodeStats()
    d = m.decode_any(data, stats)
    assert not d.ok and d.reason == reason
    assert stats.rejected[reason] == 1 and stats.accepted == 0 and stats.total_rejected == 1
    assert stats.as_dict() == {"accepted": 0, "rejected": {reason: 1}}


def test_decoder_of_one_type_rejects_another():
    assert m.Estimate.decode(STATUS).reason == "msgtype"
    assert m.Timing.decode(EST).reason == "msgtype"
    assert m.ControlStatus.decode(STATUS).ok


def test_quaternion_tolerance():
    q = np.array([1.0, 1e-4, 0, 0])
    assert m.Estimate.decode(_est(q=q / np.linalg.norm(q) * (1 + 0.5e-6)).encode()).ok
    with pytest.raises(ValueError, match="Estimate.q"):
        _est(q=[1.0, 0, 0, 1e-2]).encode()


# --- encoders: the sender's bugs are ValueErrors naming the field ----------------------------------------------
@pytest.mark.parametrize("make,field", [
    (lambda: _est(p=[0, NAN, 0]), "Estimate.p"),
    (lambda: _est(p=[0, 0]), "Estimate.p"),
    (lambda: _est(v=[0, 0]), "Estimate.v"),
    (lambda: _est(w=[0, NAN, 0]), "Estimate.w"),
    (lambda: _est(P=np.ones((6, 5))), "Estimate.P"),
    (lambda: _est(P=np.triu(np.ones((6, 6)))), "Estimate.P"),
    (lambda: _est(t_ns=-1), "Estimate.t_ns"),
    (lambda: _est(seq=2**64), "Estimate.seq"),
    (lambda: _est(points_used=256), "Estimate.points_used"),
    (lambda: _est(status=9), "Estimate.status"),
    (lambda: m.ArmState(0, 0, Status.OK, np.zeros(13)), "ArmState.q"),
    (lambda: m.ArmState(0, 0, Status.OK, np.zeros(6), np.zeros(5)), "ArmState.dq"),
    (lambda: m.ArmState(0, 0, Status.OK, "abc"), "ArmState.q"),
    (lambda: m.ControlRows(0, 0, np.array([2, 1]), np.zeros((2, 3)), np.zeros((2, 3)), np.zeros(2)), "ControlRows.rows_t_ns"),
    (lambda: m.ControlRows(0, 0, np.arange(257), np.zeros((257, 3)), np.zeros((257, 3)), np.zeros(257)), "ControlRows.rows_t_ns"),
    (lambda: m.ControlRows(0, 0, np.array([1.5]), np.zeros((1, 3)), np.zeros((1, 3)), np.zeros(1)), "ControlRows.rows_t_ns"),
    (lambda: m.ControlRows(0, 0, np.array([1]), np.zeros((1, 2)), np.zeros((1, 3)), np.zeros(1)), "ControlRows.p_tip"),
    (lambda: m.ControlRows(0, 0, np.array([1]), np.zeros((1, 3)), np.full((1, 3), INF), np.zeros(1)), "ControlRows.h_e"),
    (lambda: m.ControlStatus(0, 0, "flying", "hold", False, "", False, *([np.zeros(3)] * 4)), "ControlStatus.lifecycle"),
    (lambda: m.ControlStatus(0, 0, "running", "cruise", False, "", False, *([np.zeros(3)] * 4)), "ControlStatus.phase"),
    (lambda: m.ControlStatus(0, 0, "running", "hold", False, "bored", False, *([np.zeros(3)] * 4)), "ControlStatus.hold_reason"),
    (lambda: m.ControlStatus(0, 0, "running", "hold", False, "", False, *([np.zeros(3)] * 4), INF), "ControlStatus.age_arm_ms"),
    (lambda: m.ControlStatus(0, 0, "running", "hold", False, "", False, np.full(3, NAN), *([np.zeros(3)] * 3)), "ControlStatus.p_d"),
    (lambda: m.Timing(0, 0, "a-task-name-too-long", 1, 0, 0, 0, 0, 0, 0, 0, 0, 0), "Timing.task"),
    (lambda: m.Timing(0, 0, "ctl", 1, 0, 0, 2, 1, 3, 4, 0, 0, 0), "Timing.lateness"),
    (lambda: m.Timing(0, 0, "ctl", -1, 0, 0, 0, 0, 0, 0, 0, 0, 0), "Timing.cycles"),
    (lambda: m.WrenchSample(0, 0, Status.OK, [0, 0], [0, 0, 0]), "WrenchSample.force"),
    (lambda: m.WrenchSample(0, 0, Status.OK, [0, 0, 0], [0, NAN, 0]), "WrenchSample.torque"),
    (lambda: m.WrenchSample(0, 0, 7, [0, 0, 0], [0, 0, 0]), "WrenchSample.status"),
    (lambda: m.WrenchSample(-5, 0, Status.OK, [0, 0, 0], [0, 0, 0]), "WrenchSample.t_ns"),
    (lambda: m.JointCommand(0, 0, np.zeros(0)), "JointCommand.q"),
    (lambda: m.JointCommand(0, 0, np.zeros(6), np.zeros(3)), "JointCommand.dq"),
    (lambda: m.JointCommand(0, 0, [0, INF]), "JointCommand.q"),
    (lambda: m.Features(0, 0, Status.OK, np.zeros((65, 2))), "Features.points"),
    (lambda: m.Features(0, 0, Status.OK, np.zeros((0, 2))), "Features.points"),
    (lambda: m.Features(0, 0, Status.OK, np.zeros((8, 3))), "Features.points"),
    (lambda: m.Features(0, 0, Status.OK, [[1.0, NAN]]), "Features.points"),
    (lambda: m.Features(0, 0, Status.OK, [[1.0, INF]]), "Features.points"),
    (lambda: m.SimTruth(0, 0, [0, 0, 0], [0, 0, 0], [1.0, 0, 0, 0.1]), "SimTruth.q_obj"),
    (lambda: m.SimTruth(0, 0, [0, 0, NAN], [0, 0, 0], [1.0, 0, 0, 0]), "SimTruth.f_contact"),
    (lambda: m.SimTruth(0, 0, [0, 0, 0], [0, 0], [1.0, 0, 0, 0]), "SimTruth.p_obj"),
])
def test_encoder_errors_name_the_field(make, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        make().encode()


def test_control_status_none_age_is_never_received():
    s = m.ControlStatus(1, 0, "running", "hold", True, "estimate_stale", False, *([np.zeros(3)] * 4), 0.5, 1.0, None)
    v = m.ControlStatus.decode(s.encode()).value
    assert v.age_estimate_ms == -1.0 and v.held and v.hold_reason == "estimate_stale" and v.in_contact


# --- the 1 kHz row builder ------------------------------------------------------------------------------------
def test_row_batch_matches_control_rows_and_history():
    rng = np.random.default_rng(1)
    b = m.RowBatch(capacity=16)
    assert b.take(5) is None
    rows = [(1_000_000 * (i + 1), rng.normal(size=3), rng.normal(size=3).tolist(), i % 3 == 0) for i in range(10)]
    for r in rows:
        assert b.append(*r)
    assert len(b) == 10
    data = b.take(123)
    assert len(b) == 0 and b.seq == 1
    ref = m.ControlRows(123, 0, np.array([r[0] for r in rows]), np.array([r[1] for r in rows]),
                        np.array([r[2] for r in rows]), np.array([r[3] for r in rows]))
    assert data == ref.encode()
    d = m.ControlRows.decode(data)
    assert d.ok and len(d.value) == 10
    h1, h2 = ControlHistory(64), ControlHistory(64)
    d.value.append_to(h1)
    for r in rows:
        h2.append(*r)
    w1, w2 = h1.window(0, 10**9), h2.window(0, 10**9)
    assert w1.t_ns == w2.t_ns and np.array_equal(w1.p_tip, w2.p_tip) and np.array_equal(w1.h_e, w2.h_e)
    assert w1.in_contact == w2.in_contact and w1[4] == w2[4] == 10
    assert b.append(11_000_000, [0, 0, 0], [0, 0, 0], False)
    assert m.peek_header(b.take(200)).seq == 1


def test_row_batch_drops_and_counts_what_it_cannot_carry():
    b = m.RowBatch(capacity=2)
    assert b.append(10, [0, 0, 0], [0, 0, 0], True)
    assert not b.append(10, [0, 0, 0], [0, 0, 0], True)  # not after the previous row
    assert not b.append(11, [0, NAN, 0], [0, 0, 0], True)
    assert not b.append(11, [0, 0, 0], [0, 0, INF], True)
    assert not b.append(11, [0, 0], [0, 0, 0], True)
    assert not b.append(11, None, [0, 0, 0], True)
    assert not b.append(11.5, [0, 0, 0], [0, 0, 0], True)
    assert not b.append(2**63, [0, 0, 0], [0, 0, 0], True)
    assert b.rejected == 7 and b.overflow == 0
    assert b.append(np.int64(12), np.zeros(3), np.ones(3), np.bool_(False))
    assert not b.append(13, [0, 0, 0], [0, 0, 0], True)
    assert b.overflow == 1 and len(b) == 2
    d = m.ControlRows.decode(b.take(20))
    assert d.ok and d.value.rows_t_ns.tolist() == [10, 12] and d.value.in_contact.tolist() == [True, False]
    # the order is kept across batches too: a row before the last one sent is refused
    assert not b.append(11, [0, 0, 0], [0, 0, 0], True) and b.rejected == 8
    with pytest.raises(ValueError, match="capacity"):
        m.RowBatch(capacity=257)


def test_peek_header():
    assert m.peek_header(b"PBVM") is None and m.peek_header(None) is None and m.peek_header(b"x" * 24) is None
    h = m.peek_header(TIMING)
    assert (h.type, h.seq, h.t_ns) == (m.Timing.TYPE, 1, 10)


def test_decode_stats_accumulate():
    stats = m.DecodeStats()
    for data in (EST, EST[:10], b"junk" * 10, STATUS, 42):
        m.decode_any(data, stats)
    assert stats.accepted == 2 and stats.rejected == {"short": 1, "magic": 1, "type": 1}
    assert "accepted=2" in repr(stats)


def test_nan_payload_bits_are_rejected_not_normalised():
    bits = struct.unpack("<d", struct.pack("<Q", 0x7FF8000000000001))[0]
    assert math.isnan(bits)
    assert m.decode_any(_patch(EST, 48, "<d", bits)).reason == "nonfinite"


def _rows_two_step(buf: bytes):
    """ControlRows' reference decode after the header: _parse (structured dtype) then _validated."""
    from pbvic.wire.messages import HEADER, ControlRows, Reject

    _, _, _, seq, t_ns = HEADER.unpack_from(buf, 0)
    try:
        return ControlRows._parse(buf, seq, t_ns)._validated()
    except Reject as r:
        return (r.reason, r.field, r.detail)


def _rows_one_pass(buf: bytes):
    from pbvic.wire.messages import HEADER, ControlRows, Reject

    _, _, _, seq, t_ns = HEADER.unpack_from(buf, 0)
    try:
        return ControlRows._decoded(buf, seq, t_ns)
    except Reject as r:
        return (r.reason, r.field, r.detail)


def _same_rows(a, b) -> None:
    assert type(a) is type(b)
    if isinstance(a, tuple):
        assert a == b
        return
    assert (a.t_ns, a.seq) == (b.t_ns, b.seq)
    for x, y in ((a.rows_t_ns, b.rows_t_ns), (a.p_tip, b.p_tip), (a.h_e, b.h_e), (a.in_contact, b.in_contact)):
        assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y)
        assert not x.flags.writeable and not y.flags.writeable


def _row_batch(n: int, rng) -> bytearray:
    b = m.RowBatch(256)
    for i in range(n):
        b.append(1000 + 7 * i, rng.standard_normal(3).tolist(), rng.standard_normal(3).tolist(), bool(i % 3))
    return bytearray(b.take(5000))


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(n=st.integers(1, 40), edits=st.lists(st.tuples(st.integers(0, 10_000), st.integers(0, 255)), max_size=4),
       cut=st.integers(0, 3), seed=st.integers(0, 2**31))
def test_control_rows_one_pass_decode_equals_the_two_step_decode(n, edits, cut, seed):
    """ControlRows._decoded (the decode of every batch) against _parse + _validated: the same value or the
    same reject (reason, field, detail), on valid batches and on batches with bytes changed or cut."""
    from pbvic.wire.messages import HEADER_SIZE

    buf = _row_batch(n, np.random.default_rng(seed))
    for pos, val in edits:
        i = HEADER_SIZE + pos % (len(buf) - HEADER_SIZE)  # the header's own checks come before either
        buf[i] = val
    data = bytes(buf[: len(buf) - cut])
    _same_rows(_rows_two_step(data), _rows_one_pass(data))


@pytest.mark.parametrize("field, value, reason", [
    ("t", -5, "timestamp"), ("t_dup", None, "timestamp"), ("p", math.nan, "nonfinite"), ("h", math.inf, "nonfinite"),
    ("flag", 2, "reserved"), ("pad", 1, "reserved"),
])
def test_control_rows_one_pass_decode_rejects_as_the_two_step_decode(field, value, reason):
    from pbvic.wire.messages import HEADER_SIZE, ROW_SIZE

    buf = _row_batch(5, np.random.default_rng(1))
    row = HEADER_SIZE + 8 + ROW_SIZE * 2  # the third row
    if field == "t":
        struct.pack_into("<q", buf, row, value)
    elif field == "t_dup":
        buf[row:row + 8] = buf[row - ROW_SIZE:row - ROW_SIZE + 8]
    elif field == "p":
        struct.pack_into("<d", buf, row + 16, value)
    elif field == "h":
        struct.pack_into("<d", buf, row + 40, value)
    elif field == "flag":
        buf[row + 56] = value
    else:
        buf[row + 60] = value
    data = bytes(buf)
    ref = _rows_two_step(data)
    assert isinstance(ref, tuple) and ref[0] == reason
    _same_rows(ref, _rows_one_pass(data))
