"""The sessions every runner steps (pbvic.runtime.stack.session), the cell they are built from (pbvic.runtime.stack.cell),
and the sub-stepped control of an arm whose cycle is a multiple of the 1 ms tick (KUKA RSI: 4 ms)."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest


from pbvic.config import ConfigError, load_scenario, parse_scenario
from pbvic.config.deployment import load_deployment, parse_deployment
from pbvic import devices as registry
from pbvic.shapes import SHIPPED_TOOL, object_shape
from pbvic.runtime.stack.builder import build_control_session, sub_steps_for
from pbvic.runtime.stack.cell import Cell
from pbvic.runtime.processes.process_io import scenario_of
from pbvic.types import ObjectEstimate
from pbvic.types import EstimatorVerdict, JointCommand, JointState, Status, WrenchSample, frozen_array
from conftest import press_scenario

ROOT = Path(__file__).resolve().parents[1]
Q0 = np.array([0.0, 0.3, -0.2, 0.0, 1.47, math.pi])
MS = 1_000_000

PRESS = press_scenario("session_press")  # the shortened paper press (tests/conftest.py)


class Link:
    """A ControlLink's surface: estimates offered to it, the rows it got."""

    def __init__(self):
        self.offered = None
        self.verdict = EstimatorVerdict.OK
        self.rows = []

    def take_estimate(self):
        est, self.offered = self.offered, None
        return est

    def append(self, t_ns, p_tip, h_e, in_contact):
        self.rows.append((t_ns, np.array(p_tip), np.array(h_e), in_contact))


def _cell() -> Cell:
    return Cell(SHIPPED_TOOL, object_shape("plane"), None, 0.04, np.eye(3), (0.8, 0.0, 0.3))


def _samples(t_ns: int, seq: int):
    return (JointState(t_ns, seq, Status.OK, frozen_array(Q0)),
            WrenchSample(t_ns, seq, Status.OK, frozen_array(np.array([0.0, 0.0, -5.886])), frozen_array(np.zeros(3))))


def _session(arm_period_s: float = 0.001):
    clock = {"t": 0}
    link = Link()
    s = build_control_session(_cell(), parse_scenario({}), link, lambda: clock["t"], arm_period_s)
    return s, link, clock


def test_the_control_session_takes_the_samples_it_is_given_and_returns_the_command_it_does_not_send():
    s, link, clock = _session()
    js, ws = _samples(5 * MS, 1)
    cmd = s.step(js, ws)
    assert isinstance(cmd, JointCommand) and cmd.t_ns == js.t_ns
    np.testing.assert_array_equal(cmd.q, s.last_command)
    assert s.last_joint is js and s.last_wrench is ws
    assert s.controller.status.ticks == 1 and len(link.rows) == 1 and link.rows[0][0] == js.t_ns
    # a state the controller refuses (LOST): it holds, nothing measured, no row for the estimator
    lost = JointState(6 * MS, 2, Status.LOST, frozen_array(Q0))
    s.step(lost, ws)
    assert s.controller.status.hold_reason == "joint_status" and len(link.rows) == 1


def test_the_start_gate_holds_the_estimate_back_until_the_tare_and_the_settle_time():
    s, link, clock = _session()
    est = ObjectEstimate(0, 1, Status.OK, np.array([0.8, 0.0, 0.3]), np.array([1.0, 0.0, 0.0, 0.0]), np.eye(6) * 1e-6)
    link.offered, link.verdict = est, EstimatorVerdict.DEGRADED
    js, ws = _samples(0, 0)
    s.step(js, ws)
    assert s.taken is est and not s.admitted and s.estimate is None  # taken (its verdict kept), not admitted
    assert s.estimator_verdict is EstimatorVerdict.DEGRADED
    k = 1
    while not s.gate.tared or s.controller.wrench.tare_pending:  # the auto-tare: 0.1 s in, 300 readings
        clock["t"] = k * MS
        s.step(*_samples(k * MS, k))
        k += 1
        assert k < 2000
    assert k * 1e-3 < s.gate.settle_s  # the tare is done before the settle time has passed
    link.offered = est
    s.step(*_samples(k * MS, k))
    assert s.taken is est and not s.admitted  # before settle_s
    k = int(s.gate.settle_s * 1e3) + 1
    link.offered = est
    s.step(*_samples(k * MS, k))
    assert s.admitted and s.estimate is est
    s.wait_for_start()  # a service before its start_task: no estimate reaches the planner
    est2 = ObjectEstimate(k * MS, 2, Status.OK, est.p, est.q, est.P)
    link.offered = est2
    s.step(*_samples((k + 1) * MS, k + 1))
    assert s.taken is est2 and not s.admitted and s.estimate is None


def test_a_4ms_arm_gets_four_1ms_controller_steps_per_state_and_one_row():
    assert sub_steps_for(0.004) == 4 and sub_steps_for(0.001) == 1 and sub_steps_for(0.002) == 2
    with pytest.raises(ValueError, match="whole multiple"):
        sub_steps_for(0.0025)
    s, link, clock = _session(0.004)
    assert s.sub_steps == 4 and s.supervisor.params.dt == pytest.approx(0.004)  # it judges one command per cycle
    for k in range(10):
        clock["t"] = 4 * k * MS
        s.step(*_samples(4 * k * MS, k))
    assert s.controller.status.ticks == 40 and len(link.rows) == 10
    with pytest.raises(ValueError, match="sub_steps"):
        type(s)(s.controller, link, clock.get, 0.3, sub_steps=0)


@pytest.mark.slow
def test_a_4ms_arm_sub_stepped_presses_as_the_1ms_arm_in_lockstep():
    """The same press with the simulated arm read and commanded every 4 ms (the world still steps at 1 ms,
    the command held in between, as a KUKA RSI controller does) and every 1 ms: the controller sub-stepped
    within the 4 ms cycle meets the force as the 1 ms one does."""
    from pbvic.report import summarise
    from pbvic.runtime.lockstep import run_experiment

    scn = parse_scenario(tomllib.loads(PRESS))
    one, four = (summarise(run_experiment(scn, render=False, arm_period_s=p)) for p in (0.001, 0.004))
    assert one["stable"] and four["stable"], (one["unstable_reason"], four["unstable_reason"])
    f1, f4 = one["steady_state"], four["steady_state"]
    assert abs(f4["force_error_N"]) <= 1.0
    assert f4["force_normal_N"] == pytest.approx(f1["force_normal_N"], abs=0.1)
    assert four["hold_start_s"] == pytest.approx(one["hold_start_s"], abs=0.05)
    assert f4["force_ripple_pp_N"] <= 2.0 * f1["force_ripple_pp_N"] + 0.1
    print(f"\n1 ms arm: {f1['force_normal_N']:.3f} N, hold at {one['hold_start_s']:.3f} s; 4 ms arm sub-stepped: "
          f"{f4['force_normal_N']:.3f} N, hold at {four['hold_start_s']:.3f} s (expected {f1['force_expected_N']:.3f})")


def test_the_estimation_session_steps_a_frame_and_the_control_session_takes_its_estimate():
    """Lockstep's wiring: the frame through the estimation session, its estimate over the bus with the
    health verdict, taken by the control session's next step."""
    from pbvic.runtime.lockstep import build_experiment
    from sim_backend.devices import SimArm, SimCamera, SimForceTorque

    ex = build_experiment(load_scenario(ROOT / "pbvic/scenarios/paper.toml"), render=False)
    arm, ft, cam = ex.devices
    assert (type(arm), type(ft), type(cam)) == (SimArm, SimForceTorque, SimCamera)  # through the registry
    est = ex.estimation_session.step(cam.read())
    assert est is not None and ex.estimation_session.estimates == 1 and ex.estimation.seq == 1
    assert ex.estimation_session.step(cam.read()) is None  # the same frame again: nothing new
    cmd = ex.control.step(arm.read(), ft.read(), 0.0)
    assert cmd is not None
    taken = ex.control.taken
    assert taken is not None and taken.seq == est.seq and np.array_equal(taken.p, est.p)
    assert ex.control.estimator_verdict is ex.estimation.health.verdict
    assert ex.control.link.take_estimate() is None  # taken once


def test_a_simulation_deployment_and_its_scenario_give_the_same_cell():
    from sim_backend.scenario import build_world

    dep = load_deployment(ROOT / "deploy/config/sim-realtime-features.toml")
    scn = scenario_of(dep)
    a = Cell.of_deployment(dep, scn)
    world, _ = build_world(scn, render=False)
    b = Cell.of_scenario(scn, world)
    assert a.tool == b.tool and np.array_equal(a.contact_o, b.contact_o) and np.array_equal(a.prior_R, b.prior_R)
    assert a.camera_period_s == b.camera_period_s
    assert np.array_equal(a.camera.base_T_cam, b.camera.base_T_cam) and a.camera.fx == b.camera.fx
    assert a.devices is dep.devices and a.arm_period_s == 0.001
    assert a.object_distance_m == pytest.approx(b.object_distance_m, abs=0.05)


def test_a_deployment_without_a_camera_and_without_a_simulation_is_refused_by_name():
    dep = parse_deployment({"devices": {"arm": {"kind": "sim"}, "ft": {"kind": "sim"}, "camera": {"kind": "sim"}},
                            "camera": {"width": 640, "height": 480, "fx": 580, "fy": 580, "cx": 320, "cy": 240,
                                       "position_m": [0.86, -0.9, 1.1], "rpy_deg": [-130, 0, 0]}})
    cell = Cell.of_deployment(dep)
    assert cell.camera.fx == 580 and cell.camera_period_s == pytest.approx(dep.camera.period_ms * 1e-3)
    bare = dep.model_copy(update={"camera": None})
    with pytest.raises(ConfigError, match="camera: required"):
        Cell.of_deployment(bare)


def test_a_device_kind_the_registry_cannot_build_is_refused_by_the_schema(monkeypatch):
    data = {"devices": {"arm": {"kind": "sim"}, "ft": {"kind": "sim"}, "camera": {"kind": "sim"}},
            "camera": {"width": 640, "height": 480, "fx": 580, "fy": 580, "cx": 320, "cy": 240,
                       "position_m": [0.86, -0.9, 1.1], "rpy_deg": [-130, 0, 0]}}
    parse_deployment(data)
    reg = dict(registry.REGISTRY)
    del reg[("camera", "sim")]
    monkeypatch.setattr(registry, "REGISTRY", reg)
    with pytest.raises(ConfigError) as info:
        parse_deployment(data, "robot.toml")
    assert "camera.kind: no driver for 'sim' in the device registry" in str(info.value), str(info.value)


def test_a_run_recording_replays_bit_exact_and_pbvic_replay_reads_it(tmp_path):
    """The control process's loop in miniature on the simulated devices (the deployment's control session,
    its StepLog), written as the run's MCAP, read back (the report's rows) and replayed through a new session."""
    from pbvic.cli import main
    from pbvic.runtime.stack.builder import build_control_session
    from pbvic.wire.links import ControlLink
    from pbvic.runtime.lockstep import build_experiment
    from pbvic.runtime.processes.process_io import stack_of
    from pbvic.runtime.replay import replay_recording, replay_run
    from pbvic.runtime.processes.run_recording import IO_FORMAT, StepLog, read_run_recording
    from pbvic.telemetry.recording import recording_metadata

    config = ROOT / "deploy/config/sim-realtime-features.toml"
    dep = load_deployment(config)
    scn = scenario_of(dep)
    ex = build_experiment(scn, render=False)
    arm, ft, cam = ex.devices
    cell = Cell.of_deployment(dep, scn)
    session = build_control_session(cell, stack_of(dep, scn), ControlLink(ex.bus), arm.clock.now_ns, cell.arm_period_s)
    log = StepLog()
    last_seq = -1
    for _ in range(1500):
        frame = cam.read()
        if frame.seq != last_seq:
            last_seq = frame.seq
            session.link.flush(frame.t_ns)
            ex.estimation_session.step(frame)
        cmd = session.step(arm.read(), ft.read())
        if cmd is not None:
            arm.write(cmd)
        log.add(session)
        ex.world.step()
    assert len(log.estimates) > 20 and session.estimate is not None  # the gate admitted estimates
    path = tmp_path / "run.mcap"
    log.write(path, str(config), 0.001)
    assert recording_metadata(path)["run/replay"]["format"] == str(IO_FORMAT)
    io = read_run_recording(path)
    assert len(io.joint) == 1500 and io.t_ns.size == 1500
    assert sum(i >= 0 for i in io.estimate_index) == len(log.estimates)
    assert list(io.phase) == [r[0] for r in log.rows]
    np.testing.assert_array_equal(io.f_sensor, np.array([r[4] for r in log.rows]))
    r = replay_run(tmp_path)  # the run's folder, or the file itself
    assert r.ticks == 1500 and r.commands_compared == 1500 and r.max_command_diff_rad == 0.0, r.as_dict()
    (r2,) = replay_recording(path)
    assert r2.exact and r2.commands_compared == 1500
    assert main(["replay", str(path)]) == 0
    # one F/T sample perturbed by 5 N in the inputs: the replay is no longer exact (the comparison can fail)
    log.steps[700] = (log.steps[700][0], log.steps[700][1].__class__(
        log.steps[700][1].t_ns, log.steps[700][1].seq, log.steps[700][1].status,
        frozen_array(np.asarray(log.steps[700][1].force) + 5.0), log.steps[700][1].torque), *log.steps[700][2:])
    log.write(tmp_path / "bad.mcap", str(config), 0.001)
    assert replay_run(tmp_path / "bad.mcap").max_command_diff_rad > 0.0


def test_a_recording_of_another_format_is_refused_by_name(tmp_path):
    from pbvic.runtime.replay import replay_recording
    from pbvic.telemetry.recording import Recorder

    with Recorder(tmp_path / "x.mcap") as rec:
        rec.add_metadata("paper/e1/replay", {"format": 99, "runner": "sim", "scenario": "{}", "dt_s": 0.001})
        rec.write("paper/e1/input/joint", 0, {"t_ns": 0})
    with pytest.raises(ConfigError, match="recording format 99; this pbvic replays format 1"):
        replay_recording(tmp_path / "x.mcap")


def test_a_sim_device_outside_the_lockstep_simulation_is_a_named_config_error():
    from pbvic.config.deployment import SimArmConfig

    with pytest.raises(ConfigError, match=r"devices.arm.kind: 'sim' is a device of the lockstep simulation's world"
                                          r".*\(c4g, rsi\)"):
        registry.build_device("arm", SimArmConfig(kind="sim"))
