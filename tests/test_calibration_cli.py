"""`pbvic calibrate` end to end on a simulation deployment: inputs recorded, results recomputed from the
recording, sections written only when asked, and bad input refused with exit status 2 and what to add."""

from __future__ import annotations

import json
import shutil
import tomllib
from pathlib import Path

import cv2
import numpy as np
import pytest

from pbvic.cli import main
from sim_backend.calibration import SimCalibrationCell, main as sim_views

DATA = Path(__file__).parent / "data" / "calibration"
BOARD = "checkerboard:10x7:30"


@pytest.fixture(scope="module")
def cell_dir(tmp_path_factory):
    """A copy of the test deployment with rendered intrinsics views and its calibrated intrinsics."""
    d = tmp_path_factory.mktemp("cell")
    for f in ("sim-deployment.toml", "scenario.toml"):
        shutil.copy(DATA / f, d / f)
    assert sim_views(["views", str(d / "views"), "--board", BOARD, "--scenario", str(d / "scenario.toml")]) == 0
    assert main(["calibrate", "intrinsics", *sorted(str(p) for p in (d / "views").glob("*.png")), "--board", BOARD,
                 "--record", str(d / "rec_intrinsics")]) == 0
    return d


def _run(argv, capsys):
    rc = main(argv)
    out, err = capsys.readouterr()
    return rc, out, err


def _true_camera(d: Path):
    from pbvic.config import load_scenario
    from sim_backend.scenario import world_config
    from sim_backend import SimWorld

    return SimWorld(world_config(load_scenario(d / "scenario.toml"), render=False)).true_camera()


def test_intrinsics_record_their_inputs_and_recompute_the_same(cell_dir, capsys):
    rec = cell_dir / "rec_intrinsics"
    manifest = json.loads((rec / "manifest.json").read_text())
    assert manifest["kind"] == "intrinsics" and manifest["board"] == BOARD and len(manifest["images"]) == 13
    result = json.loads((rec / "result.json").read_text())
    cam = _true_camera(cell_dir)
    assert abs(result["fx"] / cam.fx - 1) < 0.005 and abs(result["cx"] - cam.cx) < 1.0
    rc, out, err = _run(["calibrate", "intrinsics", "--from-recording", str(rec)], capsys)
    assert rc == 0 and f"fx = {round(result['fx'], 4)}\n" in out and f"cy = {round(result['cy'], 4)}\n" in out
    assert "not written: give --config" in err


def test_extrinsics_write_the_camera_section_and_recompute_from_the_recording(cell_dir, capsys):
    cfg = cell_dir / "sim-deployment.toml"
    before = cfg.read_text()
    rc, out, err = _run(["calibrate", "extrinsics", "--config", str(cfg), "--board", BOARD, "--intrinsics",
                         str(cell_dir / "rec_intrinsics"), "--record", str(cell_dir / "rec_extrinsics")], capsys)
    assert rc == 0 and cfg.read_text() == before  # shown, not written
    assert "+[camera]" in out and "+position_m = [" in out and "not written: --write" in err
    rc, out, err = _run(["calibrate", "extrinsics", "--config", str(cfg), "--from-recording",
                         str(cell_dir / "rec_extrinsics"), "--write"], capsys)
    assert rc == 0 and f"wrote {cfg}" in err
    camera = tomllib.loads(cfg.read_text())["camera"]
    intr = json.loads((cell_dir / "rec_intrinsics" / "result.json").read_text())
    assert camera["fx"] == round(intr["fx"], 4) and camera["distortion"] == [round(k, 8) for k in intr["distortion"]]
    true = np.array(_true_camera(cell_dir).base_T_cam)
    assert np.linalg.norm(np.array(camera["position_m"]) - true[:3, 3]) < 2e-3
    from pbvic.spatial import rpy_to_rot

    R = rpy_to_rot(np.radians(camera["rpy_deg"]))
    assert np.degrees(np.arccos(np.clip((np.trace(R.T @ true[:3, :3]) - 1) / 2, -1, 1))) < 0.2
    # the recording recomputes the very same section
    rc, out, _ = _run(["calibrate", "extrinsics", "--config", str(cfg), "--from-recording",
                       str(cell_dir / "rec_extrinsics")], capsys)
    assert rc == 0 and "already holds these values" in out
    from pbvic.config.deployment import load_deployment

    assert load_deployment(cfg).camera.camera_model().fx == camera["fx"]


def test_ft_writes_the_tool_section(cell_dir, capsys, tmp_path):
    cfg = cell_dir / "sim-deployment.toml"
    out_cfg = cell_dir / "with-tool.toml"
    rc, out, err = _run(["calibrate", "ft", "--config", str(cfg), "--samples", "200", "--record",
                         str(cell_dir / "rec_ft"), "--output", str(out_cfg)], capsys)
    assert rc == 0, err
    tool = tomllib.loads(out_cfg.read_text())["tool"]
    assert abs(tool["mass_kg"] / 0.6 - 1) < 0.02 and np.linalg.norm(np.array(tool["com_m"]) - (0, 0, 0.07)) < 2e-3
    result = json.loads((cell_dir / "rec_ft" / "result.json").read_text())
    assert np.allclose(result["bias_force_N"], (1.5, -2.0, 0.8), atol=0.05)  # the scenario's sensor bias
    with np.load(cell_dir / "rec_ft" / "samples.npz") as z:
        assert z["force"].shape[1:] == (200, 3)
    rc, out, _ = _run(["calibrate", "ft", "--config", str(out_cfg), "--from-recording", str(cell_dir / "rec_ft")],
                      capsys)
    assert rc == 0 and "already holds these values" in out
    # an existing file is never overwritten by --output
    rc, _, err = _run(["calibrate", "ft", "--config", str(cfg), "--from-recording", str(cell_dir / "rec_ft"),
                       "--output", str(out_cfg)], capsys)
    assert rc == 2 and "exists; choose a new path" in err


# --- bad input ------------------------------------------------------------------------------------------------
def _poses_file(path: Path, qs) -> Path:
    path.write_text("q_deg = [\n" + "".join(f"  {np.degrees(q).round(6).tolist()},\n" for q in qs) + "]\n")
    return path


@pytest.fixture(scope="module")
def sim_poses():
    from pbvic.calibration.board import parse_board

    cell = SimCalibrationCell.from_scenario_file(DATA / "scenario.toml", parse_board(BOARD))
    return {"extrinsics": cell.default_poses("extrinsics"), "ft": cell.default_poses("ft")}


def test_images_without_a_board_are_refused(tmp_path, capsys):
    paths = []
    for i in range(3):
        p = tmp_path / f"blank_{i}.png"
        cv2.imwrite(str(p), np.full((480, 640), 80 + 10 * i, np.uint8))
        paths.append(str(p))
    rc, _, err = _run(["calibrate", "intrinsics", *paths, "--board", BOARD, "--record", str(tmp_path / "r")], capsys)
    assert rc == 2 and "calibration refused" in err and "no image shows a checkerboard of 10×7" in err
    assert "add images in which the whole board is visible" in err


def test_a_board_spec_that_does_not_match_is_refused(cell_dir, tmp_path, capsys):
    images = sorted(str(p) for p in (cell_dir / "views").glob("*.png"))
    rc, _, err = _run(["calibrate", "intrinsics", *images, "--board", "checkerboard:9x7:30", "--record",
                       str(tmp_path / "r")], capsys)
    assert rc == 2 and "the board spec does not match the images" in err and "10×7 squares, not 9×7" in err


def test_extrinsic_poses_that_turn_about_one_axis_are_refused(cell_dir, sim_poses, tmp_path, capsys):
    q0 = sim_poses["extrinsics"][0]
    qs = [q0 + np.radians([0, 0, 0, 0, 0, a]) for a in (-20, -10, 0, 10, 20)]  # the flange axis only
    rc, _, err = _run(["calibrate", "extrinsics", "--config", str(cell_dir / "sim-deployment.toml"), "--board", BOARD,
                       "--intrinsics", str(cell_dir / "rec_intrinsics"), "--poses",
                       str(_poses_file(tmp_path / "p.toml", qs)), "--record", str(tmp_path / "r")], capsys)
    assert rc == 2 and "rotate the gripper about one axis only" in err and "Add poses rotated" in err


def test_ft_poses_that_keep_gravity_along_the_stick_are_refused(cell_dir, sim_poses, tmp_path, capsys):
    q0 = sim_poses["ft"][0]  # the stick pointing down: turning the flange keeps gravity along the stick
    qs = [q0 + np.radians([0, 0, 0, 0, 0, a]) for a in (-90, -45, 0, 45, 90)]
    rc, _, err = _run(["calibrate", "ft", "--config", str(cell_dir / "sim-deployment.toml"), "--samples", "50",
                       "--poses", str(_poses_file(tmp_path / "p.toml", qs)), "--record", str(tmp_path / "r")], capsys)
    assert rc == 2 and "do not turn gravity enough" in err and "Add poses with the tool tilted" in err


@pytest.mark.parametrize("argv, says", [
    (["intrinsics", "x.png"], "give --board SPEC"),
    (["intrinsics", "--board", "checkerboard:10x7"], "expected checkerboard:COLSxROWS:SQUARE_MM"),
    (["intrinsics", "missing.png", "--board", BOARD], "missing.png: missing or not an image"),
    (["extrinsics", "--config", "{cfg}"], "give --board SPEC"),
    (["extrinsics", "--config", "{cfg}", "--board", "checkerboard:9x7:30"], "looks the same turned by 180°"),
    (["extrinsics", "--config", "{cfg}", "--board", BOARD, "--intrinsics", "{cfg}"], "not a readable result.json"),
    (["extrinsics", "--config", "{cfg}", "--board", BOARD], "need the camera's intrinsics: give --intrinsics"),
    (["ft", "--config", "{cfg}", "--samples", "3"], "at least 10 samples"),
    (["ft", "--config", "{cfg}", "--from-recording", "{tmp}/nothing"], "no manifest.json"),
])
def test_bad_arguments_exit_2_and_say_what_to_give(argv, says, tmp_path, capsys):
    cfg = tmp_path / "sim-deployment.toml"
    for f in ("sim-deployment.toml", "scenario.toml"):
        shutil.copy(DATA / f, tmp_path / f)
    argv = [a.format(cfg=cfg, tmp=tmp_path) for a in argv]
    rc, _, err = _run(["calibrate", *argv, "--record", str(tmp_path / "r")], capsys)
    assert rc == 2 and says in err


def test_a_real_cell_is_calibrated_from_recordings(tmp_path, capsys):
    cfg = tmp_path / "robot.toml"
    cfg.write_text('robot = "cell"\n[camera]\nwidth = 640\nheight = 480\nfx = 600.0\nfy = 600.0\ncx = 319.5\n'
                   'cy = 239.5\nposition_m = [1, 0, 1]\nrpy_deg = [180, 0, 0]\n[devices.arm]\nkind = "c4g"\n'
                   'controller_host = "127.0.0.1"\n'
                   '[devices.ft]\nkind = "netft"\n[devices.camera]\nkind = "opencv"\nsource = 0\n')
    rc, _, err = _run(["calibrate", "ft", "--config", str(cfg), "--record", str(tmp_path / "r")], capsys)
    assert rc == 2 and "needs the real-time control stack" in err and "--from-recording" in err
    assert not (tmp_path / "r").exists()


def test_recordings_are_never_overwritten(cell_dir, capsys):
    rc, _, err = _run(["calibrate", "intrinsics", "--from-recording", str(cell_dir / "rec_intrinsics"), "--record",
                       str(cell_dir / "rec_intrinsics")], capsys)
    assert rc == 0  # --record is not used when recomputing
    rc, _, err = _run(["calibrate", "intrinsics", str(next((cell_dir / "views").glob("*.png"))), "--board", BOARD,
                       "--record", str(cell_dir / "rec_intrinsics")], capsys)
    assert rc == 2 and "exists and is not an empty folder" in err
