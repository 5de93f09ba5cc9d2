"""Intrinsic calibration of one camera from images of a chessboard or ChArUco board.

Owns `calibrate_intrinsics` (images → K, distortion, RMS, per-view errors) and `IntrinsicsResult`, which turns
into a one-camera `Rig` that every `--intrinsics` option reads back. With the default flags it reproduces
OpenCV's own reference calibration of its stereo sample (findChessboardCorners + cornerSubPix + calibrateCamera,
flags = 0). Not here: corner detection (`calibration.boards`), extrinsics (`calibration.stereo`, `.wand`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from calibration.boards import BoardSpec, FloatArray, detect_corners, load_grey
from mvcap.errors import CalibrationError
from mvcap.geometry import Camera, Rig

MIN_VIEWS = 3


@dataclass(frozen=True, eq=False)
class BoardViews:
    """Board detections in a set of images: per used image, image points (N, 2) and board points (N, 3)."""

    image_size: tuple[int, int]
    names: list[str]
    image_points: list[FloatArray]
    object_points: list[FloatArray]
    missed: list[str] = field(default_factory=list)


def detect_views(images: Sequence[str | Path], board: BoardSpec) -> BoardViews:
    """Detect the board in every image; all images must have one size. Misses are listed, not fatal."""
    size: tuple[int, int] | None = None
    names: list[str] = []
    img_pts: list[FloatArray] = []
    obj_pts: list[FloatArray] = []
    missed: list[str] = []
    for path in images:
        grey = load_grey(path)
        this = (int(grey.shape[1]), int(grey.shape[0]))
        if size is None:
            size = this
        elif this != size:
            raise CalibrationError(
                f"{path}: image is {this[0]}x{this[1]} but the first one was {size[0]}x{size[1]}; "
                "give images of one camera at one resolution"
            )
        found = detect_corners(grey, board)
        if found is None:
            missed.append(str(path))
            continue
        names.append(str(path))
        img_pts.append(found[0])
        obj_pts.append(found[1])
    if size is None:
        raise CalibrationError("no images given")
    return BoardViews(size, names, img_pts, obj_pts, missed)


@dataclass(frozen=True, eq=False)
class IntrinsicsResult:
    """K (3, 3), dist (5,) OpenCV coefficients, RMS reprojection error (px) overall and per used view."""

    K: FloatArray
    dist: FloatArray
    image_size: tuple[int, int]
    rms_px: float
    per_view_rms_px: list[float]
    views: BoardViews

    def camera(self, name: str = "cam0", camera_id: int = 0) -> Camera:
        return Camera(name, camera_id, self.image_size, self.K, self.dist, np.eye(3), np.zeros(3))

    def summary(self) -> dict[str, Any]:
        return {
            "image_size": list(self.image_size),
            "K": self.K.tolist(),
            "dist": self.dist.tolist(),
            "rms_px": self.rms_px,
            "views_used": len(self.views.names),
            "views_missed": self.views.missed,
            "per_view_rms_px": dict(zip(self.views.names, self.per_view_rms_px, strict=True)),
        }

    def rig(self, name: str = "cam0") -> Rig:
        """A one-camera rig (identity pose) whose `meta["calibration"]["intrinsics"]` holds this summary."""
        return Rig(
            (self.camera(name),), name=name, meta={"calibration": {"intrinsics": {name: self.summary()}}}
        )


def _view_rms(views: BoardViews, K: FloatArray, dist: FloatArray, rvecs: Any, tvecs: Any) -> list[float]:
    out = []
    for img, obj, rv, tv in zip(views.image_points, views.object_points, rvecs, tvecs, strict=True):
        uv, _ = cv2.projectPoints(obj, rv, tv, K, dist)
        out.append(float(np.sqrt(np.mean(np.sum((uv.reshape(-1, 2) - img) ** 2, axis=1)))))
    return out


def calibrate_views(views: BoardViews, flags: int = 0) -> IntrinsicsResult:
    """`cv2.calibrateCamera` on detected views (flags as OpenCV's, 0 = 5-coefficient model, all free)."""
    if len(views.names) < MIN_VIEWS:
        raise CalibrationError(
            f"the board was found in {len(views.names)} image(s), at least {MIN_VIEWS} are needed; "
            f"check --board (inner corners for a chessboard) and take more images "
            f"(missed: {', '.join(views.missed[:5]) or 'none'})"
        )
    obj = [o.astype(np.float32) for o in views.object_points]
    img = [i.astype(np.float32).reshape(-1, 1, 2) for i in views.image_points]
    rms, K_raw, dist_raw, rvecs, tvecs = cv2.calibrateCamera(
        obj, img, views.image_size, None, None, flags=flags
    )
    K: FloatArray = np.asarray(K_raw, dtype=np.float64)
    dist: FloatArray = np.asarray(dist_raw, dtype=np.float64).ravel()
    return IntrinsicsResult(
        K, dist, views.image_size, float(rms), _view_rms(views, K, dist, rvecs, tvecs), views
    )


def calibrate_intrinsics(images: Sequence[str | Path], board: BoardSpec, flags: int = 0) -> IntrinsicsResult:
    """Detect the board in `images` and calibrate one camera (see module docstring)."""
    return calibrate_views(detect_views(images, board), flags)
