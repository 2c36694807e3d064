"""Fault suite: the Zenoh router restarted mid-run. The control process's session (a client of the router,
as in `pbvic run`) keeps its 1 ms loop — publishing never blocks on the network — and a monitor reconnects
and receives again once the router is back."""

import subprocess
import sys
import time

import numpy as np
import pytest

from pbvic.wire.bus import ZenohBus
from pbvic.wire.zenoh_config import free_tcp_port

ROUTER = "from pbvic.wire.bus import ZenohBus; import sys, time; b = ZenohBus('sim', listen=[sys.argv[1]], mode='router'); print('up', flush=True); time.sleep(120)"


def _router(endpoint: str) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-c", ROUTER, endpoint], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "up"
    return p


@pytest.mark.slow
def test_the_1ms_loop_never_blocks_and_a_monitor_reconnects_after_a_router_restart():
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = _router(endpoint)
    control = ZenohBus("sim", connect=[endpoint], mode="client")
    monitor = ZenohBus("sim", connect=[endpoint], mode="client")
    pub = control.publisher("control/status")
    q = monitor.queue("control/status", 4096)
    put_ns, got = [], []

    def loop(seconds: float, k0: int) -> int:
        k = k0
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            t0 = time.monotonic_ns()
            pub.put(k.to_bytes(8, "little"))
            put_ns.append(time.monotonic_ns() - t0)
            got.extend(int.from_bytes(p, "little") for _, p in q.drain())
            k += 1
            time.sleep(0.001)
        return k

    try:
        k = loop(1.0, 0)
        n_before = len(got)
        assert n_before > 300, n_before  # flowing
        router.kill()
        router.wait()
        k_down = k
        k = loop(1.5, k)  # the router is gone: the loop goes on
        router = _router(endpoint)
        k_up = k
        deadline = time.monotonic() + 15.0
        while time.monotonic() < deadline and not any(x >= k_up for x in got):
            k = loop(0.2, k)
        assert any(x >= k_up for x in got), "the monitor did not receive again after the router came back"
    finally:
        router.kill()
        control.close()
        monitor.close()
    lat = np.array(put_ns) / 1e6
    print(f"\nput() while the router was down and back: p50 {np.median(lat):.3f} ms, max {lat.max():.2f} ms over "
          f"{lat.size} puts; {k_up - k_down} puts without a router")
    assert lat.max() < 20.0, lat.max()  # never blocked on the missing router (the default link lease is 10 s)
    assert np.percentile(lat, 99) < 1.0, np.percentile(lat, 99)
