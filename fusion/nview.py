"""The `nview` fusion mode: N-view triangulation, outlier rejection, a covariance Kalman filter, global assignment.

Owns `NViewFusion` and `NViewConfig`. It answers the paper's own future work (§V: detect and eliminate wrong
positions when subsystems disagree; weigh by the cameras' viewpoint) by fusing at the level of the 2D blobs of
every camera instead of averaging binocular 3D points (Eq. 11). Per frame set:

1. Predict every marker with a constant-velocity Kalman filter, (n, 6) states and (n, 6, 6) covariances
   (the paper's Step 1 / Eq. 2 with a real covariance instead of the α-β error of Eq. 3).
2. Project each tracked marker into every camera with its 2×2 image covariance S = J P Jᵀ + σ².
3. Per camera, assign blobs to markers by the Hungarian method on the negative log-likelihood d² + ln|S|,
   gated by the Mahalanobis distance d² (the principled ε1 of Step 5).
4. Triangulate each marker from all its assigned views at once (batched DLT, one Gauss–Newton step), then drop
   the worst view while its reprojection error exceeds its threshold (k·σ of the blob, within
   [`reproj_min_px`, `reproj_px`]); a marker left with < `min_views` views
   consistent is not measured this frame (the "wrong position" of §V is eliminated, not averaged in).
5. Update the filter with the triangulated point and its covariance from the viewing geometry,
   R = σ² (Σ_c J_cᵀ J_c)⁻¹ (§V's viewpoint factor: two cameras at a narrow angle weigh less along the depth).
6. Acquire from the blobs no marker explained: pairwise ray intersections of blobs in different cameras, kept
   only when blobs in ≥ `acquire_views` cameras support them (a wrong epipolar match rarely reprojects onto a
   blob in a third camera), de-duplicated by blob (each blob in one candidate), then assigned to the coasting
   or lost markers by the Hungarian method on the 3D Mahalanobis distance to their prediction, whose covariance
   grew while coasting (the principled ε2 of Step 6), plus the marker-set cost: a lost marker's *rigid
   partners* (pairs whose distance hardly varies, learnt online) must be at their usual distances from the
   candidate. A lost marker is predicted by the rigid motion (Kabsch) of its partners since it was last seen.
   IDs are reserved (n known, never more than n tracks): a confirmed new candidate takes a plausible lost ID
   before a never-used one.
7. Feed back (Step 9) to each subsystem the global ID of every local track whose blobs a marker used, and
   `GHOST_ID` for a local track whose two blobs belong to two different markers (a wrong stereo match). Only
   for a caller that passes local tracks: nothing of the result depends on them, so the mode declares
   `uses_local_tracks = False` and `fusion.tracker.Tracker` runs no subsystems for it (`local=[]`, no feedback).

Pixels here are ideal (undistorted) pixels of each camera's K; `fusion.tracker` hands the mode every camera's
blobs and their undistorted normalised coordinates (`uses_blobs = True`). Everything is vectorised over markers,
cameras and blobs; only the de-duplication of new candidates loops, over candidates, when markers appear.

The cost of a frame set grows about linearly with the markers n and the cameras C: beyond a few markers, blobs
are gated by a sorted search instead of against every marker (`_gate_px`, `_nearest_blob`), acquisition's ray
pairs are pruned by the epipolar constraint (`_epipolar_pairs`), markers measured together share one snapshot;
the results are the same as by the all-pairs way. The one O(n²) part left is the Welford update of the rigid-pair
statistics, n(n − 1)/2 pairs in a few passes over packed arrays.

Not here: the binocular subsystems (`fusion.subsystem`), the paper's α-β filter (`fusion.filter`), scoring.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property, lru_cache
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment

from fusion.modes import register_configured_mode
from fusion.subsystem import GHOST_ID
from mvcap.errors import ConfigError
from mvcap.geometry import Rig, triangulate_dlt
from mvcap.messages import Blobs2D, Feedback, FusedFrame, LocalTracks, MarkerClass

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

_INF = np.inf
_BIG = 1e12
_SUBSYSTEM, _NEW, _PREDICTED = int(MarkerClass.SUBSYSTEM), int(MarkerClass.NEW), int(MarkerClass.PREDICTED)


@dataclass(frozen=True)
class NViewConfig:
    """Noise models and gates of the nview mode (ideal pixels, mm, s)."""

    blob_sigma_px: float = 0.5  # centroid noise of one blob (1σ) at the start; then estimated from residuals
    adapt_sigma: bool = True  # estimate the blob noise online from the reprojection residuals
    min_sigma_px: float = 0.02
    merged_sigma_px: float = (
        1.0  # centroid noise of a blob the detector flagged merged (two markers touching)
    )
    gate_floor_px: float = 1.0  # added to the 2D gate's σ: calibration error, blob shape
    gate_chi2: float = 16.0  # 2D Mahalanobis gate (2 dof; 16 ≈ 4σ)
    max_gate_px: float = 30.0  # hard cap of the 2D gate radius
    reproj_px: float = 3.0  # a view reprojecting farther than this from its blob is an outlier, whatever σ
    reproj_min_px: float = 0.5  # ... and one within this never is
    reproj_k_sigma: float = 5.0  # between the two: an outlier beyond k·σ of its blob
    min_views: int = 2  # consistent views a tracked marker needs to be measured
    acquire_views: int = 3  # consistent views a new identity needs (ghost rejection)
    pair_gap_mm: float = 8.0  # acquisition: largest gap between the rays of two blobs
    pair2_ratio: float = 0.5  # a two-view candidate (it may only take back a coasting marker) must reproject
    # within this share of its threshold
    min_ray_angle_deg: float = 3.0  # acquisition: rays closer to parallel triangulate badly
    accel_sigma_mm_s2: float = 20000.0  # process noise: white acceleration of the constant-velocity model
    init_vel_sigma_mm_s: float = 1500.0  # velocity uncertainty of a newly acquired marker
    calib_sigma_mm: float = 0.3  # floor of the measurement covariance (calibration error)
    max_predict_s: float = 0.1  # a marker not measured is output as its prediction this long, then lost
    reacquire_chi2: float = 16.0  # 3D Mahalanobis gate (3 dof) to take a coasting or lost marker back
    max_lost_sigma_mm: float = 250.0  # cap of a lost marker's position σ
    min_separation_mm: float = 0.0  # two markers' centres are never closer (0 = the marker diameter)
    min_depth_mm: float = 50.0  # points must be in front of a camera to count in it
    confirm_frames: int = (
        2  # frames in a row a candidate seen in ≥ `acquire_views` cameras needs for a new ID
    )
    confirm_frames_2view: int = 10  # ... and one seen in only two (0 = two views never make a new ID)
    max_speed_mm_s: float = 10000.0  # a tentative marker moves at most this fast between frames
    anchors: int = 3  # a lost marker follows this many rigid partners (or nearest markers) (0 = stays put)
    rigid_min_frames: int = 20  # frames both measured before a pair's distance statistics count
    rigid_std_mm: float = 12.0  # a pair whose distance varies less than this is rigid (same body segment)
    rigid_floor_mm: float = 6.0  # added to a rigid pair's distance σ (noise, skin motion)
    rigid_z2_cap: float = 25.0  # a partner's share of the re-identification cost is at most this (robust)
    ambiguity_margin: float = 0.0  # a re-identification whose runner-up costs < this more waits (0 = off) ...
    defer_frames: int = 6  # ... for at most this many frames in a row (the point is not output meanwhile)
    rigid_vouch: int = 2  # rigid partners a two-view candidate needs to take a lost marker back (0 = never)
    vouch_frames: int = 1  # ... seen this many frames in a row (a ghost pair rarely persists)
    rigid_widen: float = 4.0  # a measured rigid partner widens the re-identification gate by this factor
    rigid_check_track: bool = True  # a coasting marker's measurement must pass the marker-set test too
    rigid_missing_cost: float = 9.0  # re-identification cost of each of the `anchors` partners not measured


@dataclass(frozen=True)
class _Cams:
    """Camera constants stacked for broadcasting: R (C, 3, 3), t (C, 3), f and c (C, 2), P (C, 3, 4), centres.

    For the projections, in the flat layout of the 2C image rows (camera c, then u or v): `A01` (3, 2C) the
    first two rows of every R as columns, `R2` (3, 2C) the third row for each of them, `A2` (3, C) the third
    rows, `t01` (2C,) and `t2` (C,) the translations, `f2` and `c2` (2C,) the focal lengths and centres."""

    R: FloatArray
    t: FloatArray
    f: FloatArray
    c: FloatArray
    P: FloatArray
    centers: FloatArray
    A01: FloatArray
    R2: FloatArray
    A2: FloatArray
    t01: FloatArray
    t2: FloatArray
    f2: FloatArray
    c2: FloatArray

    @classmethod
    def of(cls, rig: Rig) -> _Cams:
        cams = rig.cameras
        R = np.stack([c.R for c in cams])
        t = np.stack([c.t_mm for c in cams])
        f = np.array([[c.K[0, 0], c.K[1, 1]] for c in cams])
        c = np.array([[c.K[0, 2], c.K[1, 2]] for c in cams])
        return cls(
            R=R,
            t=t,
            f=f,
            c=c,
            P=np.stack([c.P for c in cams]),
            centers=np.stack([c.center_mm for c in cams]),
            A01=np.ascontiguousarray(R[:, :2, :].reshape(-1, 3).T),
            R2=np.ascontiguousarray(np.repeat(R[:, 2, :], 2, axis=0).T),
            A2=np.ascontiguousarray(R[:, 2, :].T),
            t01=t[:, :2].ravel(),
            t2=t[:, 2].copy(),
            f2=f.ravel(),
            c2=c.ravel(),
        )

    @cached_property
    def baselines(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Per camera pair a < b (in `_pairs_of(C)` order): unit vectors u and v (P, 3) that make an orthonormal
        frame with the baseline from a to b, and 1 / the baseline's length (P,), 1/mm (inf where 0)."""
        a, b = _pairs_of(len(self.centers))
        e = self.centers[b] - self.centers[a]
        length = _norm3(e)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv_len = 1.0 / length
            e = e * inv_len[:, None]
        e = np.where(np.isfinite(e), e, 0.0)
        helper = _EYE3[np.argmin(np.abs(e), axis=1)]  # the axis least along the baseline
        u = np.cross(e, helper)
        u /= np.maximum(_norm3(u), 1e-300)[:, None]
        return u, np.cross(e, u), inv_len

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


def _assign_sparse(
    cam: IntArray, row: IntArray, col: IntArray, cost: FloatArray, n_cam: int, n_row: int, n_col: int
) -> IntArray:
    """Gated assignment per camera of the gated pairs (E,) (camera, marker row, blob col, cost), in (row,
    camera, col) order. → blob index per (row, camera) (n_row, n_cam), -1 = none.

    A marker with one gated blob that no other marker gates takes it directly; only the conflicting rows of a
    camera go through the Hungarian method (an exact decomposition: those rows share no blob with the others).
    """
    out = np.full((n_row, n_cam), -1, dtype=np.int64)
    if cam.size == 0:
        return out
    row_key, col_key = row * n_cam + cam, cam * n_col + col
    row_deg = np.bincount(row_key, minlength=n_cam * n_row)
    col_deg = np.bincount(col_key, minlength=n_cam * n_col)
    simple = (row_deg[row_key] == 1) & (col_deg[col_key] == 1)
    out[row[simple], cam[simple]] = col[simple]
    hard = np.flatnonzero(~simple)
    if hard.size == 0:
        return out
    hard = hard[np.argsort(cam[hard], kind="stable")]  # by camera, each in (row, col) order
    for e in np.split(hard, np.flatnonzero(np.diff(cam[hard])) + 1):  # one camera's conflicting rows
        re, ce = row[e], col[e]  # rows ascending
        if re[0] == re[-1] or (ce == ce[0]).all():  # one row or one blob (the usual: 2 markers, 1 blob)
            best = e[np.argmin(cost[e])]  # what the Hungarian method picks, ties to the first
            out[row[best], cam[best]] = col[best]
            continue
        rows, cols = np.unique(re), np.unique(ce)
        sub = np.full((rows.size, cols.size), _BIG)
        sub[np.searchsorted(rows, re), np.searchsorted(cols, ce)] = cost[e]
        r, c = linear_sum_assignment(sub)
        ok = sub[r, c] < _BIG
        out[rows[r[ok]], cam[e[0]]] = cols[c[ok]]
    return out


@dataclass
class _Views:
    """A batch of K points triangulated from their views: X (K, 3), used (K, C), err (K, C) px, cov (K, 3, 3)."""

    X: FloatArray
    used: BoolArray
    err: FloatArray
    cov: FloatArray

    @property
    def n_views(self) -> IntArray:
        return np.asarray(self.used.sum(axis=1), dtype=np.int64)


def _solve_points(cams: _Cams, uv: FloatArray, used: BoolArray, w: FloatArray) -> _Views:
    """DLT on the used views of each point, then one weighted Gauss–Newton step; covariance (Σ w Jᵀ J)⁻¹.

    `w` (K, C) are the views' inverse variances, 1/px² (a merged blob's centroid weighs less)."""
    k, n_cam = used.shape
    obs = np.where(used[..., None], uv, np.nan)
    X = triangulate_dlt(cams.P, obs)
    ok = np.isfinite(X[:, 0])
    Xz = np.where(ok[:, None], X, 0.0)
    proj, JT, _ = cams.project_kc(Xz, jacobian=True)  # (K, C, 2), (K, 3, 2C)
    used2 = np.repeat(used, 2, axis=1)  # (K, 2C) per image row
    r = np.where(used2, (uv - proj).reshape(k, 2 * n_cam), 0.0)[..., None]  # (K, 2C, 1)
    Jm = np.where(used2[:, None, :], JT, 0.0)  # (K, 3, 2C)
    JwT = Jm * np.repeat(w, 2, axis=1)[:, None, :]
    cov = _inv3(JwT @ Jm.transpose(0, 2, 1) + _EPS_H)  # (Σ w Jᵀ J)⁻¹ (K, 3, 3)
    X = Xz + (cov @ (JwT @ r))[..., 0]
    proj, _, _ = cams.project_kc(X, jacobian=False)
    d = proj - uv
    err = np.where(used, np.sqrt(d[..., 0] ** 2 + d[..., 1] ** 2), np.nan)
    X[~ok] = np.nan
    return _Views(X, used.copy(), err, cov)


_EYE3 = np.eye(3)
# The adjugate of a row-major 3×3 matrix h (9,): adj[k] = h[_A1[k]] h[_A2[k]] − h[_A3[k]] h[_A4[k]].
_A1, _A2 = np.array([4, 2, 1, 5, 0, 2, 3, 1, 0]), np.array([8, 7, 5, 6, 8, 3, 7, 6, 4])
_A3, _A4 = np.array([5, 1, 2, 3, 2, 0, 4, 0, 1]), np.array([7, 8, 4, 8, 6, 5, 6, 7, 3])


def _inv3(M: FloatArray) -> FloatArray:
    """Inverses of invertible 3×3 matrices (K, 3, 3) by the adjugate (faster than LAPACK at these sizes)."""
    h = M.reshape(-1, 9)
    adj = h[:, _A1] * h[:, _A2] - h[:, _A3] * h[:, _A4]
    det = h[:, 0] * adj[:, 0] + h[:, 1] * adj[:, 3] + h[:, 2] * adj[:, 6]
    return np.asarray((adj / det[:, None]).reshape(-1, 3, 3), dtype=np.float64)


_EPS_H = 1e-9 * _EYE3


def triangulate_views(
    cams: _Cams, uv: FloatArray, used: BoolArray, w: FloatArray, thr_px: FloatArray, min_keep: int
) -> _Views:
    """N-view triangulation with outlier rejection of points (K) seen in views uv (K, C, 2), `used` (K, C),
    weighted by the views' inverse variances `w` (K, C), 1/px².

    Drops the worst view of a point while its reprojection error exceeds its threshold `thr_px` (K, C) and more
    than `min_keep`
    views remain (§V: the wrong position is eliminated). A point whose views still disagree keeps them; the
    caller rejects it by `consistent`.
    """
    used = used & np.isfinite(uv[..., 0]) & np.isfinite(uv[..., 1])
    res = _solve_points(cams, uv, used, w)
    for _ in range(uv.shape[1]):
        ratio = np.where(res.used, res.err / thr_px, -1.0)
        redo = (np.fmax.reduce(ratio, axis=1) > 1.0) & (res.n_views > min_keep)
        if not redo.any():
            break
        rows = np.flatnonzero(redo)
        worst = np.nanargmax(ratio[rows], axis=1)
        res.used[rows, worst] = False
        sub = _solve_points(cams, uv[rows], res.used[rows], w[rows])
        res.X[rows], res.used[rows], res.err[rows], res.cov[rows] = sub.X, sub.used, sub.err, sub.cov
    return res


def worst_ratio(res: _Views, thr_px: FloatArray) -> FloatArray:
    """Largest reprojection error / threshold over each point's used views (K,); NaN error counts as bad."""
    worst = np.where(res.used, res.err / thr_px, -1.0).max(axis=1)  # NaN where a used view's error is NaN
    worst[np.isnan(worst)] = _BIG
    return np.asarray(worst, dtype=np.float64)


def consistent(res: _Views, thr_px: FloatArray, min_views: int) -> BoolArray:
    """Points (K,) with ≥ `min_views` views that all reproject within their thresholds `thr_px` (K, C)."""
    return np.asarray(
        (res.n_views >= min_views) & (worst_ratio(res, thr_px) <= 1.0) & np.isfinite(res.X[:, 0]),
        dtype=np.bool_,
    )


def _norm3(v: FloatArray) -> FloatArray:
    """Euclidean length over the last axis of (..., 3) vectors (no reduction over a 3-long axis)."""
    return np.asarray(np.sqrt(v[..., 0] ** 2 + v[..., 1] ** 2 + v[..., 2] ** 2), dtype=np.float64)


def _pair_candidates(
    cams: _Cams, cam_of: IntArray, xn: FloatArray, max_gap_mm: float, min_sin: float, min_depth_mm: float
) -> tuple[FloatArray, FloatArray, IntArray, IntArray]:
    """Ray intersections of every pair of free blobs (G) in different cameras (`cam_of` (G,) ascending), the
    pairs far from the epipolar plane skipped unless there are few (`_epipolar_pairs`): points, gaps, blob
    pairs, in (i, j) order."""
    d = (np.column_stack([xn, np.ones(len(xn))])[:, None, :] @ cams.R[cam_of])[:, 0]  # Rᵀ on rows: world
    d /= _norm3(d)[:, None]
    per_cam = np.bincount(cam_of)
    if (len(xn) ** 2 - int((per_cam**2).sum())) // 2 > _PAIR_LIMIT:
        i, j = _epipolar_pairs(cams, cam_of, d, per_cam, max_gap_mm)
    else:
        i, j = _pairs_of(len(xn))
        keep = cam_of[i] != cam_of[j]
        i, j = i[keep], j[keep]
    o1, o2, d1, d2 = cams.centers[cam_of[i]], cams.centers[cam_of[j]], d[i], d[j]
    w0 = o1 - o2
    b, dd, ee = _dot3(d1, d2), _dot3(d1, w0), _dot3(d2, w0)
    den = 1.0 - b * b
    ok = den > min_sin**2
    den = np.where(ok, den, 1.0)
    s, t = (b * ee - dd) / den, (ee - b * dd) / den
    p1, p2 = o1 + s[:, None] * d1, o2 + t[:, None] * d2
    gap = _norm3(p1 - p2)
    ok &= (gap <= max_gap_mm) & (s > min_depth_mm) & (t > min_depth_mm)
    return (p1[ok] + p2[ok]) / 2, gap[ok], i[ok], j[ok]


# Beyond this many ray pairs in different cameras, acquisition prunes them by the epipolar constraint.
_PAIR_LIMIT = 3_000
_S_MIN = 0.25  # rays within asin(0.25) ≈ 14° of a baseline are paired with every ray of the other camera
_WIDE = 0.7  # ... and so is a ray whose epipolar window would exceed |sin Δφ| ≤ 0.7


def _epipolar_pairs(
    cams: _Cams, cam_of: IntArray, d: FloatArray, per_cam: IntArray, max_gap_mm: float
) -> tuple[IntArray, IntArray]:
    """Pairs i < j (E,) of rays of unit directions d (G, 3) from cameras `cam_of` (G,) ascending (`per_cam`
    rays each) that may pass within `max_gap_mm` of each other: all of them, fewer than all pairs.

    Rays i, j of cameras a, b (baseline L e): gap = L |e·(dᵢ × dⱼ)| / |dᵢ × dⱼ| ≥ L sᵢ sⱼ |sin(φⱼ − φᵢ)|, with s
    and φ the length and angle of a ray's component ⊥ e (φ, mod π, names the ray's epipolar plane). So a ray i
    only meets rays j with |sin Δφ| ≤ κ / (sᵢ s_min), κ = gap / L, among those with sⱼ ≥ s_min: a window of
    φ read by binary search in the rays of b sorted by (camera pair, φ). Rays with sⱼ < s_min, and rays i
    whose window is wide, are paired with every ray of the other camera."""
    n_cam = len(cams.centers)
    count = np.zeros(n_cam, dtype=np.int64)
    count[: per_cam.size] = per_cam
    off = np.cumsum(count) - count
    ca, cb = _pairs_of(n_cam)
    pair = np.flatnonzero((count[ca] > 0) & (count[cb] > 0))  # camera pairs with rays on both sides
    ca, cb = ca[pair], cb[pair]
    ea, ra = _expand(off[ca], count[ca])  # side a: (entry → pair, ray)
    eb, rb = _expand(off[cb], count[cb])
    u, v, inv_len = cams.baselines
    sa, fa = _epipolar_angle(d[ra], u[pair[ea]], v[pair[ea]])
    sb, fb = _epipolar_angle(d[rb], u[pair[eb]], v[pair[eb]])
    kappa = (max_gap_mm * (1.0 + 1e-6) + 1e-6) * inv_len[pair[ea]]
    with np.errstate(divide="ignore", invalid="ignore"):
        bound = kappa / (sa * _S_MIN)
    wide = ~(bound < _WIDE)  # NaN and inf too
    # Windows: the narrow rays of a in the rays of b with s ≥ s_min, each of those at φ − π, φ and φ + π.
    span = 4.0 * np.pi + 4.0
    hay = np.flatnonzero(sb >= _S_MIN)
    keys = (eb[hay] * span + fb[hay] + (np.pi + 1.0))[None, :] + np.array([[-np.pi], [0.0], [np.pi]])
    order = np.argsort(keys, axis=None)
    keys = keys.ravel()[order]
    hay_ray = np.tile(rb[hay], 3)[order]
    q = np.flatnonzero(~wide)
    kq = ea[q] * span + fa[q] + (np.pi + 1.0)
    w = np.arcsin(bound[q]) * (1.0 + 1e-9) + 1e-9
    qo = np.argsort(kq)  # sorted needles search faster
    q, kq, w = q[qo], kq[qo], w[qo]
    start = np.searchsorted(keys, kq - w, side="left")
    n_hit = np.searchsorted(keys, kq + w, side="right") - start
    own, pos = _expand(start, n_hit)
    i_win, j_win = ra[q[own]], hay_ray[pos]
    # Wide rays of a with every ray of b; the rays of b near the baseline with every other ray of a.
    qw = np.flatnonzero(wide)
    own, j_wide = _expand(off[cb[ea[qw]]], count[cb[ea[qw]]])
    i_wide = ra[qw[own]]
    near = np.flatnonzero(sb < _S_MIN)
    first_a = np.cumsum(count[ca]) - count[ca]  # each pair's first entry on side a
    own, ent = _expand(first_a[eb[near]], count[ca[eb[near]]])
    keep = ~wide[ent]
    i_near, j_near = ra[ent[keep]], rb[near[own[keep]]]
    i = np.concatenate([i_win, i_wide, i_near])
    j = np.concatenate([j_win, j_wide, j_near])
    order = np.argsort(i * len(d) + j)
    return i[order], j[order]


def _epipolar_angle(d: FloatArray, u: FloatArray, v: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Length s (E,) and angle φ (E,) in [0, π] of the components of directions d (E, 3) in the planes (u, v)."""
    x, y = _dot3(d, u), _dot3(d, v)
    return np.sqrt(x * x + y * y), np.mod(np.arctan2(y, x), np.pi)


def _expand(start: IntArray, count: IntArray) -> tuple[IntArray, IntArray]:
    """Runs [start, start + count) (R,) laid end to end: owner run (E,) and position start + k (E,) of each."""
    total = int(count.sum())
    owner = np.repeat(np.arange(count.size), count)
    return owner, np.arange(total) + np.repeat(start - (np.cumsum(count) - count), count)


def _dot3(a: FloatArray, b: FloatArray) -> FloatArray:
    """Row-wise dot products of (G, 3) vectors."""
    return np.asarray(a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1] + a[:, 2] * b[:, 2], dtype=np.float64)


def _select_disjoint(blob_of: IntArray, score: FloatArray) -> IntArray:
    """Greedy set packing: candidates (K) by descending score, each blob (K, C) index, -1 = none, used once."""
    taken: set[tuple[int, int]] = set()
    keep: list[int] = []
    rows = blob_of.tolist()  # plain ints: the loop runs over candidates, not numpy scalars
    for k in np.argsort(-score, kind="stable").tolist():
        keys = [(c, b) for c, b in enumerate(rows[k]) if b >= 0]
        if taken.isdisjoint(keys):
            taken.update(keys)
            keep.append(k)
    return np.asarray(keep, dtype=np.int64)


@lru_cache(maxsize=64)
def _pairs_of(n: int) -> tuple[IntArray, IntArray]:
    """Index pairs i < j of n items (read-only; `np.triu_indices(n, 1)` once per n)."""
    i, j = np.triu_indices(n, 1)
    i.flags.writeable = j.flags.writeable = False
    return i, j


@lru_cache(maxsize=8)
def _pair_index(n: int) -> IntArray:
    """(n, n) position of pair (i, j) in the packed i < j order of `_pairs_of(n)`, symmetric; the diagonal
    points at the extra entry P = n(n−1)/2 (read-only)."""
    i, j = _pairs_of(n)
    idx = np.full((n, n), i.size, dtype=np.int64)
    idx[i, j] = idx[j, i] = np.arange(i.size)
    idx.flags.writeable = False
    return idx


# Beyond this many (query, camera, blob) distances a frame's gating sorts the blobs instead (`_near_pairs`).
_DENSE_LIMIT = 24_000


def _gate_px(uv: FloatArray, pred: FloatArray, lim: FloatArray) -> tuple[IntArray, FloatArray, FloatArray]:
    """Blobs uv (C, B, 2) within the squared pixel radius lim (T, C) (< 0: none) of predictions pred (T, C, 2):
    flat (T, C, B) indices (E,) ascending, and the offsets blob − prediction (E,), (E,) px.

    Every distance when T·C·B is small; else only blobs within each radius along u (`_near_pairs`): the same
    triples, found in O((T·C + B) log B + E)."""
    n_t, n_cam = lim.shape
    n_blob = uv.shape[1]
    if n_t * n_cam * n_blob <= _DENSE_LIMIT:
        rx = uv[None, :, :, 0] - pred[:, :, 0, None]  # (T, C, B)
        ry = uv[None, :, :, 1] - pred[:, :, 1, None]
        e = np.flatnonzero(rx * rx + ry * ry <= lim[:, :, None])
        return e, rx.ravel()[e], ry.ravel()[e]
    blob, bu, bv = _finite_blobs(uv, np.ones(uv.shape[:2], dtype=bool))
    pu, pv, lim_f = pred[..., 0].ravel(), pred[..., 1].ravel(), lim.ravel()
    tc = np.flatnonzero((lim_f >= 0.0) & np.isfinite(pu) & np.isfinite(pv))  # flat (T, C) of each query
    lim_q, pu, pv = lim_f[tc], pu[tc], pv[tc]
    q, k = _near_pairs(bu, blob // n_blob, tc % n_cam, pu, np.sqrt(lim_q))
    rx, ry = bu[k] - pu[q], bv[k] - pv[q]
    hit = rx * rx + ry * ry <= lim_q[q]
    e = tc[q[hit]] * n_blob + blob[k[hit]] % n_blob
    order = np.argsort(e)
    return e[order], rx[hit][order], ry[hit][order]


def _finite_blobs(uv: FloatArray, ok: BoolArray) -> tuple[IntArray, FloatArray, FloatArray]:
    """The blobs of uv (C, B, 2) where `ok` (C, B) and both coordinates are finite: flat (C, B) index (N,)
    ascending, u (N,) and v (N,) px."""
    u, v = uv[..., 0].ravel(), uv[..., 1].ravel()
    blob = np.flatnonzero(ok.ravel() & np.isfinite(u) & np.isfinite(v))
    return blob, u[blob], v[blob]


def _nearest_blob(
    uv: FloatArray, free: BoolArray, proj: FloatArray, valid: BoolArray, radius_px: float
) -> IntArray:
    """Nearest blob of uv (C, B, 2) where `free` (C, B) to each point's projection proj (K, C, 2) where `valid`
    (K, C), within `radius_px`: blob index (K, C), -1 = none; ties go to the lower index (as `np.argmin`).

    Every distance when K·C·B is small, else only the blobs `_near_pairs` finds within the radius along u."""
    k, n_cam = valid.shape
    n_blob = uv.shape[1]
    if k * n_cam * n_blob <= _DENSE_LIMIT:
        fuv = np.where(free[..., None], uv, np.nan)  # (C, B, 2)
        dx = proj[:, :, None, 0] - fuv[None, :, :, 0]  # (K, C, B)
        dy = proj[:, :, None, 1] - fuv[None, :, :, 1]
        dist = np.sqrt(dx * dx + dy * dy)
        dist[~np.isfinite(dist)] = _INF
        near = np.argmin(dist, axis=2)
        return np.asarray(np.where((dist.min(axis=2) <= radius_px) & valid, near, -1), dtype=np.int64)
    blob, bu, bv = _finite_blobs(uv, free)
    pu, pv = proj[..., 0].ravel(), proj[..., 1].ravel()
    kc = np.flatnonzero(valid.ravel() & np.isfinite(pu) & np.isfinite(pv))  # flat (K, C) of each query
    pu, pv = pu[kc], pv[kc]
    q, j = _near_pairs(bu, blob // n_blob, kc % n_cam, pu, np.full(kc.size, radius_px))
    dx, dy = pu[q] - bu[j], pv[q] - bv[j]
    dist = np.sqrt(dx * dx + dy * dy)
    hit = np.flatnonzero(dist <= radius_px)
    out = np.full(k * n_cam, -1, dtype=np.int64)
    if hit.size == 0:
        return out.reshape(k, n_cam)
    # By query, then blob (ascending with j): the first of a query's nearest is the lowest index among ties.
    hit = hit[np.argsort(q[hit] * blob.size + j[hit])]
    q, j, dist = q[hit], j[hit], dist[hit]
    start = np.flatnonzero(np.r_[True, q[1:] != q[:-1]])
    at_min = np.flatnonzero(
        dist == np.repeat(np.minimum.reduceat(dist, start), np.diff(np.r_[start, q.size]))
    )
    first = at_min[np.r_[True, q[at_min[1:]] != q[at_min[:-1]]]]
    out[kc[q[first]]] = blob[j[first]] % n_blob
    return out.reshape(k, n_cam)


def _near_pairs(
    bu: FloatArray, b_cam: IntArray, q_cam: IntArray, q_u: FloatArray, q_r: FloatArray
) -> tuple[IntArray, IntArray]:
    """Blobs of abscissae bu (N,) px in cameras b_cam (N,) within |Δu| ≤ q_r (Q,) of the queries q_u (Q,) in
    cameras q_cam (Q,) (all finite): pairs (query, blob) (E,), (E,), a few beyond the radius included.

    A sweep along u: the blobs sorted by (camera, u) once, the queries too, and each query's window read as one
    contiguous run by a binary search of sorted keys: O((N + Q) log N + E) instead of O(Q·N)."""
    if bu.size == 0 or q_cam.size == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    r = q_r * (1.0 + 1e-9) + 1e-6  # a margin for the rounding of the keys: the caller tests exactly
    r_max = float(r.max())
    lo, hi = float(bu.min()) - r_max - 1.0, float(bu.max()) + r_max + 1.0
    # Key = camera · width + u − origin; queries clipped to [lo, hi] (a clipped window still misses every blob,
    # as the query did) keep every window inside its own camera's span of keys.
    width, origin = hi - lo + 2.0 * r_max + 2.0, lo - r_max - 1.0
    kb = b_cam * width + (bu - origin)
    order = np.argsort(kb)
    kb = kb[order]
    kq = q_cam * width + (np.clip(q_u, lo, hi) - origin)
    qo = np.argsort(kq)  # sorted needles: the binary searches are much faster
    kq, r = kq[qo], r[qo]
    start = np.searchsorted(kb, kq - r, side="left")
    own, pos = _expand(start, np.searchsorted(kb, kq + r, side="right") - start)
    return qo[own], order[pos]


@dataclass
class _Frame:
    """One frame set's blobs in ideal pixels: uv (C, B, 2) padded with NaN, usable (C, B), merged (C, B).

    `blobs` are the messages themselves (their raw pixels key the feedback of Step 9)."""

    uv: FloatArray
    usable: BoolArray
    merged: BoolArray
    blobs: Sequence[Blobs2D]
    any_merged: bool

    @classmethod
    def build(cls, cams: _Cams, blobs: Sequence[Blobs2D], norm: Sequence[FloatArray]) -> _Frame:
        n_cam = len(norm)
        counts = np.array([len(x) for x in norm], dtype=np.int64)
        b_max = int(counts.max(initial=0))
        uv = np.full((n_cam, b_max, 2), np.nan)
        merged = np.zeros((n_cam, b_max), dtype=bool)
        if b_max:
            cam = np.repeat(np.arange(n_cam), counts)
            slot = np.arange(cam.size) - np.repeat(np.cumsum(counts) - counts, counts)
            uv[cam, slot] = np.concatenate(norm) * cams.f[cam] + cams.c[cam]
            # Blobs flagged merged stay usable, with less weight (`merged_sigma_px`): their centroid is biased.
            flags = [b.merged for b in blobs]
            if [f.size for f in flags] == counts.tolist():
                merged[cam, slot] = np.concatenate(flags)
            else:  # some camera sent no flags (or the wrong number): use those that fit
                for c, (f, k) in enumerate(zip(flags, counts.tolist(), strict=True)):
                    if k and f.size == k:
                        merged[c, :k] = f
        return cls(uv, np.isfinite(uv[..., 0]), merged, blobs, bool(merged.any()))

    def raw_px(self) -> FloatArray:
        """The blobs' raw (distorted) centroids (C, B, 2), NaN-padded like `uv`."""
        px = np.full(self.uv.shape, np.nan)
        for c, b in enumerate(self.blobs):
            xy = b.xy_px.reshape(-1, 2)
            px[c, : len(xy)] = xy
        return px


class NViewFusion:
    """N-view fusion centre for n = len(labels) markers known in advance."""

    name = "nview"
    uses_blobs = True
    uses_local_tracks = False  # fuses from the blobs alone; the local tracks only get feedback (Step 9)

    def __init__(
        self,
        rig: Rig,
        labels: Sequence[str],
        rate_hz: float,
        marker_diameter_mm: float = 25.0,
        config: NViewConfig | None = None,
    ) -> None:
        if not labels:
            raise ConfigError("nview fusion needs the marker set: at least one label (n known in advance)")
        if len(rig.cameras) < 2:
            raise ConfigError(f"nview fusion: rig {rig.name} needs at least two cameras")
        self.rig = rig
        self.labels = tuple(labels)
        self.n = len(self.labels)
        self.rate_hz = float(rate_hz)
        self.radius_mm = marker_diameter_mm / 2
        self.config = config or NViewConfig()
        self.cams = _Cams.of(rig)
        self._max_predict = max(1, round(self.config.max_predict_s * self.rate_hz))
        self._cam_index = np.arange(len(rig.cameras))[None, :]
        self.min_sep_mm = self.config.min_separation_mm or marker_diameter_mm
        self._calib_cov = self.config.calib_sigma_mm**2 * np.eye(3)  # floor of every measurement covariance
        self._min_sin = float(np.sin(np.radians(self.config.min_ray_angle_deg)))  # acquisition's ray angle
        self.reset()

    # -- state ------------------------------------------------------------------------------------------
    def reset(self) -> None:
        n = self.n
        self.x = np.zeros((n, 6))  # position mm, velocity mm/s
        self.P = np.tile(np.eye(6), (n, 1, 1))
        self.alive = np.zeros(n, dtype=bool)  # has a state (acquired at least once)
        self.since = np.zeros(n, dtype=np.int64)  # frames since the last measurement
        self.accel = np.zeros((n, 3))  # smoothed finite-difference acceleration, mm/s²
        self.views = np.zeros(n, dtype=np.int16)
        self.blob_of = np.full((n, len(self.rig.cameras)), -1, dtype=np.int64)
        self._last_frame: int | None = None
        self.sigma_px = self.config.blob_sigma_px  # current blob noise estimate (1σ)
        # Snapshots: all markers' positions (R, n, 3) mm and which were measured (R, n) when some were last
        # measured; `snap_of` (n,) is each marker's own snapshot (0: none, all unmeasured). Markers measured
        # together share one, so a frame writes O(n), not n × n; records no marker uses are dropped.
        self.snap_p = np.zeros((2 * n + 2, n, 3))
        self.snap_ok = np.zeros((2 * n + 2, n), dtype=bool)
        self.snap_of = np.zeros(n, dtype=np.int64)
        self._n_snap = 1
        self.last_p = np.zeros((n, 3))  # each marker's position when last measured, mm
        # Running statistics of every pair's distance while both are measured (the rigid marker set), packed:
        # pair (i, j), i < j, at `_pair_index(n)[i, j]` of (P + 1,), P = n(n − 1)/2; entry P (the diagonal)
        # stays 0.
        self.pair_n = np.zeros(n * (n - 1) // 2 + 1)
        self.pair_mean = np.zeros_like(self.pair_n)
        self.pair_m2 = np.zeros_like(self.pair_n)
        self._tent_p = np.zeros((0, 3))  # unconfirmed candidates of the last frame (tentative markers)
        self._tent_age = np.zeros(0, dtype=np.int64)
        self._dt_s = 1.0 / self.rate_hz
        self._stats: dict[str, Any] = {}
        self._fq: dict[float, tuple[FloatArray, FloatArray, FloatArray]] = {}  # F, Fᵀ, Q by Δt (s)

    def stats(self) -> dict[str, Any]:
        return dict(self._stats)

    # -- filter -----------------------------------------------------------------------------------------
    def _predict(self, dt_s: float) -> None:
        """Step 1 with a covariance: x ← F x, P ← F P Fᵀ + Q (white-acceleration constant velocity)."""
        F, FT, Q = self._transition(dt_s)
        a = self.alive
        if a.all():
            self.x = self.x @ FT
            self.P = F @ self.P @ FT + Q
        else:
            self.x[a] = self.x[a] @ FT
            self.P[a] = F @ self.P[a] @ FT + Q
        lost = a & (self.since > self._max_predict)
        if lost.any():
            # A lost marker stops moving; its uncertainty grows to a cap (the gate to take it back).
            self.x[lost, 3:] = 0.0
            cap = self.config.max_lost_sigma_mm**2
            big = lost & (self.P[:, 0, 0] > cap)
            self.P[big] = np.diag([cap] * 3 + [self.config.init_vel_sigma_mm_s**2] * 3)

    def _transition(self, dt_s: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """F (6, 6), Fᵀ and Q (6, 6) of the constant-velocity model over dt_s, built once per distinct dt."""
        got = self._fq.get(dt_s)
        if got is None:
            F = np.eye(6)
            F[:3, 3:] = dt_s * np.eye(3)
            q = self.config.accel_sigma_mm_s2**2
            Q = np.zeros((6, 6))
            Q[:3, :3] = q * dt_s**4 / 4 * np.eye(3)
            Q[:3, 3:] = Q[3:, :3] = q * dt_s**3 / 2 * np.eye(3)
            Q[3:, 3:] = q * dt_s**2 * np.eye(3)
            got = self._fq[dt_s] = (F, np.ascontiguousarray(F.T), Q)
        return got

    def _update(self, idx: IntArray, z: FloatArray, R: FloatArray) -> None:
        """Step 8 with a covariance: Kalman update of markers `idx` with 3D measurements z (K, 3), R (K, 3, 3)."""
        if idx.size == 0:
            return
        P = self.P[idx]
        S = P[:, :3, :3] + R
        K = (_inv3(S) @ P[:, :3, :]).transpose(0, 2, 1)  # P Hᵀ S⁻¹ (S symmetric)
        v_old = self.x[idx, 3:].copy()
        self.x[idx] += (K @ (z - self.x[idx, :3])[..., None])[..., 0]
        P = P - K @ P[:, :3, :]
        self.P[idx] = 0.5 * (P + P.transpose(0, 2, 1))
        dt = 1.0 / self.rate_hz
        cont = self.since[idx] <= 1  # measured in the previous frame too
        self.accel[idx] = np.where(
            cont[:, None], 0.7 * self.accel[idx] + 0.3 * (self.x[idx, 3:] - v_old) / dt, 0.0
        )

    def _init(self, idx: IntArray, z: FloatArray, R: FloatArray) -> None:
        """A new identity (or a lost one taken back far away): position z, velocity 0 ± `init_vel_sigma`."""
        if idx.size == 0:
            return
        self.x[idx, :3], self.x[idx, 3:] = z, 0.0
        P = np.zeros((idx.size, 6, 6))
        P[:, :3, :3] = R
        P[:, 3:, 3:] = self.config.init_vel_sigma_mm_s**2 * _EYE3
        self.P[idx] = P
        self.alive[idx] = True
        self.accel[idx] = 0.0

    # -- the procedure ----------------------------------------------------------------------------------
    def fuse(
        self,
        local: Sequence[LocalTracks],
        frame_index: int,
        t_ns: int,
        *,
        blobs: Sequence[Blobs2D] | None = None,
        norm: Sequence[FloatArray] | None = None,
    ) -> tuple[FusedFrame, list[Feedback]]:
        """One frame set: predict, assign blobs, triangulate with outlier rejection, update, acquire, feed back."""
        if blobs is None or norm is None:
            raise ConfigError(
                "nview fusion needs every camera's blobs: run it through fusion.tracker.Tracker"
            )
        steps = 1 if self._last_frame is None else max(1, frame_index - self._last_frame)
        self._last_frame = frame_index
        self._dt_s = steps / self.rate_hz
        self._predict(self._dt_s)
        self.since[self.alive] += steps
        fr = _Frame.build(self.cams, blobs, norm)
        cls = np.zeros(self.n, dtype=np.int8)
        self.blob_of[:] = -1
        measured = self._track(fr, cls)
        self._follow_anchors(measured)
        self._acquire(fr, measured, cls)
        coasting = self.alive & (self.since > 0) & (self.since <= self._max_predict)
        cls[coasting] = _PREDICTED
        frame = self._frame(frame_index, t_ns, cls)
        feedback = self._feedback(local, fr, frame_index)
        return frame, feedback

    def _track(self, fr: _Frame, cls: NDArray[np.int8]) -> BoolArray:
        """Steps 2–5 for the tracked markers (measured or coasting). Returns which were measured (n,)."""
        cfg = self.config
        tracked = np.flatnonzero(self.alive & (self.since <= self._max_predict))
        measured = np.zeros(self.n, dtype=bool)
        if tracked.size == 0 or fr.uv.shape[1] == 0:
            return measured
        assign = self._assign_2d(fr, tracked)  # (T, C)
        has = assign >= 0
        uv = np.where(has[..., None], fr.uv[self._cam_index, np.maximum(assign, 0)], np.nan)
        w, thr = self._weights(fr, assign)
        res = triangulate_views(self.cams, uv, has, w, thr, cfg.min_views)
        ok = consistent(res, thr, cfg.min_views)
        self._adapt_sigma(res, ok, w, fr.any_merged)
        ok &= self._rigid_agrees(tracked, res.X)
        idx = tracked[ok]
        self._update(idx, res.X[ok], res.cov[ok] + self._calib_cov)
        cls[idx] = np.where(self.since[idx] <= 1, _SUBSYSTEM, _NEW)
        self.since[idx] = 0
        self.views[idx] = res.n_views[ok]
        self.blob_of[idx] = np.where(res.used[ok], assign[ok], -1)
        measured[idx] = True
        self._stats["rejected_views"] = int(has.sum() - res.used.sum())
        return measured

    def _assign_2d(self, fr: _Frame, tracked: IntArray) -> IntArray:
        """Steps 2–3: blob of every tracked marker (T) in every camera, (T, C), -1 = none.

        Projects each marker with its image covariance S = J P Jᵀ + σ² + floor² and gates blobs by the
        Mahalanobis distance d² ≤ `gate_chi2` and |r| ≤ `max_gate_px`. Only the squared pixel distance is
        computed for the (camera, marker, blob) triples `_gate_px` finds near each other; since
        d² ≥ |r|² / λmax(S), blobs beyond chi2·λmax are out without a Mahalanobis distance, which is evaluated
        on the few pairs left."""
        cfg = self.config
        n_cam, n_blob = fr.usable.shape
        n_t = tracked.size
        uv_pred, JT, z = self.cams.project_kc(self.x[tracked, :3], jacobian=True)  # (T, C, 2), (T, 3, 2C)
        # S (T, C, 2, 2) = J P Jᵀ + var·I by its entries: (J P)ᵀ = P Jᵀ per marker in one matmul, then the
        # diagonal (a, d) and the off-diagonal b as column products with Jᵀ.
        MT = self.P[tracked, :3, :3] @ JT  # (T, 3, 2C)
        var = self.sigma_px**2 + cfg.gate_floor_px**2
        p = MT * JT
        ad = (p[:, 0] + p[:, 1] + p[:, 2] + var).reshape(n_t, n_cam, 2)
        q = MT[:, :, 0::2] * JT[:, :, 1::2]  # (T, 3, C)
        a, b, d = ad[..., 0], q[:, 0] + q[:, 1] + q[:, 2], ad[..., 1]
        det = a * d - b * b
        half = 0.5 * (a + d)
        lam = half + np.sqrt(np.maximum(half * half - det, 0.0))  # λmax(S)
        lim = np.minimum(cfg.gate_chi2 * lam * (1.0 + 1e-9), cfg.max_gate_px**2)
        lim = np.where(z > cfg.min_depth_mm, lim, -1.0)  # (T, C); NaN blobs and points behind fail too
        e, ex, ey = _gate_px(fr.uv, uv_pred, lim)
        tc = e // n_blob  # flat (T, C) index
        row, cam = np.divmod(tc, n_cam)
        ae, be, de, dete = a.ravel()[tc], b.ravel()[tc], d.ravel()[tc], det.ravel()[tc]
        d2 = (de * ex * ex - 2.0 * be * ex * ey + ae * ey * ey) / dete  # rᵀ S⁻¹ r
        g = d2 <= cfg.gate_chi2
        cost = d2[g] + np.log(dete[g])
        return _assign_sparse(cam[g], row[g], (e % n_blob)[g], cost, n_cam, n_t, n_blob)

    def _rigid_agrees(self, tracked: IntArray, X: FloatArray) -> BoolArray:
        """A coasting marker taking a measurement back must agree with its rigid partners (the marker-set test of
        `_rigid_cost`): its prediction drifts, and a neighbour's blobs (the ankle for the heel) may fall in its gate.
        → (T,) False where it disagrees."""
        out = np.ones(tracked.size, dtype=bool)
        if not self.config.rigid_check_track:
            return out
        back = np.flatnonzero((self.since[tracked] > 1) & np.isfinite(X[:, 0]))
        if back.size == 0:
            return out
        # Partners: predicted from the last frame.
        _cost, _n, rig_ok = self._rigid_cost(tracked[back], X[back], since=1, paired=True)
        out[back] = rig_ok[:, 0]
        return out

    def _weights(self, fr: _Frame, blob: IntArray) -> tuple[FloatArray, FloatArray]:
        """Inverse variances w (K, C), 1/px², of the blobs `blob` (K, C) (-1 = none: weight 0), and the views'
        outlier thresholds (K, C), px: k·σ of each blob within [`reproj_min_px`, `reproj_px`]."""
        cfg = self.config
        has = blob >= 0
        w_one, t_one = self._weight_of(self.sigma_px)
        if not fr.any_merged:
            return np.where(has, w_one, 0.0), np.where(has, t_one, cfg.reproj_px)
        merged = fr.merged[self._cam_index, np.maximum(blob, 0)]
        w_m, t_m = self._weight_of(cfg.merged_sigma_px)
        w = np.where(has, np.where(merged, w_m, w_one), 0.0)
        return w, np.where(has, np.where(merged, t_m, t_one), cfg.reproj_px)

    def _weight_of(self, sigma_px: float) -> tuple[float, float]:
        """Inverse variance, 1/px², and outlier threshold, px, of a blob of noise σ = `sigma_px`."""
        cfg = self.config
        w = sigma_px**-2
        thr = np.clip(cfg.reproj_k_sigma * (1.0 / np.sqrt(w)), cfg.reproj_min_px, cfg.reproj_px)
        return w, float(thr)

    def _adapt_sigma(self, res: _Views, ok: BoolArray, w: FloatArray, any_merged: bool) -> None:
        """Blob noise from the residuals: E[Σ r²] = σ² (2N − 3) for N views; pooled over the points without a
        merged view (`any_merged`: the frame has some), smoothed over frames."""
        if not self.config.adapt_sigma:
            return
        if any_merged:
            ok = ok & np.all(~res.used | (w >= self.sigma_px**-2 * 0.999), axis=1)
        dof = int((2 * res.n_views[ok] - 3).sum())
        if dof < 4:
            return
        sq = np.nansum(np.where(res.used[ok], res.err[ok], 0.0) ** 2)
        est = float(sq / dof)
        self.sigma_px = float(np.sqrt(max(0.95 * self.sigma_px**2 + 0.05 * est, self.config.min_sigma_px**2)))
        self._stats["sigma_px"] = round(self.sigma_px, 4)

    def _follow_anchors(self, measured: BoolArray) -> None:
        """A lost marker moves rigidly with its neighbours (a marker-set constraint), so the gate to take it back
        is centred where it is now, not where it vanished.

        When a marker is measured, the positions of all markers measured with it are kept (a snapshot, (n, n, 3)).
        While it is lost, its `anchors` nearest neighbours of that snapshot that are measured now give the rigid
        motion since then (weighted Kabsch on ≥ 3 of them, a translation on fewer), applied to its last position:
        markers on the same body segment keep their offset in the segment's frame as the actor turns."""
        k = self.config.anchors
        m = np.flatnonzero(measured)
        self._remember(m, measured)
        self._pair_stats(measured)
        lost = np.flatnonzero(self.alive & (self.since > self._max_predict))
        if k == 0 or lost.size == 0 or m.size == 0:
            return
        rec = self.snap_of[lost]
        ok = self.snap_ok[rec] & measured[None, :]  # (L, n) neighbours then and now (never itself)
        ok[np.arange(lost.size), lost] = False
        snap = self.snap_p[rec]  # (L, n, 3) then
        d = _norm3(snap - self.last_p[lost, None])
        # Rigid partners first (least varying distance), then the nearest markers of the snapshot.
        std, _mean = self._pair_rows(lost)
        key = np.where(std <= self.config.rigid_std_mm, std, 1e6 + d)
        key = np.where(ok, key, _INF)
        order = np.argsort(key, axis=1)[:, :k]
        sel = np.zeros_like(ok)
        sel[np.arange(lost.size)[:, None], order] = True
        sel &= ok
        cnt = sel.sum(axis=1)
        has = cnt > 0
        if not has.any():
            return
        lost, sel, cnt = lost[has], sel[has], cnt[has]
        w = sel / cnt[:, None]  # (L, n)
        a = snap[has]  # (L, n, 3) then
        ca, cb = (w[:, None, :] @ a)[:, 0], w @ self.x[:, :3]  # weighted centroids then and now (L, 3)
        off = self.last_p[lost] - ca  # (L, 3)
        # Fewer than three neighbours, or nearly collinear ones, fix no rotation: translate only.
        turn = np.flatnonzero(cnt >= 3)
        if turn.size:
            wl = w[turn, :, None]
            H = ((a[turn] - ca[turn, None]) * wl).transpose(0, 2, 1) @ (self.x[None, :, :3] - cb[turn, None])
            U, sv, Vt = np.linalg.svd(H)
            D = np.ones((turn.size, 3))
            D[:, 2] = np.sign(np.linalg.det(U @ Vt))
            R = (Vt.transpose(0, 2, 1) * D[:, None, :]) @ U.transpose(0, 2, 1)  # V diag(D) Uᵀ: then → now
            rigid = (sv[:, 1] > 1e-3 * np.maximum(sv[:, 0], 1e-9)) & (sv[:, 1] > 100.0)
            turn = turn[rigid]
            off[turn] = (R[rigid] @ off[turn, :, None])[..., 0]
        self.x[lost, :3] = cb + off

    def _pair_stats(self, measured: BoolArray) -> None:
        """Welford update of the distance statistics of the pairs both `measured` (n,) this frame: O(k²) for k
        measured (every pair of them is evidence of the marker set); the other pairs' entries stay as they were."""
        m = np.flatnonzero(measured)
        if m.size < 2:
            return
        if m.size < self.n:
            a, b = _pairs_of(m.size)
            i, j = m[a], m[b]
        else:
            i, j = _pairs_of(self.n)
        x, y, z = self.x[:, 0], self.x[:, 1], self.x[:, 2]  # gathered one coordinate at a time (faster)
        dx, dy, dz = x[i] - x[j], y[i] - y[j], z[i] - z[j]
        d = np.sqrt(dx * dx + dy * dy + dz * dz)
        if m.size < self.n:
            at = _pair_index(self.n)[i, j]
            cnt = self.pair_n[at] + 1.0
            delta = d - self.pair_mean[at]
            mean = self.pair_mean[at] + delta / cnt
            self.pair_m2[at] += delta * (d - mean)
            self.pair_mean[at], self.pair_n[at] = mean, cnt
            return
        # The usual: every pair, in place on the packed arrays in order (the same arithmetic).
        cnt, mean = self.pair_n[: i.size], self.pair_mean[: i.size]
        cnt += 1.0
        delta = d - mean
        mean += delta / cnt
        d -= mean
        d *= delta
        self.pair_m2[: i.size] += d

    def _pair_rows(self, rows: IntArray) -> tuple[FloatArray, FloatArray]:
        """σ (R, n) and mean (R, n) of the distances of markers `rows` (R,) to every marker, mm; σ = +inf for a
        pair seen together fewer than `rigid_min_frames` and for a marker with itself."""
        at = _pair_index(self.n)[rows]
        cnt = self.pair_n[at]
        with np.errstate(divide="ignore", invalid="ignore"):
            std = np.sqrt(self.pair_m2[at] / np.maximum(cnt - 1.0, 1.0))
        std = np.where((cnt >= self.config.rigid_min_frames) & (at < self.pair_n.size - 1), std, _INF)
        return np.asarray(std, dtype=np.float64), self.pair_mean[at]

    def pair_std(self) -> FloatArray:
        """σ of each pair's distance (n, n), mm; +inf for pairs seen together fewer than `rigid_min_frames`."""
        return self._pair_rows(np.arange(self.n))[0]

    def _remember(self, idx: IntArray, measured: BoolArray) -> None:
        """Markers `idx` were measured: keep their position and a snapshot of the markers measured with them."""
        if idx.size == 0:
            return
        self.last_p[idx] = self.x[idx, :3]
        if self._n_snap == len(self.snap_p):  # full: keep the snapshots in use (≤ n + 1), renumbered
            live = np.unique(np.concatenate([[0], self.snap_of]))
            self.snap_of = np.searchsorted(live, self.snap_of)
            self.snap_p[: live.size], self.snap_ok[: live.size] = self.snap_p[live], self.snap_ok[live]
            self._n_snap = live.size
        r = self._n_snap
        self._n_snap += 1
        self.snap_p[r], self.snap_ok[r] = self.x[:, :3], measured
        self.snap_of[idx] = r

    # -- acquisition ------------------------------------------------------------------------------------
    def _free_blobs(self, fr: _Frame) -> BoolArray:
        """Usable blobs (C, B) that no marker took this frame."""
        free = fr.usable.copy()
        taken = self.blob_of.ravel()
        k = np.flatnonzero(taken >= 0)
        free[k % free.shape[0], taken[k]] = False
        return free

    def _candidates(self, fr: _Frame) -> tuple[_Views, IntArray]:
        """Step 6a: N-view points built from free blobs, each blob in one point. → views, blob index (K, C)."""
        cfg = self.config
        n_cam, n_blob = fr.usable.shape
        free = self._free_blobs(fr)
        flat = np.flatnonzero(free)
        cam_of, b_of = np.divmod(flat, n_blob)  # in camera order
        if cam_of.size == 0 or cam_of[0] == cam_of[-1]:  # free blobs in fewer than two cameras: no ray pairs
            return _no_views(n_cam), np.zeros((0, n_cam), dtype=np.int64)
        xn = (fr.uv[cam_of, b_of] - self.cams.c[cam_of]) / self.cams.f[cam_of]
        X, _gap, _i, _j = _pair_candidates(
            self.cams, cam_of, xn, cfg.pair_gap_mm, self._min_sin, cfg.min_depth_mm
        )
        if len(X) == 0:
            return _no_views(n_cam), np.zeros((0, n_cam), dtype=np.int64)
        # Support: the nearest free blob of every camera within `reproj_px` of the point's projection.
        proj, _, z = self.cams.project_kc(X, jacobian=False)  # (K, C, 2), (K, C)
        blob = _nearest_blob(fr.uv, free, proj, z > cfg.min_depth_mm, cfg.reproj_px)  # (K, C)
        uv = fr.uv[self._cam_index, np.maximum(blob, 0)]  # (K, C, 2)
        w, thr = self._weights(fr, blob)
        res = triangulate_views(self.cams, uv, blob >= 0, w, thr, 2)
        good = consistent(res, thr, 2)
        good &= (res.n_views >= 3) | (worst_ratio(res, thr) <= cfg.pair2_ratio)
        blob = np.where(res.used, blob, -1)
        seen = res.used & np.isfinite(res.err)
        n_seen = seen.sum(axis=1)  # mean error of the used views (99 px where none is finite)
        mean_err = np.where(
            n_seen > 0, np.where(seen, res.err, 0.0).sum(axis=1) / np.maximum(n_seen, 1), 99.0
        )
        score = np.where(good, res.n_views * 100.0 - mean_err, -_INF)
        keep = _select_disjoint(blob[good], score[good])
        sel = np.flatnonzero(good)[keep]  # in descending score
        if sel.size > 1:  # one marker split over disjoint blobs: keep its best-supported point only
            d = _norm3(res.X[sel][:, None] - res.X[sel][None])
            dup = np.any(np.tril(d < self.min_sep_mm, -1), axis=1)
            sel = sel[~dup]
        return _Views(res.X[sel], res.used[sel], res.err[sel], res.cov[sel]), blob[sel]

    def _acquire(self, fr: _Frame, measured: BoolArray, cls: NDArray[np.int8]) -> None:
        """Step 6: candidates take back coasting/lost markers by 3D Mahalanobis distance, else a free ID."""
        cfg = self.config
        cand, blob = self._candidates(fr)
        self._stats["candidates"] = len(cand.X)
        if len(cand.X) == 0:
            return
        if measured.any():
            d = _norm3(cand.X[:, None] - self.x[measured, :3][None]).min(axis=1)
            fresh = d > self.min_sep_mm
            cand, blob = _take(cand, fresh), blob[fresh]
        R = cand.cov + self._calib_cov
        slots = np.flatnonzero(self.alive & ~measured)
        age = self._confirm(cand.X)
        got = np.zeros(len(cand.X), dtype=bool)
        hold = np.zeros(len(cand.X), dtype=bool)  # ambiguous: neither claimed nor a new identity yet
        if slots.size and len(cand.X):
            r, s, ambiguous = self._match_slots(cand, R, slots, age)
            wait = ambiguous & (age[r] < cfg.defer_frames)
            hold[r[wait]] = True
            r, s = r[~wait], s[~wait]
            idx = slots[s]
            far = self.since[idx] > self._max_predict
            self._init(idx[far], cand.X[r[far]], R[r[far]])
            self._update(idx[~far], cand.X[r[~far]], R[r[~far]])
            self._mark(idx, cand, blob, r, cls)
            got[r] = True
        self._stats["deferred"] = int(hold.sum())
        left = np.flatnonzero(~got)
        need = np.where(cand.n_views[left] >= cfg.acquire_views, cfg.confirm_frames, cfg.confirm_frames_2view)
        if cfg.confirm_frames_2view <= 0:
            need = np.where(cand.n_views[left] >= cfg.acquire_views, need, np.iinfo(np.int64).max)
        ready = left[(age[left] >= need) & ~hold[left]]
        placed = self._new_identities(ready, cand, blob, R, cls)
        keep = left[~np.isin(left, placed)]
        self._tent_p, self._tent_age = cand.X[keep], age[keep]

    def _confirm(self, X: FloatArray) -> IntArray:
        """Ages (K,) of unclaimed candidates X (K, 3): frames in a row a candidate was found near the last one.

        A ghost from a wrong match rarely persists; a marker does. Candidates of the previous frame within
        `max_speed_mm_s`·Δt + the marker diameter pass their age on (Hungarian on the distance)."""
        age = np.ones(len(X), dtype=np.int64)
        if len(X) == 0 or len(self._tent_p) == 0:
            return age
        d = _norm3(X[:, None] - self._tent_p[None])
        gate = self.config.max_speed_mm_s * self._dt_s + self.min_sep_mm
        c = np.where(d <= gate, d, _BIG)
        r, t = linear_sum_assignment(c)
        ok = c[r, t] < _BIG
        age[r[ok]] = self._tent_age[t[ok]] + 1
        return age

    def _match_slots(
        self, cand: _Views, R: FloatArray, slots: IntArray, age: IntArray
    ) -> tuple[IntArray, IntArray, BoolArray]:
        """Hungarian on d² + ln|S| + the rigid-partner cost between candidates (K) and unmeasured markers (S),
        gated by `reacquire_chi2` and the rigid-partner test.

        A two-view candidate may only take back a coasting marker, never a lost one (its prediction is too
        vague to tell a ghost from the marker)."""
        S = self.P[slots, None, :3, :3] + R[None]  # (S, K, 3, 3)
        diff = cand.X[None] - self.x[slots, None, :3]
        d2 = (diff[..., None, :] @ np.linalg.inv(S) @ diff[..., None])[..., 0, 0]
        cfg = self.config
        rig, n_rig, rig_ok = self._rigid_cost(slots, cand.X)
        # The partners measure where the marker is: they may widen the kinematic gate (a coasting foot's
        # prediction is poor), and a slot without them pays for the missing evidence (`rigid_missing_cost`).
        missing = cfg.rigid_missing_cost * np.maximum(cfg.anchors - n_rig, 0)[:, None]
        cost = np.minimum(d2, cfg.reacquire_chi2) + np.log(np.linalg.det(S)) + rig + missing
        coasting = self.since[slots] <= self._max_predict
        strong = cand.n_views >= cfg.acquire_views
        # Within the kinematic gate a coasting marker needs no partners' consent (its prediction is sharp);
        # a lost one, or one beyond the gate (up to `rigid_widen` times it), needs them.
        near = (d2 <= cfg.reacquire_chi2) & (coasting[:, None] | rig_ok)
        near |= (n_rig >= 1)[:, None] & rig_ok & (d2 <= cfg.rigid_widen * cfg.reacquire_chi2)
        # A two-view candidate takes a lost marker only when ≥ `rigid_vouch` rigid partners vouch for it.
        vouched = (n_rig >= max(cfg.rigid_vouch, 1))[:, None] & rig_ok & (cfg.rigid_vouch > 0)
        vouched &= vouched.sum(axis=0, keepdims=True) == 1  # ... and for no other slot: no guess between two
        vouched &= (age >= cfg.vouch_frames)[None, :]  # ... and it persisted (a ghost pair rarely does)
        gate = near & (coasting[:, None] | strong[None, :] | vouched)
        if not gate.any():
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.bool_)
        c = np.where(gate, cost, _BIG).T  # (K, S)
        r, s = linear_sum_assignment(c)
        ok = c[r, s] < _BIG
        r, s = r[ok].astype(np.int64), s[ok].astype(np.int64)
        # Ambiguous: another gated slot costs nearly as much for the same candidate (defer, do not guess).
        rival = c[r].copy()
        rival[np.arange(r.size), s] = _BIG
        ambiguous = rival.min(axis=1, initial=_BIG) - c[r, s] < cfg.ambiguity_margin
        return r, s, np.asarray(ambiguous, dtype=np.bool_)

    def _rigid_cost(
        self, slots: IntArray, X: FloatArray, since: int = 0, *, paired: bool = False
    ) -> tuple[FloatArray, IntArray, BoolArray]:
        """Marker-set constraint of candidates X (K, 3) for slots (S): the cost Σ min(z², `rigid_z2_cap`) over each
        slot's measured rigid partners, z = (|X − partner| − d̄)/σ, (S, K); the partner count (S,); and the test
        (S, K) that most partners agree (median z² ≤ 9: one partner that only looked rigid may disagree).
        Partners count when measured `since` frames ago (0: this frame). A candidate on the wrong segment fails.
        `paired`: X (S, 3) holds one candidate per slot, and the cost and test are (S, 1).
        """
        cfg = self.config
        std, mean = self._pair_rows(slots)  # (S, n)
        part = (std <= cfg.rigid_std_mm) & (self.alive & (self.since == since))[None, :]
        n_rig = np.asarray(part.sum(axis=1), dtype=np.int64)
        d = _norm3(
            (X[:, None, None] if paired else X[None, :, None]) - self.x[None, None, :, :3]
        )  # (1|S, K|1, n)
        var = std**2 + cfg.rigid_floor_mm**2
        z2 = (d - mean[:, None, :]) ** 2 / var[:, None, :]  # (S, K, n)
        z2 = np.where(part[:, None, :], np.minimum(z2, cfg.rigid_z2_cap), np.nan)
        z2 = np.where((n_rig == 0)[:, None, None], 0.0, z2)  # no partner: no cost, no objection
        cost = np.nansum(z2, axis=2)
        ok = _nanmedian_last(z2) <= 9.0  # NaN (no value) fails
        return np.asarray(cost, dtype=np.float64), n_rig, np.asarray(ok, dtype=np.bool_)

    def _new_identities(
        self, rows: IntArray, cand: _Views, blob: IntArray, R: FloatArray, cls: NDArray[np.int8]
    ) -> IntArray:
        """Confirmed candidates (n known, IDs reserved): a plausible lost ID (marker-set constraint), then
        a never-used ID, then the lost ID of least cost (Hungarian on d² + ln|S| + rigid cost). → rows placed."""
        if rows.size == 0:
            return rows
        placed = self._to_lost(rows, cand, blob, R, cls, plausible_only=True)
        rest = rows[~np.isin(rows, placed)]
        never = np.flatnonzero(~self.alive)
        k = min(rest.size, never.size)
        self._init(never[:k], cand.X[rest[:k]], R[rest[:k]])
        self._mark(never[:k], cand, blob, rest[:k], cls)
        more = self._to_lost(rest[k:], cand, blob, R, cls, plausible_only=False)
        return np.concatenate([placed, rest[:k], more])

    def _to_lost(
        self,
        rows: IntArray,
        cand: _Views,
        blob: IntArray,
        R: FloatArray,
        cls: NDArray[np.int8],
        *,
        plausible_only: bool,
    ) -> IntArray:
        """Give candidates `rows` lost IDs by the Hungarian method; `plausible_only`: only where the rigid
        partners (≥ 2 measured) agree, or the candidate is within the kinematic gate. → rows placed."""
        lost = np.flatnonzero(self.alive & (self.since > self._max_predict))
        if rows.size == 0 or lost.size == 0:
            return rows[:0]
        S = self.P[lost, None, :3, :3] + R[rows][None]
        diff = cand.X[rows][None] - self.x[lost, None, :3]
        d2 = (diff[..., None, :] @ np.linalg.inv(S) @ diff[..., None])[..., 0, 0]
        rig, n_rig, rig_ok = self._rigid_cost(lost, cand.X[rows])
        cost = np.minimum(d2, 4 * self.config.reacquire_chi2) + rig
        if plausible_only:
            chi2 = self.config.reacquire_chi2
            ok = rig_ok & ((n_rig >= 2)[:, None] | (d2 <= chi2))
            cost = np.where(ok, cost, _BIG)
        r, s = linear_sum_assignment(cost.T)
        good = cost.T[r, s] < _BIG
        r, s = r[good], s[good]
        self._init(lost[s], cand.X[rows[r]], R[rows[r]])
        self._mark(lost[s], cand, blob, rows[r], cls)
        return np.asarray(rows[r], dtype=np.int64)

    def _mark(
        self, idx: IntArray, cand: _Views, blob: IntArray, rows: IntArray, cls: NDArray[np.int8]
    ) -> None:
        cls[idx] = _NEW
        self.since[idx] = 0
        self._remember(idx, self.alive & (self.since == 0))
        self.views[idx] = cand.n_views[rows]
        self.blob_of[idx] = blob[rows]

    # -- output -----------------------------------------------------------------------------------------
    def _frame(self, frame_index: int, t_ns: int, cls: NDArray[np.int8]) -> FusedFrame:
        out = cls > 0
        p = np.where(out[:, None], self.x[:, :3], np.nan)
        sigma = np.sqrt(np.diagonal(self.P[:, :3, :3], axis1=1, axis2=2))
        measured = out & (cls != _PREDICTED)
        n_meas = int(np.count_nonzero(measured))
        self._stats.update(
            {
                "measured": n_meas,
                "predicted": int((cls == _PREDICTED).sum()),
                "lost": int((self.alive & ~out).sum()),
                "views_mean": int(self.views[measured].sum()) / n_meas if n_meas else 0.0,
            }
        )
        return FusedFrame(
            frame_index=frame_index,
            ids=np.arange(self.n, dtype=np.int64),
            labels=self.labels,
            p_mm=p,
            v_mm_s=np.where(out[:, None], self.x[:, 3:], np.nan),
            a_mm_s2=np.where(out[:, None], self.accel, np.nan),
            err_p_mm=np.where(out[:, None], sigma, np.nan),
            marker_class=cls.copy(),
            n_sources=np.where(measured, self.views, 0).astype(np.int16),
            timestamps_ns={"fused": t_ns},
        )

    def _feedback(self, local: Sequence[LocalTracks], fr: _Frame, frame_index: int) -> list[Feedback]:
        """Step 9: global ID of each local track whose blobs a marker used; `GHOST_ID` for a split match."""
        if not local:
            return []
        owner = np.full(fr.uv.shape[:2], -1, dtype=np.int64)  # (C, B) marker using each blob
        j, c = np.nonzero(self.blob_of >= 0)
        owner[c, self.blob_of[j, c]] = j
        keys, vals = _blob_keys(fr.raw_px(), owner)
        sizes = [len(t) for t in local]
        if sum(sizes) == 0:
            return [
                Feedback(t.subsystem_id, frame_index, t.local_id.copy(), t.global_id.copy(), t.p_mm)
                for t in local
            ]
        cams = np.concatenate([np.broadcast_to(np.asarray(t.cameras), (len(t), 2)) for t in local])
        uv = np.concatenate([t.uv_px for t in local])  # (R, 2, 2)
        sides = _lookup(keys, vals, cams.ravel(), uv.reshape(-1, 2)).reshape(-1, 2)
        a, b = sides[:, 0], sides[:, 1]
        gid = np.where(a >= 0, a, b)
        gid = np.where((a >= 0) & (b >= 0) & (a != b), GHOST_ID, gid)
        pos = np.where((gid >= 0)[:, None], self.x[np.maximum(gid, 0), :3], np.nan)
        bounds = np.cumsum(sizes)[:-1]
        return [
            Feedback(t.subsystem_id, frame_index, t.local_id.copy(), g, q)
            for t, g, q in zip(local, np.split(gid, bounds), np.split(pos, bounds), strict=True)
        ]


def _nanmedian_last(a: FloatArray) -> FloatArray:
    """`np.nanmedian(a, axis=-1)` (the mean of the two middle values of the non-NaN ones; NaN where none) by one
    sort: numpy's own is slow on small arrays."""
    s = np.sort(a, axis=-1)  # NaN last
    c = np.count_nonzero(~np.isnan(a), axis=-1)
    lo = np.take_along_axis(s, np.maximum((c - 1) // 2, 0)[..., None], -1)[..., 0]
    hi = np.take_along_axis(s, (c // 2)[..., None], -1)[..., 0]
    return np.asarray(np.where(c > 0, (lo + hi) / 2, np.nan), dtype=np.float64)


def _no_views(n_cam: int) -> _Views:
    return _Views(np.zeros((0, 3)), np.zeros((0, n_cam), bool), np.zeros((0, n_cam)), np.zeros((0, 3, 3)))


def _take(v: _Views, mask: BoolArray) -> _Views:
    return _Views(v.X[mask], v.used[mask], v.err[mask], v.cov[mask])


def _key(cam: int | IntArray, px: FloatArray) -> IntArray:
    """An exact integer key of a blob: camera and its distorted centroid to 1/256 px."""
    q = np.round(np.nan_to_num(px, nan=-1.0) * 256.0).astype(np.int64) & ((1 << 22) - 1)
    return np.asarray((np.asarray(cam, dtype=np.int64) << 44) | (q[..., 0] << 22) | q[..., 1], dtype=np.int64)


def _blob_keys(px: FloatArray, owner: IntArray) -> tuple[IntArray, IntArray]:
    c, b = np.nonzero(owner >= 0)
    keys = _key(c, px[c, b])
    order = np.argsort(keys)
    return keys[order], owner[c, b][order]


def _lookup(keys: IntArray, vals: IntArray, cam: IntArray, uv_px: FloatArray) -> IntArray:
    """Marker owning each blob uv_px (M, 2) of camera `cam` (M,) (-1 = none or unseen)."""
    if keys.size == 0 or uv_px.shape[0] == 0:
        return np.full(uv_px.shape[0], -1, dtype=np.int64)
    k = _key(cam, uv_px)
    pos = np.clip(np.searchsorted(keys, k), 0, keys.size - 1)
    hit = (keys[pos] == k) & np.isfinite(uv_px[:, 0])
    return np.asarray(np.where(hit, vals[pos], -1), dtype=np.int64)


register_configured_mode("nview", NViewFusion, NViewConfig)
