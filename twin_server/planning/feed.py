"""Feed optimisation: lower the feed locally where the twin predicts that the tool-tip contour
error would exceed a tolerance, and report the machining time this adds.

The interpolated path is re-timed, not re-planned: with τ the original cycle index and
``λ(τ) <= 1`` a smooth feed factor, the new cycles are ``τ(j+1) = τ(j) + λ(τ(j))``, and each is
evaluated on the toolpath at the NURBS parameter the original schedule had at τ (a cubic spline
through the per-cycle parameters). Velocities scale by λ, accelerations by about λ², jerks by
about λ³, plus terms in dλ/dτ that the raised-cosine ramps keep small; the re-timed path is
checked against every axis and tool-tip limit, and the ramps are lengthened where it breaks one.
Each round compensates and predicts the re-timed path with the plan's own recipe (the
``compensate`` callable of the plan pipeline, :mod:`twin_server.planning.compensate`), maps each
predicted cycle's contour error back to the original cycle of its foot point, lowers λ where the
prediction exceeds ``target_fraction`` of the tolerance, and repeats.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.interpolate import CubicSpline
from scipy.ndimage import minimum_filter1d

from shared.axes import Axis
from shared.errors import ContourTwinError
from shared.machine import Machine
from shared.units import MM_PER_M, UM_PER_M
from twin_server.interpolation import Interpolation
from twin_server.interpolation.schedule import pose_many
from twin_server.planning.compensate import CompensatedRun, compensate_interpolation
from twin_server.planning.recipe import PlanRecipe

Array = NDArray[np.float64]


MAX_RAMP_GROWTH = 8
"""Ramps are lengthened (doubled) up to this factor while a re-timed path breaks a limit."""


class FeedOptimisationError(ContourTwinError, ValueError):
    """A tolerance that cannot be met (or is not a positive length)."""


@dataclass(frozen=True, slots=True)
class FeedSettings:
    """Settings of :func:`optimise_feed`.

    Attributes
    ----------
    target_fraction : float
        Aim the prediction at this fraction of the tolerance (a margin for what the model does
        not know); default 0.8.
    exponent : float
        Assumed growth of the contour error with the feed, ε ~ v^exponent, for the step of each
        round (1: conservative, lowers more than needed at once). Default 1.
    hold_s : float
        The lowered feed is held this long on each side of an offending cycle. Default 0.05 s.
    ramp_s : float
        Length of the raised-cosine ramps into and out of a lowered stretch. Default 0.1 s.
    min_factor : float
        Lowest feed factor; a tolerance that needs less is reported as not met. Default 0.1.
    max_rounds : int
        Prediction rounds at most. Default 8.
    """

    target_fraction: float = 0.8
    exponent: float = 1.0
    hold_s: float = 0.05
    ramp_s: float = 0.1
    min_factor: float = 0.1
    max_rounds: int = 8


@dataclass(frozen=True, eq=False)
class FeedResult:
    """A feed-optimised interpolation with its compensation and prediction.

    Attributes
    ----------
    interpolation : Interpolation
        The re-timed path (arrays ``(n', ...)``).
    compensation : CompensatedRun
        Its padded, compensated run and the twin's prediction.
    factor : ndarray, shape (n,)
        Feed factor λ per cycle of the original schedule.
    predicted_ttp_max_m, predicted_ttp_mean_m : float
        The twin's predicted TTP contour error of the result.
    original_predicted_ttp_max_m : float
        The same before any lowering.
    tolerance_m : float
    met : bool
        Whether the prediction is within the tolerance.
    rounds : int
    original_duration_s, duration_s : float
    original_s : ndarray, shape (n,)
        Arc length of the original cycles, m (where the factor applies).
    limits_passed : bool
        Whether the re-timed path keeps every axis and tool-tip limit.
    """

    interpolation: Interpolation
    compensation: CompensatedRun
    factor: Array
    predicted_ttp_max_m: float
    predicted_ttp_mean_m: float
    original_predicted_ttp_max_m: float
    tolerance_m: float
    met: bool
    rounds: int
    original_duration_s: float
    duration_s: float
    original_s: Array
    limits_passed: bool

    @property
    def added_time_s(self) -> float:
        return self.duration_s - self.original_duration_s

    def report(self) -> dict[str, Any]:
        """JSON-able figures (µm, s, mm)."""
        lowered = self.factor < 1.0 - 1e-9
        stretches = []
        if np.any(lowered):
            edges = np.flatnonzero(np.diff(np.concatenate(([0], lowered.astype(int), [0]))))
            s_of_tau = self.original_s
            for a, b in zip(edges[::2], edges[1::2], strict=True):
                stretches.append(
                    {
                        "from_mm": round(float(s_of_tau[a]) * MM_PER_M, 3),
                        "to_mm": round(float(s_of_tau[b - 1]) * MM_PER_M, 3),
                        "min_factor": round(float(self.factor[a:b].min()), 4),
                    }
                )
        return {
            "ttp_tolerance_um": round(self.tolerance_m * UM_PER_M, 4),
            "met_in_prediction": self.met,
            "predicted_ttp_contour_max_um": round(self.predicted_ttp_max_m * UM_PER_M, 4),
            "predicted_ttp_contour_mean_um": round(self.predicted_ttp_mean_m * UM_PER_M, 4),
            "original_predicted_ttp_contour_max_um": round(
                self.original_predicted_ttp_max_m * UM_PER_M, 4
            ),
            "original_duration_s": round(self.original_duration_s, 4),
            "duration_s": round(self.duration_s, 4),
            "added_time_s": round(self.added_time_s, 4),
            "added_time_pct": round(100.0 * self.added_time_s / self.original_duration_s, 3)
            if self.original_duration_s > 0
            else 0.0,
            "min_feed_factor": round(float(self.factor.min()), 4),
            "lowered": stretches,
            "rounds": self.rounds,
            "limits_passed": self.limits_passed,
        }


def _new_tau(factor: Array) -> Array:
    """``τ(j+1) = τ(j) + λ(τ(j))`` from 0 to the last original cycle, λ linear between cycles."""
    n = factor.size
    end = float(n - 1)
    if n < 2 or np.all(factor >= 1.0):
        return np.arange(n, dtype=np.float64)
    out = [0.0]
    t = 0.0
    while True:
        i = min(int(t), n - 2)
        lam = factor[i] + (factor[i + 1] - factor[i]) * (t - i)
        t += lam
        if t >= end - 1e-9:
            out.append(end)
            return np.array(out)
        out.append(t)


def retime(interp: Interpolation, factor: Array) -> Interpolation:
    """The interpolation re-timed by the feed factor ``factor (n,)`` (1 = unchanged, in
    (0, 1]) given per cycle of ``interp``; every array is re-sampled, axes by inverse
    kinematics."""
    n = interp.cycles
    if factor.shape != (n,) or not np.all((factor > 0) & (factor <= 1.0)):
        raise FeedOptimisationError(f"factor: expected {n} values in (0, 1]")
    tau = _new_tau(factor)
    k = np.arange(n, dtype=np.float64)
    u_lo, u_hi = interp.path.tip.u_range
    u = np.clip(CubicSpline(k, interp.u)(tau), u_lo, u_hi)
    u = np.maximum.accumulate(u)  # monotone along the path (the spline may ring at rest)
    s = np.maximum.accumulate(CubicSpline(k, interp.s)(tau))
    tip, ori = pose_many(interp.path, u)
    axes = interp.machine.kinematics.inverse_many(tip, ori, float(interp.axes[0, Axis.C]))
    dt = interp.dt_s
    feed = np.zeros(tau.size)
    feed[:-1] = np.linalg.norm(np.diff(tip, axis=0), axis=1) / dt
    sched = np.zeros(tau.size)
    sched[:-1] = np.diff(s) / dt
    return replace(
        interp, s=s, u=u, tip=tip, orientation=ori, feed_m_per_s=feed,
        scheduled_feed_m_per_s=sched, axes=axes,
    )  # fmt: skip


def _ramped(core: Array, ramp: int) -> Array:
    """Smooth a piecewise-constant factor ``core`` with raised-cosine ramps of ``ramp`` cycles,
    never above ``core`` inside a lowered stretch (the ramps lie outside it)."""
    if ramp < 2:
        return core
    widened = minimum_filter1d(core, 2 * (ramp // 2) + 1, mode="nearest")
    x = np.arange(ramp)
    kernel = 0.5 - 0.5 * np.cos(2.0 * math.pi * (x + 0.5) / ramp)
    kernel /= kernel.sum()
    pad = ramp // 2
    padded = np.pad(widened, (pad, ramp - 1 - pad), mode="edge")
    return np.minimum(np.convolve(padded, kernel, mode="valid"), 1.0)


def optimise_feed(
    interp: Interpolation,
    model: Machine,
    tolerance_m: float,
    *,
    compensate: Callable[[Interpolation], CompensatedRun] | None = None,
    settings: FeedSettings | None = None,
) -> FeedResult:
    """Lower the feed locally until the twin predicts a TTP contour error within tolerance.

    Parameters
    ----------
    interp : Interpolation
        The planned path at the programmed feed.
    model : Machine
        The twin's model (an identified version, for predictions that hold on the machine).
    tolerance_m : float
        Largest allowed tool-tip contour error, m.
    compensate : callable, optional
        Pads, compensates and predicts one interpolation (the plan's recipe); default: the
        default recipe (constrained, friction compensated) with the model's command limits.
    """
    if not (math.isfinite(tolerance_m) and tolerance_m > 0):
        raise FeedOptimisationError(f"tolerance: expected a length > 0, got {tolerance_m!r}")
    opts = settings if settings is not None else FeedSettings()
    if compensate is None:
        recipe, limits = PlanRecipe(), model.command_limits

        def compensate(it: Interpolation) -> CompensatedRun:
            return compensate_interpolation(it, model, recipe, limits)

    dt = interp.dt_s
    n = interp.cycles
    hold = max(1, round(opts.hold_s / dt))
    ramp = max(2, round(opts.ramp_s / dt))
    target = opts.target_fraction * tolerance_m
    core = np.ones(n)
    factor = core
    original: float | None = None
    rounds = 0
    while True:
        rounds += 1
        timed = retime(interp, factor)
        ramp_now = ramp
        while not timed.limit_report().passed and ramp_now < MAX_RAMP_GROWTH * ramp:
            # Steeper changes of the feed than the limits allow: longer ramps.
            ramp_now *= 2
            factor = _ramped(core, ramp_now)
            timed = retime(interp, factor)
        comp = compensate(timed)
        ce = comp.contour(model)
        eps = ce.ttp_error_m
        worst = float(eps.max())
        if original is None:
            original = worst
        if worst <= target or rounds >= opts.max_rounds or float(core.min()) <= opts.min_factor:
            break
        # Map each predicted cycle's error to the re-timed cycle of its foot point (the padded
        # run's lead-in shifted out), then to the original cycle that one came from.
        tau = np.rint(_new_tau(factor)).astype(np.int64)
        timed_cycle = np.clip(ce.segment - comp.lead_in, 0, tau.size - 1)
        excess = np.zeros(n)
        np.maximum.at(excess, tau[timed_cycle], eps / target)
        need = np.ones(n)
        bad = excess > 1.0
        need[bad] = excess[bad] ** (-1.0 / opts.exponent)
        need = minimum_filter1d(need, 2 * hold + 1, mode="nearest")
        core = np.maximum(np.minimum(core, core * need), opts.min_factor)
        factor = _ramped(core, ramp)
    report = timed.limit_report()
    return FeedResult(
        interpolation=timed,
        compensation=comp,
        factor=factor,
        predicted_ttp_max_m=worst,
        predicted_ttp_mean_m=float(eps.mean()),
        original_predicted_ttp_max_m=float(original),
        tolerance_m=tolerance_m,
        met=worst <= tolerance_m,
        rounds=rounds,
        original_duration_s=interp.duration_s,
        duration_s=timed.duration_s,
        original_s=interp.s,
        limits_passed=report.passed,
    )
