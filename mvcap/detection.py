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
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from mvcap.errors import ConfigError
from mvcap.messages import Blobs2D

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]
ImageU8 = NDArray[np.uint8]

_DILATE = np.ones((3, 3), np.uint8)
_HALF = 6
_WINDOW = 2 * _HALF + 1  # fixed window of the batched path: blobs up to 9 px across with a 2 px margin
_GRID = np.arange(_WINDOW, dtype=np.float64)  # window pixel coordinates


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
            raise ConfigError(
                f"detection threshold must be between 1 and 254 grey levels, got {self.threshold}"
            )
        if not 0 <= self.min_area_px <= self.max_area_px:
            raise ConfigError(
                f"detection areas: need 0 ≤ min_area_px ≤ max_area_px, got {self.min_area_px}, {self.max_area_px}"
            )
        if not 1.0 <= self.merge_elongation <= self.split_elongation:
            raise ConfigError("detection: need 1 ≤ merge_elongation ≤ split_elongation")
        if self.roi_pad_px < 0:
            raise ConfigError(f"detection roi_pad_px must be ≥ 0, got {self.roi_pad_px}")


_DEFAULT_CONFIG = DetectionConfig()  # frozen: one shared instance spares a validation per frame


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
    """Column accumulator for Blobs2D: array chunks from the batched path, then single rows, in that order."""

    def __init__(self) -> None:
        self.chunks: list[tuple[NDArray[Any], ...]] = []  # (x, y, area, roundness, peak, merged)
        self.singles: list[tuple[float, float, float, float, float, bool]] = []

    def add(self, x: float, y: float, area: float, roundness: float, peak: float, merged: bool) -> None:
        self.singles.append((x, y, area, roundness, peak, merged))

    def extend(
        self,
        x: FloatArray,
        y: FloatArray,
        area: FloatArray,
        roundness: FloatArray,
        peak: FloatArray,
        merged: BoolArray,
    ) -> None:
        self.chunks.append((x, y, area, roundness, peak, merged))

    def blobs(self, camera_id: int, frame_index: int, t_ns: int) -> Blobs2D:
        chunks = list(self.chunks)
        if self.singles:
            chunks.append(tuple(np.array(column) for column in zip(*self.singles, strict=True)))
        if not chunks:
            return Blobs2D(camera_id, frame_index, t_ns, np.zeros((0, 2)))
        cols: list[NDArray[Any]] = (
            list(chunks[0]) if len(chunks) == 1 else [np.concatenate(c) for c in zip(*chunks, strict=True)]
        )
        x, y, area, roundness, peak, merged = cols
        order = np.lexsort((x, y))
        area_px = np.asarray(area, dtype=np.float64)[order]
        return Blobs2D(
            camera_id=camera_id,
            frame_index=frame_index,
            t_ns=t_ns,
            xy_px=np.stack(
                [np.asarray(x, dtype=np.float64)[order], np.asarray(y, dtype=np.float64)[order]], axis=1
            ),
            area_px=area_px,
            radius_px=np.sqrt(area_px / math.pi),
            roundness=np.asarray(roundness, dtype=np.float64)[order],
            peak=np.asarray(peak, dtype=np.float64)[order],
            merged=np.asarray(merged, dtype=bool)[order],
        )


def _crowded(x0: IntArray, y0: IntArray, x1: IntArray, y1: IntArray, rects: IntArray) -> BoolArray:
    """(N,): does another blob's bounding box reach into blob i's window [x0, x1) × [y0, y1)?"""
    r = rects
    hit = (r[None, :, 0] < x1[:, None]) & (r[None, :, 0] + r[None, :, 2] > x0[:, None])
    hit &= (r[None, :, 1] < y1[:, None]) & (r[None, :, 1] + r[None, :, 3] > y0[:, None])
    np.fill_diagonal(hit, False)
    return np.asarray(hit.any(axis=1), dtype=np.bool_)


@dataclass
class _Frame:
    """One frame being detected: image, threshold mask, contours and their bounding boxes (N, 4)."""

    img: ImageU8
    binary: ImageU8
    contours: Sequence[Any]
    rects: IntArray
    floor: int
    cfg: DetectionConfig


def _classify(
    f: _Frame, rows: _Rows, centre: tuple[float, float], area: float, m: dict[str, float], peak: float
) -> bool:
    """Apply the shape rules to one measured blob and add it; False when it needs the split (slow) path."""
    roundness, _ = _shape(m)
    if roundness * f.cfg.max_elongation < 1.0:
        return True
    merged = roundness * f.cfg.merge_elongation < 1.0
    if merged and roundness * f.cfg.split_elongation <= 1.0 <= roundness * f.cfg.max_split_elongation:
        return False
    rows.add(centre[0], centre[1], area, roundness, peak, merged)
    return True


def _one_blob(f: _Frame, i: int, crowded: bool, rows: _Rows) -> None:
    """Measure blob i on its own padded ROI (masked by its contour if crowded); split it if it is two."""
    x, y, w, h = (int(v) for v in f.rects[i])
    area = float(cv2.countNonZero(f.binary[y : y + h, x : x + w]))
    if not f.cfg.min_area_px <= area <= f.cfg.max_area_px:
        return
    pad = f.cfg.roi_pad_px
    x0, y0 = max(x - pad, 0), max(y - pad, 0)
    roi = f.img[y0 : y + h + pad, x0 : x + w + pad]
    weights = cv2.subtract(roi, f.floor)  # type: ignore[call-overload]  # scalar form missing from cv2 stubs
    if crowded:
        mask = np.zeros_like(roi)
        cv2.drawContours(mask, f.contours, i, 255, -1, offset=(-x0, -y0))
        weights = cv2.bitwise_and(weights, cv2.dilate(mask, _DILATE, iterations=max(pad, 1)))
    m = cv2.moments(weights)
    if m["m00"] <= 0:
        return
    cx, cy = m["m10"] / m["m00"], m["m01"] / m["m00"]
    peak = float(roi.max())
    if not _classify(f, rows, (x0 + cx, y0 + cy), area, m, peak):
        roundness, angle = _shape(m)
        for px, py in _split(weights.astype(np.float64), cx, cy, angle):
            rows.add(x0 + px, y0 + py, area / 2, roundness, peak, True)


_OFFSETS: dict[int, IntArray] = {}


def _window_offsets(width: int) -> IntArray:
    """Flat offsets (S·S,) of an (S, S) window's pixels in a C-contiguous image `width` px wide (cached)."""
    offs = _OFFSETS.get(width)
    if offs is None:
        grid = np.arange(_WINDOW)
        offs = (grid[:, None] * width + grid[None, :]).ravel()
        _OFFSETS[width] = offs
    return offs


def _window_moments(f: _Frame, idx: IntArray, x0: IntArray, y0: IntArray) -> dict[str, FloatArray]:
    """Grey moments of many blobs at once over fixed (S, S) windows at (x0, y0), each masked to its own
    padded bounding box (so a neighbour further away never counts): arrays (K,)."""
    grid = _GRID
    pad = f.cfg.roi_pad_px
    r = f.rects[idx]
    width = f.img.shape[1]
    start = y0 * width + x0  # (K,) flat index of each window's corner: one 1-D gather for every pixel
    flat = f.img.ravel()[start[:, None] + _window_offsets(width)]  # (K, S·S)
    win = flat.reshape(len(idx), _WINDOW, _WINDOW)
    area = np.count_nonzero(flat > f.cfg.threshold, axis=1).astype(np.float64)  # the threshold mask
    lx, ly = r[:, 0] - pad - x0, r[:, 1] - pad - y0  # the padded box, in window coordinates
    in_x = (grid >= lx[:, None]) & (grid < (lx + r[:, 2] + 2 * pad)[:, None])  # (K, S)
    in_y = (grid >= ly[:, None]) & (grid < (ly + r[:, 3] + 2 * pad)[:, None])
    wt = np.subtract(win, np.float32(f.floor), dtype=np.float32)  # exact: small integers
    np.maximum(wt, 0.0, out=wt)
    np.multiply(wt, in_y[:, :, None] & in_x[:, None, :], out=wt)
    col, row = wt.sum(axis=1, dtype=np.float64), wt.sum(axis=2, dtype=np.float64)  # (K, S) over y, over x
    m00 = col.sum(axis=1)
    safe = np.maximum(m00, 1e-12)
    cx, cy = col @ grid / safe, row @ grid / safe
    dx, dy = grid - cx[:, None], grid - cy[:, None]  # (K, S)
    return {
        "x": x0 + cx, "y": y0 + cy, "area": area, "m00": m00,
        "mu20": np.einsum("ks,ks->k", col, dx * dx), "mu02": np.einsum("ks,ks->k", row, dy * dy),
        "mu11": ((wt * dy[:, :, None]).sum(axis=1, dtype=np.float64) * dx).sum(axis=1),
        "peak": flat.max(axis=1).astype(np.float64),
    }  # fmt: skip


def _roundness(mu20: FloatArray, mu11: FloatArray, mu02: FloatArray) -> FloatArray:
    """Vectorised `_shape` roundness (minor/major axis) of many blobs."""
    half_diff = np.hypot((mu20 - mu02) / 2, mu11)
    mean = (mu20 + mu02) / 2
    lam1, lam2 = mean + half_diff, np.maximum(mean - half_diff, 0.0)
    out = np.ones_like(lam1)
    np.sqrt(np.divide(lam2, lam1, out=out, where=lam1 > 0), out=out, where=lam1 > 0)
    return out


def _fast_blobs(f: _Frame, idx: IntArray, x0: IntArray, y0: IntArray, rows: _Rows) -> list[int]:
    """Measure small, uncrowded blobs together (windows at x0, y0); return those that need the one-by-one
    path (splits)."""
    m = _window_moments(f, idx, x0, y0)
    cfg = f.cfg
    roundness = _roundness(m["mu20"], m["mu11"], m["mu02"])
    area = m["area"]
    ok = (area >= cfg.min_area_px) & (area <= cfg.max_area_px) & (m["m00"] > 0)
    ok &= roundness * cfg.max_elongation >= 1.0
    merged = roundness * cfg.merge_elongation < 1.0
    split = merged & (roundness * cfg.split_elongation <= 1.0) & (roundness * cfg.max_split_elongation >= 1.0)
    keep = ok & ~split
    if keep.all():
        rows.extend(m["x"], m["y"], area, roundness, m["peak"], merged)
        return []
    rows.extend(m["x"][keep], m["y"][keep], area[keep], roundness[keep], m["peak"][keep], merged[keep])
    return [int(i) for i in idx[ok & split].tolist()]


def detect_blobs(
    image: ImageU8,
    camera_id: int,
    frame_index: int,
    t_ns: int,
    config: DetectionConfig | None = None,
) -> Blobs2D:
    """Blobs of one (H, W) uint8 frame, in distorted pixel coordinates (pixel centres at integers).

    Small blobs whose window touches no other blob are measured together in numpy over fixed 13×13 windows;
    large, crowded or merged ones one by one on their own ROI.
    """
    cfg = config or _DEFAULT_CONFIG
    img = np.ascontiguousarray(image)
    if img.dtype != np.uint8 or img.ndim != 2:
        raise ConfigError(f"detect_blobs needs an (H, W) uint8 mono image, got {img.dtype} {img.shape}")
    _, binary = cv2.threshold(img, cfg.threshold, 255, cv2.THRESH_BINARY)
    contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    rows = _Rows()
    if not contours:
        return rows.blobs(camera_id, frame_index, t_ns)
    rects = np.array([cv2.boundingRect(c) for c in contours], dtype=np.int64)
    f = _Frame(img, np.asarray(binary, dtype=np.uint8), contours, rects, _floor(img, cfg), cfg)
    x, y, w, h = rects.T
    pad = cfg.roi_pad_px
    big = w * h >= cfg.min_area_px
    wx0, wy0 = x + w // 2 - _HALF, y + h // 2 - _HALF
    inside = (wx0 >= 0) & (wy0 >= 0) & (wx0 + _WINDOW <= img.shape[1]) & (wy0 + _WINDOW <= img.shape[0])
    small = (w + 2 * pad <= _WINDOW) & (h + 2 * pad <= _WINDOW) & inside
    crowded = _crowded(x - pad, y - pad, x + w + pad, y + h + pad, rects)
    fast = big & small & ~crowded
    fast_idx = fast.nonzero()[0]
    slow = _fast_blobs(f, fast_idx, wx0[fast_idx], wy0[fast_idx], rows) if fast_idx.size else []
    rest = big & ~fast
    if rest.any():
        slow += rest.nonzero()[0].tolist()
    for i in sorted(slow):
        _one_blob(f, i, bool(crowded[i]), rows)
    return rows.blobs(camera_id, frame_index, t_ns)
