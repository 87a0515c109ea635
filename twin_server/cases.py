"""The paper's experiment offline: cases 1-6 on a plant that differs from the twin's model.

case 1: no compensation; case 2: MPCC (the paper's closed form, :meth:`Mpcc.gains`); cases 3-6:
MPCC + online feedback (Eq. 26) with K_ce = 0.1, 0.2, 0.25, 0.3 and Δu_max = 0.02 mm (or 0.02 rad).
Each case's plan is built by the plan pipeline (:mod:`twin_server.planning`, the toolpath's own
limits, rest to rest with lead-in and lead-out) and runs through the plant with the
rt_controller's per-cycle code; every cycle is evaluated against the interpolated path.

A feedback case is flagged when its gain exceeds the critical gain of some axis (the loop of
Eq. 26 is then unstable on the model), when it excites a sustained or growing mode
(:func:`sustained_mode_ratio`), or when it raises the contour error against MPCC alone.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from shared.axes import AXIS_NAMES
from shared.feedback import DU_MAX_PAPER
from shared.machine import Machine, PlantSpec
from twin_server.planning import CompensationKind, Plan, PlanRecipe, build_plan
from twin_server.simulation import RunMetrics, critical_gain, evaluate, run_online
from twin_server.toolpath.model import Toolpath

Array = NDArray[np.float64]

PAPER_K_CE: tuple[float, ...] = (0.1, 0.2, 0.25, 0.3)

MODE_WINDOW_S = 0.1
"""Window of the correction's RMS in :func:`sustained_mode_ratio`."""
MODE_CUTOFF_HZ = 5.0
"""Only the correction's content above this frequency counts as a mode (a path's contour error
changes far more slowly)."""
SUSTAINED_MODE_RATIO = 0.5
SUSTAINED_MODE_FLOOR = 0.1
"""A mode is sustained or growing when the median windowed RMS of the correction's second half
is at least half the largest of its first half, and above a tenth of Δu_max: a damped loop's
correction decays between the path's features, a loop at or beyond its stability limit rings
on (or grows until Δu_max clips it)."""
FEEDBACK_WORSE_TOLERANCE = 0.02
"""Feedback "raises the contour error" when its TTP max or mean exceeds MPCC alone's by more
than this fraction."""


def _high_passed(correction: Array, dt_s: float) -> Array:
    spec = np.fft.rfft(correction - correction.mean(axis=0), axis=0)
    freq = np.fft.rfftfreq(correction.shape[0], dt_s)
    spec[freq <= MODE_CUTOFF_HZ] = 0.0
    out: Array = np.fft.irfft(spec, n=correction.shape[0], axis=0)
    return out


def sustained_mode_ratio(correction: Array, du_max: Sequence[float], dt_s: float) -> float:
    """How much a feedback mode persists: the largest over axes of (median windowed RMS of the
    high-passed correction in the run's second half) / (largest in its first half); 0 for an
    axis whose RMS stays below the floor. ``correction (n, 5)``, ``du_max (5,)``."""
    n = correction.shape[0]
    w = max(2, round(MODE_WINDOW_S / dt_s))
    if n < 4 * w:
        return 0.0
    hp = _high_passed(correction, dt_s)
    m = n // w
    rms = np.sqrt((hp[: m * w].reshape(m, w, -1) ** 2).mean(axis=1))  # (windows, 5)
    half = m // 2
    early = rms[:half].max(axis=0)
    late = np.median(rms[half:], axis=0)
    floor = SUSTAINED_MODE_FLOOR * np.asarray(du_max)
    ratio = np.where((late > floor) & (early > 0), late / np.maximum(early, 1e-300), 0.0)
    return float(ratio.max())


@dataclass(frozen=True, slots=True)
class CaseResult:
    """One case: its number, gain (None without feedback), measured figures and flags."""

    case: int
    k_ce: float | None
    metrics: RunMetrics
    flags: tuple[str, ...] = field(default=())
    """Why the case is flagged: above the critical gain, sustained mode, worse than MPCC."""

    def to_row(self) -> dict[str, object]:
        return {
            "case": self.case,
            "k_ce": self.k_ce,
            **self.metrics.to_row(),
            "flagged": bool(self.flags),
        }


def case_plans(
    machine: Machine, toolpath: Toolpath, *, max_cycles: int | None = None
) -> tuple[Plan, Plan]:
    """The plans of case 1 (no compensation) and cases 2-6 (closed-form MPCC, no friction)."""
    none = build_plan(
        toolpath,
        machine,
        PlanRecipe(compensation=CompensationKind.NONE, friction=False),
        max_cycles=max_cycles,
    )
    mpcc = build_plan(
        toolpath,
        machine,
        PlanRecipe(compensation=CompensationKind.MPCC, friction=False),
        max_cycles=max_cycles,
    )
    return none, mpcc


def critical_warnings(machine: Machine, k_ce: Sequence[float]) -> list[str]:
    """One warning per gain above the smallest critical gain of the model's axes."""
    k_crit = critical_gain(machine)
    k_min = min(k_crit)
    axis = AXIS_NAMES[int(np.argmin(k_crit))]
    return [
        f"K_ce {k:g} exceeds the critical gain {k_min:.4g} of axis {axis}: the online feedback "
        "is unstable on the model (it rings until Δu_max clips it)"
        for k in k_ce
        if k > k_min
    ]


def run_cases(
    machine: Machine,
    plant: PlantSpec,
    toolpath: Toolpath,
    *,
    k_ce: Sequence[float] = PAPER_K_CE,
    du_max: Sequence[float] = DU_MAX_PAPER,
    max_cycles: int | None = None,
) -> list[CaseResult]:
    """Run case 1 (none), case 2 (MPCC) and one MPCC + feedback case per gain in ``k_ce``."""
    none, mpcc = case_plans(machine, toolpath, max_cycles=max_cycles)
    k_min = min(critical_gain(machine))
    runs: list[tuple[float | None, Plan, bool]] = [(None, none, False), (None, mpcc, False)]
    runs += [(k, mpcc, True) for k in k_ce]
    results: list[CaseResult] = []
    dt = machine.cycle_time_s
    for i, (k, plan, fb) in enumerate(runs, start=1):
        trace = run_online(
            machine,
            plant.build(dt),
            plan.u_r,
            plan.pose,
            k_ce=k or 0.0,
            du_max=tuple(du_max),
            feedback=fb,
        )
        metrics, _ = evaluate(
            machine,
            plan.pose[:, :3],
            plan.pose[:, 3:],
            trace.position,
            trace.correction if fb else None,
            np.asarray(du_max),
        )
        flags: list[str] = []
        if fb and k is not None:
            if k > k_min:
                flags.append(f"K_ce above the critical gain {k_min:.4g}")
            sustained = sustained_mode_ratio(trace.correction, du_max, dt)
            if metrics.oscillating or sustained >= SUSTAINED_MODE_RATIO:
                flags.append(f"sustained feedback mode (ratio {sustained:.2f})")
            base = results[1].metrics
            if (
                metrics.ttp_contour_max_m > (1 + FEEDBACK_WORSE_TOLERANCE) * base.ttp_contour_max_m
                or metrics.ttp_contour_mean_m
                > (1 + FEEDBACK_WORSE_TOLERANCE) * base.ttp_contour_mean_m
            ):
                flags.append("feedback raises the contour error against MPCC alone")
        results.append(CaseResult(case=i, k_ce=k, metrics=metrics, flags=tuple(flags)))
    return results


def reductions(results: Sequence[CaseResult]) -> list[dict[str, object]]:
    """Percent reduction of each case's contour figures against case 1."""
    base = results[0].metrics
    rows: list[dict[str, object]] = []
    for r in results:
        m = r.metrics
        rows.append(
            {
                "case": r.case,
                "ttp_max_pct": round(100 * (1 - m.ttp_contour_max_m / base.ttp_contour_max_m), 2),
                "ttp_mean_pct": round(
                    100 * (1 - m.ttp_contour_mean_m / base.ttp_contour_mean_m), 2
                ),
                "tori_max_pct": round(
                    100 * (1 - m.tori_contour_max_rad / base.tori_contour_max_rad), 2
                ),
                "tori_mean_pct": round(
                    100 * (1 - m.tori_contour_mean_rad / base.tori_contour_mean_rad), 2
                ),
            }
        )
    return rows
