"""Capture control for the API: start and stop the cameras, list them, change their settings, their previews.

Owns `CaptureService` and its frozen snapshots `CameraStatus` and `CaptureStatus`. Capture and take
transitions share one lock (given by the composition root), so a take cannot start while capture stops.
Other services may veto a stop (`add_stop_guard`: the take service does while a take records). Camera settings
are checked here, and only here, against the ranges the camera reports (`drivers.base.check_settings`; before a
camera first opens, its backend's option bounds), whether capture runs or not, so a value is never stored that
the camera would refuse; a value the device refuses anyway is rolled back by its capture thread. NOT here: the
capture threads or nodes (`appliance.capture`, `appliance.nodes`), which architecture runs them
(`appliance.compose` decides from the config), JPEG encoding (the capture system does it), HTTP (`web`).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from appliance.capture import DETECTION_SETTINGS, Capture
from appliance.pipeline import Pipeline
from appliance.tracking_setup import ActiveSetup
from drivers.base import SettingRange, check_settings
from drivers.config import camera_setting_ranges
from mvcap.errors import ConfigError, ConflictError, DriverError, MvcapError, NotFoundError, SettingRangeError

log = logging.getLogger(__name__)

SettingValue = float | int | str | bool | None
"""One camera setting's value as the driver reports it (exposure_us, gain_db, ...)."""

StopGuard = Callable[[], str | None]
"""stop_guard() -> why capture must not stop now (the message of the 409), or None."""


@dataclass(frozen=True)
class CameraStatus:
    """One camera and its health."""

    id: int
    name: str
    url: str
    connected: bool
    fps_hz: float
    frames: int
    drops: int
    reconnects: int
    failures: int
    last_error: str | None
    model: str | None
    image_size: tuple[int, int]
    settings: Mapping[str, SettingValue]
    setting_ranges: Mapping[str, SettingRange]


@dataclass(frozen=True)
class CaptureStatus:
    """Frame-set assembly figures and the capture architecture."""

    running: bool
    target_fps_hz: float
    sets: int
    complete_sets: int
    incomplete_sets: int
    dropped_sets: int
    late_frames: int
    duplicate_frames: int
    last_spread_ms: float
    workers: str
    detect_dropped_frames: int
    node_restarts: int


def _settings(raw: Mapping[str, Any]) -> dict[str, SettingValue]:
    """The settings a driver reports, each a scalar (anything else as its text, so nothing is hidden)."""
    return {
        str(k): v if v is None or isinstance(v, float | int | str | bool) else str(v) for k, v in raw.items()
    }


class CaptureService:
    """Start/stop capture, the cameras' health and settings, their latest image. Thread-safe."""

    def __init__(
        self,
        capture: Capture,
        pipeline: Pipeline,
        setup: ActiveSetup,
        workers: str,
        lock: threading.RLock,
        settings_file: Path | None = None,
    ) -> None:
        self._settings_file = settings_file
        self._capture = capture
        self._pipeline = pipeline
        self._setup = setup
        self._workers = workers
        self._lock = lock
        self._stop_guards: list[StopGuard] = []

    def add_stop_guard(self, guard: StopGuard) -> None:
        """`guard()` returning a message makes `stop_capture` refuse with that message (409)."""
        self._stop_guards.append(guard)

    # -- state -------------------------------------------------------------------------------------------
    @property
    def running(self) -> bool:
        return self._capture.running

    @property
    def fps_hz(self) -> float:
        """The configured camera frame rate, Hz."""
        return self._capture.fps_hz

    @property
    def camera_urls(self) -> tuple[str, ...]:
        return tuple(s.url for s in self._capture.specs)

    def wait_first_attempts(self, timeout_s: float) -> bool:
        """Wait until every camera tried to open once (READY=1 is sent after this)."""
        return self._capture.wait_first_attempts(timeout_s)

    def detect_busy_ns(self) -> tuple[int, ...]:
        """Per capture node, the time its detection spent detecting so far (the status's busy shares)."""
        return self._capture.detect_busy_ns

    def connected_count(self) -> int:
        return sum(self._capture.metrics(i).connected for i in range(len(self._capture.specs)))

    def status(self) -> CaptureStatus:
        a = self._capture.assembler.metrics
        return CaptureStatus(
            running=self._capture.running,
            target_fps_hz=self._capture.fps_hz,
            sets=a.sets,
            complete_sets=a.complete,
            incomplete_sets=a.incomplete,
            dropped_sets=a.dropped,
            late_frames=a.late_frames,
            duplicate_frames=a.duplicate_frames,
            last_spread_ms=round(a.last_spread_ns / 1e6, 3),
            workers=self._workers,
            detect_dropped_frames=self._capture.detect_dropped,
            node_restarts=self._capture.node_restarts,
        )

    # -- start / stop ------------------------------------------------------------------------------------
    def start(self) -> CaptureStatus:
        with self._lock:
            if not self._capture.running:
                self._pipeline.reset()
                self._capture.start()
                log.info(
                    "capture started: %d cameras at %.0f Hz", len(self._capture.specs), self._capture.fps_hz
                )
            return self.status()

    def stop(self) -> CaptureStatus:
        """Stop the cameras (the pipeline idles); refused while a guard objects (a take is recording)."""
        with self._lock:
            for guard in self._stop_guards:
                reason = guard()
                if reason is not None:
                    raise ConflictError(reason)
            self._capture.stop()
            self._pipeline.idle()
            return self.status()

    def shutdown(self) -> None:
        """Stop the cameras whatever the guards say (the appliance is closing)."""
        self._capture.stop()

    # -- cameras -----------------------------------------------------------------------------------------
    def _index(self, camera_id: int) -> int:
        n = len(self._capture.specs)
        if not 0 <= camera_id < n:
            raise NotFoundError(f"no camera {camera_id}; cameras are 0..{n - 1}")
        return camera_id

    def _camera(self, i: int) -> CameraStatus:
        m = self._capture.metrics(i)
        cam = self._setup.current.rig.cameras[i]
        info = m.info
        w, h = info.image_size if info else cam.image_size
        return CameraStatus(
            id=i,
            name=cam.name,
            url=self._capture.specs[i].url,
            connected=m.connected,
            fps_hz=round(m.fps_hz, 2),
            frames=m.frames,
            drops=m.drops,
            reconnects=m.reconnects,
            failures=m.failures,
            last_error=m.last_error,
            model=info.model if info else None,
            image_size=(int(w), int(h)),
            settings=_settings(self._capture.settings(i)),
            setting_ranges=self.setting_ranges(i),
        )

    def setting_ranges(self, i: int) -> dict[str, SettingRange]:
        """What camera `i` accepts: as it reported when it last opened, else its backend's option bounds; and the
        detection threshold, which every camera takes (detection is ours: `appliance.capture.DETECTION_SETTINGS`)."""
        reported = self._capture.metrics(i).setting_ranges
        if reported is None:
            reported = camera_setting_ranges(self._capture.specs[i].url.partition("://")[0])
        return dict(reported) | DETECTION_SETTINGS

    def cameras(self) -> tuple[CameraStatus, ...]:
        return tuple(self._camera(i) for i in range(len(self._capture.specs)))

    def camera(self, camera_id: int) -> CameraStatus:
        return self._camera(self._index(camera_id))

    def update_camera(
        self, camera_id: int, settings: Mapping[str, SettingValue], persist: bool = False
    ) -> CameraStatus:
        """Check the settings given (None = leave as is) against the camera's ranges, then store and apply them;
        with `persist` also save them to the state folder (`appliance.camera_state`), applied at the next start.

        400 if none is given, 422 (`SettingRangeError`, naming the field and the range) if one is outside, 409
        if the camera is slow, 503 if the device refuses them (they are rolled back; the camera keeps running).
        """
        i = self._index(camera_id)
        clean = {k: v for k, v in settings.items() if v is not None}
        if not clean:
            raise ConfigError('no settings given; send e.g. {"exposure_us": 500}')
        url = self._capture.specs[i].url
        problems = check_settings(f"camera {camera_id} ({url})", self.setting_ranges(i), clean)
        if problems:
            raise SettingRangeError("; ".join(problems))
        try:
            self._capture.apply_settings(i, clean)
        except TimeoutError as err:
            raise ConflictError(f"camera {camera_id} did not apply the settings in time; try again") from err
        except MvcapError as err:
            raise DriverError(
                url, f"the camera refused {clean} ({err}); its previous settings were restored"
            ) from err
        if persist:
            if self._settings_file is None:
                raise ConfigError(
                    "camera settings: no state folder to keep them in; set recording.state_folder"
                )
            from appliance.camera_state import save_settings

            save_settings(self._settings_file, i, url, clean)
        return self._camera(i)

    def camera_jpeg(self, camera_id: int, quality: int = 80) -> bytes:
        """The camera's latest frame as JPEG (encoded by the capture system or its node, never in web)."""
        i = self._index(camera_id)
        data = self._capture.jpeg(i, quality)
        if data is None:
            raise NotFoundError(
                f"camera {camera_id} has no frame yet (capture running: {self._capture.running})"
            )
        return data
