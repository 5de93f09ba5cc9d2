"""Step 6 of `nview`: acquisition, candidates from free blobs that take back a lost marker or a new ID.

Owns `Births`: candidates built from the blobs no marker used (`fusion.nview.candidates`), supported by ≥
`acquire_views` cameras, confirmed over frames, and assigned to coasting or lost markers by the Hungarian method
on the 3D Mahalanobis distance plus the marker-set cost (`fusion.nview.reid`), or given a never-used ID (with n
unknown a new slot; a candidate using a merged blob never makes a new ID). Not here: tracking the markers already measured (`fusion.nview.mode`).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from fusion.assignment import linear_sum_assignment
from fusion.nview.blobs import Frame
from fusion.nview.candidates import POINT_LIMIT, multi_pair_points, pair_candidates, select_disjoint
from fusion.nview.common import BIG, INF, NEW, BoolArray, FloatArray, IntArray, norm3
from fusion.nview.gating import nearest_blob
from fusion.nview.reid import ReIdentification
from fusion.nview.views import (
    Views,
    camera_mask,
    consistent,
    no_views,
    rms_residual,
    take_views,
    triangulate_views,
    worst_ratio,
)
from mvcap.geometry import mahalanobis


class Births(ReIdentification):
    """Step 6: candidates from free blobs take back coasting or lost markers, or a new ID."""

    def _free_blobs(self, fr: Frame, weak: BoolArray | None = None) -> BoolArray:
        """Usable blobs (C, B) that no marker took this frame, or only a `weak` (n,) one."""
        free = fr.usable.copy()
        taken = (self.blob_of if weak is None else np.where(weak[:, None], -1, self.blob_of)).ravel()
        k = np.flatnonzero(taken >= 0)
        free[k % free.shape[0], taken[k]] = False
        return free

    def _candidates(self, fr: Frame, free: BoolArray | None = None) -> tuple[Views, IntArray]:
        """Step 6a: N-view points built from the free blobs (C, B) (`_free_blobs` unless given: the rescue's
        include a weak marker's own, only those near it), each blob in one point. → views, blob index (K, C)."""
        cfg = self.config
        n_cam, n_blob = fr.usable.shape
        if free is None:
            free = self._free_blobs(fr)
        flat = np.flatnonzero(free)
        cam_of, b_of = np.divmod(flat, n_blob)  # in camera order
        if cam_of.size == 0 or cam_of[0] == cam_of[-1]:  # free blobs in fewer than two cameras: no ray pairs
            return no_views(n_cam), np.zeros((0, n_cam), dtype=np.int64)
        xn = (fr.uv[cam_of, b_of] - self.cams.c[cam_of]) / self.cams.f[cam_of]
        X, gap, _i, _j = pair_candidates(
            self.cams, cam_of, xn, cfg.pair_gap_mm, self._min_sin, cfg.min_depth_mm
        )
        if len(X) > POINT_LIMIT:
            X = X[multi_pair_points(X, gap, cfg.pair_gap_mm / 2)]
        if len(X) == 0:
            return no_views(n_cam), np.zeros((0, n_cam), dtype=np.int64)
        # Support: the nearest free blob of every camera within `reproj_px` of the point's projection.
        proj, _, z = self.cams.project_kc(X, jacobian=False)  # (K, C, 2), (K, C)
        blob = nearest_blob(fr.uv, free, proj, z > cfg.min_depth_mm, cfg.reproj_px)  # (K, C)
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
        score = np.where(good, res.n_views * 100.0 - mean_err, -INF)
        keep = select_disjoint(blob[good], score[good])
        sel = np.flatnonzero(good)[keep]  # in descending score
        if sel.size > 1:  # one marker split over disjoint blobs: keep its best-supported point only
            d = norm3(res.X[sel][:, None] - res.X[sel][None])
            dup = np.any(np.tril(d < self.min_sep_mm, -1), axis=1)
            sel = sel[~dup]
        return take_views(res, sel), blob[sel]

    def _acquire(self, fr: Frame, measured: BoolArray, cls: NDArray[np.int8]) -> None:
        """Step 6: candidates take back coasting/lost markers by 3D Mahalanobis distance, else a free ID."""
        cfg = self.config
        if measured.any() and cfg.prefer_more_views and cfg.rescue_two_view:
            self._rescue_two_view(fr, measured)
        cand, blob = self._candidates(fr)
        self._stats["candidates"] = len(cand.X)
        if len(cand.X) == 0:
            return
        if measured.any():
            taken = self._prefer_more_views(cand, blob, measured, np.full(len(cand.X), -1))
            d = norm3(cand.X[:, None] - self.x[measured, :3][None]).min(axis=1)
            fresh = (d > self.min_sep_mm) & ~taken
            cand, blob = take_views(cand, fresh), blob[fresh]
            if len(cand.X) == 0:
                return
        R = cand.cov + self._calib_cov
        slots = np.flatnonzero(self.alive & ~measured)
        age = self._confirm(cand.X)
        got = np.zeros(len(cand.X), dtype=bool)
        hold = np.zeros(len(cand.X), dtype=bool)  # ambiguous: neither claimed nor a new identity yet
        if slots.size and len(cand.X):
            r, s, ambiguous, close = self._match_slots(cand, R, slots, age)
            wait = ambiguous & (age[r] < cfg.defer_frames)
            hold[r[wait]] = True
            r, s = r[~wait], s[~wait]
            idx = slots[s]
            far = self.since[idx] > self._max_predict
            self._init(idx[far], cand.X[r[far]], R[r[far]], self._partners_velocity(idx[far], measured))
            self._update(idx[~far], cand.X[r[~far]], R[r[~far]])
            self._mark(idx, cand, blob, r, cls)
            self.uncertain[idx] = close[~wait]
            got[r] = True
        self._stats["deferred"] = int(hold.sum())
        left = np.flatnonzero(~got)
        need = np.where(cand.n_views[left] >= cfg.acquire_views, cfg.confirm_frames, cfg.confirm_frames_2view)
        if cfg.confirm_frames_2view <= 0:
            need = np.where(cand.n_views[left] >= cfg.acquire_views, need, np.iinfo(np.int64).max)
        # No marker is born from a merged blob (two touching markers: its centroid is neither's): a new ID needs
        # `acquire_views` views (two for a two-view birth) that are not whole merged blobs.
        whole = fr.whole if fr.whole is not None else np.zeros_like(fr.merged)
        n_whole = np.count_nonzero((blob >= 0) & whole[self._cam_index, np.maximum(blob, 0)], axis=1)
        clean = cand.n_views - n_whole
        merged = (n_whole > 0) & (clean < np.where(cand.n_views >= cfg.acquire_views, cfg.acquire_views, 2))
        # Next to a tracked marker (n unknown), a new ID waits `birth_near_frames` (a mis-triangulation of its
        # neighbours' blobs rarely persists that long; a real newcomer does).
        need = np.where(self._near_coasting(cand.X[left]), np.maximum(need, cfg.birth_near_frames), need)
        ready = left[(age[left] >= need) & ~hold[left] & ~merged[left]]
        placed = self._new_identities(ready, cand, blob, R, cls)
        keep = left[~np.isin(left, placed)]
        self._tent_p, self._tent_age = cand.X[keep], age[keep]

    def _rescue_two_view(self, fr: Frame, measured: BoolArray) -> None:
        """A marker measured by two views only, whose own blobs with others nobody explained make a point that
        ≥ `acquire_views` cameras support near its prediction, is measured by that point instead: the two-view
        fix was a wrong pairing (a newborn's wide gate at a low frame rate takes a neighbour's blobs)."""
        weak = measured & (self.views == 2) & (self.since == 0)
        if not weak.any():
            return
        rows_of, x_prior, P_prior, _since, fix = self._prior
        at = np.searchsorted(rows_of, np.flatnonzero(weak))
        off = fix[at] - x_prior[at, :3]
        # ... only where the fix left its prediction by more than 1σ (d² on P⁻): else a point nearer it hardly is
        d2 = mahalanobis(off, P_prior[at, :3, :3] + self._calib_cov)
        weak[np.flatnonzero(weak)[d2 <= 1.0]] = False
        if not weak.any():
            return
        # Only the blobs within the 2D gate cap of a weak marker's prediction can make its better point.
        pred = self._uv_pred[np.isin(self._uv_rows, np.flatnonzero(weak))]  # (W, C, 2)
        d2 = ((fr.uv[None] - pred[:, :, None]) ** 2).sum(axis=3)  # (W, C, B)
        near = np.any(d2 <= self.config.max_gate_px**2, axis=0)
        # A better point needs ≥ `acquire_views` cameras with such a blob (its views are among them): the
        # usual case, a marker seen by two cameras only, stops here (the rescue was ~9 % of the live fusion).
        near &= self._free_blobs(fr, weak)  # the blobs a weak marker's better point may use
        if np.count_nonzero(near.any(axis=1)) < self.config.acquire_views:
            return
        cand, blob = self._candidates(fr, near)
        if len(cand.X) == 0:
            return
        lender = self._lenders(fr, weak, blob)
        own = lender >= 0  # the others are points from free blobs alone: `_acquire` builds them again
        if own.any():
            self._prefer_more_views(take_views(cand, own), blob[own], measured, lender[own], closer=True)

    def _lenders(self, fr: Frame, weak: BoolArray, blob: IntArray) -> IntArray:
        """(K,) the `weak` marker whose blobs each candidate (blobs (K, C)) uses: -1 none, -2 several."""
        owner = np.full(fr.usable.shape, -1, dtype=np.int64)  # (C, B)
        j, c = np.nonzero(weak[:, None] & (self.blob_of >= 0))
        owner[c, self.blob_of[j, c]] = j
        uses = np.where(blob >= 0, owner[self._cam_index, np.maximum(blob, 0)], -1)  # (K, C)
        hi, lo = uses.max(axis=1), np.where(uses >= 0, uses, np.iinfo(np.int64).max).min(axis=1)
        return np.asarray(np.where(hi < 0, -1, np.where(hi == lo, hi, -2)), dtype=np.int64)

    def _prefer_more_views(
        self, cand: Views, blob: IntArray, measured: BoolArray, lender: IntArray, *, closer: bool = False
    ) -> BoolArray:
        """Prefer the hypothesis more cameras support: a marker measured this frame by two views only, with a
        candidate of ≥ `acquire_views` views (from blobs nobody explained, or its own: `lender` (K,)) within its
        gate, is measured by that candidate instead. The gate is the prediction's (d² on P⁻ + R, before the
        two-view update: a wrong two-view fix pulls the state, and its small covariance, away from the
        marker). `closer`: only a candidate nearer the prediction than the two-view fix (by d²) replaces it (a
        neighbour's point one marker width off must not). → candidates (K,) so taken."""
        cfg = self.config
        taken = np.zeros(len(cand.X), dtype=bool)
        two = np.flatnonzero(measured & (self.views == 2) & (self.since == 0))
        strong = np.flatnonzero(cand.n_views >= cfg.acquire_views)
        if two.size == 0 or strong.size == 0 or not cfg.prefer_more_views:
            return taken
        rows_of, x_prior, P_prior, since_prior, fix = self._prior
        at = np.searchsorted(rows_of, two)  # `_track` measured them: they are in its sorted rows
        R = cand.cov[strong] + self._calib_cov
        S = P_prior[at, None, :3, :3] + R[None]  # (M, K, 3, 3)
        diff = cand.X[strong][None] - x_prior[at, None, :3]
        d2 = mahalanobis(diff, S)
        own = (lender[strong][None, :] == -1) | (lender[strong][None, :] == two[:, None])
        if closer:
            off = fix[at] - x_prior[at, :3]
            d2_fix = mahalanobis(off[:, None, :], S)
            own &= d2 < d2_fix
        c = np.where((d2 <= cfg.reacquire_chi2) & own, d2, BIG)
        r, k = linear_sum_assignment(c)
        ok = c[r, k] < BIG
        idx, rows = two[r[ok]], strong[k[ok]]
        if idx.size == 0:
            return taken
        moved = (
            norm3(self.x[idx, :3] - cand.X[rows]) > self.radius_mm
        )  # not just a third view of the same point
        # The two-view fix was the wrong point: back to the prediction, updated with this one instead.
        self.x[idx], self.P[idx] = x_prior[at[r[ok]]], P_prior[at[r[ok]]]
        self.since[idx] = since_prior[at[r[ok]]]
        self._update(idx, cand.X[rows], R[k[ok]])
        self.since[idx] = 0
        self.blob_of[idx] = blob[rows]
        self.views[idx] = cand.n_views[rows]
        sub = take_views(cand, rows)
        self.residual_px[idx] = rms_residual(sub)
        self.cam_mask[idx] = camera_mask(sub.used)
        self.uncertain[idx] = moved
        self._stats["more_views"] = int(moved.sum())
        taken[rows] = True
        return taken

    def _confirm(self, X: FloatArray) -> IntArray:
        """Ages (K,) of unclaimed candidates X (K, 3): frames in a row a candidate was found near the last one.

        A ghost from a wrong match rarely persists; a marker does. Candidates of the previous frame within
        `max_speed_mm_s`·Δt + the marker diameter pass their age on (Hungarian on the distance)."""
        age = np.ones(len(X), dtype=np.int64)
        if len(X) == 0 or len(self._tent_p) == 0:
            return age
        d = norm3(X[:, None] - self._tent_p[None])
        gate = self.config.max_speed_mm_s * self._dt_s + self.min_sep_mm
        c = np.where(d <= gate, d, BIG)
        r, t = linear_sum_assignment(c)
        ok = c[r, t] < BIG
        age[r[ok]] = self._tent_age[t[ok]] + 1
        return age

    def _match_slots(
        self, cand: Views, R: FloatArray, slots: IntArray, age: IntArray
    ) -> tuple[IntArray, IntArray, BoolArray, BoolArray]:
        """Hungarian on d² + ln|S| + the rigid-partner cost between candidates (K) and unmeasured markers (S),
        gated by `reacquire_chi2` and the rigid-partner test. → candidate rows, slot columns, ambiguous (defer
        by `ambiguity_margin`), close (the runner-up within `uncertain_margin`: flagged uncertain).

        A two-view candidate may only take back a coasting marker, never a lost one (its prediction is too
        vague to tell a ghost from the marker)."""
        S = self.P[slots, None, :3, :3] + R[None]  # (S, K, 3, 3)
        diff = cand.X[None] - self.x[slots, None, :3]
        d2 = mahalanobis(diff, S)
        cfg = self.config
        # The partners measure where the marker is: they may widen the kinematic gate (a coasting foot's
        # prediction is poor), and a slot without them pays for the missing evidence (in `rig`).
        rig, n_rig, rig_ok = self._rigid_cost(slots, cand.X)
        cost = np.minimum(d2, cfg.reacquire_chi2) + np.log(np.linalg.det(S)) + rig
        coasting = self.since[slots] <= self._max_predict
        strong = cand.n_views >= cfg.acquire_views
        # Within the kinematic gate a coasting marker needs no partners' consent (its prediction is sharp);
        # a lost one, or one beyond the gate (up to `rigid_widen` times it), needs them.
        # With n unknown, a lost marker none of whose partners is measured stays unassigned (a new ID is no
        # worse than a guess): `lost_needs_partner`.
        consent = rig_ok & self._partner_seen(slots, n_rig)[:, None] if self._partner_needed() else rig_ok
        near = (d2 <= cfg.reacquire_chi2) & (coasting[:, None] | consent)
        near |= (n_rig >= 1)[:, None] & rig_ok & (d2 <= cfg.rigid_widen * cfg.reacquire_chi2)
        # A two-view candidate takes a lost marker only when ≥ `rigid_vouch` rigid partners vouch for it.
        vouched = (n_rig >= max(cfg.rigid_vouch, 1))[:, None] & rig_ok & (cfg.rigid_vouch > 0)
        vouched &= vouched.sum(axis=0, keepdims=True) == 1  # ... and for no other slot: no guess between two
        vouched &= (age >= cfg.vouch_frames)[None, :]  # ... and it persisted (a ghost pair rarely does)
        gate = near & (coasting[:, None] | strong[None, :] | vouched)
        if not gate.any():
            none = np.zeros(0, dtype=np.bool_)
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), none, none
        c = np.where(gate, cost, BIG).T  # (K, S)
        r, s = linear_sum_assignment(c)
        ok = c[r, s] < BIG
        r, s = r[ok].astype(np.int64), s[ok].astype(np.int64)
        # Ambiguous: another gated slot costs nearly as much for the same candidate (defer, do not guess).
        rival = c[r].copy()
        rival[np.arange(r.size), s] = BIG
        gap = rival.min(axis=1, initial=BIG) - c[r, s]
        ambiguous = gap < cfg.ambiguity_margin
        close = gap < cfg.uncertain_margin
        return r, s, np.asarray(ambiguous, dtype=np.bool_), np.asarray(close, dtype=np.bool_)

    def _new_identities(
        self, rows: IntArray, cand: Views, blob: IntArray, R: FloatArray, cls: NDArray[np.int8]
    ) -> IntArray:
        """Confirmed candidates: a plausible lost ID (marker-set constraint), then a never-used ID. With a prior
        n (IDs reserved, none to spare) then the lost ID of least cost (Hungarian on d² + ln|S| + rigid cost);
        with n unknown a new ID always exists, so no lost ID is guessed. → rows placed."""
        if rows.size == 0:
            return rows
        placed = self._to_lost(rows, cand, blob, R, cls, plausible_only=True)
        rest = rows[~np.isin(rows, placed)]
        if not self.known_n:
            slots = self._claim(rest.size)
            if cls.size < self.n:  # the arrays grew: `cls` (this frame's classes) is the caller's, resized
                cls.resize(self.n, refcheck=False)
            self._init(slots, cand.X[rest], R[rest])
            self._mark(slots, cand, blob, rest, cls)
            return np.concatenate([placed, rest])
        never = np.flatnonzero(~self.alive)
        k = min(rest.size, never.size)
        self._init(never[:k], cand.X[rest[:k]], R[rest[:k]])
        self._mark(never[:k], cand, blob, rest[:k], cls)
        more = self._to_lost(rest[k:], cand, blob, R, cls, plausible_only=False)
        return np.concatenate([placed, rest[:k], more])

    def _to_lost(
        self,
        rows: IntArray,
        cand: Views,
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
        d2 = mahalanobis(diff, S)
        rig, n_rig, rig_ok = self._rigid_cost(lost, cand.X[rows])
        cost = np.minimum(d2, 4 * self.config.reacquire_chi2) + rig
        if plausible_only:
            chi2 = self.config.reacquire_chi2
            ok = rig_ok & ((n_rig >= 2)[:, None] | (d2 <= chi2))
            if self._partner_needed():
                ok &= self._partner_seen(lost, n_rig)[:, None]
            cost = np.where(ok, cost, BIG)
        r, s = linear_sum_assignment(cost.T)
        good = cost.T[r, s] < BIG
        r, s = r[good], s[good]
        measured = self.alive & (self.since == 0)
        self._init(lost[s], cand.X[rows[r]], R[rows[r]], self._partners_velocity(lost[s], measured))
        self._mark(lost[s], cand, blob, rows[r], cls)
        return np.asarray(rows[r], dtype=np.int64)

    def _partners_velocity(self, slots: IntArray, measured: BoolArray) -> FloatArray | None:
        """A lost marker taken back moves with its segment: the mean velocity (S, 3) mm/s of its rigid partners
        measured now (0 with fewer than 2), so that its next prediction is not left behind; None when off."""
        if not self.config.reacquire_partner_velocity or slots.size == 0:
            return None
        std, _mean = self._pair_rows(slots)
        part = (std <= self.config.rigid_std_mm) & measured[None, :]  # (S, n)
        cnt = part.sum(axis=1)
        v = (part[:, :, None] * self.x[None, :, 3:]).sum(axis=1) / np.maximum(cnt, 1)[:, None]
        return np.asarray(np.where((cnt >= 2)[:, None], v, 0.0), dtype=np.float64)

    def _near_coasting(self, X: FloatArray) -> BoolArray:
        """(K,) candidates within `birth_clear` marker diameters of a tracked marker (n unknown): that marker
        mis-triangulated, or a newcomer; two tracks on one marker would take turns on it."""
        coast = np.flatnonzero(self.alive & (self.since <= self._max_predict))
        if self.known_n or coast.size == 0 or len(X) == 0 or self.config.birth_clear <= 0:
            return np.zeros(len(X), dtype=bool)
        d = norm3(X[:, None] - self.x[coast, :3][None]).min(axis=1)
        return np.asarray(d < self.config.birth_clear * self.min_sep_mm, dtype=np.bool_)

    def _partner_needed(self) -> bool:
        return (not self.known_n) and self.config.lost_needs_partner

    def _partner_seen(self, slots: IntArray, n_rig: IntArray) -> BoolArray:
        """(S,) a slot with rigid partners learnt has one measured now (`n_rig` > 0); a slot that never learnt
        any (too short a life) falls back on the kinematic gate alone."""
        std, _mean = self._pair_rows(slots)
        learnt = np.any(std <= self.config.rigid_std_mm, axis=1)
        return np.asarray((n_rig >= 1) | ~learnt, dtype=np.bool_)

    def _mark(
        self, idx: IntArray, cand: Views, blob: IntArray, rows: IntArray, cls: NDArray[np.int8]
    ) -> None:
        cls[idx] = NEW
        self.since[idx] = 0
        self._remember(idx, self.alive & (self.since == 0))
        self.views[idx] = cand.n_views[rows]
        self.blob_of[idx] = blob[rows]
        sub = take_views(cand, rows)
        self.residual_px[idx] = rms_residual(sub)
        self.cam_mask[idx] = camera_mask(sub.used)
