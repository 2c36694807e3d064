"""MuJoCo world and simulated devices behind pbvic's interfaces (lockstep simulation backend)."""

from sim_backend.camera import TrueCamera, true_camera
from sim_backend.devices import SimArm, SimCamera, SimClock, SimForceTorque
from sim_backend.servo import JointServo, ServoConfig
from sim_backend.world import CameraConfig, CameraPlacement, FTConfig, SimWorld, WorldConfig

__all__ = [
    "WorldConfig",
    "CameraPlacement",
    "CameraConfig",
    "FTConfig",
    "ServoConfig",
    "SimWorld",
    "JointServo",
    "SimClock",
    "SimArm",
    "SimForceTorque",
    "SimCamera",
    "TrueCamera",
    "true_camera",
]
