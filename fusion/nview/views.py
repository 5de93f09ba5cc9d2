"""Step 4 of `nview`: N-view triangulation of points from their assigned blobs, with outlier rejection.

Owns `Views` (a batch of triangulated points: position, views used, reprojection errors, covariance) and the
functions that build and judge them. The DLT, its Gauss–Newton step and the covariance are
`mvcap.geometry.Triangulator.solve_weighted`; the reprojection is `mvcap.geometry.CameraStack`. Not here:
which blob is a view of which marker (`fusion.nview.gating`), the filter.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fusion.nview.common import BIG, BoolArray, FloatArray, IntArray
from mvcap import kernels
from mvcap.geometry import CameraStack


@dataclass
class Views:
    """A batch of K points triangulated from their views: X (K, 3), used (K, C), err (K, C) px, cov (K, 3, 3)."""

    X: FloatArray
    used: BoolArray
    err: FloatArray
    cov: FloatArray

    @property
    def n_views(self) -> IntArray:
        return np.asarray(self.used.sum(axis=1), dtype=np.int64)


_RIDGE_PER_MM2 = 1e-9  # added to Σ w JᵀJ: a point's covariance stays finite along a direction no view fixes


def solve_points(cams: CameraStack, uv: FloatArray, used: BoolArray, w: FloatArray) -> Views:
    """DLT on the used views of each point, then one weighted Gauss–Newton step; covariance (Σ w Jᵀ J)⁻¹.

    `w` (K, C) are the views' inverse variances, 1/px² (a merged blob's centroid weighs less)."""
    tri = cams.triangulator
    coef = tri.coefficients(np.where(used[..., None], uv, np.nan))
    X, cov = tri.solve_weighted(coef, np.where(used, w, 0.0), _RIDGE_PER_MM2)
    proj, _, _ = cams.project_kc(X, jacobian=False)
    d = proj - uv
    err = np.where(used, np.sqrt(d[..., 0] ** 2 + d[..., 1] ** 2), np.nan)
    return Views(X, used.copy(), err, cov)


def triangulate_views(
    cams: CameraStack,
    uv: FloatArray,
    used: BoolArray,
    w: FloatArray,
    thr_px: FloatArray,
    min_keep: int,
    prior: tuple[FloatArray, FloatArray] | None = None,
) -> Views:
    """N-view triangulation with outlier rejection of points (K) seen in views uv (K, C, 2), `used` (K, C),
    weighted by the views' inverse variances `w` (K, C), 1/px².

    While a point has a view reprojecting beyond its threshold `thr_px` (K, C) and more than `min_keep` views
    remain, one view is dropped (§V: the wrong position is eliminated): the one reprojecting worst, or, given
    a `prior` (the predictions (K, 3) mm and their inverse covariances (K, 3, 3)), the one whose removal leaves
    the best fit, χ² = Σ w·err² of the views kept + the Mahalanobis d² of the point to the prior (an outlier
    pulls the fit of all views towards itself, so the worst reprojection may be a right view, and of three
    views any two agree: the outlier's pair then triangulates tens of mm off in depth). A point whose views
    still disagree keeps them; the caller rejects it by `consistent`.
    """
    if prior is None and kernels.active():  # the compiled kernel; the code below is its reference
        proj = (cams.A01, cams.t01, cams.A2, cams.t2, cams.f2, cams.c2)
        const = cams.triangulator.views_constants(_RIDGE_PER_MM2)
        return Views(*kernels.triangulate_views(uv, used, (w, thr_px), min_keep, const, proj))
    used = used & np.isfinite(uv[..., 0]) & np.isfinite(uv[..., 1])
    res = solve_points(cams, uv, used, w)
    for _ in range(uv.shape[1]):
        ratio = np.where(res.used, res.err / thr_px, -1.0)
        redo = (np.fmax.reduce(ratio, axis=1) > 1.0) & (res.n_views > min_keep)
        if not redo.any():
            break
        rows = np.flatnonzero(redo)
        if prior is None:  # the view reprojecting worst
            worst = np.nanargmax(ratio[rows], axis=1)
            res.used[rows, worst] = False
            sub = solve_points(cams, uv[rows], res.used[rows], w[rows])
        else:
            sub = _drop_best(cams, uv[rows], res.used[rows], w[rows], (prior[0][rows], prior[1][rows]))
        put_views(res, rows, sub)
    return res


def _drop_best(
    cams: CameraStack,
    uv: FloatArray,
    used: BoolArray,
    w: FloatArray,
    prior: tuple[FloatArray, FloatArray],
) -> Views:
    """Points (R) re-solved without one of their used views each: the view whose removal leaves the least
    χ² = Σ w·err² + d² to the prior, every removal tried (leave-one-out, in one batch)."""
    r, c = np.nonzero(used)  # every (point, view) that may go, by point
    keep = used[r].copy()
    keep[np.arange(r.size), c] = False
    sub = solve_points(cams, uv[r], keep, w[r])
    dx = sub.X - prior[0][r]
    chi2 = np.where(keep, w[r] * sub.err**2, 0.0).sum(axis=1) + np.einsum("ki,kij,kj->k", dx, prior[1][r], dx)
    chi2 = np.where(np.isfinite(chi2), chi2, np.inf)
    order = np.lexsort((chi2, r))  # by point, least χ² first (ties: the lower camera, as `nonzero` lists)
    first = order[np.r_[True, r[order][1:] != r[order][:-1]]]
    return take_views(sub, first)


def worst_ratio(res: Views, thr_px: FloatArray) -> FloatArray:
    """Largest reprojection error / threshold over each point's used views (K,); NaN error counts as bad."""
    worst = np.where(res.used, res.err / thr_px, -1.0).max(axis=1)  # NaN where a used view's error is NaN
    worst[np.isnan(worst)] = BIG
    return np.asarray(worst, dtype=np.float64)


def consistent(res: Views, thr_px: FloatArray, min_views: int) -> BoolArray:
    """Points (K,) with ≥ `min_views` views that all reproject within their thresholds `thr_px` (K, C)."""
    return np.asarray(
        (res.n_views >= min_views) & (worst_ratio(res, thr_px) <= 1.0) & np.isfinite(res.X[:, 0]),
        dtype=np.bool_,
    )


def summarize(
    res: Views, thr_px: FloatArray, min_views: int
) -> tuple[BoolArray, IntArray, FloatArray, IntArray]:
    """Of every point (K,): `consistent`, its views used, `rms_residual` px and `camera_mask`, in one pass."""
    if kernels.active():  # the compiled pass; the code below is its reference
        return kernels.views_summary(res.used, res.err, res.X, thr_px, min_views)
    return consistent(res, thr_px, min_views), res.n_views, rms_residual(res), camera_mask(res.used)


def rms_residual(res: Views) -> FloatArray:
    """RMS reprojection error of each point's used views (K,), px; NaN where none is finite."""
    e = np.where(res.used & np.isfinite(res.err), res.err, 0.0)
    k = np.count_nonzero(res.used & np.isfinite(res.err), axis=1)
    return np.asarray(
        np.where(k > 0, np.sqrt((e * e).sum(axis=1) / np.maximum(k, 1)), np.nan), dtype=np.float64
    )


def camera_mask(used: BoolArray) -> IntArray:
    """Bit mask (K,) of the cameras used by each point: bit c set when camera c's view was used."""
    bits = np.left_shift(np.int64(1), np.arange(used.shape[1], dtype=np.int64))
    return np.asarray((used.astype(np.int64) * bits).sum(axis=1), dtype=np.int64)


def no_views(n_cam: int) -> Views:
    return Views(np.zeros((0, 3)), np.zeros((0, n_cam), bool), np.zeros((0, n_cam)), np.zeros((0, 3, 3)))


def take_views(v: Views, mask: BoolArray | IntArray) -> Views:
    return Views(v.X[mask], v.used[mask], v.err[mask], v.cov[mask])


def put_views(dst: Views, rows: IntArray, src: Views, sel: IntArray | slice = slice(None)) -> None:
    """Rows `rows` of `dst` replaced by the points `sel` of `src`, in place."""
    dst.X[rows], dst.used[rows], dst.err[rows], dst.cov[rows] = (
        src.X[sel],
        src.used[sel],
        src.err[sel],
        src.cov[sel],
    )
