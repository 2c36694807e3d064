"""Calibration of a cell before its first run (``pbvic calibrate``): the camera's intrinsics from images of a
board, the fixed camera's pose in the robot base (eye-to-hand) from a board carried by the robot, and the F/T
sensor's bias with the tool's mass and centre of gravity from static poses.

Modules: ``board`` (board specs, detection, printable image), ``intrinsics``, ``handeye`` (extrinsics),
``toolload`` (F/T least squares), ``recording`` (inputs saved so a result can be recomputed),
``config_edit`` (a section of the deployment file, as a diff), ``cell`` (the robot the extrinsics and F/T
commands drive), ``cli`` (the command).
"""

from __future__ import annotations

__all__ = ["CalibrationError"]


class CalibrationError(ValueError):
    """The inputs cannot give a trustworthy result; the message says what is missing and what to add.
    ``pbvic calibrate`` prints it and exits with status 2."""
