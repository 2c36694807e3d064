"""`pbvic run`'s exit status for what restarting cannot fix: a configuration error found by a child process
(the control process's driver refuses a value the schema let through) exits 2 like one found by the
supervisor — a run and a service alike, so systemd (RestartPreventExitStatus=2) does not restart it; a Zenoh
listener that cannot be opened is an error naming ``zenoh.listen`` and the endpoint, never a traceback."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from pbvic.wire.zenoh_config import free_tcp_port
from conftest import sim_env

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / "deploy/config/sim-realtime-features.toml"


def _sim_deployment(tmp: Path, *, listen: str | None = None, arm: str = "", extra: str = "") -> Path:
    """The shipped simulation deployment on a free Zenoh port (or ``listen``), ``arm`` added to its
    [devices.arm], ``extra`` appended."""
    text = SIM.read_text()
    for old, new in (('scenario = "../../pbvic/scenarios/paper.toml"',
                      f'scenario = "{ROOT / "pbvic/scenarios/paper.toml"}"'),
                     ('listen = ["tcp/127.0.0.1:7447"]', f'listen = ["{listen or f"tcp/127.0.0.1:{free_tcp_port()}"}"]'),
                     ('port = 0              # a free port; the simulated controller is told which', f"port = 0\n{arm}")):
        assert old in text, old
        text = text.replace(old, new)
    path = tmp / "deployment.toml"
    path.write_text(text + extra)
    return path


def _pbvic(*args: str, timeout: float = 180.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pbvic.cli", *args], capture_output=True, text=True, timeout=timeout,
                          cwd=ROOT, env=sim_env())


# the C4G driver refuses a singular motor/joint matrix; the schema only knows it is a matrix of numbers
SINGULAR = "motor_per_joint_rad = [[1.0, 0.0], [0.0, 0.0]]"


@pytest.mark.parametrize("mode", ["run", "service"])
def test_a_configuration_error_found_by_the_control_process_exits_2(tmp_path, mode):
    lifecycle = '\n[lifecycle]\nmode = "service"\nstart = "inactive"\n' if mode == "service" else ""
    config = _sim_deployment(tmp_path, arm=SINGULAR, extra=lifecycle)
    r = _pbvic("run", "--config", str(config), "--out", str(tmp_path / "out"))
    assert r.returncode == 2, r.stderr
    assert "control process: configuration error" in r.stderr and "motor_per_joint_rad" in r.stderr, r.stderr
    assert "singular" in r.stderr and "Traceback" not in r.stderr


def test_the_check_names_what_the_driver_refuses_and_exits_2(tmp_path):
    config = _sim_deployment(tmp_path, arm=SINGULAR)
    r = _pbvic("run", "--check", "--config", str(config))
    assert r.returncode == 2, r.stdout + r.stderr
    row = next(line for line in r.stdout.splitlines() if line.startswith("arm (c4g)"))
    assert "FAILED" in row and "motor_per_joint_rad" in row and "singular" in row, r.stdout
    assert "result: configuration error: arm (c4g)" in r.stdout and "Traceback" not in r.stdout + r.stderr


@pytest.fixture
def busy_port():
    """A TCP port on 127.0.0.1 that something else listens on."""
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.bind(("127.0.0.1", 0))
    s.listen()
    yield s.getsockname()[1]
    s.close()


def test_a_listen_port_in_use_is_named_without_a_traceback(tmp_path, busy_port):
    endpoint = f"tcp/127.0.0.1:{busy_port}"
    config = _sim_deployment(tmp_path, listen=endpoint)
    r = _pbvic("run", "--config", str(config), "--out", str(tmp_path / "out"), "--duration", "5")
    assert r.returncode == 1, r.stderr
    assert f"zenoh.listen: zenoh router session for robot 'sim': cannot listen on {endpoint}" in r.stderr, r.stderr
    assert "Address already in use" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "out" / "control.log").exists()  # nothing started

    r = _pbvic("run", "--check", "--config", str(config))
    assert r.returncode == 1, r.stdout + r.stderr
    row = next(line for line in r.stdout.splitlines() if line.startswith("zenoh "))
    assert "FAILED" in row and f"cannot listen on {endpoint}" in row, r.stdout
    assert "Traceback" not in r.stdout + r.stderr


def test_a_listen_port_out_of_range_is_a_configuration_error(tmp_path):
    config = _sim_deployment(tmp_path, listen="tcp/127.0.0.1:65536")
    for args in (("run", "--config", str(config), "--out", str(tmp_path / "out")),
                 ("run", "--check", "--config", str(config))):
        r = _pbvic(*args)
        assert r.returncode == 2, r.stdout + r.stderr
        assert "zenoh.listen: bad endpoint 'tcp/127.0.0.1:65536'" in r.stdout + r.stderr, r.stdout + r.stderr
        assert "Traceback" not in r.stdout + r.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_an_estimator_restarted_on_a_broken_config_is_not_restarted_again_and_the_run_exits_2(tmp_path):
    """The file edited into an invalid one during a run, then the estimation process crashes: its restart
    reads the file, finds the error, and the supervisor ends the run with status 2 instead of restarting it
    in a loop."""
    import json
    import signal
    import time

    config = _sim_deployment(tmp_path)
    out = tmp_path / "out"
    log = tmp_path / "stderr.txt"
    with open(log, "w") as stderr:  # a file: a pipe nobody reads meanwhile could fill and block the supervisor
        p = subprocess.Popen([sys.executable, "-m", "pbvic.cli", "run", "--config", str(config), "--out", str(out),
                              "--duration", "600"], stdout=subprocess.DEVNULL, stderr=stderr, text=True, cwd=ROOT,
                             env=sim_env())
    try:
        deadline = time.monotonic() + 300.0
        while not (out / "processes.json").exists():
            assert p.poll() is None and time.monotonic() < deadline, log.read_text()[-3000:]
            time.sleep(0.2)
        pids = json.loads((out / "processes.json").read_text())
        config.write_text(config.read_text().replace('kind = "netft"', 'kind = "netft"\nrange_N = 1'))
        os.kill(pids["estimation"], signal.SIGKILL)
        p.wait(timeout=300)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    err = log.read_text()
    assert p.returncode == 2, err[-3000:]
    assert "estimation process: configuration error" in err and "devices.ft.range_N: unknown key" in err, err[-3000:]
    assert "restart 1" in err and "restart 2" not in err, err[-3000:]
    assert "Traceback" not in err
