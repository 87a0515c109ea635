"""Settings of the interpolator (one frozen, validated dataclass) and its error type."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from shared.errors import ContourTwinError


class InterpolationError(ContourTwinError, ValueError):
    """The interpolator cannot plan this path under these settings; the message says why.

    Attributes
    ----------
    s_m, u : float or None
        Where on the path (tool-tip arc length in m, NURBS parameter), when the error is local.
    axis : str or None
        The channel whose limit was broken (``"axis C"``, ``"tool tip"``), when known.
    limit : str or None
        The limit that binds the feed at that place, in words with its value.
    """

    def __init__(
        self,
        message: str,
        *,
        s_m: float | None = None,
        u: float | None = None,
        axis: str | None = None,
        limit: str | None = None,
    ) -> None:
        super().__init__(message)
        self.s_m = s_m
        self.u = u
        self.axis = axis
        self.limit = limit


@dataclass(frozen=True, slots=True)
class InterpolationOptions:
    """Settings of :func:`~twin_server.interpolation.interpolate`, SI units.

    Parameters
    ----------
    chord_error_max_m : float
        Largest distance between the chord of two consecutive cycle points and the tool-tip curve
        between them, m. Default 1e-6 (1 µm).
    tip_acceleration_max_m_per_s2 : float or None
        Largest tool-tip acceleration (norm of the vector), m/s². ``None`` (default): the smallest
        acceleration limit of the machine's X, Y, Z axes.
    tip_jerk_max_m_per_s3 : float or None
        Largest tool-tip jerk (norm of the vector), m/s³. ``None`` (default): the smallest jerk
        limit of the machine's X, Y, Z axes.
    feed_override : float
        Factor on the programmed feed, 0 < value <= 2. Default 1.
    limit_margin : float
        The planner uses ``(1 - limit_margin)`` of every axis and tool-tip limit (velocity,
        acceleration, jerk), leaving the rest for the discretisation at the cycle time and the
        finite-difference check. 0 <= value < 0.5. Default 0.02.
    grid_step_m : float
        Arc-length step of the grid the feed is scheduled on (limit curve, axis derivatives
        dq/ds), m. Default 2e-4 (0.2 mm, 5 points per mm).
    table_step_m : float
        Largest arc-length step of the arc-length table s(u) (Simpson quadrature per interval,
        quintic Hermite inverse); every knot span gets at least 4 intervals, and intervals are
        halved until the table is consistent to 1e-6 (see docs/interpolation.md). Default 2e-3.
    grid_refine_max : int
        Where A or C turn by more than 0.02 rad per grid step (near the rotary singularity) the
        grid is sampled again up to this many times finer, so that the planned speed follows a
        fast rotary turn closely. 1 turns this off. Default 16.
    max_grid_points : int
        Bound on the points of that finer grid (memory and time per interpolation); the
        refinement factor is lowered to stay within it. Default 2,000,000.
    max_repair_iterations : int
        How often the planner may lower the limit curve where a planned profile broke a limit
        before it gives up with :class:`InterpolationError`. Default 12.
    singularity_cone_rad : float
        Half-angle of the cone around the C axis (tool tilt from A = a0) inside which the
        commanded orientation may deviate from the programmed one so that C need not spin near
        the rotary singularity (docs/interpolation.md). 0 < value <= 0.5. Default 0.035 (2.0 deg).
    orientation_tolerance_rad : float
        Largest angle between the commanded and the programmed tool orientation inside that cone;
        outside it the orientation is the programmed one. 0 < value <= 0.05 and below the cone.
        Default 0.002 (2 mrad, 0.11 deg).
    max_cycles : int
        Refuse paths that would take more cycles than this (a near-zero limit somewhere makes the
        schedule endless). Default 20,000,000 (11 h at 2 ms).
    """

    chord_error_max_m: float = 1e-6
    tip_acceleration_max_m_per_s2: float | None = None
    tip_jerk_max_m_per_s3: float | None = None
    feed_override: float = 1.0
    limit_margin: float = 0.02
    grid_step_m: float = 2e-4
    table_step_m: float = 2e-3
    grid_refine_max: int = 16
    max_grid_points: int = 2_000_000
    max_repair_iterations: int = 12
    singularity_cone_rad: float = 0.035
    orientation_tolerance_rad: float = 0.002
    max_cycles: int = 20_000_000

    def __post_init__(self) -> None:
        positive = ("chord_error_max_m", "grid_step_m", "table_step_m")
        for name in positive:
            _check_range(name, getattr(self, name), 0.0, math.inf, low_open=True)
        for name in ("tip_acceleration_max_m_per_s2", "tip_jerk_max_m_per_s3"):
            value = getattr(self, name)
            if value is not None:
                _check_range(name, value, 0.0, math.inf, low_open=True)
        _check_range("feed_override", self.feed_override, 0.0, 2.0, low_open=True)
        _check_range("limit_margin", self.limit_margin, 0.0, 0.5, high_open=True)
        if self.chord_error_max_m > 1e-3:
            raise InterpolationError(
                f"chord_error_max_m: expected <= 1e-3 m, got {self.chord_error_max_m!r}"
            )
        if self.grid_step_m > 5e-3 or self.table_step_m > 5e-2:
            raise InterpolationError(
                "grid_step_m must be <= 5e-3 m and table_step_m <= 5e-2 m, got "
                f"{self.grid_step_m!r} and {self.table_step_m!r}"
            )
        _check_range("singularity_cone_rad", self.singularity_cone_rad, 0.0, 0.5, low_open=True)
        _check_range(
            "orientation_tolerance_rad", self.orientation_tolerance_rad, 0.0, 0.05, low_open=True
        )
        if self.orientation_tolerance_rad >= self.singularity_cone_rad:
            raise InterpolationError(
                "orientation_tolerance_rad: expected a value below singularity_cone_rad "
                f"({self.singularity_cone_rad!r}), got {self.orientation_tolerance_rad!r}"
            )
        for name in ("max_repair_iterations", "max_cycles", "grid_refine_max", "max_grid_points"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise InterpolationError(f"{name}: expected an integer >= 1, got {value!r}")

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        """Names of all settings, in declaration order."""
        return tuple(f.name for f in fields(cls))


def _check_range(
    name: str,
    value: object,
    low: float,
    high: float,
    *,
    low_open: bool = False,
    high_open: bool = False,
) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise InterpolationError(f"{name}: expected a number, got {value!r}")
    v = float(value)
    too_low = v <= low if low_open else v < low
    too_high = v >= high if high_open else v > high
    if not math.isfinite(v) or too_low or too_high:
        lo = "(" if low_open else "["
        hi = ")" if high_open else "]"
        raise InterpolationError(
            f"{name}: expected a value in {lo}{low:g}, {high:g}{hi}, got {v!r}"
        )
