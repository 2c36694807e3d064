"""Scenario configuration: defaults are the paper's, bad keys and values are clear errors (exit status 2)."""

import subprocess
import sys

import numpy as np
import pytest

from pbvic.config import ConfigError, Scenario, load_scenario, parse_scenario


def test_empty_scenario_takes_the_papers_values():
    s = parse_scenario({})
    assert s.impedance.matrix("K_p")[0, 0] == 1020.0
    assert s.impedance.matrix("M_o")[2, 2] == 15.0
    assert s.object.stiffness_N_per_m == 46000.0
    assert s.camera.period_ms == 38
    assert s.estimator.measurements == ["vision", "force", "joint"]
    assert s.task.cruise_speed_m_per_s == 0.01 and s.task.hold_s == 2.0


@pytest.mark.parametrize(
    "data, key, expected",
    [
        ({"object": {"kind": "cube"}}, "object.kind", "'plane' or 'sphere'"),
        ({"object": {"rpy_deg": [0, 0]}}, "object.rpy_deg", "3 numbers"),
        ({"object": {"position_m": [0, 0, float("nan")]}}, "object.position_m.2", "finite"),
        ({"object": {"radius_m": 0.5}}, "object.radius_m", "less than or equal to 0.1"),
        ({"task": {"hold": 2}}, "task.hold", "unknown key"),
        ({"tsak": {}}, "tsak", "unknown key"),
        ({"impedance": {"K_p": -3}}, "impedance", "K_p: must be symmetric positive definite"),
        ({"impedance": {"D_o": [[1, 2, 0], [0, 1, 0], [0, 0, 1]]}}, "impedance", "D_o: must be symmetric"),
        ({"estimator": {"measurements": ["force"]}}, "estimator.measurements", "must include 'vision'"),
        ({"estimator": {"contact_model": "magic"}}, "estimator.contact_model", "'constraint' or 'paper'"),
        ({"estimator": {"planner_filter_max_speed_m_per_s": -0.001}}, "estimator.planner_filter_max_speed_m_per_s",
         "greater than or equal to 0"),
        ({"estimator": {"planner_filter_max_speed_m_per_s": "fast"}}, "estimator.planner_filter_max_speed_m_per_s",
         "valid number"),
        ({"estimator": {"planner_filter_max_speed_m_per_s": float("inf")}},
         "estimator.planner_filter_max_speed_m_per_s", "finite"),
        ({"estimator": {"planner_object_max_speed_m_per_s": -0.01}}, "estimator.planner_object_max_speed_m_per_s",
         "greater than or equal to 0"),
        ({"estimator": {"planner_velocity_feedforward": "maybe"}}, "estimator.planner_velocity_feedforward",
         "valid boolean"),
        ({"estimator": {"angular_velocity_process_noise_rad2_per_s2": 0.0}},
         "estimator.angular_velocity_process_noise_rad2_per_s2", "greater than 0"),
        ({"faults": [{"kind": "occlusion", "start_s": 2, "end_s": 1, "landmarks": [1]}]}, "faults.0", "after"),
        ({"faults": [{"kind": "occlusion", "start_s": 1, "end_s": 2}]}, "faults.0", "landmarks"),
        ({"camera": {"width": 10}}, "camera.width", "greater than or equal to 64"),
        ({"seed": -1}, "seed", "greater than or equal to 0"),
    ],
)
def test_bad_values_name_the_key(data, key, expected):
    with pytest.raises(ConfigError) as info:
        parse_scenario(data, "s.toml")
    msg = str(info.value)
    assert f"s.toml: {key}" in msg and expected in msg, msg


def test_motion_shorthand_and_gain_forms():
    s = parse_scenario({"object": {"motion": "static"}, "impedance": {"K_p": [1, 2, 3], "K_o": [[2, 0.5, 0], [0.5, 2, 0], [0, 0, 1]]}})
    assert s.object.motion.kind == "static"
    assert np.allclose(np.diag(s.impedance.matrix("K_p")), [1, 2, 3])
    assert s.impedance.matrix("K_o")[0, 1] == 0.5


def test_experiments_override_the_estimator_only():
    s = parse_scenario(
        {"name": "paper", "estimator": {"contact_model": "paper"},
         "experiments": [{"name": "e1", "measurements": ["vision"]}, {"name": "e2"}]}
    )
    runs = s.experiment_list()
    assert [n for n, _ in runs] == ["e1", "e2"]
    assert runs[0][1].estimator.measurements == ["vision"]
    assert runs[1][1].estimator.measurements == ["vision", "force", "joint"]
    assert all(r.estimator.contact_model == "paper" for _, r in runs)
    assert isinstance(runs[0][1], Scenario) and runs[0][1].experiments == []


def test_file_errors(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_scenario(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("name = \n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_scenario(bad)


def test_cli_exits_2_without_traceback_on_a_bad_scenario(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\n[object]\nkind = "cube"\n')
    r = subprocess.run([sys.executable, "-m", "pbvic.cli", "sim", str(bad), "--no-render"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert "object.kind" in r.stderr and "Traceback" not in r.stderr


def test_config_defaults_are_the_librarys():
    """Each default is defined once: the config's come from the library's parameter classes."""
    from pbvic.control.controller import ControllerConfig
    from pbvic.control.impedance import ImpedanceParams
    from pbvic.control.planner import PlannerParams
    from pbvic.control.wrench import WrenchParams

    s = parse_scenario({})
    imp, P = ImpedanceParams(), PlannerParams()
    for k in ("M_p", "D_p", "K_p", "M_o", "D_o", "K_o"):
        np.testing.assert_array_equal(s.impedance.matrix(k), getattr(imp, k))
    assert (s.estimator.planner_filter_tau_s, s.estimator.planner_filter_order) == (P.tau_filter, P.filter_order)
    assert (s.task.cruise_speed_m_per_s, s.task.acceleration_m_per_s2, s.task.hold_s) == (P.v_c, P.a_c, P.t_hold)
    assert (s.task.start_height_m, -s.task.depth_m) == (P.p_i_o[2], P.p_f_o[2])
    c, C = s.control, ControllerConfig()
    assert (c.contact_force_on_N, c.contact_force_off_N, c.contact_time_on_s, c.estimate_max_age_s) == (
        C.contact_f_on, C.contact_f_off, C.contact_t_on, C.estimate_max_age)
    assert c.wrench_filter_cutoff_hz == WrenchParams().cutoff_hz


def test_the_wrench_filter_key_of_older_scenarios_still_works():
    assert parse_scenario({"ft": {"filter_cutoff_hz": 50}}).control.wrench_filter_cutoff_hz == 50.0
    with pytest.raises(ConfigError, match="give only control.wrench_filter_cutoff_hz"):
        parse_scenario({"ft": {"filter_cutoff_hz": 50}, "control": {"wrench_filter_cutoff_hz": 60}})
    with pytest.raises(ConfigError, match="control: .*hysteresis"):
        parse_scenario({"control": {"contact_force_on_N": 4.0}})
