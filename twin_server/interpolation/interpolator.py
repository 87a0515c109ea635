"""NURBS direct interpolation at the machine's cycle time: ``interpolate`` and its result types.

Pipeline (docs/interpolation.md): arc-length table -> path grid with axis derivatives dq/ds
(refined near the rotary singularity, C moved into its travel) -> limit curve -> phase-plane
passes (signed acceleration limits at the actual speed), time sampling, moving-average jerk
filter -> local repair rounds until every limit holds -> per-cycle pose and axis commands.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from shared.axes import AXIS_NAMES, LINEAR_AXES, N_AXES
from shared.command_limits import rest_differences
from shared.machine import Machine
from shared.units import DEG_PER_RAD, MM_PER_M, UM_PER_M
from twin_server.interpolation.arclength import ArcLengthTable
from twin_server.interpolation.kernels import within_limits
from twin_server.interpolation.limits import (
    DEFAULT_SLACK,
    LimitReport,
    check_axis_arrays,
)
from twin_server.interpolation.options import InterpolationError, InterpolationOptions
from twin_server.interpolation.schedule import (
    ChannelLimits,
    PathGrid,
    PoseEvaluator,
    binding_limit,
    erode,
    jerk_filter,
    jerk_shape,
    limit_curve,
    phase_plane,
    sample_in_time,
    tangential_jerk_room,
)
from twin_server.interpolation.singularity import deviation_rad
from twin_server.toolpath.nurbs import DualNurbsPath

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

CRUISE_FRACTION = 0.5
"""Cycles whose scheduled feed is at least this fraction of the programmed feed (after the
override) count as cruise for :attr:`InterpolationSummary.max_feed_deviation`."""

SHAPED_FILTER_FRACTION = 0.6
"""Length of the moving average behind the jerk shaping, as a fraction of the plain filter's
``2 a / (j dt)`` cycles: the shaped profile is jerk-limited already; the average smooths what the
grid cells' constant accelerations and the shaping's approximations leave."""

_REPAIR_SHRINK = 0.95  # extra factor on each repair, so a repaired spot does not sit on the edge


@dataclass(frozen=True, slots=True)
class InterpolationSummary:
    """Figures of one interpolation, SI units (``to_dict`` gives display units).

    Attributes
    ----------
    cycles : int
        Number of cycles (rows of the arrays).
    duration_s : float
        ``(cycles - 1) * dt``, s.
    path_length_m : float
        Tool-tip arc length, m.
    max_feed_deviation : float
        Largest ``|realised - scheduled| / scheduled`` feed over the cruise cycles (scheduled
        feed >= 50 % of the programmed feed); 0 if there are none.
    chord_error_max_m : float
        Largest distance between a cycle's chord and the curve at the middle of the cycle, m.
    velocity_usage, acceleration_usage, jerk_usage : tuple of 5 floats
        Per-axis peak as a fraction of the machine's limit, order X, Y, Z, A, C.
    tip_feed_max_m_per_s, tip_acceleration_max_m_per_s2, tip_jerk_max_m_per_s3 : float
        Tool-tip peaks from finite differences.
    limits_passed : bool
        Whether :func:`check_limits` passes.
    repair_rounds : int
        How many times the planner lowered its limit curve before every limit held.
    orientation_deviation_max_rad : float
        Largest angle between the commanded and the programmed tool orientation, rad (non-zero
        only near the rotary singularity, at most ``orientation_tolerance_rad``).
    """

    cycles: int
    duration_s: float
    path_length_m: float
    max_feed_deviation: float
    chord_error_max_m: float
    velocity_usage: tuple[float, ...]
    acceleration_usage: tuple[float, ...]
    jerk_usage: tuple[float, ...]
    tip_feed_max_m_per_s: float
    tip_acceleration_max_m_per_s2: float
    tip_jerk_max_m_per_s3: float
    limits_passed: bool
    repair_rounds: int
    orientation_deviation_max_rad: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        """JSON-able figures in display units: mm, mm/s, µm, %."""

        def pct(values: tuple[float, ...]) -> dict[str, float]:
            return {n: round(v * 100.0, 3) for n, v in zip(AXIS_NAMES, values, strict=True)}

        return {
            "cycles": self.cycles,
            "duration_s": round(self.duration_s, 6),
            "path_length_mm": round(self.path_length_m * MM_PER_M, 6),
            "max_feed_deviation_pct": round(self.max_feed_deviation * 100.0, 6),
            "chord_error_max_um": round(self.chord_error_max_m * UM_PER_M, 6),
            "velocity_usage_pct": pct(self.velocity_usage),
            "acceleration_usage_pct": pct(self.acceleration_usage),
            "jerk_usage_pct": pct(self.jerk_usage),
            "tip_feed_max_mm_per_s": round(self.tip_feed_max_m_per_s * MM_PER_M, 6),
            "tip_acceleration_max_mm_per_s2": round(
                self.tip_acceleration_max_m_per_s2 * MM_PER_M, 4
            ),
            "tip_jerk_max_mm_per_s3": round(self.tip_jerk_max_m_per_s3 * MM_PER_M, 3),
            "limits_passed": self.limits_passed,
            "repair_rounds": self.repair_rounds,
            "orientation_deviation_max_mrad": round(self.orientation_deviation_max_rad * 1e3, 6),
        }


@dataclass(frozen=True, eq=False)
class Interpolation:
    """The interpolated path, one row per cycle (row k is the command of cycle k).

    Attributes
    ----------
    dt_s : float
        Cycle time, s.
    s : ndarray, shape (n,)
        Tool-tip arc length, m.
    u : ndarray, shape (n,)
        NURBS parameter.
    tip : ndarray, shape (n, 3)
        Tool tip, m.
    orientation : ndarray, shape (n, 3)
        Unit tool orientation (tip towards pivot) as commanded: the orientation of :attr:`axes`,
        which near the rotary singularity may deviate from the programmed one by up to
        ``options.orientation_tolerance_rad`` (contour errors are measured against this one).
    feed_m_per_s : ndarray, shape (n,)
        Realised feed ``|tip[k+1] - tip[k]| / dt``, m/s; 0 in the last row.
    scheduled_feed_m_per_s : ndarray, shape (n,)
        Planned feed over cycle k, ``(s[k+1] - s[k]) / dt`` (the mean of the planned speed over
        the cycle), m/s; 0 in the last row.
    axes : ndarray, shape (n, 5)
        Axis commands X, Y, Z (m), A, C (rad) from inverse kinematics, C unwrapped.
    path : DualNurbsPath
        The interpolated toolpath.
    machine : Machine
        The machine the axes and limits belong to.
    options : InterpolationOptions
        The settings used.
    programmed_feed_m_per_s : float
        Programmed feed times the override, m/s.
    tip_acceleration_max_m_per_s2, tip_jerk_max_m_per_s3 : float
        Tool-tip limits the plan respected (options or machine defaults).
    repair_rounds : int
        Repair rounds the planner needed.
    programmed_orientation : ndarray, shape (n, 3)
        The toolpath's own unit orientation at each cycle.
    orientation_deviation_rad : ndarray, shape (n,)
        Angle between :attr:`orientation` and :attr:`programmed_orientation`, rad.
    """

    dt_s: float
    s: Array
    u: Array
    tip: Array
    orientation: Array
    feed_m_per_s: Array
    scheduled_feed_m_per_s: Array
    axes: Array
    path: DualNurbsPath
    machine: Machine
    options: InterpolationOptions
    programmed_feed_m_per_s: float
    tip_acceleration_max_m_per_s2: float
    tip_jerk_max_m_per_s3: float
    repair_rounds: int
    programmed_orientation: Array
    orientation_deviation_rad: Array

    @property
    def cycles(self) -> int:
        """Number of cycles."""
        return int(self.u.size)

    @property
    def duration_s(self) -> float:
        """Time from the first to the last cycle, s."""
        return (self.cycles - 1) * self.dt_s

    def limit_report(self, slack: float = DEFAULT_SLACK) -> LimitReport:
        """:func:`check_limits` against this interpolation's own machine."""
        return check_limits(self, self.machine, slack)

    def chord_errors_m(self) -> Array:
        """Distance ``(n - 1,)`` m between each cycle's chord and the curve at mid-cycle arc length.

        For steps this short the largest distance between chord and arc is at the middle to
        O(step⁴), so this is the chord error of each cycle.
        """
        table = ArcLengthTable.build(self.path.tip, self.options.table_step_m)
        mid = table.u_of_s(0.5 * (self.s[:-1] + self.s[1:]))
        p_mid = self.path.tip(mid)
        a = self.tip[:-1]
        chord = self.tip[1:] - a
        length2 = np.einsum("ij,ij->i", chord, chord)
        w = np.divide(
            np.einsum("ij,ij->i", p_mid - a, chord),
            length2,
            out=np.zeros_like(length2),
            where=length2 > 0,
        )
        foot = a + np.clip(w, 0.0, 1.0)[:, None] * chord
        return np.linalg.norm(p_mid - foot, axis=1)

    def feed_deviation(self) -> Array:
        """Relative deviation ``(m,)`` of realised from scheduled feed over the cruise cycles."""
        cruise = self.scheduled_feed_m_per_s >= CRUISE_FRACTION * self.programmed_feed_m_per_s
        sched = self.scheduled_feed_m_per_s[cruise]
        return np.abs(self.feed_m_per_s[cruise] - sched) / sched

    def summary(self) -> InterpolationSummary:
        """Figures of this interpolation (evaluates the curve once more for the chord errors)."""
        rep = self.limit_report()
        dev = self.feed_deviation()
        chord = self.chord_errors_m()
        return InterpolationSummary(
            cycles=self.cycles,
            duration_s=self.duration_s,
            path_length_m=float(self.s[-1]),
            max_feed_deviation=float(dev.max()) if dev.size else 0.0,
            chord_error_max_m=float(chord.max()) if chord.size else 0.0,
            velocity_usage=tuple(float(v) for v in rep.velocity_usage),
            acceleration_usage=tuple(float(v) for v in rep.acceleration_usage),
            jerk_usage=tuple(float(v) for v in rep.jerk_usage),
            tip_feed_max_m_per_s=rep.tip_feed_max_m_per_s,
            tip_acceleration_max_m_per_s2=rep.tip_acceleration_max_m_per_s2,
            tip_jerk_max_m_per_s3=rep.tip_jerk_max_m_per_s3,
            limits_passed=rep.passed,
            repair_rounds=self.repair_rounds,
            orientation_deviation_max_rad=float(self.orientation_deviation_rad.max()),
        )

    def to_dict(self, every: int = 1) -> dict[str, Any]:
        """JSON-able result in display units (mm, mm/s, deg, %), every ``every``-th cycle.

        Keys: ``summary`` (:meth:`InterpolationSummary.to_dict`), ``cycle_time_ms``, ``every``,
        ``t_s``, ``s_mm``, ``u``, ``tip_mm`` (rows of 3), ``orientation`` (rows of 3, unit),
        ``feed_mm_per_s``, ``scheduled_feed_mm_per_s`` and ``axes`` with ``X_mm``, ``Y_mm``,
        ``Z_mm``, ``A_deg``, ``C_deg``.
        """
        if isinstance(every, bool) or not isinstance(every, int) or every < 1:
            raise InterpolationError(f"every: expected an integer >= 1, got {every!r}")
        sl = slice(None, None, every)
        axes: dict[str, list[float]] = {}
        for ax in range(N_AXES):
            if ax in LINEAR_AXES:
                axes[f"{AXIS_NAMES[ax]}_mm"] = (self.axes[sl, ax] * MM_PER_M).tolist()
            else:
                axes[f"{AXIS_NAMES[ax]}_deg"] = (self.axes[sl, ax] * DEG_PER_RAD).tolist()
        return {
            "summary": self.summary().to_dict(),
            "cycle_time_ms": self.dt_s * 1e3,
            "every": every,
            "t_s": (np.arange(self.cycles)[sl] * self.dt_s).tolist(),
            "s_mm": (self.s[sl] * MM_PER_M).tolist(),
            "u": self.u[sl].tolist(),
            "tip_mm": (self.tip[sl] * MM_PER_M).tolist(),
            "orientation": self.orientation[sl].tolist(),
            "feed_mm_per_s": (self.feed_m_per_s[sl] * MM_PER_M).tolist(),
            "scheduled_feed_mm_per_s": (self.scheduled_feed_m_per_s[sl] * MM_PER_M).tolist(),
            "axes": axes,
        }


def check_limits(
    interp: Interpolation, machine: Machine, slack: float = DEFAULT_SLACK
) -> LimitReport:
    """Check an interpolation's axis commands and tool tip against the limits.

    Parameters
    ----------
    interp : Interpolation
        Its ``axes (n, 5)`` are checked against ``machine``'s per-axis velocity, acceleration and
        jerk limits; its ``tip (n, 3)`` against the tool-tip acceleration and jerk limits it was
        planned with.
    machine : Machine
        Supplies the per-axis limits.
    slack : float
        Relative numerical slack (default 1e-3, i.e. 0.1 %).

    Returns
    -------
    LimitReport
        Peaks, usage fractions and ``passed``.
    """
    return check_axis_arrays(
        interp.axes,
        interp.dt_s,
        machine,
        interp.tip,
        interp.tip_acceleration_max_m_per_s2,
        interp.tip_jerk_max_m_per_s3,
        slack,
    )


class _Planner:
    """Holds the grid, limits and repair factors of one interpolation; ``plan`` is vectorised."""

    def __init__(
        self,
        grid: PathGrid,
        limits: ChannelLimits,
        options: InterpolationOptions,
        dt_s: float,
        tip_acc: float,
        tip_jerk: float,
    ) -> None:
        self.grid = grid
        self.limits = limits
        self.options = options
        self.dt_s = dt_s
        # The tangential jerk of the shaped profile (jerk_shape), then a moving average of a
        # fraction of the plain filter's length, 2 a / T <= j for the tip's own limits.
        self.shaping_jerk = tangential_jerk_room(grid, limits)
        m_plain = 2.0 * tip_acc / (tip_jerk * dt_s)
        self.m = max(1, math.ceil(SHAPED_FILTER_FRACTION * m_plain - 1e-9))
        self.window_s = self.m * dt_s
        chord_m = options.chord_error_max_m * (1.0 - options.limit_margin)
        self.x_base = limit_curve(grid, limits, chord_m, dt_s)
        if not np.all(self.x_base[1:-1] > 0.0):
            i = 1 + int(np.argmax(~(self.x_base[1:-1] > 0.0)))
            raise InterpolationError(
                f"no feed is possible at s = {grid.s[i] * 1e3:.6g} mm (limit curve is zero)"
            )
        self.repair_x = np.ones_like(self.x_base)
        self.repair_a = np.ones_like(self.x_base)
        # Grid points a repair of the filtered speed covers around a cap: the filter's reach at
        # the cap's own speed (v T / 2) plus grid rounding, so a slow spot is lowered only over
        # the path one filter window spans there.
        self.speed_reach = (
            np.ceil(np.sqrt(self.x_base) * (0.5 * self.window_s) / grid.h).astype(np.int64) + 2
        )

    def plan(self) -> Array:
        """Arc length ``(n,)`` m of every cycle under the current (repaired) limit curve.

        No erosion before the scans: where the moving average lifts the speed over a local
        minimum of the limit curve, :meth:`speed_violations` finds it and :meth:`lower` takes
        the cap down over the filter's reach at that spot only (docs/interpolation.md).
        """
        g = self.grid
        cap = self.x_base * self.repair_x
        x = phase_plane(g, self.limits, cap, self.repair_a)
        x = jerk_shape(g, self.limits, x, cap, self.repair_a, self.shaping_jerk)
        s_k = sample_in_time(g.s, x, self.dt_s, self.options.max_cycles)
        return jerk_filter(s_k, self.m)

    def speed_violations(self, s_cycles: Array, tol: float) -> tuple[IntArray, Array]:
        """Grid indices and speed ratios where the filtered speed exceeds ``sqrt(x_base)``."""
        mid = 0.5 * (s_cycles[:-1] + s_cycles[1:])
        v = np.diff(s_cycles) / self.dt_s
        cap = np.sqrt(np.interp(mid, self.grid.s, self.x_base))
        ratio = v / cap
        bad = ratio > 1.0 + tol
        idx = np.rint(mid[bad] / self.grid.h).astype(np.int64)
        return idx, ratio[bad]

    def lower(
        self, idx: IntArray, ratio: Array, spread: IntArray | None, *, tangential: bool
    ) -> None:
        """Lower the limit curve (and optionally the tangential bound) around grid ``idx``,
        over ``spread`` grid points on each side of each (none when ``None``)."""
        factor = _REPAIR_SHRINK / ratio**2
        n = self.repair_x.size
        at = np.clip(idx, 0, n - 1)
        if spread is None:
            target = np.ones(n)
            np.minimum.at(target, at, factor)
        else:
            # The widest spread of the breaches at a point, then each caps its neighbourhood.
            lowest = np.ones(n)
            np.minimum.at(lowest, at, factor)
            width = np.zeros(n, dtype=np.int64)
            np.maximum.at(width, at, spread)
            target = erode(lowest, width)
        self.repair_x *= target
        if tangential:
            self.repair_a *= target


def _channel_limits(
    machine: Machine, feed: float, tip_acc: float, tip_jerk: float, margin: float
) -> ChannelLimits:
    keep = 1.0 - margin
    return ChannelLimits(
        velocity=np.concatenate(([feed], machine.limit_array("velocity_max") * keep)),
        acceleration=np.concatenate(([tip_acc], machine.limit_array("acceleration_max"))) * keep,
        jerk=np.concatenate(([tip_jerk], machine.limit_array("jerk_max"))) * keep,
    )


@dataclass(frozen=True, slots=True)
class _Breach:
    """The worst limit breach of one planned profile: what, where, by how much."""

    channel: str  # "axis C", "tool tip"
    quantity: str  # "velocity", "acceleration", "jerk"
    value: float
    limit: float
    unit: str
    cycle: int

    def text(self) -> str:
        return (
            f"{self.channel} {self.quantity} {self.value:.6g} {self.unit} over its limit "
            f"{self.limit:.6g} {self.unit}"
        )


_QUANTITIES = (("velocity", 1.0, "/s"), ("acceleration", 2.0, "/s²"), ("jerk", 3.0, "/s³"))


def _violations(
    axes: Array, tip: Array, dt_s: float, lim: ChannelLimits
) -> tuple[IntArray, Array, _Breach | None]:
    """Cycles ``(m,)`` near which a limit is exceeded, the factor ``(m,)`` the speed must drop
    and the worst breach (largest factor), or ``None`` when every limit holds.

    Velocity ratios count as they are, acceleration ratios by their square root, jerk ratios by
    their cube root (a local time scaling by λ scales them by λ, λ², λ³). The common case, no
    violation, costs one column-wise maximum per difference.
    """
    # The common case in one compiled pass over the samples; the details only on a breach.
    if within_limits(
        axes,
        tip,
        lim.velocity[1:] * dt_s,
        lim.acceleration[1:] * dt_s**2,
        lim.jerk[1:] * dt_s**3,
        float(lim.acceleration[0]) * dt_s**2,
        float(lim.jerk[0]) * dt_s**3,
    ):
        return np.empty(0, dtype=np.int64), np.empty(0), None
    return _violation_details(axes, tip, dt_s, lim)


def _violation_details(
    axes: Array, tip: Array, dt_s: float, lim: ChannelLimits
) -> tuple[IntArray, Array, _Breach | None]:
    """:func:`_violations` in numpy, every breach with its factor (the definition the compiled
    check agrees with)."""
    # Raw differences of the rest-padded samples against limits times dt^k (no divisions).
    dv, da, dj = rest_differences(axes, 1.0)
    _, ta, tj = rest_differences(tip, 1.0)
    n = axes.shape[0]
    idx: list[IntArray] = []
    fac: list[Array] = []
    worst: _Breach | None = None
    worst_factor = 1.0
    for diffs, limits, (what, power, per) in zip(
        (dv, da, dj), (lim.velocity, lim.acceleration, lim.jerk), _QUANTITIES, strict=True
    ):
        limit = limits[1:] * dt_s**power
        peak = np.maximum(diffs.max(axis=1), -diffs.min(axis=1))
        for ax in np.flatnonzero(peak > limit):
            ratio = np.abs(diffs[ax]) / limit[ax]
            bad = np.flatnonzero(ratio > 1.0)
            idx.append(bad)
            fac.append(ratio[bad] ** (1.0 / power))
            k = int(np.argmax(ratio))
            if ratio[k] ** (1.0 / power) > worst_factor:
                worst_factor = float(ratio[k] ** (1.0 / power))
                unit = ("m" if ax in LINEAR_AXES else "rad") + per
                worst = _Breach(
                    f"axis {AXIS_NAMES[ax]}",
                    what,
                    float(peak[ax]) / dt_s**power,
                    float(limits[1 + ax]),
                    unit,
                    max(0, min(n - 1, k - 2)),
                )
    for diffs, limit0, (what, power, per) in zip(
        (ta, tj), (lim.acceleration[0], lim.jerk[0]), _QUANTITIES[1:], strict=True
    ):
        limit = limit0 * dt_s**power
        norm2 = diffs[0] * diffs[0] + diffs[1] * diffs[1] + diffs[2] * diffs[2]
        if norm2.max() > limit * limit:
            ratio = np.sqrt(norm2) / limit
            bad = np.flatnonzero(ratio > 1.0)
            idx.append(bad)
            fac.append(ratio[bad] ** (1.0 / power))
            k = int(np.argmax(ratio))
            if ratio[k] ** (1.0 / power) > worst_factor:
                worst_factor = float(ratio[k] ** (1.0 / power))
                worst = _Breach(
                    "tool tip",
                    what,
                    float(ratio[k]) * limit0,
                    float(limit0),
                    "m" + per,
                    max(0, min(n - 1, k - 2)),
                )
    if not idx:
        return np.empty(0, dtype=np.int64), np.empty(0), None
    # Row i of a difference of the rest-padded samples involves cycle i - 2 and its neighbours.
    return np.clip(np.concatenate(idx) - 2, 0, n - 1), np.concatenate(fac), worst


def _no_schedule(
    rounds: int,
    breach: _Breach | None,
    s_m: float,
    length_m: float,
    u: float,
    binding: tuple[str | None, str],
) -> InterpolationError:
    """The error when repair rounds are exhausted: the axis, the place and the limit that binds
    (for the planned speed over the limit curve, the channel of the term that sets it)."""
    channel, limit = binding
    what = breach.text() if breach is not None else "the planned speed over the limit curve"
    return InterpolationError(
        f"no schedule within the limits after {rounds} repair rounds: {what} at "
        f"s = {s_m * MM_PER_M:.4f} mm of {length_m * MM_PER_M:.4f} mm (path parameter "
        f"u = {u:.9g}); the planned speed there is set by {limit}. The feed override "
        "(feed_override) lowers every speed; the machine's limits are in its machine file",
        s_m=s_m,
        u=u,
        axis=breach.channel if breach is not None else channel,
        limit=limit,
    )


def path_grid(
    path: DualNurbsPath, machine: Machine, opts: InterpolationOptions
) -> tuple[ArcLengthTable, PoseEvaluator, PathGrid]:
    """The arc-length table, the pose evaluator and the grid of commanded axes (C planned near
    the singularity, refined where the rotary axes turn fast) that :func:`interpolate` plans on."""
    table = ArcLengthTable.build(path.tip, opts.table_step_m)
    evaluator = PoseEvaluator.build(path)
    grid = PathGrid.sample(
        path,
        evaluator,
        table,
        machine.kinematics,
        opts.grid_step_m,
        opts.singularity_cone_rad,
        opts.orientation_tolerance_rad,
        opts.grid_refine_max,
        opts.max_grid_points,
    )
    return table, evaluator, grid


def interpolate(
    path: DualNurbsPath, machine: Machine, options: InterpolationOptions | None = None
) -> Interpolation:
    """Interpolate a dual-NURBS toolpath at the machine's cycle time.

    Parameters
    ----------
    path : DualNurbsPath
        Tool-tip curve, orientation curve and programmed feed (m/s).
    machine : Machine
        Cycle time, kinematics (inverse kinematics per cycle) and per-axis limits.
    options : InterpolationOptions, optional
        Chord error, tool-tip limits, feed override, margins; defaults as documented there.

    Returns
    -------
    Interpolation
        Per-cycle arc length, parameter, tip ``(n, 3)``, orientation ``(n, 3)``, realised and
        scheduled feed ``(n,)`` and axis commands ``(n, 5)``, starting and ending at rest.

    Raises
    ------
    ToolpathError
        The tip path stands still somewhere (cusp, pure reorientation).
    KinematicsError
        A pose is outside the axis travel.
    InterpolationError
        No schedule meets the limits (a limit curve that vanishes, too many cycles, or repair
        rounds exhausted).
    """
    opts = options if options is not None else InterpolationOptions()
    dt = machine.cycle_time_s
    linear = list(LINEAR_AXES)
    tip_acc = opts.tip_acceleration_max_m_per_s2
    if tip_acc is None:
        tip_acc = float(machine.limit_array("acceleration_max")[linear].min())
    tip_jerk = opts.tip_jerk_max_m_per_s3
    if tip_jerk is None:
        tip_jerk = float(machine.limit_array("jerk_max")[linear].min())
    feed = path.feed_m_per_s * opts.feed_override
    lim = _channel_limits(machine, feed, tip_acc, tip_jerk, opts.limit_margin)

    full = _channel_limits(machine, feed, tip_acc, tip_jerk, 0.0)
    table, evaluator, grid = path_grid(path, machine, opts)
    planner = _Planner(grid, lim, opts, dt, tip_acc, tip_jerk)
    speed_tol = 0.5 * opts.limit_margin + 1e-4

    rounds = 0
    while True:
        s_cycles = planner.plan()
        idx, ratio = planner.speed_violations(s_cycles, speed_tol)
        if idx.size:
            at = np.clip(idx, 0, grid.s.size - 1)
            planner.lower(idx, ratio, planner.speed_reach[at], tangential=False)
            breach = None
            where_cycle = int(np.clip(idx[np.argmax(ratio)], 0, grid.s.size - 1))
        else:
            u = table.u_of_s(s_cycles)
            tip, ori = evaluator.pose(u)
            axes = grid.rotary.axes(s_cycles, tip, ori)
            cyc, r, breach = _violations(axes, tip, dt, full)
            if cyc.size == 0:
                break
            where_cycle = breach.cycle if breach is not None else int(cyc[0])
            # Aim for the middle of the margin: (1 - margin / 2) of each limit.
            cyc_idx = np.rint(s_cycles[cyc] / grid.h).astype(np.int64)
            # Over the path one filter length either side of the cycle covers (local speed).
            last = s_cycles.size - 1
            reach_m = (
                s_cycles[np.minimum(cyc + planner.m, last)]
                - s_cycles[np.maximum(cyc - planner.m, 0)]
            )
            widths = np.ceil(reach_m / grid.h).astype(np.int64) + 2
            planner.lower(cyc_idx, r / (1.0 - 0.5 * opts.limit_margin), widths, tangential=True)
        rounds += 1
        if rounds > opts.max_repair_iterations:
            # where_cycle is a grid index for a speed breach, a cycle index otherwise.
            at = grid.s[where_cycle] if breach is None else s_cycles[where_cycle]
            s_at = float(at)
            gi = int(np.clip(round(s_at / grid.h), 0, grid.s.size - 1))
            raise _no_schedule(
                opts.max_repair_iterations,
                breach,
                s_at,
                table.length_m,
                float(table.u_of_s(np.array([s_at]))[0]),
                binding_limit(grid, lim, opts.chord_error_max_m, dt, gi),
            )

    feed_real = np.zeros(s_cycles.size)
    step = np.diff(tip.T, axis=1)  # tip is a transposed (3, n) array: rows are contiguous
    feed_real[:-1] = np.sqrt(step[0] * step[0] + step[1] * step[1] + step[2] * step[2]) / dt
    sched = np.zeros(s_cycles.size)
    sched[:-1] = np.diff(s_cycles) / dt
    programmed = np.ascontiguousarray(ori)
    if grid.rotary.regions:
        commanded = grid.rotary.commanded_orientation(axes)
        deviation = deviation_rad(programmed, commanded)
    else:  # outside the cones the axes give the programmed orientation
        commanded = programmed
        deviation = np.zeros(s_cycles.size)
    return Interpolation(
        dt_s=dt,
        s=s_cycles,
        u=u,
        tip=np.ascontiguousarray(tip),
        orientation=commanded,
        feed_m_per_s=feed_real,
        scheduled_feed_m_per_s=sched,
        axes=axes,
        path=path,
        machine=machine,
        options=opts,
        programmed_feed_m_per_s=feed,
        tip_acceleration_max_m_per_s2=tip_acc,
        tip_jerk_max_m_per_s3=tip_jerk,
        repair_rounds=rounds,
        programmed_orientation=programmed,
        orientation_deviation_rad=deviation,
    )
