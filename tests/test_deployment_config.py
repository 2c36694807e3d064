"""Deployment configs: the shipped ones validate; malformed ones are a configuration error that names the
key, exit status 2, no traceback, nothing started."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from pbvic.cli import main
from pbvic.config import ConfigError
from pbvic.config.deployment import load_deployment

from conftest import CELL_WITHOUT_ZENOH, sim_env

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = sorted((ROOT / "deploy" / "config").glob("*.toml"))

BASE = CELL_WITHOUT_ZENOH + """[zenoh]
listen = ["tcp/127.0.0.1:0"]
"""


def test_the_shipped_deployment_configs_validate():
    names = {p.stem for p in SHIPPED}
    assert {"sim-realtime", "sim-realtime-features", "robot-c4g", "robot-rsi"} <= names
    for p in SHIPPED:
        dep = load_deployment(p)
        if p.stem != "robot-rsi":
            assert dep.devices.arm.kind == "c4g" and dep.devices.ft.kind == "netft"
        if dep.simulation is not None:
            assert Path(dep.simulation.scenario).is_file()
    feats = load_deployment(ROOT / "deploy/config/sim-realtime-features.toml")
    assert feats.devices.camera.payload == "features"
    robot = load_deployment(ROOT / "deploy/config/robot-c4g.toml")
    assert robot.camera is not None and robot.zenoh.allow_remote and robot.realtime.control_priority > 0
    kuka = load_deployment(ROOT / "deploy/config/robot-rsi.toml")
    assert (kuka.devices.arm.kind, kuka.devices.ft.kind, kuka.devices.camera.kind) == ("rsi", "can_ft", "opencv")
    assert kuka.devices.ft.driver_kwargs()["interface"] == "socketcan" and kuka.lifecycle.mode == "service"


def _replace(text: str, old: str, new: str) -> str:
    assert old in text, old
    return text.replace(old, new)


# name: (the file's text, what the error must contain)
CASES = {
    "unknown_top_level_key": (BASE + "speed = 3\n", "speed: unknown key"),
    "robot_name_with_a_slash": (_replace(BASE, 'robot = "cell"', 'robot = "a/b"'), "robot:"),
    "no_devices": (BASE.split("[devices.arm]")[0], "devices: Field required"),
    "no_camera_calibration": (BASE.split("[camera]")[0] + "[devices" + BASE.split("[devices", 1)[1], "camera: required"),
    "unknown_arm_kind": (_replace(BASE, 'kind = "c4g"', 'kind = "ur5"'), "devices.arm.kind: expected one of"),
    "arm_without_kind": (_replace(BASE, 'kind = "c4g"\n', ""), "devices.arm.kind: missing"),
    "misspelt_arm_key": (_replace(BASE, "port = 0", "prot = 0"), "devices.arm.prot: unknown key"),
    "port_out_of_range": (_replace(BASE, "port = 0", "port = 70000"), "devices.arm.port"),
    "key_of_another_driver": (_replace(BASE, 'kind = "netft"\n', 'kind = "netft"\nchannel = "can0"\n'),
                              "devices.ft.channel: unknown key"),
    "unknown_camera_kind": (_replace(BASE, 'kind = "opencv"', 'kind = "gige"'), "devices.camera.kind"),
    "opencv_without_source": (_replace(BASE, 'source = "video.mp4"\n', ""), "devices.camera.source"),
    "negative_focal_length": (_replace(BASE, "fx = 579.4", "fx = -579.4"), "camera.fx"),
    "short_camera_position": (_replace(BASE, "position_m = [0.86, -0.92, 1.07]", "position_m = [0.86, -0.92]"),
                              "camera.position_m"),
    "distortion_of_four": (_replace(BASE, "cx = 319.5", "cx = 319.5\ndistortion = [0.1, 0, 0, 0]"), "camera.distortion"),
    "endpoint_without_protocol": (_replace(BASE, 'listen = ["tcp/127.0.0.1:0"]', 'listen = ["127.0.0.1:7447"]'),
                                  "zenoh.listen"),
    "remote_endpoint_not_allowed": (_replace(BASE, 'listen = ["tcp/127.0.0.1:0"]', 'listen = ["tcp/10.0.0.1:7447"]'),
                                    "allow_remote"),
    "no_endpoint": (_replace(BASE, 'listen = ["tcp/127.0.0.1:0"]', "listen = []"), "zenoh: "),
    "unknown_zenoh_mode": (_replace(BASE, "[zenoh]\n", '[zenoh]\nmode = "broker"\n'), "zenoh.mode"),
    "priority_out_of_range": (BASE + "[realtime]\ncontrol_priority = 120\n", "realtime.control_priority"),
    "negative_cpu": (BASE + "[realtime]\ncontrol_cpus = [-1]\n", "realtime.control_cpus.0"),
    "missing_model_file": ('model = "nowhere.urdf"\n' + BASE, "model: file not found"),
    "missing_scenario_file": (BASE + '[simulation]\nscenario = "nowhere.toml"\n', "simulation.scenario: file not found"),
    "negative_tool_mass": (BASE + "[tool]\nmass_kg = -0.6\n", "tool.mass_kg"),
    "gains_the_step_cannot_integrate": (BASE + "[impedance]\nK_p = 1e9\n", "impedance.K_p: too stiff"),
    "press_beyond_the_sensor": (BASE + "[task]\ndepth_m = 0.5\n", "devices.ft.range_force_N"),
    "contact_hysteresis_inverted": (BASE + "[control]\ncontact_force_off_N = 20\n", "hysteresis"),
    "unknown_shared_section_key": (BASE + "[estimator]\ncamera_bias = \"both\"\n", "estimator.camera_bias"),
    "object_kind": (BASE + '[object]\nkind = "cube"\n', "object.kind"),
    "not_toml": ("robot = \n", "not valid TOML"),
    # what a cell cannot do though each key is valid alone
    "cpu_the_machine_does_not_have": (BASE + f"[realtime]\ncontrol_cpus = [{os.cpu_count()}]\n",
                                      "realtime.control_cpus: CPU"),
    "estimation_cpu_the_machine_does_not_have": (BASE + "[realtime]\nestimation_cpus = [0, 4096]\n",
                                                 "realtime.estimation_cpus: CPU 4096 not on this machine"),
    "principal_point_right_of_the_image": (_replace(BASE, "cx = 319.5", "cx = 640.0"), "camera.cx: the principal point"),
    "principal_point_above_the_image": (_replace(BASE, "cy = 239.5", "cy = -3.0"), "camera.cy: the principal point"),
    "tool_heavier_than_the_sensor_range": (BASE + "[tool]\nmass_kg = 20.0\n", "tool.mass_kg: the tool weighs 196.2 N"),
    "rsi_correction_limits_inverted": (_replace(BASE, 'kind = "c4g"\nhost = "127.0.0.1"\nport = 0',
                                                'kind = "rsi"\nhost = "127.0.0.1"\nport = 0\n'
                                                'corr_lower_deg = 5.0\ncorr_upper_deg = -5.0'),
                                       "devices.arm.corr_lower_deg: must be below devices.arm.corr_upper_deg"),
    "rsi_correction_limits_exclude_the_start_pose": (
        _replace(BASE, 'kind = "c4g"\nhost = "127.0.0.1"\nport = 0',
                 'kind = "rsi"\nhost = "127.0.0.1"\nport = 0\ncorr_lower_deg = 1.0\ncorr_upper_deg = 5.0'),
        "the start pose"),
    "listen_port_out_of_range": (_replace(BASE, 'listen = ["tcp/127.0.0.1:0"]', 'listen = ["tcp/127.0.0.1:70000"]'),
                                 "zenoh.listen: bad endpoint 'tcp/127.0.0.1:70000'"),
    "connect_port_not_a_number": (_replace(BASE, "[zenoh]\n", '[zenoh]\nconnect = ["tcp/127.0.0.1:http"]\n'),
                                  "zenoh.connect: bad endpoint"),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_bad_deployment_names_the_key_and_exits_2(name, tmp_path, capsys):
    text, expected = CASES[name]
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    rc = main(["run", "--config", str(path), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "configuration error" in err and expected in err, err
    assert "Traceback" not in err
    assert not (tmp_path / "out").exists()  # nothing started


def test_binary_and_missing_deployment_files(tmp_path, capsys):
    b = tmp_path / "robot.toml"
    b.write_bytes(bytes(range(256)))
    assert main(["run", "--config", str(b)]) == 2 and "not a text file" in capsys.readouterr().err
    assert main(["run", "--config", str(tmp_path / "none.toml")]) == 2 and "cannot read" in capsys.readouterr().err
    assert main(["run", "--config", str(tmp_path / "none.toml"), "--duration", "-1"]) == 2
    assert "--duration: expected a positive number" in capsys.readouterr().err


def test_the_command_exits_2_without_traceback(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(CASES["misspelt_arm_key"][0])
    r = subprocess.run([sys.executable, "-m", "pbvic.cli", "run", "--config", str(path)], capture_output=True,
                       text=True, timeout=120, env=sim_env())
    assert r.returncode == 2 and "devices.arm.prot: unknown key" in r.stderr and "Traceback" not in r.stderr


SIM_KINDS_ONLY = """robot = "sim"
[simulation]
scenario = "scenario.toml"
[devices.arm]
kind = "ARM"
[devices.ft]
kind = "FT"
[devices.camera]
kind = "zenoh"
"""


@pytest.mark.parametrize("arm,ft", [("c4g", "netft"), ("rsi", "can_ft")])
def test_a_simulation_device_section_needs_only_its_kind(tmp_path, arm, ft):
    from pbvic.config.deployment import SIM_ADDRESSES

    (tmp_path / "scenario.toml").write_text('name = "s"\n')
    path = tmp_path / "d.toml"
    path.write_text(SIM_KINDS_ONLY.replace("ARM", arm).replace("FT", ft))
    dep = load_deployment(path)
    for section in (dep.devices.arm, dep.devices.ft):
        for key, value in SIM_ADDRESSES[section.kind].items():
            assert getattr(section, key) == value, (section.kind, key)
    if ft == "can_ft":  # the driver reaches the cell's socketcand server
        kw = dep.devices.ft.driver_kwargs()
        assert kw["interface"] == "socketcand" and kw["bus_kwargs"]["host"] == "127.0.0.1"
    # a section's own keys are kept in a [simulation] deployment (the cell still hands over the F/T's ports)
    path.write_text(SIM_KINDS_ONLY.replace("ARM", arm).replace("FT", ft).replace(
        f'kind = "{arm}"', f'kind = "{arm}"\nport = 3456'))
    assert load_deployment(path).devices.arm.port == 3456


@pytest.mark.parametrize("name", ["robot-c4g", "robot-rsi"])
def test_simulate_replaces_every_configured_device_address(name):
    """--simulate never falls back to a configured address: every address key is the simulated cell's."""
    import tomllib

    from pbvic.config.deployment import SIM_ADDRESSES

    path = ROOT / "deploy/config" / f"{name}.toml"
    raw = tomllib.loads(path.read_text())
    robot = load_deployment(path)
    dry = load_deployment(path, simulate=ROOT / "pbvic/scenarios/paper.toml")
    assert dry.simulation is not None and Path(dry.simulation.scenario) == ROOT / "pbvic/scenarios/paper.toml"
    for role in ("arm", "ft"):
        section = getattr(dry.devices, role)
        assert section.kind == raw["devices"][role]["kind"]
        for key, value in SIM_ADDRESSES[section.kind].items():
            assert getattr(section, key) == value, (role, key)
        for key in set(raw["devices"][role]) & {"host", "port", "local_host", "rdt_port", "http_port", "channel",
                                                "interface"}:
            assert getattr(section, key) == SIM_ADDRESSES[section.kind][key], (role, key)  # replaced, not kept
    # everything else is the robot's own deployment
    assert (dry.robot, dry.tool, dry.camera, dry.lifecycle, dry.realtime, dry.zenoh) == \
           (robot.robot, robot.tool, robot.camera, robot.lifecycle, robot.realtime, robot.zenoh)
    assert dry.devices.ft.range_force_N == robot.devices.ft.range_force_N
    if name == "robot-rsi":
        assert (dry.devices.arm.period_s, dry.devices.arm.corr_upper_deg) == (0.004, 10.0)
        assert dry.devices.ft.stale_after_s == robot.devices.ft.stale_after_s


@pytest.mark.parametrize("name", ["robot-c4g", "robot-rsi"])
def test_a_dry_runs_opencv_camera_is_the_cells_smart_camera_unless_it_renders(name):
    path = ROOT / "deploy/config" / f"{name}.toml"
    paper = ROOT / "pbvic/scenarios/paper.toml"
    robot = load_deployment(path).devices.camera
    assert robot.kind == "opencv"
    points = load_deployment(path, simulate=paper).devices.camera
    assert (points.kind, points.payload) == ("zenoh", "features")
    rendered = load_deployment(path, simulate=paper, render_camera=True).devices.camera
    assert rendered == robot  # the robot's own grabber; the cell's stream replaces its source at run time
    with pytest.raises(ConfigError, match="--render-camera: only with --simulate"):
        load_deployment(path, render_camera=True)


def test_pbvic_run_render_camera_without_simulate_exits_2(tmp_path, capsys):
    assert main(["run", "--config", str(ROOT / "deploy/config/robot-c4g.toml"), "--render-camera",
                 "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "--render-camera: only with --simulate" in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()


def test_simulate_with_a_missing_scenario_names_it(tmp_path):
    with pytest.raises(ConfigError, match="simulation.scenario: file not found"):
        load_deployment(ROOT / "deploy/config/robot-rsi.toml", simulate=tmp_path / "nope.toml")


@pytest.mark.parametrize("section,match", [
    ('interface = "socketcand"\n', "give host and port"),
    ('host = "127.0.0.1"\nport = 29536\n', "only for interface = 'socketcand'"),
])
def test_can_ft_socketcand_address_is_checked(tmp_path, section, match):
    text = BASE.replace('[devices.ft]\nkind = "netft"\nhost = "127.0.0.1"\n', f'[devices.ft]\nkind = "can_ft"\n{section}')
    assert 'kind = "can_ft"' in text
    path = tmp_path / "d.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=match) as exc:
        load_deployment(path)
    assert "devices.ft" in str(exc.value)


@pytest.mark.parametrize("kind", ["netft", "can_ft"])
def test_the_cell_overrides_every_ft_address_key(kind):
    """What the supervisor hands the control process from the cell's ready line covers every address key."""
    from pbvic.config.deployment import SIM_ADDRESSES
    from pbvic.runtime.processes.supervisor import ft_overrides

    info = {"host": "127.0.0.1", "netft_rdt_port": 40001, "netft_http_port": 40002, "can_interface": "socketcand",
            "can_channel": "can0", "can_host": "127.0.0.1", "can_port": 40003}
    o = ft_overrides(kind, info)
    assert set(SIM_ADDRESSES[kind]) <= set(o)
    assert all(v == "127.0.0.1" for k, v in o.items() if "host" in k)


def test_pbvic_run_simulate_with_a_missing_scenario_exits_2(tmp_path):
    p = subprocess.run([sys.executable, "-m", "pbvic.cli", "run", "--config", str(ROOT / "deploy/config/robot-rsi.toml"),
                        "--simulate", str(tmp_path / "missing.toml"), "--out", str(tmp_path / "out")],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert p.returncode == 2 and "simulation.scenario: file not found" in p.stderr, p.stderr
    assert "Traceback" not in p.stderr and not (tmp_path / "out" / "control.log").exists()
