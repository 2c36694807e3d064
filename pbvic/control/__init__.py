"""1 kHz control: wrench pipeline, contact detection, task planner, compliant-frame impedance, CLIK and the
controller tick that chains them (MATH.md §3.1, §6, §7, §8)."""

from pbvic.control.clik import Clik, ClikParams
from pbvic.control.controller import HOLD_REASONS, Controller, ControllerConfig, ControllerStatus
from pbvic.control.impedance import ImpedanceParams, ImpedanceState, impedance_step
from pbvic.control.planner import PHASES, PlannerParams, TaskPlanner, TrapezoidProfile
from pbvic.control.wrench import ContactDetector, WrenchParams, WrenchPipeline

__all__ = [
    "Clik",
    "ClikParams",
    "ContactDetector",
    "Controller",
    "ControllerConfig",
    "ControllerStatus",
    "HOLD_REASONS",
    "ImpedanceParams",
    "ImpedanceState",
    "PHASES",
    "PlannerParams",
    "TaskPlanner",
    "TrapezoidProfile",
    "WrenchParams",
    "WrenchPipeline",
    "impedance_step",
]
