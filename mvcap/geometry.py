"""Camera and rig geometry: the pinhole + OpenCV distortion model every stage shares.

Owns: `Camera` (intrinsics K, distortion, world→camera pose R, t in mm), `Rig` (cameras, binocular pairs,
units, up axis), projection, undistortion to normalised coordinates, world rays, and the two triangulations the
fusion method uses: the midpoint of two rays (the paper's "public cross line") and linear DLT over any views.

Not here: reading or writing rig files (`mvcap.rigfile`), presets (`mvcap.presets`), solving a calibration
(`calibration`).

Array conventions: points are float64 rows; `(N, 3)` world points in mm, `(N, 2)` pixels; NaN marks an
unobserved value and propagates.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from mvcap.errors import GeometryError

FloatArray = NDArray[np.float64]
UpAxis = Literal["x", "y", "z"]

# Distortion models that `Camera.project` evaluates in numpy. Longer ones (thin prism, tilt) go through cv2.
_NUMPY_DIST_LEN = (0, 4, 5, 8)


def _as_matrix(value: object, shape: tuple[int, ...], what: str) -> FloatArray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != shape:
        raise GeometryError(f"{what} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise GeometryError(f"{what} has non-finite values")
    return arr


@dataclass(frozen=True, eq=False)
class Camera:
    """One calibrated camera.

    `R` (3, 3) and `t_mm` (3,) map world to camera: X_cam = R @ X_world + t. `K` is the 3×3 intrinsic matrix and
    `dist` OpenCV's coefficients (k1, k2, p1, p2[, k3[, k4, k5, k6[, ...]]]). Like OpenCV, the model uses fx, fy,
    cx, cy and ignores a skew term K[0, 1].
    """

    name: str
    id: int
    image_size: tuple[int, int]  # (width, height) px
    K: FloatArray
    dist: FloatArray
    R: FloatArray
    t_mm: FloatArray
    _no_dist: bool = field(init=False, repr=False, compare=False, default=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "K", _as_matrix(self.K, (3, 3), f"camera {self.name}: K"))
        object.__setattr__(self, "R", _as_matrix(self.R, (3, 3), f"camera {self.name}: R"))
        object.__setattr__(self, "t_mm", _as_matrix(self.t_mm, (3,), f"camera {self.name}: t"))
        dist = np.asarray(self.dist, dtype=np.float64).ravel()
        if dist.size not in (0, 4, 5, 8, 12, 14):
            raise GeometryError(
                f"camera {self.name}: dist must have 0, 4, 5, 8, 12 or 14 values, got {dist.size}"
            )
        object.__setattr__(self, "dist", dist)
        object.__setattr__(self, "_no_dist", bool(dist.size == 0 or not np.any(dist)))  # hot-path shortcut
        w, h = self.image_size
        if w <= 0 or h <= 0:
            raise GeometryError(f"camera {self.name}: image_size must be positive, got {self.image_size}")
        object.__setattr__(self, "image_size", (int(w), int(h)))
        ortho = self.R @ self.R.T
        if not np.allclose(ortho, np.eye(3), atol=1e-6) or np.linalg.det(self.R) < 0:
            raise GeometryError(f"camera {self.name}: R is not a rotation matrix (R Rᵀ ≠ I or det < 0)")
        for item in (self.K, self.dist, self.R, self.t_mm):
            item.setflags(write=False)

    # -- pose ---------------------------------------------------------------------------------------------
    @property
    def center_mm(self) -> FloatArray:
        """Camera centre in world coordinates (3,), mm."""
        return np.asarray(-self.R.T @ self.t_mm, dtype=np.float64)

    @property
    def optical_axis(self) -> FloatArray:
        """Unit viewing direction in world coordinates (3,)."""
        return np.asarray(self.R[2], dtype=np.float64)

    @property
    def P(self) -> FloatArray:
        """3×4 projection matrix K [R | t] for undistorted pixels (skew ignored, as OpenCV does)."""
        K = self.K.copy()
        K[0, 1] = 0.0
        return np.asarray(K @ np.hstack([self.R, self.t_mm[:, None]]), dtype=np.float64)

    @property
    def rvec(self) -> FloatArray:
        rvec, _ = cv2.Rodrigues(self.R)
        return np.asarray(rvec, dtype=np.float64).ravel()

    def with_pose(self, R: FloatArray, t_mm: FloatArray) -> Camera:
        return Camera(self.name, self.id, self.image_size, self.K, self.dist, R, t_mm)

    # -- projection ---------------------------------------------------------------------------------------
    def to_camera(self, points_mm: FloatArray) -> FloatArray:
        """World points (N, 3) → camera frame (N, 3), mm."""
        pts = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
        return np.asarray(pts @ self.R.T + self.t_mm, dtype=np.float64)

    def distort_normalized(self, xy: FloatArray) -> FloatArray:
        """Apply OpenCV's distortion to normalised coordinates (N, 2)."""
        d = self.dist
        if self._no_dist:
            return np.asarray(xy, dtype=np.float64)
        x, y = xy[:, 0], xy[:, 1]
        dd = np.zeros(8)
        dd[: min(8, d.size)] = d[:8]
        k1, k2, p1, p2, k3, k4, k5, k6 = dd
        r2 = x * x + y * y
        radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return np.stack([xd, yd], axis=1)

    def project(self, points_mm: FloatArray) -> FloatArray:
        """World points (N, 3) → distorted pixels (N, 2), as `cv2.projectPoints` does.

        Points behind the camera are projected too (as OpenCV does); use `depth_mm` to reject them.
        """
        pts = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
        if self.dist.size not in _NUMPY_DIST_LEN:
            uv, _ = cv2.projectPoints(pts, self.rvec, self.t_mm, self.K, self.dist)
            return np.asarray(uv.reshape(-1, 2), dtype=np.float64)
        pc = self.to_camera(pts)
        xy = pc[:, :2] / pc[:, 2:3]
        xy = self.distort_normalized(xy)
        K = self.K
        uv = np.empty((len(xy), 2))
        uv[:, 0] = K[0, 0] * xy[:, 0] + K[0, 2]
        uv[:, 1] = K[1, 1] * xy[:, 1] + K[1, 2]
        return uv

    def depth_mm(self, points_mm: FloatArray) -> FloatArray:
        """Depth along the optical axis (N,), mm; negative = behind the camera."""
        return self.to_camera(points_mm)[:, 2]

    def in_image(self, uv_px: FloatArray, margin_px: float = 0.0) -> NDArray[np.bool_]:
        w, h = self.image_size
        u, v = uv_px[:, 0], uv_px[:, 1]
        return np.asarray(
            (u >= margin_px) & (v >= margin_px) & (u <= w - 1 - margin_px) & (v <= h - 1 - margin_px),
            dtype=np.bool_,
        )

    # -- back-projection ----------------------------------------------------------------------------------
    def undistort(self, uv_px: FloatArray) -> FloatArray:
        """Distorted pixels (N, 2) → ideal normalised coordinates (N, 2) (x/z, y/z in the camera frame)."""
        uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 1, 2)
        if uv.shape[0] == 0:
            return np.zeros((0, 2))
        if self._no_dist:
            K = self.K
            flat = uv.reshape(-1, 2)
            xy = np.empty_like(flat)
            xy[:, 0] = (flat[:, 0] - K[0, 2]) / K[0, 0]
            xy[:, 1] = (flat[:, 1] - K[1, 2]) / K[1, 1]
            return xy
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
        out = cv2.undistortPoints(uv, self.K, self.dist, None, np.eye(3), np.eye(3), criteria)
        return np.asarray(out.reshape(-1, 2), dtype=np.float64)

    def undistort_px(self, uv_px: FloatArray) -> FloatArray:
        """Distorted pixels (N, 2) → ideal (undistorted) pixels (N, 2) in the same K."""
        xy = self.undistort(uv_px)
        K = self.K
        return np.stack([K[0, 0] * xy[:, 0] + K[0, 2], K[1, 1] * xy[:, 1] + K[1, 2]], axis=1)

    def rays(self, uv_px: FloatArray) -> tuple[FloatArray, FloatArray]:
        """World rays through pixels: origin (3,) mm and unit directions (N, 3)."""
        xy = self.undistort(uv_px)
        d_cam = np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)
        d_world = d_cam @ self.R  # R^T applied to row vectors
        d_world /= np.linalg.norm(d_world, axis=1, keepdims=True)
        return self.center_mm, np.asarray(d_world, dtype=np.float64)


@dataclass(frozen=True, eq=False)
class Rig:
    """Cameras in one world frame (mm) and their binocular subsystems (`pairs`, as camera indices)."""

    cameras: tuple[Camera, ...]
    pairs: tuple[tuple[int, int], ...] = ()
    name: str = "rig"
    units: Literal["mm"] = "mm"
    up_axis: UpAxis = "z"
    meta: dict[str, object] = field(default_factory=dict)

    def __post_init__(self) -> None:
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise GeometryError(f"rig {self.name}: camera names must be unique, got {names}")
        if not self.cameras:
            raise GeometryError(f"rig {self.name}: has no cameras")
        n = len(self.cameras)
        for a, b in self.pairs:
            if not (0 <= a < n and 0 <= b < n) or a == b:
                raise GeometryError(f"rig {self.name}: pair ({a}, {b}) does not name two different cameras")
        if not self.pairs:
            object.__setattr__(self, "pairs", neighbour_pairs(n))

    def __len__(self) -> int:
        return len(self.cameras)

    def index(self, name: str) -> int:
        for i, cam in enumerate(self.cameras):
            if cam.name == name:
                return i
        raise GeometryError(
            f"rig {self.name}: no camera named {name!r} (cameras: {[c.name for c in self.cameras]})"
        )

    def camera(self, name: str) -> Camera:
        return self.cameras[self.index(name)]

    @property
    def up_vector(self) -> FloatArray:
        return np.asarray(np.eye(3)["xyz".index(self.up_axis)], dtype=np.float64)

    def with_cameras(self, cameras: Sequence[Camera]) -> Rig:
        return Rig(tuple(cameras), self.pairs, self.name, self.units, self.up_axis, dict(self.meta))


def neighbour_pairs(n_cameras: int) -> tuple[tuple[int, int], ...]:
    """The paper's subsystems: neighbouring cameras (a,b), (c,d), ... An odd last camera pairs with its left."""
    pairs = [(i, i + 1) for i in range(0, n_cameras - 1, 2)]
    if n_cameras % 2 == 1 and n_cameras > 1:
        pairs.append((n_cameras - 2, n_cameras - 1))
    return tuple(pairs)


def look_at(center_mm: FloatArray, target_mm: FloatArray, up: FloatArray) -> tuple[FloatArray, FloatArray]:
    """World→camera (R, t) for a camera at `center_mm` looking at `target_mm`, image y pointing down."""
    z = np.asarray(target_mm, dtype=np.float64) - np.asarray(center_mm, dtype=np.float64)
    z /= np.linalg.norm(z)
    x = np.cross(z, -np.asarray(up, dtype=np.float64))
    if np.linalg.norm(x) < 1e-9:
        raise GeometryError("look_at: viewing direction is parallel to the up axis")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    t = -R @ np.asarray(center_mm, dtype=np.float64)
    return R, t


# -- triangulation ------------------------------------------------------------------------------------------
def midpoint_two_rays(
    o1: FloatArray, d1: FloatArray, o2: FloatArray, d2: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """The paper's "public cross line": midpoint of the common perpendicular of two rays.

    `o1`, `o2` (3,) origins; `d1`, `d2` (N, 3) unit directions. Returns points (N, 3) and the ray gap (N,), mm.
    Near-parallel rays give NaN.
    """
    w0 = o1 - o2
    a = np.einsum("ij,ij->i", d1, d1)
    b = np.einsum("ij,ij->i", d1, d2)
    c = np.einsum("ij,ij->i", d2, d2)
    d = d1 @ w0
    e = d2 @ w0
    den = a * c - b * b
    ok = den > 1e-12
    s = np.full(den.shape, np.nan)
    t = np.full(den.shape, np.nan)
    np.divide(b * e - c * d, den, out=s, where=ok)  # divides only where the rays are not parallel
    np.divide(a * e - b * d, den, out=t, where=ok)
    p1 = o1 + s[:, None] * d1
    p2 = o2 + t[:, None] * d2
    gap = p1 - p2
    return (p1 + p2) / 2, np.sqrt(np.add.reduce(gap * gap, axis=1))


def _camera_centres(P: FloatArray) -> FloatArray:
    """Centres (V, 3) of projection matrices (V, 3, 4) = [M | p]: C = −M⁻¹ p, one batched 3×3 solve."""
    return np.asarray(-np.linalg.solve(P[:, :, :3], P[:, :, 3:])[..., 0], dtype=np.float64)


def triangulate_dlt(projections: FloatArray, uv_ideal_px: FloatArray) -> FloatArray:
    """Linear (DLT) triangulation of many points over many views in one batched solve.

    `projections` (V, 3, 4) ideal-pixel projection matrices; `uv_ideal_px` (N, V, 2) undistorted pixels with
    NaN for views that do not see the point. Points seen by fewer than two views come back NaN. Returns (N, 3).

    Conditioned as Hartley & Zisserman advise: the world is moved to the cameras' centroid and scaled to unit
    spread, and each view's pixels to its principal point and focal length, so the algebraic error it
    minimises is close to the geometric one (raw mm and px bias the result by millimetres near the origin).
    """
    uv = np.asarray(uv_ideal_px, dtype=np.float64)
    n = uv.shape[0]
    P = np.asarray(projections, dtype=np.float64)
    centres = _camera_centres(P)
    c = centres.mean(axis=0)
    spread = float(np.median(np.linalg.norm(centres - c, axis=1))) or 1.0
    H = np.eye(4)
    H[:3, :3] *= spread
    H[:3, 3] = c
    Pn = P @ H  # maps conditioned world points X' (X = c + spread X') to pixels
    # Per view: pixels relative to where the volume centre projects, in units of the focal length.
    ref = Pn[:, :, 3]
    u0 = ref[:, :2] / ref[:, 2:3]
    focal = np.linalg.norm(P[:, 0, :3], axis=1) / np.linalg.norm(P[:, 2, :3], axis=1)
    N = np.zeros((P.shape[0], 3, 3))
    N[:, 0, 0] = N[:, 1, 1] = 1.0 / focal
    N[:, :2, 2] = -u0 / focal[:, None]
    N[:, 2, 2] = 1.0
    Pn = N @ Pn
    uvn = (uv - u0[None]) / focal[None, :, None]
    seen = np.all(np.isfinite(uvn), axis=2)  # (N, V)
    uvz = np.where(seen[..., None], uvn, 0.0)
    # rows: u * P3 - P1, v * P3 - P2, per view; unseen views get zero rows.
    rows_u = uvz[:, :, 0, None] * Pn[None, :, 2, :] - Pn[None, :, 0, :]
    rows_v = uvz[:, :, 1, None] * Pn[None, :, 2, :] - Pn[None, :, 1, :]
    A = np.concatenate([rows_u, rows_v], axis=1) * np.concatenate([seen, seen], axis=1)[..., None]
    # Inhomogeneous form (X'_4 = 1, fine for points near the conditioned origin): the 3×3 normal equations in
    # one batched solve are several times faster than a batched SVD of (N, 2V, 4).
    M = A[:, :, :3]
    AtA = np.einsum("nki,nkj->nij", M, M)
    Atb = -np.einsum("nki,nk->ni", M, A[:, :, 3])
    ok = seen.sum(axis=1) >= 2
    AtA[~ok] = np.eye(3)
    X = np.linalg.solve(AtA, Atb[..., None])[..., 0]
    pts = c + spread * X
    pts[~ok] = np.nan
    return np.asarray(pts.reshape(n, 3), dtype=np.float64)


def reprojection_error_px(camera: Camera, points_mm: FloatArray, uv_px: FloatArray) -> FloatArray:
    """Pixel distance (N,) between observed `uv_px` and the projection of `points_mm`."""
    return np.asarray(np.linalg.norm(camera.project(points_mm) - uv_px, axis=1), dtype=np.float64)
