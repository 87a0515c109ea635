"""Bodies of ``/jobs``: the request that starts a job, a job with its report (the documents the
job service keeps), a range of its samples (JSON or CSV) and its plotting trace (display units,
rounded here)."""

from __future__ import annotations

import csv
import io
from enum import StrEnum
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from shared.axes import LINEAR_AXES, Axis
from shared.units import DEG_PER_RAD, MM_PER_M, MRAD_PER_RAD, UM_PER_M
from twin_server.api.schemas.common import (
    Body,
    Flag,
    KCe,
    LimitUsageBody,
    RecipeBody,
    ResourceId,
    RunFigures,
    StoredDocument,
    UtcTime,
)
from twin_server.planning import CompensationMode
from twin_server.services.jobs import JobRequest, JobTrace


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

    def request(self) -> JobRequest:
        return JobRequest(
            machine_id=self.machine_id, mode=self.mode, toolpath_id=self.toolpath_id,
            plan_id=self.plan_id, k_ce=self.k_ce, allow_limit_excess=self.allow_limit_excess,
        )  # fmt: skip


class SampleFormat(StrEnum):
    JSON = "json"
    CSV = "csv"


class ControllerEstimate(Body):
    """The contour error the controller estimated online (µm, mrad) and its mean iterations."""

    ttp_contour_max_um: float | None
    ttp_contour_mean_um: float | None
    tori_contour_max_mrad: float | None
    tori_contour_mean_mrad: float | None
    mean_iterations: float | None


class JobCommandLimits(Body):
    """Command-limit usage of the planned stream and of the stream applied to the drives."""

    planned: LimitUsageBody
    applied: LimitUsageBody


class JobReport(StoredDocument):
    """Measured against predicted figures of a finished job (display units); the run's
    counters are None where unknown (a job finalised after a server restart)."""

    measured: RunFigures
    predicted: RunFigures | None
    controller_estimate: ControllerEstimate | None = None
    command_limits: JobCommandLimits | None = None
    lead_in_cycles: int | None = None
    lead_out_cycles: int | None = None
    recipe: RecipeBody | None = None
    cycles: int = Field(description="samples evaluated")
    overruns: int | None = None
    underruns: int | None = None
    samples_lost: int | None = None
    duration_s: float | None = None
    mode: str
    k_ce: float | None = None


class JobBody(Body):
    """A job: state (queued, planning, streaming, running, done, failed, cancelled), progress,
    gaps (``[first cycle, cycles]`` missing) and, once finished, its report."""

    id: str
    machine_id: str
    toolpath_id: str | None
    plan_id: str | None
    mode: CompensationMode
    k_ce: float | None
    model_version_id: int | None
    state: str
    progress_pct: float
    cycles_planned: int
    cycles_received: int
    gaps: list[list[int]] | None
    report: JobReport | None
    error: str | None
    created_at: UtcTime | None
    started_at: UtcTime | None
    finished_at: UtcTime | None
    samples_expired: bool = Field(
        False, description="the history retention removed this job's samples (its report stays)"
    )


class SamplesBody(BaseModel):
    """Measured sample records of a cycle range, one list per member (SI units)."""

    model_config = ConfigDict(frozen=True, populate_by_name=True)

    job_id: str
    from_cycle: int = Field(alias="from", description="first cycle (inclusive)")
    to_cycle: int = Field(alias="to", description="end cycle (exclusive)")
    count: int
    data: dict[str, list[Any]]

    @classmethod
    def of(
        cls, job_id: str, from_cycle: int, to_cycle: int, rec: NDArray[Any], names: list[str]
    ) -> SamplesBody:
        return cls(
            job_id=job_id,
            from_cycle=from_cycle,
            to_cycle=to_cycle,
            count=int(rec.shape[0]),
            data={n: np.asarray(rec[n]).tolist() for n in names},
        )


def samples_csv(rec: NDArray[Any], names: list[str]) -> str:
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


TRACE_UNITS = {
    "t_s": "s",
    "tip_ref_mm": "mm",
    "tip_act_mm": "mm",
    "tip_foot_mm": "mm",
    "ttp_contour_um": "µm",
    "tori_contour_mrad": "mrad",
    "axes": "mm (X, Y, Z), deg (A, C)",
}
LINEAR_DECIMALS = 6  # mm: 1 nm
ROTARY_DECIMALS = 7  # deg: about 2 nrad
TIME_DECIMALS = 6
TTP_DECIMALS = 3  # µm: 1 nm
TORI_DECIMALS = 5  # mrad


def _rounded(values: NDArray[Any], scale: float, decimals: int) -> list[float]:
    return list(np.round(np.asarray(values, dtype=np.float64) * scale, decimals).tolist())


class TraceAxis(Body):
    """One axis of the trace: interpolated, pre-compensated, applied and measured positions."""

    name: str
    unit: str = Field(description="mm (X, Y, Z) or deg (A, C)")
    command: list[float]
    precomp: list[float]
    applied: list[float]
    actual: list[float]


class TraceBody(Body):
    """A job's thinned samples for plotting, display units (``units``); only the head (``count``
    0) until its plan is done and samples are stored."""

    job_id: str
    plan_id: str | None
    state: str
    units: dict[str, str]
    cycles_planned: int
    count: int
    every: int
    samples: int | None = Field(None, description="stored samples the trace is thinned from")
    cycle: list[int] | None = None
    t_s: list[float] | None = None
    tip_ref_mm: list[list[float]] | None = Field(None, description="X, Y, Z lists")
    tip_act_mm: list[list[float]] | None = None
    tip_foot_mm: list[list[float]] | None = None
    ttp_contour_um: list[float] | None = None
    tori_contour_mrad: list[float] | None = None
    axes: list[TraceAxis] | None = None

    @classmethod
    def of(cls, job_id: str, trace: JobTrace) -> TraceBody:
        """The trace's head and, once there are points, the points in display units (build it
        with ``exclude_unset``: an empty trace has no point members)."""
        job = trace.job
        head: dict[str, Any] = {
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
            return cls(**head)
        axes = []
        for axis in Axis:
            linear = axis in LINEAR_AXES
            scale, decimals = (
                (MM_PER_M, LINEAR_DECIMALS) if linear else (DEG_PER_RAD, ROTARY_DECIMALS)
            )
            axes.append(
                TraceAxis(
                    name=axis.name,
                    unit="mm" if linear else "deg",
                    command=_rounded(p.command[:, axis], scale, decimals),
                    precomp=_rounded(p.precomp[:, axis], scale, decimals),
                    applied=_rounded(p.applied[:, axis], scale, decimals),
                    actual=_rounded(p.actual[:, axis], scale, decimals),
                )
            )

        def tips(values: NDArray[Any]) -> list[list[float]]:
            return [_rounded(values[:, i], MM_PER_M, LINEAR_DECIMALS) for i in range(3)]

        return cls(
            **head | {"count": int(p.cycle.shape[0]), "every": p.every},
            samples=p.samples,
            cycle=p.cycle.tolist(),
            t_s=_rounded(p.t_s, 1.0, TIME_DECIMALS),
            tip_ref_mm=tips(p.tip_ref_m),
            tip_act_mm=tips(p.tip_act_m),
            tip_foot_mm=tips(p.tip_foot_m),
            ttp_contour_um=_rounded(p.ttp_contour_m, UM_PER_M, TTP_DECIMALS),
            tori_contour_mrad=_rounded(p.tori_contour_rad, MRAD_PER_RAD, TORI_DECIMALS),
            axes=axes,
        )
