"""ATI Net F/T (and Ethernet Axia) over RDT/UDP, calibration from ``GET /netftapi2.xml``.

Wire facts: PROTOCOLS.md §1. Requests are 8 bytes ``>HHI`` (0x1234, command, sample_count); records are
36 bytes ``>III6i`` (rdt_sequence, ft_sequence, status, Fx..Tz counts), all big-endian.

Lifecycle (pbvic.interfaces.Device):

* ``configure``: validate the settings, read the calibration (counts per force / torque, unit strings,
  RDT rate) from the sensor's XML over HTTP, open the UDP socket. Unreachable sensor -> ``ConnectionError``
  naming host and port; missing/garbled calibration or unknown units -> ``ValueError`` naming the tag.
* ``activate``: start the receive thread, send START (0x0002, sample_count 0) and repeat it every
  ``start_retry_wait_s`` until the first record arrives (at most ``start_retries`` times), else
  ``ConnectionError``.
* ``read``: latest sample, never blocks. ``OK`` if younger than ``stale_after_s``, ``STALE`` if older,
  ``LOST`` if none since activation or older than ``lost_after_s`` or the device is not active, ``ERROR`` if
  the record's status word reports a fault (the word is kept in ``last_status_word``). The monitor-condition
  (threshold) warning ``0x80010000`` is not a fault (PROTOCOLS.md §1.4): the values are valid and ``read``
  says ``OK``, with the warning visible in ``status_kind == "threshold"`` / ``threshold_warning``,
  ``last_status_word``, the ``status_threshold`` counter and one log line when it appears.
* ``deactivate`` / ``close`` / ``on_error``: send STOP (0x0000), stop the thread (close also closes the socket).

Polling (``poll=``): ``"thread"`` (default) - a receive thread takes each record as it arrives (stamped when
``recvfrom`` returned). ``"read"`` - no thread: ``read()`` drains the socket without blocking, every pending
record parsed and counted exactly as the thread does (at most ``max_drain`` per call; the rest waits for the
next), each stamped with the kernel's receive time (``SO_TIMESTAMPNS`` as in :mod:`drivers.udp_cyclic`:
records that waited in the socket between two reads keep their arrival time, so staleness is judged as in
thread mode), then supervises the stream and returns the newest accepted record. ``activate`` waits for the
first record in the calling thread. START, STOP and bias are sent by the caller in both modes, a reconnect's
START by whoever supervises. This is the control process's mode: one thread runs arm, F/T and controller.

Stream supervision (the receive thread, or each ``read()`` in polled mode; no extra thread): when no record
has arrived for ``stale_after_s`` the stream is counted as stalled once (``extra["stream_stalls"]``) - this
is what a second client stealing the stream looks like (the sensor answers whoever sent the last START,
§1.1). If ``reconnect_after_s`` is not ``None`` and the stream has been silent that long, the driver re-sends
START, then again every ``reconnect_after_s`` while it stays silent (``extra["reconnects"]`` counts the STARTs
sent). After a re-START the sensor restarts rdt_sequence, so sequence tracking restarts too (no false loss).

Sequence accounting on rdt_sequence with a signed 32-bit difference d (wraps at 2**32):
``d > 1`` -> ``lost += d-1`` (the missing numbers are remembered in a bounded window); ``d < 1`` -> dropped;
if the number was one of the missing ones it is a late (reordered) record: ``lost -= 1`` and
``extra["out_of_order"] += 1``, otherwise it is a repeat: ``extra["repeated"] += 1``. ``duplicates`` is the sum
of both (DeviceCounters' definition). ``resync_after`` consecutive backward records that follow each other
mean the sensor restarted its counter: tracking restarts (``extra["resyncs"]``). ft_sequence is informative:
a repeat is counted as ``ft_seq_stalled``, a step backwards as ``ft_seq_backwards``; ``WrenchSample.seq`` is
the ft_sequence (the sensor's own sample number).

[UNVERIFIED] protocol details are settings, not constants: ``calibration_path`` and ``xml_tags`` (the XML field
names differ per firmware), ``units`` (extra unit strings of the web page), ``http_port``/``rdt_port``,
``require_rate`` (whether comrdtrate must equal ``rate_hz``), ``start_command`` (only 0x0002; the buffered
0x0003 layout is unverified, so datagrams of any length but 36 are dropped and counted), ``stale_after_s``,
``lost_after_s``, ``reconnect_after_s``, ``start_retries``/``start_retry_wait_s`` (ROS driver: 10 × 100 ms).
An explicit ``calibration=NetFTCalibration(...)`` skips HTTP (sensors without the web page).
"""

from __future__ import annotations

import collections
import ipaddress
import logging
import math
import select
import socket
import struct
import threading
import time
import urllib.error
import urllib.request
import xml.etree.ElementTree as ET
from dataclasses import dataclass


from pbvic.interfaces import Clock, ForceTorqueSensor, LifecycleState
from pbvic.types import Status, WrenchSample, frozen_array

from drivers.udp_cyclic import ANC_SIZE, enable_kernel_stamps, kernel_stamp_ns

__all__ = [
    "RDT_REQ",
    "RDT_REC",
    "CMD_STOP",
    "CMD_START",
    "CMD_BIAS",
    "STATUS_THRESHOLD_WARNING",
    "FORCE_UNITS_TO_N",
    "TORQUE_UNITS_TO_NM",
    "NetFTCalibration",
    "parse_calibration_xml",
    "parse_record",
    "pack_request",
    "RdtStreamTracker",
    "NetFTSensor",
]

log = logging.getLogger(__name__)

RDT_REQ = struct.Struct(">HHI")
RDT_REC = struct.Struct(">III6i")
RDT_HEADER = 0x1234
CMD_STOP = 0x0000
CMD_START = 0x0002
CMD_BIAS = 0x0042
STATUS_THRESHOLD_WARNING = 0x80010000

_LBF = 4.4482216152605
_KGF = 9.80665
# unit strings as the sensor's web page reports them, normalised by _norm_unit (lower case, no separators)
FORCE_UNITS_TO_N = {
    "n": 1.0,
    "kn": 1000.0,
    "lbf": _LBF,
    "lb": _LBF,
    "klbf": 1000.0 * _LBF,
    "kgf": _KGF,
    "kg": _KGF,
    "gf": _KGF * 1e-3,
    "g": _KGF * 1e-3,
}
TORQUE_UNITS_TO_NM = {
    "nm": 1.0,
    "nmm": 1e-3,
    "knm": 1000.0,
    "lbfin": _LBF * 0.0254,
    "lbin": _LBF * 0.0254,
    "lbfft": _LBF * 0.3048,
    "lbft": _LBF * 0.3048,
    "kgfcm": _KGF * 0.01,
    "kgcm": _KGF * 0.01,
}


def _norm_unit(s: str) -> str:
    return "".join(ch for ch in s.strip().lower() if ch.isalnum())


def pack_request(command: int, sample_count: int = 0) -> bytes:
    return RDT_REQ.pack(RDT_HEADER, command & 0xFFFF, sample_count & 0xFFFFFFFF)


def parse_record(data: bytes):
    """``(rdt_seq, ft_seq, status, counts_tuple)`` for a 36-byte datagram, ``None`` for anything else."""
    if len(data) != RDT_REC.size:
        return None
    v = RDT_REC.unpack(data)
    return v[0], v[1], v[2], v[3:]


# --------------------------------------------------------------------------------------------------------
# calibration
# --------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class NetFTCalibration:
    counts_per_force: float  # counts per force unit
    counts_per_torque: float  # counts per torque unit
    force_unit: str
    torque_unit: str
    rdt_rate_hz: float | None = None
    force_unit_si: float | None = None  # SI value of one force unit (None: look up force_unit)
    torque_unit_si: float | None = None

    @property
    def newton_per_count(self) -> float:
        u = self.force_unit_si if self.force_unit_si is not None else FORCE_UNITS_TO_N[_norm_unit(self.force_unit)]
        return u / self.counts_per_force

    @property
    def newton_metre_per_count(self) -> float:
        u = (self.torque_unit_si if self.torque_unit_si is not None
             else TORQUE_UNITS_TO_NM[_norm_unit(self.torque_unit)])
        return u / self.counts_per_torque


DEFAULT_TAGS = {
    "counts_per_force": "cfgcpf",
    "counts_per_torque": "cfgcpt",
    "force_unit": "scfgfu",
    "torque_unit": "scfgtu",
    "rdt_rate": "comrdtrate",
}


def _positive_number(text: str | None, tag: str) -> float:
    if text is None or not text.strip():
        raise ValueError(f"calibration: <{tag}> is missing or empty")
    try:
        v = float(text.strip())
    except ValueError:
        raise ValueError(f"calibration: <{tag}> = {text.strip()[:40]!r} is not a number") from None
    if not math.isfinite(v) or v <= 0:
        raise ValueError(f"calibration: <{tag}> = {text.strip()[:40]!r} must be a finite positive number")
    return v


def _unit_tables(units: dict | None):
    fu, tu = dict(FORCE_UNITS_TO_N), dict(TORQUE_UNITS_TO_NM)
    if units:
        fu.update({_norm_unit(k): float(v) for k, v in units.get("force", {}).items()})
        tu.update({_norm_unit(k): float(v) for k, v in units.get("torque", {}).items()})
    return fu, tu


def calibration_from_values(cpf, cpt, force_unit: str, torque_unit: str, rdt_rate_hz=None,
                            units: dict | None = None) -> NetFTCalibration:
    """Validate explicit calibration values (same checks as the XML path)."""
    fu_table, tu_table = _unit_tables(units)
    cpf = _positive_number(str(cpf), "counts_per_force")
    cpt = _positive_number(str(cpt), "counts_per_torque")
    if _norm_unit(str(force_unit)) not in fu_table:
        raise ValueError(f"calibration: force unit {str(force_unit)[:40]!r} is unknown (known: {sorted(fu_table)})")
    if _norm_unit(str(torque_unit)) not in tu_table:
        raise ValueError(f"calibration: torque unit {str(torque_unit)[:40]!r} is unknown (known: {sorted(tu_table)})")
    return NetFTCalibration(cpf, cpt, str(force_unit), str(torque_unit), rdt_rate_hz,
                            fu_table[_norm_unit(str(force_unit))], tu_table[_norm_unit(str(torque_unit))])


def parse_calibration_xml(data: bytes | str, tags: dict | None = None, units: dict | None = None) -> NetFTCalibration:
    """Parse the sensor's configuration XML. Raises only ``ValueError`` (naming the tag) on bad input.

    The tag names are configuration (``tags``), defaulting to the ones public clients read
    (PROTOCOLS.md §1.5a); the field set differs per firmware [UNVERIFIED per device]. ``units`` may add unit
    strings: ``{"force": {"daN": 10.0}, "torque": {"daN-m": 10.0}}`` (SI value of one unit).
    """
    fu_table, tu_table = _unit_tables(units)
    t = dict(DEFAULT_TAGS)
    if tags:
        t.update(tags)
    try:
        root = ET.fromstring(data)
    except (ET.ParseError, ValueError, TypeError) as exc:
        raise ValueError(f"calibration: the XML does not parse ({exc})") from None
    except Exception as exc:  # noqa: BLE001 - expat can raise odd things on odd input; keep the contract
        raise ValueError(f"calibration: the XML does not parse ({type(exc).__name__}: {exc})") from None

    def text(tag: str) -> str | None:
        el = root if root.tag == tag else root.find(f".//{tag}")
        return None if el is None else (el.text or "")

    cpf = _positive_number(text(t["counts_per_force"]), t["counts_per_force"])
    cpt = _positive_number(text(t["counts_per_torque"]), t["counts_per_torque"])
    fu = text(t["force_unit"])
    tu = text(t["torque_unit"])
    if fu is None or not fu.strip():
        raise ValueError(f"calibration: <{t['force_unit']}> (force unit) is missing or empty")
    if tu is None or not tu.strip():
        raise ValueError(f"calibration: <{t['torque_unit']}> (torque unit) is missing or empty")
    if _norm_unit(fu) not in fu_table:
        raise ValueError(
            f"calibration: <{t['force_unit']}> = {fu.strip()[:40]!r} is an unknown force unit "
            f"(known: {sorted(fu_table)}; setting 'units' adds more)"
        )
    if _norm_unit(tu) not in tu_table:
        raise ValueError(
            f"calibration: <{t['torque_unit']}> = {tu.strip()[:40]!r} is an unknown torque unit "
            f"(known: {sorted(tu_table)}; setting 'units' adds more)"
        )
    rate_txt = text(t["rdt_rate"])
    rate = None
    if rate_txt is not None and rate_txt.strip():
        rate = _positive_number(rate_txt, t["rdt_rate"])
    return NetFTCalibration(cpf, cpt, fu.strip(), tu.strip(), rate,
                            fu_table[_norm_unit(fu)], tu_table[_norm_unit(tu)])


# --------------------------------------------------------------------------------------------------------
# sequence tracking (pure, fuzzable)
# --------------------------------------------------------------------------------------------------------
def _i32(x: int) -> int:
    x &= 0xFFFFFFFF
    return x - 0x1_0000_0000 if x & 0x8000_0000 else x


class RdtStreamTracker:
    """Sequence bookkeeping for one RDT stream. ``feed`` returns the parsed record to accept or ``None``.

    Never raises on any bytes. Counters are plain ints (read them from another thread freely)."""

    def __init__(self, missing_window: int = 256, resync_after: int = 3):
        self.missing_window = missing_window
        self.resync_after = resync_after
        self.received = 0
        self.malformed = 0
        self.lost = 0
        self.repeated = 0
        self.out_of_order = 0
        self.resyncs = 0
        self.ft_seq_stalled = 0
        self.ft_seq_backwards = 0
        self.status_threshold = 0
        self.status_fault = 0
        self.restart()

    def restart(self) -> None:
        """Forget the sequence (a new START: the sensor restarts rdt_sequence)."""
        self.last_rdt: int | None = None
        self.last_ft: int | None = None
        self._missing: collections.OrderedDict[int, None] = collections.OrderedDict()
        self._back_run: list[int] = []

    @property
    def duplicates(self) -> int:
        return self.repeated + self.out_of_order

    def feed(self, data: bytes):
        try:
            rec = parse_record(data)
        except Exception:  # noqa: BLE001 - e.g. a non-bytes object; never raise into the loop
            rec = None
        if rec is None:
            self.malformed += 1
            return None
        rdt, ft, status, _ = rec
        if self.last_rdt is not None:
            d = _i32(rdt - self.last_rdt)
            if d < 1:
                if rdt in self._missing:
                    del self._missing[rdt]
                    self.lost -= 1
                    self.out_of_order += 1
                    return None
                # a run of consecutive backward records = the counter restarted (device restart)
                if self._back_run and _i32(rdt - self._back_run[-1]) == 1:
                    self._back_run.append(rdt)
                else:
                    self._back_run = [rdt]
                if len(self._back_run) >= self.resync_after:
                    self.resyncs += 1
                    # the earlier records of the run were counted as repeats; they were not
                    self.repeated -= len(self._back_run) - 1
                    self.lost += len(self._back_run) - 1  # dropped before the restart was recognised
                    self._missing.clear()
                    self._back_run = []
                    self.last_rdt = rdt
                    self.last_ft = None
                    self._accept(ft, status)
                    return rec
                self.repeated += 1
                return None
            if d > 1:
                self.lost += d - 1
                for k in range(1, min(d, self.missing_window + 1)):
                    self._missing[(self.last_rdt + k) & 0xFFFFFFFF] = None
                while len(self._missing) > self.missing_window:
                    self._missing.popitem(last=False)
        self._back_run = []
        self.last_rdt = rdt
        self._accept(ft, status)
        return rec

    def _accept(self, ft: int, status: int) -> None:
        self.received += 1
        if self.last_ft is not None:
            dft = _i32(ft - self.last_ft)
            if dft == 0:
                self.ft_seq_stalled += 1
            elif dft < 0:
                self.ft_seq_backwards += 1
        self.last_ft = ft
        if status == STATUS_THRESHOLD_WARNING:
            self.status_threshold += 1
        elif status != 0:
            self.status_fault += 1


# --------------------------------------------------------------------------------------------------------
# the driver
# --------------------------------------------------------------------------------------------------------
_NAN3 = frozen_array([math.nan] * 3)


class NetFTSensor(ForceTorqueSensor):
    """ATI Net F/T over RDT. All timing settings in seconds; see the module docstring for behaviour."""

    def __init__(
        self,
        name: str = "netft",
        *,
        host: str = "192.168.1.1",
        rdt_port: int = 49152,
        http_port: int = 80,
        calibration_path: str = "/netftapi2.xml",
        calibration: NetFTCalibration | None = None,
        xml_tags: dict | None = None,
        units: dict | None = None,
        start_command: int = CMD_START,
        http_timeout_s: float = 1.0,
        rate_hz: float = 1000.0,
        require_rate: bool = False,
        stale_after_s: float = 0.003,
        lost_after_s: float = 0.5,
        start_retries: int = 10,
        start_retry_wait_s: float = 0.1,
        reconnect_after_s: float | None = 0.1,
        local_host: str = "0.0.0.0",
        local_port: int = 0,
        recv_buffer_bytes: int = 1 << 20,
        history: int = 0,
        poll: str = "thread",
        max_drain: int = 1024,
        clock: Clock | None = None,
    ):
        super().__init__(name, clock)
        self.poll = poll
        self.max_drain = max_drain
        self.kernel_stamps = False  # polled mode: whether the socket delivers kernel receive stamps
        self.host = host
        self.rdt_port = rdt_port
        self.http_port = http_port
        self.calibration_path = calibration_path
        self.calibration = calibration
        self.xml_tags = xml_tags
        self.units = units
        self.start_command = start_command
        self.http_timeout_s = http_timeout_s
        self.rate_hz = rate_hz
        self.require_rate = require_rate
        self.stale_after_s = stale_after_s
        self.lost_after_s = lost_after_s
        self.start_retries = start_retries
        self.start_retry_wait_s = start_retry_wait_s
        self.reconnect_after_s = reconnect_after_s
        self.local_host = local_host
        self.local_port = local_port
        self.recv_buffer_bytes = recv_buffer_bytes
        #: every accepted sample, newest last, when ``history > 0`` (tests, recording)
        self.history: collections.deque[WrenchSample] | None = (
            collections.deque(maxlen=history) if history > 0 else None
        )
        self.tracker = RdtStreamTracker()
        self.last_status_word = 0  # status word of the latest record
        self.last_fault_word = 0  # latest non-zero status word seen
        self.status_kind = "ok"  # "ok" | "threshold" | "fault" for the latest record
        self.rdt_rate_hz: float | None = None
        self._sock: socket.socket | None = None
        self._addr: tuple[str, int] | None = None
        self._thread: threading.Thread | None = None
        self._running = False
        self._first = threading.Event()
        self._latest: tuple | None = None  # (t_ns, seq, valid, force, torque)
        self._fscale = 0.0
        self._tscale = 0.0
        self._last_start_ns = 0
        self._stalled = False
        self._send_lock = threading.Lock()
        self._stop_pending = False  # a START was sent and no STOP since
        self._last_log_ns = -(10**18)
        for k in ("foreign", "stream_stalls", "reconnects", "starts_sent", "stops_sent", "biases_sent",
                  "repeated", "out_of_order", "resyncs", "ft_seq_stalled", "ft_seq_backwards",
                  "status_threshold", "status_fault", "socket_errors", "stamp_fallbacks", "drain_capped",
                  "flushed"):
            self.counters.extra[k] = 0

    # --- configuration -------------------------------------------------------------------------------
    def _validate(self) -> None:
        if not isinstance(self.host, str) or not self.host:
            raise ValueError(f"{self.name}: setting 'host' = {self.host!r} must be a host name or IP address")
        for key in ("rdt_port", "http_port", "local_port"):
            v = getattr(self, key)
            lo = 0 if key == "local_port" else 1
            if not isinstance(v, int) or not lo <= v <= 65535:
                raise ValueError(f"{self.name}: setting '{key}' = {v!r} must be an integer port {lo}..65535")
        for key in ("stale_after_s", "lost_after_s", "start_retry_wait_s", "http_timeout_s", "rate_hz"):
            v = getattr(self, key)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"{self.name}: setting '{key}' = {v!r} must be a positive number")
        if self.reconnect_after_s is not None and not self.reconnect_after_s > 0:
            raise ValueError(f"{self.name}: setting 'reconnect_after_s' = {self.reconnect_after_s!r} must be "
                             "positive or None (never reconnect)")
        if self.start_command != CMD_START:
            raise ValueError(f"{self.name}: setting 'start_command' = {self.start_command!r}: only 0x0002 (real-time, "
                             "one 36-byte record per datagram) is supported; the buffered layout is unverified")
        if self.poll not in ("thread", "read"):
            raise ValueError(f"{self.name}: setting 'poll' = {self.poll!r} must be 'thread' or 'read'")
        if isinstance(self.max_drain, bool) or not isinstance(self.max_drain, int) or self.max_drain < 1:
            raise ValueError(f"{self.name}: setting 'max_drain' = {self.max_drain!r} must be an integer >= 1")
        if not isinstance(self.start_retries, int) or self.start_retries < 1:
            raise ValueError(f"{self.name}: setting 'start_retries' = {self.start_retries!r} must be >= 1")
        try:
            infos = socket.getaddrinfo(self.host, self.rdt_port, socket.AF_INET, socket.SOCK_DGRAM)
        except (socket.gaierror, UnicodeError) as exc:
            raise ValueError(f"{self.name}: setting 'host' = {self.host!r} does not resolve ({exc})") from None
        self._addr = infos[0][4][:2]
        if ipaddress.ip_address(self._addr[0]).is_unspecified:
            raise ValueError(f"{self.name}: setting 'host' = {self.host!r} is not a sensor address")

    def _fetch_calibration(self) -> NetFTCalibration:
        url = f"http://{self.host}:{self.http_port}{self.calibration_path}"
        try:
            with urllib.request.urlopen(url, timeout=self.http_timeout_s) as resp:
                body = resp.read(1 << 20)
        except urllib.error.HTTPError as exc:
            raise ConnectionError(
                f"{self.name}: sensor at host {self.host!r} http_port {self.http_port} answered HTTP {exc.code} "
                f"for {self.calibration_path!r} (setting 'calibration_path'); cannot read the calibration"
            ) from None
        except (urllib.error.URLError, OSError, ValueError) as exc:
            reason = getattr(exc, "reason", exc)
            raise ConnectionError(
                f"{self.name}: cannot reach the sensor's web server at host {self.host!r} http_port "
                f"{self.http_port} ({reason}); check settings 'host' and 'http_port'"
            ) from None
        try:
            return parse_calibration_xml(body, self.xml_tags, self.units)
        except ValueError as exc:
            raise ValueError(f"{self.name}: {url}: {exc}") from None

    def on_configure(self) -> None:
        self._validate()
        if self.calibration is None:
            cal = self._fetch_calibration()
        else:
            c = self.calibration
            cal = calibration_from_values(c.counts_per_force, c.counts_per_torque, c.force_unit, c.torque_unit,
                                          c.rdt_rate_hz, self.units)
        if self.require_rate and cal.rdt_rate_hz is not None and abs(cal.rdt_rate_hz - self.rate_hz) > 1e-6:
            raise ValueError(
                f"{self.name}: the sensor streams at {cal.rdt_rate_hz:g} Hz (comrdtrate) but setting 'rate_hz' "
                f"= {self.rate_hz:g}; set the sensor's RDT rate or the setting"
            )
        self.calibration = cal
        self.rdt_rate_hz = cal.rdt_rate_hz
        self._fscale = cal.newton_per_count
        self._tscale = cal.newton_metre_per_count
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            try:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, self.recv_buffer_bytes)
            except OSError:
                pass
            sock.bind((self.local_host, self.local_port))
        except OSError as exc:
            sock.close()
            raise ConnectionError(
                f"{self.name}: cannot bind UDP {self.local_host}:{self.local_port} (settings 'local_host', "
                f"'local_port'): {exc}"
            ) from None
        if self.poll == "read":
            sock.setblocking(False)
            self.kernel_stamps = enable_kernel_stamps(sock)
        else:
            sock.settimeout(self._poll_timeout())
        self._sock = sock

    def _poll_timeout(self) -> float:
        t = self.stale_after_s
        if self.reconnect_after_s is not None:
            t = min(t, self.reconnect_after_s)
        return max(0.0005, min(0.01, t / 2))

    # --- commands ------------------------------------------------------------------------------------
    def _send(self, command: int, count: int = 0) -> bool:
        sock = self._sock
        if sock is None or self._addr is None:
            return False
        try:
            with self._send_lock:
                sock.sendto(pack_request(command, count), self._addr)
            return True
        except OSError:
            self.counters.extra["socket_errors"] += 1
            return False

    def _send_start(self) -> None:
        self.tracker.restart()
        self._last_start_ns = self.clock.now_ns()
        self._stop_pending = True
        if self._send(self.start_command, 0):
            self.counters.extra["starts_sent"] += 1

    def _send_stop(self) -> None:
        if self._send(CMD_STOP, 0):
            self.counters.extra["stops_sent"] += 1
            self._stop_pending = False

    def bias(self) -> bool:
        """Send the sensor's software-bias command (0x0042): later records are tared on the sensor."""
        if not self.active:
            return False
        ok = self._send(CMD_BIAS, 0)
        if ok:
            self.counters.extra["biases_sent"] += 1
        return ok

    # --- lifecycle -----------------------------------------------------------------------------------
    def on_activate(self) -> None:
        self._latest = None
        self._stalled = False
        self._first.clear()
        self._running = True
        if self.poll == "thread":
            self._thread = threading.Thread(target=self._rx_loop, name=f"{self.name}-rx", daemon=True)
            self._thread.start()
        else:
            self._flush()
        for _ in range(self.start_retries):
            self._send_start()
            if self._wait_first(self.start_retry_wait_s):
                return
        self._stop_thread()
        self._send_stop()
        raise ConnectionError(
            f"{self.name}: no RDT record from host {self.host!r} rdt_port {self.rdt_port} after "
            f"{self.start_retries} START requests ({self.start_retry_wait_s:g} s apart); check settings "
            "'host', 'rdt_port' and that RDT is enabled on the sensor"
        )

    def _wait_first(self, timeout_s: float) -> bool:
        if self.poll == "thread":
            return self._first.wait(timeout_s)
        deadline = time.monotonic() + timeout_s
        while not self._first.is_set():  # polled: take the records from this thread
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            try:
                select.select([self._sock], [], [], left)
            except (OSError, ValueError):
                return False
            self._drain()
        return True

    def _flush(self) -> None:
        """Drop what waits in the socket from an earlier stream (polled mode, before START)."""
        sock = self._sock
        while sock is not None:
            try:
                sock.recv(256)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self.counters.extra["socket_errors"] += 1
                return
            self.counters.extra["flushed"] += 1

    def _stop_thread(self) -> None:
        self._running = False
        th = self._thread
        if th is not None and th is not threading.current_thread():
            th.join(timeout=1.0)
        self._thread = None

    def on_deactivate(self) -> None:
        self._send_stop()
        self._stop_thread()

    def on_error(self) -> None:
        self._send_stop()
        self._stop_thread()

    def on_close(self) -> None:
        if self._sock is not None and self._stop_pending:
            self._send_stop()  # a stream left running would keep flooding the network
        self._stop_thread()
        sock, self._sock = self._sock, None
        if sock is not None:
            try:
                sock.close()
            except OSError:
                pass

    # --- receive thread ------------------------------------------------------------------------------
    def _rx_loop(self) -> None:
        sock = self._sock
        if sock is None:
            return
        addr = self._addr
        while self._running:
            try:
                data, src = sock.recvfrom(256)
            except socket.timeout:
                self._supervise()
                continue
            except OSError:
                if not self._running:
                    break
                self.counters.extra["socket_errors"] += 1
                time.sleep(0.001)
                continue
            t_ns = self.clock.now_ns()
            try:
                if src[0] != addr[0] or src[1] != addr[1]:
                    self.counters.extra["foreign"] += 1
                    continue
                self._handle(data, t_ns)
            except Exception:  # noqa: BLE001 - never let a bad datagram kill the loop
                self.counters.dropped_malformed += 1
            self._supervise()

    def _drain(self) -> None:
        """Polled mode: take every record waiting in the socket (at most ``max_drain``), kernel-stamped."""
        sock = self._sock
        if sock is None:
            return
        addr, x, clock = self._addr, self.counters.extra, self.clock
        kernel = self.kernel_stamps
        for _ in range(self.max_drain):
            try:
                if kernel:
                    data, anc, _flags, src = sock.recvmsg(256, ANC_SIZE)
                else:
                    data, src = sock.recvfrom(256)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                x["socket_errors"] += 1  # e.g. ECONNREFUSED from an ICMP of an earlier send
                return
            t_ns = clock.now_ns()
            if kernel:
                t_k = kernel_stamp_ns(anc, t_ns, time.time_ns())
                if t_k is None:
                    x["stamp_fallbacks"] += 1
                else:
                    t_ns = t_k
            try:
                if src[0] != addr[0] or src[1] != addr[1]:
                    x["foreign"] += 1
                    continue
                self._handle(data, t_ns)
            except Exception:  # noqa: BLE001 - never let a bad datagram escape read()
                self.counters.dropped_malformed += 1
        x["drain_capped"] += 1

    def _handle(self, data: bytes, t_ns: int) -> None:
        tr = self.tracker
        rec = tr.feed(data)
        c = self.counters
        c.dropped_malformed = tr.malformed
        c.lost = tr.lost
        c.duplicates = tr.duplicates
        c.received = tr.received
        x = c.extra
        x["repeated"] = tr.repeated
        x["out_of_order"] = tr.out_of_order
        x["resyncs"] = tr.resyncs
        x["ft_seq_stalled"] = tr.ft_seq_stalled
        x["ft_seq_backwards"] = tr.ft_seq_backwards
        x["status_threshold"] = tr.status_threshold
        x["status_fault"] = tr.status_fault
        if rec is None:
            return
        _, ft, status, counts = rec
        fs, ts = self._fscale, self._tscale
        force = frozen_array((counts[0] * fs, counts[1] * fs, counts[2] * fs))
        torque = frozen_array((counts[3] * ts, counts[4] * ts, counts[5] * ts))
        self.last_status_word = status
        valid = status == 0 or status == STATUS_THRESHOLD_WARNING  # a warning, not a fault: values valid
        if status == 0:
            self.status_kind = "ok"
        else:
            kind = "threshold" if status == STATUS_THRESHOLD_WARNING else "fault"
            if kind == "threshold" and self.status_kind != "threshold":
                log.warning("%s: monitor-condition (threshold) warning 0x%08X on the sensor", self.name, status)
            self.status_kind = kind
            self.last_fault_word = status
        self._latest = (t_ns, ft, valid, force, torque)
        self._stalled = False
        if self.history is not None:
            self.history.append(WrenchSample(t_ns, ft, Status.OK if valid else Status.ERROR, force, torque))
        self._first.set()

    def _supervise(self) -> None:
        """Stall detection and reconnect, run by the receive thread after every datagram or timeout."""
        now = self.clock.now_ns()
        latest = self._latest
        last = latest[0] if latest is not None else self._last_start_ns
        silent_s = (now - last) * 1e-9
        if latest is not None and not self._stalled and silent_s > self.stale_after_s:
            self._stalled = True
            self.counters.extra["stream_stalls"] += 1
            if now - self._last_log_ns > 1_000_000_000:  # at most one line a second
                self._last_log_ns = now
                log.warning("%s: no RDT record for %.1f ms (stream stopped, or another client took it with "
                            "START); %d stalls so far", self.name, silent_s * 1e3,
                            self.counters.extra["stream_stalls"])
        if (
            self.reconnect_after_s is not None
            and self._first.is_set()
            and silent_s > self.reconnect_after_s
            and (now - self._last_start_ns) * 1e-9 > self.reconnect_after_s
        ):
            self.counters.extra["reconnects"] += 1
            log.warning("%s: stream silent for %.0f ms, re-sending START", self.name, silent_s * 1e3)
            self._send_start()

    # --- real-time surface ---------------------------------------------------------------------------
    def read(self) -> WrenchSample:
        if self.poll == "read" and self._running and self.state is LifecycleState.ACTIVE:
            self._drain()
            self._supervise()
        latest = self._latest
        now = self.clock.now_ns()
        if latest is None or self.state is not LifecycleState.ACTIVE:
            self.counters.stale_reads += 1
            if latest is None:
                return WrenchSample(now, -1, Status.LOST, _NAN3, _NAN3)
            t_ns, seq, valid, f, tq = latest
            return WrenchSample(t_ns, seq, Status.LOST, f, tq)
        t_ns, seq, valid, f, tq = latest
        if (now - t_ns) > self.lost_after_s * 1e9:
            st = Status.LOST
        else:
            st = self.age_status(t_ns, valid)
        if st is Status.STALE or st is Status.LOST:
            self.counters.stale_reads += 1
        return WrenchSample(t_ns, seq, st, f, tq)

    @property
    def threshold_warning(self) -> bool:
        """The latest record carried the monitor-condition (threshold) warning (``read`` still says OK)."""
        return self.status_kind == "threshold"

    @property
    def stream_silent_s(self) -> float:
        """Seconds since the latest record (inf if none)."""
        latest = self._latest
        return math.inf if latest is None else (self.clock.now_ns() - latest[0]) * 1e-9

    @property
    def local_address(self) -> tuple[str, int] | None:
        return None if self._sock is None else self._sock.getsockname()
