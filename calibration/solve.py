"""The whole-rig wand calibration, end to end: links check → initial poses → bundle adjustment → world frame
→ quality report.

Owns `calibrate_wand` and `WandCalibration`. With an initial rig its poses start the solve and the result is
re-anchored onto it (rigid fit of the camera centres), so the world frame stays where the operator had it; from
scratch (poses unknown, intrinsics known) the poses come from `calibration.init` and the world is provisional —
origin at the centre of the wand points, up from the cameras' mean image "up" — until `calibration.ground`
sets the floor. Not here: reading recordings (the `calibrate` command), the ground plane (`calibration.ground`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from calibration.bundle import BundleOptions, Progress, WandSolution, bundle_adjust_wand
from calibration.init import MIN_SHARED_FRAMES, check_links, initial_rig
from calibration.report import QualityThresholds, quality_report
from calibration.synthetic import umeyama
from calibration.wand import WandSpec
from mvcap.errors import CalibrationError
from mvcap.geometry import FloatArray, Rig


@dataclass(frozen=True, eq=False)
class WandCalibration:
    """The solved rig (figures in `rig.meta["calibration"]`), its report (JSON-safe dict) and the raw solve."""

    rig: Rig
    report: dict[str, Any]
    solution: WandSolution


def transform_rig(rig: Rig, R: FloatArray, t_mm: FloatArray) -> Rig:
    """Move the world: new = R old + t. Cameras keep their place in the scene; their poses are re-expressed."""
    cams = [c.with_pose(c.R @ R.T, c.t_mm - c.R @ R.T @ t_mm) for c in rig.cameras]
    return rig.with_cameras(cams)


def _anchor_to(solved: Rig, reference: Rig) -> Rig:
    src = np.stack([c.center_mm for c in solved.cameras])
    dst = np.stack([c.center_mm for c in reference.cameras])
    _, R, t = umeyama(src, dst, with_scale=False)
    return transform_rig(solved, R, t)


def provisional_world(rig: Rig, points_mm: FloatArray) -> Rig:
    """Origin at the wand points' centre, `rig.up_axis` along the cameras' mean image up (−y of each camera)."""
    up = -np.mean([c.R[1] for c in rig.cameras], axis=0)  # image y points down; world rows of R
    up /= np.linalg.norm(up)
    target = rig.up_vector
    v = np.cross(up, target)
    s, c = np.linalg.norm(v), float(up @ target)
    if s < 1e-12:
        R = np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    else:
        vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
        R = np.eye(3) + vx + vx @ vx * ((1 - c) / s**2)
    centre = np.nanmean(points_mm.reshape(-1, 3), axis=0)
    return transform_rig(rig, R, -R @ centre)


def calibrate_wand(
    rig: Rig,
    uv_px: FloatArray,
    spec: WandSpec,
    use_initial_poses: bool = True,
    options: BundleOptions | None = None,
    thresholds: QualityThresholds | None = None,
    min_shared: int = MIN_SHARED_FRAMES,
    progress: Progress | None = None,
) -> WandCalibration:
    """Solve the rig from wand observations `uv_px` (F, C, K, 2) (distorted px, NaN = unseen).

    `rig` gives the cameras and intrinsics; its poses start the solve when `use_initial_poses`.
    Raises `CalibrationError` naming any camera not linked to the others by ≥ `min_shared` wand frames.
    """
    if uv_px.ndim != 4 or uv_px.shape[1] != len(rig) or uv_px.shape[2] != spec.n_markers:
        raise CalibrationError(
            f"observations have shape {uv_px.shape}, expected (frames, {len(rig)} cameras, "
            f"{spec.n_markers} markers, 2)"
        )
    report_progress = progress or (lambda _f, _m: None)
    report_progress(0.0, f"{uv_px.shape[0]} wand frames, checking camera links")
    check_links(rig, uv_px, min_shared)
    start = rig
    if not use_initial_poses:
        report_progress(0.05, "initial poses from pairwise essential matrices")
        start = initial_rig(rig, uv_px, spec, min_shared)

    def ba_progress(fraction: float, message: str) -> None:
        report_progress(0.1 + 0.8 * fraction, message)

    solution = bundle_adjust_wand(start, uv_px, spec, options, progress=ba_progress)
    solved = (
        _anchor_to(solution.rig, rig)
        if use_initial_poses
        else provisional_world(solution.rig, solution.points_mm)
    )
    report_progress(0.92, "quality report")
    report = quality_report(solved, uv_px, solution.residuals_px, spec, thresholds)
    report["solver"] = {
        "frames": int(uv_px.shape[0]),
        "initialisation": "given rig" if use_initial_poses else "pairwise essential matrices",
        "fixed_camera": rig.cameras[solution.fixed_camera].name,
        "nfev": solution.nfev,
        "inlier_share": float(solution.inlier.sum() / max(1, np.isfinite(uv_px[..., 0]).sum())),
        "refine_intrinsics": bool((options or BundleOptions()).refine_intrinsics),
    }
    meta = dict(solved.meta)
    meta["calibration"] = {"method": "wand", **_summary(report)}
    solved = replace(solved, meta=meta)
    report_progress(1.0, f"done: {report['status']}, RMS {report['reprojection_rms_px']:.3f} px")
    return WandCalibration(solved, report, replace(solution, rig=solved))


def _summary(report: dict[str, Any]) -> dict[str, Any]:
    keep = ("status", "reprojection_rms_px", "residual_3d_mean_mm", "points", "wand", "solver")
    out = {k: report[k] for k in keep if k in report}
    out["cameras"] = {n: {"rms_px": c["rms_px"], "points": c["points"]} for n, c in report["cameras"].items()}
    out["coverage_share"] = report["coverage"]["share"]
    return out
