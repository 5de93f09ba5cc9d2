"""Capture nodes on several hosts and one fusion centre over Zenoh (issue 16), tested as a user runs them: real
`mvcap node` processes and a real `mvcap run` centre, on loopback (and in network namespaces where this machine
lets the test make them), read through `/api/v1/status` and the takes' MCAP files.

- the wire: frames and events survive the trip exactly; a message of another version is refused, named;
- the config: a camera in two nodes or in none is an error naming it; `mvcap node` without [cluster] says so;
- faults: a node killed (the centre fuses on, says which node and cameras are missing, takes it back when it
  returns), the centre restarted (the nodes keep running), a node of another wire version (refused, in the status);
- a node behind a relay of 20 ms and 1 % datagram loss stays in, its losses counted, the take readable;
- nodes in network namespaces (root only; skipped, saying so, where they cannot be made): a link cut and back;
- the fused output of a cluster equals that of one host with the same mock cameras (IDs, positions to 1e-6 mm)
  over every trigger both fused from the same cameras;
- the node's systemd unit verifies clean.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from appliance.capture import CameraMetrics
from appliance.cluster import wire
from appliance.config import parse_config
from appliance.nodes import CameraReport, DetectDropped, pack_frame
from appliance.recording import RecordingReader
from bench.cluster import Namespaces, NodeRun, centre, cluster_config, free_udp_port, node_states, start_nodes
from bench.harness import MvcapRun, free_port
from bench.relay import UdpRelay
from drivers.base import CameraInfo, SettingRange
from mvcap.errors import ConfigError
from mvcap.messages import Blobs2D, Frame
from tests.cli import MVCAP, run_mvcap
from tests.test_systemd import INSTALL_EXEC, needs_analyze, verify
from tests.waiting import wait_until

NODE_UNIT = Path(__file__).resolve().parents[1] / "systemd" / "mvcap-node.service"


# -- the wire -------------------------------------------------------------------------------------------------
def _frames_message(blobs: list[Blobs2D], seq: int = 1) -> bytes:
    image = np.zeros((0, 0), np.uint8)
    parts = []
    for i, b in enumerate(blobs):
        f = Frame(b.camera_id, 7, b.frame_index, b.t_ns, b.t_ns + 5, image, 800.0)
        packed = pack_frame(i, f, b, b.t_ns + 9)
        parts.append(len(packed).to_bytes(4, "little") + packed)
    header = wire.Header(wire.Kind.FRAMES, 42, seq, 123)
    return wire.encode(header, b"".join(parts))


def test_frames_cross_the_wire_exactly_with_trigger_seq_and_sensor_time() -> None:
    rng = np.random.default_rng(3)
    blobs = [
        Blobs2D(cam, 1000 + cam, 5_000_000_000 + cam, rng.random((n, 2)) * 700, rng.random(n), rng.random(n))
        for cam, n in ((3, 5), (4, 0), (5, 17))
    ]
    msg = _frames_message(blobs)
    assert msg[:4] == b"MVCZ"
    header = wire.decode_header(msg)
    assert (header.kind, header.session, header.seq, header.version) == (wire.Kind.FRAMES, 42, 1, 1)
    frames = wire.decode_frames(msg, (3, 4, 5))
    for cf, b in zip(frames, blobs, strict=True):
        assert cf.frame.trigger_seq == b.frame_index and cf.frame.t_sensor_ns == b.t_ns
        assert cf.blobs is not None and cf.blobs.camera_id == b.camera_id
        np.testing.assert_array_equal(cf.blobs.xy_px, b.xy_px)  # bit for bit, no rounding


def test_a_nodes_frames_land_in_their_set_at_the_centres_camera_indices_and_a_late_batch_is_counted() -> None:
    from appliance.capture import FrameSetAssembler

    rng = np.random.default_rng(4)
    blobs = [Blobs2D(cam, 1000, 5_000_000_000, rng.random((4, 2)) * 700) for cam in (3, 4, 5)]
    msg = _frames_message(blobs)
    frames = wire.decode_frames(msg, (3, 4, 5), (5, 6, 7))  # this node runs the rig's cameras 5, 6 and 7
    assembler = FrameSetAssembler(8, 8_333_333, 25_000_000, queue_size=4)
    for i in range(5):  # the other node is down: its cameras are not waited for
        assembler.set_expected(i, False)
    assert assembler.add_many(frames) == 0
    fs = assembler.get(timeout_s=1.0)
    assert fs is not None and fs.index == 1000 and fs.missing == (0, 1, 2, 3, 4)
    got = [fs.frames[i] for i in (5, 6, 7)]
    assert [cf.frame.camera_id for cf in got if cf is not None] == [3, 4, 5]
    assert assembler.add_many(frames) == 3  # the same trigger again: its set is gone, every frame late
    assert assembler.metrics.late_frames == 3


def test_events_cross_the_wire_as_json_not_pickle() -> None:
    info = CameraInfo("mock://paper/0", "mock", "s0", (752, 480), settings={"exposure_us": 800.0})
    metrics = CameraMetrics(True, 10, 120.0, 1, 2, 0, None, info, {"gain_db": SettingRange(0, 24, "dB")})
    event = CameraReport(0, metrics, {"exposure_us": 800.0})
    msg = wire.encode_json(wire.Header(wire.Kind.EVENT, 1, 1, 0), wire.event_payload(event))
    payload, _ = wire.decode_json(msg)
    assert json.loads(json.dumps(payload)) == payload
    assert wire.event_from_payload(payload) == event
    dropped = DetectDropped(4, 99)
    assert wire.event_from_payload(wire.event_payload(dropped)) == dropped


def test_commands_cross_the_wire_settings_previews_and_masks() -> None:
    from appliance.nodes import ApplySettings, EncodeJpeg, SetMask

    for cmd in (
        ApplySettings(1, 0, {"exposure_us": 700.0, "threshold": 90}),
        EncodeJpeg(2, 1, 70),
        SetMask(3, 1, ((10.0, 20.5, 4.0), (300.0, 200.0, 12.0))),
        SetMask(4, 0, ()),
    ):
        msg = wire.encode_json(wire.Header(wire.Kind.COMMAND, 9, cmd.req_id, 0), wire.command_payload(cmd))
        assert wire.command_from_payload(wire.decode_json(msg)[0]) == cmd
    with pytest.raises(wire.WireError, match="command 'SetMask'"):
        wire.command_from_payload({"type": "SetMask", "req_id": 5, "camera": 0, "discs": [[1.0, 2.0]]})


def test_a_message_of_another_wire_version_is_refused_naming_both_versions() -> None:
    msg = wire.encode_json(wire.Header(wire.Kind.HELLO, 1, 1, 0, version=2), {"node": "x"})
    with pytest.raises(wire.WireVersionError, match="version 2, this mvcap speaks version 1"):
        wire.decode_header(msg)
    with pytest.raises(wire.WireError, match="not an mvcap cluster message"):
        wire.decode_header(b"HTTP" + msg[4:])


# -- the config -----------------------------------------------------------------------------------------------
def _config(nodes: list[dict[str, Any]], n_cameras: int = 4) -> dict[str, Any]:
    return {
        "cameras": [{"url": f"mock://paper/{i}"} for i in range(n_cameras)],
        "cluster": {"nodes": nodes},
    }


def test_a_camera_in_two_nodes_or_in_none_is_an_error_naming_it() -> None:
    with pytest.raises(ConfigError, match="camera 1 is in both 'a' and 'b'"):
        parse_config(_config([{"name": "a", "cameras": [0, 1]}, {"name": "b", "cameras": [1, 2, 3]}]))
    with pytest.raises(ConfigError, match=r"cameras \[3\] belong to no node"):
        parse_config(_config([{"name": "a", "cameras": [0, 1, 2]}]))
    with pytest.raises(ConfigError, match="camera 9 does not exist"):
        parse_config(_config([{"name": "a", "cameras": [0, 1, 2, 3, 9]}]))


def test_mvcap_node_needs_a_cluster_section_and_a_known_name(tmp_path: Path) -> None:
    plain = tmp_path / "plain.toml"
    plain.write_text('[[cameras]]\nurl = "mock://paper/0"\n')
    r = run_mvcap("node", "--config", str(plain))
    assert r.returncode == 2 and "no [cluster] section" in r.stderr
    clustered = tmp_path / "c.toml"
    clustered.write_text(cluster_config(nodes=2, cameras=2, endpoint="tcp/127.0.0.1:1", folder=tmp_path))
    r = run_mvcap("node", "--config", str(clustered), "--name", "zz")
    assert r.returncode == 2 and "no node named 'zz'; the nodes are n0, n1" in r.stderr
    r = run_mvcap("node", "--config", str(clustered))
    assert r.returncode == 2 and "pass --name (one of n0, n1)" in r.stderr


@needs_analyze
def test_node_unit_verifies_without_any_warning(tmp_path: Path) -> None:
    unit = tmp_path / "mvcap-node.service"
    unit.write_text(NODE_UNIT.read_text().replace(INSTALL_EXEC, str(MVCAP)))
    r = verify(unit)
    assert (r.returncode, r.stdout, r.stderr) == (0, "", "")


# -- a live cluster ---------------------------------------------------------------------------------------------
def _status(run: MvcapRun) -> dict[str, Any]:
    return run.status()


def _status_when(
    run: MvcapRun, pred: Callable[[dict[str, Any]], bool], timeout_s: float, what: str
) -> dict[str, Any]:
    """The first status for which `pred` holds, polled until `timeout_s`."""
    seen: list[dict[str, Any]] = []

    def check() -> bool:
        seen.append(_status(run))
        return pred(seen[-1])

    wait_until(check, timeout_s, what, ignore=(OSError,))
    return seen[-1]


def _fused(run: MvcapRun) -> int:
    return int(_status(run)["pipeline"]["fused"])


def _fusing_on(run: MvcapRun, what: str) -> None:
    """The centre's fused count goes on growing."""
    n0 = _fused(run)
    wait_until(lambda: _fused(run) > n0 + 10, 30, f"fusion to go on ({what})", ignore=(OSError,))


def _publish_as(endpoint: str, rig: str, node: str, message: bytes) -> None:
    """Publish raw bytes as node `node` (a node of another mvcap, for the refusal test), through Zenoh."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    with zenoh.open(conf) as session:
        key = wire.node_key(rig, node, wire.Kind.HELLO)
        for _ in range(40):
            session.put(key, message)
            time.sleep(0.05)


@pytest.mark.slow
@pytest.mark.e2e
def test_cluster_fuses_on_through_a_killed_node_a_restarted_centre_and_refuses_another_version(
    tmp_path: Path,
) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config = tmp_path / "rig.toml"
    config.write_text(
        cluster_config(nodes=2, cameras=8, fps_hz=20, endpoint=endpoint, folder=tmp_path / "takes")
    )
    nodes = start_nodes(config, ["n0", "n1"], tmp_path)
    try:
        run = centre(config, tmp_path, "centre-1")
        with run:
            wait_until(
                lambda: set(node_states(_status(run)).values()) == {"connected"}, 60, "both nodes connected"
            )
            _fusing_on(run, "both nodes")
            take = _take(run, "through a node's death")
            s = _status(run)
            assert s["cluster"]["degraded"] is False and all(c["connected"] for c in s["cameras"])
            assert s["capture"]["workers"] == "cluster"

            nodes[1].kill()  # a node dies: fusion goes on with cameras 0-3, the status names what is missing
            s = _status_when(run, lambda st: st["cluster"]["degraded"], 10, "node n1 reported lost")
            assert node_states(s) == {"n0": "connected", "n1": "disconnected"}
            assert "fusing with 4 of 8 cameras: node n1" in s["cluster"]["message"]
            assert "degraded" in s["state"] and "n1" in s["state"]
            assert [c["connected"] for c in s["cameras"]] == [True] * 4 + [False] * 4
            _fusing_on(run, "without n1")

            nodes[1] = NodeRun(config, "n1", tmp_path / "node-n1-again.log")  # it returns
            nodes[1].wait_running()
            s = _status_when(run, lambda st: not st["cluster"]["degraded"], 30, "node n1 back")
            assert {n["name"]: n["restarts"] for n in s["cluster"]["nodes"]} == {"n0": 0, "n1": 1}
            wait_until(lambda: all(c["connected"] for c in _status(run)["cameras"]), 10, "n1's cameras back")
            complete = _status(run)["capture"]["complete_sets"]
            wait_until(  # (a few sets just after its return may still miss it: its first frames in flight)
                lambda: _status(run)["capture"]["complete_sets"] > complete + 30, 60, "complete sets again"
            )
            httpx.post(f"{run.url}/api/v1/recordings/{take}/stop", json={}, timeout=30).raise_for_status()
            sets = list(RecordingReader(tmp_path / "takes" / f"{take}.mcap").framesets())  # the take reads
            missing = [tuple(d["missing"]) for d in sets]
            assert (4, 5, 6, 7) in missing, "sets fused while n1 was dead, without its cameras"
            last_dead = max(i for i, m in enumerate(missing) if m == (4, 5, 6, 7))
            assert missing[last_dead:].count(()) > 5, (
                f"and complete sets again once it was back: {missing[-40:]}"
            )
            run.stop()  # SIGTERM, as systemd stops it

        pids = [n.proc.pid for n in nodes]
        run = centre(config, tmp_path, "centre-2")  # the centre restarts: the same node processes join it
        with run:
            wait_until(lambda: set(node_states(_status(run)).values()) == {"connected"}, 60, "nodes rejoin")
            _fusing_on(run, "after the centre restarted")
            assert [n.proc.pid for n in nodes] == pids and all(n.proc.poll() is None for n in nodes)

            nodes[1].kill()  # and a node of another mvcap takes its place: refused, with the reason
            wait_until(lambda: node_states(_status(run))["n1"] == "disconnected", 10, "n1 lost")
            old = wire.encode_json(wire.Header(wire.Kind.HELLO, 7, 1, 0, version=2), {"node": "n1"})
            _publish_as(endpoint, "bench", "n1", old)
            s = _status_when(run, lambda st: node_states(st)["n1"] == "refused", 10, "n1 refused")
            n1 = next(n for n in s["cluster"]["nodes"] if n["name"] == "n1")
            assert "wire version 2, this mvcap speaks version 1" in n1["error"]
            assert "refusing node n1 speaks cluster wire version 2" in run.log_text()
            _fusing_on(run, "with n1 refused")
    finally:
        for n in nodes:
            n.stop()


def _take(run: MvcapRun, name: str) -> str:
    r = httpx.post(f"{run.url}/api/v1/recordings", json={"name": name}, timeout=30)
    assert r.status_code == 201, r.text
    return str(r.json()["id"])


def _fused_frames(path: Path, n: int) -> dict[int, tuple[tuple[int, ...], np.ndarray, np.ndarray]]:
    """Trigger → (cameras missing from its set, fused ids, fused positions) of a take's triggers below `n`."""
    reader = RecordingReader(path)
    missing = {d["frame"]: tuple(d["missing"]) for d in reader.framesets()}
    return {
        f.frame_index: (missing[f.frame_index], f.ids, f.p_mm) for f in reader.fused() if f.frame_index < n
    }


class _StartedTooLate(Exception):
    """Start-up took longer than the trigger epoch's lead (a loaded machine): try again with a longer one."""


def _cluster_and_one_host(
    tmp_path: Path, lead_s: float, n_sets: int, fps: float
) -> tuple[dict[int, Any], dict[int, Any], dict[str, Any]]:
    """A 2-node cluster and one host, started at once with the same 8 mock cameras on one trigger epoch
    `lead_s` ahead; a take on each from before trigger 0 to trigger `n_sets`; their fused frames and the
    centre's status."""
    tmp_path.mkdir(parents=True, exist_ok=True)
    epoch_ns = time.monotonic_ns() + int(lead_s * 1e9)
    capture = {
        "grab_timeout_s": 60.0,
        "set_deadline_ms": 2000.0,
        "queue_size": 1000,
        "max_set_age_ms": 10000.0,
    }
    common: dict[str, Any] = {
        "cameras": 8,
        "fps_hz": fps,
        "capture": capture,
        "camera_options": {"trigger_epoch_ns": epoch_ns},
        "node_timeout_ms": 5000.0,
    }
    cl_cfg, one_cfg = tmp_path / "cluster.toml", tmp_path / "one.toml"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cl_cfg.write_text(cluster_config(nodes=2, endpoint=endpoint, folder=tmp_path / "cl", **common))
    one_cfg.write_text(cluster_config(nodes=1, cluster=False, endpoint="", folder=tmp_path / "one", **common))
    env = {"MVCAP_KERNELS": "numpy"}  # one backend on both sides, and no compiling to stall the first sets
    nodes = [NodeRun(cl_cfg, name, tmp_path / f"node-{name}.log", env=env) for name in ("n0", "n1")]
    with ThreadPoolExecutor(
        2
    ) as pool:  # start the centre and the one host at once: start-up is the bottleneck
        started = [
            pool.submit(centre, cl_cfg, tmp_path, "centre", env),
            pool.submit(MvcapRun, one_cfg, tmp_path / "one.log", env=env),
        ]
        runs = [f.result() for f in started]
    cl, one = runs
    try:
        for n in nodes:
            n.wait_running()
        if time.monotonic_ns() > epoch_ns - 2_000_000_000:
            raise _StartedTooLate
        ids = [_take(cl, "cluster"), _take(one, "one")]
        for run in runs:
            _status_when(run, lambda st: st["pipeline"]["last_frame"] >= n_sets, lead_s + 120, "sets fused")
        for run, take in zip(runs, ids, strict=True):
            httpx.post(f"{run.url}/api/v1/recordings/{take}/stop", json={}, timeout=30).raise_for_status()
        status = _status(cl)
    finally:
        for run in runs:
            run.kill()
        for n in nodes:
            n.stop()
    a = _fused_frames(tmp_path / "cl" / f"{ids[0]}.mcap", n_sets)
    b = _fused_frames(tmp_path / "one" / f"{ids[1]}.mcap", n_sets)
    return a, b, status


@pytest.mark.slow
@pytest.mark.e2e
def test_a_cluster_fuses_like_one_host_with_the_same_cameras(tmp_path: Path) -> None:
    """Both run at once on one trigger epoch in the near future, so both fuse trigger 0, 1, ... from a fresh
    tracker; mock cameras are deterministic given the trigger sequence."""
    n_sets, fps = 25, 5.0  # slow enough that a loaded 2-core machine fuses every set of both
    try:
        a, b, status = _cluster_and_one_host(tmp_path / "try1", 60.0, n_sets, fps)
    except _StartedTooLate:  # a machine loaded by other work: once more, with three times the lead
        a, b, status = _cluster_and_one_host(tmp_path / "try2", 180.0, n_sets, fps)
    assert status["cluster"]["degraded"] is False
    assert 0 in a and 0 in b, "both fused from trigger 0 with a fresh tracker"
    # Compared while both fused the same sets from the same cameras: a set that one side emitted without a
    # camera (late on a loaded machine) makes the trackers' histories differ from there on, by design.
    same = 0
    while same in a and same in b and a[same][0] == b[same][0]:
        same += 1
    assert same >= 5, f"only triggers 0..{same - 1} were fused alike on both sides: the machine is too loaded"
    markers = 0
    for k in range(same):
        np.testing.assert_array_equal(a[k][1], b[k][1], err_msg=f"ids at trigger {k}")
        np.testing.assert_allclose(a[k][2], b[k][2], atol=1e-6, rtol=0, err_msg=f"positions at trigger {k}")
        markers += int(np.isfinite(a[k][2][:, 0]).sum())
    assert markers > 5 * same, "the comparison covered fused markers, not empty frames"


@pytest.mark.slow
@pytest.mark.e2e
def test_a_node_behind_a_20_ms_1_percent_loss_link_stays_in_and_the_take_reads(tmp_path: Path) -> None:
    """Node n1 reaches the centre over Zenoh's UDP link through `bench.relay.UdpRelay` (20 ms each way, 1 % of
    datagrams dropped); n0 connects directly."""
    centre_port, relay_port = free_udp_port(), free_udp_port()
    config = tmp_path / "rig.toml"
    config.write_text(
        cluster_config(
            nodes=2, cameras=8, fps_hz=20, endpoint=f"udp/127.0.0.1:{centre_port}", folder=tmp_path / "takes",
            capture={"set_deadline_ms": 150.0}, node_endpoints={"n1": f"udp/127.0.0.1:{relay_port}"},
        )
    )  # fmt: skip
    with UdpRelay(("127.0.0.1", relay_port), ("127.0.0.1", centre_port), delay_ms=20, loss=0.01) as relay:
        nodes = start_nodes(config, ["n0", "n1"], tmp_path)
        try:
            with centre(config, tmp_path) as run:
                wait_until(
                    lambda: set(node_states(_status(run)).values()) == {"connected"}, 60, "nodes connected"
                )
                take = _take(run, "lossy link")
                _fusing_on(run, "through the relay")
                _fusing_on(run, "through the relay, longer")
                # until the 1 % loss has cost n1 something (about one datagram in a hundred: not a fixed time)
                wait_until(
                    lambda: relay.forwarded > 300 and relay.dropped > 0,
                    60,
                    "n1's datagrams relayed, some lost",
                )
                _fusing_on(run, "through the relay, after a loss")
                httpx.post(f"{run.url}/api/v1/recordings/{take}/stop", json={}, timeout=30).raise_for_status()
                s = _status(run)
        finally:
            for n in nodes:
                n.stop()
        assert relay.forwarded > 100 and relay.dropped > 0, "the relay carried n1's traffic and dropped some"
    n1 = next(n for n in s["cluster"]["nodes"] if n["name"] == "n1")
    assert n1["state"] == "connected" and n1["restarts"] == 0, "1 % loss does not throw the node out"
    assert n1["dropped"] == n1["lost_messages"] + n1["late_frames"] + n1["detect_dropped"]
    fused = list(RecordingReader(tmp_path / "takes" / f"{take}.mcap").fused())
    assert len(fused) > 20, "the take reads, with the sets fused through the lossy link"


# -- network namespaces ----------------------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.e2e
def test_nodes_in_network_namespaces_survive_a_cut_link(tmp_path: Path) -> None:
    ok, why = Namespaces.available()
    if not ok:
        pytest.skip(
            f"network namespaces cannot be made here ({why}); the loopback tests above cover the rest"
        )
    with Namespaces(2, f"t{os.getpid() % 1000}") as ns:
        endpoint = f"tcp/{ns.centre_address}:{free_port()}"
        config = tmp_path / "rig.toml"
        config.write_text(
            cluster_config(
                nodes=2,
                cameras=8,
                fps_hz=20,
                endpoint=endpoint,
                folder=tmp_path / "takes",
                node_timeout_ms=300,
            )
        )
        nodes = start_nodes(config, ["n0", "n1"], tmp_path, [h.netns for h in ns.hosts])
        try:
            with centre(config, tmp_path) as run:
                wait_until(
                    lambda: set(node_states(_status(run)).values()) == {"connected"}, 60, "nodes connected"
                )
                _fusing_on(run, "nodes in namespaces")
                ns.cut(1)  # the cable of host 1 is pulled: silence, then disconnected
                s = _status_when(run, lambda st: node_states(st)["n1"] == "disconnected", 10, "cut seen")
                assert "fusing with 4 of 8 cameras" in s["cluster"]["message"]
                _fusing_on(run, "with host 1 cut off")
                ns.cut(1, up=True)
                wait_until(
                    lambda: node_states(_status(run))["n1"] == "connected", 40, "n1 back after the link"
                )
                _fusing_on(run, "with host 1 back")
        finally:
            for n in nodes:
                n.stop()
