"""The `nview` mode's motion model: a constant-velocity Kalman filter over all n markers at once.

Owns `KalmanSteps`: predict (the paper's Step 1 / Eq. 2 with a covariance instead of the α-β error of Eq. 3),
update with a triangulated point and its covariance (Step 8), and a new identity's initial state. Not here:
which measurement belongs to which marker (`fusion.nview.mode`, `.births`).
"""

from __future__ import annotations

import numpy as np

from fusion.nview.common import EYE3, FloatArray, IntArray
from fusion.nview.noise import BlobNoise
from mvcap import kernels
from mvcap.geometry import inv3


class KalmanSteps(BlobNoise):
    """Constant-velocity Kalman filter of every marker: (n, 6) states `x`, (n, 6, 6) covariances `P`."""

    def _predict(self, dt_s: float) -> None:
        """Step 1 with a covariance: x ← F x, P ← F P Fᵀ + Q (white-acceleration constant velocity)."""
        F, FT, Q = self._transition(dt_s)
        a = self.alive
        # A whipping limb: the white acceleration's σ follows the marker's own (smoothed) acceleration, so its
        # gate (from P) opens while it accelerates and closes again when it moves steadily.
        if kernels.active():  # the compiled kernel (the scale too); the code below is its reference
            top = self._accel_top()
            kernels.kf_predict((self.x, self.P), a, (F, Q), self.accel, (self.config.accel_sigma_mm_s2, top))
        else:
            scale = self._accel_scale()
            if a.all():
                self.x = self.x @ FT
                self.P = F @ self.P @ FT + scale[:, None, None] * Q
            else:
                self.x[a] = self.x[a] @ FT
                self.P[a] = F @ self.P[a] @ FT + scale[a, None, None] * Q
        lost = a & (self.since > self._max_predict)
        if lost.any():
            # A lost marker stops moving; its uncertainty grows to a cap (the gate to take it back).
            self.x[lost, 3:] = 0.0
            cap = self.config.max_lost_sigma_mm**2
            big = lost & (self.P[:, 0, 0] > cap)
            self.P[big] = np.diag([cap] * 3 + [self.config.init_vel_sigma_mm_s**2] * 3)

    def _accel_scale(self) -> FloatArray:
        """Per-marker factor (n,) on the process noise Q: (|a| / `accel_sigma_mm_s2`)², within [1,
        `accel_scale_max`²]; a the marker's smoothed finite-difference acceleration."""
        top = self._accel_top()
        if top <= 1.0:
            return np.ones(self.n)
        a = np.sqrt((self.accel * self.accel).sum(axis=1)) / self.config.accel_sigma_mm_s2
        return np.asarray(np.clip(a, 1.0, top) ** 2, dtype=np.float64)

    def _accel_top(self) -> float:
        """The bound on `_accel_scale`'s |a| / σ: `accel_scale_max`, and the acceleration's share of one frame's
        motion, ½ s σ Δt², stays ≤ `accel_step_mm` (at a low frame rate the finite-difference acceleration is
        mostly noise, and the gate is wide already)."""
        cfg = self.config
        step_mm = 0.5 * cfg.accel_sigma_mm_s2 * self._dt_s**2
        return float(min(cfg.accel_scale_max, cfg.accel_step_mm / max(step_mm, 1e-12)))

    def _transition(self, dt_s: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """F (6, 6), Fᵀ and Q (6, 6) of the constant-velocity model over dt_s, built once per distinct dt."""
        got = self._fq.get(dt_s)
        if got is None:
            F = np.eye(6)
            F[:3, 3:] = dt_s * np.eye(3)
            q = self.config.accel_sigma_mm_s2**2
            Q = np.zeros((6, 6))
            Q[:3, :3] = q * dt_s**4 / 4 * np.eye(3)
            Q[:3, 3:] = Q[3:, :3] = q * dt_s**3 / 2 * np.eye(3)
            Q[3:, 3:] = q * dt_s**2 * np.eye(3)
            got = self._fq[dt_s] = (F, np.ascontiguousarray(F.T), Q)
        return got

    def _update(self, idx: IntArray, z: FloatArray, R: FloatArray) -> None:
        """Step 8 with a covariance: Kalman update of markers `idx` with 3D measurements z (K, 3), R (K, 3, 3)."""
        if idx.size == 0:
            return
        if kernels.active():  # the compiled kernel; the code below is its reference
            kernels.kf_update((self.x, self.P, self.accel), self.since, (idx, z, R), 1.0 / self.rate_hz)
            return
        P = self.P[idx]
        S = P[:, :3, :3] + R
        K = (inv3(S) @ P[:, :3, :]).transpose(0, 2, 1)  # P Hᵀ S⁻¹ (S symmetric)
        v_old = self.x[idx, 3:].copy()
        self.x[idx] += (K @ (z - self.x[idx, :3])[..., None])[..., 0]
        P = P - K @ P[:, :3, :]
        self.P[idx] = 0.5 * (P + P.transpose(0, 2, 1))
        dt = 1.0 / self.rate_hz
        cont = self.since[idx] <= 1  # measured in the previous frame too
        self.accel[idx] = np.where(
            cont[:, None], 0.7 * self.accel[idx] + 0.3 * (self.x[idx, 3:] - v_old) / dt, 0.0
        )

    def _init(self, idx: IntArray, z: FloatArray, R: FloatArray, v: FloatArray | None = None) -> None:
        """A new identity (or a lost one taken back far away): position z, velocity 0 (or `v` (K, 3) mm/s, a lost
        marker's partners') ± `init_vel_sigma`."""
        if idx.size == 0:
            return
        self.x[idx, :3], self.x[idx, 3:] = z, 0.0 if v is None else v
        P = np.zeros((idx.size, 6, 6))
        P[:, :3, :3] = R
        P[:, 3:, 3:] = self.config.init_vel_sigma_mm_s**2 * EYE3
        self.P[idx] = P
        self.alive[idx] = True
        self.accel[idx] = 0.0
