"""``/machines/{id}/models``, ``/identify``, ``/improve``, ``/optimize-feed``: model versions
identified from stored runs, promotion, the closed improve loop and feed-optimised plans."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal

from fastapi import APIRouter
from pydantic import BaseModel, ConfigDict, Field, Strict, model_validator

from shared.units import M_PER_UM
from twin_server.api.deps import (
    ImproveDep,
    MachineIdPath,
    ModelsDep,
    SessionIdPath,
    VersionPath,
    WriteAccess,
)
from twin_server.api.schemas import Flag, KCe, ResourceId
from twin_server.planning import CompensationMode
from twin_server.services.models import IMPROVE_MAX_RUNS, ImproveRequest

router = APIRouter(prefix="/machines", tags=["models"])


class IdentifyRequest(BaseModel):
    """The runs to identify from: job ids, or the finished jobs overlapping a time range."""

    model_config = ConfigDict(extra="forbid", populate_by_name=True)

    job_ids: Annotated[list[ResourceId] | None, Field(max_length=1000)] = None
    time_from: Annotated[datetime | None, Field(alias="from")] = None
    time_to: Annotated[datetime | None, Field(alias="to")] = None
    promote: Flag = False

    @model_validator(mode="after")
    def _one_source(self) -> IdentifyRequest:
        has_jobs = bool(self.job_ids)
        has_range = self.time_from is not None or self.time_to is not None
        if has_jobs == has_range:
            raise ValueError("give either job_ids or a time range (from, to), not both or neither")
        return self


class ImproveBody(BaseModel):
    """Run the toolpath ``runs`` times, identifying and re-planning between runs."""

    model_config = ConfigDict(extra="forbid")

    toolpath_id: ResourceId
    runs: Annotated[int, Strict(), Field(ge=1, le=IMPROVE_MAX_RUNS)] = 3
    mode: Literal["mpcc", "mpcc+feedback"] = Field(
        "mpcc", description="a compensating mode: improve identifies the model MPCC uses"
    )
    k_ce: KCe = None
    learning: Flag = False


class FeedBody(BaseModel):
    """A plan whose feed is lowered locally so the twin predicts a TTP contour error within
    ``ttp_tolerance_um``."""

    model_config = ConfigDict(extra="forbid")

    toolpath_id: ResourceId
    ttp_tolerance_um: Annotated[float, Strict(), Field(ge=0.01, le=10_000)]
    k_ce: KCe = None


@router.get("/{machine_id}/models", summary="Model versions (0: the machine file)")
def list_models(machine_id: MachineIdPath, models: ModelsDep) -> list[dict[str, Any]]:
    return models.versions(machine_id)


@router.get("/{machine_id}/models/{version}", summary="One model version with its fit report")
def get_model(machine_id: MachineIdPath, version: VersionPath, models: ModelsDep) -> dict[str, Any]:
    return models.get(machine_id, version)


@router.post(
    "/{machine_id}/models/{version}/promote",
    dependencies=[WriteAccess],
    summary="Make a version the model of the machine's next plans (0: the machine file)",
)
def promote_model(
    machine_id: MachineIdPath, version: VersionPath, models: ModelsDep
) -> dict[str, Any]:
    return models.promote(machine_id, version)


@router.post(
    "/{machine_id}/identify",
    status_code=201,
    dependencies=[WriteAccess],
    summary="Identify Jm, Cm, fc per axis from stored runs; stores a new model version",
    description=(
        "Body: `job_ids`, or `from`/`to` (ISO times: the finished jobs overlapping the range); "
        "`promote` makes the new version the one new plans use. Parameters a run does not "
        "excite are reported as `not identifiable` and keep the previous model's value."
    ),
)
def identify(machine_id: MachineIdPath, body: IdentifyRequest, models: ModelsDep) -> dict[str, Any]:
    return models.identify(
        machine_id,
        job_ids=body.job_ids or None,
        time_from=body.time_from,
        time_to=body.time_to,
        promote=body.promote,
    )


@router.post(
    "/{machine_id}/improve",
    status_code=202,
    dependencies=[WriteAccess],
    summary="Closed loop: run, identify, re-plan with the new model, run again (background)",
)
def start_improve(
    machine_id: MachineIdPath, body: ImproveBody, improve: ImproveDep
) -> dict[str, Any]:
    return improve.start(
        ImproveRequest(
            machine_id=machine_id, toolpath_id=body.toolpath_id, runs=body.runs,
            mode=CompensationMode(body.mode),
            k_ce=body.k_ce, learning=body.learning,
        )
    )  # fmt: skip


@router.get("/{machine_id}/improve/{session_id}", summary="An improve session and its runs")
def get_improve_session(
    machine_id: MachineIdPath, session_id: SessionIdPath, improve: ImproveDep
) -> dict[str, Any]:
    return improve.get(machine_id, session_id)


@router.post(
    "/{machine_id}/optimize-feed",
    status_code=202,
    dependencies=[WriteAccess],
    summary="Plan with the feed lowered where the twin predicts the TTP tolerance is exceeded",
    description=(
        "Builds, in the background, a plan with the machine's current model (friction "
        "included); its `result.twin.feed` reports the predicted error and the added time. "
        "Run it with `POST /jobs {plan_id, mode: mpcc}`."
    ),
)
def optimize_feed(machine_id: MachineIdPath, body: FeedBody, models: ModelsDep) -> dict[str, Any]:
    plan_id = models.create_plan(
        machine_id,
        body.toolpath_id,
        k_ce=body.k_ce,
        tolerance_m=body.ttp_tolerance_um * M_PER_UM,
        background=True,
    )
    return models.plan(plan_id)
