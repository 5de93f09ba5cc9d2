"""Opening devices by URL: one scheme table for the cameras and the trigger box, with lazy imports (pyserial style).

Responsible for: the scheme table (`BACKENDS`: scheme → the backend's opener as "module:function", its options
class and, for cameras, its `SyncSource`); `open_camera(url, options, context)`, which validates the options
with the scheme's class (naming the URL and the field) and calls the backend; `open_trigger_box(url, options)`
(serial URLs go to `serial.serial_for_url`, no URL = free-run); `camera_sync_source(url)`; and
`list_devices()`, every backend's devices with the URL to put in a config. Backend modules are imported only
when a device of theirs is opened or listed, so a missing library (gi, a cv2 backend) only disables its scheme.
NOT responsible for: the contracts (`drivers.base`), the option fields (`drivers.config`), the devices themselves
(one module per backend).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal, cast
from urllib.parse import urlsplit

from pydantic import BaseModel

from drivers.base import CameraDevice, CaptureContext, SyncSource, TriggerBox
from drivers.config import (
    AravisCameraConfig,
    FreeRunTriggerConfig,
    MockCameraConfig,
    OpenCVCameraConfig,
    ReplayCameraConfig,
    TriggerBoxConfig,
    validate_options,
)
from mvcap.errors import ConfigError, DeviceNotFoundError, MvcapError


@dataclass(frozen=True)
class Backend:
    """One row of the scheme table."""

    scheme: str
    kind: Literal["camera", "trigger"]
    target: str  # "module:function", imported when first used
    options: type[BaseModel]
    title: str
    sync_source: SyncSource = "none"  # cameras only: how its cameras are kept in step (`drivers.base`)


FREE_RUN = "free-run"
"""The trigger "scheme" of no box at all (also spelt as no URL, "" or "none")."""
SERIAL_PATH = "serial"
"""The trigger "scheme" of a plain device path (/dev/ttyACM0, /dev/mvcap/trigger, COM3)."""

_SERIAL = "drivers.trigger:open_serial"
BACKENDS: dict[str, Backend] = {
    b.scheme: b
    for b in (
        Backend("mock", "camera", "drivers.mock:open_camera", MockCameraConfig, "mock camera",
                "software-schedule"),
        Backend("v4l2", "camera", "drivers.opencv:open_camera", OpenCVCameraConfig, "V4L2 camera (OpenCV)",
                "trigger-input"),
        Backend("file", "camera", "drivers.opencv:open_camera", OpenCVCameraConfig, "video file (OpenCV)"),
        Backend("aravis", "camera", "drivers.aravis:open_camera", AravisCameraConfig, "GenICam camera (Aravis)",
                "trigger-input"),
        Backend("replay", "camera", "drivers.replay:open_camera", ReplayCameraConfig,
                "replay camera (frames held in memory)", "software-schedule"),
        Backend(FREE_RUN, "trigger", "drivers.trigger:open_free_run", FreeRunTriggerConfig, "no trigger box"),
        Backend(SERIAL_PATH, "trigger", _SERIAL, TriggerBoxConfig, "trigger box on a serial port"),
        Backend("emulator", "trigger", "drivers.trigger_emulator:open_emulated", TriggerBoxConfig,
                "software trigger emulator on a pty (no hardware sync)"),
        # pyserial's own URL handlers (serial.urlhandler), all through `serial.serial_for_url`
        *(
            Backend(s, "trigger", _SERIAL, TriggerBoxConfig, f"trigger box on pyserial {s}://")
            for s in ("loop", "socket", "rfc2217", "spy", "hwgrep", "alt", "cp2110")
        ),
    )
}  # fmt: skip


def camera_schemes() -> list[str]:
    return sorted(s for s, b in BACKENDS.items() if b.kind == "camera")


def _load(backend: Backend, url: str) -> Callable[..., Any]:
    module_name, func_name = backend.target.split(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise DeviceNotFoundError(url, f"backend {backend.scheme!r} is not available here ({err})") from err
    return cast(Callable[..., Any], getattr(module, func_name))


def camera_backend(url: str) -> Backend:
    """The table row of a camera URL, or `ConfigError` saying which schemes there are."""
    scheme = urlsplit(url).scheme
    known = ", ".join(f"{s}://" for s in camera_schemes())
    if not scheme:
        raise ConfigError(f"camera URL {url!r} has no scheme; use one of {known}")
    backend = BACKENDS.get(scheme)
    if backend is None or backend.kind != "camera":
        raise ConfigError(f"camera URL {url!r}: unknown scheme {scheme!r}; known: {known}")
    return backend


def camera_sync_source(url: str) -> SyncSource:
    """How the camera at `url` is kept in step with the others (without opening it)."""
    return camera_backend(url).sync_source


def open_camera(
    url: str, options: Mapping[str, Any] | BaseModel | None = None, context: CaptureContext | None = None
) -> CameraDevice:
    """Open a camera by URL: `mock://paper/0`, `v4l2:///dev/v4l/by-id/...`, `file:///x.avi`, `aravis://<id>`.

    `options` are the backend's options (`drivers.config`), as a mapping or an already validated model;
    `context` is the capture the camera joins (frame rate, index, scene, seed, trigger epoch).
    """
    backend = camera_backend(url)
    if isinstance(options, BaseModel):
        if not isinstance(options, backend.options):
            raise ConfigError(
                f"camera URL {url!r}: options are {type(options).__name__}, not {backend.options.__name__}"
            )
        model = options
    else:
        model = validate_options(backend.options, url, {**(options or {}), "kind": backend.scheme})
    opener = _load(backend, url)
    return cast(CameraDevice, opener(url, model, context or CaptureContext()))


def trigger_backend(url: str | None) -> Backend:
    """The table row of a trigger URL: free-run for None/""/"none"/"free-run", serial for a device path."""
    if url is None or url in ("", "none", FREE_RUN):
        return BACKENDS[FREE_RUN]
    if url == "emulator":  # the short spelling the config has always taken
        return BACKENDS["emulator"]
    scheme = urlsplit(url).scheme
    if len(scheme) <= 1:  # a device path (a drive letter parses as a one-letter scheme)
        return BACKENDS[SERIAL_PATH]
    backend = BACKENDS.get(scheme)
    if backend is None or backend.kind != "trigger":
        known = ", ".join(
            f"{s}://" for s, b in BACKENDS.items() if b.kind == "trigger" and s not in (SERIAL_PATH, FREE_RUN)
        )
        raise ConfigError(
            f"trigger URL {url!r}: unknown scheme {scheme!r}; give a serial device path or one of {known}"
        )
    return backend


def open_trigger_box(url: str | None, options: Mapping[str, Any] | None = None) -> TriggerBox:
    """Open the trigger box at a serial URL (`/dev/mvcap/trigger`, `loop://`, ...), or free-run if `url` is None.

    See `drivers.trigger` for the `status()` keys (`synchronised` is False in free-run).
    """
    backend = trigger_backend(url)
    opener = _load(backend, url or FREE_RUN)
    return cast(TriggerBox, opener(url, dict(options or {})))


# ---- listing ---------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DeviceListing:
    """One backend's devices as `mvcap list-devices` shows them; `reason` says why it is unavailable or empty."""

    title: str
    available: bool
    reason: str = ""
    devices: list[dict[str, str]] = field(default_factory=list)


_LISTERS: dict[str, tuple[str, str]] = {
    "v4l2": ("V4L2 cameras", "drivers.opencv:list_v4l2_cameras"),
    "aravis": ("Aravis (GenICam) cameras", "drivers.aravis:list_aravis_devices"),
    "serial": ("Serial ports (trigger box)", "drivers.trigger:list_serial_ports"),
    "mock": ("Mock cameras", "drivers.mock:list_mock_cameras"),
}


def list_devices(enable_fake: bool = False) -> dict[str, DeviceListing]:
    """Every backend's devices (each a dict with at least `url`); a backend that fails says why, never raises.

    `enable_fake` also lists Aravis's in-process fake camera (`aravis://Fake_1`).
    """
    out: dict[str, DeviceListing] = {}
    for name, (title, target) in _LISTERS.items():
        module_name, func_name = target.split(":")
        try:
            lister = getattr(importlib.import_module(module_name), func_name)
            devices = lister(enable_fake=enable_fake) if name == "aravis" else lister()
        except (MvcapError, ImportError, OSError) as err:
            out[name] = DeviceListing(title, available=False, reason=str(err))
            continue
        out[name] = DeviceListing(title, available=True, devices=list(devices))
    v4l2 = out["v4l2"]
    if v4l2.available and not v4l2.devices:
        out["v4l2"] = DeviceListing(
            v4l2.title, True, "no /dev/video* nodes (no camera plugged in, or the kernel has no V4L2)"
        )
    return out
