"""`/calibration`: capture a wand wave from the live cameras, solve it with progress, report, apply the rig."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from web.deps import ApplianceDep, Authorized
from web.models import (
    CalibrationAppliedOut,
    CalibrationCoverageOut,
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
def status(appliance: ApplianceDep) -> CalibrationStatusOut:
    return CalibrationStatusOut.model_validate(appliance.calibration.status())


@router.post(
    "/wand/start",
    summary="Start capturing the wand wave",
    response_model=CalibrationStatusOut,
    dependencies=[Authorized],
    responses=_CONFLICT,
)
def wand_start(appliance: ApplianceDep) -> CalibrationStatusOut:
    return CalibrationStatusOut.model_validate(appliance.calibration.start_capture())


@router.post(
    "/wand/stop",
    summary="Stop capturing the wand wave",
    response_model=CalibrationStatusOut,
    dependencies=[Authorized],
    responses=_CONFLICT,
)
def wand_stop(appliance: ApplianceDep) -> CalibrationStatusOut:
    return CalibrationStatusOut.model_validate(appliance.calibration.stop_capture())


@router.post(
    "/wand/solve",
    summary="Solve the captured wave in the background (poll /calibration/status)",
    response_model=CalibrationStatusOut,
    dependencies=[Authorized],
    responses=_CONFLICT,
)
def wand_solve(appliance: ApplianceDep, body: CalibrationSolveIn | None = None) -> CalibrationStatusOut:
    opts = body or CalibrationSolveIn.model_validate({})
    return CalibrationStatusOut.model_validate(
        appliance.calibration.solve(opts.use_initial_poses, opts.refine_intrinsics)
    )


@router.get(
    "/coverage",
    summary="Where the wand has been in each camera's image (a heat map per camera)",
    response_model=CalibrationCoverageOut,
)
def coverage(appliance: ApplianceDep) -> CalibrationCoverageOut:
    return CalibrationCoverageOut.model_validate(appliance.calibration.coverage())


@router.get("/report", summary="Quality report of the last solve", response_model=CalibrationReportOut)
def report(appliance: ApplianceDep) -> CalibrationReportOut:
    return CalibrationReportOut(report=appliance.calibration.report())


@router.post(
    "/apply",
    summary="Make the solved rig the live rig",
    response_model=CalibrationAppliedOut,
    dependencies=[Authorized],
    responses=_CONFLICT,
)
def apply(appliance: ApplianceDep) -> CalibrationAppliedOut:
    return CalibrationAppliedOut.model_validate(appliance.calibration.apply())
