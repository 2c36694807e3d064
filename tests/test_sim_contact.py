"""Contact: static press stiffness (F/depth = k within 2 %), efc_diagA of the recipe, frictionless normal
force with the environment-on-robot sign, impact at the task speed without bounce."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from sim_backend import SimWorld, WorldConfig

K = 46000.0


def _press(w: SimWorld, commanded_depth: float, settle_steps: int = 700):
    q = w.home_configuration(-commanded_depth, q_seed=w.home_q)
    w.servo.set_target(q)
    w.step(settle_steps)
    f, tau = w.true_contact_wrench()
    return f, tau, w.contact_depth()


@pytest.mark.parametrize("rpy", [(0.0, 0.0, 0.0), (0.20, -0.15, 0.30)], ids=["flat", "tilted"])
def test_static_press_gives_the_configured_stiffness(rpy):
    w = SimWorld(WorldConfig(rpy=rpy, home_height_m=0.002))
    _, _, R = w.object_pose()
    n = R[:, 2]
    for c in (0.001, 0.004):
        f, tau, depth = _press(w, c)
        assert depth > 0.5 * c  # really pressed (servo compliance in series takes the rest)
        # depth from the geometry equals MuJoCo's contact distance
        assert w.d.ncon == 1
        assert -w.d.contact[0].dist == pytest.approx(depth, rel=1e-9)
        assert np.linalg.norm(f) / depth == pytest.approx(K, rel=0.02)
        # environment on robot: along the outward normal (frictionless: no tangential part), through the centre
        np.testing.assert_allclose(f / np.linalg.norm(f), n, atol=1e-9)
        assert np.linalg.norm(tau) < 1e-9
        # settled
        assert np.abs(w.d.qvel).max() < 1e-5
        # the recipe's efc_diagA: the contact row's value equals the tool body's inverse weight
        row = w.d.contact[0].efc_address
        assert w.d.efc_diagA[row] == pytest.approx(w.contact_diagA, rel=1e-9)


def test_sphere_dome_press_gives_the_configured_stiffness():
    w = SimWorld(WorldConfig(object_kind="sphere", sphere_radius_m=0.1, rpy=(0.1, 0.0, 0.0), home_height_m=0.002))
    f, _, depth = _press(w, 0.003)
    assert depth > 0.0015
    assert np.linalg.norm(f) / depth == pytest.approx(K, rel=0.02)
    p, _, R = w.object_pose()
    c = p + R @ np.array([0, 0, -0.05])
    radial = w.tip_pose()[0] - c
    np.testing.assert_allclose(f / np.linalg.norm(f), radial / np.linalg.norm(radial), atol=1e-9)


def test_other_stiffness_values_are_honoured():
    w = SimWorld(WorldConfig(contact_stiffness=20000.0, home_height_m=0.002))
    f, _, depth = _press(w, 0.003)
    assert np.linalg.norm(f) / depth == pytest.approx(20000.0, rel=0.02)


def _ramp_into_contact(w: SimWorld, v: float = 0.01, hold_steps: int = 400):
    """Commanded tip moves down at ``v`` from 3 mm above to 3 mm below the surface, then holds."""
    heights = np.linspace(0.003, -0.003, 13)
    qs = [w.home_q]
    for h in heights[1:]:
        qs.append(w.home_configuration(h, q_seed=qs[-1]))
    qs = np.array(qs)
    n_move = int(round((heights[0] - heights[-1]) / v / w.m.opt.timestep))
    forces, depths, ncon = [], [], []
    for k in range(n_move + hold_steps):
        s = min(k / n_move, 1.0) * (len(heights) - 1)
        i = min(int(s), len(heights) - 2)
        a = s - i
        w.servo.set_target((1 - a) * qs[i] + a * qs[i + 1])
        w.step()
        forces.append(np.linalg.norm(w.true_contact_wrench()[0]))
        depths.append(w.contact_depth())
        ncon.append(w.d.ncon)
    return np.array(forces), np.array(depths), np.array(ncon), n_move


def test_impact_at_task_speed_does_not_bounce():
    w = SimWorld(WorldConfig(home_height_m=0.003))
    f, depth, ncon, n_move = _ramp_into_contact(w)
    first = int(np.argmax(ncon > 0))
    assert ncon[first] == 1 and first > 0
    # never leaves the surface again once it touched: no bounce
    assert np.all(ncon[first:] == 1), "lost contact after the first touch"
    assert np.all(depth[first:] > 0)
    # no penetration overshoot: the depth approaches its final value from below
    assert depth.max() < 1.02 * depth[-1]
    assert f[-1] == pytest.approx(K * depth[-1], rel=0.02)
    # while moving, the contact is a spring-damper: f = k·depth + B·d(depth)/dt
    rate = np.gradient(depth, w.m.opt.timestep)
    sl = slice(first + 150, n_move - 20)
    model = K * depth[sl] + w.contact_damping * rate[sl]
    np.testing.assert_allclose(f[sl], model, rtol=0.06)
    assert 4000 < w.contact_damping < 7000


def test_contact_damping_override():
    w = SimWorld(WorldConfig(home_height_m=0.003, contact_damping_nspm=500.0))
    assert w.contact_damping == pytest.approx(500.0)
    f, depth, ncon, n_move = _ramp_into_contact(w, hold_steps=600)
    first = int(np.argmax(ncon > 0))
    assert np.all(ncon[first:] == 1)
    rate = np.gradient(depth, w.m.opt.timestep)
    sl = slice(first + 150, n_move - 20)
    np.testing.assert_allclose(f[sl], K * depth[sl] + 500.0 * rate[sl], rtol=0.06)
    assert f[-1] == pytest.approx(K * depth[-1], rel=0.02)


def test_true_contact_force_equals_the_force_of_the_wrench():
    import numpy as np

    from sim_backend import SimWorld, WorldConfig

    w = SimWorld(WorldConfig())
    out = np.zeros(3)
    assert np.all(w.true_contact_force(out) == 0.0)  # free space
    q, _ = w.ik(w.object_T(0.0)[:3, 3] + np.array([0, 0, 0.008]), w.tip_pose()[1], w.home_q)
    w.reset(q)
    w.servo.reset(q)
    for _ in range(300):
        w.step()
    f, _ = w.true_contact_wrench()
    assert np.linalg.norm(f) > 10.0
    assert np.allclose(w.true_contact_force(out), f, atol=1e-9)


def _true_contact_force_numpy(w) -> np.ndarray:
    """The per-step ground truth as it was computed with numpy (the reference of the float version)."""
    out = np.zeros(3)
    f6 = np.zeros(6)
    for i in range(w.d.ncon):
        c = w.d.contact[i]
        if c.geom1 != w.tip_geom and c.geom2 != w.tip_geom:
            continue
        mujoco.mj_contactForce(w.m, w.d, i, f6)
        fw = f6[:3] @ c.frame.reshape(3, 3)
        if c.geom1 == w.tip_geom:
            out -= fw
        else:
            out += fw
    return out


def test_true_contact_force_is_bit_identical_to_the_numpy_reference():
    """true_contact_force_xyz sums frameᵀ f in Python floats: the same bits as numpy's f @ frame, at every
    step of a press into a tilted plate (contact frames with no zero entries)."""
    w = SimWorld(WorldConfig(rpy=(0.20, -0.15, 0.30), home_height_m=0.002))
    w.servo.set_target(w.home_configuration(-0.004, q_seed=w.home_q))
    out = np.zeros(3)
    n_contact = 0
    for _ in range(400):
        w.step()
        ref = _true_contact_force_numpy(w)
        assert w.true_contact_force_xyz() == tuple(ref.tolist())
        assert w.true_contact_force(out).tolist() == ref.tolist()
        n_contact += w.d.ncon > 0
    assert n_contact > 100
