"""OpenCVGrabber on hardware-free sources (PROTOCOLS.md §4.5): a synthetic 26 fps MJPG .avi read back with
CAP_FFMPEG, and a PNG sequence with a sidecar CSV of exposure stamps read with CAP_IMAGES."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from drivers.opencv_grabber import (
    CaptureConfigError,
    CaptureOpenError,
    OpenCVGrabber,
    gstreamer_available,
)
from pbvic.interfaces import LifecycleState
from pbvic.types import Status

FPS = 26.0
PERIOD_NS = 1e9 / FPS
N_AVI = 20
W, H = 320, 240


def level(i: int) -> int:
    return (12 * i + 8) % 250


@pytest.fixture(scope="module")
def avi(tmp_path_factory):
    path = tmp_path_factory.mktemp("avi") / "synthetic.avi"
    wr = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (W, H), isColor=True)
    assert wr.isOpened()
    for i in range(N_AVI):
        img = np.full((H, W, 3), level(i), np.uint8)
        cv2.putText(img, str(i), (10, 40), cv2.FONT_HERSHEY_SIMPLEX, 1.0, (255, 255, 255), 2)
        wr.write(img)
    wr.release()
    return str(path)


def write_sequence(d, n, stamps, counters=None, header=True):
    for i in range(n):
        cv2.imwrite(str(d / f"f_{i:04d}.png"), np.full((48, 64), (i * 17) % 256, np.uint8))
    with open(d / "t.csv", "w") as f:
        if counters is None:
            f.write("t_ns\n" if header else "")
            f.writelines(f"{t}\n" for t in stamps)
        else:
            f.write("frame,t_ns\n" if header else "")
            f.writelines(f"{c},{t}\n" for c, t in zip(counters, stamps))
    return str(d / "f_%04d.png"), str(d / "t.csv")


def test_file_fast_timestamps_pixels_and_end_of_file(avi):
    start = 5_000_000_000
    g = OpenCVGrabber(avi, playback="fast", grayscale=True, start_ns=start)
    with g:
        g.configure().activate()
        assert g.kind == "file" and g.rate_hz == pytest.approx(FPS)
        for i in range(N_AVI):
            f = g.read()
            assert f.status is Status.OK and f.seq == i
            assert abs(f.t_ns - (start + i * PERIOD_NS)) < 1e6  # PTS within 1 ms
            assert f.image.shape == (H, W) and f.image.dtype == np.uint8
            assert not f.image.flags.writeable
            assert abs(float(np.median(f.image)) - level(i)) < 4  # MJPG is lossy, flat areas survive
        end = g.read()
        assert end.status is Status.LOST and end.image is None and end.seq == N_AVI - 1
        assert g.eof and g.read().status is Status.LOST
        assert g.counters.received == N_AVI and g.counters.lost == 0
        assert g.counters.extra["dropped_ts_gap"] == 0


def test_file_colour_and_loop_keeps_time_running(avi):
    g = OpenCVGrabber(avi, playback="fast", loop=True, start_ns=0)
    with g:
        g.configure().activate()
        frames = [g.read() for _ in range(2 * N_AVI + 3)]
    assert all(f.status is Status.OK for f in frames)
    assert frames[0].image.shape == (H, W, 3)
    assert [f.seq for f in frames] == list(range(2 * N_AVI + 3))
    dt = np.diff([f.t_ns for f in frames])
    assert np.all(np.abs(dt - PERIOD_NS) < 1e6)  # one period across each wrap too
    assert g.counters.extra["loops"] == 2 and not g.eof and g.counters.lost == 0


def test_realtime_keeps_only_the_freshest_frame(avi):
    g = OpenCVGrabber(avi, playback="realtime", grayscale=True)
    with g:
        g.configure()
        t0 = time.monotonic_ns()
        g.activate()
        time.sleep(0.35)  # ~9 periods without reading
        f = g.read()
        now = time.monotonic_ns()
        assert f.status is Status.OK
        # the freshest, not the oldest queued frame: ~9 frames in, allow a loaded machine
        assert 4 <= f.seq <= N_AVI - 1
        assert g.counters.extra["overwritten"] >= 3
        assert 0 <= now - f.t_ns < g.stale_after_s * 1e9  # exposure stamp on the monotonic clock
        assert abs((f.t_ns - t0) - f.seq * PERIOD_NS) < 0.1e9  # paced at the native rate
        assert abs(float(np.median(f.image)) - level(f.seq)) < 4  # image and stamp belong together
        same = g.read()
        assert same.seq >= f.seq
        deadline = time.monotonic() + 3.0
        while not g.eof and time.monotonic() < deadline:
            time.sleep(0.02)
        assert g.eof
        last = g.read()
        assert last.status is Status.LOST and last.image is None and last.seq == N_AVI - 1
        assert g.counters.received == N_AVI  # every frame was taken, only the freshest kept


def test_image_sequence_timestamp_gap_counts_dropped_frames_and_goes_stale(tmp_path):
    # 10 frames; seven camera frames are missing between image 4 and image 5 (exposure stamp gap 8 periods)
    p = int(PERIOD_NS)
    stamps = [i * p for i in range(5)] + [(i + 7) * p for i in range(5, 10)]
    pattern, csv_path = write_sequence(tmp_path, 10, [1_000_000 + t for t in stamps])
    g = OpenCVGrabber(pattern, timestamps_csv=csv_path, playback="fast", fps=FPS, start_ns=0)
    with g:
        g.configure().activate()
        assert g.kind == "images"
        frames = [g.read() for _ in range(10)]
        assert g.read().status is Status.LOST
    assert all(f.status is Status.OK for f in frames)
    assert [f.t_ns for f in frames] == stamps  # re-based on the first CSV row
    assert [f.seq for f in frames] == [0, 1, 2, 3, 4, 12, 13, 14, 15, 16]
    assert g.counters.lost == 7 and g.counters.extra["dropped_ts_gap"] == 7
    assert frames[5].image[0, 0] == (5 * 17) % 256  # grey PNG stays H×W

    # the same sequence in real time: during the pause the latest frame goes STALE, then OK again
    g = OpenCVGrabber(pattern, timestamps_csv=csv_path, playback="realtime", fps=FPS, stale_after_s=0.06)
    with g:
        g.configure().activate()
        deadline = time.monotonic() + 2.0
        f = g.read()
        while f.seq < 4 and time.monotonic() < deadline:
            time.sleep(0.005)
            f = g.read()
        assert f.seq == 4  # frame 4 is followed by an 8-period pause (~308 ms)
        time.sleep(max(0.0, (f.t_ns + 0.12e9 - time.monotonic_ns()) / 1e9))
        mid = g.read()
        assert mid.status is Status.STALE and mid.seq == 4 and mid.image is not None
        while not g.eof and time.monotonic() < deadline:
            time.sleep(0.01)
        assert g.eof and g.counters.lost == 7


def test_frame_counter_gap_is_counted_once(tmp_path):
    p = int(PERIOD_NS)
    counters = [100, 101, 102, 105, 106]  # two frames lost by the camera, stamps agree
    stamps = [(c - 100) * p for c in counters]
    pattern, csv_path = write_sequence(tmp_path, 5, stamps, counters=counters, header=False)
    g = OpenCVGrabber(pattern, timestamps_csv=csv_path, playback="fast", fps=FPS, absolute_timestamps=True)
    with g:
        g.configure().activate()
        frames = [g.read() for _ in range(5)]
    assert [f.seq for f in frames] == counters
    assert [f.t_ns for f in frames] == stamps
    assert g.counters.extra["dropped_counter"] == 2 and g.counters.extra["dropped_ts_gap"] == 2
    assert g.counters.lost == 2


def test_read_never_raises_outside_active():
    g = OpenCVGrabber("/nonexistent/file.avi")
    assert g.read().status is Status.LOST
    with pytest.raises(FileNotFoundError, match="not found"):
        g.configure()
    assert g.state is LifecycleState.ERROR and "not found" in g.error
    assert g.read().status in (Status.LOST, Status.ERROR)
    g.close()


@pytest.mark.parametrize(
    "kwargs, exc",
    [
        (dict(source="/nonexistent/f_%04d.png"), FileNotFoundError),
        (dict(source="/dev/video97"), FileNotFoundError),
        (dict(source=57, kind="v4l2"), CaptureOpenError),
    ],
)
def test_clear_errors(kwargs, exc):
    g = OpenCVGrabber(**kwargs)
    with pytest.raises(exc):
        g.configure()
    assert g.state is LifecycleState.ERROR
    g.close()


def test_missing_csv_corrupt_file_and_gstreamer(tmp_path):
    pattern, _ = write_sequence(tmp_path, 2, [0, 1])
    with pytest.raises(FileNotFoundError, match="CSV"):
        OpenCVGrabber(pattern, timestamps_csv=str(tmp_path / "nope.csv")).configure()
    bad = tmp_path / "garbage.avi"
    bad.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    with pytest.raises(CaptureOpenError):
        OpenCVGrabber(str(bad)).configure()
    (tmp_path / "back.csv").write_text("t_ns\n10\n5\n")
    with pytest.raises(CaptureConfigError, match="backwards"):
        OpenCVGrabber(pattern, timestamps_csv=str(tmp_path / "back.csv")).configure()
    g = OpenCVGrabber("videotestsrc ! videoconvert ! appsink")
    assert g.kind == "gstreamer"
    if not gstreamer_available():  # the pip wheel: a pipeline is a clear configuration error
        with pytest.raises(CaptureConfigError, match="GStreamer"):
            g.configure()
    with pytest.raises(CaptureConfigError):
        OpenCVGrabber("x.avi", playback="sometimes")


def test_realtime_pause_and_resume_is_not_a_drop(avi):
    g = OpenCVGrabber(avi, playback="realtime", grayscale=True)
    with g:
        g.configure().activate()
        time.sleep(0.12)
        g.deactivate()
        assert g.read().status is Status.LOST  # not streaming
        before = g.read().seq
        time.sleep(0.25)  # a pause of ~6 periods
        g.activate()
        seqs = []
        deadline = time.monotonic() + 3.0
        while not g.eof and time.monotonic() < deadline:
            f = g.read()
            if f.image is not None and (not seqs or f.seq != seqs[-1]):
                seqs.append(f.seq)
                assert abs(float(np.median(f.image)) - level(f.seq)) < 4
            time.sleep(0.005)
    assert g.eof and seqs and seqs[0] > before and seqs[-1] == N_AVI - 1
    assert g.counters.lost == 0 and g.counters.received == N_AVI  # nothing skipped, no false drops
