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
Everything is vectorised over the tracks (struct-of-arrays), with `linear_sum_assignment` for the matching.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment

from mvcap.geometry import Rig, midpoint_two_rays
from mvcap.messages import Blobs2D, Feedback, LocalTracks, TrackState

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

GHOST_ID = -2  # Feedback global_id meaning "this local track is invalid; drop it"
_BIG = 1e9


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
    hl = _homogeneous(xl)
    hr = _homogeneous(xr)
    lines_r = hl @ E.T  # E x_l, lines in the right image
    num = np.abs(lines_r @ hr.T)  # (NL, NR)
    lines_l = hr @ E  # Eᵀ x_r, lines in the left image
    nr = np.sqrt(np.add.reduce(lines_r[:, :2] * lines_r[:, :2], axis=1))[:, None]
    nl = np.sqrt(np.add.reduce(lines_l[:, :2] * lines_l[:, :2], axis=1))[None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        d: FloatArray = 0.5 * (num / nr + num / nl) * focal_px
    d[~np.isfinite(d)] = _BIG  # degenerate lines: never a match
    return d


def _homogeneous(xy: FloatArray) -> FloatArray:
    """(N, 2) → (N, 3) with a column of ones."""
    h = np.empty((len(xy), 3))
    h[:, :2] = xy
    h[:, 2] = 1.0
    return h


def _filled(shape: int | tuple[int, ...], value: float, dtype: type = np.float64) -> NDArray[Any]:
    """`np.full` without its Python-level overhead (it is called dozens of times per frame set)."""
    a: NDArray[Any] = np.empty(shape, dtype=dtype)
    a.fill(value)
    return a


def gated_assignment(cost: FloatArray, gate: float) -> tuple[IntArray, IntArray]:
    """Hungarian assignment on `cost` (R, C) keeping only pairs with cost ≤ gate. Returns row and col indices."""
    valid = np.isfinite(cost) & (cost <= gate)
    r, c_idx = np.nonzero(valid)  # row-major: ascending rows, as linear_sum_assignment returns them
    if r.size <= 1 or (np.add.reduce(valid, axis=0).max() <= 1 and np.add.reduce(valid, axis=1).max() <= 1):
        # No two candidates compete for a row or a column: the assignment is every candidate pair.
        return r.astype(np.int64), c_idx.astype(np.int64)
    c = np.where(valid, cost, _BIG)
    rows, cols = linear_sum_assignment(c)
    keep = c[rows, cols] <= gate
    return rows[keep].astype(np.int64), cols[keep].astype(np.int64)


def _free_indices(n: int, taken: IntArray) -> IntArray:
    """Indices 0..n-1 not in `taken` (−1 = none), ascending: `np.setdiff1d` by a mask, ~10× cheaper here."""
    free = _filled(n, True, np.bool_)
    free[taken[taken >= 0]] = False
    return free.nonzero()[0]


def _rays_world(R: FloatArray, xy_norm: FloatArray) -> FloatArray:
    """Unit world directions (N, 3) of normalised image points (N, 2) for a camera of rotation `R`."""
    d = _homogeneous(xy_norm) @ R
    return np.asarray(d / np.sqrt(np.add.reduce(d * d, axis=1))[:, None], dtype=np.float64)


class Subsystem:
    """A binocular pair of cameras `cameras = (left, right)` (rig indices) tracking markers on its own."""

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
        self._center_mm = (cl.center_mm, cr.center_mm)
        self._depth_row = (cl.R[2].copy(), cr.R[2].copy())
        self._depth_t = (float(cl.t_mm[2]), float(cr.t_mm[2]))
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
        if fb.local_id.shape == self.local_id.shape and np.array_equal(fb.local_id, self.local_id):
            rows, gids, p_fb = np.arange(len(self)), fb.global_id, fb.p_mm  # the usual case: the same tracks
        else:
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
        use_fb = self.fb_frame == frame_index - 1
        steps = (frame_index - self.p_frame).astype(np.float64)[:, None]
        own = self.p + self.v * steps
        p_pred = np.where(use_fb[:, None], self.fb_p + self.fb_v, own)
        seen = self.side_age > 0  # (M, 2)
        uv_pred = np.where(seen[:, :, None], self.uv + self.uv_vel, np.nan)
        rest = ~seen & np.isfinite(p_pred[:, 0])[:, None]
        if not rest.any():
            return p_pred, uv_pred
        for s in (0, 1):
            rows = rest[:, s].nonzero()[0]
            if rows.size == 0:
                continue
            p_rows = p_pred[rows]
            depth = p_rows @ self._depth_row[s] + self._depth_t[s]
            ok = depth > self.config.min_depth_mm
            if ok.any():
                uv_pred[rows[ok], s] = self.cam[s].project(p_rows[ok])
        return p_pred, uv_pred

    def _track_side(
        self, uv_pred: FloatArray, blobs_px: FloatArray, merged: BoolArray
    ) -> tuple[IntArray, BoolArray]:
        """Assign blobs (B, 2) to the tracks' predictions (M, 2): identified tracks first. → blob per track, ambiguous."""
        m, b = len(uv_pred), len(blobs_px)
        idx = _filled(m, -1, np.int64)
        ambiguous = np.zeros(m, dtype=bool)
        if m == 0 or b == 0:
            return idx, ambiguous
        diff = uv_pred[:, None, :] - blobs_px[None, :, :]
        d = np.sqrt(np.add.reduce(diff * diff, axis=2))  # (M, B) px; NaN for a track with no prediction
        gate = self.config.gate_px
        named = self.global_id >= 0
        n_named = int(np.count_nonzero(named))
        if n_named in (0, m):  # one group: every track against every blob
            r, c = gated_assignment(d, gate)
            idx[r] = c
        else:
            free = _filled(b, True, np.bool_)
            for group in (named, ~named):
                rows_all = group.nonzero()[0]
                cols_all = free.nonzero()[0]
                if cols_all.size == 0:
                    continue
                r, c = gated_assignment(d[rows_all][:, cols_all], gate)
                idx[rows_all[r]] = cols_all[c]
                free[cols_all[c]] = False
        close = d <= self.config.ambiguity_px
        claims = close.sum(axis=0)  # tracks whose prediction is close to each blob
        rows = (idx >= 0).nonzero()[0]
        blob = idx[rows]
        ambiguous[rows] = (claims[blob] > close[rows, blob]) | merged[blob]
        return idx, ambiguous

    def _reacquire(
        self,
        idx: list[IntArray],
        uv_pred: FloatArray,
        norm: tuple[FloatArray, FloatArray],
        px: tuple[FloatArray, FloatArray],
    ) -> BoolArray:
        """Take back a lost side along the epipolar line of the seen side, near the projected prediction."""
        reacquired = np.zeros(len(self), dtype=bool)
        if not ((idx[0] >= 0) != (idx[1] >= 0)).any():  # every track is seen in both cameras or in neither
            return reacquired
        for s in (0, 1):
            o = 1 - s
            rows = ((idx[s] >= 0) & (idx[o] < 0) & np.isfinite(uv_pred[:, o, 0])).nonzero()[0]
            if rows.size == 0:
                continue
            free = _free_indices(len(px[o]), idx[o])
            if free.size == 0:
                continue
            seen_norm = norm[s][idx[s][rows]]
            if s == 0:
                cost = epipolar_distance_px(self.E, seen_norm, norm[o][free], self.focal_px)
            else:
                cost = epipolar_distance_px(self.E, norm[o][free], seen_norm, self.focal_px).T
            near = np.linalg.norm(uv_pred[rows, o][:, None, :] - px[o][free][None, :, :], axis=2)
            cost = np.where(near <= self.config.reacquire_px, cost, _BIG)
            r, c = gated_assignment(cost, self.config.epipolar_px)
            idx[o][rows[r]] = free[c]
            reacquired[rows[r]] = True
        return reacquired

    def _triangulate(self, norm_l: FloatArray, norm_r: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Cross-line triangulation of matched normalised points (K, 2) each → points (K, 3), gap (K,) mm."""
        if len(norm_l) == 0:
            return np.zeros((0, 3)), np.zeros(0)
        (rl, rr), (ol, orr) = self._R, self._center_mm
        p, gap = midpoint_two_rays(ol, _rays_world(rl, norm_l), orr, _rays_world(rr, norm_r))
        # A NaN point has a NaN gap too, so its NaN depth (compares False) changes nothing.
        min_depth = self.config.min_depth_mm
        ok = (p @ self._depth_row[0] + self._depth_t[0] > min_depth) & (
            p @ self._depth_row[1] + self._depth_t[1] > min_depth
        )
        gap = np.where(ok & np.isfinite(gap), gap, np.inf)
        return p, gap

    def _new_tracks(
        self,
        idx: list[IntArray],
        norm: tuple[FloatArray, FloatArray],
        px: tuple[FloatArray, FloatArray],
        frame_index: int,
    ) -> int:
        """Stereo-match the blobs no track took (epipolar constraint, Hungarian) and open new local tracks."""
        free_l = _free_indices(len(px[0]), idx[0])
        free_r = _free_indices(len(px[1]), idx[1])
        if free_l.size == 0 or free_r.size == 0:
            return 0
        cost = epipolar_distance_px(self.E, norm[0][free_l], norm[1][free_r], self.focal_px)
        r, c = gated_assignment(cost, self.config.epipolar_px)
        bl, br = free_l[r], free_r[c]
        p, gap = self._triangulate(norm[0][bl], norm[1][br])
        ok = gap <= self.config.max_gap_mm
        bl, br, p = bl[ok], br[ok], p[ok]
        n_old = len(self)
        self._append(np.stack([px[0][bl], px[1][br]], axis=1), p, frame_index)
        for s, b in ((0, bl), (1, br)):
            idx[s] = np.concatenate([idx[s], b])
        self.side_age[n_old:] = 0
        return int(ok.sum())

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
        merged = tuple(
            (b.merged if b.merged.dtype == np.bool_ else b.merged.astype(bool))
            if b.merged.size == len(b)
            else np.zeros(len(b), dtype=bool)
            for b in (left, right)
        )
        p_pred, uv_pred = self._predict(frame_index)
        idx_l, amb_l = self._track_side(uv_pred[:, 0], px[0], merged[0])
        idx_r, amb_r = self._track_side(uv_pred[:, 1], px[1], merged[1])
        idx = [idx_l, idx_r]
        self._reacquire(idx, uv_pred, norm, px)
        n_before = len(self)
        self._new_tracks(idx, norm, px, frame_index)
        amb = np.zeros((len(self), 2), dtype=bool)
        amb[:n_before, 0], amb[:n_before, 1] = amb_l, amb_r
        if len(self) > n_before:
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
            uv_px=self.uv.copy(),
            p_mm=p_out,
            residual_mm=gap_out,
        )
        self._drop_dead()
        self.frame_index = frame_index
        return out

    def _update(
        self,
        idx: list[IntArray],
        amb: BoolArray,
        norm: tuple[FloatArray, FloatArray],
        px: tuple[FloatArray, FloatArray],
        p_pred: FloatArray,
        frame_index: int,
    ) -> tuple[NDArray[np.int8], FloatArray, FloatArray]:
        """Set states, 2D and 3D of every track from this frame's assignment. Returns state, p, gap."""
        m = len(self)
        a_l, a_r = idx[0] >= 0, idx[1] >= 0
        assigned = np.stack([a_l, a_r], axis=1)  # (M, 2)
        p_out = _filled((m, 3), np.nan)
        gap_out = _filled(m, np.nan)
        rows = (a_l & a_r).nonzero()[0]
        if rows.size:
            p, gap = self._triangulate(norm[0][idx[0][rows]], norm[1][idx[1][rows]])
            bad = gap > self.config.max_gap_mm
            # An inconsistent pair (rays too far apart): both sides are ambiguous (occluded), no 3D this frame.
            amb[rows[bad]] = True
            good = ~bad
            p_out[rows[good]], gap_out[rows[good]] = p[good], gap[good]

        cont = assigned & (self.side_age > 0)  # (M, 2): the side continues a seen blob
        state = np.where(cont, np.int8(TrackState.RIGHT), np.int8(TrackState.NEW))
        state[~assigned] = int(TrackState.INVISIBLE)
        state[assigned & amb] = int(TrackState.OCCLUDED)
        new_uv = _filled((m, 2, 2), np.nan)
        new_uv[a_l, 0] = px[0][idx[0][a_l]]
        new_uv[a_r, 1] = px[1][idx[1][a_r]]
        self.uv_vel = np.where(cont[:, :, None], new_uv - self.uv, 0.0)
        self.uv = new_uv
        self.side_age = np.where(assigned, self.side_age + 1, 0)

        # Own 3D track: velocity from consecutive triangulations, else coast on the prediction.
        tri = np.isfinite(p_out[:, 0])
        since = frame_index - self.p_frame
        steps = np.maximum(since, 1).astype(np.float64)[:, None]
        recent = (since <= 3)[:, None] & np.isfinite(self.p)
        v_new = np.where(recent, (p_out - self.p) / steps, 0.0)
        self.v = np.where(tri[:, None] & np.isfinite(v_new), v_new, np.where(tri[:, None], 0.0, self.v))
        self.p = np.where(tri[:, None], p_out, np.where(np.isfinite(p_pred), p_pred, self.p))
        self.p_frame = np.where(tri | np.isfinite(p_pred[:, 0]), frame_index, self.p_frame)
        self.coast = np.where(a_l | a_r, 0, self.coast + 1)
        return state, p_out, gap_out

    def _drop_dead(self) -> None:
        dead = self.coast > self.config.max_coast_frames
        if dead.any():
            self._keep(~dead)
