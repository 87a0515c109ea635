"""NURBS direct interpolation at the cycle time, feed scheduling with look-ahead, limit checks.

``interpolate(path, machine, options)`` turns a :class:`~twin_server.toolpath.nurbs.DualNurbsPath`
into per-cycle tool-tip points, orientations, feeds and axis commands that respect the programmed
feed, the chord error, the tool-tip acceleration and jerk and every axis' velocity, acceleration
and jerk limits; :func:`check_limits` verifies such a result by finite differences.
"""

from twin_server.interpolation.arclength import ArcLengthTable
from twin_server.interpolation.interpolator import (
    CRUISE_FRACTION,
    Interpolation,
    InterpolationSummary,
    check_limits,
    interpolate,
)
from twin_server.interpolation.limits import DEFAULT_SLACK, LimitReport
from twin_server.interpolation.options import InterpolationError, InterpolationOptions

__all__ = [
    "CRUISE_FRACTION",
    "DEFAULT_SLACK",
    "ArcLengthTable",
    "Interpolation",
    "InterpolationError",
    "InterpolationOptions",
    "InterpolationSummary",
    "LimitReport",
    "check_limits",
    "interpolate",
]
