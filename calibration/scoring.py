"""The scorer of a calibrated rig on board observations, applied alike to any rig (ours, caliscope's, ...).

Owns `score_rig` and `load_caliscope_rig` (caliscope's `camera_array.toml`: per camera `matrix`, `distortions`,
`rotation` (a 3×3 matrix, or a Rodrigues vector), `translation` in metres, x_cam = R X + t → an mvcap `Rig` in
mm). The two figures (docs/calibration.md, "Board videos"):
- **reprojection RMS (px):** every board corner seen by ≥ 2 cameras in one synchronised frame is triangulated by
  linear DLT on undistorted pixels (`mvcap.geometry.triangulate_dlt`) and reprojected, with distortion, into
  every camera that saw it; RMS of the pixel distances over all those observations;
- **board-geometry RMS (mm):** for every pair of corners triangulated in the same frame, the triangulated
  distance minus the true distance on the board; RMS over all pairs.
Nothing is fitted here: the board poses of a solve are not used, so the score does not favour the solver that
produced the rig. Not here: solving (`calibration.videos`, `calibration.board`).
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from calibration.board import BoardObservations
from mvcap.errors import DataFileError
from mvcap.geometry import Camera, FloatArray, Rig, triangulate_dlt


def _undistorted(rig: Rig, uv: FloatArray) -> FloatArray:
    """(F, C, P, 2) distorted → ideal px, NaN kept."""
    out = np.full_like(uv, np.nan)
    for ci, cam in enumerate(rig.cameras):
        flat = uv[:, ci].reshape(-1, 2)
        ok = np.all(np.isfinite(flat), axis=1)
        ideal = np.full_like(flat, np.nan)
        ideal[ok] = cam.undistort_px(flat[ok])
        out[:, ci] = ideal.reshape(uv.shape[0], -1, 2)
    return out


def score_rig(rig: Rig, obs: BoardObservations) -> dict[str, Any]:
    """Both figures of `rig` on `obs` (camera = index into `rig.cameras`), with their counts and per camera
    reprojection RMS. See the module docstring."""
    uv, _ = obs.as_array(len(rig))
    n_f, n_c, n_p, _ = uv.shape
    seen = np.all(np.isfinite(uv), axis=3)  # (F, C, P)
    multi = seen.sum(axis=1) >= 2  # (F, P)
    ideal = _undistorted(rig, np.where(multi[:, None, :, None], uv, np.nan))
    P = np.stack([c.P for c in rig.cameras])
    X = triangulate_dlt(P, ideal.transpose(0, 2, 1, 3).reshape(n_f * n_p, n_c, 2)).reshape(n_f, n_p, 3)
    X[~multi] = np.nan
    per_cam: dict[str, Any] = {}
    sq: list[FloatArray] = []
    for ci, cam in enumerate(rig.cameras):
        m = seen[:, ci] & multi
        d2 = np.sum((cam.project(X[m]) - uv[:, ci][m]) ** 2, axis=1)
        sq.append(d2)
        per_cam[cam.name] = {
            "reprojection_rms_px": float(np.sqrt(d2.mean())) if d2.size else None,
            "observations": int(d2.size),
        }
    all_sq = np.concatenate(sq)
    errors: list[FloatArray] = []
    for f in range(n_f):
        ok = np.flatnonzero(multi[f])
        if ok.size < 2:
            continue
        i, j = np.triu_indices(ok.size, 1)
        measured = np.linalg.norm(X[f, ok[i]] - X[f, ok[j]], axis=1)
        true = np.linalg.norm(obs.board_points[ok[i]] - obs.board_points[ok[j]], axis=1)
        errors.append(measured - true)
    geo = np.concatenate(errors) if errors else np.zeros(0)
    return {
        "reprojection_rms_px": float(np.sqrt(all_sq.mean())) if all_sq.size else None,
        "observations": int(all_sq.size),
        "corners_triangulated": int(multi.sum()),
        "board_geometry_rms_mm": float(np.sqrt(np.mean(geo**2))) if geo.size else None,
        "board_geometry_mean_mm": float(geo.mean()) if geo.size else None,
        "corner_pairs": int(geo.size),
        "cameras": per_cam,
    }


def load_caliscope_rig(path: str | Path) -> Rig:
    """caliscope's `camera_array.toml` as a rig in mm; cameras named `cam_<id>`, in id order."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except FileNotFoundError as err:
        raise DataFileError(p, "no such camera array file") from err
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
        raise DataFileError(p, f"not a readable caliscope camera array ({err})") from err
    table = data.get("cameras") or {
        k.removeprefix("cam_"): v for k, v in data.items() if k.startswith("cam_")
    }
    if not table:
        raise DataFileError(p, "holds no [cameras.N] (or [cam_N]) tables")
    cams = []
    try:
        for key in sorted(table, key=int):
            c = table[key]
            R = np.asarray(c["rotation"], dtype=np.float64)
            if R.shape == (3,):
                import cv2

                R = np.asarray(cv2.Rodrigues(R)[0], dtype=np.float64)
            cams.append(
                Camera(
                    f"cam_{key}",
                    int(key),
                    (int(c["size"][0]), int(c["size"][1])),
                    np.asarray(c["matrix"], dtype=np.float64),
                    np.asarray(c["distortions"], dtype=np.float64),
                    R,
                    1000.0 * np.asarray(c["translation"], dtype=np.float64),
                )
            )
    except (KeyError, TypeError, ValueError) as err:
        raise DataFileError(
            p, f"camera entry without a usable matrix/distortions/rotation/translation ({err})"
        ) from err
    return Rig(tuple(cams), name=p.stem)


def load_any_rig(path: str | Path) -> Rig:
    """A rig to score: caliscope's `camera_array.toml` (by suffix .toml), else an mvcap rig file."""
    from mvcap.rigfile import load_rig

    return load_caliscope_rig(path) if Path(path).suffix.lower() == ".toml" else load_rig(path)


def matched_to(rig: Rig, reference: Rig, path: str | Path) -> Rig:
    """`rig`'s cameras in `reference`'s order, matched by camera id (so `obs.camera` indexes both alike)."""
    by_id = {c.id: c for c in rig.cameras}
    missing = [c.name for c in reference.cameras if c.id not in by_id]
    if missing:
        raise DataFileError(path, f"has no camera with the id of {', '.join(missing)}")
    return Rig(tuple(by_id[c.id] for c in reference.cameras), name=rig.name)
