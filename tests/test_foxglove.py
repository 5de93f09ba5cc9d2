"""Foxglove's well-known schemas: a `mvcap simulate` take decoded with `mcap` + `foxglove-schemas-protobuf`
(markers as foxglove.PointCloud in metres, cameras as foxglove.FrameTransforms, at the take's sensor times on
the epoch clock: dated when it was made, spaced at the frame rate),
and the live endpoint read by a plain WebSocket client speaking Foxglove's protocol (`foxglove.sdk.v1`, the successor of foxglove.websocket.v1)."""

from __future__ import annotations

import json
import struct
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from mcap.reader import make_reader
from websockets.sync.client import connect

from appliance.compose import build_appliance
from appliance.config import parse_config
from appliance.outputs.foxglove import TOPIC_BODIES, TOPIC_CAMERAS, TOPIC_MARKERS, FoxgloveLive, _quaternion
from appliance.recording import TOPIC_FUSED, RecordingReader
from cli.main import main
from mvcap.presets import make_preset


def _points(pc: PointCloud) -> tuple[np.ndarray, np.ndarray]:
    names = [(f.name, f.offset, f.type) for f in pc.fields]
    assert names == [("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("id", 12, 5)] and pc.point_stride == 16
    rows = np.frombuffer(pc.data, dtype=np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("id", "<u4")]))
    return np.column_stack([rows["x"], rows["y"], rows["z"]]), rows["id"].astype(np.int64)


def test_a_simulated_take_decodes_as_point_clouds_in_metres_and_camera_transforms(tmp_path: Path) -> None:
    out = tmp_path / "walk.mcap"
    made_ns = time.time_ns()
    assert main(["simulate", "--scene", "walk", "--rig", "paper", "--frames", "40", "--out", str(out)]) == 0
    done_ns = time.time_ns()
    fused = {f.frame_index: f for f in RecordingReader(out).fused()}
    offset = RecordingReader(out).epoch_offset_ns
    assert offset is not None
    sensor_ns: dict[int, int] = {}
    fused_log = {}
    clouds: list[tuple[int, PointCloud]] = []
    transforms: list[tuple[int, FrameTransforms]] = []
    with open(out, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        # Foxglove's timeline: the take's own span, dated today (not 1970), 40 frames at 120 Hz long
        assert made_ns <= summary.statistics.message_start_time <= done_ns
        assert summary.statistics.message_end_time - summary.statistics.message_start_time == round(
            39 / 120 * 1e9
        )
        fox = {c.topic: c for c in summary.channels.values() if c.topic.startswith("/foxglove/")}
        assert set(fox) == {TOPIC_MARKERS, TOPIC_CAMERAS, TOPIC_BODIES}  # bodies: none in this scene
        for c in fox.values():
            assert c.message_encoding == "protobuf" and int(c.metadata["epoch_offset_ns"]) == offset
        assert summary.schemas[fox[TOPIC_MARKERS].schema_id].name == "foxglove.PointCloud"
        assert summary.schemas[fox[TOPIC_CAMERAS].schema_id].name == "foxglove.FrameTransforms"
        for _s, ch, m in reader.iter_messages(log_time_order=False):
            if ch.topic == TOPIC_MARKERS:
                pc = PointCloud()
                pc.ParseFromString(m.data)
                clouds.append((m.log_time, pc))
            elif ch.topic == TOPIC_CAMERAS:
                tf = FrameTransforms()
                tf.ParseFromString(m.data)
                transforms.append((m.log_time, tf))
            elif ch.topic == TOPIC_FUSED:
                fused_log[json.loads(m.data)["frame_index"]] = m.log_time
                sensor_ns[json.loads(m.data)["frame_index"]] = m.publish_time
    assert len(clouds) == len(fused) == 40
    order = sorted(fused)
    # real speed: one frame period (120 Hz) between frames, and the sensor time kept as publish_time
    assert [sensor_ns[k] for k in order] == [round(k / 120 * 1e9) for k in order]
    np.testing.assert_allclose(np.diff([fused_log[k] for k in order]), 1e9 / 120, atol=1)
    for k, (log_time, pc) in zip(order, clouds, strict=True):
        assert log_time == fused_log[k] == sensor_ns[k] + offset  # one clock in the file: epoch
        assert made_ns <= log_time <= done_ns + 10**9
        assert pc.timestamp.seconds * 10**9 + pc.timestamp.nanos == log_time and pc.frame_id == "world"
        xyz_m, ids = _points(pc)
        f = fused[k]
        ok = np.all(np.isfinite(f.p_mm), axis=1)
        assert ids.tolist() == f.ids[ok].tolist()
        np.testing.assert_allclose(xyz_m, f.p_mm[ok] / 1000.0, rtol=0, atol=1e-6)  # metres, float32
    # 40 frames at the simulation's rate fit in one second: the cameras once, with the first frame
    assert len(transforms) == 1 and transforms[0][0] == fused_log[order[0]]
    rig = make_preset("paper")
    tfs = transforms[0][1].transforms
    assert [t.child_frame_id for t in tfs] == [f"camera/{c.name}" for c in rig.cameras]
    for t, cam in zip(tfs, rig.cameras, strict=True):
        assert t.parent_frame_id == "world"
        np.testing.assert_allclose(
            [t.translation.x, t.translation.y, t.translation.z], cam.center_mm / 1000.0
        )


def test_rigid_bodies_are_frame_transforms_equal_to_their_poses(tmp_path: Path) -> None:
    out = tmp_path / "drone.mcap"
    assert main(["simulate", "--scene", "drone", "--rig", "paper", "--frames", "30", "--out", str(out)]) == 0
    poses = {p.frame_index: p for p in RecordingReader(out).bodies() if p.name == "drone"}
    pose_log: dict[int, int] = {}
    got: list[tuple[int, FrameTransforms]] = []
    with open(out, "rb") as fh:
        for _s, ch, m in make_reader(fh).iter_messages(log_time_order=False):
            if ch.topic == TOPIC_BODIES:
                tf = FrameTransforms()
                tf.ParseFromString(m.data)
                got.append((m.log_time, tf))
            elif ch.topic == "/rigid_body/drone":
                pose_log[m.log_time] = json.loads(m.data)["frame_index"]
    tracked = [p for p in poses.values() if p.status != 0]
    assert len(got) == len(tracked) >= 20
    for log_time, tf in got:
        [t] = tf.transforms
        pose = poses[pose_log[log_time]]  # logged with its frame set
        assert (t.parent_frame_id, t.child_frame_id) == ("world", "body/drone")
        # the MCAP's own pose is rounded (0.01 mm, 1e-6): compare to that
        np.testing.assert_allclose(
            [t.translation.x, t.translation.y, t.translation.z], pose.p_mm / 1000.0, atol=1e-6
        )
        np.testing.assert_allclose(
            [t.rotation.x, t.rotation.y, t.rotation.z, t.rotation.w], pose.q_xyzw, atol=1e-5
        )


def test_the_quaternion_of_a_rotation_matrix() -> None:
    from scipy.spatial.transform import Rotation

    for seed in range(20):
        r = Rotation.random(random_state=seed)
        q = np.array(_quaternion(r.as_matrix()))
        ref = r.as_quat()
        assert np.allclose(q, ref, atol=1e-9) or np.allclose(q, -ref, atol=1e-9)
        assert q[3] >= 0


def _recv_json(ws: Any, op: str, timeout_s: float = 5.0) -> dict[str, Any]:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        msg = ws.recv(timeout=timeout_s)
        if isinstance(msg, str) and json.loads(msg)["op"] == op:
            return dict(json.loads(msg))
    raise AssertionError(f"no {op} message")


@pytest.mark.slow
def test_the_live_endpoint_serves_a_plain_foxglove_websocket_client(tmp_path: Path) -> None:
    config = parse_config(
        {
            "cameras": [{"url": f"mock://paper/{i}"} for i in range(4)],
            "capture": {"fps_hz": 60.0, "workers": "threads"},
            "recording": {"folder": str(tmp_path / "takes")},
            "foxglove": {"port": 0},
        },
        "test",
    )
    app = build_appliance(config)
    app.start()
    try:
        [live] = [o for o in app._outputs if isinstance(o, FoxgloveLive)]
        with connect(f"ws://127.0.0.1:{live.port}", subprotocols=["foxglove.sdk.v1"]) as ws:  # type: ignore[list-item]
            assert _recv_json(ws, "serverInfo")["name"] == "mvcap"
            channels = {c["topic"]: c for c in _recv_json(ws, "advertise")["channels"]}
            assert channels[TOPIC_MARKERS]["schemaName"] == "foxglove.PointCloud"
            assert channels[TOPIC_MARKERS]["encoding"] == "protobuf"
            ws.send(
                json.dumps(
                    {
                        "op": "subscribe",
                        "subscriptions": [{"id": 7, "channelId": channels[TOPIC_MARKERS]["id"]}],
                    }
                )
            )
            got: list[tuple[int, PointCloud]] = []
            end = time.monotonic() + 10.0
            while (len(got) < 20 or not any(len(pc.data) for _, pc in got)) and time.monotonic() < end:
                msg = ws.recv(timeout=5.0)
                if isinstance(msg, bytes) and msg[0] == 0x01:  # opcode 1: a message data frame
                    sub_id, log_time = struct.unpack_from("<IQ", msg, 1)
                    assert sub_id == 7
                    pc = PointCloud()
                    pc.ParseFromString(msg[13:])
                    got.append((log_time, pc))
        assert len(got) >= 20
        now_ns = time.time_ns()
        for log_time, pc in got:
            assert abs(log_time - now_ns) < 60 * 10**9  # the epoch clock
            xyz_m, _ = _points(pc)
            assert np.all(np.abs(xyz_m) < 20.0)  # metres, not mm
        assert any(_points(pc)[0].shape[0] > 0 for _, pc in got)  # markers once acquired
    finally:
        app.close()


def test_a_retracked_take_keeps_its_source_date(tmp_path: Path) -> None:
    src, out = tmp_path / "drone.mcap", tmp_path / "again.mcap"
    assert main(["simulate", "--scene", "drone", "--rig", "paper", "--frames", "10", "--out", str(src)]) == 0
    assert main(["process", "--detections", str(src), "--out", str(out)]) == 0
    first, again = RecordingReader(src), RecordingReader(out)
    assert first.epoch_offset_ns is not None and again.epoch_offset_ns == first.epoch_offset_ns
    with open(src, "rb") as a, open(out, "rb") as b:
        sa, sb = make_reader(a).get_summary(), make_reader(b).get_summary()
        assert sa is not None and sb is not None and sa.statistics and sb.statistics
        assert sb.statistics.message_start_time == sa.statistics.message_start_time


@pytest.mark.slow
def test_a_live_take_is_dated_within_its_wall_clock_window_and_spaced_at_the_frame_rate(
    tmp_path: Path,
) -> None:
    from tests.waiting import wait_until

    config = parse_config(
        {
            "cameras": [{"url": f"mock://paper/{i}"} for i in range(4)],
            "capture": {"fps_hz": 60.0, "workers": "threads"},
            "recording": {"folder": str(tmp_path / "takes")},
        },
        "test",
    )
    app = build_appliance(config)
    started_ns = time.time_ns()
    app.start()
    try:
        take = app.takes.start("dated")
        wait_until(lambda: app.takes.get(take.id).frames >= 30, 90.0, "30 frames in the take")
        app.takes.stop(take.id)
        stopped_ns = time.time_ns()
        path = app.takes.file(take.id)
    finally:
        app.close()
    offset = RecordingReader(path).epoch_offset_ns
    assert offset is not None
    logs, pubs = [], []
    with open(path, "rb") as fh:
        for _s, ch, m in make_reader(fh).iter_messages(topics=[TOPIC_MARKERS, TOPIC_FUSED]):
            if ch.topic == TOPIC_FUSED:
                logs.append(m.log_time)
                pubs.append(m.publish_time)
            else:
                pc = PointCloud()
                pc.ParseFromString(m.data)
                assert pc.timestamp.seconds * 10**9 + pc.timestamp.nanos == m.log_time
    assert len(logs) >= 30
    # the exposures, dated: after the cameras started, before the take stopped (on a loaded machine the
    # pipeline may still hold sets exposed before the take began)
    assert started_ns <= logs[0] and logs[-1] <= stopped_ns
    assert all(log - pub == offset for log, pub in zip(logs, pubs, strict=True))  # sensor ns kept
    assert abs(offset - (time.time_ns() - time.monotonic_ns())) < 50_000_000  # monotonic -> epoch
    period_ns = 1e9 / 60.0
    # real speed: sets lie whole trigger periods apart on the timeline (one, or more where a loaded machine
    # dropped sets), as they were exposed, not as they were processed
    steps = np.diff(logs) / period_ns
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-3)
    assert steps.min() > 0.999
