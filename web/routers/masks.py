"""Reflection masks: `/masks` (every camera's; learn the static reflections from the next frame sets with the
volume empty; save them to the state folder) and `/cameras/{id}/mask` (read, replace or clear one camera's)."""

from __future__ import annotations

from fastapi import APIRouter

from web.deps import ApplianceDep, Authorized
from web.models import CameraMaskIn, CameraMaskOut, ErrorOut, MaskLearnIn, MaskLearningOut, MasksOut

router = APIRouter(tags=["masks"])
_404: dict[int | str, dict[str, object]] = {404: {"model": ErrorOut, "description": "No such camera."}}


@router.get(
    "/masks", summary="Every camera's reflection mask and the learning's state", response_model=MasksOut
)
def get_masks(appliance: ApplianceDep) -> MasksOut:
    return MasksOut.model_validate(appliance.masks.snapshot())


@router.get(
    "/cameras/{camera_id}/mask", summary="One camera's mask", response_model=CameraMaskOut, responses=_404
)
def get_mask(camera_id: int, appliance: ApplianceDep) -> CameraMaskOut:
    return CameraMaskOut.model_validate(appliance.masks.camera(camera_id))


@router.put(
    "/cameras/{camera_id}/mask",
    summary="Replace one camera's mask (applied from the next frame)",
    response_model=CameraMaskOut,
    responses=_404,
    dependencies=[Authorized],
)
def put_mask(camera_id: int, body: CameraMaskIn, appliance: ApplianceDep) -> CameraMaskOut:
    discs = [(d.x_px, d.y_px, d.r_px) for d in body.discs]
    return CameraMaskOut.model_validate(appliance.masks.set(camera_id, discs))


@router.delete(
    "/cameras/{camera_id}/mask",
    summary="Clear one camera's mask",
    response_model=CameraMaskOut,
    responses=_404,
    dependencies=[Authorized],
)
def clear_mask(camera_id: int, appliance: ApplianceDep) -> CameraMaskOut:
    return CameraMaskOut.model_validate(appliance.masks.clear(camera_id))


@router.post(
    "/masks/learn",
    summary="Mask static reflections: record frame sets with the volume empty, mask blobs that stay put",
    response_model=MaskLearningOut,
    dependencies=[Authorized],
    responses={409: {"model": ErrorOut, "description": "Already learning."}},
)
def learn_masks(appliance: ApplianceDep, body: MaskLearnIn | None = None) -> MaskLearningOut:
    opts = body or MaskLearnIn.model_validate({})
    return MaskLearningOut.model_validate(appliance.masks.learn(opts.frames, opts.margin_px))


@router.post(
    "/masks/save",
    summary="Save every mask to the state folder (loaded at the next start)",
    response_model=MasksOut,
    dependencies=[Authorized],
)
def save_masks(appliance: ApplianceDep) -> MasksOut:
    return MasksOut.model_validate(appliance.masks.save())
