"""Monte-Carlo consistency check of :class:`ObjectPoseEKF`: is the filter as sure as it is right?

Each run draws a true world from the filter's own priors and models, simulates its measurements with the
paper's noise values and records the NEES ``eᵀ P⁻¹ e`` of every frame; a consistent filter has an average
NEES equal to the dimension of the block. Two figures per frame:

- the pose NEES (6), with the covariance the rest of the stack reads (:attr:`ObjectPoseEKF.pose_covariance`)
  and the base-frame error ``[o − ô; log(R R̂ᵀ)]``;
- the NEES of the whole error state, in the filter's own error coordinates: ``[δo, δθ, δv, δω]`` without
  camera-bias states, ``[ζ, η, δv, δω]`` with them (:meth:`ObjectPoseEKF._chart_map`), the errors computed
  exactly (log maps). With bias states the relative pose is known to a few hundredths of a millimetre and
  degree while object and camera are each uncertain by centimetres and a degree, so the exact error in
  base-frame coordinates is not linear in them to that precision; the filter's own coordinates are.

The world of one run: the static-plane geometry of the study (:mod:`pbvic.estimation.study`: camera 1.2 m
away at 40° elevation, 640×480, mild distortion); a true camera error drawn from the bias prior (position
``N(0, σ_t²)``, rotation ``R_cam,true = R_cam Exp(b_θ)``, ``b_θ ~ N(0, σ_θ²)``: what the bias states model),
none without bias states; a true object twist drawn from the twist prior and then a random walk with the
filter's process noise in continuous time (its exact increments drawn per frame). The filter starts from
planar PnP on the first image seen through the model camera, as the runtime does. Phases: vision only for
``n_vision`` frames, then ``n_contact`` frames with the force direction (noise ``Π_h``) and the tip point
(noise ``Π_c`` per axis) at the object origin, then vision only for ``n_after`` frames. ``gap`` frames can be
dropped after every ``gap_every``: the filter then predicts over the whole interval.

Script use: ``python -m pbvic.estimation.consistency`` prints the average NEES per phase.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from pbvic.objects import PAPER_LANDMARKS_O
from pbvic.spatial import quat_exp_unchecked, quat_log_unchecked, quat_mul_unchecked, quat_to_rot_unchecked, rot_to_quat_unchecked

from .ekf import EKFConfig, ObjectPoseEKF
from .study import O_TRUE, R_TRUE, study_camera
from .surfaces import Plane

__all__ = ["MonteCarloResult", "run_monte_carlo", "nees_summary", "main"]


@dataclass
class MonteCarloResult:
    """NEES per run and frame (runs × frames); ``frames`` holds the frame index of each column."""

    nees_pose: np.ndarray  #: pose (6), base frame
    nees_state: np.ndarray  #: the whole error state, filter coordinates
    n_state: int
    frames: np.ndarray = field(repr=False)
    n_h_reversed: int = 0  #: n_h items rejected for pointing against the prediction (all runs)
    n_h_reversed_sent: int = 0  #: force directions sent with the wrong sign
    n_h_reversed_used: int = 0  #: of those, how many entered an update (must be 0)

    def mean(self, which: str = "pose", start: int = 0, stop: int | None = None) -> float:
        """Average NEES of ``which`` ("pose" or "state") over frames ``start ≤ k < stop`` of every run."""
        a = {"pose": self.nees_pose, "state": self.nees_state}[which]
        sel = (self.frames >= start) & (self.frames < (self.frames[-1] + 1 if stop is None else stop))
        return float(np.mean(a[:, sel]))

    def ratio(self, which: str = "pose", start: int = 0, stop: int | None = None) -> float:
        """:meth:`mean` over the block's dimension (1 for a consistent filter)."""
        return self.mean(which, start, stop) / (6 if which == "pose" else self.n_state)


def _errors(ekf: ObjectPoseEKF, o, R, v, w, b_t, R_b) -> tuple[np.ndarray, np.ndarray]:
    """(pose error in base-frame coordinates, whole error in the filter's coordinates), both exact."""
    Rh = ekf.R
    pose = np.r_[o - ekf.x[0:3], quat_log_unchecked(rot_to_quat_unchecked(R @ Rh.T))]  # R = Exp(δθ) R̂
    twist = np.r_[v - ekf.x[7:10], w - ekf.x[10:13]]
    if not ekf.nb:
        return pose, np.r_[pose, twist]
    # ζ: o = ô + R̂ ζ_p, R = R̂ Exp(ζ_θ); η: the pose relative to the camera, p_y = p̂_y + R̂_y η_p, R_y = R̂_y Exp(η_θ)
    cam = ekf.camera
    Rct_h, Rct = cam.R_base_cam @ ekf.R_b, cam.R_base_cam @ R_b
    Ry_h = Rct_h.T @ Rh
    py_h = Rct_h.T @ (ekf.x[0:3] - cam.p_base_cam - ekf.b_t)
    py = Rct.T @ (o - cam.p_base_cam - b_t)
    e = [Rh.T @ (o - ekf.x[0:3]), quat_log_unchecked(rot_to_quat_unchecked(Rh.T @ R)), Ry_h.T @ (py - py_h)]
    if ekf.nb == 6:
        e.append(quat_log_unchecked(rot_to_quat_unchecked(Ry_h.T @ (Rct.T @ R))))
    return pose, np.concatenate([*e, twist])


def _nees(e: np.ndarray, P: np.ndarray) -> float:
    L = np.linalg.cholesky(P)
    z = np.linalg.solve(L, e)
    return float(z @ z)


def run_monte_carlo(runs: int = 50, seed: int = 0, config: EKFConfig | None = None, n_vision: int = 150,
                    n_contact: int = 300, n_after: int = 350, gap: int = 0, gap_every: int = 5,
                    reverse_normal_every: int = 0, nees_every: int = 1) -> MonteCarloResult:
    """Run ``runs`` seeded Monte-Carlo runs (module docstring); the NEES of every ``nees_every``-th frame
    the filter processed (consecutive frames' errors are strongly correlated: a subsample averages to
    nearly the same figure for less work).

    ``config``: the filter's configuration (default ``EKFConfig(camera_bias="pose")``); its noise values and
    priors are also the truth's. ``reverse_normal_every``: every that many contact frames the force
    direction comes with the wrong sign (``−n_h``), which the filter must reject."""
    cfg = config if config is not None else EKFConfig(camera_bias="pose")
    rng = np.random.default_rng(seed)
    cam_model = study_camera()
    n_frames = n_vision + n_contact + n_after
    seen = [k for k in range(1, n_frames) if not gap or k % (gap_every + gap) < gap_every]
    frames = np.array(seen[nees_every - 1::nees_every])
    col = {k: i for i, k in enumerate(frames)}
    seen = set(seen)
    nb = cfg.n_bias
    out = np.empty((2, runs, len(frames)))
    sig_px, sig_n, sig_c = math.sqrt(cfg.pixel_var), math.sqrt(cfg.normal_var), math.sqrt(cfg.contact_var)
    # the filter's Q_d per nominal step T is the white-noise density q / T; one frame's exact increments
    # of (pose, twist) per axis have covariance (q / T)·[[T³/3, T²/2], [T²/2, T]]
    T = cfg.dt
    C = np.array([[T**3 / 3.0, T**2 / 2.0], [T**2 / 2.0, T]]) / T
    L_v, L_w = np.linalg.cholesky(cfg.q_vel * C), np.linalg.cholesky(cfg.q_omega * C)
    reversed_total = sent = used = 0
    for r in range(runs):
        b_t = rng.normal(0.0, cfg.bias_pos_std, 3) if nb else np.zeros(3)
        phi = rng.normal(0.0, cfg.bias_ang_std, 3) if nb == 6 else np.zeros(3)
        cam_true = cam_model.perturbed(b_t, phi)
        R_b = quat_to_rot_unchecked(quat_exp_unchecked(phi))
        o, q = O_TRUE.copy(), rot_to_quat_unchecked(R_TRUE)
        v = rng.normal(0.0, math.sqrt(cfg.p0_vel_var), 3)
        w = rng.normal(0.0, math.sqrt(cfg.p0_omega_var), 3)
        ekf = ObjectPoseEKF(cam_model, Plane(), PAPER_LANDMARKS_O, cfg)

        def image():
            uv = cam_true.project(o + PAPER_LANDMARKS_O @ quat_to_rot_unchecked(q).T)
            return uv + rng.normal(0.0, sig_px, uv.shape)

        ekf.initialize_from_points(image())
        last = 0
        for k in range(1, n_frames):
            dv, dw = L_v @ rng.normal(size=(2, 3)), L_w @ rng.normal(size=(2, 3))
            o = o + T * v + dv[0]
            q = quat_mul_unchecked(quat_exp_unchecked(T * w + dw[0]), q)
            q /= np.linalg.norm(q)
            v, w = v + dv[1], w + dw[1]
            if k not in seen:
                continue
            uv = image()
            if n_vision <= k < n_vision + n_contact:
                nm = quat_to_rot_unchecked(q)[:, 2] + rng.normal(0.0, sig_n, 3)
                flip = bool(reverse_normal_every) and (k - n_vision) % reverse_normal_every == 0
                if flip:
                    nm = -nm
                p_q = o + rng.normal(0.0, sig_c, 3)  # the tip at the object origin, on the plane
                rep = ekf.step(uv, n_h=nm / np.linalg.norm(nm), p_q=p_q, dt=(k - last) * T)
                sent += flip
                used += flip and "n_h" in rep.used
            else:
                ekf.step(uv, dt=(k - last) * T)
            last = k
            if k not in col:
                continue
            e_pose, e = _errors(ekf, o, quat_to_rot_unchecked(q), v, w, b_t, R_b)
            Tm = ekf._chart_map()
            P = np.linalg.solve(Tm, np.linalg.solve(Tm, ekf.P).T)  # T⁻¹ P T⁻ᵀ (P is symmetric)
            i = col[k]
            out[0, r, i] = _nees(e_pose, ekf.pose_covariance)
            out[1, r, i] = _nees(e, 0.5 * (P + P.T))
        reversed_total += ekf.n_h_reversed
    return MonteCarloResult(out[0], out[1], 12 + nb, frames, reversed_total, sent, used)


def nees_summary(res: MonteCarloResult, n_vision: int = 150, n_contact: int = 300) -> dict:
    """Average NEES over the block's dimension, per phase and over the whole run."""
    phases = {"vision": (0, n_vision), "contact": (n_vision, n_vision + n_contact),
              "after": (n_vision + n_contact, None), "run": (0, None)}
    return {ph: {w: round(res.ratio(w, a, b), 3) for w in ("pose", "state")} for ph, (a, b) in phases.items()}


def main() -> None:  # pragma: no cover - script entry
    import json

    out = {}
    for name, cfg, kw in (("none", EKFConfig(), {}), ("pose", EKFConfig(camera_bias="pose"), {}),
                          ("translation", EKFConfig(camera_bias="translation"), {}),
                          ("none, 4-frame gaps", EKFConfig(), {"gap": 4}),
                          ("pose, 4-frame gaps", EKFConfig(camera_bias="pose"), {"gap": 4})):
        out[name] = nees_summary(run_monte_carlo(runs=100, config=cfg, **kw))
    print(json.dumps(out, indent=2))


if __name__ == "__main__":  # pragma: no cover
    main()
