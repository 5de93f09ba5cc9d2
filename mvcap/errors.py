"""The one exception tree of mvcap.

Every error mixes in the builtin it behaves like, so callers may catch either (`DeviceTimeoutError` is also a
`TimeoutError`). Messages name the thing (device, file, field) and say what to do.
"""

from __future__ import annotations

from pathlib import Path


class MvcapError(Exception):
    """Base of every error mvcap raises on purpose. The CLI prints these without a traceback."""


class ConfigError(MvcapError, ValueError):
    """A configuration or command-line value is wrong."""


class DataFileError(MvcapError, ValueError):
    """A file cannot be read or has the wrong content. `path` names it."""

    def __init__(self, path: str | Path, problem: str) -> None:
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class GeometryError(MvcapError, ValueError):
    """A camera or rig is inconsistent (bad shapes, non-rotation R, unknown camera name)."""


class DriverError(MvcapError, RuntimeError):
    """A device failed. `device` names it."""

    def __init__(self, device: str, problem: str) -> None:
        self.device = device
        self.problem = problem
        super().__init__(f"{device}: {problem}")


class DeviceNotFoundError(DriverError, LookupError):
    """The device URL names nothing that can be opened."""


class DeviceTimeoutError(DriverError, TimeoutError):
    """The device did not answer in time."""


class CalibrationError(MvcapError, RuntimeError):
    """A calibration cannot be solved from the data given; the message says what to capture more of."""


class RecordingError(MvcapError, RuntimeError):
    """A recording cannot be written or read."""


class NotFoundError(MvcapError, LookupError):
    """The thing asked for (camera, take, fused frame) does not exist (HTTP 404)."""


class ConflictError(MvcapError):
    """The request does not fit the current state: a take is already running, ... (HTTP 409)."""


class SettingRangeError(ConfigError):
    """A camera setting outside the range the camera reports, or not a number (HTTP 422)."""
