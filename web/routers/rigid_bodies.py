"""`/rigid-bodies`: the rigid bodies (definitions and latest 6-DOF poses), and defining one from a sphere."""

from __future__ import annotations

from fastapi import APIRouter, status

from web.deps import ApplianceDep, Authorized
from web.models import ErrorOut, RigidBodiesOut, RigidBodyDefinedOut, RigidBodyIn

router = APIRouter(prefix="/rigid-bodies", tags=["rigid bodies"])


@router.get("", summary="Rigid bodies: definitions and latest poses", response_model=RigidBodiesOut)
def get_rigid_bodies(appliance: ApplianceDep) -> RigidBodiesOut:
    return RigidBodiesOut.model_validate(appliance.rigid_bodies.snapshot())


@router.post(
    "",
    summary="Define a rigid body from the markers now inside a sphere",
    response_model=RigidBodyDefinedOut,
    status_code=status.HTTP_201_CREATED,
    dependencies=[Authorized],
    responses={
        404: {"model": ErrorOut, "description": "Nothing fused yet."},
        409: {
            "model": ErrorOut,
            "description": "A body of that name exists, or fewer than 3 measured markers are inside the sphere now, "
            "or their layout is degenerate.",
        },
    },
)
def define_rigid_body(body: RigidBodyIn, appliance: ApplianceDep) -> RigidBodyDefinedOut:
    defined = appliance.rigid_bodies.define_from_sphere(
        body.name, body.centre_mm, body.radius_mm, body.origin_marker
    )
    return RigidBodyDefinedOut.model_validate(defined)
