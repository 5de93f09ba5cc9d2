"""`/live` WebSocket: one JSON message per fused frame (markers and the frame's timestamps).

Each client has its own bounded queue on the appliance's bus (drop-oldest), so a slow client only loses its own
frames. A client that leaves a frame unsent for `[server] live_stall_s` (it stopped reading) is disconnected
with close code 1008 and counted (`live.stalled_disconnects` in the status). The handler also watches the
connection, so a client that leaves, or the server shutting down (uvicorn then delivers a disconnect), ends it
at once, also while no frame comes (capture stopped). Query options: `decimation` (send every n-th frame) and
`blobs` (include each camera's 2D blobs). A browser passing the token offers the subprotocols `mvcap.v1` and
`mvcap.bearer.<base64url(token)>` (`web.security`); the handler accepts `mvcap.v1`.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from typing import Annotated

from fastapi import APIRouter, Query, WebSocket, WebSocketDisconnect

from appliance.bus import Subscription
from appliance.pipeline import LiveFrame
from web.deps import WsApplianceDep
from web.security import accepted_subprotocol

router = APIRouter(tags=["live"])
log = logging.getLogger(__name__)

STALLED_CLOSE_CODE = 1008
CLOSE_WAIT_S = 1.0
"""How long the handler waits for the close frame to be handed to the server."""


class _StallWatch:
    """Detects a frame left unsent for `stall_s` with one timer per connection, not one per frame.

    The sender stamps `since` (loop time) as each frame's send begins and clears it once its burst is sent; the
    timer, re-armed for `since + stall_s` (or `stall_s` from now while idle), sets `stalled` when that frame is
    still unsent. A per-frame `asyncio.timeout` made and cancelled a timer handle for every message."""

    def __init__(self, loop: asyncio.AbstractEventLoop, stall_s: float) -> None:
        self.since: float | None = None
        self.stalled: asyncio.Future[None] = loop.create_future()
        self._loop = loop
        self._stall_s = stall_s
        self._timer = loop.call_later(stall_s, self._check)

    def _check(self) -> None:
        since, now = self.since, self._loop.time()
        if since is not None and now - since >= self._stall_s:
            if not self.stalled.done():
                self.stalled.set_result(None)
            return
        self._timer = self._loop.call_at((now if since is None else since) + self._stall_s, self._check)

    def stop(self) -> None:
        self._timer.cancel()
        self.stalled.cancel()


@router.websocket("/live")
async def live(
    websocket: WebSocket,
    appliance: WsApplianceDep,
    decimation: Annotated[int, Query(ge=1, le=1000, description="Send every n-th frame.")] = 1,
    blobs: Annotated[bool, Query(description="Include each camera's 2D blobs.")] = False,
    queue: Annotated[int, Query(ge=1, le=10_000, description="Frames buffered for this client.")] = 0,
) -> None:
    await websocket.accept(subprotocol=accepted_subprotocol(websocket.scope))
    stall_s = appliance.config.server.live_stall_s
    sub = appliance.live.subscribe(queue or None)
    watch = _StallWatch(asyncio.get_running_loop(), stall_s)
    sender = asyncio.create_task(_send_frames(websocket, sub, decimation, blobs, watch))
    watcher = asyncio.create_task(_until_disconnect(websocket))
    stalled = False
    try:
        done, _ = await asyncio.wait((sender, watcher, watch.stalled), return_when=asyncio.FIRST_COMPLETED)
        stalled = watch.stalled in done
        if stalled:
            log.info(
                "live client %s dropped: a frame waited over %.1f s to be sent", _client(websocket), stall_s
            )
            sub.close(stalled=True)  # counted at once: the closing handshake below may wait CLOSE_WAIT_S
            sender.cancel()  # its send, blocked behind the unread backlog, ends before the close goes out
            await asyncio.wait((sender,))
            with contextlib.suppress(Exception):
                async with asyncio.timeout(CLOSE_WAIT_S):
                    await websocket.close(
                        STALLED_CLOSE_CODE, f"not reading: a frame waited over {stall_s:g} s to be sent"
                    )
    finally:
        watch.stop()
        for task in (sender, watcher):
            task.cancel()
        sub.close(stalled=stalled)
        # asyncio.wait, not gather: if this task is cancelled meanwhile, its own CancelledError propagates
        await asyncio.wait((sender, watcher))
        for task in (sender, watcher):
            err = None if task.cancelled() else task.exception()
            if err is not None:
                log.error("live client %s failed: %s", _client(websocket), err, exc_info=err)


async def _send_frames(
    websocket: WebSocket, sub: Subscription[LiveFrame], decimation: int, blobs: bool, watch: _StallWatch
) -> None:
    """Send frames, in order, until the client goes away or the subscription closes (returns). One wake-up
    takes every queued frame (`get_all`), so a sender that fell behind catches up without a wake per frame."""
    loop = asyncio.get_running_loop()
    try:
        while frames := await sub.get_all():
            for frame in frames:
                if frame.frame_index % decimation:
                    continue
                watch.since = loop.time()
                await websocket.send_text(frame.to_json(include_blobs=blobs))
            watch.since = None
    except (WebSocketDisconnect, RuntimeError, OSError):
        return  # the client left (or the server closed the connection)


async def _until_disconnect(websocket: WebSocket) -> None:
    """Read (and ignore) what the client sends until it disconnects, or the server shuts down."""
    with contextlib.suppress(WebSocketDisconnect, RuntimeError):
        while (await websocket.receive())["type"] != "websocket.disconnect":
            pass


def _client(websocket: WebSocket) -> str:
    c = websocket.client
    return f"{c.host}:{c.port}" if c is not None else "?"
