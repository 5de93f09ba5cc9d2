"""`/calibration`: capture a wand wave from the live cameras, solve it with progress, report, apply the rig."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from web.deps import Authorized, ServicesDep
from web.models import (
    CalibrationAppliedOut,
    CalibrationReportOut,
    CalibrationSolveIn,
    CalibrationStatusOut,
    ErrorOut,
)

router = APIRouter(prefix="/calibration", tags=["calibration"])
_CONFLICT: dict[int | str, dict[str, Any]] = {
    409: {"model": ErrorOut, "description": "Not possible in the current calibration state."}
}


@router.get("/status", summary="Calibration state and progress", response_model=CalibrationStatusOut)
def status(services: ServicesDep) -> CalibrationStatusOut:
    return CalibrationStatusOut.model_validate(services.calibration.status())


@router.post(
    "/wand/start",
    summary="Start capturing the wand wave",
    response_model=CalibrationStatusOut,
    dependencies=[Authorized],
    responses=_CONFLICT,
)
def wand_start(services: ServicesDep) -> CalibrationStatusOut:
    return CalibrationStatusOut.model_validate(services.calibration.start_capture())


@router.post(
    "/wand/stop",
    summary="Stop capturing the wand wave",
    response_model=CalibrationStatusOut,
    dependencies=[Authorized],
    responses=_CONFLICT,
)
def wand_stop(services: ServicesDep) -> CalibrationStatusOut:
    return CalibrationStatusOut.model_validate(services.calibration.stop_capture())


@router.post(
    "/wand/solve",
    summary="Solve the captured wave in the background (poll /calibration/status)",
    response_model=CalibrationStatusOut,
    dependencies=[Authorized],
    responses=_CONFLICT,
)
def wand_solve(services: ServicesDep, body: CalibrationSolveIn | None = None) -> CalibrationStatusOut:
    opts = body or CalibrationSolveIn.model_validate({})
    return CalibrationStatusOut.model_validate(
        services.calibration.solve(opts.use_initial_poses, opts.refine_intrinsics)
    )


@router.get("/report", summary="Quality report of the last solve", response_model=CalibrationReportOut)
def report(services: ServicesDep) -> CalibrationReportOut:
    return CalibrationReportOut(report=services.calibration.report())


@router.post(
    "/apply",
    summary="Make the solved rig the live rig",
    response_model=CalibrationAppliedOut,
    dependencies=[Authorized],
    responses=_CONFLICT,
)
def apply(services: ServicesDep) -> CalibrationAppliedOut:
    return CalibrationAppliedOut(applied=True, summary=services.calibration.apply())
