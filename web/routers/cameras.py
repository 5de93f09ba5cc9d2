"""`/cameras`: list, one camera, change its settings, its latest image (JPEG encoded by the services)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Response

from web.deps import Authorized, ServicesDep
from web.models import CameraOut, CameraSettingsIn, ErrorOut

router = APIRouter(prefix="/cameras", tags=["cameras"])
_ERRORS: dict[int | str, dict[str, object]] = {404: {"model": ErrorOut, "description": "No such camera."}}


@router.get("", summary="All cameras and their health", response_model=list[CameraOut])
def list_cameras(services: ServicesDep) -> list[CameraOut]:
    return [CameraOut.model_validate(c) for c in services.cameras()]


@router.get("/{camera_id}", summary="One camera", response_model=CameraOut, responses=_ERRORS)
def get_camera(camera_id: int, services: ServicesDep) -> CameraOut:
    return CameraOut.model_validate(services.camera(camera_id))


@router.patch(
    "/{camera_id}",
    summary="Change exposure or gain",
    response_model=CameraOut,
    responses=_ERRORS,
    dependencies=[Authorized],
)
def patch_camera(camera_id: int, body: CameraSettingsIn, services: ServicesDep) -> CameraOut:
    return CameraOut.model_validate(services.update_camera(camera_id, body.model_dump(exclude_none=True)))


@router.get(
    "/{camera_id}/image",
    summary="The camera's latest frame as JPEG",
    response_class=Response,
    responses={200: {"content": {"image/jpeg": {}}}, **_ERRORS},
)
def get_image(
    camera_id: int,
    services: ServicesDep,
    quality: Annotated[int, Query(ge=10, le=100, description="JPEG quality.")] = 80,
) -> Response:
    return Response(services.camera_jpeg(camera_id, quality), media_type="image/jpeg")
