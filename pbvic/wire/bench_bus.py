"""One-way latency of an Estimate message between two processes over :class:`~pbvic.wire.bus.ZenohBus`.

A child process (``python -m pbvic.wire.bench_bus publish``) connects to this process's listening bus on
``tcp/127.0.0.1:<ephemeral>`` and publishes :class:`~pbvic.wire.messages.Estimate` messages on
``estimator/pose`` as the estimation process does (express, ``realtime`` priority, congestion DROP). Each
message is stamped ``t_ns = time.monotonic_ns()`` just before it is encoded and put. Here a thread blocks in
the receive of a ``RingChannel`` subscriber on the bus's session (the handler type ``latest()`` polls without
blocking; 256 deep here so that a stall of the loaded machine costs no sample), decodes the message strictly
and takes ``monotonic_ns() - t_ns``: encode + put + transport + channel + wake-up + decode. The monotonic
clock is system-wide, so the figure is valid across processes.

Messages are sent at 500 Hz (2 ms apart, well above the latency, so nothing queues) to collect 2000
samples after 200 warm-up messages in 4 s; a full run then sends 210 at the camera's 26 Hz, reported beside
it (``info.at_26hz``: higher on this VM, where idle threads and cores take longer to wake). Lost messages
are counted from the sequence numbers.

    python -m pbvic.wire.bench_bus [--quick]                     # the benchmark, JSON on stdout
    python -m pbvic.wire.bench_bus publish --connect EP --phases 200@500,2000@500 [--robot R]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import subprocess
import sys
import threading
import time

import numpy as np

from pbvic import SOURCE_ROOT
from pbvic.wire.bus import ZenohBus
from pbvic.wire.messages import Estimate
from pbvic.wire.zenoh_config import free_tcp_port
from pbvic.stats import percentiles
from pbvic.types import Status

__all__ = ["bench_estimate_latency", "expected_estimate", "END", "KEY"]

KEY = "estimator/pose"
END = b"end"  # the publisher's last payload (three times): the receiver stops there


def expected_estimate(seq: int, phase: int, t_ns: int) -> Estimate:
    """The estimate the publisher sends as number ``seq`` (deterministic: tests check the content)."""
    a = 0.01 * seq
    q = [math.cos(a / 2), 0.0, 0.0, math.sin(a / 2)]
    P = np.diag(1e-6 * (1.0 + np.arange(6.0))) + 1e-8 * (seq % 7)
    return Estimate(t_ns, seq, Status.OK, [1e-3 * seq, -0.2, 0.3], q, P, frame_seq=phase, points_used=8,
                    contact_rows=seq % 40)


def _parse_phases(text: str) -> list[tuple[int, float]]:
    out = []
    for part in text.split(","):
        n, _, hz = part.partition("@")
        out.append((int(n), float(hz)))
        if out[-1][0] < 0 or not out[-1][1] > 0:
            raise ValueError(f"phase {part!r}: expected COUNT@HZ with COUNT >= 0, HZ > 0")
    return out


def publish_main(argv: list[str] | None = None) -> int:
    """The child: connect (or listen), wait for a subscriber, send the phases, then END three times."""
    ap = argparse.ArgumentParser(prog="python -m pbvic.wire.bench_bus publish")
    ap.add_argument("--connect", action="append", default=[])
    ap.add_argument("--listen", action="append", default=[])
    ap.add_argument("--robot", default="bench")
    ap.add_argument("--phases", default="200@500,2000@500", help="COUNT@HZ,... sent one after the other")
    a = ap.parse_args(argv)
    phases = _parse_phases(a.phases)
    with ZenohBus(a.robot, listen=a.listen, connect=a.connect) as bus:
        pub = bus.publisher(KEY, realtime=True, express=True)
        if not pub.matched(10.0):
            print("no subscriber matched within 10 s", file=sys.stderr, flush=True)
            return 1
        print("ready", flush=True)
        seq = 0
        for phase, (n, hz) in enumerate(phases):
            period = 1.0 / hz
            t_next = time.monotonic()
            for _ in range(n):
                est = expected_estimate(seq, phase, 0)
                t_next += period
                time.sleep(max(0.0, t_next - time.monotonic()))
                pub.put(dataclasses.replace(est, t_ns=time.monotonic_ns()).encode())  # stamp, encode, put
                seq += 1
        for _ in range(3):
            time.sleep(0.02)
            pub.put(END)
        time.sleep(0.2)
        print(f"sent {seq} failed {pub.failed}", flush=True)
    return 0


def _child_env() -> dict:
    env = dict(os.environ)
    root = str(SOURCE_ROOT)
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    return env


def spawn_publisher(connect: str, phases: str, robot: str = "bench") -> subprocess.Popen:
    """Start the publishing child (connects to ``connect``)."""
    cmd = [sys.executable, "-m", "pbvic.wire.bench_bus", "publish", "--connect", connect, "--robot", robot,
           "--phases", phases]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_child_env())


def _stats(us: list[float]) -> dict:
    return percentiles(us, with_max=True)


def bench_estimate_latency(quick: bool = False, warmup: int = 200, samples: int = 2000, rate_hz: float = 500.0,
                           samples_26hz: int = 210) -> dict:
    """``{"zenoh_estimate_latency_us": {"p50", "p99"}, "zenoh_estimate_latency_info": {...}}``."""
    from zenoh.handlers import RingChannel

    if quick:
        warmup, samples, samples_26hz = 50, 300, 0
    phases = [(warmup, rate_hz), (samples, rate_hz)] + ([(samples_26hz, 26.0)] if samples_26hz else [])
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    lat: dict[int, list[float]] = {0: [], 1: [], 2: []}
    seqs: list[int] = []
    rejected = []
    with ZenohBus("bench", listen=[ep]) as bus:
        sub = bus.session.declare_subscriber(bus.key(KEY), RingChannel(256))  # no sample lost to a stall

        def receive() -> None:
            while True:
                data = sub.recv().payload.to_bytes()
                if data == END:
                    return
                d = Estimate.decode(data)
                t = time.monotonic_ns()
                if not d.ok:
                    rejected.append(d.reason)
                    continue
                lat[d.value.frame_seq].append((t - d.value.t_ns) / 1e3)
                seqs.append(d.value.seq)

        th = threading.Thread(target=receive, daemon=True)
        th.start()
        proc = spawn_publisher(ep, ",".join(f"{n}@{hz:g}" for n, hz in phases))
        try:
            expected_s = sum(n / hz for n, hz in phases)
            th.join(expected_s + 20.0)
            if th.is_alive():
                err = proc.stderr.read() if proc.poll() is not None else "(still running)"
                raise RuntimeError(f"bench_bus: the publisher did not finish in {expected_s + 20:.0f} s "
                                   f"({len(seqs)} received); its stderr: {err}")
            proc.wait(10.0)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(5.0)
        sent = sum(n for n, _ in phases)
    lost = sent - len(seqs)
    main = _stats(lat[1])
    info = {"rate_hz": rate_hz, "warmup": warmup, "samples": main["n"], "max_us": main["max"], "lost": lost,
            "rejected": len(rejected), "bytes": len(expected_estimate(0, 0, 0).encode()),
            "path": "encode, put (express, REAL_TIME, DROP), tcp loopback, RingChannel, thread wake-up, strict decode"}
    if samples_26hz:
        info["at_26hz"] = {k: v for k, v in _stats(lat[2]).items() if k in ("p50", "p99", "n", "max")}
    return {"zenoh_estimate_latency_us": {"p50": main["p50"], "p99": main["p99"]},
            "zenoh_estimate_latency_info": info}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "publish":
        return publish_main(argv[1:])
    ap = argparse.ArgumentParser(prog="python -m pbvic.wire.bench_bus")
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args(argv)
    print(json.dumps(bench_estimate_latency(quick=a.quick), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
