"""`/config`: the running configuration, token redacted."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from web.deps import ServicesDep

router = APIRouter(prefix="/config", tags=["config"])


@router.get("", summary="The running configuration (token redacted)")
def get_config(services: ServicesDep) -> dict[str, Any]:
    return services.config_dict()
