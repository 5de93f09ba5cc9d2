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

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment

from mvcap.geometry import Camera, Rig, midpoint_two_rays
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
    hl = np.column_stack([xl, np.ones(len(xl))])
    hr = np.column_stack([xr, np.ones(len(xr))])
    num = np.abs(hl @ E.T @ hr.T)  # (NL, NR)
    lines_r = hl @ E.T  # E x_l, lines in the right image
    lines_l = hr @ E  # Eᵀ x_r, lines in the left image
    nr = np.linalg.norm(lines_r[:, :2], axis=1)[:, None]
    nl = np.linalg.norm(lines_l[:, :2], axis=1)[None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        d = 0.5 * (num / nr + num / nl) * focal_px
    return np.asarray(np.nan_to_num(d, nan=_BIG), dtype=np.float64)


def gated_assignment(cost: FloatArray, gate: float) -> tuple[IntArray, IntArray]:
    """Hungarian assignment on `cost` (R, C) keeping only pairs with cost ≤ gate. Returns row and col indices."""
    if cost.size == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    c = np.where(np.isfinite(cost) & (cost <= gate), cost, _BIG)
    rows, cols = linear_sum_assignment(c)
    keep = c[rows, cols] <= gate
    return rows[keep].astype(np.int64), cols[keep].astype(np.int64)


def _free_indices(n: int, taken: IntArray) -> IntArray:
    """Indices 0..n-1 not in `taken` (−1 = none), ascending: `np.setdiff1d` by a mask, ~10× cheaper here."""
    free = np.ones(n, dtype=bool)
    free[taken[taken >= 0]] = False
    return np.flatnonzero(free)


def _rays_world(cam: Camera, xy_norm: FloatArray) -> FloatArray:
    d = np.column_stack([xy_norm, np.ones(len(xy_norm))]) @ cam.R
    return np.asarray(d / np.linalg.norm(d, axis=1, keepdims=True), dtype=np.float64)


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
        self.global_id = np.concatenate([self.global_id, np.full(k, -1)])
        self.uv = np.concatenate([self.uv, uv])
        self.uv_vel = np.concatenate([self.uv_vel, np.zeros((k, 2, 2))])
        self.side_age = np.concatenate([self.side_age, np.zeros((k, 2), dtype=np.int64)])
        self.coast = np.concatenate([self.coast, np.zeros(k, dtype=np.int64)])
        self.p = np.concatenate([self.p, p])
        self.v = np.concatenate([self.v, np.zeros((k, 3))])
        self.p_frame = np.concatenate([self.p_frame, np.full(k, frame_index)])
        self.fb_p = np.concatenate([self.fb_p, np.full((k, 3), np.nan)])
        self.fb_v = np.concatenate([self.fb_v, np.zeros((k, 3))])
        self.fb_frame = np.concatenate([self.fb_frame, np.full(k, -(10**9))])

    # -- feedback (Step 9) ------------------------------------------------------------------------------
    def apply_feedback(self, fb: Feedback) -> None:
        """Step 9: take the global IDs and fused positions from the fusion centre.

        A local track named `GHOST_ID` is dropped; a global ID moved to another local track is cleared from the
        track that held it, so a subsystem never carries one global ID twice.
        """
        if len(self) == 0 or fb.local_id.size == 0:
            return
        order = np.argsort(self.local_id)
        pos = np.searchsorted(self.local_id, fb.local_id, sorter=order)
        pos = np.clip(pos, 0, len(self) - 1)
        rows = order[pos]
        found = self.local_id[rows] == fb.local_id
        rows, gids, p_fb = rows[found], fb.global_id[found], fb.p_mm[found]
        named = gids >= 0
        moved = np.isin(self.global_id, gids[named]) & ~np.isin(np.arange(len(self)), rows)
        self.global_id[moved] = -1
        self.global_id[rows] = np.where(gids == GHOST_ID, -1, gids)
        fresh = self.fb_frame[rows] == fb.frame_index - 1
        has = np.all(np.isfinite(p_fb), axis=1)
        new_v = np.where((fresh & has)[:, None], p_fb - self.fb_p[rows], 0.0)
        self.fb_v[rows] = np.where(has[:, None], np.nan_to_num(new_v), 0.0)
        self.fb_p[rows] = p_fb
        self.fb_frame[rows] = np.where(has, fb.frame_index, self.fb_frame[rows])
        ghost = np.zeros(len(self), dtype=bool)
        ghost[rows[gids == GHOST_ID]] = True
        if ghost.any():
            self._keep(~ghost)

    # -- one frame --------------------------------------------------------------------------------------
    def _predict(self, frame_index: int) -> tuple[FloatArray, FloatArray]:
        """Predicted 3D position (M, 3) and predicted blob per side (M, 2, 2) for this frame."""
        use_fb = self.fb_frame == frame_index - 1
        steps = (frame_index - self.p_frame).astype(np.float64)[:, None]
        own = self.p + self.v * steps
        p_pred = np.where(use_fb[:, None], self.fb_p + self.fb_v, own)
        uv_pred = np.full((len(self), 2, 2), np.nan)
        for s in (0, 1):
            seen = self.side_age[:, s] > 0
            uv_pred[seen, s] = self.uv[seen, s] + self.uv_vel[seen, s]
            rest = ~seen & np.isfinite(p_pred[:, 0])
            if rest.any():
                cam = self.cam[s]
                ok = rest & (cam.depth_mm(np.nan_to_num(p_pred)) > self.config.min_depth_mm)
                if ok.any():
                    uv_pred[ok, s] = cam.project(p_pred[ok])
        return p_pred, uv_pred

    def _track_side(
        self, uv_pred: FloatArray, blobs_px: FloatArray, merged: BoolArray
    ) -> tuple[IntArray, BoolArray]:
        """Assign blobs (B, 2) to the tracks' predictions (M, 2): identified tracks first. → blob per track, ambiguous."""
        m, b = len(uv_pred), len(blobs_px)
        idx = np.full(m, -1, dtype=np.int64)
        ambiguous = np.zeros(m, dtype=bool)
        if m == 0 or b == 0:
            return idx, ambiguous
        d = np.linalg.norm(uv_pred[:, None, :] - blobs_px[None, :, :], axis=2)
        d = np.where(np.isfinite(d), d, _BIG)
        gate = self.config.gate_px
        free = np.ones(b, dtype=bool)
        for group in (self.global_id >= 0, self.global_id < 0):
            rows_all = np.flatnonzero(group)
            cols_all = np.flatnonzero(free)
            if rows_all.size == 0 or cols_all.size == 0:
                continue
            r, c = gated_assignment(d[np.ix_(rows_all, cols_all)], gate)
            idx[rows_all[r]] = cols_all[c]
            free[cols_all[c]] = False
        claims = (d <= self.config.ambiguity_px).sum(axis=0)  # tracks whose prediction is close to each blob
        got = idx >= 0
        mine = d[np.flatnonzero(got), idx[got]] <= self.config.ambiguity_px
        ambiguous[got] = (claims[idx[got]] > mine.astype(np.int64)) | merged[idx[got]]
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
        for s in (0, 1):
            o = 1 - s
            rows = np.flatnonzero((idx[s] >= 0) & (idx[o] < 0) & np.isfinite(uv_pred[:, o, 0]))
            free = _free_indices(len(px[o]), idx[o])
            if rows.size == 0 or free.size == 0:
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
        cl, cr = self.cam
        if len(norm_l) == 0:
            return np.zeros((0, 3)), np.zeros(0)
        p, gap = midpoint_two_rays(
            cl.center_mm, _rays_world(cl, norm_l), cr.center_mm, _rays_world(cr, norm_r)
        )
        ok = (cl.depth_mm(np.nan_to_num(p)) > self.config.min_depth_mm) & (
            cr.depth_mm(np.nan_to_num(p)) > self.config.min_depth_mm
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
            b.merged.astype(bool) if b.merged.size == len(b) else np.zeros(len(b), dtype=bool)
            for b in (left, right)
        )
        p_pred, uv_pred = self._predict(frame_index)
        idx_l, amb_l = self._track_side(uv_pred[:, 0], px[0], merged[0])
        idx_r, amb_r = self._track_side(uv_pred[:, 1], px[1], merged[1])
        idx = [idx_l, idx_r]
        self._reacquire(idx, uv_pred, norm, px)
        n_before = len(self)
        self._new_tracks(idx, norm, px, frame_index)
        amb = np.stack([np.concatenate([amb_l, np.zeros(len(self) - n_before, bool)]),
                        np.concatenate([amb_r, np.zeros(len(self) - n_before, bool)])], axis=1)  # fmt: skip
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
        assigned = np.stack([idx[0] >= 0, idx[1] >= 0], axis=1)  # (M, 2)
        both = assigned.all(axis=1)
        p_out = np.full((m, 3), np.nan)
        gap_out = np.full(m, np.nan)
        rows = np.flatnonzero(both)
        p, gap = self._triangulate(norm[0][idx[0][rows]], norm[1][idx[1][rows]])
        bad = gap > self.config.max_gap_mm
        # An inconsistent pair (rays too far apart): both sides are ambiguous (occluded), no 3D this frame.
        amb[rows[bad]] = True
        good_rows = rows[~bad]
        p_out[good_rows], gap_out[good_rows] = p[~bad], gap[~bad]

        state = np.full((m, 2), int(TrackState.INVISIBLE), dtype=np.int8)
        for s in (0, 1):
            a = assigned[:, s]
            state[a, s] = np.where(self.side_age[a, s] > 0, int(TrackState.RIGHT), int(TrackState.NEW))
            state[a & amb[:, s], s] = int(TrackState.OCCLUDED)
            new_uv = np.full((m, 2), np.nan)
            new_uv[a] = px[s][idx[s][a]]
            cont = a & (self.side_age[:, s] > 0)
            self.uv_vel[:, s] = np.where(cont[:, None], new_uv - self.uv[:, s], 0.0)
            self.uv[:, s] = new_uv
            self.side_age[:, s] = np.where(a, self.side_age[:, s] + 1, 0)

        # Own 3D track: velocity from consecutive triangulations, else coast on the prediction.
        tri = np.isfinite(p_out[:, 0])
        steps = np.maximum(frame_index - self.p_frame, 1).astype(np.float64)[:, None]
        recent = (frame_index - self.p_frame <= 3)[:, None] & np.isfinite(self.p)
        v_new = np.where(recent, (p_out - self.p) / steps, 0.0)
        self.v = np.where(tri[:, None], np.nan_to_num(v_new), self.v)
        self.p = np.where(tri[:, None], p_out, np.where(np.isfinite(p_pred), p_pred, self.p))
        self.p_frame = np.where(tri, frame_index, self.p_frame)
        self.p_frame = np.where(~tri & np.isfinite(p_pred[:, 0]), frame_index, self.p_frame)
        self.coast = np.where(assigned.any(axis=1), 0, self.coast + 1)
        return state, p_out, gap_out

    def _drop_dead(self) -> None:
        dead = self.coast > self.config.max_coast_frames
        if dead.any():
            self._keep(~dead)
