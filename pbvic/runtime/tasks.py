"""The two tasks of the stack, independent of how they are scheduled (lockstep, real time, replay).

* :class:`ControlTask` — the 1 ms tick: arm and F/T in, controller, joint set-point out, one row of
  :class:`~pbvic.runtime.history.ControlHistory` for the estimator.
* :class:`EstimationTask` — one step per camera frame: landmarks (from the image, or the feature-level
  camera's points), the force direction and tip position of the control stream over the frame interval,
  one EKF step; the estimate it returns is what the controller's planner consumes.

Neither task knows about MuJoCo, Zenoh or a clock other than the samples' ``t_ns``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from pbvic.control.controller import Controller
from pbvic.estimation.ekf import ObjectPoseEKF, StepReport
from pbvic.interfaces import Arm, ForceTorqueSensor
from pbvic.runtime.history import ControlHistory
from pbvic.types import CameraFrame, JointCommand, Status
from pbvic.vision.landmarks import LandmarkDetector, order_two_rectangles

__all__ = ["ControlTask", "EstimationTask", "ObjectEstimate"]


class ControlTask:
    """One control tick per call of :meth:`tick`."""

    def __init__(self, arm: Arm, ft: ForceTorqueSensor, controller: Controller, history: ControlHistory):
        self.arm, self.ft, self.controller, self.history = arm, ft, controller, history
        self.estimate = None  # latest ObjectEstimate, set by whoever runs the estimation task
        self.commands_rejected = 0
        self.last_joint = None
        self.last_wrench = None
        self._n = arm.n_joints

    def tick(self) -> np.ndarray | None:
        js = self.arm.read()
        ws = self.ft.read()
        self.last_joint, self.last_wrench = js, ws
        c = self.controller
        q_cmd = c.step(js.t_ns * 1e-9, js, ws, self.estimate)
        if q_cmd is not None and not self.arm.write(JointCommand(js.t_ns, q_cmd)):
            self.commands_rejected += 1
        st = c.status
        if st.measured:  # also on a hold for a stale estimate: the estimator needs the stream to recover
            self.history.append(js.t_ns, c.kin_meas.p_tip, st.h_e, st.in_contact)
        return q_cmd


@dataclass(frozen=True)
class ObjectEstimate:
    """What the estimator publishes: pose of the object in the base frame and its covariance."""

    t_ns: int
    seq: int
    status: Status
    p: np.ndarray
    q: np.ndarray
    P: np.ndarray = field(repr=False)


class EstimationTask:
    """One EKF step per camera frame (MATH §5.1, §5.3).

    ``measurements`` selects the rows: ``vision`` (image points), ``force`` (the force direction ``n_h`` in
    established contact) and ``joint`` (the tip point from the measured joints, used by the contact row:
    the constraint or the paper's δ_hq, which also needs ``force``)."""

    def __init__(self, ekf: ObjectPoseEKF, history: ControlHistory, measurements, detector: LandmarkDetector | None = None,
                 prior_R_base_obj: np.ndarray | None = None, environment_stiffness: float = 0.0):
        self.ekf = ekf
        self.history = history
        self.measurements = set(measurements)
        self.detector = detector if detector is not None else LandmarkDetector()
        # the cell layout's nominal object orientation: resolves the pattern's 180° ambiguity at start-up
        self.prior_R = np.eye(3) if prior_R_base_obj is None else np.asarray(prior_R_base_obj, dtype=float)
        self.last_frame_seq = -1
        self.last_t_ns = None
        self.seq = 0
        self.frames_skipped = 0
        self.init_failures = 0
        # known contact stiffness K_e [N/m]: the tip sinks ‖h‖/K_e into the surface, so the contact row is
        # given the tip point moved back out by that much (0: treat the object as rigid, as the paper does)
        if not (math.isfinite(environment_stiffness) and environment_stiffness >= 0.0):
            raise ValueError(f"environment_stiffness: expected a number ≥ 0 [N/m], got {environment_stiffness}")
        self.inv_stiffness = 1.0 / environment_stiffness if environment_stiffness > 0.0 else 0.0
        self.in_contact = False
        self.contact_onsets = 0
        self.last_report: StepReport | None = None
        self.last_points: np.ndarray | None = None

    # --- landmarks ----------------------------------------------------------------------------------------
    def _predicted_pixels(self) -> np.ndarray:
        ekf = self.ekf
        lm_base = ekf.o + ekf.landmarks_o @ ekf.R.T
        return ekf.camera.project(lm_base)

    def _points(self, frame: CameraFrame) -> np.ndarray | None:
        if frame.points is not None:
            return np.asarray(frame.points, dtype=float)
        if frame.image is None:
            return None
        if self.ekf.initialized:
            return self.detector.track(frame.image, self._predicted_pixels()).points
        blobs = self.detector.detect_blobs(frame.image)
        try:
            order = order_two_rectangles(blobs.points)
        except ValueError:  # too few or too many blobs, or no consistent assignment: try the next frame
            return None
        return self._choose_orientation(order)

    def _choose_orientation(self, order) -> np.ndarray:
        """Of the pattern's two 180°-symmetric orderings, the one whose PnP pose agrees with the prior."""
        best, best_score = None, -math.inf
        for pts in (order.points, order.alternative):
            if pts is None:
                continue
            try:
                self.ekf.initialize_from_points(pts)
            except ValueError:
                continue
            score = float(np.trace(self.prior_R.T @ self.ekf.R))
            if score > best_score:
                best, best_score = pts, score
        self.ekf.initialized = False
        return best

    # --- one frame ------------------------------------------------------------------------------------------
    def step(self, frame: CameraFrame) -> ObjectEstimate | None:
        """Process ``frame`` if it is new and valid; return the new estimate or ``None``."""
        if frame.status is not Status.OK or frame.seq == self.last_frame_seq:
            if frame.status is not Status.OK:
                self.frames_skipped += 1
            return None
        self.last_frame_seq = frame.seq
        ekf = self.ekf
        points = self._points(frame)
        self.last_points = points
        if not ekf.initialized:
            if points is None or np.isfinite(points).all(axis=1).sum() < 4:
                self.init_failures += 1
                return None
            try:
                ekf.initialize_from_points(points)
            except ValueError:
                self.init_failures += 1
                return None
            self.last_t_ns = frame.t_ns
            return self._publish(frame.t_ns)
        dt = (frame.t_ns - self.last_t_ns) * 1e-9
        window = self.history.window(self.last_t_ns, frame.t_ns)
        self.last_t_ns = frame.t_ns
        n_h = p_q = None
        contact = window is not None and window.in_contact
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
        self.last_report = ekf.step(points if "vision" in self.measurements else None, n_h, p_q, dt=dt)
        if window is None or not window.in_contact:
            if not ekf.contact_enabled:
                ekf.reset_contact()  # a new contact starts with the contact rows enabled again
        return self._publish(frame.t_ns)

    def _publish(self, t_ns: int) -> ObjectEstimate:
        self.seq += 1
        e = self.ekf
        return ObjectEstimate(t_ns, self.seq, Status.OK, e.o.copy(), e.q.copy(), e.pose_covariance)
