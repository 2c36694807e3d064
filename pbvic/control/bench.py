"""Benchmark of the whole 1 ms control tick (``Controller.step``) on the shipped 6-DOF arm, and of the
safety supervisor's step that follows it (``SafetySupervisor.step``).

Contact-like conditions: the planner is in its hold phase against a plane, the F/T sample carries the tool
weight plus a ≈ 50 N contact force, the joints follow the command (ideal servo). Only ``step`` is timed
(``time.perf_counter_ns``), not the construction of the samples, which is the drivers' work. The garbage
collector is disabled during the loop, as in the real-time task.
"""

from __future__ import annotations

import gc
import math
import time

import numpy as np

from pbvic.control.controller import Controller, ControllerConfig
from pbvic.stats import percentiles
from pbvic.control.impedance import ImpedanceParams
from pbvic.control.planner import PlannerParams
from pbvic.control.safety import SafetySupervisor
from pbvic.kinematics import Kinematics
from pbvic.spatial import quat_exp
from pbvic.types import JointState, Status, WrenchSample, frozen_array

__all__ = ["bench_control_step", "bench_safety_step"]

_Q0 = np.array([0.0, 0.3, -0.2, 0.0, 1.47, math.pi])


def _setup(compiled: bool | None = None):
    kin = Kinematics()
    p_tip, _ = kin.tip_pose(_Q0)
    # the tip is 5 cm above the approach end: a short approach, then a long hold in contact
    o = p_tip - np.array([0.0, 0.0, 0.0])
    q_o = quat_exp([0.001, -0.002, 0.003])  # the stick already points (almost) into the surface
    cfg = ControllerConfig(
        impedance=ImpedanceParams(D_p=1900.0),
        # a 1 mm approach (63 ms), 50 ms for the (constant) force to settle, then the hold for the rest of the run
        planner=PlannerParams(p_i_o=(0, 0, 0.0), p_f_o=(0, 0, -0.001), v_c=0.05, a_c=1.0, t_hold=1e6, goto=False,
                              settle_window=0.05),
        compiled=compiled,
    )
    ctl = Controller(cfg, kinematics=kin)
    return ctl, kin, o, q_o


def python_ref_us(n: int = 20000) -> float:
    """Speed of this interpreter right now: best of 5 × ``n`` calls of ``sum(range(100))`` [µs per call]."""
    best = float("inf")
    for _ in range(5):
        t0 = time.perf_counter_ns()
        for _ in range(n):
            sum(range(100))
        best = min(best, (time.perf_counter_ns() - t0) / n / 1000.0)
    return best


def bench_control_step(reps: int = 2000, warmup: int = 200) -> dict:
    """Percentiles [µs] of ``Controller.step``: ``{"p50", "p90", "p99", "max", "mean", "reps", "cpu_p50",
    "cpu_p99", "python_ref_us", "phase", "in_contact", "clik"}`` (wall-clock figures from ``perf_counter_ns``)
    with the CLIK the tick uses (compiled where numba serves), and ``"reference"``: the same figures with the
    Python reference CLIK, measured in the same run; ``"p50_per_python_ref"``: p50 / python_ref_us."""
    return _beside_reference(reps, warmup, safety=False, extra="clik")


def _beside_reference(reps: int, warmup: int, safety: bool, extra: str) -> dict:
    """The compiled figures with ``"reference"`` (the Python path's, the same run) and both p50 ratios."""
    out = _bench(reps, warmup, safety=safety)
    ref = _bench(reps, warmup, safety=safety, compiled=False)
    out["reference"] = {k: ref[k] for k in ("p50", "p90", "p99", "max", extra)}
    out["p50_per_python_ref"] = out["p50"] / out["python_ref_us"]
    out["reference"]["p50_per_python_ref"] = ref["p50"] / ref["python_ref_us"]
    return out


def bench_safety_step(reps: int = 2000, warmup: int = 200) -> dict:
    """The same figures for ``SafetySupervisor.step`` after each ``Controller.step`` of the same run (all
    its checks on the controller's proposal, which it passes through), plus its ``clamps``, ``state`` and
    ``compiled`` (the common tick's kernel in use), and ``"reference"``: the Python supervisor (and tick) in the
    same run; ``"p50_per_python_ref"`` as for the tick."""
    return _beside_reference(reps, warmup, safety=True, extra="compiled")


def _bench(reps: int, warmup: int, safety: bool, compiled: bool | None = None) -> dict:
    reps, warmup = int(reps), int(warmup)
    if reps < 1 or warmup < 0:
        raise ValueError(f"reps, warmup: expected reps ≥ 1 and warmup ≥ 0, got {reps}, {warmup}")
    ref_before = python_ref_us()
    ctl, kin, o, q_o = _setup(compiled)
    sup = SafetySupervisor(kinematics=Kinematics(model=kin.model), compiled=compiled) if safety else None
    sense = Kinematics(model=kin.model)
    est = (o, q_o)
    g = np.array([0.0, 0.0, -9.81])
    q = _Q0.copy()
    times = np.empty(reps, dtype=np.int64)
    cpu = np.empty(reps, dtype=np.int64)
    t_ns = 0
    gc_was = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        for k in range(warmup + reps):
            # the world: tool weight + 50 N contact (along the surface normal) in the sensor frame
            sense.update_poses(q)
            R_s = sense.R_sensor
            f_c = np.array([0.3, -0.2, 50.0])
            force = R_s.T @ (0.6 * g + f_c)
            # plus a small residual moment (misaligned normal): exercises the rotational impedance too
            torque = (np.cross([0.0, 0.0, 0.07], 0.6 * R_s.T @ g) + np.cross([0.0, 0.0, 0.15], R_s.T @ f_c)
                      + [0.02, -0.01, 0.005])
            js = JointState(t_ns, k, Status.OK, frozen_array(q))
            ws = WrenchSample(t_ns, k, Status.OK, frozen_array(force), frozen_array(torque))
            t = k * 1e-3
            if sup is None:
                c0 = time.thread_time_ns()
                t0 = time.perf_counter_ns()
                q_cmd = ctl.step(t, js, ws, est)
                t1 = time.perf_counter_ns()
                c1 = time.thread_time_ns()
            else:
                q_prop = ctl.step(t, js, ws, est)
                c0 = time.thread_time_ns()
                t0 = time.perf_counter_ns()
                q_cmd = sup.step(t_ns, js, ws, q_prop, ctl.status)
                t1 = time.perf_counter_ns()
                c1 = time.thread_time_ns()
            if k == warmup and sup is not None:
                # the bench's contact force starts as a step: the first ticks' accelerations are the bench's
                clamps0 = sum(sup.status.clamps.values())
            if k >= warmup:
                times[k - warmup] = t1 - t0
                cpu[k - warmup] = c1 - c0
            q = q_cmd
            t_ns += 1_000_000
    finally:
        if gc_was:
            gc.enable()
    if sum(ctl.status.holds.values()):
        raise RuntimeError(f"bench: the controller held ({ctl.status.holds}); the figures would be wrong")
    clamps = sum(sup.status.clamps.values()) - clamps0 if sup is not None else 0
    if sup is not None and (sup.status.state != "active" or clamps or sup.status.tripped):
        raise RuntimeError(f"bench: the supervisor did not pass the commands through ({sup.status.snapshot()})")
    us = times / 1000.0
    cpu_us = cpu / 1000.0
    extra = {} if sup is None else {"state": sup.status.state, "clamps": clamps, "compiled": sup.compiled}
    return {
        **percentiles(us, (50, 90, 99), with_max=True, with_n=False),
        "mean": float(us.mean()),
        "reps": reps,
        # thread CPU time of the same calls: excludes preemption by other processes on the shared cores
        **percentiles(cpu_us, prefix="cpu_", with_n=False),
        # speed reference of this interpreter right now (sum(range(100)), µs; ≈ 0.6–0.8 on an idle modern
        # core), so figures taken under load can be compared
        "python_ref_us": min(ref_before, python_ref_us()),
        "phase": ctl.status.phase,
        "in_contact": bool(ctl.status.in_contact),
        "clik": type(ctl.clik).__name__,
        **extra,
    }


if __name__ == "__main__":  # pragma: no cover
    import json

    print(json.dumps(bench_control_step(), indent=2))
