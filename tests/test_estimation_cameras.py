"""The estimation process (pbvic/runtime/processes/estimation_process.py) with an OpenCV camera, built by the device
registry as on the robot PC: from a video file of rendered frames of the paper's plate (cv2.VideoWriter), and
live from an IP camera (the MJPEG-over-HTTP emulator on 127.0.0.1 serving the same rendered frames, opened by
FFmpeg's VideoCapture). The process runs its real loop (``camera.wait_for``) on a memory bus; the estimates it
publishes on ``estimator/pose`` must be the paper's plate (vision only here: no control process sends rows,
so the estimate carries the calibration error the scenario gives the camera, ~16 mm)."""

from __future__ import annotations

import threading
import time
from pathlib import Path


import cv2
import numpy as np
import pytest

from drivers.emulators.mjpeg_camera import MjpegCamera
from drivers.opencv_grabber import OpenCVGrabber
from pbvic.config import load_scenario
from pbvic.config.deployment import load_deployment
from pbvic.wire.bus import MemoryBus
from pbvic.runtime.processes.estimation_process import EstimationProcess
from pbvic.wire.messages import Estimate

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "pbvic/scenarios/paper.toml"


@pytest.fixture(scope="module")
def paper_frames():
    """24 rendered 640×480 grey frames of the paper's scenario at its start (arm held at the start pose), and
    the plate's true position in the base frame."""
    from sim_backend.devices import make_devices
    from sim_backend.scenario import build_world

    world, _ = build_world(load_scenario(PAPER), render=True)
    _, _, _, cam = make_devices(world)
    cam.configure()
    cam.activate()
    frames, seq = [], -1
    try:
        while len(frames) < 24:
            world.step(38)
            f = cam.read()
            if f.seq != seq and f.image is not None:
                seq = f.seq
                frames.append(np.array(f.image))
        p_true, _, _ = world.object_pose()
    finally:
        cam.close()
    assert frames[0].shape == (480, 640) and frames[0].dtype == np.uint8
    return frames, np.asarray(p_true)


def deployment(tmp_path: Path, camera_toml: str):
    """deploy/config/sim-realtime.toml with its scenario made absolute and its camera replaced."""
    text = (ROOT / "deploy/config/sim-realtime.toml").read_text()
    text = text.replace('scenario = "../../pbvic/scenarios/paper.toml"', f'scenario = "{PAPER}"')
    head, sep, tail = text.partition('[devices.camera]\nkind = "zenoh"\n')
    assert sep, "the shipped config's camera section moved"
    path = tmp_path / "deployment.toml"
    path.write_text(head + "[devices.camera]\n" + camera_toml + tail)
    return load_deployment(path)


def run_estimation(dep, want: int = 15, timeout_s: float = 60.0, overrides: dict | None = None):
    """Run the estimation process until it published ``want`` estimates (or the timeout): (estimates, final,
    camera)."""
    bus = MemoryBus(dep.robot)
    q = bus.queue("estimator/pose", 1024)
    proc = EstimationProcess(dep, bus, overrides)
    stop = threading.Event()
    estimates, out = [], {}
    try:
        proc.activate()
        t = threading.Thread(target=lambda: out.update(final=proc.run(stop, rows_wait_s=0.002)), daemon=True)
        t.start()
        deadline = time.monotonic() + timeout_s
        while len(estimates) < want and time.monotonic() < deadline and t.is_alive():
            for _, payload in q.drain():
                d = Estimate.decode(payload)
                assert d.ok, d.reason
                estimates.append(d.value)
            time.sleep(0.05)
        stop.set()
        t.join(20.0)
        assert not t.is_alive()
    finally:
        proc.close()
        bus.close()
    return estimates, out["final"], proc.camera


def check_plate(estimates, final, p_true, want: int = 15):
    assert len(estimates) >= want, final
    assert final["init_failures"] == 0 and final["estimates"] >= want, final
    p = np.array([e.p for e in estimates[-8:]])
    print(f"\n{len(estimates)} estimates of {final['frames']} frames; plate error {np.round((p.mean(axis=0) - p_true) * 1e3, 1)} mm")
    assert np.abs(p - p_true).max() < 0.03, (p.mean(axis=0), p_true)  # the calibration error: ~16 mm
    assert np.ptp(p, axis=0).max() < 0.005  # settled: one plate, not a drift
    assert all(e.points_used >= 6 for e in estimates[-8:])
    seqs = [e.frame_seq for e in estimates]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)  # each frame once, in order


def test_estimation_process_with_an_opencv_camera_on_a_video_file(tmp_path, paper_frames):
    frames, p_true = paper_frames
    video = tmp_path / "paper.avi"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 26.0, (640, 480))
    assert w.isOpened()
    for img in frames:
        w.write(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
    w.release()
    dep = deployment(tmp_path, f'kind = "opencv"\nsource = "{video}"\nloop = true\n')
    estimates, final, cam = run_estimation(dep)
    assert isinstance(cam, OpenCVGrabber) and cam.kind == "file"
    check_plate(estimates, final, p_true)
    assert final["frames"] >= len(estimates)


def test_estimation_process_with_a_live_ip_camera_stream(tmp_path, paper_frames):
    frames, p_true = paper_frames
    k = [0]

    def source():
        k[0] += 1
        return frames[k[0] % len(frames)]

    with MjpegCamera(source, fps=26.0, quality=95) as ipcam:
        # the configured source is the robot's camera; the simulated one is handed over as an override, as
        # pbvic run does for the simulated cell
        dep = deployment(tmp_path, 'kind = "opencv"\nsource = "http://192.168.1.20/video.mjpg"\nlatency_s = 0.005\n')
        estimates, final, cam = run_estimation(dep, overrides={"camera": {"source": ipcam.url}})
        assert ipcam.counters["clients"] == 1 and ipcam.counters["sent"] >= len(estimates)
    assert isinstance(cam, OpenCVGrabber) and cam.kind == "stream" and cam.latency_ns == 5_000_000
    check_plate(estimates, final, p_true)
    # stamped at arrival minus the latency: each estimate is for a frame that came before it was published
    assert all(0 < time.monotonic_ns() - e.t_ns < 60e9 for e in estimates)


def test_camera_config_keys_are_checked_and_reach_the_driver(tmp_path):
    from pbvic.config import ConfigError
    from pbvic.devices import build_device

    dep = deployment(tmp_path, 'kind = "opencv"\nsource = "rtsp://127.0.0.1:8554/cam"\nlatency_s = 0.04\nfps = 25\n')
    g = build_device("camera", dep.devices.camera)
    assert isinstance(g, OpenCVGrabber) and g.kind == "stream" and g.latency_ns == 40_000_000 and g.grayscale
    for bad, key in (('latency_s = 2.0', "latency_s"), ('playback = "asap"', "playback")):
        with pytest.raises(ConfigError, match=key):
            deployment(tmp_path, f'kind = "opencv"\nsource = "x.avi"\n{bad}\n')
    dep = deployment(tmp_path, 'kind = "opencv"\nsource = "x.avi"\nlatency_s = 0.01\n')
    with pytest.raises(ConfigError, match="latency_s applies to network streams"):
        build_device("camera", dep.devices.camera)
