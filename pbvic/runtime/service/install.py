"""``pbvic install-service [--prefix DIR]``: the systemd unit, the robot's config, the Zenoh access control
and user dictionary, and the service user, from this source tree's ``deploy/``.

Into ``/`` (root only)::

    /etc/systemd/system/pbvic.service   deploy/systemd/pbvic.service, ExecStart naming this pbvic (replaced)
    /etc/pbvic/robot.toml               deploy/config/robot-c4g.toml, its access paths made local (kept if present)
    /etc/pbvic/zenoh-acl.json5          deploy/zenoh/access-control.json5 (kept if present)
    /etc/pbvic/zenoh-users.txt          deploy/zenoh/users.example.txt, mode 0640 root:pbvic (kept if present)
    /etc/sysusers.d/pbvic.conf          the system user pbvic (created now with systemd-sysusers or useradd)

then ``systemctl daemon-reload`` where systemd runs. Enabling and starting is left to the administrator
(the passwords must be set first: the service refuses the example's placeholders). With ``--prefix DIR``
the same files go under DIR with the unit's paths pointing into DIR, no user is created and nothing else
is touched (for checking an installation without root).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

from pbvic import SOURCE_ROOT

__all__ = ["InstallError", "install_service", "pbvic_command", "SOURCE"]

SOURCE = SOURCE_ROOT
_UNIT_EXE = "/usr/local/bin/pbvic"
_ACCESS_PATHS = {'acl_file = "../zenoh/access-control.json5"': 'acl_file = "zenoh-acl.json5"',
                 'users_file = "../zenoh/users.example.txt"': 'users_file = "zenoh-users.txt"'}
SYSUSERS = 'u pbvic - "pbvic robot service" /var/lib/pbvic\n'


class InstallError(RuntimeError):
    """The installation cannot be done as asked; the message says why."""


def pbvic_command() -> str:
    """How systemd starts this installation's pbvic: its console script, else this interpreter with -m."""
    script = Path(sys.executable).with_name("pbvic")
    if script.is_file() and os.access(script, os.X_OK):
        return str(script)
    return f"{sys.executable} -m pbvic.cli"


def _write(path: Path, text: str, mode: int, replace: bool, done: list[str]) -> bool:
    if path.exists() and not replace:
        done.append(f"kept     {path} (exists)")
        return False
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    os.chmod(path, mode)
    done.append(f"wrote    {path}")
    return True


def _unit_text(root: Path, prefixed: bool) -> str:
    text = (SOURCE / "deploy/systemd/pbvic.service").read_text()
    if _UNIT_EXE not in text:
        raise InstallError(f"deploy/systemd/pbvic.service: no ExecStart with {_UNIT_EXE} to point at this pbvic")
    text = text.replace(_UNIT_EXE, pbvic_command())
    text = text.replace("Documentation=file:/opt/pbvic/README.md", f"Documentation=file:{SOURCE / 'README.md'}")
    if prefixed:
        for d in ("/etc/pbvic", "/var/lib/pbvic"):
            text = text.replace(f" {d}", f" {root}{d}")
    return text


def _robot_text() -> str:
    text = (SOURCE / "deploy/config/robot-c4g.toml").read_text()
    for old, new in _ACCESS_PATHS.items():
        if old not in text:
            raise InstallError(f"deploy/config/robot-c4g.toml: expected the line {old!r} to make local")
        text = text.replace(old, new)
    return text


def install_service(prefix: str | Path | None = None) -> list[str]:
    """Install (see the module docstring); returns what was done, one line each."""
    if not (SOURCE / "deploy/systemd/pbvic.service").is_file():
        raise InstallError(f"{SOURCE / 'deploy'}: not found (install-service runs from a pbvic source tree)")
    prefixed = prefix is not None
    root = Path(prefix).resolve() if prefixed else Path("/")
    if not prefixed and os.geteuid() != 0:
        raise InstallError("installing into / needs root (or give --prefix DIR to install into a folder)")
    done: list[str] = []
    etc = root / "etc/pbvic"
    _write(root / "etc/systemd/system/pbvic.service", _unit_text(root, prefixed), 0o644, True, done)
    _write(etc / "robot.toml", _robot_text(), 0o644, False, done)
    _write(etc / "zenoh-acl.json5", (SOURCE / "deploy/zenoh/access-control.json5").read_text(), 0o644, False, done)
    users = etc / "zenoh-users.txt"
    new_users = _write(users, (SOURCE / "deploy/zenoh/users.example.txt").read_text(), 0o640, False, done)
    _write(root / "etc/sysusers.d/pbvic.conf", SYSUSERS, 0o644, True, done)
    if prefixed:
        (root / "var/lib/pbvic").mkdir(parents=True, exist_ok=True)
        return done
    _create_user(root / "etc/sysusers.d/pbvic.conf", done)
    if new_users:
        shutil.chown(users, "root", "pbvic")
    if Path("/run/systemd/system").is_dir():
        subprocess.run(["systemctl", "daemon-reload"], check=False)
        done.append("ran      systemctl daemon-reload")
    if str(SOURCE).startswith(("/home/", "/root/")):
        done.append(f"WARNING  {SOURCE} is under /home or /root, which the unit hides (ProtectHome=yes): "
                    "install the source tree under /opt")
    done.append("next: set the passwords in /etc/pbvic/zenoh-users.txt, edit /etc/pbvic/robot.toml, then "
                "systemctl enable --now pbvic")
    return done


def _create_user(conf: Path, done: list[str]) -> None:
    if subprocess.run(["getent", "passwd", "pbvic"], capture_output=True).returncode == 0:
        done.append("kept     user pbvic (exists)")
        return
    if shutil.which("systemd-sysusers"):
        cmd = ["systemd-sysusers", str(conf)]
    else:
        cmd = ["useradd", "--system", "--user-group", "--home-dir", "/var/lib/pbvic", "--no-create-home",
               "--shell", "/usr/sbin/nologin", "pbvic"]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise InstallError(f"creating the user pbvic ({' '.join(cmd)}) failed: {r.stderr.strip()}")
    done.append(f"created  user pbvic ({cmd[0]})")
