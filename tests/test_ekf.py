import math

import numpy as np
import pytest

from pbvic.estimation.ekf import EKFConfig, ObjectPoseEKF, default_P0
from pbvic.estimation.measurements import contact_constraint, force_normal, image_points
from pbvic.estimation.study import O_TRUE, R_TRUE, study_camera
from pbvic.estimation.surfaces import Plane, Sphere
from pbvic.objects import PAPER_LANDMARKS_O
from pbvic.spatial import quat_exp, quat_log, quat_mul, quat_conj, quat_to_rot, rot_exp, rot_to_quat

Q_TRUE = rot_to_quat(R_TRUE)


def _truth_points(cam, o=O_TRUE, R=R_TRUE):
    return cam.project(o + PAPER_LANDMARKS_O @ R.T)


def _ekf(surface=None, **cfg):
    cam = study_camera()
    return ObjectPoseEKF(cam, surface or Plane(), PAPER_LANDMARKS_O, EKFConfig(**cfg)), cam


def test_pnp_initialisation_recovers_pose():
    ekf, cam = _ekf()
    rms = ekf.initialize_from_points(_truth_points(cam))
    assert rms < 1e-6
    assert np.abs(ekf.o - O_TRUE).max() < 1e-6
    assert quat_to_rot(ekf.q).T @ R_TRUE == pytest.approx(np.eye(3), abs=1e-7)
    assert np.allclose(ekf.P, default_P0(ekf.cfg)) and np.allclose(ekf.v, 0) and np.allclose(ekf.w, 0)
    # noisy points (2.5 px²), 8 or 5 of them: a single planar PnP is weak along the viewing ray (cm-level),
    # the PnP covariance option keeps the start consistent (NEES over seeds near its 6 dof)
    nees = []
    for seed in range(20):
        uv = _truth_points(cam) + np.random.default_rng(seed).normal(0, math.sqrt(2.5), (8, 2))
        if seed % 2:
            uv[[1, 4, 6]] = np.nan
        rms = ekf.initialize_from_points(uv, pose_cov_from_pnp=True)
        assert rms < 4.0 and np.linalg.norm(ekf.o - O_TRUE) < 0.15
        e = np.r_[O_TRUE - ekf.o, quat_log(quat_mul(Q_TRUE, quat_conj(ekf.q)))]
        nees.append(float(e @ np.linalg.solve(ekf.P[:6, :6], e)))
    assert 0.5 < np.mean(nees) < 9.0  # not overconfident (the §5.7 diagonal on top makes it conservative)
    with pytest.raises(ValueError):
        uv[[0, 2]] = np.nan
        ekf.initialize_from_points(uv)


def test_validation_at_the_boundary():
    ekf, cam = _ekf()
    uv = _truth_points(cam)
    with pytest.raises(ValueError):
        ekf.step(uv)  # not initialised
    ekf.initialize_from_points(uv)
    with pytest.raises(ValueError):
        ekf.step(uv[:7])
    with pytest.raises(ValueError):
        ekf.step(uv, n_h=[0.0, 1.0], p_q=O_TRUE)
    with pytest.raises(ValueError):
        ekf.step(uv, n_h=R_TRUE[:, 2], p_q=np.zeros((3, 1)))
    with pytest.raises(ValueError):
        ekf.step(uv, dt=float("nan"))
    with pytest.raises(ValueError):
        ekf.initialize(O_TRUE, Q_TRUE, P0=-np.eye(12))
    with pytest.raises(ValueError):
        ekf.initialize(O_TRUE, [0, 0, 0, 0])
    with pytest.raises(ValueError):
        ObjectPoseEKF(cam, "plane")
    with pytest.raises(ValueError):
        EKFConfig(contact_model="magic").validate()
    with pytest.raises(ValueError):
        ObjectPoseEKF(cam, Plane(), PAPER_LANDMARKS_O, EKFConfig(pixel_var=-1.0))
    # non-finite measurement values are dropped and reported, not raised
    bad = uv.copy()
    bad[2] = [np.inf, 3.0]
    bad[5] = np.nan
    rep = ekf.step(bad, n_h=[np.nan, 0, 1], p_q=O_TRUE)
    assert rep.dropped["pt2"] == "invalid" and rep.dropped["pt5"] == "not_seen"
    assert rep.dropped["n_h"] == "invalid" and "contact" in rep.used
    rep = ekf.step(uv, n_h=R_TRUE[:, 2], p_q=[np.inf, 0, 0])
    assert rep.dropped["n_h"] == "invalid" and rep.dropped["contact"] == "invalid"
    assert rep.n_points == 8


def test_prediction_and_F_by_finite_differences():
    ekf, _ = _ekf()
    v = np.array([0.01, -0.02, 0.005])
    w = np.array([0.3, -0.1, 0.2])
    ekf.initialize(O_TRUE, Q_TRUE, v, w)
    dt = 0.038
    ekf.predict(dt)
    assert np.allclose(ekf.o, O_TRUE + dt * v)
    assert np.allclose(ekf.q, quat_mul(quat_exp(dt * w), Q_TRUE))
    F = ekf._F.copy()
    # propagate a perturbed true state and compare the error with F δ (first order)
    rng = np.random.default_rng(1)
    d = 1e-6 * rng.normal(size=12)
    qt = quat_mul(quat_exp(d[3:6]), Q_TRUE)
    o2 = O_TRUE + d[:3] + dt * (v + d[6:9])
    q2 = quat_mul(quat_exp(dt * (w + d[9:12])), qt)
    err = np.r_[o2 - ekf.o, quat_log(quat_mul(q2, quat_conj(ekf.q))), d[6:]]
    assert np.linalg.norm(err - F @ d) < 1e-4 * np.linalg.norm(d)
    # covariance: P⁻ = F P Fᵀ + Q_d
    P0 = default_P0(ekf.cfg)
    assert np.allclose(ekf.P, F @ P0 @ F.T + ekf._Qd)  # dt = cfg.dt: the paper's Q_d, unchanged


def _reference_update(ekf, uv_und, n_meas, p_q, surface, distort=False):
    """Textbook EKF update from the public measurement functions, with an explicit inverse."""
    o, q, P = ekf.o, ekf.q, ekf.P.copy()
    pred, J, _ = image_points(o, q, PAPER_LANDMARKS_O, ekf.camera, distort=distort)
    rows, res, var = [J.reshape(16, 6)], [(uv_und - pred).ravel()], [np.full(16, ekf.cfg.pixel_var)]
    n, Jh = force_normal(o, q, p_q, surface)
    B = np.linalg.svd(n[None, :])[2][1:]  # any orthonormal tangent basis gives the same update
    rows += [B @ Jh]
    res += [B @ (n_meas - n)]
    var += [np.full(2, ekf.cfg.normal_var)]
    g, Jc = contact_constraint(o, q, p_q, surface)
    rows += [Jc[None, :]]
    res += [np.array([-g])]
    var += [np.array([ekf.cfg.contact_var])]
    H = np.hstack([np.vstack(rows), np.zeros((19, 6))])
    nu, Rm = np.concatenate(res), np.diag(np.concatenate(var))
    S = H @ P @ H.T + Rm
    K = P @ H.T @ np.linalg.inv(S)
    dx = K @ nu
    A = np.eye(12) - K @ H
    Pn = A @ P @ A.T + K @ Rm @ K.T
    qn = quat_mul(quat_exp(dx[3:6]), q)
    return o + dx[:3], qn / np.linalg.norm(qn), Pn, float(nu @ np.linalg.inv(S) @ nu)


@pytest.mark.parametrize("undistort_first", [True, False], ids=["undistorted", "distorted_model"])
@pytest.mark.parametrize("surface", [Plane(), Sphere([0, 0, -0.05], 0.1)], ids=["plane", "dome"])
def test_joint_update_equals_textbook_ekf(surface, undistort_first):
    ekf, cam = _ekf(surface, undistort_first=undistort_first)
    rng = np.random.default_rng(2)
    top = surface.project(np.array([0.0, 0.0, 0.05]))
    p_q = O_TRUE + R_TRUE @ top + rng.normal(0, 1e-3, 3)
    n_true = R_TRUE @ surface.normal(top)
    ekf.initialize(O_TRUE + rng.normal(0, 0.004, 3), quat_mul(quat_exp(rng.normal(0, 0.01, 3)), Q_TRUE))
    uv = _truth_points(cam) + rng.normal(0, 1.0, (8, 2))
    nm = n_true + rng.normal(0, 0.01, 3)
    nm /= np.linalg.norm(nm)
    z = cam.undistort_points(uv) if undistort_first else uv
    o_ref, q_ref, P_ref, nis_ref = _reference_update(ekf, z, nm, p_q, surface, distort=not undistort_first)
    rep = ekf.update(uv, n_h=nm, p_q=p_q)
    assert rep.dof == 19 and len(rep.used) == 10 and not rep.rejected
    assert np.allclose(ekf.o, o_ref, atol=1e-10)
    assert abs(float(ekf.q @ q_ref)) == pytest.approx(1.0, abs=1e-12)
    assert np.allclose(ekf.P, P_ref, rtol=1e-7, atol=1e-14)
    assert rep.nis == pytest.approx(nis_ref, rel=1e-7)
    assert np.allclose(ekf.P, ekf.P.T, atol=0) and abs(np.linalg.norm(ekf.q) - 1.0) < 1e-12


def test_point_gate_values_and_outlier():
    ekf, cam = _ekf()
    uv = _truth_points(cam)
    ekf.initialize_from_points(uv)
    bad = uv.copy()
    bad[3] += [40.0, 0.0]
    P = ekf.P.copy()
    rep = ekf.update(bad)
    assert rep.rejected == ["pt3"] and "pt3" not in rep.used and rep.dof == 14
    _, J, _ = image_points(O_TRUE, Q_TRUE, PAPER_LANDMARKS_O, cam, distort=False)
    nu = cam.undistort_points(bad)[3] - cam.project(O_TRUE + R_TRUE @ PAPER_LANDMARKS_O[3], distort=False)[0]
    S = J[3] @ P[:6, :6] @ J[3].T + 2.5 * np.eye(2)
    assert rep.d2["pt3"] == pytest.approx(float(nu @ np.linalg.solve(S, nu)), rel=1e-6)
    assert rep.d2["pt3"] > 9.21 and all(rep.d2[f"pt{j}"] < 1e-6 for j in (0, 1, 2, 4, 5, 6, 7))
    # a point whose prediction leaves the image is dropped as out of view
    ekf2, cam2 = _ekf(image_margin=300.0)
    ekf2.initialize_from_points(uv)
    rep = ekf2.update(uv)
    assert set(rep.dropped.values()) == {"out_of_view"} and rep.dof == 0


def test_contact_rows_disabled_after_repeated_rejections():
    ekf, cam = _ekf()
    uv = _truth_points(cam)
    ekf.initialize(O_TRUE, Q_TRUE, P0=np.diag([1e-8] * 3 + [1e-8] * 3 + [1e-8] * 6))
    n_bad = rot_exp([0.5, 0.0, 0.0]) @ R_TRUE[:, 2]  # 29° off: sliding / wrong contact model
    p_q = O_TRUE.copy()
    for k in range(4):
        rep = ekf.step(uv, n_h=n_bad, p_q=p_q)
        assert "n_h" in rep.rejected and rep.contact_enabled == (k < 3)
    rep = ekf.step(uv, n_h=R_TRUE[:, 2], p_q=p_q)
    assert rep.dropped["n_h"] == "disabled" and rep.dropped["contact"] == "disabled" and not rep.contact_enabled
    rep = ekf.step(uv)  # contact lost: rows re-armed for the next contact
    assert rep.contact_enabled
    rep = ekf.step(uv, n_h=R_TRUE[:, 2], p_q=p_q)
    assert "n_h" in rep.used and "contact" in rep.used
    # a run of 3 rejections followed by an accepted step does not disable
    for _ in range(3):
        ekf.step(uv, n_h=n_bad, p_q=p_q)
    ekf.step(uv, n_h=R_TRUE[:, 2], p_q=p_q)
    rep = ekf.step(uv, n_h=n_bad, p_q=p_q)
    assert rep.contact_enabled
    ekf._contact_enabled = False
    ekf.reset_contact()
    assert ekf.contact_enabled


def test_tangent_gate_is_calibrated_and_full_gate_is_not():
    """A unit-vector measurement has no radial noise: the 3-D d² is χ²(2)-distributed, so the 3-dof gate
    (11.34) accepts ≈ 99.66 %, not 99 %. The tangent-plane gate (2 dof, 9.21) rejects the nominal 1 %."""
    rng = np.random.default_rng(3)
    n_true = R_TRUE[:, 2]
    samples = n_true + rng.normal(0, math.sqrt(5e-4), (4000, 3))
    samples /= np.linalg.norm(samples, axis=1)[:, None]
    rates = {}
    for mode in ("tangent", "full"):
        ekf, _ = _ekf(normal_mode=mode, contact_model="constraint")
        ekf.initialize(O_TRUE, Q_TRUE, P0=np.eye(12) * 1e-14)
        x0, P0 = ekf.x.copy(), ekf.P.copy()
        rej = 0
        for s in samples:
            ekf.x[:] = x0
            ekf.P = P0.copy()
            rep = ekf.update(None, n_h=s, p_q=O_TRUE)
            rej += "n_h" in rep.rejected
            ekf.reset_contact()
        rates[mode] = rej / len(samples)
    assert 0.006 < rates["tangent"] < 0.015
    assert rates["full"] < 0.006


def test_paper_model_rows():
    ekf, cam = _ekf(contact_model="paper")
    uv = _truth_points(cam)
    ekf.initialize(O_TRUE, Q_TRUE)
    rep = ekf.update(uv, n_h=None, p_q=O_TRUE)
    assert rep.dropped["contact"] == "needs_n_h"
    rep = ekf.update(uv, n_h=R_TRUE[:, 2], p_q=O_TRUE)
    assert "contact" in rep.used and rep.d2["contact"] < 1e-6
    assert rep.contact_model == "paper"


def test_bench_runs_the_same_update_as_filterpy():
    from pbvic.estimation.bench import time_both, bench_ekf_step

    ours, fp, (x_ours, x_fp), (P_ours, P_fp) = time_both(reps=30, warmup=5)
    assert ours.shape == fp.shape == (30,) and np.all(ours > 0) and np.all(fp > 0)
    assert np.abs(x_ours - x_fp).max() < 1e-12
    assert np.abs(P_ours - P_fp).max() < 1e-12 * np.abs(P_ours).max()
    doc = bench_ekf_step(reps=20, warmup=5)
    assert set(doc) == {"ekf_step_us", "ekf_step_filterpy_us", "ekf_step_camera_bias_us"}
    assert {"p50", "p99"} <= set(doc["ekf_step_us"]) and {"p50", "p99"} <= set(doc["ekf_step_filterpy_us"])


def test_predicted_points_and_undistorted_input():
    ekf, cam = _ekf()
    uv = _truth_points(cam)
    ekf.initialize(O_TRUE, Q_TRUE)
    pred, S, vis = ekf.predicted_points()
    assert np.allclose(pred, uv) and vis.all()
    assert np.all(np.linalg.eigvalsh(S) > 2.5 - 1e-9)  # pixel noise plus the pose uncertainty
    pred_u, _, _ = ekf.predicted_points(distort=False)
    assert np.allclose(pred_u, cam.undistort_points(uv), atol=1e-3)
    # the same image, given raw or already undistorted, gives the same update
    ekf2, _ = _ekf()
    ekf2.initialize(O_TRUE + 0.003, Q_TRUE)
    ekf.initialize(O_TRUE + 0.003, Q_TRUE)
    r1 = ekf.step(uv)
    r2 = ekf2.step(cam.undistort_points(uv), points_undistorted=True)
    assert r1.used == r2.used and np.allclose(ekf.x, ekf2.x) and np.allclose(ekf.P, ekf2.P)


def test_the_gates_chi2_quantile_is_scipy_stats_chi2_ppf():
    # the EKF takes the quantile from scipy.special (scipy.stats costs 2 s at every process start)
    from scipy.stats import chi2

    from pbvic.estimation.ekf import chi2_quantile

    for p in (0.5, 0.9, 0.99, 0.999, 0.9999):
        for k in (1, 2, 3, 6):
            assert chi2_quantile(p, k) == pytest.approx(chi2.ppf(p, k), rel=1e-12)
