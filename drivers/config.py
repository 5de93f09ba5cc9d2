"""Validated settings of every camera and trigger-box backend in `drivers` (pydantic v2).

Responsible for: one config class per backend (`V4L2CameraConfig`, `AravisCameraConfig`, `TriggerBoxConfig`,
`FreeRunTriggerConfig`), each with `extra="forbid"`, a `kind` discriminator and a description and bounds on
every field, plus `validate_options()` that turns a pydantic failure into a `ConfigError` naming the device and
the field. These classes import nothing heavy (no cv2, no gi), so the appliance can validate a TOML file on a
machine without the camera libraries.
NOT responsible for: reading TOML files, `schema_version`, or the appliance's own sections (that is
`appliance.config`, which puts these classes into its discriminated unions); the mock camera's config
(`drivers.mock`).
"""

from __future__ import annotations

from typing import Any, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from mvcap.errors import ConfigError


class _DriverConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class V4L2CameraConfig(_DriverConfig):
    """A camera read through OpenCV's videoio: a V4L2 device (`v4l2:///dev/...`) or a video file (`file://`)."""

    kind: Literal["v4l2"] = Field(
        default="v4l2", title="Backend", description="Camera backend discriminator."
    )
    url: str = Field(
        title="Device URL",
        description="`v4l2:///dev/v4l/by-id/...` (or /dev/mvcap/cam-a from the udev rule), or "
        "`file:///path/video.avi` to play a recording through the same code path.",
        min_length=8,
    )
    camera_id: int = Field(
        default=0, title="Camera id", description="Index of this camera in the rig.", ge=0, le=255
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
        description="Requested frame rate (Hz); for files, the playback rate.",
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
    """A GenICam camera (GigE Vision / USB3 Vision) through Aravis: `aravis://<device-id>`."""

    kind: Literal["aravis"] = Field(
        default="aravis", title="Backend", description="Camera backend discriminator."
    )
    url: str = Field(
        title="Device URL",
        description="`aravis://<device-id>` as `mvcap list-devices` prints it (vendor-model-serial, an IP "
        "address, or `Fake_1` for Aravis's built-in fake camera). Percent-encode spaces.",
        min_length=10,
    )
    camera_id: int = Field(
        default=0, title="Camera id", description="Index of this camera in the rig.", ge=0, le=255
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
        description="AcquisitionFrameRate (Hz) in free-run mode.",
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
