"""`pbvic run` end to end on the simulated cell (sim_backend/hardware.py): the supervisor, the control
process (real C4G Open and Net F/T drivers), the estimation process on a smart camera's landmark points, all
talking over Zenoh on loopback; a clean stop on SIGTERM; the estimator killed in contact and restarted; a
device that does not answer.

Timing here is real on 2 shared cores: the assertions catch a broken loop, not a slow machine; the figures
are printed and kept as test properties (the README's table is a separate, quieter run)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest


from pbvic.config import parse_scenario
from pbvic.report import summarise
from pbvic.wire.bus import BusError, ZenohBus
from pbvic.runtime.lockstep import run_experiment
from pbvic.wire.messages import ArmState, ControlStatus, JointCommand, WrenchSample
from pbvic.wire.zenoh_config import free_tcp_port
from conftest import press_scenario, sim_env

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow

SCENARIO = press_scenario("run_press")  # the shortened paper press (tests/conftest.py)


def _deployment(tmp: Path, payload: str = "features") -> tuple[Path, str]:
    (tmp / "scenario.toml").write_text(SCENARIO)
    port = free_tcp_port()
    text = (ROOT / "deploy/config/sim-realtime-features.toml").read_text()
    text = text.replace('scenario = "../../pbvic/scenarios/paper.toml"', 'scenario = "scenario.toml"')
    text = text.replace('listen = ["tcp/127.0.0.1:7447"]', f'listen = ["tcp/127.0.0.1:{port}"]')
    assert f":{port}" in text
    text = text.replace('payload = "features"', f'payload = "{payload}"')
    path = tmp / "deployment.toml"
    path.write_text(text)
    return path, f"tcp/127.0.0.1:{port}"


def _run(config: Path, out: Path, duration: float, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "pbvic.cli", "run", "--config", str(config), "--duration",
                             str(duration), "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, cwd=ROOT, env=sim_env(), **kw)


def _pids(out: Path, timeout_s: float = 30.0) -> dict:
    """The run's processes.json; the supervisor writes it just after the loop's first status, so a test that
    saw that status may have to wait a moment for it."""
    path, deadline = out / "processes.json", time.monotonic() + timeout_s
    while not path.exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    return json.loads(path.read_text())


def _summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


def _statuses(endpoint: str, until, timeout_s: float):
    """ControlStatus messages from the running stack until ``until(status)`` or the timeout; returns them."""
    seen = []
    with ZenohBus("sim", connect=[endpoint], mode="client", connect_timeout_s=10.0) as bus:
        q = bus.queue("control/status", 4096)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for _, payload in q.drain():
                d = ControlStatus.decode(payload)
                if d.ok:
                    seen.append(d.value)
                    if until(d.value):
                        return seen
            time.sleep(0.02)
    return seen


def _raw_streams(endpoint: str, seconds: float) -> dict:
    """The raw streams a monitor or a recording reads, decoded, over ``seconds``: {key: [message]}."""
    codecs = {"arm/state": ArmState, "ft/wrench": WrenchSample, "arm/command": JointCommand}
    got = {k: [] for k in codecs}
    with ZenohBus("sim", connect=[endpoint], mode="client", connect_timeout_s=10.0) as bus:
        qs = {k: bus.queue(k, 4096) for k in codecs}
        time.sleep(seconds)
        for k, q in qs.items():
            for _, payload in q.drain():
                d = codecs[k].decode(payload)
                assert d.ok, (k, d.reason)
                got[k].append(d.value)
    return got


def test_pbvic_run_presses_over_the_wire(tmp_path, record_property):
    config, _ = _deployment(tmp_path)
    out = tmp_path / "out"
    p = _run(config, out, duration=40.0)
    stdout, stderr = p.communicate(timeout=240)
    assert p.returncode == 0, stderr[-3000:]
    s = _summary(out)
    (e,) = s["experiments"]
    assert e["stable"], e["unstable_reason"]
    ss = e["steady_state"]
    assert abs(ss["force_error_N"]) <= 1.0, ss
    t = s["timing"]
    for task in ("control", "estimation"):
        for k in ("lateness_us", "late_pct", "missed", "skipped", "compute_us"):
            assert k in t[task], (task, k)
    assert t["estimation"]["max_consecutive_frames_without_estimate"] <= 1
    assert t["control"]["cycles"] > 5000 and e["estimator"]["init_failures"] == 0
    # the loop's timing per phase (a plain run commands from its first cycle: no time before activation)
    phases = t["control"]["phases"]
    assert phases["during_task"]["cycles"] > 5000 and "lateness_us" in phases["during_task"], phases.keys()
    assert sum(p["cycles"] for p in phases.values()) == t["control"]["cycles"]
    assert s["processes"]["hardware"]["c4g"]["exit_reason"] == "exit"  # the driver left open mode cleanly
    assert (out / "force_moment.png").stat().st_size > 10_000
    # the same scenario in lockstep (feature-level camera, as the smart camera): the same press
    lock = summarise(run_experiment(parse_scenario(__import__("tomllib").loads(SCENARIO)), render=False))
    assert abs(ss["force_normal_N"] - lock["steady_state"]["force_normal_N"]) <= 1.0
    lat = t["control"]["lateness_us"]
    print(f"\npbvic run: force {ss['force_normal_N']:.2f} N (lockstep {lock['steady_state']['force_normal_N']:.2f}); "
          f"control lateness p50/p99/p99.9/max {lat}, late {t['control']['late_pct']:.2f} %; "
          f"FIFO {t['fifo']}")
    for k in ("p50", "p99", "p999", "max"):
        record_property(f"control_lateness_{k}_us", lat[k])
    record_property("control_late_pct", t["control"]["late_pct"])


def test_sigterm_stops_the_run_cleanly(tmp_path):
    config, endpoint = _deployment(tmp_path)
    out = tmp_path / "out"
    p = _run(config, out, duration=120.0)
    try:
        seen = _statuses(endpoint, lambda st: st.phase in ("goto", "approach"), 120.0)
        assert seen and seen[-1].phase in ("goto", "approach"), [s.phase for s in seen[-3:]]
        raw = _raw_streams(endpoint, 2.0)
        for k, msgs in raw.items():  # 50 Hz each
            assert 60 <= len(msgs) <= 110, (k, len(msgs))
        assert all(m.q.shape == (6,) for m in raw["arm/state"] + raw["arm/command"])
        assert all(np.all(np.isfinite(m.force)) for m in raw["ft/wrench"])
        t0 = time.monotonic()
        p.send_signal(signal.SIGTERM)
        _, stderr = p.communicate(timeout=60)
        assert time.monotonic() - t0 < 45.0
    finally:
        if p.poll() is None:
            p.kill()
    s = _summary(out)
    assert s["processes"]["control"]["end_reason"] == "stopped"
    assert s["processes"]["hardware"]["c4g"]["exit_reason"] == "exit"  # open mode left cleanly
    assert "final" in (out / "control.log").read_text() or s["processes"]["control"]


def test_the_estimator_killed_in_contact_is_restarted_and_the_contact_kept(tmp_path):
    config, endpoint = _deployment(tmp_path)
    out = tmp_path / "out"
    p = _run(config, out, duration=60.0)
    try:
        before = _statuses(endpoint, lambda st: st.in_contact and st.phase in ("settle", "hold"), 150.0)
        assert before and before[-1].in_contact, [s.phase for s in before[-3:]]
        pids = _pids(out)
        os.kill(pids["estimation"], signal.SIGKILL)
        t_kill = time.monotonic_ns()
        after = _statuses(endpoint, lambda st: False, 6.0)
        pids_after = _pids(out)
        stderr = p.communicate(timeout=150)[1]
    finally:
        if p.poll() is None:
            p.kill()
    reasons = [st.hold_reason for st in after]
    assert "estimate_stale" in reasons, reasons[:5]  # held on the stale estimate …
    assert all(st.in_contact for st in after)  # … without leaving the surface
    held = [st for st in after if st.hold_reason == "estimate_stale"]
    # the hold begins as the estimate's age passes estimate_max_age (0.5 s): no status (each a snapshot of one
    # tick) shows a tick that judged an estimate older than that, plus the tick, without the hold (the ages are
    # taken when the status goes out: the estimate's age at the tick is its age less the arm state's). When the
    # first held status comes is the publisher's timing on a shared machine (seen 520-555 ms), not the
    # controller's.
    # (held for another reason meanwhile — a late F/T sample, ``wrench_status`` — is holding too, not acting)
    acting_on_stale = [(st.age_estimate_ms, st.age_arm_ms, st.hold_reason) for st in after
                       if st.age_estimate_ms - st.age_arm_ms > 500.0 + 1.0 and not st.hold_reason]
    assert not acting_on_stale, acting_on_stale[:5]
    resumed = [st for st in after if st.t_ns > held[-1].t_ns]
    print(f"\nestimator killed: held from {(held[0].t_ns - t_kill) / 1e6:.0f} ms after the kill (estimate "
          f"{held[0].age_estimate_ms:.0f} ms old) for {(held[-1].t_ns - held[0].t_ns) / 1e6:.0f} ms, in contact "
          f"throughout; {len(resumed)} statuses after the restart")
    # the spare in standby took over (no cold start: it was ready to go), and a new spare stands by
    assert pids_after["estimation"] == pids["estimation_spare"], (pids, pids_after)
    assert pids_after.get("estimation_spare") not in (None, pids["estimation_spare"]), pids_after
    back = [st for st in after if st.t_ns > held[-1].t_ns and 0 <= st.age_estimate_ms < 500.0]
    assert back and (back[0].t_ns - t_kill) / 1e9 < 2.0  # before estimate_max_age would trip and abort the task
    s = _summary(out)
    assert s["timing"]["estimation_restarts"] == 1, stderr[-2000:]
    (e,) = s["experiments"]
    assert e["stable"], e["unstable_reason"]
    assert abs(e["steady_state"]["force_error_N"]) <= 1.0
    print(f"restarts {s['timing']['estimation_restarts']}, force in the hold {e['steady_state']['force_normal_N']:.2f} N "
          f"(error {e['steady_state']['force_error_N']:+.2f} N)")


def test_a_device_that_does_not_answer_is_named(tmp_path):
    text = (ROOT / "deploy/config/robot-c4g.toml").read_text()
    closed = free_tcp_port()
    text = text.replace('host = "192.168.1.1"', f'host = "127.0.0.1"\nhttp_port = {closed}\nrdt_port = {closed}')
    text = text.replace('host = "0.0.0.0"\nport = 1000', 'host = "127.0.0.1"\nport = 0')
    text = text.replace('listen = ["tcp/0.0.0.0:7447"]', f'listen = ["tcp/127.0.0.1:{free_tcp_port()}"]')
    text = text.replace('source = "/dev/video0"', 'source = "no-camera.mp4"')
    # the shipped config is a secured service: its access files, with passwords of this test's own
    (tmp_path / "users.txt").write_text("operator:op-secret\nmonitor:mon-secret\n")
    os.chmod(tmp_path / "users.txt", 0o600)  # secret files must be private
    text = text.replace('acl_file = "../zenoh/access-control.json5"',
                        f'acl_file = "{ROOT / "deploy/zenoh/access-control.json5"}"')
    text = text.replace('users_file = "../zenoh/users.example.txt"', 'users_file = "users.txt"')
    cfg = tmp_path / "robot.toml"
    cfg.write_text(text)
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "pbvic.cli", "run", "--config", str(cfg), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode != 0
    assert "netft" in r.stderr.lower() or "devices.ft" in r.stderr, r.stderr[-2000:]
    assert "Traceback" not in r.stderr
    print(f"\nunanswered device reported after {time.monotonic() - t0:.1f} s: {r.stderr.strip().splitlines()[-1]}")


def test_a_run_replays_bit_exact_through_the_controller(tmp_path):
    """The control process's raw inputs and the estimates it took, through the controller again."""
    from pbvic.runtime.replay import replay_run

    config, _ = _deployment(tmp_path)
    out = tmp_path / "out"
    p = _run(config, out, duration=8.0)
    p.communicate(timeout=180)
    r = replay_run(out)
    assert r.ticks > 3000 and r.commands_compared > 3000
    assert r.max_command_diff_rad == 0.0, r.as_dict()
    assert subprocess.run([sys.executable, "-m", "pbvic.cli", "replay", str(out)], capture_output=True,
                          timeout=180, cwd=ROOT).returncode == 0


def test_a_lost_arm_stream_ends_the_run_with_the_reason(tmp_path):
    """The simulated controller dies mid-run: the control process sees its stream lost, closes the driver and
    the run ends with an error naming it (no hang, non-zero exit)."""
    config, endpoint = _deployment(tmp_path)
    out = tmp_path / "out"
    p = _run(config, out, duration=120.0)
    try:
        seen = _statuses(endpoint, lambda st: st.phase in ("goto", "approach"), 120.0)
        assert seen, "the run did not start"
        t0 = time.monotonic()
        os.kill(_pids(out)["hardware"], signal.SIGKILL)
        _, stderr = p.communicate(timeout=60)
        took = time.monotonic() - t0
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode != 0
    assert "stream is lost" in stderr, stderr[-2000:]
    s = _summary(out)
    assert "stream is lost" in s["processes"]["control"]["end_reason"] and s["errors"]
    print(f"\narm stream lost: the run ended {took:.1f} s after the controller died")


def test_the_estimator_on_another_host_joins_by_its_endpoint(tmp_path):
    """[processes] estimation = "remote": pbvic run starts no estimator; `pbvic estimate` started apart (as on
    another host) joins the run's router only by its explicit TCP endpoint, and the press completes."""
    config, endpoint = _deployment(tmp_path)
    config.write_text(config.read_text() + '\n[processes]\nestimation = "remote"\n')
    out = tmp_path / "out"
    p = _run(config, out, duration=40.0)
    est = None
    try:
        # the run waits for its first control status, then the remote estimator may come at any time
        _statuses(endpoint, lambda st: st.phase == "wait", 120.0)
        assert "estimation" not in _pids(out)
        est = subprocess.Popen([sys.executable, "-m", "pbvic.cli", "estimate", "--config", str(config), "--connect",
                                endpoint], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
        stdout, stderr = p.communicate(timeout=240)
    finally:
        for proc in (p, est):
            if proc is not None and proc.poll() is None:
                proc.terminate()
    assert p.returncode == 0, stderr[-3000:]
    (e,) = _summary(out)["experiments"]
    assert e["stable"] and abs(e["steady_state"]["force_error_N"]) <= 1.0, e


def _remote_deployment(tmp_path: Path) -> tuple[Path, str]:
    """The run with its estimator on "another host" whose camera stamps that host's clock: the simulated
    cell's smart camera declared ``stamps = "local"`` (with the clock-shift aid its frames are restamped as
    a camera on the shifted host would stamp them; pbvic/wire/timebase.py)."""
    config, endpoint = _deployment(tmp_path)
    text = config.read_text().replace('payload = "features"', 'payload = "features"\nstamps = "local"', 1)
    config.write_text(text + '\n[processes]\nestimation = "remote"\n')
    return config, endpoint


def _run_with_remote_estimator(config: Path, endpoint: str, out: Path, duration: float, aids: dict,
                               during=None) -> tuple[subprocess.Popen, dict, list]:
    """``pbvic run`` with ``pbvic estimate`` started apart under the simulation ``aids`` (environment); returns
    the run, the estimator's final report and what ``during(endpoint)`` returned (statuses; the run is then
    stopped). ``duration`` bounds the run; a task's run ends with the task."""
    p = _run(config, out, duration=duration)
    est, seen = None, []
    try:
        deadline = time.monotonic() + 180.0
        while time.monotonic() < deadline and p.poll() is None:  # the router comes up late on a loaded machine
            try:
                if _statuses(endpoint, lambda st: st.phase == "wait", 120.0):
                    break
            except BusError:
                time.sleep(1.0)
        est = subprocess.Popen([sys.executable, "-m", "pbvic.cli", "estimate", "--config", str(config), "--connect",
                                endpoint], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                               env=sim_env(**aids))
        if during is not None:  # once the estimator streams (its start takes long on a loaded machine)
            for line in est.stdout:
                if '"ready"' in line:
                    break
            seen = during(endpoint)
            p.send_signal(signal.SIGTERM)
        run_err = p.communicate(timeout=240)[1]
        est.send_signal(signal.SIGTERM)
        est_out, est_err = est.communicate(timeout=60)
        out.mkdir(parents=True, exist_ok=True)  # for a failure's diagnosis
        (out / "remote-estimation.log").write_text(est_err)
        (out / "run-stderr.log").write_text(run_err)
    finally:
        for proc in (p, est):
            if proc is not None and proc.poll() is None:
                proc.kill()
    finals = [json.loads(line) for line in est_out.splitlines() if line.startswith("{") and '"final"' in line]
    assert finals, est_err[-3000:]
    return p, finals[-1], seen


def test_the_estimator_on_another_host_5_s_ahead_works_in_robot_time(tmp_path):
    """The remote estimator's clock reads 5 s ahead of the robot PC's (PBVIC_SIM_CLOCK_SHIFT_S): it measures
    the offset over Zenoh, puts its camera's frames and its estimates in robot time, and the press completes;
    the control side refused none of its estimates."""
    config, endpoint = _remote_deployment(tmp_path)
    out = tmp_path / "out"
    p, fin, _ = _run_with_remote_estimator(config, endpoint, out, 120.0, {"PBVIC_SIM_CLOCK_SHIFT_S": "5"})
    s = _summary(out)
    control = s["processes"]["control"]
    why = {k: control.get(k) for k in ("end_reason", "phase", "holds", "estimates_taken", "estimates_future_rejected")}
    assert p.returncode == 0, ((out / "run-stderr.log").read_text()[-2000:], why, s["timing"]["control"]["late_pct"])
    tb = fin["time_base"]
    assert tb["measured"] and tb["known"] and tb["jumps"] == 0, tb
    assert abs(tb["offset_s"] + 5.0) * 1e3 <= tb["uncertainty_ms"] + 0.5, tb  # robot = local - 5 s
    (e,) = s["experiments"]
    assert e["stable"] and abs(e["steady_state"]["force_error_N"]) <= 1.0, e
    assert fin["estimates"] > 50, fin
    assert control["estimates_future_rejected"] == 0 and control["estimates_taken"] > 50, control
    print(f"\nremote estimator 5 s ahead: offset {tb['offset_s']:+.6f} s ± {tb['uncertainty_ms']:.3f} ms "
          f"({tb['refreshes']} refreshes, {tb['too_uncertain']} bursts too uncertain); force error "
          f"{e['steady_state']['force_error_N']:+.2f} N; {fin['time_base']['frames_without_time_base']} frames "
          f"before the offset was known")


def test_the_estimator_on_another_host_without_its_time_base_is_refused_and_the_arm_held(tmp_path):
    """The same estimator 5 s ahead with its time base off (PBVIC_SIM_NO_TIMEBASE): every estimate comes
    stamped 5 s in the future; the control process refuses and counts each one, never takes one as fresh,
    and the controller holds the arm where it is (the task never starts)."""
    config, endpoint = _remote_deployment(tmp_path)
    out = tmp_path / "out"
    p, fin, seen = _run_with_remote_estimator(
        config, endpoint, out, 200.0, {"PBVIC_SIM_CLOCK_SHIFT_S": "5", "PBVIC_SIM_NO_TIMEBASE": "1"},
        during=lambda ep: _statuses(ep, lambda st: False, 15.0))
    assert fin["time_base"]["measured"] is False and fin["estimates"] > 50, fin
    control = _summary(out)["processes"]["control"]
    assert control["estimates_taken"] == 0, control
    assert control["estimates_future_rejected"] >= 50, control  # up to 26 Hz over the 15 s watched
    assert 4000.0 <= control["estimate_max_future_lead_ms"] <= 5001.0, control  # 5 s less the latency
    assert len(seen) > 200  # 50 Hz statuses over 15 s of the estimator running
    assert all(st.phase == "wait" and not st.in_contact and st.age_estimate_ms == -1.0 for st in seen), \
        {(st.phase, st.in_contact, st.age_estimate_ms) for st in seen}
    print(f"\nremote estimator 5 s ahead without a time base: {control['estimates_future_rejected']} estimates "
          f"refused (lead up to {control['estimate_max_future_lead_ms']:.0f} ms), none taken; the arm held")
