"""The OpenAPI schema of the app as the API behaves: every error response documented
(:func:`~twin_server.api.errors.document_errors`) and machine ids listed as the configured ones."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi

from twin_server.api.errors import document_errors

MACHINE_ID = "machine_id"


def document_machine_ids(schema: dict[str, Any], machine_ids: Sequence[str]) -> dict[str, Any]:
    """``schema`` with every ``machine_id`` (path parameter or body field) an enum of
    ``machine_ids``, the machines this server is configured with (unchanged when none is)."""
    if not machine_ids:
        return schema
    enum = list(machine_ids)
    for operations in schema.get("paths", {}).values():
        for op in operations.values():
            for param in op.get("parameters", ()):
                if param.get("name") == MACHINE_ID and param.get("in") == "path":
                    param["schema"]["enum"] = enum
    for component in schema.get("components", {}).get("schemas", {}).values():
        field = component.get("properties", {}).get(MACHINE_ID)
        if field is not None:
            field["enum"] = enum
    return schema


def install_openapi(app: FastAPI, machine_ids: Sequence[str]) -> None:
    """Serve :func:`document_errors` and :func:`document_machine_ids` applied to FastAPI's
    schema of ``app`` at ``/openapi.json`` (built once, at the first request)."""

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            schema = get_openapi(
                title=app.title, version=app.version, summary=app.summary, routes=app.routes
            )
            app.openapi_schema = document_machine_ids(document_errors(schema), machine_ids)
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
