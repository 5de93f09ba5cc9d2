"""The whole rig from a board (ChArUco or chessboard corners) seen by several cameras: PnP per view, poses
chained over the camera graph, bundle adjustment over camera and board poses.

Owns `BoardObservations` (+ `read_board_csv`: columns `frame,camera,point_id,x_px,y_px,board_x,board_y,
board_z`), `calibrate_board` and `BoardCalibration`. Intrinsics come from the given rig and stay fixed; its poses
are ignored. Deterministic (no RANSAC; per-edge relative poses are the medoid of the per-frame estimates; fixed
visiting order). Cameras that share no board frame with the rest are refused by name.
Not here: corner detection in images (`calibration.boards`), the report's content (`calibration.report`).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.sparse import coo_matrix

from calibration.bundle import Progress, project_many, rodrigues
from calibration.init import _spanning_tree, tree_edges_from
from calibration.report import QualityThresholds, quality_report
from mvcap.errors import CalibrationError, DataFileError
from mvcap.geometry import FloatArray, Rig

CSV_COLUMNS = ("frame", "camera", "point_id", "x_px", "y_px", "board_x", "board_y", "board_z")
MIN_VIEW_POINTS = 6


@dataclass(frozen=True, eq=False)
class BoardObservations:
    """Rows of one board corner seen by one camera in one frame: `frame` (N,), `camera` (N,) rig index,
    `point` (N,) index into `board_points` (P, 3) board units, `uv_px` (N, 2) distorted px."""

    frame: NDArray[np.int64]
    camera: NDArray[np.int64]
    point: NDArray[np.int64]
    uv_px: FloatArray
    board_points: FloatArray

    def as_array(self, n_cams: int) -> tuple[FloatArray, NDArray[np.int64]]:
        """(`uv_px` (F, C, P, 2) NaN = unseen, frame numbers (F,))."""
        frames, fi = np.unique(self.frame, return_inverse=True)
        out = np.full((frames.size, n_cams, self.board_points.shape[0], 2), np.nan)
        out[fi, self.camera, self.point] = self.uv_px
        return out, frames


def read_board_csv(path: str | Path, rig: Rig) -> BoardObservations:
    """Read observations; `camera` is a camera name or id of `rig`."""
    p = Path(path)
    try:
        with p.open(newline="") as fh:
            rows = list(csv.DictReader(fh))
    except OSError as err:
        raise DataFileError(p, f"cannot be read ({err})") from err
    if not rows or any(c not in rows[0] for c in CSV_COLUMNS):
        raise DataFileError(p, f"needs a header with columns {','.join(CSV_COLUMNS)}")
    names = {c.name: i for i, c in enumerate(rig.cameras)} | {str(c.id): i for i, c in enumerate(rig.cameras)}
    point_ids: dict[str, int] = {}
    board: list[list[float]] = []
    cols: dict[str, list[Any]] = {k: [] for k in ("frame", "camera", "point", "uv")}
    for n, r in enumerate(rows, start=2):
        cam = names.get(r["camera"].strip())
        if cam is None:
            raise DataFileError(
                p,
                f"line {n}: camera {r['camera']!r} is not in the rig ({', '.join(c.name for c in rig.cameras)})",
            )
        try:
            pid = r["point_id"].strip()
            if pid not in point_ids:
                point_ids[pid] = len(board)
                board.append([float(r["board_x"]), float(r["board_y"]), float(r["board_z"])])
            cols["frame"].append(int(r["frame"]))
            cols["uv"].append([float(r["x_px"]), float(r["y_px"])])
        except ValueError as err:
            raise DataFileError(p, f"line {n}: {err}") from err
        cols["camera"].append(cam)
        cols["point"].append(point_ids[pid])
    return BoardObservations(
        np.asarray(cols["frame"], dtype=np.int64),
        np.asarray(cols["camera"], dtype=np.int64),
        np.asarray(cols["point"], dtype=np.int64),
        np.asarray(cols["uv"], dtype=np.float64),
        np.asarray(board, dtype=np.float64),
    )


def _to_T(rvec: FloatArray, tvec: FloatArray) -> FloatArray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64))[0]
    T[:3, 3] = np.ravel(tvec)
    return T


def _pnp_views(rig: Rig, uv: FloatArray, board_points: FloatArray) -> dict[tuple[int, int], FloatArray]:
    """camera-from-board 4×4 per (frame slot, camera) with ≥ MIN_VIEW_POINTS corners."""
    views = {}
    for f in range(uv.shape[0]):
        for c, cam in enumerate(rig.cameras):
            ok = np.all(np.isfinite(uv[f, c]), axis=1)
            if ok.sum() < MIN_VIEW_POINTS:
                continue
            found, rvec, tvec = cv2.solvePnP(board_points[ok], uv[f, c][ok], cam.K, cam.dist)
            if found:
                views[(f, c)] = _to_T(
                    np.asarray(rvec, np.float64).ravel(), np.asarray(tvec, np.float64).ravel()
                )
    return views


def _medoid(transforms: list[FloatArray]) -> FloatArray:
    def dist(a: FloatArray, b: FloatArray) -> float:
        return float(np.linalg.norm(a[:3, :3] - b[:3, :3]) * 1000.0 + np.linalg.norm(a[:3, 3] - b[:3, 3]))

    costs = [sum(dist(a, b) for b in transforms) for a in transforms]
    return transforms[int(np.argmin(costs))]


def _chain(rig: Rig, views: dict[tuple[int, int], FloatArray], n_frames: int) -> tuple[list[FloatArray], int]:
    """World-from-camera poses in the root camera's frame (root: most views). Refuses unlinked cameras."""
    n = len(rig)
    seen = np.zeros((n_frames, n), dtype=np.int64)
    for f, c in views:
        seen[f, c] = 1
    shared = seen.T @ seen
    np.fill_diagonal(shared, 0)
    tree = _spanning_tree(shared, 1)
    root = int(np.argmax(seen.sum(axis=0)))
    placed = {root: np.eye(4)}  # camera-from-world
    for a, b in tree_edges_from(tree, root):
        rel = [
            views[(f, b)] @ np.linalg.inv(views[(f, a)])
            for f in range(n_frames)
            if (f, a) in views and (f, b) in views
        ]
        placed[b] = _medoid(rel) @ placed[a]
    missing = [rig.cameras[i].name for i in range(n) if i not in placed]
    if missing:
        raise CalibrationError(
            f"camera(s) {', '.join(missing)} share no board frame with the other cameras; show the board to "
            f"{', '.join(missing)} and a neighbouring camera at the same time"
        )
    return [placed[i] for i in range(n)], root


@dataclass(frozen=True, eq=False)
class BoardCalibration:
    rig: Rig
    report: dict[str, Any]
    board_poses: FloatArray  # (F, 4, 4) world-from-board, NaN for frames not solved


class _BoardProblem:
    def __init__(self, rig: Rig, uv: FloatArray, board_points: FloatArray, root: int):
        self.rig, self.root, self.board = rig, root, board_points
        f, c, p = np.nonzero(np.all(np.isfinite(uv), axis=3))
        self.f, self.c, self.p, self.uv = f, c, p, uv[f, c, p]
        self.n_cams, self.n_frames = len(rig), uv.shape[0]
        self.slot = np.full(self.n_cams, -1)
        movable = [i for i in range(self.n_cams) if i != root]
        self.slot[movable] = np.arange(len(movable))
        self.n_pose = 6 * len(movable)
        self.intr = np.array([[k.K[0, 0], k.K[1, 1], k.K[0, 2], k.K[1, 2]] for k in rig.cameras])
        self.dist = np.zeros((self.n_cams, 8))
        for i, k in enumerate(rig.cameras):
            self.dist[i, : min(8, k.dist.size)] = k.dist[:8]

    def unpack(self, x: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        rv, tv = np.zeros((self.n_cams, 3)), np.zeros((self.n_cams, 3))
        rv[self.root], tv[self.root] = self.rig.cameras[self.root].rvec, self.rig.cameras[self.root].t_mm
        pose = x[: self.n_pose].reshape(-1, 6)
        m = self.slot >= 0
        rv[m], tv[m] = pose[:, :3], pose[:, 3:]
        boards = x[self.n_pose :].reshape(-1, 6)
        return rodrigues(rv), tv, rodrigues(boards[:, :3]), boards[:, 3:]

    def residuals(self, x: FloatArray) -> FloatArray:
        R, t, Rb, tb = self.unpack(x)
        X = np.einsum("nij,nj->ni", Rb[self.f], self.board[self.p]) + tb[self.f]
        c = self.c
        return (project_many(R[c], t[c], self.intr[c], self.dist[c], X) - self.uv).ravel()

    def sparsity(self) -> coo_matrix:
        rows = np.arange(2 * self.c.size).reshape(-1, 2)
        has = self.slot[self.c] >= 0
        r_l = [rows[has].ravel() for _ in range(6)] + [rows.ravel() for _ in range(6)]
        c_l = [np.repeat(6 * self.slot[self.c][has] + j, 2) for j in range(6)]
        c_l += [np.repeat(self.n_pose + 6 * self.f + j, 2) for j in range(6)]
        r, col = np.concatenate(r_l), np.concatenate(c_l)
        return coo_matrix(
            (np.ones(r.size), (r, col)), shape=(2 * self.c.size, self.n_pose + 6 * self.n_frames)
        )


def calibrate_board(
    rig: Rig,
    obs: BoardObservations,
    thresholds: QualityThresholds | None = None,
    progress: Progress | None = None,
) -> BoardCalibration:
    """Solve the poses of `rig`'s cameras (intrinsics fixed) from board observations; world = the root camera."""
    report_progress = progress or (lambda _f, _m: None)
    uv, _ = obs.as_array(len(rig))
    report_progress(0.05, f"{uv.shape[0]} board frames: PnP per view")
    views = _pnp_views(rig, uv, obs.board_points)
    cams_from_world, root = _chain(rig, views, uv.shape[0])
    board_T = np.full((uv.shape[0], 4, 4), np.nan)
    for (f, c), T in sorted(views.items()):
        if np.isnan(board_T[f, 0, 0]):
            board_T[f] = np.linalg.inv(cams_from_world[c]) @ T
    keep = ~np.isnan(board_T[:, 0, 0])
    uv = np.where(keep[:, None, None, None], uv, np.nan)
    start = rig.with_cameras(
        [k.with_pose(T[:3, :3], T[:3, 3]) for k, T in zip(rig.cameras, cams_from_world, strict=True)]
    )
    problem = _BoardProblem(start, uv, obs.board_points, root)
    x0 = [np.r_[k.rvec, k.t_mm] for i, k in enumerate(start.cameras) if i != root]
    boards = [
        np.r_[cv2.Rodrigues(T[:3, :3])[0].ravel(), T[:3, 3]] if np.isfinite(T[0, 0]) else np.zeros(6)
        for T in board_T
    ]
    report_progress(0.2, "bundle adjustment over camera and board poses")
    res = least_squares(
        problem.residuals,
        np.concatenate([np.ravel(x0), np.ravel(boards)]),
        jac_sparsity=problem.sparsity(),
        loss="soft_l1",
        f_scale=1.0,
        x_scale="jac",
        method="trf",
        tr_solver="lsmr",
        tr_options={"atol": 1e-8, "btol": 1e-8},
        ftol=1e-10,
        xtol=1e-10,
        gtol=1e-10,
        max_nfev=100,
    )
    R, t, Rb, tb = problem.unpack(res.x)
    solved = start.with_cameras([k.with_pose(R[i], t[i]) for i, k in enumerate(start.cameras)])
    pts = np.einsum("fij,pj->fpi", Rb, obs.board_points) + tb[:, None, :]
    residuals = np.full_like(uv, np.nan)
    for ci, cam in enumerate(solved.cameras):
        proj = cam.project(pts.reshape(-1, 3)).reshape(uv.shape[0], -1, 2)
        residuals[:, ci] = np.where(np.isfinite(uv[:, ci]), uv[:, ci] - proj, np.nan)
    report = quality_report(solved, uv, residuals, None, thresholds)
    report["solver"] = {
        "frames": int(keep.sum()),
        "views": len(views),
        "root_camera": rig.cameras[root].name,
        "nfev": int(res.nfev),
    }
    meta = dict(solved.meta)
    meta["calibration"] = {
        "method": "board",
        "status": report["status"],
        "reprojection_rms_px": report["reprojection_rms_px"],
        "cameras": {n: {"rms_px": c["rms_px"], "points": c["points"]} for n, c in report["cameras"].items()},
    }
    poses = np.full((uv.shape[0], 4, 4), np.nan)
    poses[:, :3, :3], poses[:, :3, 3], poses[:, 3] = Rb, tb, [0, 0, 0, 1]
    poses[~keep] = np.nan  # frames no camera could solve by PnP
    report_progress(1.0, f"done: {report['status']}, RMS {report['reprojection_rms_px']:.3f} px")
    return BoardCalibration(replace(solved, meta=meta), report, poses)
