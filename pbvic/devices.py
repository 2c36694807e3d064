"""The device registry: a device kind named in a deployment config → its driver class, imported only when
it is built (DESIGN.md "Composition": ``pbvic`` never imports ``drivers`` or ``sim_backend`` at module level).

``build_device("arm", section)`` makes the driver from its typed config section (pbvic.config.deployment):
the section's keys are the driver's keyword arguments; what the composition root adds (a Zenoh session for a
camera on the bus, the robot's name; for ``kind = "sim"`` the MuJoCo world the lockstep runner owns, its
simulated clock and the device's part of the world's config) comes as ``extra``. The deployment schema
accepts only the kinds listed here.
"""

from __future__ import annotations

import importlib

from pbvic.config.base import ConfigError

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
    # the lockstep simulation's devices: built with extra world=, clock= (and cfg= for the F/T and camera)
    ("arm", "sim"): "sim_backend.devices:SimArm",
    ("ft", "sim"): "sim_backend.devices:SimForceTorque",
    ("camera", "sim"): "sim_backend.devices:SimCamera",
}


def driver_class(role: str, kind: str):
    """The driver class of ``kind`` for ``role`` (imported now)."""
    try:
        target = REGISTRY[(role, kind)]
    except KeyError:
        known = sorted(k for r, k in REGISTRY if r == role)
        raise ConfigError(f"devices.{role}.kind: no driver for {kind!r} here (known: {', '.join(known)})") from None
    module, _, name = target.partition(":")
    return getattr(importlib.import_module(module), name)


def build_device(role: str, section, **extra):
    """The driver for ``section`` (a device config with ``kind`` and the driver's keyword arguments), built
    but not configured. A driver that refuses its arguments is a :class:`ConfigError` naming the section."""
    if section.kind == "sim" and "world" not in extra:
        real = ", ".join(sorted(k for r, k in REGISTRY if r == role and k not in ("sim", "zenoh_features")))
        raise ConfigError(f"devices.{role}.kind: 'sim' is a device of the lockstep simulation's world (pbvic sim); "
                          f"here it needs a device with a driver ({real})")
    cls = driver_class(role, section.driver_key())
    kwargs = section.driver_kwargs()
    kwargs.update(extra)
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"devices.{role} ({section.kind}): {exc}") from None
