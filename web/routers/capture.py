"""`/capture`: start and stop the cameras and the live pipeline."""

from __future__ import annotations

from fastapi import APIRouter

from web.deps import ApplianceDep, Authorized
from web.models import CaptureOut, ErrorOut

router = APIRouter(prefix="/capture", tags=["capture"])


@router.get("", summary="Capture state", response_model=CaptureOut)
def get_capture(appliance: ApplianceDep) -> CaptureOut:
    return CaptureOut.model_validate(appliance.capture.status())


@router.post(
    "/start",
    summary="Open the cameras and stream",
    response_model=CaptureOut,
    dependencies=[Authorized],
    responses={
        503: {"model": ErrorOut, "description": "The capture system could not start (a driver failed)."}
    },
)
def start_capture(appliance: ApplianceDep) -> CaptureOut:
    return CaptureOut.model_validate(appliance.capture.start())


@router.post(
    "/stop",
    summary="Stop the cameras",
    response_model=CaptureOut,
    dependencies=[Authorized],
    responses={409: {"model": ErrorOut, "description": "A take is recording."}},
)
def stop_capture(appliance: ApplianceDep) -> CaptureOut:
    return CaptureOut.model_validate(appliance.capture.stop())
