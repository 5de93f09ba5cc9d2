"""How `mvcap run` serves the app with uvicorn (`serve`): its sans-I/O WebSocket protocol with two bounds added.

A WebSocket client that stops reading fills the kernel's socket buffers, then uvicorn's; from then on every
send, the close frame included, waits for a reader that never comes, and closing the connection waits for its
buffer to drain, so the connection (and its memory) stays for good and a graceful shutdown waits for it. Here:

- the kernel send buffer is capped (`SEND_BUFFER_BYTES`), so a send waits, and the app sees the stall, after
  a few hundred kB rather than megabytes;
- a close the app sends while the client is not reading goes out behind the backlog at once, and the
  connection is aborted unless the client reads up to it within `ABORT_AFTER_S`;
- on server shutdown a connection still open `SHUTDOWN_ABORT_AFTER_S` after its close frame is aborted.

`SHUTDOWN_GRACE_S` bounds the rest (HTTP responses to clients that stopped reading, handlers that ignore
cancellation): uvicorn cancels what is still running after it.
NOT here: deciding that a client stalled (`web.routers.live`), the app itself (`web.app`).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket
import struct
from asyncio import BaseTransport
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any, cast

import uvicorn
from uvicorn._types import ASGISendEvent
from uvicorn.protocols.websockets.websockets_sansio_impl import WebSocketsSansIOProtocol

if TYPE_CHECKING:
    from appliance.compose import Appliance

log = logging.getLogger(__name__)

ABORT_AFTER_S = 1.0
"""How long a client that is not reading gets to read up to the close frame before the connection is cut."""
SHUTDOWN_ABORT_AFTER_S = 0.5
"""The same at server shutdown: within uvicorn's 0.1 s pause plus `SHUTDOWN_GRACE_S`."""
SEND_BUFFER_BYTES = 131_072
"""The kernel send buffer of a WebSocket connection (Linux doubles it). Left to autotuning, it grows to
megabytes for a client that stopped reading (measured: 2.8 MB after 120 s) before a send ever waits."""
SHUTDOWN_GRACE_S = 1
"""uvicorn's `timeout_graceful_shutdown`: seconds open requests and connections get after SIGTERM (an int)."""


class LiveWebSocketProtocol(WebSocketsSansIOProtocol):
    """uvicorn's sans-I/O WebSocket protocol that can drop a client that stopped reading."""

    def connection_made(self, transport: BaseTransport) -> None:
        super().connection_made(transport)
        sock = transport.get_extra_info("socket")
        if sock is not None:
            with contextlib.suppress(OSError):  # not a TCP socket (a Unix socket, a test transport)
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER_BYTES)

    async def send(self, message: ASGISendEvent) -> None:
        if message["type"] == "websocket.close" and self._peer_not_reading():
            m = cast(Mapping[str, Any], message)
            self._close_behind_backlog(int(m.get("code", 1000)), str(m.get("reason") or ""))
            return
        await super().send(message)

    def _peer_not_reading(self) -> bool:
        """The transport is paused (its buffer is over the high-water mark): a send would wait for the peer."""
        return (
            not self.writable.is_set()
            and self.handshake_complete
            and self.initial_response is None
            and not self.close_sent
            and not self.disconnected
        )

    def _close_behind_backlog(self, code: int, reason: str) -> None:
        self.queue.put_nowait({"type": "websocket.disconnect", "code": code, "reason": reason})
        self.conn.send_close(code, reason)
        self.transport.write(b"".join(self.conn.data_to_send()))
        self.close_sent = True
        # the client echoing the close cancels this timer (uvicorn's handle_close); else the connection is cut
        self.close_timer = self.loop.call_later(ABORT_AFTER_S, self._abort)

    def shutdown(self) -> None:
        super().shutdown()  # sends close 1012 and closes the transport once its buffer drains
        self.loop.call_later(SHUTDOWN_ABORT_AFTER_S, self._abort)

    def _abort(self) -> None:
        """Cut the connection and free its buffers now: a reset (linger 0), not a FIN queued behind data the
        client will never read (the kernel would keep that, orphaned, for minutes). A no-op once closed."""
        if self.disconnected:
            return
        sock = self.transport.get_extra_info("socket")
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        self.transport.abort()


def serve(appliance: Appliance, on_listening: Callable[[str], None]) -> bool:
    """Serve `appliance` on its `[server]` address until SIGTERM/SIGINT; False if the server never started.

    `on_listening(url)` is called once the socket listens (with the port the OS chose for port 0). The app's
    lifespan starts and closes the appliance (`web.app.create_app`).
    """
    from web.app import create_app

    cfg = appliance.config.server
    server = uvicorn.Server(
        uvicorn.Config(
            create_app(appliance), host=cfg.host, port=cfg.port, log_level="warning", access_log=False,
            lifespan="on", ws=LiveWebSocketProtocol,  # websockets-sansio, dropping stalled clients
            ws_per_message_deflate=False,  # compressing every frame's JSON cost the event loop ~0.1 ms a message
            ws_max_size=65536,  # the live WebSocket reads nothing from clients: no need for 16 MB messages
            timeout_graceful_shutdown=SHUTDOWN_GRACE_S,  # SIGTERM ends within seconds whatever the clients do
        )
    )  # fmt: skip

    async def announce() -> None:
        while not server.started:
            if server.should_exit:
                return
            await asyncio.sleep(0.05)
        port = cfg.port
        for s in server.servers:
            for sock in s.sockets:
                port = sock.getsockname()[1]
        on_listening(f"http://{cfg.host}:{port}/")

    async def main() -> None:
        task = asyncio.create_task(announce())
        await server.serve()
        task.cancel()

    asyncio.run(main())
    if not server.started:
        log.error("the server did not start (port %s in use?)", cfg.port)
    return bool(server.started)
