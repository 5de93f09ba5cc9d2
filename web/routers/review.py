"""`/rig` and `/recordings/{id}/replay`: what the operator page's views read besides the live stream (the
rig in use for camera frusta and reprojections, a take's fused markers and rigid bodies for replay)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from web.deps import ApplianceDep
from web.models import ErrorOut, RigOut, TakeReplayOut

router = APIRouter(tags=["review"])


@router.get("/rig", summary="The rig in use (cameras' intrinsics and poses)", response_model=RigOut)
def get_rig(appliance: ApplianceDep) -> RigOut:
    return RigOut.model_validate(appliance.review.rig())


@router.get(
    "/recordings/{take_id}/replay",
    summary="A take's fused markers and rigid bodies, frame by frame, for replay",
    response_model=TakeReplayOut,
    responses={
        404: {"model": ErrorOut, "description": "No such take."},
        409: {"model": ErrorOut, "description": "The take is still recording; stop it first."},
    },
)
def replay_take(
    take_id: str,
    appliance: ApplianceDep,
    max_frames: Annotated[int, Query(ge=10, le=20_000, description="Most frames to return.")] = 5000,
) -> TakeReplayOut:
    return TakeReplayOut.model_validate(appliance.review.replay(take_id, max_frames))
