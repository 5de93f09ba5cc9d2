"""One frame set's blobs as `nview` reads them, and the blob keys of the feedback (Step 9).

Owns `Frame` (every camera's blobs in ideal pixels, NaN-padded, with their merged flags) and the exact integer
keys that find which marker used a blob a subsystem names (`blob_keys`, `lookup`). Not here: undistortion
(`fusion.tracker` hands the normalised coordinates in), assignment.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from fusion.nview.common import BoolArray, FloatArray, IntArray
from mvcap import kernels
from mvcap.detection import DetectionConfig
from mvcap.geometry import CameraStack
from mvcap.messages import Blobs2D

_SPLIT_ELONGATION = DetectionConfig().split_elongation  # the detector splits blobs at least this elongated
_DISC = np.array([1.0, 0.0, 1.0])  # σxx², σxy, σyy² of a disc per r²/4


@dataclass
class Frame:
    """One frame set's blobs in ideal pixels: uv (C, B, 2) padded with NaN, usable (C, B), merged (C, B).

    `blobs` are the messages themselves (their raw pixels key the feedback of Step 9). `whole` (C, B): a merged
    blob the detector left whole (one centroid for two touching markers; not one of the two halves it splits
    off a clearly double blob, which are flagged merged too but have half its area and the low roundness of
    the double), or a half too small (< `split_min_area_px`) for the split to find either marker's centroid: no
    marker may be born from it. `spread` (C, B, 3): each blob's extent as second moments σxx², σxy, σyy² (px²)
    of a disc of its radius r: r²/4, 0, r²/4 (NaN where no radius; None when no camera sent radii)."""

    uv: FloatArray
    usable: BoolArray
    merged: BoolArray
    blobs: Sequence[Blobs2D]
    any_merged: bool
    whole: BoolArray | None = None
    spread: FloatArray | None = None

    @classmethod
    def build(
        cls,
        cams: CameraStack,
        blobs: Sequence[Blobs2D],
        norm: Sequence[FloatArray],
        split_min_area_px: float = 0.0,
    ) -> Frame:
        n_cam = len(norm)
        counts = np.array([len(x) for x in norm], dtype=np.int64)
        b_max = int(counts.max(initial=0))
        whole = spread = None
        if not b_max:
            return cls(
                np.zeros((n_cam, 0, 2)), np.zeros((n_cam, 0), bool), np.zeros((n_cam, 0), bool), blobs, False
            )
        # A disc's moments: a gate on the blob's own shared worse on `dense` (RMSE 3.75 vs 3.58 mm).
        radius = [b.radius_px for b in blobs]
        sizes, k_of = [r.size for r in radius], counts.tolist()
        has_spread = sizes == k_of or any(n and n == k for n, k in zip(sizes, k_of, strict=True))
        if kernels.active():  # the compiled fill; the code below is its reference
            fields = (
                _per_blob([b.merged for b in blobs], counts, False).astype(bool),
                _per_blob([b.roundness for b in blobs], counts, 0.0),
                _per_blob([b.area_px for b in blobs], counts, np.inf),
                _per_blob(radius, counts, np.nan),
            )
            k = kernels.frame_fill(
                np.concatenate(norm), counts, (cams.f, cams.c), fields, (_SPLIT_ELONGATION, split_min_area_px)
            )
            whole, spread = (k.whole if k.any_merged else None), (k.spread if has_spread else None)
            return cls(k.uv, k.usable, k.merged, blobs, k.any_merged, whole, spread)
        uv = np.full((n_cam, b_max, 2), np.nan)
        merged = np.zeros((n_cam, b_max), dtype=bool)
        cam = np.repeat(np.arange(n_cam), counts)
        at = np.arange(cam.size) + np.repeat(np.arange(n_cam) * b_max - (np.cumsum(counts) - counts), counts)
        uv.reshape(-1, 2)[at] = np.concatenate(norm) * cams.f[cam] + cams.c[cam]  # at: (camera, slot) flat
        # Blobs flagged merged stay usable, with less weight (`merged_sigma_px`): their centroid is biased.
        m = _per_blob([b.merged for b in blobs], counts, False).astype(bool)
        merged.reshape(-1)[at] = m
        any_merged = bool(m.any())
        if any_merged:
            # Halves of a split keep the double's roundness (< 1/split); a half of a blob a few pixels across
            # is no marker's centroid.
            round_ = _per_blob([b.roundness for b in blobs], counts, 0.0)
            area = _per_blob([b.area_px for b in blobs], counts, np.inf)
            whole = np.zeros_like(merged)
            whole.reshape(-1)[at] = m & ((round_ * _SPLIT_ELONGATION > 1.0) | (area < split_min_area_px))
        if has_spread:
            spread = np.full((n_cam, b_max, 3), np.nan)
            spread.reshape(-1, 3)[at] = (_per_blob(radius, counts, np.nan) ** 2 / 4)[:, None] * _DISC
        return cls(uv, np.isfinite(uv[..., 0]), merged, blobs, any_merged, whole, spread)

    def raw_px(self) -> FloatArray:
        """The blobs' raw (distorted) centroids (C, B, 2), NaN-padded like `uv`."""
        px = np.full(self.uv.shape, np.nan)
        for c, b in enumerate(self.blobs):
            xy = b.xy_px.reshape(-1, 2)
            px[c, : len(xy)] = xy
        return px


def _per_blob(parts: list[FloatArray] | list[BoolArray], counts: IntArray, fill: float | bool) -> FloatArray:
    """Every camera's per-blob field concatenated (M,); `fill` for a camera that sent none or the wrong
    number of values."""
    k = counts.tolist()
    if [p.size for p in parts] == k:
        return np.concatenate(parts)
    return np.concatenate([p if p.size == n else np.full(n, fill) for p, n in zip(parts, k, strict=True)])


def _key(cam: int | IntArray, px: FloatArray) -> IntArray:
    """An exact integer key of a blob: camera and its distorted centroid to 1/256 px."""
    q = np.round(np.nan_to_num(px, nan=-1.0) * 256.0).astype(np.int64) & ((1 << 22) - 1)
    return np.asarray((np.asarray(cam, dtype=np.int64) << 44) | (q[..., 0] << 22) | q[..., 1], dtype=np.int64)


def blob_keys(px: FloatArray, owner: IntArray) -> tuple[IntArray, IntArray]:
    c, b = np.nonzero(owner >= 0)
    keys = _key(c, px[c, b])
    order = np.argsort(keys)
    return keys[order], owner[c, b][order]


def lookup(keys: IntArray, vals: IntArray, cam: IntArray, uv_px: FloatArray) -> IntArray:
    """Marker owning each blob uv_px (M, 2) of camera `cam` (M,) (-1 = none or unseen)."""
    if keys.size == 0 or uv_px.shape[0] == 0:
        return np.full(uv_px.shape[0], -1, dtype=np.int64)
    k = _key(cam, uv_px)
    pos = np.clip(np.searchsorted(keys, k), 0, keys.size - 1)
    hit = (keys[pos] == k) & np.isfinite(uv_px[:, 0])
    return np.asarray(np.where(hit, vals[pos], -1), dtype=np.int64)
