"""Benchmark of the deployment runtime: ``exposure_to_command_ms``, from a camera frame's exposure to the
first joint command the control process computes with its estimate, in the sim-realtime set-up
(deploy/config/sim-realtime-features.toml: the simulated cell on loopback, the real drivers, the control and
estimation processes over Zenoh), on a shortened press so that a run takes ~15 s.

It includes the camera node's publication, Zenoh, the landmark association and the EKF step, the estimate's
way back over Zenoh, and the wait of the estimate for the next control tick (≤ 1 ms)."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path
from pbvic import SOURCE_ROOT

__all__ = ["bench_exposure_to_command"]

ROOT = SOURCE_ROOT
SCENARIO = """name = "bench_press"
seed = 5
[task]
start_height_m = 0.02
depth_m = 0.02
cruise_speed_m_per_s = 0.02
acceleration_m_per_s2 = 0.05
hold_s = 1.0
retract = false
settle_s = 0.3
"""


def bench_exposure_to_command(quick: bool = False) -> dict:
    from pbvic.runtime.processes.supervisor import run_deployment
    from pbvic.wire.zenoh_config import free_tcp_port

    with tempfile.TemporaryDirectory(prefix="pbvic-bench-run-") as d:
        d = Path(d)
        (d / "scenario.toml").write_text(SCENARIO)
        text = (ROOT / "deploy/config/sim-realtime-features.toml").read_text()
        text = text.replace('scenario = "../../pbvic/scenarios/paper.toml"', 'scenario = "scenario.toml"')
        text = text.replace('listen = ["tcp/127.0.0.1:7447"]', f'listen = ["tcp/127.0.0.1:{free_tcp_port()}"]')
        (d / "deployment.toml").write_text(text)
        rc = run_deployment(d / "deployment.toml", 8.0 if quick else 20.0, d / "out")
        s = json.loads((d / "out" / "summary.json").read_text())
    c = s["processes"].get("control", {})
    t = s["timing"]
    return {"exposure_to_command_ms": c.get("exposure_to_command_ms"),
            "exposure_to_command_info": {"exit_status": rc, "stable": s["experiments"][0]["stable"],
                                         "control_lateness_us": t["control"].get("lateness_us"),
                                         "control_late_pct": t["control"].get("late_pct"),
                                         "estimation_compute_us": t["estimation"].get("compute_us"),
                                         "fifo": t["fifo"]}}
