"""The systemd unit and `pbvic install-service --prefix DIR`: what is installed where, the paths pointing into
the prefix, files an administrator edited kept on a second install, and `systemd-analyze verify` printing
nothing for the installed unit (it exits 0 even on unknown keys and bad values, so the output is what is
asserted; RUNTIME.md §3)."""

from __future__ import annotations

import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from pbvic.config.access import read_acl, read_users
from pbvic.config.deployment import load_deployment
from pbvic.runtime.service import install as inst

ROOT = Path(__file__).resolve().parents[1]
UNIT = ROOT / "deploy/systemd/pbvic.service"

ANALYZE = shutil.which("systemd-analyze")
needs_analyze = pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze is not installed here (Debian: package "
                                                           "systemd; .ci/run installs it)")


def _unit(path: Path) -> dict:
    """The unit's [Service] keys; keys given more than once keep every value, in order."""
    values: dict[str, list[str]] = {}
    for line in path.read_text().splitlines():
        line = line.strip()
        if line and not line.startswith(("#", "[")) and "=" in line:
            k, _, v = line.partition("=")
            values.setdefault(k, []).append(v)
    return values


def _install(prefix: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pbvic.cli", "install-service", "--prefix", str(prefix), *extra],
                          capture_output=True, text=True, timeout=120, cwd=ROOT)


def test_the_shipped_unit_is_a_notify_service_with_a_watchdog_real_time_limits_and_a_sandbox():
    u = _unit(UNIT)
    one = {k: v[-1] for k, v in u.items()}
    assert one["Type"] == "notify" and one["NotifyAccess"] == "main" and one["WatchdogSec"] == "2s"
    assert one["Restart"] == "on-failure" and one["RestartPreventExitStatus"] == "2" and one["KillMode"] == "mixed"
    assert one["ExecStart"] == "/usr/local/bin/pbvic run --config /etc/pbvic/robot.toml --out /var/lib/pbvic"
    assert one["User"] == "pbvic" and one["NoNewPrivileges"] == "yes"
    assert set(one["AmbientCapabilities"].split()) == set(NEEDED_CAPS)  # each shown needed below
    assert one["CapabilityBoundingSet"] == one["AmbientCapabilities"]
    assert one["LimitCORE"] == "0"  # a core dump would hold the passwords
    assert one["MemoryMax"].endswith("M") and 1024 <= int(one["MemoryMax"][:-1]) <= 8192 and one["MemorySwapMax"] == "0"
    assert u["IPAddressDeny"] == ["any"] and u["IPAddressAllow"][0] == "localhost" and len(u["IPAddressAllow"]) >= 2
    assert int(one["LimitRTPRIO"]) >= 80 and one["LimitMEMLOCK"] == "infinity" and one["CPUAffinity"]
    assert one["ProtectSystem"] == "strict" and one["StateDirectory"] == "pbvic"
    assert "RestrictRealtime" not in u  # it would refuse SCHED_FIFO
    assert "CPUSchedulingPolicy" not in u  # every thread would inherit it; the control thread raises itself
    assert u["SystemCallFilter"] == ["@system-service", "~@privileged"]


def test_install_service_into_a_prefix(tmp_path):
    prefix = tmp_path / "root"
    r = _install(prefix)
    assert r.returncode == 0, r.stderr
    unit = prefix / "etc/systemd/system/pbvic.service"
    etc = prefix / "etc/pbvic"
    for path, mode in ((unit, 0o644), (etc / "robot.toml", 0o644), (etc / "zenoh-acl.json5", 0o644),
                       (etc / "zenoh-users.txt", 0o600), (prefix / "etc/sysusers.d/pbvic.conf", 0o644)):
        assert path.is_file(), path
        assert stat.S_IMODE(path.stat().st_mode) == mode, (path, oct(path.stat().st_mode))
        assert f"wrote    {path}" in r.stdout
    # the unit starts the pbvic that installed it, on the prefix's config, writing into the prefix
    exec_start = _unit(unit)["ExecStart"][-1].split()
    assert Path(exec_start[0]).is_file() and os.access(exec_start[0], os.X_OK)
    assert exec_start[1:] == ["run", "--config", str(etc / "robot.toml"), "--out", str(prefix / "var/lib/pbvic")]
    assert (prefix / "var/lib/pbvic").is_dir()
    # the config finds its access files beside it; the users are the example's, refused until set
    dep = load_deployment(etc / "robot.toml")
    assert dep.zenoh.acl_file == str(etc / "zenoh-acl.json5") and dep.zenoh.users_file == str(etc / "zenoh-users.txt")
    assert dep.lifecycle.mode == "service" and dep.lifecycle.start_state == "inactive"
    assert read_acl(dep.zenoh.acl_file)["default_permission"] == "deny"
    assert all(p.startswith("CHANGE-ME") for p in read_users(dep.zenoh.users_file).values())
    assert (prefix / "etc/sysusers.d/pbvic.conf").read_text().startswith("u pbvic ")
    # a second install keeps what the administrator edited, the unit too; --force replaces all but the users
    (etc / "zenoh-users.txt").write_text("operator:real\n")
    (etc / "robot.toml").write_text((etc / "robot.toml").read_text().replace('robot = "comau"', 'robot = "cell7"'))
    unit.write_text("edited")
    r2 = _install(prefix)
    assert r2.returncode == 0, r2.stderr
    assert (etc / "zenoh-users.txt").read_text() == "operator:real\n" and f"kept     {etc / 'robot.toml'}" in r2.stdout
    assert load_deployment(etc / "robot.toml").robot == "cell7"
    assert unit.read_text() == "edited" and f"kept     {unit}" in r2.stdout
    r3 = _install(prefix, "--force")
    assert r3.returncode == 0, r3.stderr
    assert unit.read_text().startswith("# pbvic on the robot PC") and load_deployment(etc / "robot.toml").robot == "comau"
    assert (etc / "zenoh-users.txt").read_text() == "operator:real\n"


def test_install_service_never_writes_through_a_symbolic_link(tmp_path):
    prefix = tmp_path / "root"
    (prefix / "etc/systemd/system").mkdir(parents=True)
    victim = tmp_path / "victim"
    victim.write_text("untouched\n")
    (prefix / "etc/systemd/system/pbvic.service").symlink_to(victim)
    for extra in ((), ("--force",)):
        r = _install(prefix, *extra)
        assert r.returncode == 2 and "is a symbolic link: refusing to write through it" in r.stderr, r.stderr
        assert victim.read_text() == "untouched\n"
    # a linked folder is refused too
    (prefix / "etc/systemd/system/pbvic.service").unlink()
    (tmp_path / "elsewhere").mkdir()
    (prefix / "etc/pbvic").symlink_to(tmp_path / "elsewhere")
    r = _install(prefix)
    assert r.returncode == 2 and f"{prefix / 'etc/pbvic'} is a symbolic link" in r.stderr, r.stderr
    assert list((tmp_path / "elsewhere").iterdir()) == []


def _code_tree(tmp_path: Path) -> Path:
    code = tmp_path / "opt/pbvic"
    (code / "pbvic/runtime").mkdir(parents=True)
    (code / "pbvic/runtime/supervisor.py").write_text("x = 1\n")
    for p in (tmp_path / "opt", code, code / "pbvic", code / "pbvic/runtime"):
        os.chmod(p, 0o755)
    os.chmod(code / "pbvic/runtime/supervisor.py", 0o644)
    return code


@pytest.mark.skipif(os.geteuid() != 0, reason="the files of a root-owned tree need root to make")
def test_the_code_the_unit_starts_must_be_roots_alone(tmp_path, monkeypatch):
    code = _code_tree(tmp_path)
    assert inst.code_problems([code / "pbvic"]) == []
    target = code / "pbvic/runtime/supervisor.py"
    os.chmod(target, 0o664)  # the group could change what runs with the unit's capabilities
    assert inst.code_problems([code / "pbvic"]) == [f"{target}: writable by group or others (mode 0664)"]
    os.chmod(target, 0o644)
    os.chown(code / "pbvic/runtime", 65534, 65534)  # a folder of another account (it may replace the files)
    assert inst.code_problems([code / "pbvic"]) == [f"{code / 'pbvic/runtime'}: owned by uid 65534, not root"]
    os.chmod(code, 0o777)  # a folder above the code
    assert f"{code}: writable by group or others (mode 0777)" in inst.code_problems([code / "pbvic"])
    # installing into / is refused before anything is written
    monkeypatch.setattr(inst, "_code_paths", lambda: [code / "pbvic"])
    monkeypatch.setattr(inst, "_write", lambda *a: pytest.fail("wrote a file"))
    with pytest.raises(inst.InstallError, match=r"not root's alone.*owned by uid 65534.*chown -R root:root"):
        inst.install_service(None)
    # into a prefix it says so
    monkeypatch.undo()
    monkeypatch.setattr(inst, "_code_paths", lambda: [code / "pbvic"])
    done = inst.install_service(tmp_path / "prefix")
    assert any(line.startswith("WARNING") and "owned by uid 65534" in line for line in done)


#: the capabilities the unit keeps, and what each is for
NEEDED_CAPS = {"CAP_SYS_NICE": "fifo", "CAP_IPC_LOCK": "mlockall", "CAP_NET_BIND_SERVICE": "bind"}
_PROBE = """
import ctypes, ctypes.util, os, socket
out = {}
try:
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(80)); out["fifo"] = "ok"
except OSError as e:
    out["fifo"] = e.errno
libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
out["mlockall"] = "ok" if libc.mlockall(3) == 0 else ctypes.get_errno()  # MCL_CURRENT | MCL_FUTURE
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
try:
    s.bind(("127.0.0.1", 1000)); out["bind"] = "ok"  # the C4G Open port
except OSError as e:
    out["bind"] = e.errno
print(out)
"""


@pytest.mark.skipif(os.geteuid() != 0, reason="dropping to another user with chosen capabilities needs root")
def test_each_capability_the_unit_keeps_is_needed_and_enough():
    """As uid nobody under this machine's limits (RLIMIT_RTPRIO 0, RLIMIT_MEMLOCK 8 MiB, ports below 1024
    privileged), with no capability each use is refused, and each capability alone allows its use."""
    import ast

    setpriv = shutil.which("setpriv")
    assert setpriv, "setpriv (util-linux) is needed"
    def run(cap: str | None) -> dict:
        caps = [f"--inh-caps=+{cap}", f"--ambient-caps=+{cap}"] if cap else []
        r = subprocess.run([setpriv, "--reuid=65534", "--regid=65534", "--clear-groups", *caps, sys.executable,
                            "-c", _PROBE], capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        return ast.literal_eval(r.stdout.strip())

    assert run(None) == {"fifo": 1, "mlockall": 12, "bind": 13}  # EPERM, ENOMEM, EACCES
    for cap, use in NEEDED_CAPS.items():
        got = run(cap.removeprefix("CAP_").lower())
        assert got[use] == "ok" and all(v != "ok" for k, v in got.items() if k != use), (cap, got)


def test_the_unit_allows_the_addresses_of_the_shipped_cells():
    """Every IP address a shipped robot config names (its devices, its Zenoh endpoints) is inside the unit's
    IPAddressAllow, so IPAddressDeny=any does not cut the cell off."""
    import ipaddress
    import re

    allow = [ipaddress.ip_network("127.0.0.0/8"), ipaddress.ip_network("::1/128")]
    allow += [ipaddress.ip_network(a) for v in _unit(UNIT)["IPAddressAllow"] for a in v.split() if a != "localhost"]
    seen = 0
    for name in ("robot-c4g", "robot-rsi"):  # the RSI cell's F/T is on CAN: it may name none
        text = (ROOT / f"deploy/config/{name}.toml").read_text()
        addresses = {ipaddress.ip_address(a) for a in re.findall(r"\b\d+\.\d+\.\d+\.\d+\b", text)}
        addresses -= {ipaddress.ip_address("0.0.0.0")}
        seen += len(addresses)
        for a in addresses:
            assert any(a in n for n in allow), f"{name}: {a} is outside IPAddressAllow"
    assert seen  # the C4G cell's F/T sensor at least


@needs_analyze
def test_systemd_analyze_verify_prints_nothing_for_the_installed_unit(tmp_path):
    assert _install(tmp_path).returncode == 0
    unit = tmp_path / "etc/systemd/system/pbvic.service"
    r = subprocess.run([ANALYZE, "verify", str(unit)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout == "" and r.stderr == "", (r.stdout, r.stderr)
    # the check is real: a bad value in the same unit is reported (and exits 0, hence the assertion on output)
    broken = tmp_path / "pbvic-broken.service"
    broken.write_text(unit.read_text().replace("WatchdogSec=2s", "WatchdogSec=soon\nRestrictRealtim=yes"))
    r = subprocess.run([ANALYZE, "verify", str(broken)], capture_output=True, text=True, timeout=120)
    assert "Failed to parse sec value" in r.stderr and "Unknown key 'RestrictRealtim'" in r.stderr, r.stderr


@needs_analyze
def test_the_sandbox_exposure_stays_low(tmp_path):
    assert _install(tmp_path).returncode == 0
    r = subprocess.run([ANALYZE, "security", "--offline=yes", str(tmp_path / "etc/systemd/system/pbvic.service")],
                       capture_output=True, text=True, timeout=120)
    line = [ln for ln in (r.stdout + r.stderr).splitlines() if "Overall exposure level" in ln]
    assert line, r.stdout[-2000:]
    exposure = float(line[0].split(":")[1].split()[0])
    print(f"\nsystemd-analyze security: {line[0].strip()}")
    assert exposure <= 3.0, line[0]


def test_installing_into_the_root_needs_root(monkeypatch):
    monkeypatch.setattr(inst.os, "geteuid", lambda: 1000)
    with pytest.raises(inst.InstallError, match="needs root"):
        inst.install_service(None)


def test_the_robot_config_has_the_access_lines_install_makes_local():
    text = (ROOT / "deploy/config/robot-c4g.toml").read_text()
    for old in inst._ACCESS_PATHS:
        assert old in text
