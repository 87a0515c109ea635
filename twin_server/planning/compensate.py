"""Stages 2-3 of the plan pipeline for one interpolation: pad the run to rest, compensate it
with a recipe, predict it with the twin's model (:func:`compensate_interpolation`).

Both the pipeline (:mod:`twin_server.planning.builder`) and feed optimisation
(:mod:`twin_server.planning.feed`, which compensates every re-timed candidate) call it, so it
lives below both.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from shared.axes import N_AXES
from shared.command_limits import CommandLimits
from shared.contour import ContourErrors, contour_errors
from shared.machine import Machine
from shared.servo import ServoParams, discretize
from shared.validate import as_float_array
from twin_server.compensation.constrained import compensate_constrained
from twin_server.compensation.constrained import lead_cycles as constrained_lead_cycles
from twin_server.compensation.mpcc import Mpcc, MpccSettings
from twin_server.identification.friction import compensate_with_friction
from twin_server.interpolation import Interpolation
from twin_server.planning.recipe import CompensationKind, PlanRecipe, RecipeError

Array = NDArray[np.float64]

SETTLE_TOLERANCE = 1e-3
"""The lead-out lasts until every axis' step response stays within this fraction of the step:
the following error left at the end of a path (a small fraction of a step) then is far below
the encoder resolution."""
SETTLE_HORIZON_CYCLES = 5000
LEAD_ROUND_CYCLES = 25
"""Lead lengths are rounded up to a multiple of this (50 ms), so that a slightly different
identified model gives the same plan length and a learned offset still fits."""
MPCC_LEAD_IN_EXTRA_CYCLES = 1
"""The closed-form MPCC needs a standstill preview of its horizon (plus one) before the path:
its first increment is then zero and ``u_r(0) = u_m(0)``."""


def _round_up(cycles: int) -> int:
    return -(-cycles // LEAD_ROUND_CYCLES) * LEAD_ROUND_CYCLES


def settle_cycles(model: Machine, tolerance: float = SETTLE_TOLERANCE) -> int:
    """Cycles after which every axis' step response (ZOH model) stays within ``tolerance``."""
    worst = 1
    for servo in model.servo:
        worst = max(worst, _axis_settle_cycles(servo, model.cycle_time_s, tolerance))
    return worst


@functools.lru_cache(maxsize=64)
def _axis_settle_cycles(servo: ServoParams, dt_s: float, tolerance: float) -> int:
    """:func:`settle_cycles` of one axis; cached: every plan of a model asks for the same axes
    (and the simulation of the step response costs tens of ms)."""
    d = discretize(servo, dt_s)
    if float(np.abs(np.linalg.eigvals(d.a)).max()) >= 1.0:
        raise RecipeError(f"servo {servo}: the axis is not stable")
    x = np.zeros(3)
    last_out = 0
    for k in range(SETTLE_HORIZON_CYCLES):
        x = d.a @ x + d.b
        if abs(float(d.c @ x) - 1.0) > tolerance:
            last_out = k + 1
    return last_out + 1


def pad_rest(x: Array, lead_in: int, lead_out: int) -> Array:
    """``x (n, d)`` with ``lead_in`` copies of its first and ``lead_out`` of its last row."""
    return np.concatenate(
        [np.repeat(x[:1], lead_in, axis=0), x, np.repeat(x[-1:], lead_out, axis=0)]
    )


@dataclass(frozen=True, eq=False)
class CompensatedRun:
    """One interpolation, padded to rest and compensated; arrays ``(n, ...)`` of the padded run.

    Attributes
    ----------
    u_m : interpolated axis commands, padded (m, rad).
    pose : reference tool poses (tip m, unit orientation), padded.
    u_r : the commands sent to the controller.
    torque_offset : per-axis drive torque feed-forward (N or N m), zero without one.
    predicted : axis positions of the twin's model on ``u_r`` (with friction if the recipe has
        it), encoder readings at the start of each cycle.
    lead_in, lead_out : standstill cycles before and after the interpolated path.
    info : JSON-able facts of the compensation (iterations, solve time, delay).
    """

    u_m: Array
    pose: Array
    u_r: Array
    torque_offset: Array
    predicted: Array
    lead_in: int
    lead_out: int
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def cycles(self) -> int:
        return int(self.u_m.shape[0])

    def contour(self, model: Machine) -> ContourErrors:
        """The predicted contour errors of every cycle against the padded reference."""
        tips, oris = model.kinematics.forward_many(self.predicted)
        return contour_errors(self.pose[:, :3], self.pose[:, 3:], tips, oris)


def lead_cycles(model: Machine, recipe: PlanRecipe, limits: CommandLimits) -> tuple[int, int]:
    """Standstill cycles before and after the path that ``recipe`` needs on ``model``."""
    lead_in = 0
    lead_out = settle_cycles(model)
    if recipe.compensation is CompensationKind.MPCC:
        lead_in = MpccSettings().horizon + MPCC_LEAD_IN_EXTRA_CYCLES
    elif recipe.compensation is CompensationKind.CONSTRAINED:
        c_in, c_out = constrained_lead_cycles(model, limits)
        lead_in = max(lead_in, c_in)
        lead_out = max(lead_out, c_out)
    return _round_up(lead_in) if lead_in else 0, _round_up(lead_out)


def simulate(model: Machine, friction: bool, u_r: Array) -> Array:
    """Axis positions ``(n, 5)`` of the twin's model (with friction or not) on ``u_r (n, 5)``."""
    return model.model_plant(friction=friction).simulate(u_r).position


def compensate_interpolation(
    interp: Interpolation,
    model: Machine,
    recipe: PlanRecipe,
    limits: CommandLimits,
    *,
    offset: Array | None = None,
    lead: tuple[int, int] | None = None,
) -> CompensatedRun:
    """Stages 2-3 of the pipeline for one interpolation: pad to rest, compensate, predict.

    ``offset (n, 5)`` is a learned correction of the reference on the cycles of the padded run
    (see :func:`align_offset`); ``lead`` overrides :func:`lead_cycles`.
    """
    lead_in, lead_out = lead if lead is not None else lead_cycles(model, recipe, limits)
    u_m = pad_rest(interp.axes, lead_in, lead_out)
    pose = pad_rest(np.hstack([interp.tip, interp.orientation]), lead_in, lead_out)
    n = u_m.shape[0]
    if offset is not None:
        offset = as_float_array("offset", offset, (n, N_AXES))
    zeros = np.zeros_like(u_m)
    kind = recipe.compensation
    info: dict[str, Any] = {}
    if kind is CompensationKind.NONE:
        u_r, torque = u_m, zeros
        predicted = simulate(model, recipe.friction, u_m)
    elif kind is CompensationKind.MPCC:
        if recipe.friction:
            comp = compensate_with_friction(model, u_m, pose, offset=offset)
            u_r, predicted = comp.u_r, comp.predicted.position
            info.update(friction_iterations=comp.iterations, friction_converged=comp.converged)
        else:
            reference, ref_pose = u_m, pose
            if offset is not None:
                reference = u_m + offset
                tips, oris = model.kinematics.forward_many(reference)
                ref_pose = np.hstack([tips, oris])
            u_r = Mpcc(model).compensate(reference, ref_pose)
            predicted = simulate(model, False, u_r)
        torque = zeros
    else:
        con = compensate_constrained(
            model, u_m, pose, limits, friction=recipe.friction, offset=offset
        )
        u_r, torque, predicted = con.u_r, con.torque_offset, con.predicted.position
        info.update(
            solve_s=round(float(con.solve_s), 4),
            qp_solves=con.qp_solves,
            qp_iterations=con.qp_iterations,
            converged=con.converged,
            status=con.status,
        )
    return CompensatedRun(
        u_m=u_m, pose=pose, u_r=u_r, torque_offset=torque, predicted=predicted,
        lead_in=lead_in, lead_out=lead_out, info=info,
    )  # fmt: skip
