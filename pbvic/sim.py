"""`pbvic sim`: run scenarios in the lockstep MuJoCo simulation and write summary, plots and recordings.

With no scenario it runs the paper's two experiments (vision only; vision + force + joint) on the paper
scenario and writes ``fig4_vision_only.png`` and ``fig5_fusion.png`` like the paper's Fig. 4 and 5.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

from pbvic.config import Scenario, default_scenario_path, load_scenario, scenario_dir

__all__ = ["main", "scenario_dir", "default_scenario_path"]


def _figure_name(scenario: str, exp_name: str, measurements: list[str], default_run: bool) -> str:
    if default_run:
        return "fig4_vision_only.png" if measurements == ["vision"] else "fig5_fusion.png"
    return f"{scenario}__{exp_name}_force_moment.png"


def main(args) -> int:
    paths = [Path(p) for p in args.scenarios] or [default_scenario_path()]
    default_run = not args.scenarios
    # Validate every file before the first run: a typo in the last scenario must not cost the first one's time.
    scenarios: list[Scenario] = [load_scenario(p) for p in paths]

    from pbvic.report import plot_estimate_errors, plot_force_moment, summarise
    from pbvic.runtime.lockstep import check_scenario, run_experiment  # imports MuJoCo: after the configs are valid
    from pbvic.telemetry.recording import Recorder

    for p, s in zip(paths, scenarios):  # reach and view in the simulated cell, also before the first run
        for warning in check_scenario(s, str(p)):  # a moving object out of view later in the run: said, not refused
            print(f"{p}: warning: {warning}", file=sys.stderr)

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    runs = [(s, name, exp) for s in scenarios for name, exp in s.experiment_list()]
    render = not args.no_render
    summary = {"experiments": [], "render": render, "scenarios": [str(p) for p in paths]}
    logs = []
    t_start = time.perf_counter()
    with Recorder(out / "recording.mcap", {"scenarios": ",".join(str(p) for p in paths), "render": render}) as rec:
        for i, (scn, name, exp) in enumerate(runs):
            label = f"[{i + 1}/{len(runs)}] {scn.name}/{name}"
            log = run_experiment(
                exp,
                name=name,
                render=render,
                duration_s=args.duration,
                recorder=rec,
                topic_prefix=f"{scn.name}/{name}",
                progress=None if args.no_progress else label,
            )
            entry = summarise(log)
            entry["figure"] = _figure_name(scn.name, name, log.measurements, default_run)
            summary["experiments"].append(entry)
            logs.append(log)
            plot_force_moment(log, out / entry["figure"])
    plot_estimate_errors(logs, out / "estimate_error.png")
    summary["total_wall_time_s"] = time.perf_counter() - t_start
    (out / "summary.json").write_text(json.dumps(summary, indent=2))

    print(_table(summary["experiments"]))
    print(f"wrote {out / 'summary.json'}, figures and {out / 'recording.mcap'} "
          f"in {summary['total_wall_time_s']:.0f} s", file=sys.stderr)
    return 0 if all(e["stable"] for e in summary["experiments"]) else 1


def _table(entries: list[dict]) -> str:
    head = (f"{'experiment':<34}{'measurements':<22}{'stable':>7}{'F_n [N]':>9}{'F_exp':>8}{'err':>7}{'p-p':>6}"
            f"{'|m| [Nm]':>10}{'offset [mm]':>12}{'normal [°]':>11}{'v [mm/s]':>9}{'ω [°/s]':>8}{'hold at [s]':>12}"
            f"{'RTF':>6}")
    rows = [head, "-" * len(head)]
    for e in entries:
        ss, est = e["steady_state"], e["estimate"]
        rows.append(
            f"{e['scenario'] + '/' + e['name']:<34}{'+'.join(e['measurements']):<22}{str(e['stable']):>7}"
            f"{ss['force_normal_N']:>9.2f}{ss['force_expected_N']:>8.2f}{ss['force_error_N']:>7.2f}"
            f"{ss['force_ripple_pp_N']:>6.2f}{ss['moment_norm_Nm']:>10.4f}{est['surface_offset_error_mm']:>12.2f}"
            f"{est['normal_error_deg']:>11.3f}{est.get('velocity_error_mm_per_s', math.nan):>9.2f}"
            f"{est.get('angular_velocity_error_deg_per_s', math.nan):>8.3f}{_hold_at(e):>12}"
            f"{e['real_time_factor']:>6.1f}"
        )
    for e in entries:  # what the safety supervisor did, where it did anything
        sf = e.get("safety") or {}
        clamps = {k: v for k, v in sf.get("clamps", {}).items() if v}
        if sf.get("trip") or clamps:
            trip = sf.get("trip")
            what = (f"tripped at t = {trip['t_s']:.3f} s: {trip['detail']} ({trip['action']}, {trip['pose']} pose)"
                    if trip else "no trip")
            rows.append(f"safety {e['scenario']}/{e['name']}: {what}" + (f"; clamped {clamps}" if clamps else ""))
    return "\n".join(rows)


def _hold_at(entry: dict) -> str:
    t = entry.get("hold_start_s")
    return "never" if t is None else f"{t:.2f}"
