"""Names and JSON schemas of what recordings hold.

A live recording (``pbvic record``) has one channel per bus key, its topic the full Zenoh key
``pbvic/<robot>/<key>`` and its schema the message type's (``pbvic.ArmState``, ``pbvic.Estimate``, …,
:func:`pbvic.wire.messages.json_schema`); camera images, on request, are ``foxglove.RawImage``. A
``pbvic sim`` recording has per experiment ``<scenario>/<experiment>/control`` (1 kHz, ``pbvic.sim.Control``),
``…/estimate`` (per frame, ``pbvic.sim.Estimate``) and ``…/run`` (one message at log time 0,
``pbvic.sim.Run``: what a plot needs to label the run and draw the expected force).
"""

from __future__ import annotations

from pbvic.wire import messages as m

__all__ = ["BUS_KEYS", "bus_topic", "split_bus_topic", "SIM_CONTROL", "SIM_ESTIMATE", "SIM_RUN", "RAW_IMAGE",
           "IMAGE_KEY", "IMAGE_ENCODINGS"]

#: the runtime's key space (relative to ``pbvic/<robot>/``) and the message type on each key
BUS_KEYS: dict[str, type] = {
    "arm/state": m.ArmState,
    "ft/wrench": m.WrenchSample,
    "arm/command": m.JointCommand,
    "control/rows": m.ControlRows,
    "control/status": m.ControlStatus,
    "estimator/pose": m.Estimate,
    "camera/features": m.Features,
    "timing/control": m.Timing,
    "timing/estimation": m.Timing,
    "sim/truth": m.SimTruth,
}
#: camera images (drivers/frames_codec.py layout): large, recorded only on request
IMAGE_KEY = "camera/frame"
#: frames_codec (channels, dtype code) -> Foxglove RawImage encoding (other layouts are not recorded)
IMAGE_ENCODINGS = {(1, 1): "mono8", (3, 1): "bgr8", (4, 1): "bgra8", (1, 2): "mono16", (1, 3): "32FC1"}


def bus_topic(robot: str, key: str) -> str:
    """The recording topic of a bus key: the full Zenoh key."""
    return f"pbvic/{robot}/{key}"


def split_bus_topic(topic: str) -> tuple[str, str] | None:
    """``(robot, key)`` of a live recording's topic, or ``None`` for another topic."""
    parts = topic.split("/", 2)
    if len(parts) == 3 and parts[0] == "pbvic" and parts[1] and parts[2]:
        return parts[1], parts[2]
    return None


def vec_schema(n: int, desc: str) -> dict:
    return {"type": "array", "items": {"type": "number"}, "minItems": n, "maxItems": n, "description": desc}


SIM_CONTROL = {
    "title": "pbvic.sim.Control",
    "description": "one control tick of a lockstep simulation (log time: simulated time)",
    "type": "object",
    "properties": {
        "phase": {"type": "string", "enum": list(m.PHASES)},
        "q": {"type": "array", "items": {"type": "number"}, "description": "joint positions [rad]"},
        "f_sensor": vec_schema(3, "force in the sensor frame, tared and gravity-compensated [N]"),
        "m_sensor": vec_schema(3, "moment in the sensor frame, tared and gravity-compensated [N·m]"),
        "f_contact_true": vec_schema(3, "true contact force, environment on the robot, base frame [N]"),
        "n_true": vec_schema(3, "true outward surface normal under the tip, base frame"),
    },
    "required": ["phase", "q", "f_sensor", "m_sensor", "f_contact_true", "n_true"],
}

SIM_ESTIMATE = {
    "title": "pbvic.sim.Estimate",
    "description": "the object estimate of one camera frame against ground truth (log time: exposure)",
    "type": "object",
    "properties": {
        "o": vec_schema(3, "estimated object origin, base frame [m]"),
        "q": vec_schema(4, "estimated object orientation [w, x, y, z]"),
        "o_true": vec_schema(3, "true object origin [m]"),
        "q_true": vec_schema(4, "true object orientation [w, x, y, z]"),
        "offset_error_m": {"type": "number", "description": "estimated surface along the true normal [m]"},
        "normal_error_rad": {"type": "number", "description": "angle between estimated and true normal [rad]"},
    },
    "required": ["o", "q", "o_true", "q_true", "offset_error_m", "normal_error_rad"],
}

SIM_RUN = {
    "title": "pbvic.sim.Run",
    "description": "what one experiment of a lockstep simulation was (one message, log time 0)",
    "type": "object",
    "properties": {
        "name": {"type": "string"},
        "scenario": {"type": "string"},
        "measurements": {"type": "array", "items": {"type": "string"}},
        "contact_model": {"type": "string"},
        "force_expected_N": {"type": "number", "description": "the press's expected steady force [N]"},
        "hold_window_s": vec_schema(2, "the last second of the hold [s]"),
        "hold_start_s": {"type": ["number", "null"], "description": "when the hold began [s]; null: never"},
        "stable": {"type": "boolean"},
        "unstable_reason": {"type": "string"},
    },
    "required": ["name", "scenario", "measurements", "force_expected_N"],
}

RAW_IMAGE = {
    "title": "foxglove.RawImage",
    "description": "a camera frame (Foxglove's RawImage; timestamp: the exposure on the monotonic clock)",
    "type": "object",
    "properties": {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer", "minimum": 0},
                                                       "nsec": {"type": "integer", "minimum": 0}}},
        "frame_id": {"type": "string"},
        "width": {"type": "integer", "minimum": 1},
        "height": {"type": "integer", "minimum": 1},
        "encoding": {"type": "string"},
        "step": {"type": "integer", "minimum": 1, "description": "bytes per row"},
        "data": {"type": "string", "contentEncoding": "base64"},
        "seq": {"type": "integer", "minimum": 0, "description": "the camera's frame counter"},
    },
    "required": ["timestamp", "frame_id", "width", "height", "encoding", "step", "data"],
}
