"""``/toolpaths``: upload (JSON form or G-code), list, get, interpolate."""

from __future__ import annotations

from enum import StrEnum
from typing import Annotated, Any

from fastapi import APIRouter, Query, Request, Response

from twin_server.api.deps import (
    GcodeOptionsDep,
    ToolpathIdPath,
    ToolpathServiceDep,
    UploadDep,
    WriteAccess,
)
from twin_server.api.schemas import (
    NAME_PATTERN,
    ErrorBody,
    InterpolationResult,
    ToolpathDetail,
    ToolpathFormat,
    ToolpathItem,
)
from twin_server.services.interpolation import interpolation_npz

router = APIRouter(prefix="/toolpaths", tags=["toolpaths"])

_ERRORS: dict[int | str, dict[str, Any]] = {
    status: {"model": ErrorBody, "description": text}
    for status, text in (
        (404, "No toolpath with this id"),
        (413, "Upload larger than the max_upload_bytes setting"),
        (415, "Content type not read by this endpoint"),
        (422, "Invalid toolpath: `where` is the JSON field path or the G-code line"),
    )
}

# The body is read by the upload dependency (size limit before parsing), so its schema is
# declared here: the JSON form, G-code text, or a multipart form with the program in `file`.
_UPLOAD_BODY: dict[str, Any] = {
    "requestBody": {
        "required": True,
        "content": {
            "application/json": {"schema": {"$ref": "#/components/schemas/ToolpathDocument"}},
            "text/plain": {"schema": {"type": "string", "description": "A G-code program"}},
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["file"],
                    "properties": {"file": {"type": "string", "format": "binary"}},
                }
            },
        },
    }
}


class ArraysQuery(StrEnum):
    """Per-cycle arrays of an interpolation: none, in the JSON body, or as an ``.npz`` file."""

    NONE = "none"
    JSON = "json"
    NPY = "npy"


@router.post(
    "",
    status_code=201,
    response_model=ToolpathItem,
    responses=_ERRORS,
    openapi_extra=_UPLOAD_BODY,
    summary="Upload a toolpath (JSON form, G06.2 or G01 program)",
    dependencies=[WriteAccess],
)
def create_toolpath(
    upload: UploadDep,
    service: ToolpathServiceDep,
    request: Request,
    response: Response,
    options: GcodeOptionsDep,
    format: Annotated[
        ToolpathFormat, Query(description="Source format; auto: JSON by content type or text")
    ] = ToolpathFormat.AUTO,
    name: Annotated[
        str | None,
        Query(
            min_length=1, max_length=100, pattern=NAME_PATTERN, description="Name of the toolpath"
        ),
    ] = None,
) -> ToolpathItem:
    """Parse and store a toolpath; answers its id and summary. Nothing is stored on error."""
    fmt = format
    is_json_upload = upload.content_type == "application/json" or (
        upload.filename or ""
    ).lower().endswith(".json")
    if fmt is ToolpathFormat.AUTO and is_json_upload:
        fmt = ToolpathFormat.JSON
    record = service.create(upload.text, fmt, name=name, options=options)
    response.headers["Location"] = str(request.url_for("get_toolpath", toolpath_id=record["id"]))
    return ToolpathItem.from_record(record)


@router.get("", response_model=list[ToolpathItem], summary="List stored toolpaths")
def list_toolpaths(service: ToolpathServiceDep) -> list[ToolpathItem]:
    """Every stored toolpath (without curves), oldest first."""
    return [ToolpathItem.from_record(r) for r in service.list()]


@router.get(
    "/{toolpath_id}",
    response_model=ToolpathDetail,
    responses=_ERRORS,
    summary="Get a stored toolpath",
)
def get_toolpath(toolpath_id: ToolpathIdPath, service: ToolpathServiceDep) -> ToolpathDetail:
    """A stored toolpath with its curves in the JSON form."""
    return ToolpathDetail.model_validate(service.get(toolpath_id))


@router.post(
    "/{toolpath_id}/interpolation",
    response_model=InterpolationResult,
    responses={
        **_ERRORS,
        200: {
            "content": {"application/octet-stream": {}},
            "description": "Figures as JSON; with arrays=npy an .npz file of SI arrays",
        },
    },
    summary="Interpolate a stored toolpath on the server's machine",
    description="Costly (up to TWIN_MAX_INTERPOLATION_CYCLES cycles): needs write access.",
    dependencies=[WriteAccess],
)
def interpolate_toolpath(
    toolpath_id: ToolpathIdPath,
    service: ToolpathServiceDep,
    arrays: Annotated[
        ArraysQuery,
        Query(description="Per-cycle arrays: none, json (display units) or npy (.npz, SI)"),
    ] = ArraysQuery.NONE,
    every: Annotated[int, Query(ge=1, description="With arrays=json: every n-th cycle")] = 1,
    feed_override: Annotated[
        float, Query(ge=0.01, le=2, description="Factor on the feed (1 % to 200 %)")
    ] = 1.0,
) -> InterpolationResult | Response:
    """Summary figures of the interpolation and, on request, its per-cycle arrays."""
    result = service.interpolate(toolpath_id, feed_override=feed_override)
    if arrays is ArraysQuery.NPY:
        return Response(
            content=interpolation_npz(result),
            media_type="application/octet-stream",
            headers={
                "Content-Disposition": f'attachment; filename="interpolation-{toolpath_id}.npz"'
            },
        )
    summary = result.summary().to_dict()
    body = result.to_dict(every) if arrays is ArraysQuery.JSON else None
    if body is not None:
        body.pop("summary")
    return InterpolationResult(
        toolpath_id=toolpath_id, machine=service.machine.name, summary=summary, arrays=body
    )
