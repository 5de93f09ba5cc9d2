"""The contracts of the hardware mvcap drives: a camera and a trigger box, and the types they share.

Responsible for: the `CameraDevice` and `TriggerBox` Protocols every backend meets (`drivers.mock`,
`drivers.opencv`, `drivers.aravis`, `drivers.trigger`), what they exchange (`CameraInfo`, `TriggerPulse`), what a
camera is told about the capture it joins (`CaptureContext`), how a backend keeps its cameras in step
(`SyncSource`), the ranges a camera reports for its numeric settings (`SettingRange`, `check_settings`), and the
signature of an opener (`CameraOpener`). Imports no other module of `drivers`.
NOT responsible for: opening devices by URL (`drivers.registry`), option models (`drivers.config`), threads,
queues, reconnection policy or frame-set assembly (`appliance.capture`).
"""

from __future__ import annotations

from collections.abc import Collection, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal, Protocol, runtime_checkable

if TYPE_CHECKING:  # numpy stays out of `drivers.config`, which imports this module
    from mvcap.messages import Frame

SyncSource = Literal["trigger-input", "software-schedule", "none"]
"""How a backend's cameras expose in step with each other:

- "trigger-input": on the trigger box's pulse when the camera's trigger mode is on (V4L2, Aravis); else free-run.
- "software-schedule": on one schedule of the host's monotonic clock shared by every camera of the capture (the
  mock); simultaneous by construction, but not hardware-synchronised.
- "none": at the source's own pace (a video file).
"""


def unsynchronised_reason(sources: Collection[SyncSource]) -> str:
    """Why cameras with these sync sources and no trigger box are not hardware-synchronised (for the status)."""
    if sources and all(s == "software-schedule" for s in sources):
        return "mock cameras on a shared software schedule: not hardware-synchronised"
    return "no trigger box configured: free-run, frames matched by host time, not hardware-synchronised"


@dataclass(frozen=True)
class CaptureContext:
    """What the appliance knows about the capture a camera joins. Each backend takes what it needs.

    An option the camera's config sets explicitly wins over the context.
    """

    camera_index: int = 0
    """Position of the camera in the config and the rig; `Frame.camera_id` of backends without their own."""
    fps_hz: float | None = None
    """The capture's frame rate; None = the backend's default."""
    scene: str | None = None
    """What a simulated camera films (`mvcap.world.get_scene` spec); None = the backend's default."""
    seed: int | None = None
    """Seed of a simulated camera's noise; None = the backend's default."""
    trigger_epoch_ns: int | None = None
    """`time.monotonic_ns()` of trigger 0, shared by every camera of the capture (also across processes), for
    backends that keep their own trigger schedule; None = the backend starts one."""


@dataclass(frozen=True)
class CameraInfo:
    """What a camera says about itself once open."""

    url: str
    model: str
    serial: str
    image_size: tuple[int, int]  # (width, height) px
    pixel_format: str = "Mono8"
    hardware_trigger: bool = False
    hardware_timestamps: bool = False
    settings: dict[str, Any] = field(default_factory=dict)


CAMERA_SETTINGS = ("exposure_us", "gain_db", "fps_hz")
"""The numeric camera settings the appliance changes while it runs (the API's PATCH /cameras/{id}). `fps_hz` only
where the camera free-runs at its own rate; a triggered one reports it `read_only`."""


@dataclass(frozen=True)
class SettingRange:
    """The values a camera accepts for one numeric setting: `min`..`max`, `max` included, `min` unless
    `min_exclusive`. `unit` is how the value is counted (µs, dB, or the driver's own units). `read_only`: why the
    camera takes no value for it (e.g. the frame rate of a triggered camera: set by the trigger); `min` = `max` =
    the value in force."""

    min: float
    max: float
    unit: str
    min_exclusive: bool = False
    read_only: str | None = None

    def describe(self) -> str:
        low = f"more than {self.min:g}" if self.min_exclusive else f"{self.min:g}"
        return f"{low} to {self.max:g} {self.unit}".rstrip()

    def contains(self, value: float) -> bool:
        above = value > self.min if self.min_exclusive else value >= self.min
        return above and value <= self.max


def trigger_set_rate(fps_hz: float, reason: str) -> SettingRange:
    """The `fps_hz` entry of a camera whose frames come at a trigger's rate, not its own: read-only, with why."""
    return SettingRange(fps_hz, fps_hz, "Hz", read_only=f"set by the trigger: {reason}")


def check_settings(
    device: str, ranges: Mapping[str, SettingRange], settings: Mapping[str, object]
) -> list[str]:
    """What is wrong with `settings` for a camera reporting `ranges`: one line per bad setting naming the field and
    the range (a setting the camera has no range for, a non-number, a bool, or a value outside). Empty = all good.
    """
    problems = []
    for name, value in settings.items():
        r = ranges.get(name)
        if r is None:
            known = ", ".join(sorted(k for k, v in ranges.items() if v.read_only is None)) or "none"
            problems.append(f"{name}: {device} has no adjustable {name} (adjustable: {known})")
        elif r.read_only is not None:
            problems.append(f"{name}: read-only on {device}: {r.read_only}")
        elif isinstance(value, bool) or not isinstance(value, int | float):
            problems.append(f"{name}: must be a number ({r.describe()}), not {type(value).__name__}")
        elif not r.contains(float(value)):
            problems.append(f"{name}: {value:g} is out of range; {device} accepts {r.describe()}")
    return problems


@runtime_checkable
class CameraDevice(Protocol):
    """A camera backend. `grab()` blocks for the next frame (or raises `DeviceTimeoutError`).

    Every returned `Frame` carries `t_host_ns = time.monotonic_ns()` taken right after the grab and the
    driver's own sequence. `close()` is idempotent.
    """

    @property
    def info(self) -> CameraInfo: ...

    @property
    def setting_ranges(self) -> Mapping[str, SettingRange]:
        """The `CAMERA_SETTINGS` this camera takes in `apply_settings` and the range of each, as the device
        reports them (a backend without device limits reports its options' bounds)."""
        ...

    def grab(self, timeout_s: float = 1.0) -> Frame: ...

    def apply_settings(self, settings: dict[str, Any]) -> dict[str, Any]:
        """Apply exposure_us, gain_db, fps, trigger_mode, ...; return what the device now reports."""
        ...

    def close(self) -> None: ...


class CameraOpener(Protocol):
    """`opener(url, options, context)` -> an open camera (`drivers.registry.open_camera` is the real one).

    `options` are the backend's config fields (validated by the opener); `context` the capture it joins.
    """

    def __call__(
        self, url: str, options: Mapping[str, Any] | None = None, context: CaptureContext | None = None
    ) -> CameraDevice: ...


@dataclass(frozen=True)
class TriggerPulse:
    """One hardware trigger pulse as reported by the box: its sequence and the box's timestamp."""

    seq: int
    t_box_us: int
    t_host_ns: int


@runtime_checkable
class TriggerBox(Protocol):
    """A serial sync box that triggers every camera and reports each pulse.

    `status()` keys (stable): kind, url, connected, synchronised, reason, running, rate_hz, and the backend's
    counters (see `drivers.trigger`).
    """

    def start(self, rate_hz: float) -> None: ...

    def stop(self) -> None: ...

    def read_pulse(self, timeout_s: float = 1.0) -> TriggerPulse | None: ...

    def status(self) -> dict[str, Any]: ...

    def close(self) -> None: ...
