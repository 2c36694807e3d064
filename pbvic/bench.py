"""`pbvic bench`: every benchmark figure of the project in one JSON document.

Each entry comes from the module that owns the code it measures; this file only gathers them. Figures are
medians and 99th percentiles over many repetitions after warm-up (the machine has 2 shared cores: compare
figures from the same run, not across runs).
"""

from __future__ import annotations

import importlib
import json
import platform
import sys
import time

import numpy as np

#: (key in the JSON document, module, function, keyword arguments for a full run, for a --quick run)
BENCHMARKS = [
    ("control_step_us", "pbvic.control.bench", "bench_control_step", {"reps": 5000}, {"reps": 300}),
    ("safety_step_us", "pbvic.control.bench", "bench_safety_step", {"reps": 5000}, {"reps": 300}),
    (None, "pbvic.estimation.bench", "bench_ekf_step", {"reps": 2000}, {"reps": 200}),
    ("landmarks_640x480_ms", "pbvic.vision.bench", "bench_landmarks", {"reps": 2000}, {"reps": 100}),
    ("landmarks_first_frame_640x480_ms", "pbvic.vision.bench", "bench_first_frame", {"reps": 2000}, {"reps": 20}),
    (None, "pbvic.bench", "bench_sim", {}, {"quick": True}),
    ("driver_cycle_us", "pbvic.bench", "bench_drivers", {}, {"quick": True}),
    (None, "drivers.bench_frames", "bench_frames", {"seconds": 2.0}, {"seconds": 0.5}),
    (None, "pbvic.wire.bench_bus", "bench_estimate_latency", {}, {"quick": True}),
    (None, "pbvic.runtime.processes.bench_scheduler", "bench_loop_lateness", {"cycles": 5000}, {"cycles": 1000}),
    (None, "pbvic.runtime.processes.bench_run", "bench_exposure_to_command", {}, {"quick": True}),
    (None, "pbvic.runtime.processes.bench_first_cycles", "bench_first_cycles", {"cycles": 1000}, {"cycles": 1000}),
]


def bench_sim(quick: bool = False) -> dict:
    """Real-time factor of the lockstep simulation (the paper's experiment 2: contact, fusion), rendered
    at 640×480 and with the feature-level camera. Each figure is simulated time over wall time of one run
    through approach and contact (the median of 3 runs, 1 when quick)."""
    import os

    os.environ.setdefault("MUJOCO_GL", "egl")
    from pbvic.runtime.lockstep import run_experiment
    from pbvic.config import default_scenario_path
    from pbvic.config import load_scenario

    _, scn = load_scenario(default_scenario_path()).experiment_list()[1]
    seconds, runs = (4.0, 1) if quick else (12.0, 3)
    out = {}
    rtf = [run_experiment(scn, render=True, duration_s=seconds).real_time_factor_measured for _ in range(runs)]
    out["sim_rtf_render"] = float(np.median(rtf))
    # the feature-level run compiled and on the Python references (the tick's and the filter's), interleaved:
    # the two side by side in one run. Each run is scaled by the interpreter's speed measured just before and
    # just after it (the machine's speed drifts over the minute the runs take; one figure at the end missed that)
    from pbvic.control.bench import python_ref_us

    compiled_rtf, reference_rtf, refs, scaled = [], [], [], []
    saved = os.environ.get("PBVIC_COMPILED")
    try:
        for _ in range(runs):
            for value, into in (("1", compiled_rtf), ("0", reference_rtf)):
                os.environ["PBVIC_COMPILED"] = value
                r0 = python_ref_us()
                into.append(run_experiment(scn, render=False, duration_s=seconds).real_time_factor_measured)
                if value == "1":
                    ref_run = 0.5 * (r0 + python_ref_us())
                    refs.append(ref_run)
                    scaled.append(into[-1] * ref_run / 0.63)
    finally:
        if saved is None:
            os.environ.pop("PBVIC_COMPILED", None)
        else:
            os.environ["PBVIC_COMPILED"] = saved
    # the interpreter's speed (see control_step_us): RTF figures of two machines compare through it;
    # at_python_ref_0_63: the compiled runs scaled to the speed the target is stated at (median)
    out["sim_rtf_features"] = float(np.median(compiled_rtf))
    out["sim_rtf_features_reference"] = float(np.median(reference_rtf))
    out["sim_rtf_info"] = {"scenario": "paper/experiment2_fusion", "simulated_s": seconds, "runs": runs,
                           "python_ref_us": float(np.median(refs)),
                           "features_at_python_ref_0_63": float(np.median(scaled)),
                           "features_at_python_ref_0_63_runs": [round(x, 2) for x in scaled]}
    return out


def bench_drivers(quick: bool = False) -> dict:
    """Driver cycle figures, one entry per arm and F/T driver (emulators in other processes)."""
    seconds = 0.5 if quick else 2.0
    out = {}
    for module, func in (("drivers.bench_arm", "bench_arm_drivers"), ("drivers.bench_ft", "bench_ft_drivers")):
        mod = importlib.import_module(module)
        out.update(getattr(mod, func)(seconds=seconds))
    return out


def run(quick: bool = False, only: list[str] | None = None) -> dict:
    doc: dict = {
        "machine": {"python": platform.python_version(), "platform": platform.platform(), "quick": quick},
        "errors": {},
    }
    for key, module, func, kwargs, quick_kwargs in BENCHMARKS:
        name = key or func
        if only and not any(o in (name, func, module) for o in only):
            continue
        t0 = time.perf_counter()
        try:
            result = getattr(importlib.import_module(module), func)(**(quick_kwargs if quick else kwargs))
        except Exception as exc:  # noqa: BLE001 - a failing benchmark is reported, the others still run
            doc["errors"][name] = f"{type(exc).__name__}: {exc}"
            continue
        if key is None:
            doc.update(result)
        else:
            doc[key] = result
        print(f"  {name}: done in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return doc


def table(doc: dict) -> str:
    rows = []

    def walk(prefix, value):
        if isinstance(value, dict) and "p50" in value:
            rows.append(f"{prefix:<40} p50 {value['p50']:>10.2f}   p99 {value['p99']:>10.2f}")
            for k, v in value.items():  # a figure measured beside it (the reference of a compiled step)
                if isinstance(v, dict) and "p50" in v:
                    walk(f"{prefix}.{k}", v)
        elif isinstance(value, dict):
            for k, v in value.items():
                walk(f"{prefix}.{k}" if prefix else k, v)
        elif isinstance(value, (int, float)) and not isinstance(value, bool):
            rows.append(f"{prefix:<40} {value:>14.2f}")

    for k, v in doc.items():
        if k not in ("machine", "errors"):
            walk(k, v)
    for k, v in doc.get("errors", {}).items():
        rows.append(f"{k:<40} FAILED: {v}")
    return "\n".join(rows)


def main(quick: bool = False, only: list[str] | None = None) -> int:
    doc = run(quick=quick, only=only)
    print(table(doc), file=sys.stderr)
    print(json.dumps(doc, indent=2))
    return 1 if doc["errors"] else 0
