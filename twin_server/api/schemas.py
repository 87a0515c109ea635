"""Response bodies of the REST API (the toolpath JSON form itself is in twin_server.toolpath)."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, Strict

from twin_server.settings import ID_PATTERN
from twin_server.toolpath.loader import ToolpathFormat
from twin_server.toolpath.schema import FitDocument, SummaryDocument, ToolpathDocument

ResourceId = Annotated[str, Field(pattern=ID_PATTERN, examples=["0123abcd"])]
"""An id in a request body: a machine's, or one the API handed out (toolpath, plan, job)."""
# Numbers and flags of JSON bodies are strict: ``false`` is no gain, ``"true"`` no flag.
Flag = Annotated[bool, Strict()]
KCe = Annotated[
    float | None, Strict(), Field(ge=0, le=100, description="Online feedback gain K_ce")
]


class ToolpathItem(BaseModel):
    """A stored toolpath without its curves: id, origin, summary (mm, s) and fit report."""

    model_config = ConfigDict(frozen=True)

    id: str
    name: str
    created_at: datetime
    source_format: ToolpathFormat
    summary: SummaryDocument
    fit: FitDocument | None = None


class ToolpathDetail(ToolpathItem):
    """A stored toolpath with its curves in the JSON form."""

    toolpath: ToolpathDocument


class InterpolationResult(BaseModel):
    """Figures of an interpolation; with ``arrays=json`` also the per-cycle arrays."""

    toolpath_id: str
    machine: str
    summary: dict[str, Any]
    arrays: dict[str, Any] | None = None


class HealthBody(BaseModel):
    """A healthy server: 200 with this body; during a database outage 503 with ``ErrorBody``."""

    status: str = Field(description="ok")
    version: str = Field(description="contour-twin's version")
    machines: int = Field(description="configured machines")
    links_up: int = Field(description="machines whose controller link is up")
