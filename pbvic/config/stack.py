"""The shared part: what the controller and the estimator need, the same in a simulation scenario and in a
deployment (``[impedance]``, ``[task]``, ``[estimator]``, ``[control]``, ``[safety]``).

Every default here is the library's own (``library_default``): the control and estimation parameter classes
define each knob's default once. What no single key can check — that the 1 ms step integrates the impedance,
that the F/T sensor can measure the press and that the safety limits lie between the press and the
sensor's range — is :func:`stack_problems`.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

import numpy as np
from pydantic import BeforeValidator, Field, field_validator, model_validator

from pbvic.control.controller import ControllerConfig
from pbvic.control.impedance import ImpedanceParams
from pbvic.control.planner import PlannerParams
from pbvic.control.safety import ESTIMATOR_ACTIONS, SafetyParams
from pbvic.control.wrench import WrenchParams
from pbvic.estimation.ekf import EKFConfig
from pbvic.estimation.health import HealthParams

from .base import Gain, NonNegFloat, PositiveFloat, _Strict, library_default, spd_matrix

__all__ = ["Measurement", "EstimatorConfig", "ImpedanceConfig", "TaskConfig", "ControlConfig", "SafetyConfig",
           "StackConfig", "expected_press_force", "stack_problems", "CONTROL_PERIOD_S", "MAX_OMEGA_DT",
           "MAX_DAMPING_DT", "MAX_FORCE_SHARE_OF_RANGE", "MAX_PRESS_SHARE_OF_LIMIT"]

Measurement = Literal["vision", "force", "joint"]
_P = PlannerParams
_E = EKFConfig


class EstimatorConfig(_Strict):
    measurements: list[Measurement] = ["vision", "force", "joint"]
    contact_model: Literal["constraint", "paper"] = library_default(_E, "contact_model")
    planner_filter_tau_s: PositiveFloat = library_default(_P, "tau_filter")
    planner_filter_order: Annotated[int, Field(ge=1, le=2)] = library_default(_P, "filter_order")
    #: extra speed limit [m/s] on the estimate the planner uses; 0: none (the planner re-plans its path when
    #: the estimate moves, so the first contact's correction neither lifts the tool nor drags the press)
    planner_filter_max_speed_m_per_s: NonNegFloat = library_default(_P, "v_filter_max")
    #: the estimate's velocity carries the planner's filter and path (a moving object: no lag of v·τ), up to
    #: these bounds on the object's speed and turn rate; false: the static-scene planner
    planner_velocity_feedforward: bool = library_default(_P, "velocity_feedforward")
    planner_object_max_speed_m_per_s: NonNegFloat = library_default(_P, "v_object_max")
    planner_object_max_turn_deg_per_s: NonNegFloat = math.degrees(library_default(_P, "w_object_max"))
    planner_velocity_tau_s: NonNegFloat = library_default(_P, "tau_velocity")
    pixel_variance_px2: PositiveFloat = library_default(_E, "pixel_var")
    #: the EKF's process noise on the object's velocity and angular velocity per camera period (the paper's:
    #: a nearly constant twist); an object that starts or stops moving within a press needs more (README)
    velocity_process_noise_m2_per_s2: PositiveFloat = library_default(_E, "q_vel")
    angular_velocity_process_noise_rad2_per_s2: PositiveFloat = library_default(_E, "q_omega")
    normal_variance: PositiveFloat = library_default(_E, "normal_var")
    contact_variance_m2: PositiveFloat = library_default(_E, "contact_var")
    gate_probability: Annotated[float, Field(gt=0.5, lt=1.0)] = library_default(_E, "gate_prob")
    #: contact stiffness the estimator assumes (the paper's estimate); 0 treats the object as rigid
    environment_stiffness_N_per_m: NonNegFloat = 46000.0
    #: camera-bias states of the EKF: the extrinsic calibration error, learnt in contact (see ekf.py). The
    #: library's EKFConfig defaults to none (the paper's 12 states); the stack runs with them
    camera_bias: Literal["none", "translation", "pose"] = "pose"
    #: accuracy of the camera calibration: the prior σ of the camera-bias states
    calibration_std_mm: PositiveFloat = 1e3 * library_default(_E, "bias_pos_std")
    calibration_std_deg: PositiveFloat = math.degrees(library_default(_E, "bias_ang_std"))

    @field_validator("measurements")
    @classmethod
    def _measurements(cls, v):
        if "vision" not in v:
            raise ValueError("must include 'vision' (the estimator is initialised from the image)")
        if len(set(v)) != len(v):
            raise ValueError("lists a measurement twice")
        return v


_I = ImpedanceParams


class ImpedanceConfig(_Strict):
    """Impedance parameters (MATH §6, §9): a number (isotropic), 3 diagonal values or a 3×3 SPD matrix.
    Defaults: :class:`pbvic.control.impedance.ImpedanceParams` (the paper's, but ``D_p``: see there)."""

    M_p: Gain = library_default(_I, "M_p")
    D_p: Gain = library_default(_I, "D_p")
    K_p: Gain = library_default(_I, "K_p")
    M_o: Gain = library_default(_I, "M_o")
    D_o: Gain = library_default(_I, "D_o")
    K_o: Gain = library_default(_I, "K_o")

    @model_validator(mode="after")
    def _positive_definite(self):
        for name in ("M_p", "D_p", "K_p", "M_o", "D_o", "K_o"):
            spd_matrix(getattr(self, name), name)
        return self

    def matrix(self, name: str) -> np.ndarray:
        return spd_matrix(getattr(self, name), name)


class TaskConfig(_Strict):
    """The paper's task in the object frame (MATH §8): approach along −z_o, hold, retract."""

    start_height_m: PositiveFloat = library_default(_P, "p_i_o")[2]
    depth_m: NonNegFloat = -library_default(_P, "p_f_o")[2]
    cruise_speed_m_per_s: PositiveFloat = library_default(_P, "v_c")
    acceleration_m_per_s2: PositiveFloat = library_default(_P, "a_c")
    hold_s: NonNegFloat = library_default(_P, "t_hold")
    retract: bool = True
    settle_s: NonNegFloat = 0.5  # time at the start pose before the approach (filter convergence)
    #: the hold begins once the reference is at the target depth in the current estimate and the contact
    #: force's magnitude has stayed within hold_settle_force_pp_N over hold_settle_window_s
    hold_settle_force_pp_N: PositiveFloat = library_default(_P, "settle_pp")
    hold_settle_window_s: Annotated[float, Field(ge=0.05, le=5.0, allow_inf_nan=False)] = library_default(_P, "settle_window")
    #: how long after the approach's nominal end the press may take to settle before the run is a failure
    hold_wait_max_s: NonNegFloat = library_default(_P, "t_wait_max")


class ControlConfig(_Strict):
    """The 1 ms tick's own settings: the wrench filter, the contact detector (MATH §3.1) and how old the
    object estimate may be before the controller holds."""

    wrench_filter_cutoff_hz: PositiveFloat = library_default(WrenchParams, "cutoff_hz")
    contact_force_on_N: PositiveFloat = library_default(ControllerConfig, "contact_f_on")
    contact_force_off_N: PositiveFloat = library_default(ControllerConfig, "contact_f_off")
    contact_time_on_s: NonNegFloat = library_default(ControllerConfig, "contact_t_on")
    estimate_max_age_s: PositiveFloat = library_default(ControllerConfig, "estimate_max_age")

    @model_validator(mode="after")
    def _hysteresis(self):
        if self.contact_force_off_N >= self.contact_force_on_N:
            raise ValueError(f"contact_force_off_N ({self.contact_force_off_N}) must be below contact_force_on_N "
                             f"({self.contact_force_on_N}): the detector's hysteresis")
        return self


_S = SafetyParams
_H = HealthParams


def _joint_limit(v):
    """One positive number for every joint, or one per joint of the 6-joint arm."""
    vals = v if isinstance(v, (list, tuple)) else [v]
    ok = len(vals) in (1, 6) if isinstance(v, (list, tuple)) else True
    for x in vals:
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not (math.isfinite(x) and x > 0):
            ok = False
    if not ok:
        raise ValueError("expected a positive number, or 6 of them (one per joint)")
    return float(v) if not isinstance(v, (list, tuple)) else [float(x) for x in v]


JointLimit = Annotated[float | list[float], BeforeValidator(_joint_limit)]


class SafetyConfig(_Strict):
    """The safety supervisor between the controller and the arm (pbvic.control.safety) and the estimator's
    health bounds (pbvic.estimation.health). Defaults: :class:`~pbvic.control.safety.SafetyParams` and
    :class:`~pbvic.estimation.health.HealthParams`."""

    #: trip on ‖h_e‖ (tared, tool weight removed), and on the moment about the sensor's origin
    force_limit_N: PositiveFloat = library_default(_S, "force_limit")
    moment_limit_Nm: PositiveFloat = library_default(_S, "moment_limit")
    #: after a force, moment or F/T-fault trip: retract along the contact normal, or hold the measured pose
    force_action: Literal["retract", "hold"] = library_default(_S, "force_action")
    retract_distance_m: PositiveFloat = library_default(_S, "retract_distance")
    retract_speed_m_per_s: PositiveFloat = library_default(_S, "retract_speed")
    retract_acceleration_m_per_s2: PositiveFloat = library_default(_S, "retract_acceleration")
    retract_min_force_N: NonNegFloat = library_default(_S, "retract_min_force")
    joint_margin_rad: NonNegFloat = library_default(_S, "joint_margin")
    joint_velocity_limit_rad_per_s: JointLimit = library_default(_S, "joint_velocity_limit")
    joint_acceleration_limit_rad_per_s2: JointLimit = library_default(_S, "joint_acceleration_limit")
    command_step_limit_rad: PositiveFloat = library_default(_S, "command_step_limit")
    #: a command breaking a joint limit is clamped (and counted) or stops the arm
    limit_action: Literal["clamp", "hold"] = library_default(_S, "limit_action")
    #: stream watchdogs: a trip when the newest valid sample is older than this
    ft_max_age_s: PositiveFloat = library_default(_S, "ft_max_age")
    arm_max_age_s: PositiveFloat = library_default(_S, "arm_max_age")
    estimate_max_age_s: PositiveFloat = library_default(_S, "estimate_max_age")
    stale_action: Literal["hold", "retract"] = library_default(_S, "stale_action")
    #: a DEGRADED estimate (fewer than 4 landmarks for landmark_loss_s): ride on it, or stop
    estimator_action: Literal[ESTIMATOR_ACTIONS] = library_default(_S, "estimator_action")
    estimator_window_s: PositiveFloat = library_default(_H, "window")
    estimator_nis_max: PositiveFloat = library_default(_H, "nis_max")
    estimator_rejected_max: Annotated[float, Field(gt=0, le=1, allow_inf_nan=False)] = library_default(
        _H, "rejected_max")
    estimator_position_std_max_mm: PositiveFloat = 1e3 * library_default(_H, "position_std_max")
    estimator_orientation_std_max_deg: PositiveFloat = math.degrees(library_default(_H, "orientation_std_max"))
    landmark_loss_s: PositiveFloat = library_default(_H, "landmark_loss_time")
    #: run-time gain changes are ramped over this time (bumpless)
    gain_ramp_s: NonNegFloat = library_default(_S, "gain_ramp")

    def params(self, dt: float) -> SafetyParams:
        return SafetyParams(
            force_limit=self.force_limit_N, moment_limit=self.moment_limit_Nm, force_action=self.force_action,
            retract_distance=self.retract_distance_m, retract_speed=self.retract_speed_m_per_s,
            retract_acceleration=self.retract_acceleration_m_per_s2, retract_min_force=self.retract_min_force_N,
            joint_margin=self.joint_margin_rad, joint_velocity_limit=self.joint_velocity_limit_rad_per_s,
            joint_acceleration_limit=self.joint_acceleration_limit_rad_per_s2,
            command_step_limit=self.command_step_limit_rad, limit_action=self.limit_action,
            ft_max_age=self.ft_max_age_s, arm_max_age=self.arm_max_age_s, estimate_max_age=self.estimate_max_age_s,
            stale_action=self.stale_action, estimator_action=self.estimator_action, gain_ramp=self.gain_ramp_s,
            dt=dt)

    def health_params(self) -> HealthParams:
        return HealthParams(window=self.estimator_window_s, nis_max=self.estimator_nis_max,
                            rejected_max=self.estimator_rejected_max,
                            position_std_max=self.estimator_position_std_max_mm * 1e-3,
                            orientation_std_max=math.radians(self.estimator_orientation_std_max_deg),
                            landmark_loss_time=self.landmark_loss_s)


class StackConfig(_Strict):
    """The sections the controller and the estimator are built from (pbvic.runtime.stack.builder)."""

    impedance: ImpedanceConfig = ImpedanceConfig()
    task: TaskConfig = TaskConfig()
    estimator: EstimatorConfig = EstimatorConfig()
    control: ControlConfig = ControlConfig()
    safety: SafetyConfig = SafetyConfig()


#: period of the control tick [s] (the controller and its integrators)
CONTROL_PERIOD_S = library_default(ControllerConfig, "dt")
#: what the semi-implicit Euler step of the impedance must resolve: ω·dt (≤ 2 is the stability limit; at 0.5
#: a period still has 12 steps) and D·dt/M (the share of the velocity that damping removes in one step)
MAX_OMEGA_DT = 0.5
MAX_DAMPING_DT = 0.5
#: the steady press may use this share of the F/T range: touch-down and the approach's overshoot add to it
MAX_FORCE_SHARE_OF_RANGE = 0.8
#: ... and this share of the safety force limit (the touch-down's overshoot must not trip it)
MAX_PRESS_SHARE_OF_LIMIT = 0.8


def _impedance_problems(stack: StackConfig, k_e: float) -> list[str]:
    """What the 1 ms step cannot integrate: per part, ω·dt with the contact stiffness added (the largest
    eigenvalue of M⁻¹(K + K_e)), and D·dt/M."""
    imp, dt = stack.impedance, CONTROL_PERIOD_S
    out = []
    for (m, d, k), k_env, unit in ((("M_p", "D_p", "K_p"), k_e, "N/m"), (("M_o", "D_o", "K_o"), 0.0, "N·m/rad")):
        M, D, K = (imp.matrix(n) for n in (m, d, k))
        Minv = np.linalg.inv(M)
        w2 = float(np.max(np.linalg.eigvals(Minv @ (K + k_env * np.eye(3))).real))
        wdt = math.sqrt(max(w2, 0.0)) * dt
        if wdt > MAX_OMEGA_DT:
            env = f" in contact (ω² = (K + K_e)/M with the contact's K_e = {k_env:g} {unit}, MATH §6.4)" if k_env else ""
            out.append(f"impedance.{k}: too stiff for the {dt * 1e3:g} ms control step with impedance.{m}: "
                       f"ω·dt = {wdt:.3g}{env}; the step follows it only for ω·dt ≤ "
                       f"{MAX_OMEGA_DT:g} (unstable above 2): lower impedance.{k} or raise impedance.{m}")
        ddt = float(np.max(np.linalg.eigvals(Minv @ D).real)) * dt
        if ddt > MAX_DAMPING_DT:
            out.append(f"impedance.{d}: too much damping for the {dt * 1e3:g} ms control step with impedance.{m}: "
                       f"D·dt/M = {ddt:.3g}, at most {MAX_DAMPING_DT:g} (unstable above 2): lower impedance.{d} "
                       f"or raise impedance.{m}")
    return out


def expected_press_force(stack: StackConfig, k_e: float) -> float:
    """``depth · K_p K_e / (K_p + K_e)`` along the normal (K_p's zz; MATH §6.4), rigid surface if ``k_e = 0``."""
    kp = float(stack.impedance.matrix("K_p")[2, 2])
    return stack.task.depth_m * (kp if k_e <= 0.0 else kp * k_e / (kp + k_e))


def stack_problems(stack: StackConfig, k_e: float, force_range_N: float, range_key: str,
                   stiffness_key: str, torque_range_Nm: float | None = None, torque_range_key: str = "") -> list[str]:
    """Problems of the shared part no key shows alone, each naming the keys: ``k_e`` the contact stiffness,
    ``force_range_N`` and ``torque_range_Nm`` the F/T sensor's ranges (``range_key``, ``torque_range_key``
    and ``stiffness_key`` name them in the file)."""
    out = _impedance_problems(stack, k_e)
    f = expected_press_force(stack, k_e)
    limit = MAX_FORCE_SHARE_OF_RANGE * force_range_N
    if f > limit:
        out.append(f"task.depth_m: the press asks for {f:.0f} N (task.depth_m = {stack.task.depth_m:g} m against "
                   f"impedance.K_p in series with {stiffness_key}), more than the F/T sensor can measure with "
                   f"margin ({MAX_FORCE_SHARE_OF_RANGE:.0%} of {range_key} = {force_range_N:g} N is "
                   f"{limit:.0f} N): reduce task.depth_m or impedance.K_p")
    sf = stack.safety
    if sf.force_limit_N >= force_range_N:
        out.append(f"safety.force_limit_N: must be below the F/T sensor's range ({range_key} = {force_range_N:g} N), "
                   f"got {sf.force_limit_N:g} N: the sensor saturates before the limit is seen")
    elif f > MAX_PRESS_SHARE_OF_LIMIT * sf.force_limit_N:
        out.append(f"safety.force_limit_N: the press asks for {f:.0f} N, more than {MAX_PRESS_SHARE_OF_LIMIT:.0%} "
                   f"of safety.force_limit_N = {sf.force_limit_N:g} N (the touch-down's overshoot would trip "
                   f"it): raise safety.force_limit_N (below {range_key} = {force_range_N:g} N) or reduce "
                   f"task.depth_m")
    if torque_range_Nm is not None and sf.moment_limit_Nm >= torque_range_Nm:
        out.append(f"safety.moment_limit_Nm: must be below the F/T sensor's torque range ({torque_range_key} = "
                   f"{torque_range_Nm:g} N·m), got {sf.moment_limit_Nm:g} N·m")
    return out
