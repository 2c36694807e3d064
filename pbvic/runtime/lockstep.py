"""Lockstep simulation: the control task (1 ms) and the estimation task (camera period) driven by the
simulated clock of a MuJoCo world, in one process, deterministic for a seed, as fast as the machine allows.

A composition root: it imports ``sim_backend`` inside the functions that build the world (DESIGN.md "Composition").
"""

from __future__ import annotations

import math
import time
from array import array
from dataclasses import dataclass

import numpy as np

from pbvic.config import CONTROL_PERIOD_S as CONTROL_DT_S
from pbvic.config import Scenario, expected_press_force
from pbvic.control.layouts import WRENCH_LAYOUT
from pbvic.objects import PAPER_LANDMARKS_O
from pbvic.report import RETRACT_CODE, RunLog, judge_stability
from pbvic.shapes import SHIPPED_TOOL
from pbvic.runtime.stack.builder import build_control_session, build_estimation_session
from pbvic.wire.bus import MemoryBus
from pbvic.runtime.stack.cell import Cell
from pbvic.devices import build_device
from pbvic.wire.links import ControlLink, EstimationLink
from pbvic.runtime.stack.session import ControlSession, EstimationSession
from pbvic.runtime.stack.tasks import EstimationTask
from pbvic.runtime.stack.simulation import (check_scenario, estimate_error, task_duration, true_normals,
                                          velocity_error)

__all__ = ["run_experiment", "build_experiment", "Experiment", "sim_devices", "check_scenario", "PHASES"]

PHASES = ("init", "wait", "goto", "approach", "settle", "hold", "retract", "done")
assert PHASES.index("retract") == RETRACT_CODE
#: radius of the tool's sphere [m]; p_q is its centre
TIP_RADIUS_M = SHIPPED_TOOL.tip_radius_m


@dataclass
class Experiment:
    """One experiment ready to run: the world and its devices, the cell, the two sessions, and the in-memory
    bus with the links they talk through (as the real-time processes do over Zenoh)."""

    world: object
    devices: tuple  # arm, ft, camera (camera 0)
    cell: Cell
    control: ControlSession
    estimation_session: EstimationSession
    bus: MemoryBus
    cameras: tuple = ()  # every camera device, camera 0 first (several cameras: ``[[cameras]]``)

    @property
    def estimation(self) -> EstimationTask:
        return self.estimation_session.task

    @property
    def control_link(self) -> ControlLink:
        return self.control.link

    @property
    def estimation_link(self) -> EstimationLink:
        return self.estimation_session.link

    @property
    def surface(self):
        return self.cell.shape.surface

    @property
    def contact_o(self) -> np.ndarray:
        return self.cell.contact_o

    def close(self) -> None:
        """Close the devices (a rendered camera's offscreen GL context with them: left to the garbage collector,
        it may be freed in another thread, where EGL cannot make it current)."""
        arm, ft, _ = self.devices
        for dev in (arm, ft, *self.cameras):
            dev.close()


#: control rows per message in lockstep: more than a camera period (or a coast step's 1.5) of 1 ms ticks
LOCKSTEP_BATCH_ROWS = 64


def sim_devices(scn: Scenario):
    """The device sections of the lockstep simulation (kind ``sim``, built through the device registry)."""
    from pbvic.config.deployment import DevicesConfig

    return DevicesConfig.model_validate({"arm": {"kind": "sim"}, "camera": {"kind": "sim"},
                                         "ft": {"kind": "sim", "range_force_N": scn.ft.range_force_N,
                                                "range_torque_Nm": scn.ft.range_torque_Nm}})


def build_experiment(scn: Scenario, render: bool, robot: str = "sim", arm_period_s: float = CONTROL_DT_S) -> Experiment:
    """World, devices and sessions of one experiment, ready to run: the simulated cell of ``scn``
    (pbvic.runtime.stack.simulation, :meth:`Cell.of_scenario`), its devices through the device registry, and the
    stack built from its shared part (pbvic.runtime.stack.builder), talking over a MemoryBus. ``arm_period_s``:
    the arm's cycle (a multiple of the 1 ms tick: the control session sub-steps)."""
    from sim_backend.devices import SimClock
    from sim_backend.scenario import build_world

    world, _ = build_world(scn, render)
    cell = Cell.of_scenario(scn, world)
    cell.devices = sim_devices(scn)
    clock = SimClock(world)
    arm = build_device("arm", cell.devices.arm, world=world, clock=clock)
    ft = build_device("ft", cell.devices.ft, world=world, cfg=world.cfg.ft, clock=clock)
    cam = build_device("camera", cell.devices.camera, world=world, cfg=world.cfg.cam, clock=clock)
    # several cameras: one device each, on the world's camera i with its own exposures, noise and faults
    more = tuple(build_device("camera", cell.devices.camera, world=world, cfg=world.cfg.cam_config(i), clock=clock,
                              index=i, name=f"sim_camera_{i}") for i in range(1, world.n_cameras))
    for dev in (arm, ft, cam) + more:
        dev.configure()
        dev.activate()
    bus = MemoryBus(robot)
    # the rows go over the bus through their codec as between the processes; the loop flushes them before every
    # estimation step, so the batch size only sets how many messages carry them: one per frame here (the
    # processes' 10 rows bound their latency; the estimator gets the same rows either way)
    link = ControlLink(bus, batch_rows=LOCKSTEP_BATCH_ROWS, clock=clock)
    control = build_control_session(cell, scn, link, clock.now_ns, arm_period_s)
    return Experiment(world, (arm, ft, cam), cell, control, build_estimation_session(cell, scn, bus), bus,
                      cameras=(cam,) + more)


def run_experiment(scn: Scenario, name: str | None = None, render: bool | None = None, duration_s: float | None = None,
                   recorder=None, topic_prefix: str = "", progress: str | None = None,
                   arm_period_s: float = CONTROL_DT_S) -> RunLog:
    """Run one experiment of ``scn`` and return its log (see :class:`pbvic.report.RunLog`). ``arm_period_s``:
    the simulated arm's cycle — a state read and a command sent every ``round(arm_period_s / 1 ms)`` ticks of
    the world (as a 4 ms KUKA RSI controller does), the controller sub-stepped at 1 ms within it."""
    render = scn.camera.render if render is None else bool(render and scn.camera.render)
    ex = build_experiment(scn, render, arm_period_s=arm_period_s)
    try:
        return _run(ex, scn, name, duration_s, recorder, topic_prefix, progress)
    finally:
        ex.close()


def _run(ex: Experiment, scn: Scenario, name, duration_s, recorder, topic_prefix: str, progress) -> RunLog:
    world, (arm, ft, cam), control, surface = ex.world, ex.devices, ex.control, ex.surface
    est_session = ex.estimation_session
    estimation = est_session.task
    control_link = control.link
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
    est_rows, vel_rows = [], []
    phase_code = {p: i for i, p in enumerate(PHASES)}
    wp = controller.wrench
    hold_start = hold_end = None
    bar = _progress(progress, n_ticks)
    wall0 = time.perf_counter()
    stable, reason = True, ""
    # per-tick logging into growing typed arrays (an append is far cheaper than a numpy row assignment, and
    # unlike a list per row it allocates no object the garbage collector tracks); the numpy logs are filled
    # from them once after the loop. MuJoCo's rows are copied as raw doubles through byte views bound once
    # (they read the live MjData memory at each call)
    phase_rows, wrench_rows, ftrue_rows, ptip_rows, q_rows = (array("b"), array("d"), array("d"), array("d"),
                                                              array("d"))
    log_phase, log_wrench, log_ftrue, log_ptip, log_q = (phase_rows.append, wrench_rows.extend, ftrue_rows.extend,
                                                         ptip_rows.frombytes, q_rows.frombytes)
    tip_bytes, q_bytes = memoryview(tip_xpos).cast("B"), memoryview(qpos).cast("B")
    # the compensated force and moment (6 a tick): from the compiled pipeline's buffer, where f_s_comp and
    # m_s_comp lie side by side (layouts.WRENCH_LAYOUT), without refreshing its two lists; else the lists
    wbuf = wp.buffer
    fs_off = WRENCH_LAYOUT["f_s_comp"][0]
    wrench_bytes = (memoryview(wbuf[fs_off:fs_off + 6]).cast("B")
                    if wbuf is not None and WRENCH_LAYOUT["m_s_comp"][0] == fs_off + 3 else None)
    log_wrench_bytes = wrench_rows.frombytes
    # the raw inputs of every tick and frame (with its camera's index) and the outputs, for the recording
    # (pbvic replay runs them again)
    replayable = recorder is not None
    io_rows, frame_rows, est_out = ([], [], []) if replayable else (None, None, None)
    cam_read, est_step, step, wstep = cam.read, est_session.step, control.step, world.step
    coast_due, est_coast = est_session.coast_due, est_session.coast
    arm_read, ft_read, arm_write = arm.read, ft.read, arm.write
    n_sub = control.sub_steps  # world ticks per arm cycle
    true_force = world.true_contact_force_xyz
    st = controller.status
    several = len(ex.cameras) > 1
    if several:
        step_cameras = _camera_stepper(ex, world, surface, tip_xpos, est_rows, vel_rows, frame_rows, est_out)
    for k in range(n_ticks):
        t = k * dt
        if several:  # every camera's new frames, in the order of their exposures, or the coast step
            step_cameras(t)
        else:
            # camera: a new frame is processed at its exposure tick; the estimate reaches the planner next tick
            frame = cam_read()
            new_frame = frame.seq != estimation.last_frame_seq
            if new_frame or coast_due(world.time_ns):
                # over the bus, as between the real-time processes: the rows up to the frame, then the estimate;
                # without a new frame for 1.5 periods (a frozen camera) a step on the control stream alone
                t_ns = frame.t_ns if new_frame else world.time_ns
                control_link.flush(t_ns)
                est = est_step(frame) if new_frame else est_coast(t_ns)
                if frame_rows is not None:
                    if new_frame:
                        frame_rows.append((0, frame))
                    if est is not None:
                        est_out.append(est)
                if est is not None:
                    est_rows.append(estimate_error(world, surface, est.p, est.q, t, tip_xpos))
                    vel_rows.append(velocity_error(world, est, t))
        if k % n_sub == 0:  # an arm cycle: its state and F/T sample in, the session's command out
            js, ws = arm_read(), ft_read()
            cmd = step(js, ws, t)
            if cmd is not None and not arm_write(cmd):
                control.commands_rejected += 1
            if io_rows is not None:
                io_rows.append((js, ws, cmd.q if cmd is not None else None))
        wstep()
        phase = st.phase
        log_phase(phase_code.get(phase, 0))
        if phase == "hold":
            hold_start = t if hold_start is None else hold_start
            hold_end = t
        elif phase in end_phases and not fixed_duration and t_stop == math.inf:
            t_stop = t + 0.5
        if wrench_bytes is not None:  # the pipeline's compensated wrench: its values are copied
            log_wrench_bytes(wrench_bytes)
        else:
            log_wrench(wp.f_s_comp)
            log_wrench(wp.m_s_comp)
        f0, f1, f2 = true_force()
        log_ftrue((f0, f1, f2))
        log_ptip(tip_bytes)
        log_q(q_bytes)
        if not math.isfinite(f0 + f1 + f2) or abs(f0) + abs(f1) + abs(f2) > f_bound:
            stable, reason = False, f"contact force out of bounds at t = {t:.3f} s"
            n_ticks = k + 1
            break
        if bar is not None and k % 100 == 0:
            bar.update(100)
        if t >= t_stop:
            n_ticks = k + 1
            break
    tip_bytes.release()
    q_bytes.release()
    if wrench_bytes is not None:
        wrench_bytes.release()
    n_done = len(phase_rows)
    t_log[:n_done] = np.arange(n_done) * dt  # the same products k·dt as in the loop
    if n_done:
        phase_log[:n_done] = np.frombuffer(phase_rows, dtype=np.int8)
        wr = np.frombuffer(wrench_rows, dtype=np.float64).reshape(n_done, 6)
        f_s[:n_done], m_s[:n_done] = wr[:, :3], wr[:, 3:]
        for log_arr, rows in ((f_true, ftrue_rows), (p_tip_log, ptip_rows), (q_log, q_rows)):
            log_arr[:n_done] = np.frombuffer(rows, dtype=np.float64).reshape(n_done, -1)
    wall = time.perf_counter() - wall0  # including the fill: the logging's whole cost
    if bar is not None:
        bar.close()
    sl = slice(0, n_ticks)
    n_true = true_normals(world, surface, t_log[sl], p_tip_log[sl])
    log = RunLog(
        name=name or scn.name, scenario=scn.name, measurements=list(scn.estimator.measurements),
        contact_model=scn.estimator.contact_model, force_expected_N=_expected_force(scn),
        t=t_log[sl], phase=phase_log[sl], f_sensor=f_s[sl], m_sensor=m_s[sl], f_contact_true=f_true[sl],
        n_true=n_true, sim_time_s=n_ticks * dt, wall_time_s=wall,
    )
    if est_rows:
        cols = list(zip(*est_rows))
        log.t_est, log.o_est, log.q_est, log.o_true, log.q_true, log.offset_err, log.normal_err = (np.array(c) for c in cols)
        log.vel_err, log.ang_vel_err = (np.array(c) for c in zip(*vel_rows))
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
            "init_failure_reason": estimation.init_failure_reason,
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
        stable, reason = judge_stability(log, scn.ft.range_force_N, scn.task.hold_wait_max_s)
    log.stable, log.unstable_reason = stable, reason
    if recorder is not None:
        _record(recorder, topic_prefix, log, q_log[sl])
        if replayable:
            _record_io(recorder, topic_prefix, scn, io_rows, frame_rows, est_out)
    return log


def _camera_stepper(ex: Experiment, world, surface, tip_xpos, est_rows: list, vel_rows: list,
                    frame_rows: list | None = None, est_out: list | None = None):
    """The estimation step of a tick with several cameras: every camera's new frames stepped in the order of
    their exposures (the lower camera index first at the same instant), each after the control rows up to
    it; without a new frame of any camera for 1.5 camera-0 periods, the step on the control stream alone.
    ``frame_rows``/``est_out`` (a recording's): every frame taken, as ``(camera, frame)``, and every estimate."""
    reads = [c.read for c in ex.cameras]
    est_session, link, estimation = ex.estimation_session, ex.control.link, ex.estimation
    seqs = estimation.last_frame_seqs

    def log(est, t):
        if est is not None:
            est_rows.append(estimate_error(world, surface, est.p, est.q, t, tip_xpos))
            vel_rows.append(velocity_error(world, est, t))
            if est_out is not None:
                est_out.append(est)

    def step(t: float) -> None:
        frames = [(f.t_ns, i, f) for i, f in enumerate(r() for r in reads) if f.seq != seqs[i]]
        if frames:
            frames.sort(key=lambda e: (e[0], e[1]))
            for t_ns, i, frame in frames:
                link.flush(t_ns)
                if frame_rows is not None:
                    frame_rows.append((i, frame))
                log(est_session.step(frame, camera=i), t)
        elif est_session.coast_due(world.time_ns):
            t_ns = world.time_ns
            link.flush(t_ns)
            log(est_session.coast(t_ns), t)

    return step


def _expected_force(scn: Scenario) -> float:
    """The press's steady force: the task's depth against ``K_p`` in series with the object's stiffness."""
    return expected_press_force(scn, scn.object.stiffness_N_per_m)


def _progress(label: str | None, total: int):
    if label is None:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=label, unit="ms", unit_scale=True, leave=True, mininterval=0.5)


def _record(rec, prefix: str, log: RunLog, q: np.ndarray) -> None:
    """The run's time series into the MCAP recording (1 kHz control rows, estimate rows) and one ``run``
    message with what a plot needs (pbvic.telemetry.topics: the typed schemas)."""
    from pbvic.telemetry.topics import SIM_CONTROL, SIM_ESTIMATE, SIM_RUN

    p = prefix.rstrip("/") + "/" if prefix else ""
    rec.write(p + "run", 0, {
        "name": log.name, "scenario": log.scenario, "measurements": list(log.measurements),
        "contact_model": log.contact_model, "force_expected_N": float(log.force_expected_N),
        "hold_window_s": [float(x) for x in log.hold_window], "hold_start_s": log.extra.get("hold_start_s"),
        "stable": bool(log.stable), "unstable_reason": log.unstable_reason,
    }, schema=SIM_RUN)
    for k in range(log.t.size):
        t_ns = int(round(log.t[k] * 1e9))
        rec.write(p + "control", t_ns, {
            "phase": PHASES[int(log.phase[k])], "q": q[k], "f_sensor": log.f_sensor[k], "m_sensor": log.m_sensor[k],
            "f_contact_true": log.f_contact_true[k], "n_true": log.n_true[k],
        }, schema=SIM_CONTROL)
    for k in range(log.t_est.size):
        rec.write(p + "estimate", int(round(log.t_est[k] * 1e9)), {
            "o": log.o_est[k], "q": log.q_est[k], "o_true": log.o_true[k], "q_true": log.q_true[k],
            "offset_error_m": log.offset_err[k], "normal_error_rad": log.normal_err[k],
        }, schema=SIM_ESTIMATE)


def _record_io(rec, prefix: str, scn: Scenario, io_rows, frames, estimates) -> None:
    """What ``pbvic replay`` needs to run the experiment again: its scenario, every tick's raw joint state,
    F/T sample and joint command, every frame's landmark points (feature-level camera; a rendered run's
    images are not kept: its estimator replays from the estimates; ``frames`` as ``(camera, frame)``) and
    the estimates, as the bus's typed messages under ``<prefix>/input/…`` and ``<prefix>/output/…``."""
    from pbvic.wire import messages as m

    p = prefix.rstrip("/") + "/" if prefix else ""
    images = any(fr.image is not None for _, fr in frames)
    from pbvic.runtime.processes.run_recording import IO_FORMAT

    rec.add_metadata(p + "replay", {"format": IO_FORMAT, "runner": "sim", "scenario": scn.model_dump(mode="json"),
                                    "dt_s": CONTROL_DT_S, "frames_have_images": images,
                                    "cameras": len(scn.camera_list())})
    schema = {cls: cls.json_schema() for cls in (m.ArmState, m.WrenchSample, m.JointCommand, m.Features, m.Estimate)}
    sj, sw, sc = schema[m.ArmState], schema[m.WrenchSample], schema[m.JointCommand]
    for k, (js, ws, q_cmd) in enumerate(io_rows):
        rec.write(p + "input/joint", js.t_ns, m.ArmState(js.t_ns, max(js.seq, 0), js.status, js.q).to_dict(),
                  schema=sj)
        rec.write(p + "input/wrench", js.t_ns, m.WrenchSample.from_sample(ws).to_dict(), schema=sw)
        if q_cmd is not None:
            rec.write(p + "output/command", js.t_ns, m.JointCommand(js.t_ns, k, q_cmd).to_dict(), schema=sc)
    sf, se = schema[m.Features], schema[m.Estimate]
    for i, fr in frames:  # a rendered frame's points are not seen (its image is not kept)
        pts = fr.points if fr.points is not None else np.full((len(PAPER_LANDMARKS_O), 2), np.nan)
        # camera 0's frames on input/frame (as before several cameras), camera i's on input/frame/i
        rec.write(p + ("input/frame" if i == 0 else f"input/frame/{i}"), max(fr.t_ns, 0),
                  m.Features(max(fr.t_ns, 0), max(fr.seq, 0), fr.status, pts).to_dict(), schema=sf)
    for e in estimates:
        rec.write(p + "output/estimate", e.t_ns, m.Estimate.from_object_estimate(e, frame_seq=e.seq).to_dict(), schema=se)
