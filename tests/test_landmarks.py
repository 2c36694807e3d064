"""Landmark detection on synthetic frames with known sub-pixel centres (pbvic/vision/landmarks.py)."""

from __future__ import annotations

import numpy as np
import pytest

from pbvic.objects import PAPER_LANDMARKS_O
from pbvic.vision.bench import paper_pattern_pixels, render_disks
from pbvic.vision.landmarks import (
    DetectorParams,
    LandmarkDetector,
    match_to_predictions,
    order_by_homography,
    order_two_rectangles,
    to_gray,
)

TWIN = np.array([int(np.argmin(np.sum((PAPER_LANDMARKS_O + m) ** 2, axis=1))) for m in PAPER_LANDMARKS_O])


def _scene(seed: int, noise: float = 2.0, **kw):
    rng = np.random.default_rng(seed)
    truth = paper_pattern_pixels(
        shift_px=tuple(rng.uniform(-40, 40, 2)), yaw_rad=rng.uniform(-np.pi, np.pi), tilt_rad=rng.uniform(0, 0.6)
    )
    img = render_disks(centres=truth, rng=rng, noise_sigma=noise, **kw)
    return truth, img, rng


def _bar(p0, p1, half_w):
    """Coverage function of a thick segment (an arm or the stick) for render_disks(extra=...)."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    d = p1 - p0
    L = np.linalg.norm(d)
    d /= L

    def cov(X, Y):
        dx, dy = X - p0[0], Y - p0[1]
        along = dx * d[0] + dy * d[1]
        across = dx * d[1] - dy * d[0]
        return (np.abs(across) <= half_w) & (along >= 0) & (along <= L)

    return cov


def _seg_dist(pts, p0, p1):
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    d = p1 - p0
    t = np.clip(((pts - p0) @ d) / (d @ d), 0, 1)
    return np.linalg.norm(pts - (p0 + t[:, None] * d), axis=1)


@pytest.fixture(scope="module")
def det():
    return LandmarkDetector()


# --- accuracy -----------------------------------------------------------------------------------------


def test_subpixel_accuracy_with_noise_and_gradient(det):
    errs = []
    for seed in range(12):
        truth, img, rng = _scene(seed, noise=2.5)
        out = det.track(img, truth + rng.uniform(-2, 2, truth.shape))
        assert out.n_found == 8, seed
        errs.append(np.linalg.norm(out.points - truth, axis=1))
    e = np.concatenate(errs)
    print(f"centroid error: mean {e.mean():.4f} px, max {e.max():.4f} px over {e.size} landmarks")
    assert e.mean() <= 0.2
    assert e.max() <= 0.2  # the brief's mean bound holds for every single landmark here


def test_centroid_is_unbiased_without_noise(det):
    # a biased estimator (binary moments, clipped weights, constant background under a gradient)
    # would show a systematic offset here
    d = []
    for seed in range(8):
        truth, img, _ = _scene(100 + seed, noise=0.0, gradient=0.4)
        out = det.track(img, truth)
        d.append(out.points - truth)
    d = np.concatenate(d)
    assert np.abs(d).max() < 0.05
    assert np.abs(d.mean(axis=0)).max() < 0.01


def test_quality_info(det):
    truth, img, _ = _scene(3)
    out = det.track(img, truth)
    assert np.all(np.abs(out.area - np.pi * 5.0**2) < 6)  # pixels below the half level of a 10 px disk
    assert np.all(out.ellipticity > 0.95) and np.all(out.ellipticity <= 1.0)
    assert np.all(out.contrast > 100)
    assert np.all(out.distance_px < 1e-1)


def test_color_input_matches_gray(det):
    truth, img, _ = _scene(4)
    bgr = np.dstack([img, img, img])
    a = det.track(img, truth).points
    b = det.track(bgr, truth).points
    c = LandmarkDetector(color_order="rgb").track(bgr[:, :, ::-1].copy(), truth).points
    np.testing.assert_allclose(a, b, atol=1e-12)
    np.testing.assert_allclose(a, c, atol=1e-12)


# --- robustness ---------------------------------------------------------------------------------------


def test_arm_like_blob_next_to_the_dots_is_rejected(det):
    truth, _, rng = _scene(5)
    # a 36 px thick bar crossing the frame through the gap between the two rectangles, 4+ px from any dot
    c = truth.mean(axis=0)
    axis = truth[[4, 5]].mean(axis=0) - truth[[2, 3]].mean(axis=0)  # across the gap
    nrm = np.array([-axis[1], axis[0]]) / np.linalg.norm(axis)
    p0, p1 = c - 400 * nrm, c + 400 * nrm
    gap = _seg_dist(truth, p0, p1).min() - 18 - 5
    assert gap >= 4, "test geometry: the bar must not touch a dot"
    img = render_disks(centres=truth, rng=rng, extra=_bar(p0, p1, 18), ss=4)
    blobs = det.detect_blobs(img)
    assert len(blobs) == 8  # the arm fails the area and shape tests
    out = det.track(img, truth + 2.0)
    assert out.n_found == 8
    assert np.linalg.norm(out.points - truth, axis=1).max() < 0.2
    np.testing.assert_allclose(det.track(img, truth + 2.0, roi=False).points, out.points, atol=0.02)


def test_arm_touching_a_dot_loses_only_that_dot(det):
    truth, _, rng = _scene(6)
    far = truth[0] + 300 * (truth[0] - truth.mean(axis=0)) / np.linalg.norm(truth[0] - truth.mean(axis=0))
    p0, p1 = truth[0], far  # the stick's end lies on landmark 0
    others = _seg_dist(np.delete(truth, 0, axis=0), p0, p1).min()
    assert others > 8 + 5 + 4, "test geometry"
    img = render_disks(centres=truth, rng=rng, extra=_bar(p0, p1, 8), ss=4)
    for roi in (True, False):
        out = det.track(img, truth + 1.0, roi=roi)
        assert np.isnan(out.points[0]).all()  # merged with the stick: not a dot, never a wrong point
        assert np.isnan(out.area[0]) and np.isnan(out.ellipticity[0])
        assert np.linalg.norm(out.points[1:] - truth[1:], axis=1).max() < 0.2


def test_extra_small_blob_far_from_predictions(det):
    truth, _, rng = _scene(7)
    spot = np.array([[40.0, 40.0, 8.0]])
    img = render_disks(centres=np.r_[np.c_[truth, np.full(8, 10.0)], spot], rng=rng)
    assert len(det.detect_blobs(img)) == 9  # it is dot-like: only the gate can reject it
    for roi in (True, False):
        out = det.track(img, truth + 1.5, roi=roi)
        assert out.n_found == 8
        assert np.linalg.norm(out.points - truth, axis=1).max() < 0.2


def test_two_missing_landmarks_give_nan_rows(det):
    truth, _, rng = _scene(8)
    img = render_disks(centres=np.delete(truth, [2, 6], axis=0), rng=rng)
    out = det.track(img, truth)
    assert np.isnan(out.points[[2, 6]]).all()
    assert np.isnan(out.distance_px[[2, 6]]).all()
    keep = [0, 1, 3, 4, 5, 7]
    assert np.linalg.norm(out.points[keep] - truth[keep], axis=1).max() < 0.2
    assert out.n_found == 6 and list(np.nonzero(~out.found)[0]) == [2, 6]


def test_prediction_offsets_of_several_pixels_still_match(det):
    truth, img, rng = _scene(9)
    ang = rng.uniform(0, 2 * np.pi, 8)
    off = 6.0 * np.c_[np.cos(ang), np.sin(ang)]
    for roi in (True, False):
        out = det.track(img, truth + off, roi=roi)
        assert out.n_found == 8
        np.testing.assert_allclose(out.distance_px, 6.0, atol=0.2)
        assert np.linalg.norm(out.points - truth, axis=1).max() < 0.2


def test_gate_rejects_wrong_predictions(det):
    truth, _, rng = _scene(10)
    img = render_disks(centres=np.delete(truth, 3, axis=0), rng=rng)  # landmark 3 occluded
    pred = truth.copy()
    # landmark 3's prediction swapped onto landmark 2's dot: 2 keeps its own dot, 3 must not steal it
    pred[3] = truth[2] + [1.0, 0.5]
    out = det.track(img, pred)
    assert np.isnan(out.points[3]).all()
    assert np.linalg.norm(out.points[2] - truth[2]) < 0.2
    # a prediction 12 px off (beyond the 8 px gate) is not matched
    pred = truth.copy()
    pred[5] += [12.0, 0.0]
    out = det.track(render_disks(centres=truth, rng=rng), pred)
    assert np.isnan(out.points[5]).all() and out.n_found == 7
    # the 180°-flipped pattern shifted by half the dot spacing: no blob in any gate
    far = truth[TWIN] + 0.5 * (truth[1] - truth[0])
    out = det.track(render_disks(centres=truth, rng=rng), far)
    assert out.n_found == 0


def test_mahalanobis_gate(det):
    truth, img, _ = _scene(11)
    d = np.array([1.0, 0.0])
    pred = truth + 4.0 * d  # 4 px off along u, inside the 8 px pixel gate
    assert det.track(img, pred).n_found == 8
    tight_u = np.diag([0.5, 25.0])  # σ_u 0.7 px: a 4 px u offset is d² = 32 > 9.21
    loose_u = np.diag([25.0, 0.5])
    assert det.track(img, pred, cov=tight_u).n_found == 0
    assert det.track(img, pred, cov=loose_u).n_found == 8
    per_point = np.stack([tight_u if k % 2 else loose_u for k in range(8)])
    out = det.track(img, pred, cov=per_point)
    assert list(np.nonzero(out.found)[0]) == [0, 2, 4, 6]


def test_match_is_one_to_one_and_cheapest_first():
    cand = np.array([[0.0, 0.0], [10.0, 0.0]])
    pred = np.array([[1.0, 0.0], [0.5, 0.0], [9.0, 0.0]])
    idx, dist = match_to_predictions(cand, pred, gate_px=3.0)
    assert list(idx) == [-1, 0, 1]
    np.testing.assert_allclose(dist[1:], [0.5, 1.0])
    idx, _ = match_to_predictions(np.zeros((0, 2)), pred, gate_px=3.0)
    assert list(idx) == [-1, -1, -1]


def test_blank_frame_finds_nothing(det):
    img = render_disks(centres=np.zeros((0, 2)))
    assert len(det.detect_blobs(img)) == 0
    for roi in (True, False):
        out = det.track(img, paper_pattern_pixels(), roi=roi)
        assert out.n_found == 0 and np.isnan(out.points).all()


def test_landmark_cut_by_image_border_is_nan(det):
    truth, _, rng = _scene(12)
    truth = truth.copy()
    truth[0] = [2.0, 200.3]  # half outside the frame
    img = render_disks(centres=truth, rng=rng)
    out = det.track(img, truth)
    assert np.isnan(out.points[0]).all()
    assert np.linalg.norm(out.points[1:] - truth[1:], axis=1).max() < 0.2


def test_roi_mode_equals_full_mode(det):
    for seed in range(6):
        truth, img, rng = _scene(20 + seed, noise=3.0)
        pred = truth + rng.uniform(-4, 4, truth.shape)
        a = det.track(img, pred, roi=True)
        b = det.track(img, pred, roi=False)
        np.testing.assert_array_equal(a.found, b.found)
        np.testing.assert_allclose(a.points, b.points, atol=0.02)


def test_configurable_landmark_count():
    truth, img, _ = _scene(13)
    det4 = LandmarkDetector(DetectorParams(n_landmarks=4))
    out = det4.track(img, truth[:4])
    assert out.points.shape == (4, 2) and out.n_found == 4
    with pytest.raises(ValueError, match="shape"):
        det4.track(img, truth)


# --- first frame: blobs and pattern ordering -------------------------------------------------------------


def test_first_frame_blobs_sorted(det):
    truth, img, _ = _scene(14)
    b = det.detect_blobs(img)
    assert len(b) == 8
    assert np.all(np.diff(b.points[:, 1]) >= 0)  # sorted by v
    # every blob is one of the landmarks
    d = np.linalg.norm(b.points[:, None] - truth[None], axis=2).min(axis=1)
    assert d.max() < 0.2


@pytest.mark.parametrize("seed", [15, 16, 17, 18])
def test_order_two_rectangles_up_to_180_degrees(det, seed):
    truth, img, _ = _scene(seed)
    b = det.detect_blobs(img)
    res = order_two_rectangles(b.points)
    e_id = np.linalg.norm(res.points - truth, axis=1).max()
    e_tw = np.linalg.norm(res.points - truth[TWIN], axis=1).max()
    assert min(e_id, e_tw) < 0.2
    # the alternative is the other 180° solution
    np.testing.assert_allclose(res.alternative, res.points[TWIN])
    # canonical choice: object +x points toward increasing u
    assert res.points[6, 0] > res.points[0, 0]
    assert res.rms_px < 0.5


@pytest.mark.parametrize("hide_corner", [False, True])
def test_order_two_rectangles_with_an_extra_blob(det, hide_corner):
    truth, _, rng = _scene(19)
    if hide_corner:  # beyond corner 0 on the diagonal: corner 0 is no longer a hull vertex
        c = truth.mean(axis=0)
        extra = truth[0] + 30.0 * (truth[0] - c) / np.linalg.norm(truth[0] - c)
    else:
        extra = np.array([600.0, 30.0])
    img = render_disks(centres=np.r_[np.c_[truth, np.full(8, 10.0)], [[*extra, 10.0]]], rng=rng)
    b = det.detect_blobs(img)
    assert len(b) == 9
    res = order_two_rectangles(b.points)
    e = min(np.linalg.norm(res.points - t, axis=1).max() for t in (truth, truth[TWIN]))
    assert e < 0.2
    with pytest.raises(ValueError, match="at least"):
        order_two_rectangles(b.points[:6])  # one landmark may be missing, not two


def test_order_by_homography(det):
    import cv2

    truth, img, _ = _scene(21)
    b = det.detect_blobs(img)
    H, _ = cv2.findHomography(PAPER_LANDMARKS_O[:, :2], truth)
    H_approx = H @ np.array([[1.0, 0.0, 0.004], [0.0, 1.0, -0.003], [0.0, 0.0, 1.0]])  # ~1–2 px off
    out = order_by_homography(b.points, H_approx)
    assert np.linalg.norm(out - truth, axis=1).max() < 0.2
    out = order_by_homography(b.points[:6], H_approx)  # missing blobs → NaN rows
    assert np.isnan(out).any(axis=1).sum() == 2


# --- what surrounds the plate ------------------------------------------------------------------------------


def _plate(img, truth, margin_px, outside):
    """``img`` with everything outside a plate around the pattern (its hull grown by ``margin_px``) set
    to the grey level ``outside``: the surround the rendered camera shows around the landmark plate."""
    import cv2

    c = truth.mean(axis=0)
    hull = cv2.convexHull(truth.astype(np.float32)).reshape(-1, 2)
    return _outside(img, c + (hull - c) * (1.0 + margin_px / np.linalg.norm(hull - c, axis=1))[:, None], outside)


def _outside(img, polygon, level):
    import cv2

    mask = np.zeros(img.shape, np.uint8)
    cv2.fillPoly(mask, [np.round(np.asarray(polygon) * 16).astype(np.int32)], 1, lineType=cv2.LINE_AA, shift=4)
    out = img.copy()
    out[mask == 0] = level
    return out


@pytest.mark.parametrize("outside", [15, 120, 250])  # darker than the dots' surround, between, brighter
@pytest.mark.parametrize("seed", [40, 41, 42])
def test_dots_are_found_whatever_surrounds_the_plate(det, outside, seed):
    # a dark surround makes the plate a hole in it and the dots holes of that hole: the blobs are taken at
    # every nesting level (external contours alone returned none of them)
    truth, img, _ = _scene(seed)
    img = _plate(img, truth, 45.0, outside)
    for b in (det.detect_blobs(img), det.track(img, truth + 1.0, roi=False), det.track(img, truth + 1.0)):
        pts = b.points
        d = np.linalg.norm(pts[None] - truth[:, None], axis=2).min(axis=1)
        assert d.max() < 0.2, (outside, d)


def test_dots_are_found_on_a_plate_cut_by_the_image_border(det):
    truth = paper_pattern_pixels(yaw_rad=0.0, tilt_rad=0.3, f=1100.0, distance_m=1.2)
    rng = np.random.default_rng(43)
    assert truth[:, 0].min() > 20 and truth[:, 0].max() < 620, "test geometry: dots inside the frame"
    # the plate's far edge slants across the top of the frame; left, right and bottom are beyond the borders
    img = _outside(render_disks(centres=truth, diameter_px=20.0, rng=rng), [(-50, 60), (690, 110), (690, 530), (-50, 530)], 10)
    assert img[:, 0].max() > 150 and img[:, -1].max() > 150, "test geometry: the plate crosses the borders"
    det20 = LandmarkDetector(DetectorParams(dot_diameter_px=20.0))
    b = det20.detect_blobs(img)
    assert len(b) == 8
    assert np.linalg.norm(b.points[None] - truth[:, None], axis=2).min(axis=1).max() < 0.2


# --- first frame with a landmark missing --------------------------------------------------------------------


def _check_order(res, truth, missing=()):
    e = [np.linalg.norm(res.points - t, axis=1) for t in (truth, truth[TWIN])]
    k = int(np.argmin([np.nanmax(x) for x in e]))
    assert np.nanmax(e[k]) < 0.2, e[k]
    hidden = [TWIN[m] if k else m for m in missing]
    assert sorted(np.flatnonzero(res.index < 0).tolist()) == sorted(hidden)
    np.testing.assert_array_equal(res.index[TWIN], res.alternative_index)


@pytest.mark.parametrize("missing", range(8))
def test_order_two_rectangles_with_one_landmark_missing_and_an_extra_blob(det, missing):
    # a landmark hidden by the tool and the tool's sphere as a blob: a normal first frame
    truth, _, rng = _scene(50 + missing)
    extra = truth.mean(axis=0) + np.array([3.0, -25.0])
    cen = np.r_[np.c_[np.delete(truth, missing, axis=0), np.full(7, 10.0)], [[*extra, 9.0]]]
    b = det.detect_blobs(render_disks(centres=cen, rng=rng))
    assert len(b) == 8
    res = order_two_rectangles(b.points)
    assert res.n_found == 7 and res.rms_px < 0.3
    _check_order(res, truth, [missing])


def test_two_landmarks_missing_is_not_a_first_frame(det):
    truth, _, rng = _scene(60)
    b = det.detect_blobs(render_disks(centres=np.delete(truth, [1, 6], axis=0), rng=rng))
    with pytest.raises(ValueError, match="at least 7"):
        order_two_rectangles(b.points)
    with pytest.raises(ValueError, match="explains 8"):
        order_two_rectangles(np.r_[b.points, [[30.0, 30.0], [600.0, 400.0]]], min_points=8)


def test_a_dot_partly_hidden_is_dropped_by_the_pattern_fit(det):
    # a light bar (the stick) over the right half of landmark 3: the rest of the dot is a blob whose
    # centroid is ~2 px off; no homography puts it with the others, so the fit drops it rather than use it
    truth, img, _ = _scene(61)
    u, v = np.round(truth[3]).astype(int)
    img = img.copy()
    img[v - 8 : v + 9, u + 1 : u + 7] = 200
    b = det.detect_blobs(img)
    d = np.linalg.norm(b.points - truth[3], axis=1).min()
    assert 0.8 < d < 5.0, "test geometry: the cut dot is a biased blob"
    res = order_two_rectangles(b.points)
    _check_order(res, truth, [3])
    # with a tolerance above its offset the fit keeps it
    loose = order_two_rectangles(b.points, max_residual_px=10.0)
    assert loose.n_found == 8


# --- bad input ------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "image",
    [
        np.zeros((480, 640), dtype=np.float32),
        np.zeros((480, 640), dtype=np.uint16),
        np.zeros((0, 0), dtype=np.uint8),
        np.zeros((480,), dtype=np.uint8),
        np.zeros((480, 640, 2), dtype=np.uint8),
        np.zeros((2, 480, 640, 3), dtype=np.uint8),
        np.zeros((4, 4), dtype=np.uint8),
        [[0, 1], [2, 3]],
    ],
)
def test_bad_images_raise(det, image):
    pred = paper_pattern_pixels()
    with pytest.raises(ValueError, match="image"):
        det.track(image, pred)
    with pytest.raises(ValueError, match="image"):
        det.detect_blobs(image)


def test_bad_predictions_raise(det):
    truth, img, _ = _scene(22)
    bad = truth.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="finite"):
        det.track(img, bad)
    bad[3, 1] = np.inf
    with pytest.raises(ValueError, match="finite"):
        det.track(img, bad)
    with pytest.raises(ValueError, match="shape"):
        det.track(img, truth[:, :1])
    with pytest.raises(ValueError, match="shape"):
        det.track(img, truth.ravel())
    with pytest.raises(ValueError, match="cov"):
        det.track(img, truth, cov=np.diag([1.0, -1.0]))
    with pytest.raises(ValueError, match="cov"):
        det.track(img, truth, cov=np.array([[1.0, 0.5], [0.0, 1.0]]))
    with pytest.raises(ValueError, match="cov"):
        det.track(img, truth, cov=np.eye(3))
    with pytest.raises(ValueError, match="cov"):
        det.track(img, truth, cov=np.full((2, 2), np.nan))


def test_bad_parameters_raise():
    with pytest.raises(ValueError, match="n_landmarks"):
        DetectorParams(n_landmarks=0)
    with pytest.raises(ValueError, match="gate_px"):
        DetectorParams(gate_px=float("nan"))
    with pytest.raises(ValueError, match="area"):
        DetectorParams(min_area_px=100.0, max_area_px=50.0)
    with pytest.raises(ValueError, match="color_order"):
        LandmarkDetector(color_order="yuv")
    with pytest.raises(ValueError, match="gate_px"):
        match_to_predictions(np.zeros((1, 2)), np.zeros((1, 2)), gate_px=0.0)
    with pytest.raises(ValueError, match="H"):
        order_by_homography(np.zeros((8, 2)), np.eye(2))
    for name in ("min_axis_ratio", "min_ellipticity"):
        with pytest.raises(ValueError, match=name):
            DetectorParams(**{name: 1.5})
    pts = paper_pattern_pixels()
    for bad in (3, 9, 7.0):
        with pytest.raises(ValueError, match="min_points"):
            order_two_rectangles(pts, min_points=bad)
    with pytest.raises(ValueError, match="max_residual_px"):
        order_two_rectangles(pts, max_residual_px=0.0)
    with pytest.raises(ValueError, match="image"):
        to_gray(np.zeros((10, 10), dtype=bool))


def test_first_frame_benchmark_scene_is_the_issue_7_case():
    # the benchmark's frame: a dark surround encloses the plate, the tool's sphere is a ninth blob
    from pbvic.vision.bench import bench_first_frame, first_frame_scene

    img, truth = first_frame_scene()
    assert img[0, 0] < 20 and np.median(img) < 20  # the surround is darker than the dots' surface
    r = bench_first_frame(reps=3, warmup=1)  # no timing assertions: shared machine
    assert r["blobs"] == 9 and r["found"] == 8 and r["p50"] >= r["detect_p50"] > 0.0
    with pytest.raises(ValueError, match="reps"):
        bench_first_frame(reps=0)
