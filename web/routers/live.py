"""`/live` WebSocket: one JSON message per fused frame (markers and the frame's timestamps).

Each client has its own bounded queue on the appliance's bus (drop-oldest), so a slow client only loses its own
frames. Query options: `decimation` (send every n-th frame) and `blobs` (include each camera's 2D blobs).
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Query, WebSocket, WebSocketDisconnect

from appliance.services import Services
from web.deps import get_ws_services

router = APIRouter(tags=["live"])


@router.websocket("/live")
async def live(
    websocket: WebSocket,
    services: Annotated[Services, Depends(get_ws_services)],
    decimation: Annotated[int, Query(ge=1, le=1000, description="Send every n-th frame.")] = 1,
    blobs: Annotated[bool, Query(description="Include each camera's 2D blobs.")] = False,
    queue: Annotated[int, Query(ge=1, le=10_000, description="Frames buffered for this client.")] = 0,
) -> None:
    await websocket.accept()
    sub = services.subscribe_live(queue or None)
    try:
        while True:
            frame = await sub.get(timeout_s=1.0)
            if frame is None or frame.frame_index % decimation:
                continue
            await websocket.send_text(frame.to_json(include_blobs=blobs))
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        sub.close()
