"""The cell the extrinsics and F/T calibrations drive: move the arm to a joint configuration and wait until it
rests, read its joints, average the F/T sensor, grab an image.

A ``[simulation]`` deployment is driven in-process on its scenario's MuJoCo world (``sim_backend.calibration``:
the simulated arm's servo, the simulated F/T sensor, the rendered camera). A real arm is driven by the
real-time control stack (its controller-clocked drivers need a set-point every cycle): that is where a real
cell plugs in, as another :class:`CalibrationCell`; until then a real cell is calibrated from recorded poses,
images and F/T samples (``--from-recording``, the manifest format in ``pbvic.calibration.recording``).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from . import CalibrationError

__all__ = ["CalibrationCell", "open_cell"]


class CalibrationCell(Protocol):
    def move_to(self, q: np.ndarray) -> None:
        """Move to the joint configuration ``q`` [rad] and return when the arm rests there."""

    def joint_positions(self) -> np.ndarray:
        """The measured joint positions [rad]."""

    def wrench_samples(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """The next ``n`` F/T samples as read (sensor frame, bias and tool weight included): force and
        torque, n×3 each."""

    def image(self) -> np.ndarray:
        """A grey image from the camera, now."""

    def default_poses(self, purpose: str) -> list[np.ndarray]:
        """A pose set for ``purpose`` ("extrinsics" or "ft") when the user gives none."""

    def close(self) -> None: ...


def open_cell(dep, board=None) -> CalibrationCell:
    """The cell of deployment ``dep``; ``board`` (a :class:`~pbvic.calibration.board.Board`) is carried by the
    robot for the extrinsics."""
    if dep.simulation is not None:
        from sim_backend.calibration import SimCalibrationCell  # the composition root's lazy import

        return SimCalibrationCell.from_scenario_file(dep.simulation.scenario, board)
    kinds = f"{dep.devices.arm.kind} arm, {dep.devices.ft.kind} F/T sensor, {dep.devices.camera.kind} camera"
    raise CalibrationError(
        f"driving the cell's devices ({kinds}) needs the real-time control stack, which calibration does not "
        "use yet: move the robot through the poses yourself, record the joint positions with the images (or F/T "
        "samples) in a folder with a manifest.json (format: pbvic.calibration.recording) and pass it with "
        "--from-recording")
