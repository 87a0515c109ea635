"""The JSON form of a toolpath (pydantic, edge units mm and mm/s) and its conversion to SI.

:class:`ToolpathDocument` is the one JSON format: the REST body, the shipped standard paths and
what the repository stores. It is validated here once, and converted to the SI domain object
:class:`~twin_server.toolpath.model.Toolpath`; every problem becomes a
:class:`~twin_server.toolpath.nurbs.ToolpathError` whose ``where`` is the field path
(``tip_mm.3.1``). The format is described in docs/toolpaths.md.
"""

from __future__ import annotations

import json
import math
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, Strict, ValidationError

from shared.units import M_PER_MM, MM_PER_M
from twin_server.toolpath.model import (
    FEED_MAX_M_PER_S,
    FEED_MIN_M_PER_S,
    FitReport,
    Toolpath,
    ToolpathLimits,
    ToolpathSummary,
)
from twin_server.toolpath.nurbs import DualNurbsPath, Nurbs, OrientationForm, ToolpathError

FiniteFloat = Annotated[float, Strict(), Field(allow_inf_nan=False)]
PositiveFloat = Annotated[float, Strict(), Field(gt=0, allow_inf_nan=False)]
Point3 = tuple[FiniteFloat, FiniteFloat, FiniteFloat]
NAME_PATTERN = r"^[^\x00-\x1f\x7f]+$"
"""A name: no control characters (a NUL cannot be stored in a PostgreSQL text column)."""
TEXT_PATTERN = r"^[^\x00-\x08\x0b\x0c\x0e-\x1f\x7f]*$"
"""Free text: no control characters but tab and line breaks."""
Name = Annotated[str, Field(min_length=1, max_length=100, pattern=NAME_PATTERN)]
FEED_MIN_MM_PER_S = FEED_MIN_M_PER_S * MM_PER_M
FEED_MAX_MM_PER_S = FEED_MAX_M_PER_S * MM_PER_M


def _bounded(lo: float, hi: float, description: str) -> Any:
    return Field(ge=lo, le=hi, allow_inf_nan=False, description=description)


class _Document(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class VectorOrientation(_Document):
    """The second curve is the tool orientation itself (normalised after evaluation)."""

    form: Literal["vector"] = "vector"
    points: Annotated[
        list[Point3],
        Field(
            min_length=2,
            description="Control points of the orientation curve: vectors from the tool tip "
            "towards the pivot (A = 0 is (0, 0, -1)); any length > 0, one per tip control point.",
        ),
    ]


class SecondPointOrientation(_Document):
    """The second curve Q(u) is a point on the tool axis at a stated distance from the tip."""

    form: Literal["second_point"] = "second_point"
    distance_mm: Annotated[
        PositiveFloat, Field(description="Stated distance of Q from the tip, mm")
    ]
    points_mm: Annotated[
        list[Point3],
        Field(
            min_length=2,
            description="Control points of Q(u), mm, one per tip control point; each within 1 % "
            "of distance_mm from its tip control point, on the pivot side.",
        ),
    ]


Orientation = Annotated[VectorOrientation | SecondPointOrientation, Field(discriminator="form")]


class LimitsDocument(_Document):
    """Optional per-path limits; omitted ones leave the interpolator's setting in force."""

    tip_acceleration_mm_per_s2: Annotated[
        float | None, Strict(), _bounded(1e-2, 1e6, "Tangential tool-tip acceleration, mm/s^2")
    ] = None
    tip_jerk_mm_per_s3: Annotated[
        float | None, Strict(), _bounded(1e-1, 1e9, "Tangential tool-tip jerk, mm/s^3")
    ] = None
    chord_error_mm: Annotated[
        float | None, Strict(), _bounded(1e-6, 10.0, "Largest chord error, mm")
    ] = None


# The OpenAPI example of the upload: a straight 10 mm move, the tool tilted 10 deg about X.
_EXAMPLE: dict[str, Any] = {
    "name": "line",
    "degree": 1,
    "knots": [0.0, 0.0, 1.0, 1.0],
    "tip_mm": [[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]],
    "orientation": {
        "form": "vector",
        "points": [[0.0, 0.173648178, -0.984807753], [0.0, 0.173648178, -0.984807753]],
    },
    "feed_mm_per_s": 20.0,
}


class ToolpathDocument(_Document):
    """A five-axis toolpath as dual NURBS (lengths in mm, feed in mm/s).

    Both curves share ``degree``, ``knots`` and ``weights``; ``knots`` are plain parameter values
    (no unit), clamped and non-decreasing with ``len(knots) = len(tip_mm) + degree + 1``.
    """

    model_config = ConfigDict(json_schema_extra={"examples": [_EXAMPLE]})

    format_version: Literal[1] = 1
    name: Name
    description: Annotated[str, Field(max_length=2000, pattern=TEXT_PATTERN)] = ""
    degree: Annotated[int, Strict(), Field(ge=1, le=9)]
    knots: Annotated[list[FiniteFloat], Field(min_length=4)]
    weights: Annotated[
        list[PositiveFloat] | None,
        Field(description="One weight per control point, shared by both curves; default all 1"),
    ] = None
    tip_mm: Annotated[
        list[Point3], Field(min_length=2, description="Control points of the tool tip P(u), mm")
    ]
    orientation: Orientation
    feed_mm_per_s: Annotated[
        float,
        Strict(),
        _bounded(FEED_MIN_MM_PER_S, FEED_MAX_MM_PER_S, "Programmed tool-tip feed, mm/s"),
    ]
    limits: LimitsDocument | None = None


class FitDocument(_Document):
    """The fit report of an imported G-code program, mm and deg."""

    n_points: int
    n_control_points: int
    tip_tolerance_mm: float
    orientation_tolerance_deg: float
    tip_error_max_mm: float
    orientation_error_max_deg: float
    chord_midpoint_deviation_max_mm: float
    chord_points_added: int = 0


class SummaryDocument(_Document):
    """Length, tool-tip bounds and machining time at the programmed feed (mm, s)."""

    length_mm: float
    bounds_min_mm: tuple[float, float, float]
    bounds_max_mm: tuple[float, float, float]
    machining_time_s: float
    feed_mm_per_s: float


_ORIENTATION_TAGS = {"vector", "second_point"}


def _where(loc: tuple[int | str, ...]) -> str | None:
    # pydantic puts the discriminator tag of a union member into the location; the JSON has none.
    parts = [
        str(part)
        for i, part in enumerate(loc)
        if not (i > 0 and loc[i - 1] == "orientation" and part in _ORIENTATION_TAGS)
    ]
    return ".".join(parts) or None


def _validation_error(exc: ValidationError) -> ToolpathError:
    errors = exc.errors()
    messages = []
    for err in errors:
        where = _where(err["loc"])
        msg = err["msg"]
        if err["type"] == "extra_forbidden":
            msg = "unknown field (check spelling and the unit in the field name)"
        messages.append(f"{where}: {msg}" if where else msg)
    return ToolpathError("; ".join(messages), where=_where(errors[0]["loc"]))


def validate_document(data: str | bytes | dict[str, Any]) -> ToolpathDocument:
    """Validate JSON text or a decoded object as a :class:`ToolpathDocument`.

    Raises
    ------
    ToolpathError
        With ``where`` the field path of the first problem (``None`` for a JSON syntax error).
    """
    try:
        if isinstance(data, dict):
            return ToolpathDocument.model_validate(data)
        return ToolpathDocument.model_validate_json(data)
    except ValidationError as exc:
        raise _validation_error(exc) from None


def _curve(doc: ToolpathDocument, points: list[Point3], scale: float, field: str) -> Nurbs:
    """One curve of ``doc``; a :class:`Nurbs` complaint about ``points`` names ``field``."""
    try:
        return Nurbs(doc.degree, doc.knots, np.asarray(points) * scale, doc.weights)
    except ToolpathError as exc:
        if exc.where != "points":
            raise
        raise ToolpathError(field + str(exc)[len("points") :], where=field) from None


def toolpath_from_document(doc: ToolpathDocument) -> Toolpath:
    """Convert a validated document to the SI :class:`Toolpath`; raises :class:`ToolpathError`."""
    n = len(doc.tip_mm)
    if doc.weights is not None and len(doc.weights) != n:
        raise ToolpathError(
            f"weights: expected one per control point ({n}), got {len(doc.weights)}",
            where="weights",
        )
    tip = _curve(doc, doc.tip_mm, M_PER_MM, "tip_mm")
    o = doc.orientation
    if isinstance(o, VectorOrientation):
        field, points, scale = "orientation.points", o.points, 1.0
        form, distance_m = OrientationForm.VECTOR, None
    else:
        field, points, scale = "orientation.points_mm", o.points_mm, M_PER_MM
        form, distance_m = OrientationForm.SECOND_POINT, o.distance_mm * M_PER_MM
    if len(points) != n:
        raise ToolpathError(
            f"{field}: expected one per tip control point ({n}), got {len(points)}", where=field
        )
    zero = np.linalg.norm(np.asarray(points), axis=1) == 0.0
    if form is OrientationForm.VECTOR and np.any(zero):
        i = int(np.argmax(zero))
        raise ToolpathError(f"{field}.{i}: the zero vector is no orientation", where=f"{field}.{i}")
    lim = doc.limits or LimitsDocument()
    return Toolpath(
        name=doc.name,
        description=doc.description,
        path=DualNurbsPath(
            tip, _curve(doc, points, scale, field), form, doc.feed_mm_per_s * M_PER_MM
        ),
        second_point_distance_m=distance_m,
        limits=ToolpathLimits(
            tip_acceleration_max_m_per_s2=_scaled(lim.tip_acceleration_mm_per_s2, M_PER_MM),
            tip_jerk_max_m_per_s3=_scaled(lim.tip_jerk_mm_per_s3, M_PER_MM),
            chord_error_max_m=_scaled(lim.chord_error_mm, M_PER_MM),
        ),
    )


def _scaled(value: float | None, factor: float) -> float | None:
    return None if value is None else value * factor


def _points(array: np.ndarray, factor: float) -> list[Point3]:
    return [(float(x), float(y), float(z)) for x, y, z in array * factor]


def toolpath_to_document(toolpath: Toolpath) -> ToolpathDocument:
    """The JSON form of ``toolpath`` (mm, mm/s).

    Raises :class:`ToolpathError` if the two curves carry different weights (the JSON form shares
    one list).
    """
    path = toolpath.path
    if not np.array_equal(path.tip.weights, path.second.weights):
        raise ToolpathError("the JSON form shares one weight list: the curves' weights differ")
    orientation: VectorOrientation | SecondPointOrientation
    if path.form is OrientationForm.VECTOR:
        orientation = VectorOrientation(points=_points(path.second.points, 1.0))
    else:
        assert toolpath.second_point_distance_m is not None  # guaranteed by Toolpath
        orientation = SecondPointOrientation(
            distance_mm=toolpath.second_point_distance_m * MM_PER_M,
            points_mm=_points(path.second.points, MM_PER_M),
        )
    lim = toolpath.limits
    limits = LimitsDocument(
        tip_acceleration_mm_per_s2=_scaled(lim.tip_acceleration_max_m_per_s2, MM_PER_M),
        tip_jerk_mm_per_s3=_scaled(lim.tip_jerk_max_m_per_s3, MM_PER_M),
        chord_error_mm=_scaled(lim.chord_error_max_m, MM_PER_M),
    )
    weights = path.tip.weights
    return ToolpathDocument(
        name=toolpath.name,
        description=toolpath.description,
        degree=path.tip.degree,
        knots=[float(k) for k in path.tip.knots],
        weights=None if np.all(weights == 1.0) else [float(w) for w in weights],
        tip_mm=_points(path.tip.points, MM_PER_M),
        orientation=orientation,
        feed_mm_per_s=path.feed_m_per_s * MM_PER_M,
        limits=None if limits == LimitsDocument() else limits,
    )


def parse_toolpath_json(text: str | bytes) -> Toolpath:
    """Validate and convert the JSON form; raises :class:`ToolpathError` with the field path."""
    return toolpath_from_document(validate_document(text))


def _layout(value: Any, indent: int) -> str:
    """JSON text with number lists on one line and lists of lists one item per line."""
    pad = " " * indent
    if isinstance(value, dict):
        items = [f'{pad}  "{k}": {_layout(v, indent + 2)}' for k, v in value.items()]
        return "{\n" + ",\n".join(items) + f"\n{pad}}}"
    if isinstance(value, list) and value and isinstance(value[0], list | dict):
        items = [f"{pad}  {_layout(v, indent + 2)}" for v in value]
        return "[\n" + ",\n".join(items) + f"\n{pad}]"
    if isinstance(value, list):
        return "[" + ", ".join(_layout(v, indent) for v in value) + "]"
    if isinstance(value, float):
        # 12 significant digits hide the mm <-> m conversion noise (20.000000000000004).
        return json.dumps(float(f"{value:.12g}"))
    return json.dumps(value)


def toolpath_to_json(toolpath: Toolpath) -> str:
    """The JSON text of ``toolpath``: unset optional fields left out, one control point a line."""
    doc = toolpath_to_document(toolpath).model_dump(mode="json", exclude_none=True)
    return _layout(doc, 0)


def fit_to_document(fit: FitReport) -> FitDocument:
    """Edge units (mm, deg) of a fit report."""
    return FitDocument(
        n_points=fit.n_points,
        n_control_points=fit.n_control_points,
        tip_tolerance_mm=fit.tip_tolerance_m * MM_PER_M,
        orientation_tolerance_deg=math.degrees(fit.orientation_tolerance_rad),
        tip_error_max_mm=fit.tip_error_max_m * MM_PER_M,
        orientation_error_max_deg=math.degrees(fit.orientation_error_max_rad),
        chord_midpoint_deviation_max_mm=fit.chord_midpoint_deviation_max_m * MM_PER_M,
        chord_points_added=fit.chord_points_added,
    )


def summary_to_document(summary: ToolpathSummary) -> SummaryDocument:
    """Edge units (mm, s) of a toolpath summary."""
    lo = summary.bounds_min_m
    hi = summary.bounds_max_m
    return SummaryDocument(
        length_mm=summary.length_m * MM_PER_M,
        bounds_min_mm=(lo[0] * MM_PER_M, lo[1] * MM_PER_M, lo[2] * MM_PER_M),
        bounds_max_mm=(hi[0] * MM_PER_M, hi[1] * MM_PER_M, hi[2] * MM_PER_M),
        machining_time_s=summary.machining_time_s,
        feed_mm_per_s=summary.feed_m_per_s * MM_PER_M,
    )
