"""`/health` and `/status`: liveness and everything the operator watches."""

from __future__ import annotations

from fastapi import APIRouter

from web.deps import ApplianceDep
from web.models import HealthOut, StatusOut

router = APIRouter(tags=["status"])


@router.get("/health", summary="Liveness", response_model=HealthOut)
def get_health(appliance: ApplianceDep) -> HealthOut:
    return HealthOut.model_validate(appliance.status.health())


@router.get(
    "/status", summary="State, rates, latency, trigger and per-camera health", response_model=StatusOut
)
def get_status(appliance: ApplianceDep) -> StatusOut:
    return StatusOut.model_validate(appliance.status.status())
