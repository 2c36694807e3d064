"""Camera-bias states of the EKF: Jacobians against finite differences, and what they are for — a
calibration error learnt in contact stays corrected after the contact ends."""

import math

import numpy as np
import pytest

from pbvic.estimation.ekf import EKFConfig, ObjectPoseEKF, default_P0
from pbvic.estimation.study import O_TRUE, R_TRUE, study_camera
from pbvic.estimation.surfaces import Plane
from pbvic.objects import PAPER_LANDMARKS_O
from pbvic.spatial import quat_exp_unchecked, quat_to_rot_unchecked, rot_exp


def make(bias: str, cam=None):
    cam = cam if cam is not None else study_camera()
    return ObjectPoseEKF(cam, Plane(), PAPER_LANDMARKS_O, EKFConfig(camera_bias=bias, tip_radius=0.0))


@pytest.mark.parametrize("seed", range(5))
def test_point_jacobian_with_bias_columns_matches_finite_differences(seed):
    rng = np.random.default_rng(seed)
    ekf = make("pose")
    ekf.b_t = rng.normal(0, 0.01, 3)
    ekf.R_b = rot_exp(rng.normal(0, 0.01, 3))
    o = O_TRUE + rng.normal(0, 0.02, 3)
    R = rot_exp(rng.normal(0, 0.05, 3)) @ R_TRUE
    uv, J, _ = ekf._points_model(o, R, True)
    h = 1e-6
    num = np.zeros_like(J)
    for i in range(12):
        d = np.zeros(12)
        d[i] = h

        def at(sign):
            o2, R2 = o + sign * d[:3], quat_to_rot_unchecked(quat_exp_unchecked(sign * d[3:6])) @ R
            bt, Rb = ekf.b_t.copy(), ekf.R_b.copy()
            ekf.b_t = bt + sign * d[6:9]
            ekf.R_b = Rb @ quat_to_rot_unchecked(quat_exp_unchecked(sign * d[9:12]))
            out = ekf._points_model(o2, R2, True)[0]
            ekf.b_t, ekf.R_b = bt, Rb
            return out

        num[..., i] = (at(+1) - at(-1)) / (2 * h)
    err = np.abs(num - J).max() / np.abs(J).max()
    assert err <= 1e-6, err


def test_zero_bias_model_equals_the_plain_one():
    plain, biased = make("none"), make("pose")
    uv0, J0, z0 = plain._points_model(O_TRUE, R_TRUE, True)
    uv1, J1, z1 = biased._points_model(O_TRUE, R_TRUE, True)
    assert np.allclose(uv0, uv1, atol=1e-12) and np.allclose(J0, J1[..., :6], atol=1e-9) and np.allclose(z0, z1)
    assert default_P0(biased.cfg).shape == (18, 18) and biased.P.shape == (18, 18)
    assert default_P0(make("translation").cfg).shape == (15, 15)


def run_phases(bias: str, seed: int = 0):
    """Vision only, then 300 frames in contact, then vision only again, with a badly calibrated camera."""
    rng = np.random.default_rng(seed)
    cam_true = study_camera()
    cam_filter = cam_true.perturbed((0.0, 0.0, -0.012), (math.radians(0.3), 0.0, 0.0), 1.0)
    ekf = make(bias, cam_filter)
    uv_true = cam_true.project(O_TRUE + PAPER_LANDMARKS_O @ R_TRUE.T)
    n_true = R_TRUE[:, 2]
    ekf.initialize_from_points(uv_true + rng.normal(0, 1.58, uv_true.shape), pose_cov_from_pnp=True)
    errs, contact_used = [], 0
    for k in range(700):
        uv = uv_true + rng.normal(0, 1.58, uv_true.shape)
        if 150 <= k < 450:
            nm = n_true + rng.normal(0, math.sqrt(5e-4), 3)
            rep = ekf.step(uv, n_h=nm / np.linalg.norm(nm), p_q=O_TRUE + rng.normal(0, 1e-3, 3))
        else:
            rep = ekf.step(uv)
        errs.append(float(n_true @ (ekf.o - O_TRUE)))
        contact_used += "contact" in rep.used
    return np.array(errs), ekf, contact_used


def test_bias_learnt_in_contact_keeps_the_estimate_after_contact():
    errs, ekf, contact_used = run_phases("pose")
    assert contact_used >= 0.95 * 300  # the contact rows pass the gate (the gate's own ~1 % aside)
    assert abs(errs[149]) > 0.008  # vision alone: the calibration error puts the plane ~1 cm off
    assert abs(errs[449]) < 1e-3  # in contact: corrected
    assert abs(errs[-1]) < 2e-3  # 250 frames after the contact: still corrected, the bias was learnt
    # what was learnt is (mostly) the camera's height: the model puts it 12 mm too low (b_t = true − model);
    # the focal and rotation errors are absorbed in the same states, so only the sign and size are checked
    assert 0.005 < ekf.b_t[2] < 0.03


def test_without_bias_states_the_contact_rows_cannot_fix_the_bias():
    # the vision-only covariance is overconfident about the biased plane: the contact rows are gated out
    # (and disabled), and what little they corrected is pulled back by vision after the contact
    errs, _, contact_used = run_phases("none")
    assert contact_used < 0.5 * 300
    assert abs(errs[-1]) > 0.004
