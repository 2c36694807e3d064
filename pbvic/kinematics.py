"""Arm kinematics on Pinocchio: forward kinematics and geometric Jacobians of named frames.

``Kinematics`` owns one Pinocchio ``Model`` and one ``Data``. The hot path is::

    kin.update(q)        # one FK + joint Jacobians, frame placements of the tracked frames
    kin.p_tip, kin.R_tip  # views into Pinocchio's data, refreshed in place by update()
    kin.J_tip             # 6×n [v; ω] of the tip, LOCAL_WORLD_ALIGNED, rebound by update() (read it anew)

Geometric Jacobians are ``[v; ω]`` (linear rows first, Pinocchio's order). The reference frame is always
named: ``"local_world_aligned"`` (velocity of the frame origin and angular velocity, both in base axes) or
``"local"`` (both in the frame's own axes). ``"world"`` (Pinocchio's spatial velocity at the base origin)
is also accepted because it is occasionally useful, but it is *not* the velocity of the frame origin.
"""

from __future__ import annotations

import math
from importlib import resources
from pathlib import Path

import numpy as np
import pinocchio as pin

__all__ = ["Kinematics", "default_model_path", "REFERENCE_FRAMES"]

REFERENCE_FRAMES = {
    "local_world_aligned": pin.ReferenceFrame.LOCAL_WORLD_ALIGNED,
    "local": pin.ReferenceFrame.LOCAL,
    "world": pin.ReferenceFrame.WORLD,
}


def default_model_path() -> Path:
    """Path of the shipped 6-DOF arm (``pbvic/models/arm6.xml``)."""
    return Path(str(resources.files("pbvic") / "models" / "arm6.xml"))


def _reference(reference) -> "pin.ReferenceFrame":
    if isinstance(reference, pin.ReferenceFrame):
        return reference
    try:
        return REFERENCE_FRAMES[str(reference).lower()]
    except KeyError:
        raise ValueError(
            f"reference: expected one of {sorted(REFERENCE_FRAMES)}, got {reference!r}"
        ) from None


class Kinematics:
    """Forward kinematics and Jacobians of an arm model (MJCF or URDF).

    Parameters
    ----------
    path:
        MJCF (``.xml``) or URDF (``.urdf``) file; the shipped ``arm6.xml`` when omitted.
    model:
        An already built ``pin.Model`` (shared between several ``Kinematics``; each gets its own Data).
    tip_frame, sensor_frame, flange_frame:
        Frame names tracked by :meth:`update`.
    """

    def __init__(
        self,
        path: str | Path | None = None,
        *,
        model: "pin.Model | None" = None,
        tip_frame: str = "tip",
        sensor_frame: str = "ft_site",
        flange_frame: str = "flange",
    ):
        if model is None:
            path = Path(path) if path is not None else default_model_path()
            if not path.is_file():
                raise ValueError(f"kinematics model: file not found: {path}")
            suffix = path.suffix.lower()
            if suffix == ".urdf":
                model = pin.buildModelFromUrdf(str(path))
            elif suffix in (".xml", ".mjcf"):
                model = pin.buildModelFromMJCF(str(path))
            else:
                raise ValueError(f"kinematics model: expected an MJCF (.xml) or URDF (.urdf) file, got {path}")
        self.model = model
        self.data = model.createData()
        self.nq = int(model.nq)
        self.nv = int(model.nv)
        if self.nq != self.nv:
            raise ValueError(f"kinematics model: only nq == nv models are supported, got nq={self.nq}, nv={self.nv}")
        self.q_min = np.array(model.lowerPositionLimit, dtype=float)
        self.q_max = np.array(model.upperPositionLimit, dtype=float)
        self.dq_max = np.array(model.velocityLimit, dtype=float)  # inf where the model gives none
        self.frame_names = [f.name for f in model.frames]

        self.tip_frame = tip_frame
        self.sensor_frame = sensor_frame
        self.flange_frame = flange_frame
        self._fid_tip = self.frame_id(tip_frame)
        self._fid_sensor = self.frame_id(sensor_frame)
        self._fid_flange = self.frame_id(flange_frame)
        self._lwa = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        # Views into data.oMf: Pinocchio rewrites these in place, so the accessors cost nothing.
        self.p_tip = self.data.oMf[self._fid_tip].translation
        self.R_tip = self.data.oMf[self._fid_tip].rotation
        self.p_sensor = self.data.oMf[self._fid_sensor].translation
        self.R_sensor = self.data.oMf[self._fid_sensor].rotation
        self.J_tip = np.zeros((6, self.nv))
        self.q = np.zeros(self.nq)  # configuration of the last update()
        self._updated = False
        self.update(pin.neutral(model))
        self._updated = False

    # --- validation -----------------------------------------------------------------------------------
    def frame_id(self, name: str) -> int:
        """Index of a frame, or ``ValueError`` naming the frames that exist."""
        if not isinstance(name, str) or not self.model.existFrame(name):
            raise ValueError(f"unknown frame {name!r}; the model has {self.frame_names}")
        return int(self.model.getFrameId(name))

    def check_q(self, q, name: str = "q") -> np.ndarray:
        a = np.asarray(q, dtype=float)
        if a.shape != (self.nq,):
            raise ValueError(f"{name}: expected shape ({self.nq},), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name}: expected finite joint values, got {a.tolist()}")
        return a

    def within_limits(self, q, tol: float = 0.0) -> bool:
        q = self.check_q(q)
        return bool(np.all(q >= self.q_min - tol) and np.all(q <= self.q_max + tol))

    # --- one-off queries (validated, allocate) --------------------------------------------------------
    def frame_pose(self, q, frame_name: str) -> tuple[np.ndarray, np.ndarray]:
        """``(p, R)`` of a frame in the base frame at configuration ``q`` (copies)."""
        fid = self.frame_id(frame_name)
        q = self.check_q(q)
        pin.forwardKinematics(self.model, self.data, q)
        M = pin.updateFramePlacement(self.model, self.data, fid)
        self._updated = False  # the cached tracked frames are no longer those of self.q
        return np.array(M.translation), np.array(M.rotation)

    def tip_pose(self, q) -> tuple[np.ndarray, np.ndarray]:
        return self.frame_pose(q, self.tip_frame)

    def jacobian(self, q, frame: str | None = None, reference="local_world_aligned") -> np.ndarray:
        """6×n geometric Jacobian ``[v; ω]`` of ``frame`` (tip by default) in the named reference frame."""
        fid = self.frame_id(self.tip_frame if frame is None else frame)
        ref = _reference(reference)
        q = self.check_q(q)
        J = pin.computeFrameJacobian(self.model, self.data, q, fid, ref)
        self._updated = False
        return np.array(J)

    # --- hot path ----------------------------------------------------------------------------------------
    def update(self, q: np.ndarray) -> None:
        """FK + Jacobians at ``q`` once; refreshes ``p_tip, R_tip, p_sensor, R_sensor, J_tip`` in place.

        Validated (``ValueError``); the controller's tick uses the unchecked :meth:`update_poses` and
        :meth:`update_tip_jacobian` after validating its inputs once.
        """
        q = self.check_q(q)
        m, d = self.model, self.data
        pin.computeJointJacobians(m, d, q)  # includes forwardKinematics
        pin.updateFramePlacement(m, d, self._fid_tip)
        pin.updateFramePlacement(m, d, self._fid_sensor)
        self.J_tip = pin.getFrameJacobian(m, d, self._fid_tip, self._lwa)  # a fresh array: rebind, no copy
        self.q[:] = q
        self._updated = True

    def update_poses(self, q: np.ndarray) -> None:
        """FK only (no Jacobian) at ``q``: refreshes ``p_tip, R_tip, p_sensor, R_sensor``; ``J_tip`` is stale.
        Unchecked, like :meth:`update`."""
        # one call placing every frame is cheaper from Python than FK plus two frame updates
        pin.framesForwardKinematics(self.model, self.data, q)
        self._updated = False

    def update_tip_jacobian(self, q: np.ndarray) -> np.ndarray:
        """FK + tip Jacobian (LOCAL_WORLD_ALIGNED) in one Pinocchio call; refreshes ``p_tip, R_tip`` and
        rebinds ``J_tip`` (returned). ``p_sensor, R_sensor`` are stale afterwards. Unchecked."""
        J = pin.computeFrameJacobian(self.model, self.data, q, self._fid_tip, self._lwa)
        self.J_tip = J
        self._updated = False  # sensor pose and joint Jacobians are not those of q
        return J

    def frame_jacobian_cached(self, frame: str, reference="local_world_aligned") -> np.ndarray:
        """Jacobian of any frame from the joint Jacobians of the last :meth:`update` (no new FK)."""
        if not self._updated:
            raise ValueError("frame_jacobian_cached: call update(q) first")
        fid = self.frame_id(frame)
        pin.updateFramePlacement(self.model, self.data, fid)
        return np.array(pin.getFrameJacobian(self.model, self.data, fid, _reference(reference)))


def rotation_distance(R1: np.ndarray, R2: np.ndarray) -> float:
    """Angle [rad] of ``R1ᵀ R2`` (helper for tests and diagnostics)."""
    c = 0.5 * (float(np.trace(R1.T @ R2)) - 1.0)
    return math.acos(max(-1.0, min(1.0, c)))
