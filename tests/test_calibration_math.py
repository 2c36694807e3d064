"""Calibration without MuJoCo: board specs and detection, the intrinsics' refusals, the eye-to-hand and tool
load solvers on synthetic data, the deployment-section editor, recordings, the scenario's calibrated camera."""

from __future__ import annotations

import json
import math
import tomllib

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calibration_views import K_640, T, board_facing, intrinsics_views, rot, synthetic_view
from pbvic.calibration import CalibrationError
from pbvic.calibration.board import Checkerboard, CharucoBoard, parse_board
from pbvic.calibration.config_edit import apply_section, replace_section
from pbvic.calibration.handeye import rotation_spread, rot_to_rpy_deg, solve_eye_to_hand
from pbvic.calibration.intrinsics import IntrinsicsResult, calibrate_intrinsics
from pbvic.calibration.recording import Recording
from pbvic.calibration.toolload import solve_tool_load
from pbvic.config import ConfigError, parse_scenario
from pbvic.spatial import rpy_to_rot

CHECKER = parse_board("checkerboard:10x7:30")
CHARUCO = parse_board("charuco:8x6:40:30")


# --- board specs ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("text, board", [
    ("checkerboard:10x7:30", Checkerboard(10, 7, 0.03)),
    ("checkerboard:9x6:24.5mm", Checkerboard(9, 6, 0.0245)),
    ("CHECKERBOARD:4x3:100", Checkerboard(4, 3, 0.1)),
    ("charuco:8x6:40:30", CharucoBoard(8, 6, 0.04, 0.03, "DICT_5X5_100")),
    ("charuco:8x6:40mm:30mm:DICT_4X4_50:legacy", CharucoBoard(8, 6, 0.04, 0.03, "DICT_4X4_50", True)),
])
def test_board_specs_parse_and_round_trip(text, board):
    assert parse_board(text) == board
    assert parse_board(board.spec) == board


@pytest.mark.parametrize("text, says", [
    ("chessboard:10x7:30", "expected checkerboard:"), ("checkerboard:10x7", "expected checkerboard:"),
    ("checkerboard:2x7:30", "3 to 100 squares"), ("checkerboard:10x7:0", "0 < size"),
    ("checkerboard:10x7:30:20", "no markers"), ("charuco:8x6:40", "marker size"),
    ("charuco:8x6:40:45", "smaller than"), ("charuco:8x6:40:30:DICT_9X9_1", "unknown ArUco dictionary"),
    ("charuco:20x20:40:30:DICT_4X4_50", "take a larger dictionary"),
])
def test_bad_board_specs_say_what_is_expected(text, says):
    with pytest.raises(CalibrationError, match=says):
        parse_board(text)


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=40))
def test_board_spec_parser_never_raises_anything_else(text):
    try:
        b = parse_board(text)
    except CalibrationError:
        return
    assert parse_board(b.spec) == b


def test_checkerboard_orientation_is_fixed_by_the_square_colours():
    """Turned by 180° in the image, OpenCV may list the corners from the other end: corner k still comes
    out at the same printed corner."""
    pose = board_facing(CHECKER, 0.6, 10, -15, 0)
    img = synthetic_view(CHECKER, pose)
    uv_true = cv2.projectPoints(CHECKER.corner_points(), cv2.Rodrigues(pose[:3, :3])[0], pose[:3, 3], K_640,
                                None)[0].reshape(-1, 2)
    for image, expected in ((img, uv_true), (img[::-1, ::-1].copy(), np.array([639, 479]) - uv_true)):
        v = CHECKER.detect(image)
        assert v is not None
        assert np.abs(v.image_points - expected).max() < 0.3
    assert CHECKER.orientation_unique and not parse_board("checkerboard:9x7:30").orientation_unique


def test_charuco_corners_carry_their_ids():
    pose = board_facing(CHARUCO, 0.7, -20, 10, 30)
    v = CHARUCO.detect(synthetic_view(CHARUCO, pose))
    uv = cv2.projectPoints(v.object_points, cv2.Rodrigues(pose[:3, :3])[0], pose[:3, 3], K_640, None)[0]
    assert len(v) >= 0.75 * CHARUCO.corner_count  # a marker or two may go unread at this tilt
    assert np.all(np.diff(v.ids) > 0) and np.allclose(v.object_points, CHARUCO.corner_points(v.ids))
    assert np.abs(uv.reshape(-1, 2) - v.image_points).max() < 0.3


def test_a_mismatched_spec_is_named_with_what_the_image_shows():
    img = synthetic_view(CHECKER, board_facing(CHECKER, 0.6))
    assert parse_board("checkerboard:9x7:30").detect(img) is None
    assert "10×7 squares, not 9×7" in parse_board("checkerboard:9x7:30").diagnose(img)
    assert "plain checkerboard of 10×7" in CHARUCO.diagnose(img)
    with pytest.raises(CalibrationError, match="spec does not match the images.*10×7 squares, not 9×7"):
        calibrate_intrinsics([("a", img)], parse_board("checkerboard:9x7:30"))


# --- intrinsics ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("board", [CHECKER, CHARUCO], ids=["checkerboard", "charuco"])
def test_intrinsics_from_synthetic_views(board):
    views, _ = intrinsics_views(board)
    r = calibrate_intrinsics(views, board)
    assert abs(r.fx / 600.0 - 1) < 0.003 and abs(r.fy / 600.0 - 1) < 0.003
    assert abs(r.cx - 319.5) < 1.0 and abs(r.cy - 239.5) < 1.0
    assert r.rms_px < 0.2 and len(r.views) == 10 and not r.skipped
    assert 0.3 < r.coverage <= 1.0
    assert (r.coverage < 0.5) == any("cover only" in w for w in r.warnings)
    back = IntrinsicsResult.from_dict(json.loads(json.dumps(r.to_dict())))
    assert back.camera_keys() == r.camera_keys()
    assert "RMS reprojection error" in r.report()


def test_intrinsics_refuse_images_without_a_board():
    blank = np.full((480, 640), 90, np.uint8)
    with pytest.raises(CalibrationError, match="no image shows a checkerboard of 10×7.*add images"):
        calibrate_intrinsics([("empty", blank), ("empty2", blank)], CHECKER)


def test_intrinsics_refuse_too_few_views():
    views, _ = intrinsics_views(CHECKER)
    with pytest.raises(CalibrationError, match="only 4 image.*at least 6"):
        calibrate_intrinsics(views[:4], CHECKER)


def test_intrinsics_skip_views_without_the_board_and_say_so():
    views, _ = intrinsics_views(CHECKER)
    r = calibrate_intrinsics(views + [("empty", np.zeros((480, 640), np.uint8))], CHECKER)
    assert [n for n, _ in r.skipped] == ["empty"] and len(r.views) == 10


def test_intrinsics_refuse_fronto_parallel_views():
    poses = [board_facing(CHECKER, d, 0, 0, rz, sh) for d, rz, sh in
             ((0.5, 0, (0, 0)), (0.55, 10, (-0.05, 0)), (0.6, -10, (0.05, 0)), (0.5, 5, (0, 0.04)),
              (0.65, 0, (0, -0.04)), (0.6, 90, (0, 0)), (0.7, -5, (0.03, 0.03)))]
    views = [(f"v{i}", synthetic_view(CHECKER, P)) for i, P in enumerate(poses)]
    with pytest.raises(CalibrationError, match="nearly fronto-parallel.*tilted by 20–45°"):
        calibrate_intrinsics(views, CHECKER)


def test_intrinsics_refuse_tilts_about_one_axis_only():
    poses = [board_facing(CHECKER, 0.6, rx, 0, 0, (0, y)) for rx, y in
             ((0, 0), (25, -0.04), (-25, 0.04), (35, 0), (-35, 0), (15, 0.03), (-15, -0.03))]
    views = [(f"v{i}", synthetic_view(CHECKER, P)) for i, P in enumerate(poses)]
    with pytest.raises(CalibrationError, match="vertical axis.*fx is not observable"):
        calibrate_intrinsics(views, CHECKER)


def test_intrinsics_refuse_images_of_different_sizes():
    views, _ = intrinsics_views(CHECKER)
    views[3] = ("small", cv2.resize(views[3][1], (320, 240)))
    with pytest.raises(CalibrationError, match="small: 320×240 px, the other images are 640×480"):
        calibrate_intrinsics(views, CHECKER)


# --- eye-to-hand --------------------------------------------------------------------------------------------
BASE_T_CAM = T(rpy_to_rot(np.radians([-130.0, 0.5, 1.0])), [0.86, -0.92, 1.07])
GRIPPER_T_BOARD = T(rot(170, 20, 5), [0.05, -0.08, 0.20])


def _robot_views(deltas, noise_px=0.05, seed=0, K=K_640):
    """Robot poses (flange) putting the board ~0.75 m in front of BASE_T_CAM, turned by ``deltas``, and the
    board's corners the camera sees (projected + noise)."""
    from pbvic.calibration.board import BoardView

    rng = np.random.default_rng(seed)
    Bs, views = [], []
    for rx, ry, rz, dx, dy, dz in deltas:
        cam_T_board = board_facing(CHECKER, 0.75 + dz, rx, ry, rz, (dx, dy))
        base_T_board = BASE_T_CAM @ cam_T_board
        Bs.append(base_T_board @ np.linalg.inv(GRIPPER_T_BOARD))
        obj = CHECKER.corner_points()
        uv = cv2.projectPoints(obj, cv2.Rodrigues(cam_T_board[:3, :3])[0], cam_T_board[:3, 3], K, None)[0]
        uv = uv.reshape(-1, 2) + noise_px * rng.standard_normal((len(obj), 2))
        views.append(BoardView(np.arange(len(obj)), obj, uv))
    return Bs, views


DELTAS = [(0, 0, 0, 0, 0, 0), (20, 0, 0, 0, 0.03, 0), (-20, 0, 0, 0, -0.03, 0.05), (0, 25, 0, 0.05, 0, 0),
          (0, -25, 0, -0.05, 0, -0.05), (15, 15, 30, 0.03, 0.02, 0), (-15, 15, -30, -0.03, 0.02, 0.08),
          (10, -20, 45, 0, -0.02, -0.05)]


def _pose_error(A, B):
    dp = np.linalg.norm(A[:3, 3] - B[:3, 3])
    dth = math.degrees(np.linalg.norm(cv2.Rodrigues(A[:3, :3].T @ B[:3, :3])[0]))
    return dp, dth


def test_eye_to_hand_recovers_both_transforms():
    Bs, views = _robot_views(DELTAS)
    r = solve_eye_to_hand(Bs, views, K_640, np.zeros(5), CHECKER.spec)
    dp, dth = _pose_error(r.base_T_cam, BASE_T_CAM)
    assert dp < 0.5e-3 and dth < 0.02
    dp, dth = _pose_error(r.gripper_T_target, GRIPPER_T_BOARD)
    assert dp < 1e-3 and dth < 0.05
    assert r.rms_px < 0.1 and not any(p.outlier for p in r.poses)
    assert all(s < 0.5 for s in r.std_position_mm) and all(s < 0.05 for s in r.std_rotation_deg)
    keys = r.camera_keys()
    assert np.allclose(rpy_to_rot(np.radians(keys["rpy_deg"])), r.base_T_cam[:3, :3], atol=1e-6)
    assert np.allclose(keys["position_m"], r.base_T_cam[:3, 3], atol=1e-6)


def test_eye_to_hand_leaves_out_a_pose_with_a_wrong_joint_reading():
    Bs, views = _robot_views(DELTAS)
    Bs[3] = Bs[3] @ T(rot(0, 0, 2.0), [0.004, 0, 0])  # the robot reported another pose
    r = solve_eye_to_hand(Bs, views, K_640, np.zeros(5), CHECKER.spec)
    assert [p.name for p in r.poses if p.outlier] == ["pose_003"]
    dp, dth = _pose_error(r.base_T_cam, BASE_T_CAM)
    assert dp < 0.5e-3 and dth < 0.02
    assert "outlier" in r.report()


def test_eye_to_hand_refuses_rotations_about_one_axis():
    Bs, views = _robot_views([(0, 0, rz, 0, 0, 0) for rz in (0, 20, 40, -20, -40, 60)])
    with pytest.raises(CalibrationError, match="about one axis only.*perpendicular axis"):
        solve_eye_to_hand(Bs, views, K_640, np.zeros(5))


def test_eye_to_hand_refuses_translations_only():
    Bs, views = _robot_views([(0, 0, 0, dx, dy, dz) for dx, dy, dz in
                              ((0, 0, 0), (0.05, 0, 0), (0, 0.05, 0), (0, 0, 0.1), (-0.05, -0.03, -0.05))])
    with pytest.raises(CalibrationError, match="barely rotate.*two different axes"):
        solve_eye_to_hand(Bs, views, K_640, np.zeros(5))


def test_eye_to_hand_refuses_too_few_views_of_the_board():
    Bs, views = _robot_views(DELTAS[:5])
    views[1] = views[2] = None
    with pytest.raises(CalibrationError, match="only 3 of 5 poses.*add poses"):
        solve_eye_to_hand(Bs, views, K_640, np.zeros(5))


def test_rotation_spread_and_rpy():
    Rs = [rot(0, 0, a) for a in (-10, 0, 10)]
    s, axes = rotation_spread(Rs)
    assert s[0] == pytest.approx(math.sqrt(200 / 3), rel=1e-6) and s[1] < 1e-9
    assert abs(abs(axes[2, 0]) - 1) < 1e-9
    R = rpy_to_rot(np.radians([-130.0, 12.0, 170.0]))
    assert np.allclose(rpy_to_rot(np.radians(rot_to_rpy_deg(R))), R, atol=1e-12)


# --- tool load ----------------------------------------------------------------------------------------------
def _static_readings(Rs, m=0.85, c=(0.01, -0.008, 0.055), bf=(1.5, -2.0, 0.8), bt=(0.05, -0.03, 0.02),
                     noise=(0.0, 0.0), seed=0):
    rng = np.random.default_rng(seed)
    g = np.array([0.0, 0.0, -9.81])
    F, Tq = [], []
    for R in Rs:
        fg = m * R.T @ g
        F.append(np.array(bf) + fg + noise[0] * rng.standard_normal(3))
        Tq.append(np.array(bt) + np.cross(c, fg) + noise[1] * rng.standard_normal(3))
    return np.array(F), np.array(Tq)


SPREAD = [rot(180, 0, 0), rot(180, 45, 0), rot(180, -45, 60), rot(135, 0, -60), rot(225, 0, 120), rot(90, 0, 0),
          rot(180, 90, 90)]


def test_tool_load_recovers_mass_centre_and_bias():
    F, Tq = _static_readings(SPREAD)
    r = solve_tool_load(np.array(SPREAD), F, Tq)
    assert r.mass_kg == pytest.approx(0.85, abs=1e-9)
    assert np.allclose(r.com_m, (0.01, -0.008, 0.055), atol=1e-9)
    assert np.allclose(r.bias_force_N, (1.5, -2.0, 0.8), atol=1e-9)
    assert np.allclose(r.bias_torque_Nm, (0.05, -0.03, 0.02), atol=1e-9)
    assert r.condition_force < 5 and r.condition_torque < 10 and r.residual_force_N < 1e-9
    assert r.tool_keys() == {"mass_kg": 0.85, "com_m": [0.01, -0.008, 0.055]}


def test_tool_load_refuses_poses_that_only_spin_the_stick_about_gravity():
    Rs = np.array([rot(180, 0, a) for a in (0, 60, 120, 180, 240)])
    F, Tq = _static_readings(Rs)
    with pytest.raises(CalibrationError, match="within 0° of one direction.*tilted by 45–90°"):
        solve_tool_load(Rs, F, Tq)


def test_tool_load_refuses_too_few_poses_and_bad_readings():
    F, Tq = _static_readings(SPREAD[:3])
    with pytest.raises(CalibrationError, match="only 3 static pose"):
        solve_tool_load(np.array(SPREAD[:3]), F, Tq)
    F, Tq = _static_readings(SPREAD)
    F[2, 1] = np.nan
    with pytest.raises(CalibrationError, match="non-finite"):
        solve_tool_load(np.array(SPREAD), F, Tq)


# --- deployment section editing -----------------------------------------------------------------------------
DEPLOY = """# the cell
robot = "cell"  # a comment that stays

[tool]
mass_kg = 0.6
tip_radius_m = 0.012   # measured

[devices.arm]
kind = "sim"

[devices.ft]
kind = "sim"

[devices.camera]
kind = "sim"

[simulation]
scenario = "sc.toml"
"""


def test_a_section_is_merged_in_place_and_the_rest_kept(tmp_path):
    new = replace_section(DEPLOY, "tool", {"mass_kg": 0.8512, "com_m": [0.01, -0.008, 0.055]},
                          "written by pbvic calibrate ft")
    data = tomllib.loads(new)
    assert data["tool"] == {"mass_kg": 0.8512, "tip_radius_m": 0.012, "com_m": [0.01, -0.008, 0.055]}
    assert new.startswith('# the cell\nrobot = "cell"  # a comment that stays\n\n'
                          '# written by pbvic calibrate ft\n[tool]\nmass_kg = 0.8512\ntip_radius_m = 0.012   # measured\ncom_m = [0.01, -0.008, 0.055]\n\n')
    assert new.endswith(DEPLOY[DEPLOY.index("[devices.arm]"):])
    again = replace_section(new, "tool", {"mass_kg": 0.9}, "written by pbvic calibrate ft")
    assert again.count("# written by pbvic calibrate") == 1 and tomllib.loads(again)["tool"]["mass_kg"] == 0.9


def test_a_missing_section_is_appended_and_dotted_keys_refused():
    new = replace_section(DEPLOY, "camera", {"width": 640, "fx": 579.4}, "stamp")
    assert new.startswith(DEPLOY) and tomllib.loads(new)["camera"] == {"width": 640, "fx": 579.4}
    with pytest.raises(CalibrationError, match="without a \\[tool\\] table.*by hand"):
        replace_section('robot = "x"\ntool.mass_kg = 1.0\n', "tool", {"mass_kg": 0.5})
    with pytest.raises(CalibrationError, match="not valid TOML"):
        replace_section("robot = \n", "tool", {"mass_kg": 0.5})


@settings(max_examples=100, deadline=None)
@given(st.floats(0.0, 20.0, allow_nan=False), st.lists(st.floats(-1.0, 1.0, allow_nan=False), min_size=3, max_size=3))
def test_written_values_read_back_exactly(mass, com):
    data = tomllib.loads(replace_section(DEPLOY, "tool", {"mass_kg": mass, "com_m": com}))
    assert data["tool"]["mass_kg"] == mass and data["tool"]["com_m"] == com


def test_apply_section_shows_a_diff_and_writes_only_when_asked(tmp_path):
    (tmp_path / "sc.toml").write_text("")
    cfg = tmp_path / "cell.toml"
    cfg.write_text(DEPLOY)
    diff, written = apply_section(cfg, "tool", {"mass_kg": 0.85})
    assert written is None and "-mass_kg = 0.6\n+mass_kg = 0.85" in diff and cfg.read_text() == DEPLOY
    out = tmp_path / "new" / "cell.toml"
    with pytest.raises(CalibrationError, match="(?s)would not be valid.*simulation.scenario: file not found"):
        apply_section(cfg, "tool", {"mass_kg": 0.85}, output=out)  # sc.toml is not beside it
    (tmp_path / "new").mkdir()
    (tmp_path / "new" / "sc.toml").write_text("")
    _, written = apply_section(cfg, "tool", {"mass_kg": 0.85}, output=out)
    assert written == out and tomllib.loads(out.read_text())["tool"]["mass_kg"] == 0.85
    with pytest.raises(CalibrationError, match="exists; choose a new path"):
        apply_section(cfg, "tool", {"mass_kg": 0.85}, output=out)
    with pytest.raises(CalibrationError, match="(?s)would not be valid.*tool.mass_kg"):
        apply_section(cfg, "tool", {"mass_kg": -1.0}, write=True)
    _, written = apply_section(cfg, "tool", {"mass_kg": 0.85}, write=True)
    assert written == cfg and tomllib.loads(cfg.read_text())["tool"]["mass_kg"] == 0.85


# --- recordings ---------------------------------------------------------------------------------------------
def test_recordings_are_never_overwritten_and_bad_ones_are_named(tmp_path):
    rec = Recording.create(tmp_path / "r", "ft", samples="samples.npz")
    with pytest.raises(CalibrationError, match="exists and is not an empty folder"):
        Recording.create(tmp_path / "r", "ft")
    with pytest.raises(CalibrationError, match="a recording of 'ft', not of 'extrinsics'"):
        Recording.open(tmp_path / "r", "extrinsics")
    assert Recording.open(rec.path, "ft").manifest["samples"] == "samples.npz"
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "manifest.json").write_text("{not json")
    with pytest.raises(CalibrationError, match="not readable JSON"):
        Recording.open(tmp_path / "bad", "ft")
    (tmp_path / "bad" / "manifest.json").write_text('{"kind": "ft"}')
    with pytest.raises(CalibrationError, match="not a version 1"):
        Recording.open(tmp_path / "bad", "ft")
    with pytest.raises(CalibrationError, match="no manifest.json"):
        Recording.open(tmp_path / "none", "ft")
    with pytest.raises(CalibrationError, match="expected finite numbers of shape \\(3, 3\\)"):
        rec.matrix([[1, 0], [0, 1]], (3, 3), "poses[0].R_base_sensor")


# --- the scenario's calibrated camera -----------------------------------------------------------------------
CAL = {"width": 640, "height": 480, "fx": 579.2, "fy": 579.3, "cx": 319.2, "cy": 239.6,
       "position_m": [0.86, -0.919, 1.071], "rpy_deg": [-130.0, 0.01, -0.02]}


def test_a_scenario_hands_the_estimator_a_calibrated_camera():
    from pbvic.runtime.stack.simulation import estimator_camera

    scn = parse_scenario({"camera": {"calibrated": CAL}})
    cam = estimator_camera(None, scn)  # the world's true camera is not consulted
    assert (cam.fx, cam.cy) == (579.2, 239.6)
    assert np.allclose(cam.p_base_cam, CAL["position_m"])
    assert np.allclose(cam.R_base_cam, rpy_to_rot(np.radians(CAL["rpy_deg"])))


@pytest.mark.parametrize("camera, says", [
    ({"calibrated": CAL, "calibration_error": {"focal_pct": 1.0}}, "both give the estimator's camera"),
    ({"calibrated": CAL, "width": 800, "height": 600}, "calibrated is for 640×480 images"),
    ({"calibrated": {**CAL, "fx": -1.0}}, "camera.calibrated.fx"),
])
def test_a_calibrated_camera_that_cannot_be_used_is_a_config_error(camera, says):
    with pytest.raises(ConfigError, match=says):
        parse_scenario({"camera": camera})


# --- malformed recordings, pose files and results ---------------------------------------------------------
_json = st.recursive(st.none() | st.booleans() | st.integers(-10, 10) | st.floats(allow_nan=True) | st.text(max_size=8),
                     lambda c: st.lists(c, max_size=5) | st.dictionaries(st.sampled_from(["q", "image", "name",
                                                                                         "base_T_gripper",
                                                                                         "R_base_sensor"]), c,
                                                                        max_size=4), max_leaves=20)


@pytest.fixture(scope="module")
def sim_deployment():
    from pathlib import Path

    from pbvic.config.deployment import load_deployment

    return load_deployment(Path(__file__).parent / "data" / "calibration" / "sim-deployment.toml")


@settings(max_examples=150, deadline=None)
@given(views=_json, camera=_json, board=_json)
def test_malformed_extrinsics_recordings_are_calibration_errors(tmp_path_factory, sim_deployment, views, camera,
                                                                 board):
    from pbvic.calibration.cli import solve_extrinsics

    rec = Recording.create(tmp_path_factory.mktemp("rec"), "extrinsics", views=views, camera=camera, board=board)
    keys = {"width": 640, "height": 480, "fx": 600.0, "fy": 600.0, "cx": 319.5, "cy": 239.5, "distortion": [0.0] * 5}
    with pytest.raises(CalibrationError):  # there is no image to show the board, whatever the manifest says
        solve_extrinsics(Recording.open(rec.path, "extrinsics"), sim_deployment, CHECKER, keys, "test")


@settings(max_examples=150, deadline=None)
@given(poses=_json, samples=_json, gravity=_json, arrays=st.sampled_from(["none", "wrong", "good"]))
def test_malformed_ft_recordings_are_calibration_errors(tmp_path_factory, sim_deployment, poses, samples, gravity,
                                                         arrays):
    from pbvic.calibration.cli import solve_ft

    fields = {"poses": poses, "samples": samples if arrays == "none" else "samples.npz", "gravity": gravity}
    rec = Recording.create(tmp_path_factory.mktemp("rec"), "ft", **fields)
    if arrays != "none":
        n = len(poses) if isinstance(poses, list) else 1
        shape = (n, 20, 3) if arrays == "good" else (n, 3)
        rec.save_arrays("samples.npz", force=np.zeros(shape), torque=np.zeros(shape))
    try:
        r = solve_ft(Recording.open(rec.path, "ft"), sim_deployment)
    except CalibrationError:
        return
    assert np.isfinite(r.mass_kg) and np.all(np.isfinite(r.com_m))


@settings(max_examples=200, deadline=None)
@given(st.text(max_size=80))
def test_malformed_pose_files_are_calibration_errors(tmp_path_factory, text):
    from pbvic.calibration.cli import read_poses

    p = tmp_path_factory.mktemp("poses") / "p.toml"
    p.write_text(text)
    try:
        qs = read_poses(p)
    except CalibrationError:
        return
    assert all(q.shape == (6,) and np.all(np.isfinite(q)) for q in qs)


_RESULT_KEYS = ["width", "height", "fx", "fy", "cx", "cy", "distortion", "views", "skipped", "std", "board", "rms_px",
                "coverage", "distortion_model", "warnings"]


@settings(max_examples=300, deadline=None)
@given(st.fixed_dictionaries({k: _json | st.just(1.0) | st.lists(st.floats(), min_size=5, max_size=5)
                              for k in _RESULT_KEYS}), st.sets(st.sampled_from(_RESULT_KEYS), max_size=3))
def test_malformed_intrinsics_results_are_calibration_errors(d, drop):
    d = {k: v for k, v in d.items() if k not in drop}
    try:
        r = IntrinsicsResult.from_dict(d)
    except CalibrationError:
        return
    assert len(r.distortion) == 5
