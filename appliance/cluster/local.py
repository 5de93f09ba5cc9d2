"""One host's capture nodes as a cluster on this machine: the node code of `mvcap node`, the centre of a cluster.

Owns `LocalCluster`, the `appliance.capture.Capture` of `mvcap run` with `capture.transport = "zenoh"`: it starts
`nodes` capture-node processes (multiprocessing spawn children, each a contiguous share of the cameras, all on
one software trigger epoch), each running `appliance.cluster.node.serve_node` as `mvcap node` does, and
receives them with the cluster's centre (`appliance.cluster.centre.ClusterCapture`) over Zenoh on a Unix socket
in a private folder (no port to collide, nothing on the network). So one host and many run one code path: the
same node, wire and centre. It restarts a node that dies (with backoff, its cameras' settings and masks kept);
the centre meanwhile fuses without its cameras. A node ignores SIGTERM (systemd signals the whole group) and
stops when this process closes its lifeline pipe or dies. NOT here: the node (`appliance.cluster.node`), the
wire, assembly (`ClusterCapture`).
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import shutil
import tempfile
import threading
import time
import weakref
from collections.abc import Sequence
from dataclasses import dataclass
from multiprocessing.connection import Connection
from multiprocessing.process import BaseProcess
from typing import TYPE_CHECKING, Any

from appliance.capture import CameraMetrics, CameraSpec, FrameSetAssembler
from appliance.cluster.centre import ClusterCapture, ClusterStatus
from appliance.cluster.node import local_node_main
from appliance.config import ClusterConfig, ClusterNodeConfig
from appliance.nodes import NodeHost, NodeProcessOptions, NodeSetup, split_cameras
from mvcap.errors import DriverError

if TYPE_CHECKING:
    from appliance.masks import MaskSet

log = logging.getLogger(__name__)

LOCAL_RIG = "local"


@dataclass
class _Child:
    """One node process hosting the cameras `lo` to `hi` − 1, and the lifeline that keeps it running."""

    name: str
    lo: int
    hi: int
    proc: BaseProcess | None = None
    lifeline: Connection | None = None
    restarts: int = 0


class LocalCluster(NodeHost):
    """`Capture` backed by capture-node processes on this host, speaking Zenoh to a centre in this process."""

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
        self._children = [
            _Child(f"n{k}", lo, hi) for k, (lo, hi) in enumerate(split_cameras(len(self.specs), opt.nodes))
        ]
        self._folder = tempfile.mkdtemp(prefix="mvcap-nodes-")  # the socket: this user's only (0700)
        weakref.finalize(self, shutil.rmtree, self._folder, ignore_errors=True)  # gone with us, or at exit
        self.cluster = ClusterConfig(
            rig=LOCAL_RIG,
            endpoint=f"unixsock-stream/{os.path.join(self._folder, 'zenoh.sock')}",
            nodes=[ClusterNodeConfig(name=c.name, cameras=list(range(c.lo, c.hi))) for c in self._children],
            heartbeat_ms=100.0,
            node_timeout_ms=1000.0,
        )
        self._centre = ClusterCapture(
            self.specs,
            fps_hz,
            list(camera_ids),
            self.cluster,
            deadline_ms=opt.deadline_ms,
            queue_size=opt.queue_size,
        )
        self.assembler: FrameSetAssembler = self._centre.assembler
        self._lock = threading.Lock()
        self._watcher: threading.Thread | None = None
        self._watch_masks()

    # -- Capture ---------------------------------------------------------------------------------------------
    def _node_records(self) -> Sequence[_Child]:
        return self._children

    @property
    def detect_dropped(self) -> int:
        return self._centre.detect_dropped

    @property
    def detect_busy_ns(self) -> tuple[int, ...]:
        return self._centre.detect_busy_ns

    def status(self) -> ClusterStatus:
        """The nodes as the centre sees them (connected, lag, dropped)."""
        return self._centre.status()

    def start(self) -> None:
        if self._running:
            return
        self._centre.start()  # listening before the nodes connect: they join at once, not on a retry
        self._running = True
        self._epoch_ns = time.monotonic_ns()
        with self._lock:
            for child in self._children:
                self._spawn(child)
        self._watcher = threading.Thread(target=self._watch, name="nodes:watch", daemon=True)
        self._watcher.start()

    def _setup(self, child: _Child) -> NodeSetup:
        """What the child runs: its cameras on the shared trigger epoch, their current settings and masks."""
        return self._node_setup(
            child.lo, child.hi, [self._centre.settings(i) for i in range(child.lo, child.hi)]
        )

    def _spawn(self, child: _Child) -> None:
        ctx = mp.get_context("spawn")
        keep, give = ctx.Pipe(duplex=False)  # the child reads `keep`: EOF when this process closes `give`
        name = "mvcap-node" if len(self._children) == 1 else f"mvcap-node-{child.lo}"
        args = (self._setup(child), self.cluster, child.name, self.fps_hz, keep)
        proc = ctx.Process(target=local_node_main, args=args, name=name, daemon=True)
        self._centre.expect_first_attempts(range(child.lo, child.hi))
        proc.start()
        keep.close()
        child.proc, child.lifeline = proc, give

    def _watch(self) -> None:
        """Restart a node that died while capture runs (backoff doubling per restart, at most 30 s)."""
        from multiprocessing.connection import wait

        while self._running:
            with self._lock:
                procs = {c.proc.sentinel: c for c in self._children if c.proc is not None}
            ended = wait(list(procs), timeout=0.2) if procs else []
            if not procs:
                time.sleep(0.2)
            for sentinel in ended:
                child = procs[sentinel]  # type: ignore[index]  # wait() returns the sentinels it was given
                with self._lock:
                    if not self._running or child.proc is None or child.proc.sentinel != sentinel:
                        continue
                    child.proc.join(0.5)  # reaped: its exit code
                    code = child.proc.exitcode
                    child.proc = None
                    if child.lifeline is not None:
                        child.lifeline.close()
                        child.lifeline = None
                    child.restarts += 1
                log.warning(
                    "capture node %s (cameras %d–%d) exited unexpectedly (code %s); restarting",
                    child.name, child.lo, child.hi - 1, code,
                )  # fmt: skip
                delay = self._options.restart_delay_s(child.restarts)
                timer = threading.Timer(delay, self._respawn, args=(child,))
                timer.daemon = True
                timer.start()

    def _respawn(self, child: _Child) -> None:
        with self._lock:
            if self._running and child.proc is None:
                self._spawn(child)

    def wait_first_attempts(self, timeout_s: float) -> bool:
        return self._centre.wait_first_attempts(timeout_s)

    def stop(self, timeout_s: float = 1.5) -> None:
        """Stop every node within `timeout_s` in all (in parallel; the late ones are killed), then the centre."""
        with self._lock:
            self._running = False
            taken = [(c.proc, c.lifeline) for c in self._children]
            for c in self._children:
                c.proc = c.lifeline = None
        for _proc, lifeline in taken:
            if lifeline is not None:
                lifeline.close()  # the node sends its final report and exits
        deadline = time.monotonic() + timeout_s
        procs = [proc for proc, _ in taken if proc is not None]
        for proc in procs:
            proc.join(max(0.0, deadline - time.monotonic()))
        late = [proc for proc in procs if proc.is_alive()]
        if late:
            log.warning("%d capture node(s) did not stop within %.1f s; killing them", len(late), timeout_s)
            for proc in late:
                proc.kill()  # SIGKILL: a node ignores SIGTERM
            for proc in late:
                proc.join(0.5)
        if self._watcher is not None:
            self._watcher.join(1.0)
        self._centre.stop(max(0.1, deadline - time.monotonic()))

    def _send_mask(self, index: int, discs: tuple[tuple[float, float, float], ...]) -> None:
        """Tell the camera's node its new reflection mask (a node (re)started later gets it in its setup)."""
        if not self._running:
            return
        try:
            self._centre.set_mask(index, discs)
        except (DriverError, TimeoutError) as err:
            log.warning("camera %d: reflection mask not sent to its node (%s)", index, err)

    def metrics(self, index: int) -> CameraMetrics:
        return self._centre.metrics(index)

    def settings(self, index: int) -> dict[str, Any]:
        return self._centre.settings(index)

    def apply_settings(self, index: int, settings: dict[str, Any]) -> dict[str, Any]:
        return self._centre.apply_settings(index, settings)

    def jpeg(self, index: int, quality: int = 80) -> bytes | None:
        return self._centre.jpeg(index, quality)
