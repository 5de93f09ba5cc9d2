"""The whole fusion pipeline for one frame set: every binocular subsystem, the fusion centre, the feedback.

Owns `Tracker` and `auto_pairs`. `Tracker.step(blobs, frame_index, t_ns)` undistorts every camera's blobs once, in one batched pass,
runs each `fusion.subsystem.Subsystem` on its pair, hands the `LocalTracks` to the fusion mode (registry in
`fusion.modes`) and applies the mode's `Feedback` (paper Step 9) before the next frame. A mode that fuses from
the blobs alone (`uses_local_tracks = False`, e.g. `nview`) gets every camera's blobs and no subsystem runs: no
local tracks, no feedback. Used by `mvcap simulate`, `mvcap process` and the live appliance alike. Not here:
detection, recording, threads.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any, cast

import numpy as np
from numpy.typing import NDArray

from fusion.modes import BlobFusionMode, FusionMode, get_mode
from fusion.subsystem import Subsystem, SubsystemConfig
from mvcap.errors import ConfigError
from mvcap.geometry import Rig, Undistorter
from mvcap.messages import Blobs2D, FusedFrame, LocalTracks

FloatArray = NDArray[np.float64]

_SUBSYSTEM_KEYS = {
    "gate_px",
    "epipolar_px",
    "max_gap_mm",
    "reacquire_px",
    "ambiguity_px",
    "max_coast_frames",
    "min_depth_mm",
}


def _volume_centre(rig: Rig) -> FloatArray:
    """Least-squares point closest to every optical axis: the middle of the capture volume (3,), mm."""
    a = np.zeros((3, 3))
    b = np.zeros(3)
    for cam in rig.cameras:
        d = cam.optical_axis
        m = np.eye(3) - np.outer(d, d)
        a += m
        b += m @ cam.center_mm
    return np.asarray(np.linalg.lstsq(a, b, rcond=None)[0], dtype=np.float64)


def shared_view(rig: Rig, n_samples: int = 2000, seed: int = 0) -> FloatArray:
    """Share (C, C) of sample points around the volume centre that both cameras of a pair see."""
    centre = _volume_centre(rig)
    spread = 0.25 * float(np.median([np.linalg.norm(c.center_mm - centre) for c in rig.cameras]))
    pts = centre + np.random.default_rng(seed).normal(0.0, spread, (n_samples, 3))
    seen = np.stack([cam.in_image(cam.project(pts)) & (cam.depth_mm(pts) > 0) for cam in rig.cameras]).astype(
        np.float64
    )
    return np.asarray(seen @ seen.T / n_samples, dtype=np.float64)


def auto_pairs(
    rig: Rig, partners: int = 2, min_angle_deg: float = 10.0, max_angle_deg: float = 150.0
) -> tuple[tuple[int, int], ...]:
    """Binocular pairs when a rig names none: each camera joins its `partners` best partners.

    Score of a pair = shared view (sampled around the volume centre) × sin(angle between the cameras' lines of
    sight to the centre), pairs outside [min_angle, max_angle] excluded. The union of every camera's best pair is
    kept, so each camera is in at least `partners` subsystems.
    """
    n = len(rig.cameras)
    if n < 2:
        raise ConfigError(f"rig {rig.name}: needs at least two cameras for a binocular subsystem")
    overlap = shared_view(rig)
    centre = _volume_centre(rig)
    dirs = np.stack([centre - c.center_mm for c in rig.cameras])
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    angle = np.degrees(np.arccos(np.clip(dirs @ dirs.T, -1.0, 1.0)))
    score = overlap * np.sin(np.radians(angle))
    score[(angle < min_angle_deg) | (angle > max_angle_deg)] = -1.0
    np.fill_diagonal(score, -np.inf)
    pairs: set[tuple[int, int]] = set()
    for i in range(n):
        for j in np.argsort(-score[i])[:partners]:
            if score[i, j] > 0:
                pairs.add((min(i, int(j)), max(i, int(j))))
    return tuple(sorted(pairs))


class Tracker:
    """Subsystems on `rig.pairs` + fusion mode `mode` for the markers `labels` (n known in advance).

    `config` keys: the `SubsystemConfig` fields (e.g. `gate_px`, `epipolar_px`) and the mode's options
    (e.g. `eps1_mm`, `alpha` for `paper`).

    A mode with `uses_local_tracks = False` (`nview`) runs without subsystems: `subsystems` and
    `last_local_tracks` stay empty (the `SubsystemConfig` keys are accepted and unused), and `step` undistorts
    every camera's blobs for the mode (all cameras in one `mvcap.geometry.Undistorter` pass).
    """

    def __init__(
        self,
        rig: Rig,
        labels: Sequence[str],
        mode: str = "paper",
        rate_hz: float = 240.0,
        config: dict[str, Any] | None = None,
        marker_diameter_mm: float = 25.0,
    ) -> None:
        cfg = dict(config or {})
        sub_cfg = SubsystemConfig(**{k: cfg.pop(k) for k in list(cfg) if k in _SUBSYSTEM_KEYS})
        self.rig = rig
        self.labels = tuple(labels)
        self.rate_hz = rate_hz
        self.mode: FusionMode = get_mode(
            mode, rig=rig, labels=self.labels, rate_hz=rate_hz, marker_diameter_mm=marker_diameter_mm, **cfg
        )
        self._uses_blobs = bool(getattr(self.mode, "uses_blobs", False))  # nview: every camera's blobs
        self._uses_local = bool(getattr(self.mode, "uses_local_tracks", True))
        pairs = rig.pairs if self._uses_local else ()
        self._pairs = pairs
        self.subsystems = [Subsystem(i, rig, pair, sub_cfg) for i, pair in enumerate(pairs)]
        self._index_of_id = {cam.id: i for i, cam in enumerate(rig.cameras)}
        # Cameras whose blobs are undistorted: those of some subsystem, or all of them for a blob mode.
        every = list(range(len(rig.cameras)))
        self._used = every if self._uses_blobs else sorted({c for pair in pairs for c in pair})
        self._undistorter = Undistorter([rig.cameras[i] for i in self._used]) if self._used else None
        self.last_local_tracks: list[LocalTracks] = []
        self.last_step_ns: dict[str, int] = {}

    def reset(self) -> None:
        for s in self.subsystems:
            s.reset()
        self.mode.reset()
        self.last_local_tracks = []

    def _by_camera(self, blobs: Sequence[Blobs2D], frame_index: int, t_ns: int) -> list[Blobs2D]:
        """One `Blobs2D` per rig camera (empty where none came), keyed by `camera_id` = `Camera.id`."""
        out: list[Blobs2D | None] = [None] * len(self.rig.cameras)
        for b in blobs:
            i = self._index_of_id.get(b.camera_id)
            if i is None:
                raise ConfigError(
                    f"blobs of camera id {b.camera_id}: no such camera in rig {self.rig.name} "
                    f"(ids {sorted(self._index_of_id)})"
                )
            out[i] = b
        return [
            b if b is not None else Blobs2D(cam.id, frame_index, t_ns, np.zeros((0, 2)))
            for b, cam in zip(out, self.rig.cameras, strict=True)
        ]

    def step(self, blobs: Sequence[Blobs2D], frame_index: int, t_ns: int) -> FusedFrame:
        """Run one frame set through every subsystem (if the mode uses them), the fusion centre and the feedback."""
        t0 = time.monotonic_ns()
        per_cam = self._by_camera(blobs, frame_index, t_ns)
        cams = self.rig.cameras
        norm: dict[int, FloatArray] = {}
        if self._undistorter is not None:  # every used camera's blobs in one batched pass
            px = [per_cam[i].xy_px.reshape(-1, 2) for i in self._used]
            norm = dict(zip(self._used, self._undistorter.normalized(px), strict=True))
        local = [
            s.step(per_cam[a], per_cam[b], frame_index, t_ns, (norm[a], norm[b]))
            for s, (a, b) in zip(self.subsystems, self._pairs, strict=True)
        ]
        t1 = time.monotonic_ns()
        if self._uses_blobs:
            blob_mode = cast(BlobFusionMode, self.mode)
            norm_all = [norm[i] for i in range(len(cams))]
            fused, feedback = blob_mode.fuse(local, frame_index, t_ns, blobs=per_cam, norm=norm_all)
        else:
            fused, feedback = self.mode.fuse(local, frame_index, t_ns)
        for s, fb in zip(self.subsystems, feedback, strict=True):
            s.apply_feedback(fb)
        t2 = time.monotonic_ns()
        self.last_local_tracks = local
        self.last_step_ns = {"subsystems_ns": t1 - t0, "fusion_ns": t2 - t1}
        return fused
