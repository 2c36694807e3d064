"""Static-plane study of MATH.md §4.2: what vision, n_h and the contact row do to the plane-offset error.

A static plane carrying the 8 landmarks is seen at 26 Hz by a fixed camera (1.2 m from the contact point,
40° elevation, 640×480, f = 580 px, mild distortion known to the filter); image noise 2.5 px². The filter's
camera carries calibration errors it does not know (default: +1 % focal, 0.15° about the camera x axis). The
tool tip touches the plane at the object origin; p_q comes from "measured joints" (1 mm noise per axis) and
n_h from a noisy force direction (covariance 5·10⁻⁴).

Modes: ``"vision"`` (points only), ``"constraint"`` (points + n_h + the contact constraint, the default
model), ``"paper"`` (points + n_h + [P]'s δ_hq with the correct prediction n̂ᵀô + r_s).

Script use: ``python -m pbvic.estimation.study`` prints the table (mean of 5 seeds).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from pbvic.objects import PAPER_LANDMARKS_O
from pbvic.spatial import quat_log_unchecked, quat_conj, quat_mul, rot_exp, rot_to_quat
from pbvic.vision.camera import CameraModel

from .ekf import EKFConfig, ObjectPoseEKF
from .surfaces import Plane

__all__ = ["PlaneStudyResult", "study_camera", "run_plane_study", "plane_study_table", "main"]

O_TRUE = np.array([0.86, 0.0, 0.05])  # contact ≈ 0.86 m from the base axis, as in MATH §4.2
R_TRUE = rot_exp([0.02, -0.03, 0.4])


def study_camera(distance_m: float = 1.2, elevation_deg: float = 40.0, azimuth_deg: float = -100.0,
                 f_px: float = 580.0, target=O_TRUE) -> CameraModel:
    """The true camera: looking at ``target`` from ``distance_m`` at ``elevation_deg`` above the horizontal."""
    target = np.asarray(target, dtype=float)
    el, az = math.radians(elevation_deg), math.radians(azimuth_deg)
    eye = target + distance_m * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)  # image y down
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, y, z])
    T[:3, 3] = eye
    return CameraModel(f_px, f_px, 319.5, 239.5, 640, 480, T, (-0.08, 0.02, 0.0, 0.0, 0.0))


@dataclass
class PlaneStudyResult:
    mode: str
    seed: int
    offset_err_m: float  #: final plane-offset error along the true normal at the contact point (signed)
    offset_sigma_m: float  #: the filter's own σ of that offset
    tilt_err_rad: float  #: final angle between estimated and true normal
    nees_final: float  #: 6-dof pose NEES at the end
    nis_sum: float  #: Σ NIS over the run
    dof_sum: int  #: Σ rows over the run
    outliers_injected: int = 0
    outliers_rejected: int = 0
    false_rejections: int = 0  #: clean landmark items rejected
    contact_rows_used: int = 0
    contact_rows_rejected: int = 0
    contact_disabled_steps: int = 0
    offset_err_hist_m: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)


def _offset_error(ekf: ObjectPoseEKF) -> tuple[float, float]:
    n_true = R_TRUE[:, 2]
    n_hat = ekf.R[:, 2]
    t = float(n_hat @ (ekf.o - O_TRUE)) / float(n_hat @ n_true)
    return t, math.sqrt(float(n_true @ ekf.P[:3, :3] @ n_true))


def run_plane_study(mode: str = "constraint", seed: int = 0, n_frames: int = 200, calib_error: bool = True,
                    focal_err_pct: float = 1.0, rot_err_rad=(math.radians(0.15), 0.0, 0.0),
                    hide=(), hide_from: int = 0, outlier_every: int = 0, outlier_px: float = 40.0,
                    pq_std: float = 1e-3, nh_var: float = 5e-4, pixel_var: float = 2.5,
                    pnp_cov: bool = True, config: EKFConfig | None = None) -> PlaneStudyResult:
    if mode not in ("vision", "constraint", "paper"):
        raise ValueError(f"mode: expected 'vision', 'constraint' or 'paper', got {mode!r}")
    rng = np.random.default_rng(seed)
    cam_true = study_camera()
    cam_filter = cam_true.perturbed((0.0, 0.0, 0.0), rot_err_rad, focal_err_pct) if calib_error else cam_true
    cfg = config if config is not None else EKFConfig()
    if mode == "paper":
        cfg = EKFConfig(**{**cfg.__dict__, "contact_model": "paper"})
    elif mode == "constraint":
        cfg = EKFConfig(**{**cfg.__dict__, "contact_model": "constraint"})
    ekf = ObjectPoseEKF(cam_filter, Plane(), PAPER_LANDMARKS_O, cfg)
    lm_base = O_TRUE + PAPER_LANDMARKS_O @ R_TRUE.T
    uv_true = cam_true.project(lm_base)
    n_true = R_TRUE[:, 2]
    sig_px = math.sqrt(pixel_var)
    hide = list(hide)

    def frame():
        return uv_true + rng.normal(0.0, sig_px, uv_true.shape)

    ekf.initialize_from_points(frame(), pose_cov_from_pnp=pnp_cov)
    res = PlaneStudyResult(mode, seed, 0.0, 0.0, 0.0, 0.0, 0.0, 0)
    hist = np.empty(n_frames)
    for k in range(n_frames):
        uv = frame()
        if hide and k >= hide_from:
            uv[hide] = np.nan
        outlier = -1
        if outlier_every and k > 0 and k % outlier_every == 0:
            cand = [j for j in range(len(uv)) if np.isfinite(uv[j, 0])]
            outlier = cand[(k // outlier_every) % len(cand)]
            ang = rng.uniform(0.0, 2.0 * math.pi)
            uv[outlier] += outlier_px * np.array([math.cos(ang), math.sin(ang)])
            res.outliers_injected += 1
        if mode == "vision":
            rep = ekf.step(uv)
        else:
            p_q = O_TRUE + rng.normal(0.0, pq_std, 3)
            nm = n_true + rng.normal(0.0, math.sqrt(nh_var), 3)
            rep = ekf.step(uv, n_h=nm / np.linalg.norm(nm), p_q=p_q)
        for name in rep.rejected:
            if name.startswith("pt"):
                if int(name[2:]) == outlier:
                    res.outliers_rejected += 1
                else:
                    res.false_rejections += 1
            else:
                res.contact_rows_rejected += 1
        res.contact_rows_used += sum(1 for u in rep.used if not u.startswith("pt"))
        res.contact_disabled_steps += int(mode != "vision" and not rep.contact_enabled)
        res.nis_sum += rep.nis
        res.dof_sum += rep.dof
        hist[k] = _offset_error(ekf)[0]
    res.offset_err_m, res.offset_sigma_m = _offset_error(ekf)
    res.tilt_err_rad = math.acos(min(1.0, float(ekf.R[:, 2] @ n_true)))
    dth = quat_log_unchecked(quat_mul(rot_to_quat(R_TRUE), quat_conj(ekf.q)))  # R_true = Exp(δθ) R̂
    e = np.r_[O_TRUE - ekf.o, dth]
    res.nees_final = float(e @ np.linalg.solve(ekf.P[:6, :6], e))
    res.offset_err_hist_m = hist
    return res


def plane_study_table(seeds=range(5), n_frames: int = 200, calib_error: bool = True, **kw) -> dict:
    """Mean |offset error| [mm], mean tilt error [deg] and mean filter σ [mm] per mode over ``seeds``."""
    out = {}
    variants = {
        "vision": dict(mode="vision"),
        "constraint": dict(mode="constraint"),
        "paper": dict(mode="paper"),
        "paper_ungated": dict(mode="paper", config=EKFConfig(gate_contact_rows=False)),
    }
    for name, v in variants.items():
        rs = [run_plane_study(seed=s, n_frames=n_frames, calib_error=calib_error, **v, **kw) for s in seeds]
        out[name] = {
            "offset_err_mm": 1e3 * float(np.mean([abs(r.offset_err_m) for r in rs])),
            "offset_3sigma_mm": 3e3 * float(np.mean([r.offset_sigma_m for r in rs])),
            "tilt_err_deg": math.degrees(float(np.mean([r.tilt_err_rad for r in rs]))),
            "contact_rows_rejected": int(sum(r.contact_rows_rejected for r in rs)),
            "contact_disabled_steps": int(sum(r.contact_disabled_steps for r in rs)),
        }
    return out


def main() -> None:  # pragma: no cover - script entry
    import json

    print(json.dumps({"calibration_error": plane_study_table(),
                      "perfect_calibration": plane_study_table(calib_error=False)}, indent=2))


if __name__ == "__main__":  # pragma: no cover
    main()
