"""The lifecycle's command table (pbvic/runtime/service/lifecycle.py), the command queryable and its client
(pbvic/runtime/service/commands.py) on a memory bus and over Zenoh, and the shipped access control
(deploy/zenoh/) with its three identities on a live Zenoh router (no simulation: tests/test_service.py runs
the whole stack)."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import pytest

from pbvic.config.access import STACK_IDENTITIES, STACK_PUBLISHES, read_acl, stack_acl
from pbvic.wire.bus import BusError, MemoryBus, ZenohBus
import pbvic.runtime.service.commands as commands_module
from pbvic.config import ConfigError
from pbvic.config.deployment import LifecycleConfig, load_deployment
from pbvic.runtime.processes.supervisor import RUNNING_MARKER, is_restart, start_steps
from pbvic.runtime.service.commands import MAX_PAYLOAD_BYTES, CommandServer, NotAccepted, send_command
from pbvic.runtime.service.lifecycle import COMMANDS, STATES, Lifecycle
from pbvic.wire.zenoh_config import free_tcp_port, message_size_limit

from conftest import wait_until

ROOT = Path(__file__).resolve().parents[1]

#: the documented table: the states each command applies in
APPLIES = {"configure": {"unconfigured"}, "activate": {"inactive"}, "deactivate": {"active"},
           "tare": {"inactive", "active"}, "start_task": {"active"}, "stop": {"inactive", "active", "error"},
           "recover": {"error"}, "status": set(STATES)}


@pytest.mark.parametrize("command", COMMANDS)
@pytest.mark.parametrize("state", STATES)
def test_which_command_applies_in_which_state(command, state):
    refusal = Lifecycle.refusal(command, state)
    if state in APPLIES[command]:
        assert refusal is None
    else:
        assert command in refusal and state in refusal and "applies in" in refusal


def test_unknown_commands_are_refused_by_name():
    for name in ("frobnicate", "STOP", "", "start-task"):
        r = Lifecycle.refusal(name, "active")
        assert r.startswith("unknown command") and "start_task" in r


def test_an_error_keeps_its_reason_until_left():
    life = Lifecycle()
    life.to("inactive")
    life.to("error", "arm: the controller ended the session")
    snap = life.snapshot()
    assert snap["state"] == "error" and snap["reason"] == "arm: the controller ended the session"
    life.to("unconfigured")
    snap = life.snapshot()
    assert snap["reason"] == "" and snap["last_error"] == "arm: the controller ended the session"
    assert snap["transitions"] == 3 and [h[1] for h in life.history] == ["unconfigured", "inactive", "error",
                                                                        "unconfigured"]
    life.failed("configure failed: netft did not answer")  # no transition, the reason kept
    assert life.state == "unconfigured" and life.snapshot()["last_error"] == "configure failed: netft did not answer"
    with pytest.raises(ValueError, match="lifecycle state"):
        life.to("running")


class FakeSupervisor:
    """The supervisor's side of the server: the lifecycle table, and a command that can be made to block."""

    def __init__(self):
        self.life = Lifecycle()
        self.release = threading.Event()
        self.release.set()
        self.started = threading.Event()
        self.executed: list[str] = []

    def execute(self, command, args):
        refusal = self.life.check(command)
        if refusal:
            return False, refusal
        self.started.set()
        self.release.wait(10.0)
        self.executed.append(command)
        nxt = {"configure": "inactive", "activate": "active", "deactivate": "inactive", "stop": "unconfigured"}
        if command in nxt:
            self.life.to(nxt[command])
        return True, f"did {command}"

    def serve(self, bus, cancel_configure=None):
        return CommandServer(bus, self.execute, lambda: {"answered": "now"}, lambda: self.life.state,
                             cancel_configure=cancel_configure)


def test_commands_over_a_memory_bus():
    sup = FakeSupervisor()
    bus = MemoryBus("r")
    server = sup.serve(bus)
    try:
        r = send_command(bus, "status")
        assert r["state"] == "unconfigured" and r["status"] == {"answered": "now"}
        for refused in ("activate", "frobnicate", "start_task"):
            with pytest.raises(NotAccepted, match="not accepted") as exc:
                send_command(bus, refused)
            assert exc.value.reply["state"] == "unconfigured" and not exc.value.reply["accepted"]
        assert sup.executed == [] and sup.life.state == "unconfigured"  # refusals changed nothing
        assert send_command(bus, "configure")["state"] == "inactive"
        assert send_command(bus, "activate")["result"] == "did activate"
        assert sup.executed == ["configure", "activate"]
    finally:
        server.close()


def test_a_malformed_payload_is_refused_and_changes_nothing():
    sup = FakeSupervisor()
    bus = MemoryBus("r")
    server = sup.serve(bus)
    try:
        for payload in (b"[1]", b"{not json", b"\xff\xfe", b'"stop"'):
            reply = json.loads(bus.query("cmd/configure", payload))
            assert not reply["accepted"] and "payload" in reply["reason"]
        assert sup.life.state == "unconfigured" and sup.executed == []
    finally:
        server.close()


def test_over_zenoh_status_is_answered_while_a_long_command_runs_and_a_second_is_refused_busy():
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    sup = FakeSupervisor()
    with ZenohBus("r", listen=[ep], mode="router") as a, ZenohBus("r", connect=[ep], mode="client") as b:
        server = sup.serve(a)
        try:
            sup.release.clear()  # configure blocks until released
            result = {}
            t = threading.Thread(target=lambda: result.update(send_command(b, "configure", timeout_s=20.0)))
            t.start()
            assert sup.started.wait(10.0)
            t0 = time.monotonic()
            assert send_command(b, "status", timeout_s=5.0)["state"] == "unconfigured"
            status_s = time.monotonic() - t0
            with pytest.raises(NotAccepted, match="busy: configure is in progress"):
                send_command(b, "activate", timeout_s=5.0)
            sup.release.set()
            t.join(20.0)
            assert result["accepted"] and result["state"] == "inactive"
            assert status_s < 2.0, status_s  # not queued behind the configure
            assert sup.executed == ["configure"]
        finally:
            server.close()


class _CountingJson:
    """json with its ``loads`` calls counted (what the command server parses)."""

    def __init__(self):
        self.loads_calls = 0

    def loads(self, data):
        self.loads_calls += 1
        return json.loads(data)

    def __getattr__(self, name):
        return getattr(json, name)


def test_an_oversized_payload_is_refused_by_its_length_and_never_parsed(monkeypatch):
    spy = _CountingJson()
    monkeypatch.setattr(commands_module, "json", spy)
    sup = FakeSupervisor()
    bus = MemoryBus("r")
    server = sup.serve(bus)
    try:
        for size in (MAX_PAYLOAD_BYTES + 1, 10 << 20, 50 << 20):
            payload = b"[" * size  # json.loads of it would recurse / take long: it must not be called
            for command in ("status", "stop", "configure", "frobnicate"):
                reply = json.loads(bus.query(f"cmd/{command}", payload))
                assert not reply["accepted"] and reply["reason"] == (
                    f"payload: {size} bytes, at most {MAX_PAYLOAD_BYTES}"), reply
        assert spy.loads_calls == 0
        assert server.counts["oversized"] == 12 and server.counts["refused"] == 12
        ok = b'{"x": "' + b"a" * (MAX_PAYLOAD_BYTES - 9) + b'"}'
        assert len(ok) == MAX_PAYLOAD_BYTES
        assert json.loads(bus.query("cmd/status", ok))["accepted"] and spy.loads_calls == 1
        assert sup.life.state == "unconfigured" and sup.executed == []
    finally:
        server.close()


def test_a_flood_of_commands_is_answered_or_refused_and_counted():
    sup = FakeSupervisor()
    bus = MemoryBus("r")
    server = sup.serve(bus)
    try:
        for i in range(2000):
            bus.query("cmd/status" if i % 2 else "cmd/recover", b"")
        assert server.counts == {"accepted": 1000, "refused": 1000, "oversized": 0}
    finally:
        server.close()


def test_zenoh_drops_a_message_above_the_session_limit_before_python_sees_it():
    """The router's ``transport/link/rx/max_message_size`` (one batch without images): a 50 MB query never
    reaches the handler; one of 60 KiB does and is refused by its length."""
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    sup = FakeSupervisor()
    seen: list[int] = []
    with ZenohBus("r", listen=[ep], mode="router", extra=message_size_limit(0)) as a, \
            ZenohBus("r", connect=[ep], mode="client") as b:
        # outside cmd/: the command server answers every cmd/* key too, and the first reply would be a race
        a.queryable("probe/size", lambda key, payload: seen.append(len(payload)) or b"seen")
        server = sup.serve(a)
        try:
            with pytest.raises((BusError, NotAccepted)):
                b.query("probe/size", b"x" * (50 << 20), timeout_s=5.0)
            assert seen == []
            assert b.query("probe/size", b"x" * (60 << 10), timeout_s=20.0) == b"seen" and seen == [60 << 10]
            reply = json.loads(b.query("cmd/status", b"x" * (60 << 10), timeout_s=20.0))
            assert not reply["accepted"] and "bytes, at most" in reply["reason"]
            assert send_command(b, "status", timeout_s=20.0)["accepted"]  # the session survived
        finally:
            server.close()


def test_message_size_limit_is_one_batch_or_one_frame():
    key = "transport/link/rx/max_message_size"
    assert message_size_limit(0) == {key: 65536}
    assert message_size_limit(100) == {key: 65536}
    assert message_size_limit(640 * 480)[key] == 1229824  # 40 + 4 * 307200 bytes, rounded up to a KiB
    assert message_size_limit(640 * 480)[key] >= 40 + 640 * 480 * 3  # a BGR frame passes


def test_stop_cancels_a_configure_in_progress():
    sup = FakeSupervisor()
    cancelled = threading.Event()

    def cancel():  # as the supervisor's: the configure's waits end, what it started is stopped
        cancelled.set()
        sup.release.set()

    execute = sup.execute

    def execute_cancellable(command, args):
        ok, text = execute(command, args)
        if command == "configure" and cancelled.is_set():
            sup.life.to("unconfigured")
            return False, "configure cancelled by a stop command"
        return ok, text

    sup.execute = execute_cancellable
    bus = MemoryBus("r")
    server = sup.serve(bus, cancel_configure=cancel)
    try:
        sup.release.clear()
        result = {}
        t = threading.Thread(target=lambda: result.update(json.loads(bus.query("cmd/configure", b"", 20.0))))
        t.start()
        assert sup.started.wait(10.0)
        reply = send_command(bus, "stop", timeout_s=20.0)  # accepted, not "busy"
        assert cancelled.is_set()
        assert reply["state"] == "unconfigured" and "cancelled" in reply["result"], reply
        t.join(20.0)
        assert not result["accepted"] and "cancelled" in result["reason"]
        assert sup.life.state == "unconfigured" and sup.executed == ["configure"]
        cancelled.clear()  # as the supervisor clears its cancel at each configure
        assert send_command(bus, "configure", timeout_s=20.0)["state"] == "inactive"  # it can start again
        sup.release.clear()
        sup.started.clear()
        t = threading.Thread(target=lambda: bus.query("cmd/stop", b"", 20.0))
        t.start()  # a stop that runs: a second stop is busy, not a cancel
        assert sup.started.wait(10.0)
        with pytest.raises(NotAccepted, match="busy: stop is in progress"):
            send_command(bus, "stop", timeout_s=5.0)
        sup.release.set()
        t.join(20.0)
    finally:
        sup.release.set()
        server.close()


def test_a_crash_restart_does_not_reactivate_the_arm_unless_the_config_says_so(tmp_path):
    active = LifecycleConfig(mode="service", start="active")
    assert start_steps(active, restarted=False) == ("configure", "activate")
    assert start_steps(active, restarted=True) == ("configure",)  # the operator activates
    again = LifecycleConfig(mode="service", start="active", reactivate_after_restart=True)
    assert start_steps(again, restarted=True) == ("configure", "activate")
    assert start_steps(LifecycleConfig(mode="service"), restarted=True) == ("configure",)
    assert start_steps(LifecycleConfig(mode="service", start="unconfigured"), restarted=True) == ()
    marker = tmp_path / RUNNING_MARKER
    assert not is_restart(marker, {})
    assert is_restart(marker, {"NRESTARTS": "2"}) and not is_restart(marker, {"NRESTARTS": "0"})
    assert not is_restart(marker, {"NRESTARTS": "x"})
    marker.write_text("123\n")  # left by a run that did not end cleanly
    assert is_restart(marker, {})


@pytest.mark.parametrize("lines, key", [
    ('estimation_failures = 0', "estimation_failures"),
    ('estimation_failures = "five"', "estimation_failures"),
    ('estimation_window_s = 0', "estimation_window_s"),
    ('estimation_backoff_s = -1', "estimation_backoff_s"),
    ('reactivate_after_restart = "maybe"', "reactivate_after_restart"),
    ('estimation_spare = "yes"', "estimation_spare"),
    ('mode = "run"\nreactivate_after_restart = true', "reactivate_after_restart"),
])
def test_lifecycle_keys_are_validated_by_name(tmp_path, lines, key):
    text = (ROOT / "deploy/config/sim-realtime-features.toml").read_text()
    text = text.replace('scenario = "../../pbvic/scenarios/paper.toml"',
                        f'scenario = "{ROOT / "pbvic/scenarios/paper.toml"}"')
    mode = "" if "mode =" in lines else 'mode = "service"\n'
    path = tmp_path / "d.toml"
    path.write_text(text + f"\n[lifecycle]\n{mode}{lines}\n")
    with pytest.raises(ConfigError, match=key):
        load_deployment(path)


def test_nothing_answering_is_reported_as_not_accepted():
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    with ZenohBus("r", listen=[ep], mode="router"), ZenohBus("nobody", connect=[ep], mode="client") as b:
        with pytest.raises(NotAccepted, match="no answer: denied by access control or no such robot"):
            send_command(b, "stop", timeout_s=2.0)


# --- the shipped access control -----------------------------------------------------------------------------
@pytest.fixture
def secured(tmp_path):
    """A router with the shipped ACL and the stack's rules, the users operator/monitor, the stack's identities
    (password ``<user>-secret``) and the command server."""
    users = tmp_path / "users"
    users.write_text("operator:op-secret\nmonitor:mon-secret\n"
                     + "".join(f"{u}:{u}-secret\n" for u in STACK_IDENTITIES.values()))
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    acl = stack_acl(read_acl(ROOT / "deploy/zenoh/access-control.json5"), "cell")
    sup = FakeSupervisor()
    router = ZenohBus("cell", listen=[ep], mode="router", dictionary_file=str(users), extra={"access_control": acl})
    server = sup.serve(router)
    clients = []

    def connect(user, password):
        bus = ZenohBus("cell", connect=[ep], mode="client", user=user, password=password, connect_timeout_s=2.0)
        clients.append(bus)
        return bus

    yield sup, router, connect, ep
    for c in clients:
        c.close()
    server.close()
    router.close()


def test_the_monitor_reads_but_cannot_command(secured):
    sup, router, connect, _ = secured
    sup.life.to("active")
    monitor = connect("monitor", "mon-secret")
    stack = connect("pbvic-control", "pbvic-control-secret")
    assert send_command(monitor, "status")["state"] == "active"
    for command in ("stop", "start_task", "deactivate", "frobnicate"):
        with pytest.raises(NotAccepted, match="no answer: denied by access control"):
            send_command(monitor, command, timeout_s=2.0)
    assert sup.executed == [] and sup.life.state == "active"  # the monitor's commands had no effect
    # it receives what the stack publishes, but what it publishes reaches nobody
    seen = monitor.queue("control/status", 16)
    pub = stack.publisher("control/status")
    assert pub.matched(5.0)
    heard = router.queue("control/**", 16)
    deadline = time.monotonic() + 5.0
    got = []
    while not got and time.monotonic() < deadline:
        pub.put(b"status")
        time.sleep(0.05)
        got = seen.drain()
    assert got and got[0][1] == b"status"
    spoof = monitor.publisher("control/spoof")
    for _ in range(10):
        spoof.put(b"x")
        time.sleep(0.02)
    time.sleep(0.3)
    assert all(k != "control/spoof" for k, _ in heard.drain())


def _concrete(pattern: str) -> str:
    return pattern.replace("**", "probe")


@pytest.mark.parametrize("role", sorted(STACK_IDENTITIES))
def test_each_stack_identity_publishes_its_own_keys_and_is_denied_the_others(secured, role):
    """The supervisor's children each have an identity scoped to what they publish: the router drops what one
    publishes on another's keys or on the command keys, its liveliness token under another's name, and never
    hands it a command (only the supervisor answers cmd/**)."""
    sup, router, connect, _ = secured
    user = STACK_IDENTITIES[role]
    child = connect(user, f"{user}-secret")
    monitor = connect("monitor", "mon-secret")
    own = [_concrete(k) for k in STACK_PUBLISHES[role]]
    others = [_concrete(k) for r, keys in STACK_PUBLISHES.items() if r != role for k in keys] + ["cmd/status"]
    seen = monitor.queue("**", 4096)
    pubs = {k: child.publisher(k) for k in own + others}
    got: set = set()
    deadline = time.monotonic() + 10.0
    while not set(own) <= got and time.monotonic() < deadline:
        for k, pub in pubs.items():
            pub.put(k.encode())
        time.sleep(0.05)
        got |= {k for k, _ in seen.drain()}
    assert set(own) <= got, f"{user}: its own keys did not arrive: {sorted(set(own) - got)}"
    time.sleep(0.3)
    got |= {k for k, _ in seen.drain()}
    assert not got & set(others), f"{user} published on keys not its own: {sorted(got & set(others))}"
    # its own liveliness token, not another's
    tokens: list = []
    watch = monitor.on_alive("*", lambda name, up: tokens.append((name, up)))
    other_role = next(r for r in sorted(STACK_IDENTITIES) if r != role)
    mine, theirs = child.alive(role), child.alive(other_role)
    assert wait_until(lambda: (role, True) in tokens, 5.0), tokens
    time.sleep(0.3)
    assert (other_role, True) not in tokens, tokens
    # its query of the command keys is denied; a queryable it declares on them never sees the operator's
    # commands (the query above first: its own session would answer it locally)
    with pytest.raises(NotAccepted, match="no answer: denied by access control"):
        send_command(child, "status", timeout_s=2.0)
    asked: list = []
    fake = child.queryable("cmd/**", lambda key, payload: asked.append(key) or b'{"accepted": true}')
    operator = connect("operator", "op-secret")
    time.sleep(0.3)
    for _ in range(3):
        assert send_command(operator, "status")["state"] == sup.life.state
    assert asked == []
    for h in (fake, mine, theirs, watch):
        h.close()


def test_the_operator_commands(secured):
    sup, _, connect, _ = secured
    operator = connect("operator", "op-secret")
    assert send_command(operator, "configure")["state"] == "inactive"
    with pytest.raises(NotAccepted, match="not accepted: unknown command"):
        send_command(operator, "frobnicate")
    assert send_command(operator, "stop")["state"] == "unconfigured"
    assert sup.executed == ["configure", "stop"]


@pytest.mark.parametrize("user, password", [("operator", "wrong"), ("monitor", "op-secret"), ("nobody", "x"),
                                            (None, None)])
def test_without_valid_credentials_no_session_opens(secured, user, password):
    _, _, connect, ep = secured
    with pytest.raises(BusError, match=ep):
        connect(user, password)


def test_active_windows_are_the_task_and_split_the_controllers_missed_replies():
    from pbvic.runtime.processes.run_report import replies_by_phase

    life = Lifecycle()
    life.to("inactive")
    assert life.active_windows == []
    life.to("active")
    life.to("active")  # no new stretch
    life.to("inactive")
    life.to("active")
    life.end_active()  # the stop: the stretch ends although the state still says active
    (a0, a1), (b0, b1) = life.active_windows
    assert a0 < a1 <= b0 < b1 and life.state == "active"
    hw = {"late_reply_sent_ns": [a0 - 5, a0, a1 - 1, a1, b0 + 1, b1 + 7],
          "missing_reply_sent_ns": [b1 - 1]}
    assert replies_by_phase(hw, life.active_windows) == {
        "replies_late_during_task": 3, "replies_late_before_activation": 1, "replies_late_after": 2,
        "replies_missing_during_task": 1, "replies_missing_before_activation": 0, "replies_missing_after": 0}
    assert replies_by_phase({}, []) == {f"replies_{k}_{w}": 0 for k in ("late", "missing")
                                        for w in ("during_task", "before_activation", "after")}
