"""``pbvic run``: the supervisor of a deployment's processes.

It opens the deployment's Zenoh session (the other processes, monitors and recorders connect to it), starts
the control process (which opens the arm's port), for a simulation deployment the MuJoCo world as hardware
on loopback (sim_backend/hardware.py: C4G Open controller, Net F/T, Zenoh camera), hands the control process
the ports the simulation reports, starts the estimation process, and then watches them:

* a crashed estimation process is restarted after a backoff (``[lifecycle] estimation_backoff_s``, doubling
  with each crash; the control process holds on the stale estimate meanwhile); the restart is a spare
  started with it and kept in standby (``estimation_spare``: its imports and configuration done, it starts on
  ``go``), so that the estimate is back well within the safety supervisor's ``estimate_max_age`` (a cold
  start took 3-10 s on 2 shared cores, past the 2 s after which a trip aborts the task); ``estimation_failures``
  crashes within ``estimation_window_s`` end a run (a service: ``error``) with that reason; nor is it
  restarted when it ended on a configuration error (the file changed since the start: a run ends with status 2, a
  service goes to ``error``); a child's configuration error at the start makes ``pbvic run`` exit 2 too;
* SIGINT / SIGTERM stop everything cleanly: the control loop ends with the arm holding its last command and
  the C4G driver leaving open mode, then the estimator, then the simulation;
* the run ends when the control process ends (the task done, ``--duration`` elapsed, an arm fault).

It writes ``summary.json`` (``pbvic sim``'s contract per experiment plus ``timing``) and the force/moment figure
into ``--out``, and returns non-zero if a task failed. Each child's stderr goes to ``<out>/<name>.log``.

**Lifecycle** (pbvic/runtime/service/lifecycle.py) and how it maps onto the processes:

* ``configure``: the deployment file is read again and the processes started as above; the control loop
  runs and answers the arm every cycle, holding (``inactive``). It is done when the first ``control/status``
  of the loop has arrived.
* ``activate`` / ``deactivate``: the control process releases / sets the controller's hold (stdin request
  ``hold``); the task pauses while held. ``tare``, ``start_task`` go to the control process the same way.
* ``stop``: the processes are stopped as on SIGTERM (the arm held, open mode left): ``unconfigured``.
* ``error``: the control process ended on its own (an arm fault, a device, a crash: the others are stopped)
  or the controller latched a fault (the loop still runs, holding). ``recover`` clears a latched fault
  (``inactive``) or, when the loop had ended, cleans up (``unconfigured``). A ``configure`` that fails
  stops what it started: still ``unconfigured``, the reason in its reply and ``last_error``.

The commands come over Zenoh (pbvic/runtime/service/commands.py, ``pbvic ctl``), one at a time in a lifecycle
thread, while the main thread keeps watching. ``[lifecycle] mode = "run"`` (the default) configures,
activates and lets the task start by itself, and the run ends with the control process, as above;
``mode = "service"`` brings the deployment to ``start`` and runs until SIGTERM, the task waiting for
``start_task``.

**systemd** (pbvic/runtime/service/notify.py): ``READY=1`` once the start state is reached (the devices active and
the control loop's first status received, unless the start state is ``unconfigured``), ``STATUS=`` with
the state and phase, ``STOPPING=1`` when it shuts down. ``WATCHDOG=1`` comes from a thread of its own (from
READY on, at a quarter of the interval), so neither a command nor a stop on another thread delays it: it
goes out while the main thread beats (or runs a shutdown, for at most the processes' own stop timeouts)
and, while the control loop should run, its ``control/status`` is fresh. The arm's stream lost: ``error``
with the reason first, then the other processes are stopped, the pings going on.

A service that starts while the marker of its previous run (``$STATE_DIRECTORY/pbvic-running``, else in
``--out``) is still there, or with ``$NRESTARTS`` > 0, follows a run that did not end cleanly (systemd's
``Restart=``): ``start = "active"`` then stops at ``inactive`` unless ``[lifecycle]
reactivate_after_restart = true``.

**Access** (pbvic/config/access.py): with ``[zenoh] users_file`` the session accepts only authenticated
sessions; the supervisor writes a private copy of the dictionary (``$RUNTIME_DIRECTORY`` or a temporary
folder, mode 0600) adding an identity of its own for each child (``pbvic-control``, ``pbvic-estimation``,
the simulated cell's ``pbvic-camera``) with a new random password, and hands each child its own
(``PBVIC_ZENOH_USER``, ``PBVIC_ZENOH_PASSWORD_FILE``); ``acl_file`` loads the access control, to which
:func:`pbvic.config.access.stack_acl` adds the children's rules: each may publish only its own keys.
"""

from __future__ import annotations

import json
import logging
import os
import queue
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import deque
from pathlib import Path

from pbvic import SOURCE_ROOT
from pbvic.config import ConfigError
from pbvic.config.access import STACK_IDENTITIES, placeholders, read_acl, read_users, stack_acl
from pbvic.config.deployment import Deployment, load_deployment, read_password
from pbvic.config.secret_files import write_private
from pbvic.runtime.service.lifecycle import Lifecycle
from pbvic.runtime.processes.process_io import image_pixels
from pbvic.runtime.service.notify import Notifier, StatusFreshness, Watchdog, WatchdogThread, child_environment
from pbvic.wire.zenoh_config import message_size_limit

__all__ = ["ChildProcess", "SupervisorError", "ChildConfigError", "Supervisor", "run_deployment", "ft_overrides",
           "start_steps", "is_restart", "RUNNING_MARKER"]

log = logging.getLogger("pbvic.run")
#: control steps a run records per second (the 1 ms loop)
_RECORDED_STEPS_PER_S = 1000

#: how long the control loop's first status may take after its process said ready [s]
_FIRST_STATUS_S = 30.0


class _Either:
    """``is_set()`` of any of some events (a wait cancelled by a shutdown or by a stop command)."""

    def __init__(self, *events: threading.Event):
        self.events = events

    def is_set(self) -> bool:
        return any(e.is_set() for e in self.events)


def ft_overrides(kind: str, info: dict) -> dict:
    """Every address key of the F/T section, from the simulated cell's ready line ``info``: the cell's
    loopback ports, never a configured address."""
    if kind == "netft":
        return {"host": info["host"], "local_host": info["host"], "local_port": 0, "rdt_port": info["netft_rdt_port"],
                "http_port": info["netft_http_port"]}
    return {"interface": info["can_interface"], "channel": info["can_channel"], "host": info["can_host"],
            "port": info["can_port"]}


class SupervisorError(RuntimeError):
    """A process of the run could not be started or answered wrongly; the message names it."""


class ChildConfigError(SupervisorError):
    """A process of the run found a configuration error (its ``error`` event of kind ``config``, the key
    named): ``pbvic run`` exits with status 2, which systemd does not restart (RestartPreventExitStatus=2)."""


class ChildProcess:
    """A child speaking the JSON-lines protocol (pbvic.runtime.processes.process_io) on stdout/stdin; its stderr goes
    to ``log_path``. It never gets the systemd notify variables (only the supervisor speaks to systemd)."""

    def __init__(self, name: str, args: list[str], log_path: Path, env: dict | None = None):
        self.name = name
        self.log_path = log_path
        self._log = open(log_path, "a", buffering=1)
        root = str(SOURCE_ROOT)
        env = child_environment(dict(os.environ if env is None else env))
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        env["PYTHONUNBUFFERED"] = "1"
        env.setdefault("MUJOCO_GL", "egl")
        self.proc = subprocess.Popen([sys.executable, *args], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=self._log, text=True, bufsize=1, env=env, cwd=root)
        self._lines: queue.Queue = queue.Queue()
        self.events: dict[str, dict] = {}
        #: ``fault`` events not yet taken by the supervisor
        self.notices: deque = deque(maxlen=64)
        self._replies: dict[int, dict] = {}
        self._replied = threading.Condition()
        self._next_id = 0
        self._eof = False
        threading.Thread(target=self._read, daemon=True, name=f"{name}-stdout").start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            try:
                msg = json.loads(line)
            except ValueError:
                continue
            if not isinstance(msg, dict) or "event" not in msg:
                continue
            if msg["event"] == "reply":
                with self._replied:
                    self._replies[msg.get("id")] = msg
                    self._replied.notify_all()
                continue
            if msg["event"] == "fault":
                self.notices.append(msg)
            self.events[msg["event"]] = msg
            self._lines.put(msg)
        with self._replied:
            self._eof = True
            self._replied.notify_all()
        self._lines.put(None)

    def stderr_tail(self, n: int = 25) -> str:
        try:
            return "\n".join(Path(self.log_path).read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return ""

    def wait_event(self, event: str, timeout_s: float, cancel: threading.Event | None = None) -> dict:
        """The ``event`` line, or SupervisorError naming this process (an ``error`` line, its exit, timeout,
        ``cancel`` set)."""
        if event in self.events:
            return self.events[event]
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise SupervisorError(f"{self.name} process: no {event!r} within {timeout_s:g} s\n{self.stderr_tail()}")
            if cancel is not None and cancel.is_set():
                raise SupervisorError(f"{self.name} process: stopped while waiting for {event!r}")
            try:
                msg = self._lines.get(timeout=min(left, 0.2))
            except queue.Empty:
                continue
            if msg is None:
                self.proc.wait(timeout=5.0)
                raise SupervisorError(f"{self.name} process exited (status {self.proc.returncode}) before {event!r}"
                                      f"\n{self.stderr_tail()}")
            if msg["event"] == "error":
                if msg.get("kind") == "config":
                    raise ChildConfigError(f"{self.name} process: configuration error: {msg.get('reason')}")
                raise SupervisorError(f"{self.name} process: error: {msg.get('reason')}")
            if msg["event"] == event:
                return msg

    def send(self, **cmd) -> None:
        try:
            self.proc.stdin.write(json.dumps(cmd) + "\n")
            self.proc.stdin.flush()
        except (OSError, ValueError):
            pass

    def request(self, cmd: str, timeout_s: float = 10.0, **fields) -> tuple[bool, str]:
        """Send a request and wait for its reply: ``(ok, result or reason)``; not answered is a refusal."""
        with self._replied:
            self._next_id += 1
            rid = self._next_id
        self.send(cmd=cmd, id=rid, **fields)
        deadline = time.monotonic() + timeout_s
        with self._replied:
            while rid not in self._replies:
                left = deadline - time.monotonic()
                if self._eof:
                    return False, f"the {self.name} process has ended"
                if left <= 0:
                    return False, f"the {self.name} process did not answer {cmd!r} within {timeout_s:g} s"
                self._replied.wait(min(left, 0.2))
            r = self._replies.pop(rid)
        ok = bool(r.get("ok"))
        return ok, str(r.get("result" if ok else "reason", ""))

    @property
    def alive(self) -> bool:
        return self.proc.poll() is None

    def wait_output(self, timeout_s: float) -> bool:
        """Until every line the process wrote has been read (its stdout closed); whether it was."""
        deadline = time.monotonic() + timeout_s
        with self._replied:
            while not self._eof:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._replied.wait(left)
        return True

    @property
    def ended(self) -> bool:
        """Exited, or reported its final or an error."""
        return not self.alive or "final" in self.events or "error" in self.events

    def end_reason(self) -> str:
        if "error" in self.events:
            return str(self.events["error"].get("reason"))
        if "final" in self.events:
            return str(self.events["final"].get("end_reason"))
        return f"exited with status {self.proc.returncode}"

    def stop(self, timeout_s: float = 15.0) -> dict:
        """Ask for a clean stop and return the ``final`` report ({} if it never came)."""
        if "final" not in self.events and "error" not in self.events and self.alive:
            self.send(cmd="stop")
            try:
                self.wait_event("final", timeout_s)
            except SupervisorError as exc:  # its log has the details
                log.warning("%s did not stop cleanly: %s (see %s)", self.name, str(exc).splitlines()[0], self.log_path)
        self.kill(timeout_s=5.0)
        return self.events.get("final", {})

    def kill(self, timeout_s: float = 5.0) -> None:
        try:
            self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=2.0)
        finally:
            try:
                self._log.close()
            except OSError:
                pass


class Supervisor:
    """Starts and watches the processes of one deployment (see the module docstring)."""

    def __init__(self, config_path: str | Path, duration_s: float | None = None, out_dir: str | Path = "out-run",
                 notifier: Notifier | None = None, simulate: str | Path | None = None, render_camera: bool = False):
        self.config_path = str(Path(config_path).resolve())
        #: a dry run: the robot's deployment against this scenario's simulated cell (every device address replaced)
        self.simulate = str(Path(simulate).resolve()) if simulate is not None else None
        self.render_camera = render_camera  # a dry run's OpenCV camera on the cell's rendered MJPEG stream
        self.dep: Deployment = load_deployment(self.config_path, self.simulate, render_camera)
        self._access = _access_of(self.dep)  # before anything starts: a placeholder password is a config error
        self.service = self.dep.lifecycle.mode == "service"
        self.duration_s = duration_s
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.stop_event = threading.Event()
        self.cancel_event = threading.Event()  # a stop command cancels the configure in progress
        self._cancelled = _Either(self.stop_event, self.cancel_event)
        self.life = Lifecycle()
        self.notifier = notifier if notifier is not None else Notifier()
        self.watchdog = Watchdog(self.notifier)
        # fresh: a status within a quarter of the watchdog timeout, at most 0.5 s (25 of the loop's statuses)
        wd = self.notifier.watchdog_s
        self.freshness = StatusFreshness(min(0.5, wd / 4.0) if wd else 0.5)
        # the pings come from a thread of their own (nothing the others do delays them), on self.healthy()
        self.pinger = WatchdogThread(self.watchdog, self.healthy)
        #: the main thread's latest beat (monotonic), and until when a bounded shutdown may keep it busy
        self._beat = time.monotonic()
        self._busy_until = 0.0
        self._beat_stale_s = wd / 2.0 if wd else 1.0
        self.lock = threading.RLock()  # the processes: the lifecycle thread changes them, the watch loop reads
        self._status_lock = threading.Lock()
        self.last_status = None  # the newest ControlStatus
        self._loop_running = False  # the control loop has published and should go on doing so
        self.bus = None
        self.server = None
        self.endpoint = None
        self._status_q = self._est_queue = None  # open() subscribes (open_bus alone: pbvic run --check)
        self.control = self.estimation = self.hardware = None
        self.estimation_spare: ChildProcess | None = None  # standby, the next estimation process
        self._spare_failures = 0
        #: the device overrides a simulation reports (ports, the camera's URL): the control process gets them with
        #: ``go``, the estimation process (also when restarted) as ``--overrides``
        self.overrides: dict = {}
        self.estimation_restarts = 0
        self._estimation_failures: deque[float] = deque()  # when it crashed (monotonic), within the window
        self._estimation_restart_at: float | None = None  # a restart waits for its backoff
        self.estimation_finals: list[dict] = []
        self.estimates: list = []  # a run's estimates, for its report (a service keeps none)
        self.errors: list[str] = []
        self.runs: list[dict] = []  # the processes' final reports of each configure … stop
        self._runtime_dir: Path | None = None
        self._own_runtime_dir = False
        self._child_env: dict | None = None
        self._child_envs: dict[str, dict] = {}  # per role, with its identity (open_bus)
        #: why the last configure failed, when it was a configuration error (a service's start-up exits 2)
        self.config_error: str | None = None
        #: a service started after a run that did not end cleanly; its arm was then left inactive
        self.restarted = False
        self.held_after_restart = False

    # --- the session --------------------------------------------------------------------------------------
    def open(self) -> None:
        """The Zenoh session, the control status watch and the command queryable."""
        from pbvic.runtime.service.commands import CommandServer
        from pbvic.wire.timebase import serve_clock

        self.open_bus()
        self._status_q = self.bus.queue("control/status", 256)
        self._est_queue = self.bus.queue("estimator/pose", 4096)
        self.server = CommandServer(self.bus, self.execute, self.status, lambda: self.life.state,
                                    cancel_configure=self.cancel_event.set)
        self._clock = serve_clock(self.bus)  # the robot PC's clock, for an estimator on another host

    # --- the watchdog's health -------------------------------------------------------------------------------
    def beat(self) -> None:
        """The main thread is alive (its loop calls this)."""
        self._beat = time.monotonic()

    def ready(self) -> None:
        """``READY=1``, and from now on the watchdog thread pings (none before: the start has its own timeouts)."""
        self.beat()
        self.notifier.ready(self.status_line())
        self.pinger.start()

    def healthy(self) -> bool:
        """Whether a ``WATCHDOG=1`` may go out (asked by the watchdog thread): the main thread beats (or is in
        a shutdown of bounded length) and, while the control loop should run, its status is fresh."""
        now = time.monotonic()
        alive = now - self._beat <= self._beat_stale_s or now < self._busy_until
        return alive and (self.freshness.fresh(now) if self._loop_running else True)

    def _stopping(self, reason: str) -> dict:
        """``_stop_processes`` on the main thread, the pings going on meanwhile for as long as the stop can
        take at most (each process's own timeouts)."""
        log.info("stopping the processes: %s", reason)
        self._busy_until = time.monotonic() + self._stop_budget_s()
        try:
            return self._stop_processes()
        finally:
            self._busy_until = 0.0
            self.beat()

    def open_bus(self) -> None:
        """The deployment's Zenoh session (router) on its ``[zenoh]`` endpoints, with the access control and
        the stack's own identity; ``endpoint`` is where this host's children connect. A listener that cannot
        be opened (a port in use) is a BusError naming ``zenoh.listen`` and the endpoint."""
        from pbvic.wire.bus import BusError, ZenohBus
        from pbvic.wire.zenoh_config import PASSWORD_FILE_ENV, USER_ENV, free_tcp_port, is_loopback

        z = self.dep.zenoh
        listen = []
        for e in z.listen:  # port 0: a free one now, so the children can be told which
            if e.startswith("tcp/") and e.endswith(":0"):
                e = f"{e[:-2]}:{free_tcp_port()}"
            listen.append(e)
        kw: dict = {}
        env = dict(os.environ)
        users, acl, password = self._access
        self._child_envs = {}
        if users is not None:  # each child its own identity (the ACL scopes it to what it publishes)
            dictionary, password_files = self._write_identities(users)
            kw["dictionary_file"] = str(dictionary)
            for role, user in STACK_IDENTITIES.items():
                self._child_envs[role] = {**env, USER_ENV: user, PASSWORD_FILE_ENV: str(password_files[role])}
        # the largest message it takes: one batch, or the camera frames it routes to the estimator
        kw["extra"] = message_size_limit(image_pixels(self.dep))
        if acl is not None:
            kw["extra"]["access_control"] = stack_acl(acl, self.dep.robot)
        kw["extra"].update(z.tls_extra())  # the TLS keys (checked in _access_of)
        for warning in z.warnings():  # insecure = true, plain-text endpoints off this host: at every start
            log.warning("%s", warning)
            print(f"pbvic run: WARNING {warning}", file=sys.stderr, flush=True)
        if password is not None:
            kw["user"], kw["password"] = z.user, password
        self._child_env = env
        # the children connect over loopback (the ACL's stack identity is for this host's lo only): to a
        # loopback or wildcard listener, else to one added for them
        local = [_local(e) for e in listen if is_loopback(_local(e)) and not e.startswith("tls/")]
        if listen and not local:
            local = [f"tcp/127.0.0.1:{free_tcp_port()}"]
            listen.append(local[0])
        try:
            self.bus = ZenohBus(self.dep.robot, listen=listen, connect=z.connect, mode="router",
                                allow_remote=z.allow_remote, **kw)
        except BusError as exc:
            key = "zenoh.listen" if "cannot listen" in str(exc) else "zenoh.connect" if z.connect else "zenoh"
            raise BusError(f"{key}: {exc}") from None
        self.endpoint = local[0] if local else z.connect[0]

    def _env_for(self, role: str) -> dict:
        """The environment of the child ``role`` (of STACK_IDENTITIES): its identity, where there are users."""
        return self._child_envs.get(role, self._child_env)

    def _write_identities(self, users: dict) -> tuple[Path, dict]:
        """The private dictionary (the users, and each of the stack's identities with a new password) and the
        password file of each role."""
        run_dir = os.environ.get("RUNTIME_DIRECTORY", "").split(":")[0]
        if run_dir and Path(run_dir).is_dir():
            self._runtime_dir = Path(run_dir)
        else:
            self._runtime_dir, self._own_runtime_dir = Path(tempfile.mkdtemp(prefix="pbvic-run-")), True
        passwords = {role: secrets.token_urlsafe(24) for role in STACK_IDENTITIES}
        dictionary = self._runtime_dir / "zenoh-users"
        files = {role: self._runtime_dir / f"{user}.password" for role, user in STACK_IDENTITIES.items()}
        stack = {user: passwords[role] for role, user in STACK_IDENTITIES.items()}
        try:  # new files only (O_EXCL | O_NOFOLLOW) in a directory checked to be the service's own
            write_private(dictionary, "".join(f"{u}:{p}\n" for u, p in {**users, **stack}.items()))
            for role, path in files.items():
                write_private(path, passwords[role] + "\n")
        except (ValueError, OSError) as exc:
            raise ConfigError(f"the runtime directory (RUNTIME_DIRECTORY): {exc}") from None
        return dictionary, files

    def _remove_identity(self) -> None:
        if self._runtime_dir is None:
            return
        if self._own_runtime_dir:
            shutil.rmtree(self._runtime_dir, ignore_errors=True)
        else:
            for name in ("zenoh-users", *(f"{user}.password" for user in STACK_IDENTITIES.values())):
                try:
                    (self._runtime_dir / name).unlink()
                except OSError:
                    pass
        self._runtime_dir = None

    # --- the processes ------------------------------------------------------------------------------------
    def _child_args(self, module: str, *extra: str) -> list[str]:
        sim = ["--simulate", self.simulate] if self.simulate is not None else []
        sim += ["--render-camera"] if self.render_camera else []
        return ["-m", module, "--config", self.config_path, *sim, "--connect", self.endpoint, *extra]

    def _start_estimation(self, standby: bool = False) -> ChildProcess:
        # a simulation's camera node connects to this process's router: the estimator needs no other endpoint
        extra = ["--overrides", json.dumps(self.overrides)] if self.overrides.get("camera") else []
        args = self._child_args("pbvic.runtime.processes.estimation_process", *extra, *(["--standby"] if standby else []))
        child = ChildProcess("estimation", args, self.out / "estimation.log", env=self._env_for("estimation"))
        if not standby:
            self.estimation = child
        return child

    def _restart_estimation(self) -> None:
        """The spare becomes the estimation process (its ``go``; one still warming up starts when it is done,
        never later than a cold start would), else a new one starts."""
        spare, self.estimation_spare = self.estimation_spare, None
        if spare is not None and spare.alive:
            spare.send(cmd="go")
            self.estimation = spare
            log.warning("estimation process: the spare took over%s",
                        "" if "standby" in spare.events else " (still warming up)")
            return
        if spare is not None:
            spare.kill(timeout_s=1.0)
        self._start_estimation()

    def _keep_spare(self) -> None:
        """A new spare once the one that took over is ready (the first starts with the first estimation
        process); a spare that ended by itself three times is not replaced (logged)."""
        lc = self.dep.lifecycle
        est, spare = self.estimation, self.estimation_spare
        if not lc.estimation_spare or self._spare_failures >= 3 or est is None or "ready" not in est.events:
            return
        if spare is not None and not spare.alive:
            self._spare_failures += 1
            log.warning("estimation spare ended in standby (status %s)%s", spare.proc.returncode,
                        "; no more spares" if self._spare_failures >= 3 else "")
            spare.kill()
            self.estimation_spare = spare = None
        if spare is None and self._spare_failures < 3:
            self.estimation_spare = self._start_estimation(standby=True)
            self._write_pids()

    def start(self) -> None:
        """Start the processes: the control loop running (in a service holding, the task waiting); returns
        once its first status has arrived. SupervisorError naming the process that failed."""
        try:
            self._start_processes()
        except SupervisorError:
            self._stop_processes()
            raise

    def _start_processes(self) -> None:
        if self.bus is None:
            self.open()
        print(f"pbvic run: robot {self.dep.robot!r} on Zenoh {self.endpoint} (watch it: pbvic monitor --connect "
              f"{self.endpoint} --robot {self.dep.robot}); logs and summary in {self.out}/", file=sys.stderr, flush=True)
        dur = [] if self.duration_s is None or self.service else ["--duration", str(self.duration_s)]
        extra = [*dur, "--out", str(self.out)] + (["--service"] if self.service else [])
        self.control = ChildProcess("control", self._child_args("pbvic.runtime.processes.control_process", *extra),
                                    self.out / "control.log", env=self._env_for("control"))
        bound = self.control.wait_event("bound", 60.0, self._cancelled)
        overrides = self.overrides = {}
        if self.dep.simulation is not None:
            overrides = self.overrides = self._start_simulation(bound)
        if self._cancelled.is_set():
            raise SupervisorError("stopped while starting the processes")
        if self.dep.processes.estimation == "local":  # else it runs on another host and joins the router
            self._start_estimation()
            if self.dep.lifecycle.estimation_spare:  # warmed up beside the first, before the arm moves: on 2
                # busy cores a spare started later was still importing when a crash in contact needed it
                self.estimation_spare = self._start_estimation(standby=True)
        t_go = time.monotonic_ns()
        self.control.send(cmd="go", overrides=overrides)
        if self.hardware is not None and self.dep.devices.arm.kind == "rsi":
            # RSI has no handshake: the simulated KRL program reaches RSI_ON once the driver is about to answer
            self.control.wait_event("arm_activating", 60.0, self._cancelled)
            self.hardware.rsi_start()
        self.control.wait_event("ready", 60.0, self._cancelled)
        if self.estimation is not None:
            self.estimation.wait_event("ready", 120.0, self._cancelled)
        self._wait_first_status(t_go)
        self._loop_running = True
        self._write_pids()

    def _write_pids(self) -> None:
        """``<out>/processes.json``: the processes of the run (for an operator, a service manager, tests)."""
        pids = {"supervisor": os.getpid(), "control": self.control.proc.pid}
        if self.estimation is not None:
            pids["estimation"] = self.estimation.proc.pid
        if self.estimation_spare is not None:
            pids["estimation_spare"] = self.estimation_spare.proc.pid
        if self.hardware is not None:
            pids["hardware"] = self.hardware.proc.pid
        tmp = self.out / "processes.json.tmp"
        tmp.write_text(json.dumps(pids))
        tmp.replace(self.out / "processes.json")  # atomic: a reader never sees half a file

    def _wait_first_status(self, after_ns: int) -> None:
        """Until a status of this loop (stamped after ``after_ns``) arrived, whichever thread took it."""
        deadline = time.monotonic() + _FIRST_STATUS_S
        while True:
            self._take_statuses()
            st = self.last_status
            if st is not None and st.t_ns >= after_ns:
                return
            if self.control.ended:
                raise SupervisorError(f"control process ended before its loop ran: {self.control.end_reason()}"
                                      f"\n{self.control.stderr_tail()}")
            if self._cancelled.is_set():
                raise SupervisorError("control process: stopped while waiting for its loop")
            if time.monotonic() > deadline:
                raise SupervisorError(f"control process: no control/status from its loop within {_FIRST_STATUS_S:g} s")
            time.sleep(0.02)

    def start_cell(self, arm_port: int) -> dict:
        """A simulation deployment's simulated cell (sim_backend/hardware.py), its controller calling the arm
        driver bound on ``arm_port``: the device overrides it reports (per role, e.g. the F/T's ports).
        ``pbvic run --check`` reaches the devices through it (its arm driver listens already: a simulated RSI
        controller starts its stream at once); ``stop()`` ends it."""
        overrides = self._start_simulation({"arm_port": arm_port})
        if self.dep.devices.arm.kind == "rsi":
            self.hardware.rsi_start()
        return overrides

    def _start_simulation(self, bound: dict) -> dict:
        from sim_backend.hardware import start_hardware_process

        from sim_backend.hardware import ARM_KINDS, FT_KINDS

        sim = self.dep.simulation
        arm, ft = self.dep.devices.arm, self.dep.devices.ft
        if bound.get("arm_port") is None or arm.kind not in ARM_KINDS:
            raise SupervisorError(f"simulation: the simulated cell serves a C4G Open or KUKA RSI arm: set "
                                  f"devices.arm.kind to one of {', '.join(ARM_KINDS)}")
        if ft.kind not in FT_KINDS:
            raise SupervisorError(f"simulation: the simulated cell serves an ATI Net F/T or Net CANbus F/T: set "
                                  f"devices.ft.kind to one of {', '.join(FT_KINDS)}")
        # a service's world runs for the longest the hardware process allows
        seconds = 600.0 if self.service else min(600.0, (self.duration_s or 120.0) + 60.0)
        features = getattr(self.dep.devices.camera, "payload", "image") == "features"
        camera_kind = self.dep.devices.camera.kind
        if camera_kind not in ("zenoh", "opencv"):
            raise SupervisorError("simulation: the simulated cell's camera is a Zenoh node or an IP camera (MJPEG over "
                                  "HTTP): set devices.camera.kind = 'zenoh' or 'opencv'")
        extra = ["--truth", "--zenoh-connect", self.endpoint] + (["--camera-features"] if features else [])
        if camera_kind == "opencv":  # an IP camera: the estimator's VideoCapture opens the cell's stream
            extra.append("--camera-mjpeg")
        if arm.kind == "rsi":  # the controller's RSI object as the robot's config describes it
            extra += ["--rsi-wait-on", "--rsi-period-s", str(arm.period_s), "--rsi-sen-type", arm.sen_type,
                      "--rsi-corr-deg", str(arm.corr_lower_deg), str(arm.corr_upper_deg)]
        try:
            self.hardware = start_hardware_process(int(bound["arm_port"]), scenario=sim.scenario, seconds=seconds,
                                                   render=not features, robot=self.dep.robot,
                                                   rt_priority=sim.rt_priority, extra_args=tuple(extra),
                                                   env=child_environment(self._env_for("camera") or dict(os.environ)),
                                                   arm=arm.kind, ft=ft.kind)
        except (TimeoutError, RuntimeError) as exc:
            raise SupervisorError(f"simulation hardware process: {exc}") from None
        info = self.hardware.info
        overrides = {"ft": ft_overrides(ft.kind, info)}
        if camera_kind == "opencv":  # never the configured source (a device of the robot PC)
            if not info.get("camera_url"):
                raise SupervisorError("simulation: the cell serves no camera stream (the scenario's [camera] "
                                      "render = false?): an OpenCV camera needs rendered frames")
            overrides["camera"] = {"source": info["camera_url"]}
        return overrides

    def _control_stop_s(self) -> float:
        # a run's control process writes its recording (run.mcap) before its final report: ~0.3 ms per step on
        # an idle 2-core machine, several times that under load; a service keeps none
        return 30.0 if self.service else 30.0 + 2e-3 * _RECORDED_STEPS_PER_S * (self.duration_s or 120.0)

    def _stop_budget_s(self) -> float:
        """The longest :meth:`_stop_processes` takes: each process's stop, kill and terminate timeouts."""
        return self._control_stop_s() + 9.0 + 15.0 + 9.0 + 30.0 + 9.0 + 5.0

    def _stop_processes(self) -> dict:
        """Stop whatever runs (control first: the arm held, open mode left); the processes' final reports."""
        self._loop_running = False
        self.life.end_active()
        stop_s = self._control_stop_s()
        self._estimation_restart_at = None
        self._estimation_failures.clear()
        finals = {"control": self.control.stop(stop_s) if self.control else {}, "estimation": {}}
        if self.estimation is not None:
            finals["estimation"] = self.estimation.stop(15.0)
            self.estimation_finals.append(finals["estimation"])
        if self.estimation_spare is not None:
            self.estimation_spare.stop(5.0)
            self.estimation_spare = None
        if self.hardware is not None:
            try:
                finals["hardware"] = self.hardware.stop(30.0)
            except (TimeoutError, RuntimeError) as exc:
                finals["hardware"] = {"error": str(exc)}
                self.hardware.kill()
        self._take_estimates()
        self.control = self.estimation = self.hardware = None
        return finals

    # --- what arrives on the bus ----------------------------------------------------------------------------
    def _take_statuses(self):
        """Drain ``control/status``: the newest is kept and feeds the freshness; returns it (None if none)."""
        from pbvic.wire.messages import ControlStatus

        newest = None
        with self._status_lock:
            for _key, payload in self._status_q.drain():
                d = ControlStatus.decode(payload)
                if d.ok:
                    newest = d.value
            if newest is not None:
                self.last_status = newest
                self.freshness.feed()
        return newest

    def _take_estimates(self) -> None:
        from pbvic.wire.messages import Estimate

        if self._est_queue is None:
            return
        for _key, payload in self._est_queue.drain():
            if self.service:
                continue  # a service runs for days: its report does not need them
            d = Estimate.decode(payload)
            if d.ok:
                self.estimates.append(d.value)

    # --- the lifecycle commands (the lifecycle thread, one at a time) -----------------------------------------
    def execute(self, command: str, args: dict) -> tuple[bool, str]:
        """Run a lifecycle command: ``(accepted, result or reason)``; a refusal changes nothing."""
        with self.lock:
            if self.stop_event.is_set():
                return False, "pbvic run is shutting down"
            refusal = self.life.check(command)
            if refusal:
                return False, refusal
            return getattr(self, f"_cmd_{command}")(args)

    def _cmd_status(self, args) -> tuple[bool, str]:
        return True, json.dumps(self.status())

    def _cmd_configure(self, args) -> tuple[bool, str]:
        self.config_error = None
        self.cancel_event.clear()  # a stop from now on cancels this configure
        try:
            dep = load_deployment(self.config_path, self.simulate)  # the file as it is now
        except ConfigError as exc:
            self.config_error = str(exc)
            return False, f"the deployment config does not validate: {exc}"
        if (dep.robot, dep.zenoh, dep.lifecycle.mode) != (self.dep.robot, self.dep.zenoh, self.dep.lifecycle.mode):
            return False, "robot, [zenoh] or [lifecycle] mode changed in the config: they apply at start (restart pbvic run)"
        self.dep = dep
        try:
            self._start_processes()
        except SupervisorError as exc:  # what started is stopped again: still unconfigured
            if isinstance(exc, ChildConfigError):
                self.config_error = str(exc)
            self._stop_processes()
            if self.cancel_event.is_set() and not self.stop_event.is_set():
                return False, "configure cancelled by a stop command: what it had started was stopped"
            reason = f"configure failed: {str(exc).splitlines()[0]}"
            self.life.failed(reason)
            self.errors.append(str(exc))
            return False, reason
        self.life.to("inactive" if self.service else "active")
        return True, "configured: the devices are active, the control loop holds the arm"

    def _control_request(self, cmd: str, **fields) -> tuple[bool, str]:
        if self.control is None or self.control.ended:
            return False, "the control process is not running"
        return self.control.request(cmd, 10.0, **fields)

    def _cmd_activate(self, args) -> tuple[bool, str]:
        ok, text = self._control_request("hold", on=False)
        if ok:
            self.life.to("active")
        return ok, text

    def _cmd_deactivate(self, args) -> tuple[bool, str]:
        ok, text = self._control_request("hold", on=True)
        if ok:
            self.life.to("inactive")
        return ok, text

    def _cmd_tare(self, args) -> tuple[bool, str]:
        return self._control_request("tare")

    def _cmd_start_task(self, args) -> tuple[bool, str]:
        return self._control_request("start_task")

    def _cmd_stop(self, args) -> tuple[bool, str]:
        was = self.life.state
        self.runs.append(self._stop_processes())
        self.life.to("unconfigured")
        return True, "stopped: the arm was left holding and the processes ended" + (
            f" (the error was: {self.life.last_error})" if was == "error" else "")

    def _cmd_recover(self, args) -> tuple[bool, str]:
        if self.control is not None and not self.control.ended:
            ok, text = self._control_request("recover")
            if ok:
                self.life.to("inactive")
            return ok, text
        if self.estimation is not None or self.hardware is not None:
            self.runs.append(self._stop_processes())
        self.life.to("unconfigured")
        return True, f"recovered from: {self.life.last_error}; configure to start again"

    # --- the watch loop ---------------------------------------------------------------------------------------
    def watch(self) -> None:
        """Until a stop is asked for (or, for a run, the control process ends): keep the estimator running,
        see the control process end or fault, feed the watchdog and the status."""
        deadline = time.monotonic() + self.duration_s if self.service and self.duration_s else None
        while not self.stop_event.is_set():
            self.beat()
            self._take_statuses()
            self._take_estimates()
            if self.lock.acquire(blocking=False):  # not while a command changes the processes
                try:
                    ended = self._supervise()
                finally:
                    self.lock.release()
                if ended:
                    break
            self._notify()
            if deadline is not None and time.monotonic() >= deadline:
                break
            time.sleep(0.05)

    def _supervise(self) -> bool:
        """One look at the processes; True when a run is over."""
        c = self.control
        if c is None:
            return not self.service
        while c.notices:
            self.life.to("error", f"controller fault: {c.notices.popleft().get('reason')}")
        if c.ended:
            if not self.service:
                return True
            reason = f"control process ended: {c.end_reason()}"
            log.warning("%s", reason)
            self._loop_running = False  # no loop to watch: the pings follow this thread (and the bounded stop)
            self.life.to("error", reason)
            self._notify()  # the reason reaches systemd's STATUS before the others are stopped
            self.runs.append(self._stopping(reason))
            return False
        if self.estimation is not None and not self.estimation.alive:
            if self.estimation.proc.returncode == 2:  # its error event (the reason) may still be on the way
                self.estimation.wait_output(2.0)
            err = self.estimation.events.get("error", {})
            if err.get("kind") == "config" or self.estimation.proc.returncode == 2:
                # the file changed since the start: restarting cannot fix it (status 2: a configuration error)
                reason = f"estimation process: configuration error: {err.get('reason', 'exit status 2')}"
                self.config_error = reason
                return self._estimation_gives_up(reason)
            return self._estimation_crashed()
        if self._estimation_restart_at is not None and time.monotonic() >= self._estimation_restart_at:
            self._estimation_restart_at = None
            self.estimation_restarts += 1
            log.warning("estimation process: restart %d", self.estimation_restarts)
            self._restart_estimation()
            self._write_pids()
        self._keep_spare()
        return False

    def _estimation_crashed(self) -> bool:
        """The estimation process ended: restart it after a backoff that doubles with each crash in the
        window, or, the ``estimation_failures``-th crash within ``estimation_window_s``, give up."""
        lc = self.dep.lifecycle
        now = time.monotonic()
        status = self.estimation.proc.returncode
        self.estimation_finals.append(self.estimation.events.get("final", {}))
        self.estimation.kill()
        self.estimation = None
        failures = self._estimation_failures
        failures.append(now)
        while failures and now - failures[0] > lc.estimation_window_s:
            failures.popleft()
        if len(failures) >= lc.estimation_failures:
            return self._estimation_gives_up(
                f"estimation process failed {len(failures)} times within {lc.estimation_window_s:g} s "
                f"([lifecycle] estimation_failures, estimation_window_s); last exit status {status}")
        delay = min(lc.estimation_backoff_s * 2 ** (len(failures) - 1), 30.0)
        self._estimation_restart_at = now + delay
        log.warning("estimation process ended (status %s): restarting in %.1f s", status, delay)
        return False

    def _estimation_gives_up(self, reason: str) -> bool:
        """The estimation cannot go on: a run ends with ``reason``, a service goes to ``error``."""
        log.error("%s", reason)
        self.errors.append(reason)
        if not self.service:
            return True
        self.life.to("error", reason)
        self._notify()
        self.runs.append(self._stopping(reason))
        return False

    def _notify(self) -> None:
        """systemd's STATUS (the pings are the watchdog thread's)."""
        healthy = self.freshness.fresh() if self._loop_running else True
        self.notifier.status(self.status_line(healthy))

    def status_line(self, healthy: bool = True) -> str:
        """One line for systemd's STATUS: the state and what the control loop does."""
        snap = self.life.snapshot()
        busy = self.server.running if self.server is not None else None
        text = snap["state"] + (f" ({busy} in progress)" if busy else "")
        st = self.last_status
        if snap["state"] == "error":
            text += f": {snap['reason']}"
        elif st is not None and self._loop_running:
            text += f": {st.phase}" + (", in contact" if st.in_contact else "") + (
                f", held ({st.hold_reason})" if st.hold_reason else "")
        if self._loop_running and not healthy:
            age = self.freshness.age()
            text += f"; control loop stalled (no status for {age:.1f} s)" if age is not None else ""
        return text

    def status(self) -> dict:
        """What ``cmd/status`` answers."""
        st = self.last_status
        age = self.freshness.age()
        control = None
        if st is not None and self._loop_running:
            control = {"phase": st.phase, "task": st.task, "in_contact": st.in_contact, "hold_reason": st.hold_reason,
                       "fault": st.fault, "status_age_s": round(age, 3) if age is not None else None,
                       "force_N": [round(float(x), 3) for x in st.h_e]}
        procs = {name: (p is not None and p.proc.poll() is None) for name, p in
                 (("control", self.control), ("estimation", self.estimation),
                  ("estimation_spare", self.estimation_spare), ("hardware", self.hardware))}
        return {"robot": self.dep.robot, "mode": self.dep.lifecycle.mode, **self.life.snapshot(),
                "busy": self.server.running if self.server is not None else None,
                "control": control, "processes": procs, "estimation_restarts": self.estimation_restarts,
                "restarted": self.restarted, "held_after_restart": self.held_after_restart,
                "commands": dict(self.server.counts) if self.server is not None else {},
                "watchdog": {"enabled": self.watchdog.enabled, "pings": self.watchdog.pings,
                             "withheld": self.watchdog.withheld, "max_gap_s": round(self.watchdog.max_gap_s, 3)}}

    # --- the end --------------------------------------------------------------------------------------------
    def stop(self) -> dict:
        """Stop the processes (a command in progress is cancelled or waited for) and close the session; the
        final reports."""
        self.stop_event.set()
        # the pings go on meanwhile: a command in progress ends within its timeouts, then the processes stop
        self._busy_until = time.monotonic() + 2.0 * self._stop_budget_s() + 60.0
        try:
            if self.server is not None:  # no new command; one in progress ends (a configure is cancelled)
                self.server.close()
            with self.lock:
                finals = self._stop_processes()
            if self.bus is not None:
                self.bus.close()
        finally:
            self.pinger.stop()
            self._busy_until = 0.0
        self._remove_identity()
        self.notifier.close()
        return finals


def _access_of(dep: Deployment) -> tuple[dict | None, dict | None, str | None]:
    """The users, the ACL and the password this deployment's session presents, read now (the files may have
    changed since the config was checked); ConfigError naming the key."""
    z = dep.zenoh
    key = "zenoh.users_file"
    try:
        users = read_users(z.users_file) if z.users_file is not None else None
        key = "zenoh.acl_file"
        acl = read_acl(z.acl_file) if z.acl_file is not None else None
        key = "zenoh.password_file"
        password = read_password(z.password_file) if z.password_file is not None else None
        key = "zenoh.tls_private_key"
        z.tls_extra()
    except ValueError as exc:
        raise ConfigError(f"{key}: {exc}") from None
    bad = placeholders(users or {})
    if bad:
        raise ConfigError(f"zenoh.users_file: {z.users_file}: {', '.join(repr(u) for u in bad)} still "
                          f"{'has' if len(bad) == 1 else 'have'} the example's placeholder password (CHANGE-ME…): "
                          "set real ones (README, 'Running as a service')")
    return users, acl, password


def _local(endpoint: str) -> str:
    """Where this host's children reach a listener: a wildcard address becomes the loopback one."""
    for wildcard, loopback in (("/0.0.0.0:", "/127.0.0.1:"), ("/[::]:", "/[::1]:")):
        if wildcard in endpoint:
            return endpoint.replace(wildcard, loopback, 1)
    return endpoint


def _signals(sup: Supervisor) -> dict:
    return {s: signal.signal(s, lambda *_: sup.stop_event.set()) for s in (signal.SIGINT, signal.SIGTERM)}


def run_deployment(config_path, duration_s: float | None = None, out_dir="out-run", simulate=None,
                   render_camera: bool = False) -> int:
    """``pbvic run``: start, watch, stop; write the summary (and a run's figure). Returns the exit status.
    ``simulate``: a scenario file: dry-run the deployment against its simulated cell (``render_camera``: an
    OpenCV camera on the cell's rendered MJPEG stream)."""
    sup = Supervisor(config_path, duration_s, out_dir, simulate=simulate, render_camera=render_camera)  # a config error: before anything starts
    previous = _signals(sup)
    try:
        if sup.service:
            return _run_service(sup)
        return _run_task(sup)
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def _run_task(sup: Supervisor) -> int:
    from pbvic.runtime.processes.run_report import write_run_report

    finals = {}
    config_error = False
    try:
        sup.open()
        sup.start()
        sup.life.to("active")
        sup.ready()
        sup.watch()
    except SupervisorError as exc:
        sup.errors.append(str(exc))
        sup.life.to("error", str(exc).splitlines()[0])
        print(f"pbvic run: {exc}", file=sys.stderr)
        config_error = isinstance(exc, ChildConfigError)
    finally:
        sup.notifier.stopping()
        finals = sup.stop()
    if config_error or sup.config_error:  # a child found it: the exit status of one found here (no restart)
        if not config_error:
            print(f"pbvic run: {sup.config_error}", file=sys.stderr)
        return 2
    if sup.runs and not finals.get("control"):  # stopped by a command: its reports
        finals = sup.runs[-1]
    if sup.errors and not finals.get("control"):
        return 1
    end = finals.get("control", {}).get("end_reason", "")
    if end.startswith("arm"):  # the arm stopped the run: say so, it is an error of the run
        sup.errors.append(f"control process: {end}")
        print(f"pbvic run: error: {end}", file=sys.stderr)
    ok = write_run_report(sup, finals)
    return 0 if ok and not sup.errors else 1


#: the marker of a service that runs (in ``$STATE_DIRECTORY``, else ``--out``): found at a start, the last run
#: did not end cleanly (systemd's Restart= after a crash, a watchdog abort, a kill)
RUNNING_MARKER = "pbvic-running"


def _marker_path(sup: Supervisor) -> Path:
    state_dir = os.environ.get("STATE_DIRECTORY", "").split(":")[0]
    return (Path(state_dir) if state_dir and Path(state_dir).is_dir() else sup.out) / RUNNING_MARKER


def is_restart(marker: Path, environ=None) -> bool:
    """Whether this start follows a run that did not end cleanly: its marker is still there, or systemd
    counts restarts (``$NRESTARTS``, set by newer versions)."""
    env = os.environ if environ is None else environ
    try:
        if int(env.get("NRESTARTS", "0")) > 0:
            return True
    except ValueError:
        pass
    return marker.exists()


def start_steps(lc, restarted: bool) -> tuple[str, ...]:
    """The commands that bring a service to its start state (``lc``: its LifecycleConfig); after a crash
    restart, ``start = "active"`` stops at ``inactive`` unless ``[lifecycle] reactivate_after_restart``."""
    steps = {"unconfigured": (), "inactive": ("configure",), "active": ("configure", "activate")}[lc.start_state]
    if restarted and "activate" in steps and not lc.reactivate_after_restart:
        steps = ("configure",)
    return steps


def _run_service(sup: Supervisor) -> int:
    """A service: reach the start state, answer commands until SIGTERM (or ``--duration``); exit 0 unless
    the start-up failed."""
    status = 0
    marker = _marker_path(sup)
    sup.restarted = is_restart(marker)
    try:
        marker.write_text(f"{os.getpid()}\n")
    except OSError as exc:
        log.warning("cannot write %s (a crash restart will not be recognised): %s", marker, exc)
    try:
        sup.open()
        steps = start_steps(sup.dep.lifecycle, sup.restarted)
        if sup.restarted and steps != start_steps(sup.dep.lifecycle, False):
            sup.held_after_restart = True
            print("pbvic run: restarted after a run that did not end cleanly: the arm is not re-activated "
                  "without an operator's activate ([lifecycle] reactivate_after_restart)", file=sys.stderr, flush=True)
        for command in steps:
            fut = sup.server.submit(command)
            sup.notifier.status(sup.status_line())
            while not fut.done():  # this thread beats meanwhile: the watchdog thread pings on it
                sup.beat()
                time.sleep(0.05)
            reply = json.loads(fut.result())
            if not reply["accepted"]:
                raise (ChildConfigError if sup.config_error else SupervisorError)(f"start-up: {reply['reason']}")
        print(f"pbvic run: service {sup.dep.robot!r} {sup.life.state}; commands on pbvic/{sup.dep.robot}/cmd/* "
              f"(pbvic ctl status --connect {sup.endpoint} --robot {sup.dep.robot})", file=sys.stderr, flush=True)
        sup.ready()
        sup.watch()
    except SupervisorError as exc:
        sup.errors.append(str(exc))
        print(f"pbvic run: {exc}", file=sys.stderr)
        status = 2 if isinstance(exc, ChildConfigError) else 1
    finally:
        sup.notifier.stopping(f"stopping ({sup.life.state})")
        finals = sup.stop()
        if finals.get("control") or finals.get("estimation"):
            sup.runs.append(finals)
        _write_service_summary(sup)
        try:  # a clean end: the next start is not a crash restart
            marker.unlink()
        except OSError:
            pass
    return status


def _write_service_summary(sup: Supervisor) -> None:
    from pbvic.runtime.processes.run_report import LONG_FIELDS, json_safe

    summary = {"mode": "service", "config": sup.config_path, "lifecycle": {
        **sup.life.snapshot(), "history": [{"t": t, "state": s, "reason": r} for t, s, r in sup.life.history]},
        "estimation_restarts": sup.estimation_restarts, "errors": sup.errors,
        "restarted": sup.restarted, "held_after_restart": sup.held_after_restart,
        "commands": dict(sup.server.counts) if sup.server is not None else {},
        "watchdog": {"pings": sup.watchdog.pings, "withheld": sup.watchdog.withheld,
                     "max_gap_s": round(sup.watchdog.max_gap_s, 3)},
        "runs": [{k: {kk: vv for kk, vv in v.items() if kk not in LONG_FIELDS} for k, v in r.items()} for r in sup.runs]}
    (sup.out / "summary.json").write_text(json.dumps(json_safe(summary), indent=2))
