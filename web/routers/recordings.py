"""`/recordings`: start a take, stop it, list, get, download, delete and export takes."""

from __future__ import annotations

from fastapi import APIRouter, Response
from fastapi.responses import FileResponse

from web.deps import Authorized, ServicesDep
from web.models import ErrorOut, ExportIn, TakeIn, TakeOut

router = APIRouter(prefix="/recordings", tags=["recordings"])
_404: dict[int | str, dict[str, object]] = {404: {"model": ErrorOut, "description": "No such take."}}


@router.get("", summary="All takes", response_model=list[TakeOut])
def list_takes(services: ServicesDep) -> list[TakeOut]:
    return [TakeOut.model_validate(t) for t in services.takes()]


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
def start_take(body: TakeIn, services: ServicesDep) -> TakeOut:
    return TakeOut.model_validate(services.start_take(body.name))


@router.get("/{take_id}", summary="One take", response_model=TakeOut, responses=_404)
def get_take(take_id: str, services: ServicesDep) -> TakeOut:
    return TakeOut.model_validate(services.take(take_id))


@router.post(
    "/{take_id}/stop", summary="Stop a take and finalise its file", response_model=TakeOut, responses=_404,
    dependencies=[Authorized],
)  # fmt: skip
def stop_take(take_id: str, services: ServicesDep) -> TakeOut:
    return TakeOut.model_validate(services.stop_take(take_id))


@router.get(
    "/{take_id}/file",
    summary="Download the take's MCAP file",
    response_class=FileResponse,
    responses={200: {"content": {"application/octet-stream": {}}}, **_404},
)
def download_take(take_id: str, services: ServicesDep) -> FileResponse:
    path = services.take_file(take_id)
    return FileResponse(path, media_type="application/octet-stream", filename=path.name)


@router.delete(
    "/{take_id}", summary="Delete a take", status_code=204, responses=_404, dependencies=[Authorized]
)
def delete_take(take_id: str, services: ServicesDep) -> Response:
    services.delete_take(take_id)
    return Response(status_code=204)


@router.post(
    "/{take_id}/export",
    summary="Export a take to C3D, TRC or CSV and download it",
    response_class=FileResponse,
    responses={200: {"content": {"application/octet-stream": {}}}, **_404},
    dependencies=[Authorized],
)
def export_take(take_id: str, body: ExportIn, services: ServicesDep) -> FileResponse:
    path = services.export_take(take_id, body.format, body.include_predicted)
    return FileResponse(path, media_type="application/octet-stream", filename=path.name)
