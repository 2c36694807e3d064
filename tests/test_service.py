"""`pbvic run` as systemd runs it, on the simulated cell (sim_backend/hardware.py), with a notify socket of
the test's own: READY once the control loop runs, WATCHDOG only while its status is fresh (it stops while
the control process is SIGSTOPped), STOPPING at the end; and a secured service (the shipped access control)
driven through its lifecycle by the operator while the monitor's commands are denied.

Real time on 2 shared cores: the bounds are systemd's (a gap between pings above WatchdogSec would restart
the service), not the machine's speed."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pytest


from pbvic.cli import main
from pbvic.wire.bus import BusError, ZenohBus
from pbvic.runtime.service.commands import NotAccepted, send_command
from pbvic.wire.messages import ControlStatus
from pbvic.wire.zenoh_config import free_tcp_port

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow

# the shortened paper task (as tests/test_run.py): 3 cm above, a 3 cm press held 2 s
SCENARIO = """name = "service_press"
seed = 11
[task]
start_height_m = 0.03
depth_m = 0.03
cruise_speed_m_per_s = 0.01
acceleration_m_per_s2 = 0.02
hold_s = 2.0
settle_s = 0.3
"""
WATCHDOG_S = 2.0  # WATCHDOG_USEC the test sets: a ping every 1 s, a status fresh for 0.5 s


class NotifySocket:
    """An AF_UNIX datagram socket as systemd's NOTIFY_SOCKET: every datagram's lines with its arrival time."""

    def __init__(self):
        self.dir = tempfile.mkdtemp(prefix="pbvic-notify-")  # short: sun_path holds 108 bytes
        self.path = os.path.join(self.dir, "notify")
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.sock.settimeout(0.2)
        self.messages: list[tuple[float, list[str]]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        while not self._stop.is_set():
            try:
                data = self.sock.recv(65536)
            except socket.timeout:
                continue
            self.messages.append((time.monotonic(), data.decode().split("\n")))

    def times(self, line: str, since: float = 0.0) -> list[float]:
        return [t for t, lines in list(self.messages) if line in lines and t >= since]

    def statuses(self, since: float = 0.0) -> list[str]:
        return [ln[7:] for t, lines in list(self.messages) if t >= since for ln in lines if ln.startswith("STATUS=")]

    def wait(self, line: str, timeout_s: float, since: float = 0.0) -> float | None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            got = self.times(line, since)
            if got:
                return got[0]
            time.sleep(0.05)
        return None

    def close(self):
        self._stop.set()
        self._thread.join(2.0)
        self.sock.close()
        try:
            os.unlink(self.path)
            os.rmdir(self.dir)
        except OSError:
            pass


def _deployment(tmp: Path, extra_zenoh: str = "", lifecycle: str = "") -> tuple[Path, str]:
    (tmp / "scenario.toml").write_text(SCENARIO)
    port = free_tcp_port()
    text = (ROOT / "deploy/config/sim-realtime-features.toml").read_text()
    for old, new in (('scenario = "../../pbvic/scenarios/paper.toml"', 'scenario = "scenario.toml"'),
                     ('listen = ["tcp/127.0.0.1:7447"]', f'listen = ["tcp/127.0.0.1:{port}"]{extra_zenoh}')):
        assert old in text, old
        text = text.replace(old, new)
    path = tmp / "deployment.toml"
    path.write_text(text + lifecycle)
    return path, f"tcp/127.0.0.1:{port}"


def _start(config: Path, out: Path, notify: NotifySocket, duration: float | None = None) -> subprocess.Popen:
    env = {**os.environ, "MUJOCO_GL": "egl", "NOTIFY_SOCKET": notify.path,
           "WATCHDOG_USEC": str(int(WATCHDOG_S * 1e6))}
    env.pop("WATCHDOG_PID", None)
    args = [sys.executable, "-m", "pbvic.cli", "run", "--config", str(config), "--out", str(out)]
    if duration is not None:
        args += ["--duration", str(duration)]
    return subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env)


def _control_pid(config: Path) -> int:
    pids = subprocess.run(["pgrep", "-f", f"pbvic.runtime.processes.control_process --config {config}"],
                          capture_output=True, text=True).stdout.split()
    assert len(pids) == 1, pids
    return int(pids[0])


def _stop(p: subprocess.Popen, timeout_s: float = 90.0) -> tuple[int, str]:
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)
    try:
        _, err = p.communicate(timeout=timeout_s)
    finally:
        if p.poll() is None:
            p.kill()
    return p.returncode, err


def test_a_run_notifies_ready_watchdog_while_the_loop_runs_and_stopping(tmp_path, record_property):
    config, _ = _deployment(tmp_path)
    notify = NotifySocket()
    p = _start(config, tmp_path / "out", notify, duration=90.0)
    try:
        t_ready = notify.wait("READY=1", 180.0)
        assert t_ready is not None, p.stderr.read() if p.poll() is not None else "no READY"
        assert not notify.times("WATCHDOG=1", 0.0) or notify.times("WATCHDOG=1")[0] >= t_ready
        assert any(s.startswith("active") for s in notify.statuses())
        time.sleep(4.0)
        pings = notify.times("WATCHDOG=1", t_ready)
        gaps = [b - a for a, b in zip(pings, pings[1:])]
        assert len(pings) >= 3 and max(gaps) < WATCHDOG_S, pings  # systemd would not have fired
        # the control loop stalls: no status, no ping
        pid = _control_pid(config)
        os.kill(pid, signal.SIGSTOP)
        t_stop = time.monotonic()
        time.sleep(4.0)
        t_cont = time.monotonic()
        os.kill(pid, signal.SIGCONT)
        during = [t for t in notify.times("WATCHDOG=1", t_stop) if t < t_cont]
        assert all(t < t_stop + 0.7 for t in during), [round(t - t_stop, 2) for t in during]
        stalled = [s for t, lines in notify.messages if t_stop < t < t_cont for s in lines if "stalled" in s]
        assert stalled, notify.statuses(t_stop)
        resumed = notify.wait("WATCHDOG=1", 10.0, since=t_cont)  # the loop runs again: so do the pings
        assert resumed is not None and resumed - t_cont < WATCHDOG_S, resumed
        record_property("watchdog_resumed_after_s", round(resumed - t_cont, 2))
        print(f"\nwatchdog: {len(pings)} pings in 4 s before (max gap {max(gaps):.2f} s), "
              f"{len(during)} in the 4 s stall (the last {max(during, default=t_stop) - t_stop:.2f} s after "
              f"SIGSTOP), {stalled[0]!r}; resumed after {resumed - t_cont:.2f} s")
    finally:
        t_term = time.monotonic()
        rc, err = _stop(p)
        notify.close()
    assert notify.times("STOPPING=1", t_term), notify.messages[-5:]
    assert Path(tmp_path / "out" / "summary.json").is_file(), err[-2000:]


def test_a_run_answers_commands_and_ends_on_stop(tmp_path, capsys):
    """`mode = "run"` (the shipped sim configs, no access control): the commands work too; stop ends the run."""
    config, endpoint = _deployment(tmp_path)
    notify = NotifySocket()
    p = _start(config, tmp_path / "out", notify, duration=90.0)
    try:
        assert notify.wait("READY=1", 180.0) is not None
        argv = ["--connect", endpoint, "--robot", "sim"]
        assert main(["ctl", "status", *argv]) == 0 and capsys.readouterr().out.startswith("sim: active")
        assert main(["ctl", "configure", *argv]) == 1 and "already configured" in capsys.readouterr().err
        assert main(["ctl", "stop", *argv]) == 0 and "(state: unconfigured)" in capsys.readouterr().out
        _, err = p.communicate(timeout=60)
    finally:
        _stop(p)
        notify.close()
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["processes"]["control"]["end_reason"] == "stopped", err[-2000:]
    assert summary["processes"]["hardware"]["c4g"]["exit_reason"] == "exit"


USERS = "operator:op-secret-1\nmonitor:mon-secret-2\n"
#: a tick whose arm state or F/T sample came late holds for that reason first: on a shared 2-core machine a
#: stall of the simulated cell's process does that now and then (seen once in CI while inactive); a few such
#: ticks are the loaded machine, most of them (or any other reason) a fault of the service
STREAM_HOLDS = ("joint_status", "wrench_status")


def _holds_only_for(statuses, reason: str) -> bool:
    """Every status says ``reason`` ("" for none) or names a late stream, and the late streams are at most a
    quarter of them."""
    return (all(s.hold_reason == reason or s.hold_reason in STREAM_HOLDS for s in statuses)
            and 4 * sum(s.hold_reason in STREAM_HOLDS for s in statuses) <= len(statuses))


@pytest.fixture
def secured_service(tmp_path):
    (tmp_path / "users.txt").write_text(USERS)
    (tmp_path / "op.pw").write_text("op-secret-1\n")
    (tmp_path / "mon.pw").write_text("mon-secret-2\n")
    (tmp_path / "bad.pw").write_text("op-secret-2\n")
    for name in ("users.txt", "op.pw", "mon.pw", "bad.pw"):
        os.chmod(tmp_path / name, 0o600)  # secret files must be private
    acl = ROOT / "deploy/zenoh/access-control.json5"
    config, endpoint = _deployment(tmp_path, f'\nacl_file = "{acl}"\nusers_file = "users.txt"',
                                   '\n[lifecycle]\nmode = "service"\nstart = "inactive"\n')
    notify = NotifySocket()
    p = _start(config, tmp_path / "out", notify)
    yield p, notify, config, endpoint, tmp_path
    _stop(p)
    notify.close()


def _ctl(capsys, endpoint, tmp, command, who="operator", pw=None):
    argv = ["ctl", command, "--connect", endpoint, "--robot", "sim"]
    if who is not None:
        argv += ["--user", who, "--password-file", str(tmp / (pw or {"operator": "op.pw", "monitor": "mon.pw"}[who]))]
    rc = main(argv)
    out, err = capsys.readouterr()
    return rc, out, err


def _activate(capsys, endpoint, tmp):
    """``ctl activate``, asked again (up to 3 times) while it is refused because a stream is momentarily stale:
    the service checks the streams' age at that instant (20 ms), and a loaded host can stall them longer."""
    for _ in range(3):
        rc, out, err = _ctl(capsys, endpoint, tmp, "activate")
        if rc == 0 or "a stream is stale" not in err:
            break
        time.sleep(0.3)
    return rc, out, err


def _statuses(bus, seconds: float) -> list:
    q = bus.queue("control/status", 1024)
    time.sleep(seconds)
    return [d.value for d in (ControlStatus.decode(pl) for _, pl in q.drain()) if d.ok]


def test_a_secured_service_through_its_lifecycle(secured_service, capsys):
    p, notify, config, endpoint, tmp = secured_service
    t_ready = notify.wait("READY=1", 240.0)
    assert t_ready is not None, p.stderr.read() if p.poll() is not None else "no READY"
    assert notify.statuses()[-1].startswith("inactive"), notify.statuses()
    operator = ZenohBus("sim", connect=[endpoint], mode="client", user="operator", password="op-secret-1")
    monitor = ZenohBus("sim", connect=[endpoint], mode="client", user="monitor", password="mon-secret-2")
    try:
        def state():
            return send_command(operator, "status")["state"]

        # inactive: the arm held, the task waiting
        held = _statuses(monitor, 0.5)  # the monitor subscribes
        assert held and _holds_only_for(held, "deactivated") and all(s.phase in ("init", "wait") for s in held), \
            [(s.seq, s.phase, s.hold_reason) for s in held]
        # the monitor reads the status but its commands are denied: no effect, and ctl says so
        rc, out, _ = _ctl(capsys, endpoint, tmp, "status", "monitor")
        assert rc == 0 and out.startswith("sim: inactive")
        for command in ("stop", "start_task", "activate"):
            rc, _, err = _ctl(capsys, endpoint, tmp, command, "monitor")
            assert rc == 1 and "no answer: denied by access control or no such robot" in err, err
        assert state() == "inactive"
        # no session without the right password
        for who, pw in (("operator", "bad.pw"), (None, None)):
            rc, _, err = _ctl(capsys, endpoint, tmp, "status", who, pw)
            assert rc == 1 and endpoint in err, err
        with pytest.raises(BusError):
            ZenohBus("sim", connect=[endpoint], mode="client", user="operator", password="op-secret-2").close()
        # refused and unknown commands change nothing
        for command, why in (("configure", "already configured"), ("start_task", "activate first"),
                             ("deactivate", "already inactive"), ("recover", "no error"),
                             ("frobnicate", "unknown command")):
            rc, _, err = _ctl(capsys, endpoint, tmp, command)
            assert rc == 1 and "was not accepted" in err and why in err, err
            assert state() == "inactive"
        # the operator's commands work
        rc, out, err = _ctl(capsys, endpoint, tmp, "tare")
        assert rc == 0 and "taring" in out, err
        rc, out, err = _activate(capsys, endpoint, tmp)
        assert rc == 0 and "(state: active)" in out, err
        active = _statuses(monitor, 0.3)[2:]
        assert active and _holds_only_for(active, ""), [(s.seq, s.phase, s.hold_reason) for s in active]
        rc, out, err = _ctl(capsys, endpoint, tmp, "start_task")
        assert rc == 0 and "task started" in out, err
        deadline = time.monotonic() + 30.0
        moving = []
        while not moving and time.monotonic() < deadline:
            moving = [s for s in _statuses(monitor, 0.3) if s.phase in ("goto", "approach")]
        assert moving, "the task did not start"
        rc, _, err = _ctl(capsys, endpoint, tmp, "start_task")
        assert rc == 1 and "a task is under way" in err, err
        # deactivate: held where it is, the task paused (the desired pose does not move)
        rc, out, err = _ctl(capsys, endpoint, tmp, "deactivate")
        assert rc == 0 and "(state: inactive)" in out, err
        paused = _statuses(monitor, 1.0)[3:]
        assert paused and _holds_only_for(paused, "deactivated"), [(s.seq, s.phase, s.hold_reason) for s in paused]
        assert max(abs(a - b) for s in paused for a, b in zip(s.p_d, paused[0].p_d)) == 0.0
        assert len({s.phase for s in paused}) == 1
        rc, out, err = _activate(capsys, endpoint, tmp)
        assert rc == 0, err
        # stop: the processes end, the service stays up and answers
        rc, out, err = _ctl(capsys, endpoint, tmp, "stop")
        assert rc == 0 and "(state: unconfigured)" in out, err
        st = send_command(operator, "status")["status"]
        assert st["state"] == "unconfigured" and not any(st["processes"].values()), st
        with pytest.raises(NotAccepted, match="nothing runs"):
            send_command(operator, "stop")
        assert not notify.times("STOPPING=1")  # a stop command is not the service's shutdown
        t_unconf = time.monotonic()
        assert notify.wait("WATCHDOG=1", WATCHDOG_S, since=t_unconf)  # no loop to watch: the supervisor's own
        # configure again, then the arm's stream is lost (the simulated controller killed): error, its reason
        rc, out, err = _ctl(capsys, endpoint, tmp, "configure")
        assert rc == 0 and "(state: inactive)" in out, err
        hw = subprocess.run(["pgrep", "-P", str(p.pid), "-f", "sim_backend.hardware"], capture_output=True,
                            text=True).stdout.split()
        assert len(hw) == 1, hw
        os.kill(int(hw[0]), signal.SIGKILL)
        deadline = time.monotonic() + 30.0
        while state() != "error" and time.monotonic() < deadline:
            time.sleep(0.2)
        st = send_command(operator, "status")["status"]
        assert st["state"] == "error" and st["reason"].startswith("control process ended: arm"), st
        assert notify.statuses()[-1].startswith("error: control process ended: arm"), notify.statuses()[-3:]
        rc, _, err = _ctl(capsys, endpoint, tmp, "activate")
        assert rc == 1 and "recover first" in err, err
        rc, out, err = _ctl(capsys, endpoint, tmp, "recover")
        assert rc == 0 and "(state: unconfigured)" in out, err
    finally:
        operator.close()
        monitor.close()
    t_term = time.monotonic()
    rc, err = _stop(p)
    assert rc == 0, err[-3000:]
    assert notify.times("STOPPING=1", t_term)
    summary = json.loads((tmp / "out" / "summary.json").read_text())
    states = [h["state"] for h in summary["lifecycle"]["history"]]
    assert states == ["unconfigured", "inactive", "active", "inactive", "active", "unconfigured", "inactive", "error",
                      "unconfigured"], states
    first, lost = summary["runs"]
    assert first["control"]["end_reason"] == "stopped"
    assert first["hardware"]["c4g"]["exit_reason"] == "exit"  # open mode left cleanly
    assert lost["control"]["end_reason"].startswith("arm"), lost["control"]


def _gaps(times: list[float]) -> list[float]:
    return [b - a for a, b in zip(times, times[1:])]


def _wait_state(bus, state: str, timeout_s: float) -> dict:
    deadline = time.monotonic() + timeout_s
    st = {}
    while time.monotonic() < deadline:
        st = send_command(bus, "status", timeout_s=5.0)["status"]
        if st["state"] == state:
            return st
        time.sleep(0.2)
    raise AssertionError(f"not {state} within {timeout_s:g} s: {st}")


def test_no_command_delays_the_watchdog_and_every_shutdown_keeps_pinging(secured_service, record_property):
    """The secured service with the unit's WatchdogSec: 50 MB payloads and a 1 kHz flood on cmd/status from
    the read-only monitor never gap the pings past half the interval (refusals counted); a stop during a
    configure cancels it; through a stop command, the arm's stream lost and SIGTERM the pings go on."""
    p, notify, config, endpoint, tmp = secured_service
    t_ready = notify.wait("READY=1", 240.0)
    assert t_ready is not None, p.stderr.read() if p.poll() is not None else "no READY"
    operator = ZenohBus("sim", connect=[endpoint], mode="client", user="operator", password="op-secret-1")
    monitor = ZenohBus("sim", connect=[endpoint], mode="client", user="monitor", password="mon-secret-2")
    measured = {}
    try:
        # --- the flood: 1 kHz status queries, 60 KiB (refused by length) and 50 MB (dropped by zenoh) ---
        replies = {"n": 0}
        stop_flood = threading.Event()
        key = "pbvic/sim/cmd/status"

        def flood():
            t_next = time.monotonic()
            while not stop_flood.is_set():
                monitor.session.get(key, lambda r: replies.__setitem__("n", replies["n"] + 1))
                t_next += 1e-3
                time.sleep(max(0.0, t_next - time.monotonic()))

        def big():
            for size in (60 << 10, 50 << 20) * 4:
                if stop_flood.is_set():
                    return
                try:
                    monitor.query("cmd/status", b"{" * size, timeout_s=2.0)
                except (BusError, NotAccepted):
                    pass  # the 50 MB ones never arrive: zenoh dropped them
        threads = [threading.Thread(target=flood, daemon=True), threading.Thread(target=big, daemon=True)]
        t_flood = time.monotonic()
        for t in threads:
            t.start()
        time.sleep(15.0)
        stop_flood.set()
        for t in threads:
            t.join(30.0)
        t_end = time.monotonic()
        pings = notify.times("WATCHDOG=1", t_flood)
        gaps = _gaps([t_flood] + [t for t in pings if t <= t_end])
        measured["flood_max_gap_s"] = round(max(gaps), 3)
        st = send_command(operator, "status", timeout_s=10.0)["status"]
        counts = st["commands"]
        assert max(gaps) < WATCHDOG_S / 2, (max(gaps), counts)
        assert counts["oversized"] >= 4, counts  # the 60 KiB ones, refused by their length
        assert replies["n"] >= 1000, replies  # the flood was answered
        assert st["state"] == "inactive" and st["watchdog"]["withheld"] == 0, st
        measured["flood_queries_answered"] = replies["n"]

        # --- stop while configure runs: the configure is cancelled, what it started stopped ---
        send_command(operator, "stop", timeout_s=120.0)
        result = {}
        t_conf = threading.Thread(target=lambda: result.update(
            json.loads(operator.query("cmd/configure", b"", timeout_s=240.0))))
        t_conf.start()
        time.sleep(1.0)
        t_stop = time.monotonic()
        reply = send_command(operator, "stop", timeout_s=120.0)
        t_conf.join(240.0)
        assert reply["state"] == "unconfigured" and ("cancelled" in reply["result"] or "stopped" in reply["result"])
        assert not result["accepted"] and "cancelled" in result["reason"], result
        st = send_command(operator, "status")["status"]
        assert st["state"] == "unconfigured" and not any(st["processes"].values()), st
        # up to now: a stop quicker than one ping interval has no ping after t_stop yet (max() of nothing)
        measured["stop_max_gap_s"] = round(max(_gaps([t_stop] + notify.times("WATCHDOG=1", t_stop)
                                                     + [time.monotonic()])), 3)

        # --- the arm's stream lost: error with the reason, the others stopped, the pings on ---
        assert send_command(operator, "configure", timeout_s=240.0)["state"] == "inactive"
        hw = subprocess.run(["pgrep", "-P", str(p.pid), "-f", "sim_backend.hardware"], capture_output=True,
                            text=True).stdout.split()
        assert len(hw) == 1, hw
        t_lost = time.monotonic()
        os.kill(int(hw[0]), signal.SIGKILL)
        st = _wait_state(operator, "error", 60.0)
        assert st["reason"].startswith("control process ended: arm"), st
        deadline = time.monotonic() + 120.0
        while any(st["processes"].values()) and time.monotonic() < deadline:
            time.sleep(0.3)
            st = send_command(operator, "status")["status"]
        assert not any(st["processes"].values()), st
        time.sleep(2.0)
        measured["arm_lost_max_gap_s"] = round(max(_gaps([t_lost] + notify.times("WATCHDOG=1", t_lost)
                                                         + [time.monotonic()])), 3)
        assert send_command(operator, "recover", timeout_s=120.0)["state"] == "unconfigured"
        assert send_command(operator, "configure", timeout_s=240.0)["state"] == "inactive"
    finally:
        operator.close()
        monitor.close()
    # --- SIGTERM: the processes stopped cleanly, the pings on until the end ---
    t_term = time.monotonic()
    rc, err = _stop(p)
    t_exit = time.monotonic()
    assert rc == 0, err[-3000:]
    term = notify.times("WATCHDOG=1", t_term)
    measured["sigterm_max_gap_s"] = round(max(_gaps([t_term] + term)), 3)
    record_property("ping_gaps", measured)
    print(f"\nwatchdog ping gaps (WatchdogSec {WATCHDOG_S:g} s, a ping due every {WATCHDOG_S / 4:g} s): {measured}")
    assert measured["stop_max_gap_s"] < WATCHDOG_S / 2, measured
    assert measured["arm_lost_max_gap_s"] < WATCHDOG_S, measured  # the loop's last statuses: at most one miss
    assert measured["sigterm_max_gap_s"] < WATCHDOG_S / 2 and t_exit - max(term, default=t_term) < WATCHDOG_S, measured
    summary = json.loads((tmp / "out" / "summary.json").read_text())
    lost, last = summary["runs"][-2:]
    assert lost["control"]["end_reason"].startswith("arm"), lost["control"]
    assert last["control"]["end_reason"] == "stopped" and last["hardware"]["c4g"]["exit_reason"] == "exit"
    assert summary["commands"]["oversized"] >= 4 and summary["watchdog"]["max_gap_s"] < WATCHDOG_S
