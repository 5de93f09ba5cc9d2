"""Calibration boards: chessboard and ChArUco specifications and their corner detection in images.

Owns `BoardSpec` (pattern, size, square, marker, dictionary), `parse_board_size`, `detect_corners` (one image →
image points and the matching board points) and `load_grey` (read an image file, with a useful error).
Not here: solving intrinsics (`calibration.intrinsics`) or stereo (`calibration.stereo`).

Chessboard sizes count INNER corners (OpenCV's convention: a 9x6 board has 10 × 7 squares). ChArUco sizes count
squares (a 5x7 ChArUco board has 4 × 6 inner corners). Board points are in `square` units (mm when the square is
given in mm), with z = 0.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from mvcap.errors import ConfigError, DataFileError

FloatArray = NDArray[np.float64]
Pattern = Literal["chessboard", "charuco"]

# cornerSubPix settings of OpenCV's own calibration test (modules/python/test/test_calibration.py).
SUBPIX_WINDOW = (5, 5)
SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 0.1)


def parse_board_size(text: str, what: str = "--board") -> tuple[int, int]:
    """'9x6' → (9, 6). Raises ConfigError naming the argument."""
    parts = text.lower().replace("×", "x").split("x")
    try:
        cols, rows = (int(p) for p in parts)
    except ValueError as err:
        raise ConfigError(f"{what}: expected COLSxROWS such as 9x6, got {text!r}") from err
    if cols < 2 or rows < 2:
        raise ConfigError(f"{what}: a board needs at least 2x2 corners, got {text!r}")
    return cols, rows


@dataclass(frozen=True)
class BoardSpec:
    """A planar target. `size` is inner corners (chessboard) or squares (ChArUco), as (columns, rows)."""

    pattern: Pattern
    size: tuple[int, int]
    square: float = 1.0
    marker: float = 0.0  # ChArUco marker side, same unit as `square`; 0 → 0.75 × square
    dictionary: str = "DICT_4X4_50"

    def __post_init__(self) -> None:
        if self.pattern not in ("chessboard", "charuco"):
            raise ConfigError(f"--pattern: expected chessboard or charuco, got {self.pattern!r}")
        if self.square <= 0:
            raise ConfigError(f"--square: must be positive, got {self.square}")

    @property
    def marker_size(self) -> float:
        return self.marker if self.marker > 0 else 0.75 * self.square

    def object_points(self) -> FloatArray:
        """All board corners (N, 3) in square units, row-major, z = 0 (chessboard order of OpenCV)."""
        cols, rows = self.size if self.pattern == "chessboard" else (self.size[0] - 1, self.size[1] - 1)
        grid = np.zeros((rows * cols, 3))
        grid[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2)
        return grid * self.square

    def charuco_board(self) -> Any:
        name = self.dictionary.upper()
        if not name.startswith("DICT_"):
            name = "DICT_" + name
        code = getattr(cv2.aruco, name, None)
        if code is None:
            raise ConfigError(f"--dict: unknown ArUco dictionary {self.dictionary!r} (e.g. DICT_4X4_50)")
        dictionary = cv2.aruco.getPredefinedDictionary(code)
        return cv2.aruco.CharucoBoard(self.size, self.square, self.marker_size, dictionary)


def load_grey(path: str | Path) -> NDArray[np.uint8]:
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise DataFileError(path, "cannot be read as an image (missing, or not PNG/JPEG/...)")
    return np.asarray(image, dtype=np.uint8)


def detect_corners(image: NDArray[np.uint8], board: BoardSpec) -> tuple[FloatArray, FloatArray] | None:
    """Find the board in a grey image: image points (N, 2) px and board points (N, 3), or None if not found.

    Chessboard: `findChessboardCorners` + `cornerSubPix` (5×5, 30 iterations, eps 0.1), all corners or none.
    ChArUco: `CharucoDetector.detectBoard`; a partial board is accepted with at least 6 corners.
    """
    if board.pattern == "chessboard":
        found, corners = cv2.findChessboardCorners(image, board.size)
        if not found:
            return None
        corners = cv2.cornerSubPix(image, corners, SUBPIX_WINDOW, (-1, -1), SUBPIX_CRITERIA)
        return np.asarray(corners.reshape(-1, 2), dtype=np.float64), board.object_points()
    cb = board.charuco_board()
    detector = cv2.aruco.CharucoDetector(cb)
    ch_corners, ch_ids, _, _ = detector.detectBoard(image)
    if ch_ids is None or len(ch_ids) < 6:
        return None
    obj, img = cb.matchImagePoints(ch_corners, ch_ids)
    return np.asarray(img.reshape(-1, 2), dtype=np.float64), np.asarray(obj.reshape(-1, 3), dtype=np.float64)
