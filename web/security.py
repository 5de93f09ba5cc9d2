"""The web app's defences at its edge, applied to every request before routing, body parsing and the handlers.

Owns `SecurityMiddleware` (pure ASGI, outermost) and the `SecurityPolicy` it enforces, in this order:

1. **Host** allow-list (400): localhost, 127.0.0.1, [::1] (any port), `[server] host` and `allowed_hosts`.
   A page on another site that re-points its DNS name at this machine (DNS rebinding) sends its own name.
2. **Origin** allow-list (403) for HTTP and the WebSocket: a browser names the page that sent a request; only
   pages served under an allowed host name (or listed in `cors_origins`) may call the API.
3. **Body size** (413): `Content-Length` above `max_body_bytes` is refused before the body is read; a chunked
   body is counted as it streams and refused once past the limit.
4. **Content type** (415): a POST must say `Content-Type: application/json`, also with an empty body (no page
   on another site can send that without a CORS preflight, and mvcap answers none unless `cors_origins` lists
   it); a PUT, PATCH or DELETE with a body or a content type too (those methods always need a preflight).
5. **Token** (401): mutating requests under /api when `[server] token` is set, and with `token_reads` every
   request under /api including the live WebSocket (`Authorization: Bearer <token>`, or for a browser's
   WebSocket the subprotocol `mvcap.bearer.<base64url(token)>` offered beside `mvcap.v1`), so the route's body
   is never parsed for a request without it.

Also `validation_error_handler`: 422 replies that echo at most a few hundred bytes of what was sent.
NOT here: what the endpoints do, the token check FastAPI declares per route (`web.deps.require_token`, kept
for the OpenAPI document), dropping WebSocket clients that stop reading (`web.routers.live`, `web.server`).
"""

from __future__ import annotations

import base64
import binascii
import json
import secrets
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlsplit

from fastapi import Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import Response
from starlette.datastructures import Headers
from starlette.routing import BaseRoute, Match
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from appliance.config import ServerConfig

LOCAL_HOSTS = ("localhost", "127.0.0.1", "[::1]")
MUTATING_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})
WS_SUBPROTOCOL = "mvcap.v1"
"""The subprotocol the live WebSocket accepts; a browser offers it beside `WS_TOKEN_PREFIX + token`."""
WS_TOKEN_PREFIX = "mvcap.bearer."
MAX_ECHO_CHARS = 200
"""How much of a rejected value a 422 reply shows (per value)."""
MAX_ERRORS = 20
"""How many validation errors a 422 reply lists."""


def normalise_host(authority: str) -> str | None:
    """The lower-case host name of a Host header or URL authority (`name[:port]`, `[v6][:port]`), or None when
    it is malformed. A trailing dot is dropped (`localhost.` is `localhost`)."""
    a = authority.strip().lower()
    if a.startswith("["):
        end = a.find("]")
        host, rest = a[: end + 1], a[end + 1 :]
        if end < 0 or (rest and not (rest[0] == ":" and rest[1:].isdigit())):
            return None
        return host
    host, sep, port = a.partition(":")
    if (sep and not port.isdigit()) or not host or "@" in host:
        return None
    return host.rstrip(".")


def _bind_name(host: str) -> str | None:
    """`[server] host` as clients name it in Host; None for the wildcard addresses."""
    h = host.strip().lower()
    if h in ("0.0.0.0", "::", "[::]", ""):
        return None
    return f"[{h}]" if ":" in h and not h.startswith("[") else normalise_host(h)


@dataclass(frozen=True)
class SecurityPolicy:
    """What `SecurityMiddleware` enforces; `from_config` builds it from `[server]`."""

    allowed_hosts: frozenset[str]
    """Normalised host names (no port); '*' = any Host."""
    cors_origins: frozenset[str]
    token: str | None
    token_reads: bool
    max_body_bytes: int
    api_prefix: str = "/api/"

    @classmethod
    def from_config(cls, server: ServerConfig) -> SecurityPolicy:
        names: list[str | None] = [*LOCAL_HOSTS, _bind_name(server.host)]
        names += ["*" if h == "*" else _bind_name(h) for h in server.allowed_hosts]
        return cls(
            allowed_hosts=frozenset(n for n in names if n),
            cors_origins=frozenset(o.rstrip("/").lower() for o in server.cors_origins),
            token=server.token.get_secret_value() if server.token is not None else None,
            token_reads=server.token_reads,
            max_body_bytes=server.max_body_bytes,
        )

    def host_allowed(self, host_header: str | None) -> bool:
        if host_header is None or "*" in self.allowed_hosts:
            return True  # no Host at all: not a browser (every browser sends one)
        return normalise_host(host_header) in self.allowed_hosts

    def origin_allowed(self, origin: str, host_header: str | None) -> bool:
        """A page's origin may call us: it is listed for CORS, is this very server (same origin), or is served
        under one of our host names (any port). `null` (sandboxed frames, file://) never is."""
        o = origin.strip().lower().rstrip("/")
        if o in self.cors_origins:
            return True
        parts = urlsplit(o)
        if parts.scheme not in ("http", "https") or parts.path or parts.query or not parts.netloc:
            return False
        if host_header is not None and parts.netloc == host_header.strip().lower():
            return True
        name = normalise_host(parts.netloc)
        return name is not None and name != "*" and name in self.allowed_hosts

    def needs_token(self, method: str, path: str, websocket: bool) -> bool:
        if self.token is None or not path.startswith(self.api_prefix) or method == "OPTIONS":
            return False  # OPTIONS: a CORS preflight carries no credentials by design
        return self.token_reads or (not websocket and method in MUTATING_METHODS)

    def token_matches(self, headers: Headers, subprotocols: Sequence[str]) -> bool:
        assert self.token is not None
        expected = self.token.encode()
        scheme, _, given = headers.get("authorization", "").partition(" ")
        if scheme.lower() == "bearer" and secrets.compare_digest(given.strip().encode(), expected):
            return True
        return any(secrets.compare_digest(t, expected) for t in _subprotocol_tokens(subprotocols))


def _subprotocol_tokens(subprotocols: Iterable[str]) -> Iterable[bytes]:
    for proto in subprotocols:
        if proto.startswith(WS_TOKEN_PREFIX):
            b64 = proto[len(WS_TOKEN_PREFIX) :]
            try:
                yield base64.urlsafe_b64decode(b64 + "=" * (-len(b64) % 4))
            except (binascii.Error, ValueError):
                continue


def accepted_subprotocol(scope: Scope) -> str | None:
    """The subprotocol to accept a live WebSocket with: `mvcap.v1` when the client offered it (a browser that
    offers subprotocols drops the connection unless the server picks one), else none."""
    return WS_SUBPROTOCOL if WS_SUBPROTOCOL in scope.get("subprotocols", ()) else None


class _BodyTooLarge(Exception):
    """Raised into the app from `receive` when a streamed body passes the limit."""


@dataclass(frozen=True)
class _Refusal:
    status: int
    detail: str
    headers: tuple[tuple[bytes, bytes], ...] = ()


class SecurityMiddleware:
    """Pure ASGI middleware enforcing a `SecurityPolicy` (see the module docstring for the checks)."""

    def __init__(self, app: ASGIApp, policy: SecurityPolicy, routes: Sequence[BaseRoute] = ()) -> None:
        """`routes`: the app's routes, so that a method no route takes at a path gets routing's 405, not 415."""
        self.app = app
        self.policy = policy
        self.routes = routes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        websocket = scope["type"] == "websocket"
        refusal = self._refusal(scope, websocket)
        if refusal is not None:
            await (_refuse_websocket(scope, send, refusal) if websocket else _refuse_http(send, refusal))
            return
        if websocket:
            await self.app(scope, receive, send)
            return
        await self._call_with_body_limit(scope, receive, send)

    def _refusal(self, scope: Scope, websocket: bool) -> _Refusal | None:
        p = self.policy
        headers = Headers(scope=scope)
        host = headers.get("host")
        if not p.host_allowed(host):
            return _Refusal(
                400,
                f"Host {_clip_text(host or '')!r} is not one of this server's names; add it to "
                "[server] allowed_hosts if it is (DNS rebinding protection)",
            )
        origin = headers.get("origin")
        if origin is not None and not p.origin_allowed(origin, host):
            return _Refusal(
                403,
                f"requests from pages on {_clip_text(origin)!r} are refused; list the site in [server] "
                "cors_origins (or its host name in allowed_hosts) to allow them",
            )
        method = "GET" if websocket else str(scope["method"]).upper()
        refusal = None if websocket else self._body_refusal(method, headers, scope)
        if refusal is not None or not p.needs_token(method, str(scope["path"]), websocket):
            return refusal
        if p.token_matches(headers, scope.get("subprotocols", ()) if websocket else ()):
            return None
        return _Refusal(
            401,
            "this endpoint needs 'Authorization: Bearer <token>' (the token is in the config's [server] section)",
            ((b"www-authenticate", b"Bearer"),),
        )

    def _body_refusal(self, method: str, headers: Headers, scope: Scope) -> _Refusal | None:
        length = headers.get("content-length")
        if length is not None:
            if not length.strip().isdigit():
                return _Refusal(400, "Content-Length is not a number", ((b"connection", b"close"),))
            if int(length) > self.policy.max_body_bytes:
                return _too_large(self.policy.max_body_bytes)
        if method in MUTATING_METHODS:
            ctype = headers.get("content-type", "").partition(";")[0].strip().lower()
            has_body = int(length or 0) > 0 or "transfer-encoding" in headers
            # POST is the one method a page on another site can send without a preflight: always JSON
            if (
                (method == "POST" or has_body or ctype)
                and ctype != "application/json"
                and self._routed(scope)
            ):
                return _Refusal(
                    415,
                    f"{method} requests must send 'Content-Type: application/json' (with {{}} or no body "
                    f"when there is nothing to send), not {_clip_text(ctype or 'none')!r}",
                    ((b"connection", b"close"),),
                )
        return None

    async def _call_with_body_limit(self, scope: Scope, receive: Receive, send: Send) -> None:
        limit = self.policy.max_body_bytes
        received = 0
        overflow = False
        started = False

        async def counting_receive() -> Message:
            nonlocal received, overflow
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    overflow = True
                    raise _BodyTooLarge
            return message

        async def guarded_send(message: Message) -> None:
            nonlocal started
            if overflow:  # whatever the app answers to a cut-off body, the client gets the 413
                if not started:
                    started = True
                    await _refuse_http(send, _too_large(limit))
                return
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, counting_receive, guarded_send)
        except _BodyTooLarge:
            if not started:
                await _refuse_http(send, _too_large(limit))

    def _routed(self, scope: Scope) -> bool:
        """Some route takes this method at this path (none: routing answers 405 or 404, and runs nothing)."""
        return not self.routes or any(r.matches(scope)[0] is Match.FULL for r in self.routes)


def _too_large(limit: int) -> _Refusal:
    return _Refusal(
        413,
        f"request body larger than {limit} bytes ([server] max_body_bytes)",
        ((b"connection", b"close"),),
    )


def _body(refusal: _Refusal) -> tuple[bytes, list[tuple[bytes, bytes]]]:
    body = json.dumps({"detail": refusal.detail}).encode()
    headers = [
        (b"content-type", b"application/json"),
        (b"content-length", str(len(body)).encode()),
        *refusal.headers,
    ]
    return body, headers


async def _refuse_http(send: Send, refusal: _Refusal) -> None:
    body, headers = _body(refusal)
    await send({"type": "http.response.start", "status": refusal.status, "headers": headers})
    await send({"type": "http.response.body", "body": body})


async def _refuse_websocket(scope: Scope, send: Send, refusal: _Refusal) -> None:
    """Refuse the handshake with an HTTP status where the server supports it (uvicorn does), else close 1008."""
    if "websocket.http.response" in scope.get("extensions", {}):
        body, headers = _body(refusal)
        await send({"type": "websocket.http.response.start", "status": refusal.status, "headers": headers})
        await send({"type": "websocket.http.response.body", "body": body})
    else:
        await send({"type": "websocket.close", "code": 1008, "reason": refusal.detail[:120]})


# -- 422 replies -------------------------------------------------------------------------------------------------
def _clip_text(text: str, limit: int = MAX_ECHO_CHARS) -> str:
    return text if len(text) <= limit else f"{text[:limit]}… ({len(text)} characters)"


def _clip_value(value: Any) -> Any:
    """`value` when its JSON is short, else the start of its JSON as a string saying how long it was."""
    encoded = jsonable_encoder(value)
    text = json.dumps(encoded, default=str)
    return encoded if len(text) <= MAX_ECHO_CHARS else _clip_text(text)


def bounded_errors(errors: Sequence[Any]) -> list[dict[str, Any]]:
    """Pydantic's error list with every echoed input, context value and location part cut to
    `MAX_ECHO_CHARS`, and at most `MAX_ERRORS` errors."""
    out: list[dict[str, Any]] = []
    for err in errors[:MAX_ERRORS]:
        e = dict(err)
        e["loc"] = [p if isinstance(p, int) else _clip_text(str(p), 100) for p in e.get("loc", ())]
        e["msg"] = _clip_text(str(e.get("msg", "")))
        if "input" in e:
            e["input"] = _clip_value(e["input"])
        if isinstance(e.get("ctx"), dict):
            e["ctx"] = {str(k)[:100]: _clip_value(v) for k, v in e["ctx"].items()}
        e.pop("url", None)
        out.append(e)
    if len(errors) > MAX_ERRORS:
        out.append(
            {"loc": ["body"], "msg": f"and {len(errors) - MAX_ERRORS} more errors", "type": "too_many_errors"}
        )
    return out


async def validation_error_handler(request: Request, exc: Exception) -> Response:
    """422 for a request that fails validation, echoing at most a few hundred bytes of the input."""
    assert isinstance(exc, RequestValidationError)
    # ASCII JSON: an echoed lone surrogate (invalid as UTF-8) must not turn the 422 into a 500
    body = json.dumps({"detail": bounded_errors(exc.errors())}, ensure_ascii=True, default=str)
    return Response(body, status_code=422, media_type="application/json")
