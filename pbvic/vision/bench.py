"""Synthetic landmark frames with known sub-pixel centres, and the per-frame detection benchmark.

:func:`render_disks` draws anti-aliased dark disks by supersampling: each pixel is the area average of
``ss×ss`` samples, in the OpenCV pixel-index convention (the pixel ``(r, c)`` covers
``[c−½, c+½] × [r−½, r+½]``), so the true centre of every disk is known exactly.
"""

from __future__ import annotations

import gc
import math
import time

import numpy as np

from pbvic.vision.landmarks import LandmarkDetector, order_two_rectangles
from pbvic.stats import percentiles

__all__ = ["render_disks", "paper_pattern_pixels", "bench_landmarks", "bench_first_frame", "first_frame_scene"]


def render_disks(
    shape=(480, 640),
    centres=(),
    diameter_px: float = 10.0,
    surface: float = 200.0,
    dot: float = 40.0,
    gradient: float = 0.2,
    noise_sigma: float = 2.0,
    ss: int = 8,
    rng: np.random.Generator | None = None,
    extra=None,
) -> np.ndarray:
    """uint8 grey image of dark disks on a lit surface.

    Illumination falls linearly by ``gradient`` (fraction) from left to right and is multiplied into both
    the surface and the dot albedo (``surface``, ``dot`` grey levels at full light), like a rendered scene.
    ``centres`` (K×2, (u, v)) may carry a third column with a per-disk diameter. ``extra`` is a callable
    ``(X, Y) -> coverage in [0, 1]`` on supersample coordinates for other dark shapes (drawn at ``dot``),
    evaluated over the whole frame, so use it sparingly in tests.
    """
    H, W = shape
    cov = np.zeros((H, W))
    cen = np.asarray(centres, dtype=float).reshape(-1, np.shape(centres)[1] if len(centres) else 2)
    off = (np.arange(ss) + 0.5) / ss - 0.5
    for row in cen:
        u, v = row[0], row[1]
        d = row[2] if len(row) > 2 else diameter_px
        r = 0.5 * d
        c0, c1 = int(math.floor(u - r - 1)), int(math.ceil(u + r + 1))
        r0, r1 = int(math.floor(v - r - 1)), int(math.ceil(v + r + 1))
        c0, r0, c1, r1 = max(c0, 0), max(r0, 0), min(c1, W - 1), min(r1, H - 1)
        if c1 < c0 or r1 < r0:
            continue
        xs = (np.arange(c0, c1 + 1)[:, None] + off[None, :]).ravel()
        ys = (np.arange(r0, r1 + 1)[:, None] + off[None, :]).ravel()
        inside = ((xs[None, :] - u) ** 2 + (ys[:, None] - v) ** 2) <= r * r
        frac = inside.reshape(r1 - r0 + 1, ss, c1 - c0 + 1, ss).mean(axis=(1, 3))
        cov[r0 : r1 + 1, c0 : c1 + 1] = np.maximum(cov[r0 : r1 + 1, c0 : c1 + 1], frac)
    if extra is not None:
        xs = (np.arange(W)[:, None] + off[None, :]).ravel()
        ys = (np.arange(H)[:, None] + off[None, :]).ravel()
        # row by row keeps the supersampled array small
        for r in range(H):
            X, Y = np.meshgrid(xs, ys[r * ss : (r + 1) * ss])
            frac = np.asarray(extra(X, Y), dtype=float).reshape(ss, W, ss).mean(axis=(0, 2))
            cov[r] = np.maximum(cov[r], frac)
    light = 1.0 - gradient * (np.arange(W) / max(W - 1, 1))
    img = light[None, :] * (surface * (1.0 - cov) + dot * cov)
    if noise_sigma > 0:
        rng = rng if rng is not None else np.random.default_rng(0)
        img = img + rng.normal(0.0, noise_sigma, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def paper_pattern_pixels(f: float = 579.4, distance_m: float = 1.2, tilt_rad: float = 0.35, yaw_rad: float = 0.3,
                         shift_px=(0.0, 0.0), shape=(480, 640)) -> np.ndarray:
    """Pixel centres (8×2, OpenCV convention) of the paper's landmarks seen from the front by a pinhole
    camera at ``distance_m``, the plate tilted about x and yawed about its normal (sub-pixel positions)."""
    from pbvic.objects import PAPER_LANDMARKS_O
    from pbvic.spatial import rot_exp

    H, W = shape
    # camera looks at the plate from +z_o: x_c = x_o, y_c = −y_o, z_c = −z_o, then tilt and yaw
    R_co = rot_exp([tilt_rad, 0.0, 0.0]) @ np.diag([1.0, -1.0, -1.0]) @ rot_exp([0.0, 0.0, yaw_rad])
    p = PAPER_LANDMARKS_O @ R_co.T + np.array([0.0, 0.0, distance_m])
    u = f * p[:, 0] / p[:, 2] + (W / 2 - 0.5) + shift_px[0]
    v = f * p[:, 1] / p[:, 2] + (H / 2 - 0.5) + shift_px[1]
    return np.c_[u, v]


def bench_landmarks(reps: int = 2000, warmup: int = 100, seed: int = 0) -> dict:
    """Per-frame tracking path on a 640×480 frame with 8 landmarks and predictions 1–2 px off.

    Returns ``{"p50": ms, "p99": ms, "mean_err_px": ..., "max_err_px": ...}``; GC is disabled in the loop.
    """
    if reps < 1 or warmup < 0:
        raise ValueError(f"reps >= 1 and warmup >= 0 expected, got {reps}, {warmup}")
    rng = np.random.default_rng(seed)
    truth = paper_pattern_pixels(shift_px=(0.37, -0.21))
    img = render_disks(centres=truth, rng=rng)
    pred = truth + rng.uniform(-2.0, 2.0, truth.shape)
    det = LandmarkDetector()
    for _ in range(warmup):
        det.track(img, pred)
    times = np.empty(reps)
    gc_was = gc.isenabled()
    gc.disable()
    try:
        for i in range(reps):
            t0 = time.perf_counter_ns()
            out = det.track(img, pred)
            times[i] = time.perf_counter_ns() - t0
    finally:
        if gc_was:
            gc.enable()
    err = np.linalg.norm(out.points - truth, axis=1)
    return {
        **percentiles(times, scale=1e-6, with_n=False),
        "mean_err_px": float(np.nanmean(err)),
        "max_err_px": float(np.nanmax(err)),
        "found": out.n_found,
    }


def first_frame_scene(seed: int = 0):
    """A 640×480 first frame as the rendered camera shows it: the 8 dots on a lit plate that a dark
    background encloses (the dots are holes of a hole), the tool's sphere as a ninth dark disk between
    the rectangles. Returns ``(image, true centres 8×2)``."""
    import cv2

    rng = np.random.default_rng(seed)
    truth = paper_pattern_pixels(shift_px=(0.37, -0.21))
    sphere = truth.mean(axis=0) + np.array([2.0, -20.0])
    img = render_disks(centres=np.r_[np.c_[truth, np.full(8, 10.0)], [[*sphere, 9.0]]], rng=rng)
    c = truth.mean(axis=0)
    plate = cv2.convexHull(truth.astype(np.float32)).reshape(-1, 2)
    plate = c + (plate - c) * 1.4
    mask = np.zeros(img.shape, np.uint8)
    cv2.fillPoly(mask, [np.round(plate).astype(np.int32)], 1)
    img[mask == 0] = 12
    return img, truth


def bench_first_frame(reps: int = 300, warmup: int = 20, seed: int = 0) -> dict:
    """The first-frame path on :func:`first_frame_scene`: full-frame detection (``detect_blobs``) and
    the pattern's association (``order_two_rectangles``). Returns ``{"p50", "p99"}`` of the whole path
    [ms], ``detect_p50`` / ``detect_p99`` of the detection alone, and the blobs and landmarks found."""
    if reps < 1 or warmup < 0:
        raise ValueError(f"reps >= 1 and warmup >= 0 expected, got {reps}, {warmup}")
    img, truth = first_frame_scene(seed)
    det = LandmarkDetector()
    for _ in range(warmup):
        order_two_rectangles(det.detect_blobs(img).points)
    t_det = np.empty(reps)
    t_all = np.empty(reps)
    gc_was = gc.isenabled()
    gc.disable()
    try:
        for i in range(reps):
            t0 = time.perf_counter_ns()
            blobs = det.detect_blobs(img)
            t1 = time.perf_counter_ns()
            order = order_two_rectangles(blobs.points)
            t_all[i] = time.perf_counter_ns() - t0
            t_det[i] = t1 - t0
    finally:
        if gc_was:
            gc.enable()
    return {
        **percentiles(t_all, scale=1e-6, with_n=False),
        **percentiles(t_det, scale=1e-6, prefix="detect_", with_n=False),
        "blobs": len(blobs),
        "found": order.n_found,
    }


if __name__ == "__main__":  # pragma: no cover
    import json

    print(json.dumps(bench_landmarks(reps=300, warmup=20)))
