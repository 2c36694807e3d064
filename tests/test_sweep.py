"""`pbvic sweep`: the sweep file's refusals, the draw of a run, the report's statistics, and whole campaigns
on the local process pool the way a user starts them (resumed, killed, replayed, reproduced by ``pbvic sim``)."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT, SMALL_SWEEP, SWEEP_BASE, sim_env, wait_until, write_small_sweep
from hypothesis import given, settings
from hypothesis import strategies as st

from pbvic.config import ConfigError
from pbvic.sweep.report import build_report, failure_kind
from pbvic.sweep.runner import run_job
from pbvic.sweep.spec import draw_run, load_sweep, sweep_from_dict

@pytest.fixture
def sweep_file(tmp_path) -> Path:
    return write_small_sweep(tmp_path)


def _doc(**extra) -> dict:
    doc = {"name": "t", "base": "paper", "experiment": "experiment2_fusion", "seed": 1, "runs": 4}
    doc.update(extra)
    return doc


def _sweep(doc: dict):
    return sweep_from_dict(doc, "t.toml")


def _pbvic(*args, cwd, timeout=600, **kw):
    return subprocess.run([sys.executable, "-m", "pbvic.cli", *args], cwd=cwd, env=sim_env(PYTHONPATH=str(ROOT)),
                          capture_output=True, text=True, timeout=timeout, **kw)


# --- the sweep file ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("extra,needle", [
    ({"param": [{"key": "camera.calibration_eror.focal_pct", "dist": "uniform", "low": 0, "high": 1}]},
     "camera.calibration_eror: unknown scenario key"),
    ({"param": [{"key": "object.stiffness_N_per_m", "dist": "uniform", "low": 5e4, "high": 4e4}]},
     "low (50000) is above high (40000)"),
    ({"param": [{"key": "ft.bias_force_N", "dist": "normal", "mean": 0.0, "sigma": [0.1, -0.2, 0.1]}]},
     "sigma must not be negative"),
    ({"param": [{"key": "camera.calibration_error.focal_pct", "dist": "ball", "radius": 1.0}]},
     "draws a vector, camera.calibration_error.focal_pct is a number"),
    ({"param": [{"key": "object.position_m", "dist": "uniform", "low": [0, 0], "high": [1, 1]}]},
     "object.position_m is 3 numbers, the distribution gives 2 components"),
    ({"param": [{"key": "object.position_m", "dist": "lognormal"}]}, "param.0.dist"),
    ({"param": [{"key": "faults.3.start_s", "dist": "uniform", "low": 0, "high": 1}]}, "faults.3: no element 3"),
    ({"set": {"task.depth_mm": 0.01}}, "set.task.depth_mm: task.depth_mm: unknown scenario key"),
    ({"set": {"task.depth_m": -1.0}}, "task.depth_m"),
    ({"runz": 3}, "runz: unknown key"),
    ({"experiment": None}, "the base has 2 experiments"),
    ({"experiment": "experiment9"}, "'experiment9' is not an experiment of the base"),
    ({"base": "no_such_scenario"}, "base: no scenario file 'no_such_scenario'"),
    ({"set": {"task.hold_s": 1.0}, "param": [{"key": "task.hold_s", "dist": "grid", "values": [1, 2]}]},
     "task.hold_s is given twice"),
    ({"param": [{"key": "seed", "dist": "choice", "values": [1, 2], "weights": [1.0]}]}, "weights has 1 entries"),
])
def test_a_sweep_file_error_names_the_key_and_what_was_expected(extra, needle):
    with pytest.raises(ConfigError) as err:
        _sweep(_doc(**extra))
    assert needle in str(err.value), str(err.value)


def test_the_cli_refuses_a_bad_sweep_with_status_2_and_no_traceback(tmp_path):
    (tmp_path / "bad.toml").write_text('name = "x"\nbase = "paper"\nexperiment = "experiment2_fusion"\n'
                                       '[[param]]\nkey = "ft.noise_force_N"\ndist = "uniform"\nlow = 1.0\nhigh = 0.5\n')
    r = _pbvic("sweep", "bad.toml", "--out", "o", cwd=tmp_path, timeout=120)
    assert r.returncode == 2, r.stderr
    assert "param.0: low (1) is above high (0.5)" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "o").exists()  # nothing started
    r = _pbvic("sweep", "--replay", str(tmp_path), "0", cwd=tmp_path, timeout=120)
    assert r.returncode == 2 and "no sweep.json there" in r.stderr and "Traceback" not in r.stderr


_values = st.one_of(st.none(), st.booleans(), st.integers(-5, 5), st.floats(allow_nan=True), st.text(max_size=5),
                    st.lists(st.floats(-1, 1), max_size=4))
_param = st.fixed_dictionaries({}, optional={
    "key": st.sampled_from(["object.position_m", "ft.noise_force_N", "object.rpy_deg.2", "faults.0", "nope", ""]),
    "dist": st.sampled_from(["uniform", "normal", "ball", "choice", "grid", "other"]),
    "low": _values, "high": _values, "mean": _values, "sigma": _values, "radius": _values, "values": _values,
    "weights": _values, "integer": _values, "extra": _values})


@settings(max_examples=150, deadline=None)
@given(params=st.lists(_param, max_size=3), seed=_values, runs=_values)
def test_malformed_sweep_files_raise_only_a_config_error(params, seed, runs):
    doc = _doc(param=params)
    if seed is not None:
        doc["seed"] = seed
    if runs is not None:
        doc["runs"] = runs
    try:
        sw = _sweep(doc)
    except ConfigError:
        return
    draw_run(sw, 0)  # a sweep that validates draws its runs


# --- the draw ------------------------------------------------------------------------------------------------
def test_a_run_is_drawn_from_the_sweep_seed_and_its_index_alone():
    doc = _doc(param=[{"key": "camera.calibration_error.translation_mm", "dist": "ball", "radius": 25.0},
                      {"key": "object.rpy_deg.2", "dist": "uniform", "low": -180, "high": 180},
                      {"key": "estimator.measurements", "dist": "choice",
                       "values": [["vision"], ["vision", "force", "joint"]], "weights": [0.0, 1.0]},
                      {"key": "object.stiffness_N_per_m", "dist": "grid", "values": [2e4, 4e4, 6e4]},
                      {"key": "seed", "dist": "uniform", "low": 3, "high": 9, "integer": True}])
    a, b = _sweep(doc), _sweep({**doc, "runs": 1000})
    draws = [draw_run(a, i) for i in range(60)]
    assert [d.values for d in draws[:5]] == [draw_run(b, i).values for i in range(5)]  # runs count: no effect
    assert draw_run(a, 7).scenario == draws[7].scenario
    assert len({d.seed for d in draws}) == 60  # every run its own seed
    other = _sweep({**doc, "seed": 2})
    assert draw_run(other, 0).values != draws[0].values
    radii = [np.linalg.norm(d.values["camera.calibration_error.translation_mm"]) for d in draws]
    assert max(radii) <= 25.0 and np.median(radii) > 15.0  # uniform in the ball: most of its volume is outside
    assert all(d.values["estimator.measurements"] == ["vision", "force", "joint"] for d in draws)  # weight 0
    assert [d.values["object.stiffness_N_per_m"] for d in draws[:6]] == [2e4, 4e4, 6e4] * 2  # the grid cycles
    yaw = [d.scenario["object"]["rpy_deg"][2] for d in draws]
    assert min(yaw) < -90 and max(yaw) > 90 and all(d.scenario["object"]["rpy_deg"][:2] == [0.0, 0.0] for d in draws)
    # the scenario's own seed key is the run's: a parameter on it is overwritten by the drawn run seed
    assert all(d.scenario["seed"] == d.seed for d in draws)


def test_a_fault_drawn_by_kind_start_and_length():
    sw = load_sweep(ROOT / "pbvic" / "sweeps" / "faults.toml")
    kinds = set()
    for i in range(40):
        d = draw_run(sw, i)
        f = d.scenario["faults"][0]
        kinds.add(f["kind"])
        assert 3.0 <= f["start_s"] <= 16.0 and f["duration_s"] > 0
        from pbvic.config import parse_scenario

        fault = parse_scenario(d.scenario).faults[0]
        assert math.isclose(fault.end_s, f["start_s"] + f["duration_s"])
    assert kinds == {"occlusion", "camera_dropout", "ft_dropout", "ft_packet_loss"}


def test_the_shipped_sweeps_validate_and_their_draws_are_runnable_scenarios():
    from pbvic.config import parse_scenario
    from pbvic.runtime.lockstep import check_scenario

    for name in ("calibration", "faults"):
        sw = load_sweep(ROOT / "pbvic" / "sweeps" / f"{name}.toml")
        assert sw.spec.runs == 200 and not sw.spec.render
        for i in range(8):
            check_scenario(parse_scenario(draw_run(sw, i).scenario), f"{name} run {i}")


# --- one run --------------------------------------------------------------------------------------------------
def test_a_run_that_crashes_or_cannot_run_comes_back_with_its_error_and_seed(monkeypatch):
    sw = _sweep(_doc(param=[{"key": "camera.calibration_error.focal_pct", "dist": "uniform", "low": 60, "high": 70}]))
    from pbvic.sweep.runner import job_for

    r = run_job(job_for(draw_run(sw, 3), sw))  # a focal error beyond the schema's 50 %
    assert r["status"] == "invalid" and not r["success"] and r["seed"] == draw_run(sw, 3).seed
    assert "camera.calibration_error.focal_pct" in r["reason"]
    from pbvic.runtime import lockstep

    def boom(*a, **k):
        raise RuntimeError("solver diverged")

    monkeypatch.setattr(lockstep, "run_experiment", boom)
    ok = _sweep(_doc())
    r = run_job(job_for(draw_run(ok, 0), ok))
    assert r["status"] == "crashed" and r["reason"] == "crashed: RuntimeError: solver diverged"
    assert "Traceback" in r["error"] and r["index"] == 0


# --- the report -----------------------------------------------------------------------------------------------
def test_the_report_counts_rates_and_finds_the_parameter_that_matters(tmp_path):
    rng = np.random.default_rng(0)
    results = {}
    for i in range(100):
        a, b = float(rng.uniform(-1, 1)), float(rng.uniform(-1, 1))
        err = 2.0 * a + 0.01 * rng.normal()  # only a matters
        ok = abs(err) <= 1.0
        results[i] = {"index": i, "seed": i, "values": {"a": a, "v": [b, 0.5], "mode": "x" if i % 2 else "y"},
                      "status": "ok", "success": ok,
                      "stable": True, "force_error_N": err, "offset_error_mm": 0.1, "normal_error_deg": 0.2,
                      "hold_start_s": 10.0, "wall_time_s": 5.0,
                      "reason": "" if ok else "force error beyond the bound (|error| > 1 N)"}
    results[100] = {"index": 100, "seed": 100, "values": {"a": 0.0, "v": [0.0, 0.5], "mode": "y"}, "status": "ok",
                    "success": False, "stable": False, "force_error_N": float("nan"),
                    "reason": "safety trip at t = 12.345 s: force 131.2 N beyond 130 N (stop)"}
    doc = {"spec": {"name": "s", "force_error_bound_N": 1.0, "render": False}, "source": "s.toml", "hash": "h"}
    rep = build_report(doc, results, tmp_path)
    k = sum(r["success"] for r in results.values())
    assert rep["runs"] == 101 and rep["successes"] == k
    lo, hi = rep["success_rate_ci95"]
    p, z, n = k / 101, 1.959963984540054, 101  # Wilson's interval by hand
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    assert lo == pytest.approx(centre - half, abs=1e-9) and hi == pytest.approx(centre + half, abs=1e-9)
    assert rep["failures"] == {"force error beyond the bound (|error| > # N)": 101 - k - 1,
                               "safety trip: force # N beyond # N (stop)": 1}
    top = rep["sensitivity"][0]
    assert top["parameter"] == "a" and top["spearman_force_error"] > 0.99
    assert [s["parameter"] for s in rep["sensitivity"]] == ["a", "v[0]"]  # v[1] does not vary: not a parameter
    assert rep["worst"][0]["index"] == 100 and rep["worst"][0]["replay"] == f"pbvic sweep --replay {tmp_path} 100"
    assert failure_kind(results[100]) == "safety trip: force # N beyond # N (stop)"
    succ = {m: sum(r["success"] for r in results.values() if r["values"]["mode"] == m) for m in "xy"}
    assert rep["by_value"] == {"mode": [{"value": "x", "runs": 50, "successes": succ["x"]},
                                        {"value": "y", "runs": 51, "successes": succ["y"]}]}


# --- whole campaigns --------------------------------------------------------------------------------------------
def test_a_sweep_on_the_process_pool_streams_resumes_and_replays_exactly(sweep_file, tmp_path):
    out = tmp_path / "out"
    r = _pbvic("sweep", str(sweep_file), "--runs", "2", "--workers", "2", "--out", str(out), "--no-progress",
               cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    first = (out / "results.jsonl").read_text().splitlines()
    assert len(first) == 2 and "2/2 runs succeeded" in r.stdout
    # the same folder again without --resume: refused, nothing lost
    r = _pbvic("sweep", str(sweep_file), "--out", str(out), cwd=tmp_path)
    assert r.returncode == 2 and "add --resume" in r.stderr
    assert (out / "results.jsonl").read_text().splitlines() == first
    # resumed to 3 runs: only the third runs, the first two lines stay as they were
    r = _pbvic("sweep", str(sweep_file), "--runs", "3", "--out", str(out), "--resume", "--no-progress", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    lines = (out / "results.jsonl").read_text().splitlines()
    assert lines[:2] == first and len(lines) == 3
    assert json.loads((out / "last_invocation.json").read_text())["ran_now"] == 1
    rep = json.loads((out / "report.json").read_text())
    assert rep["runs"] == 3 and rep["status"] == {"ok": 3}
    for f in ("report.md", "distributions.png", "force_error_vs_parameters.png", "failure_map.png"):
        assert (out / f).stat().st_size > 1000, f
    # a different sweep in the same folder is not a resume
    sweep_file.write_text(SMALL_SWEEP.replace("radius = 10.0", "radius = 11.0"))
    r = _pbvic("sweep", str(sweep_file), "--out", str(out), "--resume", cwd=tmp_path)
    assert r.returncode == 2 and "holds a different sweep" in r.stderr
    # the worst run replays bit for bit, and pbvic sim on its written scenario gives its force exactly
    worst = rep["worst"][0]
    r = _pbvic(*worst["replay"].split()[1:], cwd=tmp_path)
    assert r.returncode == 0 and "reproduced exactly" in r.stderr, r.stdout + r.stderr
    recorded = {json.loads(x)["index"]: json.loads(x) for x in lines}[worst["index"]]
    r = _pbvic("sim", worst["scenario"], "--out", str(tmp_path / "sim"), "--no-progress", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    entry = json.loads((tmp_path / "sim" / "summary.json").read_text())["experiments"][0]
    assert entry["steady_state"]["force_error_N"] == recorded["force_error_N"]
    assert entry["estimate"]["surface_offset_error_mm"] == recorded["offset_error_mm"]


def test_a_killed_sweep_loses_no_finished_run(sweep_file, tmp_path):
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "pbvic.cli", "sweep", str(sweep_file), "--runs", "3", "--workers", "1",
           "--out", str(out), "--no-progress"]
    p = subprocess.Popen(cmd, cwd=tmp_path, env=sim_env(PYTHONPATH=str(ROOT)), start_new_session=True,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        assert wait_until(lambda: (out / "results.jsonl").exists() and
                          (out / "results.jsonl").read_text().count("\n") >= 1, timeout=300, step=0.2)
        os.killpg(p.pid, signal.SIGKILL)  # the driver and its workers, as a power cut would
        p.wait(timeout=30)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    kept = (out / "results.jsonl").read_text().splitlines()
    assert 1 <= len(kept) < 3
    time.sleep(0.2)
    r = _pbvic("sweep", str(sweep_file), "--runs", "3", "--out", str(out), "--resume", "--no-progress", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    lines = (out / "results.jsonl").read_text().splitlines()
    assert lines[:len(kept)] == kept and sorted(json.loads(x)["index"] for x in lines) == [0, 1, 2]


def test_a_sweep_with_runs_that_cannot_run_goes_on_and_counts_them(tmp_path):
    (tmp_path / "press.toml").write_text(SWEEP_BASE)
    (tmp_path / "s.toml").write_text(
        'name = "mixed"\nbase = "press.toml"\nseed = 3\nruns = 2\n'
        '[[param]]\nkey = "camera.calibration_error.focal_pct"\ndist = "grid"\nvalues = [0.5, 80.0]\n')
    r = _pbvic("sweep", "s.toml", "--out", "o", "--no-progress", "--workers", "2", cwd=tmp_path)
    assert r.returncode == 0, r.stderr  # no run crashed: one ran, one could not
    rep = json.loads((tmp_path / "o" / "report.json").read_text())
    assert rep["status"] == {"ok": 1, "invalid": 1} and rep["successes"] == 1
    (kind,) = rep["failures"]
    assert kind.startswith("invalid scenario: camera.calibration_error.focal_pct"), kind
    assert "1 × invalid scenario" in r.stdout


@pytest.mark.parametrize("fault,needle", [
    ({"kind": "camera_dropout", "start_s": 1.0, "duration_s": 0.5, "end_s": 2.0}, "end_s and duration_s both"),
    ({"kind": "camera_dropout", "start_s": 1.0, "duration_s": -0.5}, "duration_s: expected a positive number"),
    ({"kind": "camera_dropout", "start_s": 1.0, "duration_s": "long"}, "duration_s: expected a positive number"),
])
def test_a_fault_given_by_its_length_is_refused_when_ambiguous_or_not_a_length(fault, needle):
    from pbvic.config import parse_scenario

    with pytest.raises(ConfigError) as err:
        parse_scenario({"faults": [fault]}, "f.toml")
    assert "faults.0" in str(err.value) and needle in str(err.value), str(err.value)
    ok = parse_scenario({"faults": [{"kind": "camera_dropout", "start_s": 1.0, "duration_s": 0.5}]})
    assert ok.faults[0].end_s == 1.5


def test_a_rendered_sweep_runs_on_rendered_images_and_writes_scenarios_that_render(tmp_path):
    sweep = write_small_sweep(tmp_path)
    sweep.write_text(SMALL_SWEEP.replace('runs = 3', 'runs = 1\nrender = true'))
    r = _pbvic("sweep", str(sweep), "--out", "o", "--no-progress", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    rep = json.loads((tmp_path / "o" / "report.json").read_text())
    assert rep["render"] is True and rep["successes"] == 1, rep
    import tomllib

    assert tomllib.loads((tmp_path / "o" / "runs" / "0000.toml").read_text())["camera"]["render"] is True
    (res,) = map(json.loads, (tmp_path / "o" / "results.jsonl").read_text().splitlines())
    assert abs(res["force_error_N"]) < 1.0 and res["init_failures"] == 0
    # the same draw with the feature-level camera: another estimate (the images' own detection noise)
    sweep.write_text(SMALL_SWEEP.replace('runs = 3', 'runs = 1'))
    assert _pbvic("sweep", str(sweep), "--out", "f", "--no-progress", cwd=tmp_path).returncode == 0
    (feat,) = map(json.loads, (tmp_path / "f" / "results.jsonl").read_text().splitlines())
    assert feat["seed"] == res["seed"] and feat["offset_error_mm"] != res["offset_error_mm"]


def test_a_worker_that_dies_is_replaced_and_only_its_run_is_recorded_as_crashed():
    import sweep_jobs

    from pbvic.sweep.campaign import run_local

    jobs = [{"index": i, "seed": 100 + i, "values": {"k": i}} for i in range(6)]
    got = []
    run_local(sweep_jobs.die_on_index_1, jobs, 2, got.append)
    by_index = {r["index"]: r for r in got}
    assert len(got) == 6 and sorted(by_index) == list(range(6))  # one result per run, none lost or doubled
    assert by_index[1]["status"] == "crashed" and by_index[1]["seed"] == 101
    assert by_index[1]["reason"] == "crashed: the worker process died (twice)"
    assert all(by_index[i]["status"] == "ok" for i in (0, 2, 3, 4, 5))
