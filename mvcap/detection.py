"""Marker detection: bright blobs in one 8-bit mono frame → sub-pixel centroids (`Blobs2D`).

Owns the per-frame 2D stage: threshold and external contours (cv2.findContours), both over only the band
of columns holding a bright pixel, then for each blob the grey-level, background-subtracted moments of its
region of interest: intensity-weighted centroid, area, radius, roundness, peak, second moments and peak count.
Blobs too small (noise,
hot pixels), too large (lamps, reflections of the floor) or too elongated (streaks) are rejected. Two
touching markers make one blob with a large area and low roundness: it is flagged `merged` and, when it is
clearly two (elongation ≥ `split_elongation`), split into two centroids along its major axis.
`FrameSetDetector` detects a set of frames (one per camera) on a small thread pool. A `ReflectionMask`
(discs in image pixels, e.g. around static reflections) blacks its pixels out before thresholding, so a masked
pixel is never part of a blob.

Not here: undistortion (`mvcap.geometry.Camera.undistort_px`), matching blobs to markers (`fusion`).
Measured on the mock (see `bench/detect_render.py`): ≈ 0.02 px mean centroid error at the default noise; the
time per 752×480 frame on one core is `mvcap bench`'s `detection_ms_per_frame` (the README's speed table).
"""

from __future__ import annotations

import math
import os
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor, wait
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from mvcap import kernels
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


class ReflectionMask:
    """Discs of one camera's image that detection ignores: `circles_px` (K, 3) x, y, radius in distorted
    pixels (pixel centres at integers). A pixel whose centre lies within a disc is set to 0 before
    thresholding, so it never belongs to a blob and never weighs in a neighbouring blob's centroid.
    The (H, W) keep image (255 = keep, 0 = masked) is built once per image size and cached."""

    def __init__(self, circles_px: Sequence[Sequence[float]] | FloatArray) -> None:
        c = np.asarray(circles_px, dtype=np.float64).reshape(-1, 3)
        if not np.all(np.isfinite(c)) or np.any(c[:, 2] <= 0):
            raise ConfigError(
                f"reflection mask: need finite (x, y, radius > 0) discs in px, got {c.tolist()}"
            )
        self.circles_px: FloatArray = c
        self._keep: dict[tuple[int, int], ImageU8] = {}
        self._lock = threading.Lock()

    def keep(self, shape: tuple[int, int]) -> ImageU8:
        """(H, W) uint8: 255 where detection looks, 0 inside a disc."""
        img = self._keep.get(shape)
        if img is None:
            img = np.full(shape, 255, np.uint8)
            ys, xs = np.ogrid[: shape[0], : shape[1]]
            for x, y, r in self.circles_px.tolist():
                x0, x1 = max(int(x - r), 0), min(int(x + r) + 2, shape[1])
                y0, y1 = max(int(y - r), 0), min(int(y + r) + 2, shape[0])
                inside = (xs[:, x0:x1] - x) ** 2 + (ys[y0:y1] - y) ** 2 <= r * r
                img[y0:y1, x0:x1][inside] = 0
            with self._lock:
                self._keep[shape] = img
        return img

    def apply(self, image: ImageU8) -> ImageU8:
        """A copy of `image` with the masked pixels at 0 (the image itself when there are no discs)."""
        if not len(self.circles_px):
            return image
        return np.asarray(cv2.bitwise_and(image, self.keep((image.shape[0], image.shape[1]))), np.uint8)

    def covers(self, xy_px: FloatArray) -> BoolArray:
        """(N,) whether each point (N, 2) lies within a disc."""
        p = np.asarray(xy_px, dtype=np.float64).reshape(-1, 2)
        if not len(self.circles_px) or not len(p):
            return np.zeros(len(p), dtype=bool)
        d2 = ((p[:, None, :] - self.circles_px[None, :, :2]) ** 2).sum(axis=2)
        return np.asarray((d2 <= self.circles_px[None, :, 2] ** 2).any(axis=1))


def _floor(image: ImageU8, config: DetectionConfig) -> int:
    """Grey level below which pixels carry no weight: background + floor_sigmas · noise, below threshold."""
    if config.background is None or config.noise_sigma is None:
        mean, std = cv2.meanStdDev(image[::8, ::8])
        bg = float(mean[0, 0]) if config.background is None else config.background
        sigma = float(std[0, 0]) if config.noise_sigma is None else config.noise_sigma
    else:
        bg, sigma = config.background, config.noise_sigma
    return int(min(config.threshold - 1, round(bg + config.floor_sigmas * sigma)))


def _central(m: dict[str, float]) -> tuple[float, float, float]:
    """μ20, μ11, μ02 from cv2's raw moments (exact integers), by one formula the compiled kernel repeats
    (cv2's own central moments differ from it, and from one build to another, in the last bits)."""
    cx, cy = m["m10"] / m["m00"], m["m01"] / m["m00"]
    return m["m20"] - m["m10"] * cx, m["m11"] - m["m10"] * cy, m["m02"] - m["m01"] * cy


def _shape(m: dict[str, float]) -> tuple[float, float]:
    """Roundness (minor/major axis, 1 = round) and the major-axis angle (rad) from raw moments."""
    a, b, c = _central(m)
    half = 0.5 * (a - c)
    half_diff = math.sqrt(half * half + b * b)
    mean = 0.5 * (a + c)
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


@dataclass
class _Frame:
    """One frame being detected: image, contours and their `_select_tables` rows (13, N) (rows 2, 3, 4, 5:
    each bounding box's w, h, x, y)."""

    img: ImageU8
    contours: Sequence[Any]
    box_rows: IntArray
    floor: int
    cfg: DetectionConfig


# x, y, area, roundness, peak, merged, second moments xx, xy, yy (px²), peak count of one blob
_Row = tuple[float, float, float, float, float, bool, float, float, float, float]
_PEAK_SHARE = 0.5  # a local maximum is a peak when it reaches this share of its blob's brightest weight ...
_PEAK_RADIUS_PX = 2  # ... and is the brightest within this many pixels (a (5, 5) neighbourhood)


def _peak_counts(weights: FloatArray) -> FloatArray:
    """Separate intensity peaks (K,) of blobs' background-subtracted weights (K, H, W): local maxima over a
    (5, 5) neighbourhood in the top half of each blob's range. A flat (saturated) top is one peak: ties go to
    the first pixel in raster order."""
    k, h, w = weights.shape
    r = _PEAK_RADIUS_PX
    v = weights - np.arange(h * w, dtype=np.float64).reshape(h, w) * 1e-6  # the tie-break
    p = np.pad(v, ((0, 0), (r, r), (r, r)), constant_values=-np.inf)
    mx = p[:, :, 0:w].copy()
    for d in range(1, 2 * r + 1):  # separable max filter: along x, then along y
        np.maximum(mx, p[:, :, d : d + w], out=mx)
    my = mx[:, 0:h].copy()
    for d in range(1, 2 * r + 1):
        np.maximum(my, mx[:, d : d + h], out=my)
    top = weights.reshape(k, -1).max(axis=1, initial=0.0)
    peak = (v >= my) & (weights > 0) & (weights >= _PEAK_SHARE * top[:, None, None])
    return np.asarray(peak.sum(axis=(1, 2)), dtype=np.float64)


def _shape_of(m: dict[str, float], weights: Any, merged: bool) -> tuple[float, float, float, float]:
    """Second central moments μ20/μ00, μ11/μ00, μ02/μ00 (px²) and peak count of one blob from its cv2 moments
    and weights (H, W); a blob round enough not to be flagged merged has one peak (two equal spots within 2σ,
    elongation < √2, make one)."""
    peaks = float(_peak_counts(np.asarray(weights, dtype=np.float64)[None])[0]) if merged else 1.0
    mu20, mu11, mu02 = _central(m)
    return mu20 / m["m00"], mu11 / m["m00"], mu02 / m["m00"], peaks


def _classify(
    f: _Frame,
    rows: list[_Row],
    centre: tuple[float, float],
    area: float,
    m: dict[str, float],
    peak: float,
    weights: Any,
) -> bool:
    """Apply the shape rules to one measured blob and add it; False when it needs the split (slow) path."""
    roundness, _ = _shape(m)
    if roundness * f.cfg.max_elongation < 1.0:
        return True
    merged = roundness * f.cfg.merge_elongation < 1.0
    if merged and roundness * f.cfg.split_elongation <= 1.0 <= roundness * f.cfg.max_split_elongation:
        return False
    rows.append((centre[0], centre[1], area, roundness, peak, merged, *_shape_of(m, weights, merged)))
    return True


def _one_blob(f: _Frame, i: int, crowded: bool, rows: list[_Row]) -> None:
    """Measure blob i on its own padded ROI (masked by its contour if crowded); split it if it is two."""
    w, h, x, y = (int(v) for v in f.box_rows[2:6, i])
    area = float(np.count_nonzero(f.img[y : y + h, x : x + w] > f.cfg.threshold))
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
    if not _classify(f, rows, (x0 + cx, y0 + cy), area, m, peak, weights):
        roundness, angle = _shape(m)
        shape = _shape_of(m, weights, True)  # the halves keep the whole blob's moments and peak count
        for px, py in _split(weights.astype(np.float64), cx, cy, angle):
            rows.append((x0 + px, y0 + py, area / 2, roundness, peak, True, *shape))


_OFFSETS: dict[int, IntArray] = {}


def _window_offsets(width: int) -> IntArray:
    """Flat offsets (S·S,) of an (S, S) window's pixels in a C-contiguous image `width` px wide (cached)."""
    offs = _OFFSETS.get(width)
    if offs is None:
        grid = np.arange(_WINDOW)
        offs = (grid[:, None] * width + grid[None, :]).ravel()
        _OFFSETS[width] = offs
    return offs


def _moment_basis() -> FloatArray:
    """(6, S·S): 1, x, y, x², x·y, y² of each window pixel (row-major), so that basis @ weights.T (K, S·S)
    are the raw moments m00, m10, m01, m20, m11, m02 (6, K); exact, being sums of small integers."""
    ys, xs = np.divmod(np.arange(_WINDOW * _WINDOW, dtype=np.float64), _WINDOW)
    return np.stack([np.ones_like(xs), xs, ys, xs * xs, xs * ys, ys * ys])


_BASIS = _moment_basis()
_PAIR_A, _PAIR_B = np.array([1, 1, 2]), np.array([1, 2, 2])  # m10·m10, m10·m01, m01·m01
# (3, 3): the moment matrix's trace, μ20 − μ02 and 2 μ11 from (μ20, μ11, μ02)
_SHAPE = np.array([[1.0, 0.0, 1.0], [1.0, 0.0, -1.0], [0.0, 2.0, 0.0]])
_ONES = np.ones(_WINDOW * _WINDOW)
_TINY = 1e-300  # far below 1, the least non-zero trace (an integer) in `_roundness`
_MASKS: dict[int, FloatArray] = {}


def _box_masks(pad: int) -> FloatArray:
    """((S+1)², S·S) by w + (S+1)·h: 1 on the window pixels inside the padded box of a w × h blob centred in
    its window as `_select` centres it, else 0 (cached per pad)."""
    masks = _MASKS.get(pad)
    if masks is None:
        grid, size = _GRID, np.arange(_WINDOW + 1)
        lo = _HALF - pad - size // 2  # (S+1,) first window column (row) of the padded box
        inside = (grid >= lo[:, None]) & (grid < (lo + size + 2 * pad)[:, None])  # (S+1, S)
        both = inside[:, None, :, None] & inside[None, :, None, :]  # (S+1, S+1, S, S) by [h, w, y, x]
        masks = both.reshape((_WINDOW + 1) ** 2, _WINDOW * _WINDOW).astype(np.float64)
        _MASKS[pad] = masks
    return masks


def _roundness(m: FloatArray) -> FloatArray:
    """(K,) roundness √(λ2/λ1) (minor/major axis, 1 = round) from raw moments (6, K) m00, m10, m01, m20,
    m11, m02, via m00 · (μ20, μ11, μ02): exact integers here, so no cancellation. Weight all in one pixel
    (λ1 = 0) is round (1)."""
    central = m[0] * m[3:] - m.take(_PAIR_A, axis=0) * m.take(_PAIR_B, axis=0)  # (3, K) m00 · (μ20, μ11, μ02)
    q = _SHAPE @ central  # (3, K) trace, μ20 − μ02, 2 μ11: λ1,2 ∝ trace ± |(μ20 − μ02, 2 μ11)|
    diff = np.hypot(q[1], q[2])
    ratio: FloatArray = np.maximum(q[0] - diff, 0.0)
    ratio += _TINY  # 0/0 → 1; no change otherwise
    ratio /= q[0] + diff + _TINY
    np.sqrt(ratio, out=ratio)
    return ratio


def _fast_blobs(f: _Frame, corner: IntArray, mask_row: IntArray) -> tuple[FloatArray, BoolArray | None]:
    """Measure small, uncrowded blobs together on fixed (S, S) windows with top-left `corner` (2, K), each
    weighted within its own padded box (`_box_masks` rows `mask_row` (K,)) so a neighbour further away never
    moves its centroid. Returns the kept blobs' columns (10, K') x, y, area, roundness, peak, merged, second
    moments xx, xy, yy (px²), peak count and which blobs (K,) need the split path (None: none)."""
    cfg = f.cfg
    width = f.img.shape[1]
    start = corner[0] + width * corner[1]  # (K,) flat index of each window's top-left pixel
    flat = f.img.ravel()[start[:, None] + _window_offsets(width)]  # (K, S·S) one gather
    box = _box_masks(cfg.roi_pad_px)[mask_row]  # (K, S·S) 1 inside each blob's padded box
    weights = cv2.subtract(flat, f.floor) * box  # type: ignore[call-overload]
    m = _BASIS @ weights.T  # (6, K) raw moments m00, m10, m01, m20, m11, m02
    cols = np.empty((10, len(flat)))  # x, y, area, roundness, peak, merged, moments xx, xy, yy, peak count
    np.divide(m[1:3], m[0], out=cols[:2])  # m00 > 0: the blob's own pixels exceed threshold > floor
    np.divide(m[3:6], m[0], out=cols[6:9])  # raw second moments / m00 in window coordinates, then central:
    cols[6:9] -= cols[0:2].take(_PAIR_A - 1, axis=0) * cols[0:2].take(_PAIR_B - 1, axis=0)
    cols[9] = 1.0  # round enough not to be merged: one peak (see `_shape_of`)
    cols[:2] += corner
    np.matmul((flat > cfg.threshold) * box, _ONES, out=cols[2])  # area: the threshold mask in the box
    cols[3] = _roundness(m)
    cols[4] = (flat * box).max(axis=1)  # peak: a brighter neighbour outside the box does not count
    area_min, r_min = cols[2:4].min(axis=1).tolist()
    if (
        r_min * min(cfg.merge_elongation, cfg.max_elongation) >= 1.0
        and area_min >= cfg.min_area_px
        and (cfg.max_area_px >= _WINDOW * _WINDOW or cols[2].max() <= cfg.max_area_px)
    ):
        cols[5] = 0.0  # the usual case: every blob round enough, none merged, all kept
        return cols, None
    area, roundness = cols[2], cols[3]
    ok = (area >= cfg.min_area_px) & (area <= cfg.max_area_px) & (roundness * cfg.max_elongation >= 1.0)
    merged = cols[5] = roundness * cfg.merge_elongation < 1.0
    if merged.any():
        cols[9, merged] = _peak_counts(weights[merged].reshape(-1, _WINDOW, _WINDOW))
    split = merged & (roundness * cfg.split_elongation <= 1.0) & (roundness * cfg.max_split_elongation >= 1.0)
    return cols[:, ok & ~split], ok & split


def _with_shape(cols: FloatArray) -> FloatArray:
    """Columns (6, N) without the shape rows padded to (10, N): moments NaN (not measured), peak count 0."""
    if len(cols) >= 10:
        return cols
    pad = np.full((10 - len(cols), cols.shape[1]), np.nan)
    pad[-1] = 0.0
    return np.concatenate([cols, pad])


def _blobs(cols: FloatArray, camera_id: int, frame_index: int, t_ns: int) -> Blobs2D:
    """Blobs2D from columns (10, N) x, y, area, roundness, peak, merged, moments xx, xy, yy, peak count,
    sorted by y then x; from (6, N) (no shape columns) the moments are NaN and the peak count 0."""
    if cols.shape[1] == 0:
        return Blobs2D(camera_id, frame_index, t_ns, np.zeros((0, 2)))
    cols = _with_shape(cols)
    s = cols[:, np.lexsort(cols[:2])]  # (10, N), rows contiguous
    return Blobs2D(
        camera_id=camera_id,
        frame_index=frame_index,
        t_ns=t_ns,
        xy_px=np.ascontiguousarray(s[:2].T),
        area_px=s[2],
        radius_px=np.sqrt(s[2] / math.pi),
        roundness=s[3],
        peak=s[4],
        merged=s[5] > 0.5,
        moments_px2=np.ascontiguousarray(s[6:9].T),
        peak_count=s[9].astype(np.int64),
    )


_ONE_COLUMN = np.ones((1024, 1), np.int32)


def _boxes(contours: Sequence[Any]) -> NDArray[np.int32]:
    """(N, 5) x0, y0, x1, y1 (inclusive), 1 of each contour's bounding box, in numpy on all points at once
    (N cv2.boundingRect calls would each release and retake the GIL: a convoy when threads detect)."""
    n = len(contours)
    counts = np.fromiter(map(len, contours), np.intp, n)
    points = np.concatenate(contours).reshape(-1, 2)  # (M, 2) x, y
    starts = np.cumsum(counts) - counts
    ones = _ONE_COLUMN[:n] if n <= len(_ONE_COLUMN) else np.ones((n, 1), np.int32)
    lo, hi = np.minimum.reduceat(points, starts), np.maximum.reduceat(points, starts)
    return np.concatenate((lo, hi, ones), axis=1)


_SELECT: dict[tuple[int, int, int], tuple[IntArray, NDArray[np.uint64]]] = {}


def _select_tables(width: int, height: int, pad: int) -> tuple[IntArray, NDArray[np.uint64]]:
    """(13, 5) rows mapping a `_boxes` row x0, y0, x1, y1, 1 to: twice its window's corner (2x + w − 2·half,
    same in y); w, h; the box's low corner and minus its high corner (x, y, −x−w, −y−h); the bounds those
    four must stay below for another box to reach into this one padded by `pad` (x+w+pad, y+h+pad, pad−x,
    pad−y); its `_box_masks` row (w + (S+1)·h). Then (4, 1) the upper limits of the first four for a window
    inside the image and a padded box inside the window (cached)."""
    key = (width, height, pad)
    tables = _SELECT.get(key)
    if tables is None:
        s1 = _WINDOW + 1
        rows = np.array(
            [[1, 0, 1, 0, 1 - 2 * _HALF], [0, 1, 0, 1, 1 - 2 * _HALF], [-1, 0, 1, 0, 1], [0, -1, 0, 1, 1],
             [1, 0, 0, 0, 0], [0, 1, 0, 0, 0], [0, 0, -1, 0, -1], [0, 0, 0, -1, -1],
             [0, 0, 1, 0, 1 + pad], [0, 0, 0, 1, 1 + pad], [-1, 0, 0, 0, pad], [0, -1, 0, 0, pad],
             [-1, -s1, 1, s1, 1 + s1]], dtype=np.int64,
        )  # fmt: skip
        fit = max(_WINDOW - 2 * pad, 0) if min(width, height) >= _WINDOW else 0  # w ≥ 1: 0 fits nothing
        inside_x, inside_y = max(2 * (width - _WINDOW) + 1, 0), max(2 * (height - _WINDOW) + 1, 0)
        limit = np.array([[inside_x], [inside_y], [fit], [fit]], np.uint64)
        tables = _SELECT[key] = (rows, limit)
    return tables


def _select(
    boxes: NDArray[np.int32], shape: tuple[int, ...], cfg: DetectionConfig
) -> tuple[IntArray, BoolArray, BoolArray, BoolArray]:
    """From `_boxes` (N, 5): the `_select_tables` rows (13, N); which blobs are big enough to measure (box ≥
    min_area_px), which of those go the batched path (their window inside the image, their padded box
    inside the window, no other box reaching into it) and which are crowded (another box reaches into
    theirs padded by roi_pad_px), (N,) each."""
    rows, limit = _select_tables(shape[1], shape[0], cfg.roi_pad_px)
    q = rows @ boxes.T  # (13, N)
    fits = (q[:4].view(np.uint64) <= limit).all(axis=0)  # 0 ≤ each ≤ limit: negatives wrap to huge
    crowded = (q[4:8, None, :] < q[8:12, :, None]).all(axis=0).sum(axis=1) > 1  # [i, j]: j reaches i; i ∋ i
    big = q[2] * q[3] >= cfg.min_area_px
    return q, big, big & fits & ~crowded, crowded


class _Scratch(threading.local):
    """Per-thread threshold mask, reused frame to frame: a fresh 360 kB array per frame costs page faults."""

    def __init__(self) -> None:
        self.binary: ImageU8 = np.zeros(0, np.uint8)


_SCRATCH = _Scratch()


def _checked(image: ImageU8, camera_id: int) -> ImageU8:
    img = np.ascontiguousarray(image)
    if img.dtype != np.uint8 or img.ndim != 2:
        raise ConfigError(
            f"detect_blobs: camera {camera_id} needs an (H, W) uint8 mono image, got {img.dtype} {img.shape}"
        )
    return img


_BRIGHT: dict[int, bytes] = {}


def _bright_table(threshold: int) -> bytes:
    """bytes.translate table: grey level → b"1" above threshold, b"0" at or below (cached)."""
    table = _BRIGHT.get(threshold)
    if table is None:
        table = _BRIGHT[threshold] = bytes(ord("1") if v > threshold else ord("0") for v in range(256))
    return table


_Prepared = tuple[Sequence[Any], int]  # a frame's external contours (image coordinates) and weight floor


def _prepare(img: ImageU8, cfg: DetectionConfig) -> _Prepared | None:
    """The frame's cv2 stage, mostly GIL-free: external contours of the pixels above threshold and the
    weight floor; None without contours. Only the band of columns holding every such pixel is thresholded
    (into this thread's scratch) and traced: contours never cross the empty columns either side."""
    if img.size == 0:
        return None
    bright = img.max(axis=0).tobytes().translate(_bright_table(cfg.threshold))  # one pass, GIL-free
    x0, x1 = bright.find(b"1"), bright.rfind(b"1") + 1  # bytes, not numpy ops that drop and retake the GIL
    if x0 < 0:
        return None
    if _SCRATCH.binary.size < img.size:
        _SCRATCH.binary = np.empty(img.size, np.uint8)
    binary = _SCRATCH.binary[: img.shape[0] * (x1 - x0)].reshape(img.shape[0], x1 - x0)
    cv2.compare(img[:, x0:x1], cfg.threshold, cv2.CMP_GT, dst=binary)  # type: ignore[call-overload]
    contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE, offset=(x0, 0))
    return (contours, _floor(img, cfg)) if contours else None


def _measure(f: _Frame, big: BoolArray, fast: BoolArray, crowded: BoolArray) -> FloatArray:
    """Columns (10, N') (`_blobs`' rows) of the frame's blobs: the batched ones first, then
    the slow path's (crowded, large or split) in contour order."""
    parts: list[FloatArray] = []
    slow: list[int] = []
    idx = None if fast.all() else fast.nonzero()[0]
    if idx is None or idx.size:
        sel = f.box_rows if idx is None else f.box_rows[:, idx]
        cols, split = _fast_blobs(f, sel[:2] >> 1, sel[12])
        parts.append(cols)
        if split is not None:
            slow = (split.nonzero()[0] if idx is None else idx[split]).tolist()
    if idx is not None:
        slow += (big & ~fast).nonzero()[0].tolist()
    singles: list[_Row] = []
    for i in sorted(slow):
        _one_blob(f, i, bool(crowded[i]), singles)
    if singles:
        parts.append(np.array(singles, dtype=np.float64).T)
    return parts[0] if len(parts) == 1 else np.concatenate(parts, axis=1) if parts else _NONE


_NONE = np.zeros((10, 0))


def detect_blobs(
    image: ImageU8,
    camera_id: int,
    frame_index: int,
    t_ns: int,
    config: DetectionConfig | None = None,
    mask: ReflectionMask | None = None,
) -> Blobs2D:
    """Blobs of one (H, W) uint8 frame, in distorted pixel coordinates (pixel centres at integers).

    Small blobs whose window touches no other blob are measured together in numpy over fixed 13×13 windows;
    large, crowded or merged ones one by one on their own ROI. Thread-safe (each thread has its own scratch).
    `mask`: pixels inside its discs are ignored (never part of a blob).
    """
    cfg = config or _DEFAULT_CONFIG
    img = _checked(image, camera_id)
    if mask is not None:
        img = mask.apply(img)
    if kernels.active():  # the compiled path (`_detect_compiled`); this module's code is its reference
        return _detect_compiled(img, cfg, camera_id, frame_index, t_ns)
    return _finish(img, _prepare(img, cfg), cfg, camera_id, frame_index, t_ns)


def _finish(
    img: ImageU8,
    prepared: _Prepared | None,
    cfg: DetectionConfig,
    camera_id: int,
    frame_index: int,
    t_ns: int,
) -> Blobs2D:
    """The frame's numpy stage (holds the GIL): measure the prepared contours' blobs."""
    if prepared is None:
        return _blobs(_NONE, camera_id, frame_index, t_ns)
    contours, floor = prepared
    q, big, fast, crowded = _select(_boxes(contours), img.shape, cfg)
    f = _Frame(img, contours, q, floor, cfg)
    return _blobs(_measure(f, big, fast, crowded), camera_id, frame_index, t_ns)


def _per_frame(value: int | Sequence[int], n: int, name: str) -> list[int]:
    """One int per image from one int for all or a sequence of n."""
    if isinstance(value, int | np.integer):
        return [int(value)] * n
    out = [int(v) for v in value]
    if len(out) != n:
        raise ConfigError(
            f"FrameSetDetector.detect: {len(out)} {name} for {n} images; give one each or one int"
        )
    return out


class FrameSetDetector:
    """`detect_blobs` over a set of frames (one per camera, say), results in order, on a small thread pool.

    `n_threads` (default os.cpu_count()): 1 detects inline with no pool. With n > 1 a set goes in two
    phases: the cv2 stage of every frame (column band, threshold, contours, floor: GIL-free but for a little
    glue) is shared out in n runs of consecutive frames, one in the calling thread and one on each of n − 1
    pool threads; then the calling thread alone measures every frame's blobs (small numpy work that holds the
    GIL). Two threads in the numpy stage at once would thrash: CPython wakes a thread queueing for the GIL at
    every drop, and numpy drops it around each op on more than 500 elements. Even so the threads hand the
    GIL back and forth in the cv2 stage, and on a 2-vCPU VM each wake-up costs tens of µs: there 2 threads
    measured 0.8–0.95× the sets/s of 1 (bench/detect_render.py). A context manager; `close()` stops the
    threads.
    """

    def __init__(self, n_threads: int | None = None, config: DetectionConfig | None = None) -> None:
        n = (os.cpu_count() or 1) if n_threads is None else n_threads
        if n < 1:
            raise ConfigError(f"FrameSetDetector: n_threads must be ≥ 1, got {n_threads}")
        self.n_threads = n
        self.config = config or _DEFAULT_CONFIG
        self._pool = ThreadPoolExecutor(n - 1, thread_name_prefix="mvcap-detect") if n > 1 else None
        self._closed = False

    def _prepare_run(self, images: list[ImageU8], run: range) -> list[_Prepared | None]:
        return [_prepare(images[i], self.config) for i in run]

    def detect(
        self,
        images: Sequence[ImageU8],
        camera_ids: Sequence[int],
        frame_index: int | Sequence[int],
        t_ns: int | Sequence[int],
    ) -> list[Blobs2D]:
        """`detect_blobs(images[i], camera_ids[i], frame_index, t_ns)` for each image, in the given order;
        `frame_index` and `t_ns` are one int for the set or one per image. A bad image raises
        `detect_blobs`' ConfigError (naming the first such camera) before any detection."""
        if self._closed:
            raise ConfigError("FrameSetDetector.detect: the detector is closed; make a new one")
        n = len(images)
        ids = [int(c) for c in camera_ids]
        if len(ids) != n:
            raise ConfigError(f"FrameSetDetector.detect: {len(ids)} camera ids for {n} images")
        frames, times = _per_frame(frame_index, n, "frame indices"), _per_frame(t_ns, n, "times")
        imgs = [_checked(img, cid) for img, cid in zip(images, ids, strict=True)]
        cfg = self.config
        if kernels.active():  # the compiled path, whose kernel runs GIL-free: whole frames shared out

            def compiled(run: range) -> list[Blobs2D]:
                return [_detect_compiled(imgs[i], cfg, ids[i], frames[i], times[i]) for i in run]

            return self._shared_out(compiled, n)
        k = self.n_threads
        runs = [run for run in (range(n * i // k, n * (i + 1) // k) for i in range(k)) if run]  # consecutive
        if self._pool is None or len(runs) < 2:
            prepared = self._prepare_run(imgs, range(n))
        else:
            futures = [self._pool.submit(self._prepare_run, imgs, r) for r in runs[1:]]
            try:
                prepared = self._prepare_run(imgs, runs[0])
            finally:
                wait(futures)  # every run ends before we go on, even if ours failed
            for fut in futures:
                prepared += fut.result()
        return [_finish(imgs[i], prepared[i], cfg, ids[i], frames[i], times[i]) for i in range(n)]

    def _shared_out(self, work: Callable[[range], list[Blobs2D]], n: int) -> list[Blobs2D]:
        """`work` over n frames in n_threads runs of consecutive frames, one in this thread; results in order."""
        k = self.n_threads
        runs = [run for run in (range(n * i // k, n * (i + 1) // k) for i in range(k)) if run]
        if self._pool is None or len(runs) < 2:
            return work(range(n))
        futures = [self._pool.submit(work, r) for r in runs[1:]]
        try:
            out = work(runs[0])
        finally:
            wait(futures)  # every run ends before we go on, even if ours failed
        for fut in futures:
            out += fut.result()
        return out

    def close(self) -> None:
        """Stop the pool's threads (after the work in hand). Idempotent."""
        self._closed = True
        if self._pool is not None:
            self._pool.shutdown(wait=True)

    def __enter__(self) -> FrameSetDetector:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# -- the compiled path (mvcap.kernels.detect_frame), with this module's code as its reference ------------------
# The kernel does the whole frame in one GIL-free call: threshold (64 bytes tested at once to skip dark ones),
# 8-connected components, weight floor, the batched blobs' moments and the slow path (`_one_blob`: a crowded
# blob masked by its component's filled outer contour, dilated as cv2.dilate does; the split of two touching
# discs; peak counts), then the sort. The slow path's central moments come from one formula in both (the
# reference's `_central`), so even split halves agree to the bit. A blob inside a ring's hole is its own
# component to the kernel but unseen by external contours, so a frame where a component's box lies strictly
# inside another's goes to the reference whole (markers make none).
# tests/test_kernels.py compares the two on mock, crowded and real frames.


def _detect_compiled(
    img: ImageU8, cfg: DetectionConfig, camera_id: int, frame_index: int, t_ns: int
) -> Blobs2D:
    """Blobs of a checked (H, W) C-contiguous uint8 frame, as `mvcap.detection.detect_blobs` finds them."""
    frame = kernels.detect_frame(
        img,
        cfg.threshold,
        cfg.background,
        cfg.noise_sigma,
        cfg.floor_sigmas,
        cfg.roi_pad_px,
        (cfg.min_area_px, cfg.max_area_px),
        (cfg.max_elongation, cfg.merge_elongation, cfg.split_elongation, cfg.max_split_elongation),
    )
    if frame.nested:  # maybe a blob in a ring's hole, which external contours do not see: the reference
        return _finish(img, _prepare(img, cfg), cfg, camera_id, frame_index, t_ns)
    return Blobs2D(
        camera_id=camera_id,
        frame_index=frame_index,
        t_ns=t_ns,
        xy_px=frame.xy_px,
        area_px=frame.area_px,
        radius_px=frame.radius_px,
        roundness=frame.roundness,
        peak=frame.peak,
        merged=frame.merged,
        moments_px2=frame.moments_px2,
        peak_count=frame.peak_count,
    )
