"""Fuzzing the frame payload decoder: it rejects anything but an exact v1 frame, with a reason, and never
raises."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers import frames_codec as codec

FUZZ = settings(max_examples=600, deadline=None, suppress_health_check=[HealthCheck.too_slow])

dtypes = st.sampled_from([np.uint8, np.uint16, np.float32])
shapes = st.tuples(st.integers(1, 24), st.integers(1, 24), st.sampled_from([1, 3, 4]))


@st.composite
def frames(draw):
    h, w, c = draw(shapes)
    dt = draw(dtypes)
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    if dt is np.float32:
        img = rng.standard_normal((h, w, c)).astype(np.float32)
    else:
        img = rng.integers(0, np.iinfo(dt).max, (h, w, c), endpoint=True).astype(dt)
    if c == 1 and draw(st.booleans()):
        img = img[:, :, 0]
    seq = draw(st.integers(0, 2**64 - 1))
    t_ns = draw(st.integers(0, 2**63 - 1))
    return img, seq, t_ns


def _check_rejected(d):
    assert isinstance(d, codec.Decoded)
    assert not d.ok and d.reason in codec.REASONS and d.image is None


@FUZZ
@given(frames())
def test_roundtrip(f):
    img, seq, t_ns = f
    data = codec.encode(img, seq, t_ns)
    assert len(data) == codec.encoded_size(img)
    d = codec.decode(data)
    assert d.ok and d.reason is None and d.seq == seq and d.t_ns == t_ns
    want = img[:, :, 0] if img.ndim == 3 and img.shape[2] == 1 else img  # one channel decodes as H×W
    assert d.image.shape == want.shape and d.image.dtype == img.dtype
    assert np.array_equal(d.image, want) and not d.image.flags.writeable
    assert codec.decode(bytearray(data)).ok and codec.decode(memoryview(data)).ok


@FUZZ
@given(st.binary(max_size=2048))
def test_random_bytes_rejected(data):
    d = codec.decode(data)
    # random bytes essentially never form a valid frame; if they do, it must decode consistently
    if d.ok:  # pragma: no cover
        assert data[:4] == codec.MAGIC
    else:
        _check_rejected(d)


@FUZZ
@given(st.binary(min_size=codec.HEADER_SIZE - 4, max_size=512))
def test_random_bytes_with_magic_rejected(tail):
    d = codec.decode(codec.MAGIC + tail)
    if not d.ok:
        _check_rejected(d)
    else:  # a consistent header + payload happens only if the random header happens to be exact
        assert len(tail) + 4 == codec.HEADER_SIZE + d.image.nbytes


@FUZZ
@given(frames(), st.data())
def test_truncated_or_extended_rejected(f, data):
    img, seq, t_ns = f
    good = codec.encode(img, seq, t_ns)
    if data.draw(st.booleans()):
        cut = data.draw(st.integers(0, len(good) - 1))
        bad = good[:cut]
        want = "short" if cut < codec.HEADER_SIZE else "size"
    else:
        bad = good + data.draw(st.binary(min_size=1, max_size=64))
        want = "size"
    d = codec.decode(bad)
    _check_rejected(d)
    assert d.reason == want


_FIELDS = {  # offset, struct format, reason when changed to a bad value
    "magic": (0, "4s", "magic"),
    "version": (4, "<H", "version"),
    "flags": (6, "<H", "flags"),
    "width": (24, "<I", "dims"),
    "height": (28, "<I", "dims"),
    "channels": (32, "B", "channels"),
    "dtype": (33, "B", "dtype"),
    "reserved": (34, "<H", "flags"),
    "payload_len": (36, "<I", "size"),
}


@FUZZ
@given(frames(), st.sampled_from(sorted(_FIELDS)), st.data())
def test_header_field_corruption_rejected_with_reason(f, field, data):
    img, seq, t_ns = f
    buf = bytearray(codec.encode(img, seq, t_ns))
    off, fmt, want = _FIELDS[field]
    (old,) = struct.unpack_from(fmt, buf, off)
    if field == "magic":
        new = data.draw(st.binary(min_size=4, max_size=4).filter(lambda b: b != codec.MAGIC))
    elif field == "version":
        new = data.draw(st.integers(0, 0xFFFF).filter(lambda v: v != codec.VERSION))
    elif field in ("flags", "reserved"):
        new = data.draw(st.integers(1, 0xFFFF))
    elif field == "channels":
        new = data.draw(st.integers(0, 255).filter(lambda v: v not in (1, 3, 4)))
    elif field == "dtype":
        new = data.draw(st.integers(0, 255).filter(lambda v: v not in codec.DTYPES))
    elif field in ("width", "height"):
        new = data.draw(st.one_of(st.just(0), st.integers(codec.MAX_DIM + 1, 2**32 - 1)))
    else:  # payload_len
        new = data.draw(st.integers(0, 2**32 - 1).filter(lambda v: v != old))
    struct.pack_into(fmt, buf, off, new)
    d = codec.decode(bytes(buf))
    _check_rejected(d)
    assert d.reason == want


@FUZZ
@given(frames(), st.data())
def test_consistent_but_wrong_dims_rejected(f, data):
    """Dims changed together with payload_len and the length: a valid frame of another size, which a
    receiver that expects a given shape must reject as "dims"."""
    img, seq, t_ns = f
    good = codec.encode(img, seq, t_ns)
    d = codec.decode(good)
    expect = data.draw(st.tuples(st.integers(1, 30), st.integers(1, 30)))
    if d.image.ndim == 3:
        expect = expect + (d.image.shape[2],)
    r = codec.decode(good, expect_shape=expect)
    if tuple(expect) == d.image.shape:
        assert r.ok
    else:
        _check_rejected(r)
        assert r.reason == "dims"
    # width/height swapped (same byte count) with no expectation: decodes as the other shape, consistent
    buf = bytearray(good)
    struct.pack_into("<II", buf, 24, d.height, d.width)
    s = codec.decode(bytes(buf))
    assert s.ok and s.width == d.height and s.height == d.width


@FUZZ
@given(st.integers(1, 8), st.integers(1, 8), st.sampled_from([np.nan, np.inf, -np.inf]), st.data())
def test_nonfinite_float_pixels_rejected(h, w, bad, data):
    img = np.zeros((h, w), np.float32)
    good = bytearray(codec.encode(img, 0, 0))
    i = data.draw(st.integers(0, h * w - 1))
    struct.pack_into("<f", good, codec.HEADER_SIZE + 4 * i, bad)
    d = codec.decode(bytes(good))
    _check_rejected(d)
    assert d.reason == "nonfinite"
    with pytest.raises(ValueError):
        codec.encode(np.frombuffer(bytes(good), np.float32, offset=codec.HEADER_SIZE).reshape(h, w), 0, 0)


def test_negative_time_and_non_bytes():
    buf = bytearray(codec.encode(np.zeros((2, 2), np.uint8), 0, 0))
    struct.pack_into("<q", buf, 16, -1)
    assert codec.decode(bytes(buf)).reason == "timestamp"
    for junk in (None, 12, "PBVF" * 20, [1, 2, 3], object()):
        _check_rejected(codec.decode(junk))
    for bad_img in (np.zeros((2, 2, 2), np.uint8), np.zeros((2,), np.uint8), np.zeros((2, 2), np.int32),
                    np.zeros((0, 5), np.uint8)):
        with pytest.raises(ValueError):
            codec.encode(bad_img, 0, 0)
    with pytest.raises(ValueError):
        codec.encode(np.zeros((2, 2), np.uint8), -1, 0)
    with pytest.raises(ValueError):
        codec.encode(np.zeros((2, 2), np.uint8), 0, -5)
