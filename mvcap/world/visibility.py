"""Natural occlusion: which camera sees which marker in which frame.

Owns the visibility model the mock cameras render through. A marker drops out of one camera (only that one)
when it is missing in the scene (NaN), behind the camera, outside the image, facing away from the camera
(normal · direction-to-camera below a threshold), hidden behind the body (the segment camera → marker passes
through a body capsule that does not contain the marker itself), or scripted hidden (`Scene.hidden`).
Also estimates a body axis and normals for scenes that only have marker positions (C3D, TRC).

Not here: pixels (`drivers.mock`), marker-on-marker merging in the image (that is the detector's problem, as in
a real system). Everything is vectorised over frames, markers and capsules; cameras are a short loop.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from mvcap.geometry import Camera, Rig
from mvcap.world import Scene

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

_CHUNK_FRAMES = 256


@dataclass(frozen=True)
class VisibilityConfig:
    """Thresholds of the visibility model.

    `facing_min_cos`: a marker is seen when normal · unit(camera − marker) exceeds this; −0.2 (up to 101°)
    because a sphere standing off the skin still shows its top a little past 90°.
    `near_mm`: nearest depth in front of the camera. `margin_px`: how far inside the image border the marker
    centre must be. `occluder_clearance_mm`: the part of the sight line next to the marker (beyond its radius)
    that a capsule may graze without hiding it, since a marker stands off the skin.
    """

    facing_min_cos: float = -0.2
    near_mm: float = 100.0
    margin_px: float = 2.0
    occluder_clearance_mm: float = 12.0


def _up_index(up_axis: str) -> int:
    return "xyz".index(up_axis) if up_axis in ("x", "y", "z") else 2


def _segment_distance(p0: FloatArray, d1: FloatArray, q0: FloatArray, d2: FloatArray) -> FloatArray:
    """Closest distance between segments p0 + s d1 and q0 + t d2 (s, t in [0, 1]), broadcast over leading axes.

    Ericson, Real-Time Collision Detection, §5.1.9, with the degenerate cases handled by `np.where`.
    """
    r = p0 - q0
    a = np.einsum("...i,...i->...", d1, d1)
    e = np.einsum("...i,...i->...", d2, d2)
    b = np.einsum("...i,...i->...", d1, d2)
    c = np.einsum("...i,...i->...", d1, r)
    f = np.einsum("...i,...i->...", d2, r)
    a_safe = np.maximum(a, 1e-12)
    e_safe = np.maximum(e, 1e-12)
    denom = a * e - b * b
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.where(
            denom > 1e-9 * a_safe * e_safe, np.clip((b * f - c * e) / np.maximum(denom, 1e-300), 0, 1), 0.0
        )
        t = np.where(e > 1e-12, (b * s + f) / e_safe, 0.0)
        s = np.where(t < 0, np.clip(-c / a_safe, 0, 1), np.where(t > 1, np.clip((b - c) / a_safe, 0, 1), s))
        t = np.clip(t, 0, 1)
    closest = r + s[..., None] * d1 - t[..., None] * d2
    return np.asarray(np.linalg.norm(closest, axis=-1), dtype=np.float64)


def scene_capsules(scene: Scene) -> tuple[FloatArray, FloatArray] | None:
    """Every occluding capsule of the scene: axes (F, K, 2, 3) and radii (K,), or None if it has none."""
    axes: list[FloatArray] = []
    radii: list[FloatArray] = []
    if scene.body_axis_mm is not None and scene.body_radius_mm > 0:
        axes.append(np.asarray(scene.body_axis_mm, dtype=np.float64)[:, None])
        radii.append(np.array([scene.body_radius_mm]))
    if scene.capsules_mm is not None and scene.capsule_radii_mm is not None:
        axes.append(np.asarray(scene.capsules_mm, dtype=np.float64))
        radii.append(np.asarray(scene.capsule_radii_mm, dtype=np.float64))
    if not axes:
        return None
    return np.concatenate(axes, axis=1), np.concatenate(radii)


def _occluded(
    center: FloatArray, pts: FloatArray, axes: FloatArray, radii: FloatArray, stop_mm: float
) -> BoolArray:
    """(F, M): the sight line camera → marker (stopping `stop_mm` short of it) passes through a capsule.

    `pts` (F, M, 3) (finite), `axes` (F, K, 2, 3), `radii` (K,). A capsule containing the marker is ignored.
    """
    ray = pts - center
    length = np.linalg.norm(ray, axis=2, keepdims=True)
    end = pts - ray / np.maximum(length, 1e-9) * np.minimum(stop_mm, 0.5 * length)
    a0 = axes[:, None, :, 0]  # (F, 1, K, 3)
    d2 = axes[:, None, :, 1] - a0
    through = _segment_distance(center[None, None, None], (end - center)[:, :, None], a0, d2) < radii
    # The marker's own capsule (it sits on its surface) never hides it.
    zero = np.zeros_like(pts[:, :, None])
    inside = _segment_distance(pts[:, :, None], zero, a0, d2) < radii + 0.5 * stop_mm
    return np.asarray(np.any(through & ~inside, axis=2), dtype=np.bool_)


def _hidden_mask(scene: Scene, cam: Camera, frames: NDArray[np.int64]) -> BoolArray:
    """(F', M) scripted occlusion for one camera."""
    out = np.zeros((frames.size, scene.n_markers), dtype=bool)
    for (marker, cam_name), ranges in scene.hidden.items():
        if cam_name != cam.name:
            continue
        for start, stop in ranges:
            out[(frames >= start) & (frames < stop), marker] = True
    return out


def _camera_visibility(
    scene: Scene, cam: Camera, frames: NDArray[np.int64], config: VisibilityConfig
) -> tuple[BoolArray, FloatArray]:
    """(F', M) visibility and (F', M, 2) projections of one camera over some frames."""
    pts = scene.positions_mm[frames]
    f_n, m_n, _ = pts.shape
    present = np.all(np.isfinite(pts), axis=2)
    safe = np.where(present[..., None], pts, 0.0)
    flat = safe.reshape(-1, 3)
    depth = cam.depth_mm(flat).reshape(f_n, m_n)
    uv = cam.project(flat).reshape(f_n, m_n, 2)
    vis = present & (depth > config.near_mm)
    vis &= cam.in_image(uv.reshape(-1, 2), config.margin_px).reshape(f_n, m_n)
    to_cam = cam.center_mm - safe
    if scene.normals is not None:
        normals = scene.normals[frames]
        cosang = np.einsum("fmi,fmi->fm", normals, to_cam) / np.maximum(np.linalg.norm(to_cam, axis=2), 1e-9)
        vis &= ~(cosang < config.facing_min_cos)  # NaN normal = unknown: keep
    caps = scene_capsules(scene)
    if caps is not None:
        stop = scene.marker_diameter_mm / 2 + config.occluder_clearance_mm
        vis &= ~_occluded(cam.center_mm, safe, caps[0][frames], caps[1], stop)
    vis &= ~_hidden_mask(scene, cam, frames)
    uv[~vis] = np.nan
    return vis, uv


def visibility(
    scene: Scene,
    rig: Rig,
    frames: Sequence[int] | NDArray[np.int64],
    cameras: Sequence[int] | None = None,
    config: VisibilityConfig | None = None,
) -> tuple[BoolArray, FloatArray]:
    """Visibility (F', C', M) and distorted pixel positions (F', C', M, 2), NaN where not visible."""
    cfg = config or VisibilityConfig()
    idx = np.asarray(frames, dtype=np.int64).ravel()
    cams = list(range(len(rig))) if cameras is None else list(cameras)
    vis = np.zeros((idx.size, len(cams), scene.n_markers), dtype=bool)
    uv = np.full((idx.size, len(cams), scene.n_markers, 2), np.nan)
    for lo in range(0, idx.size, _CHUNK_FRAMES):
        chunk = idx[lo : lo + _CHUNK_FRAMES]
        for c, cam_index in enumerate(cams):
            v, p = _camera_visibility(scene, rig.cameras[cam_index], chunk, cfg)
            vis[lo : lo + chunk.size, c] = v
            uv[lo : lo + chunk.size, c] = p
    return vis, uv


def visible_mask(
    scene: Scene, rig: Rig, scene_frame: int, config: VisibilityConfig | None = None
) -> BoolArray:
    """(C, M): which camera sees which marker in one scene frame."""
    return np.asarray(visibility(scene, rig, [scene_frame], config=config)[0][0], dtype=np.bool_)


def estimate_body(positions_mm: FloatArray, up_axis: str) -> tuple[FloatArray, float, FloatArray]:
    """A body for scenes that only know marker positions: a vertical capsule and horizontal normals.

    Per frame the axis is vertical through the centroid of the present markers, from their lowest to their
    highest; the radius is 0.6 × the take's median horizontal marker distance from the axis; a marker's normal
    is the horizontal direction away from the axis (NaN when the marker is missing or on the axis).
    Returns axis (F, 2, 3) bottom/top mm, radius mm, normals (F, M, 3).
    """
    up = _up_index(up_axis)
    present = np.all(np.isfinite(positions_mm), axis=2)
    with np.errstate(invalid="ignore"):
        centroid = np.nanmean(np.where(present[..., None], positions_mm, np.nan), axis=1)  # (F, 3)
        low = np.nanmin(positions_mm[..., up], axis=1)
        high = np.nanmax(positions_mm[..., up], axis=1)
    bottom, top = centroid.copy(), centroid.copy()
    bottom[:, up], top[:, up] = low, high
    horizontal = positions_mm - centroid[:, None]
    horizontal[..., up] = 0.0
    dist = np.linalg.norm(horizontal, axis=2)
    finite = dist[np.isfinite(dist)]
    radius = float(0.6 * np.median(finite)) if finite.size else 0.0
    with np.errstate(invalid="ignore", divide="ignore"):
        normals = horizontal / dist[..., None]
    normals[~(dist > 1.0)] = np.nan
    axis = np.stack([bottom, top], axis=1)
    return axis, radius, normals
