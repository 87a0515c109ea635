"""Dependencies and parameters of the endpoints as ``Annotated`` aliases (ids by pattern, numbers
within the database's integer), the size-limited upload reader and the write-access check."""

from __future__ import annotations

import hmac
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Annotated, Any

from fastapi import Depends, Path, Query, Request
from starlette.datastructures import UploadFile
from starlette.types import Message

from shared.errors import ContourTwinError
from shared.machine import Machine
from shared.units import DEG_PER_RAD, M_PER_MM, MM_PER_M, RAD_PER_DEG
from twin_server.api.errors import (
    PayloadTooLargeError,
    UnauthorizedError,
    UnsupportedMediaTypeError,
)
from twin_server.planning import PlanService
from twin_server.repositories.toolpaths import ToolpathRepository
from twin_server.services.errors import FieldError
from twin_server.services.fleet import FleetService
from twin_server.services.health import HealthService
from twin_server.services.jobs import JobService
from twin_server.services.machines import MachineRegistry
from twin_server.services.models import ImproveService, ModelService
from twin_server.services.toolpaths import ToolpathService
from twin_server.settings import ID_PATTERN, TwinSettings
from twin_server.toolpath.errors import ToolpathError
from twin_server.toolpath.fit import (
    DEFAULT_CHORD_DEVIATION_M,
    DEFAULT_ORIENTATION_TOLERANCE_RAD,
    DEFAULT_TIP_TOLERANCE_M,
)
from twin_server.toolpath.gcode import GcodeOptions, VectorConvention

UPLOAD_FIELD = "file"
TEXT_TYPES = ("application/json", "text/plain", "")
DB_INT_MAX = 2**31 - 1
"""Largest value of the database's ``INTEGER`` columns (model versions, cycle indices)."""


def _id_path(what: str) -> Any:
    return Path(pattern=ID_PATTERN, description=f"{what} id", examples=["0123abcd"])


ToolpathIdPath = Annotated[str, _id_path("Toolpath")]
PlanIdPath = Annotated[str, _id_path("Plan")]
JobIdPath = Annotated[str, _id_path("Job")]
MachineIdPath = Annotated[str, _id_path("Machine")]
SessionIdPath = Annotated[str, _id_path("Improve session")]
VersionPath = Annotated[int, Path(ge=0, le=DB_INT_MAX, description="Model version (0: the file)")]
FromCycleQuery = Annotated[
    int, Query(alias="from", ge=0, le=DB_INT_MAX, description="First cycle (inclusive)")
]
ToCycleQuery = Annotated[
    int | None,
    Query(alias="to", ge=0, le=DB_INT_MAX, description="End cycle (exclusive), >= from"),
]


FieldsQuery = Annotated[str | None, Query(description="comma-separated member names")]


def field_names(fields: str | None, known: tuple[str, ...], what: str) -> list[str]:
    """The record members named by a ``fields`` query (all of ``known`` when absent or empty).

    Raises :class:`ContourTwinError` (400, as before: clients test for it) naming the unknown
    ``what`` fields and the known ones.
    """
    if not fields:
        return list(known)
    names = [f.strip() for f in fields.split(",") if f.strip()]
    unknown = [n for n in names if n not in known]
    if unknown:
        raise ContourTwinError(f"unknown {what} fields {unknown}; known: {', '.join(known)}")
    return names


def cycle_range(from_cycle: int, to_cycle: int | None, default_span: int) -> tuple[int, int]:
    """``(from, to)`` of a cycle query; ``to`` defaults to ``from + default_span``.

    Raises :class:`FieldError` (``query.to``) when ``to`` comes before ``from``.
    """
    if to_cycle is None:
        return from_cycle, from_cycle + default_span
    if to_cycle < from_cycle:
        raise FieldError(
            f"query.to: {to_cycle} comes before from = {from_cycle} (to is exclusive, >= from)",
            where="query.to",
        )
    return from_cycle, to_cycle


def app_state(name: str) -> Callable[[Request], Awaitable[Any]]:
    """A dependency returning ``request.app.state.<name>`` (set once by ``create_app``).

    ``async`` because FastAPI runs a plain ``def`` dependency in its thread pool: a hop to a
    worker thread and back per request, which on a busy server (job and storage threads
    holding the GIL) was most of a status poll's latency.
    """

    async def get(request: Request) -> Any:
        return getattr(request.app.state, name)

    get.__name__ = f"get_{name}"
    return get


SettingsDep = Annotated[TwinSettings, Depends(app_state("settings"))]
MachineDep = Annotated[Machine, Depends(app_state("machine"))]
ToolpathRepositoryDep = Annotated[ToolpathRepository, Depends(app_state("toolpath_repository"))]
MachinesDep = Annotated[MachineRegistry, Depends(app_state("machines"))]
JobsDep = Annotated[JobService, Depends(app_state("jobs"))]
PlansDep = Annotated[PlanService, Depends(app_state("plans"))]
ModelsDep = Annotated[ModelService, Depends(app_state("models"))]
ImproveDep = Annotated[ImproveService, Depends(app_state("improve"))]
HealthDep = Annotated[HealthService, Depends(app_state("health"))]
FleetDep = Annotated[FleetService, Depends(app_state("fleet"))]


async def get_toolpath_service(
    repository: ToolpathRepositoryDep, machine: MachineDep, settings: SettingsDep
) -> ToolpathService:
    return ToolpathService(repository, machine, settings.max_interpolation_cycles)


ToolpathServiceDep = Annotated[ToolpathService, Depends(get_toolpath_service)]


async def gcode_options(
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
) -> GcodeOptions:
    """The G-code import options of an upload's query (mm and deg there, SI here)."""
    return GcodeOptions(
        vector_convention=vector_convention,
        tip_tolerance_m=tolerance_mm * M_PER_MM,
        orientation_tolerance_rad=orientation_tolerance_deg * RAD_PER_DEG,
        chord_deviation_max_m=chord_tolerance_mm * M_PER_MM,
    )


GcodeOptionsDep = Annotated[GcodeOptions, Depends(gcode_options)]


@dataclass(frozen=True, slots=True)
class Upload:
    """An uploaded toolpath text: decoded body, its content type and (multipart) file name."""

    text: str
    content_type: str
    filename: str | None = None


def _too_large(size: int | str, limit: int) -> PayloadTooLargeError:
    return PayloadTooLargeError(
        f"the upload is {size} bytes, more than the limit of {limit} bytes "
        f"(setting TWIN_MAX_UPLOAD_BYTES)"
    )


async def _read_body(request: Request, limit: int) -> bytes:
    declared = request.headers.get("content-length", "")
    if declared.isdigit() and int(declared) > limit:
        raise _too_large(declared, limit)
    body = bytearray()
    async for chunk in request.stream():
        body += chunk
        if len(body) > limit:
            raise _too_large(f"over {limit}", limit)
    return bytes(body)


async def _form_file(request: Request, body: bytes) -> tuple[bytes, str | None]:
    async def replay() -> Message:
        return {"type": "http.request", "body": body, "more_body": False}

    async with Request(request.scope, replay).form() as form:
        upload = form.get(UPLOAD_FIELD)
        if not isinstance(upload, UploadFile):
            raise ToolpathError(
                f"multipart body: expected a file field named {UPLOAD_FIELD!r}",
                where=UPLOAD_FIELD,
            )
        return await upload.read(), upload.filename


async def read_upload(request: Request, settings: SettingsDep) -> Upload:
    """The request body as text, at most ``max_upload_bytes`` (else 413).

    Reads ``application/json``, ``text/plain`` (any ``text/*``) and ``multipart/form-data`` with
    the program in the field ``file``; the text must be UTF-8 (a BOM is dropped) without NUL
    characters.
    """
    body = await _read_body(request, settings.max_upload_bytes)
    content_type = request.headers.get("content-type", "").split(";")[0].strip().lower()
    filename = None
    if content_type == "multipart/form-data":
        body, filename = await _form_file(request, body)
    elif content_type not in TEXT_TYPES and not content_type.startswith("text/"):
        raise UnsupportedMediaTypeError(
            f"content type {content_type!r}: send application/json, text/plain or "
            f"multipart/form-data (field {UPLOAD_FIELD!r})"
        )
    try:
        text = body.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ToolpathError(f"the upload is not UTF-8 text (byte {exc.start})") from None
    nul = text.find("\x00")
    if nul >= 0:
        where = f"line {text.count(chr(10), 0, nul) + 1}"
        raise ToolpathError(f"{where}: NUL character in the upload", where=where)
    return Upload(text=text, content_type=content_type, filename=filename)


UploadDep = Annotated[Upload, Depends(read_upload)]


async def require_write_access(request: Request) -> None:
    """State-changing and costly requests (every POST) need ``Authorization: Bearer <token>``
    once the server binds beyond loopback (or whenever a token is configured); reading stays
    open."""
    token: str | None = request.app.state.api_token
    if token is None:
        return
    header = request.headers.get("authorization", "")
    scheme, _, value = header.partition(" ")
    # The header's own bytes (Starlette decodes latin-1): compare_digest refuses str with
    # characters beyond ASCII (TypeError).
    given = value.strip().encode("latin-1")
    if scheme.lower() != "bearer" or not hmac.compare_digest(given, token.encode("utf-8")):
        raise UnauthorizedError(
            "this request changes state: send 'Authorization: Bearer <token>' "
            "(setting TWIN_API_TOKEN; generated and printed at first start when unset)"
        )


WriteAccess = Depends(require_write_access)
