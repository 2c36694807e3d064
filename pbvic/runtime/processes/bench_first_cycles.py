"""Benchmark of a fresh process's first 1000 control cycles: does the compiled tick add a pause at the start?

Each mode (compiled kernels, the Python reference) runs in a process of its own, started cold as the control
process is: import, build the stack (the controller loads its compiled kernels from numba's cache there,
before any arm would be connected), then the 1 ms :class:`~pbvic.runtime.processes.scheduler.PeriodicLoop`
runs the real session step on the simulated cell's devices, the world stepped in the same cycle. Reported:
the loop's lateness over those cycles, the first step's duration, the steps' p50/p99/max, and how long the
build took (the kernels' load included).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

__all__ = ["bench_first_cycles"]

#: a short press scenario: the approach starts within the first second (the tick's every branch runs early)
SCENARIO = {"name": "first_cycles", "seed": 3, "camera": {"render": False},
            "task": {"start_height_m": 0.01, "depth_m": 0.01, "settle_s": 0.1, "retract": False}}


def _child(cycles: int) -> dict:
    t0 = time.perf_counter()
    from pbvic.config import parse_scenario
    from pbvic.runtime.lockstep import build_experiment
    from pbvic.runtime.processes.scheduler import PeriodicLoop

    t_import = time.perf_counter()
    ex = build_experiment(parse_scenario(SCENARIO), render=False)
    t_built = time.perf_counter()
    arm, ft, cam = ex.devices
    world, control, est = ex.world, ex.control, ex.estimation_session
    steps = []
    perf = time.perf_counter_ns

    def cycle(k: int, t_ns: int) -> None:
        frame = cam.read()
        if frame.seq != est.task.last_frame_seq:
            control.link.flush(frame.t_ns)
            est.step(frame)
        js, ws = arm.read(), ft.read()
        s0 = perf()
        cmd = control.step(js, ws, k * 1e-3)
        steps.append(perf() - s0)
        if cmd is not None:
            arm.write(cmd)
        world.step()

    stats = PeriodicLoop(1e-3).run(cycle, max_cycles=cycles)
    s = stats.snapshot()
    from pbvic.stats import percentiles

    return {"clik": type(control.controller.clik).__name__, "import_s": t_import - t0, "build_s": t_built - t_import,
            "first_step_us": steps[0] / 1e3, "step_us": percentiles(steps, (50, 99), scale=1e-3, with_max=True),
            "lateness_us": {k: s["lateness_us"][k] for k in ("p50", "p99", "max")}, "late_pct": s["late_pct"],
            "cycles": s["cycles"], "skipped": s.get("skipped", 0)}


def bench_first_cycles(cycles: int = 1000) -> dict:
    """``first_cycles`` (compiled) with ``reference`` beside it, each from a cold process."""
    out = {}
    for mode, env in (("compiled", "1"), ("reference", "0")):
        r = subprocess.run([sys.executable, "-m", __name__, str(cycles)], capture_output=True, text=True,
                           env={**os.environ, "PBVIC_COMPILED": env, "MUJOCO_GL": "egl"}, timeout=600)
        if r.returncode != 0:
            raise RuntimeError(f"first-cycles child ({mode}) failed: {r.stderr.strip()[-400:]}")
        out[mode] = json.loads(r.stdout.strip().splitlines()[-1])
    return {"first_cycles": {**out["compiled"], "reference": out["reference"], "cycles": cycles}}


if __name__ == "__main__":
    print(json.dumps(_child(int(sys.argv[1]) if len(sys.argv) > 1 else 1000)))
