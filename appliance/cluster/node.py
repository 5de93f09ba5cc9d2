"""`mvcap node`: one host's cameras and their blob detection, published to the fusion centre over Zenoh.

Owns `serve_node`: a capture node's cameras run by the one capture-node core (`appliance.nodes.CaptureNode`:
one `CameraWorker` thread per camera that only grabs, detection threads, a bounded drop-oldest queue between
them), its messages going to Zenoh (`_ZenohSink`): blobs on `mvcap/<rig>/node/<node>/blobs` (stamped with
trigger sequence and sensor time, `pack_frame`), events and replies beside them, a hello every `heartbeat_ms`
and a liveliness token; commands from the centre (camera settings, previews, masks) on `.../commands`.
`run_node` is `mvcap node` (the node of a config's `[cluster]`), `local_node_main` a single host's node process
(`appliance.cluster.local`). Publishing never blocks a capture or detection thread (Zenoh drops under
congestion; the centre counts the gap). The node runs whether or not a centre listens: a centre that restarts
picks it up from its next message. NOT here: the wire layout (`appliance.cluster.wire`), assembly and fusion
(the centre).
"""

from __future__ import annotations

import contextlib
import gc
import logging
import os
import queue
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from appliance.capture import CameraSpec, WorkerOptions
from appliance.cluster import wire
from appliance.cluster.session import open_session
from appliance.config import AppConfig, ClusterConfig
from appliance.nodes import (
    CaptureNode,
    NodeCommand,
    NodeEvent,
    NodeSetup,
    Reply,
    StopNode,
    serve_commands,
)
from mvcap.errors import ConfigError

if TYPE_CHECKING:
    from multiprocessing.connection import Connection

log = logging.getLogger(__name__)


def node_name(config: AppConfig, name: str | None) -> str:
    """The node this host runs: `name` (`--name`), else `[cluster] node`; `ConfigError` if neither or unknown."""
    cluster = _cluster(config)
    chosen = name or cluster.node
    if chosen is None:
        names = ", ".join(n.name for n in cluster.nodes)
        raise ConfigError(f"cluster: which node is this? pass --name (one of {names}) or set cluster.node")
    cluster.node_named(chosen)
    return chosen


def _cluster(config: AppConfig) -> ClusterConfig:
    if config.cluster is None:
        raise ConfigError(
            "the config has no [cluster] section: a capture node needs it (see docs/deployment.md)"
        )
    return config.cluster


def node_setup(config: AppConfig, name: str) -> NodeSetup:
    """What the capture-node code needs for node `name`: its cameras' specs (their rig indices, the shared
    software trigger epoch), their rig camera ids, detection and reconnect settings."""
    from appliance.tracking_setup import build_setup
    from drivers.base import CaptureContext

    cluster = _cluster(config)
    indices = cluster.node_named(name).cameras
    rig = build_setup(config).rig
    cap = config.capture
    specs = tuple(
        CameraSpec(
            config.cameras[i].url,
            config.cameras[i].backend_options(),
            config.cameras[i].settings.model_dump(exclude_none=True),
            CaptureContext(
                camera_index=i,
                fps_hz=cap.fps_hz,
                scene=config.scene,
                seed=config.seed,
                trigger_epoch_ns=cluster.trigger_epoch_ns,
            ),
        )
        for i in indices
    )
    worker: WorkerOptions = {
        "grab_timeout_s": cap.grab_timeout_s,
        "failures_before_reconnect": cap.failures_before_reconnect,
        "backoff_s": cap.reconnect_backoff_s,
        "backoff_max_s": cap.reconnect_backoff_max_s,
    }
    return NodeSetup(
        specs,
        tuple(rig.cameras[i].id for i in indices),
        config.detection.as_kwargs(),
        worker,
        tuple(s.settings for s in specs),
        cap.gil_switch_interval_us / 1e6,
        cap.detect_threads,
    )


class Publisher:
    """The node's side of the wire: one session id per run, one sequence counter per kind, header and body."""

    def __init__(self, session: Any, rig: str, node: str) -> None:
        import zenoh

        self.session_id = int.from_bytes(os.urandom(8), "little") or 1
        self._seq = dict.fromkeys(wire.Kind, 0)
        self._lock = threading.Lock()
        kw = {"congestion_control": zenoh.CongestionControl.DROP}
        self._pubs = {
            kind: session.declare_publisher(
                wire.node_key(rig, node, kind),
                express=kind == wire.Kind.FRAMES,
                priority=zenoh.Priority.REAL_TIME if kind == wire.Kind.FRAMES else zenoh.Priority.DATA,
                **kw,
            )
            for kind in (wire.Kind.FRAMES, wire.Kind.HELLO, wire.Kind.EVENT, wire.Kind.REPLY)
        }
        self.failed = False

    def header(self, kind: wire.Kind) -> wire.Header:
        with self._lock:
            self._seq[kind] += 1
            seq = self._seq[kind]
        return wire.Header(kind, self.session_id, seq, time.monotonic_ns())

    def put(self, kind: wire.Kind, data: bytes) -> None:
        import zenoh

        try:
            self._pubs[kind].put(data)
        except zenoh.ZError as err:  # log the first failure only; the node keeps capturing
            if not self.failed:
                log.warning("cannot publish %s: %s", kind.name, err)
            self.failed = True
        else:
            if self.failed:
                log.info("publishing again")
            self.failed = False

    def close(self) -> None:
        for pub in self._pubs.values():
            pub.undeclare()


class _ZenohSink:
    """The capture node's `NodeSink` on Zenoh: a frame batch → FRAMES, a node event → EVENT or REPLY (JSON)."""

    def __init__(self, pub: Publisher) -> None:
        self._pub = pub

    def frames(self, batch: bytes) -> None:
        self._pub.put(wire.Kind.FRAMES, wire.encode(self._pub.header(wire.Kind.FRAMES), batch))

    def event(self, event: NodeEvent) -> None:
        if isinstance(event, Reply):
            self._pub.put(wire.Kind.REPLY, wire.reply_message(self._pub.header(wire.Kind.REPLY), event))
        else:
            msg = wire.encode_json(self._pub.header(wire.Kind.EVENT), wire.event_payload(event))
            self._pub.put(wire.Kind.EVENT, msg)

    def close(self) -> None:
        """Nothing: the session outlives the capture node's last message (its `FinalReport`)."""


class _Commands:
    """The centre's commands as the capture node's command source (`recv`): decoded from Zenoh into a queue."""

    def __init__(self, node: str) -> None:
        self._node = node
        self._queue: queue.Queue[NodeCommand] = queue.Queue(maxsize=64)
        self._refused: set[int] = set()

    def on_sample(self, sample: Any) -> None:
        data = sample.payload.to_bytes()
        try:
            wire.decode_header(data)
            cmd = wire.command_from_payload(wire.decode_json(data)[0])
        except wire.WireVersionError as err:
            if err.version not in self._refused:
                log.error("node %s: refusing commands from a centre that %s", self._node, err)
            self._refused.add(err.version)
            return
        except wire.WireError as err:
            log.warning("node %s: a command that does not decode: %s", self._node, err)
            return
        try:
            self._queue.put_nowait(cmd)
        except queue.Full:
            log.warning("node %s: command queue full; dropping %s", self._node, type(cmd).__name__)

    def recv(self) -> NodeCommand:
        return self._queue.get()

    def stop(self) -> None:
        self._queue.put(StopNode())


def _hello(cluster: ClusterConfig, name: str, setup: NodeSetup, fps_hz: float) -> dict[str, Any]:
    return {
        "node": name,
        "rig": cluster.rig,
        "wire_version": wire.WIRE_VERSION,
        "cameras": list(cluster.node_named(name).cameras),
        "camera_ids": list(setup.camera_ids),
        "urls": [s.url for s in setup.specs],
        "fps_hz": fps_hz,
        "pid": os.getpid(),
    }


def run_node(
    config: AppConfig,
    name: str,
    stop: threading.Event,
    on_ready: Callable[[int], None] | None = None,
    open_timeout_s: float = 15.0,
) -> None:
    """Run node `name` of `config` until `stop` is set. `on_ready(cameras connected)` once every camera tried
    to open (systemd READY=1)."""
    serve_node(_cluster(config), name, node_setup(config, name), config.capture.fps_hz, stop, on_ready,
               open_timeout_s)  # fmt: skip


def serve_node(
    cluster: ClusterConfig,
    name: str,
    setup: NodeSetup,
    fps_hz: float,
    stop: threading.Event,
    on_ready: Callable[[int], None] | None = None,
    open_timeout_s: float = 15.0,
) -> None:
    """Run the capture node `name` of `cluster` with `setup`'s cameras until `stop` is set: the one node code of
    `mvcap node` and of a single host's capture nodes (`appliance.cluster.local`)."""
    from mvcap import kernels

    # before the cameras stream: loading the kernels holds the GIL for about a second
    kernels.warm_up_before_live(capture_only=True)
    session = open_session(cluster, "node", name)
    pub = Publisher(session, cluster.rig, name)
    commands = _Commands(name)
    sub = session.declare_subscriber(wire.node_key(cluster.rig, name, wire.Kind.COMMAND), commands.on_sample)
    token = session.liveliness().declare_token(wire.liveliness_key(cluster.rig, name))
    node = CaptureNode(setup, _ZenohSink(pub))
    hello = _hello(cluster, name, setup, fps_hz)
    heartbeat_s = cluster.heartbeat_ms / 1e3

    def beat() -> None:
        while not stop.wait(heartbeat_s):
            pub.put(wire.Kind.HELLO, wire.encode_json(pub.header(wire.Kind.HELLO), hello))

    node.start()
    log.info(
        "node %s: %d cameras, publishing on mvcap/%s/node/%s/*", name, len(setup.specs), cluster.rig, name
    )
    pub.put(wire.Kind.HELLO, wire.encode_json(pub.header(wire.Kind.HELLO), hello))
    beats = threading.Thread(target=beat, name="node:heartbeat", daemon=True)
    beats.start()
    served = threading.Thread(target=serve_commands, args=(commands, node), name="node:commands", daemon=True)
    served.start()
    try:
        end = time.monotonic() + open_timeout_s
        for w in node.workers:
            w.first_attempt.wait(max(0.0, end - time.monotonic()))
        gc.freeze()  # start-up's objects live on: full collections (tens of ms, GIL held) no longer walk them
        if on_ready is not None:
            on_ready(sum(w.metrics.connected for w in node.workers))
        stop.wait()
    finally:
        commands.stop()
        served.join(2.0)
        node.close()  # sends the FinalReport
        stop.set()
        beats.join(2.0)
        token.undeclare()
        sub.undeclare()
        pub.close()
        session.close()
        log.info("node %s stopped", name)


def local_node_main(
    setup: NodeSetup, cluster: ClusterConfig, name: str, fps_hz: float, lifeline: Connection
) -> None:
    """Entry point of a single host's capture-node process (`appliance.cluster.local.LocalCluster`): the same
    node as `mvcap node`, on Zenoh to the centre in the parent. The parent decides when the node stops:
    SIGTERM and SIGINT (systemd and Ctrl-C signal the whole group) are ignored; the node stops when the parent
    closes `lifeline` (or dies), which carries nothing else."""
    import signal
    import sys

    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    sys.setswitchinterval(setup.switch_interval_s)
    stop = threading.Event()

    def watch() -> None:
        with contextlib.suppress(EOFError, OSError):
            lifeline.recv_bytes()
        stop.set()

    threading.Thread(target=watch, name="node:lifeline", daemon=True).start()
    serve_node(cluster, name, setup, fps_hz, stop)
    # Its final report is sent and its session closed: exit now. The interpreter's own exit (Zenoh's runtime
    # torn down at exit) measured over a second here, which the parent's stop budget (1.5 s) cannot wait for.
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)
