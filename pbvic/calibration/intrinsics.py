"""Camera intrinsics and lens distortion from views of a board (``cv2.calibrateCameraExtended``).

Reports the RMS reprojection error, each view's error and tilt, the share of the image the corners cover, and
the standard deviations OpenCV gives for the intrinsics. Refuses a set that leaves the result unobservable:
no or too few views of the board, all views (nearly) fronto-parallel or tilted about one axis only (the
focal lengths then trade against the board's distance), or standard deviations too large to trust.

Distortion models: ``none`` (pinhole), ``standard`` (k1, k2, p1, p2; k3 = 0: OpenCV's usual choice for
ordinary lenses, the default) and ``full`` (k1, k2, p1, p2, k3).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import cv2
import numpy as np

from . import CalibrationError
from .board import Board, BoardView

__all__ = ["IntrinsicsResult", "ViewReport", "calibrate_intrinsics", "detect_views", "no_board_error",
           "DISTORTION_MODELS", "MIN_VIEWS", "MIN_TILT_DEG"]

DISTORTION_MODELS = {
    "none": cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST,
    "standard": cv2.CALIB_FIX_K3,
    "full": 0,
}
#: fewest views of the board a calibration takes
MIN_VIEWS = 6
#: tilt of the board (about the camera's x and y axes) some view must reach, so the focal lengths are observable
MIN_TILT_DEG = 15.0
#: standard deviations beyond which the result is refused as unobservable
MAX_FOCAL_STD_PCT = 1.0
MAX_CENTRE_STD_PX = 5.0
#: grid over the image for the coverage figure
COVERAGE_GRID = (8, 6)


@dataclass
class ViewReport:
    name: str
    corners: int
    rms_px: float
    tilt_deg: float  # angle between the board's normal and the optical axis
    outlier: bool = False


@dataclass
class IntrinsicsResult:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple  # (k1, k2, p1, p2, k3)
    distortion_model: str
    rms_px: float
    coverage: float  # share of the COVERAGE_GRID cells holding a corner
    std: dict  # 1σ of fx, fy, cx, cy [px] and of the distortion coefficients
    board: str
    views: list[ViewReport] = field(default_factory=list)
    skipped: list[tuple[str, str]] = field(default_factory=list)  # (image, why)
    warnings: list[str] = field(default_factory=list)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def camera_keys(self) -> dict:
        """The intrinsic keys of the deployment's ``[camera]`` section."""
        return {"width": self.width, "height": self.height, "fx": round(self.fx, 4), "fy": round(self.fy, 4),
                "cx": round(self.cx, 4), "cy": round(self.cy, 4),
                "distortion": [round(float(k), 8) for k in self.distortion]}

    def to_dict(self) -> dict:
        d = asdict(self)
        d["distortion"] = list(self.distortion)
        d["skipped"] = [list(s) for s in self.skipped]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "IntrinsicsResult":
        try:
            d = dict(d)
            d["views"] = [ViewReport(**v) for v in d.get("views", [])]
            d["skipped"] = [tuple(s) for s in d.get("skipped", [])]
            d["distortion"] = tuple(float(k) for k in d["distortion"])
            for k in ("fx", "fy", "cx", "cy", "rms_px", "coverage"):
                d[k] = float(d[k])
            d["width"], d["height"] = int(d["width"]), int(d["height"])
            r = cls(**d)
        except (KeyError, TypeError, ValueError) as exc:
            raise CalibrationError(f"intrinsics result: not a result of `pbvic calibrate intrinsics` ({exc})") from None
        if len(r.distortion) != 5 or not all(math.isfinite(v) for v in (r.fx, r.fy, r.cx, r.cy, *r.distortion)):
            raise CalibrationError("intrinsics result: expected finite fx, fy, cx, cy and 5 distortion coefficients")
        return r

    def report(self) -> str:
        lines = [f"camera intrinsics from {len(self.views)} views of {self.board} ({self.distortion_model} distortion)",
                 f"  fx = {self.fx:.3f} ± {self.std['fx']:.3f} px   fy = {self.fy:.3f} ± {self.std['fy']:.3f} px",
                 f"  cx = {self.cx:.3f} ± {self.std['cx']:.3f} px   cy = {self.cy:.3f} ± {self.std['cy']:.3f} px",
                 "  distortion (k1, k2, p1, p2, k3) = (" + ", ".join(f"{k:.5f}" for k in self.distortion) + ")",
                 f"  RMS reprojection error {self.rms_px:.3f} px; corners cover {100 * self.coverage:.0f} % of the "
                 "image",
                 "  view                              corners  RMS [px]  tilt [°]"]
        for v in self.views:
            lines.append(f"  {v.name:<34}{v.corners:>7}{v.rms_px:>10.3f}{v.tilt_deg:>10.1f}"
                         + ("   outlier" if v.outlier else ""))
        for name, why in self.skipped:
            lines.append(f"  skipped {name}: {why}")
        lines += [f"  warning: {w}" for w in self.warnings]
        return "\n".join(lines)


def detect_views(images, board: Board) -> tuple[list[tuple[str, BoardView]], list[tuple[str, str]], tuple[int, int]]:
    """The board in each ``(name, grey image)``: ``(found views, skipped (name, why), image size (w, h))``.

    Raises CalibrationError when the images differ in size, or none shows the board (saying what they show
    instead when that is another board)."""
    found, skipped, size = [], [], None
    diagnoses = []
    for name, gray in images:
        g = np.asarray(gray)
        if g.ndim != 2 or g.dtype != np.uint8:
            raise CalibrationError(f"{name}: expected a grey 8-bit image, got {g.dtype} {g.shape}")
        s = (g.shape[1], g.shape[0])
        if size is None:
            size = s
        elif s != size:
            raise CalibrationError(f"{name}: {s[0]}×{s[1]} px, the other images are {size[0]}×{size[1]}: "
                                   "calibrate one camera mode at a time")
        view = board.detect(g)
        if view is None:
            why = board.diagnose(g)
            if why is not None:
                diagnoses.append((name, why))
            skipped.append((name, why or f"no {board.kind} found"))
        else:
            found.append((name, view))
    if size is None:
        raise CalibrationError("no images given: pass the images of the board")
    if not found:
        raise no_board_error(board, skipped, diagnoses)
    return found, skipped, size


def no_board_error(board: Board, skipped, diagnoses) -> CalibrationError:
    """The error for a set of images none of which shows ``board``: a spec mismatch when some image shows
    another board, else a request for images that show it."""
    if diagnoses:
        detail = "; ".join(f"{n} {w}" for n, w in diagnoses[:3])
        return CalibrationError(f"the board spec does not match the images: the spec says {board.describe()} "
                                f"({board.spec}), but {detail}. Give the board's real size with --board")
    names = ", ".join(n for n, _ in skipped[:5]) + (" …" if len(skipped) > 5 else "")
    return CalibrationError(f"no image shows {board.describe()} ({names}): add images in which the whole board is "
                            "visible, sharp and evenly lit, or check --board")


def _coverage(views: list[BoardView], size: tuple[int, int]) -> float:
    gx, gy = COVERAGE_GRID
    hit = np.zeros((gy, gx), dtype=bool)
    for v in views:
        ix = np.clip((v.image_points[:, 0] / size[0] * gx).astype(int), 0, gx - 1)
        iy = np.clip((v.image_points[:, 1] / size[1] * gy).astype(int), 0, gy - 1)
        hit[iy, ix] = True
    return float(hit.mean())


def calibrate_intrinsics(images, board: Board, distortion: str = "standard") -> IntrinsicsResult:
    """Calibrate from ``images``: an iterable of ``(name, grey uint8 image)``. See the module docstring."""
    if distortion not in DISTORTION_MODELS:
        raise CalibrationError(f"distortion model {distortion!r}: expected one of {', '.join(DISTORTION_MODELS)}")
    found, skipped, size = detect_views(images, board)
    if len(found) < MIN_VIEWS:
        raise CalibrationError(
            f"only {len(found)} image(s) show the board, a calibration needs at least {MIN_VIEWS}: add views with "
            "the board at different places in the image, some tilted by 20–45° about its horizontal and its "
            "vertical axis")
    names = [n for n, _ in found]
    views = [v for _, v in found]
    obj = [v.object_points.astype(np.float32) for v in views]
    img = [v.image_points.astype(np.float32).reshape(-1, 1, 2) for v in views]
    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    out = cv2.calibrateCameraExtended(obj, img, size, None, None, flags=DISTORTION_MODELS[distortion],
                                      criteria=criteria)
    rms, K, dist, rvecs, tvecs, std_intr, _, per_view = out
    dist = np.zeros(5) if dist is None else np.concatenate([np.ravel(dist)[:5], np.zeros(5)])[:5]
    std = np.ravel(std_intr)
    std_d = {"fx": float(std[0]), "fy": float(std[1]), "cx": float(std[2]), "cy": float(std[3]),
             "k1": float(std[4]), "k2": float(std[5]), "p1": float(std[6]), "p2": float(std[7]), "k3": float(std[8])}

    # tilt of each view about the camera's x (normal's y component) and y axes (its x component)
    normals = np.array([cv2.Rodrigues(r)[0][:, 2] for r in rvecs])
    tilt = np.degrees(np.arccos(np.clip(np.abs(normals[:, 2]), 0.0, 1.0)))
    about_x = np.degrees(np.arcsin(np.clip(np.abs(normals[:, 1]), 0.0, 1.0))).max()
    about_y = np.degrees(np.arcsin(np.clip(np.abs(normals[:, 0]), 0.0, 1.0))).max()
    if max(about_x, about_y) < MIN_TILT_DEG:
        raise CalibrationError(
            f"all {len(views)} views are nearly fronto-parallel (the most tilted is {tilt.max():.0f}°): the focal "
            f"length trades against the board's distance. Add views with the board tilted by 20–45° about its "
            "horizontal and its vertical axis")
    for axis, reach, what in (("horizontal", about_x, "fy"), ("vertical", about_y, "fx")):
        if reach < MIN_TILT_DEG:
            raise CalibrationError(
                f"no view tilts the board about the image's {axis} axis by more than {reach:.0f}° (at least "
                f"{MIN_TILT_DEG:g}° is needed): {what} is not observable. Add views with the board turned by 20–45° "
                f"about its {axis} axis")
    f_std_pct = 100.0 * max(std_d["fx"] / K[0, 0], std_d["fy"] / K[1, 1])
    c_std = max(std_d["cx"], std_d["cy"])
    if not (f_std_pct <= MAX_FOCAL_STD_PCT and c_std <= MAX_CENTRE_STD_PX):  # NaN fails too
        raise CalibrationError(
            f"the views leave the intrinsics poorly determined (σ of the focal length {f_std_pct:.2f} %, of the "
            f"principal point {c_std:.1f} px; at most {MAX_FOCAL_STD_PCT:g} % and {MAX_CENTRE_STD_PX:g} px): add "
            "views that cover the whole image, closer and tilted")

    per_view = np.ravel(per_view)
    med = float(np.median(per_view))
    reports = [ViewReport(n, len(v), float(e), float(t), bool(e > max(3.0 * med, 0.5)))
               for n, v, e, t in zip(names, views, per_view, tilt)]
    coverage = _coverage(views, size)
    warnings = []
    if coverage < 0.5:
        warnings.append(f"the corners cover only {100 * coverage:.0f} % of the image: the distortion is "
                        "extrapolated near the edges; add views with the board near the image's corners")
    if any(r.outlier for r in reports):
        warnings.append("some views fit much worse than the others (outlier): check them for blur or a bent board")
    return IntrinsicsResult(
        width=int(size[0]), height=int(size[1]), fx=float(K[0, 0]), fy=float(K[1, 1]), cx=float(K[0, 2]),
        cy=float(K[1, 2]), distortion=tuple(float(k) for k in dist), distortion_model=distortion, rms_px=float(rms),
        coverage=coverage, std=std_d, board=board.spec, views=reports, skipped=skipped, warnings=warnings)
