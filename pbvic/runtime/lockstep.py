"""Lockstep simulation: the control task (1 ms) and the estimation task (camera period) driven by the
simulated clock of a MuJoCo world, in one process, deterministic for a seed, as fast as the machine allows.

A composition root: with pbvic.runtime.simulation the only place in ``pbvic`` that imports ``sim_backend`` (lazily).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from pbvic.config import Scenario, expected_press_force
from pbvic.estimation.surfaces import Plane, Sphere
from pbvic.report import RunLog
from pbvic.runtime.builder import SHIPPED_TOOL, build_control_task, build_estimation, history_for, object_shape
from pbvic.runtime.bus import MemoryBus
from pbvic.runtime.links import ControlLink, EstimationLink
from pbvic.runtime.tasks import ControlTask, EstimationTask
from pbvic.runtime.simulation import build_world, check_scenario, estimator_camera, task_duration
from pbvic.spatial import quat_to_rot, rpy_to_rot

__all__ = ["run_experiment", "build_experiment", "Experiment", "check_scenario", "PHASES"]

PHASES = ("init", "wait", "goto", "approach", "settle", "hold", "retract", "done")
#: radius of the tool's sphere [m]; p_q is its centre
TIP_RADIUS_M = SHIPPED_TOOL.tip_radius_m


@dataclass
class Experiment:
    """One experiment ready to run: the world and its devices, the two tasks, and the in-memory bus with
    the links they talk through (as the real-time processes do over Zenoh)."""

    world: object
    devices: tuple  # arm, ft, camera
    control: ControlTask
    estimation: EstimationTask
    surface: object
    contact_o: np.ndarray
    bus: MemoryBus
    control_link: ControlLink
    estimation_link: EstimationLink


def build_experiment(scn: Scenario, render: bool, robot: str = "sim") -> Experiment:
    """World, devices and tasks of one experiment, ready to run: the simulated cell of ``scn``
    (pbvic.runtime.simulation) and the stack built from its shared part (pbvic.runtime.builder), with the
    shipped model's tool, talking over a MemoryBus."""
    world, _ = build_world(scn, render)
    shape = object_shape(scn.object.kind, scn.object.radius_m)
    clock, arm, ft, cam = world.make_devices()
    for dev in (arm, ft, cam):
        dev.configure()
        dev.activate()
    period = scn.camera.period_ms * 1e-3
    bus = MemoryBus(robot)
    control_link = ControlLink(bus)
    control = build_control_task(arm, ft, scn, SHIPPED_TOOL, shape.contact_o, control_link)
    # expected landmark size in the image, from the nominal distance: sizes the detector's area filter
    dist = float(np.linalg.norm(world.object_T(0.0)[:3, 3] - world.true_camera().p_base_cam))
    history = history_for(period)
    estimation = build_estimation(scn, estimator_camera(world, scn), shape, history, period, SHIPPED_TOOL,
                                  prior_R_base_obj=rpy_to_rot(np.radians(scn.object.rpy_deg)), object_distance_m=dist)
    return Experiment(world, (arm, ft, cam), control, estimation, shape.surface, shape.contact_o, bus, control_link,
                      EstimationLink(bus, history))


def run_experiment(scn: Scenario, name: str | None = None, render: bool | None = None, duration_s: float | None = None,
                   recorder=None, topic_prefix: str = "", progress: str | None = None) -> RunLog:
    """Run one experiment of ``scn`` and return its log (see :class:`pbvic.report.RunLog`)."""
    render = scn.camera.render if render is None else bool(render and scn.camera.render)
    ex = build_experiment(scn, render)
    world, (arm, ft, cam), control, estimation, surface = ex.world, ex.devices, ex.control, ex.estimation, ex.surface
    control_link, estimation_link = ex.control_link, ex.estimation_link
    controller = control.controller
    t_hold_end_nominal, t_end = task_duration(scn)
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
    coast_due, est_coast = estimation.coast_due, estimation.step_without_image
    health = estimation.health
    true_force = world.true_contact_force
    st = controller.status
    for k in range(n_ticks):
        t = k * dt
        # camera: a new frame is processed at its exposure tick; the estimate reaches the planner next tick
        frame = cam_read()
        new_frame = frame.seq != estimation.last_frame_seq
        if new_frame or coast_due(world.time_ns):
            # over the bus, as between the real-time processes: the rows up to the frame, then the estimate;
            # without a new frame for 1.5 periods (a frozen camera) a step on the control stream alone
            t_ns = frame.t_ns if new_frame else world.time_ns
            control_link.flush(t_ns)
            estimation_link.pull_rows()
            est = est_step(frame) if new_frame else est_coast(t_ns)
            if est is not None:
                estimation_link.publish(est, estimation.last_report)
                est_rows.append(_estimate_row(world, surface, est, t))
            control.estimator_verdict = health.verdict  # directly (over the bus: the lead's message field)
            est = control_link.take_estimate()
            if est is not None and tared and not wp.tare_pending and t >= t_settle:
                # the planner starts once the F/T is tared and the filter has had time to converge
                control.estimate = est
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
            "steps_without_image": int(estimation.steps_without_image),
            "health": estimation.health.snapshot(),
        },
        "commands_rejected": int(control.commands_rejected),
    }
    sup = control.supervisor
    if sup is not None:
        # the safety supervisor's trips, clamps and holds (pbvic.control.safety.SafetyStatus.snapshot)
        log.extra["safety"] = sup.status.snapshot()
        trip = sup.status.last_trip
        if stable and trip is not None:  # a run the supervisor had to stop is not a success
            stable, reason = False, f"safety trip at t = {trip.t:.3f} s: {trip.detail} ({trip.action})"
    if stable:
        stable, reason = _judge_stability(log, scn)
    log.stable, log.unstable_reason = stable, reason
    if recorder is not None:
        _record(recorder, topic_prefix, log, q_log[sl])
    return log


def _expected_force(scn: Scenario) -> float:
    """The press's steady force: the task's depth against ``K_p`` in series with the object's stiffness."""
    return expected_press_force(scn, scn.object.stiffness_N_per_m)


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
