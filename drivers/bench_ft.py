"""Latency of the F/T drivers: one cycle = the sensor's packet leaves the sensor → the driver's ``read()``
returns it. Figures in µs.

* ``netft``: the emulator runs in **another process** (``python -m drivers.emulators.netft_emulator``) and logs
  ``time.monotonic_ns()`` right after each ``sendto``; CLOCK_MONOTONIC is system-wide on Linux, so the driver's
  process can subtract it. ``p50``/``p99`` = send → ``read()`` returned the record; ``send_to_stamp_*`` = send
  → the receive thread's arrival stamp (``t_ns``); ``stamp_to_read_*`` = stamp → read returned it.
* ``can_ft``: python-can's ``virtual`` channels exist only inside one process (module-level channel table in
  ``can/interfaces/virtual.py``), so the board emulator is a thread of this process. ``p50``/``p99`` = the
  emulator sent the second frame of the answer → ``read()`` returned the reading.

The consumer polls ``read()`` in a loop with ``time.sleep(20 µs)`` (the real 1 kHz control loop reads once per
tick; this measures how fresh a sample can be), so up to one poll interval (typically 60–100 µs here) is part
of every figure. ``read_call_*`` is the cost of one ``read()`` call.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time

import numpy as np

from pbvic.stats import percentiles

__all__ = ["bench_ft_drivers", "bench_netft", "bench_can_ft"]


def _stats(prefix: str, us) -> dict:
    return percentiles(us, prefix=prefix, with_n=False, digits=1)


def _consume(sensor, seconds: float):
    seen = []  # (seq, t_read_ns, t_stamp_ns)
    calls = []
    last = None
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        t0 = time.monotonic_ns()
        r = sensor.read()
        t1 = time.monotonic_ns()
        calls.append(t1 - t0)
        if r.ok and r.seq != last:
            last = r.seq
            seen.append((r.seq, t1, r.t_ns))
        time.sleep(20e-6)
    return seen, calls


def bench_netft(seconds: float = 2.0) -> dict:
    from drivers.netft import NetFTSensor

    fd, log_path = tempfile.mkstemp(prefix="netft-sends-", suffix=".json")
    os.close(fd)
    env = dict(os.environ)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    p = subprocess.Popen(
        [sys.executable, "-m", "drivers.emulators.netft_emulator", "--seconds", str(seconds + 30),
         "--log-sends", log_path],
        stdout=subprocess.PIPE, text=True, env=env, cwd=root,
    )
    try:
        ports = json.loads(p.stdout.readline())
        s = NetFTSensor(host="127.0.0.1", rdt_port=ports["rdt_port"], http_port=ports["http_port"],
                        local_host="127.0.0.1")
        s.configure().activate()
        time.sleep(0.1)
        seen, calls = _consume(s, seconds)
        counters = dict(s.counters.__dict__)
        s.close()
        p.send_signal(signal.SIGINT)
        out, _ = p.communicate(timeout=20)
        with open(log_path) as fh:
            sends = {ft: t for _, ft, t in json.load(fh)}
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        try:
            os.unlink(log_path)
        except OSError:
            pass
    cyc = [(tr - sends[q]) / 1e3 for q, tr, _ in seen if q in sends]
    arr = [(ts - sends[q]) / 1e3 for q, _, ts in seen if q in sends]
    rd = [(tr - ts) / 1e3 for _, tr, ts in seen]
    res = {**_stats("", cyc), "n": len(cyc), **_stats("send_to_stamp_", arr), **_stats("stamp_to_read_", rd),
           **_stats("read_call_", np.array(calls) / 1e3), "received": counters["received"], "lost": counters["lost"],
           "emulator": "separate process"}
    emu_counters = json.loads(out.strip().splitlines()[-1]) if out.strip() else {}
    res["emulator_sent"] = emu_counters.get("sent")
    return res


def bench_can_ft(seconds: float = 2.0) -> dict:
    from drivers.can_ft import CanFTSensor
    from drivers.emulators.can_ft_emulator import CanFTEmulator

    ch = f"bench-canft-{os.getpid()}-{time.monotonic_ns()}"
    emu = CanFTEmulator(ch, log_replies=False)
    emu.log_send_times = True
    emu.start()
    s = CanFTSensor(interface="virtual", channel=ch)
    try:
        s.configure().activate()
        time.sleep(0.1)
        seen, calls = _consume(s, seconds)
        s.close()
    finally:
        s.close()
        emu.stop()
    sends = emu.send_t_ns
    cyc = [(tr - sends[q]) / 1e3 for q, tr, _ in seen if q in sends]
    arr = [(ts - sends[q]) / 1e3 for q, _, ts in seen if q in sends]
    rd = [(tr - ts) / 1e3 for _, tr, ts in seen]
    return {**_stats("", cyc), "n": len(cyc), **_stats("send_to_stamp_", arr), **_stats("stamp_to_read_", rd),
            **_stats("read_call_", np.array(calls) / 1e3), "received": s.counters.received, "lost": s.counters.lost,
            "requests": s.counters.extra["requests"], "missed_polls": s.counters.extra["missed_polls"],
            "emulator": "thread in this process (python-can virtual channels do not cross processes)"}


def bench_ft_drivers(seconds: float = 2) -> dict:
    return {"netft": bench_netft(seconds), "can_ft": bench_can_ft(seconds)}


if __name__ == "__main__":
    print(json.dumps(bench_ft_drivers(float(sys.argv[1]) if len(sys.argv) > 1 else 2.0), indent=1))
