"""The monitor's live data for Foxglove over its WebSocket protocol (``foxglove-sdk``, optional).

:class:`FoxgloveBridge` serves, on ``ws://HOST:PORT`` (loopback by default), one channel per bus key
``/pbvic/<robot>/<key>`` with the message type's JSON schema (the same messages as a ``pbvic record``
file), and for Foxglove's own panels: ``/pbvic/<robot>/tf`` (``foxglove.FrameTransform``: ``base`` →
``object_estimate`` from ``estimator/pose``, ``base`` → ``object_true`` from ``sim/truth``), so the 3-D panel
shows the pose, and ``/pbvic/<robot>/camera/image`` (``foxglove.RawImage``) from ``camera/frame``. Log
times are the messages' ``t_ns``. An operator opens Foxglove on ``ws://127.0.0.1:8765`` and plots fields
without writing anything.
"""

from __future__ import annotations

import json

from pbvic.wire.messages import Estimate, SimTruth
from pbvic.telemetry.topics import IMAGE_ENCODINGS

__all__ = ["FoxgloveBridge", "foxglove_available"]

def foxglove_available() -> bool:
    try:
        import foxglove  # noqa: F401
    except ImportError:
        return False
    return True


class FoxgloveBridge:
    """A Foxglove WebSocket server fed with the monitor's decoded messages (:meth:`log`)."""

    def __init__(self, robot: str, host: str = "127.0.0.1", port: int = 8765):
        try:
            import foxglove
            from foxglove import channels, messages
        except ImportError:
            raise RuntimeError("the Foxglove bridge needs the foxglove-sdk package: pip install 'pbvic[foxglove]'") \
                from None
        self._fg, self._msg = foxglove, messages
        self.robot, self.host = robot, host
        self.prefix = f"/pbvic/{robot}/"
        try:
            self.server = foxglove.start_server(name=f"pbvic {robot}", host=host, port=port)
        except Exception as exc:  # noqa: BLE001 - the SDK's error for a busy port or a bad address
            raise RuntimeError(f"cannot serve Foxglove on {host}:{port}: {exc}") from None
        self.port = self.server.port
        self._channels: dict[str, object] = {}
        self._tf = channels.FrameTransformChannel(self.prefix + "tf")
        self._image = channels.RawImageChannel(self.prefix + "camera/image")
        self.logged = 0

    def _channel(self, key: str, value):
        ch = self._channels.get(key)
        if ch is None:
            ch = self._channels[key] = self._fg.Channel(self.prefix + key, schema=type(value).json_schema())
        return ch

    def _stamp(self, t_ns: int):
        return self._msg.Timestamp(t_ns // 1_000_000_000, t_ns % 1_000_000_000)

    def _transform(self, child: str, t_ns: int, p, q) -> None:
        m = self._msg
        self._tf.log(m.FrameTransform(timestamp=self._stamp(t_ns), parent_frame_id="base", child_frame_id=child,
                                      translation=m.Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                                      rotation=m.Quaternion(w=float(q[0]), x=float(q[1]), y=float(q[2]),
                                                            z=float(q[3]))), log_time=int(t_ns))

    def log(self, key: str, value) -> None:
        """One decoded bus message (a pbvic message) received on ``key``."""
        ch = self._channel(key, value)
        ch.log(json.dumps(value.to_dict()).encode(), log_time=int(value.t_ns))
        if isinstance(value, Estimate):
            self._transform("object_estimate", value.t_ns, value.p, value.q)
        elif isinstance(value, SimTruth):
            self._transform("object_true", value.t_ns, value.p_obj, value.q_obj)
        self.logged += 1

    def log_frame(self, payload: bytes) -> None:
        """One camera frame (drivers/frames_codec.py layout) for Foxglove's image panel; a malformed or
        unsupported frame is skipped (the monitor counts it)."""
        from drivers import frames_codec  # the camera's wire layout

        d = frames_codec.decode(payload)
        if not d.ok:
            return
        code = frames_codec.HEADER.unpack_from(payload, 0)[8]
        enc = IMAGE_ENCODINGS.get((d.channels, code))
        if enc is None:
            return
        step = d.width * d.channels * frames_codec.DTYPES[code].itemsize
        self._image.log(self._msg.RawImage(timestamp=self._stamp(d.t_ns), frame_id="camera", width=d.width,
                                           height=d.height, encoding=enc, step=step,
                                           data=payload[frames_codec.HEADER_SIZE:]), log_time=int(d.t_ns))
        self.logged += 1

    def close(self) -> None:
        self.server.stop()
