"""Takes: the recordings folder and the thread that writes the take being recorded.

Owns `TakeStore` (one `<id>.mcap` + `<id>.json` sidecar per take: name, id, start time (wall clock, for this
metadata only), rig, duration, frames, drops, state; ids validated and every path resolved inside the folder,
so no request can reach outside it) and `TakeRecorder` (the `rec` thread: a bounded drop-oldest queue from the
pipeline into `appliance.recording.RecordingWriter`; checks free space before and during the take and stops
cleanly when the disk fills, ENOSPC included). NOT here: the MCAP layout (`appliance.recording`).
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
from collections.abc import Callable, Iterator
from contextlib import suppress
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Protocol

from mvcap.errors import ConfigError, RecordingError
from mvcap.messages import Blobs2D, FusedFrame, LocalTracks

log = logging.getLogger(__name__)

_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{0,95}$")
_SLUG_RE = re.compile(r"[^A-Za-z0-9_-]+")
EXPORT_FORMATS = ("c3d", "trc", "csv")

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
    """What the recorder needs of a `LiveFrame`."""

    @property
    def fused(self) -> FusedFrame: ...

    @property
    def blobs(self) -> tuple[Blobs2D, ...]: ...

    @property
    def local_tracks(self) -> tuple[LocalTracks, ...]: ...

    @property
    def stats(self) -> dict[str, Any]: ...


class Writer(Protocol):
    """What the recorder needs of `appliance.recording.RecordingWriter`."""

    def write_blobs(self, b: Blobs2D, log_time_ns: int, publish_time_ns: int) -> None: ...

    def write_local_tracks(self, t: LocalTracks, log_time_ns: int, publish_time_ns: int) -> None: ...

    def write_fused(self, f: FusedFrame, log_time_ns: int, publish_time_ns: int) -> None: ...

    def write_frameset(self, stats: dict[str, Any], log_time_ns: int) -> None: ...

    def close(self) -> None: ...


def free_bytes(folder: Path) -> int:
    return int(shutil.disk_usage(folder).free)


class TakeStore:
    """The recordings folder."""

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder)

    def ensure(self) -> None:
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise ConfigError(
                f"recordings folder {self.folder}: cannot create it ({err.strerror}); set recording.folder"
            ) from err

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
        path = self.meta_path(str(meta["id"]))
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(meta, indent=2), encoding="utf-8")
        os.replace(tmp, path)

    def read_meta(self, take_id: str) -> dict[str, Any]:
        path = self.meta_path(take_id)
        try:
            meta: dict[str, Any] = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError as err:
            raise TakeNotFoundError(f"no take {take_id!r} in {self.folder}") from err
        except (OSError, ValueError) as err:
            raise RecordingError(f"{path}: take metadata cannot be read ({err})") from err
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
            except RecordingError as err:
                log.warning("skipping take %s: %s", take_id, err)
        return out

    def delete(self, take_id: str) -> None:
        self.read_meta(take_id)  # raises if unknown
        for suffix in (".mcap", ".json", *(f".{f}" for f in EXPORT_FORMATS)):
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
                meta.pop("size_bytes", None)
                self.write_meta(meta)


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


class TakeRecorder(threading.Thread):
    """Writes one take on its own thread from a bounded queue; finalises the file on `stop()`."""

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
    ) -> None:
        super().__init__(name="rec", daemon=True)
        self.store = store
        self.meta = dict(meta)
        self.take_id = str(meta["id"])
        self._factory = writer_factory
        self._queue: deque[RecordedFrame] = deque(maxlen=queue_size)
        self._cond = threading.Condition()
        self._stopping = False
        self._min_free = min_free_bytes
        self._blobs = blobs
        self._local_tracks = local_tracks
        self._on_end = on_end
        self.stats = TakeStats()
        self.state = STATE_RECORDING
        self.error: str | None = None
        self.opened = threading.Event()

    def submit(self, frame: RecordedFrame) -> None:
        """Called by the pipeline thread; never blocks (drops the oldest queued frame when full)."""
        with self._cond:
            if self._stopping:
                return
            if len(self._queue) == self._queue.maxlen:
                self.stats.drops += 1
            self._queue.append(frame)
            self._cond.notify()

    def stop(self, timeout_s: float = 30.0) -> None:
        with self._cond:
            self._stopping = True
            self._cond.notify()
        if self.is_alive() and threading.current_thread() is not self:
            self.join(timeout_s)

    def _next(self) -> RecordedFrame | None:
        with self._cond:
            while not self._queue and not self._stopping:
                self._cond.wait(0.5)
                if not self._queue:
                    return None  # periodic wake-up: check the disk
            return self._queue.popleft() if self._queue else None

    def run(self) -> None:
        path = self.store.mcap_path(self.take_id)
        writer: Writer | None = None
        try:
            writer = self._factory(path)
            self.opened.set()
            self._loop(writer)
        except OSError as err:
            self._end_on_os_error(err)
        except Exception as err:  # any writer failure ends the take with a reason the status shows
            log.exception("take %s failed", self.take_id)
            self.state, self.error = STATE_FAILED, str(err)
        finally:
            self.opened.set()
            self._close(writer)
            with self._cond:
                self._stopping = True
                self._queue.clear()
            self.write_meta()
            if self._on_end is not None:
                self._on_end(self)

    def _loop(self, writer: Writer) -> None:
        last_check = time.monotonic()
        while True:
            item = self._next()
            if item is not None:
                self._write(writer, item)
            elif self._stopping:
                return
            if time.monotonic() - last_check >= 0.5:
                last_check = time.monotonic()
                free = free_bytes(self.store.folder)
                if free < self._min_free:
                    self.state = STATE_DISK_FULL
                    self.error = f"only {free / 1e6:.0f} MB free in {self.store.folder}; the take was stopped"
                    log.warning("take %s: %s", self.take_id, self.error)
                    return

    def _write(self, writer: Writer, item: RecordedFrame) -> None:
        f = item.fused
        t_host = f.timestamps_ns.get("grab", 0)
        t_exp = f.timestamps_ns.get("exposure", t_host)
        writer.write_frameset(item.stats, t_host)
        if self._blobs:
            for b in item.blobs:
                writer.write_blobs(b, t_host, b.t_ns)
        if self._local_tracks:
            for lt in item.local_tracks:
                writer.write_local_tracks(lt, t_host, t_exp)
        writer.write_fused(f, f.timestamps_ns.get("fused", t_host), t_exp)
        s = self.stats
        s.frames += 1
        if s.first_exposure_ns is None:
            s.first_exposure_ns = t_exp
        s.last_exposure_ns = t_exp

    def _end_on_os_error(self, err: OSError) -> None:
        if err.errno == errno.ENOSPC:
            self.state = STATE_DISK_FULL
            self.error = f"disk full while writing {self.store.mcap_path(self.take_id)}; the take was stopped"
        else:
            self.state = STATE_FAILED
            self.error = f"cannot write {self.store.mcap_path(self.take_id)}: {err}"
        log.warning("take %s: %s", self.take_id, self.error)

    def _close(self, writer: Writer | None) -> None:
        if writer is None:
            return
        try:
            writer.close()
        except OSError as err:
            if self.state == STATE_RECORDING:
                self._end_on_os_error(err)
        if self.state == STATE_RECORDING:
            self.state = STATE_FINISHED

    def summary(self) -> dict[str, Any]:
        s = self.stats
        return {
            **self.meta,
            "state": self.state,
            "error": self.error,
            "duration_s": round(s.duration_s, 3),
            "frames": s.frames,
            "drops": s.drops,
        }

    def write_meta(self) -> None:
        try:
            self.store.write_meta(self.summary())
        except OSError as err:
            log.warning("take %s: cannot write its metadata: %s", self.take_id, err)
