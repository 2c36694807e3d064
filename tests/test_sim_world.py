"""SimWorld: Pinocchio/MuJoCo kinematic agreement, home configuration, camera conventions, rendered landmarks,
object motion ground truth."""

from __future__ import annotations

import math


import mujoco
import numpy as np
import pinocchio as pin
import pytest

from pbvic.objects import LANDMARK_DIAMETER_M, PAPER_LANDMARKS_O
from sim_backend import CameraConfig, SimCamera, SimWorld, WorldConfig
from sim_backend.world import arm_xml_path


@pytest.fixture(scope="module")
def world():
    return SimWorld(WorldConfig())


def test_pinocchio_and_mujoco_agree_on_tip_pose_and_jacobian(world):
    model = pin.buildModelFromMJCF(arm_xml_path())
    data = model.createData()
    assert model.nq == 6
    assert [model.names[i] for i in range(1, model.njoints)] == ["j1", "j2", "j3", "j4", "j5", "j6"]
    fid = model.getFrameId("tip")
    rng = np.random.default_rng(7)
    for _ in range(20):
        q = rng.uniform(world.q_lower, world.q_upper)
        p_mj, R_mj = world.tip_pose(q)
        J_mj = world.tip_jacobian(q)
        pin.forwardKinematics(model, data, q)
        pin.updateFramePlacements(model, data)
        M = data.oMf[fid]
        J_pin = pin.computeFrameJacobian(model, data, q, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        np.testing.assert_allclose(M.translation, p_mj, atol=1e-9)
        np.testing.assert_allclose(M.rotation, R_mj, atol=1e-9)
        np.testing.assert_allclose(J_pin, J_mj, atol=1e-9)
    # and a finite-difference check that the world's Jacobian is the tip's (not a copy of Pinocchio's error)
    q = rng.uniform(world.q_lower, world.q_upper) * 0.5
    J = world.tip_jacobian(q)
    h = 1e-7
    for i in range(6):
        dq = np.zeros(6)
        dq[i] = h
        p1, _ = world.tip_pose(q + dq)
        p0, _ = world.tip_pose(q - dq)
        np.testing.assert_allclose((p1 - p0) / (2 * h), J[:3, i], atol=1e-6)


@pytest.mark.parametrize("height", [0.10, 0.05, 0.0, -0.06])
def test_home_reaches_above_and_below_the_surface_with_vertical_stick(world, height):
    q = world.home_configuration(height)
    assert np.all(q >= world.q_lower) and np.all(q <= world.q_upper)
    p, R = world.tip_pose(q)
    # tool sphere's lowest point `height` above the surface at the object origin
    np.testing.assert_allclose(p, [0.86, 0.0, 0.30 + world.tip_radius + height], atol=1e-9)
    np.testing.assert_allclose(R[:, 2], [0.0, 0.0, -1.0], atol=1e-9)  # stick pointing down
    assert world.tip_radius == pytest.approx(0.01)


def test_home_is_static_equilibrium_with_gravity_compensation(world):
    world.reset()
    q0 = world.q()
    np.testing.assert_allclose(q0, world.home_q)
    world.step(300)
    np.testing.assert_allclose(world.q(), q0, atol=1e-9)
    assert abs(world.grav_torque()[1]) > 10.0  # gravity is really compensated, not absent
    assert world.d.ncon == 0


def test_camera_conventions(world):
    cam = world.true_camera()
    assert (cam.width, cam.height) == (640, 480)
    f = 240.0 / math.tan(math.radians(22.5))
    assert cam.fx == pytest.approx(f) and cam.fy == pytest.approx(f)
    assert (cam.cx, cam.cy) == (319.5, 239.5)
    R = cam.R_base_cam
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    target = np.array([0.86, 0.0, 0.30])
    # 1.2 m away, 40° elevation, from −y
    np.testing.assert_allclose(np.linalg.norm(cam.p_base_cam - target), 1.2, atol=1e-12)
    d = target - cam.p_base_cam
    assert math.degrees(math.asin(-d[2] / np.linalg.norm(d))) == pytest.approx(40.0)
    assert cam.p_base_cam[1] < -0.9
    # the optical axis (OpenCV +z) points at the target: it projects onto the principal point
    np.testing.assert_allclose(cam.project_true(target)[0], [319.5, 239.5], atol=1e-9)
    # OpenCV axes: +x image right = world +x here; a point higher in the world is higher in the image (smaller v)
    u_right, v_right = cam.project_true(target + [0.1, 0, 0])[0]
    assert u_right > 319.5 + 40 and v_right == pytest.approx(239.5, abs=1e-9)
    assert cam.project_true(target + [0, 0, 0.05])[0][1] < 239.5
    # the same point through MuJoCo's own camera frame (looks along −z, +y up) and continuous pixels
    m, dd = world.m, mujoco.MjData(world.m)
    mujoco.mj_forward(m, dd)
    Rm = dd.cam_xmat[world.camera_id].reshape(3, 3)
    pw = target + np.array([0.07, -0.03, 0.02])
    pc = Rm.T @ (pw - dd.cam_xpos[world.camera_id])
    assert pc[2] < 0  # in front of a MuJoCo camera means negative z
    u_mj = f * pc[0] / -pc[2] + 320.0
    v_mj = 240.0 - f * pc[1] / -pc[2]  # continuous coordinates, top row first
    np.testing.assert_allclose(cam.project_true(pw)[0], [u_mj - 0.5, v_mj - 0.5], atol=1e-9)
    # behind the camera: NaN
    assert np.all(np.isnan(cam.project_true(cam.p_base_cam - 0.5 * d)))


def test_rendered_image_shows_the_8_landmarks_where_the_true_camera_projects_them():
    w = SimWorld(WorldConfig(rpy=(0.05, -0.08, 0.3)))
    cam = SimCamera(w, CameraConfig(mode="rendered"))
    cam.configure()
    cam.activate()
    frame = cam.read()
    assert frame.ok and frame.t_ns == 0
    img = frame.image
    assert img.shape == (480, 640) and img.dtype == np.uint8
    assert not img.flags.writeable
    uv = cam.camera.project_true(cam.true_landmarks_base())
    np.testing.assert_allclose(uv, cam.last_true_points)
    assert np.all(cam.camera.in_image(uv))
    # surface level: median around the landmarks
    for j, (u, v) in enumerate(uv):
        r = 9
        u0, v0 = int(round(u)), int(round(v))
        win = img[v0 - r:v0 + r + 1, u0 - r:u0 + r + 1].astype(float)
        light = np.median(img[v0 - 20:v0 + 21, u0 - 20:u0 + 21])
        dark = win.min()
        assert light > 120 and dark < 0.4 * light, (j, light, dark)
        # intensity-weighted centroid of the darkness below a half-level threshold
        thr = 0.5 * (light + dark)
        wgt = np.clip(thr - win, 0, None)
        vv, uu = np.mgrid[v0 - r:v0 + r + 1, u0 - r:u0 + r + 1]
        cu, cv = (wgt * uu).sum() / wgt.sum(), (wgt * vv).sum() / wgt.sum()
        assert math.hypot(cu - u, cv - v) < 1.0, (j, cu - u, cv - v)
        # the dot is about its projected size: 2.4 cm at ~1.2 m with f = 579 px -> ~11 px wide
        assert 20 < (win < thr).sum() < 200
    cam.close()


def test_landmarks_are_flat_visual_only_disks_and_only_the_tip_collides(world):
    m = world.m
    for i, g in enumerate(world.landmark_geoms):
        assert m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0
        assert m.geom_size[g, 0] == pytest.approx(LANDMARK_DIAMETER_M / 2)
        assert m.geom_size[g, 1] <= 2e-4  # flat: 0.4 mm at most
        # disk centre at the landmark, just above the surface
        np.testing.assert_allclose(m.geom_pos[g][:2], PAPER_LANDMARKS_O[i][:2])
        assert 0 < m.geom_pos[g][2] - m.geom_size[g, 1] < 1e-3
    # no default collisions at all: contact comes only from the explicit tip/object pairs
    assert not np.any((m.geom_contype != 0) | (m.geom_conaffinity != 0))
    assert m.npair == 1 and m.pair_geom1[0] == world.tip_geom and m.pair_dim[0] == 1
    assert m.vis.quality.offsamples == 0


def test_object_motion_ground_truth_follows_the_configured_law():
    w = SimWorld(WorldConfig(motion="constant_velocity", velocity_mps=(0.002, -0.001, 0.0005)))
    w.step(250)
    p, quat, R = w.object_pose()
    np.testing.assert_allclose(p, np.array([0.86, 0.0, 0.30]) + 0.25 * np.array([0.002, -0.001, 0.0005]), atol=1e-12)
    np.testing.assert_allclose(w.d.mocap_pos[0], p, atol=1e-12)
    np.testing.assert_allclose(quat, [1, 0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(R, np.eye(3), atol=1e-12)
    w.set_object_motion("sinusoid", amplitude_m=(0.0, 0.0, 0.01), frequency_hz=0.5)
    w.step(250)  # t = 0.5 s: sin(π/2) = 1
    np.testing.assert_allclose(w.object_pose()[0], [0.86, 0.0, 0.31], atol=1e-12)
    np.testing.assert_allclose(w.d.xpos[w.object_body], [0.86, 0.0, 0.31], atol=1e-12)
    with pytest.raises(ValueError):
        WorldConfig(object_kind="cube").validate()
    with pytest.raises(ValueError):
        WorldConfig(object_kind="sphere", sphere_radius_m=0.5).validate()


def test_object_rotation_follows_the_configured_law_about_its_centre():
    """A constant turn and a sinusoidal tilt, alone and with a translation, about the object's origin or another
    point of its frame: the ground truth is exp(φ(τ)) R0 with the centre where the translation puts it, and
    MuJoCo's body is there (the rendered and the feature-level camera see the body)."""
    from pbvic.spatial import quat_exp, quat_to_rot, rpy_to_rot

    rpy = (0.1, -0.2, 0.3)
    R0 = rpy_to_rot(rpy)
    omega = np.radians([0.0, 0.0, 4.0])  # 4°/s about the base z
    v = np.array([0.001, 0.0, 0.0])
    c_o = np.array([0.05, -0.02, 0.0])  # a point of the plate away from its origin
    w = SimWorld(WorldConfig(rpy=rpy, motion="constant_velocity", velocity_mps=tuple(v),
                             angular_velocity_rps=tuple(omega), rotation_center_m=tuple(c_o)))
    assert w.rotates
    w.step(500)  # τ = 0.5 s
    p, q, R = w.object_pose()
    R_exp = quat_to_rot(quat_exp(omega * 0.5)) @ R0
    np.testing.assert_allclose(R, R_exp, atol=1e-12)
    c = np.array([0.86, 0.0, 0.30]) + R0 @ c_o + v * 0.5  # the centre moved with the translation only
    np.testing.assert_allclose(p + R @ c_o, c, atol=1e-12)
    np.testing.assert_array_equal(w.object_position(w.time), p)  # the origin, which the off-centre turn moves
    np.testing.assert_allclose(w.d.xpos[w.object_body], p, atol=1e-12)
    np.testing.assert_allclose(w.d.xmat[w.object_body].reshape(3, 3), R, atol=1e-12)
    # a sinusoidal tilt about the plate's origin: back to R0 after a period, the origin fixed throughout
    amp = np.radians([3.0, 0.0, 0.0])
    w.set_object_motion("sinusoid", frequency_hz=1.0, rotation_amplitude_rad=tuple(amp), start_s=w.time)
    t0 = w.time
    w.step(250)  # a quarter period: φ = amp
    p, _, R = w.object_pose()
    np.testing.assert_allclose(R, quat_to_rot(quat_exp(amp)) @ R0, atol=1e-12)
    np.testing.assert_allclose(p, w._p0, atol=1e-12)  # a turn about the origin leaves it where it is
    np.testing.assert_array_equal(w.object_position(w.time), p)
    w.step(750)
    np.testing.assert_allclose(w.object_pose()[2], R0, atol=1e-12)
    assert w.time == pytest.approx(t0 + 1.0)
    # without a rotation the law's floats are the translation's alone, bit for bit
    w.set_object_motion("constant_velocity", velocity_mps=(0.002, 0.0, 0.0))
    assert not w.rotates
    p, q, R = w.object_pose(1.25)
    assert np.array_equal(p, w._p0 + w._vel * 1.25) and np.array_equal(R, R0)
    with pytest.raises(ValueError, match="angular_velocity_rps"):
        WorldConfig(angular_velocity_rps=(0.0, math.nan, 0.0)).validate()


def test_sphere_object_has_a_dome_on_the_plate():
    w = SimWorld(WorldConfig(object_kind="sphere", sphere_radius_m=0.08))
    m = w.m
    dome = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "object_dome")
    assert dome >= 0 and m.geom_size[dome, 0] == pytest.approx(0.08)
    np.testing.assert_allclose(m.geom_pos[dome], [0, 0, -0.04])
    assert m.npair == 2
    # home is above the top of the dome (0.04 above the plate)
    p, R = w.tip_pose()
    np.testing.assert_allclose(p, [0.86, 0, 0.30 + 0.04 + 0.01 + 0.05], atol=1e-9)


def test_the_shipped_tool_spec_is_the_models_tool():
    """The controller of a simulation is configured from pbvic.runtime.stack.builder.SHIPPED_TOOL (the deployment
    config's [tool] on a real cell), never from the MuJoCo model: both must describe the same tool."""
    from pbvic.shapes import SHIPPED_TOOL

    w = SimWorld(WorldConfig())
    tool = w.m.body("tool")
    assert float(tool.mass[0]) == SHIPPED_TOOL.mass_kg
    np.testing.assert_array_equal(tool.ipos, SHIPPED_TOOL.com_m)
    assert float(w.m.geom("tip_sphere").size[0]) == SHIPPED_TOOL.tip_radius_m


def test_backdrop_colours_what_surrounds_the_object():
    from sim_backend import Backdrop, CameraPlacement

    def corners(backdrop):
        w = SimWorld(WorldConfig(backdrop=backdrop))
        cam = SimCamera(w, CameraConfig(mode="rendered"))
        img = cam.render_now()
        cam.close()
        return int(img[2, 320]), int(img[475, 600]), img  # two pixels beside the plate and the arm

    top, low, img = corners(Backdrop())
    assert top == 0 and low == 0  # MuJoCo's black void, as before
    top, low, _ = corners(Backdrop(sky_rgb=(1.0, 1.0, 1.0)))
    assert top == 255 and low == 255  # the flat sky, unlit
    top, low, _ = corners(Backdrop(sky_rgb=(1.0, 1.0, 1.0), floor_rgb=(0.5, 0.5, 0.5)))
    assert 40 < top < 220 and 40 < low < 220  # the camera looks down: the lit grey floor fills the view
    _, _, chk = corners(Backdrop(floor_rgb=(0.9, 0.9, 0.9), checker_rgb=(0.05, 0.05, 0.05), checker_size_m=0.1))
    row = chk[470].astype(int)
    assert row.max() - row.min() > 100  # both checker colours on one image row
    for bad in (dict(sky_rgb=(2.0, 0.0, 0.0)), dict(floor_rgb=(0.5, 0.5)), dict(checker_rgb=(0.1, 0.1, 0.1)),
                dict(floor_rgb=(0.5, 0.5, 0.5), checker_size_m=0.0)):
        with pytest.raises(ValueError, match="backdrop"):
            WorldConfig(backdrop=Backdrop(**bad)).validate()
    with pytest.raises(ValueError, match="multisamples"):
        WorldConfig(camera=CameraPlacement(multisamples=-1)).validate()


def test_set_object_pose_moves_the_object_and_its_ground_truth():
    w = SimWorld(WorldConfig())
    cam = SimCamera(w, CameraConfig(mode="features", pixel_noise_px=0.0))
    rpy = (0.2, -0.1, 1.9)
    w.set_object_pose((0.9, 0.05, 0.28), rpy)
    p, q, R = w.object_pose()
    from pbvic.spatial import rpy_to_rot

    np.testing.assert_allclose(p, [0.9, 0.05, 0.28])
    np.testing.assert_allclose(R, rpy_to_rot(rpy), atol=1e-12)
    np.testing.assert_allclose(w.d.xpos[w.object_body], p, atol=1e-12)
    np.testing.assert_allclose(w.d.xmat[w.object_body].reshape(3, 3), R, atol=1e-9)
    np.testing.assert_allclose(cam.true_landmarks_base(), p + PAPER_LANDMARKS_O @ R.T, atol=1e-9)
    w.step(5)  # a static object stays there
    np.testing.assert_allclose(w.d.mocap_pos[0], p, atol=1e-12)
    with pytest.raises(ValueError, match="set_object_pose"):
        w.set_object_pose((0.9, 0.0), rpy)


@pytest.mark.parametrize("yaw_deg", [-170.0, -135.0, -90.0, 0.0, 60.0, 104.07, 118.0, 146.0, 180.0])
def test_the_arm_starts_at_the_task_start_pose_over_plates_turned_any_angle(yaw_deg):
    """The IK's orientation residual is zero at the target only (found by a calibration sweep: plates turned
    by more than 90° started the arm a half turn off the start pose about a horizontal axis, and the planner's
    goto then spent 11 s turning it back)."""
    from pbvic.config import parse_scenario
    from sim_backend.scenario import build_world, start_pose

    scn = parse_scenario({"object": {"position_m": [0.866, -0.022, 0.30], "rpy_deg": [0.0, 0.0, yaw_deg]}})
    world, q = build_world(scn, render=False)
    p, R = start_pose(world, scn)
    p_tip, R_tip = world.tip_pose(q)
    assert np.abs(R_tip - R).max() < 1e-8 and np.abs(p_tip - p).max() < 1e-8


@pytest.mark.parametrize("law", ["constant_velocity", "sinusoid", "static"])
def test_the_object_twist_is_the_derivative_of_its_pose(law):
    """object_twist against central differences of object_pose, for a turn about an off-origin point with a
    translation, inside the window, and zero outside it (the object rests there)."""
    from pbvic.spatial import rot_log

    kw = dict(velocity_mps=(0.001, -0.002, 0.003), angular_velocity_rps=(0.02, 0.0, 0.05)) \
        if law == "constant_velocity" else dict(amplitude_m=(0.002, 0.0, 0.001), rotation_amplitude_rad=(0.0, 0.04, 0.03),
                                                frequency_hz=0.3) if law == "sinusoid" else {}
    w = SimWorld(WorldConfig(rpy=(0.1, -0.2, 0.3), motion=law, rotation_center_m=(0.05, -0.02, 0.01), **kw))
    w.set_object_motion(law, start_s=1.0, end_s=4.0, rotation_center_m=(0.05, -0.02, 0.01), **kw)
    h = 1e-5
    for t in (1.3, 2.2, 3.9):
        (p0, _, R0), (p1, _, R1) = w.object_pose(t - h), w.object_pose(t + h)
        v, om = w.object_twist(t)
        np.testing.assert_allclose(v, (p1 - p0) / (2 * h), atol=1e-8)
        np.testing.assert_allclose(om, rot_log(R1 @ R0.T) / (2 * h), atol=1e-8)
    for t in (0.5, 4.5):
        assert not np.any(np.concatenate(w.object_twist(t)))
