"""MuJoCo world and simulated devices behind pbvic's interfaces (lockstep simulation backend).

Offscreen rendering needs ``MUJOCO_GL`` set before MuJoCo is first imported: default ``egl`` (Mesa's
software EGL works headless); set it yourself to override.
"""

import os as _os

_os.environ.setdefault("MUJOCO_GL", "egl")

from sim_backend.camera import TrueCamera, true_camera
from sim_backend.devices import SimArm, SimCamera, SimClock, SimForceTorque, make_devices
from sim_backend.servo import JointServo, ServoConfig
from sim_backend.world import Backdrop, CalibrationTarget, CameraConfig, CameraPlacement, FTConfig, SimWorld, WorldConfig

__all__ = [
    "WorldConfig",
    "CameraPlacement",
    "Backdrop",
    "CalibrationTarget",
    "CameraConfig",
    "FTConfig",
    "ServoConfig",
    "SimWorld",
    "JointServo",
    "SimClock",
    "SimArm",
    "SimForceTorque",
    "SimCamera",
    "make_devices",
    "TrueCamera",
    "true_camera",
]
