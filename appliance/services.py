"""The appliance's services: what the REST API, the WebSocket and the CLI call. One `Services` per process.

Owns wiring the parts together from an `AppConfig` (rig, capture threads, the fusion pipeline thread, the
trigger box, the live bus, the recordings folder and the take being recorded), their lifecycle (`start()` opens
the cameras and then tells systemd READY=1; `close()` finalises the take), and answering questions with plain
JSON-safe data (status, cameras, takes, latest markers, JPEG previews). Errors are `MvcapError`s whose type says
what went wrong (`NotFoundError` → 404, `ConflictError` → 409, `DiskFullError` → 507, `ConfigError` → 400).
NOT here: HTTP (`web`), the MCAP layout (`appliance.recording`), the fusion method (`fusion`).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from appliance import sdnotify
from appliance.bus import Bus, Subscription
from appliance.capture import CameraSpec, Capture, CaptureSystem, Detector, Opener
from appliance.config import AppConfig
from appliance.pipeline import Fuser, LiveFrame, Pipeline
from appliance.takes import (
    STATE_RECORDING,
    DiskFullError,
    TakeNotFoundError,
    TakeRecorder,
    TakeStore,
    Writer,
    free_bytes,
)
from drivers.base import TriggerBox
from mvcap import __version__
from mvcap.errors import ConfigError, MvcapError, RecordingError
from mvcap.geometry import Rig

log = logging.getLogger(__name__)

__all__ = ["ConflictError", "DiskFullError", "NotFoundError", "Services", "TakeNotFoundError"]


class NotFoundError(MvcapError, LookupError):
    """The thing asked for (camera, take) does not exist."""


class ConflictError(MvcapError):
    """The request does not fit the current state (a take is already running, ...)."""


WriterFactory = Callable[[Path, dict[str, Any]], Writer]
"""writer_factory(path, take metadata) -> an open RecordingWriter."""


@dataclass(frozen=True)
class World:
    """What the pipeline tracks: the rig, the marker labels and their diameter."""

    rig: Rig
    labels: tuple[str, ...]
    marker_diameter_mm: float


def build_world(config: AppConfig) -> World:
    """The rig (preset or JSON file, placed as the mock cameras place it) and labels (config, else the scene's)."""
    from drivers.mock import rig_for_scene
    from mvcap.world import get_scene

    scene = get_scene(config.scene, config.seed)
    rig = rig_for_scene(config.rig, scene)
    if len(rig.cameras) < len(config.cameras):
        raise ConfigError(
            f"config: cameras: {len(config.cameras)} cameras configured but rig {config.rig!r} has "
            f"{len(rig.cameras)}; remove cameras or use a rig with more"
        )
    n = len(config.cameras)
    if n < len(rig.cameras):  # fewer cameras configured: keep the subsystems among them
        pairs = tuple(p for p in rig.pairs if max(p) < n)
        rig = Rig(rig.cameras[:n], pairs, rig.name, rig.units, rig.up_axis, dict(rig.meta))
    labels = tuple(config.labels) if config.labels else tuple(scene.labels)
    return World(rig, labels, float(scene.marker_diameter_mm))


def default_detector(config: AppConfig, world: World) -> Detector:
    from mvcap.detection import DetectionConfig, detect_blobs

    det_cfg = DetectionConfig(**config.detection.as_kwargs())
    camera_ids = [cam.id for cam in world.rig.cameras]

    def detect(camera_index: int, frame: Any, frame_index: int) -> Any:
        return detect_blobs(frame.image, camera_ids[camera_index], frame_index, frame.t_sensor_ns, det_cfg)

    return detect


def default_tracker(config: AppConfig, world: World) -> Fuser:
    from fusion.tracker import Tracker

    return Tracker(
        world.rig,
        list(world.labels),
        mode=config.fusion.mode,
        rate_hz=config.capture.fps_hz,
        config=dict(config.fusion.options),
        marker_diameter_mm=world.marker_diameter_mm,
    )


def default_writer_factory(world: World) -> WriterFactory:
    def factory(path: Path, meta: dict[str, Any]) -> Writer:
        from appliance.recording import RecordingWriter

        return RecordingWriter(path, world.rig, list(world.labels), world.marker_diameter_mm, meta)

    return factory


def _camera_options(config: AppConfig, index: int, url: str, options: dict[str, Any]) -> dict[str, Any]:
    opts: dict[str, Any] = {"fps": config.capture.fps_hz}
    if url.startswith("mock://"):
        opts.update(scene=config.scene, seed=config.seed)
    else:
        opts["camera_id"] = index
    opts.update(options)
    return opts


class TriggerMonitor:
    """Runs the trigger box (if any) on its own thread (`trigger`) and reports its state."""

    def __init__(self, config: AppConfig) -> None:
        self._config = config
        self._box: TriggerBox | None = None
        self._emulator: Any = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.pulses = 0
        self.error: str | None = None

    def start(self) -> None:
        cfg = self._config.trigger
        if cfg is None:
            return
        from drivers.base import open_trigger_box

        url = cfg.url
        try:
            if url == "emulator":
                from drivers.trigger_emulator import TriggerEmulator

                self._emulator = TriggerEmulator()
                url = self._emulator.start()
            self._box = open_trigger_box(
                url, {"baudrate": cfg.baudrate, "rate_hz": self._config.capture.fps_hz}
            )
            self._box.start(self._config.capture.fps_hz)
        except MvcapError as err:
            self.error = str(err)
            log.warning("trigger box %s: %s; capturing without hardware sync", cfg.url, err)
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="trigger", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        box = self._box
        while box is not None and not self._stop.is_set():
            if box.read_pulse(0.2) is not None:
                self.pulses += 1

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        box, self._box = self._box, None
        if box is not None:
            try:
                box.stop()
            except MvcapError as err:
                log.debug("trigger stop failed: %s", err)
            box.close()
        if self._emulator is not None:
            self._emulator.stop()
            self._emulator = None

    def status(self, all_mock: bool) -> dict[str, Any]:
        if self._box is not None:
            st = dict(self._box.status())
            st.setdefault("synchronised", False)
            if self._emulator is not None and st["synchronised"]:
                st["synchronised"] = False
                st["reason"] = (
                    "software trigger emulator: its pulses reach no camera; not hardware-synchronised"
                )
            return st
        if self._config.trigger is not None:
            reason = (
                f"trigger box {self._config.trigger.url} unavailable: {self.error}; not hardware-synchronised"
            )
        elif all_mock:
            reason = "mock cameras on a shared software schedule: not hardware-synchronised"
        else:
            reason = (
                "no trigger box configured: free-run, frames matched by host time, not hardware-synchronised"
            )
        return {
            "kind": "free-run",
            "synchronised": False,
            "reason": reason,
            "rate_hz": self._config.capture.fps_hz,
        }


class Services:
    """The running appliance. Thread-safe; every public method returns JSON-safe data."""

    def __init__(
        self,
        config: AppConfig,
        *,
        world: World | None = None,
        opener: Opener | None = None,
        tracker: Fuser | None = None,
        detector: Detector | None = None,
        writer_factory: WriterFactory | None = None,
    ) -> None:
        from drivers.base import open_camera

        self.config = config
        self.world = world or build_world(config)
        det = detector or default_detector(config, self.world)
        in_capture = config.capture.detect_in_capture_threads
        cap = config.capture
        specs = [
            CameraSpec(
                c.url, _camera_options(config, i, c.url, c.options), c.settings.model_dump(exclude_none=True)
            )
            for i, c in enumerate(config.cameras)
        ]
        worker_kwargs: dict[str, Any] = {
            "grab_timeout_s": cap.grab_timeout_s,
            "failures_before_reconnect": cap.failures_before_reconnect,
            "backoff_s": cap.reconnect_backoff_s,
            "backoff_max_s": cap.reconnect_backoff_max_s,
        }
        use_node = cap.workers == "process" and opener is None and detector is None
        self._uses_node = use_node
        self.capture: Capture
        if use_node:
            from appliance.nodes import ProcessCapture

            in_capture = True  # the node detects
            self.capture = ProcessCapture(
                specs,
                cap.fps_hz,
                [cam.id for cam in self.world.rig.cameras],
                config.detection.as_kwargs(),
                deadline_ms=cap.set_deadline_ms,
                queue_size=cap.queue_size,
                switch_interval_s=cap.gil_switch_interval_us / 1e6,
                detect_threads=cap.detect_threads,
                nodes=cap.nodes,
                **worker_kwargs,
            )
        else:
            self.capture = CaptureSystem(
                specs,
                cap.fps_hz,
                opener or open_camera,
                det if in_capture else None,
                deadline_ms=cap.set_deadline_ms,
                queue_size=cap.queue_size,
                **worker_kwargs,
            )
        self.bus: Bus[LiveFrame] = Bus(config.server.live_queue_size)
        self.pipeline = Pipeline(
            self.capture.assembler,
            tracker or default_tracker(config, self.world),
            self.bus.publish,
            len(specs),
            None if in_capture else det,
        )
        self.store = TakeStore(config.recording.resolved_folder())
        self.trigger = TriggerMonitor(config)
        self._custom_writer = writer_factory is not None
        self._writer_factory = writer_factory or default_writer_factory(self.world)
        self._custom_tracker = tracker is not None
        from appliance.calibration_service import CalibrationService
        from calibration.report import QualityThresholds

        self.calibration = CalibrationService(
            self.world.rig,
            on_apply=self.apply_rig,
            thresholds=QualityThresholds(**config.calibration.thresholds.model_dump()),
        )
        self.pipeline.frameset_observers.append(self.calibration.add_frameset)
        self._lock = threading.RLock()
        self._take: TakeRecorder | None = None
        self._last_take_event: str | None = None
        self._started_ns = time.monotonic_ns()
        self._state = "created"

    # -- lifecycle ---------------------------------------------------------------------------------------
    def start(self, open_timeout_s: float = 15.0) -> None:
        """Open everything; READY=1 goes to systemd once every camera tried to open."""
        self.store.ensure()
        self.store.mark_interrupted(active=set())
        self.pipeline.start()
        self.trigger.start()
        if self.config.capture.autostart:
            self.start_capture()
            if not self.capture.wait_first_attempts(open_timeout_s):
                log.warning("not every camera answered within %.0f s; continuing", open_timeout_s)
        n_ok = sum(self.capture.metrics(i).connected for i in range(len(self.capture.specs)))
        sdnotify.notify(f"READY=1\nSTATUS={n_ok}/{len(self.capture.specs)} cameras connected")

    def close(self) -> None:
        """Finalise the take, stop capture and the pipeline. Safe to call twice."""
        sdnotify.notify("STOPPING=1")
        with self._lock:
            take = self._take
        if take is not None:
            self._finish_take(take)
        self.capture.stop()
        self.pipeline.stop()
        if self.pipeline.is_alive():
            self.pipeline.join(3.0)
        self.trigger.stop()
        self._state = "stopped"

    # -- capture -----------------------------------------------------------------------------------------
    def start_capture(self) -> dict[str, Any]:
        with self._lock:
            if not self.capture.running:
                self.pipeline.reset()
                self.capture.start()
                log.info(
                    "capture started: %d cameras at %.0f Hz", len(self.capture.specs), self.capture.fps_hz
                )
            return self.capture_status()

    def stop_capture(self) -> dict[str, Any]:
        with self._lock:
            if self._take is not None:
                raise ConflictError(
                    f"take {self._take.take_id} is recording; stop it before stopping capture"
                )
            self.capture.stop()
            self.pipeline.idle()
            return self.capture_status()

    def capture_status(self) -> dict[str, Any]:
        a = self.capture.assembler.metrics
        return {
            "running": self.capture.running,
            "target_fps_hz": self.capture.fps_hz,
            "sets": a.sets,
            "complete_sets": a.complete,
            "incomplete_sets": a.incomplete,
            "dropped_sets": a.dropped,
            "late_frames": a.late_frames,
            "last_spread_ms": round(a.last_spread_ns / 1e6, 3),
            "workers": self.config.capture.workers if self._uses_node else "threads",
            "detect_dropped_frames": int(getattr(self.capture, "detect_dropped", 0)),
            "node_restarts": int(getattr(self.capture, "node_restarts", 0)),
        }

    # -- status ------------------------------------------------------------------------------------------
    def _camera_dict(self, i: int) -> dict[str, Any]:
        m = self.capture.metrics(i)
        spec = self.capture.specs[i]
        cam = self.world.rig.cameras[i]
        info = m.info
        return {
            "id": i,
            "name": cam.name,
            "url": spec.url,
            "connected": m.connected,
            "fps_hz": round(m.fps_hz, 2),
            "frames": m.frames,
            "drops": m.drops,
            "reconnects": m.reconnects,
            "failures": m.failures,
            "last_error": m.last_error,
            "model": info.model if info else None,
            "image_size": list(info.image_size) if info else list(cam.image_size),
            "settings": self.capture.settings(i),
        }

    def _state_name(self, cams: Sequence[dict[str, Any]]) -> str:
        if not self.capture.running:
            return "idle"
        state = "recording" if self._take is not None else "capturing"
        problems = []
        lost = [c["name"] for c in cams if not c["connected"]]
        if lost:
            problems.append(f"camera {', '.join(lost)} disconnected")
        fps, target = self.pipeline.metrics.fps_hz, self.capture.fps_hz
        if 0 < fps < 0.9 * target:
            problems.append(f"fusing {fps:.0f} of {target:.0f} frame sets/s, the rest dropped")
        return state + (f" (degraded: {'; '.join(problems)})" if problems else "")

    def status(self) -> dict[str, Any]:
        cams = [self._camera_dict(i) for i in range(len(self.capture.specs))]
        p = self.pipeline.metrics
        latency = {
            "exposure_to_fused": self.pipeline.latency_fused.summary_ms(),
            "exposure_to_sent": self.pipeline.latency_sent.summary_ms(),
        }
        all_mock = all(s.url.startswith("mock://") for s in self.capture.specs)
        return {
            "state": self._state_name(cams),
            "version": __version__,
            "uptime_s": round((time.monotonic_ns() - self._started_ns) / 1e9, 1),
            "up_axis": self.world.rig.up_axis,
            "fps_hz": round(p.fps_hz, 2) if self.capture.running else 0.0,
            "latency_ms": latency,
            "capture": self.capture_status(),
            "pipeline": {
                "fused": p.fused,
                "errors": p.errors,
                "last_error": p.last_error,
                "last_frame": p.last_frame,
                "alive": self.pipeline.is_alive(),
            },
            "trigger": self.trigger.status(all_mock),
            "cameras": cams,
            "recording": self.recording_status(),
            "live": {
                "clients": self.bus.subscriber_count,
                "published": self.bus.published,
                "dropped": self.bus.dropped,
            },
        }

    def health(self) -> dict[str, Any]:
        alive = self.pipeline.is_alive()
        stalled = alive and time.monotonic_ns() - self.pipeline.metrics.heartbeat_ns > 5e9
        return {
            "ok": alive and not stalled,
            "pipeline_alive": alive,
            "pipeline_stalled": stalled,
            "capture_running": self.capture.running,
        }

    # -- cameras -----------------------------------------------------------------------------------------
    def _camera_index(self, camera_id: int) -> int:
        if not 0 <= camera_id < len(self.capture.specs):
            raise NotFoundError(f"no camera {camera_id}; cameras are 0..{len(self.capture.specs) - 1}")
        return camera_id

    def cameras(self) -> list[dict[str, Any]]:
        return [self._camera_dict(i) for i in range(len(self.capture.specs))]

    def camera(self, camera_id: int) -> dict[str, Any]:
        return self._camera_dict(self._camera_index(camera_id))

    def update_camera(self, camera_id: int, settings: dict[str, Any]) -> dict[str, Any]:
        i = self._camera_index(camera_id)
        clean = {k: v for k, v in settings.items() if v is not None}
        if not clean:
            raise ConfigError('no settings given; send e.g. {"exposure_us": 500}')
        try:
            self.capture.apply_settings(i, clean)
        except TimeoutError as err:
            raise ConflictError(f"camera {camera_id} did not apply the settings in time; try again") from err
        return self._camera_dict(i)

    def camera_jpeg(self, camera_id: int, quality: int = 80) -> bytes:
        """The camera's latest frame as JPEG (encoded here or in the capture node, never in web)."""
        i = self._camera_index(camera_id)
        data = self.capture.jpeg(i, quality)
        if data is None:
            raise NotFoundError(
                f"camera {camera_id} has no frame yet (capture running: {self.capture.running})"
            )
        return data

    # -- live --------------------------------------------------------------------------------------------
    def subscribe_live(self, maxsize: int | None = None) -> Subscription[LiveFrame]:
        return self.bus.subscribe(maxsize)

    def latest_markers(self) -> dict[str, Any]:
        live = self.pipeline.latest
        if live is None:
            raise NotFoundError("no fused frame yet; start capture first (POST /api/v1/capture/start)")
        return {
            "frame": live.frame_index,
            "markers": live.markers(),
            "timestamps_ns": dict(live.timestamps_ns),
        }

    def config_dict(self) -> dict[str, Any]:
        return self.config.redacted()

    # -- calibration -------------------------------------------------------------------------------------
    def apply_rig(self, rig: Rig) -> None:
        """Make `rig` the live rig: saved beside the takes as `rig-applied.json`, fused from the next frame
        set on, and written into the takes that start after this."""
        from mvcap.rigfile import save_rig

        self.store.ensure()
        save_rig(rig, self.store.folder / "rig-applied.json")
        with self._lock:
            self.world = replace(self.world, rig=rig)
            if not self._custom_writer:
                self._writer_factory = default_writer_factory(self.world)
            if not self._custom_tracker:
                self.pipeline.replace_tracker(default_tracker(self.config, self.world))
        log.info("rig %s applied live (saved to %s)", rig.name, self.store.folder / "rig-applied.json")

    @property
    def token(self) -> str | None:
        t = self.config.server.token
        return t.get_secret_value() if t is not None else None

    # -- takes -------------------------------------------------------------------------------------------
    def recording_status(self) -> dict[str, Any]:
        take = self._take
        return {
            "active": take is not None,
            "take": take.summary() if take else None,
            "last_event": self._last_take_event,
        }

    def start_take(self, name: str) -> dict[str, Any]:
        with self._lock:
            if self._take is not None:
                raise ConflictError(f"take {self._take.take_id} is already recording; stop it first")
            self.store.ensure()
            min_free = int(self.config.recording.min_free_mb * 1e6)
            free = free_bytes(self.store.folder)
            if free < min_free:
                raise DiskFullError(
                    f"only {free / 1e6:.0f} MB free in {self.store.folder} (need "
                    f"{self.config.recording.min_free_mb:.0f} MB); delete takes or set recording.min_free_mb"
                )
            self.start_capture()
            take_id = self.store.new_id(name)
            meta = self._take_meta(take_id, name)
            rec_cfg = self.config.recording
            recorder = TakeRecorder(
                self.store,
                meta,
                lambda path: self._writer_factory(path, meta),
                queue_size=rec_cfg.queue_size,
                min_free_bytes=min_free,
                blobs=rec_cfg.blobs,
                local_tracks=rec_cfg.local_tracks,
                on_end=self._take_ended,
            )
            recorder.write_meta()
            self._take = recorder
            recorder.start()
            recorder.opened.wait(10.0)
            if not recorder.is_alive() and recorder.state != STATE_RECORDING:
                raise RecordingError(f"take {take_id} could not start: {recorder.error}")
            self.pipeline.sink = recorder.submit
            log.info("take %s started", take_id)
            self._last_take_event = f"take {take_id} started"
            return recorder.summary()

    def _take_meta(self, take_id: str, name: str) -> dict[str, Any]:
        return {
            "id": take_id,
            "name": name,
            "started_at": datetime.now(UTC).isoformat(timespec="seconds"),
            "rig": self.world.rig.name,
            "cameras": [s.url for s in self.capture.specs],
            "rate_hz": self.capture.fps_hz,
            "labels": list(self.world.labels),
            "mvcap_version": __version__,
            "state": STATE_RECORDING,
            "error": None,
            "duration_s": 0.0,
            "frames": 0,
            "drops": 0,
        }

    def _take_ended(self, recorder: TakeRecorder) -> None:
        """Runs in the `rec` thread when a take ends, also by itself (disk full, write error)."""
        with self._lock:
            if self._take is recorder:
                self.pipeline.sink = None
                self._take = None
            s = recorder.summary()
            self._last_take_event = f"take {recorder.take_id}: {s['state']}" + (
                f" ({s['error']})" if s["error"] else ""
            )
        log.info("%s; %d frames, %d dropped", self._last_take_event, s["frames"], s["drops"])

    def _finish_take(self, recorder: TakeRecorder) -> dict[str, Any]:
        if self.pipeline.sink == recorder.submit:
            self.pipeline.sink = None
        recorder.stop()
        return self.store.read_meta(recorder.take_id)

    def stop_take(self, take_id: str) -> dict[str, Any]:
        with self._lock:
            take = self._take
        if take is not None and take.take_id == take_id:
            return self._finish_take(take)
        meta = self.store.read_meta(take_id)  # 404 if unknown
        if meta.get("state") == STATE_RECORDING:
            raise ConflictError(f"take {take_id} is not recording in this process")
        return meta  # already stopped: stopping again is harmless

    def takes(self) -> list[dict[str, Any]]:
        active = self._take
        out = self.store.list()
        if active is not None:
            out = [active.summary() if t["id"] == active.take_id else t for t in out]
        return out

    def take(self, take_id: str) -> dict[str, Any]:
        active = self._take
        if active is not None and active.take_id == take_id:
            return active.summary()
        return self.store.read_meta(take_id)

    def take_file(self, take_id: str) -> Path:
        self.take(take_id)
        path = self.store.mcap_path(take_id)
        if not path.is_file():
            raise TakeNotFoundError(f"take {take_id} has no MCAP file")
        return path

    def delete_take(self, take_id: str) -> None:
        active = self._take
        if active is not None and active.take_id == take_id:
            raise ConflictError(f"take {take_id} is recording; stop it before deleting it")
        self.store.delete(take_id)

    def export_take(self, take_id: str, fmt: str, include_predicted: bool = False) -> Path:
        from appliance.export import export_recording

        src = self.take_file(take_id)
        if self._take is not None and self._take.take_id == take_id:
            raise ConflictError(f"take {take_id} is still recording; stop it before exporting")
        dst = self.store.export_path(take_id, fmt)
        export_recording(src, fmt, dst, include_predicted=include_predicted)
        return dst
