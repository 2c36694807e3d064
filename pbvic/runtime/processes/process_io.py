"""What the runtime processes share: the JSON-lines protocol with the supervisor, timing messages and the
deployment's stack for a simulation (the cell's tool, object and camera: pbvic.runtime.stack.cell).

A child process (``python -m pbvic.runtime.processes.control_process`` …) prints one JSON object per line on stdout —
``{"event": "bound" | "ready" | "final" | "error" | "fault", …}`` — and reads commands the same way on stdin
(``{"cmd": "go", …}``, ``{"cmd": "stop"}``; end of stdin is a stop). Its logging goes to stderr. Any other
command carries an ``id`` and is a request the child answers with ``{"event": "reply", "id": …, "ok": …,
"result" | "reason": …}`` (the supervisor's lifecycle commands: hold, tare, start_task, recover).

The children present the Zenoh credentials :func:`zenoh_credentials` finds: the identity the supervisor
gave them (``PBVIC_ZENOH_USER`` and ``PBVIC_ZENOH_PASSWORD_FILE`` in their environment), else the
deployment's ``[zenoh] user`` and ``password_file``.
"""

from __future__ import annotations

import json
import math
import signal
import sys
import threading
import time
from collections import deque
from pathlib import Path

import numpy as np

from pbvic.config import ConfigError, Scenario, load_scenario
from pbvic.config.deployment import Deployment
from pbvic.wire.messages import Timing

__all__ = ["emit", "CommandReader", "stop_on_signals", "open_child_bus", "image_pixels", "timing_message", "stack_of",
           "scenario_of", "zenoh_credentials"]

_emit_lock = threading.Lock()


def emit(event: str, **fields) -> None:
    """One JSON line on stdout for the supervisor."""
    line = json.dumps({"event": event, **fields}, default=_plain)
    with _emit_lock:
        sys.stdout.write(line + "\n")
        sys.stdout.flush()


def _plain(v):
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return str(v)


def zenoh_credentials(dep: Deployment, environ: dict | None = None) -> dict:
    """``{"user": …, "password": …}`` for a child's ZenohBus (both None: no authentication)."""
    from pbvic.config.deployment import read_password
    from pbvic.wire.zenoh_config import credentials_from_env

    try:
        cred = credentials_from_env(environ)
        if cred["user"] is None and dep.zenoh.user is not None:
            cred = {"user": dep.zenoh.user, "password": read_password(dep.zenoh.password_file)}
    except ValueError as exc:
        raise ConfigError(f"zenoh credentials: {exc}") from None
    return cred


def stop_on_signals(stop: threading.Event) -> None:
    """SIGTERM and SIGINT set ``stop``: the process's loop ends at its next cycle and closes its devices."""
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())


def open_child_bus(config: str, connect: list[str], name: str, simulate: str | None = None,
                   render_camera: bool = False):
    """A child process's deployment, its Zenoh client session to the run's router and its liveliness token
    ``name`` (the supervisor watches it): ``(dep, bus, alive)``. ConfigError for a bad config. ``simulate``:
    the scenario of a dry run (``pbvic run --simulate``, ``--render-camera``), applied as the supervisor did."""
    from pbvic.config.deployment import load_deployment
    from pbvic.wire.bus import ZenohBus

    dep = load_deployment(config, simulate, render_camera)
    # zenoh's default largest message: with one of a batch, a secured service's estimation process never got
    # ready (not understood yet); the commands arrive at the supervisor's router, which has the bound
    bus = ZenohBus(dep.robot, connect=connect, mode="client", allow_remote=dep.zenoh.allow_remote,
                   **zenoh_credentials(dep))
    return dep, bus, bus.alive(name)


def image_pixels(dep) -> int:
    """Width × height of the images the deployment's Zenoh camera node sends (0: it sends none over Zenoh:
    landmark points, or an OpenCV camera): what a session carrying them must accept."""
    cam = dep.devices.camera
    if cam.kind != "zenoh" or getattr(cam, "payload", "image") != "image":
        return 0
    if dep.simulation is not None:  # the world's camera renders them
        c = load_scenario(dep.simulation.scenario).camera
        return int(c.width) * int(c.height)
    return int(dep.camera.width) * int(dep.camera.height)


class CommandReader:
    """Reads the supervisor's command lines on stdin in a daemon thread: the newest ``go`` payload,
    ``stop`` (also set at end of input), and the requests (commands with an ``id``) in ``requests``, oldest
    first, for the process's loop to answer. The thread only blocks on stdin: it takes the GIL once per line."""

    def __init__(self, stream=None):
        self.stream = stream if stream is not None else sys.stdin
        self.stop = threading.Event()
        self.go = threading.Event()
        self.go_payload: dict = {}
        self.requests: deque = deque(maxlen=64)
        self.bad_lines = 0
        self._thread = threading.Thread(target=self._run, name="supervisor-commands", daemon=True)
        self._thread.start()

    def _run(self):
        for line in self.stream:
            try:
                msg = json.loads(line)
                cmd = msg.get("cmd")
            except (ValueError, AttributeError):
                self.bad_lines += 1
                continue
            if cmd == "go":
                self.go_payload = msg
                self.go.set()
            elif cmd == "stop":
                break
            elif isinstance(cmd, str) and "id" in msg:
                self.requests.append(msg)
            else:
                self.bad_lines += 1
        self.stop.set()
        self.go.set()


def timing_message(task: str, snap: dict, seq: int, t_ns: int | None = None) -> Timing:
    """A Timing message from a LoopStats snapshot (``None`` percentiles before any cycle → 0)."""
    lat, cmp = snap["lateness_us"], snap["compute_us"]

    def f(v):
        return float(v) if v is not None else 0.0

    return Timing(time.monotonic_ns() if t_ns is None else t_ns, seq, task[:16], int(snap["cycles"]),
                  int(snap["missed"]), int(snap["skipped"]), f(lat["p50"]), f(lat["p99"]), f(lat["p999"]),
                  f(lat["max"]), f(snap["late_pct"]), f(cmp["p50"]), f(cmp["p99"]))


# --- the stack of a deployment --------------------------------------------------------------------------
def scenario_of(dep: Deployment) -> Scenario | None:
    return load_scenario(dep.simulation.scenario) if dep.simulation is not None else None


def stack_of(dep: Deployment, scn: Scenario | None = None):
    """The shared sections the stack is built from. A simulation deployment takes the ones its file does
    not set from its scenario, so ``pbvic run`` and ``pbvic sim`` of one scenario run the same stack."""
    if scn is None or dep.simulation is None:
        return dep
    given = dep.model_fields_set
    update = {k: getattr(scn, k) for k in ("impedance", "task", "estimator", "control") if k not in given}
    return dep.model_copy(update=update)


def resolve_path(p: str | Path) -> Path:
    return Path(p).expanduser().resolve()
