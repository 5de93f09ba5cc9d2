"""The real-time pipeline thread (`fusion`): frame set → (detection) → subsystems → fusion → bus and take.

Owns `Pipeline` (pulls ordered `FrameSet`s from the assembler, detects blobs for frames not detected in their
capture thread, runs the tracker, stamps the frame's monotonic timestamps — exposure, grab, detected, fused —
publishes a `LiveFrame` on the bus, hands it to the active take, pings the systemd watchdog while it makes
progress, and keeps rate and latency figures and the busy time of each stage it runs, of `STAGES`), `LiveFrame`
(one fused frame and its JSON, built once and shared by every WebSocket client; the `sent` stamp is taken when it
is first serialised) and `LatencyWindow`.
NOT here: capture threads (`appliance.capture`), writing files (`appliance.takes`), HTTP (`web`).
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Protocol, TypedDict

import numpy as np
from numpy.typing import NDArray

from appliance import sdnotify
from appliance.capture import Detector, FrameSet, FrameSetAssembler, FrameSetStats
from mvcap.messages import Blobs2D, BodyStatus, FusedFrame, LocalTracks, RigidBodyPose

log = logging.getLogger(__name__)

STAMP_KEYS = ("exposure", "grab", "detected", "fused", "sent")


class Fuser(Protocol):
    """What the pipeline needs of `fusion.tracker.Tracker`."""

    def step(self, blobs: Sequence[Blobs2D], frame_index: int, t_ns: int) -> FusedFrame: ...

    @property
    def last_local_tracks(self) -> list[LocalTracks]: ...

    def reset(self) -> None: ...


class BodyTracking(Protocol):
    """What the pipeline needs of the post-fusion rigid-body stage (`appliance.rigid_service.BodyStage`)."""

    def step(self, fused: FusedFrame, t_ns: int) -> tuple[RigidBodyPose, ...]: ...

    def reset(self) -> None: ...


class LatencyWindow:
    """The last `size` latencies (ns) in a ring buffer; percentiles on demand. One writer thread."""

    def __init__(self, size: int = 4096) -> None:
        self._buf = np.zeros(size, dtype=np.int64)
        self._n = 0

    def add(self, value_ns: int) -> None:
        self._buf[self._n % self._buf.size] = value_ns
        self._n += 1

    def summary_ms(self) -> dict[str, float | int]:
        n = min(self._n, self._buf.size)
        if n == 0:
            return {"n": 0}
        vals = self._buf[:n].astype(np.float64) / 1e6
        p50, p90, p99 = np.percentile(vals, [50, 90, 99])
        return {
            "n": n,
            "p50_ms": round(p50, 3),
            "p90_ms": round(p90, 3),
            "p99_ms": round(p99, 3),
            "max_ms": round(float(vals.max()), 3),
        }


_QUOTED: dict[str, str] = {}  # marker label → its JSON string (labels repeat frame after frame)
_QUOTED_MAX = 4096


def _rows(a: NDArray[np.float64], decimals: int) -> list[Any]:
    return np.round(a, decimals).tolist()  # type: ignore[no-any-return]


MarkerJson = TypedDict(
    "MarkerJson", {"id": int, "label": str, "p": list[float], "v": list[float], "class": int}
)
"""One acquired marker as the live view sends it: id, label, p (mm), v (mm/s), `MarkerClass`."""


class BodyJson(TypedDict):
    """One rigid body as the live view sends it (docs/live.md): name, status (measured, predicted, lost), p
    (mm), q (x, y, z, w), RMS marker residual (mm) and the fused marker IDs used."""

    name: str
    status: str
    p: list[float] | None
    q: list[float] | None
    rms_mm: float | None
    markers: list[int]


def body_json(pose: RigidBodyPose) -> BodyJson:
    lost = pose.status == BodyStatus.LOST
    return {
        "name": pose.name,
        "status": pose.status.name.lower(),
        "p": None if lost else _rows(pose.p_mm, 2),
        "q": None if lost else _rows(pose.q_xyzw, 6),
        "rms_mm": round(pose.rms_mm, 3) if pose.status == BodyStatus.MEASURED else None,
        "markers": pose.marker_ids.tolist(),
    }


@dataclass(eq=False)
class LiveFrame:
    """One fused frame as the live view sends it; `to_json` is built once per variant and cached."""

    fused: FusedFrame
    blobs: tuple[Blobs2D, ...]
    local_tracks: tuple[LocalTracks, ...]
    stats: FrameSetStats
    timestamps_ns: dict[str, int]
    on_sent: Callable[[LiveFrame], None] | None = None
    bodies: tuple[RigidBodyPose, ...] = ()
    _json: dict[bool, str] = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    @property
    def frame_index(self) -> int:
        return self.fused.frame_index

    def _marker_rows(self) -> list[tuple[int, str, list[float], list[float], int]]:
        """(id, label, p mm, v mm/s, class) of each acquired marker, rounded as the live view sends them."""
        f = self.fused
        ok = np.flatnonzero(np.all(np.isfinite(f.p_mm), axis=1))
        p = _rows(f.p_mm[ok], 2)
        v = _rows(np.nan_to_num(f.v_mm_s[ok]), 1)
        ids = f.ids[ok].tolist()
        cls = f.marker_class[ok].tolist()
        labels = f.labels
        return [
            (ids[j], labels[i] if i < len(labels) else str(ids[j]), p[j], v[j], cls[j])
            for j, i in enumerate(ok.tolist())
        ]

    def markers(self) -> list[MarkerJson]:
        """Acquired markers: id, label, p (mm), v (mm/s), class."""
        return [
            {"id": i, "label": name, "p": p, "v": v, "class": c} for i, name, p, v, c in self._marker_rows()
        ]

    def markers_json(self) -> str:
        """`json.dumps(self.markers(), separators=(",", ":"))`, the same text, written directly (2.75× faster:
        at 240 fps the dicts and the encoder were a tenth of the main process's GIL time). The
        floats are `markers()`' own (np.round, finite), written by repr as json writes them."""
        quoted = _QUOTED
        parts = []
        for i, name, (x, y, z), (a, b, c), k in self._marker_rows():
            q = quoted.get(name)
            if q is None:
                q = json.dumps(name)
                if len(quoted) < _QUOTED_MAX:  # bounded: IDs without a label are new names for ever
                    quoted[name] = q
            parts.append(
                f'{{"id":{i},"label":{q},"p":[{x!r},{y!r},{z!r}],"v":[{a!r},{b!r},{c!r}],"class":{k}}}'
            )
        return "[" + ",".join(parts) + "]"

    def to_json(self, include_blobs: bool = False) -> str:
        with self._lock:
            text = self._json.get(include_blobs)
            if text is not None:
                return text
            first = not self._json
            if first:
                self.timestamps_ns["sent"] = time.monotonic_ns()
            rest: dict[str, Any] = {
                "bodies": [body_json(b) for b in self.bodies],
                "timestamps_ns": self.timestamps_ns,
                "set": {k: self.stats[k] for k in ("cameras", "missing", "spread_ns", "complete")},
            }
            if include_blobs:
                rest["blobs"] = [
                    {
                        "camera": b.camera_id,
                        "xy_px": _rows(b.xy_px, 2),
                        "radius_px": np.round(b.radius_px, 2).tolist(),
                    }
                    for b in self.blobs
                ]
            # {"frame", "markers", then the rest}: the text json.dumps of the whole dict gives
            tail = json.dumps(rest, separators=(",", ":"))
            text = f'{{"frame":{self.frame_index},"markers":{self.markers_json()},{tail[1:]}'
            self._json[include_blobs] = text
        if first and self.on_sent is not None:
            self.on_sent(self)
        return text


STAGES = ("capture", "detection", "fusion", "publish")
"""The stages a frame set passes, in order: capture (grab, in the capture threads or nodes), detection (in the
nodes, the capture threads or this thread), fusion (the tracker, and the frame-set observers), publish (the live
bus, the take)."""
THREAD_STAGES = ("detection", "fusion", "publish")
"""The stages whose busy time the fusion thread measures (detection only counts when it runs here)."""


def _zero_stages() -> dict[str, int]:
    return dict.fromkeys(THREAD_STAGES, 0)


@dataclass
class PipelineMetrics:
    sets: int = 0
    fused: int = 0
    errors: int = 0
    fps_hz: float = 0.0
    last_error: str | None = None
    last_frame: int = -1
    heartbeat_ns: int = 0
    busy_ns: dict[str, int] = field(default_factory=_zero_stages)
    """Cumulative time the fusion thread spent in each of `THREAD_STAGES` (a writer: the fusion thread)."""
    stale: int = 0
    """Frame sets dropped unfused because they were older than `max_set_age_ns` when their turn came."""
    max_sets_behind: int = 0
    """Most frame sets ever assembled after the one whose fusion starts (bounded by the queue: older ones are
    dropped, not queued)."""


class Pipeline(threading.Thread):
    """The fusion thread. Runs for the appliance's lifetime; idles (and keeps pinging) while capture is off."""

    def __init__(
        self,
        assembler: FrameSetAssembler,
        tracker: Fuser,
        publish: Callable[[LiveFrame], None],
        detector: Detector | None = None,
        max_set_age_ns: int | None = None,
        deadline_ns: int = 0,
        bodies: BodyTracking | None = None,
    ) -> None:
        super().__init__(name="fusion", daemon=True)
        self.bodies = bodies  # rigid bodies, tracked after fusion (appliance.rigid_service.BodyStage)
        self.assembler = assembler
        self.tracker = tracker
        self._publish = publish
        self._detector = detector
        self._max_age_ns = max_set_age_ns  # None: sets are fused however old
        self._deadline_ns = deadline_ns  # the extra age of a set emitted incomplete at its deadline
        self.sink: Callable[[LiveFrame], None] | None = None
        # Called with every frame set's blobs in the fusion thread (e.g. the wand capture of calibration).
        self.frameset_observers: list[Callable[[Sequence[Blobs2D]], None]] = []
        self._next_tracker: Fuser | None = None
        self.metrics = PipelineMetrics()
        self.latest: LiveFrame | None = None
        self.latency_fused = LatencyWindow()  # exposure → fused
        self.latency_sent = LatencyWindow()  # exposure → first serialised for the live view
        self._stop_event = threading.Event()
        self._reset_event = threading.Event()
        self._watchdog_s = sdnotify.watchdog_interval_s()
        self._last_ping_ns = 0
        self._fps_t0_ns = 0
        self._fps_n0 = 0

    def stop(self) -> None:
        self._stop_event.set()

    def reset(self) -> None:
        """Forget tracks (capture restarted); done in the fusion thread before the next set."""
        self._reset_event.set()

    def replace_tracker(self, tracker: Fuser) -> None:
        """Swap in a tracker (a newly applied rig); done in the fusion thread before the next set."""
        self._next_tracker = tracker

    def run(self) -> None:
        while not self._stop_event.is_set():
            self._heartbeat()
            fs = self.assembler.get(0.2)
            if self._next_tracker is not None:
                self.tracker, self._next_tracker = self._next_tracker, None
            if self._reset_event.is_set():
                self._reset_event.clear()
                self.tracker.reset()
                if self.bodies is not None:
                    self.bodies.reset()
            if fs is None:
                continue
            if self._too_old(fs):
                self.metrics.stale += 1  # a late set is worth nothing to a live client: drop it, counted
                continue
            try:
                self._process(fs)
            except Exception as err:  # a bad frame set must not stop the appliance; counted and shown
                self.metrics.errors += 1
                if self.metrics.last_error is None:
                    log.exception("fusion failed on frame set %d", fs.index)
                self.metrics.last_error = f"frame {fs.index}: {err}"

    def _too_old(self, fs: FrameSet) -> bool:
        """Whether the set's last frame was grabbed more than `max_set_age_ns` ago (plus the set deadline for a
        set emitted incomplete at it)."""
        if self._max_age_ns is None:
            return False
        limit = self._max_age_ns + (0 if fs.complete else self._deadline_ns)
        return time.monotonic_ns() - fs.t_grab_ns > limit

    def _heartbeat(self) -> None:
        now = time.monotonic_ns()
        self.metrics.heartbeat_ns = now
        if self._watchdog_s is not None and now - self._last_ping_ns >= self._watchdog_s * 1e9:
            sdnotify.notify("WATCHDOG=1")
            self._last_ping_ns = now

    def _blobs(self, fs: FrameSet) -> tuple[Blobs2D, ...]:
        out = []
        for i, cf in enumerate(fs.frames):
            if cf is None:
                continue  # the tracker treats a camera without blobs as seeing nothing
            b = cf.blobs
            if b is None:
                assert self._detector is not None, "no detector configured for frames without blobs"
                b = self._detector(i, cf.frame, fs.index)
            elif b.frame_index != fs.index:
                b = replace(b, frame_index=fs.index)
            out.append(b)
        return tuple(out)

    def _process(self, fs: FrameSet) -> None:
        m = self.metrics
        m.sets += 1
        m.max_sets_behind = max(m.max_sets_behind, self.assembler.emitted - 1 - fs.serial)
        t_start = time.monotonic_ns()
        blobs = self._blobs(fs)
        t_blobs = time.monotonic_ns()
        for observe in self.frameset_observers:
            observe(blobs)
        t_detected = fs.t_detected_ns if self._detector is None else t_blobs
        fused = self.tracker.step(blobs, fs.index, fs.t_exposure_ns)
        poses = self.bodies.step(fused, fs.t_exposure_ns) if self.bodies is not None else ()
        t_fused = time.monotonic_ns()
        m.busy_ns["detection"] += t_blobs - t_start
        m.busy_ns["fusion"] += t_fused - t_blobs
        stamps = {
            "exposure": fs.t_exposure_ns,
            "grab": fs.t_grab_ns,
            "detected": t_detected,
            "fused": t_fused,
        }
        fused = replace(fused, timestamps_ns=stamps)
        live = LiveFrame(
            fused, blobs, tuple(self.tracker.last_local_tracks), fs.stats(), stamps, self._on_sent, poses
        )
        self.latency_fused.add(t_fused - fs.t_exposure_ns)
        self.latest = live
        self._publish(live)
        sink = self.sink
        if sink is not None:
            sink(live)
        m.busy_ns["publish"] += time.monotonic_ns() - t_fused
        self._count(t_fused, fs.index)

    def _on_sent(self, live: LiveFrame) -> None:
        self.latency_sent.add(live.timestamps_ns["sent"] - live.timestamps_ns["exposure"])

    def _count(self, now_ns: int, index: int) -> None:
        m = self.metrics
        m.fused += 1
        m.last_frame = index
        if now_ns - self._fps_t0_ns >= 500_000_000:
            if self._fps_t0_ns:
                m.fps_hz = (m.fused - self._fps_n0) * 1e9 / (now_ns - self._fps_t0_ns)
            self._fps_t0_ns, self._fps_n0 = now_ns, m.fused

    def idle(self) -> None:
        """Capture stopped: the rate is 0 until frames flow again."""
        self.metrics.fps_hz = 0.0
        self._fps_t0_ns = 0
