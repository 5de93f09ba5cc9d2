"""The calibration wand: its specification, finding it among a camera's 2D blobs, and the observation array.

Owns `WandSpec` (marker positions along the wand, mm; parsed from "0,120,500"), `find_wand` (blobs of one
camera frame → the wand's markers in wand order, or None), `wand_observations` (frame sets of `Blobs2D` →
`uv_px` (F, C, K, 2), NaN = not seen) and `observations_from_arrays` (the `frame, cam, xy` table of
`detections_2d.npz`). Not here: solving the rig (`calibration.init`, `calibration.bundle`).

Identification in 2D: a central projection keeps collinearity and order along the line, so K blobs that lie
on one line (within `line_tol_px`, on undistorted pixels) and whose normalised positions along it match the
wand's (within `ratio_tol`, either direction) are the wand. Uneven spacing (0, 120, 500 mm) makes the ends
distinguishable. With ≥ 4 markers the cross-ratio, a projective invariant, is checked too. A frame with two
candidate wands, or more than `max_blobs` blobs, is skipped rather than guessed.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from mvcap.errors import ConfigError
from mvcap.geometry import Camera, FloatArray, Rig
from mvcap.messages import Blobs2D

DEFAULT_WAND_MM = (0.0, 120.0, 500.0)


@dataclass(frozen=True)
class WandSpec:
    """Marker positions along the wand (K,), mm, strictly increasing, first = 0."""

    positions_mm: tuple[float, ...] = DEFAULT_WAND_MM
    line_tol_px: float = 2.5
    ratio_tol: float = 0.08
    max_blobs: int = 12

    def __post_init__(self) -> None:
        p = np.asarray(self.positions_mm, dtype=float)
        if p.size < 3 or np.any(np.diff(p) <= 0):
            raise ConfigError(
                f"--wand: needs ≥ 3 strictly increasing marker positions in mm, got {self.positions_mm}"
            )
        t = (p - p[0]) / (p[-1] - p[0])
        if np.allclose(t, 1.0 - t[::-1], atol=2 * self.ratio_tol):
            raise ConfigError(
                f"--wand: spacing {self.positions_mm} is symmetric, so the ends cannot be told apart; "
                "use uneven spacing such as 0,120,500"
            )

    @classmethod
    def parse(cls, text: str) -> WandSpec:
        try:
            values = tuple(float(v) for v in text.replace(";", ",").split(","))
        except ValueError as err:
            raise ConfigError(
                f"--wand: expected marker positions in mm like 0,120,500, got {text!r}"
            ) from err
        return cls(values)

    @property
    def n_markers(self) -> int:
        return len(self.positions_mm)

    @property
    def length_mm(self) -> float:
        return float(self.positions_mm[-1] - self.positions_mm[0])

    @property
    def normalised(self) -> FloatArray:
        p = np.asarray(self.positions_mm, dtype=float)
        out: FloatArray = (p - p[0]) / (p[-1] - p[0])
        return out


def _cross_ratio(t: FloatArray) -> float:
    a, b, c, d = t[:4]
    return float((c - a) * (d - b) / ((c - b) * (d - a)))


def _match_line(pts: FloatArray, spec: WandSpec) -> tuple[float, NDArray[np.int64]] | None:
    """If `pts` (K, 2) are the wand: (error, order indices from marker 0 to marker K-1), else None."""
    centre = pts.mean(axis=0)
    _, _, vt = np.linalg.svd(pts - centre)
    direction, normal = vt[0], vt[1]
    if np.max(np.abs((pts - centre) @ normal)) > spec.line_tol_px:
        return None
    s = (pts - centre) @ direction
    order = np.argsort(s)
    span = s[order[-1]] - s[order[0]]
    if span < 10.0:
        return None
    t = (s[order] - s[order[0]]) / span
    want = spec.normalised
    best: tuple[float, NDArray[np.int64]] | None = None
    for cand_t, cand_order in ((t, order), (1.0 - t[::-1], order[::-1])):
        err = float(np.max(np.abs(cand_t - want)))
        if spec.n_markers >= 4 and abs(_cross_ratio(cand_t) / _cross_ratio(want) - 1) > 0.03:
            continue
        if err <= spec.ratio_tol and (best is None or err < best[0]):
            best = (err, np.asarray(cand_order, dtype=np.int64))
    return best


def find_wand(xy_px: FloatArray, spec: WandSpec, camera: Camera | None = None) -> FloatArray | None:
    """The wand's markers (K, 2) distorted px in wand order among one camera frame's blobs (N, 2), or None.

    With `camera`, lines are tested on undistorted pixels (lens distortion bends them).
    """
    xy = np.asarray(xy_px, dtype=np.float64).reshape(-1, 2)
    xy = xy[np.all(np.isfinite(xy), axis=1)]
    k = spec.n_markers
    if xy.shape[0] < k or xy.shape[0] > spec.max_blobs:
        return None
    ideal = camera.undistort_px(xy) if camera is not None else xy
    found: list[tuple[float, FloatArray]] = []
    for combo in itertools.combinations(range(xy.shape[0]), k):
        idx = np.asarray(combo)
        match = _match_line(ideal[idx], spec)
        if match is not None:
            found.append((match[0], xy[idx[match[1]]]))
    if len(found) != 1:
        return None  # none, or ambiguous: skip the frame rather than guess
    return found[0][1]


def wand_observations(
    framesets: Iterable[Sequence[Blobs2D]], rig: Rig, spec: WandSpec
) -> tuple[FloatArray, NDArray[np.int64]]:
    """Frame sets → (`uv_px` (F, C, K, 2) NaN = unseen, frame indices (F,)). Only frames with a wand kept.

    `Blobs2D.camera_id` is matched to `Camera.id` (falling back to the camera index).
    """
    by_id = {cam.id: i for i, cam in enumerate(rig.cameras)}
    rows: list[FloatArray] = []
    frames: list[int] = []
    n_cams, k = len(rig), spec.n_markers
    for frameset in framesets:
        row = np.full((n_cams, k, 2), np.nan)
        frame_index = -1
        for blobs in frameset:
            ci = by_id.get(blobs.camera_id, blobs.camera_id)
            if not 0 <= ci < n_cams:
                continue
            frame_index = blobs.frame_index
            wand = find_wand(blobs.xy_px, spec, rig.cameras[ci])
            if wand is not None:
                row[ci] = wand
        if np.isfinite(row[..., 0]).any(axis=1).sum() >= 1:
            rows.append(row)
            frames.append(frame_index)
    if not rows:
        return np.zeros((0, n_cams, k, 2)), np.zeros(0, dtype=np.int64)
    return np.stack(rows), np.asarray(frames, dtype=np.int64)


def framesets_from_arrays(
    frame: NDArray[np.integer], cam: NDArray[np.integer], xy_px: FloatArray
) -> list[list[Blobs2D]]:
    """A blob table (`frame` (N,), `cam` (N,), `xy` (N, 2)), as in `detections_2d.npz`, → frame sets."""
    order = np.lexsort((cam, frame))
    frame, cam, xy_px = frame[order], cam[order], np.asarray(xy_px, dtype=np.float64)[order]
    out: list[list[Blobs2D]] = []
    starts = np.flatnonzero(np.r_[True, np.diff(frame) != 0])
    for s, e in zip(starts, np.r_[starts[1:], frame.size], strict=True):
        fs = []
        for c in np.unique(cam[s:e]):
            sel = slice(s, e)
            m = cam[sel] == c
            fs.append(Blobs2D(int(c), int(frame[s]), 0, xy_px[sel][m]))
        out.append(fs)
    return out
