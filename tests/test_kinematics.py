import numpy as np
import pytest

from pbvic.kinematics import Kinematics, default_model_path, rotation_distance
from pbvic.spatial import rot_log


@pytest.fixture(scope="module")
def kin():
    return Kinematics()


def _random_q(kin, rng):
    lo, hi = kin.q_min, kin.q_max
    return lo + (hi - lo) * (0.1 + 0.8 * rng.random(kin.nq))


def _fd_jacobian(kin, q, frame, reference, h=1e-6):
    """Central differences of FK: [dp; dθ] with dθ the rotation vector of the increment, expressed in
    base axes (local_world_aligned) or in the frame's axes (local)."""
    p0, R0 = kin.frame_pose(q, frame)
    J = np.zeros((6, kin.nv))
    for i in range(kin.nv):
        dq = np.zeros(kin.nq)
        dq[i] = h
        pp, Rp = kin.frame_pose(q + dq, frame)
        pm, Rm = kin.frame_pose(q - dq, frame)
        v = (pp - pm) / (2 * h)
        if reference == "local_world_aligned":
            w = (rot_log(Rp @ R0.T) - rot_log(Rm @ R0.T)) / (2 * h)
        else:
            v = R0.T @ v
            w = (rot_log(R0.T @ Rp) - rot_log(R0.T @ Rm)) / (2 * h)
        J[:3, i] = v
        J[3:, i] = w
    return J


@pytest.mark.parametrize("reference", ["local_world_aligned", "local"])
@pytest.mark.parametrize("frame", ["tip", "ft_site", "flange"])
def test_jacobian_matches_finite_differences(kin, reference, frame):
    rng = np.random.default_rng(1)
    for _ in range(5):
        q = _random_q(kin, rng)
        J = kin.jacobian(q, frame, reference)
        Jfd = _fd_jacobian(kin, q, frame, reference)
        assert J.shape == (6, 6)
        np.testing.assert_allclose(J, Jfd, atol=1e-7)


def test_local_and_world_aligned_are_related_by_rotation(kin):
    q = _random_q(kin, np.random.default_rng(2))
    _, R = kin.tip_pose(q)
    Jl = kin.jacobian(q, "tip", "local")
    Jw = kin.jacobian(q, "tip", "local_world_aligned")
    np.testing.assert_allclose(Jw[:3], R @ Jl[:3], atol=1e-12)
    np.testing.assert_allclose(Jw[3:], R @ Jl[3:], atol=1e-12)


def test_update_accessors_match_one_off_queries(kin):
    rng = np.random.default_rng(3)
    for _ in range(3):
        q = _random_q(kin, rng)
        p, R = kin.tip_pose(q)
        ps, Rs = kin.frame_pose(q, "ft_site")
        J = kin.jacobian(q)
        kin.update(q)
        np.testing.assert_allclose(kin.p_tip, p, atol=1e-14)
        np.testing.assert_allclose(kin.R_tip, R, atol=1e-14)
        np.testing.assert_allclose(kin.p_sensor, ps, atol=1e-14)
        np.testing.assert_allclose(kin.R_sensor, Rs, atol=1e-14)
        np.testing.assert_allclose(kin.J_tip, J, atol=1e-14)


def test_model_geometry(kin):
    # zero configuration per the model comment: tip 0.15 m along ft_site z, same orientation.
    q = np.zeros(6)
    p, R = kin.tip_pose(q)
    ps, Rs = kin.frame_pose(q, "ft_site")
    np.testing.assert_allclose(p, ps + 0.15 * Rs[:, 2], atol=1e-12)
    assert rotation_distance(R, Rs) < 1e-12
    # forearm along +x at q = 0: x = 0.15 + 0.30 + 0.34 + 0.06 + 0.04 + 0.15 (tool along +x)
    np.testing.assert_allclose(p, [1.04, 0.0, 1.18], atol=1e-12)
    assert kin.nq == 6
    assert np.all(kin.q_min < kin.q_max)
    np.testing.assert_allclose(kin.q_min[1], -1.5708)


def test_unknown_frame_is_a_clear_value_error(kin):
    with pytest.raises(ValueError, match="unknown frame 'nope'"):
        kin.frame_pose(np.zeros(6), "nope")
    with pytest.raises(ValueError, match="unknown frame"):
        kin.jacobian(np.zeros(6), "nope")
    with pytest.raises(ValueError, match="unknown frame"):
        Kinematics(tip_frame="missing")


@pytest.mark.parametrize("bad", [np.zeros(5), np.zeros((6, 1)), np.array([0, 0, np.nan, 0, 0, 0.0]),
                                 np.array([0, 0, 0, np.inf, 0, 0.0])])
def test_bad_q_rejected(kin, bad):
    with pytest.raises(ValueError, match="q"):
        kin.tip_pose(bad)
    with pytest.raises(ValueError, match="q"):
        kin.jacobian(bad)


def test_bad_reference_and_path():
    kin = Kinematics(default_model_path())
    with pytest.raises(ValueError, match="reference"):
        kin.jacobian(np.zeros(6), "tip", "body")
    with pytest.raises(ValueError, match="not found"):
        Kinematics("/nonexistent/arm.xml")


def test_update_validates(kin):
    with pytest.raises(ValueError, match="q"):
        kin.update(np.full(6, np.nan))
    with pytest.raises(ValueError, match="q"):
        kin.update(np.zeros(7))
