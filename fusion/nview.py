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
   `GHOST_ID` for a local track whose two blobs belong to two different markers (a wrong stereo match).

Pixels here are ideal (undistorted) pixels of each camera's K; `fusion.tracker` hands the mode every camera's
blobs and their undistorted normalised coordinates (`uses_blobs = True`). Everything is vectorised over markers,
cameras and blobs; only the de-duplication of new candidates loops, over candidates, when markers appear.

Not here: the binocular subsystems (`fusion.subsystem`), the paper's α-β filter (`fusion.filter`), scoring.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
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
    """Camera constants stacked for broadcasting: R (C, 3, 3), t (C, 3), f and c (C, 2), P (C, 3, 4), centres."""

    R: FloatArray
    t: FloatArray
    f: FloatArray
    c: FloatArray
    P: FloatArray
    centers: FloatArray

    @classmethod
    def of(cls, rig: Rig) -> _Cams:
        cams = rig.cameras
        return cls(
            R=np.stack([c.R for c in cams]),
            t=np.stack([c.t_mm for c in cams]),
            f=np.array([[c.K[0, 0], c.K[1, 1]] for c in cams]),
            c=np.array([[c.K[0, 2], c.K[1, 2]] for c in cams]),
            P=np.stack([c.P for c in cams]),
            centers=np.stack([c.center_mm for c in cams]),
        )

    def project(self, X: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Points (K, 3) → ideal pixels (C, K, 2), Jacobians d uv / d X (C, K, 2, 3), depths (C, K) mm."""
        pc = np.einsum("cij,kj->cki", self.R, X) + self.t[:, None, :]
        z = pc[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            inv_z = 1.0 / z
            xy = pc[..., :2] * inv_z[..., None]
        uv = xy * self.f[:, None, :] + self.c[:, None, :]
        # d(x/z, y/z)/d pc = [[1/z, 0, -x/z], [0, 1/z, -y/z]] / ... then chain through R and the focal lengths.
        jn = np.zeros((*z.shape, 2, 3))
        jn[..., 0, 0] = inv_z
        jn[..., 1, 1] = inv_z
        jn[..., 0, 2] = -xy[..., 0] * inv_z
        jn[..., 1, 2] = -xy[..., 1] * inv_z
        J = self.f[:, None, :, None] * np.einsum("ckij,cjl->ckil", jn, self.R)
        return uv, J, z


def _inv2(S: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Inverse and determinant of 2×2 matrices (..., 2, 2)."""
    a, b, c, d = S[..., 0, 0], S[..., 0, 1], S[..., 1, 0], S[..., 1, 1]
    det = a * d - b * c
    inv = np.stack([np.stack([d, -b], -1), np.stack([-c, a], -1)], -2) / det[..., None, None]
    return inv, det


def _assign_blocks(cost: FloatArray, gate: BoolArray) -> IntArray:
    """Gated assignment per camera. `cost`, `gate` (C, T, B) → blob index per (T, C), -1 = none.

    A marker with one gated blob that no other marker gates takes it directly; only the conflicting rows of a
    camera go through the Hungarian method (an exact decomposition: those rows share no blob with the others).
    """
    n_cam, n_t, _ = cost.shape
    out = np.full((n_t, n_cam), -1, dtype=np.int64)
    row_deg = gate.sum(axis=2)
    col_deg = gate.sum(axis=1)
    first = np.argmax(gate, axis=2)  # (C, T) the gated blob when row_deg == 1
    simple = (row_deg == 1) & (np.take_along_axis(col_deg, first, axis=1) == 1)
    c_idx, t_idx = np.nonzero(simple)
    out[t_idx, c_idx] = first[c_idx, t_idx]
    for cam in np.flatnonzero(np.any((row_deg > 0) & ~simple, axis=1)):
        rows = np.flatnonzero((row_deg[cam] > 0) & ~simple[cam])
        cols = np.flatnonzero(gate[cam, rows].any(axis=0))
        sub = np.where(gate[cam][np.ix_(rows, cols)], cost[cam][np.ix_(rows, cols)], _BIG)
        r, c = linear_sum_assignment(sub)
        ok = sub[r, c] < _BIG
        out[rows[r[ok]], cam] = cols[c[ok]]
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
    obs = np.where(used[..., None], uv, np.nan)
    X = triangulate_dlt(cams.P, obs)
    ok = np.isfinite(X[:, 0])
    Xz = np.where(ok[:, None], X, 0.0)
    proj, J, _ = cams.project(Xz)  # (C, K, 2), (C, K, 2, 3)
    r = np.where(used.T[..., None], np.transpose(uv, (1, 0, 2)) - proj, 0.0)
    Jm = np.where(used.T[..., None, None], J, 0.0)
    Jw = Jm * w.T[..., None, None]
    H = np.einsum("ckia,ckib->kab", Jw, Jm) + 1e-9 * np.eye(3)
    g = np.einsum("ckia,cki->ka", Jw, r)
    X = Xz + np.linalg.solve(H, g[..., None])[..., 0]
    proj, _, _ = cams.project(X)
    err = np.linalg.norm(np.transpose(proj, (1, 0, 2)) - uv, axis=2)
    err = np.where(used, err, np.nan)
    X[~ok] = np.nan
    return _Views(X, used.copy(), err, np.linalg.inv(H))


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
    used = used & np.all(np.isfinite(uv), axis=2)
    res = _solve_points(cams, uv, used, w)
    for _ in range(uv.shape[1]):
        ratio = np.where(res.used, res.err / thr_px, -1.0)
        redo = (np.nanmax(ratio, axis=1) > 1.0) & (res.n_views > min_keep)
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
    ratio = np.where(res.used, np.nan_to_num(res.err / thr_px, nan=_BIG), -1.0)
    return np.asarray(ratio.max(axis=1), dtype=np.float64)


def consistent(res: _Views, thr_px: FloatArray, min_views: int) -> BoolArray:
    """Points (K,) with ≥ `min_views` views that all reproject within their thresholds `thr_px` (K, C)."""
    return np.asarray(
        (res.n_views >= min_views) & (worst_ratio(res, thr_px) <= 1.0) & np.isfinite(res.X[:, 0]),
        dtype=np.bool_,
    )


def _pair_candidates(
    cams: _Cams, cam_of: IntArray, xn: FloatArray, max_gap_mm: float, min_sin: float, min_depth_mm: float
) -> tuple[FloatArray, FloatArray, IntArray, IntArray]:
    """Ray intersections of every pair of free blobs (G) in different cameras: points, gaps, blob pairs."""
    d = np.column_stack([xn, np.ones(len(xn))])
    d = np.einsum("gi,gij->gj", d, cams.R[cam_of])  # Rᵀ applied to rows: world directions
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    i, j = np.triu_indices(len(xn), 1)
    keep = cam_of[i] != cam_of[j]
    i, j = i[keep], j[keep]
    o1, o2, d1, d2 = cams.centers[cam_of[i]], cams.centers[cam_of[j]], d[i], d[j]
    b = np.einsum("ij,ij->i", d1, d2)
    w0 = o1 - o2
    dd, ee = np.einsum("ij,ij->i", d1, w0), np.einsum("ij,ij->i", d2, w0)
    den = 1.0 - b * b
    ok = den > min_sin**2
    den = np.where(ok, den, 1.0)
    s, t = (b * ee - dd) / den, (ee - b * dd) / den
    p1, p2 = o1 + s[:, None] * d1, o2 + t[:, None] * d2
    gap = np.linalg.norm(p1 - p2, axis=1)
    ok &= (gap <= max_gap_mm) & (s > min_depth_mm) & (t > min_depth_mm)
    return (p1[ok] + p2[ok]) / 2, gap[ok], i[ok], j[ok]


def _select_disjoint(blob_of: IntArray, score: FloatArray) -> IntArray:
    """Greedy set packing: candidates (K) by descending score, each blob (K, C) index, -1 = none, used once."""
    order = np.argsort(-score, kind="stable")
    taken: set[tuple[int, int]] = set()
    keep: list[int] = []
    for k in order:
        cams = np.flatnonzero(blob_of[k] >= 0)
        keys = [(int(c), int(blob_of[k, c])) for c in cams]
        if any(key in taken for key in keys):
            continue
        taken.update(keys)
        keep.append(int(k))
    return np.asarray(keep, dtype=np.int64)


@dataclass
class _Frame:
    """One frame set's blobs in ideal pixels: uv (C, B, 2) padded with NaN, usable (C, B), px (C, B, 2) raw."""

    uv: FloatArray
    usable: BoolArray
    px: FloatArray
    merged: BoolArray

    @classmethod
    def build(cls, cams: _Cams, blobs: Sequence[Blobs2D], norm: Sequence[FloatArray]) -> _Frame:
        n_cam = len(norm)
        b_max = max((len(x) for x in norm), default=0)
        uv = np.full((n_cam, b_max, 2), np.nan)
        px = np.full((n_cam, b_max, 2), np.nan)
        merged = np.zeros((n_cam, b_max), dtype=bool)
        for c, (xn, b) in enumerate(zip(norm, blobs, strict=True)):
            k = len(xn)
            uv[c, :k] = xn * cams.f[c] + cams.c[c]
            px[c, :k] = b.xy_px.reshape(-1, 2)
            if b.merged.size == k:
                merged[c, :k] = b.merged
        # Blobs flagged merged stay usable, with less weight (`merged_sigma_px`): their centroid is biased.
        return cls(uv, np.isfinite(uv[..., 0]), px, merged)

    def weights(self, blob: IntArray, sigma_px: float, merged_sigma_px: float) -> FloatArray:
        """Inverse variances (K, C), 1/px², of the blobs `blob` (K, C) (-1 = none: weight 0)."""
        cam = np.arange(self.uv.shape[0])[None, :]
        m = self.merged[cam, np.maximum(blob, 0)]
        return np.where(blob >= 0, np.where(m, merged_sigma_px**-2, sigma_px**-2), 0.0)


class NViewFusion:
    """N-view fusion centre for n = len(labels) markers known in advance."""

    name = "nview"
    uses_blobs = True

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
        self.snap = np.zeros((n, n, 3))  # all markers' positions when each was last measured, mm
        self.snap_ok = np.zeros((n, n), dtype=bool)  # ... and which of them were measured then
        self.last_p = np.zeros((n, 3))  # each marker's position when last measured, mm
        # Running statistics of every pair's distance while both are measured (the rigid marker set).
        self.pair_n = np.zeros((n, n))
        self.pair_mean = np.zeros((n, n))
        self.pair_m2 = np.zeros((n, n))
        self._tent_p = np.zeros((0, 3))  # unconfirmed candidates of the last frame (tentative markers)
        self._tent_age = np.zeros(0, dtype=np.int64)
        self._dt_s = 1.0 / self.rate_hz
        self._stats: dict[str, Any] = {}

    def stats(self) -> dict[str, Any]:
        return dict(self._stats)

    # -- filter -----------------------------------------------------------------------------------------
    def _predict(self, dt_s: float) -> None:
        """Step 1 with a covariance: x ← F x, P ← F P Fᵀ + Q (white-acceleration constant velocity)."""
        F = np.eye(6)
        F[:3, 3:] = dt_s * np.eye(3)
        q = self.config.accel_sigma_mm_s2**2
        Q = np.zeros((6, 6))
        Q[:3, :3] = q * dt_s**4 / 4 * np.eye(3)
        Q[:3, 3:] = Q[3:, :3] = q * dt_s**3 / 2 * np.eye(3)
        Q[3:, 3:] = q * dt_s**2 * np.eye(3)
        a = self.alive
        self.x[a] = self.x[a] @ F.T
        self.P[a] = F @ self.P[a] @ F.T + Q
        lost = a & (self.since > self._max_predict)
        if lost.any():
            # A lost marker stops moving; its uncertainty grows to a cap (the gate to take it back).
            self.x[lost, 3:] = 0.0
            cap = self.config.max_lost_sigma_mm**2
            big = lost & (self.P[:, 0, 0] > cap)
            self.P[big] = np.diag([cap] * 3 + [self.config.init_vel_sigma_mm_s**2] * 3)

    def _update(self, idx: IntArray, z: FloatArray, R: FloatArray) -> None:
        """Step 8 with a covariance: Kalman update of markers `idx` with 3D measurements z (K, 3), R (K, 3, 3)."""
        if idx.size == 0:
            return
        P = self.P[idx]
        S = P[:, :3, :3] + R
        K = np.linalg.solve(S, P[:, :3, :]).transpose(0, 2, 1)  # P Hᵀ S⁻¹ (S symmetric)
        v_old = self.x[idx, 3:].copy()
        self.x[idx] += np.einsum("kij,kj->ki", K, z - self.x[idx, :3])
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
        P[:, 3:, 3:] = self.config.init_vel_sigma_mm_s**2 * np.eye(3)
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
        cls[coasting] = MarkerClass.PREDICTED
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
        uv_pred, J, z = self.cams.project(self.x[tracked, :3])
        S = J @ self.P[None, tracked, :3, :3] @ J.transpose(0, 1, 3, 2)
        S = S + (self.sigma_px**2 + cfg.gate_floor_px**2) * np.eye(2)
        S_inv, det = _inv2(S)
        r = fr.uv[:, None, :, :] - uv_pred[:, :, None, :]  # (C, T, B, 2)
        d2 = np.einsum("ctbi,ctij,ctbj->ctb", r, S_inv, r)
        gate = (
            fr.usable[:, None, :]
            & (z > cfg.min_depth_mm)[:, :, None]
            & (d2 <= cfg.gate_chi2)
            & (np.einsum("ctbi,ctbi->ctb", r, r) <= cfg.max_gate_px**2)
        )
        cost = d2 + np.log(det)[:, :, None]
        assign = _assign_blocks(np.where(gate, cost, _BIG), gate)  # (T, C)
        uv = np.where((assign >= 0)[..., None], fr.uv[self._cam_index, np.maximum(assign, 0)], np.nan)
        w = fr.weights(assign, self.sigma_px, cfg.merged_sigma_px)
        thr = self._thresholds(w)
        res = triangulate_views(self.cams, uv, assign >= 0, w, thr, cfg.min_views)
        ok = consistent(res, thr, cfg.min_views)
        self._adapt_sigma(res, ok & True, w)
        ok &= self._rigid_agrees(tracked, res.X)
        idx = tracked[ok]
        self._update(idx, res.X[ok], res.cov[ok] + cfg.calib_sigma_mm**2 * np.eye(3))
        cls[idx] = np.where(self.since[idx] <= 1, MarkerClass.SUBSYSTEM, MarkerClass.NEW)
        self.since[idx] = 0
        self.views[idx] = res.n_views[ok]
        self.blob_of[idx] = np.where(res.used[ok], assign[ok], -1)
        measured[idx] = True
        self._stats["rejected_views"] = int((assign >= 0).sum() - res.used.sum())
        return measured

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
        _cost, _n, rig_ok = self._rigid_cost(tracked[back], X[back], since=1)  # partners: predicted from the
        # last frame
        out[back] = np.diagonal(rig_ok)
        return out

    def _thresholds(self, w: FloatArray) -> FloatArray:
        """Per-view outlier thresholds (K, C), px: k·σ of each blob within [`reproj_min_px`, `reproj_px`]."""
        cfg = self.config
        with np.errstate(divide="ignore"):
            sigma = 1.0 / np.sqrt(w)
        return np.asarray(
            np.clip(cfg.reproj_k_sigma * sigma, cfg.reproj_min_px, cfg.reproj_px), dtype=np.float64
        )

    def _adapt_sigma(self, res: _Views, ok: BoolArray, w: FloatArray) -> None:
        """Blob noise from the residuals: E[Σ r²] = σ² (2N − 3) for N views; pooled over the points without a
        merged view, smoothed over frames."""
        if not self.config.adapt_sigma:
            return
        ok = ok & np.all(~res.used | (w >= self.sigma_px**-2 * 0.999), axis=1)
        dof = 2 * res.n_views[ok] - 3
        if dof.sum() < 4:
            return
        sq = np.nansum(np.where(res.used[ok], res.err[ok], 0.0) ** 2)
        est = float(sq / dof.sum())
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
        self._pair_stats(m)
        lost = np.flatnonzero(self.alive & (self.since > self._max_predict))
        if k == 0 or lost.size == 0 or m.size == 0:
            return
        ok = self.snap_ok[lost] & measured[None, :]  # (L, n) neighbours then and now
        d = np.linalg.norm(self.snap[lost] - self.last_p[lost, None], axis=2)
        # Rigid partners first (least varying distance), then the nearest markers of the snapshot.
        std = self.pair_std()[lost]
        key = np.where(std <= self.config.rigid_std_mm, std, 1e6 + d)
        key = np.where(ok, key, _INF)
        order = np.argsort(key, axis=1)[:, :k]
        sel = np.zeros_like(ok)
        np.put_along_axis(sel, order, True, axis=1)
        sel &= ok
        cnt = sel.sum(axis=1)
        has = cnt > 0
        if not has.any():
            return
        lost, sel, cnt = lost[has], sel[has], cnt[has]
        w = sel / cnt[:, None]
        a = self.snap[lost]  # (L, n, 3) then
        b = np.broadcast_to(self.x[None, :, :3], a.shape)  # now
        ca, cb = np.einsum("ln,lni->li", w, a), np.einsum("ln,lni->li", w, b)
        H = np.einsum("ln,lni,lnj->lij", w, a - ca[:, None], b - cb[:, None])
        U, sv, Vt = np.linalg.svd(H)
        D = np.ones((len(lost), 3))
        D[:, 2] = np.sign(np.linalg.det(U @ Vt))
        R = np.einsum("lji,lj,lkj->lik", Vt, D, U)  # V diag(D) Uᵀ: maps then → now
        # Fewer than three neighbours, or nearly collinear ones, fix no rotation: translate only.
        rigid = (cnt >= 3) & (sv[:, 1] > 1e-3 * np.maximum(sv[:, 0], 1e-9)) & (sv[:, 1] > 100.0)
        R[~rigid] = np.eye(3)
        self.x[lost, :3] = cb + np.einsum("lij,lj->li", R, self.last_p[lost] - ca)

    def _pair_stats(self, m: IntArray) -> None:
        """Welford update of the distances between the markers `m` measured this frame (n, n) statistics."""
        if m.size < 2:
            return
        p = self.x[m, :3]
        d = np.linalg.norm(p[:, None] - p[None], axis=2)
        ix = np.ix_(m, m)
        cnt = self.pair_n[ix] + 1.0
        delta = d - self.pair_mean[ix]
        mean = self.pair_mean[ix] + delta / cnt
        self.pair_m2[ix] += delta * (d - mean)
        self.pair_mean[ix], self.pair_n[ix] = mean, cnt

    def pair_std(self) -> FloatArray:
        """σ of each pair's distance (n, n), mm; +inf for pairs seen together fewer than `rigid_min_frames`."""
        with np.errstate(divide="ignore", invalid="ignore"):
            std = np.sqrt(self.pair_m2 / np.maximum(self.pair_n - 1.0, 1.0))
        std = np.where(self.pair_n >= self.config.rigid_min_frames, std, _INF)
        np.fill_diagonal(std, _INF)
        return np.asarray(std, dtype=np.float64)

    def _remember(self, idx: IntArray, measured: BoolArray) -> None:
        """Markers `idx` were measured: keep their position and the snapshot of their measured neighbours."""
        self.last_p[idx] = self.x[idx, :3]
        self.snap[idx] = self.x[None, :, :3]
        self.snap_ok[idx] = measured[None, :]
        self.snap_ok[idx, idx] = False

    # -- acquisition ------------------------------------------------------------------------------------
    def _free_blobs(self, fr: _Frame) -> BoolArray:
        free = fr.usable.copy()
        j, c = np.nonzero(self.blob_of >= 0)
        free[c, self.blob_of[j, c]] = False
        return free

    def _candidates(self, fr: _Frame) -> tuple[_Views, IntArray]:
        """Step 6a: N-view points built from free blobs, each blob in one point. → views, blob index (K, C)."""
        cfg = self.config
        free = self._free_blobs(fr)
        cam_of, b_of = np.nonzero(free)
        n_cam = fr.uv.shape[0]
        empty = _Views(
            np.zeros((0, 3)), np.zeros((0, n_cam), bool), np.zeros((0, n_cam)), np.zeros((0, 3, 3))
        )
        if np.unique(cam_of).size < 2:
            return empty, np.zeros((0, n_cam), dtype=np.int64)
        xn = (fr.uv[cam_of, b_of] - self.cams.c[cam_of]) / self.cams.f[cam_of]
        min_sin = float(np.sin(np.radians(cfg.min_ray_angle_deg)))
        X, _gap, _i, _j = _pair_candidates(self.cams, cam_of, xn, cfg.pair_gap_mm, min_sin, cfg.min_depth_mm)
        if len(X) == 0:
            return empty, np.zeros((0, n_cam), dtype=np.int64)
        # Support: the nearest free blob of every camera within `reproj_px` of the point's projection.
        proj, _, z = self.cams.project(X)
        fuv = np.where(free[..., None], fr.uv, np.nan)  # (C, B, 2)
        dist = np.linalg.norm(proj[:, :, None, :] - fuv[:, None, :, :], axis=3)  # (C, K, B)
        dist = np.where(np.isfinite(dist), dist, _INF)
        near = np.argmin(dist, axis=2)
        ok = (np.take_along_axis(dist, near[..., None], 2)[..., 0] <= cfg.reproj_px) & (z > cfg.min_depth_mm)
        blob = np.where(ok, near, -1).T  # (K, C)
        uv = fr.uv[self._cam_index, np.maximum(blob, 0)]  # (K, C, 2)
        w = fr.weights(blob, self.sigma_px, cfg.merged_sigma_px)
        thr = self._thresholds(w)
        res = triangulate_views(self.cams, uv, blob >= 0, w, thr, 2)
        good = consistent(res, thr, 2)
        good &= (res.n_views >= 3) | (worst_ratio(res, thr) <= cfg.pair2_ratio)
        blob = np.where(res.used, blob, -1)
        mean_err = np.nanmean(np.where(res.used, res.err, np.nan), axis=1)
        score = np.where(good, res.n_views * 100.0 - np.nan_to_num(mean_err, nan=99.0), -_INF)
        keep = _select_disjoint(blob[good], score[good])
        sel = np.flatnonzero(good)[keep]  # in descending score
        if sel.size > 1:  # one marker split over disjoint blobs: keep its best-supported point only
            d = np.linalg.norm(res.X[sel][:, None] - res.X[sel][None], axis=2)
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
            d = np.linalg.norm(cand.X[:, None] - self.x[measured, :3][None], axis=2).min(axis=1)
            fresh = d > self.min_sep_mm
            cand, blob = _take(cand, fresh), blob[fresh]
        R = cand.cov + cfg.calib_sigma_mm**2 * np.eye(3)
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
        d = np.linalg.norm(X[:, None] - self._tent_p[None], axis=2)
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
        d2 = np.einsum("ski,skij,skj->sk", diff, np.linalg.inv(S), diff)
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
        self, slots: IntArray, X: FloatArray, since: int = 0
    ) -> tuple[FloatArray, IntArray, BoolArray]:
        """Marker-set constraint of candidates X (K, 3) for slots (S): the cost Σ min(z², `rigid_z2_cap`) over each
        slot's measured rigid partners, z = (|X − partner| − d̄)/σ, (S, K); the partner count (S,); and the test
        (S, K) that most partners agree (median z² ≤ 9: one partner that only looked rigid may disagree).
        Partners count when measured `since` frames ago (0: this frame). A candidate on the wrong segment fails.
        """
        cfg = self.config
        std = self.pair_std()[slots]  # (S, n)
        part = (std <= cfg.rigid_std_mm) & (self.alive & (self.since == since))[None, :]
        n_rig = np.asarray(part.sum(axis=1), dtype=np.int64)
        d = np.linalg.norm(X[None, :, None] - self.x[None, None, :, :3], axis=3)  # (1, K, n)
        var = std**2 + cfg.rigid_floor_mm**2
        z2 = (d - self.pair_mean[slots][:, None, :]) ** 2 / var[:, None, :]  # (S, K, n)
        z2 = np.where(part[:, None, :], np.minimum(z2, cfg.rigid_z2_cap), np.nan)
        z2 = np.where((n_rig == 0)[:, None, None], 0.0, z2)  # no partner: no cost, no objection
        cost = np.nansum(z2, axis=2)
        ok = np.nanmedian(z2, axis=2) <= 9.0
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
        d2 = np.einsum("ski,skij,skj->sk", diff, np.linalg.inv(S), diff)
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
        cls[idx] = MarkerClass.NEW
        self.since[idx] = 0
        self._remember(idx, self.alive & (self.since == 0))
        self.views[idx] = cand.n_views[rows]
        self.blob_of[idx] = blob[rows]

    # -- output -----------------------------------------------------------------------------------------
    def _frame(self, frame_index: int, t_ns: int, cls: NDArray[np.int8]) -> FusedFrame:
        out = cls > 0
        p = np.where(out[:, None], self.x[:, :3], np.nan)
        sigma = np.sqrt(np.diagonal(self.P[:, :3, :3], axis1=1, axis2=2))
        measured = out & (cls != MarkerClass.PREDICTED)
        self._stats.update(
            {
                "measured": int(measured.sum()),
                "predicted": int((cls == MarkerClass.PREDICTED).sum()),
                "lost": int((self.alive & ~out).sum()),
                "views_mean": float(self.views[measured].mean()) if measured.any() else 0.0,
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
        owner = np.full(fr.uv.shape[:2], -1, dtype=np.int64)  # (C, B) marker using each blob
        j, c = np.nonzero(self.blob_of >= 0)
        owner[c, self.blob_of[j, c]] = j
        keys, vals = _blob_keys(fr.px, owner)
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
