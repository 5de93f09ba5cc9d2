"""The cluster's wire: every message between capture nodes and the fusion centre as versioned bytes.

Owns the message header (magic `MVCZ`, wire version, kind, the sender's session id, a per-kind sequence number
and the send time), the key expressions (`mvcap/<rig>/node/<node>/<channel>`), and the encoding of each kind:
frame batches (the capture node's own packed frames, `appliance.nodes.pack_frame`, which carry
`Blobs2D.to_bytes`), and the few-per-second JSON messages (hello, node events, commands, replies).
No pickle crosses a host. The layout is documented in docs/cluster-messages.md; a change of it bumps
`WIRE_VERSION`. NOT here: Zenoh sessions (`appliance.cluster.session`), what a node or the centre does with a
message (`appliance.cluster.node`, `appliance.cluster.centre`).
"""

from __future__ import annotations

import enum
import json
import struct
from dataclasses import asdict, dataclass
from typing import Any

from appliance.capture import CameraMetrics, CapturedFrame
from appliance.nodes import (
    ApplySettings,
    CameraConnected,
    CameraReport,
    DetectDropped,
    EncodeJpeg,
    FinalReport,
    FirstAttemptDone,
    NodeEvent,
    Reply,
    ReplyValue,
    SetMask,
    unpack_batch,
)
from drivers.base import CameraInfo, SettingRange
from mvcap.errors import MvcapError

MAGIC = b"MVCZ"
WIRE_VERSION = 1
# magic, version, kind, (pad), session id, sequence number, send time (sender's CLOCK_MONOTONIC ns)
HEADER = struct.Struct("<4sHBxQQq")
_JSON_LENGTH = struct.Struct("<I")


class Kind(enum.IntEnum):
    """What a message holds (the header's kind byte)."""

    FRAMES = 1  # node → centre: the detected frames of one frame set (or part of one)
    HELLO = 2  # node → centre: heartbeat, who the node is and which cameras it runs (JSON)
    EVENT = 3  # node → centre: camera connected, camera report, detection drops (JSON)
    COMMAND = 4  # centre → node: apply settings, encode a preview (JSON)
    REPLY = 5  # node → centre: the answer to a command (JSON, then the JPEG bytes if any)
    CENTRE = 6  # centre → nodes: the centre's heartbeat (JSON)


CHANNELS = {
    Kind.FRAMES: "blobs",
    Kind.HELLO: "hello",
    Kind.EVENT: "events",
    Kind.COMMAND: "commands",
    Kind.REPLY: "replies",
}


def node_key(rig: str, node: str, kind: Kind) -> str:
    """The key expression of `node`'s `kind` messages: mvcap/<rig>/node/<node>/<channel>."""
    return f"mvcap/{rig}/node/{node}/{CHANNELS[kind]}"


def all_nodes_key(rig: str, kind: Kind) -> str:
    return f"mvcap/{rig}/node/*/{CHANNELS[kind]}"


def centre_key(rig: str) -> str:
    return f"mvcap/{rig}/centre"


def liveliness_key(rig: str, node: str) -> str:
    return f"mvcap/{rig}/alive/{node}"


def node_of_key(key: str) -> str:
    """The node name of a key expression mvcap/<rig>/node/<node>/... (or alive/<node>)."""
    parts = key.split("/")
    return parts[3] if len(parts) > 3 else ""


class WireError(MvcapError, ValueError):
    """Bytes that are not a cluster message of this mvcap."""


class WireVersionError(WireError):
    """A message of another wire version: its sender runs another mvcap."""

    def __init__(self, version: int) -> None:
        self.version = version
        super().__init__(
            f"speaks cluster wire version {version}, this mvcap speaks version {WIRE_VERSION}: "
            "install the same mvcap version on the node and the centre"
        )


@dataclass(frozen=True)
class Header:
    kind: Kind
    session: int
    seq: int
    t_sent_ns: int
    version: int = WIRE_VERSION


def encode(header: Header, body: bytes) -> bytes:
    head = HEADER.pack(MAGIC, header.version, int(header.kind), header.session, header.seq, header.t_sent_ns)
    return head + body


def decode_header(data: bytes | memoryview) -> Header:
    """The header of one message; `WireVersionError` for another version, `WireError` for anything else."""
    if len(data) < HEADER.size:
        raise WireError(f"{len(data)} bytes, shorter than the {HEADER.size}-byte header")
    magic, version, kind, session, seq, t_sent = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise WireError(f"magic {bytes(magic)!r} is not {MAGIC!r}: not an mvcap cluster message")
    if version != WIRE_VERSION:
        raise WireVersionError(version)
    try:
        return Header(Kind(kind), session, seq, t_sent, version)
    except ValueError as err:
        raise WireError(f"unknown message kind {kind}") from err


def encode_json(header: Header, payload: dict[str, Any], tail: bytes = b"") -> bytes:
    text = json.dumps(payload, separators=(",", ":")).encode()
    return encode(header, _JSON_LENGTH.pack(len(text)) + text + tail)


def decode_json(data: bytes | memoryview) -> tuple[dict[str, Any], bytes]:
    """The JSON object and the raw tail after a header."""
    view = memoryview(data)
    (n,) = _JSON_LENGTH.unpack_from(view, HEADER.size)
    start = HEADER.size + _JSON_LENGTH.size
    try:
        payload = json.loads(bytes(view[start : start + n]))
    except ValueError as err:
        raise WireError(f"JSON body does not parse: {err}") from err
    if not isinstance(payload, dict):
        raise WireError("JSON body is not an object")
    return payload, bytes(view[start + n :])


# -- frames ---------------------------------------------------------------------------------------------------
def decode_frames(
    data: bytes | memoryview, camera_ids: tuple[int, ...], indices: tuple[int, ...] | None = None
) -> list[CapturedFrame]:
    """The frames of a FRAMES message; `camera_index` is the node's own index (into `camera_ids`), or the
    centre's (`indices[node's index]`) when `indices` is given."""
    try:
        return unpack_batch(data, camera_ids, HEADER.size, indices)
    except (struct.error, ValueError, IndexError) as err:
        raise WireError(f"frames do not decode: {err}") from err


# -- node events ----------------------------------------------------------------------------------------------
def event_payload(event: NodeEvent) -> dict[str, Any]:
    """A node event (not a `Reply`) as JSON-safe data."""
    return {"type": type(event).__name__, **asdict(event)}


def _metrics(d: dict[str, Any]) -> CameraMetrics:
    info = d.get("info")
    ranges = d.get("setting_ranges")
    return CameraMetrics(
        **{k: v for k, v in d.items() if k not in ("info", "setting_ranges")},
        info=None if info is None else CameraInfo(**{**info, "image_size": tuple(info["image_size"])}),
        setting_ranges=None if ranges is None else {k: SettingRange(**r) for k, r in ranges.items()},
    )


def _report(d: dict[str, Any]) -> CameraReport:
    return CameraReport(d["camera"], _metrics(d["metrics"]), d["settings"])


def event_from_payload(d: dict[str, Any]) -> NodeEvent:
    """The node event of `event_payload` output; `WireError` when it is none."""
    kind = d.get("type")
    try:
        match kind:
            case "CameraConnected":
                return CameraConnected(d["camera"], d["connected"], d["reconnects"])
            case "FirstAttemptDone":
                return FirstAttemptDone(d["camera"])
            case "CameraReport":
                return _report(d)
            case "FinalReport":
                return FinalReport(tuple(_report(r) for r in d["cameras"]))
            case "DetectDropped":
                return DetectDropped(d["frames"], d["busy_ns"])
    except (KeyError, TypeError) as err:
        raise WireError(f"node event {kind!r}: {err!r}") from err
    raise WireError(f"unknown node event {kind!r}")


# -- commands and replies ---------------------------------------------------------------------------------------
Command = ApplySettings | EncodeJpeg | SetMask


def command_payload(cmd: Command) -> dict[str, Any]:
    return {"type": type(cmd).__name__, **asdict(cmd)}


def command_from_payload(d: dict[str, Any]) -> Command:
    kind = d.get("type")
    try:
        if kind == "ApplySettings":
            return ApplySettings(int(d["req_id"]), int(d["camera"]), dict(d["settings"]))
        if kind == "EncodeJpeg":
            return EncodeJpeg(int(d["req_id"]), int(d["camera"]), int(d["quality"]))
        if kind == "SetMask":
            discs = tuple((float(x), float(y), float(r)) for x, y, r in d["discs"])
            return SetMask(int(d["req_id"]), int(d["camera"]), discs)
    except (KeyError, TypeError, ValueError) as err:
        raise WireError(f"command {kind!r}: {err!r}") from err
    raise WireError(f"unknown command {kind!r}")


def reply_message(header: Header, reply: Reply) -> bytes:
    value = reply.value
    payload: dict[str, Any] = {"req_id": reply.req_id, "error": reply.error}
    if isinstance(value, bytes):
        return encode_json(header, {**payload, "value": None, "bytes": True}, value)
    return encode_json(header, {**payload, "value": value, "bytes": False})


def reply_from_message(data: bytes | memoryview) -> Reply:
    payload, tail = decode_json(data)
    value: ReplyValue = tail if payload.get("bytes") else payload.get("value")
    return Reply(int(payload["req_id"]), value, payload.get("error"))
