"""The TRUE camera of the simulated world in OpenCV convention (intrinsics, extrinsics, projection).

From the MuJoCo camera (``fovy``, image ``W×H``, pose ``R_mj``, ``p``):

* ``fx = fy = (H/2)/tan(fovy/2)``, ``cx = W/2 − 0.5``, ``cy = H/2 − 0.5`` (OpenCV pixel-index convention:
  pixel (0, 0)'s centre is at (0, 0); MuJoCo's continuous image coordinates minus 0.5);
* ``base_T_cam``: OpenCV axes (x right, y down, z forward): ``R_cv = R_mj · diag(1, −1, −1)`` (MuJoCo's
  camera looks along its −z with +y up).

Plain numpy; the estimator's calibrated model (pbvic/vision/camera.py) is built from these by the
integrator, possibly perturbed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

__all__ = ["TrueCamera", "true_camera", "MJ_TO_CV"]

MJ_TO_CV = np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class TrueCamera:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    #: 4×4 pose of the OpenCV camera frame in base
    base_T_cam: np.ndarray

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def R_base_cam(self) -> np.ndarray:
        return self.base_T_cam[:3, :3]

    @property
    def p_base_cam(self) -> np.ndarray:
        return self.base_T_cam[:3, 3]

    def to_camera(self, points_base) -> np.ndarray:
        """Points (N×3, base) in the OpenCV camera frame."""
        P = np.atleast_2d(np.asarray(points_base, dtype=float))
        return (P - self.p_base_cam) @ self.R_base_cam

    def project_true(self, points_base) -> np.ndarray:
        """Pixel coordinates (N×2, OpenCV pixel-index convention) of base-frame points; NaN rows for
        points at or behind the camera plane. (Visibility inside the image is not checked here.)"""
        Pc = self.to_camera(points_base)
        ok = Pc[:, 2] > 1e-9
        if np.count_nonzero(ok) == len(ok):  # every point in front (the usual case): no boolean indexing
            uv = np.empty((Pc.shape[0], 2))
            uv[:, 0] = self.fx * Pc[:, 0] / Pc[:, 2] + self.cx
            uv[:, 1] = self.fy * Pc[:, 1] / Pc[:, 2] + self.cy
            return uv
        uv = np.full((Pc.shape[0], 2), np.nan)
        uv[ok, 0] = self.fx * Pc[ok, 0] / Pc[ok, 2] + self.cx
        uv[ok, 1] = self.fy * Pc[ok, 1] / Pc[ok, 2] + self.cy
        return uv

    def in_image(self, uv: np.ndarray) -> np.ndarray:
        """Mask of pixel coordinates inside the image (pixel-index convention: −0.5 … W−0.5)."""
        u, v = uv[:, 0], uv[:, 1]
        with np.errstate(invalid="ignore"):
            return (u >= -0.5) & (u <= self.width - 0.5) & (v >= -0.5) & (v <= self.height - 0.5)


def true_camera(m: mujoco.MjModel, d: mujoco.MjData, cam_id: int, width: int, height: int) -> TrueCamera:
    """The true camera of a compiled model (``mj_kinematics`` must have run on ``d``)."""
    fovy = math.radians(float(m.cam_fovy[cam_id]))
    f = 0.5 * height / math.tan(0.5 * fovy)
    R_mj = np.array(d.cam_xmat[cam_id], dtype=float).reshape(3, 3)
    T = np.eye(4)
    T[:3, :3] = R_mj @ MJ_TO_CV
    T[:3, 3] = d.cam_xpos[cam_id]
    T.setflags(write=False)
    return TrueCamera(int(width), int(height), f, f, 0.5 * width - 0.5, 0.5 * height - 0.5, T)
