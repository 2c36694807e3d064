"""Lockstep simulation: the control task (1 ms) and the estimation task (camera period) driven by the
simulated clock of a MuJoCo world, in one process, deterministic for a seed, as fast as the machine allows.

This is a composition root: it is the one place in ``pbvic`` that imports ``sim_backend`` (lazily).
"""

from __future__ import annotations

import math
import time

import numpy as np

from pbvic.config import ConfigError, Scenario
from pbvic.control.controller import Controller, ControllerConfig
from pbvic.control.impedance import ImpedanceParams
from pbvic.control.planner import PlannerParams
from pbvic.control.wrench import WrenchParams
from pbvic.estimation.ekf import EKFConfig, ObjectPoseEKF
from pbvic.estimation.surfaces import Plane, Sphere
from pbvic.objects import LANDMARK_DIAMETER_M, PAPER_LANDMARKS_O, dome_center_o
from pbvic.report import RunLog
from pbvic.runtime.history import ControlHistory
from pbvic.runtime.tasks import ControlTask, EstimationTask
from pbvic.spatial import quat_to_rot, rpy_to_rot
from pbvic.vision.camera import CameraModel
from pbvic.vision.landmarks import DetectorParams, LandmarkDetector

__all__ = ["run_experiment", "build_experiment", "check_scenario", "PHASES"]

PHASES = ("init", "wait", "goto", "approach", "settle", "hold", "retract", "done")
#: radius of the tool's sphere [m] (pbvic/models/arm6.xml, geom tip_sphere); p_q is its centre
TIP_RADIUS_M = 0.01
#: stick orientation in the object frame: z along −z_o (MATH §6.3); x chosen so the shipped arm reaches it
#: from its home pose without turning the flange half a turn
R_OBJ_TIP = np.diag([-1.0, 1.0, -1.0])


def _surface(scn: Scenario):
    if scn.object.kind == "plane":
        return Plane(), np.zeros(3)
    r = scn.object.radius_m
    c = dome_center_o(r)
    return Sphere(c, r), c + np.array([0.0, 0.0, r])  # the dome's top: the surface point under the tool


def _world_config(scn: Scenario, render: bool):
    from sim_backend import CameraConfig, CameraPlacement, FTConfig, ServoConfig, WorldConfig

    o = scn.object
    m = o.motion
    faults = scn.faults
    occl = tuple((f.start_s, f.end_s, tuple(f.landmarks)) for f in faults if f.kind == "occlusion")
    cam_drop = tuple((f.start_s, f.end_s) for f in faults if f.kind == "camera_dropout")
    ft_drop = tuple((f.start_s, f.end_s) for f in faults if f.kind == "ft_dropout")
    ft = scn.ft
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
        home_height_m=scn.task.start_height_m,
        camera=CameraPlacement(width=scn.camera.width, height=scn.camera.height),
        servo=ServoConfig(**_servo_kwargs(scn)),
        ft=FTConfig(noise_force_std=ft.noise_force_N, noise_torque_std=ft.noise_torque_Nm,
                    bias_force=tuple(ft.bias_force_N), bias_torque=tuple(ft.bias_torque_Nm),
                    force_range=ft.range_force_N, torque_range=ft.range_torque_Nm, dropouts=ft_drop,
                    seed=scn.seed * 7 + 1),
        cam=CameraConfig(mode="rendered" if render else "features", period_s=scn.camera.period_ms * 1e-3,
                         pixel_noise_px=scn.camera.pixel_noise_px, occlusions=occl, dropouts=cam_drop,
                         seed=scn.seed * 7 + 2),
    )


def _servo_kwargs(scn: Scenario) -> dict:
    s = scn.servo
    return {"position_gain": 2.0 * math.pi * s.position_loop_hz, "velocity_bandwidth": 2.0 * math.pi * s.velocity_loop_hz,
            "command_delay_steps": s.delay_cycles, "velocity_integral_time_s": s.velocity_integral_time_s}


def _estimator_camera(true_cam, scn: Scenario) -> CameraModel:
    cal = scn.camera.calibration_error
    exact = CameraModel(true_cam.fx, true_cam.fy, true_cam.cx, true_cam.cy, true_cam.width, true_cam.height,
                        np.array(true_cam.base_T_cam))
    return exact.perturbed(np.array(cal.translation_mm) * 1e-3, np.radians(cal.rotation_deg), cal.focal_pct)


def _controller(scn: Scenario, world, contact_o: np.ndarray) -> Controller:
    imp = scn.impedance
    task = scn.task
    n = np.array([0.0, 0.0, 1.0])
    tool = world.m.body("tool")
    planner = PlannerParams(
        p_i_o=tuple(contact_o + (TIP_RADIUS_M + task.start_height_m) * n),
        p_f_o=tuple(contact_o + (TIP_RADIUS_M - task.depth_m) * n),
        v_c=task.cruise_speed_m_per_s,
        a_c=task.acceleration_m_per_s2,
        t_hold=task.hold_s,
        R_o_d=tuple(map(tuple, R_OBJ_TIP)),
        tau_filter=scn.estimator.planner_filter_tau_s,
        filter_order=scn.estimator.planner_filter_order,
        v_filter_max=scn.estimator.planner_filter_max_speed_m_per_s,
        settle_pp=task.hold_settle_force_pp_N,
        settle_window=task.hold_settle_window_s,
        t_wait_max=task.hold_wait_max_s,
    )
    wrench = WrenchParams(tool_mass=float(tool.mass[0]), tool_com_s=tuple(float(x) for x in tool.ipos),
                          cutoff_hz=scn.ft.filter_cutoff_hz)
    impedance = ImpedanceParams(M_p=imp.matrix("M_p"), D_p=imp.matrix("D_p"), K_p=imp.matrix("K_p"),
                                M_o=imp.matrix("M_o"), D_o=imp.matrix("D_o"), K_o=imp.matrix("K_o"))
    return Controller(ControllerConfig(impedance=impedance, planner=planner, wrench=wrench))


#: smallest apparent width of a landmark dot that the detector can measure [px]
MIN_DOT_WIDTH_PX = 3.0


def check_scenario(scn: Scenario, source: str = "<scenario>") -> None:
    """What the schema cannot know, checked in the simulated cell before anything runs: the arm reaches the
    task's start and contact poses over the run (the object may move), and the camera sees every landmark
    of the plate from its front, large enough to measure. Raises :class:`ConfigError` naming the keys."""
    from sim_backend import SimWorld

    keys = "object.position_m / object.rpy_deg"
    try:
        world = SimWorld(_world_config(scn, render=False))
    except ValueError as exc:  # the home pose (the task's start) is out of reach
        raise ConfigError(f"{source}: {keys}: the arm cannot reach the task's start pose "
                          f"{scn.task.start_height_m:g} m above the object ({exc}); move the object") from None
    _, contact_o = _surface(scn)
    _, t_end = _task_duration(scn)
    t_end = scn.duration_s if scn.duration_s is not None else t_end
    problems = []
    for t in np.linspace(0.0, t_end, 5):
        T = world.object_T(float(t))
        R_o, o = T[:3, :3], T[:3, 3]
        p_contact = o + R_o @ (contact_o + np.array([0.0, 0.0, TIP_RADIUS_M]))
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


def build_experiment(scn: Scenario, render: bool):
    """World, devices and tasks of one experiment, ready to run."""
    from sim_backend import SimWorld

    world = SimWorld(_world_config(scn, render))
    surface, contact_o = _surface(scn)
    # home: tip above the task's start point with the stick along −z_o
    R_o = world.object_T(0.0)[:3, :3]
    p_start = world.object_T(0.0)[:3, 3] + R_o @ (contact_o + np.array([0, 0, TIP_RADIUS_M + scn.task.start_height_m]))
    q_home, _ = world.ik(p_start, R_o @ R_OBJ_TIP, world.home_q)
    world.reset(q_home)
    clock, arm, ft, cam = world.make_devices()
    for dev in (arm, ft, cam):
        dev.configure()
        dev.activate()
    true_cam = world.true_camera()
    est_cam = _estimator_camera(true_cam, scn)
    est = scn.estimator
    ekf = ObjectPoseEKF(
        est_cam, surface, PAPER_LANDMARKS_O,
        EKFConfig(dt=scn.camera.period_ms * 1e-3, pixel_var=est.pixel_variance_px2, normal_var=est.normal_variance,
                  contact_var=est.contact_variance_m2, contact_model=est.contact_model, tip_radius=TIP_RADIUS_M,
                  gate_prob=est.gate_probability,
                  # the bias states are unobservable without contact rows: a vision-only filter goes without
                  camera_bias=est.camera_bias if set(est.measurements) & {"force", "joint"} else "none",
                  bias_pos_std=est.calibration_std_mm * 1e-3, bias_ang_std=math.radians(est.calibration_std_deg)),
    )
    # expected landmark size in the image, from the nominal distance: sizes the detector's area filter
    dist = float(np.linalg.norm(world.object_T(0.0)[:3, 3] - true_cam.p_base_cam))
    detector = LandmarkDetector(DetectorParams(n_landmarks=len(PAPER_LANDMARKS_O),
                                               dot_diameter_px=est_cam.fx * LANDMARK_DIAMETER_M / dist))
    history = ControlHistory(capacity=4 * scn.camera.period_ms + 64)
    controller = _controller(scn, world, contact_o)
    control = ControlTask(arm, ft, controller, history)
    prior_R = rpy_to_rot(np.radians(scn.object.rpy_deg))
    estimation = EstimationTask(ekf, history, est.measurements, detector, prior_R_base_obj=prior_R,
                                environment_stiffness=est.environment_stiffness_N_per_m)
    return world, (arm, ft, cam), control, estimation, surface, contact_o


def _task_duration(scn: Scenario) -> tuple[float, float]:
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


def run_experiment(scn: Scenario, name: str | None = None, render: bool | None = None, duration_s: float | None = None,
                   recorder=None, topic_prefix: str = "", progress: str | None = None) -> RunLog:
    """Run one experiment of ``scn`` and return its log (see :class:`pbvic.report.RunLog`)."""
    render = scn.camera.render if render is None else bool(render and scn.camera.render)
    world, (arm, ft, cam), control, estimation, surface, contact_o = build_experiment(scn, render)
    controller = control.controller
    t_hold_end_nominal, t_end = _task_duration(scn)
    fixed_duration = scn.duration_s is not None or duration_s is not None
    if scn.duration_s is not None:
        t_end = scn.duration_s
    if duration_s is not None:
        t_end = duration_s
    # without a fixed duration the run ends 0.5 s after the task (or, without retraction, the hold)
    end_phases = ("done",) if scn.task.retract else ("retract", "done")
    t_stop = math.inf
    n_ticks = int(round(t_end / world.m.opt.timestep))
    dt = world.m.opt.timestep

    t_log = np.zeros(n_ticks)
    phase_log = np.zeros(n_ticks, dtype=np.int8)
    f_s = np.zeros((n_ticks, 3))
    m_s = np.zeros((n_ticks, 3))
    f_true = np.zeros((n_ticks, 3))
    q_log = np.zeros((n_ticks, arm.n_joints))
    p_tip_log = np.zeros((n_ticks, 3))
    tip_xpos = world.d.site_xpos[world.tip_site]
    qpos = world.d.qpos[world.qpos_slice]  # a view (the arm's joints are contiguous): read every tick
    f_exp = _expected_force(scn)
    f_bound = 10.0 * max(1.0, f_exp)
    est_rows = []
    phase_code = {p: i for i, p in enumerate(PHASES)}
    wp = controller.wrench
    hold_start = hold_end = None
    tared = False
    t_settle = scn.task.settle_s
    bar = _progress(progress, n_ticks)
    wall0 = time.perf_counter()
    stable, reason = True, ""
    # per-tick logging into Python lists (an append is far cheaper than a numpy row assignment); the
    # arrays are filled from them once after the loop
    phase_rows, fs_rows, ms_rows, ptip_rows, q_rows = [], [], [], [], []
    log_phase, log_fs, log_ms, log_ptip, log_q = (phase_rows.append, fs_rows.append, ms_rows.append,
                                                  ptip_rows.append, q_rows.append)
    cam_read, est_step, tick, wstep = cam.read, estimation.step, control.tick, world.step
    true_force = world.true_contact_force
    st = controller.status
    for k in range(n_ticks):
        t = k * dt
        # camera: a new frame is processed at its exposure tick; the estimate reaches the planner next tick
        frame = cam_read()
        if frame.seq != estimation.last_frame_seq:
            est = est_step(frame)
            if est is not None and tared and not wp.tare_pending and t >= t_settle:
                # the planner starts once the F/T is tared and the filter has had time to converge
                control.estimate = est
            if est is not None:
                est_rows.append(_estimate_row(world, surface, est, t))
        tick()
        if not tared and t >= 0.1 and wp.accepted > 0:
            # tare in free space, before the approach (DESIGN: auto-tare on activation), over 0.3 s
            controller.tare(samples=300)
            tared = True
        wstep()
        phase = st.phase
        log_phase(phase_code.get(phase, 0))
        if phase == "hold":
            hold_start = t if hold_start is None else hold_start
            hold_end = t
        elif phase in end_phases and not fixed_duration and t_stop == math.inf:
            t_stop = t + 0.5
        log_fs(wp.f_s_comp.copy())  # the pipeline's lists are updated in place: copy
        log_ms(wp.m_s_comp.copy())
        fl = true_force(f_true[k]).tolist()
        log_ptip(tip_xpos.tolist())
        log_q(qpos.tolist())
        if not math.isfinite(fl[0] + fl[1] + fl[2]) or abs(fl[0]) + abs(fl[1]) + abs(fl[2]) > f_bound:
            stable, reason = False, f"contact force out of bounds at t = {t:.3f} s"
            n_ticks = k + 1
            break
        if bar is not None and k % 100 == 0:
            bar.update(100)
        if t >= t_stop:
            n_ticks = k + 1
            break
    n_done = len(fs_rows)
    t_log[:n_done] = np.arange(n_done) * dt  # the same products k·dt as in the loop
    if n_done:
        phase_log[:n_done] = phase_rows
        f_s[:n_done] = fs_rows
        m_s[:n_done] = ms_rows
        p_tip_log[:n_done] = ptip_rows
        q_log[:n_done] = q_rows
    wall = time.perf_counter() - wall0  # including the fill: the logging's whole cost
    if bar is not None:
        bar.close()
    sl = slice(0, n_ticks)
    n_true = _true_normals(world, surface, t_log[sl], p_tip_log[sl])
    log = RunLog(
        name=name or scn.name, scenario=scn.name, measurements=list(scn.estimator.measurements),
        contact_model=scn.estimator.contact_model, force_expected_N=_expected_force(scn),
        t=t_log[sl], phase=phase_log[sl], f_sensor=f_s[sl], m_sensor=m_s[sl], f_contact_true=f_true[sl],
        n_true=n_true, sim_time_s=n_ticks * dt, wall_time_s=wall,
    )
    if est_rows:
        cols = list(zip(*est_rows))
        log.t_est, log.o_est, log.q_est, log.o_true, log.q_true, log.offset_err, log.normal_err = (np.array(c) for c in cols)
    hold_reached = hold_start
    if hold_end is None:
        hold_end = t_hold_end_nominal
        hold_start = hold_end - scn.task.hold_s
    log.hold_end_t = hold_end
    log.hold_window = (max(hold_start, hold_end - 1.0), hold_end)
    pl = controller.planner
    log.extra = {
        # when the press had reached the target and settled (None: never), and the planner's verdict
        "hold_start_s": hold_reached,
        "hold_timeout": bool(pl.hold_timeout),
        # a latched fault of the controller (its state went non-finite): it held the last safe command
        "controller_fault": controller.status.fault,
        "controller_holds": dict(controller.status.holds),
        "estimator": {
            "frames": int(estimation.seq),
            "frames_skipped": int(estimation.frames_skipped),
            "init_failures": int(estimation.init_failures),
        },
        "commands_rejected": int(control.commands_rejected),
    }
    if stable:
        stable, reason = _judge_stability(log, scn)
    log.stable, log.unstable_reason = stable, reason
    if recorder is not None:
        _record(recorder, topic_prefix, log, q_log[sl])
    return log


def _expected_force(scn: Scenario) -> float:
    """``depth · K_p K_e / (K_p + K_e)`` along the normal (isotropic part of K_p along z_o)."""
    kp = float(scn.impedance.matrix("K_p")[2, 2])
    ke = scn.object.stiffness_N_per_m
    return scn.task.depth_m * kp * ke / (kp + ke)


def _true_normals(world, surface, t: np.ndarray, p_tip: np.ndarray) -> np.ndarray:
    """True outward normal at the surface point under the tip, per row (objects translate, never rotate)."""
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


def _estimate_row(world, surface, est, t: float):
    """Estimate against ground truth at the frame time: offset of the estimated surface along the true
    normal at the true surface point under the tip, and the angle between the normals there."""
    T = world.object_T(t)
    R, o = T[:3, :3], T[:3, 3]
    p_tip, _ = world.tip_pose()
    c_true = o + R @ surface.project(R.T @ (p_tip - o))
    n_t = R @ surface.normal(R.T @ (c_true - o))
    R_e = quat_to_rot(est.q)
    c_in_est = R_e.T @ (c_true - est.p)
    # the estimated surface lies −(its signed distance of c_true) along its own normal ≈ along the true one
    offset = -surface.signed_distance(c_in_est)
    n_e = R_e @ surface.normal(surface.project(c_in_est))
    ang = math.acos(max(-1.0, min(1.0, float(n_e @ n_t))))
    _, q_true, _ = world.object_pose(t)
    return (t, est.p.copy(), est.q.copy(), o.copy(), np.array(q_true), offset, ang)


def _judge_stability(log: RunLog, scn: Scenario) -> tuple[bool, str]:
    """Measured, not assumed: bounded force, contact kept through the hold, no oscillation in the hold.

    The oscillation is the peak-to-peak of the force minus its 0.2 s moving mean over the last second of
    the hold: it sees the impedance and contact modes (several Hz) and not the slow wander that the
    estimate's own noise puts into the force through the planner."""
    f_exp = log.force_expected_N
    fn = np.einsum("ij,ij->i", log.f_contact_true, log.n_true)
    peak = float(fn.max()) if fn.size else 0.0
    if peak > min(scn.ft.range_force_N, 2.5 * max(f_exp, 1.0)):
        return False, f"peak force {peak:.1f} N exceeds min(sensor range, 2.5 × expected)"
    log.extra["contact_losses"] = _contact_losses(fn, f_exp)
    # between touch-down and the start of the retraction: bounces of the press itself
    retract = np.nonzero(log.phase >= PHASES.index("retract"))[0]
    log.extra["contact_losses_in_press"] = _contact_losses(fn[: retract[0] if retract.size else fn.size], f_exp)
    if log.extra.get("controller_fault"):
        return False, f"controller fault (held the last safe command): {log.extra['controller_fault']}"
    if log.extra.get("hold_timeout"):
        return False, (f"the press did not reach the target and settle within hold_wait_max_s = "
                       f"{scn.task.hold_wait_max_s:g} s of the approach's nominal end")
    t0, t1 = log.hold_window
    w = (log.t >= t0) & (log.t <= t1)
    if f_exp > 0 and np.any(w):
        if fn[w].min() < 0.3 * f_exp:
            return False, f"contact lost during the hold (min {fn[w].min():.1f} N)"
        k = 200  # 0.2 s at 1 kHz
        seg = fn[w]
        if seg.size > k:
            mean = np.convolve(seg, np.ones(k) / k, mode="valid")  # centred means where the window fits
            osc = float(np.ptp(seg[k // 2: k // 2 + mean.size] - mean))
        else:
            osc = float(np.ptp(seg))
        log.extra["hold_oscillation_pp_N"] = osc
        if osc > 0.1 * f_exp:
            return False, f"force oscillates {osc:.1f} N p-p in the last second of the hold (> 10 % of expected)"
    return True, ""


def _contact_losses(fn: np.ndarray, f_exp: float) -> int:
    """How often the tip bounced off: the force fell below 2 % of the expected force after it had been
    above 20 %, before the retraction (counted on the whole run; the retraction ends with one loss)."""
    hi, lo = 0.2 * f_exp, 0.02 * f_exp
    armed, losses = False, 0
    for above, below in zip((fn > hi).tolist(), (fn < lo).tolist()):
        if above:
            armed = True
        elif below and armed:
            losses += 1
            armed = False
    return losses


def _progress(label: str | None, total: int):
    if label is None:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=label, unit="ms", unit_scale=True, leave=True, mininterval=0.5)


def _record(rec, prefix: str, log: RunLog, q: np.ndarray) -> None:
    """The run's time series into the MCAP recording (1 kHz control rows, estimate rows)."""
    p = prefix.rstrip("/") + "/" if prefix else ""
    for k in range(log.t.size):
        t_ns = int(round(log.t[k] * 1e9))
        rec.write(p + "control", t_ns, {
            "phase": PHASES[int(log.phase[k])], "q": q[k], "f_sensor": log.f_sensor[k], "m_sensor": log.m_sensor[k],
            "f_contact_true": log.f_contact_true[k], "n_true": log.n_true[k],
        })
    for k in range(log.t_est.size):
        rec.write(p + "estimate", int(round(log.t_est[k] * 1e9)), {
            "o": log.o_est[k], "q": log.q_est[k], "o_true": log.o_true[k], "q_true": log.q_true[k],
            "offset_error_m": log.offset_err[k], "normal_error_rad": log.normal_err[k],
        })
