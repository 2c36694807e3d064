"""Loopback emulator of a Comau C4G Open controller (the UDP client and clock master, PROTOCOLS.md §3.1).

It runs the handshake (9 sync packets echoed with seq+1, the 1200-byte init packet with seq 10, 2 more sync
packets), then sends one cyclic packet every ``sampleTime`` (1 or 2 ms) on an absolute-deadline schedule:
status byte 5 (DRIVE_ON) for arm 1, per-axis mode 0 that switches to 4 axis by axis (staggered), actual
positions from a first-order servo model in joint space that tracks the accepted mode-4 targets, converted to
motor gear rotations with TxRate and the wrist coupling (explicit formulas, independent of the driver's
matrix). Velocities on the wire (actualVelocity, the reply's targetVelocity) are in ``velocity_unit``: gear
rotations per sample by default, as libC4gOpen's TestMode4 sends them (PROTOCOLS.md §3.1).

It accepts what libC4gOpen sends: a handshake echo of any length from the header on (the library echoes its
whole 732-byte Tx packet) with seq + 1; in mode 0 targets echoed or zero (the library resets its Tx packet
after each send); any header words. Every cyclic reply is validated (size, seq = rx + 1, modes echoed unless
505 / 508, finite values, mode-0 targets, target jump and velocity limits) and timed (late > ``deadline_s``,
missing). The PC leaves open mode with its arm's status byte 1 (``exit_reason = "exit"``); 505 / 508 in a reply
end open mode too ("drive_off" / "following_error"); a 504 from the PC is flagged (``exit_mode_from_pc``: 504
is the controller's mode).

Knobs: ``faults`` (drop, duplicate, reorder, delay, malformed, truncated, steal: see ``FaultPlan``),
``drive_off_at``, ``leave_open_at``, ``controller_exit_at`` (the PDL2 program ends open mode: 504 on every
axis for ``exit_cycles`` cycles, then the controller stops, ``exit_reason = "controller_exit"``),
``following_fault_at=(k, axis, offset_rot)``, ``stop_at`` / ``restart_after_s`` (controller restart: new socket,
new handshake), ``strict`` (leave open mode at the first late or missing reply, like the real controller),
``freeze_at=(k, n, mode)`` (500/502 freezing). With ``record_truth`` the accepted mode-4 targets and
velocities are kept in ``command_trace`` (``(k, targets, velocities)``).

Command line: ``python -m drivers.emulators.c4g_emulator --port N --seconds S [--sample-time 1|2]``.
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np

from drivers.c4g import (
    DRIVE_ON,
    EXIT_FROM_OPEN,
    HEADER_SIZE,
    AXIS_SIZE,
    MODE_ABS_POS,
    MODE_DRIVE_OFF,
    MODE_EXIT,
    MODE_FOLLOWING_ERROR,
    MODE_STANDARD,
    VELOCITY_UNITS,
    C4GFormats,
    C4GInit,
    encode_init,
    next_seq,
)
from drivers.udp_cyclic import CyclicEmulator, EmulatorProcess, FaultPlan

__all__ = ["C4GEmulator", "EmulatorProcess", "FaultPlan", "motor_from_joint", "joint_from_motor"]

TWO_PI = 2 * math.pi
DEFAULT_TX = (120.0, -150.0, 100.0, 80.0, -70.0, 50.0)
DEFAULT_COUPLING = (0.12, -0.05, 0.03)  # k54, k64, k56


def motor_from_joint(q, tx, k):
    """Gear rotations of the 6 axes from joint angles [rad] (the documented [UNVERIFIED] convention)."""
    k54, k64, k56 = k
    m = [tx[i] * q[i] / TWO_PI for i in range(6)]
    m[4] = tx[4] * (q[4] + k54 * q[3] + k56 * q[5]) / TWO_PI
    m[5] = tx[5] * (q[5] + k64 * q[3]) / TWO_PI
    return m


def joint_from_motor(m, tx, k):
    k54, k64, k56 = k
    q = [TWO_PI * m[i] / tx[i] for i in range(6)]
    q[5] = TWO_PI * m[5] / tx[5] - k64 * q[3]
    q[4] = TWO_PI * m[4] / tx[4] - k54 * q[3] - k56 * q[5]
    return q


class C4GEmulator(CyclicEmulator):
    def __init__(
        self,
        port: int,
        host: str = "127.0.0.1",
        seconds: float = 2.0,
        sample_time_ms: int = 1,
        byte_order: str = "little",
        tx_rate=DEFAULT_TX,
        coupling=DEFAULT_COUPLING,
        current_limit: float = 10.0,
        following_error_rot: float = 2.0,
        q0=(0.1, -0.4, 0.6, 0.2, -0.3, 0.5),
        tau_s: float = 0.01,
        mode_switch_at: int = 20,
        mode_stagger: int = 7,
        deadline_s: float = 0.002,
        strict: bool = False,
        max_step_rot: float = 0.5,
        max_vel_rot_s: float = 200.0,
        drive_off_at: int | None = None,
        leave_open_at: int | None = None,
        controller_exit_at: int | None = None,
        exit_cycles: int = 5,
        velocity_unit: str = "rotations_per_sample",
        following_fault_at: tuple | None = None,
        freeze_at: tuple | None = None,
        handshake_timeout_s: float = 5.0,
        init_override: dict | None = None,
        **kw,
    ):
        super().__init__(port, host, seconds, **kw)
        if sample_time_ms not in (1, 2):
            raise ValueError(f"sample_time_ms: 1 or 2, got {sample_time_ms!r}")
        if velocity_unit not in VELOCITY_UNITS:
            raise ValueError(f"velocity_unit: expected one of {VELOCITY_UNITS}, got {velocity_unit!r}")
        self.fmt = C4GFormats(byte_order)
        self.sample_time_ms = sample_time_ms
        self.period_s = sample_time_ms * 1e-3
        self.deadline_s = deadline_s
        self.n = 6
        self.tx = [float(x) for x in tx_rate]
        self.k = [float(x) for x in coupling]
        self.current_limit = current_limit
        self.fe_rot = following_error_rot
        self.q = [float(x) for x in q0]
        self.q_target = list(self.q)
        self.qd = [0.0] * 6
        self.alpha = 1.0 - math.exp(-self.period_s / tau_s)
        self.mode_switch_at = mode_switch_at
        self.mode_stagger = mode_stagger
        self.strict = strict
        self.max_step_rot = max_step_rot
        self.max_vel_rot_s = max_vel_rot_s
        self.drive_off_at = drive_off_at
        self.leave_open_at = leave_open_at
        self.controller_exit_at = controller_exit_at
        self.exit_cycles = exit_cycles
        self.vel_scale = self.period_s if velocity_unit == "rotations_per_sample" else 1.0  # wire per rot/s
        self.command_trace: list = []
        self.following_fault_at = following_fault_at
        self.freeze_at = freeze_at
        self.handshake_timeout_s = handshake_timeout_s
        self.init_override = init_override or {}
        self.cyc_size = HEADER_SIZE + AXIS_SIZE * self.n
        self.stats.update(
            handshakes=0, handshake_replies=0, first_mode4_k=None, all_mode4_k=None,
            first_command_k=None, exit_status_seen=0, applied=0, drive_off_requests=0, exit_reply=None,
        )
        self._modes_at: dict = {}  # key (seq) -> modes tuple sent, targets sent
        self._last_applied = None
        self._last_target_rot = None
        self._tgt_rot = motor_from_joint(self.q, self.tx, self.k)
        self.new_stream()

    # --- stream / handshake --------------------------------------------------------------------------
    def new_stream(self) -> None:
        self.seq = 0
        self.modes = [MODE_STANDARD] * self.n
        self.stream_k0 = None
        self._modes_at.clear()
        self._last_applied = None
        self._last_target_rot = None
        self.q_target = list(self.q)
        self._tgt_rot = motor_from_joint(self.q, self.tx, self.k)
        self._offset = [0.0] * 6

    def init_packet(self) -> bytes:
        amap = np.full((4, 10), 0xFF)
        amap[0, :6] = np.arange(6)
        tx = np.zeros((4, 10))
        tx[0, :6] = self.tx
        kin = np.zeros((4, 10))
        kin[0, 3:6] = self.k
        cl = np.zeros((4, 10))
        cl[0, :6] = self.current_limit
        fe = np.zeros((4, 10))
        fe[0, :6] = self.fe_rot
        om = np.zeros((4, 10), dtype=int)
        om[0, :6] = MODE_ABS_POS
        init = C4GInit(
            seq=10, fields_per_packet=3 + 9 * self.n, fields_per_axis=9, n_open=self.n, open_mode=om,
            sample_time_ms=self.sample_time_ms, open_axes_map=amap, calibration=np.zeros((4, 10)),
            current_limit=cl, version=(1, 16, 0), kin_infl=kin, tx_rate=tx, following_error=fe,
        )
        for name, val in self.init_override.items():
            setattr(init, name, val)
        return encode_init(init, self.fmt)

    def _exchange(self, pkt: bytes, seq: int, t_end: float) -> bool:
        """Send a handshake packet (resent every 50 ms) until its echo with seq+1 arrives."""
        want = next_seq(seq)
        deadline = min(t_end, time.monotonic() + self.handshake_timeout_s)
        while time.monotonic() < deadline:
            self.sock.sendto(pkt, self.addr)
            self.stats["sent"] += 1
            t_wait = time.monotonic() + 0.05
            while time.monotonic() < t_wait:
                import select

                r, _, _ = select.select([self.sock], [], [], max(0.0, t_wait - time.monotonic()))
                if not r:
                    break
                try:
                    n, _ = self.sock.recvfrom_into(self._rbuf)
                except OSError:
                    continue
                # libC4gOpen echoes its whole Tx buffer (732 bytes) to a sync packet: any length from the
                # header on, seq + 1; the rest is not looked at
                if n >= HEADER_SIZE and self.fmt.seq.unpack_from(self._rbuf, 0)[0] == want:
                    self.stats["handshake_replies"] += 1
                    return True
        return False

    def handshake(self, t_end: float) -> bool:
        sync = bytearray(HEADER_SIZE)
        for seq in range(1, 13):
            if seq == 10:
                pkt = self.init_packet()
            else:
                self.fmt.header.pack_into(sync, 0, seq, 0, 0)
                pkt = bytes(sync)
            if not self._exchange(pkt, seq, t_end):
                return False
        self.seq = 12
        self.stats["handshakes"] += 1
        return True

    # --- cyclic --------------------------------------------------------------------------------------
    def _status_word(self, k: int) -> bytes:
        b = DRIVE_ON
        if self.drive_off_at is not None and k >= self.drive_off_at:
            b = 0
        return bytes((b, 0, 0, 0))

    def build(self, k: int):
        if self.stream_k0 is None:
            self.stream_k0 = k
        kk = k - self.stream_k0
        # servo model one period (joint space), then encoder values
        for i in range(6):
            q_old = self.q[i]
            self.q[i] = q_old + (self.q_target[i] - q_old) * self.alpha
            self.qd[i] = (self.q[i] - q_old) / self.period_s
        # mode schedule
        for i in range(6):
            if self.modes[i] == MODE_STANDARD and kk >= self.mode_switch_at + i * self.mode_stagger:
                self.modes[i] = MODE_ABS_POS
                if self.stats["first_mode4_k"] is None:
                    self.stats["first_mode4_k"] = k
                if i == 5:
                    self.stats["all_mode4_k"] = k
        if self.leave_open_at is not None and k >= self.leave_open_at:
            self.modes = [MODE_STANDARD] * 6
            if k >= self.leave_open_at + 5:
                self.stop("left_open_mode", k)
        if self.controller_exit_at is not None and k >= self.controller_exit_at:
            self.modes = [MODE_EXIT] * 6  # the PDL2 program ended open mode
            if k >= self.controller_exit_at + self.exit_cycles:
                self.stop("controller_exit", k)
        modes = list(self.modes)
        if self.freeze_at is not None and self.freeze_at[0] <= k < self.freeze_at[0] + self.freeze_at[1]:
            modes = [self.freeze_at[2]] * 6
        if self.following_fault_at is not None and k >= self.following_fault_at[0]:
            self._offset[self.following_fault_at[1]] = self.following_fault_at[2]
        act = motor_from_joint(self.q, self.tx, self.k)
        actv = [v * self.vel_scale for v in motor_from_joint(self.qd, self.tx, self.k)]
        for i in range(6):
            act[i] += self._offset[i]
            if modes[i] == MODE_STANDARD:
                self._tgt_rot[i] = act[i]  # the C4G's own trajectory: stand still
        self.seq = next_seq(self.seq)
        seq = self.seq
        pkt = bytearray(self.cyc_size)
        self.fmt.header.pack_into(pkt, 0, seq, 0, 0)
        pkt[4:8] = self._status_word(k)
        for i in range(6):
            self.fmt.axis.pack_into(
                pkt, HEADER_SIZE + AXIS_SIZE * i, modes[i], self._tgt_rot[i], 0.0, act[i], actv[i], 0.5, 0.1, 0.02, 0.0
            )
        pkt = bytes(pkt)
        # what the reply must look like: modes and (for mode 0) the echoed targets, as float32
        tgt32 = [self.fmt.axis.unpack_from(pkt, HEADER_SIZE + AXIS_SIZE * i)[1] for i in range(6)]
        self._modes_at[seq] = (tuple(modes), tgt32, k)
        if len(self._modes_at) > 4000:
            for key in list(self._modes_at)[:2000]:
                del self._modes_at[key]
        if self.record_truth:
            self.truth_keys.append(seq)
            self.truth_q.append(tuple(self.q))
        return seq, pkt

    def reply_key(self, data):
        n = len(data)
        if n < 4:
            self.fail("size")
            return None
        rseq = self.fmt.seq.unpack_from(data, 0)[0]
        key = rseq - 1 if rseq > 1 else 0x7FFF
        if n != self.cyc_size:
            self.fail("size")
            return None
        if key not in self._modes_at:
            self.fail("seq")
            return None
        return key

    def on_reply(self, key, data, t_ns: int, latency_ns: int) -> None:
        modes_sent, tgt_sent, k = self._modes_at[key]
        if self.leave_open_at is not None and k >= self.leave_open_at:
            return  # out of open mode: the controller no longer listens to the PC
        st = bytes(data[4:8])
        if self.strict and latency_ns > self.deadline_s * 1e9:
            self.stop("late_reply", k)
            return
        leaving = st[0] == EXIT_FROM_OPEN  # arm 1's status byte: the PC leaves open mode
        if leaving:
            self.stats["exit_status_seen"] += 1
        newest = self._last_applied is None or ((key - self._last_applied) % 0x7FFF) < 0x3FFF
        targets = [None] * 6
        vels = [None] * 6
        exit_mode = None
        for i in range(6):
            v = self.fmt.axis.unpack_from(data, HEADER_SIZE + AXIS_SIZE * i)
            m = v[0]
            if m != modes_sent[i]:
                if m in (MODE_DRIVE_OFF, MODE_FOLLOWING_ERROR):  # the PC's requests
                    exit_mode = m if exit_mode in (None, MODE_DRIVE_OFF) else exit_mode
                    continue
                self.fail("exit_mode_from_pc" if m == MODE_EXIT else "mode_mismatch")
                if m == MODE_EXIT:
                    self.stop("exit", k)
                return
            if not all(math.isfinite(x) for x in v[1:]):
                self.fail("non_finite")
                return
            if m == MODE_STANDARD:
                if not (v[1] == tgt_sent[i] or (v[1] == 0.0 and v[2] == 0.0)):  # echoed, or zero (libC4gOpen)
                    self.fail("command_in_mode0")
                    return
            elif m == MODE_ABS_POS:
                if abs(v[2]) / self.vel_scale > self.max_vel_rot_s:
                    self.fail("velocity")
                    return
                prev = self._last_target_rot[i] if self._last_target_rot is not None else tgt_sent[i]
                if abs(v[1] - prev) > self.max_step_rot:
                    self.fail("target_jump")
                    return
                targets[i] = v[1]
                vels[i] = v[2]
        if exit_mode is not None:
            self.stats["drive_off_requests"] += 1
            self.stop("drive_off" if exit_mode == MODE_DRIVE_OFF else "following_error", k)
            return
        if leaving:
            ax = [self.fmt.axis.unpack_from(data, HEADER_SIZE + AXIS_SIZE * i) for i in range(6)]
            self.stats["exit_reply"] = {"status": list(st), "modes": [v[0] for v in ax],
                                        "targets": [v[1] for v in ax], "velocities": [v[2] for v in ax]}
            self.stop("exit", k)
            return
        if not newest:
            return
        self._last_applied = key
        if any(t is not None for t in targets):
            m_now = motor_from_joint(self.q_target, self.tx, self.k)
            if self._last_target_rot is None:
                self._last_target_rot = list(m_now)
            for i, t in enumerate(targets):
                if t is not None:
                    m_now[i] = t
                    self._last_target_rot[i] = t
                    self._tgt_rot[i] = t
            self.q_target = joint_from_motor(m_now, self.tx, self.k)
            self.stats["applied"] += 1
            if self.record_truth:
                self.command_trace.append((k, tuple(targets), tuple(vels)))
            if self.stats["first_command_k"] is None and any(
                abs(t - s) > 1e-6 for t, s in zip(targets, tgt_sent) if t is not None
            ):
                self.stats["first_command_k"] = k

    def on_cycle(self, k: int, t_ns: int) -> None:
        if self.strict:
            lim = int(self.deadline_s * 1e9)
            for key, t in self._sent_t.items():
                if t_ns - t > lim:
                    self.stop("missing_reply", k)
                    break

    def result(self) -> dict:
        out = super().result()
        out["command_trace"] = list(self.command_trace)
        return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Emulated C4G Open controller (loopback only)")
    ap.add_argument("--port", type=int, required=True, help="the driver's UDP port on 127.0.0.1")
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--sample-time", type=int, default=1, choices=(1, 2))
    ap.add_argument("--strict", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    res = C4GEmulator(a.port, seconds=a.seconds, sample_time_ms=a.sample_time, strict=a.strict, seed=a.seed,
                      record_truth=False).run()
    for key in ("truth_keys", "truth_q", "command_trace"):
        res.pop(key, None)
    print(json.dumps(res, indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
