"""`pbvic sweep`: run a sweep file's campaign, continue it, report on it, or replay one of its runs."""

from __future__ import annotations

import json
import math
import os
import sys
from pathlib import Path

from pbvic.config import ConfigError

__all__ = ["add_parser", "main"]


def add_parser(sub) -> None:
    sw = sub.add_parser(
        "sweep", help="Monte-Carlo campaign: many lockstep runs over distributions of scenario keys, and a report",
        description="Run SWEEP.toml's runs (a process pool here, or a Ray cluster), stream each result to "
                    "OUT/results.jsonl, write OUT/report.json, report.md and figures. Exit 0 when every run "
                    "finished (whatever its outcome), 1 when a run crashed or Ray did not answer, 2 on a "
                    "configuration error.")
    sw.add_argument("sweep", nargs="?", metavar="SWEEP.toml", help="the sweep file (pbvic/sweeps/ ships two)")
    sw.add_argument("--runs", type=int, default=None, help="number of runs (default: the file's runs)")
    sw.add_argument("--workers", type=int, default=None, help="local worker processes (default: the core count)")
    sw.add_argument("--ray", default=None, metavar="auto|HOST:PORT",
                    help="run on an existing Ray cluster instead (needs the 'ray' extra)")
    sw.add_argument("--out", default=None, help="output folder (default: out-sweep/<name>)")
    sw.add_argument("--resume", action="store_true", help="continue the sweep in --out: skip its finished runs")
    sw.add_argument("--no-progress", action="store_true", help="no progress bar")
    sw.add_argument("--replay", nargs=2, metavar=("DIR", "RUN"),
                    help="run RUN of the sweep in DIR again and compare it with its recorded result")
    sw.set_defaults(func=main)


def main(args) -> int:
    if not os.environ.get("DISPLAY"):
        os.environ.setdefault("MUJOCO_GL", "egl")
    if args.replay:
        if args.sweep is not None:
            raise ConfigError("--replay DIR RUN takes no sweep file: the folder holds its sweep")
        return _replay(Path(args.replay[0]), args.replay[1])
    if args.sweep is None:
        raise ConfigError("pbvic sweep: give a sweep file (e.g. pbvic/sweeps/calibration.toml) or --replay DIR RUN")
    for name in ("runs", "workers"):
        v = getattr(args, name)
        if v is not None and v < 1:
            raise ConfigError(f"--{name}: expected a positive number, got {v}")
    if args.ray is not None and args.workers is not None:
        raise ConfigError("--workers is for the local pool; a Ray cluster runs as many runs as it has CPUs")
    from .campaign import run_sweep
    from .ray_pool import RayUnavailable  # imports without ray
    from .report import write_report
    from .spec import load_sweep

    sweep = load_sweep(args.sweep)
    out = Path(args.out or f"out-sweep/{sweep.spec.name}")
    try:
        results = run_sweep(sweep, out, runs=args.runs, workers=args.workers, ray_address=args.ray,
                            resume=args.resume, progress=not args.no_progress)
    except RayUnavailable as exc:
        print(f"pbvic sweep: {exc}", file=sys.stderr)
        return 1
    wall = json.loads((out / "last_invocation.json").read_text())["wall_time_s"]
    rep = write_report(sweep.to_dict(), results, out, wall)
    lo, hi = rep["success_rate_ci95"]
    print(f"{rep['successes']}/{rep['runs']} runs succeeded ({100 * rep['success_rate']:.1f} %, 95 % CI "
          f"{100 * lo:.1f}–{100 * hi:.1f} %); force error p50 {_f(rep['force_error_N'].get('p50'))} N, "
          f"|error| p95 {_f(rep['force_error_N'].get('abs_p95'))} N; {wall:.0f} s")
    for kind, count in rep["failures"].items():
        print(f"  {count} × {kind}")
    print(f"wrote {out / 'report.md'}, report.json and figures", file=sys.stderr)
    return 1 if rep["status"].get("crashed") else 0


def _f(v) -> str:
    return "nan" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:+.3f}"


def _replay(d: Path, run: str) -> int:
    from .campaign import SweepDir, read_results
    from .runner import OUTCOME_KEYS, job_for, run_job
    from .spec import Sweep, draw_run

    sd = SweepDir(d)
    if not sd.sweep.exists():
        raise ConfigError(f"--replay {d}: no sweep.json there (not a pbvic sweep output folder)")
    try:
        index = int(run)
    except ValueError:
        raise ConfigError(f"--replay {d} {run}: RUN is a run's index (a number)") from None
    recorded = read_results(sd.results).get(index)
    if recorded is None:
        raise ConfigError(f"--replay {d} {run}: run {index} has no recorded result in {sd.results}")
    sweep = Sweep.from_dict(json.loads(sd.sweep.read_text(encoding="utf-8")))
    again = run_job(job_for(draw_run(sweep, index), sweep))
    diffs = [k for k in OUTCOME_KEYS if not _same(recorded.get(k), again.get(k))]
    for k in ("success", "force_error_N", "offset_error_mm", "normal_error_deg", "reason"):
        print(f"{k:<18} recorded {recorded.get(k)!r:<28} replayed {again.get(k)!r}")
    if diffs:
        print(f"run {index}: differs in {', '.join(diffs)}", file=sys.stderr)
        return 1
    print(f"run {index}: reproduced exactly ({len(OUTCOME_KEYS)} outcome figures)", file=sys.stderr)
    return 0


def _same(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b
