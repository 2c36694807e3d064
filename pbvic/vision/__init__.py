"""Vision: camera model (this package's camera.py) and landmark detection (landmarks.py)."""

from .camera import R_MJ_TO_CV, CameraModel, camera_from_mujoco

__all__ = ["CameraModel", "camera_from_mujoco", "R_MJ_TO_CV"]
