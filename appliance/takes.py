"""Takes: the recordings folder and the thread that writes the take being recorded.

Owns `TakeStore` (one `<id>.mcap` + `<id>.json` sidecar per take: kind, name, id, start time (wall clock, for this
metadata only), rig, duration, frames, drops, state, why it ended, whether the file was finalised, cameras lost and
back during it; ids validated by pattern, every path resolved inside the folder, and a name is a take only when its
sidecar is a take sidecar, so no request can reach another file) and `TakeRecorder` (the `rec` thread: a bounded
drop-oldest queue from the pipeline into `appliance.recording.record_frame_set`; checks free space before and
during the take and stops cleanly when the disk fills, ENOSPC included).
A sidecar is padded to a fixed size when first written and rewritten atomically (temporary file + rename); when
that fails (a full disk) it is overwritten in place inside the space it already holds, so it tells the truth even
then, and no temporary file is left. While a take records, a hidden reserve file (`RESERVE_BYTES`) holds disk
space for its end: freed before the file is closed, it gives the last chunk and the summary room on a disk that
another program filled. NOT here: the MCAP layout and its time rule (`appliance.recording`).
"""

from __future__ import annotations

import errno
import json
import logging
import os
import re
import shutil
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import suppress
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Protocol

from appliance.recording import FrameSetWriter, record_frame_set
from mvcap.errors import ConfigError, RecordingError
from mvcap.messages import Blobs2D, FusedFrame, LocalTracks, RigidBodyPose

log = logging.getLogger(__name__)

_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{0,95}$")
_SLUG_RE = re.compile(r"[^A-Za-z0-9_-]+")
EXPORT_FORMATS = ("c3d", "trc", "csv")

SIDECAR_KIND = "mvcap take"  # `kind` of every take sidecar (older sidecars: recognised by id and state)
MIN_FREE_FLOOR_BYTES = 1 << 20  # a take stops below this free, whatever recording.min_free_mb says
RESERVE_BYTES = 1 << 20  # set aside while a take records (`TakeStore.make_reserve`), freed for its end
MAX_CAMERA_EVENTS = 64  # camera lost / back events kept in a sidecar (more are counted)
_SIDECAR_SLACK_BYTES = 16384  # room a sidecar keeps for what it gains by the end of the take
_MAX_TEXT = 1000  # characters of an error message kept in a sidecar

STATE_RECORDING = "recording"
STATE_FINISHED = "finished"
STATE_DISK_FULL = "stopped: disk full"
STATE_FAILED = "failed"
STATE_INTERRUPTED = "interrupted"  # the process died during the take; `mvcap recover` repairs the file


class DiskFullError(RecordingError, OSError):
    """Not enough free space in the recordings folder."""


class TakeNotFoundError(RecordingError, LookupError):
    """No take with that id."""


class RecordedFrame(Protocol):
    """What the recorder needs of a `LiveFrame` (its `fused.timestamps_ns` holds the pipeline's stamps)."""

    @property
    def fused(self) -> FusedFrame: ...

    @property
    def blobs(self) -> tuple[Blobs2D, ...]: ...

    @property
    def local_tracks(self) -> tuple[LocalTracks, ...]: ...

    @property
    def stats(self) -> Mapping[str, object]: ...

    @property
    def bodies(self) -> tuple[RigidBodyPose, ...]: ...


class Writer(FrameSetWriter, Protocol):
    """What the recorder needs of `appliance.recording.RecordingWriter`."""

    def close(self) -> None: ...


def free_bytes(folder: Path) -> int:
    return int(shutil.disk_usage(folder).free)


def is_take_sidecar(meta: object, take_id: str) -> bool:
    """A take's sidecar names itself and has a state; any other JSON file (a rig, a config) is not one."""
    if not isinstance(meta, dict) or meta.get("id") != take_id or not isinstance(meta.get("state"), str):
        return False
    return bool(meta.get("kind", SIDECAR_KIND) == SIDECAR_KIND)


def _padded_size(n: int, existing: int) -> int:
    return max(existing, -(-(n + _SIDECAR_SLACK_BYTES) // 4096) * 4096)


class TakeStore:
    """The recordings folder: takes only."""

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder)

    def ensure(self) -> None:
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise ConfigError(
                f"recordings folder {self.folder}: cannot create it ({err.strerror}); set recording.folder"
            ) from err
        if not os.access(self.folder, os.W_OK | os.X_OK):
            raise ConfigError(
                f"recordings folder {self.folder}: not writable by this user; set recording.folder"
            )
        # left by a process killed while writing a sidecar, or during a take
        for tmp in (*self.folder.glob("*.json.tmp"), *self.folder.glob(".*.reserve")):
            with suppress(OSError):
                tmp.unlink()

    def make_reserve(self, take_id: str, size_bytes: int) -> Path:
        """Set `size_bytes` of disk aside for take `take_id` (a hidden file no take id can name): freed when the
        take ends, it gives the last chunk and the summary room on a disk that filled. `OSError` if no room."""
        path = self.folder / f".{take_id}.reserve"
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            try:
                os.posix_fallocate(fd, 0, size_bytes)
            finally:
                os.close(fd)
        except OSError:
            with suppress(OSError):
                path.unlink()
            raise
        return path

    def _path(self, take_id: str, suffix: str) -> Path:
        if not _ID_RE.fullmatch(take_id):
            raise TakeNotFoundError(f"take id {take_id!r} is not valid (letters, digits, '-' and '_' only)")
        root = self.folder.resolve()
        path = (root / f"{take_id}{suffix}").resolve()
        if path.parent != root:
            raise TakeNotFoundError(f"take id {take_id!r} does not name a file in the recordings folder")
        return path

    def mcap_path(self, take_id: str) -> Path:
        return self._path(take_id, ".mcap")

    def meta_path(self, take_id: str) -> Path:
        return self._path(take_id, ".json")

    def export_path(self, take_id: str, fmt: str) -> Path:
        if fmt not in EXPORT_FORMATS:
            raise ConfigError(f"export format {fmt!r} is not one of {', '.join(EXPORT_FORMATS)}")
        return self._path(take_id, f".{fmt}")

    def new_id(self, name: str) -> str:
        slug = _SLUG_RE.sub("-", name).strip("-_")[:48] or "take"
        base = f"{datetime.now(UTC):%Y%m%d-%H%M%S}-{slug}"
        take_id, n = base, 1
        while self.meta_path(take_id).exists() or self.mcap_path(take_id).exists():
            n += 1
            take_id = f"{base}-{n}"
        return take_id

    def write_meta(self, meta: dict[str, Any]) -> None:
        """Write a take's sidecar: atomically, else (the disk is full) in place; raises `OSError` if neither."""
        path = self.meta_path(str(meta["id"]))
        data = json.dumps(meta, indent=2).encode("utf-8")
        try:
            existing = path.stat().st_size
        except FileNotFoundError:
            existing = 0
        tmp = path.with_name(path.name + ".tmp")
        try:
            with open(tmp, "wb") as f:
                f.write(data.ljust(_padded_size(len(data), existing)))  # JSON allows trailing blanks
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
            return
        except OSError as err:
            with suppress(OSError):
                tmp.unlink()
            if len(data) > existing:
                raise
            log.warning("take %s: sidecar rewritten in place (%s)", meta["id"], err.strerror or err)
        with open(path, "r+b") as f:  # no new blocks: the padded file already holds them
            f.write(data.ljust(existing))
            f.flush()
            os.fsync(f.fileno())

    def read_meta(self, take_id: str) -> dict[str, Any]:
        path = self.meta_path(take_id)
        try:
            meta: object = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError as err:
            raise TakeNotFoundError(f"no take {take_id!r} in {self.folder}") from err
        except (OSError, ValueError) as err:
            raise RecordingError(f"{path}: take metadata cannot be read ({err})") from err
        if not is_take_sidecar(meta, take_id):
            raise TakeNotFoundError(
                f"no take {take_id!r} in {self.folder} ({path.name} is not a take sidecar)"
            )
        assert isinstance(meta, dict)
        mcap = self.mcap_path(take_id)
        meta["size_bytes"] = mcap.stat().st_size if mcap.exists() else 0
        return meta

    def ids(self) -> Iterator[str]:
        if not self.folder.is_dir():
            return
        for p in sorted(self.folder.glob("*.json")):
            if _ID_RE.fullmatch(p.stem):
                yield p.stem

    def list(self) -> list[dict[str, Any]]:
        out = []
        for take_id in self.ids():
            try:
                out.append(self.read_meta(take_id))
            except TakeNotFoundError as err:
                log.debug("not a take: %s", err)
            except RecordingError as err:
                log.warning("skipping take %s: %s", take_id, err)
        return out

    def delete(self, take_id: str) -> None:
        self.read_meta(take_id)  # raises if unknown or not a take
        self.remove_files(take_id)

    def remove_files(self, take_id: str) -> None:
        """Remove every file of a take (also one whose sidecar is missing, as after a take that never opened)."""
        for suffix in (".mcap", ".json", ".json.tmp", *(f".{f}" for f in EXPORT_FORMATS)):
            with suppress(FileNotFoundError):
                self._path(take_id, suffix).unlink()

    def mark_interrupted(self, active: set[str]) -> None:
        """Takes left in state 'recording' by a process that died are 'interrupted'."""
        for meta in self.list():
            if meta.get("state") == STATE_RECORDING and meta["id"] not in active:
                meta["state"] = STATE_INTERRUPTED
                meta["error"] = (
                    f"mvcap stopped during the take; run `mvcap recover {self.mcap_path(meta['id'])}`"
                )
                meta["reason"] = "mvcap stopped during the take (killed, crashed or lost power)"
                meta["finalised"] = False
                meta.pop("size_bytes", None)
                try:
                    self.write_meta(meta)
                except OSError as err:
                    log.warning("take %s: cannot mark it interrupted: %s", meta["id"], err)


@dataclass
class TakeStats:
    frames: int = 0
    drops: int = 0
    messages: int = 0
    first_exposure_ns: int | None = None
    last_exposure_ns: int | None = None

    @property
    def duration_s(self) -> float:
        if self.first_exposure_ns is None or self.last_exposure_ns is None:
            return 0.0
        return (self.last_exposure_ns - self.first_exposure_ns) / 1e9


CameraStates = Callable[[], Sequence[tuple[str, str, bool]]]
"""camera_states() -> (name, url, connected) of every camera of the capture, rig order."""


class TakeRecorder(threading.Thread):
    """Writes one take on its own thread from a bounded queue; finalises the file on `stop()`.

    However the take ends (`stop()`, disk full, a write error, the appliance closing), the sidecar says so: state,
    `reason`, frames, `finalised` (the MCAP file is complete; else `mvcap recover` repairs it) and the cameras lost
    and back during the take (`camera_events`, seconds from the start).
    """

    def __init__(
        self,
        store: TakeStore,
        meta: dict[str, Any],
        writer_factory: Callable[[Path], Writer],
        queue_size: int = 4096,
        min_free_bytes: int = 0,
        blobs: bool = True,
        local_tracks: bool = True,
        on_end: Callable[[TakeRecorder], None] | None = None,
        camera_states: CameraStates | None = None,
        reserve: Path | None = None,
    ) -> None:
        super().__init__(name="rec", daemon=True)
        self.reserve = reserve  # `TakeStore.make_reserve`: freed before the file is closed
        self.store = store
        self.meta = dict(meta)
        self.take_id = str(meta["id"])
        self._factory = writer_factory
        self._queue: deque[RecordedFrame] = deque(maxlen=queue_size)
        self._cond = threading.Condition()
        self._stopping = False
        self._stop_reason = "stopped by request"
        self._min_free = min_free_bytes
        self._blobs = blobs
        self._local_tracks = local_tracks
        self._on_end = on_end
        self._camera_states = camera_states
        self._connected: dict[str, bool] = {}
        self._t0_ns = time.monotonic_ns()
        self.stats = TakeStats()
        self.state = STATE_RECORDING
        self.error: str | None = None
        self.reason: str | None = None
        self.finalised: bool | None = None  # None while recording
        self.camera_events: list[dict[str, Any]] = []
        self.camera_events_dropped = 0
        self.opened = threading.Event()
        self.open_failed = False  # the writer could not be created: nothing was recorded
        self._write_failed = False

    def submit(self, frame: RecordedFrame) -> None:
        """Called by the pipeline thread; never blocks (drops the oldest queued frame when full)."""
        with self._cond:
            if self._stopping:
                return
            if len(self._queue) == self._queue.maxlen:
                self.stats.drops += 1
            self._queue.append(frame)
            self._cond.notify()

    def stop(self, timeout_s: float = 30.0, reason: str = "stopped by request") -> None:
        with self._cond:
            if not self._stopping:
                self._stop_reason = reason
            self._stopping = True
            self._cond.notify()
        if self.is_alive() and threading.current_thread() is not self:
            self.join(timeout_s)

    def _next(self) -> RecordedFrame | None:
        with self._cond:
            while not self._queue and not self._stopping:
                self._cond.wait(0.2)
                if not self._queue:
                    return None  # periodic wake-up: check the disk and the cameras
            return self._queue.popleft() if self._queue else None

    def run(self) -> None:
        path = self.store.mcap_path(self.take_id)
        writer: Writer | None = None
        try:
            try:
                writer = self._factory(path)
            except Exception:
                self.open_failed = True
                raise
            self.opened.set()
            self._loop(writer)
        except OSError as err:
            self._write_failed = writer is not None
            self._end_on_os_error(err)
        except Exception as err:  # any writer failure ends the take with a reason the status shows
            self._write_failed = writer is not None
            if isinstance(err.__cause__, OSError):  # an OS error the writer wrapped (RecordingError)
                self._end_on_os_error(err.__cause__)
            else:
                log.exception("take %s failed", self.take_id)
                self.state, self.error = STATE_FAILED, _clip(str(err))
                self.reason = f"the take failed: {self.error}"
        finally:
            self.opened.set()
            self._release_reserve()
            self._close(writer)
            with self._cond:
                self._stopping = True
                self._queue.clear()
            if not self.open_failed:  # a take that never opened leaves no files (its caller removes them)
                self.write_meta()
            if self._on_end is not None:
                self._on_end(self)

    def _loop(self, writer: Writer) -> None:
        last_check = time.monotonic()
        self._watch_cameras()
        while True:
            item = self._next()
            if item is not None:
                self._write(writer, item)
            elif self._stopping:
                return
            if time.monotonic() - last_check >= 0.2:
                last_check = time.monotonic()
                self._watch_cameras()
                free = free_bytes(self.store.folder)
                if free < self._min_free:
                    self.state = STATE_DISK_FULL
                    self.error = f"only {free / 1e6:.1f} MB free in {self.store.folder}; the take was stopped"
                    self.reason = f"disk full: {self.error}"
                    log.warning("take %s: %s", self.take_id, self.error)
                    return

    def _release_reserve(self) -> None:
        if self.reserve is not None:
            with suppress(OSError):
                self.reserve.unlink()
            self.reserve = None

    def _watch_cameras(self) -> None:
        """Note each camera lost or back since the last look (every 0.2 s), with its time in the take."""
        if self._camera_states is None:
            return
        t_s = round((time.monotonic_ns() - self._t0_ns) / 1e9, 2)
        try:
            states = self._camera_states()
        except Exception as err:  # the status is the capture's business; the take goes on
            log.debug("take %s: camera states unavailable: %s", self.take_id, err)
            return
        for name, url, connected in states:
            was = self._connected.get(url, True)  # a camera missing at the start is "lost" at 0 s
            self._connected[url] = connected
            if connected == was:
                continue
            event = "back" if connected else "lost"
            if len(self.camera_events) < MAX_CAMERA_EVENTS:
                self.camera_events.append({"camera": name, "url": url, "event": event, "t_s": t_s})
            else:
                self.camera_events_dropped += 1
            log.info("take %s: camera %s (%s) %s at %.2f s", self.take_id, name, url, event, t_s)

    def _write(self, writer: Writer, item: RecordedFrame) -> None:
        f = item.fused
        t_exp = f.timestamps_ns["exposure"]  # the set's sensor time, as the tracker stepped with it
        blobs = item.blobs if self._blobs else ()
        local_tracks = item.local_tracks if self._local_tracks else ()
        record_frame_set(writer, t_exp, f, blobs, local_tracks, item.stats, item.bodies)
        s = self.stats
        s.frames += 1
        if s.first_exposure_ns is None:
            s.first_exposure_ns = t_exp
        s.last_exposure_ns = t_exp

    def _end_on_os_error(self, err: OSError) -> None:
        path = self.store.mcap_path(self.take_id)
        if err.errno == errno.ENOSPC:
            self.state = STATE_DISK_FULL
            self.error = f"disk full while writing {path}; the take was stopped"
            self.reason = "disk full: the disk filled while writing (ENOSPC)"
        else:
            self.state = STATE_FAILED
            self.error = _clip(f"cannot write {path}: {err}")
            self.reason = f"write error: {err.strerror or err}"
        log.warning("take %s: %s", self.take_id, self.error)

    def _close(self, writer: Writer | None) -> None:
        if writer is None:
            return
        closed = False
        try:
            writer.close()
            closed = True
        except OSError as err:
            if self.state == STATE_RECORDING:
                self._end_on_os_error(err)
        except Exception as err:  # any failure to finalise: the file is left for `mvcap recover`
            log.warning("take %s: cannot finalise the file: %s", self.take_id, err)
            if self.state == STATE_RECORDING:
                self.state, self.error = STATE_FAILED, _clip(f"cannot finalise the file: {err}")
                self.reason = f"the take failed: {self.error}"
        self.finalised = closed and not self._write_failed
        if self.state == STATE_RECORDING:
            self.state = STATE_FINISHED
            self.reason = self._stop_reason
        if not self.finalised:
            hint = f"the file is not finalised; run `mvcap recover {self.store.mcap_path(self.take_id)}`"
            self.error = f"{self.error}; {hint}" if self.error else hint

    def summary(self) -> dict[str, Any]:
        s = self.stats
        return {
            "kind": SIDECAR_KIND,
            **self.meta,
            "state": self.state,
            "error": self.error,
            "reason": self.reason,
            "finalised": self.finalised,
            "duration_s": round(s.duration_s, 3),
            "frames": s.frames,
            "drops": s.drops,
            "camera_events": [dict(e) for e in self.camera_events],
            "camera_events_dropped": self.camera_events_dropped,
        }

    def write_meta(self) -> bool:
        """Write the sidecar; False (logged) if even the in-place rewrite failed."""
        try:
            self.store.write_meta(self.summary())
            return True
        except OSError as err:
            log.warning("take %s: cannot write its metadata: %s", self.take_id, err)
            return False


def _clip(text: str) -> str:
    return text if len(text) <= _MAX_TEXT else text[: _MAX_TEXT - 1] + "…"
