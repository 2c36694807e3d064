"""Measurement models of the object-pose EKF and their analytic screw Jacobians (MATH.md §2–§4).

Every Jacobian ``J^ν`` is the derivative with respect to ``δx = [δo; δθ]`` with the global perturbation
``o ← o + δo``, ``R_o ← Exp(δθ) R_o`` (MATH §0.2). The paper's 7-parameter Jacobian is ``J = J^ν L(Q)``
(:func:`seven_param`).

Public functions take the pose as ``(o, q)`` (q = [w,x,y,z]) and validate; the ``_``-prefixed kernels take
``(o, R)`` unchecked and are what the EKF step calls.

Models:
  (a) image points, fixed camera:            :func:`image_points`  (distorted, or pinhole on undistorted points)
  (b) force direction n_h = R_o ^o n(^o p_q): :func:`force_normal`
  (c) the paper's δ_hq ("paper" contact model, MATH §4.1): :func:`paper_dhq`, value :func:`paper_dhq_value`
  (d) the contact-constraint pseudo-measurement ("constraint", the default, §4.2): :func:`contact_constraint`
"""

from __future__ import annotations

import numpy as np

from pbvic.spatial import L_matrix, as_quat, quat_to_rot_unchecked, skew_unchecked, as_vector
from pbvic.vision.camera import CameraModel, project_cam_unchecked

from .surfaces import Surface

__all__ = [
    "image_points",
    "force_normal",
    "contact_constraint",
    "paper_dhq",
    "paper_dhq_value",
    "seven_param",
]


# --- kernels ------------------------------------------------------------------------------------------


_HOMOG_CACHE: dict = {}


def _homog(lm_o: np.ndarray) -> np.ndarray:
    """``[1, ^o p_j]`` rows of a landmark array (cached per array: the layout is fixed per filter)."""
    key = id(lm_o)
    h = _HOMOG_CACHE.get(key)
    if h is None or h[0] is not lm_o:
        if len(_HOMOG_CACHE) > 32:
            _HOMOG_CACHE.clear()
        arr = np.hstack([np.ones((lm_o.shape[0], 1)), lm_o])
        _HOMOG_CACHE[key] = h = (lm_o, arr)
    return h[1]


def image_points_unchecked(o, R, lm_o, cam: CameraModel, distort: bool):
    """uv (N×2), J^ν (N×2×6), camera-frame depth z (N). Rows with z ≤ 0 are garbage; the caller masks them."""
    n = lm_o.shape[0]
    if not distort or not any(cam.dist_coeffs):
        # pinhole fast path (few numpy calls: the estimator's step lives on this). One product gives the
        # camera-frame points and the 24 coefficients of the Jacobian rows (see _pinhole_screw_coeffs).
        RcT = (cam._R_cb @ R).T
        G = np.empty((4, 27))
        G[0, :3] = cam._R_cb @ (o - cam._o_c)
        G[1:, :3] = RcT
        G[0, 3:] = cam._jac_C[0]
        G[1:, 3:] = RcT @ cam._jac_C[1:]
        Y = _homog(lm_o) @ G
        z = Y[:, 2]
        iz = 1.0 / np.maximum(z, 1e-9)  # keep finite; the caller masks z ≤ z_min
        xy = Y[:, :2] * iz[:, None]
        uv = xy * cam._f + cam._c
        W = Y[:, 3:].reshape(n, 2, 12)  # the focal lengths are folded into the coefficients
        J = (W[:, :, :6] + xy[:, :, None] * W[:, :, 6:]) * iz[:, None, None]
        return uv, J, z
    a = lm_o @ R.T  # R_o ^o p_j
    pc = (a + (o - cam._o_c)) @ cam._R_cb.T
    z = pc[:, 2].copy()
    pc[:, 2] = np.where(z > 1e-9, z, 1.0)
    J = np.empty((n, 2, 6))
    M = J[:, :, :3]  # ∂uv/∂p_base = J_pix R_cᵀ
    uv, Jpix = project_cam_unchecked(pc, cam.fx, cam.fy, cam.cx, cam.cy, cam._dist, True)
    np.matmul(Jpix, cam._R_cb, out=M)
    # rows of −M S(a): for a row m, −mᵀS(a) = (a × m)ᵀ
    ax, ay, az = a[:, 0:1], a[:, 1:2], a[:, 2:3]
    mx, my, mz = M[:, :, 0], M[:, :, 1], M[:, :, 2]
    J[:, :, 3] = ay * mz - az * my
    J[:, :, 4] = az * mx - ax * mz
    J[:, :, 5] = ax * my - ay * mx
    return uv, J, z


def _cross3(a, b) -> np.ndarray:
    ax, ay, az = a
    bx, by, bz = b
    return np.array([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx])


def force_normal_unchecked(o, R, p_q, surf: Surface):
    """n_h (3) and J^ν_h (3×6) = −[N, S(n_h) − N S(p_q − o)]; also returns r = p_q − o and N (base)."""
    r = p_q - o
    p_o = R.T @ r
    n_o, N_o = surf._normal_and_N(p_o)
    n = R @ n_o
    J = np.empty((3, 6))
    Sn = skew_unchecked(n)
    if surf.flat:
        J[:, :3] = 0.0
        J[:, 3:] = -Sn
        N = None
    else:
        N = R @ N_o @ R.T
        J[:, :3] = -N
        J[:, 3:] = N @ skew_unchecked(r) - Sn
    return n, J, r, N


def constraint_row_unchecked(n, r):
    """J^ν_c = n_hᵀ [−I₃, S(p_q − o)]  (nᵀS(r) = (n × r)ᵀ)."""
    J = np.empty(6)
    J[:3] = -n
    J[3:] = _cross3(n, r)
    return J


# --- public, validated --------------------------------------------------------------------------------


def _pose(o, q):
    o = as_vector(o, 3, "object position o")
    q = as_quat(q, "object quaternion q")
    q = q / np.sqrt(q @ q)  # always evaluate models at Q/|Q| (MATH §1.3 pitfall)
    return o, quat_to_rot_unchecked(q), q


def image_points(o, q, landmarks_o, camera: CameraModel, distort: bool = True):
    """Predicted pixels of the landmarks and their screw Jacobians (MATH §2.3).

    ``distort=True``: the full model with the camera's distortion, to compare with raw detections.
    ``distort=False``: pure pinhole, to compare with points undistorted by ``camera.undistort_points``.
    Returns ``(uv N×2, J N×2×6, depth N)``; ``J[j] = J_pix(^c p_j) R_cᵀ [I₃, −S(R_o ^o p_j)]``."""
    o, R, _ = _pose(o, q)
    lm = np.asarray(landmarks_o, dtype=float)
    if lm.ndim != 2 or lm.shape[1] != 3 or not np.all(np.isfinite(lm)):
        raise ValueError(f"landmarks_o: expected a finite N×3 array, got shape {lm.shape}")
    if not isinstance(camera, CameraModel):
        raise ValueError("camera: expected a CameraModel")
    uv, J, z = image_points_unchecked(o, R, lm, camera, bool(distort))
    if np.any(z <= 1e-9):
        raise ValueError("image_points: a landmark lies behind the camera")
    return uv, J, z


def force_normal(o, q, p_q, surface: Surface):
    """``n_h = R_o ^o n(^o p_q)`` and ``J^ν_h = −[N, S(n_h) − N S(p_q − o_o)]`` (MATH §3.2–3.3)."""
    o, R, _ = _pose(o, q)
    p_q = as_vector(p_q, 3, "tip point p_q")
    surface._checked(R.T @ (p_q - o), "force_normal: tip point in the object frame")
    n, J, _, _ = force_normal_unchecked(o, R, p_q, surface)
    return n, J


def contact_constraint(o, q, p_q, surface: Surface):
    """The contact-constraint pseudo-measurement (MATH §4.2, the default contact model).

    Returns ``(g_c, J^ν_c)`` with ``g_c = φ(^o p_q)/‖∇φ(^o p_q)‖`` (compare with the value ``r_s``) and
    ``J^ν_c = n_hᵀ[−I₃, S(p_q − o_o)]`` (exact for plane and sphere, valid on the surface in general)."""
    o, R, _ = _pose(o, q)
    p_q = as_vector(p_q, 3, "tip point p_q")
    p_o = surface._checked(R.T @ (p_q - o), "contact_constraint: tip point in the object frame")
    g = float(surface._signed_distance(p_o))
    n = R @ surface._normal(p_o)
    return g, constraint_row_unchecked(n, p_q - o)


def _paper_dhq(o, R, p_q, surf: Surface, r_s: float):
    n, Jh, r, _ = force_normal_unchecked(o, R, p_q, surf)
    # eq. 26 in screw form: p_qᵀ J^ν_h + n_hᵀ Λ(p_q − o_o), Λ(r) = [I, −S(r)], nᵀ(−S(r)) = (r × n)ᵀ
    J = p_q @ Jh
    J[:3] += n
    J[3:] += _cross3(r, n)
    return float(n @ o) + r_s, J, n, Jh


def paper_dhq(o, q, p_q, surface: Surface, r_s: float = 0.0):
    """The paper's δ_hq ("paper" contact model, MATH §4.1), with the CORRECT prediction ``n̂ᵀ ô_o + r_s``
    and the eq. 26 Jacobian ``p_qᵀ J^ν_h + n_hᵀ Λ(p_q − o_o)``. Compare with :func:`paper_dhq_value`.

    For the plane (and a sphere centred at the object origin) the Jacobian is exactly that of ``n(Q)ᵀo``;
    for general surfaces it is not the Jacobian of any of the two candidates (MATH §4.1, erratum 4)."""
    o, R, _ = _pose(o, q)
    p_q = as_vector(p_q, 3, "tip point p_q")
    surface._checked(R.T @ (p_q - o), "paper_dhq: tip point in the object frame")
    r_s = float(r_s)
    if not np.isfinite(r_s):
        raise ValueError("paper_dhq r_s: expected a finite number")
    g, J, _, _ = _paper_dhq(o, R, p_q, surface, r_s)
    return g, J


def paper_dhq_value(n_h_meas, p_q) -> float:
    """Measured value of the paper's δ_hq: ``ζ = n_h,measᵀ p_q`` (it reuses the noisy normal: MATH §4.2)."""
    return float(as_vector(n_h_meas, 3, "n_h_meas") @ as_vector(p_q, 3, "p_q"))


def seven_param(J_nu, q) -> np.ndarray:
    """The paper's 7-parameter Jacobian ``J = J^ν L(x_o)`` (…×6 → …×7; works on stacks, e.g. N×2×6)."""
    J = np.asarray(J_nu, dtype=float)
    if J.shape[-1] != 6 or not np.all(np.isfinite(J)):
        raise ValueError(f"seven_param J_nu: expected finite …×6, got shape {J.shape}")
    return J @ L_matrix(q)
