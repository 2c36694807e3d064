"""``pbvic run --check``: a deployment's preflight — nothing moves.

One row per check (what, result, detail), in this order:

* **config**: the file validates (every refusal names its key) and the access files are usable;
* **zenoh**: the session opens on the configured ``listen`` / ``connect`` endpoints as ``pbvic run`` opens it
  (router, access control, the stack's identity), and is closed at the end;
* **simulation** (a ``[simulation]`` deployment): the simulated cell is started and the devices are reached
  through it, on loopback;
* **devices**, through their real drivers: the arm's handshake and first state (the C4G and RSI controllers
  call the PC: a thread at the control loop's real-time settings answers every cycle with a hold — the
  controller's own target until mode 4, then the position it holds, an RSI correction of 0 — while the
  other devices are checked, and at the end the C4G leaves open mode the way ``pbvic run`` does), the F/T
  sensor's first sample, the camera's first frame (its size against ``[camera]``);
* **real time**: what the control (and a local estimation) process would get — ``SCHED_FIFO`` at the
  configured priority, the configured CPUs, the memory lock (:func:`pbvic.runtime.processes.realtime.probe_realtime`);
  a refusal is a warning (the run goes on without it, as ``pbvic run`` does), not a failure.

Exit status: 0 all good, 1 a device or endpoint did not answer (named), 2 a configuration error (the key
named). Each check waits at most the driver's own timeouts (the arm's ``handshake_timeout_s`` and
``open_mode_timeout_s``) or ``frame_timeout_s`` for the camera's first frame.
"""

from __future__ import annotations

import shutil
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from pbvic.config import ConfigError
from pbvic.types import Status

__all__ = ["Check", "Preflight", "preflight", "format_table", "run_check"]

OK, WARN, FAILED, SKIPPED = "ok", "warn", "FAILED", "skipped"


@dataclass(frozen=True)
class Check:
    """One row: ``what`` was checked, its ``result`` (ok, warn, FAILED, skipped) and the ``detail``;
    ``config``: a failure that is a configuration error (exit status 2)."""

    what: str
    result: str
    detail: str = ""
    config: bool = False


class Preflight:
    """The checks of one deployment, in the order they ran; :attr:`status` is the exit status."""

    def __init__(self, config_path: str | Path):
        self.config_path = str(config_path)
        self.checks: list[Check] = []

    def add(self, what: str, result: str, detail: str = "", config: bool = False) -> Check:
        c = Check(what, result, detail, config)
        self.checks.append(c)
        return c

    @property
    def status(self) -> int:
        failed = [c for c in self.checks if c.result == FAILED]
        if any(c.config for c in failed):
            return 2
        return 1 if failed else 0

    def summary(self) -> str:
        failed = [c for c in self.checks if c.result == FAILED]
        if not failed:
            warned = [c.what for c in self.checks if c.result == WARN]
            return "all good" + (f" (warnings: {', '.join(warned)})" if warned else "")
        if self.status == 2:
            return "configuration error: " + ", ".join(c.what for c in failed if c.config)
        return "did not answer or could not be opened: " + ", ".join(c.what for c in failed)


def format_table(pf: Preflight) -> str:
    """The checks as a plain-text table (for a terminal and the journal alike); a detail of several lines
    continues under its column."""
    rows = [("CHECK", "RESULT", "DETAIL")] + [(c.what, c.result, c.detail) for c in pf.checks]
    w0 = max(len(r[0]) for r in rows)
    w1 = max(len(r[1]) for r in rows)
    lines = []
    for what, result, detail in rows:
        parts = (detail or "").splitlines() or [""]
        lines.append(f"{what:<{w0}}  {result:<{w1}}  {parts[0]}".rstrip())
        lines += [f"{'':<{w0}}  {'':<{w1}}  {p}".rstrip() for p in parts[1:]]
    return "\n".join(lines)


def _error_text(exc: BaseException) -> str:
    return str(exc) if isinstance(exc, (ConfigError, OSError, TimeoutError, ConnectionError)) and str(exc) \
        else f"{type(exc).__name__}: {exc}"


def _where(section) -> str:
    """Where a device is reached, from its config section."""
    d = section.model_dump()
    if "channel" in d:
        return f"{d['interface']} {d['channel']}"
    if "source" in d:
        return str(d["source"])
    if "host" in d:
        port = d.get("port", d.get("rdt_port"))
        return f"{d['host']}:{port}" if port is not None else d["host"]
    return ""


# --- the checks ---------------------------------------------------------------------------------------------
def _check_realtime(pf: Preflight, dep) -> None:
    from pbvic.runtime.processes.realtime import RealtimeSettings, probe_realtime

    rt = dep.realtime
    procs = [("control", rt.control_priority, rt.control_cpus, rt.lock_memory)]
    if dep.processes.estimation == "local":
        procs.append(("estimation", rt.estimation_priority, rt.estimation_cpus, False))
    for name, priority, cpus, lock in procs:
        got = probe_realtime(RealtimeSettings(priority=priority, cpus=frozenset(cpus) if cpus else None,
                                              lock_memory=lock))
        asked = {"priority": f"SCHED_FIFO {priority}", "cpus": f"CPUs {sorted(cpus or [])}",
                 "lock_memory": "memory lock"}
        items = [(k, got[k]) for k in ("priority", "cpus", "lock_memory") if got[k] != "off"]
        if not items:
            pf.add(f"real time: {name}", OK, "nothing asked for ([realtime])")
            continue
        refused = [k for k, v in items if v != "ok"]
        detail = "; ".join(f"{asked[k]}: {v}" for k, v in items)
        if refused:
            detail += ("\nthe run goes on without it (each refusal is logged); as a service: LimitRTPRIO, "
                       "CAP_SYS_NICE, LimitMEMLOCK, CPUAffinity (deploy/systemd/pbvic.service)")
        pf.add(f"real time: {name}", WARN if refused else OK, detail)


def _open_zenoh(pf: Preflight, sup) -> bool:
    from pbvic.wire.bus import BusError

    z = sup.dep.zenoh
    try:
        sup.open_bus()
    except BusError as exc:
        pf.add("zenoh", FAILED, str(exc))
        return False
    except ConfigError as exc:
        pf.add("zenoh", FAILED, str(exc), config=True)
        return False
    for e in sup.bus.listen:
        pf.add(f"zenoh listen {e}", OK, "opened (the run's router)" + (", users authenticated" if z.users_file else "")
               + (", access control loaded" if z.acl_file else ""))
    for e in sup.bus.connect:
        pf.add(f"zenoh connect {e}", OK, "answered")
    return True


class _HeldArm:
    """The arm answered with a hold by a thread of its own at the control loop's real-time settings (on a
    loaded machine a normal thread's replies come late, as the control thread's would without them): the
    driver's inline responder in that thread, each cycle's step returning no command (the last one is
    kept: the controller's own target until mode 4, then the position held; for RSI a correction of 0).
    :meth:`close` ends it there (the C4G leaves open mode as in ``pbvic run``)."""

    def __init__(self, arm, realtime):
        import threading

        self.arm = arm
        self.first = None  # the first valid state
        self.error: BaseException | None = None
        self.t_handshake_s: float | None = None
        self._realtime = realtime
        self._stop = threading.Event()
        self._answered = threading.Event()
        self._thread = threading.Thread(target=self._run, name="check-arm", daemon=True)

    def start(self) -> "_HeldArm":
        self._thread.start()
        return self

    def _step(self, st):
        if self.first is None and st.status is Status.OK:
            self.first = st
            self._answered.set()
        return None

    def _run(self) -> None:
        from pbvic.runtime.processes.realtime import apply_realtime

        apply_realtime(self._realtime, thread="check: arm")
        t0 = time.monotonic()
        try:
            self.arm.activate()
            self.t_handshake_s = time.monotonic() - t0
            self.arm.serve(self._step, self._stop)
        except BaseException as exc:  # noqa: BLE001 - reported in the arm's row
            self.error = exc
        finally:
            self._answered.set()
            _close(self.arm)

    def wait_first(self, timeout_s: float):
        """The first valid state (None: see ``error``, or none within ``timeout_s``)."""
        self._answered.wait(timeout_s)
        return self.first

    def close(self) -> None:
        self._stop.set()
        self._thread.join(10.0)


def _first_sample(ft, timeout_s: float):
    deadline = time.monotonic() + timeout_s
    while True:
        s = ft.read()
        if s.status is Status.OK or time.monotonic() >= deadline:
            return s
        time.sleep(0.002)


def _camera(dep, bus, section):
    from pbvic.devices import build_device
    from pbvic.runtime.processes.process_io import scenario_of

    if section.kind != "zenoh":
        return build_device("camera", section)
    if bus is None:
        raise ConnectionError("no Zenoh session (see the zenoh row): a camera on the bus cannot be reached")
    period_ms = dep.camera.period_ms if dep.camera is not None else scenario_of(dep).camera.period_ms
    return build_device("camera", section, robot=dep.robot, session=bus.session, rate_hz=1000.0 / period_ms)


def _close(device) -> None:
    try:
        device.close()
    except Exception:  # noqa: BLE001 - closing what a check opened; the check's row says what happened
        pass


def _check_devices(pf: Preflight, sup, bus_ok: bool, frame_timeout_s: float) -> None:
    """The arm (bound first: the controller calls it; held until the end), the simulated cell of a
    simulation deployment, the F/T sensor, the camera; everything opened is closed again, the arm last."""
    dep = sup.dep
    opened: list = []
    try:
        arm, what = _bind_arm(pf, dep)
        if arm is not None:
            opened.append(arm)
        overrides: dict = {}
        if dep.simulation is not None:
            overrides = _start_cell(pf, sup, arm, bus_ok)
            if overrides is None:
                return
            frame_timeout_s = max(frame_timeout_s, 30.0)  # the cell's camera worker starts its renderer
        if arm is not None:
            opened[-1] = _hold_arm(pf, dep, arm, what)
        _check_ft(pf, dep, overrides, opened)
        _check_camera(pf, dep, sup.bus if bus_ok else None, overrides, opened, frame_timeout_s)
    finally:
        for d in reversed(opened):  # the arm last: it leaves open mode after the others are closed
            _close(d)


def _bind_arm(pf: Preflight, dep):
    """The arm's driver with its port bound (inline responder: :class:`_HeldArm` answers); ``(None, what)``
    and a failed row if it cannot be built or bound."""
    from pbvic.devices import build_device

    section = dep.devices.arm
    what = f"arm ({section.kind}) {_where(section)}"
    arm = None
    try:
        arm = build_device("arm", section.model_copy(update={"responder": "inline"}))
        arm.configure()
        return arm, f"arm ({section.kind}) udp {section.host}:{arm.port}"
    except ConfigError as exc:
        pf.add(what, FAILED, str(exc), config=True)
    except Exception as exc:  # noqa: BLE001 - a port that cannot be bound, named
        hint = " (a port below 1024 needs CAP_NET_BIND_SERVICE, which the systemd unit gives)" \
            if isinstance(exc, PermissionError) else ""
        pf.add(what, FAILED, f"cannot open the driver's port: {_error_text(exc)}{hint}")
        if arm is not None:
            _close(arm)
    return None, what


def _start_cell(pf: Preflight, sup, arm, bus_ok: bool) -> dict | None:
    """The simulated cell, calling ``arm``: the device overrides it reports (None: it did not start)."""
    from pbvic.runtime.processes.supervisor import SupervisorError

    if arm is None or not bus_ok:
        pf.add("simulation", SKIPPED, "needs the arm's port and the Zenoh session (see above)")
        return None
    try:
        overrides = sup.start_cell(arm.port)
    except (SupervisorError, ConfigError) as exc:
        pf.add("simulation", FAILED, str(exc).splitlines()[0], config=isinstance(exc, ConfigError))
        return None
    pf.add("simulation", OK, f"the simulated cell of {Path(sup.dep.simulation.scenario).name} serves the devices "
                             "on loopback")
    return overrides


def _hold_arm(pf: Preflight, dep, arm, what: str) -> "_HeldArm":
    from pbvic.runtime.processes.realtime import RealtimeSettings

    rt = dep.realtime
    held = _HeldArm(arm, RealtimeSettings(priority=rt.control_priority,
                                          cpus=frozenset(rt.control_cpus) if rt.control_cpus else None)).start()
    timeout = getattr(arm, "handshake_timeout_s", 0.0) + getattr(arm, "open_mode_timeout_s", 0.0) \
        + getattr(arm, "connect_timeout_s", 0.0) + 5.0
    st = held.wait_first(timeout)
    if st is not None:
        q = ", ".join(f"{x:.3f}" for x in st.q)
        pf.add(what, OK, f"handshake in {held.t_handshake_s:.1f} s, {len(st.q)} joints, {arm.period_s * 1e3:g} ms "
                         f"cycle; first state q = [{q}] rad; answered with a hold")
    else:
        why = _error_text(held.error) if held.error is not None else \
            f"no valid state within {timeout:g} s of the handshake"
        hint = "" if dep.simulation is not None else \
            f"\nis the controller's program running and calling this PC on udp {_where(dep.devices.arm)}?"
        pf.add(what, FAILED, why + hint)
    return held


def _check_ft(pf: Preflight, dep, overrides: dict, opened: list) -> None:
    from pbvic.devices import build_device

    section = dep.devices.ft.model_copy(update=overrides.get("ft", {}))
    what = f"ft ({section.kind}) {_where(section)}"
    try:
        ft = build_device("ft", section)
        opened.append(ft)
        ft.configure()
        ft.activate()
        s = _first_sample(ft, 5.0)  # a sensor streams at ~1 kHz: generous for a loaded machine
        if s.status is not Status.OK:
            raise TimeoutError(f"no sample within 5 s of the stream's start (status {s.status.name})")
        pf.add(what, OK, f"first sample: force [{', '.join(f'{x:.2f}' for x in s.force)}] N")
    except ConfigError as exc:
        pf.add(what, FAILED, str(exc), config=True)
    except Exception as exc:  # noqa: BLE001 - named in the row
        pf.add(what, FAILED, _error_text(exc))


def _check_camera(pf: Preflight, dep, bus, overrides: dict, opened: list, timeout_s: float) -> None:
    section = dep.devices.camera.model_copy(update=overrides.get("camera", {}))
    what = f"camera ({section.kind}" + (f", {section.payload}" if section.kind == "zenoh" else "") \
        + f") {_where(section)}".rstrip()
    if dep.processes.estimation == "remote":
        pf.add(what, SKIPPED, "the estimation host's camera: check it there (pbvic estimate on that host)")
        return
    try:
        cam = _camera(dep, bus, section)
        opened.append(cam)
        cam.configure()
        cam.activate()
        fr = cam.wait_for(-1, timeout_s)  # every FrameGrabber waits the same way
        # a frame that came is the camera answering; how fresh frames are is the run's (timing/estimation)
        if fr.status not in (Status.OK, Status.STALE) or fr.seq < 0:
            seen = f"the newest (seq {fr.seq}) older than its lost_after_s" if fr.seq >= 0 else "none"
            raise TimeoutError(f"no frame within {timeout_s:g} s (status {fr.status.name}: {seen}; "
                               f"received {getattr(getattr(cam, 'counters', None), 'received', '?')})")
        _frame_row(pf, what, dep, fr)
    except ConfigError as exc:
        pf.add(what, FAILED, str(exc), config=True)
    except Exception as exc:  # noqa: BLE001 - named in the row
        pf.add(what, FAILED, _error_text(exc))


def _frame_row(pf: Preflight, what: str, dep, fr) -> None:
    if fr.image is None:
        n = 0 if fr.points is None else int((~(fr.points != fr.points).any(axis=1)).sum())
        pf.add(what, OK, f"first frame: {n} landmark points seen")
        return
    h, w = fr.image.shape[:2]
    cam = dep.camera
    if cam is not None and (w, h) != (cam.width, cam.height):
        pf.add(what, FAILED, f"camera.width/camera.height: the calibration is for {cam.width}×{cam.height} but "
                             f"the camera delivers {w}×{h}", config=True)
        return
    pf.add(what, OK, f"first frame: {w}×{h}" + (" grey" if fr.image.ndim == 2 else " colour"))


def preflight(config_path: str | Path, frame_timeout_s: float = 10.0, simulate: str | Path | None = None,
              render_camera: bool = False) -> Preflight:
    """Run every check of the deployment at ``config_path`` (see the module docstring); ``simulate``: against
    that scenario's simulated cell, every device address replaced (``pbvic run --check --simulate``)."""
    from pbvic.runtime.processes.supervisor import Supervisor

    pf = Preflight(config_path)
    out = Path(tempfile.mkdtemp(prefix="pbvic-check-"))  # the simulated cell's logs; nothing is kept
    sup = None
    try:
        try:
            sup = Supervisor(config_path, None, out, simulate=simulate, render_camera=render_camera)
        except ConfigError as exc:
            pf.add("config", FAILED, str(exc), config=True)
            return pf
        dep = sup.dep
        pf.add("config", OK, f"robot {dep.robot!r}: arm {dep.devices.arm.kind}, F/T {dep.devices.ft.kind}, camera "
                             f"{dep.devices.camera.kind}; lifecycle {dep.lifecycle.mode}"
                             + (f", simulated cell {Path(dep.simulation.scenario).name}" if dep.simulation else ""))
        bus_ok = _open_zenoh(pf, sup)
        _check_devices(pf, sup, bus_ok, frame_timeout_s)
        _check_realtime(pf, dep)  # last: locking the memory faults every page in, nothing to wait on meanwhile
        return pf
    finally:
        if sup is not None:
            sup.stop()
        shutil.rmtree(out, ignore_errors=True)


def run_check(config_path: str | Path, stream=None, simulate: str | Path | None = None,
              render_camera: bool = False) -> int:
    """``pbvic run --check``: the checks, their table and the verdict on ``stream`` (stdout); the exit status."""
    stream = stream if stream is not None else sys.stdout
    against = f" against the simulated cell of {simulate}" if simulate else ""
    print(f"pbvic run --check: {config_path}{against} (nothing moves)", file=stream, flush=True)
    pf = preflight(config_path, simulate=simulate, render_camera=render_camera)
    print(format_table(pf), file=stream)
    print(f"result: {pf.summary()}", file=stream, flush=True)
    return pf.status
