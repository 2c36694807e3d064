"""Typed, validated configuration loaded from TOML.

Every key that a file leaves out takes the paper's value, so a scenario can be a few lines. A wrong key or
value raises :class:`ConfigError` whose message names the file, the dotted key, what was expected and what
was given; the CLI prints it and exits with status 2, without a traceback.

pydantic does the typing and validation (``extra="forbid"`` turns a misspelt key into an error instead of
a silently ignored setting).
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, ValidationError, field_validator, model_validator

__all__ = [
    "ConfigError",
    "MotionConfig",
    "ObjectConfig",
    "CalibrationErrorConfig",
    "CameraConfig",
    "EstimatorConfig",
    "ImpedanceConfig",
    "TaskConfig",
    "ServoConfig",
    "ForceTorqueConfig",
    "FaultConfig",
    "ExperimentConfig",
    "Scenario",
    "load_scenario",
    "parse_scenario",
    "format_validation_error",
]


class ConfigError(ValueError):
    """A configuration file is unreadable or invalid; the message is meant for the user as it is."""


PositiveFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegFloat = Annotated[float, Field(ge=0, allow_inf_nan=False)]
FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]


def _three(v):
    if isinstance(v, (list, tuple)) and len(v) != 3:
        raise ValueError(f"expected a list of 3 numbers, got {len(v)}")
    return v


Vec3 = Annotated[tuple[FiniteFloat, FiniteFloat, FiniteFloat], BeforeValidator(_three)]
Measurement = Literal["vision", "force", "joint"]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)


class MotionConfig(_Strict):
    """How the object moves: ``static``, ``constant_velocity`` or ``sinusoid`` (about its start pose)."""

    kind: Literal["static", "constant_velocity", "sinusoid"] = "static"
    velocity_m_per_s: Vec3 = (0.0, 0.0, 0.0)
    amplitude_m: Vec3 = (0.0, 0.0, 0.0)
    frequency_hz: PositiveFloat = 0.1


class ObjectConfig(_Strict):
    kind: Literal["plane", "sphere"] = "plane"
    position_m: Vec3 = (0.86, 0.0, 0.30)
    rpy_deg: Vec3 = (0.0, 0.0, 0.0)
    radius_m: Annotated[float, Field(gt=0, le=0.10, allow_inf_nan=False)] = 0.10
    stiffness_N_per_m: PositiveFloat = 46000.0
    #: contact damping (the surface's own dissipation, ≈ 0.8 of critical for the arm's reflected mass)
    damping_N_s_per_m: PositiveFloat = 1000.0
    motion: MotionConfig = MotionConfig()

    @field_validator("motion", mode="before")
    @classmethod
    def _motion_shorthand(cls, v):
        # `motion = "static"` is accepted as a shorthand for `[object.motion] kind = "static"`
        return {"kind": v} if isinstance(v, str) else v


class CalibrationErrorConfig(_Strict):
    """Errors of the camera model handed to the estimator (the simulation renders with the true one).

    ``translation_mm``: error of the camera position in the base frame; ``rotation_deg``: rotation vector
    of the error in the camera frame; ``focal_pct``: relative error of fx and fy in percent."""

    translation_mm: Vec3 = (0.0, 0.0, 0.0)
    rotation_deg: Vec3 = (0.0, 0.0, 0.0)
    focal_pct: Annotated[float, Field(gt=-50, lt=50, allow_inf_nan=False)] = 0.0


class CameraConfig(_Strict):
    width: Annotated[int, Field(ge=64, le=4096)] = 640
    height: Annotated[int, Field(ge=48, le=4096)] = 480
    render: bool = True
    pixel_noise_px: NonNegFloat = math.sqrt(2.5)  # feature-level mode; the paper's Π_f = 2.5 px²
    period_ms: Annotated[int, Field(ge=5, le=1000)] = 38
    calibration_error: CalibrationErrorConfig = CalibrationErrorConfig()


class EstimatorConfig(_Strict):
    measurements: list[Measurement] = ["vision", "force", "joint"]
    contact_model: Literal["constraint", "paper"] = "constraint"
    planner_filter_tau_s: PositiveFloat = 0.3
    planner_filter_order: Annotated[int, Field(ge=1, le=2)] = 2
    planner_filter_max_speed_m_per_s: NonNegFloat = 0.003
    pixel_variance_px2: PositiveFloat = 2.5
    normal_variance: PositiveFloat = 5e-4
    contact_variance_m2: PositiveFloat = 1e-6
    gate_probability: Annotated[float, Field(gt=0.5, lt=1.0)] = 0.99
    #: contact stiffness the estimator assumes (the paper's estimate); 0 treats the object as rigid
    environment_stiffness_N_per_m: NonNegFloat = 46000.0
    #: camera-bias states of the EKF: the extrinsic calibration error, learnt in contact (see ekf.py)
    camera_bias: Literal["none", "translation", "pose"] = "pose"
    #: accuracy of the camera calibration: the prior σ of the camera-bias states
    calibration_std_mm: PositiveFloat = 20.0
    calibration_std_deg: PositiveFloat = 1.0

    @field_validator("measurements")
    @classmethod
    def _measurements(cls, v):
        if "vision" not in v:
            raise ValueError("must include 'vision' (the estimator is initialised from the image)")
        if len(set(v)) != len(v):
            raise ValueError("lists a measurement twice")
        return v


def _spd(value, name: str) -> np.ndarray:
    a = np.atleast_2d(np.asarray(value, dtype=float))
    if a.shape == (1, 1):
        a = a[0, 0] * np.eye(3)
    elif a.shape == (1, 3):
        a = np.diag(a[0])
    if a.shape != (3, 3) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: expected a positive number, 3 diagonal values or a 3×3 matrix")
    if not np.allclose(a, a.T) or np.linalg.eigvalsh(a).min() <= 0.0:
        raise ValueError(f"{name}: must be symmetric positive definite")
    return a


Gain = float | list[float] | list[list[float]]


class ImpedanceConfig(_Strict):
    """Impedance parameters (MATH §6, §9): a number (isotropic), 3 diagonal values or a 3×3 SPD matrix."""

    M_p: Gain = 40.0
    # The paper's D_p = 26.3 leaves the contact mode almost undamped (ζ ≈ 0.01, MATH §6.4); with the
    # simulated servo's lag (≈ 12 Hz position loop, one cycle of delay) the tool bounces at touch-down.
    # 450 holds up to 9 ms of extra loop delay (MATH §6.4: 408 needed at 9 ms, 451.6 at 10); paper_damping.toml keeps 26.3.
    D_p: Gain = 450.0
    K_p: Gain = 1020.0
    M_o: Gain = 15.0
    D_o: Gain = 17.4
    K_o: Gain = 3.0

    @model_validator(mode="after")
    def _positive_definite(self):
        for name in ("M_p", "D_p", "K_p", "M_o", "D_o", "K_o"):
            _spd(getattr(self, name), name)
        return self

    def matrix(self, name: str) -> np.ndarray:
        return _spd(getattr(self, name), name)


class TaskConfig(_Strict):
    """The paper's task in the object frame (MATH §8): approach along −z_o, hold, retract."""

    start_height_m: PositiveFloat = 0.05
    depth_m: NonNegFloat = 0.05
    cruise_speed_m_per_s: PositiveFloat = 0.01
    acceleration_m_per_s2: PositiveFloat = 0.01
    hold_s: NonNegFloat = 2.0
    retract: bool = True
    settle_s: NonNegFloat = 0.5  # time at the start pose before the approach (filter convergence)


class ServoConfig(_Strict):
    """Joint position servo of the simulated arm (an industrial cascade: P position loop of gain
    2π·position_loop_hz over a velocity loop of bandwidth 2π·velocity_loop_hz, gravity fed forward)."""

    position_loop_hz: PositiveFloat = 10.0
    velocity_loop_hz: PositiveFloat = 50.0
    delay_cycles: Annotated[int, Field(ge=0, le=10)] = 1
    velocity_integral_time_s: NonNegFloat = 0.0


class ForceTorqueConfig(_Strict):
    noise_force_N: NonNegFloat = 0.1
    noise_torque_Nm: NonNegFloat = 0.005
    bias_force_N: Vec3 = (0.0, 0.0, 0.0)
    bias_torque_Nm: Vec3 = (0.0, 0.0, 0.0)
    range_force_N: PositiveFloat = 130.0
    range_torque_Nm: PositiveFloat = 10.0
    filter_cutoff_hz: PositiveFloat = 100.0


class FaultConfig(_Strict):
    """A scheduled fault: ``occlusion`` (hide ``landmarks`` by index), ``camera_dropout``, ``ft_dropout``."""

    kind: Literal["occlusion", "camera_dropout", "ft_dropout"]
    start_s: NonNegFloat
    end_s: PositiveFloat
    landmarks: list[Annotated[int, Field(ge=0, le=7)]] = []

    @model_validator(mode="after")
    def _ordered(self):
        if self.end_s <= self.start_s:
            raise ValueError(f"end_s ({self.end_s}) must be after start_s ({self.start_s})")
        if self.kind == "occlusion" and not self.landmarks:
            raise ValueError("an occlusion needs the indices of the hidden landmarks in 'landmarks'")
        return self


class ExperimentConfig(_Strict):
    """One run of a scenario with its own estimator settings (e.g. the paper's experiments 1 and 2)."""

    name: str
    measurements: list[Measurement] | None = None
    contact_model: Literal["constraint", "paper"] | None = None


class Scenario(_Strict):
    name: str = "scenario"
    seed: Annotated[int, Field(ge=0)] = 0
    duration_s: PositiveFloat | None = None  # default: the task's length plus 1 s
    object: ObjectConfig = ObjectConfig()
    camera: CameraConfig = CameraConfig()
    estimator: EstimatorConfig = EstimatorConfig()
    impedance: ImpedanceConfig = ImpedanceConfig()
    task: TaskConfig = TaskConfig()
    servo: ServoConfig = ServoConfig()
    ft: ForceTorqueConfig = ForceTorqueConfig()
    faults: list[FaultConfig] = []
    experiments: list[ExperimentConfig] = []

    def experiment_list(self) -> list[tuple[str, "Scenario"]]:
        """The runs this scenario asks for: each experiment's overrides applied, or the scenario itself."""
        if not self.experiments:
            return [(self.name, self)]
        runs = []
        for exp in self.experiments:
            est = self.estimator.model_dump()
            if exp.measurements is not None:
                est["measurements"] = exp.measurements
            if exp.contact_model is not None:
                est["contact_model"] = exp.contact_model
            data = self.model_dump()
            data["estimator"] = est
            data["experiments"] = []
            runs.append((exp.name, Scenario.model_validate(data)))
        return runs


def format_validation_error(exc: ValidationError, source: str) -> str:
    lines = []
    for err in exc.errors():
        key = ".".join(str(p) for p in err["loc"] if not (isinstance(p, str) and p.startswith("function-")))
        if err["type"] == "extra_forbidden":
            lines.append(f"{source}: {key}: unknown key")
            continue
        msg = err["msg"].removeprefix("Value error, ")
        given = err.get("input")
        shown = "" if isinstance(given, dict) else f" (got {given!r})"
        lines.append(f"{source}: {key or '<top level>'}: {msg}{shown}")
    return "\n".join(lines)


def parse_scenario(data: dict, source: str = "<scenario>") -> Scenario:
    try:
        return Scenario.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc, source)) from None


def load_scenario(path: str | Path) -> Scenario:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the scenario file: {exc.strerror}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    return parse_scenario(data, str(path))
