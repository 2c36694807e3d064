"""Simulated devices: clock, arm, F/T sensor (sign, noise, bias, clipping, dropout), camera (26 Hz timing,
feature noise, occlusion, dropout), servo bandwidth and series compliance."""

from __future__ import annotations



import numpy as np
import pytest
from scipy import signal

from pbvic.interfaces import LifecycleState
from pbvic.types import JointCommand, Status
from sim_backend import CameraConfig, FTConfig, SimCamera, SimForceTorque, SimWorld, WorldConfig, make_devices
from sim_backend.servo import ServoConfig

G = 9.81


def _active(*devs):
    for d in devs:
        d.configure()
        d.activate()
    return devs


# ------------------------------------------------------------------------------------------ arm + clock
def test_clock_and_arm_lifecycle_read_write_and_rejections():
    w = SimWorld()
    clock, arm, ft, cam = make_devices(w)
    assert arm.clocked and arm.period_s == 0.001
    assert arm.read().status is Status.LOST
    assert arm.write(JointCommand(0, w.home_q)) is False
    assert arm.counters.extra["rejected_inactive"] == 1
    _active(arm)
    s0 = arm.read()
    assert s0.ok and s0.t_ns == 0 and s0.seq == 0 and clock.now_ns() == 0
    assert arm.read() is s0  # one state per step
    np.testing.assert_allclose(s0.q, w.home_q)
    assert not s0.q.flags.writeable
    w.step(7)
    s1 = arm.read()
    assert s1.t_ns == 7_000_000 == clock.now_ns() and s1.seq == 7 and s1.ok
    bad = [
        JointCommand(0, np.full(6, np.nan)),
        JointCommand(0, np.zeros(5)),
        JointCommand(0, w.home_q + np.array([10.0, 0, 0, 0, 0, 0])),  # outside the joint limits
        JointCommand(0, w.home_q, dq=np.array([0.0, np.inf, 0, 0, 0, 0])),
        JointCommand(0, w.home_q, dq=np.zeros(3)),
        "not a command",
    ]
    target_before = w.servo.target.copy()
    for c in bad:
        assert arm.write(c) is False  # never raises
    assert arm.counters.dropped_malformed == len(bad)
    np.testing.assert_array_equal(w.servo.target, target_before)
    q_new = w.home_q + np.array([0.01, 0, 0, 0, 0, 0])
    assert arm.write(JointCommand(clock.now_ns(), q_new)) is True
    np.testing.assert_allclose(w.servo.target, q_new)
    w.step(400)
    assert arm.read().q[0] == pytest.approx(q_new[0], abs=1e-6)
    arm.close()
    assert arm.state is LifecycleState.FINALIZED


# ------------------------------------------------------------------------------------------ servo
def test_servo_step_response_has_the_configured_bandwidth():
    cfg = ServoConfig()
    w = SimWorld(WorldConfig(servo=cfg))
    sv = w.servo
    j = 0  # j1: vertical axis, inertia independent of j1 itself, no gravity
    M, b, kv, kp = sv.inertia_home[j], sv.joint_damping[j], sv.kv[j], sv.kp
    assert kv == pytest.approx(cfg.velocity_bandwidth * M)
    step = 0.005
    target = w.home_q.copy()
    target[j] += step
    sv.set_target(target)
    n = 150
    y = np.zeros(n)
    for k in range(n):
        w.step()
        y[k] = w.q()[j] - w.home_q[j]
    t = np.arange(1, n + 1) * w.m.opt.timestep
    # linear model of the loop, delayed by the configured command delay
    sys = signal.lti([kv * kp], [M, kv + b, kv * kp])
    delay = cfg.command_delay_steps * w.m.opt.timestep
    _, y_model = signal.step(sys, T=np.clip(t - delay, 0.0, None))
    y_model = np.where(t > delay, y_model, 0.0) * step

    def rise(yv):
        return t[np.argmax(yv >= 0.9 * step)] - t[np.argmax(yv >= 0.1 * step)]

    tr_sim, tr_model = rise(y), rise(y_model)
    assert tr_sim == pytest.approx(tr_model, rel=0.1)
    np.testing.assert_allclose(y, y_model, atol=0.03 * step)
    assert 0.015 < tr_sim < 0.05  # an industrial loop, not an ideal one
    assert y.max() < 1.02 * step  # well damped
    # the documented bandwidth of the default servo: 10–20 Hz
    for i in range(6):
        assert 10.0 < sv.bandwidth_hz(i) < 20.0


def test_servo_command_delay_is_one_cycle():
    w = SimWorld()
    target = w.home_q.copy()
    target[0] += 0.01
    w.servo.set_target(target)
    w.step()
    assert w.d.ctrl[w.actuator_ids[0]] == pytest.approx(w.home_q[0])  # first cycle: old set-point
    w.step()
    assert w.d.ctrl[w.actuator_ids[0]] == pytest.approx(target[0])
    w0 = SimWorld(WorldConfig(servo=ServoConfig(command_delay_steps=0)))
    w0.servo.set_target(target)
    w0.step()
    assert w0.d.ctrl[w0.actuator_ids[0]] == pytest.approx(target[0])


def test_servo_compliance_in_series_with_the_contact():
    """Commanded penetration c, real penetration δ: δ = c / (1 + k·nᵀ J K_q⁻¹ Jᵀ n) (servo stiffness
    K_q = diag(Kv_i·Kp) in series with the contact stiffness k)."""
    w = SimWorld(WorldConfig(home_height_m=0.002))
    k = w.contact_stiffness
    ratios = {}
    for c in (0.001, 0.004):
        q_cmd = w.home_configuration(-c, q_seed=w.home_q)
        w.servo.set_target(q_cmd)
        w.step(700)
        delta = w.contact_depth()
        J = w.tip_jacobian()[:3]
        Cx = J @ np.diag(1.0 / w.servo.joint_stiffness()) @ J.T
        n = np.array([0.0, 0.0, 1.0])
        predicted = c / (1.0 + k * n @ Cx @ n)
        assert delta == pytest.approx(predicted, rel=0.02)
        ratios[c] = delta / c
        # the servo holds the deflection with its proportional stiffness: q_cmd − q = K_q⁻¹ Jᵀ f
        f, _ = w.true_contact_wrench()
        dq_pred = -(w.tip_jacobian()[:3].T @ f) / w.servo.joint_stiffness()
        np.testing.assert_allclose(q_cmd - w.q(), dq_pred, rtol=0.02, atol=2e-6)
    assert 0.7 < ratios[0.001] < 0.95 and 0.7 < ratios[0.004] < 0.95


# ------------------------------------------------------------------------------------------ F/T sensor
def _tilted_q(w):
    q = w.home_q.copy()
    q[3] += 0.6
    q[4] -= 0.4
    q[5] += 1.0
    return q


@pytest.mark.parametrize("orientation", ["stick_down", "tilted"])
def test_ft_at_rest_reads_the_tool_weight_in_the_sensor_frame(orientation):
    w = SimWorld()
    if orientation == "tilted":
        w.reset(_tilted_q(w))
    ft = SimForceTorque(w)
    _active(ft)
    w.step(50)
    s = ft.read()
    assert s.ok and s.t_ns == w.time_ns
    R_s = w.d.site_xmat[w.ft_site].reshape(3, 3)
    m = w.tool_mass
    assert m == pytest.approx(0.6)
    weight = m * np.array([0.0, 0.0, -G])
    np.testing.assert_allclose(s.force, R_s.T @ weight, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(s.force), m * G, rtol=1e-9, atol=1e-6)
    # torque about the sensor origin: c × (m g), c = tool centre of mass in the sensor frame
    np.testing.assert_allclose(s.torque, np.cross(w.tool_com_s, R_s.T @ weight), atol=1e-6)
    if orientation == "tilted":
        assert np.linalg.norm(s.torque) > 0.1  # the tilted stick loads the torque axes


def test_ft_pressed_reading_minus_rest_is_the_contact_force_in_the_sensor_frame():
    """f_s(pressed) − f_s(rest) = R_sᵀ f_c, m_s(pressed) − m_s(rest) = R_sᵀ ((p_c − p_s) × f_c), with f_c the
    contact force of the environment on the robot (base)."""
    w = SimWorld(WorldConfig(rpy=(0.15, -0.1, 0.0), home_height_m=0.002))
    ft = SimForceTorque(w, FTConfig(noise_force_std=0.05, noise_torque_std=0.002, seed=3))
    _active(ft)
    w.step(20)
    rest_samples = []
    for _ in range(200):
        w.step()
        s = ft.read()
        rest_samples.append(np.concatenate([s.force, s.torque]))
    rest = np.mean(rest_samples, axis=0)
    w.servo.set_target(w.home_configuration(-0.003, q_seed=w.home_q))
    w.step(700)
    press = []
    for _ in range(200):
        w.step()
        s = ft.read()
        press.append(np.concatenate([s.force, s.torque]))
    press = np.mean(press, axis=0)
    f_c, _ = w.true_contact_wrench()
    assert np.linalg.norm(f_c) > 80
    R_s = w.d.site_xmat[w.ft_site].reshape(3, 3)
    p_s = w.d.site_xpos[w.ft_site]
    p_c = w.d.contact[0].pos
    # the tool's orientation changes by < 1 mrad between rest and press: its weight term cancels
    np.testing.assert_allclose(press[:3] - rest[:3], R_s.T @ f_c, atol=0.05)
    np.testing.assert_allclose(press[3:] - rest[3:], R_s.T @ np.cross(p_c - p_s, f_c), atol=0.01)
    # tared and rotated into base, it points out of the surface (h_e of MATH.md §0.3)
    h_e = R_s @ (press[:3] - rest[:3])
    assert h_e @ w.object_pose()[2][:, 2] > 0.99 * np.linalg.norm(h_e)


def test_ft_noise_bias_clipping_and_dropout():
    cfg = FTConfig(noise_force_std=(0.3, 0.5, 0.8), noise_torque_std=0.02, bias_force=(1.0, -2.0, 0.5),
                   bias_torque=(0.1, 0.0, -0.05), dropouts=((0.30, 0.40),), seed=11)
    from dataclasses import replace

    w = SimWorld(WorldConfig(ft=replace(cfg, dropouts=())))
    _, _, ft, _ = make_devices(w)
    assert ft.read().status is Status.LOST  # not active
    _active(ft)
    ideal = ft.true_wrench_s()
    X = []
    for _ in range(2000):
        w.step()
        s = ft.read()
        assert s.ok
        X.append(np.concatenate([s.force, s.torque]))
    X = np.array(X)
    sig = np.array([0.3, 0.5, 0.8, 0.02, 0.02, 0.02])
    mean_err = X.mean(axis=0) - (ideal + np.r_[cfg.bias_force, cfg.bias_torque])
    assert np.all(np.abs(mean_err) < 5 * sig / np.sqrt(2000)), mean_err
    np.testing.assert_allclose(X.std(axis=0), sig, rtol=0.07)
    assert len({(x[0]) for x in X}) == 2000  # independent per sample
    assert ft.read() is ft.read()  # one sample per step
    # dropout at [0.30, 0.40): no new sample; STALE with the old stamp, then LOST after lost_after_s
    assert w.time == pytest.approx(2.0)
    w2 = SimWorld(WorldConfig(ft=cfg))
    ft2 = SimForceTorque(w2, cfg)
    _active(ft2)
    w2.step(299)
    last_ok = ft2.read()
    assert last_ok.ok and last_ok.t_ns == 299_000_000
    w2.step(1)
    s = ft2.read()
    assert s.status is Status.STALE and s.t_ns == last_ok.t_ns
    w2.step(40)
    assert ft2.read().status is Status.STALE
    w2.step(20)  # 61 ms without data > lost_after_s
    assert ft2.read().status is Status.LOST
    w2.step(40)  # t = 0.400: data again
    s = ft2.read()
    assert s.ok and s.t_ns == 400_000_000 and s.seq == last_ok.seq + 1
    assert ft2.counters.extra["dropout_reads"] == 3
    # clipping: a bias beyond the range saturates the axis and flags the sample
    w3 = SimWorld(WorldConfig())
    ft3 = SimForceTorque(w3, FTConfig(bias_force=(0.0, 0.0, 200.0), bias_torque=(-12.0, 0.0, 0.0)))
    _active(ft3)
    s = ft3.read()
    assert s.status is Status.ERROR
    assert s.force[2] == 130.0 and s.torque[0] == -10.0
    np.testing.assert_array_equal(ft3.saturated, [False, False, True, True, False, False])
    assert ft3.counters.extra["saturated"] == 1
    # software tare
    assert ft.bias() is True
    w.step()
    np.testing.assert_allclose(ft.read().force, np.array(cfg.bias_force), atol=5 * 0.8)


# ------------------------------------------------------------------------------------------ camera
def test_feature_camera_timing_noise_occlusion_and_dropout():
    cfg = CameraConfig(mode="features", pixel_noise_px=0.7, occlusions=((0.2, 0.4, (1, 6)),),
                       dropouts=((0.6, 0.7),), seed=5)
    w = SimWorld(WorldConfig(cam=cfg))
    _, _, _, cam = make_devices(w)
    assert cam.read().status is Status.LOST
    _active(cam)
    frames = {}
    statuses = []
    for _ in range(3000):
        w.step()
        f = cam.read()
        statuses.append((w.time_ns, f.status, f.t_ns))
        if f.ok:
            frames[f.seq] = (f, cam.last_true_points.copy()) if f.seq not in frames else frames[f.seq]
    stamps = sorted(fr.t_ns for fr, _ in frames.values())
    # 26 Hz of simulated time: every 38 ms exactly, except the dropped exposures (0.608, 0.646, 0.684 s)
    expected = [k * 38_000_000 for k in range(0, 79) if not (600_000_000 <= k * 38_000_000 < 700_000_000)]
    assert stamps == expected
    assert cam.counters.extra["dropped_exposures"] == 3
    # during the dropout read() gives the last frame as STALE
    for now, st, t in statuses:
        if 608_000_000 <= now < 722_000_000:
            assert st is Status.STALE and t == 570_000_000
        elif now >= 722_000_000:
            assert st is Status.OK
    # noise statistics and occlusion
    err = []
    for fr, truth in frames.values():
        assert fr.image is None and fr.points.shape == (8, 2)
        hidden = 0.2 <= fr.t_ns * 1e-9 < 0.4
        for i in range(8):
            if hidden and i in (1, 6):
                assert np.all(np.isnan(fr.points[i]))
            else:
                assert np.all(np.isfinite(fr.points[i]))
                err.append(fr.points[i] - truth[i])
    err = np.array(err)
    assert abs(err.mean()) < 0.1
    assert err.std() == pytest.approx(0.7, rel=0.08)
    # truth equals the true camera's projection of the true landmarks
    np.testing.assert_allclose(cam.last_true_points, cam.camera.project_true(cam.true_landmarks_base()))


def test_feature_camera_marks_landmarks_outside_the_image_and_behind_the_arm():
    w = SimWorld(WorldConfig(cam=CameraConfig(mode="features")))
    _, _, _, cam = make_devices(w)
    _active(cam)
    assert np.all(np.isfinite(cam.read().points))  # the default view sees all 8 beside the stick
    # move the object far sideways: the landmarks leave the image
    w.set_object_motion("constant_velocity", velocity_mps=(60.0, 0.0, 0.0))
    w.step(38)
    assert np.all(np.isnan(cam.read().points))
    # a camera looking at the landmarks through the arm: the ray cast hides the ones behind it
    from sim_backend.world import CameraPlacement

    place = CameraPlacement(azimuth=np.pi, elevation=np.radians(25.0), distance_m=1.6)
    w2 = SimWorld(WorldConfig(camera=place, cam=CameraConfig(mode="features")))
    cam2 = SimCamera(w2, CameraConfig(mode="features"))
    _active(cam2)
    pts = cam2.read().points
    hidden = w2.occluded(cam2.camera.p_base_cam, cam2.true_landmarks_base())
    assert hidden.any()
    assert np.all(np.isnan(pts[hidden])) and np.all(np.isfinite(pts[~hidden]))
    cam3 = SimCamera(w2, CameraConfig(mode="features", ray_occlusion=False))
    _active(cam3)
    assert np.all(np.isfinite(cam3.read().points))


def test_rendered_camera_occlusion_hides_the_disks():
    cfg = CameraConfig(mode="rendered", occlusions=((0.03, 0.05, (2, 5)),))
    w = SimWorld(WorldConfig(cam=cfg))
    _, _, _, cam = make_devices(w)
    _active(cam)
    f0 = cam.read()
    uv = np.round(cam.last_true_points).astype(int)
    w.step(38)
    f1 = cam.read()
    assert f1.ok and f1.t_ns == 38_000_000 and f1.seq == f0.seq + 1
    for i, (u, v) in enumerate(uv):
        dark0 = f0.image[v - 2:v + 3, u - 2:u + 3].min()
        dark1 = f1.image[v - 2:v + 3, u - 2:u + 3].min()
        assert dark0 < 60
        if i in (2, 5):
            assert dark1 > 120  # covered: surface colour
        else:
            assert dark1 < 60
    # the colours are restored for the next frame
    w.step(38)
    f2 = cam.read()
    for i in (2, 5):
        u, v = uv[i]
        assert f2.image[v - 2:v + 3, u - 2:u + 3].min() < 60
    cam.close()


def test_servo_with_pi_velocity_loop_removes_the_static_compliance_and_matches_its_model():
    cfg = ServoConfig(velocity_integral_time_s=0.05)
    w = SimWorld(WorldConfig(servo=cfg, home_height_m=0.002))
    sv = w.servo
    assert np.all(np.isinf(sv.joint_stiffness()))
    # step response of j1 against the PI-cascade model q/r = kv kp (Ti s + 1) / (M Ti s³ + (b + kv) Ti s² + kv (Ti kp + 1) s + kv kp)
    j = 0
    M, b, kv, kp, Ti = sv.inertia_home[j], sv.joint_damping[j], sv.kv[j], sv.kp, 0.05
    step = 0.004
    target = w.home_q.copy()
    target[j] += step
    sv.set_target(target)
    n = 400
    y = np.zeros(n)
    for k in range(n):
        w.step()
        y[k] = w.q()[j] - w.home_q[j]
    t = np.arange(1, n + 1) * w.m.opt.timestep
    sys = signal.lti([kv * kp * Ti, kv * kp], [M * Ti, (b + kv) * Ti, kv * (Ti * kp + 1), kv * kp])
    _, ym = signal.step(sys, T=np.clip(t - 0.001, 0.0, None))
    ym = np.where(t > 0.001, ym, 0.0) * step
    np.testing.assert_allclose(y, ym, atol=0.03 * step)
    assert y[-1] == pytest.approx(step, rel=0.01)
    for i in range(6):
        assert 10.0 < sv.bandwidth_hz(i) < 20.0
    # pressed: commanded and real penetration agree in steady state (only dynamic compliance left)
    sv.reset(w.home_q)
    w.reset()
    for c in (0.001, 0.004):
        sv.set_target(w.home_configuration(-c, q_seed=w.home_q))
        w.step(1500)
        assert w.contact_depth() == pytest.approx(c, rel=0.005)
        assert np.linalg.norm(w.true_contact_wrench()[0]) == pytest.approx(w.contact_stiffness * c, rel=0.01)


def test_camera_latency_delays_availability_not_the_exposure_stamp():
    cfg = CameraConfig(mode="features", latency_s=0.012, dropouts=((0.07, 0.08),))
    w = SimWorld(WorldConfig(cam=cfg))
    _, _, _, cam = make_devices(w)
    _active(cam)
    assert cam.read().status is Status.LOST  # exposed at 0, readable at 12 ms
    w.step(11)
    assert cam.read().status is Status.LOST
    w.step(1)
    f = cam.read()
    assert f.ok and f.t_ns == 0
    w.step(38)  # 50 ms: exposure of 38 ms is readable
    assert cam.read().t_ns == 38_000_000
    w.step(38)  # 88 ms: the 76 ms exposure was dropped; noticed at 88 ms
    f = cam.read()
    assert f.status is Status.STALE and f.t_ns == 38_000_000
    w.step(38)  # 126 ms: the 114 ms exposure arrived
    f = cam.read()
    assert f.ok and f.t_ns == 114_000_000
