"""``pbvic install-service [--prefix DIR]``: the systemd unit, the robot's config, the Zenoh access control
and user dictionary, and the service user, from this source tree's ``deploy/``.

Into ``/`` (root only)::

    /etc/systemd/system/pbvic.service   deploy/systemd/pbvic.service, ExecStart naming this pbvic
    /etc/pbvic/robot.toml               deploy/config/robot-c4g.toml, its access paths made local
    /etc/pbvic/zenoh-acl.json5          deploy/zenoh/access-control.json5
    /etc/pbvic/zenoh-users.txt          deploy/zenoh/users.example.txt, mode 0600 pbvic:pbvic (always kept)
    /etc/sysusers.d/pbvic.conf          the system user pbvic (created now with systemd-sysusers or useradd)

An existing file is kept unless ``--force`` (the users file always is); nothing is written through a
symbolic link (an existing one is refused), and files are created new (``O_EXCL | O_NOFOLLOW``). The code
the unit starts (its pbvic, the interpreter, this source tree's packages, and the folders above them) must
be owned by root and writable by neither group nor others, or the service user or another account could
change what runs with the unit's capabilities: refused otherwise (:func:`code_problems`; a ``--prefix``
install only warns).

then ``systemctl daemon-reload`` where systemd runs. Enabling and starting is left to the administrator
(the passwords must be set first: the service refuses the example's placeholders). With ``--prefix DIR``
the same files go under DIR with the unit's paths pointing into DIR, no user is created and nothing else
is touched (for checking an installation without root).
"""

from __future__ import annotations

import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path

from pbvic import SOURCE_ROOT

__all__ = ["InstallError", "install_service", "pbvic_command", "code_problems", "SOURCE"]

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
    for p in (path.parent, path):
        if p.is_symlink():
            raise InstallError(f"{p} is a symbolic link: refusing to write through it (remove it first)")
    if path.exists() and not replace:
        done.append(f"kept     {path} (exists; --force replaces it)")
        return False
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.exists():
        path.unlink()
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, mode)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.chmod(path, mode)  # the umask may have taken bits off
    done.append(f"wrote    {path}")
    return True


def _unsafe(path: Path) -> str | None:
    """Why ``path`` (not followed if a link) is not root's alone, else None. A sticky folder of root (/tmp)
    lets others add files but not replace root's, so it is accepted as a folder above the code."""
    st = path.lstat()
    mode = stat.S_IMODE(st.st_mode)
    if st.st_uid != 0:
        return f"{path}: owned by uid {st.st_uid}, not root"
    if mode & 0o022 and not stat.S_ISLNK(st.st_mode) and not (stat.S_ISDIR(st.st_mode) and mode & stat.S_ISVTX):
        return f"{path}: writable by group or others (mode {mode:04o})"
    return None


def code_problems(paths: list[Path]) -> list[str]:
    """What makes the code at ``paths`` changeable by another account than root: each path not owned by
    root or writable by group/others, the folders above it (to /), and a folder's whole tree."""
    seen: set[Path] = set()
    out: list[str] = []

    def check(p: Path) -> None:
        if p not in seen:
            seen.add(p)
            why = _unsafe(p)
            if why:
                out.append(why)

    for path in paths:
        path = Path(os.path.abspath(path))
        for p in (path, *path.parents):
            check(p)
        real = Path(os.path.realpath(path))
        for p in (real, *real.parents):
            check(p)
        if real.is_dir():
            for top, dirs, files in os.walk(real):
                dirs[:] = [d for d in dirs if d != "__pycache__"]
                for name in dirs + files:
                    check(Path(top) / name)
    return out


def _code_paths() -> list[Path]:
    exe = pbvic_command().split()[0]
    return [Path(exe), Path(sys.executable)] + [SOURCE / d for d in ("pbvic", "drivers", "sim_backend")]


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


def install_service(prefix: str | Path | None = None, force: bool = False) -> list[str]:
    """Install (see the module docstring); returns what was done, one line each. ``force``: replace an
    existing unit, config and ACL (never the users file, which holds the passwords)."""
    if not (SOURCE / "deploy/systemd/pbvic.service").is_file():
        raise InstallError(f"{SOURCE / 'deploy'}: not found (install-service runs from a pbvic source tree)")
    prefixed = prefix is not None
    root = Path(prefix).resolve() if prefixed else Path("/")
    if not prefixed and os.geteuid() != 0:
        raise InstallError("installing into / needs root (or give --prefix DIR to install into a folder)")
    done: list[str] = []
    unsafe = code_problems(_code_paths())
    if unsafe and not prefixed:
        raise InstallError("the code the unit would start is not root's alone (another account could change what "
                           "runs with the unit's capabilities): " + "; ".join(unsafe[:5])
                           + (f"; and {len(unsafe) - 5} more" if len(unsafe) > 5 else "")
                           + ". Install pbvic under /opt as root (chown -R root:root, chmod -R go-w)")
    for why in unsafe[:5]:
        done.append(f"WARNING  {why} (refused when installing into /)")
    etc = root / "etc/pbvic"
    _write(root / "etc/systemd/system/pbvic.service", _unit_text(root, prefixed), 0o644, force, done)
    _write(etc / "robot.toml", _robot_text(), 0o644, force, done)
    _write(etc / "zenoh-acl.json5", (SOURCE / "deploy/zenoh/access-control.json5").read_text(), 0o644, force, done)
    users = etc / "zenoh-users.txt"
    new_users = _write(users, (SOURCE / "deploy/zenoh/users.example.txt").read_text(), 0o600, False, done)
    _write(root / "etc/sysusers.d/pbvic.conf", SYSUSERS, 0o644, force, done)
    if prefixed:
        (root / "var/lib/pbvic").mkdir(parents=True, exist_ok=True)
        return done
    _create_user(root / "etc/sysusers.d/pbvic.conf", done)
    if new_users:
        shutil.chown(users, "pbvic", "pbvic")  # the service reads it; it refuses a file others may read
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
