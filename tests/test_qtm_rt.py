"""The QTM RT server against the official Qualisys client, `qtm-rt` 3.1.0 (PyPI), over 127.0.0.1: its parser
reads our packets, its commands drive takes, its discovery finds us, and what it streams equals our WebSocket
frame by frame. Mock cameras in-process (`workers = "threads"`), a real TCP/UDP server on loopback."""

from __future__ import annotations

import asyncio
import json
import socket
import threading
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import qtm_rt
from fastapi.testclient import TestClient
from qtm_rt.packet import QRTComponentType, QRTEvent, QRTPacket

from appliance.compose import Appliance, build_appliance
from appliance.config import parse_config
from appliance.outputs import qtm_rt_wire as wire
from appliance.outputs.qtm_rt import QtmRtServer
from tests.waiting import wait_until_async
from web.app import create_app

TOKEN = "qtm-password-1"


def _config(tmp_path: Path, fps_hz: float = 60.0, cameras: int = 4, **qtm: Any) -> Any:
    return parse_config(
        {
            "schema_version": 1,
            "rig": "paper",
            "scene": "walk",
            "cameras": [{"url": f"mock://paper/{i}"} for i in range(cameras)],
            "capture": {"fps_hz": fps_hz, "workers": "threads"},
            "recording": {"folder": str(tmp_path / "takes"), "min_free_mb": 1.0},
            "server": {"token": TOKEN, "live_queue_size": 4096},
            "qtm_rt": {"port": 0, "discovery": False, **qtm},
        },
        "test",
    )


def _f32(p: list[float]) -> tuple[float, float, float]:
    """The float32 a QTM 3D position carries, as Python floats."""
    x, y, z = (float(v) for v in np.asarray(p, dtype=np.float32))
    return x, y, z


def _server(app: Appliance) -> QtmRtServer:
    servers = [o for o in app._outputs if isinstance(o, QtmRtServer)]
    assert len(servers) == 1
    return servers[0]


@pytest.fixture
def appliance(tmp_path: Path) -> Iterator[Appliance]:
    app = build_appliance(_config(tmp_path))
    app.start()
    try:
        yield app
    finally:
        app.close()


def run(coro: Any, timeout_s: float = 30.0) -> Any:
    return asyncio.run(asyncio.wait_for(coro, timeout_s))


# -- the wire format, read by qtm-rt's own parser ------------------------------------------------------------
def _frame(bodies: tuple[wire.RigidBodyPose, ...] = ()) -> wire.QtmFrame:
    p = np.array([[1.5, 2.25, 3.0], [np.nan, np.nan, np.nan], [10.0, 20.0, 30.0]], dtype=np.float32)
    return wire.qtm_frame(
        frame_index=7,
        t_exposure_ns=123_456_789_000,
        labels=("A", "B"),
        ids=np.array([0, 1, 42]),
        p_mm=p,
        residual_mm=np.array([0.5, np.nan, 0.25], dtype=np.float32),
        stats={"cameras": 8, "missing": [3], "late": []},
        bodies=bodies,
    )


def test_the_3d_components_parse_with_qtm_rt() -> None:
    order = [
        wire.Component.C3D,
        wire.Component.C3D_RES,
        wire.Component.C3D_NO_LABELS,
        wire.Component.C3D_NO_LABELS_RES,
    ]
    pk = QRTPacket(wire.data_packet(_frame(), order)[wire.HEADER_SIZE :])
    assert pk.framenumber == 7 and pk.timestamp == 123_456_789
    info, pts = pk.get_3d_markers()
    assert (info.marker_count, info.drop_rate, info.out_of_sync_rate) == (2, 125, 0)  # 1 of 8 cameras: 125 ‰
    assert (pts[0].x, pts[0].y, pts[0].z) == (1.5, 2.25, 3.0) and np.isnan(pts[1].x)
    _, res = pk.get_3d_markers_residual()
    assert res[0].residual == 0.5 and res[1].residual == -1.0  # not seen: −1
    _, nolab = pk.get_3d_markers_no_label()
    assert [(m.x, m.y, m.z, m.id) for m in nolab] == [(10.0, 20.0, 30.0, 42)]
    _, nolab_res = pk.get_3d_markers_no_label_residual()
    assert nolab_res[0].id == 42 and nolab_res[0].residual == 0.25


def test_the_6d_components_parse_with_qtm_rt_with_and_without_bodies() -> None:
    six = [wire.Component.C6D, wire.Component.C6D_RES, wire.Component.C6D_EULER, wire.Component.C6D_EULER_RES]
    pk = QRTPacket(wire.data_packet(_frame(), six)[wire.HEADER_SIZE :])
    for getter in (pk.get_6d, pk.get_6d_residual, pk.get_6d_euler, pk.get_6d_euler_residual):
        info, bodies = getter()
        assert info.body_count == 0 and bodies == []
    # ready for rigid bodies (the labels issue): 30° about Z, at (100, 200, 300) mm
    a = np.radians(30.0)
    rot = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    body = wire.RigidBodyPose("wand", (100.0, 200.0, 300.0), rot, 0.75)
    pk = QRTPacket(wire.data_packet(_frame((body,)), six)[wire.HEADER_SIZE :])
    _, [(pos, matrix)] = pk.get_6d()
    assert (pos.x, pos.y, pos.z) == (100.0, 200.0, 300.0)
    np.testing.assert_allclose(np.array(matrix.matrix).reshape(3, 3, order="F"), rot, atol=1e-6)
    _, [(_, _, residual)] = pk.get_6d_residual()
    assert residual.residual == 0.75
    _, [(_, euler)] = pk.get_6d_euler()
    np.testing.assert_allclose([euler.a1, euler.a2, euler.a3], [0.0, 0.0, 30.0], atol=1e-4)
    _, [(_, _, residual)] = pk.get_6d_euler_residual()
    assert residual.residual == 0.75


def test_parameters_xml_has_general_3d_and_6d() -> None:
    cam = wire.CameraInfo(1, "a", (1.0, 2.0, 3.0), np.eye(3), (1280, 1024))
    body = wire.RigidBodyDef("wand", (255, 0, 0), ((0.0, 0.0, 0.0), (100.0, 0.0, 0.0), (0.0, 50.0, 0.0)))
    info = wire.MeasurementInfo(120.0, (cam,), ("LFHD", "R&D <x>"), (body,))
    root = ET.fromstring(wire.parameters_xml(info, ["all"]))
    assert root.tag == "QTM_Parameters_Ver_1.25"
    assert root.findtext("General/Frequency") == "120"
    assert root.findtext("General/Camera/Position/X") == "1"
    assert [e.text for e in root.findall("The_3D/Label/Name")] == ["LFHD", "R&D <x>"]
    assert root.findtext("The_3D/Labels") == "2"
    bodies = root.findall("The_6D/Body")
    assert [b.findtext("Name") for b in bodies] == ["wand"] and len(bodies[0].findall("Points/Point")) == 3
    assert root.findtext("The_6D/Euler/First") == "X"
    assert (
        ET.fromstring(wire.parameters_xml(wire.MeasurementInfo(60.0, (), ()), ["6d"])).find("The_6D/Body")
        is None
    )


# -- the server, driven by qtm-rt ----------------------------------------------------------------------------
def test_connect_parameters_current_frame_and_errors(appliance: Appliance) -> None:
    port = _server(appliance).port

    async def session() -> None:
        conn = await qtm_rt.connect("127.0.0.1", port=port, version="1.25", timeout=5)
        assert conn is not None
        assert (await conn.byte_order()) == b"Byte order is little endian"
        assert (await conn.qtm_version()).startswith(b"QTM Version is mvcap")
        assert (await conn.get_state()) == QRTEvent.EventConnected
        xml = await conn.get_parameters(["general", "3d", "6d"])
        root = ET.fromstring(xml)
        labels = [e.text for e in root.findall("The_3D/Label/Name")]
        assert len(labels) == 25 and labels[:2] == ["LFHD", "RFHD"]  # the walk scene's marker set
        assert len(root.findall("General/Camera")) == 4 and root.find("The_6D/Body") is None
        # qtm-rt waits for ever on a NoMoreData answer (no frame fused yet): ask once one is
        await wait_until_async(lambda: _server(appliance)._latest() is not None, 30.0, "a fused frame")
        pk = await conn.get_current_frame(["3d", "6d"])
        info, markers = pk.get_3d_markers()
        assert info.marker_count == len(labels) == len(markers)
        assert pk.get_6d()[0].body_count == 0
        with pytest.raises(qtm_rt.QRTCommandException, match="does not serve the 2d component"):
            await conn.get_current_frame(["2d"])
        with pytest.raises(qtm_rt.QRTCommandException, match="must be master"):
            await conn.start()
        with pytest.raises(qtm_rt.QRTCommandException, match="password"):
            await conn.take_control("wrong")
        conn.disconnect()

    run(session(), 60.0)


def test_take_control_start_stop_make_a_take_and_send_events(appliance: Appliance) -> None:
    port = _server(appliance).port

    def _take_has_frames() -> bool:
        take = appliance.takes.status().take
        return take is not None and take.frames > 0

    async def session() -> list[Any]:
        events: list[Any] = []
        conn = await qtm_rt.connect("127.0.0.1", port=port, on_event=events.append, timeout=10)
        other = await qtm_rt.connect("127.0.0.1", port=port, timeout=5)
        assert conn is not None and other is not None
        assert await conn.take_control(TOKEN) == b"You are now master"
        with pytest.raises(qtm_rt.QRTCommandException, match="already master"):
            await other.take_control(TOKEN)
        assert await conn.new() == b"Already connected"
        assert await conn.start() == b"Starting measurement"
        await conn.await_event(QRTEvent.EventCaptureStarted, timeout=5)
        await wait_until_async(_take_has_frames, 30.0, "the take QTM started records frames")
        assert await conn.stop() == b"Stopping measurement"
        await conn.await_event(QRTEvent.EventCaptureStopped, timeout=5)
        assert (await conn.save("ignored.qtm")).startswith(b"Measurement saved")
        assert await conn.release_control() == b"You are now a regular client"
        assert await other.take_control(TOKEN) == b"You are now master"
        conn.disconnect()
        other.disconnect()
        return events

    events = run(session())
    assert QRTEvent.EventCaptureStarted in events and QRTEvent.EventCaptureStopped in events
    takes = appliance.takes.list()
    assert len(takes) == 1 and takes[0].state == "finished" and takes[0].frames > 0


def test_frequency_divisor_and_the_udp_stream(appliance: Appliance) -> None:
    port = _server(appliance).port
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.bind(("127.0.0.1", 0))
    udp.settimeout(5.0)

    async def session() -> tuple[list[int], bytes]:
        got: list[int] = []
        conn = await qtm_rt.connect("127.0.0.1", port=port, timeout=5)
        assert conn is not None
        await conn.stream_frames("frequencydivisor:3", ["3d"], lambda p: got.append(p.framenumber))
        await wait_until_async(lambda: len(got) >= 6, 20.0, "six frames at frequencydivisor:3")
        await conn.stream_frames_stop()
        # UDP: the data packets go to our socket; qtm-rt cannot read UDP, its parser can
        conn._protocol.send_command(
            f"streamframes allframes udp:{udp.getsockname()[1]} 3d 6deuler", callback=False
        )
        data, _ = await asyncio.get_running_loop().run_in_executor(None, udp.recvfrom, 65536)
        conn.disconnect()
        return got, data

    got, data = run(session())
    assert all(f % 3 == 0 for f in got), got  # every third frame number
    pk = QRTPacket(data[wire.HEADER_SIZE :])
    assert set(pk.components) == {QRTComponentType.Component3d, QRTComponentType.Component6dEuler}
    udp.close()


def test_a_client_that_stops_reading_loses_frames_and_the_others_do_not(tmp_path: Path) -> None:
    """A TCP client that asks for every frame and never reads: once the kernel's buffers and its own
    `send_buffer_bytes` are full (the kernel's is bounded by it too), its frames are dropped and counted, while a
    qtm-rt client beside it gets every frame the server sends it (frames are written non-blocking)."""
    data = _config(tmp_path, fps_hz=240.0, send_buffer_bytes=4096).model_dump(exclude_unset=True)
    data["cameras"] = [{"url": f"replay://mock/paper/{i}", "options": {"frames": 24}} for i in range(4)]
    app = build_appliance(parse_config(data, "test"))
    app.start()
    stalled = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    try:
        server = _server(app)
        stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # before connecting: a small window
        stalled.connect(("127.0.0.1", server.port))
        stalled.sendall(wire.text_packet(wire.PacketType.COMMAND, "StreamFrames AllFrames All"))

        def stats(client_id: int) -> Any:
            return next(c for c in server.clients() if c.client_id == client_id)

        async def session() -> None:
            got: list[int] = []
            conn = await qtm_rt.connect("127.0.0.1", port=server.port, timeout=5)
            assert conn is not None
            await conn.stream_frames("allframes", ["3d"], lambda p: got.append(p.framenumber))
            await wait_until_async(lambda: stats(1).dropped >= 10, 60.0, "the stalled client losing frames")
            n_at_drops = len(got)
            await wait_until_async(lambda: len(got) >= n_at_drops + 30, 30.0, "qtm-rt frames after the drops")
            assert stats(2).dropped == 0 and stats(1).dropped >= 10
            await wait_until_async(lambda: stats(2).sent <= len(got), 5.0, "qtm-rt receiving what was sent")
            await conn.stream_frames_stop()
            conn.disconnect()

        run(session(), 120.0)
    finally:
        stalled.close()
        app.close()


def test_discovery_finds_the_server(tmp_path: Path) -> None:
    app = build_appliance(_config(tmp_path, discovery=True, discovery_port=wire.DISCOVERY_PORT))
    try:
        app.start()
    except OSError as err:  # another process holds the QTM discovery port on this machine
        pytest.skip(f"UDP {wire.DISCOVERY_PORT} is taken: {err}")
    try:
        port = _server(app).port

        async def discover() -> list[Any]:
            return [r async for r in qtm_rt.Discover("127.0.0.1")]

        found = run(discover())
        assert [(r.host, r.port) for r in found] == [("127.0.0.1", port)]
        assert found[0].info.startswith(b"mvcap")
    finally:
        app.close()


def _stream_beside_the_websocket(
    app: Appliance, enough: Any, timeout_s: float = 45.0
) -> tuple[dict[int, Any], dict[int, Any], set[int]]:
    """qtm-rt streams 3D, 3DNoLabels and 6D until `enough(frames, sensor span s)` while our WebSocket is read:
    (qtm-rt's frames, the WebSocket's frames, the 6D body counts seen); a frame = {label or id: (x, y, z)}."""
    port_box: list[int] = []
    qtm_frames: dict[int, dict[str, tuple[float, float, float]]] = {}
    stamps_us: list[int] = []
    labels_box: list[list[str]] = []
    started, done = threading.Event(), threading.Event()
    six_d_bodies: set[int] = set()

    def on_packet(pk: QRTPacket) -> None:
        labels = labels_box[0]
        _, lab = pk.get_3d_markers()
        _, nolab = pk.get_3d_markers_no_label()
        info6, _ = pk.get_6d()
        six_d_bodies.add(info6.body_count)
        markers = {labels[i]: (m.x, m.y, m.z) for i, m in enumerate(lab) if not np.isnan(m.x)}
        markers.update({str(m.id): (m.x, m.y, m.z) for m in nolab})
        qtm_frames[pk.framenumber] = markers
        stamps_us.append(pk.timestamp)

    def span_s() -> float:
        return (stamps_us[-1] - stamps_us[0]) / 1e6 if stamps_us else 0.0

    async def client() -> None:
        try:  # `done` ends the WebSocket reader below, whatever happens here
            conn = await qtm_rt.connect("127.0.0.1", port=port_box[0], timeout=5)
            assert conn is not None
            root = ET.fromstring(await conn.get_parameters(["3d"]))
            labels_box.append([str(e.text) for e in root.findall("The_3D/Label/Name")])
            await conn.stream_frames("allframes", ["3d", "3dnolabels", "6d"], on_packet)
            started.set()
            # the pipeline fuses what a loaded machine lets it: the window is in frames or sensor time
            await wait_until_async(
                lambda: enough(len(qtm_frames), span_s()), timeout_s, "the streaming window"
            )
            await conn.stream_frames_stop()
            conn.disconnect()
        finally:
            done.set()

    ws_frames: dict[int, dict[str, tuple[float, float, float]]] = {}
    with TestClient(create_app(app), base_url="http://127.0.0.1") as http:
        port_box.append(_server(app).port)
        with http.websocket_connect("ws://127.0.0.1/api/v1/live") as ws:
            t = threading.Thread(target=lambda: run(client(), timeout_s + 15.0), name="qtm-client")
            t.start()
            assert started.wait(15.0)
            while not done.is_set():
                msg = json.loads(ws.receive_text())
                ws_frames[msg["frame"]] = {m["label"]: _f32(m["p"]) for m in msg["markers"]}
            t.join(10.0)
    return qtm_frames, ws_frames, six_d_bodies


def _assert_every_frame_equal(qtm_frames: dict[int, Any], ws_frames: dict[int, Any], at_least: int) -> None:
    """Every frame the WebSocket sent while qtm-rt streamed reached qtm-rt, and nothing else did, with the
    same marker count, labels and positions (float32 of the WebSocket's)."""
    qtm_span = range(min(qtm_frames), max(qtm_frames) + 1)
    window = sorted(f for f in ws_frames if f in qtm_span)
    # the pipeline fuses what the machine lets it (it drops frame sets under load); what it fused, both carried
    assert len(window) >= at_least, len(window)
    missing = [f for f in window if f not in qtm_frames]
    extra = [f for f in qtm_frames if f not in ws_frames and min(ws_frames) <= f <= max(ws_frames)]
    assert missing == [] and extra == []
    for f in window:
        assert qtm_frames[f] == ws_frames[f], f


@pytest.mark.slow
def test_3d_and_6d_streams_equal_the_websocket_frame_by_frame(tmp_path: Path) -> None:
    """qtm-rt streams 3D, 3DNoLabels and 6D until it holds 100 frames: every frame the WebSocket sent in that
    window is there, with the same marker count, labels and positions."""
    app = build_appliance(_config(tmp_path, fps_hz=120.0))
    qtm_frames, ws_frames, six_d_bodies = _stream_beside_the_websocket(app, lambda n, _s: n >= 100)
    assert six_d_bodies == {0}
    _assert_every_frame_equal(qtm_frames, ws_frames, at_least=50)


@pytest.mark.slow
def test_240_fps_replay_cameras_stream_10_s_with_no_frame_missing(tmp_path: Path) -> None:
    """The issue's target run: replay cameras (`replay://mock/paper/<i>`, frames held in memory) at 240 fps;
    qtm-rt streams 3D and 6D over 10 s of sensor time; every fused frame the WebSocket sent is there, equal."""
    data = _config(tmp_path, fps_hz=240.0).model_dump(exclude_unset=True)
    data["cameras"] = [{"url": f"replay://mock/paper/{i}", "options": {"frames": 24}} for i in range(4)]
    app = build_appliance(parse_config(data, "test"))
    qtm_frames, ws_frames, six_d_bodies = _stream_beside_the_websocket(
        app, lambda _n, span_s: span_s >= 10.0, timeout_s=90.0
    )
    assert six_d_bodies == {0}
    assert (max(qtm_frames) - min(qtm_frames)) / 240.0 >= 10.0  # frame numbers: 10 s of triggers at 240 fps
    _assert_every_frame_equal(qtm_frames, ws_frames, at_least=100)


def test_frequency_sends_about_n_frames_per_second_of_sensor_time() -> None:
    from appliance.outputs.qtm_rt import _Stream

    stream = _Stream((wire.Component.C3D,), frequency_hz=30.0)
    sent = [k for k in range(240) if stream.wants(k, k * 1_000_000_000 // 120)]  # 2 s at 120 Hz
    assert len(sent) == 60 and set(np.diff(sent).tolist()) == {4}


def test_a_qtm_rt_host_beyond_this_machine_needs_the_token() -> None:
    from mvcap.errors import ConfigError

    cams = [{"url": "mock://paper/0"}]
    with pytest.raises(ConfigError, match="QTM password"):
        parse_config({"cameras": cams, "qtm_rt": {"host": "0.0.0.0"}}, "test")
    ok = parse_config({"cameras": cams, "qtm_rt": {"host": "0.0.0.0"}, "server": {"token": TOKEN}}, "test")
    assert ok.qtm_rt is not None and ok.qtm_rt.port == 22223


@pytest.mark.slow
def test_6d_streams_the_rigid_bodies_the_websocket_shows(tmp_path: Path) -> None:
    """The drone scene with its body defined: The_6D names it, and each streamed 6D / 6DRes / 6DEuler body
    equals the WebSocket's pose for that frame (position, rotation from its quaternion, residual)."""
    from scipy.spatial.transform import Rotation

    from mvcap.world.bodies import DRONE_MM

    config = _config(tmp_path, fps_hz=30.0)
    data = config.model_dump(exclude_unset=True)
    data.update(scene="drone", rigid_bodies=[{"name": "drone", "markers_mm": DRONE_MM.tolist()}])
    app = build_appliance(parse_config(data, "test"))
    qtm: dict[int, Any] = {}
    got_params: list[Any] = []
    started, done = threading.Event(), threading.Event()

    def on_packet(pk: QRTPacket) -> None:
        _, six = pk.get_6d()
        _, six_res = pk.get_6d_residual()
        _, euler = pk.get_6d_euler()
        qtm[pk.framenumber] = (six, six_res, euler)

    async def client(port: int) -> None:
        try:  # `done` ends the WebSocket reader below, whatever happens here
            conn = await qtm_rt.connect("127.0.0.1", port=port, timeout=5)
            assert conn is not None
            got_params.append(ET.fromstring(await conn.get_parameters(["6d"])))
            await conn.stream_frames("allframes", ["6d", "6dres", "6deuler"], on_packet)
            started.set()
            await wait_until_async(lambda: len(qtm) >= 90, 45.0, "90 6D frames streamed to qtm-rt")
            await conn.stream_frames_stop()
            conn.disconnect()
        finally:
            done.set()

    ws: dict[int, Any] = {}
    with TestClient(create_app(app), base_url="http://127.0.0.1") as http:
        port = _server(app).port
        with http.websocket_connect("ws://127.0.0.1/api/v1/live") as sock:
            t = threading.Thread(target=lambda: run(client(port), 60.0), name="qtm-client")
            t.start()
            assert started.wait(15.0)
            while not done.is_set():
                msg = json.loads(sock.receive_text())
                ws[msg["frame"]] = msg["bodies"]
            t.join(10.0)
    [root] = got_params
    assert [b.findtext("Name") for b in root.findall("The_6D/Body")] == ["drone"]
    assert len(root.findall("The_6D/Body/Points/Point")) == 4
    common = sorted(set(qtm) & set(ws))
    assert len(common) >= 10  # the pipeline fuses what a loaded machine lets it
    measured = 0
    for f in common:
        six, six_res, euler = qtm[f]
        [body] = ws[f]
        assert len(six) == len(six_res) == len(euler) == 1
        (pos, rot), (_, _, res) = six[0], six_res[0]
        if body["status"] == "lost":
            assert np.isnan(pos.x) and np.isnan(res.residual)
            continue
        np.testing.assert_allclose([pos.x, pos.y, pos.z], body["p"], atol=0.01)
        expected = Rotation.from_quat(body["q"]).as_matrix()
        np.testing.assert_allclose(np.array(rot.matrix).reshape(3, 3, order="F"), expected, atol=1e-4)
        a1, a2, a3 = euler[0][1]
        np.testing.assert_allclose(
            Rotation.from_euler("XYZ", [a1, a2, a3], degrees=True).as_matrix(), expected, atol=1e-4
        )
        if body["status"] == "measured":
            measured += 1
            assert res.residual == pytest.approx(body["rms_mm"], abs=1e-3)
    assert measured >= 3
