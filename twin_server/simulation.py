"""Offline runs and their evaluation: the twin's prediction and the paper's error figures.

``predict`` runs axis commands through the twin's own model (linear servo model, as MPCC sees
it); ``run_online`` runs pre-compensated commands through a plant with the rt_controller's
per-cycle code (:class:`shared.online.OnlineCycle`: contour estimation + Eq. 26 feedback);
``evaluate`` turns actual axis positions into the tracking and contour errors of the paper's
Tables 2-4.
"""

from __future__ import annotations

import functools
import math
from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import NDArray

from shared.axes import N_AXES
from shared.contour import ContourErrors, contour_errors
from shared.feedback import DU_MAX_PAPER, ContourFeedback
from shared.machine import Machine
from shared.online import OnlineCycle
from shared.plant import Plant, PlantTrace
from shared.servo import ServoParams, discretize
from shared.units import MRAD_PER_RAD, UM_PER_M
from shared.validate import as_float_array

Array = NDArray[np.float64]

OSCILLATION_CUTOFF_HZ = 5.0
OSCILLATION_FRACTION_OF_DU_MAX = 0.25
"""A run oscillates when the online correction's content above 5 Hz has an RMS above a quarter
of Δu_max on some axis: the feedback then spends a quarter of its authority ringing, far
above the frequencies at which a path's contour error changes (docs/model.md)."""


@dataclass(frozen=True, slots=True)
class RunMetrics:
    """Error figures of one run (SI). ``to_row`` gives the display units of the tables."""

    ttp_tracking_max_m: float
    ttp_tracking_mean_m: float
    tori_tracking_max_rad: float
    tori_tracking_mean_rad: float
    ttp_contour_max_m: float
    ttp_contour_mean_m: float
    tori_contour_max_rad: float
    tori_contour_mean_rad: float
    mean_iterations: float
    oscillating: bool
    oscillation_ratio: float
    """Largest per-axis RMS of the correction above 5 Hz, as a fraction of Δu_max."""

    def to_row(self) -> dict[str, float | bool]:
        """Display units: mm for tracking, µm for contour, mrad for orientation."""
        return {
            "ttp_tracking_max_mm": round(self.ttp_tracking_max_m * 1e3, 6),
            "ttp_tracking_mean_mm": round(self.ttp_tracking_mean_m * 1e3, 6),
            "tori_tracking_max_mrad": round(self.tori_tracking_max_rad * MRAD_PER_RAD, 5),
            "tori_tracking_mean_mrad": round(self.tori_tracking_mean_rad * MRAD_PER_RAD, 5),
            "ttp_contour_max_um": round(self.ttp_contour_max_m * UM_PER_M, 4),
            "ttp_contour_mean_um": round(self.ttp_contour_mean_m * UM_PER_M, 4),
            "tori_contour_max_mrad": round(self.tori_contour_max_rad * MRAD_PER_RAD, 5),
            "tori_contour_mean_mrad": round(self.tori_contour_mean_rad * MRAD_PER_RAD, 5),
            "mean_iterations": round(self.mean_iterations, 4),
            "oscillating": self.oscillating,
        }

    def as_dict(self) -> dict[str, float | bool]:
        return asdict(self)


def oscillation_ratio(correction: Array, du_max: Array, dt_s: float) -> float:
    """Largest per-axis RMS of ``correction (n, 5)`` above the cutoff, over ``du_max (5,)``."""
    if correction.shape[0] < 4:
        return 0.0
    c = correction - correction.mean(axis=0)
    spec = np.fft.rfft(c, axis=0)
    freq = np.fft.rfftfreq(c.shape[0], dt_s)
    power = np.abs(spec[freq > OSCILLATION_CUTOFF_HZ]) ** 2
    # Parseval: sum |X_f|^2 over the one-sided spectrum (x2) / n^2 = mean square.
    rms = np.sqrt(2.0 * power.sum(axis=0)) / c.shape[0]
    return float(np.max(rms / du_max))


def evaluate(
    machine: Machine,
    ref_tips: Array,
    ref_oris: Array,
    actual_q: Array,
    correction: Array | None = None,
    du_max: Array | None = None,
) -> tuple[RunMetrics, ContourErrors]:
    """Tracking error (against the reference of the same cycle) and contour error of a run.

    ``ref_tips``, ``ref_oris`` ``(n, 3)``: the interpolated path; ``actual_q (n, 5)``: measured
    axis positions at the start of each cycle; ``correction (n, 5)`` and ``du_max (5,)``, when
    the run had online feedback, for the oscillation criterion.
    """
    tips, oris = machine.kinematics.forward_many(actual_q)
    track = np.linalg.norm(tips - ref_tips, axis=1)
    cross = np.linalg.norm(np.cross(oris, ref_oris), axis=1)
    tori_track = np.arctan2(cross, np.einsum("ij,ij->i", oris, ref_oris))
    ce = contour_errors(ref_tips, ref_oris, tips, oris)
    ratio = 0.0
    if correction is not None and du_max is not None:
        ratio = oscillation_ratio(correction, np.asarray(du_max), machine.cycle_time_s)
    metrics = RunMetrics(
        ttp_tracking_max_m=float(track.max()),
        ttp_tracking_mean_m=float(track.mean()),
        tori_tracking_max_rad=float(tori_track.max()),
        tori_tracking_mean_rad=float(tori_track.mean()),
        ttp_contour_max_m=float(ce.ttp_error_m.max()),
        ttp_contour_mean_m=float(ce.ttp_error_m.mean()),
        tori_contour_max_rad=float(ce.tori_error_rad.max()),
        tori_contour_mean_rad=float(ce.tori_error_rad.mean()),
        mean_iterations=float(ce.iterations.mean()),
        oscillating=ratio > OSCILLATION_FRACTION_OF_DU_MAX,
        oscillation_ratio=ratio,
    )
    return metrics, ce


def predict(machine: Machine, commands: Array) -> PlantTrace:
    """The twin's prediction: ``commands (n, 5)`` through its linear servo model, from rest."""
    return machine.model_plant(friction=False).simulate(commands)


@dataclass(frozen=True, slots=True)
class OnlineTrace:
    """Per-cycle record of :func:`run_online`, ``(n, ...)``.

    ``correction`` is the correction actually applied (``applied - u_r``, after the command
    limiter), ``limited`` whether Eq. 26 clipped at Δu_max. ``over_limit (n,)``: the applied
    command exceeded a command limit in that cycle; ``command_limit_cycles (n,)``: such cycles
    so far (the rt_controller's ``nCmdLimitCycles``). A drive fault (following error) is
    reported, not raised: ``fault_cycle`` / ``fault_axis`` (-1: none) and ``fault_text``
    (the rt_controller's ``sLastError``); the run goes on with that axis' drive disabled.
    """

    position: Array
    velocity: Array
    current: Array
    applied: Array
    correction: Array
    ttp_error_m: Array
    tori_error_rad: Array
    iterations: NDArray[np.int64]
    limited: NDArray[np.bool_]
    over_limit: NDArray[np.bool_] | None = None
    command_limit_cycles: NDArray[np.int64] | None = None
    fault_cycle: int = -1
    fault_axis: int = -1
    fault_text: str = ""

    @property
    def faulted(self) -> bool:
        """True if a drive faulted during the run."""
        return self.fault_axis >= 0


def run_online(
    machine: Machine,
    plant: Plant,
    u_r: Array,
    pose_ref: Array,
    *,
    k_ce: float = 0.0,
    du_max: tuple[float, ...] = DU_MAX_PAPER,
    feedback: bool = False,
    torque_offset: Array | None = None,
) -> OnlineTrace:
    """Run ``u_r (n, 5)`` with references ``pose_ref (n, 6)`` through ``plant`` cycle by cycle
    with the rt_controller's code (estimation, optional Eq. 26 feedback through the command
    limiter with ``machine.command_limits``), from rest at u_r[0].

    ``torque_offset (n, 5)`` (N m or N, motor side; None: zeros) is the drives' torque
    feed-forward per cycle, as ``ST_TwinCommand.fTorqueOffset``.
    """
    n = u_r.shape[0]
    offsets = None
    if torque_offset is not None:
        offsets = as_float_array("torque_offset", torque_offset, (n, N_AXES)).tolist()
    plant.reset(u_r[0])
    fb = ContourFeedback(machine.kinematics, k_ce, du_max)
    cyc = OnlineCycle(machine.kinematics, plant, fb, command_limits=machine.command_limits)
    out = {
        name: np.empty((n, N_AXES))
        for name in ("position", "velocity", "current", "applied", "correction")
    }
    ttp = np.empty(n)
    tori = np.empty(n)
    iters = np.empty(n, dtype=np.int64)
    limited = np.empty(n, dtype=bool)
    over = np.empty(n, dtype=bool)
    counted = np.empty(n, dtype=np.int64)
    est = cyc.estimate
    for k, (u, ref) in enumerate(zip(u_r.tolist(), pose_ref.tolist(), strict=True)):
        cyc.run(u, ref, feedback, None if offsets is None else offsets[k])
        over[k] = cyc.over_limit
        counted[k] = cyc.limit_cycles
        out["position"][k] = cyc.position
        out["velocity"][k] = cyc.velocity
        out["current"][k] = cyc.current
        out["applied"][k] = cyc.applied
        out["correction"][k] = cyc.correction
        ttp[k] = est[0]
        tori[k] = est[1]
        iters[k] = int(est[2])
        limited[k] = fb.limited
    return OnlineTrace(
        ttp_error_m=ttp,
        tori_error_rad=tori,
        iterations=iters,
        limited=limited,
        over_limit=over,
        command_limit_cycles=counted,
        fault_cycle=plant.fault_cycle,  # the plant counts cycles from its reset, like k
        fault_axis=plant.fault_axis,
        fault_text=plant.fault_text(),
        **out,
    )


def critical_gain(machine: Machine, k_max: float = 100.0) -> tuple[float, ...]:
    """Critical K_ce per axis of the online feedback on the twin's model.

    The loop of Eq. 26 on one axis, fed back with the full axis error (the conservative case of
    an error normal to the path), is ``x(k+1) = (A - K B C) x(k) + ...``: characteristic
    ``1 + K G(z)`` with ``G(z) = C (zI - A)^-1 B``. Returns, per axis, the smallest K > 0 at
    which a closed-loop pole reaches the unit circle (``inf`` if none below ``k_max``).
    """
    return _critical_gains(machine.servo, machine.cycle_time_s, k_max)


@functools.lru_cache(maxsize=64)
def _critical_gains(servo: tuple[ServoParams, ...], dt_s: float, k_max: float) -> tuple[float, ...]:
    """:func:`critical_gain` of servo parameters (cached: every plan, case and warning of a
    model asks for the same gains, and the search costs about 75 ms)."""
    out: list[float] = []
    for d in (discretize(p, dt_s) for p in servo):
        c = np.array([1.0, 0.0, 0.0])

        def radius(k: float, d=d, c=c) -> float:  # type: ignore[no-untyped-def]
            return float(np.abs(np.linalg.eigvals(d.a - k * np.outer(d.b, c))).max())

        grid = np.geomspace(1e-4, k_max, 400)
        unstable = [k for k in grid if radius(k) >= 1.0]
        if not unstable:
            out.append(math.inf)
            continue
        hi = float(unstable[0])
        idx = int(np.searchsorted(grid, hi))
        lo = float(grid[idx - 1]) if idx > 0 else 0.0
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            if radius(mid) >= 1.0:
                hi = mid
            else:
                lo = mid
        out.append(hi)
    return tuple(out)
