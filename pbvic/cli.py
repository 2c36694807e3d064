"""The `pbvic` command."""

from __future__ import annotations

import argparse
import os
import sys

from pbvic.calibration import CalibrationError
from pbvic.config import ConfigError


def _cmd_bench(args) -> int:
    from pbvic import bench

    return bench.main(quick=args.quick, only=args.only)


def _cmd_sim(args) -> int:
    if not os.environ.get("DISPLAY"):
        os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen rendering on a machine without a screen
    from pbvic.sim import main as sim_main

    return sim_main(args)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="pbvic", description="Position-based visual impedance control.")
    sub = p.add_subparsers(dest="command", required=True)

    b = sub.add_parser("bench", help="measure the hot paths; prints one JSON document")
    b.add_argument("--quick", action="store_true", help="fewer repetitions (a smoke run, noisier figures)")
    b.add_argument("--only", nargs="+", metavar="NAME", help="run only these benchmarks (JSON key or module)")
    b.set_defaults(func=_cmd_bench)

    s = sub.add_parser("sim", help="run scenarios in the MuJoCo simulation (default: the paper's experiments)")
    s.add_argument("scenarios", nargs="*", metavar="SCENARIO.toml")
    s.add_argument("--out", default="out", help="output folder (default: out/)")
    s.add_argument("--no-render", action="store_true", help="feature-level camera instead of rendered images")
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    s.add_argument("--duration", type=float, default=None, help="override the simulated time of every run [s]")
    s.set_defaults(func=_cmd_sim)

    from pbvic.calibration.cli import add_parser as add_calibrate

    add_calibrate(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.command == "calibrate" and not os.environ.get("DISPLAY"):
        os.environ.setdefault("MUJOCO_GL", "egl")  # the simulated cell renders offscreen
    try:
        return int(args.func(args) or 0)
    except CalibrationError as exc:
        print(f"pbvic: calibration refused\n{exc}", file=sys.stderr)
        return 2
    except ConfigError as exc:
        print(f"pbvic: configuration error\n{exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
