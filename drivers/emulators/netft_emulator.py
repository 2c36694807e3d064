"""Loopback emulator of an ATI Net F/T: RDT over UDP plus the calibration XML over HTTP (PROTOCOLS.md §1.7).

Deterministic for a seed: the ground-truth wrench is a function of the sensor's sample number
(``ft_sequence / rate_hz`` seconds), converted to integer counts with the calibration. Records go out at
``rate_hz`` from an absolute-deadline loop to whoever sent the last START.

Fault knobs (``NetFTFaults``) are keyed by the record index ``k`` of the current stream (1 for the first
record after a START); every injection is counted in ``counters``:

* ``drop`` – record k is not sent;                       ``duplicate`` – record k is sent twice;
* ``reorder`` – record k is held back and sent right after record k+1;
* ``stall_ft`` – record k repeats the previous ft_sequence (and its counts);
* ``ft_jump_back`` {k: n} – ft_sequence steps back by n at record k;
* ``rdt_jump_back`` {k: n} – rdt_sequence steps back by n at record k (a counter restart);
* ``status`` {k: word} – record k carries that status word (0x80010000 = threshold warning, others faults);
* ``malformed_after`` – after record k an extra malformed datagram is sent (cycling: truncated 35 B,
  extended 37 B, an 8-byte request-like datagram, random length != 36);
* ``http_status`` – answer the XML with this HTTP status (500, 404, ...); ``xml_body`` replaces the XML.

``steal_stream()`` sends START from a second client socket (the stream is redirected to it, as the real
sensor does); ``pause()``/``resume()`` stop/restart record generation while keeping the target.

Run alone: ``python -m drivers.emulators.netft_emulator --seconds S`` prints one JSON line with the ports,
streams for S seconds, then prints a JSON line with the counters.
"""

from __future__ import annotations

import argparse
import json
import math
import random
import signal
import socket
import struct
import sys
import threading
import time
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

__all__ = ["NetFTFaults", "NetFTEmulator", "main"]

_REQ = struct.Struct(">HHI")
_REC = struct.Struct(">III6i")
_LBF = 4.4482216152605
# independent of the driver's tables on purpose (SI value of one unit)
_FORCE_UNIT_SI = {"N": 1.0, "lbf": _LBF, "kN": 1000.0}
_TORQUE_UNIT_SI = {"N-m": 1.0, "Nm": 1.0, "N-mm": 1e-3, "lbf-in": _LBF * 0.0254, "lbf-ft": _LBF * 0.3048}


@dataclass
class NetFTFaults:
    drop: set = field(default_factory=set)
    duplicate: set = field(default_factory=set)
    reorder: set = field(default_factory=set)
    stall_ft: set = field(default_factory=set)
    ft_jump_back: dict = field(default_factory=dict)
    rdt_jump_back: dict = field(default_factory=dict)
    status: dict = field(default_factory=dict)
    malformed_after: set = field(default_factory=set)
    http_status: int | None = None


def _new_counters() -> dict:
    return {k: 0 for k in (
        "sent", "dropped", "duplicated", "reordered", "stalled_ft", "ft_jumped_back", "rdt_jumped_back",
        "status_threshold", "status_fault", "malformed", "starts", "stops", "biases", "bad_requests",
        "target_changes", "steals", "http_requests", "http_errors", "late_resets", "streams_completed",
    )}


class NetFTEmulator:
    def __init__(
        self,
        *,
        rate_hz: float = 1000.0,
        counts_per_force: int = 1_000_000,
        counts_per_torque: int = 1_000_000,
        force_unit: str = "N",
        torque_unit: str = "N-m",
        seed: int = 0,
        wrench=None,
        ft_start: int = 0,
        rdt_start: int = 1,
        faults: NetFTFaults | None = None,
        xml_body: bytes | None = None,
        host: str = "127.0.0.1",
        log_sends: int = 0,
    ):
        self.rate_hz = float(rate_hz)
        self.cpf = counts_per_force
        self.cpt = counts_per_torque
        self.force_unit = force_unit
        self.torque_unit = torque_unit
        self.seed = seed
        self.faults = faults if faults is not None else NetFTFaults()
        self.xml_body = xml_body
        self.host = host
        self.ft_start = ft_start
        self.rdt_start = rdt_start
        self.counters = _new_counters()
        self.stop_from: list = []  # addresses that sent STOP
        self.start_from: list = []  # addresses that sent START
        self.send_log: list | None = [] if log_sends else None  # (rdt_seq, ft_seq, t_send_ns)
        self._log_max = log_sends
        rng = random.Random(seed)
        if wrench is None:
            self._amp = [rng.uniform(5, 50) for _ in range(3)] + [rng.uniform(0.2, 2.0) for _ in range(3)]
            self._freq = [rng.uniform(0.5, 5.0) for _ in range(6)]
            self._phase = [rng.uniform(0, 2 * math.pi) for _ in range(6)]
            self._off = [rng.uniform(-10, 10) for _ in range(3)] + [rng.uniform(-0.5, 0.5) for _ in range(3)]
            self._wrench_fn = None
        elif callable(wrench):
            self._wrench_fn = wrench
        else:
            w = [float(x) for x in wrench]
            self._wrench_fn = lambda t: w
        self._fsi = _FORCE_UNIT_SI[force_unit]
        self._tsi = _TORQUE_UNIT_SI[torque_unit]
        self._rng = random.Random(seed + 1)
        self._lock = threading.Lock()
        self._target = None
        self._paused = False
        self._running = False
        self._k = 0
        self._rdt = rdt_start
        self._ft = ft_start
        self._limit = 0
        self._bias = (0, 0, 0, 0, 0, 0)
        self._last_counts: tuple | None = None  # counts of the latest record sent (None: none yet)
        self._held = None
        self._restart_schedule = True
        self._thief: socket.socket | None = None
        self._malformed_kind = 0
        self.sock: socket.socket | None = None
        self.http: ThreadingHTTPServer | None = None
        self._threads: list[threading.Thread] = []

    # --- ground truth --------------------------------------------------------------------------------
    def truth_wrench(self, ft_seq: int) -> list[float]:
        """SI wrench [Fx, Fy, Fz, Tx, Ty, Tz] at sample ``ft_seq`` (before any bias)."""
        t = ft_seq / self.rate_hz
        if self._wrench_fn is not None:
            return [float(x) for x in self._wrench_fn(t)]
        return [
            self._off[i] + self._amp[i] * math.sin(2 * math.pi * self._freq[i] * t + self._phase[i])
            for i in range(6)
        ]

    def truth_counts(self, ft_seq: int) -> tuple:
        w = self.truth_wrench(ft_seq)
        f = self.cpf / self._fsi
        tq = self.cpt / self._tsi
        return tuple(int(round(w[i] * f)) for i in range(3)) + tuple(int(round(w[i] * tq)) for i in range(3, 6))

    @property
    def bias_counts(self) -> tuple:
        return self._bias

    @property
    def target(self):
        return self._target

    def xml(self) -> bytes:
        if self.xml_body is not None:
            return self.xml_body
        return (
            '<?xml version="1.0" encoding="utf-8"?>\n<netft>'
            f"<cfgcpf>{self.cpf}</cfgcpf><cfgcpt>{self.cpt}</cfgcpt>"
            f"<scfgfu>{self.force_unit}</scfgfu><scfgtu>{self.torque_unit}</scfgtu>"
            f"<comrdtrate>{self.rate_hz:g}</comrdtrate><comrdte>1</comrdte><comrdtbsiz>1</comrdtbsiz>"
            "</netft>"
        ).encode()

    # --- lifecycle -----------------------------------------------------------------------------------
    def start(self) -> "NetFTEmulator":
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((self.host, 0))
        self.sock.settimeout(0.05)
        emu = self

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self):  # noqa: N802
                emu.counters["http_requests"] += 1
                status = emu.faults.http_status
                if self.path.split("?")[0] != "/netftapi2.xml":
                    status = 404
                if status is not None and status != 200:
                    emu.counters["http_errors"] += 1
                    self.send_response(status)
                    self.send_header("Content-Length", "0")
                    self.end_headers()
                    return
                body = emu.xml()
                self.send_response(200)
                self.send_header("Content-Type", "text/xml")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def log_message(self, *a):
                pass

        self.http = ThreadingHTTPServer((self.host, 0), Handler)
        self.http.daemon_threads = True
        self._running = True
        self._threads = [
            threading.Thread(target=self._cmd_loop, name="netft-emu-cmd", daemon=True),
            threading.Thread(target=self._send_loop, name="netft-emu-tx", daemon=True),
            threading.Thread(target=self.http.serve_forever, kwargs={"poll_interval": 0.05},
                             name="netft-emu-http", daemon=True),
        ]
        for th in self._threads:
            th.start()
        return self

    @property
    def rdt_port(self) -> int:
        return self.sock.getsockname()[1]

    @property
    def http_port(self) -> int:
        return self.http.server_address[1]

    def stop(self) -> None:
        self._running = False
        if self.http is not None:
            self.http.shutdown()
            self.http.server_close()
        for th in self._threads:
            th.join(timeout=2.0)
        self._threads = []
        for s in (self.sock, self._thief):
            if s is not None:
                s.close()
        self.sock = self._thief = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    def pause(self) -> None:
        self._paused = True

    def resume(self) -> None:
        with self._lock:
            self._paused = False
            self._restart_schedule = True

    def steal_stream(self) -> tuple:
        """A second client sends START: the stream goes to it. Returns the thief's address."""
        if self._thief is None:
            self._thief = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._thief.bind((self.host, 0))
        self.counters["steals"] += 1
        self._thief.sendto(_REQ.pack(0x1234, 0x0002, 0), (self.host, self.rdt_port))
        return self._thief.getsockname()

    # --- RDT commands --------------------------------------------------------------------------------
    def _cmd_loop(self) -> None:
        while self._running:
            try:
                data, addr = self.sock.recvfrom(512)
            except socket.timeout:
                continue
            except OSError:
                break
            if len(data) != 8:
                self.counters["bad_requests"] += 1
                continue
            hdr, cmd, count = _REQ.unpack(data)
            if hdr != 0x1234:
                self.counters["bad_requests"] += 1
                continue
            with self._lock:
                if cmd in (0x0002, 0x0003, 0x0004):
                    self.counters["starts"] += 1
                    self.start_from.append(addr)
                    if self._target is not None and self._target != addr:
                        self.counters["target_changes"] += 1
                    self._target = addr
                    self._k = 0
                    self._rdt = self.rdt_start
                    self._limit = count
                    self._held = None
                    self._restart_schedule = True
                elif cmd == 0x0000:
                    self.counters["stops"] += 1
                    self.stop_from.append(addr)
                    self._target = None
                    self._held = None
                elif cmd == 0x0042:
                    self.counters["biases"] += 1
                    # the sensor measures whether it streams or not: before the first record, the load now
                    self._bias = self._last_counts if self._last_counts is not None else self.truth_counts(self._ft)
                else:
                    self.counters["bad_requests"] += 1

    # --- record generation ---------------------------------------------------------------------------
    def _send_loop(self) -> None:
        period_ns = int(round(1e9 / self.rate_hz))
        deadline = time.monotonic_ns()
        while self._running:
            with self._lock:
                idle = self._target is None or self._paused
                if self._restart_schedule:
                    self._restart_schedule = False
                    deadline = time.monotonic_ns()
            if idle:
                time.sleep(0.0005)
                continue
            deadline += period_ns
            now = time.monotonic_ns()
            if deadline > now:
                time.sleep((deadline - now) * 1e-9)
            elif now - deadline > 50_000_000:  # far behind (machine stalled): do not burst, restart
                self.counters["late_resets"] += 1
                deadline = now
            with self._lock:
                if self._target is None or self._paused:
                    continue
                self._emit_one()

    def _record_bytes(self, k: int) -> tuple[bytes, int]:
        f = self.faults
        if k in f.rdt_jump_back:
            self._rdt = (self._rdt - f.rdt_jump_back[k]) & 0xFFFFFFFF
            self.counters["rdt_jumped_back"] += 1
        rdt = self._rdt
        self._rdt = (self._rdt + 1) & 0xFFFFFFFF
        if k in f.stall_ft and k > 1:
            self.counters["stalled_ft"] += 1
            ft = (self._ft - 1) & 0xFFFFFFFF
        else:
            if k in f.ft_jump_back:
                self._ft = (self._ft - f.ft_jump_back[k]) & 0xFFFFFFFF
                self.counters["ft_jumped_back"] += 1
            ft = self._ft
            self._ft = (self._ft + 1) & 0xFFFFFFFF
        counts = self.truth_counts(ft)
        self._last_counts = counts
        b = self._bias
        out = tuple(max(-(1 << 31), min((1 << 31) - 1, counts[i] - b[i])) for i in range(6))
        status = f.status.get(k, 0)
        if status:
            self.counters["status_threshold" if status == 0x80010000 else "status_fault"] += 1
        return _REC.pack(rdt, ft, status & 0xFFFFFFFF, *out), rdt

    def _emit_one(self) -> None:
        self._k += 1
        k = self._k
        f = self.faults
        data, rdt = self._record_bytes(k)
        target = self._target
        out = []
        if k in f.drop:
            self.counters["dropped"] += 1
        elif k in f.reorder and self._held is None:
            self._held = data
            self.counters["reordered"] += 1
        else:
            out.append(data)
            if k in f.duplicate:
                out.append(data)
                self.counters["duplicated"] += 1
            if self._held is not None:
                out.append(self._held)
                self._held = None
        if k in f.malformed_after:
            out.append(self._malformed(data))
            self.counters["malformed"] += 1
        t = time.monotonic_ns()
        for d in out:
            try:
                self.sock.sendto(d, target)
            except OSError:
                pass
            if len(d) == 36:
                self.counters["sent"] += 1
        if self.send_log is not None and out and len(self.send_log) < self._log_max:
            self.send_log.append((rdt, _REC.unpack_from(data)[1], t))
        if self._limit and k >= self._limit:
            self._target = None
            self.counters["streams_completed"] += 1

    def _malformed(self, rec: bytes) -> bytes:
        kind = self._malformed_kind % 4
        self._malformed_kind += 1
        if kind == 0:
            return rec[:35]
        if kind == 1:
            return rec + b"\x00"
        if kind == 2:
            return _REQ.pack(0x1234, 0x0002, 0)
        n = self._rng.choice([n for n in range(1, 100) if n != 36])
        return bytes(self._rng.getrandbits(8) for _ in range(n))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="ATI Net F/T RDT + HTTP loopback emulator")
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cpf", type=int, default=1_000_000)
    ap.add_argument("--cpt", type=int, default=1_000_000)
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--log-sends", default=None, help="write [[rdt_seq, ft_seq, t_send_ns], ...] as JSON here")
    a = ap.parse_args(argv)
    emu = NetFTEmulator(rate_hz=a.rate, seed=a.seed, counts_per_force=a.cpf, counts_per_torque=a.cpt,
                        host=a.host, log_sends=10_000_000 if a.log_sends else 0)
    # SIGINT or SIGTERM ends the stream early (explicitly: a process started in the background by a
    # non-interactive shell inherits SIGINT ignored, and Python then installs no handler of its own; the bench
    # waited out the whole --seconds there)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    emu.start()
    print(json.dumps({"host": a.host, "rdt_port": emu.rdt_port, "http_port": emu.http_port}), flush=True)
    stop.wait(a.seconds)
    emu.stop()
    if a.log_sends:
        with open(a.log_sends, "w") as fh:
            json.dump(emu.send_log, fh)
    print(json.dumps(emu.counters), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
