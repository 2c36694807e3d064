"""The IP-camera emulator (drivers/emulators/mjpeg_camera.py: MJPEG over HTTP on 127.0.0.1) on the wire, and
the OpenCV grabber opening it live as a network stream (FFmpeg's VideoCapture): frames, stamps (arrival minus
the configured latency), the newest frame after an idle reader, wait_for, a reconnect, a refused URL."""

from __future__ import annotations

import http.client
import socket
import threading
import time

import cv2
import numpy as np
import pytest

from drivers.emulators.mjpeg_camera import BOUNDARY, MjpegCamera
from drivers.opencv_grabber import CaptureConfigError, CaptureOpenError, OpenCVGrabber
from conftest import count_reads
from pbvic.types import Status

H, W = 240, 320


def level(k: int) -> int:
    """Frame k's grey level: uniform images survive JPEG exactly enough to read k back."""
    return 20 + (k * 9) % 210


def level_to_k(img: np.ndarray, k_max: int) -> int:
    """The frame number of ``img`` among the last 70 made (the levels repeat every 70 frames)."""
    v = float(np.median(img))
    return min(range(max(1, k_max - 69), k_max + 1), key=lambda k: abs(level(k) - v))


class Numbered:
    """A source of uniform frames 1, 2, 3, …, remembering when each was made (the server's monotonic clock)."""

    def __init__(self):
        self.k = 0
        self.made: dict[int, int] = {}
        self.lock = threading.Lock()

    def __call__(self) -> np.ndarray:
        with self.lock:
            self.k += 1
            self.made[self.k] = time.monotonic_ns()
            return np.full((H, W), level(self.k), np.uint8)


def read_part(f) -> tuple[dict, bytes]:
    """One multipart part from a file-like HTTP body: (headers, JPEG bytes)."""
    line = f.readline()
    while line in (b"\r\n", b"\n"):
        line = f.readline()
    assert line.strip() == f"--{BOUNDARY}".encode(), line
    headers = {}
    while True:
        line = f.readline().strip()
        if not line:
            break
        k, _, v = line.decode("ascii").partition(":")
        headers[k.strip().lower()] = v.strip()
    n = int(headers["content-length"])
    body = f.read(n)
    assert len(body) == n
    return headers, body


def test_wire_format_parts_snapshot_and_404():
    with MjpegCamera(fps=50.0) as cam:
        assert cam.url.startswith("http://127.0.0.1:") and cam.port > 0
        conn = http.client.HTTPConnection("127.0.0.1", cam.port, timeout=5)
        conn.request("GET", "/snapshot.jpg")
        r = conn.getresponse()
        assert r.status == 503  # no frame yet
        r.read()
        conn.close()
        img = np.random.default_rng(1).integers(0, 256, (H, W), dtype=np.uint8)
        img = cv2.GaussianBlur(img, (9, 9), 3)  # smooth: JPEG keeps it closely
        assert cam.publish(img, 123, seq=7)
        assert not cam.publish(np.zeros((2, 3, 7), np.float64), 1)  # not an image JPEG carries
        assert cam.counters["encode_failed"] == 1
        conn = http.client.HTTPConnection("127.0.0.1", cam.port, timeout=5)
        conn.request("GET", cam.path)
        r = conn.getresponse()
        assert r.status == 200
        assert r.getheader("Content-Type") == f"multipart/x-mixed-replace; boundary={BOUNDARY}"
        headers, jpeg = read_part(r)
        assert headers["content-type"] == "image/jpeg" and headers["x-frame-seq"] == "7"
        assert headers["x-timestamp-ns"] == "123"
        dec = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
        assert dec.shape == (H, W) and np.abs(dec.astype(int) - img).mean() < 2.0
        assert cam.publish(img[::-1], 456, seq=8)  # the next part comes when the next frame does
        headers, _ = read_part(r)
        assert headers["x-frame-seq"] == "8"
        conn.close()
        for path, status in (("/snapshot.jpg", 200), ("/other", 404)):
            c = http.client.HTTPConnection("127.0.0.1", cam.port, timeout=5)
            c.request("GET", path)
            rr = c.getresponse()
            assert rr.status == status, path
            body = rr.read()
            if status == 200:
                assert body[:2] == b"\xff\xd8"  # a JPEG
            c.close()
        assert cam.counters["not_found"] == 1 and cam.counters["snapshots"] == 1


def test_emulator_refuses_other_addresses():
    with pytest.raises(ValueError, match="loopback"):
        MjpegCamera(host="192.168.1.10")


@pytest.fixture
def numbered_stream():
    src = Numbered()
    cam = MjpegCamera(src, fps=26.0).start()
    yield cam, src
    cam.stop()


def test_opencv_opens_the_live_stream_and_stamps_arrival_minus_latency(numbered_stream):
    cam, src = numbered_stream
    latency_s = 0.02
    g = OpenCVGrabber(cam.url, grayscale=True, latency_s=latency_s)
    assert g.kind == "stream" and g.live
    with g:
        g.configure().activate()
        assert (g.width, g.height) == (W, H)
        seq, got = -1, []
        deadline = time.monotonic() + 20.0
        while len(got) < 40 and time.monotonic() < deadline:
            f = g.wait_for(seq, 2.0)
            if f.seq > seq and f.status is Status.OK:
                seq = f.seq
                got.append((f, time.monotonic_ns()))
        assert len(got) == 40, g.counters
        ks = []
        for f, t_seen in got:
            assert f.image.shape == (H, W) and f.image.dtype == np.uint8
            k = level_to_k(f.image, src.k)
            ks.append(k)
            # arrival minus the latency: after the frame was made (minus the latency), before it was seen
            assert src.made[k] - int(latency_s * 1e9) <= f.t_ns <= t_seen - int(latency_s * 1e9)
        assert ks == sorted(ks) and len(set(ks)) == len(ks)  # in order, each once
        assert [f.seq for f, _ in got] == sorted({f.seq for f, _ in got})


def test_an_idle_reader_gets_the_newest_frame_not_a_backlog(numbered_stream):
    cam, src = numbered_stream
    with OpenCVGrabber(cam.url, grayscale=True) as g:
        g.configure().activate()
        assert g.wait_for(-1, 10.0).status is Status.OK
        time.sleep(1.5)  # ~39 frames made meanwhile
        f = g.read()
        k = level_to_k(f.image, src.k)
        # VideoCapture read by nobody would give the frame of 1.5 s ago (TCP buffers): the grab thread drains
        assert src.k - k <= 3, (k, src.k)
        assert f.status is Status.OK
        assert g.counters.extra["overwritten"] > 20


def test_wait_for_sleeps_until_the_grab_thread_stores_a_frame(numbered_stream):
    cam, _ = numbered_stream
    with OpenCVGrabber(cam.url, grayscale=True) as g:
        g.configure().activate()
        f = g.wait_for(-1, 10.0)
        reads = count_reads(g)
        f2 = g.wait_for(f.seq, 5.0)
        assert f2.seq > f.seq and f2.status is Status.OK
        assert len(reads) <= 3  # woken by the frame, not polling (a 1 ms poll would read ~38 times)


def test_stream_ends_ages_out_and_reconnects():
    src = Numbered()
    cam = MjpegCamera(src, fps=26.0).start()
    port = cam.port
    g = OpenCVGrabber(cam.url, grayscale=True, timeout_s=2.0, reconnect_s=0.2, lost_after_s=0.5)
    try:
        g.configure().activate()
        f = g.wait_for(-1, 10.0)
        assert f.status is Status.OK
        cam.stop()  # the camera goes away (power cut, network)
        t0 = time.monotonic()
        while g.read().status is Status.OK and time.monotonic() - t0 < 10.0:
            time.sleep(0.05)
        assert g.read().status in (Status.STALE, Status.LOST)
        last = g.read().seq
        cam = MjpegCamera(src, fps=26.0, port=port).start()  # back on the same address
        f = g.wait_for(last, 20.0)
        assert f.seq > last and f.status is Status.OK, g.counters.extra
        assert g.counters.extra["reconnects"] >= 1
    finally:
        g.close()
        cam.stop()


def test_refused_url_is_a_clear_open_error_and_latency_only_for_streams():
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    g = OpenCVGrabber(f"http://127.0.0.1:{port}/video.mjpg", timeout_s=2.0)
    with pytest.raises(CaptureOpenError, match="cannot open the stream"):
        g.configure()
    g.close()
    with pytest.raises(CaptureConfigError, match="latency_s"):
        OpenCVGrabber("/tmp/x.avi", latency_s=0.01)
    with pytest.raises(CaptureConfigError, match="latency_s"):
        OpenCVGrabber("http://127.0.0.1:1/v.mjpg", latency_s=2.0)


def test_the_simulated_cell_serves_its_rendered_frames_as_an_ip_camera():
    """``sim_backend/hardware.py --camera-mjpeg``: the camera worker streams the rendered start pose from
    power-on (before any controller connects); it is the frame the lockstep world renders there."""
    import os

    os.environ.setdefault("MUJOCO_GL", "egl")
    from pbvic.config import parse_scenario
    from sim_backend.devices import make_devices
    from sim_backend.scenario import build_world
    from sim_backend.hardware import start_hardware_process

    scn = parse_scenario({"name": "ipcam", "seed": 2})
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:  # a C4G port nobody answers on: no arm
        s.bind(("127.0.0.1", 0))
        c4g_port = s.getsockname()[1]
    with start_hardware_process(c4g_port, scenario=scn, seconds=30.0, extra_args=("--camera-mjpeg",)) as hw:
        url = hw.info["camera_url"]
        assert url.startswith("http://127.0.0.1:") and hw.info["zenoh_endpoint"] is None
        with OpenCVGrabber(url, grayscale=True) as g:
            g.configure().activate()
            f = g.wait_for(-1, 20.0)
            assert f.status is Status.OK and f.image.shape == (480, 640)
            img = f.image.astype(int)
    world, _ = build_world(scn, render=True)
    _, _, _, cam = make_devices(world)
    try:
        ref = cam.render_now().astype(int)
    finally:
        cam.close()
    assert np.abs(img - ref).mean() < 2.0  # JPEG at quality 95 of the same render
    assert np.abs(img - ref).max() < 80 and img.std() > 10  # a scene, not a blank
