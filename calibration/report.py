"""The calibration quality report: what a studio checks before it trusts a calibration.

Owns `QualityThresholds` (configurable pass / warn / fail limits) and `quality_report`, which returns a JSON-safe
dict: overall and per camera reprojection RMS (px) and number of points; the same per binocular pair, with the
wand length seen by that pair alone; wand length mean and SD (mm) from an independent DLT triangulation per
frame (not the bundle adjustment's constrained wand, whose length is exact by construction); the mean 3D ray
residual (mm); coverage of the volume (voxels seen by ≥ 2 cameras that hold wand points) and of each image
(grid cells with observations); and the checks with their status. `format_report` prints it.
Not here: solving (`calibration.bundle`, `calibration.board`).

Defaults follow Qualisys' acceptance guidance (average residual 1–2 mm, ≥ 300 points per camera, wand-length
SD 1–2 mm, warning at 3 mm), set tighter so that a good mvcap calibration sits well inside them.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from calibration.bundle import triangulate_frames
from calibration.wand import WandSpec
from mvcap.geometry import FloatArray, Rig

STATUS_ORDER = {"pass": 0, "warn": 1, "fail": 2}


@dataclass(frozen=True)
class QualityThresholds:
    """Limits: a value beyond `*_warn` warns, beyond `*_fail` fails (for counts and shares: below)."""

    rms_px_warn: float = 0.5
    rms_px_fail: float = 1.0
    residual_mm_warn: float = 1.0
    residual_mm_fail: float = 2.0
    wand_sd_mm_warn: float = 1.0
    wand_sd_mm_fail: float = 3.0
    points_warn: int = 300
    points_fail: int = 50
    image_coverage_warn: float = 0.3
    image_coverage_fail: float = 0.1
    volume_coverage_warn: float = 0.3
    voxel_mm: float = 250.0
    image_grid: tuple[int, int] = (8, 6)


def _rms(r: FloatArray) -> float:
    """RMS of the pixel distance of residual rows (..., 2), ignoring NaN; NaN if none."""
    d2 = np.sum(r.reshape(-1, 2) ** 2, axis=1)
    d2 = d2[np.isfinite(d2)]
    return float(np.sqrt(d2.mean())) if d2.size else float("nan")


def _status_high(value: float, warn: float, fail: float) -> str:
    if not np.isfinite(value) or value > fail:
        return "fail"
    return "warn" if value > warn else "pass"


def _status_low(value: float, warn: float, fail: float) -> str:
    if not np.isfinite(value) or value < fail:
        return "fail"
    return "warn" if value < warn else "pass"


def image_coverage(uv_px: FloatArray, image_size: tuple[int, int], grid: tuple[int, int]) -> float:
    """Share of a `grid` (cols, rows) of image cells holding at least one observation; `uv_px` (N, 2)."""
    pts = uv_px[np.all(np.isfinite(uv_px), axis=1)]
    if pts.size == 0:
        return 0.0
    w, h = image_size
    cx = np.clip((pts[:, 0] / w * grid[0]).astype(int), 0, grid[0] - 1)
    cy = np.clip((pts[:, 1] / h * grid[1]).astype(int), 0, grid[1] - 1)
    return float(np.unique(cy * grid[0] + cx).size / (grid[0] * grid[1]))


def volume_coverage(rig: Rig, points_mm: FloatArray, voxel_mm: float) -> dict[str, Any]:
    """Voxels of the points' bounding box that ≥ 2 cameras see, and the share of them holding points."""
    pts = points_mm.reshape(-1, 3)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if pts.shape[0] == 0:
        return {"voxel_mm": voxel_mm, "voxels_seen_by_2": 0, "voxels_with_points": 0, "share": 0.0}
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    n = np.maximum(1, np.ceil((hi - lo) / voxel_mm)).astype(int)
    axes = [lo[i] + voxel_mm * (np.arange(n[i]) + 0.5) for i in range(3)]
    centres = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    seen = np.zeros(centres.shape[0], dtype=int)
    for cam in rig.cameras:
        ok = cam.depth_mm(centres) > 0
        ok &= cam.in_image(cam.project(centres))
        seen += ok
    idx = np.clip(((pts - lo) / voxel_mm).astype(int), 0, n - 1)
    occupied = np.zeros(centres.shape[0], dtype=bool)
    occupied[np.ravel_multi_index(idx.T, tuple(n))] = True
    visible = seen >= 2
    share = float((occupied & visible).sum() / visible.sum()) if visible.any() else 0.0
    return {
        "voxel_mm": voxel_mm,
        "voxels_seen_by_2": int(visible.sum()),
        "voxels_with_points": int((occupied & visible).sum()),
        "share": share,
    }


def ray_residual_mm(rig: Rig, uv_px: FloatArray, points_mm: FloatArray) -> float:
    """Mean distance (mm) of triangulated points (F, K, 3) from the rays of the cameras that saw them."""
    dists = []
    for ci, cam in enumerate(rig.cameras):
        uv = uv_px[:, ci].reshape(-1, 2)
        p = points_mm.reshape(-1, 3)
        ok = np.all(np.isfinite(uv), axis=1) & np.all(np.isfinite(p), axis=1)
        if not ok.any():
            continue
        o, d = cam.rays(uv[ok])
        v = p[ok] - o
        dists.append(np.linalg.norm(v - np.sum(v * d, axis=1, keepdims=True) * d, axis=1))
    return float(np.mean(np.concatenate(dists))) if dists else float("nan")


def _wand_lengths(points_mm: FloatArray) -> FloatArray:
    ends = points_mm[:, -1] - points_mm[:, 0]
    length = np.linalg.norm(ends, axis=1)
    out: FloatArray = length[np.isfinite(length)]
    return out


def _pair_entry(
    rig: Rig, uv_px: FloatArray, residuals_px: FloatArray, a: int, b: int, wand: WandSpec | None
) -> dict[str, Any]:
    both = np.all(np.isfinite(uv_px[:, [a, b]]), axis=(1, 3))  # (F, K)
    res = residuals_px[:, [a, b]][np.repeat(both[:, None, :], 2, axis=1)]
    entry: dict[str, Any] = {"rms_px": _rms(res), "points": int(both.sum())}
    if wand is not None:
        frames = both.all(axis=1)
        sub = np.full_like(uv_px[frames], np.nan)
        sub[:, [a, b]] = uv_px[frames][:, [a, b]]
        lengths = _wand_lengths(triangulate_frames(rig, sub)) if frames.any() else np.zeros(0)
        entry["wand_frames"] = int(frames.sum())
        entry["wand_length_mean_mm"] = float(lengths.mean()) if lengths.size else float("nan")
        entry["wand_length_sd_mm"] = float(lengths.std(ddof=1)) if lengths.size > 1 else float("nan")
    return entry


def _check(name: str, value: float, status: str, limit: str, message: str) -> dict[str, Any]:
    return {"name": name, "value": value, "status": status, "limit": limit, "message": message}


def _camera_checks(
    rig: Rig, cams: dict[str, dict[str, Any]], th: QualityThresholds, target: str
) -> list[dict[str, Any]]:
    """Per camera checks; the advice names the `target` that was moved ("wand" or "board")."""
    more, move = (
        ("wave the wand more in front of", "wave it")
        if target == "wand"
        else ("show the board more to", "move it")
    )
    checks = []
    for cam in rig.cameras:
        c = cams[cam.name]
        st = _status_low(c["points"], th.points_warn, th.points_fail)
        checks.append(
            _check(
                f"camera {cam.name} points",
                c["points"],
                st,
                f"≥ {th.points_warn}",
                f"camera {cam.name}: {c['points']} points — {more} camera {cam.name}",
            )
        )
        st = _status_high(c["rms_px"], th.rms_px_warn, th.rms_px_fail)
        checks.append(
            _check(
                f"camera {cam.name} rms_px",
                c["rms_px"],
                st,
                f"≤ {th.rms_px_warn}",
                f"camera {cam.name}: reprojection RMS {c['rms_px']:.3f} px — check its focus, "
                "intrinsics and that it did not move during the capture",
            )
        )
        st = _status_low(c["image_coverage"], th.image_coverage_warn, th.image_coverage_fail)
        checks.append(
            _check(
                f"camera {cam.name} image_coverage",
                c["image_coverage"],
                st,
                f"≥ {th.image_coverage_warn}",
                f"camera {cam.name}: the {target} covered {100 * c['image_coverage']:.0f} % of the image — "
                f"{move} into the corners of camera {cam.name}'s view",
            )
        )
        c["status"] = max((ch["status"] for ch in checks[-3:]), key=STATUS_ORDER.__getitem__)
    return checks


def quality_report(
    rig: Rig,
    uv_px: FloatArray,
    residuals_px: FloatArray,
    wand: WandSpec | None = None,
    thresholds: QualityThresholds | None = None,
) -> dict[str, Any]:
    """The report (see the module docstring) for observations `uv_px` (F, C, K, 2) and their residuals
    (F, C, K, 2) (NaN = not used), K markers per frame (wand) or board points (`wand` None: the advice names
    the board)."""
    th = thresholds or QualityThresholds()
    used_uv = np.where(np.isfinite(residuals_px), uv_px, np.nan)
    cams: dict[str, dict[str, Any]] = {}
    for ci, cam in enumerate(rig.cameras):
        r = residuals_px[:, ci]
        cams[cam.name] = {
            "rms_px": _rms(r),
            "points": int(np.all(np.isfinite(r), axis=-1).sum()),
            "image_coverage": image_coverage(used_uv[:, ci].reshape(-1, 2), cam.image_size, th.image_grid),
        }
    target = "wand" if wand is not None else "board"
    checks = _camera_checks(rig, cams, th, target)
    points = triangulate_frames(rig, used_uv)
    residual = ray_residual_mm(rig, used_uv, points)
    checks.append(
        _check(
            "residual_3d_mean_mm",
            residual,
            _status_high(residual, th.residual_mm_warn, th.residual_mm_fail),
            f"≤ {th.residual_mm_warn}",
            f"mean 3D ray residual {residual:.3f} mm",
        )
    )
    report: dict[str, Any] = {
        "reprojection_rms_px": _rms(residuals_px),
        "points": int(np.all(np.isfinite(residuals_px), axis=-1).sum()),
        "residual_3d_mean_mm": residual,
        "cameras": cams,
        "pairs": {
            f"{rig.cameras[a].name}-{rig.cameras[b].name}": _pair_entry(
                rig, used_uv, residuals_px, a, b, wand
            )
            for a, b in rig.pairs
        },
    }
    if wand is not None:
        lengths = _wand_lengths(points)
        sd = float(lengths.std(ddof=1)) if lengths.size > 1 else float("nan")
        report["wand"] = {
            "spec_mm": list(wand.positions_mm),
            "frames": int(lengths.size),
            "length_mm": wand.length_mm,
            "length_mean_mm": float(lengths.mean()) if lengths.size else float("nan"),
            "length_sd_mm": sd,
            "length_rmse_mm": float(np.sqrt(np.mean((lengths - wand.length_mm) ** 2)))
            if lengths.size
            else float("nan"),
        }
        checks.append(
            _check(
                "wand_length_sd_mm",
                sd,
                _status_high(sd, th.wand_sd_mm_warn, th.wand_sd_mm_fail),
                f"≤ {th.wand_sd_mm_warn}",
                f"wand length SD {sd:.3f} mm",
            )
        )
    cov = volume_coverage(rig, points, th.voxel_mm)
    report["coverage"] = cov
    checks.append(
        _check(
            "volume_coverage",
            cov["share"],
            "warn" if cov["share"] < th.volume_coverage_warn else "pass",
            f"≥ {th.volume_coverage_warn}",
            f"points fill {100 * cov['share']:.0f} % of the volume seen by ≥ 2 cameras — "
            f"{'wave the wand' if target == 'wand' else 'move the board'} through the empty parts "
            "(low and high, near the edges)",
        )
    )
    report["checks"] = checks
    report["status"] = max((c["status"] for c in checks), key=STATUS_ORDER.__getitem__, default="pass")
    report["thresholds"] = asdict(th)
    safe: dict[str, Any] = _json_safe(report)
    return safe


def _json_safe(obj: Any) -> Any:
    """NaN → None and numpy scalars → Python, recursively."""
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


def format_report(report: dict[str, Any]) -> str:
    """A short text summary: overall figures, per camera and pair lines, then warnings and failures."""

    def f(v: Any, spec: str = ".3f") -> str:
        return "—" if v is None else format(v, spec)

    lines = [
        f"calibration {report['status'].upper()}: reprojection RMS {f(report['reprojection_rms_px'])} px "
        f"over {report['points']} points, 3D residual {f(report['residual_3d_mean_mm'])} mm"
    ]
    if "wand" in report:
        w = report["wand"]
        lines.append(
            f"wand {f(w['length_mm'], '.1f')} mm: mean {f(w['length_mean_mm'])} mm, "
            f"SD {f(w['length_sd_mm'])} mm over {w['frames']} frames"
        )
    lines.append(
        f"volume coverage {100 * report['coverage']['share']:.0f} % of {report['coverage']['voxels_seen_by_2']} voxels"
    )
    for name, c in report["cameras"].items():
        lines.append(
            f"  camera {name}: RMS {f(c['rms_px'])} px, {c['points']} points, "
            f"image coverage {100 * c['image_coverage']:.0f} % [{c['status']}]"
        )
    for name, p in report["pairs"].items():
        extra = f", wand SD {f(p.get('wand_length_sd_mm'))} mm" if "wand_length_sd_mm" in p else ""
        lines.append(f"  pair {name}: RMS {f(p['rms_px'])} px, {p['points']} points{extra}")
    for c in report["checks"]:
        if c["status"] != "pass":
            lines.append(f"{c['status'].upper()}: {c['message']}")
    return "\n".join(lines)
