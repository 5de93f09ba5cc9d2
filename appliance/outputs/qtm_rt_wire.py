"""The Qualisys real-time protocol's wire format (version 1.25, little-endian), as bytes and XML: no I/O.

Owns the packet framing (every packet: `<II` size including the 8-byte header, then type), the command,
error, XML, event, NoMoreData and discovery packets, the data packet (`<qII` timestamp µs, frame number,
component count; each component `<II` size including its header, then type) with the components mvcap serves
(3D, 3DNoLabels, 3DRes, 3DNoLabelsRes, 6D, 6DRes, 6DEuler, 6DEulerRes) and the `GetParameters` XML (General,
3D, 6D). `QtmFrame` is one fused frame as these components need it, built once per frame and shared by every
client. Layouts follow the public protocol document (docs.qualisys.com/qtm-rt-protocol) and what the official
client `qtm-rt` 3.1.0 parses (`qtm_rt/packet.py`). NOT here: sockets, commands, clients (`outputs.qtm_rt`).

Conventions mvcap chooses where QTM leaves them to the measurement:
- 3D = the tracker's labelled markers in label order, NaN for one not seen this frame (QTM's rule for labelled
  trajectories); 3DNoLabels = the acquired markers beyond the labels, with their tracker id.
- The timestamp is the frame's exposure instant in µs of the host's monotonic clock (mvcap's sensor time).
- 2D drop rate and out-of-sync rate (‰) are this frame's missing and late cameras per thousand.
- 6D rotation matrices are sent column by column; 6DEuler angles are degrees, rotations about X, then the
  new Y, then the new Z (QTM's default "Qualisys standard"). Bodies are listed in definition order, as
  The_6D lists them; one not tracked this frame has NaN position, rotation and residual.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import Any
from xml.sax.saxutils import escape

import numpy as np
from numpy.typing import NDArray

PROTOCOL_VERSION = "1.25"
DEFAULT_PORT = 22223
DISCOVERY_PORT = 22226

_HEADER = struct.Struct("<II")
_DATA_HEAD = struct.Struct("<qII")
_COMPONENT_3D_HEAD = struct.Struct("<Ihh")
_COMPONENT_6D_HEAD = struct.Struct("<ihh")
_DISCOVERY_PORT = struct.Struct(">H")
HEADER_SIZE = _HEADER.size


class PacketType(IntEnum):
    ERROR = 0
    COMMAND = 1
    XML = 2
    DATA = 3
    NO_MORE_DATA = 4
    C3D_FILE = 5
    EVENT = 6
    DISCOVER = 7
    QTM_FILE = 8


class Component(IntEnum):
    """The component types (qtm_rt.packet.QRTComponentType); mvcap serves the 3D and 6D ones."""

    C3D = 1
    C3D_NO_LABELS = 2
    C6D = 5
    C6D_EULER = 6
    C3D_RES = 9
    C3D_NO_LABELS_RES = 10
    C6D_RES = 11
    C6D_EULER_RES = 12


COMPONENT_NAMES: dict[str, Component] = {
    "3d": Component.C3D,
    "3dnolabels": Component.C3D_NO_LABELS,
    "3dres": Component.C3D_RES,
    "3dnolabelsres": Component.C3D_NO_LABELS_RES,
    "6d": Component.C6D,
    "6dres": Component.C6D_RES,
    "6deuler": Component.C6D_EULER,
    "6deulerres": Component.C6D_EULER_RES,
}


class Event(IntEnum):
    CONNECTED = 1
    CONNECTION_CLOSED = 2
    CAPTURE_STARTED = 3
    CAPTURE_STOPPED = 4
    CALIBRATION_STARTED = 6
    CALIBRATION_STOPPED = 7
    RT_FROM_FILE_STARTED = 8
    RT_FROM_FILE_STOPPED = 9
    WAITING_FOR_TRIGGER = 10
    CAMERA_SETTINGS_CHANGED = 11
    QTM_SHUTTING_DOWN = 12
    CAPTURE_SAVED = 13


# -- framing -----------------------------------------------------------------------------------------------
def packet(ptype: PacketType, payload: bytes) -> bytes:
    return _HEADER.pack(HEADER_SIZE + len(payload), int(ptype)) + payload


def text_packet(ptype: PacketType, text: str) -> bytes:
    """A command response, error or XML packet: the text, NUL-terminated."""
    return packet(ptype, text.encode("utf-8") + b"\0")


def event_packet(event: Event) -> bytes:
    return packet(PacketType.EVENT, bytes([int(event)]))


def no_more_data_packet() -> bytes:
    return packet(PacketType.NO_MORE_DATA, b"")


def split_packets(buffer: bytearray, max_size: int) -> list[tuple[int, bytes]]:
    """Take every complete packet off the front of `buffer`: (type, payload). A size below the header or
    above `max_size` raises ValueError (the stream cannot be resynchronised)."""
    out = []
    while len(buffer) >= HEADER_SIZE:
        size, ptype = _HEADER.unpack_from(buffer, 0)
        if size < HEADER_SIZE or size > max_size:
            raise ValueError(f"packet size {size} outside {HEADER_SIZE}..{max_size}")
        if len(buffer) < size:
            break
        out.append((int(ptype), bytes(buffer[HEADER_SIZE:size])))
        del buffer[:size]
    return out


def discovery_reply_port(datagram: bytes) -> int | None:
    """The reply port of a discovery request (`<II` size 10, type 7, then `>H` port), else None."""
    if len(datagram) < HEADER_SIZE + _DISCOVERY_PORT.size:
        return None
    size, ptype = _HEADER.unpack_from(datagram, 0)
    if ptype != PacketType.DISCOVER or size != HEADER_SIZE + _DISCOVERY_PORT.size:
        return None
    return int(_DISCOVERY_PORT.unpack_from(datagram, HEADER_SIZE)[0])


def discovery_reply(info: str, base_port: int) -> bytes:
    """The discovery answer: the server's description, NUL-terminated, then its base (command) port big-endian."""
    return packet(PacketType.DISCOVER, info.encode("utf-8") + b"\0" + _DISCOVERY_PORT.pack(base_port))


# -- frames ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RigidBodyPose:
    """One rigid body this frame: position (mm), world-from-body rotation (3, 3), residual (mm); NaN = not
    tracked (`outputs.qtm_rt.body_pose` makes one from `mvcap.messages.RigidBodyPose`)."""

    name: str
    position_mm: tuple[float, float, float]
    rotation: NDArray[np.float64]
    residual_mm: float


@dataclass(frozen=True)
class QtmFrame:
    """One fused frame as the components need it (built once, shared by every client).

    `labelled_mm` (L, 3) float32, NaN = not seen; `labelled_residual_mm` (L,); `unlabelled_mm` (M, 3) with
    `unlabelled_ids` (M,) and `unlabelled_residual_mm` (M,).
    """

    frame_number: int
    timestamp_us: int
    labels: tuple[str, ...]
    labelled_mm: NDArray[np.float32]
    labelled_residual_mm: NDArray[np.float32]
    unlabelled_mm: NDArray[np.float32]
    unlabelled_ids: NDArray[np.int32]
    unlabelled_residual_mm: NDArray[np.float32]
    drop_rate: int
    out_of_sync_rate: int
    bodies: tuple[RigidBodyPose, ...] = ()


def _per_mille(count: int, total: int) -> int:
    return min(1000, round(1000 * count / total)) if total > 0 else 0


def qtm_frame(
    frame_index: int,
    t_exposure_ns: int,
    labels: Sequence[str],
    ids: NDArray[np.int64],
    p_mm: NDArray[np.float32],
    residual_mm: NDArray[np.float32],
    stats: Mapping[str, Any],
    bodies: Sequence[RigidBodyPose] = (),
) -> QtmFrame:
    """A `QtmFrame` from a fused frame's rows: `p_mm` (n, 3) with NaN rows not acquired (already rounded as
    the WebSocket sends them), `residual_mm` (n,). Rows below `len(labels)` are the labelled markers."""
    p_mm = np.asarray(p_mm, dtype=np.float32)
    residual_mm = np.asarray(residual_mm, dtype=np.float32)
    n_lab = min(len(labels), p_mm.shape[0])
    # (n,), with ndarray methods in one pass: this runs on the pipeline thread for every frame
    finite = np.asarray(np.isfinite(p_mm).all(axis=1))
    lab_res = np.where(finite[:n_lab], residual_mm[:n_lab], np.float32(-1.0))
    labelled = p_mm[:n_lab]
    if n_lab < len(labels):  # labels beyond the rows: not seen
        pad = len(labels) - n_lab
        labelled = np.concatenate([labelled, np.full((pad, 3), np.nan, dtype=np.float32)])
        lab_res = np.concatenate([lab_res, np.full(pad, -1.0, dtype=np.float32)])
    seen = np.flatnonzero(finite[n_lab:]) + n_lab
    cameras = int(stats.get("cameras", 0))
    return QtmFrame(
        frame_number=frame_index & 0xFFFFFFFF,
        timestamp_us=t_exposure_ns // 1000,
        labels=tuple(labels),
        labelled_mm=labelled,
        labelled_residual_mm=lab_res.astype(np.float32, copy=False),
        unlabelled_mm=p_mm[seen],
        unlabelled_ids=np.asarray(ids)[seen].astype(np.int32),
        unlabelled_residual_mm=residual_mm[seen],
        drop_rate=_per_mille(len(stats.get("missing", ())), cameras),
        out_of_sync_rate=_per_mille(len(stats.get("late", ())), cameras),
        bodies=tuple(bodies),
    )


def _component(ctype: Component, body: bytes) -> bytes:
    return _HEADER.pack(HEADER_SIZE + len(body), int(ctype)) + body


def _rates_3d(f: QtmFrame, count: int) -> bytes:
    return _COMPONENT_3D_HEAD.pack(count, f.drop_rate, f.out_of_sync_rate)


def _body_rows(f: QtmFrame, euler: bool, residual: bool) -> bytes:
    rows = []
    for b in f.bodies:
        values = list(b.position_mm)
        if euler:
            values += euler_xyz_deg(b.rotation)
        else:
            values += np.asarray(b.rotation, dtype=np.float64).ravel(order="F").tolist()
        if residual:
            values.append(b.residual_mm)
        rows.append(struct.pack(f"<{len(values)}f", *values))
    return b"".join(rows)


def encode_component(f: QtmFrame, ctype: Component) -> bytes:
    """One component of frame `f`, with its `<II` header."""
    if ctype in (Component.C3D, Component.C3D_RES):
        pts = f.labelled_mm
        if ctype == Component.C3D_RES:
            pts = np.column_stack([pts, f.labelled_residual_mm]).astype(np.float32)
        return _component(ctype, _rates_3d(f, len(f.labels)) + np.ascontiguousarray(pts, "<f4").tobytes())
    if ctype in (Component.C3D_NO_LABELS, Component.C3D_NO_LABELS_RES):
        m = f.unlabelled_mm.shape[0]
        fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("id", "<i4")]
        if ctype == Component.C3D_NO_LABELS_RES:
            fields.append(("residual", "<f4"))
        rows = np.zeros(m, dtype=np.dtype(fields))
        rows["x"], rows["y"], rows["z"] = f.unlabelled_mm.T if m else ([], [], [])
        rows["id"] = f.unlabelled_ids
        if ctype == Component.C3D_NO_LABELS_RES:
            rows["residual"] = f.unlabelled_residual_mm
        return _component(ctype, _rates_3d(f, m) + rows.tobytes())
    euler = ctype in (Component.C6D_EULER, Component.C6D_EULER_RES)
    residual = ctype in (Component.C6D_RES, Component.C6D_EULER_RES)
    head = _COMPONENT_6D_HEAD.pack(len(f.bodies), f.drop_rate, f.out_of_sync_rate)
    return _component(ctype, head + _body_rows(f, euler, residual))


def data_packet(
    f: QtmFrame, components: Sequence[Component], cache: dict[Component, bytes] | None = None
) -> bytes:
    """The data packet of `f` with `components` in the order asked; `cache` shares encoded components
    between clients asking for the same ones."""
    parts = []
    for c in components:
        enc = None if cache is None else cache.get(c)
        if enc is None:
            enc = encode_component(f, c)
            if cache is not None:
                cache[c] = enc
        parts.append(enc)
    return packet(
        PacketType.DATA, _DATA_HEAD.pack(f.timestamp_us, f.frame_number, len(parts)) + b"".join(parts)
    )


def euler_xyz_deg(rotation: NDArray[np.float64]) -> list[float]:
    """Angles (degrees) about X, then the rotated Y, then the rotated Z with R = Rx(a1) Ry(a2) Rz(a3)."""
    r = np.asarray(rotation, dtype=np.float64)
    a2 = math.asin(max(-1.0, min(1.0, float(r[0, 2]))))
    if abs(r[0, 2]) < 1.0 - 1e-9:
        a1 = math.atan2(-float(r[1, 2]), float(r[2, 2]))
        a3 = math.atan2(-float(r[0, 1]), float(r[0, 0]))
    else:  # gimbal lock: the first and third axes line up; put it all in the first angle
        a1 = math.atan2(float(r[2, 1]), float(r[1, 1]))
        a3 = 0.0
    return [math.degrees(a1), math.degrees(a2), math.degrees(a3)]


# -- parameters (GetParameters) ----------------------------------------------------------------------------
@dataclass(frozen=True)
class CameraInfo:
    """A camera as General/Camera describes it: id (1-based in QTM), serial, pose (centre mm, world-from-camera
    rotation) and image size."""

    id: int
    serial: str
    center_mm: tuple[float, float, float]
    rotation: NDArray[np.float64]
    image_size: tuple[int, int]


@dataclass(frozen=True)
class RigidBodyDef:
    """A rigid body as The_6D describes it: name, colour (r, g, b 0-255) and its points (mm, body frame)."""

    name: str
    color: tuple[int, int, int]
    points_mm: tuple[tuple[float, float, float], ...]
    point_names: tuple[str, ...] = ()


@dataclass(frozen=True)
class MeasurementInfo:
    """What the parameters describe: rate, cameras, labels and rigid bodies."""

    frequency_hz: float
    cameras: tuple[CameraInfo, ...]
    labels: tuple[str, ...]
    bodies: tuple[RigidBodyDef, ...] = ()
    up_axis: str = "+Z"
    calibration_time: str = ""


def _el(tag: str, value: object) -> str:
    return f"<{tag}>{escape(str(value))}</{tag}>"


def _general_xml(info: MeasurementInfo) -> str:
    cams = []
    for c in info.cameras:
        rot = "".join(
            _el(f"Rot_{i + 1}_{j + 1}", f"{c.rotation[i, j]:.9g}") for i in range(3) for j in range(3)
        )
        x, y, z = c.center_mm
        w, h = c.image_size
        cams.append(
            "<Camera>"
            + _el("ID", c.id)
            + _el("Model", "mvcap")
            + _el("Underwater", "False")
            + _el("Supports_HW_Sync", "False")
            + _el("Serial", c.serial)
            + _el("Mode", "Marker")
            + _el("Video_Frequency", f"{info.frequency_hz:g}")
            + "<Position>"
            + _el("X", f"{x:.6g}")
            + _el("Y", f"{y:.6g}")
            + _el("Z", f"{z:.6g}")
            + rot
            + "</Position>"
            + f"<Marker_Res>{_el('Width', w * 64)}{_el('Height', h * 64)}</Marker_Res>"
            + f"<Video_Res>{_el('Width', w)}{_el('Height', h)}</Video_Res>"
            + "</Camera>"
        )
    return (
        "<General>"
        + _el("Frequency", f"{info.frequency_hz:g}")
        + _el("Capture_Time", "0")
        + _el("Start_On_External_Trigger", "False")
        + _el("Start_On_Trigger_NO", "False")
        + _el("Start_On_Trigger_NC", "False")
        + _el("Start_On_Trigger_Software", "False")
        + "".join(cams)
        + "</General>"
    )


def label_rgb(i: int) -> tuple[int, int, int]:
    """A distinct colour (r, g, b 0-255) for the i-th label or body (golden-ratio hues)."""
    hue = (i * 0.618034) % 1.0
    r, g, b = (int(255 * (0.5 + 0.5 * math.cos(2 * math.pi * (hue + k / 3)))) for k in range(3))
    return r, g, b


def _label_color(i: int) -> int:
    """`label_rgb` packed as QTM's RGBColor integer (0xBBGGRR)."""
    r, g, b = label_rgb(i)
    return r | g << 8 | b << 16


def _the_3d_xml(info: MeasurementInfo) -> str:
    labels = "".join(
        "<Label>"
        + _el("Name", name)
        + _el("RGBColor", _label_color(i))
        + _el("Trajectory_Type", "Measured")
        + "</Label>"
        for i, name in enumerate(info.labels)
    )
    return (
        "<The_3D>"
        + _el("AxisUpwards", info.up_axis)
        + _el("CalibrationTime", info.calibration_time)
        + _el("Labels", len(info.labels))
        + labels
        + "<Bones></Bones>"
        + "</The_3D>"
    )


def _body_xml(b: RigidBodyDef) -> str:
    points = "".join(
        f'<Point X="{x:.6g}" Y="{y:.6g}" Z="{z:.6g}" Virtual="0" PhysicalId="{i + 1}" '
        f'Name="{escape(b.point_names[i] if i < len(b.point_names) else f"{b.name}_{i + 1}", {chr(34): "&quot;"})}"/>'
        for i, (x, y, z) in enumerate(b.points_mm)
    )
    r, g, bl = b.color
    return (
        "<Body>"
        + _el("Name", b.name)
        + _el("Enabled", "true")
        + f'<Color R="{r}" G="{g}" B="{bl}"/>'
        + _el("MaximumResidual", "10")
        + _el("MinimumMarkersInBody", "3")
        + _el("BoneLengthTolerance", "5")
        + '<Filter Preset="No filter"/>'
        + f"<Points>{points}</Points>"
        + '<Data_origin X="0" Y="0" Z="0" Relative_body="0">0</Data_origin>'
        + '<Data_orientation R11="1" R12="0" R13="0" R21="0" R22="1" R23="0" R31="0" R32="0" R33="1"'
        + ' Relative_body="0">0</Data_orientation>'
        + "</Body>"
    )


def _the_6d_xml(info: MeasurementInfo) -> str:
    euler = "<Euler>" + _el("First", "X") + _el("Second", "Y") + _el("Third", "Z") + "</Euler>"
    return "<The_6D>" + "".join(_body_xml(b) for b in info.bodies) + euler + "</The_6D>"


PARAMETER_SECTIONS = ("general", "3d", "6d")


def parameters_xml(info: MeasurementInfo, sections: Sequence[str], version: str = PROTOCOL_VERSION) -> str:
    """The `GetParameters` answer for `sections` (any of general, 3d, 6d; "all" = every one mvcap has), its
    root element named for the client's protocol `version` as QTM names it (`QTM_Parameters_Ver_1.25`)."""
    wanted = set(PARAMETER_SECTIONS) if "all" in sections else set(sections)
    body = ""
    if "general" in wanted:
        body += _general_xml(info)
    if "3d" in wanted:
        body += _the_3d_xml(info)
    if "6d" in wanted:
        body += _the_6d_xml(info)
    root = f"QTM_Parameters_Ver_{version}"
    return f'<?xml version="1.0" encoding="UTF-8"?>\n<{root}>{body}</{root}>'
