"""Camera and rig geometry: the pinhole + OpenCV distortion model every stage shares, and its kernels.

Owns: `Camera` (intrinsics K, distortion, world→camera pose R, t in mm), `Rig` (cameras, binocular pairs,
units, up axis), projection, undistortion to normalised coordinates and world rays; and one kernel of each
kind that fusion (both modes, the tracker) and calibration use:
- the two-ray midpoint, the paper's "public cross line" (`midpoint_two_rays`, for many ray pairs at once);
- batched undistortion (`Undistorter`: every camera's pixels in one vectorised Newton pass; `undistort_many`);
- projection of many points into every camera with its Jacobian (`CameraStack`, ideal pixels);
- the N-view DLT plus one Gauss–Newton step (`Triangulator`: conditioned DLT, optionally refined, or refined
  with per-view weights and the point's covariance; `triangulate_dlt` its cached wrapper; `RigTriangulator`
  both stages from distorted pixels);
- batched 3×3 inverses (`inv3`);
- the rigid (or similarity) fit of corresponding points, Kabsch's (`kabsch`; `proper_rotation` its batched
  core from cross-covariances, which the rigid-body tracker, marker-set labelling and re-identification use).
- OpenCV's distortion model (`distort_opencv`), which `Camera.project` and calibration's bundle adjustment
  (`calibration.bundle.project_many`, per-observation cameras) both evaluate.

Not here: reading or writing rig files (`mvcap.rigfile`), presets (`mvcap.presets`), solving a calibration
(`calibration`).

Array conventions: points are float64 rows; `(N, 3)` world points in mm, `(N, 2)` pixels; NaN marks an
unobserved value and propagates.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property, lru_cache
from typing import Literal, NamedTuple

import cv2
import numpy as np
from numpy.typing import NDArray

from mvcap import kernels
from mvcap.errors import GeometryError

FloatArray = NDArray[np.float64]
UpAxis = Literal["x", "y", "z"]

# Distortion models that `Camera.project` evaluates in numpy. Longer ones (thin prism, tilt) go through cv2.
_NUMPY_DIST_LEN = (0, 4, 5, 8)


def distort_opencv(
    x: FloatArray, y: FloatArray, coefs: Sequence[float] | FloatArray
) -> tuple[FloatArray, FloatArray]:
    """OpenCV's rational radial + tangential distortion of normalised coordinates x, y (N,).

    `coefs` = k1 k2 p1 p2 k3 k4 k5 k6: eight scalars (one camera, `Camera.distort_normalized`) or eight (N,)
    rows, one value per point (a bundle adjustment's per-observation cameras, `calibration.bundle`)."""
    k1, k2, p1, p2, k3, k4, k5, k6 = coefs
    r2 = x * x + y * y
    radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return xd, yd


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
        dd = np.zeros(8)
        dd[: min(8, d.size)] = d[:8]
        xd, yd = distort_opencv(xy[:, 0], xy[:, 1], dd)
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
class CrossLine(NamedTuple):
    """The common perpendicular of two rays o₁ + s d₁, o₂ + t d₂: its midpoint (N, 3) and length, the ray gap
    (N,), mm, and the ray parameters s, t (N,) of its feet (mm along each ray for unit directions). NaN for
    near-parallel rays."""

    points_mm: FloatArray
    gap_mm: FloatArray
    s: FloatArray
    t: FloatArray


def midpoint_two_rays(
    o1: FloatArray, d1: FloatArray, o2: FloatArray, d2: FloatArray, min_sin: float = 1e-6
) -> CrossLine:
    """The paper's "public cross line": the midpoint of the common perpendicular of two rays, for many pairs.

    `o1`, `o2` origins, (3,) or one per pair (N, 3); `d1`, `d2` (N, 3) directions of any length (the test for
    parallel rays is scale-free). Pairs whose rays meet at an angle with sin ≤ `min_sin` give NaN. The binocular
    subsystems, the `paper` mode's cross lines and the `nview` mode's acquisition all intersect rays here.
    """
    if kernels.active():  # the compiled kernel; the code below is its reference
        return CrossLine(*kernels.cross_lines(o1, d1, o2, d2, min_sin))
    w0 = o1 - o2
    a = np.add.reduce(d1 * d1, axis=1)
    b = np.add.reduce(d1 * d2, axis=1)
    c = np.add.reduce(d2 * d2, axis=1)
    if w0.ndim == 1:
        d = d1 @ w0
        e = d2 @ w0
    else:  # one origin per pair: row-wise dot products, column by column (no reduction over a 3-long axis)
        d = d1[:, 0] * w0[:, 0] + d1[:, 1] * w0[:, 1] + d1[:, 2] * w0[:, 2]
        e = d2[:, 0] * w0[:, 0] + d2[:, 1] * w0[:, 1] + d2[:, 2] * w0[:, 2]
    ac = a * c
    den = ac - b * b
    ok = den > ac * (min_sin * min_sin)  # sin² of the angle between the rays
    if np.count_nonzero(ok) < len(ok):
        den = np.where(ok, den, np.nan)
    s = (b * e - c * d) / den
    t = (a * e - b * d) / den
    p1 = o1 + s[:, None] * d1
    p2 = o2 + t[:, None] * d2
    gap = p1 - p2
    return CrossLine(
        np.asarray((p1 + p2) * 0.5, dtype=np.float64),
        np.asarray(np.sqrt(np.add.reduce(gap * gap, axis=1)), dtype=np.float64),
        np.asarray(s, dtype=np.float64),
        np.asarray(t, dtype=np.float64),
    )


# -- many cameras at once: projection with its Jacobian, 3×3 inverses ------------------------------------------
@dataclass(frozen=True, eq=False)
class CameraStack:
    """Cameras' pinhole constants stacked for broadcasting, and the projection of many points into all of them
    at once with its Jacobian, in ideal (undistorted) pixels of each camera's K: R (C, 3, 3), t_mm (C, 3),
    f and c (C, 2) focal lengths and principal points, P (C, 3, 4), centers_mm (C, 3).

    For the projections, in the flat layout of the 2C image rows (camera c, then u or v): `A01` (3, 2C) the
    first two rows of every R as columns, `R2` (3, 2C) the third row for each of them, `A2` (3, C) the third
    rows, `t01` (2C,) and `t2` (C,) the translations, `f2` and `c2` (2C,) the focal lengths and centres.
    Distortion is not modelled: pixels are undistorted first (`Undistorter`)."""

    R: FloatArray
    t_mm: FloatArray
    f: FloatArray
    c: FloatArray
    P: FloatArray
    centers_mm: FloatArray
    A01: FloatArray
    R2: FloatArray
    A2: FloatArray
    t01: FloatArray
    t2: FloatArray
    f2: FloatArray
    c2: FloatArray

    @classmethod
    def of(cls, cameras: Sequence[Camera]) -> CameraStack:
        R = np.stack([c.R for c in cameras])
        t = np.stack([c.t_mm for c in cameras])
        f = np.array([[c.K[0, 0], c.K[1, 1]] for c in cameras])
        c = np.array([[c.K[0, 2], c.K[1, 2]] for c in cameras])
        return cls(
            R=R,
            t_mm=t,
            f=f,
            c=c,
            P=np.stack([c.P for c in cameras]),
            centers_mm=np.stack([c.center_mm for c in cameras]),
            A01=np.ascontiguousarray(R[:, :2, :].reshape(-1, 3).T),
            R2=np.ascontiguousarray(np.repeat(R[:, 2, :], 2, axis=0).T),
            A2=np.ascontiguousarray(R[:, 2, :].T),
            t01=t[:, :2].ravel(),
            t2=t[:, 2].copy(),
            f2=f.ravel(),
            c2=c.ravel(),
        )

    @cached_property
    def triangulator(self) -> Triangulator:
        """The N-view DLT (and Gauss–Newton step) of these cameras' ideal pixels, built on first use."""
        return Triangulator(self.P)

    def project(self, X: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Points (K, 3) → ideal pixels (C, K, 2), Jacobians d uv / d X (C, K, 2, 3), depths (C, K) mm."""
        uv, JT, z = self.project_kc(X, jacobian=True)
        J = JT.transpose(0, 2, 1).reshape(len(X), -1, 2, 3)
        return uv.transpose(1, 0, 2), J.transpose(1, 0, 2, 3), z.T

    def project_kc(self, X: FloatArray, *, jacobian: bool) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Points (K, 3) → ideal pixels (K, C, 2), depths (K, C) mm, and (if `jacobian`, else empty) the
        transposed Jacobians Jᵀ (K, 3, 2C), column 2c + i = d uv_i / d X in camera c.

        d uv / d X = f / z (R₀₁ − (x/z, y/z) R₂): the pinhole's derivative chained through R and the focal
        lengths; laid out with the 2C image rows innermost so that every product runs over long rows."""
        k = len(X)
        z = X @ self.A2 + self.t2  # (K, C)
        inv_z = np.repeat(1.0 / z, 2, axis=1)  # (K, 2C)
        xy = (X @ self.A01 + self.t01) * inv_z  # (K, 2C) normalised image coordinates
        uv = (xy * self.f2 + self.c2).reshape(k, -1, 2)
        if not jacobian:
            return uv, _NO_JACOBIAN, z
        JT = (self.f2 * inv_z)[:, None, :] * (self.A01 - xy[:, None, :] * self.R2)
        return uv, JT, z


_NO_JACOBIAN = np.zeros((0, 3, 0))
# The adjugate of a row-major 3×3 matrix h (9,): adj[k] = h[_A1[k]] h[_A2[k]] − h[_A3[k]] h[_A4[k]].
_A1, _A2 = np.array([4, 2, 1, 5, 0, 2, 3, 1, 0]), np.array([8, 7, 5, 6, 8, 3, 7, 6, 4])
_A3, _A4 = np.array([5, 1, 2, 3, 2, 0, 4, 0, 1]), np.array([7, 8, 4, 8, 6, 5, 6, 7, 3])


def inv3(M: FloatArray) -> FloatArray:
    """Inverses of invertible 3×3 matrices (K, 3, 3) by the adjugate (faster than LAPACK at these sizes)."""
    h = M.reshape(-1, 9)
    adj = h[:, _A1] * h[:, _A2] - h[:, _A3] * h[:, _A4]
    det = h[:, 0] * adj[:, 0] + h[:, 1] * adj[:, 3] + h[:, 2] * adj[:, 6]
    return np.asarray((adj / det[:, None]).reshape(-1, 3, 3), dtype=np.float64)


def mahalanobis(d: FloatArray, S: FloatArray) -> FloatArray:
    """Squared Mahalanobis distances dᵀ S⁻¹ d (...) of differences d (..., 3) on invertible covariances S
    (..., 3, 3), their leading axes broadcast."""
    if d.shape[:-1] == S.shape[:-2]:
        shape, dd, SS = d.shape[:-1], d, S
    else:
        shape = np.broadcast_shapes(d.shape[:-1], S.shape[:-2])
        dd, SS = np.broadcast_to(d, (*shape, 3)), np.broadcast_to(S, (*shape, 3, 3))
    if kernels.active():  # the compiled kernel; the code below is its reference
        return kernels.mahalanobis(dd.reshape(-1, 3), SS.reshape(-1, 3, 3)).reshape(shape)
    inv = inv3(SS.reshape(-1, 3, 3)).reshape(SS.shape)
    return np.asarray((dd[..., None, :] @ inv @ dd[..., None])[..., 0, 0], dtype=np.float64)


# -- rigid fits (Kabsch) ---------------------------------------------------------------------------------------
def proper_rotation(h: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Kabsch's rotation from cross-covariances H = Σ w (a − ā)(b − b̄)ᵀ (..., 3, 3) of source points a and
    target points b: the proper rotation R (..., 3, 3), det R = +1, minimising Σ w ‖(b − b̄) − R (a − ā)‖², and
    H's singular values (..., 3) with the last one negated where a reflection was turned into a rotation.

    Their sum is tr(R H), the cross term of the fit's summed squared residual (Σ|a−ā|² + Σ|b−b̄|² − 2 tr(R H))
    and the numerator of Umeyama's scale. Because Σ (a − ā) = 0, H may be formed with an uncentred b."""
    u, sv, vt = np.linalg.svd(h)
    d = np.ones(sv.shape)
    d[..., 2] = np.sign(np.linalg.det(u @ vt))  # ±1 (U Vᵀ is orthogonal)
    r = (np.swapaxes(vt, -1, -2) * d[..., None, :]) @ np.swapaxes(u, -1, -2)  # V diag(1, 1, ±1) Uᵀ
    return np.asarray(r, dtype=np.float64), np.asarray(sv * d, dtype=np.float64)


def kabsch(src: FloatArray, dst: FloatArray, scale: bool = False) -> tuple[FloatArray, FloatArray, float]:
    """The least-squares fit dst ≈ s R src + t of corresponding points (K, 3), K ≥ 3: the proper rotation R
    (3, 3), the translation t (3,) mm and, with `scale` (Umeyama's similarity), the scale s (else 1)."""
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    a = src - cs
    r, sv = proper_rotation(a.T @ (dst - cd))
    s = float(sv.sum() / max(float((a * a).sum()), 1e-12)) if scale else 1.0
    return r, cd - s * (r @ cs), s


def _camera_centres(P: FloatArray) -> FloatArray:
    """Centres (V, 3) of projection matrices (V, 3, 4) = [M | p]: C = −M⁻¹ p, one batched 3×3 solve."""
    return np.asarray(-np.linalg.solve(P[:, :, :3], P[:, :, 3:])[..., 0], dtype=np.float64)


# Cofactors of symmetric 3×3 matrices stored as rows (m00, m01, m02, m11, m12, m22): cofactor j is
# S[_COF[0, j]] S[_COF[1, j]] − S[_COF[2, j]] S[_COF[3, j]], in the same order; `_ADJ` lays them out as 3×3.
_COF = np.array([[3, 2, 1, 0, 1, 0], [5, 4, 4, 5, 2, 3], [4, 1, 2, 2, 0, 1], [4, 5, 3, 2, 4, 1]])
_ADJ = np.array([[0, 1, 2], [1, 3, 4], [2, 4, 5]])
# The 3×3 block and the last column of a symmetric 4×4 matrix, as (row, column) indices.
_SYM_I = np.array([0, 0, 0, 1, 1, 2, 0, 1, 2])
_SYM_J = np.array([0, 1, 2, 1, 2, 2, 3, 3, 3])


def _solve_sym3(S: FloatArray, rhs: FloatArray, bad: NDArray[np.bool_] | None = None) -> FloatArray:
    """Solve many symmetric 3×3 systems by the adjugate (Cramer's rule): `S` (6, N) rows m00 m01 m02 m11 m12
    m22, `rhs` (3, N). Returns (3, N); the columns flagged in `bad` (N,) come back NaN.

    A few whole-array operations: ~5× faster than `np.linalg.solve` on (N, 3, 3) for N = 2500."""
    cof = S[_COF[0]]
    cof *= S[_COF[1]]
    cof -= S[_COF[2]] * S[_COF[3]]  # (6, N) the cofactors
    det = S[0] * cof[0]
    det += S[1] * cof[1]
    det += S[2] * cof[2]
    if bad is not None:
        np.copyto(det, np.nan, where=bad)
    adj = cof[_ADJ]  # (3, 3, N)
    adj *= rhs[None]
    x = adj.sum(axis=1)
    x /= det
    return np.asarray(x, dtype=np.float64)


def _inv_sym3(S: FloatArray) -> FloatArray:
    """Inverses of many symmetric 3×3 matrices `S` (6, N) (rows m00 m01 m02 m11 m12 m22) by the adjugate, in the
    same layout (6, N); NaN or inf where singular."""
    cof = S[_COF[0]]
    cof *= S[_COF[1]]
    cof -= S[_COF[2]] * S[_COF[3]]  # (6, N) the cofactors: the adjugate of a symmetric matrix
    det = S[0] * cof[0]
    det += S[1] * cof[1]
    det += S[2] * cof[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        cof /= det
    return np.asarray(cof, dtype=np.float64)


def _row_products(Pc: FloatArray, wx: FloatArray, wy: FloatArray) -> FloatArray:
    """(5, V, 9): per view, the products of the rows p₁, p₂, p₃ of `Pc` (V, 3, 4) that, combined with an
    observation's coefficients (x², y², x, y, 1), give the view's share of the normal equations of its DLT rows
    wx (x p₃ − p₁), wy (y p₃ − p₂) (`wx`, `wy` (V,)): the 3×3 block of AᵀA (6 entries) and Aᵀa₄ (3)."""
    p1, p2, p3 = Pc[:, 0, :, None], Pc[:, 1, :, None], Pc[:, 2, :, None]  # (V, 4, 1)

    def outer(a: FloatArray, b: FloatArray) -> FloatArray:
        return np.asarray(a * np.swapaxes(b, 1, 2), dtype=np.float64)  # (V, 4, 4)

    a2, b2 = (wx**2)[:, None, None], (wy**2)[:, None, None]
    T = np.stack(
        [
            a2 * outer(p3, p3),
            b2 * outer(p3, p3),
            -a2 * (outer(p1, p3) + outer(p3, p1)),
            -b2 * (outer(p2, p3) + outer(p3, p2)),
            a2 * outer(p1, p1) + b2 * outer(p2, p2),
        ]
    )  # (5, V, 4, 4)
    return np.asarray(T[:, :, _SYM_I, _SYM_J], dtype=np.float64)


class Triangulator:
    """The conditioned N-view DLT of `triangulate_dlt`, with what depends only on the projections built once,
    and an optional Gauss–Newton step on the reprojection error (`solve`), or one weighted per view that also
    gives each point's covariance (`solve_weighted`, the `nview` mode's measurement and its R).

    `projections` (V, 3, 4) ideal-pixel projection matrices. Conditioned as Hartley & Zisserman advise: the
    world is moved to the cameras' centroid and scaled to unit spread (X = c + spread X'), each view's rows
    divided by its focal length, so the algebraic error the DLT minimises is close to the geometric one. With
    `intrinsics` (V, 3, 3), the cameras' K, it takes normalised coordinates (x, y) = K⁻¹(u, v), as
    `Camera.undistort` gives them, instead of ideal pixels, and returns the same points.

    Per point, the inhomogeneous normal equations Σ AᵀA X' = −Σ Aᵀa₄ of the rows (x p₃ − p₁, y p₃ − p₂) of the
    views that see it are a linear combination of constant per-view products of the projection rows with the
    coefficients (x², y², x, y, 1) of its observations: one (10, 5V) @ (5V, N) product gives every point's
    system (and its number of views), solved in closed form.
    """

    def __init__(self, projections: FloatArray, intrinsics: FloatArray | None = None) -> None:
        P = np.asarray(projections, dtype=np.float64)
        if P.ndim != 3 or P.shape[1:] != (3, 4):
            raise GeometryError(f"projections must have shape (V, 3, 4), got {P.shape}")
        n_views = self.n_views = P.shape[0]
        centres = _camera_centres(P)
        self.centre_mm = np.asarray(centres.mean(axis=0), dtype=np.float64)
        self.spread_mm = float(np.median(np.linalg.norm(centres - self.centre_mm, axis=1))) or 1.0
        H = np.eye(4)
        H[:3, :3] *= self.spread_mm
        H[:3, 3] = self.centre_mm
        Pc = P @ H  # conditioned world X' → ideal pixels
        focal = np.linalg.norm(P[:, 0, :3], axis=1) / np.linalg.norm(P[:, 2, :3], axis=1)
        if intrinsics is None:
            # pixels relative to where the volume centre projects (keeps the products' terms small)
            self._offset = Pc[:, :2, 3] / Pc[:, 2:3, 3]  # (V, 2)
            Pc[:, :2] -= self._offset[:, :, None] * Pc[:, 2:3]
            wx = wy = 1.0 / focal
            px_x = px_y = np.ones(n_views)
        else:
            K = np.asarray(intrinsics, dtype=np.float64).reshape(n_views, 3, 3)
            self._offset = np.zeros((n_views, 2))
            px_x, px_y = K[:, 0, 0], K[:, 1, 1]  # px per normalised unit
            Pc[:, :2] -= K[:, :2, 2, None] * Pc[:, 2:3]
            Pc[:, 0] /= px_x[:, None]
            Pc[:, 1] /= px_y[:, None]
            wx, wy = px_x / focal, px_y / focal
        E = _row_products(Pc, wx, wy)  # the DLT's rows, weighted 1/focal px (the image conditioning)
        E[..., 6:] *= -1.0  # right-hand side −Σ Aᵀa₄
        dlt = np.zeros((10, 5 * n_views))
        dlt[:9] = E.transpose(2, 0, 1).reshape(9, 5 * n_views)
        dlt[9, 4 * n_views :] = 1.0  # the number of views that see the point
        self._dlt = dlt
        self._Pc, self._px = Pc, (px_x, px_y)
        self._gn: tuple[FloatArray, FloatArray, FloatArray] | None = None  # built on the first refine

    def _gn_constants(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Gauss–Newton on the pixel reprojection error: Σ JᵀJ is the DLT's combination, weighted px², of the
        projections (x̂, ŷ) instead of the observations, over w²: `hess` (6, 5V); Σ Jᵀr is linear in the rows
        p₁, p₂, p₃: `grad` (3, 4V); `proj` (3V, 4) the rows, view-minor."""
        if self._gn is None:
            Pc, (px_x, px_y), n_views = self._Pc, self._px, self.n_views
            hess = _row_products(Pc, px_x, px_y)[..., :6].transpose(2, 0, 1).reshape(6, 5 * n_views)
            w2x, w2y = (px_x**2)[:, None], (px_y**2)[:, None]
            grad = np.concatenate(
                [w2x * Pc[:, 0, :3], w2y * Pc[:, 1, :3], -w2x * Pc[:, 2, :3], -w2y * Pc[:, 2, :3]]
            )
            proj = Pc.transpose(1, 0, 2).reshape(3 * n_views, 4)
            self._gn = (np.ascontiguousarray(hess), np.ascontiguousarray(grad.T), np.ascontiguousarray(proj))
        return self._gn

    def views_constants(
        self, ridge_per_mm2: float
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, float, float, FloatArray]:
        """What `mvcap.kernels.triangulate_views` solves with: the DLT and Gauss–Newton constants, the image
        offsets (V, 2), the ridge in the conditioned frame (`solve_weighted`'s), the spread mm, the centre mm."""
        return (
            *self._kernel_constants(),
            self._offset,
            ridge_per_mm2 * self.spread_mm**2,
            self.spread_mm,
            self.centre_mm,
        )

    def _kernel_constants(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """The DLT (10, 5V) and the Gauss–Newton constants, as `mvcap.kernels.triangulate` takes them."""
        hess, grad, rows = self._gn_constants()
        return self._dlt, hess, grad, rows

    def coefficients(self, uv: FloatArray) -> FloatArray:
        """Observations (N, V, 2), NaN = unseen, in this triangulator's image coordinates → the coefficients
        (5, V, N) of `solve`: x², y², x, y, 1 per view, zero where unseen."""
        arr = np.asarray(uv, dtype=np.float64)
        if arr.ndim != 3 or arr.shape[1:] != (self.n_views, 2):
            raise GeometryError(f"observations must have shape (N, {self.n_views}, 2), got {arr.shape}")
        coef = np.zeros((5, self.n_views, arr.shape[0]))
        xy = np.transpose(arr, (2, 1, 0)) - self._offset.T[:, :, None]  # (2, V, N)
        seen = np.isfinite(xy[0] + xy[1])
        np.copyto(coef[2:4], xy, where=seen)
        coef[4] = seen
        np.multiply(coef[2], coef[2], out=coef[0])
        np.multiply(coef[3], coef[3], out=coef[1])
        return coef

    def solve(self, coef: FloatArray, refine: bool = False) -> FloatArray:
        """Points (N, 3) mm from the coefficients (5, V, N) (x², y², x, y, seen; zero where unseen); NaN where
        fewer than two views see a point.

        `refine`: then one Gauss–Newton step on the pixel reprojection error (to first order the geometric
        optimum, which the algebraic DLT only approximates)."""
        if kernels.active():  # the compiled kernel; the code below is its reference
            return kernels.triangulate(
                self._kernel_constants(), coef, (self.spread_mm, self.centre_mm), refine
            )[0]
        n = coef.shape[2]
        S = self._dlt @ coef.reshape(5 * self.n_views, n)  # (10, N)
        X = _solve_sym3(S[:6], S[6:9], S[9] < 1.5)  # (3, N) conditioned
        if refine:
            X += self._gauss_newton_step(X, coef)
        out = np.empty((n, 3))
        np.multiply(X.T, self.spread_mm, out=out)
        out += self.centre_mm
        return out

    def solve_weighted(
        self, coef: FloatArray, weights: FloatArray, ridge_per_mm2: float = 0.0
    ) -> tuple[FloatArray, FloatArray]:
        """Points (N, 3) mm and their covariances (N, 3, 3) mm² from the coefficients (5, V, N) of `solve`: the
        DLT, then one Gauss–Newton step on the reprojection error weighted per view by `weights` (N, V), the
        views' inverse variances, 1/px² (zero where unseen), and the covariance (Σ w Jᵀ J + ridge I)⁻¹ at the DLT
        point (`ridge_per_mm2`, 1/mm², keeps it finite along a direction no view constrains). NaN where fewer
        than two views see a point."""
        if kernels.active():  # the compiled kernel; the code below is its reference
            ridge = ridge_per_mm2 * self.spread_mm**2
            X, cov = kernels.triangulate(
                self._kernel_constants(), coef, (self.spread_mm, self.centre_mm), True, weights, ridge
            )
            return X, cov if cov is not None else np.zeros((len(X), 3, 3))
        n = coef.shape[2]
        S = self._dlt @ coef.reshape(5 * self.n_views, n)  # (10, N)
        X = _solve_sym3(S[:6], S[6:9], S[9] < 1.5)  # (3, N) conditioned
        hess, grad = self._gauss_newton_system(X, coef, np.ascontiguousarray(weights.T))
        if ridge_per_mm2:
            hess[[0, 3, 5]] += ridge_per_mm2 * self.spread_mm**2  # the diagonal, in the conditioned frame
        inv = _inv_sym3(hess)  # (6, N) in the conditioned frame X' = (X − centre) / spread
        X += (inv[_ADJ] * grad[None]).sum(axis=1)
        out = np.empty((n, 3))
        np.multiply(X.T, self.spread_mm, out=out)
        out += self.centre_mm
        cov = inv[_ADJ].transpose(2, 0, 1) * self.spread_mm**2  # back to mm²: d X = spread d X'
        return out, np.asarray(cov, dtype=np.float64)

    def _gauss_newton_step(self, X: FloatArray, coef: FloatArray) -> FloatArray:
        """δX' (3, N) of one Gauss–Newton step on Σ_v px² |(x, y) − (a, b)/w|², (a, b, w) = Pc X'."""
        return _solve_sym3(*self._gauss_newton_system(X, coef, None))

    def _gauss_newton_system(
        self, X: FloatArray, coef: FloatArray, weights: FloatArray | None
    ) -> tuple[FloatArray, FloatArray]:
        """The normal equations of one Gauss–Newton step at X' (3, N): Σ JᵀJ (6, N) as `_solve_sym3` reads it and
        Σ Jᵀr (3, N), each view's share times `weights` (V, N) if given."""
        n_views, n = self.n_views, X.shape[1]
        hess, grad, rows = self._gn_constants()
        X1 = np.ones((4, n))  # homogeneous X'
        X1[:3] = X
        proj = (rows @ X1).reshape(3, n_views, n)
        iw = coef[4] / proj[2]  # 1/w where seen, 0 where not
        xh, yh = proj[0] * iw, proj[1] * iw  # the point's projections (x̂, ŷ)
        hc = np.empty((5, n_views, n))  # Σ JᵀJ: the products with coefficients (x̂², ŷ², x̂, ŷ, 1)/w²
        np.multiply(iw, iw, out=hc[4])
        if weights is not None:
            hc[4] *= weights
        np.multiply(xh, hc[4], out=hc[2])
        np.multiply(yh, hc[4], out=hc[3])
        np.multiply(xh, hc[2], out=hc[0])
        np.multiply(yh, hc[3], out=hc[1])
        gc = np.empty((4, n_views, n))  # Σ Jᵀr = Σ (r_x (p₁ − x̂ p₃) + r_y (p₂ − ŷ p₃))/w, weighted px²
        np.subtract(coef[2], xh, out=gc[0])
        gc[0] *= iw
        np.subtract(coef[3], yh, out=gc[1])
        gc[1] *= iw
        if weights is not None:
            gc[0] *= weights
            gc[1] *= weights
        np.multiply(xh, gc[0], out=gc[2])
        np.multiply(yh, gc[1], out=gc[3])
        return hess @ hc.reshape(5 * n_views, n), grad @ gc.reshape(4 * n_views, n)

    def triangulate(self, uv: FloatArray, refine: bool = False) -> FloatArray:
        """Observations (N, V, 2) in this triangulator's image coordinates (ideal pixels, or normalised if it
        was given intrinsics), NaN where unseen → points (N, 3) mm, NaN where fewer than two views see one."""
        return self.solve(self.coefficients(uv), refine)


@lru_cache(maxsize=16)
def _triangulator(key: bytes, n_views: int) -> Triangulator:
    return Triangulator(np.frombuffer(key, dtype=np.float64).reshape(n_views, 3, 4))


def triangulate_dlt(projections: FloatArray, uv_ideal_px: FloatArray) -> FloatArray:
    """Linear (DLT) triangulation of many points over many views in one batched solve.

    `projections` (V, 3, 4) ideal-pixel projection matrices; `uv_ideal_px` (N, V, 2) undistorted pixels with
    NaN for views that do not see the point. Points seen by fewer than two views come back NaN. Returns (N, 3).

    A thin wrapper of `Triangulator` (conditioned as Hartley & Zisserman advise), whose constants are cached for
    the last few projection sets; hold a `Triangulator` to keep them explicitly.
    """
    P = np.ascontiguousarray(projections, dtype=np.float64)
    if P.ndim != 3 or P.shape[1:] != (3, 4):
        raise GeometryError(f"projections must have shape (V, 3, 4), got {P.shape}")
    return _triangulator(P.tobytes(), P.shape[0]).triangulate(uv_ideal_px)


# -- batched undistortion -----------------------------------------------------------------------------------
# Newton converges quadratically: after a step δ the error is ≈ c δ² with c = |φ''/2φ'| ≲ 1 for lens models
# inside their image, so a step ≤ 1e-6 (normalised units) leaves ≲ 1e-12, ≈ 1e-9 px.
_NEWTON_STEP_TOL = 1e-6
_NEWTON_MAX_ITER = 30
# Per-call cost models (µs) measured on the 2-core dev machine (numpy 2.4, OpenCV 5.1), used only to choose
# the faster of two ways that agree within 1e-6 px: `Camera.undistort` per camera (cv2, up to 50 iterations)
# ≈ 7 per camera + 0.15 per point; the numpy Newton ≈ 35 + 0.015 per point for a radial model and
# 100 + 0.075 per point for one with tangential or rational terms.
_CV2_US = (7.0, 0.15)
_NEWTON_US = {False: (35.0, 0.015), True: (100.0, 0.075)}

Coef = FloatArray | float  # a per-camera coefficient column, or one value shared by every camera


def _shared(column: FloatArray) -> Coef:
    """`column` as one float if every camera has the same value: numpy's array-with-scalar loops run about
    twice as fast as broadcasting a (C, 1) column."""
    flat = column.ravel()
    return float(flat[0]) if flat.size and bool(np.all(flat == flat[0])) else column


def _poly(q: FloatArray, coefs: Sequence[Coef]) -> FloatArray | float:
    """c₀ + q (c₁ + q (c₂ + …)) by Horner; each cₖ broadcasts against `q`."""
    if len(coefs) == 1:
        return coefs[0]
    acc = coefs[-1] * q
    for c in coefs[-2:0:-1]:
        acc += c
        acc *= q
    acc += coefs[0]
    return acc


def _trimmed(coefs: Sequence[Coef], keep: Sequence[bool]) -> tuple[Coef, ...]:
    """`coefs` without its trailing terms whose `keep` is False (zero for every camera); at least one term."""
    n = len(coefs)
    while n > 1 and not keep[n - 1]:
        n -= 1
    return tuple(coefs[:n])


def _converged(step: FloatArray) -> bool:
    """Largest |step| ≤ the tolerance; False if any is NaN (diverged)."""
    return float(np.max(np.abs(step), initial=0.0)) <= _NEWTON_STEP_TOL


@dataclass(frozen=True)
class _DistortionTerms:
    """OpenCV's distortion model as polynomials in q = r², each coefficient broadcastable against the points:
    (C, 1) for a (C, N) grid, (M,) for points gathered from many cameras, a float if all cameras share it.
    Terms zero for every camera are dropped, so an undistorted rig costs nothing and a k1, k2 rig two terms."""

    num: tuple[Coef, ...]  # 1, k1, k2, k3: the radial numerator n(q)
    dnum2: tuple[Coef, ...]  # 2 k1, 4 k2, 6 k3: 2 n'(q)
    den: tuple[Coef, ...]  # 1, k4, k5, k6: the rational denominator d(q)
    dden2: tuple[Coef, ...]  # 2 k4, 4 k5, 6 k6: 2 d'(q)
    radial_slope: tuple[Coef, ...]  # 1, 3 k1, 5 k2, 7 k3: d/ds s n(s² ρ)
    p1: Coef
    p2: Coef
    tangential: bool
    rational: bool
    any: bool

    @staticmethod
    def build(d: Sequence[Coef], used: Sequence[bool]) -> _DistortionTerms:
        """`d`: k1, k2, p1, p2, k3, k4, k5, k6, each a float or an array shaped like the points; `used`: which
        are non-zero for some camera."""
        k1, k2, p1, p2, k3, k4, k5, k6 = d
        radial = [True, used[0], used[1], used[4]]
        rational = [True, used[5], used[6], used[7]]
        return _DistortionTerms(
            num=_trimmed((1.0, k1, k2, k3), radial),
            dnum2=_trimmed((2 * k1, 4 * k2, 6 * k3), radial[1:]),
            den=_trimmed((1.0, k4, k5, k6), rational),
            dden2=_trimmed((2 * k4, 4 * k5, 6 * k6), rational[1:]),
            radial_slope=_trimmed((1.0, 3 * k1, 5 * k2, 7 * k3), radial),
            p1=p1,
            p2=p2,
            tangential=used[2] or used[3],
            rational=any(rational[1:]),
            any=any(used),
        )

    def radial(self, q: FloatArray) -> tuple[FloatArray | float, FloatArray | float]:
        """The radial factor g = n/d at q = r² and 2 g'(q)."""
        g, dg2 = _poly(q, self.num), _poly(q, self.dnum2)
        if self.rational:
            den = _poly(q, self.den)
            g = g / den
            dg2 = (dg2 - g * _poly(q, self.dden2)) / den
        return g, dg2

    def tangential_shift(
        self, x2: FloatArray, y2: FloatArray, xy: FloatArray
    ) -> tuple[FloatArray | float, FloatArray | float]:
        """The tangential terms (2 p1 xy + p2 (r² + 2x²), p1 (r² + 2y²) + 2 p2 xy) from x², y², xy."""
        p1, p2 = self.p1, self.p2
        return (3.0 * x2 + y2) * p2 + 2.0 * xy * p1, (x2 + 3.0 * y2) * p1 + 2.0 * xy * p2


def _undistort_radial(
    xd: FloatArray, yd: FloatArray, t: _DistortionTerms, min_iter: int, out: FloatArray
) -> int | None:
    """Polynomial radial model: (x, y) = s (x_d, y_d) into `out` (2, ...), by Newton on φ(s) = s g(s² ρ) − 1,
    ρ = x_d² + y_d², from the first fixed-point iterate s = 1/g(ρ); convergence tested from iteration `min_iter`
    on. Returns the iterations taken, None if Newton did not converge."""
    rho = xd * xd
    rho += yd * yd
    s = 1.0 / _poly(rho, t.num)
    for it in range(1, _NEWTON_MAX_ITER + 1):
        q = s * s
        q *= rho
        step = _poly(q, t.num) * s
        step -= 1.0
        step /= _poly(q, t.radial_slope)  # φ'(s) = g + 2 q g'(q) = 1 + 3 k1 q + 5 k2 q² + 7 k3 q³
        s -= step
        if it >= min_iter and _converged(np.asarray(step)):
            np.multiply(xd, s, out=out[0])
            np.multiply(yd, s, out=out[1])
            return it
    return None


def _undistort_general(
    xd: FloatArray, yd: FloatArray, t: _DistortionTerms, min_iter: int, out: FloatArray
) -> int | None:
    """Full 8-term model: (x, y) with distort(x, y) = (x_d, y_d) into `out` (2, ...) by 2-D Newton, from the
    first fixed-point iterate (cv2's first step: error ~ (k1 r²)² r instead of k1 r³). The model's Jacobian
    is symmetric (it is a gradient field). Returns the iterations taken, or None if Newton did not converge."""
    x, y = out[0], out[1]
    g, _ = t.radial(xd * xd + yd * yd)
    tx, ty = t.tangential_shift(xd * xd, yd * yd, xd * yd) if t.tangential else (0.0, 0.0)
    np.divide(xd - tx, g, out=x)
    np.divide(yd - ty, g, out=y)
    p1_2, p2_2, p1_6, p2_6 = 2.0 * t.p1, 2.0 * t.p2, 6.0 * t.p1, 6.0 * t.p2
    for it in range(1, _NEWTON_MAX_ITER + 1):
        x2, y2, xy = x * x, y * y, x * y
        g, dg2 = t.radial(x2 + y2)
        ex, ey = xd - x * g, yd - y * g
        j11, j22, j12 = x2 * dg2 + g, y2 * dg2 + g, xy * dg2
        if t.tangential:
            tx, ty = t.tangential_shift(x2, y2, xy)
            ex -= tx
            ey -= ty
            j11 += p1_2 * y + p2_6 * x
            j22 += p1_6 * y + p2_2 * x
            j12 += p1_2 * x + p2_2 * y
        det = j11 * j22
        det -= j12 * j12
        dx = j22 * ex
        dx -= j12 * ey
        dx /= det
        dy = j11 * ey
        dy -= j12 * ex
        dy /= det
        x += dx
        y += dy
        if it >= min_iter and _converged(dx) and _converged(dy):
            return it
    return None


class Undistorter:
    """Undistortion of many cameras' pixels in one vectorised pass, the cameras' constants built once.

    Solves OpenCV's model (k1, k2, p1, p2, k3, k4, k5, k6) for the ideal normalised point by Newton's method —
    a radial-only rig by a 1-D Newton on the scale along the ray — for every camera's points at once, with their
    camera's coefficients broadcast. It reaches the point that `Camera.undistort` (cv2's fixed-point iteration,
    50 iterations) converges to, within 1e-6 px. Convergence is first tested one iteration before the border
    of the cameras' images needs (found once here), then at every iteration. Cameras with thin-prism or tilt
    terms (12 or 14 coefficients) go through cv2 one by one, and so does every camera if Newton does not
    converge (a distortion too strong for the pixels given, where cv2's own iteration is unreliable too).
    """

    def __init__(self, cameras: Sequence[Camera]) -> None:
        self.cameras = tuple(cameras)
        if not self.cameras:
            raise GeometryError("Undistorter needs at least one camera")
        d = np.zeros((len(self.cameras), 8))
        for i, cam in enumerate(self.cameras):
            if cam.dist.size <= 8:  # longer models (thin prism, tilt) stay zero here and go through cv2
                d[i, : cam.dist.size] = cam.dist
        self._via_cv2 = tuple(i for i, cam in enumerate(self.cameras) if cam.dist.size > 8)
        self._dist_c8 = np.ascontiguousarray(d)  # (C, 8) for the compiled kernel
        K = np.stack([cam.K for cam in self.cameras])
        k = np.stack([K[:, 0, 2], K[:, 1, 2], 1.0 / K[:, 0, 0], 1.0 / K[:, 1, 1]])  # (4, C)
        # Per camera (C,), or one float where every camera shares it: cx, cy, 1/fx, 1/fy and the 8 distortion terms
        self._k = [_shared(row) for row in k]
        self._dist = [_shared(row) for row in d.T]
        self._used = [bool(np.any(row)) for row in d.T]
        self._grid_k = self._gathered(self._k, None)
        self._grid_terms = self._terms(None)
        # A rig without distortion: `Camera.undistort`'s own arithmetic, (u − c) / f per camera (C, 2).
        self._pinhole = not self._grid_terms.any and not self._via_cv2
        self._c_px = K[:, :2, 2].copy()
        self._f_px = np.stack([K[:, 0, 0], K[:, 1, 1]], axis=1)
        self._min_iter = max(1, self._iterations_at_border() - 1)

    def _iterations_at_border(self) -> int:
        """Newton iterations that the border of every camera's image needs (where distortion is largest)."""
        edge = np.linspace(0.0, 1.0, 17)
        zero, one = np.zeros(17), np.ones(17)
        border = np.concatenate([np.c_[edge, zero], np.c_[edge, one], np.c_[zero, edge], np.c_[one, edge]])
        size = np.array([cam.image_size for cam in self.cameras], dtype=np.float64) - 1.0  # (C, 2)
        uv = border[None] * size[:, None]  # (C, 68, 2)
        cx, cy, ifx, ify = self._grid_k
        xd = (uv[..., 0] - cx) * ifx
        yd = (uv[..., 1] - cy) * ify
        its = self._solve(xd, yd, self._grid_terms, 1, np.empty((2, *xd.shape)))
        return 1 if its is None else its

    @staticmethod
    def _gathered(values: Sequence[Coef], cam: NDArray[np.int64] | None) -> list[Coef]:
        """Per-camera `values` shaped for a (C, N) grid (`cam` None) or gathered per point of camera `cam` (M,)."""
        if cam is None:
            return [v if isinstance(v, float) else v[:, None] for v in values]
        return [v if isinstance(v, float) else v[cam] for v in values]

    def _terms(self, cam: NDArray[np.int64] | None) -> _DistortionTerms:
        return _DistortionTerms.build(self._gathered(self._dist, cam), self._used)

    def _newton_pays(self, n_points: int) -> bool:
        """Whether the vectorised Newton beats one cv2 call per camera for `n_points` in all (cost models)."""
        t = self._grid_terms
        base, per_point = _NEWTON_US[t.tangential or t.rational]
        cv2_base, cv2_per_point = _CV2_US
        return (
            not t.any
            or base + per_point * n_points <= cv2_base * len(self.cameras) + cv2_per_point * n_points
        )

    def _solve(
        self, xd: FloatArray, yd: FloatArray, terms: _DistortionTerms, min_iter: int, out: FloatArray
    ) -> int | None:
        """Ideal normalised (x, y) of finite x_d, y_d into `out` (2, ...), testing convergence from iteration
        `min_iter` on. Returns the iterations taken, None if Newton did not converge."""
        if not terms.any:
            out[0], out[1] = xd, yd
            return 0
        if terms.tangential or terms.rational:
            return _undistort_general(xd, yd, terms, min_iter, out)
        return _undistort_radial(xd, yd, terms, min_iter, out)

    def _solve_compiled(self, xd: FloatArray, yd: FloatArray, cam: NDArray[np.int64]) -> FloatArray | None:
        """`_solve` by the compiled kernel: (2, M) of finite x_d, y_d (M,) of cameras `cam` (M,); None if
        Newton did not converge."""
        if not self._grid_terms.any:
            return np.stack([xd, yd])
        general = self._grid_terms.tangential or self._grid_terms.rational
        return kernels.undistort(xd, yd, cam, self._dist_c8, general, self._min_iter)

    def distorted_normalized(self, uv_px: FloatArray) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
        """(C, N, 2) distorted pixels → x_d, y_d (C, N) normalised, zero where unseen, and `seen` (C, N)."""
        cx, cy, ifx, ify = self._grid_k
        u, v = uv_px[..., 0], uv_px[..., 1]
        seen = np.isfinite(u + v)
        xd = u - cx
        xd *= ifx
        yd = v - cy
        yd *= ify
        if not seen.all():
            unseen = ~seen
            np.copyto(xd, 0.0, where=unseen)
            np.copyto(yd, 0.0, where=unseen)
        return xd, yd, seen

    def grid_normalized(
        self, uv_px: FloatArray, xd: FloatArray, yd: FloatArray, seen: NDArray[np.bool_], out: FloatArray
    ) -> None:
        """Ideal normalised x, y into `out` (2, C, N), zero where unseen, of the distorted pixels `uv_px`
        (C, N, 2) given their `distorted_normalized` x_d, y_d and `seen`."""
        if kernels.active():  # the compiled Newton (per point); the reference below
            cam = np.repeat(np.arange(len(self.cameras)), xd.shape[1])
            done = self._solve_compiled(xd.ravel(), yd.ravel(), cam)
            if done is not None:
                out[0], out[1] = done[0].reshape(xd.shape), done[1].reshape(xd.shape)
            its = None if done is None else 0
        else:
            its = (
                self._solve(xd, yd, self._grid_terms, self._min_iter, out)
                if self._newton_pays(xd.size)
                else None
            )
        for i in range(len(self.cameras)) if its is None else self._via_cv2:
            out[:, i] = self.cameras[i].undistort(uv_px[i]).T  # cv2 keeps NaN rows NaN
            np.copyto(out[:, i], 0.0, where=~seen[i])

    def grid(self, uv_px: FloatArray) -> FloatArray:
        """(C, N, 2) distorted pixels of the C cameras (NaN = unseen) → ideal normalised coordinates (C, N, 2),
        NaN where unseen."""
        uv = np.asarray(uv_px, dtype=np.float64)
        if uv.ndim != 3 or uv.shape[0] != len(self.cameras) or uv.shape[2] != 2:
            raise GeometryError(f"uv_px must have shape ({len(self.cameras)}, N, 2), got {uv.shape}")
        xd, yd, seen = self.distorted_normalized(uv)
        xy = np.empty((2, *xd.shape))
        self.grid_normalized(uv, xd, yd, seen, xy)
        out = np.stack([xy[0], xy[1]], axis=-1)
        out[~seen] = np.nan
        return out

    def normalized(self, uv_px: Sequence[FloatArray]) -> list[FloatArray]:
        """One (N_i, 2) array of distorted pixels per camera → their ideal normalised coordinates (N_i, 2): what
        `[cam.undistort(p) for cam, p in zip(cameras, uv_px)]` gives, in one pass (bit for bit on cameras
        without distortion, within 1e-6 px otherwise). NaN rows stay NaN."""
        if len(uv_px) != len(self.cameras):
            raise GeometryError(
                f"expected {len(self.cameras)} point arrays (one per camera), got {len(uv_px)}"
            )
        parts = [np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in uv_px]
        counts = [len(p) for p in parts]
        if self._pinhole:  # divides by f as `Camera.undistort` does (not × 1/f), so both give the same bits
            cam = np.repeat(np.arange(len(parts)), counts)
            ideal = (np.concatenate(parts) - self._c_px[cam]) / self._f_px[cam]
            return _pieces(ideal, counts)
        if not (kernels.active() or self._newton_pays(sum(counts))):
            return [c.undistort(p) for c, p in zip(self.cameras, parts, strict=True)]
        flat = np.concatenate(parts)  # (M, 2)
        cam = np.repeat(np.arange(len(parts)), counts)
        cx, cy, ifx, ify = self._gathered(self._k, cam)
        xd = flat[:, 0] - cx
        xd *= ifx
        yd = flat[:, 1] - cy
        yd *= ify
        seen = np.isfinite(xd + yd)
        all_seen = bool(seen.all())
        if not all_seen:
            np.copyto(xd, 0.0, where=~seen)
            np.copyto(yd, 0.0, where=~seen)
        if kernels.active():  # the compiled Newton (per point); the reference below
            done = self._solve_compiled(xd, yd, cam)
            if done is None:
                return [c.undistort(p) for c, p in zip(self.cameras, parts, strict=True)]
            out = np.ascontiguousarray(done.T)
        else:
            out = np.empty_like(flat)
            if self._solve(xd, yd, self._terms(cam), self._min_iter, out.T) is None:
                return [c.undistort(p) for c, p in zip(self.cameras, parts, strict=True)]
        if not all_seen:
            out[~seen] = np.nan
        pieces = _pieces(out, counts)
        for i in self._via_cv2:
            pieces[i] = self.cameras[i].undistort(parts[i])
        return pieces


def _pieces(flat: FloatArray, counts: list[int]) -> list[FloatArray]:
    """`flat` (M, ...) cut into consecutive views of `counts` rows each (`np.split` at their sums, faster)."""
    ends = list(itertools.accumulate(counts))
    return [flat[a:b] for a, b in zip([0, *ends[:-1]], ends, strict=True)]


@lru_cache(maxsize=8)
def _undistorter(cameras: tuple[Camera, ...]) -> Undistorter:
    return Undistorter(cameras)


def undistort_many(cameras: Sequence[Camera], uv_px: Sequence[FloatArray]) -> list[FloatArray]:
    """Undistort every camera's distorted pixels (N_i, 2) to ideal normalised coordinates (N_i, 2) in one
    vectorised pass; equals `[cam.undistort(p) for ...]` within 1e-6 px. The cameras' constants are cached for
    the last few camera tuples; hold an `Undistorter` to keep them explicitly."""
    return _undistorter(tuple(cameras)).normalized(uv_px)


class RigTriangulator:
    """Distorted pixels of a rig's cameras → world points: `Undistorter`, then `Triangulator` on the normalised
    coordinates (conditioned DLT, optionally one Gauss–Newton step); both built once, as a tracker holds them."""

    def __init__(self, cameras: Sequence[Camera]) -> None:
        self.undistorter = Undistorter(cameras)
        self.cameras = self.undistorter.cameras
        self.dlt = Triangulator(
            np.stack([cam.P for cam in self.cameras]), np.stack([cam.K for cam in self.cameras])
        )
        self.dlt._gn_constants()  # built now, not in the first call with refine=True

    def triangulate(self, uv_px: FloatArray, refine: bool = False) -> FloatArray:
        """`uv_px` (C, N, 2) distorted pixels, NaN where unseen (the layout of aniposelib's
        `CameraGroup.triangulate`) → points (N, 3) mm, NaN where fewer than two cameras see one. `refine`: one
        Gauss–Newton step on the reprojection error after the DLT."""
        uv = np.asarray(uv_px, dtype=np.float64)
        n_cams = len(self.cameras)
        if uv.ndim != 3 or uv.shape[0] != n_cams or uv.shape[2] != 2:
            raise GeometryError(f"uv_px must have shape ({n_cams}, N, 2), got {uv.shape}")
        xd, yd, seen = self.undistorter.distorted_normalized(uv)
        coef = np.empty((5, n_cams, uv.shape[1]))  # x², y², x, y, seen (x = y = 0 where unseen)
        self.undistorter.grid_normalized(uv, xd, yd, seen, coef[2:4])
        np.multiply(coef[2], coef[2], out=coef[0])
        np.multiply(coef[3], coef[3], out=coef[1])
        coef[4] = seen
        return self.dlt.solve(coef, refine)
