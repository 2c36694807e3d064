"""Spatial math: unit quaternions (scalar first, Hamilton product, active rotation), skew, E, Λ, Γ, L.

Conventions (DESIGN.md, MATH.md §0.2): ``q = [w, x, y, z]``; ``R(q) = (η² − εᵀε) I + 2 εεᵀ + 2η S(ε)``;
``Exp(φ)`` maps a rotation vector to a quaternion; Pinocchio and SciPy store ``(x, y, z, w)`` and are
converted only through :func:`to_xyzw` / :func:`from_xyzw`.

Every public function checks shape and finiteness and raises ``ValueError`` with a clear message. The
few kernels the 1 kHz tick needs have unchecked twins, public but outside ``__all__``: ``*_unchecked`` on numpy
arrays, ``*_floats`` on float tuples (one quaternion-from-rotation, :func:`rot_to_quat_floats`, and one slerp,
:func:`quat_slerp_floats`, for all of pbvic); callers on the hot path validate their inputs once at the
boundary and then use those.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "skew",
    "quat_mul",
    "quat_conj",
    "quat_normalize",
    "quat_to_rot",
    "rot_to_quat",
    "quat_exp",
    "quat_log",
    "quat_slerp",
    "quat_hemisphere",
    "quat_angle",
    "rot_exp",
    "rot_log",
    "E_matrix",
    "E_omega",
    "Lambda",
    "Gamma",
    "L_matrix",
    "to_xyzw",
    "from_xyzw",
    "rpy_to_rot",
    "make_T",
    "inv_T",
    "as_vector",
]

_I3 = np.eye(3)


def as_vector(x, n: int, name: str = "value") -> np.ndarray:
    """Return ``x`` as a finite float vector of length ``n`` or raise ``ValueError`` naming it."""
    a = np.asarray(x, dtype=float)
    if a.shape != (n,):
        raise ValueError(f"{name}: expected a vector of shape ({n},), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: expected finite values, got {a.tolist()}")
    return a


def _as_matrix(x, shape: tuple[int, int], name: str) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.shape != shape:
        raise ValueError(f"{name}: expected a matrix of shape {shape}, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: expected finite values")
    return a


def _as_scalar(x, name: str) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float, np.integer, np.floating)):
        if not (isinstance(x, np.ndarray) and x.shape == ()):
            raise ValueError(f"{name}: expected a finite number, got {x!r}")
    v = float(x)
    if not math.isfinite(v):
        raise ValueError(f"{name}: expected a finite number, got {v}")
    return v


def as_quat(q, name: str = "quaternion") -> np.ndarray:
    a = as_vector(q, 4, name)
    n = math.sqrt(float(a @ a))
    if n < 1e-9:
        raise ValueError(f"{name}: a unit quaternion cannot be zero, got {a.tolist()}")
    return a


# --- skew and the paper's block matrices -------------------------------------------------------------


def skew_unchecked(a: np.ndarray) -> np.ndarray:
    x, y, z = a
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def skew(a) -> np.ndarray:
    """``S(a)`` with ``S(a) b = a × b``."""
    return skew_unchecked(as_vector(a, 3, "skew argument"))


def E_matrix(eta: float, eps) -> np.ndarray:
    """``E(η, ε) = η I − S(ε)`` (MATH §1.3, §6.2)."""
    eta = _as_scalar(eta, "E_matrix eta")
    return eta * _I3 - skew_unchecked(as_vector(eps, 3, "E_matrix eps"))


def E_omega(q) -> np.ndarray:
    """3×4 ``E_ω(Q) = [−ε, ηI + S(ε)]``: ``ω = 2 E_ω Q̇`` and ``Q̇ = ½ E_ωᵀ ω`` for base-frame ω."""
    q = quat_normalize(q)
    out = np.empty((3, 4))
    out[:, 0] = -q[1:]
    out[:, 1:] = q[0] * _I3 + skew_unchecked(q[1:])
    return out


def Lambda(p) -> np.ndarray:
    """``Λ(p) = [I₃, −S(p)]`` (3×6)."""
    out = np.zeros((3, 6))
    out[:, :3] = _I3
    out[:, 3:] = -skew(p)
    return out


def Gamma(p) -> np.ndarray:
    """``Γ(p) = [[I₃, −S(p)], [O₃, I₃]]`` (6×6)."""
    out = np.eye(6)
    out[:3, 3:] = -skew(p)
    return out


def L_matrix(q) -> np.ndarray:
    """6×7 ``L(x_o) = blkdiag(I₃, 2 E_ω(Q))`` mapping ``[ȯ; Q̇]`` to the screw ``[ȯ; ω]``."""
    out = np.zeros((6, 7))
    out[:3, :3] = _I3
    out[3:, 3:] = 2.0 * E_omega(q)
    return out


# --- quaternions --------------------------------------------------------------------------------------


def quat_mul_unchecked(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return np.array(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ]
    )


def quat_mul(p, q) -> np.ndarray:
    """Hamilton product ``p ⊗ q``; ``R(p ⊗ q) = R(p) R(q)``. Any quaternions (pure ones too, e.g. ``(0, ω)``)."""
    return quat_mul_unchecked(as_vector(p, 4, "quat_mul p"), as_vector(q, 4, "quat_mul q"))


def quat_conj(q) -> np.ndarray:
    """Conjugate ``{η, −ε}``, the inverse of a unit quaternion."""
    q = as_quat(q, "quat_conj q")
    return np.array([q[0], -q[1], -q[2], -q[3]])


def quat_normalize(q) -> np.ndarray:
    q = as_quat(q, "quat_normalize q")
    return q / math.sqrt(float(q @ q))


def quat_to_rot_unchecked(q: np.ndarray) -> np.ndarray:
    # an array's components as Python floats: the same IEEE products as numpy's scalars, several times cheaper
    w, x, y, z = q.tolist() if type(q) is np.ndarray else q
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    return np.array(
        [
            [1.0 - 2.0 * (yy + zz), 2.0 * (xy - wz), 2.0 * (xz + wy)],
            [2.0 * (xy + wz), 1.0 - 2.0 * (xx + zz), 2.0 * (yz - wx)],
            [2.0 * (xz - wy), 2.0 * (yz + wx), 1.0 - 2.0 * (xx + yy)],
        ]
    )


def quat_to_rot(q) -> np.ndarray:
    """Rotation matrix of a unit quaternion (normalised first, MATH §1.3 pitfall)."""
    return quat_to_rot_unchecked(quat_normalize(q))


def rot_to_quat_floats(R) -> tuple[float, float, float, float]:
    """Unit quaternion ``(w, x, y, z)`` (``w ≥ 0``) of a 3×3 rotation given as nested lists (``R.tolist()``), as
    floats: the one quaternion-from-rotation of pbvic (Shepperd's method: the largest of the four squared
    components for conditioning), unchecked, for the hot paths."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R
    tr = r00 + r11 + r22
    if tr > r00 and tr > r11 and tr > r22:
        s = 2.0 * math.sqrt(1.0 + tr)
        w, x, y, z = 0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s
    elif r00 >= r11 and r00 >= r22:
        s = 2.0 * math.sqrt(max(1.0 + r00 - r11 - r22, 1e-300))
        w, x, y, z = (r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s
    elif r11 >= r22:
        s = 2.0 * math.sqrt(max(1.0 + r11 - r00 - r22, 1e-300))
        w, x, y, z = (r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s
    else:
        s = 2.0 * math.sqrt(max(1.0 + r22 - r00 - r11, 1e-300))
        w, x, y, z = (r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    n = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
    return w * n, x * n, y * n, z * n


def rot_to_quat_unchecked(R: np.ndarray) -> np.ndarray:
    """:func:`rot_to_quat_floats` of a numpy rotation, as an array (no check that ``R`` is a rotation)."""
    return np.array(rot_to_quat_floats(R.tolist()))


def rot_to_quat(R) -> np.ndarray:
    """Unit quaternion (with ``η ≥ 0``) of a rotation matrix; rejects matrices that are not rotations."""
    R = _as_matrix(R, (3, 3), "rot_to_quat R")
    if np.abs(R.T @ R - _I3).max() > 1e-6 or np.linalg.det(R) < 0.0:
        raise ValueError("rot_to_quat R: expected a proper rotation matrix (RᵀR = I, det R = +1)")
    return rot_to_quat_unchecked(R)


def quat_exp_unchecked(phi: np.ndarray) -> np.ndarray:
    th = math.sqrt(float(phi @ phi))
    if th < 1e-8:
        # second-order series keeps the result unit to machine precision
        return np.array([1.0 - th * th / 8.0, 0.5 * phi[0], 0.5 * phi[1], 0.5 * phi[2]])
    s = math.sin(0.5 * th) / th
    return np.array([math.cos(0.5 * th), s * phi[0], s * phi[1], s * phi[2]])


def quat_exp(phi) -> np.ndarray:
    """``Exp(φ) = {cos(|φ|/2), sin(|φ|/2) φ/|φ|}``."""
    return quat_exp_unchecked(as_vector(phi, 3, "quat_exp phi"))


def quat_log_unchecked(q: np.ndarray) -> np.ndarray:
    if q[0] < 0.0:
        q = -q  # shortest rotation: angle in [0, π]
    v = q[1:]
    nv = math.sqrt(float(v @ v))
    if nv < 1e-12:
        return 2.0 * v / max(q[0], 1e-300)
    return (2.0 * math.atan2(nv, q[0]) / nv) * v


def quat_log(q) -> np.ndarray:
    """Rotation vector ``φ`` with ``Exp(φ) = ±q`` and ``|φ| ≤ π``."""
    return quat_log_unchecked(quat_normalize(q))


def quat_angle(q) -> float:
    """Rotation angle in ``[0, π]`` of a quaternion."""
    q = quat_normalize(q)
    return 2.0 * math.atan2(math.sqrt(float(q[1:] @ q[1:])), abs(q[0]))


def quat_hemisphere(q, ref) -> np.ndarray:
    """Return ``q`` or ``−q``, whichever lies in the hemisphere of ``ref`` (``q·ref ≥ 0``)."""
    q = as_quat(q, "quat_hemisphere q")
    ref = as_quat(ref, "quat_hemisphere ref")
    return q if float(q @ ref) >= 0.0 else -q


def quat_slerp(q0, q1, t: float) -> np.ndarray:
    """Spherical linear interpolation along the shorter arc; ``t`` in ``[0, 1]``."""
    q0 = quat_normalize(q0)
    q1 = quat_normalize(q1)
    t = _as_scalar(t, "quat_slerp t")
    if not -1e-12 <= t <= 1.0 + 1e-12:
        raise ValueError(f"quat_slerp t: expected a number in [0, 1], got {t}")
    return quat_slerp_unchecked(q0, q1, t)


def quat_slerp_floats(q0, q1, t: float) -> tuple[float, float, float, float]:
    """Slerp of two unit quaternions given as 4 floats each, along the shorter arc, as floats: the one slerp of
    pbvic, unchecked, for the hot paths (the planner's filter and path)."""
    w0, x0, y0, z0 = q0
    w1, x1, y1, z1 = q1
    d = w0 * w1 + x0 * x1 + y0 * y1 + z0 * z1
    if d < 0.0:
        w1, x1, y1, z1, d = -w1, -x1, -y1, -z1, -d
    # θ from atan2 stays accurate for small arcs, where acos(d) loses half the digits
    pw, px, py, pz = w1 - d * w0, x1 - d * x0, y1 - d * y0, z1 - d * z0
    sn = math.sqrt(pw * pw + px * px + py * py + pz * pz)
    if sn < 1e-15:
        return w0, x0, y0, z0
    th = math.atan2(sn, d)
    a, b = math.cos(t * th), math.sin(t * th) / sn
    w, x, y, z = a * w0 + b * pw, a * x0 + b * px, a * y0 + b * py, a * z0 + b * pz
    n = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
    return w * n, x * n, y * n, z * n


def quat_slerp_unchecked(q0: np.ndarray, q1: np.ndarray, t: float) -> np.ndarray:
    """:func:`quat_slerp_floats` of two numpy unit quaternions, as an array."""
    return np.array(quat_slerp_floats(q0.tolist(), q1.tolist(), t))


def rot_exp(phi) -> np.ndarray:
    """Rotation matrix ``exp(S(φ))`` (Rodrigues)."""
    return quat_to_rot_unchecked(quat_exp(phi))


def rot_log(R) -> np.ndarray:
    """Rotation vector of a rotation matrix."""
    return quat_log_unchecked(rot_to_quat(R))


def rpy_to_rot(rpy) -> np.ndarray:
    """Roll-pitch-yaw (fixed axes x, then y, then z), radians: ``R = Rz(yaw) Ry(pitch) Rx(roll)``."""
    r, p, y = as_vector(rpy, 3, "rpy")
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def make_T(R, p) -> np.ndarray:
    """Homogeneous 4×4 transform ``[[R, p], [0, 1]]``."""
    T = np.eye(4)
    T[:3, :3] = _as_matrix(R, (3, 3), "make_T R")
    T[:3, 3] = as_vector(p, 3, "make_T p")
    return T


def inv_T(T) -> np.ndarray:
    """Inverse of a rigid homogeneous transform."""
    T = _as_matrix(T, (4, 4), "inv_T T")
    R = T[:3, :3]
    if np.abs(R.T @ R - _I3).max() > 1e-6 or np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-12:
        raise ValueError("inv_T T: expected a rigid transform [[R, p], [0, 1]] with R a rotation")
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


# --- the one storage-order boundary ----------------------------------------------------------------------


def to_xyzw(q) -> np.ndarray:
    """``[w, x, y, z]`` → ``(x, y, z, w)`` as Pinocchio (``pin.Quaternion(coeffs)``) and SciPy store it."""
    q = as_quat(q, "to_xyzw q")
    return np.array([q[1], q[2], q[3], q[0]])


def from_xyzw(q) -> np.ndarray:
    """``(x, y, z, w)`` (Pinocchio, SciPy) → ``[w, x, y, z]``."""
    q = as_quat(q, "from_xyzw q")
    return np.array([q[3], q[0], q[1], q[2]])
