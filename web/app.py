"""The web application: `create_app(services)` builds the FastAPI app (REST under /api/v1, the live WebSocket,
the page at /) on top of one `appliance.services.Services`.

Owns the app's lifespan (starts the services on startup and finalises them — the take included — on shutdown),
the mapping of appliance errors to HTTP status codes with a message, and serving `web/static`. NOT here: any
OpenCV, serial or numpy work (handlers call the services), the routes themselves (`web/routers`).
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from importlib import resources
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles
from starlette.concurrency import run_in_threadpool

from appliance.services import ConflictError, DiskFullError, Services
from mvcap import __version__
from mvcap.errors import ConfigError, DriverError, MvcapError
from web.routers import calibration, cameras, capture, config, health, live, markers, recordings

API_PREFIX = "/api/v1"


def _status_for(err: Exception) -> int:
    if isinstance(err, LookupError):
        return 404
    if isinstance(err, ConflictError):
        return 409
    if isinstance(err, DiskFullError):
        return 507
    if isinstance(err, ConfigError | ValueError):
        return 400
    if isinstance(err, TimeoutError):
        return 504
    if isinstance(err, DriverError):
        return 503
    return 409  # any other MvcapError: the request cannot be done in the current state


async def _mvcap_error(request: Request, err: Exception) -> JSONResponse:
    return JSONResponse({"detail": str(err)}, status_code=_status_for(err))


def static_dir() -> Path:
    return Path(str(resources.files("web").joinpath("static")))


def create_app(services: Services, *, manage_lifecycle: bool = True) -> FastAPI:
    """The app for `services`. With `manage_lifecycle` the lifespan starts and closes them."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        if manage_lifecycle:
            await run_in_threadpool(services.start)
        try:
            yield
        finally:
            if manage_lifecycle:
                await run_in_threadpool(services.close)

    app = FastAPI(
        title="mvcap",
        version=__version__,
        description="Optical motion capture appliance: cameras, live fused markers, takes (MCAP) and exports.",
        lifespan=lifespan,
    )
    app.state.services = services
    app.add_exception_handler(MvcapError, _mvcap_error)
    for router in (health, cameras, capture, recordings, markers, config, calibration, live):
        app.include_router(router.router, prefix=API_PREFIX)
    app.mount("/", StaticFiles(directory=static_dir(), html=True), name="static")
    return app
