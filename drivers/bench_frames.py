"""Latency of a 640×480 grey frame from ``FramePublisher.publish`` to ``ZenohFrameGrabber`` read, over
loopback Zenoh.

The publisher stamps ``t_ns = time.monotonic_ns()`` just before encoding and putting the frame; a reader
thread blocks in ``grabber.wait_for`` and takes ``monotonic_ns() - t_ns`` when the frame is readable. That
covers encode + copy into SHM (or bytes) + transport + strict decode + hand-over to the reader. The
monotonic clock is system-wide, so the figure is valid across processes.

``mode="process"`` (default) runs the publisher in another process (``python -m drivers.zenoh_frames
publish --synthetic``), as deployed; ``mode="inprocess"`` keeps both sessions in this process (GIL shared).

    python -m drivers.bench_frames [--seconds 2] [--mode process|inprocess] [--rate 26]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time

import numpy as np

from pbvic.stats import percentiles
from drivers.zenoh_frames import FramePublisher, ZenohFrameGrabber, free_tcp_port, zenoh_config

__all__ = ["bench_frames"]

W, H = 640, 480


def _collect(g: ZenohFrameGrabber, stop: threading.Event, out: list[float]) -> None:
    seq = -1
    while not stop.is_set():
        f = g.wait_for(seq, timeout_s=0.2)
        if f.seq > seq and f.image is not None:
            out.append((time.monotonic_ns() - f.t_ns) / 1e6)
            seq = f.seq


def bench_frames(seconds: float = 2.0, mode: str = "process", rate_hz: float = 26.0,
                 use_shm: bool = True) -> dict:
    """Returns ``{"zenoh_frame_640x480_ms": {"p50", "p99"}, "zenoh_frame_640x480_info": {...}}``."""
    if mode not in ("process", "inprocess"):
        raise ValueError("mode must be 'process' or 'inprocess'")
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    lat: list[float] = []
    stop = threading.Event()
    proc = None
    pub = None
    shm_cfg = None if use_shm else False  # no_shm: also off in the transport (zenoh 1.10 would otherwise
    # move large plain puts into SHM by itself: transport/shared_memory/transport_optimization)
    g = ZenohFrameGrabber("bench", config=zenoh_config(connect=[ep], shared_memory=shm_cfg), expect_shape=(H, W),
                          rate_hz=rate_hz)
    shm = None
    published = None
    try:
        if mode == "process":
            cmd = [sys.executable, "-m", "drivers.zenoh_frames", "publish", "--robot", "bench",
                   "--synthetic", f"{W}x{H}", "--fps", str(rate_hz), "--listen", ep,
                   "--seconds", str(seconds + 5.0)]  # + time to match; we stop it when done
            if not use_shm:
                cmd.append("--no-shm")
            env = dict(os.environ)
            root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
            env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
            proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
            line = proc.stdout.readline()  # "publishing on ... (shm: on)": its session is listening
            shm = "shm: on" in line
        else:
            pub = FramePublisher("bench", config=zenoh_config(listen=[ep], shared_memory=shm_cfg), use_shm=use_shm)
        g.configure().activate()
        th = threading.Thread(target=_collect, args=(g, stop, lat), daemon=True)
        th.start()
        if mode == "process":
            t_end = time.monotonic() + 10.0
            while not lat and time.monotonic() < t_end:  # first frame (connection up)
                time.sleep(0.01)
            lat.clear()
            g.counters.lost = 0
            time.sleep(seconds)
        else:
            pub.wait_matching(10.0)
            shm = pub.shm_active
            rng = np.random.default_rng(0)
            img = rng.integers(0, 256, (H, W), dtype=np.uint8)
            n = int(seconds * rate_hz)
            t_next = time.monotonic()
            for _ in range(n):
                t_next += 1.0 / rate_hz
                time.sleep(max(0.0, t_next - time.monotonic()))
                pub.publish(img, time.monotonic_ns())
            published = n
            time.sleep(0.2)
        stop.set()
        th.join(2.0)
    finally:
        stop.set()
        lost, received = g.counters.lost, g.counters.received
        g.close()
        if pub is not None:
            pub.close()
        if proc is not None:
            proc.terminate()
            try:
                proc.wait(5.0)
            except subprocess.TimeoutExpired:  # pragma: no cover
                proc.kill()
    a = np.asarray(lat) if lat else np.asarray([np.nan])
    return {
        "zenoh_frame_640x480_ms": percentiles(lat, with_n=False),
        "zenoh_frame_640x480_info": {
            "mode": mode, "samples": len(lat), "lost": int(lost), "received": int(received),
            "published": published, "shm": shm, "rate_hz": rate_hz, "max_ms": float(np.max(a)),
        },
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m drivers.bench_frames")
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--mode", choices=["process", "inprocess"], default="process")
    ap.add_argument("--rate", type=float, default=26.0)
    ap.add_argument("--no-shm", action="store_true")
    a = ap.parse_args(argv)
    print(json.dumps(bench_frames(a.seconds, a.mode, a.rate, use_shm=not a.no_shm), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
