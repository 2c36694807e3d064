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


def _install(prefix: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pbvic.cli", "install-service", "--prefix", str(prefix)],
                          capture_output=True, text=True, timeout=120, cwd=ROOT)


def test_the_shipped_unit_is_a_notify_service_with_a_watchdog_real_time_limits_and_a_sandbox():
    u = _unit(UNIT)
    one = {k: v[-1] for k, v in u.items()}
    assert one["Type"] == "notify" and one["NotifyAccess"] == "main" and one["WatchdogSec"] == "2s"
    assert one["Restart"] == "on-failure" and one["RestartPreventExitStatus"] == "2" and one["KillMode"] == "mixed"
    assert one["ExecStart"] == "/usr/local/bin/pbvic run --config /etc/pbvic/robot.toml --out /var/lib/pbvic"
    assert one["User"] == "pbvic" and one["NoNewPrivileges"] == "yes"
    assert set(one["AmbientCapabilities"].split()) == {"CAP_SYS_NICE", "CAP_IPC_LOCK", "CAP_NET_BIND_SERVICE"}
    assert one["CapabilityBoundingSet"] == one["AmbientCapabilities"]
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
                       (etc / "zenoh-users.txt", 0o640), (prefix / "etc/sysusers.d/pbvic.conf", 0o644)):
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
    # a second install keeps what the administrator edited, and replaces the unit
    (etc / "zenoh-users.txt").write_text("operator:real\n")
    (etc / "robot.toml").write_text((etc / "robot.toml").read_text().replace('robot = "comau"', 'robot = "cell7"'))
    unit.write_text("stale")
    r2 = _install(prefix)
    assert r2.returncode == 0, r2.stderr
    assert (etc / "zenoh-users.txt").read_text() == "operator:real\n" and f"kept     {etc / 'robot.toml'}" in r2.stdout
    assert load_deployment(etc / "robot.toml").robot == "cell7"
    assert unit.read_text().startswith("# pbvic on the robot PC")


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
