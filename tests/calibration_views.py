"""Synthetic views of a calibration board for the calibration tests: the printed board warped by the
homography of a pinhole camera (no MuJoCo), and synthetic robot/camera pose sets."""

from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

K_640 = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])


def T(R, p) -> np.ndarray:
    M = np.eye(4)
    M[:3, :3] = R
    M[:3, 3] = p
    return M


def rot(rx=0.0, ry=0.0, rz=0.0) -> np.ndarray:
    """R = Rz Ry Rx of angles in degrees."""
    return Rotation.from_euler("xyz", [rx, ry, rz], degrees=True).as_matrix()


def board_facing(board, distance, rx=0.0, ry=0.0, rz=0.0, shift=(0.0, 0.0)) -> np.ndarray:
    """``cam_T_board``: the board's centre ``distance`` ahead (shifted by ``shift`` m), turned by the angles."""
    bw, bh = board.size_m
    R = rot(rx, ry, rz)
    c = np.array([shift[0], shift[1], distance])
    return T(R, c - R @ np.array([0.5 * bw, 0.5 * bh, 0.0]))


def synthetic_view(board, cam_T_board, K=K_640, size=(640, 480), px_per_square=30, background=60) -> np.ndarray:
    """The grey image of the printed board at ``cam_T_board`` through the pinhole ``K``."""
    img, pixel, offset = board.image(px_per_square)
    # target pixel (a, b) centre -> board frame point -> camera pixel
    S = np.array([[pixel, 0.0, 0.5 * pixel - offset], [0.0, pixel, 0.5 * pixel - offset], [0.0, 0.0, 1.0]])
    R, t = cam_T_board[:3, :3], cam_T_board[:3, 3]
    H = K @ np.column_stack([R[:, 0], R[:, 1], t]) @ S
    return cv2.warpPerspective(img, H, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                               borderValue=int(background))


def intrinsics_views(board, K=K_640):
    """A view set that determines the intrinsics: 10 views tilted about both axes, across the image."""
    d = 2.0 * board.size_m[0] * K[0, 0] / 640.0
    spec = [(0, 0, 0, (0, 0)), (25, 0, 0, (0, -0.05)), (-25, 0, 0, (0, 0.05)), (0, 30, 0, (-0.06, 0)),
            (0, -30, 0, (0.06, 0)), (20, 20, 15, (-0.05, -0.04)), (-20, 20, -15, (0.05, -0.04)),
            (20, -20, 10, (-0.05, 0.04)), (-20, -20, -10, (0.05, 0.04)), (10, -15, 90, (0, 0))]
    poses = [board_facing(board, d, rx, ry, rz, sh) for rx, ry, rz, sh in spec]
    return [(f"view_{i:02d}", synthetic_view(board, P, K)) for i, P in enumerate(poses)], poses
