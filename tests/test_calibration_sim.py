"""Calibration in the simulated cell: a board rendered by the MuJoCo world's camera, carried by the simulated
arm, the simulated F/T sensor at rest; each result against the world's ground truth, and the calibrated
camera handed to the estimator of the paper's experiment 1."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from pbvic.calibration.board import parse_board
from pbvic.calibration.handeye import solve_eye_to_hand
from pbvic.calibration.intrinsics import calibrate_intrinsics
from pbvic.calibration.toolload import solve_tool_load
from pbvic.config import load_scenario, parse_scenario
from pbvic.kinematics import Kinematics
from sim_backend.scenario import world_config
from pbvic.config import default_scenario_path
from sim_backend import SimWorld
from sim_backend.calibration import (SimCalibrationCell, TOOL_T_BOARD_CENTRE, board_T, board_target,
                                     intrinsics_board_poses, place_board, render_board_views)

BOARD = parse_board("checkerboard:10x7:30")


def _angle_deg(Ra, Rb) -> float:
    c = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


@pytest.fixture(scope="module")
def paper_cell():
    """The paper scenario's cell calibrated as a user would: intrinsics from rendered views of a free
    board, then the extrinsics from the arm carrying the board, with those intrinsics."""
    scn = load_scenario(default_scenario_path())
    world = SimWorld(replace(world_config(scn, render=True), target=board_target(BOARD, "world")))
    true_cam = world.true_camera()
    poses = intrinsics_board_poses(true_cam, BOARD)
    images = render_board_views(world, BOARD, poses)
    intr = calibrate_intrinsics([(f"view_{i:02d}", g) for i, g in enumerate(images)], BOARD)

    cell = SimCalibrationCell.from_scenario_file(default_scenario_path(), BOARD)
    kin = Kinematics()
    flange, views, truth = [], [], []
    for q in cell.default_poses("extrinsics"):
        cell.move_to(q)
        p, R = kin.frame_pose(cell.joint_positions(), "flange")
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, p
        flange.append(T)
        views.append(BOARD.detect(cell.image()))
        truth.append(np.linalg.inv(T) @ board_T(cell.world, BOARD))
    cell.close()
    ext = solve_eye_to_hand(flange, views, intr.K, np.array(intr.distortion), BOARD.spec)
    return {"scenario": scn, "true_cam": true_cam, "world": world, "poses": poses, "images": images,
            "intrinsics": intr, "extrinsics": ext, "gripper_T_board": truth}


def test_rendered_board_corners_lie_on_the_true_projection(paper_cell):
    cam, C = paper_cell["true_cam"], np.array(paper_cell["true_cam"].base_T_cam)
    errors = []
    for T, img in zip(paper_cell["poses"], paper_cell["images"]):
        v = BOARD.detect(img)
        assert v is not None and len(v) == BOARD.corner_count
        P = (C @ T @ np.c_[v.object_points, np.ones(len(v))].T).T[:, :3]
        errors.append(v.image_points - cam.project_true(P))
    e = np.concatenate(errors)
    assert np.abs(e.mean(axis=0)).max() < 0.02  # no bias: texture, box and camera conventions agree
    assert np.sqrt(np.mean(e ** 2)) < 0.06 and np.abs(e).max() < 0.25


def test_the_free_board_goes_where_it_is_put(paper_cell):
    world = paper_cell["world"]
    T = np.array(paper_cell["true_cam"].base_T_cam) @ paper_cell["poses"][3]
    place_board(world, BOARD, T)
    assert np.allclose(board_T(world, BOARD), T, atol=1e-12)


def test_the_tool_mounted_board_is_rigid_on_the_tool(paper_cell):
    """The board's pose in the flange frame is the same at every pose (the mount the fit estimates)."""
    Ys = paper_cell["gripper_T_board"]
    assert len(Ys) >= 10
    assert max(np.abs(Y - Ys[0]).max() for Y in Ys) < 1e-9
    world = SimWorld(replace(world_config(paper_cell["scenario"], render=False), target=board_target(BOARD, "tool")))
    tool = np.eye(4)
    tool[:3, :3] = world.d.xmat[world.tool_body].reshape(3, 3)
    tool[:3, 3] = world.d.xpos[world.tool_body]
    w, h = BOARD.size_m
    centre = board_T(world, BOARD) @ np.array([0.5 * w, 0.5 * h, 0.0, 1.0])
    assert np.allclose(np.linalg.inv(tool) @ centre, TOOL_T_BOARD_CENTRE[:, 3], atol=1e-12)
    assert world.tool_mass == pytest.approx(0.6)  # the board adds no load


def test_intrinsics_from_rendered_images(paper_cell):
    r, cam = paper_cell["intrinsics"], paper_cell["true_cam"]
    assert abs(r.fx / cam.fx - 1.0) < 0.005 and abs(r.fy / cam.fy - 1.0) < 0.005
    assert abs(r.cx - cam.cx) < 1.0 and abs(r.cy - cam.cy) < 1.0
    assert r.rms_px < 0.1 and not r.skipped and r.coverage > 0.9


def test_extrinsics_with_the_simulated_arm(paper_cell):
    r = paper_cell["extrinsics"]
    T_true = np.array(paper_cell["true_cam"].base_T_cam)
    assert np.linalg.norm(r.base_T_cam[:3, 3] - T_true[:3, 3]) < 2e-3
    assert _angle_deg(r.base_T_cam[:3, :3], T_true[:3, :3]) < 0.2
    Y = paper_cell["gripper_T_board"][0]
    assert np.linalg.norm(r.gripper_T_target[:3, 3] - Y[:3, 3]) < 2e-3
    assert all(p.used and not p.outlier for p in r.poses) and r.rms_px < 0.2


def test_tool_load_with_the_simulated_arm():
    scn = load_scenario(default_scenario_path())
    cfg = world_config(scn, render=False)
    cfg = replace(cfg, tool_mass_kg=0.85, tool_com_m=(0.01, -0.008, 0.055),
                  ft=replace(cfg.ft, bias_force=(1.5, -2.0, 0.8), bias_torque=(0.05, -0.03, 0.02)))
    cell = SimCalibrationCell(SimWorld(cfg))
    kin = Kinematics()
    Rs, F, T = [], [], []
    for q in cell.default_poses("ft"):
        cell.move_to(q)
        f, t = cell.wrench_samples(300)
        Rs.append(kin.frame_pose(cell.joint_positions(), "ft_site")[1])
        F.append(f.mean(axis=0))
        T.append(t.mean(axis=0))
    cell.close()
    assert len(Rs) >= 8
    r = solve_tool_load(np.array(Rs), np.array(F), np.array(T))
    assert abs(r.mass_kg / 0.85 - 1.0) < 0.02
    assert np.linalg.norm(np.array(r.com_m) - (0.01, -0.008, 0.055)) < 2e-3
    assert np.allclose(r.bias_force_N, (1.5, -2.0, 0.8), atol=0.05)
    assert np.allclose(r.bias_torque_Nm, (0.05, -0.03, 0.02), atol=0.005)
    assert r.condition_force < 5 and r.condition_torque < 10


def test_charuco_boards_render_and_calibrate():
    board = parse_board("charuco:8x6:40:30")
    world = SimWorld(replace(world_config(load_scenario(default_scenario_path()), render=True),
                             target=board_target(board, "world")))
    cam = world.true_camera()
    images = render_board_views(world, board, intrinsics_board_poses(cam, board))
    r = calibrate_intrinsics([(f"v{i}", g) for i, g in enumerate(images)], board)
    assert abs(r.fx / cam.fx - 1.0) < 0.005 and abs(r.cx - cam.cx) < 1.0 and abs(r.cy - cam.cy) < 1.0


@pytest.mark.slow
def test_the_calibrated_camera_brings_experiment1_to_the_right_force(paper_cell):
    """The paper's experiment 1 (vision only) with the calibrated camera instead of the perturbed one:
    the perturbed camera makes the press ~14 N too hard (tests/test_sim_closed_loop.py); calibrated, the
    force error stays under 2 N."""
    import tomllib

    from pbvic.report import summarise
    from pbvic.runtime.lockstep import run_experiment

    data = tomllib.loads(default_scenario_path().read_text())
    calibrated = {**paper_cell["intrinsics"].camera_keys(), **paper_cell["extrinsics"].camera_keys()}
    data["camera"] = {"calibrated": calibrated}  # in place of [camera.calibration_error]
    runs = dict(parse_scenario(data).experiment_list())
    e = summarise(run_experiment(runs["experiment1_vision_only"], name="calibrated", render=True))
    assert e["stable"]
    assert abs(e["steady_state"]["force_error_N"]) < 2.0
    assert abs(e["estimate"]["surface_offset_error_mm"]) < 2.0
