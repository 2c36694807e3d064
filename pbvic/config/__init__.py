"""Typed, validated configuration loaded from TOML, in three parts (DESIGN.md "Configuration"):

* :mod:`pbvic.config.stack` — what the controller and the estimator need, shared by both kinds of file;
* :mod:`pbvic.config.scenario` — a simulation scenario: the shared part plus the world, noise and faults;
* :mod:`pbvic.config.deployment` — a deployment: the shared part plus the robot, its model and tool, the
  calibrated camera, the devices by kind, Zenoh and real-time settings.

A wrong key or value is a :class:`ConfigError` that names the file, the dotted key, what was expected and
what was given; the CLI prints it and exits with status 2, without a traceback.
"""

from .base import ConfigError, format_validation_error, read_toml
from .scenario import (
    CalibrationErrorConfig,
    CameraConfig,
    ExperimentConfig,
    FaultConfig,
    ForceTorqueConfig,
    MotionConfig,
    ObjectConfig,
    Scenario,
    ServoConfig,
    default_scenario_path,
    load_scenario,
    parse_scenario,
    scenario_dir,
)
from .stack import (
    CONTROL_PERIOD_S,
    MAX_DAMPING_DT,
    MAX_FORCE_SHARE_OF_RANGE,
    MAX_OMEGA_DT,
    MAX_PRESS_SHARE_OF_LIMIT,
    ControlConfig,
    EstimatorConfig,
    ImpedanceConfig,
    SafetyConfig,
    StackConfig,
    TaskConfig,
    expected_press_force,
    stack_problems,
)

__all__ = [
    "ConfigError", "format_validation_error", "read_toml",
    "StackConfig", "ImpedanceConfig", "TaskConfig", "EstimatorConfig", "ControlConfig", "SafetyConfig",
    "stack_problems", "MAX_PRESS_SHARE_OF_LIMIT",
    "expected_press_force", "CONTROL_PERIOD_S", "MAX_OMEGA_DT", "MAX_DAMPING_DT", "MAX_FORCE_SHARE_OF_RANGE",
    "MotionConfig", "ObjectConfig", "CalibrationErrorConfig", "CameraConfig", "ServoConfig", "ForceTorqueConfig",
    "FaultConfig", "ExperimentConfig", "Scenario", "parse_scenario", "load_scenario", "scenario_dir", "default_scenario_path",
]
