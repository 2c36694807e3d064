"""Property tests of pbvic/spatial.py against MATH.md §0.2 and §1, SciPy and Pinocchio."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from pbvic import spatial as sp

settings.register_profile("pbvic", max_examples=150, deadline=None, derandomize=True)
settings.load_profile("pbvic")

_f = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)
quats = st.tuples(_f, _f, _f, _f).map(np.array).filter(lambda q: np.linalg.norm(q) > 0.1).map(lambda q: q / np.linalg.norm(q))
vec3 = st.tuples(*(st.floats(-10.0, 10.0, allow_nan=False),) * 3).map(np.array)
# rotation vectors with |φ| < π (the domain where Log∘Exp is the identity), including tiny ones
rotvecs = st.one_of(
    vec3.filter(lambda v: np.linalg.norm(v) > 1e-12).map(lambda v: v / np.linalg.norm(v)).flatmap(
        lambda u: st.floats(0.0, math.pi - 1e-6).map(lambda a: a * u)
    ),
    vec3.map(lambda v: 1e-10 * v),
)
unit_t = st.floats(0.0, 1.0)


def _canon(q):
    """Sign convention of rot_to_quat: η ≥ 0."""
    return q if q[0] >= 0 else -q


def _close_up_to_sign(a, b, atol=1e-12):
    return np.allclose(a, b, atol=atol) or np.allclose(a, -b, atol=atol)


# --- rotation matrix of a quaternion -------------------------------------------------------------------


@given(quats)
def test_rotation_is_orthonormal_with_det_one(q):
    R = sp.quat_to_rot(q)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-14)
    assert abs(np.linalg.det(R) - 1.0) < 1e-14


@given(quats)
def test_rotation_matches_math_formula(q):
    eta, eps = q[0], q[1:]
    R = (eta**2 - eps @ eps) * np.eye(3) + 2 * np.outer(eps, eps) + 2 * eta * sp.skew(eps)
    np.testing.assert_allclose(sp.quat_to_rot(q), R, atol=1e-14)


@given(quats, quats)
def test_product_composes_rotations(p, q):
    np.testing.assert_allclose(sp.quat_to_rot(sp.quat_mul(p, q)), sp.quat_to_rot(p) @ sp.quat_to_rot(q), atol=1e-14)


@given(quats)
def test_conjugate_is_inverse(q):
    np.testing.assert_allclose(sp.quat_mul(q, sp.quat_conj(q)), [1, 0, 0, 0], atol=1e-15)
    np.testing.assert_allclose(sp.quat_mul(sp.quat_conj(q), q), [1, 0, 0, 0], atol=1e-15)
    np.testing.assert_allclose(sp.quat_to_rot(sp.quat_conj(q)), sp.quat_to_rot(q).T, atol=1e-15)


@given(quats, st.floats(0.2, 5.0))
def test_quat_to_rot_normalises(q, scale):
    np.testing.assert_allclose(sp.quat_to_rot(scale * q), sp.quat_to_rot(q), atol=1e-14)
    np.testing.assert_allclose(np.linalg.norm(sp.quat_normalize(scale * q)), 1.0, atol=1e-15)


@given(quats)
@example(np.array([0.0, 1.0, 0.0, 0.0]))  # π about x: the trace branch is not taken
@example(np.array([0.0, 0.0, 0.0, 1.0]))
@example(np.array([1.0, 0.0, 0.0, 0.0]))
def test_rot_to_quat_inverts_quat_to_rot_with_nonnegative_eta(q):
    r = sp.rot_to_quat(sp.quat_to_rot(q))
    assert r[0] >= 0.0
    assert abs(np.linalg.norm(r) - 1.0) < 1e-15
    if abs(q[0]) > 1e-9:
        np.testing.assert_allclose(r, _canon(q), atol=1e-12)  # sign-consistent, not just ±
    else:
        assert _close_up_to_sign(r, q)


# --- Exp / Log ---------------------------------------------------------------------------------------------


@given(rotvecs)
def test_exp_log_inverse(phi):
    q = sp.quat_exp(phi)
    assert abs(np.linalg.norm(q) - 1.0) < 1e-15
    np.testing.assert_allclose(sp.quat_log(q), phi, atol=1e-12)
    np.testing.assert_allclose(sp.rot_log(sp.rot_exp(phi)), phi, atol=1e-9)
    assert abs(sp.quat_angle(q) - np.linalg.norm(phi)) < 1e-12


@given(quats)
def test_log_exp_is_identity_up_to_sign(q):
    phi = sp.quat_log(q)
    assert np.linalg.norm(phi) <= math.pi + 1e-12
    assert _close_up_to_sign(sp.quat_exp(phi), q)


@given(rotvecs)
def test_exp_matches_scipy_rotvec(phi):
    np.testing.assert_allclose(sp.quat_to_rot(sp.quat_exp(phi)), Rotation.from_rotvec(phi).as_matrix(), atol=1e-14)
    np.testing.assert_allclose(sp.rot_exp(phi), Rotation.from_rotvec(phi).as_matrix(), atol=1e-14)
    q = sp.quat_exp(phi)
    assert q[0] >= 0.0
    assert _close_up_to_sign(q, Rotation.from_rotvec(phi).as_quat(scalar_first=True), atol=1e-14)


# --- slerp and hemisphere ---------------------------------------------------------------------------------


@given(quats, quats)
def test_slerp_endpoints_and_unit_norm(q0, q1):
    assert _close_up_to_sign(sp.quat_slerp(q0, q1, 0.0), q0)
    assert _close_up_to_sign(sp.quat_slerp(q0, q1, 1.0), q1)
    for t in (0.1, 0.37, 0.5, 0.9):
        assert abs(np.linalg.norm(sp.quat_slerp(q0, q1, t)) - 1.0) < 1e-14


@given(quats, quats, unit_t)
# a 3.6° arc, inside the normalised-lerp branch (q0·q1 > 0.9995), whose comment claims 1e-7 accuracy
@example(np.array([1.0, 0.0, 0.0, 0.0]), sp.quat_exp([0.0632, 0.0, 0.0]), 0.2)
def test_slerp_constant_angular_rate_on_the_shorter_arc(q0, q1, t):
    total = sp.quat_angle(sp.quat_mul(sp.quat_conj(q0), q1))  # ≤ π: the shorter arc
    qt = sp.quat_slerp(q0, q1, t)
    a0 = sp.quat_angle(sp.quat_mul(sp.quat_conj(q0), qt))
    a1 = sp.quat_angle(sp.quat_mul(sp.quat_conj(qt), q1))
    # angle from q0 grows linearly with t and the path never leaves the geodesic; 1e-7 rad is the accuracy
    # spatial.py's comment claims for its normalised-lerp branch (the exact formula gives ~1e-15)
    assert abs(a0 - t * total) < 1e-7
    assert abs(a1 - (1.0 - t) * total) < 1e-7


@given(quats, quats)
def test_slerp_takes_shorter_arc(q0, q1):
    mid = sp.quat_slerp(q0, q1, 0.5)
    total = sp.quat_angle(sp.quat_mul(sp.quat_conj(q0), q1))
    assert sp.quat_angle(sp.quat_mul(sp.quat_conj(q0), mid)) <= 0.5 * total + 1e-9
    # the same rotation from −q1 gives the same interpolated rotation, unless the relative rotation is
    # exactly π (q0·q1 = 0), where both arcs are equally short and the choice is arbitrary
    if abs(q0 @ q1) > 1e-6:
        np.testing.assert_allclose(sp.quat_to_rot(sp.quat_slerp(q0, -q1, 0.5)), sp.quat_to_rot(mid), atol=1e-12)


@given(quats, quats)
def test_hemisphere(q, ref):
    h = sp.quat_hemisphere(q, ref)
    assert h @ ref >= 0.0
    assert np.array_equal(h, q) or np.array_equal(h, -q)
    np.testing.assert_allclose(sp.quat_to_rot(h), sp.quat_to_rot(q), atol=1e-15)


# --- E, E_ω, K'ε, Λ, Γ, L ----------------------------------------------------------------------------------


spd3 = st.tuples(*(st.floats(-2.0, 2.0),) * 9).map(lambda a: np.array(a).reshape(3, 3)).map(lambda A: A @ A.T + 0.1 * np.eye(3))


@given(quats, spd3)
def test_rotational_stiffness_invariant_under_sign_flip(q, K):
    def moment(eta, eps):
        return 2.0 * sp.E_matrix(eta, eps).T @ K @ eps  # K'_o ε, MATH §6.2

    np.testing.assert_allclose(moment(q[0], q[1:]), moment(-q[0], -q[1:]), atol=1e-13)
    np.testing.assert_allclose(sp.E_matrix(q[0], q[1:]), q[0] * np.eye(3) - sp.skew(q[1:]), atol=0)


@given(quats)
def test_E_omega_identities(q):
    E = sp.E_omega(q)
    assert E.shape == (3, 4)
    np.testing.assert_allclose(E @ E.T, np.eye(3), atol=1e-14)
    np.testing.assert_allclose(E @ q, np.zeros(3), atol=1e-15)
    np.testing.assert_allclose(E[:, 0], -q[1:], atol=0)
    np.testing.assert_allclose(E[:, 1:], q[0] * np.eye(3) + sp.skew(q[1:]), atol=1e-16)


@given(quats, vec3.map(lambda w: 0.3 * w))
def test_omega_from_quaternion_rate_by_finite_differences(q0, omega):
    def Q(t):
        return sp.quat_mul(sp.quat_exp(omega * t), q0)

    t, h = 0.37, 1e-6
    qdot = (Q(t + h) - Q(t - h)) / (2 * h)
    np.testing.assert_allclose(2.0 * sp.E_omega(Q(t)) @ qdot, omega, atol=2e-8 * (1 + np.linalg.norm(omega)))
    np.testing.assert_allclose(0.5 * sp.E_omega(Q(t)).T @ omega, qdot, atol=1e-8 * (1 + np.linalg.norm(omega)))
    # Q̇ = ½ (0, ω) ⊗ Q  (unchecked kernel: the public quat_mul refuses a pure quaternion with |ω| < 1e-9)
    np.testing.assert_allclose(0.5 * sp.quat_mul_unchecked(np.r_[0.0, omega], Q(t)), qdot, atol=1e-8 * (1 + np.linalg.norm(omega)))


@given(vec3, vec3)
def test_skew_is_cross_product(a, b):
    S = sp.skew(a)
    np.testing.assert_allclose(S @ b, np.cross(a, b), atol=1e-12)
    np.testing.assert_array_equal(S, -S.T)


@given(vec3, vec3, vec3)
def test_Lambda_Gamma_structure(p, v, w):
    La = sp.Lambda(p)
    assert La.shape == (3, 6)
    np.testing.assert_array_equal(La[:, :3], np.eye(3))
    np.testing.assert_array_equal(La[:, 3:], -sp.skew(p))
    # Λ(p) [v; ω] = v + ω × p: the velocity of a point at p
    np.testing.assert_allclose(La @ np.r_[v, w], v + np.cross(w, p), atol=1e-10)
    G = sp.Gamma(p)
    assert G.shape == (6, 6)
    np.testing.assert_array_equal(G[:3], La)
    np.testing.assert_array_equal(G[3:, :3], np.zeros((3, 3)))
    np.testing.assert_array_equal(G[3:, 3:], np.eye(3))


@given(quats)
def test_L_matrix(q):
    L = sp.L_matrix(q)
    assert L.shape == (6, 7)
    np.testing.assert_array_equal(L[:3, :3], np.eye(3))
    np.testing.assert_array_equal(L[:3, 3:], np.zeros((3, 4)))
    np.testing.assert_array_equal(L[3:, :3], np.zeros((3, 3)))
    np.testing.assert_allclose(L[3:, 3:], 2.0 * sp.E_omega(q), atol=0)


# --- storage-order boundary: SciPy and Pinocchio --------------------------------------------------------


@given(quats)
def test_xyzw_round_trip_and_scipy(q):
    x = sp.to_xyzw(q)
    np.testing.assert_array_equal(x, [q[1], q[2], q[3], q[0]])
    np.testing.assert_array_equal(sp.from_xyzw(x), q)
    np.testing.assert_allclose(Rotation.from_quat(x).as_matrix(), sp.quat_to_rot(q), atol=1e-14)
    assert _close_up_to_sign(sp.from_xyzw(Rotation.from_matrix(sp.quat_to_rot(q)).as_quat()), q, atol=1e-12)


def test_pinocchio_constructor_order():
    # pinocchio 4.1: Quaternion(vec4) takes (x, y, z, w); Quaternion(w, x, y, z) takes scalars scalar first
    qp = pin.Quaternion(np.array([0.1, 0.2, 0.3, 0.9]))
    assert (qp.x, qp.y, qp.z, qp.w) == (0.1, 0.2, 0.3, 0.9)
    qs = pin.Quaternion(0.9, 0.1, 0.2, 0.3)
    np.testing.assert_array_equal(qs.coeffs(), [0.1, 0.2, 0.3, 0.9])


@given(quats)
def test_agrees_with_pinocchio(q):
    Rp = pin.Quaternion(sp.to_xyzw(q)).toRotationMatrix()
    np.testing.assert_allclose(Rp, sp.quat_to_rot(q), atol=1e-14)
    back = pin.Quaternion(sp.quat_to_rot(q))  # from a rotation matrix
    assert _close_up_to_sign(sp.from_xyzw(np.asarray(back.coeffs()).copy()), q, atol=1e-12)


# --- rpy, homogeneous transforms --------------------------------------------------------------------


@given(vec3.map(lambda a: 0.5 * a))
def test_rpy_matches_scipy_extrinsic_xyz(rpy):
    np.testing.assert_allclose(sp.rpy_to_rot(rpy), Rotation.from_euler("xyz", rpy).as_matrix(), atol=1e-14)


@given(quats, vec3, vec3)
def test_make_T_inv_T(q, p, x):
    R = sp.quat_to_rot(q)
    T = sp.make_T(R, p)
    np.testing.assert_array_equal(T[3], [0, 0, 0, 1])
    np.testing.assert_allclose(T @ np.r_[x, 1.0], np.r_[R @ x + p, 1.0], atol=1e-12)
    Ti = sp.inv_T(T)
    np.testing.assert_allclose(Ti @ T, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(T @ Ti, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(Ti, np.linalg.inv(T), atol=1e-10)


# --- every public function rejects bad input with ValueError ------------------------------------------


Q1 = np.array([1.0, 0.0, 0.0, 0.0])
V3 = np.zeros(3)
NANV3 = np.array([0.0, np.nan, 0.0])
NANQ = np.array([1.0, 0.0, np.nan, 0.0])
INFQ = np.array([1.0, 0.0, np.inf, 0.0])

BAD_CALLS = {
    "as_vector nan": lambda: sp.as_vector(NANV3, 3),
    "as_vector shape": lambda: sp.as_vector(np.zeros(4), 3),
    "as_vector 2-D": lambda: sp.as_vector(np.zeros((3, 1)), 3),
    "skew nan": lambda: sp.skew(NANV3),
    "skew shape": lambda: sp.skew(np.zeros(2)),
    "quat_mul nan": lambda: sp.quat_mul(Q1, NANQ),
    "quat_mul shape": lambda: sp.quat_mul(np.zeros(3), Q1),
    "quat_conj inf": lambda: sp.quat_conj(INFQ),
    "quat_conj shape": lambda: sp.quat_conj(np.zeros((2, 2))),
    "quat_normalize zero": lambda: sp.quat_normalize(np.zeros(4)),
    "quat_normalize nan": lambda: sp.quat_normalize(NANQ),
    "quat_to_rot nan": lambda: sp.quat_to_rot(NANQ),
    "quat_to_rot shape": lambda: sp.quat_to_rot(np.zeros(5)),
    "rot_to_quat nan": lambda: sp.rot_to_quat(np.full((3, 3), np.nan)),
    "rot_to_quat shape": lambda: sp.rot_to_quat(np.eye(4)),
    "rot_to_quat reflection": lambda: sp.rot_to_quat(np.diag([1.0, 1.0, -1.0])),
    "rot_to_quat not orthonormal": lambda: sp.rot_to_quat(2 * np.eye(3)),
    "quat_exp nan": lambda: sp.quat_exp(NANV3),
    "quat_exp shape": lambda: sp.quat_exp(np.zeros(4)),
    "quat_log nan": lambda: sp.quat_log(NANQ),
    "quat_log zero": lambda: sp.quat_log(np.zeros(4)),
    "quat_slerp nan q": lambda: sp.quat_slerp(NANQ, Q1, 0.5),
    "quat_slerp nan t": lambda: sp.quat_slerp(Q1, Q1, float("nan")),
    "quat_slerp array t": lambda: sp.quat_slerp(Q1, Q1, np.array([0.1, 0.2])),
    "quat_slerp None t": lambda: sp.quat_slerp(Q1, Q1, None),
    "quat_hemisphere nan": lambda: sp.quat_hemisphere(Q1, NANQ),
    "quat_hemisphere shape": lambda: sp.quat_hemisphere(np.zeros(3), Q1),
    "quat_angle nan": lambda: sp.quat_angle(NANQ),
    "rot_exp nan": lambda: sp.rot_exp(NANV3),
    "rot_log nan": lambda: sp.rot_log(np.full((3, 3), np.nan)),
    "rot_log shape": lambda: sp.rot_log(np.eye(2)),
    "E_matrix nan eta": lambda: sp.E_matrix(float("nan"), V3),
    "E_matrix nan eps": lambda: sp.E_matrix(1.0, NANV3),
    "E_matrix array eta": lambda: sp.E_matrix(np.array([1.0, 2.0]), V3),
    "E_matrix None eta": lambda: sp.E_matrix(None, V3),
    "E_omega nan": lambda: sp.E_omega(NANQ),
    "E_omega shape": lambda: sp.E_omega(V3),
    "Lambda nan": lambda: sp.Lambda(NANV3),
    "Lambda shape": lambda: sp.Lambda(np.zeros(6)),
    "Gamma nan": lambda: sp.Gamma(NANV3),
    "Gamma shape": lambda: sp.Gamma(np.zeros(2)),
    "L_matrix nan": lambda: sp.L_matrix(NANQ),
    "L_matrix shape": lambda: sp.L_matrix(np.zeros(7)),
    "to_xyzw nan": lambda: sp.to_xyzw(NANQ),
    "to_xyzw shape": lambda: sp.to_xyzw(V3),
    "from_xyzw nan": lambda: sp.from_xyzw(NANQ),
    "from_xyzw zero": lambda: sp.from_xyzw(np.zeros(4)),
    "rpy_to_rot nan": lambda: sp.rpy_to_rot(NANV3),
    "rpy_to_rot shape": lambda: sp.rpy_to_rot(np.zeros(4)),
    "make_T nan R": lambda: sp.make_T(np.full((3, 3), np.nan), V3),
    "make_T nan p": lambda: sp.make_T(np.eye(3), NANV3),
    "make_T shape": lambda: sp.make_T(np.eye(4), V3),
    "inv_T nan": lambda: sp.inv_T(np.full((4, 4), np.nan)),
    "inv_T shape": lambda: sp.inv_T(np.eye(3)),
}


def test_every_public_function_is_covered():
    covered = {k.split()[0] for k in BAD_CALLS}
    assert set(sp.__all__) - covered == set()


def test_the_hot_path_kernels_are_the_checked_functions_without_the_checks():
    rng = np.random.default_rng(3)
    for _ in range(200):
        q0, q1 = (sp.quat_normalize(rng.normal(size=4)) for _ in range(2))
        t = float(rng.uniform())
        np.testing.assert_allclose(sp.quat_slerp_floats(q0.tolist(), q1.tolist(), t), sp.quat_slerp(q0, q1, t),
                                   atol=1e-15)
        R = sp.quat_to_rot(q0)
        np.testing.assert_allclose(sp.rot_to_quat_floats(R.tolist()), sp.rot_to_quat(R), atol=1e-15)
    # nearly equal quaternions (the planner's converged filter): no loss of accuracy, no division by ~0
    q = sp.quat_exp([0.1, -0.2, 0.3])
    q_near = sp.quat_mul(sp.quat_exp([1e-9, 0.0, 0.0]), q)
    mid = sp.quat_slerp_floats(q.tolist(), q_near.tolist(), 0.5)
    np.testing.assert_allclose(mid, sp.quat_mul(sp.quat_exp([0.5e-9, 0.0, 0.0]), q), atol=1e-15)


@pytest.mark.parametrize("name", sorted(BAD_CALLS))
def test_bad_input_raises_value_error(name):
    with pytest.raises(ValueError):
        BAD_CALLS[name]()


def test_quat_mul_takes_pure_quaternions():
    # Q̇ = ½ (0, ω) ⊗ Q (MATH §1.3) needs the product of a pure quaternion, which is not unit
    w = np.array([0.3, -0.2, 0.5])
    q = sp.quat_exp([0.1, 0.2, -0.3])
    qdot = 0.5 * sp.quat_mul(np.r_[0.0, w], q)
    assert np.allclose(qdot, 0.5 * sp.E_omega(q).T @ w, atol=1e-15)
