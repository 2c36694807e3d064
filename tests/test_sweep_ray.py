"""`pbvic sweep --ray`: the Ray backend (``pbvic/sweep/ray_pool.py``) against a Ray head this module starts on
127.0.0.1 (``tests/ray_cluster.py``): every job comes back as it finishes, a failing task becomes its run's
error, and an address where no cluster answers is refused within the connection timeout.

Not skipped without Ray: CI installs it (the dev extra), so a missing ``ray`` fails here."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time

import pytest
from ray_cluster import free_port, start_local_ray  # before ray: it sets the environment Ray reads at import

# isort: split
import ray  # a missing ray fails this module

from pbvic.sweep.ray_pool import RayUnavailable, run_on_ray


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    address, stop = start_local_ray(tmp_path_factory.mktemp("ray"))
    try:
        yield address
    finally:
        stop()


# The jobs' functions, defined here: Ray's workers cannot import this module (tests/ is on the driver's
# sys.path, not theirs), so they travel by value, where pbvic.sweep.runner.run_job travels by name.
ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])


def _square(job: dict) -> dict:
    opened = None
    if "gate" in job:  # wait (a minute at most) until the driver opens the gate
        end = time.monotonic() + 60.0
        while not (opened := os.path.exists(job["gate"])) and time.monotonic() < end:
            time.sleep(0.05)
    return {"index": job["index"], "square": job["index"] ** 2, "pid": os.getpid(), "opened": opened}


def _sometimes_fails(job: dict) -> dict:
    if job["index"] == 1:
        raise ValueError("run 1 is broken")
    if job["index"] == 2:
        os._exit(3)  # the worker process dies (a crash below Python)
    return {"index": job["index"], "ok": True}


def _collect(address: str, fn, jobs: list[dict], **kw) -> list[dict]:
    results: list[dict] = []
    run_on_ray(address, fn, jobs, results.append, **kw)
    return results


def test_every_job_comes_back_as_it_finishes(cluster, tmp_path):
    # run 0 ends only once the driver has the other five: in order of submission it would wait in vain
    gate = tmp_path / "gate"
    jobs = [{"index": 0, "gate": str(gate)}] + [{"index": i} for i in range(1, 6)]
    results: list[dict] = []

    def on_result(r: dict) -> None:
        results.append(r)
        if len(results) == 5:
            gate.touch()

    run_on_ray(cluster, _square, jobs, on_result)
    assert sorted(r["index"] for r in results) == list(range(6))
    assert all(r["square"] == r["index"] ** 2 for r in results)
    assert results[-1]["index"] == 0 and results[-1]["opened"] is True
    assert all(r["pid"] != os.getpid() for r in results)  # in Ray's workers, not in this driver
    assert not ray.is_initialized()  # disconnected again


def test_auto_finds_the_cluster_of_ray_address(cluster, monkeypatch):
    monkeypatch.setenv("RAY_ADDRESS", cluster)  # what `ray.init(address="auto")` reads first
    results = _collect("auto", _square, [{"index": 0}, {"index": 1}])
    assert sorted(r["index"] for r in results) == [0, 1]


def test_a_failing_task_is_its_runs_error_and_the_others_return(cluster):
    results = {r["index"]: r for r in _collect(cluster, _sometimes_fails, [{"index": i} for i in range(4)])}
    assert sorted(results) == [0, 1, 2, 3]
    assert results[0] == {"index": 0, "ok": True} and results[3] == {"index": 3, "ok": True}
    assert results[1] == {"index": 1, "error": "ValueError: run 1 is broken"}
    assert results[2]["error"].startswith("WorkerCrashedError: "), results[2]
    assert set(results[2]) == {"index", "error"}


def test_a_driver_without_the_clusters_token_is_refused_with_rays_advice(cluster):
    # in a child: Ray's driver reads its token once per process
    code = ("import sys\nfrom pbvic.sweep.ray_pool import RayUnavailable, run_on_ray\n"
            "try:\n    run_on_ray(sys.argv[1], print, [{'index': 0}], print)\n"
            "except RayUnavailable as exc:\n    sys.exit(str(exc))\n")
    env = {**os.environ, "RAY_AUTH_TOKEN": "0" * 64}
    r = subprocess.run([sys.executable, "-c", code, cluster], env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 1, r.stderr
    assert f"--ray {cluster}: the cluster refused this driver" in r.stderr and "RAY_AUTH_TOKEN_PATH" in r.stderr


def test_an_address_where_nothing_listens_is_refused_at_once():
    address = f"127.0.0.1:{free_port()}"
    t0 = time.monotonic()
    with pytest.raises(RayUnavailable, match=f"--ray {address}: no Ray cluster answers there within 10 s"):
        run_on_ray(address, _square, [{"index": 0}], print)
    assert time.monotonic() - t0 < 11.0
    assert not ray.is_initialized()


def test_a_port_that_accepts_and_stays_silent_is_refused_within_the_timeout():
    # ray.init would wait for minutes on such a port (a hung process, another program): the probe does not
    with socket.create_server(("127.0.0.1", 0)) as srv:
        address = f"127.0.0.1:{srv.getsockname()[1]}"
        t0 = time.monotonic()
        with pytest.raises(RayUnavailable, match=f"--ray {address}: no Ray cluster answers there within 2 s"):
            run_on_ray(address, _square, [{"index": 0}], print, connect_timeout_s=2.0)
        assert 1.9 < time.monotonic() - t0 < 3.0


def test_a_malformed_address_is_refused():
    with pytest.raises(RayUnavailable, match="expected 'auto' or HOST:PORT"):
        run_on_ray("localhost", _square, [], print)


def test_without_ray_the_message_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` fails as if it were not installed
    with pytest.raises(RayUnavailable, match=r"pip install 'pbvic\[ray\]'"):
        run_on_ray("auto", _square, [], print)
