"""Request and response bodies of the REST API, one module per resource: the edge where domain
values become documents (display units in the field names, rounding) and documents become
requests. Routers import these, the services and ``api.deps`` only."""

from twin_server.api.schemas.common import (
    ErrorBody,
    Flag,
    HealthBody,
    KCe,
    LimitUsageBody,
    RecipeBody,
    ResourceId,
    RunFigures,
    UtcTime,
)
from twin_server.api.schemas.jobs import (
    TRACE_UNITS,
    JobBody,
    JobCreate,
    JobReport,
    SampleFormat,
    SamplesBody,
    TraceBody,
    samples_csv,
)
from twin_server.api.schemas.machines import MachineBody
from twin_server.api.schemas.models import (
    FeedBody,
    IdentifyRequest,
    ImproveBody,
    ImproveSessionBody,
    ModelVersionBody,
    ModelVersionItem,
)
from twin_server.api.schemas.plans import COMMAND_FIELDS, CommandsBody, PlanBody, PlanCreate
from twin_server.api.schemas.toolpaths import InterpolationResult, ToolpathDetail, ToolpathItem
from twin_server.toolpath.loader import ToolpathFormat
from twin_server.toolpath.schema import NAME_PATTERN

__all__ = [
    "COMMAND_FIELDS",
    "NAME_PATTERN",
    "TRACE_UNITS",
    "CommandsBody",
    "ErrorBody",
    "FeedBody",
    "Flag",
    "HealthBody",
    "IdentifyRequest",
    "ImproveBody",
    "ImproveSessionBody",
    "InterpolationResult",
    "JobBody",
    "JobCreate",
    "JobReport",
    "KCe",
    "LimitUsageBody",
    "MachineBody",
    "ModelVersionBody",
    "ModelVersionItem",
    "PlanBody",
    "PlanCreate",
    "RecipeBody",
    "ResourceId",
    "RunFigures",
    "SampleFormat",
    "SamplesBody",
    "ToolpathDetail",
    "ToolpathFormat",
    "ToolpathItem",
    "TraceBody",
    "UtcTime",
    "samples_csv",
]
