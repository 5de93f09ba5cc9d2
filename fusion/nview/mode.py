"""The `nview` mode itself: `NViewFusion.fuse`, one frame set through the steps, and its output.

Owns `NViewFusion` (the registered mode): predict, gate and assign blobs (Steps 2–3), triangulate with outlier
rejection and update (4–5), re-identify and acquire (6), output the `FusedFrame` and feed back (Step 9). The
steps' state and machinery are its bases, one module each (see `fusion.nview`). Not here: the subsystems.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from fusion.nview.births import Births
from fusion.nview.blobs import Frame, blob_keys, lookup
from fusion.nview.common import NEW, PREDICTED, SUBSYSTEM, BoolArray, FloatArray, IntArray, expand
from fusion.nview.gating import assign_sparse, gate_px, hungarian_cameras
from fusion.nview.views import (
    Views,
    consistent,
    put_views,
    summarize,
    triangulate_views,
)
from fusion.subsystem import GHOST_ID
from mvcap import kernels
from mvcap.errors import ConfigError
from mvcap.geometry import inv3
from mvcap.messages import Blobs2D, Feedback, FusedFrame, LocalTracks


class NViewFusion(Births):
    """N-view fusion centre; n unknown (no labels: tracks born and retired, IDs never reused) or a prior
    n = len(labels) (n IDs reserved)."""

    name = "nview"
    uses_blobs = True
    uses_local_tracks = False  # fuses from the blobs alone; the local tracks only get feedback (Step 9)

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
        if not self.known_n:  # a marker absent this long dies: its ID retires, its slot waits for a new one
            self.alive &= self.since <= self._max_lost
        fr = Frame.build(self.cams, blobs, norm, self.config.split_min_area_px)
        cls = np.zeros(self.n, dtype=np.int8)
        self.blob_of[:] = -1
        self.uncertain[:] = False
        measured = self._track(fr, cls)
        self._follow_anchors(measured)
        self._acquire(fr, measured, cls)
        if cls.size < self.n:  # new slots were laid out during acquisition
            cls = np.concatenate([cls, np.zeros(self.n - cls.size, dtype=np.int8)])
        coasting = self.alive & (self.since > 0) & (self.since <= self._max_predict)
        cls[coasting] = PREDICTED
        frame = self._frame(frame_index, t_ns, cls)
        feedback = self._feedback(local, fr, frame_index)
        return frame, feedback

    def _track(self, fr: Frame, cls: NDArray[np.int8]) -> BoolArray:
        """Steps 2–5 for the tracked markers (measured or coasting). Returns which were measured (n,)."""
        cfg = self.config
        tracked = np.flatnonzero(self.alive & (self.since <= self._max_predict))
        measured = np.zeros(self.n, dtype=bool)
        if tracked.size == 0 or fr.uv.shape[1] == 0:
            return measured
        assign = self._assign_2d(fr, tracked)  # (T, C)
        has = assign >= 0
        uv = np.where(has[..., None], fr.uv[self._cam_index, np.maximum(assign, 0)], np.nan)
        if fr.any_merged:
            self._share_merged(fr, tracked, assign, uv)
            has = assign >= 0
        double = self._double_blobs(fr, assign)
        w, thr = self._weights(fr, assign, double)
        res = triangulate_views(self.cams, uv, has, w, thr, cfg.min_views)
        if cfg.refit_far:
            self._refit_far(tracked, uv, has, w, thr, res)
        ok, n_views, rms_px, mask = summarize(res, thr, cfg.min_views)
        # σ is one blob's noise, pooled as without doubles: their views weigh less in the fix, not in its model
        self._adapt_sigma(res, ok, w if double is None else self._weights(fr, assign)[0], fr.any_merged)
        ok &= self._rigid_agrees(tracked, res.X)
        idx = tracked[ok]
        # The predictions, for `_prefer_more_views`, the frames since each was last measured, the fixes
        self._prior = (idx, self.x[idx].copy(), self.P[idx].copy(), self.since[idx].copy(), res.X[ok])
        self._update(idx, res.X[ok], res.cov[ok] + self._calib_cov)
        cls[idx] = np.where(self.since[idx] <= 1, SUBSYSTEM, NEW)
        self.since[idx] = 0
        self.views[idx] = n_views[ok]
        self.blob_of[idx] = np.where(res.used[ok], assign[ok], -1)
        self.residual_px[idx] = rms_px[ok]
        self.cam_mask[idx] = mask[ok]
        measured[idx] = True
        self._stats["rejected_views"] = int(has.sum() - res.used.sum())
        if cfg.one_view_chi2 > 0:
            one = ~ok & (has.sum(axis=1) == 1) & (self.since[tracked] <= cfg.one_view_frames)
            self._one_view(fr, np.flatnonzero(one), tracked, assign)
        return measured

    def _one_view(self, fr: Frame, rows: IntArray, tracked: IntArray, assign: IntArray) -> None:
        """A coasting marker that one camera sees (one blob in its 2D gate, no second view to triangulate with)
        is corrected by that blob: an extended Kalman update on the pixel (h = the camera's projection, H its
        Jacobian), the blob's ray pinning the two directions across it while the prediction keeps the depth.
        It stays coasting (`since` runs on: it is output as a prediction and lost as before), but its
        prediction no longer drifts across the ray. Only inside d² ≤ `one_view_chi2` on S = H P Hᵀ + σ², on
        a blob not flagged merged, and with no other tracked marker predicted within `one_view_clear` × its
        own distance (+ 3 gate floors) of the blob, and for `one_view_frames` after the last measurement (then the
        gate is wide and a lone blob in it may be a neighbour's). The blob stays free: a new marker's views may
        use it."""
        self._stats["one_view"] = 0
        if rows.size == 0:
            return
        cam = assign[rows].argmax(axis=1)  # the one camera with a blob
        blob = assign[rows, cam]
        cfg = self.config
        var = self.sigma_px**2 + cfg.gate_floor_px**2  # a blob's pixel variance, as the 2D gate's
        if kernels.active():  # the compiled kernel; the code below is its reference
            self._stats["one_view"] = kernels.one_view_update(
                (self.x, self.P),
                (fr.uv, fr.merged),
                (self._uv_pred, self._jt_pred),
                (rows, tracked, cam, blob),
                (var, cfg.one_view_chi2, cfg.one_view_clear, 3.0 * cfg.gate_floor_px),
            )
            return
        idx = tracked[rows]
        r = fr.uv[cam, blob] - self._uv_pred[rows, cam]  # (M, 2) px
        HT = np.stack(
            [self._jt_pred[rows, :, 2 * cam], self._jt_pred[rows, :, 2 * cam + 1]], axis=2
        )  # (M, 3, 2)
        P = self.P[idx]
        PHT = P[:, :, :3] @ HT  # (M, 6, 2)
        S = HT.transpose(0, 2, 1) @ PHT[:, :3] + var * np.eye(2)
        det = S[:, 0, 0] * S[:, 1, 1] - S[:, 0, 1] * S[:, 1, 0]
        S_inv = (
            np.stack([S[:, 1, 1], -S[:, 0, 1], -S[:, 1, 0], S[:, 0, 0]], axis=1).reshape(-1, 2, 2)
            / det[:, None, None]
        )
        d2 = np.einsum("mi,mij,mj->m", r, S_inv, r)
        ok = np.isfinite(d2) & (d2 <= cfg.one_view_chi2) & ~fr.merged[cam, blob]
        if cfg.one_view_clear > 0:
            # ... and no other tracked marker predicts itself near that blob (a neighbour's, with no view here)
            other = np.linalg.norm(self._uv_pred[:, cam] - fr.uv[cam, blob][None], axis=2)  # (T, M)
            other[rows, np.arange(rows.size)] = np.inf
            near = np.nanmin(np.where(np.isfinite(other), other, np.inf), axis=0)
            own = np.linalg.norm(r, axis=1)
            ok &= near > cfg.one_view_clear * own + 3.0 * cfg.gate_floor_px
        if not ok.any():
            return
        idx, K, r, HT, P = idx[ok], (PHT @ S_inv)[ok], r[ok], HT[ok], P[ok]
        self.x[idx] += (K @ r[..., None])[..., 0]
        P = P - K @ (HT.transpose(0, 2, 1) @ P[:, :3, :])
        self.P[idx] = 0.5 * (P + P.transpose(0, 2, 1))
        self._stats["one_view"] = int(ok.sum())

    def _refit_far(
        self, tracked: IntArray, uv: FloatArray, has: BoolArray, w: FloatArray, thr: FloatArray, res: Views
    ) -> None:
        """A fix whose outlier rejection dropped views and landed outside its prediction's gate (d² on P⁻ >
        `gate_chi2`) is fitted again dropping, each round, the view whose removal leaves the least χ² + d² to
        the prediction (`triangulate_views` with a prior), and kept if that fit is consistent and inside the
        gate: dropping the view that reprojects worst can drop a right one (an outlier pulls the fit towards
        itself) and leave a wrong pair that agrees tens of mm off in depth (dense_ring, frame 12: a newborn
        thrown onto its neighbour). With `refit_nearer`, the views a young fix dropped are also fitted on their
        own, and that fit replaces it when it is consistent, inside the gate, nearer the prediction and has as
        many views (a two-two split between two markers: paper_scene frame 31, a re-acquired ankle took the
        heel's pair 93 mm off while its own lay 36 mm off). Edits `res` in place."""
        cfg = self.config
        self._stats["refit"] = 0
        # Only a marker whose velocity is still unknown (a newborn, or one re-initialised): a wrong pair throws it
        # far, and its prediction is all there is to tell; an established track's drift is the data's to correct
        dropped = np.flatnonzero(np.any(has & ~res.used, axis=1) & np.isfinite(res.X[:, 0]))
        if dropped.size == 0:
            return
        vel_var = np.trace(self.P[tracked[dropped], 3:, 3:], axis1=1, axis2=2) / 3.0
        dropped = dropped[vel_var > (0.5 * cfg.init_vel_sigma_mm_s) ** 2]
        if dropped.size == 0:
            return
        Pinv = inv3(self.P[tracked[dropped], :3, :3] + self._calib_cov)
        x = self.x[tracked[dropped], :3]

        def d2_of(X: FloatArray, k: BoolArray | slice = slice(None)) -> FloatArray:
            """d² on P⁻ of fixes X to the predictions (`k`: of which rows)."""
            dx = X - x[k]
            return np.asarray(np.einsum("ki,kij,kj->k", dx, Pinv[k], dx), dtype=np.float64)

        d2 = d2_of(res.X[dropped])
        far = d2 > cfg.gate_chi2
        if far.any():
            rows = dropped[far]
            alt = triangulate_views(
                self.cams, uv[rows], has[rows], w[rows], thr[rows], cfg.min_views, (x[far], Pinv[far])
            )
            alt_d2 = d2_of(alt.X, far)
            good = consistent(alt, thr[rows], cfg.min_views) & (alt_d2 <= cfg.gate_chi2)
            # never fewer views: a track gone astray keeps no wrong pair
            good &= alt.n_views >= res.n_views[rows]
            put_views(res, rows[good], alt, np.flatnonzero(good))
            d2[np.flatnonzero(far)[good]] = alt_d2[good]
            self._stats["refit"] = int(good.sum())
        if cfg.refit_nearer:
            # The views outlier rejection dropped, on their own: the other marker's pair of a two-two split.
            # (Not the prior's leave-one-out inside the gate: a newborn placed on a ghost keeps to it so.)
            left = ~res.used[dropped] & has[dropped]
            other = triangulate_views(self.cams, uv[dropped], left, w[dropped], thr[dropped], cfg.min_views)
            better = consistent(other, thr[dropped], cfg.min_views) & (other.n_views >= res.n_views[dropped])
            better &= d2_of(other.X) <= np.minimum(cfg.gate_chi2, d2)
            put_views(res, dropped[better], other, np.flatnonzero(better))
            self._stats["refit"] += int(better.sum())

    def _assign_2d(self, fr: Frame, tracked: IntArray) -> IntArray:
        """Steps 2–3: blob of every tracked marker (T) in every camera, (T, C), -1 = none.

        Projects each marker with its image covariance S = J P Jᵀ + σ² + floor² and gates blobs by the
        Mahalanobis distance d² ≤ `gate_chi2` and |r| ≤ `max_gate_px`. Only the squared pixel distance is
        computed for the (camera, marker, blob) triples `gate_px` finds near each other; since
        d² ≥ |r|² / λmax(S), blobs beyond chi2·λmax are out without a Mahalanobis distance, which is evaluated
        on the few pairs left."""
        cfg = self.config
        n_cam, n_blob = fr.usable.shape
        n_t = tracked.size
        var = self.sigma_px**2 + cfg.gate_floor_px**2
        if kernels.active():  # the compiled kernels; the code below is their reference
            c = self.cams
            uv_pred, JT, z, MT = kernels.project_gate(
                self.x[tracked, :3], self.P[tracked, :3, :3], (c.A01, c.R2, c.A2, c.t01, c.t2, c.f2, c.c2)
            )
            self._uv_pred, self._uv_rows, self._z_pred, self._jt_pred = uv_pred, tracked, z, JT
            k = kernels.gate_assign(
                fr.uv, uv_pred, MT, JT, z, var, cfg.gate_chi2, cfg.max_gate_px, cfg.min_depth_mm
            )
            hungarian_cameras(k.cams, k.rows, k.cols, k.costs, k.left, k.assign)
            return k.assign
        uv_pred, JT, z = self.cams.project_kc(self.x[tracked, :3], jacobian=True)  # (T, C, 2), (T, 3, 2C)
        # S (T, C, 2, 2) = J P Jᵀ + var·I by its entries: (J P)ᵀ = P Jᵀ per marker in one matmul, then the
        # diagonal (a, d) and the off-diagonal b as column products with Jᵀ.
        MT = self.P[tracked, :3, :3] @ JT  # (T, 3, 2C)
        self._uv_pred, self._uv_rows, self._z_pred, self._jt_pred = uv_pred, tracked, z, JT
        p = MT * JT
        ad = (p[:, 0] + p[:, 1] + p[:, 2] + var).reshape(n_t, n_cam, 2)
        q = MT[:, :, 0::2] * JT[:, :, 1::2]  # (T, 3, C)
        a, b, d = ad[..., 0], q[:, 0] + q[:, 1] + q[:, 2], ad[..., 1]
        det = a * d - b * b
        half = 0.5 * (a + d)
        lam = half + np.sqrt(np.maximum(half * half - det, 0.0))  # λmax(S)
        lim = np.minimum(cfg.gate_chi2 * lam * (1.0 + 1e-9), cfg.max_gate_px**2)
        lim = np.where(z > cfg.min_depth_mm, lim, -1.0)  # (T, C); NaN blobs and points behind fail too
        e, ex, ey = gate_px(fr.uv, uv_pred, lim)
        tc = e // n_blob  # flat (T, C) index
        row, cam = np.divmod(tc, n_cam)
        ae, be, de, dete = a.ravel()[tc], b.ravel()[tc], d.ravel()[tc], det.ravel()[tc]
        d2 = (de * ex * ex - 2.0 * be * ex * ey + ae * ey * ey) / dete  # rᵀ S⁻¹ r
        g = d2 <= cfg.gate_chi2
        cost = d2[g] + np.log(dete[g])
        return assign_sparse(cam[g], row[g], (e % n_blob)[g], cost, n_cam, n_t, n_blob)

    def _share_merged(self, fr: Frame, tracked: IntArray, assign: IntArray, uv: FloatArray) -> None:
        """Two predicted markers in one merged blob (touching markers): the blob is explained by both.

        A tracked marker short of views (≤ `min_views` blobs assigned) with no blob in a camera whose prediction
        lies inside a blob flagged merged that another marker took (within `merged_share` of the blob's radii: d² ≤ 4·share² on the second moments of a disc of
        its radius) shares it: each gets the blob's centroid shifted by its own offset
        from the pair's mean prediction (the split by the predicted positions). The views keep the merged
        blob's low weight (`merged_sigma_px`), so the cameras that see the two apart lead. Both are flagged
        uncertain. Edits `assign` and `uv` (T, C) in place."""
        share = self.config.merged_share
        if share <= 0 or fr.spread is None:
            return
        pred = self._uv_pred  # (T, C, 2)
        few = np.count_nonzero(assign >= 0, axis=1) <= self.config.min_views  # the ones short of views
        if kernels.active():  # the compiled kernel; the code below is its reference
            frame = (fr.merged, fr.uv, fr.spread)
            kernels.share_merged(
                (assign, uv), pred, frame, few, 4.0 * share * share, (tracked, self.uncertain)
            )
            return
        taken = (assign >= 0) & fr.merged[self._cam_index, np.maximum(assign, 0)]
        t_m, c_m = np.nonzero(taken)
        t_x, c_x = np.nonzero((assign < 0) & few[:, None])
        if t_m.size == 0 or t_x.size == 0:
            return
        # The (marker without a blob, merged blob) pairs of the same camera: runs of the merged blobs by camera.
        order = np.argsort(c_m, kind="stable")
        t_m, c_m = t_m[order], c_m[order]
        start = np.searchsorted(c_m, c_x, side="left")
        x, k = expand(start, np.searchsorted(c_m, c_x, side="right") - start)  # (E,) each
        b_m = assign[t_m, c_m]
        sxx, sxy, syy = np.moveaxis(fr.spread[c_m[k], b_m[k]], -1, 0)  # (E,) each
        det = sxx * syy - sxy * sxy
        r = pred[t_x[x], c_x[x]] - fr.uv[c_m[k], b_m[k]]  # (E, 2)
        with np.errstate(divide="ignore", invalid="ignore"):
            d2 = (syy * r[:, 0] ** 2 - 2 * sxy * r[:, 0] * r[:, 1] + sxx * r[:, 1] ** 2) / det
        hit = np.flatnonzero((det > 0) & (d2 <= 4.0 * share * share))
        if hit.size == 0:
            return
        hit = hit[np.lexsort((d2[hit], x[hit]))]  # by marker, nearest blob first
        hit = hit[np.r_[True, x[hit][1:] != x[hit][:-1]]]
        tx, cx, k = t_x[x[hit]], c_x[x[hit]], k[hit]
        _, first = np.unique(k, return_index=True)  # one sharer per merged blob (a pair, not a crowd)
        tx, cx, k = tx[first], cx[first], k[first]
        tj = t_m[k]
        blob = assign[tj, cx]
        centre = fr.uv[cx, blob]
        mid = 0.5 * (pred[tx, cx] + pred[tj, cx])
        assign[tx, cx] = blob
        uv[tx, cx] = centre + (pred[tx, cx] - mid)
        uv[tj, cx] = centre + (pred[tj, cx] - mid)
        self.uncertain[tracked[tx]] = True
        self.uncertain[tracked[tj]] = True

    def _double_blobs(self, fr: Frame, assign: IntArray) -> BoolArray | None:
        """The views (T, C) of blobs that hold two markers, flagged merged or not (a round blob of two markers
        ~1 px apart is not): another tracked marker with no blob in that camera predicts within `double_share`
        of the blob's radii (d² ≤ 4·share² on a disc's second moments, as in `_share_merged`), and the pair's
        mean prediction is nearer the centroid than the taker's own (a marker hidden behind the taker leaves the
        centroid on the taker). Such a view weighs as a merged blob's (`merged_sigma_px`): the fix leans on
        the cameras that see the two apart instead of a centroid biased by half their separation at full
        weight (§V: the viewpoint's weight). None where no view is such, or `double_share` = 0."""
        cfg = self.config
        if cfg.double_share <= 0 or fr.spread is None:
            return None
        r_max_px = 2.0 * float(np.sqrt(np.nanmax(fr.spread[..., 0], initial=0.0)))  # largest blob radius
        if kernels.active():  # the same views, compiled
            limits = ((cfg.double_share * r_max_px) ** 2, 4.0 * cfg.double_share**2, cfg.min_depth_mm)
            return kernels.double_blobs(fr.uv, fr.spread, assign, (self._uv_pred, self._z_pred), limits)
        n_t, n_cam = assign.shape
        n_blob = fr.uv.shape[1]
        owner = np.full((n_cam, n_blob), -1, dtype=np.int64)  # (C, B) row that took each blob
        t_m, c_m = np.nonzero(assign >= 0)
        owner[c_m, assign[t_m, c_m]] = t_m
        # The markers with no blob in a camera they are in front of, and the blobs near their predictions
        free = (assign < 0) & (self._z_pred > cfg.min_depth_mm)
        e, ex, ey = gate_px(fr.uv, self._uv_pred, np.where(free, (cfg.double_share * r_max_px) ** 2, -1.0))
        tc, blob = np.divmod(e, n_blob)
        tx, cam = np.divmod(tc, n_cam)
        tj = owner[cam, blob]
        keep = tj >= 0  # a blob another marker took
        tx, cam, blob, tj, ex, ey = tx[keep], cam[keep], blob[keep], tj[keep], ex[keep], ey[keep]
        if tx.size == 0:
            return None
        sxx, sxy, syy = np.moveaxis(fr.spread[cam, blob], -1, 0)
        det = sxx * syy - sxy * sxy
        with np.errstate(divide="ignore", invalid="ignore"):  # rᵀ Σ⁻¹ r, r = centroid − other's prediction
            d2 = (syy * ex * ex - 2 * sxy * ex * ey + sxx * ey * ey) / det
        r_j = fr.uv[cam, blob] - self._uv_pred[tj, cam]  # centroid − the taker's prediction
        r_mid = 0.5 * (r_j + np.stack([ex, ey], axis=1))  # centroid − the pair's mean prediction
        hit = (det > 0) & (d2 <= 4.0 * cfg.double_share**2) & ((r_mid**2).sum(axis=1) < (r_j**2).sum(axis=1))
        if not hit.any():
            return None
        double = np.zeros((n_t, n_cam), dtype=bool)
        double[tj[hit], cam[hit]] = True
        return double

    def _frame(self, frame_index: int, t_ns: int, cls: NDArray[np.int8]) -> FusedFrame:
        """The output: with a prior n, one row per ID (NaN where not output); with n unknown, one row per marker
        output this frame, in ID order (the row count varies from frame to frame)."""
        out = cls > 0
        measured = out & (cls != PREDICTED)
        n_meas = int(np.count_nonzero(measured))
        n_out = int(np.count_nonzero(out))
        self._stats.update(
            {
                "measured": n_meas,
                "predicted": n_out - n_meas,
                "lost": int(np.count_nonzero(self.alive & ~out)),
                "views_mean": int(self.views[measured].sum()) / n_meas if n_meas else 0.0,
            }
        )
        if not self.known_n:  # every row output: no NaN rows
            rows = np.flatnonzero(out)
            rows = rows[np.argsort(self.id_of[rows], kind="stable")]
            ids = self.id_of[rows]
            names = self._id_names
            if len(names) > 4 * self.n + 64:  # IDs are never reused: forget the dead ones' names now and then
                names.clear()
            labels = tuple([names.get(i) or names.setdefault(i, f"ID{i}") for i in ids.tolist()])
            m = measured[rows]
            return FusedFrame(
                frame_index=frame_index,
                ids=ids,
                labels=labels,
                p_mm=self.x[rows, :3],
                v_mm_s=self.x[rows, 3:],
                a_mm_s2=self.accel[rows],
                err_p_mm=np.sqrt(np.diagonal(self.P[rows, :3, :3], axis1=1, axis2=2)),
                marker_class=cls[rows],
                n_sources=np.where(m, self.views[rows], 0).astype(np.int16),
                timestamps_ns={"fused": t_ns},
                residual_px=np.where(m, self.residual_px[rows], 0.0),
                camera_mask=np.where(m, self.cam_mask[rows], 0).astype(np.int64),
                uncertain=self.uncertain[rows],
            )
        p = np.where(out[:, None], self.x[:, :3], np.nan)
        sigma = np.sqrt(np.diagonal(self.P[:, :3, :3], axis1=1, axis2=2))
        m = measured
        return FusedFrame(
            frame_index=frame_index,
            ids=self.id_of.copy(),
            labels=self.labels,
            p_mm=p,
            v_mm_s=np.where(out[:, None], self.x[:, 3:], np.nan),
            a_mm_s2=np.where(out[:, None], self.accel, np.nan),
            err_p_mm=np.where(out[:, None], sigma, np.nan),
            marker_class=cls.copy(),
            n_sources=np.where(m, self.views, 0).astype(np.int16),
            timestamps_ns={"fused": t_ns},
            residual_px=np.where(m, self.residual_px, np.where(out, 0.0, np.nan)),
            camera_mask=np.where(m, self.cam_mask, 0).astype(np.int64),
            uncertain=self.uncertain & out,
        )

    def _feedback(self, local: Sequence[LocalTracks], fr: Frame, frame_index: int) -> list[Feedback]:
        """Step 9: global ID of each local track whose blobs a marker used; `GHOST_ID` for a split match."""
        if not local:
            return []
        owner = np.full(fr.uv.shape[:2], -1, dtype=np.int64)  # (C, B) marker using each blob
        j, c = np.nonzero(self.blob_of >= 0)
        owner[c, self.blob_of[j, c]] = j
        keys, vals = blob_keys(fr.raw_px(), owner)
        sizes = [len(t) for t in local]
        if sum(sizes) == 0:
            return [
                Feedback(t.subsystem_id, frame_index, t.local_id.copy(), t.global_id.copy(), t.p_mm)
                for t in local
            ]
        cams = np.concatenate([np.broadcast_to(np.asarray(t.cameras), (len(t), 2)) for t in local])
        uv = np.concatenate([t.uv_px for t in local])  # (R, 2, 2)
        sides = lookup(keys, vals, cams.ravel(), uv.reshape(-1, 2)).reshape(-1, 2)
        a, b = sides[:, 0], sides[:, 1]
        gid = np.where(a >= 0, a, b)
        gid = np.where((a >= 0) & (b >= 0) & (a != b), GHOST_ID, gid)
        pos = np.where((gid >= 0)[:, None], self.x[np.maximum(gid, 0), :3], np.nan)
        bounds = np.cumsum(sizes)[:-1]
        return [
            Feedback(t.subsystem_id, frame_index, t.local_id.copy(), g, q)
            for t, g, q in zip(local, np.split(gid, bounds), np.split(pos, bounds), strict=True)
        ]
