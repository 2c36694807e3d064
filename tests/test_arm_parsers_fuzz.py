"""Fuzzing of the arm protocol parsers (C4G Open binary, KUKA RSI XML): malformed input is dropped and counted,
never raised into the receive loop; valid input is accepted exactly when an independent oracle says so."""

import math
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings, strategies as st

from drivers.c4g import MAX_ABS_VALUE, C4GArm, C4GFormats, decode_init
from drivers.emulators.c4g_emulator import C4GEmulator
from drivers.rsi import MAX_ABS_DEG, Malformed, RSIArm, parse_rob, parse_sen
from conftest import Harness

FUZZ = settings(max_examples=1500, deadline=None, suppress_health_check=list(HealthCheck))
FUZZ_SLOW = settings(max_examples=1000, deadline=None, suppress_health_check=list(HealthCheck))
FMT = C4GFormats("little")
_INIT = C4GEmulator(port=1, seconds=1).init_packet()


def _c4g_harness():
    arm = C4GArm(port=0)
    h = Harness(arm)
    emu = C4GEmulator.__new__(C4GEmulator)  # only its packet builders are used
    C4GEmulator.__init__(emu, port=1, seconds=1)
    for seq in range(1, 13):
        h.feed(emu.init_packet() if seq == 10 else FMT.header.pack(seq, 0, 0))
    assert arm.handshakes == 1 and arm._phase == 1
    return h, emu


@pytest.fixture(scope="module")
def c4g():
    h, emu = _c4g_harness()
    yield h, emu
    h.close()


def _cyclic(seq, modes, floats, status=b"\x05\0\0\0"):
    floats = [x if not math.isfinite(x) or abs(x) < 3.4e38 else math.copysign(3.4e38, x) for x in floats]
    pkt = bytearray(12 + 36 * 6)
    FMT.header.pack_into(pkt, 0, seq, 0, 0)
    pkt[4:8] = status
    for i in range(6):
        FMT.axis.pack_into(pkt, 12 + 36 * i, modes[i], *floats[8 * i: 8 * i + 8])
    return bytes(pkt)


@FUZZ
@given(st.binary(min_size=0, max_size=1300))
def test_c4g_random_bytes_are_dropped_or_handled_never_raised(c4g, data):
    h, _ = c4g
    h.feed(data)


_f32 = st.floats(width=32, allow_nan=True, allow_infinity=True)
_odd = st.sampled_from([math.nan, math.inf, -math.inf, 3e38, -3e38, 1e7, 9.9e6, 0.0, -0.0, 1e-45])


def _rehandshake(h, emu):
    for seq in range(1, 13):
        h.feed(emu.init_packet() if seq == 10 else FMT.header.pack(seq, 0, 0))


@FUZZ
@given(
    st.integers(-(2**31), 2**31 - 1),
    st.lists(st.one_of(st.sampled_from([0, 4, 10, 500, 501, 502, 504, 505, 508]), st.integers(-(2**31), 2**31 - 1)),
             min_size=6, max_size=6),
    st.binary(min_size=192, max_size=192),
    st.lists(st.tuples(st.integers(0, 47), _odd), max_size=3),
    st.sampled_from(["exact", "truncate", "extend"]),
    st.integers(1, 300),
    st.binary(min_size=4, max_size=4),
)
def test_c4g_cyclic_packets_accepted_exactly_when_valid(c4g, seq, modes, raw, odd, how, cut, status):
    h, emu = c4g
    arm = h.arm
    if arm._phase != 1 or arm.init is None or not 1 <= arm._rx_seq < 0x7000:  # restarted by a previous example
        _rehandshake(h, emu)
    floats = list(struct.unpack("<48f", raw))
    for i, x in odd:
        floats[i] = x
    pkt = _cyclic(seq, modes, floats, status)
    if how == "truncate":
        pkt = pkt[: max(0, len(pkt) - cut)]
    elif how == "extend":
        pkt = pkt + bytes(cut)
    f32 = list(struct.unpack("<48f", b"".join(pkt[12 + 36 * i + 4: 12 + 36 * i + 36] for i in range(6)))) \
        if how == "exact" else []
    valid_cyclic = how == "exact" and 1 <= seq <= 0x7FFF and all(-MAX_ABS_VALUE < x < MAX_ABS_VALUE for x in f32)
    c = arm.server.counters
    rec, mal = c.received, c.malformed
    h.feed(pkt)
    if valid_cyclic:
        assert c.received == rec + 1
    elif how == "exact":
        assert c.malformed == mal + 1
    if c.received == rec + 1 and arm._kind == "cyc":
        assert np.isfinite(arm._state.q).all() or arm._state.t_ns < 0


@FUZZ
@given(st.lists(st.tuples(st.integers(0, 299), st.one_of(st.integers(-(2**31), 2**31 - 1), _f32, _odd)),
                min_size=1, max_size=12))
def test_c4g_mutated_init_packets_parse_or_raise_malformed(edits):
    words = bytearray(_INIT)
    for idx, val in edits:
        if isinstance(val, int):
            struct.pack_into("<i", words, 4 * idx, val)
        else:
            struct.pack_into("<f", words, 4 * idx, val if abs(val) < 3.4e38 or not math.isfinite(val) else 0.0)
    try:
        init = decode_init(bytes(words), FMT)
    except Malformed:
        return
    assert init.sample_time_ms in (1, 2) and 1 <= init.n_open <= 40
    for a in (init.tx_rate, init.kin_infl, init.following_error, init.current_limit):
        assert np.isfinite(a).all()
    with pytest.raises(Malformed):
        decode_init(bytes(words[:-4]), FMT)


# --- RSI -----------------------------------------------------------------------------------------------
_TEMPLATE = ('<Rob Type="KUKA"><RIst X="0.0" Y="0.0" Z="0.0" A="0.0" B="0.0" C="0.0"/>'
             '<AIPos A1="{0}" A2="{1}" A3="{2}" A4="{3}" A5="{4}" A6="{5}"/>'
             '<ASPos A1="{6}" A2="{7}" A3="{8}" A4="{9}" A5="{10}" A6="{11}"/><Delay D="0"/>'
             '<IPOC>{12}</IPOC></Rob>')


def _parse_or_malformed(data):
    try:
        p = parse_rob(data)
    except Malformed:
        return None
    assert all(math.isfinite(x) and abs(x) < MAX_ABS_DEG for x in p.aipos_deg + p.aspos_deg)
    assert 0 <= p.ipoc < 2**63 and p.ipoc_bytes.isdigit()
    return p


@pytest.fixture(scope="module")
def rsi():
    h = Harness(RSIArm(port=0))
    yield h
    h.close()


@FUZZ
@given(st.one_of(st.binary(max_size=5000), st.text(max_size=600).map(lambda s: s.encode("utf-8", "surrogatepass"))))
def test_rsi_random_bytes_and_text(rsi, data):
    _parse_or_malformed(data)
    rsi.feed(data[:5000])
    try:
        parse_sen(data)
    except Malformed:
        pass


_num = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.sampled_from(["nan", "inf", "-inf", "1e309", "99999.9", "100000", "1_0", "0x10", " 1", "", "--1", "1e-400"]),
    st.integers(-10**6, 10**6).map(str),
)


@FUZZ
@given(st.lists(_num, min_size=12, max_size=12),
       st.one_of(st.integers(0, 2**70).map(str), st.sampled_from(["", "-1", "1.5", "0001", " 7 ", "9" * 20])),
       st.sampled_from(["exact", "truncate", "extend", "dup_ipoc"]), st.integers(1, 400))
@example(nums=["0.0"] * 12, ipoc="", how="dup_ipoc", cut=1)  # an empty IPOC beside a valid one (found by CI)
def test_rsi_mutated_valid_packets_accepted_exactly_when_valid(rsi, nums, ipoc, how, cut):
    data = _TEMPLATE.format(*nums, ipoc).encode()
    if how == "truncate":
        data = data[: max(0, len(data) - cut)]
    elif how == "extend":
        data = data + b"<x>" * max(1, cut // 3)  # at least one element: "extend" must change the packet
    elif how == "dup_ipoc":
        data = data.replace(b"</Rob>", b"<IPOC>1</IPOC></Rob>")

    def ok_num(s):
        if not s or s != s.strip() or "_" in s:  # the regex excludes quotes only; float() accepts 1_0/spaces
            try:
                x = float(s)
            except ValueError:
                return False
        else:
            try:
                x = float(s)
            except ValueError:
                return False
        return math.isfinite(x) and abs(x) < MAX_ABS_DEG

    ip = ipoc.strip()
    valid = (how == "exact" and all(ok_num(s) for s in nums) and ip.isdigit() and 1 <= len(ip) <= 19
             and int(ip) < 2**63)
    p = _parse_or_malformed(data)
    assert (p is not None) == valid, (data, valid)
    if p is not None:
        assert p.ipoc_bytes == ip.encode()  # echoed verbatim, leading zeros kept
    rsi.feed(data)


_names = st.sampled_from(["Rob", "AIPos", "ASPos", "IPOC", "Delay", "RIst", "Sen", "AK", "x", "!DOCTYPE",
                          "!ENTITY", "![CDATA["])
_attr = st.tuples(st.sampled_from(["A1", "A2", "A3", "A4", "A5", "A6", "D", "Type", "X", "bad attr"]),
                  st.one_of(_num, st.text(max_size=8)))


def _elem(children):
    return st.builds(
        lambda n, attrs, kids, selfclose: (
            f"<{n}" + "".join(f' {k}="{v}"' for k, v in attrs)
            + ("/>" if selfclose else ">" + "".join(kids) + f"</{n}>")
        ),
        _names, st.lists(_attr, max_size=7), st.lists(children, max_size=5), st.booleans(),
    )


_xml = st.recursive(st.one_of(st.text(max_size=10), st.sampled_from(["&lol;", "&#x41;", "<![CDATA[x]]>", "123"])),
                    _elem, max_leaves=10)


@FUZZ_SLOW
@given(_xml)
def test_rsi_random_xml_documents(rsi, doc):
    data = doc.encode("utf-8", "surrogatepass")
    _parse_or_malformed(data)
    _parse_or_malformed(b'<Rob Type="KUKA">' + data + b"</Rob>")
    rsi.feed(data[:5000])
    try:
        typ, ak, ipoc = parse_sen(data)
        assert ak is None or all(math.isfinite(x) for x in ak)
    except Malformed:
        pass


def test_entity_expansion_is_never_attempted():
    lol = b'<?xml version="1.0"?><!DOCTYPE lolz [<!ENTITY lol "lol">' + b''.join(
        b'<!ENTITY lol%d "%s">' % (i, b"&lol%d;" % (i - 1) * 10) for i in range(1, 10)) + b"]>"
    data = lol + b'<Rob Type="&lol9;"><AIPos A1="0" A2="0" A3="0" A4="0" A5="0" A6="0"/>' \
                 b'<ASPos A1="0" A2="0" A3="0" A4="0" A5="0" A6="0"/><IPOC>1</IPOC></Rob>'
    with pytest.raises(Malformed):
        parse_rob(data)
    with pytest.raises(Malformed):
        parse_rob(b"<Rob>" + b"<AIPos " * 2000 + b"</Rob>")
