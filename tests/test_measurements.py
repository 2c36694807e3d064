"""Every analytic Jacobian of pbvic.estimation.measurements against central finite differences."""

import numpy as np
import pytest

from pbvic.estimation.measurements import (
    contact_constraint,
    force_normal,
    image_points,
    paper_dhq,
    paper_dhq_value,
    seven_param,
)
from pbvic.estimation.surfaces import Ellipsoid, Plane, Sphere
from pbvic.objects import PAPER_LANDMARKS_O
from pbvic.spatial import L_matrix, quat_exp, quat_mul, quat_to_rot
from pbvic.vision.camera import CameraModel

H = 1e-6
TOL = 1e-6
SURFACES = {
    "plane": Plane(),
    "sphere_centred": Sphere([0, 0, 0], 0.1),
    "sphere_dome": Sphere([0, 0, -0.05], 0.1),
    "sphere_off": Sphere([0.03, -0.02, -0.06], 0.09),
    "ellipsoid": Ellipsoid([0.01, 0.02, -0.04], [0.12, 0.09, 0.07]),
}
SEEDS = range(6)


def _camera():
    # 1.2 m from the object region, looking down at it
    eye = np.array([0.9, -0.9, 0.8])
    target = np.array([0.86, 0.0, 0.05])
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, y, z])
    T[:3, 3] = eye
    return CameraModel(580.0, 580.0, 319.5, 239.5, 640, 480, T, (-0.1, 0.03, 0.001, -0.001, 0.0))


def _pose(rng):
    o = np.array([0.86, 0.0, 0.05]) + rng.normal(0, 0.03, 3)
    q = quat_exp(rng.normal(0, 0.3, 3))
    return o, q


def _screw_fd(f, o, q):
    """Central differences of f(o, q) along δx = [δo; δθ] with R ← Exp(δθ) R."""
    cols = []
    for k in range(6):
        e = np.zeros(3)
        if k < 3:
            e[k] = H
            fp, fm = f(o + e, q), f(o - e, q)
        else:
            e[k - 3] = H
            fp, fm = f(o, quat_mul(quat_exp(e), q)), f(o, quat_mul(quat_exp(-e), q))
        cols.append((np.asarray(fp) - np.asarray(fm)) / (2 * H))
    return np.stack(cols, axis=-1)


def _seven_fd(f, o, q):
    x = np.r_[o, q]
    cols = []
    for k in range(7):
        e = np.zeros(7)
        e[k] = H
        xp, xm = x + e, x - e
        cols.append((np.asarray(f(xp[:3], xp[3:])) - np.asarray(f(xm[:3], xm[3:]))) / (2 * H))
    return np.stack(cols, axis=-1)


def _rel(a, b):
    return np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-12)


def _contact_point(surf, o, q, rng, off=0.0):
    """A tip point on the surface (plus ``off`` along the normal), in the base frame."""
    p = surf.project(rng.uniform(-0.05, 0.05, 3) + np.array([0, 0, 0.05]))
    p = p + off * surf.normal(p)
    return o + quat_to_rot(q) @ p


@pytest.mark.parametrize("distort", [True, False])
@pytest.mark.parametrize("seed", SEEDS)
def test_image_points_jacobian(seed, distort):
    rng = np.random.default_rng(seed)
    cam = _camera()
    o, q = _pose(rng)
    uv, J, z = image_points(o, q, PAPER_LANDMARKS_O, cam, distort)
    assert np.all(z > 0) and np.all(cam.in_image(uv))
    assert np.allclose(uv, cam.project(o + PAPER_LANDMARKS_O @ quat_to_rot(q).T, distort=distort))
    fd = _screw_fd(lambda oo, qq: image_points(oo, qq, PAPER_LANDMARKS_O, cam, distort)[0], o, q)
    assert _rel(J, fd) <= TOL
    # 7-parameter form J = J^ν L(x_o): FD in (o, Q) with the model evaluated at Q/|Q|
    fd7 = _seven_fd(lambda oo, qq: image_points(oo, qq, PAPER_LANDMARKS_O, cam, distort)[0], o, q)
    assert _rel(seven_param(J, q), fd7) <= TOL
    # paper form: J_pix R_cᵀ [I, −2 S(R ^o p_j) E_ω(Q)]
    assert np.allclose(seven_param(J, q), J @ L_matrix(q))


@pytest.mark.parametrize("name", list(SURFACES))
@pytest.mark.parametrize("seed", SEEDS)
def test_force_normal_jacobian(seed, name):
    surf = SURFACES[name]
    rng = np.random.default_rng(100 + seed)
    o, q = _pose(rng)
    p_q = _contact_point(surf, o, q, rng, off=rng.uniform(-0.01, 0.01))
    n, J = force_normal(o, q, p_q, surf)
    assert np.linalg.norm(n) == pytest.approx(1.0)
    fd = _screw_fd(lambda oo, qq: force_normal(oo, qq, p_q, surf)[0], o, q)
    assert _rel(J, fd) <= TOL
    assert np.abs(n @ J).max() < 1e-10  # the radial row carries no information (MATH §3.3)
    fd7 = _seven_fd(lambda oo, qq: force_normal(oo, qq, p_q, surf)[0], o, q)
    assert _rel(seven_param(J, q), fd7) <= TOL
    if name == "plane":
        assert np.allclose(n, quat_to_rot(q)[:, 2]) and np.allclose(J[:, :3], 0)
    if name == "sphere_centred":
        assert np.allclose(J[:, 3:], 0, atol=1e-12)


@pytest.mark.parametrize("name", list(SURFACES))
@pytest.mark.parametrize("seed", SEEDS)
def test_constraint_jacobian(seed, name):
    surf = SURFACES[name]
    rng = np.random.default_rng(200 + seed)
    o, q = _pose(rng)
    p_q = _contact_point(surf, o, q, rng)  # valid on the surface for any φ
    g, J = contact_constraint(o, q, p_q, surf)
    assert abs(g) < 1e-9
    fd = _screw_fd(lambda oo, qq: contact_constraint(oo, qq, p_q, surf)[0], o, q)
    assert _rel(J, fd) <= TOL
    fd7 = _seven_fd(lambda oo, qq: contact_constraint(oo, qq, p_q, surf)[0], o, q)
    assert _rel(seven_param(J, q), fd7) <= TOL
    if not isinstance(surf, Ellipsoid):
        # plane and sphere: exact signed distance, the Jacobian holds off the surface too
        p_off = _contact_point(surf, o, q, rng, off=0.004)
        g2, J2 = contact_constraint(o, q, p_off, surf)
        assert g2 == pytest.approx(0.004, abs=1e-12)
        fd2 = _screw_fd(lambda oo, qq: contact_constraint(oo, qq, p_off, surf)[0], o, q)
        assert _rel(J2, fd2) <= TOL


@pytest.mark.parametrize("seed", SEEDS)
def test_paper_dhq_is_jacobian_of_plane_offset(seed):
    """MATH §4.1: for the plane, eq. 26 is exactly the Jacobian of n(Q)ᵀo (independent of p_q)."""
    rng = np.random.default_rng(300 + seed)
    surf = Plane()
    o, q = _pose(rng)
    p_q = _contact_point(surf, o, q, rng, off=rng.uniform(-0.02, 0.02))
    r_s = 0.006
    g, J = paper_dhq(o, q, p_q, surf, r_s)
    n = quat_to_rot(q)[:, 2]
    assert g == pytest.approx(n @ o + r_s)
    fd = _screw_fd(lambda oo, qq: quat_to_rot(qq)[:, 2] @ oo, o, q)
    assert _rel(J, fd) <= TOL
    assert np.allclose(J, np.r_[n, np.cross(n, o)])
    # the prediction itself has this Jacobian, and it is not the Jacobian of g_h(x_o, p_q)ᵀ p_q
    assert _rel(J, _screw_fd(lambda oo, qq: paper_dhq(oo, qq, p_q, surf, r_s)[0], o, q)) <= TOL
    wrong = _screw_fd(lambda oo, qq: force_normal(oo, qq, p_q, surf)[0] @ p_q, o, q)
    assert _rel(J, wrong) > 0.1
    fd7 = _seven_fd(lambda oo, qq: quat_to_rot(qq / np.linalg.norm(qq))[:, 2] @ oo, o, q)
    assert _rel(seven_param(J, q), fd7) <= TOL
    # measured value
    assert paper_dhq_value(n, p_q) == pytest.approx(n @ p_q)


@pytest.mark.parametrize("seed", SEEDS)
def test_paper_dhq_sphere_cases(seed):
    rng = np.random.default_rng(400 + seed)
    o, q = _pose(rng)
    # centred sphere: eq. 26 is the Jacobian of n_hᵀ o_o (MATH §4.1)
    s0 = SURFACES["sphere_centred"]
    p_q = _contact_point(s0, o, q, rng)
    g, J = paper_dhq(o, q, p_q, s0)
    fd = _screw_fd(lambda oo, qq: force_normal(oo, qq, p_q, s0)[0] @ oo, o, q)
    assert _rel(J, fd) <= TOL
    # off-centre sphere: eq. 26 − ∂(n_hᵀo) = −rᵀ N Λ(r), not zero (erratum 4)
    s1 = SURFACES["sphere_off"]
    p_q = _contact_point(s1, o, q, rng)
    g, J = paper_dhq(o, q, p_q, s1)
    fd = _screw_fd(lambda oo, qq: force_normal(oo, qq, p_q, s1)[0] @ oo, o, q)
    R = quat_to_rot(q)
    r = p_q - o
    N = R @ s1.curvature(R.T @ r) @ R.T
    Lam = np.hstack([np.eye(3), -np.array([[0, -r[2], r[1]], [r[2], 0, -r[0]], [-r[1], r[0], 0]])])
    resid = -(r @ N @ Lam)
    assert np.linalg.norm(resid) > 1e-3
    assert _rel(J - fd, resid) <= 1e-5


def test_validation():
    cam = _camera()
    o, q = np.array([0.86, 0, 0.05]), np.array([1.0, 0, 0, 0])
    with pytest.raises(ValueError):
        image_points(o, [0, 0, 0, 0], PAPER_LANDMARKS_O, cam)
    with pytest.raises(ValueError):
        image_points([np.nan, 0, 0], q, PAPER_LANDMARKS_O, cam)
    with pytest.raises(ValueError):
        image_points(o, q, PAPER_LANDMARKS_O[:, :2], cam)
    with pytest.raises(ValueError):
        force_normal(o, q, [1.0, 2.0], Plane())
    with pytest.raises(ValueError):
        contact_constraint(o, q, o, Sphere([0, 0, 0], 0.1))  # tip at the centre: normal undefined
    with pytest.raises(ValueError):
        seven_param(np.zeros((2, 5)), q)
    with pytest.raises(ValueError):
        image_points(o, q, PAPER_LANDMARKS_O, "cam")
