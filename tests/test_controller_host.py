"""Who may talk to the arm: the C4G and RSI servers answer only ``controller_host`` (C4G Open and RSI have no
authentication, the address is the only control), and the one loopback test of the stack parses addresses
(pbvic/netaddr.py) instead of reading their text.

Real UDP sockets on loopback only: Linux routes all of 127.0.0.0/8 to ``lo``, so a second sender binds
127.0.0.2 and sends to the driver on 127.0.0.1."""

from __future__ import annotations

import ipaddress
import socket
import threading
import time
import tomllib
from pathlib import Path

import pytest
from hypothesis import given, settings, strategies as st

from drivers.c4g import C4GArm
from drivers.emulators.c4g_emulator import C4GEmulator
from drivers.emulators.rsi_emulator import EmulatorProcess, FaultPlan, RSIEmulator
from drivers.rsi import RSIArm
from drivers.udp_cyclic import CyclicUdpServer, check_controller, check_loopback
from pbvic.cli import main
from pbvic.config import ConfigError
from pbvic.config.deployment import ZenohConfig, parse_deployment
from pbvic.netaddr import endpoint_host, is_loopback_endpoint, is_loopback_host, is_wildcard_host
from pbvic.types import JointCommand, Status
from pbvic.wire.zenoh_config import is_loopback

from conftest import CELL_WITHOUT_ZENOH

ROOT = Path(__file__).resolve().parents[1]
INTRUDER = "127.0.0.2"  # another host, as far as the driver can tell: routed to lo, never off this machine
SCENARIO = ROOT / "pbvic/scenarios/paper.toml"


# --- the loopback test ----------------------------------------------------------------------------------------
LOOPBACK = ["127.0.0.1", "127.0.0.2", "127.255.255.254", "::1", "[::1]", "localhost", "LocalHost",
            "::ffff:127.0.0.1", "0:0:0:0:0:0:0:1"]
NOT_LOOPBACK = ["127.example.com", "127.0.0.1.evil", "localhost.evil", "evil.localhost", "0.0.0.0", "::", "",
                "[::]", "128.0.0.1", "126.255.255.255", "192.168.1.1", "10.0.0.1", "127.1", "0177.0.0.1",
                "127.0.0.01", " 127.0.0.1", "127.0.0.1 ", "[::1", "::1]", "fe80::1", "::2", "1::1", "[127.0.0.1]x",
                "localhost:7447", "127.0.0.1:7447", None, 127, b"127.0.0.1"]


@pytest.mark.parametrize("host", LOOPBACK)
def test_loopback_hosts_are_address_literals_or_localhost(host):
    assert is_loopback_host(host)


@pytest.mark.parametrize("host", NOT_LOOPBACK)
def test_names_that_look_loopback_are_not(host):
    assert not is_loopback_host(host)


@given(st.ip_addresses())
def test_an_address_literal_is_loopback_exactly_when_the_address_is(ip):
    expected = ip.is_loopback or (ip.version == 6 and ip.ipv4_mapped is not None and ip.ipv4_mapped.is_loopback)
    assert is_loopback_host(str(ip)) is expected
    if ip.version == 6:
        assert is_loopback_host(f"[{ip}]") is expected


@given(st.from_regex(r"127(\.[a-z0-9-]{1,10}){1,4}", fullmatch=True))
def test_a_name_starting_with_127_is_loopback_only_if_it_parses_as_one(name):
    try:
        literal = ipaddress.ip_address(name)
    except ValueError:
        literal = None
    assert is_loopback_host(name) is (literal is not None and literal.is_loopback)


@given(st.text(max_size=40))
def test_any_text_is_judged_without_raising(text):
    assert isinstance(is_loopback_host(text), bool) and isinstance(is_wildcard_host(text), bool)
    ep = f"tcp/{text}:7447"
    assert is_loopback_endpoint(ep) is is_loopback_host(endpoint_host(ep))


@pytest.mark.parametrize("endpoint,loopback", [
    ("tcp/127.0.0.1:7447", True), ("tcp/127.0.0.3:0", True), ("tcp/[::1]:7447", True),
    ("tcp/localhost:7447", True), ("udp/127.0.0.1:7447#iface=lo", True), ("tls/127.0.0.1:7447?prio=1", True),
    ("unixsock-stream//tmp/pbvic.sock", True), ("shm/x", True),
    ("tcp/127.example.com:7447", False), ("tcp/127.0.0.1.evil:7447", False), ("tcp/0.0.0.0:7447", False),
    ("tcp/[::]:7447", False), ("tcp/10.0.0.1:7447", False), ("tcp/localhost.evil:7447", False),
    ("tls/127.example.com:7447", False), ("tcp/[fe80::1]:7447", False),
])
def test_every_loopback_check_agrees(endpoint, loopback):
    """The Zenoh session's check, the deployment's and the emulators' are one function."""
    assert is_loopback_endpoint(endpoint) is loopback
    assert is_loopback(endpoint) is loopback
    # a tls/ listener needs its certificate; one beyond loopback needs the access files or insecure = true
    tls = {"tls_certificate": "cell.pem", "tls_private_key": "cell.key"} if endpoint.startswith("tls/") else {}
    if loopback:
        ZenohConfig(listen=[endpoint], **tls)
    else:
        with pytest.raises(ValueError, match="allow_remote"):
            ZenohConfig(listen=[endpoint], **tls)
        ZenohConfig(listen=[endpoint], allow_remote=True, insecure=True, **tls)


@pytest.mark.parametrize("host", ["127.example.com", "127.0.0.1.evil", "0.0.0.0", "::1", "localhost", "10.0.0.1"])
def test_the_emulators_refuse_what_is_not_an_ipv4_loopback_literal(host):
    with pytest.raises(ValueError, match="host"):
        check_loopback(host)
    with pytest.raises(ValueError, match="source_host"):
        RSIEmulator(port=1, source_host=host)


def test_the_monitors_foxglove_bridge_refuses_a_name_that_looks_loopback(capsys):
    rc = main(["monitor", "--robot", "r", "--foxglove", "0", "--foxglove-host", "127.example.com"])
    assert rc == 2 and "--foxglove-host 127.example.com is not loopback" in capsys.readouterr().err


# --- the core: only the controller's address is answered -----------------------------------------------------
class EchoCodec:
    """A datagram is ``seq`` (4 bytes, big endian); the reply echoes it."""

    def __init__(self):
        self.last = None

    def delta(self, seq, last):
        return seq - last

    def decode(self, view, t_ns):
        if len(view) != 4:
            return None
        self.last = bytes(view)
        return int.from_bytes(view, "big")

    def reply(self, kind, t_ns):
        return self.last

    def on_stream_reset(self, t_ns):
        pass

    def on_lost(self, t_ns):
        pass


def _sender(host, port=0):
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind((host, port))
    s.settimeout(0.2)
    return s


def _answered(sock, server, seq) -> bool:
    sock.sendto(seq.to_bytes(4, "big"), ("127.0.0.1", server.port))
    try:
        return sock.recv(64) == seq.to_bytes(4, "big")
    except socket.timeout:
        return False


def test_the_core_answers_only_the_controller_host_before_and_after_a_silence():
    srv = CyclicUdpServer(EchoCodec(), "127.0.0.1", 0, lost_after_s=0.05, controller_host="127.0.0.1")
    srv.start()
    ctl, other = _sender("127.0.0.1"), _sender(INTRUDER)
    try:
        assert not _answered(other, srv, 1)  # first, before the controller: not adopted
        assert _answered(ctl, srv, 1) and _answered(ctl, srv, 2)
        assert not _answered(other, srv, 3)  # while the stream is live
        time.sleep(0.2)  # the controller is silent for 4 x lost_after_s
        assert not _answered(other, srv, 100)  # after the silence: still refused, never a new stream
        assert not _answered(other, srv, 101)
        assert _answered(ctl, srv, 3)  # the controller resumes its stream
        restarted = _sender("127.0.0.1")  # the controller restarts: a new port on its host
        time.sleep(0.2)
        assert _answered(restarted, srv, 1)
        c = srv.counters
        assert c.refused_sources == 4 and srv.source == restarted.getsockname()
        assert (c.stream_starts, c.streams_lost, c.foreign) == (2, 1, 0)
    finally:
        srv.close()
        for s in (ctl, other, restarted):
            s.close()


def test_the_core_with_a_controller_port_refuses_another_port_of_the_same_host():
    ctl = _sender("127.0.0.1")
    srv = CyclicUdpServer(EchoCodec(), "127.0.0.1", 0, lost_after_s=0.05, controller_host="127.0.0.1",
                          controller_port=ctl.getsockname()[1])
    srv.start()
    same_host = _sender("127.0.0.1")
    try:
        assert _answered(ctl, srv, 1)
        time.sleep(0.2)
        assert not _answered(same_host, srv, 1)
        assert _answered(ctl, srv, 2)
        assert srv.counters.refused_sources == 1 and srv.counters.stream_starts == 1
    finally:
        srv.close()
        ctl.close()
        same_host.close()


@pytest.mark.parametrize("host,port,match", [
    ("0.0.0.0", None, "controller_host"), ("224.0.0.1", None, "controller_host"), ("::1", None, "controller_host"),
    ("ctl.example.com", None, "controller_host"), ("127.0.0.1", 0, "controller_port"),
    ("127.0.0.1", 70000, "controller_port"), ("127.0.0.1", True, "controller_port"),
    (None, 3000, "controller_port"),
])
def test_bad_controller_addresses_name_the_setting(host, port, match):
    with pytest.raises(ValueError, match=match):
        check_controller(host, port)
    for arm in (C4GArm, RSIArm):
        with pytest.raises(ValueError, match=match):
            arm(port=0, controller_host=host, controller_port=port)


# --- the drivers against their emulators, a second sender on 127.0.0.2 ----------------------------------------
class Intruder:
    """A second sender on 127.0.0.2: sends ``packets`` in turn to the driver every ``period_s`` and counts the
    datagrams that come back (there must be none)."""

    def __init__(self, port: int, packets: list[bytes], period_s: float = 0.002):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((INTRUDER, 0))
        self.sock.setblocking(False)
        self.port, self.packets, self.period_s = port, packets, period_s
        self.sent = self.replies = 0
        self._stop = threading.Event()
        self._th = threading.Thread(target=self._run, daemon=True)
        self._th.start()

    def _drain(self):
        while True:
            try:
                self.sock.recv(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # an ICMP error of an earlier send: not a reply
                continue
            self.replies += 1

    def _run(self):
        i = 0
        while not self._stop.is_set():
            try:
                self.sock.sendto(self.packets[i % len(self.packets)], ("127.0.0.1", self.port))
                self.sent += 1
            except OSError:
                pass
            i += 1
            self._drain()
            self._stop.wait(self.period_s)

    def stop(self):
        if self._stop.is_set():
            return
        self._stop.set()
        self._th.join(5)
        time.sleep(0.05)  # a reply still on its way is counted too
        self._drain()
        self.sock.close()


def _c4g_packets() -> list[bytes]:
    """What a C4G sends: the handshake's sync headers and init packet, then cyclic state packets."""
    emu = C4GEmulator(port=1)
    syncs = [emu.fmt.header.pack(seq, 0, 0) for seq in range(1, 10)]
    emu.seq = 12
    return syncs + [emu.init_packet()] + [bytes(emu.build(k)[1]) for k in range(50)]


def _rsi_packets() -> list[bytes]:
    emu = RSIEmulator(port=1)
    return [bytes(emu.build(k)[1]) for k in range(50)]


def _drive(arm, seconds) -> tuple | None:
    """The application: hold the first pose, answering every fresh state (a silence is waited out). Returns
    the refused and the accepted datagrams counted when the driver first saw the controller silent (None: it
    never did)."""
    q0 = at_silence = None
    c = arm.server.counters
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        s = arm.wait_state(0.05)
        if at_silence is None and c.silences:
            at_silence = (c.refused_sources, c.received)
        if s.status is not Status.OK or not getattr(arm, "commandable", True):
            continue
        q0 = s.q.copy() if q0 is None else q0
        arm.write(JointCommand(s.t_ns, q0))
    return at_silence


def _check_refused(arm, intruder, at_silence, stream_starts):
    """The intruder was refused from the start, while the controller was silent and after: never a reply,
    never the stream. (Not every datagram it sent is counted: on a loaded machine the kernel drops some of
    a full socket queue before the driver reads them.)"""
    st = arm.stats()
    assert intruder.sent > 200 and intruder.replies == 0
    assert at_silence is not None, "the controller never paused"
    refused_at_silence, received_at_silence = at_silence
    assert refused_at_silence > 0  # refused before the pause
    assert intruder.sent >= st["refused_sources"] > refused_at_silence  # ... and while silent, and after
    assert st["received"] > received_at_silence + 20  # the real controller was answered after the pause
    assert st["refused_sources"] >= intruder.sent // 4 and st["foreign"] == 0
    assert arm.server.source[0] == "127.0.0.1"
    assert st["silences"] >= 1  # the controller really paused past lost_after_s
    assert st["stream_starts"] == stream_starts


@pytest.mark.parametrize("pause", ["silence", "restart"])
def test_c4g_a_second_sender_never_gets_a_reply_nor_the_stream(pause):
    arm = C4GArm(port=0, controller_host="127.0.0.1", lost_after_s=0.05, handshake_timeout_s=30,
                 open_mode_timeout_s=30)
    arm.configure()
    intruder = Intruder(arm.port, _c4g_packets())  # there first, and all along
    if pause == "silence":  # the controller stops sending for 0.4 s inside its stream
        kw = dict(faults=FaultPlan(delay={300: 0.4}))
    else:  # ... or restarts: a new socket (a new port of its host) and a new handshake after 0.4 s
        kw = dict(stop_at=300, restart_after_s=0.4)
    emu = EmulatorProcess(C4GEmulator, port=arm.port, seconds=2.0, mode_switch_at=30, **kw)
    try:
        arm.activate()
        at_silence = _drive(arm, 3.0)
        res = emu.result()
        intruder.stop()
        _check_refused(arm, intruder, at_silence, 1 if pause == "silence" else 2)
    finally:
        intruder.stop()
        arm.close()
        emu.kill()
    assert res["validation_failures"] == 0, res["failures"]
    assert res["handshakes"] == (1 if pause == "silence" else 2)


@pytest.mark.parametrize("pause", ["silence", "restart"])
def test_rsi_a_second_sender_never_gets_a_reply_nor_the_stream(pause):
    arm = RSIArm(port=0, controller_host="127.0.0.1", lost_after_s=0.05, connect_timeout_s=30, ipoc_step=4)
    arm.configure()
    intruder = Intruder(arm.port, _rsi_packets())
    k_pause = 100
    if pause == "silence":
        kw = dict(faults=FaultPlan(delay={k_pause: 0.4}))
    else:
        kw = dict(stop_at=k_pause, restart_after_s=0.4)
    # the controller's Timeout is lifted: late packets of a loaded machine are not what this test is about
    emu = EmulatorProcess(RSIEmulator, port=arm.port, seconds=1.6, timeout=10**9, **kw)
    try:
        arm.activate()
        at_silence = _drive(arm, 3.0)
        res = emu.result()
        intruder.stop()
        _check_refused(arm, intruder, at_silence, 1 if pause == "silence" else 2)
    finally:
        intruder.stop()
        arm.close()
        emu.kill()
    assert res["validation_failures"] == 0, res["failures"]


# --- the deployment: an arm beyond loopback needs controller_host ----------------------------------------------
def _deployment(arm: dict, simulation: bool = False) -> dict:
    data = tomllib.loads(CELL_WITHOUT_ZENOH + '[zenoh]\nlisten = ["tcp/127.0.0.1:0"]\n')
    data["devices"]["arm"] = arm
    if simulation:
        data["simulation"] = {"scenario": str(SCENARIO)}
        data["devices"]["ft"] = {"kind": "netft"}
    return data


def _refusal(arm: dict, simulation: bool = False, simulate=None) -> str | None:
    try:
        parse_deployment(_deployment(arm, simulation), "cell.toml", ROOT, simulate=simulate)
    except ConfigError as exc:
        return str(exc)
    return None


HOSTS = ["127.0.0.1", "127.0.0.5", "0.0.0.0", "", "::", "192.168.1.10", "localhost"]
CONTROLLERS = [None, "192.168.1.2", "127.0.0.1", "0.0.0.0", "::1", "ctl.example.com", "224.0.0.1"]
CONTROLLER_PORTS = [None, 5000, 0, 70000]


def _expected(host, controller, cport, simulation) -> str | None:
    """The key a deployment must be refused by (None: accepted), from the rules, not from the code."""
    if controller is not None and controller in ("0.0.0.0", "::1", "ctl.example.com", "224.0.0.1"):
        return "devices.arm.controller_host"
    if cport is not None and not 1 <= cport <= 65535:
        return "devices.arm.controller_port"
    if cport is not None and controller is None and not simulation:  # a simulation gives the cell's host
        return "devices.arm.controller_port"
    if simulation or controller is not None:
        return None
    return None if host in ("127.0.0.1", "127.0.0.5", "localhost") else "devices.arm.controller_host"


@settings(max_examples=150, deadline=None)
@given(st.sampled_from(["c4g", "rsi"]), st.sampled_from(HOSTS), st.sampled_from(CONTROLLERS),
       st.sampled_from(CONTROLLER_PORTS), st.booleans())
def test_the_config_accepts_and_refuses_the_right_combinations(kind, host, controller, cport, simulation):
    arm = {"kind": kind, "host": host}
    if controller is not None:
        arm["controller_host"] = controller
    if cport is not None:
        arm["controller_port"] = cport
    err = _refusal(arm, simulation)
    key = _expected(host, controller, cport, simulation)
    if key is None:
        assert err is None, err
    else:
        assert err is not None and key in err, (err, key)


@pytest.mark.parametrize("kind", ["c4g", "rsi"])
def test_a_dry_run_answers_the_simulated_cell_on_loopback(kind):
    """``--simulate`` replaces the robot's controller address with the cell's, and drops a fixed port."""
    arm = {"kind": kind, "host": "0.0.0.0", "controller_host": "192.168.1.2", "controller_port": 5000}
    dep = parse_deployment(_deployment(arm), "cell.toml", ROOT, simulate=SCENARIO)
    assert (dep.devices.arm.host, dep.devices.arm.controller_host, dep.devices.arm.controller_port) == \
           ("127.0.0.1", "127.0.0.1", None)
    assert dep.devices.arm.driver_kwargs()["controller_host"] == "127.0.0.1"
    dep = parse_deployment(_deployment({"kind": kind}, simulation=True), "cell.toml", ROOT)
    assert dep.devices.arm.controller_host == "127.0.0.1"
    robot = parse_deployment(_deployment(arm), "cell.toml", ROOT)
    assert robot.devices.arm.driver_kwargs()["controller_host"] == "192.168.1.2"
    assert robot.devices.arm.driver_kwargs()["controller_port"] == 5000


@pytest.mark.parametrize("name", ["robot-c4g", "robot-rsi"])
def test_the_shipped_robot_configs_name_their_controller(name):
    from pbvic.config.deployment import load_deployment

    arm = load_deployment(ROOT / "deploy/config" / f"{name}.toml").devices.arm
    assert arm.host == "0.0.0.0" and arm.controller_host == "192.168.1.2"


def test_an_arm_on_a_wildcard_without_controller_host_exits_2_naming_the_key(tmp_path, capsys):
    text = CELL_WITHOUT_ZENOH.replace('host = "127.0.0.1"\nport = 0', 'host = "0.0.0.0"\nport = 0', 1)
    assert text != CELL_WITHOUT_ZENOH
    path = tmp_path / "cell.toml"
    path.write_text(text + '[zenoh]\nlisten = ["tcp/127.0.0.1:0"]\n')
    rc = main(["run", "--config", str(path), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "configuration error" in err and "devices.arm.controller_host: required" in err, err
    assert "Traceback" not in err and not (tmp_path / "out").exists()
