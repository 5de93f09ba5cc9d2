"""The fast triangulation path (`Triangulator`, `RigTriangulator`), its weighted Gauss–Newton step with the
covariance, the stacked projection with its Jacobian (`CameraStack`), the cross line of two rays and the
batched undistortion (`Undistorter`, `undistort_many`), checked against per-point references and OpenCV."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import least_squares

from mvcap.errors import GeometryError
from mvcap.geometry import (
    Camera,
    CameraStack,
    RigTriangulator,
    Triangulator,
    Undistorter,
    inv3,
    look_at,
    midpoint_two_rays,
    triangulate_dlt,
    undistort_many,
)

DIST_MODELS = {
    "none": [],
    "radial k1 k2": [-0.08, 0.02, 0.0, 0.0],
    "strong radial + tangential + k3": [-0.28, 0.05, 0.001, -0.0005, 0.02],
    "rational": [-0.2, 0.05, 0.001, 0.001, 0.01, 0.1, 0.01, 0.002],
    "thin prism": [0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.001, 0.0, 0.002, 0.0],
}


def _random_cameras(rng: np.random.Generator, n: int, dist: list[float] | None = None) -> list[Camera]:
    """`n` cameras on a 3–4 m sphere around the origin looking at it; own K, and own distortion unless given."""
    cams = []
    for i in range(n):
        direction = rng.normal(size=3)
        direction[2] = abs(direction[2]) + 0.3
        centre = direction / np.linalg.norm(direction) * rng.uniform(3000.0, 4000.0)
        R, t = look_at(centre, rng.normal(0.0, 100.0, 3), np.array([0.0, 0.0, 1.0]))
        f = rng.uniform(450.0, 900.0)
        K = np.array(
            [
                [f, 0.3, rng.uniform(350, 400)],
                [0.0, f * rng.uniform(0.98, 1.02), rng.uniform(220, 260)],
                [0, 0, 1],
            ]
        )
        d = (
            np.array(dist)
            if dist is not None
            else np.r_[rng.normal([-0.1, 0.03], 0.02), rng.normal(0, 1e-3, 2), 0.0]
        )
        cams.append(Camera(f"c{i}", i, (752, 480), K, d, R, t))
    return cams


def _reference_dlt(P: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Per point, the conditioned inhomogeneous DLT by least squares over its seen views (Hartley & Zisserman):
    world moved to the cameras' centroid and scaled to their median distance, rows divided by the focal length."""
    centres = np.array([-np.linalg.solve(p[:, :3], p[:, 3]) for p in P])
    c = centres.mean(axis=0)
    spread = np.median(np.linalg.norm(centres - c, axis=1))
    H = np.eye(4)
    H[:3, :3] *= spread
    H[:3, 3] = c
    out = np.full((uv.shape[0], 3), np.nan)
    for k in range(uv.shape[0]):
        rows = []
        for v in range(P.shape[0]):
            if np.all(np.isfinite(uv[k, v])):
                Pc = P[v] @ H
                focal = np.linalg.norm(P[v, 0, :3]) / np.linalg.norm(P[v, 2, :3])
                rows += [(uv[k, v, 0] * Pc[2] - Pc[0]) / focal, (uv[k, v, 1] * Pc[2] - Pc[1]) / focal]
        if len(rows) >= 4:
            A = np.array(rows)
            out[k] = c + spread * np.linalg.lstsq(A[:, :3], -A[:, 3], rcond=None)[0]
    return out


def _observe(cams: list[Camera], pts: np.ndarray, rng: np.random.Generator, noise_px: float) -> np.ndarray:
    """(C, N, 2) distorted pixels of `pts` with noise; about a third of the views and all but one view of the
    first ten points NaN (unseen)."""
    uv = np.stack([c.project(pts) for c in cams]) + rng.normal(0.0, noise_px, (len(cams), len(pts), 2))
    uv[rng.random(uv.shape[:2]) < 0.35] = np.nan
    uv[1:, :10] = np.nan  # points only one camera sees
    return uv


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_fast_dlt_equals_the_reference_dlt_on_random_rigs_with_unseen_views(seed: int) -> None:
    rng = np.random.default_rng(seed)
    cams = _random_cameras(rng, int(rng.integers(2, 13)))
    pts = rng.uniform(-800.0, 800.0, size=(300, 3))
    uv = _observe(cams, pts, rng, noise_px=0.5)
    ideal_px = np.stack([c.undistort_px(uv[i]) for i, c in enumerate(cams)], axis=1)  # (N, C, 2)
    normalised = np.stack([c.undistort(uv[i]) for i, c in enumerate(cams)], axis=1)
    P = np.stack([c.P for c in cams])
    K = np.stack([c.K for c in cams])
    ref = _reference_dlt(P, ideal_px)
    assert np.isnan(ref[:, 0]).any() and np.isfinite(ref[:, 0]).sum() > 100  # both kinds of point occur
    for got in (
        triangulate_dlt(P, ideal_px),
        Triangulator(P).triangulate(ideal_px),
        Triangulator(P, K).triangulate(normalised),
        RigTriangulator(cams).triangulate(uv),
    ):
        np.testing.assert_array_equal(np.isnan(got), np.isnan(ref))
        assert np.nanmax(np.abs(got - ref)) < 1e-6  # mm


def test_fast_dlt_recovers_exact_points_and_names_bad_shapes() -> None:
    rng = np.random.default_rng(7)
    cams = _random_cameras(rng, 6)
    pts = rng.uniform(-500.0, 500.0, size=(40, 3))
    uv = np.stack([c.project(pts) for c in cams])
    tri = RigTriangulator(cams)
    assert np.max(np.abs(tri.triangulate(uv) - pts)) < 1e-6
    assert np.max(np.abs(tri.triangulate(uv, refine=True) - pts)) < 1e-6
    with pytest.raises(GeometryError, match=r"uv_px must have shape \(6, N, 2\)"):
        tri.triangulate(uv[:5])
    with pytest.raises(GeometryError, match=r"projections must have shape \(V, 3, 4\)"):
        triangulate_dlt(np.zeros((3, 4)), np.zeros((1, 1, 2)))


def test_gauss_newton_step_lowers_the_reprojection_error() -> None:
    rng = np.random.default_rng(11)
    cams = _random_cameras(rng, 8)
    pts = rng.uniform(-800.0, 800.0, size=(2000, 3))
    uv = _observe(cams, pts, rng, noise_px=1.0)
    tri = RigTriangulator(cams)
    ideal_px = np.stack([c.undistort_px(uv[i]) for i, c in enumerate(cams)])  # (C, N, 2)

    def sq_error_px(X: np.ndarray) -> np.ndarray:
        """Per point, Σ over its views of the squared ideal-pixel reprojection error (what the step lowers)."""
        proj = np.stack([c.undistort_px(c.project(np.nan_to_num(X))) for c in cams])
        return np.nansum(np.sum((proj - ideal_px) ** 2, axis=2), axis=0)

    dlt, refined = tri.triangulate(uv), tri.triangulate(uv, refine=True)
    ok = np.isfinite(dlt[:, 0])
    np.testing.assert_array_equal(ok, np.isfinite(refined[:, 0]))
    before, after = sq_error_px(dlt)[ok], sq_error_px(refined)[ok]
    assert np.all(after <= before + 1e-9)
    assert after.sum() < 0.99 * before.sum()
    # and the points are closer to the truth on average (the geometric optimum, not the algebraic one)
    assert (
        np.linalg.norm(refined[ok] - pts[ok], axis=1).mean()
        < np.linalg.norm(dlt[ok] - pts[ok], axis=1).mean()
    )
    # one step lands next to the optimum that scipy's least_squares converges to
    to_opt_dlt, to_opt_refined = [], []
    for k in np.flatnonzero(ok)[:40]:
        views = [i for i in range(len(cams)) if np.isfinite(ideal_px[i, k, 0])]

        def residual_px(X: np.ndarray, k: int = k, views: list[int] = views) -> np.ndarray:
            h = [cams[i].P @ np.r_[X, 1.0] for i in views]
            return np.concatenate([p[:2] / p[2] - ideal_px[i, k] for p, i in zip(h, views, strict=True)])

        opt = least_squares(residual_px, dlt[k], xtol=1e-14, ftol=1e-14, gtol=1e-14).x
        to_opt_dlt.append(np.linalg.norm(dlt[k] - opt))
        to_opt_refined.append(np.linalg.norm(refined[k] - opt))
    assert np.median(to_opt_refined) < 0.01 * np.median(to_opt_dlt)
    assert max(to_opt_refined) < 0.1  # mm; the DLT is ~1 mm off with 1 px noise


def _image_grid(cam: Camera, n: int) -> np.ndarray:
    """`n`×`n` pixels over the whole image, corners included."""
    w, h = cam.image_size
    u, v = np.meshgrid(np.linspace(0, w - 1, n), np.linspace(0, h - 1, n))
    return np.c_[u.ravel(), v.ravel()]


def _max_px(a: np.ndarray, b: np.ndarray, cam: Camera) -> float:
    """Largest difference of two normalised-coordinate arrays, in pixels of `cam`."""
    return float(np.nanmax(np.abs(a - b) * np.diag(cam.K)[:2]))


@pytest.mark.parametrize("model", list(DIST_MODELS))
@pytest.mark.parametrize("n", [5, 60])  # 25 and 3600 pixels per camera: cv2 per camera and the Newton pass
def test_batched_undistortion_equals_opencv(model: str, n: int) -> None:
    rng = np.random.default_rng(3)
    cams = _random_cameras(rng, 4, DIST_MODELS[model])
    uv = [_image_grid(c, n) + rng.normal(0, 0.3, (n * n, 2)) for c in cams]
    uv[1][::7] = np.nan
    ref = [c.undistort(p) for c, p in zip(cams, uv, strict=True)]
    got = Undistorter(cams).normalized(uv)
    for c, r, g in zip(cams, ref, got, strict=True):
        np.testing.assert_array_equal(np.isnan(g), np.isnan(r))
        assert _max_px(g, r, c) <= 1e-6
    grid = Undistorter(cams).grid(np.stack(uv))
    for i, c in enumerate(cams):
        np.testing.assert_array_equal(np.isnan(grid[i]), np.isnan(ref[i]))
        assert _max_px(grid[i], ref[i], c) <= 1e-6


def test_undistort_many_mixes_models_and_point_counts() -> None:
    """Cameras of one rig with different models and ragged point lists, as a tracker's blob lists are."""
    rng = np.random.default_rng(4)
    cams = [_random_cameras(rng, 1, d)[0] for d in DIST_MODELS.values()]
    cams += _random_cameras(rng, 3)  # per-camera k1 k2 p1 p2
    uv = [_image_grid(c, int(rng.integers(1, 40))) for c in cams]
    uv[2] = np.zeros((0, 2))
    for got_all in (undistort_many(cams, uv), undistort_many(cams, [p * 1.0 for p in uv])):
        for c, p, g in zip(cams, uv, got_all, strict=True):
            assert g.shape == p.shape
            if len(p):
                assert _max_px(g, c.undistort(p), c) <= 1e-6
    with pytest.raises(GeometryError, match="one per camera"):
        undistort_many(cams, uv[:-1])


def test_rig_triangulator_on_a_strongly_distorted_rig_with_points_nobody_sees() -> None:
    rng = np.random.default_rng(5)
    cams = _random_cameras(rng, 5, DIST_MODELS["strong radial + tangential + k3"])
    pts = rng.uniform(-600.0, 600.0, size=(3000, 3))
    uv = _observe(cams, pts, rng, noise_px=0.0)
    uv[:, :10] = np.nan  # points nobody sees
    ideal_px = np.stack([c.undistort_px(uv[i]) for i, c in enumerate(cams)], axis=1)
    ref = triangulate_dlt(np.stack([c.P for c in cams]), ideal_px)
    got = RigTriangulator(cams).triangulate(uv)
    assert np.isnan(got[:10]).all()
    np.testing.assert_array_equal(np.isnan(got), np.isnan(ref))
    assert np.nanmax(np.abs(got - ref)) < 1e-6
    seen2 = np.isfinite(ref[:, 0])
    assert np.max(np.abs(got[seen2] - pts[seen2])) < 1e-6  # noise-free: the points themselves


def test_camera_stack_projects_like_each_camera_with_the_jacobian_of_finite_differences() -> None:
    rng = np.random.default_rng(21)
    cams = _random_cameras(rng, 5, dist=[])
    stack = CameraStack.of(cams)
    X = rng.uniform(-400.0, 400.0, size=(30, 3))
    uv, J, z = stack.project(X)  # (C, K, 2), (C, K, 2, 3), (C, K)
    for c, cam in enumerate(cams):
        K0 = cam.K.copy()
        K0[0, 1] = 0.0  # the stack, like `Camera.P`, ignores skew
        ref = Camera(cam.name, cam.id, cam.image_size, K0, cam.dist, cam.R, cam.t_mm)
        np.testing.assert_allclose(uv[c], ref.project(X), atol=1e-9)
        np.testing.assert_allclose(z[c], cam.depth_mm(X), atol=1e-9)
    h = 1e-4
    for i in range(3):
        dX = np.zeros(3)
        dX[i] = h
        numeric = (stack.project(X + dX)[0] - stack.project(X - dX)[0]) / (2 * h)
        np.testing.assert_allclose(J[..., i], numeric, atol=1e-6)


def test_inv3_inverts_like_lapack() -> None:
    M = np.random.default_rng(22).normal(size=(50, 3, 3)) + 3.0 * np.eye(3)
    np.testing.assert_allclose(inv3(M), np.linalg.inv(M), atol=1e-12)


def test_weighted_gauss_newton_step_and_covariance() -> None:
    """Equal weights: the point of `solve(refine=True)` and the covariance (Σ w JᵀJ)⁻¹ of the stack's
    Jacobians at the DLT point; a view weighted down pulls the point less."""
    rng = np.random.default_rng(23)
    cams = _random_cameras(rng, 6, dist=[])
    stack = CameraStack.of(cams)
    tri = stack.triangulator
    pts = rng.uniform(-400.0, 400.0, size=(40, 3))
    uv, _, _ = stack.project_kc(pts, jacobian=False)  # (K, C, 2)
    uv = uv + rng.normal(0.0, 0.5, uv.shape)
    uv[::4, :3] = np.nan  # some points seen by three views only
    seen = np.isfinite(uv[..., 0])
    coef = tri.coefficients(uv)
    w = np.where(seen, 4.0, 0.0)  # σ = 0.5 px
    X, cov = tri.solve_weighted(coef, w)
    np.testing.assert_allclose(X, tri.solve(coef, refine=True), atol=1e-9)
    X0 = tri.solve(coef)
    _, JT, _ = stack.project_kc(X0, jacobian=True)  # (K, 3, 2C)
    Jw = JT * np.repeat(w, 2, axis=1)[:, None, :]
    np.testing.assert_allclose(cov, np.linalg.inv(Jw @ JT.transpose(0, 2, 1)), rtol=1e-6, atol=1e-12)
    bad = uv.copy()
    bad[:, 5] += 20.0  # camera 5 sees every point 20 px off
    coef_bad = tri.coefficients(bad)
    even, _ = tri.solve_weighted(coef_bad, w)
    w_low = w.copy()
    w_low[:, 5] = 0.01
    low, _ = tri.solve_weighted(coef_bad, w_low)
    assert np.median(np.linalg.norm(low - pts, axis=1)) < 0.2 * np.median(np.linalg.norm(even - pts, axis=1))
    none, _ = tri.solve_weighted(tri.coefficients(np.full((1, 6, 2), np.nan)), np.zeros((1, 6)))
    assert np.isnan(none).all()


def test_cross_line_of_rays_of_any_length_and_per_pair_origins() -> None:
    """Midpoint and gap of two skew lines; s, t are the feet's distances along unit rays; directions of any
    length give the same point; near-parallel rays give NaN."""
    o1, o2 = np.array([0.0, 0.0, 0.0]), np.array([100.0, 0.0, 10.0])
    d1 = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [1.0, 1e-9, 0.0]])
    d2 = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    cross = midpoint_two_rays(o1, d1, o2, d2)
    np.testing.assert_allclose(cross.points_mm[0], [50.0, 0.0, 10.0])
    np.testing.assert_allclose(cross.gap_mm[0], 100.0)
    np.testing.assert_allclose([cross.s[0], cross.t[0]], [10.0, 0.0])
    np.testing.assert_allclose(cross.points_mm[1], [100.0, 0.0, 0.0])  # they meet
    np.testing.assert_allclose([cross.gap_mm[1], cross.s[1], cross.t[1]], [0.0, 100.0, -10.0], atol=1e-12)
    assert np.isnan(cross.points_mm[2]).all() and np.isnan(cross.gap_mm[2])
    scaled = midpoint_two_rays(np.tile(o1, (3, 1)), 7.0 * d1, np.tile(o2, (3, 1)), 0.1 * d2)
    np.testing.assert_allclose(scaled.points_mm[:2], cross.points_mm[:2])
    np.testing.assert_allclose(scaled.gap_mm[:2], cross.gap_mm[:2])
