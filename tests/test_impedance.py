import math

import numpy as np
import pytest

from pbvic.control.impedance import (
    impedance_step_unchecked,
    PAPER_IMPEDANCE,
    ImpedanceParams,
    ImpedanceState,
    impedance_step,
    rotational_energy,
    rotational_stiffness_moment,
    translational_energy,
)
from pbvic.spatial import quat_conj, quat_exp, quat_mul, quat_to_rot, rot_log, rot_to_quat

T = 1e-3
Z3 = np.zeros(3)
QI = np.array([1.0, 0.0, 0.0, 0.0])


def _spd(rng, scale, cond=3.0):
    A = rng.standard_normal((3, 3))
    U, _ = np.linalg.qr(A)
    return scale * U @ np.diag([1.0, 0.5 * (1 + cond), cond]) @ U.T


def test_defaults_are_the_paper_values_but_the_damping():
    p = ImpedanceParams()
    paper = ImpedanceParams(**PAPER_IMPEDANCE)
    for name, v in dict(M_p=40, D_p=26.3, K_p=1020, M_o=15, D_o=17.4, K_o=3).items():
        np.testing.assert_array_equal(getattr(paper, name), v * np.eye(3))
        np.testing.assert_array_equal(getattr(p, name), (1000.0 if name == "D_p" else v) * np.eye(3))


def test_translational_steady_state_is_K_inverse_h():
    rng = np.random.default_rng(0)
    K = _spd(rng, 800.0)
    M = 40.0 * np.eye(3)
    D = 2.0 * 0.9 * math.sqrt(40.0 * 2400.0) * np.eye(3)  # well damped: converges in a few thousand steps
    par = ImpedanceParams(M_p=M, D_p=D, K_p=K)
    st = ImpedanceState()
    h_e = np.array([3.0, -7.0, 20.0])
    p_d = np.array([0.5, 0.1, 0.3])
    for _ in range(20000):
        impedance_step_unchecked(st, par._g, T, p_d, QI, Z3, Z3, h_e, Z3)
    p_r, q_r, v_r, w_r = impedance_step(st, par, T, p_d, QI, Z3, Z3, h_e, Z3)
    e = p_d - p_r
    np.testing.assert_allclose(e, np.linalg.solve(K, -h_e), rtol=1e-9, atol=1e-12)
    # a table pushing up (h_e up) moves the reference up, out of the surface
    par_iso = ImpedanceParams(D_p=2.0 * math.sqrt(40.0 * 1020.0))  # critically damped
    st = ImpedanceState()
    for _ in range(8000):
        impedance_step_unchecked(st, par_iso._g, T, Z3, QI, Z3, Z3, [0, 0, 51.0], Z3)
    p_r, *_ = impedance_step(st, par_iso, T, Z3, QI, Z3, Z3, [0, 0, 51.0], Z3)
    assert p_r[2] == pytest.approx(51.0 / 1020.0, rel=1e-9)


def test_rotational_steady_state_asin_m_over_k():
    par = ImpedanceParams(**PAPER_IMPEDANCE)  # K_o = 3 I
    st = ImpedanceState()
    # constant moment of the robot on the environment m = −m_e = 0.1 N·m about z (R_d = I, so ^r m ∥ z)
    for _ in range(45000):  # slow pole 0.21 s⁻¹ (MATH §6.4): residual ≈ 1.5e-4°
        impedance_step_unchecked(st, par._g, T, Z3, QI, Z3, Z3, Z3, [0, 0, -0.1])
    p_r, q_r, v_r, w_r = impedance_step(st, par, T, Z3, QI, Z3, Z3, Z3, [0, 0, -0.1])
    phi = rot_log(quat_to_rot(q_r))
    assert math.degrees(np.linalg.norm(phi)) == pytest.approx(math.degrees(math.asin(0.1 / 3.0)), abs=5e-4)
    assert math.degrees(math.asin(0.1 / 3.0)) == pytest.approx(1.910, abs=5e-4)
    # the compliant frame yields to the environment's moment m_e (about −z), like p_r yields along h_e
    assert phi[2] < 0 and abs(phi[0]) < 1e-12 and abs(phi[1]) < 1e-12


def test_free_space_tracks_exactly_while_desired_moves():
    par = ImpedanceParams(**PAPER_IMPEDANCE)
    st = ImpedanceState()
    for k in range(2000):
        t = k * T
        p_d = np.array([0.3 + 0.1 * math.sin(t), -0.2 * t, 0.5 + t * t])
        w = np.array([0.3, -0.5, 0.8])
        q_d = quat_exp(w * t)
        q_d = quat_mul(q_d, rot_to_quat(np.diag([1.0, -1.0, -1.0])))
        v_d = np.array([0.1 * math.cos(t), -0.2, 2 * t])
        q_d = q_d / math.sqrt(q_d @ q_d)  # what the validated step uses
        p_r, q_r, v_r, w_r = impedance_step(st, par, T, p_d, q_d, v_d, w, Z3, Z3)
        np.testing.assert_array_equal(p_r, p_d)
        np.testing.assert_array_equal(v_r, v_d)
        np.testing.assert_array_equal(q_r, q_d)
        np.testing.assert_array_equal(w_r, w)


def test_reference_angular_velocity_is_consistent_with_reference_orientation():
    """ω_r must be the angular velocity of R_r (central difference of successive outputs)."""
    rng = np.random.default_rng(4)
    par = ImpedanceParams(K_o=_spd(rng, 3.0), D_o=_spd(rng, 5.0))
    st = ImpedanceState()
    st.Q_rd[:] = quat_exp([0.3, -0.2, 0.4]).tolist()
    st.dw[:] = [0.5, -0.3, 0.2]
    w_d = np.array([0.2, 0.1, -0.3])
    Rs, ws = [], []
    for k in range(3):
        q_d = quat_exp(w_d * k * T)
        _, q_r, _, w_r = impedance_step(st, par, T, Z3, q_d, Z3, w_d, Z3, [0.05, 0.02, -0.01])
        Rs.append(quat_to_rot(q_r))
        ws.append(w_r)
    w_fd = rot_log(Rs[2] @ Rs[0].T) / (2 * T)
    np.testing.assert_allclose(w_fd, ws[1], atol=2e-3 * np.linalg.norm(ws[1]) + 1e-4)


def test_free_response_energy_decays_monotonically():
    rng = np.random.default_rng(5)
    par = ImpedanceParams(K_p=_spd(rng, 600.0), K_o=_spd(rng, 2.0), D_o=_spd(rng, 8.0))
    st = ImpedanceState()
    st.e[:] = [0.01, -0.02, 0.005]
    st.de[:] = [0.05, 0.0, -0.03]
    st.Q_rd[:] = quat_exp([0.4, 0.2, -0.5]).tolist()
    st.dw[:] = [0.1, -0.2, 0.05]
    Et = [translational_energy(st, par)]
    Er = [rotational_energy(st, par)]
    for _ in range(8000):
        impedance_step_unchecked(st, par._g, T, Z3, QI, Z3, Z3, Z3, Z3)
        Et.append(translational_energy(st, par))
        Er.append(rotational_energy(st, par))
    Et, Er = np.array(Et), np.array(Er)
    # semi-implicit Euler: the sampled energy may rise by O(T) relative; allow 1e-3 relative per step
    assert np.all(np.diff(Et) <= 1e-3 * Et[:-1])
    assert np.all(np.diff(Er) <= 1e-3 * Er[:-1])
    assert Et[-1] < 0.2 * Et[0]
    assert Er[-1] < 0.2 * Er[0]


def test_anisotropic_elastic_moment_is_the_gradient_of_the_energy():
    """dU/dt = (K'_o ε)ᵀ Δω with U = 2 εᵀ K_o ε and d/dt Q = ½ (0, Δω) ⊗ Q (MATH §6.2)."""
    rng = np.random.default_rng(6)
    for _ in range(10):
        K = _spd(rng, 3.0, cond=5.0)
        Q0 = quat_exp(rng.standard_normal(3))
        dw = rng.standard_normal(3)
        h = 1e-6

        def U(t):
            Q = quat_mul(quat_exp(t * dw), Q0)
            return 2.0 * Q[1:] @ K @ Q[1:]

        dU = (U(h) - U(-h)) / (2 * h)
        assert dU == pytest.approx(rotational_stiffness_moment(Q0, K) @ dw, rel=1e-7, abs=1e-9)
        # invariance under the quaternion sign flip
        np.testing.assert_allclose(rotational_stiffness_moment(-Q0, K), rotational_stiffness_moment(Q0, K))


def test_anisotropic_steady_state_balances_the_moment_in_the_compliant_frame():
    rng = np.random.default_rng(7)
    K = _spd(rng, 3.0, cond=4.0)
    par = ImpedanceParams(K_o=K, D_o=5.0, M_o=1.0)
    st = ImpedanceState()
    q_d = quat_exp([0.2, -0.4, 0.3])
    m_e = np.array([0.08, -0.05, 0.12])
    for _ in range(40000):
        impedance_step_unchecked(st, par._g, T, Z3, q_d, Z3, Z3, Z3, m_e)
    _, q_r, _, _ = impedance_step(st, par, T, Z3, q_d, Z3, Z3, Z3, m_e)
    R_r = quat_to_rot(q_r)
    r_m = R_r.T @ (-m_e)
    np.testing.assert_allclose(rotational_stiffness_moment(st.Q_rd, K), r_m, atol=1e-9)
    # state consistency: Q_rd is the quaternion of R_rᵀ R_d
    Q_rd = quat_mul(quat_conj(q_r), q_d)
    assert abs(abs(Q_rd @ np.array(st.Q_rd)) - 1.0) < 1e-12
    # isotropic would have given a different direction: anisotropy really matters here
    iso = np.linalg.eigvalsh(K)
    assert iso.max() / iso.min() > 2.0


@pytest.mark.parametrize(
    "kw,name",
    [
        (dict(K_p=-1.0), "K_p"),
        (dict(D_p=0.0), "D_p"),
        (dict(M_o=np.array([[1.0, 2.0], [2.0, 1.0]])), "M_o"),
        (dict(K_o=np.array([[1.0, 0.5, 0], [0, 1.0, 0], [0, 0, 1.0]])), "K_o"),  # not symmetric
        (dict(K_o=np.diag([1.0, -1.0, 1.0])), "K_o"),  # indefinite
        (dict(M_p=np.nan), "M_p"),
        (dict(D_o=[1.0, 2.0, 0.0]), "D_o"),
    ],
)
def test_non_pd_params_rejected_naming_the_parameter(kw, name):
    with pytest.raises(ValueError, match=name):
        ImpedanceParams(**kw)


def test_bad_step_inputs_rejected():
    st, par = ImpedanceState(), ImpedanceParams(**PAPER_IMPEDANCE)
    with pytest.raises(ValueError, match="h_e"):
        impedance_step(st, par, T, Z3, QI, Z3, Z3, [np.nan, 0, 0], Z3)
    with pytest.raises(ValueError, match="p_d"):
        impedance_step(st, par, T, np.zeros(4), QI, Z3, Z3, Z3, Z3)
    with pytest.raises(ValueError, match="q_d"):
        impedance_step(st, par, T, Z3, [2.0, 0, 0, 0], Z3, Z3, Z3, Z3)
    with pytest.raises(ValueError, match="dt"):
        impedance_step(st, par, 0.0, Z3, QI, Z3, Z3, Z3, Z3)
    # rotation matrices are accepted for R_d
    p_r, q_r, _, _ = impedance_step(st, par, T, Z3, np.diag([1.0, -1.0, -1.0]), Z3, Z3, Z3, Z3)
    np.testing.assert_allclose(quat_to_rot(q_r), np.diag([1.0, -1.0, -1.0]), atol=1e-15)


# --- MATH §6.4: the paper's parameters against K_e = 46 000 N/m, 1-D, ideal tracking ------------------


K_E = 46000.0


def _closed_loop_matrix(par):
    """State map (e, ė) → (e, ė) of our impedance_step closed through h_e = K_e·(−p_r), p_d = 0."""
    A = np.zeros((2, 2))
    for j, (e0, de0) in enumerate([(1.0, 0.0), (0.0, 1.0)]):
        st = ImpedanceState()
        st.e[2], st.de[2] = e0, de0
        p_r = 0.0 - e0
        impedance_step(st, par, T, Z3, QI, Z3, Z3, [0, 0, -K_E * p_r], Z3)
        A[:, j] = st.e[2], st.de[2]
    return A


def test_spectral_radius_semi_implicit_vs_explicit():
    par = ImpedanceParams(**PAPER_IMPEDANCE)
    rho = max(abs(np.linalg.eigvals(_closed_loop_matrix(par))))
    assert rho == pytest.approx(0.99967, abs=1e-5)
    assert rho < 1.0
    # explicit Euler on the same loop would be unstable (MATH §6.4: 1.00026)
    M, D, K = 40.0, 26.3, 1020.0
    A_exp = np.array([[1.0, T], [-T * (K + K_E) / M, 1.0 - T * D / M]])
    assert max(abs(np.linalg.eigvals(A_exp))) == pytest.approx(1.00026, abs=1e-5)
    # one extra step of delay makes even semi-implicit unstable with D_p = 26.3 ...
    A_del = np.zeros((3, 3))  # state (e, ė, p_r delayed)
    for j in range(3):
        x = np.eye(3)[j]
        st = ImpedanceState()
        st.e[2], st.de[2] = x[0], x[1]
        p_r_new, *_ = impedance_step(st, par, T, Z3, QI, Z3, Z3, [0, 0, -K_E * x[2]], Z3)
        A_del[:, j] = st.e[2], st.de[2], -x[0]  # next delayed p_r = p_r of this step's input state
    assert max(abs(np.linalg.eigvals(A_del))) > 1.0
    # ... while the MATH minimum D_p for 1 ms of extra delay (46 Ns/m) restores it
    par2 = ImpedanceParams(D_p=60.0)
    for j in range(3):
        x = np.eye(3)[j]
        st = ImpedanceState()
        st.e[2], st.de[2] = x[0], x[1]
        impedance_step(st, par2, T, Z3, QI, Z3, Z3, [0, 0, -K_E * x[2]], Z3)
        A_del[:, j] = st.e[2], st.de[2], -x[0]
    assert max(abs(np.linalg.eigvals(A_del))) < 1.0


def test_paper_task_1d_bounded_and_about_50N():
    """Surface at z = 0, desired tip from +0.05 to −0.05 at 0.01 m/s (trapezoid), hold 2 s: h_e ≈ 49.9 N up."""
    from pbvic.control.planner import TrapezoidProfile

    prof = TrapezoidProfile(0.10, 0.01, 0.01)
    par = ImpedanceParams(**PAPER_IMPEDANCE)
    st = ImpedanceState()
    p_r = 0.05
    forces = []
    n = int(round((prof.t_f + 2.0) / T))
    for k in range(n):
        t = k * T
        s, sd = prof.eval(min(t, prof.t_f))
        p_d, v_d = 0.05 - s, -sd
        h = K_E * max(0.0, -p_r)  # environment pushes up on the tool when it is below the surface
        impedance_step_unchecked(st, par._g, T, (0, 0, p_d), QI, (0, 0, v_d), Z3, (0, 0, h), Z3)
        p_r = st.p_r[2]
        forces.append(h)
    f = np.array(forces)
    assert f.max() < 60.0  # bounded, no bouncing
    last = f[-1000:]
    assert last.mean() == pytest.approx(49.9, abs=0.2)
    assert 1.0 < last.max() - last.min() < 8.0  # the lightly damped ripple MATH reports (≈ 3.9 N p-p)


def test_isotropic_fast_path_equals_the_general_path():
    par = ImpedanceParams(**PAPER_IMPEDANCE)
    assert par._g["iso"]
    g_general = dict(par._g, iso=False)
    a, b = ImpedanceState(), ImpedanceState()
    rng = np.random.default_rng(9)
    q_d = quat_exp([0.3, -0.1, 0.2])
    for k in range(300):
        h = rng.standard_normal(3) * 20
        m = rng.standard_normal(3) * 0.2
        impedance_step_unchecked(a, par._g, T, [0.1, 0.2, 0.3], q_d, Z3, Z3, h, m)
        impedance_step_unchecked(b, g_general, T, [0.1, 0.2, 0.3], q_d, Z3, Z3, h, m)
    np.testing.assert_allclose(a.p_r, b.p_r, atol=1e-14)
    np.testing.assert_allclose(a.q_r, b.q_r, atol=1e-14)
    np.testing.assert_allclose(a.w_r, b.w_r, atol=1e-14)
    assert np.linalg.norm(a.dw) > 1e-4  # the rotational part was exercised
    assert not ImpedanceParams(K_o=[3.0, 3.0, 4.0])._g["iso"]
