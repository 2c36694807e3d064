"""Pinhole camera with OpenCV lens distortion (MATH.md §2.2–2.3), and the MuJoCo camera conversion.

Pixel coordinates follow OpenCV's pixel-index convention (the centre of the top-left pixel is (0, 0)).
``base_T_cam`` is the pose of the camera frame in the base frame with OpenCV axes: z forward (optical axis),
x right, y down in the image.

Public methods validate their inputs (shape, finiteness) and raise ``ValueError``; the ``_``-prefixed
kernels are the unchecked versions the estimator's step calls after validating once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from pbvic.spatial import quat_exp_unchecked, quat_to_rot_unchecked, as_vector

__all__ = ["CameraModel", "camera_from_mujoco", "R_MJ_TO_CV"]

#: MuJoCo camera axes (−z forward, +y up) → OpenCV axes (+z forward, +y down): R_cv = R_mj · diag(1,−1,−1)
R_MJ_TO_CV = np.diag([1.0, -1.0, -1.0])
R_MJ_TO_CV.setflags(write=False)


def _as_points(x, dim: int, name: str, allow_nan_rows: bool = False) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.ndim == 1 and a.shape == (dim,):
        a = a.reshape(1, dim)
    if a.ndim != 2 or a.shape[1] != dim:
        raise ValueError(f"{name}: expected an N×{dim} array, got shape {a.shape}")
    if allow_nan_rows:
        if np.isinf(a).any():
            raise ValueError(f"{name}: infinite values are not allowed (NaN rows mark points not seen)")
    elif not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: expected finite values")
    return a


def project_cam_unchecked(pc: np.ndarray, fx, fy, cx, cy, dist: np.ndarray, want_jac: bool):
    """Project camera-frame points ``pc`` (N×3). Returns ``uv`` (N×2) and, if asked, ``J_pix`` (N×2×3).

    Unchecked kernel: the caller guarantees z > 0 where it uses the result."""
    x, y, z = pc[:, 0], pc[:, 1], pc[:, 2]
    iz = 1.0 / z
    xn, yn = x * iz, y * iz
    k1, k2, p1, p2, k3 = dist
    n = pc.shape[0]
    uv = np.empty((n, 2))
    distorted = bool(k1 or k2 or p1 or p2 or k3)
    if distorted:
        r2 = xn * xn + yn * yn
        rho = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xy = xn * yn
        xd = xn * rho + 2.0 * p1 * xy + p2 * (r2 + 2.0 * xn * xn)
        yd = yn * rho + p1 * (r2 + 2.0 * yn * yn) + 2.0 * p2 * xy
    else:
        xd, yd = xn, yn
    uv[:, 0] = fx * xd + cx
    uv[:, 1] = fy * yd + cy
    if not want_jac:
        return uv, None
    # J_pix = diag(fx, fy) · D · [[1/z, 0, −x/z²], [0, 1/z, −y/z²]]
    if distorted:
        drho = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
        d00 = rho + 2.0 * xn * xn * drho + 2.0 * p1 * yn + 6.0 * p2 * xn
        d01 = 2.0 * xy * drho + 2.0 * p1 * xn + 2.0 * p2 * yn
        d11 = rho + 2.0 * yn * yn * drho + 6.0 * p1 * yn + 2.0 * p2 * xn
    else:
        d00 = d11 = 1.0
        d01 = 0.0
    J = np.empty((n, 2, 3))
    a0, a1 = fx * d00 * iz, fx * d01 * iz
    b0, b1 = fy * d01 * iz, fy * d11 * iz
    J[:, 0, 0] = a0
    J[:, 0, 1] = a1
    J[:, 0, 2] = -(a0 * xn + a1 * yn)
    J[:, 1, 0] = b0
    J[:, 1, 1] = b1
    J[:, 1, 2] = -(b0 * xn + b1 * yn)
    return uv, J


def _pinhole_screw_coeffs(R_cb: np.ndarray, fx: float, fy: float) -> np.ndarray:
    """4×24 constant of the vectorised pinhole point Jacobian (used by the estimator).

    For a landmark with camera-frame offset ``a = R_cᵀ R_o ^o p`` and normalised coordinates (x_n, y_n),
    the screw Jacobian row r (r = 0: u, 1: v) is ``(f_r/z) (U_r(a) + n_r V(a)) blkdiag(R_cᵀ, R_cᵀ)`` with
    ``U_0 = [1,0,0,0,a_z,−a_y]``, ``U_1 = [0,1,0,−a_z,0,a_x]``, ``V = [0,0,−1,−a_y,a_x,0]`` — all linear
    in ``[1, a_x, a_y, a_z]``. Columns: f_x [U_0 B | V B], f_y [U_1 B | V B], B = blkdiag(R_cᵀ, R_cᵀ)."""
    CU0 = np.zeros((4, 6)); CU0[0, 0] = 1.0; CU0[2, 5] = -1.0; CU0[3, 4] = 1.0  # noqa: E702
    CU1 = np.zeros((4, 6)); CU1[0, 1] = 1.0; CU1[1, 5] = 1.0; CU1[3, 3] = -1.0  # noqa: E702
    CV = np.zeros((4, 6)); CV[0, 2] = -1.0; CV[1, 4] = 1.0; CV[2, 3] = -1.0  # noqa: E702
    B = np.zeros((6, 6))
    B[:3, :3] = R_cb
    B[3:, 3:] = R_cb
    return np.hstack([fx * (CU0 @ B), fx * (CV @ B), fy * (CU1 @ B), fy * (CV @ B)])


@dataclass(frozen=True)
class CameraModel:
    """Calibrated camera: intrinsics (OpenCV pixel-index convention), distortion, image size, extrinsics.

    ``dist_coeffs`` is ``(k1, k2, p1, p2, k3)``; ``base_T_cam`` the 4×4 pose of the camera (OpenCV axes)
    in the base frame.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    base_T_cam: np.ndarray = field(default_factory=lambda: np.eye(4))
    dist_coeffs: tuple = (0.0, 0.0, 0.0, 0.0, 0.0)

    def __post_init__(self):
        for name in ("fx", "fy", "cx", "cy"):
            v = float(getattr(self, name))
            if not math.isfinite(v):
                raise ValueError(f"CameraModel.{name}: expected a finite number, got {v}")
            object.__setattr__(self, name, v)
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"CameraModel: focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        w, h = int(self.width), int(self.height)
        if w <= 0 or h <= 0 or w != self.width or h != self.height:
            raise ValueError(f"CameraModel: width/height must be positive integers, got {self.width}×{self.height}")
        object.__setattr__(self, "width", w)
        object.__setattr__(self, "height", h)
        d = as_vector(self.dist_coeffs, 5, "CameraModel.dist_coeffs (k1,k2,p1,p2,k3)")
        object.__setattr__(self, "dist_coeffs", tuple(float(v) for v in d))
        T = np.array(self.base_T_cam, dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"CameraModel.base_T_cam: expected a finite 4×4 transform, got shape {T.shape}")
        R = T[:3, :3]
        if np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0 or np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-12:
            raise ValueError("CameraModel.base_T_cam: the rotation block must be a proper rotation, last row [0,0,0,1]")
        T.setflags(write=False)
        object.__setattr__(self, "base_T_cam", T)
        # cached pieces for the kernels
        object.__setattr__(self, "_R_cb", np.ascontiguousarray(R.T))  # base → camera rotation R_cᵀ
        object.__setattr__(self, "_o_c", T[:3, 3].copy())
        object.__setattr__(self, "_dist", np.array(self.dist_coeffs))
        object.__setattr__(self, "_nodist", np.zeros(5))
        object.__setattr__(self, "_K", self.K)
        object.__setattr__(self, "_f", np.array([self.fx, self.fy]))
        object.__setattr__(self, "_c", np.array([self.cx, self.cy]))
        object.__setattr__(self, "_jac_C", _pinhole_screw_coeffs(R.T, self.fx, self.fy))

    # --- basic matrices ---------------------------------------------------------------------------------
    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist(self) -> np.ndarray:
        return np.array(self.dist_coeffs)

    @property
    def R_base_cam(self) -> np.ndarray:
        return self.base_T_cam[:3, :3]

    @property
    def p_base_cam(self) -> np.ndarray:
        return self.base_T_cam[:3, 3]

    # --- projection -------------------------------------------------------------------------------------
    def to_camera(self, p_base) -> np.ndarray:
        """Base-frame points (N×3) → camera-frame points (N×3)."""
        p = _as_points(p_base, 3, "to_camera p_base")
        return (p - self._o_c) @ self._R_cb.T

    def project(self, p_base, distort: bool = True) -> np.ndarray:
        """Pixel coordinates (N×2) of base-frame points (N×3). Points behind the camera raise ValueError."""
        pc = self.to_camera(p_base)
        if np.any(pc[:, 2] <= 1e-9):
            raise ValueError("project: a point lies behind or on the camera plane (z ≤ 0)")
        uv, _ = project_cam_unchecked(pc, self.fx, self.fy, self.cx, self.cy, self._dist if distort else self._nodist, False)
        return uv

    def project_with_jacobian(self, p_base, distort: bool = True):
        """``(uv N×2, J_pix N×2×3, p_cam N×3)``: ``J_pix = ∂uv/∂(^c p)`` (MATH §2.3, incl. the distortion matrix D).

        The derivative with respect to a base-frame point is ``J_pix @ R_cᵀ``."""
        pc = self.to_camera(p_base)
        if np.any(pc[:, 2] <= 1e-9):
            raise ValueError("project_with_jacobian: a point lies behind or on the camera plane (z ≤ 0)")
        uv, J = project_cam_unchecked(pc, self.fx, self.fy, self.cx, self.cy, self._dist if distort else self._nodist, True)
        return uv, J, pc

    def undistort_points(self, uv) -> np.ndarray:
        """Ideal pinhole pixels (N×2) of measured pixels: ``cv2.undistortPoints`` with ``P = K``.

        NaN rows (points not seen) stay NaN; infinite values raise ValueError."""
        a = _as_points(uv, 2, "undistort_points uv", allow_nan_rows=True)
        return self._undistort(a)

    def _undistort(self, a: np.ndarray) -> np.ndarray:
        if not any(self.dist_coeffs):
            return a.copy()
        if np.isfinite(a).all():  # the common case, without masks
            return cv2.undistortPoints(a.reshape(-1, 1, 2), self._K, self._dist, P=self._K).reshape(-1, 2)
        ok = np.isfinite(a).all(axis=1)
        out = np.full_like(a, np.nan)
        if ok.any():
            K = self.K
            und = cv2.undistortPoints(np.ascontiguousarray(a[ok]).reshape(-1, 1, 2), K, self._dist, P=K)
            out[ok] = und.reshape(-1, 2)
        return out

    def in_image(self, uv, margin: float = 0.0) -> np.ndarray:
        """Boolean mask of pixels inside the image shrunk by ``margin`` px (NaN rows are outside)."""
        a = _as_points(uv, 2, "in_image uv", allow_nan_rows=True)
        m = float(margin)
        if not math.isfinite(m):
            raise ValueError(f"in_image margin: expected a finite number, got {margin}")
        with np.errstate(invalid="ignore"):
            return (
                (a[:, 0] >= -0.5 + m) & (a[:, 0] <= self.width - 0.5 - m)
                & (a[:, 1] >= -0.5 + m) & (a[:, 1] <= self.height - 0.5 - m)
            )

    # --- calibration errors -----------------------------------------------------------------------------
    def perturbed(self, translation_m=(0.0, 0.0, 0.0), rotation_rad_vec=(0.0, 0.0, 0.0), focal_pct: float = 0.0) -> "CameraModel":
        """A copy carrying calibration errors: the camera position moved by ``translation_m`` (base frame),
        its orientation rotated by ``Exp(rotation_rad_vec)`` about the camera's own axes (``R ← R Exp(φ)``),
        both focal lengths scaled by ``1 + focal_pct/100``."""
        t = as_vector(translation_m, 3, "perturbed translation_m")
        phi = as_vector(rotation_rad_vec, 3, "perturbed rotation_rad_vec")
        f = float(focal_pct)
        if not math.isfinite(f) or f <= -100.0:
            raise ValueError(f"perturbed focal_pct: expected a finite number > −100, got {focal_pct}")
        T = np.array(self.base_T_cam)
        T[:3, :3] = T[:3, :3] @ quat_to_rot_unchecked(quat_exp_unchecked(phi))
        T[:3, 3] = T[:3, 3] + t
        s = 1.0 + f / 100.0
        return CameraModel(self.fx * s, self.fy * s, self.cx, self.cy, self.width, self.height, T, self.dist_coeffs)


def camera_from_mujoco(cam_pos_world, cam_xmat_world, fovy_deg: float, width: int, height: int,
                       base_T_world=None, dist_coeffs=(0.0, 0.0, 0.0, 0.0, 0.0)) -> CameraModel:
    """Camera model of a MuJoCo camera (``data.cam_xpos``, ``data.cam_xmat`` (9 or 3×3), ``model.cam_fovy`` in
    degrees). MuJoCo's intrinsics are ``fx = fy = (H/2)/tan(fovy/2)`` with the principal point at ``(W/2, H/2)``
    in continuous pixel coordinates, i.e. ``W/2 − 0.5, H/2 − 0.5`` in OpenCV's pixel-index convention; its
    camera looks along −z with +y up, so ``R_cv = R_mj · diag(1, −1, −1)``. ``base_T_world`` (default
    identity) re-expresses the pose in the robot base frame."""
    p = as_vector(cam_pos_world, 3, "camera_from_mujoco cam_pos_world")
    R = np.asarray(cam_xmat_world, dtype=float)
    if R.shape == (9,):
        R = R.reshape(3, 3)  # MuJoCo stores xmat row-major
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise ValueError(f"camera_from_mujoco cam_xmat_world: expected a finite 3×3 (or 9-vector), got shape {R.shape}")
    fovy = float(fovy_deg)
    if not (math.isfinite(fovy) and 0.0 < fovy < 180.0):
        raise ValueError(f"camera_from_mujoco fovy_deg: expected 0 < fovy < 180 degrees, got {fovy_deg}")
    f = 0.5 * height / math.tan(math.radians(fovy) / 2.0)
    world_T_cam = np.eye(4)
    world_T_cam[:3, :3] = R @ R_MJ_TO_CV
    world_T_cam[:3, 3] = p
    if base_T_world is not None:
        Tb = np.asarray(base_T_world, dtype=float)
        if Tb.shape != (4, 4) or not np.all(np.isfinite(Tb)):
            raise ValueError("camera_from_mujoco base_T_world: expected a finite 4×4 transform")
        world_T_cam = Tb @ world_T_cam
    return CameraModel(f, f, width / 2.0 - 0.5, height / 2.0 - 0.5, width, height, world_T_cam, dist_coeffs)
