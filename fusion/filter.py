"""The paper's "extended 3D Kalman filter": an α-β tracker over n markers at once (paper §III.A, Eqs. 1–7).

Owns `AlphaBetaFilter`, the per-marker motion state of Eq. (1), held as (n, 3) arrays so that one call updates
every marker. Not here: deciding which measurement belongs to which marker (`fusion.paper`), triangulation
(`fusion.subsystem`).

Reading of the paper's equations (they leave two points open; the choices are stated here and in docs/fusion.md):
- the "calculated" velocity and acceleration are finite differences of the fused positions,
  v_{k+1} = (p_{k+1} − p_last) / (frames since the last measurement · Δt), a_{k+1} = (v̂_{k+1} − v̂_k) / Δt;
- Eq. (2) predicts with the filtered v̂ and â (with α = β = 1 this is exactly the raw v and a);
- Δp is measured as |p − p̂| whenever the marker is measured (the paper's Table II "Error"), and propagated by
  Eq. (3) while the marker is only predicted, so the adaptive gate ε2 widens during an occlusion;
- while a marker is only predicted (class 3) the paper keeps extrapolating Eq. (2); with a walking body's
  swing accelerations (several m/s²) that flies off quadratically within a tenth of a second, so v̂ and â may be
  damped per predicted frame (`coast_v_decay`, `coast_a_decay`; 1.0 = the paper's undamped Eq. 2): v̂ relaxes
  towards a common velocity given by the caller (the markers' shared motion; zero if none), â towards zero.
  What the damping takes out of the prediction is added to the predictive errors Δv, Δa, so Eq. (3) — and the
  gate ε2 built on it — still grows with the motion the prediction no longer follows.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from mvcap import kernels

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class FilterConfig:
    """α weighs the newest velocity (Eqs. 4–5), β the newest acceleration (Eqs. 6–7); 0 ≤ α, β ≤ 1."""

    alpha: float = 0.6
    beta: float = 0.3
    rate_hz: float = 240.0
    predict_acceleration: bool = True  # use â in Eq. (2); off = constant-velocity prediction
    coast_v_decay: float = 1.0  # factor on v̂ per frame while only predicted (1.0 = undamped Eq. 2)
    coast_a_decay: float = 1.0  # factor on â per frame while only predicted


class AlphaBetaFilter:
    """The ten parameters of Eq. (1) for n markers: p, p̂, Δp, v, v̂, Δv, a, â, Δa (each (n, 3), mm and s).

    `p` is NaN for a marker that has never been measured. `acquired` (n,) says which markers have a state.
    """

    def __init__(self, n_markers: int, config: FilterConfig | None = None) -> None:
        self.config = config or FilterConfig()
        if not (0.0 <= self.config.alpha <= 1.0 and 0.0 <= self.config.beta <= 1.0):
            raise ValueError(f"alpha and beta must be in [0, 1], got {self.config.alpha}, {self.config.beta}")
        self.n = n_markers
        self.dt_s = 1.0 / self.config.rate_hz
        self.reset()

    def reset(self) -> None:
        n = self.n
        nan = np.full((n, 3), np.nan)
        self.p, self.p_hat = nan.copy(), nan.copy()
        self.v, self.v_hat, self.a, self.a_hat = (np.zeros((n, 3)) for _ in range(4))
        self.dp, self.dv, self.da = (np.zeros((n, 3)) for _ in range(3))
        self.dp_hat = np.zeros((n, 3))  # Eq. (3) predicted error for the next frame
        self.p_last = nan.copy()  # last measured position
        self.frames_since = np.zeros(n, dtype=np.int64)  # frames since the last measurement
        self.n_measured = np.zeros(n, dtype=np.int64)

    @property
    def acquired(self) -> BoolArray:
        return np.asarray(np.isfinite(self.p[:, 0]), dtype=np.bool_)

    def predict(self) -> FloatArray:
        """Step 1, Eqs. (2) and (3): p̂_{k+1} = p_k + v̂_k Δt + ½ â_k Δt², Δp̂_{k+1} = Δp_k + Δv_k Δt + ½ Δa_k Δt².

        Returns p̂ (n, 3); NaN for markers never measured.
        """
        dt = self.dt_s
        if kernels.active():  # the compiled kernel; the code below is its reference
            state = (self.p, self.v_hat, self.a_hat, self.dp, self.dv, self.da)
            self.p_hat, self.dp_hat = kernels.ab_predict(state, dt, self.config.predict_acceleration)
            return self.p_hat
        acc = self.a_hat if self.config.predict_acceleration else np.zeros_like(self.a_hat)
        dacc = self.da if self.config.predict_acceleration else np.zeros_like(self.da)
        self.p_hat = self.p + self.v_hat * dt + 0.5 * acc * dt * dt
        self.dp_hat = self.dp + self.dv * dt + 0.5 * dacc * dt * dt
        return self.p_hat

    def update(
        self, measured_mm: FloatArray, is_measured: BoolArray, coast_v_mm_s: FloatArray | None = None
    ) -> FloatArray:
        """Step 8, Eqs. (3)–(7): take the fused positions (n, 3) of the markers with `is_measured` (n,).

        Measured markers: p = measurement, Δp = |p − p̂| (Table II), new v, a and their errors by Eqs. (4)–(7).
        First measurement: p = measurement, v = a = 0. Others: p = p̂ and Δp = Δp̂ (Eq. 3); v̂ relaxes towards
        `coast_v_mm_s` (3,) (default zero) and â towards zero by the coast decays. Returns Δp (n, 3).
        """
        if kernels.active():  # the compiled kernel; the code below is its reference
            self._update_compiled(measured_mm, is_measured, coast_v_mm_s)
            return self.dp
        m = np.asarray(is_measured, dtype=bool) & np.logical_and.reduce(np.isfinite(measured_mm), axis=1)
        first = m & (self.n_measured == 0)
        cont = m & ~first
        pred_only = ~m & self.acquired
        if np.count_nonzero(cont):
            self._update_continuing(measured_mm, cont)
        if np.count_nonzero(first):
            for arr in (self.v, self.v_hat, self.a, self.a_hat, self.dp, self.dv, self.da):
                arr[first] = 0.0
        m_col = m[:, None]
        np.copyto(self.p, measured_mm, where=m_col)
        np.copyto(self.p_last, measured_mm, where=m_col)
        np.copyto(self.frames_since, 0, where=m)
        self.n_measured += m
        if np.count_nonzero(pred_only):
            self._update_predicted(pred_only, coast_v_mm_s)
        return self.dp

    def _update_compiled(
        self, measured_mm: FloatArray, is_measured: BoolArray, coast_v_mm_s: FloatArray | None
    ) -> None:
        """`update` by `mvcap.kernels.ab_update`, in place (the same Eqs. 3–7, marker by marker)."""
        cfg = self.config
        target = np.zeros(3) if coast_v_mm_s is None else np.asarray(coast_v_mm_s, dtype=float)
        if not np.isfinite(target).all():
            target = np.nan_to_num(target)
        state = (self.p, self.p_hat, self.dp, self.dp_hat, self.v, self.v_hat, self.dv, self.a, self.a_hat)
        kernels.ab_update(
            measured_mm,
            is_measured,
            target,
            (cfg.alpha, cfg.beta, self.dt_s, cfg.coast_v_decay, cfg.coast_a_decay),
            (*state, self.da, self.p_last),
            (self.frames_since, self.n_measured),
        )

    def _update_continuing(self, measured_mm: FloatArray, cont: BoolArray) -> None:
        """Eqs. (4)–(7) and Table II's Δp for the markers `cont` (n,) measured again.

        Computed for all n rows at once (n is small, the numpy calls are what costs) and copied in where `cont`.
        """
        cfg = self.config
        c = cont[:, None]
        measured = np.where(c, measured_mm, self.p_last)  # other rows: finite or NaN, never ±inf
        elapsed_s = (self.frames_since + 1).astype(np.float64)[:, None] * self.dt_s
        # Continuing markers: finite-difference velocity over the frames since the last measurement.
        v_new = (measured - self.p_last) / elapsed_s
        v_hat_new = cfg.alpha * v_new + (1 - cfg.alpha) * self.v_hat  # Eq. (4)
        dv_new = cfg.alpha * np.abs(v_hat_new - v_new) + (1 - cfg.alpha) * self.dv  # Eq. (5)
        a_new = np.where(self.n_measured[:, None] >= 2, (v_hat_new - self.v_hat) / elapsed_s, 0.0)
        a_hat_new = cfg.beta * a_new + (1 - cfg.beta) * self.a_hat  # Eq. (6)
        da_new = cfg.beta * np.abs(a_hat_new - a_new) + (1 - cfg.beta) * self.da  # Eq. (7)
        np.copyto(self.dp, np.abs(measured - self.p_hat), where=c & np.isfinite(self.p_hat[:, :1]))
        for arr, new in (
            (self.v, v_new),
            (self.v_hat, v_hat_new),
            (self.dv, dv_new),
            (self.a, a_new),
            (self.a_hat, a_hat_new),
            (self.da, da_new),
        ):
            np.copyto(arr, new, where=c)

    def _update_predicted(self, pred_only: BoolArray, coast_v_mm_s: FloatArray | None) -> None:
        """Predicted only (class 3): the prediction stands in for the track; the error grows by Eq. (3)."""
        cfg = self.config
        c = pred_only[:, None]
        np.copyto(self.p, self.p_hat, where=c)
        np.copyto(self.dp, self.dp_hat, where=c)
        target = np.zeros(3) if coast_v_mm_s is None else np.asarray(coast_v_mm_s, dtype=float)
        if not np.isfinite(target).all():  # (np.nan_to_num is slow; the median velocity is finite)
            target = np.nan_to_num(target)
        v_new = target + (self.v_hat - target) * cfg.coast_v_decay
        a_new = self.a_hat * cfg.coast_a_decay
        np.copyto(self.dv, self.dv + np.abs(v_new - self.v_hat), where=c)
        np.copyto(self.da, self.da + np.abs(a_new - self.a_hat), where=c)
        np.copyto(self.v_hat, v_new, where=c)
        np.copyto(self.a_hat, a_new, where=c)
        self.frames_since += pred_only
