import math

import numpy as np
import pytest

from pbvic.control.wrench import ContactDetector, WrenchParams, WrenchPipeline
from pbvic.kinematics import Kinematics
from pbvic.spatial import rot_exp, rpy_to_rot

G = np.array([0.0, 0.0, -9.81])


def _tool_reading(R_bs, mass, com, f_contact_s=np.zeros(3), m_contact_s=np.zeros(3)):
    """What an ideal sensor reads (environment + gravity on the tool, sensor frame)."""
    fg = mass * R_bs.T @ G
    return fg + f_contact_s, np.cross(com, fg) + m_contact_s


def test_gravity_compensation_zero_in_many_orientations():
    mass, com = 0.83, np.array([0.01, -0.02, 0.09])
    wp = WrenchPipeline(WrenchParams(tool_mass=mass, tool_com_s=com, cutoff_hz=0.0, deadband_force=0.0,
                                     deadband_moment=0.0))
    rng = np.random.default_rng(0)
    for _ in range(20):
        R = rot_exp(rng.standard_normal(3) * 2)
        f, t = _tool_reading(R, mass, com)
        assert np.linalg.norm(f) == pytest.approx(mass * 9.81)
        assert wp.step(f, t, R, rng.standard_normal(3), rng.standard_normal(3))
        np.testing.assert_allclose(wp.h_e, 0.0, atol=1e-12)
        np.testing.assert_allclose(wp.m_e, 0.0, atol=1e-12)
    # a wrong model leaves a residual that depends on the orientation (the test can fail)
    wrong = WrenchPipeline(WrenchParams(tool_mass=mass, tool_com_s=(0, 0, 0.07), cutoff_hz=0.0))
    R = rpy_to_rot([0.5, 0.3, 0.0])
    f, t = _tool_reading(R, mass, com)
    wrong.step(f, t, R, np.zeros(3), np.zeros(3))
    assert np.linalg.norm(wrong.m_e) > 0.01


def test_gravity_compensation_on_the_arm_model_default_tool():
    kin = Kinematics()
    wp = WrenchPipeline(WrenchParams(cutoff_hz=0.0))
    rng = np.random.default_rng(1)
    for _ in range(5):
        q = kin.q_min + (kin.q_max - kin.q_min) * rng.random(6)
        kin.update(q)
        f, t = _tool_reading(kin.R_sensor, 0.6, np.array([0, 0, 0.07]))
        wp.step(f, t, kin.R_sensor, kin.p_sensor, kin.p_tip)
        assert wp.h_e == [0.0, 0.0, 0.0] or np.linalg.norm(wp.h_e) < 1e-12
        assert np.linalg.norm(wp.m_e) < 1e-12


def test_press_on_a_table_gives_h_e_pointing_up():
    # stick pointing down: sensor z along −z_base
    R = np.diag([1.0, -1.0, -1.0])
    wp = WrenchPipeline(WrenchParams(cutoff_hz=0.0))
    f_contact_s = R.T @ np.array([0.0, 0.0, 50.0])  # the table pushes the tool up
    f, t = _tool_reading(R, 0.6, np.array([0, 0, 0.07]), f_contact_s, np.cross([0, 0, 0.15], f_contact_s))
    p_s = np.array([0.8, 0.0, 0.4])
    p_tip = p_s + R @ [0, 0, 0.15]
    wp.step(f, t, R, p_s, p_tip)
    np.testing.assert_allclose(wp.h_e, [0.0, 0.0, 50.0], atol=1e-12)
    np.testing.assert_allclose(wp.m_e, 0.0, atol=1e-12)  # force through the tip: no moment about it


def test_moment_transport_hand_computed():
    # sensor rotated 90° about z_base: x_s = y_b, y_s = −x_b
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    p_s = np.array([1.0, 2.0, 3.0])
    p_tip = np.array([1.0, 2.0, 3.2])
    wp = WrenchPipeline(WrenchParams(tool_mass=0.0, cutoff_hz=0.0, deadband_force=0.0, deadband_moment=0.0))
    # sensor frame: f_s = (10, 0, 0) → base h_e = (0, 10, 0); m_s = (0, 0, 1) → base (0, 0, 1)
    wp.step([10.0, 0.0, 0.0], [0.0, 0.0, 1.0], R, p_s, p_tip)
    np.testing.assert_allclose(wp.h_e, [0.0, 10.0, 0.0], atol=1e-15)
    # (p_s − p_tip) × h_e = (0, 0, −0.2) × (0, 10, 0) = (2, 0, 0)
    np.testing.assert_allclose(wp.m_e, [2.0, 0.0, 1.0], atol=1e-15)


def test_lowpass_minus_3db_at_cutoff():
    fc, dt = 10.0, 1e-3
    wp = WrenchPipeline(WrenchParams(tool_mass=0.0, cutoff_hz=fc, dt=dt, deadband_force=0.0))
    alpha = 1 - math.exp(-2 * math.pi * fc * dt)
    assert wp._alpha == pytest.approx(alpha)
    I, z = np.eye(3), np.zeros(3)
    n = 3000
    out = []
    for k in range(n):
        x = math.sin(2 * math.pi * fc * k * dt)
        wp.step([x, 0, 0], z, I, z, z)
        out.append(wp.h_e[0])
    amp = np.max(np.abs(out[-1000:]))
    w = 2 * math.pi * fc * dt
    H = abs(alpha / (1 - (1 - alpha) * np.exp(-1j * w)))
    assert amp == pytest.approx(H, rel=2e-3)
    assert amp == pytest.approx(1 / math.sqrt(2), rel=0.015)  # −3 dB at the cutoff
    # DC passes unchanged, high frequencies are attenuated
    wp2 = WrenchPipeline(WrenchParams(tool_mass=0.0, cutoff_hz=fc, dt=dt))
    out2 = []
    for k in range(400):
        wp2.step([(-1) ** k, 0, 0], z, I, z, z)
        out2.append(wp2.h_e[0])
    assert max(abs(v) for v in out2[-100:]) < 0.1


def test_nonfinite_rejected_counted_state_kept():
    I, z = np.eye(3), np.zeros(3)
    a = WrenchPipeline(WrenchParams(tool_mass=0.0))
    b = WrenchPipeline(WrenchParams(tool_mass=0.0))
    samples = [[1.0 * k, 2.0, -3.0] for k in range(10)]
    for k, s in enumerate(samples):
        a.step(s, [0.1, 0.2, 0.3], I, z, z)
        b.step(s, [0.1, 0.2, 0.3], I, z, z)
        if k == 4:
            h_before, m_before = list(b.h_e), list(b.m_e)
            assert not b.step([np.nan, 0, 0], z, I, z, z)
            assert not b.step(z, [0, np.inf, 0], I, z, z)
            R_bad = I.copy()
            R_bad[1, 1] = np.nan
            assert not b.step(z, z, R_bad, z, z)
            assert b.h_e == h_before and b.m_e == m_before
    assert b.rejected_nonfinite == 3 and a.rejected_nonfinite == 0
    assert a.h_e == b.h_e and a.m_e == b.m_e
    with pytest.raises(ValueError, match="force_s"):
        b.step(np.zeros(4), z, I, z, z)


def test_tare_and_bias():
    R = rpy_to_rot([0.2, -0.4, 1.0])
    wp = WrenchPipeline(WrenchParams(cutoff_hz=0.0))
    with pytest.raises(ValueError, match="tare"):
        wp.tare()
    f, t = _tool_reading(R, 0.6, np.array([0, 0, 0.07]))
    bias_f, bias_t = np.array([1.5, -0.7, 3.0]), np.array([0.05, 0.02, -0.1])
    wp.step(f + bias_f, t + bias_t, R, np.zeros(3), np.zeros(3))
    assert np.linalg.norm(wp.h_e) > 1.0
    wp.tare()
    np.testing.assert_allclose(wp.bias_force, bias_f, atol=1e-12)
    np.testing.assert_allclose(wp.bias_torque, bias_t, atol=1e-12)
    # in another orientation the bias stays removed, the weight is compensated
    R2 = rpy_to_rot([1.0, 0.5, -0.3])
    f2, t2 = _tool_reading(R2, 0.6, np.array([0, 0, 0.07]), np.array([0, 0, 20.0]))
    wp.step(f2 + bias_f, t2 + bias_t, R2, np.zeros(3), np.zeros(3))
    np.testing.assert_allclose(wp.h_e, R2 @ [0, 0, 20.0], atol=1e-9)
    wp.set_bias([0, 0, 0], [0, 0, 0])
    assert wp.bias_force == [0.0, 0.0, 0.0]


def test_deadband():
    I, z = np.eye(3), np.zeros(3)
    wp = WrenchPipeline(WrenchParams(tool_mass=0.0, cutoff_hz=0.0, deadband_force=0.5, deadband_moment=0.05))
    wp.step([0.3, 0.3, 0.0], [0.0, 0.04, 0.0], I, z, z)
    assert wp.h_e == [0.0, 0.0, 0.0] and wp.m_e == [0.0, 0.0, 0.0]
    wp.step([0.3, 0.3, 0.3], [0.0, 0.06, 0.0], I, z, z)
    assert wp.h_e == pytest.approx([0.3, 0.3, 0.3]) and wp.m_e == pytest.approx([0.0, 0.06, 0.0])


def test_params_validated():
    for kw, name in [(dict(tool_mass=-1), "tool_mass"), (dict(dt=0), "dt"), (dict(cutoff_hz=float("nan")), "cutoff_hz"),
                     (dict(tool_com_s=(0, 0)), "tool_com_s"), (dict(sensor_sign=0.5), "sensor_sign"),
                     (dict(deadband_force=-0.1), "deadband_force")]:
        with pytest.raises(ValueError, match=name):
            WrenchParams(**kw)
    with pytest.raises(ValueError, match="f_off"):
        ContactDetector(f_on=5.0, f_off=10.0)


def test_sensor_sign_minus_one():
    I, z = np.eye(3), np.zeros(3)
    wp = WrenchPipeline(WrenchParams(tool_mass=0.0, cutoff_hz=0.0, sensor_sign=-1))
    wp.step([0, 0, -30.0], z, I, z, z)
    assert wp.h_e == pytest.approx([0, 0, 30.0])


def test_contact_hysteresis_timing():
    dt = 1e-3
    cd = ContactDetector(10.0, 5.0, 0.05)
    log = []

    def run(f, dur, t):
        for _ in range(int(round(dur / dt))):
            log.append((t, cd.update(t, [0.0, 0.0, f])))
            t += dt
        return t

    t = run(2.0, 0.1, 0.0)
    t = run(12.0, 0.03, t)  # short spike, < 50 ms: no contact
    t = run(8.0, 0.02, t)  # between f_off and f_on resets the timer when not in contact
    assert not any(c for _, c in log)
    t_start = t
    t = run(12.0, 0.2, t)
    t_enter = next(tt for tt, c in log if c)
    assert t_enter - t_start == pytest.approx(0.05, abs=1e-9)
    t = run(7.0, 0.3, t)  # dips into the band: stays in contact
    assert log[-1][1]
    t_leave_cmd = t
    t = run(4.0, 0.01, t)
    first_out = next(tt for tt, c in log if tt >= t_leave_cmd and not c)
    assert first_out == pytest.approx(t_leave_cmd)  # leaving is immediate below f_off
    assert cd.transitions == 2
    # the force norm counts, not one component
    cd2 = ContactDetector()
    for k in range(60):
        cd2.update(k * dt, [8.0, 8.0, 0.0])
    assert cd2.in_contact


def test_contact_detector_rejects_nonfinite():
    cd = ContactDetector()
    for k in range(60):
        cd.update(k * 1e-3, [0.0, 0.0, 20.0])
    assert cd.in_contact
    assert cd.update(0.061, [np.nan, 0.0, 0.0]) is True  # state kept
    assert cd.update(float("nan"), [0.0, 0.0, 0.0]) is True
    assert cd.rejected == 2 and cd.in_contact


def test_averaged_tare_removes_the_noise_a_single_reading_would_keep():
    import numpy as np

    from pbvic.control.wrench import WrenchParams, WrenchPipeline

    rng = np.random.default_rng(4)
    R, ps, pt = np.eye(3).tolist(), [0.0, 0.0, 1.0], [0.0, 0.0, 0.85]
    bias_f, bias_t = np.array([1.0, -2.0, 0.5]), np.array([0.03, 0.01, -0.02])
    weight = WrenchParams().tool_mass * np.array([0.0, 0.0, -9.81])
    com = np.array(WrenchParams().tool_com_s)

    def sample():
        return (bias_f + weight + rng.normal(0, 0.1, 3)).tolist(), (bias_t + np.cross(com, weight) + rng.normal(0, 0.005, 3)).tolist()

    single, averaged = WrenchPipeline(), WrenchPipeline()
    for wp in (single, averaged):
        wp._step(*sample(), R, ps, pt)
    single.tare()
    averaged.tare(samples=400)
    assert averaged.tare_pending
    for _ in range(400):
        averaged._step(*sample(), R, ps, pt)
    assert not averaged.tare_pending
    err_single = np.abs(np.array(single.bias_torque) - bias_t).max()
    err_avg = np.abs(np.array(averaged.bias_torque) - bias_t).max()
    assert err_avg < 1.5e-3 and np.abs(np.array(averaged.bias_force) - bias_f).max() < 0.03
    assert err_avg < err_single or err_single < 2e-3  # a single reading is as good only by luck
    with pytest.raises(ValueError, match="samples"):
        averaged.tare(samples=0)
