"""The whole rig from board videos, end to end: detection → intrinsics per camera → poses → bundle adjustment →
quality report and score.

Owns `calibrate_videos` (+ `VideoCalibration`), `intrinsics_from_detections` (frame selection for image coverage
and pose diversity, the distortion model chosen by held-out error, per-camera RMS and parameter uncertainty;
`VideoIntrinsics`) and `refine_rig` (bundle adjustment over camera poses, board poses and every camera's fx, fy,
cx, cy, k1, k2, p1, p2, k3, robust `soft_l1`; `--refine-intrinsics`).
Pose initialisation and the fixed-intrinsics solve are `calibration.board.calibrate_board` (PnP per view,
per-edge medoid poses over the camera graph's spanning tree, bundle adjustment over camera and board poses).
Not here: reading the board file and detecting corners (`calibration.charuco`), the scorer
(`calibration.scoring`), writing files (the `calibrate videos` command).

Deterministic: no RANSAC, fixed visiting orders, so the same videos always give the same rig.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.sparse import coo_matrix

from calibration.board import MIN_VIEW_POINTS, BoardCalibration, BoardObservations, calibrate_board
from calibration.bundle import Progress, project_many, rodrigues
from calibration.charuco import (
    BoardTarget,
    CameraDetections,
    CameraSource,
    board_observations,
    detect_source,
    find_sources,
    frame_count,
    load_board_file,
    read_timestamps,
)
from calibration.report import QualityThresholds, quality_report
from calibration.scoring import load_any_rig, matched_to, score_rig
from mvcap.errors import CalibrationError
from mvcap.geometry import Camera, FloatArray, Rig

# Distortion models tried, simplest first, with their `cv2.calibrateCamera` flags.
DISTORTION_MODELS: tuple[tuple[str, int], ...] = (
    ("k1,k2", cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST),
    ("k1,k2,p1,p2", cv2.CALIB_FIX_K3),
    ("k1,k2,p1,p2,k3", 0),
)
MODEL_GAIN = 0.02  # a model with more coefficients must lower the held-out RMS by 2 % to be chosen
CV_FOLDS = 4
CV_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 30, 1e-6)  # held-out fits only
MAX_VIEWS = 40
MIN_GAIN = 0.2  # a view adding no image cell and < 1° of tilt repeats one already chosen
GRID = (8, 6)
MIN_INTRINSIC_VIEWS = 5
INTRINSIC_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
N_INTR = len(INTRINSIC_NAMES)
REFINE_MODEL = DISTORTION_MODELS[-1][0]  # the distortion coefficients `--refine-intrinsics` frees


@dataclass(frozen=True, eq=False)
class VideoIntrinsics:
    """One camera's intrinsics from its video: `K`, `dist` (5,), RMS (px) on the `frames` used, the standard
    deviation of each parameter (`std`, OpenCV's estimate), the chosen `model` and the held-out RMS of each."""

    name: str
    K: FloatArray
    dist: FloatArray
    image_size: tuple[int, int]
    rms_px: float
    frames: list[int]
    candidates: int
    model: str
    heldout_rms_px: dict[str, float]
    std: dict[str, float]

    def camera(self, camera_id: int) -> Camera:
        return Camera(self.name, camera_id, self.image_size, self.K, self.dist, np.eye(3), np.zeros(3))

    def summary(self) -> dict[str, Any]:
        tried = ", ".join(f"{m} {v:.3f} px" for m, v in self.heldout_rms_px.items())
        why = (
            f"{CV_FOLDS}-fold held-out RMS {tried}; a model with more coefficients is taken only if it lowers "
            f"that by {100 * MODEL_GAIN:.0f} %"
        )
        return {
            "model": self.model,
            "why": why,
            "heldout_rms_px": self.heldout_rms_px,
            "rms_px": self.rms_px,
            "frames_used": len(self.frames),
            "frames_with_board": self.candidates,
            "frames": self.frames,
            "K": self.K.tolist(),
            "dist": self.dist.tolist(),
            "std": self.std,
        }


def _views(det: CameraDetections, board_mm: FloatArray) -> list[tuple[int, FloatArray, FloatArray]]:
    """(frame, board points (N, 3), image points (N, 2)) per frame with ≥ MIN_VIEW_POINTS non-collinear corners."""
    out = []
    for f in np.unique(det.frame):
        m = det.frame == f
        obj = board_mm[det.ids[m]]
        if obj.shape[0] < MIN_VIEW_POINTS:
            continue
        sv = np.linalg.svd(obj[:, :2] - obj[:, :2].mean(axis=0), compute_uv=False)
        if sv[1] < 0.1 * sv[0]:  # corners along one line: no homography, no pose
            continue
        out.append((int(f), obj, det.uv_px[m]))
    return out


def _cells(uv: FloatArray, size: tuple[int, int]) -> set[int]:
    cx = np.clip((uv[:, 0] / size[0] * GRID[0]).astype(int), 0, GRID[0] - 1)
    cy = np.clip((uv[:, 1] / size[1] * GRID[1]).astype(int), 0, GRID[1] - 1)
    return {int(v) for v in cy * GRID[0] + cx}


def select_frames(
    views: list[tuple[int, FloatArray, FloatArray]], size: tuple[int, int], max_views: int = MAX_VIEWS
) -> list[int]:
    """Indices into `views` chosen greedily for image coverage and pose diversity: each step takes the view that
    adds the most new cells of an 8×6 image grid plus (its smallest angle, in degrees, between its board normal
    and those already chosen) / 5; it stops at `max_views` or when every view left repeats one already chosen
    (no new cell, < 1°). Board normals come from PnP with a nominal camera (f = the image's larger side), enough
    to tell tilts apart."""
    f_nom = float(max(size))
    K = np.array([[f_nom, 0, size[0] / 2], [0, f_nom, size[1] / 2], [0, 0, 1]])
    normals = np.zeros((len(views), 3))
    for i, (_, obj, img) in enumerate(views):
        _, rvec, _ = cv2.solvePnP(obj, img, K, None, flags=cv2.SOLVEPNP_IPPE)
        normals[i] = cv2.Rodrigues(rvec)[0][:, 2]
    cells = [_cells(img, size) for _, _, img in views]
    first = max(range(len(views)), key=lambda i: (views[i][1].shape[0], -i))
    chosen, covered = [first], set(cells[first])
    angle_deg = np.full(len(views), np.inf)  # smallest angle of each view's normal to a chosen view's

    while len(chosen) < min(max_views, len(views)):
        cos = np.clip(np.abs(normals @ normals[chosen[-1]]), 0.0, 1.0)
        angle_deg = np.minimum(angle_deg, np.degrees(np.arccos(cos)))
        gain = np.array([len(c - covered) for c in cells]) + angle_deg / 5.0
        gain[chosen] = -1.0
        best = int(np.argmax(gain))  # the first of equals: deterministic
        if gain[best] < MIN_GAIN:
            break
        chosen.append(best)
        covered |= cells[best]
    return sorted(chosen)


def _calibrate(
    views: Sequence[tuple[int, FloatArray, FloatArray]],
    size: tuple[int, int],
    flags: int,
    extended: bool = False,
) -> tuple[float, FloatArray, FloatArray, FloatArray]:
    """(RMS px, K, dist (5,), σ of the intrinsics or empty): `calibrateCameraExtended` when `extended` (its
    covariance over every view's pose costs most of the time), else `calibrateCamera`."""
    obj = [o.astype(np.float32) for _, o, _ in views]
    img = [i.astype(np.float32).reshape(-1, 1, 2) for _, _, i in views]
    std: Any = np.zeros(0)
    if extended:
        rms, K, dist, _, _, std, _, _ = cv2.calibrateCameraExtended(
            obj, img, size, np.eye(3), np.zeros(5), flags=flags
        )
    else:
        rms, K, dist, _, _ = cv2.calibrateCamera(
            obj, img, size, np.eye(3), np.zeros(5), flags=flags, criteria=CV_CRITERIA
        )
    return float(rms), np.asarray(K, np.float64), np.asarray(dist, np.float64).ravel()[:5], np.ravel(std)


def _heldout_rms(views: list[tuple[int, FloatArray, FloatArray]], size: tuple[int, int], flags: int) -> float:
    """k-fold cross-validation: calibrate on the other folds, PnP each held-out view, RMS of its residuals."""
    sq, n = 0.0, 0
    for k in range(CV_FOLDS):
        train = [v for i, v in enumerate(views) if i % CV_FOLDS != k]
        test = [v for i, v in enumerate(views) if i % CV_FOLDS == k]
        _, K, dist, _ = _calibrate(train, size, flags)
        for _, obj, img in test:
            _, rvec, tvec = cv2.solvePnP(obj, img, K, dist)
            proj, _ = cv2.projectPoints(obj, rvec, tvec, K, dist)
            sq += float(np.sum((proj.reshape(-1, 2) - img) ** 2))
            n += img.shape[0]
    return float(np.sqrt(sq / max(1, n)))


def intrinsics_from_detections(
    det: CameraDetections, target: BoardTarget, max_views: int = MAX_VIEWS
) -> VideoIntrinsics:
    """Calibrate one camera from its board detections (see the module docstring)."""
    views = _views(det, target.points_mm)
    name = det.source.name
    if len(views) < MIN_INTRINSIC_VIEWS:
        raise CalibrationError(
            f"camera {name}: the board was usable (≥ {MIN_VIEW_POINTS} corners, not in a line) in {len(views)} "
            f"frames, at least {MIN_INTRINSIC_VIEWS} are needed; film the board closer to camera {name}, "
            "tilted in several directions and in the corners of its view"
        )
    chosen = [views[i] for i in select_frames(views, det.image_size, max_views)]
    heldout = {m: _heldout_rms(chosen, det.image_size, flags) for m, flags in DISTORTION_MODELS}
    model = DISTORTION_MODELS[0][0]
    for m, _ in DISTORTION_MODELS[1:]:
        if heldout[m] < (1.0 - MODEL_GAIN) * heldout[model]:
            model = m
    flags = dict(DISTORTION_MODELS)[model]
    rms, K, dist, std = _calibrate(chosen, det.image_size, flags, extended=True)
    free = set(model.split(",")) | {"fx", "fy", "cx", "cy"}
    return VideoIntrinsics(
        name,
        K,
        dist,
        det.image_size,
        rms,
        [v[0] for v in chosen],
        len(views),
        model,
        heldout,
        {n: float(s) for n, s in zip(INTRINSIC_NAMES, std, strict=False) if n in free},
    )


class _RigProblem:
    """Camera poses (all but the root), the `free` intrinsics (C, 9) of each camera (fx, fy, cx, cy, k1, k2, p1,
    p2, k3), one pose per board frame."""

    def __init__(self, rig: Rig, uv: FloatArray, board_mm: FloatArray, root: int, free: NDArray[np.bool_]):
        self.rig, self.root, self.board, self.free = rig, root, board_mm, free
        f, c, p = np.nonzero(np.all(np.isfinite(uv), axis=3))
        self.f, self.c, self.p, self.uv = f, c, p, uv[f, c, p]
        self.n_cams, self.n_frames = len(rig), uv.shape[0]
        self.slot = np.full(self.n_cams, -1)
        movable = [i for i in range(self.n_cams) if i != root]
        self.slot[movable] = np.arange(len(movable))
        self.n_pose = 6 * len(movable)
        self.n_intr = int(free.sum())
        self.intr_col = np.full(free.shape, -1)  # column of each free intrinsic, camera-major
        self.intr_col[free] = self.n_pose + np.arange(self.n_intr)
        self.base = np.zeros((self.n_cams, N_INTR))
        for i, k in enumerate(rig.cameras):
            self.base[i, :4] = k.K[0, 0], k.K[1, 1], k.K[0, 2], k.K[1, 2]
            self.base[i, 4 : 4 + min(5, k.dist.size)] = k.dist[:5]

    def x0(self, board_T: FloatArray) -> FloatArray:
        poses = [np.r_[k.rvec, k.t_mm] for i, k in enumerate(self.rig.cameras) if i != self.root]
        boards = [np.r_[cv2.Rodrigues(T[:3, :3])[0].ravel(), T[:3, 3]] for T in board_T]
        return np.concatenate([np.ravel(poses), self.base[self.free], np.ravel(boards)])

    def unpack(self, x: FloatArray) -> tuple[FloatArray, ...]:
        rv, tv = np.zeros((self.n_cams, 3)), np.zeros((self.n_cams, 3))
        rv[self.root], tv[self.root] = self.rig.cameras[self.root].rvec, self.rig.cameras[self.root].t_mm
        m = self.slot >= 0
        pose = x[: self.n_pose].reshape(-1, 6)
        rv[m], tv[m] = pose[:, :3], pose[:, 3:]
        intr = self.base.copy()
        intr[self.free] = x[self.n_pose : self.n_pose + self.n_intr]
        dist = np.zeros((self.n_cams, 8))
        dist[:, :5] = intr[:, 4:]
        boards = x[self.n_pose + self.n_intr :].reshape(-1, 6)
        return rodrigues(rv), tv, intr[:, :4], dist, rodrigues(boards[:, :3]), boards[:, 3:]

    def residuals(self, x: FloatArray) -> FloatArray:
        R, t, intr, dist, Rb, tb = self.unpack(x)
        X = np.einsum("nij,nj->ni", Rb[self.f], self.board[self.p]) + tb[self.f]
        c = self.c
        return (project_many(R[c], t[c], intr[c], dist[c], X) - self.uv).ravel()

    def sparsity(self) -> coo_matrix:
        rows = np.arange(2 * self.c.size).reshape(-1, 2)
        has = self.slot[self.c] >= 0
        r_l = [rows[has].ravel() for _ in range(6)]
        c_l = [np.repeat(6 * self.slot[self.c][has] + j, 2) for j in range(6)]
        for j in range(N_INTR):
            col = self.intr_col[self.c, j]
            r_l.append(rows[col >= 0].ravel())
            c_l.append(np.repeat(col[col >= 0], 2))
        r_l += [rows.ravel() for _ in range(6)]
        c_l += [np.repeat(self.n_pose + self.n_intr + 6 * self.f + j, 2) for j in range(6)]
        r, col = np.concatenate(r_l), np.concatenate(c_l)
        shape = (2 * self.c.size, self.n_pose + self.n_intr + 6 * self.n_frames)
        return coo_matrix((np.ones(r.size), (r, col)), shape=shape)

    def rig_from(self, x: FloatArray) -> tuple[Rig, FloatArray]:
        """The solved rig and the world-from-board poses (F, 4, 4)."""
        R, t, intr, dist, Rb, tb = self.unpack(x)
        cams = []
        for i, k in enumerate(self.rig.cameras):
            K = k.K.copy()
            K[0, 0], K[1, 1], K[0, 2], K[1, 2] = intr[i]
            d = dist[i, :5].copy() if self.free[i].any() else k.dist
            cams.append(Camera(k.name, k.id, k.image_size, K, d, R[i], t[i]))
        poses = np.zeros((self.n_frames, 4, 4))
        poses[:, :3, :3], poses[:, :3, 3], poses[:, 3, 3] = Rb, tb, 1.0
        return self.rig.with_cameras(cams), poses


def free_intrinsics(models: Sequence[str]) -> NDArray[np.bool_]:
    """(C, 9) mask of the intrinsics a camera's distortion model leaves free: fx, fy, cx, cy and its
    coefficients (`VideoIntrinsics.model`, e.g. "k1,k2")."""
    return np.array([[n in {"fx", "fy", "cx", "cy", *m.split(",")} for n in INTRINSIC_NAMES] for m in models])


@dataclass(frozen=True)
class RefineOptions:
    loss: str = "soft_l1"
    f_scale_px: float = 3.0  # the board moves between the cameras' exposures: real residuals reach 2-3 px
    max_nfev: int = 40


def refine_rig(
    start: BoardCalibration,
    obs: BoardObservations,
    root: int,
    free: NDArray[np.bool_],
    options: RefineOptions | None = None,
    progress: Progress | None = None,
) -> tuple[Rig, FloatArray, int]:
    """Bundle adjustment of `start` over camera poses, board poses and each camera's `free` intrinsics (C, 9)
    (`free_intrinsics`) by `scipy.optimize.least_squares` (TRF, `jac_sparsity`, robust loss). Returns the rig,
    the board poses (F, 4, 4) and the number of evaluations."""
    opts = options or RefineOptions()
    uv, _ = obs.as_array(len(start.rig))
    solved = np.isfinite(start.board_poses[:, 0, 0])
    uv = np.where(solved[:, None, None, None], uv, np.nan)
    board_T = np.where(solved[:, None, None], start.board_poses, np.eye(4)[None])
    problem = _RigProblem(start.rig, uv, obs.board_points, root, free)
    n_res = 2 * problem.c.size
    iteration = [0]

    def callback(intermediate_result: Any) -> None:
        iteration[0] += 1
        if progress is not None:
            rms = float(np.sqrt(2 * float(intermediate_result.cost) / max(1, n_res)))
            progress(
                min(0.99, iteration[0] / opts.max_nfev), f"iteration {iteration[0]}, robust RMS {rms:.3f} px"
            )

    res = least_squares(
        problem.residuals,
        problem.x0(board_T),
        jac_sparsity=problem.sparsity(),
        loss=opts.loss,
        f_scale=opts.f_scale_px,
        x_scale="jac",
        method="trf",
        tr_solver="lsmr",
        tr_options={"atol": 1e-8, "btol": 1e-8},
        ftol=1e-10,
        xtol=1e-10,
        gtol=1e-10,
        max_nfev=opts.max_nfev,
        callback=callback,
    )
    rig, poses = problem.rig_from(np.asarray(res.x, dtype=np.float64))
    poses[~solved] = np.nan
    return rig, poses, int(res.nfev)


@dataclass(frozen=True, eq=False)
class VideoCalibration:
    """The solved rig (figures in `rig.meta["calibration"]`), its report, the observations it was solved from
    (frame = sync index, camera = rig index) and the per-camera detections and intrinsics."""

    rig: Rig
    report: dict[str, Any]
    observations: BoardObservations
    detections: list[CameraDetections]
    intrinsics: list[VideoIntrinsics]


def _residuals(rig: Rig, uv: FloatArray, board_poses: FloatArray, board_mm: FloatArray) -> FloatArray:
    pts = np.einsum("fij,pj->fpi", board_poses[:, :3, :3], board_mm) + board_poses[:, None, :3, 3]
    out = np.full_like(uv, np.nan)
    for ci, cam in enumerate(rig.cameras):
        proj = cam.project(np.nan_to_num(pts.reshape(-1, 3))).reshape(uv.shape[0], -1, 2)
        out[:, ci] = np.where(np.isfinite(uv[:, ci]) & np.isfinite(pts[..., :2]), uv[:, ci] - proj, np.nan)
    return out


def calibrate_videos(
    sources: Sequence[CameraSource],
    target: BoardTarget,
    sync: dict[tuple[int, int], int] | None = None,
    refine_intrinsics: bool = False,
    thresholds: QualityThresholds | None = None,
    progress: Progress | None = None,
    max_views: int = MAX_VIEWS,
) -> VideoCalibration:
    """Detect the board in every camera's footage, calibrate each camera's intrinsics, then the rig (world = the
    camera with the most board views; mm, scaled by the board's square). Frames of different cameras are
    matched by `sync` ({(camera id, frame index): sync index}), else by frame index."""
    say = progress or (lambda _f, _m: None)
    n = len(sources)
    detections: list[CameraDetections] = []
    for ci, src in enumerate(sources):
        total = frame_count(src)

        def per_frame(
            read: int, found: int, ci: int = ci, src: CameraSource = src, total: int = total
        ) -> None:
            of = f"{read} of {total}" if total else f"{read}"
            say(
                0.6 * (ci + min(1.0, read / max(total, read + 1))) / n,
                f"{src.name}: {of} frames read, board in {found}",
            )

        det = detect_source(src, target, per_frame)
        detections.append(det)
        say(
            0.6 * (ci + 1) / n,
            f"{src.name}: board in {det.board_frames} of {det.frames_total} frames, {det.ids.size} corners",
        )
    intrinsics = []
    for ci, det in enumerate(detections):
        intr = intrinsics_from_detections(det, target, max_views)
        intrinsics.append(intr)
        say(
            0.6 + 0.1 * (ci + 1) / n,
            f"{intr.name}: intrinsics from {len(intr.frames)} of {intr.candidates} frames, model {intr.model}, "
            f"RMS {intr.rms_px:.3f} px",
        )
    rig = Rig(tuple(v.camera(s.camera_id) for v, s in zip(intrinsics, sources, strict=True)), name="videos")
    obs = board_observations(detections, target, sync)
    say(0.72, "rig: PnP per view, poses over the camera graph, bundle adjustment over camera and board poses")
    cal = calibrate_board(rig, obs, thresholds)
    root = rig.index(cal.report["solver"]["root_camera"])
    solved_rig, board_poses, nfev = cal.rig, cal.board_poses, int(cal.report["solver"]["nfev"])
    if refine_intrinsics:

        def ba_progress(fraction: float, message: str) -> None:
            say(0.8 + 0.15 * fraction, f"bundle adjustment with intrinsics: {message}")

        # Every camera's full 5-coefficient model: one camera's few board views choose a smaller model (held-out
        # RMS), but the joint solve over all cameras' views constrains k3 and p1, p2 as well.
        free = free_intrinsics([REFINE_MODEL] * n)
        solved_rig, board_poses, nfev = refine_rig(cal, obs, root, free, progress=ba_progress)
    uv, _ = obs.as_array(n)
    residuals = _residuals(solved_rig, uv, board_poses, obs.board_points)
    report = quality_report(solved_rig, uv, residuals, None, thresholds)
    report["solver"] = {
        **cal.report["solver"],
        "nfev": nfev,
        "refine_intrinsics": refine_intrinsics,
        "board": target.describe(),
        "synchronised_by": "timestamps" if sync is not None else "frame index",
    }
    report["detection"] = {d.source.name: d.summary() for d in detections}
    report["intrinsics"] = {v.name: v.summary() for v in intrinsics}
    report["score"] = score_rig(solved_rig, obs)
    meta = {k: v for k, v in solved_rig.meta.items() if k != "calibration"}
    meta["calibration"] = {
        "method": "board videos",
        "status": report["status"],
        "reprojection_rms_px": report["reprojection_rms_px"],
        "score": {k: report["score"][k] for k in ("reprojection_rms_px", "board_geometry_rms_mm")},
        "cameras": {k: {"rms_px": c["rms_px"], "points": c["points"]} for k, c in report["cameras"].items()},
        "intrinsics": {v.name: {"model": v.model, "rms_px": v.rms_px} for v in intrinsics},
    }
    say(1.0, f"done: {report['status']}, RMS {report['reprojection_rms_px']:.3f} px")
    return VideoCalibration(replace(solved_rig, meta=meta), report, obs, detections, intrinsics)


def calibrate_video_folder(
    board_file: str | Path,
    videos: str | Path,
    timestamps: str | Path | None = None,
    refine_intrinsics: bool = False,
    thresholds: QualityThresholds | None = None,
    progress: Progress | None = None,
    max_views: int = MAX_VIEWS,
) -> VideoCalibration:
    """`calibrate_videos` from files: the board file (`charuco.toml` or `board.json`), a folder of camera videos
    (or of image folders) and, if given or present in the folder as `timestamps.csv`, caliscope's timestamps."""
    target = load_board_file(board_file)
    sources = find_sources(videos)
    stamps = Path(timestamps) if timestamps is not None else Path(videos) / "timestamps.csv"
    sync = read_timestamps(stamps) if timestamps is not None or stamps.is_file() else None
    if progress is not None:
        progress(
            0.0,
            f"{len(sources)} cameras ({', '.join(s.name for s in sources)}), board {target.describe()}, "
            + (f"synchronised by {stamps}" if sync is not None else "frames matched by index"),
        )
    return calibrate_videos(sources, target, sync, refine_intrinsics, thresholds, progress, max_views)


def format_summary(cal: VideoCalibration) -> str:
    """Per camera: detections, intrinsics (model, RMS, σ of fx); then the score."""
    lines = []
    for det, intr in zip(cal.detections, cal.intrinsics, strict=True):
        s = det.summary()
        lines.append(
            f"  {intr.name}: board in {s['frames_with_board']} of {s['frames']} frames, {s['corners']} corners, "
            f"image coverage {100 * s['image_coverage']:.0f} %; intrinsics {intr.model} from {len(intr.frames)} "
            f"frames, RMS {intr.rms_px:.3f} px, fx {intr.K[0, 0]:.1f} ± {intr.std.get('fx', float('nan')):.1f}"
        )
    sc = cal.report["score"]
    lines.append(
        f"score: reprojection RMS {sc['reprojection_rms_px']:.3f} px over {sc['observations']} observations, "
        f"board geometry RMS {sc['board_geometry_rms_mm']:.3f} mm over {sc['corner_pairs']} corner pairs"
    )
    if "compare" in cal.report:
        other, ratio = cal.report["compare"]["score"], cal.report["compare"]["ours_over_theirs"]
        lines.append(
            f"  {cal.report['compare']['rig_file']} on the same detections: reprojection RMS "
            f"{other['reprojection_rms_px']:.3f} px, board geometry RMS {other['board_geometry_rms_mm']:.3f} mm "
            f"(ours {100 * (ratio['reprojection_rms_px'] - 1):+.1f} %, {100 * (ratio['board_geometry_rms_mm'] - 1):+.1f} %)"
        )
    return "\n".join(lines)


def compare_with(cal: VideoCalibration, rig_file: str | Path) -> dict[str, Any]:
    """Score another rig (caliscope's `camera_array.toml` or an mvcap rig file; cameras matched by id) on the
    same observations as `cal`, with the ratio of each of our figures to its."""
    other = score_rig(matched_to(load_any_rig(rig_file), cal.rig, rig_file), cal.observations)
    ours = cal.report["score"]
    ratio = {
        k: ours[k] / other[k] if ours[k] is not None and other[k] else None
        for k in ("reprojection_rms_px", "board_geometry_rms_mm")
    }
    return {"rig_file": str(rig_file), "score": other, "ours_over_theirs": ratio}
