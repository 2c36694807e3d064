"""One run of a sweep: a plain function of plain data, so a process pool or a Ray worker can run it.

``run_job`` never raises: an invalid draw, a scenario the cell cannot serve and a crash each come back as a
result with their error, so the sweep goes on and keeps what went wrong beside the run's seed.
"""

from __future__ import annotations

import math
import os
import time
import traceback

__all__ = ["OUTCOME_KEYS", "empty_result", "job_for", "outcome_fields", "run_job"]

#: the result keys a replay must reproduce exactly (wall-clock figures excluded)
OUTCOME_KEYS = ("status", "success", "stable", "reason", "force_N", "force_expected_N", "force_error_N",
                "force_ripple_pp_N", "moment_norm_Nm", "peak_force_N", "offset_error_mm", "normal_error_deg",
                "position_error_mm", "rotation_error_deg", "hold_start_s", "sim_time_s", "init_failures",
                "safety_trips")


def job_for(draw, sweep) -> dict:
    """The job of one drawn run: everything a worker needs, as JSON-able data (the scenario travels with it)."""
    return {"index": draw.index, "seed": draw.seed, "values": draw.values, "scenario": draw.scenario,
            "render": bool(sweep.spec.render), "force_error_bound_N": float(sweep.spec.force_error_bound_N)}


def run_job(job: dict) -> dict:
    """Run one job's lockstep simulation and return its result (see :data:`OUTCOME_KEYS`)."""
    os.environ.setdefault("MUJOCO_GL", "egl")  # a rendered sweep renders offscreen in every worker
    from pbvic.config import ConfigError, parse_scenario

    result = {"index": job["index"], "seed": job["seed"], "values": job["values"]}
    wall0 = time.perf_counter()
    try:
        scn = parse_scenario(job["scenario"], f"run {job['index']}")
        from pbvic.runtime.lockstep import check_scenario, run_experiment

        check_scenario(scn, f"run {job['index']}")
    except ConfigError as exc:  # the draw made a scenario that cannot run (out of reach, out of view, a bad value)
        result.update(empty_result("invalid"), reason=f"invalid scenario: {exc}")
        result["wall_time_s"] = time.perf_counter() - wall0
        return result
    try:
        from pbvic.report import summarise

        log = run_experiment(scn, name=scn.name, render=job["render"])
        result.update(outcome_fields(summarise(log), job["force_error_bound_N"]))
    except Exception as exc:  # noqa: BLE001 - kept with the run's seed; the sweep goes on
        result.update(empty_result("crashed"), reason=f"crashed: {type(exc).__name__}: {exc}",
                      error=traceback.format_exc(limit=20))
    result["wall_time_s"] = time.perf_counter() - wall0
    return result


def outcome_fields(entry: dict, bound_N: float) -> dict:
    """The result fields of a run from its ``summary.json`` entry (:func:`pbvic.report.summarise`)."""
    ss, est = entry["steady_state"], entry["estimate"]
    err = ss["force_error_N"]
    stable = bool(entry["stable"])
    success = stable and math.isfinite(err) and abs(err) <= bound_N
    reason = entry["unstable_reason"]
    if stable and not success:
        reason = f"force error beyond the bound (|error| > {bound_N:g} N)"
    safety = entry.get("safety") or {}
    return {
        "status": "ok", "success": success, "stable": stable, "reason": reason,
        "force_N": ss["force_normal_N"], "force_expected_N": ss["force_expected_N"], "force_error_N": err,
        "force_ripple_pp_N": ss["force_ripple_pp_N"], "moment_norm_Nm": ss["moment_norm_Nm"],
        "peak_force_N": entry["peak_force_N"],
        "offset_error_mm": est["surface_offset_error_mm"], "normal_error_deg": est["normal_error_deg"],
        "position_error_mm": est["position_error_mm"], "rotation_error_deg": est["rotation_error_deg"],
        "hold_start_s": entry.get("hold_start_s"), "sim_time_s": entry["sim_time_s"],
        "init_failures": entry.get("estimator", {}).get("init_failures", 0),
        "safety_trips": int(safety.get("trips", 0)),
    }


def empty_result(status: str) -> dict:
    nan = float("nan")
    out = {k: nan for k in OUTCOME_KEYS}
    out.update(status=status, success=False, stable=False, hold_start_s=None, init_failures=0, safety_trips=0)
    return out
