"""Binary layout of one camera frame on the wire (Zenoh key ``pbvic/<robot>/camera/frame``).

Pure functions shared by the publisher and the grabber. Layout version 1, little-endian, 40-byte header
followed by the pixel payload (row-major, C order, interleaved channels)::

    off size field        type   meaning
      0   4  magic        4s     b"PBVF"
      4   2  version      u16    1
      6   2  flags        u16    0 (reserved; a decoder of version 1 rejects any other value)
      8   8  seq          u64    publisher's frame counter (monotonic per stream)
     16   8  t_ns         i64    exposure time, monotonic-clock nanoseconds, >= 0
     24   4  width        u32    1 .. MAX_DIM
     28   4  height       u32    1 .. MAX_DIM
     32   1  channels     u8     1 (grey), 3 (BGR) or 4
     33   1  dtype        u8     1 = uint8, 2 = uint16 (little-endian), 3 = float32 (little-endian, finite)
     34   2  reserved     u16    0
     36   4  payload_len  u32    width*height*channels*itemsize
     40   .. payload

``decode`` never raises: it returns a :class:`Decoded` with ``ok=False`` and a short ``reason`` (one of
:data:`REASONS`) for anything that is not exactly a valid version-1 frame (wrong magic, version, flags,
dimensions, channel count, dtype, size, negative time stamp, non-finite float pixels, not bytes-like).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

__all__ = [
    "MAGIC",
    "VERSION",
    "HEADER",
    "HEADER_SIZE",
    "MAX_DIM",
    "DTYPES",
    "REASONS",
    "Decoded",
    "encoded_size",
    "encode_header",
    "encode",
    "decode",
]

MAGIC = b"PBVF"
VERSION = 1
HEADER = struct.Struct("<4sHHQqIIBBHI")
HEADER_SIZE = HEADER.size  # 40
assert HEADER_SIZE == 40
MAX_DIM = 16384
CHANNELS = (1, 3, 4)
#: wire code -> numpy dtype (explicitly little-endian)
DTYPES: dict[int, np.dtype] = {1: np.dtype("u1"), 2: np.dtype("<u2"), 3: np.dtype("<f4")}
_CODES = {dt: code for code, dt in DTYPES.items()}
_U64_MAX = (1 << 64) - 1
_I64_MAX = (1 << 63) - 1

REASONS = (
    "type",  # not bytes-like
    "short",  # shorter than the header
    "magic",
    "version",
    "flags",
    "dims",  # width/height zero or too large, or not what the receiver expects
    "channels",
    "dtype",
    "size",  # payload_len inconsistent with the dims or with the message length
    "timestamp",  # negative t_ns
    "nonfinite",  # NaN/inf in a float32 frame
)


@dataclass(frozen=True, slots=True)
class Decoded:
    """Result of :func:`decode`. On success ``image`` is a read-only ``H×W`` or ``H×W×C`` array."""

    ok: bool
    reason: str | None = None
    seq: int = -1
    t_ns: int = -1
    width: int = 0
    height: int = 0
    channels: int = 0
    image: np.ndarray | None = None


def _dtype_code(dtype) -> int:
    dt = np.dtype(dtype)
    if dt.itemsize > 1:
        dt = dt.newbyteorder("<")
    code = _CODES.get(dt)
    if code is None:
        raise ValueError(f"unsupported frame dtype {dtype!r}; supported: uint8, uint16, float32")
    return code


def _shape(image: np.ndarray) -> tuple[int, int, int]:
    if image.ndim == 2:
        h, w = image.shape
        c = 1
    elif image.ndim == 3:
        h, w, c = image.shape
    else:
        raise ValueError(f"frame must be H×W or H×W×C, got shape {image.shape}")
    if not (1 <= w <= MAX_DIM and 1 <= h <= MAX_DIM):
        raise ValueError(f"frame dimensions {w}×{h} outside 1..{MAX_DIM}")
    if c not in CHANNELS:
        raise ValueError(f"frame must have 1, 3 or 4 channels, got {c}")
    return w, h, c


def encoded_size(image: np.ndarray) -> int:
    """Bytes :func:`encode` produces for ``image``."""
    return HEADER_SIZE + int(np.asarray(image).nbytes)


def encode_header(image: np.ndarray, seq: int, t_ns: int) -> bytes:
    """The 40-byte header for ``image``. Raises ``ValueError`` on an image or stamp the layout cannot carry
    (the sender's bug, found before anything goes on the wire)."""
    image = np.asarray(image)
    w, h, c = _shape(image)
    code = _dtype_code(image.dtype)
    if not (0 <= int(seq) <= _U64_MAX):
        raise ValueError(f"seq {seq} outside u64")
    if not (0 <= int(t_ns) <= _I64_MAX):
        raise ValueError(f"t_ns {t_ns} must be a non-negative i64")
    if code == 3 and not np.all(np.isfinite(image)):
        raise ValueError("float32 frame has non-finite pixels")
    return HEADER.pack(MAGIC, VERSION, 0, int(seq), int(t_ns), w, h, c, code, 0, int(image.nbytes))


def payload_bytes(image: np.ndarray) -> bytes:
    """Pixel payload of ``image`` (little-endian, C order)."""
    image = np.asarray(image)
    if image.dtype.itemsize > 1 and image.dtype.byteorder == ">":
        image = image.astype(image.dtype.newbyteorder("<"))
    return np.ascontiguousarray(image).tobytes()


def encode(image: np.ndarray, seq: int, t_ns: int) -> bytes:
    """Header + payload as one ``bytes``."""
    return encode_header(image, seq, t_ns) + payload_bytes(image)


def _reject(reason: str) -> Decoded:
    return Decoded(ok=False, reason=reason)


def decode(data, expect_shape: tuple[int, ...] | None = None) -> Decoded:
    """Decode one message strictly. Never raises.

    ``data`` is ``bytes`` (decoded zero-copy into a read-only view) or any bytes-like object (copied).
    ``expect_shape`` (``(H, W)`` or ``(H, W, C)``), if given, rejects other dimensions as ``"dims"``.
    """
    try:
        if isinstance(data, bytes):
            buf = data
        elif isinstance(data, (bytearray, memoryview)):
            buf = bytes(data)
        else:
            return _reject("type")
        n = len(buf)
        if n < HEADER_SIZE:
            return _reject("short")
        magic, version, flags, seq, t_ns, w, h, c, code, reserved, plen = HEADER.unpack_from(buf, 0)
        if magic != MAGIC:
            return _reject("magic")
        if version != VERSION:
            return _reject("version")
        if flags != 0 or reserved != 0:
            return _reject("flags")
        if not (1 <= w <= MAX_DIM and 1 <= h <= MAX_DIM):
            return _reject("dims")
        if c not in CHANNELS:
            return _reject("channels")
        dt = DTYPES.get(code)
        if dt is None:
            return _reject("dtype")
        if t_ns < 0:
            return _reject("timestamp")
        expected = w * h * c * dt.itemsize
        if plen != expected or n != HEADER_SIZE + expected:
            return _reject("size")
        shape = (h, w) if c == 1 else (h, w, c)
        if expect_shape is not None and tuple(expect_shape) != shape:
            return _reject("dims")
        img = np.frombuffer(buf, dtype=dt, count=w * h * c, offset=HEADER_SIZE).reshape(shape)
        if code == 3 and not np.all(np.isfinite(img)):
            return _reject("nonfinite")
        if img.flags.writeable:  # pragma: no cover - frombuffer over bytes is already read-only
            img.setflags(write=False)
        return Decoded(ok=True, seq=seq, t_ns=t_ns, width=w, height=h, channels=c, image=img)
    except Exception:  # noqa: BLE001 - last line of defence: a decoder never raises into a callback
        return _reject("type")
