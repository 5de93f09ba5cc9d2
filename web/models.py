"""Pydantic I/O models of the REST API (`/api/v1`): what goes in and out, each field described for OpenAPI.

Owns the HTTP shapes only. A response model reads the frozen snapshot an appliance service returns
(`Model.model_validate(snapshot)`, `from_attributes`), so a field the snapshot lacks fails loudly instead of
drifting. `ConfigOut` is the config's own model (`appliance.config.AppConfig`) with the token redacted.
NOT here: any logic.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Annotated, Any, Literal

from pydantic import (
    AliasChoices,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    SecretStr,
    WithJsonSchema,
    field_serializer,
    model_validator,
)

from appliance.config import AppConfig, ServerConfig
from drivers.config import all_camera_setting_ranges

SettingValue = float | int | str | bool | None


def _not_bool(value: object) -> object:
    if isinstance(value, bool):  # JSON true/false is not a count (pydantic's lax int would take it as 1/0)
        raise ValueError("a whole number, not true or false")
    return value


Count = Annotated[int, BeforeValidator(_not_bool)]
"""A whole number from JSON: 60 or 60.0, never true."""
JsonDocument = Annotated[
    Mapping[str, object], WithJsonSchema({"type": "object", "description": "A JSON document."})
]


class _Out(BaseModel):
    model_config = ConfigDict(from_attributes=True, extra="forbid", frozen=True)


class _In(BaseModel):
    model_config = ConfigDict(extra="forbid")

    @model_validator(mode="before")
    @classmethod
    def _valid_unicode(cls, data: object) -> object:
        # JSON may carry a lone surrogate ("\ud83d"); no file, log or reply can encode it: refuse it here (422)
        if _has_lone_surrogate(data):
            raise ValueError("text must be valid Unicode: a lone surrogate such as \\ud83d is not")
        return data


def _has_lone_surrogate(value: object) -> bool:
    # iterative: a deeply nested body (900 levels of `[`) must get a 422, not a RecursionError's 500
    stack = [value]
    while stack:
        item = stack.pop()
        if isinstance(item, str):
            try:
                item.encode("utf-8")
            except UnicodeEncodeError:
                return True
        elif isinstance(item, dict):
            stack.extend(item.keys())
            stack.extend(item.values())
        elif isinstance(item, list | tuple):
            stack.extend(item)
    return False


class FieldErrorOut(_Out):
    """One problem with one field of a request (a 422's `detail` items; pydantic's error, bounded)."""

    loc: list[str | int] = Field(
        description="Where: 'body', 'query' or 'path', then the field names / indices."
    )
    msg: str = Field(description="What is wrong with it.")
    type: str = Field(description="pydantic's error type, e.g. 'missing', 'int_parsing'.")
    input: Any = Field(None, description="The rejected value, at most 200 characters of it.")
    ctx: dict[str, Any] | None = Field(None, description="The limit that was broken, when there is one.")


class ErrorOut(_Out):
    """Every error answer (4xx, 5xx): what is wrong and what to do. `detail` is one message naming the thing
    and the problem; a 422 for a request that fails validation lists each field's problem instead."""

    detail: str | list[FieldErrorOut] = Field(
        description="Human-readable message naming the thing and the problem; for a 422 from validation, "
        "one entry per field problem (at most 20, then one saying how many more)."
    )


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
    duplicate_frames: int = Field(
        description="A camera's second frame for one trigger's set (dropped, the first kept): a driver fault."
    )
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
    max_sets_behind: int = Field(
        description="Most frame sets ever assembled after the one whose fusion was starting: the fusion queue "
        "bounds it (older sets are dropped, not queued)."
    )
    stale_sets: int = Field(
        description="Frame sets dropped unfused because they were older than capture.max_set_age_ms when fusion's "
        "turn came (the machine is overloaded)."
    )
    warm: bool = Field(
        description="What start-up leaves to the background is loaded (the compiled kernels, the assignment "
        "solver): until then fusion runs its NumPy reference, with the same results, slower."
    )


class TriggerGapOut(_Out):
    """A jump in the trigger box's pulse sequence."""

    expected: int = Field(description="Sequence number expected.")
    got: int = Field(description="Sequence number received.")


class TriggerOut(_Out):
    """Trigger state. `synchronised` is False in free-run and with mock cameras. The box's own fields and
    counters are null without a box."""

    kind: str = Field(description="'serial' for a trigger box, 'free-run' without one.")
    synchronised: bool = Field(description="Frames are hardware-synchronised by a trigger box.")
    reason: str | None = Field(None, description="Why not synchronised (e.g. 'not hardware-synchronised').")
    rate_hz: float | None = Field(None, description="Trigger or frame rate, Hz.")
    url: str | None = Field(None, description="The box's serial URL.")
    connected: bool | None = Field(None, description="The box's serial port is open.")
    running: bool | None = Field(None, description="The box is sending pulses.")
    firmware: str | None = Field(None, description="The box's firmware version.")
    pulses: int | None = Field(None, description="Pulses received.")
    last_seq: int | None = Field(None, description="Sequence number of the last pulse.")
    last_pulse_age_s: float | None = Field(None, description="Seconds since the last pulse.")
    missed_pulses: int | None = Field(None, description="Pulses missing from the sequence.")
    seq_gaps: int | None = Field(None, description="Jumps in the pulse sequence.")
    last_gap: TriggerGapOut | None = Field(None, description="The last jump in the pulse sequence.")
    seq_restarts: int | None = Field(None, description="Times the box restarted its sequence.")
    time_backwards: int | None = Field(None, description="Pulses dropped because their time went backwards.")
    dropped_pulses: int | None = Field(None, description="Pulses dropped because the reader fell behind.")
    garbage_lines: int | None = Field(None, description="Unparseable lines from the box.")
    box_errors: int | None = Field(None, description="Commands the box rejected.")
    reconnects: int | None = Field(None, description="Times the port was reopened.")
    disconnects: int | None = Field(None, description="Times the port was lost.")
    last_error: str | None = Field(None, description="The last port or box error.")


class SettingRangeOut(_Out):
    """The values one camera accepts for one setting."""

    min: float = Field(description="Lowest value (included unless min_exclusive).")
    max: float = Field(description="Highest value, included.")
    unit: str = Field(description="µs, dB, Hz, grey levels, or the driver's own units (V4L2 gain).")
    min_exclusive: bool = Field(description="The lowest value itself is not accepted.")
    read_only: str | None = Field(
        None,
        description="Why this camera takes no value for it (min = max = the value in force), e.g. the frame "
        "rate of a triggered camera: 'set by the trigger: ...'; null = adjustable.",
    )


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
    settings: dict[str, SettingValue] = Field(description="Settings applied to the camera.")
    setting_ranges: dict[str, SettingRangeOut] = Field(
        description="What PATCH accepts for this camera, per setting (exposure_us, gain_db, fps_hz, threshold), "
        "as the device reports it (before it first opens: its backend's bounds); threshold (detection's) on every "
        "camera. A setting left out, or read_only, cannot be changed."
    )


_BOUNDS = all_camera_setting_ranges()


def _settings_schema(schema: dict[str, Any]) -> None:
    """As the validator below: at least one setting, each a number (null is not sent, it is left out)."""
    schema["minProperties"] = 1
    for prop in schema.get("properties", {}).values():
        numeric = [s for s in prop.pop("anyOf", ()) if s.get("type") != "null"]
        if numeric:
            prop.update(numeric[0])
        prop.pop("default", None)


class CameraSettingsIn(_In):
    """Settings to change (at least one); those left out stay as they are."""

    model_config = ConfigDict(extra="forbid", json_schema_extra=_settings_schema)

    # The bounds of every backend together; each camera's own (GET /cameras: setting_ranges) are checked by the
    # capture service, which answers 422 naming the field and the camera's range.
    exposure_us: float | None = Field(
        None,
        gt=_BOUNDS["exposure_us"].min,
        le=_BOUNDS["exposure_us"].max,
        strict=True,
        description="Exposure time, µs (this camera's range: GET /cameras, setting_ranges).",
    )
    gain_db: float | None = Field(
        None,
        ge=_BOUNDS["gain_db"].min,
        le=_BOUNDS["gain_db"].max,
        strict=True,
        description="Analogue gain, dB (V4L2: driver units; this camera's range: GET /cameras, setting_ranges).",
    )
    fps_hz: float | None = Field(
        None,
        gt=_BOUNDS["fps_hz"].min,
        le=_BOUNDS["fps_hz"].max,
        strict=True,
        description="Frame rate, Hz, of a free-running camera (Aravis); read-only where the trigger sets it "
        "(mock, replay, triggered cameras: setting_ranges.fps_hz.read_only says why).",
    )
    threshold: int | None = Field(
        None,
        ge=1,
        le=254,
        strict=True,
        description="Detection threshold of this camera's frames, grey levels (every camera; [detection] "
        "threshold until set).",
    )

    @model_validator(mode="before")
    @classmethod
    def _some_setting(cls, data: object) -> object:
        if isinstance(data, dict) and (not data or any(v is None for v in data.values())):
            raise ValueError('give at least one setting, each a number, e.g. {"exposure_us": 500}')
        return data


class CameraEventOut(_Out):
    """A camera lost or back during a take."""

    camera: str = Field(description="Camera name in the rig.")
    url: str = Field(description="Device URL.")
    event: Literal["lost", "back"] = Field(description="lost or back.")
    t_s: float = Field(description="Seconds from the start of the take (±0.2 s).")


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
    size_bytes: int | None = Field(None, description="MCAP file size, bytes (null while recording).")
    cameras: list[str] = Field(description="URLs of the cameras recorded, rig order.")
    labels: list[str] = Field(description="Marker labels of the take.")
    mvcap_version: str | None = Field(None, description="mvcap version that recorded the take.")
    reason: str | None = Field(
        None, description="How the take ended: stopped by request, disk full, write error, shutdown, ..."
    )
    finalised: bool | None = Field(
        None,
        description="The MCAP file is complete (null while recording or still closing); false: run `mvcap recover`.",
    )
    camera_events: list[CameraEventOut] = Field(
        description="Cameras lost and back during the take, in order (the take goes on with the others)."
    )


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
    stalled_disconnects: int = Field(
        description="Clients disconnected (close code 1008) because they stopped reading ([server] live_stall_s)."
    )


class StageOut(_Out):
    """One stage of the pipeline over the last window."""

    name: str = Field(description="capture, detection, fusion or publish.")
    busy_percent: float | None = Field(
        None,
        description="Share of the window the stage kept its thread busy, % (detection in capture nodes: the "
        "busiest node's); null where it is not timed apart (capture; detection in the camera threads): their "
        "CPU is under `cpu`.",
    )
    dropped: int = Field(
        description="Drops the stage caused in the window: frames the cameras lost (capture), frames dropped "
        "before detection (detection), sets dropped from the fusion queue (fusion)."
    )


class BottleneckOut(_Out):
    """The stage that limits the pipeline."""

    stage: str | None = Field(
        None, description="capture, detection, fusion or publish; null before anything was measured."
    )
    saturated: bool = Field(
        description="True when the stage drops frames or sets now; false names the busiest stage."
    )
    reason: str = Field(description="Why this stage is named, with the figures.")
    window_s: float = Field(description="Length of the window the figures cover, s (0 = none yet).")
    stages: list[StageOut] = Field(description="Every stage's busy share and drops in the window.")


class CpuOut(_Out):
    """CPU use of the appliance over the last window (1 core fully used = 100 %)."""

    process_percent: float = Field(description="This process (fusion, web, camera threads if in-process), %.")
    nodes_percent: float = Field(description="Its capture-node child processes together, %.")
    total_percent: float = Field(description="Both, % of one core.")
    cores: int = Field(description="Cores of the machine.")
    machine_percent: float = Field(description="Both, % of all the machine's cores.")


class NodeOut(_Out):
    """One capture node of a cluster, as the fusion centre sees it."""

    name: str = Field(description="The node's name ([cluster] nodes).")
    cameras: list[int] = Field(description="Indices of the cameras it runs.")
    state: str = Field(description="connected, disconnected, refused or never seen.")
    connected: bool = Field(description="Heard from within [cluster] node_timeout_ms and not refused.")
    error: str | None = Field(description="Why the node is refused (another wire version, other cameras).")
    last_seen_s: float | None = Field(
        description="Seconds since the centre last heard from it; null = never."
    )
    lag_ms: float = Field(
        description="How far its newest frame trails the newest node's, in trigger time, ms."
    )
    transit_p99_ms: float | None = Field(
        description="p99 added latency over the last 5 s of frame messages, ms: the node's publish time to its frames "
        "sitting in their frame sets here (meaningful when node and centre share a clock: one machine, or PTP)."
    )
    wire_p99_ms: float | None = Field(
        description="The first part of transit_p99_ms, ms: the node's publish time to the centre's receiving "
        "callback (the network, Zenoh's threads and this process's GIL), before decoding and assembly."
    )
    dropped: int = Field(description="Frames lost on the way: lost messages + late frames + detection drops.")
    lost_messages: int = Field(description="Frame messages that never arrived (sequence gaps).")
    late_frames: int = Field(description="Frames that arrived after their frame set was fused (dropped).")
    detect_dropped: int = Field(description="Frames the node dropped because its detection fell behind.")
    restarts: int = Field(description="Times the node came back with a new session.")


class ClusterOut(_Out):
    """Capture nodes on other hosts ([cluster])."""

    rig: str = Field(description="The rig's name in key expressions (mvcap/<rig>/...).")
    mode: str = Field(description="Zenoh mode: peer or client (through a router).")
    endpoint: str = Field(
        description="The Zenoh endpoint the centre listens on (peer) or the router's (client)."
    )
    wire_version: int = Field(description="The cluster wire version this centre speaks.")
    degraded: bool = Field(description="Some node is not connected: fusion runs with the cameras it has.")
    message: str = Field(description="Which nodes are missing and how many cameras are fused.")
    nodes: list[NodeOut] = Field(description="Every node of [cluster] nodes.")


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
    bottleneck: BottleneckOut = Field(description="The stage that limits the pipeline, from the last window.")
    cpu: CpuOut = Field(description="CPU use of the appliance and its capture nodes, from /proc.")
    cluster: ClusterOut | None = Field(
        default=None, description="Capture nodes on other hosts ([cluster]); null when the cameras are local."
    )


class MarkerOut(_Out):
    """One fused marker."""

    id: int = Field(description="Global marker id.")
    label: str = Field(description="Marker label.")
    p: list[float] = Field(validation_alias=AliasChoices("p_mm", "p"), description="Position [x, y, z], mm.")
    v: list[float] = Field(
        validation_alias=AliasChoices("v_mm_s", "v"), description="Velocity [x, y, z], mm/s."
    )
    class_: int = Field(
        validation_alias=AliasChoices("marker_class", "class"),
        serialization_alias="class",
        description="Marker class (paper §III.B.2), 1–5.",
    )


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


class ServerOut(ServerConfig):
    """The `[server]` section of the running configuration, the token shown as '***'."""

    model_config = ConfigDict(from_attributes=True)

    @field_serializer("token")
    def _redact_token(self, token: SecretStr | None) -> str | None:
        return None if token is None else "***"


class ConfigOut(AppConfig):
    """The running configuration (the TOML file's content, defaults filled in), the token shown as '***'."""

    model_config = ConfigDict(from_attributes=True)
    server: ServerOut = Field(
        title=AppConfig.model_fields["server"].title,
        description=AppConfig.model_fields["server"].description,
    )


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

    report: JsonDocument | None = Field(description="The report JSON, or null before a solve.")


class CalibrationAppliedOut(_Out):
    """The rig now in use, as summarised by its calibration report."""

    applied: bool = Field(True, description="The solved rig is now the live rig.")
    rig_name: str = Field(description="Name of the rig now in use.")
    summary: JsonDocument = Field(description="The calibration figures stored in the rig file's meta.")


Coordinate_mm = Annotated[float, Field(ge=-1e6, le=1e6, description="mm")]


class RigidBodyDefinitionOut(_Out):
    """A rigid body's definition: its markers in the body frame."""

    name: str = Field(description="Body name; its MCAP channel is /rigid_body/<name>.")
    markers_mm: list[list[float]] = Field(
        description="Markers [x, y, z] in the body frame, mm. Origin: the centroid or a chosen marker; z normal "
        "to the first three markers, x towards the first one, y = z × x."
    )
    marker_labels: list[str] = Field(description="Names of the markers, in the same order (may be empty).")
    origin: str = Field(description="Where the origin is: 'centroid' or 'marker:<i>'.")
    source: Literal["config", "defined"] = Field(
        description="From the config's [[rigid_bodies]], or defined over REST (kept in the state folder)."
    )


class RigidBodyPoseOut(_Out):
    """A rigid body's pose in the latest fused frame (body frame to world)."""

    name: str = Field(description="Body name.")
    status: Literal["measured", "predicted", "lost"] = Field(
        description="measured: fitted to ≥ 3 of its markers; predicted: the filter's constant-velocity "
        "prediction (fewer markers); lost: not found (pose null)."
    )
    p_mm: list[float] | None = Field(description="Position of the body origin [x, y, z], mm; null when lost.")
    q_xyzw: list[float] | None = Field(
        description="Orientation as a unit quaternion [x, y, z, w] (scalar last, w ≥ 0); null when lost."
    )
    v_mm_s: list[float] | None = Field(description="Velocity [x, y, z], mm/s; null when lost.")
    w_rad_s: list[float] | None = Field(description="Angular velocity (world frame) [x, y, z], rad/s.")
    rms_mm: float | None = Field(description="RMS marker residual of the fit, mm; null unless measured.")
    marker_ids: list[int] = Field(description="Fused marker IDs the fit used.")


class RigidBodiesOut(_Out):
    """The rigid bodies: their definitions and their poses in the latest fused frame."""

    frame: int | None = Field(description="Frame index of the poses; null before the first fused frame.")
    definitions: list[RigidBodyDefinitionOut] = Field(description="Every defined body.")
    poses: list[RigidBodyPoseOut] = Field(description="Every body's latest pose, in definition order.")


class RigidBodyIn(_In):
    """Define a rigid body from the measured markers now inside a sphere (3 or more)."""

    name: str = Field(
        min_length=1,
        max_length=64,
        pattern=r"^[A-Za-z0-9_.\-]+$",
        description="Body name: letters, digits, '-', '_', '.'.",
    )
    centre_mm: list[Coordinate_mm] = Field(
        min_length=3, max_length=3, description="Centre of the sphere [x, y, z], mm (world frame)."
    )
    radius_mm: float = Field(gt=0, le=10000, description="Radius of the sphere, mm.")
    origin_marker: int | None = Field(
        None, ge=0, le=63, description="Put the origin on this marker (index in ID order); null = centroid."
    )


class RigidBodyDefinedOut(_Out):
    """A body just defined, tracked from the next frame set on."""

    definition: RigidBodyDefinitionOut = Field(description="The new body's definition.")
    warnings: list[str] = Field(
        description="Bodies it is too alike to be told apart from (sorted pairwise distances within "
        "2 × the 2 mm distance tolerance), or a symmetric layout."
    )


# -- the operator page: reflection masks, calibration coverage, the rig, take replay --------------------------
class MaskDiscIn(_In):
    """One masked disc in a camera's image."""

    x_px: float = Field(
        strict=True, ge=-10_000, le=100_000, description="Centre column, px (pixel centres at integers)."
    )
    y_px: float = Field(strict=True, ge=-10_000, le=100_000, description="Centre row, px.")
    r_px: float = Field(strict=True, gt=0, le=10_000, description="Radius, px.")


class CameraMaskIn(_In):
    """A camera's whole mask (replaces the one in force; an empty list clears it)."""

    discs: list[MaskDiscIn] = Field(max_length=512, description="The discs detection ignores.")


class CameraMaskOut(_Out):
    """One camera's reflection mask."""

    camera: int = Field(description="Camera index (as in /cameras).")
    name: str = Field(description="Camera name from the rig.")
    discs_px: list[list[float]] = Field(
        description="Masked discs [x, y, radius], px: detection never sees a blob there."
    )


class MaskLearnIn(_In):
    """Learn the static reflections: record frame sets with the volume empty, mask the blobs that stay put."""

    frames: Count = Field(60, ge=5, le=10_000, description="Frame sets to record.")
    margin_px: float = Field(
        3.0, strict=True, ge=0, le=100, description="Dilation added around each blob's radius, px."
    )


class MaskLearningOut(_Out):
    """Where learning the static reflections is."""

    state: Literal["idle", "learning", "done"] = Field(description="idle, learning, or done (masks applied).")
    frames: int = Field(description="Frame sets recorded so far.")
    target_frames: int = Field(description="Frame sets asked for.")
    margin_px: float = Field(description="Dilation around each blob, px.")
    found: int = Field(description="Discs added by the last learning.")
    message: str = Field(description="What is happening, or what to do.")


class MasksOut(_Out):
    """Every camera's reflection mask and the learning's state."""

    cameras: list[CameraMaskOut] = Field(description="One per camera, in camera order.")
    learning: MaskLearningOut = Field(description="Learning the static reflections.")
    saved_to: str | None = Field(description="The state file the masks were saved to, if any.")


class CameraCoverageOut(_Out):
    """Where in one camera's image the wand has been."""

    name: str = Field(description="Camera name.")
    image_size: list[int] = Field(description="Image width, height, px.")
    samples: int = Field(description="Wand sightings in this camera.")
    cells: list[list[int]] = Field(description="Wand markers per grid cell, rows top to bottom.")
    fraction: float = Field(description="Share of cells the wand visited, 0–1.")


class CalibrationCoverageOut(_Out):
    """Every camera's wand coverage grid."""

    columns: int = Field(description="Grid columns over each image.")
    rows: int = Field(description="Grid rows over each image.")
    cameras: list[CameraCoverageOut] = Field(description="One per camera, in rig order.")


class RigOut(_Out):
    """The rig in use (after an applied calibration, that one)."""

    name: str = Field(description="Rig name.")
    up_axis: str = Field(description="The world's up axis: x, y or z.")
    rig: dict[str, Any] = Field(description="The rig as its JSON file holds it (mvcap-rig format).")


class TakeReplayOut(_Out):
    """A take's fused markers and rigid bodies for replay."""

    take_id: str = Field(description="Take id.")
    rate_hz: float = Field(description="The take's frame rate, Hz.")
    step: int = Field(description="Every step-th frame of the take is given.")
    labels: list[str] = Field(description="Marker labels of the take.")
    frames: list[dict[str, Any]] = Field(
        description="Per frame: frame, t_s, markers [{id, label, p (mm)}], bodies [{name, p (mm), q [x,y,z,w]}]."
    )


class GroundIn(_In):
    """Set the floor with the L-frame lying on it: its marker layout and how many frame sets to record."""

    frames: Count = Field(30, ge=3, le=3000, description="Frame sets to record with the L-frame still.")
    long_mm: float = Field(
        600.0, strict=True, gt=0, le=10_000, description="Corner to the long arm's end marker, mm."
    )
    short_mm: float = Field(
        400.0, strict=True, gt=0, le=10_000, description="Corner to the short arm's end marker, mm."
    )
    mid_mm: float = Field(
        200.0,
        strict=True,
        ge=0,
        le=10_000,
        description="Corner to the mid marker on the long arm (0 = none).",
    )
    height_mm: float = Field(
        8.0, strict=True, ge=0, le=1000, description="Marker centres above the floor, mm."
    )


class GroundStatusOut(_Out):
    """Setting the floor with the L-frame."""

    state: Literal["idle", "recording", "done", "failed"] = Field(description="Where it is.")
    frames: int = Field(description="Frame sets recorded.")
    target_frames: int = Field(description="Frame sets asked for.")
    message: str = Field(description="What happened, or what to do.")
    markers_mm: list[list[float]] = Field(description="The L-frame's markers in the new world, mm.")
    fit_mm: float | None = Field(description="Largest misfit of the L-frame's distances, mm.")
    rotation_deg: float | None = Field(description="Rotation the floor applied to the rig, degrees.")
