"""Bundle adjustment of a rig from wand observations: all camera poses and every wand frame together.

Owns `bundle_adjust_wand` and `WandSolution`. Each wand frame is parametrised by its centre (3) and a 2-dof
tangent update of its direction, so every solved wand has exactly the spec's marker spacing (the wand length
is a hard constraint, which also fixes the scale). One camera is held fixed (the gauge); the other poses are a
Rodrigues vector and a translation each; intrinsics (fx, fy, cx, cy, k1, k2) are optionally refined. Solved by
`scipy.optimize.least_squares` (TRF, robust `soft_l1` loss, finite differences over a `jac_sparsity` pattern so
the cost grows linearly with cameras and frames), then observations off by more than `outlier_px` are dropped
and the solve repeated. Not here: initial poses (`calibration.init`), figures of merit (`calibration.report`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from calibration.wand import WandSpec
from mvcap.errors import CalibrationError
from mvcap.geometry import Camera, FloatArray, Rig, RigTriangulator, distort_opencv, triangulate_dlt

# scipy.optimize and scipy.sparse are imported where a bundle adjustment runs: importing them costs ~0.5 s of
# CPU, which the live appliance's start does not need.
if TYPE_CHECKING:
    from scipy.sparse import coo_matrix

Progress = Callable[[float, str], None]
"""progress(fraction in [0, 1] of this solve, message)."""

N_INTR = 6  # fx, fy, cx, cy, k1, k2


@dataclass(frozen=True)
class BundleOptions:
    refine_intrinsics: bool = False
    loss: str = "soft_l1"
    f_scale_px: float = 1.0
    coarse_f_scale_px: float = 20.0
    outlier_px: float = 3.0
    max_nfev: int = 100
    tol: float = 1e-10
    lsmr_tol: float = 1e-8


@dataclass(frozen=True, eq=False)
class WandSolution:
    """`points_mm` (F, K, 3) solved wand markers (NaN: frame not solved); `residuals_px` (F, C, K, 2) observed
    minus projected, NaN where unobserved; `inlier` (F, C, K) the observation was used in the final solve."""

    rig: Rig
    points_mm: FloatArray
    residuals_px: FloatArray
    inlier: NDArray[np.bool_]
    fixed_camera: int
    cost: float
    nfev: int


def rodrigues(rvecs: FloatArray) -> FloatArray:
    """Rotation vectors (N, 3) → matrices (N, 3, 3), vectorised."""
    theta = np.linalg.norm(rvecs, axis=1)
    small = theta < 1e-12
    k = rvecs / np.where(small, 1.0, theta)[:, None]
    Kx = np.zeros((rvecs.shape[0], 3, 3))
    Kx[:, 0, 1], Kx[:, 0, 2], Kx[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    Kx[:, 1, 0], Kx[:, 2, 0], Kx[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    s, c = np.sin(theta)[:, None, None], (1 - np.cos(theta))[:, None, None]
    return np.asarray(np.eye(3)[None] + s * Kx + c * (Kx @ Kx), dtype=np.float64)


def project_many(
    R: FloatArray, t: FloatArray, intr: FloatArray, dist: FloatArray, X: FloatArray
) -> FloatArray:
    """Per-row projection: R (N, 3, 3), t (N, 3), intr (N, 4) fx fy cx cy, dist (N, 8) OpenCV, X (N, 3)."""
    pc = np.einsum("nij,nj->ni", R, X) + t
    xd, yd = distort_opencv(pc[:, 0] / pc[:, 2], pc[:, 1] / pc[:, 2], dist.T)  # `mvcap.geometry`'s model
    return np.stack([intr[:, 0] * xd + intr[:, 2], intr[:, 1] * yd + intr[:, 3]], axis=1)


def _dist8(cam: Camera) -> FloatArray:
    if cam.dist.size > 8:
        raise CalibrationError(
            f"camera {cam.name}: the bundle adjustment handles up to 8 distortion coefficients, "
            f"it has {cam.dist.size}; recalibrate its intrinsics with the standard 5-coefficient model"
        )
    out = np.zeros(8)
    out[: cam.dist.size] = cam.dist
    return out


def triangulate_frames(rig: Rig, uv_px: FloatArray) -> FloatArray:
    """DLT of every observed marker: `uv_px` (F, C, K, 2) → (F, K, 3) mm, NaN where < 2 cameras saw it.

    `mvcap.geometry.RigTriangulator`: every camera's pixels undistorted in one batched pass, then the DLT."""
    f, c, k, _ = uv_px.shape
    pts = RigTriangulator(rig.cameras).triangulate(uv_px.transpose(1, 0, 2, 3).reshape(c, f * k, 2))
    return pts.reshape(f, k, 3)


def triangulate_rig(rig: Rig, uv_ideal_px: FloatArray) -> FloatArray:
    """`mvcap.geometry.triangulate_dlt` over every rig camera: `uv_ideal_px` (N, C, 2) undistorted px → (N, 3) mm."""
    return triangulate_dlt(np.stack([cam.P for cam in rig.cameras]), uv_ideal_px)


def _tangent_basis(d: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Two unit vectors (F, 3) orthogonal to each direction in `d` (F, 3) and to each other."""
    helper = np.where(np.abs(d[:, [0]]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    e1 = np.cross(d, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    return e1, np.cross(d, e1)


class _Problem:
    """Parameter layout, residuals and Jacobian sparsity of one wand bundle adjustment."""

    def __init__(
        self,
        rig: Rig,
        uv_px: FloatArray,
        use: NDArray[np.bool_],
        spec: WandSpec,
        fixed: int,
        opts: BundleOptions,
    ):
        self.rig, self.spec, self.fixed, self.opts = rig, spec, fixed, opts
        self.n_cams = len(rig)
        f_idx, c_idx, k_idx = np.nonzero(use)
        self.obs_f, self.obs_c, self.obs_k = f_idx, c_idx, k_idx
        self.obs_uv = uv_px[f_idx, c_idx, k_idx]
        self.frames = np.unique(f_idx)  # solved frames
        self.frame_slot = np.full(uv_px.shape[0], -1)
        self.frame_slot[self.frames] = np.arange(self.frames.size)
        p = np.asarray(spec.positions_mm, dtype=float)
        self.offsets = p - p.mean()
        self.pose_slot = np.full(self.n_cams, -1)
        movable = [i for i in range(self.n_cams) if i != fixed]
        self.pose_slot[movable] = np.arange(len(movable))
        self.n_pose = 6 * len(movable)
        self.n_intr = N_INTR * self.n_cams if opts.refine_intrinsics else 0
        self.base_intr = np.array([[c.K[0, 0], c.K[1, 1], c.K[0, 2], c.K[1, 2]] for c in rig.cameras])
        self.base_dist = np.stack([_dist8(c) for c in rig.cameras])

    def x0(self, points_mm: FloatArray) -> FloatArray:
        """Initial vector from the rig and per-frame marker points (F, K, 3)."""
        poses = [np.r_[c.rvec, c.t_mm] for i, c in enumerate(self.rig.cameras) if i != self.fixed]
        pts = points_mm[self.frames]
        centre = pts.mean(axis=1)
        d = pts[:, -1] - pts[:, 0]
        self.d0 = d / np.linalg.norm(d, axis=1, keepdims=True)
        self.e1, self.e2 = _tangent_basis(self.d0)
        intr = np.c_[self.base_intr, self.base_dist[:, :2]].ravel() if self.n_intr else np.zeros(0)
        frames = np.c_[centre, np.zeros((self.frames.size, 2))].ravel()
        return np.concatenate([np.ravel(poses), intr, frames])

    def unpack(self, x: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
        """x → R (C, 3, 3), t (C, 3), intr (C, 4), dist (C, 8), marker points (F', K, 3)."""
        rv = np.zeros((self.n_cams, 3))
        tv = np.zeros((self.n_cams, 3))
        fixed_cam = self.rig.cameras[self.fixed]
        rv[self.fixed], tv[self.fixed] = fixed_cam.rvec, fixed_cam.t_mm
        movable = self.pose_slot >= 0
        pose = x[: self.n_pose].reshape(-1, 6)
        rv[movable], tv[movable] = pose[:, :3], pose[:, 3:]
        intr, dist = self.base_intr, self.base_dist
        if self.n_intr:
            block = x[self.n_pose : self.n_pose + self.n_intr].reshape(-1, N_INTR)
            intr = block[:, :4]
            dist = self.base_dist.copy()
            dist[:, :2] = block[:, 4:]
        fr = x[self.n_pose + self.n_intr :].reshape(-1, 5)
        d = self.d0 + fr[:, 3:4] * self.e1 + fr[:, 4:5] * self.e2
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        pts = fr[:, None, :3] + self.offsets[None, :, None] * d[:, None, :]
        return rodrigues(rv), tv, intr, dist, pts

    def residuals(self, x: FloatArray) -> FloatArray:
        R, t, intr, dist, pts = self.unpack(x)
        c = self.obs_c
        X = pts[self.frame_slot[self.obs_f], self.obs_k]
        return (project_many(R[c], t[c], intr[c], dist[c], X) - self.obs_uv).ravel()

    def sparsity(self) -> coo_matrix:
        n_obs = self.obs_c.size
        rows_l, cols_l = [], []
        rows = np.repeat(np.arange(2 * n_obs).reshape(-1, 2), 1, axis=0)  # (n_obs, 2)
        slot = self.pose_slot[self.obs_c]
        has = slot >= 0
        for j in range(6):
            rows_l.append(rows[has].ravel())
            cols_l.append(np.repeat(6 * slot[has] + j, 2))
        if self.n_intr:
            for j in range(N_INTR):
                rows_l.append(rows.ravel())
                cols_l.append(np.repeat(self.n_pose + N_INTR * self.obs_c + j, 2))
        fslot = self.frame_slot[self.obs_f]
        for j in range(5):
            rows_l.append(rows.ravel())
            cols_l.append(np.repeat(self.n_pose + self.n_intr + 5 * fslot + j, 2))
        r, c = np.concatenate(rows_l), np.concatenate(cols_l)
        n_cols = self.n_pose + self.n_intr + 5 * self.frames.size
        from scipy.sparse import coo_matrix

        return coo_matrix((np.ones(r.size), (r, c)), shape=(2 * n_obs, n_cols))

    def rig_from(self, x: FloatArray) -> Rig:
        R, t, intr, dist, _ = self.unpack(x)
        cams = []
        for i, cam in enumerate(self.rig.cameras):
            K = cam.K.copy()
            K[0, 0], K[1, 1], K[0, 2], K[1, 2] = intr[i]
            d = cam.dist.copy() if cam.dist.size >= 5 else np.zeros(5)
            d[:2] = dist[i, :2]
            if not self.n_intr:
                K, d = cam.K, cam.dist
            cams.append(Camera(cam.name, cam.id, cam.image_size, K, d, R[i], t[i]))
        return self.rig.with_cameras(cams)


def _solve(
    problem: _Problem, x0: FloatArray, progress: Progress | None, label: str, f_scale_px: float
) -> tuple[FloatArray, float, int]:
    n_res = 2 * problem.obs_c.size
    iteration = [0]

    def callback(intermediate_result: Any) -> None:
        iteration[0] += 1
        if progress is not None:
            rms = float(np.sqrt(2 * float(intermediate_result.cost) / max(1, n_res)))
            frac = min(0.99, iteration[0] / problem.opts.max_nfev)
            progress(frac, f"{label}: iteration {iteration[0]}, robust RMS {rms:.3f} px")

    from scipy.optimize import least_squares

    res = least_squares(
        problem.residuals,
        x0,
        jac_sparsity=problem.sparsity(),
        loss=problem.opts.loss,
        f_scale=f_scale_px,
        x_scale="jac",
        method="trf",
        tr_solver="lsmr",
        tr_options={"atol": problem.opts.lsmr_tol, "btol": problem.opts.lsmr_tol},
        ftol=problem.opts.tol,
        xtol=problem.opts.tol,
        gtol=problem.opts.tol,
        max_nfev=problem.opts.max_nfev,
        callback=callback,
    )
    return np.asarray(res.x, dtype=np.float64), float(res.cost), int(res.nfev)


def bundle_adjust_wand(
    rig: Rig,
    uv_px: FloatArray,
    spec: WandSpec,
    options: BundleOptions | None = None,
    fixed_camera: int | None = None,
    progress: Progress | None = None,
) -> WandSolution:
    """Refine `rig` (poses, optionally intrinsics) from wand observations `uv_px` (F, C, K, 2).

    Wand frames seen completely by ≥ 2 cameras are solved. The fixed camera (default: the one with the most
    observations) keeps its pose; the caller re-anchors the world (`calibration.solve`).
    """
    opts = options or BundleOptions()
    seen = np.all(np.isfinite(uv_px), axis=3)  # (F, C, K)
    full = seen.all(axis=2)  # (F, C)
    use = seen & full[:, :, None] & (full.sum(axis=1) >= 2)[:, None, None]
    if use.sum() == 0:
        raise CalibrationError(
            "no wand frame is seen completely by two cameras; wave the wand where cameras overlap"
        )
    fixed = int(np.argmax(full.sum(axis=0))) if fixed_camera is None else fixed_camera
    points0 = triangulate_frames(rig, np.where(use[..., None], uv_px, np.nan))
    ok_frames = np.all(np.isfinite(points0), axis=(1, 2))
    use &= ok_frames[:, None, None]
    nfev_total, cost = 0, 0.0
    x = np.zeros(0)
    problem: _Problem | None = None
    for attempt in range(2):
        problem = _Problem(rig, uv_px, use, spec, fixed, opts)
        label = "bundle adjustment" if attempt == 0 else "bundle adjustment, pass 2"
        # Pass 1 is robust only to gross errors (a coarse start can be tens of px off); pass 2 to outliers.
        f_scale = max(opts.f_scale_px, opts.coarse_f_scale_px) if attempt == 0 else opts.f_scale_px
        x, cost, nfev = _solve(problem, problem.x0(points0), progress, label, f_scale)
        nfev_total += nfev
        if attempt == 1:
            break
        # Pass 2 restarts every wand frame from a fresh triangulation with the refined rig (a frame that began
        # far off can sit in a local minimum) and drops observations off by more than `outlier_px`.
        rig = problem.rig_from(x)
        r = problem.residuals(x).reshape(-1, 2)
        bad = np.linalg.norm(r, axis=1) > opts.outlier_px
        use[problem.obs_f[bad], problem.obs_c[bad], problem.obs_k[bad]] = False
        full_used = use.all(axis=2)
        use &= full_used[:, :, None] & (full_used.sum(axis=1) >= 2)[:, None, None]
        points0 = triangulate_frames(rig, np.where(use[..., None], uv_px, np.nan))
        use &= np.all(np.isfinite(points0), axis=(1, 2))[:, None, None]
    assert problem is not None
    solved = problem.rig_from(x)
    _, _, _, _, pts = problem.unpack(x)
    points = np.full((uv_px.shape[0], spec.n_markers, 3), np.nan)
    points[problem.frames] = pts
    return WandSolution(solved, points, residuals_all(solved, uv_px, points), use, fixed, cost, nfev_total)


def residuals_all(rig: Rig, uv_px: FloatArray, points_mm: FloatArray) -> FloatArray:
    """Observed minus projected (F, C, K, 2) for every observation with a solved point; NaN elsewhere."""
    out = np.full_like(uv_px, np.nan)
    flat_pts = points_mm.reshape(-1, 3)
    ok_pts = np.all(np.isfinite(flat_pts), axis=1)
    for ci, cam in enumerate(rig.cameras):
        proj = np.full((flat_pts.shape[0], 2), np.nan)
        proj[ok_pts] = cam.project(flat_pts[ok_pts])
        out[:, ci] = uv_px[:, ci] - proj.reshape(uv_px.shape[0], -1, 2)
    return out
