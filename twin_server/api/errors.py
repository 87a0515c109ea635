"""The one table from domain errors to HTTP status codes, and the handlers that apply it.

Every error body is ``{"detail": <message>, "where": <field path, "line N" or null>}``.
"""

from __future__ import annotations

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel
from starlette.exceptions import HTTPException as StarletteHTTPException

from shared.errors import ContourTwinError
from twin_server.controller.link import LinkError
from twin_server.history import HistoryError
from twin_server.repositories.toolpaths import StorageFullError
from twin_server.services.errors import (
    ConflictError,
    NotFoundError,
    PayloadTooLargeError,
    UnauthorizedError,
    UnsupportedMediaTypeError,
)
from twin_server.toolpath.nurbs import ToolpathError

# First match wins: specific errors before the ContourTwinError root.
ERROR_STATUS: tuple[tuple[type[ContourTwinError], int], ...] = (
    (ToolpathError, 422),
    (NotFoundError, 404),
    (UnauthorizedError, 401),
    (ConflictError, 409),
    (LinkError, 502),
    (HistoryError, 500),
    (PayloadTooLargeError, 413),
    (UnsupportedMediaTypeError, 415),
    (StorageFullError, 507),
    (ContourTwinError, 400),
)


class ErrorBody(BaseModel):
    """What every error response holds."""

    detail: str
    where: str | None = None


def status_for(exc: ContourTwinError) -> int:
    """The HTTP status of ``exc`` from :data:`ERROR_STATUS`."""
    return next(status for kind, status in ERROR_STATUS if isinstance(exc, kind))


def _body(status: int, detail: str, where: str | None) -> JSONResponse:
    return JSONResponse(status_code=status, content={"detail": detail, "where": where})


async def _domain_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, ContourTwinError)
    return _body(status_for(exc), str(exc), getattr(exc, "where", None))


async def _request_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    errors = exc.errors()
    messages = []
    for err in errors:
        where = ".".join(str(p) for p in err["loc"])
        messages.append(f"{where}: {err['msg']}")
    first = ".".join(str(p) for p in errors[0]["loc"]) if errors else None
    return _body(422, "; ".join(messages), first)


async def _http_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, StarletteHTTPException)
    return _body(exc.status_code, str(exc.detail), None)


def install_error_handlers(app: FastAPI) -> None:
    """Make ``app`` answer domain, request-validation and HTTP errors with :class:`ErrorBody`."""
    app.add_exception_handler(ContourTwinError, _domain_error)
    app.add_exception_handler(RequestValidationError, _request_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
