"""First-frame landmark detection on images rendered by the MuJoCo world (pbvic/vision/landmarks.py):
the plate tilted up to ±20° about x and y and turned by any angle about its normal, in front of several
backgrounds, cut by the image border, a landmark partly hidden by the tool; and the estimator's start-up
(pbvic/runtime/stack/tasks.py) on the shipped wiring for plates the configuration turns by 90° or 180°.

Ground truth: the true camera's projection (OpenCV pixel-index convention, sim_backend/camera.py) of the
centre of each disk's visible face, which lies ``LANDMARK_TOP`` above the plate (the disk is 0.2 mm thick
and lifted 0.1 mm against z-fighting: 0.1–0.16 px in the image, so it is not neglected). A landmark counts
as visible if rays from the camera to 16 points of its rim all meet the disk itself first.
"""

from __future__ import annotations

import dataclasses
import math


import mujoco
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pbvic.config import ConfigError, parse_scenario
from pbvic.objects import LANDMARK_DIAMETER_M, PAPER_LANDMARKS_O
from pbvic.runtime.lockstep import build_experiment, check_scenario
from sim_backend.scenario import start_pose
from sim_backend.scenario import landmarks_hidden
from pbvic.vision.landmarks import DetectorParams, LandmarkDetector, order_two_rectangles
from sim_backend import Backdrop, CameraConfig, CameraPlacement, SimCamera, SimWorld, WorldConfig

TWIN = np.array([int(np.argmin(np.sum((PAPER_LANDMARKS_O + m) ** 2, axis=1))) for m in PAPER_LANDMARKS_O])

BACKDROPS = {
    "void": Backdrop(),  # MuJoCo's black: the dark surround encloses the bright plate (issue 7)
    "white": Backdrop(sky_rgb=(1.0, 1.0, 1.0), floor_rgb=(0.95, 0.95, 0.95)),  # brighter than the plate
    "grey_floor": Backdrop(sky_rgb=(0.5, 0.5, 0.5), floor_rgb=(0.4, 0.4, 0.4)),
    # 10 cm squares: far away, near the top of the frame, they shrink to dot-sized dark blobs
    "checker_floor": Backdrop(sky_rgb=(0.6, 0.6, 0.6), floor_rgb=(0.9, 0.9, 0.9), checker_rgb=(0.05, 0.05, 0.05),
                              checker_size_m=0.10),
}
TILTS = (-20.0, 0.0, 20.0)
YAWS = tuple(range(0, 360, 45))


class Scene:
    """A world, its rendered camera and the detector the lockstep runner would build for it."""

    def __init__(self, backdrop: Backdrop, multisamples: int, placement: CameraPlacement | None = None):
        cp = dataclasses.replace(placement if placement is not None else CameraPlacement(), multisamples=multisamples)
        self.world = w = SimWorld(WorldConfig(backdrop=backdrop, camera=cp))
        self.cam = SimCamera(w, CameraConfig(mode="rendered"))
        self.true = self.cam.camera
        g = w.landmark_geoms[0]
        self.top = float(w.m.geom_pos[g][2] + w.m.geom_size[g][1])
        dist = float(np.linalg.norm(w.object_T(0.0)[:3, 3] - self.true.p_base_cam))
        self.detector = LandmarkDetector(DetectorParams(dot_diameter_px=self.true.fx * LANDMARK_DIAMETER_M / dist))
        self.p0 = w.object_T(0.0)[:3, 3].copy()

    def pose(self, tilt_x_deg: float, tilt_y_deg: float, yaw_deg: float) -> None:
        """The plate turned by ``yaw`` about its normal, then tilted about the base's x and y axes."""
        R = Rotation.from_euler("xyz", [0.0, 0.0, yaw_deg], degrees=True)
        R = Rotation.from_euler("x", tilt_x_deg, degrees=True) * Rotation.from_euler("y", tilt_y_deg, degrees=True) * R
        self.world.set_object_pose(self.p0, R.as_euler("xyz"))

    def faces(self, rho: float = 0.0, angle: float = 0.0) -> np.ndarray:
        """Base-frame points of every landmark's visible face, ``rho`` from its centre at ``angle``."""
        p, _, R = self.world.object_pose()
        lm = PAPER_LANDMARKS_O[:, :2] + rho * np.array([math.cos(angle), math.sin(angle)])
        return p + np.c_[lm, np.full(len(lm), self.top)] @ R.T

    def centres(self) -> np.ndarray:
        return self.true.project_true(self.faces())

    def visible(self) -> np.ndarray:
        w, cam_p = self.world, self.true.p_base_cam
        gid = np.zeros(1, np.int32)
        vis = self.true.in_image(self.centres())
        rim = 0.98 * 0.5 * LANDMARK_DIAMETER_M
        for a in np.linspace(0.0, 2.0 * math.pi, 16, endpoint=False):
            for i, p in enumerate(self.faces(rim, a)):
                v = p - cam_p
                mujoco.mj_ray(w.m, w.d, cam_p, v / np.linalg.norm(v), None, 1, -1, gid)
                vis[i] &= gid[0] == w.landmark_geoms[i]
        return vis

    def close(self) -> None:
        self.cam.close()


@pytest.fixture(scope="module")
def scenes():
    made: dict = {}

    def get(backdrop: str, multisamples: int) -> Scene:
        key = (backdrop, multisamples)
        if key not in made:
            made[key] = Scene(BACKDROPS[backdrop], multisamples)
        return made[key]

    yield get
    for s in made.values():
        s.close()


def _nearest(blobs_points: np.ndarray, uv: np.ndarray) -> np.ndarray:
    if len(blobs_points) == 0:
        return np.full(len(uv), np.inf)
    return np.linalg.norm(blobs_points[None] - uv[:, None], axis=2).min(axis=1)


def _check_frame(sc: Scene, bound_px: float, label) -> None:
    img = sc.cam.render_now()
    uv, vis = sc.centres(), sc.visible()
    assert vis.sum() >= 6, (label, "test geometry: the arm hides more than two landmarks")
    blobs = sc.detector.detect_blobs(img)
    d = _nearest(blobs.points, uv)
    assert np.all(d[vis] <= bound_px), (label, np.round(d, 3), vis)
    if vis.sum() < 7:
        return
    # the first frame's association: every visible landmark at its own place (up to the pattern's 180°
    # twin), a hidden one either dropped or close to its centre, never another blob
    order = order_two_rectangles(blobs.points)
    e = [np.linalg.norm(order.points - t, axis=1) for t in (uv, uv[TWIN])]
    k = int(np.argmin([np.nanmax(x[vis if j == 0 else vis[TWIN]]) for j, x in enumerate(e)]))
    seen = vis if k == 0 else vis[TWIN]
    assert np.all(e[k][seen] <= bound_px), (label, np.round(e[k], 3))
    off = e[k][~seen]
    assert np.all(np.isnan(off) | (off < 2.0)), (label, np.round(e[k], 3))


@pytest.mark.parametrize("tilt_y", TILTS)
@pytest.mark.parametrize("tilt_x", TILTS)
@pytest.mark.parametrize("backdrop", list(BACKDROPS))
def test_every_visible_landmark_is_found_within_0p3_px(scenes, backdrop, tilt_x, tilt_y):
    # a sensor-like camera (4 samples per pixel): the tilt × yaw grid reaches 71° between the plate's
    # normal and the line of sight, where a dot is 12 × 3 px
    sc = scenes(backdrop, 4)
    for yaw in YAWS:
        sc.pose(tilt_x, tilt_y, yaw)
        _check_frame(sc, 0.3, (backdrop, tilt_x, tilt_y, yaw))


@pytest.mark.parametrize("tilt_y", TILTS)
@pytest.mark.parametrize("tilt_x", TILTS)
def test_every_visible_landmark_is_found_on_hard_pixel_edges(scenes, tilt_x, tilt_y):
    # the world's default rendering (no multisampling, what `pbvic sim` runs): each pixel is all dot or
    # all plate, so the 3 rows of the most oblique dots quantise its centroid: 0.35 px at worst (measured),
    # 0.22 px at the 95th percentile; elsewhere as above
    sc = scenes("void", 0)
    for yaw in YAWS:
        sc.pose(tilt_x, tilt_y, yaw)
        _check_frame(sc, 0.4 if tilt_x < 0 and tilt_y != 0 else 0.3, ("void, hard edges", tilt_x, tilt_y, yaw))


def test_plate_cut_by_the_image_border():
    # a camera 0.62 m away: the plate runs past the left, right and bottom borders; the dots are 24 px
    sc = Scene(Backdrop(), 4, CameraPlacement(target_m=(0.90, 0.06, 0.30), distance_m=0.62))
    try:
        img = sc.cam.render_now()
        assert img[-1].min() > 100 and img[300, 0] > 100 and img[450, -1] > 100, "test geometry"
        uv = sc.centres()
        assert np.all(sc.visible())
        blobs = sc.detector.detect_blobs(img)
        assert np.all(_nearest(blobs.points, uv) <= 0.3)
        order = order_two_rectangles(blobs.points)
        assert order.n_found == 8
        assert min(np.nanmax(np.linalg.norm(order.points - t, axis=1)) for t in (uv, uv[TWIN])) <= 0.3
    finally:
        sc.close()


def _tool_over(sc: Scene, k: int, offset_o) -> None:
    """The arm at rest with its tip sphere at landmark ``k`` + ``offset_o`` (object frame), stick along −z_o."""
    w = sc.world
    p, _, R = w.object_pose()
    q, res = w.ik(p + R @ (PAPER_LANDMARKS_O[k] + np.asarray(offset_o)), R @ np.diag([-1.0, 1.0, -1.0]), w.home_q)
    assert res < 1e-9
    w.reset(q)


def _estimation_task(sc: Scene, prior_R):
    from pbvic.estimation.ekf import EKFConfig, ObjectPoseEKF
    from pbvic.estimation.surfaces import Plane
    from pbvic.estimation.history import ControlHistory
    from pbvic.runtime.stack.tasks import EstimationTask
    from pbvic.vision.camera import CameraModel

    t = sc.true
    cam = CameraModel(t.fx, t.fy, t.cx, t.cy, t.width, t.height, np.array(t.base_T_cam))
    ekf = ObjectPoseEKF(cam, Plane(), PAPER_LANDMARKS_O, EKFConfig(dt=0.038))
    return EstimationTask(ekf, ControlHistory(256), ["vision"], sc.detector, prior_R_base_obj=prior_R)


def _rotation_error_deg(R_a, R_b) -> float:
    return math.degrees(Rotation.from_matrix(R_a.T @ R_b).magnitude())


@pytest.mark.parametrize("multisamples", [0, 4])
def test_landmark_partly_hidden_by_the_tool_is_a_normal_first_frame(multisamples):
    # the tool's sphere over the edge of landmark 5: that dot merges with the sphere into one blob, which
    # the shape tests reject (hard edges) or which passes them 4–5 px off (4 samples) and the pattern fit
    # drops; the others are found and the estimator starts from the seven (PnP), the missing landmark
    # tracked as soon as it shows
    from pbvic.types import CameraFrame, Status

    sc = Scene(Backdrop(), multisamples)
    try:
        _tool_over(sc, 5, (0.016, -0.012, 0.02))
        img = sc.cam.render_now()
        uv, vis = sc.centres(), sc.visible()
        assert list(np.flatnonzero(~vis)) == [5], "test geometry: only landmark 5 is (partly) hidden"
        blobs = sc.detector.detect_blobs(img)
        d = _nearest(blobs.points, uv)
        assert np.all(d[vis] <= 0.3) and d[5] > 1.0, np.round(d, 3)
        order = order_two_rectangles(blobs.points)
        assert order.n_found == 7 and (order.index[5] < 0 or order.index[TWIN[5]] < 0)
        _, _, R_true = sc.world.object_pose()
        task = _estimation_task(sc, R_true)
        est = task.step(CameraFrame(0, 1, Status.OK, image=img))
        assert est is not None and task.init_failures == 0
        assert np.isnan(task.last_points[5]).all() and np.isfinite(task.last_points[np.flatnonzero(vis)]).all()
        assert np.linalg.norm(est.p - sc.world.object_T()[:3, 3]) < 0.02  # PnP: weak along the ray only
        assert _rotation_error_deg(task.ekf.R, R_true) < 1.0
    finally:
        sc.close()


@pytest.mark.parametrize("rpy_deg", [[0, 0, 90], [0, 0, 180], [0, 0, 270], [0, 0, 300], [15, -10, 135], [-12, 8, 135],
                                     [20, 0, 200]])
def test_the_estimator_starts_on_a_plate_the_configuration_turns(rpy_deg):
    # the shipped wiring (lockstep.build_experiment): the orientation prior comes from the scenario's
    # rpy_deg and resolves the pattern's 180° symmetry; a plate turned about its normal by the
    # configuration is started in that orientation, not refused and not flipped
    scn = parse_scenario({"name": "turned", "object": {"rpy_deg": rpy_deg}})
    ex = build_experiment(scn, render=True)
    world, (arm, ft, cam), estimation = ex.world, ex.devices, ex.estimation
    try:
        est = estimation.step(cam.read())
        assert est is not None and estimation.init_failures == 0
        _, _, R_true = world.object_pose()
        assert _rotation_error_deg(estimation.ekf.R, R_true) < 1.0
        assert np.linalg.norm(est.p - world.object_T()[:3, 3]) < 0.02
    finally:
        for dev in (arm, ft, cam):
            dev.close()


@pytest.mark.parametrize("yaw", [180.0, 270.0])
def test_the_start_pose_leaves_the_pattern_in_sight_and_the_ray_test_agrees_with_the_image(yaw):
    # a plate turned about its normal turns the wrist with it: the arm starts at the task's start pose itself
    # (not a half turn off it, as an IK that took the sine of the error for its residual did) and covers at most
    # one landmark there, as the rays say and the rendered image shows
    scn = parse_scenario({"name": "turned", "object": {"rpy_deg": [0, 0, yaw]}})
    ex = build_experiment(scn, render=True)  # the world at its start pose, the camera and detector as shipped
    world, (arm, ft, cam) = ex.world, ex.devices
    try:
        q = np.array(world.d.qpos[world.qpos_adr])  # the start configuration build_world chose
        p, R = start_pose(world, scn)
        p_q, R_q = world.tip_pose(q)
        assert np.abs(R_q - R).max() < 1e-8 and np.abs(p_q - p).max() < 1e-8
        hidden = landmarks_hidden(world, q)  # (and the world back at q)
        assert hidden.sum() <= 1
        g = world.landmark_geoms[0]
        top = float(world.m.geom_pos[g][2] + world.m.geom_size[g][1])
        o, _, R_o = world.object_pose()
        uv = world.true_camera().project_true(o + np.c_[PAPER_LANDMARKS_O[:, :2], np.full(8, top)] @ R_o.T)
        found = ex.estimation.detector.detect_blobs(cam.render_now()).points
        for i in np.flatnonzero(~hidden):  # every landmark the rays see is found where it projects
            assert np.min(np.linalg.norm(found - uv[i], axis=1)) < 0.3, i
    finally:
        for dev in (arm, ft, cam):
            dev.close()


def test_a_plate_whose_start_pose_puts_the_arm_over_the_pattern_is_refused_before_the_run():
    # turned by 225° and tilted, the plate lies under the forearm at the start pose: two dots hidden in every
    # wrist branch, so the estimator could never start (and the arm never moves before it has)
    scn = parse_scenario({"name": "covered", "object": {"rpy_deg": [-12, 8, 225]}})
    with pytest.raises(ConfigError) as err:
        check_scenario(scn, "covered.toml")
    msg = str(err.value)
    assert "covered.toml: object.position_m / object.rpy_deg: at the task's start pose the arm hides landmarks" in msg
    assert "[0, 2]" in msg and "7 of 8" in msg


def test_orientation_choice_uses_the_prior_and_refuses_what_no_rigid_pose_explains():
    # without rendering: exact projections of a plate turned by 0…270° about its normal and tilted
    sc = Scene(Backdrop(), 0)
    try:
        for yaw in (0.0, 90.0, 180.0, 270.0):
            sc.pose(12.0, -8.0, yaw)
            _, _, R_true = sc.world.object_pose()
            uv = sc.true.project_true(sc.faces() - sc.top * R_true[:, 2])  # the landmarks' own centres
            task = _estimation_task(sc, R_true)
            chosen = task._choose_orientation(uv[TWIN], uv)  # the wrong twin offered first
            np.testing.assert_array_equal(chosen, uv)
            # a prior 10° off still picks the right one; one 180° off picks the twin, as it must
            R_near = Rotation.from_euler("z", 10.0, degrees=True).as_matrix() @ R_true
            np.testing.assert_array_equal(_estimation_task(sc, R_near)._choose_orientation(uv[TWIN], uv), uv)
            R_flip = R_true @ np.diag([-1.0, -1.0, 1.0])
            np.testing.assert_array_equal(_estimation_task(sc, R_flip)._choose_orientation(uv[TWIN], uv), uv[TWIN])
        # a wrong association (two landmarks swapped) fits no rigid pose: refused (the frame then counts as an
        # init failure and the next one is tried)
        bad = uv.copy()
        bad[[0, 5]] = bad[[5, 0]]
        assert task._choose_orientation(bad) is None
        assert task._choose_orientation(bad, uv) is uv
    finally:
        sc.close()
