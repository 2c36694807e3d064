"""The estimation task and the start-up policy, independent of how they are scheduled (lockstep, real time,
replay); pbvic.runtime.stack.session runs them (the control side's step is :class:`~pbvic.runtime.stack.session.ControlSession`).

* :class:`EstimationTask` — one step per camera frame: landmarks (from the image, or the feature-level
  camera's points), the force direction and tip position of the control stream over the frame interval,
  one EKF step; the estimate it returns is what the controller's planner consumes.

Neither task knows about MuJoCo, Zenoh or a clock other than the samples' ``t_ns``.
"""

from __future__ import annotations

import math

import numpy as np

from pbvic.control.controller import Controller
from pbvic.estimation.ekf import ObjectPoseEKF, StepReport
from pbvic.estimation.health import EstimatorHealth
from pbvic.estimation.history import ControlHistory
from pbvic.types import CameraFrame, ObjectEstimate, Status
from pbvic.vision.landmarks import LandmarkDetector, order_two_rectangles

__all__ = ["EstimationTask", "StartGate"]


def _rows(points: np.ndarray, index: np.ndarray) -> np.ndarray:
    """``points[index]`` with NaN rows where ``index`` is −1."""
    out = np.full((len(index), 2), np.nan)
    out[index >= 0] = points[index[index >= 0]]
    return out


class EstimationTask:
    """One EKF step per camera frame (MATH §5.1, §5.3).

    ``measurements`` selects the rows: ``vision`` (image points), ``force`` (the force direction ``n_h`` in
    established contact) and ``joint`` (the tip point from the measured joints, used by the contact row:
    the constraint or the paper's δ_hq, which also needs ``force``).

    Without images (a frozen or lost camera) :meth:`step_without_image` steps the filter on the control
    stream alone once no frame has come for ``coast_after`` camera periods: in contact the force direction
    and the joints keep the surface estimate fresh; out of contact it is the prediction, and the estimate
    keeps the stamp of its newest measurement, so it ages (and the controller holds) as without the step.
    Every step feeds ``health`` (:class:`~pbvic.estimation.health.EstimatorHealth`), whose ``verdict``
    goes to the safety supervisor.

    Several cameras (an EKF on several): :meth:`step` takes each camera's frames with ``camera=i``, in the
    order of their exposures; each camera has its own detector (``detector`` a list, one per camera, or one
    shared), its own last frame, its own first-frame association (the filter starts from the first camera's
    frame that initialises it); every step predicts from the previous step, whichever camera took it."""

    def __init__(self, ekf: ObjectPoseEKF, history: ControlHistory, measurements, detector: LandmarkDetector | None = None,
                 prior_R_base_obj: np.ndarray | None = None, environment_stiffness: float = 0.0,
                 max_init_rms_px: float = 2.0, health: EstimatorHealth | None = None, coast_after: float = 1.5):
        self.ekf = ekf
        self.history = history
        self.measurements = set(measurements)
        n_cams = getattr(ekf, "n_cameras", 1)
        if isinstance(detector, (list, tuple)):
            if len(detector) != n_cams:
                raise ValueError(f"detector: expected one detector per camera ({n_cams}), got {len(detector)}")
            self.detectors = list(detector)
        else:
            self.detectors = [detector if detector is not None else LandmarkDetector()] * n_cams
        self.detector = self.detectors[0]
        # the cell layout's nominal object orientation: resolves the pattern's 180° ambiguity at start-up
        self.prior_R = np.eye(3) if prior_R_base_obj is None else np.asarray(prior_R_base_obj, dtype=float)
        # PnP reprojection rms above which a first-frame association is refused (a correct one fits to a
        # fraction of a pixel even with the calibration errors of the shipped scenarios)
        if not (math.isfinite(max_init_rms_px) and max_init_rms_px > 0.0):
            raise ValueError(f"max_init_rms_px: expected a positive number [px], got {max_init_rms_px}")
        self.max_init_rms_px = float(max_init_rms_px)
        self.last_frame_seqs = [-1] * n_cams  # each camera's last frame
        self.last_t_ns = None
        self.seq = 0
        self.frames_skipped = 0
        self.init_failures = 0
        #: why the last first frame failed to initialise the filter ("" before any failure)
        self.init_failure_reason = ""
        # known contact stiffness K_e [N/m]: the tip sinks ‖h‖/K_e into the surface, so the contact row is
        # given the tip point moved back out by that much (0: treat the object as rigid, as the paper does)
        if not (math.isfinite(environment_stiffness) and environment_stiffness >= 0.0):
            raise ValueError(f"environment_stiffness: expected a number ≥ 0 [N/m], got {environment_stiffness}")
        self.inv_stiffness = 1.0 / environment_stiffness if environment_stiffness > 0.0 else 0.0
        self.in_contact = False
        self.contact_onsets = 0
        self.last_report: StepReport | None = None
        self.last_points: np.ndarray | None = None
        self.health = health if health is not None else EstimatorHealth()
        if not (math.isfinite(coast_after) and coast_after >= 1.0):
            raise ValueError(f"coast_after: expected a number of camera periods ≥ 1, got {coast_after}")
        self._coast_ns = int(round(coast_after * ekf.cfg.dt * 1e9))
        self.t_measured_ns = None  # stamp of the newest measurement in the estimate (the published t_ns)
        self.steps_without_image = 0

    @property
    def last_frame_seq(self) -> int:
        """Camera 0's last frame (``last_frame_seqs[i]`` for camera i)."""
        return self.last_frame_seqs[0]

    @last_frame_seq.setter
    def last_frame_seq(self, seq: int) -> None:
        self.last_frame_seqs[0] = seq

    # --- landmarks ----------------------------------------------------------------------------------------
    def _predicted_pixels(self, camera: int = 0) -> np.ndarray:
        ekf = self.ekf
        lm_base = ekf.o + ekf.landmarks_o @ ekf.R.T
        return (ekf.camera if camera == 0 else ekf.cameras[camera]).project(lm_base)

    def _points(self, frame: CameraFrame, camera: int = 0) -> np.ndarray | None:
        if frame.points is not None:
            return np.asarray(frame.points, dtype=float)
        if frame.image is None:
            self._init_failed("the frame carried neither an image nor landmark points")
            return None
        if self.ekf.initialized:
            return self.detectors[camera].track(frame.image, self._predicted_pixels(camera)).points
        return self._first_frame_points(frame.image, camera)

    def _first_frame_points(self, image, camera: int = 0) -> np.ndarray | None:
        """The landmarks of a frame without a prediction, or None (try the next frame).

        All blobs of the frame, the pattern's association on their undistorted positions (a homography
        holds there), then the one of its two 180°-symmetric orderings the prior supports. One landmark
        may be missing (``order_two_rectangles``' default): the arm or the tool often hides one at
        start-up, and the arm does not move before the estimator has initialised, so waiting for all
        eight could wait forever; the missing landmark is tracked as soon as it shows."""
        blobs = self.detectors[camera].detect_blobs(image)
        if len(blobs) < 4:
            self._init_failed(f"{len(blobs)} blobs found in the image (the pattern's association needs 7 of 8)")
            return None
        try:
            cam = self.ekf.camera if camera == 0 else self.ekf.cameras[camera]
            order = order_two_rectangles(cam.undistort_points(blobs.points))
        except ValueError as exc:  # too few or too many blobs, or no consistent assignment
            self._init_failed(f"the {len(blobs)} blobs found do not form the pattern ({exc})")
            return None
        best = self._choose_orientation(_rows(blobs.points, order.index), _rows(blobs.points, order.alternative_index),
                                        camera=camera)
        if best is None:
            self._init_failed(f"no rigid pose explains the associated points (PnP failed or its residual is above "
                              f"max_init_rms_px = {self.max_init_rms_px:g} px)")
        return best

    def _init_failed(self, reason: str) -> None:
        """Keep why a first frame did not initialise the filter (counted by :meth:`step`)."""
        if not self.ekf.initialized:
            self.init_failure_reason = reason

    def _choose_orientation(self, *candidates: np.ndarray, camera: int = 0) -> np.ndarray | None:
        """Of the pattern's two 180°-symmetric orderings, the one whose PnP pose is nearer the prior.

        Nearer, never "near enough": the prior is the cell's nominal layout (in the simulation the
        scenario's ``rpy_deg``), which may turn the object by any angle about its normal (90°, 180°, …);
        the two candidates differ by 180° about the normal, so the true one is the nearer whenever the
        prior is within 90° of the truth about the normal, and no pose the configuration describes is
        refused."""
        best, best_angle = None, math.inf
        for pts in candidates:
            try:
                rms = (self.ekf.initialize_from_points(pts) if camera == 0
                       else self.ekf.initialize_from_points(pts, camera=camera))
            except ValueError:
                continue
            if not rms <= self.max_init_rms_px:
                continue  # no rigid pose explains these points: a wrong association, wait for the next frame
            c = 0.5 * (float(np.trace(self.prior_R.T @ self.ekf.R)) - 1.0)
            angle = math.acos(min(1.0, max(-1.0, c)))
            if angle < best_angle:
                best, best_angle = pts, angle
        self.ekf.initialized = False
        return best

    # --- one frame ------------------------------------------------------------------------------------------
    def step(self, frame: CameraFrame, camera: int = 0) -> ObjectEstimate | None:
        """Process ``frame`` of camera ``camera`` if it is new and valid; return the new estimate or ``None``.
        (A frame exposed before the filter's last step, from another camera, is skipped: steps go forward.)"""
        seqs = self.last_frame_seqs
        if frame.status is not Status.OK or frame.seq == seqs[camera]:
            if frame.status is not Status.OK:
                self.frames_skipped += 1
            return None
        seqs[camera] = frame.seq
        if len(seqs) > 1 and self.last_t_ns is not None and frame.t_ns < self.last_t_ns:
            self.frames_skipped += 1
            return None
        ekf = self.ekf
        points = self._points(frame, camera)
        self.last_points = points
        if not ekf.initialized:
            if points is None or np.isfinite(points).all(axis=1).sum() < 4:
                if points is not None:
                    self._init_failed(f"{int(np.isfinite(points).all(axis=1).sum())} landmarks in view (4 needed)")
                self.init_failures += 1
                return None
            try:
                if camera == 0:
                    ekf.initialize_from_points(points)
                else:
                    ekf.initialize_from_points(points, camera=camera)
            except ValueError as exc:
                self._init_failed(f"PnP on the first frame failed: {exc}")
                self.init_failures += 1
                return None
            self.last_t_ns = self.t_measured_ns = frame.t_ns
            self.health.reset()
            return self._publish(frame.t_ns)
        return self._update(frame.t_ns, points, True, camera)

    def coast_due(self, t_ns: int) -> bool:
        """No frame (or step) for ``coast_after`` camera periods: time for :meth:`step_without_image`."""
        return self.ekf.initialized and self.last_t_ns is not None and t_ns - self.last_t_ns >= self._coast_ns

    def step_without_image(self, t_ns: int) -> ObjectEstimate | None:
        """One EKF step at ``t_ns`` on the control stream alone (the rows since the last step); ``None``
        before the filter is initialised or when ``t_ns`` is not after the last step."""
        if not self.ekf.initialized or self.last_t_ns is None or t_ns <= self.last_t_ns:
            return None
        self.last_points = None
        self.steps_without_image += 1
        return self._update(t_ns, None, False)

    def _update(self, t_ns: int, points, from_image: bool, camera: int = 0) -> ObjectEstimate:
        ekf = self.ekf
        dt = (t_ns - self.last_t_ns) * 1e-9
        # another camera's exposure at the same instant as the last step: no control row since, whose contact
        # rows that step has used; the contact state stays
        same_time = t_ns == self.last_t_ns
        window = self.history.window(self.last_t_ns, t_ns) if not same_time else None
        self.last_t_ns = t_ns
        n_h = p_q = None
        contact = window is not None and window.in_contact
        if not same_time:
            self.contact_onsets += contact and not self.in_contact
            self.in_contact = contact
        if contact:
            h = window.h_e
            nh = float(np.linalg.norm(h))
            if "force" in self.measurements and nh > 0.0:
                n_h = h / nh
            if "joint" in self.measurements:
                p_q = window.p_tip
                if self.inv_stiffness > 0.0 and nh > 0.0:
                    p_q = p_q + (self.inv_stiffness * nh) * (h / nh)
        if ekf.cfg.contact_model == "paper" and n_h is None:
            p_q = None  # δ_hq = n_hᵀ p_q needs the measured normal
        pts = points if "vision" in self.measurements else None
        rep = self.last_report = (ekf.step(pts, n_h, p_q, dt=dt) if camera == 0
                                  else ekf.step(pts, n_h, p_q, dt=dt, camera=camera))
        if not same_time and (window is None or not window.in_contact):
            if not ekf.contact_enabled:
                ekf.reset_contact()  # a new contact starts with the contact rows enabled again
        if from_image or rep.dof > 0:  # a prediction alone measures nothing: the stamp stays
            self.t_measured_ns = t_ns
        self.health.update(t_ns * 1e-9, rep, ekf.pose_covariance)
        return self._publish(self.t_measured_ns)

    def _publish(self, t_ns: int) -> ObjectEstimate:
        self.seq += 1
        e = self.ekf
        return ObjectEstimate(t_ns, self.seq, Status.OK, e.o.copy(), e.q.copy(), e.pose_covariance, e.v.copy(),
                              e.w.copy())


class StartGate:
    """The start-up policy every runner follows (lockstep, real time, replay), in one place:

    * tare the F/T in free space at rest — the wrench pipeline averages ``tare_samples`` readings from the
      first tick at least ``tare_after_s`` into the run with a valid wrench (DESIGN: auto-tare on activation);
    * hand object estimates to the planner only once the tare is done and ``settle_s`` has passed since the
      run began (the estimator's filter has converged on the static scene), and once a task has been
      started (the controller's ``task_state`` is not ``idle``: a service's waits for its ``start_task``;
      only the controller's :meth:`~Controller.start_task` starts a press, whatever the gate admits).

    ``t`` is the run's time [s] from its first tick (simulated or from the first arm state)."""

    def __init__(self, controller: Controller, settle_s: float, tare_after_s: float = 0.1, tare_samples: int = 300):
        self.controller = controller
        self.settle_s = float(settle_s)
        self.tare_after_s = float(tare_after_s)
        self.tare_samples = int(tare_samples)
        self.tared = False

    @property
    def task_allowed(self) -> bool:
        """Whether a task has been started (estimates go to the planner)."""
        return self.controller.task_state != "idle"

    def after_tick(self, t: float) -> None:
        if not self.tared and t >= self.tare_after_s and self.controller.wrench.accepted > 0:
            self.controller.tare(samples=self.tare_samples)
            self.tared = True

    def admits(self, t: float) -> bool:
        """Whether an estimate arriving at ``t`` goes to the planner."""
        return self.task_allowed and self.tared and not self.controller.wrench.tare_pending and t >= self.settle_s
