"""`pbvic run` with every arm and F/T kind on the simulated cell: {C4G Open, KUKA RSI} × {Net F/T, Net CANbus
F/T}, the real drivers in the control process against sim_backend/hardware.py (the CAN board over python-can's
socketcand interface), a simulation deployment whose device sections name only their kind; and the shipped
robot configs dry-run with ``--simulate`` as a secured service, driven by the operator with ``pbvic ctl``.

Each press is judged as tests/test_run.py judges it: within 1 N of the expected force (the matrix also
against the same scenario in lockstep)."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest


from pbvic.cli import main
from pbvic.config import parse_scenario
from pbvic.report import summarise
from pbvic.wire.bus import ZenohBus
from pbvic.runtime.service.commands import send_command
from pbvic.runtime.lockstep import run_experiment
from pbvic.wire.messages import ControlStatus
from pbvic.wire.zenoh_config import free_tcp_port

from test_run import SCENARIO
from conftest import run_figures, sim_env

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow

#: the device sections of a simulation deployment: the kind only (and the simulated CAN board's staleness)
FT_SECTION = {"netft": 'kind = "netft"\n', "can_ft": 'kind = "can_ft"\n'}
# the simulated CAN board answers over socketcand (TCP, Python on both ends): its reply comes a few ms after the
# request, where a real board on a real adapter answers in ~0.3 ms; polled once per RSI cycle it is one 4 ms
# cycle old. The default 3 ms staleness held a C4G press on 15 000 stale readings: 6 ms for both arms here.
CAN_STALE = 'stale_after_s = 0.006\n'


def _kinds_deployment(tmp: Path, arm: str, ft: str) -> Path:
    (tmp / "scenario.toml").write_text(SCENARIO)
    text = (ROOT / "deploy/config/sim-realtime-features.toml").read_text()
    text = text.replace('scenario = "../../pbvic/scenarios/paper.toml"', 'scenario = "scenario.toml"')
    text = text.replace('listen = ["tcp/127.0.0.1:7447"]', f'listen = ["tcp/127.0.0.1:{free_tcp_port()}"]')
    text = re.sub(r"\[devices\.arm\][^\[]*", f'[devices.arm]\nkind = "{arm}"\n\n', text)
    ft_text = FT_SECTION[ft] + (CAN_STALE if ft == "can_ft" else "")
    text = re.sub(r"\[devices\.ft\][^\[]*", f"[devices.ft]\n{ft_text}\n", text)
    assert "host" not in text.split("[devices.arm]")[1].split("[zenoh]")[0]  # no address: the cell's defaults
    path = tmp / "deployment.toml"
    path.write_text(text)
    return path


_LOCKSTEP: dict = {}


def _lockstep_force(scenario_text: str) -> float:
    """The same scenario in lockstep (feature-level camera): the press the run must meet."""
    if scenario_text not in _LOCKSTEP:
        import tomllib

        res = run_experiment(parse_scenario(tomllib.loads(scenario_text)), render=False)
        _LOCKSTEP[scenario_text] = summarise(res)["steady_state"]["force_normal_N"]
    return _LOCKSTEP[scenario_text]


@pytest.mark.parametrize("arm,ft", [("c4g", "can_ft"), ("rsi", "netft"), ("rsi", "can_ft"), ("c4g", "netft")])
def test_pbvic_run_presses_with_every_arm_and_ft_kind(tmp_path, arm, ft, record_property):
    config = _kinds_deployment(tmp_path, arm, ft)
    out = tmp_path / "out"
    p = subprocess.run([sys.executable, "-m", "pbvic.cli", "run", "--config", str(config), "--duration", "40",
                        "--out", str(out)], capture_output=True, text=True, cwd=ROOT, timeout=300,
                       env=sim_env())
    s = json.loads((out / "summary.json").read_text())
    (e,) = s["experiments"]
    hw = s["processes"]["hardware"]
    ss = e["steady_state"]
    t = s["timing"]
    print(f"\n{arm} x {ft}: force {ss['force_normal_N']:.2f} N (expected {ss['force_expected_N']:.2f}); control "
          f"{t['control']['cycles']} cycles, period {t['control']['period_us']:.0f} us, lateness "
          f"{t['control']['lateness_us']}, late {t['control']['late_pct']} %; cell {t.get('hardware')}; holds "
          f"{s['processes']['control']['holds']}")
    assert p.returncode == 0, p.stderr[-3000:]
    assert e["stable"], e["unstable_reason"]
    assert abs(ss["force_error_N"]) <= 1.0, ss
    assert abs(ss["force_normal_N"] - _lockstep_force(SCENARIO)) <= 1.0
    ft_counts = hw["netft"]["sent"] if ft == "netft" else hw["can_ft"]["requests"]
    assert hw["arm"] == arm and ft_counts > 1000
    assert t["control"]["period_us"] == (4000.0 if arm == "rsi" else 1000.0)
    if ft == "can_ft":
        assert hw["can_ft"]["socketcand"]["malformed"] == 0 and hw["can_ft"]["calibration_queries"] >= 9
    for k in ("p50", "p99", "max"):
        record_property(f"{arm}_{ft}_control_lateness_{k}_us", t["control"]["lateness_us"][k])
    record_property(f"{arm}_{ft}_force_error_N", ss["force_error_N"])
    print(run_figures(f"{arm} x {ft}, zenoh features", s))


def test_pbvic_run_presses_with_rendered_zenoh_images(tmp_path):
    """The shipped default, deploy/config/sim-realtime.toml: the cell's Zenoh camera node sends rendered
    640×480 images, the estimation process detects the landmarks in them. Within 2 N (rendered frames)."""
    (tmp_path / "scenario.toml").write_text(SCENARIO)
    text = (ROOT / "deploy/config/sim-realtime.toml").read_text()
    text = text.replace('scenario = "../../pbvic/scenarios/paper.toml"', 'scenario = "scenario.toml"')
    text = text.replace('listen = ["tcp/127.0.0.1:7447"]', f'listen = ["tcp/127.0.0.1:{free_tcp_port()}"]')
    assert '[devices.camera]\nkind = "zenoh"\n\n' in text and "payload" not in text  # images
    config = tmp_path / "deployment.toml"
    config.write_text(text)
    out = tmp_path / "out"
    p = subprocess.run([sys.executable, "-m", "pbvic.cli", "run", "--config", str(config), "--duration", "40",
                        "--out", str(out)], capture_output=True, text=True, cwd=ROOT, timeout=300, env=sim_env())
    assert p.returncode == 0, p.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    (e,) = s["experiments"]
    print(run_figures("c4g x netft, zenoh images", s))
    assert e["stable"], e["unstable_reason"]
    assert abs(e["steady_state"]["force_error_N"]) <= 2.0, e["steady_state"]
    assert e["estimator"]["init_failures"] == 0 and s["errors"] == []
    est = s["processes"]["estimation"]
    assert est["frames"] >= 30 and est["estimates"] >= 0.9 * est["frames"], est
    assert s["timing"]["estimation"]["max_consecutive_frames_without_estimate"] <= 3


# --- a robot's own config dry-run as a secured service ------------------------------------------------------
USERS = "operator:op-secret-1\nmonitor:mon-secret-2\n"


def _robot_copy(tmp: Path, name: str) -> tuple[Path, str]:
    """The shipped robot config, as it is, beside its access files with real passwords; only the Zenoh listener
    is moved to a free loopback port (the test machine's 7447 may be taken, and no test listens off loopback)
    and the arm's controller_host to loopback (no test names another address)."""
    port = free_tcp_port()
    zen = tmp / "zenoh"
    zen.mkdir()
    shutil.copy(ROOT / "deploy/zenoh/access-control.json5", zen / "access-control.json5")
    (zen / "users.example.txt").write_text(USERS)
    (tmp / "op.pw").write_text("op-secret-1\n")
    (tmp / "mon.pw").write_text("mon-secret-2\n")
    for f in (zen / "users.example.txt", tmp / "op.pw", tmp / "mon.pw"):
        f.chmod(0o600)  # secret files must be private
    conf = tmp / "config"
    conf.mkdir()
    text = (ROOT / "deploy/config" / f"{name}.toml").read_text()
    old = 'listen = ["tcp/0.0.0.0:7447"]'
    assert old in text
    text = text.replace(old, f'listen = ["tcp/127.0.0.1:{port}"]')
    controller = 'controller_host = "192.168.1.2"'  # the cell's address: loopback here (--simulate replaces it too)
    assert controller in text
    text = text.replace(controller, 'controller_host = "127.0.0.1"')
    path = conf / f"{name}.toml"
    path.write_text(text)
    return path, f"tcp/127.0.0.1:{port}"


def _ctl(capsys, endpoint, tmp, robot, command, who="operator"):
    rc = main(["ctl", command, "--connect", endpoint, "--robot", robot, "--user", who, "--password-file",
               str(tmp / {"operator": "op.pw", "monitor": "mon.pw"}[who]), "--timeout", "240"])
    out, err = capsys.readouterr()
    return rc, out, err


@pytest.mark.parametrize("name,robot", [("robot-rsi", "kuka"), ("robot-c4g", "comau")])
def test_a_robot_config_dry_run_with_simulate_as_a_service(tmp_path, capsys, name, robot):
    config, endpoint = _robot_copy(tmp_path, name)
    scenario = ROOT / "pbvic/scenarios/paper.toml"
    out = tmp_path / "out"
    p = subprocess.Popen([sys.executable, "-m", "pbvic.cli", "run", "--config", str(config), "--simulate",
                          str(scenario), "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, cwd=ROOT, env=sim_env())
    operator = None
    try:
        operator = ZenohBus(robot, connect=[endpoint], mode="client", user="operator", password="op-secret-1",
                            connect_timeout_s=60.0)
        deadline = time.monotonic() + 240.0
        state = None
        while time.monotonic() < deadline and p.poll() is None:
            try:
                state = send_command(operator, "status")["state"]
            except Exception:  # noqa: BLE001 - not up yet
                state = None
            if state in ("inactive", "error"):
                break
            time.sleep(0.5)
        assert state == "inactive", (p.stderr.read() if p.poll() is not None else
                                     send_command(operator, "status")["status"].get("last_error"))
        # the monitor identity is refused
        for command in ("activate", "start_task", "stop"):
            rc, _, err = _ctl(capsys, endpoint, tmp_path, robot, command, "monitor")
            assert rc == 1 and "denied" in err, err
        rc, out_, err = _ctl(capsys, endpoint, tmp_path, robot, "activate")
        assert rc == 0 and "(state: active)" in out_, err
        statuses = operator.queue("control/status", 8192)
        deadline = time.monotonic() + 120.0  # the operator starts the task once the object is in view
        while True:
            rc, out_, err = _ctl(capsys, endpoint, tmp_path, robot, "start_task")
            # refusals that pass: no estimate yet, the start's F/T tare (300 readings: 1.2 s at RSI's 4 ms) not done
            if rc == 0 or not ("object estimate" in err or "tare is not done" in err) or time.monotonic() > deadline:
                break
            time.sleep(2.0)
        assert rc == 0 and "task started" in out_, (err, send_command(operator, "status")["status"].get("last_error"))
        hold, deadline = [], time.monotonic() + 180.0
        while time.monotonic() < deadline:
            for _, payload in statuses.drain():
                d = ControlStatus.decode(payload)
                if d.ok and d.value.phase == "hold" and not d.value.held:
                    hold.append(d.value)
            if hold and (hold[-1].t_ns - hold[0].t_ns) > 1.8e9:
                break
            st = send_command(operator, "status")
            assert st["state"] == "active", st["status"].get("last_error")
            time.sleep(0.2)
        assert hold, "no hold phase"
        last = [s for s in hold if s.t_ns > hold[-1].t_ns - 1.0e9]
        force = float(np.mean([np.linalg.norm(s.h_e) for s in last]))
        rc, out_, err = _ctl(capsys, endpoint, tmp_path, robot, "stop")
        assert rc == 0 and "(state: unconfigured)" in out_, err
    finally:
        if operator is not None:
            operator.close()
        if p.poll() is None:
            p.terminate()
        try:
            p.communicate(timeout=90)
        except subprocess.TimeoutExpired:
            p.kill()
    # the press the stack asks for (MATH §6.4: depth · K_p K_e / (K_p + K_e)), within 1 N
    from pbvic.config.deployment import load_deployment
    from pbvic.config.stack import expected_press_force
    from pbvic.runtime.processes.process_io import scenario_of, stack_of

    dep = load_deployment(config, simulate=scenario)
    scn = scenario_of(dep)
    expected = expected_press_force(stack_of(dep, scn), scn.object.stiffness_N_per_m)
    print(f"\n{name} --simulate paper: hold force {force:.2f} N, expected {expected:.2f} N")
    assert abs(force - expected) <= 1.0
