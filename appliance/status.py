"""What the operator watches: the appliance's status and health as frozen snapshots.

Owns `StatusService` (reads the capture, pipeline, trigger, recorder and bus counters into one `Status`; says
whether the appliance is idle, capturing or recording, and why it is degraded; liveness as `Health`) and the
snapshot types it returns. Reading only: it starts and stops nothing. NOT here: the counters themselves (each
part keeps its own), HTTP (`web`).
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass

from appliance.bus import Bus
from appliance.capture_service import CameraStatus, CaptureService, CaptureStatus
from appliance.pipeline import LiveFrame, Pipeline
from appliance.take_service import RecordingStatus, TakeService
from appliance.tracking_setup import ActiveSetup
from appliance.trigger_monitor import TriggerMonitor, TriggerStatus
from mvcap import __version__

STALLED_AFTER_NS = 5_000_000_000
"""The fusion thread counts as stalled when it has not looped for this long."""


@dataclass(frozen=True)
class Percentiles:
    """Latency percentiles over the last few thousand frames, ms (None until a frame was measured)."""

    n: int
    p50_ms: float | None = None
    p90_ms: float | None = None
    p99_ms: float | None = None
    max_ms: float | None = None

    @classmethod
    def from_summary(cls, summary: Mapping[str, float | int]) -> Percentiles:
        """From `LatencyWindow.summary_ms()`."""

        def get(key: str) -> float | None:
            value = summary.get(key)
            return None if value is None else float(value)

        return cls(int(summary.get("n", 0)), get("p50_ms"), get("p90_ms"), get("p99_ms"), get("max_ms"))


@dataclass(frozen=True)
class LatencyStatus:
    """Pipeline latencies measured from each frame's monotonic timestamps."""

    exposure_to_fused: Percentiles
    exposure_to_sent: Percentiles


@dataclass(frozen=True)
class PipelineStatus:
    """The fusion thread's counters."""

    fused: int
    errors: int
    last_error: str | None
    last_frame: int
    alive: bool


@dataclass(frozen=True)
class LiveStatus:
    """The live feed's bus."""

    clients: int
    published: int
    dropped: int
    stalled_disconnects: int


@dataclass(frozen=True)
class Status:
    """Everything the operator watches."""

    state: str
    version: str
    uptime_s: float
    up_axis: str
    fps_hz: float
    latency_ms: LatencyStatus
    capture: CaptureStatus
    pipeline: PipelineStatus
    trigger: TriggerStatus
    cameras: tuple[CameraStatus, ...]
    recording: RecordingStatus
    live: LiveStatus


@dataclass(frozen=True)
class Health:
    """Liveness: the fusion thread runs and makes progress."""

    ok: bool
    pipeline_alive: bool
    pipeline_stalled: bool
    capture_running: bool


class StatusService:
    """Status and health snapshots of one running appliance."""

    def __init__(
        self,
        capture: CaptureService,
        takes: TakeService,
        pipeline: Pipeline,
        trigger: TriggerMonitor,
        bus: Bus[LiveFrame],
        setup: ActiveSetup,
        unsynchronised_reason: str,
    ) -> None:
        """`unsynchronised_reason`: why the cameras are not hardware-synchronised when no trigger box runs."""
        self._capture = capture
        self._takes = takes
        self._pipeline = pipeline
        self._trigger = trigger
        self._bus = bus
        self._setup = setup
        self._unsynchronised_reason = unsynchronised_reason
        self._started_ns = time.monotonic_ns()

    def _state(self, cameras: tuple[CameraStatus, ...]) -> str:
        if not self._capture.running:
            return "idle"
        state = "recording" if self._takes.recording else "capturing"
        problems = []
        lost = [c.name for c in cameras if not c.connected]
        if lost:
            problems.append(f"camera {', '.join(lost)} disconnected")
        fps, target = self._pipeline.metrics.fps_hz, self._capture.fps_hz
        if 0 < fps < 0.9 * target:
            problems.append(f"fusing {fps:.0f} of {target:.0f} frame sets/s, the rest dropped")
        return state + (f" (degraded: {'; '.join(problems)})" if problems else "")

    def status(self) -> Status:
        cameras = self._capture.cameras()
        p = self._pipeline.metrics
        running = self._capture.running
        return Status(
            state=self._state(cameras),
            version=__version__,
            uptime_s=round((time.monotonic_ns() - self._started_ns) / 1e9, 1),
            up_axis=self._setup.current.rig.up_axis,
            fps_hz=round(p.fps_hz, 2) if running else 0.0,
            latency_ms=LatencyStatus(
                Percentiles.from_summary(self._pipeline.latency_fused.summary_ms()),
                Percentiles.from_summary(self._pipeline.latency_sent.summary_ms()),
            ),
            capture=self._capture.status(),
            pipeline=PipelineStatus(p.fused, p.errors, p.last_error, p.last_frame, self._pipeline.is_alive()),
            trigger=self._trigger.status(self._unsynchronised_reason),
            cameras=cameras,
            recording=self._takes.status(),
            live=LiveStatus(
                self._bus.subscriber_count,
                self._bus.published,
                self._bus.dropped,
                self._bus.stalled_disconnects,
            ),
        )

    def health(self) -> Health:
        alive = self._pipeline.is_alive()
        stalled = alive and time.monotonic_ns() - self._pipeline.metrics.heartbeat_ns > STALLED_AFTER_NS
        return Health(
            ok=alive and not stalled,
            pipeline_alive=alive,
            pipeline_stalled=stalled,
            capture_running=self._capture.running,
        )
