"""A moving object that leaves every camera's view during the run: `pbvic sim` says when (and when it comes
back) before it runs, as a warning — the start is what `check_scenario` refuses on; later the estimate rests on
the force and the joints, which a scenario may mean to show. Shipped scenarios stay in view."""

import glob

import pytest

from pbvic.cli import main
from pbvic.config import load_scenario, parse_scenario
from pbvic.runtime.stack.simulation import check_scenario, view_warnings

BASE = {"name": "leaving", "task": {"hold_s": 1.0, "retract": False}, "duration_s": 12.0}


def _scn(motion: dict):
    return parse_scenario({**BASE, "object": {"motion": motion}})


def test_a_plate_pushed_out_of_view_is_named_with_the_time():
    # 8 cm/s sideways from 2 s: the pattern leaves the 640×480 image within a few seconds and never returns
    [w] = view_warnings(_scn({"kind": "constant_velocity", "velocity_m_per_s": [0.08, 0.0, 0.0], "start_s": 2.0}))
    assert "leaves the cameras' view at t ≈" in w and "does not come back" in w, w
    assert "(not every landmark lies inside the camera image)" in w, w  # the cause, not the start's advice
    t = float(w.split("t ≈ ")[1].split(" s")[0])
    assert 2.0 < t < 10.0, w


def test_a_plate_that_comes_back_is_named_with_both_times():
    # tilted ±80° away and back at 0.1 Hz: too oblique around the extreme, seen again after it
    [w] = view_warnings(_scn({"kind": "sinusoid", "rotation_amplitude_deg": [80.0, 0.0, 0.0], "frequency_hz": 0.1}))
    assert "at t ≈ 5.50 s (the plate is seen too obliquely" in w and "until t ≈ 9.75 s" in w, w


@pytest.mark.parametrize("path", sorted(glob.glob("pbvic/scenarios/*.toml")))
def test_no_shipped_scenario_leaves_the_view(path):
    for _, scn in load_scenario(path).experiment_list():
        assert view_warnings(scn) == []


def test_pbvic_sim_prints_the_warning_and_runs(tmp_path, capsys):
    (tmp_path / "leaving.toml").write_text(
        'name = "leaving"\nduration_s = 6.0\n[task]\nretract = false\n'
        '[object.motion]\nkind = "constant_velocity"\nangular_velocity_deg_per_s = [-12.0, 0.0, 0.0]\nstart_s = 2.0\n'
        '[[experiments]]\nname = "fusion"\nmeasurements = ["vision", "force", "joint"]\n')
    main(["sim", str(tmp_path / "leaving.toml"), "--no-render", "--no-progress", "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert "leaving.toml: warning: object.motion: the object leaves the cameras' view" in err, err
    assert (tmp_path / "out" / "summary.json").is_file()  # it ran


def test_check_scenario_returns_the_warnings_of_a_run_it_accepts():
    """The same world checks the start (refused if bad) and the run's view (said): one build, both answers."""
    scn = _scn({"kind": "constant_velocity", "angular_velocity_deg_per_s": [-12.0, 0.0, 0.0], "start_s": 2.0})
    [w] = check_scenario(scn, "tilting_away.toml")
    assert w == view_warnings(scn)[0] and "seen too obliquely" in w, w
    assert check_scenario(parse_scenario({"name": "static"})) == []
