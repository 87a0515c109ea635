"""Plans: ``POST /toolpaths/{id}/plans`` (interpolation + MPCC in the background),
``GET /plans/{id}`` (progress, predicted contour error with and without MPCC),
``GET /plans/{id}/commands`` (the planned command records)."""

from __future__ import annotations

from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Query
from pydantic import BaseModel, ConfigDict, Field

from shared.ads_contract import COMMAND_DTYPE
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
from twin_server.api.schemas import Flag, KCe, ResourceId
from twin_server.planning import CompensationKind, PlanRecipe
from twin_server.services.errors import FieldError

router = APIRouter(tags=["plans"])


class PlanCreate(BaseModel):
    """A plan of the toolpath for a machine; ``k_ce`` only for the critical-gain warning."""

    model_config = ConfigDict(extra="forbid")

    machine_id: ResourceId
    mpcc: Flag = Field(True, description="pre-compensate (false: the interpolated commands)")
    compensation: CompensationKind | None = Field(
        None,
        description="constrained (default with mpcc: the command limits as constraints), "
        "mpcc (the paper's unconstrained closed form, for comparison) or none",
    )
    friction: Flag = Field(True, description="compensate the model's Coulomb friction")
    k_ce: KCe = None

    def recipe(self) -> PlanRecipe:
        kind = self.compensation
        if kind is None:
            kind = CompensationKind.CONSTRAINED if self.mpcc else CompensationKind.NONE
        elif (kind is CompensationKind.NONE) == self.mpcc:
            raise FieldError(
                f"body.compensation: {kind.value} contradicts mpcc {self.mpcc}",
                where="body.compensation",
            )
        return PlanRecipe(compensation=kind, friction=self.friction and kind.value != "none")


@router.post(
    "/toolpaths/{toolpath_id}/plans",
    status_code=202,
    dependencies=[WriteAccess],
    summary="Plan a toolpath (background job)",
)
def create_plan(toolpath_id: ToolpathIdPath, body: PlanCreate, plans: PlansDep) -> dict[str, Any]:
    plan_id = plans.create(toolpath_id, body.machine_id, body.recipe(), k_ce=body.k_ce)
    return plans.get(plan_id)


@router.get("/plans/{plan_id}", summary="A plan: state, progress, predicted figures, critical K_ce")
def get_plan(plan_id: PlanIdPath, plans: PlansDep) -> dict[str, Any]:
    return plans.get(plan_id)


COMMAND_FIELDS = tuple(n for n in COMMAND_DTYPE.names or () if n != "nReserved")


@router.get(
    "/plans/{plan_id}/commands",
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
) -> dict[str, Any]:
    names = field_names(fields, COMMAND_FIELDS, "command")
    if to_cycle is not None:
        cycle_range(from_cycle, to_cycle, 0)  # to before from: 422
    plan = plans.load(plan_id)
    stop = plan.cycles if to_cycle is None else min(to_cycle, plan.cycles)
    start = min(from_cycle, stop)
    limit = settings.max_sample_query_cycles
    if (stop - start) // every > limit:
        raise FieldError(
            f"query.every: a range of {(stop - start) // every} records exceeds {limit} "
            "(setting TWIN_MAX_SAMPLE_QUERY_CYCLES; raise `every`)",
            where="query.every",
        )
    rec = plan.command_records(start, stop)[::every]
    return {
        "plan_id": plan_id,
        "from": start,
        "to": stop,
        "every": every,
        "cycles": plan.cycles,
        "count": int(rec.shape[0]),
        "data": {n: np.asarray(rec[n]).tolist() for n in names},
    }
