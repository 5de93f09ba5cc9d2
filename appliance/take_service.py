"""Takes for the API: start and stop the take being recorded, list, get, delete, download and export takes.

Owns `TakeService` and its frozen snapshots `TakeInfo` (one take's sidecar, read from the file or the running
recorder) and `RecordingStatus`. At most one take records at a time; while it does, capture may not stop (the
service guards `CaptureService.stop`). A take that ends by itself (disk full, write error) is reported by the
recorder's `on_end` callback in the `rec` thread; the service keeps the last takes' final summaries, so `stop` and
`get` tell how a take ended even if its sidecar could not be written. A take does not start (507) while the disk
has less than `recording.min_free_mb` (never less than `takes.MIN_FREE_FLOOR_BYTES`) plus its reserve free; one
that cannot open its file leaves no files behind. A take's file is not served while it records (409).
NOT here: the recordings folder and the `rec` thread (`appliance.takes`), the MCAP layout (`appliance.recording`),
export formats (`appliance.export`), HTTP (`web`).
"""

from __future__ import annotations

import errno
import logging
import threading
from collections import OrderedDict
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from appliance.capture_service import CaptureService
from appliance.config import RecordingConfig
from appliance.pipeline import Pipeline
from appliance.takes import (
    MIN_FREE_FLOOR_BYTES,
    RESERVE_BYTES,
    SIDECAR_KIND,
    STATE_DISK_FULL,
    STATE_RECORDING,
    DiskFullError,
    TakeNotFoundError,
    TakeRecorder,
    TakeStore,
    Writer,
    free_bytes,
)
from appliance.tracking_setup import ActiveSetup, TrackingSetup
from mvcap import __version__
from mvcap.errors import ConflictError, RecordingError

log = logging.getLogger(__name__)

_ENDED_KEPT = 32  # final summaries of the takes that ended in this process

WriterFactory = Callable[[Path, dict[str, Any], TrackingSetup], Writer]
"""writer_factory(path, take metadata, setup in use at the take's start) -> an open take writer."""


@dataclass(frozen=True)
class CameraEvent:
    """A camera lost or back during a take."""

    camera: str
    url: str
    event: str
    t_s: float


@dataclass(frozen=True)
class TakeInfo:
    """One take (recording) and its metadata, as its sidecar JSON (or the running recorder) says."""

    id: str
    name: str
    started_at: str
    rig: str
    state: str
    error: str | None
    duration_s: float
    frames: int
    drops: int
    rate_hz: float | None
    size_bytes: int | None
    cameras: tuple[str, ...]
    labels: tuple[str, ...]
    mvcap_version: str | None
    reason: str | None
    finalised: bool | None
    camera_events: tuple[CameraEvent, ...]

    @classmethod
    def from_meta(cls, meta: Mapping[str, Any]) -> TakeInfo:
        """From a sidecar (`TakeStore.read_meta`, `TakeRecorder.summary`); fields a sidecar lacks are empty."""
        rate = meta.get("rate_hz")
        size = meta.get("size_bytes")
        error = meta.get("error")
        version = meta.get("mvcap_version")
        reason = meta.get("reason")
        finalised = meta.get("finalised")
        events = meta.get("camera_events") or ()
        return cls(
            id=str(meta["id"]),
            name=str(meta.get("name", "")),
            started_at=str(meta.get("started_at", "")),
            rig=str(meta.get("rig", "")),
            state=str(meta.get("state", "")),
            error=None if error is None else str(error),
            duration_s=float(meta.get("duration_s", 0.0)),
            frames=int(meta.get("frames", 0)),
            drops=int(meta.get("drops", 0)),
            rate_hz=None if rate is None else float(rate),
            size_bytes=None if size is None else int(size),
            cameras=tuple(str(c) for c in meta.get("cameras", ())),
            labels=tuple(str(label) for label in meta.get("labels", ())),
            mvcap_version=None if version is None else str(version),
            reason=None if reason is None else str(reason),
            finalised=None if finalised is None else bool(finalised),
            camera_events=tuple(
                CameraEvent(
                    str(e.get("camera", "")),
                    str(e.get("url", "")),
                    str(e.get("event", "")),
                    float(e.get("t_s", 0.0)),
                )
                for e in events
                if isinstance(e, Mapping)
            ),
        )


@dataclass(frozen=True)
class RecordingStatus:
    """The recorder: the take recording now, if any, and the last take event."""

    active: bool
    take: TakeInfo | None
    last_event: str | None


class TakeService:
    """The takes of one recordings folder and the one take being recorded. Thread-safe."""

    def __init__(
        self,
        config: RecordingConfig,
        store: TakeStore,
        capture: CaptureService,
        pipeline: Pipeline,
        setup: ActiveSetup,
        writer_factory: WriterFactory,
        lock: threading.RLock,
    ) -> None:
        self._config = config
        self.store = store
        self._capture = capture
        self._pipeline = pipeline
        self._setup = setup
        self._writer_factory = writer_factory
        self._lock = lock
        self._take: TakeRecorder | None = None
        self._last_event: str | None = None
        self._ended: OrderedDict[str, dict[str, Any]] = OrderedDict()  # take id -> final summary, newest last
        capture.add_stop_guard(self._stop_guard)

    def _stop_guard(self) -> str | None:
        take = self._take
        return None if take is None else f"take {take.take_id} is recording; stop it before stopping capture"

    @property
    def recording(self) -> bool:
        return self._take is not None

    def status(self) -> RecordingStatus:
        take = self._take
        return RecordingStatus(
            active=take is not None,
            take=TakeInfo.from_meta(take.summary()) if take else None,
            last_event=self._last_event,
        )

    # -- the take being recorded ---------------------------------------------------------------------------
    def min_free_bytes(self) -> int:
        return max(int(self._config.min_free_mb * 1e6), MIN_FREE_FLOOR_BYTES)

    def _check_free(self) -> None:
        """507 unless the disk has room for the reserve above the threshold a take stops at (so a take that
        stopped on a full disk, its reserve freed, is not followed by one that stops at once)."""
        need = self.min_free_bytes() + RESERVE_BYTES
        free = free_bytes(self.store.folder)
        if free < need:
            raise DiskFullError(
                f"only {free / 1e6:.1f} MB free in {self.store.folder} (a take needs {need / 1e6:.1f} MB: "
                "recording.min_free_mb, at least 1 MiB, and a 1 MiB reserve); delete takes or set "
                "recording.min_free_mb"
            )

    def start(self, name: str) -> TakeInfo:
        """Start a take (and capture, if it is not running): 409 if one records, 507 if the disk is too full."""
        with self._lock:
            if self._take is not None:
                raise ConflictError(f"take {self._take.take_id} is already recording; stop it first")
            self.store.ensure()
            self._check_free()
            self._capture.start()
            take_id = self.store.new_id(name)
            setup = self._setup.current
            meta = self._meta(take_id, name, setup)
            factory = self._writer_factory
            capture = self._capture
            recorder = TakeRecorder(
                self.store,
                meta,
                lambda path: factory(path, meta, setup),
                queue_size=self._config.queue_size,
                min_free_bytes=self.min_free_bytes(),
                blobs=self._config.blobs,
                local_tracks=self._config.local_tracks,
                on_end=self._on_take_end,
                camera_states=lambda: [(c.name, c.url, c.connected) for c in capture.cameras()],
            )
            self._write_first_sidecar(recorder)
            self._set_reserve(recorder)
            self._take = recorder
            recorder.start()
            recorder.opened.wait(10.0)
            if recorder.open_failed:
                self._take = None
                self.store.remove_files(take_id)
                why = f"take {take_id} could not start: {recorder.error}"
                raise DiskFullError(why) if recorder.state == STATE_DISK_FULL else RecordingError(why)
            self._pipeline.sink = recorder.submit
            log.info("take %s started", take_id)
            self._last_event = f"take {take_id} started"
            return TakeInfo.from_meta(recorder.summary())

    def _set_reserve(self, recorder: TakeRecorder) -> None:
        """Set disk aside for the end of the take (`TakeStore.make_reserve`); 507 if there is no room for it."""
        try:
            recorder.reserve = self.store.make_reserve(recorder.take_id, RESERVE_BYTES)
        except OSError as err:
            self.store.remove_files(recorder.take_id)
            raise DiskFullError(
                f"no room for take {recorder.take_id} in {self.store.folder} ({err.strerror or err}); delete takes"
            ) from err

    def _write_first_sidecar(self, recorder: TakeRecorder) -> None:
        """The sidecar exists before the first frame (a take the API names can always be found)."""
        try:
            self.store.write_meta(recorder.summary())
        except OSError as err:
            self.store.remove_files(recorder.take_id)
            if err.errno == errno.ENOSPC:
                raise DiskFullError(f"no space for take {recorder.take_id} in {self.store.folder}") from err
            raise RecordingError(f"take {recorder.take_id}: cannot write its sidecar ({err})") from err

    def _meta(self, take_id: str, name: str, setup: TrackingSetup) -> dict[str, Any]:
        return {
            "kind": SIDECAR_KIND,
            "id": take_id,
            "name": name,
            "started_at": datetime.now(UTC).isoformat(timespec="seconds"),
            "rig": setup.rig.name,
            "cameras": list(self._capture.camera_urls),
            "rate_hz": self._capture.fps_hz,
            "labels": list(setup.labels),
            "mvcap_version": __version__,
            "state": STATE_RECORDING,
            "error": None,
            "duration_s": 0.0,
            "frames": 0,
            "drops": 0,
        }

    def _on_take_end(self, recorder: TakeRecorder) -> None:
        """Runs in the `rec` thread when a take ends, also by itself (disk full, write error)."""
        summary = recorder.summary()
        with self._lock:
            if self._take is recorder:
                self._pipeline.sink = None
                self._take = None
            if not recorder.open_failed:
                self._ended[recorder.take_id] = summary
                while len(self._ended) > _ENDED_KEPT:
                    self._ended.popitem(last=False)
            s = TakeInfo.from_meta(summary)
            self._last_event = f"take {recorder.take_id}: {s.state}" + (f" ({s.error})" if s.error else "")
        log.info("%s; %d frames, %d dropped", self._last_event, s.frames, s.drops)

    def _final(self, take_id: str) -> TakeInfo:
        """A take that ended: its sidecar, unless this process knows better (the sidecar could not be written)."""
        known = self._ended.get(take_id)
        try:
            meta = self.store.read_meta(take_id)
        except TakeNotFoundError:
            raise
        except RecordingError:  # unreadable (cut by a full disk)
            if known is None:
                raise
            return TakeInfo.from_meta(known)
        if known is not None and meta.get("state") == STATE_RECORDING:
            return TakeInfo.from_meta({**known, "size_bytes": meta.get("size_bytes")})
        return TakeInfo.from_meta(meta)

    def _finish(self, recorder: TakeRecorder, reason: str) -> TakeInfo:
        if self._pipeline.sink == recorder.submit:
            self._pipeline.sink = None
        recorder.stop(reason=reason)
        return self._final(recorder.take_id)

    def stop(self, take_id: str) -> TakeInfo:
        """Finalise the take; stopping a take that ended (also by itself) answers its final state (404 if unknown)."""
        with self._lock:
            take = self._take
        if take is not None and take.take_id == take_id:
            return self._finish(take, "stopped by request")
        info = self._final(take_id)  # 404 if unknown
        if info.state == STATE_RECORDING:
            raise ConflictError(f"take {take_id} is not recording in this process")
        return info

    def close(self) -> None:
        """Finalise the take being recorded, if any (the appliance is closing)."""
        with self._lock:
            take = self._take
        if take is not None:
            self._finish(take, "mvcap was shutting down (SIGTERM or stop)")

    # -- the folder --------------------------------------------------------------------------------------
    def list(self) -> tuple[TakeInfo, ...]:
        active = self._take
        out = []
        for t in self.store.list():
            if active is not None and t["id"] == active.take_id:
                out.append(TakeInfo.from_meta(active.summary()))
            elif t.get("state") == STATE_RECORDING and t["id"] in self._ended:
                out.append(TakeInfo.from_meta({**self._ended[t["id"]], "size_bytes": t.get("size_bytes")}))
            else:
                out.append(TakeInfo.from_meta(t))
        return tuple(out)

    def get(self, take_id: str) -> TakeInfo:
        active = self._take
        if active is not None and active.take_id == take_id:
            return TakeInfo.from_meta(active.summary())
        return self._final(take_id)

    def file(self, take_id: str) -> Path:
        """The take's MCAP file (404 if the take or its file does not exist, 409 while it records)."""
        self.get(take_id)
        active = self._take
        if active is not None and active.take_id == take_id:
            raise ConflictError(f"take {take_id} is still recording; stop it before downloading it")
        path = self.store.mcap_path(take_id)
        if not path.is_file():
            raise TakeNotFoundError(f"take {take_id} has no MCAP file")
        return path

    def delete(self, take_id: str) -> None:
        active = self._take
        if active is not None and active.take_id == take_id:
            raise ConflictError(f"take {take_id} is recording; stop it before deleting it")
        self.store.delete(take_id)
        self._ended.pop(take_id, None)

    def rename(self, take_id: str, name: str) -> TakeInfo:
        """Give a finished take a new name (its id and files stay); 409 while it records."""
        active = self._take
        if active is not None and active.take_id == take_id:
            raise ConflictError(f"take {take_id} is recording; stop it before renaming it")
        meta = self.store.read_meta(take_id)
        meta.pop("size_bytes", None)  # read_meta adds it from the file
        meta["name"] = name
        try:
            self.store.write_meta(meta)
        except OSError as err:
            raise ConflictError(
                f"take {take_id}: cannot rewrite its sidecar ({err.strerror or err})"
            ) from err
        if take_id in self._ended:
            self._ended[take_id] = {**self._ended[take_id], "name": name}
        return self._final(take_id)

    def export(self, take_id: str, fmt: str, include_predicted: bool = False) -> Path:
        """Export the take to `fmt` (c3d, trc, csv) beside it; returns the file."""
        from appliance.export import export_recording

        active = self._take
        if active is not None and active.take_id == take_id:
            raise ConflictError(f"take {take_id} is still recording; stop it before exporting")
        src = self.file(take_id)
        dst = self.store.export_path(take_id, fmt)
        export_recording(src, fmt, dst, include_predicted=include_predicted)
        return dst
