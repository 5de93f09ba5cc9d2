"""`/cameras`: list, one camera, change its settings, its latest image (JPEG encoded by the capture service)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Response

from web.deps import ApplianceDep, Authorized
from web.models import CameraOut, CameraSettingsIn, ErrorOut

router = APIRouter(prefix="/cameras", tags=["cameras"])
_ERRORS: dict[int | str, dict[str, object]] = {404: {"model": ErrorOut, "description": "No such camera."}}


@router.get("", summary="All cameras and their health", response_model=list[CameraOut])
def list_cameras(appliance: ApplianceDep) -> list[CameraOut]:
    return [CameraOut.model_validate(c) for c in appliance.capture.cameras()]


@router.get("/{camera_id}", summary="One camera", response_model=CameraOut, responses=_ERRORS)
def get_camera(camera_id: int, appliance: ApplianceDep) -> CameraOut:
    return CameraOut.model_validate(appliance.capture.camera(camera_id))


@router.patch(
    "/{camera_id}",
    summary="Change exposure, gain, frame rate (free-running cameras) or detection threshold",
    response_model=CameraOut,
    responses={
        **_ERRORS,
        409: {"model": ErrorOut, "description": "The camera did not apply the settings in time."},
        503: {
            "model": ErrorOut,
            "description": "The camera refused the settings (the previous ones restored).",
        },
        422: {
            "description": "Invalid body (a list of errors), or a setting outside this camera's own range "
            "(GET /cameras: setting_ranges; one message naming the field and the range).",
            "content": {
                "application/json": {
                    "schema": {
                        "anyOf": [
                            {"$ref": "#/components/schemas/HTTPValidationError"},
                            {"$ref": "#/components/schemas/ErrorOut"},
                        ]
                    }
                }
            },
        },
    },
    dependencies=[Authorized],
)
def patch_camera(
    camera_id: int,
    body: CameraSettingsIn,
    appliance: ApplianceDep,
    persist: Annotated[
        bool, Query(description="Also keep them in the state folder: applied again at the next start.")
    ] = False,
) -> CameraOut:
    settings = body.model_dump(exclude_none=True)
    return CameraOut.model_validate(appliance.capture.update_camera(camera_id, settings, persist))


@router.get(
    "/{camera_id}/image",
    summary="The camera's latest frame as JPEG",
    response_class=Response,
    responses={
        200: {"content": {"image/jpeg": {}}},
        **_ERRORS,
        503: {
            "model": ErrorOut,
            "description": "The capture is not running, or its node failed the request.",
        },
        504: {"model": ErrorOut, "description": "The capture node did not answer in time; try again."},
    },
)
def get_image(
    camera_id: int,
    appliance: ApplianceDep,
    quality: Annotated[int, Query(ge=10, le=100, description="JPEG quality.")] = 80,
) -> Response:
    return Response(appliance.capture.camera_jpeg(camera_id, quality), media_type="image/jpeg")
