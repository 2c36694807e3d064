"""What the tests share: the environment every test runs in, and the helpers several test modules use.

* ``MUJOCO_GL=egl`` before any test module imports MuJoCo (offscreen rendering without a display), and
  ``sim_env()`` for the children a test starts.
* ``wait_until`` (polling with a deadline), the F/T drivers' "stale within one cycle" check and a grabber's
  read counter (the stream tests).
* ``Harness``: an arm driver whose cyclic server is bound but not running (parser tests inject datagrams).
* ``pytest_report_header``: the machine's speed (``python_ref_us``) at the top of every run's log.
* ``run_figures``: the one line of a ``pbvic run`` summary that the README's tables quote (``pytest -s``).
* ``CELL_WITHOUT_ZENOH`` (the smallest valid deployment of a real cell, the base the configuration tests
  vary) and ``press_scenario`` (the shortened paper press of the closed-loop, session and ``pbvic run`` tests).
* ``SMALL_SWEEP`` on ``SWEEP_BASE`` (``write_small_sweep``): the sweep of the ``pbvic sweep`` tests.

Test modules import these with ``from conftest import ...`` (pytest puts ``tests/`` on ``sys.path``);
``tests/live_keyspace.py`` stays a program of its own, run as a child process.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import socket  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from pbvic.types import Status  # noqa: E402

#: the repository's root
ROOT = Path(__file__).resolve().parents[1]


def pytest_report_header(config):
    """The interpreter's speed on this machine now (``pbvic bench``'s reference): the real-time tests (1 kHz
    loops, ``pbvic run``) hold their timing on a machine as fast as the README's figures were measured on
    (``python_ref_us`` 0.6-0.9 us); a CI log of failures starts with how fast the machine was."""
    from pbvic.control.bench import python_ref_us

    return f"python_ref_us {python_ref_us():.2f} (README figures: 0.63-0.84; larger is slower), {os.cpu_count()} CPUs"


def sim_env(**extra: str) -> dict:
    """The environment of a child process that may render (MuJoCo offscreen), plus ``extra``."""
    return {**os.environ, "MUJOCO_GL": "egl", **extra}


# --- streams -----------------------------------------------------------------------------------------------
def wait_until(pred, timeout=3.0, step=0.001) -> bool:
    """Poll ``pred`` every ``step`` s until it is true (True) or ``timeout`` s have passed (its last value)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(step)
    return bool(pred())


def first_stale_read(s, budget_s, timeout=1.0):
    """Poll read() until STALE; return (previous read, stale read) as (t_before_ns, t_after_ns, sample)."""
    prev = None
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        t0 = time.monotonic_ns()
        r = s.read()
        t1 = time.monotonic_ns()
        if r.status is Status.STALE:
            return prev, (t0, t1, r)
        prev = (t0, t1, r)
        time.sleep(0.0002)
    raise AssertionError("never became STALE")


def check_stale_within_one_cycle(prev, stale, budget_s, cycle_s=0.001):
    t0, t1, r = stale
    age_s = (t1 - r.t_ns) * 1e-9
    assert age_s > budget_s - 1e-4  # not reported stale too early
    if prev is not None and prev[2].seq == r.seq:
        # the read before was still fresh, so STALE came at the first read after the budget ran out: its delay
        # past the budget is at most the gap between the two reads (test-thread scheduling), plus one cycle
        assert prev[2].status is Status.OK
        gap_s = (t1 - prev[0]) * 1e-9
        assert age_s - budget_s <= gap_s + cycle_s
    # and in absolute terms within the budget plus one cycle, with slack for a descheduled test thread
    assert age_s <= budget_s + cycle_s + 0.01


def count_reads(g) -> list:
    """Count ``g.read`` calls from now on (a polling wait would call it hundreds of times a second): the list
    grows by one per call."""
    calls = []
    orig = g.read

    def read():
        calls.append(1)
        return orig()

    g.read = read
    return calls


def run_figures(label: str, s: dict) -> str:
    """The figures of a ``pbvic run`` summary that the README's tables quote, as one line."""
    (e,) = s["experiments"]
    ss, c, est = e["steady_state"], s["timing"]["control"], s["timing"]["estimation"]
    fin = s["processes"]["estimation"]

    def pct(d, k):
        return "-" if not d or d.get(k) is None else f"{d[k]:.0f}"

    return (f"FIGURES {label}: force {ss['force_normal_N']:.2f} N (expected {ss['force_expected_N']:.2f}, error "
            f"{ss['force_error_N']:+.2f}); frames {fin.get('frames')} estimates {fin.get('estimates')}; estimation "
            f"lateness p50/p99 {pct(est.get('lateness_us'), 'p50')}/{pct(est.get('lateness_us'), 'p99')} us, compute "
            f"p50/p99 {pct(est.get('compute_us'), 'p50')}/{pct(est.get('compute_us'), 'p99')} us; control lateness "
            f"p50/p99/max {pct(c.get('lateness_us'), 'p50')}/{pct(c.get('lateness_us'), 'p99')}/"
            f"{pct(c.get('lateness_us'), 'max')} us, late {c.get('late_pct') or 0:.2f} %")


# --- arm parsers -------------------------------------------------------------------------------------------
class Harness:
    """A driver whose server is bound but not running: datagrams are injected straight into ``handle``."""

    def __init__(self, arm):
        self.arm = arm
        arm.server.open()
        self.sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sink.bind(("127.0.0.1", 0))
        self.sink.setblocking(False)
        self.addr = self.sink.getsockname()
        self.t = 1_000_000_000

    def feed(self, data: bytes):
        srv = self.arm.server
        n = min(len(data), len(srv._buf))
        srv._buf[:n] = data[:n]
        self.t += 1_000_000
        before = srv.counters.received + srv.counters.malformed
        srv.handle(len(data) if len(data) < len(srv._buf) else len(srv._buf), self.addr, self.t)
        assert srv.counters.received + srv.counters.malformed == before + 1
        assert srv.counters.handler_errors == 0
        try:
            while True:
                self.sink.recv(4096)
        except BlockingIOError:
            pass

    def close(self):
        self.arm.server.close()
        self.sink.close()


# --- texts -------------------------------------------------------------------------------------------------
CELL_WITHOUT_ZENOH = """robot = "cell"
[camera]
width = 640
height = 480
fx = 579.4
fy = 579.4
cx = 319.5
cy = 239.5
position_m = [0.86, -0.92, 1.07]
rpy_deg = [-130.0, 0.0, 0.0]
[devices.arm]
kind = "c4g"
host = "127.0.0.1"
port = 0
[devices.ft]
kind = "netft"
host = "127.0.0.1"
[devices.camera]
kind = "opencv"
source = "video.mp4"
"""


def press_scenario(name: str) -> str:
    """The shortened paper task of the closed-loop tests: 3 cm above, a 3 cm press held 2 s, no retraction,
    the paper's camera calibration error."""
    return f"""name = "{name}"
seed = 11
[task]
start_height_m = 0.03
depth_m = 0.03
cruise_speed_m_per_s = 0.01
acceleration_m_per_s2 = 0.02
hold_s = 2.0
retract = false
settle_s = 0.3
[camera.calibration_error]
translation_mm = [0.0, 0.0, -12.0]
rotation_deg = [0.3, 0.0, 0.0]
focal_pct = 1.0
"""


# --- sweeps ---------------------------------------------------------------------------------------------------
#: the base of the sweep tests: a short press (2 cm, held 1 s), a run is a few seconds of one core
SWEEP_BASE = press_scenario("sweep_base").replace("start_height_m = 0.03", "start_height_m = 0.02").replace(
    "depth_m = 0.03", "depth_m = 0.02").replace("hold_s = 2.0", "hold_s = 1.0")

SMALL_SWEEP = """name = "small"
base = "press.toml"
seed = 5
runs = 3

[[param]]
key = "camera.calibration_error.translation_mm"
dist = "ball"
radius = 10.0

[[param]]
key = "camera.calibration_error.focal_pct"
dist = "uniform"
low = -1.0
high = 1.0
"""


def write_small_sweep(folder: Path) -> Path:
    """``SMALL_SWEEP`` and its base scenario in ``folder``; the sweep file's path."""
    (folder / "press.toml").write_text(SWEEP_BASE)
    p = folder / "small.toml"
    p.write_text(SMALL_SWEEP)
    return p
