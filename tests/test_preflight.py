"""`pbvic run --check` as a user runs it, on every shipped deployment config (deploy/config/*.toml, so a
config added later is checked too): a simulation deployment against its simulated cell; a robot's own config
with every device address rewritten to loopback against the project's loopback emulators (the C4G or RSI
controller in a process of its own, the Net F/T, the CAN F/T on python-can's ``virtual`` bus, a video file
written with cv2.VideoWriter as the OpenCV camera) — never an address off this machine. All good: exit 0 and
the table; the controller was held (it never moved) and the C4G left open mode; a device that does not
answer: exit 1 naming it; a malformed config: exit 2 naming the key."""

from __future__ import annotations

import math
import os
import re
import shutil
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path

import cv2
import numpy as np
import pytest

from drivers.emulators.c4g_emulator import C4GEmulator
from drivers.emulators.can_ft_emulator import CanFTEmulator
from drivers.emulators.netft_emulator import NetFTEmulator
from drivers.emulators.rsi_emulator import RSIEmulator
from drivers.udp_cyclic import EmulatorProcess
from pbvic.calibration.config_edit import toml_value
from pbvic.cli import main
from pbvic.wire.zenoh_config import free_tcp_port
from conftest import sim_env

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = sorted((ROOT / "deploy" / "config").glob("*.toml"))
SIMULATED = [p for p in SHIPPED if "simulation" in tomllib.loads(p.read_text())]
ROBOTS = [p for p in SHIPPED if p not in SIMULATED]
USERS = "operator:op-secret-1\nmonitor:mon-secret-2\n"
TOOL_WEIGHT_N = 0.6 * 9.81


def test_the_shipped_configs_are_split_into_simulations_and_robots():
    assert {p.stem for p in SIMULATED} >= {"sim-realtime", "sim-realtime-features"}
    assert "robot-c4g" in {p.stem for p in ROBOTS}


# --- writing a config ---------------------------------------------------------------------------------------
def _toml(data: dict) -> str:
    scalars = [f"{k} = {toml_value(v)}" for k, v in data.items() if not isinstance(v, dict)]
    tables = []

    def table(prefix: str, d: dict) -> None:
        own = [f"{k} = {toml_value(v)}" for k, v in d.items() if not isinstance(v, dict)]
        if own:
            tables.append(f"[{prefix}]\n" + "\n".join(own))
        for k, v in d.items():
            if isinstance(v, dict):
                table(f"{prefix}.{k}", v)

    for k, v in data.items():
        if isinstance(v, dict):
            table(k, v)
    return "\n".join(scalars) + "\n\n" + "\n\n".join(tables) + "\n"


def _addresses(obj) -> list[str]:
    """Every IPv4 address in the config's strings."""
    if isinstance(obj, dict):
        return [a for v in obj.values() for a in _addresses(v)]
    if isinstance(obj, list):
        return [a for v in obj for a in _addresses(v)]
    return re.findall(r"(?<![\d.])\d{1,3}(?:\.\d{1,3}){3}(?![\d.])", obj) if isinstance(obj, str) else []


def _write(data: dict, path: Path) -> Path:
    off = [a for a in _addresses(data) if not a.startswith("127.")]
    assert not off, f"a test config would reach {off}: rewrite them to loopback first"
    path.write_text(_toml(data))
    return path


def _zenoh_on_loopback(data: dict, base: Path, tmp: Path) -> None:
    """[zenoh] on a free loopback port, nothing to connect to; the access files resolved, with real passwords
    in place of the example's placeholders."""
    z = data.setdefault("zenoh", {})
    z["listen"] = [f"tcp/127.0.0.1:{free_tcp_port()}"]
    z["connect"] = []
    if "users_file" in z:
        (tmp / "users.txt").write_text(USERS)
        os.chmod(tmp / "users.txt", 0o600)  # secret files must be private
        z["users_file"] = str(tmp / "users.txt")
    if "acl_file" in z:
        z["acl_file"] = str((base / z["acl_file"]).resolve())
    if "password_file" in z:
        (tmp / "own.pw").write_text("op-secret-1\n")
        os.chmod(tmp / "own.pw", 0o600)
        z["user"], z["password_file"] = "operator", str(tmp / "own.pw")


def _simulation_on_loopback(path: Path, tmp: Path) -> Path:
    data = tomllib.loads(path.read_text())
    data["simulation"]["scenario"] = str((path.parent / data["simulation"]["scenario"]).resolve())
    _zenoh_on_loopback(data, path.parent, tmp)
    return _write(data, tmp / path.name)


def _video(path: Path, width: int, height: int, frames: int = 52) -> Path:
    wr = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 26.0, (width, height), isColor=True)
    assert wr.isOpened()
    for i in range(frames):
        img = np.full((height, width, 3), 40 + 3 * i, np.uint8)
        cv2.circle(img, (width // 2, height // 2), 40, (255, 255, 255), -1)
        wr.write(img)
    wr.release()
    return path


class Cell:
    """The loopback emulators a robot config is pointed at: the arm's controller (a process of its own,
    started once the driver bound its port: the controller calls the PC), the F/T sensor, a video file."""

    def __init__(self, path: Path, tmp: Path, *, arm: bool = True, ft: bool = True, video_size=None):
        self.data = tomllib.loads(path.read_text())
        self.tmp = tmp
        devs = self.data["devices"]
        self.arm_kind, self.ft_kind, self.camera_kind = devs["arm"]["kind"], devs["ft"]["kind"], devs["camera"]["kind"]
        self.arm_port = free_udp_port()
        devs["arm"].update(host="127.0.0.1", port=self.arm_port, controller_host="127.0.0.1")  # the emulator's
        if arm:  # the emulator starts once the port is bound: generous on this shared machine
            devs["arm"]["handshake_timeout_s" if self.arm_kind == "c4g" else "connect_timeout_s"] = 60.0
        self.emulate_arm = arm
        self.arm_emulator = None
        self.ft_emulator = None
        if self.ft_kind == "netft":
            if ft:
                self.ft_emulator = NetFTEmulator(wrench=(0.0, 0.0, TOOL_WEIGHT_N, 0.0, 0.0, 0.0)).start()
                ports = {"rdt_port": self.ft_emulator.rdt_port, "http_port": self.ft_emulator.http_port}
            else:  # nobody there
                ports = {"rdt_port": free_udp_port(), "http_port": free_tcp_port()}
            devs["ft"].update(host="127.0.0.1", local_host="127.0.0.1", **ports)
        elif self.ft_kind == "can_ft":
            channel = f"pbvic-check-{os.getpid()}-{id(self)}"
            devs["ft"].update(interface="virtual", channel=channel)
            if ft:
                self.ft_emulator = CanFTEmulator(channel, wrench=(0.0, 0.0, TOOL_WEIGHT_N, 0.0, 0.0, 0.0)).start()
        else:
            pytest.fail(f"{path.name}: no loopback emulator here for an F/T of kind {self.ft_kind!r}")
        if self.camera_kind != "opencv":
            pytest.fail(f"{path.name}: no loopback source here for a camera of kind {self.camera_kind!r}")
        cam = self.data["camera"]
        size = video_size or (cam["width"], cam["height"])
        # lost_after_s: generous on this shared machine (a frame decoded late is still the camera answering)
        devs["camera"].update(source=str(_video(tmp / "camera.avi", *size)), loop=True, lost_after_s=5.0)
        if "model" in self.data:
            self.data["model"] = str((path.parent / self.data["model"]).resolve())
        _zenoh_on_loopback(self.data, path.parent, tmp)

    def config(self, name: str = "robot.toml") -> Path:
        return _write(self.data, self.tmp / name)

    def start_arm(self) -> None:
        """The controller, once the driver's port is bound (an RSI controller does not wait for a reply)."""
        if not self.emulate_arm:
            return
        deadline = time.monotonic() + 60.0
        while not udp_bound(self.arm_port):
            assert time.monotonic() < deadline, "the check never bound the arm's port"
            time.sleep(0.01)
        if self.arm_kind == "c4g":
            self.arm_emulator = EmulatorProcess(C4GEmulator, port=self.arm_port, seconds=60.0)
        elif self.arm_kind == "rsi":
            self.arm_emulator = EmulatorProcess(RSIEmulator, port=self.arm_port, seconds=60.0)
        else:
            pytest.fail(f"no loopback emulator here for an arm of kind {self.arm_kind!r}")

    def close(self) -> None:
        if self.arm_emulator is not None:
            self.arm_emulator.kill()
        if self.ft_emulator is not None:
            self.ft_emulator.stop()


def free_udp_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def udp_bound(port: int) -> bool:
    """Whether a UDP socket of this machine is bound to ``port`` (read from /proc: probing by binding would
    race with the driver)."""
    with open("/proc/net/udp") as f:
        return any(int(line.split()[1].rsplit(":", 1)[1], 16) == port for line in f.readlines()[1:])


def _check_in_process(config: Path, cell: Cell, capsys) -> tuple[int, str]:
    """``pbvic run --check`` through the CLI's main in this process (python-can's ``virtual`` bus does not
    cross processes), the arm's controller started once the check bound its port."""
    out: dict = {}
    t = threading.Thread(target=lambda: out.update(rc=main(["run", "--check", "--config", str(config)])))
    t.start()
    try:
        cell.start_arm()
    finally:
        t.join(120.0)
    assert not t.is_alive(), "the check did not end"
    captured = capsys.readouterr()
    return out["rc"], captured.out + captured.err


def _row(text: str, prefix: str) -> str:
    rows = [line for line in text.splitlines() if line.startswith(prefix)]
    assert len(rows) == 1, (prefix, text)
    return rows[0]


# --- the shipped configs ------------------------------------------------------------------------------------
@pytest.mark.parametrize("path", SIMULATED, ids=lambda p: p.stem)
def test_check_of_a_simulation_deployment_against_its_simulated_cell(path, tmp_path):
    config = _simulation_on_loopback(path, tmp_path)
    r = subprocess.run([sys.executable, "-m", "pbvic.cli", "run", "--check", "--config", str(config)],
                       capture_output=True, text=True, timeout=300, cwd=ROOT, env=sim_env())
    assert r.returncode == 0, r.stdout + r.stderr
    dep = tomllib.loads(config.read_text())
    for prefix in ("config", "zenoh listen tcp/127.0.0.1:", "real time: control", "simulation",
                   f"arm ({dep['devices']['arm']['kind']}) udp 127.0.0.1:", f"ft ({dep['devices']['ft']['kind']})",
                   f"camera ({dep['devices']['camera']['kind']}"):
        assert re.search(r"\s(ok|warn)\s", _row(r.stdout, prefix)), r.stdout
    assert "result: all good" in r.stdout and "Traceback" not in r.stdout + r.stderr
    assert "first state q = [" in _row(r.stdout, "arm (") and "first sample: force [" in _row(r.stdout, "ft (")


def _robot_on_loopback(path: Path, tmp: Path) -> Path:
    """A shipped robot config as it is, every device address and the Zenoh listener rewritten to loopback first
    (``--simulate`` replaces the devices' addresses anyway; a test never names the cell's)."""
    data = tomllib.loads(path.read_text())
    _zenoh_on_loopback(data, path.parent, tmp)
    for section in data["devices"].values():
        for key, value in section.items():
            if key.endswith("host") and isinstance(value, str):
                section[key] = "127.0.0.1"
    return _write(data, tmp / path.name)


@pytest.mark.parametrize("path,render", [(p, False) for p in ROBOTS] + [(ROOT / "deploy/config/robot-c4g.toml", True)],
                         ids=lambda v: v.stem if isinstance(v, Path) else ("rendered" if v else "points"))
def test_check_of_a_robot_config_against_its_simulated_cell(path, render, tmp_path):
    """``pbvic run --check --simulate``: the robot's own config against the scenario's simulated cell; with
    ``--render-camera`` the robot's OpenCV grabber opens the cell's rendered MJPEG stream."""
    config = _robot_on_loopback(path, tmp_path)
    args = ["run", "--check", "--config", str(config), "--simulate", str(ROOT / "pbvic/scenarios/paper.toml")]
    r = subprocess.run([sys.executable, "-m", "pbvic.cli", *args, *(["--render-camera"] if render else [])],
                       capture_output=True, text=True, timeout=300, cwd=ROOT, env=sim_env())
    assert r.returncode == 0, r.stdout + r.stderr
    assert "result: all good" in r.stdout and "Traceback" not in r.stdout + r.stderr
    dep = tomllib.loads(config.read_text())
    for prefix in ("config", "simulation", f"arm ({dep['devices']['arm']['kind']}) udp 127.0.0.1:",
                   f"ft ({dep['devices']['ft']['kind']})"):
        assert re.search(r"\s(ok|warn)\s", _row(r.stdout, prefix)), r.stdout
    camera = _row(r.stdout, "camera (opencv)" if render else "camera (zenoh, features)")
    assert " ok " in camera, r.stdout
    if render:
        assert f"first frame: {dep['camera']['width']}×{dep['camera']['height']}" in camera, camera


@pytest.mark.parametrize("path", ROBOTS, ids=lambda p: p.stem)
def test_check_of_a_robot_config_against_the_loopback_emulators(path, tmp_path, capsys):
    cell = Cell(path, tmp_path)
    try:
        config = cell.config()
        rc, text = _check_in_process(config, cell, capsys)
        arm = cell.arm_emulator.result(timeout_s=90.0)
    finally:
        cell.close()
    assert rc == 0, text
    assert "result: all good" in text and "Traceback" not in text
    for prefix in ("config", "zenoh listen tcp/127.0.0.1:", "real time: control", "real time: estimation"):
        assert re.search(r"\s(ok|warn)\s", _row(text, prefix)), text
    assert " ok " in _row(text, f"arm ({cell.arm_kind}) udp 127.0.0.1:{cell.arm_port}"), text
    ft = _row(text, f"ft ({cell.ft_kind})")
    assert " ok " in ft, text
    fz = float(re.search(r"first sample: force \[([^\]]*)\]", ft).group(1).split(",")[2])
    assert math.isclose(fz, TOOL_WEIGHT_N, abs_tol=0.05), ft  # the emulator's wrench through the real driver
    dep = tomllib.loads(config.read_text())
    assert f"first frame: {dep['camera']['width']}×{dep['camera']['height']}" in _row(text, "camera (opencv)"), text
    # nothing moved: the controller was answered with a hold throughout
    q = np.asarray(arm["truth_q"], dtype=float)
    assert len(q) > 10, arm
    assert np.abs(q - q[0]).max() < 1e-6, np.abs(q - q[0]).max()
    assert arm["validation_failures"] == 0, arm["failures"]
    if cell.arm_kind == "c4g":
        assert arm["exit_reason"] == "exit", arm["exit_reason"]  # the PC left open mode, as pbvic run does


@pytest.mark.parametrize("path", ROBOTS, ids=lambda p: p.stem)
def test_devices_that_do_not_answer_exit_1_naming_them(path, tmp_path, capsys):
    cell = Cell(path, tmp_path, arm=False, ft=False)
    try:
        rc, text = _check_in_process(cell.config(), cell, capsys)
    finally:
        cell.close()
    assert rc == 1, text
    arm = _row(text, f"arm ({cell.arm_kind}) udp 127.0.0.1:{cell.arm_port}")
    assert "FAILED" in arm and "is the controller's program running" in text, text
    assert "FAILED" in _row(text, f"ft ({cell.ft_kind})"), text
    assert " ok " in _row(text, "camera (opencv)"), text  # the others are still checked
    assert "result: did not answer or could not be opened: arm (" in text and "Traceback" not in text


@pytest.mark.parametrize("path", ROBOTS, ids=lambda p: p.stem)
def test_a_camera_that_is_not_the_calibrated_one_is_a_configuration_error(path, tmp_path, capsys):
    cell = Cell(path, tmp_path, arm=False, video_size=(320, 240))
    try:
        rc, text = _check_in_process(cell.config(), cell, capsys)
    finally:
        cell.close()
    assert rc == 2, text
    cam = _row(text, "camera (opencv)")
    assert "FAILED" in cam and "camera.width/camera.height" in cam and "delivers 320×240" in cam, text
    assert "result: configuration error: camera (opencv)" in text


@pytest.mark.parametrize("path", ROBOTS, ids=lambda p: p.stem)
def test_the_zenoh_connect_endpoints_are_opened_as_configured(path, tmp_path, capsys):
    from pbvic.wire.bus import ZenohBus

    router = f"tcp/127.0.0.1:{free_tcp_port()}"
    silent = f"tcp/127.0.0.1:{free_tcp_port()}"  # nothing listens there
    with ZenohBus("other", listen=[router], mode="router"):
        for connect, rc_expected in (([router], 0), ([silent], 1)):
            cell = Cell(path, tmp_path, arm=connect == [router])
            cell.data["zenoh"]["connect"] = connect
            try:
                rc, text = _check_in_process(cell.config(f"robot-{rc_expected}.toml"), cell, capsys)
                if cell.arm_emulator is not None:
                    cell.arm_emulator.result(timeout_s=90.0)
            finally:
                cell.close()
            assert rc == rc_expected, text
            if rc_expected == 0:
                assert " ok " in _row(text, f"zenoh connect {router}"), text
            else:
                row = _row(text, "zenoh ")
                assert "FAILED" in row and "zenoh.connect:" in row and silent in row and "did not answer" in row, text


# --- malformed configs: exit 2, the key named, nothing reached ----------------------------------------------
def _edit(key: str, value):
    def apply(data: dict) -> None:
        *parents, last = key.split(".")
        d = data
        for p in parents:
            d = d.setdefault(p, {})
        d[last] = value
    return apply


def _rsi_inverted(data: dict) -> None:
    data["devices"]["arm"] = {"kind": "rsi", "host": "127.0.0.1", "port": 0, "corr_lower_deg": 3.0,
                              "corr_upper_deg": -3.0}


MALFORMED = {
    "cpus_this_machine_does_not_have": (_edit("realtime.control_cpus", [os.cpu_count() + 3]),
                                        "realtime.control_cpus: CPU"),
    "principal_point_outside_the_image": (_edit("camera.cx", 900.0), "camera.cx: the principal point"),
    "tool_heavier_than_the_sensor_range": (_edit("tool.mass_kg", 50.0), "tool.mass_kg: the tool weighs"),
    "rsi_correction_limits_inverted": (_rsi_inverted, "devices.arm.corr_lower_deg: must be below"),
    "listen_port_out_of_range": (_edit("zenoh.listen", ["tcp/127.0.0.1:99999"]), "zenoh.listen: bad endpoint"),
    "unknown_key": (_edit("devices.ft.range_N", 10.0), "devices.ft.range_N: unknown key"),
    "placeholder_passwords": (None, "zenoh.users_file"),
}


@pytest.mark.parametrize("name", sorted(MALFORMED))
@pytest.mark.parametrize("path", ROBOTS, ids=lambda p: p.stem)
def test_a_malformed_robot_config_exits_2_naming_the_key(path, name, tmp_path, capsys):
    edit, expected = MALFORMED[name]
    cell = Cell(path, tmp_path, arm=False, ft=False)
    try:
        if edit is None:  # the shipped example's users file, its passwords still placeholders
            example = shutil.copy(ROOT / "deploy/zenoh/users.example.txt", tmp_path / "users.example.txt")
            os.chmod(example, 0o600)  # private, as installed: refused for its placeholders
            cell.data["zenoh"]["users_file"] = str(example)
        else:
            edit(cell.data)
        rc = main(["run", "--check", "--config", str(cell.config())])
    finally:
        cell.close()
    text = capsys.readouterr().out
    assert rc == 2, text
    row = _row(text, "config")
    assert "FAILED" in row and expected in text, text
    assert "result: configuration error: config" in text and "Traceback" not in text
    assert "arm (" not in text  # nothing was reached


def _rsi_can_variant(tmp: Path) -> Path:
    """robot-c4g.toml with a KUKA RSI arm and an ATI Net CANbus F/T: the other kinds a robot config may name."""
    data = tomllib.loads((ROOT / "deploy/config/robot-c4g.toml").read_text())
    data["devices"]["arm"] = {"kind": "rsi", "host": "127.0.0.1", "port": 49152}
    data["devices"]["ft"] = {"kind": "can_ft", "interface": "socketcan", "channel": "can0", "range_force_N": 130.0}
    data["zenoh"]["users_file"] = str((ROOT / "deploy/config" / data["zenoh"]["users_file"]).resolve())
    data["zenoh"]["acl_file"] = str((ROOT / "deploy/config" / data["zenoh"]["acl_file"]).resolve())
    data["zenoh"]["listen"] = ["tcp/127.0.0.1:7447"]
    data["devices"]["camera"]["source"] = "/dev/video0"
    path = tmp / "variant" / "robot-rsi-can.toml"
    path.parent.mkdir()
    return _write(data, path)


def test_check_of_an_rsi_arm_and_a_can_ft_against_their_emulators(tmp_path, capsys):
    cell = Cell(_rsi_can_variant(tmp_path), tmp_path)
    try:
        rc, text = _check_in_process(cell.config(), cell, capsys)
        arm = cell.arm_emulator.result(timeout_s=90.0)
    finally:
        cell.close()
    assert rc == 0, text
    assert " ok " in _row(text, f"arm (rsi) udp 127.0.0.1:{cell.arm_port}") and "4 ms cycle" in text, text
    ft = _row(text, "ft (can_ft) virtual pbvic-check-")
    fz = float(re.search(r"first sample: force \[([^\]]*)\]", ft).group(1).split(",")[2])
    assert math.isclose(fz, TOOL_WEIGHT_N, abs_tol=0.05), ft
    q = np.asarray(arm["truth_q"], dtype=float)  # RSI: a correction of 0 every cycle, the start pose held
    assert len(q) > 10 and np.abs(q - q[0]).max() < 1e-6, arm
    assert arm["validation_failures"] == 0, arm["failures"]


# --- the parts ----------------------------------------------------------------------------------------------
def test_the_realtime_probe_answers_like_the_kernel_and_keeps_nothing():
    from pbvic.runtime.processes.realtime import RealtimeSettings, probe_realtime

    affinity, policy = os.sched_getaffinity(0), os.sched_getscheduler(0)
    cpu = min(affinity)
    got = probe_realtime(RealtimeSettings(priority=10, cpus=frozenset({cpu}), lock_memory=True))
    assert set(got) == {"priority", "cpus", "lock_memory"}
    assert got["cpus"] == "ok"  # an allowed CPU
    for key in ("priority", "lock_memory"):  # granted or refused by the kernel, named by its errno
        assert got[key] == "ok" or re.fullmatch(r"refused: E[A-Z]+", got[key]), got
    assert os.sched_getaffinity(0) == affinity and os.sched_getscheduler(0) == policy  # this thread unchanged
    with open("/proc/self/status") as f:
        assert next(line for line in f if line.startswith("VmLck:")).split()[1] == "0"  # unlocked again
    assert probe_realtime(RealtimeSettings(cpus=frozenset({4096}))) == {
        "priority": "off", "cpus": "refused: EINVAL", "lock_memory": "off"}


def test_the_verdict_and_the_table():
    from pbvic.runtime.processes.preflight import FAILED, OK, WARN, Preflight, format_table

    pf = Preflight("robot.toml")
    pf.add("config", OK, "robot 'r'")
    pf.add("real time: control", WARN, "SCHED_FIFO 80: refused: EPERM\nthe run goes on without it")
    assert pf.status == 0 and pf.summary() == "all good (warnings: real time: control)"
    table = format_table(pf).splitlines()
    assert table[0].split() == ["CHECK", "RESULT", "DETAIL"]
    assert table[2].startswith("real time: control  warn    SCHED_FIFO 80")
    assert table[3].strip() == "the run goes on without it" and table[3].index("the") == table[2].index("SCHED")
    pf.add("ft (netft) 127.0.0.1:1", FAILED, "no RDT record")
    assert pf.status == 1 and pf.summary() == "did not answer or could not be opened: ft (netft) 127.0.0.1:1"
    pf.add("camera (opencv) cam.avi", FAILED, "camera.width/camera.height: …", config=True)
    assert pf.status == 2 and pf.summary() == "configuration error: camera (opencv) cam.avi"
