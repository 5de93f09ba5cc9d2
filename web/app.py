"""The web application: `create_app(appliance)` builds the FastAPI app (REST under /api/v1, the live WebSocket,
the page at /) on top of one `appliance.compose.Appliance`.

Owns the app's lifespan (starts the appliance on startup and closes it — the take finalised — on shutdown),
the mapping of appliance errors to HTTP status codes with a message, serving `web/static`, and putting the edge
defences of `web.security` (Host, Origin, body size, content type, token) in front of everything. NOT here: any
OpenCV, serial or numpy work (handlers call the services), the routes themselves (`web/routers`).
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from importlib import resources
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import JSONResponse
from fastapi.routing import APIRoute
from fastapi.staticfiles import StaticFiles
from starlette.concurrency import run_in_threadpool
from starlette.routing import Match, Mount
from starlette.types import Scope

from appliance.compose import Appliance
from appliance.takes import DiskFullError
from mvcap import __version__
from mvcap.errors import ConfigError, ConflictError, DriverError, MvcapError, SettingRangeError
from web.openapi import EDGE_RESPONSES, declare_json_posts, method_not_allowed
from web.routers import (
    calibration,
    cameras,
    capture,
    config,
    ground,
    health,
    live,
    markers,
    masks,
    recordings,
    review,
    rigid_bodies,
)
from web.security import SecurityMiddleware, SecurityPolicy, validation_error_handler

API_PREFIX = "/api/v1"


class _PageMount(Mount):
    """The static page at /, which leaves /api/* to the API routes (a wrong method there gets the route's 405
    with its `Allow`, an unknown path a JSON 404), instead of answering every path and method itself."""

    def matches(self, scope: Scope) -> tuple[Match, Scope]:
        if str(scope.get("path", "")).startswith(API_PREFIX + "/"):
            return Match.NONE, {}
        return super().matches(scope)


def _status_for(err: Exception) -> int:
    if isinstance(err, LookupError):
        return 404
    if isinstance(err, ConflictError):
        return 409
    if isinstance(err, DiskFullError):
        return 507
    if isinstance(err, SettingRangeError):
        return 422
    if isinstance(err, ConfigError | ValueError):
        return 400
    if isinstance(err, TimeoutError):
        return 504
    if isinstance(err, DriverError):
        return 503
    return 409  # any other MvcapError: the request cannot be done in the current state


async def _mvcap_error(request: Request, err: Exception) -> JSONResponse:
    return JSONResponse({"detail": str(err)}, status_code=_status_for(err))


def _operation_id(route: APIRoute) -> str:
    """A route's OpenAPI operationId: its handler's name (`start_take`), which generated clients turn into
    their function names (FastAPI's default appends the path and method: `start_take_api_v1_recordings_post`)."""
    return route.name


def static_dir() -> Path:
    return Path(str(resources.files("web").joinpath("static")))


def create_app(appliance: Appliance, *, manage_lifecycle: bool = True) -> FastAPI:
    """The app for `appliance`. With `manage_lifecycle` the lifespan starts and closes it."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        if manage_lifecycle:
            await run_in_threadpool(appliance.start)
        try:
            yield
        finally:
            if manage_lifecycle:
                await run_in_threadpool(appliance.close)

    app = FastAPI(
        title="mvcap",
        version=__version__,
        description="Optical motion capture appliance: cameras, live fused markers, takes (MCAP) and exports.",
        lifespan=lifespan,
        generate_unique_id_function=_operation_id,
    )
    app.state.appliance = appliance
    app.add_exception_handler(MvcapError, _mvcap_error)
    app.add_exception_handler(RequestValidationError, validation_error_handler)
    app.add_exception_handler(405, method_not_allowed)
    declare_json_posts(app)
    server = appliance.config.server
    if server.cors_origins:  # inside SecurityMiddleware: only checked requests reach it
        app.add_middleware(
            CORSMiddleware,
            allow_origins=server.cors_origins,
            allow_methods=["GET", "POST", "PATCH", "DELETE"],
            allow_headers=["Authorization", "Content-Type"],
        )
    app.add_middleware(  # outermost: runs first
        SecurityMiddleware, policy=SecurityPolicy.from_config(server), routes=app.router.routes
    )
    for router in (health, cameras, capture, recordings, review, markers, rigid_bodies, masks, config,
                   calibration, ground, live):  # fmt: skip
        app.include_router(router.router, prefix=API_PREFIX, responses=EDGE_RESPONSES)
    app.router.routes.append(_PageMount("/", StaticFiles(directory=static_dir(), html=True), name="static"))
    return app
