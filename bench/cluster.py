"""A real cluster on this machine: `mvcap node` processes and a `mvcap run` centre, on loopback or in network
namespaces joined by veth pairs; the harness of the cluster bench scenario and of tests/test_cluster.py.

Owns writing a cluster config (the paper rig's mock cameras split over nodes), `NodeRun` (one `mvcap node`
subprocess, optionally inside `ip netns exec NS`, its output in a log file, started once it printed its line),
`Namespaces` (one namespace per host with a veth pair to the root namespace, link-local addresses that the
test itself assigns, torn down on exit; `available()` says whether this machine lets us make them) and
`run_cluster_bench`, the `cluster` figures of `mvcap bench`. NOT here: what a test asserts.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import subprocess
import time
import urllib.request
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import IO, Any

from appliance.recording import RecordingReader
from bench.harness import MvcapRun, free_port, mvcap_command, stop_process

NODE_RE = "mvcap: node "
START_TIMEOUT_S = 90.0
_SUBNET = "169.254.216"  # link-local, only on the veth pairs this harness makes


def cluster_config(
    *,
    nodes: int,
    cameras: int = 8,
    fps_hz: float = 30.0,
    endpoint: str,
    folder: Path,
    rig_key: str = "bench",
    port: int = 0,
    cluster: bool = True,
    camera_options: dict[str, Any] | None = None,
    capture: dict[str, Any] | None = None,
    node_timeout_ms: float = 1000.0,
    node_endpoints: dict[str, str] | None = None,
    rig: str = "paper",
    url: str = "mock://paper/{i}",
) -> str:
    """A TOML config: `cameras` cameras (`url` with `{i}` the camera index: mock cameras of the paper rig by
    default) of `rig` split over `nodes` nodes n0, n1, ... (or, with `cluster=False`, the same cameras on one
    host)."""
    lines = [
        "schema_version = 1",
        f"rig = {json.dumps(rig)}",
        'scene = "walk"',
        "[capture]",
        f"fps_hz = {fps_hz}",
    ]
    lines += [f"{k} = {json.dumps(v)}" for k, v in (capture or {}).items()]
    lines += ["[recording]", f'folder = "{folder}"', "[server]", f"port = {port}"]
    if cluster:
        lines += [
            "[cluster]",
            f'rig = "{rig_key}"',
            f'endpoint = "{endpoint}"',
            f"node_timeout_ms = {node_timeout_ms}",
        ]
        for k in range(nodes):
            ids = list(range(cameras * k // nodes, cameras * (k + 1) // nodes))
            lines += ["[[cluster.nodes]]", f'name = "n{k}"', f"cameras = {ids}"]
            if f"n{k}" in (node_endpoints or {}):
                lines.append(f'endpoint = "{(node_endpoints or {})[f"n{k}"]}"')
    opts = ""
    if camera_options:
        opts = "options = { " + ", ".join(f"{k} = {json.dumps(v)}" for k, v in camera_options.items()) + " }"
    for i in range(cameras):
        lines += ["[[cameras]]", f"url = {json.dumps(url.format(i=i))}"] + ([opts] if opts else [])
    return "\n".join(lines) + "\n"


class NodeRun:
    """`mvcap node --config FILE --name NAME` as a subprocess (inside `netns` when given)."""

    def __init__(
        self,
        config: Path,
        name: str,
        log_path: Path,
        netns: str | None = None,
        env: dict[str, str] | None = None,
    ) -> None:
        self.name = name
        self.log_path = log_path
        self._log: IO[bytes] = log_path.open("wb")
        prefix = ["ip", "netns", "exec", netns] if netns else []
        cmd = [*prefix, *mvcap_command(), "node", "--config", str(config), "--name", name]
        self.proc = subprocess.Popen(
            cmd, stdout=self._log, stderr=subprocess.STDOUT, env={**os.environ, **(env or {})}
        )

    def log_text(self) -> str:
        return self.log_path.read_text(errors="replace")

    def wait_running(self, timeout_s: float = START_TIMEOUT_S) -> None:
        end = time.monotonic() + timeout_s
        while NODE_RE not in self.log_text():
            if self.proc.poll() is not None or time.monotonic() > end:
                raise RuntimeError(f"mvcap node {self.name} did not start; its log: {self.log_text()[-800:]}")
            time.sleep(0.05)

    def kill(self) -> None:
        """SIGKILL (a node that dies)."""
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(20)

    def stop(self, timeout_s: float = 10.0) -> int | None:
        code = stop_process(self.proc, timeout_s)
        self._log.close()
        return code

    def __enter__(self) -> NodeRun:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _ip(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20, check=False)


@dataclass(frozen=True)
class Host:
    """One namespace: its name and its address on its veth pair."""

    netns: str
    address: str


class Namespaces:
    """`n` network namespaces ("hosts"), each joined by its own veth pair to a bridge in the root namespace,
    where the centre runs at `centre_address` (`_SUBNET.1/24`); namespace k is `_SUBNET.(k+2)`. `cut(k)` takes
    node k's link down, as a pulled cable does."""

    def __init__(self, n: int, tag: str) -> None:
        self.tag = tag[:6]
        self.bridge = f"mvb{self.tag}"
        self.centre_address = f"{_SUBNET}.1"
        self.hosts: list[Host] = []
        self._made = 0
        try:
            self._run(("link", "add", self.bridge, "type", "bridge"))
            self._run(("addr", "add", f"{self.centre_address}/24", "dev", self.bridge))
            self._run(("link", "set", self.bridge, "up"))
            for k in range(n):
                ns, root, inner = f"mvc{self.tag}{k}", f"mvr{self.tag}{k}", f"mvn{self.tag}{k}"
                self._made = k + 1
                for step in [
                    ("netns", "add", ns),
                    ("link", "add", root, "type", "veth", "peer", "name", inner),
                    ("link", "set", inner, "netns", ns),
                    ("link", "set", root, "master", self.bridge),
                    ("link", "set", root, "up"),
                    ("-n", ns, "addr", "add", f"{_SUBNET}.{k + 2}/24", "dev", inner),
                    ("-n", ns, "link", "set", inner, "up"),
                    ("-n", ns, "link", "set", "lo", "up"),
                ]:
                    self._run(step)
                self.hosts.append(Host(ns, f"{_SUBNET}.{k + 2}"))
        except BaseException:
            self.close()
            raise

    @staticmethod
    def _run(step: tuple[str, ...]) -> None:
        r = _ip(*step)
        if r.returncode != 0:
            raise OSError(f"ip {' '.join(step)}: {r.stderr.strip()}")

    def cut(self, k: int, up: bool = False) -> None:
        """Take node k's link down (or up again)."""
        _ip("link", "set", f"mvr{self.tag}{k}", "up" if up else "down")

    def close(self) -> None:
        for k in range(self._made):
            _ip("link", "del", f"mvr{self.tag}{k}")
            _ip("netns", "del", f"mvc{self.tag}{k}")
        _ip("link", "del", self.bridge)
        self.hosts = []

    def __enter__(self) -> Namespaces:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    @staticmethod
    def available() -> tuple[bool, str]:
        """Whether this machine lets us make namespaces and veth pairs (root, iproute2), and why not."""
        if os.geteuid() != 0:
            return False, "not root"
        try:
            with Namespaces(1, f"p{os.getpid() % 10000}"):
                return True, ""
        except (OSError, FileNotFoundError, subprocess.SubprocessError) as err:
            return False, str(err)


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that was free a moment ago."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def get_json(url: str) -> dict[str, Any]:
    with urllib.request.urlopen(url, timeout=10) as r:
        data: dict[str, Any] = json.loads(r.read())
    return data


def wait_for(pred: Any, timeout_s: float, what: str, poll_s: float = 0.05) -> Any:
    end = time.monotonic() + timeout_s
    while True:
        with contextlib.suppress(OSError, ValueError, KeyError):
            v = pred()
            if v:
                return v
        if time.monotonic() > end:
            raise TimeoutError(f"timed out after {timeout_s:.0f} s waiting for {what}")
        time.sleep(poll_s)


def node_states(status: dict[str, Any]) -> dict[str, str]:
    return {n["name"]: n["state"] for n in status["cluster"]["nodes"]}


def start_nodes(
    config: Path, names: Sequence[str], work: Path, netns: Sequence[str | None] = ()
) -> list[NodeRun]:
    runs = []
    for k, name in enumerate(names):
        ns = netns[k] if k < len(netns) else None
        runs.append(NodeRun(config, name, work / f"node-{name}.log", ns))
    for r in runs:
        r.wait_running()
    return runs


@contextlib.contextmanager
def running(runs: list[NodeRun]) -> Iterator[list[NodeRun]]:
    try:
        yield runs
    finally:
        for r in runs:
            r.stop()


def centre(config: Path, work: Path, name: str = "centre", env: dict[str, str] | None = None) -> MvcapRun:
    return MvcapRun(config, work / f"{name}.log", port=free_port(), env=env)


# -- the bench scenarios ----------------------------------------------------------------------------------------
CLUSTER_NODES = 4
CLUSTER_CAMERAS = 8
CLUSTER_FPS = 30.0
SCALE_CAMERAS = 32
SCALE_FPS = 120.0
SCALE_REPLAY_FRAMES = 120
"""Frames each scale camera holds (1 s, 1.4 GB for 32 cameras): the replay loops back and forth, and at each turn
every marker reverses at once, which no motion does (24 frames: 2.6 turns a second, the 32-camera fusion's p99
7.2 ms a set offline; 120 frames: 4.0 ms)."""
NODE_ENV = {"MVCAP_KERNELS": "numpy"}
"""The bench's nodes detect with the NumPy reference: no numba to load at each start (seconds under load), which
is most of a node's start-up; what is measured (publish → in its set at the centre) does not include detection."""


def _window_counts(status: dict[str, Any]) -> int:
    nodes = status["cluster"]["nodes"]
    return int(sum(n["lost_messages"] + n["late_frames"] + n["detect_dropped"] for n in nodes))


def _p99_transit_ms(
    status: dict[str, Any], names: Sequence[str] | None = None, key: str = "transit_p99_ms"
) -> float | None:
    values = [
        n[key]
        for n in status["cluster"]["nodes"]
        if n[key] is not None and (names is None or n["name"] in names)
    ]
    return max(values) if values else None


def _take(url: str, name: str) -> str:
    req = urllib.request.Request(
        url + "/api/v1/recordings", json.dumps({"name": name}).encode(), {"Content-Type": "application/json"}
    )
    with urllib.request.urlopen(req, timeout=30) as r:
        return str(json.loads(r.read())["id"])


def _stop_take(url: str, take: str) -> None:
    req = urllib.request.Request(
        f"{url}/api/v1/recordings/{take}/stop", b"{}", {"Content-Type": "application/json"}
    )
    urllib.request.urlopen(req, timeout=30).close()


def kill_gap(framesets: Sequence[dict[str, Any]], t_kill_ns: int, period_ns: int) -> dict[str, Any]:
    """How fusion went on across a node's death at `t_kill_ns` (one clock: one machine), from a take's frame
    sets: the largest step in trigger numbers among the sets exposed from one period before the kill to 1 s
    after it (1 = not one frame period lost), and how many of those sets lacked the dead node's cameras."""
    near = [d for d in framesets if t_kill_ns - period_ns <= d["t_exposure_ns"] <= t_kill_ns + 1_000_000_000]
    frames = sorted(d["frame"] for d in near)
    steps = [b - a for a, b in itertools.pairwise(frames)]
    return {
        "kill_max_trigger_step": max(steps, default=None),
        "kill_sets_without_node": sum(bool(d["missing"]) for d in near),
        "kill_sets_seen": len(near),
    }


def run_cluster_bench(
    window_s: float,
    work: Path,
    say: Any = print,
    scale_window_s: float | None = None,
    n_nodes: int = CLUSTER_NODES,
) -> dict[str, Any]:
    """`n_nodes` `mvcap node` processes (`--quick`: 2, whose start-up is most of its time) with `CLUSTER_CAMERAS` mock cameras in all and a centre: half the
    nodes in network namespaces when this machine allows it (the rest, or all without namespaces, on this
    host's own addresses). Measures, over `window_s`: the p99 added latency, a node's publishing (its
    `CLOCK_MONOTONIC` in the message header) to the centre having put the frames in their frame sets (the same
    clock: one machine), for the nodes across namespaces and on the same host; the frames dropped on the way
    (lost + late + detection); then a node killed while a take records: whether fusion went on within one frame
    period (the take's trigger numbers), how long until the centre noticed, and, once it is started again,
    from its "running" line until the centre has it back (`node_kill_recovery_s`). With `scale_window_s`, also
    `scale`: `SCALE_CAMERAS` replay cameras over 4 nodes at `SCALE_FPS` for that long (`run_scale_bench`)."""
    ok, why = Namespaces.available()
    names = [f"n{k}" for k in range(n_nodes)]
    in_ns = n_nodes // 2 if ok else 0
    result: dict[str, Any] = {"nodes": n_nodes, "cameras": CLUSTER_CAMERAS, "namespaces": ok}
    if not ok:
        result["namespaces_unavailable"] = why
    t0 = time.monotonic()
    with contextlib.ExitStack() as stack:
        ns = stack.enter_context(Namespaces(in_ns, f"b{os.getpid() % 1000}")) if ok else None
        host = ns.centre_address if ns is not None else "127.0.0.1"
        config = work / "cluster.toml"
        config.write_text(
            cluster_config(
                nodes=n_nodes,
                cameras=CLUSTER_CAMERAS,
                fps_hz=CLUSTER_FPS,
                endpoint=f"tcp/{host}:{free_port()}",
                folder=work / "cluster-takes",
                node_timeout_ms=300,
            )
        )
        netns: list[str | None] = [h.netns for h in ns.hosts] if ns is not None else []
        netns += [None] * (n_nodes - len(netns))
        say(f"cluster: {n_nodes} nodes ({in_ns} in network namespaces), {CLUSTER_CAMERAS} cameras")
        nodes = stack.enter_context(
            running(
                [NodeRun(config, n, work / f"node-{n}.log", netns[k], NODE_ENV) for k, n in enumerate(names)]
            )
        )
        run = stack.enter_context(
            centre(config, work, "cluster-centre", NODE_ENV)
        )  # starts while the nodes do
        for node in nodes:
            node.wait_running()
        url = run.url + "/api/v1/status"
        wait_for(
            lambda: set(node_states(get_json(url)).values()) == {"connected"}, 60, "every node connected"
        )
        result["startup_s"] = round(time.monotonic() - t0, 2)
        # warm-up, as the live runs have: the first sets after the nodes joined, and the centre loading its
        # kernels and the assignment solver in the background once the first set is fused (appliance.compose)
        time.sleep(3.0)
        before = get_json(url)
        time.sleep(window_s)
        after = get_json(url)
        result["p99_added_ms"] = _p99_transit_ms(after)
        result["p99_added_namespaces_ms"] = _p99_transit_ms(after, names[:in_ns]) if in_ns else None
        result["p99_added_same_host_ms"] = _p99_transit_ms(after, names[in_ns:])
        result["p99_wire_ms"] = _p99_transit_ms(after, key="wire_p99_ms")
        result["added_latency_definition"] = (
            "node's CLOCK_MONOTONIC when it publishes a frame set → the centre's, once those frames are in their "
            "frame sets (p99 over the last 5 s, worst node)"
        )
        result["dropped"] = _window_counts(after) - _window_counts(before)
        result["sets_dropped"] = after["capture"]["dropped_sets"] - before["capture"]["dropped_sets"]
        result["fused_per_s"] = round(
            (after["pipeline"]["fused"] - before["pipeline"]["fused"]) / window_s, 1
        )
        victim = 0  # in a namespace when there are any
        take = _take(run.url, "node kill")
        time.sleep(0.5)
        t_kill = time.monotonic()
        t_kill_ns = time.monotonic_ns()
        nodes[victim].kill()
        wait_for(
            lambda: node_states(get_json(url))[names[victim]] != "connected", 20, "the kill noticed", 0.01
        )
        result["node_kill_detected_s"] = round(time.monotonic() - t_kill, 3)
        # the take goes on through the node's restart (seconds), which covers the second after the kill
        t_spawn = time.monotonic()
        nodes[victim] = NodeRun(config, names[victim], work / "node-again.log", netns[victim], NODE_ENV)
        nodes[victim].wait_running()
        t_ready = time.monotonic()
        wait_for(lambda: node_states(get_json(url))[names[victim]] == "connected", 30, "the node back", 0.01)
        t_back = time.monotonic()
        _stop_take(run.url, take)
        result["node_kill_recovery_s"] = round(max(0.0, t_back - t_ready), 3)  # from its "running" line
        result["node_restart_s"] = round(t_back - t_spawn, 3)  # from spawning it (Python's start-up too)
        sets = list(RecordingReader(work / "cluster-takes" / f"{take}.mcap").framesets())
        result.update(kill_gap(sets, t_kill_ns, round(1e9 / CLUSTER_FPS)))
        result["window_s"] = window_s
        result["fps_hz"] = CLUSTER_FPS
    result["scenario_s"] = round(time.monotonic() - t0, 1)
    if scale_window_s is not None:
        result["scale"] = run_scale_bench(scale_window_s, work, say)
    return result


def run_scale_bench(window_s: float, work: Path, say: Any = print) -> dict[str, Any]:
    """`SCALE_CAMERAS` replay cameras (`drivers.replay`: frames rendered once, served from memory at the trigger
    rate) on a ring rig over 4 `mvcap node` processes at `SCALE_FPS`, a centre on this host: over `window_s`,
    the frame sets dropped (fusion behind), incomplete (a camera's frame late or lost) and fused, the frames
    lost on the way, and the added latency p99."""
    from bench.offline import ring_rig
    from mvcap.rigfile import save_rig

    rig = work / f"ring{SCALE_CAMERAS}.json"
    save_rig(ring_rig(SCALE_CAMERAS), rig)
    config = work / "scale.toml"
    config.write_text(
        cluster_config(
            nodes=CLUSTER_NODES,
            cameras=SCALE_CAMERAS,
            fps_hz=SCALE_FPS,
            endpoint=f"tcp/127.0.0.1:{free_port()}",
            folder=work / "scale-takes",
            rig=str(rig),
            url="replay://mock/" + str(rig) + "/{i}",
            camera_options={"frames": SCALE_REPLAY_FRAMES},
        )
    )
    say(f"cluster scale: {SCALE_CAMERAS} replay cameras over {CLUSTER_NODES} nodes at {SCALE_FPS:g} fps, "
        f"{window_s:g} s")  # fmt: skip
    names = [f"n{k}" for k in range(CLUSTER_NODES)]
    out: dict[str, Any] = {"nodes": CLUSTER_NODES, "cameras": SCALE_CAMERAS, "fps_hz": SCALE_FPS}
    with contextlib.ExitStack() as stack:
        nodes = stack.enter_context(running([NodeRun(config, n, work / f"scale-{n}.log") for n in names]))
        run = stack.enter_context(centre(config, work, "scale-centre"))
        for node in nodes:
            node.wait_running()
        url = run.url + "/api/v1/status"
        wait_for(
            lambda: set(node_states(get_json(url)).values()) == {"connected"}, 120, "every node connected"
        )
        time.sleep(3.0)  # warm-up
        before = get_json(url)
        time.sleep(window_s)
        after = get_json(url)
    cap_a, cap_b = after["capture"], before["capture"]
    out.update(
        window_s=window_s,
        sets=cap_a["sets"] - cap_b["sets"],
        sets_dropped=cap_a["dropped_sets"] - cap_b["dropped_sets"],
        incomplete_sets=cap_a["incomplete_sets"] - cap_b["incomplete_sets"],
        fused_per_s=round((after["pipeline"]["fused"] - before["pipeline"]["fused"]) / window_s, 1),
        frames_dropped=_window_counts(after) - _window_counts(before),
        p99_added_ms=_p99_transit_ms(after),
        load_average=[round(x, 2) for x in os.getloadavg()],
    )
    return out


# -- one host's hand-over: pipe or Zenoh ------------------------------------------------------------------------
HANDOVER_CAMERAS = 8
HANDOVER_BLOBS = 25
HANDOVER_FPS = 120.0


def _handover_batch(k: int, rng: Any) -> bytes:
    """Frame set `k` as a node's batch: `HANDOVER_CAMERAS` packed frames of `HANDOVER_BLOBS` blobs each."""
    import numpy as np

    from appliance.nodes import pack_frame
    from mvcap.messages import Blobs2D, Frame

    image = np.zeros((0, 0), np.uint8)
    t_ns = k * round(1e9 / HANDOVER_FPS)
    parts = []
    for c in range(HANDOVER_CAMERAS):
        n = HANDOVER_BLOBS
        b = Blobs2D(c, k, t_ns, rng.random((n, 2)) * 700, rng.random(n), rng.random(n))
        packed = pack_frame(c, Frame(c, k, k, t_ns, t_ns, image, 800.0), b, t_ns)
        parts.append(len(packed).to_bytes(4, "little") + packed)
    return b"".join(parts)


def _handover_node(transport: str, target: Any, n_sets: int, cpu_file: str) -> None:
    """The sending side (a spawned child): `n_sets` batches at `HANDOVER_FPS`, on the pipe `target` (a tag, the
    send time, the batch) or as Zenoh node n0 of the cluster `target` (the wire's header carries the send time);
    the CPU time of its sending loop (s, start-up excluded) written to `cpu_file`."""
    import numpy as np

    rng = np.random.default_rng(0)
    send: Any
    if transport == "pipe":

        def send(batch: bytes) -> None:
            target.send_bytes(b"B" + time.monotonic_ns().to_bytes(8, "little") + batch)

    else:
        from appliance.cluster import wire
        from appliance.cluster.node import Publisher
        from appliance.cluster.session import open_session

        session = open_session(target, "node", "n0")
        pub = Publisher(session, target.rig, "n0")
        time.sleep(1.0)  # connected before the first set

        def send(batch: bytes) -> None:
            pub.put(wire.Kind.FRAMES, wire.encode(pub.header(wire.Kind.FRAMES), batch))

    _handover_batch(0, rng)  # imports done
    cpu0, t0 = time.process_time(), time.monotonic()
    for k in range(n_sets):
        time.sleep(max(0.0, t0 + k / HANDOVER_FPS - time.monotonic()))
        send(_handover_batch(k, rng))
    Path(cpu_file).write_text(str(time.process_time() - cpu0))
    if transport == "pipe":
        target.close()
    else:
        time.sleep(0.5)
        session.close()


def run_handover_bench(transport: str, n_sets: int = 1200) -> dict[str, Any]:
    """One host's node → fusion-process hand-over alone: a child sends `n_sets` frame sets (8 cameras × 25
    blobs) at 120 Hz over `transport` ("pipe": `appliance.nodes`' pipe and receive path; "zenoh": a Zenoh node
    on a Unix socket into `appliance.cluster.centre.ClusterCapture`, as `capture.transport = "zenoh"` runs), into
    a `FrameSetAssembler`. CPU time per set of the receiving process and of the child, and the added latency."""
    import multiprocessing as mp
    import resource
    import shutil
    import tempfile

    import numpy as np

    from appliance.capture import CameraSpec, FrameSetAssembler
    from appliance.cluster.centre import ClusterCapture
    from appliance.config import ClusterConfig, ClusterNodeConfig
    from appliance.nodes import unpack_batch

    ctx = mp.get_context("spawn")
    ids = tuple(range(HANDOVER_CAMERAS))
    added_ns: list[int] = []
    split_ns: list[tuple[int, int]] = []
    folder = tempfile.mkdtemp(prefix="mvcap-handover-")
    cpu_file = os.path.join(folder, "node-cpu")
    try:
        if transport == "pipe":
            assembler = FrameSetAssembler(HANDOVER_CAMERAS, round(1e9 / HANDOVER_FPS), 25_000_000, 4096)
            rx, tx = ctx.Pipe(duplex=False)
            proc = ctx.Process(target=_handover_node, args=(transport, tx, n_sets, cpu_file))
            proc.start()
            tx.close()
            r0 = resource.getrusage(resource.RUSAGE_SELF)
            while True:
                try:
                    data = rx.recv_bytes()
                except EOFError:
                    break
                t_rx_ns = time.monotonic_ns()
                t_sent_ns = int.from_bytes(data[1:9], "little")
                assembler.add_many(unpack_batch(data, ids, 9, ids))  # as `ProcessCapture._receive`
                t_in_ns = time.monotonic_ns()
                added_ns.append(t_in_ns - t_sent_ns)
                split_ns.append((t_rx_ns - t_sent_ns, t_in_ns - t_rx_ns))
            proc.join()
        else:
            cluster = ClusterConfig(
                rig="handover",
                endpoint=f"unixsock-stream/{folder}/zenoh.sock",
                nodes=[ClusterNodeConfig(name="n0", cameras=list(ids))],
            )
            specs = [CameraSpec(f"mock://paper/{i}", {}, {}) for i in ids]
            capture = ClusterCapture(specs, HANDOVER_FPS, list(ids), cluster, queue_size=4096)
            capture.start()
            proc = ctx.Process(target=_handover_node, args=(transport, cluster, n_sets, cpu_file))
            proc.start()
            r0 = resource.getrusage(resource.RUSAGE_SELF)
            proc.join()
            added_ns = capture.transit_ns()["n0"]
            split_ns = capture.transit_split_ns()["n0"]
            capture.stop()
        r1 = resource.getrusage(resource.RUSAGE_SELF)
        node_cpu_s = float(Path(cpu_file).read_text())
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    got = max(len(added_ns), 1)
    added_ms = np.asarray(added_ns, dtype=np.float64) / 1e6
    split_ms = np.asarray(split_ns, dtype=np.float64).reshape(-1, 2) / 1e6

    def pct(values: Any, q: float) -> float | None:
        return round(float(np.percentile(values, q)), 3) if len(values) else None

    return {
        "transport": transport,
        "sets_sent": n_sets,
        "sets_received": len(added_ns),
        "receiver_cpu_us_per_set": round((r1.ru_utime + r1.ru_stime - r0.ru_utime - r0.ru_stime) * 1e6 / got),
        "node_cpu_us_per_set": round(node_cpu_s * 1e6 / n_sets),  # its sending loop (all its threads)
        "added_p50_ms": pct(added_ms, 50),
        "added_p99_ms": pct(added_ms, 99),
        # the hops: sent → the receiving thread has the message (the wire, its threads, the receiver's GIL), then
        # → its frames decoded and in their sets
        "wire_p50_ms": pct(split_ms[:, 0], 50),
        "wire_p99_ms": pct(split_ms[:, 0], 99),
        "assemble_p50_ms": pct(split_ms[:, 1], 50),
        "assemble_p99_ms": pct(split_ms[:, 1], 99),
        "load_average": [round(x, 2) for x in os.getloadavg()],
    }


if __name__ == "__main__":
    # python -m bench.cluster handover [pipe|zenoh]: one host's hand-over, both ways
    # python -m bench.cluster scale [SECONDS]: the full level's 32 replay cameras over 4 nodes (default 60 s)
    # python -m bench.cluster quick [SECONDS]: `mvcap bench --quick`'s cluster row alone (2 nodes, default 5 s)
    import sys
    import tempfile

    if sys.argv[1:2] == ["handover"]:
        for transport in sys.argv[2:] or ["pipe", "zenoh"]:
            print(json.dumps(run_handover_bench(transport)), flush=True)
    elif sys.argv[1:2] == ["scale"]:
        with tempfile.TemporaryDirectory(prefix="mvcap-scale-") as tmp:
            seconds = float(sys.argv[2]) if len(sys.argv) > 2 else 60.0
            print(json.dumps(run_scale_bench(seconds, Path(tmp))), flush=True)
    elif sys.argv[1:2] == ["quick"]:
        with tempfile.TemporaryDirectory(prefix="mvcap-cluster-") as tmp:
            seconds = float(sys.argv[2]) if len(sys.argv) > 2 else 5.0
            print(json.dumps(run_cluster_bench(seconds, Path(tmp), lambda *_: None)), flush=True)
    else:
        sys.exit("usage: python -m bench.cluster handover [pipe|zenoh] | scale [SECONDS] | quick [SECONDS]")
