"""Stereo calibration of one binocular pair (the paper's subsystem) from synchronised board images.

Owns `calibrate_stereo`: left/right image lists (paired by position) → the right camera's pose relative to
the left with `cv2.stereoCalibrate`, intrinsics fixed (calibrated here first, or given). The result is a
two-camera `Rig` in the left camera's frame, units of the board square (mm when `--square` is in mm).
Not here: one-camera intrinsics (`calibration.intrinsics`), whole-rig solves (`calibration.wand`, `.board`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from calibration.boards import BoardSpec, FloatArray
from calibration.intrinsics import MIN_VIEWS, BoardViews, calibrate_views, detect_views
from mvcap.errors import CalibrationError
from mvcap.geometry import Camera, Rig


@dataclass(frozen=True, eq=False)
class StereoResult:
    """Right-camera pose in the left frame: X_right = R X_left + T. `rms_px` is stereoCalibrate's RMS."""

    left: Camera
    right: Camera
    R: FloatArray
    T: FloatArray
    rms_px: float
    pairs_used: int

    @property
    def baseline(self) -> float:
        return float(np.linalg.norm(self.T))

    def rig(self, names: tuple[str, str] = ("left", "right")) -> Rig:
        left = Camera(names[0], 0, self.left.image_size, self.left.K, self.left.dist, np.eye(3), np.zeros(3))
        right = Camera(names[1], 1, self.right.image_size, self.right.K, self.right.dist, self.R, self.T)
        return Rig((left, right), ((0, 1),), name="stereo", meta={"calibration": {"stereo": self.summary()}})

    def summary(self) -> dict[str, Any]:
        rvec, _ = cv2.Rodrigues(self.R)
        return {
            "rms_px": self.rms_px,
            "pairs_used": self.pairs_used,
            "baseline": self.baseline,
            "T": self.T.tolist(),
            "rvec": rvec.ravel().tolist(),
        }


def _common(
    lv: BoardViews, rv: BoardViews, left: Sequence[str], right: Sequence[str]
) -> tuple[list[Any], list[Any], list[Any]]:
    """Board points seen in both images of each pair (rows matched by board coordinate)."""
    li = {n: i for i, n in enumerate(lv.names)}
    ri = {n: i for i, n in enumerate(rv.names)}
    obj, img_l, img_r = [], [], []
    for ln, rn in zip(left, right, strict=True):
        if str(ln) not in li or str(rn) not in ri:
            continue
        a, b = li[str(ln)], ri[str(rn)]
        keys_b = {tuple(np.round(p, 6)): j for j, p in enumerate(rv.object_points[b])}
        rows = [
            (i, keys_b[k])
            for i, p in enumerate(lv.object_points[a])
            if (k := tuple(np.round(p, 6))) in keys_b
        ]
        if len(rows) < 6:
            continue
        ia, ib = np.array(rows).T
        obj.append(lv.object_points[a][ia].astype(np.float32))
        img_l.append(lv.image_points[a][ia].astype(np.float32).reshape(-1, 1, 2))
        img_r.append(rv.image_points[b][ib].astype(np.float32).reshape(-1, 1, 2))
    return obj, img_l, img_r


def calibrate_stereo(
    left_images: Sequence[str | Path],
    right_images: Sequence[str | Path],
    board: BoardSpec,
    left_camera: Camera | None = None,
    right_camera: Camera | None = None,
) -> StereoResult:
    """Calibrate a pair; intrinsics of each side are calibrated from its own images unless given."""
    if len(left_images) != len(right_images):
        raise CalibrationError(
            f"--left has {len(left_images)} images but --right has {len(right_images)}; give them in pairs"
        )
    lv, rv = detect_views(left_images, board), detect_views(right_images, board)
    left = left_camera or calibrate_views(lv).camera("left")
    right = right_camera or calibrate_views(rv).camera("right", 1)
    obj, img_l, img_r = _common(lv, rv, [str(p) for p in left_images], [str(p) for p in right_images])
    if len(obj) < MIN_VIEWS:
        raise CalibrationError(
            f"the board was found in both images of only {len(obj)} pair(s), at least {MIN_VIEWS} are needed; "
            "take pairs where both cameras see the whole board"
        )
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-6)
    rms, _, _, _, _, R, T, _, _ = cv2.stereoCalibrate(
        obj,
        img_l,
        img_r,
        left.K.copy(),
        left.dist.copy(),
        right.K.copy(),
        right.dist.copy(),
        lv.image_size,
        criteria=criteria,
        flags=cv2.CALIB_FIX_INTRINSIC,
    )
    return StereoResult(
        left, right, np.asarray(R, np.float64), np.asarray(T, np.float64).ravel(), float(rms), len(obj)
    )
