"""The fusion centre's capture: frames from capture nodes on other hosts, over Zenoh (`mvcap run` with `[cluster]`).

Owns `ClusterCapture`, the `appliance.capture.Capture` of a cluster: subscribes to every node's frames, hello,
events and replies, feeds the frames into the one `FrameSetAssembler` (frame sets by trigger sequence, as on
one host), mirrors the nodes' per-camera metrics, sends camera settings and preview requests to the camera's
node, and keeps each node's health: connected (hello or frames within `node_timeout_ms`, its liveliness token
present), refused (another wire version or other cameras than the config lists, with the reason), lag behind
the newest node in trigger time, messages lost (sequence gaps), frames late (their set already fused), detection
drops and restarts (a new session id). A node that goes silent has its cameras no longer waited for, so fusion
goes on with the cameras it has; its next message takes it back. `ClusterStatus` is what `/status` shows.
NOT here: the wire (`appliance.cluster.wire`), fusion (`appliance.pipeline`).
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from appliance.capture import CameraMetrics, CameraSpec, FrameSetAssembler
from appliance.cluster import wire
from appliance.cluster.session import open_session
from appliance.config import ClusterConfig
from appliance.nodes import (
    ApplySettings,
    CameraConnected,
    CameraReport,
    DetectDropped,
    EncodeJpeg,
    FinalReport,
    FirstAttemptDone,
    NodeEvent,
    ReplyValue,
    SetMask,
)
from mvcap.errors import DriverError

log = logging.getLogger(__name__)

_TRANSIT_WINDOW = 4096
_TRANSIT_WINDOW_NS = 5_000_000_000  # transit_p99_ms covers the frame messages of the last 5 s


@dataclass(frozen=True)
class NodeStatus:
    """One capture node as the centre sees it."""

    name: str
    cameras: tuple[int, ...]
    state: str
    connected: bool
    error: str | None
    last_seen_s: float | None
    lag_ms: float
    transit_p99_ms: float | None
    wire_p99_ms: float | None
    dropped: int
    lost_messages: int
    late_frames: int
    detect_dropped: int
    restarts: int


@dataclass(frozen=True)
class ClusterStatus:
    """The cluster: every node, and whether fusion runs without some of them."""

    rig: str
    mode: str
    endpoint: str
    wire_version: int
    degraded: bool
    message: str
    nodes: tuple[NodeStatus, ...]


@dataclass
class _Remote:
    """What the centre keeps about one node."""

    name: str
    indices: tuple[int, ...]
    camera_ids: tuple[int, ...]
    urls: tuple[str, ...]
    session: int = 0
    connected: bool = False
    seen: bool = False
    refused: str | None = None
    last_seen_ns: int = 0
    last_frames_seq: int = 0
    newest_trigger: int = -1
    lost: int = 0
    late: int = 0
    detect_dropped: int = 0
    busy_ns: int = 0
    restarts: int = 0
    transit_ns: deque[tuple[int, int, int]] = field(default_factory=lambda: deque(maxlen=_TRANSIT_WINDOW))
    """(in their sets at, publish → in their sets, publish → Zenoh's callback) ns of recent frame messages."""


class ClusterCapture:
    """`Capture` whose cameras run on capture nodes (`mvcap node`) reached over Zenoh."""

    def __init__(
        self,
        cameras: list[CameraSpec],
        fps_hz: float,
        camera_ids: list[int],
        cluster: ClusterConfig,
        deadline_ms: float = 25.0,
        queue_size: int = 2,
    ) -> None:
        self.specs = list(cameras)
        self.fps_hz = fps_hz
        self.cluster = cluster
        self.period_ns = int(1e9 / fps_hz)
        self.assembler = FrameSetAssembler(
            len(self.specs), self.period_ns, int(deadline_ms * 1e6), queue_size=queue_size
        )
        self._remotes = {
            n.name: _Remote(
                n.name,
                tuple(n.cameras),
                tuple(camera_ids[i] for i in n.cameras),
                tuple(cameras[i].url for i in n.cameras),
            )
            for n in cluster.nodes
        }
        self._metrics = [CameraMetrics() for _ in self.specs]
        self._settings = [dict(s.settings) for s in self.specs]
        self._first_attempt = [threading.Event() for _ in self.specs]
        self._reconnect_base = [0] * len(self.specs)  # a node's restart counts as its cameras' reconnect
        self._replies: dict[int, tuple[Future[ReplyValue], str]] = {}
        self._req_ids = itertools.count(1)
        self._lock = threading.Lock()  # remotes' state and the assembler's late count
        self._session: Any = None
        self._handles: list[Any] = []
        self._command_pubs: dict[str, Any] = {}
        self._stop = threading.Event()
        self._watchdog: threading.Thread | None = None
        self._unknown: set[str] = set()
        self._centre_session = int(time.monotonic_ns()) & (2**63 - 1)
        self._centre_seq = itertools.count(1)

    # -- Capture ---------------------------------------------------------------------------------------------
    @property
    def running(self) -> bool:
        return self._session is not None

    @property
    def detect_dropped(self) -> int:
        return sum(r.detect_dropped for r in self._remotes.values())

    @property
    def detect_busy_ns(self) -> tuple[int, ...]:
        return tuple(r.busy_ns for r in self._remotes.values())

    @property
    def node_restarts(self) -> int:
        return sum(r.restarts for r in self._remotes.values())

    def start(self) -> None:
        if self._session is not None:
            return
        self.assembler.clear()
        with self._lock:  # the first session heard from after a start is no restart
            for r in self._remotes.values():
                r.session = 0
        c = self.cluster
        session = open_session(c, "centre")
        self._stop.clear()
        self._handles = [
            session.declare_subscriber(wire.all_nodes_key(c.rig, wire.Kind.FRAMES), self._on_frames),
            session.declare_subscriber(wire.all_nodes_key(c.rig, wire.Kind.HELLO), self._on_hello),
            session.declare_subscriber(wire.all_nodes_key(c.rig, wire.Kind.EVENT), self._on_event),
            session.declare_subscriber(wire.all_nodes_key(c.rig, wire.Kind.REPLY), self._on_reply),
            session.liveliness().declare_subscriber(
                f"mvcap/{c.rig}/alive/*", self._on_liveliness, history=True
            ),
        ]
        self._command_pubs = {
            name: session.declare_publisher(wire.node_key(c.rig, name, wire.Kind.COMMAND))
            for name in self._remotes
        }
        self._centre_pub = session.declare_publisher(wire.centre_key(c.rig))
        self._session = session
        self._watchdog = threading.Thread(target=self._watch, name="cluster:watchdog", daemon=True)
        self._watchdog.start()
        log.info(
            "cluster centre: %s on %s, waiting for nodes %s", c.mode, c.endpoint, ", ".join(self._remotes)
        )

    def stop(self, timeout_s: float = 3.0) -> None:
        session, self._session = self._session, None
        if session is None:
            return
        self._stop.set()
        if self._watchdog is not None:
            self._watchdog.join(timeout_s)
        for h in self._handles:
            with contextlib.suppress(Exception):
                h.undeclare()
        session.close()
        self._handles, self._command_pubs = [], {}
        with self._lock:
            for r in self._remotes.values():
                r.connected = False
        for m in self._metrics:
            m.connected = False
            m.fps_hz = 0.0
        for req_id, (fut, _url) in list(self._replies.items()):
            self._replies.pop(req_id, None)
            fut.set_exception(DriverError("cluster", "capture stopped"))

    def expect_first_attempts(self, indices: range) -> None:
        """The cameras `indices` are (re)starting on their node: `wait_first_attempts` waits for them again."""
        for i in indices:
            self._first_attempt[i].clear()

    def wait_first_attempts(self, timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        return all(e.wait(max(0.0, end - time.monotonic())) for e in self._first_attempt)

    def metrics(self, index: int) -> CameraMetrics:
        return self._metrics[index]

    def settings(self, index: int) -> dict[str, Any]:
        return dict(self._settings[index])

    def apply_settings(self, index: int, settings: dict[str, Any]) -> dict[str, Any]:
        if not self.running:
            self._settings[index].update(settings)
            return dict(self._settings[index])
        result = self._request(index, lambda req_id, camera: ApplySettings(req_id, camera, settings))
        if not isinstance(result, dict):
            raise DriverError(self.specs[index].url, "capture node answered settings with something else")
        self._settings[index].update(settings)
        return result

    def set_mask(self, index: int, discs: tuple[tuple[float, float, float], ...]) -> None:
        """Detect camera `index`'s frames on its node with these reflection-mask discs (x, y, radius px)."""
        self._request(index, lambda req_id, camera: SetMask(req_id, camera, discs))

    def jpeg(self, index: int, quality: int = 80) -> bytes | None:
        if not self.running:
            return None
        data = self._request(index, lambda req_id, camera: EncodeJpeg(req_id, camera, quality))
        if isinstance(data, dict):
            raise DriverError(self.specs[index].url, "capture node answered a preview request with settings")
        return data

    # -- status ----------------------------------------------------------------------------------------------
    def status(self) -> ClusterStatus:
        now = time.monotonic_ns()
        with self._lock:
            remotes = list(self._remotes.values())
            newest = max((r.newest_trigger for r in remotes), default=-1)
            nodes = tuple(self._node_status(r, now, newest) for r in remotes)
        down = [n for n in nodes if not n.connected]
        n_cams = len(self.specs)
        have = n_cams - sum(len(n.cameras) for n in down)
        if not down:
            message = f"all {len(nodes)} nodes connected"
        else:
            parts = [f"{n.name} ({n.state}{': ' + n.error if n.error else ''})" for n in down]
            message = f"fusing with {have} of {n_cams} cameras: node {', '.join(parts)}"
        c = self.cluster
        return ClusterStatus(c.rig, c.mode, c.endpoint, wire.WIRE_VERSION, bool(down), message, nodes)

    def _node_status(self, r: _Remote, now_ns: int, newest: int) -> NodeStatus:
        if r.refused is not None:
            state = "refused"
        elif r.connected:
            state = "connected"
        else:
            state = "disconnected" if r.seen else "never seen"
        transit = wire_ms = None
        recent = [(d, w) for t, d, w in r.transit_ns if now_ns - t < _TRANSIT_WINDOW_NS]
        if recent:
            p99 = np.percentile(np.asarray(recent, dtype=np.int64), 99, axis=0)
            transit, wire_ms = round(float(p99[0]) / 1e6, 3), round(float(p99[1]) / 1e6, 3)
        lag = (
            max(0, newest - r.newest_trigger) * self.period_ns / 1e6
            if r.connected and r.newest_trigger >= 0
            else 0.0
        )
        return NodeStatus(
            name=r.name,
            cameras=r.indices,
            state=state,
            connected=r.connected,
            error=r.refused,
            last_seen_s=round((now_ns - r.last_seen_ns) / 1e9, 3) if r.seen else None,
            lag_ms=round(lag, 3),
            transit_p99_ms=transit,
            wire_p99_ms=wire_ms,
            dropped=r.lost + r.late + r.detect_dropped,
            lost_messages=r.lost,
            late_frames=r.late,
            detect_dropped=r.detect_dropped,
            restarts=r.restarts,
        )

    def transit_ns(self) -> dict[str, list[int]]:
        """Per node, the recent publish → in their frame sets times, ns (comparable where node and centre share a
        clock)."""
        with self._lock:
            return {name: [d for _t, d, _w in r.transit_ns] for name, r in self._remotes.items()}

    def transit_split_ns(self) -> dict[str, list[tuple[int, int]]]:
        """Per node, the recent (publish → Zenoh's callback here, callback → in their frame sets) ns: the wire
        with its threads and this process's GIL, then decoding and assembly."""
        with self._lock:
            return {name: [(w, d - w) for _t, d, w in r.transit_ns] for name, r in self._remotes.items()}

    # -- receiving -------------------------------------------------------------------------------------------
    def _remote_for(self, sample: Any) -> tuple[_Remote, wire.Header, bytes] | None:
        """The sending node, the header and the bytes; None (logged once per cause) when the message is from
        a node the config does not list, of another wire version, or undecodable."""
        key = str(sample.key_expr)
        name = wire.node_of_key(key)
        data = sample.payload.to_bytes()
        remote = self._remotes.get(name)
        if remote is None:
            if name not in self._unknown:
                self._unknown.add(name)
                log.warning("cluster: ignoring node %r: it is not in [cluster] nodes", name)
            return None
        try:
            header = wire.decode_header(data)
        except wire.WireError as err:
            self._refuse(
                remote,
                f"node {name} {err}" if isinstance(err, wire.WireVersionError) else f"node {name}: {err}",
            )
            return None
        if remote.refused is not None and remote.session == header.session:
            return None
        return remote, header, data

    def _refuse(self, remote: _Remote, reason: str) -> None:
        with self._lock:
            first = remote.refused != reason
            remote.refused = reason
            remote.seen = True
            remote.last_seen_ns = time.monotonic_ns()
        if first:
            log.error("cluster: refusing %s", reason)
        self._set_connected(remote, False, reason)

    def _alive(self, remote: _Remote, header: wire.Header) -> None:
        """The node spoke: note it, count a restart on a new session, take it back if it was disconnected."""
        now = time.monotonic_ns()
        back = False
        with self._lock:
            if remote.session != header.session:
                if remote.session != 0:
                    remote.restarts += 1
                    for i in remote.indices:
                        self._reconnect_base[i] = self._metrics[i].reconnects + 1
                    log.info("cluster: node %s restarted (new session)", remote.name)
                remote.session = header.session
                remote.last_frames_seq = 0
                remote.refused = None
            remote.last_seen_ns = now
            remote.seen = True
            back = not remote.connected and remote.refused is None
        if back:
            self._set_connected(remote, True)

    def _on_hello(self, sample: Any) -> None:
        got = self._remote_for(sample)
        if got is None:
            return
        remote, header, data = got
        try:
            hello, _ = wire.decode_json(data)
        except wire.WireError as err:
            self._refuse(remote, f"node {remote.name}: hello: {err}")
            return
        ids = tuple(hello.get("camera_ids", ()))
        urls = tuple(hello.get("urls", ()))
        if ids != remote.camera_ids or urls != remote.urls:
            with self._lock:
                remote.session = header.session
            self._refuse(
                remote,
                f"node {remote.name} runs cameras {list(urls)} (ids {list(ids)}) but [cluster] nodes gives it "
                f"{list(remote.urls)} (ids {list(remote.camera_ids)}): give the node and the centre the same config",
            )
            return
        self._alive(remote, header)

    def _on_frames(self, sample: Any) -> None:
        t_rx_ns = time.monotonic_ns()
        got = self._remote_for(sample)
        if got is None or not self.running:
            return
        remote, header, data = got
        self._alive(remote, header)
        try:
            frames = wire.decode_frames(data, remote.camera_ids, remote.indices)
        except wire.WireError as err:
            log.warning("cluster: node %s sent frames that do not decode: %s", remote.name, err)
            return
        with self._lock:
            if remote.refused is not None:
                return
            if remote.last_frames_seq and header.seq > remote.last_frames_seq + 1:
                remote.lost += header.seq - remote.last_frames_seq - 1
            remote.last_frames_seq = max(remote.last_frames_seq, header.seq)
            remote.late += self.assembler.add_many(frames)  # one lock, one wake-up of fusion at most
            if frames:
                remote.newest_trigger = max(remote.newest_trigger, *(cf.frame.trigger_seq for cf in frames))
            now = time.monotonic_ns()  # added latency: the node's publishing → its frames in their sets here
            remote.transit_ns.append((now, now - header.t_sent_ns, t_rx_ns - header.t_sent_ns))

    def _on_event(self, sample: Any) -> None:
        got = self._remote_for(sample)
        if got is None:
            return
        remote, header, data = got
        try:
            event = wire.event_from_payload(wire.decode_json(data)[0])
        except wire.WireError as err:
            log.warning("cluster: node %s sent an event that does not decode: %s", remote.name, err)
            return
        if not isinstance(event, FinalReport):  # a stopping node's goodbye (it may overtake its token's end)
            self._alive(remote, header)
        self._handle(remote, event)

    def _handle(self, remote: _Remote, event: NodeEvent) -> None:
        idx = remote.indices
        match event:
            case CameraConnected(camera, connected, reconnects):
                m = self._metrics[idx[camera]]
                m.connected, m.reconnects = connected, reconnects + self._reconnect_base[idx[camera]]
                self.assembler.set_expected(idx[camera], connected and remote.connected)
            case FirstAttemptDone(camera):
                self._first_attempt[idx[camera]].set()
            case CameraReport():
                self._mirror(remote, event)
            case FinalReport(reports):
                for r in reports:
                    self._mirror(remote, r)
            case DetectDropped(frames, busy_ns):
                remote.detect_dropped, remote.busy_ns = frames, busy_ns
            case _:
                pass

    def _mirror(self, remote: _Remote, report: CameraReport) -> None:
        i = remote.indices[report.camera]
        report.metrics.reconnects += self._reconnect_base[i]
        self._metrics[i] = report.metrics
        if not remote.connected:
            self._metrics[i].connected = False
        self._settings[i] = report.settings
        if report.metrics.connected:
            self._first_attempt[i].set()

    def _on_reply(self, sample: Any) -> None:
        got = self._remote_for(sample)
        if got is None:
            return
        _remote, _header, data = got
        try:
            reply = wire.reply_from_message(data)
        except (wire.WireError, KeyError, ValueError) as err:
            log.warning("cluster: a reply that does not decode: %s", err)
            return
        entry = self._replies.pop(reply.req_id, None)
        if entry is None:
            return
        fut, url = entry
        if reply.error is None:
            fut.set_result(reply.value)
        elif reply.error.startswith("TimeoutError"):
            fut.set_exception(TimeoutError(f"{url}: {reply.error}"))
        else:
            fut.set_exception(DriverError(url, reply.error))

    def _on_liveliness(self, sample: Any) -> None:
        import zenoh

        remote = self._remotes.get(str(sample.key_expr).rsplit("/", 1)[-1])
        if remote is not None and sample.kind == zenoh.SampleKind.DELETE:
            self._set_connected(remote, False, "its Zenoh session closed")

    # -- health ----------------------------------------------------------------------------------------------
    def _set_connected(self, remote: _Remote, connected: bool, reason: str = "") -> None:
        with self._lock:
            if remote.connected == connected:
                return
            remote.connected = connected
        cams = f"cameras {', '.join(str(i) for i in remote.indices)}"
        if connected:
            log.info("cluster: node %s (%s) connected", remote.name, cams)
        else:
            log.warning("cluster: node %s (%s) lost: %s; fusing without them", remote.name, cams, reason)
        for i in remote.indices:
            if not connected:
                self._metrics[i].connected = False
                self._metrics[i].fps_hz = 0.0
                self._first_attempt[i].set()
            self.assembler.set_expected(i, connected)
        if not connected:
            for req_id, (fut, url) in list(self._replies.items()):
                if url in remote.urls:
                    self._replies.pop(req_id, None)
                    fut.set_exception(DriverError(url, f"capture node {remote.name} is not connected"))

    def _watch(self) -> None:
        timeout_ns = int(self.cluster.node_timeout_ms * 1e6)
        period_s = min(self.cluster.heartbeat_ms, self.cluster.node_timeout_ms / 4) / 1e3
        while not self._stop.wait(period_s):
            now = time.monotonic_ns()
            for r in list(self._remotes.values()):
                if r.connected and now - r.last_seen_ns > timeout_ns:
                    self._set_connected(r, False, f"silent for {self.cluster.node_timeout_ms:.0f} ms")
            header = wire.Header(wire.Kind.CENTRE, self._centre_session, next(self._centre_seq), now)
            with contextlib.suppress(Exception):
                self._centre_pub.put(wire.encode_json(header, {"nodes": list(self._remotes)}))

    # -- requests --------------------------------------------------------------------------------------------
    def _request(
        self, index: int, command: Callable[[int, int], wire.Command], timeout_s: float = 3.0
    ) -> ReplyValue:
        remote = next(r for r in self._remotes.values() if index in r.indices)
        pub = self._command_pubs.get(remote.name)
        if pub is None or not remote.connected:
            raise DriverError(self.specs[index].url, f"capture node {remote.name} is not connected")
        req_id = next(self._req_ids)
        fut: Future[ReplyValue] = Future()
        self._replies[req_id] = (fut, self.specs[index].url)
        cmd = command(req_id, remote.indices.index(index))
        header = wire.Header(wire.Kind.COMMAND, self._centre_session, req_id, time.monotonic_ns())
        pub.put(wire.encode_json(header, wire.command_payload(cmd)))
        try:
            return fut.result(timeout=timeout_s)
        finally:
            self._replies.pop(req_id, None)
