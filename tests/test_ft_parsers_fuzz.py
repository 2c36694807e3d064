"""Fuzzing every F/T parser: malformed input is dropped and counted (or a ValueError at configure time),
never raised into a receive loop."""

from __future__ import annotations

import math
import struct
import types

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.can_ft import (
    FORCE_UNIT_CODES,
    TORQUE_UNIT_CODES,
    CanFTSensor,
    OemGaugeAssembler,
    calibration_matrix,
    parse_counts_per_unit,
    parse_matrix_row,
    parse_unit_codes,
)
from drivers.netft import (
    FORCE_UNITS_TO_N,
    RDT_REC,
    TORQUE_UNITS_TO_NM,
    NetFTCalibration,
    NetFTSensor,
    RdtStreamTracker,
    parse_calibration_xml,
)

FUZZ = settings(max_examples=1500, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
u32 = st.integers(0, 2**32 - 1)


def _split(blob: bytes) -> list[bytes]:
    """Cut one random blob into datagrams: a length byte picks 36 (a well-formed record: every 36-byte
    string is one) half of the time, otherwise a random length 0..79 (random, truncated, extended)."""
    out, i = [], 0
    while i < len(blob):
        b = blob[i]
        i += 1
        n = 36 if b & 1 else (b >> 1) % 80
        out.append(blob[i:i + n])
        i += n
    return out


# one draw per example (cheap for hypothesis), ~10 datagrams out of it
datagrams = st.binary(max_size=600).map(_split)


def _frames(blob: bytes) -> list[tuple]:
    """Cut a blob into CAN frames: id near the base half of the time, any 11/29-bit id otherwise; DLC 0..10."""
    out, i = [], 0
    while i + 4 <= len(blob):
        h = int.from_bytes(blob[i:i + 4], "big")
        i += 4
        fid = 0x200 + (h >> 8) % 3 if h & 1 else (h >> 3) & (0x1FFFFFFF if h & 2 else 0x7FF)
        n = (h >> 4) % 11
        if h & 1 and (h >> 13) & 3:  # mostly the right DLC on the gauge slots, so pairs do complete
            n = {0x200: 8, 0x201: 6}.get(fid, n)
        data = blob[i:i + n].ljust(n, b"\x00")
        i += n
        ts = [1.0, 1.0002, 1.0, 0.0, float("nan"), float("inf"), (h >> 12) * 1e-4][(h >> 9) % 7]
        out.append((fid, data, bool(h & 4) and not h & 1, bool(h & 8) and not h & 1, ts))
    return out


frames_lists = st.binary(max_size=300).map(_frames)


# --- Net F/T RDT ------------------------------------------------------------------------------------------
@FUZZ
@given(datagrams)
def test_rdt_tracker_never_raises_and_classifies_every_datagram(datagrams):
    tr = RdtStreamTracker()
    for d in datagrams:
        tr.feed(d)
    n_bad = sum(len(d) != 36 for d in datagrams)
    assert tr.malformed == n_bad
    assert tr.lost >= 0
    # every 36-byte record is accepted, a repeat, a late one, or (resync) re-counted as lost
    assert tr.received + tr.repeated + tr.out_of_order + tr.resyncs * (tr.resync_after - 1) == len(datagrams) - n_bad


@FUZZ
@given(st.binary(min_size=1, max_size=30), u32)
def test_rdt_loss_accounting_on_permutations(blob, base):
    """Records with arbitrary (possibly repeated, reordered) sequence numbers near a base: lost counts the
    numbers never seen between the first and the highest accepted one, when no resync happened."""
    seq_offsets = [b % 41 for b in blob]
    tr = RdtStreamTracker(missing_window=1000, resync_after=10**9)
    for off in seq_offsets:
        tr.feed(RDT_REC.pack((base + off) & 0xFFFFFFFF, 0, 0, 0, 0, 0, 0, 0, 0))
    first = seq_offsets[0]
    top = max(o for o in seq_offsets)
    seen = {o for o in seq_offsets if o >= first}
    if top >= first:
        expected_lost = (top - first + 1) - len(seen)
        assert tr.lost == expected_lost
    assert tr.received + tr.repeated + tr.out_of_order == len(seq_offsets)


def _fake_netft():
    s = NetFTSensor(history=0)
    s._fscale = s._tscale = 1e-6
    return s


@FUZZ
@given(datagrams)
def test_netft_receive_handler_never_raises(datagrams):
    s = _fake_netft()
    for i, d in enumerate(datagrams):
        s._handle(d, i)
    assert s.counters.dropped_malformed == sum(len(d) != 36 for d in datagrams)
    if s._latest is not None:
        assert s._latest[3].shape == (3,) and np.all(np.isfinite(s._latest[3]))


_TAGS = ["cfgcpf", "cfgcpt", "scfgfu", "scfgtu", "comrdtrate", "netft", "cfgnam", "x"]
_values = st.one_of(
    st.text(max_size=12),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-10, 10**9).map(str),
    st.sampled_from(list(FORCE_UNITS_TO_N) + list(TORQUE_UNITS_TO_NM) + ["N-m", "lbf-in", "N", "Nm", "stone", ""]),
)


def _esc(s: str) -> str:
    return s.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


_VALID = {"cfgcpf": "1000000", "cfgcpt": "1000", "scfgfu": "N", "scfgtu": "N-m", "comrdtrate": "1000"}
# a valid document with each field kept, replaced by a random value, or left out
mutated_docs = st.fixed_dictionaries(
    {k: st.one_of(st.just(v), st.just(None), _values) for k, v in _VALID.items()}
).map(lambda d: "<netft>" + "".join(f"<{k}>{_esc(v)}</{k}>" for k, v in d.items() if v is not None) + "</netft>")

xml_docs = st.lists(st.tuples(st.sampled_from(_TAGS), _values), max_size=8).map(
    lambda kv: "<netft>" + "".join(f"<{k}>{_esc(v)}</{k}>" for k, v in kv) + "</netft>")


@settings(FUZZ, max_examples=1200)
@given(st.one_of(mutated_docs, xml_docs, st.text(max_size=300), st.binary(max_size=300).map(lambda b: b.decode("latin-1"))))
def test_calibration_xml_parser_returns_valid_or_value_error(doc):
    if doc == "<netft>" + "".join(f"<{k}>{v}</{k}>" for k, v in _VALID.items()) + "</netft>":
        assert parse_calibration_xml(doc).counts_per_torque == 1000
    for data in (doc, doc.encode("utf-8", "surrogatepass")):
        try:
            cal = parse_calibration_xml(data)
        except ValueError:
            continue
        assert isinstance(cal, NetFTCalibration)
        assert math.isfinite(cal.counts_per_force) and cal.counts_per_force > 0
        assert math.isfinite(cal.counts_per_torque) and cal.counts_per_torque > 0
        assert cal.newton_per_count > 0 and cal.newton_metre_per_count > 0


@FUZZ
@given(st.binary(max_size=400))
def test_calibration_xml_parser_random_bytes(data):
    try:
        parse_calibration_xml(data)
    except ValueError:
        pass


# --- CAN (Net CANbus OEM) ---------------------------------------------------------------------------------
@FUZZ
@given(frames_lists)
def test_gauge_assembler_never_raises_and_counts_every_frame(fs):
    a = OemGaugeAssembler(0x20)
    readings = 0
    for fid, data, ext, rtr, ts in fs:
        r = a.feed(fid, data, ext, rtr, ts)
        if r is not None:
            readings += 1
            status, sg, _ = r
            assert 0 <= status <= 0xFFFF and len(sg) == 6 and all(-32768 <= g <= 32767 for g in sg)
    assert a.frames == len(fs)
    assert a.readings == readings <= len(fs) // 2
    assert a.foreign + a.unexpected + a.malformed + a.unmatched_half + 2 * a.readings >= len(fs) - 1


def test_fuzzed_frames_do_complete_readings():
    """Guard against a generator that never reaches the pairing logic."""
    a = OemGaugeAssembler(0x20)
    n = 0
    import random

    rnd = random.Random(0)
    for _ in range(300):
        for f in _frames(bytes(rnd.getrandbits(8) for _ in range(300))):
            n += a.feed(*f) is not None
    assert n > 50


def _fake_can():
    s = CanFTSensor(interface="virtual", channel="fuzz-unused")
    s.C = np.eye(6) * 1e-3
    s._asm = OemGaugeAssembler(0x20, same_request=s._same_request)
    s._outstanding.append([0, 0.0, False])
    return s


@FUZZ
@given(frames_lists)
def test_can_receive_listener_never_raises(fs):
    s = _fake_can()
    for fid, data, ext, rtr, ts in fs:
        msg = types.SimpleNamespace(arbitration_id=fid, data=bytearray(data), is_extended_id=ext,
                                    is_remote_frame=rtr, timestamp=ts)
        s._on_frame(msg)
    assert s.counters.extra["listener_errors"] == 0
    assert s.counters.received + s.counters.duplicates + s.counters.extra["late_replies"] == s._asm.readings


@FUZZ
@given(st.integers(0, 5), st.binary(max_size=40))
def test_matrix_row_parser(row, blob):
    payloads, i = [], 0
    while i < len(blob) and len(payloads) < 4:  # 0..4 payloads of 0..10 bytes, mostly 8
        n = 8 if blob[i] & 1 else blob[i] % 11
        payloads.append(blob[i + 1:i + 1 + n])
        i += 1 + n
    try:
        vals = parse_matrix_row(row, payloads)
    except ValueError:
        return
    assert len(vals) == 6 and all(math.isfinite(v) for v in vals)


@FUZZ
@given(st.binary(max_size=14))
def test_counts_and_unit_parsers(blob):
    cut = blob[0] % 11 if blob else 0
    cpu, units = blob[1:1 + cut], blob[1 + cut:]
    try:
        cpf, cpt = parse_counts_per_unit(cpu)
        assert cpf > 0 and cpt > 0
    except ValueError:
        pass
    try:
        fu, tu = parse_unit_codes(units)
        assert fu in FORCE_UNIT_CODES and tu in TORQUE_UNIT_CODES
    except ValueError:
        pass


@FUZZ
@given(st.binary(min_size=144, max_size=144), u32, u32, st.sampled_from(sorted(FORCE_UNIT_CODES)),
       st.sampled_from(sorted(TORQUE_UNIT_CODES)))
def test_calibration_matrix_valid_or_value_error(raw, cpf, cpt, fu, tu):
    rows = np.frombuffer(raw, dtype=">f4").reshape(6, 6).tolist()  # any float32 incl. NaN, inf, zero rows
    try:
        c = calibration_matrix(rows, cpf, cpt, fu, tu)
    except ValueError:
        return
    assert c.shape == (6, 6) and np.all(np.isfinite(c))


def test_struct_sizes_match_protocols_doc():
    assert RDT_REC.size == 36 and struct.calcsize(">HHI") == 8
    assert struct.calcsize(">Hhhh") == 8 and struct.calcsize(">hhh") == 6 and struct.calcsize(">ff") == 8
