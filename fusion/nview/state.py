"""The `nview` mode's state: every marker's filter state, bookkeeping, snapshots and rigid-pair statistics.

Owns `NViewState`, the base of the mode's classes (`fusion.nview.noise` → `.filter` → `.reid` → `.births` →
`.mode`, one job each): the constructor and `reset`, which lay out every per-marker array the steps share, and
the slots of an unknown marker count: with no labels (n unknown, the default) the arrays have `n` slots that
grow (`_grow`) as markers appear; a slot whose marker died is reused under a new ID (`_claim`), so an ID is
never given to another marker. With labels (a prior n) there are n slots, slot = ID, none dies. Not here: any
step of the procedure.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from fusion.nview.common import FloatArray, IntArray, pair_index, pairs_of
from fusion.nview.config import NViewConfig
from mvcap.errors import ConfigError
from mvcap.geometry import CameraStack, Rig


class NViewState:
    """Every marker's state and the mode's constants; `reset` starts a new take."""

    def __init__(
        self,
        rig: Rig,
        labels: Sequence[str],
        rate_hz: float,
        marker_diameter_mm: float = 25.0,
        config: NViewConfig | None = None,
    ) -> None:
        if len(rig.cameras) < 2:
            raise ConfigError(f"nview fusion: rig {rig.name} needs at least two cameras")
        if len(rig.cameras) > 62:
            raise ConfigError(
                f"nview fusion: rig {rig.name} has {len(rig.cameras)} cameras; the mask holds 62"
            )
        self.rig = rig
        self.labels = tuple(labels)
        self.known_n = bool(self.labels)  # a prior marker count: n slots = n IDs, reserved for ever
        self.config = config or NViewConfig()
        self.n = len(self.labels) if self.known_n else max(1, self.config.initial_slots)
        self.rate_hz = float(rate_hz)
        self.radius_mm = marker_diameter_mm / 2
        self.cams = CameraStack.of(rig.cameras)
        self._max_predict = max(1, round(self.config.max_predict_s * self.rate_hz))
        self._max_lost = max(self._max_predict + 1, round(self.config.max_lost_s * self.rate_hz))
        self._cam_index = np.arange(len(rig.cameras))[None, :]
        self.min_sep_mm = self.config.min_separation_mm or marker_diameter_mm
        self._calib_cov = self.config.calib_sigma_mm**2 * np.eye(3)  # floor of every measurement covariance
        self._min_sin = float(np.sin(np.radians(self.config.min_ray_angle_deg)))  # acquisition's ray angle
        self.reset()

    def reset(self) -> None:
        if not self.known_n:
            self.n = max(1, self.config.initial_slots)
        n = self.n
        self.id_of = np.arange(n, dtype=np.int64) if self.known_n else np.full(n, -1, dtype=np.int64)
        self._next_id = n if self.known_n else 0  # the next never-used ID
        self.residual_px = np.full(n, np.nan)  # RMS reprojection residual of the views used, px
        self.cam_mask = np.zeros(n, dtype=np.int64)  # bit c: camera c's blob was used
        self.uncertain = np.zeros(n, dtype=bool)  # the tracker chose between close hypotheses this frame
        self._id_names: dict[int, str] = {}  # ID -> its row's name in the output ("ID12"), made once
        self._uv_pred: FloatArray = np.zeros((0, len(self.rig.cameras), 2))  # tracked markers' projections
        self._jt_pred: FloatArray = np.zeros((0, 3, 2 * len(self.rig.cameras)))  # ... their Jacobians Jᵀ
        self._uv_rows: IntArray = np.zeros(0, dtype=np.int64)  # ... of these markers
        self._z_pred: FloatArray = np.zeros((0, len(self.rig.cameras)))  # ... and their depths, mm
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
        # pair (i, j), i < j, at `pair_index(n)[i, j]` of (P + 1,), P = n(n − 1)/2; entry P (the diagonal)
        # stays 0.
        self.pair_n = np.zeros(n * (n - 1) // 2 + 1)
        self.pair_mean = np.zeros_like(self.pair_n)
        self.pair_m2 = np.zeros_like(self.pair_n)
        # This frame's measured markers (K,): predicted states (K, 6), covariances (K, 6, 6), frames unmeasured
        # (K,) and the triangulated fixes (K, 3) they were updated with
        self._prior: tuple[IntArray, FloatArray, FloatArray, IntArray, FloatArray] = (
            np.zeros(0, np.int64),
            np.zeros((0, 6)),
            np.zeros((0, 6, 6)),
            np.zeros(0, np.int64),
            np.zeros((0, 3)),
        )
        self._tent_p = np.zeros((0, 3))  # unconfirmed candidates of the last frame (tentative markers)
        self._tent_age = np.zeros(0, dtype=np.int64)
        self._dt_s = 1.0 / self.rate_hz
        self._stats: dict[str, Any] = {}
        self._fq: dict[float, tuple[FloatArray, FloatArray, FloatArray]] = {}  # F, Fᵀ, Q by Δt (s)

    def stats(self) -> dict[str, Any]:
        return dict(self._stats)

    def _claim(self, k: int) -> IntArray:
        """k free slots (no live marker) for new identities, each under a never-used ID; grows the arrays when
        fewer are free. A reused slot forgets its old marker: its pair statistics and its place in snapshots."""
        free = np.flatnonzero(~self.alive)
        if free.size < k:
            self._grow(max(2 * self.n, self.n + k - free.size))
            free = np.flatnonzero(~self.alive)
        slots = free[:k]
        if slots.size and not self.known_n:
            at = pair_index(self.n)[slots].ravel()
            self.pair_n[at] = self.pair_mean[at] = self.pair_m2[at] = 0.0
            self.snap_ok[:, slots] = False
            self.snap_of[slots] = 0
            self.id_of[slots] = self._next_id + np.arange(slots.size)
            self._next_id += slots.size
        return slots

    def _grow(self, n_new: int) -> None:
        """More slots (n unknown only): every per-marker array padded to `n_new`, the pair statistics re-laid."""
        if self.known_n:
            raise ConfigError(f"nview fusion: all {self.n} marker IDs of the prior marker count are in use")
        n = self.n
        k = n_new - n

        def pad(a: Any, value: float, axis: int = 0) -> Any:
            width = [(0, 0)] * a.ndim
            width[axis] = (0, k)
            return np.pad(a, width, constant_values=value)

        self.x, self.accel, self.last_p = pad(self.x, 0.0), pad(self.accel, 0.0), pad(self.last_p, 0.0)
        self.P = np.concatenate([self.P, np.tile(np.eye(6), (k, 1, 1))])
        self.alive, self.since, self.views = pad(self.alive, False), pad(self.since, 0), pad(self.views, 0)
        self.blob_of, self.id_of = pad(self.blob_of, -1), pad(self.id_of, -1)
        self.residual_px, self.cam_mask = pad(self.residual_px, np.nan), pad(self.cam_mask, 0)
        self.uncertain, self.snap_of = pad(self.uncertain, False), pad(self.snap_of, 0)
        snap_p = np.zeros((2 * n_new + 2, n_new, 3))
        snap_ok = np.zeros((2 * n_new + 2, n_new), dtype=bool)
        snap_p[: len(self.snap_p), :n], snap_ok[: len(self.snap_ok), :n] = self.snap_p, self.snap_ok
        self.snap_p, self.snap_ok = snap_p, snap_ok
        i, j = pairs_of(n)
        at = pair_index(n_new)[i, j]
        for name in ("pair_n", "pair_mean", "pair_m2"):
            old = getattr(self, name)
            new = np.zeros(n_new * (n_new - 1) // 2 + 1)
            new[at] = old[: i.size]
            setattr(self, name, new)
        self.n = n_new
