"""Ground plane and origin from an L-frame: the floor becomes the plane normal to `rig.up_axis`, the L's corner
the origin, its long arm the next axis after up (z-up: +x, y-up: +z, x-up: +y) and its short arm the one after.

Owns `LFrameSpec`, `identify_lframe` (3 or 4 unordered 3D points → corner, long, short[, mid] by their
distances), `ground_transform` (→ R, t with new = R old + t), `lframe_points` (frame sets of blobs + a rig →
the static markers' 3D points, matched between cameras along epipolar lines) and `set_ground`.
Not here: solving camera poses (`calibration.solve`); `calibration.solve.transform_rig` moves the rig.

A physical L-frame can lie either way up only one way: "up" is the side of the floor the cameras are on, so a
mirrored L (short arm on the other side) still gives a right-handed world; its short arm then points along −.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace

import numpy as np

from calibration.bundle import triangulate_rig
from calibration.solve import transform_rig
from mvcap.errors import CalibrationError
from mvcap.geometry import FloatArray, Rig
from mvcap.messages import Blobs2D


@dataclass(frozen=True)
class LFrameSpec:
    """Marker positions: corner, end of the long arm, end of the short arm, optional mid marker on the long arm
    (`mid_mm` from the corner, 0 = none). `height_mm`: marker centres above the floor."""

    long_mm: float = 600.0
    short_mm: float = 400.0
    mid_mm: float = 200.0
    height_mm: float = 8.0
    tolerance_mm: float = 15.0

    def template(self, n_markers: int) -> FloatArray:
        pts = [[0.0, 0.0, 0.0], [self.long_mm, 0.0, 0.0], [0.0, self.short_mm, 0.0]]
        if n_markers == 4:
            if self.mid_mm <= 0:
                raise CalibrationError(
                    "found 4 L-frame markers but the spec has no mid marker (--lframe ...,mid=MM)"
                )
            pts.append([self.mid_mm, 0.0, 0.0])
        return np.asarray(pts)


def _pairwise(p: FloatArray) -> FloatArray:
    return np.asarray(np.linalg.norm(p[:, None] - p[None], axis=2), dtype=np.float64)


def identify_lframe(points_mm: FloatArray, spec: LFrameSpec) -> FloatArray:
    """Order 3 or 4 points (M, 3) as corner, long, short[, mid] by matching their distances to the spec."""
    pts = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
    m = pts.shape[0]
    if m not in (3, 4):
        raise CalibrationError(
            f"found {m} L-frame markers, expected 3 or 4; clear other markers from the floor and the view"
        )
    want = _pairwise(spec.template(m))
    best, best_err = None, np.inf
    for perm in itertools.permutations(range(m)):
        err = float(np.max(np.abs(_pairwise(pts[list(perm)]) - want)))
        if err < best_err:
            best, best_err = list(perm), err
    if best is None or best_err > spec.tolerance_mm:
        raise CalibrationError(
            f"the {m} markers do not match the L-frame (long {spec.long_mm} mm, short {spec.short_mm} mm): "
            f"distances off by {best_err:.1f} mm; check the L-frame spec or the calibration"
        )
    return pts[best]


def ground_transform(ordered_mm: FloatArray, rig: Rig, spec: LFrameSpec) -> tuple[FloatArray, FloatArray]:
    """(R, t) with new = R old + t that puts the floor, origin and axes on the L-frame (see module docstring)."""
    corner, long_end, short_end = ordered_mm[:3]
    a = long_end - corner
    a /= np.linalg.norm(a)
    up = np.cross(a, short_end - corner)
    up /= np.linalg.norm(up)
    cams_mean = np.mean([c.center_mm for c in rig.cameras], axis=0)
    if up @ (cams_mean - corner) < 0:
        up = -up
    b = np.cross(up, a)
    i_up = "xyz".index(rig.up_axis)
    i_long, i_short = (i_up + 1) % 3, (i_up + 2) % 3
    E = np.zeros((3, 3))
    E[i_long, 0], E[i_short, 1], E[i_up, 2] = 1.0, 1.0, 1.0
    R = E @ np.stack([a, b, up])
    origin = corner - spec.height_mm * up
    return R, -R @ origin


def set_ground(rig: Rig, points_mm: FloatArray, spec: LFrameSpec) -> tuple[Rig, dict[str, object]]:
    """The rig moved onto the L-frame, and a summary (marker fit, floor tilt that was corrected)."""
    ordered = identify_lframe(points_mm, spec)
    R, t = ground_transform(ordered, rig, spec)
    moved = transform_rig(rig, R, t)
    new_pts = ordered @ R.T + t
    tilt = float(np.degrees(np.arccos(np.clip(R[:, "xyz".index(rig.up_axis)] @ rig.up_vector, -1, 1))))
    summary: dict[str, object] = {
        "lframe_markers_mm": np.round(new_pts, 3).tolist(),
        "lframe_fit_mm": float(np.max(np.abs(_pairwise(ordered) - _pairwise(spec.template(len(ordered)))))),
        "rotation_applied_deg": float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))),
        "old_up_tilt_deg": tilt,
    }
    meta = dict(moved.meta)
    cal = dict(meta.get("calibration", {}) or {})  # type: ignore[call-overload]
    cal["ground"] = summary
    meta["calibration"] = cal
    return replace(moved, meta=meta), summary


def _epipolar_candidates(
    rig: Rig, ref: int, other: int, xy_ref: FloatArray, xy_other: FloatArray
) -> FloatArray:
    """Epipolar distance (N, M) px in `other` of each of its blobs from each reference blob's epipolar line."""
    ca, cb = rig.cameras[ref], rig.cameras[other]
    R = cb.R @ ca.R.T
    t = cb.t_mm - R @ ca.t_mm
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    xa = np.c_[ca.undistort(xy_ref), np.ones(len(xy_ref))]
    xb = np.c_[cb.undistort(xy_other), np.ones(len(xy_other))]
    lines = xa @ (tx @ R).T  # (N, 3) lines in b's normalised image
    d = np.abs(lines @ xb.T) / np.linalg.norm(lines[:, :2], axis=1, keepdims=True)
    return np.asarray(d * cb.K[0, 0], dtype=np.float64)


def _support(
    P: FloatArray, ideal: list[FloatArray], X: FloatArray, tol_px: float
) -> tuple[int, float, FloatArray]:
    """Cameras whose nearest blob lies within `tol_px` of X's projection: (count, total px, uv (C, 2) NaN)."""
    uv = np.full((len(ideal), 2), np.nan)
    total = 0.0
    for ci, blobs in enumerate(ideal):
        if blobs.shape[0] == 0:
            continue
        proj = P[ci] @ np.r_[X, 1.0]
        d = np.linalg.norm(blobs - proj[:2] / proj[2], axis=1)
        j = int(np.argmin(d))
        if d[j] < tol_px:
            uv[ci] = blobs[j]
            total += float(d[j])
    return int(np.isfinite(uv[:, 0]).sum()), total, uv


def _frame_points(rig: Rig, frameset: Sequence[Blobs2D], tol_px: float = 2.0) -> FloatArray:
    """Triangulate every blob of the best-seeing camera: each epipolar candidate in another camera proposes a
    point; the one that the most cameras confirm (a blob within `tol_px` of its projection) wins."""
    by_cam = {b.camera_id: b.xy_px for b in frameset if len(b)}
    present = [i for i, c in enumerate(rig.cameras) if c.id in by_cam]
    if len(present) < 2:
        return np.zeros((0, 3))
    P = np.stack([c.P for c in rig.cameras])
    ideal = [c.undistort_px(by_cam[c.id]) if c.id in by_cam else np.zeros((0, 2)) for c in rig.cameras]
    ref = max(present, key=lambda i: (len(by_cam[rig.cameras[i].id]), -i))
    out = []
    for r in range(ideal[ref].shape[0]):
        best: tuple[int, float, FloatArray] | None = None
        for other in present:
            if other == ref:
                continue
            d = _epipolar_candidates(
                rig, ref, other, by_cam[rig.cameras[ref].id][r : r + 1], by_cam[rig.cameras[other].id]
            )
            for j in np.flatnonzero(d[0] < 3.0):
                pair = np.full((1, len(rig), 2), np.nan)
                pair[0, ref], pair[0, other] = ideal[ref][r], ideal[other][j]
                X = triangulate_rig(rig, pair)[0]
                if not np.all(np.isfinite(X)):
                    continue
                cand = _support(P, ideal, X, tol_px)
                if best is None or (cand[0], -cand[1]) > (best[0], -best[1]):
                    best = cand
        if best is not None and best[0] >= 3:
            out.append(triangulate_rig(rig, best[2][None])[0])
    return np.asarray(out).reshape(-1, 3)


def lframe_points(rig: Rig, framesets: Iterable[Sequence[Blobs2D]], cluster_mm: float = 20.0) -> FloatArray:
    """Static markers seen over frame sets → their 3D points (M, 3): per-frame triangulations clustered."""
    all_pts: list[FloatArray] = []
    n_frames = 0
    for fs in framesets:
        n_frames += 1
        all_pts.append(_frame_points(rig, fs))
    pts = np.concatenate(all_pts) if all_pts else np.zeros((0, 3))
    centres: list[FloatArray] = []
    remaining = pts
    while remaining.shape[0]:
        d = np.linalg.norm(remaining[:, None] - remaining[None], axis=2)
        counts = (d < cluster_mm).sum(axis=1)
        i = int(np.argmax(counts))
        member = d[i] < cluster_mm
        if member.sum() >= max(1, n_frames // 2):
            centres.append(np.median(remaining[member], axis=0))
        remaining = remaining[~member]
    return np.asarray(centres).reshape(-1, 3)
