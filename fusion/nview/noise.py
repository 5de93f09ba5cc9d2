"""The blob noise model of `nview`: each view's weight and outlier threshold, and σ estimated online.

Owns `BlobNoise`: inverse variances (1/px²) of the views, their reprojection thresholds (k·σ within
[`reproj_min_px`, `reproj_px`]; a blob flagged merged has `merged_sigma_px`) and the online estimate of σ from
the residuals. Not here: the triangulation that uses them (`fusion.nview.views`).
"""

from __future__ import annotations

import math

import numpy as np

from fusion.nview.blobs import Frame
from fusion.nview.common import BoolArray, FloatArray, IntArray
from fusion.nview.state import NViewState
from fusion.nview.views import Views
from mvcap import kernels


class BlobNoise(NViewState):
    """The views' weights and thresholds, and the blob noise σ estimated from the residuals."""

    def _weights(
        self, fr: Frame, blob: IntArray, double: BoolArray | None = None
    ) -> tuple[FloatArray, FloatArray]:
        """Inverse variances w (K, C), 1/px², of the blobs `blob` (K, C) (-1 = none: weight 0), and the views'
        outlier thresholds (K, C), px: k·σ of each blob within [`reproj_min_px`, `reproj_px`]. A view flagged
        merged, or in `double` (K, C) (a blob holding two markers, `NViewFusion._double_blobs`), has those of
        `merged_sigma_px`."""
        cfg = self.config
        has = blob >= 0
        w_one, t_one = self._weight_of(self.sigma_px)
        if not fr.any_merged and double is None:
            return np.where(has, w_one, 0.0), np.where(has, t_one, cfg.reproj_px)
        merged = fr.merged[self._cam_index, np.maximum(blob, 0)]
        w_m, t_m = self._weight_of(cfg.merged_sigma_px)
        if double is not None:
            merged = merged | double
        w = np.where(has, np.where(merged, w_m, w_one), 0.0)
        return w, np.where(has, np.where(merged, t_m, t_one), cfg.reproj_px)

    def _weight_of(self, sigma_px: float) -> tuple[float, float]:
        """Inverse variance, 1/px², and outlier threshold, px, of a blob of noise σ = `sigma_px`."""
        cfg = self.config
        w = sigma_px**-2
        thr = min(max(cfg.reproj_k_sigma * (1.0 / math.sqrt(w)), cfg.reproj_min_px), cfg.reproj_px)
        return w, float(thr)

    def _adapt_sigma(self, res: Views, ok: BoolArray, w: FloatArray, any_merged: bool) -> None:
        """Blob noise from the residuals: E[Σ r²] = σ² (2N − 3) for N views; pooled over the points without a
        merged view (`any_merged`: the frame has some), smoothed over frames."""
        if not self.config.adapt_sigma:
            return
        if kernels.active():  # the compiled sums; the code below is their reference
            w_min = self.sigma_px**-2 * 0.999 if any_merged else None
            dof, sq = kernels.sigma_sums(res.used, res.err, w, ok, w_min)
            if dof >= 4:
                self._set_sigma(sq / dof)
            return
        if any_merged:
            ok = ok & np.all(~res.used | (w >= self.sigma_px**-2 * 0.999), axis=1)
        dof = int((2 * res.n_views[ok] - 3).sum())
        if dof < 4:
            return
        sq = np.nansum(np.where(res.used[ok], res.err[ok], 0.0) ** 2)
        self._set_sigma(float(sq / dof))

    def _set_sigma(self, est: float) -> None:
        """σ smoothed over frames towards this frame's estimate `est` (px²)."""
        self.sigma_px = float(np.sqrt(max(0.95 * self.sigma_px**2 + 0.05 * est, self.config.min_sigma_px**2)))
        self._stats["sigma_px"] = round(self.sigma_px, 4)
