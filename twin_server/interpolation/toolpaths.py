"""A toolpath's own limits as interpolator options, and its interpolation.

The one way every caller interpolates a :class:`~twin_server.toolpath.model.Toolpath` (the plan
pipeline, the REST service, ``contour-twin interpolate``), so all honour the path's limits.
"""

from __future__ import annotations

from dataclasses import replace

from shared.machine import Machine
from twin_server.interpolation.interpolator import Interpolation, interpolate
from twin_server.interpolation.options import InterpolationOptions
from twin_server.toolpath.model import Toolpath


def options_for(
    toolpath: Toolpath,
    *,
    feed_override: float = 1.0,
    max_cycles: int | None = None,
) -> InterpolationOptions:
    """Interpolator options with ``toolpath``'s own limits where it states them."""
    options = InterpolationOptions(feed_override=feed_override)
    lim = toolpath.limits
    if lim.chord_error_max_m is not None:
        options = replace(options, chord_error_max_m=lim.chord_error_max_m)
    if lim.tip_acceleration_max_m_per_s2 is not None:
        options = replace(options, tip_acceleration_max_m_per_s2=lim.tip_acceleration_max_m_per_s2)
    if lim.tip_jerk_max_m_per_s3 is not None:
        options = replace(options, tip_jerk_max_m_per_s3=lim.tip_jerk_max_m_per_s3)
    if max_cycles is not None:
        options = replace(options, max_cycles=max_cycles)
    return options


def interpolate_toolpath(
    toolpath: Toolpath,
    machine: Machine,
    *,
    feed_override: float = 1.0,
    max_cycles: int | None = None,
) -> Interpolation:
    """Interpolate ``toolpath`` on ``machine`` (see :func:`options_for`)."""
    options = options_for(toolpath, feed_override=feed_override, max_cycles=max_cycles)
    return interpolate(toolpath.path, machine, options)
