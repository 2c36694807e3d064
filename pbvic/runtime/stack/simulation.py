"""What the runners need from a scenario's simulated cell beyond its world (sim_backend.scenario builds that):
the camera model the estimator is handed, the task's duration, the checks of what the schema cannot know, and
the ground truth a run is scored against. Imports ``sim_backend`` only inside the functions that need it.
"""

from __future__ import annotations

import math

import numpy as np

from pbvic.config import ConfigError, Scenario
from pbvic.objects import LANDMARK_DIAMETER_M, PAPER_LANDMARKS_O
from pbvic.shapes import R_OBJ_TIP, SHIPPED_TOOL, object_shape
from pbvic.vision.camera import CameraModel

__all__ = ["estimator_camera", "estimator_cameras", "task_duration", "check_scenario", "view_warnings", "true_normals",
           "estimate_error",
           "MIN_DOT_WIDTH_PX"]

#: smallest apparent width of a landmark dot that the detector can measure [px]
MIN_DOT_WIDTH_PX = 3.0


def estimator_camera(world, scn: Scenario, i: int = 0) -> CameraModel:
    """The camera model the estimator is handed for camera ``i`` of the scenario (0: its one camera): the
    camera's ``calibrated`` section if it has one, else the world's true camera ``i`` with that camera's own
    calibration errors (the world renders with the true one)."""
    c = scn.camera_list()[i]
    if c.calibrated is not None:
        return c.calibrated.camera_model()
    true_cam = world.true_camera(i)
    cal = c.calibration_error
    exact = CameraModel(true_cam.fx, true_cam.fy, true_cam.cx, true_cam.cy, true_cam.width, true_cam.height,
                        np.array(true_cam.base_T_cam))
    return exact.perturbed(np.array(cal.translation_mm) * 1e-3, np.radians(cal.rotation_deg), cal.focal_pct)


def estimator_cameras(world, scn: Scenario) -> list[CameraModel]:
    """The estimator's camera models, one per camera of the scenario (:func:`estimator_camera`)."""
    return [estimator_camera(world, scn, i) for i in range(len(scn.camera_list()))]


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


def check_scenario(scn: Scenario, source: str = "<scenario>") -> list[str]:
    """What the schema cannot know, checked in the simulated cell before anything runs: the arm reaches the
    task's start and contact poses over the run (the object may move), the camera sees every landmark
    of the plate from its front, large enough to measure, and the arm at the start pose covers at most one.
    Raises :class:`ConfigError` naming the keys; returns the warnings (:func:`view_warnings`, on the same
    world)."""
    from sim_backend.scenario import build_world, landmarks_hidden

    keys = "object.position_m / object.rpy_deg"
    try:
        world, q_start = build_world(scn, render=False)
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
    T0 = world.object_T(0.0)
    n_cams = len(scn.camera_list())
    views = [_view_problem(world.true_camera(i), T0, keys) for i in range(n_cams)]
    if all(v is not None for v in views):  # one camera that sees the pattern is enough to start and track
        if n_cams == 1:
            problems.append(views[0])
        else:
            problems.extend(f"cameras.{i}: {v}" for i, v in enumerate(views))
    if not problems:
        seeing = [i for i, v in enumerate(views) if v is None]
        hidden = [np.flatnonzero(landmarks_hidden(world, q_start, camera=i)) for i in seeing]
        if all(h.size > 1 for h in hidden):  # the arm does not move before the estimator has started: it never would
            if n_cams == 1:
                problems.append(f"{keys}: at the task's start pose the arm hides landmarks {hidden[0].tolist()} from "
                                f"the camera in every wrist configuration (the estimator's first frame needs 7 of "
                                f"8); turn or move the object, or raise task.start_height_m")
            else:
                which = ", ".join(f"{h.tolist()} from camera {i}" for i, h in zip(seeing, hidden))
                problems.append(f"{keys}: at the task's start pose the arm hides landmarks {which} in every wrist "
                                f"configuration (the estimator's first frame needs 7 of 8 in one camera); turn or "
                                f"move the object, or raise task.start_height_m")
    if problems:
        raise ConfigError("\n".join(f"{source}: {p}" for p in problems))
    return view_warnings(scn, world)


def view_warnings(scn: Scenario, world=None, step_s: float = 0.25) -> list[str]:
    """Where a moving object leaves the cameras' view during the run (``check_scenario`` judges the start): the
    first time no camera sees its whole pattern (sampled every ``step_s``), why, and when one sees it again.
    Not an error: from then on the estimate rests on the force and the joints (or coasts), which a scenario may
    mean to show. Empty for a static object or one that stays in view. ``world``: the scenario's, if built."""
    if scn.object.motion.kind == "static":
        return []
    if world is None:
        from sim_backend.scenario import build_world

        world, _ = build_world(scn, render=False)
    _, t_end = task_duration(scn)
    t_end = scn.duration_s if scn.duration_s is not None else t_end
    keys = "object.motion"
    cams = [world.true_camera(i) for i in range(len(scn.camera_list()))]
    out, lost = [], None
    for t in np.arange(0.0, t_end + 1e-9, step_s):
        T = world.object_T(float(t))
        why = [_view_problem(c, T, keys, later=True) for c in cams]
        if lost is None and all(w is not None for w in why):
            lost = (float(t), why[0] if len(cams) == 1 else "; ".join(f"camera {i}: {w}" for i, w in enumerate(why)))
        elif lost is not None and not all(w is not None for w in why):
            out.append(f"{keys}: the object leaves the cameras' view at t ≈ {lost[0]:.2f} s ({lost[1]}) until "
                       f"t ≈ {t:.2f} s: the estimate rests on the force and the joints meanwhile")
            lost = None
    if lost is not None:
        out.append(f"{keys}: the object leaves the cameras' view at t ≈ {lost[0]:.2f} s ({lost[1]}) and does not "
                   f"come back before the run ends ({t_end:.1f} s): the estimate rests on the force and the joints")
    return out


def _view_problem(cam, T0, keys: str, later: bool = False) -> str | None:
    """Why the true camera ``cam`` cannot measure the plate at its start pose ``T0`` (None: it can): the plate
    faces away, a landmark lies outside the image, or the dots appear too small. ``later``: the plate's pose
    later in the run (the cause alone, without the start's advice)."""
    R_o, o = T0[:3, :3], T0[:3, 3]
    to_cam = cam.p_base_cam - o
    cos_view = float(R_o[:, 2] @ to_cam) / float(np.linalg.norm(to_cam))
    if cos_view <= 0.0:
        return (f"{'' if later else 'object.rpy_deg: '}the landmark plate faces away from the camera (seen "
                f"{math.degrees(math.acos(max(-1.0, cos_view))):.0f}° from its normal)"
                + ("" if later else "; turn it toward the camera"))
    lm = o + PAPER_LANDMARKS_O @ R_o.T
    uv = cam.project_true(lm)
    depth = cam.to_camera(lm)[:, 2]
    margin = LANDMARK_DIAMETER_M * cam.fx / float(depth.min()) if np.all(depth > 0) else 0.0
    inside = np.all(np.isfinite(uv)) and np.all((uv >= margin)
                                                & (uv <= [cam.width - 1 - margin, cam.height - 1 - margin]))
    width = LANDMARK_DIAMETER_M * cam.fx * cos_view / float(depth.max()) if np.all(depth > 0) else 0.0
    if not inside:
        if later:
            return "not every landmark lies inside the camera image"
        return (f"{keys}: not every landmark lies inside the camera image at the start; move the object "
                "into the camera's view")
    if width < MIN_DOT_WIDTH_PX:
        return (f"{'' if later else 'object.rpy_deg: '}the plate is seen too obliquely "
                f"({math.degrees(math.acos(cos_view)):.0f}° from its normal): the landmark dots appear {width:.1f} "
                f"px wide, the detector needs {MIN_DOT_WIDTH_PX:g}" + ("" if later else "; turn it toward the camera"))
    return None


# --- ground truth of a run ------------------------------------------------------------------------------
def true_normals(world, surface, t: np.ndarray, p_tip: np.ndarray) -> np.ndarray:
    """True outward normal at the surface point under the tip, per row; ``t`` simulated times [s], ``p_tip``
    the tip positions then."""
    from pbvic.estimation.surfaces import Plane, Sphere

    if world.rotates:  # the object's frame at each row's time
        rows = []
        for ti, p in zip(t.tolist(), p_tip):
            T = world.object_T(ti)
            R, o = T[:3, :3], T[:3, 3]
            rows.append(R @ surface.normal(surface.project(R.T @ (p - o))))
        return np.array(rows) if rows else np.zeros((0, 3))
    R = world.object_T(0.0)[:3, :3]  # a fixed orientation: one rotation for every row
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


def velocity_error(world, est, t: float) -> tuple[float, float]:
    """The estimate's velocity against ground truth at simulated time ``t``: ``(‖v − v_true‖ [m/s],
    ‖ω − ω_true‖ [rad/s])`` (``v`` of the object's origin, base frame; an estimate without one counts as 0)."""
    v_t, w_t = world.object_twist(t)
    v = np.asarray(getattr(est, "v", (0.0, 0.0, 0.0)), dtype=float)
    w = np.asarray(getattr(est, "w", (0.0, 0.0, 0.0)), dtype=float)
    return float(np.linalg.norm(v - v_t)), float(np.linalg.norm(w - w_t))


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
