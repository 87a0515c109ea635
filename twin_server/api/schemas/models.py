"""Bodies of ``/machines/{id}/models``, ``/identify``, ``/improve`` and ``/optimize-feed``:
model versions with their fit reports, improve sessions and the requests that start them."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, Strict, model_validator

from shared.units import M_PER_UM
from twin_server.api.schemas.common import Body, Flag, KCe, ResourceId, UtcTime
from twin_server.planning import CompensationMode
from twin_server.services.models import IMPROVE_MAX_RUNS, ImproveRequest, ModelVersion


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

    def request(self, machine_id: str) -> ImproveRequest:
        return ImproveRequest(
            machine_id=machine_id, toolpath_id=self.toolpath_id, runs=self.runs,
            mode=CompensationMode(self.mode), k_ce=self.k_ce, learning=self.learning,
        )  # fmt: skip


class FeedBody(BaseModel):
    """A plan whose feed is lowered locally so the twin predicts a TTP contour error within
    ``ttp_tolerance_um``."""

    model_config = ConfigDict(extra="forbid")

    toolpath_id: ResourceId
    ttp_tolerance_um: Annotated[float, Strict(), Field(ge=0.01, le=10_000)]
    k_ce: KCe = None

    @property
    def ttp_tolerance_m(self) -> float:
        return self.ttp_tolerance_um * M_PER_UM


class FitSummary(Body):
    """A version's fit in a list: the jobs it was identified from and each axis' status."""

    job_ids: list[str]
    status: dict[str, str]


class ModelVersionBase(Body):
    machine_id: str
    id: int | None = Field(description="the stored row's id (None: the machine file)")
    version: int = Field(description="per machine: 0 the machine file, then 1, 2, ...")
    source: str = Field(description="machine_file or identification")
    promoted: bool
    in_use: bool = Field(description="the model the machine's next plans use")
    created_at: UtcTime | None
    servo: dict[str, dict[str, float]] = Field(description="per axis: Jm, Cm, fc, drive gains")


class ModelVersionItem(ModelVersionBase):
    """A model version in the list: its fit summarised (None for the machine file)."""

    fit: FitSummary | None

    @classmethod
    def of(cls, version: ModelVersion) -> ModelVersionItem:
        fit = version.fit
        summary = None
        if fit is not None:
            summary = FitSummary(
                job_ids=fit.get("job_ids", []),
                status={a: v["status"] for a, v in fit.get("axes", {}).items()},
            )
        return cls.model_validate({**_fields(version), "fit": summary})


class ModelVersionBody(ModelVersionBase):
    """A model version with its full fit report (None for the machine file): per axis the
    identified parameters with confidence intervals and status, the runs and the fit's
    residuals."""

    fit: dict[str, Any] | None

    @classmethod
    def of(cls, version: ModelVersion) -> ModelVersionBody:
        return cls.model_validate(_fields(version))


def _fields(version: ModelVersion) -> dict[str, Any]:
    return {name: getattr(version, name) for name in ModelVersion.__dataclass_fields__}


class ImproveRun(Body):
    """One run of an improve session: its job, plan, model version and measured figures."""

    run: int
    job_id: str
    plan_id: str
    model_version: int
    learning: bool
    ttp_contour_max_um: float | None
    ttp_contour_mean_um: float | None
    tori_contour_max_mrad: float | None
    tori_contour_mean_mrad: float | None
    predicted_ttp_contour_max_um: float | None
    duration_s: float | None


class ImproveVersion(Body):
    """The model version identified (and promoted) after a run, with each axis' status."""

    after_run: int
    version: int
    status: dict[str, str]


class ImproveSessionBody(Body):
    """An improve session: its request, state (running, done, failed), runs and versions."""

    id: str
    machine_id: str
    toolpath_id: str
    runs_requested: int
    mode: CompensationMode
    k_ce: float | None
    learning: bool
    state: str
    runs: list[ImproveRun]
    versions: list[ImproveVersion]
    error: str | None
    created_at: UtcTime
    finished_at: UtcTime | None
