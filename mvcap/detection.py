"""Marker detection: bright blobs in one 8-bit mono frame → sub-pixel centroids (`Blobs2D`).

Owns the per-frame 2D stage: threshold, external contours (cv2.findContours), then for each blob the
grey-level, background-subtracted moments of its region of interest: intensity-weighted centroid, area,
radius, roundness and peak. Blobs too small (noise, hot pixels), too large (lamps, reflections of the floor)
or too elongated (streaks) are rejected. Two touching markers make one blob with a large area and low
roundness: it is flagged `merged` and, when it is clearly two (elongation ≥ `split_elongation`), split into
two centroids along its major axis.

Not here: undistortion (`mvcap.geometry.Camera.undistort_px`), matching blobs to markers (`fusion`).
Measured on the mock (see `bench/detect_render.py`): ≈ 0.02 px mean centroid error at the default noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from mvcap.errors import ConfigError
from mvcap.messages import Blobs2D

FloatArray = NDArray[np.float64]
ImageU8 = NDArray[np.uint8]

_DILATE = np.ones((3, 3), np.uint8)


@dataclass(frozen=True)
class DetectionConfig:
    """Detector settings; defaults suit the mock cameras and a typical IR mocap camera.

    `threshold`: grey level a pixel must exceed to belong to a blob. `min_area_px` / `max_area_px`: accepted
    pixel counts above threshold. `max_elongation`: reject blobs whose major/minor axis ratio exceeds it.
    `merge_elongation`: flag blobs at least this elongated as merged markers; those between `split_elongation`
    and `max_split_elongation` look like two touching discs (two equal ones give √5 ≈ 2.24) and are split.
    `roi_pad_px`: margin around the thresholded blob whose grey levels still count (the blob's soft edge).
    `background` / `noise_sigma`: the frame's dark level and noise; None = estimate from the frame.
    `floor_sigmas`: grey levels up to background + floor_sigmas · noise do not weigh in the centroid.
    """

    threshold: int = 60
    min_area_px: float = 4.0
    max_area_px: float = 400.0
    max_elongation: float = 3.0
    merge_elongation: float = 1.5
    split_elongation: float = 1.8
    max_split_elongation: float = 2.8
    roi_pad_px: int = 2
    background: float | None = None
    noise_sigma: float | None = None
    floor_sigmas: float = 2.5

    def __post_init__(self) -> None:
        if not 0 < self.threshold < 255:
            raise ConfigError(f"detection threshold must be between 1 and 254 grey levels, got {self.threshold}")
        if not 0 <= self.min_area_px <= self.max_area_px:
            raise ConfigError(
                f"detection areas: need 0 ≤ min_area_px ≤ max_area_px, got {self.min_area_px}, {self.max_area_px}"
            )
        if not 1.0 <= self.merge_elongation <= self.split_elongation:
            raise ConfigError("detection: need 1 ≤ merge_elongation ≤ split_elongation")
        if self.roi_pad_px < 0:
            raise ConfigError(f"detection roi_pad_px must be ≥ 0, got {self.roi_pad_px}")


def _floor(image: ImageU8, config: DetectionConfig) -> int:
    """Grey level below which pixels carry no weight: background + floor_sigmas · noise, below threshold."""
    if config.background is None or config.noise_sigma is None:
        mean, std = cv2.meanStdDev(image[::8, ::8])
        bg = float(mean[0, 0]) if config.background is None else config.background
        sigma = float(std[0, 0]) if config.noise_sigma is None else config.noise_sigma
    else:
        bg, sigma = config.background, config.noise_sigma
    return int(min(config.threshold - 1, round(bg + config.floor_sigmas * sigma)))


def _shape(m: dict[str, float]) -> tuple[float, float]:
    """Roundness (minor/major axis, 1 = round) and the major-axis angle (rad) from central moments."""
    a, b, c = m["mu20"], m["mu11"], m["mu02"]
    half_diff = math.hypot((a - c) / 2, b)
    mean = (a + c) / 2
    lam1, lam2 = mean + half_diff, max(mean - half_diff, 0.0)
    roundness = math.sqrt(lam2 / lam1) if lam1 > 0 else 1.0
    return roundness, 0.5 * math.atan2(2 * b, a - c)


def _split(weights: FloatArray, cx: float, cy: float, angle: float) -> list[tuple[float, float]]:
    """Two centroids (ROI coords) of a merged blob: its halves either side of the minor axis."""
    h, w = weights.shape
    ys, xs = np.mgrid[0:h, 0:w]
    side = (xs - cx) * math.cos(angle) + (ys - cy) * math.sin(angle) > 0
    out = []
    for half in (side, ~side):
        wt = np.where(half, weights, 0.0)
        total = float(wt.sum())
        if total <= 0:
            return [(cx, cy)]
        out.append((float((wt * xs).sum() / total), float((wt * ys).sum() / total)))
    return out


class _Rows:
    """Column accumulator for Blobs2D."""

    def __init__(self) -> None:
        self.x: list[float] = []
        self.y: list[float] = []
        self.area: list[float] = []
        self.radius: list[float] = []
        self.roundness: list[float] = []
        self.peak: list[float] = []
        self.merged: list[bool] = []

    def add(self, x: float, y: float, area: float, roundness: float, peak: float, merged: bool) -> None:
        self.x.append(x)
        self.y.append(y)
        self.area.append(area)
        self.radius.append(math.sqrt(area / math.pi))
        self.roundness.append(roundness)
        self.peak.append(peak)
        self.merged.append(merged)

    def blobs(self, camera_id: int, frame_index: int, t_ns: int) -> Blobs2D:
        xy = np.column_stack([self.x, self.y]) if self.x else np.zeros((0, 2))
        order = np.lexsort((xy[:, 0], xy[:, 1])) if self.x else np.zeros(0, dtype=np.int64)
        return Blobs2D(
            camera_id=camera_id,
            frame_index=frame_index,
            t_ns=t_ns,
            xy_px=xy[order],
            area_px=np.asarray(self.area, dtype=np.float64)[order],
            radius_px=np.asarray(self.radius, dtype=np.float64)[order],
            roundness=np.asarray(self.roundness, dtype=np.float64)[order],
            peak=np.asarray(self.peak, dtype=np.float64)[order],
            merged=np.asarray(self.merged, dtype=bool)[order],
        )


def _crowded(rects: NDArray[np.int64], pad: int) -> list[bool]:
    """Per blob: does another blob's bounding box reach into its ROI (padded by `pad`)? One (N, N) test."""
    x0, y0 = rects[:, 0] - pad, rects[:, 1] - pad
    x1, y1 = rects[:, 0] + rects[:, 2] + pad, rects[:, 1] + rects[:, 3] + pad
    r = rects
    hit = (r[None, :, 0] < x1[:, None]) & (r[None, :, 0] + r[None, :, 2] > x0[:, None])
    hit &= (r[None, :, 1] < y1[:, None]) & (r[None, :, 1] + r[None, :, 3] > y0[:, None])
    np.fill_diagonal(hit, False)
    return [bool(v) for v in hit.any(axis=1)]


def detect_blobs(
    image: ImageU8,
    camera_id: int,
    frame_index: int,
    t_ns: int,
    config: DetectionConfig | None = None,
) -> Blobs2D:
    """Blobs of one (H, W) uint8 frame, in distorted pixel coordinates (pixel centres at integers)."""
    cfg = config or DetectionConfig()
    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim != 2:
        raise ConfigError(f"detect_blobs needs an (H, W) uint8 mono image, got {img.dtype} {img.shape}")
    _, binary = cv2.threshold(img, cfg.threshold, 255, cv2.THRESH_BINARY)
    contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    rows = _Rows()
    if not contours:
        return rows.blobs(camera_id, frame_index, t_ns)
    rects = np.array([cv2.boundingRect(c) for c in contours], dtype=np.int64)
    floor = _floor(img, cfg)
    h_img, w_img = img.shape
    pad = cfg.roi_pad_px
    crowded = _crowded(rects, pad)
    for i, (x, y, w, h) in enumerate(rects.tolist()):
        if w * h < cfg.min_area_px:
            continue
        area = float(cv2.countNonZero(binary[y : y + h, x : x + w]))
        if not cfg.min_area_px <= area <= cfg.max_area_px:
            continue
        x0, y0 = max(x - pad, 0), max(y - pad, 0)
        x1, y1 = min(x + w + pad, w_img), min(y + h + pad, h_img)
        roi = img[y0:y1, x0:x1]
        weights = cv2.subtract(roi, floor)
        if crowded[i]:
            mask = np.zeros_like(roi)
            cv2.drawContours(mask, contours, i, 255, -1, offset=(-x0, -y0))
            weights = cv2.bitwise_and(weights, cv2.dilate(mask, _DILATE, iterations=max(pad, 1)))
        m = cv2.moments(weights)
        if m["m00"] <= 0:
            continue
        roundness, angle = _shape(m)
        if roundness * cfg.max_elongation < 1.0:
            continue
        cx, cy = m["m10"] / m["m00"], m["m01"] / m["m00"]
        peak = float(roi.max())
        merged = roundness * cfg.merge_elongation < 1.0
        if merged and roundness * cfg.split_elongation <= 1.0 <= roundness * cfg.max_split_elongation:
            for px, py in _split(weights.astype(np.float64), cx, cy, angle):
                rows.add(x0 + px, y0 + py, area / 2, roundness, peak, True)
            continue
        rows.add(x0 + cx, y0 + cy, area, roundness, peak, merged)
    return rows.blobs(camera_id, frame_index, t_ns)
