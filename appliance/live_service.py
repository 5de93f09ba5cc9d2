"""The live feed for the API: a subscription to the bus of fused frames, and the latest fused markers.

Owns `LiveService` and the frozen snapshots `Marker` and `LatestMarkers`. NOT here: the bus and its
drop-oldest queues (`appliance.bus`), building a frame's JSON (`appliance.pipeline.LiveFrame`), the WebSocket
(`web.routers.live`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from appliance.bus import Bus, Subscription
from appliance.pipeline import LiveFrame, Pipeline
from mvcap.errors import NotFoundError


@dataclass(frozen=True)
class Marker:
    """One fused marker."""

    id: int
    label: str
    p_mm: tuple[float, float, float]
    v_mm_s: tuple[float, float, float]
    marker_class: int

    @classmethod
    def from_live(cls, m: Mapping[str, Any]) -> Marker:
        """From one of `LiveFrame.markers()` (id, label, p, v, class)."""
        px, py, pz = (float(x) for x in m["p"])
        vx, vy, vz = (float(x) for x in m["v"])
        return cls(int(m["id"]), str(m["label"]), (px, py, pz), (vx, vy, vz), int(m["class"]))


@dataclass(frozen=True)
class LatestMarkers:
    """The latest fused frame: its index, its markers and its monotonic stamps (exposure ... sent)."""

    frame: int
    markers: tuple[Marker, ...]
    timestamps_ns: Mapping[str, int]


class LiveService:
    """Subscriptions to the fused frames and the latest one."""

    def __init__(self, bus: Bus[LiveFrame], pipeline: Pipeline) -> None:
        self._bus = bus
        self._pipeline = pipeline

    def subscribe(self, maxsize: int | None = None) -> Subscription[LiveFrame]:
        """A bounded drop-oldest queue of every fused frame from now on; close it when done."""
        return self._bus.subscribe(maxsize)

    def listen(self, fn: Callable[[LiveFrame], None]) -> Callable[[], None]:
        """Call `fn` with every fused frame on the pipeline thread as it is published (`Bus.listen`; it must
        not block); call the returned function to stop."""
        return self._bus.listen(fn)

    def latest_markers(self) -> LatestMarkers:
        live = self._pipeline.latest
        if live is None:
            raise NotFoundError("no fused frame yet; start capture first (POST /api/v1/capture/start)")
        return LatestMarkers(
            live.frame_index,
            tuple(Marker.from_live(m) for m in live.markers()),
            dict(live.timestamps_ns),
        )
