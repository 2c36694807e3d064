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

from deployment_text import CELL_WITHOUT_ZENOH

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = sorted((ROOT / "deploy" / "config").glob("*.toml"))

BASE = CELL_WITHOUT_ZENOH + """[zenoh]
listen = ["tcp/127.0.0.1:0"]
"""


def test_the_shipped_deployment_configs_validate():
    names = {p.stem for p in SHIPPED}
    assert {"sim-realtime", "sim-realtime-features", "robot-c4g"} <= names
    for p in SHIPPED:
        dep = load_deployment(p)
        assert dep.devices.arm.kind == "c4g" and dep.devices.ft.kind == "netft"
        if dep.simulation is not None:
            assert Path(dep.simulation.scenario).is_file()
    feats = load_deployment(ROOT / "deploy/config/sim-realtime-features.toml")
    assert feats.devices.camera.payload == "features"
    robot = load_deployment(ROOT / "deploy/config/robot-c4g.toml")
    assert robot.camera is not None and robot.zenoh.allow_remote and robot.realtime.control_priority > 0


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
    with pytest.raises(ConfigError, match="--duration"):
        from pbvic.cli import _cmd_run
        import argparse

        _cmd_run(argparse.Namespace(config=str(tmp_path / "none.toml"), duration=-1.0, out=str(tmp_path)))


def test_the_command_exits_2_without_traceback(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(CASES["misspelt_arm_key"][0])
    r = subprocess.run([sys.executable, "-m", "pbvic.cli", "run", "--config", str(path)], capture_output=True,
                       text=True, timeout=120, env={**os.environ, "MUJOCO_GL": "egl"})
    assert r.returncode == 2 and "devices.arm.prot: unknown key" in r.stderr and "Traceback" not in r.stderr
