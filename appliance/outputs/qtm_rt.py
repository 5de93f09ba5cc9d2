"""The Qualisys real-time protocol server (QTM RT 1.25): every QTM client (the `qtm-rt` Python SDK, the Unity,
Unreal and MotionBuilder plugins, mocap4ros2_qualisys, libmotioncapture) reads mvcap as if it were QTM.

Owns `QtmRtServer`: one thread (`qtm-rt`) running an asyncio loop with the TCP command server and the UDP
discovery responder; the frames are written from the pipeline thread. Commands (case-insensitive): Version,
QTMVersion, ByteOrder, GetState, GetParameters (General, 3D, 6D), GetCurrentFrame, StreamFrames (AllFrames,
Frequency:n, FrequencyDivisor:n, UDP[:address]:port; Stop), TakeControl / ReleaseControl (the `[server] token`
is the password), New / Close (start / stop capture), Start / Stop (start / stop a take), Save (a take is saved
when it stops), Quit. State changes (capture, takes — also those started over REST) go to every client as
events.

Frames are written in the bus's fan-out step (`LiveService.listen`, held only while a client streams), on the
pipeline thread, just before the WebSocket clients' queues are filled: no thread has to be woken for them, so a
QTM client gets a frame no later than a WebSocket client. Each frame is packed once (the 3DRes residuals only
when a client asks for them) and its components shared by every client; the writes are non-blocking
(TCP_NODELAY): bytes the kernel does not take wait in the client's own buffer, which the loop drains, and a
client whose buffer is full loses frames (counted), so no client slows the pipeline or the others. Every write
to a client (replies, events, frames) goes through its one `_Writer`, so packets never interleave. Blocking
calls into the take and capture services run on the loop's executor. NOT here: the bytes and the XML
(`outputs.qtm_rt_wire`), what a take is (`take_service`).
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import logging
import math
import socket
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import cast

import numpy as np

from appliance.capture_service import CaptureService
from appliance.config import QtmRtConfig
from appliance.outputs import qtm_rt_wire as wire
from appliance.pipeline import LiveFrame
from appliance.residuals import marker_residual_mm
from appliance.take_service import TakeService
from appliance.tracking_setup import TrackingSetup
from fusion.rigid import RigidBodyDefinition, matrix_from_quat
from mvcap import __version__
from mvcap.errors import MvcapError
from mvcap.geometry import Rig
from mvcap.messages import BodyStatus, RigidBodyPose

log = logging.getLogger(__name__)

_MAX_COMMAND_BYTES = 1 << 20
_POLL_S = 0.1  # how often capture and take state are checked for events
_CPU_WINDOW = 4096  # frames whose packing and writing CPU time is kept (`QtmRtServer.pack_write_cpu_ns`)
_RESIDUAL_COMPONENTS = frozenset({wire.Component.C3D_RES, wire.Component.C3D_NO_LABELS_RES})
_ALL_COMPONENTS = tuple(wire.COMPONENT_NAMES.values())


class _CommandError(Exception):
    """Answered to the client as an error packet."""


@dataclass
class _Stream:
    components: tuple[wire.Component, ...]
    divisor: int = 1
    frequency_hz: float | None = None
    udp: tuple[str, int] | None = None
    count: int = 0
    next_due_ns: int = 0

    def wants(self, frame_number: int, t_ns: int) -> bool:
        """Whether this frame goes out at the stream's rate: every frame, every n-th frame number (so clients
        with the same divisor get the same frames), or about `frequency_hz` by sensor time."""
        self.count += 1
        if self.frequency_hz is not None:
            if t_ns < self.next_due_ns:
                return False
            period = int(1e9 / self.frequency_hz)
            self.next_due_ns = max(self.next_due_ns + period, t_ns - period // 2)
            return True
        return frame_number % self.divisor == 0


@dataclass
class ClientStats:
    """One connection's counters (also kept after it closes, in `QtmRtServer.closed_clients`)."""

    client_id: int
    peer: str
    sent: int = 0
    dropped: int = 0
    commands: int = 0


class _Writer:
    """Every write to one TCP client, from the loop thread (replies, events) and the pipeline thread (frames).

    Owns a duplicate of the connection's socket, non-blocking with TCP_NODELAY and a kernel send buffer of
    `limit_bytes` (asyncio's transport only reads). A write goes straight to the kernel; what the kernel does
    not take waits in `pending`, in order, and the loop sends it when the socket is writable. A droppable write
    (a frame) that would take `pending` beyond `limit_bytes` is refused instead; a packet is never cut.
    """

    def __init__(self, sock: socket.socket, loop: asyncio.AbstractEventLoop, limit_bytes: int) -> None:
        self._sock = sock.dup()
        self._sock.setblocking(False)
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        # the kernel's share of a slow reader's backlog is bounded too (autotuning would let it grow to MBs)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, limit_bytes)
        self._loop = loop
        self._limit = limit_bytes
        self._lock = threading.Lock()
        self._pending = bytearray()
        self._watching = False  # the loop waits for the socket to be writable
        self._closed = False

    def write(self, data: bytes, *, droppable: bool = False) -> bool:
        """Send `data` (or queue what the kernel does not take); False if refused (full, or closed)."""
        with self._lock:
            if self._closed:
                return False
            if self._pending:
                if droppable and len(self._pending) + len(data) > self._limit:
                    return False
                self._pending += data
                return True
            try:
                n = self._sock.send(data)
            except BlockingIOError:
                n = 0
            except OSError:  # the peer went away: the reading side sees it and closes the client
                return False
            if n < len(data):
                self._pending += memoryview(data)[n:]
                if not self._watching:
                    self._watching = True
                    self._loop.call_soon_threadsafe(self._watch)
            return True

    def _watch(self) -> None:
        with self._lock:
            if not self._closed:
                self._loop.add_writer(self._sock.fileno(), self._drain)

    def _drain(self) -> None:
        with self._lock:
            if self._closed:
                return
            try:
                n = self._sock.send(self._pending)
            except BlockingIOError:
                return
            except OSError:
                n = len(self._pending)
            del self._pending[:n]
            if not self._pending:
                self._loop.remove_writer(self._sock.fileno())
                self._watching = False

    def close(self) -> None:
        """Send what the kernel takes of `pending` now, then close (loop thread)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            if self._watching:
                self._loop.remove_writer(self._sock.fileno())
            with contextlib.suppress(OSError):
                self._sock.send(self._pending)
            self._sock.close()


@dataclass
class _Client:
    server: QtmRtServer
    transport: asyncio.Transport
    writer: _Writer
    stats: ClientStats
    version: str = wire.PROTOCOL_VERSION
    stream: _Stream | None = None
    buffer: bytearray = field(default_factory=bytearray)

    def send(self, data: bytes) -> None:
        self.writer.write(data)

    def close(self) -> None:
        self.writer.close()
        self.transport.close()


class _Protocol(asyncio.Protocol):
    def __init__(self, server: QtmRtServer) -> None:
        self._server = server
        self._client: _Client | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self._client = self._server._connected(transport)

    def data_received(self, data: bytes) -> None:
        client = self._client
        if client is None:
            return
        client.buffer += data
        try:
            packets = wire.split_packets(client.buffer, _MAX_COMMAND_BYTES)
        except ValueError as err:
            log.warning("qtm-rt client %s: %s; closing", client.stats.peer, err)
            client.close()
            return
        for ptype, payload in packets:
            self._server._on_packet(client, ptype, payload)

    def connection_lost(self, exc: Exception | None) -> None:
        if self._client is not None:
            self._server._disconnected(self._client)
            self._client = None


class _Discovery(asyncio.DatagramProtocol):
    def __init__(self, server: QtmRtServer) -> None:
        self._server = server
        self.transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = cast(
            asyncio.DatagramTransport, transport
        )  # CPython's is not a DatagramTransport subclass

    def datagram_received(self, data: bytes, addr: tuple[str | int, ...]) -> None:
        reply_port = wire.discovery_reply_port(data)
        host = str(addr[0])
        if reply_port is None or self.transport is None or not self._server._answers_discovery(host):
            return
        self.transport.sendto(
            wire.discovery_reply(self._server.description, self._server.port), (host, reply_port)
        )


class QtmRtServer:
    """The QTM RT server of one appliance; `start()` binds (raising `OSError` if a port is taken), `close()`
    stops it. `port` is the bound TCP port (the config's, or the one picked for 0)."""

    def __init__(
        self,
        config: QtmRtConfig,
        host: str,
        *,
        listen: Callable[[Callable[[LiveFrame], None]], Callable[[], None]],
        latest: Callable[[], LiveFrame | None],
        info: Callable[[], wire.MeasurementInfo],
        rig: Callable[[], Rig],
        capture: CaptureService,
        takes: TakeService,
        token: str | None,
    ) -> None:
        self._config = config
        self._host = config.host or host
        self._latest = latest
        self._info = info
        self._rig = rig
        self._capture = capture
        self._takes = takes
        self._token = token
        self.port = config.port
        self.description = f"mvcap {__version__} (QTM RT {wire.PROTOCOL_VERSION})"
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._start_error: BaseException | None = None
        self._stop: asyncio.Event | None = None
        self._clients: dict[int, _Client] = {}
        self._next_id = 1
        self._master: int | None = None
        self._listen = listen
        self._unlisten: Callable[[], None] | None = None
        self._streaming: tuple[_Client, ...] = ()  # read by the pipeline thread; replaced, never changed
        self._udp: socket.socket | None = None
        self._last_take: str | None = None
        self._control_busy = 0
        self._seen = (False, False)  # (capture running, take recording) as last announced
        self.closed_clients: deque[ClientStats] = deque(maxlen=100)  # the last connections' counters
        self.frames_encoded = 0
        self.pack_write_cpu_ns: deque[int] = deque(maxlen=_CPU_WINDOW)  # per frame, on the pipeline thread
        self._failed = False

    # -- lifecycle ---------------------------------------------------------------------------------------
    def start(self, timeout_s: float = 5.0) -> None:
        self._thread = threading.Thread(target=self._run, name="qtm-rt", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s):
            raise TimeoutError(f"qtm-rt: the server did not start within {timeout_s:.0f} s")
        if self._start_error is not None:
            raise self._start_error

    def close(self) -> None:
        loop, stop = self._loop, self._stop
        if loop is not None and stop is not None and not loop.is_closed():
            loop.call_soon_threadsafe(stop.set)
        if self._thread is not None:
            self._thread.join(5.0)

    def clients(self) -> tuple[ClientStats, ...]:
        return tuple(c.stats for c in self._clients.values())

    def _run(self) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            loop.run_until_complete(self._main())
        except BaseException as err:  # reported to start(); after start the loop only ends on close()
            if not self._ready.is_set():
                self._start_error = err
                self._ready.set()
            else:
                log.exception("qtm-rt server stopped")
        finally:
            loop.close()

    async def _main(self) -> None:
        loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        server = await loop.create_server(lambda: _Protocol(self), self._host, self._config.port)
        self.port = int(server.sockets[0].getsockname()[1])
        discovery = None
        if self._config.discovery:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
            try:
                sock.bind(("0.0.0.0", self._config.discovery_port))  # broadcasts reach only a wildcard bind
            except OSError:
                sock.close()
                server.close()
                raise
            discovery, _ = await loop.create_datagram_endpoint(lambda: _Discovery(self), sock=sock)
        self._udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # the UDP stream (pipeline thread)
        self._udp.setblocking(False)
        log.info("qtm-rt: QTM RT %s server on %s:%d", wire.PROTOCOL_VERSION, self._host, self.port)
        self._ready.set()
        tasks = [asyncio.create_task(self._watch(), name="qtm-rt-events")]
        try:
            await self._stop.wait()
        finally:
            for t in tasks:
                t.cancel()
            self._stop_listening()
            for c in list(self._clients.values()):
                c.send(wire.event_packet(wire.Event.QTM_SHUTTING_DOWN))
                c.close()
            server.close()
            if discovery is not None:
                discovery.close()
            self._udp.close()
            await asyncio.sleep(0)

    # -- connections -------------------------------------------------------------------------------------
    def _connected(self, transport: asyncio.Transport) -> _Client | None:
        peer = transport.get_extra_info("peername")
        name = f"{peer[0]}:{peer[1]}" if isinstance(peer, tuple) else str(peer)
        if len(self._clients) >= self._config.max_clients:
            transport.write(wire.text_packet(wire.PacketType.ERROR, "Connection refused: too many clients"))
            transport.close()
            return None
        sock = transport.get_extra_info("socket")
        writer = _Writer(sock, asyncio.get_running_loop(), self._config.send_buffer_bytes)
        client = _Client(self, transport, writer, ClientStats(self._next_id, name))
        self._next_id += 1
        self._clients[client.stats.client_id] = client
        client.send(wire.text_packet(wire.PacketType.COMMAND, "QTM RT Interface connected"))
        log.info("qtm-rt: client %d connected from %s", client.stats.client_id, name)
        return client

    def _disconnected(self, client: _Client) -> None:
        self._clients.pop(client.stats.client_id, None)
        client.writer.close()
        if client.stream is not None:
            self._log_stream_end(client)
        if self._master == client.stats.client_id:
            self._master = None
        self.closed_clients.append(client.stats)
        self._update_subscription()
        log.info("qtm-rt: client %d disconnected", client.stats.client_id)

    def _answers_discovery(self, host: str) -> bool:
        from appliance.config import is_loopback_host

        return not is_loopback_host(self._host) or is_loopback_host(host)

    # -- streaming ---------------------------------------------------------------------------------------
    def _update_subscription(self) -> None:
        """Listen to the bus while a client streams; `_streaming` is what the pipeline thread writes to."""
        self._streaming = tuple(c for c in self._clients.values() if c.stream is not None)
        if self._streaming and self._unlisten is None:
            self._unlisten = self._listen(self._on_frame)
        elif not self._streaming:
            self._stop_listening()

    def _stop_listening(self) -> None:
        self._streaming = ()
        unlisten, self._unlisten = self._unlisten, None
        if unlisten is not None:
            unlisten()

    def _on_frame(self, live: LiveFrame) -> None:
        """On the pipeline thread, in the bus's fan-out: pack the frame once and write it to every streaming
        client, never blocking (a full client loses it, counted)."""
        clients = self._streaming
        if not clients:
            return
        t0_ns = time.thread_time_ns()
        try:
            self._write_frame(live, clients)
        except Exception:  # the pipeline thread must go on: said once, then counted as not sent
            if not self._failed:
                self._failed = True
                log.exception("qtm-rt: packing frame %d failed", live.frame_index)
            return
        self.pack_write_cpu_ns.append(time.thread_time_ns() - t0_ns)

    def _write_frame(self, live: LiveFrame, clients: tuple[_Client, ...]) -> None:
        frame: wire.QtmFrame | None = None
        cache: dict[wire.Component, bytes] = {}
        t_ns = int(live.timestamps_ns.get("exposure", 0))
        for client in clients:
            stream = client.stream
            if stream is None or not stream.wants(live.frame_index & 0xFFFFFFFF, t_ns):
                continue
            if frame is None:
                residuals = any(
                    c.stream is not None and _RESIDUAL_COMPONENTS & set(c.stream.components) for c in clients
                )
                frame = qtm_frame_of(live, self._rig(), residuals=residuals)
                self.frames_encoded += 1
            data = wire.data_packet(frame, stream.components, cache)
            if stream.udp is not None:
                sent = self._send_udp(data, stream.udp)
            else:
                sent = client.writer.write(data, droppable=True)
            if sent:
                client.stats.sent += 1
            else:
                client.stats.dropped += 1

    def _send_udp(self, data: bytes, target: tuple[str, int]) -> bool:
        udp = self._udp
        if udp is None:
            return False
        try:
            udp.sendto(data, target)
        except OSError:  # buffer full, or no route: this datagram is lost
            return False
        return True

    def pack_write_cpu_us(self) -> tuple[float, float, int]:
        """(p50, p99, frames) of the CPU time the pipeline thread spent packing and writing a frame to every
        streaming client, in µs, over the last frames."""
        a = np.asarray(self.pack_write_cpu_ns, dtype=np.float64) / 1e3
        if a.size == 0:
            return math.nan, math.nan, 0
        p50, p99 = np.percentile(a, [50, 99])
        return float(p50), float(p99), int(a.size)

    def _log_stream_end(self, client: _Client) -> None:
        p50, p99, n = self.pack_write_cpu_us()
        log.info(
            "qtm-rt: client %d streamed %d frames (%d dropped); packing and writing a frame took "
            "p50 %.1f µs, p99 %.1f µs CPU (last %d frames)",
            client.stats.client_id,
            client.stats.sent,
            client.stats.dropped,
            p50,
            p99,
            n,
        )

    def _state_event(self) -> wire.Event:
        if self._takes.recording:
            return wire.Event.CAPTURE_STARTED
        return wire.Event.CONNECTED if self._capture.running else wire.Event.CONNECTION_CLOSED

    async def _watch(self) -> None:
        """Tell every client when capture or a take starts or stops, whoever started it (REST too)."""
        self._seen = (self._capture.running, self._takes.recording)
        while True:
            await asyncio.sleep(_POLL_S)
            if not self._control_busy:  # a command's own change is announced after its reply
                self._announce_changes()

    def _announce_changes(self) -> None:
        running, recording = self._capture.running, self._takes.recording
        was_running, was_recording = self._seen
        self._seen = (running, recording)
        events = []
        if running != was_running:
            events.append(wire.Event.CONNECTED if running else wire.Event.CONNECTION_CLOSED)
        if recording != was_recording:
            events.append(wire.Event.CAPTURE_STARTED if recording else wire.Event.CAPTURE_STOPPED)
            if not recording:
                events.append(wire.Event.CAPTURE_SAVED)
        for ev in events:
            for c in list(self._clients.values()):
                c.send(wire.event_packet(ev))

    # -- commands ----------------------------------------------------------------------------------------
    def _on_packet(self, client: _Client, ptype: int, payload: bytes) -> None:
        client.stats.commands += 1
        if ptype == wire.PacketType.XML:
            client.send(
                wire.text_packet(
                    wire.PacketType.ERROR,
                    "Setting parameters is not supported: change them in the mvcap config",
                )
            )
            return
        if ptype != wire.PacketType.COMMAND:
            client.send(wire.text_packet(wire.PacketType.ERROR, f"Unexpected packet type {ptype}"))
            return
        text = payload.rstrip(b"\0").decode("utf-8", errors="replace").strip()
        words = text.split()
        if not words:
            client.send(wire.text_packet(wire.PacketType.ERROR, "Parse error"))
            return
        asyncio.get_running_loop().create_task(self._command(client, words[0].lower(), words[1:]))

    async def _command(self, client: _Client, cmd: str, args: list[str]) -> None:
        try:
            reply = await self._dispatch(client, cmd, args)
        except _CommandError as err:
            client.send(wire.text_packet(wire.PacketType.ERROR, str(err)))
            return
        except MvcapError as err:
            client.send(wire.text_packet(wire.PacketType.ERROR, str(err)))
            return
        if reply is not None:
            client.send(reply)
        if cmd == "quit":
            client.close()

    async def _dispatch(self, client: _Client, cmd: str, args: list[str]) -> bytes | None:  # noqa: C901, PLR0912 - one branch per command
        text = wire.PacketType.COMMAND
        if cmd == "version":
            if args:
                client.version = _checked_version(args[0])
                return wire.text_packet(text, f"Version set to {client.version}")
            return wire.text_packet(text, f"Version is {client.version}")
        if cmd == "qtmversion":
            return wire.text_packet(text, f"QTM Version is {self.description}")
        if cmd == "byteorder":
            return wire.text_packet(text, "Byte order is little endian")
        if cmd == "getstate":
            return wire.event_packet(self._state_event())
        if cmd == "getparameters":
            sections = [a.lower() for a in args] or ["all"]
            return wire.text_packet(
                wire.PacketType.XML, wire.parameters_xml(self._info(), sections, client.version)
            )
        if cmd == "getcurrentframe":
            components = _components(args)
            live = self._latest()
            if live is None or not self._capture.running:
                return wire.no_more_data_packet()
            frame = qtm_frame_of(live, self._rig(), residuals=bool(_RESIDUAL_COMPONENTS & set(components)))
            return wire.data_packet(frame, components)
        if cmd == "streamframes":
            return self._stream_frames(client, args)
        if cmd == "takecontrol":
            return self._take_control(client, args)
        if cmd == "releasecontrol":
            if self._master == client.stats.client_id:
                self._master = None
            return wire.text_packet(text, "You are now a regular client")
        if cmd == "quit":
            return wire.text_packet(text, "Bye bye")
        if cmd in ("new", "close", "start", "stop", "save"):
            self._require_master(client)
            self._control_busy += 1
            try:
                reply = await self._control(cmd)
            finally:
                self._control_busy -= 1
            # the events follow at the watcher's next poll, after the reply, as QTM's follow its replies (a
            # client awaiting an event right after the command would miss one sent in the same segment)
            return wire.text_packet(text, reply)
        raise _CommandError(f"mvcap does not implement the {cmd} command (docs/connect.md lists the subset)")

    def _stream_frames(self, client: _Client, args: list[str]) -> bytes | None:
        if args and args[0].lower() == "stop":
            if client.stream is not None:
                self._log_stream_end(client)
            client.stream = None
            self._update_subscription()
            return None
        divisor, frequency, udp = 1, None, None
        rest = []
        for a in args:
            low = a.lower()
            if low == "allframes":
                divisor, frequency = 1, None
            elif low.startswith("frequencydivisor:"):
                divisor = _positive_int(low.partition(":")[2], "frequency divisor")
            elif low.startswith("frequency:"):
                frequency = float(_positive_int(low.partition(":")[2], "frequency"))
            elif low.startswith("udp:"):
                udp = self._udp_target(client, a.split(":")[1:])
            else:
                rest.append(a)
        client.stream = _Stream(_components(rest), divisor, frequency, udp)
        self._update_subscription()
        if self._latest() is None or not self._capture.running:
            return wire.no_more_data_packet()  # nothing is measured: says so (and acknowledges the command)
        return None

    def _udp_target(self, client: _Client, parts: list[str]) -> tuple[str, int]:
        peer = client.transport.get_extra_info("peername")
        host = str(peer[0]) if isinstance(peer, tuple) else "127.0.0.1"
        if len(parts) == 2:
            host = parts[0]
        elif len(parts) != 1:
            raise _CommandError("Parse error: UDP[:address]:port")
        return host, _positive_int(parts[-1], "UDP port", 65535)

    def _take_control(self, client: _Client, args: list[str]) -> bytes:
        cid = client.stats.client_id
        if self._master is not None and self._master != cid:
            raise _CommandError(f"The client with ID {self._master} is already master")
        if self._token is not None:
            given = args[0] if args else ""
            if not hmac.compare_digest(given.encode(), self._token.encode()):
                raise _CommandError("Wrong or missing password")
        self._master = cid
        return wire.text_packet(wire.PacketType.COMMAND, "You are now master")

    def _require_master(self, client: _Client) -> None:
        if self._master != client.stats.client_id:
            raise _CommandError("You must be master to issue this command")

    async def _control(self, cmd: str) -> str:
        loop = asyncio.get_running_loop()
        if cmd == "new":
            if self._capture.running:
                return "Already connected"
            await loop.run_in_executor(None, self._capture.start)
            return "Creating new connection"
        if cmd == "close":
            if self._takes.recording:
                raise _CommandError("A take is recording; Stop it before Close")
            if not self._capture.running:
                return "No connection to close"
            await loop.run_in_executor(None, self._capture.stop)
            return "Closing connection"
        if cmd == "start":
            if self._takes.recording:
                raise _CommandError("Measurement is already running")
            name = time.strftime("qtm-rt %Y-%m-%d %H:%M:%S")
            info = await loop.run_in_executor(None, self._takes.start, name)
            self._last_take = info.id
            return "Starting measurement"
        if cmd == "stop":
            status = self._takes.status()
            if status.take is None:
                raise _CommandError("No measurement is running")
            info = await loop.run_in_executor(None, self._takes.stop, status.take.id)
            self._last_take = info.id
            return "Stopping measurement"
        # save: a take is written as it records and finalised when it stops
        if self._takes.recording:
            raise _CommandError("Measurement is running; Stop it before Save")
        if self._last_take is None:
            raise _CommandError("No measurement to save")
        return f"Measurement saved as take {self._last_take}"


def body_pose(pose: RigidBodyPose) -> wire.RigidBodyPose:
    """A tracked rigid body as 6D carries it: NaN position and rotation when lost, the RMS residual (mm) when
    measured, NaN when predicted."""
    if pose.status == BodyStatus.LOST or not np.all(np.isfinite(pose.q_xyzw)):
        return wire.RigidBodyPose(pose.name, (math.nan,) * 3, np.full((3, 3), np.nan), math.nan)
    x, y, z = (float(v) for v in pose.p_mm)
    residual = float(pose.rms_mm) if pose.status == BodyStatus.MEASURED else math.nan
    return wire.RigidBodyPose(pose.name, (x, y, z), matrix_from_quat(pose.q_xyzw), residual)


def qtm_frame_of(live: LiveFrame, rig: Rig, *, residuals: bool = True) -> wire.QtmFrame:
    """The `QtmFrame` of a live frame, with the positions the WebSocket sends (rounded to 0.01 mm) and its
    rigid bodies (in definition order, as The_6D lists them); the markers' residuals only when `residuals`
    (the 3DRes components; NaN otherwise)."""
    f = live.fused
    p = f.p_mm.round(2).astype(np.float32)  # as the WebSocket rounds (`np.round`)
    if residuals:
        residual = marker_residual_mm(f, rig).astype(np.float32)
    else:
        residual = np.full(len(f), np.nan, dtype=np.float32)
    return wire.qtm_frame(
        live.frame_index,
        int(live.timestamps_ns.get("exposure", 0)),
        f.labels,
        f.ids,
        p,
        residual,
        live.stats,
        tuple(body_pose(b) for b in live.bodies),
    )


def _checked_version(text: str) -> str:
    major, _, minor = text.partition(".")
    if not (major.isdigit() and minor.isdigit()) or int(major) != 1 or not 8 <= int(minor) <= 25:
        raise _CommandError("Version NOT supported")
    return f"{int(major)}.{int(minor)}"


def _positive_int(text: str, what: str, upper: int = 1_000_000) -> int:
    if not text.isdigit() or not 1 <= int(text) <= upper:
        raise _CommandError(f"Parse error: {what} must be an integer 1..{upper}")
    return int(text)


def _components(names: list[str]) -> tuple[wire.Component, ...]:
    out: list[wire.Component] = []
    for name in names:
        low = name.lower()
        if low == "all":
            out.extend(_ALL_COMPONENTS)
        elif low in wire.COMPONENT_NAMES:
            out.append(wire.COMPONENT_NAMES[low])
        else:
            raise _CommandError(
                f"Parse error: mvcap does not serve the {name} component; it serves "
                "3D, 3DNoLabels, 3DRes, 3DNoLabelsRes, 6D, 6DRes, 6DEuler, 6DEulerRes"
            )
    if not out:
        raise _CommandError("Parse error: no component given")
    return tuple(dict.fromkeys(out))


def measurement_info(
    setup: TrackingSetup, fps_hz: float, bodies: Sequence[RigidBodyDefinition] = ()
) -> wire.MeasurementInfo:
    """What `GetParameters` describes: the rate, the rig's cameras (QTM ids from 1; pose = centre and
    world-from-camera rotation, mvcap camera axes x right, y down, z forward), the labels and the rigid bodies
    (their markers in the body frame, mm)."""
    cams = tuple(
        wire.CameraInfo(
            id=i + 1,
            serial=c.name,
            center_mm=(float(c.center_mm[0]), float(c.center_mm[1]), float(c.center_mm[2])),
            rotation=np.asarray(c.R.T, dtype=np.float64),
            image_size=c.image_size,
        )
        for i, c in enumerate(setup.rig.cameras)
    )
    defs = tuple(
        wire.RigidBodyDef(
            b.name,
            wire.label_rgb(i),
            tuple((float(x), float(y), float(z)) for x, y, z in b.markers_mm),
            tuple(b.marker_labels),
        )
        for i, b in enumerate(bodies)
    )
    up = {"x": "+X", "y": "+Y", "z": "+Z"}.get(str(setup.rig.up_axis).lower(), "+Z")
    return wire.MeasurementInfo(fps_hz, cams, tuple(setup.labels), defs, up)
