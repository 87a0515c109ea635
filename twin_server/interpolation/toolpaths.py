"""A toolpath's own limits as interpolator options, and its interpolation.

The one way every caller interpolates a :class:`~twin_server.toolpath.model.Toolpath` (the plan
pipeline, the REST service, ``contour-twin interpolate``), so all honour the path's limits and
all get errors that name the G-code lines of an imported program.
"""

from __future__ import annotations

from dataclasses import replace

from shared.errors import KinematicsError
from shared.machine import Machine
from twin_server.interpolation.interpolator import Interpolation, interpolate
from twin_server.interpolation.options import InterpolationError, InterpolationOptions
from twin_server.toolpath.model import Toolpath, lines_at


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
    """Interpolate ``toolpath`` on ``machine`` (see :func:`options_for`).

    Raises
    ------
    InterpolationError, KinematicsError
        As :func:`~twin_server.interpolation.interpolate`; when the error has a path parameter
        ``u`` and the toolpath its :attr:`~Toolpath.source_lines`, the message ends with
        ``(G-code lines N-M)`` or ``(G-code line N)``, same type, same attributes.
    """
    options = options_for(toolpath, feed_override=feed_override, max_cycles=max_cycles)
    try:
        return interpolate(toolpath.path, machine, options)
    except (InterpolationError, KinematicsError) as err:
        annotated = with_source_lines(err, toolpath)
        if annotated is err:
            raise
        raise annotated.with_traceback(err.__traceback__) from None


def with_source_lines(
    err: InterpolationError | KinematicsError, toolpath: Toolpath
) -> InterpolationError | KinematicsError:
    """``err`` again (same type, same attributes) with its message extended by the G-code
    line(s) at its path parameter ``u``; ``err`` itself when it has no ``u`` or the toolpath no
    source lines."""
    u = getattr(err, "u", None)
    lines = lines_at(toolpath, float(u)) if u is not None else None
    if lines is None:
        return err
    first, last = lines
    where = f"G-code line {first}" if first == last else f"G-code lines {first}-{last}"
    annotated = type(err)(f"{err} ({where})")
    annotated.__dict__.update(err.__dict__)
    return annotated
