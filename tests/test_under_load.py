"""`pbvic run` with the CPU loaded: `stress-ng` on every core for 30 s during the shortened press on the
simulated cell (deploy/config/sim-realtime-features.toml). A robot PC runs other things too: the run either
completes within its force bound or stops with the reason named, and in either case no command the arm got
stepped beyond the safety supervisor's per-cycle limit - also when the loop resumed after a stall.

`stress-ng` is a Debian package (.ci/run installs it)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from pbvic.control.safety import SafetyParams
from pbvic.runtime.processes.run_recording import read_run_recording
from pbvic.runtime.service.commands import NotAccepted, send_command
from pbvic.wire.bus import BusError, ZenohBus
from pbvic.wire.zenoh_config import free_tcp_port

from conftest import press_scenario, sim_env

ROOT = Path(__file__).resolve().parents[1]
FORCE_BOUND_N = 1.0  # the unloaded run's bound (tests/test_run.py)


def _deployment(tmp: Path, config: str) -> tuple[Path, str]:
    (tmp / "scenario.toml").write_text(press_scenario("run_press"))
    text = (ROOT / "deploy/config" / config).read_text()
    text = text.replace('scenario = "../../pbvic/scenarios/paper.toml"', 'scenario = "scenario.toml"')
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    text = text.replace('listen = ["tcp/127.0.0.1:7447"]', f'listen = ["{endpoint}"]')
    assert endpoint in text
    path = tmp / "deployment.toml"
    path.write_text(text)
    return path, endpoint


def _monitor_burst(endpoint: str, seconds: float, counts: dict) -> None:
    """A monitor that subscribes to everything and asks for the status back to back."""
    try:
        with ZenohBus("sim", connect=[endpoint], mode="client", connect_timeout_s=10.0) as bus:
            everything = bus.queue("**", 4096)
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                try:
                    send_command(bus, "status", timeout_s=1.0)
                    counts["answered"] += 1
                except (NotAccepted, BusError):
                    counts["unanswered"] += 1
                counts["samples"] += len(everything.drain())
    except BusError as exc:
        counts["error"] = str(exc)


@pytest.mark.parametrize("config", ["sim-realtime-features.toml", "sim-realtime.toml"])
def test_pbvic_run_under_cpu_load_completes_or_stops_safely_without_a_command_step(config, tmp_path):
    stress = shutil.which("stress-ng")
    assert stress, "stress-ng is not installed (Debian: apt-get install stress-ng; .ci/run does)"
    out = tmp_path / "out"
    deployment, endpoint = _deployment(tmp_path, config)
    run = subprocess.Popen([sys.executable, "-m", "pbvic.cli", "run", "--config", str(deployment),
                            "--duration", "40", "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                           text=True, cwd=ROOT, env=sim_env())
    burst = {"answered": 0, "unanswered": 0, "samples": 0}
    try:
        deadline = time.monotonic() + 120.0
        while not (out / "processes.json").exists() and run.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)  # the control loop runs (the supervisor writes it after the first status)
        monitor = threading.Thread(target=_monitor_burst, args=(endpoint, 10.0, burst), daemon=True)
        monitor.start()
        load = subprocess.run([stress, "--cpu", "0", "--timeout", "30s", "--quiet"], capture_output=True, text=True,
                              timeout=90)
        assert load.returncode == 0, load.stderr
        monitor.join(30.0)
        _, stderr = run.communicate(timeout=300)
    finally:
        if run.poll() is None:
            run.kill()
            run.communicate()
    assert "Traceback" not in stderr, stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    (e,) = s["experiments"]
    if run.returncode == 0:  # completed: within the bound
        assert e["stable"], e["unstable_reason"]
        assert abs(e["steady_state"]["force_error_N"]) <= FORCE_BOUND_N, e["steady_state"]
        outcome = f"completed, force error {e['steady_state']['force_error_N']:+.2f} N"
    else:  # stopped: with the reason named (in the summary and on stderr)
        reason = e["unstable_reason"] or "; ".join(s.get("errors", []))
        assert reason and reason in stderr, (reason, stderr[-2000:])
        outcome = f"stopped (exit {run.returncode}): {reason}"
    # every command the arm got, step by step: never beyond the supervisor's per-cycle limit
    rec = read_run_recording(out / "run.mcap")
    sent = [c for c in rec.command if c is not None]
    assert len(sent) > 1000
    steps = np.abs(np.diff(np.array(sent), axis=0)).max(axis=1)
    limit = SafetyParams().command_step_limit
    assert steps.max() <= limit * (1 + 1e-9), (steps.max(), limit)
    c, hw = s["timing"]["control"], s["timing"]["hardware"]
    assert "error" not in burst and burst["answered"] > 0, burst
    print(f"\nFIGURES under load ({config}; stress-ng --cpu 0, 30 s of the 40 s run; monitor burst: "
          f"{burst['answered']} status queries answered, {burst['unanswered']} not, {burst['samples']} samples "
          f"received): {outcome}; control late "
          f"{c['late_pct']:.2f} %, lateness p99/max {c['lateness_us']['p99']}/{c['lateness_us']['max']:.0f} us; "
          f"replies late/missing at the controller during the task {hw['replies_late_during_task']}/"
          f"{hw['replies_missing_during_task']} (before activation {hw['replies_late_before_activation']}/"
          f"{hw['replies_missing_before_activation']}, after the stop {hw['replies_late_after']}/"
          f"{hw['replies_missing_after']}); largest command step {steps.max():.5f} rad (limit {limit})")
