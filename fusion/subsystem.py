"""One binocular subsystem (paper §II, Fig. 1): 2D tracking in two cameras, epipolar matching, triangulation.

Owns `Subsystem` and `SubsystemConfig`. Each frame set a subsystem takes the blobs of its two cameras and emits
one `LocalTracks` message: per local track the 2D positions, the per-camera `TrackState` (0 invisible, 1 right,
2 occluded, 3 new), the 3D position from the midpoint of the two rays (the paper's "public cross line"), the
local ID and, once the fusion centre has fed it back (Step 9), the global ID. The centre's `Feedback` also gives
the fused position, which predicts where a track reappears after an occlusion.

States, as this implementation assigns them per camera:
- 1 RIGHT: the track's predicted blob was found again (continuing, unambiguous);
- 3 NEW: a blob joined the track this frame (new track, or a side re-acquired along the epipolar line);
- 2 OCCLUDED: a blob was assigned but it is ambiguous (flagged merged, claimed by two tracks' predictions, or
  inconsistent with the other camera), so its 3D position is not used (class 5);
- 0 INVISIBLE: no blob for the track in that camera.

Not here: deciding global identity or fusing subsystems (`fusion.paper`), detecting blobs (`mvcap.detection`).
Everything is vectorised over the tracks (struct-of-arrays), with `linear_sum_assignment` for the matching where two
candidates compete for a blob (otherwise every candidate pair is the assignment).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fusion.assignment import linear_sum_assignment
from mvcap import kernels
from mvcap.geometry import Rig, midpoint_two_rays
from mvcap.messages import Blobs2D, Feedback, LocalTracks, TrackState

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

GHOST_ID = -2  # Feedback global_id meaning "this local track is invalid; drop it"
_BIG = 1e9
_OCCLUDED = np.int8(TrackState.OCCLUDED)
# State of a side by "assigned" + "continues a seen blob" (0, 1 or 2; continuing implies assigned).
_STATE_OF = np.array([TrackState.INVISIBLE, TrackState.NEW, TrackState.RIGHT], dtype=np.int8)
_NAN_PX = np.full((1, 2), np.nan)  # the "no blob" row after a camera's blobs (index −1)


@dataclass(frozen=True)
class SubsystemConfig:
    """Gates of the 2D tracking and the stereo matching (pixels are distorted image pixels)."""

    gate_px: float = 8.0  # 2D association gate around a track's predicted blob
    epipolar_px: float = 2.0  # stereo match: symmetric distance to the epipolar line, undistorted px
    max_gap_mm: float = 12.0  # stereo match: largest gap between the two rays
    reacquire_px: float = 15.0  # a lost side is taken back only this close to the projected prediction
    ambiguity_px: float = 3.0  # a blob is ambiguous when a second track's prediction is this close to it
    max_coast_frames: int = 8  # a track seen in neither camera is kept this many frames
    min_depth_mm: float = 50.0  # triangulated points must be in front of both cameras


def epipolar_distance_px(E: FloatArray, xl: FloatArray, xr: FloatArray, focal_px: float) -> FloatArray:
    """Symmetric epipolar distance (NL, NR) between normalised points `xl` (NL, 2) and `xr` (NR, 2), px.

    `E` (3, 3) is the essential matrix with x_rᵀ E x_l = 0.
    """
    lines_r = xl @ E[:, :2].T + E[:, 2]  # E x_l (NL, 3), lines in the right image
    num = np.abs(lines_r[:, :2] @ xr.T + lines_r[:, 2:])  # (NL, NR)
    lines_l = xr @ E[:2] + E[2]  # Eᵀ x_r (NR, 3), lines in the left image
    nr = np.sqrt(np.add.reduce(lines_r[:, :2] * lines_r[:, :2], axis=1))
    nl = np.sqrt(np.add.reduce(lines_l[:, :2] * lines_l[:, :2], axis=1))
    if (
        nr.size
        and nl.size
        and np.minimum.reduce(nr) > 0.0
        and np.minimum.reduce(nl) > 0.0
        and np.isfinite(num).all()
    ):
        return np.asarray(0.5 * (num / nr[:, None] + num / nl[None, :]) * focal_px, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):  # a degenerate line (a point at the epipole), or NaN
        d: FloatArray = 0.5 * (num / nr[:, None] + num / nl[None, :]) * focal_px
    d[~np.isfinite(d)] = _BIG  # degenerate lines: never a match
    return d


def _filled(shape: int | tuple[int, ...], value: float, dtype: type = np.float64) -> NDArray[Any]:
    """`np.full` without its Python-level overhead (it is called dozens of times per frame set)."""
    a: NDArray[Any] = np.empty(shape, dtype=dtype)
    a.fill(value)
    return a


def pairwise_distance(a: FloatArray, b: FloatArray) -> FloatArray:
    """Euclidean distances (A, B) between the rows of `a` (A, K) and `b` (B, K).

    The same arithmetic as `np.linalg.norm(a[:, None] - b[None], axis=2)` (squares added column by column, in
    order), without reducing over a length-K last axis, which numpy does slowly.
    """
    if kernels.active():  # the compiled kernel; the code below is its reference (the same bits)
        return kernels.pairwise_distance(a, b)
    d = a[:, :1] - b[:, 0]
    total = d * d
    for k in range(1, a.shape[1]):
        d = a[:, k : k + 1] - b[:, k]
        total += d * d
    return np.asarray(np.sqrt(total), dtype=np.float64)


def _uncontested(valid: BoolArray) -> tuple[IntArray, IntArray] | None:
    """Every candidate pair of `valid` (R, C) when no two compete for a row or a column, else None."""
    r, c = valid.nonzero()  # row-major: ascending rows, as linear_sum_assignment returns them
    k = r.size
    if k <= 1 or (
        np.count_nonzero(np.logical_or.reduce(valid, axis=0)) == k
        and np.count_nonzero(np.logical_or.reduce(valid, axis=1)) == k
    ):
        return r, c
    return None


def gated_assignment(cost: FloatArray, gate: float) -> tuple[IntArray, IntArray]:
    """Hungarian assignment on `cost` (R, C) ≥ 0 (NaN, inf = never) keeping only pairs with cost ≤ gate.

    Returns row and col indices. Without competition (no row or column with two candidates) every candidate
    pair is the assignment, found without `linear_sum_assignment`.
    """
    valid = cost <= gate  # NaN and inf compare False
    free = _uncontested(valid)
    if free is not None:
        return free
    c = np.where(valid, cost, _BIG)
    rows, cols = linear_sum_assignment(c)
    keep = c[rows, cols] <= gate
    return rows[keep].astype(np.int64), cols[keep].astype(np.int64)


def _merged_flags(merged: NDArray[Any], n: int) -> BoolArray:
    """A camera's `Blobs2D.merged` as bools (n,), all False when the detector gave none."""
    if merged.size != n:
        return np.zeros(n, dtype=bool)
    return merged if merged.dtype == np.bool_ else merged.astype(bool)


def _free_indices(n: int, taken: IntArray) -> IntArray:
    """Indices 0..n-1 not in `taken` (−1 = none), ascending: `np.setdiff1d` by a mask, ~10× cheaper here."""
    used = np.zeros(n + 1, dtype=bool)
    used[taken] = True  # −1 lands on the extra last slot
    return (~used[:n]).nonzero()[0]


class Subsystem:
    """A binocular pair of cameras `cameras = (left, right)` (rig indices) tracking markers on its own.

    Per track (M rows, struct-of-arrays): `uv` (M, 2, 2) is NaN exactly where `side_age` (M, 2) is 0 (a side not
    seen in the last frame); the hot path relies on it.
    """

    def __init__(
        self, subsystem_id: int, rig: Rig, cameras: tuple[int, int], config: SubsystemConfig | None = None
    ) -> None:
        self.subsystem_id = subsystem_id
        self.cameras = cameras
        self.cam = (rig.cameras[cameras[0]], rig.cameras[cameras[1]])
        self.config = config or SubsystemConfig()
        cl, cr = self.cam
        r_rel = cr.R @ cl.R.T
        t_rel = cr.t_mm - r_rel @ cl.t_mm
        tx = np.array([[0, -t_rel[2], t_rel[1]], [t_rel[2], 0, -t_rel[0]], [-t_rel[1], t_rel[0], 0]])
        self.E = tx @ r_rel
        self.focal_px = float(np.mean([cl.K[0, 0], cl.K[1, 1], cr.K[0, 0], cr.K[1, 1]]))
        # Per-pair constants of the hot path (the Camera properties recompute them on every call).
        self._R = (cl.R, cr.R)
        self._RT = (cl.R.T, cr.R.T)  # the views `Camera.to_camera` multiplies by
        self._t_mm = (cl.t_mm, cr.t_mm)
        self._center_mm = (cl.center_mm, cr.center_mm)
        # Depth (K, 2) of points p (K, 3) in both cameras: p @ _depth_rows + _depth_t_mm.
        self._depth_rows = np.stack([cl.R[2], cr.R[2]], axis=1)
        self._depth_t_mm = np.array([cl.t_mm[2], cr.t_mm[2]])
        # Cameras without distortion are projected here, with `Camera.project`'s arithmetic; others by it.
        self._pinhole = tuple(c.dist.size in (0, 4, 5, 8) and not np.any(c.dist) for c in self.cam)
        self._f_px = tuple(np.array([c.K[0, 0], c.K[1, 1]]) for c in self.cam)
        self._c_px = tuple(np.array([c.K[0, 2], c.K[1, 2]]) for c in self.cam)
        self.reset()

    # -- state ------------------------------------------------------------------------------------------
    def reset(self) -> None:
        self._next_id = 0
        self.local_id = np.zeros(0, dtype=np.int64)
        self.global_id = np.zeros(0, dtype=np.int64)
        self.uv = np.zeros((0, 2, 2))  # last blob per side, distorted px (NaN = not seen now)
        self.uv_vel = np.zeros((0, 2, 2))  # px / frame
        self.side_age = np.zeros((0, 2), dtype=np.int64)  # consecutive frames seen per side
        self.coast = np.zeros(0, dtype=np.int64)  # frames seen in neither camera
        self.p = np.zeros((0, 3))  # own 3D estimate, mm (triangulated or coasted)
        self.v = np.zeros((0, 3))  # mm / frame
        self.p_frame = np.zeros(0, dtype=np.int64)  # frame of the last triangulation
        self.fb_p = np.zeros((0, 3))  # last fed-back fused position, mm
        self.fb_v = np.zeros((0, 3))  # mm / frame from consecutive feedback
        self.fb_frame = np.zeros(0, dtype=np.int64)
        self.frame_index = -1

    def __len__(self) -> int:
        return int(self.local_id.shape[0])

    def _keep(self, mask: BoolArray) -> None:
        for name in ("local_id", "global_id", "uv", "uv_vel", "side_age", "coast", "p", "v", "p_frame"):
            setattr(self, name, getattr(self, name)[mask])
        for name in ("fb_p", "fb_v", "fb_frame"):
            setattr(self, name, getattr(self, name)[mask])

    def _append(self, uv: FloatArray, p: FloatArray, frame_index: int) -> None:
        k = len(uv)
        if k == 0:
            return
        self.local_id = np.concatenate([self.local_id, np.arange(self._next_id, self._next_id + k)])
        self._next_id += k
        self.global_id = np.concatenate([self.global_id, _filled(k, -1, np.int64)])
        self.uv = np.concatenate([self.uv, uv])
        self.uv_vel = np.concatenate([self.uv_vel, np.zeros((k, 2, 2))])
        self.side_age = np.concatenate([self.side_age, np.zeros((k, 2), dtype=np.int64)])
        self.coast = np.concatenate([self.coast, np.zeros(k, dtype=np.int64)])
        self.p = np.concatenate([self.p, p])
        self.v = np.concatenate([self.v, np.zeros((k, 3))])
        self.p_frame = np.concatenate([self.p_frame, _filled(k, frame_index, np.int64)])
        self.fb_p = np.concatenate([self.fb_p, _filled((k, 3), np.nan)])
        self.fb_v = np.concatenate([self.fb_v, np.zeros((k, 3))])
        self.fb_frame = np.concatenate([self.fb_frame, _filled(k, -(10**9), np.int64)])

    # -- feedback (Step 9) ------------------------------------------------------------------------------
    def apply_feedback(self, fb: Feedback) -> None:
        """Step 9: take the global IDs and fused positions from the fusion centre.

        A local track named `GHOST_ID` is dropped; a global ID moved to another local track is cleared from the
        track that held it, so a subsystem never carries one global ID twice.
        """
        if len(self) == 0 or fb.local_id.size == 0:
            return
        m = len(self)
        if fb.local_id.shape == (m,) and np.count_nonzero(fb.local_id == self.local_id) == m:
            # The usual case: the feedback names every track, in order, so no ID can be left on another one.
            gids, p_fb = fb.global_id, fb.p_mm
            is_ghost = gids == GHOST_ID
            n_ghost = np.count_nonzero(is_ghost)
            self.global_id = (
                np.where(is_ghost, -1, gids).astype(np.int64, copy=False)
                if n_ghost
                else np.array(gids, dtype=np.int64)
            )
            fresh = self.fb_frame == fb.frame_index - 1
            has = np.logical_and.reduce(np.isfinite(p_fb), axis=1)
            new_v = p_fb - self.fb_p
            self.fb_v = np.where((fresh & has)[:, None] & np.isfinite(new_v), new_v, 0.0)
            self.fb_p = np.array(p_fb, dtype=np.float64)
            self.fb_frame = np.where(has, fb.frame_index, self.fb_frame)
            if n_ghost:
                self._keep(~is_ghost)
            return
        self._apply_partial_feedback(fb)

    def _apply_partial_feedback(self, fb: Feedback) -> None:
        """`apply_feedback` for a feedback naming some of the tracks, in any order."""
        order = np.argsort(self.local_id)
        pos = np.minimum(np.searchsorted(self.local_id, fb.local_id, sorter=order), len(self) - 1)
        rows = order[pos]
        found = self.local_id[rows] == fb.local_id
        rows, gids, p_fb = rows[found], fb.global_id[found], fb.p_mm[found]
        named = gids[gids >= 0]
        moved = np.logical_or.reduce(self.global_id[:, None] == named[None, :], axis=1)
        moved[rows] = False
        self.global_id[moved] = -1
        self.global_id[rows] = np.where(gids == GHOST_ID, -1, gids)
        fresh = self.fb_frame[rows] == fb.frame_index - 1
        has = np.logical_and.reduce(np.isfinite(p_fb), axis=1)
        new_v = p_fb - self.fb_p[rows]
        self.fb_v[rows] = np.where((fresh & has)[:, None] & np.isfinite(new_v), new_v, 0.0)
        self.fb_p[rows] = p_fb
        self.fb_frame[rows] = np.where(has, fb.frame_index, self.fb_frame[rows])
        is_ghost = gids == GHOST_ID
        if is_ghost.any():
            keep = np.ones(len(self), dtype=bool)
            keep[rows[is_ghost]] = False
            self._keep(keep)

    # -- one frame --------------------------------------------------------------------------------------
    def _predict(self, frame_index: int) -> tuple[FloatArray, FloatArray]:
        """Predicted 3D position (M, 3) and predicted blob per side (M, 2, 2) for this frame."""
        use_fb = self.fb_frame == frame_index - 1  # the centre's position of the last frame, + its velocity
        n_fb = np.count_nonzero(use_fb)
        if n_fb == len(use_fb):
            p_pred = self.fb_p + self.fb_v
        else:
            own = self.p + self.v * (frame_index - self.p_frame).astype(np.float64)[:, None]
            p_pred = own if n_fb == 0 else np.where(use_fb[:, None], self.fb_p + self.fb_v, own)
        uv_pred = self.uv + self.uv_vel  # NaN where a side was not seen (`uv` is NaN there)
        unseen = self.side_age == 0
        if not np.count_nonzero(unseen):
            return p_pred, uv_pred
        rest = unseen & np.isfinite(p_pred[:, :1])  # unseen sides: project the 3D prediction
        for s in (0, 1):
            rows = rest[:, s].nonzero()[0]
            if rows.size:
                self._project_rows(s, p_pred.take(rows, axis=0), rows, uv_pred)
        return p_pred, uv_pred

    def _project_rows(self, s: int, p_mm: FloatArray, rows: IntArray, uv_out: FloatArray) -> None:
        """Project points (K, 3) in front of camera side `s` into `uv_out[rows, s]` (M, 2, 2), distorted px."""
        if self._pinhole[s]:
            p_cam_mm = p_mm @ self._RT[s] + self._t_mm[s]  # `Camera.to_camera`, then its pinhole projection
            ok = p_cam_mm[:, 2] > self.config.min_depth_mm
            if ok.all():
                uv_out[rows, s] = p_cam_mm[:, :2] / p_cam_mm[:, 2:] * self._f_px[s] + self._c_px[s]
            elif ok.any():
                uv_out[rows[ok], s] = p_cam_mm[ok, :2] / p_cam_mm[ok, 2:] * self._f_px[s] + self._c_px[s]
            return
        ok = p_mm @ self._depth_rows[:, s] + self._depth_t_mm[s] > self.config.min_depth_mm
        if ok.any():
            uv_out[rows[ok], s] = self.cam[s].project(p_mm[ok])

    def _track_side(
        self,
        s: int,
        uv_pred: FloatArray,
        blobs_px: FloatArray,
        merged: BoolArray,
        idx: IntArray,
        amb: BoolArray,
    ) -> None:
        """Assign blobs (B, 2) to the tracks' predictions (M, 2) of side `s`: identified tracks first.

        Writes the blob per track into `idx[:, s]` (M, 2) and whether it is ambiguous into `amb[:, s]`.
        """
        m, b = len(uv_pred), len(blobs_px)
        if m == 0 or b == 0:
            return
        d = pairwise_distance(uv_pred, blobs_px)  # (M, B) px; NaN for a track with no prediction
        gate = self.config.gate_px
        pairs = _uncontested(d <= gate)
        if pairs is not None:
            # No blob is within the gate of two predictions (nor a track of two blobs): every candidate is
            # taken, whatever the groups; and since ambiguity_px ≤ gate_px no other prediction claims the blob.
            r, c = pairs
            idx[r, s] = c
            if self.config.ambiguity_px <= gate:
                if np.count_nonzero(merged):
                    amb[r, s] = merged.take(c)
                return
        else:
            self._assign_contested(s, d, idx)
        close = d <= self.config.ambiguity_px
        claims = np.add.reduce(close, axis=0)  # tracks whose prediction is close to each blob
        rows = (idx[:, s] >= 0).nonzero()[0]
        blob = idx[rows, s]
        amb[rows, s] = (claims[blob] > close[rows, blob]) | merged[blob]

    def _assign_contested(self, s: int, d: FloatArray, idx: IntArray) -> None:
        """Hungarian assignment of tracks to blobs by distance `d` (M, B): identified tracks first."""
        gate = self.config.gate_px
        named = self.global_id >= 0
        n_named = int(np.count_nonzero(named))
        if n_named in (0, len(d)):  # one group: every track against every blob
            r, c = gated_assignment(d, gate)
            idx[r, s] = c
            return
        free = _filled(d.shape[1], True, np.bool_)
        for group in (named, ~named):
            rows_all = group.nonzero()[0]
            cols_all = free.nonzero()[0]
            if cols_all.size == 0:
                continue
            r, c = gated_assignment(d[rows_all][:, cols_all], gate)
            idx[rows_all[r], s] = cols_all[c]
            free[cols_all[c]] = False

    def _reacquire(
        self,
        idx: IntArray,
        uv_pred: FloatArray,
        norm: tuple[FloatArray, FloatArray],
        px: tuple[FloatArray, FloatArray],
    ) -> None:
        """Take back a lost side along the epipolar line of the seen side, near the projected prediction.

        `idx` (M, 2) is the blob per track and side (−1 = none); updated in place.
        """
        seen = idx >= 0
        one = seen[:, 0] != seen[:, 1]
        if not np.count_nonzero(one):  # every track is seen in both cameras or in neither
            return
        for s in (0, 1):
            o = 1 - s
            # Seen on side s only (side o is not changed by the loop for the other side), with a prediction on o.
            rows = (one & seen[:, s] & np.isfinite(uv_pred[:, o, 0])).nonzero()[0]
            if rows.size == 0:
                continue
            free = _free_indices(len(px[o]), idx[:, o])
            if free.size == 0:
                continue
            near = pairwise_distance(uv_pred[rows, o], px[o].take(free, axis=0)) <= self.config.reacquire_px
            if not np.count_nonzero(near):  # no free blob near any projected prediction
                continue
            seen_norm = norm[s].take(idx[rows, s], axis=0)
            if s == 0:
                cost = epipolar_distance_px(self.E, seen_norm, norm[o].take(free, axis=0), self.focal_px)
            else:
                cost = epipolar_distance_px(self.E, norm[o].take(free, axis=0), seen_norm, self.focal_px).T
            cost = np.where(near, cost, _BIG)
            r, c = gated_assignment(cost, self.config.epipolar_px)
            idx[rows[r], o] = free[c]

    def _triangulate(self, norm_l: FloatArray, norm_r: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Cross-line triangulation of matched normalised points (K, 2) each → points (K, 3), gap (K,) mm.

        The gap is inf where the rays are near-parallel or the point is not in front of both cameras.
        """
        if len(norm_l) == 0:
            return np.zeros((0, 3)), np.zeros(0)
        (rl, rr), (ol, orr) = self._R, self._center_mm
        # World directions of the rays through (x, y, 1) in each camera: (x, y, 1) @ R, not normalised.
        p, gap, _, _ = midpoint_two_rays(ol, norm_l @ rl[:2] + rl[2], orr, norm_r @ rr[:2] + rr[2])
        # A NaN point has a NaN gap too, so its NaN depth (compares False) changes nothing.
        ok = np.logical_and.reduce(p @ self._depth_rows + self._depth_t_mm > self.config.min_depth_mm, axis=1)
        if np.count_nonzero(ok) < len(ok):  # (a NaN gap has a NaN point, so `ok` is False there too)
            gap = np.where(ok, gap, np.inf)
        return p, gap

    def _new_tracks(
        self,
        idx: IntArray,
        norm: tuple[FloatArray, FloatArray],
        px: tuple[FloatArray, FloatArray],
        frame_index: int,
    ) -> IntArray:
        """Stereo-match the blobs no track took (epipolar constraint, Hungarian) and open new local tracks.

        Returns `idx` (M', 2) with the new tracks' rows appended.
        """
        free_l = _free_indices(len(px[0]), idx[:, 0])
        free_r = _free_indices(len(px[1]), idx[:, 1])
        if free_l.size == 0 or free_r.size == 0:
            return idx
        cost = epipolar_distance_px(self.E, norm[0][free_l], norm[1][free_r], self.focal_px)
        r, c = gated_assignment(cost, self.config.epipolar_px)
        if r.size == 0:
            return idx
        bl, br = free_l[r], free_r[c]
        p, gap = self._triangulate(norm[0][bl], norm[1][br])
        ok = gap <= self.config.max_gap_mm
        if not ok.all():
            bl, br, p = bl[ok], br[ok], p[ok]
            if bl.size == 0:
                return idx
        uv = np.empty((bl.size, 2, 2))
        uv[:, 0], uv[:, 1] = px[0][bl], px[1][br]
        self._append(uv, p, frame_index)
        new = np.empty((bl.size, 2), dtype=np.int64)
        new[:, 0], new[:, 1] = bl, br
        return np.concatenate([idx, new])

    def step(
        self,
        left: Blobs2D,
        right: Blobs2D,
        frame_index: int,
        t_ns: int,
        norm: tuple[FloatArray, FloatArray] | None = None,
    ) -> LocalTracks:
        """Track one frame set. `norm` optionally gives the blobs' undistorted normalised coordinates (N, 2)."""
        px = (left.xy_px.reshape(-1, 2), right.xy_px.reshape(-1, 2))
        if norm is None:
            norm = (self.cam[0].undistort(px[0]), self.cam[1].undistort(px[1]))
        merged = (_merged_flags(left.merged, len(px[0])), _merged_flags(right.merged, len(px[1])))
        n_before = len(self)
        p_pred, uv_pred = self._predict(frame_index)
        idx = _filled((n_before, 2), -1, np.int64)  # blob per track and side, −1 = none
        amb = np.zeros((n_before, 2), dtype=bool)  # the side's blob is ambiguous
        self._track_side(0, uv_pred[:, 0], px[0], merged[0], idx, amb)
        self._track_side(1, uv_pred[:, 1], px[1], merged[1], idx, amb)
        self._reacquire(idx, uv_pred, norm, px)
        idx = self._new_tracks(idx, norm, px, frame_index)
        if len(self) > n_before:
            amb = np.concatenate([amb, np.zeros((len(self) - n_before, 2), dtype=bool)])
            p_pred = np.concatenate([p_pred, self.p[n_before:]])
        state, p_out, gap_out = self._update(idx, amb, norm, px, p_pred, frame_index)
        out = LocalTracks(
            subsystem_id=self.subsystem_id,
            cameras=self.cameras,
            frame_index=frame_index,
            t_ns=t_ns,
            local_id=self.local_id.copy(),
            global_id=self.global_id.copy(),
            state=state,
            uv_px=self.uv,  # a new array every frame (`_update`), never written in place
            p_mm=p_out,
            residual_mm=gap_out,
        )
        self._drop_dead()
        self.frame_index = frame_index
        return out

    def _update(
        self,
        idx: IntArray,
        amb: BoolArray,
        norm: tuple[FloatArray, FloatArray],
        px: tuple[FloatArray, FloatArray],
        p_pred: FloatArray,
        frame_index: int,
    ) -> tuple[NDArray[np.int8], FloatArray, FloatArray]:
        """Set states, 2D and 3D of every track from this frame's assignment `idx` (M, 2). → state, p, gap."""
        m = len(self)
        assigned = idx >= 0  # (M, 2)
        rows = (assigned[:, 0] & assigned[:, 1]).nonzero()[0]
        p_out, gap_out = self._triangulate_rows(rows, idx, amb, norm)

        cont = assigned & (self.side_age > 0)  # (M, 2): the side continues a seen blob
        state = _STATE_OF.take(assigned.view(np.int8) + cont.view(np.int8))
        if np.count_nonzero(amb):
            state[amb] = _OCCLUDED  # `amb` is only ever set on assigned sides
        new_uv = np.empty((m, 2, 2))
        for s in (0, 1):  # a NaN row after the blobs stands for "no blob" (idx −1)
            new_uv[:, s] = np.concatenate((px[s], _NAN_PX)).take(idx[:, s], axis=0)
        self.uv_vel = np.where(cont[:, :, None], new_uv - self.uv, 0.0)
        self.uv = new_uv
        self.side_age = (self.side_age + 1) * assigned
        self._update_3d(np.isfinite(p_out[:, 0]), p_out, p_pred, assigned, frame_index)
        return state, p_out, gap_out

    def _triangulate_rows(
        self, rows: IntArray, idx: IntArray, amb: BoolArray, norm: tuple[FloatArray, FloatArray]
    ) -> tuple[FloatArray, FloatArray]:
        """3D point (M, 3) and ray gap (M,) of the tracks `rows` seen in both cameras (NaN for the others).

        An inconsistent pair (rays too far apart) gets no 3D point this frame and both its sides are marked
        ambiguous in `amb` (M, 2), so they are occluded.
        """
        m = len(idx)
        if rows.size == 0:
            return _filled((m, 3), np.nan), _filled(m, np.nan)
        pair = idx.take(rows, axis=0)
        p, gap = self._triangulate(norm[0].take(pair[:, 0], axis=0), norm[1].take(pair[:, 1], axis=0))
        bad = gap > self.config.max_gap_mm
        if np.count_nonzero(bad):
            amb[rows[bad]] = True
            good = ~bad
            rows, p, gap = rows[good], p[good], gap[good]
        elif rows.size == m:
            return p, gap
        p_out, gap_out = _filled((m, 3), np.nan), _filled(m, np.nan)
        p_out[rows], gap_out[rows] = p, gap
        return p_out, gap_out

    def _update_3d(
        self, tri: BoolArray, p_out: FloatArray, p_pred: FloatArray, assigned: BoolArray, frame_index: int
    ) -> None:
        """Own 3D track: velocity from consecutive triangulations (`tri` (M,)), else coast on the prediction."""
        tri_c = tri[:, None]
        since = frame_index - self.p_frame
        recent = ((since <= 3) & np.isfinite(self.p[:, 0]))[:, None]  # (a row of `p` is all NaN or finite)
        # v for a triangulated track: (p − p_last) / frames when the last is recent, else 0 (finite either way).
        v_new = np.where(recent, (p_out - self.p) / np.maximum(since, 1).astype(np.float64)[:, None], 0.0)
        self.v = np.where(tri_c, v_new, self.v)
        pred_ok = np.isfinite(p_pred)
        self.p = np.where(tri_c, p_out, np.where(pred_ok, p_pred, self.p))
        self.p_frame = np.where(tri | pred_ok[:, 0], frame_index, self.p_frame)
        self.coast = np.where(assigned[:, 0] | assigned[:, 1], 0, self.coast + 1)

    def _drop_dead(self) -> None:
        dead = self.coast > self.config.max_coast_frames
        if np.count_nonzero(dead):
            self._keep(~dead)
