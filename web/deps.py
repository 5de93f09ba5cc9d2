"""Request dependencies shared by the routers: the appliance services and the token check.

Owns reading the one `Services` object from the app (typed, in one place) and `require_token`, which guards
every mutating endpoint when a token is configured. NOT here: any appliance logic.
"""

from __future__ import annotations

import secrets
from typing import Annotated, cast

from fastapi import Depends, HTTPException, Request, WebSocket, status

from appliance.services import Services


def get_services(request: Request) -> Services:
    return cast(Services, request.app.state.services)


def get_ws_services(websocket: WebSocket) -> Services:
    return cast(Services, websocket.app.state.services)


ServicesDep = Annotated[Services, Depends(get_services)]


def require_token(request: Request, services: ServicesDep) -> None:
    """401 unless the request carries `Authorization: Bearer <token>` (when a token is configured)."""
    token = services.token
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
