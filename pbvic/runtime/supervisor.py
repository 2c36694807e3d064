"""``pbvic run``: the supervisor of a deployment's processes.

It opens the deployment's Zenoh session (the other processes, monitors and recorders connect to it), starts
the control process (which opens the arm's port), for a simulation deployment the MuJoCo world as hardware
on loopback (sim_backend/hardware.py: C4G Open controller, Net F/T, Zenoh camera), hands the control process
the ports the simulation reports, starts the estimation process, and then watches them:

* a crashed estimation process is restarted (the control process holds on the stale estimate meanwhile);
* SIGINT / SIGTERM stop everything cleanly: the control loop ends with the arm holding its last command and
  the C4G driver leaving open mode, then the estimator, then the simulation;
* the run ends when the control process ends (the task done, ``--duration`` elapsed, an arm fault).

It writes ``summary.json`` (``pbvic sim``'s contract per experiment plus ``timing``) and the force/moment figure
into ``--out``, and returns non-zero if a task failed. Each child's stderr goes to ``<out>/<name>.log``.
"""

from __future__ import annotations

import json
import logging
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from pbvic.config.deployment import Deployment, load_deployment

__all__ = ["ChildProcess", "SupervisorError", "Supervisor", "run_deployment"]

log = logging.getLogger("pbvic.run")


class SupervisorError(RuntimeError):
    """A process of the run could not be started or answered wrongly; the message names it."""


class ChildProcess:
    """A child speaking the JSON-lines protocol (pbvic.runtime.process_io) on stdout/stdin; its stderr goes
    to ``log_path``."""

    def __init__(self, name: str, args: list[str], log_path: Path, env: dict | None = None):
        self.name = name
        self.log_path = log_path
        self._log = open(log_path, "a", buffering=1)
        root = str(Path(__file__).resolve().parents[2])
        env = dict(os.environ if env is None else env)
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        env["PYTHONUNBUFFERED"] = "1"
        env.setdefault("MUJOCO_GL", "egl")
        self.proc = subprocess.Popen([sys.executable, *args], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=self._log, text=True, bufsize=1, env=env, cwd=root)
        self._lines: queue.Queue = queue.Queue()
        self.events: dict[str, dict] = {}
        threading.Thread(target=self._read, daemon=True, name=f"{name}-stdout").start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            try:
                msg = json.loads(line)
            except ValueError:
                continue
            if isinstance(msg, dict) and "event" in msg:
                self.events[msg["event"]] = msg
                self._lines.put(msg)
        self._lines.put(None)

    def stderr_tail(self, n: int = 25) -> str:
        try:
            return "\n".join(Path(self.log_path).read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return ""

    def wait_event(self, event: str, timeout_s: float) -> dict:
        """The ``event`` line, or SupervisorError naming this process (an ``error`` line, its exit, timeout)."""
        if event in self.events:
            return self.events[event]
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise SupervisorError(f"{self.name} process: no {event!r} within {timeout_s:g} s\n{self.stderr_tail()}")
            try:
                msg = self._lines.get(timeout=left)
            except queue.Empty:
                continue
            if msg is None:
                self.proc.wait(timeout=5.0)
                raise SupervisorError(f"{self.name} process exited (status {self.proc.returncode}) before {event!r}"
                                      f"\n{self.stderr_tail()}")
            if msg["event"] == "error":
                kind = "configuration error" if msg.get("kind") == "config" else "error"
                raise SupervisorError(f"{self.name} process: {kind}: {msg.get('reason')}")
            if msg["event"] == event:
                return msg

    def send(self, **cmd) -> None:
        try:
            self.proc.stdin.write(json.dumps(cmd) + "\n")
            self.proc.stdin.flush()
        except (OSError, ValueError):
            pass

    @property
    def alive(self) -> bool:
        return self.proc.poll() is None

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
    """Starts and watches the processes of one deployment run (see the module docstring)."""

    def __init__(self, config_path: str | Path, duration_s: float | None = None, out_dir: str | Path = "out-run"):
        self.config_path = str(Path(config_path).resolve())
        self.dep: Deployment = load_deployment(self.config_path)
        self.duration_s = duration_s
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.stop_event = threading.Event()
        self.bus = None
        self.endpoint = None
        self.control = self.estimation = self.hardware = None
        self.estimation_restarts = 0
        self.estimation_finals: list[dict] = []
        self.estimates: list = []
        self.errors: list[str] = []

    # --- start-up -------------------------------------------------------------------------------------------
    def _open_bus(self) -> None:
        from pbvic.runtime.bus import ZenohBus
        from pbvic.runtime.zenoh_config import free_tcp_port

        z = self.dep.zenoh
        listen = []
        for e in z.listen:  # port 0: a free one now, so the children can be told which
            if e.startswith("tcp/") and e.endswith(":0"):
                e = f"{e[:-2]}:{free_tcp_port()}"
            listen.append(e)
        self.bus = ZenohBus(self.dep.robot, listen=listen, connect=z.connect, mode="router",
                            allow_remote=z.allow_remote)
        self.endpoint = listen[0] if listen else z.connect[0]
        self._est_queue = self.bus.queue("estimator/pose", 4096)

    def _child_args(self, module: str, *extra: str) -> list[str]:
        return ["-m", module, "--config", self.config_path, "--connect", self.endpoint, *extra]

    def _start_estimation(self) -> None:
        # a simulation's camera node connects to this process's router: the estimator needs no other endpoint
        self.estimation = ChildProcess("estimation", self._child_args("pbvic.runtime.estimation_process"),
                                       self.out / "estimation.log")

    def start(self) -> None:
        self._open_bus()
        print(f"pbvic run: robot {self.dep.robot!r} on Zenoh {self.endpoint} (watch it: pbvic monitor --connect "
              f"{self.endpoint} --robot {self.dep.robot}); logs and summary in {self.out}/", file=sys.stderr, flush=True)
        dur = [] if self.duration_s is None else ["--duration", str(self.duration_s)]
        self.control = ChildProcess("control", self._child_args("pbvic.runtime.control_process", *dur, "--out",
                                                                str(self.out)), self.out / "control.log")
        bound = self.control.wait_event("bound", 60.0)
        overrides = {}
        if self.dep.simulation is not None:
            overrides = self._start_simulation(bound)
        self._start_estimation()
        self.control.send(cmd="go", overrides=overrides)
        self.control.wait_event("ready", 60.0)
        self.estimation.wait_event("ready", 120.0)
        self._write_pids()

    def _write_pids(self) -> None:
        """``<out>/processes.json``: the processes of the run (for an operator, a service manager, tests)."""
        pids = {"supervisor": os.getpid(), "control": self.control.proc.pid, "estimation": self.estimation.proc.pid}
        if self.hardware is not None:
            pids["hardware"] = self.hardware.proc.pid
        (self.out / "processes.json").write_text(json.dumps(pids))

    def _start_simulation(self, bound: dict) -> dict:
        from sim_backend.hardware import start_hardware_process

        sim = self.dep.simulation
        if bound.get("arm_port") is None or self.dep.devices.arm.kind != "c4g":
            raise SupervisorError("simulation: the simulated cell serves a C4G Open arm: set devices.arm.kind = 'c4g'")
        if self.dep.devices.ft.kind != "netft":
            raise SupervisorError("simulation: the simulated cell serves an ATI Net F/T: set devices.ft.kind = 'netft'")
        seconds = min(600.0, (self.duration_s or 120.0) + 60.0)
        features = getattr(self.dep.devices.camera, "payload", "image") == "features"
        if self.dep.devices.camera.kind != "zenoh":
            raise SupervisorError("simulation: the simulated cell's camera is a Zenoh node: set devices.camera.kind = 'zenoh'")
        extra = ["--truth", "--zenoh-connect", self.endpoint] + (["--camera-features"] if features else [])
        try:
            self.hardware = start_hardware_process(int(bound["arm_port"]), scenario=sim.scenario, seconds=seconds,
                                                   render=not features, robot=self.dep.robot,
                                                   rt_priority=sim.rt_priority, extra_args=tuple(extra))
        except (TimeoutError, RuntimeError) as exc:
            raise SupervisorError(f"simulation hardware process: {exc}") from None
        info = self.hardware.info
        return {"ft": {"host": "127.0.0.1", "local_host": "127.0.0.1", "rdt_port": info["netft_rdt_port"],
                       "http_port": info["netft_http_port"]}}

    # --- the run --------------------------------------------------------------------------------------------
    def watch(self) -> None:
        """Until the control process ends or a stop is asked for: keep the estimator running."""
        while not self.stop_event.is_set():
            self._take_estimates()
            if not self.control.alive or "final" in self.control.events:
                break
            if not self.estimation.alive:
                self.estimation_finals.append(self.estimation.events.get("final", {}))
                self.estimation.kill()
                self.estimation_restarts += 1
                log.warning("estimation process ended (status %s): restart %d", self.estimation.proc.returncode,
                            self.estimation_restarts)
                self._start_estimation()
                self._write_pids()
            time.sleep(0.05)

    def _take_estimates(self) -> None:
        from pbvic.runtime.messages import Estimate

        for _key, payload in self._est_queue.drain():
            d = Estimate.decode(payload)
            if d.ok:
                self.estimates.append(d.value)

    def stop(self) -> dict:
        finals = {"control": self.control.stop(30.0) if self.control else {}}
        if self.estimation is not None:
            self.estimation_finals.append(self.estimation.stop(15.0))
        finals["estimation"] = self.estimation_finals[-1] if self.estimation_finals else {}
        if self.hardware is not None:
            try:
                finals["hardware"] = self.hardware.stop(30.0)
            except (TimeoutError, RuntimeError) as exc:
                finals["hardware"] = {"error": str(exc)}
                self.hardware.kill()
        self._take_estimates()
        if self.bus is not None:
            self.bus.close()
        return finals


def run_deployment(config_path, duration_s: float | None = None, out_dir="out-run") -> int:
    """``pbvic run``: start, watch, stop; write the summary and figure. Returns the exit status."""
    from pbvic.runtime.run_report import write_run_report

    sup = Supervisor(config_path, duration_s, out_dir)  # a config error raises before anything starts
    previous = {s: signal.signal(s, lambda *_: sup.stop_event.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    finals = {}
    try:
        sup.start()
        sup.watch()
    except SupervisorError as exc:
        sup.errors.append(str(exc))
        print(f"pbvic run: {exc}", file=sys.stderr)
    finally:
        finals = sup.stop()
        for s, h in previous.items():
            signal.signal(s, h)
    if sup.errors and not finals.get("control"):
        return 1
    end = finals.get("control", {}).get("end_reason", "")
    if end.startswith("arm"):  # the arm stopped the run: say so, it is an error of the run
        sup.errors.append(f"control process: {end}")
        print(f"pbvic run: error: {end}", file=sys.stderr)
    ok = write_run_report(sup, finals)
    return 0 if ok and not sup.errors else 1
