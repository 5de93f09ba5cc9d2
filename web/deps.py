"""Request dependencies shared by the routers: the appliance and the token check.

Owns reading the one `Appliance` from the app (typed, in one place) and `require_token`, which guards every
mutating endpoint when a token is configured. NOT here: any appliance logic.
"""

from __future__ import annotations

import secrets
from typing import Annotated, cast

from fastapi import Depends, HTTPException, Request, WebSocket, status

from appliance.compose import Appliance


def get_appliance(request: Request) -> Appliance:
    return cast(Appliance, request.app.state.appliance)


def get_ws_appliance(websocket: WebSocket) -> Appliance:
    return cast(Appliance, websocket.app.state.appliance)


ApplianceDep = Annotated[Appliance, Depends(get_appliance)]
WsApplianceDep = Annotated[Appliance, Depends(get_ws_appliance)]


def require_token(request: Request, appliance: ApplianceDep) -> None:
    """401 unless the request carries `Authorization: Bearer <token>` (when a token is configured)."""
    token = appliance.token
    if token is None:
        return
    header = request.headers.get("authorization", "")
    scheme, _, given = header.partition(" ")
    if scheme.lower() != "bearer" or not secrets.compare_digest(given.strip().encode(), token.encode()):
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "this endpoint needs 'Authorization: Bearer <token>' (the token is in the config's [server] section)",
            headers={"WWW-Authenticate": "Bearer"},
        )


Authorized = Depends(require_token)
