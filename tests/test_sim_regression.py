"""`pbvic sim` gives the same numbers as before the runtime's restructuring (the lockstep runner now builds
its stack through pbvic.runtime.stack.builder and its two tasks talk over the in-memory bus): the paper scenario's
summary, rendered as a user runs it, against the one recorded before (tests/data/, with the commit).

The reference is a regression guard, not a target: an intended change of the numbers (a better estimator,
a new default) updates the file in the same commit and says why."""

import json
from pathlib import Path

import pytest


from pbvic.cli import main

REFERENCE = Path(__file__).parent / "data" / "paper_summary_before_runtime.json"
#: what "within noise" means here: the estimator's and the contact's own jitter over the hold
TOL = {"force_normal_N": 0.1, "force_error_N": 0.1, "moment_norm_Nm": 0.005, "surface_offset_error_mm": 0.1,
       "normal_error_deg": 0.02, "hold_start_s": 0.3}


@pytest.mark.slow
def test_pbvic_sim_gives_the_numbers_it_gave_before_the_restructuring(tmp_path):
    ref = json.loads(REFERENCE.read_text())
    assert main(["sim", "--out", str(tmp_path), "--no-progress"]) == 0
    now = json.loads((tmp_path / "summary.json").read_text())
    assert now["render"] == ref["render"] is True
    for r, e in zip(ref["experiments"], now["experiments"], strict=True):
        assert (e["name"], e["measurements"], e["stable"]) == (r["name"], r["measurements"], r["stable"])
        for k in ("force_normal_N", "force_error_N", "moment_norm_Nm"):
            assert e["steady_state"][k] == pytest.approx(r["steady_state"][k], abs=TOL[k]), (e["name"], k)
        for k in ("surface_offset_error_mm", "normal_error_deg"):
            assert e["estimate"][k] == pytest.approx(r["estimate"][k], abs=TOL[k]), (e["name"], k)
        assert e["hold_start_s"] == pytest.approx(r["hold_start_s"], abs=TOL["hold_start_s"])
        assert e["contact_losses_in_press"] == r["contact_losses_in_press"]
