"""``/machines/{id}/models``, ``/identify``, ``/improve``, ``/optimize-feed``: model versions
identified from stored runs, promotion, the closed improve loop and feed-optimised plans."""

from __future__ import annotations

from fastapi import APIRouter

from twin_server.api.deps import (
    ImproveDep,
    MachineIdPath,
    ModelsDep,
    SessionIdPath,
    VersionPath,
    WriteAccess,
)
from twin_server.api.schemas import (
    FeedBody,
    IdentifyRequest,
    ImproveBody,
    ImproveSessionBody,
    ModelVersionBody,
    ModelVersionItem,
    PlanBody,
)

router = APIRouter(prefix="/machines", tags=["models"])


@router.get("/{machine_id}/models", summary="Model versions (0: the machine file)")
def list_models(machine_id: MachineIdPath, models: ModelsDep) -> list[ModelVersionItem]:
    return [ModelVersionItem.of(v) for v in models.versions(machine_id)]


@router.get("/{machine_id}/models/{version}", summary="One model version with its fit report")
def get_model(
    machine_id: MachineIdPath, version: VersionPath, models: ModelsDep
) -> ModelVersionBody:
    return ModelVersionBody.of(models.get(machine_id, version))


@router.post(
    "/{machine_id}/models/{version}/promote",
    dependencies=[WriteAccess],
    summary="Make a version the model of the machine's next plans (0: the machine file)",
)
def promote_model(
    machine_id: MachineIdPath, version: VersionPath, models: ModelsDep
) -> ModelVersionBody:
    return ModelVersionBody.of(models.promote(machine_id, version))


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
def identify(
    machine_id: MachineIdPath, body: IdentifyRequest, models: ModelsDep
) -> ModelVersionBody:
    version = models.identify(
        machine_id,
        job_ids=body.job_ids or None,
        time_from=body.time_from,
        time_to=body.time_to,
        promote=body.promote,
    )
    return ModelVersionBody.of(version)


@router.post(
    "/{machine_id}/improve",
    status_code=202,
    dependencies=[WriteAccess],
    summary="Closed loop: run, identify, re-plan with the new model, run again (background)",
)
def start_improve(
    machine_id: MachineIdPath, body: ImproveBody, improve: ImproveDep
) -> ImproveSessionBody:
    return ImproveSessionBody.model_validate(improve.start(body.request(machine_id)))


@router.get("/{machine_id}/improve/{session_id}", summary="An improve session and its runs")
def get_improve_session(
    machine_id: MachineIdPath, session_id: SessionIdPath, improve: ImproveDep
) -> ImproveSessionBody:
    return ImproveSessionBody.model_validate(improve.get(machine_id, session_id))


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
def optimize_feed(machine_id: MachineIdPath, body: FeedBody, models: ModelsDep) -> PlanBody:
    plan_id = models.create_plan(
        machine_id,
        body.toolpath_id,
        k_ce=body.k_ce,
        tolerance_m=body.ttp_tolerance_m,
        background=True,
    )
    return PlanBody.of(models.plan(plan_id))
