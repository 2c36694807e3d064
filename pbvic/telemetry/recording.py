"""Recordings of runs as MCAP files with JSON messages (readable by Foxglove and any MCAP tool).

One channel per topic, ``json`` message encoding, and a ``jsonschema`` schema per channel: the schema given
on a topic's first write (its ``title`` names it, e.g. ``pbvic.Estimate``), so that Foxglove and the ``mcap``
tools show the fields; a topic written without a schema gets the untyped ``pbvic.json`` one. Each message
is a JSON object whose arrays are lists. ``log_time`` is the sample's ``t_ns`` (simulated time in lockstep
runs, the monotonic clock in real time); ``publish_time`` is when it was received (``t_ns`` unless given).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

__all__ = ["Recorder", "ChannelInfo", "read_recording", "read_messages", "recording_channels",
           "recording_metadata", "UNTYPED_SCHEMA"]

#: the schema of a topic written without one
UNTYPED_SCHEMA = {"title": "pbvic.json", "type": "object"}


def _plain(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        return value.item()
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


class Recorder:
    """Write ``(topic, t_ns, dict)`` messages to an MCAP file. Use as a context manager; ``close()`` writes
    the summary (a file not closed has no index, but the ``mcap`` tools can still recover its messages)."""

    def __init__(self, path: str | Path, metadata: dict[str, str] | None = None,
                 compression: CompressionType = CompressionType.ZSTD):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")
        self._writer = Writer(self._file, compression=compression)
        self._writer.start(profile="", library="pbvic")
        self._schemas: dict[tuple[str, bytes], int] = {}
        self._channels: dict[str, tuple[int, dict]] = {}  # topic -> (channel id, its schema)
        self._seq: dict[str, int] = {}
        self.count = 0
        if metadata:
            self.add_metadata("pbvic", metadata)

    def _schema_id(self, schema: dict) -> int:
        name = schema.get("title") or UNTYPED_SCHEMA["title"]
        data = json.dumps(schema, sort_keys=True).encode()
        sid = self._schemas.get((name, data))
        if sid is None:
            sid = self._schemas[(name, data)] = self._writer.register_schema(name=name, encoding="jsonschema",
                                                                           data=data)
        return sid

    def channel(self, topic: str, schema: dict | None = None) -> int:
        """Register ``topic`` with ``schema`` (once; idempotent for the same schema). ValueError if the
        topic already has another schema: one channel has one type."""
        entry = self._channels.get(topic)
        if entry is not None:
            if schema is not None and schema is not entry[1] and schema != entry[1]:
                raise ValueError(f"recording topic {topic!r}: already registered with schema "
                                 f"{entry[1].get('title')!r}, now given {schema.get('title')!r}")
            return entry[0]
        schema = UNTYPED_SCHEMA if schema is None else schema
        if not isinstance(schema, dict) or schema.get("type") != "object":
            raise ValueError(f"recording topic {topic!r}: a schema must be a JSON schema of an object")
        cid = self._writer.register_channel(topic, "json", self._schema_id(schema))
        self._channels[topic] = (cid, schema)
        self._seq[topic] = 0
        return cid

    def write(self, topic: str, t_ns: int, message: dict, *, schema: dict | None = None,
              publish_ns: int | None = None, plain: bool = False) -> None:
        """One message on ``topic`` at log time ``t_ns`` (publish time ``publish_ns``, default ``t_ns``).
        ``plain``: the message holds only JSON types already (a message's ``to_dict()``): not converted."""
        entry = self._channels.get(topic)
        cid = entry[0] if entry is not None and (schema is None or schema is entry[1]) else self.channel(topic, schema)
        self._seq[topic] += 1
        data = json.dumps(message if plain else _plain(message), separators=(",", ":")).encode()
        self._writer.add_message(cid, log_time=int(t_ns), data=data,
                                 publish_time=int(t_ns if publish_ns is None else publish_ns),
                                 sequence=self._seq[topic] & 0xFFFFFFFF)
        self.count += 1

    def add_metadata(self, name: str, values: dict) -> None:
        """A named metadata record of strings: a scalar as ``str(value)``, a list or dict as its JSON."""
        self._writer.add_metadata(name, {k: json.dumps(_plain(v)) if isinstance(v, (dict, list, tuple)) else str(v)
                                         for k, v in values.items()})

    @property
    def topics(self) -> list[str]:
        return list(self._channels)

    def close(self) -> None:
        if self._file is not None:
            self._writer.finish()
            self._file.close()
            self._file = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


@dataclass(frozen=True)
class ChannelInfo:
    topic: str
    schema_name: str
    schema: dict
    message_encoding: str
    message_count: int


def recording_channels(path: str | Path) -> dict[str, ChannelInfo]:
    """Every channel of a recording, from its summary: topic -> :class:`ChannelInfo`."""
    with open(path, "rb") as f:
        try:
            summary = make_reader(f).get_summary()
        except Exception as exc:  # noqa: BLE001 - OSError or mcap's own errors on a truncated file
            raise ValueError(f"{path}: not a complete MCAP file (the recording was not closed?): {exc}") from None
    if summary is None:
        raise ValueError(f"{path}: no MCAP summary (the recording was not closed)")
    counts = summary.statistics.channel_message_counts if summary.statistics else {}
    out = {}
    for cid, ch in summary.channels.items():
        sch = summary.schemas.get(ch.schema_id)
        schema = json.loads(sch.data) if sch is not None and sch.encoding == "jsonschema" else {}
        out[ch.topic] = ChannelInfo(ch.topic, sch.name if sch else "", schema, ch.message_encoding,
                                    int(counts.get(cid, 0)))
    return out


def recording_metadata(path: str | Path) -> dict[str, dict[str, str]]:
    """The recording's metadata records: name -> {key: value}."""
    with open(path, "rb") as f:
        return {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}


def read_messages(path: str | Path, topics: list[str] | None = None) -> Iterator[tuple[str, int, int, dict]]:
    """Yield ``(topic, log_time_ns, publish_time_ns, message)`` in log-time order."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        for _schema, channel, message in reader.iter_messages(topics=topics, log_time_order=True):
            yield channel.topic, message.log_time, message.publish_time, json.loads(message.data)


def read_recording(path: str | Path, topics: list[str] | None = None) -> Iterator[tuple[str, int, dict]]:
    """Yield ``(topic, log_time_ns, message)`` in log-time order."""
    for topic, t, _pub, msg in read_messages(path, topics):
        yield topic, t, msg
