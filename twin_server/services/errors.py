"""Errors of the service layer that the REST layer maps to status codes (``api/errors.py``)."""

from __future__ import annotations

from shared.errors import ContourTwinError


class NotFoundError(ContourTwinError, LookupError):
    """No stored resource has the requested id."""


class PayloadTooLargeError(ContourTwinError, ValueError):
    """An upload is larger than the ``max_upload_bytes`` setting."""


class UnsupportedMediaTypeError(ContourTwinError, ValueError):
    """An upload's content type is none of those the endpoint reads."""


class UnauthorizedError(ContourTwinError, PermissionError):
    """A state-changing request without the API token (required beyond loopback)."""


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
