"""Capture: one named thread per camera (`cam:3`), its reconnect supervisor, and frame-set assembly.

Owns `CameraWorker` (open → apply settings → grab loop that tolerates a few failures, then closes and reopens
the camera with exponential backoff; optional blob detection right in the thread, where OpenCV releases the
GIL; a latest-frame slot for previews; per-camera metrics), `FrameSetAssembler` (groups frames by trigger
sequence, or by host time in free-run; emits a set once every connected camera delivered or its deadline
passed; records spread, late and missing frames; bounded, drop-oldest, counted) and `CaptureSystem` (all of it
for one rig). NOT here: fusion (`appliance.pipeline`), device protocols (`drivers.base`).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any, Protocol, TypedDict

from drivers.base import (
    CAMERA_SETTINGS,
    CameraDevice,
    CameraInfo,
    CameraOpener,
    CaptureContext,
    SettingRange,
    check_settings,
)
from mvcap.messages import Blobs2D, Frame

if TYPE_CHECKING:
    from mvcap.detection import DetectionConfig

log = logging.getLogger(__name__)

Opener = CameraOpener
"""opener(url, options, context) -> an open camera (`drivers.registry.open_camera`, or a test double)."""
Detector = Callable[[int, Frame, int], Blobs2D]
"""detector(camera_index, frame, frame_index) -> the frame's blobs."""

DETECTION_SETTINGS: dict[str, SettingRange] = {"threshold": SettingRange(1, 254, "grey levels")}
"""Camera settings that are ours, not the device's: kept and reported with the camera's settings (PATCH, persist)
but never sent to the driver; detection reads them (`CameraWorker.threshold`, `DetectionByCamera`)."""


def device_settings(settings: dict[str, Any]) -> dict[str, Any]:
    """The part of `settings` the driver takes (all but `DETECTION_SETTINGS`)."""
    return {k: v for k, v in settings.items() if k not in DETECTION_SETTINGS}


class DetectionByCamera:
    """The `DetectionConfig` of one camera's frames: `[detection]`'s with the camera's own `threshold` setting
    (None = `[detection]`'s). One config per threshold value, made once: a lookup per frame."""

    def __init__(self, base: DetectionConfig) -> None:
        self.base = base
        self._by_threshold: dict[int, DetectionConfig] = {base.threshold: base}

    def config(self, threshold: int | None) -> DetectionConfig:
        if threshold is None:
            return self.base
        cfg = self._by_threshold.get(threshold)
        if cfg is None:
            cfg = self._by_threshold[threshold] = replace(self.base, threshold=int(threshold))
        return cfg


_FPS_WINDOW_NS = 500_000_000


@dataclass(frozen=True, eq=False)
class CapturedFrame:
    """A frame as it leaves its capture thread: the frame, its blobs if detected there, and when."""

    camera_index: int
    frame: Frame
    blobs: Blobs2D | None
    t_detected_ns: int


class FrameSetStats(TypedDict):
    """The JSON-safe summary of one `FrameSet` (recorded on `/timing/frameset`, shown live)."""

    frame: int
    cameras: int
    missing: list[int]
    late: list[int]
    spread_ns: int
    complete: bool
    t_exposure_ns: int
    t_grab_ns: int


@dataclass(frozen=True, eq=False)
class FrameSet:
    """One frame per camera for one instant (`frames[i]` is None when camera i is missing)."""

    index: int
    frames: tuple[CapturedFrame | None, ...]
    missing: tuple[int, ...]
    late: tuple[int, ...]
    spread_ns: int
    t_exposure_ns: int
    t_grab_ns: int
    t_detected_ns: int
    t_assembled_ns: int
    serial: int = 0
    """How many sets the assembler had emitted before this one (its place in the queue's history)."""

    @property
    def complete(self) -> bool:
        return not self.missing

    def stats(self) -> FrameSetStats:
        """JSON-safe summary recorded per set (MCAP `frameset` channel, live status)."""
        return {
            "frame": self.index,
            "cameras": len(self.frames) - len(self.missing),
            "missing": list(self.missing),
            "late": list(self.late),
            "spread_ns": self.spread_ns,
            "complete": self.complete,
            "t_exposure_ns": self.t_exposure_ns,
            "t_grab_ns": self.t_grab_ns,
        }


@dataclass
class _Pending:
    key: int
    t_created_ns: int
    t_ref_ns: int
    frames: list[CapturedFrame | None]
    arrivals_ns: list[int]
    n: int = 0


@dataclass
class AssemblerMetrics:
    sets: int = 0
    complete: int = 0
    incomplete: int = 0
    dropped: int = 0  # sets dropped because fusion fell behind (oldest first)
    late_frames: int = 0  # frames that arrived after their set was emitted
    duplicate_frames: int = 0  # a second frame of one camera for one set (the first is kept)
    last_spread_ns: int = 0


def _exposure_ns(frame: Frame) -> int:
    """The exposure instant in the monotonic domain: the sensor stamp when it is in that domain (mock,
    trigger-corrected drivers), else the host grab stamp."""
    if abs(frame.t_sensor_ns - frame.t_host_ns) < 1_000_000_000:
        return frame.t_sensor_ns
    return frame.t_host_ns


class FrameSetAssembler:
    """Groups `CapturedFrame`s into `FrameSet`s; thread-safe (`add` from capture threads, `get` from fusion)."""

    def __init__(
        self,
        n_cameras: int,
        period_ns: int,
        deadline_ns: int,
        queue_size: int = 2,
        max_pending: int = 16,
    ) -> None:
        """`queue_size`: sets ready for fusion held at most; when full, the oldest is dropped and counted (a late
        set is worth nothing to a live client). `max_pending`: sets still waiting for frames."""
        self.n_cameras = n_cameras
        self.period_ns = period_ns
        self.deadline_ns = deadline_ns
        self.max_pending = max_pending
        self.metrics = AssemblerMetrics()
        self._pending: dict[int, _Pending] = {}
        self._ready: deque[FrameSet] = deque(maxlen=queue_size)
        self._cond = threading.Condition()
        self._expected = [True] * n_cameras
        self._last_key = -1  # highest key emitted (trigger mode)
        self._last_t_ref_ns = -(2**62)  # newest emitted reference time (free-run)
        self._next_free_key = 0

    @property
    def queue_size(self) -> int:
        return self._ready.maxlen or 0

    @property
    def emitted(self) -> int:
        """Sets emitted so far (`metrics.sets`): a set's `serial` subtracted from it is how many came after it."""
        return self.metrics.sets

    def set_expected(self, camera_index: int, expected: bool) -> None:
        """A disconnected camera is not waited for (its sets complete without it)."""
        with self._cond:
            self._expected[camera_index] = expected
            full = [k for k, p in self._pending.items() if self._is_full(p)]
            if full:
                for key in sorted(k for k in self._pending if k <= max(full)):
                    self._emit(key)
            self._cond.notify_all()

    def _key_for(self, cf: CapturedFrame) -> int | None:
        f = cf.frame
        if f.trigger_seq >= 0:
            return None if f.trigger_seq <= self._last_key else f.trigger_seq
        half = self.period_ns // 2
        for key, p in self._pending.items():
            if abs(f.t_host_ns - p.t_ref_ns) < half and p.frames[cf.camera_index] is None:
                return key
        if f.t_host_ns < self._last_t_ref_ns + half:
            return None
        key = self._next_free_key
        self._next_free_key += 1
        return key

    def _is_full(self, p: _Pending) -> bool:
        return all(f is not None or not e for f, e in zip(p.frames, self._expected, strict=True))

    def add(self, cf: CapturedFrame) -> None:
        self.add_many((cf,))

    def add_many(self, frames: Iterable[CapturedFrame]) -> int:
        """Add frames (a node's batch) under one lock; return how many frames were counted late meanwhile.
        The fusion thread waiting in `get` is woken only when a set is ready or a new one starts its deadline:
        a wake-up per frame would have it contend for the lock and the GIL with the receiving thread."""
        now = time.monotonic_ns()
        with self._cond:
            late_before = self.metrics.late_frames
            changed = False
            for cf in frames:
                key = self._key_for(cf)
                if key is None:
                    self.metrics.late_frames += 1
                    continue
                p = self._pending.get(key)
                if p is None:
                    p = _Pending(key, now, cf.frame.t_host_ns, [None] * self.n_cameras, [0] * self.n_cameras)
                    self._pending[key] = p
                    changed = True  # a new deadline for `get` to wait for
                if p.frames[cf.camera_index] is not None:
                    self.metrics.duplicate_frames += 1
                    continue
                p.frames[cf.camera_index] = cf
                p.arrivals_ns[cf.camera_index] = now
                p.n += 1
                if self._is_full(p):
                    # A camera that delivered this set will not deliver an older one: flush those first, in order.
                    for older in [k for k in self._pending if k < key]:
                        self._emit(older)
                    self._emit(key)
                    changed = True
                while len(self._pending) > self.max_pending:
                    self._emit(min(self._pending))
                    changed = True
            if changed:
                self._cond.notify_all()
            return self.metrics.late_frames - late_before

    def _emit(self, key: int) -> None:
        p = self._pending.pop(key)
        if key <= self._last_key:  # never emit out of order: fusion needs time to go forward
            self.metrics.late_frames += p.n
            return
        present = [cf for cf in p.frames if cf is not None]
        exposures = [_exposure_ns(cf.frame) for cf in present]
        first_arrival = min(a for cf, a in zip(p.frames, p.arrivals_ns, strict=True) if cf is not None)
        late = tuple(
            i
            for i, (cf, a) in enumerate(zip(p.frames, p.arrivals_ns, strict=True))
            if cf is not None and a - first_arrival > self.period_ns
        )
        fs = FrameSet(
            index=key,
            frames=tuple(p.frames),
            missing=tuple(i for i, cf in enumerate(p.frames) if cf is None),
            late=late,
            spread_ns=max(exposures) - min(exposures),
            t_exposure_ns=min(exposures),
            t_grab_ns=max(cf.frame.t_host_ns for cf in present),
            t_detected_ns=max(cf.t_detected_ns for cf in present),
            t_assembled_ns=time.monotonic_ns(),
            serial=self.metrics.sets,
        )
        m = self.metrics
        m.sets += 1
        m.last_spread_ns = fs.spread_ns
        if fs.complete:
            m.complete += 1
        else:
            m.incomplete += 1
        if len(self._ready) == self._ready.maxlen:
            m.dropped += 1  # deque(maxlen) discards the oldest
        self._ready.append(fs)
        self._last_key = max(self._last_key, key)
        self._last_t_ref_ns = max(self._last_t_ref_ns, p.t_ref_ns)

    def _expire(self, now_ns: int) -> int | None:
        """Emit pending sets whose deadline passed; return ns until the next deadline (None if none)."""
        for key in sorted(self._pending):
            p = self._pending[key]
            wait = p.t_created_ns + self.deadline_ns - now_ns
            if wait > 0:
                return wait
            self._emit(key)
        return None

    def get(self, timeout_s: float) -> FrameSet | None:
        """The next frame set in order, or None after `timeout_s`."""
        end = time.monotonic_ns() + int(timeout_s * 1e9)
        with self._cond:
            while True:
                now = time.monotonic_ns()
                wait_ns = self._expire(now)
                if self._ready:
                    return self._ready.popleft()
                left = end - now
                if left <= 0:
                    return None
                self._cond.wait(min(left, wait_ns if wait_ns is not None else left) / 1e9)

    def clear(self) -> None:
        with self._cond:
            self._pending.clear()
            self._ready.clear()
            self._last_key = -1
            self._last_t_ref_ns = -(2**62)


@dataclass
class CameraMetrics:
    """What the status shows per camera."""

    connected: bool = False
    frames: int = 0
    fps_hz: float = 0.0
    drops: int = 0  # frames lost: sequence gaps, time going backwards
    reconnects: int = 0
    failures: int = 0
    last_error: str | None = None
    info: CameraInfo | None = None
    setting_ranges: dict[str, SettingRange] | None = None  # as the device reported them when it last opened


class WorkerOptions(TypedDict):
    """A `CameraWorker`'s grab timeout and reconnect policy (its keyword arguments after `detector`)."""

    grab_timeout_s: float
    failures_before_reconnect: int
    backoff_s: float
    backoff_max_s: float


@dataclass
class _SettingsRequest:
    settings: dict[str, Any]
    result: Future[dict[str, Any]] = field(default_factory=Future)


class CameraWorker(threading.Thread):
    """The capture thread of one camera: open, grab, check, detect, hand over; reconnect on failure."""

    def __init__(
        self,
        index: int,
        url: str,
        options: dict[str, Any],
        settings: dict[str, Any],
        opener: Opener,
        sink: Callable[[CapturedFrame], None],
        on_connected: Callable[[int, bool], None],
        detector: Detector | None = None,
        grab_timeout_s: float = 1.0,
        failures_before_reconnect: int = 3,
        backoff_s: float = 0.5,
        backoff_max_s: float = 10.0,
        context: CaptureContext | None = None,
    ) -> None:
        super().__init__(name=f"cam:{index}", daemon=True)
        self.index = index
        self.context = context or CaptureContext(camera_index=index)
        self.url = url
        self.options = options
        self.settings = {k: v for k, v in settings.items() if v is not None}
        self._opener = opener
        self._sink = sink
        self._on_connected = on_connected
        self._detector = detector
        self._grab_timeout_s = grab_timeout_s
        self._failures_limit = failures_before_reconnect
        self._backoff_s = backoff_s
        self._backoff_max_s = backoff_max_s
        self.metrics = CameraMetrics()
        self.latest: Frame | None = None
        self.first_attempt = threading.Event()
        self._stop_event = threading.Event()
        self._requests: queue.SimpleQueue[_SettingsRequest] = queue.SimpleQueue()
        self._device: CameraDevice | None = None
        self._reported: dict[str, Any] = {}  # what the device last said it applied
        self._log = log.getChild(f"cam{index}")
        self._last_seq: int | None = None
        self._last_trigger = -1
        self._last_t_ns = -1
        self._fps_t0_ns = 0
        self._fps_n0 = 0
        self._ever_connected = False
        self._consecutive_failures = 0

    # -- control (any thread) ------------------------------------------------------------------------------
    def stop(self) -> None:
        self._stop_event.set()

    @property
    def threshold(self) -> int | None:
        """This camera's detection threshold setting (None = `[detection]`'s), read by its detector per frame."""
        t = self.settings.get("threshold")
        return None if t is None else int(t)

    def request_settings(self, settings: dict[str, Any], timeout_s: float = 2.0) -> dict[str, Any]:
        """Apply settings in the capture thread (which owns the device); returns what the device reports.
        While disconnected the settings are stored and applied on reconnect."""
        req = _SettingsRequest(dict(settings))
        if self._device is None or not self.is_alive():
            self.settings.update(req.settings)
            return dict(self.settings)
        self._requests.put(req)
        try:
            return req.result.result(timeout=timeout_s)
        except TimeoutError:
            # withdrawn unless the thread is applying it: a timed-out request must never apply later unseen
            if req.result.cancel():
                raise
            return req.result.result(timeout=timeout_s)

    # -- the thread ----------------------------------------------------------------------------------------
    def run(self) -> None:
        backoff = self._backoff_s
        try:
            while not self._stop_event.is_set():
                if self._device is None:
                    if not self._connect():
                        self.first_attempt.set()
                        self._stop_event.wait(backoff)
                        backoff = min(backoff * 2, self._backoff_max_s)
                        continue
                    self.first_attempt.set()
                    backoff = self._backoff_s
                self._serve_requests()
                self._grab_once()
        finally:
            self._disconnect()
            self.first_attempt.set()

    def _connect(self) -> bool:
        try:
            device = self._opener(self.url, dict(self.options), self.context)
        except Exception as err:  # any backend failure: report it and retry with backoff
            self._failed(f"cannot open: {err}")
            return False
        try:
            ranges = dict(device.setting_ranges)
            self._drop_out_of_range(ranges)
            self._apply_stored(device)
            info = device.info
        except Exception as err:  # roll back: a half-configured camera is closed again
            device.close()
            self._failed(f"cannot configure: {err}")
            return False
        self._device = device
        self.metrics.info = info
        self.metrics.setting_ranges = ranges
        self._reported = dict(info.settings)
        self.metrics.connected = True
        self.metrics.last_error = None
        if self._ever_connected:
            self.metrics.reconnects += 1
            self._log.info("camera %d (%s) reconnected", self.index, self.url)
        self._ever_connected = True
        self._last_seq = None
        self._consecutive_failures = 0
        self._on_connected(self.index, True)
        return True

    def _drop_out_of_range(self, ranges: dict[str, SettingRange]) -> None:
        """Stored settings (from the config file, or checked against another backend's bounds before the device
        first opened) that the device's own ranges refuse are dropped and logged; the camera runs without them."""
        ranges = ranges | DETECTION_SETTINGS
        for key in [k for k in self.settings if k in CAMERA_SETTINGS or k in DETECTION_SETTINGS]:
            problems = check_settings(f"camera {self.index} ({self.url})", ranges, {key: self.settings[key]})
            if problems:
                del self.settings[key]
                self._log.warning("camera %d: setting dropped: %s", self.index, problems[0])

    def _apply_stored(self, device: CameraDevice) -> None:
        """Apply the stored settings; if the device refuses them, each one it refuses alone is dropped (and
        logged), so a value the device does not take never keeps the camera from running."""
        stored = device_settings(self.settings)
        if not stored:
            return
        try:
            device.apply_settings(stored)
            return
        except Exception as err:  # find which ones, below
            self._log.warning("camera %d: stored settings %s refused (%s)", self.index, stored, err)
        for key, value in stored.items():
            try:
                device.apply_settings({key: value})
            except Exception as err:  # this one: drop it
                del self.settings[key]
                self._log.warning("camera %d: %s=%r dropped: %s", self.index, key, value, err)

    def _failed(self, message: str) -> None:
        if self.metrics.last_error is None:
            self._log.warning("camera %d (%s): %s", self.index, self.url, message)
        self.metrics.failures += 1
        self.metrics.last_error = message

    def _disconnect(self) -> None:
        device, self._device = self._device, None
        if device is not None:
            try:
                device.close()
            except Exception as err:  # closing a broken device must not kill the supervisor
                self._log.debug("camera %d: close failed: %s", self.index, err)
            self.metrics.connected = False
            self._on_connected(self.index, False)

    def _serve_requests(self) -> None:
        while True:
            try:
                req = self._requests.get_nowait()
            except queue.Empty:
                return
            if not req.result.set_running_or_notify_cancel():
                continue  # the caller gave up waiting (request_settings' timeout): nothing applied
            assert self._device is not None
            before = self._reported
            try:
                to_device = device_settings(req.settings)  # a threshold alone: nothing for the device
                reported = self._device.apply_settings(to_device) if to_device else dict(before)
                self._reported = dict(reported)
                self.settings.update(req.settings)
                req.result.set_result(reported)
            except Exception as err:  # roll back what the device may have taken; the caller reports the error
                self._roll_back(before, req.settings)
                req.result.set_exception(err)

    def _roll_back(self, before: dict[str, Any], requested: dict[str, Any]) -> None:
        """Put back the values the device reported before a request it refused part-way; a device that refuses
        even that is re-opened (with the stored settings) by the supervisor."""
        restore = {k: before[k] for k in requested if before.get(k) is not None}
        if not restore:
            return
        assert self._device is not None
        try:
            self._device.apply_settings(restore)
        except Exception as err:  # the device is in an unknown state: open it again
            self._failed(f"cannot restore settings {restore} ({err}); reopening")
            self._disconnect()

    def _grab_once(self) -> None:
        assert self._device is not None
        try:
            frame = self._device.grab(self._grab_timeout_s)
        except Exception as err:  # tolerate a few, then reconnect
            self._consecutive_failures += 1
            self._failed(f"grab failed: {err}")
            if self._consecutive_failures >= self._failures_limit:
                self._log.warning(
                    "camera %d: %d grabs failed in a row; reconnecting",
                    self.index,
                    self._consecutive_failures,
                )
                self._disconnect()
            return
        self._consecutive_failures = 0
        self.metrics.last_error = None
        if not self._check_order(frame):
            return
        self._count(frame.t_host_ns)
        self.latest = frame
        index = frame.trigger_seq if frame.trigger_seq >= 0 else frame.driver_seq
        blobs = self._detector(self.index, frame, index) if self._detector is not None else None
        self._sink(CapturedFrame(self.index, frame, blobs, time.monotonic_ns()))

    def _check_order(self, frame: Frame) -> bool:
        """Count sequence gaps as drops; drop (and count) frames whose sequence or time goes backwards."""
        m = self.metrics
        if self._last_seq is not None:
            if frame.driver_seq <= self._last_seq or frame.t_sensor_ns < self._last_t_ns:
                m.drops += 1
                return False
            gap = frame.driver_seq - self._last_seq - 1
            if frame.trigger_seq >= 0 and self._last_trigger >= 0:
                gap = max(gap, frame.trigger_seq - self._last_trigger - 1)  # the device skipped triggers
            m.drops += gap
        self._last_seq = frame.driver_seq
        self._last_trigger = frame.trigger_seq
        self._last_t_ns = frame.t_sensor_ns
        return True

    def _count(self, now_ns: int) -> None:
        m = self.metrics
        m.frames += 1
        if now_ns - self._fps_t0_ns >= _FPS_WINDOW_NS:
            if self._fps_t0_ns:
                m.fps_hz = (m.frames - self._fps_n0) * 1e9 / (now_ns - self._fps_t0_ns)
            self._fps_t0_ns, self._fps_n0 = now_ns, m.frames


def encode_jpeg(image: Any, quality: int) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".jpg", image, [int(cv2.IMWRITE_JPEG_QUALITY), int(quality)])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return bytes(buf.tobytes())


class Capture(Protocol):
    """What the services need of a capture system: threads here (`CaptureSystem`) or a capture-node process
    (`appliance.nodes.ProcessCapture`)."""

    specs: list[CameraSpec]
    fps_hz: float
    assembler: FrameSetAssembler

    @property
    def running(self) -> bool: ...

    @property
    def detect_dropped(self) -> int:
        """Frames dropped before detection because it fell behind (oldest first); 0 where nothing queues."""
        ...

    @property
    def detect_busy_ns(self) -> tuple[int, ...]:
        """Per capture node: time its detection spent detecting so far; () where detection is not timed apart
        (it runs in the camera threads, or the fusion thread times it)."""
        ...

    @property
    def node_restarts(self) -> int:
        """Times a capture-node process died and was restarted; 0 for in-process threads."""
        ...

    def start(self) -> None: ...

    def stop(self, timeout_s: float = 3.0) -> None: ...

    def wait_first_attempts(self, timeout_s: float) -> bool: ...

    def metrics(self, index: int) -> CameraMetrics: ...

    def settings(self, index: int) -> dict[str, Any]: ...

    def apply_settings(self, index: int, settings: dict[str, Any]) -> dict[str, Any]: ...

    def jpeg(self, index: int, quality: int = 80) -> bytes | None: ...


@dataclass(frozen=True)
class CameraSpec:
    """How to open one camera: URL, backend options (those its config sets), settings, and the capture it joins."""

    url: str
    options: dict[str, Any]
    settings: dict[str, Any]
    context: CaptureContext = field(default_factory=CaptureContext)


class CaptureSystem:
    """All capture threads of a rig and their assembler."""

    def __init__(
        self,
        cameras: Sequence[CameraSpec],
        fps_hz: float,
        opener: Opener,
        detector: Detector | None = None,
        deadline_ms: float = 25.0,
        queue_size: int = 2,
        grab_timeout_s: float = 1.0,
        failures_before_reconnect: int = 3,
        backoff_s: float = 0.5,
        backoff_max_s: float = 10.0,
    ) -> None:
        self.specs = list(cameras)
        self.fps_hz = fps_hz
        self._opener = opener
        self.detector = detector
        """Blob detection in the capture threads (None = in the fusion thread); read at `start()`."""
        self._worker_kwargs: WorkerOptions = {
            "grab_timeout_s": grab_timeout_s,
            "failures_before_reconnect": failures_before_reconnect,
            "backoff_s": backoff_s,
            "backoff_max_s": backoff_max_s,
        }
        self.assembler = FrameSetAssembler(
            len(self.specs), int(1e9 / fps_hz), int(deadline_ms * 1e6), queue_size=queue_size
        )
        self.workers: list[CameraWorker] = []
        self._stopped_metrics: list[CameraMetrics] = [CameraMetrics() for _ in self.specs]
        self._settings = [dict(s.settings) for s in self.specs]

    @property
    def running(self) -> bool:
        return bool(self.workers)

    @property
    def detect_dropped(self) -> int:
        """Always 0: no detection queue here (blobs are found in the grab thread or the fusion thread)."""
        return 0

    @property
    def detect_busy_ns(self) -> tuple[int, ...]:
        """(): no capture node (the fusion thread times detection when it runs there)."""
        return ()

    @property
    def node_restarts(self) -> int:
        """Always 0: no capture-node process."""
        return 0

    def start(self) -> None:
        if self.workers:
            return
        self.assembler.clear()
        self.workers = [
            CameraWorker(
                i,
                spec.url,
                spec.options,
                self._settings[i],
                self._opener,
                self.assembler.add,
                self.assembler.set_expected,
                self.detector,
                **self._worker_kwargs,
                context=spec.context,
            )
            for i, spec in enumerate(self.specs)
        ]
        for w in self.workers:
            w.start()

    def wait_first_attempts(self, timeout_s: float) -> bool:
        """Wait until every camera tried to open once (READY is sent after this)."""
        end = time.monotonic() + timeout_s
        return all(w.first_attempt.wait(max(0.0, end - time.monotonic())) for w in self.workers)

    def stop(self, timeout_s: float = 3.0) -> None:
        workers, self.workers = self.workers, []
        for w in workers:
            w.stop()
        for w in workers:
            w.join(timeout_s)
            if w.is_alive():
                log.warning("capture thread %s did not stop within %.1f s", w.name, timeout_s)
            self._settings[w.index] = dict(w.settings)
            w.metrics.connected = False
            w.metrics.fps_hz = 0.0
            self._stopped_metrics[w.index] = w.metrics

    def metrics(self, index: int) -> CameraMetrics:
        if self.workers:
            return self.workers[index].metrics
        return self._stopped_metrics[index]

    def settings(self, index: int) -> dict[str, Any]:
        return dict(self.workers[index].settings) if self.workers else dict(self._settings[index])

    def threshold(self, index: int) -> int | None:
        """Camera `index`'s detection threshold setting (None = `[detection]`'s), for a detector per frame."""
        if self.workers:
            return self.workers[index].threshold
        t = self._settings[index].get("threshold")
        return None if t is None else int(t)

    def latest(self, index: int) -> Frame | None:
        return self.workers[index].latest if self.workers else None

    def jpeg(self, index: int, quality: int = 80) -> bytes | None:
        """The camera's latest frame as JPEG, or None if there is none."""
        frame = self.latest(index)
        return None if frame is None else encode_jpeg(frame.image, quality)

    def apply_settings(self, index: int, settings: dict[str, Any]) -> dict[str, Any]:
        if self.workers:
            return self.workers[index].request_settings(settings)
        self._settings[index].update(settings)
        return dict(self._settings[index])
