"""The appliance's configuration: one TOML file validated by pydantic v2.

Owns the schema (`AppConfig` and its sections, `extra="forbid"`, a description and bounds on every field),
loading it from a file or from the embedded default (`appliance/default.toml`: 8 mock cameras on the `paper`
rig filming the `walk` scene), and turning validation failures into one `ConfigError` that names the file, the
field and the problem (and, for a camera, its URL). A camera's `options` are its backend's own class from
`drivers.config`, picked by the URL scheme (`CameraOptions`, a discriminated union), so a misspelt option fails
at load. NOT here: the option fields (`drivers.config`), opening devices (`drivers`), running anything
(`appliance.compose`).

Settings are read once in `main()` (`mvcap run`, `mvcap check-config`) and passed down as an `AppConfig`.
"""

from __future__ import annotations

import ipaddress
import logging
import os
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    SecretStr,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from drivers.config import CAMERA_OPTIONS, CameraOptions
from mvcap.errors import ConfigError

log = logging.getLogger(__name__)

SCHEMA_VERSION = 1
DEFAULT_CONFIG_NAME = "default.toml"

OptionValue = str | int | float | bool


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class CameraSettings(_Section):
    """Settings applied to a camera once it is open (and again after every reconnect)."""

    exposure_us: float | None = Field(
        default=None,
        title="Exposure",
        description="Exposure time in µs; unset = driver default.",
        ge=1.0,
        le=1e6,
    )
    gain_db: float | None = Field(
        default=None,
        title="Gain",
        description="Analogue gain in dB; unset = driver default.",
        ge=0.0,
        le=48.0,
    )
    threshold: int | None = Field(
        default=None,
        title="Detection threshold",
        description="Grey level a pixel of this camera must exceed to belong to a blob; unset = [detection] "
        "threshold.",
        ge=1,
        le=254,
    )


class CameraConfig(_Section):
    """One camera: its URL, settings and backend options. Cameras map in order onto the rig's cameras."""

    url: str = Field(
        title="Camera URL",
        description="Device URL: mock://<rig>/<index>, v4l2:///dev/v4l/by-id/..., file:///path/video.avi, "
        "aravis://<device-id> (`mvcap list-devices` prints them), replay://mock/<rig>/<index> or "
        "replay:///path/folder (frames held in memory).",
        min_length=4,
        max_length=500,
        pattern=r"^[a-z0-9+]+://",
    )
    settings: CameraSettings = Field(
        default_factory=CameraSettings, title="Settings", description="Exposure and gain."
    )
    mask_px: list[tuple[float, float, float]] = Field(
        default_factory=list,
        title="Reflection mask",
        description="Discs [x, y, radius] in image pixels that blob detection ignores (static reflections); the "
        "state folder's masks.json, written by the page or POST /masks/save, replaces them.",
        max_length=512,
    )
    options: CameraOptions = Field(
        title="Backend options",
        description="Options of the URL's backend (`drivers.config`: MockCameraConfig for mock://, "
        "OpenCVCameraConfig for v4l2:// and file://, AravisCameraConfig for aravis://, ReplayCameraConfig for "
        "replay://), checked at load; may be "
        "left out. Unset ones (frame rate, scene, seed, camera id) come from the capture.",
    )

    @model_validator(mode="before")
    @classmethod
    def _options_of_the_url_scheme(cls, data: Any) -> Any:
        """Tag `options` with the URL's scheme, which picks the backend's options class in the union."""
        if not isinstance(data, dict) or not isinstance(data.get("url"), str) or "://" not in data["url"]:
            return data
        scheme = data["url"].partition("://")[0]
        options = data.get("options", {})
        if not isinstance(options, dict):
            return data
        if scheme not in CAMERA_OPTIONS:
            raise ValueError(
                f"url {data['url']!r}: unknown camera scheme {scheme!r}; known: "
                + ", ".join(f"{s}://" for s in sorted(CAMERA_OPTIONS))
            )
        if options.get("kind", scheme) != scheme:
            raise ValueError(
                f"options.kind {options['kind']!r} is not the URL's scheme {scheme!r}; leave it out"
            )
        return {**data, "options": {**options, "kind": scheme}}

    def backend_options(self) -> dict[str, Any]:
        """The options this config sets (not their defaults), for `drivers.registry.open_camera`."""
        return self.options.model_dump(exclude_unset=True, exclude={"kind"})


class TriggerConfig(_Section):
    """A hardware trigger box. Without this section the cameras free-run (not hardware-synchronised)."""

    url: str = Field(
        title="Trigger URL",
        description="Serial URL for pyserial (/dev/ttyACM0, loop://, socket://host:port) or emulator:// (a software box on a pty, for demos).",
        min_length=1,
        max_length=500,
    )
    baudrate: int = Field(
        default=115200, title="Baud rate", description="Serial speed in baud.", ge=1200, le=4_000_000
    )


class CaptureConfig(_Section):
    """Capture threads, frame-set assembly and reconnection."""

    fps_hz: float = Field(
        default=120.0, title="Frame rate", description="Camera frame rate in Hz.", gt=0.0, le=1000.0
    )
    autostart: bool = Field(
        default=True, title="Autostart", description="Open the cameras and stream as soon as mvcap runs."
    )
    set_deadline_ms: float = Field(
        default=25.0,
        title="Frame-set deadline",
        description="How long after a set's first frame to wait for the others before emitting it incomplete.",
        ge=1.0,
        le=2000.0,
    )
    queue_size: int = Field(
        default=2,
        title="Fusion queue",
        description="Frame sets waiting for fusion; when full the oldest is dropped and counted. Each one waiting "
        "adds a frame period of latency, so the default keeps two.",
        ge=1,
        le=1000,
    )
    max_set_age_ms: float | None = Field(
        default=None,
        title="Oldest set fused",
        description="A frame set whose last frame was grabbed longer ago than this when fusion's turn comes is "
        "dropped unfused, counted (pipeline.stale_sets): it bounds the latency of the sets that are fused when the "
        "machine is overloaded. A set emitted incomplete at its deadline gets set_deadline_ms more. Unset = 3 "
        "frame periods.",
        ge=1.0,
        le=10_000.0,
    )

    grab_timeout_s: float = Field(
        default=1.0, title="Grab timeout", description="Seconds a grab may block.", gt=0.0, le=60.0
    )
    failures_before_reconnect: int = Field(
        default=3,
        title="Failures before reconnect",
        description="Consecutive grab failures tolerated before the camera is closed and reopened.",
        ge=1,
        le=1000,
    )
    reconnect_backoff_s: float = Field(
        default=0.5, title="Reconnect backoff", description="First reconnect delay in s.", gt=0.0, le=60.0
    )
    reconnect_backoff_max_s: float = Field(
        default=10.0,
        title="Maximum reconnect backoff",
        description="The delay doubles per failed reconnect up to this, in s.",
        gt=0.0,
        le=600.0,
    )
    workers: Literal["process", "threads"] = Field(
        default="process",
        title="Capture workers",
        description="'process': the camera threads and blob detection run in a capture-node child process (a "
        "second core); 'threads': everything in this process (one GIL).",
    )
    transport: Literal["pipe", "zenoh"] = Field(
        default="pipe",
        title="Capture-node transport",
        description="How capture-node processes (workers = 'process') reach this one: 'pipe' (multiprocessing "
        "pipes) or 'zenoh' (the cluster's node and centre code, `mvcap node`'s, over Zenoh on a local Unix socket).",
    )
    gil_switch_interval_us: float = Field(
        default=200.0,
        title="GIL switch interval",
        description="Python's thread switch interval (sys.setswitchinterval) set by `mvcap run`, in µs. The "
        "default 5000 µs starves the fusion thread behind 8 capture threads (measured: 54 vs 119 sets/s at 120 Hz).",
        ge=50.0,
        le=100_000.0,
    )
    nodes: int = Field(
        default=2,
        title="Capture nodes",
        description="Capture-node processes (workers = 'process'), each hosting a contiguous share of the cameras "
        "with its own GIL, so grabbing and detection use every core. More nodes than cores only add hand-offs.",
        ge=1,
        le=64,
    )
    detect_threads: int = Field(
        default=1,
        title="Detection threads",
        description="Threads detecting blobs in the capture node (workers = 'process'). More than one only pays "
        "on a node with spare cores and mostly GIL-free detection: on a 2-core PC two threads measured 0.83–0.93× "
        "the rate of one (they wake each other at every GIL hand-off).",
        ge=1,
        le=64,
    )
    detect_in_capture_threads: bool = Field(
        default=False,
        title="Detect in capture threads",
        description="Detect blobs in each camera's thread rather than in the fusion thread. Pays off only when "
        "detection is mostly GIL-free C code; with mvcap.detection on 2 cores the fusion thread is faster.",
    )

    def max_set_age_ns(self) -> int:
        """`max_set_age_ms` in ns, or its default: 3 frame periods."""
        if self.max_set_age_ms is not None:
            return round(self.max_set_age_ms * 1e6)
        return round(3e9 / self.fps_hz)


class DetectionSettings(_Section):
    """Blob detection; unset fields keep `mvcap.detection.DetectionConfig`'s defaults."""

    threshold: int | None = Field(
        default=None,
        title="Threshold",
        description="Grey level a marker pixel exceeds (0–255).",
        ge=0,
        le=255,
    )
    min_area_px: float | None = Field(
        default=None, title="Minimum area", description="Smallest blob area in px².", ge=0.0, le=1e6
    )
    max_area_px: float | None = Field(
        default=None, title="Maximum area", description="Largest blob area in px².", gt=0.0, le=1e7
    )
    max_elongation: float | None = Field(
        default=None,
        title="Maximum elongation",
        description="Largest ratio of a blob's long to short axis.",
        ge=1.0,
        le=100.0,
    )

    def as_kwargs(self) -> dict[str, Any]:
        return {k: v for k, v in self.model_dump().items() if v is not None}


class FusionConfig(_Section):
    """The tracker (binocular subsystems + fusion centre)."""

    mode: str = Field(
        default="nview",
        title="Fusion mode",
        description="Fusion mode from fusion.modes: 'nview' (N-view triangulation, outlier rejection, covariance Kalman filter, global assignment; the default) or 'paper' (Zheng et al. as published).",
        min_length=1,
        max_length=64,
    )
    options: dict[str, OptionValue] = Field(
        default_factory=dict, title="Mode options", description="Options passed to the fusion mode."
    )
    markerset: str | None = Field(
        default=None,
        title="Marker set",
        description="A marker-set JSON file (`mvcap markerset learn`) whose names label the fused markers (fusion.labeling); unset = markers stay numbered.",
        min_length=1,
        max_length=4096,
    )


class RecordingConfig(_Section):
    """Takes: where they go and how they are written."""

    folder: str | None = Field(
        default=None,
        title="Recordings folder",
        description="Where takes are written. Unset = $STATE_DIRECTORY/recordings under systemd, else ./recordings.",
        max_length=4096,
    )
    min_free_mb: float = Field(
        default=200.0,
        title="Minimum free space",
        description="A take does not start, or stops cleanly, when the disk has less than this free, in MB.",
        ge=0.0,
        le=1e7,
    )
    queue_size: int = Field(
        default=4096,
        title="Writer queue",
        description="Messages waiting for the writer thread; when full the oldest is dropped and counted.",
        ge=16,
        le=1_000_000,
    )
    blobs: bool = Field(default=True, title="Record blobs", description="Record every camera's 2D blobs.")
    local_tracks: bool = Field(
        default=True, title="Record local tracks", description="Record every subsystem's local tracks."
    )

    state_folder: str | None = Field(
        default=None,
        title="State folder",
        description="Where the appliance keeps what is not a take (the rig applied by a calibration: "
        "rig-applied.json). Unset = $STATE_DIRECTORY/state under systemd, else `state` beside the recordings "
        "folder. Never the recordings folder itself, which holds takes only.",
        max_length=4096,
    )

    def resolved_folder(self) -> Path:
        if self.folder is not None:
            return Path(self.folder).expanduser()
        state = os.environ.get("STATE_DIRECTORY")
        if state:
            return Path(state.split(":")[0]) / "recordings"
        return Path("recordings")

    def resolved_state_folder(self) -> Path:
        if self.state_folder is not None:
            folder = Path(self.state_folder).expanduser()
        else:  # beside the recordings folder: $STATE_DIRECTORY/state under systemd
            folder = self.resolved_folder().absolute().parent / "state"
        if folder.absolute() == self.resolved_folder().absolute():
            raise ConfigError(
                f"recording.state_folder {folder} is the recordings folder, which holds takes only; "
                "choose another folder"
            )
        return folder


class CalibrationThresholds(_Section):
    """Pass / warn / fail limits of the calibration quality report (a value past `*_warn` warns, past `*_fail`
    fails; for counts and coverage: below). Qualisys accepts an average residual of 1–2 mm and a wand-length SD
    of 1–2 mm, and warns at 3 mm; these defaults are tighter."""

    rms_px_warn: float = Field(
        default=0.5, title="RMS warn", description="Reprojection RMS that warns, px.", gt=0, le=50
    )
    rms_px_fail: float = Field(
        default=1.0, title="RMS fail", description="Reprojection RMS that fails, px.", gt=0, le=50
    )
    residual_mm_warn: float = Field(
        default=1.0, title="Residual warn", description="Mean 3D residual that warns, mm.", gt=0, le=100
    )
    residual_mm_fail: float = Field(
        default=2.0, title="Residual fail", description="Mean 3D residual that fails, mm.", gt=0, le=100
    )
    wand_sd_mm_warn: float = Field(
        default=1.0,
        title="Wand SD warn",
        description="Wand-length standard deviation that warns, mm.",
        gt=0,
        le=100,
    )
    wand_sd_mm_fail: float = Field(
        default=3.0,
        title="Wand SD fail",
        description="Wand-length standard deviation that fails, mm.",
        gt=0,
        le=100,
    )
    points_warn: int = Field(
        default=300,
        title="Points warn",
        description="Fewer observations per camera than this warns.",
        ge=0,
        le=10**7,
    )
    points_fail: int = Field(
        default=50,
        title="Points fail",
        description="Fewer observations per camera than this fails.",
        ge=0,
        le=10**7,
    )
    image_coverage_warn: float = Field(
        default=0.3,
        title="Image coverage warn",
        description="Share of a camera's image cells covered, below which it warns.",
        ge=0,
        le=1,
    )
    image_coverage_fail: float = Field(
        default=0.1,
        title="Image coverage fail",
        description="Share of a camera's image cells covered, below which it fails.",
        ge=0,
        le=1,
    )
    volume_coverage_warn: float = Field(
        default=0.3,
        title="Volume coverage warn",
        description="Share of the volume's voxels with wand points, below which it warns.",
        ge=0,
        le=1,
    )


class CalibrationConfig(_Section):
    """Calibration settings."""

    thresholds: CalibrationThresholds = Field(
        default_factory=CalibrationThresholds, title="Thresholds", description="Quality report limits."
    )


class ServerConfig(_Section):
    """The REST/WebSocket server and its defences (docs/live.md, "Security")."""

    host: str = Field(
        default="127.0.0.1",
        title="Bind address",
        description="Address to listen on. 127.0.0.1 = this machine only; any other address needs a token (or "
        "allow_unauthenticated_remote = true).",
        min_length=1,
        max_length=255,
    )
    port: int = Field(default=8080, title="Port", description="TCP port (0 = any free).", ge=0, le=65535)
    token: SecretStr | None = Field(
        default=None,
        title="API token",
        description="When set, mutating requests need 'Authorization: Bearer <token>' (reads too with "
        "token_reads).",
        min_length=8,
        max_length=512,
    )
    token_reads: bool = Field(
        default=False,
        title="Token for reads",
        description="Also require the token for every read under /api and for the live WebSocket.",
    )
    allow_unauthenticated_remote: bool = Field(
        default=False,
        title="Allow remote access without a token",
        description="Serve a non-loopback address without a token: anyone who can reach it controls the "
        "appliance. Logged as a warning.",
    )
    allowed_hosts: list[str] = Field(
        default_factory=list,
        title="Allowed host names",
        description="Host names or IP addresses the server answers to (the Host header, any port), besides "
        "localhost, 127.0.0.1, [::1] and `host`; pages served under these names may also call the API. "
        "'*' = any (only behind a proxy that checks Host).",
        max_length=100,
    )
    cors_origins: list[str] = Field(
        default_factory=list,
        title="CORS origins",
        description="Origins (scheme://host[:port]) of other sites whose pages may call the API; empty = no CORS.",
        max_length=100,
    )
    max_body_bytes: int = Field(
        default=1_048_576,
        title="Request body limit",
        description="Largest request body in bytes (413 beyond), checked before the body is read.",
        ge=1024,
        le=1_073_741_824,
    )
    live_queue_size: int = Field(
        default=64,
        title="Live queue per client",
        description="Frames buffered per WebSocket client; a slow client loses the oldest.",
        ge=1,
        le=10_000,
    )
    live_stall_s: float = Field(
        default=2.0,
        title="Live stall limit",
        description="A WebSocket client that leaves a frame unsent this long (it stopped reading) is "
        "disconnected with close code 1008, in s.",
        ge=0.1,
        le=600.0,
    )

    @field_validator("allowed_hosts")
    @classmethod
    def _plain_host_names(cls, v: list[str]) -> list[str]:
        for name in v:
            if name != "*" and (not name or any(c in name for c in "/ @") or len(name) > 255):
                raise ValueError(f"{name!r} is not a host name or IP address (no scheme or path)")
        return v

    @field_validator("cors_origins")
    @classmethod
    def _origins(cls, v: list[str]) -> list[str]:
        for origin in v:
            scheme, sep, rest = origin.partition("://")
            if scheme not in ("http", "https") or not sep or not rest or "/" in rest or len(origin) > 300:
                raise ValueError(f"{origin!r} is not an origin like 'https://dashboard.example:8443'")
        return v

    @model_validator(mode="after")
    def _remote_needs_token(self, info: ValidationInfo) -> ServerConfig:
        if is_loopback_host(self.host) or self.token is not None:
            return self
        if not self.allow_unauthenticated_remote:
            raise ValueError(
                f"host {self.host!r} is reachable from other machines but no token is set: anyone on the "
                "network could control the appliance; set [server] token, serve 127.0.0.1, or set "
                "allow_unauthenticated_remote = true to accept that"
            )
        if not (info.context or {}).get("quiet", False):
            log.warning(
                "serving %s without a token (allow_unauthenticated_remote = true): anyone who can reach it "
                "controls the appliance",
                self.host,
            )
        return self


class QtmRtConfig(_Section):
    """The Qualisys real-time protocol server (docs/connect.md): on when this section is present."""

    port: int = Field(
        default=22223,
        title="Port",
        description="TCP port of the QTM RT server (QTM's little-endian default 22223; 0 = any free).",
        ge=0,
        le=65535,
    )
    host: str | None = Field(
        default=None,
        title="Bind address",
        description="Address to listen on; unset = [server] host (whose rules about tokens apply).",
        min_length=1,
        max_length=255,
    )
    discovery: bool = Field(
        default=True,
        title="Discovery",
        description="Answer QTM discovery broadcasts on UDP `discovery_port` (bound to all addresses; with a "
        "loopback host only requests from this machine are answered).",
    )
    discovery_port: int = Field(
        default=22226,
        title="Discovery port",
        description="UDP port of QTM discovery; clients broadcast to 22226.",
        ge=1,
        le=65535,
    )
    max_clients: int = Field(
        default=16, title="Maximum clients", description="Connections served at once.", ge=1, le=256
    )
    send_buffer_bytes: int = Field(
        default=262_144,
        title="Send buffer per client",
        description="Bytes queued for a TCP client that reads slowly; frames beyond it are dropped and counted.",
        ge=4096,
        le=64 * 1024 * 1024,
    )


class OscConfig(_Section):
    """OSC output over UDP (docs/connect.md): one bundle per fused frame; on when this section is present."""

    target: str = Field(
        title="Target",
        description="host:port the bundles are sent to, e.g. '127.0.0.1:9000'.",
        min_length=3,
        max_length=300,
        pattern=r"^(\[[0-9a-fA-F:.]+\]|[^:\[\]\s]+):[0-9]{1,5}$",
    )
    queue_size: int = Field(
        default=256,
        title="Queue",
        description="Frames waiting to be sent; when full the oldest is dropped and counted.",
        ge=1,
        le=100_000,
    )

    def address(self) -> tuple[str, int]:
        host, _, port = self.target.rpartition(":")
        return host.strip("[]"), int(port)

    @field_validator("target")
    @classmethod
    def _port_in_range(cls, v: str) -> str:
        port = int(v.rpartition(":")[2])
        if not 1 <= port <= 65535:
            raise ValueError(f"port {port} is outside 1..65535")
        return v


class FoxgloveConfig(_Section):
    """The live Foxglove WebSocket endpoint (foxglove-sdk; docs/connect.md): on when this section is present."""

    port: int = Field(
        default=8765,
        title="Port",
        description="TCP port of the Foxglove WebSocket server (Foxglove's default 8765; 0 = any free).",
        ge=0,
        le=65535,
    )
    host: str | None = Field(
        default=None,
        title="Bind address",
        description="Address to listen on; unset = [server] host. The endpoint is read-only.",
        min_length=1,
        max_length=255,
    )


class RigidBodyConfig(_Section):
    """One rigid body tracked in 6 DOF (`fusion.rigid`), e.g. made by `mvcap rigidbody define --config`."""

    name: str = Field(
        title="Name",
        description="The body's name (letters, digits, '-', '_', '.'); its MCAP channel is /rigid_body/<name>.",
        min_length=1,
        max_length=64,
        pattern=r"^[A-Za-z0-9_.\-]+$",
    )
    markers_mm: list[tuple[float, float, float]] = Field(
        title="Markers",
        description="Its markers [x, y, z] in the body frame, mm (3 or more). The frame's origin is the "
        "centroid or a chosen marker; z is normal to the first three markers, x points to the first one.",
        min_length=3,
        max_length=12,
    )
    marker_labels: list[str] = Field(
        default_factory=list,
        title="Marker labels",
        description="Names of its markers, in the same order (optional).",
        max_length=12,
    )
    origin: str = Field(
        default="centroid",
        title="Origin",
        description="Where the body frame's origin is: 'centroid' or 'marker:<i>' (as defined).",
        pattern=r"^(centroid|marker:\d+)$",
    )


def is_loopback_host(host: str) -> bool:
    """`host` (a bind address) reaches this machine only: localhost or a loopback IP (127.0.0.0/8, ::1)."""
    name = host.strip().lower().rstrip(".")
    if name == "localhost":
        return True
    try:
        return ipaddress.ip_address(name.strip("[]")).is_loopback
    except ValueError:
        return False  # a host name: it may resolve to anything


_NAME_PATTERN = r"^[A-Za-z0-9_-]{1,64}$"


class ClusterNodeConfig(_Section):
    """One capture node of a cluster: its name and the cameras it hosts."""

    name: str = Field(
        title="Node name",
        description="The node's name in key expressions (mvcap/<rig>/node/<name>/...): letters, digits, - and _.",
        pattern=_NAME_PATTERN,
    )
    cameras: list[int] = Field(
        title="Cameras",
        description="Indices into [[cameras]] of the cameras this node runs.",
        min_length=1,
        max_length=64,
    )
    endpoint: str | None = Field(
        default=None,
        title="Node's endpoint",
        description="Where this node connects (a router or relay on its way to the centre); unset = [cluster] "
        "endpoint.",
        min_length=5,
        max_length=256,
    )


class ClusterConfig(_Section):
    """Capture nodes on other hosts over Zenoh (`appliance.cluster`); absent = the cameras run on this host."""

    rig: str = Field(
        default="mvcap",
        title="Rig key",
        description="The rig's name in key expressions (mvcap/<rig>/...): rigs on one network stay apart.",
        pattern=_NAME_PATTERN,
    )
    node: str | None = Field(
        default=None,
        title="This node",
        description="The node `mvcap node` runs with this file (`--name` overrides); unused by the centre.",
        pattern=_NAME_PATTERN,
    )
    nodes: list[ClusterNodeConfig] = Field(
        title="Nodes", description="Every capture node and its cameras.", min_length=1, max_length=64
    )
    mode: Literal["peer", "client"] = Field(
        default="peer",
        title="Zenoh mode",
        description="peer: the centre listens on `endpoint`, nodes connect to it; client: every process "
        "connects to a Zenoh router (zenohd) at `endpoint`.",
    )
    endpoint: str = Field(
        default="tcp/127.0.0.1:7447",
        title="Endpoint",
        description="Zenoh locator (tcp/HOST:PORT, tls/HOST:PORT): the centre's (peer) or the router's (client).",
        min_length=5,
        max_length=256,
    )
    multicast_scouting: bool = Field(
        default=False,
        title="Multicast scouting",
        description="Let Zenoh find peers by UDP multicast as well as by `endpoint`.",
    )
    zenoh_config: str | None = Field(
        default=None,
        title="Zenoh config file",
        description="A Zenoh JSON5 config (TLS certificates, access control) read first; ours is applied over it.",
        max_length=4096,
    )
    heartbeat_ms: float = Field(
        default=100.0, title="Heartbeat", description="How often a node says it is alive, ms.", ge=10, le=5000
    )
    node_timeout_ms: float = Field(
        default=1000.0,
        title="Node timeout",
        description="A node silent for this long is disconnected: its cameras are no longer waited for, ms.",
        ge=50,
        le=60000,
    )
    trigger_epoch_ns: int = Field(
        default=0,
        title="Trigger epoch",
        description="CLOCK_MONOTONIC time of trigger 0 for software-triggered cameras (mock, replay) on every "
        "node; 0 = boot, shared by nodes on one machine. Hardware-triggered cameras ignore it.",
        ge=0,
    )

    def node_named(self, name: str) -> ClusterNodeConfig:
        for n in self.nodes:
            if n.name == name:
                return n
        known = ", ".join(n.name for n in self.nodes)
        raise ConfigError(f"cluster: no node named {name!r}; the nodes are {known}")


class AppConfig(_Section):
    """The whole appliance configuration (one TOML file)."""

    schema_version: Literal[1] = Field(
        default=1, title="Schema version", description="Version of this file's layout; currently 1."
    )
    rig: str = Field(
        default="paper",
        title="Rig",
        description="Rig preset name ('paper', 'ring') or path to a rig JSON file.",
        min_length=1,
        max_length=4096,
    )
    scene: str = Field(
        default="walk",
        title="Scene",
        description="What mock cameras film (walk, paper, c3d:PATH, ...); also gives the marker labels.",
        min_length=1,
        max_length=4096,
    )
    seed: int = Field(default=0, title="Seed", description="Seed for mock cameras' noise.", ge=0, le=2**31)
    labels: list[str] | None = Field(
        default=None,
        title="Marker labels",
        description="Marker set to track; unset = the scene's labels.",
        min_length=1,
        max_length=1000,
    )
    cameras: list[CameraConfig] = Field(
        title="Cameras", description="The cameras, in rig order.", min_length=1, max_length=64
    )
    trigger: TriggerConfig | None = Field(
        default=None, title="Trigger box", description="Hardware trigger; absent = free-run."
    )
    capture: CaptureConfig = Field(default_factory=CaptureConfig, title="Capture", description="Capture.")
    detection: DetectionSettings = Field(
        default_factory=DetectionSettings, title="Detection", description="Blob detection."
    )
    fusion: FusionConfig = Field(default_factory=FusionConfig, title="Fusion", description="Tracker.")
    recording: RecordingConfig = Field(
        default_factory=RecordingConfig, title="Recording", description="Takes."
    )
    server: ServerConfig = Field(default_factory=ServerConfig, title="Server", description="REST/WebSocket.")
    calibration: CalibrationConfig = Field(
        default_factory=CalibrationConfig, title="Calibration", description="Calibration quality thresholds."
    )
    qtm_rt: QtmRtConfig | None = Field(
        default=None, title="QTM RT server", description="Qualisys real-time protocol server; absent = off."
    )
    osc: OscConfig | None = Field(default=None, title="OSC output", description="OSC over UDP; absent = off.")
    foxglove: FoxgloveConfig | None = Field(
        default=None, title="Foxglove live", description="Foxglove WebSocket endpoint; absent = off."
    )
    rigid_bodies: list[RigidBodyConfig] = Field(
        default_factory=list,
        title="Rigid bodies",
        description="Bodies tracked in 6 DOF from the fused markers ([[rigid_bodies]]); those defined over REST "
        "are kept in the state folder's rigid-bodies.json.",
        max_length=64,
    )
    cluster: ClusterConfig | None = Field(
        default=None,
        title="Cluster",
        description="Capture nodes on other hosts (`mvcap node`); absent = the cameras run on this host.",
    )

    @model_validator(mode="after")
    def _cluster_cameras(self) -> AppConfig:
        """Every camera belongs to exactly one node of [cluster]."""
        if self.cluster is None:
            return self
        names = [n.name for n in self.cluster.nodes]
        if len(set(names)) != len(names):
            raise ValueError(f"cluster.nodes: node names must be unique, got {names}")
        owner: dict[int, str] = {}
        for node in self.cluster.nodes:
            for i in node.cameras:
                if not 0 <= i < len(self.cameras):
                    raise ValueError(
                        f"cluster.nodes {node.name!r}: camera {i} does not exist (cameras are 0..{len(self.cameras) - 1})"
                    )
                if i in owner:
                    raise ValueError(f"cluster.nodes: camera {i} is in both {owner[i]!r} and {node.name!r}")
                owner[i] = node.name
        orphans = [i for i in range(len(self.cameras)) if i not in owner]
        if orphans:
            raise ValueError(
                f"cluster.nodes: cameras {orphans} belong to no node; list each in one node's cameras"
            )
        return self

    @model_validator(mode="after")
    def _qtm_rt_remote_needs_token(self) -> AppConfig:
        """[qtm_rt] host beyond this machine is the same risk as [server] host: TakeControl starts takes."""
        q = self.qtm_rt
        if q is None or q.host is None or is_loopback_host(q.host) or self.server.token is not None:
            return self
        if not self.server.allow_unauthenticated_remote:
            raise ValueError(
                f"qtm_rt.host {q.host!r} is reachable from other machines but no token is set: any QTM client "
                "could take control and start takes; set [server] token (the QTM password) or serve 127.0.0.1"
            )
        return self

    @field_validator("labels")
    @classmethod
    def _unique_labels(cls, v: list[str] | None) -> list[str] | None:
        if v is not None and len(set(v)) != len(v):
            raise ValueError("labels must be unique")
        return v

    def redacted(self) -> dict[str, Any]:
        """The configuration as JSON-safe data with the token replaced by '***'."""
        data = self.model_dump(mode="json")
        for cam, camera in zip(data["cameras"], self.cameras, strict=True):
            cam["options"] = camera.backend_options()
        if self.server.token is not None:
            data["server"]["token"] = "***"
        return data

    def with_server(self, host: str | None = None, port: int | None = None) -> AppConfig:
        """A copy with the command line's --host/--port applied (validated like the file)."""
        server = self.server.model_dump()
        if host is not None:
            server["host"] = host
        if port is not None:
            server["port"] = port
        data = self.model_dump(exclude_unset=True)  # unset camera options stay unset (the capture fills them)
        data["server"] = server
        # quiet: the file's own validation already warned, unless --host changed the address
        quiet = host is None or host == self.server.host
        try:
            return AppConfig.model_validate(data, context={"quiet": quiet})
        except ValidationError as err:
            raise ConfigError(_format_errors("command line --host/--port", err)) from err


def _format_errors(source: str, err: ValidationError, data: Any = None) -> str:
    """One line: `source`, then each bad field with its problem; a camera's field also names its URL."""
    errors = err.errors()
    if len(errors) > 1:  # a camera URL without a scheme also leaves its options untagged: say it once
        errors = [e for e in errors if e["type"] != "union_tag_not_found"] or errors
    problems = []
    for e in errors:
        loc = list(e["loc"])
        camera = ""
        if len(loc) >= 2 and loc[0] == "cameras" and isinstance(loc[1], int):
            if len(loc) >= 4 and loc[2] == "options" and loc[3] in CAMERA_OPTIONS:
                del loc[3]  # the union's tag, i.e. the URL scheme
            camera = f" (camera {loc[1]}{_camera_url(data, loc[1])})"
        field = ".".join(str(p) for p in loc) or "(top level)"
        hint = ""
        if e["type"] == "extra_forbidden" and len(e["loc"]) >= 4 and e["loc"][3] in CAMERA_OPTIONS:
            known = sorted(set(CAMERA_OPTIONS[str(e["loc"][3])].model_fields) - {"kind"})
            hint = f" (the {e['loc'][3]}:// options are {', '.join(known)})"
        problems.append(f"{field}{camera}: {e['msg']}{hint}")
    return f"{source}: " + "; ".join(problems) + " (run `mvcap check-config FILE` after fixing it)"


def _camera_url(data: Any, index: int) -> str:
    try:
        return f", {data['cameras'][index]['url']}"
    except (TypeError, KeyError, IndexError):
        return ""


def parse_config(data: dict[str, Any], source: str = "config") -> AppConfig:
    """Validate already-parsed TOML data; errors name `source`, the field and the problem."""
    version = data.get("schema_version", SCHEMA_VERSION)
    if version != SCHEMA_VERSION:
        raise ConfigError(
            f"{source}: schema_version: {version!r} is not supported; this mvcap reads version {SCHEMA_VERSION}"
        )
    try:
        return AppConfig.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_format_errors(source, err, data)) from err


def _read_toml(p: Path) -> dict[str, Any]:
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as err:
        raise ConfigError(f"{p}: cannot read the config file ({err.strerror or err})") from err
    except UnicodeDecodeError as err:  # TOML is UTF-8 by definition
        raise ConfigError(
            f"{p}: not UTF-8 text (byte {err.object[err.start]:#04x} at offset {err.start}); save it as UTF-8"
        ) from err
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{p}: not valid TOML: {err}") from err


def load_config(path: str | Path) -> AppConfig:
    """Read and validate a TOML config file."""
    p = Path(path)
    return parse_config(_read_toml(p), str(p))


def load_calibration_config(path: str | Path) -> CalibrationConfig:
    """The `[calibration]` table of a TOML file (the appliance config, or a file holding only that table)."""
    p = Path(path)
    data = _read_toml(p).get("calibration", {})
    try:
        return CalibrationConfig.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_format_errors(f"{p}: calibration", err)) from err


def default_config_text() -> str:
    return resources.files("appliance").joinpath(DEFAULT_CONFIG_NAME).read_text(encoding="utf-8")


def default_config() -> AppConfig:
    """The embedded default: 8 mock cameras on the paper rig filming the walk scene."""
    return parse_config(tomllib.loads(default_config_text()), f"(embedded {DEFAULT_CONFIG_NAME})")
