"""The report of a ``pbvic run``: the run's :class:`~pbvic.report.RunLog` from what the processes left —
the control process's recording (run.mcap: its steps' phase and wrench), the estimates seen on the bus and,
in a simulation, the hardware's ground truth — then ``summary.json`` with ``pbvic sim``'s contract per experiment plus
``timing`` (per task lateness, missed and skipped cycles, compute time, the real-time set-up each process got).

In a simulation the force in the hold is the true contact force along the true normal (as in ``pbvic sim``);
on a real cell it is the measured ``h_e`` along the estimated normal.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from pbvic.config import expected_press_force
from pbvic.report import HOLD_CODE, RunLog, judge_stability, plot_force_moment, summarise
from pbvic.runtime.processes.run_recording import read_run_steps

__all__ = ["run_log", "write_run_report", "json_safe", "LONG_FIELDS"]


def _control_rows(path: Path):
    """``(t_ns, phase, h_e, f_sensor, m_sensor)`` of the run's control steps from its recording (empty if the
    control process left none)."""
    if not path.is_file():
        z3 = np.zeros((0, 3))
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int8), z3, z3, z3
    return read_run_steps(path)


def run_log(sup, finals: dict) -> RunLog:
    from pbvic.runtime.stack.cell import Cell
    from pbvic.runtime.processes.process_io import scenario_of, stack_of

    dep = sup.dep
    scn = scenario_of(dep)
    stack = stack_of(dep, scn)
    t_ns, phase, h, f_sensor, m_sensor = _control_rows(sup.out / "run.mcap")
    t0 = int(t_ns[0]) if t_ns.size else 0
    t = (t_ns - t0) * 1e-9
    k_e = scn.object.stiffness_N_per_m if scn is not None else dep.estimator.environment_stiffness_N_per_m
    name = scn.name if scn is not None else dep.robot
    log = RunLog(name=name, scenario=name, measurements=list(stack.estimator.measurements),
                 contact_model=stack.estimator.contact_model, force_expected_N=expected_press_force(stack, k_e),
                 t=t, phase=phase, f_sensor=f_sensor, m_sensor=m_sensor)
    truth = np.asarray(finals.get("hardware", {}).get("truth") or [], dtype=float)
    shape = Cell.of_deployment(dep, scn).shape
    world = None
    if scn is not None:
        from sim_backend.scenario import build_world

        world, _ = build_world(scn, render=False)
    if truth.size and t.size:
        # the hardware stamps its truth on the same monotonic clock: resample onto the control ticks
        tt = truth[:, 0].astype(np.int64)
        log.f_contact_true = np.column_stack([np.interp(t_ns, tt, truth[:, i]) for i in (2, 3, 4)])
        t_sim = np.interp(t_ns, tt, truth[:, 1])
        R = world.object_T(0.0)[:3, :3]
        if shape.surface.__class__.__name__ == "Plane":
            log.n_true = np.tile(R[:, 2], (t.size, 1))
        else:  # the tip's position is not logged: the sphere's normal at its top (the task presses there)
            log.n_true = np.tile(R @ np.array([0.0, 0.0, 1.0]), (t.size, 1))
        est_times = t_sim
    else:
        # a real cell: the measured force along the estimated normal
        log.f_contact_true = h
        n = np.tile([0.0, 0.0, 1.0], (t.size, 1))
        if sup.estimates:
            from pbvic.spatial import quat_to_rot

            n = np.tile(quat_to_rot(sup.estimates[-1].q)[:, 2], (t.size, 1))
        log.n_true = n
        est_times = None
    _estimate_rows(log, sup.estimates, t0, world, shape, est_times, t_ns)
    hold = np.nonzero(log.phase == HOLD_CODE)[0]
    if hold.size:
        log.hold_end_t = float(t[hold[-1]])
        log.hold_window = (max(float(t[hold[0]]), log.hold_end_t - 1.0), log.hold_end_t)
    log.sim_time_s = float(t[-1]) if t.size else 0.0
    log.wall_time_s = log.sim_time_s
    c = finals.get("control", {})
    log.extra = {"hold_start_s": float(t[hold[0]]) if hold.size else None, "hold_timeout": bool(c.get("hold_timeout")),
                 "controller_fault": c.get("fault", ""), "controller_holds": c.get("holds", {}),
                 "task": c.get("task"), "tared": c.get("tared"), "safety": c.get("safety"),
                 "estimator": {k: finals.get("estimation", {}).get(k) for k in ("frames", "estimates", "init_failures",
                                                                                  "init_failure_reason")}}
    log.stable, log.unstable_reason = judge_stability(log, _force_range(dep), stack.task.hold_wait_max_s)
    if log.stable and not hold.size:
        log.stable, log.unstable_reason = False, f"the task did not reach the hold ({c.get('end_reason', '?')})"
    return log


def _force_range(dep) -> float:
    return float(getattr(dep.devices.ft, "range_force_N", 130.0))


def _estimate_rows(log: RunLog, estimates, t0: int, world, shape, t_sim_of_ticks, t_ns_ticks) -> None:
    if not estimates:
        return
    if world is None:
        log.t_est = np.array([(e.t_ns - t0) * 1e-9 for e in estimates])
        log.o_est = np.array([e.p for e in estimates])
        log.q_est = np.array([e.q for e in estimates])
        return
    from pbvic.runtime.stack.simulation import estimate_error, velocity_error

    rows, vel = [], []
    for e in estimates:
        t_sim = float(np.interp(e.t_ns, t_ns_ticks, t_sim_of_ticks)) if t_sim_of_ticks is not None else 0.0
        T = world.object_T(t_sim)
        p_tip = T[:3, 3] + T[:3, :3] @ shape.contact_o  # under the tool: the task's contact point
        r = estimate_error(world, shape.surface, e.p, e.q, t_sim, p_tip)
        rows.append(((e.t_ns - t0) * 1e-9, *r[1:]))
        vel.append(velocity_error(world, e, t_sim))
    cols = list(zip(*rows))
    log.t_est, log.o_est, log.q_est, log.o_true, log.q_true, log.offset_err, log.normal_err = (np.array(c) for c in cols)
    log.vel_err, log.ang_vel_err = (np.array(c) for c in zip(*vel))


def _timing(finals: dict, sup) -> dict:
    c, e = finals.get("control", {}), finals.get("estimation", {})
    out = {"control": c.get("timing", {}), "estimation": e.get("timing", {}),
           "fifo": {"control": c.get("realtime", {}), "estimation": e.get("realtime", {}),
                    "hardware": finals.get("hardware", {}).get("realtime", {})},
           "estimation_restarts": sup.estimation_restarts}
    for task in ("control", "estimation"):
        tm = out[task]
        if tm.get("cycles"):
            tm.setdefault("late_pct", None)
    hw = finals.get("hardware", {})
    if hw:
        ctl = hw.get(hw.get("arm", "c4g")) or {}  # the simulated controller's counters, under its kind
        out["hardware"] = {k: hw.get(k) for k in ("arm", "cycles", "late_cycles", "skipped_cycles", "lateness_us",
                                                  "rate_hz")}
        out["hardware"]["replies_late_at_controller"] = ctl.get("late_replies")
        out["hardware"]["replies_missing"] = ctl.get("missing_replies")
        out["hardware"].update(replies_by_phase(hw, sup.life.active_windows))
    return out


def replies_by_phase(hw: dict, windows: list) -> dict:
    """The simulated controller's late and missing replies split by when their packet was sent: while the
    stack was ``active`` (the task), before its first activation, and after (its stop, or between stretches)."""
    out = {}
    for name, key in (("late", "late_reply_sent_ns"), ("missing", "missing_reply_sent_ns")):
        t = np.asarray(hw.get(key) or [], dtype=np.int64)
        during = np.zeros(t.size, dtype=bool)
        for start, end in windows:
            during |= (t >= start) & (t < (end if end is not None else np.iinfo(np.int64).max))
        before = t < windows[0][0] if windows else np.ones(t.size, dtype=bool)
        out[f"replies_{name}_during_task"] = int(during.sum())
        out[f"replies_{name}_before_activation"] = int(before.sum())
        out[f"replies_{name}_after"] = int((~during & ~before).sum())
    return out


def json_safe(v):
    if isinstance(v, dict):
        return {k: json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [json_safe(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    return v


#: per-process series kept out of the summary (they are in the logs or the figure)
LONG_FIELDS = ("truth", "late_reply_seqs", "event")


def write_run_report(sup, finals: dict) -> bool:
    """``summary.json`` and the figure into the run's folder; returns whether the run is stable."""
    log = run_log(sup, finals)
    entry = summarise(log)
    entry["figure"] = "force_moment.png"
    entry["end_reason"] = finals.get("control", {}).get("end_reason")
    summary = {"experiments": [entry], "config": sup.config_path, "timing": _timing(finals, sup),
               "errors": sup.errors, "processes": {k: {kk: vv for kk, vv in v.items() if kk not in LONG_FIELDS}
                                                   for k, v in finals.items()}}
    (sup.out / "summary.json").write_text(json.dumps(json_safe(summary), indent=2))
    if log.t.size:
        plot_force_moment(log, sup.out / entry["figure"])
    _print_table(entry, summary["timing"])
    return bool(entry["stable"])


def _print_table(e: dict, timing: dict) -> None:
    import sys

    ss = e["steady_state"]
    c = timing.get("control", {})
    lat = c.get("lateness_us", {}) or {}
    task = (c.get("phases") or {}).get("during_task") or {}
    tl = task.get("lateness_us") or {}
    during = (f"; during the task p50/p99/max {tl.get('p50')}/{tl.get('p99')}/{tl.get('max')} µs, late "
              f"{task.get('late_pct')} %, skipped {task.get('skipped')}" if task else "")
    print(f"{e['scenario']}: stable={e['stable']} force {ss['force_normal_N']:.2f} N (expected "
          f"{ss['force_expected_N']:.2f}, error {ss['force_error_N']:+.2f}, p-p {ss['force_ripple_pp_N']:.2f}); "
          f"control lateness p50/p99/max {lat.get('p50')}/{lat.get('p99')}/{lat.get('max')} µs, late "
          f"{c.get('late_pct')} %, skipped {c.get('skipped')} (states that waited past a period behind a slow "
          f"step){during}; {e['unstable_reason']}", file=sys.stderr)
