"""What the operator watches: the appliance's status and health as frozen snapshots.

Owns `StatusService` (reads the capture, pipeline, trigger, recorder and bus counters into one `Status`; says
whether the appliance is idle, capturing or recording, and why it is degraded; names the stage that is the
bottleneck, `find_bottleneck`, from each stage's busy time and drops over the last window; the appliance's CPU
use, this process and its capture-node children, from /proc; liveness as `Health`) and the snapshot types it
returns. Reading only: it starts and stops nothing. NOT here: the counters themselves (each
part keeps its own), HTTP (`web`).
"""

from __future__ import annotations

import contextlib
import os
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from appliance.bus import Bus
from appliance.capture_service import CameraStatus, CaptureService, CaptureStatus
from appliance.cluster.centre import ClusterStatus
from appliance.pipeline import STAGES, THREAD_STAGES, LiveFrame, Pipeline
from appliance.take_service import RecordingStatus, TakeService
from appliance.tracking_setup import ActiveSetup
from appliance.trigger_monitor import TriggerMonitor, TriggerStatus
from fusion import assignment
from mvcap import __version__, kernels

STALLED_AFTER_NS = 5_000_000_000
"""The fusion thread counts as stalled when it has not looped for this long."""
WINDOW_NS = 1_000_000_000
"""Busy shares, drops and CPU use are figured over windows of at least this long (between status reads)."""
_CLK_TCK = os.sysconf("SC_CLK_TCK")


def _proc_ticks(pid: int | str) -> tuple[int, int]:
    """(utime + stime in clock ticks, parent pid) of a process, from /proc/PID/stat."""
    text = Path(f"/proc/{pid}/stat").read_text()
    fields = text[text.rindex(")") + 2 :].split()
    return int(fields[11]) + int(fields[12]), int(fields[1])


def _children_ticks(pid: int) -> dict[int, int]:
    """CPU ticks of every live descendant of `pid` (the capture nodes, children of their fork server: see
    `appliance.node_server`), from /proc; {} where /proc is missing."""
    procs: dict[int, tuple[int, int]] = {}
    for entry in Path("/proc").glob("[0-9]*"):
        with contextlib.suppress(OSError, ValueError, IndexError):  # ended meanwhile, or not a process
            procs[int(entry.name)] = _proc_ticks(entry.name)
    out: dict[int, int] = {}
    parents = {pid}
    while parents:
        found = {p: ticks for p, (ticks, parent) in procs.items() if parent in parents and p not in out}
        out.update(found)
        parents = set(found)
    return out


@dataclass(frozen=True)
class CpuStatus:
    """CPU use of the appliance over the last window, from /proc (1 core fully used = 100 %)."""

    process_percent: float
    nodes_percent: float
    total_percent: float
    cores: int
    machine_percent: float


@dataclass(frozen=True)
class StageStatus:
    """One stage of the pipeline over the last window."""

    name: str
    busy_percent: float | None
    dropped: int


@dataclass(frozen=True)
class BottleneckStatus:
    """The stage that limits the pipeline, and why it is named."""

    stage: str | None
    saturated: bool
    reason: str
    window_s: float
    stages: tuple[StageStatus, ...]


def find_bottleneck(
    busy: Mapping[str, float | None],
    dropped: Mapping[str, int],
    queue_dropped: int,
    fusion_thread: Sequence[str] = THREAD_STAGES,
) -> tuple[str | None, bool, str]:
    """(stage, saturated, reason) from one window's busy shares (0–1, None = not measured here) and drops.

    Sets dropped from the fusion queue (full, or too old when their turn came) mean the fusion thread falls behind: its busiest stage (of `fusion_thread`:
    detection when it runs there, fusion, publish) is named. Else frames dropped before detection (the capture nodes) name
    detection, and frames the cameras lost (a grab fell behind) name capture. When nothing drops, the busiest
    measured stage is named, not saturated: the one that saturates first as the load grows.
    """
    measured = {k: v for k, v in busy.items() if v is not None}
    if queue_dropped > 0:
        thread = {k: measured.get(k, 0.0) for k in fusion_thread}
        stage = max(thread, key=lambda k: thread[k])
        return stage, True, (
            f"{queue_dropped} frame sets dropped by the fusion thread (queue full, or too old); {stage} keeps it "
            f"{thread[stage]:.0%} busy"
        )  # fmt: skip
    if dropped.get("detection", 0) > 0:
        return "detection", True, f"{dropped['detection']} frames dropped waiting for detection"
    if dropped.get("capture", 0) > 0:
        return "capture", True, f"{dropped['capture']} frames lost by the cameras (grabs fell behind)"
    if not measured or max(measured.values()) <= 0:
        return None, False, "nothing measured yet"
    stage = max(measured, key=lambda k: measured[k])
    return stage, False, f"nothing dropped; {stage} is the busiest stage ({measured[stage]:.0%})"


@dataclass
class _Sample:
    t_ns: int
    process_ticks: int
    children_ticks: dict[int, int]
    busy_ns: dict[str, int]
    node_detect_busy_ns: tuple[int, ...]
    queue_dropped: int
    stale: int
    detect_dropped: int
    camera_drops: int


class _Windows:
    """Deltas of the pipeline's busy time, the drop counters and /proc CPU ticks over windows of `WINDOW_NS`;
    a read within a window returns the last window's figures."""

    def __init__(self) -> None:
        self._pid = os.getpid()
        self._cores = os.cpu_count() or 1
        self._last: _Sample | None = None
        self.cpu = CpuStatus(0.0, 0.0, 0.0, self._cores, 0.0)
        self.bottleneck = BottleneckStatus(None, False, "nothing measured yet", 0.0, ())

    def _sample(
        self,
        pipeline: Pipeline,
        capture: CaptureStatus,
        cameras: tuple[CameraStatus, ...],
        node_detect_busy_ns: tuple[int, ...],
    ) -> _Sample:
        try:
            ticks = _proc_ticks(self._pid)[0]
        except OSError:  # no /proc (not Linux): CPU use shows 0
            ticks = 0
        return _Sample(
            time.monotonic_ns(),
            ticks,
            _children_ticks(self._pid) if ticks else {},
            dict(pipeline.metrics.busy_ns),
            node_detect_busy_ns,
            capture.dropped_sets,
            pipeline.metrics.stale,
            capture.detect_dropped_frames,
            sum(c.drops for c in cameras),
        )

    def update(
        self,
        pipeline: Pipeline,
        capture: CaptureStatus,
        cameras: tuple[CameraStatus, ...],
        node_detect_busy_ns: tuple[int, ...],
        in_thread: bool,
    ) -> None:
        """`node_detect_busy_ns`: per capture node, its detection's busy time so far (() without nodes);
        `in_thread`: detection runs in the fusion thread, which times it."""
        last = self._last
        if last is not None and time.monotonic_ns() - last.t_ns < WINDOW_NS:
            return
        now = self._sample(pipeline, capture, cameras, node_detect_busy_ns)
        self._last = now
        if last is None:
            return
        wall_ns = now.t_ns - last.t_ns
        tick_ns = 1e9 / _CLK_TCK
        proc = 100.0 * (now.process_ticks - last.process_ticks) * tick_ns / wall_ns
        nodes = (
            100.0 * sum(t - last.children_ticks.get(p, 0) for p, t in now.children_ticks.items()) * tick_ns
        )
        nodes /= wall_ns
        total = proc + nodes
        self.cpu = CpuStatus(round(proc, 1), round(nodes, 1), round(total, 1), self._cores,
                             round(total / self._cores, 1))  # fmt: skip
        busy: dict[str, float | None] = dict.fromkeys(STAGES)
        for k in THREAD_STAGES:
            if k != "detection" or in_thread:
                busy[k] = (now.busy_ns.get(k, 0) - last.busy_ns.get(k, 0)) / wall_ns
        nodes_now, nodes_last = now.node_detect_busy_ns, last.node_detect_busy_ns
        if not in_thread and nodes_now and len(nodes_now) == len(nodes_last):
            # the busiest node's detection (a restarted node counts from 0 again: clamped)
            deltas = [max(0, a - b) for a, b in zip(nodes_now, nodes_last, strict=True)]
            busy["detection"] = max(deltas) / wall_ns
        dropped = {  # a restarted node's counters start again from 0: never a negative count
            "capture": max(0, now.camera_drops - last.camera_drops),
            "detection": max(0, now.detect_dropped - last.detect_dropped),
            "fusion": max(0, now.queue_dropped - last.queue_dropped) + max(0, now.stale - last.stale),
            "publish": 0,
        }
        here = THREAD_STAGES if in_thread else tuple(k for k in THREAD_STAGES if k != "detection")
        stage, saturated, reason = find_bottleneck(busy, dropped, dropped["fusion"], here)
        stages = tuple(
            StageStatus(k, None if busy[k] is None else round(100.0 * float(busy[k] or 0.0), 1), dropped[k])
            for k in STAGES
        )
        self.bottleneck = BottleneckStatus(stage, saturated, reason, round(wall_ns / 1e9, 2), stages)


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
    max_sets_behind: int
    stale_sets: int
    warm: (
        bool  # what start-up leaves to the background is loaded: the compiled kernels, the assignment solver
    )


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
    bottleneck: BottleneckStatus
    cpu: CpuStatus
    cluster: ClusterStatus | None = None
    """The capture nodes on other hosts (`[cluster]`); None on one host."""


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
        detects_in_fusion_thread: bool = False,
        cluster: Callable[[], ClusterStatus] | None = None,
    ) -> None:
        """`unsynchronised_reason`: why the cameras are not hardware-synchronised when no trigger box runs;
        `detects_in_fusion_thread`: detection runs in the fusion thread (its busy time is measured there)."""
        self._capture = capture
        self._takes = takes
        self._pipeline = pipeline
        self._trigger = trigger
        self._bus = bus
        self._setup = setup
        self._unsynchronised_reason = unsynchronised_reason
        self._started_ns = time.monotonic_ns()
        self._detects_here = detects_in_fusion_thread
        self._cluster = cluster
        self._windows = _Windows()
        self._windows_lock = threading.Lock()

    def _state(self, cameras: tuple[CameraStatus, ...], cluster: ClusterStatus | None = None) -> str:
        if not self._capture.running:
            return "idle"
        state = "recording" if self._takes.recording else "capturing"
        problems = []
        if cluster is not None and cluster.degraded:
            problems.append(cluster.message)
        lost = [c.name for c in cameras if not c.connected]
        if lost:
            problems.append(f"camera {', '.join(lost)} disconnected")
        fps, target = self._pipeline.metrics.fps_hz, self._capture.fps_hz
        if 0 < fps < 0.9 * target:
            problems.append(f"fusing {fps:.0f} of {target:.0f} frame sets/s, the rest dropped")
        b = self._windows.bottleneck
        if b.saturated and b.stage is not None:
            problems.append(f"bottleneck: {b.stage}")
        return state + (f" (degraded: {'; '.join(problems)})" if problems else "")

    def status(self) -> Status:
        cameras = self._capture.cameras()
        p = self._pipeline.metrics
        running = self._capture.running
        capture = self._capture.status()
        cluster = self._cluster() if self._cluster is not None else None
        with self._windows_lock:
            self._windows.update(
                self._pipeline, capture, cameras, self._capture.detect_busy_ns(), self._detects_here
            )
        return Status(
            state=self._state(cameras, cluster),
            version=__version__,
            uptime_s=round((time.monotonic_ns() - self._started_ns) / 1e9, 1),
            up_axis=self._setup.current.rig.up_axis,
            fps_hz=round(p.fps_hz, 2) if running else 0.0,
            latency_ms=LatencyStatus(
                Percentiles.from_summary(self._pipeline.latency_fused.summary_ms()),
                Percentiles.from_summary(self._pipeline.latency_sent.summary_ms()),
            ),
            capture=capture,
            pipeline=PipelineStatus(
                p.fused,
                p.errors,
                p.last_error,
                p.last_frame,
                self._pipeline.is_alive(),
                p.max_sets_behind,
                p.stale,
                (kernels.active() or kernels.backend() != "numba") and assignment.loaded(),
            ),
            trigger=self._trigger.status(self._unsynchronised_reason),
            cameras=cameras,
            recording=self._takes.status(),
            live=LiveStatus(
                self._bus.subscriber_count,
                self._bus.published,
                self._bus.dropped,
                self._bus.stalled_disconnects,
            ),
            bottleneck=self._windows.bottleneck,
            cpu=self._windows.cpu,
            cluster=cluster,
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
