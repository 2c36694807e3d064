"""Landmark detection: dark disks on a lighter surface, sub-pixel centroids, gated correspondence.

Pixel convention: OpenCV pixel indices, i.e. the centre of pixel ``(row r, column c)`` is ``(u, v) = (c, r)``.
Output points are ``N×2`` arrays of ``(u, v)`` in landmark order, ``NaN`` rows for landmarks not found.

Pipeline (DESIGN.md "MuJoCo facts"; MATH.md §2.1, §2.4):

1. **Threshold at the half level** between the local light level (surface) and the dark level. Otsu was
   rejected: 8 dots of ~10 px cover ~0.2 % of a 640×480 frame, so Otsu's between-class variance is
   dominated by the background's own spread (an illumination gradient, the arm) and its threshold lands
   inside the background histogram. The half level puts the binary edge on the 50 % coverage line of the
   anti-aliased rim, so the blob area tracks the true disk area whatever the contrast. Full-frame mode uses
   a per-pixel light level (max-filtered 1/8 downsample), ROI mode the median of each window (of every
   4th pixel: as good a surface level, at a quarter of the cost).
2. **Blobs**: the outer boundary of every dark region at any nesting level (``RETR_CCOMP``'s top level:
   a dot on a bright plate that a dark background encloses lies in a hole of the background, which
   "external contours only" never returned), with **area** bounds and two affine-invariant shape tests on
   the blob's pixel moments, since a disk seen obliquely is an ellipse (up to 1:3 at 70° off its normal):
   the **axis ratio** and Rosin's **ellipticity** ``A⁴/(16π² det μ)`` (1 for any ellipse). Blobs cut by
   the image or ROI border are dropped (they are partial dots or pieces of the arm).
3. **Intensity-weighted centroid**: weights ``background − intensity`` over a disk of radius ``a + 1.5`` px
   (``a`` the blob's semi-major axis, so an oblique dot is not cut) around the blob, where the background
   is a plane fitted to the surrounding ring, without the ring pixels far from its median (the arm, the
   background past the plate's edge), so an illumination gradient adds no ramp to the weights. Negative
   weights are kept: clipping noise at 0 would bias the estimate toward the mask centre. The mask is
   centred on an integer pixel and re-centred once, so the result depends on the pixels only, not on
   which threshold found the blob (ROI and full modes agree).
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
    """Settings of :class:`LandmarkDetector`. Areas are pixel counts of the blob below the half level."""

    n_landmarks: int = 8
    dot_diameter_px: float = 10.0  # expected apparent diameter; sets the default area bounds
    min_area_px: float | None = None  # default ½·min_axis_ratio·π(d/2)²: the most oblique dot, farther away
    max_area_px: float | None = None  # default 4·π(d/2)²
    # a disk seen obliquely is an ellipse: the shape tests are affine invariant, not circularity (4πA/P²
    # was 0.41 for a dot seen 77° off its normal on the rendered plate)
    min_axis_ratio: float = 0.15  # minor/major axis from the second moments: a disk up to ~81° off its normal
    # Rosin's moment invariant, 1 for any ellipse: ≥ 0.79 on rendered dots (digitised 3 px high), 0.73 for
    # a triangle, 0.8 for two touching disks, so it rejects only what is far from an ellipse (arcs, bars
    # with branches); a dot partly hidden is caught by the pattern's fit (order_two_rectangles)
    min_ellipticity: float = 0.6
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
        for name in ("min_axis_ratio", "min_ellipticity"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0.0 <= v <= 1.0):
                raise ValueError(f"{name}: expected a value in [0, 1], got {v!r}")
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
        lo = 0.5 * self.min_axis_ratio * a if self.min_area_px is None else float(self.min_area_px)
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
    area: np.ndarray  # M, pixels below the half level [px²] (≈ the dot's apparent area)
    ellipticity: np.ndarray  # M, A⁴/(16π² det μ) of the pixel moments, 1 for an ellipse
    contrast: np.ndarray  # M, background − darkest level [grey levels]

    def __len__(self) -> int:
        return int(self.points.shape[0])


@dataclass(frozen=True)
class Detections:
    """Landmarks in landmark order. Rows of landmarks not found are ``NaN`` (points, area, ellipticity,
    contrast, distance)."""

    points: np.ndarray  # N×2 (u, v)
    area: np.ndarray  # N
    ellipticity: np.ndarray  # N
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
            # ring pixels of another object (the arm, a darker or brighter background past the plate's
            # edge) would tilt the plane: drop them and refit
            bad = np.abs(rv - med) > max(0.25 * (med - dark), 6.0)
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
        """Analyse the dark blobs of ``binary`` (a window of ``gray`` at offset ``ox, oy``).

        Every blob counts, whatever encloses it: a dot on a bright plate that a dark background surrounds
        lies in a hole of that background, so the outer boundaries of all levels are taken (RETR_CCOMP's
        top level), not only the outermost ones."""
        p = self.params
        lo, hi = p.area_bounds
        bh, bw = binary.shape
        contours, hier = cv2.findContours(binary, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
        if hier is None:
            return
        # boundary length of a blob of area lo … hi, within a factor 2 (an oblique dot is longer)
        min_len = max(4, int(math.sqrt(math.pi * lo)))
        max_len = int(8.0 * math.sqrt(math.pi * hi))
        ellip = p.min_ellipticity * 16.0 * math.pi * math.pi
        ratio2 = p.min_axis_ratio * p.min_axis_ratio
        for c, parent in zip(contours, hier[0, :, 3].tolist()):
            n = len(c)
            if parent >= 0 or n < min_len or n > max_len:
                continue  # a hole's boundary (the blobs inside a hole are top-level contours), or no dot
            x, y, w, h = cv2.boundingRect(c)
            # cut by the window border: a partial dot or a piece of a large object
            if x == 0 or y == 0 or x + w == bw or y + h == bh or w * h < lo:
                continue
            # moments of the blob's pixels, not of the contour polygon (which runs through boundary pixel
            # centres and degenerates for a dot seen obliquely, 3 pixels high)
            box = np.zeros((h, w), np.uint8)
            cv2.drawContours(box, (c,), 0, 1, cv2.FILLED, offset=(-x, -y))
            m = cv2.moments(box, binaryImage=True)
            a = m["m00"]
            if a < lo or a > hi:
                continue
            # moments of the pixels' areas (each adds a unit square's 1/12): a dot 2 px high stays a disk
            mu20, mu02, mu11 = m["mu20"] + a / 12.0, m["mu02"] + a / 12.0, m["mu11"]
            det = mu20 * mu02 - mu11 * mu11
            # Rosin's ellipticity A⁴/(16π² det μ) (1 for an ellipse, affine invariant) and the axis ratio
            if det <= 0.0 or a * a * a * a < ellip * det:
                continue
            half_tr = 0.5 * (mu20 + mu02)
            disc = math.sqrt(max(half_tr * half_tr - det, 0.0))
            if half_tr - disc < ratio2 * (half_tr + disc):
                continue
            x0 = m["m10"] / a + x + ox
            y0 = m["m01"] / a + y + oy
            # the mask must hold the whole dot, also an oblique one: its semi-major axis (2σ of a uniform
            # ellipse along it; the half-level blob has the dot's own size)
            r_major = 2.0 * math.sqrt((half_tr + disc) / a)
            res = self._refiner.refine(gray, x0, y0, r_major)
            if res is None:
                continue
            u, v, contrast = res
            if contrast < p.min_contrast:
                continue
            out.append((u, v, a, min(a * a * a * a / (16.0 * math.pi * math.pi * det), 1.0), contrast))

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
            light = _median(win[::2, ::2].ravel())  # the surface's level: every 4th pixel tells it as well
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
        ellip = np.full(n, np.nan)
        contrast = np.full(n, np.nan)
        if not cands:
            return Detections(pts, area, ellip, contrast, np.full(n, np.nan))
        arr = np.array(cands, dtype=float)
        idx, dist = match_to_predictions(arr[:, :2], pred, self.params.gate_px, cov, self.params.chi2_gate)
        ok = idx >= 0
        sel = arr[idx[ok]]
        pts[ok] = sel[:, :2]
        area[ok] = sel[:, 2]
        ellip[ok] = sel[:, 3]
        contrast[ok] = sel[:, 4]
        return Detections(pts, area, ellip, contrast, dist)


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


@dataclass(frozen=True)
class PatternOrder:
    """Result of :func:`order_two_rectangles`: ``points`` in model order (NaN rows: landmarks not found),
    ``index`` the row of the input that each landmark took (−1: not found), the 180°-rotated twin
    ``alternative`` / ``alternative_index`` (equally consistent with one image, MATH §2.1), the least-squares
    homography of the found points (object ``(x, y)`` [m] → pixel) and its rms residual [px]."""

    points: np.ndarray
    alternative: np.ndarray
    H: np.ndarray
    rms_px: float
    index: np.ndarray
    alternative_index: np.ndarray

    @property
    def n_found(self) -> int:
        return int(np.count_nonzero(self.index >= 0))


def order_two_rectangles(points, model_xy=None, max_points: int = 12, min_points: int | None = None,
                         max_residual_px: float = 1.0) -> PatternOrder:
    """Associate detected blobs with the coplanar pattern without any prior (first frame).

    Hypotheses: 4 detections in convex position as the images of the 4 hull corners of the model, or of
    the model without up to ``n − min_points`` of its points (a hidden corner changes the hull), in each
    cyclic assignment; the homography of those 4 pairs predicts the other points, which are matched inside
    a gate of 15 % of the smallest predicted spacing. Best = most matched points, then the smallest rms.
    The hull vertices of the detections are tried first (a projective map of points in front of the
    camera keeps convex hulls); if they do not explain as many landmarks as there can be, every 4-subset
    is tried (an extra blob outside the pattern can hide a corner). Mirror assignments (a view from
    behind the surface) are rejected by the sign of the homography's Jacobian, which leaves exactly the
    180° ambiguity. The winner is refitted by least squares on all its points; a point more than
    ``max_residual_px`` off the fit (a dot partly hidden, merged with something) is dropped, worst first.

    ``min_points`` (default ``n − 1``): a landmark hidden by the arm or the tool is a normal first frame,
    so the pattern is accepted with one landmark missing, and the estimator initialises from the others;
    with fewer the association is less certain and the caller should wait for a better frame.
    ``points`` is the solution whose object +x axis points toward increasing ``u`` (then increasing
    ``v``), ``alternative`` the other; a prior resolves it. The points must be free of lens distortion
    (a homography holds between undistorted points). Raises ``ValueError`` if fewer than ``min_points``
    blobs are given or no hypothesis explains ``min_points`` landmarks.
    """
    model = _as_points(PAPER_LANDMARKS_O[:, :2] if model_xy is None else model_xy, "model_xy")
    pts = _as_points(points, "points")
    n = len(model)
    k_min = n - 1 if min_points is None else min_points
    if not (isinstance(k_min, (int, np.integer)) and 4 <= k_min <= n):
        raise ValueError(f"min_points: expected an integer in [4, {n}], got {min_points!r}")
    if not (math.isfinite(max_residual_px) and max_residual_px > 0):
        raise ValueError(f"max_residual_px: expected a positive finite number, got {max_residual_px!r}")
    if len(pts) < k_min:
        raise ValueError(f"points: need at least {k_min} blobs to order the pattern, got {len(pts)}")
    if len(pts) > max_points:
        raise ValueError(f"points: at most {max_points} blobs (filter first), got {len(pts)}")
    corners = _corner_sets(model, k_min)
    # normalised coordinates (centred, unit spread) keep the 8×8 solves well conditioned; the scalings are
    # positive and isotropic, so they change neither the Jacobian's sign nor any ratio of distances
    m_c, m_s = model.mean(axis=0), float(np.abs(model - model.mean(axis=0)).max())
    p_c, p_s = pts.mean(axis=0), max(float(np.abs(pts - pts.mean(axis=0)).max()), 1.0)
    mn, pn = (model - m_c) / m_s, (pts - p_c) / p_s
    hull = np.sort(cv2.convexHull(pts.astype(np.float32), returnPoints=False).ravel())
    want = min(n, len(pts))
    best = _search(mn, pn, corners, np.array(list(itertools.combinations(hull, 4)), dtype=int).reshape(-1, 4))
    if best is None or best[0] < want:
        quads = np.array(list(itertools.combinations(range(len(pts)), 4)), dtype=int)
        alt = _search(mn, pn, corners, quads)
        if alt is not None and (best is None or alt[:2] > best[:2]):
            best = alt
    if best is None or best[0] < k_min:
        raise ValueError(f"points: no assignment explains {k_min} of the {n} landmarks of the pattern")
    idx, H, rms = _refit(model, pts, best[2], p_c, p_s, m_c, m_s, max_residual_px)
    if np.count_nonzero(idx >= 0) < k_min:
        raise ValueError(f"points: fewer than {k_min} landmarks fit one homography within {max_residual_px} px")
    # the 180° twin: the model point that the rotation (x, y) → (−x, −y) maps each point onto
    twin = np.array([int(np.argmin(np.sum((model + m) ** 2, axis=1))) for m in model])
    if np.allclose(model[twin], -model, atol=1e-9):
        alt_idx = idx[twin]
    else:
        alt_idx = np.full(n, -1)  # pattern without the 180° symmetry: no twin
    # canonical choice: object +x toward increasing u
    J = _jac_h(H, model.mean(axis=0))
    if ((J[0, 0] < 0) or (J[0, 0] == 0 and J[1, 0] < 0)) and np.any(alt_idx >= 0):
        idx, alt_idx = alt_idx, idx
        H = H @ np.diag([-1.0, -1.0, 1.0])

    def take(ix):
        out = np.full((n, 2), np.nan)
        out[ix >= 0] = pts[ix[ix >= 0]]
        return out

    return PatternOrder(take(idx), take(alt_idx), H, rms, idx, alt_idx)


def _corner_sets(model: np.ndarray, min_points: int) -> np.ndarray:
    """Model indices (C×4, counter-clockwise in (x, y)) of the 4 hull corners of the model and of every
    subset that keeps ≥ ``min_points`` points and whose hull has 4 corners (cached per model)."""
    key = (model.tobytes(), model.shape, int(min_points))
    hit = _CORNER_SETS.get(key)
    if hit is None:
        hit = _CORNER_SETS[key] = _compute_corner_sets(model, int(min_points))
    return hit


_CORNER_SETS: dict = {}


def _compute_corner_sets(model: np.ndarray, min_points: int) -> np.ndarray:
    n = len(model)
    sets: dict = {}
    for k in range(n - min_points + 1):
        for gone in itertools.combinations(range(n), k):
            keep = np.array([i for i in range(n) if i not in gone], dtype=int)
            hull = cv2.convexHull(model[keep].astype(np.float32), returnPoints=False, clockwise=False).ravel()
            if len(hull) != 4:
                if k == 0:
                    raise ValueError(f"model_xy: the pattern's convex hull must have 4 corners, it has {len(hull)}")
                continue
            c = keep[hull]
            c = np.roll(c, -int(np.argmin(c)))
            sets.setdefault(tuple(c.tolist()), c)
    return np.array(list(sets.values()), dtype=int)


# the 8 cyclic assignments of a quad's vertices to 4 corners: 4 rotations, both directions
_CYCLIC = np.array([np.roll(np.arange(4), -s) for s in range(4)] + [np.roll(np.arange(4)[::-1], -s) for s in range(4)])


def _search(mn: np.ndarray, pn: np.ndarray, corners: np.ndarray, quads: np.ndarray, chunk: int = 4096):
    """Best hypothesis ``(matched, −rms, H)`` (normalised coordinates) over ``quads`` (Q×4 detection
    indices) × ``corners`` × the 8 cyclic assignments, or None. Vectorised: one batched 8×8 solve each."""
    if len(quads) == 0:
        return None
    q = pn[quads]  # Q×4×2
    c = q.mean(axis=1, keepdims=True)
    order = np.argsort(np.arctan2(q[..., 1] - c[..., 1], q[..., 0] - c[..., 0]), axis=1)
    q = np.take_along_axis(q, order[..., None], axis=1)  # cyclic order
    e0 = np.roll(q, -1, axis=1) - q
    e1 = np.roll(e0, -1, axis=1)
    cross = e0[..., 0] * e1[..., 1] - e0[..., 1] * e1[..., 0]
    convex = np.all(cross > 1e-9, axis=1) | np.all(cross < -1e-9, axis=1)
    q = q[convex]
    if len(q) == 0:
        return None
    dst = q[:, None, :, :][:, :, _CYCLIC].reshape(-1, 4, 2)  # (Q·8)×4×2
    src = mn[corners]  # C×4×2
    Q8, C = len(dst), len(src)
    src = np.broadcast_to(src[None], (Q8, C, 4, 2)).reshape(-1, 4, 2)
    dst = np.broadcast_to(dst[:, None], (Q8, C, 4, 2)).reshape(-1, 4, 2)
    best = None
    for i in range(0, len(src), chunk):
        r = _score(mn, pn, src[i : i + chunk], dst[i : i + chunk])
        if r is not None and (best is None or r[:2] > best[:2]):
            best = r
    return best


def _score(mn, pn, src, dst):
    N = len(src)
    x, y, u, v = src[..., 0], src[..., 1], dst[..., 0], dst[..., 1]
    A = np.zeros((N, 8, 8))
    A[:, 0::2, 0], A[:, 0::2, 1], A[:, 0::2, 2] = x, y, 1.0
    A[:, 1::2, 3], A[:, 1::2, 4], A[:, 1::2, 5] = x, y, 1.0
    A[:, 0::2, 6], A[:, 0::2, 7] = -u * x, -u * y
    A[:, 1::2, 6], A[:, 1::2, 7] = -v * x, -v * y
    b = np.empty((N, 8))
    b[:, 0::2], b[:, 1::2] = u, v
    ok = np.abs(np.linalg.det(A)) > 1e-12
    if not ok.any():
        return None
    A, b = A[ok], b[ok]
    h = np.linalg.solve(A, b[..., None])[..., 0]
    H = np.concatenate([h, np.ones((len(h), 1))], axis=1).reshape(-1, 3, 3)
    # seen from the front (z_o toward the camera, image v down): det ∂(u,v)/∂(x,y) < 0 at the centre (0, 0)
    J = H[:, :2, :2] - H[:, :2, 2:3] * H[:, 2:3, :2]
    front = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0] < 0
    den = H[:, 2, 0:1] * mn[None, :, 0] + H[:, 2, 1:2] * mn[None, :, 1] + 1.0  # N×n
    front &= np.all(den > 1e-9, axis=1)  # every model point on the camera's side of the horizon
    if not front.any():
        return None
    H, den = H[front], den[front]
    pred = (np.einsum("nij,kj->nki", H[:, :2, :2], mn) + H[:, None, :2, 2]) / den[..., None]  # N×n×2
    dd = pred[:, :, None, :] - pred[:, None, :, :]
    sp = np.einsum("nijk,nijk->nij", dd, dd)
    sp[:, np.arange(mn.shape[0]), np.arange(mn.shape[0])] = np.inf
    gate2 = (0.15 * 0.15) * sp.min(axis=(1, 2))
    dp = pred[:, :, None, :] - pn[None, None, :, :]
    d2 = np.einsum("nijk,nijk->nij", dp, dp).min(axis=2)  # N×n: nearest detection of each prediction
    hit = d2 <= gate2[:, None]
    k = hit.sum(axis=1)
    rms = np.sqrt(np.where(hit, d2, 0.0).sum(axis=1) / np.maximum(k, 1))
    j = int(np.lexsort((rms, -k))[0])
    return int(k[j]), -float(rms[j]), H[j]


def _refit(model, pts, Hn, p_c, p_s, m_c, m_s, max_residual_px):
    """One-to-one match to the hypothesis ``Hn`` (normalised), then least-squares homography (pixels) of the
    matched points, dropping the worst point while it is more than ``max_residual_px`` off; then a rematch
    with the refitted homography, until the set no longer changes."""
    Tm = np.array([[1.0 / m_s, 0.0, -m_c[0] / m_s], [0.0, 1.0 / m_s, -m_c[1] / m_s], [0.0, 0.0, 1.0]])
    Tp_inv = np.array([[p_s, 0.0, p_c[0]], [0.0, p_s, p_c[1]], [0.0, 0.0, 1.0]])
    H = Tp_inv @ Hn @ Tm
    matched = None
    for _ in range(4):
        pred = _apply_h(H, model)
        new_match, _ = match_to_predictions(pts, pred, 0.15 * _min_spacing(pred))
        if matched is not None and np.array_equal(new_match, matched):
            break  # the refitted homography matches the same blobs: idx is final
        matched = new_match
        idx = new_match.copy()
        while np.count_nonzero(idx >= 0) >= 4:
            ok = np.flatnonzero(idx >= 0)
            Hf, _ = cv2.findHomography(model[ok], pts[idx[ok]], 0)
            if Hf is None:
                idx[:] = -1
                break
            H = Hf
            res = np.linalg.norm(_apply_h(H, model[ok]) - pts[idx[ok]], axis=1)
            worst = int(np.argmax(res))
            if res[worst] <= max_residual_px:
                break
            idx[ok[worst]] = -1
        if np.count_nonzero(idx >= 0) < 4:
            return idx, H, math.inf
    ok = np.flatnonzero(idx >= 0)
    res = np.linalg.norm(_apply_h(H, model[ok]) - pts[idx[ok]], axis=1)
    return idx, H, float(np.sqrt(np.mean(res**2)))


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
