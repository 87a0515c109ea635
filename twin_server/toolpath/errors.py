"""The error of every toolpath rule (NURBS data, G-code, the JSON form), with where it broke."""

from __future__ import annotations

from shared.errors import ContourTwinError


class ToolpathError(ContourTwinError, ValueError):
    """A toolpath (NURBS data, G-code, JSON body) that breaks a rule; the message says which.

    ``where`` locates the problem for callers that report it apart from the message: a field
    path of the JSON form (``"tip_mm.3"``), a G-code line (``"line 12"``) or, for the checks of
    :class:`~twin_server.toolpath.nurbs.Nurbs`, the argument (``"knots"``); ``None`` when there
    is no better place than the whole toolpath.
    """

    def __init__(self, message: str, *, where: str | None = None) -> None:
        super().__init__(message)
        self.where = where
