"""OSC output: one OSC 1.0 bundle per fused frame over UDP, for show-control and audio tools (TouchDesigner, Max,
Ableton via Max for Live, Unreal's OSC plugin, SuperCollider).

Owns `OscOutput` (thread `osc`: a bounded drop-oldest bus subscription, a non-blocking UDP socket) and the
encoder (`frame_bundle`, plain OSC 1.0: big-endian, 4-byte padding). A bundle's timetag is the frame's sensor
time (its exposure instant) on the NTP clock OSC uses: the monotonic sensor time plus the offset between the
host's wall clock and its monotonic clock, taken when the output starts. Each bundle holds, in this order:
- `/mvcap/frame` int32 frame index, int32 marker count, int64 sensor time (ns, monotonic);
- `/mvcap/marker/<label or id>` float32 x y z (mm, world frame), one per acquired marker (the WebSocket's
  markers: same labels, same positions);
- `/mvcap/body/<name>` float32 x y z (mm) qx qy qz qw (world-from-body, scalar last), one per rigid body
  tracked this frame (measured or predicted; a lost one is left out).
Characters OSC reserves in an address (space # * , / ? [ ] { }) become `_` in a label. A frame whose bundle
would exceed `MAX_DATAGRAM_BYTES` is split into several bundles with the same timetag.
NOT here: choosing the output (`appliance.outputs.build_outputs`), the target setting (`config.OscConfig`).
"""

from __future__ import annotations

import logging
import socket
import struct
import threading
import time
from collections.abc import Callable, Sequence

import numpy as np

from appliance.bus import Subscription
from appliance.config import OscConfig
from appliance.pipeline import LiveFrame, MarkerJson
from mvcap.messages import BodyStatus, RigidBodyPose

log = logging.getLogger(__name__)

MAX_DATAGRAM_BYTES = 60_000
NTP_UNIX_OFFSET_S = 2_208_988_800  # 1900-01-01 to 1970-01-01
_RESERVED = str.maketrans({c: "_" for c in " #*,/?[]{}"})


def _pad(b: bytes) -> bytes:
    return b + b"\0" * (4 - len(b) % 4)  # OSC strings: NUL-terminated, padded to 4 (always at least one NUL)


def osc_message(address: str, types: str, *args: float | int) -> bytes:
    """One OSC message: `types` is the type tag string without the comma (`f` float32, `i` int32, `h` int64)."""
    fmt = ">" + types.replace("h", "q")
    return _pad(address.encode()) + _pad(("," + types).encode()) + struct.pack(fmt, *args)


def ntp_timetag(epoch_ns: int) -> int:
    """An OSC timetag (NTP 64-bit fixed point: seconds since 1900, 2⁻³² fractions) from Unix-epoch ns."""
    seconds, rem_ns = divmod(epoch_ns, 1_000_000_000)
    return (seconds + NTP_UNIX_OFFSET_S) << 32 | (rem_ns << 32) // 1_000_000_000


def address_part(name: str) -> str:
    return name.translate(_RESERVED) or "_"


def _bundles(timetag: int, elements: Sequence[bytes]) -> list[bytes]:
    head = b"#bundle\0" + struct.pack(">Q", timetag)
    out, current = [], [head]
    size = len(head)
    for e in elements:
        item = struct.pack(">i", len(e)) + e
        if size + len(item) > MAX_DATAGRAM_BYTES and len(current) > 1:
            out.append(b"".join(current))
            current, size = [head], len(head)
        current.append(item)
        size += len(item)
    out.append(b"".join(current))
    return out


def frame_bundle(
    frame_index: int,
    t_sensor_ns: int,
    epoch_offset_ns: int,
    markers: Sequence[MarkerJson],
    bodies: Sequence[RigidBodyPose] = (),
) -> list[bytes]:
    """The bundle(s) of one frame; `epoch_offset_ns` turns the monotonic sensor time into Unix-epoch time. A
    body that is lost this frame is left out."""
    elements = [osc_message("/mvcap/frame", "iih", frame_index & 0x7FFFFFFF, len(markers), t_sensor_ns)]
    for m in markers:
        x, y, z = m["p"]
        elements.append(osc_message(f"/mvcap/marker/{address_part(m['label'])}", "fff", x, y, z))
    for b in bodies:
        if b.status == BodyStatus.LOST or not np.all(np.isfinite(b.p_mm)):
            continue
        pose = [float(v) for v in (*b.p_mm, *b.q_xyzw)]
        elements.append(osc_message(f"/mvcap/body/{address_part(b.name)}", "fffffff", *pose))
    return _bundles(ntp_timetag(t_sensor_ns + epoch_offset_ns), elements)


class OscOutput:
    """Sends every fused frame to `config.target` as OSC; counts what it sent and what it dropped."""

    def __init__(self, config: OscConfig, subscribe: Callable[[int], Subscription[LiveFrame]]) -> None:
        self._config = config
        self._subscribe = subscribe
        self._sub: Subscription[LiveFrame] | None = None
        self._thread: threading.Thread | None = None
        self._sock: socket.socket | None = None
        self.sent_bundles = 0
        self.send_errors = 0

    @property
    def dropped(self) -> int:
        """Frames dropped: the queue's oldest when the thread fell behind, plus sends the socket refused."""
        return (self._sub.dropped if self._sub is not None else 0) + self.send_errors

    def start(self) -> None:
        host, port = self._config.address()
        info = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)[0]
        sock = socket.socket(info[0], socket.SOCK_DGRAM)
        sock.setblocking(False)
        sock.connect(info[4])
        self._sock = sock
        self._sub = self._subscribe(self._config.queue_size)
        self._thread = threading.Thread(target=self._run, name="osc", daemon=True)
        self._thread.start()
        log.info("osc: sending one bundle per frame to %s", self._config.target)

    def close(self) -> None:
        if self._sub is not None:
            self._sub.close()
        if self._thread is not None:
            self._thread.join(2.0)
        if self._sock is not None:
            self._sock.close()

    def _run(self) -> None:
        sub, sock = self._sub, self._sock
        assert sub is not None and sock is not None
        offset_ns = time.time_ns() - time.monotonic_ns()
        failing = False
        while not sub.closed:
            live = sub.get_blocking(0.5)
            if live is None:
                continue
            t_ns = int(live.timestamps_ns.get("exposure", 0))
            for data in frame_bundle(live.frame_index, t_ns, offset_ns, live.markers(), live.bodies):
                try:
                    sock.send(data)
                    self.sent_bundles += 1
                    if failing:
                        log.info("osc: sending to %s again", self._config.target)
                        failing = False
                except OSError as err:  # buffer full, or nobody listening (ICMP port unreachable)
                    self.send_errors += 1
                    if not failing:
                        log.warning("osc: cannot send to %s (%s); dropping frames", self._config.target, err)
                        failing = True
