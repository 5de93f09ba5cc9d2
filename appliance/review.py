"""What the operator page's views read besides the live stream: the rig in use (camera frusta, reprojecting
fused markers into each camera's view) and a take's fused markers and rigid bodies for replay.

Owns `ReviewService` and its frozen snapshots `RigDocument` and `TakeReplay`. NOT here: reading MCAP
(`appliance.recording.RecordingReader`), finding a take's file (`appliance.take_service`), HTTP (`web`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from appliance.recording import RecordingReader
from appliance.take_service import TakeService
from appliance.tracking_setup import ActiveSetup
from mvcap.rigfile import rig_to_dict

MAX_REPLAY_FRAMES = 20_000
"""Most frames one replay request returns (longer takes are decimated evenly)."""


@dataclass(frozen=True)
class RigDocument:
    """The rig in use as its JSON file holds it (`mvcap.rigfile`: cameras with K, dist, R, t_mm, image size)."""

    name: str
    up_axis: str
    rig: Mapping[str, Any]


@dataclass(frozen=True)
class TakeReplay:
    """A take's fused markers and rigid bodies, frame by frame (every `step`-th frame of the take).

    `frames`: per frame {"frame", "t_s", "markers": [{"id", "label", "p"}], "bodies": [{"name", "p", "q"}]}.
    """

    take_id: str
    rate_hz: float
    step: int
    labels: tuple[str, ...]
    frames: tuple[Mapping[str, Any], ...]


def _markers(fused: Any) -> list[dict[str, Any]]:
    ok = np.flatnonzero(np.all(np.isfinite(fused.p_mm), axis=1))
    labels = fused.labels
    ids = fused.ids.tolist()
    return [
        {
            "id": int(ids[i]),
            "label": labels[i] if i < len(labels) and labels[i] else str(ids[i]),
            "p": [round(float(v), 2) for v in fused.p_mm[i]],
        }
        for i in ok.tolist()
    ]


class ReviewService:
    """The rig for the page's views, and takes for replay."""

    def __init__(self, setup: ActiveSetup, takes: TakeService) -> None:
        self._setup = setup
        self._takes = takes

    def rig(self) -> RigDocument:
        rig = self._setup.current.rig
        return RigDocument(rig.name, str(rig.up_axis), rig_to_dict(rig))

    def replay(self, take_id: str, max_frames: int = 5000) -> TakeReplay:
        """The take's fused frames (at most `max_frames`, evenly decimated) with their rigid-body poses."""
        rec = RecordingReader(self._takes.file(take_id))
        rate = float(rec.meta.get("rate_hz", 0.0)) or 0.0
        fused = list(rec.fused())
        step = max(1, math.ceil(len(fused) / max(1, min(max_frames, MAX_REPLAY_FRAMES))))
        shown = fused[::step]
        wanted = {f.frame_index for f in shown}
        bodies: dict[int, list[dict[str, Any]]] = {}
        for pose in rec.bodies():
            if pose.frame_index in wanted and np.all(np.isfinite(pose.p_mm)):
                bodies.setdefault(pose.frame_index, []).append(
                    {
                        "name": pose.name,
                        "p": [round(float(v), 2) for v in pose.p_mm],
                        "q": [round(float(v), 6) for v in pose.q_xyzw],
                    }
                )
        first = fused[0].frame_index if fused else 0
        frames = tuple(
            {
                "frame": f.frame_index,
                "t_s": round((f.frame_index - first) / rate, 6) if rate > 0 else 0.0,
                "markers": _markers(f),
                "bodies": bodies.get(f.frame_index, []),
            }
            for f in shown
        )
        return TakeReplay(take_id, rate, step, rec.labels, frames)
