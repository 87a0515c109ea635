"""Limit checker on plain arrays: per-axis and tool-tip velocity, acceleration and jerk.

Derivatives are finite differences of the output at the cycle time, the way a drive sees the
commands: ``v_k = (q[k+1] - q[k]) / dt``, ``a_k = (q[k+2] - 2 q[k+1] + q[k]) / dt²``,
``j_k = (q[k+3] - 3 q[k+2] + 3 q[k+1] - q[k]) / dt³``. The machine is at rest before the first and
after the last cycle, so three copies of the first and the last sample are added before
differencing: a command that starts or stops abruptly shows up as a violation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from shared.axes import AXIS_NAMES, N_AXES
from shared.command_limits import rest_differences
from shared.machine import Machine

Array = NDArray[np.float64]

DEFAULT_SLACK = 1e-3
"""Numerical slack of the pass/fail verdict: a value passes up to ``limit * (1 + slack)``."""


def finite_differences(x: Array, dt_s: float) -> tuple[Array, Array, Array]:
    """Velocity, acceleration and jerk of samples ``x (n, d)`` at rest outside, by differences.

    Row-major view of :func:`shared.command_limits.rest_differences` (column-major, the one
    definition, shared with the command-limit check).

    Returns
    -------
    velocity : ndarray, shape (n + 5, d)
        ``(x[k+1] - x[k]) / dt`` of the rest-padded samples, units of x per s.
    acceleration : ndarray, shape (n + 4, d)
        Second differences / dt², units of x per s².
    jerk : ndarray, shape (n + 3, d)
        Third differences / dt³, units of x per s³.
    """
    v, a, j = rest_differences(x, dt_s)
    return v.T, a.T, j.T


def _norms(rows: Array) -> Array:
    """Euclidean norm over the rows of a column-major ``(3, m)`` array -> ``(m,)``."""
    return np.sqrt(rows[0] * rows[0] + rows[1] * rows[1] + rows[2] * rows[2])


def tip_dynamics(tip_m: Array, dt_s: float) -> tuple[float, float, float]:
    """Largest tool-tip speed (m/s), acceleration norm (m/s²) and jerk norm (m/s³) of ``(n, 3)``."""
    v, a, j = rest_differences(tip_m, dt_s)
    return float(_norms(v).max()), float(_norms(a).max()), float(_norms(j).max())


@dataclass(frozen=True, slots=True)
class LimitReport:
    """Per-axis peaks against the machine's limits, order X, Y, Z, A, C (m or rad based).

    Attributes
    ----------
    velocity_max, acceleration_max, jerk_max : ndarray, shape (5,)
        Largest ``|v|`` (m/s, rad/s), ``|a|`` (m/s², rad/s²), ``|j|`` (m/s³, rad/s³) per axis.
    velocity_usage, acceleration_usage, jerk_usage : ndarray, shape (5,)
        The same as fractions of the machine's limit (1.0 = at the limit).
    tip_feed_max_m_per_s, tip_acceleration_max_m_per_s2, tip_jerk_max_m_per_s3 : float
        Tool-tip peaks (norms of the difference vectors).
    tip_acceleration_usage, tip_jerk_usage : float
        Tool-tip peaks as fractions of the interpolation's tip limits (NaN if not given).
    slack : float
        Relative numerical slack of the verdict.
    violations : tuple of str
        One message per limit exceeded by more than the slack; empty if all pass.
    """

    velocity_max: Array
    acceleration_max: Array
    jerk_max: Array
    velocity_usage: Array
    acceleration_usage: Array
    jerk_usage: Array
    tip_feed_max_m_per_s: float
    tip_acceleration_max_m_per_s2: float
    tip_jerk_max_m_per_s3: float
    tip_acceleration_usage: float
    tip_jerk_usage: float
    slack: float
    violations: tuple[str, ...]

    @property
    def passed(self) -> bool:
        """True if no axis limit and no tool-tip limit is exceeded beyond the slack."""
        return not self.violations


def check_axis_arrays(
    axes: Array,
    dt_s: float,
    machine: Machine,
    tip_m: Array | None = None,
    tip_acceleration_max_m_per_s2: float = float("nan"),
    tip_jerk_max_m_per_s3: float = float("nan"),
    slack: float = DEFAULT_SLACK,
) -> LimitReport:
    """Check axis commands ``axes (n, 5)`` (m, rad) and tool tips ``tip_m (n, 3)`` against limits.

    :func:`~twin_server.interpolation.check_limits` applies it to an interpolation; here on
    plain arrays. The tool-tip limits are NaN (not checked) unless given.
    """
    v, a, j = rest_differences(axes, dt_s)
    peaks = [np.maximum(x.max(axis=1), -x.min(axis=1)) for x in (v, a, j)]
    lims = [machine.limit_array(n) for n in ("velocity_max", "acceleration_max", "jerk_max")]
    usage = [p / lim for p, lim in zip(peaks, lims, strict=True)]
    violations: list[str] = []
    for what, unit_l, unit_r, use, pk, lim in zip(
        ("velocity", "acceleration", "jerk"),
        ("m/s", "m/s²", "m/s³"),
        ("rad/s", "rad/s²", "rad/s³"),
        usage,
        peaks,
        lims,
        strict=True,
    ):
        for ax in range(N_AXES):
            if use[ax] > 1.0 + slack:
                unit = unit_l if ax < 3 else unit_r
                violations.append(
                    f"axis {AXIS_NAMES[ax]} {what} {pk[ax]:.6g} {unit} exceeds its limit "
                    f"{lim[ax]:.6g} {unit} ({use[ax] * 100:.2f} %)"
                )
    feed = acc = jerk = float("nan")
    acc_use = jerk_use = float("nan")
    if tip_m is not None:
        feed, acc, jerk = tip_dynamics(tip_m, dt_s)
        acc_use = acc / tip_acceleration_max_m_per_s2
        jerk_use = jerk / tip_jerk_max_m_per_s3
        for what, use, pk, unit in (
            ("acceleration", acc_use, acc, "m/s²"),
            ("jerk", jerk_use, jerk, "m/s³"),
        ):
            if use > 1.0 + slack:  # NaN (no limit given) compares False
                violations.append(
                    f"tool-tip {what} {pk:.6g} {unit} exceeds its limit ({use * 100:.2f} %)"
                )
    return LimitReport(
        velocity_max=peaks[0],
        acceleration_max=peaks[1],
        jerk_max=peaks[2],
        velocity_usage=usage[0],
        acceleration_usage=usage[1],
        jerk_usage=usage[2],
        tip_feed_max_m_per_s=feed,
        tip_acceleration_max_m_per_s2=acc,
        tip_jerk_max_m_per_s3=jerk,
        tip_acceleration_usage=acc_use,
        tip_jerk_usage=jerk_use,
        slack=slack,
        violations=tuple(violations),
    )
