"""Files holding secrets: a users file, a password file or a TLS key that group or others may read is refused
(naming the file and `chmod 600`), at every place that uses one; the supervisor's runtime users file is a new
file (O_EXCL | O_NOFOLLOW) in a directory that is this user's own; a deployment that listens beyond loopback
without users_file and acl_file is refused unless `[zenoh] insecure = true`, which is then said at start."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from pbvic.cli import main
from pbvic.config import ConfigError
from pbvic.config.access import read_users
from pbvic.config.deployment import load_deployment, read_password
from pbvic.config.secret_files import check_own_dir, check_private_file, write_private

ROOT = Path(__file__).resolve().parents[1]
ACL = (ROOT / "deploy/zenoh/access-control.json5").read_text()


@pytest.mark.parametrize("mode", [0o640, 0o604, 0o644, 0o660, 0o602])
def test_a_users_or_password_file_others_may_read_is_refused_naming_it_and_the_fix(tmp_path, mode):
    users, pw = tmp_path / "users.txt", tmp_path / "op.pw"
    users.write_text("operator:secret-1\n")
    pw.write_text("secret-1\n")
    for path, read in ((users, read_users), (pw, read_password)):
        os.chmod(path, mode)
        with pytest.raises(ValueError, match=rf"{path}: readable by group or others \(mode 0{mode:o}\).*chmod 600 {path}"):
            read(path)
        os.chmod(path, 0o600)
        assert read(path)  # the same file, private


def test_private_files_of_this_user_are_read(tmp_path):
    p = tmp_path / "k"
    p.write_text("x\n")
    for mode in (0o600, 0o400):
        os.chmod(p, mode)
        check_private_file(p)
    with pytest.raises(ValueError, match="cannot read"):
        check_private_file(tmp_path / "none")


def test_a_client_tool_refuses_a_password_file_others_may_read(tmp_path, capsys):
    pw = tmp_path / "op.pw"
    pw.write_text("secret\n")
    os.chmod(pw, 0o644)
    rc = main(["ctl", "status", "--connect", "tcp/127.0.0.1:9", "--robot", "r", "--user", "operator",
               "--password-file", str(pw), "--timeout", "1"])
    err = capsys.readouterr().err
    assert rc == 2 and "--password-file" in err and "chmod 600" in err and "Traceback" not in err, err


def test_the_runtime_secret_is_a_new_private_file_never_written_through_a_link(tmp_path):
    d = tmp_path / "run"
    d.mkdir(mode=0o700)
    target = tmp_path / "victim"
    target.write_text("untouched\n")
    link = d / "zenoh-users"
    link.symlink_to(target)  # a leftover link: removed, never followed
    write_private(link, "pbvic:pw\n")
    assert not link.is_symlink() and link.read_text() == "pbvic:pw\n" and target.read_text() == "untouched\n"
    assert stat.S_IMODE(link.stat().st_mode) == 0o600
    write_private(link, "pbvic:pw2\n")  # a stale file of a crashed run: replaced by a new one
    assert link.read_text() == "pbvic:pw2\n"


@pytest.mark.parametrize("mode", [0o770, 0o702, 0o777])
def test_the_runtime_secret_needs_a_directory_no_one_else_may_write(tmp_path, mode):
    d = tmp_path / "run"
    d.mkdir()
    os.chmod(d, mode)
    with pytest.raises(ValueError, match=f"writable by group or others.*chmod go-w {d}"):
        write_private(d / "zenoh-users", "x")
    assert not (d / "zenoh-users").exists()


def test_the_runtime_directory_must_be_a_real_directory_of_this_user(tmp_path, monkeypatch):
    real = tmp_path / "real"
    real.mkdir(mode=0o700)
    (tmp_path / "link").symlink_to(real)
    with pytest.raises(ValueError, match="not a directory"):
        check_own_dir(tmp_path / "link")
    check_own_dir(real)
    monkeypatch.setattr(os, "geteuid", lambda: os.stat(real).st_uid + 1)  # as another user would see it
    with pytest.raises(ValueError, match="not the service's own directory"):
        check_own_dir(real)


def test_the_supervisor_refuses_a_runtime_directory_others_may_write(tmp_path, monkeypatch):
    from pbvic.runtime.processes.supervisor import Supervisor

    run = tmp_path / "rt"
    run.mkdir()
    os.chmod(run, 0o777)
    monkeypatch.setenv("RUNTIME_DIRECTORY", str(run))
    sup = Supervisor.__new__(Supervisor)  # only its identity writer, on a directory another account may write
    sup._runtime_dir, sup._own_runtime_dir = None, False
    with pytest.raises(ConfigError, match="RUNTIME_DIRECTORY.*writable by group or others"):
        sup._write_identities({"operator": "x"})
    assert list(run.iterdir()) == []


@pytest.fixture
def robot_dir(tmp_path):
    """The shipped C4G config beside private copies of its access files."""
    z = tmp_path / "zenoh"
    z.mkdir()
    (z / "access-control.json5").write_text(ACL)
    (z / "users.example.txt").write_text("operator:op-1\nmonitor:mon-2\n")
    os.chmod(z / "users.example.txt", 0o600)
    c = tmp_path / "config"
    c.mkdir()
    return c


def _robot(conf: Path, *replace: tuple[str, str]) -> Path:
    text = (ROOT / "deploy/config/robot-c4g.toml").read_text()
    for old, new in replace:
        assert old in text, old
        text = text.replace(old, new)
    p = conf / "robot.toml"
    p.write_text(text)
    return p


ACL_LINE = 'acl_file = "../zenoh/access-control.json5"   # what the operator and the monitor may do\n'
USERS_LINE = 'users_file = "../zenoh/users.example.txt"    # who may connect (user:password)\n'


@pytest.mark.parametrize("drop, named", [(ACL_LINE, "leaves this host without access control: give acl_file"),
                                         (USERS_LINE, "acl_file needs users_file"),
                                         (ACL_LINE + USERS_LINE,
                                          "leaves this host without access control: give users_file and acl_file")])
def test_a_listener_beyond_loopback_without_access_control_is_refused_naming_the_keys(robot_dir, drop, named,
                                                                                      capsys):
    path = _robot(robot_dir, *((line, "") for line in drop.splitlines(keepends=True)))
    with pytest.raises(ConfigError, match=rf"zenoh.*{named}"):
        load_deployment(path)
    rc = main(["run", "--config", str(path), "--out", str(robot_dir / "out")])  # refused before anything starts
    err = capsys.readouterr().err
    assert rc == 2 and named in err and "Traceback" not in err, err


def test_users_without_an_acl_are_refused_also_on_loopback(robot_dir):
    path = _robot(robot_dir, (ACL_LINE, ""), ('listen = ["tcp/0.0.0.0:7447"]', 'listen = ["tcp/127.0.0.1:7447"]'))
    with pytest.raises(ConfigError, match="users_file needs acl_file"):
        load_deployment(path)


def test_insecure_must_be_explicit_and_is_said_at_every_start(robot_dir):
    path = _robot(robot_dir, (ACL_LINE, "insecure = true\n"), (USERS_LINE, ""))
    z = load_deployment(path).zenoh
    assert z.insecure and z.acl_file is None
    warnings = z.warnings()
    assert any("zenoh.insecure = true: no access control, no authentication on tcp/0.0.0.0:7447" in w
               for w in warnings), warnings
    assert any("unencrypted" in w for w in warnings)


def test_the_shipped_configs_validate_and_say_what_they_leave_open():
    for name in ("robot-c4g", "robot-rsi", "sim-realtime", "sim-realtime-features"):
        z = load_deployment(ROOT / f"deploy/config/{name}.toml").zenoh
        assert not z.insecure
        if name.startswith("robot"):
            assert z.users_file and z.acl_file and z.remote_listeners() == ["tcp/0.0.0.0:7447"]
            assert z.warnings() and "unencrypted" in z.warnings()[0]  # plain tcp off the host: said at start
        else:
            assert z.warnings() == []
