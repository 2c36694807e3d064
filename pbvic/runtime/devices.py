"""The device registry: a device kind named in a deployment config → its driver class, imported only when
it is built (DESIGN.md "Composition": ``pbvic`` never imports ``drivers`` or ``sim_backend`` at module level).

``build_device("arm", section)`` makes the driver from its typed config section (pbvic.config.deployment):
the section's keys are the driver's keyword arguments; what the composition root adds (a Zenoh session for a
camera on the bus, the robot's name) comes as ``extra``. ``kind = "sim"`` devices live in a MuJoCo world the
lockstep runner owns; they are not built here.
"""

from __future__ import annotations

import importlib

from pbvic.config import ConfigError

__all__ = ["REGISTRY", "build_device", "driver_class"]

#: (role, kind) → "module:Class"
REGISTRY: dict[tuple[str, str], str] = {
    ("arm", "c4g"): "drivers.c4g:C4GArm",
    ("arm", "rsi"): "drivers.rsi:RSIArm",
    ("ft", "netft"): "drivers.netft:NetFTSensor",
    ("ft", "can_ft"): "drivers.can_ft:CanFTSensor",
    ("camera", "opencv"): "drivers.opencv_grabber:OpenCVGrabber",
    ("camera", "zenoh"): "drivers.zenoh_frames:ZenohFrameGrabber",
    # kind "zenoh" with payload = "features" (a smart camera's landmark points): see ZenohCameraConfig.driver_key
    ("camera", "zenoh_features"): "drivers.zenoh_frames:ZenohFeatureCamera",
}


def driver_class(role: str, kind: str):
    """The driver class of ``kind`` for ``role`` (imported now)."""
    try:
        target = REGISTRY[(role, kind)]
    except KeyError:
        known = sorted(k for r, k in REGISTRY if r == role)
        raise ConfigError(f"devices.{role}.kind: no driver for {kind!r} here (known: {', '.join(known)}; "
                          "'sim' devices run in the lockstep simulation)") from None
    module, _, name = target.partition(":")
    return getattr(importlib.import_module(module), name)


def build_device(role: str, section, **extra):
    """The driver for ``section`` (a device config with ``kind`` and the driver's keyword arguments), built
    but not configured. A driver that refuses its arguments is a :class:`ConfigError` naming the section."""
    cls = driver_class(role, section.driver_key())
    kwargs = section.driver_kwargs()
    kwargs.update(extra)
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"devices.{role} ({section.kind}): {exc}") from None
