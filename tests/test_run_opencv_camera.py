"""`pbvic run` on the simulated cell with an OpenCV camera: the cell serves its rendered frames as an IP
camera (MJPEG over HTTP on 127.0.0.1, ``sim_backend/hardware.py --camera-mjpeg``), the supervisor hands the
stream's URL to the estimation process in place of the configured source, whose OpenCV grabber (FFmpeg's
VideoCapture, built by the device registry) opens it live. The press must meet the expected force within 2 N
(rendered frames), like the Zenoh camera's.

Timing is real on 2 shared cores: the assertions catch a broken loop, not a slow machine."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from pbvic.wire.zenoh_config import free_tcp_port
from conftest import press_scenario, run_figures, sim_env

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow

SCENARIO = press_scenario("run_press_opencv")  # the shortened paper press (tests/conftest.py)


def test_pbvic_run_presses_with_an_opencv_ip_camera(tmp_path):
    (tmp_path / "scenario.toml").write_text(SCENARIO)
    port = free_tcp_port()
    text = (ROOT / "deploy/config/sim-realtime.toml").read_text()
    text = text.replace('scenario = "../../pbvic/scenarios/paper.toml"', 'scenario = "scenario.toml"')
    text = text.replace('listen = ["tcp/127.0.0.1:7447"]', f'listen = ["tcp/127.0.0.1:{port}"]')
    # the robot's camera (an address off this machine: never opened, the cell's stream replaces it)
    text = text.replace('[devices.camera]\nkind = "zenoh"\n',
                        '[devices.camera]\nkind = "opencv"\nsource = "http://192.168.1.20/video.mjpg"\n'
                        'latency_s = 0.01\n')
    assert f":{port}" in text and 'kind = "opencv"' in text
    config = tmp_path / "deployment.toml"
    config.write_text(text)
    out = tmp_path / "out"
    p = subprocess.run([sys.executable, "-m", "pbvic.cli", "run", "--config", str(config), "--duration", "40",
                        "--out", str(out)], capture_output=True, text=True, cwd=ROOT, timeout=300,
                       env=sim_env())
    assert p.returncode == 0, p.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    (e,) = s["experiments"]
    print(run_figures("c4g x netft, opencv (MJPEG)", s))
    assert e["stable"], e["unstable_reason"]
    ss = e["steady_state"]
    assert abs(ss["force_error_N"]) <= 2.0, ss
    assert e["estimator"]["init_failures"] == 0
    assert s["errors"] == [] and "estimation process ended" not in p.stderr  # never restarted
    # events counted with generous bounds (a loaded 2-core machine renders 640×480 in 10 … 150 ms)
    hw, est = s["processes"]["hardware"], s["processes"]["estimation"]
    assert hw["camera"]["pub_clients"] >= 1 and hw["camera"]["pub_sent"] >= 30, hw["camera"]
    assert est["frames"] >= 30 and est["estimates"] >= 0.9 * est["frames"], est
    assert s["timing"]["estimation"]["max_consecutive_frames_without_estimate"] <= 3
    log = (out / "estimation.log").read_text()
    assert "192.168.1.20" not in log  # the configured address was never tried
    print(f"\npbvic run (OpenCV IP camera): force {ss['force_normal_N']:.2f} N, error {ss['force_error_N']:.2f} N; "
          f"frames rendered {hw['camera']['frames']}, streamed {hw['camera']['pub_sent']}, estimated "
          f"{est['estimates']} of {est['frames']}")
