"""Synthetic observations and rig comparison, for tests, benchmarks and the `--simulate` path of the CLI.

Owns `project_scene` (marker trajectories through a rig → noisy pixel observations, NaN where a camera cannot
see a marker), `perturb_rig` (seeded pose errors), `umeyama` (similarity alignment of point sets) and
`compare_rigs` (camera position and angle errors of a solved rig against the truth after aligning the camera
centres). Not here: rendering images (`drivers.mock`), solving (`calibration.bundle`).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from mvcap.geometry import FloatArray, Rig


def project_scene(
    rig: Rig, positions_mm: FloatArray, noise_px: float = 0.1, seed: int = 0, margin_px: float = 2.0
) -> FloatArray:
    """`positions_mm` (F, M, 3) → `uv_px` (F, C, M, 2) distorted px + Gaussian noise; NaN = not visible."""
    rng = np.random.default_rng(seed)
    f, m, _ = positions_mm.shape
    flat = positions_mm.reshape(-1, 3)
    present = np.all(np.isfinite(flat), axis=1)
    out = np.full((f, len(rig), m, 2), np.nan)
    for ci, cam in enumerate(rig.cameras):
        uv = np.full((flat.shape[0], 2), np.nan)
        uv[present] = cam.project(flat[present])
        ok = present.copy()
        ok[present] = (cam.depth_mm(flat[present]) > 0) & cam.in_image(uv[present], margin_px)
        uv = uv + rng.normal(0.0, noise_px, uv.shape)
        uv[~ok] = np.nan
        out[:, ci] = uv.reshape(f, m, 2)
    return out


def _small_rotation(rng: np.random.Generator, angle_deg: float) -> FloatArray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    R, _ = cv2.Rodrigues(axis * np.radians(angle_deg))
    return np.asarray(R, dtype=np.float64)


def perturb_rig(rig: Rig, position_mm: float = 50.0, angle_deg: float = 2.0, seed: int = 0) -> Rig:
    """Move every camera centre by `position_mm` and turn it by `angle_deg`, in seeded random directions."""
    rng = np.random.default_rng(seed)
    cams = []
    for cam in rig.cameras:
        step = rng.normal(size=3)
        centre = cam.center_mm + position_mm * step / np.linalg.norm(step)
        R = _small_rotation(rng, angle_deg) @ cam.R
        cams.append(cam.with_pose(R, -R @ centre))
    return rig.with_cameras(cams)


def umeyama(
    src: FloatArray, dst: FloatArray, with_scale: bool = True
) -> tuple[float, FloatArray, FloatArray]:
    """Similarity (s, R, t) minimising ‖dst − (s R src + t)‖² over rows of `src`, `dst` (N, 3) (Umeyama 1991)."""
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - mu_s, dst - mu_d
    cov = b.T @ a / src.shape[0]
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    var = float(np.mean(np.sum(a * a, axis=1)))
    s = float(np.trace(np.diag(S) @ D) / var) if with_scale else 1.0
    return s, R, mu_d - s * R @ mu_s


@dataclass(frozen=True)
class RigComparison:
    """Per camera position error (C,) mm and orientation error (C,) degrees, after alignment; `scale` found."""

    position_err_mm: FloatArray
    angle_err_deg: FloatArray
    scale: float


def compare_rigs(solved: Rig, truth: Rig, with_scale: bool = True) -> RigComparison:
    """Align `solved` onto `truth` by the camera centres (Umeyama) and measure what is left."""
    src = np.stack([c.center_mm for c in solved.cameras])
    dst = np.stack([c.center_mm for c in truth.cameras])
    s, R, t = umeyama(src, dst, with_scale)
    pos = np.linalg.norm((s * src @ R.T + t) - dst, axis=1)
    ang = []
    for cs, ct in zip(solved.cameras, truth.cameras, strict=True):
        # solved world→cam is cs.R; in the truth world it is cs.R Rᵀ.
        rel = (cs.R @ R.T) @ ct.R.T
        ang.append(np.degrees(np.arccos(np.clip((np.trace(rel) - 1) / 2, -1.0, 1.0))))
    return RigComparison(pos, np.asarray(ang), s)
