"""`/health` and `/status`: liveness and everything the operator watches."""

from __future__ import annotations

from fastapi import APIRouter

from web.deps import ServicesDep
from web.models import HealthOut, StatusOut

router = APIRouter(tags=["status"])


@router.get("/health", summary="Liveness", response_model=HealthOut)
def get_health(services: ServicesDep) -> HealthOut:
    return HealthOut.model_validate(services.health())


@router.get(
    "/status", summary="State, rates, latency, trigger and per-camera health", response_model=StatusOut
)
def get_status(services: ServicesDep) -> StatusOut:
    return StatusOut.model_validate(services.status())
