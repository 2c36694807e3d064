"""The simulation part: a scenario is the shared sections (:class:`~pbvic.config.stack.StackConfig`) plus
what only the MuJoCo world needs — the object's true pose, stiffness and motion, the camera it renders, the
servo, the simulated F/T sensor's noise and range, scheduled faults — and the experiments to run on it.

Every key a file leaves out takes the paper's value, so a scenario can be a few lines.
"""

from __future__ import annotations

import math
from importlib import resources
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, ValidationError, field_validator, model_validator

from .base import ConfigError, NonNegFloat, PositiveFloat, Vec3, _Strict, format_validation_error, read_toml
from .deployment import CameraCalibrationConfig
from .stack import Measurement, StackConfig, stack_problems

__all__ = ["MotionConfig", "ObjectConfig", "CalibrationErrorConfig", "CameraConfig", "ServoConfig",
           "ForceTorqueConfig", "FaultConfig", "ExperimentConfig", "Scenario", "parse_scenario", "load_scenario",
           "scenario_dir", "default_scenario_path"]


class MotionConfig(_Strict):
    """How the object moves: ``static``, ``constant_velocity`` or ``sinusoid`` (about its start pose), from
    ``start_s`` to ``end_s`` (default: the whole run); it rests outside that window, e.g. a push of
    ``velocity_m_per_s · (end_s − start_s)`` into the tool during the hold.

    Rotation, in the same law and window (base axes): ``constant_velocity`` turns at
    ``angular_velocity_deg_per_s`` (a rotation vector per second), ``sinusoid`` by the rotation vector
    ``rotation_amplitude_deg · sin(2π f τ)``; both about the point ``rotation_center_m`` of the object's frame
    (default its origin: the plate's centre, the sphere's centre), which moves with the translation."""

    kind: Literal["static", "constant_velocity", "sinusoid"] = "static"
    velocity_m_per_s: Vec3 = (0.0, 0.0, 0.0)
    amplitude_m: Vec3 = (0.0, 0.0, 0.0)
    angular_velocity_deg_per_s: Vec3 = (0.0, 0.0, 0.0)
    rotation_amplitude_deg: Vec3 = (0.0, 0.0, 0.0)
    rotation_center_m: Vec3 = (0.0, 0.0, 0.0)
    frequency_hz: PositiveFloat = 0.1
    start_s: NonNegFloat = 0.0
    end_s: PositiveFloat | None = None

    @model_validator(mode="after")
    def _window(self):
        if self.end_s is not None and self.end_s <= self.start_s:
            raise ValueError(f"end_s ({self.end_s}) must be after start_s ({self.start_s})")
        return self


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
    """The camera the world renders with (its true model is the world's) and the model the estimator is
    handed: the true one with ``calibration_error``, or ``calibrated``, a deployment-style ``[camera]``
    section as ``pbvic calibrate`` writes it (its ``period_ms`` is not used: this section's is).

    Its pose in the base frame: fixed in the cell, looking at ``target_m`` (default: the object's initial
    position) from ``distance_m``, ``elevation_deg`` above the horizontal and ``azimuth_deg`` about the
    vertical (−90°: from −y, beside the arm), with a vertical field of view ``fovy_deg``. Exposures at
    ``phase_ms + k · period_ms`` of simulated time (several cameras, ``[[cameras]]``, each its own)."""

    width: Annotated[int, Field(ge=64, le=4096)] = 640
    height: Annotated[int, Field(ge=48, le=4096)] = 480
    render: bool = True
    pixel_noise_px: NonNegFloat = math.sqrt(2.5)  # feature-level mode; the paper's Π_f = 2.5 px²
    period_ms: Annotated[int, Field(ge=5, le=1000)] = 38
    phase_ms: Annotated[float, Field(ge=0, allow_inf_nan=False)] = 0.0
    distance_m: Annotated[float, Field(gt=0.1, le=10.0, allow_inf_nan=False)] = 1.2
    elevation_deg: Annotated[float, Field(ge=-89.0, le=89.0, allow_inf_nan=False)] = 40.0
    azimuth_deg: Annotated[float, Field(ge=-360.0, le=360.0, allow_inf_nan=False)] = -90.0
    target_m: Vec3 | None = None
    fovy_deg: Annotated[float, Field(gt=5.0, lt=170.0, allow_inf_nan=False)] = 45.0
    calibration_error: CalibrationErrorConfig = CalibrationErrorConfig()
    calibrated: CameraCalibrationConfig | None = None

    @model_validator(mode="after")
    def _phase_within_period(self):
        if self.phase_ms >= self.period_ms:
            raise ValueError(f"phase_ms ({self.phase_ms:g}) must be below period_ms ({self.period_ms})")
        return self

    @model_validator(mode="after")
    def _one_estimator_camera(self):
        if self.calibrated is not None:
            if self.calibration_error != CalibrationErrorConfig():
                raise ValueError("calibrated and calibration_error both give the estimator's camera: keep one")
            if (self.calibrated.width, self.calibrated.height) != (self.width, self.height):
                raise ValueError(f"calibrated is for {self.calibrated.width}×{self.calibrated.height} images, the "
                                 f"camera renders {self.width}×{self.height}")
        return self


class ServoConfig(_Strict):
    """Joint position servo of the simulated arm (an industrial cascade: P position loop of gain
    2π·position_loop_hz over a velocity loop of bandwidth 2π·velocity_loop_hz, gravity fed forward)."""

    position_loop_hz: PositiveFloat = 10.0
    velocity_loop_hz: PositiveFloat = 50.0
    delay_cycles: Annotated[int, Field(ge=0, le=10)] = 1
    velocity_integral_time_s: NonNegFloat = 0.0


class ForceTorqueConfig(_Strict):
    """The simulated F/T sensor. (Older scenario files set the controller's wrench filter here as
    ``filter_cutoff_hz``: it is read as ``[control] wrench_filter_cutoff_hz``.)"""

    noise_force_N: NonNegFloat = 0.1
    noise_torque_Nm: NonNegFloat = 0.005
    bias_force_N: Vec3 = (0.0, 0.0, 0.0)
    bias_torque_Nm: Vec3 = (0.0, 0.0, 0.0)
    range_force_N: PositiveFloat = 130.0
    range_torque_Nm: PositiveFloat = 10.0


class FaultConfig(_Strict):
    """A scheduled fault: ``occlusion`` (hide ``landmarks`` by index), ``camera_dropout`` (no new frame),
    ``ft_dropout`` (no new F/T sample), ``ft_packet_loss`` (each F/T sample lost with ``probability``).
    ``camera``: the index of the one camera an occlusion or a camera dropout hits (several cameras,
    ``[[cameras]]``); without it every camera."""

    kind: Literal["occlusion", "camera_dropout", "ft_dropout", "ft_packet_loss"]
    start_s: NonNegFloat
    end_s: PositiveFloat  # or ``duration_s`` in the file: the end is then start_s + duration_s
    landmarks: list[Annotated[int, Field(ge=0, le=7)]] = []
    probability: Annotated[float, Field(gt=0, le=1, allow_inf_nan=False)] | None = None
    camera: Annotated[int, Field(ge=0)] | None = None

    def hits_camera(self, i: int) -> bool:
        """Whether this fault hits camera ``i`` (a camera fault without ``camera`` hits every camera)."""
        return self.camera is None or self.camera == i

    @model_validator(mode="before")
    @classmethod
    def _duration(cls, data):
        # a fault given by its length (a sweep draws its start and keeps its length)
        if isinstance(data, dict) and "duration_s" in data:
            if "end_s" in data:
                raise ValueError("end_s and duration_s both give the fault's end: keep one")
            data = dict(data)
            d, s0 = data.pop("duration_s"), data.get("start_s")
            if not isinstance(d, (int, float)) or isinstance(d, bool) or not d > 0:
                raise ValueError(f"duration_s: expected a positive number of seconds (got {d!r})")
            if isinstance(s0, (int, float)) and not isinstance(s0, bool):
                data["end_s"] = s0 + d
        return data

    @model_validator(mode="after")
    def _ordered(self):
        if self.end_s <= self.start_s:
            raise ValueError(f"end_s ({self.end_s}) must be after start_s ({self.start_s})")
        if self.kind == "occlusion" and not self.landmarks:
            raise ValueError("an occlusion needs the indices of the hidden landmarks in 'landmarks'")
        if (self.kind == "ft_packet_loss") != (self.probability is not None):
            raise ValueError("'probability' (the share of F/T samples lost, 0 < p ≤ 1) goes with kind = "
                             "\"ft_packet_loss\" and only with it")
        if self.camera is not None and self.kind not in ("occlusion", "camera_dropout"):
            raise ValueError(f"'camera' (the camera a fault hits) goes with an occlusion or a camera_dropout, "
                             f"not with kind = \"{self.kind}\"")
        return self


class ExperimentConfig(_Strict):
    """One run of a scenario with its own estimator settings (e.g. the paper's experiments 1 and 2)."""

    name: str
    measurements: list[Measurement] | None = None
    contact_model: Literal["constraint", "paper"] | None = None


class Scenario(StackConfig):
    name: str = "scenario"
    seed: Annotated[int, Field(ge=0)] = 0
    duration_s: PositiveFloat | None = None  # default: the task's length plus 1 s
    object: ObjectConfig = ObjectConfig()
    camera: CameraConfig = CameraConfig()
    #: several cameras (``[[cameras]]``, each a ``[camera]`` section); ``camera`` is then the first of them
    cameras: list[CameraConfig] = []
    servo: ServoConfig = ServoConfig()
    ft: ForceTorqueConfig = ForceTorqueConfig()
    faults: list[FaultConfig] = []
    experiments: list[ExperimentConfig] = []

    @model_validator(mode="before")
    @classmethod
    def _cameras_list(cls, data):
        # [[cameras]] names every camera, [camera] the one camera of older files: the first of the list is
        # `camera` (a [camera] equal to it, as a dumped scenario carries, is accepted)
        if isinstance(data, dict) and isinstance(data.get("cameras"), list) and data["cameras"]:
            if "camera" in data and data["camera"] != data["cameras"][0]:
                raise ValueError("camera and cameras both describe the cameras: give every camera as a "
                                 "[[cameras]] entry and no [camera] section")
            data = {**data, "camera": data["cameras"][0]}
        return data

    @model_validator(mode="after")
    def _cameras_render_alike(self):
        for i, c in enumerate(self.cameras):
            if c.render != self.cameras[0].render:
                raise ValueError(f"cameras.{i}.render: every camera renders or none does (cameras.0.render is "
                                 f"{self.cameras[0].render})")
        return self

    @model_validator(mode="after")
    def _fault_cameras_exist(self):
        n = len(self.camera_list())
        for i, f in enumerate(self.faults):
            if f.camera is not None and f.camera >= n:
                raise ValueError(f"faults.{i}.camera: camera {f.camera} does not exist (the scenario has {n} "
                                 f"camera{'s' if n > 1 else ''}, indices 0 … {n - 1})")
        return self

    def camera_list(self) -> list[CameraConfig]:
        """The scenario's cameras: its ``[[cameras]]``, or its one ``[camera]``."""
        return list(self.cameras) if self.cameras else [self.camera]

    @model_validator(mode="before")
    @classmethod
    def _legacy_filter_key(cls, data):
        # [ft] filter_cutoff_hz is the older home of [control] wrench_filter_cutoff_hz: move it there
        if isinstance(data, dict) and isinstance(data.get("ft"), dict) and "filter_cutoff_hz" in data["ft"]:
            ctl = data.get("control", {})
            if isinstance(ctl, dict) and "wrench_filter_cutoff_hz" in ctl:
                raise ValueError("ft.filter_cutoff_hz and control.wrench_filter_cutoff_hz set the same wrench "
                                 "filter: give only control.wrench_filter_cutoff_hz")
            data = dict(data)
            ft = dict(data["ft"])
            cutoff = ft.pop("filter_cutoff_hz")
            data["ft"] = ft
            data["control"] = {**(ctl if isinstance(ctl, dict) else {}), "wrench_filter_cutoff_hz": cutoff}
        return data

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


def parse_scenario(data: dict, source: str = "<scenario>") -> Scenario:
    """Validate ``data`` into a :class:`Scenario`, then check what no single key can: that the control step
    integrates the impedance and that the sensor can measure the press."""
    try:
        scn = Scenario.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc, source)) from None
    problems = stack_problems(scn, scn.object.stiffness_N_per_m, scn.ft.range_force_N, "ft.range_force_N",
                              "object.stiffness_N_per_m", scn.ft.range_torque_Nm, "ft.range_torque_Nm")
    if problems:
        raise ConfigError("\n".join(f"{source}: {p}" for p in problems))
    return scn


def load_scenario(path: str | Path) -> Scenario:
    return parse_scenario(read_toml(path, "scenario"), str(path))


def scenario_dir() -> Path:
    """The folder of the shipped scenarios (pbvic/scenarios)."""
    return Path(str(resources.files("pbvic") / "scenarios"))


def default_scenario_path() -> Path:
    """The paper's scenario, what ``pbvic sim`` runs without arguments."""
    return scenario_dir() / "paper.toml"
