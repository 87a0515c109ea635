"""The one plan pipeline: toolpath + model + recipe -> a :class:`Plan` (commands, prediction,
limit usage), rest to rest.

Stages, the same for every recipe:

1. interpolate the toolpath with its own limits (:func:`interpolate_toolpath`), and for a feed
   recipe re-time it where the twin predicts the tolerance is exceeded (:mod:`.feed`);
2. pad the run with standstill: ``lead_in`` copies of the start before and ``lead_out`` copies of
   the end after, so that the job starts at rest at the interpolated start pose, whatever
   offset the compensation wants at the start is reached within the limits at standstill, and
   the machine has settled at the end pose when the last record has been applied;
3. compensate (none, the paper's closed-form MPCC, or constrained pre-compensation), with the
   model's friction if the recipe says so and a learned offset if one is given;
4. predict the run with the twin's model, evaluate the contour error over every cycle (lead-in
   and lead-out included), and measure the command stream against the command limits.

Stages 2-3 are :mod:`twin_server.planning.compensate` (feed optimisation calls them for each
re-timed candidate); this module composes the stages into a :class:`Plan`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from shared.ads_contract import COMMAND_DTYPE, CommandFlag
from shared.axes import AXIS_NAMES
from shared.command_limits import CommandLimits, LimitUsage, limit_usage
from shared.machine import Machine
from twin_server.interpolation.toolpaths import interpolate_toolpath
from twin_server.planning.compensate import (
    CompensatedRun,
    compensate_interpolation,
    lead_cycles,
    simulate,
)
from twin_server.planning.feed import optimise_feed
from twin_server.planning.recipe import PlanRecipe
from twin_server.simulation import RunMetrics, critical_gain, evaluate
from twin_server.toolpath.model import Toolpath

Array = NDArray[np.float64]
Progress = Callable[[float, int], None]

CRITICAL_GAIN_SAFETY = 0.5
"""A requested K_ce above this fraction of the smallest critical gain draws a warning."""


@dataclass(frozen=True, eq=False)
class LearnedOffset:
    """A learned correction of the reference ``values (n, 5)`` on the cycles of the plan it was
    learned from, whose lead-in was ``lead_in`` cycles."""

    values: Array
    lead_in: int


def align_offset(offset: LearnedOffset, lead_in: int, cycles: int) -> Array:
    """``offset`` re-aligned to a plan of ``cycles`` cycles with ``lead_in``: the interpolated
    path's cycles stay on each other, the ends are extended with their edge values or cut."""
    shift = lead_in - offset.lead_in
    src = offset.values
    if shift > 0:
        src = np.concatenate([np.repeat(src[:1], shift, axis=0), src])
    elif shift < 0:
        src = src[-shift:]
    if src.shape[0] < cycles:
        src = np.concatenate([src, np.repeat(src[-1:], cycles - src.shape[0], axis=0)])
    return np.ascontiguousarray(src[:cycles])


@dataclass(frozen=True, eq=False)
class Plan:
    """A plan: per-cycle arrays ``(n, ...)`` of the padded run, its recipe, predicted figures
    and how much of the command limits its commands use."""

    dt_s: float
    recipe: PlanRecipe
    u_m: Array
    u_r: Array
    torque_offset: Array
    pose: Array
    lead_in: int
    lead_out: int
    predicted_none: RunMetrics
    predicted_mpcc: RunMetrics | None
    """The prediction of the compensated commands (None for an uncompensated recipe)."""
    critical_k_ce: tuple[float, ...]
    command_usage: LimitUsage
    summary: dict[str, Any]
    """The interpolation's summary (limits used, chord error, feed) of the unpadded path."""
    extra: dict[str, Any] = field(default_factory=dict)
    """JSON-able facts of the compensation and the feed (if any)."""

    @property
    def cycles(self) -> int:
        return int(self.u_m.shape[0])

    @property
    def mpcc(self) -> bool:
        """Whether the commands are pre-compensated."""
        return self.recipe.compensates

    def command_records(self, start: int = 0, stop: int | None = None) -> NDArray[Any]:
        """``COMMAND_DTYPE`` records of cycles ``start .. stop`` (the last one flagged LAST)."""
        stop = self.cycles if stop is None else stop
        rec = np.zeros(stop - start, dtype=COMMAND_DTYPE)
        rec["nCycle"] = np.arange(start, stop)
        rec["fAxisCmd"] = self.u_m[start:stop]
        rec["fAxisPrecomp"] = self.u_r[start:stop]
        rec["fTipRef"] = self.pose[start:stop, :3]
        rec["fOriRef"] = self.pose[start:stop, 3:]
        if TORQUE_FIELD in (COMMAND_DTYPE.names or ()):
            rec[TORQUE_FIELD] = self.torque_offset[start:stop]
        if stop == self.cycles and stop > start:
            rec["nFlags"][-1] = int(CommandFlag.LAST)
        return rec

    def warnings(self, k_ce: float | None) -> list[str]:
        """The critical-gain warning for a requested K_ce and the command-limit excess."""
        out: list[str] = []
        k_min = min(self.critical_k_ce)
        if k_ce is not None and k_ce > CRITICAL_GAIN_SAFETY * k_min:
            axis = AXIS_NAMES[int(np.argmin(self.critical_k_ce))]
            out.append(
                f"K_ce {k_ce:g} exceeds {CRITICAL_GAIN_SAFETY:g} of the critical gain "
                f"{k_min:.4g} (axis {axis}): the online feedback may oscillate"
            )
        if not self.command_usage.within:
            worst = ", ".join(self.command_usage.exceeded()[:4])
            out.append(
                f"the commands exceed the command limits ({worst}; "
                f"{self.command_usage.cycles_over} cycles): a job runs this plan only when it "
                "allows the excess explicitly"
            )
        return out


TORQUE_FIELD = "fTorqueOffset"
"""The command record's torque feed-forward member (docs/ads-interface.md)."""


def plan_from_run(
    run: CompensatedRun,
    model: Machine,
    recipe: PlanRecipe,
    limits: CommandLimits,
    summary: dict[str, Any],
    extra: dict[str, Any] | None = None,
) -> Plan:
    """Stage 4: the predictions and the limit usage of a compensated run, as a :class:`Plan`."""
    tips, oris = run.pose[:, :3], run.pose[:, 3:]
    if recipe.compensates:
        plain = simulate(model, recipe.friction, run.u_m)
        pred_none, _ = evaluate(model, tips, oris, plain)
        pred_comp: RunMetrics | None = evaluate(model, tips, oris, run.predicted)[0]
    else:
        pred_none, _ = evaluate(model, tips, oris, run.predicted)
        pred_comp = None
    return Plan(
        dt_s=model.cycle_time_s,
        recipe=recipe,
        u_m=run.u_m,
        u_r=run.u_r,
        torque_offset=run.torque_offset,
        pose=run.pose,
        lead_in=run.lead_in,
        lead_out=run.lead_out,
        predicted_none=pred_none,
        predicted_mpcc=pred_comp,
        critical_k_ce=critical_gain(model),
        command_usage=limit_usage(run.u_r, model.cycle_time_s, limits),
        summary=summary,
        extra={**run.info, **(extra or {})},
    )


def build_plan(
    toolpath: Toolpath,
    model: Machine,
    recipe: PlanRecipe,
    *,
    offset: LearnedOffset | None = None,
    limits: CommandLimits | None = None,
    max_cycles: int | None = None,
    progress: Progress | None = None,
) -> Plan:
    """The whole pipeline for one toolpath on ``model`` (module docstring).

    ``offset`` is a learned correction (re-aligned by :func:`align_offset`); ``limits`` default
    to the model's command limits. ``progress(percent, cycles_done)`` is called between stages.
    """
    lim = limits if limits is not None else model.command_limits
    interp = interpolate_toolpath(toolpath, model, max_cycles=max_cycles)
    summary = interp.summary().to_dict()
    if progress:
        progress(10.0, 0)
    extra: dict[str, Any] = {"learning": offset is not None}
    if recipe.ttp_tolerance_m is not None:
        feed = optimise_feed(
            interp,
            model,
            recipe.ttp_tolerance_m,
            compensate=lambda it: compensate_interpolation(it, model, recipe, lim),
        )
        run = feed.compensation
        extra["feed"] = feed.report()
    else:
        lead = lead_cycles(model, recipe, lim)
        values = None
        if offset is not None:
            values = align_offset(offset, lead[0], interp.cycles + lead[0] + lead[1])
        run = compensate_interpolation(interp, model, recipe, lim, offset=values, lead=lead)
    if progress:
        progress(90.0, run.cycles)
    plan = plan_from_run(run, model, recipe, lim, summary, extra)
    if progress:
        progress(100.0, plan.cycles)
    return plan
