"""Servo parameter identification from stored runs: the drive gains Kp, Kv, Kiv from the motor
currents, then Jm, Cm, fc per axis from the motion, each with a confidence interval and an
identifiability verdict, a fit quality figure and a guard against runs that do not excite an
axis.

Method (docs/model.md, "Identification"), per axis:

1. *Drive gains.* The reported current is the drive's current command
   ``i = Kv (Kp (u - p_meas) - w) + o`` with ``o' = Kiv (Kp (u_eff - p) - w)``. With the
   integrator written as its integral of measured positions and velocities (one unknown start
   value per contiguous stretch), ``i`` is a function of (Kp, Kv, Kiv, o_0) alone; nonlinear
   least squares on the currents gives the gains and their covariance.
2. *Mechanics.* The discrete closed-loop model of the axis, with the gains the model carries, is
   fitted to the measured one-step velocity change, ``w(k+1) = A[1] x(k) + B[1] (u(k) -
   p_meas(k)) + F[1] (fc sign w(k+1) + d0)`` with the exact ZOH matrices of
   :func:`shared.servo.discretize` (no discretisation bias). The integrator ``o`` is the
   noise-free reconstruction of step 1; the gains' uncertainty is propagated into the
   intervals of Jm, Cm, fc.

A parameter is identified when its 95 % half-width is within a threshold of its value; the
covariance comes from the SVD of the column-scaled Jacobian, and a direction the data do not
determine has infinite variance (never the zero a pseudo-inverse would give it).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

from shared.axes import AXIS_NAMES, N_AXES, Axis, is_linear
from shared.errors import ContourTwinError
from shared.machine import Machine
from shared.plant import Plant, PlantAxis
from shared.servo import ServoParams, discretize
from shared.validate import as_float_array

Array = NDArray[np.float64]

Z_95 = 1.959963984540054
"""Two-sided 95 % quantile of the normal distribution (the fits have thousands of samples)."""

IDENTIFIED_PARAMETERS: tuple[str, ...] = ("jm", "cm", "fc")
DRIVE_GAINS: tuple[str, ...] = ("kp", "kv", "kiv")
SERVO_FIELDS: tuple[str, ...] = ("kp", "kv", "kiv", "kt", "rg", "jm", "cm", "fc")

NOT_IDENTIFIABLE = "not identifiable"

_UNBOUNDED_RELATIVE_CI95 = 10.0
"""A relative 95 % half-width above this (1000 %) is reported as undetermined, not as a number."""


class IdentificationError(ContourTwinError, ValueError):
    """No usable data: no samples, wrong shapes, runs of another machine."""


@dataclass(frozen=True, slots=True)
class IdentificationOptions:
    """Settings of :func:`identify`.

    Attributes
    ----------
    jm_max_relative_ci95, cm_max_relative_ci95, fc_max_relative_ci95 : float
        A parameter counts as identified when its 95 % confidence half-width is at most this
        fraction of its value (defaults 3 %, 3 %, 10 %: the accuracy the twin asks of them);
        otherwise it is reported as "not identifiable" and the model keeps the previous value.
    gain_max_relative_ci95 : float
        The same for the drive gains Kp, Kv, Kiv (default 2 %).
    min_moving_samples : int
        Fewer samples in motion than this and the axis is "not identifiable" (did not move),
        drive gains included.
    zero_speed_fraction : float
        A velocity below this fraction of the run's largest one counts as standstill: such a
        cycle's friction torque is anywhere in [-fc, fc] and the cycle is left out.
    both_ways_fraction : float
        A constant load d0 is estimated only when the axis moved each way in at least this
        fraction of the samples; otherwise it cannot be told from fc and is taken as 0.
    gain_tolerance : float
        An identified drive gain agrees with a reference value (the machine file's for the
        report, the previous model's for the model) when the reference is within the 95 %
        interval or within this fraction of the estimate (default 0.5 %: a Kv error that
        small moves Jm by about 0.3 %). A gain that does not agree with the previous model
        replaces it in the new model.
    gain_bias_floor : float
        Relative standard uncertainty added in quadrature to each drive gain's statistical one
        (default 2e-4): the bias floor of the integrator's reconstruction (encoder quantisation,
        quadrature), which the residuals of a plant without current noise do not show; measured
        at most 3.3e-4 on plants/mismatch_hard.toml (docs/model.md).
    rank_rcond : float
        Singular values of the column-scaled Jacobian below this fraction of the largest count
        as zero: the parameters along those directions have infinite variance.
    current_limit_a : tuple of 5 floats, optional
        The drives' current limits, A (``inf``: none). Cycles with ``|i|`` within
        ``saturation_margin`` of the limit are left out of both fits and split a run into
        separate stretches (an anti-windup integrator is not the free integral there).
    motor_speed_limit : tuple of 5 floats, optional
        The drives' motor speed limits (motor units, ``inf``: none): cycles whose velocity
        command ``Kp (u - p_meas)`` is within ``saturation_margin`` of it are treated the same
        way. Both come from the plant's ``DriveLimits`` (``current_max_a``,
        ``motor_speed_max``) until the machine file carries them.
    saturation_margin : float
        Fraction of a limit below it that already counts as saturated.
    """

    jm_max_relative_ci95: float = 0.03
    cm_max_relative_ci95: float = 0.03
    fc_max_relative_ci95: float = 0.10
    gain_max_relative_ci95: float = 0.02
    min_moving_samples: int = 200
    zero_speed_fraction: float = 1e-9
    both_ways_fraction: float = 0.2
    gain_tolerance: float = 0.005
    gain_bias_floor: float = 2e-4
    rank_rcond: float = 1e-10
    current_limit_a: tuple[float, ...] | None = None
    motor_speed_limit: tuple[float, ...] | None = None
    saturation_margin: float = 0.02

    def __post_init__(self) -> None:
        for name in (
            "jm_max_relative_ci95",
            "cm_max_relative_ci95",
            "fc_max_relative_ci95",
            "gain_max_relative_ci95",
            "zero_speed_fraction",
            "both_ways_fraction",
            "gain_bias_floor",
            "rank_rcond",
            "saturation_margin",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0.0 < value < 1.0):
                raise IdentificationError(f"{name}: expected a value in (0, 1), got {value!r}")
        if not 0.0 <= self.gain_tolerance < 1.0:
            raise IdentificationError(f"gain_tolerance: expected [0, 1), got {self.gain_tolerance}")
        if self.min_moving_samples < 10:
            raise IdentificationError("min_moving_samples: expected at least 10")
        for name in ("current_limit_a", "motor_speed_limit"):
            limits = getattr(self, name)
            if limits is not None and (
                len(limits) != N_AXES or not all(v > 0.0 and not math.isnan(v) for v in limits)
            ):
                raise IdentificationError(
                    f"{name}: expected {N_AXES} values > 0 (inf: none), got {limits!r}"
                )

    def max_relative_ci95(self, name: str) -> float:
        """The threshold of parameter ``name`` (``jm``, ``cm``, ``fc``, or a drive gain)."""
        if name in DRIVE_GAINS:
            return self.gain_max_relative_ci95
        value: float = getattr(self, f"{name}_max_relative_ci95")
        return value

    def current_limit(self, axis: Axis) -> float:
        """The current limit of ``axis``, A (``inf``: none known).

        Hook for the plant's current saturation: the machine file has no current limit yet, so
        it comes from these options; when the drives' limits are part of the machine, pass them
        here (``IdentificationOptions(current_limit_a=...)``).
        """
        return math.inf if self.current_limit_a is None else float(self.current_limit_a[axis])

    def speed_limit(self, axis: Axis) -> float:
        """The motor speed limit of ``axis`` (motor units, ``inf``: none known)."""
        return math.inf if self.motor_speed_limit is None else float(self.motor_speed_limit[axis])


@dataclass(frozen=True, slots=True)
class RunData:
    """One contiguous stretch of a run, ``(n, 5)`` arrays in SI, row k = cycle k.

    Attributes
    ----------
    command : ndarray, shape (n, 5)
        Command applied to the drives during cycle k (``fAxisApplied``), m or rad.
    position : ndarray, shape (n, 5)
        Encoder reading at the start of cycle k (``fAxisAct``).
    velocity : ndarray, shape (n, 5)
        Axis velocity at the start of cycle k (``fAxisVel``), m/s or rad/s.
    current : ndarray, shape (n, 5)
        Motor current at the start of cycle k (``fMotorCurrent``), A: the drive's current
        command, the torque feed-forward's share ``T_off / Kt`` included.
    source : str
        Where the data came from (a job id), for the report.
    torque_offset : ndarray, shape (n, 5), optional
        Drive torque feed-forward applied in cycle k (the plan's ``fTorqueOffset``), N or N m;
        None: none. It is a known input of both fits: the gains see the current without its
        share, the mechanics see it as a torque.
    """

    command: Array
    position: Array
    velocity: Array
    current: Array
    source: str = ""
    torque_offset: Array | None = None

    def __post_init__(self) -> None:
        n = self.command.shape[0] if self.command.ndim == 2 else -1
        for name in ("command", "position", "velocity", "current"):
            as_float_array(name, getattr(self, name), (n, N_AXES))
        if self.torque_offset is not None:
            as_float_array("torque_offset", self.torque_offset, (n, N_AXES))

    @property
    def cycles(self) -> int:
        return int(self.command.shape[0])

    @classmethod
    def from_samples(
        cls, records: NDArray[Any], source: str = "", torque_offset: Array | None = None
    ) -> list[RunData]:
        """Contiguous stretches of ``SAMPLE_DTYPE`` records (split where cycles are missing).

        ``torque_offset (n, 5)``: the offset applied with each record (row i for record i).
        """
        if records.shape[0] == 0:
            return []
        cycles = records["nCycle"].astype(np.int64)
        cuts = np.flatnonzero(np.diff(cycles) != 1) + 1
        out = []
        for part in np.split(np.arange(records.shape[0]), cuts):
            if part.size < 3:
                continue
            rec = records[part]
            out.append(
                cls(
                    command=np.ascontiguousarray(rec["fAxisApplied"], dtype=np.float64),
                    position=np.ascontiguousarray(rec["fAxisAct"], dtype=np.float64),
                    velocity=np.ascontiguousarray(rec["fAxisVel"], dtype=np.float64),
                    current=np.ascontiguousarray(rec["fMotorCurrent"], dtype=np.float64),
                    source=source,
                    torque_offset=None
                    if torque_offset is None
                    else np.ascontiguousarray(torque_offset[part], dtype=np.float64),
                )
            )
        return out


@dataclass(frozen=True, slots=True)
class Estimate:
    """One estimated quantity: value (None when not identifiable), the fit's raw estimate,
    its standard error (``inf`` when the data do not determine it) and 95 % interval, the model
    value it replaces and, when not identifiable, why."""

    name: str
    value: float | None
    estimate: float
    std: float
    ci95: tuple[float, float]
    previous: float
    reason: str = ""

    @property
    def identifiable(self) -> bool:
        return self.value is not None

    @property
    def relative_ci95(self) -> float:
        return Z_95 * self.std / abs(self.estimate) if self.estimate else math.inf

    def to_dict(self) -> dict[str, Any]:
        """JSON; a parameter that is not identifiable has no value, estimate or interval."""
        if not self.identifiable:
            return {
                "value": None,
                "status": NOT_IDENTIFIABLE,
                "estimate": None,
                "std": None,
                "ci95": None,
                "relative_ci95_pct": None,
                "previous": self.previous,
                "reason": self.reason,
            }
        return {
            "value": self.value,
            "status": "identified",
            "estimate": self.estimate,
            "std": self.std,
            "ci95": list(self.ci95),
            "relative_ci95_pct": _finite_or_none(100.0 * self.relative_ci95),
            "previous": self.previous,
        }


@dataclass(frozen=True, slots=True)
class GainCheck:
    """A drive gain estimated from the motor currents, against the machine file and the model.

    ``status`` compares the estimate with the machine file; ``value`` is what the new model
    carries: the estimate when it is identified and does not agree with the previous model's
    gain, the previous model's gain otherwise.
    """

    name: str
    machine_file: float
    estimate: float
    std: float
    status: str
    """``agrees``, ``differs`` or ``not identifiable``."""
    value: float = math.nan
    previous: float = math.nan
    reason: str = ""

    @property
    def identifiable(self) -> bool:
        return self.status != NOT_IDENTIFIABLE

    @property
    def relative_ci95(self) -> float:
        return Z_95 * self.std / abs(self.estimate) if self.estimate else math.inf

    def to_dict(self) -> dict[str, Any]:
        """JSON; a gain that is not identifiable has no estimate and no interval."""
        out: dict[str, Any] = {
            "machine_file": self.machine_file,
            "previous": _finite_or_none(self.previous),
            "value": _finite_or_none(self.value),
            "status": self.status,
            "estimate": None,
            "ci95": None,
            "relative_ci95_pct": None,
            "ratio_to_machine_file": None,
        }
        if self.identifiable:
            out["estimate"] = self.estimate
            out["ci95"] = [self.estimate - Z_95 * self.std, self.estimate + Z_95 * self.std]
            out["relative_ci95_pct"] = _finite_or_none(100.0 * self.relative_ci95)
            out["ratio_to_machine_file"] = self.estimate / self.machine_file
        if self.reason:
            out["reason"] = self.reason
        return out


@dataclass(frozen=True, slots=True)
class AxisIdentification:
    """The identification of one axis.

    Attributes
    ----------
    axis : Axis
    status : str
        ``identified`` (Kp, Kv, Kiv, Jm, Cm, fc all identified), ``partial`` or
        ``not identifiable`` (none of them).
    reason : str
        Why some parameters are not identifiable, and which gains differ from the machine file
        ("" when all are identified and agree).
    parameters : dict of str to Estimate
        ``jm``, ``cm``, ``fc`` (SI, in the machine file's Kt: only Jm/Kt, Cm/Kt and fc/Kt are
        observable) and ``load`` (constant load d0, N or N m; reported, not part of the model).
    gains : tuple of GainCheck
        Kp, Kv, Kiv from the currents, against the machine file and the previous model.
    servo : ServoParams
        The resulting model of the axis: the gains of ``gains`` (``value``), identified Jm, Cm,
        fc where identifiable, the previous model's values elsewhere; Kt and rg of the file.
    samples : int
        One-step equations used (cycles in motion).
    moving_fraction : float
        Fraction of the cycles in motion.
    speed_max : float
        Largest axis speed, m/s or rad/s.
    r2 : float
        Coefficient of determination of the one-step velocity change.
    residual_rms : float
        RMS one-step residual as a torque (N or N m): the unmodelled load and sensor noise.
    current_residual_rms_a : float
        RMS of measured current minus the drive's current law with the model's gains (the
        current noise), A.
    condition : dict of str to float
        Condition numbers of the column-scaled Jacobians of the ``gains`` and the ``mechanics``
        fits (``inf``: rank-deficient).
    saturated_cycles : int
        Cycles left out because the current was at its limit.
    """

    axis: Axis
    status: str
    reason: str
    parameters: dict[str, Estimate]
    gains: tuple[GainCheck, ...]
    servo: ServoParams
    samples: int
    moving_fraction: float
    speed_max: float
    r2: float
    residual_rms: float
    current_residual_rms_a: float
    condition: dict[str, float] = field(default_factory=dict)
    saturated_cycles: int = 0

    def to_dict(self) -> dict[str, Any]:
        return {
            "axis": self.axis.name,
            "status": self.status,
            "reason": self.reason,
            "parameters": {k: v.to_dict() for k, v in self.parameters.items()},
            "drive_gains": {g.name: g.to_dict() for g in self.gains},
            "kt": "not identifiable from currents and motion: Jm, Cm, fc are in the machine "
            "file's Kt",
            "samples": self.samples,
            "moving_fraction": round(self.moving_fraction, 4),
            "speed_max": self.speed_max,
            "r2": _finite_or_none(self.r2),
            "residual_rms": _finite_or_none(self.residual_rms),
            "residual_unit": "N" if is_linear(self.axis) and self.servo.rg == 1.0 else "N m",
            "current_residual_rms_a": _finite_or_none(self.current_residual_rms_a),
            "condition": {k: _finite_or_none(v) for k, v in self.condition.items()},
            "saturated_cycles": self.saturated_cycles,
        }


@dataclass(frozen=True, slots=True)
class Identification:
    """The identification of all five axes from some runs, and the model it gives.

    ``following_error_fit_pct`` compares, per axis, the measured following error ``u - p`` of
    the runs with a simulation of a model (plant code with friction, same commands, from rest):
    ``100 (1 - |e_meas - e_sim| / |e_meas - mean e_meas|)``, for the model before
    (``previous``) and after (``identified``) identification.
    """

    axes: tuple[AxisIdentification, ...]
    model: Machine
    following_error_fit_pct: dict[str, dict[str, float | None]]
    sources: tuple[str, ...]
    cycles: int
    options: IdentificationOptions = field(default_factory=IdentificationOptions)

    def servo_json(self) -> list[dict[str, Any]]:
        return servo_to_json(self.model.servo)

    def to_dict(self) -> dict[str, Any]:
        return {
            "method": "drive gains from the current equation, then a ZOH discrete-model fit of "
            "the one-step velocity change with those gains (docs/model.md)",
            "sources": list(self.sources),
            "cycles": self.cycles,
            "max_relative_ci95": {
                k: self.options.max_relative_ci95(k) for k in (*DRIVE_GAINS, *IDENTIFIED_PARAMETERS)
            },
            "gain_tolerance": self.options.gain_tolerance,
            "axes": {a.axis.name: a.to_dict() for a in self.axes},
            "following_error_fit_pct": self.following_error_fit_pct,
        }


def servo_to_json(servo: Sequence[ServoParams]) -> list[dict[str, Any]]:
    """Per-axis servo parameters as JSON (``[{"axis": "X", "kp": ..., ...}, ...]``)."""
    return [
        {"axis": name, **{k: float(getattr(p, k)) for k in SERVO_FIELDS}}
        for name, p in zip(AXIS_NAMES, servo, strict=True)
    ]


def servo_from_json(data: Sequence[dict[str, Any]]) -> tuple[ServoParams, ...]:
    """Inverse of :func:`servo_to_json`; raises :class:`IdentificationError` if malformed."""
    if len(data) != N_AXES:
        raise IdentificationError(f"servo JSON: expected {N_AXES} axes, got {len(data)}")
    out = []
    for name, row in zip(AXIS_NAMES, data, strict=True):
        if row.get("axis", name) != name:
            raise IdentificationError(f"servo JSON: expected axis {name}, got {row.get('axis')}")
        try:
            out.append(ServoParams(**{k: float(row[k]) for k in SERVO_FIELDS}))
        except (KeyError, TypeError, ValueError) as exc:
            raise IdentificationError(f"servo JSON, axis {name}: {exc}") from None
    return tuple(out)


def model_with_servo(machine: Machine, servo: Sequence[ServoParams]) -> Machine:
    """``machine`` with its servo parameters replaced (kinematics, limits, encoders kept)."""
    return replace(machine, servo=tuple(servo))


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _weak_reason(relative_ci95: float, threshold: float, value: float) -> str:
    """Why an estimate is not identifiable, in words (no absurd interval is printed)."""
    if not (math.isfinite(value) and value > 0.0):
        return "the fit ends at or below 0 (not determined by the runs)"
    if not math.isfinite(relative_ci95) or relative_ci95 > _UNBOUNDED_RELATIVE_CI95:
        return "not determined by the runs (the 95 % interval is unbounded)"
    return (
        f"95 % half-width {100 * relative_ci95:.3g} % of the value, more than "
        f"{100 * threshold:g} % (the runs do not excite it enough)"
    )


def _covariance(jac: Array, resid: Array, rcond: float) -> tuple[Array, Array, float]:
    """Covariance ``s² (JᵀJ)⁻¹`` of a least-squares fit with Jacobian ``jac (n, p)``.

    Computed from the SVD of the column-scaled Jacobian. Returns the covariance ``(p, p)`` over
    the determined directions, the variances ``(p,)`` with ``inf`` for every parameter that has
    a component along a direction whose singular value is below ``rcond`` times the largest (or
    whose column is zero), and the condition number (``inf`` when rank-deficient).
    """
    n, p = jac.shape
    norms = np.sqrt(np.sum(jac * jac, axis=0))
    dead = ~(norms > 0.0)
    norms[dead] = 1.0
    _, sv, vt = np.linalg.svd(jac / norms, full_matrices=False)
    keep = sv > rcond * sv[0] if sv.size and sv[0] > 0.0 else np.zeros(sv.size, dtype=bool)
    s2 = float(resid @ resid) / max(n - p, 1)
    v = vt.T
    inv = np.zeros(sv.size)
    inv[keep] = 1.0 / sv[keep] ** 2
    cov = s2 * ((v * inv) @ v.T) / np.outer(norms, norms)
    var = np.diag(cov).copy()
    undetermined = np.any(np.abs(v[:, ~keep]) > 1e-6, axis=1) | dead
    var[undetermined] = math.inf
    cond = float(sv[0] / sv[-1]) if sv.size and sv[-1] > 0.0 and keep.all() else math.inf
    return cov, var, cond


# ---------------------------------------------------------------------------- one axis
@dataclass(frozen=True, slots=True)
class _Stretch:
    """Contiguous cycles of one axis in which the drive's linear current law holds (no
    saturation), ``(n,)`` each; the integrator's start value is one unknown per stretch."""

    e: Array  # u(k) - p_meas(k), axis units
    w: Array  # motor velocity w(k)
    s1: Array  # Σ ∫ (u_eff - p) dt from the stretch's start, axis units s
    s2: Array  # Σ ∫ w dt from the stretch's start, motor units s
    i: Array  # measured current less the torque feed-forward's share, A
    toff: Array  # torque feed-forward, N or N m


def _integrals(dt: float, rg: float, e: Array, pm: Array, v: Array) -> tuple[Array, Array]:
    """Cumulative ``∫ (u_eff - p) dt`` and ``∫ w dt`` from the first cycle, ``(n,)`` each.

    ``u_eff - p = (u - p_meas) - (p(t) - p(k))`` over cycle k, and ``∫ (p(t) - p(k)) dt`` is
    the cubic Hermite quadrature on the measured positions and velocities,
    ``T Δp / 2 + T² (v(k) - v(k+1)) / 12`` (error O(T^5); the position terms of its sum
    telescope, so encoder quantisation leaves a bounded error); ``∫ w dt = Δp / rg``.
    """
    dp = np.diff(pm)
    inner = dt * e[:-1] - 0.5 * dt * dp - dt * dt * (v[:-1] - v[1:]) / 12.0
    zero = np.zeros(1)
    return np.concatenate((zero, np.cumsum(inner))), np.concatenate((zero, np.cumsum(dp / rg)))


def _segments(valid: NDArray[np.bool_]) -> list[tuple[int, int]]:
    """``[start, stop)`` of the runs of True in ``valid``."""
    edges = np.flatnonzero(np.diff(np.concatenate(([0], valid.astype(np.int8), [0]))))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def _stretches(
    axis: Axis,
    runs: Sequence[RunData],
    drive: ServoParams,
    dt: float,
    options: IdentificationOptions,
) -> tuple[list[_Stretch], int]:
    """The unsaturated stretches of every run (at least 3 cycles), and the cycles left out
    (current at its limit, or velocity command at the speed limit, with ``drive``'s Kp)."""
    rg = drive.rg
    current_limit = options.current_limit(axis)
    speed_limit = options.speed_limit(axis)
    margin = options.saturation_margin
    out: list[_Stretch] = []
    saturated = 0
    for run in runs:
        i = run.current[:, axis]
        toff = np.zeros_like(i) if run.torque_offset is None else run.torque_offset[:, axis]
        valid = np.isfinite(i)
        if math.isfinite(current_limit):
            # The reported current is the drive's command: at the limit the drive does not
            # follow the linear law (and an anti-windup integrator stops integrating).
            valid &= np.abs(i) < (1.0 - margin) * current_limit
        if math.isfinite(speed_limit):
            w_cmd = drive.kp * (run.command[:, axis] - run.position[:, axis])
            valid &= np.abs(w_cmd) < (1.0 - margin) * speed_limit
        saturated += int(i.size - np.count_nonzero(valid))
        for a, b in _segments(valid):
            if b - a < 3:
                continue
            u = run.command[a:b, axis]
            pm = run.position[a:b, axis]
            v = run.velocity[a:b, axis]
            e = u - pm
            s1, s2 = _integrals(dt, rg, e, pm, v)
            i_ppi = i[a:b] - toff[a:b] / drive.kt
            out.append(_Stretch(e=e, w=v / rg, s1=s1, s2=s2, i=i_ppi, toff=toff[a:b]))
    return out, saturated


def _drive_current(g: ServoParams, s: _Stretch) -> Array:
    """The current law without the integrator's start value: ``Kv e_v + Kiv ∫ e_v dt``."""
    return g.kv * (g.kp * s.e - s.w) + g.kiv * (g.kp * s.s1 - s.s2)


def _current_residual_rms(g: ServoParams, stretches: Sequence[_Stretch]) -> float:
    """RMS of the measured current minus the law with gains ``g`` (best start values), A."""
    res = [s.i - _drive_current(g, s) for s in stretches]
    res = [r - r.mean() for r in res]
    flat = np.concatenate(res)
    return float(np.sqrt(np.mean(flat * flat)))


@dataclass(frozen=True, slots=True)
class _GainFit:
    """Kp, Kv, Kiv from the current equation: estimates, standard errors (``inf``: not
    determined), their ``(3, 3)`` covariance and the fit's condition number."""

    estimate: dict[str, float]
    std: dict[str, float]
    cov: Array
    condition: float


def _fit_gains(
    stretches: Sequence[_Stretch], start: ServoParams, rcond: float, bias_floor: float
) -> _GainFit:
    """Nonlinear least squares of the measured current on the drive's current law.

    ``i = Kv (Kp e - w) + Kiv (Kp S1 - S2) + o_j`` (``o_j`` the integrator at the start of
    stretch j), started from the linear fit ``i = α e - β w + γ S1 - δ S2 + o_j``
    (``Kv = β``, ``Kiv = δ``, ``Kp = α / β``), which ignores that ``γ / δ`` is Kp too. The
    relative ``bias_floor`` is added in quadrature to each gain's variance.
    """
    e = np.concatenate([s.e for s in stretches])
    w = np.concatenate([s.w for s in stretches])
    s1 = np.concatenate([s.s1 for s in stretches])
    s2 = np.concatenate([s.s2 for s in stretches])
    cur = np.concatenate([s.i for s in stretches])
    idx = np.concatenate([np.full(s.i.size, j) for j, s in enumerate(stretches)])
    onehot = np.zeros((cur.size, len(stretches)))
    onehot[np.arange(cur.size), idx] = 1.0
    x = np.column_stack((e, -w, s1, -s2, onehot))
    norms = np.abs(x).max(axis=0)
    norms[norms == 0.0] = 1.0
    coef = np.linalg.lstsq(x / norms, cur, rcond=None)[0] / norms
    alpha, beta, delta = float(coef[0]), float(coef[1]), float(coef[3])
    lin = (alpha / beta if beta else math.nan, beta, delta)
    if not all(math.isfinite(g) and g > 0.0 for g in lin):
        lin = (start.kp, start.kv, start.kiv)

    def fun(theta: Array) -> Array:
        kp, kv, kiv = theta[0], theta[1], theta[2]
        out: Array = kv * (kp * e - w) + kiv * (kp * s1 - s2) + theta[3:][idx] - cur
        return out

    def jac(theta: Array) -> Array:
        kp, kv, kiv = theta[0], theta[1], theta[2]
        return np.column_stack((kv * e + kiv * s1, kp * e - w, kp * s1 - s2, onehot))

    g0 = np.array(lin)
    o0 = [
        float(np.mean(s.i - g0[1] * (g0[0] * s.e - s.w) - g0[2] * (g0[0] * s.s1 - s.s2)))
        for s in stretches
    ]
    theta0 = np.concatenate((g0, o0))
    result = least_squares(
        fun, theta0, jac=jac, method="lm", x_scale="jac", xtol=1e-15, ftol=1e-15, gtol=1e-15,
        max_nfev=200,
    )  # fmt: skip
    cov, var, cond = _covariance(result.jac, result.fun, rcond)
    floor = (bias_floor * result.x[:3]) ** 2
    var[:3] += floor
    cov = cov[:3, :3] + np.diag(floor)
    return _GainFit(
        estimate={k: float(result.x[j]) for j, k in enumerate(DRIVE_GAINS)},
        std={k: math.sqrt(max(float(var[j]), 0.0)) for j, k in enumerate(DRIVE_GAINS)},
        cov=cov,
        condition=cond,
    )


def _agrees(reference: float, estimate: float, std: float, tolerance: float) -> bool:
    return abs(reference - estimate) <= max(Z_95 * std, tolerance * abs(estimate))


def _gain_checks(
    drive: ServoParams,
    previous: ServoParams,
    fit: _GainFit | None,
    options: IdentificationOptions,
    not_moved_reason: str,
) -> tuple[GainCheck, ...]:
    """Per gain: status against the machine file and the value the new model carries."""
    out = []
    tol = options.gain_tolerance
    threshold = options.gain_max_relative_ci95
    for name in DRIVE_GAINS:
        file_value = float(getattr(drive, name))
        prev_value = float(getattr(previous, name))
        est = fit.estimate[name] if fit is not None else math.nan
        sd = fit.std[name] if fit is not None else math.nan
        rel = Z_95 * sd / abs(est) if est else math.inf
        if not_moved_reason or not (math.isfinite(est) and est > 0.0 and rel <= threshold):
            status, value = NOT_IDENTIFIABLE, prev_value
            reason = not_moved_reason or _weak_reason(rel, threshold, est)
        else:
            status = "agrees" if _agrees(file_value, est, sd, tol) else "differs"
            value = prev_value if _agrees(prev_value, est, sd, tol) else est
            reason = ""
            if status == "differs":
                reason = f"differs from the machine file by a factor {est / file_value:.4f}"
                if value == est:
                    reason += "; the model uses the identified value"
        check = GainCheck(name, file_value, est, sd, status, value, prev_value, reason)
        out.append(check)
    return tuple(out)


@dataclass(frozen=True, slots=True)
class _AxisSeries:
    """One-step equations of one axis, stacked over stretches (moving cycles only), with what
    rebuilds the integrator ``o(k)`` for any drive gains."""

    w0: Array  # w(k), motor units
    w1: Array  # w(k+1)
    e0: Array  # u(k) - p_meas(k)
    sign: Array  # sign w(k+1)
    toff: Array  # torque feed-forward during cycle k
    s1: Array  # S1(k), S2(k) of the stretch (see _Stretch)
    s2: Array
    stretch: NDArray[np.int64]  # the equation's stretch
    means: Array  # (n_stretches, 5): mean e, w, s1, s2, i over each stretch
    total: int  # one-step equations, moving or not

    def integrator(self, g: ServoParams) -> Array:
        """``o(k)`` of the equations for gains ``g``; each stretch's start value fitted to its
        measured currents (least squares), so current noise does not enter a regressor."""
        m = self.means
        o_start = m[:, 4] - g.kv * (g.kp * m[:, 0] - m[:, 1]) - g.kiv * (g.kp * m[:, 2] - m[:, 3])
        out: Array = g.kiv * (g.kp * self.s1 - self.s2) + o_start[self.stretch]
        return out


def _axis_series(stretches: Sequence[_Stretch], zero: float) -> _AxisSeries:
    keys = ("w0", "w1", "e0", "sign", "toff", "s1", "s2")
    parts: dict[str, list[Array]] = {k: [] for k in keys}
    index: list[NDArray[np.int64]] = []
    means = np.empty((len(stretches), 5))
    total = 0
    for j, s in enumerate(stretches):
        means[j] = (s.e.mean(), s.w.mean(), s.s1.mean(), s.s2.mean(), s.i.mean())
        moving = np.abs(s.w[1:]) > zero
        total += s.w.size - 1
        parts["w0"].append(s.w[:-1][moving])
        parts["w1"].append(s.w[1:][moving])
        parts["e0"].append(s.e[:-1][moving])
        parts["sign"].append(np.sign(s.w[1:][moving]))
        parts["toff"].append(s.toff[:-1][moving])
        parts["s1"].append(s.s1[:-1][moving])
        parts["s2"].append(s.s2[:-1][moving])
        index.append(np.full(int(np.count_nonzero(moving)), j, dtype=np.int64))
    return _AxisSeries(
        **{k: np.concatenate(v) if v else np.zeros(0) for k, v in parts.items()},
        stretch=np.concatenate(index) if index else np.zeros(0, dtype=np.int64),
        means=means,
        total=total,
    )


def _residual_fn(
    series: _AxisSeries,
    drive: ServoParams,
    dt: float,
    free: list[str],
    fixed: dict[str, float],
    scale: float,
) -> Any:
    """Residuals (torques) of the one-step velocity equations; ``drive`` carries the gains."""
    o0 = series.integrator(drive)

    def fn(theta: Array) -> Array:
        v = dict(fixed)
        v.update(zip(free, theta.tolist(), strict=True))
        servo = replace(drive, jm=v["jm"], cm=v["cm"], fc=v["fc"])
        d = discretize(servo, dt)
        pred = (
            d.a[1, 1] * series.w0
            + d.a[1, 2] * o0
            + d.b[1] * series.e0
            + d.f[1] * (v["fc"] * series.sign + v["load"] - series.toff)
        )
        out: Array = (series.w1 - pred) * scale
        return out

    return fn


def _determined(
    name: str, value: float, std: float, previous: float, opts: IdentificationOptions
) -> bool:
    """Whether a mechanical parameter is identified: its 95 % half-width within the threshold
    of its value. Friction may truly be (near) zero: its half-width is judged against the larger
    of the estimate and the previous model's friction (what a plan compensates), and a value
    within its interval of zero counts as zero."""
    limit = opts.max_relative_ci95(name)
    if name == "fc":
        return value > -Z_95 * std and Z_95 * std <= limit * max(value, previous)
    return value > 0 and Z_95 * std <= limit * value


def _fit(
    series: _AxisSeries,
    drive: ServoParams,
    dt: float,
    free: list[str],
    fixed: dict[str, float],
    start: dict[str, float],
    scale: float,
    gain_cov: Array | None,
    rcond: float,
) -> tuple[dict[str, float], dict[str, float], Array, float]:
    """Least squares over ``free``; returns values, standard errors (with the drive gains'
    uncertainty ``gain_cov (3, 3)`` propagated, ``inf``: not determined), residuals (torque)
    and the condition number."""
    fn = _residual_fn(series, drive, dt, free, fixed, scale)
    x0 = np.array([start[k] for k in free])
    lower = np.array([-np.inf if k == "load" else 0.0 for k in free])
    lower[[k == "jm" for k in free]] = 1e-12
    x_scale = np.array([max(abs(start[k]), 1e-12) for k in free])
    if any(k == "load" for k in free):
        # The load's natural scale is the friction's.
        x_scale[free.index("load")] = max(abs(start["fc"]), 1e-12)
    x0 = np.clip(x0, lower + x_scale * 1e-6, np.inf)
    result = least_squares(
        fn, x0, bounds=(lower, np.full(len(free), np.inf)), x_scale=x_scale, method="trf",
        xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=200,
    )  # fmt: skip
    resid = result.fun
    jac = result.jac
    _, var, cond = _covariance(jac, resid, rcond)
    if gain_cov is not None and np.all(np.isfinite(var)):
        # Linearised: θ(g) moves by dθ/dg = -(JᵀJ)⁻¹ Jᵀ ∂r/∂g when the gains move.
        dr_dg = np.empty((resid.size, len(DRIVE_GAINS)))
        for m, name in enumerate(DRIVE_GAINS):
            g = float(getattr(drive, name))
            h = 1e-6 * g
            up = _residual_fn(series, replace(drive, **{name: g + h}), dt, free, fixed, scale)
            down = _residual_fn(series, replace(drive, **{name: g - h}), dt, free, fixed, scale)
            dr_dg[:, m] = (up(result.x) - down(result.x)) / (2.0 * h)
        sens = -np.linalg.lstsq(jac, dr_dg, rcond=None)[0]
        var = var + np.diag(sens @ gain_cov @ sens.T)
    values = dict(fixed)
    values.update(zip(free, result.x.tolist(), strict=True))
    std = {k: math.sqrt(max(float(var[j]), 0.0)) for j, k in enumerate(free)}
    return values, std, resid, cond


def identify_axis(
    axis: Axis,
    runs: Sequence[RunData],
    drive: ServoParams,
    previous: ServoParams,
    dt_s: float,
    options: IdentificationOptions | None = None,
) -> AxisIdentification:
    """Identify Kp, Kv, Kiv, then Jm, Cm, fc of one axis from ``runs``.

    Parameters
    ----------
    axis : Axis
    runs : sequence of RunData
    drive : ServoParams
        The machine file's axis: Kt and rg are taken as known, Kp, Kv, Kiv are checked against
        it.
    previous : ServoParams
        The current model of the axis: start values, and what a parameter that is not
        identifiable (or a gain that agrees with it) keeps.
    dt_s : float
        Cycle time, s.
    """
    opts = options if options is not None else IdentificationOptions()
    stretches, saturated = _stretches(axis, runs, previous, dt_s, opts)
    speed_max = max(float(np.abs(r.velocity[:, axis]).max()) for r in runs)
    series = _axis_series(stretches, opts.zero_speed_fraction * speed_max / drive.rg)
    n = series.w1.size
    prev = {k: float(getattr(previous, k)) for k in IDENTIFIED_PARAMETERS}
    prev["load"] = 0.0
    moving_fraction = n / series.total if series.total else 0.0
    not_moved = (
        f"the axis moved in {n} cycles, fewer than {opts.min_moving_samples}"
        if n < opts.min_moving_samples
        else ""
    )
    gain_fit = (
        _fit_gains(stretches, previous, opts.rank_rcond, opts.gain_bias_floor)
        if stretches
        else None
    )
    gains = _gain_checks(drive, previous, gain_fit, opts, not_moved)
    model_drive = replace(
        drive, **{g.name: g.value for g in gains}, jm=prev["jm"], cm=prev["cm"], fc=prev["fc"]
    )
    current_rms = _current_residual_rms(model_drive, stretches) if stretches else math.nan
    condition = {"gains": gain_fit.condition if gain_fit is not None else math.inf}
    if not_moved:
        return _not_identified(
            axis, n, model_drive, gains, prev, not_moved, moving_fraction, speed_max,
            current_rms, condition, saturated,
        )  # fmt: skip
    # The gains' uncertainty enters Jm, Cm, fc only where the model takes them from the fit.
    estimated = [g.value == g.estimate for g in gains]
    gain_cov = None
    if gain_fit is not None and any(estimated):
        mask = np.array(estimated, dtype=np.float64)
        gain_cov = gain_fit.cov * np.outer(mask, mask)
    pos = float(np.mean(series.sign > 0))
    both_ways = min(pos, 1.0 - pos) >= opts.both_ways_fraction
    free = ["jm", "cm", "fc"] + (["load"] if both_ways else [])
    fixed: dict[str, float] = {} if both_ways else {"load": 0.0}
    # Start at the previous model, with floors so that a zero Cm or fc can move.
    start = dict(prev)
    start["cm"] = max(start["cm"], 1e-3 * start["jm"])
    start["fc"] = max(start["fc"], 1e-6)
    # Residuals as torques: a velocity change over one cycle times -1 / F[1] (about Jm / T).
    scale = -1.0 / float(discretize(model_drive, dt_s).f[1])
    evidence: dict[str, tuple[float, float]] = {}
    values: dict[str, float] = {}
    resid = np.zeros(n)
    cond = math.inf
    for _ in range(len(IDENTIFIED_PARAMETERS) + 1):
        values, std, resid, cond = _fit(
            series, model_drive, dt_s, free, fixed, start, scale, gain_cov, opts.rank_rcond
        )
        for k in free:
            evidence[k] = (values[k], std[k])
        weak = [
            k for k in free if k != "load" and not _determined(k, values[k], std[k], prev[k], opts)
        ]
        if not weak:
            break
        for k in weak:
            free.remove(k)
            fixed[k] = prev[k]
        if not any(k in free for k in IDENTIFIED_PARAMETERS):
            break
    condition["mechanics"] = cond
    params: dict[str, Estimate] = {}
    reasons: list[str] = []
    for k in (*IDENTIFIED_PARAMETERS, "load"):
        est, sd = evidence.get(k, (math.nan, math.inf))
        if k == "load" and not both_ways:
            why = "not estimated: the axis moved one way, so d0 cannot be told from fc"
            params[k] = Estimate(k, None, math.nan, math.inf, (math.nan, math.nan), 0.0, why)
            continue
        ok = k in free
        rel = Z_95 * sd / abs(est) if est else math.inf
        why = "" if ok else _weak_reason(rel, opts.max_relative_ci95(k), est)
        if why:
            reasons.append(f"{k}: {why}")
        if ok and k == "fc":
            est = max(est, 0.0)
        params[k] = Estimate(
            name=k,
            value=est if ok else None,
            estimate=est,
            std=sd,
            ci95=(est - Z_95 * sd, est + Z_95 * sd),
            previous=prev[k],
            reason=why,
        )
    reasons += [f"{g.name}: {g.reason}" for g in gains if g.reason]
    if not both_ways:
        reasons.append("load d0 not estimated (moved one way)")
    n_weak = sum(1 for k in IDENTIFIED_PARAMETERS if k not in free) + sum(
        1 for g in gains if not g.identifiable
    )
    n_all = len(IDENTIFIED_PARAMETERS) + len(DRIVE_GAINS)
    status = "identified" if n_weak == 0 else (NOT_IDENTIFIABLE if n_weak == n_all else "partial")
    servo = replace(model_drive, **{k: values[k] for k in IDENTIFIED_PARAMETERS if k in free})
    target = (series.w1 - series.w0) * scale
    sst = float(np.sum((target - target.mean()) ** 2))
    r2 = 1.0 - float(resid @ resid) / sst if sst > 0 else math.nan
    return AxisIdentification(
        axis=axis, status=status, reason="; ".join(reasons), parameters=params, gains=gains,
        servo=servo, samples=n, moving_fraction=moving_fraction, speed_max=speed_max,
        r2=r2, residual_rms=float(np.sqrt(np.mean(resid * resid))),
        current_residual_rms_a=current_rms, condition=condition, saturated_cycles=saturated,
    )  # fmt: skip


def _not_identified(
    axis: Axis,
    samples: int,
    model_drive: ServoParams,
    gains: tuple[GainCheck, ...],
    prev: dict[str, float],
    reason: str,
    moving_fraction: float,
    speed_max: float,
    current_rms: float,
    condition: dict[str, float],
    saturated: int,
) -> AxisIdentification:
    params = {
        k: Estimate(k, None, math.nan, math.inf, (math.nan, math.nan), prev[k], reason)
        for k in (*IDENTIFIED_PARAMETERS, "load")
    }
    return AxisIdentification(
        axis=axis, status=NOT_IDENTIFIABLE, reason=reason, parameters=params, gains=gains,
        servo=model_drive, samples=samples, moving_fraction=moving_fraction,
        speed_max=speed_max, r2=math.nan, residual_rms=math.nan,
        current_residual_rms_a=current_rms, condition=condition, saturated_cycles=saturated,
    )  # fmt: skip


# ---------------------------------------------------------------------------- all axes
def following_error_fit_pct(model: Machine, runs: Sequence[RunData]) -> Array:
    """Per axis ``(5,)``: how well ``model`` (with friction) reproduces the runs' following
    error ``u - p``, ``100 (1 - |e_meas - e_sim| / |e_meas - mean e_meas|)``."""
    num = np.zeros(N_AXES)
    den = np.zeros(N_AXES)
    plant = Plant([PlantAxis(servo=p, friction=True) for p in model.servo], model.cycle_time_s)
    for run in runs:
        trace = plant.simulate(run.command, q0=run.position[0])
        e_meas = run.command - run.position
        e_sim = run.command - trace.position
        num += np.sum((e_meas - e_sim) ** 2, axis=0)
        den += np.sum((e_meas - e_meas.mean(axis=0)) ** 2, axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        fit = 100.0 * (1.0 - np.sqrt(num) / np.sqrt(den))
    return np.where(den > 0, fit, np.nan)


def identify(
    machine_file: Machine,
    runs: Sequence[RunData],
    previous: Machine | None = None,
    options: IdentificationOptions | None = None,
) -> Identification:
    """Identify every axis of a machine from ``runs``.

    Parameters
    ----------
    machine_file : Machine
        The machine file: its drive gains are taken as known (and checked).
    runs : sequence of RunData
        Contiguous stretches of stored runs on this machine.
    previous : Machine, optional
        The model in use (a promoted version); default the machine file. Start values and the
        values that parameters which are not identifiable keep.
    options : IdentificationOptions, optional

    Raises
    ------
    IdentificationError
        No runs, or runs too short.
    """
    opts = options if options is not None else IdentificationOptions()
    prev = previous if previous is not None else machine_file
    usable = [r for r in runs if r.cycles >= 3]
    if not usable:
        raise IdentificationError("no stored samples to identify from")
    dt = machine_file.cycle_time_s
    axes = tuple(
        identify_axis(axis, usable, machine_file.servo[axis], prev.servo[axis], dt, opts)
        for axis in Axis
    )
    model = model_with_servo(machine_file, [a.servo for a in axes])
    before = following_error_fit_pct(prev, usable)
    after = following_error_fit_pct(model, usable)
    fit = {
        name: {"previous": _round_or_none(b), "identified": _round_or_none(a)}
        for name, b, a in zip(AXIS_NAMES, before.tolist(), after.tolist(), strict=True)
    }
    sources = tuple(dict.fromkeys(r.source for r in usable if r.source))
    return Identification(
        axes=axes,
        model=model,
        following_error_fit_pct=fit,
        sources=sources,
        cycles=sum(r.cycles for r in usable),
        options=opts,
    )


def _round_or_none(x: float) -> float | None:
    return round(x, 3) if math.isfinite(x) else None
