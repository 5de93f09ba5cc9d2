"""`/recordings`: start a take, stop it, list, get, rename, download, delete and export takes."""

from __future__ import annotations

from fastapi import APIRouter, Response
from fastapi.responses import FileResponse

from web.deps import ApplianceDep, Authorized
from web.models import ErrorOut, ExportIn, TakeIn, TakeOut

router = APIRouter(prefix="/recordings", tags=["recordings"])
_404: dict[int | str, dict[str, object]] = {404: {"model": ErrorOut, "description": "No such take."}}
_404_409: dict[int | str, dict[str, object]] = {
    **_404,
    409: {
        "model": ErrorOut,
        "description": "Not possible in the take's state (recording, or already stopped).",
    },
}


@router.get("", summary="All takes", response_model=list[TakeOut])
def list_takes(appliance: ApplianceDep) -> list[TakeOut]:
    return [TakeOut.model_validate(t) for t in appliance.takes.list()]


@router.post(
    "",
    summary="Start a take (and capture, if it is not running)",
    response_model=TakeOut,
    status_code=201,
    dependencies=[Authorized],
    responses={
        409: {"model": ErrorOut, "description": "A take is already recording."},
        507: {"model": ErrorOut, "description": "Not enough free disk space."},
    },
)
def start_take(body: TakeIn, appliance: ApplianceDep) -> TakeOut:
    return TakeOut.model_validate(appliance.takes.start(body.name))


@router.get("/{take_id}", summary="One take", response_model=TakeOut, responses=_404)
def get_take(take_id: str, appliance: ApplianceDep) -> TakeOut:
    return TakeOut.model_validate(appliance.takes.get(take_id))


@router.post(
    "/{take_id}/stop", summary="Stop a take and finalise its file", response_model=TakeOut, responses=_404_409,
    dependencies=[Authorized],
)  # fmt: skip
def stop_take(take_id: str, appliance: ApplianceDep) -> TakeOut:
    return TakeOut.model_validate(appliance.takes.stop(take_id))


@router.get(
    "/{take_id}/file",
    summary="Download the take's MCAP file",
    response_class=FileResponse,
    responses={
        200: {"content": {"application/octet-stream": {}}},
        **_404,
        409: {"model": ErrorOut, "description": "The take is still recording; stop it first."},
    },
)
def download_take(take_id: str, appliance: ApplianceDep) -> FileResponse:
    path = appliance.takes.file(take_id)
    return FileResponse(path, media_type="application/octet-stream", filename=path.name)


@router.patch(
    "/{take_id}",
    summary="Rename a take",
    response_model=TakeOut,
    responses=_404_409,
    dependencies=[Authorized],
)
def rename_take(take_id: str, body: TakeIn, appliance: ApplianceDep) -> TakeOut:
    return TakeOut.model_validate(appliance.takes.rename(take_id, body.name))


@router.delete(
    "/{take_id}", summary="Delete a take", status_code=204, responses=_404_409, dependencies=[Authorized]
)
def delete_take(take_id: str, appliance: ApplianceDep) -> Response:
    appliance.takes.delete(take_id)
    return Response(status_code=204)


@router.post(
    "/{take_id}/export",
    summary="Export a take to C3D, TRC or CSV and download it",
    response_class=FileResponse,
    responses={200: {"content": {"application/octet-stream": {}}}, **_404_409},
    dependencies=[Authorized],
)
def export_take(take_id: str, body: ExportIn, appliance: ApplianceDep) -> FileResponse:
    path = appliance.takes.export(take_id, body.format, body.include_predicted)
    return FileResponse(path, media_type="application/octet-stream", filename=path.name)
