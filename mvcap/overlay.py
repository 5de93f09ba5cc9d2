"""Drawing detections over a camera image, for people to look at: blobs circled, true markers crossed.

Owns `overlay_image`, used by `mvcap render --overlay` and the README figure (`bench/detect_render.py`).
NOT here: detecting the blobs (`mvcap.detection`), rendering the image (`drivers.mock`).
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from mvcap.messages import Blobs2D

ImageU8 = NDArray[np.uint8]
FloatArray = NDArray[np.float64]

DRAW_SHIFT = 4  # cv2 drawing with 1/16 px precision
BLOB_BGR = (0, 220, 0)  # green
MERGED_BGR = (0, 165, 255)  # orange: the blob may be two markers touching
TRUTH_BGR = (40, 40, 255)  # red


def overlay_image(image: ImageU8, blobs: Blobs2D, truth_px: FloatArray) -> ImageU8:
    """A BGR copy of the (H, W) `image` with blobs circled (green; orange if merged) and the (M, 2) true
    marker positions `truth_px` crossed (red; NaN rows are markers out of view)."""
    bgr = np.ascontiguousarray(cv2.cvtColor(image, cv2.COLOR_GRAY2BGR), dtype=np.uint8)
    scale = 1 << DRAW_SHIFT
    for (x, y), r, merged in zip(
        blobs.xy_px.tolist(), blobs.radius_px.tolist(), blobs.merged.tolist(), strict=True
    ):
        colour = MERGED_BGR if merged else BLOB_BGR
        centre = (round(x * scale), round(y * scale))
        cv2.circle(bgr, centre, round((r + 3.5) * scale), colour, 1, cv2.LINE_AA, DRAW_SHIFT)
    for x, y in truth_px[np.isfinite(truth_px[:, 0])].tolist():
        cx, cy = round(x * scale), round(y * scale)
        arm = 3 * scale
        cv2.line(bgr, (cx - arm, cy), (cx + arm, cy), TRUTH_BGR, 1, cv2.LINE_AA, DRAW_SHIFT)
        cv2.line(bgr, (cx, cy - arm), (cx, cy + arm), TRUTH_BGR, 1, cv2.LINE_AA, DRAW_SHIFT)
    return bgr
