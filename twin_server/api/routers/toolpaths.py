"""``/toolpaths``: upload (JSON form or G-code), list, get, interpolate."""

from __future__ import annotations

from enum import StrEnum
from typing import Annotated, Any

from fastapi import APIRouter, Query, Request, Response

from shared.units import DEG_PER_RAD, M_PER_MM, MM_PER_M, RAD_PER_DEG
from twin_server.api.deps import ToolpathIdPath, ToolpathServiceDep, UploadDep, WriteAccess
from twin_server.api.errors import ErrorBody
from twin_server.api.schemas import InterpolationResult, ToolpathDetail, ToolpathItem
from twin_server.repositories.toolpaths import ToolpathRecord
from twin_server.services.interpolation import interpolation_npz
from twin_server.toolpath.fit import (
    DEFAULT_CHORD_DEVIATION_M,
    DEFAULT_ORIENTATION_TOLERANCE_RAD,
    DEFAULT_TIP_TOLERANCE_M,
)
from twin_server.toolpath.gcode import GcodeOptions, VectorConvention
from twin_server.toolpath.loader import ToolpathFormat
from twin_server.toolpath.schema import NAME_PATTERN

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


def _item(record: ToolpathRecord) -> ToolpathItem:
    return ToolpathItem.model_validate({k: v for k, v in record.items() if k != "toolpath"})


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
    format: Annotated[
        ToolpathFormat, Query(description="Source format; auto: JSON by content type or text")
    ] = ToolpathFormat.AUTO,
    name: Annotated[
        str | None,
        Query(
            min_length=1, max_length=100, pattern=NAME_PATTERN, description="Name of the toolpath"
        ),
    ] = None,
    vector_convention: Annotated[
        VectorConvention, Query(description="Sign of the program's tool vectors (I J K)")
    ] = VectorConvention.TIP_TO_PIVOT,
    tolerance_mm: Annotated[
        float, Query(ge=1e-6, le=1, description="G01 fit: largest tool-tip error, mm")
    ] = DEFAULT_TIP_TOLERANCE_M * MM_PER_M,
    orientation_tolerance_deg: Annotated[
        float,
        Query(ge=1e-6, le=5, description="G01 and G06.2 A/C fit: largest orientation error, deg"),
    ] = DEFAULT_ORIENTATION_TOLERANCE_RAD * DEG_PER_RAD,
    chord_tolerance_mm: Annotated[
        float,
        Query(
            ge=1e-4,
            le=10,
            description="G01: largest distance of the smoothed path from a programmed move, mm",
        ),
    ] = DEFAULT_CHORD_DEVIATION_M * MM_PER_M,
) -> ToolpathItem:
    """Parse and store a toolpath; answers its id and summary. Nothing is stored on error."""
    fmt = format
    is_json_upload = upload.content_type == "application/json" or (
        upload.filename or ""
    ).lower().endswith(".json")
    if fmt is ToolpathFormat.AUTO and is_json_upload:
        fmt = ToolpathFormat.JSON
    options = GcodeOptions(
        vector_convention=vector_convention,
        tip_tolerance_m=tolerance_mm * M_PER_MM,
        orientation_tolerance_rad=orientation_tolerance_deg * RAD_PER_DEG,
        chord_deviation_max_m=chord_tolerance_mm * M_PER_MM,
    )
    record = service.create(upload.text, fmt, name=name, options=options)
    response.headers["Location"] = str(request.url_for("get_toolpath", toolpath_id=record["id"]))
    return _item(record)


@router.get("", response_model=list[ToolpathItem], summary="List stored toolpaths")
def list_toolpaths(service: ToolpathServiceDep) -> list[ToolpathItem]:
    """Every stored toolpath (without curves), oldest first."""
    return [_item(r) for r in service.list()]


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
