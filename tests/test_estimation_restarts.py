"""The estimation process restarted with a backoff, and the run ended with the reason after
``[lifecycle] estimation_failures`` crashes within ``estimation_window_s`` (pbvic/runtime/processes/supervisor.py)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pbvic.wire.zenoh_config import free_tcp_port
from conftest import sim_env

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow


def _deployment(tmp: Path, lifecycle: str) -> Path:
    text = (ROOT / "deploy/config/sim-realtime-features.toml").read_text()
    for old, new in (('scenario = "../../pbvic/scenarios/paper.toml"',
                      f'scenario = "{ROOT / "pbvic/scenarios/paper.toml"}"'),
                     ('listen = ["tcp/127.0.0.1:7447"]', f'listen = ["tcp/127.0.0.1:{free_tcp_port()}"]')):
        assert old in text, old
        text = text.replace(old, new)
    path = tmp / "deployment.toml"
    path.write_text(text + lifecycle)
    return path


def _estimation_pid(out: Path, other_than: int | None, p: subprocess.Popen, log: Path, timeout_s: float) -> int:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            pid = json.loads((out / "processes.json").read_text()).get("estimation")
        except (OSError, ValueError):
            pid = None
        if pid is not None and pid != other_than:
            return pid
        assert p.poll() is None and time.monotonic() < deadline, log.read_text()[-3000:]
        time.sleep(0.05)


@pytest.mark.parametrize("spare", [True, False])
def test_the_estimator_is_restarted_after_a_backoff_and_the_run_ends_after_n_failures(tmp_path, spare):
    """Also without the spare in standby (``estimation_spare = false``: a cold start)."""
    backoff = 2.0
    config = _deployment(tmp_path, f"\n[lifecycle]\nestimation_failures = 2\nestimation_window_s = 600\n"
                                   f"estimation_backoff_s = {backoff}\nestimation_spare = {str(spare).lower()}\n")
    out = tmp_path / "out"
    log = tmp_path / "stderr.txt"
    with open(log, "w") as stderr:
        p = subprocess.Popen([sys.executable, "-m", "pbvic.cli", "run", "--config", str(config), "--out", str(out),
                              "--duration", "600"], stdout=subprocess.DEVNULL, stderr=stderr, text=True, cwd=ROOT,
                             env=sim_env())
    try:
        first = _estimation_pid(out, None, p, log, 300.0)
        spare_pid = None
        if spare:  # the spare stands by once the first is ready; the restart is the spare taking over
            deadline = time.monotonic() + 120.0
            while spare_pid is None and time.monotonic() < deadline and p.poll() is None:
                time.sleep(0.1)
                spare_pid = json.loads((out / "processes.json").read_text()).get("estimation_spare")
            assert spare_pid is not None, log.read_text()[-3000:]
            deadline = time.monotonic() + 120.0  # its standby: imported and configured
            while "standby: a spare" not in (out / "estimation.log").read_text() and time.monotonic() < deadline:
                time.sleep(0.1)
        else:
            time.sleep(5.0)
            spare_pid = json.loads((out / "processes.json").read_text()).get("estimation_spare")
        t_kill = time.monotonic()
        os.kill(first, signal.SIGKILL)
        second = _estimation_pid(out, first, p, log, 120.0)
        waited = time.monotonic() - t_kill
        assert waited >= backoff, waited  # not at once: after the backoff
        assert (second == spare_pid) if spare else spare_pid is None, (second, spare_pid)
        os.kill(second, signal.SIGKILL)  # the second failure within the window: the run ends
        p.wait(timeout=300)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    err = log.read_text()
    assert p.returncode == 1, err[-3000:]
    assert "estimation process failed 2 times within 600 s" in err, err[-3000:]
    assert "restart 1" in err and "restart 2" not in err and "Traceback" not in err, err[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["timing"]["estimation_restarts"] == 1, summary.get("timing")


def test_standby_is_only_for_a_child_of_pbvic_run_and_a_spare_stopped_in_standby_ends_cleanly(tmp_path):
    """``--standby`` with ``--standalone`` (pbvic estimate on another host) is a usage error; a spare told to
    stop while it stands by says ``final`` and exits 0 without opening a session."""
    config = _deployment(tmp_path, "")
    cmd = [sys.executable, "-m", "pbvic.runtime.processes.estimation_process", "--config", str(config),
           "--connect", "tcp/127.0.0.1:1"]
    r = subprocess.run(cmd + ["--standby", "--standalone"], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 2 and "--standby" in r.stderr
    p = subprocess.Popen(cmd + ["--standby"], stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, cwd=ROOT, env=sim_env())
    try:
        assert json.loads(p.stdout.readline())["event"] == "standby"
        p.stdin.write(json.dumps({"cmd": "stop"}) + "\n")
        p.stdin.flush()
        out, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, err[-2000:]
    assert json.loads(out.strip().splitlines()[-1])["event"] == "final"
