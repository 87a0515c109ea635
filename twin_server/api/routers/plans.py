"""Plans: ``POST /toolpaths/{id}/plans`` (interpolation + compensation in the background),
``GET /plans/{id}`` (progress, predicted contour error with and without compensation),
``GET /plans/{id}/commands`` (the planned command records)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from twin_server.api.deps import (
    DB_INT_MAX,
    FieldsQuery,
    FromCycleQuery,
    PlanIdPath,
    PlansDep,
    SettingsDep,
    ToCycleQuery,
    ToolpathIdPath,
    WriteAccess,
    cycle_range,
    field_names,
)
from twin_server.api.schemas import COMMAND_FIELDS, CommandsBody, ErrorBody, PlanBody, PlanCreate

router = APIRouter(tags=["plans"])


@router.post(
    "/toolpaths/{toolpath_id}/plans",
    status_code=202,
    dependencies=[WriteAccess],
    summary="Plan a toolpath (background job)",
)
def create_plan(toolpath_id: ToolpathIdPath, body: PlanCreate, plans: PlansDep) -> PlanBody:
    plan_id = plans.create(toolpath_id, body.machine_id, body.recipe(), k_ce=body.k_ce)
    return PlanBody.of(plans.record(plan_id))


@router.get("/plans/{plan_id}", summary="A plan: state, progress, predicted figures, critical K_ce")
def get_plan(plan_id: PlanIdPath, plans: PlansDep) -> PlanBody:
    return PlanBody.of(plans.record(plan_id))


@router.get(
    "/plans/{plan_id}/commands",
    responses={409: {"model": ErrorBody, "description": "The plan is not done (yet)"}},
    summary="Planned command records of a cycle range (JSON, SI)",
    description=(
        "Fields are the contract's ST_TwinCommand members (docs/ads-interface.md): fAxisCmd "
        "(interpolated), fAxisPrecomp (pre-compensated), fTipRef, fOriRef; SI units. `from` "
        "inclusive, `to` exclusive (clipped to the plan), every `every`-th cycle. 409 until the "
        "plan is done."
    ),
)
def get_commands(
    plan_id: PlanIdPath,
    plans: PlansDep,
    settings: SettingsDep,
    from_cycle: FromCycleQuery = 0,
    to_cycle: ToCycleQuery = None,
    every: Annotated[int, Query(ge=1, le=DB_INT_MAX, description="every n-th cycle")] = 1,
    fields: FieldsQuery = None,
) -> CommandsBody:
    names = field_names(fields, COMMAND_FIELDS, "command")
    if to_cycle is not None:
        cycle_range(from_cycle, to_cycle, 0)  # to before from: 422
    commands = plans.commands(
        plan_id, from_cycle, to_cycle, every=every, max_records=settings.max_sample_query_cycles
    )
    return CommandsBody.of(commands, names)
