"""Request dependencies shared by the routers: the appliance and the token check.

Owns reading the one `Appliance` from the app (typed, in one place) and `require_token`, which guards every
mutating endpoint when a token is configured (declared in the OpenAPI document as the HTTP bearer security
scheme `BearerToken`, FastAPI's `HTTPBearer`). NOT here: any appliance logic.
"""

from __future__ import annotations

import secrets
from typing import Annotated, cast

from fastapi import Depends, HTTPException, Request, Security, WebSocket, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from appliance.compose import Appliance


def get_appliance(request: Request) -> Appliance:
    return cast(Appliance, request.app.state.appliance)


def get_ws_appliance(websocket: WebSocket) -> Appliance:
    return cast(Appliance, websocket.app.state.appliance)


ApplianceDep = Annotated[Appliance, Depends(get_appliance)]
WsApplianceDep = Annotated[Appliance, Depends(get_ws_appliance)]


bearer = HTTPBearer(
    scheme_name="BearerToken",
    description="`Authorization: Bearer <token>`, the config's [server] token: needed by every mutating "
    "request when a token is set, and by every /api request and the WebSocket with token_reads.",
    auto_error=False,  # require_token answers, with its own message
)


def require_token(
    appliance: ApplianceDep,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Security(bearer)],
) -> None:
    """401 unless the request carries `Authorization: Bearer <token>` (when a token is configured)."""
    token = appliance.token
    if token is None:
        return
    given = credentials.credentials if credentials is not None else ""
    if credentials is None or not secrets.compare_digest(given.strip().encode(), token.encode()):
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "this endpoint needs 'Authorization: Bearer <token>' (the token is in the config's [server] section)",
            headers={"WWW-Authenticate": "Bearer"},
        )


Authorized = Depends(require_token)
