"""ATI Net CANbus OEM board emulator on a python-can bus (normally ``virtual``; PROTOCOLS.md §2.2, §5.4).

Answers READ_MATRIX, READ_COUNTS_PER_UNIT, READ_UNIT_CODES, READ_SERIALNR, READ_FIRMWARE, SET_ACTIVE_CALIB
from a fixture, and every READ_SG request with the two gauge frames. The n-th READ_SG request (n = 0, 1, …
since ``start``) gets the ground-truth wrench at ``t = n / rate_hz`` through the inverse calibration, rounded
to int16 gauge counts; ``reply_log[n] = (status, gauges)`` and ``expected_wrench(n)`` (= C @ gauges) let a
test compare a driver's sample per sequence number.

python-can's ``virtual`` channels exist only inside one process, so this emulator runs as a thread of the
process that runs the driver.

Bus timing: a real board answers in hardware, so the receive stamps of its answers are the request's stamp
plus the wire time of the frames. A Python thread may answer a millisecond late (scheduling, GIL), which is
an artefact of the emulator, not of the protocol. With ``model_bus_timing=True`` (default, ``virtual`` only)
the emulator sends with ``preserve_timestamps`` and stamps each answer frame with the request's stamp plus
the wire time at ``bitrate`` (47 + 8·DLC bits a frame, no stuffing).

Fault knobs (``CanFTFaults``, keyed by request number n), each counted in ``counters``:
``drop_first`` / ``drop_second`` (one frame of the pair not sent), ``no_reply`` (neither), ``duplicate``
(the pair sent twice), ``corrupt_dlc`` (first frame with DLC 7), ``wrong_id`` (first frame on opcode 0xA
instead of 0x0), ``swap`` (second frame before the first), ``status`` {n: word}, ``hold`` {n: seconds} (the
answers from request n on reach the driver ``seconds`` late, in a burst, each stamped when it was on the bus:
a receiving process preempted while the kernel queues stamped frames); calibration faults:
``nan_matrix``, ``zero_cpu``, ``unit_codes`` (override), ``silent_calibration`` (no answers to calibration
queries). ``mute()`` / ``unmute()`` stop answering READ_SG.
"""

from __future__ import annotations

import math
import random
import struct
import threading
import time
from dataclasses import dataclass, field

import numpy as np

__all__ = ["CanFTFaults", "CanFTEmulator"]

_LBF = 4.4482216152605
_KGF = 9.80665
_FORCE_SI = {1: _LBF, 2: 1.0, 3: 1000 * _LBF, 4: 1000.0, 5: _KGF, 6: _KGF * 1e-3}
_TORQUE_SI = {1: _LBF * 0.0254, 2: _LBF * 0.3048, 3: 1.0, 4: 1e-3, 5: _KGF * 0.01, 6: 1000.0}


@dataclass
class CanFTFaults:
    drop_first: set = field(default_factory=set)
    drop_second: set = field(default_factory=set)
    no_reply: set = field(default_factory=set)
    duplicate: set = field(default_factory=set)
    corrupt_dlc: set = field(default_factory=set)
    wrong_id: set = field(default_factory=set)
    swap: set = field(default_factory=set)
    status: dict = field(default_factory=dict)
    hold: dict = field(default_factory=dict)
    nan_matrix: bool = False
    zero_cpu: bool = False
    unit_codes: tuple | None = None
    silent_calibration: bool = False


def _counters() -> dict:
    return {k: 0 for k in (
        "requests", "replies", "dropped_first", "dropped_second", "no_reply", "duplicated", "corrupt_dlc",
        "wrong_id", "swapped", "status_injected", "muted_requests", "calibration_queries", "clipped",
        "unknown_requests", "held",
    )}


class CanFTEmulator:
    def __init__(
        self,
        channel: str,
        *,
        interface: str = "virtual",
        base_id: int = 0x20,
        rate_hz: float = 1000.0,
        seed: int = 0,
        wrench=None,
        counts_per_force: int = 1_000_000,
        counts_per_torque: int = 1_000_000,
        force_unit: int = 2,
        torque_unit: int = 3,
        faults: CanFTFaults | None = None,
        serial: str = "FT12345",
        firmware: tuple = (2, 1, 7),
        log_replies: bool = True,
        bus_kwargs: dict | None = None,
        bitrate: int = 1_000_000,
        model_bus_timing: bool = True,
    ):
        self.channel = channel
        self.interface = interface
        self.base_id = base_id
        self.rate_hz = rate_hz
        self.seed = seed
        self.cpf = counts_per_force
        self.cpt = counts_per_torque
        self.force_unit = force_unit
        self.torque_unit = torque_unit
        self.faults = faults if faults is not None else CanFTFaults()
        self.serial = serial
        self.firmware = firmware
        self.bus_kwargs = dict(bus_kwargs or {})
        self.bitrate = bitrate
        self.model_bus_timing = model_bus_timing and interface == "virtual"
        if self.model_bus_timing:
            self.bus_kwargs.setdefault("preserve_timestamps", True)
        self._stamp = 0.0
        self.counters = _counters()
        self.reply_log: dict | None = {} if log_replies else None  # n -> (status, gauges)
        self.send_t_ns: dict = {}  # n -> monotonic ns when the second frame went out (bench)
        self.log_send_times = False
        rng = np.random.default_rng(seed)
        # gauge counts -> wrench: ~5e-3 N and ~2e-4 N·m per count, strongly coupled like a real sensor
        m = np.eye(6) + 0.2 * rng.uniform(-1, 1, (6, 6))
        m[0:3] *= 5e-3 * self.cpf / _FORCE_SI[force_unit]  # a calibration in lbf stores lbf per count
        m[3:6] *= 2e-4 * self.cpt / _TORQUE_SI[torque_unit]
        self.matrix = m.astype(np.float32)  # what the board stores and sends
        self.C = self.matrix.astype(np.float64)
        self.C[0:3] *= _FORCE_SI[force_unit] / self.cpf
        self.C[3:6] *= _TORQUE_SI[torque_unit] / self.cpt
        self._Cinv = np.linalg.inv(self.C)
        r = random.Random(seed)
        if wrench is None:
            self._amp = [r.uniform(5, 40) for _ in range(3)] + [r.uniform(0.2, 1.5) for _ in range(3)]
            self._freq = [r.uniform(0.5, 5.0) for _ in range(6)]
            self._phase = [r.uniform(0, 2 * math.pi) for _ in range(6)]
            self._wrench_fn = None
        elif callable(wrench):
            self._wrench_fn = wrench
        else:
            w = [float(x) for x in wrench]
            self._wrench_fn = lambda t: w
        self._n = 0
        self._muted = False
        self._running = False
        self._bus = None
        self._thread: threading.Thread | None = None

    # --- ground truth --------------------------------------------------------------------------------
    def truth_wrench(self, n: int) -> np.ndarray:
        t = n / self.rate_hz
        if self._wrench_fn is not None:
            return np.array(self._wrench_fn(t), dtype=float)
        return np.array([self._amp[i] * math.sin(2 * math.pi * self._freq[i] * t + self._phase[i])
                         for i in range(6)])

    def gauges_for(self, w) -> tuple:
        g = np.rint(self._Cinv @ np.asarray(w, dtype=float))
        c = np.clip(g, -32768, 32767)
        if np.any(c != g):
            self.counters["clipped"] += 1
        return tuple(int(x) for x in c)

    def expected_wrench(self, n: int) -> np.ndarray:
        """What a correct driver computes (no bias) for the reply to request n: C @ gauges."""
        _, g = self.reply_log[n]
        return self.C @ np.array(g, dtype=float)

    # --- lifecycle -----------------------------------------------------------------------------------
    def start(self) -> "CanFTEmulator":
        import can

        self._bus = can.Bus(interface=self.interface, channel=self.channel, **self.bus_kwargs)
        self._running = True
        self._thread = threading.Thread(target=self._loop, name=f"canft-emu-{self.channel}", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._running = False
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    def mute(self) -> None:
        self._muted = True

    def unmute(self) -> None:
        self._muted = False

    # --- bus -----------------------------------------------------------------------------------------
    def _send(self, op: int, data: bytes, dlc: int | None = None) -> None:
        import can

        msg = can.Message(arbitration_id=(self.base_id << 4) | op, data=data, is_extended_id=False)
        if dlc is not None:
            msg.dlc = dlc
            msg.data = msg.data[:dlc]
        if self.model_bus_timing:
            if self._stamp > 0:
                self._stamp += (47 + 8 * msg.dlc) / self.bitrate
                msg.timestamp = self._stamp
            else:
                msg.timestamp = time.time()
        try:
            self._bus.send(msg)
        except Exception:  # noqa: BLE001
            pass

    def _loop(self) -> None:
        while self._running:
            try:
                msg = self._bus.recv(timeout=0.01)
            except Exception:  # noqa: BLE001
                break
            if msg is None or msg.is_extended_id or (msg.arbitration_id >> 4) != self.base_id:
                continue
            op = msg.arbitration_id & 0xF
            data = bytes(msg.data)
            # answers start after the request's own wire time
            self._stamp = msg.timestamp + (47 + 8 * len(data)) / self.bitrate if msg.timestamp else 0.0
            if op == 0 and len(data) == 0:
                self._read_sg()
            else:
                self._config(op, data)

    def _config(self, op: int, data: bytes) -> None:
        f = self.faults
        self.counters["calibration_queries"] += 1
        if f.silent_calibration:
            return
        if op == 0x2 and len(data) == 1 and data[0] < 6:
            row = self.matrix[data[0]].astype(np.float32).copy()
            if f.nan_matrix and data[0] == 3:
                row[1] = np.nan
            for i, slot in enumerate((2, 3, 4)):
                self._send(slot, struct.pack(">ff", float(row[2 * i]), float(row[2 * i + 1])))
        elif op == 0x7:
            self._send(0x7, struct.pack(">II", 0 if f.zero_cpu else self.cpf, self.cpt))
        elif op == 0x8:
            fu, tu = f.unit_codes if f.unit_codes is not None else (self.force_unit, self.torque_unit)
            self._send(0x8, bytes([fu & 0xFF, tu & 0xFF]))
        elif op == 0x5:
            self._send(0x5, self.serial.encode("ascii")[:8].ljust(8, b"\x00"))
        elif op == 0xF:
            self._send(0xF, struct.pack(">BBH", *self.firmware))
        elif op == 0x6 and len(data) == 1:
            self._send(0x6, data[:1])
        else:
            self.counters["unknown_requests"] += 1

    def _read_sg(self) -> None:
        n = self._n
        self._n += 1
        c = self.counters
        c["requests"] += 1
        if self._muted:
            c["muted_requests"] += 1
            return
        f = self.faults
        if n in f.hold:
            c["held"] += 1
            time.sleep(f.hold[n])  # requests queue meanwhile; their answers keep the bus stamps
        status = f.status.get(n, 0)
        g = self.gauges_for(self.truth_wrench(n))
        if self.reply_log is not None:
            self.reply_log[n] = (status, g)
        if n in f.no_reply:
            c["no_reply"] += 1
            return
        if status:
            c["status_injected"] += 1
        a = struct.pack(">Hhhh", status & 0xFFFF, g[0], g[2], g[4])
        b = struct.pack(">hhh", g[1], g[3], g[5])
        first = lambda: (  # noqa: E731
            self._send(0xA, a) if n in f.wrong_id else
            self._send(0x0, a, dlc=7) if n in f.corrupt_dlc else
            self._send(0x0, a)
        )
        if n in f.wrong_id:
            c["wrong_id"] += 1
        if n in f.corrupt_dlc:
            c["corrupt_dlc"] += 1
        reps = 2 if n in f.duplicate else 1
        if reps == 2:
            c["duplicated"] += 1
        for _ in range(reps):
            if n in f.swap:
                c["swapped"] += 1
                self._send(0x1, b)
                first()
            else:
                if n in f.drop_first:
                    c["dropped_first"] += 1
                else:
                    first()
                if n in f.drop_second:
                    c["dropped_second"] += 1
                else:
                    self._send(0x1, b)
        if self.log_send_times:
            self.send_t_ns[n] = time.monotonic_ns()
        c["replies"] += 1


def main(argv=None) -> int:
    """Run the emulated OEM board on a CAN channel for manual tests.

    python-can's ``virtual`` bus does not cross processes, so from the command line the emulator is useful on
    a real or virtual SocketCAN channel (e.g. ``--interface socketcan --channel vcan0`` on a machine that has
    vcan), or on any other python-can interface that a driver in another process can reach."""
    import argparse
    import json

    ap = argparse.ArgumentParser(description="Emulated ATI Net CANbus OEM F/T board")
    ap.add_argument("--interface", default="socketcan")
    ap.add_argument("--channel", default="vcan0")
    ap.add_argument("--base-id", type=lambda s: int(s, 0), default=0x20)
    ap.add_argument("--bitrate", type=int, default=1_000_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--seconds", type=float, default=10.0)
    a = ap.parse_args(argv)
    if not (0.0 < a.seconds <= 3600.0):
        ap.error("--seconds: expected 0 < S <= 3600")
    emu = CanFTEmulator(a.channel, interface=a.interface, base_id=a.base_id, bitrate=a.bitrate, seed=a.seed,
                        log_replies=False)
    try:
        emu.start()
    except Exception as exc:  # noqa: BLE001 - a missing channel is a user error: say so, no traceback
        print(f"can_ft_emulator: cannot open {a.interface} channel {a.channel!r}: {exc}")
        return 2
    try:
        time.sleep(a.seconds)
    except KeyboardInterrupt:
        pass
    finally:
        emu.stop()
    print(json.dumps(emu.counters))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
