"""The estimator is as sure as it is right: Monte-Carlo NEES with and without camera-bias states and with
dropped frames; the unobserved directions of the camera-bias filter stay unobserved; process noise grows
with the interval; a force direction of the wrong sign is rejected and counted."""

import math

import numpy as np
import pytest

from pbvic.estimation.consistency import run_monte_carlo
from pbvic.estimation.ekf import EKFConfig, ObjectPoseEKF
from pbvic.estimation.study import O_TRUE, R_TRUE, study_camera
from pbvic.estimation.surfaces import Plane
from pbvic.objects import PAPER_LANDMARKS_O
from pbvic.spatial import quat_exp_unchecked, quat_log_unchecked, quat_mul_unchecked, quat_to_rot_unchecked, rot_to_quat_unchecked, rot_exp, rot_to_quat

# Seeded and deterministic. Each run's error is dominated by its own draw of the camera error and the PnP
# start, so the runs, not the frames, set the spread: with 100 runs the averages of a consistent filter
# fall within ±0.1 of 1 over seeds (measured here: 0.93–1.09). The filter as it was (no pose–bias
# correlation at start-up, no chart reset, process noise once per step) gets, case by case, pose / state:
# 1.09 / 1.05 (unchanged), 4.66 / 2.38, 1.56 / 2.07 and 4.20 / 2.77, and let 994 of the 1500 reversed force
# directions into its updates. What remains above 1 is mostly the 0.99 gate (about +4 %: it drops the 1 % of
# good points with the largest innovations) and the transient of the first touch.
CASES = {
    "no bias states": (EKFConfig(), dict(n_vision=50, n_contact=150, n_after=50, nees_every=5)),
    "camera-bias states, reversed n_h every 10th contact frame":
        (EKFConfig(camera_bias="pose"), dict(n_vision=50, n_contact=150, n_after=50, nees_every=5,
                                             reverse_normal_every=10)),
    # every fifth frame arrives: the filter predicts over 5 nominal steps each time
    "no bias states, 4-frame gaps": (EKFConfig(), dict(n_vision=50, n_contact=300, n_after=150, gap=4,
                                                       gap_every=1, nees_every=2)),
    "camera-bias states, 4-frame gaps": (EKFConfig(camera_bias="pose"),
                                         dict(n_vision=50, n_contact=300, n_after=150, gap=4, gap_every=1,
                                              nees_every=2)),
}


@pytest.mark.parametrize("case", list(CASES))
def test_monte_carlo_nees_within_15_percent_of_the_dimension(case):
    cfg, kw = CASES[case]
    res = run_monte_carlo(runs=100, seed=0, config=cfg, **kw)
    pose, state = res.ratio("pose"), res.ratio("state")
    assert 0.85 <= pose <= 1.15, f"pose NEES / 6 = {pose:.3f}"
    assert 0.85 <= state <= 1.15, f"state NEES / {res.n_state} = {state:.3f}"
    if kw.get("reverse_normal_every"):
        # no reversed force direction entered an update; all were rejected as reversed and counted but in
        # the one run (of 100) whose first touch was beyond the contact row's 0.99 gate (d² ≈ 9 > 6.63, a 3σ
        # camera error): its contact rows were disabled after 4 rejections, later ones dropped as such
        assert res.n_h_reversed_sent == 100 * len(range(0, kw["n_contact"], kw["reverse_normal_every"]))
        assert res.n_h_reversed_used == 0
        assert res.n_h_reversed >= 0.98 * res.n_h_reversed_sent
    else:
        assert res.n_h_reversed == res.n_h_reversed_sent == 0


# --- the camera-bias filter's unobserved directions ---------------------------------------------------------


def _bias_filter(seed: int):
    rng = np.random.default_rng(seed)
    cam = study_camera()
    cam_true = cam.perturbed(rng.normal(0, 0.02, 3), rng.normal(0, math.radians(1.0), 3))
    uv0 = cam_true.project(O_TRUE + PAPER_LANDMARKS_O @ R_TRUE.T)
    ekf = ObjectPoseEKF(cam, Plane(), PAPER_LANDMARKS_O, EKFConfig(camera_bias="pose"))
    ekf.initialize_from_points(uv0 + rng.normal(0, 1.58, uv0.shape))
    return ekf, uv0, rng


def _chart_information(ekf, u):
    """uᵀ P⁻¹ u in the filter's own error coordinates [ζ, η, δv, δω]."""
    T = ekf._chart_map()
    Pc = np.linalg.solve(T, np.linalg.solve(T, ekf.P).T)
    return float(u @ np.linalg.solve(Pc, u))


def test_vision_alone_learns_nothing_about_the_camera_error():
    # the camera error is unobservable from vision alone: its marginal covariance must stay the prior's
    # (without the chart reset its log-determinant fell by 0.19 over these 150 frames: false information)
    ekf, uv0, rng = _bias_filter(0)
    P_bb0 = ekf.P[6:12, 6:12].copy()
    assert np.allclose(P_bb0, np.diag([0.02**2] * 3 + [math.radians(1.0) ** 2] * 3))
    for _ in range(150):
        ekf.step(uv0 + rng.normal(0, 1.58, uv0.shape))
    change = np.linalg.slogdet(ekf.P[6:12, 6:12])[1] - np.linalg.slogdet(P_bb0)[1]
    assert abs(change) < 0.01, change
    # ... while the pose relative to the camera is learnt: the pose is as uncertain as the camera is
    assert np.sqrt(np.linalg.eigvalsh(ekf.P[:3, :3]).max()) > 0.015


def test_contact_learns_nothing_about_sliding_or_turning_in_the_plane():
    # in contact, moving object and camera together along the plane or about its normal changes no
    # measurement: the information on those directions (object frame: ζ_p x, y and ζ_θ z) must not grow
    ekf, uv0, rng = _bias_filter(1)
    for _ in range(50):
        ekf.step(uv0 + rng.normal(0, 1.58, uv0.shape))
    dirs = [np.eye(18)[i] for i in (0, 1, 5)]
    before = [_chart_information(ekf, u) for u in dirs]
    n_true = R_TRUE[:, 2]
    for _ in range(100):
        nm = n_true + rng.normal(0, math.sqrt(5e-4), 3)
        rep = ekf.step(uv0 + rng.normal(0, 1.58, uv0.shape), n_h=nm / np.linalg.norm(nm),
                       p_q=O_TRUE + rng.normal(0, 1e-3, 3))
    assert "contact" in rep.used and "n_h" in rep.used
    after = [_chart_information(ekf, u) for u in dirs]
    # only the (tiny) process noise on the twist changes them (by 0.2 % here); without the chart reset the
    # in-plane information grew by 33 % and 73 % over these 100 frames (Monte-Carlo NEES 1.9 × 2 there)
    assert np.allclose(after, before, rtol=0.02), (before, after)


@pytest.mark.parametrize("bias", ["translation", "pose"])
def test_chart_map_and_its_reset(bias):
    # T maps the filter's error coordinates [ζ, η] to the base-frame ones of P (checked against the exact
    # errors of a slightly perturbed state), and the reset applies T(x̂⁺) T(x̂)⁻¹ in closed form
    rng = np.random.default_rng(2)
    ekf = ObjectPoseEKF(study_camera(), Plane(), PAPER_LANDMARKS_O, EKFConfig(camera_bias=bias))
    ekf.initialize(O_TRUE + rng.normal(0, 0.01, 3), rot_to_quat(rot_exp(rng.normal(0, 0.05, 3)) @ R_TRUE))
    ekf.b_t = rng.normal(0, 0.02, 3)
    if bias == "pose":
        ekf.R_b = rot_exp(rng.normal(0, 0.02, 3))
    nb = ekf.nb
    cam = ekf.camera
    o, R, b_t, R_b = ekf.o, ekf.R, ekf.b_t.copy(), ekf.R_b.copy()
    Rct = cam.R_base_cam @ R_b
    c = cam.p_base_cam + b_t
    Ry, py = Rct.T @ R, Rct.T @ (o - c)
    T = ekf._chart_map()
    h = 1e-6
    for i in range(6 + nb):
        d = np.zeros(6 + nb)
        d[i] = h
        # the true state at chart error d: object o + R ζ_p, R Exp(ζ_θ); relative pose p_y + R_y η_p, R_y Exp(η_θ)
        o2, R2 = o + R @ d[0:3], R @ quat_to_rot_unchecked(quat_exp_unchecked(d[3:6]))
        Ry2 = Ry @ quat_to_rot_unchecked(quat_exp_unchecked(d[9:12])) if nb == 6 else cam.R_base_cam.T @ R2  # R_y = R_cᵀ R
        py2 = py + Ry @ d[6:9]
        Rct2 = R2 @ Ry2.T
        c2 = o2 - Rct2 @ py2
        glob = np.r_[o2 - o, quat_log_unchecked(rot_to_quat_unchecked(R2 @ R.T)), c2 - c]
        if nb == 6:
            glob = np.r_[glob, quat_log_unchecked(rot_to_quat_unchecked(Rct.T @ Rct2))]
        assert np.allclose(glob / h, T[:6 + nb, i], atol=1e-5), i
    # the closed-form reset against T(x̂⁺) T(x̂)⁻¹ for a finite correction
    dx = np.zeros(ekf._n)
    dx[:6 + nb] = [0.004, -0.003, 0.002, 0.01, -0.02, 0.015, 0.003, 0.002, -0.004, 0.01, 0.005, -0.01][:6 + nb]
    P = np.eye(ekf._n)
    G = ekf._chart_reset(P, dx)  # G P Gᵀ with P = I: G Gᵀ
    T0 = ekf._chart_map()
    ekf.x[0:3] += dx[0:3]
    q = quat_mul_unchecked(quat_exp_unchecked(dx[3:6]), ekf.x[3:7])
    ekf.x[3:7] = q / np.linalg.norm(q)
    ekf.b_t = ekf.b_t + dx[6:9]
    if nb == 6:
        ekf.R_b = ekf.R_b @ quat_to_rot_unchecked(quat_exp_unchecked(dx[9:12]))
    Gt = ekf._chart_map() @ np.linalg.inv(T0)
    assert np.allclose(G, Gt @ Gt.T, atol=1e-12)
    assert np.allclose(ekf._G, Gt, atol=1e-12)


def test_the_pose_prior_from_pnp_is_correlated_with_the_camera_error():
    # the PnP pose of the first image is the pose relative to the (uncalibrated) camera: moving the camera
    # by its error moves the pose estimate with it. P0 carries that (before: block-diagonal, pose NEES 4.7 × 6)
    ekf, _, _ = _bias_filter(3)
    P = ekf.P
    assert np.abs(P[:6, 6:12]).max() > 0.5 * 0.02**2
    # the pose relative to the camera keeps the §5.7 prior: that combination of pose and camera error is as
    # sure as the PnP, the pose alone is as unsure as the camera
    T = ekf._chart_map()
    Pc = np.linalg.solve(T, np.linalg.solve(T, P).T)
    eta_block = Pc[6:12, 6:12]
    assert np.allclose(eta_block, np.diag([0.01**2] * 3 + [math.radians(3.0) ** 2] * 3), rtol=1e-6, atol=1e-12)


# --- process noise -------------------------------------------------------------------------------------


@pytest.mark.parametrize("bias", ["none", "pose"])
def test_process_noise_scales_with_the_interval(bias):
    ekf = ObjectPoseEKF(study_camera(), Plane(), PAPER_LANDMARKS_O, EKFConfig(camera_bias=bias))
    ekf.initialize(O_TRUE, rot_to_quat(R_TRUE), v=(0.01, 0, 0), w=(0, 0.02, 0))
    n, nm = ekf._n, ekf._nm
    for k in (1.0, 5.0, 0.25, 0.0):
        P0 = ekf.P.copy()
        ekf.predict(k * ekf.cfg.dt)
        F = ekf._F
        Q = np.zeros((n, n))
        Q[nm:nm + 3, nm:nm + 3] = k * ekf.cfg.q_vel * np.eye(3)
        Q[nm + 3:, nm + 3:] = k * ekf.cfg.q_omega * np.eye(3)
        assert np.allclose(ekf.P, F @ P0 @ F.T + Q, rtol=1e-12, atol=1e-20), k
    # the paper's Q_d at the nominal step: step() without dt predicts over cfg.dt
    P0 = ekf.P.copy()
    ekf.predict()
    assert np.allclose(ekf.P, ekf._F @ P0 @ ekf._F.T + ekf._Qd, rtol=1e-12, atol=1e-20)


# --- the force direction of the wrong sign --------------------------------------------------------------


def _contact_filter(mode="tangent", tilt_deg=1.0):
    ekf = ObjectPoseEKF(study_camera(), Plane(), PAPER_LANDMARKS_O, EKFConfig(normal_mode=mode))
    # the estimate starts 1° off the true normal, inside its prior
    ekf.initialize(O_TRUE, rot_to_quat(rot_exp([math.radians(tilt_deg), 0, 0]) @ R_TRUE))
    return ekf


def _normal_error_deg(ekf):
    return math.degrees(math.acos(min(1.0, float(ekf.R[:, 2] @ R_TRUE[:, 2]))))


@pytest.mark.parametrize("mode", ["tangent", "full"])
def test_reversed_force_direction_is_rejected_and_counted(mode):
    rng = np.random.default_rng(4)
    ekf, ref = _contact_filter(mode), _contact_filter(mode)
    n_true = R_TRUE[:, 2]
    reps = []
    for k in range(10):
        nm = -(n_true + rng.normal(0, math.sqrt(5e-4), 3))  # the sign of the force pipeline is wrong
        p_q = O_TRUE + rng.normal(0, 1e-3, 3)
        reps.append(ekf.step(n_h=nm / np.linalg.norm(nm), p_q=p_q))
        if k < 4:
            ref.step(p_q=p_q)  # the same steps without a force direction
            # a rejected n_h changes nothing: the estimate is the one without it (so the normal is not
            # pushed away from the truth, as it was when the tangent gate let −n through)
            assert np.allclose(ekf.x, ref.x, rtol=0, atol=1e-15) and np.allclose(ekf.P, ref.P, rtol=0, atol=1e-18)
    first = reps[0]
    assert first.n_h_reversed and "n_h" in first.rejected and "n_h" not in first.used
    if mode == "tangent":
        # what the angle check is for: the tangent residual of −n is short, the 2-dof gate would pass it
        assert first.d2["n_h"] < ekf._thr2
    # rejected in every step until the contact rows are disabled (more than 3 rejections in a row), counted
    assert [r.n_h_reversed for r in reps[:4]] == [True] * 4
    assert not reps[3].contact_enabled and reps[4].dropped["n_h"] == "disabled"
    assert ekf.n_h_reversed == 4


def test_isolated_reversed_force_direction_leaves_the_contact_working():
    rng = np.random.default_rng(5)
    ekf = _contact_filter()
    n_true = R_TRUE[:, 2]
    flips = 0
    for k in range(60):
        nm = n_true + rng.normal(0, math.sqrt(5e-4), 3)
        if k % 5 == 2:
            nm = -nm
            flips += 1
        rep = ekf.step(n_h=nm / np.linalg.norm(nm), p_q=O_TRUE + rng.normal(0, 1e-3, 3))
        assert rep.n_h_reversed == (k % 5 == 2)
        assert rep.contact_enabled
    assert ekf.n_h_reversed == flips == 12
    # the good directions correct the 1° start; the reversed ones do not undo it
    assert _normal_error_deg(ekf) < 0.4


def test_normal_max_angle_boundaries():
    # a measured normal just inside the cone is gated as usual, just outside it is rejected as reversed
    for angle, reversed_ in ((math.radians(44.0), False), (math.radians(46.0), True)):
        ekf = _contact_filter(tilt_deg=0.0)
        nm = rot_exp([angle, 0, 0]) @ R_TRUE[:, 2]
        rep = ekf.update(n_h=nm, p_q=O_TRUE)
        assert rep.n_h_reversed == reversed_
        assert "n_h" in rep.rejected  # 44° is far outside the gate as well
    for bad in (0.0, -0.1, math.pi, float("nan"), "45"):
        with pytest.raises(ValueError, match="normal_max_angle"):
            ObjectPoseEKF(study_camera(), Plane(), PAPER_LANDMARKS_O, EKFConfig(normal_max_angle=bad))
    ObjectPoseEKF(study_camera(), Plane(), PAPER_LANDMARKS_O, EKFConfig(normal_max_angle=math.pi / 2))
