"""Landmark detection: dark disks on a lighter surface, sub-pixel centroids, gated correspondence.

Pixel convention: OpenCV pixel indices, i.e. the centre of pixel ``(row r, column c)`` is ``(u, v) = (c, r)``.
Output points are ``N×2`` arrays of ``(u, v)`` in landmark order, ``NaN`` rows for landmarks not found.

Pipeline (DESIGN.md "MuJoCo facts"; MATH.md §2.1, §2.4):

1. **Threshold at the half level** between the local light level (surface) and the dark level. Otsu was
   rejected: 8 dots of ~10 px cover ~0.2 % of a 640×480 frame, so Otsu's between-class variance is
   dominated by the background's own spread (an illumination gradient, the arm) and its threshold lands
   inside the background histogram. The half level puts the binary edge on the 50 % coverage line of the
   anti-aliased rim, so the blob area tracks the true disk area whatever the contrast. Full-frame mode uses
   a per-pixel light level (max-filtered 1/8 downsample), ROI mode the median of each window.
2. **Contours** (external only) with **area** and **circularity** (4πA/P²) filters; blobs cut by the image
   or ROI border are dropped (they are partial dots or pieces of the arm).
3. **Intensity-weighted centroid**: weights ``background − intensity`` over a disk of radius ``r + 1.5`` px
   around the blob, where the background is a plane fitted to the surrounding ring (so an illumination
   gradient adds no ramp to the weights). Negative weights are kept: clipping noise at 0 would bias the
   estimate toward the mask centre. The mask is centred on an integer pixel and re-centred once, so the
   result depends on the pixels only, not on which threshold found the blob (ROI and full modes agree).
4. **Correspondence** by nearest predicted point inside a gate (pixel radius, and optionally the
   Mahalanobis distance for a 2×2 covariance per predicted point), one-to-one, cheapest pairs first.

The two-rectangle pattern is 180°-symmetric: from one image the association is defined only up to that
rotation (MATH §2.1). :func:`order_two_rectangles` returns both candidates; tracking resolves it afterwards.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from pbvic.objects import PAPER_LANDMARKS_O

__all__ = [
    "DetectorParams",
    "Blobs",
    "Detections",
    "LandmarkDetector",
    "to_gray",
    "match_to_predictions",
    "order_by_homography",
    "order_two_rectangles",
    "PatternOrder",
    "CHI2_2DOF_99",
]

CHI2_2DOF_99 = 9.21  # MATH §5.4, one image point


@dataclass(frozen=True)
class DetectorParams:
    """Settings of :class:`LandmarkDetector`. Areas are contour (polygon) areas in px²."""

    n_landmarks: int = 8
    dot_diameter_px: float = 10.0  # expected apparent diameter; sets the default area bounds
    min_area_px: float | None = None  # default 0.2·π(d/2)²
    max_area_px: float | None = None  # default 4·π(d/2)²
    min_circularity: float = 0.6  # a 10 px digital disk scores ~0.85; a 2:1 ellipse ~0.8
    min_contrast: float = 10.0  # grey levels between surface and threshold-free dot depth
    gate_px: float = 8.0  # correspondence gate radius
    chi2_gate: float = CHI2_2DOF_99  # Mahalanobis gate when covariances are given
    roi_half_px: int | None = None  # default ceil(gate + d + 3): a dot inside the gate is never cut

    def __post_init__(self) -> None:
        if not (isinstance(self.n_landmarks, (int, np.integer)) and self.n_landmarks >= 1):
            raise ValueError(f"n_landmarks: expected a positive integer, got {self.n_landmarks!r}")
        for name in ("dot_diameter_px", "gate_px", "chi2_gate"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: expected a positive finite number, got {v!r}")
        if not (0.0 <= self.min_circularity <= 1.0):
            raise ValueError(f"min_circularity: expected a value in [0, 1], got {self.min_circularity!r}")
        if not (math.isfinite(self.min_contrast) and self.min_contrast >= 0):
            raise ValueError(f"min_contrast: expected a finite number >= 0, got {self.min_contrast!r}")
        lo, hi = self.area_bounds
        if not (0 < lo < hi):
            raise ValueError(f"area bounds: expected 0 < min_area_px < max_area_px, got {lo}, {hi}")
        if self.roi_half_px is not None and not (int(self.roi_half_px) == self.roi_half_px and self.roi_half_px >= 4):
            raise ValueError(f"roi_half_px: expected an integer >= 4, got {self.roi_half_px!r}")

    @property
    def area_bounds(self) -> tuple[float, float]:
        a = math.pi * (0.5 * self.dot_diameter_px) ** 2
        lo = 0.2 * a if self.min_area_px is None else float(self.min_area_px)
        hi = 4.0 * a if self.max_area_px is None else float(self.max_area_px)
        return lo, hi

    @property
    def roi_half(self) -> int:
        if self.roi_half_px is not None:
            return int(self.roi_half_px)
        return int(math.ceil(self.gate_px + self.dot_diameter_px + 3.0))


@dataclass(frozen=True)
class Blobs:
    """Accepted blobs of a frame without prediction, sorted by ``(v, u)`` (row-major, top-left first)."""

    points: np.ndarray  # M×2 (u, v), sub-pixel
    area: np.ndarray  # M, contour area [px²]
    circularity: np.ndarray  # M, 4πA/P²
    contrast: np.ndarray  # M, background − darkest level [grey levels]

    def __len__(self) -> int:
        return int(self.points.shape[0])


@dataclass(frozen=True)
class Detections:
    """Landmarks in landmark order. Rows of landmarks not found are ``NaN`` (points, area, circularity,
    contrast, distance)."""

    points: np.ndarray  # N×2 (u, v)
    area: np.ndarray  # N
    circularity: np.ndarray  # N
    contrast: np.ndarray  # N
    distance_px: np.ndarray  # N, distance to the predicted point

    @property
    def found(self) -> np.ndarray:
        return np.isfinite(self.points[:, 0])

    @property
    def n_found(self) -> int:
        return int(np.count_nonzero(self.found))


# --- input checks ---------------------------------------------------------------------------------------


def to_gray(image, color_order: str = "bgr") -> np.ndarray:
    """Validate a uint8 image (H×W, H×W×1, H×W×3 or H×W×4) and return it as a contiguous H×W uint8 array."""
    if not isinstance(image, np.ndarray):
        raise ValueError(f"image: expected a numpy array, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise ValueError(f"image: expected dtype uint8, got {image.dtype}")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim == 2:
        gray = image
    elif image.ndim == 3 and image.shape[2] in (3, 4):
        if color_order not in ("bgr", "rgb"):
            raise ValueError(f"color_order: expected 'bgr' or 'rgb', got {color_order!r}")
        code = {
            ("bgr", 3): cv2.COLOR_BGR2GRAY,
            ("rgb", 3): cv2.COLOR_RGB2GRAY,
            ("bgr", 4): cv2.COLOR_BGRA2GRAY,
            ("rgb", 4): cv2.COLOR_RGBA2GRAY,
        }[(color_order, image.shape[2])]
        gray = cv2.cvtColor(np.ascontiguousarray(image), code)
    else:
        raise ValueError(f"image: expected shape H×W, H×W×1, H×W×3 or H×W×4, got {image.shape}")
    if gray.shape[0] < 8 or gray.shape[1] < 8:
        raise ValueError(f"image: too small or empty, shape {image.shape}")
    return np.ascontiguousarray(gray)


def _as_points(x, name: str, n: int | None = None) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.ndim != 2 or a.shape[1] != 2 or (n is not None and a.shape[0] != n):
        want = f"({n}, 2)" if n is not None else "(N, 2)"
        raise ValueError(f"{name}: expected an array of shape {want}, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: expected finite values (use a mask instead of NaN predictions)")
    return a


def _as_cov(cov, n: int) -> np.ndarray:
    c = np.asarray(cov, dtype=float)
    if c.shape == (2, 2):
        c = np.broadcast_to(c, (n, 2, 2))
    if c.shape != (n, 2, 2):
        raise ValueError(f"cov: expected shape (2, 2) or ({n}, 2, 2), got {c.shape}")
    if not np.all(np.isfinite(c)):
        raise ValueError("cov: expected finite values")
    if np.abs(c - np.swapaxes(c, 1, 2)).max() > 1e-9 * max(1.0, np.abs(c).max()):
        raise ValueError("cov: expected symmetric 2×2 matrices")
    det = c[:, 0, 0] * c[:, 1, 1] - c[:, 0, 1] * c[:, 1, 0]
    if np.any(c[:, 0, 0] <= 0) or np.any(det <= 0):
        raise ValueError("cov: expected positive definite 2×2 matrices")
    return c


# --- correspondence -----------------------------------------------------------------------------------


def match_to_predictions(candidates, predicted, gate_px: float, cov=None, chi2_gate: float = CHI2_2DOF_99):
    """One-to-one association of candidate points to predicted points.

    A pair is admissible if its pixel distance is ``≤ gate_px`` and, when ``cov`` (2×2 or N×2×2, the
    covariance of each predicted point's innovation) is given, its squared Mahalanobis distance is
    ``≤ chi2_gate``. Admissible pairs are taken cheapest first (Mahalanobis d² if ``cov`` is given, else the
    pixel distance), so a prediction never steals a blob that another prediction explains better.
    Returns ``(index, distance_px)``: for each prediction the candidate index or −1, and the distance (NaN).
    """
    pred = _as_points(predicted, "predicted")
    n = pred.shape[0]
    cand = np.asarray(candidates, dtype=float).reshape(-1, 2) if np.size(candidates) else np.zeros((0, 2))
    if not np.all(np.isfinite(cand)):
        raise ValueError("candidates: expected finite values")
    if not (math.isfinite(gate_px) and gate_px > 0):
        raise ValueError(f"gate_px: expected a positive finite number, got {gate_px!r}")
    idx = np.full(n, -1, dtype=int)
    dist = np.full(n, np.nan)
    if cand.shape[0] == 0:
        return idx, dist
    diff = cand[None, :, :] - pred[:, None, :]  # N×M×2
    d = np.sqrt(np.einsum("nmk,nmk->nm", diff, diff))
    ok = d <= gate_px
    cost = d
    if cov is not None:
        c = _as_cov(cov, n)
        if not (math.isfinite(chi2_gate) and chi2_gate > 0):
            raise ValueError(f"chi2_gate: expected a positive finite number, got {chi2_gate!r}")
        ci = np.linalg.inv(c)
        d2 = np.einsum("nmi,nij,nmj->nm", diff, ci, diff)
        ok &= d2 <= chi2_gate
        cost = d2
    pi, ci_ = np.nonzero(ok)
    if pi.size == 0:
        return idx, dist
    order = np.argsort(cost[pi, ci_], kind="stable")
    used = np.zeros(cand.shape[0], dtype=bool)
    for k in order:
        p, c_ = pi[k], ci_[k]
        if idx[p] < 0 and not used[c_]:
            idx[p] = c_
            used[c_] = True
            dist[p] = d[p, c_]
    return idx, dist


# --- the detector -------------------------------------------------------------------------------------


def _median(a: np.ndarray) -> float:
    # upper median via partition: np.median's wrapper costs more than the selection on these small arrays
    k = a.size // 2
    return float(np.partition(a, k)[k])


class _Refiner:
    """Intensity-weighted centroid with a plane-fitted local background; geometry cached per mask radius."""

    def __init__(self) -> None:
        self._cache: dict[int, tuple] = {}

    def _geom(self, rq: int):
        # rq: mask radius in half-pixels, quantised so the geometry can be cached and mode-independent
        g = self._cache.get(rq)
        if g is None:
            R = 0.5 * rq
            h = int(math.ceil(R)) + 2
            ax = np.arange(-h, h + 1, dtype=np.float64)
            dx, dy = np.meshgrid(ax, ax)
            d2 = dx * dx + dy * dy
            inner = d2 <= R * R
            ring = d2 >= (R + 1.0) ** 2
            A = np.stack([np.ones(int(ring.sum())), dx[ring], dy[ring]], axis=1)
            g = (h, inner, ring, dx[inner], dy[inner], A, np.linalg.pinv(A))
            self._cache[rq] = g
        return g

    def refine(self, gray: np.ndarray, x0: float, y0: float, r_est: float):
        """Return ``(u, v, contrast)`` or ``None`` if the window leaves the image or has no dark mass."""
        rq = max(4, int(math.ceil(2.0 * (r_est + 1.5))))
        h, inner, ring, dxi, dyi, A, A_pinv = self._geom(rq)
        H, W = gray.shape
        cx, cy = int(round(x0)), int(round(y0))
        for _ in range(3):
            if cx - h < 0 or cy - h < 0 or cx + h >= W or cy + h >= H:
                return None
            win = gray[cy - h : cy + h + 1, cx - h : cx + h + 1].astype(np.float64)
            rv = win[ring]
            vin = win[inner]
            dark = float(vin.min())
            med = _median(rv)
            # ring pixels belonging to another dark object would tilt the plane: drop them and refit
            bad = rv < med - max(0.25 * (med - dark), 6.0)
            if bad.any():
                keep = ~bad
                if keep.sum() < 12:
                    return None
                coef = np.linalg.lstsq(A[keep], rv[keep], rcond=None)[0]
            else:
                coef = A_pinv @ rv
            w = coef[0] + coef[1] * dxi + coef[2] * dyi - vin
            s = float(w.sum())
            if s <= 0.0:
                return None
            ex = float(w @ dxi) / s
            ey = float(w @ dyi) / s
            est = (cx + ex, cy + ey, coef[0] - dark)
            nx, ny = int(round(est[0])), int(round(est[1]))
            if nx == cx and ny == cy:
                return est
            cx, cy = nx, ny
        return est  # centre on a half-pixel boundary: both windows hold the whole dot, either estimate is fine


class LandmarkDetector:
    """Detect dark landmark disks; see the module docstring for the method.

    ``track(image, predicted)`` is the per-frame path (ROI windows around the predictions by default);
    ``detect_blobs(image)`` is the first-frame path without prediction.
    """

    def __init__(self, params: DetectorParams | None = None, color_order: str = "bgr") -> None:
        self.params = params if params is not None else DetectorParams()
        if color_order not in ("bgr", "rgb"):
            raise ValueError(f"color_order: expected 'bgr' or 'rgb', got {color_order!r}")
        self.color_order = color_order
        self._refiner = _Refiner()
        self._kernel3 = np.ones((3, 3), np.uint8)

    # -- candidate extraction shared by both modes --

    def _candidates(self, gray, binary, ox: int, oy: int, out: list) -> None:
        """Analyse the external contours of ``binary`` (a window of ``gray`` at offset ``ox, oy``)."""
        p = self.params
        lo, hi = p.area_bounds
        bh, bw = binary.shape
        contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        min_len = max(4, int(2.0 * math.sqrt(math.pi * lo)) // 2)
        max_len = int(4.0 * 2.0 * math.sqrt(math.pi * hi))  # generous: P ≤ 4·(perimeter of the largest disk)
        for c in contours:
            n = len(c)
            if n < min_len or n > max_len:
                continue
            x, y, w, h = cv2.boundingRect(c)
            # cut by the window border: a partial dot or a piece of a large object
            if x == 0 or y == 0 or x + w == bw or y + h == bh:
                continue
            m = cv2.moments(c)
            a = m["m00"]
            if a < lo or a > hi:
                continue
            per = cv2.arcLength(c, True)
            circ = 4.0 * math.pi * a / (per * per) if per > 0 else 0.0
            if circ < p.min_circularity:
                continue
            x0 = m["m10"] / a + ox
            y0 = m["m01"] / a + oy
            # contour area runs through boundary pixel centres: add half a pixel for the true radius
            r_est = math.sqrt(a / math.pi) + 0.5
            res = self._refiner.refine(gray, x0, y0, r_est)
            if res is None:
                continue
            u, v, contrast = res
            if contrast < p.min_contrast:
                continue
            out.append((u, v, a, min(circ, 1.0), contrast))

    def _full_frame_candidates(self, gray) -> list:
        H, W = gray.shape
        # light level per pixel: the dots (and anything smaller than ~2 cells) vanish under a 3×3 max of
        # the 1/8 area downsample
        sw, sh = max(1, W // 8), max(1, H // 8)
        small = cv2.resize(gray, (sw, sh), interpolation=cv2.INTER_AREA)
        small = cv2.dilate(small, self._kernel3)
        light = cv2.resize(small, (W, H), interpolation=cv2.INTER_LINEAR)
        dark = cv2.minMaxLoc(cv2.blur(gray, (3, 3)))[0]
        # half level (light + dark)/2, rounded to a grey level
        thr = cv2.addWeighted(light, 0.5, light, 0.0, 0.5 * dark)
        binary = (gray < thr).view(np.uint8)
        out: list = []
        self._candidates(gray, binary, 0, 0, out)
        return out

    def detect_blobs(self, image) -> Blobs:
        """All accepted blobs of a full frame (first-frame mode, no prediction), sorted by ``(v, u)``."""
        gray = to_gray(image, self.color_order)
        cands = self._full_frame_candidates(gray)
        if not cands:
            z = np.zeros(0)
            return Blobs(np.zeros((0, 2)), z, z.copy(), z.copy())
        arr = np.array(cands, dtype=float)
        order = np.lexsort((arr[:, 0], arr[:, 1]))
        arr = arr[order]
        return Blobs(arr[:, :2].copy(), arr[:, 2].copy(), arr[:, 3].copy(), arr[:, 4].copy())

    def _roi_candidates(self, gray, pred: np.ndarray) -> list:
        H, W = gray.shape
        hw = self.params.roi_half
        out: list = []
        for u, v in pred:
            cu, cv_ = int(round(u)), int(round(v))
            x0, y0 = max(cu - hw, 0), max(cv_ - hw, 0)
            x1, y1 = min(cu + hw + 1, W), min(cv_ + hw + 1, H)
            if x1 - x0 < 5 or y1 - y0 < 5:
                continue  # prediction (far) outside the image
            win = gray[y0:y1, x0:x1]
            dark = cv2.minMaxLoc(win)[0]
            light = _median(win.ravel())
            if light - dark < self.params.min_contrast:
                continue
            _, binary = cv2.threshold(win, 0.5 * (light + dark), 1, cv2.THRESH_BINARY_INV)
            self._candidates(gray, binary, x0, y0, out)
        if len(out) > 1:
            # overlapping windows find the same blob twice; its refined centroid is identical
            arr = np.array(out)
            keep = []
            for i in range(arr.shape[0]):
                if all(abs(arr[i, 0] - arr[j, 0]) > 0.5 or abs(arr[i, 1] - arr[j, 1]) > 0.5 for j in keep):
                    keep.append(i)
            out = [out[i] for i in keep]
        return out

    def track(self, image, predicted, cov=None, roi: bool = True) -> Detections:
        """Landmarks in landmark order, matched to ``predicted`` (N×2, OpenCV pixel convention).

        ``cov`` (2×2 or N×2×2) adds a Mahalanobis gate (``params.chi2_gate``) to the pixel gate.
        ``roi=True`` searches only windows around the predictions (the per-frame path); ``roi=False`` scans
        the whole frame first (same points, slower).
        """
        gray = to_gray(image, self.color_order)
        pred = _as_points(predicted, "predicted", self.params.n_landmarks)
        cands = self._roi_candidates(gray, pred) if roi else self._full_frame_candidates(gray)
        n = pred.shape[0]
        pts = np.full((n, 2), np.nan)
        area = np.full(n, np.nan)
        circ = np.full(n, np.nan)
        contrast = np.full(n, np.nan)
        if not cands:
            return Detections(pts, area, circ, contrast, np.full(n, np.nan))
        arr = np.array(cands, dtype=float)
        idx, dist = match_to_predictions(arr[:, :2], pred, self.params.gate_px, cov, self.params.chi2_gate)
        ok = idx >= 0
        sel = arr[idx[ok]]
        pts[ok] = sel[:, :2]
        area[ok] = sel[:, 2]
        circ[ok] = sel[:, 3]
        contrast[ok] = sel[:, 4]
        return Detections(pts, area, circ, contrast, dist)


# --- first-frame association --------------------------------------------------------------------------


def _apply_h(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    p = np.c_[xy, np.ones(len(xy))] @ H.T
    return p[:, :2] / p[:, 2:3]


def order_by_homography(points, H, model_xy=None, gate_px: float = 8.0) -> np.ndarray:
    """Order detected ``points`` (M×2) by an approximate plane-to-image homography ``H`` (3×3, object
    ``(x, y)`` [m] → pixel). Returns N×2 in model order, NaN where no point lies inside the gate."""
    Hm = np.asarray(H, dtype=float)
    if Hm.shape != (3, 3) or not np.all(np.isfinite(Hm)):
        raise ValueError(f"H: expected a finite 3×3 matrix, got shape {Hm.shape}")
    model = _as_points(PAPER_LANDMARKS_O[:, :2] if model_xy is None else model_xy, "model_xy")
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    pred = _apply_h(Hm, model)
    if not np.all(np.isfinite(pred)):
        raise ValueError("H: maps a model point to infinity")
    idx, _ = match_to_predictions(pts, pred, gate_px)
    out = np.full((len(model), 2), np.nan)
    out[idx >= 0] = pts[idx[idx >= 0]]
    return out


def _hull_corners(model: np.ndarray) -> np.ndarray:
    """Indices of the 4 extreme corners of the model's convex hull, counter-clockwise in (x, y)."""
    hull = cv2.convexHull(model.astype(np.float32), returnPoints=False, clockwise=False).ravel()
    if len(hull) != 4:
        raise ValueError(f"model_xy: the pattern's convex hull must have 4 corners, it has {len(hull)}")
    return hull


@dataclass(frozen=True)
class PatternOrder:
    """Result of :func:`order_two_rectangles`: ``points`` in model order, its 180°-rotated twin
    ``alternative`` (equally consistent with one image, MATH §2.1), the homography and the rms residual."""

    points: np.ndarray
    alternative: np.ndarray
    H: np.ndarray
    rms_px: float


def order_two_rectangles(points, model_xy=None, max_points: int = 12) -> PatternOrder:
    """Associate detected blobs with the coplanar pattern without any prior (first frame).

    Hypotheses: 4 detected points as the 4 hull corners of the model, in each cyclic assignment; a
    homography from those 4 pairs predicts the other points, which are matched inside a gate of 15 % of the
    smallest model-corner spacing in the image. Best = most matched points, then the smallest rms. Mirror
    assignments (a view from behind the surface, z_o away from the camera) are rejected by the sign of
    the homography's Jacobian, which leaves exactly the 180° ambiguity: ``points`` is the solution whose
    object +x axis points toward increasing ``u`` (then increasing ``v``), ``alternative`` the other; a
    tracker resolves it with its prediction. Raises ``ValueError`` if fewer than N points are given or no
    hypothesis explains all N.
    """
    model = _as_points(PAPER_LANDMARKS_O[:, :2] if model_xy is None else model_xy, "model_xy")
    pts = _as_points(points, "points")
    n = len(model)
    if len(pts) < n:
        raise ValueError(f"points: need at least {n} blobs to order the pattern, got {len(pts)}")
    if len(pts) > max_points:
        raise ValueError(f"points: at most {max_points} blobs (filter first), got {len(pts)}")
    corners = _hull_corners(model)
    mc = model[corners].astype(np.float32)
    # the model's hull corners image onto hull vertices of the detections (a projective map of points in
    # front of the camera keeps convex hulls), so try those first; an extra blob outside the pattern can
    # hide a corner, then fall back to all 4-subsets
    hull = sorted(cv2.convexHull(pts.astype(np.float32), returnPoints=False).ravel().tolist())
    best = _search_quads(pts, model, mc, itertools.combinations(hull, 4))
    if best is None or -best[0][0] < n:
        best = _search_quads(pts, model, mc, itertools.combinations(range(len(pts)), 4))
    if best is None or -best[0][0] < n:
        raise ValueError("points: no assignment explains all landmarks of the pattern")
    (_, rms), idx, Hh = best
    ordered = pts[idx]
    # the 180° twin: the model point that the rotation (x, y) → (−x, −y) maps each point onto
    twin = np.array([int(np.argmin(np.sum((model + m) ** 2, axis=1))) for m in model])
    if not np.allclose(model[twin], -model, atol=1e-9):
        alt = np.full_like(ordered, np.nan)  # pattern without the 180° symmetry: no twin
    else:
        alt = ordered[twin]
    # canonical choice: object +x toward increasing u
    J = _jac_h(Hh, model.mean(axis=0))
    flip = (J[0, 0] < 0) or (J[0, 0] == 0 and J[1, 0] < 0)
    if flip and np.all(np.isfinite(alt)):
        ordered, alt = alt, ordered
        Hh = Hh @ np.diag([-1.0, -1.0, 1.0])
    return PatternOrder(ordered, alt, Hh, rms)


def _search_quads(pts, model, mc, quads):
    best = None
    cen = model.mean(axis=0)
    for quad in quads:
        q = pts[list(quad)]
        c = q.mean(axis=0)
        ang = np.arctan2(q[:, 1] - c[1], q[:, 0] - c[0])
        q = q[np.argsort(ang)]  # cyclic order (counter-clockwise in a y-down image = clockwise on screen)
        e0 = np.roll(q, -1, 0) - q
        e1 = np.roll(e0, -1, 0)
        cross = e0[:, 0] * e1[:, 1] - e0[:, 1] * e1[:, 0]
        if not (np.all(cross > 0) or np.all(cross < 0)):
            continue  # not a convex quadrilateral
        for rev in (False, True):
            qq = q[::-1] if rev else q
            for shift in range(4):
                img = np.roll(qq, shift, axis=0).astype(np.float32)
                Hh = cv2.getPerspectiveTransform(mc, img)
                # viewed from the front (z_o toward the camera, image v down), det ∂(u,v)/∂(x,y) < 0
                J = _jac_h(Hh, cen)
                if np.linalg.det(J) >= 0:
                    continue
                pred = _apply_h(Hh, model)
                if not np.all(np.isfinite(pred)):
                    continue
                spacing = _min_spacing(pred)
                idx, dist = match_to_predictions(pts, pred, 0.15 * spacing)
                k = int(np.count_nonzero(idx >= 0))
                rms = float(np.sqrt(np.nanmean(dist**2))) if k else np.inf
                key = (-k, rms)
                if best is None or key < best[0]:
                    best = (key, idx.copy(), Hh)
    return best


def _jac_h(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    x, y = xy
    w = H[2, 0] * x + H[2, 1] * y + H[2, 2]
    u = (H[0, 0] * x + H[0, 1] * y + H[0, 2]) / w
    v = (H[1, 0] * x + H[1, 1] * y + H[1, 2]) / w
    return np.array(
        [[(H[0, 0] - u * H[2, 0]) / w, (H[0, 1] - u * H[2, 1]) / w], [(H[1, 0] - v * H[2, 0]) / w, (H[1, 1] - v * H[2, 1]) / w]]
    )


def _min_spacing(p: np.ndarray) -> float:
    d = np.sqrt(((p[:, None, :] - p[None, :, :]) ** 2).sum(-1))
    d[np.diag_indices_from(d)] = np.inf
    return float(d.min())
