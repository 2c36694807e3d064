"""Error-state (multiplicative) EKF of the object pose (MATH.md §1.2, §5).

Nominal state ``[o, Q, v, ω]`` (base frame), 12 error states ``δ = [δo; δθ; δv; δω]`` with the global
angular error ``R_true = Exp(δθ) R̂``. Constant-twist prediction (§5.2), a variable measurement set per step
(§5.3): any subset of the landmark image points (NaN rows = not seen), the force direction ``n_h`` and one
contact row — the constraint pseudo-measurement (default, §4.2) or the paper's δ_hq (§4.1). Each item is
chi-square gated on its own against the prior (§5.4), the accepted set is used in one joint update in
Joseph form (§5.5).

``n_h`` gating (DECISION, see ``normal_mode``): the measured direction is a unit vector, so its innovation
has no radial noise and a 3-D ``d²`` is distributed like χ²(2), not χ²(3); gating it at χ²(3, 0.99) = 11.34
actually accepts 99.7 %. The default ``"tangent"`` mode expresses the innovation in the 2-D tangent plane of
the predicted normal (2 rows, gate χ²(2, p) = 9.21 at p = 0.99), which is calibrated and one row cheaper;
it gives the same update (the radial row of J_h is zero, MATH §3.3). ``"full"`` keeps 3 rows and 11.34.

The tangent residual of a measured normal at angle α from the predicted one has length sin α: it stops
growing at 90° and falls back to 0 at 180°, so a force direction of the wrong sign (``n_h = −n``) would pass
the gate and push the normal the wrong way. A measured normal more than ``normal_max_angle`` (45°) away from
the predicted one is therefore rejected before the gate (``StepReport.n_h_reversed``, counted in
``ObjectPoseEKF.n_h_reversed``). 45° is over ten times the largest error the filter can legitimately carry (n_h
noise 1.3°, the §5.7 prior 3°, a camera calibration error of a degree or two), and the angle up to which the
tangent residual sin α stays within 10 % of α.

More than ``max_contact_rejections`` (3) consecutive rejections of the n_h or contact row means the contact
model is violated (sliding with friction, lost contact): both contact rows are disabled until a step comes
without contact data (contact lost, to be re-established) or :meth:`ObjectPoseEKF.reset_contact` is called.

Process noise: ``Q_d`` is given per nominal step ``cfg.dt`` (the paper's values at 38 ms) and scaled with the
actual interval, ``(dt / cfg.dt) Q_d``: a twist random walk in continuous time (:meth:`ObjectPoseEKF.predict`).

Camera-bias states (``camera_bias``, DECISION): vision sees the object only relative to the camera, the
contact rows only the object's surface, so with a camera error the filter has directions that nothing
observes: moving object and camera together (vision only), and, in contact, moving them together within
the surface's plane (sliding along it, turning about its normal). An EKF keeps them unobserved only if its
linearisation does not change them from step to step. With base-frame errors it does — the relative-pose
Jacobian depends on the estimated camera rotation, the contact row on the estimated normal — and each
correction of the estimate then turns information on the observed directions into false information on
the unobserved ones (the filter was 20–40 % overconfident on the pose in contact, 2× in the plane).
The model's error states are therefore ``ζ``, the object's pose error in the object frame, and ``η``, the
error of the object's pose *relative to the camera* (object frame), with the camera's error their
composition: vision rows depend on η alone, contact rows on ζ alone, and the unobserved directions are
fixed sets of those coordinates at every estimate. ``P`` is still kept in the base-frame coordinates
``[δo, δθ, δb, δv, δω]`` (what the rest of the stack reads), which are a linear map of ``[ζ, η]`` at the
current estimate (:meth:`ObjectPoseEKF._chart_map`); after each correction ``P`` is re-expressed at the new
estimate with ``ζ`` and ``η`` held fixed (:meth:`ObjectPoseEKF._chart_reset`), in place of MATH §5.5's
optional reset. The first image's PnP sees the object through the uncalibrated camera, so its pose is
correlated with the camera error: :meth:`ObjectPoseEKF.initialize_from_points` gives P that correlation.

Typical use in the 38 ms estimation task::

    ekf = ObjectPoseEKF(camera, Plane(), PAPER_LANDMARKS_O, EKFConfig())
    ekf.initialize_from_points(first_frame_points)            # planar PnP (IPPE), P0 of §5.7
    ...
    ekf.predict(dt)                                           # or let step() do it
    uv_pred, S_pred, visible = ekf.predicted_points()         # to match detections to landmarks
    rep = ekf.update(points, n_h=n_h, p_q=p_q)                # n_h/p_q only in established contact
    o, q, P = ekf.o, ekf.q, ekf.pose_covariance               # P: 6×6 over [δo, δθ] (base frame)

Implementation notes: the stacked rows are whitened (divided by their noise σ) so that R = I; the gain comes
from a Cholesky solve of S against [H P, ν] (no explicit inverse); small 3-vector work is done in Python
floats because a numpy call costs more than the arithmetic at that size. Where numba is installed,
:meth:`ObjectPoseEKF.step` and :meth:`ObjectPoseEKF.update` run the same step as one compiled kernel
(:mod:`pbvic.estimation.compiled`, tested against this Python step, which stays the reference:
``ObjectPoseEKF(..., compiled=False)`` or ``PBVIC_COMPILED=0``).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.linalg.lapack import dposv as _dposv
from scipy.special import gammaincinv  # chi2's quantile without importing scipy.stats (2 s at start)

from pbvic.objects import PAPER_LANDMARKS_O
from pbvic.spatial import as_quat, quat_exp_unchecked, quat_to_rot_unchecked, rot_to_quat_unchecked, skew_unchecked, as_vector
from pbvic.vision.camera import CameraModel

from .measurements import force_normal_unchecked, image_points_unchecked
from .surfaces import Surface

__all__ = ["EKFConfig", "ObjectPoseEKF", "StepReport", "chi2_quantile", "default_P0"]

_I3 = np.eye(3)
_I12 = np.eye(12)


def _exp_quat(tx: float, ty: float, tz: float) -> tuple:
    """``Exp(θ)`` as a quaternion of Python floats (w, x, y, z)."""
    a2 = tx * tx + ty * ty + tz * tz
    if a2 < 1e-16:
        return 1.0 - a2 / 8.0, 0.5 * tx, 0.5 * ty, 0.5 * tz
    a = math.sqrt(a2)
    s = math.sin(0.5 * a) / a
    return math.cos(0.5 * a), s * tx, s * ty, s * tz


def _rotate_quat_in_place(x: np.ndarray, tx: float, ty: float, tz: float):
    """``q ← normalise(Exp(θ) ⊗ q)`` on ``x[3:7]`` in Python floats; returns ``Exp(θ)`` as a float tuple."""
    a2 = tx * tx + ty * ty + tz * tz
    a = math.sqrt(a2)
    if a < 1e-8:
        ew, es = 1.0 - a2 / 8.0, 0.5
    else:
        ew, es = math.cos(0.5 * a), math.sin(0.5 * a) / a
    ex, ey, ez = es * tx, es * ty, es * tz
    qw, qx, qy, qz = x[3:7].tolist()
    nw = ew * qw - ex * qx - ey * qy - ez * qz
    nx = ew * qx + ex * qw + ey * qz - ez * qy
    ny = ew * qy - ex * qz + ey * qw + ez * qx
    nz = ew * qz + ex * qy - ey * qx + ez * qw
    inv = 1.0 / math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
    x[3:7] = (nw * inv, nx * inv, ny * inv, nz * inv)
    return ew, ex, ey, ez


def propagate_unchecked(x: np.ndarray, dt: float, F: np.ndarray, iv: int = 6) -> None:
    """Constant-twist propagation of the nominal state ``x = [o, q, v, ω]`` in place, and the error-state
    transition ``F`` (written in place; MATH §5.2 with the exact left Jacobian). ``iv`` is the index of δv
    in the error state (6, or 6 + the camera-bias states)."""
    # scalar work in Python floats: numpy calls on 3-vectors cost more than the arithmetic
    tx, ty, tz = (dt * x[10:13]).tolist()
    a2 = tx * tx + ty * ty + tz * tz
    a = math.sqrt(a2)
    ew, ex, ey, ez = _rotate_quat_in_place(x, tx, ty, tz)
    x[0:3] += dt * x[7:10]
    F[0:3, iv:iv + 3] = dt * _I3
    if a == 0.0:
        F[3:6, 3:6] = _I3
        F[3:6, iv + 3:iv + 6] = dt * _I3
    else:
        # Exp(Tω) = R(eq), and the left Jacobian of SO(3): δθ⁻ = Exp(Tω) δθ + T J_l(Tω) δω
        F[3:6, 3:6] = quat_to_rot_unchecked((ew, ex, ey, ez))
        if a < 1e-4:
            c1, c2 = 0.5, 1.0 / 6.0
        else:
            c1, c2 = (1.0 - math.cos(a)) / a2, (a - math.sin(a)) / (a2 * a)
        # J_l = I + c1 S + c2 S², S = S(th): S² = th thᵀ − a² I
        d0 = 1.0 - c2 * a2
        F[3:6, iv + 3:iv + 6] = (
            (dt * (d0 + c2 * tx * tx), dt * (c2 * tx * ty - c1 * tz), dt * (c2 * tx * tz + c1 * ty)),
            (dt * (c2 * ty * tx + c1 * tz), dt * (d0 + c2 * ty * ty), dt * (c2 * ty * tz - c1 * tx)),
            (dt * (c2 * tz * tx - c1 * ty), dt * (c2 * tz * ty + c1 * tx), dt * (d0 + c2 * tz * tz)),
        )


def _kernel_array(a: np.ndarray) -> np.ndarray:
    """``a`` as a writeable C array: the one kind the compiled step is compiled for (a read-only array, e.g. one
    decoded from a message buffer, or a strided view would compile another signature in the loop)."""
    f = a.flags
    return a if f.c_contiguous and f.writeable else np.array(a, order="C")


def chi2_quantile(p: float, dof: int) -> float:
    """The ``p`` quantile of the chi-square distribution with ``dof`` degrees of freedom (scipy.stats.chi2.ppf)."""
    return float(2.0 * gammaincinv(0.5 * dof, p))


@dataclass
class EKFConfig:
    """Tuning of :class:`ObjectPoseEKF`. Defaults are the paper's values (MATH §9)."""

    dt: float = 0.038  #: nominal step [s] (used when step() gets no dt); q_vel, q_omega are given per dt
    q_vel: float = 1e-8  #: Q_d entry of δv per nominal step dt [m²/s²] (scaled with the interval, see predict)
    q_omega: float = 1e-9  #: Q_d entry of δω per nominal step dt [rad²/s²]
    pixel_var: float = 2.5  #: Π_f per image coordinate [px²]
    normal_var: float = 5e-4  #: Π_h per component of n_h
    contact_var: float = 1e-6  #: Π_c (constraint) or Π_hq (paper) [m²]
    contact_model: str = "constraint"  #: "constraint" (MATH §4.2) or "paper" (δ_hq, §4.1)
    tip_radius: float = 0.0  #: r_s: 0 if p_q is the contact point, the tip-sphere radius if p_q is its centre
    undistort_first: bool = True  #: undistort the measured points, then use the pure pinhole model
    normal_mode: str = "tangent"  #: "tangent" (2 rows, 2-dof gate) or "full" (3 rows, 3-dof gate)
    #: a measured n_h further than this from the predicted normal is rejected (wrong sign; module docstring) [rad]
    normal_max_angle: float = math.radians(45.0)
    gate_prob: float = 0.99  #: chi-square gate probability per item
    gate_contact_rows: bool = True  #: gate n_h and the contact row (False only to reproduce [P], which had no gate)
    max_contact_rejections: int = 3  #: more consecutive rejections than this disable the contact rows
    z_min: float = 0.05  #: minimum depth of a usable landmark [m]
    image_margin: float = 2.0  #: a predicted landmark must lie this far inside the image [px]
    p0_pos_std: float = 0.01  #: P0 (§5.7) [m]
    p0_ang_std: float = math.radians(3.0)  #: [rad]
    p0_vel_var: float = 1e-6
    p0_omega_var: float = 1e-6
    #: camera-bias states: "none"; "translation" (3: the camera's position error, base frame); "pose"
    #: (6: position error and rotation error R_cam ← R_cam Exp(b_θ), camera frame). Vision alone cannot
    #: tell them from the object pose; contact rows can, and once learnt they keep the estimate corrected
    #: after the contact ends (self-calibration of the extrinsics).
    camera_bias: str = "none"
    bias_pos_std: float = 0.02  #: prior σ of the camera position error [m]
    bias_ang_std: float = math.radians(1.0)  #: prior σ of the camera rotation error [rad]

    @property
    def n_bias(self) -> int:
        return {"none": 0, "translation": 3, "pose": 6}[self.camera_bias]

    def validate(self) -> None:
        for name in ("dt", "pixel_var", "normal_var", "contact_var", "z_min", "p0_pos_std", "p0_ang_std",
                     "p0_vel_var", "p0_omega_var"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"EKFConfig.{name}: expected a positive finite number, got {v!r}")
        for name in ("q_vel", "q_omega", "tip_radius", "image_margin"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"EKFConfig.{name}: expected a finite number ≥ 0, got {v!r}")
        if self.contact_model not in ("constraint", "paper"):
            raise ValueError(f"EKFConfig.contact_model: expected 'constraint' or 'paper', got {self.contact_model!r}")
        if self.camera_bias not in ("none", "translation", "pose"):
            raise ValueError(f"EKFConfig.camera_bias: expected 'none', 'translation' or 'pose', got {self.camera_bias!r}")
        for name in ("bias_pos_std", "bias_ang_std"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"EKFConfig.{name}: expected a positive finite number, got {v!r}")
        if self.normal_mode not in ("tangent", "full"):
            raise ValueError(f"EKFConfig.normal_mode: expected 'tangent' or 'full', got {self.normal_mode!r}")
        a = self.normal_max_angle
        if not (isinstance(a, (int, float)) and 0.0 < a <= 0.5 * math.pi):
            raise ValueError(f"EKFConfig.normal_max_angle: expected 0 < angle ≤ π/2 [rad], got {a!r}")
        if not (0.0 < self.gate_prob < 1.0):
            raise ValueError(f"EKFConfig.gate_prob: expected 0 < p < 1, got {self.gate_prob!r}")
        if not (isinstance(self.max_contact_rejections, int) and self.max_contact_rejections >= 0):
            raise ValueError(f"EKFConfig.max_contact_rejections: expected an int ≥ 0, got {self.max_contact_rejections!r}")


def default_P0(cfg: EKFConfig, n_cameras: int = 1) -> np.ndarray:
    """``P0 = diag((10 mm)² I₃, (3°)² I₃, 10⁻⁶ I₃, 10⁻⁶ I₃)`` (MATH §5.7) with the config's values, and the
    camera-bias priors between the pose and the velocity blocks when the config has bias states (one block
    of ``cfg.n_bias`` per camera)."""
    bias = [np.full(3, cfg.bias_pos_std**2), np.full(3, cfg.bias_ang_std**2)][: cfg.n_bias // 3] * n_cameras
    return np.diag(np.concatenate([np.full(3, cfg.p0_pos_std**2), np.full(3, cfg.p0_ang_std**2), *bias,
                                   np.full(3, cfg.p0_vel_var), np.full(3, cfg.p0_omega_var)]))


@dataclass
class StepReport:
    """What one update did. Item names: ``"pt0"…"pt7"`` (landmarks), ``"n_h"``, ``"contact"`` (the
    constraint row or the paper's δ_hq, see ``contact_model``)."""

    used: list = field(default_factory=list)  #: items in the joint update
    rejected: list = field(default_factory=list)  #: items that failed the chi-square gate
    dropped: dict = field(default_factory=dict)  #: name → reason (not_seen, out_of_view, invalid, disabled)
    d2: dict = field(default_factory=dict)  #: name → d² of every gated item
    nis: float = 0.0  #: total NIS νᵀS⁻¹ν of the accepted set
    dof: int = 0  #: rows in the joint update
    contact_model: str = "constraint"
    contact_enabled: bool = True  #: False once the contact rows are disabled (after this step)
    n_h_reversed: bool = False  #: n_h rejected: further than normal_max_angle from the predicted normal
    camera: int = 0  #: the camera whose landmarks the step used (index into ObjectPoseEKF.cameras)

    @property
    def n_points(self) -> int:
        return sum(1 for u in self.used if u.startswith("pt"))


class ObjectPoseEKF:
    """Error-state EKF of an object pose seen by a fixed (eye-to-hand) camera, with force/joint data in contact.

    State: ``o`` (3), ``q`` (4, [w,x,y,z]), ``v`` (3), ``w`` (3) in the base frame, ``P`` (12×12) over
    ``[δo, δθ, δv, δω]``; with ``camera_bias`` the camera's position error ``b_t`` and rotation error
    ``R_b`` join it, and ``P`` is over ``[δo, δθ, δb, δv, δω]``.

    Several cameras (``camera`` a list or tuple of CameraModel, each fixed in the base frame): each step
    updates with one camera's landmarks (``step(..., camera=i)``); with ``camera_bias`` each camera has its own
    bias states, ``P`` over ``[δo, δθ, δb_0, δb_1, …, δv, δω]`` (``b_ts[i]``, ``R_bs[i]``; ``b_t`` and ``R_b``
    are camera 0's). One camera (a CameraModel, or a list of one) is the single-camera filter, bit for bit;
    the compiled kernel covers one camera only, so several run the Python reference.

    ``compiled``: run :meth:`step` and :meth:`update` as the compiled kernel (None: where numba is installed, the
    kernel covers the configuration and ``PBVIC_COMPILED`` is not 0; True: required; False: the reference)."""

    def __init__(self, camera: CameraModel | list | tuple, surface: Surface, landmarks_o=PAPER_LANDMARKS_O,
                 config: EKFConfig | None = None, compiled: bool | None = None):
        cameras = list(camera) if isinstance(camera, (list, tuple)) else [camera]
        if not cameras or not all(isinstance(c, CameraModel) for c in cameras):
            raise ValueError("ObjectPoseEKF camera: expected a CameraModel or a non-empty list of CameraModel")
        camera = cameras[0]
        if not isinstance(surface, Surface):
            raise ValueError("ObjectPoseEKF surface: expected a Surface")
        lm = np.array(landmarks_o, dtype=float)
        if lm.ndim != 2 or lm.shape[1] != 3 or lm.shape[0] < 4 or not np.all(np.isfinite(lm)):
            raise ValueError(f"ObjectPoseEKF landmarks_o: expected a finite N×3 array with N ≥ 4, got shape {lm.shape}")
        self.cfg = config if config is not None else EKFConfig()
        self.cfg.validate()
        self.cameras = cameras
        self.n_cameras = nc = len(cameras)
        self.camera = camera  # camera 0
        self.surface = surface
        self.landmarks_o = lm
        self.n_landmarks = lm.shape[0]
        self._pt_names = [f"pt{j}" for j in range(self.n_landmarks)]
        p = self.cfg.gate_prob
        self._thr1, self._thr2, self._thr3 = (chi2_quantile(p, k) for k in (1, 2, 3))
        self._nbc = nbc = self.cfg.n_bias  # bias states per camera
        self.nb = nb = nbc * nc
        self._nm = nm = 6 + nb  # error states the measurements see (pose and camera bias)
        self._n = n = 12 + nb
        self._Qd = np.diag(np.r_[np.zeros(nm), np.full(3, self.cfg.q_vel), np.full(3, self.cfg.q_omega)])
        self._Qd_dt, self._q_dt = self._Qd, self.cfg.dt  # Q_d scaled to the last interval (predict)
        # preallocated work buffers for the stacked update (≤ 2N + 3 + 1 rows)
        mmax = 2 * self.n_landmarks + 4
        self._H = np.zeros((mmax, nm))
        self._nu = np.zeros(mmax)
        self._isig_px = 1.0 / math.sqrt(self.cfg.pixel_var)
        self._isig_n = 1.0 / math.sqrt(self.cfg.normal_var)
        self._isig_c = 1.0 / math.sqrt(self.cfg.contact_var)
        self._F = np.eye(n)
        self._A = np.eye(n)
        self._I12_6 = np.ascontiguousarray(np.eye(n)[:, :nm])
        self._rhs = np.zeros((mmax, n + 1))
        self._G = np.eye(n)  # the covariance reset of the camera-bias filter (_chart_reset)
        self._Rcs = [c.R_base_cam.copy() for c in cameras]
        self._ocs = [c.p_base_cam.copy() for c in cameras]
        self._Rc, self._oc = self._Rcs[0], self._ocs[0]
        self._Sp = np.zeros((self.n_landmarks, 3, 3))
        self.b_ts = [np.zeros(3) for _ in cameras]  # camera position errors (base frame) [m]
        self.R_bs = [np.eye(3) for _ in cameras]  # camera rotation errors, R_cam,true = R_cam R_b
        mg = self.cfg.image_margin
        self._pixR = self.cfg.pixel_var * np.eye(2)
        self._flip = np.array([1.0, -1.0])
        self._uv_bounds = [(np.array([mg - 0.5, mg - 0.5]), np.array([c.width - 0.5 - mg, c.height - 0.5 - mg]))
                           for c in cameras]
        self._uv_lo, self._uv_hi = self._uv_bounds[0]
        # nominal state [o (3), q (4), v (3), ω (3)] in one buffer
        self.x = np.zeros(13)
        self.x[3] = 1.0
        self.P = default_P0(self.cfg, nc)
        self.initialized = False
        self._contact_enabled = True
        self._contact_reject_run = 0
        self.n_h_reversed = 0  # n_h rejected for pointing against the predicted normal (since construction)
        self._cos_normal_max = math.cos(self.cfg.normal_max_angle)
        self._item_names = [*self._pt_names, "n_h", "contact"]
        self._kernel = self._compiled_kernel(compiled)

    def _compiled_kernel(self, compiled: bool | None):
        """The compiled step (pbvic/estimation/compiled.py) where numba is installed and it covers this filter,
        None for the reference; ``compiled`` True requires it, False asks for the reference, and so does the
        environment variable ``PBVIC_COMPILED=0`` (the rule of pbvic.control.clik.make_clik)."""
        if compiled is None and os.environ.get("PBVIC_COMPILED", "1") == "0":
            compiled = False
        if compiled is False:
            return None
        from . import compiled as comp

        why = comp.unsupported(self) if comp.AVAILABLE else "numba is not installed"
        if why:
            if compiled:
                raise ValueError(f"compiled EKF: {why}")
            return None
        self._geo = comp.geometry(self)
        self._ist = np.zeros(self.n_landmarks + 6, dtype=np.int64)
        self._d2 = np.zeros(self.n_landmarks + 3)
        self._no_points = np.zeros((self.n_landmarks, 2))
        self._no_vec = np.zeros(3)
        self._comp = comp
        comp.warm_up(self)
        return comp.ekf_step

    @property
    def compiled(self) -> bool:
        """True if :meth:`step` and :meth:`update` run the compiled kernel (False: the Python reference)."""
        return self._kernel is not None

    # --- state access -----------------------------------------------------------------------------------
    @property
    def b_t(self) -> np.ndarray:
        """Camera 0's position error (base frame) [m] (``b_ts[i]`` for camera i)."""
        return self.b_ts[0]

    @b_t.setter
    def b_t(self, value) -> None:
        self.b_ts[0] = value

    @property
    def R_b(self) -> np.ndarray:
        """Camera 0's rotation error, ``R_cam,true = R_cam R_b`` (``R_bs[i]`` for camera i)."""
        return self.R_bs[0]

    @R_b.setter
    def R_b(self, value) -> None:
        self.R_bs[0] = value

    def _camera_index(self, camera) -> int:
        if not (isinstance(camera, (int, np.integer)) and not isinstance(camera, bool)
                and 0 <= camera < self.n_cameras):
            raise ValueError(f"camera: expected an index 0…{self.n_cameras - 1}, got {camera!r}")
        return int(camera)

    @property
    def o(self) -> np.ndarray:
        """Estimated object position (base frame) [m]."""
        return self.x[0:3].copy()

    @property
    def q(self) -> np.ndarray:
        """Estimated object orientation, unit quaternion [w, x, y, z] (base ← object)."""
        return self.x[3:7].copy()

    @property
    def v(self) -> np.ndarray:
        return self.x[7:10].copy()

    @property
    def w(self) -> np.ndarray:
        return self.x[10:13].copy()

    @property
    def R(self) -> np.ndarray:
        return quat_to_rot_unchecked(self.x[3:7])

    @property
    def base_T_obj(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.R
        T[:3, 3] = self.x[0:3]
        return T

    @property
    def pose_covariance(self) -> np.ndarray:
        """6×6 covariance of ``[δo; δθ]`` (global angular error)."""
        return self.P[:6, :6].copy()

    @property
    def contact_enabled(self) -> bool:
        return self._contact_enabled

    def predicted_points(self, distort: bool = True, camera: int = 0):
        """Predicted landmark pixels at the current estimate and their innovation covariances, for matching
        detections to landmarks (nearest neighbour inside the gate, MATH §2.1): ``(uv N×2, S N×2×2, visible N)``.
        ``distort=True`` gives raw-image pixels (compare with raw detections). Call after :meth:`predict`
        to match the image of the coming update. ``camera``: which camera's image."""
        c = self._camera_index(camera)
        R = quat_to_rot_unchecked(self.x[3:7].tolist())
        uv, J, z = self._points_model(self.x[0:3], R, bool(distort), c)
        nm = self._nm
        S = J @ self.P[:nm, :nm] @ J.transpose(0, 2, 1) + self._pixR
        lo, hi = self._uv_bounds[c]
        vis = (z > self.cfg.z_min) & ((uv >= lo) & (uv <= hi)).all(axis=1)
        return uv, S, vis

    def _points_model(self, o, R, distort: bool, camera: int = 0):
        """uv, J (N×2×nm: pose and camera-bias columns) and depth of the landmarks, seen by camera ``camera``
        corrected by its bias states: the model camera sees the equivalent object pose
        ``o' = o_c + E(o − o_c − b_t)``, ``R' = E R`` with ``E = R_c R_bᵀ R_cᵀ``. The other cameras' bias
        columns are zero."""
        cam = self.cameras[camera]
        if not self.nb:
            return image_points_unchecked(o, R, self.landmarks_o, cam, distort)
        Rc, oc = cam.R_base_cam, cam.p_base_cam
        b_t, R_b = self.b_ts[camera], self.R_bs[camera]
        E = Rc @ R_b.T @ Rc.T
        o_eq = oc + E @ (o - oc - b_t)
        R_eq = E @ R
        uv, Jq, z = image_points_unchecked(o_eq, R_eq, self.landmarks_o, cam, distort)
        n = Jq.shape[0]
        ib = 6 + camera * self._nbc  # this camera's bias columns
        J = np.empty((n, 2, self._nm)) if self.n_cameras == 1 else np.zeros((n, 2, self._nm))
        np.matmul(Jq[..., :3], E, out=J[..., :3])  # δo' = E δo, δθ' = E δθ
        np.matmul(Jq[..., 3:], E, out=J[..., 3:6])
        J[..., ib:ib + 3] = -J[..., :3]  # the camera moved by δb_t moves the object by −δb_t relative to it
        if self._nbc == 6:
            # R_b ← R_b Exp(δφ): the camera-frame point changes by S(p_c) δφ, pixels by J_pix S(p_c) δφ
            p_c = (o_eq + self.landmarks_o @ R_eq.T - oc) @ Rc
            J_pix = Jq[..., :3] @ Rc
            Sp = self._Sp  # S(p_c) per landmark: rows m S(p) = m × p (a batched product beats np.cross here)
            Sp[:, 0, 1], Sp[:, 0, 2], Sp[:, 1, 2] = -p_c[:, 2], p_c[:, 1], -p_c[:, 0]
            Sp[:, 1, 0], Sp[:, 2, 0], Sp[:, 2, 1] = p_c[:, 2], -p_c[:, 1], p_c[:, 0]
            np.matmul(J_pix, Sp, out=J[..., ib + 3:ib + 6])
        return uv, J, z

    def reset_contact(self) -> None:
        """Re-enable the contact rows (after they were disabled by repeated rejections)."""
        self._contact_enabled = True
        self._contact_reject_run = 0

    # --- initialisation ---------------------------------------------------------------------------------
    def initialize(self, o, q, v=(0.0, 0.0, 0.0), w=(0.0, 0.0, 0.0), P0=None) -> None:
        x = np.empty(13)
        x[0:3] = as_vector(o, 3, "initialize o")
        qq = as_quat(q, "initialize q")
        x[3:7] = qq / math.sqrt(float(qq @ qq))
        x[7:10] = as_vector(v, 3, "initialize v")
        x[10:13] = as_vector(w, 3, "initialize w")
        if P0 is None:
            self.P = default_P0(self.cfg, self.n_cameras)
        else:
            P0 = np.array(P0, dtype=float)
            n = self._n
            if P0.shape != (n, n) or not np.all(np.isfinite(P0)) or np.abs(P0 - P0.T).max() > 1e-12 * max(1.0, np.abs(P0).max()):
                raise ValueError(f"initialize P0: expected a finite symmetric {n}×{n} matrix")
            if np.linalg.eigvalsh(P0).min() <= 0:
                raise ValueError("initialize P0: expected a positive definite matrix")
            self.P = P0
        self.x = x
        self.b_ts = [np.zeros(3) for _ in self.cameras]
        self.R_bs = [np.eye(3) for _ in self.cameras]
        self.initialized = True
        self.reset_contact()

    def initialize_from_points(self, points_uv, P0=None, pose_cov_from_pnp: bool = False, camera: int = 0):
        """Initialise the pose from one image by planar PnP (``cv2.solvePnP``, ``SOLVEPNP_IPPE``; SQPnP where IPPE
        fails or the landmarks are not coplanar) on the
        (undistorted) points in the object's landmark order; NaN rows are ignored, ≥ 4 points needed.
        Velocities 0, ``P0`` per MATH §5.7 (or the given ``P0``). Returns the RMS reprojection error [px].

        A single-image planar PnP is weak along the viewing ray: at 1.2 m with 8 points and 2.5 px² it is off
        by 1–3 cm, more than §5.7's 10 mm. ``pose_cov_from_pnp=True`` replaces the pose block of P0 by the
        PnP's own covariance ``(Jᵀ Π⁻¹ J)⁻¹`` (plus the §5.7 diagonal), which keeps the start consistent.

        With camera-bias states (and no ``P0`` given) that pose prior is one on the pose relative to the
        camera: P starts with the pose correlated with the camera error (:meth:`_correlate_pose_with_bias`).
        ``camera``: the camera that took the image (its bias states are the ones correlated)."""
        c = self._camera_index(camera)
        uv = self._check_points(points_uv)
        ok = np.isfinite(uv).all(axis=1)
        if ok.sum() < 4:
            raise ValueError(f"initialize_from_points: need at least 4 visible points, got {int(ok.sum())}")
        cam = self.cameras[c]
        und = cam._undistort(uv[ok])
        obj = np.ascontiguousarray(self.landmarks_o[ok])
        K = cam.K
        planar = np.ptp(obj[:, 2]) < 1e-12 and abs(obj[0, 2]) < 1e-12
        img = np.ascontiguousarray(und).reshape(-1, 1, 2)
        good = False
        if planar:
            good, rvec, tvec = cv2.solvePnP(obj, img, K, np.zeros(5), flags=cv2.SOLVEPNP_IPPE)
            # IPPE returns NaN for some views of a plane (OpenCV 5.1: the pattern seen 140° about its x axis,
            # a plate tilted by 10° under the shipped camera): SQPnP then
            good = bool(good) and bool(np.isfinite(rvec).all() and np.isfinite(tvec).all())
        if not good:
            # SQPnP is globally optimal for any layout (the iterative solver's own DLT start lands in the wrong
            # one of a near-planar pose's two minima); Levenberg–Marquardt refines it
            good, rvec, tvec = cv2.solvePnP(obj, img, K, np.zeros(5), flags=cv2.SOLVEPNP_SQPNP)
            if good:
                rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, np.zeros(5), rvec, tvec)
                good = bool(np.isfinite(rvec).all() and np.isfinite(tvec).all())
        if not good:
            raise ValueError("initialize_from_points: solvePnP found no solution")
        cam_R_obj, _ = cv2.Rodrigues(rvec)
        R_bc = cam.R_base_cam
        base_R_obj = R_bc @ cam_R_obj
        o = R_bc @ tvec.ravel() + cam.p_base_cam
        self.initialize(o, rot_to_quat_unchecked(base_R_obj), P0=P0)
        if pose_cov_from_pnp:
            _, J, _ = image_points_unchecked(self.x[0:3], base_R_obj, obj, cam, False)
            J2 = J.reshape(-1, 6)
            self.P[:6, :6] += np.linalg.inv(J2.T @ J2 / self.cfg.pixel_var)
            self.P = 0.5 * (self.P + self.P.T)
        if self.nb and P0 is None:
            self._correlate_pose_with_bias(c)
        proj, _ = cv2.projectPoints(obj, rvec, tvec, K, np.zeros(5))
        return float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - und) ** 2, axis=1))))

    def _correlate_pose_with_bias(self, camera: int = 0) -> None:
        """Make the PnP prior what it is with camera-bias states: a prior on the pose *relative to the
        camera*. The PnP of the first image sees the object through the model camera, so its pose error is
        the relative-pose error ``δy`` (covariance: the pose block of P) minus what the camera's own error
        does: ``δx = δy − B δb`` with ``B = ∂y/∂b`` at ``b = 0``, ``δo' = −δb_t + S(o − o_c) R_c δb_θ``,
        ``δθ' = −R_c δb_θ``. Left block-diagonal, P would claim an absolute-pose prior that no
        measurement gave, independent of the bias: the pose would come out overconfident by the bias's share.
        With several cameras only the imaging camera's bias (``camera``) enters."""
        nb = self._nbc
        cam = self.cameras[camera]
        ib = 6 + camera * nb
        B = np.zeros((6, nb))
        B[:3, :3] = -_I3
        if nb == 6:
            Rc = cam.R_base_cam
            B[:3, 3:] = skew_unchecked(self.x[0:3] - cam.p_base_cam) @ Rc
            B[3:, 3:] = -Rc
        T = np.eye(self._n)
        T[:6, ib:ib + nb] = -B
        P = T @ self.P @ T.T
        self.P = 0.5 * (P + P.T)

    # --- prediction -------------------------------------------------------------------------------------
    def predict(self, dt: float | None = None) -> None:
        """Constant-twist prediction over ``dt`` seconds (MATH §5.2), ``P⁻ = F P Fᵀ + (dt / cfg.dt) Q_d``.

        ``Q_d`` (``q_vel``, ``q_omega``) is the paper's noise per nominal step ``cfg.dt``, so at
        ``dt = cfg.dt`` it is added unchanged. In continuous time the twist is a random walk, ``v̇ = w_v``,
        ``ω̇ = w_ω`` with white noise of spectral density ``q_vel / cfg.dt`` [m²/s³] and ``q_omega / cfg.dt``
        [rad²/s³]; over an interval dt that adds ``dt · q / cfg.dt`` to the twist's covariance, whatever dt is
        (a dropped frame doubles it). As in the paper, the share this noise leaves on the pose within the
        interval (``(q / cfg.dt) dt³/3``) is neglected: 5·10⁻¹² m² over a 38 ms step."""
        dt = self.cfg.dt if dt is None else float(dt)
        if not (math.isfinite(dt) and dt >= 0.0):
            raise ValueError(f"predict dt: expected a finite number ≥ 0, got {dt}")
        F = self._F
        propagate_unchecked(self.x, dt, F, self._nm)
        P = F @ self.P @ F.T
        if dt != self._q_dt:
            self._Qd_dt, self._q_dt = self._Qd * (dt / self.cfg.dt), dt
        P += self._Qd_dt
        self.P = P

    # --- update -----------------------------------------------------------------------------------------
    def _check_points(self, points_uv) -> np.ndarray:
        uv = np.asarray(points_uv, dtype=float)
        if uv.shape != (self.n_landmarks, 2):
            raise ValueError(f"points: expected a {self.n_landmarks}×2 array (NaN rows = not seen), got shape {uv.shape}")
        return uv

    def step(self, points_uv=None, n_h=None, p_q=None, dt: float | None = None,
             points_undistorted: bool = False, camera: int = 0) -> StepReport:
        """One estimation step: :meth:`predict` (``dt`` s, default ``cfg.dt``) then :meth:`update` (with
        camera ``camera``'s landmarks)."""
        if not self.initialized:
            raise ValueError("step: the filter is not initialised (call initialize or initialize_from_points)")
        if self._kernel is not None:
            if camera != 0:
                self._camera_index(camera)  # the kernel has one camera: anything else is out of range
            dt = self.cfg.dt if dt is None else float(dt)
            if not (math.isfinite(dt) and dt >= 0.0):
                raise ValueError(f"predict dt: expected a finite number ≥ 0, got {dt}")
            return self._compiled_step(points_uv, n_h, p_q, points_undistorted, dt)
        c = self._camera_index(camera)  # checked before the prediction changes the state
        self.predict(dt)
        return self.update(points_uv, n_h, p_q, points_undistorted, c)

    def update(self, points_uv=None, n_h=None, p_q=None, points_undistorted: bool = False,
               camera: int = 0) -> StepReport:
        """Gate every item against the prior, then one joint Joseph-form update with the accepted set.

        ``points_uv``: N×2 measured pixels in landmark order, NaN rows not seen; raw (distorted) pixels, or
        already undistorted ones with ``points_undistorted=True`` (then the pinhole model is used).
        ``n_h``: measured force direction ``h_e/‖h_e‖`` (3,), only in established contact.
        ``p_q``: tip point from the measured joints (3,), base frame; without it no contact row is used.
        ``camera``: the index of the camera that took the points (several cameras; 0 with one).
        Non-finite measurement values are dropped (reported as ``invalid``), wrong shapes raise ValueError."""
        if not self.initialized:
            raise ValueError("update: the filter is not initialised (call initialize or initialize_from_points)")
        if self._kernel is not None:
            if camera != 0:
                self._camera_index(camera)  # the kernel has one camera: anything else is out of range
            return self._compiled_step(points_uv, n_h, p_q, points_undistorted, -1.0)
        c = self._camera_index(camera)
        cfg = self.cfg
        rep = StepReport(contact_model=cfg.contact_model, camera=c)
        dropped = rep.dropped
        d2s = rep.d2
        used = rep.used
        rejected = rep.rejected
        if points_uv is not None:
            uv_meas = self._check_points(points_uv)
        if n_h is not None:
            n_h = np.asarray(n_h, dtype=float)
            if n_h.shape != (3,):
                raise ValueError(f"n_h: expected shape (3,), got {n_h.shape}")
        if p_q is not None:
            p_q = np.asarray(p_q, dtype=float)
            if p_q.shape != (3,):
                raise ValueError(f"p_q: expected shape (3,), got {p_q.shape}")

        x = self.x
        o = x[0:3]
        R = quat_to_rot_unchecked(x[3:7].tolist())  # floats: faster than numpy scalars
        P = self.P
        Ppp = P[:6, :6]
        H, nu = self._H, self._nu  # rows are stored whitened (divided by their noise σ): R = I
        m = 0

        # --- image points: vectorised prediction, Jacobians and per-point gates ---
        if points_uv is not None:
            cam = self.cameras[c]
            if points_undistorted:
                meas = uv_meas
                pred, J, z = self._points_model(o, R, False, c)
            elif cfg.undistort_first:
                meas = cam._undistort(uv_meas)
                pred, J, z = self._points_model(o, R, False, c)
            else:
                meas = uv_meas
                pred, J, z = self._points_model(o, R, True, c)
            nl = self.n_landmarks
            nm = self._nm
            nu_all = meas - pred  # NaN rows: not seen
            J2 = J.reshape(2 * nl, nm)
            JP = J2 @ P[:nm, :nm]
            sd = (JP * J2).sum(axis=1).tolist()  # [s00, s11] of each point's 2×2 S, interleaved
            s01 = (JP[0::2] * J2[1::2]).sum(axis=1).tolist()
            pv = cfg.pixel_var
            lo_u, lo_v = self._uv_bounds[c][0].tolist()
            hi_u, hi_v = self._uv_bounds[c][1].tolist()
            zmin = cfg.z_min
            names = self._pt_names
            thr = self._thr2
            acc = []
            # per-point gate in Python floats (8 tiny 2×2 problems: cheaper than a dozen numpy calls)
            for j, (e0, e1), (pu, pvv), zj in zip(range(nl), nu_all.tolist(), pred.tolist(), z.tolist()):
                if not (math.isfinite(e0) and math.isfinite(e1)):
                    dropped[names[j]] = "not_seen" if np.isnan(uv_meas[j]).any() else "invalid"
                    continue
                if not (zj > zmin and lo_u <= pu <= hi_u and lo_v <= pvv <= hi_v):
                    dropped[names[j]] = "out_of_view"
                    continue
                a00 = sd[2 * j] + pv
                a11 = sd[2 * j + 1] + pv
                a01 = s01[j]
                dd = (a11 * e0 * e0 - 2.0 * a01 * e0 * e1 + a00 * e1 * e1) / (a00 * a11 - a01 * a01)
                d2s[names[j]] = dd
                if dd <= thr:
                    acc.append(j)
                    used.append(names[j])
                else:
                    rejected.append(names[j])
            k = len(acc)
            if k == nl:
                np.multiply(J2, self._isig_px, out=H[:2 * nl])
                np.multiply(nu_all.ravel(), self._isig_px, out=nu[:2 * nl])
            elif k:
                np.multiply(J[acc].reshape(2 * k, nm), self._isig_px, out=H[:2 * k])
                np.multiply(nu_all[acc].ravel(), self._isig_px, out=nu[:2 * k])
            m = 2 * k

        # --- contact rows: n_h and the constraint / paper δ_hq ---
        if p_q is None:
            if n_h is not None:
                dropped["n_h"] = "no_tip_point"
            # no contact data: contact is lost, the rows are re-armed for the next contact
            self._contact_enabled = True
            self._contact_reject_run = 0
        elif not self._contact_enabled:
            if n_h is not None:
                dropped["n_h"] = "disabled"
            dropped["contact"] = "disabled"
        elif not math.isfinite(float(p_q.sum())):
            if n_h is not None:
                dropped["n_h"] = "invalid"
            dropped["contact"] = "invalid"
        else:
            # 3-vector work in Python floats (cheaper than numpy calls at this size)
            surf = self.surface
            ox, oy, oz = o.tolist()
            px, py, pz = p_q.tolist()
            rx, ry, rz = px - ox, py - oy, pz - oz
            nm = None
            if n_h is not None:
                hx, hy, hz = n_h.tolist()
                nn = math.sqrt(hx * hx + hy * hy + hz * hz)
                if math.isfinite(nn) and nn > 1e-9:
                    nm = (hx / nn, hy / nn, hz / nn)
                else:
                    dropped["n_h"] = "invalid"
            if surf.flat:
                Jh = None
                nx, ny, nz = R[:, 2].tolist()  # n_h = R_o e3, J^ν_h = [0, −S(n_h)]
            else:
                n_arr, Jh, _, _ = force_normal_unchecked(o, R, p_q, surf)
                nx, ny, nz = n_arr.tolist()
            any_contact_reject = False
            if nm is not None:
                if cfg.normal_mode == "tangent":
                    # orthonormal basis (b1, b2 = n × b1) of the tangent plane of the predicted normal
                    if abs(nx) < 0.9:
                        b1x, b1y, b1z = 1.0 - nx * nx, -nx * ny, -nx * nz
                    else:
                        b1x, b1y, b1z = -ny * nx, 1.0 - ny * ny, -ny * nz
                    ib = 1.0 / math.sqrt(b1x * b1x + b1y * b1y + b1z * b1z)
                    b1x, b1y, b1z = b1x * ib, b1y * ib, b1z * ib
                    b2x, b2y, b2z = ny * b1z - nz * b1y, nz * b1x - nx * b1z, nx * b1y - ny * b1x
                    nun = (b1x * nm[0] + b1y * nm[1] + b1z * nm[2], b2x * nm[0] + b2y * nm[1] + b2z * nm[2])
                    if Jh is None:
                        # plane: rows bᵢᵀ[0, −S(n)] = [0, (n × bᵢ)ᵀ] = [0, b2ᵀ], [0, −b1ᵀ]
                        Hn = ((0.0, 0.0, 0.0, b2x, b2y, b2z), (0.0, 0.0, 0.0, -b1x, -b1y, -b1z))
                        (p00, p01, p02), (p10, p11, p12), (p20, p21, p22) = Ppp[3:, 3:].tolist()
                        u0 = (p00 * b2x + p01 * b2y + p02 * b2z, p10 * b2x + p11 * b2y + p12 * b2z,
                              p20 * b2x + p21 * b2y + p22 * b2z)
                        u1 = (p00 * b1x + p01 * b1y + p02 * b1z, p10 * b1x + p11 * b1y + p12 * b1z,
                              p20 * b1x + p21 * b1y + p22 * b1z)
                        a00 = b2x * u0[0] + b2y * u0[1] + b2z * u0[2]
                        a11 = b1x * u1[0] + b1y * u1[1] + b1z * u1[2]
                        a01 = -(b1x * u0[0] + b1y * u0[1] + b1z * u0[2])
                    else:
                        B = np.array(((b1x, b1y, b1z), (b2x, b2y, b2z)))
                        Hn = B @ Jh
                        (a00, a01), (_, a11) = (Hn @ Ppp @ Hn.T).tolist()
                    a00 += cfg.normal_var
                    a11 += cfg.normal_var
                    e0, e1 = nun
                    dd = (a11 * e0 * e0 - 2.0 * a01 * e0 * e1 + a00 * e1 * e1) / (a00 * a11 - a01 * a01)
                    thr = self._thr2
                    k = 2
                else:
                    if Jh is None:
                        Jh = np.zeros((3, 6))
                        Jh[:, 3:] = -skew_unchecked(np.array((nx, ny, nz)))
                    Hn = Jh
                    nun = (nm[0] - nx, nm[1] - ny, nm[2] - nz)
                    Sn = Hn @ Ppp @ Hn.T
                    Sn.flat[::4] += cfg.normal_var
                    dd = float(np.dot(nun, np.linalg.solve(Sn, nun)))
                    thr = self._thr3
                    k = 3
                d2s["n_h"] = dd
                if nm[0] * nx + nm[1] * ny + nm[2] * nz < self._cos_normal_max:
                    # against the prediction: the tangent residual (length sin α) may still pass the gate
                    rejected.append("n_h")
                    rep.n_h_reversed = True
                    self.n_h_reversed += 1
                    any_contact_reject = True
                    nm = None  # nor is it a normal for the paper's δ_hq
                elif dd <= thr or not cfg.gate_contact_rows:
                    np.multiply(Hn, self._isig_n, out=H[m:m + k, :6])
                    H[m:m + k, 6:] = 0.0  # contact rows do not see the camera
                    np.multiply(nun, self._isig_n, out=nu[m:m + k])
                    m += k
                    used.append("n_h")
                else:
                    rejected.append("n_h")
                    any_contact_reject = True
            # contact row
            hc = None
            if cfg.contact_model == "constraint":
                # J^ν_c = n_hᵀ[−I, S(r)] = [−nᵀ, (n × r)ᵀ]; value r_s, prediction φ/‖∇φ‖
                hc = (-nx, -ny, -nz, ny * rz - nz * ry, nz * rx - nx * rz, nx * ry - ny * rx)
                if surf.flat:
                    g = nx * rx + ny * ry + nz * rz
                else:
                    g = float(surf._signed_distance(R.T @ (p_q - o)))
                resid = cfg.tip_radius - g
            elif nm is not None:
                # [P] eq. 26 in screw form, predicted value n̂ᵀô + r_s, measured n_measᵀ p_q
                if Jh is None:  # plane: [nᵀ, (n × o)ᵀ]
                    hc = (nx, ny, nz, ny * oz - nz * oy, nz * ox - nx * oz, nx * oy - ny * ox)
                else:
                    hc = p_q @ Jh
                    hc[:3] += (nx, ny, nz)
                    hc[3:] += (ry * nz - rz * ny, rz * nx - rx * nz, rx * ny - ry * nx)
                    hc = hc.tolist()
                resid = (nm[0] * px + nm[1] * py + nm[2] * pz) - (nx * ox + ny * oy + nz * oz + cfg.tip_radius)
            else:
                dropped["contact"] = "needs_n_h"
            if hc is not None:
                hca = np.array(hc)
                sc = float(hca @ (Ppp @ hca)) + cfg.contact_var
                dd = resid * resid / sc
                d2s["contact"] = dd
                if dd <= self._thr1 or not cfg.gate_contact_rows:
                    isc = self._isig_c
                    H[m, :6] = (hc[0] * isc, hc[1] * isc, hc[2] * isc, hc[3] * isc, hc[4] * isc, hc[5] * isc)
                    H[m, 6:] = 0.0
                    nu[m] = resid * isc
                    m += 1
                    used.append("contact")
                else:
                    rejected.append("contact")
                    any_contact_reject = True
            if any_contact_reject:
                self._contact_reject_run += 1
                if self._contact_reject_run > cfg.max_contact_rejections:
                    self._contact_enabled = False
            elif "n_h" in used or "contact" in used:
                self._contact_reject_run = 0

        rep.contact_enabled = self._contact_enabled
        if m:
            self._joint_update(m, rep)
        return rep

    def _compiled_step(self, points_uv, n_h, p_q, points_undistorted: bool, dt: float) -> StepReport:
        """:meth:`step` (``dt`` ≥ 0) or :meth:`update` (``dt`` < 0) through the kernel, the same checks."""
        comp = self._comp
        mask = 0
        uv, nh, pq = self._no_points, self._no_vec, self._no_vec
        if points_uv is not None:
            uv = _kernel_array(self._check_points(points_uv))
            mask = comp.HAS_POINTS | (comp.UNDISTORTED if points_undistorted else 0)
        if n_h is not None:
            nh = _kernel_array(np.asarray(n_h, dtype=float))
            if nh.shape != (3,):
                raise ValueError(f"n_h: expected shape (3,), got {nh.shape}")
            mask |= comp.HAS_NH
        if p_q is not None:
            pq = _kernel_array(np.asarray(p_q, dtype=float))
            if pq.shape != (3,):
                raise ValueError(f"p_q: expected shape (3,), got {pq.shape}")
            mask |= comp.HAS_PQ
        nl, ist, d2 = self.n_landmarks, self._ist, self._d2
        ist[nl + 3] = self._contact_enabled
        ist[nl + 4] = self._contact_reject_run
        Pn = np.empty(self.P.shape)  # a new P, as the reference's: a caller may hold the old one
        self._kernel(self.x, _kernel_array(self.P), Pn, self.b_t, self.R_b, uv, nh, pq, dt, mask, self._geo, ist, d2)
        self.P = Pn
        codes, vals = ist.tolist(), d2.tolist()
        rep = StepReport(contact_model=self.cfg.contact_model, contact_enabled=codes[nl + 3] == 1,
                         n_h_reversed=codes[nl + 5] == 1)
        self._contact_enabled = rep.contact_enabled
        self._contact_reject_run = codes[nl + 4]
        self.n_h_reversed += codes[nl + 5]
        for name, c, v in zip(self._item_names, codes, vals):
            if c == 1:  # compiled.USED, REJECTED, else a reason to drop
                rep.used.append(name)
                rep.d2[name] = v
            elif c == 2:
                rep.rejected.append(name)
                rep.d2[name] = v
            elif c:
                rep.dropped[name] = comp.REASONS[c]
        if codes[nl + 2]:
            rep.dof = codes[nl + 2]
            rep.nis = vals[nl + 2]
        return rep

    def _joint_update(self, m: int, rep: StepReport) -> None:
        # H and ν are whitened (each row divided by its noise σ), so R = I and S = H P Hᵀ + I
        H = self._H[:m]
        nu = self._nu[:m]
        P = self.P
        rhs = self._rhs[:m]
        n, nm = self._n, self._nm
        np.matmul(H, P[:nm], out=rhs[:, :n])  # H P (H has no velocity columns)
        rhs[:, n] = nu
        S = rhs[:, :nm] @ H.T
        S.flat[:: m + 1] += 1.0
        # Cholesky solve S X = [H P, ν] (S is SPD), no explicit inverse; LU if S is not numerically PD
        _, X, info = _dposv(S, rhs, lower=0, overwrite_a=0, overwrite_b=0)
        if info != 0:
            X = np.linalg.solve(S, rhs)
        K = X[:, :n].T
        rep.nis = float(nu @ X[:, n])
        rep.dof = m
        # Joseph form (I − K[H, 0]) P (I − K[H, 0])ᵀ + K Kᵀ; A's velocity columns stay the identity
        A = self._A
        np.subtract(self._I12_6, K @ H, out=A[:, :nm])
        Pn = A @ P @ A.T
        Pn += K @ K.T
        Pn += Pn.T
        Pn *= 0.5
        dx = K @ nu
        x = self.x
        if self.nb:
            Pn = self._chart_reset(Pn, dx)
            nbc = self._nbc
            for i in range(self.n_cameras):
                ib = 6 + i * nbc
                self.b_ts[i] += dx[ib:ib + 3]
                if nbc == 6:
                    self.R_bs[i] = self.R_bs[i] @ quat_to_rot_unchecked(quat_exp_unchecked(dx[ib + 3:ib + 6]))
        self.P = Pn
        x[0:3] += dx[0:3]
        x[7:13] += dx[nm:nm + 6]
        # q ← Exp(δθ) ⊗ q, normalised
        _rotate_quat_in_place(x, *dx[3:6].tolist())

    def _chart_map(self) -> np.ndarray:
        """``T`` with ``[δo, δθ, δb, δφ, δv, δω] = T [ζ, η, δv, δω]`` at the current estimate (camera-bias
        filter; the identity without bias states). ``ζ``: object pose error in the object frame
        (``o = ô + R̂ ζ_p``, ``R = R̂ Exp(ζ_θ)``); ``η``: error of the object relative to the camera, object
        frame (``y = (R_ctᵀ R, R_ctᵀ(o − c))``, ``p_y = p̂_y + R̂_y η_p``, ``R_y = R̂_y Exp(η_θ)``; translation
        bias: ``η_p`` only). Then ``δo = R̂ζ_p``, ``δθ = R̂ζ_θ``, ``δb = R̂(ζ_p − η_p) + S(ℓ) R̂(ζ_θ − η_θ)``,
        ``δφ = R̂_y(ζ_θ − η_θ)`` with ``ℓ = ô − ĉ``. Several cameras: one ``η_i`` per camera in place of its
        ``[δb_i, δφ_i]``, each block as above with camera i's ``ĉ`` and ``R̂_y``."""
        n, nb = self._n, self._nbc
        T = np.eye(n)
        if not nb:
            return T
        R = self.R
        T[0:3, 0:3] = R
        T[3:6, 3:6] = R
        for i, cam in enumerate(self.cameras):
            ib = 6 + i * nb
            T[ib:ib + 3, 0:3] = R
            T[ib:ib + 3, ib:ib + 3] = -R
            if nb == 6:
                ell = self.x[0:3] - cam.p_base_cam - self.b_ts[i]
                SR = skew_unchecked(ell) @ R
                Ry = (cam.R_base_cam @ self.R_bs[i]).T @ R
                T[ib:ib + 3, 3:6] = SR
                T[ib:ib + 3, ib + 3:ib + 6] = -SR
                T[ib + 3:ib + 6, 3:6] = Ry
                T[ib + 3:ib + 6, ib + 3:ib + 6] = -Ry
        return T

    def _chart_reset(self, P: np.ndarray, dx: np.ndarray) -> np.ndarray:
        """``G P Gᵀ`` with ``G = T(x̂⁺) T(x̂)⁻¹`` (:meth:`_chart_map`): the covariance re-expressed at the
        corrected estimate with ``ζ`` and ``η`` held fixed (module docstring, "camera-bias states").

        With ``ℓ = o − c`` (object relative to the camera, base frame), ``R_ct = R_c R_b``, ``ΔR = Exp(δθ)``
        and ``ΔΦ = Exp(δφ)`` of this correction, the base-frame errors at the new nominal are
        ``δo⁺ = ΔR δo``, ``δθ⁺ = ΔR δθ``, ``δb⁺ = ΔR δb + S(ℓ⁺ − ΔR ℓ) ΔR R_ct δφ``,
        ``δφ⁺ = ΔΦᵀ R_ctᵀ ΔR R_ct δφ`` (translation-only bias: ``δb⁺ = ΔR δb``)."""
        d = dx.tolist()
        dR = quat_to_rot_unchecked(_exp_quat(d[3], d[4], d[5]))
        G = self._G
        G[0:3, 0:3] = dR
        G[3:6, 3:6] = dR
        nb = self._nbc
        for i in range(self.n_cameras):  # each camera's block, with its own ℓ, R_ct and δb, δφ
            b = 6 + i * nb
            G[b:b + 3, b:b + 3] = dR
            if nb == 6:
                Rct = self._Rcs[i] @ self.R_bs[i]
                dRct = dR @ Rct
                lx, ly, lz = (self.x[0:3] - self._ocs[i] - self.b_ts[i]).tolist()  # ℓ
                (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = dR.tolist()
                # ℓ⁺ − ΔR ℓ with ℓ⁺ = ℓ + δo − δb
                G[b:b + 3, b + 3:b + 6] = skew_unchecked((
                    lx + d[0] - d[b] - (r00 * lx + r01 * ly + r02 * lz),
                    ly + d[1] - d[b + 1] - (r10 * lx + r11 * ly + r12 * lz),
                    lz + d[2] - d[b + 2] - (r20 * lx + r21 * ly + r22 * lz))) @ dRct
                G[b + 3:b + 6, b + 3:b + 6] = (quat_to_rot_unchecked(_exp_quat(-d[b + 3], -d[b + 4], -d[b + 5]))
                                               @ (Rct.T @ dRct))
        return G @ P @ G.T
