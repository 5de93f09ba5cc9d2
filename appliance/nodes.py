"""Capture nodes: the cameras and their blob detection in child processes, so that they use every core.

The paper's architecture puts detection on capture nodes and sends only 2D blobs to the fusion centre. In one
Python process, rendering and detecting 8 cameras and fusing them share one GIL (measured: ~100 fused sets/s at
most on this 2-core box); with nodes, the main process only assembles frame sets and fuses.

Owns the capture node's core, the one every node runs, on one host or in a cluster: `CaptureNode` (one
`CameraWorker` thread per camera that only grabs, detection threads with each camera's mask and threshold, a
metrics thread, JPEG encoded in the node) writing to a `NodeSink`, and `serve_commands` answering a
`CommandSource`; the messages (frames as packed bytes: `pack_frame`, `unpack_batch`; every other message a
typed `NodeEvent` or `NodeCommand`). And the pipe transport of one host (`capture.transport = "pipe"`):
`ProcessCapture` (the `appliance.capture.Capture` interface backed by `nodes` node processes, each hosting a
contiguous share of the cameras: starts them, feeds their blobs into one `FrameSetAssembler` from a receiver
thread per node, mirrors the per-camera metrics, routes settings, masks and JPEG preview requests to the
camera's node, restarts a node with backoff if it dies), `PipeSink` and `node_main` (the child). The Zenoh
transport, one host's and a cluster's, is `appliance.cluster`. Cameras in different nodes share one trigger
epoch (`CaptureContext.trigger_epoch_ns`). NOT here: assembly or fusion."""

from __future__ import annotations

import contextlib
import itertools
import logging
import pickle
import struct
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass, replace
from multiprocessing.connection import Connection
from multiprocessing.process import BaseProcess
from typing import TYPE_CHECKING, Any, Protocol, assert_never

import numpy as np

from appliance import node_server
from appliance.capture import (
    CameraMetrics,
    CameraSpec,
    CameraWorker,
    CapturedFrame,
    DetectionByCamera,
    FrameSetAssembler,
    WorkerOptions,
    encode_jpeg,
)
from mvcap.errors import DriverError
from mvcap.messages import Blobs2D, Frame

if TYPE_CHECKING:
    from appliance.masks import MaskSet

log = logging.getLogger(__name__)

_NO_IMAGE = np.zeros((0, 0), dtype=np.uint8)
_NO_IMAGE.setflags(write=False)
_METRICS_PERIOD_S = 0.25
_STOP = CapturedFrame(-1, Frame(-1, -1, -1, 0, 0, _NO_IMAGE), None, 0)


@dataclass(frozen=True)
class NodeSetup:
    """Everything the child needs, picklable."""

    specs: tuple[CameraSpec, ...]
    camera_ids: tuple[int, ...]
    detection: dict[str, Any]
    worker_kwargs: WorkerOptions
    settings: tuple[dict[str, Any], ...]
    switch_interval_s: float
    detect_threads: int = 1
    masks: tuple[tuple[tuple[float, float, float], ...], ...] = ()
    """Per camera of the node: the reflection mask's discs x, y, radius px (`appliance.masks`)."""


# -- the wire ---------------------------------------------------------------------------------------------------
# Node → main, on the data pipe: `_BATCH_TAG` + the frames of one frame set as packed bytes (`pack_frame`: no
# pickling on the per-frame path), or `_EVENT_TAG` + one pickled `NodeEvent` (a few per second per camera).
# Main → node, on the command pipe: one `NodeCommand` (`Connection.send`).
_BATCH_TAG, _EVENT_TAG = b"B", b"P"
_LENGTH = struct.Struct("<I")
# camera index, driver seq, trigger seq, t_sensor, t_host, exposure µs, t_detected
_FRAME_HEAD = struct.Struct("<iqqqqdq")


ReplyValue = dict[str, Any] | bytes | None
"""What a request returns: the applied settings (`ApplySettings`), a JPEG or None (`EncodeJpeg`)."""


@dataclass(frozen=True)
class CameraConnected:
    """A camera of the node opened (True) or lost its device (False). `camera` is the node's local index;
    `reconnects` travels with it so the status never shows a camera back with the count of before."""

    camera: int
    connected: bool
    reconnects: int


@dataclass(frozen=True)
class FirstAttemptDone:
    """The camera tried to open once (READY waits for every camera's first attempt)."""

    camera: int


@dataclass(frozen=True)
class CameraReport:
    """A camera's metrics and applied settings, sent every `_METRICS_PERIOD_S`."""

    camera: int
    metrics: CameraMetrics
    settings: dict[str, Any]


@dataclass(frozen=True)
class FinalReport:
    """Every camera's last `CameraReport`, sent once when the node stops."""

    cameras: tuple[CameraReport, ...]


@dataclass(frozen=True)
class DetectDropped:
    """Frames the node dropped so far because detection fell behind, and the time its detection threads spent
    detecting and packing frames (running totals)."""

    frames: int
    busy_ns: int = 0


@dataclass(frozen=True)
class Reply:
    """The answer to the request `req_id`: its value, or `error` (the exception, as text) when it failed."""

    req_id: int
    value: ReplyValue
    error: str | None = None


NodeEvent = CameraConnected | FirstAttemptDone | CameraReport | FinalReport | DetectDropped | Reply
"""What a node tells the main process, besides frames."""


@dataclass(frozen=True)
class ApplySettings:
    """Apply `settings` to the node's camera `camera`; answered by a `Reply` with the applied settings."""

    req_id: int
    camera: int
    settings: dict[str, Any]


@dataclass(frozen=True)
class EncodeJpeg:
    """The camera's latest frame as JPEG at `quality`; answered by a `Reply` (None when there is no frame)."""

    req_id: int
    camera: int
    quality: int


@dataclass(frozen=True)
class SetMask:
    """Detect camera `camera`'s frames with these reflection-mask discs (x, y, radius px; () = none); answered
    by a `Reply` with None."""

    req_id: int
    camera: int
    discs: tuple[tuple[float, float, float], ...]


@dataclass(frozen=True)
class StopNode:
    """Stop the cameras, send the `FinalReport` and exit."""


NodeCommand = ApplySettings | EncodeJpeg | SetMask | StopNode
"""What the main process asks of a node."""


def encode_event(event: NodeEvent) -> bytes:
    return _EVENT_TAG + pickle.dumps(event, protocol=pickle.HIGHEST_PROTOCOL)


def decode_event(data: bytes) -> NodeEvent:
    """The event of one `_EVENT_TAG` message; `TypeError` if the bytes hold anything else."""
    event = pickle.loads(memoryview(data)[1:])
    if not isinstance(event, NodeEvent):
        raise TypeError(f"capture node sent a {type(event).__name__}, not a node event")
    return event


def pack_frame(index: int, frame: Frame, blobs: Blobs2D, t_detected_ns: int) -> bytes:
    """One detected frame as bytes: 5× faster to send and read than pickling its arrays."""
    head = _FRAME_HEAD.pack(index, frame.driver_seq, frame.trigger_seq, frame.t_sensor_ns, frame.t_host_ns,
                            frame.exposure_us, t_detected_ns)  # fmt: skip
    return head + blobs.to_bytes()


def unpack_batch(
    data: bytes | memoryview,
    camera_ids: tuple[int, ...],
    start: int = 0,
    indices: tuple[int, ...] | None = None,
) -> list[CapturedFrame]:
    """The frames of one batch from `start` on (the bytes a `NodeSink` gets in `frames`): each a 4-byte length,
    then `pack_frame` bytes. `camera_index` is the node's own index, or `indices[it]` when given (the receiver's
    index: no `replace` per frame on the hot path)."""
    out, pos, view = [], start, memoryview(data)
    while pos < len(view):
        (n,) = _LENGTH.unpack_from(data, pos)
        out.append(unpack_frame(view[pos + _LENGTH.size : pos + _LENGTH.size + n], camera_ids, indices))
        pos += _LENGTH.size + n
    return out


def unpack_frame(
    data: bytes | memoryview, camera_ids: tuple[int, ...], indices: tuple[int, ...] | None = None
) -> CapturedFrame:
    i, dseq, tseq, t_sensor, t_host, exp_us, t_det = _FRAME_HEAD.unpack_from(data)
    blobs = Blobs2D.from_bytes(data, _FRAME_HEAD.size)
    frame = Frame(camera_ids[i], dseq, tseq, t_sensor, t_host, _NO_IMAGE, exp_us)
    return CapturedFrame(i if indices is None else indices[i], frame, blobs, t_det)


class NodeSink(Protocol):
    """Where a capture node's messages go: the pipe to its parent (`PipeSink`) or Zenoh
    (`appliance.cluster.node`). Either may raise `OSError` once nobody reads any more."""

    def frames(self, batch: bytes) -> None:
        """The detected frames of one frame set (or part of one): length-prefixed `pack_frame` bytes."""

    def event(self, event: NodeEvent) -> None:
        """Anything else the node tells: camera state, reports, detection drops, replies."""

    def close(self) -> None: ...


class PipeSink:
    """`NodeSink` on a pipe to the parent process: `_BATCH_TAG` + a batch, or `_EVENT_TAG` + a pickled event
    (never across a host: `appliance.cluster.wire` is the network's encoding)."""

    def __init__(self, conn: Connection) -> None:
        self._conn = conn

    def frames(self, batch: bytes) -> None:
        self._conn.send_bytes(_BATCH_TAG + batch)

    def event(self, event: NodeEvent) -> None:
        self._conn.send_bytes(encode_event(event))

    def close(self) -> None:
        self._conn.close()


class CommandSource(Protocol):
    """Where a capture node's commands come from: `recv()` blocks for the next one, `EOFError` when it ends."""

    def recv(self) -> NodeCommand: ...


class CaptureNode:
    """A capture node's core, the same on one host (a child process: its bytes on a pipe, or on Zenoh) and in a
    cluster (`mvcap node`: on Zenoh): camera threads that only grab, `detect_threads` detection threads
    (`node:detect-k`, pulling frames in arrival order), a metrics thread; every message goes out through one
    `NodeSink`. One detector per core, not per camera: 8 threads detecting at once cost 2.7× the CPU of one
    (measured). Bounded: when detection falls behind, the oldest frame is dropped and counted."""

    def __init__(self, setup: NodeSetup, sink: NodeSink) -> None:
        from drivers.registry import open_camera
        from mvcap.detection import DetectionConfig, ReflectionMask

        self.setup = setup
        self._sink = sink
        self._det_cfg = DetectionByCamera(DetectionConfig(**setup.detection))  # + each camera's threshold
        self.masks: list[ReflectionMask | None] = [None] * len(setup.specs)
        for i, discs in enumerate(setup.masks):
            self.masks[i] = ReflectionMask(discs) if discs else None
        self._send_lock = threading.Lock()
        self.parent_gone = False
        self._pending: deque[CapturedFrame] = deque(maxlen=max(2 * len(setup.specs), 4))
        self._ready = threading.Condition()
        self.dropped = 0
        self.detect_busy_ns = 0
        self.stop = threading.Event()
        self.workers = [
            CameraWorker(
                i,
                s.url,
                s.options,
                setup.settings[i],
                open_camera,
                self.sink,
                self.on_connected,
                None,
                **setup.worker_kwargs,
                context=s.context,
            )
            for i, s in enumerate(setup.specs)
        ]
        self._detect_threads = [
            threading.Thread(target=self.detect_loop, name=f"node:detect-{k}", daemon=True)
            for k in range(max(setup.detect_threads, 1))
        ]

    def send(self, event: NodeEvent) -> None:
        self._send(self._sink.event, event)

    def send_frames(self, batch: bytes) -> None:
        self._send(self._sink.frames, batch)

    def _send(self, how: Callable[[Any], None], what: Any) -> None:
        """Hand over to the sink; once nobody reads (the parent SIGKILLed, crashed) drop silently and stop."""
        with self._send_lock:
            if self.parent_gone:
                return
            try:
                how(what)
            except OSError:  # BrokenPipeError, ConnectionResetError: nobody reads any more
                self.parent_gone = True
                self.stop.set()

    def sink(self, cf: CapturedFrame) -> None:
        with self._ready:
            if len(self._pending) == self._pending.maxlen:
                self.dropped += 1
            self._pending.append(cf)
            self._ready.notify()

    def on_connected(self, i: int, connected: bool) -> None:
        self.send(CameraConnected(i, connected, self.workers[i].metrics.reconnects))

    def detect_loop(self) -> None:
        from mvcap.detection import detect_blobs

        ids = self.setup.camera_ids
        batch: list[bytes] = []
        while True:
            with self._ready:
                while not self._pending:
                    self._ready.wait()
                cf = self._pending.popleft()
            if cf is _STOP:
                with self._ready:
                    self._pending.appendleft(_STOP)  # for the next detector thread
                    self._ready.notify()
                return
            f = cf.frame
            k = f.trigger_seq if f.trigger_seq >= 0 else f.driver_seq
            t_start = time.monotonic_ns()
            mask = self.masks[cf.camera_index]
            cfg = self._det_cfg.config(self.workers[cf.camera_index].threshold)
            b = detect_blobs(f.image, ids[cf.camera_index], k, f.t_sensor_ns, cfg, mask)
            t_done = time.monotonic_ns()
            packed = pack_frame(cf.camera_index, f, b, t_done)
            self.detect_busy_ns += t_done - t_start
            batch.append(_LENGTH.pack(len(packed)) + packed)
            with self._ready:  # more of this frame set already waiting: send them together (one wake-up)
                more = bool(self._pending) and self._pending[0].frame.trigger_seq == f.trigger_seq >= 0
            if not more:
                self.send_frames(b"".join(batch))
                batch = []

    def report_loop(self) -> None:
        announced = [False] * len(self.workers)
        while not self.stop.wait(_METRICS_PERIOD_S):
            for w in self.workers:
                if w.first_attempt.is_set() and not announced[w.index]:
                    announced[w.index] = True
                    self.send(FirstAttemptDone(w.index))
                self.send(self.report(w))
            self.send(DetectDropped(self.dropped, self.detect_busy_ns))

    @staticmethod
    def report(w: CameraWorker) -> CameraReport:
        return CameraReport(w.index, w.metrics, dict(w.settings))

    def start(self) -> None:
        for t in self._detect_threads:
            t.start()
        for w in self.workers:
            w.start()
        threading.Thread(target=self.report_loop, name="node:metrics", daemon=True).start()

    def close(self) -> None:
        self.stop.set()
        for w in self.workers:
            w.stop()
        for w in self.workers:
            w.join(3.0)
        self.sink(_STOP)
        for t in self._detect_threads:
            t.join(3.0)
        self.send(FinalReport(tuple(self.report(w) for w in self.workers)))
        self._sink.close()


def node_main(setup: NodeSetup, data: Connection, commands: Connection) -> None:
    """Entry point of the node process."""
    import signal
    import sys

    # systemd (and a terminal's Ctrl-C) signal the whole process group; the parent decides when the node
    # stops (command pipe), and a dead parent closes the pipe, which stops the node too.
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    sys.setswitchinterval(setup.switch_interval_s)
    from mvcap import kernels

    # before the cameras stream: loading the kernels holds the GIL for about a second
    kernels.warm_up_before_live(capture_only=True)
    node = CaptureNode(setup, PipeSink(data))
    node.start()
    try:
        serve_commands(commands, node)
    finally:
        node.close()


def serve_commands(commands: CommandSource, node: CaptureNode) -> None:
    """Answer `commands` (settings, previews, masks) on `node`'s cameras until `StopNode` or the source ends
    (`EOFError`); each gets a `Reply`, an exception as its text."""
    workers, send, masks = node.workers, node.send, node.masks
    while True:
        try:
            cmd: NodeCommand = commands.recv()
        except EOFError:
            return
        if isinstance(cmd, StopNode):
            return
        try:
            value: ReplyValue
            match cmd:
                case ApplySettings(_, camera, settings):
                    value = workers[camera].request_settings(settings)
                case EncodeJpeg(_, camera, quality):
                    frame = workers[camera].latest
                    value = None if frame is None else encode_jpeg(frame.image, quality)
                case SetMask(_, camera, discs):
                    from mvcap.detection import ReflectionMask

                    masks[camera] = ReflectionMask(discs) if discs else None
                    value = None
                case _:
                    assert_never(cmd)
            send(Reply(cmd.req_id, value))
        except Exception as err:  # handed back to the caller in the main process
            send(Reply(cmd.req_id, None, f"{type(err).__name__}: {err}"))


# -- the main-process side ------------------------------------------------------------------------------------
@dataclass
class _Link:
    """One node process hosting the cameras `lo` to `hi` − 1 (global indices), and its pipes."""

    lo: int
    hi: int
    proc: BaseProcess | None = None
    cmd: Connection | None = None
    rx: threading.Thread | None = None
    restarts: int = 0
    dropped: int = 0
    detect_busy_ns: int = 0


@dataclass(frozen=True)
class NodeProcessOptions:
    """How a single host's capture-node processes run, whatever carries their frames (`ProcessCapture` over
    pipes, `appliance.cluster.local.LocalCluster` over Zenoh): `[capture]`'s settings."""

    deadline_ms: float = 25.0  # a frame set waits this long for its last frame
    queue_size: int = 2  # frame sets waiting for fusion (drop-oldest)
    switch_interval_s: float = 0.0002  # each node's sys.setswitchinterval
    restart_backoff_s: float = 1.0  # the first restart of a node that died; doubled each time, up to 30 s
    detect_threads: int = 1
    nodes: int = 1
    grab_timeout_s: float = 1.0
    failures_before_reconnect: int = 3
    backoff_s: float = 0.5  # a camera's reconnect backoff
    backoff_max_s: float = 10.0

    def worker_kwargs(self) -> WorkerOptions:
        return {
            "grab_timeout_s": self.grab_timeout_s,
            "failures_before_reconnect": self.failures_before_reconnect,
            "backoff_s": self.backoff_s,
            "backoff_max_s": self.backoff_max_s,
        }

    def restart_delay_s(self, restarts: int) -> float:
        """Delay before restarting a node that has died `restarts` times."""
        return min(self.restart_backoff_s * 2.0 ** min(restarts - 1, 5), 30.0)


def split_cameras(n_cameras: int, n_nodes: int) -> list[tuple[int, int]]:
    """Contiguous camera ranges [lo, hi) of `n_nodes` nodes (at least one camera each)."""
    n = max(1, min(n_nodes, n_cameras))
    return [(n_cameras * k // n, n_cameras * (k + 1) // n) for k in range(n)]


class _NodeRecord(Protocol):
    """What `NodeHost` reads of each node's bookkeeping (`_Link` here, `LocalCluster`'s `_Child`)."""

    @property
    def proc(self) -> BaseProcess | None: ...

    @property
    def restarts(self) -> int: ...


class NodeHost:
    """What the single-host captures with node processes share (`ProcessCapture` over pipes,
    `appliance.cluster.local.LocalCluster` over Zenoh): the cameras, detection settings and options the nodes
    start with, the shared trigger epoch, and each node's `NodeSetup`."""

    def __init__(
        self,
        cameras: list[CameraSpec],
        fps_hz: float,
        camera_ids: list[int],
        detection: dict[str, Any],
        options: NodeProcessOptions | None,
        masks: MaskSet | None,
    ) -> None:
        self.specs = list(cameras)
        self.fps_hz = fps_hz
        self._camera_ids = tuple(camera_ids)
        self._detection = dict(detection)
        self._options = options or NodeProcessOptions()
        self._masks = masks
        self._epoch_ns = 0  # the trigger epoch the nodes share, set at each start
        self._running = False

    def _node_records(self) -> Sequence[_NodeRecord]:
        raise NotImplementedError

    @property
    def running(self) -> bool:
        return self._running

    @property
    def node_restarts(self) -> int:
        """Times a node process died and was restarted."""
        return sum(n.restarts for n in self._node_records())

    @property
    def node_processes(self) -> tuple[BaseProcess | None, ...]:
        """Each node's process while it runs (None between a death and its restart)."""
        return tuple(n.proc for n in self._node_records())

    def _watch_masks(self) -> None:
        """Hand mask changes to `_send_mask` (once the subclass is ready to send)."""
        if self._masks is not None:
            self._masks.on_change(self._send_mask)

    def _send_mask(self, index: int, discs: tuple[tuple[float, float, float], ...]) -> None:
        raise NotImplementedError

    def _node_setup(
        self, lo: int, hi: int, settings: Sequence[dict[str, Any]], *, shared_epoch: bool = True
    ) -> NodeSetup:
        """The setup of the node hosting cameras `lo` to `hi` − 1: their specs (each told the shared trigger
        epoch in its capture context when `shared_epoch`: a backend that keeps its own trigger schedule, the
        mock, uses it unless its options set one, so a restarted node keeps the numbering), current `settings`
        and reflection masks."""
        specs = tuple(self.specs[lo:hi])
        if shared_epoch:
            specs = tuple(
                replace(s, context=replace(s.context, trigger_epoch_ns=self._epoch_ns)) for s in specs
            )
        opt, masks = self._options, self._masks
        return NodeSetup(
            specs,
            self._camera_ids[lo:hi],
            self._detection,
            opt.worker_kwargs(),
            tuple(settings),
            opt.switch_interval_s,
            opt.detect_threads,
            tuple(masks.discs(i) for i in range(lo, hi)) if masks is not None else (),
        )


class ProcessCapture(NodeHost):
    """`Capture` backed by `nodes` capture-node processes, each hosting a contiguous share of the cameras.

    Each node has its own GIL, so rendering/grabbing and detection spread over the cores. Cameras in
    different nodes share one trigger epoch (`CaptureContext.trigger_epoch_ns`), as cameras on one sync box do."""

    def __init__(
        self,
        cameras: list[CameraSpec],
        fps_hz: float,
        camera_ids: list[int],
        detection: dict[str, Any],
        options: NodeProcessOptions | None = None,
        masks: MaskSet | None = None,
    ) -> None:
        super().__init__(cameras, fps_hz, camera_ids, detection, options, masks)
        opt = self._options
        self.assembler = FrameSetAssembler(
            len(self.specs), int(1e9 / fps_hz), int(opt.deadline_ms * 1e6), queue_size=opt.queue_size
        )
        self._metrics = [CameraMetrics() for _ in self.specs]
        self._settings = [dict(s.settings) for s in self.specs]
        self._first_attempt = [threading.Event() for _ in self.specs]
        self._reconnect_base = [0] * len(self.specs)
        self._replies: dict[int, tuple[Future[ReplyValue], str]] = {}
        self._req_ids = itertools.count()
        self._lock = threading.Lock()
        self._links = [_Link(lo, hi) for lo, hi in split_cameras(len(self.specs), opt.nodes)]
        self._watch_masks()

    def _send_mask(self, index: int, discs: tuple[tuple[float, float, float], ...]) -> None:
        """Tell the camera's node its new reflection mask (a node (re)started later gets it in its setup)."""
        if not self._running:
            return
        try:
            self._request(index, lambda req_id, camera: SetMask(req_id, camera, discs))
        except (DriverError, TimeoutError) as err:  # a node restarting gets the mask in its setup
            log.warning("camera %d: reflection mask not sent to its node (%s)", index, err)

    def _node_records(self) -> Sequence[_Link]:
        return self._links

    @property
    def detect_dropped(self) -> int:
        """Frames the nodes dropped because detection fell behind."""
        return sum(link.dropped for link in self._links)

    @property
    def detect_busy_ns(self) -> tuple[int, ...]:
        """Per node: the time its detection threads spent detecting so far (restarts from 0 with the node)."""
        return tuple(link.detect_busy_ns for link in self._links)

    def start(self) -> None:
        if self._running:
            return
        self.assembler.clear()
        self._running = True
        self._epoch_ns = time.monotonic_ns()
        node_server.prestart()  # `mvcap run` started it at once; a no-op then
        for link in self._links:
            self._spawn(link)

    def _spawn(self, link: _Link) -> None:
        ctx = node_server.node_context()  # forked ready from the fork server, else spawned
        data_rx, data_tx = ctx.Pipe(duplex=False)
        cmd_rx, cmd_tx = ctx.Pipe(duplex=False)
        settings = self._settings[link.lo : link.hi]
        setup = self._node_setup(link.lo, link.hi, settings, shared_epoch=len(self._links) > 1)
        name = "mvcap-node" if len(self._links) == 1 else f"mvcap-node-{link.lo}"
        proc = ctx.Process(target=node_main, args=(setup, data_tx, cmd_rx), name=name, daemon=True)
        proc.start()
        data_tx.close()
        cmd_rx.close()
        for e in self._first_attempt[link.lo : link.hi]:
            e.clear()
        link.proc, link.cmd = proc, cmd_tx
        link.rx = threading.Thread(
            target=self._receive, args=(link, data_rx), name=f"node:rx-{link.lo}", daemon=True
        )
        link.rx.start()

    def _receive(self, link: _Link, conn: Connection) -> None:
        ids = self._camera_ids[link.lo : link.hi]
        indices = tuple(range(link.lo, link.hi))
        try:
            while True:
                try:
                    data = conn.recv_bytes()
                except (EOFError, OSError):
                    break
                if data[:1] == _BATCH_TAG:
                    self.assembler.add_many(unpack_batch(data, ids, 1, indices))
                else:
                    self._handle(link, decode_event(data))
        finally:
            conn.close()
            self._node_ended(link)

    def _handle(self, link: _Link, event: NodeEvent) -> None:
        lo = link.lo
        match event:
            case CameraConnected(camera, connected, reconnects):
                self._metrics[lo + camera].connected = connected
                self._metrics[lo + camera].reconnects = reconnects + self._reconnect_base[lo + camera]
                self.assembler.set_expected(lo + camera, connected)
                if connected:  # its first attempt is done: not waiting for the next report (up to 0.25 s)
                    self._first_attempt[lo + camera].set()
            case DetectDropped(frames, busy_ns):
                link.dropped = frames
                link.detect_busy_ns = busy_ns
            case FirstAttemptDone(camera):
                self._first_attempt[lo + camera].set()
            case CameraReport():
                self._mirror(lo, event)
            case FinalReport(reports):
                for r in reports:
                    self._mirror(lo, r)
            case Reply(req_id, value, error):
                entry = self._replies.pop(req_id, None)
                if entry is not None:
                    fut, url = entry
                    if error is None:
                        fut.set_result(value)
                    elif error.startswith("TimeoutError"):  # the camera thread was too slow: nothing applied
                        fut.set_exception(TimeoutError(f"{url}: {error}"))
                    else:
                        fut.set_exception(DriverError(url, error))
            case _:
                assert_never(event)

    def _mirror(self, lo: int, report: CameraReport) -> None:
        i, m = lo + report.camera, report.metrics
        m.reconnects += self._reconnect_base[i]
        self._metrics[i] = m
        self._settings[i] = report.settings

    def _node_ended(self, link: _Link) -> None:
        urls = {s.url for s in self.specs[link.lo : link.hi]}
        for req_id, (fut, url) in list(self._replies.items()):
            if url in urls:
                self._replies.pop(req_id, None)
                fut.set_exception(DriverError("capture node", "the capture node stopped"))
        for i in range(link.lo, link.hi):
            self._metrics[i].connected = False
            self._metrics[i].fps_hz = 0.0
            self._first_attempt[i].set()
        if not self._running:
            return
        log.warning(
            "capture node (cameras %d–%d) exited unexpectedly (code %s); restarting",
            link.lo, link.hi - 1, link.proc.exitcode if link.proc is not None else None,
        )  # fmt: skip
        link.restarts += 1
        for i in range(link.lo, link.hi):
            self._reconnect_base[i] = self._metrics[i].reconnects + 1
        delay = self._options.restart_delay_s(link.restarts)
        timer = threading.Timer(delay, self._respawn, args=(link,))
        timer.daemon = True
        timer.start()

    def _respawn(self, link: _Link) -> None:
        with self._lock:
            if self._running:
                if len(self._links) == 1:
                    self.assembler.clear()  # a new node starts new sequences
                self._spawn(link)

    def wait_first_attempts(self, timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        return all(e.wait(max(0.0, end - time.monotonic())) for e in self._first_attempt)

    def stop(self, timeout_s: float = 1.5) -> None:
        """Stop every node within `timeout_s` in all (they stop in parallel), then terminate the late ones."""
        with self._lock:
            self._running = False
            taken = [(link.cmd, link.proc, link.rx) for link in self._links]
            for link in self._links:
                link.cmd = link.proc = link.rx = None
        for cmd, _proc, _rx in taken:
            if cmd is not None:
                with contextlib.suppress(OSError):
                    cmd.send(StopNode())
                cmd.close()
        deadline = time.monotonic() + timeout_s
        procs = [proc for _cmd, proc, _rx in taken if proc is not None]
        for proc in procs:
            proc.join(max(0.0, deadline - time.monotonic()))
        late = [proc for proc in procs if proc.is_alive()]
        if late:
            log.warning("%d capture node(s) did not stop within %.1f s; killing them", len(late), timeout_s)
            for proc in late:
                proc.kill()  # SIGKILL: a node ignores SIGTERM (node_main), so terminate() would only wait
            for proc in late:
                proc.join(0.5)
        for _cmd, _proc, rx in taken:
            if rx is not None:
                rx.join(max(0.1, deadline - time.monotonic()))
        for m in self._metrics:
            m.connected = False
            m.fps_hz = 0.0

    def _request(
        self, index: int, command: Callable[[int, int], NodeCommand], timeout_s: float = 3.0
    ) -> ReplyValue:
        """Send `command(req_id, the camera's index in its node)` to the camera's node; wait for the reply."""
        link = next(k for k in self._links if k.lo <= index < k.hi)
        cmd = link.cmd
        if cmd is None:
            raise DriverError(self.specs[index].url, "capture is not running")
        req_id = next(self._req_ids)
        fut: Future[ReplyValue] = Future()
        self._replies[req_id] = (fut, self.specs[index].url)
        with self._lock:
            cmd.send(command(req_id, index - link.lo))
        return fut.result(timeout=timeout_s)

    def metrics(self, index: int) -> CameraMetrics:
        return self._metrics[index]

    def settings(self, index: int) -> dict[str, Any]:
        return dict(self._settings[index])

    def apply_settings(self, index: int, settings: dict[str, Any]) -> dict[str, Any]:
        if not self._running:
            self._settings[index].update(settings)
            return dict(self._settings[index])
        result = self._request(index, lambda req_id, camera: ApplySettings(req_id, camera, settings))
        if not isinstance(result, dict):
            raise DriverError(
                self.specs[index].url, f"capture node answered settings with {type(result).__name__}"
            )
        self._settings[index].update(settings)
        return result

    def jpeg(self, index: int, quality: int = 80) -> bytes | None:
        if not self._running:
            return None
        data = self._request(index, lambda req_id, camera: EncodeJpeg(req_id, camera, quality))
        if isinstance(data, dict):
            raise DriverError(self.specs[index].url, "capture node answered a preview request with settings")
        return data
