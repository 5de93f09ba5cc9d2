"""Validated options of every camera and trigger-box backend in `drivers` (pydantic v2), and their union.

Responsible for: one options class per backend (`MockCameraConfig`, `OpenCVCameraConfig` for `v4l2://` and
`file://`, `AravisCameraConfig`, `ReplayCameraConfig`, `TriggerBoxConfig`, `FreeRunTriggerConfig`), each with
`extra="forbid"`, a `kind` discriminator equal to the URL scheme, and a title, a description and bounds on every
field; `CameraOptions`, the union of the camera classes discriminated by `kind` (= the camera URL's scheme), which `appliance.config`
validates a config file's `[[cameras]] options` with; `validate_options()` that turns a pydantic failure into a
`ConfigError` naming the device and the field; `with_context()` that fills the options a config leaves unset from
the `CaptureContext`; `camera_setting_ranges()`, the bounds a backend's options put on the camera settings the
appliance changes live (a camera that is not open yet has no device limits to report). These classes import nothing heavy (no cv2, no gi, no numpy), so a TOML file is checked on
a machine without the camera libraries; each backend module imports its class from here.
NOT responsible for: reading TOML files or `schema_version` (`appliance.config`), the scheme table
(`drivers.registry`).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Annotated, Any, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from drivers.base import CaptureContext, SettingRange
from mvcap.errors import ConfigError


class _DriverConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class OpenCVCameraConfig(_DriverConfig):
    """A camera read through OpenCV's videoio: a V4L2 device (`v4l2:///dev/v4l/by-id/...`, or /dev/mvcap/cam-a
    from the udev rule) or a video file (`file:///path/video.avi`, a recording played through the same code)."""

    model_config = ConfigDict(title="OpenCV camera (v4l2://, file://)")

    kind: Literal["v4l2", "file"] = Field(
        default="v4l2", title="Backend", description="Camera backend discriminator: the URL scheme."
    )
    camera_id: int | None = Field(
        default=None,
        title="Camera id",
        description="`Frame.camera_id` of this camera; unset = its index in the config (else 0).",
        ge=0,
        le=255,
    )
    width: int | None = Field(
        default=None, title="Width", description="Requested image width (px).", ge=16, le=8192
    )
    height: int | None = Field(
        default=None, title="Height", description="Requested image height (px).", ge=16, le=8192
    )
    fps: float | None = Field(
        default=None,
        title="Frame rate",
        description="Requested frame rate (Hz); for files, the playback rate. Unset = the capture's rate.",
        gt=0,
        le=2000,
    )
    fourcc: str | None = Field(
        default=None,
        title="Pixel format",
        description="V4L2 FOURCC such as GREY, Y800, YUYV or MJPG. Frames are always delivered as 8-bit grey.",
        min_length=4,
        max_length=4,
    )
    exposure_us: float | None = Field(
        default=None,
        title="Exposure",
        description="Manual exposure (µs). Sent as V4L2 exposure_absolute in 100 µs units; turns auto exposure off.",
        gt=0,
        le=1_000_000,
    )
    gain: float | None = Field(
        default=None,
        title="Gain",
        description="Analogue gain in the driver's own units (V4L2 has no dB).",
        ge=0,
        le=10_000,
    )
    buffer_count: int | None = Field(
        default=None, title="Buffers", description="Driver buffer count (CAP_PROP_BUFFERSIZE).", ge=1, le=64
    )
    trigger_mode: bool = Field(
        default=False,
        title="External trigger",
        description="Wait for the hardware trigger line. V4L2 has no standard control for it; mvcap sets the vendor "
        "control named by `trigger_control` through VIDIOC_S_CTRL and fails clearly if the camera lacks it.",
    )
    trigger_control: str = Field(
        default="trigger_mode",
        title="Trigger control",
        description="Vendor control name as `v4l2-ctl --list-ctrls` prints it (e.g. trigger_mode, "
        "external_trigger, trigger_selector).",
        min_length=1,
        max_length=31,
    )
    trigger_value: int = Field(
        default=1,
        title="Trigger value",
        description="Value that enables the trigger control.",
        ge=0,
        le=65535,
    )
    read_timeout_ms: int = Field(
        default=2000,
        title="Read timeout",
        description="V4L2 select() timeout per frame (ms).",
        ge=10,
        le=60_000,
    )
    realtime: bool = Field(
        default=True,
        title="Real-time playback",
        description="For `file://`: deliver frames at `fps` (or the file's rate) like a camera; false = as fast as "
        "they decode.",
    )
    loop: bool = Field(
        default=False, title="Loop", description="For `file://`: restart at the end instead of failing."
    )


AravisPixelFormat = Literal["Mono8", "BayerRG8", "BayerGR8", "BayerGB8", "BayerBG8"]


class AravisCameraConfig(_DriverConfig):
    """A GenICam camera (GigE Vision / USB3 Vision) through Aravis: `aravis://<device-id>` as `mvcap list-devices`
    prints it (vendor-model-serial, an IP address, or `Fake_1` for Aravis's built-in fake camera; percent-encode
    spaces)."""

    model_config = ConfigDict(title="Aravis camera (aravis://)")

    kind: Literal["aravis"] = Field(
        default="aravis", title="Backend", description="Camera backend discriminator: the URL scheme."
    )
    camera_id: int | None = Field(
        default=None,
        title="Camera id",
        description="`Frame.camera_id` of this camera; unset = its index in the config (else 0).",
        ge=0,
        le=255,
    )
    backend: Literal["auto", "gi", "opencv"] = Field(
        default="auto",
        title="Binding",
        description="`opencv` = cv2.CAP_ARAVIS (only in OpenCV builds with Aravis; PyPI wheels lack it), `gi` = "
        "Aravis's GObject bindings; `auto` = OpenCV if it has Aravis, else gi.",
    )
    width: int | None = Field(
        default=None, title="Width", description="Region width (px); None = sensor.", ge=1, le=16384
    )
    height: int | None = Field(
        default=None, title="Height", description="Region height (px); None = sensor.", ge=1, le=16384
    )
    offset_x: int = Field(default=0, title="Offset x", description="Region left edge (px).", ge=0, le=16384)
    offset_y: int = Field(default=0, title="Offset y", description="Region top edge (px).", ge=0, le=16384)
    pixel_format: AravisPixelFormat = Field(
        default="Mono8", title="Pixel format", description="GenICam PixelFormat; 8-bit single-channel only."
    )
    fps: float | None = Field(
        default=None,
        title="Frame rate",
        description="AcquisitionFrameRate (Hz) in free-run mode. Unset = the capture's rate.",
        gt=0,
        le=10_000,
    )
    exposure_us: float | None = Field(
        default=None, title="Exposure", description="ExposureTime (µs).", gt=0, le=10_000_000
    )
    gain_db: float | None = Field(default=None, title="Gain", description="Gain (dB).", ge=0, le=48)
    trigger_mode: Literal["off", "on"] = Field(
        default="off",
        title="Trigger mode",
        description="`on` = one frame per trigger (TriggerMode=On, FrameStart).",
    )
    trigger_source: str = Field(
        default="Line0",
        title="Trigger source",
        description="GenICam TriggerSource when `trigger_mode` is on: Line0, Line1, ... or Software.",
        min_length=1,
        max_length=32,
    )
    buffer_count: int = Field(
        default=16,
        title="Stream buffers",
        description="Buffers queued to the stream (explicit ownership).",
        ge=2,
        le=256,
    )


class MockCameraConfig(_DriverConfig):
    """A mock camera (`drivers.mock`): `mock://<preset>/<camera>` or `mock:///path/rig.json/<camera>`."""

    model_config = ConfigDict(title="Mock camera (mock://)")

    kind: Literal["mock"] = Field(
        "mock", title="Backend", description="Camera backend discriminator: the URL scheme."
    )
    scene: str | None = Field(
        None,
        title="Scene",
        description="What the camera films: walk, paper, wand, lframe, c3d:PATH or trc:PATH. Unset = the "
        "capture's scene (else walk).",
        min_length=1,
    )
    fps: float | None = Field(
        None,
        title="Frame rate (Hz)",
        description="Frames per second of the shared schedule; unset = the capture's rate (else 240).",
        gt=0,
        le=2000,
    )
    seed: int | None = Field(
        None,
        title="Seed",
        description="Seed of noise, ghosts and drops: same seed, same frames. Unset = the capture's seed "
        "(else 0).",
        ge=0,
        le=2**31 - 1,
    )
    realtime: bool = Field(
        True,
        title="Real-time pacing",
        description="Pace grab() to the schedule; false runs as fast as possible.",
    )
    trigger_epoch_ns: int | None = Field(
        None,
        title="Trigger epoch (monotonic ns)",
        description="time.monotonic_ns() of trigger 0, so that cameras opened in different processes share one "
        "schedule (as one sync box triggers them); unset = the capture's epoch, else when the first camera of "
        "this rate opens here.",
        ge=0,
    )
    start_frame: int = Field(
        0,
        title="Start frame",
        description="Scene frame shown at trigger 0 (a procedural scene, walk, is sampled at the camera's rate).",
        ge=0,
    )
    loop: bool = Field(True, title="Loop", description="Loop the scene; otherwise hold its last frame.")
    noise_sigma: float = Field(
        2.0, title="Noise σ (grey levels)", description="Sensor noise standard deviation.", ge=0, le=40
    )
    background: float = Field(
        12.0, title="Background (grey level)", description="Mean dark level of the image.", ge=0, le=200
    )
    marker_peak: float = Field(
        235.0,
        title="Marker brightness",
        description="Blob peak grey level at 1000 µs and 0 dB.",
        ge=1,
        le=255,
    )
    exposure_us: float = Field(
        1000.0, title="Exposure (µs)", description="Exposure time; scales brightness.", gt=0, le=1e6
    )
    gain_db: float = Field(
        0.0, title="Gain (dB)", description="Analog gain; scales brightness.", ge=-12, le=24
    )
    ghosts_per_frame: float = Field(
        0.0,
        title="Stray reflections",
        description="Mean number of ghost blobs per frame (Poisson).",
        ge=0,
        le=50,
    )
    drop_prob: float = Field(
        0.0, title="Drop probability", description="Chance that a frame is lost.", ge=0, lt=1
    )
    static_reflections: int = Field(
        0,
        title="Static reflections",
        description="Marker-like reflections that stay put in every frame (masked with a reflection mask).",
        ge=0,
        le=50,
    )


ReplayLoop = Literal["pingpong", "wrap"]


class ReplayCameraConfig(_DriverConfig):
    """A replay camera (`drivers.replay`): frames held in memory, served at the trigger rate without rendering.
    `replay://mock/<preset>/<camera>` (or `replay://mock//path/rig.json/<camera>`) renders `frames` frames of the
    mock camera when it opens; `replay:///path/folder` reads a folder of 8-bit images (one camera of
    `mvcap render`'s `OUT/<camera name>/`)."""

    model_config = ConfigDict(title="Replay camera (replay://)")

    kind: Literal["replay"] = Field(
        "replay", title="Backend", description="Camera backend discriminator: the URL scheme."
    )
    camera_id: int | None = Field(
        default=None,
        title="Camera id",
        description="`Frame.camera_id` of a folder's frames; unset = its index in the config (a mock source keeps "
        "its rig camera's id).",
        ge=0,
        le=255,
    )
    frames: int = Field(
        default=48,
        title="Frames held",
        description="Frames a mock source renders at open (each 752×480 frame is 0.36 MB of memory); a folder "
        "holds at most this many of its images (the first, in name order).",
        ge=2,
        le=100_000,
    )
    loop: ReplayLoop = Field(
        default="pingpong",
        title="Loop",
        description="After the last frame: `pingpong` plays them backwards and forwards again (markers never jump); "
        "`wrap` starts again at the first.",
    )
    fps: float | None = Field(
        default=None,
        title="Frame rate (Hz)",
        description="Frames per second of the trigger schedule; unset = the capture's rate (else 240).",
        gt=0,
        le=2000,
    )
    scene: str | None = Field(
        default=None,
        title="Scene",
        description="What a mock source films (as MockCameraConfig.scene); unset = the capture's scene (else walk).",
        min_length=1,
    )
    seed: int | None = Field(
        default=None,
        title="Seed",
        description="Seed of a mock source's noise; unset = the capture's seed (else 0).",
        ge=0,
        le=2**31 - 1,
    )
    start_frame: int = Field(
        0,
        title="Start frame",
        description="Scene frame of a mock source's first held frame (walk sampled at the replay's rate).",
        ge=0,
    )
    realtime: bool = Field(
        default=True,
        title="Real-time pacing",
        description="Hand frame k over at its trigger time; false serves them as fast as they are asked for.",
    )
    trigger_epoch_ns: int | None = Field(
        default=None,
        title="Trigger epoch (monotonic ns)",
        description="time.monotonic_ns() of trigger 0, shared by cameras in different processes; unset = the "
        "capture's epoch, else when the first camera of this rate opens here.",
        ge=0,
    )


CameraConfigModel = MockCameraConfig | OpenCVCameraConfig | AravisCameraConfig | ReplayCameraConfig
CameraOptions = Annotated[CameraConfigModel, Field(discriminator="kind")]
"""The options of any camera backend; `kind` is the camera URL's scheme."""
CAMERA_OPTIONS: dict[str, type[CameraConfigModel]] = {
    "mock": MockCameraConfig,
    "v4l2": OpenCVCameraConfig,
    "file": OpenCVCameraConfig,
    "aravis": AravisCameraConfig,
    "replay": ReplayCameraConfig,
}
"""URL scheme → its options class (`drivers.registry.BACKENDS` holds the same pairs; a test keeps them equal)."""

_SETTING_FIELDS: dict[str, dict[str, tuple[type[BaseModel], str, str]]] = {
    "mock": {"exposure_us": (MockCameraConfig, "exposure_us", "µs"), "gain_db": (MockCameraConfig, "gain_db", "dB")},
    "v4l2": {
        "exposure_us": (OpenCVCameraConfig, "exposure_us", "µs"),
        "gain_db": (OpenCVCameraConfig, "gain", "driver units"),  # V4L2 gain has no dB
    },
    "file": {},  # a video file has neither exposure nor gain
    "replay": {},  # frames held in memory: neither
    "aravis": {
        "exposure_us": (AravisCameraConfig, "exposure_us", "µs"),
        "gain_db": (AravisCameraConfig, "gain_db", "dB"),
        "fps_hz": (AravisCameraConfig, "fps", "Hz"),  # free-running only: triggered, the trigger's (read-only)
    },
}  # fmt: skip


def _field_range(cls: type[BaseModel], name: str, unit: str) -> SettingRange:
    low, high, exclusive = float("-inf"), float("inf"), False
    for bound in cls.model_fields[name].metadata:
        if getattr(bound, "ge", None) is not None:
            low = float(bound.ge)
        if getattr(bound, "gt", None) is not None:
            low, exclusive = float(bound.gt), True
        if getattr(bound, "le", None) is not None:
            high = float(bound.le)
    return SettingRange(low, high, unit, exclusive)


def camera_setting_ranges(scheme: str) -> dict[str, SettingRange]:
    """The bounds backend `scheme`'s options put on `drivers.base.CAMERA_SETTINGS` (unknown scheme: none)."""
    return {k: _field_range(*spec) for k, spec in _SETTING_FIELDS.get(scheme, {}).items()}


def all_camera_setting_ranges() -> dict[str, SettingRange]:
    """The union of every backend's `camera_setting_ranges` per setting (the API schema's static bounds)."""
    out: dict[str, SettingRange] = {}
    for scheme in _SETTING_FIELDS:
        for name, r in camera_setting_ranges(scheme).items():
            old = out.get(name)
            if old is None:
                out[name] = r
                continue
            low, exclusive = min((old.min, old.min_exclusive), (r.min, r.min_exclusive))
            unit = old.unit if old.unit == r.unit else "per camera"
            out[name] = SettingRange(low, max(old.max, r.max), unit, exclusive)
    return out


class TriggerBoxConfig(_DriverConfig):
    """The serial sync box (docs/trigger-protocol.md), opened with `serial.serial_for_url`."""

    kind: Literal["serial"] = Field(
        default="serial", title="Backend", description="Trigger backend discriminator."
    )
    url: str = Field(
        title="Port URL",
        description="Anything `serial.serial_for_url` opens: /dev/mvcap/trigger, /dev/ttyACM0, loop://, "
        "rfc2217://host:port.",
        min_length=1,
    )
    rate_hz: float = Field(
        default=240.0,
        title="Trigger rate",
        description="Pulse rate the box is started at (Hz).",
        gt=0,
        le=2000,
    )
    baudrate: int = Field(
        default=115200,
        title="Baud rate",
        description="Serial speed (USB CDC ignores it).",
        ge=1200,
        le=4_000_000,
    )
    queue_size: int = Field(
        default=1024,
        title="Pulse queue",
        description="Pulses kept for the reader; the oldest are dropped and counted.",
        ge=2,
        le=1_000_000,
    )
    command_timeout_s: float = Field(
        default=1.0,
        title="Command timeout",
        description="Time to wait for a reply to a command (s).",
        gt=0,
        le=30,
    )
    reconnect_initial_s: float = Field(
        default=0.1,
        title="First reconnect delay",
        description="Delay before the first reconnect attempt (s).",
        gt=0,
        le=10,
    )
    reconnect_max_s: float = Field(
        default=5.0,
        title="Max reconnect delay",
        description="Backoff doubles up to this delay (s).",
        gt=0,
        le=300,
    )
    stale_after_s: float = Field(
        default=0.5,
        title="Pulse timeout",
        description="A running box with no pulse for this long is reported as not synchronised (s).",
        gt=0,
        le=60,
    )
    exclusive: bool = Field(
        default=True, title="Exclusive", description="Lock the port so no other program opens it."
    )


class FreeRunTriggerConfig(_DriverConfig):
    """No trigger box: cameras free-run and frames are matched by host time (not hardware-synchronised)."""

    kind: Literal["free-run"] = Field(
        default="free-run", title="Backend", description="Trigger backend discriminator."
    )
    rate_hz: float = Field(
        default=240.0, title="Frame-set rate", description="Software tick rate (Hz).", gt=0, le=2000
    )


_C = TypeVar("_C", bound=BaseModel)


def validate_options(cls: type[_C], device: str, options: dict[str, Any]) -> _C:
    """Build `cls(**options)`, or raise `ConfigError` naming the device and every bad field."""
    try:
        return cls.model_validate(options)
    except ValidationError as err:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in e['loc']) or '(top level)'}: {e['msg']}" for e in err.errors()
        )
        raise ConfigError(
            f"{device}: bad {cls.__name__} settings: {problems}; fix them in the config file"
        ) from err


def with_capture_context(options: _C, device: str, context: CaptureContext) -> _C:
    """`with_context` for the software-triggered cameras: rate, scene, seed and trigger epoch of the capture."""
    return with_context(
        options,
        device,
        {
            "fps": context.fps_hz,
            "scene": context.scene,
            "seed": context.seed,
            "trigger_epoch_ns": context.trigger_epoch_ns,
        },
    )


def with_context(options: _C, device: str, fallbacks: Mapping[str, Any]) -> _C:
    """`options` with every field that is None (unset: "the capture's") taken from `fallbacks`, validated.

    This is how a backend takes what it needs from the `CaptureContext`: a value the config file sets wins, and
    None fallbacks are skipped.
    """
    unset = {k: v for k, v in fallbacks.items() if v is not None and getattr(options, k) is None}
    if not unset:
        return options
    return validate_options(type(options), device, {**options.model_dump(exclude_unset=True), **unset})
