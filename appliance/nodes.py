"""Capture nodes: the cameras and their blob detection in a child process, so that they use a second core.

The paper's architecture puts detection on capture nodes and sends only 2D blobs to the fusion centre; here a
node is a `multiprocessing` (spawn) child on the same machine. In one Python process, rendering and detecting
8 cameras and fusing them share one GIL (measured: ~100 fused sets/s at most on this 2-core box); with a node,
the main process only assembles frame sets and fuses.

Owns `ProcessCapture` (the `appliance.capture.Capture` interface backed by one node process: starts it, feeds
its blobs into the `FrameSetAssembler` from a receiver thread `node:rx`, mirrors its per-camera metrics,
forwards settings and JPEG preview requests, restarts the node with backoff if it dies) and `node_main` (the
child: one `CameraWorker` thread per camera with detection in that thread; JPEG encoded in the child).
One node hosts every camera so that mock cameras share one trigger schedule. NOT here: assembly or fusion.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import multiprocessing as mp
import pickle
import struct
import threading
import time
from collections import deque
from concurrent.futures import Future
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from appliance.capture import (
    CameraMetrics,
    CameraSpec,
    CameraWorker,
    CapturedFrame,
    FrameSetAssembler,
    encode_jpeg,
)
from mvcap.errors import DriverError
from mvcap.messages import Blobs2D, Frame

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
    worker_kwargs: dict[str, Any]
    settings: tuple[dict[str, Any], ...]
    switch_interval_s: float
    detect_threads: int = 1


# -- the wire: frames as packed bytes (`Blobs2D.to_bytes`), everything else pickled -----------------------------
_FRAME_TAG, _PICKLE_TAG = b"F", b"P"
_FRAME_HEAD = struct.Struct(
    "<iqqqqdq"
)  # camera index, driver seq, trigger seq, t_sensor, t_host, exposure µs, t_det


def pack_frame(index: int, frame: Frame, blobs: Blobs2D, t_detected_ns: int) -> bytes:
    """One detected frame as bytes: 5× faster to send and read than pickling its arrays."""
    head = _FRAME_HEAD.pack(index, frame.driver_seq, frame.trigger_seq, frame.t_sensor_ns, frame.t_host_ns,
                            frame.exposure_us, t_detected_ns)  # fmt: skip
    return _FRAME_TAG + head + blobs.to_bytes()


def unpack_frame(data: bytes, camera_ids: tuple[int, ...]) -> CapturedFrame:
    i, dseq, tseq, t_sensor, t_host, exp_us, t_det = _FRAME_HEAD.unpack_from(data, 1)
    blobs = Blobs2D.from_bytes(data, 1 + _FRAME_HEAD.size)
    frame = Frame(camera_ids[i], dseq, tseq, t_sensor, t_host, _NO_IMAGE, exp_us)
    return CapturedFrame(i, frame, blobs, t_det)


class _Node:
    """The child's side: camera threads that only grab, `detect_threads` detection threads (`node:detect-k`,
    pulling frames in arrival order), a metrics thread. One detector per core, not per camera: 8 threads
    detecting at once cost 2.7× the CPU of one (measured). Bounded: when detection falls behind, the oldest
    frame is dropped and counted."""

    def __init__(self, setup: NodeSetup, data: Connection) -> None:
        from drivers.base import open_camera
        from mvcap.detection import DetectionConfig

        self.setup = setup
        self._data = data
        self._det_cfg = DetectionConfig(**setup.detection)
        self._send_lock = threading.Lock()
        self._pending: deque[CapturedFrame] = deque(maxlen=max(2 * len(setup.specs), 4))
        self._ready = threading.Condition()
        self.dropped = 0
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
            )
            for i, s in enumerate(setup.specs)
        ]
        self._detect_threads = [
            threading.Thread(target=self.detect_loop, name=f"node:detect-{k}", daemon=True)
            for k in range(max(setup.detect_threads, 1))
        ]

    def send(self, msg: tuple[Any, ...]) -> None:
        self.send_bytes(_PICKLE_TAG + pickle.dumps(msg, protocol=pickle.HIGHEST_PROTOCOL))

    def send_bytes(self, data: bytes) -> None:
        with self._send_lock:
            self._data.send_bytes(data)

    def sink(self, cf: CapturedFrame) -> None:
        with self._ready:
            if len(self._pending) == self._pending.maxlen:
                self.dropped += 1
            self._pending.append(cf)
            self._ready.notify()

    def on_connected(self, i: int, connected: bool) -> None:
        self.send(("c", i, connected))

    def detect_loop(self) -> None:
        from mvcap.detection import detect_blobs

        ids = self.setup.camera_ids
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
            b = detect_blobs(f.image, ids[cf.camera_index], k, f.t_sensor_ns, self._det_cfg)
            self.send_bytes(pack_frame(cf.camera_index, f, b, time.monotonic_ns()))

    def report_loop(self) -> None:
        announced = [False] * len(self.workers)
        while not self.stop.wait(_METRICS_PERIOD_S):
            for w in self.workers:
                if w.first_attempt.is_set() and not announced[w.index]:
                    announced[w.index] = True
                    self.send(("a", w.index))
                self.send(("m", w.index, w.metrics, dict(w.settings)))
            self.send(("d", self.dropped))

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
        self.send(("m_final", [(w.index, w.metrics, dict(w.settings)) for w in self.workers]))
        self._data.close()


def node_main(setup: NodeSetup, data: Connection, commands: Connection) -> None:
    """Entry point of the node process."""
    import signal
    import sys

    # systemd (and a terminal's Ctrl-C) signal the whole process group; the parent decides when the node
    # stops (command pipe), and a dead parent closes the pipe, which stops the node too.
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    sys.setswitchinterval(setup.switch_interval_s)
    node = _Node(setup, data)
    node.start()
    try:
        _serve_commands(commands, node.workers, node.send)
    finally:
        node.close()


def _serve_commands(commands: Connection, workers: list[CameraWorker], send: Any) -> None:
    while True:
        try:
            cmd = commands.recv()
        except EOFError:
            return
        if cmd[0] == "stop":
            return
        kind, req_id, index, arg = cmd
        try:
            if kind == "settings":
                result: Any = workers[index].request_settings(arg)
            else:  # "jpeg"
                frame = workers[index].latest
                result = None if frame is None else encode_jpeg(frame.image, arg)
            send(("r", req_id, True, result))
        except Exception as err:  # handed back to the caller in the main process
            send(("r", req_id, False, f"{type(err).__name__}: {err}"))


# -- the main-process side ------------------------------------------------------------------------------------
class ProcessCapture:
    """`Capture` backed by one capture-node process."""

    def __init__(
        self,
        cameras: list[CameraSpec],
        fps_hz: float,
        camera_ids: list[int],
        detection: dict[str, Any],
        deadline_ms: float = 25.0,
        queue_size: int = 4,
        switch_interval_s: float = 0.0002,
        restart_backoff_s: float = 1.0,
        detect_threads: int = 1,
        **worker_kwargs: Any,
    ) -> None:
        self.specs = list(cameras)
        self.fps_hz = fps_hz
        self._camera_ids = tuple(camera_ids)
        self._detection = dict(detection)
        self._worker_kwargs = worker_kwargs
        self._switch_s = switch_interval_s
        self._detect_threads = detect_threads
        self._restart_backoff_s = restart_backoff_s
        self.assembler = FrameSetAssembler(
            len(self.specs), int(1e9 / fps_hz), int(deadline_ms * 1e6), queue_size=queue_size
        )
        self._metrics = [CameraMetrics() for _ in self.specs]
        self._settings = [dict(s.settings) for s in self.specs]
        self._first_attempt = [threading.Event() for _ in self.specs]
        self._reconnect_base = [0] * len(self.specs)
        self._replies: dict[int, tuple[Future[Any], str]] = {}
        self._req_ids = itertools.count()
        self._lock = threading.Lock()
        self._proc: Any = None
        self._cmd: Connection | None = None
        self._rx: threading.Thread | None = None
        self._running = False
        self.node_restarts = 0
        self.detect_dropped = 0  # frames the node dropped because detection fell behind

    @property
    def running(self) -> bool:
        return self._running

    def start(self) -> None:
        if self._running:
            return
        self.assembler.clear()
        self._running = True
        self._spawn()

    def _spawn(self) -> None:
        ctx = mp.get_context("spawn")
        data_rx, data_tx = ctx.Pipe(duplex=False)
        cmd_rx, cmd_tx = ctx.Pipe(duplex=False)
        setup = NodeSetup(tuple(self.specs), self._camera_ids, self._detection, self._worker_kwargs,
                          tuple(self._settings), self._switch_s, self._detect_threads)  # fmt: skip
        proc = ctx.Process(target=node_main, args=(setup, data_tx, cmd_rx), name="mvcap-node", daemon=True)
        proc.start()
        data_tx.close()
        cmd_rx.close()
        for e in self._first_attempt:
            e.clear()
        self._proc, self._cmd = proc, cmd_tx
        self._rx = threading.Thread(target=self._receive, args=(data_rx,), name="node:rx", daemon=True)
        self._rx.start()

    def _receive(self, conn: Connection) -> None:
        try:
            while True:
                try:
                    data = conn.recv_bytes()
                except (EOFError, OSError):
                    break
                if data[:1] == _FRAME_TAG:
                    self.assembler.add(unpack_frame(data, self._camera_ids))
                else:
                    self._handle(pickle.loads(data[1:]))
        finally:
            conn.close()
            self._node_ended()

    def _handle(self, msg: tuple[Any, ...]) -> None:
        kind = msg[0]
        if kind == "c":
            self._metrics[msg[1]].connected = msg[2]
            self.assembler.set_expected(msg[1], msg[2])
        elif kind == "d":
            self.detect_dropped = msg[1]
        elif kind == "a":
            self._first_attempt[msg[1]].set()
        elif kind == "m":
            self._mirror(msg[1], msg[2], msg[3])
        elif kind == "m_final":
            for i, m, settings in msg[1]:
                self._mirror(i, m, settings)
        elif kind == "r":
            entry = self._replies.pop(msg[1], None)
            if entry is not None:
                fut, url = entry
                if msg[2]:
                    fut.set_result(msg[3])
                else:
                    fut.set_exception(DriverError(url, msg[3]))

    def _mirror(self, i: int, m: CameraMetrics, settings: dict[str, Any]) -> None:
        m.reconnects += self._reconnect_base[i]
        self._metrics[i] = m
        self._settings[i] = settings

    def _node_ended(self) -> None:
        for fut, _url in self._replies.values():
            fut.set_exception(DriverError("capture node", "the capture node stopped"))
        self._replies.clear()
        for i, m in enumerate(self._metrics):
            m.connected = False
            m.fps_hz = 0.0
            self._first_attempt[i].set()
        if not self._running:
            return
        log.warning(
            "capture node exited unexpectedly (code %s); restarting", getattr(self._proc, "exitcode", None)
        )
        self.node_restarts += 1
        self._reconnect_base = [m.reconnects + 1 for m in self._metrics]
        delay = min(self._restart_backoff_s * 2 ** min(self.node_restarts - 1, 5), 30.0)
        timer = threading.Timer(delay, self._respawn)
        timer.daemon = True
        timer.start()

    def _respawn(self) -> None:
        with self._lock:
            if self._running:
                self.assembler.clear()  # a new node starts new sequences
                self._spawn()

    def wait_first_attempts(self, timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        return all(e.wait(max(0.0, end - time.monotonic())) for e in self._first_attempt)

    def stop(self, timeout_s: float = 5.0) -> None:
        with self._lock:
            self._running = False
            cmd, proc, rx = self._cmd, self._proc, self._rx
            self._cmd = self._proc = self._rx = None
        if cmd is not None:
            with contextlib.suppress(OSError):
                cmd.send(("stop",))
            cmd.close()
        if proc is not None:
            proc.join(timeout_s)
            if proc.is_alive():
                log.warning("capture node did not stop within %.0f s; terminating it", timeout_s)
                proc.terminate()
                proc.join(2.0)
        if rx is not None:
            rx.join(timeout_s)
        for m in self._metrics:
            m.connected = False
            m.fps_hz = 0.0

    def _request(self, kind: str, index: int, arg: Any, timeout_s: float = 3.0) -> Any:
        cmd = self._cmd
        if cmd is None:
            raise DriverError(self.specs[index].url, "capture is not running")
        req_id = next(self._req_ids)
        fut: Future[Any] = Future()
        self._replies[req_id] = (fut, self.specs[index].url)
        with self._lock:
            cmd.send((kind, req_id, index, arg))
        return fut.result(timeout=timeout_s)

    def metrics(self, index: int) -> CameraMetrics:
        return self._metrics[index]

    def settings(self, index: int) -> dict[str, Any]:
        return dict(self._settings[index])

    def apply_settings(self, index: int, settings: dict[str, Any]) -> dict[str, Any]:
        if not self._running:
            self._settings[index].update(settings)
            return dict(self._settings[index])
        result: dict[str, Any] = self._request("settings", index, settings)
        self._settings[index].update(settings)
        return result

    def jpeg(self, index: int, quality: int = 80) -> bytes | None:
        if not self._running:
            return None
        data: bytes | None = self._request("jpeg", index, quality)
        return data
