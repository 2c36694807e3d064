"""Benchmark of the arm drivers over loopback: one controller cycle = emulator sends the state, the driver
receives it, the application's ``wait_state()`` wakes and ``write()``s a command, the reply goes back.

``bench_arm_drivers(seconds=2)`` returns, per driver, the round-trip percentiles in µs as the emulated
controller measures them (``p50``/``p99``: send stamp → reply received; the emulator runs in another process),
the driver-side figures, cycles, loss and late / application-late counts. Driver side:

* ``socket_to_reply_us``: the kernel's receive stamp (SO_TIMESTAMPNS) → reply handed to the socket, the
  latency the controller's deadline applies to (``p50``, ``p99``, ``p99.9``, ``max``, ``n``);
* ``queue_us``: kernel stamp → ``recvmsg`` returned in the responder thread (scheduling and GIL waits);
* ``driver_p50`` / ``driver_p99``: ``recvmsg`` returned → reply handed to the socket (what a user-space
  arrival stamp sees; the figures of earlier versions);
* ``driver_late_replies``: replies later than the deadline by the kernel stamp, as the driver counts them.

``c4g_busy_app`` is the C4G run with an application thread in the driver's process that computes in pure
Python half of the time (2 ms bursts, 2 ms pauses) at the interpreter's default switch interval: the GIL
contention a controller computing in the process adds to the reply path.

``c4g_inline`` / ``c4g_inline_busy_app``: the same two runs with the inline responder
(``C4GArm(responder="inline")``): no driver thread, the command computed by ``serve``'s step in the thread that
received the state and sent at once (``states``: the steps with an OK state; ``app_late`` is 0 by
construction). ``c4g_inline`` is the control process's design: nothing else runs in that interpreter.
"""

from __future__ import annotations

import json
import math
import threading
import time

import numpy as np

from pbvic.types import JointCommand, Status

__all__ = ["bench_arm_drivers", "measure_stream", "BusyThread"]


class BusyThread:
    """A thread of pure-Python work: ``burst_s`` of computing (holding the GIL but for the interpreter's
    forced switches), then ``rest_s`` asleep, until ``stop()``."""

    def __init__(self, burst_s: float = 0.002, rest_s: float = 0.002):
        self.burst_s, self.rest_s = burst_s, rest_s
        self._stop = threading.Event()
        self.bursts = 0
        self._th = threading.Thread(target=self._run, name="busy-app", daemon=True)

    def _run(self) -> None:
        x = 0
        while not self._stop.is_set():
            t_end = time.perf_counter() + self.burst_s
            while time.perf_counter() < t_end:
                for i in range(100):
                    x += i * i
            self.bursts += 1
            time.sleep(self.rest_s)

    def __enter__(self):
        self._th.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._th.join(2.0)


def _loop(arm, seconds: float) -> int:
    n = 0
    q0 = None
    t_end = time.monotonic() + seconds
    t0 = time.monotonic_ns()
    while time.monotonic() < t_end:
        s = arm.wait_state(0.05)
        if s.status is not Status.OK:
            if s.status is Status.LOST and n:
                break
            continue
        if q0 is None:
            q0 = s.q.copy()
        t = (time.monotonic_ns() - t0) * 1e-9
        arm.write(JointCommand(s.t_ns, q0 + 0.01 * math.sin(2 * math.pi * 0.5 * t) * np.ones(len(q0))))
        n += 1
    return n


def _r(d: dict) -> dict:
    return {k: (round(v, 1) if isinstance(v, float) else v) for k, v in d.items()}


def _serve(arm, seconds: float) -> int:
    """The inline responder's loop: the same command as :func:`_loop`, computed in ``serve``'s step; stops when
    the controller went silent after streaming (a receive timeout) or after ``seconds``."""
    n = [0]
    q0 = [None]
    t0 = time.monotonic_ns()
    t_end = time.monotonic() + seconds
    stop = threading.Event()

    def step(s):
        if s.status is not Status.OK:
            return None
        if q0[0] is None:
            q0[0] = s.q.copy()
        n[0] += 1
        t = (time.monotonic_ns() - t0) * 1e-9
        return JointCommand(s.t_ns, q0[0] + 0.01 * math.sin(2 * math.pi * 0.5 * t) * np.ones(len(q0[0])))

    def on_timeout(_state):
        if n[0] or time.monotonic() > t_end:
            stop.set()

    arm.serve(step, stop, on_timeout=on_timeout)
    return n[0]


def measure_stream(kind: str, seconds: float, busy_app: bool = False, responder: str = "thread") -> dict:
    from drivers.udp_cyclic import EmulatorProcess

    if kind == "c4g":
        from drivers.c4g import C4GArm
        from drivers.emulators.c4g_emulator import C4GEmulator as Emu

        arm = C4GArm(port=0, handshake_timeout_s=20, open_mode_timeout_s=20, responder=responder)
    else:
        from drivers.emulators.rsi_emulator import RSIEmulator as Emu
        from drivers.rsi import RSIArm

        arm = RSIArm(port=0, connect_timeout_s=20, responder=responder)
    arm.configure()
    emu = EmulatorProcess(Emu, port=arm.port, seconds=seconds + 0.3, record_truth=False)
    busy = BusyThread() if busy_app else None
    run = _serve if responder == "inline" else _loop
    try:
        arm.activate()
        if busy is not None:
            with busy:
                states = run(arm, seconds + 5.0)
        else:
            states = run(arm, seconds + 5.0)
        res = emu.result()
        split = arm.server.latency_split_us((50, 99, 99.9))
        st = arm.stats()
    finally:
        arm.close()
        emu.kill()
    lat = res.get("latency_us", {})
    cycles = res["cycles"]
    out = {
        "p50": round(lat.get("p50", float("nan")), 1),
        "p99": round(lat.get("p99", float("nan")), 1),
        "driver_p50": round(split["user"]["p50"], 1),
        "driver_p99": round(split["user"]["p99"], 1),
        "cycles": cycles,
        "states": states,
        "loss": st["missed"] / cycles if cycles else float("nan"),
        "late_replies": res["late_replies"],
        "missing_replies": res["missing_replies"],
        "app_late": st["app_late"],
        "socket_to_reply_us": _r(split["socket_to_reply"]),
        "queue_us": _r(split["queue"]),
        "driver_late_replies": st["late_replies"],
        "kernel_stamps": arm.server.kernel_stamps,
        "responder": responder,
    }
    if busy is not None:
        out["busy_app"] = {"burst_ms": busy.burst_s * 1e3, "rest_ms": busy.rest_s * 1e3, "bursts": busy.bursts}
    return out


def bench_arm_drivers(seconds: float = 2.0) -> dict:
    """Round-trip percentiles [µs] of one read+write cycle per driver (C4G at 1 ms, RSI at 4 ms), the C4G
    cycle with a busy application thread in the process, and both C4G runs with the inline responder. RSI runs
    four times as long, so that both figures rest on the same number of cycles."""
    return {"c4g": measure_stream("c4g", seconds), "rsi": measure_stream("rsi", 4.0 * seconds),
            "c4g_busy_app": measure_stream("c4g", seconds, busy_app=True),
            "c4g_inline": measure_stream("c4g", seconds, responder="inline"),
            "c4g_inline_busy_app": measure_stream("c4g", seconds, busy_app=True, responder="inline")}


if __name__ == "__main__":
    print(json.dumps(bench_arm_drivers(), indent=1))
