"""Malformed and impossible scenario files: each is a configuration error that names the key, exit status
2, no traceback, and nothing is run (README: "A wrong key or value is an error that names it")."""

import subprocess
import sys

import pytest


from pbvic.cli import main

# name: (file contents, text the error must contain: the key, and what to change)
CASES = {
    "unknown_top_level_key": ('speed = 3\n', "speed: unknown key"),
    "misspelt_key": ('[object]\nstifness_N_per_m = 1000\n', "object.stifness_N_per_m: unknown key"),
    "unknown_section": ('[tsak]\nhold_s = 1\n', "tsak: unknown key"),
    "wrong_type": ('seed = "one"\n', "seed:"),
    "negative_stiffness": ('[object]\nstiffness_N_per_m = -5\n', "object.stiffness_N_per_m"),
    "short_vector": ('[object]\nposition_m = [0.86, 0]\n', "object.position_m"),
    "nan_in_vector": ('[object]\nposition_m = [nan, 0, 0.3]\n', "object.position_m.0"),
    "infinite_hold": ('[task]\nhold_s = inf\n', "task.hold_s"),
    "unknown_kind": ('[object]\nkind = "cube"\n', "object.kind"),
    "not_toml": ('name = \n', "not valid TOML"),
    "gain_not_spd": ('[impedance]\nK_p = [[1, 2, 0], [2, 1, 0], [0, 0, 1]]\n', "K_p: must be symmetric positive definite"),
    "stiffness_the_step_cannot_integrate": ('[impedance]\nK_p = 1e9\n', "impedance.K_p: too stiff for the 1 ms control step"),
    "damping_the_step_cannot_integrate": ('[impedance]\nD_p = 30000\n', "impedance.D_p: too much damping"),
    "rotational_stiffness_too_high": ('[impedance]\nK_o = 1e7\n', "impedance.K_o: too stiff"),
    "light_mass_for_the_contact": ('[impedance]\nM_p = 0.1\n', "raise impedance.M_p"),
    "press_beyond_the_sensor_range": ('[task]\ndepth_m = 0.8\n', "task.depth_m: the press asks for"),
    "press_beyond_a_small_sensor": ('[ft]\nrange_force_N = 40\n', "ft.range_force_N"),
    "object_out_of_reach": ('[object]\nposition_m = [5, 0, 0.3]\n', "object.position_m / object.rpy_deg: the arm cannot reach"),
    "object_turned_away": ('[object]\nrpy_deg = [0, 95, 0]\n', "object.position_m / object.rpy_deg"),
    "plate_seen_edge_on": ('[object]\nrpy_deg = [0, -84, 0]\n', "object.rpy_deg: the plate is seen too obliquely"),
    "object_leaves_the_reach": ('[object.motion]\nkind = "constant_velocity"\nvelocity_m_per_s = [0.05, 0, 0]\n',
                                "cannot reach the contact pose at t ="),
    "fault_ends_before_it_starts": ('[[faults]]\nkind = "camera_dropout"\nstart_s = 3\nend_s = 2\n', "faults.0"),
    "occlusion_without_landmarks": ('[[faults]]\nkind = "occlusion"\nstart_s = 1\nend_s = 2\n', "landmarks"),
    "landmark_index_out_of_range": ('[[faults]]\nkind = "occlusion"\nstart_s = 1\nend_s = 2\nlandmarks = [9]\n',
                                    "faults.0.landmarks.0"),
    "camera_period_too_short": ('[camera]\nperiod_ms = 1\n', "camera.period_ms"),
    "estimator_without_vision": ('[estimator]\nmeasurements = ["force", "joint"]\n', "estimator.measurements"),
    "unknown_measurement": ('[[experiments]]\nname = "e"\nmeasurements = ["vision", "sonar"]\n', "experiments.0.measurements"),
    "focal_error_out_of_range": ('[camera.calibration_error]\nfocal_pct = 80\n', "camera.calibration_error.focal_pct"),
    "settle_window_zero": ('[task]\nhold_settle_window_s = 0\n', "task.hold_settle_window_s"),
    "negative_wait": ('[task]\nhold_wait_max_s = -1\n', "task.hold_wait_max_s"),
    "force_limit_above_the_sensor_range": ('[safety]\nforce_limit_N = 150\n',
                                           "safety.force_limit_N: must be below the F/T sensor's range"),
    "force_limit_below_the_press": ('[safety]\nforce_limit_N = 40\n', "safety.force_limit_N: the press asks for"),
    "unknown_force_action": ('[safety]\nforce_action = "run"\n', "safety.force_action"),
    "packet_loss_without_probability": ('[[faults]]\nkind = "ft_packet_loss"\nstart_s = 1\nend_s = 2\n',
                                        "faults.0: 'probability'"),
    "probability_on_a_dropout": ('[[faults]]\nkind = "ft_dropout"\nstart_s = 1\nend_s = 2\nprobability = 0.1\n',
                                 "faults.0: 'probability'"),
    "loss_probability_above_one": ('[[faults]]\nkind = "ft_packet_loss"\nstart_s = 1\nend_s = 2\nprobability = 2\n',
                                   "faults.0.probability"),
    "short_angular_velocity": ('[object.motion]\nkind = "constant_velocity"\nangular_velocity_deg_per_s = [0, 3]\n',
                               "object.motion.angular_velocity_deg_per_s"),
    "nan_rotation_amplitude": ('[object.motion]\nkind = "sinusoid"\nrotation_amplitude_deg = [nan, 0, 0]\n',
                               "object.motion.rotation_amplitude_deg.0"),
    "rotation_centre_not_a_vector": ('[object.motion]\nrotation_center_m = "middle"\n',
                                     "object.motion.rotation_center_m"),
    "object_turns_out_of_reach": ('[object.motion]\nkind = "constant_velocity"\n'
                                  'angular_velocity_deg_per_s = [0, 0, 10]\nrotation_center_m = [1.0, 0, 0]\n',
                                  "cannot reach the contact pose at t ="),
    "motion_window_reversed": ('[object.motion]\nkind = "constant_velocity"\nstart_s = 3\nend_s = 2\n',
                               "object.motion: end_s (2.0) must be after start_s (3.0)"),
}


def _run(path, capsys):
    rc = main(["sim", str(path), "--no-render", "--no-progress", "--out", str(path.parent / "out")])
    return rc, capsys.readouterr().err


@pytest.mark.parametrize("name", sorted(CASES))
def test_bad_scenario_names_the_key_and_exits_2(name, tmp_path, capsys):
    text, expected = CASES[name]
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    rc, err = _run(path, capsys)
    assert rc == 2, err
    assert "configuration error" in err and expected in err, err
    assert "Traceback" not in err
    assert not (tmp_path / "out" / "summary.json").exists()  # nothing ran


def test_binary_and_missing_files(tmp_path, capsys):
    binary = tmp_path / "image.toml"
    binary.write_bytes(bytes(range(256)) * 4)
    rc, err = _run(binary, capsys)
    assert rc == 2 and "not a text file" in err and "image.toml" in err, err
    rc, err = _run(tmp_path / "missing.toml", capsys)
    assert rc == 2 and "cannot read" in err, err


def test_every_file_is_checked_before_the_first_run(tmp_path, capsys):
    good = tmp_path / "good.toml"
    good.write_text('name = "good"\n')
    bad = tmp_path / "far.toml"
    bad.write_text(CASES["object_out_of_reach"][0])
    rc = main(["sim", str(good), str(bad), "--no-render", "--no-progress", "--out", str(tmp_path / "out")])
    assert rc == 2 and "far.toml" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("name", ["misspelt_key", "stiffness_the_step_cannot_integrate", "object_out_of_reach"])
def test_the_command_exits_2_without_traceback(name, tmp_path):
    path = tmp_path / f"{name}.toml"
    path.write_text(CASES[name][0])
    r = subprocess.run([sys.executable, "-m", "pbvic.cli", "sim", str(path), "--no-render", "--no-progress",
                        "--out", str(tmp_path / "out")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert CASES[name][1] in r.stderr and "Traceback" not in r.stderr
