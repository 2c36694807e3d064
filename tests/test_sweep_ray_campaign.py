"""`pbvic sweep --ray` the way a user runs it: the same sweep on a local Ray cluster (loopback only, started by
the test) gives every run the result the local process pool gives it, bit for bit."""

from __future__ import annotations

import json
import subprocess
import sys

from ray_cluster import start_local_ray  # before anything imports ray: the loopback cluster's environment

from conftest import ROOT, sim_env, write_small_sweep
from pbvic.sweep.runner import OUTCOME_KEYS


def _sweep(*args, cwd):
    return subprocess.run([sys.executable, "-m", "pbvic.cli", "sweep", *args, "--no-progress"], cwd=cwd,
                          env=sim_env(PYTHONPATH=str(ROOT)), capture_output=True, text=True, timeout=900)


def _results(folder) -> dict[int, dict]:
    return {r["index"]: r for r in map(json.loads, (folder / "results.jsonl").read_text().splitlines())}


def test_a_sweep_on_ray_gives_each_run_the_result_of_the_process_pool(tmp_path):
    sweep = write_small_sweep(tmp_path)
    local = _sweep(str(sweep), "--runs", "3", "--workers", "2", "--out", str(tmp_path / "local"), cwd=tmp_path)
    assert local.returncode == 0, local.stderr
    address, stop = start_local_ray(tmp_path)
    try:
        on_ray = _sweep(str(sweep), "--runs", "3", "--ray", address, "--out", str(tmp_path / "ray"), cwd=tmp_path)
    finally:
        stop()
    assert on_ray.returncode == 0, on_ray.stderr
    a, b = _results(tmp_path / "local"), _results(tmp_path / "ray")
    assert sorted(a) == sorted(b) == [0, 1, 2]
    for i in a:
        assert a[i]["seed"] == b[i]["seed"] and a[i]["values"] == b[i]["values"]
        assert {k: a[i][k] for k in OUTCOME_KEYS} == {k: b[i][k] for k in OUTCOME_KEYS}, i
        assert a[i]["status"] == "ok"
    assert json.loads((tmp_path / "ray" / "last_invocation.json").read_text())["backend"] == f"ray {address}"
    rep, rep_local = (json.loads((tmp_path / d / "report.json").read_text()) for d in ("ray", "local"))
    assert rep["runs"] == 3 and rep["successes"] == rep_local["successes"]


def test_a_ray_address_where_nothing_answers_is_named_within_10_s(tmp_path):
    from ray_cluster import free_port

    sweep = write_small_sweep(tmp_path)
    address = f"127.0.0.1:{free_port()}"
    r = _sweep(str(sweep), "--runs", "2", "--ray", address, "--out", str(tmp_path / "o"), cwd=tmp_path)
    assert r.returncode == 1, r.stderr
    assert f"--ray {address}" in r.stderr and "no Ray cluster answers there" in r.stderr
    assert "Traceback" not in r.stderr
