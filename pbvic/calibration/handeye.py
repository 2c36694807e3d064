"""Eye-to-hand extrinsics: the fixed camera's pose in the robot base, ``base_T_cam``, from a board carried
by the robot and seen at several robot poses.

For each pose ``i`` the robot gives ``base_T_gripper_i`` (forward kinematics of its joint positions) and the
camera ``cam_T_target_i`` (PnP of the board's corners with the calibrated intrinsics). Both unknowns are
rigid: ``base_T_cam`` and ``gripper_T_target`` (where the board sits on the gripper), and
``cam_T_target_i · target_T_gripper = cam_T_base · base_T_gripper_i`` — OpenCV's robot-world/hand-eye
problem ``AX = ZB`` with ``A = cam_T_target``, ``X = target_T_gripper``, ``Z = cam_T_base``,
``B = base_T_gripper`` (``cv2.calibrateRobotWorldHandEye``'s eye-in-hand names, read for a fixed camera).
That closed-form solution starts a joint fit of both transforms to every corner's pixel position, first
with a robust loss: views that then fit much worse than the rest are reported as outliers and left out of
the final least-squares fit.

The poses must rotate the gripper about two different axes at least (a rotation about one axis leaves the
camera's position along it undetermined); :func:`rotation_spread` measures it and the solver refuses a set
that does not span.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from . import CalibrationError
from .board import BoardView

__all__ = ["PoseReport", "ExtrinsicsResult", "solve_eye_to_hand", "rotation_spread", "rot_to_rpy_deg",
           "MIN_POSES", "MIN_ROTATION_SPREAD_DEG"]

MIN_POSES = 4
#: rotation spread (1σ about a principal axis) the poses must reach about their two main axes
MIN_ROTATION_SPREAD_DEG = 5.0
#: a view is an outlier when its RMS reprojection error exceeds both of these
OUTLIER_FACTOR = 4.0
OUTLIER_FLOOR_PX = 0.5


def _T(R, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.ravel(t)
    return T


def _inv(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    return _T(R.T, -R.T @ t)


def rot_to_rpy_deg(R) -> tuple[float, float, float]:
    """Roll, pitch, yaw [deg] of ``R = Rz(yaw) Ry(pitch) Rx(roll)`` (the config's ``rpy_deg``)."""
    return tuple(float(a) for a in np.degrees(Rotation.from_matrix(np.asarray(R)).as_euler("xyz")))


def rotation_spread(rotations) -> tuple[np.ndarray, np.ndarray]:
    """How the rotations spread about their mean: ``(σ [deg] about the principal axes, largest first;
    the axes as columns, in the gripper frame)``."""
    rot = Rotation.from_matrix(np.asarray(rotations))
    mean = rot.mean()
    w = (mean.inv() * rot).as_rotvec()
    C = w.T @ w / len(w)
    val, vec = np.linalg.eigh(C)
    order = np.argsort(val)[::-1]
    return np.degrees(np.sqrt(np.clip(val[order], 0.0, None))), vec[:, order]


@dataclass
class PoseReport:
    name: str
    corners: int
    rms_px: float  # reprojection RMS of the view under the joint fit (NaN if the board was not found)
    translation_mm: float  # target position from the camera vs. from the robot (at the board's centre)
    rotation_deg: float
    used: bool = True
    outlier: bool = False
    note: str = ""


@dataclass
class ExtrinsicsResult:
    base_T_cam: np.ndarray
    gripper_T_target: np.ndarray
    rms_px: float
    std_position_mm: tuple  # 1σ of the camera position, base axes
    std_rotation_deg: tuple  # 1σ of the camera rotation, about its own axes
    rotation_spread_deg: tuple
    residual_mm: float  # RMS over the used poses of PoseReport.translation_mm
    residual_deg: float
    board: str
    gripper_frame: str
    poses: list[PoseReport] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    def camera_keys(self) -> dict:
        """The pose keys of the deployment's ``[camera]`` section."""
        return {"position_m": [round(float(v), 7) for v in self.base_T_cam[:3, 3]],
                "rpy_deg": [round(v, 6) for v in rot_to_rpy_deg(self.base_T_cam[:3, :3])]}

    def to_dict(self) -> dict:
        return {
            "base_T_cam": self.base_T_cam.tolist(), "gripper_T_target": self.gripper_T_target.tolist(),
            "rms_px": self.rms_px, "std_position_mm": list(self.std_position_mm),
            "std_rotation_deg": list(self.std_rotation_deg), "rotation_spread_deg": list(self.rotation_spread_deg),
            "residual_mm": self.residual_mm, "residual_deg": self.residual_deg, "board": self.board,
            "gripper_frame": self.gripper_frame, "poses": [vars(p) for p in self.poses], "warnings": self.warnings,
            **self.camera_keys(),
        }

    def report(self) -> str:
        p = self.base_T_cam[:3, 3]
        rpy = rot_to_rpy_deg(self.base_T_cam[:3, :3])
        used = [q for q in self.poses if q.used]
        lines = [
            f"camera pose in the robot base (eye-to-hand) from {len(used)} of {len(self.poses)} poses of {self.board}",
            f"  position_m = [{p[0]:.5f}, {p[1]:.5f}, {p[2]:.5f}]   ± ("
            + ", ".join(f"{s:.2f}" for s in self.std_position_mm) + ") mm",
            f"  rpy_deg    = [{rpy[0]:.4f}, {rpy[1]:.4f}, {rpy[2]:.4f}]   ± ("
            + ", ".join(f"{s:.3f}" for s in self.std_rotation_deg) + ")°",
            f"  residual: {self.residual_mm:.2f} mm, {self.residual_deg:.3f}° RMS (camera vs. robot target pose); "
            f"reprojection {self.rms_px:.3f} px RMS",
            "  rotation spread of the poses: " + ", ".join(f"{s:.1f}°" for s in self.rotation_spread_deg),
            "  pose                        corners  RMS [px]   Δp [mm]   Δθ [°]",
        ]
        for q in self.poses:
            flag = "   outlier (left out)" if q.outlier else ("" if q.used else f"   {q.note}")
            lines.append(f"  {q.name:<28}{q.corners:>7}{q.rms_px:>10.3f}{q.translation_mm:>10.2f}"
                         f"{q.rotation_deg:>9.3f}{flag}")
        lines += [f"  warning: {w}" for w in self.warnings]
        return "\n".join(lines)


def _pnp(view: BoardView, K, dist) -> np.ndarray | None:
    obj = view.object_points.astype(np.float64)
    img = view.image_points.astype(np.float64).reshape(-1, 1, 2)
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        return None
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, dist, rvec, tvec)
    return _T(cv2.Rodrigues(rvec)[0], tvec)


class _Fit:
    """The joint fit's parametrisation about a reference: ``base_T_cam = (R_X Exp(δ_X), t_X)`` and
    ``gripper_T_target = (R_Y Exp(δ_Y), t_Y)``, ``x = [δ_X, t_X, δ_Y, t_Y]`` — so the rotation parameters
    are small and, at the solution, the camera's rotation about its own axes."""

    def __init__(self, X: np.ndarray, Y: np.ndarray, K, dist):
        self.R_X, self.R_Y = X[:3, :3].copy(), Y[:3, :3].copy()
        self.x0 = np.concatenate([np.zeros(3), X[:3, 3], np.zeros(3), Y[:3, 3]])
        self.K, self.dist = K, dist

    def transforms(self, x) -> tuple[np.ndarray, np.ndarray]:
        return (_T(self.R_X @ Rotation.from_rotvec(x[0:3]).as_matrix(), x[3:6]),
                _T(self.R_Y @ Rotation.from_rotvec(x[6:9]).as_matrix(), x[9:12]))

    def residuals(self, x, poses, views) -> np.ndarray:
        X, Y = self.transforms(x)
        cam_T_base = _inv(X)
        out = []
        for B, v in zip(poses, views):
            T = cam_T_base @ B @ Y
            uv, _ = cv2.projectPoints(v.object_points.astype(np.float64), cv2.Rodrigues(T[:3, :3])[0], T[:3, 3],
                                      self.K, self.dist)
            out.append((uv.reshape(-1, 2) - v.image_points).ravel())
        return np.concatenate(out)

    def solve(self, poses, views, robust: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Least squares from the reference; ``robust``: a Cauchy loss (scale 1 px), so that a view that
        disagrees with the rest does not drag the fit and stands out as an outlier."""
        if robust:
            x = least_squares(self.residuals, self.x0, args=(poses, views), method="trf", loss="cauchy",
                              f_scale=1.0, x_scale="jac").x
        else:
            x = least_squares(self.residuals, self.x0, args=(poses, views), method="lm").x
        return self.transforms(x)


def _rms(r: np.ndarray) -> float:
    """RMS pixel distance of stacked (du, dv) residuals."""
    return float(np.sqrt(2.0 * np.mean(np.square(r)))) if r.size else math.nan


def _check_spread(rotations, names) -> np.ndarray:
    spread, axes = rotation_spread(rotations)
    if spread[0] < MIN_ROTATION_SPREAD_DEG:
        raise CalibrationError(
            f"the {len(names)} poses barely rotate the gripper (spread {spread[0]:.1f}°): the camera's position is "
            "not determined by translations alone. Add poses rotated by 15–30° about two different axes")
    if spread[1] < MIN_ROTATION_SPREAD_DEG:
        a = axes[:, 0]
        raise CalibrationError(
            f"the poses rotate the gripper about one axis only ({spread[0]:.1f}° about [{a[0]:.2f}, {a[1]:.2f}, "
            f"{a[2]:.2f}] of the gripper frame, {spread[1]:.1f}° about any other; at least "
            f"{MIN_ROTATION_SPREAD_DEG:g}° is needed): the camera's position along that axis is not determined. "
            "Add poses rotated by 15–30° about a perpendicular axis")
    return spread


def solve_eye_to_hand(base_T_gripper, views, K, dist, board: str = "board", gripper_frame: str = "flange",
                      names=None) -> ExtrinsicsResult:
    """``base_T_cam`` from robot poses (4×4 each) and the board views found at them (a :class:`BoardView`,
    or None where the board was not found); ``K``, ``dist`` the calibrated intrinsics. See the module
    docstring. Raises CalibrationError when the poses cannot determine the result."""
    base_T_gripper = [np.asarray(T, dtype=float) for T in base_T_gripper]
    n = len(base_T_gripper)
    if len(views) != n:
        raise ValueError(f"solve_eye_to_hand: {n} robot poses but {len(views)} views")
    names = list(names) if names is not None else [f"pose_{i:03d}" for i in range(n)]
    K = np.asarray(K, dtype=float)
    dist = np.asarray(dist, dtype=float).ravel()
    reports = [PoseReport(nm, 0, math.nan, math.nan, math.nan, used=False) for nm in names]
    A, Bs, used_views, idx = [], [], [], []
    for i, (B, v) in enumerate(zip(base_T_gripper, views)):
        if v is None:
            reports[i].note = "board not found"
            continue
        reports[i].corners = len(v)
        if len(v) < 4:
            reports[i].note = "too few corners"
            continue
        T = _pnp(v, K, dist)
        if T is None:
            reports[i].note = "PnP failed"
            continue
        A.append(T)
        Bs.append(B)
        used_views.append(v)
        idx.append(i)
    if len(idx) < MIN_POSES:
        missing = n - len(idx)
        raise CalibrationError(
            f"the board was found at only {len(idx)} of {n} poses ({missing} without it), at least {MIN_POSES} are "
            "needed: add poses at which the camera sees the whole board")
    _check_spread([B[:3, :3] for B in Bs], [names[i] for i in idx])

    R_bw, t_bw, R_gc, t_gc = cv2.calibrateRobotWorldHandEye(
        [T[:3, :3] for T in A], [T[:3, 3:4] for T in A], [B[:3, :3] for B in Bs], [B[:3, 3:4] for B in Bs])
    X, Y = _inv(_T(R_gc, t_gc)), _inv(_T(R_bw, t_bw))  # base_T_cam, gripper_T_target
    X, Y = _Fit(X, Y, K, dist).solve(Bs, used_views, robust=True)

    def view_rms(X, Y):
        fit = _Fit(X, Y, K, dist)
        return np.array([_rms(fit.residuals(fit.x0, [B], [v])) for B, v in zip(Bs, used_views)])

    rms = view_rms(X, Y)
    bad = rms > max(OUTLIER_FACTOR * float(np.median(rms)), OUTLIER_FLOOR_PX)
    keep = ~bad
    kept = [j for j in range(len(idx)) if keep[j]]
    if bad.any():
        if len(kept) < MIN_POSES:
            raise CalibrationError(
                f"{int(bad.sum())} of {len(idx)} poses disagree with the others (reprojection RMS "
                + ", ".join(f"{r:.1f}" for r in rms[bad]) + " px): too few consistent poses remain; check the "
                "robot's joint readings and the board's mounting, and add poses")
        _check_spread([Bs[j][:3, :3] for j in kept], [names[idx[j]] for j in kept])
    X, Y = _Fit(X, Y, K, dist).solve([Bs[j] for j in kept], [used_views[j] for j in kept])
    rms = view_rms(X, Y)

    # covariance of the 12 parameters at the solution (rotations about the camera's and the target's axes)
    fit = _Fit(X, Y, K, dist)
    kp, kv = [Bs[j] for j in kept], [used_views[j] for j in kept]
    r = fit.residuals(fit.x0, kp, kv)
    J = _numeric_jacobian(lambda x: fit.residuals(x, kp, kv), fit.x0, r)
    sigma2 = float(r @ r) / max(r.size - fit.x0.size, 1)
    try:
        std = np.sqrt(np.clip(np.diag(sigma2 * np.linalg.inv(J.T @ J)), 0.0, None))
    except np.linalg.LinAlgError:
        std = np.full(12, math.inf)

    centre = np.array([*_board_centre(used_views), 0.0, 1.0])
    dp, dth = [], []
    for j, i in enumerate(idx):
        via_cam = X @ A[j]
        via_robot = Bs[j] @ Y
        e_p = float(np.linalg.norm((via_cam @ centre)[:3] - (via_robot @ centre)[:3])) * 1e3
        e_R = via_cam[:3, :3].T @ via_robot[:3, :3]
        e_th = math.degrees(float(np.linalg.norm(Rotation.from_matrix(e_R).as_rotvec())))
        reports[i] = PoseReport(names[i], len(used_views[j]), float(rms[j]), e_p, e_th, used=bool(keep[j]),
                                outlier=bool(bad[j]))
        if keep[j]:
            dp.append(e_p)
            dth.append(e_th)
    spread, _ = rotation_spread([Bs[j][:3, :3] for j in kept])
    warnings = []
    if bad.any():
        warnings.append(f"{int(bad.sum())} pose(s) left out as outliers: check their joint readings and images")
    skipped = [rp.name for rp in reports if not rp.used and not rp.outlier]
    if skipped:
        warnings.append(f"{len(skipped)} pose(s) without a usable view of the board: " + ", ".join(skipped[:6]))
    return ExtrinsicsResult(
        base_T_cam=X, gripper_T_target=Y, rms_px=_rms(r),
        std_position_mm=tuple(float(s) * 1e3 for s in std[3:6]),
        std_rotation_deg=tuple(math.degrees(float(s)) for s in std[0:3]),
        rotation_spread_deg=tuple(float(s) for s in spread), residual_mm=float(np.sqrt(np.mean(np.square(dp)))),
        residual_deg=float(np.sqrt(np.mean(np.square(dth)))), board=board, gripper_frame=gripper_frame,
        poses=reports, warnings=warnings)


def _board_centre(views) -> tuple[float, float]:
    pts = np.concatenate([v.object_points for v in views])
    return 0.5 * float(pts[:, 0].max() + pts[:, 0].min()), 0.5 * float(pts[:, 1].max() + pts[:, 1].min())


def _numeric_jacobian(f, x0: np.ndarray, f0: np.ndarray, step: float = 1e-7) -> np.ndarray:
    J = np.empty((f0.size, x0.size))
    for k in range(x0.size):
        x = x0.copy()
        x[k] += step
        J[:, k] = (f(x) - f0) / step
    return J
