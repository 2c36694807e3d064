"""FramePublisher -> ZenohFrameGrabber over real Zenoh sessions on loopback (peer mode, explicit
tcp/127.0.0.1 endpoints, multicast scouting and gossip off)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

import zenoh  # noqa: F401

from drivers import frames_codec as codec  # noqa: E402
from drivers.zenoh_frames import (  # noqa: E402
    FramePublisher,
    ZenohFrameGrabber,
    frame_key,
    free_tcp_port,
    zenoh_config,
)
from pbvic.types import Status  # noqa: E402
from conftest import wait_until

H, W = 480, 640


def expected(seq: int) -> np.ndarray:
    return np.random.default_rng(seq).integers(0, 256, (H, W), dtype=np.uint8)


@pytest.fixture
def pair(request):
    made = []

    def make(robot="t", use_shm="auto", **grabber_kw):
        port = free_tcp_port()
        ep = f"tcp/127.0.0.1:{port}"
        pub = FramePublisher(robot, config=zenoh_config(listen=[ep]), use_shm=use_shm)
        made.append(pub)
        g = ZenohFrameGrabber(robot, config=zenoh_config(connect=[ep]), **grabber_kw)
        made.append(g)
        g.configure().activate()
        assert pub.wait_matching(10.0), "subscriber never matched on loopback"
        return pub, g

    yield make
    for m in reversed(made):
        m.close()


def test_stream_26hz_no_loss_exact_pixels(pair):
    pub, g = pair(expect_shape=(H, W))
    n = 52  # 2 s at 26 Hz
    images = [expected(i) for i in range(n)]
    stamps = {}
    seen = {}
    stop = threading.Event()

    def consumer():
        seq = -1
        while not stop.is_set():
            f = g.wait_for(seq, timeout_s=0.2)
            if f.seq > seq and f.image is not None:
                seq = f.seq
                seen[f.seq] = f

    th = threading.Thread(target=consumer, daemon=True)
    th.start()
    t_next = time.monotonic()
    for i in range(n):
        t_next += 1 / 26.0
        time.sleep(max(0.0, t_next - time.monotonic()))
        stamps[i] = time.monotonic_ns()
        assert pub.publish(images[i], stamps[i])
    assert wait_until(lambda: g.counters.received >= n, 10.0), g.counters
    stop.set()
    th.join(2.0)

    c = g.counters
    assert c.received == n and c.lost == 0 and c.dropped_malformed == 0 and c.duplicates == 0
    assert pub.stats["published"] == n and pub.stats["put_failed"] == 0
    if pub.shm_active:
        assert pub.stats["shm"] == n  # 307 kB frames go through shared memory
    # the consumer saw most frames (it is a latest-value reader on a loaded machine), every one exact
    assert len(seen) >= n // 2
    for seq, f in seen.items():
        assert f.t_ns == stamps[seq]
        assert f.image.shape == (H, W) and f.image.dtype == np.uint8 and not f.image.flags.writeable
        assert np.array_equal(f.image, images[seq])
    last = g.read()
    assert last.seq == n - 1 and np.array_equal(last.image, images[-1])
    assert last.status in (Status.OK, Status.STALE)


def test_plain_payloads_seq_gaps_duplicates_restart(pair):
    pub, g = pair(use_shm=False)
    assert not pub.shm_active and pub.shm_reason == "disabled"
    img = np.arange(48 * 64, dtype=np.uint8).reshape(48, 64)
    sent = [0, 1, 2, 5, 6, 6, 10, 9, 11]  # gaps 2 + 3, one repeat, one out of order
    # one at a time (the publisher drops under congestion, right for a live camera, so a burst on a loaded
    # machine may lose frames before the grabber sees them): each arrival is counted as received or duplicate
    for i, s in enumerate(sent):
        assert pub.publish(img, time.monotonic_ns(), seq=s)
        assert wait_until(lambda: g.counters.received + g.counters.duplicates == i + 1, 10.0), g.counters
    assert g.read().seq == 11
    c = g.counters
    assert c.received == 7 and c.lost == 5 and c.duplicates == 2 and c.dropped_malformed == 0
    assert pub.stats["plain"] == len(sent) and pub.stats["shm"] == 0
    # a publisher restart (back to 0) is accepted, not taken as an old duplicate
    assert pub.publish(img, time.monotonic_ns(), seq=0)
    assert wait_until(lambda: g.read().seq == 0)
    assert g.counters.extra["restarts"] == 1
    f = g.read()
    assert f.status is Status.OK and np.array_equal(f.image, img)


def test_malformed_payloads_dropped_and_counted(pair):
    pub, g = pair(expect_shape=(H, W))
    good = codec.encode(expected(1), seq=1, t_ns=time.monotonic_ns())
    small = codec.encode(np.zeros((240, 320), np.uint8), seq=2, t_ns=1)
    bad_version = bytearray(good)
    bad_version[4] = 9
    bad = {
        "short": [b"", b"PBVF"],
        "magic": [b"XXXX" + good[4:], np.random.default_rng(3).bytes(1000)],
        "version": [bytes(bad_version)],
        "size": [good[:-1], good + b"\0", good[: codec.HEADER_SIZE + 100]],
        "dims": [small],
    }
    # one at a time: the publisher's congestion control is DROP (right for a live camera), so a burst of
    # 300 kB payloads on a loaded machine may lose some before they reach the grabber's parser
    n = 0
    for payloads in bad.values():
        for p in payloads:
            assert pub.publish_raw(p)
            n += 1
            assert wait_until(lambda: g.counters.dropped_malformed >= n, 10.0), g.counters
    # and raw puts from the session itself (not the declared publisher)
    pub.session.put(frame_key("t"), b"garbage" * 10)
    n_bad = sum(len(v) for v in bad.values()) + 1
    assert wait_until(lambda: g.counters.dropped_malformed >= n_bad, 10.0), g.counters
    assert g.read().status is Status.LOST  # nothing valid yet
    # stamped now: the malformed ones above may take longer than the 0.1 s staleness on a loaded machine
    assert pub.publish_raw(codec.encode(expected(1), seq=1, t_ns=time.monotonic_ns()))
    f = g.wait_for(-1, timeout_s=5.0)
    assert f.status is Status.OK and f.seq == 1 and np.array_equal(f.image, expected(1))
    time.sleep(0.05)
    c = g.counters
    assert c.dropped_malformed == n_bad and c.received == 1 and c.extra["callback_errors"] == 0
    rejected = c.extra["rejected"]
    for reason, payloads in bad.items():
        want = len(payloads) + (1 if reason == "magic" else 0)
        assert rejected[reason] == want, (reason, dict(rejected))


def test_staleness_and_lost(pair):
    pub, g = pair(stale_after_s=0.05, lost_after_s=0.25)
    assert g.read().status is Status.LOST and g.read().seq == -1
    img = np.full((10, 20, 3), 7, np.uint8)
    pub.publish(img, time.monotonic_ns())
    f = g.wait_for(-1, timeout_s=5.0)
    assert f.seq == 0 and f.image.shape == (10, 20, 3)
    time.sleep(0.1)
    assert g.read().status is Status.STALE
    time.sleep(0.2)
    lost = g.read()
    assert lost.status is Status.LOST and lost.image is None
    g.deactivate()
    assert g.read().status is Status.LOST


def test_config_is_loopback_safe():
    c = zenoh_config(listen=["tcp/127.0.0.1:7447"])
    assert c.get_json("scouting/multicast/enabled") == "false"
    assert c.get_json("scouting/gossip/enabled") == "false"
    assert c.get_json("mode") == '"peer"'
    with pytest.raises(ValueError, match="loopback"):
        zenoh_config(connect=["tcp/192.168.1.10:7447"])
    with pytest.raises(ValueError, match="explicit"):
        zenoh_config()
    zenoh_config(connect=["tcp/10.0.0.2:7447"], allow_remote=True)
    assert frame_key("r1") == "pbvic/r1/camera/frame"
    with pytest.raises(ValueError):
        frame_key("a/b")


def test_bench_frames_smoke():
    from drivers.bench_frames import bench_frames

    r = bench_frames(seconds=0.5, mode="inprocess")
    lat = r["zenoh_frame_640x480_ms"]
    info = r["zenoh_frame_640x480_info"]
    assert set(lat) == {"p50", "p99"}
    assert info["samples"] >= info["published"] // 2 and info["lost"] == 0
    assert 0 < lat["p50"] <= lat["p99"] < 500  # loopback; generous for a loaded 2-core machine


def test_cli_streams_a_video_file(tmp_path):
    import os
    import subprocess
    import sys

    import cv2

    path = tmp_path / "clip.avi"
    wr = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 26.0, (160, 120))
    for i in range(8):
        wr.write(np.full((120, 160, 3), 20 * i + 10, np.uint8))
    wr.release()
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    g = ZenohFrameGrabber("cli", config=zenoh_config(listen=[ep]), expect_shape=(120, 160))
    with g:
        g.configure().activate()
        root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        env = dict(os.environ, PYTHONPATH=root + os.pathsep + os.environ.get("PYTHONPATH", ""))
        out = subprocess.run(
            [sys.executable, "-m", "drivers.zenoh_frames", "publish", "--video", str(path), "--gray",
             "--robot", "cli", "--connect", ep, "--seconds", "15"],
            capture_output=True, text=True, timeout=30, env=env,
        )
        assert out.returncode == 0, out.stdout + out.stderr
        assert "'published': 8" in out.stdout
        assert wait_until(lambda: g.counters.received == 8, 5.0), g.counters
        f = g.read()
        assert f.seq == 7 and f.image.shape == (120, 160) and abs(int(np.median(f.image)) - 150) < 4
        assert g.counters.lost == 0 and g.counters.dropped_malformed == 0
