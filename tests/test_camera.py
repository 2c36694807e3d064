import math

import cv2
import numpy as np
import pytest

from pbvic.spatial import rot_exp
from pbvic.vision.camera import CameraModel, camera_from_mujoco

DIST = (-0.12, 0.05, 0.001, -0.0015, -0.01)


def _cam(dist=DIST):
    T = np.eye(4)
    T[:3, :3] = rot_exp([0.3, -0.2, 0.1])
    T[:3, 3] = [0.1, -0.2, 0.3]
    return CameraModel(580.0, 585.0, 319.5, 239.5, 640, 480, T, dist)


def _points(cam, rng, n=50):
    pc = np.column_stack([rng.uniform(-0.4, 0.4, n), rng.uniform(-0.3, 0.3, n), rng.uniform(0.8, 1.6, n)])
    return pc @ cam.R_base_cam.T + cam.p_base_cam, pc


def test_projection_matches_opencv_with_distortion():
    cam = _cam()
    pb, pc = _points(cam, np.random.default_rng(0))
    uv = cam.project(pb)
    ref, _ = cv2.projectPoints(pc.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K, cam.dist)
    assert np.abs(uv - ref.reshape(-1, 2)).max() < 1e-9
    # and through the extrinsics: OpenCV's rvec/tvec are cam_T_base
    rvec, _ = cv2.Rodrigues(cam.R_base_cam.T)
    tvec = -cam.R_base_cam.T @ cam.p_base_cam
    ref2, _ = cv2.projectPoints(pb.reshape(-1, 1, 3), rvec, tvec, cam.K, cam.dist)
    assert np.abs(uv - ref2.reshape(-1, 2)).max() < 1e-8


@pytest.mark.parametrize("dist", [DIST, (0, 0, 0, 0, 0)])
def test_jacobian_vs_finite_differences(dist):
    cam = _cam(dist)
    pb, pc = _points(cam, np.random.default_rng(1), 10)
    _, J, pc2 = cam.project_with_jacobian(pb)
    assert np.allclose(pc2, pc)
    h = 1e-6
    for i in range(3):
        e = np.zeros(3)
        e[i] = h
        # J_pix is w.r.t. camera-frame coordinates: perturb along camera axis i in base coordinates
        d = cam.R_base_cam @ e
        fd = (cam.project(pb + d) - cam.project(pb - d)) / (2 * h)
        err = np.abs(fd - J[:, :, i]).max() / np.abs(J).max()
        assert err < 1e-6


def test_undistort_inverts_distortion():
    cam = _cam()
    pb, _ = _points(cam, np.random.default_rng(2))
    uv_d = cam.project(pb)
    uv_u = cam.project(pb, distort=False)
    und = cam.undistort_points(uv_d)
    assert np.abs(und - uv_u).max() < 1e-3
    # NaN rows pass through as NaN
    x = uv_d.copy()
    x[3] = np.nan
    und2 = cam.undistort_points(x)
    assert np.isnan(und2[3]).all() and np.abs(und2[[0, 1, 2]] - uv_u[[0, 1, 2]]).max() < 1e-3


def test_validation():
    cam = _cam()
    with pytest.raises(ValueError):
        cam.project(np.zeros((3, 2)))
    with pytest.raises(ValueError):
        cam.project([[0.0, np.inf, 1.0]])
    with pytest.raises(ValueError):
        cam.undistort_points([[np.inf, 1.0]])
    with pytest.raises(ValueError):
        CameraModel(-1.0, 1.0, 0, 0, 10, 10)
    with pytest.raises(ValueError):
        CameraModel(1.0, 1.0, 0, 0, 10, 10, np.diag([1.0, 1.0, -1.0, 1.0]))
    with pytest.raises(ValueError):
        cam.project(cam.p_base_cam - cam.R_base_cam[:, 2])  # behind the camera


def test_in_image_and_perturbed():
    cam = _cam((0, 0, 0, 0, 0))
    m = cam.in_image([[0, 0], [639, 479], [-1, 10], [10, 480], [np.nan, 1.0], [320, 240]], margin=0.0)
    assert m.tolist() == [True, True, False, False, False, True]
    assert cam.in_image([[1.0, 1.0]], margin=2.0).tolist() == [False]
    p = cam.perturbed([0.01, 0, 0], [0, 0, math.radians(0.15)], 1.0)
    assert p.fx == pytest.approx(580.0 * 1.01) and p.cx == cam.cx
    assert np.allclose(p.p_base_cam - cam.p_base_cam, [0.01, 0, 0])
    dR = cam.R_base_cam.T @ p.R_base_cam
    assert math.degrees(math.acos((np.trace(dR) - 1) / 2)) == pytest.approx(0.15, rel=1e-6)
    assert cam.fx == 580.0  # the original is unchanged


def test_mujoco_conversion_hand_made_case():
    # MuJoCo camera at (0, 0, 2) looking straight down at the world origin: with identity xmat its −z axis
    # already points down (−z_world) and its +y (image up) is +y_world.
    W, H, fovy = 640, 480, 45.0
    cam = camera_from_mujoco([0.0, 0.0, 2.0], np.eye(3).ravel(), fovy, W, H)
    f = 240.0 / math.tan(math.radians(22.5))
    assert cam.fx == pytest.approx(f) and cam.fy == pytest.approx(f)
    assert (cam.cx, cam.cy) == (319.5, 239.5)
    assert np.allclose(cam.R_base_cam[:, 2], [0, 0, -1])  # OpenCV z forward = down
    # the origin projects to the principal point; +y_world is "up" in the MuJoCo image, so v decreases
    uv = cam.project([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0]])
    assert np.allclose(uv[0], [319.5, 239.5])
    assert uv[1, 0] == pytest.approx(319.5 + f * 0.05) and uv[1, 1] == pytest.approx(239.5)
    assert uv[2, 1] == pytest.approx(239.5 - f * 0.05) and uv[2, 0] == pytest.approx(319.5)


def test_mujoco_conversion_matches_a_mujoco_style_projection():
    # a tilted MuJoCo camera: project a world point the MuJoCo way (camera looks along −z, +y up, continuous
    # pixel coordinates with the image's top row first) and compare with the converted OpenCV model
    R_mj = rot_exp([0.4, -0.3, 1.2])
    p_cam = np.array([0.3, -0.2, 1.5])
    W, H, fovy = 640, 480, 50.0
    base_T_world = np.eye(4)
    base_T_world[:3, 3] = [0.0, 0.0, -0.1]  # the robot base 10 cm above the world origin
    cam = camera_from_mujoco(p_cam, R_mj, fovy, W, H, base_T_world=base_T_world)
    f = (H / 2) / math.tan(math.radians(fovy) / 2)
    rng = np.random.default_rng(5)
    for _ in range(5):
        d = R_mj @ np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), -1.0]) * rng.uniform(0.5, 2.0)
        p_world = p_cam + d
        x, y, z = R_mj.T @ (p_world - p_cam)  # MuJoCo camera frame, z < 0 in front
        u_cont = W / 2 + f * x / (-z)
        v_cont = H / 2 - f * y / (-z)  # +y up, rows counted from the top
        uv = cam.project(p_world + base_T_world[:3, 3])
        assert np.allclose(uv[0], [u_cont - 0.5, v_cont - 0.5], atol=1e-9)
    with pytest.raises(ValueError):
        camera_from_mujoco(p_cam, np.eye(2), fovy, W, H)
    with pytest.raises(ValueError):
        camera_from_mujoco(p_cam, R_mj, 0.0, W, H)
