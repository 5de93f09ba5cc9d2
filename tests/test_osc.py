"""OSC output, read by python-osc (its parser and its UDP server) on 127.0.0.1: one bundle per frame, timetag =
the frame's sensor time on the epoch clock, the WebSocket's markers, no bundle lost at the live rate."""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pythonosc.dispatcher import Dispatcher
from pythonosc.osc_bundle import OscBundle
from pythonosc.osc_server import BlockingOSCUDPServer

from appliance.compose import build_appliance
from appliance.config import OscConfig, parse_config
from appliance.outputs.osc import OscOutput, frame_bundle
from appliance.pipeline import MarkerJson
from mvcap.errors import ConfigError
from tests.waiting import wait_until


def _f32(p: list[float]) -> tuple[float, ...]:
    """The float32 a float OSC argument carries, as Python floats."""
    return tuple(float(v) for v in np.asarray(p, dtype=np.float32))


def _marker(label: str, p: list[float]) -> MarkerJson:
    return {"id": 0, "label": label, "p": p, "v": [0.0, 0.0, 0.0], "class": 1}


def test_a_frame_is_one_bundle_python_osc_reads() -> None:
    epoch_offset_ns = 1_700_000_000 * 10**9
    markers = [_marker("LFHD", [1.5, -2.0, 1000.25]), _marker("R knee#1", [3.0, 4.0, 5.0])]
    [data] = frame_bundle(42, 5 * 10**9, epoch_offset_ns, markers)
    bundle = OscBundle(data)
    assert bundle.timestamp == pytest.approx(1_700_000_005.0, abs=1e-6)  # sensor time on the epoch clock
    msgs = [(m.address, m.params) for m in bundle]
    assert msgs == [
        ("/mvcap/frame", [42, 2, 5 * 10**9]),
        ("/mvcap/marker/LFHD", [1.5, -2.0, 1000.25]),
        ("/mvcap/marker/R_knee_1", [3.0, 4.0, 5.0]),  # OSC's reserved characters become _
    ]


def test_a_frame_too_big_for_one_datagram_splits_into_bundles_with_one_timetag() -> None:
    markers = [_marker(f"M{i:04d}", [float(i), 0.0, 0.0]) for i in range(3000)]
    parts = frame_bundle(1, 10**9, 0, markers)
    assert len(parts) > 1 and all(len(p) <= 60_000 for p in parts)
    bundles = [OscBundle(p) for p in parts]
    assert len({b.timestamp for b in bundles}) == 1
    addresses = [m.address for b in bundles for m in b]
    assert addresses[0] == "/mvcap/frame" and len(addresses) == 3001


def test_the_target_must_be_host_and_port() -> None:
    assert OscConfig(target="127.0.0.1:9000").address() == ("127.0.0.1", 9000)
    assert OscConfig(target="[::1]:9000").address() == ("::1", 9000)
    for bad in ("127.0.0.1", "host:0", "host:99999", "a b:9"):
        with pytest.raises(ConfigError, match=r"osc\.target"):
            parse_config({"cameras": [{"url": "mock://paper/0"}], "osc": {"target": bad}}, "test")


@pytest.fixture
def osc_server() -> Iterator[tuple[BlockingOSCUDPServer, dict[int, dict[str, tuple[float, ...]]]]]:
    frames: dict[int, dict[str, tuple[float, ...]]] = {}
    current: list[int] = []
    lock = threading.Lock()

    def on_frame(_address: str, frame: int, _count: int, _t_ns: int) -> None:
        with lock:
            current[:] = [frame]
            frames[frame] = {}

    def on_marker(address: str, *xyz: float) -> None:
        with lock:
            frames[current[0]][address.rsplit("/", 1)[1]] = tuple(xyz)

    d = Dispatcher()
    d.map("/mvcap/frame", on_frame)
    d.map("/mvcap/marker/*", on_marker)
    # one thread, datagrams in order: a bundle's frame message and its markers are never interleaved with the
    # next bundle's (a threading server handled each datagram on its own thread, and `current` raced)
    server = BlockingOSCUDPServer(("127.0.0.1", 0), d)
    t = threading.Thread(target=server.serve_forever, name="osc-server", daemon=True)
    t.start()
    try:
        yield server, frames
    finally:
        server.shutdown()
        server.server_close()


@pytest.mark.slow
def test_no_bundle_is_lost_at_the_live_rate(
    tmp_path: Path, osc_server: tuple[BlockingOSCUDPServer, dict[int, dict[str, tuple[float, ...]]]]
) -> None:
    server, frames = osc_server
    host, port = str(server.server_address[0]), int(server.server_address[1])
    config = parse_config(
        {
            # the rate: 240 fps, replay cameras serving frames held in memory
            "cameras": [{"url": f"replay://mock/paper/{i}", "options": {"frames": 24}} for i in range(4)],
            "capture": {"fps_hz": 240.0, "workers": "threads"},
            "recording": {"folder": str(tmp_path / "takes")},
            "osc": {"target": f"{host}:{port}"},
        },
        "test",
    )
    app = build_appliance(config)
    app.start()
    seen: dict[int, list[Any]] = {}
    try:
        with app.live.subscribe(4096) as sub:
            end = time.monotonic() + 5.0
            while time.monotonic() < end:
                live = sub.get_blocking(0.5)
                if live is not None:
                    seen[live.frame_index] = live.markers()
        # The last bundles in flight: wait for every fused frame's bundle; past the deadline the assertion
        # below names the lost frames.
        with contextlib.suppress(AssertionError):
            wait_until(lambda: all(f in frames for f in seen), 10.0, "an OSC bundle for every fused frame")
        [osc] = [o for o in app._outputs if isinstance(o, OscOutput)]
        assert osc.dropped == 0
    finally:
        app.close()
    assert len(seen) >= 20  # what the pipeline fused on this (possibly loaded) machine; every one must arrive
    lost = [f for f in seen if f not in frames]
    assert lost == []
    for f, markers in seen.items():
        assert frames[f] == {m["label"]: _f32(m["p"]) for m in markers}


def test_rigid_bodies_go_out_as_position_and_quaternion_unless_lost() -> None:
    from mvcap.messages import BodyStatus, RigidBodyPose

    def pose(name: str, status: BodyStatus) -> RigidBodyPose:
        nan = status == BodyStatus.LOST
        p = np.full(3, np.nan) if nan else np.array([100.0, -20.5, 1500.0])
        q = np.full(4, np.nan) if nan else np.array([0.0, 0.0, 0.5**0.5, 0.5**0.5])
        z = np.zeros(3)
        return RigidBodyPose(name, 3, 0, status, p, q, z, z, 0.2, np.arange(3), np.arange(3))

    bodies = [pose("drone", BodyStatus.MEASURED), pose("wand", BodyStatus.LOST)]
    [data] = frame_bundle(3, 10**9, 0, [], bodies)
    msgs = [(m.address, m.params) for m in OscBundle(data)]
    assert msgs[1][0] == "/mvcap/body/drone" and len(msgs) == 2
    np.testing.assert_allclose(msgs[1][1], [100.0, -20.5, 1500.0, 0.0, 0.0, 0.5**0.5, 0.5**0.5], rtol=1e-6)
