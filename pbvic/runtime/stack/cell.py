"""The cell a stack runs in, derived in one place from a deployment or a scenario: the tool on the F/T
sensor, the object's shape, the camera model the estimator is handed and its period, the nominal object
orientation (the prior of the pattern's 180° symmetry), the object's distance from the camera (sizes the
landmark detector), the arm model and the device sections.

``Cell.of_scenario`` is the lockstep simulation's cell (and its replay's): the shipped tool, the world's
camera with the scenario's calibration errors. ``Cell.of_deployment`` is a deployment's (``pbvic run``),
which in a simulation takes what its file does not set from its scenario. The camera model of a simulation
deployment without ``[camera]`` needs the simulated world (MuJoCo): it is built when first asked for, so the
control process, which needs no camera, never builds a world.
"""

from __future__ import annotations

from functools import cached_property

import numpy as np

from pbvic.config import CONTROL_PERIOD_S, ConfigError, Scenario
from pbvic.shapes import SHIPPED_TOOL, ObjectShape, ToolSpec, object_shape
from pbvic.spatial import rpy_to_rot

__all__ = ["Cell"]


class Cell:
    """What the stack needs to know of its cell (see the module docstring). ``camera_factory`` makes the
    estimator's camera model when first asked for; ``object_distance_m`` defaults to the distance from that
    camera to ``object_position_m``. Several cameras: ``camera_factory`` returns the list of their models
    (``camera`` is then the first) and ``object_distance_m`` may be a list (one distance per camera)."""

    def __init__(self, tool: ToolSpec, shape: ObjectShape, camera_factory, camera_period_s: float, prior_R,
                 object_position_m, devices=None, model_path=None, object_distance_m=None):
        self.tool, self.shape = tool, shape
        self._camera_factory = camera_factory
        self.camera_period_s = float(camera_period_s)
        self.prior_R = np.asarray(prior_R, dtype=float)
        self.object_position_m = np.asarray(object_position_m, dtype=float)
        self.devices, self.model_path = devices, model_path
        if isinstance(object_distance_m, (list, tuple)):
            self.object_distances_m = [float(d) for d in object_distance_m]
        elif object_distance_m is not None:
            self.object_distance_m = float(object_distance_m)

    @cached_property
    def cameras(self) -> list:
        """The calibrated camera models the estimator uses, one per camera (one camera: a list of one)."""
        c = self._camera_factory()
        return list(c) if isinstance(c, (list, tuple)) else [c]

    @property
    def camera(self):
        """The (first) calibrated camera model the estimator uses (:class:`~pbvic.vision.camera.CameraModel`)."""
        return self.cameras[0]

    @cached_property
    def object_distance_m(self) -> float:
        if "object_distances_m" in self.__dict__:
            return self.object_distances_m[0]
        return float(np.linalg.norm(self.object_position_m - self.camera.p_base_cam))

    @cached_property
    def object_distances_m(self) -> list[float]:
        """The object's distance from each camera [m] (sizes each camera's landmark detector)."""
        if len(self.cameras) == 1:
            return [self.object_distance_m]
        return [float(np.linalg.norm(self.object_position_m - c.p_base_cam)) for c in self.cameras]

    @property
    def contact_o(self) -> np.ndarray:
        return self.shape.contact_o

    @property
    def arm_period_s(self) -> float:
        """The arm's cycle as configured (KUKA RSI's ``period_s``), else the 1 ms control tick: the control
        session sub-steps the controller within a longer cycle."""
        return float(getattr(getattr(self.devices, "arm", None), "period_s", CONTROL_PERIOD_S))

    @classmethod
    def of_scenario(cls, scn: Scenario, world) -> Cell:
        """The simulated cell of ``scn`` in ``world`` (pbvic.runtime.stack.simulation.build_world): the shipped tool,
        the estimator camera of the scenario (its ``[camera.calibrated]`` or the world's true camera with the
        calibration errors), the nominal distance from the true camera to the object."""
        from pbvic.runtime.stack.simulation import estimator_camera, estimator_cameras

        o = scn.object
        p_obj = world.object_T(0.0)[:3, 3]
        n = len(scn.camera_list())
        if n == 1:
            return cls(SHIPPED_TOOL, object_shape(o.kind, o.radius_m), lambda: estimator_camera(world, scn),
                       scn.camera.period_ms * 1e-3, rpy_to_rot(np.radians(o.rpy_deg)), p_obj,
                       object_distance_m=float(np.linalg.norm(p_obj - world.true_camera().p_base_cam)))
        # several cameras: the EKF's nominal step is camera 0's period (each step is given its own dt)
        return cls(SHIPPED_TOOL, object_shape(o.kind, o.radius_m), lambda: estimator_cameras(world, scn),
                   scn.camera.period_ms * 1e-3, rpy_to_rot(np.radians(o.rpy_deg)), p_obj,
                   object_distance_m=[float(np.linalg.norm(p_obj - world.true_camera(i).p_base_cam))
                                      for i in range(n)])

    @classmethod
    def of_deployment(cls, dep, scn: Scenario | None = None) -> Cell:
        """The cell of a deployment (``scn``: its simulation's scenario, or None): its ``[tool]``, ``[object]``
        (a simulation without one: the scenario's), ``[camera]`` (a simulation without one: the simulated
        world's, with the scenario's calibration errors), model and devices."""
        if scn is not None and "object" not in dep.model_fields_set:
            o = scn.object
        else:
            o = dep.object
        t = dep.tool
        tool = ToolSpec(t.mass_kg, tuple(t.com_m), t.tip_radius_m)
        if dep.camera is not None:
            period = dep.camera.period_ms * 1e-3
        elif scn is not None:
            period = scn.camera.period_ms * 1e-3
        else:
            raise ConfigError("camera: required (the calibrated camera the estimator uses)")
        return cls(tool, object_shape(o.kind, o.radius_m), lambda: _deployment_camera(dep, scn), period,
                   rpy_to_rot(np.radians(o.rpy_deg)), o.position_m, devices=dep.devices, model_path=dep.model)


def _deployment_camera(dep, scn):
    if dep.camera is not None:
        return dep.camera.camera_model()
    if scn is None:
        raise ConfigError("camera: required (the calibrated camera the estimator uses)")
    from pbvic.runtime.stack.simulation import estimator_camera
    from sim_backend.scenario import build_world

    world, _ = build_world(scn, render=False)
    return estimator_camera(world, scn)
