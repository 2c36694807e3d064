"""ATI Net CANbus OEM board (9105-NETCANOEM) on any python-can interface (PROTOCOLS.md §2.2, §2.5, §5).

Identifiers are 11-bit ``(base_id << 4) | opcode``. A gauge reading is PC-clocked: the driver sends
READ_SG (opcode 0, DLC 0) and the board answers with two frames, ``base|0`` DLC 8 ``>Hhhh`` (status, SG0,
SG2, SG4) and ``base|1`` DLC 6 ``>hhh`` (SG1, SG3, SG5). Calibration is read at configure time: the 6×6
float32 matrix row by row (READ_MATRIX, answers on ``base|2..4``), counts per force/torque (READ_COUNTS_PER_UNIT,
``>II``) and the unit codes (READ_UNIT_CODES); ``wrench = C @ (sg - bias)`` with ``C[0:3] = M[0:3]·u_f/cpf``,
``C[3:6] = M[3:6]·u_t/cpt`` (u = SI value of the board's unit). Bias is software only (no bias opcode).

Polling (§2.5 recommends request/response at the control rate):

* ``poll="thread"`` (default): a driver thread sends READ_SG every ``1/rate_hz`` on absolute deadlines; late
  ticks are made up at most ``min_request_gap_s`` apart while fewer than ``max_catch_up`` periods behind,
  further behind they are skipped (``extra["missed_polls"]``) - never a burst of requests.
* ``poll="read"``: no Python thread of the driver's (no poll thread, no ``can.Notifier``): each ``read()`` first
  takes the frames waiting on the bus (``bus.recv(timeout=0)``, at most ``max_drain``; each stamped with its
  receive time, ``msg.timestamp``, moved onto the monotonic clock, so a reading keeps its age however late the
  read), then sends the next request (the control loop clocks the board) and returns the reading answered to
  an earlier one - the previous, when the board answered within the control period. The bus interface itself
  may run threads of its own (python-can's ``virtual`` bus does not; ``socketcan`` does not).

Replies carry no sample number, so a reply is attributed to the latest request sent before the reply's
first frame arrived (by the frame's receive timestamp, ``use_rx_timestamps=True``; python-can stamps
``time.time()``) – a late reply is not mistaken for the answer to the next request. The second frame must
follow the first (no other first frame between them) and come within ``pair_gap_s`` of it or belong to the
same request; anything else is an unmatched half, dropped and counted. The poll never starts a request
within ``min_request_gap_s`` (half a period) of the previous send's return, so a preempted send cannot make
two requests ambiguous. A request whose reply never
completes is ``lost`` (counted when a later request is answered or ``reply_timeout_s`` passes); a second
complete reply to one request counts as a duplicate. ``WrenchSample.seq`` is the request number (0, 1, …
since construction). In thread mode received frames go through a ``can.Notifier`` thread.

Bus budget: frames per reading (request DLC 0 + DLC 8 + DLC 6) × worst-case bits per frame (47 + 8·DLC plus
worst-case stuff bits) × ``rate_hz`` must fit ``max_bus_load × bitrate``, else ``ValueError`` at configure.
"""

from __future__ import annotations

import collections
import math
import struct
import threading
import time

import numpy as np

from pbvic.interfaces import Clock, ForceTorqueSensor, LifecycleState
from pbvic.types import Status, WrenchSample, frozen_array

__all__ = [
    "OP_READ_SG",
    "OP_READ_MATRIX",
    "OP_READ_SERIALNR",
    "OP_SET_ACTIVE_CALIB",
    "OP_READ_COUNTS_PER_UNIT",
    "OP_READ_UNIT_CODES",
    "OP_READ_FIRMWARE",
    "FORCE_UNIT_CODES",
    "TORQUE_UNIT_CODES",
    "STATUS_BITS",
    "frame_bits",
    "required_bitrate",
    "decode_status",
    "parse_matrix_row",
    "parse_counts_per_unit",
    "parse_unit_codes",
    "calibration_matrix",
    "OemGaugeAssembler",
    "CanFTSensor",
]

OP_READ_SG = 0x0
OP_READ_MATRIX = 0x2
OP_READ_SERIALNR = 0x5
OP_SET_ACTIVE_CALIB = 0x6
OP_READ_COUNTS_PER_UNIT = 0x7
OP_READ_UNIT_CODES = 0x8
OP_READ_FIRMWARE = 0xF

SG1 = struct.Struct(">Hhhh")
SG2 = struct.Struct(">hhh")
FF = struct.Struct(">ff")
II = struct.Struct(">II")

_LBF = 4.4482216152605
_KGF = 9.80665
#: unit code -> (name, SI value of one unit)
FORCE_UNIT_CODES = {1: ("lbf", _LBF), 2: ("N", 1.0), 3: ("klbf", 1000 * _LBF), 4: ("kN", 1000.0),
                    5: ("kgf", _KGF), 6: ("gf", _KGF * 1e-3)}
TORQUE_UNIT_CODES = {1: ("lbf-in", _LBF * 0.0254), 2: ("lbf-ft", _LBF * 0.3048), 3: ("N-m", 1.0),
                     4: ("N-mm", 1e-3), 5: ("kgf-cm", _KGF * 0.01), 6: ("kN-m", 1000.0)}
STATUS_BITS = {0: "watchdog reset", 1: "DAC/ADC check too high", 2: "DAC/ADC check too low",
               3: "artificial analog ground out of range", 4: "supply too high", 5: "supply too low",
               6: "bad active calibration", 7: "EEPROM failure", 8: "configuration invalid",
               11: "sensor temperature too high", 12: "sensor temperature too low", 14: "CAN bus error",
               15: "error"}


def decode_status(word: int) -> list[str]:
    return [name for bit, name in STATUS_BITS.items() if word >> bit & 1] + (
        [f"bit {b}" for b in (9, 10, 13) if word >> b & 1]
    )


def frame_bits(dlc: int, worst_case_stuffing: bool = True) -> int:
    """Bits on the wire of a standard (11-bit) data frame incl. the 3-bit inter-frame space.

    47 + 8·DLC fixed bits; stuffing applies to SOF..CRC (34 + 8·DLC bits), worst case one stuff bit per
    4 bits after the first: floor((34 + 8·DLC − 1) / 4)."""
    n = 47 + 8 * dlc
    if worst_case_stuffing:
        n += (34 + 8 * dlc - 1) // 4
    return n


#: frames of one reading: the request (DLC 0) and the two answers (DLC 8, DLC 6)
READING_DLCS = (0, 8, 6)


def required_bitrate(rate_hz: float, dlcs=READING_DLCS, worst_case_stuffing: bool = True) -> float:
    return rate_hz * sum(frame_bits(d, worst_case_stuffing) for d in dlcs)


# --- calibration parsers (pure; raise only ValueError) -------------------------------------------------
def parse_matrix_row(row: int, frames: list) -> list[float]:
    """Three 8-byte ``>ff`` payloads (answers on base|2, |3, |4) -> the six float32 entries of one row."""
    if len(frames) != 3:
        raise ValueError(f"calibration: matrix row {row}: {len(frames)} frames, expected 3")
    out: list[float] = []
    for i, data in enumerate(frames):
        data = bytes(data)
        if len(data) != 8:
            raise ValueError(f"calibration: matrix row {row} frame {i} has {len(data)} data bytes, expected 8")
        a, b = FF.unpack(data)
        if not (math.isfinite(a) and math.isfinite(b)):
            raise ValueError(f"calibration: matrix row {row} has a non-finite entry")
        out += [a, b]
    return out


def parse_counts_per_unit(data) -> tuple[int, int]:
    data = bytes(data)
    if len(data) != 8:
        raise ValueError(f"calibration: counts-per-unit answer has {len(data)} data bytes, expected 8")
    cpf, cpt = II.unpack(data)
    if cpf == 0 or cpt == 0:
        raise ValueError(f"calibration: counts per force/torque = {cpf}/{cpt}, must be positive")
    return cpf, cpt


def parse_unit_codes(data) -> tuple[int, int]:
    data = bytes(data)
    if len(data) < 2:
        raise ValueError(f"calibration: unit-code answer has {len(data)} data bytes, expected 2")
    fu, tu = data[0], data[1]
    if fu not in FORCE_UNIT_CODES:
        raise ValueError(f"calibration: force unit code {fu} is unknown (known: {sorted(FORCE_UNIT_CODES)})")
    if tu not in TORQUE_UNIT_CODES:
        raise ValueError(f"calibration: torque unit code {tu} is unknown (known: {sorted(TORQUE_UNIT_CODES)})")
    return fu, tu


def calibration_matrix(rows, cpf: int, cpt: int, force_unit: int, torque_unit: int) -> np.ndarray:
    """6×6 gauge-count -> SI wrench matrix. ``rows`` are the float32 values as read from the board."""
    m = np.array(rows, dtype=np.float32).astype(np.float64)
    if m.shape != (6, 6):
        raise ValueError(f"calibration: matrix shape {m.shape}, expected (6, 6)")
    if not np.all(np.isfinite(m)):
        raise ValueError("calibration: matrix has non-finite entries")
    if np.any(np.all(m == 0, axis=1)):
        raise ValueError("calibration: matrix has an all-zero row (garbled or not calibrated)")
    if cpf <= 0 or cpt <= 0:
        raise ValueError(f"calibration: counts per force/torque = {cpf}/{cpt}, must be positive")
    c = m.copy()
    c[0:3] *= FORCE_UNIT_CODES[force_unit][1] / cpf
    c[3:6] *= TORQUE_UNIT_CODES[torque_unit][1] / cpt
    return c


class OemGaugeAssembler:
    """Pairs the two READ_SG answer frames. ``feed`` never raises; returns
    ``(status, (sg0..sg5), t_first)`` for a matched pair, else ``None``."""

    def __init__(self, base_id: int, pair_gap_s: float = 0.0005, same_request=None):
        self.base_id = base_id
        self.pair_gap_s = pair_gap_s
        #: optional callable(t_a, t_b) -> bool: both stamps belong to the same request
        self.same_request = same_request
        self.frames = 0
        self.foreign = 0  # other node / extended / remote frames
        self.unexpected = 0  # our base, an opcode we did not ask for now
        self.malformed = 0  # base|0 or base|1 with the wrong DLC
        self.unmatched_half = 0
        self.readings = 0
        self._pending = None  # (status, sg0, sg2, sg4, t)

    def clear_pending(self) -> None:
        if self._pending is not None:
            self.unmatched_half += 1
            self._pending = None

    def feed(self, arbitration_id, data, is_extended_id=False, is_remote_frame=False, timestamp=0.0):
        try:
            return self._feed(arbitration_id, data, is_extended_id, is_remote_frame, timestamp)
        except Exception:  # noqa: BLE001 - e.g. a non-integer id; never raise into the receive loop
            self.malformed += 1
            return None

    def _feed(self, arbitration_id, data, is_extended_id, is_remote_frame, timestamp):
        self.frames += 1
        if is_extended_id or is_remote_frame or (int(arbitration_id) >> 4) != self.base_id or arbitration_id > 0x7FF:
            self.foreign += 1
            return None
        op = int(arbitration_id) & 0xF
        data = bytes(data)
        if op == 0:
            if len(data) != 8:
                self.malformed += 1
                return None
            self.clear_pending()  # a new first half: the previous one never got its second
            self._pending = SG1.unpack(data) + (float(timestamp),)
            return None
        if op == 1:
            if len(data) != 6:
                self.malformed += 1
                return None
            p = self._pending
            if p is None:
                self.unmatched_half += 1
                return None
            t0 = p[4]
            t1 = float(timestamp)
            ok = (t1 - t0) <= self.pair_gap_s
            if not ok and self.same_request is not None:
                ok = self.same_request(t0, t1)
            if not ok:
                self._pending = None
                self.unmatched_half += 2
                return None
            self._pending = None
            s1, s3, s5 = SG2.unpack(data)
            self.readings += 1
            return p[0], (p[1], s1, p[2], s3, p[3], s5), t0
        self.unexpected += 1
        return None


_NAN3 = frozen_array([math.nan] * 3)


class CanFTSensor(ForceTorqueSensor):
    """ATI Net CANbus OEM over python-can. Settings are keyword arguments; times in seconds."""

    def __init__(
        self,
        name: str = "can_ft",
        *,
        interface: str = "socketcan",
        channel: str = "can0",
        bitrate: int = 1_000_000,
        base_id: int = 0x20,
        rate_hz: float = 1000.0,
        poll: str = "thread",
        max_bus_load: float = 0.8,
        stale_after_s: float = 0.003,
        lost_after_s: float = 0.5,
        reply_timeout_s: float | None = None,
        pair_gap_s: float = 0.0005,
        min_request_gap_s: float | None = None,
        max_catch_up: int = 20,
        use_rx_timestamps: bool = True,
        config_timeout_s: float = 0.1,
        config_retries: int = 3,
        calibration_index: int | None = None,
        bias_samples: int = 16,
        bus_kwargs: dict | None = None,
        history: int = 0,
        max_drain: int = 256,
        clock: Clock | None = None,
    ):
        super().__init__(name, clock)
        self.max_drain = max_drain
        self.interface = interface
        self.channel = channel
        self.bitrate = bitrate
        self.base_id = base_id
        self.rate_hz = rate_hz
        self.poll = poll
        self.max_bus_load = max_bus_load
        self.stale_after_s = stale_after_s
        self.lost_after_s = lost_after_s
        self.reply_timeout_s = reply_timeout_s
        self.pair_gap_s = pair_gap_s
        self.use_rx_timestamps = use_rx_timestamps
        self.config_timeout_s = config_timeout_s
        self.config_retries = config_retries
        self.calibration_index = calibration_index
        self.bias_samples = bias_samples
        self.bus_kwargs = dict(bus_kwargs or {})
        self.history: collections.deque[WrenchSample] | None = (
            collections.deque(maxlen=history) if history > 0 else None
        )
        self.C: np.ndarray | None = None  # gauge counts -> SI wrench
        self.matrix_rows: list | None = None
        self.counts_per_unit: tuple[int, int] | None = None
        self.unit_codes: tuple[int, int] | None = None
        self.serial: str | None = None
        self.firmware: tuple | None = None
        self.last_status_word = 0
        self.last_fault_word = 0
        self._bus = None
        self._notifier = None
        self._asm: OemGaugeAssembler | None = None
        self._lock = threading.Lock()
        self._outstanding: collections.deque = collections.deque()  # [seq, t_send_wall, answered]
        self._max_outstanding = 64
        self._seq = -1
        self._latest = None  # (t_ns, seq, valid, force, torque)
        self._gauges = collections.deque(maxlen=max(1, bias_samples))
        self._bias_g = np.zeros(6)
        self._running = False
        self._thread: threading.Thread | None = None
        self._last_send_done = 0.0
        #: no request starts sooner than this after the previous send returned (half a period by default)
        self.max_catch_up = max_catch_up  # late ticks made up (at most this many periods behind)
        self.min_request_gap_s = min_request_gap_s  # None: half a period (set at configure)
        for k in ("delayed_polls", "requests", "send_errors", "missed_polls", "late_replies", "unmatched_half", "unexpected",
                  "foreign", "status_errors", "listener_errors", "stamp_fallbacks"):
            self.counters.extra[k] = 0

    # --- configuration -------------------------------------------------------------------------------
    def _validate(self) -> None:
        if not isinstance(self.base_id, int) or not 0 <= self.base_id <= 0x7F:
            raise ValueError(f"{self.name}: setting 'base_id' = {self.base_id!r} must be an integer 0x00..0x7F")
        if not isinstance(self.bitrate, int) or self.bitrate <= 0:
            raise ValueError(f"{self.name}: setting 'bitrate' = {self.bitrate!r} must be a positive integer [bit/s]")
        for key in ("rate_hz", "stale_after_s", "lost_after_s", "config_timeout_s", "pair_gap_s"):
            v = getattr(self, key)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"{self.name}: setting '{key}' = {v!r} must be a positive number")
        if not 0 < self.max_bus_load <= 1:
            raise ValueError(f"{self.name}: setting 'max_bus_load' = {self.max_bus_load!r} must be in (0, 1]")
        if self.poll not in ("thread", "read"):
            raise ValueError(f"{self.name}: setting 'poll' = {self.poll!r} must be 'thread' or 'read'")
        if isinstance(self.max_drain, bool) or not isinstance(self.max_drain, int) or self.max_drain < 1:
            raise ValueError(f"{self.name}: setting 'max_drain' = {self.max_drain!r} must be an integer >= 1")
        if self.calibration_index is not None and not (
            isinstance(self.calibration_index, int) and 0 <= self.calibration_index <= 15
        ):
            raise ValueError(f"{self.name}: setting 'calibration_index' = {self.calibration_index!r} must be 0..15")
        need = required_bitrate(self.rate_hz)
        if need > self.max_bus_load * self.bitrate:
            raise ValueError(
                f"{self.name}: setting 'bitrate' = {self.bitrate} bit/s is too low for 'rate_hz' = "
                f"{self.rate_hz:g}: one reading is {len(READING_DLCS)} frames, "
                f"{sum(frame_bits(d) for d in READING_DLCS)} bits worst case, i.e. {need:.0f} bit/s, more than "
                f"'max_bus_load' = {self.max_bus_load:g} of the bus; use 500000 or 1000000 bit/s or a lower rate"
            )
        if self.reply_timeout_s is None:
            self.reply_timeout_s = max(0.005, 5.0 / self.rate_hz)
        # requests awaiting a reply: as many as the timeout spans (a bound, so a silent board costs no memory)
        self._max_outstanding = max(64, math.ceil(self.reply_timeout_s * self.rate_hz) + 8)
        if self.min_request_gap_s is None:
            self.min_request_gap_s = 0.5 / self.rate_hz

    def _where(self) -> str:
        return (f"interface {self.interface!r} channel {self.channel!r} base_id 0x{self.base_id:02X} "
                f"bitrate {self.bitrate}")

    def _id(self, op: int) -> int:
        return (self.base_id << 4) | op

    def _query(self, op: int, data: bytes, answer_ops: tuple, what: str) -> dict:
        import can

        bus = self._bus
        for _ in range(self.config_retries):
            got: dict = {}
            try:
                bus.send(can.Message(arbitration_id=self._id(op), data=data, is_extended_id=False), timeout=0.1)
            except can.CanError as exc:
                raise ConnectionError(f"{self.name}: cannot send {what} on {self._where()}: {exc}") from None
            deadline = time.monotonic() + self.config_timeout_s
            while len(got) < len(answer_ops):
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                msg = bus.recv(timeout=left)
                if msg is None:
                    break
                if msg.is_extended_id or msg.is_remote_frame:
                    continue
                for a in answer_ops:
                    if msg.arbitration_id == self._id(a) and a not in got:
                        got[a] = bytes(msg.data)
                        break
            if len(got) == len(answer_ops):
                return got
        raise ConnectionError(
            f"{self.name}: no answer to {what} after {self.config_retries} tries of {self.config_timeout_s:g} s "
            f"on {self._where()}; check settings 'interface', 'channel', 'base_id', 'bitrate' and the wiring"
        )

    def on_configure(self) -> None:
        import can

        self._validate()
        try:
            self._bus = can.Bus(interface=self.interface, channel=self.channel, bitrate=self.bitrate,
                                **self.bus_kwargs)
        except Exception as exc:  # noqa: BLE001 - python-can raises many types; name the settings
            self._bus = None
            raise ConnectionError(f"{self.name}: cannot open CAN {self._where()}: {type(exc).__name__}: {exc}") from None
        try:
            self._bus.set_filters([{"can_id": self.base_id << 4, "can_mask": 0x7F0, "extended": False}])
            if self.calibration_index is not None:
                ans = self._query(OP_SET_ACTIVE_CALIB, bytes([self.calibration_index]), (OP_SET_ACTIVE_CALIB,),
                                  "SET_ACTIVE_CALIB")
                if ans[OP_SET_ACTIVE_CALIB][:1] != bytes([self.calibration_index]):
                    raise ValueError(f"{self.name}: setting 'calibration_index' = {self.calibration_index}: the "
                                     f"board answered {ans[OP_SET_ACTIVE_CALIB].hex()}")
            rows = []
            for r in range(6):
                ans = self._query(OP_READ_MATRIX, bytes([r]), (2, 3, 4), f"READ_MATRIX row {r}")
                rows.append(parse_matrix_row(r, [ans[2], ans[3], ans[4]]))
            cpf, cpt = parse_counts_per_unit(
                self._query(OP_READ_COUNTS_PER_UNIT, b"", (OP_READ_COUNTS_PER_UNIT,), "READ_COUNTS_PER_UNIT")[
                    OP_READ_COUNTS_PER_UNIT])
            fu, tu = parse_unit_codes(
                self._query(OP_READ_UNIT_CODES, b"", (OP_READ_UNIT_CODES,), "READ_UNIT_CODES")[OP_READ_UNIT_CODES])
            self.C = calibration_matrix(rows, cpf, cpt, fu, tu)
            self.matrix_rows = rows
            self.counts_per_unit = (cpf, cpt)
            self.unit_codes = (fu, tu)
            try:  # informative only
                fw = self._query(OP_READ_FIRMWARE, b"", (OP_READ_FIRMWARE,), "READ_FIRMWARE")[OP_READ_FIRMWARE]
                if len(fw) >= 4:
                    self.firmware = (fw[0], fw[1], int.from_bytes(fw[2:4], "big"))
                sn = self._query(OP_READ_SERIALNR, b"", (OP_READ_SERIALNR,), "READ_SERIALNR")[OP_READ_SERIALNR]
                self.serial = sn.decode("ascii", "replace").rstrip("\x00 ")
            except ConnectionError:
                pass
        except ValueError as exc:
            self._shutdown_bus()
            raise ValueError(f"{self.name}: {exc} (read from the board on {self._where()})") from None
        except Exception:
            self._shutdown_bus()
            raise
        self._asm = OemGaugeAssembler(self.base_id, self.pair_gap_s,
                                      self._same_request if self.use_rx_timestamps else None)

    def _shutdown_bus(self) -> None:
        bus, self._bus = self._bus, None
        if bus is not None:
            try:
                bus.shutdown()
            except Exception:  # noqa: BLE001
                pass

    # --- lifecycle -----------------------------------------------------------------------------------
    def on_activate(self) -> None:
        import can

        self._latest = None
        with self._lock:
            self._outstanding.clear()
            self._asm.clear_pending()
        # drain what is left from configuration
        while self._bus.recv(timeout=0) is not None:
            pass
        self._running = True
        if self.poll == "thread":
            self._notifier = can.Notifier(self._bus, [self._on_frame], timeout=0.05)
            self._thread = threading.Thread(target=self._poll_loop, name=f"{self.name}-poll", daemon=True)
            self._thread.start()
        else:
            self._request()

    def _stop_threads(self, settle: bool = False) -> None:
        """Stop polling; with ``settle`` wait up to ``reply_timeout_s`` for the last replies, then count every
        request still unanswered as lost (so counters are final after deactivate/close)."""
        self._running = False
        th, self._thread = self._thread, None
        if th is not None and th is not threading.current_thread():
            th.join(timeout=1.0)
        if settle and (self._notifier is not None or self.poll == "read") and self._bus is not None:
            end = time.monotonic() + (self.reply_timeout_s or 0.005)
            while time.monotonic() < end:
                if self._notifier is None:
                    self._drain()
                with self._lock:
                    if all(e[2] for e in self._outstanding):
                        break
                time.sleep(0.0005)
        with self._lock:
            while self._outstanding:
                if not self._outstanding.popleft()[2]:
                    self.counters.lost += 1
        n, self._notifier = self._notifier, None
        if n is not None:
            try:
                n.stop(timeout=1.0)
            except Exception:  # noqa: BLE001
                pass

    def on_deactivate(self) -> None:
        self._stop_threads(settle=True)

    def on_error(self) -> None:
        self._stop_threads()

    def on_close(self) -> None:
        self._stop_threads(settle=True)
        self._shutdown_bus()

    # --- polling -------------------------------------------------------------------------------------
    def _poll_loop(self) -> None:
        period = 1.0 / self.rate_hz
        max_behind = self.max_catch_up * period
        deadline = time.monotonic()
        while self._running:
            deadline += period
            now = time.monotonic()
            if deadline > now:
                time.sleep(deadline - now)
            elif now - deadline > max_behind:  # far behind (stalled): skip the missed ticks, no burst
                missed = int((now - deadline) / period)
                self.counters.extra["missed_polls"] += missed
                deadline += missed * period
            # a little late: poll now and catch up, never faster than min_request_gap_s apart
            # never start a request within min_request_gap of the previous send's return: a send that was
            # delayed (preempted thread) must not leave two requests so close that a reply is ambiguous
            wait = self._last_send_done + self.min_request_gap_s - time.monotonic()
            if wait > 0:
                self.counters.extra["delayed_polls"] += 1
                time.sleep(wait)
            if not self._running:
                break
            self._request()

    def _request(self) -> None:
        import can

        bus = self._bus
        if bus is None:
            return
        now = time.time()
        with self._lock:
            self._expire(now)
            if not self.use_rx_timestamps:
                self._asm.clear_pending()
            self._seq += 1
            self._outstanding.append([self._seq, now, False])
            self.counters.extra["requests"] += 1
        try:
            bus.send(can.Message(arbitration_id=self.base_id << 4, data=b"", is_extended_id=False), timeout=0)
        except Exception:  # noqa: BLE001 - a full TX queue or bus-off must not stop the loop
            self.counters.extra["send_errors"] += 1
        self._last_send_done = time.monotonic()

    def _expire(self, now: float) -> None:
        out = self._outstanding
        while out and (now - out[0][1] > self.reply_timeout_s or len(out) > self._max_outstanding):
            e = out.popleft()
            if not e[2]:
                self.counters.lost += 1

    def _same_request(self, t_a: float, t_b: float) -> bool:
        ea = self._entry_for(t_a)
        eb = self._entry_for(t_b)
        return ea is not None and ea is eb

    def _entry_for(self, ts: float):
        for e in reversed(self._outstanding):
            if e[1] <= ts:
                return e
        return None

    # --- receive (Notifier thread, or read() in polled mode) ---------------------------------------------
    def _drain(self) -> None:
        """Polled mode: hand every frame waiting on the bus to :meth:`_on_frame`, stamped at its reception."""
        bus = self._bus
        if bus is None:
            return
        clock = self.clock
        for _ in range(self.max_drain):
            try:
                msg = bus.recv(timeout=0)
            except Exception:  # noqa: BLE001 - a bus error must not escape read()
                self.counters.extra["listener_errors"] += 1
                return
            if msg is None:
                return
            t_ns = clock.now_ns()
            age = time.time() - msg.timestamp  # python-can stamps frames with the wall clock
            if 0.0 <= age < 1.0:
                t_ns -= int(age * 1e9)
            else:
                self.counters.extra["stamp_fallbacks"] += 1
            self._on_frame(msg, t_ns)

    def _on_frame(self, msg, t_ns: int | None = None) -> None:
        if t_ns is None:
            t_ns = self.clock.now_ns()
        try:
            with self._lock:
                asm = self._asm
                res = asm.feed(msg.arbitration_id, msg.data, msg.is_extended_id, msg.is_remote_frame,
                               msg.timestamp)
                c = self.counters
                c.dropped_malformed = asm.malformed
                c.extra["unmatched_half"] = asm.unmatched_half
                c.extra["unexpected"] = asm.unexpected
                c.extra["foreign"] = asm.foreign
                if res is None:
                    return
                status, sg, t_first = res
                if self.use_rx_timestamps and t_first > 0:
                    e = self._entry_for(t_first)
                else:
                    e = self._outstanding[-1] if self._outstanding else None
                if e is None:
                    c.extra["late_replies"] += 1
                    return
                if e[2]:
                    c.duplicates += 1
                    return
                e[2] = True
                while self._outstanding and self._outstanding[0] is not e:
                    old = self._outstanding.popleft()
                    if not old[2]:
                        c.lost += 1
                seq = e[0]
                c.received += 1
                self.last_status_word = status
                if status:
                    self.last_fault_word = status
                    c.extra["status_errors"] += 1
                g = np.array(sg, dtype=np.float64)
                if status == 0:
                    self._gauges.append(g)
                w = self.C @ (g - self._bias_g)
                force = frozen_array(w[:3])
                torque = frozen_array(w[3:])
                self._latest = (t_ns, seq, status == 0, force, torque)
            if self.history is not None:
                self.history.append(WrenchSample(t_ns, seq, Status.OK if status == 0 else Status.ERROR, force, torque))
        except Exception:  # noqa: BLE001 - never raise into the Notifier thread
            self.counters.extra["listener_errors"] += 1

    # --- real-time surface ---------------------------------------------------------------------------
    def bias(self) -> bool:
        """Software bias: the mean of the last ``bias_samples`` healthy gauge readings becomes the zero."""
        with self._lock:
            if not self._gauges:
                return False
            self._bias_g = np.mean(np.array(self._gauges), axis=0)
        return True

    def clear_bias(self) -> None:
        with self._lock:
            self._bias_g = np.zeros(6)

    def read(self) -> WrenchSample:
        active = self.state is LifecycleState.ACTIVE
        if active and self.poll == "read":
            self._drain()  # the replies that arrived since the last read, then the next request
            if time.monotonic() - self._last_send_done >= self.min_request_gap_s:
                self._request()
            else:
                self.counters.extra["delayed_polls"] += 1
        latest = self._latest
        now = self.clock.now_ns()
        if latest is None or not active:
            self.counters.stale_reads += 1
            if latest is None:
                return WrenchSample(now, -1, Status.LOST, _NAN3, _NAN3)
            return WrenchSample(latest[0], latest[1], Status.LOST, latest[3], latest[4])
        t_ns, seq, valid, f, tq = latest
        st = Status.LOST if now - t_ns > self.lost_after_s * 1e9 else self.age_status(t_ns, valid)
        if st is Status.STALE or st is Status.LOST:
            self.counters.stale_reads += 1
        return WrenchSample(t_ns, seq, st, f, tq)

    @property
    def status_text(self) -> list[str]:
        return decode_status(self.last_status_word)
