"""Benchmark of the arm drivers over loopback: one controller cycle = emulator sends the state, the driver
receives it, the application's ``wait_state()`` wakes and ``write()``s a command, the reply goes back.

``bench_arm_drivers(seconds=2)`` returns, per driver, the round-trip percentiles in µs as the emulated
controller measures them (send stamp → reply received; the emulator runs in another process), plus the
driver-side figures (arrival stamp → reply handed to the socket), cycles, loss and application-late counts.
"""

from __future__ import annotations

import json
import math
import time

import numpy as np

from pbvic.types import JointCommand, Status

__all__ = ["bench_arm_drivers"]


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


def _one(kind: str, seconds: float) -> dict:
    from drivers.udp_cyclic import EmulatorProcess

    if kind == "c4g":
        from drivers.c4g import C4GArm
        from drivers.emulators.c4g_emulator import C4GEmulator as Emu

        arm = C4GArm(port=0, handshake_timeout_s=20, open_mode_timeout_s=20)
        extra = {}
    else:
        from drivers.emulators.rsi_emulator import RSIEmulator as Emu
        from drivers.rsi import RSIArm

        arm = RSIArm(port=0, connect_timeout_s=20)
        extra = {}
    arm.configure()
    emu = EmulatorProcess(Emu, port=arm.port, seconds=seconds + 0.3, record_truth=False, **extra)
    try:
        arm.activate()
        states = _loop(arm, seconds + 5.0)
        res = emu.result()
        drv = arm.server.latency_percentiles_us((50, 99))
        st = arm.stats()
    finally:
        arm.close()
        emu.kill()
    lat = res.get("latency_us", {})
    cycles = res["cycles"]
    return {
        "p50": round(lat.get("p50", float("nan")), 1),
        "p99": round(lat.get("p99", float("nan")), 1),
        "driver_p50": round(drv["p50"], 1),
        "driver_p99": round(drv["p99"], 1),
        "cycles": cycles,
        "states": states,
        "loss": st["missed"] / cycles if cycles else float("nan"),
        "late_replies": res["late_replies"],
        "missing_replies": res["missing_replies"],
        "app_late": st["app_late"],
    }


def bench_arm_drivers(seconds: float = 2.0) -> dict:
    """Round-trip percentiles [µs] of one read+write cycle per driver (C4G at 1 ms, RSI at 4 ms). RSI runs
    four times as long, so that both figures rest on the same number of cycles."""
    return {"c4g": _one("c4g", seconds), "rsi": _one("rsi", 4.0 * seconds)}


if __name__ == "__main__":
    print(json.dumps(bench_arm_drivers(), indent=1))
