"""`/markers/latest`: the last fused frame."""

from __future__ import annotations

from fastapi import APIRouter

from web.deps import ApplianceDep
from web.models import ErrorOut, MarkersOut

router = APIRouter(prefix="/markers", tags=["markers"])


@router.get(
    "/latest",
    summary="The latest fused markers",
    response_model=MarkersOut,
    response_model_by_alias=True,
    responses={404: {"model": ErrorOut, "description": "Nothing fused yet."}},
)
def latest(appliance: ApplianceDep) -> MarkersOut:
    return MarkersOut.model_validate(appliance.live.latest_markers())
