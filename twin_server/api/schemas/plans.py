"""Bodies of plans: the request of ``POST /toolpaths/{id}/plans``, a stored plan with its
result, and a range of its command records."""

from __future__ import annotations

from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from shared.ads_contract import COMMAND_DTYPE
from twin_server.api.schemas.common import (
    Body,
    Flag,
    KCe,
    LimitUsageBody,
    PerAxis,
    RecipeBody,
    ResourceId,
    RunFigures,
    StoredDocument,
    UtcTime,
)
from twin_server.planning import CommandRange, CompensationKind, PlanRecipe
from twin_server.repositories.plans import PlanRecord, PlanState
from twin_server.services.errors import FieldError

COMMAND_FIELDS = tuple(n for n in COMMAND_DTYPE.names or () if n != "nReserved")
"""The members of ``ST_TwinCommand`` a client may ask for (``fields=``)."""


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
        """The recipe asked for; :class:`FieldError` (``body.compensation``) when
        ``compensation`` contradicts ``mpcc``."""
        kind = self.compensation
        if kind is None:
            kind = CompensationKind.CONSTRAINED if self.mpcc else CompensationKind.NONE
        elif (kind is CompensationKind.NONE) == self.mpcc:
            raise FieldError(
                f"body.compensation: {kind.value} contradicts mpcc {self.mpcc}",
                where="body.compensation",
            )
        return PlanRecipe(compensation=kind, friction=self.friction and kind.value != "none")


class PlanOptions(StoredDocument):
    """The inputs a plan was made with (besides toolpath, machine and model version);
    ``ttp_tolerance_um`` is present for a feed-optimised plan only."""

    mpcc: bool
    k_ce: float | None
    recipe: RecipeBody | None = None
    friction: bool | None = None
    learning: bool | None = None


class PredictedFigures(Body):
    """The twin's prediction of the run without and with the plan's compensation."""

    none: RunFigures
    mpcc: RunFigures | None


class PlanResult(StoredDocument):
    """A finished plan's figures: recipe, lead-in/out, predicted contour error without and with
    compensation (display units), command-limit usage, critical gains and warnings, the
    interpolation summary and facts of the compensation (``twin``)."""

    cycles: int
    duration_s: float
    mpcc: bool
    recipe: RecipeBody | None = None
    lead_in_cycles: int | None = None
    lead_out_cycles: int | None = None
    predicted: PredictedFigures
    predicted_si: dict[str, Any] = Field(description="the predictions in SI units (m, rad)")
    command_limits: LimitUsageBody | None = None
    critical_k_ce: PerAxis = Field(description="per axis, the K_ce at which feedback oscillates")
    warnings: list[str]
    interpolation: dict[str, Any] = Field(description="the interpolation's summary")
    twin: dict[str, Any] | None = Field(
        None, description="facts of the compensation and of a feed optimisation (`feed`)"
    )


class PlanBody(Body):
    """A plan: its inputs, state and progress; ``result`` once done, ``error`` if failed."""

    id: str
    toolpath_id: str
    machine_id: str
    options: PlanOptions
    model_version_id: int | None = Field(description="model version row planned with (None: file)")
    state: PlanState
    progress_pct: float
    cycles_done: int
    cycles_total: int
    result: PlanResult | None
    error: str | None
    created_at: UtcTime
    finished_at: UtcTime | None

    @classmethod
    def of(cls, record: PlanRecord) -> PlanBody:
        return cls.model_validate(record, from_attributes=True)


class CommandsBody(BaseModel):
    """Planned command records of a cycle range, one list per member (SI units)."""

    model_config = ConfigDict(frozen=True, populate_by_name=True)

    plan_id: str
    from_cycle: int = Field(alias="from", description="first cycle (inclusive)")
    to_cycle: int = Field(alias="to", description="end cycle (exclusive)")
    every: int
    cycles: int = Field(description="the plan's cycles")
    count: int = Field(description="records returned")
    data: dict[str, list[Any]]

    @classmethod
    def of(cls, commands: CommandRange, names: list[str]) -> CommandsBody:
        rec = commands.records
        return cls(
            plan_id=commands.plan_id,
            from_cycle=commands.start,
            to_cycle=commands.stop,
            every=commands.every,
            cycles=commands.cycles,
            count=int(rec.shape[0]),
            data={n: np.asarray(rec[n]).tolist() for n in names},
        )
