"""Foxglove: the fused markers and the cameras in Foxglove's well-known schemas, in takes and live.

Owns the message builders (foxglove-sdk's `foxglove.messages`, protobuf-encoded, metres, frame `world`):
- `/foxglove/markers` `foxglove.PointCloud`: one per fused frame, the markers the WebSocket shows (every row
  with a position, predictions included), fields x, y, z (float32, m) and id (uint32, the tracker id);
- `/foxglove/cameras` `foxglove.FrameTransforms`: world → `camera/<name>` (centre, world-from-camera rotation;
  camera axes x right, y down, z forward), with the first frame and then once per second of sensor time.
- `/foxglove/bodies` `foxglove.FrameTransforms`: world → `body/<name>` for each rigid body tracked that frame
  (its pose: p_world = R(q) · p_body + p, metres), so Foxglove's 3D panel shows the bodies' axes.

`FoxgloveMcap` adds these channels to a take (`appliance.recording.RecordingWriter(foxglove=True)`), logged
like every channel of the take at the frame set's sensor time on the Unix-epoch clock (`log_time` = the
messages' `timestamp` = sensor ns + the file's `epoch_offset_ns`; `publish_time` = sensor ns), so Foxglove
dates a take and plays it at real speed. One offset per file (the recording's `mvcap.clock` metadata, and each
Foxglove channel's metadata `epoch_offset_ns`): Foxglove's timeline spans every message of the file, so all
channels share the clock, and sensor time = `timestamp` − offset.
`FoxgloveLive` serves the same channels on a Foxglove WebSocket (foxglove-sdk's server, thread `foxglove`,
read-only), with `log_time` = the sensor time on the epoch clock (offset taken when it starts).
NOT here: mvcap's own channels (`appliance.recording`), choosing the outputs (`appliance.outputs`).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from appliance.bus import Subscription
from appliance.clock import monotonic_epoch_offset_ns
from appliance.config import FoxgloveConfig
from appliance.pipeline import LiveFrame
from appliance.tracking_setup import TrackingSetup
from mvcap.geometry import Rig
from mvcap.messages import BodyStatus, FusedFrame, RigidBodyPose

log = logging.getLogger(__name__)

TOPIC_MARKERS = "/foxglove/markers"
TOPIC_CAMERAS = "/foxglove/cameras"
TOPIC_BODIES = "/foxglove/bodies"
WORLD_FRAME = "world"
CAMERAS_EVERY_NS = 1_000_000_000


def _quaternion(r: NDArray[np.float64]) -> tuple[float, float, float, float]:
    """(x, y, z, w) of rotation matrix `r` (Shepperd's method, w ≥ 0)."""
    m = np.asarray(r, dtype=np.float64)
    tr = float(np.trace(m))
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = ((m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s)
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k])
        v = [0.0, 0.0, 0.0]
        v[i] = 0.25 * s
        v[j] = (m[j, i] + m[i, j]) / s
        v[k] = (m[k, i] + m[i, k]) / s
        q = (v[0], v[1], v[2], (m[k, j] - m[j, k]) / s)
    x, y, z, w = (float(c) for c in q)
    return (-x, -y, -z, -w) if w < 0 else (x, y, z, w)


def _timestamp(t_ns: int) -> Any:
    from foxglove.messages import Timestamp

    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    return Timestamp(sec=sec, nsec=nsec)


def markers_point_cloud(f: FusedFrame, t_ns: int) -> Any:
    """A `foxglove.PointCloud` of the frame's markers with a position, in metres, stamped `t_ns`."""
    from foxglove.messages import (
        PackedElementField,
        PackedElementFieldNumericType,
        PointCloud,
        Pose,
        Quaternion,
        Vector3,
    )

    ok = np.flatnonzero(np.all(np.isfinite(f.p_mm), axis=1))
    rows = np.zeros(ok.size, dtype=np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("id", "<u4")]))
    p_m = f.p_mm[ok] / 1000.0
    rows["x"], rows["y"], rows["z"] = p_m[:, 0], p_m[:, 1], p_m[:, 2]
    rows["id"] = f.ids[ok]
    f32, u32 = PackedElementFieldNumericType.Float32, PackedElementFieldNumericType.Uint32
    return PointCloud(
        timestamp=_timestamp(t_ns),
        frame_id=WORLD_FRAME,
        pose=Pose(position=Vector3(x=0.0, y=0.0, z=0.0), orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)),
        point_stride=16,
        fields=[
            PackedElementField(name="x", offset=0, type=f32),
            PackedElementField(name="y", offset=4, type=f32),
            PackedElementField(name="z", offset=8, type=f32),
            PackedElementField(name="id", offset=12, type=u32),
        ],
        data=rows.tobytes(),
    )


def camera_transforms(rig: Rig, t_ns: int) -> Any:
    """A `foxglove.FrameTransforms`: world → camera/<name> for every camera of the rig, in metres, stamped `t_ns`."""
    from foxglove.messages import FrameTransform, FrameTransforms, Quaternion, Vector3

    ts = _timestamp(t_ns)
    out = []
    for cam in rig.cameras:
        c = cam.center_mm / 1000.0
        x, y, z, w = _quaternion(cam.R.T)
        out.append(
            FrameTransform(
                timestamp=ts,
                parent_frame_id=WORLD_FRAME,
                child_frame_id=f"camera/{cam.name}",
                translation=Vector3(x=float(c[0]), y=float(c[1]), z=float(c[2])),
                rotation=Quaternion(x=x, y=y, z=z, w=w),
            )
        )
    return FrameTransforms(transforms=out)


def body_transforms(poses: Sequence[RigidBodyPose], t_ns: int) -> Any:
    """A `foxglove.FrameTransforms`: world → body/<name> for every rigid body tracked this frame (measured or
    predicted; a lost one is left out), in metres, stamped `t_ns`."""
    from foxglove.messages import FrameTransform, FrameTransforms, Quaternion, Vector3

    ts = _timestamp(t_ns)
    out = []
    for b in poses:
        if (
            b.status == BodyStatus.LOST
            or not np.all(np.isfinite(b.p_mm))
            or not np.all(np.isfinite(b.q_xyzw))
        ):
            continue
        x, y, z = (float(v) / 1000.0 for v in b.p_mm)
        qx, qy, qz, qw = (float(v) for v in b.q_xyzw)
        out.append(
            FrameTransform(
                timestamp=ts,
                parent_frame_id=WORLD_FRAME,
                child_frame_id=f"body/{b.name}",
                translation=Vector3(x=x, y=y, z=z),
                rotation=Quaternion(x=qx, y=qy, z=qz, w=qw),
            )
        )
    return FrameTransforms(transforms=out)


class _CameraClock:
    """When the camera transforms are due: with the first frame, then once per `CAMERAS_EVERY_NS`."""

    def __init__(self) -> None:
        self._next_ns: int | None = None

    def due(self, t_ns: int) -> bool:
        if self._next_ns is not None and t_ns < self._next_ns:
            return False
        self._next_ns = t_ns + CAMERAS_EVERY_NS
        return True


class FoxgloveMcap:
    """The Foxglove channels of one take, on the take's `mcap.writer.Writer`; `messages()` gives what to write
    for a fused frame as (channel id, protobuf bytes), stamped at the frame's sensor time + `epoch_offset_ns`
    (set by the `RecordingWriter` before its first message)."""

    def __init__(self, writer: Any, rig: Rig) -> None:
        self._w = writer
        self._rig = rig
        self.epoch_offset_ns: int | None = None
        self._channels: dict[str, int] = {}
        self._clock = _CameraClock()

    def _epoch_ns(self, t_sensor_ns: int) -> int:
        if self.epoch_offset_ns is None:
            raise RuntimeError("FoxgloveMcap: the recording's epoch offset is not set yet")
        if not self._channels:
            self._register(self.epoch_offset_ns)
        return int(t_sensor_ns) + self.epoch_offset_ns

    def _register(self, offset_ns: int) -> None:
        from foxglove.messages import FrameTransforms, PointCloud

        meta = {"epoch_offset_ns": str(offset_ns), "units": "m", "frame": WORLD_FRAME}
        for topic, cls in (
            (TOPIC_MARKERS, PointCloud),
            (TOPIC_CAMERAS, FrameTransforms),
            (TOPIC_BODIES, FrameTransforms),
        ):
            schema = cls.get_schema()
            sid = self._w.register_schema(schema.name, schema.encoding, bytes(schema.data))
            self._channels[topic] = self._w.register_channel(topic, "protobuf", sid, meta)

    def messages(self, f: FusedFrame, t_sensor_ns: int) -> list[tuple[int, bytes]]:
        epoch_ns = self._epoch_ns(t_sensor_ns)
        out = []
        if self._clock.due(int(t_sensor_ns)):
            out.append((self._channels[TOPIC_CAMERAS], camera_transforms(self._rig, epoch_ns).encode()))
        out.append((self._channels[TOPIC_MARKERS], markers_point_cloud(f, epoch_ns).encode()))
        return out

    def body_messages(self, pose: RigidBodyPose, t_sensor_ns: int) -> list[tuple[int, bytes]]:
        """The body's transform (none while it is lost, or before the first fused frame registered the channels)."""
        if TOPIC_BODIES not in self._channels or pose.status == BodyStatus.LOST:
            return []
        return [(self._channels[TOPIC_BODIES], body_transforms([pose], self._epoch_ns(t_sensor_ns)).encode())]


class FoxgloveLive:
    """The live Foxglove WebSocket endpoint: markers and cameras of every fused frame (drop-oldest queue)."""

    def __init__(
        self,
        config: FoxgloveConfig,
        host: str,
        subscribe: Callable[[int], Subscription[LiveFrame]],
        setup: Callable[[], TrackingSetup],
        queue_size: int = 64,
    ) -> None:
        self._config = config
        self._host = config.host or host
        self._subscribe = subscribe
        self._setup = setup
        self._queue_size = queue_size
        self._sub: Subscription[LiveFrame] | None = None
        self._thread: threading.Thread | None = None
        self._server: Any = None
        self._context: Any = None
        self.port = config.port
        self.frames_logged = 0

    def start(self) -> None:
        import foxglove
        from foxglove.channels import FrameTransformsChannel, PointCloudChannel

        ctx = foxglove.Context()
        self._context = ctx  # the server and the channels live as long as their context
        self._server = foxglove.start_server(
            name="mvcap", host=self._host, port=self._config.port, context=ctx
        )
        self.port = int(self._server.port)
        markers = PointCloudChannel(TOPIC_MARKERS, context=ctx)
        cameras = FrameTransformsChannel(TOPIC_CAMERAS, context=ctx)
        bodies = FrameTransformsChannel(TOPIC_BODIES, context=ctx)
        self._sub = self._subscribe(self._queue_size)
        self._thread = threading.Thread(
            target=self._run, args=(markers, cameras, bodies), name="foxglove", daemon=True
        )
        self._thread.start()
        log.info("foxglove: live WebSocket on ws://%s:%d", self._host, self.port)

    def close(self) -> None:
        if self._sub is not None:
            self._sub.close()
        if self._thread is not None:
            self._thread.join(2.0)
        if self._server is not None:
            self._server.stop()

    def _run(self, markers: Any, cameras: Any, bodies: Any) -> None:
        sub = self._sub
        assert sub is not None
        offset_ns = monotonic_epoch_offset_ns()  # the exposure stamps are monotonic
        clock = _CameraClock()
        while not sub.closed:
            live = sub.get_blocking(0.5)
            if live is None:
                continue
            t_ns = int(live.timestamps_ns.get("exposure", 0))
            epoch_ns = t_ns + offset_ns
            if clock.due(t_ns):
                cameras.log(camera_transforms(self._setup().rig, epoch_ns), log_time=epoch_ns)
            markers.log(markers_point_cloud(live.fused, epoch_ns), log_time=epoch_ns)
            if live.bodies:
                bodies.log(body_transforms(live.bodies, epoch_ns), log_time=epoch_ns)
            self.frames_logged += 1
