"""The simulated cell of a scenario: the MuJoCo world built from the simulation part of the config, its
start pose, the camera model the estimator is handed, and the checks of what the schema cannot know.

Used by the lockstep runner and by the simulation-as-hardware process (sim_backend/hardware.py), so both
simulate exactly the same cell. This and the lockstep runner are the only modules of ``pbvic`` that import
``sim_backend`` (lazily, inside the functions).
"""

from __future__ import annotations

import math

import numpy as np

from pbvic.config import ConfigError, Scenario
from pbvic.objects import LANDMARK_DIAMETER_M, PAPER_LANDMARKS_O
from pbvic.runtime.builder import R_OBJ_TIP, SHIPPED_TOOL, object_shape
from pbvic.vision.camera import CameraModel

__all__ = ["world_config", "build_world", "start_pose", "landmarks_hidden", "estimator_camera", "task_duration",
           "check_scenario", "true_normals", "estimate_error", "MIN_DOT_WIDTH_PX"]

#: smallest apparent width of a landmark dot that the detector can measure [px]
MIN_DOT_WIDTH_PX = 3.0


def world_config(scn: Scenario, render: bool):
    """The ``sim_backend.WorldConfig`` of ``scn`` (``render``: rendered images, else feature-level camera)."""
    from sim_backend import CameraConfig, CameraPlacement, FTConfig, ServoConfig, WorldConfig

    o = scn.object
    m = o.motion
    faults = scn.faults
    occl = tuple((f.start_s, f.end_s, tuple(f.landmarks)) for f in faults if f.kind == "occlusion")
    cam_drop = tuple((f.start_s, f.end_s) for f in faults if f.kind == "camera_dropout")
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
        home_height_m=scn.task.start_height_m,
        camera=CameraPlacement(width=scn.camera.width, height=scn.camera.height),
        servo=ServoConfig(position_gain=2.0 * math.pi * s.position_loop_hz,
                          velocity_bandwidth=2.0 * math.pi * s.velocity_loop_hz,
                          command_delay_steps=s.delay_cycles, velocity_integral_time_s=s.velocity_integral_time_s),
        ft=FTConfig(noise_force_std=ft.noise_force_N, noise_torque_std=ft.noise_torque_Nm,
                    bias_force=tuple(ft.bias_force_N), bias_torque=tuple(ft.bias_torque_Nm),
                    force_range=ft.range_force_N, torque_range=ft.range_torque_Nm, dropouts=ft_drop,
                    packet_loss=ft_loss,
                    seed=scn.seed * 7 + 1),
        cam=CameraConfig(mode="rendered" if render else "features", period_s=scn.camera.period_ms * 1e-3,
                         pixel_noise_px=scn.camera.pixel_noise_px, occlusions=occl, dropouts=cam_drop,
                         seed=scn.seed * 7 + 2),
    )


def start_pose(world, scn: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """Tip pose at the task's start: ``start_height_m`` above the pressed surface point, stick along −z_o."""
    T0 = world.object_T(0.0)
    R_o = T0[:3, :3]
    contact_o = object_shape(scn.object.kind, scn.object.radius_m).contact_o
    p = T0[:3, 3] + R_o @ (contact_o + np.array([0.0, 0.0, SHIPPED_TOOL.tip_radius_m + scn.task.start_height_m]))
    return p, R_o @ R_OBJ_TIP


def build_world(scn: Scenario, render: bool):
    """The world of ``scn`` with the arm at the task's start pose. Returns ``(world, q_home)``."""
    from sim_backend import SimWorld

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
    first = best = None
    best_hidden = math.inf
    for d4, d6 in _WRIST_TURNS:
        seed = np.array(world.home_q, dtype=float)
        seed[3] += d4
        seed[5] += d6
        q, residual = world.ik(p, R, seed)
        first = q if first is None else first  # the home seed's solution, reachable or not (as before)
        if residual > 1e-7:
            continue
        n_hidden = int(landmarks_hidden(world, q).sum())
        if n_hidden <= 1:
            return q
        if n_hidden < best_hidden:
            best, best_hidden = q, n_hidden
    return best if best is not None else first


def landmarks_hidden(world, q: np.ndarray, clearance: float = 0.5) -> np.ndarray:
    """(n,) bool: which landmarks the arm at ``q`` (object at its t = 0 pose) hides from the true camera, in
    part or within ``clearance`` dot diameters of the dot's edge (a dot touching the arm's silhouette merges
    with it in the image): rays to the dot's centre and to 8 points around it. Leaves the world reset to ``q``."""
    world.reset(q)
    R_o = world.object_T(0.0)[:3, :3]
    r = LANDMARK_DIAMETER_M * (0.5 + clearance)
    a = np.linspace(0.0, 2.0 * math.pi, 8, endpoint=False)
    ring = np.vstack([np.zeros(3), r * (np.cos(a)[:, None] * R_o[:, 0] + np.sin(a)[:, None] * R_o[:, 1])])
    centres = np.array(world.d.geom_xpos[world.landmark_geoms])
    points = (centres[:, None, :] + ring[None, :, :]).reshape(-1, 3)
    return world.occluded(world.d.cam_xpos[world.camera_id], points).reshape(len(centres), -1).any(axis=1)


def estimator_camera(world, scn: Scenario) -> CameraModel:
    """The camera model the estimator is handed: the scenario's ``[camera.calibrated]`` section if it has
    one, else the world's true camera with the scenario's calibration errors (the world renders with the
    true one)."""
    if scn.camera.calibrated is not None:
        return scn.camera.calibrated.camera_model()
    true_cam = world.true_camera()
    cal = scn.camera.calibration_error
    exact = CameraModel(true_cam.fx, true_cam.fy, true_cam.cx, true_cam.cy, true_cam.width, true_cam.height,
                        np.array(true_cam.base_T_cam))
    return exact.perturbed(np.array(cal.translation_mm) * 1e-3, np.radians(cal.rotation_deg), cal.focal_pct)


def task_duration(scn: Scenario) -> tuple[float, float]:
    """(nominal end of the hold, latest end of the run) in simulated seconds, from the planner's own
    profile: the hold begins when the press has settled, at most ``hold_wait_max_s`` after the approach's
    nominal end, so the run is given that much more; it ends earlier when the task is done."""
    t = scn.task
    L = t.start_height_m + t.depth_m
    v, a = t.cruise_speed_m_per_s, t.acceleration_m_per_s2
    t_motion = L / v + v / a if L >= v * v / a else 2.0 * math.sqrt(L / a)
    t_hold_end = t.settle_s + t_motion + t.hold_s
    t_end = t_hold_end + t.hold_wait_max_s + (t_motion + 0.5 if t.retract else 0.0) + 0.5
    return t_hold_end, t_end


def check_scenario(scn: Scenario, source: str = "<scenario>") -> None:
    """What the schema cannot know, checked in the simulated cell before anything runs: the arm reaches the
    task's start and contact poses over the run (the object may move), and the camera sees every landmark
    of the plate from its front, large enough to measure. Raises :class:`ConfigError` naming the keys."""
    from sim_backend import SimWorld

    keys = "object.position_m / object.rpy_deg"
    try:
        world = SimWorld(world_config(scn, render=False))
    except ValueError as exc:  # the home pose (the task's start) is out of reach
        raise ConfigError(f"{source}: {keys}: the arm cannot reach the task's start pose "
                          f"{scn.task.start_height_m:g} m above the object ({exc}); move the object") from None
    contact_o = object_shape(scn.object.kind, scn.object.radius_m).contact_o
    _, t_end = task_duration(scn)
    t_end = scn.duration_s if scn.duration_s is not None else t_end
    problems = []
    for t in np.linspace(0.0, t_end, 5):
        T = world.object_T(float(t))
        R_o, o = T[:3, :3], T[:3, 3]
        p_contact = o + R_o @ (contact_o + np.array([0.0, 0.0, SHIPPED_TOOL.tip_radius_m]))
        _, residual = world.ik(p_contact, R_o @ R_OBJ_TIP, world.home_q, tol=1e-10)
        if residual > 1e-6:
            problems.append(f"{keys}: the arm cannot reach the contact pose at t = {t:.1f} s (IK residual "
                            f"{residual * 1e3:.1f} mm); move the object or its motion")
            break
    cam = world.true_camera()
    T0 = world.object_T(0.0)
    R_o, o = T0[:3, :3], T0[:3, 3]
    to_cam = cam.p_base_cam - o
    cos_view = float(R_o[:, 2] @ to_cam) / float(np.linalg.norm(to_cam))
    if cos_view <= 0.0:
        problems.append(f"object.rpy_deg: the landmark plate faces away from the camera (seen "
                        f"{math.degrees(math.acos(max(-1.0, cos_view))):.0f}° from its normal); turn it toward the camera")
    else:
        lm = o + PAPER_LANDMARKS_O @ R_o.T
        uv = cam.project_true(lm)
        depth = cam.to_camera(lm)[:, 2]
        margin = LANDMARK_DIAMETER_M * cam.fx / float(depth.min()) if np.all(depth > 0) else 0.0
        inside = np.all(np.isfinite(uv)) and np.all((uv >= margin) & (uv <= [cam.width - 1 - margin, cam.height - 1 - margin]))
        width = LANDMARK_DIAMETER_M * cam.fx * cos_view / float(depth.max()) if np.all(depth > 0) else 0.0
        if not inside:
            problems.append(f"{keys}: not every landmark lies inside the camera image at the start; move the object "
                            "into the camera's view")
        elif width < MIN_DOT_WIDTH_PX:
            problems.append(f"object.rpy_deg: the plate is seen too obliquely ({math.degrees(math.acos(cos_view)):.0f}° "
                            f"from its normal): the landmark dots appear {width:.1f} px wide, the detector needs "
                            f"{MIN_DOT_WIDTH_PX:g}; turn it toward the camera")
    if problems:
        raise ConfigError("\n".join(f"{source}: {p}" for p in problems))


# --- ground truth of a run ------------------------------------------------------------------------------
def true_normals(world, surface, t: np.ndarray, p_tip: np.ndarray) -> np.ndarray:
    """True outward normal at the surface point under the tip, per row (objects translate, never rotate);
    ``t`` simulated times [s], ``p_tip`` the tip positions then."""
    from pbvic.estimation.surfaces import Plane, Sphere

    R = world.object_T(0.0)[:3, :3]
    o = np.array([world.object_position(float(ti)) for ti in t]) if t.size else np.zeros((0, 3))
    p_o = (p_tip - o) @ R  # rows of Rᵀ(p − o)
    if isinstance(surface, Plane):
        n_o = np.tile([0.0, 0.0, 1.0], (len(t), 1))
    elif isinstance(surface, Sphere):
        d = p_o - surface.center_o
        n_o = d / np.linalg.norm(d, axis=1, keepdims=True)
    else:
        n_o = np.array([surface.normal(surface.project(p)) for p in p_o])
    return n_o @ R.T


def estimate_error(world, surface, p_est, q_est, t: float, p_tip) -> tuple:
    """An estimate against ground truth at simulated time ``t`` with the tip at ``p_tip``: offset of the
    estimated surface along the true normal at the true surface point under the tip, and the angle between
    the normals there. Returns ``(t, p_est, q_est, o_true, q_true, offset [m], angle [rad])``."""
    from pbvic.spatial import quat_to_rot

    T = world.object_T(t)
    R, o = T[:3, :3], T[:3, 3]
    p_tip = np.asarray(p_tip, dtype=float)
    c_true = o + R @ surface.project(R.T @ (p_tip - o))
    n_t = R @ surface.normal(R.T @ (c_true - o))
    R_e = quat_to_rot(q_est)
    c_in_est = R_e.T @ (c_true - np.asarray(p_est))
    # the estimated surface lies −(its signed distance of c_true) along its own normal ≈ along the true one
    offset = -surface.signed_distance(c_in_est)
    n_e = R_e @ surface.normal(surface.project(c_in_est))
    ang = math.acos(max(-1.0, min(1.0, float(n_e @ n_t))))
    _, q_true, _ = world.object_pose(t)
    return (t, np.array(p_est, dtype=float), np.array(q_est, dtype=float), o.copy(), np.array(q_true), offset, ang)
