"""``/jobs``: run a toolpath or plan on a machine, follow it, cancel it, read its samples and
its plotting trace."""

from __future__ import annotations

import csv
import io
from enum import StrEnum
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Query
from fastapi.responses import Response
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from shared.ads_contract import SAMPLE_DTYPE
from shared.axes import LINEAR_AXES, Axis
from shared.units import DEG_PER_RAD, MM_PER_M, MRAD_PER_RAD, UM_PER_M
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
from twin_server.api.schemas import Flag, KCe, ResourceId
from twin_server.planning import CompensationMode
from twin_server.services.errors import FieldError
from twin_server.services.jobs import JobRequest

router = APIRouter(prefix="/jobs", tags=["jobs"])

SAMPLE_FIELDS = tuple(SAMPLE_DTYPE.names or ())


class JobCreate(BaseModel):
    """Run a stored toolpath (planned now) or an existing plan on a machine."""

    model_config = ConfigDict(extra="forbid")

    machine_id: ResourceId
    toolpath_id: ResourceId | None = None
    plan_id: ResourceId | None = None
    mode: CompensationMode = CompensationMode.MPCC
    k_ce: KCe = None
    allow_limit_excess: Flag = Field(
        False,
        description="run a plan whose commands exceed the machine's command limits "
        "(refused otherwise: the drives would not follow it)",
    )


class SampleFormat(StrEnum):
    JSON = "json"
    CSV = "csv"


@router.post(
    "",
    status_code=201,
    dependencies=[WriteAccess],
    summary="Start a job (409 if the machine is busy)",
)
def create_job(body: JobCreate, jobs: JobsDep) -> dict[str, Any]:
    return jobs.create(
        JobRequest(
            machine_id=body.machine_id, mode=body.mode, toolpath_id=body.toolpath_id,
            plan_id=body.plan_id, k_ce=body.k_ce, allow_limit_excess=body.allow_limit_excess,
        )
    )  # fmt: skip


@router.get("", summary="Jobs, newest first")
def list_jobs(
    jobs: JobsDep, limit: Annotated[int, Query(ge=1, le=1000)] = 200
) -> list[dict[str, Any]]:
    return jobs.list(limit)


@router.get("/{job_id}", summary="One job: state, progress, gaps, report")
def get_job(job_id: JobIdPath, jobs: JobsDep) -> dict[str, Any]:
    return jobs.get(job_id)


@router.post(
    "/{job_id}/cancel", dependencies=[WriteAccess], summary="Bring the machine to a controlled stop"
)
def cancel_job(job_id: JobIdPath, jobs: JobsDep) -> dict[str, Any]:
    return jobs.cancel(job_id)


@router.get(
    "/{job_id}/samples",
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
) -> Any:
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
            _csv(rec, names),
            media_type="text/csv",
            headers={"Content-Disposition": f'attachment; filename="{job_id}-samples.csv"'},
        )
    return {
        "job_id": job_id,
        "from": from_cycle,
        "to": to_cycle,
        "count": int(rec.shape[0]),
        "data": {n: np.asarray(rec[n]).tolist() for n in names},
    }


def _csv(rec: np.ndarray, names: list[str]) -> str:
    """CSV with one column per scalar and per array element (``fAxisAct_X`` ...); integers stay
    integers, floats keep full precision (``repr``)."""
    header: list[str] = []
    columns: list[list[Any]] = []
    for n in names:
        col = np.asarray(rec[n])
        if col.ndim == 1:
            header.append(n)
            columns.append(col.tolist())
        else:
            suffix = "XYZAC" if col.shape[1] == 5 else [str(i) for i in range(col.shape[1])]
            header += [f"{n}_{s}" for s in suffix]
            columns += [col[:, i].tolist() for i in range(col.shape[1])]
    out = io.StringIO()
    w = csv.writer(out)
    w.writerow(header)
    w.writerows(zip(*columns, strict=True))
    return out.getvalue()


@router.get(
    "/{job_id}/trace",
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
) -> dict[str, Any]:
    trace = jobs.trace(job_id, max_points)
    job = trace.job
    doc: dict[str, Any] = {
        "job_id": job_id,
        "plan_id": job["plan_id"],
        "state": job["state"],
        "units": TRACE_UNITS,
        "cycles_planned": job["cycles_planned"],
        "count": 0,
        "every": 1,
    }
    p = trace.points
    if p is None:
        return doc

    def rounded(values: NDArray[Any], scale: float, decimals: int) -> list[float]:
        return np.round(np.asarray(values, dtype=np.float64) * scale, decimals).tolist()

    axes = []
    for axis in Axis:
        linear = axis in LINEAR_AXES
        scale, decimals = (MM_PER_M, 6) if linear else (DEG_PER_RAD, 7)
        columns = (
            ("command", p.command[:, axis]),
            ("precomp", p.precomp[:, axis]),
            ("applied", p.applied[:, axis]),
            ("actual", p.actual[:, axis]),
        )
        entry: dict[str, Any] = {"name": axis.name, "unit": "mm" if linear else "deg"}
        entry.update({k: rounded(v, scale, decimals) for k, v in columns})
        axes.append(entry)
    doc.update(
        count=int(p.cycle.shape[0]),
        samples=p.samples,
        every=p.every,
        cycle=p.cycle.tolist(),
        t_s=rounded(p.t_s, 1.0, 6),
        tip_ref_mm=[rounded(p.tip_ref_m[:, i], MM_PER_M, 6) for i in range(3)],
        tip_act_mm=[rounded(p.tip_act_m[:, i], MM_PER_M, 6) for i in range(3)],
        tip_foot_mm=[rounded(p.tip_foot_m[:, i], MM_PER_M, 6) for i in range(3)],
        ttp_contour_um=rounded(p.ttp_contour_m, UM_PER_M, 3),
        tori_contour_mrad=rounded(p.tori_contour_rad, MRAD_PER_RAD, 5),
        axes=axes,
    )
    return doc


TRACE_UNITS = {
    "t_s": "s",
    "tip_ref_mm": "mm",
    "tip_act_mm": "mm",
    "tip_foot_mm": "mm",
    "ttp_contour_um": "µm",
    "tori_contour_mrad": "mrad",
    "axes": "mm (X, Y, Z), deg (A, C)",
}
