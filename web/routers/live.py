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


class _Stalled(Exception):
    """The client left a frame unsent for the stall limit."""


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
    sender = asyncio.create_task(_send_frames(websocket, sub, decimation, blobs, stall_s))
    watcher = asyncio.create_task(_until_disconnect(websocket))
    stalled = False
    try:
        done, _ = await asyncio.wait((sender, watcher), return_when=asyncio.FIRST_COMPLETED)
        stalled = sender in done and isinstance(sender.exception(), _Stalled)
        if stalled:
            log.info(
                "live client %s dropped: a frame waited over %.1f s to be sent", _client(websocket), stall_s
            )
            sub.close(stalled=True)  # counted at once: the closing handshake below may wait CLOSE_WAIT_S
            with contextlib.suppress(Exception):
                async with asyncio.timeout(CLOSE_WAIT_S):
                    await websocket.close(
                        STALLED_CLOSE_CODE, f"not reading: a frame waited over {stall_s:g} s to be sent"
                    )
    finally:
        for task in (sender, watcher):
            task.cancel()
        sub.close(stalled=stalled)
        # asyncio.wait, not gather: if this task is cancelled meanwhile, its own CancelledError propagates
        await asyncio.wait((sender, watcher))
        for task in (sender, watcher):
            err = None if task.cancelled() else task.exception()
            if err is not None and not isinstance(err, _Stalled):
                log.error("live client %s failed: %s", _client(websocket), err, exc_info=err)


async def _send_frames(
    websocket: WebSocket, sub: Subscription[LiveFrame], decimation: int, blobs: bool, stall_s: float
) -> None:
    """Send frames until the client goes away (returns) or leaves one unsent for `stall_s` (`_Stalled`)."""
    try:
        while True:
            frame = await sub.get(timeout_s=1.0)
            if frame is None or frame.frame_index % decimation:
                continue
            try:
                async with asyncio.timeout(stall_s):
                    await websocket.send_text(frame.to_json(include_blobs=blobs))
            except TimeoutError as err:
                raise _Stalled from err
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
