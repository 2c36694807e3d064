"""The simulated cell of a scenario: the MuJoCo world built from the simulation part of a scenario config,
the arm at the task's start pose, and what the arm there hides from the camera. Used by the lockstep runner,
the simulated cell's hardware process (sim_backend/hardware.py) and the calibration simulation, so all of
them simulate exactly the same cell."""

from __future__ import annotations

import math

import numpy as np

from pbvic.config import Scenario
from pbvic.objects import LANDMARK_DIAMETER_M
from pbvic.shapes import R_OBJ_TIP, SHIPPED_TOOL, object_shape
from sim_backend.servo import ServoConfig
from sim_backend.world import CameraConfig, CameraPlacement, FTConfig, SimWorld, WorldConfig

__all__ = ["world_config", "sim_camera_config", "start_pose", "build_world", "landmarks_hidden", "camera_placement"]


def world_config(scn: Scenario, render: bool):
    """The ``sim_backend.WorldConfig`` of ``scn`` (``render``: rendered images, else feature-level camera)."""
    o = scn.object
    m = o.motion
    faults = scn.faults
    cams = scn.camera_list()
    ft_drop = tuple((f.start_s, f.end_s) for f in faults if f.kind == "ft_dropout")
    ft_loss = tuple((f.start_s, f.end_s, f.probability) for f in faults if f.kind == "ft_packet_loss")
    ft, s = scn.ft, scn.servo
    return WorldConfig(
        object_kind=o.kind,
        position_m=tuple(o.position_m),
        rpy=tuple(math.radians(a) for a in o.rpy_deg),
        sphere_radius_m=o.radius_m,
        contact_stiffness=o.stiffness_N_per_m,
        contact_damping_nspm=o.damping_N_s_per_m,
        motion=m.kind,
        velocity_mps=tuple(m.velocity_m_per_s),
        amplitude_m=tuple(m.amplitude_m),
        frequency_hz=m.frequency_hz if m.kind == "sinusoid" else 0.0,
        motion_start_s=m.start_s,
        motion_end_s=m.end_s,
        angular_velocity_rps=tuple(math.radians(a) for a in m.angular_velocity_deg_per_s),
        rotation_amplitude_rad=tuple(math.radians(a) for a in m.rotation_amplitude_deg),
        rotation_center_m=tuple(m.rotation_center_m),
        home_height_m=scn.task.start_height_m,
        camera=camera_placement(cams[0]),
        extra_cameras=tuple(camera_placement(c) for c in cams[1:]),
        extra_cams=tuple(sim_camera_config(scn, i, render) for i in range(1, len(cams))),
        servo=ServoConfig(position_gain=2.0 * math.pi * s.position_loop_hz,
                          velocity_bandwidth=2.0 * math.pi * s.velocity_loop_hz,
                          command_delay_steps=s.delay_cycles, velocity_integral_time_s=s.velocity_integral_time_s),
        ft=FTConfig(noise_force_std=ft.noise_force_N, noise_torque_std=ft.noise_torque_Nm,
                    bias_force=tuple(ft.bias_force_N), bias_torque=tuple(ft.bias_torque_Nm),
                    force_range=ft.range_force_N, torque_range=ft.range_torque_Nm, dropouts=ft_drop,
                    packet_loss=ft_loss,
                    seed=scn.seed * 7 + 1),
        cam=sim_camera_config(scn, 0, render),
    )


def sim_camera_config(scn: Scenario, i: int, render: bool) -> CameraConfig:
    """The simulated camera ``i`` of ``scn`` (its period, phase, pixel noise, the faults that hit it, its
    noise seed; camera 0's seed is the single camera's)."""
    c = scn.camera_list()[i]
    faults = [f for f in scn.faults if f.hits_camera(i)]
    occl = tuple((f.start_s, f.end_s, tuple(f.landmarks)) for f in faults if f.kind == "occlusion")
    cam_drop = tuple((f.start_s, f.end_s) for f in faults if f.kind == "camera_dropout")
    return CameraConfig(mode="rendered" if render else "features", period_s=c.period_ms * 1e-3,
                        phase_s=c.phase_ms * 1e-3, pixel_noise_px=c.pixel_noise_px,
                        occlusions=occl, dropouts=cam_drop, seed=scn.seed * 7 + 2 + 1000 * i)


def camera_placement(c) -> CameraPlacement:
    """The world's placement of the scenario camera ``c`` (its pose in the base frame, its image)."""
    return CameraPlacement(target_m=None if c.target_m is None else tuple(c.target_m), distance_m=c.distance_m,
                           elevation=math.radians(c.elevation_deg), azimuth=math.radians(c.azimuth_deg),
                           fovy=math.radians(c.fovy_deg), width=c.width, height=c.height)


def start_pose(world, scn: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """Tip pose at the task's start: ``start_height_m`` above the pressed surface point, stick along −z_o."""
    T0 = world.object_T(0.0)
    R_o = T0[:3, :3]
    contact_o = object_shape(scn.object.kind, scn.object.radius_m).contact_o
    p = T0[:3, 3] + R_o @ (contact_o + np.array([0.0, 0.0, SHIPPED_TOOL.tip_radius_m + scn.task.start_height_m]))
    return p, R_o @ R_OBJ_TIP


def build_world(scn: Scenario, render: bool):
    """The world of ``scn`` with the arm at the task's start pose. Returns ``(world, q_home)``."""
    world = SimWorld(world_config(scn, render))
    p, R = start_pose(world, scn)
    q_home = _start_configuration(world, p, R)
    world.reset(q_home)
    return world, q_home


# the wrist's other IK branches (joints 4 and 6 turned by ±π), in the order they are tried
_WRIST_TURNS = ((0.0, 0.0), (math.pi, 0.0), (-math.pi, 0.0), (0.0, math.pi), (0.0, -math.pi), (math.pi, math.pi),
                (math.pi, -math.pi), (-math.pi, math.pi), (-math.pi, -math.pi))


def _start_configuration(world, p: np.ndarray, R: np.ndarray) -> np.ndarray:
    """The arm's joints at the task's start pose: the IK solution from the world's home seed, unless the arm
    there hides more landmarks from the camera than the estimator's first frame may miss (one: it starts
    from seven of eight); then the first other wrist branch that does not, else the one hiding fewest.
    The arm does not move before the estimator has started, so a start pose covering the pattern would never
    start (a plate turned about its normal turns the wrist with it); and which branch the solver falls into
    from one seed differs between library versions, the visibility does not."""
    first = best = good = None
    best_hidden = math.inf
    for d4, d6 in _WRIST_TURNS:
        seed = np.array(world.home_q, dtype=float)
        seed[3] += d4
        seed[5] += d6
        q, residual = world.ik(p, R, seed)
        first = q if first is None else first  # the home seed's solution, reachable or not (as before)
        if residual > 1e-7:
            continue
        # several cameras: the estimator starts from whichever camera sees 7 of 8 (the fewest hidden counts);
        # a branch every camera sees so is taken at once
        hidden = [int(landmarks_hidden(world, q, camera=i).sum()) for i in range(world.n_cameras)]
        n_hidden = min(hidden)
        if max(hidden) <= 1:
            return q
        if n_hidden <= 1 and good is None:
            good = q
        if n_hidden < best_hidden:
            best, best_hidden = q, n_hidden
    if good is not None:
        return good
    return best if best is not None else first


def landmarks_hidden(world, q: np.ndarray, clearance: float = 0.5, camera: int = 0) -> np.ndarray:
    """(n,) bool: which landmarks the arm at ``q`` (object at its t = 0 pose) hides from the true camera
    ``camera`` (its own position), in
    part or within ``clearance`` dot diameters of the dot's edge (a dot touching the arm's silhouette merges
    with it in the image): rays to the dot's centre and to 8 points around it. Leaves the world reset to ``q``."""
    world.reset(q)
    R_o = world.object_T(0.0)[:3, :3]
    r = LANDMARK_DIAMETER_M * (0.5 + clearance)
    a = np.linspace(0.0, 2.0 * math.pi, 8, endpoint=False)
    ring = np.vstack([np.zeros(3), r * (np.cos(a)[:, None] * R_o[:, 0] + np.sin(a)[:, None] * R_o[:, 1])])
    centres = np.array(world.d.geom_xpos[world.landmark_geoms])
    points = (centres[:, None, :] + ring[None, :, :]).reshape(-1, 3)
    return world.occluded(world.d.cam_xpos[world.camera_ids[camera]], points).reshape(len(centres), -1).any(axis=1)
