"""The toolpath as the twin sees it: a dual NURBS plus processing information (SI), and its summary.

A :class:`Toolpath` is what every importer returns and every consumer (interpolator, REST, CLI)
takes: the :class:`~twin_server.toolpath.nurbs.DualNurbsPath` with its programmed feed, optional
per-path limits and, for imported G-code, the report of the fit that produced the curves.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from twin_server.toolpath.nurbs import DualNurbsPath, Nurbs, OrientationForm, ToolpathError

Array = NDArray[np.float64]

# Samples per knot span for sampled figures (bounds, the zero-orientation check). A span of a
# cubic has at most a few extrema per coordinate, so 64 samples bound it to well below 0.1 %.
SAMPLES_PER_SPAN = 64
# Gauss-Legendre nodes per sub-interval and sub-intervals per knot span for the arc length.
_GAUSS_NODES, _GAUSS_WEIGHTS = np.polynomial.legendre.leggauss(10)
_SUBINTERVALS_PER_SPAN = 4
# A second-point curve must keep its stated distance at the control points within this ratio:
# loose enough for CAM output rounded to 4 decimals, tight enough to catch a unit mistake.
SECOND_POINT_DISTANCE_RTOL = 0.01
# Bounds of every toolpath (docs/toolpaths.md): shorter paths are degenerate (all points equal
# or rounding noise, nothing to interpolate), feeds outside the range are unit mistakes. 1 µm is
# the finest feature a five-axis contour carries; 0.001 mm/s (0.06 mm/min) is below any cutting
# feed, 10 m/s (600 m/min) above the rapid traverse of linear-motor machines.
MIN_LENGTH_M = 1e-6
FEED_MIN_M_PER_S = 1e-6
FEED_MAX_M_PER_S = 10.0
CONTROL_CHARACTERS = re.compile(r"[\x00-\x1f\x7f]")


@dataclass(frozen=True, slots=True)
class ToolpathLimits:
    """Optional per-path limits, SI; ``None`` leaves the interpolator's own setting in force.

    Attributes
    ----------
    tip_acceleration_max_m_per_s2 : float or None
        Tangential tool-tip acceleration, m/s^2.
    tip_jerk_max_m_per_s3 : float or None
        Tangential tool-tip jerk, m/s^3.
    chord_error_max_m : float or None
        Largest chord error between consecutive interpolation points, m.
    """

    tip_acceleration_max_m_per_s2: float | None = None
    tip_jerk_max_m_per_s3: float | None = None
    chord_error_max_m: float | None = None

    def __post_init__(self) -> None:
        for name in (
            "tip_acceleration_max_m_per_s2",
            "tip_jerk_max_m_per_s3",
            "chord_error_max_m",
        ):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and value > 0):
                raise ToolpathError(f"limits.{name}: expected a finite value > 0, got {value!r}")


@dataclass(frozen=True, slots=True)
class FitReport:
    """How closely the curves of an imported program reproduce the programmed poses.

    Attributes
    ----------
    n_points : int
        Programmed poses the fit was checked on.
    n_control_points : int
        Control points of the resulting curves.
    tip_tolerance_m, orientation_tolerance_rad : float
        The tolerances the fit had to meet.
    tip_error_max_m : float
        Largest distance between a programmed tool tip and the curve at its parameter, m.
    orientation_error_max_rad : float
        Largest angle between a programmed and the fitted orientation, rad.
    chord_midpoint_deviation_max_m : float
        Largest distance between the midpoint of a programmed straight move and the curve at the
        middle of its parameter interval, m: how far the smooth curve leaves the polyline between
        the points; a G01 import refuses more than ``GcodeOptions.chord_deviation_max_m``.
        0 where not applicable.
    chord_midpoint_deviation_segment : int
        Index of the move (between fitted poses ``i`` and ``i + 1``) where that largest
        deviation is; -1 where not applicable.
    chord_points_added : int
        Points added on the programmed straight moves (their midpoints) so that the curve keeps
        within the chord tolerance at corners; ``n_points`` counts the programmed ones.
    """

    n_points: int
    n_control_points: int
    tip_tolerance_m: float
    orientation_tolerance_rad: float
    tip_error_max_m: float
    orientation_error_max_rad: float
    chord_midpoint_deviation_max_m: float = 0.0
    chord_midpoint_deviation_segment: int = -1
    chord_points_added: int = 0


@dataclass(frozen=True, eq=False)
class Toolpath:
    """A five-axis toolpath with its processing information.

    Parameters
    ----------
    name : str
    path : DualNurbsPath
        Tool-tip curve, orientation curve and programmed feed (m/s).
    limits : ToolpathLimits
        Optional per-path limits.
    second_point_distance_m : float or None
        For :attr:`OrientationForm.SECOND_POINT`: the stated distance of Q(u) from the tip, m
        (checked at the control points within 1 %); ``None`` for the vector form.
    description : str
    fit : FitReport or None
        Set by the G-code importers whose curves are fitted; ``None`` for exact data.
    source_lines : tuple of (float, int) pairs
        For a toolpath imported from G-code: ``(u, line)`` sites sorted by the path parameter
        ``u``, the program line each place of the curve comes from (a fitted G01 pose, a G06.2
        knot), so that errors found on the path can name the program lines
        (:func:`lines_at`); empty for other sources. Not part of the JSON document.

    Attributes
    ----------
    length_m : float
        Arc length of the tool-tip curve, m (computed once here).

    Raises
    ------
    ToolpathError
        Distance missing or given for the wrong form, distance not kept at the control points,
        the orientation vanishes somewhere on the path, the tool-tip curve is shorter than
        :data:`MIN_LENGTH_M`, the feed is outside [:data:`FEED_MIN_M_PER_S`,
        :data:`FEED_MAX_M_PER_S`] or the name holds control characters.
    """

    name: str
    path: DualNurbsPath
    limits: ToolpathLimits = field(default_factory=ToolpathLimits)
    second_point_distance_m: float | None = None
    description: str = ""
    fit: FitReport | None = None
    source_lines: tuple[tuple[float, int], ...] = ()
    length_m: float = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not self.name or CONTROL_CHARACTERS.search(self.name):
            raise ToolpathError(
                f"name: expected a non-empty name without control characters, got {self.name!r}",
                where="name",
            )
        feed = self.path.feed_m_per_s
        if not FEED_MIN_M_PER_S <= feed <= FEED_MAX_M_PER_S:
            raise ToolpathError(
                f"feed_mm_per_s: expected {FEED_MIN_M_PER_S * 1e3:g} to "
                f"{FEED_MAX_M_PER_S * 1e3:g} mm/s, got {feed * 1e3:.6g} mm/s",
                where="feed_mm_per_s",
            )
        _check_source_lines(self.source_lines)
        second = self.path.form is OrientationForm.SECOND_POINT
        d = self.second_point_distance_m
        if second and d is None:
            raise ToolpathError("a second-point orientation curve needs its stated distance")
        if not second and d is not None:
            raise ToolpathError("a stated distance only applies to the second-point form")
        if d is not None:
            if not (math.isfinite(d) and d > 0):
                raise ToolpathError(f"distance: expected a finite value > 0, got {d!r}")
            gaps = np.linalg.norm(self.path.second.points - self.path.tip.points, axis=1)
            bad = np.abs(gaps - d) > SECOND_POINT_DISTANCE_RTOL * d
            if np.any(bad):
                i = int(np.argmax(bad))
                raise ToolpathError(
                    f"second-point control point {i} is {gaps[i] * 1e3:.6g} mm from the tip "
                    f"control point, not the stated {d * 1e3:.6g} mm (within 1 %)",
                    where=f"orientation.points_mm.{i}",
                )
        length = arc_length_m(self.path.tip)
        if not length >= MIN_LENGTH_M:
            raise ToolpathError(
                f"tip_mm: the tool-tip path is {length * 1e3:.3g} mm long, shorter than the "
                f"minimum {MIN_LENGTH_M * 1e3:g} mm (all points equal, or nothing to machine)",
                where="tip_mm",
            )
        object.__setattr__(self, "length_m", length)
        # Raises if the orientation is zero anywhere on the sampled path.
        self.path.orientation(span_samples(self.path.tip))


def _check_source_lines(sites: tuple[tuple[float, int], ...]) -> None:
    """Raise :class:`ToolpathError` unless ``sites`` are ``(finite u, line >= 1)`` pairs sorted
    by ``u``."""
    previous = -math.inf
    for i, site in enumerate(sites):
        ok = len(site) == 2 and isinstance(site[1], int) and not isinstance(site[1], bool)
        if not ok or not math.isfinite(site[0]) or site[1] < 1:
            raise ToolpathError(
                f"source_lines.{i}: expected a pair (finite u, line number >= 1), got {site!r}",
                where=f"source_lines.{i}",
            )
        if site[0] < previous:
            raise ToolpathError(
                f"source_lines.{i}: expected sites sorted by u, got u = {site[0]!r} after "
                f"{previous!r}",
                where=f"source_lines.{i}",
            )
        previous = site[0]


def lines_at(toolpath: Toolpath, u: float) -> tuple[int, int] | None:
    """The program lines around the path parameter ``u``: ``(first, last)``, equal when ``u``
    lies on a site or between two sites of one line; ``None`` without :attr:`source_lines`.

    Between two sites the lines of both are named (the G01 move from the pose of ``first`` to
    the pose of ``last``, the G06.2 knot span from the block of ``first`` to that of ``last``);
    outside the sites the nearest one.
    """
    sites = toolpath.source_lines
    if not sites or not math.isfinite(u):
        return None
    us = np.fromiter((site[0] for site in sites), dtype=np.float64, count=len(sites))
    k = int(np.searchsorted(us, u, side="right"))
    if k == 0:
        return sites[0][1], sites[0][1]
    before = sites[k - 1]
    if k == len(sites) or before[0] == u:
        return before[1], before[1]
    return before[1], sites[k][1]


@dataclass(frozen=True, slots=True)
class ToolpathSummary:
    """Figures of a toolpath at its programmed feed, SI.

    Attributes
    ----------
    length_m : float
        Arc length of the tool-tip curve, m.
    bounds_min_m, bounds_max_m : tuple of 3 floats
        Axis-aligned box of the tool tip (sampled), m.
    machining_time_s : float
        Length over programmed feed, s (no acceleration phases).
    feed_m_per_s : float
    """

    length_m: float
    bounds_min_m: tuple[float, float, float]
    bounds_max_m: tuple[float, float, float]
    machining_time_s: float
    feed_m_per_s: float


def _spans(curve: Nurbs) -> Array:
    """Non-empty knot spans ``(s, 2)`` as ``[u_start, u_end]`` rows."""
    breaks = np.unique(curve.knots)
    return np.column_stack([breaks[:-1], breaks[1:]])


def span_samples(curve: Nurbs, per_span: int = SAMPLES_PER_SPAN) -> Array:
    """Parameters ``(m,)``: ``per_span`` + 1 evenly spaced samples in every non-empty knot span."""
    spans = _spans(curve)
    t = np.linspace(0.0, 1.0, per_span + 1)
    u = (spans[:, :1] + (spans[:, 1:] - spans[:, :1]) * t[None, :]).ravel()
    return np.unique(u)


def arc_length_m(curve: Nurbs) -> float:
    """Arc length of ``curve`` in m: Gauss-Legendre quadrature of ``|C'(u)|`` per knot span."""
    spans = _spans(curve)
    edges = np.linspace(0.0, 1.0, _SUBINTERVALS_PER_SPAN + 1)
    lo = (spans[:, :1] + (spans[:, 1:] - spans[:, :1]) * edges[None, :-1]).ravel()
    hi = (spans[:, :1] + (spans[:, 1:] - spans[:, :1]) * edges[None, 1:]).ravel()
    half = 0.5 * (hi - lo)
    u = (0.5 * (hi + lo))[:, None] + half[:, None] * _GAUSS_NODES[None, :]
    speed = np.linalg.norm(curve.derivatives(u.ravel(), 1)[1], axis=1).reshape(u.shape)
    return float(np.sum(half * (speed @ _GAUSS_WEIGHTS)))


def summarize(toolpath: Toolpath) -> ToolpathSummary:
    """Length, bounds and machining time at the programmed feed of ``toolpath``."""
    tip = toolpath.path.tip
    length = toolpath.length_m
    pts = tip(span_samples(tip))
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    feed = toolpath.path.feed_m_per_s
    return ToolpathSummary(
        length_m=length,
        bounds_min_m=(float(lo[0]), float(lo[1]), float(lo[2])),
        bounds_max_m=(float(hi[0]), float(hi[1]), float(hi[2])),
        machining_time_s=length / feed,
        feed_m_per_s=feed,
    )
