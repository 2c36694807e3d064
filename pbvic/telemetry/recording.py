"""Recordings of runs as MCAP files with JSON messages (readable by Foxglove and any MCAP tool).

One channel per topic; each message is a flat JSON object whose arrays are lists. ``log_time`` is the
sample's ``t_ns`` (simulated time in lockstep runs, the monotonic clock in real time).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Iterator

import numpy as np
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

__all__ = ["Recorder", "read_recording"]


def _plain(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


class Recorder:
    """Write ``(topic, t_ns, dict)`` messages to an MCAP file. Use as a context manager."""

    def __init__(self, path: str | Path, metadata: dict[str, str] | None = None):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")
        self._writer = Writer(self._file, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="pbvic")
        self._schema = self._writer.register_schema(
            name="pbvic.json", encoding="jsonschema", data=json.dumps({"type": "object"}).encode()
        )
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self.count = 0
        if metadata:
            self._writer.add_metadata("pbvic", {k: str(v) for k, v in metadata.items()})

    def write(self, topic: str, t_ns: int, message: dict) -> None:
        ch = self._channels.get(topic)
        if ch is None:
            ch = self._channels[topic] = self._writer.register_channel(topic, "json", self._schema)
            self._seq[topic] = 0
        self._seq[topic] += 1
        data = json.dumps(_plain(message), separators=(",", ":")).encode()
        self._writer.add_message(ch, log_time=int(t_ns), data=data, publish_time=int(t_ns), sequence=self._seq[topic])
        self.count += 1

    def close(self) -> None:
        if self._file is not None:
            self._writer.finish()
            self._file.close()
            self._file = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def read_recording(path: str | Path, topics: list[str] | None = None) -> Iterator[tuple[str, int, dict]]:
    """Yield ``(topic, log_time_ns, message)`` in log-time order."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        for _schema, channel, message in reader.iter_messages(topics=topics, log_time_order=True):
            yield channel.topic, message.log_time, json.loads(message.data)
