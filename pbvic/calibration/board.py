"""Calibration boards: the spec that names one, its detection in an image (OpenCV's own detectors) and its
printable image (which the simulation also renders).

Specs (sizes in squares and millimetres)::

    checkerboard:10x7:30                  10×7 squares of 30 mm (9×6 inner corners)
    charuco:8x6:40:30[:DICT_5X5_100]      8×6 squares of 40 mm, ArUco markers of 30 mm (default dictionary
                                          DICT_5X5_100); append ":legacy" for boards made by OpenCV < 4.6

Board frame (both kinds, OpenCV's ChArUco convention): origin at the outer corner of the top-left square
(black), x along a row of squares, y down the columns, z into the board; corner ``k`` (row-major over the
inner corners) lies at ``((k mod (cols−1) + 1)·s, (k div (cols−1) + 1)·s, 0)``.

A checkerboard's corners are found by ``findChessboardCornersSB``, which may return them in either of the
pattern's two 180°-turned orders; the order is fixed here by the colour of the squares (the top-left one is
black), which works when the board has an even and an odd number of squares (``orientation_unique``).
ChArUco corners carry ids, so any view of enough of the board works.
"""

from __future__ import annotations

import re
from abc import ABC, abstractmethod
from dataclasses import dataclass

import cv2
import numpy as np

from . import CalibrationError

__all__ = ["BoardView", "Board", "Checkerboard", "CharucoBoard", "parse_board", "SPEC_HELP"]

SPEC_HELP = ("expected checkerboard:COLSxROWS:SQUARE_MM (counted in squares, e.g. checkerboard:10x7:30) or "
             "charuco:COLSxROWS:SQUARE_MM:MARKER_MM[:DICTIONARY][:legacy] (e.g. charuco:8x6:40:30:DICT_5X5_100)")

#: fewest ChArUco corners a view must show to be used
MIN_CHARUCO_CORNERS = 6
#: grey-level difference between white and black squares below which a checkerboard's order is not trusted
_MIN_CONTRAST = 20.0


@dataclass(frozen=True)
class BoardView:
    """The board's corners found in one image: ``ids`` (N,), ``object_points`` (N×3, board frame [m]),
    ``image_points`` (N×2, OpenCV pixel-index convention)."""

    ids: np.ndarray
    object_points: np.ndarray
    image_points: np.ndarray

    def __len__(self) -> int:
        return int(self.ids.size)


@dataclass(frozen=True)
class Board(ABC):
    cols: int
    rows: int
    square_m: float

    kind = "board"

    def __post_init__(self):
        if not (3 <= self.cols <= 100 and 3 <= self.rows <= 100):
            raise CalibrationError(f"board: {self.cols}x{self.rows} squares: expected 3 to 100 squares each way")
        if not (0.0 < self.square_m <= 1.0):
            raise CalibrationError(f"board: square of {self.square_m * 1e3:g} mm: expected 0 < size <= 1000 mm")

    # --- geometry -------------------------------------------------------------------------------------------
    @property
    def inner(self) -> tuple[int, int]:
        """Inner corners per row and per column (OpenCV's ``patternSize``)."""
        return self.cols - 1, self.rows - 1

    @property
    def corner_count(self) -> int:
        return (self.cols - 1) * (self.rows - 1)

    def corner_points(self, ids=None) -> np.ndarray:
        """Board-frame corners (N×3) of ``ids`` (default: all, in id order)."""
        ids = np.arange(self.corner_count) if ids is None else np.asarray(ids, dtype=int)
        n = self.cols - 1
        return np.column_stack([(ids % n + 1) * self.square_m, (ids // n + 1) * self.square_m, np.zeros(ids.size)])

    @property
    def orientation_unique(self) -> bool:
        """True when every view gives the same board frame (not one of two 180°-turned ones)."""
        return True

    @property
    def size_m(self) -> tuple[float, float]:
        """Width and height of the squares' area [m] (without the margin)."""
        return self.cols * self.square_m, self.rows * self.square_m

    @property
    def margin_m(self) -> float:
        """The white margin printed around the squares (one square: the detectors want a quiet zone)."""
        return self.square_m

    @property
    @abstractmethod
    def spec(self) -> str:
        """The spec string that names this board (``parse_board(b.spec) == b``)."""

    @abstractmethod
    def describe(self) -> str:
        """The board in words, for reports and errors."""

    @abstractmethod
    def image(self, px_per_square: int = 40) -> tuple[np.ndarray, float, float]:
        """The printable board with a white margin of one square: ``(grey image, pixel size [m], offset
        [m])``, the board frame's origin lying at ``(offset, offset)`` in the image frame (top-left corner
        of the image, x right, y down)."""

    @abstractmethod
    def detect(self, gray: np.ndarray) -> BoardView | None:
        """The board's corners in a grey image, or None when it is not found."""

    @abstractmethod
    def diagnose(self, gray: np.ndarray) -> str | None:
        """What the image shows instead of this board, if it shows another board (for the error message)."""


def _mm(x: float) -> str:
    return f"{x * 1e3:g}"


def _largest_checkerboard(gray: np.ndarray) -> tuple[int, int] | None:
    """Squares (a, b), a ≥ b, of the largest checkerboard pattern in the image, or None."""
    ok, _, meta = cv2.findChessboardCornersSBWithMeta(gray, (3, 3), cv2.CALIB_CB_LARGER)
    if not ok or meta is None:
        return None
    a, b = sorted(meta.shape, reverse=True)
    return a + 1, b + 1


@dataclass(frozen=True)
class Checkerboard(Board):
    kind = "checkerboard"

    @property
    def spec(self) -> str:
        return f"checkerboard:{self.cols}x{self.rows}:{_mm(self.square_m)}"

    def describe(self) -> str:
        return f"a checkerboard of {self.cols}×{self.rows} squares of {_mm(self.square_m)} mm"

    @property
    def orientation_unique(self) -> bool:
        # turned by 180°, square (i, j) lands on (cols−1−i, rows−1−j): the colours swap iff cols + rows is odd
        return (self.cols + self.rows) % 2 == 1

    def image(self, px_per_square: int = 40) -> tuple[np.ndarray, float, float]:
        p = int(px_per_square)
        i, j = np.meshgrid(np.arange(self.cols), np.arange(self.rows))
        squares = np.where((i + j) % 2 == 0, 0, 255).astype(np.uint8)
        board = np.kron(squares, np.ones((p, p), dtype=np.uint8))
        img = np.full(((self.rows + 2) * p, (self.cols + 2) * p), 255, dtype=np.uint8)
        img[p:-p, p:-p] = board
        return img, self.square_m / p, self.margin_m

    def detect(self, gray: np.ndarray) -> BoardView | None:
        ok, corners = cv2.findChessboardCornersSB(gray, self.inner, flags=cv2.CALIB_CB_ACCURACY)
        if not ok:
            return None
        uv = corners.reshape(-1, 2).astype(float)
        order = self._orientation(gray, uv)
        if order is None:
            return None
        if order < 0:
            uv = uv[::-1].copy()
        ids = np.arange(self.corner_count)
        return BoardView(ids, self.corner_points(ids), uv)

    def _orientation(self, gray: np.ndarray, uv: np.ndarray) -> int | None:
        """+1 if corner 0 is next to the black top-left square, −1 if the order is turned by 180°, None if
        the squares' colours do not say (too little contrast, or a board whose turn looks the same)."""
        H, _ = cv2.findHomography(self.corner_points()[:, :2], uv, 0)
        if H is None:
            return None
        i, j = np.meshgrid(np.arange(self.cols), np.arange(self.rows))
        centres = np.column_stack([(i.ravel() + 0.5) * self.square_m, (j.ravel() + 0.5) * self.square_m])
        px = cv2.perspectiveTransform(centres.reshape(-1, 1, 2), H).reshape(-1, 2)
        blurred = cv2.blur(gray, (3, 3)).astype(float)
        u, v = np.rint(px[:, 0]).astype(int), np.rint(px[:, 1]).astype(int)
        inside = (u >= 0) & (u < gray.shape[1]) & (v >= 0) & (v < gray.shape[0])
        black = ((i.ravel() + j.ravel()) % 2 == 0)
        if not (np.any(inside & black) and np.any(inside & ~black)):
            return None
        level = blurred[v[inside], u[inside]]
        contrast = level[~black[inside]].mean() - level[black[inside]].mean()
        if not self.orientation_unique:
            return 1 if contrast > _MIN_CONTRAST else None
        if abs(contrast) < _MIN_CONTRAST:
            return None
        return 1 if contrast > 0 else -1

    def diagnose(self, gray: np.ndarray) -> str | None:
        found = _largest_checkerboard(gray)
        if found is None:
            return None
        if sorted(found) == sorted((self.cols, self.rows)):
            return "shows the board, but not clearly enough to find every corner in order"
        return (f"shows a checkerboard of {found[0]}×{found[1]} squares, not {self.cols}×{self.rows} "
                "(or the board lies partly outside the image)")


@dataclass(frozen=True)
class CharucoBoard(Board):
    marker_m: float = 0.0
    dictionary: str = "DICT_5X5_100"
    legacy: bool = False

    kind = "charuco"

    def __post_init__(self):
        super().__post_init__()
        if not (0.0 < self.marker_m < self.square_m):
            raise CalibrationError(f"board: marker of {_mm(self.marker_m)} mm: expected a marker smaller than the "
                                   f"{_mm(self.square_m)} mm square")
        if not self.dictionary.startswith("DICT_") or not hasattr(cv2.aruco, self.dictionary):
            names = ", ".join(n for n in dir(cv2.aruco) if n.startswith("DICT_"))
            raise CalibrationError(f"board: unknown ArUco dictionary {self.dictionary!r}: expected one of {names}")
        markers = (self.cols * self.rows) // 2
        dict_size = int(self._dictionary().bytesList.shape[0])
        if markers > dict_size:
            raise CalibrationError(f"board: {self.cols}x{self.rows} squares need {markers} markers, "
                                   f"{self.dictionary} has {dict_size}: take a larger dictionary")

    def _dictionary(self):
        return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))

    def _cv_board(self):
        b = cv2.aruco.CharucoBoard((self.cols, self.rows), self.square_m, self.marker_m, self._dictionary())
        b.setLegacyPattern(self.legacy)
        return b

    @property
    def spec(self) -> str:
        s = f"charuco:{self.cols}x{self.rows}:{_mm(self.square_m)}:{_mm(self.marker_m)}:{self.dictionary}"
        return s + (":legacy" if self.legacy else "")

    def describe(self) -> str:
        return (f"a ChArUco board of {self.cols}×{self.rows} squares of {_mm(self.square_m)} mm with "
                f"{_mm(self.marker_m)} mm {self.dictionary} markers" + (" (legacy pattern)" if self.legacy else ""))

    def image(self, px_per_square: int = 40) -> tuple[np.ndarray, float, float]:
        p = int(px_per_square)
        img = self._cv_board().generateImage(((self.cols + 2) * p, (self.rows + 2) * p), marginSize=p)
        return img, self.square_m / p, self.margin_m

    def _detector(self):
        det = getattr(self, "_det", None)
        if det is None:
            det = cv2.aruco.CharucoDetector(self._cv_board())
            object.__setattr__(self, "_det", det)
        return det

    def detect(self, gray: np.ndarray) -> BoardView | None:
        corners, ids, _, _ = self._detector().detectBoard(gray)
        if ids is None or len(ids) < MIN_CHARUCO_CORNERS:
            return None
        ids = ids.ravel().astype(int)
        if self._cv_board().checkCharucoCornersCollinear(ids.reshape(-1, 1).astype(np.int32)):
            return None
        order = np.argsort(ids)
        ids = ids[order]
        return BoardView(ids, self.corner_points(ids), corners.reshape(-1, 2).astype(float)[order])

    def diagnose(self, gray: np.ndarray) -> str | None:
        _, corner_ids, _, marker_ids = self._detector().detectBoard(gray)
        n_markers = 0 if marker_ids is None else len(marker_ids)
        if n_markers:
            top = int(np.max(marker_ids))
            n_board = (self.cols * self.rows) // 2
            if top >= n_board:
                return (f"shows {self.dictionary} markers with ids up to {top}, more than this board's {n_board}: "
                        "a larger board than the spec's")
            n = 0 if corner_ids is None else len(corner_ids)
            return (f"shows {n_markers} {self.dictionary} markers but only {n} of this board's corners: check the "
                    "square and marker sizes, and ':legacy' for boards from OpenCV < 4.6 or calib.io")
        found = _largest_checkerboard(gray)
        if found is not None:
            return f"shows a plain checkerboard of {found[0]}×{found[1]} squares, no {self.dictionary} markers"
        return None


_SPEC = re.compile(r"(checkerboard|charuco):(\d+)x(\d+):([0-9.]+)(?:mm)?(?::([0-9.]+)(?:mm)?)?"
                   r"(?::(DICT_\w+))?(?::(legacy))?", re.IGNORECASE)


def parse_board(text: str) -> Board:
    """The board a spec string names (see the module docstring); a malformed spec raises CalibrationError."""
    m = _SPEC.fullmatch(str(text).strip())
    if m is None:
        raise CalibrationError(f"--board {text!r}: {SPEC_HELP}")
    kind, cols, rows, square, marker, dictionary, legacy = m.groups()
    try:
        square_m = float(square) * 1e-3
        marker_m = float(marker) * 1e-3 if marker is not None else None
    except ValueError:
        raise CalibrationError(f"--board {text!r}: {SPEC_HELP}") from None
    if kind.lower() == "checkerboard":
        if marker is not None or dictionary is not None or legacy is not None:
            raise CalibrationError(f"--board {text!r}: a checkerboard has no markers: {SPEC_HELP}")
        return Checkerboard(int(cols), int(rows), square_m)
    if marker_m is None:
        raise CalibrationError(f"--board {text!r}: a ChArUco board needs its marker size: {SPEC_HELP}")
    return CharucoBoard(int(cols), int(rows), square_m, marker_m, (dictionary or "DICT_5X5_100").upper(),
                        legacy is not None)
