"""`pbvic bench`'s first-cycles figure: a cold process of each mode (compiled, reference) runs the real tick in
the 1 ms loop, and the bench reports both side by side (behaviour here; the figures are the bench's)."""

from __future__ import annotations

import json
import subprocess
import sys

from conftest import ROOT, sim_env


def test_the_bench_runs_the_first_1000_cycles_of_both_modes_from_a_cold_process():
    r = subprocess.run([sys.executable, "-m", "pbvic.cli", "bench", "--only", "bench_first_cycles"], cwd=ROOT,
                       env=sim_env(), capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    doc = json.loads(r.stdout)
    fc = doc["first_cycles"]
    assert fc["clik"] == "CompiledClik" and fc["reference"]["clik"] == "Clik"
    for mode in (fc, fc["reference"]):
        assert mode["cycles"] == 1000 and mode["step_us"]["n"] == 1000  # every cycle ran its step, timed
        assert mode["first_step_us"] > 0 and mode["lateness_us"]["max"] is not None
    assert not doc["errors"]
