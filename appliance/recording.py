"""MCAP recordings of a take: raw 2D blobs, local tracks, fused tracks, timing, the rig and the marker set.

Owns `RecordingWriter`, `RecordingReader` and `recover`. Layout (docs/recording.md): JSON messages with
jsonschema schemas on `/cameras/<name>/blobs` (one channel per camera), `/subsystems/<i>/local_tracks`,
`/fusion/tracks` and `/timing/frameset`; attachment `rig.json` (mvcap rig file) and `markers.json`; metadata
`mvcap` (labels, marker diameter, rate, caller's meta). `log_time` is host time, `publish_time` sensor time.

The writer closes a chunk (zstd) every `chunk_bytes` of messages or `flush_interval_ns` of log time, and writes
it straight to the file, so after a crash (SIGKILL) at most the open chunk is lost; `recover` copies what a
truncated file still holds into a readable one. Not here: what produces the messages, exporting (`appliance.export`).
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from pathlib import Path
from types import TracebackType
from typing import IO, Any

from mvcap.errors import DataFileError, RecordingError
from mvcap.geometry import Rig
from mvcap.messages import Blobs2D, FusedFrame, LocalTracks
from mvcap.rigfile import rig_from_dict, rig_to_dict

PROFILE = "mvcap"
FORMAT_VERSION = 1
TOPIC_FUSED = "/fusion/tracks"
TOPIC_TIMING = "/timing/frameset"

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
    ) -> None:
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
        self._last_flush_ns: int | None = None
        self._closed = False
        self.messages = 0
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
        self._w.add_message(self._channel(topic, schema), int(log_ns), data, int(pub_ns), self.messages)
        self.messages += 1
        self._pending += len(data)
        if self._last_flush_ns is None:
            self._last_flush_ns = int(log_ns)
        if self._pending >= self._chunk_bytes or int(log_ns) - self._last_flush_ns >= self._flush_ns:
            self._w.flush()  # type: ignore[no-untyped-call]  # closes the chunk, writes it
            self._pending = 0
            self._last_flush_ns = int(log_ns)

    def write_blobs(self, b: Blobs2D, log_time_ns: int, publish_time_ns: int) -> None:
        name = self._cam_names.get(b.camera_id, str(b.camera_id))
        self._add(f"/cameras/{name}/blobs", "mvcap.Blobs2D", b.to_dict(), log_time_ns, publish_time_ns)

    def write_local_tracks(self, t: LocalTracks, log_time_ns: int, publish_time_ns: int) -> None:
        topic = f"/subsystems/{t.subsystem_id}/local_tracks"
        self._add(topic, "mvcap.LocalTracks", t.to_dict(), log_time_ns, publish_time_ns)

    def write_fused(self, f: FusedFrame, log_time_ns: int, publish_time_ns: int) -> None:
        self._add(TOPIC_FUSED, "mvcap.FusedFrame", f.to_dict(), log_time_ns, publish_time_ns)

    def write_frameset(self, stats: dict[str, Any], log_time_ns: int) -> None:
        self._add(TOPIC_TIMING, "mvcap.FrameSet", stats, log_time_ns, log_time_ns)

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
            raise DataFileError(
                self.path, f"not a readable MCAP recording ({err}); if it was cut short run `mvcap recover`"
            ) from err
        info = meta.get("mvcap", {})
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
    with open(dst_p, "wb") as out:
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
