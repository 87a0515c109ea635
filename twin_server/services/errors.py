"""Errors of the service layer (domain errors under the one root, ``shared.errors``); the REST
layer maps them to status codes in its one table (``api/errors.py``), which also holds the
errors only HTTP has (upload size, media type, authorization)."""

from __future__ import annotations

from shared.errors import ContourTwinError


class NotFoundError(ContourTwinError, LookupError):
    """No stored resource has the requested id."""


class ConflictError(ContourTwinError, RuntimeError):
    """The request conflicts with the resource's state: a busy machine, a plan not yet done
    (HTTP 409)."""


class LimitExceededError(ContourTwinError, ValueError):
    """A request would make the server spend more than a limit setting allows (the cycles of an
    interpolation or plan); refused before the spending (HTTP 422)."""


class FieldError(ContourTwinError, ValueError):
    """A request value breaks a rule its schema cannot state (``to`` before ``from``); ``where``
    is the field path (``query.to``) (HTTP 422)."""

    def __init__(self, message: str, *, where: str) -> None:
        super().__init__(message)
        self.where = where
