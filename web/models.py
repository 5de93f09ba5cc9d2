"""Pydantic I/O models of the REST API (`/api/v1`): what goes in and out, each field described for OpenAPI.

Owns the HTTP shapes only. The values come from `appliance.services.Services`, which returns plain dicts; the
models validate them on the way out. NOT here: any logic.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field


class _Out(BaseModel):
    model_config = ConfigDict(extra="ignore")


class _In(BaseModel):
    model_config = ConfigDict(extra="forbid")


class ErrorOut(_Out):
    """An error: what is wrong and what to do."""

    detail: str = Field(description="Human-readable message naming the thing and the problem.")


class HealthOut(_Out):
    """Liveness of the appliance."""

    ok: bool = Field(description="True when the pipeline thread is alive and making progress.")
    pipeline_alive: bool = Field(description="The fusion thread is running.")
    pipeline_stalled: bool = Field(description="The fusion thread has not looped for over 5 s.")
    capture_running: bool = Field(description="Capture threads are running.")


class Percentiles(_Out):
    """Latency percentiles over the last few thousand frames, ms."""

    n: int = Field(description="Number of frames the figures cover (0 = none yet).")
    p50_ms: float | None = Field(None, description="Median latency, ms.")
    p90_ms: float | None = Field(None, description="90th percentile, ms.")
    p99_ms: float | None = Field(None, description="99th percentile, ms.")
    max_ms: float | None = Field(None, description="Largest latency in the window, ms.")


class LatencyOut(_Out):
    """Pipeline latencies measured from each frame's monotonic timestamps."""

    exposure_to_fused: Percentiles = Field(description="From exposure to the fused markers.")
    exposure_to_sent: Percentiles = Field(description="From exposure to the first WebSocket serialisation.")


class CaptureOut(_Out):
    """Frame-set assembly figures."""

    running: bool = Field(description="Capture threads are running.")
    target_fps_hz: float = Field(description="Configured camera frame rate, Hz.")
    sets: int = Field(description="Frame sets assembled since capture started.")
    complete_sets: int = Field(description="Sets with a frame from every connected camera.")
    incomplete_sets: int = Field(description="Sets emitted at their deadline with frames missing.")
    dropped_sets: int = Field(description="Sets dropped because fusion fell behind (oldest first).")
    late_frames: int = Field(description="Frames that arrived after their set was emitted (dropped).")
    last_spread_ms: float = Field(description="Exposure-time spread of the last set, ms.")
    workers: str = Field(description="'process' (capture-node child process) or 'threads' (in this process).")
    detect_dropped_frames: int = Field(
        description="Frames the capture node dropped because detection fell behind (oldest first)."
    )
    node_restarts: int = Field(description="Times the capture-node process died and was restarted.")


class PipelineOut(_Out):
    """The fusion thread."""

    fused: int = Field(description="Frame sets fused.")
    errors: int = Field(description="Frame sets that failed in fusion.")
    last_error: str | None = Field(None, description="The last fusion error, if any.")
    last_frame: int = Field(description="Index of the last fused frame (-1 = none).")
    alive: bool = Field(description="The fusion thread is running.")


class TriggerOut(_Out):
    """Trigger state. `synchronised` is False in free-run and with mock cameras."""

    model_config = ConfigDict(extra="allow")
    kind: str = Field(description="'serial' for a trigger box, 'free-run' without one.")
    synchronised: bool = Field(description="Frames are hardware-synchronised by a trigger box.")
    reason: str | None = Field(None, description="Why not synchronised (e.g. 'not hardware-synchronised').")
    rate_hz: float | None = Field(None, description="Trigger or frame rate, Hz.")


class CameraOut(_Out):
    """One camera and its health."""

    id: int = Field(description="Camera index (rig order).")
    name: str = Field(description="Camera name in the rig.")
    url: str = Field(description="Device URL.")
    connected: bool = Field(description="The camera is open and delivering frames.")
    fps_hz: float = Field(description="Measured frame rate, Hz.")
    frames: int = Field(description="Frames received.")
    drops: int = Field(description="Frames lost (sequence gaps, time going backwards).")
    reconnects: int = Field(description="Times the supervisor reopened the camera.")
    failures: int = Field(description="Failed opens and grabs.")
    last_error: str | None = Field(None, description="The last failure, cleared on success.")
    model: str | None = Field(None, description="Camera model once open.")
    image_size: list[int] = Field(description="[width, height] px.")
    settings: dict[str, Any] = Field(description="Settings applied to the camera.")


class CameraSettingsIn(_In):
    """Settings to change; unset fields are left as they are."""

    exposure_us: float | None = Field(None, ge=1.0, le=1e6, description="Exposure time, µs.")
    gain_db: float | None = Field(None, ge=0.0, le=48.0, description="Analogue gain, dB.")


class TakeOut(_Out):
    """One take (recording) and its metadata."""

    id: str = Field(description="Take id (file stem in the recordings folder).")
    name: str = Field(description="Take name given when it started.")
    started_at: str = Field(description="Start time, ISO 8601 UTC (wall clock, metadata only).")
    rig: str = Field(description="Rig name.")
    state: str = Field(description="recording, finished, stopped: disk full, failed or interrupted.")
    error: str | None = Field(None, description="Why the take ended early, if it did.")
    duration_s: float = Field(description="Duration from first to last recorded exposure, s.")
    frames: int = Field(description="Frame sets recorded.")
    drops: int = Field(description="Frame sets the writer dropped because it fell behind.")
    rate_hz: float | None = Field(None, description="Frame rate of the take, Hz.")
    size_bytes: int | None = Field(None, description="MCAP file size, bytes.")


class TakeIn(_In):
    """Start a take."""

    name: str = Field(min_length=1, max_length=200, description="Take name (free text).")


class RecordingOut(_Out):
    """The recorder."""

    active: bool = Field(description="A take is recording.")
    take: TakeOut | None = Field(None, description="The take being recorded.")
    last_event: str | None = Field(
        None, description="The last take event (started, finished, disk full, ...)."
    )


class LiveOut(_Out):
    """The live WebSocket feed."""

    clients: int = Field(description="Connected WebSocket clients.")
    published: int = Field(description="Fused frames published to the live bus.")
    dropped: int = Field(description="Frames dropped for slow clients (current clients).")


class StatusOut(_Out):
    """Everything the operator watches."""

    state: str = Field(
        description="idle, capturing or recording, with '(degraded: ...)' when something is off."
    )
    version: str = Field(description="mvcap version.")
    uptime_s: float = Field(description="Seconds since the appliance started.")
    up_axis: str = Field(description="The rig's up axis (x, y or z) for displays.")
    fps_hz: float = Field(description="Fused frame sets per second.")
    latency_ms: LatencyOut = Field(description="Latency percentiles.")
    capture: CaptureOut = Field(description="Frame-set assembly.")
    pipeline: PipelineOut = Field(description="Fusion thread counters.")
    trigger: TriggerOut = Field(description="Trigger / sync state.")
    cameras: list[CameraOut] = Field(description="Per-camera health.")
    recording: RecordingOut = Field(description="The take being recorded, if any.")
    live: LiveOut = Field(description="The live feed.")


class MarkerOut(_Out):
    """One fused marker."""

    id: int = Field(description="Global marker id.")
    label: str = Field(description="Marker label.")
    p: list[float] = Field(description="Position [x, y, z], mm.")
    v: list[float] = Field(description="Velocity [x, y, z], mm/s.")
    class_: int = Field(alias="class", description="Marker class (paper §III.B.2), 1–5.")


class MarkersOut(_Out):
    """The latest fused frame."""

    frame: int = Field(description="Frame index.")
    markers: list[MarkerOut] = Field(description="Acquired markers.")
    timestamps_ns: dict[str, int] = Field(
        description="Monotonic stamps: exposure, grab, detected, fused, sent."
    )


class ExportIn(_In):
    """Export a take."""

    format: Literal["c3d", "trc", "csv"] = Field(description="Output format.")
    include_predicted: bool = Field(False, description="Also write predicted (not measured) positions.")


class ConfigOut(_Out):
    """The running configuration with the token redacted."""

    model_config = ConfigDict(extra="allow")
    schema_version: int = Field(description="Config schema version.")


class CalibrationStatusOut(_Out):
    """State of the wand calibration: idle → capturing → captured → solving → solved | failed."""

    state: Literal["idle", "capturing", "captured", "solving", "solved", "failed"] = Field(
        description="Where the calibration is in its workflow."
    )
    fraction: float = Field(description="Progress of the current step, 0–1.")
    message: str = Field(description="What is happening, or what to do next.")
    framesets: int = Field(description="Frame sets seen during the wand capture.")
    wand_frames: int = Field(description="Frame sets in which at least two cameras found the wand.")
    per_camera_wand_frames: dict[str, int] = Field(
        description="Per camera name: frames in which that camera found the wand (wave more where this is low)."
    )
    error: str | None = Field(None, description="Why the last solve failed, with what to do.")


class CalibrationSolveIn(_In):
    """How to solve the captured wand wave."""

    use_initial_poses: bool = Field(
        True, description="Start from the current rig's poses (else from pairwise essential matrices)."
    )
    refine_intrinsics: bool = Field(
        False, description="Also refine each camera's focal length and distortion."
    )


class CalibrationReportOut(_Out):
    """The quality report of the last solve (per camera, per pair, wand length, coverage, verdict)."""

    report: dict[str, Any] | None = Field(description="The report JSON, or null before a solve.")


class CalibrationAppliedOut(_Out):
    """The rig now in use, as summarised by its calibration report."""

    applied: bool = Field(description="The solved rig is now the live rig.")
    summary: dict[str, Any] = Field(description="The calibration figures stored in the rig file's meta.")
