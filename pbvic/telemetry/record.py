"""`pbvic record`: everything on a robot's key space into an MCAP file with typed schemas.

:class:`BusRecorder` turns ``(key, payload)`` pairs from the bus into recording messages: a pbvic message
(:mod:`pbvic.wire.messages`) becomes its ``to_dict()`` on the channel ``pbvic/<robot>/<key>`` with its
type's JSON schema, log time its ``t_ns``, publish time the receive time (when it was drained from the
subscription, a few ms after its arrival at most; monotonic clock of the recording host); camera images (``camera/frame``) become ``foxglove.RawImage`` when asked for, else they are skipped
and counted. A payload that does not decode is counted per key and reason (:class:`DecodeStats`) and never
stops the recording; so is a message of another type than its key carries (``msgtype``: the known keys'
types are :data:`pbvic.telemetry.topics.BUS_KEYS`, another key keeps the type it carried first) and an
image whose layout RawImage cannot name (``encoding``). Liveliness changes go on ``pbvic/<robot>/alive`` (``pbvic.Alive``).

:func:`record` drains a ``**`` subscription of a bus into a :class:`BusRecorder` until a duration has passed
or a stop event is set (the command sets it on SIGINT/SIGTERM), then closes the file so that it is a
complete MCAP with its summary, and returns a :class:`RecordReport`.
"""

from __future__ import annotations

import base64
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from pathlib import Path

from pbvic.wire.messages import MESSAGE_TYPES, Decoded, DecodeStats, decode_any
from pbvic.telemetry.recording import Recorder
from pbvic.telemetry.topics import BUS_KEYS, IMAGE_ENCODINGS, IMAGE_KEY, RAW_IMAGE, bus_topic

__all__ = ["ALIVE_SCHEMA", "BusRecorder", "RecordReport", "record"]

ALIVE_SCHEMA = {
    "title": "pbvic.Alive",
    "description": "a process's liveliness token appeared (alive) or disappeared",
    "type": "object",
    "properties": {"name": {"type": "string"}, "alive": {"type": "boolean"}},
    "required": ["name", "alive"],
}
_SCHEMAS = {code: cls.json_schema() for code, cls in MESSAGE_TYPES.items()}

_FRAME_MAGIC = b"PBVF"  # drivers/frames_codec.MAGIC: told apart without importing drivers


@dataclass
class RecordReport:
    """What a recording got: messages written and payloads rejected, per key."""

    path: str
    seconds: float = 0.0
    written: Counter = field(default_factory=Counter)  # key -> messages written
    types: dict = field(default_factory=dict)  # key -> schema name
    decode: dict = field(default_factory=dict)  # key -> DecodeStats
    images_skipped: int = 0  # camera frames received without --images
    dropped: int = 0  # sequence gaps seen by the subscription (lost on the way or in the queue)
    alive: dict = field(default_factory=dict)  # process name -> last liveliness state

    @property
    def total_written(self) -> int:
        return sum(self.written.values())

    @property
    def total_rejected(self) -> int:
        return sum(s.total_rejected for s in self.decode.values())

    def as_dict(self) -> dict:
        return {"path": self.path, "seconds": self.seconds, "written": dict(self.written), "types": dict(self.types),
                "rejected": {k: dict(s.rejected) for k, s in self.decode.items() if s.total_rejected},
                "images_skipped": self.images_skipped, "dropped": self.dropped, "alive": dict(self.alive)}

    def text(self) -> str:
        keys = sorted(set(self.written) | set(self.decode))
        lines = [f"wrote {self.total_written} messages on {len(self.written)} topics to {self.path} "
                 f"in {self.seconds:.1f} s"]
        if keys:
            w = max(len(k) for k in keys) + 2
            lines.append(f"  {'key':<{w}}{'type':<22}{'messages':>9}  rejected")
            for k in keys:
                s = self.decode.get(k)
                rej = (f"{s.total_rejected} (" + ", ".join(f"{r}: {n}" for r, n in sorted(s.rejected.items())) + ")"
                       if s is not None and s.total_rejected else "0")
                lines.append(f"  {k:<{w}}{self.types.get(k, '-'):<22}{self.written.get(k, 0):>9}  {rej}")
        else:
            lines.append("  nothing received: is the robot name right, and is anything publishing?")
        if self.images_skipped:
            lines.append(f"  {self.images_skipped} camera frames not recorded (give --images to record them)")
        lines.append(f"  sequence gaps (messages lost before the recorder): {self.dropped}")
        return "\n".join(lines)


class BusRecorder:
    """Writes bus payloads of robot ``robot`` into ``recorder`` (see the module doc). Not thread-safe: call
    from one thread; :meth:`on_alive` may be called from any thread (it only queues)."""

    def __init__(self, recorder: Recorder, robot: str, *, images: bool = False):
        self.recorder = recorder
        self.robot = robot
        self.images = images
        self.report = RecordReport(str(recorder.path))
        self._topics: dict[str, str] = {}
        self._alive_events: deque = deque()
        self._types: dict[str, type] = {}

    def _topic(self, key: str) -> str:
        t = self._topics.get(key)
        if t is None:
            t = self._topics[key] = bus_topic(self.robot, key)
        return t

    def _stats(self, key: str) -> DecodeStats:
        s = self.report.decode.get(key)
        if s is None:
            s = self.report.decode[key] = DecodeStats()
        return s

    def ingest(self, key: str, payload: bytes, receive_ns: int) -> bool:
        """Record one payload received on ``key`` (relative). ``False`` if it was not recorded."""
        if key == IMAGE_KEY or payload[:4] == _FRAME_MAGIC:
            return self._image(key, payload, receive_ns)
        d = decode_any(payload)
        if d.ok:
            # one channel, one type: a known key carries its type, another key the type it carried first
            want = self._types.setdefault(key, BUS_KEYS.get(key, type(d.value)))
            if type(d.value) is not want:
                d = Decoded(False, "msgtype")
        self._stats(key).record(d)
        if not d.ok:
            return False
        value = d.value
        schema = _SCHEMAS[value.TYPE]
        self.recorder.write(self._topic(key), value.t_ns, value.to_dict(), schema=schema, publish_ns=receive_ns)
        self.report.written[key] += 1
        self.report.types.setdefault(key, schema["title"])
        return True

    def _image(self, key: str, payload: bytes, receive_ns: int) -> bool:
        if not self.images:
            self.report.images_skipped += 1
            return False
        from drivers import frames_codec  # the camera's wire layout (recording images is this tool's job)

        d = frames_codec.decode(payload)
        encoding = code = None
        if d.ok:
            code = frames_codec.HEADER.unpack_from(payload, 0)[8]
            encoding = IMAGE_ENCODINGS.get((d.channels, code))
            if encoding is None:  # a layout Foxglove's RawImage does not name
                d = Decoded(False, "encoding")
        self._stats(key).record(d)
        if not d.ok:
            return False
        step = d.width * d.channels * frames_codec.DTYPES[code].itemsize
        msg = {"timestamp": {"sec": d.t_ns // 1_000_000_000, "nsec": d.t_ns % 1_000_000_000},
               "frame_id": "camera", "width": d.width, "height": d.height, "encoding": encoding, "step": step,
               "data": base64.b64encode(memoryview(payload)[frames_codec.HEADER_SIZE:]).decode("ascii"),
               "seq": d.seq}
        self.recorder.write(self._topic(key), d.t_ns, msg, schema=RAW_IMAGE, publish_ns=receive_ns)
        self.report.written[key] += 1
        self.report.types.setdefault(key, RAW_IMAGE["title"])
        return True

    def on_alive(self, name: str, alive: bool) -> None:
        self._alive_events.append((time.monotonic_ns(), name, bool(alive)))

    def flush_alive(self) -> None:
        """Write the liveliness changes queued by :meth:`on_alive`."""
        while self._alive_events:
            t, name, alive = self._alive_events.popleft()
            self.recorder.write(self._topic("alive"), t, {"name": name, "alive": alive}, schema=ALIVE_SCHEMA)
            self.report.written["alive"] += 1
            self.report.types.setdefault("alive", ALIVE_SCHEMA["title"])
            self.report.alive[name] = alive


def record(bus, path: str | Path, *, duration_s: float | None = None, images: bool = False,
           stop: threading.Event | None = None, metadata: dict | None = None, capacity: int = 8192,
           poll_s: float = 0.005) -> RecordReport:
    """Record every key of ``bus``'s robot into ``path`` until ``duration_s`` has passed (None: until
    ``stop`` is set). The file is closed (complete, with its summary) whatever ends the recording."""
    stop = stop or threading.Event()
    meta = {"robot": bus.robot, "started_monotonic_ns": str(time.monotonic_ns()),
            "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "images": str(bool(images))}
    meta.update(metadata or {})
    rec = Recorder(path, meta)
    br = BusRecorder(rec, bus.robot, images=images)
    q = None
    t0 = time.monotonic()
    try:
        q = bus.queue("**", capacity)
        watch = bus.on_alive("**", br.on_alive)
        deadline = t0 + duration_s if duration_s is not None else float("inf")
        while not stop.is_set() and time.monotonic() < deadline:
            items = q.drain()
            now = time.monotonic_ns()
            for key, payload in items:
                br.ingest(key, payload, now)
            br.flush_alive()
            if not items:
                stop.wait(min(poll_s, max(0.0, deadline - time.monotonic())))
        watch.close()
        for key, payload in q.drain():  # what arrived while stopping
            br.ingest(key, payload, time.monotonic_ns())
        br.flush_alive()
    finally:
        report = br.report
        report.seconds = time.monotonic() - t0
        report.dropped = q.dropped if q is not None else 0
        if q is not None:
            q.close()
        rec.add_metadata("pbvic.record", report.as_dict())
        rec.close()
    return report
