"""An interpolation's per-cycle arrays for the REST service and ``contour-twin interpolate``
(JSON-able arrays, one ``.npz``); the interpolation itself is
:mod:`twin_server.interpolation.toolpaths`, re-exported here for both callers.
"""

from __future__ import annotations

import io
import math

import numpy as np
from numpy.typing import NDArray

from shared.machine import Machine
from twin_server.interpolation import Interpolation
from twin_server.interpolation.toolpaths import interpolate_toolpath, options_for
from twin_server.services.errors import LimitExceededError
from twin_server.toolpath.model import Toolpath

__all__ = [
    "check_cycles",
    "interpolate_toolpath",
    "interpolation_arrays",
    "interpolation_npz",
    "options_for",
]


def check_cycles(
    toolpath: Toolpath, machine: Machine, max_cycles: int, *, feed_override: float = 1.0
) -> int:
    """The fewest cycles ``toolpath`` can take on ``machine`` (its length at the programmed feed,
    no acceleration phases); raises :class:`LimitExceededError` beyond ``max_cycles``, before
    anything is interpolated."""
    speed = toolpath.path.feed_m_per_s * feed_override
    cycles = toolpath.length_m / speed / machine.cycle_time_s if speed > 0 else math.inf
    if not cycles <= max_cycles:
        raise LimitExceededError(
            f"the toolpath needs at least {cycles:.6g} cycles ({toolpath.length_m * 1e3:.6g} mm at "
            f"{speed * 1e3:.6g} mm/s), more than the limit of {max_cycles} "
            "(setting TWIN_MAX_INTERPOLATION_CYCLES)"
        )
    return int(cycles)


def interpolation_arrays(result: Interpolation) -> dict[str, NDArray[np.float64]]:
    """The per-cycle arrays, SI, by name.

    ``t_s (n,)``, ``s_m (n,)``, ``u (n,)``, ``tip_m (n, 3)``, ``orientation (n, 3)``,
    ``feed_m_per_s (n,)``, ``scheduled_feed_m_per_s (n,)`` and ``axes_m_rad (n, 5)`` (columns
    X, Y, Z in m, A, C in rad).
    """
    return {
        "t_s": np.arange(result.cycles, dtype=np.float64) * result.dt_s,
        "s_m": result.s,
        "u": result.u,
        "tip_m": result.tip,
        "orientation": result.orientation,
        "feed_m_per_s": result.feed_m_per_s,
        "scheduled_feed_m_per_s": result.scheduled_feed_m_per_s,
        "axes_m_rad": result.axes,
    }


def interpolation_npz(result: Interpolation) -> bytes:
    """The arrays of :func:`interpolation_arrays` as one ``.npz`` file (one ``.npy`` per array)."""
    buffer = io.BytesIO()
    np.savez(buffer, **interpolation_arrays(result))  # type: ignore[arg-type]
    return buffer.getvalue()
