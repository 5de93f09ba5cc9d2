"""What the OpenAPI document and the app's answers say beyond the routes themselves, so that the two agree.

Owns: the codes `web.security.SecurityMiddleware` may answer on any API route (`EDGE_RESPONSES`, declared on
every router), declaring that every POST takes a JSON body (the middleware refuses one without
`Content-Type: application/json`, so a POST with nothing to send, or only optional fields, sends `{}`), and
the 405 answer, whose `Allow` lists every method the path takes (Starlette lists only those of the first route
that matched the path).
Checked from outside by schemathesis (`tests/test_fuzz_api.py`).
NOT here: the checks themselves (`web.security`), the routes (`web.routers`).
"""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse, Response
from starlette.exceptions import HTTPException
from starlette.routing import Match, Mount

from web.models import ErrorOut

_EDGE_CODES = {
    400: "Malformed request, or a Host that is not one of this server's names ([server] allowed_hosts).",
    401: "The token is missing or wrong ([server] token).",
    403: "Sent from a page on a site that is not allowed ([server] cors_origins, allowed_hosts).",
    413: "Body larger than [server] max_body_bytes.",
    415: "A POST, or a PATCH or DELETE with a body, that is not 'Content-Type: application/json'.",
}
EDGE_RESPONSES: dict[int | str, dict[str, Any]] = {
    code: {"model": ErrorOut, "description": text} for code, text in _EDGE_CODES.items()
}
"""What `web.security.SecurityMiddleware` may answer on any API route, for `include_router(responses=...)`."""

_NOTHING_TO_SEND: dict[str, Any] = {
    "required": True,
    "description": "Nothing to send: `{}` (any JSON is ignored), as `Content-Type: application/json`.",
    "content": {"application/json": {"schema": {}}},
}


_ERROR_REF = "#/components/schemas/ErrorOut"
_FASTAPI_422_MODELS = ("HTTPValidationError", "ValidationError")


def _one_error_model(schema: dict[str, Any]) -> None:
    """Every 4xx/5xx answer in `schema` says `ErrorOut` (a 422 included: FastAPI's HTTPValidationError, whose
    `detail` list `ErrorOut.detail` also takes, is dropped), so a client has one error type to handle."""
    for item in schema.get("paths", {}).values():
        for op in item.values():
            for code, resp in op.get("responses", {}).items():
                if code[:1] in ("4", "5"):
                    resp["content"] = {"application/json": {"schema": {"$ref": _ERROR_REF}}}
    for name in _FASTAPI_422_MODELS:
        schema.get("components", {}).get("schemas", {}).pop(name, None)


def declare_json_posts(app: FastAPI) -> None:
    """Make `app.openapi()` declare a required JSON body on every POST, and one error model (`ErrorOut`)."""
    build = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            schema = build()
            _one_error_model(schema)
            for item in schema.get("paths", {}).values():
                post = item.get("post")
                if post is None:
                    continue
                if "requestBody" in post:
                    post["requestBody"]["required"] = True  # optional fields, but JSON it must be: `{}`
                else:
                    post["requestBody"] = _NOTHING_TO_SEND
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]  # FastAPI's documented way to customise the document


async def method_not_allowed(request: Request, exc: Exception) -> Response:
    """405 naming in `Allow` every method some route takes at this path."""
    assert isinstance(exc, HTTPException)
    allowed: set[str] = set()
    for route in request.app.router.routes:
        if isinstance(route, Mount):
            continue  # the static page takes any path: it would claim every method
        for method in ("GET", "POST", "PUT", "PATCH", "DELETE"):
            if route.matches({**request.scope, "method": method})[0] is Match.FULL:
                allowed.add(method)
    headers = {"Allow": ", ".join(sorted(allowed))} if allowed else dict(exc.headers or {})
    return JSONResponse({"detail": exc.detail}, status_code=405, headers=headers)
