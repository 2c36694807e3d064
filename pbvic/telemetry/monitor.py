"""`pbvic monitor`: a live, read-only terminal view of a running robot (rich).

:class:`MonitorState` keeps what the view shows from the bus: the newest decoded message of every key, when
it came and how often, decode failures per key and reason, sequence gaps, holds and faults as they happen,
and which processes are up (liveliness tokens ``alive/*``). :meth:`MonitorState.render` draws it; nothing is
ever sent to the robot. :func:`run_monitor` drains a ``**`` subscription into it and refreshes the view a
few times a second, or prints one snapshot after a collection window (``once``).

Shown: the control process's phase, lifecycle, contact, hold reason and fault; its desired and compliant
positions, the wrench of the environment on the robot and the stream ages it reports; the raw F/T sample;
the object estimate with its uncertainty (σ per axis of position and rotation, the square roots of the
covariance's diagonal) and, in simulation, its error against the truth; joints and command; landmarks seen;
the loops' statistics (``timing/*``); per stream the type, rate, time since the last message, messages
decoded and rejected, and gaps.
"""

from __future__ import annotations

import math
import struct
import threading
import time
from collections import Counter, deque

import numpy as np

from pbvic.wire.messages import Decoded, DecodeStats, decode_any, peek_header
from pbvic.spatial import quat_angle, quat_conj, quat_mul, quat_to_rot
from pbvic.telemetry.topics import BUS_KEYS, IMAGE_KEY

__all__ = ["MonitorState", "run_monitor"]

_RATE_WINDOW_S = 2.0
_FRAME_HEAD = struct.Struct("<4sHHQqII")  # drivers/frames_codec.py: magic, version, flags, seq, t_ns, w, h


def _v(x, fmt: str = "+.3f", scale: float = 1.0) -> str:
    return "[" + ", ".join(format(scale * float(a), fmt) for a in np.asarray(x).ravel()) + "]"


def _rpy_deg(q) -> np.ndarray:
    """Roll, pitch, yaw of ``R = Rz Ry Rx`` (pbvic.spatial.rpy_to_rot's convention) [deg]."""
    R = quat_to_rot(np.asarray(q, float))
    pitch = math.asin(max(-1.0, min(1.0, -R[2, 0])))
    return np.degrees([math.atan2(R[2, 1], R[2, 2]), pitch, math.atan2(R[1, 0], R[0, 0])])


def _ago(dt: float | None) -> str:
    if dt is None:
        return "never"
    return f"{1e3 * dt:.0f} ms" if dt < 10 else f"{dt:.0f} s"


class MonitorState:
    """What the monitor knows of robot ``robot``. ``ingest`` from one thread; ``alive_changed`` from any."""

    def __init__(self, robot: str, source: str = "", clock=time.monotonic, bridge=None):
        self.robot, self.source, self.clock = robot, source, clock
        self.bridge = bridge  # a FoxgloveBridge fed with every decoded message (optional)
        self.bridge_errors = 0
        self.started = clock()
        self.latest: dict[str, object] = {}
        self.last_rx: dict[str, float] = {}
        self.rx_times: dict[str, deque] = {}
        self.stats: dict[str, DecodeStats] = {}
        self.gaps: Counter = Counter()
        self._last_seq: dict[str, int] = {}
        self.frames: dict = {}  # camera/frame: width, height, bytes of the newest
        self.holds: Counter = Counter()  # hold reason -> times the control process went into it
        self.faults = 0
        self.events: deque = deque(maxlen=8)
        self.processes: dict[str, tuple[bool, float]] = {}
        self._lock = threading.Lock()
        self._held = ""
        self._fault = False

    # --- input ------------------------------------------------------------------------------------------
    def ingest(self, key: str, payload: bytes, now: float | None = None) -> None:
        now = self.clock() if now is None else now
        self.last_rx[key] = now
        rx = self.rx_times.setdefault(key, deque())
        rx.append(now)
        while rx and rx[0] < now - _RATE_WINDOW_S:
            rx.popleft()
        stats = self.stats.setdefault(key, DecodeStats())
        if key == IMAGE_KEY or payload[:4] == b"PBVF":
            self._frame(key, payload, stats)
            self._forward("log_frame", payload)
            return
        d = decode_any(payload)
        want = BUS_KEYS.get(key)
        if d.ok and want is not None and type(d.value) is not want:
            d = Decoded(False, "msgtype")
        stats.record(d)
        if not d.ok:
            if stats.rejected[d.reason] == 1:  # the first of its kind: the streams table counts the rest
                self._event(f"{key}: rejected ({d.reason})")
            return
        h = peek_header(payload)
        last = self._last_seq.get(key)
        if last is not None and h.seq > last + 1:
            self.gaps[key] += h.seq - last - 1
        self._last_seq[key] = h.seq
        self.latest[key] = d.value
        if key == "control/status":
            self._status(d.value)
        self._forward("log", key, d.value)

    def _forward(self, method: str, *args) -> None:
        if self.bridge is None:
            return
        try:
            getattr(self.bridge, method)(*args)
        except Exception:  # noqa: BLE001 - a viewer's trouble never stops the monitor
            self.bridge_errors += 1

    def _frame(self, key: str, payload: bytes, stats: DecodeStats) -> None:
        try:
            magic, _v_, _f, _seq, _t, w, h = _FRAME_HEAD.unpack_from(payload, 0)
            ok = magic == b"PBVF"
        except struct.error:
            ok = False
        stats.record(Decoded(ok, None if ok else "short"))
        if ok:
            self.frames[key] = (w, h, len(payload))

    def _status(self, s) -> None:
        if s.hold_reason != self._held:
            if s.hold_reason:
                self.holds[s.hold_reason] += 1
                self._event(f"hold: {s.hold_reason}")
            else:
                self._event(f"hold released ({self._held})")
            self._held = s.hold_reason
        if s.fault and not self._fault:
            self.faults += 1
            self._event("controller fault")
        self._fault = s.fault

    def alive_changed(self, name: str, alive: bool) -> None:
        with self._lock:
            was = self.processes.get(name)
            self.processes[name] = (alive, self.clock())
            if was is not None or not alive:
                self._event(f"process {name} {'up' if alive else 'DOWN'}")

    def _event(self, text: str) -> None:
        self.events.append((self.clock(), text))

    # --- derived ----------------------------------------------------------------------------------------
    def rate_hz(self, key: str, now: float | None = None) -> float:
        """Messages per second over the last two seconds (0 if fewer than two, or none for a second)."""
        now = self.clock() if now is None else now
        rx = [t for t in self.rx_times.get(key, ()) if t >= now - _RATE_WINDOW_S]
        if len(rx) < 2 or now - rx[-1] > 1.0:
            return 0.0
        return (len(rx) - 1) / (rx[-1] - rx[0]) if rx[-1] > rx[0] else 0.0

    @property
    def decode_failures(self) -> int:
        return sum(s.total_rejected for s in self.stats.values())

    # --- view -------------------------------------------------------------------------------------------
    def render(self, now: float | None = None, width: int | None = None):
        """The view: its sections one under the other, or in two columns on a terminal ``width`` ≥ 190."""
        from rich.console import Group
        from rich.table import Table
        from rich.text import Text

        now = self.clock() if now is None else now

        def kv(title: str) -> Table:
            t = Table(title=title, title_justify="left", show_header=False, box=None, padding=(0, 1))
            t.add_column(style="bold", no_wrap=True)
            t.add_column(no_wrap=True)
            add = t.add_row
            # plain strings become Text: a unit like "[mm]" must not be read as rich markup
            t.add_row = lambda *cells: add(*(Text(c) if isinstance(c, str) else c for c in cells))
            return t

        def table(title: str, columns, left=("key", "type", "rejected", "task")) -> Table:
            t = Table(title=title, title_justify="left", box=None, padding=(0, 1))
            for col in columns:
                t.add_column(Text(col), justify="left" if col in left else "right", no_wrap=True)
            add = t.add_row
            t.add_row = lambda *cells: add(*(Text(c) if isinstance(c, str) else c for c in cells))
            return t

        fox = f" · Foxglove ws://{self.bridge.host}:{self.bridge.port}" if self.bridge is not None else ""
        parts = [Text(f"pbvic monitor · robot {self.robot}" + (f" · {self.source}" if self.source else "")
                      + f" · {now - self.started:.1f} s · read-only{fox}", style="bold")]

        procs = kv("Processes")
        with self._lock:
            items = sorted(self.processes.items())
        for name, (alive, since) in items:
            procs.add_row(name, Text("up" if alive else "DOWN", style="green" if alive else "bold red")
                          + Text(f" since {_ago(now - since)}"))
        if not items:
            procs.add_row("-", "no liveliness token seen")
        parts.append(procs)

        s = self.latest.get("control/status")
        ctl = kv("Control")
        if s is None:
            ctl.add_row("status", "no control/status yet")
        else:
            hold = Text(s.hold_reason, style="bold yellow") if s.hold_reason else Text("no")
            ctl.add_row("phase", Text(s.phase, style="bold cyan") + Text(f"   lifecycle {s.lifecycle}   contact "
                                                                         f"{'yes' if s.in_contact else 'no'}"))
            ctl.add_row("held", hold + Text("   fault ") + (Text("YES", style="bold red") if s.fault else Text("no")))
            ctl.add_row("force h_e [N]", f"{_v(s.h_e, '+.2f')}  |f| = {np.linalg.norm(s.h_e):.2f} N")
            ctl.add_row("moment m_e [N·m]", f"{_v(s.m_e, '+.4f')}  |m| = {np.linalg.norm(s.m_e):.4f} N·m")
            ctl.add_row("p_d / p_r [mm]", f"{_v(s.p_d, '+.1f', 1e3)} / {_v(s.p_r, '+.1f', 1e3)}")
            ages = "   ".join(f"{n} {'never' if a < 0 else f'{a:.1f} ms'}" for n, a in
                               (("arm", s.age_arm_ms), ("ft", s.age_ft_ms), ("estimate", s.age_estimate_ms)))
            ctl.add_row("stream ages", ages)
        w = self.latest.get("ft/wrench")
        if w is not None:
            ctl.add_row("F/T raw [N, N·m]", f"{_v(w.force, '+.2f')}  {_v(w.torque, '+.4f')}  {w.status.name}"
                        "  (not tared)")
        parts.append(ctl)

        e = self.latest.get("estimator/pose")
        est = kv("Estimate")
        if e is None:
            est.add_row("pose", "no estimator/pose yet")
        else:
            sd = np.sqrt(np.clip(np.diag(np.asarray(e.P)), 0.0, None))
            est.add_row("position [m]", f"{_v(e.p, '+.4f')}   σ [mm] {_v(sd[:3], '.2f', 1e3)}")
            est.add_row("rotation rpy [deg]", f"{_v(_rpy_deg(e.q), '+.2f')}   σ [deg] {_v(np.degrees(sd[3:]), '.3f')}")
            est.add_row("frame", f"{e.frame_seq}   status {e.status.name}   points {e.points_used}   contact rows "
                        f"{e.contact_rows}")
            tr = self.latest.get("sim/truth")
            if tr is not None:
                dq = quat_mul(np.asarray(e.q), quat_conj(np.asarray(tr.q_obj)))
                est.add_row("error vs truth", f"{1e3 * np.linalg.norm(np.asarray(e.p) - tr.p_obj):.2f} mm, "
                            f"{math.degrees(quat_angle(dq)):.3f}°")
        f = self.latest.get("camera/features")
        if f is not None:
            est.add_row("landmarks", f"{int(f.seen.sum())} of {len(f.points)} seen (frame {f.seq})")
        for k, (fw, fh, nbytes) in self.frames.items():
            est.add_row("images", f"{fw}×{fh}, {nbytes / 1e3:.0f} kB at {self.rate_hz(k, now):.1f} Hz")
        a, c = self.latest.get("arm/state"), self.latest.get("arm/command")
        if a is not None:
            est.add_row("joints [deg]", _v(np.degrees(a.q), "+.2f") + f"  {a.status.name}")
        if c is not None:
            est.add_row("command [deg]", _v(np.degrees(c.q), "+.2f"))
        parts.append(est)

        loops = table("Loops (timing/*)", ("task", "cycles", "missed", "skipped", "late p50/p99/p99.9/max [µs]",
                                            "late %", "compute p50/p99 [µs]"))
        tkeys = sorted(k for k in self.latest if k.startswith("timing/"))
        for k in tkeys:
            t = self.latest[k]
            loops.add_row(t.task, str(t.cycles), str(t.missed), str(t.skipped),
                          f"{t.lateness_p50_us:.0f}/{t.lateness_p99_us:.0f}/{t.lateness_p999_us:.0f}/{t.lateness_max_us:.0f}",
                          f"{t.late_pct:.2f}", f"{t.compute_p50_us:.0f}/{t.compute_p99_us:.0f}")
        if not tkeys:
            loops.add_row("-", "", "", "", "no timing/* yet", "", "")
        parts.append(loops)

        streams = table("Streams", ("key", "type", "rate [Hz]", "last", "decoded", "rejected", "gaps"))
        order = {k: i for i, k in enumerate(BUS_KEYS)}
        for k in sorted(self.stats, key=lambda k: (order.get(k, len(order)), k)):
            st = self.stats[k]
            v = self.latest.get(k)
            rej = (Text(f"{st.total_rejected} (" + ", ".join(f"{r} {n}" for r, n in sorted(st.rejected.items())) + ")",
                        style="bold red") if st.total_rejected else Text("0"))
            typ = type(v).__name__ if v is not None else ("frame" if k in self.frames else "-")
            streams.add_row(k, typ, f"{self.rate_hz(k, now):.1f}", _ago(now - self.last_rx[k]), str(st.accepted), rej,
                            str(self.gaps.get(k, 0)))
        if not self.stats:
            streams.add_row("-", "nothing received yet", "", "", "", "", "")
        parts.append(streams)

        errs = kv("Holds and errors")
        errs.add_row("holds", ", ".join(f"{r} ×{n}" for r, n in self.holds.most_common()) or "none")
        errs.add_row("faults", str(self.faults))
        errs.add_row("decode failures", str(self.decode_failures))
        if self.bridge_errors:
            errs.add_row("Foxglove errors", str(self.bridge_errors))
        for t, text in list(self.events):
            errs.add_row(f"-{now - t:.1f} s", text)
        parts.append(errs)
        if width is None or width < 190:
            return Group(*parts)
        title, procs, ctl, est, loops, streams, errs = parts
        grid = Table.grid(padding=(0, 4))
        grid.add_row(ctl, est)
        grid.add_row(Group(procs, errs), loops)
        return Group(title, grid, streams)


def run_monitor(bus, *, once: bool = False, window_s: float = 1.5, stop: threading.Event | None = None,
                source: str = "", refresh_hz: float = 4.0, console=None, bridge=None) -> int:
    """Show ``bus``'s robot live until ``stop`` is set, or (``once``) print one snapshot after ``window_s``.
    ``bridge``: a :class:`pbvic.telemetry.foxglove_bridge.FoxgloveBridge` to serve the same data to."""
    from rich.console import Console
    from rich.live import Live

    stop = stop or threading.Event()
    console = console or Console()
    if not console.is_terminal and console.width < 120:
        console = Console(width=140, file=console.file)  # a pipe: wide enough not to wrap the tables
    state = MonitorState(bus.robot, source, bridge=bridge)
    q = bus.queue("**", 8192)
    watch = bus.on_alive("**", state.alive_changed)
    try:
        def pump() -> None:
            now = state.clock()
            for key, payload in q.drain():
                state.ingest(key, payload, now)

        if once:
            deadline = time.monotonic() + window_s
            while not stop.is_set() and time.monotonic() < deadline:
                pump()
                stop.wait(0.02)
            pump()
            console.print(state.render(width=console.width))
            return 0
        with Live(state.render(width=console.width), console=console, refresh_per_second=refresh_hz, transient=False,
                  redirect_stdout=False, redirect_stderr=False) as live:
            period = 1.0 / refresh_hz
            next_draw = 0.0
            while not stop.is_set():
                pump()
                if time.monotonic() >= next_draw:
                    live.update(state.render(width=console.width))
                    next_draw = time.monotonic() + period
                stop.wait(0.02)
        return 0
    finally:
        watch.close()
        q.close()
