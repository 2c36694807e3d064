"""Several cameras in one EKF (issue 17): one camera given as a list is the single-camera filter bit for bit;
each camera's landmark rows and its own bias columns against finite differences; the chart map and its reset
per camera; the kernel left to one camera; two cameras with independent calibration errors beat one."""

import math

import numpy as np
import pytest

from pbvic.estimation.ekf import EKFConfig, ObjectPoseEKF, default_P0
from pbvic.estimation.study import O_TRUE, R_TRUE, study_camera
from pbvic.estimation.surfaces import Plane
from pbvic.objects import PAPER_LANDMARKS_O
from pbvic.spatial import (quat_exp_unchecked, quat_log_unchecked, quat_mul_unchecked, quat_to_rot_unchecked,
                           rot_exp, rot_to_quat, rot_to_quat_unchecked)


def two_cameras():
    """The study camera and a second one 70° around the vertical, a bit higher and nearer."""
    return [study_camera(), study_camera(distance_m=1.0, elevation_deg=50.0, azimuth_deg=-30.0, f_px=600.0)]


def make(cams, bias="none", compiled=False, **kw):
    return ObjectPoseEKF(cams, Plane(), PAPER_LANDMARKS_O, EKFConfig(camera_bias=bias, **kw), compiled=compiled)


def _trace(ekf, steps=60, seed=0, cam_true=None):
    rng = np.random.default_rng(seed)
    cam_true = cam_true or study_camera()
    uv_true = cam_true.project(O_TRUE + PAPER_LANDMARKS_O @ R_TRUE.T)
    ekf.initialize_from_points(uv_true + rng.normal(0, 1.58, uv_true.shape), pose_cov_from_pnp=True)
    out = []
    for k in range(steps):
        uv = uv_true + rng.normal(0, 1.58, uv_true.shape)
        if 20 <= k < 40:
            nm = R_TRUE[:, 2] + rng.normal(0, math.sqrt(5e-4), 3)
            ekf.step(uv, n_h=nm / np.linalg.norm(nm), p_q=O_TRUE + rng.normal(0, 1e-3, 3))
        else:
            ekf.step(uv)
        out.append(np.r_[ekf.x, ekf.P.ravel(), ekf.b_t, ekf.R_b.ravel()])
    return np.array(out)


@pytest.mark.parametrize("compiled", [False, None], ids=["reference", "default"])
@pytest.mark.parametrize("bias", ["none", "translation", "pose"])
def test_one_camera_in_a_list_is_the_single_camera_filter_bit_for_bit(bias, compiled):
    cam = study_camera().perturbed((0.0, 0.0, -0.012), (math.radians(0.3), 0.0, 0.0), 1.0)
    single, listed = make(cam, bias, compiled), make([cam], bias, compiled)
    assert single.compiled == listed.compiled
    assert listed.n_cameras == 1 and listed.camera is cam
    assert np.array_equal(_trace(single), _trace(listed))


def test_several_cameras_run_the_reference():
    ekf = make(two_cameras(), "pose", compiled=None)
    assert not ekf.compiled and ekf.n_cameras == 2
    with pytest.raises(ValueError, match="2 cameras"):
        make(two_cameras(), compiled=True)


def test_bias_states_per_camera():
    ekf = make(two_cameras(), "pose")
    assert ekf.nb == 12 and ekf._n == 24 and ekf.P.shape == (24, 24)
    assert np.array_equal(ekf.P, default_P0(ekf.cfg, 2))
    assert np.allclose(np.diag(ekf.P)[6:18], [0.02**2] * 3 + [math.radians(1.0) ** 2] * 3
                       + [0.02**2] * 3 + [math.radians(1.0) ** 2] * 3)
    assert make(two_cameras(), "translation").nb == 6 and make(two_cameras()).nb == 0


def test_bad_camera_index_is_refused():
    ekf = make(two_cameras())
    ekf.initialize(O_TRUE, rot_to_quat(R_TRUE))
    for bad in (2, -1, 1.0, True, "0"):
        with pytest.raises(ValueError, match="camera"):
            ekf.step(np.full((8, 2), np.nan), camera=bad)
    one = make(study_camera(), compiled=None)
    one.initialize(O_TRUE, rot_to_quat(R_TRUE))
    with pytest.raises(ValueError, match="camera"):
        one.step(np.full((8, 2), np.nan), camera=1)
    with pytest.raises(ValueError, match="CameraModel"):
        make([])


@pytest.mark.parametrize("bias", ["none", "translation", "pose"])
@pytest.mark.parametrize("camera", [0, 1])
@pytest.mark.parametrize("seed", range(3))
def test_point_jacobian_of_each_camera_matches_finite_differences(seed, camera, bias):
    rng = np.random.default_rng(seed)
    ekf = make(two_cameras(), bias)
    nbc, nm = ekf._nbc, ekf._nm
    for i in range(2):  # both cameras' bias states away from zero
        ekf.b_ts[i] = rng.normal(0, 0.01, 3) if nbc else np.zeros(3)
        ekf.R_bs[i] = rot_exp(rng.normal(0, 0.01, 3)) if nbc == 6 else np.eye(3)
    o = O_TRUE + rng.normal(0, 0.02, 3)
    R = rot_exp(rng.normal(0, 0.05, 3)) @ R_TRUE
    uv, J, _ = ekf._points_model(o, R, True, camera)
    assert J.shape == (8, 2, nm)
    h = 1e-6
    num = np.zeros_like(J)
    for k in range(nm):
        d = np.zeros(nm)
        d[k] = h

        def at(sign):
            o2, R2 = o + sign * d[:3], quat_to_rot_unchecked(quat_exp_unchecked(sign * d[3:6])) @ R
            saved = [b.copy() for b in ekf.b_ts], [r.copy() for r in ekf.R_bs]
            for i in range(2):
                ib = 6 + i * nbc
                if nbc:
                    ekf.b_ts[i] = saved[0][i] + sign * d[ib:ib + 3]
                if nbc == 6:
                    ekf.R_bs[i] = saved[1][i] @ quat_to_rot_unchecked(quat_exp_unchecked(sign * d[ib + 3:ib + 6]))
            out = ekf._points_model(o2, R2, True, camera)[0]
            ekf.b_ts, ekf.R_bs = saved
            return out

        num[..., k] = (at(+1) - at(-1)) / (2 * h)
    err = np.abs(num - J).max() / np.abs(J).max()
    assert err <= 1e-6, err
    # the other camera's bias columns are exactly zero; this camera's are not
    other = slice(6 + (1 - camera) * nbc, 6 + (2 - camera) * nbc)
    assert not J[..., other].any()
    if nbc:
        assert np.abs(J[..., 6 + camera * nbc:6 + (camera + 1) * nbc]).max() > 1.0
    # the second camera sees the landmarks where its own model puts them
    if not nbc:
        assert np.allclose(uv, ekf.cameras[camera].project(o + PAPER_LANDMARKS_O @ R.T), atol=1e-9)


@pytest.mark.parametrize("bias", ["translation", "pose"])
def test_chart_map_and_its_reset_per_camera(bias):
    # T maps [ζ, η_0, η_1] to [δo, δθ, δb_0, δb_1] (against the exact errors of a perturbed state, each camera
    # from its own relative pose), and the closed-form reset is T(x̂⁺) T(x̂)⁻¹
    rng = np.random.default_rng(2)
    ekf = make(two_cameras(), bias)
    ekf.initialize(O_TRUE + rng.normal(0, 0.01, 3), rot_to_quat(rot_exp(rng.normal(0, 0.05, 3)) @ R_TRUE))
    nbc = ekf._nbc
    for i in range(2):
        ekf.b_ts[i] = rng.normal(0, 0.02, 3)
        if nbc == 6:
            ekf.R_bs[i] = rot_exp(rng.normal(0, 0.02, 3))
    T = ekf._chart_map()
    o, R = ekf.o, ekf.R
    h = 1e-6
    nm = ekf._nm
    for k in range(nm):
        d = np.zeros(nm)
        d[k] = h
        o2, R2 = o + R @ d[0:3], R @ quat_to_rot_unchecked(quat_exp_unchecked(d[3:6]))
        glob = [o2 - o, quat_log_unchecked(rot_to_quat_unchecked(R2 @ R.T))]
        for i, cam in enumerate(ekf.cameras):
            ib = 6 + i * nbc
            Rct = cam.R_base_cam @ ekf.R_bs[i]
            c = cam.p_base_cam + ekf.b_ts[i]
            Ry, py = Rct.T @ R, Rct.T @ (o - c)
            if nbc == 6:
                Ry2 = Ry @ quat_to_rot_unchecked(quat_exp_unchecked(d[ib + 3:ib + 6]))
            else:
                Ry2 = cam.R_base_cam.T @ R2  # R_y = R_cᵀ R
            py2 = py + Ry @ d[ib:ib + 3]
            Rct2 = R2 @ Ry2.T
            glob.append(o2 - Rct2 @ py2 - c)
            if nbc == 6:
                glob.append(quat_log_unchecked(rot_to_quat_unchecked(Rct.T @ Rct2)))
        assert np.allclose(np.concatenate(glob) / h, T[:nm, k], atol=1e-5), k
    dx = np.zeros(ekf._n)
    dx[:nm] = rng.normal(0, 0.01, nm)
    G = ekf._chart_reset(np.eye(ekf._n), dx)
    T0 = ekf._chart_map()
    ekf.x[0:3] += dx[0:3]
    q = quat_mul_unchecked(quat_exp_unchecked(dx[3:6]), ekf.x[3:7])
    ekf.x[3:7] = q / np.linalg.norm(q)
    for i in range(2):
        ib = 6 + i * nbc
        ekf.b_ts[i] = ekf.b_ts[i] + dx[ib:ib + 3]
        if nbc == 6:
            ekf.R_bs[i] = ekf.R_bs[i] @ quat_to_rot_unchecked(quat_exp_unchecked(dx[ib + 3:ib + 6]))
    Gt = ekf._chart_map() @ np.linalg.inv(T0)
    assert np.allclose(G, Gt @ Gt.T, atol=1e-12)
    assert np.allclose(ekf._G, Gt, atol=1e-12)


def test_pnp_start_correlates_the_pose_with_the_imaging_camera_only():
    cams = two_cameras()
    ekf = make(cams, "pose")
    uv = cams[1].project(O_TRUE + PAPER_LANDMARKS_O @ R_TRUE.T)
    ekf.initialize_from_points(uv, camera=1)
    assert np.allclose(ekf.o, O_TRUE, atol=1e-6)
    assert np.abs(ekf.P[:6, 12:18]).max() > 0.5 * 0.02**2  # camera 1's bias
    assert not ekf.P[:6, 6:12].any()  # camera 0's: untouched


def _vision_only_errors(n_cams: int, seed: int, bias: str, steps: int = 150):
    """Offset (along the true normal) [m] and normal [deg] errors after ``steps`` frames per camera, vision only,
    each filter camera with an independent calibration error of the paper's size (12 mm, 0.3°, 1 % focal)."""
    rng = np.random.default_rng(seed)
    true = two_cameras()[:n_cams]
    filt = []
    for cam in true:
        t = rng.normal(size=3)
        r = rng.normal(size=3)
        filt.append(cam.perturbed(0.012 * t / np.linalg.norm(t), math.radians(0.3) * r / np.linalg.norm(r),
                                  float(rng.choice([-1.0, 1.0]))))
    ekf = make(filt, bias, bias_pos_std=0.012, bias_ang_std=math.radians(0.3))
    uv_true = [c.project(O_TRUE + PAPER_LANDMARKS_O @ R_TRUE.T) for c in true]
    ekf.initialize_from_points(uv_true[0] + rng.normal(0, 1.58, (8, 2)), pose_cov_from_pnp=True)
    for k in range(steps):
        for i in range(n_cams):  # the cameras' frames interleaved, each a step of its own
            ekf.step(uv_true[i] + rng.normal(0, 1.58, (8, 2)), dt=0.038 / n_cams, camera=i)
    n = R_TRUE[:, 2]
    return abs(float(n @ (ekf.o - O_TRUE))), math.degrees(math.acos(min(1.0, float(n @ ekf.R[:, 2]))))


def _rms(n_cams, bias, seeds=range(20)):
    return np.sqrt((np.array([_vision_only_errors(n_cams, s, bias) for s in seeds]) ** 2).mean(axis=0))


def test_two_cameras_with_independent_calibration_errors_beat_one():
    # Two independently miscalibrated cameras disagree on the pose: a filter without bias states has to fit
    # the object's pose to both, and tilts it (measured over these 20 seeds: offset 11.8 → 11.0 mm, normal
    # 0.26° → 0.65°). With each camera's own bias states (prior σ of the calibration error's size) the
    # disagreement goes into the cameras' relative error and the pose is about their rigid average:
    # measured 11.8 → 7.0 mm, 0.26° → 0.20°.
    one, two = _rms(1, "pose"), _rms(2, "pose")
    assert two[0] < 0.75 * one[0], (one, two)
    assert two[1] < 0.85 * one[1], (one, two)
