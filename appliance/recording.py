"""MCAP recordings of a take: raw 2D blobs, local tracks, fused tracks, timing, the rig and the marker set.

Owns `RecordingWriter`, `record_frame_set` (the one way a frame set is written, live and offline),
`RecordingReader` and `recover`. Layout (docs/recording.md): JSON messages with jsonschema schemas on
`/cameras/<name>/blobs` (one channel per camera), `/subsystems/<i>/local_tracks`, `/fusion/tracks` and
`/timing/frameset`; attachment `rig.json` (mvcap rig file) and `markers.json`; metadata `mvcap` (labels, marker
diameter, rate, caller's meta) and `mvcap.clock` (`epoch_offset_ns`). One time rule: every message of a frame set
is logged at the set's sensor time on the Unix-epoch clock (`log_time` = sensor ns + `epoch_offset_ns`, one
offset per file, so Foxglove dates a take and plays it at real speed); `publish_time` is the message's own
sensor time, unshifted (a blob's camera frame, else the set's), and the payloads keep their sensor `t_ns`.

The writer closes a chunk (zstd) every `chunk_bytes` of messages or `flush_interval_ns` of host (monotonic) time,
and writes it straight to the file, so after a crash (SIGKILL) at most the open chunk is lost; `recover` copies
what a truncated file still holds into a readable one. Not here: what produces the messages (`appliance.takes`
live, `appliance.offline`), exporting (`appliance.export`).
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import IO, TYPE_CHECKING, Any, Protocol

from mvcap.errors import DataFileError, RecordingError
from mvcap.geometry import Rig
from mvcap.messages import Blobs2D, FusedFrame, LocalTracks, RigidBodyPose
from mvcap.rigfile import rig_from_dict, rig_to_dict

if TYPE_CHECKING:
    from appliance.outputs.foxglove import FoxgloveMcap

PROFILE = "mvcap"
FORMAT_VERSION = 1
TOPIC_FUSED = "/fusion/tracks"
TOPIC_TIMING = "/timing/frameset"
TOPIC_BODY_PREFIX = "/rigid_body/"  # one channel per rigid body: /rigid_body/<name>
CLOCK_METADATA = "mvcap.clock"  # {"epoch_offset_ns": ..., "sensor_clock": ...}


_NUM_OR_NULL: dict[str, Any] = {"type": ["number", "null"]}
_VEC3: dict[str, Any] = {"type": "array", "items": _NUM_OR_NULL, "minItems": 3, "maxItems": 3}
SCHEMAS: dict[str, dict[str, Any]] = {
    "mvcap.Blobs2D": {
        "type": "object",
        "title": "Blobs of one camera frame (distorted pixels)",
        "required": ["camera_id", "frame_index", "t_ns", "xy_px"],
        "properties": {
            "camera_id": {"type": "integer"},
            "frame_index": {"type": "integer"},
            "t_ns": {"type": "integer"},
            "xy_px": {"type": "array", "items": {"type": "array", "items": {"type": "number"}}},
            "area_px": {"type": "array", "items": {"type": "number"}},
            "radius_px": {"type": "array", "items": {"type": "number"}},
            "roundness": {"type": "array", "items": {"type": "number"}},
            "peak": {"type": "array", "items": {"type": "number"}},
            "merged": {"type": "array", "items": {"type": "boolean"}},
            "moments_px2": {"type": "array", "items": {"type": "array", "items": _NUM_OR_NULL}},
            "peak_count": {"type": "array", "items": {"type": "integer"}},
        },
    },
    "mvcap.LocalTracks": {
        "type": "object",
        "title": "Local tracks of one binocular subsystem (paper §II)",
        "required": ["subsystem_id", "cameras", "frame_index", "local_id", "global_id", "state", "p_mm"],
        "properties": {
            "subsystem_id": {"type": "integer"},
            "cameras": {"type": "array", "items": {"type": "integer"}},
            "frame_index": {"type": "integer"},
            "t_ns": {"type": "integer"},
            "local_id": {"type": "array", "items": {"type": "integer"}},
            "global_id": {"type": "array", "items": {"type": "integer"}},
            "state": {"type": "array", "items": {"type": "array", "items": {"type": "integer"}}},
            "uv_px": {"type": "array"},
            "p_mm": {"type": "array", "items": _VEC3},
            "residual_mm": {"type": "array", "items": _NUM_OR_NULL},
        },
    },
    "mvcap.FusedFrame": {
        "type": "object",
        "title": "Fused marker tracks of one frame set (mm, world frame; null = not acquired)",
        "required": ["frame_index", "ids", "labels", "p_mm", "marker_class"],
        "properties": {
            "frame_index": {"type": "integer"},
            "ids": {"type": "array", "items": {"type": "integer"}},
            "labels": {"type": "array", "items": {"type": "string"}},
            "p_mm": {"type": "array", "items": _VEC3},
            "v_mm_s": {"type": "array", "items": _VEC3},
            "a_mm_s2": {"type": "array", "items": _VEC3},
            "err_p_mm": {"type": "array", "items": _VEC3},
            "marker_class": {"type": "array", "items": {"type": "integer"}},
            "n_sources": {"type": "array", "items": {"type": "integer"}},
            "timestamps_ns": {"type": "object", "additionalProperties": {"type": "integer"}},
            "residual_px": {"type": "array", "items": _NUM_OR_NULL},
            "camera_mask": {"type": "array", "items": {"type": "integer"}},
            "uncertain": {"type": "array", "items": {"type": "boolean"}},
        },
    },
    "mvcap.RigidBodyPose": {
        "type": "object",
        "title": "6-DOF pose of one rigid body (body frame to world, mm; quaternion x, y, z, w)",
        "required": ["name", "frame_index", "status", "p_mm", "q_xyzw"],
        "properties": {
            "name": {"type": "string"},
            "frame_index": {"type": "integer"},
            "t_ns": {"type": "integer"},
            "status": {"type": "integer", "description": "0 lost, 1 measured, 2 predicted"},
            "p_mm": _VEC3,
            "q_xyzw": {"type": "array", "items": _NUM_OR_NULL, "minItems": 4, "maxItems": 4},
            "v_mm_s": _VEC3,
            "w_rad_s": _VEC3,
            "rms_mm": _NUM_OR_NULL,
            "marker_ids": {"type": "array", "items": {"type": "integer"}},
            "body_markers": {"type": "array", "items": {"type": "integer"}},
        },
    },
    "mvcap.FrameSet": {
        "type": "object",
        "title": "Timing and counters of one frame set",
        "properties": {"frame_index": {"type": "integer"}},
        "additionalProperties": True,
    },
}


class _Unbuffered:
    """File wrapper the MCAP writer writes through: every record reaches the OS at once (crash safety)."""

    def __init__(self, path: Path) -> None:
        self._f: IO[bytes] = open(path, "wb", buffering=0)  # noqa: SIM115 - closed by RecordingWriter.close
        self._pos = 0

    def write(self, data: bytes) -> int:
        view = memoryview(data)
        while view:
            n = self._f.write(view) or 0
            view = view[n:]
        self._pos += len(data)
        return len(data)

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        self._f.flush()

    def close(self) -> None:
        self._f.close()


class RecordingWriter:
    """Write one take. `meta` (JSON-safe) should carry at least `rate_hz`; `labels` is the marker set (n)."""

    def __init__(
        self,
        path: str | Path,
        rig: Rig,
        labels: Sequence[str],
        marker_diameter_mm: float,
        meta: dict[str, Any],
        chunk_bytes: int = 512 * 1024,
        flush_interval_ns: int = 1_000_000_000,
        foxglove: bool = False,
        epoch_offset_ns: int | None = None,
    ) -> None:
        """`foxglove`: also write Foxglove's well-known schemas (`appliance.outputs.foxglove.FoxgloveMcap`:
        markers and cameras in metres, at the same times), as takes and `mvcap simulate` do.
        `epoch_offset_ns`: sensor ns + it = Unix-epoch ns, the file's `log_time` (a live take:
        `monotonic_epoch_offset_ns()` at its start; a retracked take: its source's). None: fixed at the first
        frame set, which is then dated the moment it is written (a simulation's clock starts at 0)."""
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        try:
            self._file = _Unbuffered(self.path)
        except OSError as err:
            raise RecordingError(
                f"{self.path}: cannot create the recording ({err}); check the directory"
            ) from err
        # The writer's own chunking is set out of reach: this class decides when a chunk closes.
        self._w = Writer(self._file, chunk_size=1 << 40, compression=CompressionType.ZSTD)  # type: ignore[arg-type]
        self._w.start(profile=PROFILE, library=f"mvcap recording v{FORMAT_VERSION}")
        self._schema_ids = {
            name: self._w.register_schema(name, "jsonschema", json.dumps(s).encode())
            for name, s in SCHEMAS.items()
        }
        self._channels: dict[str, int] = {}
        self._rig = rig
        self._cam_names = {c.id: c.name for c in rig.cameras}
        self._chunk_bytes = chunk_bytes
        self._flush_ns = flush_interval_ns
        self._pending = 0
        self._last_flush_ns = time.monotonic_ns()
        self._closed = False
        self.messages = 0
        self.epoch_offset_ns: int | None = None
        info = {
            "format_version": str(FORMAT_VERSION),
            "labels": json.dumps(list(labels)),
            "marker_diameter_mm": repr(float(marker_diameter_mm)),
            "meta": json.dumps(meta),
        }
        self._w.add_metadata("mvcap", info)
        self._w.add_attachment(0, 0, "rig.json", "application/json", json.dumps(rig_to_dict(rig)).encode())
        markers = {"labels": list(labels), "marker_diameter_mm": float(marker_diameter_mm)}
        self._w.add_attachment(0, 0, "markers.json", "application/json", json.dumps(markers).encode())
        self._w.flush()  # type: ignore[no-untyped-call]
        self._foxglove: FoxgloveMcap | None = None
        if foxglove:
            from appliance.outputs.foxglove import FoxgloveMcap

            self._foxglove = FoxgloveMcap(self._w, rig)
        if epoch_offset_ns is not None:
            self._set_epoch(int(epoch_offset_ns), "given")

    def _set_epoch(self, offset_ns: int, how: str) -> None:
        """Fix the file's one epoch offset and write it out (metadata `mvcap.clock`, before any message)."""
        self.epoch_offset_ns = offset_ns
        self._w.add_metadata(CLOCK_METADATA, {"epoch_offset_ns": str(offset_ns), "fixed": how})
        if self._foxglove is not None:
            self._foxglove.epoch_offset_ns = offset_ns

    def _channel(self, topic: str, schema: str) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            cid = self._w.register_channel(topic, "json", self._schema_ids[schema])
            self._channels[topic] = cid
        return cid

    def _add(self, topic: str, schema: str, payload: dict[str, Any], log_ns: int, pub_ns: int) -> None:
        if self._closed:
            raise RecordingError(f"{self.path}: recording is closed")
        data = json.dumps(payload, separators=(",", ":")).encode()
        self._add_bytes(self._channel(topic, schema), data, log_ns, pub_ns)

    def _add_bytes(self, channel_id: int, data: bytes, log_ns: int, pub_ns: int) -> None:
        """`log_ns`: the set's sensor time, logged on the epoch clock; `pub_ns`: sensor time, as it is."""
        offset = self.epoch_offset_ns
        if offset is None:
            offset = time.time_ns() - int(log_ns)
            self._set_epoch(offset, "first frame set")
        self._w.add_message(channel_id, int(log_ns) + offset, data, int(pub_ns), self.messages)
        self.messages += 1
        self._pending += len(data)
        # the flush clock is the host's: a crash loses at most `flush_interval_ns` of wall time, whatever the
        # sensor clock does (offline, the sensor time may stand still or run far ahead of the host)
        now_ns = time.monotonic_ns()
        if self._pending >= self._chunk_bytes or now_ns - self._last_flush_ns >= self._flush_ns:
            self._w.flush()  # type: ignore[no-untyped-call]  # closes the chunk, writes it
            self._pending = 0
            self._last_flush_ns = now_ns

    # Each `t_set_ns` is the sensor time of the frame set the message belongs to (its `log_time`); write
    # through `record_frame_set`, which keeps that rule for every message of a set.
    def write_blobs(self, b: Blobs2D, t_set_ns: int) -> None:
        """`publish_time` is the blobs' own sensor time `b.t_ns` (their camera's frame)."""
        name = self._cam_names.get(b.camera_id, str(b.camera_id))
        self._add(f"/cameras/{name}/blobs", "mvcap.Blobs2D", b.to_dict(), t_set_ns, b.t_ns)

    def write_local_tracks(self, t: LocalTracks, t_set_ns: int) -> None:
        topic = f"/subsystems/{t.subsystem_id}/local_tracks"
        self._add(topic, "mvcap.LocalTracks", t.to_dict(), t_set_ns, t_set_ns)

    def write_fused(self, f: FusedFrame, t_set_ns: int) -> None:
        self._add(TOPIC_FUSED, "mvcap.FusedFrame", f.to_dict(), t_set_ns, t_set_ns)  # fixes the epoch
        if self._foxglove is not None:
            for channel_id, data in self._foxglove.messages(f, t_set_ns):
                self._add_bytes(channel_id, data, t_set_ns, t_set_ns)

    def write_frameset(self, stats: Mapping[str, Any], t_set_ns: int) -> None:
        self._add(TOPIC_TIMING, "mvcap.FrameSet", dict(stats), t_set_ns, t_set_ns)

    def write_body(self, pose: RigidBodyPose, t_set_ns: int) -> None:
        """One rigid body's pose on its own channel, `/rigid_body/<name>`."""
        self._add(TOPIC_BODY_PREFIX + pose.name, "mvcap.RigidBodyPose", pose.to_dict(), t_set_ns, t_set_ns)
        if self._foxglove is not None:
            for channel_id, data in self._foxglove.body_messages(pose, t_set_ns):
                self._add_bytes(channel_id, data, t_set_ns, t_set_ns)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._w.finish()  # type: ignore[no-untyped-call]
        finally:
            self._file.close()

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


class FrameSetWriter(Protocol):
    """What `record_frame_set` needs of `RecordingWriter` (a test may wrap one)."""

    def write_blobs(self, b: Blobs2D, t_set_ns: int) -> None: ...

    def write_local_tracks(self, t: LocalTracks, t_set_ns: int) -> None: ...

    def write_fused(self, f: FusedFrame, t_set_ns: int) -> None: ...

    def write_frameset(self, stats: Mapping[str, Any], t_set_ns: int) -> None: ...

    def write_body(self, pose: RigidBodyPose, t_set_ns: int) -> None: ...


def record_frame_set(
    writer: FrameSetWriter,
    t_set_ns: int,
    fused: FusedFrame,
    blobs: Sequence[Blobs2D],
    local_tracks: Sequence[LocalTracks],
    stats: Mapping[str, Any],
    bodies: Sequence[RigidBodyPose] = (),
) -> None:
    """Write one frame set, the live take's (`appliance.takes`) and the offline run's (`appliance.offline`) alike.

    `t_set_ns` is the set's sensor time, the `t_ns` the tracker stepped with (live: the exposure instant of the
    set, `FrameSet.t_exposure_ns`): every message of the set is logged at it, so a set's messages stay together
    in log-time order. Order: timing (`stats`, with `frame_index` added), blobs, local tracks, fused, the rigid
    bodies' poses (one channel each). Pass empty `blobs` or `local_tracks` to leave those channels out."""
    writer.write_frameset({"frame_index": fused.frame_index, **stats}, t_set_ns)
    for b in blobs:
        writer.write_blobs(b, t_set_ns)
    for lt in local_tracks:
        writer.write_local_tracks(lt, t_set_ns)
    writer.write_fused(fused, t_set_ns)
    for pose in bodies:
        writer.write_body(pose, t_set_ns)


class RecordingReader:
    """Read a recording written by `RecordingWriter` (or rebuilt by `recover`)."""

    def __init__(self, path: str | Path) -> None:
        from mcap.exceptions import McapError
        from mcap.reader import make_reader

        self.path = Path(path)
        if not self.path.is_file():
            raise DataFileError(self.path, "no such recording")
        try:
            with open(self.path, "rb") as f:
                reader = make_reader(f)
                self._summary = reader.get_summary()
                meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
                self._attachments = {a.name: bytes(a.data) for a in reader.iter_attachments()}
        except (McapError, OSError, ValueError, EOFError) as err:
            problem = str(err) or (
                "the file is empty" if self.path.stat().st_size == 0 else type(err).__name__
            )
            raise DataFileError(
                self.path,
                f"not a readable MCAP recording ({problem}); if it was cut short run `mvcap recover`",
            ) from err
        info = meta.get("mvcap", {})
        clock = meta.get(CLOCK_METADATA, {})
        # sensor ns + this = Unix-epoch ns (= log_time); None for a file written before the epoch clock
        self.epoch_offset_ns: int | None = (
            int(clock["epoch_offset_ns"]) if "epoch_offset_ns" in clock else None
        )
        self.labels: tuple[str, ...] = tuple(json.loads(info.get("labels", "[]")))
        self.marker_diameter_mm = float(info.get("marker_diameter_mm", "25.0"))
        self.meta: dict[str, Any] = json.loads(info.get("meta", "{}"))

    def rig(self) -> Rig | None:
        raw = self._attachments.get("rig.json")
        return rig_from_dict(json.loads(raw), source=f"{self.path}:rig.json") if raw else None

    def _iter(
        self, topics: Sequence[str] | None = None, prefix: str | None = None
    ) -> Iterator[dict[str, Any]]:
        from mcap.reader import make_reader

        with open(self.path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            if topics is None and prefix is not None and summary is not None:
                # name the topics: the reader then skips the others
                topics = [c.topic for c in summary.channels.values() if c.topic.startswith(prefix)]
            for _schema, channel, message in reader.iter_messages(topics=topics, log_time_order=True):
                if prefix is None or channel.topic.startswith(prefix):
                    yield json.loads(message.data)

    def blobs(self) -> Iterator[Blobs2D]:
        for d in self._iter(prefix="/cameras/"):
            yield Blobs2D.from_dict(d)

    def blobs_by_frame(self) -> Iterator[tuple[int, list[Blobs2D]]]:
        """The blobs of every camera grouped by frame index, in frame order."""
        groups: dict[int, list[Blobs2D]] = {}
        for b in self.blobs():
            groups.setdefault(b.frame_index, []).append(b)
        for frame in sorted(groups):
            yield frame, groups[frame]

    def local_tracks(self) -> Iterator[LocalTracks]:
        for d in self._iter(prefix="/subsystems/"):
            yield LocalTracks.from_dict(d)

    def fused(self) -> Iterator[FusedFrame]:
        for d in self._iter(topics=[TOPIC_FUSED]):
            yield FusedFrame.from_dict(d)

    def framesets(self) -> Iterator[dict[str, Any]]:
        yield from self._iter(topics=[TOPIC_TIMING])

    def bodies(self) -> Iterator[RigidBodyPose]:
        """Every rigid body's pose (`/rigid_body/<name>`), in log-time order (frame sets in order)."""
        for d in self._iter(prefix=TOPIC_BODY_PREFIX):
            yield RigidBodyPose.from_dict(d)

    def channel_counts(self) -> dict[str, int]:
        s = self._summary
        if s is None or s.statistics is None:
            raise DataFileError(self.path, "has no summary statistics; rebuild it with `mvcap recover`")
        return {s.channels[cid].topic: int(n) for cid, n in s.statistics.channel_message_counts.items()}


def recover(src: str | Path, dst: str | Path) -> int:
    """Copy every complete record of a truncated recording `src` into a new, finished MCAP `dst`.

    Reads with a lenient stream reader until the truncation. Returns the number of messages saved.
    """
    from mcap.records import Metadata
    from mcap.writer import CompressionType, Writer

    src_p, dst_p = Path(src), Path(dst)
    if not src_p.is_file():
        raise DataFileError(src_p, "no such recording")
    schemas, channels, messages, extras = _read_lenient(src_p)
    if not channels and not extras:
        raise DataFileError(src_p, "holds no readable MCAP records; nothing to recover")
    try:
        out = open(dst_p, "wb")  # noqa: SIM115 - closed by the with block below
    except OSError as err:
        raise DataFileError(dst_p, f"cannot write the recovered recording ({err.strerror or err})") from err
    with out:
        w = Writer(out, compression=CompressionType.ZSTD)
        w.start(profile=PROFILE, library=f"mvcap recover v{FORMAT_VERSION}")
        schema_map = {sid: w.register_schema(s.name, s.encoding, s.data) for sid, s in schemas.items()}
        chan_map = {
            cid: w.register_channel(
                c.topic, c.message_encoding, schema_map.get(c.schema_id, 0), dict(c.metadata)
            )
            for cid, c in channels.items()
        }
        for e in extras:
            if isinstance(e, Metadata):
                w.add_metadata(e.name, dict(e.metadata))
            else:
                w.add_attachment(e.log_time, e.create_time, e.name, e.media_type, e.data)
        saved = 0
        for m in messages:
            if m.channel_id in chan_map:
                w.add_message(chan_map[m.channel_id], m.log_time, m.data, m.publish_time, m.sequence)
                saved += 1
        w.finish()  # type: ignore[no-untyped-call]
    return saved


def _read_lenient(src_p: Path) -> tuple[dict[int, Any], dict[int, Any], list[Any], list[Any]]:
    """Schemas, channels, messages and attachments/metadata of an MCAP file, up to where it was cut."""
    from mcap.records import Attachment, Channel, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader

    schemas: dict[int, Any] = {}
    channels: dict[int, Any] = {}
    messages: list[Any] = []
    extras: list[Any] = []
    with open(src_p, "rb") as f:
        try:
            for record in StreamReader(f, skip_magic=False).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Message):
                    messages.append(record)
                elif isinstance(record, (Attachment, Metadata)):
                    extras.append(record)
        except Exception:  # any decode error marks where the file was cut
            pass
    return schemas, channels, messages, extras
