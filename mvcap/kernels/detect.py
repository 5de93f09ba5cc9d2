"""Detection of one frame through the compiled kernel: `mvcap.detection.detect_blobs`' result, same centroids.

Owns the glue between `mvcap.kernels.detect_frame` (threshold, 8-connected components, weight floor and the
batched blobs' moments in one compiled pass, GIL released) and the reference's slow path: a crowded, large
or merged blob is measured by `mvcap.detection._one_blob` exactly as the reference measures it, on the contour
cv2.findContours traces around that component alone (the outer boundary of an 8-connected component, as the
reference's RETR_EXTERNAL contour). Not here: the rules themselves (`mvcap.detection`).

A blob lying inside the hole of a ring-shaped one is its own component to the kernel, while the reference's
external contours never see it (its pixels count towards the ring's). A frame where some component's box lies
strictly inside another's (which a blob in a hole needs) is therefore handed to the reference whole; markers
make no such frames. `tests/test_kernels.py` compares the two on mock, crowded and real frames.
"""

from __future__ import annotations

import cv2
import numpy as np

from mvcap import detection as _det
from mvcap import kernels
from mvcap.messages import Blobs2D


def detect_compiled(
    img: _det.ImageU8, cfg: _det.DetectionConfig, camera_id: int, frame_index: int, t_ns: int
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
        return _det._finish(img, _det._prepare(img, cfg), cfg, camera_id, frame_index, t_ns)
    cols = frame.cols[:10]
    merged = frame.cols[5] > 0.5
    if merged.any():  # their peaks, counted by the reference on the same window weights
        cols[9, merged] = _peak_counts(img, cfg, frame.floor, frame.cols[10:13, merged])
    if len(frame.slow):
        cols = np.concatenate([cols, _slow_blobs(img, cfg, frame)], axis=1)
    return _det._blobs(cols, camera_id, frame_index, t_ns)


def _slow_blobs(
    img: _det.ImageU8, cfg: _det.DetectionConfig, frame: kernels.DetectedFrame
) -> _det.FloatArray:
    """Columns (10, K) of the slow path's blobs, measured by the reference's `_one_blob`."""
    boxes = frame.boxes[frame.slow]  # (S, 4) x0, y0, x1, y1
    contours = []
    for k, comp in enumerate(frame.slow.tolist()):
        found, _ = cv2.findContours(
            kernels.component_mask(frame, comp),
            cv2.RETR_EXTERNAL,
            cv2.CHAIN_APPROX_SIMPLE,
            offset=(int(boxes[k, 0]), int(boxes[k, 1])),
        )
        contours.append(found[0])
    rows, _ = _det._select_tables(img.shape[1], img.shape[0], cfg.roi_pad_px)
    box5 = np.concatenate([boxes, np.ones((len(boxes), 1), np.int64)], axis=1)
    f = _det._Frame(img, contours, rows @ box5.T, frame.floor, cfg)
    singles: list[_det._Row] = []
    for k in range(len(boxes)):
        _det._one_blob(f, k, bool(frame.crowded[k]), singles)
    return np.array(singles, dtype=np.float64).T if singles else _det._NONE


def _peak_counts(
    img: _det.ImageU8, cfg: _det.DetectionConfig, floor: int, where: _det.FloatArray
) -> _det.FloatArray:
    """`mvcap.detection._peak_counts` of batched blobs given their window corner x, y and mask row (3, K)."""
    corner, mask_row = where[:2].astype(np.int64), where[2].astype(np.int64)
    width = img.shape[1]
    flat = img.ravel()[(corner[0] + width * corner[1])[:, None] + _det._window_offsets(width)]
    weights = cv2.subtract(flat, floor) * _det._box_masks(cfg.roi_pad_px)[mask_row]  # type: ignore[call-overload]
    return _det._peak_counts(weights.reshape(-1, _det._WINDOW, _det._WINDOW))
