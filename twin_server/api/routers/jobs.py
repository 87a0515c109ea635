"""``/jobs``: run a toolpath or plan on a machine, follow it, cancel it, read its samples and
its plotting trace."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query
from fastapi.responses import Response

from twin_server.api.deps import (
    FieldsQuery,
    FromCycleQuery,
    JobIdPath,
    JobsDep,
    SettingsDep,
    ToCycleQuery,
    WriteAccess,
    cycle_range,
    field_names,
)
from twin_server.api.schemas import (
    JobBody,
    JobCreate,
    SampleFormat,
    SamplesBody,
    TraceBody,
    samples_csv,
)
from twin_server.services.errors import FieldError
from twin_server.services.jobs import SAMPLE_FIELDS

router = APIRouter(prefix="/jobs", tags=["jobs"])


@router.post(
    "",
    status_code=201,
    dependencies=[WriteAccess],
    summary="Start a job (409 if the machine is busy)",
)
def create_job(body: JobCreate, jobs: JobsDep) -> JobBody:
    return JobBody.model_validate(jobs.create(body.request()))


@router.get("", summary="Jobs, newest first")
def list_jobs(jobs: JobsDep, limit: Annotated[int, Query(ge=1, le=1000)] = 200) -> list[JobBody]:
    return [JobBody.model_validate(doc) for doc in jobs.list(limit)]


@router.get("/{job_id}", summary="One job: state, progress, gaps, report")
def get_job(job_id: JobIdPath, jobs: JobsDep) -> JobBody:
    return JobBody.model_validate(jobs.get(job_id))


@router.post(
    "/{job_id}/cancel", dependencies=[WriteAccess], summary="Bring the machine to a controlled stop"
)
def cancel_job(job_id: JobIdPath, jobs: JobsDep) -> JobBody:
    return JobBody.model_validate(jobs.cancel(job_id))


@router.get(
    "/{job_id}/samples",
    response_model=SamplesBody,
    responses={200: {"content": {"text/csv": {}}, "description": "JSON, or CSV with format=csv"}},
    summary="Measured samples of a cycle range (JSON or CSV)",
    description=(
        "Fields are the contract's ST_TwinSample members (docs/ads-interface.md), SI units. "
        "`from` inclusive, `to` exclusive."
    ),
)
def get_samples(
    job_id: JobIdPath,
    jobs: JobsDep,
    settings: SettingsDep,
    from_cycle: FromCycleQuery = 0,
    to_cycle: ToCycleQuery = None,
    fields: FieldsQuery = None,
    format: SampleFormat = SampleFormat.JSON,
) -> SamplesBody | Response:
    names = field_names(fields, SAMPLE_FIELDS, "sample")
    limit = settings.max_sample_query_cycles
    from_cycle, to_cycle = cycle_range(from_cycle, to_cycle, limit)
    if to_cycle - from_cycle > limit:
        raise FieldError(
            f"query.to: a range of {to_cycle - from_cycle} cycles exceeds {limit} "
            "(setting TWIN_MAX_SAMPLE_QUERY_CYCLES)",
            where="query.to",
        )
    rec = jobs.samples(job_id, from_cycle, to_cycle)
    if format is SampleFormat.CSV:
        return Response(
            samples_csv(rec, names),
            media_type="text/csv",
            headers={"Content-Disposition": f'attachment; filename="{job_id}-samples.csv"'},
        )
    return SamplesBody.of(job_id, from_cycle, to_cycle, rec, names)


@router.get(
    "/{job_id}/trace",
    response_model_exclude_unset=True,
    summary="A job's path and errors for plotting (display units, decimated)",
    description=(
        "Every stored sample's tool tip (forward kinematics of the measured axes) against the "
        "plan's reference tip of the same cycle and the foot point on the reference path (the "
        "nearest point: actual - foot is the contour deviation), the twin's TTP / TORI contour "
        "error (the same evaluation as the report's `measured`), and per axis the interpolated "
        "command, the pre-compensated command, the command applied to the drives and the "
        "measured position; every "
        "`every`-th sample so that at most `max_points` are returned. mm, deg, µm, mrad, s. "
        "Empty (`count` 0) until the plan is done and samples arrive."
    ),
)
def get_trace(
    job_id: JobIdPath,
    jobs: JobsDep,
    max_points: Annotated[int, Query(ge=2, le=50_000)] = 2000,
) -> TraceBody:
    return TraceBody.of(job_id, jobs.trace(job_id, max_points))
