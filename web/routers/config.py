"""`/config`: the running configuration, token redacted."""

from __future__ import annotations

from fastapi import APIRouter

from web.deps import ApplianceDep
from web.models import ConfigOut

router = APIRouter(prefix="/config", tags=["config"])


@router.get("", summary="The running configuration (token redacted)", response_model=ConfigOut)
def get_config(appliance: ApplianceDep) -> ConfigOut:
    return ConfigOut.model_validate(appliance.config)
