"""`/calibration/ground`: set the floor and origin with the L-frame lying on it (the moved rig is made live)."""

from __future__ import annotations

from fastapi import APIRouter

from calibration.ground import LFrameSpec
from web.deps import ApplianceDep, Authorized
from web.models import ErrorOut, GroundIn, GroundStatusOut

router = APIRouter(prefix="/calibration/ground", tags=["calibration"])


@router.get("", summary="Setting the floor: state and result", response_model=GroundStatusOut)
def ground_status(appliance: ApplianceDep) -> GroundStatusOut:
    return GroundStatusOut.model_validate(appliance.ground.status())


@router.post(
    "",
    summary="Record the L-frame on the floor and set floor and origin from it",
    response_model=GroundStatusOut,
    dependencies=[Authorized],
    responses={409: {"model": ErrorOut, "description": "Already recording the L-frame."}},
)
def set_ground(appliance: ApplianceDep, body: GroundIn | None = None) -> GroundStatusOut:
    opts = body or GroundIn.model_validate({})
    spec = LFrameSpec(opts.long_mm, opts.short_mm, opts.mid_mm, opts.height_mm)
    return GroundStatusOut.model_validate(appliance.ground.start(opts.frames, spec))
