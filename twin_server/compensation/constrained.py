"""Constrained pre-compensation: commands that make the twin's model follow the interpolated path
with the command limits (velocity, acceleration, jerk per axis) as hard constraints, rest to rest.

Per axis the command stream is the output of a jerk-driven triple integrator, so every limit of
:mod:`shared.command_limits` is a bound on a state or on the input, and the servo model
(Eq. 2, the same ZOH matrices as MPCC's Eq. 9-10) is driven by it. The commands minimise the
squared tracking error of the model's axis position over the whole path (or over receding
windows of it) plus a small jerk term: a sparse, banded QP per axis. Coulomb friction is
cancelled by a drive torque offset (friction feed-forward at the sign of the model's planned
velocity, switched at the reversal cycle); what it leaves is a known load of the QP, read off a
simulation of the model with friction and iterated to a fixed point (docs/model.md,
"Constrained pre-compensation").
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numba
import numpy as np
import piqp  # type: ignore[import-untyped]  # no stubs or py.typed marker
import scipy.sparse as sp
from numpy.typing import NDArray

from shared.axes import N_AXES
from shared.command_limits import CommandLimits, LimitUsage, limit_usage
from shared.errors import ContourTwinError
from shared.machine import Machine
from shared.plant import PlantTrace
from shared.servo import DiscreteServo, ServoParams, discretize
from shared.validate import as_float_array

Array = NDArray[np.float64]
N_POSE = 6
N_STATE = 6
"""States per cycle and axis: command q, its velocity V and acceleration A (backward finite
differences), servo position p, motor velocity w, velocity-loop integrator o."""

SOLVERS = ("pdas", "piqp")
_TERMINAL_WEIGHT = 1e10
"""Penalty (scaled units) that puts the last window at rest: residual ~1e-10 µm."""
_PDAS_TOL_FEAS = 1e-9
_PDAS_TOL_MU = 1e-9
_PIQP_KKT = "sparse_multistage"


class ConstrainedError(ContourTwinError, ValueError):
    """Invalid settings or inputs of constrained pre-compensation, or a QP that failed."""


@dataclass(frozen=True, slots=True)
class ConstrainedSettings:
    """Settings of :func:`compensate_constrained`.

    Attributes
    ----------
    delay_cycles : int
        The model follows the reference delayed by this many cycles, ``p(k) ≈ r(k - D)``
        (all axes alike, so the tool stays on the path). 0 (default): it follows the
        reference in time and the anticipation comes from the standstill lead-in instead, so
        the tool is where ``pose_ref`` says and learned offsets stay aligned with the cycles.
    lead_in_cycles : int
        Standstill the caller pads before the path: the commands may start moving this early.
    settle_cycles : int
        Standstill the caller pads after the path (plus ``delay_cycles``): the model settles on
        the last point while the commands come to rest there.
    position_unit_m : float
        Tracking errors enter the cost in this unit (1 µm); a rotary axis' error in rad is
        weighted as its tool-tip displacement ``L θ``.
    jerk_weight : float
        Weight of the squared jerk (in units of the jerk limit) against the squared tracking
        error (in ``position_unit_m``) per cycle; keeps the commands smooth where the tracking
        leaves them free.
    limit_margin : float
        The QP is solved with the limits scaled by ``1 - limit_margin``, so the solver's
        tolerance never shows as a violation.
    solver : str
        ``"pdas"`` (default: primal-dual active set over Riccati recursions, exact at its
        fixed point, with ``"piqp"`` as the fallback when it does not converge) or ``"piqp"``
        (sparse proximal interior point, multistage KKT factorisation; the reference).
    pdas_max_iter : int
        Active-set iterations at most per QP before the piqp fallback.
    eps : float
        Absolute and relative tolerance of the solver (scaled units: µm, limits ~1).
    max_iter : int
        Interior-point iterations at most per QP.
    friction_iterations : int
        Rounds of QP + model simulation with friction at most (the first round assumes the
        torque offset cancels friction exactly).
    friction_tolerance : float
        Stop once the model's predicted positions (with friction) change between rounds by
        less than this many ``position_unit_m`` (the effect of the residual friction, not its
        torque: below the deadband it may flip between cycles without moving the axis).
    feedforward_deadband : float
        The friction feed-forward is off while the model's planned axis speed is below this
        fraction of the velocity limit (standstill, the settling after the path): there the
        axis is left to stick, and the QP compensates the friction that acts.
    window_cycles : int
        Paths longer than this are solved in receding windows of this many cycles.
    commit_cycles : int
        Cycles of each window that are kept (the rest is look-ahead, re-solved in the next
        window from the committed state).
    """

    delay_cycles: int = 0
    lead_in_cycles: int = 40
    settle_cycles: int = 60
    position_unit_m: float = 1e-6
    jerk_weight: float = 1e-4
    limit_margin: float = 1e-6
    solver: str = "pdas"
    pdas_max_iter: int = 25
    eps: float = 1e-8
    max_iter: int = 200
    friction_iterations: int = 3
    friction_tolerance: float = 0.05
    feedforward_deadband: float = 1e-4
    window_cycles: int = 1200
    commit_cycles: int = 900

    def __post_init__(self) -> None:
        for name in ("delay_cycles", "lead_in_cycles", "settle_cycles"):
            value = getattr(self, name)
            if not 0 <= value <= 10_000:
                raise ConstrainedError(f"{name}: expected 0..10000 cycles, got {value}")
        for name in ("position_unit_m", "eps"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConstrainedError(f"{name}: expected a finite value > 0, got {value}")
        if not (math.isfinite(self.jerk_weight) and self.jerk_weight > 0):
            raise ConstrainedError(f"jerk_weight: expected > 0, got {self.jerk_weight}")
        if not 0 <= self.limit_margin < 0.1:
            raise ConstrainedError(f"limit_margin: expected 0 .. 0.1, got {self.limit_margin}")
        if self.solver not in SOLVERS:
            raise ConstrainedError(f"solver: expected one of {SOLVERS}, got {self.solver!r}")
        if not 1 <= self.pdas_max_iter <= 1000:
            raise ConstrainedError(f"pdas_max_iter: expected 1..1000, got {self.pdas_max_iter}")
        if not 1 <= self.max_iter <= 10_000:
            raise ConstrainedError(f"max_iter: expected 1..10000, got {self.max_iter}")
        if not 1 <= self.friction_iterations <= 50:
            raise ConstrainedError(
                f"friction_iterations: expected 1..50, got {self.friction_iterations}"
            )
        if not (math.isfinite(self.friction_tolerance) and self.friction_tolerance > 0):
            raise ConstrainedError(
                f"friction_tolerance: expected > 0, got {self.friction_tolerance}"
            )
        if not 0 <= self.feedforward_deadband < 1:
            raise ConstrainedError(
                f"feedforward_deadband: expected 0 .. 1, got {self.feedforward_deadband}"
            )
        if not 64 <= self.commit_cycles <= self.window_cycles - 64:
            raise ConstrainedError(
                "commit_cycles: expected 64 <= commit_cycles <= window_cycles - 64, got "
                f"{self.commit_cycles} of {self.window_cycles}"
            )
        if self.window_cycles > 200_000:
            raise ConstrainedError(f"window_cycles: expected <= 200000, got {self.window_cycles}")


@dataclass(frozen=True, eq=False)
class ConstrainedCompensation:
    """Result of :func:`compensate_constrained`, arrays ``(n, 5)``.

    Attributes
    ----------
    u_r : ndarray
        Position commands, within ``limits``, from rest at ``u_m[0]`` to rest at ``u_m[-1]``.
    torque_offset : ndarray
        Drive torque feed-forward per cycle, motor side (N or N m), added to the drive torque.
    predicted : PlantTrace
        The twin's model with friction on ``u_r`` and ``torque_offset``.
    usage : LimitUsage
        Limit usage of ``u_r``.
    solve_s : float
        Wall-clock time of the whole computation, s.
    qp_solves : int
        QPs solved (axes x windows x friction rounds).
    qp_iterations : int
        Solver iterations over all QPs (active-set or interior-point).
    converged : bool
        Every QP solved and every friction fixed point reached within its tolerance.
    status : str
        ``"solved"``, or what went wrong first (``"friction not converged: axis C"``).
    fallbacks : int
        QPs the active-set solver left to piqp (did not converge).
    """

    u_r: Array
    torque_offset: Array
    predicted: PlantTrace
    usage: LimitUsage
    solve_s: float
    qp_solves: int
    qp_iterations: int
    converged: bool
    status: str
    fallbacks: int = 0


@dataclass(frozen=True, eq=False)
class ConstrainedChunk:
    """One committed piece of a streamed compensation: rows ``start .. start + len``."""

    start: int
    u_r: Array
    torque_offset: Array
    position: Array
    velocity: Array
    current: Array


def lead_cycles(
    model: Machine, limits: CommandLimits, settings: ConstrainedSettings | None = None
) -> tuple[int, int]:
    """Standstill cycles ``(before, after)`` the caller pads around the path.

    Before: ``lead_in_cycles``, but at least the slowest axis' following lag ``1/(Kp rg)``
    plus the time its command needs to reach full acceleration (``a_max / j_max``): the command
    must run ahead of the reference by about the lag. After: ``settle_cycles`` plus the delay,
    and at least as much as before (the model settles on the last point).
    """
    s = settings if settings is not None else ConstrainedSettings()
    dt = model.cycle_time_s
    lag = max(1.0 / (p.kp * p.rg) for p in model.servo)
    ramp = float(np.max(limits.array("acceleration") / limits.array("jerk")))
    need = math.ceil((lag + ramp) / dt)
    before = max(s.lead_in_cycles, need)
    after = max(s.settle_cycles, need) + s.delay_cycles
    return before, after


class _AxisModel:
    """One axis prepared once: ZOH matrices, scaled QP blocks, limits, friction."""

    def __init__(
        self,
        servo: DiscreteServo,
        params: object,
        v_max: float,
        a_max: float,
        j_max: float,
        unit: float,
        dt: float,
        friction: bool,
    ) -> None:
        p = params
        self.a = servo.a
        self.b = servo.b
        self.f = servo.f
        self.dt = dt
        self.unit = unit
        self.kp = float(p.kp)  # type: ignore[attr-defined]
        self.kv = float(p.kv)  # type: ignore[attr-defined]
        self.kiv_dt = float(p.kiv) * dt  # type: ignore[attr-defined]
        self.kt = float(p.kt)  # type: ignore[attr-defined]
        self.rg = float(p.rg)  # type: ignore[attr-defined]
        jm = float(p.jm)  # type: ignore[attr-defined]
        self.fc = float(p.fc) if friction else 0.0  # type: ignore[attr-defined]
        self.v_max = v_max
        self.a_max = a_max
        self.j_max = j_max
        # Scaled units: time in cycles, positions in `unit`; servo w such that rg w dt is in
        # `unit`, o (current) such that it accelerates the axis by unit/dt² (entries ~1).
        self.v_unit = unit / dt
        self.a_unit = unit / dt**2
        self.j_unit = unit / dt**3
        s_servo = np.array([unit, unit / (self.rg * dt), jm * unit / (self.rg * dt**2 * self.kt)])
        a_t = self.a * s_servo[None, :] / s_servo[:, None]
        b_t = self.b * unit / s_servo
        m = np.zeros((N_STATE, N_STATE))
        m[:3, :3] = [[1.0, 1.0, 1.0], [0.0, 1.0, 1.0], [0.0, 0.0, 1.0]]
        m[3:, 0] = b_t
        m[3:, 3:] = a_t
        self.m_t = m
        self.n_t = np.array([1.0, 1.0, 1.0, 0.0, 0.0, 0.0])
        self.s_servo = s_servo


def _dynamics_pattern(ax: _AxisModel, m: int) -> sp.csc_matrix:
    """Equality rows of the dynamics ``x(k+1) - M x(k) - N j(k) = 0`` and ``x(0) = x0``
    (``6 m`` rows) over the stage-wise variables ``[x0, j0, x1, j1, ..., x_{m-1}]``."""
    nv = 7 * m - 1
    rows: list[NDArray[np.int64]] = []
    cols: list[NDArray[np.int64]] = []
    vals: list[Array] = []
    # x(0) = x0
    rows.append(np.arange(6, dtype=np.int64))
    cols.append(np.arange(6, dtype=np.int64))
    vals.append(np.ones(6))
    k = np.arange(m - 1, dtype=np.int64)
    base_row = 6 + 6 * k
    for i in range(N_STATE):
        rows.append(base_row + i)
        cols.append(7 * (k + 1) + i)
        vals.append(np.ones(m - 1))
        for col in range(N_STATE):
            if ax.m_t[i, col] != 0.0:
                rows.append(base_row + i)
                cols.append(7 * k + col)
                vals.append(np.full(m - 1, -ax.m_t[i, col]))
        if ax.n_t[i] != 0.0:
            rows.append(base_row + i)
            cols.append(7 * k + 6)
            vals.append(np.full(m - 1, -ax.n_t[i]))
    r = np.concatenate(rows).astype(np.int64)
    c = np.concatenate(cols).astype(np.int64)
    v = np.concatenate(vals)
    return sp.csc_matrix((v, (r, c)), shape=(6 * m, nv))


@numba.njit(cache=True, nogil=True)
def _linear_sim(a, b, f, u, d, x0):  # type: ignore[no-untyped-def]  # pragma: no cover - compiled
    """States ``(m + 1, 3)`` of ``x(k+1) = A x + B u(k) + F d(k)`` from ``x0``."""
    m = u.shape[0]
    x = np.empty((m + 1, 3))
    x[0] = x0
    for k in range(m):
        for i in range(3):
            x[k + 1, i] = (
                a[i, 0] * x[k, 0] + a[i, 1] * x[k, 1] + a[i, 2] * x[k, 2] + b[i] * u[k]
                + f[i] * d[k]
            )  # fmt: skip
    return x


@numba.njit(cache=True, nogil=True)
def _friction_sim(a, b, f, kp, kv, kiv_dt, kt, fc, u, tau, x0):  # type: ignore[no-untyped-def]  # pragma: no cover - compiled
    """The plant's per-cycle friction model (shared/plant.py, no quantisation, no load) with a
    drive torque offset ``tau``: states ``(m + 1, 3)``, the friction torque of each cycle (the
    holding torque while stuck) and whether the axis was held (stuck) in it."""
    m = u.shape[0]
    x = np.empty((m + 1, 3))
    tf_out = np.zeros(m)
    held = np.zeros(m, dtype=np.bool_)
    x[0] = x0
    cap = -f[1] * fc
    for k in range(m):
        p = x[k, 0]
        w = x[k, 1]
        o = x[k, 2]
        d = -tau[k]
        if w == 0.0 and cap > 0.0:
            e = kp * (u[k] - p)
            o_n = o + kiv_dt * e
            drive = kt * (kv * e + o_n) - d
            if abs(drive) <= fc:
                x[k + 1, 0] = p
                x[k + 1, 1] = 0.0
                x[k + 1, 2] = o_n
                tf_out[k] = drive
                held[k] = True
                continue
        p_n = a[0, 0] * p + a[0, 1] * w + a[0, 2] * o + b[0] * u[k] + f[0] * d
        w_n = a[1, 0] * p + a[1, 1] * w + a[1, 2] * o + b[1] * u[k] + f[1] * d
        o_n = a[2, 0] * p + a[2, 1] * w + a[2, 2] * o + b[2] * u[k] + f[2] * d
        tf = 0.0
        if cap > 0.0:
            if w_n > cap:
                tf = fc
            elif w_n < -cap:
                tf = -fc
            else:
                tf = w_n / -f[1]
            p_n += f[0] * tf
            w_n += f[1] * tf
            o_n += f[2] * tf
        x[k + 1, 0] = p_n
        x[k + 1, 1] = w_n
        x[k + 1, 2] = o_n
        tf_out[k] = tf
    return x, tf_out, held


@numba.njit(cache=True, nogil=True)
def _congruence(pn, m, work, out):  # type: ignore[no-untyped-def]  # pragma: no cover - compiled
    """``out = m^T pn m`` for 6x6 ``pn`` (symmetric) and ``m``; ``work`` holds ``pn m``."""
    for i in range(6):
        for j in range(6):
            acc = 0.0
            for n in range(6):
                acc += pn[i, n] * m[n, j]
            work[i, j] = acc
    for i in range(6):
        for j in range(i, 6):
            acc = 0.0
            for n in range(6):
                acc += m[n, i] * work[n, j]
            out[i, j] = acc
            out[j, i] = acc


@numba.njit(cache=True, nogil=True)
def _pdas_lq(  # type: ignore[no-untyped-def]  # pragma: no cover - compiled
    a, b, rw, qp, r, lo, hi, lvl, dval, wterm, target, max_iter, tol_feas, tol_mu, P, s, x, u, mu
):
    """Primal-dual active set over Riccati recursions for one axis' LQ problem (in place).

    Stages ``x (m, 6)`` from ``x(0) = 0``, inputs ``u (m - 1,)`` (jerk); stage cost
    ``(x3)^2 + qp x3`` (tracking, the 1/2-form's Q = 2), input cost ``rw/2 u^2 + r u``, a
    terminal penalty ``wterm/2 |x[:3] - target|^2``; per transition k three boxes
    ``lo[k, c] <= u + D_c x(k) <= hi[k, c]``: c = 0 the jerk, 1 the acceleration A(k+1),
    2 the velocity V(k+1) (``D_c`` = ones on states 3-c .. 2). ``lvl[k]`` is the active box of
    transition k (-1: none) at ``dval[k]``, a warm start on entry and the final set on exit; an
    active box pins the input (``u = d - D x``), so the recursion stays a Riccati one.
    Returns ``(status, iterations)``: 0 converged (KKT holds: feasible to ``tol_feas`` of each
    range, multipliers of the bound's sign to ``tol_mu``), 1 not converged in ``max_iter``."""
    m = qp.shape[0]
    kgain = np.empty((m, 6))
    kff = np.empty(m)
    pi = np.empty(6)
    pn = np.empty(6)
    ab = np.empty((6, 6))
    pab = np.empty((6, 6))
    pb = np.empty(6)
    g = np.empty(6)
    t6 = np.empty(6)
    start = m - 2
    status = 1
    it = 0
    for it in range(1, max_iter + 1):  # noqa: B007 - returned
        # backward Riccati from transition `start` (stages after it unchanged)
        if start == m - 2:
            for i in range(6):
                for j in range(6):
                    P[m - 1, i, j] = 0.0
                s[m - 1, i] = 0.0
            P[m - 1, 3, 3] = 2.0
            s[m - 1, 3] = qp[m - 1]
            for i in range(3):
                P[m - 1, i, i] += wterm
                s[m - 1, i] -= wterm * target[i]
        for k in range(start, -1, -1):
            L = lvl[k]
            Pn = P[k + 1]
            sn = s[k + 1]
            if L < 0:
                for i in range(6):
                    acc = 0.0
                    for j in range(6):
                        acc += Pn[i, j] * b[j]
                    pb[i] = acc
                h = rw
                bs = 0.0
                for i in range(6):
                    h += b[i] * pb[i]
                    bs += b[i] * sn[i]
                for i in range(6):
                    acc = 0.0
                    for j in range(6):
                        acc += a[j, i] * pb[j]
                    g[i] = acc
                for i in range(6):
                    kgain[k, i] = -g[i] / h
                kf = -(r[k] + bs) / h
                kff[k] = kf
                _congruence(Pn, a, pab, P[k])
                for i in range(6):
                    for j in range(i, 6):
                        v = P[k, i, j] - g[i] * g[j] / h
                        P[k, i, j] = v
                        P[k, j, i] = v
                P[k, 3, 3] += 2.0
                for i in range(6):
                    acc = 0.0
                    for j in range(6):
                        acc += a[j, i] * sn[j]
                    s[k, i] = acc + g[i] * kf
                s[k, 3] += qp[k]
            else:
                d = dval[k]
                # abar = a - b D^T, D = ones on 3-L .. 2
                for i in range(6):
                    for j in range(6):
                        ab[i, j] = a[i, j]
                for j in range(3 - L, 3):
                    for i in range(6):
                        ab[i, j] -= b[i]
                _congruence(Pn, ab, pab, P[k])
                for i in range(3 - L, 3):
                    for j in range(3 - L, 3):
                        P[k, i, j] += rw
                P[k, 3, 3] += 2.0
                # s + P c, c = b d
                for i in range(6):
                    acc = sn[i]
                    for j in range(6):
                        acc += Pn[i, j] * b[j] * d
                    t6[i] = acc
                for i in range(6):
                    acc = 0.0
                    for j in range(6):
                        acc += ab[j, i] * t6[j]
                    s[k, i] = acc
                s[k, 3] += qp[k]
                rr = rw * d + r[k]
                for i in range(3 - L, 3):
                    s[k, i] -= rr
        # forward
        for i in range(6):
            x[0, i] = 0.0
        for k in range(m - 1):
            L = lvl[k]
            if L < 0:
                acc = kff[k]
                for i in range(6):
                    acc += kgain[k, i] * x[k, i]
            else:
                acc = dval[k]
                for i in range(3 - L, 3):
                    acc -= x[k, i]
            u[k] = acc
            for i in range(6):
                v = b[i] * acc
                for j in range(6):
                    v += a[i, j] * x[k, j]
                x[k + 1, i] = v
        # adjoint and multipliers
        for i in range(6):
            pi[i] = 0.0
        pi[3] = 2.0 * x[m - 1, 3] + qp[m - 1]
        for i in range(3):
            pi[i] += wterm * (x[m - 1, i] - target[i])
        for k in range(m - 2, -1, -1):
            L = lvl[k]
            bp = 0.0
            for i in range(6):
                bp += b[i] * pi[i]
            mk = 0.0
            if L >= 0:
                mk = -(rw * u[k] + r[k] + bp)
            mu[k] = mk
            for i in range(6):
                acc = 0.0
                for j in range(6):
                    acc += a[j, i] * pi[j]
                pn[i] = acc
            pn[3] += 2.0 * x[k, 3] + qp[k]
            if L >= 0:
                for i in range(3 - L, 3):
                    pn[i] += mk
            for i in range(6):
                pi[i] = pn[i]
        # active-set update (PDAS): keep an active constraint whose multiplier has the sign of
        # its bound, activate a violated one (at most one per transition: the most violated).
        changed = -1
        for k in range(m - 2, -1, -1):
            L = lvl[k]
            keep = -1
            if L >= 0:
                ok = mu[k] >= -tol_mu if dval[k] >= hi[k, L] else mu[k] <= tol_mu
                if ok:
                    keep = L
            best = -1
            worst = 0.0
            bval = 0.0
            for c in range(3):
                if c == keep:
                    continue
                gv = u[k]
                for i in range(3 - c, 3):
                    gv += x[k, i]
                span = hi[k, c] - lo[k, c]
                over = (gv - hi[k, c]) / span
                under = (lo[k, c] - gv) / span
                if over > tol_feas or under > tol_feas:
                    viol = max(over, under)
                    if viol > worst:
                        worst = viol
                        best = c
                        bval = hi[k, c] if over > under else lo[k, c]
            new = keep
            newd = dval[k]
            if best >= 0:
                new = best
                newd = bval
            if new != L or (new >= 0 and newd != dval[k]):
                lvl[k] = new
                dval[k] = newd
                if changed < 0:
                    changed = k
        if changed < 0:
            status = 0
            break
        start = changed
    return status, it


@dataclass
class _AxisState:
    """Where one axis stands at a window's first cycle s (already committed): the commands of
    cycles s-3 .. s (rest history before the path) and the model's servo state ``[p, w, o]`` at
    the start of cycle s."""

    q_hist: Array  # (4,)
    servo: Array  # (3,)


@dataclass(frozen=True)
class _QpResult:
    q: Array
    iterations: int
    ok: bool
    status: str
    active: tuple[NDArray[np.int64], Array] | None = None  # PDAS active set (warm start)
    fallback: bool = False


def _solve_axis_qp(
    ax: _AxisModel,
    pattern: Callable[[], sp.csc_matrix],
    q_nom: Array,
    ref: Array,
    load: Array,
    state: _AxisState,
    q_end: float | None,
    settings: ConstrainedSettings,
    active: tuple[NDArray[np.int64], Array] | None = None,
) -> _QpResult:
    """The QP of one axis over one window of ``m`` cycles (deviations from ``q_nom``).

    Variables per cycle: ``δx = [δq, δV, δA, δp, δw, δo]`` (scaled) and the jerk ``δj``;
    cycle 0 of the window is committed (``state``), so ``δx(0) = 0``. ``q_nom (m + 3,)``: its
    first four entries are replaced by the committed history, the rest are the nominal
    commands of cycles 1 .. m-1 (the interpolated ones, within the limits); ``ref (m,)`` the
    positions the model should take; ``load (m,)`` the known load torque. With ``q_end`` the
    window ends at rest there. ``active``: a warm start of the active set (PDAS).
    """
    m = ref.shape[0]
    dt = ax.dt
    qn = q_nom.copy()
    qn[:4] = state.q_hist
    v_n = np.diff(qn) / dt  # v_n[i] = V at sample i + 1 of qn
    a_n = np.diff(v_n) / dt
    j_n = np.diff(a_n) / dt
    # Stage k (window cycle k) is qn[k + 3]: V_nom(k) = v_n[k + 2], A_nom(k) = a_n[k + 1].
    vk = v_n[2:]
    ak = a_n[1:]
    jk = j_n[1:]  # jerk of the transition k -> k + 1, k = 0 .. m - 2
    servo_nom = _linear_sim(ax.a, ax.b, ax.f, qn[3:], load, state.servo)
    p_nom = servo_nom[:m, 0]
    nv = 7 * m - 1
    scale = 1.0 - settings.limit_margin
    inf = np.inf
    lo = np.full(nv, -inf)
    hi = np.full(nv, inf)
    st = 7 * np.arange(1, m)
    lo[st + 1] = (-ax.v_max * scale - vk[1:]) / ax.v_unit
    hi[st + 1] = (ax.v_max * scale - vk[1:]) / ax.v_unit
    lo[st + 2] = (-ax.a_max * scale - ak[1:]) / ax.a_unit
    hi[st + 2] = (ax.a_max * scale - ak[1:]) / ax.a_unit
    jj = 7 * np.arange(m - 1) + 6
    lo[jj] = (-ax.j_max * scale - jk) / ax.j_unit
    hi[jj] = (ax.j_max * scale - jk) / ax.j_unit
    # Cost: sum (δp + (p_nom - ref)/unit)² + ρ sum ((j_nom + δj j_unit)/j_max)².
    err = (p_nom - ref) / ax.unit
    kappa = ax.j_unit / ax.j_max
    rho = settings.jerk_weight
    pdiag = np.zeros(nv)
    c = np.zeros(nv)
    pp = 7 * np.arange(m) + 3
    pdiag[pp] = 2.0
    c[pp] = 2.0 * err
    pdiag[jj] = 2.0 * rho * kappa**2
    c[jj] = 2.0 * rho * kappa * jk / ax.j_max
    if settings.solver == "pdas" and m >= 8:
        res = _solve_pdas(ax, m, lo, hi, err, jk, rho, kappa, qn, vk, ak, q_end, settings, active)
        if res is not None:
            return res
        fallback = True
    else:
        fallback = False
    beq = np.zeros(6 * m)  # dynamics and δx(0) = 0
    a_eq = pattern()
    if q_end is not None:
        term = sp.csc_matrix(
            (np.ones(3), (np.arange(3), 7 * (m - 1) + np.arange(3))), shape=(3, nv)
        )
        a_eq = sp.vstack([a_eq, term], format="csc")
        beq = np.concatenate(
            [beq, [(q_end - qn[-1]) / ax.unit, -vk[-1] / ax.v_unit, -ak[-1] / ax.a_unit]]
        )
    solver = piqp.SparseSolver()
    solver.settings.verbose = False
    solver.settings.eps_abs = settings.eps
    solver.settings.eps_rel = settings.eps
    solver.settings.max_iter = settings.max_iter
    solver.settings.kkt_solver = getattr(piqp.KKTSolver, _PIQP_KKT)
    # The tracking cost reaches 1e6 (µm²) where the limits bind: scale it with the problem.
    solver.settings.preconditioner_scale_cost = True
    solver.setup(sp.diags(pdiag, format="csc"), c, a_eq, beq, None, None, None, lo, hi)
    status = solver.solve()
    if status == piqp.PIQP_MAX_ITER_REACHED:
        # A hard window (limits far from binding after a jerk-limit change, say) can need more
        # interior-point steps: once more, longer and ten times looser. The plan's limit usage
        # is checked downstream of this, so a looser optimum cannot pass a limit unnoticed.
        solver.settings.max_iter = 5 * settings.max_iter
        solver.settings.eps_abs = 10.0 * settings.eps
        solver.settings.eps_rel = 10.0 * settings.eps
        status = solver.solve()
    ok = status == piqp.PIQP_SOLVED
    x = np.asarray(solver.result.x)
    q = qn[3:] + ax.unit * x[7 * np.arange(m)]
    return _QpResult(
        q=q, iterations=int(solver.result.info.iter), ok=ok, status=str(status), fallback=fallback
    )


def _solve_pdas(
    ax: _AxisModel,
    m: int,
    lo: Array,
    hi: Array,
    err: Array,
    jk: Array,
    rho: float,
    kappa: float,
    qn: Array,
    vk: Array,
    ak: Array,
    q_end: float | None,
    settings: ConstrainedSettings,
    active: tuple[NDArray[np.int64], Array] | None,
) -> _QpResult | None:
    """The QP of :func:`_solve_axis_qp` by :func:`_pdas_lq` (its bounds ``lo``, ``hi`` in the
    stage-wise layout), or None if the active set did not settle (then piqp solves it).

    Same cost; the terminal rest is a penalty of ``_TERMINAL_WEIGHT`` instead of an equality
    (the caller sets the last samples exactly, as for piqp's tolerance)."""
    st = 7 * np.arange(1, m)
    jj = 7 * np.arange(m - 1) + 6
    box_lo = np.empty((m - 1, 3))
    box_hi = np.empty((m - 1, 3))
    box_lo[:, 0] = lo[jj]
    box_hi[:, 0] = hi[jj]
    box_lo[:, 1] = lo[st + 2]
    box_hi[:, 1] = hi[st + 2]
    box_lo[:, 2] = lo[st + 1]
    box_hi[:, 2] = hi[st + 1]
    if active is not None and active[0].shape[0] == m - 1:
        lvl = active[0].copy()
        dval = active[1].copy()
        # a warm start is a guess: re-pin each active box at its (possibly moved) bound
        rows = np.nonzero(lvl >= 0)[0]
        at_hi = dval[rows] >= box_hi[rows, lvl[rows]] - 1e-12 * np.abs(box_hi[rows, lvl[rows]])
        dval[rows] = np.where(at_hi, box_hi[rows, lvl[rows]], box_lo[rows, lvl[rows]])
    else:
        lvl = np.full(m - 1, -1, dtype=np.int64)
        dval = np.zeros(m - 1)
    target = np.zeros(3)
    wterm = 0.0
    if q_end is not None:
        target[:] = ((q_end - qn[-1]) / ax.unit, -vk[-1] / ax.v_unit, -ak[-1] / ax.a_unit)
        wterm = _TERMINAL_WEIGHT
    p_mat = np.empty((m, N_STATE, N_STATE))
    s_vec = np.empty((m, N_STATE))
    x = np.empty((m, N_STATE))
    u = np.empty(m - 1)
    mu = np.empty(m - 1)
    status, iterations = _pdas_lq(
        ax.m_t, ax.n_t, 2.0 * rho * kappa**2, 2.0 * err, 2.0 * rho * kappa * jk / ax.j_max,
        box_lo, box_hi, lvl, dval, wterm, target, settings.pdas_max_iter, _PDAS_TOL_FEAS,
        _PDAS_TOL_MU, p_mat, s_vec, x, u, mu,
    )  # fmt: skip
    if status != 0:
        return None
    q = qn[3:] + ax.unit * x[:, 0]
    return _QpResult(q=q, iterations=int(iterations), ok=True, status="solved", active=(lvl, dval))


@dataclass
class _WindowResult:
    q: Array  # (m,)
    tau: Array  # (m,)
    servo: Array  # (m + 1, 3) model states at the start of each cycle
    solves: int
    iterations: int
    ok: bool
    converged: bool
    status: str
    fallbacks: int = 0
    active: tuple[NDArray[np.int64], Array] | None = None


def _axis_window(
    ax: _AxisModel,
    pattern: Callable[[], sp.csc_matrix],
    q_nom: Array,
    ref: Array,
    state: _AxisState,
    q_end: float | None,
    settings: ConstrainedSettings,
    active: tuple[NDArray[np.int64], Array] | None = None,
) -> _WindowResult:
    """One axis over one window: QP, friction feed-forward, model with friction, repeated until
    the friction the feed-forward leaves (a known load of the next QP) settles. Each round's
    active set warm-starts the next; a round whose load equals the last one's would repeat its
    QP exactly, so the fixed point is reached without it."""
    m = ref.shape[0]
    load = np.zeros(m)
    previous: Array | None = None
    solves = 0
    iterations = 0
    fallbacks = 0
    deadband = settings.feedforward_deadband * ax.v_max / ax.rg
    for _ in range(settings.friction_iterations):
        res = _solve_axis_qp(ax, pattern, q_nom, ref, load, state, q_end, settings, active)
        solves += 1
        iterations += res.iterations
        fallbacks += int(res.fallback)
        if res.active is not None:
            active = res.active
        if not res.ok:
            servo = _linear_sim(ax.a, ax.b, ax.f, res.q, load, state.servo)
            return _WindowResult(
                res.q, np.zeros(m), servo, solves, iterations, False, False, res.status, fallbacks
            )
        q = res.q
        if ax.fc == 0.0:
            servo = _linear_sim(ax.a, ax.b, ax.f, q, load, state.servo)
            return _WindowResult(
                q, np.zeros(m), servo, solves, iterations, True, True, "solved", fallbacks, active
            )
        lin = _linear_sim(ax.a, ax.b, ax.f, q, load, state.servo)
        w_next = lin[1:, 1]
        # Friction feed-forward at the sign of the planned end-of-cycle velocity: then the
        # plant's friction (evaluated at the end-of-step velocity) equals it and cancels.
        tau = np.where(np.abs(w_next) > deadband, ax.fc * np.sign(w_next), 0.0)
        servo, friction, held = _friction_sim(
            ax.a, ax.b, ax.f, ax.kp, ax.kv, ax.kiv_dt, ax.kt, ax.fc, q, tau, state.servo
        )
        # A held (stuck) cycle's torque is whatever the drive exerts, anywhere in [-fc, fc]:
        # fed back as a load, the QP would push against its own push. Such cycles only occur
        # below the deadband speed, so the linear prediction there is off by less than that.
        new_load = np.where(held, 0.0, friction - tau)
        # First round: the QP assumed no load, so compare with the linear prediction.
        reference = lin[:, 0] if previous is None else previous
        change = float(np.max(np.abs(servo[:, 0] - reference))) / ax.unit
        previous = servo[:, 0]
        repeat = np.array_equal(new_load, load)
        load = new_load
        if change <= settings.friction_tolerance or repeat:
            return _WindowResult(
                q, tau, servo, solves, iterations, True, True, "solved", fallbacks, active
            )
    return _WindowResult(
        q, tau, servo, solves, iterations, True, False, "friction not converged", fallbacks, active
    )


def _resimulate_end(
    ax: _AxisModel, res: _WindowResult, q: Array, state: _AxisState
) -> _WindowResult:
    """``res`` with the offset of the last three cycles (commands at rest) set to 0 and the
    model with friction run again, so the prediction stays the plant's run."""
    tau = res.tau.copy()
    tau[-3:] = 0.0
    servo, _, _ = _friction_sim(
        ax.a, ax.b, ax.f, ax.kp, ax.kv, ax.kiv_dt, ax.kt, ax.fc, q, tau, state.servo
    )
    return dataclasses.replace(res, tau=tau, servo=servo)


@functools.lru_cache(maxsize=16)
def _discrete_servos(servo: tuple[ServoParams, ...], dt: float) -> tuple[DiscreteServo, ...]:
    """``Machine.discrete_servos`` kept per model (the matrix exponentials dominated short
    paths); ServoParams are frozen, so the parameters are the key."""
    return tuple(discretize(p, dt) for p in servo)


class _Problem:
    """The model, limits and settings of one compensation, prepared once."""

    def __init__(
        self, model: Machine, limits: CommandLimits, friction: bool, settings: ConstrainedSettings
    ) -> None:
        self.model = model
        self.settings = settings
        dt = model.cycle_time_s
        length = model.kinematics.tool_length_m
        unit = settings.position_unit_m
        units = (unit, unit, unit, unit / length, unit / length)
        vel = limits.array("velocity")
        acc = limits.array("acceleration")
        jerk = limits.array("jerk")
        self.axes = tuple(
            _AxisModel(servo, params, vel[q], acc[q], jerk[q], units[q], dt, friction)
            for q, (servo, params) in enumerate(
                zip(_discrete_servos(model.servo, dt), model.servo, strict=True)
            )
        )
        self._patterns: dict[tuple[int, int], sp.csc_matrix] = {}

    def pattern(self, q: int, m: int) -> sp.csc_matrix:
        key = (q, m)
        if key not in self._patterns:
            if len(self._patterns) > 8:
                self._patterns.clear()
            self._patterns[key] = _dynamics_pattern(self.axes[q], m)
        return self._patterns[key]


def _validate(
    u_m: Array, pose_ref: Array, offset: Array | None, delay: int
) -> tuple[Array, Array | None]:
    um = as_float_array("u_m", u_m, (None, N_AXES))
    n = um.shape[0]
    as_float_array("pose_ref", pose_ref, (n, N_POSE))
    off = None if offset is None else as_float_array("offset", offset, (n, N_AXES))
    if n < 2:
        raise ConstrainedError(f"u_m: expected at least 2 cycles, got {n}")
    if delay and (n <= delay or np.any(um[n - 1 - delay :] != um[-1])):
        raise ConstrainedError(
            f"u_m: with delay_cycles = {delay} the path must end with at least {delay} cycles "
            "of standstill (pad it with lead_cycles)"
        )
    return um, off


def _delayed(x: Array, delay: int) -> Array:
    """``x(k - delay)``, the first row held before the start."""
    if delay == 0:
        return x
    idx = np.maximum(np.arange(x.shape[0]) - delay, 0)
    return x[idx]


def compensate_constrained_chunks(
    model: Machine,
    u_m: Array,
    pose_ref: Array,
    limits: CommandLimits,
    *,
    friction: bool = True,
    offset: Array | None = None,
    settings: ConstrainedSettings | None = None,
) -> Iterator[ConstrainedChunk]:
    """Stream the compensation of :func:`compensate_constrained` in committed chunks.

    Receding windows of ``window_cycles``: each solves the QP of every axis from the committed
    state (the last four commands and the model's state), keeps ``commit_cycles`` and moves on;
    the last window ends at rest. Every window holds the limits from its first transition, so
    the joins are within the limits; memory is bounded by the window. The first chunk holds
    cycle 0 too.
    """
    s = settings if settings is not None else ConstrainedSettings()
    um, off = _validate(u_m, pose_ref, offset, s.delay_cycles)
    problem = _Problem(model, limits, friction, s)
    yield from _chunks(problem, um, off, [0, 0, True, 0])


def _chunks(
    problem: _Problem, um: Array, off: Array | None, stats: list[int | bool | str]
) -> Iterator[ConstrainedChunk]:
    s = problem.settings
    n = um.shape[0]
    nominal = _delayed(um, s.delay_cycles)
    ref = nominal if off is None else _delayed(um + off, s.delay_cycles)
    states = [
        _AxisState(q_hist=np.full(4, um[0, q]), servo=np.array([um[0, q], 0.0, 0.0]))
        for q in range(N_AXES)
    ]
    # The look-ahead's active set warm-starts the next window (shifted by the commit).
    warm: list[tuple[NDArray[np.int64], Array] | None] = [None] * N_AXES
    start = 0
    while True:
        last = start + s.window_cycles >= n
        stop = n if last else start + s.window_cycles
        m = stop - start
        keep = m - 1 if last else s.commit_cycles
        first = 0 if start == 0 else 1
        rows = keep + 1 - first
        chunk_u = np.empty((rows, N_AXES))
        chunk_tau = np.empty((rows, N_AXES))
        chunk_x = np.empty((rows, N_AXES, 3))
        for q, ax in enumerate(problem.axes):
            q_nom = np.empty(m + 3)
            q_nom[4:] = nominal[start + 1 : stop, q]
            res = _axis_window(
                ax,
                functools.partial(problem.pattern, q, m),  # built only for piqp
                q_nom,
                ref[start:stop, q],
                states[q],
                float(um[-1, q]) if last else None,
                s,
                warm[q],
            )
            stats[0] = int(stats[0]) + res.solves
            stats[1] = int(stats[1]) + res.iterations
            stats[3] = int(stats[3]) + res.fallbacks
            warm[q] = None
            if res.active is not None and not last:
                n_next = min(n, start + keep + s.window_cycles) - (start + keep) - 1
                lvl = np.full(n_next, -1, dtype=np.int64)
                dval = np.zeros(n_next)
                overlap = min(n_next, res.active[0].shape[0] - keep)
                lvl[:overlap] = res.active[0][keep : keep + overlap]
                dval[:overlap] = res.active[1][keep : keep + overlap]
                warm[q] = (lvl, dval)
            if not (res.ok and res.converged) and stats[2] is True:
                stats[2] = f"{res.status}: axis {'XYZAC'[q]}, window at cycle {start}"
            if not res.ok:
                raise ConstrainedError(
                    f"QP of axis {'XYZAC'[q]} (cycles {start}..{stop}) failed: {res.status}"
                )
            q_out = res.q
            if start == 0:
                q_out[0] = um[0, q]
            if last:
                # Rest at the end exactly (the QP meets it to its tolerance), and no torque
                # offset left on the drive once the commands have come to rest.
                q_out[-3:] = um[-1, q]
                if np.any(res.tau[-3:]):
                    res = _resimulate_end(ax, res, q_out, states[q])
            chunk_u[:, q] = q_out[first : keep + 1]
            chunk_tau[:, q] = res.tau[first : keep + 1]
            chunk_x[:, q] = res.servo[first : keep + 1]
            states[q] = _AxisState(q_hist=q_out[keep - 3 : keep + 1].copy(), servo=res.servo[keep])
        p = chunk_x[:, :, 0]
        w = chunk_x[:, :, 1]
        kp = np.array([ax.kp for ax in problem.axes])
        kv = np.array([ax.kv for ax in problem.axes])
        rg = np.array([ax.rg for ax in problem.axes])
        kt = np.array([ax.kt for ax in problem.axes])
        # As the plant reports it: the PPI current plus the offset's share T_off / Kt.
        current = kv * (kp * (chunk_u - p) - w) + chunk_x[:, :, 2] + chunk_tau / kt
        yield ConstrainedChunk(
            start=start + first,
            u_r=chunk_u,
            torque_offset=chunk_tau,
            position=p.copy(),
            velocity=rg * w,
            current=current,
        )
        if last:
            return
        start += keep


def compensate_constrained(
    model: Machine,
    u_m: Array,
    pose_ref: Array,
    limits: CommandLimits,
    *,
    friction: bool = True,
    offset: Array | None = None,
    settings: ConstrainedSettings | None = None,
) -> ConstrainedCompensation:
    """Commands that make the twin's model follow ``u_m`` within ``limits``, rest to rest.

    Parameters
    ----------
    model : Machine
        The twin's model (servo parameters incl. ``fc``, cycle time, tool length).
    u_m : ndarray, shape (n, 5)
        Interpolated axis commands, padded with :func:`lead_cycles` standstill cycles.
    pose_ref : ndarray, shape (n, 6)
        Their tool poses (checked for shape; the axes' tracking keeps the tool on them).
    limits : CommandLimits
        Hard limits of the commands (finite differences, rest outside).
    friction : bool
        Whether the model's Coulomb friction acts (and is fed forward as a torque offset).
    offset : ndarray, shape (n, 5), optional
        A correction added to the reference the model follows (learning across runs).
    settings : ConstrainedSettings, optional

    Returns
    -------
    ConstrainedCompensation
    """
    t0 = time.perf_counter()
    s = settings if settings is not None else ConstrainedSettings()
    um, off = _validate(u_m, pose_ref, offset, s.delay_cycles)
    problem = _Problem(model, limits, friction, s)
    n = um.shape[0]
    u_r = np.empty((n, N_AXES))
    tau = np.empty((n, N_AXES))
    pos = np.empty((n, N_AXES))
    vel = np.empty((n, N_AXES))
    cur = np.empty((n, N_AXES))
    stats: list[int | bool | str] = [0, 0, True, 0]
    for chunk in _chunks(problem, um, off, stats):
        sl = slice(chunk.start, chunk.start + chunk.u_r.shape[0])
        u_r[sl] = chunk.u_r
        tau[sl] = chunk.torque_offset
        pos[sl] = chunk.position
        vel[sl] = chunk.velocity
        cur[sl] = chunk.current
    usage = limit_usage(u_r, model.cycle_time_s, limits)
    converged = stats[2] is True
    return ConstrainedCompensation(
        u_r=u_r,
        torque_offset=tau,
        predicted=PlantTrace(position=pos, position_true=pos.copy(), velocity=vel, current=cur),
        usage=usage,
        solve_s=time.perf_counter() - t0,
        qp_solves=int(stats[0]),
        qp_iterations=int(stats[1]),
        converged=converged,
        status="solved" if converged else str(stats[2]),
        fallbacks=int(stats[3]),
    )
