"""Re-identification in `nview`: the marker set learnt online, and where a lost marker is now.

Owns `ReIdentification`: the running statistics of every pair's distance (rigid partners vary little),
snapshots of the markers measured together, a lost marker carried by the rigid motion (Kabsch) of its partners,
and the marker-set cost and test that a candidate or a returning measurement must pass. Not here: matching
candidates to lost markers (`fusion.nview.births`).
"""

from __future__ import annotations

import numpy as np

from fusion.nview.common import (
    INF,
    BoolArray,
    FloatArray,
    IntArray,
    nanmedian_last,
    norm3,
    pair_index,
    pairs_of,
)
from fusion.nview.filter import KalmanSteps
from mvcap import kernels
from mvcap.geometry import proper_rotation

_COMPILED_MAX_SLOTS = 128  # the compiled marker-set cost sums as NumPy does up to 128 terms


class ReIdentification(KalmanSteps):
    """Rigid-pair statistics, snapshots, anchors of lost markers and the marker-set cost."""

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
        self._carry(lost, measured)

    def _carry(self, lost: IntArray, measured: BoolArray) -> None:
        """`_follow_anchors`' step for the lost markers (L,): each moved with its anchors measured now."""
        k = self.config.anchors
        if kernels.active():  # the same carry, compiled
            cfg = self.config
            kernels.follow_anchors(
                lost,
                (self.snap_of, self.snap_ok, self.snap_p),
                measured,
                self.last_p,
                self.x,
                self._pair_tables(),
                (k, cfg.rigid_min_frames, cfg.rigid_std_mm, cfg.rigid_max_mm),
            )
            return
        rec = self.snap_of[lost]
        ok = self.snap_ok[rec] & measured[None, :]  # (L, n) neighbours then and now (never itself)
        ok[np.arange(lost.size), lost] = False
        snap = self.snap_p[rec]  # (L, n, 3) then
        d = norm3(snap - self.last_p[lost, None])
        # Rigid partners first (least varying distance), then the nearest markers of the snapshot.
        std, _mean = self._pair_rows(lost)
        key = np.where(std <= self.config.rigid_std_mm, std, 1e6 + d)
        key = np.where(ok, key, INF)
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
            R, sv = proper_rotation(H)  # Kabsch: then → now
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
        if kernels.active():  # the same arithmetic, compiled
            kernels.pair_stats(self.x, m, self._pair_tables())
            return
        if m.size < self.n:
            a, b = pairs_of(m.size)
            i, j = m[a], m[b]
        else:
            i, j = pairs_of(self.n)
        x, y, z = self.x[:, 0], self.x[:, 1], self.x[:, 2]  # gathered one coordinate at a time (faster)
        dx, dy, dz = x[i] - x[j], y[i] - y[j], z[i] - z[j]
        d = np.sqrt(dx * dx + dy * dy + dz * dz)
        if m.size < self.n:
            at = pair_index(self.n)[i, j]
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

    def _pair_tables(self) -> tuple[IntArray, FloatArray, FloatArray, FloatArray]:
        """The packed pair index (n, n) and the pairs' distance statistics (count, M2, mean), as the kernels
        take them."""
        return pair_index(self.n), self.pair_n, self.pair_m2, self.pair_mean

    def _pair_rows(self, rows: IntArray) -> tuple[FloatArray, FloatArray]:
        """σ (R, n) and mean (R, n) of the distances of markers `rows` (R,) to every marker, mm; σ = +inf for a
        pair seen together fewer than `rigid_min_frames` and for a marker with itself."""
        at = pair_index(self.n)[rows]
        cnt = self.pair_n[at]
        with np.errstate(divide="ignore", invalid="ignore"):
            std = np.sqrt(self.pair_m2[at] / np.maximum(cnt - 1.0, 1.0))
        std = np.where((cnt >= self.config.rigid_min_frames) & (at < self.pair_n.size - 1), std, INF)
        # Segment length: markers farther apart than a body segment is long are not on one segment, however
        # steady their distance looked (a heel and the other elbow over one stride).
        mean = self.pair_mean[at]
        if self.config.rigid_max_mm > 0:
            std = np.where(mean <= self.config.rigid_max_mm, std, INF)
        return np.asarray(std, dtype=np.float64), mean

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

    def _rigid_cost(
        self, slots: IntArray, X: FloatArray, since: int = 0, *, paired: bool = False
    ) -> tuple[FloatArray, IntArray, BoolArray]:
        """Marker-set constraint of candidates X (K, 3) for slots (S): the cost Σ min(z², `rigid_z2_cap`) over each
        slot's measured rigid partners, z = (|X − partner| − d̄)/σ, plus `rigid_missing_cost` for each of the
        `anchors` partners not measured, (S, K); the partner count (S,); and the test (S, K) that most partners
        agree (median z² ≤ 9: one partner that only looked rigid may disagree).
        Partners count when measured `since` frames ago (0: this frame). A candidate on the wrong segment fails.
        `paired`: X (S, 3) holds one candidate per slot, and the cost and test are (S, 1).

        The missing partners' cost makes a slot whose partners agree win over one that never learnt any (a foot
        marker seen in brief visits), in `_match_slots` and in a birth's pick of a lost ID alike: on paper_scene
        a returning heel took the partnerless ankle's lost ID on the kinematic gate alone (13 → 4 switches).
        """
        cfg = self.config
        if kernels.active() and self.n <= _COMPILED_MAX_SLOTS:  # the same costs, compiled
            return kernels.rigid_cost(
                slots,
                X,
                paired,
                (self.x, self.alive, self.since, since),
                self._pair_tables(),
                (
                    cfg.rigid_min_frames,
                    cfg.rigid_std_mm,
                    cfg.rigid_max_mm,
                    cfg.rigid_floor_mm**2,
                    cfg.rigid_z2_cap,
                    cfg.rigid_missing_cost,
                    cfg.anchors,
                ),
            )
        std, mean = self._pair_rows(slots)  # (S, n)
        part = (std <= cfg.rigid_std_mm) & (self.alive & (self.since == since))[None, :]
        n_rig = np.asarray(part.sum(axis=1), dtype=np.int64)
        d = norm3(
            (X[:, None, None] if paired else X[None, :, None]) - self.x[None, None, :, :3]
        )  # (1|S, K|1, n)
        var = std**2 + cfg.rigid_floor_mm**2
        z2 = (d - mean[:, None, :]) ** 2 / var[:, None, :]  # (S, K, n)
        z2 = np.where(part[:, None, :], np.minimum(z2, cfg.rigid_z2_cap), np.nan)
        z2 = np.where((n_rig == 0)[:, None, None], 0.0, z2)  # no partner: no cost, no objection
        cost = np.nansum(z2, axis=2) + cfg.rigid_missing_cost * np.maximum(cfg.anchors - n_rig, 0)[:, None]
        ok = nanmedian_last(z2) <= 9.0  # NaN (no value) fails
        return np.asarray(cost, dtype=np.float64), n_rig, np.asarray(ok, dtype=np.bool_)
