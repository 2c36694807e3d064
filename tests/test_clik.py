import math

import numpy as np
import pytest

from pbvic.control.clik import Clik, ClikParams, CompiledClik
from pbvic.spatial import rot_to_quat_floats
from pbvic.kinematics import Kinematics
from pbvic.spatial import quat_exp, quat_mul, rot_to_quat

Z3 = [0.0, 0.0, 0.0]
ELL = 0.3


@pytest.fixture(params=[Clik, CompiledClik], ids=["reference", "compiled"])
def clik_cls(request):
    """Every behaviour of the CLIK holds for the Python reference and the compiled kernel alike."""
    return request.param


@pytest.fixture(scope="module")
def kin():
    return Kinematics()


def _sigma_min(kin, q):
    J = kin.jacobian(q)
    J[3:] *= ELL
    return np.linalg.svd(J, compute_uv=False).min()


def _pose(kin, q):
    p, R = kin.tip_pose(q)
    return p, rot_to_quat(R)


def test_rot_to_quat_floats_matches_spatial():
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = quat_exp(rng.standard_normal(3) * 2)
        from pbvic.spatial import quat_to_rot

        R = quat_to_rot(q)
        np.testing.assert_allclose(rot_to_quat_floats(R.tolist()), rot_to_quat(R), atol=1e-14)


def test_converges_to_reachable_poses(clik_cls, kin):
    rng = np.random.default_rng(1)
    done = 0
    while done < 6:
        q_t = kin.q_min + (kin.q_max - kin.q_min) * (0.2 + 0.6 * rng.random(6))
        if _sigma_min(kin, q_t) < 0.15:
            continue
        q0 = np.clip(q_t + rng.uniform(-0.3, 0.3, 6), kin.q_min, kin.q_max)
        p, qq = _pose(kin, q_t)
        if done % 2:
            qq = -qq  # the hemisphere choice must make the sign irrelevant
        c = clik_cls(kin, q0=q0)
        for k in range(1500):
            c.step(p, qq, Z3, Z3)
            if np.linalg.norm(c.e_P) < 1e-7 and np.linalg.norm(c.e_O) < 1e-7:
                break
        p_e, R_e = kin.tip_pose(c.q_c)
        assert np.linalg.norm(p_e - p) < 1e-6
        q_e = rot_to_quat(R_e)
        assert 2 * math.acos(min(1.0, abs(q_e @ qq))) < 1e-6
        assert k < 1500
        done += 1


def _dls_reference(kin, q, p_r, q_r, v_r, w_r, P: ClikParams):
    """Independent recomputation of MATH §7 with an SVD for σ_min."""
    p_e, R_e = kin.tip_pose(q)
    q_e = rot_to_quat(R_e)
    if q_e @ q_r < 0:
        q_r = -q_r
    e_O = quat_mul(q_r, q_e * [1, -1, -1, -1])[1:]
    v = np.concatenate([np.asarray(v_r) + P.K_P * (p_r - p_e), np.asarray(w_r) + P.K_O * e_O])
    J = kin.jacobian(q)
    S = np.diag([1, 1, 1, ELL, ELL, ELL])
    Js, vs = S @ J, S @ v
    smin = np.linalg.svd(Js, compute_uv=False).min()
    lam2 = (1 - (smin / P.eps_s) ** 2) * P.lambda_max**2 if smin < P.eps_s else 0.0
    return Js.T @ np.linalg.solve(Js @ Js.T + lam2 * np.eye(6), vs), smin, lam2


@pytest.mark.parametrize("q5", [0.8, 0.1, 0.02, 0.0])
def test_step_matches_the_dls_formula(clik_cls, kin, q5):
    q = np.array([0.2, 0.4, -0.5, 0.3, q5, -0.2])
    P = ClikParams(dq_max=1e6)  # no rate clamp: compare the raw DLS solution
    c = clik_cls(kin, P, q0=q)
    p_r, qq = _pose(kin, q + [0.001, -0.002, 0.001, 0.003, 0.002, -0.001])
    v_r, w_r = [0.01, -0.02, 0.0], [0.05, 0.0, -0.03]
    expected, smin, lam2 = _dls_reference(kin, q, p_r, qq, v_r, w_r, P)
    c.step(p_r, qq, v_r, w_r)
    np.testing.assert_allclose(c.dq, expected, rtol=1e-8, atol=1e-10)
    assert c.lambda2 == pytest.approx(lam2, abs=1e-15)
    if lam2 > 0:  # σ² is what an eigen-solver resolves (to ~ε‖J_s J_sᵀ‖): at q5 = 0 σ itself is that noise's root
        assert c.sigma_min ** 2 == pytest.approx(smin ** 2, rel=1e-8, abs=1e-15)
    np.testing.assert_allclose(c.q_c, q + 1e-3 * expected, atol=1e-12)


def _check_bounded(c, kin, qs, dqs):
    qs, dqs = np.array(qs), np.array(dqs)
    assert np.all(np.isfinite(qs)) and np.all(np.isfinite(dqs))
    assert np.all(np.abs(dqs) <= 3.0 * (1 + 1e-12))
    assert np.all(qs >= kin.q_min) and np.all(qs <= kin.q_max)
    assert np.all(np.abs(np.diff(qs, axis=0)) <= 3.0e-3 * (1 + 1e-9))


def test_through_the_wrist_singularity_stays_bounded(clik_cls, kin):
    # a straight tip path whose orientation sweeps q5 through 0 (j4 and j6 aligned)
    qa = np.array([0.1, 0.4, -0.4, 0.5, 0.15, -0.3])
    qb = np.array([0.1, 0.4, -0.4, 0.5, -0.15, -0.3])
    c = clik_cls(kin, q0=qa)
    pa, Qa = _pose(kin, qa)
    pb, Qb = _pose(kin, qb)
    qs, dqs, lam = [], [], []
    n = 1500
    for k in range(n + 500):
        s = min(k / n, 1.0)
        p = pa + s * (pb - pa)
        from pbvic.spatial import quat_slerp

        Q = quat_slerp(Qa, Qb, s)
        c.step(p, Q, Z3, Z3)
        qs.append(c.q_c.copy())
        dqs.append(c.dq.copy())
        lam.append(c.lambda2)
    _check_bounded(c, kin, qs, dqs)
    assert max(lam) > 0.0  # the damping did engage near q5 = 0
    assert min(abs(q[4]) for q in qs) < 0.02
    assert c.eig_evals > 0
    assert np.linalg.norm(c.e_P) < 1e-3 and np.linalg.norm(c.e_O) < 1e-2
    # commanded *to* the singular pose: settles without blow-up, close to it
    q_s = qa.copy()
    q_s[4] = 0.0
    ps, Qs = _pose(kin, q_s)
    qs, dqs = [], []
    for _ in range(1500):
        c.step(ps, Qs, Z3, Z3)
        qs.append(c.q_c.copy())
        dqs.append(c.dq.copy())
    _check_bounded(c, kin, qs, dqs)
    assert np.linalg.norm(c.e_P) < 1e-3 and np.linalg.norm(c.e_O) < 1e-3


def test_out_of_reach_target_stays_bounded(clik_cls, kin):
    q0 = np.array([0.0, 0.3, -0.5, 0.0, -1.0, 0.0])
    c = clik_cls(kin, q0=q0)
    _, Q = _pose(kin, q0)
    target = np.array([3.0, 0.5, 1.0])
    qs, dqs, lam = [], [], []
    for _ in range(3000):
        c.step(target, Q, Z3, Z3)
        qs.append(c.q_c.copy())
        dqs.append(c.dq.copy())
        lam.append(c.lambda2)
    _check_bounded(c, kin, qs, dqs)
    assert max(lam) > 0.0  # stretched arm: elbow singularity, damping on
    p_e, _ = kin.tip_pose(c.q_c)
    # it gets as far as it can toward the target and stays there (no oscillation at the end)
    assert np.linalg.norm(p_e - target) < np.linalg.norm(kin.tip_pose(q0)[0] - target) - 0.3
    assert np.abs(np.array(qs[-1]) - np.array(qs[-200])).max() < 0.05


def test_joint_limits_never_exceeded(clik_cls, kin):
    q0 = np.array([2.6, 0.3, -0.5, 0.0, -1.0, 0.0])
    c = clik_cls(kin, q0=q0)
    p0, Q0 = _pose(kin, q0)
    qs, dqs = [], []
    for k in range(2500):
        # rotate the target about the base z beyond j1's limit (2.967 rad)
        a = 2.6 + 0.8 * k / 2000
        Rz = np.array([[math.cos(a - 2.6), -math.sin(a - 2.6), 0], [math.sin(a - 2.6), math.cos(a - 2.6), 0], [0, 0, 1]])
        Q = quat_mul(rot_to_quat(Rz), Q0)
        c.step(Rz @ p0, Q, Z3, Z3)
        qs.append(c.q_c.copy())
        dqs.append(c.dq.copy())
    _check_bounded(c, kin, qs, dqs)
    assert max(q[0] for q in qs) == pytest.approx(kin.q_max[0])
    assert c.pos_limited > 0
    # a margin keeps the set-point inside by that much
    c2 = clik_cls(kin, ClikParams(limit_margin=0.1), q0=q0)
    for k in range(1500):
        a = 0.8 * k / 1000
        Rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
        c2.step(Rz @ p0, quat_mul(rot_to_quat(Rz), Q0), Z3, Z3)
        assert c2.q_c[0] <= kin.q_max[0] - 0.1 + 1e-12


def test_params_and_inputs_validated(clik_cls, kin):
    for kw, name in [(dict(K_P=2500.0), "K_P"), (dict(K_O=-1.0), "K_O"), (dict(eps_s=0.0), "eps_s"),
                     (dict(dq_max=[1.0, -1.0]), "dq_max"), (dict(lambda_max=float("nan")), "lambda_max")]:
        with pytest.raises(ValueError, match=name):
            ClikParams(**kw)
    c = clik_cls(kin, q0=np.zeros(6))
    with pytest.raises(ValueError, match="p_r"):
        c.step([0, 0, np.nan], [1, 0, 0, 0], Z3, Z3)
    with pytest.raises(ValueError, match="q_r"):
        c.step(Z3, [1, 1, 0, 0], Z3, Z3)
    with pytest.raises(ValueError, match="q0"):
        c.reset(np.zeros(5))
