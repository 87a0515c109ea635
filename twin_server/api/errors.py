"""The one table from errors to HTTP status codes, the handlers that apply it, and the error
responses every operation documents in the OpenAPI schema.

Every error body is ``{"detail": <message>, "where": <field path, "line N" or null>}``. Domain
errors map by :data:`ERROR_STATUS`; a database that cannot be reached answers 503 with
``Retry-After`` (reads during an outage); request validation answers 422 naming the field.
"""

from __future__ import annotations

import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from sqlalchemy.exc import DataError, DBAPIError, InterfaceError, OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeoutError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from shared.errors import ContourTwinError
from twin_server.api.schemas import ErrorBody
from twin_server.controller.link import LinkError
from twin_server.history import HistoryError
from twin_server.repositories.toolpaths import StorageFullError
from twin_server.services.errors import ConflictError, FieldError, LimitExceededError, NotFoundError
from twin_server.toolpath.errors import ToolpathError

log = logging.getLogger(__name__)


class PayloadTooLargeError(ContourTwinError, ValueError):
    """An upload is larger than the ``max_upload_bytes`` setting."""


class UnsupportedMediaTypeError(ContourTwinError, ValueError):
    """An upload's content type is none of those the endpoint reads."""


class UnauthorizedError(ContourTwinError, PermissionError):
    """A state-changing request without the API token (required beyond loopback)."""


# First match wins: specific errors before the ContourTwinError root.
ERROR_STATUS: tuple[tuple[type[ContourTwinError], int], ...] = (
    (ToolpathError, 422),
    (FieldError, 422),
    (LimitExceededError, 422),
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

DATABASE_DOWN: tuple[type[Exception], ...] = (OperationalError, InterfaceError, PoolTimeoutError)
"""SQLAlchemy errors that mean "the database cannot be reached now" (503, not the request's
fault): connection refused or lost, server shut down, no pool connection within the timeout."""


def status_for(exc: ContourTwinError) -> int:
    """The HTTP status of ``exc`` from :data:`ERROR_STATUS`."""
    return next(status for kind, status in ERROR_STATUS if isinstance(exc, kind))


def error_response(
    status: int, detail: str, where: str | None, headers: dict[str, str] | None = None
) -> JSONResponse:
    """An :class:`ErrorBody` response."""
    return JSONResponse(
        status_code=status, content={"detail": detail, "where": where}, headers=headers
    )


async def _domain_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, ContourTwinError)
    status = status_for(exc)
    headers = {"WWW-Authenticate": "Bearer"} if status == 401 else None
    return error_response(status, str(exc), getattr(exc, "where", None), headers)


async def _request_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    errors = exc.errors()
    messages = []
    for err in errors:
        where = ".".join(str(p) for p in err["loc"])
        messages.append(f"{where}: {err['msg']}")
    first = ".".join(str(p) for p in errors[0]["loc"]) if errors else None
    return error_response(422, "; ".join(messages), first)


HTTP_METHODS = ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS")


def _allowed_methods(request: Request) -> str:
    """Every method some route answers at ``request``'s path (Starlette names only the first
    matching route's methods, FastAPI nests included routers: ask each route per method)."""
    routes = request.app.router.routes
    allowed = [
        method
        for method in HTTP_METHODS
        if any(r.matches({**request.scope, "method": method})[0] is Match.FULL for r in routes)
    ]
    return ", ".join(allowed)


async def _http_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, StarletteHTTPException)
    headers = dict(exc.headers or {})
    if exc.status_code == 405:
        headers["Allow"] = _allowed_methods(request) or headers.get("Allow", "")
    return error_response(exc.status_code, str(exc.detail), None, headers or None)


async def _database_error(request: Request, exc: Exception) -> JSONResponse:
    """Database errors that reach a request: 503 while the database is unreachable, 422 for a
    value it refuses; anything else is a fault of the server (500, logged)."""
    assert isinstance(exc, DBAPIError | PoolTimeoutError)
    reason = str(getattr(exc, "orig", None) or exc).strip().splitlines()[0][:200]
    if isinstance(exc, DATABASE_DOWN) or getattr(exc, "connection_invalidated", False):
        retry_after = request.app.state.settings.retry_after_s
        log.warning("%s %s: database unavailable: %s", request.method, request.url.path, reason)
        return error_response(
            503,
            f"the database is unavailable ({reason}); retry in {retry_after} s",
            None,
            {"Retry-After": str(retry_after)},
        )
    if isinstance(exc, DataError):
        return error_response(422, f"the database refuses a value of the request: {reason}", None)
    log.error("%s %s: database error", request.method, request.url.path, exc_info=exc)
    return error_response(500, f"database error: {type(exc).__name__}", None)


async def _server_error(request: Request, exc: Exception) -> JSONResponse:
    # Starlette logs the traceback and closes the connection after this answer.
    return error_response(500, f"internal error: {type(exc).__name__}", None)


def install_error_handlers(app: FastAPI) -> None:
    """Make ``app`` answer domain, request-validation, HTTP and database errors with
    :class:`ErrorBody` (documented by :func:`document_errors`)."""
    app.add_exception_handler(ContourTwinError, _domain_error)
    app.add_exception_handler(RequestValidationError, _request_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(DBAPIError, _database_error)
    app.add_exception_handler(PoolTimeoutError, _database_error)
    app.add_exception_handler(Exception, _server_error)


ERROR_TEXT = {
    400: "Bad request: a rule the schema cannot express, or a Host this server does not answer",
    401: "This request changes state or is costly: send `Authorization: Bearer <token>`",
    403: "State-changing request from another site's page (Origin check)",
    404: "No resource with this id",
    409: "Conflicts with the resource's state (machine busy, plan not done)",
    413: "Upload larger than the max_upload_bytes setting",
    415: "Content type not read by this endpoint",
    422: "Invalid request: `where` is the field path (`body.k_ce`, `query.to`) or the G-code line",
    502: "The machine's controller did not answer",
    503: "The database is unavailable: retry after `Retry-After` seconds",
    507: "The toolpath store is full (max_stored_toolpaths setting)",
}
_READ_ERRORS = (400, 422, 503)
_WRITE_ERRORS = (400, 401, 403, 404, 409, 422, 502, 503)
_UPLOAD_ERRORS = (413, 415, 507)


def document_errors(schema: dict[str, Any]) -> dict[str, Any]:
    """``schema`` with the error responses of every operation documented as :class:`ErrorBody`.

    Reads: 400, 422, 503 and 404 when the path has an id; requests that change state or are
    costly (every method but GET): also 401, 403, 404, 409, 502; uploads (request bodies in
    more than one content type) 413, 415 and 507. FastAPI's own 422 schema, which this API
    does not answer, is replaced.
    """
    components = schema.setdefault("components", {}).setdefault("schemas", {})
    components["ErrorBody"] = ErrorBody.model_json_schema()
    for name in ("HTTPValidationError", "ValidationError"):
        components.pop(name, None)
    ref = {"$ref": "#/components/schemas/ErrorBody"}
    for path, operations in schema.get("paths", {}).items():
        for method, op in operations.items():
            statuses = set(_WRITE_ERRORS if method != "get" else _READ_ERRORS)
            if "{" in path:
                statuses.add(404)
            if len(op.get("requestBody", {}).get("content", {})) > 1:
                statuses |= set(_UPLOAD_ERRORS)
            responses = op.setdefault("responses", {})
            for status in sorted(statuses):
                entry: dict[str, Any] = {
                    "description": ERROR_TEXT[status],
                    "content": {"application/json": {"schema": ref}},
                }
                if status == 503:
                    entry["headers"] = {
                        "Retry-After": {
                            "description": "seconds (setting TWIN_RETRY_AFTER_S)",
                            "required": True,
                            "schema": {"type": "integer"},
                        }
                    }
                old = responses.get(str(status), {})
                entry["description"] = old.get("description", entry["description"])
                if status == 422 or "content" not in old:
                    responses[str(status)] = entry
    return schema
