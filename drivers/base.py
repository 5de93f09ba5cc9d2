"""The hardware kinds mvcap drives, as Protocols: a camera and a trigger box.

Responsible for: the contract every backend module meets (`drivers.mock`, `drivers.v4l2`, `drivers.aravis`,
`drivers.trigger`), and opening a device from its URL through a scheme registry with lazy imports.
NOT responsible for: threads, queues, reconnection policy or frame-set assembly (that is `appliance.capture`).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable
from urllib.parse import urlsplit

from mvcap.errors import ConfigError, DeviceNotFoundError
from mvcap.messages import Frame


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


@runtime_checkable
class CameraDevice(Protocol):
    """A camera backend. `grab()` blocks for the next frame (or raises `DeviceTimeoutError`).

    Every returned `Frame` carries `t_host_ns = time.monotonic_ns()` taken right after the grab and the
    driver's own sequence. `close()` is idempotent.
    """

    @property
    def info(self) -> CameraInfo: ...

    def grab(self, timeout_s: float = 1.0) -> Frame: ...

    def apply_settings(self, settings: dict[str, Any]) -> dict[str, Any]:
        """Apply exposure_us, gain_db, fps, trigger_mode, ...; return what the device now reports."""
        ...

    def close(self) -> None: ...


@dataclass(frozen=True)
class TriggerPulse:
    """One hardware trigger pulse as reported by the box: its sequence and the box's timestamp."""

    seq: int
    t_box_us: int
    t_host_ns: int


@runtime_checkable
class TriggerBox(Protocol):
    """A serial sync box that triggers every camera and reports each pulse."""

    def start(self, rate_hz: float) -> None: ...

    def stop(self) -> None: ...

    def read_pulse(self, timeout_s: float = 1.0) -> TriggerPulse | None: ...

    def status(self) -> dict[str, Any]: ...

    def close(self) -> None: ...


CameraOpener = Callable[[str, dict[str, Any]], CameraDevice]
"""opener(url, options) -> an open camera. Options are the backend's validated config fields."""

# scheme -> "module:function"; modules import their heavy libraries (gi, cv2 backends) only when opened.
_CAMERA_SCHEMES: dict[str, str] = {
    "mock": "drivers.mock:open_camera",
    "v4l2": "drivers.v4l2:open_camera",
    "aravis": "drivers.aravis:open_camera",
    "file": "drivers.v4l2:open_camera",
}


def camera_schemes() -> list[str]:
    return sorted(_CAMERA_SCHEMES)


def open_camera(url: str, options: dict[str, Any] | None = None) -> CameraDevice:
    """Open a camera by URL: `mock://paper/0`, `v4l2:///dev/v4l/by-id/...`, `aravis://<device-id>`."""
    scheme = urlsplit(url).scheme
    if not scheme:
        raise ConfigError(f"camera URL {url!r} has no scheme; use one of {', '.join(camera_schemes())}://")
    target = _CAMERA_SCHEMES.get(scheme)
    if target is None:
        raise ConfigError(
            f"camera URL {url!r}: unknown scheme {scheme!r}; known: {', '.join(camera_schemes())}"
        )
    module_name, func_name = target.split(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise DeviceNotFoundError(url, f"backend {scheme!r} is not available here ({err})") from err
    opener: CameraOpener = getattr(module, func_name)
    return opener(url, dict(options or {}))


def open_trigger_box(url: str | None, options: dict[str, Any] | None = None) -> TriggerBox:
    """Open the trigger box at a serial URL (`/dev/mvcap/trigger`, `loop://`, ...), or free-run if `url` is None.

    See `drivers.trigger` for the `status()` keys (`synchronised` is False in free-run).
    """
    from drivers.trigger import open_trigger

    return open_trigger(url, options)
