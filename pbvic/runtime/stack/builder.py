"""Builds the controller and the estimator from the shared configuration (DESIGN.md "Composition").

The one place that turns config sections into the library's parameter objects: the lockstep simulation,
the real-time processes and replay all build their stack here, so a knob means the same everywhere. Nothing
here imports MuJoCo, the drivers or Zenoh; what the cell contributes comes in as plain values — the tool
(:class:`ToolSpec`), the calibrated camera (:class:`~pbvic.vision.camera.CameraModel`), the object's shape.
"""

from __future__ import annotations

import math

import numpy as np

from pbvic.config import CONTROL_PERIOD_S, StackConfig
from pbvic.control.controller import Controller, ControllerConfig
from pbvic.control.impedance import ImpedanceParams
from pbvic.control.planner import PlannerParams
from pbvic.control.safety import SafetySupervisor
from pbvic.control.wrench import WrenchParams
from pbvic.estimation.ekf import EKFConfig, ObjectPoseEKF
from pbvic.estimation.health import EstimatorHealth
from pbvic.kinematics import Kinematics
from pbvic.estimation.history import ControlHistory
from pbvic.objects import LANDMARK_DIAMETER_M, PAPER_LANDMARKS_O
from pbvic.runtime.stack.session import ControlSession, EstimationSession
from pbvic.runtime.stack.tasks import EstimationTask
from pbvic.shapes import R_OBJ_TIP, ObjectShape, ToolSpec
from pbvic.vision.camera import CameraModel
from pbvic.vision.landmarks import DetectorParams, LandmarkDetector

__all__ = ["controller_config", "build_controller", "build_supervisor", "ekf_config", "build_estimation", "build_control_session",
           "build_estimation_session", "sub_steps_for", "history_for"]


def controller_config(stack: StackConfig, tool: ToolSpec, contact_o) -> ControllerConfig:
    """The controller's parameters: the task relative to the surface point ``contact_o`` (object frame),
    the impedance, the wrench pipeline with the tool's load, the contact detector and the estimate's age."""
    imp, task, est, ctl = stack.impedance, stack.task, stack.estimator, stack.control
    n = np.array([0.0, 0.0, 1.0])
    c = np.asarray(contact_o, dtype=float)
    planner = PlannerParams(
        p_i_o=tuple(c + (tool.tip_radius_m + task.start_height_m) * n),
        p_f_o=tuple(c + (tool.tip_radius_m - task.depth_m) * n),
        v_c=task.cruise_speed_m_per_s,
        a_c=task.acceleration_m_per_s2,
        t_hold=task.hold_s,
        R_o_d=tuple(map(tuple, R_OBJ_TIP)),
        tau_filter=est.planner_filter_tau_s,
        filter_order=est.planner_filter_order,
        v_filter_max=est.planner_filter_max_speed_m_per_s,
        velocity_feedforward=est.planner_velocity_feedforward,
        v_object_max=est.planner_object_max_speed_m_per_s,
        w_object_max=math.radians(est.planner_object_max_turn_deg_per_s),
        tau_velocity=est.planner_velocity_tau_s,
        settle_pp=task.hold_settle_force_pp_N,
        settle_window=task.hold_settle_window_s,
        t_wait_max=task.hold_wait_max_s,
    )
    wrench = WrenchParams(tool_mass=tool.mass_kg, tool_com_s=tool.com_m, cutoff_hz=ctl.wrench_filter_cutoff_hz)
    impedance = ImpedanceParams(**{k: imp.matrix(k) for k in ("M_p", "D_p", "K_p", "M_o", "D_o", "K_o")})
    return ControllerConfig(impedance=impedance, planner=planner, wrench=wrench,
                            contact_f_on=ctl.contact_force_on_N, contact_f_off=ctl.contact_force_off_N,
                            contact_t_on=ctl.contact_time_on_s, estimate_max_age=ctl.estimate_max_age_s)


def build_controller(stack: StackConfig, tool: ToolSpec, contact_o, model_path=None, kinematics=None) -> Controller:
    cfg = controller_config(stack, tool, contact_o)
    if model_path is not None:
        from dataclasses import replace

        cfg = replace(cfg, model_path=str(model_path))
    return Controller(cfg, kinematics=kinematics)


def build_supervisor(stack: StackConfig, controller: Controller, period_s: float | None = None) -> SafetySupervisor:
    """The safety supervisor of ``[safety]`` on the controller's arm model (its own kinematics data), judging
    one command per ``period_s`` (the arm's cycle; default the controller's tick)."""
    k = controller.kin
    kin = Kinematics(model=k.model, tip_frame=k.tip_frame, sensor_frame=k.sensor_frame, flange_frame=k.flange_frame)
    return SafetySupervisor(stack.safety.params(controller.dt if period_s is None else period_s), kin,
                            compiled=controller.config.compiled)


def sub_steps_for(arm_period_s: float, control_period_s: float = CONTROL_PERIOD_S) -> int:
    """Controller steps per arm state: the arm's cycle in 1 ms control ticks (KUKA RSI's 4 ms: 4). A cycle
    that is not a whole number of ticks (within 5 %) is refused."""
    n = int(round(arm_period_s / control_period_s))
    if n < 1 or abs(arm_period_s - n * control_period_s) > 0.05 * control_period_s:
        raise ValueError(f"arm period {arm_period_s * 1e3:g} ms: expected a whole multiple of the "
                         f"{control_period_s * 1e3:g} ms control tick")
    return n


def build_control_session(cell, stack: StackConfig, link, clock,
                          arm_period_s: float = CONTROL_PERIOD_S) -> ControlSession:
    """The arm-cycle task of ``cell`` (a :class:`~pbvic.runtime.stack.cell.Cell`): the controller with the cell's
    tool and pressed point and the safety supervisor between it and the arm, sub-stepped for an arm cycle of
    ``arm_period_s``; ``link`` gives the estimates and takes the rows (a ControlLink); ``clock`` the
    supervisor's time [ns]."""
    controller = build_controller(stack, cell.tool, cell.contact_o, cell.model_path)
    n = sub_steps_for(arm_period_s, controller.dt)
    supervisor = build_supervisor(stack, controller, None if n == 1 else n * controller.dt)
    return ControlSession(controller, link, clock, stack.task.settle_s, supervisor, sub_steps=n)


def build_estimation_session(cell, stack: StackConfig, bus) -> EstimationSession:
    """The camera-rate task of ``cell`` with its link on ``bus`` (rows in, estimates out)."""
    from pbvic.wire.links import EstimationLink

    history = history_for(cell.camera_period_s)
    several = len(cell.cameras) > 1
    task = build_estimation(stack, cell.cameras if several else cell.camera, cell.shape, history,
                            cell.camera_period_s, cell.tool, prior_R_base_obj=cell.prior_R,
                            object_distance_m=cell.object_distances_m if several else cell.object_distance_m)
    return EstimationSession(task, EstimationLink(bus, history))


def history_for(camera_period_s: float) -> ControlHistory:
    """The estimator's window of the control stream: four camera periods of 1 ms rows and some slack."""
    return ControlHistory(capacity=int(round(4 * camera_period_s * 1e3)) + 64)


def ekf_config(stack: StackConfig, camera_period_s: float, tip_radius_m: float, n_cameras: int = 1) -> EKFConfig:
    est = stack.estimator
    # the bias states are unobservable without contact rows: a vision-only filter of one camera goes without.
    # Several cameras keep them in vision alone: their views of the one rigid object disagree by the
    # cameras' errors, which the bias states absorb (the cameras' relative error is seen). Without them the
    # filter settles on one camera's view and its gate rejects the other's points: in 6 of 20 seeds of the
    # paper's vision-only experiment with two cameras over half of the items were rejected, the health
    # verdict FAILED and the supervisor held the arm; with them none (README, tests/test_sim_cameras.py)
    fusion = bool(set(est.measurements) & {"force", "joint"})
    keep_bias = fusion or n_cameras > 1
    return EKFConfig(dt=camera_period_s, pixel_var=est.pixel_variance_px2, normal_var=est.normal_variance,
                     contact_var=est.contact_variance_m2, contact_model=est.contact_model, tip_radius=tip_radius_m,
                     q_vel=est.velocity_process_noise_m2_per_s2, q_omega=est.angular_velocity_process_noise_rad2_per_s2,
                     gate_prob=est.gate_probability, camera_bias=est.camera_bias if keep_bias else "none",
                     bias_pos_std=est.calibration_std_mm * 1e-3, bias_ang_std=math.radians(est.calibration_std_deg))


def build_estimation(stack: StackConfig, camera: CameraModel | list, shape: ObjectShape, history: ControlHistory,
                     camera_period_s: float, tool: ToolSpec, prior_R_base_obj=None,
                     object_distance_m: float | list | None = None) -> EstimationTask:
    """The camera-rate task: EKF on ``camera`` (the calibrated model), the landmark detector sized for the
    landmarks at ``object_distance_m`` from the camera, the rows of ``history``. ``prior_R_base_obj``: the
    cell's nominal object orientation (resolves the pattern's 180° symmetry at start-up). Several cameras:
    ``camera`` a list of models and ``object_distance_m`` a list of distances (or None), one detector each."""
    est = stack.estimator
    if isinstance(camera, (list, tuple)) and len(camera) > 1:
        cams = list(camera)
        dists = list(object_distance_m) if object_distance_m is not None else [None] * len(cams)
        ekf = ObjectPoseEKF(cams, shape.surface, PAPER_LANDMARKS_O,
                            ekf_config(stack, camera_period_s, tool.tip_radius_m, n_cameras=len(cams)))
        detector = [_detector(c, d) for c, d in zip(cams, dists)]
        return EstimationTask(ekf, history, est.measurements, detector, prior_R_base_obj=prior_R_base_obj,
                              environment_stiffness=est.environment_stiffness_N_per_m,
                              health=EstimatorHealth(stack.safety.health_params()))
    if isinstance(camera, (list, tuple)):
        camera = camera[0]
        object_distance_m = object_distance_m[0] if isinstance(object_distance_m, (list, tuple)) else object_distance_m
    ekf = ObjectPoseEKF(camera, shape.surface, PAPER_LANDMARKS_O, ekf_config(stack, camera_period_s, tool.tip_radius_m))
    detector = _detector(camera, object_distance_m)
    return EstimationTask(ekf, history, est.measurements, detector, prior_R_base_obj=prior_R_base_obj,
                          environment_stiffness=est.environment_stiffness_N_per_m,
                          health=EstimatorHealth(stack.safety.health_params()))


def _detector(camera: CameraModel, object_distance_m: float | None) -> LandmarkDetector:
    """The landmark detector of ``camera``, sized for the landmarks at ``object_distance_m`` from it."""
    dot = (DetectorParams().dot_diameter_px if object_distance_m is None
           else camera.fx * LANDMARK_DIAMETER_M / object_distance_m)
    return LandmarkDetector(DetectorParams(n_landmarks=len(PAPER_LANDMARKS_O), dot_diameter_px=dot))
