"""A throw-away Ray cluster on this machine for the tests, on the loopback interface only.

``start_local_ray(tmpdir)`` starts a head node (``ray start --head``, 2 CPUs, no dashboard, no usage
statistics) and returns its GCS address and a function that stops it: the head's processes only (the process
group ``ray start`` was started in), never the machine's other Ray clusters as ``ray stop`` would.

Importing this module sets, for this process and the children it starts, what a driver of that cluster needs,
before Ray is imported (Ray reads RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER at import): import it before ``ray``.

* ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``: Ray replaces a loopback address (``--node-ip-address=127.0.0.1``,
  ``ray.init(address="127.0.0.1:PORT")``) by the machine's network address unless told that the cluster is
  single-machine; told so, the head binds and the driver connects to 127.0.0.1 alone.
* ``RAY_AUTH_TOKEN``: Ray 2.61 starts clusters with token authentication; the head and every driver of this
  process (and the children given ``os.environ``) share one random token, ``~/.ray`` is left alone.
* ``RAY_USAGE_STATS_ENABLED=0``.
"""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
os.environ.setdefault("RAY_AUTH_TOKEN", secrets.token_hex(32))

#: the venv's ``ray`` command, beside its interpreter
RAY = Path(sys.executable).with_name("ray")

# the longest AF_UNIX path Ray makes under its temp dir: /session_<date>_<time>_<us>_<pid>/sockets/plasma_store
_SOCKET_SUFFIX = 66
_AF_UNIX_MAX = 107


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on (now)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_local_ray(tmpdir, num_cpus: int = 2, timeout_s: float = 120.0):
    """Start a Ray head on 127.0.0.1 with its files under ``tmpdir`` (or a short folder in /tmp when
    ``tmpdir`` is too long for Ray's sockets) and return ``(address, stop)``: ``"127.0.0.1:PORT"`` and a
    callable that ends its processes (idempotent)."""
    consts = sys.modules.get("ray._private.ray_constants")
    if consts is not None and consts.ENABLE_RAY_CLUSTER:
        raise RuntimeError("ray was imported before tests/ray_cluster.py: this process's driver would not "
                           "connect over loopback; import ray_cluster first")
    tmpdir = Path(tmpdir)
    tmpdir.mkdir(parents=True, exist_ok=True)
    # a folder of its own (a name of the caller's, such as tmpdir/"ray", stays free), short enough for the sockets
    own_temp = len(str(tmpdir)) + len("/ray-12345678") + _SOCKET_SUFFIX > _AF_UNIX_MAX
    temp = Path(tempfile.mkdtemp(prefix="ray-", dir="/tmp" if own_temp else tmpdir))
    port = free_port()
    log = tmpdir / "ray_start.log"  # kept after stop: what the head printed
    cmd = [str(RAY), "start", "--head", "--node-ip-address=127.0.0.1", f"--port={port}", f"--num-cpus={num_cpus}",
           "--include-dashboard=false", "--disable-usage-stats", f"--temp-dir={temp}"]
    with log.open("wb") as out:
        # a session of its own: every process of the head (GCS, raylet, workers) is in its process group
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True)
    pgid = proc.pid
    stopped = False

    def stop() -> None:
        nonlocal stopped
        if stopped:
            return
        stopped = True
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        _end_group(pgid)
        if own_temp:
            shutil.rmtree(temp, ignore_errors=True)

    try:
        rc = proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        rc = None
    if rc != 0:
        stop()
        tail = log.read_text(errors="replace")[-3000:]
        raise RuntimeError(f"ray start --head did not start (exit {rc}): {' '.join(cmd)}\n{tail}")
    return f"127.0.0.1:{port}", stop


def _group_members(pgid: int) -> list[int]:
    """The live (not zombie) processes of process group ``pgid``."""
    pids = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat", encoding="utf-8", errors="replace") as f:
                fields = f.read().rsplit(")", 1)[1].split()  # after the command's name, which may hold spaces
        except (OSError, IndexError):
            continue
        if fields[0] != "Z" and int(fields[2]) == pgid:
            pids.append(int(entry))
    return pids


def _end_group(pgid: int, grace_s: float = 3.0) -> None:
    """SIGTERM the group, SIGKILL whatever is left after ``grace_s`` (Ray's GCS can take longer to go)."""
    for sig, wait_s in ((signal.SIGTERM, grace_s), (signal.SIGKILL, 5.0)):
        if not _group_members(pgid):
            return
        try:
            os.killpg(pgid, sig)
        except ProcessLookupError:
            return
        end = time.monotonic() + wait_s
        while time.monotonic() < end and _group_members(pgid):
            time.sleep(0.1)
    left = _group_members(pgid)
    if left:
        raise RuntimeError(f"the Ray head's processes {left} (group {pgid}) outlived SIGKILL")
