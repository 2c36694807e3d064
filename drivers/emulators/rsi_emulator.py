"""Loopback emulator of a KUKA RSI controller (the UDP client and clock master, PROTOCOLS.md §3.2).

Every ``period_s`` (4 ms) it sends ``<Rob Type="KUKA">`` with RIst/RSol, AIPos (actual axes from a
first-order servo model that tracks start + AK, degrees), ASPos (the set-point at RSI start: constant within a
stream), ``<Delay D=late count/>`` and an incrementing IPOC (``ipoc_step`` per cycle, [UNVERIFIED] 1 or the
cycle in ms; with ``ipoc_by_clock`` it counts the cycles of the clock, so a pause advances it by the cycles
it lasted). A reply is accepted only with the expected ``Type`` and an IPOC it sent; its AK corrections
(degrees, relative to the start pose) are clamped by the AXISCORR limits (counted). An axis missing from AK
keeps its last value (``holdon``, HOLDON="1"; without it the axis falls back to 0), as does every axis when
AK is missing altogether. A packet whose reply has not arrived when the next packet is due counts as *late*
(the RSI Delay counter); at ``timeout`` late packets RSI stops (``exit_reason = "rsi_timeout"``;
``timeout_mode`` "total" or "consecutive", [UNVERIFIED]).

Knobs: ``faults`` (see ``FaultPlan``; a ``delay`` of 150 ms or 1 s is a pause inside the stream), ``stop_at``
/ ``restart_after_s`` (RSI stop, then a new IPOC stream from a new socket with a new start pose offset
``restart_offset_deg``). With ``record_truth`` the AK applied after every reply is kept in ``ak_trace``
(``(ipoc, AK tuple)``, in reply order).

Command line: ``python -m drivers.emulators.rsi_emulator --port N --seconds S``.
"""

from __future__ import annotations

import argparse
import json
import math
import time

from drivers.rsi import Malformed, parse_sen
from drivers.udp_cyclic import CyclicEmulator, EmulatorProcess, FaultPlan

__all__ = ["RSIEmulator", "EmulatorProcess", "FaultPlan"]


class RSIEmulator(CyclicEmulator):
    def __init__(
        self,
        port: int,
        host: str = "127.0.0.1",
        seconds: float = 2.0,
        period_s: float = 0.004,
        ipoc_start: int = 1_000_000,
        ipoc_step: int = 4,
        start_deg=(10.0, -30.0, 45.0, 5.0, 60.0, -15.0),
        tau_s: float = 0.02,
        sen_type: str = "ImFree",
        timeout: int = 100,
        timeout_mode: str = "total",
        corr_lower_deg=-20.0,
        corr_upper_deg=20.0,
        holdon: bool = True,
        restart_offset_deg: float = 1.0,
        ipoc_by_clock: bool = False,
        **kw,
    ):
        super().__init__(port, host, seconds, **kw)
        if timeout_mode not in ("total", "consecutive"):
            raise ValueError(f"timeout_mode: 'total' or 'consecutive', got {timeout_mode!r}")
        self.period_s = period_s
        self.deadline_s = period_s
        self.ipoc = ipoc_start
        self.ipoc_step = ipoc_step
        self.start = [float(x) for x in start_deg]
        self.alpha = 1.0 - math.exp(-period_s / tau_s)
        self.sen_type = sen_type.encode()
        self.timeout = timeout
        self.timeout_mode = timeout_mode
        lo = corr_lower_deg if hasattr(corr_lower_deg, "__len__") else [corr_lower_deg] * 6
        hi = corr_upper_deg if hasattr(corr_upper_deg, "__len__") else [corr_upper_deg] * 6
        self.lo, self.hi = [float(x) for x in lo], [float(x) for x in hi]
        self.holdon = holdon
        self.restart_offset_deg = restart_offset_deg
        self.ipoc_by_clock = ipoc_by_clock
        self.ak_trace: list = []
        self.stats.update(late_packets=0, consecutive_late=0, corr_limited=0, applied=0, streams=1,
                          start_deg=list(self.start), max_ak_deg=[0.0] * 6)
        self._restart_no = 0
        self.new_stream(first=True)

    def new_stream(self, first: bool = False) -> None:
        if not first:
            self._restart_no += 1
            self.stats["streams"] += 1
            self.start = [x + self.restart_offset_deg for x in self.start]
            self.ipoc += 1000 * self.ipoc_step
            self.stats["start_deg"] = list(self.start)
        self.q = list(self.start)
        self.ak = [0.0] * 6
        self._last_applied = None
        self._consec = 0
        self._late_marked = set()
        self._t_prev_ns = None

    def build(self, k: int):
        # RSI's late-packet rule: a packet whose reply has not arrived within one cycle is late (once)
        now = time.monotonic_ns()
        lim = int(self.deadline_s * 1e9)
        consecutive = self.timeout_mode == "consecutive"
        for key, t in self._sent_t.items():
            if now - t > lim and key not in self._late_marked:
                self._late_marked.add(key)
                self.stats["late_packets"] += 1
                self._consec += 1
                # a late emulator thread may find several overdue at once: RSI stops at the limit itself
                if (self._consec if consecutive else self.stats["late_packets"]) >= self.timeout:
                    break
        if len(self._late_marked) > 5000:
            self._late_marked = {x for x in self._late_marked if x in self._sent_t}
        self.stats["consecutive_late"] = self._consec
        n_late = self._consec if consecutive else self.stats["late_packets"]
        if n_late >= self.timeout:
            self.stop("rsi_timeout", k)
        setp = [s + a for s, a in zip(self.start, self.ak)]
        for i in range(6):
            self.q[i] += (setp[i] - self.q[i]) * self.alpha
        cycles = 1
        if self.ipoc_by_clock and self._t_prev_ns is not None:
            cycles = max(1, round((now - self._t_prev_ns) / (self.period_s * 1e9)))
        self._t_prev_ns = now
        self.ipoc += self.ipoc_step * cycles
        ai = ["%.6f" % x for x in self.q]
        sp = ["%.6f" % x for x in self.start]  # ASPos: the set-point at RSI start, not start + AK
        pkt = (
            '<Rob Type="KUKA"><RIst X="1200.0" Y="0.0" Z="1500.0" A="0.0" B="90.0" C="0.0"/>'
            '<RSol X="1200.0" Y="0.0" Z="1500.0" A="0.0" B="90.0" C="0.0"/>'
            '<AIPos A1="%s" A2="%s" A3="%s" A4="%s" A5="%s" A6="%s"/>'
            '<ASPos A1="%s" A2="%s" A3="%s" A4="%s" A5="%s" A6="%s"/>'
            '<Delay D="%d"/><IPOC>%d</IPOC></Rob>'
        ) % (*ai, *sp, self.stats["late_packets"], self.ipoc)
        if self.record_truth:
            self.truth_keys.append(self.ipoc)
            self.truth_q.append(tuple(math.radians(float(x)) for x in ai))
        return self.ipoc, pkt.encode()

    def reply_key(self, data):
        try:
            typ, ak, ipoc_b = parse_sen(data, partial=True)
        except Malformed:
            self.fail("not_sen")
            return None
        if typ != self.sen_type:
            self.fail("type")
            return None
        self._reply_ak = ak
        key = int(ipoc_b)
        if key not in self._sent_t and key not in self._answered:
            self.fail("ipoc")
            return None
        return key

    def on_reply(self, key, data, t_ns: int, latency_ns: int) -> None:
        ak = self._reply_ak
        if latency_ns <= self.deadline_s * 1e9:
            self._consec = 0
        elif key not in self._late_marked:  # arrived late, between two checks
            self._late_marked.add(key)
            self.stats["late_packets"] += 1
            self._consec += 1
        if self._last_applied is not None and key < self._last_applied:
            return  # a stale (reordered) reply does not move the robot back
        self._last_applied = key
        if ak is None:
            ak = [None] * 6
        out = []
        for i, a in enumerate(ak):
            if a is None:  # HOLDON: the axis keeps its last correction
                out.append(self.ak[i] if self.holdon else 0.0)
                continue
            c = min(max(a, self.lo[i]), self.hi[i])
            if c != a:
                self.stats["corr_limited"] += 1
            out.append(c)
            self.stats["max_ak_deg"][i] = max(self.stats["max_ak_deg"][i], abs(c))
        self.ak = out
        self.stats["applied"] += 1
        if self.record_truth:
            self.ak_trace.append((key, tuple(out)))

    def result(self) -> dict:
        out = super().result()
        out["ak_trace"] = list(self.ak_trace)
        return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Emulated KUKA RSI controller (loopback only)")
    ap.add_argument("--port", type=int, required=True, help="the driver's UDP port on 127.0.0.1")
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--timeout", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    res = RSIEmulator(a.port, seconds=a.seconds, timeout=a.timeout, seed=a.seed, record_truth=False).run()
    for key in ("truth_keys", "truth_q", "ak_trace"):
        res.pop(key, None)
    print(json.dumps(res, indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
