"""``FrameGrabber.wait_for(after_seq, timeout_s)``, the one method the estimation process waits on, for every
grabber kind: the OpenCV grabber (a video file paced in real time, and "as fast as read"), the Zenoh image
grabber, the features camera (a smart camera's ``Features`` on ``camera/features``, built by the device
registry) and the simulation camera. Each wakes on its frame (it does not poll: ``read`` is counted), gives
the newest frame with a larger seq, and returns at the timeout, also when nothing can come (no spinning)."""

from __future__ import annotations

import threading
import time


import cv2
import numpy as np
import pytest

from drivers.opencv_grabber import OpenCVGrabber
from drivers.zenoh_frames import (FramePublisher, ZenohFeatureCamera, ZenohFrameGrabber, features_key,
                                  free_tcp_port)
from pbvic.config.deployment import ZenohCameraConfig
from pbvic.wire.bus import ZenohBus
from pbvic.devices import build_device
from pbvic.wire.messages import Features
from pbvic.types import Status
from conftest import count_reads



@pytest.fixture
def video(tmp_path):
    """A 12-frame 26 fps MJPG AVI; frame i is a uniform grey of 10 + 20 i."""
    path = str(tmp_path / "v.avi")
    w = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 26.0, (160, 120))
    assert w.isOpened()
    for i in range(12):
        w.write(np.full((120, 160, 3), 10 + 20 * i, np.uint8))
    w.release()
    return path


def test_opencv_file_realtime_wakes_per_frame_and_returns_at_its_end(video):
    with OpenCVGrabber(video, grayscale=True) as g:
        g.configure().activate()
        reads = count_reads(g)
        seq, levels = -1, []
        while True:
            f = g.wait_for(seq, 5.0)
            if f.seq <= seq:
                break
            assert f.status is Status.OK
            seq = f.seq
            levels.append(int(np.median(f.image)))
        t0 = time.monotonic()
        f = g.wait_for(seq, 0.5)  # the file has ended: the timeout is waited out (a caller's loop never spins)
        assert time.monotonic() - t0 >= 0.5 and f.status is Status.LOST and g.eof
    assert seq == 11 and all(abs(lv - (10 + 20 * i)) <= 3 for i, lv in enumerate(levels)), levels
    # paced at 26 fps, woken by each frame: about one read per frame (a 1 ms poll: ~38 per frame)
    assert len(reads) <= 3 * 13


def test_opencv_fast_playback_gives_the_next_frame_per_call(video):
    with OpenCVGrabber(video, grayscale=True, playback="fast") as g:
        g.configure().activate()
        seqs = [g.wait_for(s - 1, 5.0).seq for s in range(12)]
        assert seqs == list(range(12))
        t0 = time.monotonic()
        assert g.wait_for(11, 0.3).status is Status.LOST and time.monotonic() - t0 >= 0.3


def test_an_inactive_grabber_waits_out_the_timeout_without_spinning(video):
    g = OpenCVGrabber(video)
    reads = count_reads(g)
    t0 = time.monotonic()
    f = g.wait_for(-1, 0.5)
    assert f.status is Status.LOST and f.seq == -1 and time.monotonic() - t0 >= 0.5
    assert len(reads) <= 3


@pytest.fixture
def zenoh_pair():
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    made = []

    def make(grabber_cls, **kw):
        pub_bus = ZenohBus("t", listen=[ep])
        made.append(pub_bus)
        sub_bus = ZenohBus("t", connect=[ep])
        made.append(sub_bus)
        g = grabber_cls("t", session=sub_bus.session, **kw)
        made.insert(0, g)
        g.configure().activate()
        return pub_bus, g

    yield make
    for m in made:
        m.close()


def test_zenoh_image_grabber_wakes_on_the_frame_and_times_out_without_one(zenoh_pair):
    pub_bus, g = zenoh_pair(ZenohFrameGrabber, expect_shape=(48, 64))
    reads = count_reads(g)
    t0 = time.monotonic()
    f = g.wait_for(-1, 0.5)  # nobody publishes yet
    assert f.status is Status.LOST and time.monotonic() - t0 >= 0.5
    assert len(reads) <= 3
    pub = FramePublisher("t", session=pub_bus.session, use_shm=False)
    try:
        assert pub.wait_matching(10.0)
        img = np.arange(48 * 64, dtype=np.uint8).reshape(48, 64)
        result = {}
        waiter = threading.Thread(target=lambda: result.update(f=g.wait_for(-1, 10.0)))
        waiter.start()
        time.sleep(0.2)
        n = len(reads)
        assert pub.publish(img, time.monotonic_ns(), seq=5)
        waiter.join(10.0)
        assert result["f"].seq == 5 and result["f"].status is Status.OK and np.array_equal(result["f"].image, img)
        assert len(reads) - n <= 2  # woken once by the frame
    finally:
        pub.close()


def test_features_camera_through_the_registry_wait_for_statuses_and_malformed():
    cfg = ZenohCameraConfig(kind="zenoh", payload="features")
    assert cfg.driver_key() == "zenoh_features"
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    with ZenohBus("t", listen=[ep]) as pub_bus, ZenohBus("t", connect=[ep]) as sub_bus:
        g = build_device("camera", cfg, robot="t", session=sub_bus.session, rate_hz=26.0)
        assert isinstance(g, ZenohFeatureCamera) and g.key == features_key("t") == "pbvic/t/camera/features"
        assert g.lost_after_s == 1.0 and g.stale_after_s == 1.0  # late points are still points: LOST, not STALE
        try:
            g.configure().activate()
            pub = pub_bus.publisher("camera/features", realtime=True, express=True)
            assert pub.matched(10.0)
            pts = np.array([[100.0 + i, 200.0 - i] for i in range(8)])
            pts[3] = np.nan  # not seen
            reads = count_reads(g)
            pub.put(b"\x00garbage")  # malformed: dropped and counted, never a frame
            pub.put(Features(1, 2, Status.OK, pts).encode()[:-8])  # truncated
            t0 = time.monotonic()
            assert g.wait_for(-1, 0.5).status is Status.LOST and time.monotonic() - t0 >= 0.5
            assert g.counters.dropped_malformed == 2 and sum(g.counters.extra["rejected"].values()) == 2
            pub.put(Features(time.monotonic_ns(), 1, Status.OK, pts).encode())
            f = g.wait_for(-1, 10.0)
            assert f.seq == 1 and f.status is Status.OK and f.image is None
            assert np.array_equal(np.isnan(f.points), np.isnan(pts)) and np.allclose(f.points[~np.isnan(pts)],
                                                                                     pts[~np.isnan(pts)])
            # a frame the camera marked STALE stays STALE however fresh it is
            pub.put(Features(time.monotonic_ns(), 2, Status.STALE, pts).encode())
            f = g.wait_for(1, 10.0)
            assert f.seq == 2 and f.status is Status.STALE
            assert len(reads) <= 8
            assert g.counters.received == 2 and g.counters.lost == 0
            pub.put(Features(time.monotonic_ns(), 2, Status.OK, pts).encode())  # a repeat: dropped, counted
            assert g.wait_for(2, 0.5).seq == 2
            time.sleep(0.2)
            assert g.counters.duplicates == 1
        finally:
            g.close()


def test_sim_camera_wakes_when_another_thread_steps_the_world():
    from sim_backend import CameraConfig, SimCamera, SimWorld

    w = SimWorld()
    cam = SimCamera(w, CameraConfig(mode="features"))
    cam.configure().activate()
    first = cam.read()
    stop = threading.Event()

    def stepper():
        while not stop.is_set():
            w.step(1)
            time.sleep(0.0002)

    t = threading.Thread(target=stepper, daemon=True)
    try:
        t.start()
        f = cam.wait_for(first.seq, 20.0)
        assert f.seq > first.seq and f.points is not None and f.points.shape == (8, 2)
    finally:
        stop.set()
        t.join(5.0)
        cam.close()
