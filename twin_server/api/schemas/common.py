"""Types every API body shares: ids, strict numbers and flags, UTC times, the error body, the
predicted / measured figures and command-limit usage that plans and jobs both report."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, PlainSerializer, Strict, WithJsonSchema

from twin_server.planning import CompensationKind
from twin_server.settings import ID_PATTERN

ResourceId = Annotated[str, Field(pattern=ID_PATTERN, examples=["0123abcd"])]
"""An id in a request body: a machine's, or one the API handed out (toolpath, plan, job)."""
# Numbers and flags of JSON bodies are strict: ``false`` is no gain, ``"true"`` no flag.
Flag = Annotated[bool, Strict()]
KCe = Annotated[
    float | None, Strict(), Field(ge=0, le=100, description="Online feedback gain K_ce")
]


def _iso(value: datetime) -> str:
    return value.astimezone(UTC).isoformat()


UtcTime = Annotated[
    datetime,
    PlainSerializer(_iso, return_type=str),
    WithJsonSchema({"type": "string", "format": "date-time"}),
]
"""A timestamp, answered as ISO 8601 in UTC with its offset (``2026-05-01T12:00:00+00:00``)."""

PerAxis = dict[str, float | None]
"""A figure per axis by name (``X`` ... ``C``); None where it is not finite."""


class Body(BaseModel):
    """A response body: immutable once built."""

    model_config = ConfigDict(frozen=True)


class StoredDocument(BaseModel):
    """A JSON document stored with its row (a plan's result, a job's report): the members
    typed here, members added by later versions kept as they are."""

    model_config = ConfigDict(frozen=True, extra="allow")


class ErrorBody(BaseModel):
    """What every error response holds."""

    detail: str
    where: str | None = None


class HealthBody(BaseModel):
    """A healthy server: 200 with this body; during a database outage 503 with ``ErrorBody``."""

    status: str = Field(description="ok")
    version: str = Field(description="contour-twin's version")
    machines: int = Field(description="configured machines")
    links_up: int = Field(description="machines whose controller link is up")


class RunFigures(Body):
    """Tracking and contour error of a run (predicted or measured), display units (None where
    not finite)."""

    ttp_tracking_max_mm: float | None
    ttp_tracking_mean_mm: float | None
    tori_tracking_max_mrad: float | None
    tori_tracking_mean_mrad: float | None
    ttp_contour_max_um: float | None
    ttp_contour_mean_um: float | None
    tori_contour_max_mrad: float | None
    tori_contour_mean_mrad: float | None
    mean_iterations: float | None
    oscillating: bool


class LimitUsageBody(Body):
    """How much of the machine's command limits a command stream uses: per axis the largest
    ratio of velocity, acceleration and jerk to its limit (1: at the limit)."""

    velocity: PerAxis
    acceleration: PerAxis
    jerk: PerAxis
    max_ratio: float | None
    within: bool
    cycles_over: int = Field(description="cycles with a ratio above 1")


class RecipeBody(Body):
    """How a plan was built (the tolerance of a feed-optimised plan in µm)."""

    compensation: CompensationKind
    friction: bool
    learning: bool
    ttp_tolerance_um: float | None = None
