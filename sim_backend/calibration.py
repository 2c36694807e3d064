"""The simulated cell for ``pbvic calibrate``: a board rendered by the world's camera, the arm carrying it,
the F/T sensor at rest in several orientations.

* :func:`board_target` — a :class:`~sim_backend.world.CalibrationTarget` printing a board, free in the
  world or on the tool (beyond the tip, ``TOOL_T_BOARD_CENTRE``);
* :func:`intrinsics_board_poses`, :func:`render_board_views` — views of a free board that cover the image
  and tilt about both image axes, for the intrinsics;
* :class:`SimCalibrationCell` — the :class:`pbvic.calibration.cell.CalibrationCell` of a world: set-points
  streamed at 1 kHz through :class:`~sim_backend.devices.SimArm` to the servo, the arm left to come to rest,
  :class:`~sim_backend.devices.SimForceTorque` samples, :meth:`SimCamera.render_now` images; with generated
  pose sets for the extrinsics (the board facing the camera, turned about its three axes) and the F/T (the
  stick pointing down, tilted and horizontal, turned about itself).

``python -m sim_backend.calibration views OUT --board SPEC [--scenario FILE]`` writes a rendered image set
for ``pbvic calibrate intrinsics``.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from pbvic.calibration import CalibrationError
from pbvic.types import JointCommand, Status
from pbvic.spatial import rpy_to_rot
from sim_backend.devices import make_devices
from sim_backend.world import CalibrationTarget, SimWorld

__all__ = ["board_target", "intrinsics_board_poses", "render_board_views", "SimCalibrationCell",
           "TOOL_T_BOARD_CENTRE", "main"]

#: where the tool-mounted board's centre sits in the tool (F/T sensor) frame: on the stick's axis 4 cm beyond
#: the tip sphere, its printed face looking along the stick tilted by 45° towards +y of the tool, so that the
#: arm holds it up to the camera in front of itself without bending the wrist to its limit
_S = math.sqrt(0.5)
TOOL_T_BOARD_CENTRE = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, -_S, -_S, 0.0], [0.0, _S, -_S, 0.20],
                                [0.0, 0.0, 0.0, 1.0]])


def _rpy(R) -> tuple:
    return tuple(float(a) for a in Rotation.from_matrix(R).as_euler("xyz"))


def _T(R, p) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = p
    return T


def _board_T_target(offset: float) -> np.ndarray:
    """The printed image's frame in the board frame (the board's origin lies ``offset`` into the image)."""
    return _T(np.eye(3), [-offset, -offset, 0.0])


def board_target(board, mount: str = "world", px_per_square: int = 40) -> CalibrationTarget:
    """The target printing ``board`` (a pbvic.calibration.board.Board); ``mount = "tool"`` places its centre
    at :data:`TOOL_T_BOARD_CENTRE`, ``"world"`` starts it at the world origin (move it with
    :meth:`SimWorld.set_target_pose` or :func:`place_board`)."""
    img, pixel, offset = board.image(px_per_square)
    if mount == "tool":
        w, h = board.size_m
        T = TOOL_T_BOARD_CENTRE @ _T(np.eye(3), [-0.5 * w, -0.5 * h, 0.0]) @ _board_T_target(offset)
        return CalibrationTarget(img, pixel, "tool", tuple(T[:3, 3]), _rpy(T[:3, :3]))
    return CalibrationTarget(img, pixel, "world")


def place_board(world: SimWorld, board, base_T_board: np.ndarray) -> None:
    """Put the free target's board frame at ``base_T_board``."""
    T = base_T_board @ _board_T_target(board.margin_m)
    world.set_target_pose(T[:3, 3], _rpy(T[:3, :3]))


def board_T(world: SimWorld, board) -> np.ndarray:
    """Ground truth: the board frame in the base."""
    return world.target_T() @ np.linalg.inv(_board_T_target(board.margin_m))


def intrinsics_board_poses(camera, board) -> list[np.ndarray]:
    """``cam_T_board`` (OpenCV camera frame) of 13 views that cover the image and tilt the board by 25–40°
    about both image axes, for a board that fills roughly half the image width at 0.45–0.75 m from a
    640×480, 45° camera (distances scale with the board and the focal length)."""
    f, cx, cy = camera.fx, camera.cx, camera.cy
    W, H = camera.width, camera.height
    bw, bh = board.size_m
    # distance at which the board's width spans half the image
    z0 = 2.0 * bw * f / W
    views = [(0.5, 0.5, 1.0, 0, 0, 0)]
    views += [(u, v, 0.85, 25 * sx, 25 * sy, 0) for u, v, sx, sy in
              ((0.30, 0.29, 1, -1), (0.70, 0.29, 1, 1), (0.30, 0.71, -1, -1), (0.70, 0.71, -1, 1))]
    views += [(0.31, 0.5, 1.0, 0, -40, 0), (0.69, 0.5, 1.0, 0, 40, 0), (0.5, 0.29, 1.0, 40, 0, 0),
              (0.5, 0.71, 1.0, -40, 0, 0)]
    views += [(0.5, 0.5, 1.35, 15, 15, 30), (0.5, 0.5, 1.35, -15, -15, -30), (0.39, 0.42, 0.92, 10, -20, 90),
              (0.61, 0.58, 0.92, -20, 10, -90)]
    out = []
    for u, v, zs, rx, ry, rz in views:
        z = z0 * zs
        centre = np.array([(u * W - 0.5 - cx) * z / f, (v * H - 0.5 - cy) * z / f, z])
        R = rpy_to_rot(np.radians([rx, ry, rz]))
        out.append(_T(R, centre - R @ np.array([0.5 * bw, 0.5 * bh, 0.0])))
    return out


def render_board_views(world: SimWorld, board, cam_T_boards) -> list[np.ndarray]:
    """Grey images of the free board at each ``cam_T_board`` (seen by the world's camera)."""
    _, _, _, cam = make_devices(world)
    base_T_cam = np.array(world.true_camera().base_T_cam)
    try:
        images = []
        for T in cam_T_boards:
            place_board(world, board, base_T_cam @ T)
            images.append(np.array(cam.render_now()))
        return images
    finally:
        cam.close()


class SimCalibrationCell:
    """The simulated cell (see the module docstring). ``max_joint_speed`` [rad/s] paces the moves; a pose is
    reached when every joint has rested (|q̇| < 1e-4 rad/s) for ``settle_s``."""

    def __init__(self, world: SimWorld, board=None, max_joint_speed: float = 0.8, settle_s: float = 0.2):
        self.world = world
        self.board = board
        self.max_joint_speed = float(max_joint_speed)
        self.settle_s = float(settle_s)
        _, self.arm, self.ft, self.cam = make_devices(world)
        for dev in (self.arm, self.ft):
            dev.configure()
            dev.activate()
        self.cam.configure()  # not activated: no scheduled exposures while the arm moves; images on demand

    @classmethod
    def from_scenario_file(cls, path, board=None) -> "SimCalibrationCell":
        """The cell of a scenario's world, carrying ``board`` on the tool if given."""
        from pbvic.config import load_scenario
        from sim_backend.scenario import world_config

        cfg = world_config(load_scenario(path), render=True)
        if board is not None:
            cfg = replace(cfg, target=board_target(board, "tool"))
        return cls(SimWorld(cfg), board)

    # --- CalibrationCell ------------------------------------------------------------------------------------
    def joint_positions(self) -> np.ndarray:
        return np.array(self.arm.read().q)

    def move_to(self, q) -> None:
        q = np.asarray(q, dtype=float)
        w = self.world
        if q.shape != (6,) or not np.all(np.isfinite(q)):
            raise ValueError(f"move_to: expected 6 finite joint positions, got {q!r}")
        if np.any(q < w.q_lower) or np.any(q > w.q_upper):
            raise CalibrationError(f"pose {np.round(np.degrees(q), 2).tolist()}°: outside the joint limits")
        q0 = self.joint_positions()
        n = max(1, int(math.ceil(np.max(np.abs(q - q0)) / self.max_joint_speed / w.m.opt.timestep)))
        for k in range(1, n + 1):
            s = 0.5 - 0.5 * math.cos(math.pi * k / n)  # smooth start and stop
            self.arm.write(JointCommand(w.time_ns, q0 + s * (q - q0)))
            w.step()
        rest_steps = int(round(self.settle_s / w.m.opt.timestep))
        still = 0
        for _ in range(int(round(10.0 / w.m.opt.timestep))):
            self.arm.write(JointCommand(w.time_ns, q))
            w.step()
            still = still + 1 if np.max(np.abs(w.dq())) < 1e-4 else 0
            if still >= rest_steps:
                return
        raise CalibrationError(f"the simulated arm did not come to rest at {np.round(np.degrees(q), 2).tolist()}° "
                               "within 10 s")

    def wrench_samples(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        f, t = np.empty((n, 3)), np.empty((n, 3))
        q = self.joint_positions()
        for i in range(n):
            self.arm.write(JointCommand(self.world.time_ns, q))
            self.world.step()
            s = self.ft.read()
            if s.status is Status.OK:
                f[i], t[i] = s.force, s.torque
            else:  # saturated or lost: not a reading of the tool at rest
                f[i] = t[i] = np.nan
        return f, t

    def image(self) -> np.ndarray:
        return np.array(self.cam.render_now())

    def close(self) -> None:
        for dev in (self.arm, self.ft, self.cam):
            dev.close()

    # --- pose sets ------------------------------------------------------------------------------------------
    def default_poses(self, purpose: str) -> list[np.ndarray]:
        if purpose == "extrinsics":
            if self.board is None:
                raise ValueError("default_poses('extrinsics'): the cell carries no board")
            return self._extrinsics_poses()
        if purpose == "ft":
            return self._ft_poses()
        raise ValueError(f"default_poses: expected 'extrinsics' or 'ft', got {purpose!r}")

    def _ik(self, p, R, seeds) -> np.ndarray | None:
        """Joint positions putting the tip at ``(p, R)``, or None. The rotation residual is the log map of
        the error (SimWorld.ik's skew part is also zero half a turn away)."""
        from scipy.optimize import least_squares

        w = self.world
        lo, hi = w.q_lower + 1e-6, w.q_upper - 1e-6

        def res(q):
            pq, Rq = w.tip_pose(q)
            return np.concatenate([pq - p, 0.3 * Rotation.from_matrix(R.T @ Rq).as_rotvec()])

        for seed in seeds:
            sol = least_squares(res, np.clip(seed, lo, hi), bounds=(lo, hi), xtol=1e-12, ftol=1e-12, gtol=1e-12,
                                max_nfev=500)
            if np.linalg.norm(res(sol.x)) < 1e-7:
                return sol.x
        return None

    def _ik_chain(self, tip_poses) -> list[np.ndarray]:
        """IK of each pose, seeded by the previous solution and a few wrist configurations."""
        w = self.world
        out, last = [], w.home_q
        flips = [np.zeros(6), np.array([0, 0, 0, math.pi, 0, 0]), np.array([0, 0, 0, -math.pi, 0, 0])]
        for p, R in tip_poses:
            seeds = [last] + [w.home_q + f for f in flips] + [w.home_q * [1, 1, 1, 1, -1, 1] + f for f in flips]
            q = self._ik(p, R, seeds)
            if q is not None:
                out.append(q)
                last = q
        return out

    def _extrinsics_poses(self) -> list[np.ndarray]:
        """The board's centre 0.75 m along the camera's optical axis, facing it, moved by up to 10 cm and
        turned by up to 25° about its x and y axes and 45° about its normal; poses the arm cannot reach or
        whose board the camera would not see whole are dropped (planned with the simulated camera: a real
        cell's pose set comes from a file)."""
        w = self.world
        cam = w.true_camera()
        base_T_cam = np.array(cam.base_T_cam)
        axis = base_T_cam[:3, 2]
        c0 = base_T_cam[:3, 3] + 0.75 * axis
        # facing the camera: board z along the optical axis, board x along the image's x
        R0 = base_T_cam[:3, :3]
        tool_T_tip = _T(np.eye(3), w.m.site_pos[w.tip_site])  # the tip site is not rotated in the tool body
        tip_T_centre = np.linalg.inv(tool_T_tip) @ TOOL_T_BOARD_CENTRE
        bw, bh = self.board.size_m
        offsets = [(0, 0, 0, 0, 0, 0), (0.06, 0, 0, 0, 25, 0), (-0.06, 0, 0, 0, -25, 0), (0, 0.05, 0, -25, 0, 0),
                   (0, -0.05, 0, 25, 0, 0), (0.05, 0.04, 0.05, 18, -18, 30), (-0.05, -0.04, 0.05, -18, 18, -30),
                   (0.05, -0.04, -0.08, 20, 20, -20), (-0.05, 0.04, -0.08, -20, -20, 20), (0, 0, 0.1, 0, 0, 45),
                   (0.03, 0.03, -0.05, 12, 25, 10), (-0.03, -0.03, 0.05, -25, -12, -10)]
        poses = []
        for dx, dy, dz, rx, ry, rz in offsets:
            R = R0 @ rpy_to_rot(np.radians([rx, ry, rz]))
            centre = c0 + R0 @ np.array([dx, dy, dz])
            T_tip = _T(R, centre) @ np.linalg.inv(tip_T_centre)
            half = np.array([0.5 * bw + self.board.margin_m, 0.5 * bh + self.board.margin_m, 0.0])
            corners = centre + (np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]]) * half) @ R.T
            uv = cam.project_true(corners)
            if not (np.all(np.isfinite(uv)) and np.all(uv >= 10) and np.all(uv <= [cam.width - 11, cam.height - 11])):
                continue
            poses.append((T_tip[:3, 3], T_tip[:3, :3]))
        return self._ik_chain(poses)

    def _ft_poses(self) -> list[np.ndarray]:
        """The tip 0.35 m above the object's start (0.2 m nearer the base), the stick pointing down, tilted by
        45° four ways, 60° once, horizontal three ways, turned about itself: gravity takes directions all over
        the sensor frame."""
        w = self.world
        p_obj = w.object_T(0.0)[:3, 3]
        p_tip = p_obj + np.array([-0.2, 0.0, 0.35])
        down = np.diag([-1.0, 1.0, -1.0])  # stick along −z, tool x towards −x
        poses = []
        for tilt_axis, tilt, spin in (((0, 1, 0), 0, 0), ((0, 1, 0), 0, 90), ((0, 1, 0), 45, 0), ((0, 1, 0), -45, 60),
                                      ((1, 0, 0), 45, -60), ((1, 0, 0), -45, 120), ((0, 1, 0), 90, 0),
                                      ((1, 0, 0), 90, 90), ((1, 0, 0), -90, -90), ((1, 1, 0), 60, 180)):
            a = np.asarray(tilt_axis, dtype=float)
            R = Rotation.from_rotvec(math.radians(tilt) * a / np.linalg.norm(a)).as_matrix() @ down
            R = R @ rpy_to_rot([0.0, 0.0, math.radians(spin)])
            poses.append((p_tip, R))
        return self._ik_chain(poses)


# --- python -m sim_backend.calibration views ---------------------------------------------------------------
def main(argv=None) -> int:
    import cv2

    from pbvic.calibration.board import parse_board
    from pbvic.config import load_scenario
    from sim_backend.scenario import world_config
    from pbvic.config import default_scenario_path

    p = argparse.ArgumentParser(prog="python -m sim_backend.calibration",
                                description="Render calibration images in the simulated cell.")
    sub = p.add_subparsers(dest="command", required=True)
    v = sub.add_parser("views", help="images of a free board covering the camera's view, for the intrinsics")
    v.add_argument("out", help="folder for the PNG images (created)")
    v.add_argument("--board", required=True, help="board spec, e.g. checkerboard:10x7:30")
    v.add_argument("--scenario", default=None, help="scenario whose camera renders (default: the paper's)")
    args = p.parse_args(argv)
    board = parse_board(args.board)
    scn = load_scenario(args.scenario or default_scenario_path())
    world = SimWorld(replace(world_config(scn, render=True), target=board_target(board, "world")))
    images = render_board_views(world, board, intrinsics_board_poses(world.true_camera(), board))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for i, img in enumerate(images):
        cv2.imwrite(str(out / f"view_{i:02d}.png"), img)
    print(f"wrote {len(images)} images to {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
