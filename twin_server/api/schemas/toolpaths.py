"""Bodies of ``/toolpaths``: stored toolpaths and interpolation figures (the toolpath's JSON
form itself is :class:`~twin_server.toolpath.schema.ToolpathDocument`)."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from pydantic import BaseModel, ConfigDict

from twin_server.repositories.toolpaths import ToolpathRecord
from twin_server.toolpath.loader import ToolpathFormat
from twin_server.toolpath.schema import FitDocument, SummaryDocument, ToolpathDocument


class ToolpathItem(BaseModel):
    """A stored toolpath without its curves: id, origin, summary (mm, s) and fit report."""

    model_config = ConfigDict(frozen=True)

    id: str
    name: str
    created_at: datetime
    source_format: ToolpathFormat
    summary: SummaryDocument
    fit: FitDocument | None = None

    @classmethod
    def from_record(cls, record: ToolpathRecord) -> ToolpathItem:
        return cls.model_validate({k: v for k, v in record.items() if k != "toolpath"})


class ToolpathDetail(ToolpathItem):
    """A stored toolpath with its curves in the JSON form."""

    toolpath: ToolpathDocument


class InterpolationResult(BaseModel):
    """Figures of an interpolation; with ``arrays=json`` also the per-cycle arrays."""

    toolpath_id: str
    machine: str
    summary: dict[str, Any]
    arrays: dict[str, Any] | None = None
