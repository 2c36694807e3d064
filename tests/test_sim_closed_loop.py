"""Closed-loop contact control end to end in the lockstep simulation (MuJoCo world, the real tasks)."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest


from pbvic.config import Scenario, load_scenario, parse_scenario
from pbvic.report import summarise
from pbvic.runtime.lockstep import PHASES, run_experiment
from pbvic.config import scenario_dir

# a shortened paper task: 3 cm above (more than vision's error, so the arm does not hit the surface while
# it moves to the start), 3 cm press at the paper's 1 cm/s, 2 s hold, no retraction
SHORT_TASK = {"start_height_m": 0.03, "depth_m": 0.03, "cruise_speed_m_per_s": 0.01,
              "acceleration_m_per_s2": 0.02, "hold_s": 2.0, "retract": False, "settle_s": 0.3}
PAPER_CALIBRATION = {"translation_mm": [0.0, 0.0, -12.0], "rotation_deg": [0.3, 0.0, 0.0], "focal_pct": 1.0}


def short(measurements, render=False, **extra):
    data = {"name": "short", "seed": 11, "task": dict(SHORT_TASK),
            "camera": {"render": render, "calibration_error": PAPER_CALIBRATION},
            "estimator": {"measurements": measurements}}
    for k, v in extra.items():
        data.setdefault(k, {}).update(v) if isinstance(v, dict) else data.__setitem__(k, v)
    return parse_scenario(data)


@pytest.fixture(scope="module")
def fusion():
    return summarise(run_experiment(short(["vision", "force", "joint"])))


@pytest.fixture(scope="module")
def vision_only():
    return summarise(run_experiment(short(["vision"])))


def test_fusion_reaches_the_expected_force_and_surface(fusion):
    assert fusion["stable"], fusion["unstable_reason"]
    ss = fusion["steady_state"]
    assert ss["force_expected_N"] == pytest.approx(0.03 * 1020 * 46000 / 47020)
    assert abs(ss["force_error_N"]) <= 1.0, ss
    assert abs(fusion["estimate"]["surface_offset_error_mm"]) <= 1.0, fusion["estimate"]
    assert fusion["estimator"]["init_failures"] == 0


def test_vision_only_carries_the_calibration_error_into_the_force(vision_only, fusion):
    assert vision_only["stable"], vision_only["unstable_reason"]
    # the camera model's errors put the plane about 15 mm low: the press is deeper by as much
    assert vision_only["estimate"]["surface_offset_error_mm"] < -8.0
    assert vision_only["steady_state"]["force_error_N"] > 8.0
    assert vision_only["steady_state"]["force_error_N"] > fusion["steady_state"]["force_error_N"] + 7.0


def test_rendered_images_close_the_loop():
    s = summarise(run_experiment(short(["vision", "force", "joint"], render=True)))
    assert s["stable"], s["unstable_reason"]
    assert abs(s["steady_state"]["force_error_N"]) <= 1.0
    assert abs(s["estimate"]["surface_offset_error_mm"]) <= 1.0
    assert s["estimator"]["frames"] > 100 and s["estimator"]["init_failures"] == 0


def test_ft_dropout_in_contact_holds_the_arm_and_recovers():
    scn = short(["vision", "force", "joint"], faults=[])
    data = scn.model_dump()
    data["faults"] = [{"kind": "ft_dropout", "start_s": 2.8, "end_s": 3.0}]
    log = run_experiment(parse_scenario(data))
    s = summarise(log)
    assert s["controller_holds"]["wrench_status"] >= 150  # ~200 ticks without fresh F/T data were held
    fn = np.einsum("ij,ij->i", log.f_contact_true, log.n_true)
    assert fn.max() < 1.5 * s["steady_state"]["force_expected_N"]  # holding never pressed harder
    assert s["stable"], s["unstable_reason"]


@pytest.mark.slow
def test_paper_damping_bounces_on_an_elastic_surface_and_the_default_does_not():
    # MATH §6.4: D_p = 26.3 is almost undamped in contact; with the servo's lag it bounces on a surface with
    # little damping of its own (300 N·s/m) and cannot hold the press on a nearly elastic one (100 N·s/m).
    # §6.4's smallest stable value for 10 ms of delay (450) holds the press but still bounces off once at
    # the 10 mm/s touch-down; the default (1000, ζ ≈ 0.4 in contact) keeps contact from touch-down on
    d_default = float(parse_scenario({}).impedance.D_p)
    assert d_default == 1000.0
    results = {}
    for d_p in (26.3, 450.0, d_default):
        for c in (300.0, 100.0):
            scn = short(["vision", "force", "joint"], impedance={"D_p": d_p}, object={"damping_N_s_per_m": c})
            results[d_p, c] = summarise(run_experiment(scn))
    assert not results[26.3, 100.0]["stable"], results[26.3, 100.0]["steady_state"]
    assert results[26.3, 300.0]["contact_losses"] >= results[450.0, 300.0]["contact_losses"] + 2
    assert results[450.0, 300.0]["contact_losses_in_press"] >= 1
    assert results[d_default, 300.0]["contact_losses_in_press"] == 0
    for d_p in (450.0, d_default):
        for c in (300.0, 100.0):
            assert results[d_p, c]["stable"], results[d_p, c]["unstable_reason"]
            assert abs(results[d_p, c]["steady_state"]["force_error_N"]) <= 1.0


# extrinsic errors up to 25 mm and 1.5°, focal errors up to 2 % (issue: the hold must be a hold)
CALIBRATION_SWEEP = [
    ((0.0, 0.0, -25.0), (1.5, 0.0, 0.0), 2.0),
    ((0.0, 0.0, 25.0), (-1.5, 0.0, 0.0), -2.0),
    ((25.0, 0.0, 0.0), (0.0, 1.5, 0.0), 2.0),
    ((-15.0, 20.0, -10.0), (0.8, -1.0, 0.6), -2.0),
]


@pytest.mark.slow
@pytest.mark.parametrize("translation_mm,rotation_deg,focal_pct", CALIBRATION_SWEEP)
def test_the_hold_is_a_hold_whatever_the_first_contact_corrects(translation_mm, rotation_deg, focal_pct):
    """The paper's experiment 2 (rendered, full task) with large calibration errors: the first contact
    corrects the plane by up to ~3 cm; the press is re-planned, the hold starts once it has settled and
    lasts hold_s, the force is within 1 N of expected with under 1 N p-p, and the tool never leaves the
    surface between touch-down and retraction."""
    scn = parse_scenario({"name": "calibration_sweep", "seed": 1, "camera": {"calibration_error": {
        "translation_mm": list(translation_mm), "rotation_deg": list(rotation_deg), "focal_pct": focal_pct}}})
    log = run_experiment(scn, name="experiment2_fusion", render=True)
    s = summarise(log)
    assert s["stable"], s["unstable_reason"]
    ss = s["steady_state"]
    assert abs(ss["force_error_N"]) <= 1.0, ss
    assert ss["force_ripple_pp_N"] < 1.0, ss
    assert s["contact_losses_in_press"] == 0, s
    assert s["hold_start_s"] is not None and not s["hold_timeout"]
    hold = log.t[log.phase == PHASES.index("hold")]
    assert hold[-1] - hold[0] == pytest.approx(scn.task.hold_s, abs=0.002)
    assert s["estimator"]["init_failures"] == 0


def test_a_controller_fault_in_the_loop_holds_and_is_reported():
    # gains the loader refuses (impedance.K_p: too stiff for the 1 ms step), built around its check: the
    # loop must not crash, it holds the last safe command and the summary says why
    scn = Scenario.model_validate({"impedance": {"K_p": 1e9}, "camera": {"render": False}})
    log = run_experiment(scn, duration_s=3.0)
    s = summarise(log)
    assert not s["stable"] and "controller fault" in s["unstable_reason"], s["unstable_reason"]
    assert s["controller_fault"].startswith("impedance") and s["controller_holds"]["state_nonfinite"] > 100
    assert log.t[-1] == pytest.approx(3.0, abs=0.002)  # ran to the end


def test_shipped_scenarios_parse():
    names = sorted(p.stem for p in scenario_dir().glob("*.toml"))
    shipped = {"paper", "tilted_plane", "sphere", "moving_plane", "occlusion", "turning_plate", "tilting_plate",
               "pushing_plate", "two_cameras"}
    assert shipped <= set(names)
    for p in scenario_dir().glob("*.toml"):
        load_scenario(p)


@pytest.mark.parametrize("path", sorted(scenario_dir().glob("*.toml")), ids=lambda p: p.stem)
def test_shipped_scenarios_start_from_rendered_images_within_a_second(path):
    # issue 7: the rendered tilted plane never initialised while every test ran the feature-level camera
    from scipy.spatial.transform import Rotation

    for name, exp in load_scenario(path).experiment_list():
        assert exp.camera.render, "shipped scenarios run rendered images"
        log = run_experiment(exp, name=name, render=True, duration_s=1.2)
        s = summarise(log)
        assert log.t_est is not None and log.t_est[0] <= 1.0, (name, s["estimator"])
        assert s["estimator"]["frames"] >= 25  # and then an estimate from every frame
        # the start: the pose PnP gives (weak along the ray; the paper's calibration error adds ~15 mm),
        # in the orientation of the plate, not its 180° twin
        assert np.linalg.norm(log.o_est[0] - log.o_true[0]) < 0.03, name
        rot = Rotation.from_quat(log.q_est[0][[1, 2, 3, 0]]).inv() * Rotation.from_quat(log.q_true[0][[1, 2, 3, 0]])
        assert math.degrees(rot.magnitude()) < 2.0, name


@pytest.mark.slow
@pytest.mark.parametrize("name", ["tilted_plane", "sphere", "moving_plane", "occlusion", "paper_damping",
                                  "turning_plate", "tilting_plate", "pushing_plate", "two_cameras"])
def test_shipped_scenarios_are_stable_with_fusion(name):
    scn = load_scenario(scenario_dir() / f"{name}.toml")
    log = run_experiment(scn, render=False)
    s = summarise(log)
    assert s["stable"], s["unstable_reason"]
    assert abs(s["steady_state"]["force_error_N"]) <= 2.0, s["steady_state"]


@pytest.mark.slow
@pytest.mark.parametrize("name", ["turning_plate", "tilting_plate", "pushing_plate"])
def test_the_moving_plates_are_stable_rendered(name):
    """The default path of `pbvic sim` (rendered images): a plate turning about its normal at 1°/s, one tilting
    ±2° and one pushed along its normal at 2 mm/s through the hold, pressed within 0.5 N; the estimate's twist
    is the object's within what the README states."""
    scn = load_scenario(scenario_dir() / f"{name}.toml")
    s = summarise(run_experiment(scn, render=True))
    assert s["stable"], s["unstable_reason"]
    assert abs(s["steady_state"]["force_error_N"]) <= 0.5, s["steady_state"]
    assert s["estimate"]["velocity_error_mm_per_s"] < 0.5, s["estimate"]
    assert s["estimate"]["angular_velocity_error_deg_per_s"] < 0.3, s["estimate"]


def test_cli_sim_writes_the_summary_contract(tmp_path):
    scn = tmp_path / "short.toml"
    scn.write_text(
        'name = "short"\nseed = 3\n[task]\nstart_height_m = 0.02\ndepth_m = 0.02\ncruise_speed_m_per_s = 0.02\n'
        'acceleration_m_per_s2 = 0.05\nhold_s = 1.1\nretract = false\nsettle_s = 0.3\n'
    )
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "pbvic.cli", "sim", str(scn), "--no-render", "--no-progress", "--out", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    summary = json.loads((out / "summary.json").read_text())
    (e,) = summary["experiments"]
    for key in ("name", "scenario", "measurements", "contact_model", "stable", "peak_force_N", "steady_state",
                "estimate", "sim_time_s", "wall_time_s", "real_time_factor"):
        assert key in e
    for key in ("force_normal_N", "force_expected_N", "force_error_N", "moment_norm_Nm"):
        assert math.isfinite(e["steady_state"][key])
    for key in ("surface_offset_error_mm", "normal_error_deg", "position_error_mm", "rotation_error_deg",
                "velocity_error_mm_per_s", "angular_velocity_error_deg_per_s"):
        assert math.isfinite(e["estimate"][key])
    assert (out / e["figure"]).stat().st_size > 10_000
    assert (out / "estimate_error.png").exists() and (out / "recording.mcap").stat().st_size > 1000


def test_recording_holds_the_joint_motion(tmp_path):
    from pbvic.telemetry.recording import Recorder, read_recording

    scn = short(["vision"], task={"hold_s": 0.2})
    with Recorder(tmp_path / "r.mcap") as rec:
        log = run_experiment(scn, recorder=rec, topic_prefix="t", duration_s=3.0)
    q = np.array([m["q"] for _, _, m in read_recording(tmp_path / "r.mcap", topics=["t/control"])])
    assert q.shape == (log.t.size, 6)
    assert np.ptp(q, axis=0).max() > 0.01  # the arm moved to the start pose and down: the joints changed


def test_cli_bench_reports_the_simulation_real_time_factors():
    r = subprocess.run([sys.executable, "-m", "pbvic.cli", "bench", "--quick", "--only", "bench_sim"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["errors"] == {}
    # rendering costs: the feature-level camera must be the faster of the two
    assert 0.0 < doc["sim_rtf_render"] < doc["sim_rtf_features"]
    # the compiled tick and filter beside their references, the same run
    assert 0.0 < doc["sim_rtf_features_reference"] < doc["sim_rtf_features"]
    info = doc["sim_rtf_info"]
    assert info["scenario"] == "paper/experiment2_fusion" and info["runs"] == 1 and info["python_ref_us"] > 0.0
    # each compiled run scaled by the interpreter's speed around it, the median reported
    assert len(info["features_at_python_ref_0_63_runs"]) == 1
    assert info["features_at_python_ref_0_63"] == pytest.approx(info["features_at_python_ref_0_63_runs"][0], abs=0.01)
    assert "sim_rtf_features" in r.stderr  # the table
