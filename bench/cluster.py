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
) -> str:
    """A TOML config: `cameras` mock cameras of the paper rig split over `nodes` nodes n0, n1, ... (or, with
    `cluster=False`, the same cameras on one host)."""
    lines = ["schema_version = 1", 'rig = "paper"', 'scene = "walk"', "[capture]", f"fps_hz = {fps_hz}"]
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
        lines += ["[[cameras]]", f'url = "mock://paper/{i}"'] + ([opts] if opts else [])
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


# -- the bench scenario -----------------------------------------------------------------------------------------
CLUSTER_NODES = 4
CLUSTER_CAMERAS = 8
CLUSTER_FPS = 30.0


def _window_counts(status: dict[str, Any]) -> int:
    nodes = status["cluster"]["nodes"]
    return int(sum(n["lost_messages"] + n["late_frames"] + n["detect_dropped"] for n in nodes))


def _p99_transit_ms(status: dict[str, Any]) -> float | None:
    values = [n["transit_p99_ms"] for n in status["cluster"]["nodes"] if n["transit_p99_ms"] is not None]
    return max(values) if values else None


def run_cluster_bench(window_s: float, work: Path, say: Any = print) -> dict[str, Any]:
    """`CLUSTER_NODES` `mvcap node` processes with `CLUSTER_CAMERAS` mock cameras in all and a centre: in network
    namespaces when this machine allows it, else on loopback. Measures, over `window_s`: the p99 time from a node
    publishing a frame set to the centre receiving it (one machine: one clock), the frames dropped on the way
    (lost + late + detection), and, after one node is killed and started again, how long from its
    "running" line until the centre has it back (`node_kill_recovery_s`) and how long until the centre noticed
    the kill (`node_kill_detected_s`)."""
    ok, why = Namespaces.available()
    names = [f"n{k}" for k in range(CLUSTER_NODES)]
    result: dict[str, Any] = {"nodes": CLUSTER_NODES, "cameras": CLUSTER_CAMERAS, "namespaces": ok}
    if not ok:
        result["namespaces_unavailable"] = why
    with contextlib.ExitStack() as stack:
        ns = stack.enter_context(Namespaces(CLUSTER_NODES, f"b{os.getpid() % 1000}")) if ok else None
        host = ns.centre_address if ns is not None else "127.0.0.1"
        config = work / "cluster.toml"
        config.write_text(
            cluster_config(
                nodes=CLUSTER_NODES,
                cameras=CLUSTER_CAMERAS,
                fps_hz=CLUSTER_FPS,
                endpoint=f"tcp/{host}:{free_port()}",
                folder=work / "cluster-takes",
                node_timeout_ms=300,
            )
        )
        netns = [h.netns for h in ns.hosts] if ns is not None else []
        say(
            f"cluster: {CLUSTER_NODES} nodes, {CLUSTER_CAMERAS} cameras, {'namespaces' if ok else 'loopback'}"
        )
        nodes = stack.enter_context(
            running(
                [
                    NodeRun(config, n, work / f"node-{n}.log", netns[k] if netns else None)
                    for k, n in enumerate(names)
                ]
            )
        )
        run = stack.enter_context(centre(config, work, "cluster-centre"))  # starts while the nodes start
        for node in nodes:
            node.wait_running()
        url = run.url + "/api/v1/status"
        wait_for(
            lambda: set(node_states(get_json(url)).values()) == {"connected"}, 60, "every node connected"
        )
        time.sleep(2.0)  # warm-up: the first sets after the nodes joined
        before = get_json(url)
        time.sleep(window_s)
        after = get_json(url)
        result["p99_added_ms"] = _p99_transit_ms(after)
        result["dropped"] = _window_counts(after) - _window_counts(before)
        result["sets_dropped"] = after["capture"]["dropped_sets"] - before["capture"]["dropped_sets"]
        result["fused_per_s"] = round(
            (after["pipeline"]["fused"] - before["pipeline"]["fused"]) / window_s, 1
        )
        victim = len(nodes) - 1
        t_kill = time.monotonic()
        nodes[victim].kill()
        wait_for(
            lambda: node_states(get_json(url))[names[victim]] != "connected", 20, "the kill noticed", 0.01
        )
        result["node_kill_detected_s"] = round(time.monotonic() - t_kill, 3)
        t_spawn = time.monotonic()
        nodes[victim] = NodeRun(
            config, names[victim], work / "node-again.log", netns[victim] if netns else None
        )
        nodes[victim].wait_running()
        t_ready = time.monotonic()
        wait_for(lambda: node_states(get_json(url))[names[victim]] == "connected", 30, "the node back", 0.01)
        t_back = time.monotonic()
        result["node_kill_recovery_s"] = round(max(0.0, t_back - t_ready), 3)  # from its "running" line
        result["node_restart_s"] = round(
            t_back - t_spawn, 3
        )  # from spawning the process (Python start-up too)
        result["window_s"] = window_s
        result["fps_hz"] = CLUSTER_FPS
    return result
