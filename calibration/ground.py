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

from calibration.solve import transform_rig
from mvcap.errors import CalibrationError
from mvcap.geometry import FloatArray, Rig, triangulate_dlt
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


def _epipolar_match(rig: Rig, ref: int, other: int, xy_ref: FloatArray, xy_other: FloatArray) -> FloatArray:
    """For each reference blob, the other camera's blob nearest its epipolar line (N, 2), NaN if > 3 px."""
    ca, cb = rig.cameras[ref], rig.cameras[other]
    R = cb.R @ ca.R.T
    t = cb.t_mm - R @ ca.t_mm
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    E = tx @ R
    xa = np.c_[ca.undistort(xy_ref), np.ones(len(xy_ref))]
    xb = np.c_[cb.undistort(xy_other), np.ones(len(xy_other))]
    lines = xa @ E.T  # (N, 3) lines in b's normalised image
    d = np.abs(lines @ xb.T) / np.linalg.norm(lines[:, :2], axis=1, keepdims=True)  # (N, M)
    d *= cb.K[0, 0]
    out = np.full((len(xy_ref), 2), np.nan)
    j = np.argmin(d, axis=1)
    ok = d[np.arange(len(j)), j] < 3.0
    # A blob claimed by two reference blobs is ambiguous for both.
    counts = np.bincount(j[ok], minlength=len(xy_other))
    ok &= counts[j] == 1
    out[ok] = xy_other[j[ok]]
    return out


def _frame_points(rig: Rig, frameset: Sequence[Blobs2D]) -> FloatArray:
    by_cam = {b.camera_id: b.xy_px for b in frameset if len(b)}
    ids = [c.id for c in rig.cameras]
    present = [i for i, cid in enumerate(ids) if cid in by_cam]
    if len(present) < 2:
        return np.zeros((0, 3))
    ref = max(present, key=lambda i: (len(by_cam[ids[i]]), -i))
    xy_ref = by_cam[ids[ref]]
    uv = np.full((len(xy_ref), len(rig), 2), np.nan)
    uv[:, ref] = rig.cameras[ref].undistort_px(xy_ref)
    for i in present:
        if i != ref:
            match = _epipolar_match(rig, ref, i, xy_ref, by_cam[ids[i]])
            ok = np.all(np.isfinite(match), axis=1)
            uv[ok, i] = rig.cameras[i].undistort_px(match[ok])
    pts = triangulate_dlt(np.stack([c.P for c in rig.cameras]), uv)
    return pts[np.all(np.isfinite(pts), axis=1)]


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
