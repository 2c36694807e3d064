"""Zenoh's TLS transport for a secured deployment: `pbvic certs make` makes a cell CA and certificates; the
supervisor's session (users + ACL, as `pbvic run` opens it) listens on tls/127.0.0.1:<free port>; a client
that trusts the cell CA connects and gets an answer, one without the CA or with another CA cannot connect;
with `tls_client_auth` a client needs a certificate of the cell CA too."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from pbvic.cli import main
from pbvic.config import ConfigError
from pbvic.config.deployment import load_deployment
from pbvic.runtime.service.certs import CertError, make_certs
from pbvic.wire.zenoh_config import free_tcp_port, tls_entries, zenoh_config

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    d = tmp_path_factory.mktemp("tls")
    make_certs(d / "cell", hosts=["localhost"], clients=["operator"])
    make_certs(d / "other", hosts=["localhost"])  # another cell's CA
    return d


def test_certs_make_writes_a_ca_and_private_keys_and_never_overwrites(tmp_path, capsys):
    d = tmp_path / "tls"
    assert main(["certs", "make", str(d), "--host", "robot", "--host", "192.168.1.10", "--client", "op"]) == 0
    out = capsys.readouterr().out
    assert "ca.pem" in out and "robot.pem" in out
    assert stat.S_IMODE(d.stat().st_mode) == 0o700
    for name in ("ca", "robot", "192.168.1.10", "op"):
        assert stat.S_IMODE((d / f"{name}.key").stat().st_mode) == 0o600
        assert (d / f"{name}.pem").read_text().startswith("-----BEGIN CERTIFICATE-----")
    ca = (d / "ca.pem").read_bytes()
    assert main(["certs", "make", str(d), "--host", "robot"]) == 2  # an existing host: refused, kept
    assert "robot.pem exists" in capsys.readouterr().err
    make_certs(d, hosts=["robot2"])  # a later host, signed by the same CA
    assert (d / "ca.pem").read_bytes() == ca
    with pytest.raises(CertError, match="expected a host name"):
        make_certs(d, hosts=["bad name"])


def _deployment(tmp: Path, certs: Path, port: int, client_auth: bool = False) -> Path:
    z = tmp / "zenoh"
    z.mkdir()
    (z / "access-control.json5").write_text((ROOT / "deploy/zenoh/access-control.json5").read_text())
    (z / "users.example.txt").write_text("operator:op-secret-1\nmonitor:mon-secret-2\n")
    os.chmod(z / "users.example.txt", 0o600)
    conf = tmp / "config"
    conf.mkdir()
    text = (ROOT / "deploy/config/robot-c4g.toml").read_text()
    old = 'listen = ["tcp/0.0.0.0:7447"]'
    assert old in text
    cell = certs / "cell"
    text = text.replace(old, f'listen = ["tls/127.0.0.1:{port}"]\ntls_certificate = "{cell}/localhost.pem"\n'
                             f'tls_private_key = "{cell}/localhost.key"\ntls_root_ca = "{cell}/ca.pem"\n'
                             + ("tls_client_auth = true\n" if client_auth else ""))
    path = conf / "robot.toml"
    path.write_text(text)
    return path


def _client(endpoint: str, **tls):
    import zenoh

    return zenoh.open(zenoh_config(connect=[endpoint], mode="client", user="operator", password="op-secret-1",
                                   connect_timeout_s=3.0, extra=tls_entries(**tls)))


def _status(session) -> list[bytes]:
    return [r.ok.payload.to_bytes() for r in session.get("pbvic/comau/cmd/status", timeout=5.0) if r.ok is not None]


@pytest.fixture
def secured(tmp_path, certs):
    from pbvic.runtime.processes.supervisor import Supervisor

    def start(client_auth=False):
        port = free_tcp_port()
        sup = Supervisor(_deployment(tmp_path, certs, port, client_auth), out_dir=tmp_path / "out")
        sup.open()  # the session as `pbvic run` opens it, with the command server (no process started)
        started.append(sup)
        return sup, f"tls/127.0.0.1:{port}"

    started = []
    yield start
    for sup in started:
        sup.stop()


def test_a_client_with_the_cell_ca_gets_an_answer_over_tls_and_others_cannot_connect(secured, certs, capsys):
    import zenoh

    sup, endpoint = secured()
    assert sup.dep.zenoh.warnings() == []  # nothing leaves the host in plain text
    assert sup.endpoint.startswith("tcp/127.0.0.1:")  # the children: a plain loopback listener of their own
    with _client(endpoint, root_ca=str(certs / "cell/ca.pem")) as s:
        assert b'"unconfigured"' in b"".join(_status(s))
    for tls in ({"root_ca": str(certs / "other/ca.pem")}, {}):  # another cell's CA; the public roots
        with pytest.raises(zenoh.ZError):
            _client(endpoint, **tls)
    # pbvic ctl with the CA; without it, it cannot connect
    pw = certs / "op.pw"
    if not pw.exists():
        pw.write_text("op-secret-1\n")
        os.chmod(pw, 0o600)
    argv = ["ctl", "status", "--connect", endpoint, "--robot", "comau", "--user", "operator", "--password-file",
            str(pw), "--timeout", "10"]
    assert main(argv + ["--tls-ca", str(certs / "cell/ca.pem")]) == 0
    assert "unconfigured" in capsys.readouterr().out
    assert main(argv + ["--tls-ca", str(certs / "other/ca.pem")]) != 0
    assert main(argv) == 2 and "--tls-ca" in capsys.readouterr().err
    # the users still apply over TLS: a wrong password is refused
    with pytest.raises(zenoh.ZError):
        zenoh.open(zenoh_config(connect=[endpoint], mode="client", user="operator", password="wrong",
                                connect_timeout_s=3.0, extra=tls_entries(root_ca=str(certs / "cell/ca.pem"))))


def test_with_client_auth_a_client_needs_a_certificate_of_the_cell(secured, certs):
    import zenoh

    _, endpoint = secured(client_auth=True)
    cell, other = certs / "cell", certs / "other"
    with pytest.raises(zenoh.ZError):
        _client(endpoint, root_ca=str(cell / "ca.pem"))  # no client certificate
    with pytest.raises(zenoh.ZError):  # a certificate of another CA
        _client(endpoint, root_ca=str(cell / "ca.pem"), certificate=str(other / "localhost.pem"),
                private_key=str(other / "localhost.key"), client_auth=True)
    with _client(endpoint, root_ca=str(cell / "ca.pem"), certificate=str(cell / "operator.pem"),
                 private_key=str(cell / "operator.key"), client_auth=True) as s:
        assert b'"unconfigured"' in b"".join(_status(s))


@pytest.mark.parametrize("extra, message", [
    ('listen = ["tls/127.0.0.1:7447"]\n', "tls/ listen endpoint needs tls_certificate"),
    ('tls_certificate = "c.pem"\n', "tls_certificate and tls_private_key: give both"),
    ('connect = ["tls/127.0.0.1:7447"]\n', "tls/ connect endpoint needs tls_root_ca"),
    ('tls_client_auth = true\n', "tls_client_auth needs tls_root_ca"),
])
def test_tls_keys_that_do_not_fit_are_refused_naming_them(tmp_path, extra, message):
    text = (ROOT / "deploy/config/sim-realtime.toml").read_text()
    old = 'listen = ["tcp/127.0.0.1:7447"]'
    assert old in text
    text = text.replace(old, extra if extra.startswith("listen") else old + "\n" + extra)
    text = text.replace("../../pbvic/scenarios/paper.toml", str(ROOT / "pbvic/scenarios/paper.toml"))
    p = tmp_path / "sim.toml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=f"zenoh.*{message}"):
        load_deployment(p)


def test_a_tls_key_others_may_read_is_refused_at_start(tmp_path, certs):
    from pbvic.runtime.processes.supervisor import Supervisor

    key = tmp_path / "server.key"
    key.write_bytes((certs / "cell/localhost.key").read_bytes())
    os.chmod(key, 0o644)
    path = _deployment(tmp_path, certs, free_tcp_port())
    path.write_text(path.read_text().replace(f'"{certs}/cell/localhost.key"', f'"{key}"'))
    with pytest.raises(ConfigError, match=rf"zenoh.tls_private_key: {key}: readable by group or others.*chmod 600"):
        Supervisor(path, out_dir=tmp_path / "out")
